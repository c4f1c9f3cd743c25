//! The GQRM actor update (paper Sec. "GQRM", docs/METHOD.md §4) and its two baselines, run on
//! the learner's shards. For every sampled state s of every shard:
//!
//!   1. G(s): N perturbed candidates a0 of the current policy (no gradient), q = min(Q1, Q2)
//!   2. z = clip(c (q − Q̄_G(s)) / (σ_G(s) + ε), −h, h)                     (eq. group_q)
//!   3. w = exp(z / λ) for the top-k candidates by q with z > 0, else 0
//!   4. L = Σ_{k < 6} Σ w ‖ε_ft(√ᾱ_k a0 + √(1 − ᾱ_k) ε, k, s, e) − ε‖² / (S · k_top)
//!      (eq. weighted_rsm)
//!
//! one noise ε per candidate shared by the six steps, gradients only into the ft decoder
//! and the embodiment modules, averaged across shards (DDP), clipped, Adam.
//!
//! DPMD-original (eq. dpmd) normalises q across the whole minibatch instead of within the
//! state's group and rescales the weights to mean 1 over the minibatch, so a hard state whose
//! candidates all score below the minibatch mean gets no weight. SFT keeps k random
//! candidates of each state with weight 1: the same data and update without Q.
//!
//! The learned temperature minimises the dual (MPO/REPS) on the scores it weights,
//!   g(λ) = λ ε_KL + λ mean_s log mean_j exp(z_sj / λ),
//! one gradient step on log λ per actor update; the fixed temperature stays put.

use candle_core::backprop::GradStore;
use candle_core::{Tensor, Var};
use rand::Rng;
use rand::SeedableRng;
use rand::seq::index;
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use xnavdp_policy::config::{ConfigError, PolicyError};
use xnavdp_policy::cost_to_go;
use xnavdp_policy::critic::TwinCritic;
use xnavdp_policy::diffusion::standard_normal;
use xnavdp_policy::memory::Memory;
use xnavdp_policy::model::{Mode, Policy};
use xnavdp_policy::perturb::{PerturbConfig, chunks_of, network_units, perturbed_candidates};
use xnavdp_policy::sample::sample;
use xnavdp_shm_protocol::{CHUNK_LEN, Transition};

use crate::critic_update::{observation, patches};
use crate::optim::{Adam, clip_grad_norm, linear_decay, mean_gradients};
use crate::replay::Shard;

/// Which actor update.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Method {
    /// Group-normalised Q-weighted score matching (the paper's method).
    Gqrm,
    /// DPMD-original: the same update with minibatch-wide normalisation.
    Dpmd,
    /// The same candidates and update with uniform weights.
    Sft,
}

impl Method {
    pub const ALL: [Method; 3] = [Method::Gqrm, Method::Dpmd, Method::Sft];

    pub fn name(self) -> &'static str {
        match self {
            Method::Gqrm => "gqrm",
            Method::Dpmd => "dpmd",
            Method::Sft => "sft",
        }
    }

    pub fn parse(name: &str) -> Option<Method> {
        Method::ALL.into_iter().find(|m| m.name() == name)
    }
}

/// The dispersion GQRM divides by.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Dispersion {
    /// σ_G(s), the group's own standard deviation (paper main text).
    Group,
    /// The standard deviation over the whole minibatch (paper appendix, reference code,
    /// which uses c = 2 with it).
    Minibatch,
}

/// Whether λ is learned by the dual or fixed.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum TemperatureMode {
    Learned,
    Fixed,
}

/// What the actor update's candidates are drawn as.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Targets {
    /// Perturbed as the actors explore (docs/METHOD.md §4).
    Explore,
    /// The policy's own goal-conditioned samples, unperturbed (our diagnostic option: the
    /// actors still explore with the perturbation, the update reweights only the policy's
    /// samples).
    Unperturbed,
    /// The goal samples of the frozen policy the update started from, unperturbed: the
    /// score chooses among chunks as varied as the base's however the policy has narrowed
    /// (docs/METHOD.md §4, "Targets").
    Base,
}

/// What scores the candidates the update reweights.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ActorScore {
    /// min(Q1, Q2) of the learned critics (the paper).
    Critic,
    /// The privileged cost-to-go patch's [`xnavdp_policy::cost_to_go::chunk_score`] instead of
    /// a learned critic: a training-only teacher (docs/METHOD.md §4, "Privileged score").
    CostToGo,
}

/// Hyperparameters of the actor update (docs/METHOD.md §3–§4 values as defaults).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct GqrmConfig {
    pub method: Method,
    /// Perturbed candidates per state (64).
    pub candidates: usize,
    /// Goal and no-goal samples per state that the candidates perturb (64: one pair each).
    pub samples: usize,
    /// States per shard per actor update (24).
    pub states: usize,
    pub dispersion: Dispersion,
    /// c and h of eq. group_q, ε of its denominator.
    pub score_scale: f64,
    pub score_clip: f64,
    pub score_eps: f64,
    /// Candidates kept per state (5).
    pub top_k: usize,
    pub temperature_mode: TemperatureMode,
    /// λ: the fixed value, or the learned one's start.
    pub temperature: f64,
    /// The learned λ stays in this range.
    pub temperature_range: [f64; 2],
    /// ε_KL of the dual and the step size on log λ.
    pub kl_epsilon: f64,
    pub temperature_lr: f64,
    /// Adam learning rate, linear from `lr` to `lr_final` over `lr_decay_updates` actor updates.
    pub lr: f64,
    pub lr_final: f64,
    pub lr_decay_updates: u64,
    pub grad_clip: f64,
    /// Critic updates before the first actor update (100), then one every `actor_every`.
    pub critic_only_updates: u64,
    pub actor_every: u64,
    pub targets: Targets,
    /// Under `targets = "base"`: every this many actor updates the frozen start becomes a
    /// copy of the policy, so the next candidates are the distilled policy's (expert
    /// iteration; 0 = never, the start stays the run's pretrained policy). An anchor, if on,
    /// follows the start.
    pub base_refresh: u64,
    pub score: ActorScore,
    /// β_anchor: weight of the trust region toward the frozen starting policy, β ‖ε_ft(x_k)
    /// − ε_start(x_k)‖² on the same noised candidates as the loss (0 = off, the paper).
    pub anchor: f64,
}

impl Default for GqrmConfig {
    fn default() -> Self {
        GqrmConfig {
            method: Method::Gqrm,
            candidates: 64,
            samples: 64,
            states: 24,
            dispersion: Dispersion::Group,
            score_scale: 1.0,
            score_clip: 3.0,
            score_eps: 1e-6,
            top_k: 5,
            temperature_mode: TemperatureMode::Learned,
            temperature: 1.0,
            temperature_range: [0.05, 20.0],
            kl_epsilon: 0.1,
            temperature_lr: 0.05,
            lr: 2e-5,
            lr_final: 1e-5,
            lr_decay_updates: 10_000,
            grad_clip: 5.0,
            critic_only_updates: 100,
            actor_every: 2,
            anchor: 0.0,
            targets: Targets::Explore,
            base_refresh: 0,
            score: ActorScore::Critic,
        }
    }
}

impl GqrmConfig {
    pub fn lr_at(&self, update: u64) -> f64 {
        linear_decay(
            self.lr,
            self.lr_final,
            update as f64,
            self.lr_decay_updates as f64,
        )
    }

    /// Whether the critic update numbered `update` (1-based) is followed by an actor update.
    pub fn actor_after(&self, update: u64) -> bool {
        update > self.critic_only_updates
            && (update - self.critic_only_updates).is_multiple_of(self.actor_every.max(1))
    }

