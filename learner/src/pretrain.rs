//! Imitation pretraining of the diffusion policy (NavDP-style, docs/METHOD.md §1): the DDPM
//! denoising loss on the oracle's data, for the goal-conditioned branch and, on the same
//! samples with the goal zeroed in embedding space, the no-goal branch; and the filtering
//! score, regressed on the dataset's scored candidate chunks (NavDP trains its critic beside
//! the policy the same way). Only the base path, the encoders and the score train; the
//! fine-tuned copy is synced from the base at the end.

use candle_core::{Device, Tensor};
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use xnavdp_policy::config::PolicyError;
use xnavdp_policy::dataset::{CHUNK_LEN, Dataset};
use xnavdp_policy::diffusion::{standard_normal, waypoints_to_network};
use xnavdp_policy::model::{Mode, Policy};
use xnavdp_policy::rank::mean_within_state;

use crate::optim::{Adam, AdamConfig, clip_grad_norm, warmup_then_decay};

/// Hyperparameters of pretraining.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PretrainConfig {
    /// Optimiser steps.
    pub steps: usize,
    /// Samples per step.
    pub batch: usize,
    /// Adam learning rate: linear warm-up to `lr`, then linear decay to `lr_final`.
    pub lr: f64,
    pub lr_final: f64,
    pub warmup: usize,
    /// Global gradient-norm clip.
    pub grad_clip: f64,
    /// Weight of the filtering score's MSE beside the two denoising losses.
    pub score_weight: f64,
    /// What the filtering score regresses (docs/METHOD.md, "Filtering-score labels").
    pub score_loss: ScoreLoss,
    /// τ of [`ScoreLoss::Listwise`], in label units.
    pub score_temperature: f64,
    /// Seeds minibatches, diffusion steps and noise.
    pub seed: u64,
}

impl Default for PretrainConfig {
    fn default() -> Self {
        PretrainConfig {
            steps: 2000,
            batch: 32,
            lr: 1e-3,
            lr_final: 1e-4,
            warmup: 100,
            grad_clip: 5.0,
            score_weight: 1.0,
            score_loss: ScoreLoss::Absolute,
            score_temperature: 0.25,
            seed: 0,
        }
    }
}

/// The filtering score's regression target.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ScoreLoss {
    /// The label itself (NavDP's critic regression).
    Absolute,
    /// The label minus the mean label of its state's candidates, against the score minus
    /// the mean score: inference only ranks one state's samples, so the head need not
    /// spend its capacity on how good the state is.
    WithinState,
    /// Listwise ranking: the cross-entropy of softmax(score) against softmax(label / τ) over
    /// each state's candidates: only the order within a state and how clearly one candidate
    /// beats another count, not the label's scale or a collision's size.
    Listwise,
}

impl PretrainConfig {
    /// The learning rate at `step` (warm-up, then linear decay).
    pub fn lr_at(&self, step: usize) -> f64 {
        warmup_then_decay(self.lr, self.lr_final, self.warmup, self.steps, step)
    }
}

/// Which samples a minibatch holds: a `share` of every batch drawn from the samples at
/// index `from` and later (the DAgger rounds' closed-loop states, a small part of the
/// aggregate), the rest from those before (the expert data); uniform over all of them while
/// either part is empty or `share` is 0.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Draw {
    pub from: usize,
    pub share: f64,
}

impl Draw {
    pub const UNIFORM: Draw = Draw {
        from: 0,
        share: 0.0,
    };

    fn index(&self, len: usize, rng: &mut ChaCha8Rng) -> usize {
        if self.from == 0 || self.from >= len || self.share <= 0.0 {
            return rng.random_range(0..len);
        }
        if rng.random_bool(self.share.min(1.0)) {
            rng.random_range(self.from..len)
        } else {
            rng.random_range(0..self.from)
        }
    }
}

/// The losses of one optimiser step.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StepLoss {
    /// Goal-conditioned plus no-goal denoising MSE (eq. L_dp for both branches).
    pub denoise: f32,
    /// The filtering score's MSE against its labels.
    pub score: f32,
}

