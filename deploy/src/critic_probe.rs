//! Does a critic rank chunks by the progress they make? The A* oracle drives the robots (so
//! the states are ones a good policy visits); at every decision the policy's N
//! goal-conditioned candidates and the oracle's own chunk are scored by min(Q1, Q2) and by
//! the policy's filtering head, and each candidate's path progress is measured on the
//! episode's cost-to-go field: Δ = cost-to-go now − cost-to-go at the point the robot would
//! reach in one macro step at full speed (the Δ of docs/METHOD.md §5's φ, without the physics).
//! A critic that knows where the goal is ranks the candidates like Δ (Spearman ρ near 1);
//! one that does not gives ρ near 0. The filtering head is the baseline on the same states;
//! without a critic (a pretrained base checkpoint) it is all the probe reports.

use candle_core::Tensor;
use rayon::prelude::*;
use serde::Serialize;
use xnavdp_env::embodiment::Embodiment;
use xnavdp_env::oracle::Oracle;
use xnavdp_env::progress::{JobCounter, Progress};
use xnavdp_env::vec_env::{EnvConfig, EnvError, VecEnv};
use xnavdp_policy::model::Policy;
use xnavdp_policy::perturb::{chunks_of, network_units};
use xnavdp_policy::rank::spearman;
use xnavdp_policy::sample::sample;
use xnavdp_scenes::RobotId;
use xnavdp_scenes::split::Split;
use xnavdp_scenes::virtual_camera::VirtualMount;

use crate::depth_score::DepthView;
use crate::eval::first_scenes;
use crate::policy_planner::{ChunkScorer, observation_batch, scorer_values};

const H: usize = xnavdp_env::oracle::CHUNK_LEN;

/// What to probe.
#[derive(Clone, Debug, Serialize)]
pub struct ProbeConfig {
    pub split: Split,
    pub robots: Vec<RobotId>,
    /// The first N scenes of each kind.
    pub scenes: usize,
    /// Envs per (scene, robot) and decisions each.
    pub envs: usize,
    pub decisions: usize,
    /// Policy candidates per state.
    pub candidates: usize,
    pub seed: u64,
    /// Per robot, the camera its policy sees through where it is not its embodiment's
    /// (docs/METHOD.md, "Virtual camera"); the depth score reads the same image.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub virtual_camera: Vec<VirtualMount>,
}

/// Means over the probed states (each statistic over the states where it is defined).
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct ProbeReport {
    pub states: usize,
    /// Spearman ρ between the candidates' progress Δ and their min(Q1, Q2) (`None`
    /// without a critic), and their filtering score.
    pub rho_q: Option<f64>,
    pub rho_filter: f64,
    /// Spearman ρ between Δ and the depth score ([`crate::depth_score::DepthView::score`]),
    /// the deployable selector read off the depth image.
    pub rho_depth: f64,
    /// Spearman ρ between Δ and the label the filtering head is trained on
    /// ([`xnavdp_env::dataset::chunk_score`], on the map): how well the head could rank
    /// if it learned its label perfectly.
    pub rho_label: f64,
    /// The same for the label read one macro step along the chunk
    /// ([`xnavdp_env::dataset::chunk_label`] at [`EnvConfig::macro_reach_m`]).
    pub rho_label_reach: f64,
    /// Share of the policy's candidates whose Q (filtering score) is below the oracle
    /// chunk's: 1 = the oracle's chunk always ranks first.
    pub oracle_above_q: Option<f64>,
    pub oracle_above_filter: f64,
    /// The same share measured by Δ itself: how much better the oracle's chunk really is.
    pub oracle_above_progress: f64,
    /// Mean progress Δ (cost units, 0.1 m cells) of the candidates that stay in free space
    /// and of the oracle chunk, and the share of candidates that do not.
    pub progress_candidates: f64,
    pub progress_oracle: f64,
    pub blocked: f64,
    /// Mean path length (m) of the candidates and of the oracle's chunk.
    pub length_candidates: f64,
    pub length_oracle: f64,
    /// Mean within-state std of Q over the candidates.
    pub q_spread: Option<f64>,
    /// Mean within-state std of Δ over the candidates in free space: the signal a critic
    /// must resolve (×0.0075 per cost unit in macro reward for forward progress,
    /// docs/METHOD.md §5 and §2).
    pub progress_spread: f64,
}