    /// Whether the sizes are positive and the ranges ordered (keys as in config.toml).
    pub fn validate(&self) -> Result<(), ConfigError> {
        let bad =
            |key: &str, rule: String| Err(ConfigError::new(format!("learner.actor.{key}"), rule));
        for (key, n) in [
            ("candidates", self.candidates),
            ("samples", self.samples),
            ("states", self.states),
            ("top_k", self.top_k),
        ] {
            if n == 0 {
                return bad(key, "must be at least 1".into());
            }
        }
        if self.top_k > self.candidates {
            return bad(
                "top_k",
                format!(
                    "{} exceeds the {} candidates per state",
                    self.top_k, self.candidates
                ),
            );
        }
        let [lo, hi] = self.temperature_range;
        if !(lo > 0.0 && lo <= hi) {
            return bad(
                "temperature_range",
                format!("must be positive and ordered, got {lo}..{hi}"),
            );
        }
        if !(lo..=hi).contains(&self.temperature) {
            return bad(
                "temperature",
                format!(
                    "{} must lie in temperature_range {lo}..{hi}",
                    self.temperature
                ),
            );
        }
        for (key, v) in [
            ("score_scale", self.score_scale),
            ("score_clip", self.score_clip),
            ("score_eps", self.score_eps),
        ] {
            if v.is_nan() || v <= 0.0 {
                return bad(key, format!("must be positive, got {v}"));
            }
        }
        if !(self.anchor >= 0.0 && self.anchor.is_finite()) {
            return bad(
                "anchor",
                format!("must be a finite weight >= 0, got {}", self.anchor),
            );
        }
        if self.base_refresh > 0 && self.targets != Targets::Base {
            return bad("base_refresh", "needs targets = \"base\"".into());
        }
        Ok(())
    }
}

/// What the actor updates of one round measured (means over updates and shards).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct ActorStats {
    /// Actor updates taken in the round.
    pub updates: u64,
    pub loss: f64,
    pub grad_norm: f64,
    /// λ after the round and the dual's value.
    pub temperature: f64,
    pub dual: f64,
    /// Mean q of the candidates, mean within-group std (the candidates' spread) and mean gap
    /// between a group's best and its mean.
    pub q_mean: f64,
    pub q_spread: f64,
    pub q_best_gap: f64,
    /// Candidates with positive weight per state, and the fraction of states with none.
    pub kept: f64,
    pub empty_states: f64,
    /// The share of candidates that end behind the robot, among all and among the weighted
    /// ones: a critic that tells reversed chunks from forward ones keeps them at another
    /// rate than the perturbation makes them.
    pub backward_all: f64,
    pub backward_kept: f64,
    /// Mean path length (m) of the candidates, among all and among the weighted ones: a
    /// critic that prefers short chunks shows here before the robot stops moving.
    pub length_all: f64,
    pub length_kept: f64,
    /// The anchor's term of the loss (included in `loss`; 0 when off).
    pub anchor: f64,
}

impl ActorStats {
    /// Field-wise sum of the per-update means (and of the update counts); λ is the newest.
    pub fn add(&mut self, o: &ActorStats) {
        self.updates += o.updates;
        self.loss += o.loss;
        self.grad_norm += o.grad_norm;
        self.temperature = o.temperature;
        self.dual += o.dual;
        self.q_mean += o.q_mean;
        self.q_spread += o.q_spread;
        self.q_best_gap += o.q_best_gap;
        self.kept += o.kept;
        self.empty_states += o.empty_states;
        self.backward_all += o.backward_all;
        self.backward_kept += o.backward_kept;
        self.length_all += o.length_all;
        self.length_kept += o.length_kept;
        self.anchor += o.anchor;
    }

    /// The mean over the `updates` summed by [`ActorStats::add`].
    pub fn mean(self) -> ActorStats {
        let n = self.updates.max(1) as f64;
        ActorStats {
            updates: self.updates,
            loss: self.loss / n,
            grad_norm: self.grad_norm / n,
            temperature: self.temperature,
            dual: self.dual / n,
            q_mean: self.q_mean / n,
            q_spread: self.q_spread / n,
            q_best_gap: self.q_best_gap / n,
            kept: self.kept / n,
            empty_states: self.empty_states / n,
            backward_all: self.backward_all / n,
            backward_kept: self.backward_kept / n,
            length_all: self.length_all / n,
            length_kept: self.length_kept / n,
            anchor: self.anchor / n,
        }
    }
}

fn mean_std(values: impl Iterator<Item = f64> + Clone) -> (f64, f64) {
    let n = values.clone().count().max(1) as f64;
    let mean = values.clone().sum::<f64>() / n;
    let var = values.map(|v| (v - mean).powi(2)).sum::<f64>() / n;
    (mean, var.sqrt())
}

/// z for every candidate of every state (eq. group_q; DPMD: minibatch statistics).
pub fn normalised_scores(q: &[Vec<f32>], c: &GqrmConfig) -> Vec<Vec<f64>> {
    let all = q.iter().flatten().map(|&v| f64::from(v));
    let (batch_mean, batch_std) = mean_std(all);
    q.iter()
        .map(|group| {
            let values = group.iter().map(|&v| f64::from(v));
            let (group_mean, group_std) = mean_std(values.clone());
            let (centre, spread) = match (c.method, c.dispersion) {
                (Method::Dpmd, _) => (batch_mean, batch_std),
                (_, Dispersion::Group) => (group_mean, group_std),
                (_, Dispersion::Minibatch) => (group_mean, batch_std),
            };
            values
                .map(|v| {
                    (c.score_scale * (v - centre) / (spread + c.score_eps))
                        .clamp(-c.score_clip, c.score_clip)
                })
                .collect()
        })
        .collect()
}

/// The candidates' weights: exp(z / λ) for the top-k by q with z > 0 (DPMD: then rescaled
/// to mean 1 over the minibatch's S·k slots); SFT: 1 for k random candidates per state.
pub fn candidate_weights<R: Rng>(
    q: &[Vec<f32>],
    z: &[Vec<f64>],
    temperature: f64,
    c: &GqrmConfig,
    rng: &mut R,
) -> Vec<Vec<f64>> {
    let mut w: Vec<Vec<f64>> = q
        .iter()
        .zip(z)
        .map(|(qs, zs)| {
            let k = c.top_k.min(qs.len());
            let mut out = vec![0.0; qs.len()];
            if c.method == Method::Sft {
                for j in index::sample(rng, qs.len(), k) {
                    out[j] = 1.0;
                }
                return out;
            }
            let mut order: Vec<usize> = (0..qs.len()).collect();
            order.sort_by(|&a, &b| qs[b].total_cmp(&qs[a]));
            for &j in order.iter().take(k) {
                if zs[j] > 0.0 {
                    out[j] = (zs[j] / temperature).exp();
                }
            }
            out
        })
        .collect();
    if c.method == Method::Dpmd {
        let total: f64 = w.iter().flatten().sum();
        let slots = (w.len() * c.top_k) as f64;
        if total > 0.0 {
            for x in w.iter_mut().flatten() {
                *x *= slots / total;
            }
        }
    }
    w
}

/// The dual g(λ) = λ ε_KL + λ mean_s log mean_j exp(z_sj / λ) and its derivative in log λ.
pub fn temperature_dual(z: &[Vec<f64>], temperature: f64, kl_epsilon: f64) -> (f64, f64) {
    let lambda = temperature;
    let (mut lse_sum, mut expect_sum) = (0.0, 0.0);
    for group in z.iter().filter(|g| !g.is_empty()) {
        let scaled: Vec<f64> = group.iter().map(|v| v / lambda).collect();
        let m = scaled.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        let e: Vec<f64> = scaled.iter().map(|s| (s - m).exp()).collect();
        let sum: f64 = e.iter().sum();
        lse_sum += m + (sum / group.len() as f64).ln();
        // Σ_j softmax_j z_j / λ
        expect_sum += e.iter().zip(&scaled).map(|(p, s)| p * s).sum::<f64>() / sum;
    }
    let groups = z.iter().filter(|g| !g.is_empty()).count().max(1) as f64;
    let (lse, expect) = (lse_sum / groups, expect_sum / groups);
    let value = lambda * (kl_epsilon + lse);
    // dg/dλ = ε_KL + mean lse − mean E_softmax[z / λ]; d/dlog λ = λ dg/dλ.
    (value, lambda * (kl_epsilon + lse - expect))
}

/// What [`Groups::shapes`] measures of one candidate.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Shape {
    pub behind: bool,
    pub length_m: f64,
    /// Straight-line distance (m) from the robot to the chunk's end.
    pub reach_m: f64,
}

