//! The critics' TD update (docs/METHOD.md §3), DDP-style across replay shards: every update
//! draws one minibatch per shard, computes that shard's gradients (shards in parallel),
//! averages them (the all-reduce mean), clips the global norm and takes one Adam step; the
//! Polyak targets follow every `polyak_every` updates.
//!
//!   y = r + gamma * (1 - terminal) * min(Q1', Q2')(s', a'),   a' ~ pi(. | s') unperturbed
//!   L = MSE(Q1(s, a), y) + MSE(Q2(s, a), y)
//!
//! With `n_step` = n > 1 the target is the m-step return (m ≤ n, shorter at an episode's end
//! or the replay's newest record), y = Σ_{k<m} gamma^k r_{t+k} + gamma^m (1 - terminal)
//! min Q'(s_{t+m}, a'), uncorrected for the exploration's actions (docs/METHOD.md §3).

use candle_core::backprop::GradStore;
use candle_core::{Device, Tensor};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use xnavdp_policy::config::PolicyError;
use xnavdp_policy::critic::{CriticInit, CriticSpec, TwinCritic};
use xnavdp_policy::diffusion::waypoints_to_network;
use xnavdp_policy::model::Policy;
use xnavdp_policy::sample::sample;
use xnavdp_shm_protocol::{
    CHUNK_LEN, COST_PATCH_CELLS, DEPTH_HEIGHT, DEPTH_PIXELS, DEPTH_WIDTH, Transition,
};

use crate::optim::{Adam, clip_grad_norm, linear_decay, mean_gradients};
use crate::replay::{Sampled, Shard};

/// Hyperparameters of the critic update (docs/METHOD.md §3 values as defaults).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CriticConfig {
    /// Discount per macro step.
    pub gamma: f64,
    /// Rewards summed before the target bootstraps (1: the one-step TD target).
    pub n_step: usize,
    /// Polyak coefficient and how often (in updates) the targets move.
    pub tau: f64,
    pub polyak_every: u64,
    /// Adam learning rate, linear from `lr` to `lr_final` over `lr_decay_updates`.
    pub lr: f64,
    pub lr_final: f64,
    pub lr_decay_updates: u64,
    pub grad_clip: f64,
    /// Transitions per shard per update (24).
    pub minibatch: usize,
    /// How the critics start: fresh (default) or copies of the base's filtering score.
    pub init: CriticInit,
    /// Give the critics the oracle's cost-to-go around the robot, a privileged input for
    /// training only (docs/METHOD.md §3, "Privileged input"); off by default.
    pub cost_to_go: bool,
}

impl Default for CriticConfig {
    fn default() -> Self {
        CriticConfig {
            gamma: 0.99,
            n_step: 1,
            tau: 0.005,
            polyak_every: 2,
            lr: 2e-5,
            lr_final: 1e-5,
            lr_decay_updates: 10_000,
            grad_clip: 5.0,
            minibatch: 24,
            init: CriticInit::Fresh,
            cost_to_go: false,
        }
    }
}

impl CriticConfig {
    /// The critics this config builds.
    pub fn spec(&self) -> CriticSpec {
        CriticSpec {
            init: self.init,
            cost_to_go: self.cost_to_go,
        }
    }

    pub fn lr_at(&self, update: u64) -> f64 {
        linear_decay(
            self.lr,
            self.lr_final,
            update as f64,
            self.lr_decay_updates as f64,
        )
    }
}

/// What one update measured (means over shards).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct TdStats {
    pub loss: f64,
    pub q: f64,
    pub target: f64,
    pub grad_norm: f64,
}

impl TdStats {
    /// Field-wise sum, for means over shards and updates.
    pub fn add(&mut self, o: &TdStats) {
        self.loss += o.loss;
        self.q += o.q;
        self.target += o.target;
        self.grad_norm += o.grad_norm;
    }