impl std::fmt::Display for ProbeReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let opt = |v: Option<f64>, digits: usize| {
            v.map_or("n/a".to_string(), |v| format!("{v:.digits$}"))
        };
        writeln!(
            f,
            "{} states: Spearman ρ(progress, Q) {}, ρ(progress, filtering score) {:.3}, \
             ρ(progress, depth score) {:.3} (the label at the chunk's end: {:.3}, one macro \
             step along: {:.3})",
            self.states,
            opt(self.rho_q, 3),
            self.rho_filter,
            self.rho_depth,
            self.rho_label,
            self.rho_label_reach
        )?;
        writeln!(
            f,
            "oracle chunk above the candidates by Q {}, by filtering score {:.3}, by progress {:.3}",
            opt(self.oracle_above_q, 3),
            self.oracle_above_filter,
            self.oracle_above_progress
        )?;
        writeln!(
            f,
            "progress Δ (0.1 m cells): candidates {:.2}, oracle {:.2}, within a state's \
             candidates ±{:.2}; candidates blocked {:.3}; Q spread {}",
            self.progress_candidates,
            self.progress_oracle,
            self.progress_spread,
            self.blocked,
            opt(self.q_spread, 4)
        )?;
        write!(
            f,
            "path length (m): candidates {:.2}, oracle {:.2}",
            self.length_candidates, self.length_oracle
        )
    }
}

/// The share of `others` strictly below `x` (ties count half).
fn share_below(x: f64, others: &[f64]) -> f64 {
    let score: f64 = others
        .iter()
        .map(|&o| match o.total_cmp(&x) {
            std::cmp::Ordering::Less => 1.0,
            std::cmp::Ordering::Equal => 0.5,
            std::cmp::Ordering::Greater => 0.0,
        })
        .sum();
    score / others.len().max(1) as f64
}

/// The point of a robot-frame chunk at arc length `reach` (its end if shorter).
pub fn point_at(chunk: &[[f64; 2]], reach: f64) -> [f64; 2] {
    let mut prev = [0.0, 0.0];
    let mut travelled = 0.0;
    for &p in chunk {
        let step = (p[0] - prev[0]).hypot(p[1] - prev[1]);
        if travelled + step >= reach && step > 0.0 {
            let t = (reach - travelled) / step;
            return [
                prev[0] + t * (p[0] - prev[0]),
                prev[1] + t * (p[1] - prev[1]),
            ];
        }
        travelled += step;
        prev = p;
    }
    prev
}

/// The length (m) of a robot-frame chunk's polyline from the robot.
pub fn path_length(chunk: &[[f64; 2]]) -> f64 {
    let mut prev = [0.0, 0.0];
    let mut total = 0.0;
    for &p in chunk {
        total += (p[0] - prev[0]).hypot(p[1] - prev[1]);
        prev = p;
    }
    total
}

/// What one probed state gives; ρ is undefined where a side is constant.
struct StateStats {
    rho_q: Option<f64>,
    rho_filter: Option<f64>,
    rho_depth: Option<f64>,
    rho_label: Option<f64>,
    rho_label_reach: Option<f64>,
    oracle_above_q: Option<f64>,
    oracle_above_filter: f64,
    oracle_above_progress: f64,
    progress_candidates: f64,
    progress_oracle: f64,
    blocked: f64,
    length_candidates: f64,
    length_oracle: f64,
    q_spread: Option<f64>,
    progress_spread: f64,
}

/// Means over the states (ρ over the states where it is defined; the Q figures `None`
/// without a critic).
fn report(states: &[StateStats], with_critic: bool) -> ProbeReport {
    let n = states.len().max(1) as f64;
    let mean = |f: fn(&StateStats) -> f64| states.iter().map(f).sum::<f64>() / n;
    let mean_defined = |f: fn(&StateStats) -> Option<f64>| {
        let v: Vec<f64> = states.iter().filter_map(f).collect();
        v.iter().sum::<f64>() / v.len().max(1) as f64
    };
    ProbeReport {
        states: states.len(),
        rho_q: with_critic.then(|| mean_defined(|s| s.rho_q)),
        rho_filter: mean_defined(|s| s.rho_filter),
        rho_depth: mean_defined(|s| s.rho_depth),
        rho_label: mean_defined(|s| s.rho_label),
        rho_label_reach: mean_defined(|s| s.rho_label_reach),
        oracle_above_q: with_critic.then(|| mean_defined(|s| s.oracle_above_q)),
        oracle_above_filter: mean(|s| s.oracle_above_filter),
        oracle_above_progress: mean(|s| s.oracle_above_progress),
        progress_candidates: mean(|s| s.progress_candidates),
        progress_oracle: mean(|s| s.progress_oracle),
        blocked: mean(|s| s.blocked),
        length_candidates: mean(|s| s.length_candidates),
        length_oracle: mean(|s| s.length_oracle),
        q_spread: with_critic.then(|| mean_defined(|s| s.q_spread)),
        progress_spread: mean(|s| s.progress_spread),
    }
}