impl Shape {
    /// The shape of one chunk of per-step deltas in network units.
    pub fn of(deltas: &[Vec<f32>], scale: f64) -> Shape {
        let end = deltas.iter().fold([0.0f64; 2], |e, d| {
            [e[0] + f64::from(d[0]), e[1] + f64::from(d[1])]
        });
        Shape {
            behind: end[0] < 0.0,
            reach_m: end[0].hypot(end[1]) / scale,
            length_m: deltas
                .iter()
                .map(|d| f64::from(d[0]).hypot(f64::from(d[1])))
                .sum::<f64>()
                / scale,
        }
    }
}

/// One shard's candidate groups: S states with N candidates each.
pub struct Groups {
    /// The states' encoded observations (detached), S rows.
    pub memory: Memory,
    pub embodiments: Vec<u32>,
    /// Candidates in network units, [S · N, H, 2], state-major.
    pub x0: Tensor,
    pub candidates: usize,
}

/// N candidates for each state of `states`: samples of `sampler` (the current policy, or
/// the frozen start under [`Targets::Base`]) perturbed by `perturb`, with the states
/// encoded by `policy`, the one the loss trains.
pub fn draw_groups(
    policy: &Policy,
    sampler: &Policy,
    states: &[&Transition],
    c: &GqrmConfig,
    perturb: &PerturbConfig,
    seed: u64,
) -> Result<Groups, PolicyError> {
    let device = policy.device();
    let (depth, goal) = observation(states, device)?;
    let embodiments: Vec<u32> = states.iter().map(|t| t.header.embodiment).collect();
    // Kept-as-drawn candidates leave the no-goal partners unread: half the sampling under
    // `targets = "base"`.
    let n_nogoal = if perturb.reads_nogoal() { c.samples } else { 0 };
    let s = sample(
        sampler,
        &depth,
        &goal,
        &embodiments,
        c.samples,
        n_nogoal,
        seed,
    )?;
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x9e37_79b9);
    let goal_chunks = chunks_of(&s.goal)?;
    let nogoal_chunks = match n_nogoal {
        0 => None,
        _ => Some(chunks_of(&s.nogoal)?),
    };
    // Without partners the goal samples stand in: the perturbation does not read them.
    let groups = perturbed_candidates(
        &goal_chunks,
        nogoal_chunks.as_ref().unwrap_or(&goal_chunks),
        c.candidates,
        perturb,
        &mut rng,
    );
    let scale = policy.config().action_scale;
    let flat: Vec<f32> = groups
        .iter()
        .flatten()
        .flat_map(|ch| network_units::<CHUNK_LEN>(ch, scale))
        .flatten()
        .collect();
    let x0 = Tensor::from_vec(flat, (states.len() * c.candidates, CHUNK_LEN, 2), device)?;
    // The sampler's encoding when it is the policy itself (encoding again would give the
    // same values); a frozen start's is its own.
    let memory = if std::ptr::eq(policy, sampler) {
        s.memory
    } else {
        policy.encode_observation(&depth, Some(&goal))?
    };
    let memory = memory.detach().with_cost_to_go(patches(states, device)?)?;
    Ok(Groups {
        memory,
        embodiments,
        x0,
        candidates: c.candidates,
    })
}

impl Groups {
    /// Each candidate's shape, per state: whether it ends behind the robot (its x deltas
    /// sum below zero) and its path length in metres (`scale` network units per metre).
    pub fn shapes(&self, scale: f64) -> Result<Vec<Vec<Shape>>, PolicyError> {
        let x = self.x0.to_vec3::<f32>()?;
        let shapes: Vec<Shape> = x.iter().map(|c| Shape::of(c, scale)).collect();
        Ok(shapes
            .chunks(self.candidates)
            .map(<[Shape]>::to_vec)
            .collect())
    }

    /// min(Q1, Q2) of every candidate, per state.
    pub fn q_values(&self, critic: &TwinCritic) -> Result<Vec<Vec<f32>>, PolicyError> {
        let memory = self.memory.repeat_interleave(self.candidates)?;
        let q = critic.q_min(&memory, &self.x0)?.to_vec1::<f32>()?;
        Ok(q.chunks(self.candidates).map(<[f32]>::to_vec).collect())
    }

    /// The privileged score of every candidate from its state's cost-to-go patch, per state
    /// (`scale` network units per metre).
    pub fn cost_to_go_scores(&self, scale: f64) -> Result<Vec<Vec<f32>>, PolicyError> {
        let patches = self
            .memory
            .cost_to_go()
            .ok_or_else(|| PolicyError::InvalidRequest("the states carry no patch".into()))?;
        let scores = cost_to_go::chunk_scores(patches, &self.x0, scale, self.candidates)?;
        Ok(scores
            .chunks(self.candidates)
            .map(<[f32]>::to_vec)
            .collect())
    }
}

/// The trust region of [`weighted_denoising_loss`]: the frozen starting policy and β.
#[derive(Clone, Copy)]
pub struct Anchor<'a> {
    pub start: &'a Policy,
    pub weight: f64,
}

/// The actor loss and, within it, the anchor's term.
pub struct ActorLoss {
    pub total: Tensor,
    pub anchor: f64,
}

/// eq. weighted_rsm on the ft path: Σ_{k < finetuned_steps} Σ w ‖ε_ft(x_k) − ε‖² / slots
/// over the candidates with positive weight, plus with an anchor β Σ ‖ε_ft(x_k) −
/// ε_start(x_k)‖² / slots over the same rows, x_k and k (docs/METHOD.md §4, "Anchor"): zero
/// while the policy is its start, then the pull back toward it. `None` when no candidate
/// has a weight.
pub fn weighted_denoising_loss(
    policy: &Policy,
    groups: &Groups,
    weights: &[Vec<f64>],
    slots: usize,
    seed: u64,
    anchor: Option<Anchor<'_>>,
) -> Result<Option<ActorLoss>, PolicyError> {
    let device = policy.device();
    let n = groups.candidates;
    let kept: Vec<(usize, usize, f64)> = weights
        .iter()
        .enumerate()
        .flat_map(|(i, ws)| {
            ws.iter()
                .enumerate()
                .filter(|(_, w)| **w > 0.0)
                .map(move |(j, &w)| (i, j, w))
        })
        .collect();
    if kept.is_empty() {
        return Ok(None);
    }
    let m = kept.len();
    let rows: Vec<u32> = kept.iter().map(|&(i, j, _)| (i * n + j) as u32).collect();
    let states: Vec<u32> = kept.iter().map(|&(i, _, _)| i as u32).collect();
    let ids: Vec<u32> = kept
        .iter()
        .map(|&(i, _, _)| groups.embodiments[i])
        .collect();
    let w: Vec<f32> = kept.iter().map(|&(_, _, w)| w as f32).collect();
    let x0 = groups
        .x0
        .index_select(&Tensor::from_vec(rows, m, device)?, 0)?;
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let eps: Vec<f32> = (0..x0.elem_count())
        .map(|_| standard_normal(&mut rng) as f32)
        .collect();
    let eps = Tensor::from_vec(eps, x0.dims(), device)?;
    // Every ft step in one batch: row k·m + i is kept candidate i at step k, so the sum over
    // k is a sum over rows (one forward and backward instead of one per step).
    let steps = policy.config().finetuned_steps;
    if steps == 0 {
        return Ok(None);
    }
    let ddpm = policy.ddpm();
    let x_k = (0..steps)
        .map(|k| ddpm.add_noise(&x0, &eps, k))
        .collect::<Result<Vec<_>, _>>()?;
    let x_k = Tensor::cat(&x_k, 0)?;
    let ks: Vec<usize> = (0..steps).flat_map(|k| std::iter::repeat_n(k, m)).collect();
    let repeat = |v: &[u32]| -> Vec<u32> { (0..steps).flat_map(|_| v.iter().copied()).collect() };
    let memory = groups
        .memory
        .select(&Tensor::from_vec(repeat(&states), steps * m, device)?)?;
    let ids = Tensor::from_vec(repeat(&ids), steps * m, device)?;
    let w = Tensor::from_vec(w.repeat(steps), steps * m, device)?;
    let eps = Tensor::cat(&vec![&eps; steps], 0)?;
    let pred = policy.epsilon_rows(&x_k, &ks, &memory, &ids, true)?;
    let anchor_sum = match anchor {
        Some(a) => {
            // The encoders are frozen in RL, so the start reads the same memory.
            let start = a
                .start
                .epsilon_rows(&x_k, &ks, &memory, &ids, true)?
                .detach();
            let gap = (&pred - start)?.sqr()?.mean((1, 2))?.sum_all()?;
            Some((gap * a.weight)?)
        }
        None => None,
    };
    let per = (pred - &eps)?.sqr()?.mean((1, 2))?;
    let loss = (per * &w)?.sum_all()?;
    let slots = slots.max(1) as f64;
    let (total, anchor) = match anchor_sum {
        Some(a) => {
            let a = (a / slots)?;
            let value = f64::from(a.to_scalar::<f32>()?);
            (((loss / slots)? + a)?, value)
        }
        None => ((loss / slots)?, 0.0),
    };
    Ok(Some(ActorLoss { total, anchor }))
}