    /// Every field divided by `n`.
    pub fn divided(self, n: f64) -> TdStats {
        TdStats {
            loss: self.loss / n,
            q: self.q / n,
            target: self.target / n,
            grad_norm: self.grad_norm / n,
        }
    }
}

/// One shard's minibatch as tensors.
struct TdBatch {
    depth: Tensor,
    goal: Tensor,
    chunk: Tensor,
    /// The m-step discounted return of every row.
    reward: Tensor,
    /// Rows that bootstrap, gamma^m of each, and their successors' observations.
    bootstrap: Vec<usize>,
    discount: Vec<f64>,
    next_depth: Option<Tensor>,
    next_goal: Option<Tensor>,
    next_embodiment: Vec<u32>,
    /// The privileged cost-to-go patches [N, cells] of the states and of their successors.
    patch: Tensor,
    next_patch: Option<Tensor>,
}

/// The states' privileged cost-to-go patches, [N, cells] (docs/METHOD.md §3).
pub(crate) fn patches(ts: &[&Transition], device: &Device) -> candle_core::Result<Tensor> {
    let flat: Vec<f32> = ts.iter().flat_map(|t| t.cost_to_go).collect();
    Tensor::from_vec(flat, (ts.len(), COST_PATCH_CELLS), device)
}

pub(crate) fn observation(
    ts: &[&Transition],
    device: &Device,
) -> candle_core::Result<(Tensor, Tensor)> {
    let mut depth = Vec::with_capacity(ts.len() * DEPTH_PIXELS);
    let mut goal = Vec::with_capacity(ts.len() * 2);
    for t in ts {
        depth.extend_from_slice(&t.depth);
        goal.extend_from_slice(&t.goal);
    }
    Ok((
        Tensor::from_vec(depth, (ts.len(), 1, DEPTH_HEIGHT, DEPTH_WIDTH), device)?,
        Tensor::from_vec(goal, (ts.len(), 2), device)?,
    ))
}

