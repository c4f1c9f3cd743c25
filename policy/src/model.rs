//! The policy network (docs/METHOD.md §1): depth and point-goal encoders, the sinusoidal time
//! embedding, the frozen `base` and fine-tuned `ft` transformer decoders over the H action
//! tokens, and the embodiment conditioning of the `ft` path.
//!
//! # Tensor names
//! Every parameter lives in the policy's own [`VarMap`] under one of the [`Part`] prefixes:
//!
//! | prefix        | contents                                                              |
//! |---------------|-----------------------------------------------------------------------|
//! | `encoder.`    | `conv1`, `conv2`, `conv3` (3×3 stride 2), `pool` (spatial Linear to the observation tokens), `proj` |
//! | `goal.`       | `proj` (Linear 2 → d_model)                                           |
//! | `time.`       | `fc1`, `fc2` (MLP on the sinusoidal embedding)                        |
//! | `base.`       | `input`, `pos`, `layers.{i}.{norm1,self_attn,norm2,cross_attn,norm3,ff}`, `norm`, `head` |
//! | `ft.`         | the same names as `base.`, initialised as an exact copy               |
//! | `embodiment.` | `table` (z_e), `token` (memory token), and unless soft-prompt-only `delta.fc1`, `delta.fc2`, `film` |
//! | `score.`      | the filtering score ([`ChunkCritic`](crate::chunk_critic::ChunkCritic)): `input`, `pos`, `layers.0.…`, `norm`, `fc1`, `fc2` |
//!
//! Attention blocks hold `q`, `k`, `v`, `out`; feed-forward blocks `fc1`, `fc2`; every Linear,
//! Conv2d and LayerNorm has `weight` and `bias`; `table` has `weight`; `pos` ([H, d_model]) is
//! a bare tensor. Examples: `encoder.conv1.weight`, `base.layers.0.self_attn.q.weight`,
//! `ft.layers.1.ff.fc2.bias`, `ft.pos`, `embodiment.film.weight`.

use candle_core::{D, DType, Device, Module, Tensor, Var};
use candle_nn::{Embedding, Init, VarBuilder, VarMap};

use crate::chunk_critic::ChunkCritic;
use crate::config::{PolicyConfig, PolicyError};
use crate::diffusion::Ddpm;
use crate::layers::{Conv3x3, DecoderLayer, Linear, Norm, add_trailing, linear, zero_linear};
use crate::memory::Memory;
use crate::varmaps::{copy_prefix, seeded_builder};

/// Parameter groups, each under its own name prefix (see the module docs).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Part {
    /// The depth CNN.
    Encoder,
    /// The point-goal encoder.
    Goal,
    /// The time-embedding MLP.
    Time,
    /// The frozen base decoder.
    Base,
    /// The fine-tuned decoder copy used for k < finetuned_steps.
    Ft,
    /// z_e, the delta MLP, the memory-token projection and FiLM.
    Embodiment,
    /// The filtering score of the pretrained policy (NavDP's critic).
    Score,
}

impl Part {
    /// Every part, in checkpoint order.
    pub const ALL: [Part; 7] = [
        Part::Encoder,
        Part::Goal,
        Part::Time,
        Part::Base,
        Part::Ft,
        Part::Embodiment,
        Part::Score,
    ];

    /// The tensor-name prefix of this part, including the trailing dot.
    pub fn prefix(self) -> &'static str {
        match self {
            Part::Encoder => "encoder.",
            Part::Goal => "goal.",
            Part::Time => "time.",
            Part::Base => "base.",
            Part::Ft => "ft.",
            Part::Embodiment => "embodiment.",
            Part::Score => "score.",
        }
    }

    /// The part a tensor name belongs to, if any.
    pub fn of(name: &str) -> Option<Part> {
        Part::ALL.into_iter().find(|p| name.starts_with(p.prefix()))
    }
}

/// Which parameters an optimiser updates.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Mode {
    /// Imitation pretraining: encoders, goal, time, the base decoder and the filtering score.
    Pretrain,
    /// RL post-training: the ft decoder and the embodiment modules only (docs/METHOD.md §1).
    Rl,
    /// A filtering-score fit: the score alone.
    Score,
}

impl Mode {
    fn parts(self) -> &'static [Part] {
        match self {
            Mode::Pretrain => &[
                Part::Encoder,
                Part::Goal,
                Part::Time,
                Part::Base,
                Part::Score,
            ],
            Mode::Rl => &[Part::Ft, Part::Embodiment],
            Mode::Score => &[Part::Score],
        }
    }
}
/// Small CNN on the normalised depth image → `obs_tokens` tokens (docs/METHOD.md §1).
#[derive(Debug, Clone)]
struct DepthEncoder {
    convs: [Conv3x3; 3],
    /// Learned pooling over the spatial positions: positions → obs_tokens.
    pool: Linear,
    proj: Linear,
    depth_max_m: f64,
}

