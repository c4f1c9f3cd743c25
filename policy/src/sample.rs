//! Batched DDPM sampling (docs/METHOD.md §1): N candidates for each of B states in one call, each
//! observation encoded once, goal-conditioned and no-goal candidates denoised together.

use std::time::{Duration, Instant};

use candle_core::{Device, Tensor};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::config::{PolicyConfig, PolicyError};
use crate::diffusion::{network_to_waypoints, standard_normal};
use crate::guidance::Guidance;
use crate::memory::Memory;
use crate::model::Policy;

/// Candidate chunks of one sampling call, robot-frame waypoints in metres.
#[derive(Debug, Clone)]
pub struct Samples {
    /// Goal-conditioned candidates, [B, n_goal, H, 2].
    pub goal: Tensor,
    /// Goal-agnostic candidates, [B, n_nogoal, H, 2].
    pub nogoal: Tensor,
    /// The states' goal-conditioned encoding, one row per state (for scoring the candidates
    /// without encoding the observations again).
    pub memory: Memory,
}

/// A [N, H, C] tensor of standard normal noise from `rng`.
fn noise(
    rng: &mut ChaCha8Rng,
    n: usize,
    c: &PolicyConfig,
    device: &Device,
) -> Result<Tensor, PolicyError> {
    let len = n * c.horizon * c.action_dim;
    let values: Vec<f32> = (0..len).map(|_| standard_normal(rng) as f32).collect();
    Ok(Tensor::from_vec(
        values,
        (n, c.horizon, c.action_dim),
        device,
    )?)
}

/// Samples `n_goal` goal-conditioned and `n_nogoal` no-goal candidates for each of the B states
/// (depth [B, 1, H, W] in metres, goals [B, 2] in metres, one embodiment id per state). All noise
/// comes from a ChaCha RNG seeded with `seed`, so the same call gives the same samples.
///
/// Routing (docs/METHOD.md §1): goal-conditioned candidates use the ft decoder with the embodiment
/// conditioning for k < finetuned_steps and the base above; no-goal candidates always use the
/// base. Steps that use the base denoise both branches as one batch.
pub fn sample(
    policy: &Policy,
    depth: &Tensor,
    goals: &Tensor,
    embodiments: &[u32],
    n_goal: usize,
    n_nogoal: usize,
    seed: u64,
) -> Result<Samples, PolicyError> {
    sample_guided(
        policy,
        depth,
        goals,
        embodiments,
        n_goal,
        n_nogoal,
        seed,
        None,
    )
}