fn td_batch(samples: &[Sampled<'_>], gamma: f64, device: &Device) -> candle_core::Result<TdBatch> {
    let ts: Vec<&Transition> = samples.iter().map(|s| s.transition).collect();
    let (depth, goal) = observation(&ts, device)?;
    let chunk: Vec<f32> = ts
        .iter()
        .flat_map(|t| t.chunk.iter().flatten())
        .copied()
        .collect();
    let reward: Vec<f32> = samples
        .iter()
        .map(|s| {
            let mut discount = 1.0;
            let mut sum = 0.0;
            for &r in &s.rewards {
                sum += discount * f64::from(r);
                discount *= gamma;
            }
            sum as f32
        })
        .collect();
    let bootstrap: Vec<usize> = (0..samples.len())
        .filter(|&i| samples[i].next.is_some())
        .collect();
    let discount = bootstrap
        .iter()
        .map(|&i| gamma.powi(samples[i].rewards.len() as i32))
        .collect();
    let next: Vec<&Transition> = samples.iter().filter_map(|s| s.next).collect();
    let (next_depth, next_goal, next_patch) = if next.is_empty() {
        (None, None, None)
    } else {
        let (d, g) = observation(&next, device)?;
        (Some(d), Some(g), Some(patches(&next, device)?))
    };
    Ok(TdBatch {
        depth,
        goal,
        chunk: Tensor::from_vec(chunk, (ts.len(), CHUNK_LEN, 2), device)?,
        reward: Tensor::from_vec(reward, ts.len(), device)?,
        bootstrap,
        discount,
        next_depth,
        next_goal,
        next_embodiment: next.iter().map(|t| t.header.embodiment).collect(),
        patch: patches(&ts, device)?,
        next_patch,
    })
}

/// TD target y for every row of `b`.
fn td_target(
    policy: &Policy,
    critic: &TwinCritic,
    b: &TdBatch,
    seed: u64,
) -> Result<Tensor, PolicyError> {
    let (Some(depth), Some(goal), Some(patch)) = (&b.next_depth, &b.next_goal, &b.next_patch)
    else {
        return Ok(b.reward.clone());
    };
    let c = policy.config();
    let next = sample(policy, depth, goal, &b.next_embodiment, 1, 0, seed)?;
    let a_next =
        waypoints_to_network(&next.goal.squeeze(1)?, c.action_scale)?.clamp(-1f32, 1f32)?;
    // The sampling's own encoding of s': encoding it again would give the same values.
    let memory = next.memory.detach().with_cost_to_go(patch.clone())?;
    let q_next = critic.target_min(&memory, &a_next)?.to_vec1::<f32>()?;
    let mut bootstrap = vec![0f32; b.reward.dims()[0]];
    for ((&row, q), discount) in b.bootstrap.iter().zip(q_next).zip(&b.discount) {
        bootstrap[row] = (discount * f64::from(q)) as f32;
    }
    let bootstrap = Tensor::from_vec(bootstrap, b.reward.dims()[0], b.reward.device())?;
    Ok((&b.reward + bootstrap)?)
}

/// One shard's gradients of L and its statistics.
fn shard_gradients(
    policy: &Policy,
    critic: &TwinCritic,
    samples: &[Sampled<'_>],
    config: &CriticConfig,
    seed: u64,
) -> Result<(GradStore, TdStats), PolicyError> {
    let device = policy.device();
    let b = td_batch(samples, config.gamma, device)?;
    let y = td_target(policy, critic, &b, seed)?.detach();
    let memory = policy
        .encode_observation(&b.depth, Some(&b.goal))?
        .detach()
        .with_cost_to_go(b.patch.clone())?;
    let (q1, q2) = critic.q(&memory, &b.chunk)?;
    let loss = ((&q1 - &y)?.sqr()?.mean_all()? + (&q2 - &y)?.sqr()?.mean_all()?)?;
    let stats = TdStats {
        loss: f64::from(loss.to_scalar::<f32>()?),
        q: f64::from(q1.mean_all()?.to_scalar::<f32>()?),
        target: f64::from(y.mean_all()?.to_scalar::<f32>()?),
        grad_norm: 0.0,
    };
    Ok((loss.backward()?, stats))
}

/// `updates` critic updates over `shards` (those with usable transitions). Returns the
/// mean statistics, or `None` when no shard can be sampled yet.
pub fn critic_updates(
    policy: &Policy,
    critic: &TwinCritic,
    opt: &mut Adam,
    shards: &[&Shard],
    updates: usize,
    config: &CriticConfig,
    rng: &mut ChaCha8Rng,
) -> Result<Option<TdStats>, PolicyError> {
    let vars = critic.trainable_vars()?;
    let live: Vec<&Shard> = shards
        .iter()
        .copied()
        .filter(|s| s.usable_len() > 0)
        .collect();
    if live.is_empty() || updates == 0 {
        return Ok(None);
    }
    let mut total = TdStats::default();
    for _ in 0..updates {
        let draws: Vec<(Vec<Sampled<'_>>, u64)> = live
            .iter()
            .map(|s| {
                let draw = s.sample_n_step(config.minibatch, config.n_step, rng);
                (draw, rng.random())
            })
            .collect();
        let per_shard: Vec<(GradStore, TdStats)> = draws
            .par_iter()
            .map(|(samples, seed)| shard_gradients(policy, critic, samples, config, *seed))
            .collect::<Result<_, _>>()?;
        let n = per_shard.len() as f64;
        let mut sum = TdStats::default();
        let mut parts = Vec::with_capacity(per_shard.len());
        for (g, s) in per_shard {
            sum.add(&s);
            parts.push(g);
        }
        let mut grads = mean_gradients(parts, &vars)?;
        let mut stats = sum.divided(n);
        stats.grad_norm = clip_grad_norm(&mut grads, &vars, config.grad_clip)?;
        opt.step(&grads, config.lr_at(opt.steps()))?;
        if opt.steps().is_multiple_of(config.polyak_every.max(1)) {
            critic.polyak(config.tau)?;
        }
        total.add(&stats);
    }
    Ok(Some(total.divided(updates as f64)))
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use xnavdp_policy::config::PolicyConfig;
    use xnavdp_shm_protocol::{RecordHeader, RewardTerms, flags};

    fn record(env: u32, seq: u64, reward: f32, flags: u32) -> Transition {
        let mut header = RecordHeader::new(1, 0);
        header.env_id = env;
        header.sequence = seq;
        header.flags = flags;
        Transition {
            header,
            goal: [2.0, (seq % 3) as f32],
            pose: [0.0; 3],
            depth: [1.0 + (seq % 4) as f32; DEPTH_PIXELS],
            chunk: [[0.2, 0.05 * (seq % 5) as f32]; CHUNK_LEN],
            reward,
            terms: RewardTerms::default(),
            steps: 30,
            cost_to_go: [0.0; xnavdp_shm_protocol::COST_PATCH_CELLS],
        }
    }

    #[test]
    fn td_updates_fit_terminal_rewards_and_bootstrap_through_successors() {
        let config = PolicyConfig::tiny();
        let policy = Policy::new(config.clone(), &Device::Cpu).unwrap();
        let critic = TwinCritic::new(&config, 5, &Device::Cpu).unwrap();
        let mut opt = Adam::new(critic.trainable_vars().unwrap(), Default::default()).unwrap();
        // Shard A: terminal rewards of 2; shard B: a chain whose last step is terminal.
        let mut a = Shard::new(1, 50);
        for seq in 0..20 {
            a.push(&record(0, seq, 2.0, flags::TERMINAL));
        }
        let mut b = Shard::new(1, 50);
        for seq in 0..20 {
            let f = if seq % 4 == 3 { flags::TERMINAL } else { 0 };
            b.push(&record(0, seq, 1.0, f));
        }
        let td = CriticConfig {
            lr: 3e-3,
            lr_final: 3e-3,
            minibatch: 8,
            ..CriticConfig::default()
        };
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        let first = critic_updates(&policy, &critic, &mut opt, &[&a, &b], 5, &td, &mut rng)
            .unwrap()
            .unwrap();
        let mut last = first;
        for _ in 0..30 {
            last = critic_updates(&policy, &critic, &mut opt, &[&a, &b], 5, &td, &mut rng)
                .unwrap()
                .unwrap();
        }
        assert!(last.loss < first.loss / 5.0, "{first:?} -> {last:?}");
        // Bootstrapped targets exceed the bare reward of 1 once Q is positive.
        assert!(last.target > 1.4, "{last:?}");
        assert_eq!(opt.steps(), 155);
        let empty = Shard::new(1, 4);
        assert!(
            critic_updates(&policy, &critic, &mut opt, &[&empty], 3, &td, &mut rng)
                .unwrap()
                .is_none()
        );
    }

    #[test]
    fn time_outs_bootstrap_from_their_final_observation_true_terminals_do_not() {
        let config = PolicyConfig::tiny();
        let policy = Policy::new(config.clone(), &Device::Cpu).unwrap();
        let critic = TwinCritic::new(&config, 5, &Device::Cpu).unwrap();
        let frozen = CriticConfig {
            lr: 0.0,
            lr_final: 0.0,
            minibatch: 6,
            ..CriticConfig::default()
        };
        let target_of = |shard: &Shard| {
            let mut opt = Adam::new(critic.trainable_vars().unwrap(), Default::default()).unwrap();
            let mut rng = ChaCha8Rng::seed_from_u64(3);
            critic_updates(&policy, &critic, &mut opt, &[shard], 1, &frozen, &mut rng)
                .unwrap()
                .unwrap()
                .target
        };
        let mut terminal = Shard::new(1, 10);
        terminal.push(&record(0, 0, 1.5, flags::TERMINAL));
        assert!((target_of(&terminal) - 1.5).abs() < 1e-6);
        let mut time_out = Shard::new(1, 10);
        time_out.push(&record(0, 0, 1.5, flags::TERMINAL | flags::TRUNCATED));
        time_out.push(&record(0, 1, 0.0, flags::FINAL));
        let y = target_of(&time_out);
        // y = r + γ min Q'(s_final, a'): the untrained critic's Q' is not zero.
        assert!(
            (y - 1.5).abs() > 1e-4,
            "no bootstrap through the time-out: {y}"
        );
        // Without its FINAL record a time-out cannot be sampled at all.
        let mut lost = Shard::new(1, 10);
        lost.push(&record(0, 0, 1.5, flags::TERMINAL | flags::TRUNCATED));
        lost.push(&record(0, 2, 1.0, flags::TERMINAL));
        assert!((target_of(&lost) - 1.0).abs() < 1e-6);
    }

    #[test]
    fn n_step_targets_sum_discounted_rewards_and_bootstrap_with_gamma_to_the_m() {
        let (gamma, device) = (0.5, Device::Cpu);
        // Rewards 1, 2, 4, 8; the last step is a true terminal.
        let mut shard = Shard::new(1, 10);
        for (seq, (r, f)) in [(1.0, 0), (2.0, 0), (4.0, 0), (8.0, flags::TERMINAL)]
            .into_iter()
            .enumerate()
        {
            shard.push(&record(0, seq as u64, r, f));
        }
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        let samples = shard.sample_n_step(64, 2, &mut rng);
        let b = td_batch(&samples, gamma, &device).unwrap();
        let reward = b.reward.to_vec1::<f32>().unwrap();
        // By start: (the 2-step return by hand, gamma^m where it bootstraps).
        let expected = |seq: u64| match seq {
            0 => (1.0 + 0.5 * 2.0, Some(0.25)),
            1 => (2.0 + 0.5 * 4.0, Some(0.25)),
            2 => (4.0 + 0.5 * 8.0, None),
            3 => (8.0, None),
            _ => unreachable!(),
        };
        let mut discounts = b.discount.iter();
        for (s, r) in samples.iter().zip(&reward) {
            let (want, discount) = expected(s.transition.header.sequence);
            assert!((f64::from(*r) - want).abs() < 1e-6, "{r} vs {want}");
            assert_eq!(discount, s.next.map(|_| *discounts.next().unwrap()));
        }
        assert!(discounts.next().is_none());
        // Terminal rows are their return exactly; a bootstrapped row adds gamma^m Q'(s_{t+m}):
        // a 2-step row from 0 and a 1-step row from 1 bootstrap from the same record 2.
        let config = PolicyConfig::tiny();
        let policy = Policy::new(config.clone(), &device).unwrap();
        let critic = TwinCritic::new(&config, 5, &device).unwrap();
        let y = |s: Sampled<'_>| {
            let b = td_batch(&[s], gamma, &device).unwrap();
            let y = td_target(&policy, &critic, &b, 9)
                .unwrap()
                .to_vec1::<f32>()
                .unwrap();
            f64::from(y[0])
        };
        let ts: Vec<&Transition> = shard.iter().collect();
        let row = |i: usize, rewards: Vec<f32>, next: Option<usize>| Sampled {
            transition: ts[i],
            rewards,
            next: next.map(|j| ts[j]),
        };
        assert!((y(row(2, vec![4.0, 8.0], None)) - 8.0).abs() < 1e-6);
        let two_step = (y(row(0, vec![1.0, 2.0], Some(2))) - 2.0) / 0.25;
        let one_step = (y(row(1, vec![2.0], Some(2))) - 2.0) / 0.5;
        assert!(
            two_step.abs() > 1e-4,
            "Q' is not zero for an untrained critic"
        );
        assert!(
            (two_step - one_step).abs() < 1e-4,
            "{two_step} vs {one_step}"
        );
    }
}