#[derive(Debug, thiserror::Error)]
pub enum PretrainError {
    #[error(transparent)]
    Policy(#[from] PolicyError),
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
    #[error("{0}")]
    Data(String),
}

/// One minibatch as tensors.
struct Minibatch {
    /// [B, 1, H, W], metres.
    depth: Tensor,
    /// [B, 2], metres in the robot frame.
    goal: Tensor,
    /// The expert chunks, [B, 24, 2] in network units.
    x0: Tensor,
    /// The scored candidates, [B * M, 24, 2] in network units, sample-major.
    candidates: Tensor,
    /// Their labels, [B * M].
    scores: Tensor,
}

/// Robot-frame waypoints [N, 24, 2] (m) → the network's clipped scaled deltas.
fn to_network(
    flat: Vec<f32>,
    n: usize,
    scale: f64,
    device: &Device,
) -> Result<Tensor, PretrainError> {
    let waypoints = Tensor::from_vec(flat, (n, CHUNK_LEN, 2), device)?;
    Ok(waypoints_to_network(&waypoints, scale)?.clamp(-1f32, 1f32)?)
}

fn minibatch(
    data: &Dataset,
    index: &[usize],
    scale: f64,
    device: &Device,
) -> Result<Minibatch, PretrainError> {
    let (h, w) = (data.height as usize, data.width as usize);
    let b = index.len();
    let m = data.scored_per_sample;
    let mut depth = Vec::with_capacity(b * h * w);
    let mut goal = Vec::with_capacity(b * 2);
    let mut wp: Vec<f32> = Vec::with_capacity(b * CHUNK_LEN * 2);
    let mut cand: Vec<f32> = Vec::with_capacity(b * m * CHUNK_LEN * 2);
    let mut scores = Vec::with_capacity(b * m);
    for &i in index {
        depth.extend(data.depth_m(i));
        goal.extend(data.goals[i]);
        wp.extend(data.waypoints[i].iter().flatten());
        let (chunks, labels) = data.scored(i);
        cand.extend(chunks.iter().flatten().flatten());
        scores.extend_from_slice(labels);
    }
    Ok(Minibatch {
        depth: Tensor::from_vec(depth, (b, 1, h, w), device)?,
        goal: Tensor::from_vec(goal, (b, 2), device)?,
        x0: to_network(wp, b, scale, device)?,
        candidates: to_network(cand, b * m, scale, device)?,
        scores: Tensor::from_vec(scores, b * m, device)?,
    })
}

/// Trains the base path, the encoders and the filtering score of `policy` on `data`; calls
/// `progress(step, loss)` after every step and returns the losses of every step.
pub fn pretrain(
    policy: &Policy,
    data: &Dataset,
    config: &PretrainConfig,
    progress: impl FnMut(usize, StepLoss),
) -> Result<Vec<StepLoss>, PretrainError> {
    let mut trainer = Pretrainer::new(policy, config.clone())?;
    let mut rng = ChaCha8Rng::seed_from_u64(config.seed);
    let losses = trainer.train(data, Draw::UNIFORM, config.steps, &mut rng, progress)?;
    policy.sync_ft_from_base()?;
    Ok(losses)
}

/// Pretraining in stages (the expert round, then DAgger rounds on a growing aggregate): one
/// optimiser and one learning-rate schedule over `config.steps` steps in all.
pub struct Pretrainer<'a> {
    policy: &'a Policy,
    vars: Vec<candle_core::Var>,
    opt: Adam,
    config: PretrainConfig,
    /// Steps taken so far (the schedule's position).
    step: usize,
}