impl DepthEncoder {
    fn new(c: &PolicyConfig, vb: VarBuilder) -> candle_core::Result<Self> {
        let widths = [1, 16, 32, c.d_model];
        let mut size = (c.depth_height, c.depth_width);
        let mut conv = |i: usize| {
            let layer = Conv3x3::new(
                widths[i],
                widths[i + 1],
                size,
                vb.pp(format!("conv{}", i + 1)),
            );
            size = Conv3x3::output(size);
            layer
        };
        Ok(Self {
            convs: [conv(0)?, conv(1)?, conv(2)?],
            pool: linear(c.encoder_positions(), c.obs_tokens, vb.pp("pool"))?,
            proj: linear(c.d_model, c.d_model, vb.pp("proj"))?,
            depth_max_m: c.depth_max_m,
        })
    }

    /// depth [B, 1, H, W] in metres → [B, obs_tokens, d_model].
    fn forward(&self, depth: &Tensor) -> candle_core::Result<Tensor> {
        let (b, _, h, w) = depth.dims4()?;
        // One channel: [B, 1, H, W] is [B, H, W, 1] channels-last.
        let mut x = (depth / self.depth_max_m)?
            .clamp(0.0, 1.0)?
            .reshape((b, h, w, 1))?;
        for conv in &self.convs {
            x = conv.forward(&x)?.relu()?;
        }
        // [B, h, w, d] → [B, d, positions] → pooled [B, d, tokens] → [B, tokens, d].
        let x = x.flatten(1, 2)?.transpose(1, 2)?;
        let x = self.pool.forward(&x)?.transpose(1, 2)?;
        self.proj.forward(&x)
    }
}

/// Transformer decoder over the H action tokens with the epsilon head (`base.` or `ft.`).
#[derive(Debug, Clone)]
struct Decoder {
    input: Linear,
    /// Learned positional embedding of the action tokens, [H, d_model].
    pos: Tensor,
    layers: Vec<DecoderLayer>,
    norm: Norm,
    head: Linear,
}

impl Decoder {
    fn new(c: &PolicyConfig, vb: VarBuilder) -> candle_core::Result<Self> {
        let d = c.d_model;
        let pos = vb.get_with_hints(
            (c.horizon, d),
            "pos",
            Init::Randn {
                mean: 0.0,
                stdev: 0.02,
            },
        )?;
        let layers = (0..c.decoder_layers)
            .map(|i| DecoderLayer::new(c, vb.pp("layers").pp(i)))
            .collect::<candle_core::Result<_>>()?;
        Ok(Self {
            input: linear(c.action_dim, d, vb.pp("input"))?,
            pos,
            layers,
            norm: Norm::new(d, vb.pp("norm"))?,
            head: linear(d, c.action_dim, vb.pp("head"))?,
        })
    }

    /// x_k [N, H, 2] → eps [N, H, 2]. `delta` [N, 1, d] is added to every action token before
    /// the layers; `film` = (dgamma, dbeta), each [N, 1, d], is applied after the final norm.
    fn forward(
        &self,
        x_k: &Tensor,
        memory: &Tensor,
        delta: Option<&Tensor>,
        film: Option<(&Tensor, &Tensor)>,
    ) -> candle_core::Result<Tensor> {
        let mut h = add_trailing(&self.input.forward(x_k)?, &self.pos)?;
        if let Some(delta) = delta {
            h = h.broadcast_add(delta)?;
        }
        for layer in &self.layers {
            h = layer.forward(&h, memory, true)?;
        }
        let mut h = self.norm.forward(&h)?;
        if let Some((dgamma, dbeta)) = film {
            // docs/METHOD.md §1, eq. 13: h_e = (1 + dgamma) * h + dbeta.
            h = (h.broadcast_mul(&(dgamma + 1.0)?)?).broadcast_add(dbeta)?;
        }
        self.head.forward(&h)
    }
}

/// Embodiment conditioning of the ft path (docs/METHOD.md §1).
#[derive(Debug, Clone)]
struct EmbodimentModules {
    /// z_e, [embodiments, embodiment_dim].
    table: Embedding,
    /// (b) z_e → one extra memory token.
    token: Linear,
    /// (a) f_delta(z_e) = fc2(silu(fc1(z_e))) with fc2 zero-initialised, and (c) FiLM
    /// [dgamma, dbeta] = Linear(z_e) zero-initialised; absent in the soft-prompt-only variant.
    full: Option<(Linear, Linear, Linear)>,
}

impl EmbodimentModules {
    fn new(c: &PolicyConfig, vb: VarBuilder) -> candle_core::Result<Self> {
        let e = c.embodiment_dim;
        let d = c.d_model;
        let full = if c.soft_prompt_only {
            None
        } else {
            Some((
                linear(e, d, vb.pp("delta").pp("fc1"))?,
                zero_linear(d, d, vb.pp("delta").pp("fc2"))?,
                zero_linear(e, 2 * d, vb.pp("film"))?,
            ))
        };
        Ok(Self {
            table: candle_nn::embedding(c.embodiments, e, vb.pp("table"))?,
            token: linear(e, d, vb.pp("token"))?,
            full,
        })
    }
}

