//! DAgger rounds of imitation pretraining (docs/METHOD.md, "DAgger"): closed-loop rollouts
//! of the current policy on the train scenes with the nominal robot, executed as the
//! evaluator executes them (a new chunk every `latency_s`), every visited state labelled with
//! the oracle's chunk from the pose the robot reached — pressed against a wall, facing away
//! from the goal, in a dead end — and, with probability β per decision, the oracle's chunk
//! executed instead of the policy's (β-mixing, Ross et al. 2011). Beside each label the
//! policy's own samples are scored ([`xnavdp_env::dataset::chunk_score`]), so the filtering
//! score learns to rank what it ranks at inference. With [`Teacher::Lookahead`] the label is
//! instead the policy's own sample whose copy of the simulation ends best (docs/METHOD.md,
//! "The lookahead pick"), recorded where it ends better than the deployed pick.

use std::sync::Arc;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use xnavdp_env::dataset::{LabelAt, to_f32};
use xnavdp_env::embodiment::Embodiment;
use xnavdp_env::oracle::Oracle;
use xnavdp_env::progress::{JobCounter, Progress};
use xnavdp_env::rollout::run_first_episodes;
use xnavdp_env::vec_env::{EnvConfig, EnvError, VecEnv, wrap_angle};
use xnavdp_policy::config::ConfigError;
use xnavdp_policy::dataset::{Dataset, SCORE_CANDIDATES};
use xnavdp_policy::model::Policy;
use xnavdp_scenes::RobotId;
use xnavdp_scenes::split::SceneEntry;

use crate::plan::plan;
use crate::policy_planner::{Lookahead, PolicyPlanner, observation_batch};

/// What labels a visited state.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Teacher {
    /// The oracle's chunk from the pose the robot reached.
    #[default]
    Oracle,
    /// The best of the policy's own samples by [`PolicyPlanner`]'s lookahead values
    /// (privileged: it runs copies of the simulation), kept only where it beats the sample
    /// the deployed pick executes by [`DaggerConfig::lookahead_margin`]: where the two end
    /// alike the label would distil the policy onto itself, which narrows its samples
    /// (docs/RESULTS.md, twenty-second session).
    Lookahead,
}

/// How the DAgger rounds run.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DaggerConfig {
    /// Rounds after the expert-data round.
    pub rounds: usize,
    /// β of round 1, the probability that the oracle drives a decision; round r uses
    /// β₁ · decay^(r − 1).
    pub beta: f64,
    pub beta_decay: f64,
    /// Envs per scene in a round (each runs at least one episode).
    pub envs_per_scene: usize,
    /// The policy's samples per decision: the best by its filtering score is executed, as
    /// in evaluation, and the first `scored` are scored as candidates.
    pub candidates: usize,
    /// The policy's samples scored per recorded state beside the oracle's chunk:
    /// [`SCORE_CANDIDATES`] − 1 for pretraining's aggregate; a filtering-score fit scores
    /// many more.
    pub scored: usize,
    /// Where the labels read progress.
    pub label: LabelAt,
    /// What labels a state: the oracle, or the lookahead among the policy's samples.
    pub teacher: Teacher,
    /// [`Teacher::Lookahead`]: decisions the deployed pick (one sample each) drives in a
    /// candidate's copy after the candidate's own.
    pub lookahead_decisions: usize,
    /// [`Teacher::Lookahead`]: how much better than the deployed pick's the label's value
    /// must be (geodesic metres left; reaching the goal, sooner, or not failing count more).
    pub lookahead_margin: f64,
    /// The robots that drive, one per env in turn (pretraining: the nominal robot).
    pub robots: Vec<RobotId>,
    /// Record every n-th decision of an env (consecutive decisions 0.4 s apart are near
    /// duplicates).
    pub record_every: usize,
    /// ... and only when the robot moved at least `min_move_m` or turned `min_turn_rad`
    /// since that env's last record: a robot pressed against a wall stays in one state for
    /// up to 12 s, which would otherwise be recorded every 0.8 s.
    pub min_move_m: f64,
    pub min_turn_rad: f64,
    /// Seconds each chunk runs before the next replaces it (the evaluator's latency).
    pub latency_s: f64,
    /// Optimiser steps on the aggregate after each round.
    pub steps_per_round: usize,
    /// The share of every minibatch after round 1 drawn from the rounds' states (they are a
    /// few percent of the aggregate: drawn uniformly, the policy would barely see them).
    pub share: f64,
}