impl<'a> Pretrainer<'a> {
    pub fn new(
        policy: &'a Policy,
        config: PretrainConfig,
    ) -> Result<Pretrainer<'a>, PretrainError> {
        if config.batch == 0 {
            return Err(PretrainError::Data(
                "pretraining needs a batch of at least 1".into(),
            ));
        }
        let vars = policy.trainable_vars(Mode::Pretrain)?;
        let opt = Adam::new(vars.clone(), AdamConfig::default())?;
        Ok(Pretrainer {
            policy,
            vars,
            opt,
            config,
            step: 0,
        })
    }

    /// Steps taken so far.
    pub fn steps_taken(&self) -> usize {
        self.step
    }

    /// The optimiser's moments and the schedule position, for resuming.
    pub fn state(&self) -> (Vec<(String, Tensor)>, u64, usize) {
        let (tensors, t) = self.opt.state("adam.");
        (tensors, t, self.step)
    }

    /// Restores [`Pretrainer::state`].
    pub fn load_state(
        &mut self,
        tensors: &[(String, Tensor)],
        t: u64,
        step: usize,
    ) -> Result<(), PretrainError> {
        self.opt
            .load_state(tensors, "adam.", t)
            .map_err(PretrainError::Data)?;
        self.step = step;
        Ok(())
    }

    /// `steps` more optimiser steps on `data`, samples drawn as `draw` says; samples,
    /// diffusion steps and noise come from `rng` (calls of `n` and `m` steps on one stream
    /// equal one call of `n + m`). Calls `progress(step, loss)` with the
    /// global step after each. The ft decoder is not synced (call
    /// [`Policy::sync_ft_from_base`] before using the policy).
    pub fn train(
        &mut self,
        data: &Dataset,
        draw: Draw,
        steps: usize,
        rng: &mut ChaCha8Rng,
        mut progress: impl FnMut(usize, StepLoss),
    ) -> Result<Vec<StepLoss>, PretrainError> {
        let (policy, config) = (self.policy, &self.config);
        let c = policy.config();
        if data.is_empty() {
            return Err(PretrainError::Data(
                "pretraining needs a non-empty dataset".into(),
            ));
        }
        if (data.width as usize, data.height as usize) != (c.depth_width, c.depth_height) {
            return Err(PretrainError::Data(format!(
                "the dataset's depth is {}x{}, the policy's camera {}x{}",
                data.width, data.height, c.depth_width, c.depth_height
            )));
        }
        let device = policy.device().clone();
        // The nominal robot: pretraining data is embodiment-blind (docs/METHOD.md,
        // Imitation pretraining).
        let ids = Tensor::zeros(config.batch, candle_core::DType::U32, &device)?;
        let mut losses = Vec::with_capacity(steps);
        for _ in 0..steps {
            let index: Vec<usize> = (0..config.batch)
                .map(|_| draw.index(data.len(), rng))
                .collect();
            let batch = minibatch(data, &index, c.action_scale, &device)?;
            // A diffusion step per sample (one per batch made the loss jump between steps).
            let ks: Vec<usize> = (0..config.batch)
                .map(|_| rng.random_range(0..c.diffusion_steps))
                .collect();
            let noise: Vec<f32> = (0..batch.x0.elem_count())
                .map(|_| standard_normal(rng) as f32)
                .collect();
            let eps = Tensor::from_vec(noise, batch.x0.shape(), &device)?;
            let x_k = policy.ddpm().add_noise_rows(&batch.x0, &eps, &ks)?;
            let memory = policy.encode_observation(&batch.depth, Some(&batch.goal))?;
            let with_goal = policy.epsilon_rows(&x_k, &ks, &memory, &ids, false)?;
            let no_goal = policy.epsilon_rows(&x_k, &ks, &memory.without_goal()?, &ids, false)?;
            // Eq. L_dp for both branches on the same samples.
            let denoise =
                ((with_goal - &eps)?.sqr()?.mean_all()? + (no_goal - &eps)?.sqr()?.mean_all()?)?;
            let m = data.scored_per_sample;
            let predicted = policy.score(&memory.repeat_interleave(m)?, &batch.candidates)?;
            let score = score_loss(
                config.score_loss,
                &predicted,
                &batch.scores,
                m,
                config.score_temperature,
            )?;
            let loss = (&denoise + (&score * config.score_weight)?)?;
            let mut grads = loss.backward()?;
            clip_grad_norm(&mut grads, &self.vars, config.grad_clip)?;
            self.opt.step(&grads, config.lr_at(self.step))?;
            let value = StepLoss {
                denoise: denoise.to_scalar::<f32>()?,
                score: score.to_scalar::<f32>()?,
            };
            losses.push(value);
            progress(self.step, value);
            self.step += 1;
        }
        Ok(losses)
    }
}