/// The diffusion policy: all networks, their variables and the DDPM schedule.
pub struct Policy {
    config: PolicyConfig,
    device: Device,
    varmap: VarMap,
    ddpm: Ddpm,
    encoder: DepthEncoder,
    goal: Linear,
    time_fc1: Linear,
    time_fc2: Linear,
    base: Decoder,
    ft: Decoder,
    embodiment: EmbodimentModules,
    score: ChunkCritic,
    /// Whether the ft path appends the embodiment memory token (b).
    embodiment_token: bool,
}

impl std::fmt::Debug for Policy {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Policy")
            .field("config", &self.config)
            .field("device", &self.device)
            .field("embodiment_token", &self.embodiment_token)
            .finish_non_exhaustive()
    }
}

impl Policy {
    /// Builds a freshly initialised policy on `device`, seeded by `config.seed`; the ft decoder
    /// starts as an exact copy of the base.
    pub fn new(config: PolicyConfig, device: &Device) -> Result<Policy, PolicyError> {
        config.validate()?;
        let varmap = VarMap::new();
        let vb = seeded_builder(&varmap, config.seed, device);
        let c = &config;
        let encoder = DepthEncoder::new(c, vb.pp("encoder"))?;
        let goal = linear(c.action_dim, c.d_model, vb.pp("goal").pp("proj"))?;
        let time_fc1 = linear(c.d_model, c.d_model, vb.pp("time").pp("fc1"))?;
        let time_fc2 = linear(c.d_model, c.d_model, vb.pp("time").pp("fc2"))?;
        let base = Decoder::new(c, vb.pp("base"))?;
        copy_prefix(&varmap, Part::Base.prefix(), Part::Ft.prefix())?;
        let ft = Decoder::new(c, vb.pp("ft"))?;
        let embodiment = EmbodimentModules::new(c, vb.pp("embodiment"))?;
        let score = ChunkCritic::new(c, vb.pp("score"), false)?;
        Ok(Policy {
            ddpm: Ddpm::cosine(c.diffusion_steps)?,
            config,
            device: device.clone(),
            varmap,
            encoder,
            goal,
            time_fc1,
            time_fc2,
            base,
            ft,
            embodiment,
            score,
            embodiment_token: true,
        })
    }

    /// This policy with [`PolicyConfig::score_positions`] on: every variable copied, the new
    /// position embedding zero, so every output is exactly what it was until the score
    /// trains.
    pub fn with_score_positions(&self) -> Result<Policy, PolicyError> {
        self.copied_into(PolicyConfig {
            score_positions: true,
            ..self.config.clone()
        })
    }

    /// An independent copy: every variable copied, none shared, so training one leaves the
    /// other as it was (the actor update's frozen anchor, docs/METHOD.md §4).
    pub fn deep_copy(&self) -> Result<Policy, PolicyError> {
        self.copied_into(self.config.clone())
    }

    /// A new policy of `config` whose variables take this one's values where both have them.
    fn copied_into(&self, config: PolicyConfig) -> Result<Policy, PolicyError> {
        let mut copy = Policy::new(config, &self.device)?;
        copy.set_embodiment_token(self.embodiment_token());
        let poisoned = || PolicyError::InvalidRequest("policy variable map lock poisoned".into());
        let from = self.varmap.data().lock().map_err(|_| poisoned())?;
        let to = copy.varmap.data().lock().map_err(|_| poisoned())?;
        for (name, var) in to.iter() {
            if let Some(source) = from.get(name) {
                var.set(&source.as_tensor().detach())?;
            }
        }
        drop(to);
        Ok(copy)
    }

    /// The configuration the policy was built with.
    pub fn config(&self) -> &PolicyConfig {
        &self.config
    }

    /// The device its tensors live on.
    pub fn device(&self) -> &Device {
        &self.device
    }

    /// The DDPM schedule.
    pub fn ddpm(&self) -> &Ddpm {
        &self.ddpm
    }

    /// Every variable, by tensor name (see the module docs for the naming scheme).
    pub fn varmap(&self) -> &VarMap {
        &self.varmap
    }

    /// Total number of scalar parameters.
    pub fn parameter_count(&self) -> usize {
        self.varmap.all_vars().iter().map(|v| v.elem_count()).sum()
    }

    /// Switches the embodiment memory token (b) of the ft path on or off.
    pub fn set_embodiment_token(&mut self, on: bool) {
        self.embodiment_token = on;
    }

    /// Whether the ft path appends the embodiment memory token.
    pub fn embodiment_token(&self) -> bool {
        self.embodiment_token
    }

    /// Whether step k of a branch uses the ft decoder: only goal-conditioned steps
    /// k < finetuned_steps (docs/METHOD.md §1).
    pub fn uses_ft(&self, k: usize, goal_conditioned: bool) -> bool {
        goal_conditioned && k < self.config.finetuned_steps
    }

    /// Copies the base decoder into the ft decoder (after pretraining, before RL).
    pub fn sync_ft_from_base(&self) -> Result<(), PolicyError> {
        copy_prefix(&self.varmap, Part::Base.prefix(), Part::Ft.prefix())
    }