impl Default for DaggerConfig {
    fn default() -> Self {
        DaggerConfig {
            rounds: 0,
            beta: 0.5,
            beta_decay: 0.5,
            envs_per_scene: 3,
            candidates: 4,
            scored: SCORE_CANDIDATES - 1,
            label: LabelAt::ChunkEnd,
            teacher: Teacher::Oracle,
            lookahead_decisions: 6,
            lookahead_margin: 0.25,
            robots: vec![RobotId::Dingo],
            record_every: 2,
            min_move_m: 0.1,
            min_turn_rad: 0.2,
            latency_s: 0.4,
            steps_per_round: 2000,
            share: 0.5,
        }
    }
}

impl DaggerConfig {
    /// β of round `r` (1-based); round 0 is the expert's data (β = 1).
    pub fn beta_at(&self, r: usize) -> f64 {
        if r == 0 {
            return 1.0;
        }
        (self.beta * self.beta_decay.powi(r as i32 - 1)).clamp(0.0, 1.0)
    }

    /// A clear message for values no round can run with.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let bad = |key: &str, rule: String| Err(ConfigError::new(key, rule));
        for (key, x) in [
            ("beta", self.beta),
            ("beta_decay", self.beta_decay),
            ("share", self.share),
        ] {
            if !(0.0..=1.0).contains(&x) {
                return bad(key, format!("must lie in [0, 1], got {x}"));
            }
        }
        for (key, n) in [
            ("envs_per_scene", self.envs_per_scene),
            ("record_every", self.record_every),
            ("scored", self.scored),
        ] {
            if n == 0 {
                return bad(key, "must be at least 1".into());
            }
        }
        if self.candidates < self.scored {
            return bad(
                "candidates",
                format!(
                    "{} must be at least scored ({})",
                    self.candidates, self.scored
                ),
            );
        }
        if self.robots.is_empty() {
            return bad("robots", "must name at least one robot".into());
        }
        for (key, x) in [
            ("min_move_m", self.min_move_m),
            ("min_turn_rad", self.min_turn_rad),
            ("lookahead_margin", self.lookahead_margin),
        ] {
            if x.is_nan() || x < 0.0 {
                return bad(key, format!("must be >= 0, got {x}"));
            }
        }
        if self.latency_s.is_nan() || self.latency_s <= 0.0 {
            return bad("latency_s", format!("must be > 0, got {}", self.latency_s));
        }
        Ok(())
    }
}

/// What one round's rollouts did.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct RoundStats {
    /// First episodes of every env, and how many reached the goal (under β-mixing).
    pub episodes: usize,
    pub successes: usize,
    /// Decisions the teacher (β-mixing) and the policy drove.
    pub expert_decisions: usize,
    pub policy_decisions: usize,
    /// Samples recorded, and how many of them the robot was touching an obstacle in.
    pub samples: usize,
    pub in_contact: usize,
}

impl RoundStats {
    fn add(&mut self, o: &RoundStats) {
        self.episodes += o.episodes;
        self.successes += o.successes;
        self.expert_decisions += o.expert_decisions;
        self.policy_decisions += o.policy_decisions;
        self.samples += o.samples;
        self.in_contact += o.in_contact;
    }
}

/// One round on `scenes` (index in the split, entry) with the oracle driving with
/// probability `beta` (with [`Teacher::Lookahead`], on the decisions it labels): the
/// labelled states and what the rollouts did. Deterministic in (`seed`, the scenes, the
/// policy).
pub fn collect(
    policy: &Arc<Policy>,
    scenes: &[(usize, SceneEntry)],
    beta: f64,
    config: &DaggerConfig,
    seed: u64,
    progress: Progress<'_>,
) -> Result<(Dataset, RoundStats), EnvError> {
    use rayon::prelude::*;
    config.validate()?;
    let counter = JobCounter::new(scenes.len(), progress);
    let parts: Vec<(Dataset, RoundStats)> = scenes
        .par_iter()
        .map(|(k, entry)| {
            let scene_seed = seed.wrapping_mul(1_000_003).wrapping_add(*k as u64);
            let part = scene_round(policy, entry, beta, config, scene_seed);
            counter.finished_one();
            part
        })
        .collect::<Result<_, _>>()?;
    let c = policy.config();
    let mut data = Dataset::with_scored(
        c.depth_width as u32,
        c.depth_height as u32,
        config.scored + 1,
    );
    let mut stats = RoundStats::default();
    for (d, s) in parts {
        data.extend(d)
            .map_err(|e| EnvError::Config(e.to_string()))?;
        stats.add(&s);
    }
    Ok((data, stats))
}