/// Population standard deviation (0 for an empty slice).
fn std_dev(v: &[f64]) -> f64 {
    let n = v.len().max(1) as f64;
    let mean = v.iter().sum::<f64>() / n;
    (v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n).sqrt()
}

/// Probes `critic` (when there is one) and `policy`'s filtering head on the states of oracle
/// rollouts. Deterministic for a config: the oracle, the scenes and the sampling seeds are
/// fixed.
pub fn probe(
    policy: &Policy,
    critic: Option<&dyn ChunkScorer>,
    config: &ProbeConfig,
    progress: Progress<'_>,
) -> Result<ProbeReport, EnvError> {
    if config.envs == 0 || config.decisions == 0 || config.candidates < 2 {
        return Err(EnvError::Config(
            "probe: needs envs, decisions and at least 2 candidates".into(),
        ));
    }
    let scenes = first_scenes(config.split, Some(config.scenes));
    let jobs: Vec<(usize, RobotId)> = (0..scenes.len())
        .flat_map(|k| config.robots.iter().map(move |&r| (k, r)))
        .collect();
    let counter = JobCounter::new(jobs.len(), progress);
    let per_job = jobs
        .into_par_iter()
        .map(|(k, robot)| {
            let env_config = EnvConfig {
                envs: config.envs,
                render_depth: true,
                cost_to_go_patch: critic.is_some_and(|c| c.reads_cost_to_go()),
                seed: config.seed.wrapping_mul(7919).wrapping_add(k as u64),
                ..EnvConfig::default()
            };
            let embodiment = Embodiment::builtin(robot).seen_through(&config.virtual_camera);
            let mut env = VecEnv::new(scenes[k].generate(), env_config, &[embodiment])?;
            let stats = probe_env(policy, critic, config, &mut env, k as u64);
            counter.finished_one();
            stats
        })
        .collect::<Result<Vec<Vec<StateStats>>, EnvError>>()?;
    Ok(report(
        &per_job.into_iter().flatten().collect::<Vec<_>>(),
        critic.is_some(),
    ))
}