    /// The variables an optimiser should update in `mode`, sorted by name.
    pub fn trainable_vars(&self, mode: Mode) -> Result<Vec<Var>, PolicyError> {
        let parts = mode.parts();
        let data =
            self.varmap.data().lock().map_err(|_| {
                PolicyError::InvalidRequest("policy variable map lock poisoned".into())
            })?;
        let mut named: Vec<(&String, &Var)> = data
            .iter()
            .filter(|(name, _)| Part::of(name).is_some_and(|p| parts.contains(&p)))
            .collect();
        named.sort_by(|a, b| a.0.cmp(b.0));
        Ok(named.into_iter().map(|(_, v)| v.clone()).collect())
    }

    /// Encodes depth [B, 1, H, W] (metres) and an optional robot-frame goal [B, 2] (metres).
    /// Without a goal the goal token is zeros in embedding space (docs/METHOD.md §1).
    pub fn encode_observation(
        &self,
        depth: &Tensor,
        goal: Option<&Tensor>,
    ) -> Result<Memory, PolicyError> {
        let c = &self.config;
        let dims = depth.dims();
        if dims.len() != 4 || dims[1] != 1 || dims[2] != c.depth_height || dims[3] != c.depth_width
        {
            return Err(PolicyError::Shape {
                what: "depth",
                expected: format!("[B, 1, {}, {}]", c.depth_height, c.depth_width),
                got: dims.to_vec(),
            });
        }
        let b = dims[0];
        let obs = self.encoder.forward(&depth.to_dtype(DType::F32)?)?;
        let goal = match goal {
            Some(g) => {
                if g.dims() != [b, c.action_dim] {
                    return Err(PolicyError::Shape {
                        what: "goal",
                        expected: format!("[{b}, {}]", c.action_dim),
                        got: g.dims().to_vec(),
                    });
                }
                // docs/METHOD.md §1: norm clipped to goal_clip_m, then in units of goal_scale_m.
                let g = g.to_dtype(DType::F32)?;
                let norm = g.sqr()?.sum_keepdim(D::Minus1)?.sqrt()?;
                let scale = (norm.clamp(c.goal_clip_m, f64::INFINITY)?.recip()?
                    * (c.goal_clip_m / c.goal_scale_m))?;
                let g = g.broadcast_mul(&scale)?;
                self.goal.forward(&g)?.unsqueeze(1)?
            }
            None => Tensor::zeros((b, 1, c.d_model), DType::F32, &self.device)?,
        };
        Ok(Memory::new(goal, obs))
    }

    /// The filtering score of chunks [N, H, 2] (network units) with memory rows [N] → [N]:
    /// higher is a safer chunk that makes more progress (NavDP's critic). Differentiable.
    pub fn score(&self, memory: &Memory, chunk: &Tensor) -> Result<Tensor, PolicyError> {
        self.score.forward(memory, chunk)
    }

    /// The time tokens of steps `ks`, one row each: MLP of the sinusoidal embedding,
    /// [len(ks), 1, d_model].
    fn time_tokens(&self, ks: &[usize]) -> Result<Tensor, PolicyError> {
        let half = self.config.d_model / 2;
        let freqs: Vec<f64> = (0..half)
            .map(|i| (-(10_000f64).ln() * i as f64 / half as f64).exp())
            .collect();
        let mut emb = Vec::with_capacity(ks.len() * 2 * half);
        for &k in ks {
            let t = k as f64;
            emb.extend(freqs.iter().map(|f| (t * f).sin() as f32));
            emb.extend(freqs.iter().map(|f| (t * f).cos() as f32));
        }
        let emb = Tensor::from_vec(emb, (ks.len(), 1, 2 * half), &self.device)?;
        let h = self.time_fc1.forward(&emb)?.silu()?;
        Ok(self.time_fc2.forward(&h)?)
    }

    /// Predicted noise for x_k [N, H, 2] at step k, with memory rows [N] and embodiment ids
    /// [N] (u32; only read on the ft path). `use_ft` picks the fine-tuned decoder with the
    /// embodiment conditioning; gradients of the ft path never reach the frozen encoders.
    /// Differentiable: the training entry point.
    pub fn epsilon(
        &self,
        x_k: &Tensor,
        k: usize,
        memory: &Memory,
        embodiment: &Tensor,
        use_ft: bool,
    ) -> Result<Tensor, PolicyError> {
        self.epsilon_with(x_k, &[k], memory, embodiment, use_ft)
    }

    /// [`Policy::epsilon`] with its own diffusion step for every row (`ks`, [N]): pretraining
    /// draws a step per sample, as DDPM training does, instead of one per minibatch.
    pub fn epsilon_rows(
        &self,
        x_k: &Tensor,
        ks: &[usize],
        memory: &Memory,
        embodiment: &Tensor,
        use_ft: bool,
    ) -> Result<Tensor, PolicyError> {
        if ks.len() != memory.len() {
            return Err(PolicyError::Shape {
                what: "diffusion steps",
                expected: format!("[{}]", memory.len()),
                got: vec![ks.len()],
            });
        }
        self.epsilon_with(x_k, ks, memory, embodiment, use_ft)
    }