/// [`sample`] with RTC guidance of the goal-conditioned candidates on the ft steps below
/// `guidance.steps` ([`crate::guidance`]); the no-goal candidates are never guided. With the
/// same seed, a guided call draws the same noise as an unguided one.
#[allow(clippy::too_many_arguments)]
pub fn sample_guided(
    policy: &Policy,
    depth: &Tensor,
    goals: &Tensor,
    embodiments: &[u32],
    n_goal: usize,
    n_nogoal: usize,
    seed: u64,
    guidance: Option<&Guidance>,
) -> Result<Samples, PolicyError> {
    let c = policy.config();
    let b = depth.dims().first().copied().unwrap_or(0);
    if b == 0 || n_goal + n_nogoal == 0 {
        return Err(PolicyError::InvalidRequest(format!(
            "nothing to sample: {b} states, {n_goal} + {n_nogoal} candidates"
        )));
    }
    if embodiments.len() != b {
        return Err(PolicyError::Shape {
            what: "embodiments",
            expected: format!("[{b}]"),
            got: vec![embodiments.len()],
        });
    }
    if let Some(&id) = embodiments.iter().find(|&&id| id as usize >= c.embodiments) {
        return Err(PolicyError::Embodiment {
            id,
            count: c.embodiments,
        });
    }
    if let Some(g) = guidance {
        g.check(b, n_goal, c.horizon)?;
    }
    let device = policy.device();
    // One encoding per state, shared by all its candidates.
    let states = policy.encode_observation(depth, Some(goals))?;
    let n_g = b * n_goal;
    let n_ng = b * n_nogoal;
    let mut parts = Vec::with_capacity(2);
    let mut ids = Vec::with_capacity(n_g + n_ng);
    if n_g > 0 {
        parts.push(states.repeat_interleave(n_goal)?);
        ids.extend(
            embodiments
                .iter()
                .flat_map(|&e| std::iter::repeat_n(e, n_goal)),
        );
    }
    if n_ng > 0 {
        parts.push(states.without_goal()?.repeat_interleave(n_nogoal)?);
        ids.extend(
            embodiments
                .iter()
                .flat_map(|&e| std::iter::repeat_n(e, n_nogoal)),
        );
    }
    let memory = Memory::cat(&parts.iter().collect::<Vec<_>>())?;
    let ids = Tensor::from_vec(ids, n_g + n_ng, device)?;

    let ddpm = policy.ddpm();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut x = noise(&mut rng, n_g + n_ng, c, device)?;
    for k in (0..c.diffusion_steps).rev() {
        let guide = guidance.filter(|g| n_g > 0 && k < g.steps && policy.uses_ft(k, true));
        let mut pull = None;
        let eps = if n_g > 0 && policy.uses_ft(k, true) {
            let goal_mem = memory.narrow(0, n_g)?;
            let goal_ids = ids.narrow(0, 0, n_g)?;
            let x_g = x.narrow(0, 0, n_g)?;
            let eps_g = match guide {
                Some(g) => {
                    let (grad, eps) = g.gradient(policy, &x_g, k, &goal_mem, &goal_ids)?;
                    pull = Some(grad.broadcast_mul(&g.scale(policy, k, b)?)?);
                    eps
                }
                None => policy.epsilon_inference(&x_g, k, &goal_mem, &goal_ids, true)?,
            };
            if n_ng > 0 {
                let nogoal_mem = memory.narrow(n_g, n_ng)?;
                let nogoal_ids = ids.narrow(0, n_g, n_ng)?;
                let x_ng = x.narrow(0, n_g, n_ng)?;
                let eps_ng = policy.epsilon_inference(&x_ng, k, &nogoal_mem, &nogoal_ids, false)?;
                Tensor::cat(&[eps_g, eps_ng], 0)?
            } else {
                eps_g
            }
        } else {
            policy.epsilon_inference(&x, k, &memory, &ids, false)?
        };
        let z = if k > 0 {
            Some(noise(&mut rng, n_g + n_ng, c, device)?)
        } else {
            None
        };
        x = ddpm.step(&x, &eps, k, z.as_ref())?;
        if let Some(pull) = pull {
            // eq. 15 (docs/METHOD.md §6): x_{k-1} = μ_k + σ_k z + sqrt(ᾱ_k) η g on the goal rows.
            let goal_rows = (x.narrow(0, 0, n_g)? + pull)?;
            x = if n_ng > 0 {
                Tensor::cat(&[goal_rows, x.narrow(0, n_g, n_ng)?], 0)?
            } else {
                goal_rows
            };
        }
    }
    let waypoints = network_to_waypoints(&x, c.action_scale)?;
    let shape = |n: usize| (b, n, c.horizon, c.action_dim);
    let goal = waypoints.narrow(0, 0, n_g)?.reshape(shape(n_goal))?;
    let nogoal = waypoints.narrow(0, n_g, n_ng)?.reshape(shape(n_nogoal))?;
    Ok(Samples {
        goal,
        nogoal,
        memory: states,
    })
}