/// The actor side of [`crate::update::Gqrm`]: its Adam and λ.
pub struct ActorUpdate {
    pub opt: Adam,
    /// log λ (the dual's variable).
    pub log_temperature: f64,
    pub config: GqrmConfig,
    pub perturb: PerturbConfig,
    /// A frozen copy of the policy the update started from, when `config.anchor` > 0 or
    /// the candidates are drawn from it.
    start: Option<Policy>,
    /// Under `base_refresh`, the actor update count at which `start` was last copied from the
    /// policy; `None` after a resume, when the next update copies it.
    refreshed_at: Option<u64>,
}

/// One shard's groups with their scores, then their weights and loss noise seed.
struct Scored {
    groups: Groups,
    q: Vec<Vec<f32>>,
    z: Vec<Vec<f64>>,
    weights: Vec<Vec<f64>>,
    seed: u64,
}

struct ShardPart {
    grads: Option<GradStore>,
    loss: f64,
    anchor: f64,
    q: Vec<Vec<f32>>,
    weights: Vec<Vec<f64>>,
    shapes: Vec<Vec<Shape>>,
}

impl ActorUpdate {
    /// The update of `policy` as it is now; with an anchor, this is the start it is pulled
    /// back toward (the learner builds it from the base checkpoint, before any resume).
    pub fn new(
        policy: &Policy,
        config: GqrmConfig,
        perturb: PerturbConfig,
    ) -> Result<ActorUpdate, PolicyError> {
        config.validate()?;
        perturb.validate()?;
        let perturb = match config.targets {
            Targets::Explore => perturb,
            // Every candidate is its goal sample as drawn.
            Targets::Unperturbed | Targets::Base => PerturbConfig {
                keep_prob: 1.0,
                ..perturb
            },
        };
        let start = if config.anchor > 0.0 || config.targets == Targets::Base {
            Some(policy.deep_copy()?)
        } else {
            None
        };
        Ok(ActorUpdate {
            opt: Adam::new(policy.trainable_vars(Mode::Rl)?, Default::default())?,
            log_temperature: config.temperature.ln(),
            config,
            perturb,
            start,
            refreshed_at: Some(0),
        })
    }

    pub fn temperature(&self) -> f64 {
        self.log_temperature.exp()
    }

    /// The policy whose samples become the candidates: the frozen start under
    /// [`Targets::Base`], `policy` otherwise.
    pub fn sampler<'a>(&'a self, policy: &'a Policy) -> &'a Policy {
        match (&self.start, self.config.targets) {
            (Some(start), Targets::Base) => start,
            _ => policy,
        }
    }

    /// After a resume: the start the update was built with is the run's pretrained policy,
    /// so under `base_refresh` the next update copies the resumed policy instead.
    pub fn resumed(&mut self) {
        if self.config.base_refresh > 0 {
            self.refreshed_at = None;
        }
    }