fn scene_round(
    policy: &Arc<Policy>,
    entry: &SceneEntry,
    beta: f64,
    config: &DaggerConfig,
    seed: u64,
) -> Result<(Dataset, RoundStats), EnvError> {
    let env_config = EnvConfig {
        envs: config.envs_per_scene,
        render_depth: true,
        seed,
        ..EnvConfig::default()
    };
    let robots: Vec<Embodiment> = config
        .robots
        .iter()
        .map(|&r| Embodiment::builtin(r))
        .collect();
    let reach = config.label.reach_m(&env_config);
    let mut env = VecEnv::new(entry.generate(), env_config, &robots)?;
    let mut oracle = Oracle::new();
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0xda66e7);
    let mut lookahead = (config.teacher == Teacher::Lookahead).then(|| {
        PolicyPlanner::shared(policy.clone(), config.candidates, seed ^ 0x100c).with_lookahead(
            Lookahead {
                decisions: config.lookahead_decisions,
                rollout_candidates: 1,
                latency_s: config.latency_s,
            },
        )
    });
    let c = policy.config();
    let mut data = Dataset::with_scored(
        c.depth_width as u32,
        c.depth_height as u32,
        config.scored + 1,
    );
    let mut stats = RoundStats::default();
    let mut decision = 0usize;
    let mut last_record: Vec<Option<([f64; 2], f64)>> = vec![None; env.len()];
    let outcomes = run_first_episodes(&mut env, config.latency_s, |env| {
        let (depth, goals, ids) = observation_batch(policy, env)?;
        let call_seed = rng.random::<u64>();
        let decided = plan(
            policy,
            &depth,
            Some(&goals),
            &ids,
            config.candidates,
            call_seed,
            None,
        )?;
        let due = decision.is_multiple_of(config.record_every);
        decision += 1;
        // Per env: the teacher's chunk at this decision, if it has one.
        let teacher: Vec<Option<Vec<[f64; 2]>>> = match lookahead.as_mut() {
            None => (0..env.len()).map(|i| Some(oracle.chunk(env, i))).collect(),
            Some(_) if !due => vec![None; env.len()],
            Some(planner) => {
                let candidates = decided.all_candidates();
                let values = planner.lookahead_values(env, &candidates)?;
                candidates
                    .into_iter()
                    .zip(values)
                    .zip(&decided.best)
                    .map(|((mut c, v), &deployed)| {
                        let j = xnavdp_policy::perturb::argmax(&v).unwrap_or(deployed);
                        let better = v[j] as f64 >= v[deployed] as f64 + config.lookahead_margin;
                        better.then(|| c.swap_remove(j))
                    })
                    .collect()
            }
        };
        let observations = env.observations();
        let mut chunks = Vec::with_capacity(env.len());
        for (i, (policy_chunk, label)) in decided.chosen().into_iter().zip(teacher).enumerate() {
            // Drawn on every decision, so the teachers see the same draws.
            let teacher_drives = rng.random_bool(beta);
            let Some(label) = label else {
                stats.policy_decisions += 1;
                chunks.push(policy_chunk);
                continue;
            };
            let (p, yaw) = env.pose(i);
            let moved = last_record[i].is_none_or(|(q, psi)| {
                (p[0] - q[0]).hypot(p[1] - q[1]) >= config.min_move_m
                    || wrap_angle(yaw - psi).abs() >= config.min_turn_rad
            });
            if due && moved {
                last_record[i] = Some((p, yaw));
                let own = (0..config.scored).map(|j| decided.candidate(i, j));
                let scored: Vec<Vec<[f64; 2]>> =
                    std::iter::once(label.clone()).chain(own).collect();
                if let Some(scores) = oracle.score_chunks(env, i, &scored, reach) {
                    let o = observations[i];
                    data.push_depth_m(&o.depth);
                    data.goals.push(o.goal);
                    data.waypoints.push(to_f32(&label));
                    for (chunk, score) in scored.iter().zip(scores) {
                        data.candidates.push(to_f32(chunk));
                        data.scores.push(score);
                    }
                    stats.samples += 1;
                    let f = env.contact_force(i);
                    stats.in_contact += usize::from(f[0].hypot(f[1]) > 1e-6);
                }
            }
            if teacher_drives {
                stats.expert_decisions += 1;
                chunks.push(label);
            } else {
                stats.policy_decisions += 1;
                chunks.push(policy_chunk);
            }
        }
        Ok(chunks)
    })?;
    stats.episodes = outcomes.len();
    stats.successes = outcomes.iter().filter(|o| o.success).count();
    Ok((data, stats))
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;
    use xnavdp_env::dataset::{DatasetConfig, generate};
    use xnavdp_policy::config::PolicyConfig;
    use xnavdp_scenes::split::{self, Split};

    #[test]
    fn beta_decays_per_round_and_bad_configs_are_refused() {
        let c = DaggerConfig {
            beta: 0.6,
            beta_decay: 0.5,
            ..DaggerConfig::default()
        };
        assert_eq!(c.beta_at(0), 1.0);
        assert!((c.beta_at(1) - 0.6).abs() < 1e-12);
        assert!((c.beta_at(3) - 0.15).abs() < 1e-12);
        assert!(c.validate().is_ok());
        let bad = [
            DaggerConfig {
                beta: 1.5,
                ..c.clone()
            },
            DaggerConfig {
                envs_per_scene: 0,
                ..c.clone()
            },
            DaggerConfig {
                share: -0.1,
                ..c.clone()
            },
            DaggerConfig {
                candidates: 1,
                ..c.clone()
            },
            DaggerConfig {
                scored: 0,
                ..c.clone()
            },
            DaggerConfig {
                robots: Vec::new(),
                ..c.clone()
            },
            DaggerConfig {
                min_move_m: f64::NAN,
                ..c.clone()
            },
            DaggerConfig {
                latency_s: f64::NAN,
                ..c.clone()
            },
            DaggerConfig {
                lookahead_margin: -1.0,
                ..c.clone()
            },
        ];
        for b in bad {
            assert!(b.validate().is_err(), "{b:?}");
        }
    }

    #[test]
    fn a_score_fit_round_scores_many_samples_per_state_with_every_robot() {
        let policy = Arc::new(Policy::new(PolicyConfig::tiny(), &Device::Cpu).unwrap());
        let scenes = [(0, split::entries(Split::Train).remove(0))];
        let config = DaggerConfig {
            envs_per_scene: 2,
            candidates: 8,
            scored: 6,
            label: LabelAt::MacroStep,
            robots: vec![RobotId::Dingo, RobotId::G1],
            ..DaggerConfig::default()
        };
        let (data, stats) = collect(&policy, &scenes, 0.5, &config, 3, &|_, _| ()).unwrap();
        assert_eq!(stats.episodes, 2);
        assert!(!data.is_empty());
        assert_eq!(data.scored_per_sample, 7);
        assert_eq!(data.candidates.len(), data.len() * 7);
        // The oracle's chunk comes first, labelled like the policy's samples beside it.
        for i in 0..data.len() {
            let (chunks, labels) = data.scored(i);
            assert_eq!(chunks[0], data.waypoints[i]);
            assert!(labels.iter().all(|l| l.is_finite()));
        }
        // The second env drives G1: with Dingo alone the same seed gives other states.
        let dingo = DaggerConfig {
            robots: vec![RobotId::Dingo],
            ..config.clone()
        };
        let (alone, _) = collect(&policy, &scenes, 0.5, &dingo, 3, &|_, _| ()).unwrap();
        assert_ne!(alone, data);
        let mut wider = config.clone();
        wider.scored = 9;
        assert_eq!(wider.validate().unwrap_err().key, "candidates");
    }

    /// Sample `i`'s depth image (m).
    fn image(data: &Dataset, i: usize) -> Vec<f32> {
        let n = (data.width * data.height) as usize;
        data.depth_mm[i * n..(i + 1) * n]
            .iter()
            .map(|&d| f32::from(d) / 1000.0)
            .collect()
    }

    /// The nearest valid reading of a depth image (m).
    fn nearest(image: &[f32]) -> f32 {
        image
            .iter()
            .filter(|&&d| d > 0.0)
            .fold(f32::INFINITY, |a, &b| a.min(b))
    }

    #[test]
    fn a_round_on_one_scene_is_seeded_and_adds_states_the_expert_data_lacks() {
        let policy = Arc::new(Policy::new(PolicyConfig::tiny(), &Device::Cpu).unwrap());
        let scene = split::entries(Split::Train).remove(0);
        let config = DaggerConfig {
            envs_per_scene: 2,
            ..DaggerConfig::default()
        };
        let scenes = [(0, scene)];
        let (data, stats) = collect(&policy, &scenes, 0.3, &config, 7, &|_, _| ()).unwrap();
        assert_eq!(stats.episodes, 2);
        assert_eq!(stats.samples, data.len());
        assert!(stats.policy_decisions > stats.expert_decisions);
        assert_eq!(data.candidates.len(), data.len() * SCORE_CANDIDATES);
        let (again, _) = collect(&policy, &scenes, 0.3, &config, 7, &|_, _| ()).unwrap();
        assert_eq!(data, again);
        // An env is recorded again only once it moved or turned: never, here, after its
        // first record; on every due decision without the thresholds.
        let thresholds = |m: f64, t: f64| DaggerConfig {
            min_move_m: m,
            min_turn_rad: t,
            ..config.clone()
        };
        let (once, _) = collect(
            &policy,
            &scenes,
            0.3,
            &thresholds(f64::INFINITY, f64::INFINITY),
            7,
            &|_, _| (),
        )
        .unwrap();
        assert_eq!(once.len(), 2);
        let (every, _) =
            collect(&policy, &scenes, 0.3, &thresholds(0.0, 0.0), 7, &|_, _| ()).unwrap();
        assert!(
            every.len() > data.len(),
            "{} states without thresholds, {} with",
            every.len(),
            data.len()
        );
        // The expert's data on the same scene keeps to the passages; the untrained policy
        // drives where it never goes. The rollouts show Dingo's policy its virtual camera,
        // so the expert's images are seen through it too (each alone).
        let expert = generate(&DatasetConfig {
            max_scenes: Some(1),
            ..DatasetConfig::default()
        })
        .unwrap();
        let dingo = Embodiment::builtin(RobotId::Dingo);
        let closest = (0..expert.len())
            .map(|i| {
                let mut camera = dingo.virtual_camera().unwrap();
                let (k, body) = (dingo.intrinsics(), &dingo.body);
                nearest(
                    &camera
                        .observe(&image(&expert, i), k, body, [0.0; 2], 0.0)
                        .unwrap(),
                )
            })
            .fold(f32::INFINITY, f32::min);
        let closer = (0..data.len())
            .filter(|&i| nearest(&image(&data, i)) < closest)
            .count();
        assert!(
            closer > 0,
            "no state nearer an obstacle than the expert's {closest} m"
        );
        // Every state is labelled with the oracle's chunk, which scores first among the
        // scored candidates on most states.
        let best = (0..data.len())
            .filter(|&i| {
                let (_, s) = data.scored(i);
                s[1..].iter().all(|&x| s[0] >= x)
            })
            .count();
        assert!(
            best * 2 > data.len(),
            "expert best on {best} of {}",
            data.len()
        );
    }

    #[test]
    fn the_lookahead_teacher_labels_with_the_policys_best_sample_where_it_beats_the_deployed_one() {
        let policy = Arc::new(Policy::new(PolicyConfig::tiny(), &Device::Cpu).unwrap());
        let scenes = [(0, split::entries(Split::Train).remove(0))];
        let oracle = DaggerConfig {
            envs_per_scene: 2,
            candidates: 3,
            scored: 3,
            record_every: 4,
            min_move_m: 0.0,
            min_turn_rad: 0.0,
            lookahead_decisions: 1,
            ..DaggerConfig::default()
        };
        let teacher = |margin: f64| DaggerConfig {
            teacher: Teacher::Lookahead,
            lookahead_margin: margin,
            ..oracle.clone()
        };
        // With the policy driving (β = 0) both teachers see the same rollouts, so at margin
        // 0 they label the same states: the lookahead with one of the policy's own samples.
        let (by_oracle, _) = collect(&policy, &scenes, 0.0, &oracle, 5, &|_, _| ()).unwrap();
        let (every, stats) = collect(&policy, &scenes, 0.0, &teacher(0.0), 5, &|_, _| ()).unwrap();
        assert_eq!(stats.expert_decisions, 0);
        assert!(!every.is_empty());
        assert_eq!(every.depth_mm, by_oracle.depth_mm);
        assert_eq!(every.goals, by_oracle.goals);
        assert_ne!(every.waypoints, by_oracle.waypoints);
        for i in 0..every.len() {
            let (chunks, _) = every.scored(i);
            assert_eq!(chunks[0], every.waypoints[i]);
            assert!(chunks[1..].contains(&chunks[0]), "state {i}");
        }
        // A margin keeps the states where the best sample ends better than the deployed
        // one: a subset, none at an unreachable margin; and a round is seeded.
        let (kept, _) = collect(&policy, &scenes, 0.0, &teacher(0.25), 5, &|_, _| ()).unwrap();
        assert!(!kept.is_empty() && kept.len() < every.len());
        assert!(kept.goals.iter().all(|g| every.goals.contains(g)));
        let (again, _) = collect(&policy, &scenes, 0.0, &teacher(0.25), 5, &|_, _| ()).unwrap();
        assert_eq!(kept, again);
        let (none, _) = collect(
            &policy,
            &scenes,
            0.0,
            &teacher(f64::INFINITY),
            5,
            &|_, _| (),
        )
        .unwrap();
        assert!(none.is_empty());
    }
}