/// Benchmark: planning decisions per second on the CPU for a freshly initialised policy with
/// `config`. One decision = one state's `candidates` samples through all K steps, half of
/// them goal-conditioned and half no-goal (docs/METHOD.md §2 draws both kinds per state); each call
/// plans `batch` states. Runs for at least `seconds`.
pub fn decisions_per_second(
    config: &PolicyConfig,
    batch: usize,
    candidates: usize,
    seconds: f64,
) -> Result<f64, PolicyError> {
    if batch == 0 || candidates == 0 || !(seconds.is_finite() && seconds > 0.0) {
        return Err(PolicyError::InvalidRequest(format!(
            "benchmark needs batch, candidates and seconds > 0 (got {batch}, {candidates}, {seconds})"
        )));
    }
    let device = Device::Cpu;
    let policy = Policy::new(config.clone(), &device)?;
    let depth = (Tensor::rand(
        0f32,
        1f32,
        (batch, 1, config.depth_height, config.depth_width),
        &device,
    )? * config.depth_max_m)?;
    let goals = Tensor::rand(-5f32, 5f32, (batch, 2), &device)?;
    let embodiments: Vec<u32> = (0..batch)
        .map(|i| (i % config.embodiments) as u32)
        .collect();
    let n_goal = candidates.div_ceil(2);
    let n_nogoal = candidates - n_goal;
    let budget = Duration::from_secs_f64(seconds);
    // One untimed call warms caches and allocations.
    sample(&policy, &depth, &goals, &embodiments, n_goal, n_nogoal, 0)?;
    let start = Instant::now();
    let mut calls = 0u64;
    while start.elapsed() < budget || calls == 0 {
        sample(
            &policy,
            &depth,
            &goals,
            &embodiments,
            n_goal,
            n_nogoal,
            calls,
        )?;
        calls += 1;
    }
    Ok((calls as f64 * batch as f64) / start.elapsed().as_secs_f64())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::diffusion::waypoints_to_network;
    use crate::guidance::prefix_weights;
    use crate::guidance::tests::seeded;
    use crate::model::tests::max_abs_diff;

    fn setup(b: usize) -> (Policy, Tensor, Tensor, Vec<u32>) {
        let config = PolicyConfig::default();
        let dev = Device::Cpu;
        let policy = Policy::new(config.clone(), &dev).expect("policy");
        let depth =
            (Tensor::rand(0f32, 1f32, (b, 1, 48, 64), &dev).expect("depth") * 5.0).expect("scale");
        let goals = Tensor::rand(-8f32, 8f32, (b, 2), &dev).expect("goals");
        let ids = (0..b as u32).map(|i| i % 3).collect();
        (policy, depth, goals, ids)
    }

    #[test]
    fn samples_equal_those_of_the_composed_layers() {
        let (policy, depth, goals, ids) = setup(3);
        let fused = sample(&policy, &depth, &goals, &ids, 8, 8, 11).expect("fused");
        let composed = crate::fused::composed::with(|| {
            sample(&policy, &depth, &goals, &ids, 8, 8, 11).expect("composed")
        });
        for (a, b) in [
            (&fused.goal, &composed.goal),
            (&fused.nogoal, &composed.nogoal),
        ] {
            assert!(
                max_abs_diff(a, b) < 1e-4,
                "samples differ by {}",
                max_abs_diff(a, b)
            );
        }
    }

    #[test]
    fn batched_sampling_shapes() {
        let (policy, depth, goals, ids) = setup(2);
        let s = sample(&policy, &depth, &goals, &ids, 3, 2, 7).expect("sample");
        assert_eq!(s.goal.dims(), [2, 3, 24, 2]);
        assert_eq!(s.nogoal.dims(), [2, 2, 24, 2]);
        let only_goal = sample(&policy, &depth, &goals, &ids, 4, 0, 7).expect("sample");
        assert_eq!(only_goal.goal.dims(), [2, 4, 24, 2]);
        assert_eq!(only_goal.nogoal.dims(), [2, 0, 24, 2]);
        let only_nogoal = sample(&policy, &depth, &goals, &ids, 0, 1, 7).expect("sample");
        assert_eq!(only_nogoal.nogoal.dims(), [2, 1, 24, 2]);
        assert!(sample(&policy, &depth, &goals, &ids, 0, 0, 7).is_err());
        assert!(matches!(
            sample(&policy, &depth, &goals, &[0, 3], 1, 1, 7),
            Err(PolicyError::Embodiment { id: 3, .. })
        ));
        assert!(sample(&policy, &depth, &goals, &[0], 1, 1, 7).is_err());
    }

    #[test]
    fn same_seed_same_samples_other_seed_other_samples() {
        let (policy, depth, goals, ids) = setup(2);
        let a = sample(&policy, &depth, &goals, &ids, 4, 4, 11).expect("a");
        let b = sample(&policy, &depth, &goals, &ids, 4, 4, 11).expect("b");
        let c = sample(&policy, &depth, &goals, &ids, 4, 4, 12).expect("c");
        assert_eq!(max_abs_diff(&a.goal, &b.goal), 0.0);
        assert_eq!(max_abs_diff(&a.nogoal, &b.nogoal), 0.0);
        assert!(max_abs_diff(&a.goal, &c.goal) > 1e-4);
        // A second policy with the same config seed is the same network.
        let twin = Policy::new(PolicyConfig::default(), &Device::Cpu).expect("twin");
        let d = sample(&twin, &depth, &goals, &ids, 4, 4, 11).expect("d");
        assert_eq!(max_abs_diff(&a.goal, &d.goal), 0.0);
    }

    #[test]
    fn nogoal_branch_differs_from_goal_branch() {
        let (policy, depth, goals, ids) = setup(1);
        // Same seed and same count: the initial noise of the goal candidates of one call equals
        // that of the no-goal candidates of the other, so only the branch differs.
        let g = sample(&policy, &depth, &goals, &ids, 4, 0, 5).expect("goal");
        let ng = sample(&policy, &depth, &goals, &ids, 0, 4, 5).expect("nogoal");
        assert!(max_abs_diff(&g.goal, &ng.nogoal) > 1e-4);
    }

    /// Σ W (x̂ − y)² per goal candidate of `s`, network units.
    fn weighted_distance(s: &Samples, guide: &Guidance) -> Vec<f32> {
        let (b, n, h, a) = s.goal.dims4().unwrap();
        let net = waypoints_to_network(&s.goal.reshape((b * n, h, a)).unwrap(), 4.0).unwrap();
        let y: Vec<Vec<Vec<f32>>> = guide.target.to_vec3().unwrap();
        let w: Vec<Vec<f32>> = guide.weights.to_vec2().unwrap();
        let x: Vec<Vec<Vec<f32>>> = net.to_vec3().unwrap();
        x.iter()
            .enumerate()
            .map(|(row, chunk)| {
                let st = row / n;
                chunk
                    .iter()
                    .enumerate()
                    .map(|(i, p)| {
                        w[st][i] * ((p[0] - y[st][i][0]).powi(2) + (p[1] - y[st][i][1]).powi(2))
                    })
                    .sum()
            })
            .collect()
    }

    #[test]
    fn guidance_pulls_the_goal_candidates_toward_the_previous_chunk() {
        let policy = Policy::new(PolicyConfig::tiny(), &Device::Cpu).unwrap();
        let c = policy.config().clone();
        let dev = Device::Cpu;
        let depth = seeded(&[2, 1, c.depth_height, c.depth_width], 0.5, 4.0, 5);
        let goals = Tensor::new(&[[3f32, 1.0], [2.0, -2.0]], &dev).unwrap();
        let ids = [0, 2];
        // A gentle left curve for state 0; state 1 has no previous chunk (zero weights).
        let target: Vec<f32> = (0..24).flat_map(|i| [0.6f32, 0.02 * i as f32]).collect();
        let target = Tensor::from_vec([target.clone(), target].concat(), (2, 24, 2), &dev).unwrap();
        let w0 = prefix_weights(24, 20);
        let weights = Tensor::from_vec([w0, vec![0.0; 24]].concat(), (2, 24), &dev).unwrap();
        let guide = Guidance {
            target,
            weights,
            eta: vec![0.5; 6],
            steps: 6,
        };
        let free = sample(&policy, &depth, &goals, &ids, 6, 2, 9).unwrap();
        let guided = sample_guided(&policy, &depth, &goals, &ids, 6, 2, 9, Some(&guide)).unwrap();
        let (d_free, d_guided) = (
            weighted_distance(&free, &guide),
            weighted_distance(&guided, &guide),
        );
        for j in 0..6 {
            assert!(
                d_guided[j] < 0.8 * d_free[j],
                "candidate {j}: {} vs {}",
                d_guided[j],
                d_free[j]
            );
        }
        // The unguided state and the no-goal candidates come out as without guidance.
        let state1 = |s: &Samples| s.goal.get(1).unwrap();
        assert!(max_abs_diff(&state1(&free), &state1(&guided)) < 1e-4);
        assert!(max_abs_diff(&free.nogoal, &guided.nogoal) < 1e-4);
        let wrong = Guidance {
            eta: vec![0.5; 5],
            ..guide
        };
        assert!(sample_guided(&policy, &depth, &goals, &ids, 6, 2, 9, Some(&wrong)).is_err());
    }

    #[test]
    fn decisions_per_second_runs() {
        for batch in [1, 8] {
            let rate =
                decisions_per_second(&PolicyConfig::default(), batch, 16, 1.0).expect("bench");
            assert!(rate > 0.0);
            println!("decisions/s (B = {batch}, 16 candidates x 10 steps): {rate:.1}");
        }
        assert!(decisions_per_second(&PolicyConfig::default(), 0, 16, 0.2).is_err());
    }
}