fn probe_env(
    policy: &Policy,
    critic: Option<&dyn ChunkScorer>,
    config: &ProbeConfig,
    env: &mut VecEnv,
    job: u64,
) -> Result<Vec<StateStats>, EnvError> {
    let c = policy.config();
    let device = policy.device().clone();
    let mut oracle = Oracle::new();
    let mut stats = Vec::new();
    for decision in 0..config.decisions {
        let (depth, goals, ids) = observation_batch(policy, env)?;
        let b = ids.len();
        let seed = config.seed ^ (job << 32) ^ decision as u64;
        // The candidates `plan` would choose among (same seed, same samples), with the
        // states' encoding that sampling made.
        let samples = sample(policy, &depth, &goals, &ids, config.candidates, 0, seed)?;
        let oracle_chunks: Vec<Vec<[f64; 2]>> = (0..b).map(|i| oracle.chunk(env, i)).collect();
        // Per state: the N candidates then the oracle's chunk, robot frame, metres.
        let chunks: Vec<Vec<Vec<[f64; 2]>>> = chunks_of(&samples.goal)?
            .into_iter()
            .zip(&oracle_chunks)
            .map(|(mut all, o)| {
                all.push(o.clone());
                all
            })
            .collect();
        let per_state = config.candidates + 1;
        let flat: Vec<f32> = chunks
            .iter()
            .flatten()
            .flat_map(|ch| network_units::<H>(ch, c.action_scale))
            .flatten()
            .collect();
        let x = Tensor::from_vec(flat, (b * per_state, H, 2), &device)?;
        let q = critic
            .map(|critic| scorer_values(critic, env, &samples.memory, &x, per_state))
            .transpose()?;
        let memory = samples.memory.repeat_interleave(per_state)?;
        let filter = policy
            .score(&memory, &x)
            .and_then(|t| Ok(t.to_vec1::<f32>()?))?;
        let reach = env.config().macro_reach_m();
        let observations = env.observations();
        for i in 0..b {
            let (xy, yaw) = env.pose(i);
            let now = env.cost_to_goal(i);
            let progress: Vec<f64> = chunks[i]
                .iter()
                .map(|ch| {
                    let p = point_at(ch, reach);
                    let world = [
                        xy[0] + p[0] * yaw.cos() - p[1] * yaw.sin(),
                        xy[1] + p[0] * yaw.sin() + p[1] * yaw.cos(),
                    ];
                    // Into an obstacle or off the map: as bad as any chunk can be.
                    let after = env.cost_to_goal_at(i, world);
                    if after.is_finite() && now.is_finite() {
                        now - after
                    } else {
                        f64::NEG_INFINITY
                    }
                })
                .collect();
            let of_state = |v: &[f32]| -> Vec<f64> {
                v[i * per_state..(i + 1) * per_state]
                    .iter()
                    .map(|&x| f64::from(x))
                    .collect()
            };
            let (qs, fs) = (q.as_deref().map(of_state), of_state(&filter));
            let n = config.candidates;
            let (cand_progress, oracle_progress) = (&progress[..n], progress[n]);
            if !now.is_finite() || !oracle_progress.is_finite() {
                continue;
            }
            let finite: Vec<f64> = cand_progress
                .iter()
                .copied()
                .filter(|d| d.is_finite())
                .collect();
            let lengths: Vec<f64> = chunks[i].iter().map(|ch| path_length(ch)).collect();
            let mut labels_at = |at| -> Option<Vec<f64>> {
                oracle
                    .score_chunks(env, i, &chunks[i][..n], at)
                    .map(|l| l.into_iter().map(f64::from).collect())
            };
            let (labels, labels_reach) = (labels_at(None), labels_at(Some(reach)));
            let (o, e) = (observations[i], env.embodiment(i));
            let view = DepthView::new(&o.depth, e.intrinsics(), &e.policy_body())?;
            let depth_scores: Vec<f64> = chunks[i][..n]
                .iter()
                .map(|ch| f64::from(view.score(o.goal.map(f64::from), ch, None)))
                .collect();
            stats.push(StateStats {
                rho_q: qs.as_ref().and_then(|qs| spearman(cand_progress, &qs[..n])),
                rho_filter: spearman(cand_progress, &fs[..n]),
                rho_depth: spearman(cand_progress, &depth_scores),
                rho_label: labels.and_then(|l| spearman(cand_progress, &l)),
                rho_label_reach: labels_reach.and_then(|l| spearman(cand_progress, &l)),
                oracle_above_q: qs.as_ref().map(|qs| share_below(qs[n], &qs[..n])),
                oracle_above_filter: share_below(fs[n], &fs[..n]),
                oracle_above_progress: share_below(oracle_progress, cand_progress),
                progress_candidates: finite.iter().sum::<f64>() / finite.len().max(1) as f64,
                progress_oracle: oracle_progress,
                blocked: (n - finite.len()) as f64 / n as f64,
                length_candidates: lengths[..n].iter().sum::<f64>() / n as f64,
                length_oracle: lengths[n],
                q_spread: qs.as_ref().map(|qs| std_dev(&qs[..n])),
                progress_spread: std_dev(&finite),
            });
        }
        env.step(&oracle_chunks)?;
    }
    Ok(stats)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use std::path::PathBuf;
    use std::sync::Mutex;
    use xnavdp_policy::config::PolicyError;
    use xnavdp_policy::cost_to_go;
    use xnavdp_policy::diffusion::network_to_waypoints;
    use xnavdp_policy::memory::Memory;

    /// Scores a chunk by how far the cost-to-go patch says its point one macro step along
    /// is closer to the goal: what the probe's Δ measures, read off the privileged input.
    struct ByPatch {
        scale: f64,
        reach: f64,
    }

    impl ChunkScorer for ByPatch {
        fn reads_cost_to_go(&self) -> bool {
            true
        }

        fn values(&self, memory: &Memory, chunks: &Tensor) -> Result<Vec<f32>, PolicyError> {
            let patches = memory.cost_to_go().expect("the patch").to_vec2::<f32>()?;
            let waypoints = network_to_waypoints(chunks, self.scale)?.to_vec3::<f32>()?;
            Ok(patches
                .iter()
                .zip(&waypoints)
                .map(|(patch, chunk)| {
                    let chunk: Vec<[f64; 2]> = chunk
                        .iter()
                        .map(|p| [f64::from(p[0]), f64::from(p[1])])
                        .collect();
                    -cost_to_go::lookup(patch, point_at(&chunk, self.reach))
                })
                .collect())
        }
    }

    /// Uniform noise, whatever the chunk.
    struct Random(Mutex<rand_chacha::ChaCha8Rng>);

    impl ChunkScorer for Random {
        fn reads_cost_to_go(&self) -> bool {
            false
        }

        fn values(&self, memory: &Memory, _: &Tensor) -> Result<Vec<f32>, PolicyError> {
            let mut rng = self.0.lock().expect("not poisoned");
            Ok((0..memory.len()).map(|_| rng.random::<f32>()).collect())
        }
    }

    #[test]
    fn a_scorer_built_to_rank_by_progress_probes_near_one_and_noise_near_zero() {
        let path = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
            .join("../checkpoints/navdp-tiny-onerun.safetensors");
        let policy = xnavdp_policy::load::load_policy(&path).unwrap();
        let config = ProbeConfig {
            split: Split::Train,
            robots: vec![RobotId::Dingo],
            scenes: 1,
            envs: 2,
            decisions: 4,
            candidates: 12,
            seed: 7,
            // Dingo's own camera: the figures below were measured there.
            virtual_camera: vec!["dingo=off".parse().unwrap()],
        };
        let reach = EnvConfig::default().macro_reach_m();
        let by_patch = ByPatch {
            scale: policy.config().action_scale,
            reach,
        };
        let quiet = |_: usize, _: usize| {};
        let r = probe(&policy, Some(&by_patch), &config, &quiet).unwrap();
        assert!(r.states >= 8, "{r:?}");
        let rho = r.rho_q.unwrap();
        // 0.74 measured: the patch is 0.3 m coarse and clipped, the probe's Δ is read on
        // the exact field; far from the noise below.
        assert!(
            rho > 0.6,
            "ρ of a scorer that reads progress off the map: {rho}"
        );
        let noise = Random(Mutex::new(rand_chacha::ChaCha8Rng::seed_from_u64(1)));
        let r = probe(&policy, Some(&noise), &config, &quiet).unwrap();
        let rho = r.rho_q.unwrap();
        assert!(rho.abs() < 0.25, "ρ of noise: {rho}");
        // Without a scorer only the filtering score is reported, on the same states.
        let r = probe(&policy, None, &config, &quiet).unwrap();
        assert!(r.rho_q.is_none() && r.q_spread.is_none());
        // Through the virtual camera of Dingo's definition the oracle drives the same states,
        // and the policy samples other candidates from what it sees there.
        let seeing = ProbeConfig {
            virtual_camera: Vec::new(),
            ..config.clone()
        };
        let v = probe(&policy, None, &seeing, &quiet).unwrap();
        assert_eq!((v.states, v.length_oracle), (r.states, r.length_oracle));
        assert_ne!(v.length_candidates, r.length_candidates);
    }

    #[test]
    fn points_along_a_chunk_by_arc_length() {
        let chunk = [[1.0, 0.0], [1.0, 1.0], [1.0, 2.0]];
        assert_eq!(point_at(&chunk, 0.5), [0.5, 0.0]);
        assert_eq!(point_at(&chunk, 1.5), [1.0, 0.5]);
        assert_eq!(point_at(&chunk, 10.0), [1.0, 2.0]);
        assert_eq!(path_length(&chunk), 3.0);
        assert_eq!(share_below(2.0, &[1.0, 2.0, 3.0, 0.0]), 0.625);
        assert_eq!(std_dev(&[1.0, 3.0]), 1.0);
        assert_eq!(std_dev(&[]), 0.0);
    }
}