    /// One actor update over `shards`, returning its statistics.
    pub fn step(
        &mut self,
        policy: &Policy,
        critic: &TwinCritic,
        shards: &[&Shard],
        rng: &mut ChaCha8Rng,
    ) -> Result<ActorStats, PolicyError> {
        let (steps, every) = (self.opt.steps(), self.config.base_refresh);
        let due = every > 0 && steps > 0 && steps.is_multiple_of(every);
        if self.refreshed_at.is_none() || (due && self.refreshed_at != Some(steps)) {
            self.start = Some(policy.deep_copy()?);
            self.refreshed_at = Some(steps);
        }
        let c = &self.config;
        let vars: Vec<Var> = policy.trainable_vars(Mode::Rl)?;
        let draws: Vec<(Vec<&Transition>, u64)> = shards
            .iter()
            .filter(|s| s.usable_len() > 0)
            .map(|s| {
                let states = s
                    .sample(c.states, rng)
                    .into_iter()
                    .map(|x| x.transition)
                    .collect();
                (states, rng.random())
            })
            .collect();
        // The candidates and their scores first: λ's dual step sees every shard's z.
        let mut scored: Vec<Scored> = draws
            .par_iter()
            .filter(|(states, _)| !states.is_empty())
            .map(|(states, seed)| {
                let groups = draw_groups(
                    policy,
                    self.sampler(policy),
                    states,
                    c,
                    &self.perturb,
                    *seed,
                )?;
                let q = match c.score {
                    ActorScore::Critic => groups.q_values(critic)?,
                    ActorScore::CostToGo => {
                        groups.cost_to_go_scores(policy.config().action_scale)?
                    }
                };
                let z = normalised_scores(&q, c);
                Ok(Scored {
                    groups,
                    q,
                    z,
                    weights: Vec::new(),
                    seed: 0,
                })
            })
            .collect::<Result<_, PolicyError>>()?;
        let all_z: Vec<Vec<f64>> = scored.iter().flat_map(|s| s.z.clone()).collect();
        let (dual, grad) = temperature_dual(&all_z, self.temperature(), c.kl_epsilon);
        if c.temperature_mode == TemperatureMode::Learned && c.method != Method::Sft {
            let [lo, hi] = c.temperature_range;
            self.log_temperature =
                (self.log_temperature - c.temperature_lr * grad).clamp(lo.ln(), hi.ln());
        }
        let temperature = self.temperature();
        for s in &mut scored {
            s.weights = candidate_weights(&s.q, &s.z, temperature, c, rng);
            s.seed = rng.random();
        }
        let anchor = self
            .start
            .as_ref()
            .filter(|_| c.anchor > 0.0)
            .map(|start| Anchor {
                start,
                weight: c.anchor,
            });
        let parts: Vec<ShardPart> = scored
            .into_par_iter()
            .map(|s| {
                let slots = s.q.len() * c.top_k;
                let loss =
                    weighted_denoising_loss(policy, &s.groups, &s.weights, slots, s.seed, anchor)?;
                let (grads, loss, anchor) = match loss {
                    Some(l) => (
                        Some(l.total.backward()?),
                        f64::from(l.total.to_scalar::<f32>()?),
                        l.anchor,
                    ),
                    None => (None, 0.0, 0.0),
                };
                Ok(ShardPart {
                    grads,
                    loss,
                    anchor,
                    shapes: s.groups.shapes(policy.config().action_scale)?,
                    q: s.q,
                    weights: s.weights,
                })
            })
            .collect::<Result<_, PolicyError>>()?;

        let mut stats = ActorStats {
            updates: 1,
            temperature,
            dual,
            ..ActorStats::default()
        };
        let shards_n = parts.len().max(1) as f64;
        let mut groups_n = 0usize;
        let (mut all_n, mut kept_n, mut behind_all, mut behind_kept) = (0usize, 0usize, 0, 0);
        let (mut length_all, mut length_kept) = (0.0, 0.0);
        let mut grads = Vec::new();
        for p in parts {
            stats.loss += p.loss / shards_n;
            stats.anchor += p.anchor / shards_n;
            for (w, shape) in p.weights.iter().flatten().zip(p.shapes.iter().flatten()) {
                all_n += 1;
                behind_all += usize::from(shape.behind);
                length_all += shape.length_m;
                if *w > 0.0 {
                    kept_n += 1;
                    behind_kept += usize::from(shape.behind);
                    length_kept += shape.length_m;
                }
            }
            for (q, w) in p.q.iter().zip(&p.weights) {
                let (mean, std) = mean_std(q.iter().map(|&v| f64::from(v)));
                let best = q.iter().copied().fold(f32::NEG_INFINITY, f32::max);
                stats.q_mean += mean;
                stats.q_spread += std;
                stats.q_best_gap += f64::from(best) - mean;
                let kept = w.iter().filter(|&&x| x > 0.0).count();
                stats.kept += kept as f64;
                stats.empty_states += f64::from(u8::from(kept == 0));
                groups_n += 1;
            }
            grads.extend(p.grads);
        }
        let g = groups_n.max(1) as f64;
        for x in [
            &mut stats.q_mean,
            &mut stats.q_spread,
            &mut stats.q_best_gap,
            &mut stats.kept,
            &mut stats.empty_states,
        ] {
            *x /= g;
        }
        stats.backward_all = behind_all as f64 / all_n.max(1) as f64;
        stats.backward_kept = behind_kept as f64 / kept_n.max(1) as f64;
        stats.length_all = length_all / all_n.max(1) as f64;
        stats.length_kept = length_kept / kept_n.max(1) as f64;
        if !grads.is_empty() {
            let mut grads = mean_gradients(grads, &vars)?;
            stats.grad_norm = clip_grad_norm(&mut grads, &vars, c.grad_clip)?;
            let lr = c.lr_at(self.opt.steps());
            self.opt.step(&grads, lr)?;
        }
        Ok(stats)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;
    use xnavdp_policy::config::PolicyConfig;
    use xnavdp_policy::dataset::{Dataset, SCORE_CANDIDATES};
    use xnavdp_policy::perturb::Chunk;
    use xnavdp_shm_protocol::{DEPTH_PIXELS, RecordHeader, RewardTerms};

    use crate::pretrain::{PretrainConfig, pretrain};

    fn close(a: &[f64], b: &[f64]) {
        assert_eq!(a.len(), b.len());
        for (x, y) in a.iter().zip(b) {
            assert!((x - y).abs() < 1e-3, "{a:?} vs {b:?}");
        }
    }

    fn config(method: Method, top_k: usize) -> GqrmConfig {
        GqrmConfig {
            method,
            top_k,
            ..GqrmConfig::default()
        }
    }

    #[test]
    fn group_normalisation_clipping_zeroing_and_top_k_match_hand_computed_values() {
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        // Group 0: mean 2.5, std √1.25; group 1 is degenerate (std 0 → z = 0 → no weight).
        let q = vec![vec![1.0, 2.0, 3.0, 4.0], vec![10.0; 4]];
        let c = config(Method::Gqrm, 2);
        let z = normalised_scores(&q, &c);
        let s = 1.25f64.sqrt();
        close(&z[0], &[-1.5 / s, -0.5 / s, 0.5 / s, 1.5 / s]);
        close(&z[1], &[0.0; 4]);
        let w = candidate_weights(&q, &z, 1.0, &c, &mut rng);
        close(&w[0], &[0.0, 0.0, (0.5 / s).exp(), (1.5 / s).exp()]);
        close(&w[1], &[0.0; 4]);
        // λ = 0.5 sharpens the same weights.
        let w = candidate_weights(&q, &z, 0.5, &c, &mut rng);
        close(&w[0], &[0.0, 0.0, (1.0 / s).exp(), (3.0 / s).exp()]);
        // Top-k counts by q and z ≤ 0 stays zero even inside the top k.
        let w = candidate_weights(&q, &z, 1.0, &config(Method::Gqrm, 3), &mut rng);
        assert_eq!(w[0][1], 0.0);
        // Clip at h: with c = 2 the outlier's z = 2 · 90 / 30 = 6 → 3.
        let mut outlier = vec![0.0f32; 9];
        outlier.push(100.0);
        let clipped = GqrmConfig {
            score_scale: 2.0,
            ..GqrmConfig::default()
        };
        let z = normalised_scores(&[outlier], &clipped);
        assert_eq!(z[0][9], 3.0);
        assert!((z[0][0] + 2.0 / 3.0).abs() < 1e-6, "{}", z[0][0]);
        // The reference variant: own group mean, the minibatch's std (here √(25.25 + ...)).
        let mb = GqrmConfig {
            dispersion: Dispersion::Minibatch,
            ..GqrmConfig::default()
        };
        let z = normalised_scores(&q, &mb);
        let all: Vec<f64> = q.iter().flatten().map(|&v| f64::from(v)).collect();
        let (_, batch_std) = mean_std(all.iter().copied());
        close(
            &z[0],
            &[
                -1.5 / batch_std,
                -0.5 / batch_std,
                0.5 / batch_std,
                1.5 / batch_std,
            ],
        );
    }

    #[test]
    fn a_chunks_shape_is_its_direction_and_metric_length() {
        // Two steps of (3, 4) network units at 4 units per metre: 2 × 5 / 4 = 2.5 m ahead.
        let ahead = Shape::of(&[vec![3.0, 4.0], vec![3.0, -4.0]], 4.0);
        assert_eq!(
            ahead,
            Shape {
                behind: false,
                length_m: 2.5,
                reach_m: 1.5
            }
        );
        // Forward then further back: ends behind, and the length counts both legs.
        let back = Shape::of(&[vec![1.0, 0.0], vec![-2.0, 0.0]], 4.0);
        assert!(back.behind && (back.length_m - 0.75).abs() < 1e-12);
        assert!((back.reach_m - 0.25).abs() < 1e-12);
    }

    #[test]
    fn dpmd_global_normalisation_ignores_a_hard_state_that_gqrm_learns_from() {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let easy = vec![10.0, 11.0, 12.0, 13.0];
        let hard = vec![-5.0, -4.0, -3.0, -2.0];
        let q = vec![easy, hard];
        let dpmd = config(Method::Dpmd, 2);
        let w = candidate_weights(&q, &normalised_scores(&q, &dpmd), 1.0, &dpmd, &mut rng);
        assert!(
            w[1].iter().all(|&x| x == 0.0),
            "DPMD weights the hard state: {w:?}"
        );
        assert!(w[0][3] > w[0][2] && w[0][2] > 0.0);
        // Rescaled to mean 1 over the minibatch's S · k slots.
        let total: f64 = w.iter().flatten().sum();
        assert!((total - 4.0).abs() < 1e-9, "{total}");
        let gqrm = config(Method::Gqrm, 2);
        let w = candidate_weights(&q, &normalised_scores(&q, &gqrm), 1.0, &gqrm, &mut rng);
        assert!(
            w[1][3] > w[1][2] && w[1][2] > 0.0,
            "GQRM ignores the hard state: {w:?}"
        );
        assert_eq!(w[1][0], 0.0);
        // The two groups differ only by a shift, so GQRM weights them identically.
        close(&w[0], &w[1]);
    }

    #[test]
    fn sft_keeps_k_random_candidates_with_unit_weight() {
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        let q: Vec<Vec<f32>> = (0..50)
            .map(|_| (0..8).map(|j| j as f32).collect())
            .collect();
        let sft = config(Method::Sft, 3);
        let w = candidate_weights(&q, &normalised_scores(&q, &sft), 1.0, &sft, &mut rng);
        let mut best = 0;
        for ws in &w {
            assert_eq!(ws.iter().filter(|&&x| x == 1.0).count(), 3);
            assert!(ws.iter().all(|&x| x == 0.0 || x == 1.0));
            best += usize::from(ws[7] == 1.0);
        }
        // Q is ignored: the best candidate is kept about 3/8 of the time, not always.
        assert!((8..=32).contains(&best), "{best} of 50");
    }

    #[test]
    fn the_dual_gradient_is_exact_and_the_learned_temperature_depends_on_the_scores() {
        let z = vec![vec![-1.0, 0.5, 2.0, 3.0], vec![0.1, -0.2, 0.0, 0.3]];
        for lambda in [0.2, 1.0, 4.0] {
            let (_, grad) = temperature_dual(&z, lambda, 0.1);
            let h = 1e-5f64;
            let up = temperature_dual(&z, lambda * h.exp(), 0.1).0;
            let down = temperature_dual(&z, lambda * (-h).exp(), 0.1).0;
            let numeric = (up - down) / (2.0 * h);
            assert!(
                (grad - numeric).abs() < 1e-6,
                "λ {lambda}: {grad} vs {numeric}"
            );
        }
        let minimise = |z: &[Vec<f64>]| {
            let mut log_l = 0.0f64;
            for _ in 0..3000 {
                log_l -= 0.05 * temperature_dual(z, log_l.exp(), 0.1).1;
            }
            log_l.exp()
        };
        let wide = minimise(&[vec![-3.0, -1.0, 1.0, 3.0]]);
        let narrow = minimise(&[vec![-0.3, -0.1, 0.1, 0.3]]);
        // λ* scales with the spread of the scores: z and λ enter as z / λ.
        assert!((wide / narrow - 10.0).abs() < 0.05, "{wide} vs {narrow}");
        let (_, g) = temperature_dual(&[vec![-3.0, -1.0, 1.0, 3.0]], wide, 0.1);
        assert!(g.abs() < 1e-6);
    }

    fn state(embodiment: u32, depth: f32, goal: [f32; 2]) -> Transition {
        let mut header = RecordHeader::new(1, 0);
        header.embodiment = embodiment;
        Transition {
            header,
            goal,
            pose: [0.0; 3],
            depth: [depth; DEPTH_PIXELS],
            chunk: [[0.1, 0.0]; CHUNK_LEN],
            reward: 0.0,
            terms: RewardTerms::default(),
            steps: 30,
            cost_to_go: [0.0; xnavdp_shm_protocol::COST_PATCH_CELLS],
        }
    }

    /// One env's shard of ten states: the three robots in turn, depths 1.0 to 2.8 m.
    fn ten_state_shard() -> Shard {
        let mut shard = Shard::new(1, 20);
        for seq in 0..10 {
            let mut t = state((seq % 3) as u32, 1.0 + seq as f32 * 0.2, [2.0, 1.0]);
            t.header.sequence = seq;
            shard.push(&t);
        }
        shard
    }

    /// The loss takes every ft step in one batch; it must equal the sum over the steps, each
    /// its own forward pass, with the same noise (the per-step loop it replaced).
    #[test]
    fn the_batched_loss_is_the_sum_over_the_ft_steps() {
        let config = PolicyConfig::tiny();
        let policy = Policy::new(config.clone(), &Device::Cpu).unwrap();
        let start = Policy::new(PolicyConfig { seed: 9, ..config }, &Device::Cpu).unwrap();
        let shard = ten_state_shard();
        let states: Vec<&Transition> = shard.iter().take(3).collect();
        let c = GqrmConfig {
            candidates: 4,
            samples: 4,
            ..GqrmConfig::default()
        };
        let none = PerturbConfig::named("none").unwrap();
        let groups = draw_groups(&policy, &policy, &states, &c, &none, 3).unwrap();
        let weights = vec![
            vec![0.5, 0.0, 1.0, 0.25],
            vec![0.0; 4],
            vec![2.0, 0.0, 0.0, 0.1],
        ];
        let anchor = Anchor {
            start: &start,
            weight: 0.7,
        };
        let got = weighted_denoising_loss(&policy, &groups, &weights, 6, 11, Some(anchor))
            .unwrap()
            .unwrap();
        let kept: Vec<(usize, usize, f32)> = (0..3)
            .flat_map(|i| (0..4).map(move |j| (i, j)))
            .filter(|&(i, j)| weights[i][j] > 0.0)
            .map(|(i, j)| (i, j, weights[i][j] as f32))
            .collect();
        let dev = Device::Cpu;
        let rows: Vec<u32> = kept.iter().map(|&(i, j, _)| (i * 4 + j) as u32).collect();
        let x0 = groups
            .x0
            .index_select(&Tensor::new(rows, &dev).unwrap(), 0)
            .unwrap();
        let pick: Vec<u32> = kept.iter().map(|&(i, _, _)| i as u32).collect();
        let memory = groups
            .memory
            .select(&Tensor::new(pick, &dev).unwrap())
            .unwrap();
        let ids: Vec<u32> = kept
            .iter()
            .map(|&(i, _, _)| groups.embodiments[i])
            .collect();
        let ids = Tensor::new(ids, &dev).unwrap();
        let w = Tensor::new(kept.iter().map(|k| k.2).collect::<Vec<_>>(), &dev).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let eps: Vec<f32> = (0..x0.elem_count())
            .map(|_| standard_normal(&mut rng) as f32)
            .collect();
        let eps = Tensor::from_vec(eps, x0.dims(), &dev).unwrap();
        let (mut loss, mut gap) = (0f32, 0f32);
        for k in 0..policy.config().finetuned_steps {
            let x_k = policy.ddpm().add_noise(&x0, &eps, k).unwrap();
            let pred = policy.epsilon(&x_k, k, &memory, &ids, true).unwrap();
            let base = start.epsilon(&x_k, k, &memory, &ids, true).unwrap();
            let per = (&pred - &eps).unwrap().sqr().unwrap().mean((1, 2)).unwrap();
            loss += (per * &w)
                .unwrap()
                .sum_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap();
            let d = (pred - base).unwrap().sqr().unwrap().mean((1, 2)).unwrap();
            gap += d.sum_all().unwrap().to_scalar::<f32>().unwrap();
        }
        let want = (loss + 0.7 * gap) / 6.0;
        let total = got.total.to_scalar::<f32>().unwrap();
        assert!(
            (total - want).abs() < 1e-5 * want.abs(),
            "{total} vs {want}"
        );
        assert!((got.anchor as f32 - 0.7 * gap / 6.0).abs() < 1e-5 * gap.abs());
    }

    #[test]
    fn unperturbed_targets_are_the_goal_samples_as_drawn() {
        let policy = Policy::new(PolicyConfig::tiny(), &Device::Cpu).unwrap();
        let config = GqrmConfig {
            targets: Targets::Unperturbed,
            ..GqrmConfig::default()
        };
        let update = ActorUpdate::new(&policy, config, PerturbConfig::default()).unwrap();
        let goal: Vec<Chunk> = (0..4)
            .map(|i| {
                (1..=24)
                    .map(|k| [0.1 * k as f64, 0.01 * i as f64])
                    .collect()
            })
            .collect();
        let nogoal: Vec<Chunk> = (0..4)
            .map(|_| (1..=24).map(|k| [-0.1 * k as f64, 0.3]).collect())
            .collect();
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let (goals, nogoals) = (std::slice::from_ref(&goal), std::slice::from_ref(&nogoal));
        let drawn = perturbed_candidates(goals, nogoals, 8, &update.perturb, &mut rng);
        assert!(drawn[0].iter().enumerate().all(|(j, c)| *c == goal[j % 4]));
        let explore =
            ActorUpdate::new(&policy, GqrmConfig::default(), PerturbConfig::default()).unwrap();
        let drawn = perturbed_candidates(goals, nogoals, 8, &explore.perturb, &mut rng);
        assert!(drawn[0].iter().enumerate().any(|(j, c)| *c != goal[j % 4]));
    }

    #[test]
    fn the_privileged_score_reads_each_states_own_patch_along_the_candidates() {
        let device = Device::Cpu;
        let policy = Policy::new(PolicyConfig::tiny(), &device).unwrap();
        let scale = policy.config().action_scale;
        // State 0's goal lies ahead (cost-to-go −x), state 1's behind (+x): planes, which the
        // bilinear lookup reproduces exactly inside the patch.
        let plane = |sign: f64| -> Vec<f32> {
            (0..cost_to_go::CELLS)
                .map(|k| {
                    (-sign * cost_to_go::point(k / cost_to_go::SIDE, k % cost_to_go::SIDE)[0])
                        as f32
                })
                .collect()
        };
        let mut states = [state(0, 1.5, [2.0, 0.0]), state(0, 1.5, [-2.0, 0.0])];
        states[0].cost_to_go.copy_from_slice(&plane(1.0));
        states[1].cost_to_go.copy_from_slice(&plane(-1.0));
        let refs: Vec<&Transition> = states.iter().collect();
        let (depth, goal) = observation(&refs, &device).unwrap();
        let memory = policy
            .encode_observation(&depth, Some(&goal))
            .unwrap()
            .with_cost_to_go(patches(&refs, &device).unwrap())
            .unwrap();
        // Two candidates per state: 1.2 m straight ahead, and 0.4 m back then 0.8 m ahead.
        let ahead: Vec<[f64; 2]> = (1..=CHUNK_LEN).map(|k| [0.05 * k as f64, 0.0]).collect();
        let detour: Vec<[f64; 2]> = (1..=CHUNK_LEN)
            .map(|k| {
                let x = if k <= 8 {
                    -0.05 * k as f64
                } else {
                    -0.4 + 0.075 * (k - 8) as f64
                };
                [x, 0.1]
            })
            .collect();
        let flat: Vec<f32> = [&ahead, &detour, &ahead, &detour]
            .iter()
            .flat_map(|ch| network_units::<CHUNK_LEN>(ch, scale))
            .flatten()
            .collect();
        let groups = Groups {
            memory,
            embodiments: vec![0, 0],
            x0: Tensor::from_vec(flat, (4, CHUNK_LEN, 2), &device).unwrap(),
            candidates: 2,
        };
        let scores = groups.cost_to_go_scores(scale).unwrap();
        // Ahead, state 0: 1.2 m of progress, no climb. Detour: ends 0.8 m ahead after
        // climbing 0.4 m. State 1 (goal behind): ahead loses 1.2 m and climbs 1.2 m;
        // the detour ends 0.8 m further away, climbing 0.8 m.
        let want = [[1.2, 0.8 - 0.4], [-2.4, -1.6]];
        for (got, want) in scores.iter().zip(want) {
            for (g, w) in got.iter().zip(want) {
                assert!((f64::from(*g) - w).abs() < 1e-4, "{scores:?}");
            }
        }
        let config: GqrmConfig = serde_json::from_str(r#"{"score": "cost-to-go"}"#).unwrap();
        assert_eq!(config.score, ActorScore::CostToGo);
        assert_eq!(GqrmConfig::default().score, ActorScore::Critic);
    }

    #[test]
    fn an_actor_update_changes_only_the_fine_tuned_and_embodiment_parameters() {
        let config = PolicyConfig::tiny();
        let mut policy = Policy::new(config.clone(), &Device::Cpu).unwrap();
        // As load_policy leaves it for a checkpoint that does not turn the token on.
        policy.set_embodiment_token(false);
        let critic = TwinCritic::new(&config, 3, &Device::Cpu).unwrap();
        let shard = ten_state_shard();
        let before: Vec<(String, Vec<f32>)> = {
            let data = policy.varmap().data().lock().unwrap();
            data.iter()
                .map(|(n, v)| {
                    (
                        n.clone(),
                        v.as_tensor().flatten_all().unwrap().to_vec1().unwrap(),
                    )
                })
                .collect()
        };
        let mut update = ActorUpdate::new(
            &policy,
            GqrmConfig {
                candidates: 8,
                samples: 4,
                states: 4,
                top_k: 3,
                lr: 1e-3,
                ..GqrmConfig::default()
            },
            PerturbConfig::default(),
        )
        .unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        let t0 = update.temperature();
        let stats = update
            .step(&policy, &critic, &[&shard, &shard], &mut rng)
            .unwrap();
        assert_eq!(update.opt.steps(), 1);
        assert!(stats.loss > 0.0 && stats.grad_norm > 0.0, "{stats:?}");
        assert!(stats.kept > 0.0 && stats.kept <= 3.0);
        assert!(update.temperature() != t0, "the learned temperature moved");
        let data = policy.varmap().data().lock().unwrap();
        let mut changed_ft = 0;
        for (name, old) in &before {
            let now: Vec<f32> = data[name]
                .as_tensor()
                .flatten_all()
                .unwrap()
                .to_vec1()
                .unwrap();
            let moved = now != *old;
            // The token is off, so its projection gets no gradient either.
            let trainable = name.starts_with("ft.")
                || (name.starts_with("embodiment.") && !name.starts_with("embodiment.token."));
            assert!(trainable || !moved, "{name} changed");
            changed_ft += usize::from(moved && name.starts_with("ft."));
        }
        assert!(changed_ft > 0, "no ft parameter moved");
    }

    /// A tiny policy, critic and shard, and SFT with candidates from the frozen base.
    fn base_targets_setup(base_refresh: u64) -> (Policy, TwinCritic, Shard, GqrmConfig) {
        let config = PolicyConfig::tiny();
        let critic = TwinCritic::new(&config, 3, &Device::Cpu).unwrap();
        let policy = Policy::new(config, &Device::Cpu).unwrap();
        let gqrm = GqrmConfig {
            method: Method::Sft,
            candidates: 8,
            samples: 8,
            states: 4,
            top_k: 3,
            lr: 1e-3,
            lr_final: 1e-3,
            targets: Targets::Base,
            base_refresh,
            ..GqrmConfig::default()
        };
        gqrm.validate().unwrap();
        (policy, critic, ten_state_shard(), gqrm)
    }

    /// The candidates `sampler` draws for four fixed states of `shard`, encoded by `policy`.
    fn drawn(
        policy: &Policy,
        sampler: &Policy,
        shard: &Shard,
        c: &GqrmConfig,
    ) -> Vec<Vec<Vec<f32>>> {
        let states: Vec<&Transition> = shard
            .sample(4, &mut ChaCha8Rng::seed_from_u64(9))
            .into_iter()
            .map(|x| x.transition)
            .collect();
        let none = PerturbConfig::named("none").unwrap();
        draw_groups(policy, sampler, &states, c, &none, 7)
            .unwrap()
            .x0
            .to_vec3::<f32>()
            .unwrap()
    }

    /// Under `targets = "base"` the candidates stay the start's samples after the policy
    /// has moved, without an anchor; under the others they are the current policy's.
    #[test]
    fn base_targets_are_drawn_from_the_frozen_start() {
        let (policy, critic, shard, gqrm) = base_targets_setup(0);
        let start = policy.deep_copy().unwrap();
        let none = PerturbConfig::named("none").unwrap();
        let mut update = ActorUpdate::new(&policy, gqrm.clone(), none.clone()).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        for _ in 0..5 {
            let stats = update.step(&policy, &critic, &[&shard], &mut rng).unwrap();
            assert_eq!(stats.anchor, 0.0);
        }
        let of_start = drawn(&start, &start, &shard, &gqrm);
        assert_eq!(
            drawn(&policy, update.sampler(&policy), &shard, &gqrm),
            of_start
        );
        let of_policy = drawn(&policy, &policy, &shard, &gqrm);
        assert_ne!(of_policy, of_start, "the policy did not move");
        // An anchored update keeps a start too, yet samples the current policy.
        let anchored = GqrmConfig {
            anchor: 1.0,
            ..GqrmConfig::default()
        };
        let current = ActorUpdate::new(&policy, anchored, none).unwrap();
        assert!(current.start.is_some());
        assert!(std::ptr::eq(current.sampler(&policy), &policy));
    }

    /// Kept-as-drawn candidates are the sampler's goal samples of a draw without no-goal
    /// samples, in order.
    #[test]
    fn kept_candidates_are_the_goal_samples_of_a_draw_without_nogoal() {
        let (policy, _, shard, gqrm) = base_targets_setup(0);
        let states: Vec<&Transition> = shard
            .sample(4, &mut ChaCha8Rng::seed_from_u64(9))
            .into_iter()
            .map(|x| x.transition)
            .collect();
        let (depth, goal) = observation(&states, policy.device()).unwrap();
        let ids: Vec<u32> = states.iter().map(|t| t.header.embodiment).collect();
        let goal_only = sample(&policy, &depth, &goal, &ids, 8, 0, 7).unwrap();
        let none = PerturbConfig::named("none").unwrap();
        let kept = ActorUpdate::new(&policy, gqrm.clone(), none).unwrap();
        let drawn = draw_groups(&policy, &policy, &states, &gqrm, &kept.perturb, 7).unwrap();
        let scale = policy.config().action_scale;
        let want: Vec<f32> = chunks_of(&goal_only.goal)
            .unwrap()
            .iter()
            .flatten()
            .flat_map(|ch| network_units::<CHUNK_LEN>(ch, scale))
            .flatten()
            .collect();
        assert_eq!(
            drawn.x0.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
            want
        );
    }

    /// `base_refresh = 3`: the start stays the first policy for three updates, is the
    /// policy after the third for the next three, and after a resume is the resumed policy.
    #[test]
    fn base_refresh_copies_the_policy_every_n_updates_and_after_a_resume() {
        let (policy, critic, shard, gqrm) = base_targets_setup(3);
        let none = PerturbConfig::named("none").unwrap();
        let mut update = ActorUpdate::new(&policy, gqrm.clone(), none).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        let now = |update: &ActorUpdate| drawn(&policy, update.sampler(&policy), &shard, &gqrm);
        let of_policy = || drawn(&policy, &policy, &shard, &gqrm);
        let first = of_policy();
        let mut step = |update: &mut ActorUpdate| {
            update.step(&policy, &critic, &[&shard], &mut rng).unwrap();
        };
        for _ in 0..3 {
            step(&mut update);
            assert_eq!(now(&update), first);
        }
        let third = of_policy();
        assert_ne!(third, first, "the policy did not move");
        for _ in 0..3 {
            step(&mut update);
            assert_eq!(now(&update), third);
        }
        let sixth = of_policy();
        step(&mut update);
        assert_eq!(now(&update), sixth);
        let seventh = of_policy();
        update.resumed();
        step(&mut update);
        assert_eq!(now(&update), seventh);
        let other = GqrmConfig {
            base_refresh: 3,
            ..GqrmConfig::default()
        };
        assert!(matches!(
            other.validate(),
            Err(e) if e.key == "learner.actor.base_refresh"
        ));
    }

    /// The anchor's term is zero while the policy is its start (so the first update is the
    /// unanchored one), then holds the fine-tuned decoder near the start where SFT on the
    /// policy's own samples walks away from it.
    #[test]
    fn the_anchor_is_zero_at_the_start_and_holds_the_update_near_it() {
        let config = PolicyConfig::tiny();
        let critic = TwinCritic::new(&config, 3, &Device::Cpu).unwrap();
        let shard = ten_state_shard();
        let ft = |p: &Policy| -> Vec<f32> {
            let data = p.varmap().data().lock().unwrap();
            let mut named: Vec<_> = data.iter().filter(|(n, _)| n.starts_with("ft.")).collect();
            named.sort_by(|a, b| a.0.cmp(b.0));
            named
                .iter()
                .flat_map(|(_, v)| {
                    v.as_tensor()
                        .flatten_all()
                        .unwrap()
                        .to_vec1::<f32>()
                        .unwrap()
                })
                .collect()
        };
        let run = |anchor: f64| -> (f64, Vec<ActorStats>) {
            let policy = Policy::new(config.clone(), &Device::Cpu).unwrap();
            let start = ft(&policy);
            let gqrm = GqrmConfig {
                method: Method::Sft,
                candidates: 8,
                samples: 4,
                states: 4,
                top_k: 3,
                lr: 1e-3,
                lr_final: 1e-3,
                anchor,
                ..GqrmConfig::default()
            };
            let none = PerturbConfig::named("none").unwrap();
            let mut update = ActorUpdate::new(&policy, gqrm, none).unwrap();
            let mut rng = ChaCha8Rng::seed_from_u64(4);
            let stats: Vec<ActorStats> = (0..20)
                .map(|_| update.step(&policy, &critic, &[&shard], &mut rng).unwrap())
                .collect();
            let moved = ft(&policy)
                .iter()
                .zip(&start)
                .map(|(a, b)| f64::from(a - b).powi(2))
                .sum::<f64>()
                .sqrt();
            (moved, stats)
        };
        let (free, free_stats) = run(0.0);
        let (held, held_stats) = run(100.0);
        assert!(free_stats.iter().all(|s| s.anchor == 0.0));
        assert!(
            held_stats[0].anchor.abs() < 1e-9,
            "{}",
            held_stats[0].anchor
        );
        assert!(
            (held_stats[0].loss - free_stats[0].loss).abs() < 1e-6,
            "first updates differ: {} vs {}",
            held_stats[0].loss,
            free_stats[0].loss
        );
        assert!(held_stats[19].anchor > 0.0);
        println!("ft moved {free:.4} free, {held:.4} anchored");
        assert!(held < 0.5 * free, "anchored {held} vs free {free}");
    }

    /// A toy bimodal problem: one state whose expert chunks go left or right with equal
    /// frequency. Right is the better mode (q = +1 vs −1); GQRM must move the sampled mass
    /// there. Pretraining gives the bimodal base (here with more mass on the left), then
    /// GQRM updates the ft path only.
    #[test]
    fn gqrm_moves_the_sampled_mass_to_the_better_mode_of_a_bimodal_policy() {
        let config = PolicyConfig::tiny();
        let policy = Policy::new(config.clone(), &Device::Cpu).unwrap();
        let (w, h) = (config.depth_width as u32, config.depth_height as u32);
        let mut data = Dataset::new(w, h);
        for i in 0..16 {
            data.depth_mm
                .extend(std::iter::repeat_n(3000u16, (w * h) as usize));
            data.goals.push([3.0, 0.0]);
            let side = if i % 2 == 0 { 1.0 } else { -1.0 };
            let mut wp = [[0f32; 2]; CHUNK_LEN];
            for (k, p) in wp.iter_mut().enumerate() {
                let s = (k + 1) as f32 / CHUNK_LEN as f32;
                *p = [1.5 * s, side * 1.2 * s * s];
            }
            data.waypoints.push(wp);
            for _ in 0..SCORE_CANDIDATES {
                data.candidates.push(wp);
                data.scores.push(0.0);
            }
        }
        let train = PretrainConfig {
            steps: 400,
            batch: 16,
            lr: 3e-3,
            lr_final: 3e-4,
            warmup: 20,
            ..Default::default()
        };
        pretrain(&policy, &data, &train, |_, _| {}).unwrap();
        let s = state(0, 3.0, [3.0, 0.0]);
        let states: Vec<&Transition> = vec![&s; 4];
        let no_perturbation = GqrmConfig {
            candidates: 32,
            samples: 32,
            states: 4,
            top_k: 8,
            temperature_mode: TemperatureMode::Fixed,
            lr: 2e-4,
            lr_final: 2e-4,
            ..GqrmConfig::default()
        };
        let none = PerturbConfig::named("none").unwrap();
        // q = +1 when the chunk ends right (y < 0), −1 otherwise.
        let endpoint_q = |g: &Groups| -> Vec<Vec<f32>> {
            let x = g.x0.to_vec3::<f32>().unwrap();
            let q: Vec<f32> = x
                .iter()
                .map(|c| {
                    if c.iter().map(|d| d[1]).sum::<f32>() < 0.0 {
                        1.0
                    } else {
                        -1.0
                    }
                })
                .collect();
            q.chunks(g.candidates).map(<[f32]>::to_vec).collect()
        };
        let right_share = |seed: u64| {
            let g = draw_groups(&policy, &policy, &states, &no_perturbation, &none, seed).unwrap();
            let q = endpoint_q(&g);
            let n = q.iter().flatten().count() as f64;
            q.iter().flatten().filter(|&&v| v > 0.0).count() as f64 / n
        };
        let before = right_share(1000);
        assert!((0.1..=0.9).contains(&before), "not bimodal: {before} right");
        let vars = policy.trainable_vars(Mode::Rl).unwrap();
        let mut opt = Adam::new(vars.clone(), Default::default()).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        for step in 0..25u64 {
            let g = draw_groups(&policy, &policy, &states, &no_perturbation, &none, step).unwrap();
            let q = endpoint_q(&g);
            let z = normalised_scores(&q, &no_perturbation);
            let w = candidate_weights(&q, &z, 1.0, &no_perturbation, &mut rng);
            let slots = states.len() * no_perturbation.top_k;
            if let Some(loss) = weighted_denoising_loss(&policy, &g, &w, slots, step, None).unwrap()
            {
                let mut grads = loss.total.backward().unwrap();
                clip_grad_norm(&mut grads, &vars, 5.0).unwrap();
                // 2e-3 (Adam's first steps move every weight by about the rate) wrecks the
                // ft decoder of a well-fit base within 5 updates: all samples then end left.
                opt.step(&grads, no_perturbation.lr).unwrap();
            }
        }
        let after = right_share(1000);
        println!("right share {before:.3} -> {after:.3}");
        // 128 samples each: a binomial share's std is ≤ 0.045, so +0.3 is over 6σ.
        assert!(
            after >= before + 0.3 && after >= 0.6,
            "right share {before} -> {after}"
        );
    }
}