/// The score loss of predictions against labels, both [B * M] state-major, M per state.
fn score_loss(
    kind: ScoreLoss,
    predicted: &Tensor,
    label: &Tensor,
    m: usize,
    temperature: f64,
) -> candle_core::Result<Tensor> {
    match kind {
        ScoreLoss::Absolute => (predicted - label)?.sqr()?.mean_all(),
        ScoreLoss::WithinState => {
            let r = (predicted - label)?.reshape(((), m))?;
            r.broadcast_sub(&r.mean_keepdim(1)?)?.sqr()?.mean_all()
        }
        ScoreLoss::Listwise => {
            let log_softmax = |x: &Tensor| -> candle_core::Result<Tensor> {
                let max = x.max_keepdim(1)?.detach();
                let shifted = x.broadcast_sub(&max)?;
                shifted.broadcast_sub(&shifted.exp()?.sum_keepdim(1)?.log()?)
            };
            let target = log_softmax(&(label.reshape(((), m))? / temperature)?)?.exp()?;
            let log_p = log_softmax(&predicted.reshape(((), m))?)?;
            (target * log_p)?.sum(1)?.neg()?.mean_all()
        }
    }
}

/// Hyperparameters of a filtering-score fit (docs/METHOD.md, "Filtering-score fit"): the
/// score alone trained on many of the policy's own samples per state, the encoders frozen.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ScoreFitConfig {
    pub steps: usize,
    /// States per step (each with all its scored candidates).
    pub batch: usize,
    pub lr: f64,
    pub lr_final: f64,
    pub warmup: usize,
    pub grad_clip: f64,
    pub loss: ScoreLoss,
    /// τ of [`ScoreLoss::Listwise`], in label units.
    pub temperature: f64,
    /// The share of states kept out of the fit to measure it on.
    pub validation: f64,
    /// Measure on the kept-out states every this many steps (and before the first).
    pub validate_every: usize,
    /// Seeds the kept-out states and the minibatches.
    pub seed: u64,
}

impl Default for ScoreFitConfig {
    fn default() -> Self {
        ScoreFitConfig {
            steps: 3000,
            batch: 32,
            lr: 3e-4,
            lr_final: 3e-5,
            warmup: 100,
            grad_clip: 5.0,
            loss: ScoreLoss::Listwise,
            temperature: 0.25,
            validation: 0.05,
            validate_every: 250,
            seed: 0,
        }
    }
}

/// What a fit did: the loss of every step, and at every measurement (step, mean Spearman ρ
/// between the score and the label over each kept-out state's candidates).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct ScoreFit {
    pub losses: Vec<f32>,
    pub validation: Vec<(usize, f64)>,
}