    /// [`Policy::epsilon`] detached from the graph: the sampling hot path.
    pub fn epsilon_inference(
        &self,
        x_k: &Tensor,
        k: usize,
        memory: &Memory,
        embodiment: &Tensor,
        use_ft: bool,
    ) -> Result<Tensor, PolicyError> {
        let eps = self.epsilon_with(x_k, &[k], memory, embodiment, use_ft)?;
        Ok(eps.detach())
    }

    /// `ks`: one step for every row, or a single step for all.
    fn epsilon_with(
        &self,
        x_k: &Tensor,
        ks: &[usize],
        memory: &Memory,
        embodiment: &Tensor,
        use_ft: bool,
    ) -> Result<Tensor, PolicyError> {
        let c = &self.config;
        if let Some(&k) = ks.iter().find(|&&k| k >= c.diffusion_steps) {
            return Err(PolicyError::Step {
                k,
                steps: c.diffusion_steps,
            });
        }
        let n = memory.len();
        if x_k.dims() != [n, c.horizon, c.action_dim] {
            return Err(PolicyError::Shape {
                what: "x_k",
                expected: format!("[{n}, {}, {}]", c.horizon, c.action_dim),
                got: x_k.dims().to_vec(),
            });
        }
        if embodiment.dims() != [n] {
            return Err(PolicyError::Shape {
                what: "embodiment ids",
                expected: format!("[{n}]"),
                got: embodiment.dims().to_vec(),
            });
        }
        let time = self.time_tokens(ks)?.broadcast_as((n, 1, c.d_model))?;
        if !use_ft {
            let mem = Tensor::cat(&[&time, memory.goal(), memory.obs()], 1)?;
            return Ok(self.base.forward(x_k, &mem, None, None)?);
        }
        // Frozen encoders and time embedding in RL: the ft loss sees them as constants.
        let memory = memory.detach();
        let time = time.detach();
        let z = self.embodiment.table.forward(embodiment)?;
        let mut tokens = vec![time, memory.goal().clone(), memory.obs().clone()];
        if self.embodiment_token {
            tokens.push(self.embodiment.token.forward(&z)?.unsqueeze(1)?);
        }
        let mem = Tensor::cat(&tokens, 1)?;
        let eps = match &self.embodiment.full {
            None => self.ft.forward(x_k, &mem, None, None)?,
            Some((fc1, fc2, film)) => {
                let delta = fc2.forward(&fc1.forward(&z)?.silu()?)?.unsqueeze(1)?;
                let gb = film.forward(&z)?.unsqueeze(1)?;
                let dgamma = gb.narrow(2, 0, c.d_model)?;
                let dbeta = gb.narrow(2, c.d_model, c.d_model)?;
                self.ft
                    .forward(x_k, &mem, Some(&delta), Some((&dgamma, &dbeta)))?
            }
        };
        Ok(eps)
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::varmaps::init_values;
    use candle_core::Shape;
    use candle_nn::Optimizer;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    /// Seeded uniform test data (candle's own CPU generator cannot be seeded).
    fn uniform(shape: &[usize], lo: f64, up: f64, seed: u64) -> Tensor {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let shape = Shape::from(shape.to_vec());
        let values = init_values(Init::Uniform { lo, up }, &shape, &mut rng);
        Tensor::from_vec(values, shape, &Device::Cpu).expect("tensor")
    }

    fn inputs(policy: &Policy, b: usize) -> (Tensor, Tensor, Tensor) {
        let c = policy.config();
        let dev = policy.device();
        let depth = uniform(&[b, 1, c.depth_height, c.depth_width], 0.0, 5.0, 1);
        let goal = uniform(&[b, 2], -10.0, 10.0, 2);
        let ids: Vec<u32> = (0..b as u32).map(|i| i % 3).collect();
        let ids = Tensor::from_vec(ids, b, dev).expect("ids");
        (depth, goal, ids)
    }

    /// Largest absolute elementwise difference; shared by the policy crate's tests.
    pub(crate) fn max_abs_diff(a: &Tensor, b: &Tensor) -> f32 {
        (a - b)
            .and_then(|d| d.abs())
            .and_then(|d| d.max_all())
            .and_then(|d| d.to_scalar::<f32>())
            .expect("diff")
    }

    #[test]
    fn shapes_through_the_network() {
        let policy = Policy::new(PolicyConfig::default(), &Device::Cpu).expect("policy");
        let (depth, goal, ids) = inputs(&policy, 3);
        let mem = policy.encode_observation(&depth, Some(&goal)).expect("mem");
        assert_eq!(mem.obs().dims(), [3, 8, 64]);
        assert_eq!(mem.goal().dims(), [3, 1, 64]);
        let x = Tensor::randn(0f32, 1f32, (3, 24, 2), &Device::Cpu).expect("x");
        for use_ft in [false, true] {
            let eps = policy.epsilon(&x, 7, &mem, &ids, use_ft).expect("eps");
            assert_eq!(eps.dims(), [3, 24, 2]);
        }
        let wrong = Tensor::zeros((3, 24, 3), DType::F32, &Device::Cpu).expect("wrong");
        assert!(matches!(
            policy.epsilon(&wrong, 0, &mem, &ids, false),
            Err(PolicyError::Shape { .. })
        ));
        assert!(policy.epsilon(&x, 10, &mem, &ids, false).is_err());
        let bad_ids = Tensor::new(&[0u32, 1, 7], &Device::Cpu).expect("ids");
        assert!(policy.epsilon(&x, 0, &mem, &bad_ids, true).is_err());
        let no_goal = policy.encode_observation(&depth, None).expect("no goal");
        let zero = no_goal.goal().abs().and_then(|t| t.sum_all()).expect("sum");
        assert_eq!(zero.to_scalar::<f32>().expect("scalar"), 0.0);
        let reps = mem.repeat_interleave(4).expect("repeat");
        assert_eq!(reps.len(), 12);
        assert_eq!(
            max_abs_diff(
                &reps.obs().get(5).expect("row"),
                &mem.obs().get(1).expect("row")
            ),
            0.0
        );
        println!("default parameter count: {}", policy.parameter_count());
    }

    #[test]
    fn names_have_known_prefixes_and_ft_copies_base() {
        let policy = Policy::new(PolicyConfig::default(), &Device::Cpu).expect("policy");
        let data = policy.varmap().data().lock().expect("lock");
        for (name, var) in data.iter() {
            assert!(Part::of(name).is_some(), "unprefixed tensor {name}");
            if let Some(rest) = name.strip_prefix("base.") {
                let ft = data.get(&format!("ft.{rest}")).expect("ft copy");
                assert_eq!(max_abs_diff(var.as_tensor(), ft.as_tensor()), 0.0);
            }
        }
        assert!(data.contains_key("embodiment.film.weight"));
        assert!(data.contains_key("encoder.conv1.weight"));
        assert!(data.contains_key("base.layers.1.cross_attn.q.weight"));
        // The copy has its own storage: changing ft leaves base alone.
        let ft = &data["ft.head.weight"];
        ft.set(&ft.zeros_like().expect("zeros")).expect("set");
        let base = data["base.head.weight"].abs().and_then(|t| t.sum_all());
        assert!(base.and_then(|t| t.to_scalar::<f32>()).expect("sum") > 0.0);
    }

    #[test]
    fn ft_path_reproduces_base_with_zero_film_delta_and_no_token() {
        let mut policy = Policy::new(PolicyConfig::default(), &Device::Cpu).expect("policy");
        policy.set_embodiment_token(false);
        let (depth, goal, ids) = inputs(&policy, 4);
        let mem = policy.encode_observation(&depth, Some(&goal)).expect("mem");
        let x = Tensor::randn(0f32, 1f32, (4, 24, 2), &Device::Cpu).expect("x");
        for k in [0, 3, 5] {
            let base = policy.epsilon(&x, k, &mem, &ids, false).expect("base");
            let ft = policy.epsilon(&x, k, &mem, &ids, true).expect("ft");
            assert!(max_abs_diff(&base, &ft) < 1e-6);
        }
        policy.set_embodiment_token(true);
        let base = policy.epsilon(&x, 0, &mem, &ids, false).expect("base");
        let ft = policy.epsilon(&x, 0, &mem, &ids, true).expect("ft");
        assert!(
            max_abs_diff(&base, &ft) > 1e-6,
            "the token must change the output"
        );
    }

    #[test]
    fn rl_gradients_reach_only_ft_and_embodiment_and_base_stays_bit_identical() {
        let policy = Policy::new(PolicyConfig::default(), &Device::Cpu).expect("policy");
        let (depth, goal, ids) = inputs(&policy, 2);
        let mem = policy.encode_observation(&depth, Some(&goal)).expect("mem");
        let x = Tensor::randn(0f32, 1f32, (2, 24, 2), &Device::Cpu).expect("x");
        let loss = policy
            .epsilon(&x, 2, &mem, &ids, true)
            .and_then(|e| Ok(e.sqr()?.mean_all()?))
            .expect("loss");
        let grads = loss.backward().expect("backward");
        let trainable = policy.trainable_vars(Mode::Rl).expect("vars");
        let frozen_before: Vec<(String, Vec<f32>)> = {
            let data = policy.varmap().data().lock().expect("lock");
            data.iter()
                .map(|(name, var)| {
                    let in_rl = matches!(Part::of(name), Some(Part::Ft | Part::Embodiment));
                    let got = grads.get(var.as_tensor()).is_some();
                    if in_rl {
                        assert!(got, "no gradient for trainable {name}");
                    } else {
                        assert!(!got, "gradient leaked into frozen {name}");
                    }
                    (
                        name.clone(),
                        var.flatten_all().and_then(|t| t.to_vec1()).expect("v"),
                    )
                })
                .filter(|(name, _)| !matches!(Part::of(name), Some(Part::Ft | Part::Embodiment)))
                .collect()
        };
        let ft_before = policy
            .varmap()
            .data()
            .lock()
            .expect("lock")
            .get("ft.head.weight")
            .map(|v| v.flatten_all().and_then(|t| t.to_vec1::<f32>()).expect("v"))
            .expect("ft head");
        let mut opt = candle_nn::AdamW::new_lr(trainable, 1e-2).expect("adamw");
        opt.step(&grads).expect("step");
        let data = policy.varmap().data().lock().expect("lock");
        for (name, before) in frozen_before {
            let after: Vec<f32> = data[&name]
                .flatten_all()
                .and_then(|t| t.to_vec1())
                .expect("v");
            let same = before
                .iter()
                .zip(after.iter())
                .all(|(a, b)| a.to_bits() == b.to_bits());
            assert!(same, "frozen {name} changed");
        }
        let ft_after: Vec<f32> = data["ft.head.weight"]
            .flatten_all()
            .and_then(|t| t.to_vec1())
            .expect("v");
        assert_ne!(ft_before, ft_after, "the ft decoder must move");
    }

    #[test]
    fn pretrain_gradients_reach_every_encoder_base_and_score_parameter() {
        let policy = Policy::new(PolicyConfig::default(), &Device::Cpu).expect("policy");
        let (depth, goal, ids) = inputs(&policy, 2);
        let mem = policy.encode_observation(&depth, Some(&goal)).expect("mem");
        let x = Tensor::randn(0f32, 1f32, (2, 24, 2), &Device::Cpu).expect("x");
        let denoise = policy
            .epsilon(&x, 8, &mem, &ids, false)
            .and_then(|e| Ok(e.sqr()?.mean_all()?))
            .expect("loss");
        let score = policy.score(&mem, &x).expect("score").sqr().expect("sq");
        let loss = (denoise + score.mean_all().expect("mean")).expect("loss");
        let grads = loss.backward().expect("backward");
        let trainable = policy.trainable_vars(Mode::Pretrain).expect("vars");
        let data = policy.varmap().data().lock().expect("lock");
        for (name, var) in data.iter() {
            let in_pretrain = trainable.iter().any(|v| v.as_tensor().id() == var.id());
            let got = grads.get(var.as_tensor()).is_some();
            assert_eq!(got, in_pretrain, "gradient presence wrong for {name}");
        }
    }

    #[test]
    fn a_step_per_row_equals_each_rows_own_step() {
        let policy = Policy::new(PolicyConfig::default(), &Device::Cpu).expect("policy");
        let (depth, goal, ids) = inputs(&policy, 3);
        let mem = policy.encode_observation(&depth, Some(&goal)).expect("mem");
        let x0 = uniform(&[3, 24, 2], -1.0, 1.0, 5);
        let eps = uniform(&[3, 24, 2], -1.0, 1.0, 6);
        let ks = [0, 4, 9];
        let ddpm = policy.ddpm();
        let x_k = ddpm.add_noise_rows(&x0, &eps, &ks).expect("noise");
        let rows = policy
            .epsilon_rows(&x_k, &ks, &mem, &ids, false)
            .expect("rows");
        for (i, &k) in ks.iter().enumerate() {
            let one = |t: &Tensor| t.narrow(0, i, 1).expect("row");
            let alone = ddpm.add_noise(&one(&x0), &one(&eps), k).expect("noise");
            let diff = max_abs_diff(&one(&x_k), &alone);
            assert!(diff < 1e-6, "row {i}: x_k differs by {diff}");
            let mem_i = policy
                .encode_observation(&one(&depth), Some(&one(&goal)))
                .expect("mem");
            let e = policy
                .epsilon(&alone, k, &mem_i, &one(&ids), false)
                .expect("eps");
            let diff = max_abs_diff(&one(&rows), &e);
            assert!(diff < 1e-5, "row {i}: epsilon differs by {diff}");
        }
        assert!(
            policy
                .epsilon_rows(&x_k, &ks[..2], &mem, &ids, false)
                .is_err(),
            "a step count that is not the row count is refused"
        );
        assert!(
            policy
                .epsilon_rows(&x_k, &[0, 1, 10], &mem, &ids, false)
                .is_err(),
            "a step past the schedule is refused"
        );
    }

    #[test]
    fn pretraining_overfits_four_samples() {
        let config = PolicyConfig {
            d_model: 32,
            heads: 2,
            ff: 64,
            decoder_layers: 1,
            ..PolicyConfig::default()
        };
        let policy = Policy::new(config, &Device::Cpu).expect("policy");
        let dev = Device::Cpu;
        let (depth, goal, ids) = inputs(&policy, 4);
        let x0 = uniform(&[4, 24, 2], -1.0, 1.0, 3);
        let k_all = policy.config().diffusion_steps;
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        let eps: Vec<Tensor> = (0..k_all)
            .map(|_| {
                let normal = Init::Randn {
                    mean: 0.0,
                    stdev: 1.0,
                };
                let values = init_values(normal, &Shape::from((4, 24, 2)), &mut rng);
                Tensor::from_vec(values, (4, 24, 2), &dev).expect("eps")
            })
            .collect();
        let loss_at = |k: usize| -> Result<Tensor, PolicyError> {
            let mem = policy.encode_observation(&depth, Some(&goal))?;
            let x_k = policy.ddpm().add_noise(&x0, &eps[k], k)?;
            let eps_hat = policy.epsilon(&x_k, k, &mem, &ids, false)?;
            Ok((eps_hat - &eps[k])?.sqr()?.mean_all()?)
        };
        let mean_loss = || -> f32 {
            (0..k_all)
                .map(|k| {
                    loss_at(k)
                        .and_then(|l| Ok(l.to_scalar::<f32>()?))
                        .expect("loss")
                })
                .sum::<f32>()
                / k_all as f32
        };
        let before = mean_loss();
        let params = candle_nn::ParamsAdamW {
            lr: 5e-3,
            weight_decay: 0.0,
            ..Default::default()
        };
        let vars = policy.trainable_vars(Mode::Pretrain).expect("vars");
        let mut opt = candle_nn::AdamW::new(vars, params).expect("adamw");
        for step in 0..600 {
            if step == 450 {
                opt.set_learning_rate(1e-3);
            }
            let loss = loss_at(step % k_all).expect("loss");
            opt.backward_step(&loss).expect("step");
        }
        let after = mean_loss();
        println!("overfit: denoising loss {before:.4} -> {after:.4}");
        assert!(after < before / 10.0, "loss {before} -> {after}");
    }

    /// One SGD step of pretraining's three losses (base denoising, ft denoising, the
    /// filtering score) through the fused kernels and through the composed layers they
    /// replaced: the same loss, gradients and updated weights to 1e-4 relative.
    #[test]
    fn a_training_step_equals_the_composed_layers_step() {
        let policy = Policy::new(PolicyConfig::default(), &Device::Cpu).expect("policy");
        let (depth, goal, ids) = inputs(&policy, 6);
        let x = uniform(&[6, 24, 2], -1.0, 1.0, 5);
        let target = uniform(&[6, 24, 2], -1.0, 1.0, 6);
        let step = |p: &Policy| -> (f32, Vec<Tensor>, Vec<Tensor>) {
            let mem = p.encode_observation(&depth, Some(&goal)).expect("mem");
            let base = p.epsilon_rows(&x, &[0, 3, 9, 5, 7, 1], &mem, &ids, false);
            let ft = p.epsilon(&x, 2, &mem, &ids, true).expect("ft");
            let score = p.score(&mem, &x).expect("score").mean_all().expect("mean");
            let loss = ((base.expect("base") - &target).and_then(|d| d.sqr()))
                .and_then(|d| d.mean_all())
                .and_then(|l| l + (ft - &target)?.sqr()?.mean_all()?)
                .and_then(|l| l + score)
                .expect("loss");
            let mut vars = p.trainable_vars(Mode::Pretrain).expect("vars");
            vars.extend(p.trainable_vars(Mode::Rl).expect("vars"));
            let grads = loss.backward().expect("backward");
            let grads: Vec<Tensor> = vars
                .iter()
                .map(|v| {
                    grads
                        .get(v)
                        .expect("every variable gets a gradient")
                        .clone()
                })
                .collect();
            let mut sgd = candle_nn::SGD::new(vars.clone(), 0.1).expect("sgd");
            sgd.backward_step(&loss).expect("step");
            let after = vars
                .iter()
                .map(|v| v.as_tensor().copy().expect("copy"))
                .collect();
            (loss.to_scalar::<f32>().expect("scalar"), grads, after)
        };
        let copy = policy.deep_copy().expect("copy");
        let (loss, grads, weights) = step(&policy);
        let (want_loss, want_grads, want_weights) = crate::fused::composed::with(|| step(&copy));
        assert!(
            (loss - want_loss).abs() <= 1e-4 * want_loss.abs(),
            "{loss} vs {want_loss}"
        );
        // Relative to the tensor's largest entry; a gradient that is zero but for float
        // noise (below 1e-3 everywhere) is compared absolutely.
        let rel = |a: &Tensor, b: &Tensor| {
            let scale = b
                .abs()
                .and_then(|t| t.max_all())
                .and_then(|t| t.to_scalar::<f32>());
            max_abs_diff(a, b) / scale.expect("scale").max(1e-3)
        };
        for (i, (a, b)) in grads.iter().zip(&want_grads).enumerate() {
            assert!(rel(a, b) < 1e-4, "gradient {i} differs by {}", rel(a, b));
        }
        for (i, (a, b)) in weights.iter().zip(&want_weights).enumerate() {
            assert!(rel(a, b) < 1e-4, "weight {i} differs by {}", rel(a, b));
        }
    }

    #[test]
    fn soft_prompt_only_has_no_delta_or_film() {
        let config = PolicyConfig {
            soft_prompt_only: true,
            ..PolicyConfig::default()
        };
        let policy = Policy::new(config, &Device::Cpu).expect("policy");
        let data = policy.varmap().data().lock().expect("lock");
        assert!(data.contains_key("embodiment.token.weight"));
        assert!(!data.keys().any(|k| k.starts_with("embodiment.film")));
        assert!(!data.keys().any(|k| k.starts_with("embodiment.delta")));
    }
}