/// Trains only the filtering score of `policy` on `data`'s scored candidates, the
/// observation encoding detached (the policy's samples stay exactly what they were); calls
/// `progress(step, loss, ρ)` after every step, ρ at the steps that measured it.
pub fn fit_score(
    policy: &Policy,
    data: &Dataset,
    config: &ScoreFitConfig,
    mut progress: impl FnMut(usize, f32, Option<f64>),
) -> Result<ScoreFit, PretrainError> {
    let c = policy.config();
    if data.is_empty() || config.batch == 0 || config.validate_every == 0 {
        return Err(PretrainError::Data(
            "a score fit needs a non-empty dataset and a batch and validate_every of at least 1"
                .into(),
        ));
    }
    if !(0.0..1.0).contains(&config.validation) {
        return Err(PretrainError::Data(format!(
            "the validation share {} must lie in [0, 1)",
            config.validation
        )));
    }
    if (data.width as usize, data.height as usize) != (c.depth_width, c.depth_height) {
        return Err(PretrainError::Data(format!(
            "the dataset's depth is {}x{}, the policy's camera {}x{}",
            data.width, data.height, c.depth_width, c.depth_height
        )));
    }
    let vars = policy.trainable_vars(Mode::Score)?;
    let mut opt = Adam::new(vars.clone(), AdamConfig::default())?;
    let device = policy.device().clone();
    let mut rng = ChaCha8Rng::seed_from_u64(config.seed);
    let mut order: Vec<usize> = (0..data.len()).collect();
    order.shuffle(&mut rng);
    let kept = ((data.len() as f64 * config.validation) as usize).min(data.len() - 1);
    let (kept, train) = order.split_at(kept);
    let m = data.scored_per_sample;
    let scores_of = |index: &[usize]| -> Result<Tensor, PretrainError> {
        let batch = minibatch(data, index, c.action_scale, &device)?;
        let memory = policy
            .encode_observation(&batch.depth, Some(&batch.goal))?
            .detach();
        Ok(policy.score(&memory.repeat_interleave(m)?, &batch.candidates)?)
    };
    let measure = || -> Result<Option<f64>, PretrainError> {
        if kept.is_empty() {
            return Ok(None);
        }
        let (mut predicted, mut labels) = (Vec::new(), Vec::new());
        for part in kept.chunks(config.batch) {
            predicted.extend(
                scores_of(part)?
                    .to_vec1::<f32>()?
                    .into_iter()
                    .map(f64::from),
            );
            labels.extend(
                part.iter()
                    .flat_map(|&i| data.scored(i).1.iter().map(|&l| f64::from(l))),
            );
        }
        Ok(Some(mean_within_state(&predicted, &labels, m).0))
    };
    let mut fit = ScoreFit::default();
    if let Some(rho) = measure()? {
        fit.validation.push((0, rho));
    }
    for step in 0..config.steps {
        let index: Vec<usize> = (0..config.batch)
            .map(|_| train[rng.random_range(0..train.len())])
            .collect();
        let predicted = scores_of(&index)?;
        let labels: Vec<f32> = index
            .iter()
            .flat_map(|&i| data.scored(i).1.to_vec())
            .collect();
        let labels = Tensor::from_vec(labels, index.len() * m, &device)?;
        let loss = score_loss(config.loss, &predicted, &labels, m, config.temperature)?;
        let mut grads = loss.backward()?;
        clip_grad_norm(&mut grads, &vars, config.grad_clip)?;
        let lr = warmup_then_decay(
            config.lr,
            config.lr_final,
            config.warmup,
            config.steps,
            step,
        );
        opt.step(&grads, lr)?;
        let value = loss.to_scalar::<f32>()?;
        fit.losses.push(value);
        let rho = if (step + 1) % config.validate_every == 0 || step + 1 == config.steps {
            let rho = measure()?;
            if let Some(r) = rho {
                fit.validation.push((step + 1, r));
            }
            rho
        } else {
            None
        };
        progress(step, value, rho);
    }
    Ok(fit)
}

#[cfg(test)]
mod tests {
    use super::*;
    use xnavdp_policy::config::PolicyConfig;
    use xnavdp_policy::dataset::SCORE_CANDIDATES;

    /// A tiny synthetic dataset: a wall at a distance that sets how far the straight label
    /// goes, so depth and label are related and the loss can fall; candidates are the label
    /// bent sideways, scored by how far they bend.
    fn synthetic(n: usize, config: &PolicyConfig) -> Dataset {
        let (w, h) = (config.depth_width as u32, config.depth_height as u32);
        let mut data = Dataset::new(w, h);
        for i in 0..n {
            let d = 1.0 + (i % 4) as f32;
            data.depth_mm
                .extend(std::iter::repeat_n((d * 1000.0) as u16, (w * h) as usize));
            data.goals.push([d, 0.0]);
            let mut wp = [[0.0f32; 2]; CHUNK_LEN];
            for (k, p) in wp.iter_mut().enumerate() {
                *p = [0.02 * d * (k + 1) as f32, 0.0];
            }
            data.waypoints.push(wp);
            for j in 0..SCORE_CANDIDATES {
                let bend = 0.01 * j as f32;
                let mut c = wp;
                for (k, p) in c.iter_mut().enumerate() {
                    p[1] = bend * (k + 1) as f32;
                }
                data.candidates.push(c);
                data.scores.push(1.0 - j as f32 * d / 4.0);
            }
        }
        data
    }

    #[test]
    fn a_draw_takes_its_share_from_the_later_samples() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let draw = Draw {
            from: 900,
            share: 0.5,
        };
        let later = (0..4000)
            .filter(|_| draw.index(1000, &mut rng) >= 900)
            .count();
        assert!(
            (1800..2200).contains(&later),
            "{later} of 4000 from the later part"
        );
        // Without a later part, or with no share, every sample is equally likely.
        for d in [Draw { from: 1000, ..draw }, Draw::UNIFORM] {
            let later = (0..4000).filter(|_| d.index(1000, &mut rng) >= 900).count();
            assert!((300..500).contains(&later), "{later} of 4000 uniform");
        }
    }

    #[test]
    fn the_within_state_loss_ignores_a_states_offset_and_sees_its_order() {
        let m = SCORE_CANDIDATES;
        let residual = |r: Vec<f32>| Tensor::from_vec(r, 2 * m, &Device::Cpu).unwrap();
        let loss = |kind, r: Vec<f32>| {
            score_loss(kind, &residual(r), &residual(vec![0.0; 2 * m]), m, 0.25)
                .unwrap()
                .to_scalar::<f32>()
                .unwrap()
        };
        // Every candidate of the first state scored 3 too high, of the second 1 too low: the
        // order is right, only the states' levels are off.
        let offset: Vec<f32> = (0..2 * m).map(|i| if i < m { 3.0 } else { -1.0 }).collect();
        assert_eq!(loss(ScoreLoss::WithinState, offset.clone()), 0.0);
        assert!((loss(ScoreLoss::Absolute, offset) - 5.0).abs() < 1e-6);
        // One candidate 1 too high: its state's mean moves by 1/M.
        let mut one = vec![0.0f32; 2 * m];
        one[0] = 1.0;
        let want =
            ((1.0 - 1.0 / m as f32).powi(2) + (m - 1) as f32 / (m * m) as f32) / (2 * m) as f32;
        assert!((loss(ScoreLoss::WithinState, one) - want).abs() < 1e-6);
    }

    #[test]
    fn the_schedule_warms_up_then_decays() {
        let c = PretrainConfig {
            steps: 100,
            warmup: 10,
            lr: 1.0,
            lr_final: 0.1,
            ..Default::default()
        };
        assert!((c.lr_at(0) - 0.1).abs() < 1e-12 && (c.lr_at(9) - 1.0).abs() < 1e-12);
        assert!((c.lr_at(10) - 1.0).abs() < 1e-12 && (c.lr_at(99) - 0.11).abs() < 1e-9);
        assert!((c.lr_at(500) - 0.1).abs() < 1e-12);
    }

    #[test]
    fn pretraining_on_a_tiny_dataset_drives_the_loss_down_and_keeps_ft_equal_to_base() {
        let config = PolicyConfig::tiny();
        let policy = Policy::new(config.clone(), &Device::Cpu).unwrap();
        let data = synthetic(8, &config);
        let train = PretrainConfig {
            steps: 300,
            batch: 8,
            lr: 3e-3,
            lr_final: 3e-4,
            warmup: 20,
            ..Default::default()
        };
        let losses = pretrain(&policy, &data, &train, |_, _| {}).unwrap();
        let mean =
            |s: &[StepLoss], f: fn(&StepLoss) -> f32| s.iter().map(f).sum::<f32>() / s.len() as f32;
        let (head, tail) = (&losses[..20], &losses[losses.len() - 20..]);
        let (first, last) = (mean(head, |l| l.denoise), mean(tail, |l| l.denoise));
        assert!(last < first / 10.0, "denoising loss {first} -> {last}");
        let (first, last) = (mean(head, |l| l.score), mean(tail, |l| l.score));
        assert!(last < first / 10.0, "score loss {first} -> {last}");
        let vars = policy.varmap().data().lock().unwrap();
        for (name, var) in vars.iter().filter(|(n, _)| n.starts_with("base.")) {
            let ft = &vars[&name.replacen("base.", "ft.", 1)];
            let diff = (var.as_tensor() - ft.as_tensor())
                .unwrap()
                .abs()
                .unwrap()
                .max_all()
                .unwrap();
            assert_eq!(diff.to_scalar::<f32>().unwrap(), 0.0, "{name}");
        }
    }

    #[test]
    fn training_continued_from_a_saved_state_and_stream_position_equals_one_go() {
        let config = PolicyConfig::tiny();
        let data = synthetic(8, &config);
        let train = PretrainConfig {
            steps: 6,
            batch: 4,
            warmup: 2,
            ..Default::default()
        };
        let values = |policy: &Policy| -> Vec<(String, Vec<f32>)> {
            let vars = policy.varmap().data().lock().unwrap();
            let mut v: Vec<_> = vars
                .iter()
                .map(|(n, var)| {
                    let t = var.as_tensor().flatten_all().unwrap();
                    (n.clone(), t.to_vec1::<f32>().unwrap())
                })
                .collect();
            v.sort_by(|a, b| a.0.cmp(&b.0));
            v
        };
        let new = || Policy::new(config.clone(), &Device::Cpu).unwrap();
        let whole = new();
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        let all = Pretrainer::new(&whole, train.clone())
            .unwrap()
            .train(&data, Draw::UNIFORM, 6, &mut rng, |_, _| {})
            .unwrap();
        // Stopped after 2 steps; its weights, optimiser state and stream position go into
        // a new policy, trainer and generator, as `--resume` does from its files.
        let stopped = new();
        let mut trainer = Pretrainer::new(&stopped, train.clone()).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        let mut losses = trainer
            .train(&data, Draw::UNIFORM, 2, &mut rng, |_, _| {})
            .unwrap();
        let (moments, t, step) = trainer.state();
        let position = rng.get_word_pos();
        let resumed = new();
        {
            let from = stopped.varmap().data().lock().unwrap();
            let to = resumed.varmap().data().lock().unwrap();
            for (name, var) in to.iter() {
                var.set(from[name].as_tensor()).unwrap();
            }
        }
        let mut trainer = Pretrainer::new(&resumed, train).unwrap();
        trainer.load_state(&moments, t, step).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        rng.set_word_pos(position);
        let mut steps = Vec::new();
        losses.extend(
            trainer
                .train(&data, Draw::UNIFORM, 4, &mut rng, |s, _| steps.push(s))
                .unwrap(),
        );
        assert_eq!(steps, [2, 3, 4, 5]);
        assert_eq!(losses, all);
        assert_eq!(values(&resumed), values(&whole));
        assert_ne!(
            values(&resumed),
            values(&new()),
            "training moved the weights"
        );
    }

    /// `n` states of `m` candidates bent by a random amount each; the label prefers the
    /// least bent where the depth says a wall is near (d = 1), the most bent elsewhere, so
    /// ranking them needs the state.
    fn ranked(n: usize, m: usize, config: &PolicyConfig) -> Dataset {
        let (w, h) = (config.depth_width as u32, config.depth_height as u32);
        let mut data = Dataset::with_scored(w, h, m);
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        for i in 0..n {
            let d = if i % 2 == 0 { 1.0 } else { 4.0 };
            data.depth_mm
                .extend(std::iter::repeat_n((d * 1000.0) as u16, (w * h) as usize));
            data.goals.push([2.0, 0.0]);
            let mut wp = [[0.0f32; 2]; CHUNK_LEN];
            for (k, p) in wp.iter_mut().enumerate() {
                *p = [0.08 * (k + 1) as f32, 0.0];
            }
            data.waypoints.push(wp);
            for _ in 0..m {
                let bend: f32 = rng.random_range(-0.04..0.04);
                let mut c = wp;
                for (k, p) in c.iter_mut().enumerate() {
                    p[1] = bend * (k + 1) as f32;
                }
                data.candidates.push(c);
                data.scores
                    .push(if d < 2.0 { -bend.abs() } else { bend.abs() } * 10.0);
            }
        }
        data
    }

    #[test]
    fn a_score_fit_learns_the_order_and_changes_nothing_but_the_score() {
        let config = PolicyConfig::tiny();
        let policy = Policy::new(config.clone(), &Device::Cpu).unwrap();
        let before: Vec<(String, Tensor)> = {
            let vars = policy.varmap().data().lock().unwrap();
            vars.iter()
                .map(|(n, v)| (n.clone(), v.as_tensor().copy().unwrap()))
                .collect()
        };
        let data = ranked(64, 6, &config);
        let fit_config = ScoreFitConfig {
            steps: 300,
            batch: 8,
            lr: 3e-3,
            lr_final: 3e-4,
            warmup: 20,
            validation: 0.25,
            validate_every: 100,
            ..ScoreFitConfig::default()
        };
        let mut measured = Vec::new();
        let fit = fit_score(&policy, &data, &fit_config, |step, _, rho| {
            if let Some(r) = rho {
                measured.push((step + 1, r));
            }
        })
        .unwrap();
        assert_eq!(fit.losses.len(), 300);
        assert_eq!(fit.validation[1..], measured[..]);
        assert_eq!(fit.validation.len(), 4);
        let (start, end) = (fit.validation[0].1, fit.validation[3].1);
        assert!(start.abs() < 0.5 && end > 0.8, "ρ {start} -> {end}");
        let vars = policy.varmap().data().lock().unwrap();
        for (name, old) in &before {
            let diff = (vars[name].as_tensor() - old)
                .unwrap()
                .abs()
                .unwrap()
                .max_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap();
            if name.starts_with("score.") {
                continue;
            }
            assert_eq!(diff, 0.0, "{name} changed");
        }
        let moved = before
            .iter()
            .filter(|(n, _)| n.starts_with("score."))
            .any(|(n, old)| {
                (vars[n].as_tensor() - old)
                    .unwrap()
                    .abs()
                    .unwrap()
                    .max_all()
                    .unwrap()
                    .to_scalar::<f32>()
                    .unwrap()
                    > 0.0
            });
        assert!(moved, "the score did not train");
        drop(vars);
        let bad = ScoreFitConfig {
            validation: 1.0,
            ..fit_config
        };
        assert!(fit_score(&policy, &data, &bad, |_, _, _| ()).is_err());
    }

    #[test]
    fn the_listwise_loss_is_the_cross_entropy_of_the_two_softmaxes() {
        let t = |v: Vec<f32>| Tensor::from_vec(v, 4, &Device::Cpu).unwrap();
        let loss = |p: Vec<f32>, l: Vec<f32>| {
            score_loss(ScoreLoss::Listwise, &t(p), &t(l), 2, 0.5)
                .unwrap()
                .to_scalar::<f32>()
                .unwrap()
        };
        // Per state: target softmax(l / 0.5), loss −Σ target · log softmax(p).
        let want = |p: [f32; 2], l: [f32; 2]| {
            let e = [(l[0] / 0.5).exp(), (l[1] / 0.5).exp()];
            let q = [e[0] / (e[0] + e[1]), e[1] / (e[0] + e[1])];
            let z = (p[0].exp() + p[1].exp()).ln();
            -(q[0] * (p[0] - z) + q[1] * (p[1] - z))
        };
        let got = loss(vec![0.0, 1.0, 3.0, -2.0], vec![1.0, 0.0, 0.5, 0.5]);
        let expected = (want([0.0, 1.0], [1.0, 0.0]) + want([3.0, -2.0], [0.5, 0.5])) / 2.0;
        assert!((got - expected).abs() < 1e-5, "{got} vs {expected}");
        // A shift of a state's scores or labels changes nothing; the right order costs less.
        let shifted = loss(vec![10.0, 11.0, 0.0, -5.0], vec![1.0, 0.0, 9.5, 9.5]);
        assert!((got - shifted).abs() < 1e-4, "{got} vs {shifted}");
        assert!(
            loss(vec![2.0, 0.0, 0.0, 0.0], vec![1.0, 0.0, 0.0, 0.0])
                < loss(vec![0.0, 2.0, 0.0, 0.0], vec![1.0, 0.0, 0.0, 0.0])
        );
    }

    #[test]
    fn mismatched_data_is_refused() {
        let config = PolicyConfig::default();
        let policy = Policy::new(config.clone(), &Device::Cpu).unwrap();
        let mut data = synthetic(2, &config);
        data.width += 1;
        let e = pretrain(&policy, &data, &PretrainConfig::default(), |_, _| {}).unwrap_err();
        assert!(e.to_string().contains("depth"), "{e}");
    }
}
