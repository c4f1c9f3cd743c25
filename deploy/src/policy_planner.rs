//! The diffusion policy as an evaluation planner: the "NavDP" row of the tables, and with
//! RTC guidance the deployment loop of docs/METHOD.md §6.

use std::sync::Arc;

use candle_core::Tensor;
use xnavdp_env::frame::Frame;
use xnavdp_env::oracle::Oracle;
use xnavdp_env::vec_env::{EnvError, VecEnv};
use xnavdp_policy::config::PolicyError;
use xnavdp_policy::cost_to_go;
use xnavdp_policy::critic::TwinCritic;
use xnavdp_policy::memory::Memory;
use xnavdp_policy::model::Policy;

use crate::depth_score::{DepthView, SeenMap};
use crate::eval::Planner;
use crate::plan::plan;
use crate::rtc::{ChunkMemory, Pose2, RtcConfig, guidance};

/// Which of a decision's candidates is executed.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Pick {
    /// The policy's filtering score's best (NavDP's selection; what deployment does).
    #[default]
    Filter,
    /// The best by the oracle's filtering label (geodesic progress and safety on the map):
    /// privileged, a diagnostic only — how far the candidates carry a perfect selector.
    Progress,
    /// The same with the label's progress read one macro step along the chunk
    /// ([`xnavdp_env::dataset::chunk_label`] at [`xnavdp_env::vec_env::EnvConfig::macro_reach_m`]): privileged.
    Reach,
    /// The first sample: no selection at all.
    First,
    /// The best by a training run's critic (the smaller of its twin Q): a diagnostic of
    /// whether what the critic prefers is what succeeds; privileged when the critic reads
    /// the cost-to-go patch.
    Critic,
    /// The best by [`xnavdp_policy::cost_to_go::chunk_score`] on the cost-to-go patch, the
    /// privileged score the actor update can use instead of a critic: privileged.
    CostToGo,
    /// The best by [`DepthView::score`]: the label rule on what the depth image shows, with
    /// straight-line progress to the goal. Deployable: it reads only the policy's inputs.
    Depth,
    /// The best by the filtering score plus the depth score: deployable.
    FilterDepth,
    /// The best by the filtering label on a [`SeenMap`]: the obstacles the episode's depth
    /// images showed, placed by the robot's pose (odometry), with geodesic progress around
    /// them. Deployable with odometry.
    SeenMap,
    /// The best by what follows in a copy of the simulation: each candidate runs, then the
    /// deployed policy drives [`Lookahead::decisions`] more decisions, and the candidate
    /// scores by how that ended (reached the goal sooner, did not fail, then the geodesic
    /// distance left and the collisions). Privileged: it reads the simulator; a diagnostic
    /// of what a teacher that looks further than one chunk would pick.
    Lookahead,
}

/// How far [`Pick::Lookahead`] looks: decisions after the candidate's, each running the
/// evaluation's latency, by the deployed pick among `rollout_candidates` samples.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Lookahead {
    pub decisions: usize,
    pub rollout_candidates: usize,
    pub latency_s: f64,
}

/// `D,S` (`eval --lookahead`): D decisions of S samples each, at the evaluator's default
/// latency.
impl std::str::FromStr for Lookahead {
    type Err = String;
    fn from_str(s: &str) -> Result<Lookahead, String> {
        let err = || format!("expected DECISIONS,SAMPLES (whole numbers, SAMPLES ≥ 1), got `{s}`");
        let (d, n) = s.split_once(',').ok_or_else(err)?;
        let decisions = d.trim().parse().map_err(|_| err())?;
        let rollout_candidates: usize = n.trim().parse().map_err(|_| err())?;
        if rollout_candidates == 0 {
            return Err(err());
        }
        Ok(Lookahead {
            decisions,
            rollout_candidates,
            latency_s: crate::eval::EvalConfig::default().latency_s,
        })
    }
}

impl std::str::FromStr for Pick {
    type Err = String;
    fn from_str(s: &str) -> Result<Pick, String> {
        Pick::ALL
            .into_iter()
            .find(|p| p.as_str() == s)
            .ok_or_else(|| {
                let names: Vec<&str> = Pick::ALL.iter().map(|p| p.as_str()).collect();
                format!("unknown pick {s:?}: one of {}", names.join(", "))
            })
    }
}

impl Pick {
    pub const ALL: [Pick; 10] = [
        Pick::Filter,
        Pick::Progress,
        Pick::Reach,
        Pick::First,
        Pick::Critic,
        Pick::CostToGo,
        Pick::Depth,
        Pick::FilterDepth,
        Pick::SeenMap,
        Pick::Lookahead,
    ];

    /// The name `eval --pick` takes.
    pub fn as_str(self) -> &'static str {
        match self {
            Pick::Filter => "filter",
            Pick::Progress => "progress",
            Pick::Reach => "reach",
            Pick::First => "first",
            Pick::Critic => "critic",
            Pick::CostToGo => "cost-to-go",
            Pick::Depth => "depth",
            Pick::FilterDepth => "filter+depth",
            Pick::SeenMap => "seen-map",
            Pick::Lookahead => "lookahead",
        }
    }

    /// What the evaluation table says about the selection among `n` samples.
    pub fn describe(self, n: usize) -> String {
        match self {
            Pick::Filter => format!("best of {n} samples by its filtering score"),
            Pick::Progress => {
                format!("best of {n} samples by the oracle's progress label: privileged")
            }
            Pick::Reach => format!(
                "best of {n} samples by the oracle's label read one macro step along: privileged"
            ),
            Pick::First => "the first sample".to_string(),
            Pick::Critic => format!("best of {n} samples by the run's critic"),
            Pick::CostToGo => {
                format!("best of {n} samples by the cost-to-go patch's score: privileged")
            }
            Pick::Depth => format!("best of {n} samples by the depth score"),
            Pick::FilterDepth => {
                format!("best of {n} samples by the filtering score plus the depth score")
            }
            Pick::SeenMap => format!("best of {n} samples by the label on the seen map"),
            Pick::Lookahead => format!(
                "best of {n} samples by how the next decisions end in a copy of the simulation: privileged"
            ),
        }
    }
}

/// An episode as the planner tells episodes apart: its start and goal (world, m).
type EpisodeKey = ([f64; 2], [f64; 2]);

/// Samples `candidates` goal-conditioned chunks per env and executes the one the policy's
/// filtering score rates highest (NavDP's selection among its own samples; see [`Pick`] for
/// the diagnostic alternatives); with `rtc`, the candidates are guided toward what is left
/// of each env's previous chunk.
pub struct PolicyPlanner {
    policy: Arc<Policy>,
    candidates: usize,
    seed: u64,
    calls: u64,
    rtc: Option<RtcConfig>,
    pick: Pick,
    /// The critic [`Pick::Critic`] ranks by.
    critic: Option<Arc<TwinCritic>>,
    oracle: Oracle,
    /// Per env: the episode it is in (start, goal) and its chunk memory.
    memories: Vec<([f64; 2], [f64; 2], ChunkMemory)>,
    /// Per env: the episode it is in and what its depth images showed ([`Pick::SeenMap`]).
    seen: Vec<Option<(EpisodeKey, SeenMap)>>,
    /// [`Pick::Lookahead`]'s horizon and the planner that drives its copies.
    lookahead: Option<(Lookahead, Box<PolicyPlanner>)>,
}

impl PolicyPlanner {
    pub fn new(policy: Policy, candidates: usize, seed: u64) -> PolicyPlanner {
        PolicyPlanner::shared(Arc::new(policy), candidates, seed)
    }

    /// [`PolicyPlanner::new`] on a policy other planners (or a DAgger round) also hold.
    pub fn shared(policy: Arc<Policy>, candidates: usize, seed: u64) -> PolicyPlanner {
        PolicyPlanner {
            policy,
            candidates: candidates.max(1),
            seed,
            calls: 0,
            rtc: None,
            pick: Pick::Filter,
            critic: None,
            oracle: Oracle::new(),
            memories: Vec::new(),
            seen: Vec::new(),
            lookahead: None,
        }
    }

    /// A fresh fork (see [`Planner::fork`]) executing the candidate `pick` chooses.
    fn fork_with(&self, pick: Pick) -> PolicyPlanner {
        PolicyPlanner {
            policy: self.policy.clone(),
            candidates: self.candidates,
            seed: self.seed,
            calls: 0,
            rtc: self.rtc.clone(),
            pick,
            critic: self.critic.clone(),
            oracle: Oracle::new(),
            memories: Vec::new(),
            seen: Vec::new(),
            lookahead: self
                .lookahead
                .as_ref()
                .map(|(l, rollout)| (*l, Box::new(rollout.fork_with(Pick::Filter)))),
        }
    }

    /// The same planner executing the candidate `pick` chooses.
    pub fn with_pick(mut self, pick: Pick) -> PolicyPlanner {
        self.pick = pick;
        self
    }

    /// The same planner executing the candidate `critic` rates highest ([`Pick::Critic`]).
    pub fn with_critic(mut self, critic: TwinCritic) -> PolicyPlanner {
        self.pick = Pick::Critic;
        self.critic = Some(Arc::new(critic));
        self
    }

    /// The same planner executing the candidate whose copy of the simulation ends best
    /// ([`Pick::Lookahead`]).
    pub fn with_lookahead(mut self, lookahead: Lookahead) -> PolicyPlanner {
        let mut rollout = self.fork_with(Pick::Filter);
        rollout.candidates = lookahead.rollout_candidates.max(1);
        rollout.seed = self.seed ^ 0x9e37_79b9_7f4a_7c15;
        rollout.lookahead = None;
        self.pick = Pick::Lookahead;
        self.lookahead = Some((lookahead, Box::new(rollout)));
        self
    }

    /// [`Pick::Lookahead`]'s value of every env's candidates (`candidates[i][j]`): candidate
    /// `j` of every env runs in copy `j` of `env`, then the rollout planner drives them all.
    pub(crate) fn lookahead_values(
        &mut self,
        env: &VecEnv,
        candidates: &[Vec<Vec<[f64; 2]>>],
    ) -> Result<Vec<Vec<f32>>, EnvError> {
        let Some((look, rollout)) = self.lookahead.as_mut() else {
            return Err(EnvError::Config(
                "policy: the lookahead pick needs its horizon".into(),
            ));
        };
        let n = env.len();
        let mut values = vec![vec![0f32; self.candidates]; n];
        for j in 0..self.candidates {
            let mut copy = env.clone();
            let mut chunks: Vec<Vec<[f64; 2]>> = (0..n).map(|i| candidates[i][j].clone()).collect();
            // Per env: the decision its episode ended at and whether it reached the goal.
            let mut ended: Vec<Option<(usize, bool)>> = vec![None; n];
            let mut collisions = vec![0usize; n];
            for step in 0..=look.decisions {
                for (i, r) in copy
                    .step_for(&chunks, look.latency_s)?
                    .into_iter()
                    .enumerate()
                {
                    if ended[i].is_none() {
                        collisions[i] += r.collisions;
                        if r.terminal {
                            ended[i] = Some((step, r.success));
                        }
                    }
                }
                if step == look.decisions || ended.iter().all(Option::is_some) {
                    break;
                }
                chunks = rollout.plan(&copy)?;
            }
            for i in 0..n {
                values[i][j] = match ended[i] {
                    Some((step, true)) => 1e3 - step as f32,
                    Some((_, false)) => -1e3,
                    None => -(copy.cost_to_goal(i) as f32) - 0.01 * collisions[i] as f32,
                };
            }
        }
        Ok(values)
    }

    /// The same planner with RTC guidance.
    pub fn with_rtc(mut self, rtc: RtcConfig) -> PolicyPlanner {
        self.rtc = Some(rtc);
        self
    }

    /// Each env's chunk memory, cleared where a new episode began, at the current pose.
    fn poses(&mut self, env: &VecEnv) -> Vec<Pose2> {
        self.memories.resize_with(env.len(), || {
            ([f64::NAN; 2], [f64::NAN; 2], ChunkMemory::default())
        });
        (0..env.len())
            .map(|i| {
                let episode = env.episode(i);
                let m = &mut self.memories[i];
                if (m.0, m.1) != (episode.start, episode.goal) {
                    *m = (episode.start, episode.goal, ChunkMemory::default());
                }
                let (xy, yaw) = env.pose(i);
                Pose2 { xy, yaw }
            })
            .collect()
    }
}

/// The envs' current observations as the policy's batch: depth [B, 1, h, w], goals [B, 2]
/// and embodiment ids; an error when a robot's camera is not the policy's.
pub(crate) fn observation_batch(
    policy: &Policy,
    env: &VecEnv,
) -> Result<(Tensor, Tensor, Vec<u32>), EnvError> {
    let obs = env.observations();
    let c = policy.config();
    let (w, h) = (c.depth_width, c.depth_height);
    if let Some(o) = obs
        .iter()
        .find(|o| (o.width as usize, o.height as usize) != (w, h))
    {
        return Err(EnvError::Config(format!(
            "policy: the robot's camera is {}x{}, the policy's {w}x{h}",
            o.width, o.height
        )));
    }
    let b = obs.len();
    let depth: Vec<f32> = obs.iter().flat_map(|o| o.depth.iter().copied()).collect();
    let goals: Vec<f32> = obs.iter().flat_map(|o| o.goal).collect();
    let ids: Vec<u32> = obs.iter().map(|o| o.embodiment.index() as u32).collect();
    let device = policy.device();
    let depth = Tensor::from_vec(depth, (b, 1, h, w), device)?;
    let goals = Tensor::from_vec(goals, (b, 2), device)?;
    Ok((depth, goals, ids))
}

/// A value per chunk besides the filtering score: a training run's critic, or in tests a
/// scorer built to rank a known way.
pub trait ChunkScorer: Sync {
    /// Whether it reads the privileged cost-to-go patch.
    fn reads_cost_to_go(&self) -> bool;
    /// One value per row: `memory` and `chunks` ([rows, H, 2], network units) row by row.
    fn values(&self, memory: &Memory, chunks: &Tensor) -> Result<Vec<f32>, PolicyError>;
}

impl ChunkScorer for TwinCritic {
    fn reads_cost_to_go(&self) -> bool {
        TwinCritic::reads_cost_to_go(self)
    }

    fn values(&self, memory: &Memory, chunks: &Tensor) -> Result<Vec<f32>, PolicyError> {
        Ok(self.q_min(memory, chunks)?.to_vec1::<f32>()?)
    }
}

/// [`cost_to_go::chunk_score`] as a [`ChunkScorer`] (`scale` network units per metre).
pub struct PatchScore {
    pub scale: f64,
}

impl ChunkScorer for PatchScore {
    fn reads_cost_to_go(&self) -> bool {
        true
    }

    fn values(&self, memory: &Memory, chunks: &Tensor) -> Result<Vec<f32>, PolicyError> {
        let patches = memory
            .cost_to_go()
            .ok_or_else(|| PolicyError::InvalidRequest("no cost-to-go patch".into()))?;
        cost_to_go::chunk_scores(patches, chunks, self.scale, 1)
    }
}

/// `scorer`'s value of `per_state` chunks for each of `env`'s states (`memory` one row per
/// state, `chunks` [B·per_state, H, 2] in network units), with each env's cost-to-go patch
/// attached when the scorer reads it.
pub(crate) fn scorer_values(
    scorer: &dyn ChunkScorer,
    env: &VecEnv,
    memory: &Memory,
    chunks: &Tensor,
    per_state: usize,
) -> Result<Vec<f32>, EnvError> {
    let mut memory = memory.clone();
    if scorer.reads_cost_to_go() {
        let flat: Vec<f32> = env
            .observations()
            .iter()
            .flat_map(|o| o.cost_to_go.iter().copied())
            .collect();
        let patch = Tensor::from_vec(flat, (env.len(), cost_to_go::CELLS), chunks.device())?;
        memory = memory.with_cost_to_go(patch)?;
    }
    let memory = memory.repeat_interleave(per_state)?;
    scorer.values(&memory, chunks).map_err(EnvError::from)
}

impl Planner for PolicyPlanner {
    fn fork(&self) -> Box<dyn Planner> {
        Box::new(self.fork_with(self.pick))
    }

    fn needs_depth(&self) -> bool {
        true
    }

    fn needs_cost_to_go(&self) -> bool {
        self.pick == Pick::CostToGo || self.critic.as_ref().is_some_and(|c| c.reads_cost_to_go())
    }

    fn plan(&mut self, env: &VecEnv) -> Result<Vec<Vec<[f64; 2]>>, EnvError> {
        let (depth, goals, ids) = observation_batch(&self.policy, env)?;
        let c = self.policy.config();
        let device = self.policy.device().clone();
        self.calls += 1;
        let seed = self.seed.wrapping_mul(1_000_003).wrapping_add(self.calls);
        let scale = c.action_scale;
        let guide = match self.rtc.clone() {
            Some(rtc) => {
                let poses = self.poses(env);
                for (m, &pose) in self.memories.iter_mut().zip(&poses) {
                    m.2.observe(pose, &rtc);
                }
                let envs: Vec<(&ChunkMemory, Option<Pose2>)> = self
                    .memories
                    .iter()
                    .zip(&poses)
                    .map(|(m, &p)| (&m.2, Some(p)))
                    .collect();
                let g = guidance(&rtc, &envs, self.candidates, scale, &device)?;
                Some((poses, g))
            }
            None => None,
        };
        let decision = plan(
            &self.policy,
            &depth,
            Some(&goals),
            &ids,
            self.candidates,
            seed,
            guide.as_ref().and_then(|(_, g)| g.as_ref()),
        )?;
        let chosen = match self.pick {
            Pick::Filter => decision.chosen(),
            Pick::First => (0..env.len()).map(|i| decision.candidate(i, 0)).collect(),
            Pick::Progress | Pick::Reach => {
                let reach = (self.pick == Pick::Reach).then(|| env.config().macro_reach_m());
                let oracle = &mut self.oracle;
                (0..env.len())
                    .map(|i| {
                        let mut candidates: Vec<Vec<[f64; 2]>> = (0..self.candidates)
                            .map(|j| decision.candidate(i, j))
                            .collect();
                        let j = oracle
                            .score_chunks(env, i, &candidates, reach)
                            .and_then(|s| xnavdp_policy::perturb::argmax(&s))
                            .unwrap_or(0);
                        candidates.swap_remove(j)
                    })
                    .collect()
            }
            Pick::Depth | Pick::FilterDepth => {
                let learned = self.pick == Pick::FilterDepth;
                let observations = env.observations();
                (0..env.len())
                    .map(|i| {
                        let (o, e) = (observations[i], env.embodiment(i));
                        let view = DepthView::new(&o.depth, e.intrinsics(), &e.policy_body())?;
                        let goal = o.goal.map(f64::from);
                        let values: Vec<f32> = (0..self.candidates)
                            .map(|j| {
                                let depth = view.score(goal, &decision.candidate(i, j), None);
                                depth + if learned { decision.values[i][j] } else { 0.0 }
                            })
                            .collect();
                        let j = xnavdp_policy::perturb::argmax(&values).unwrap_or(0);
                        Ok(decision.candidate(i, j))
                    })
                    .collect::<Result<_, EnvError>>()?
            }
            Pick::SeenMap => {
                let observations = env.observations();
                self.seen.resize_with(env.len(), || None);
                let mut chosen = Vec::with_capacity(env.len());
                for (i, slot) in self.seen.iter_mut().enumerate() {
                    let (o, e) = (observations[i], env.embodiment(i));
                    let episode = env.episode(i);
                    let (p, yaw) = env.pose(i);
                    let goal = Frame::new(p, yaw).to_world(o.goal.map(f64::from));
                    let key = (episode.start, episode.goal);
                    if slot.as_ref().is_some_and(|(k, _)| *k != key) {
                        *slot = None;
                    }
                    let (_, map) = slot
                        .get_or_insert_with(|| (key, SeenMap::around(p, goal, e.policy_body())));
                    let view = DepthView::new(&o.depth, e.intrinsics(), &e.policy_body())?;
                    map.observe(&view, p, yaw);
                    let candidates: Vec<Vec<[f64; 2]>> = (0..self.candidates)
                        .map(|j| decision.candidate(i, j))
                        .collect();
                    let j = map
                        .labels(p, yaw, goal, &candidates)
                        .and_then(|l| xnavdp_policy::perturb::argmax(&l))
                        .unwrap_or(decision.best[i]);
                    chosen.push(candidates[j].clone());
                }
                chosen
            }
            Pick::Lookahead => {
                let candidates = decision.all_candidates();
                let values = self.lookahead_values(env, &candidates)?;
                candidates
                    .into_iter()
                    .zip(values)
                    .map(|(mut c, v)| {
                        let j = xnavdp_policy::perturb::argmax(&v).unwrap_or(0);
                        c.swap_remove(j)
                    })
                    .collect()
            }
            Pick::Critic | Pick::CostToGo => {
                let by_patch = PatchScore { scale };
                let scorer: &dyn ChunkScorer = match (self.pick, &self.critic) {
                    (Pick::CostToGo, _) => &by_patch,
                    (_, Some(critic)) => critic.as_ref(),
                    (_, None) => {
                        return Err(EnvError::Config(
                            "policy: the critic pick needs a critic".into(),
                        ));
                    }
                };
                let q = scorer_values(
                    scorer,
                    env,
                    &decision.memory,
                    &decision.network,
                    self.candidates,
                )?;
                q.chunks(self.candidates)
                    .enumerate()
                    .map(|(i, q)| {
                        let j = xnavdp_policy::perturb::argmax(q).unwrap_or(0);
                        decision.candidate(i, j)
                    })
                    .collect()
            }
        };
        if let Some((poses, _)) = guide {
            for ((m, pose), chunk) in self.memories.iter_mut().zip(poses).zip(&chosen) {
                m.2.commit(pose, chunk);
            }
        }
        Ok(chosen)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use xnavdp_env::embodiment::Embodiment;
    use xnavdp_env::vec_env::EnvConfig;
    use xnavdp_policy::config::PolicyConfig;
    use xnavdp_scenes::RobotId;
    use xnavdp_scenes::split::{self, Split};

    /// Two Dingo envs on the first train scene, seed 3, otherwise `config`.
    fn dingo_env(config: EnvConfig) -> VecEnv {
        let entry = split::entries(Split::Train).remove(0);
        let config = EnvConfig {
            envs: 2,
            seed: 3,
            ..config
        };
        VecEnv::new(
            entry.generate(),
            config,
            &[Embodiment::builtin(RobotId::Dingo)],
        )
        .unwrap()
    }

    /// The decision a fresh fork of `planner` makes on its first call on `env` (the same
    /// call seed, the same samples).
    fn first_decision(planner: &PolicyPlanner, env: &VecEnv) -> crate::plan::Plan {
        let (depth, goals, ids) = observation_batch(&planner.policy, env).unwrap();
        let call_seed = planner.seed.wrapping_mul(1_000_003).wrapping_add(1);
        let n = planner.candidates;
        plan(
            &planner.policy,
            &depth,
            Some(&goals),
            &ids,
            n,
            call_seed,
            None,
        )
        .unwrap()
    }

    #[test]
    fn the_progress_pick_runs_the_candidate_the_oracle_labels_best() {
        let policy = Policy::new(PolicyConfig::tiny(), &candle_core::Device::Cpu).unwrap();
        let env = dingo_env(EnvConfig::default());
        let planner = PolicyPlanner::new(policy, 8, 11);
        // Same seed and call count: the three planners sample the same candidates.
        let run = |pick| planner.fork_with(pick).plan(&env).unwrap();
        let (filter, first) = (run(Pick::Filter), run(Pick::First));
        let mut oracle = Oracle::new();
        let reach = env.config().macro_reach_m();
        for (pick, at) in [(Pick::Progress, None), (Pick::Reach, Some(reach))] {
            let best = run(pick);
            for i in 0..env.len() {
                let chunks = [best[i].clone(), filter[i].clone(), first[i].clone()];
                let labels = oracle.score_chunks(&env, i, &chunks, at).unwrap();
                assert!(
                    labels[0] >= labels[1] && labels[0] >= labels[2],
                    "env {i}: {pick:?} pick {labels:?}"
                );
            }
        }
        assert_eq!("progress".parse::<Pick>(), Ok(Pick::Progress));
        assert_eq!("reach".parse::<Pick>(), Ok(Pick::Reach));
        assert!("best".parse::<Pick>().is_err());
    }

    #[test]
    fn the_depth_picks_run_the_candidate_their_depth_score_rates_highest() {
        let policy = Policy::new(PolicyConfig::tiny(), &candle_core::Device::Cpu).unwrap();
        let env = dingo_env(EnvConfig {
            render_depth: true,
            ..EnvConfig::default()
        });
        let (n, seed) = (8, 11);
        let planner = PolicyPlanner::new(policy, n, seed);
        let decision = first_decision(&planner, &env);
        for pick in [Pick::Depth, Pick::FilterDepth, Pick::SeenMap] {
            let chosen = planner.fork_with(pick).plan(&env).unwrap();
            for (i, chunk) in chosen.iter().enumerate() {
                let (o, e) = (env.observations()[i], env.embodiment(i));
                let view = DepthView::new(&o.depth, e.intrinsics(), &e.policy_body()).unwrap();
                let goal = o.goal.map(f64::from);
                let candidates: Vec<Vec<[f64; 2]>> =
                    (0..n).map(|j| decision.candidate(i, j)).collect();
                let values: Vec<f32> = match pick {
                    Pick::SeenMap => {
                        let (p, yaw) = env.pose(i);
                        let world_goal = Frame::new(p, yaw).to_world(goal);
                        let mut map = SeenMap::around(p, world_goal, e.policy_body());
                        map.observe(&view, p, yaw);
                        map.labels(p, yaw, world_goal, &candidates).unwrap()
                    }
                    _ => candidates
                        .iter()
                        .zip(&decision.values[i])
                        .map(|(c, v)| {
                            let learned = if pick == Pick::FilterDepth { *v } else { 0.0 };
                            view.score(goal, c, None) + learned
                        })
                        .collect(),
                };
                let best = xnavdp_policy::perturb::argmax(&values).unwrap();
                assert_eq!(chunk, &candidates[best], "env {i}: {pick:?} {values:?}");
            }
        }
        for (name, pick) in [
            ("depth", Pick::Depth),
            ("filter+depth", Pick::FilterDepth),
            ("seen-map", Pick::SeenMap),
        ] {
            assert_eq!(name.parse::<Pick>(), Ok(pick));
        }
        for pick in Pick::ALL {
            assert_eq!(pick.as_str().parse::<Pick>(), Ok(pick));
        }
        let refused = "best".parse::<Pick>().unwrap_err();
        assert!(refused.contains("seen-map"), "{refused}");
    }

    #[test]
    fn the_lookahead_pick_runs_the_candidate_whose_copy_ends_best() {
        let policy = Policy::new(PolicyConfig::tiny(), &candle_core::Device::Cpu).unwrap();
        let env = dingo_env(EnvConfig {
            render_depth: true,
            ..EnvConfig::default()
        });
        let look = Lookahead {
            decisions: 1,
            rollout_candidates: 1,
            latency_s: 0.4,
        };
        let n = 4;
        let planner = PolicyPlanner::new(policy, n, 5).with_lookahead(look);
        let chosen = planner.fork().plan(&env).unwrap();
        assert_eq!(chosen, planner.fork().plan(&env).unwrap(), "deterministic");
        let decision = first_decision(&planner, &env);
        let candidates: Vec<Vec<Vec<[f64; 2]>>> = (0..env.len())
            .map(|i| (0..n).map(|j| decision.candidate(i, j)).collect())
            .collect();
        let values = planner
            .fork_with(Pick::Lookahead)
            .lookahead_values(&env, &candidates)
            .unwrap();
        for (i, v) in values.iter().enumerate() {
            assert!(v.iter().all(|x| x.is_finite()), "env {i}: {v:?}");
            let best = xnavdp_policy::perturb::argmax(v).unwrap();
            assert_eq!(chosen[i], candidates[i][best], "env {i}: {v:?}");
        }
    }

    #[test]
    fn the_critic_pick_runs_the_candidate_the_critic_rates_highest() {
        let device = candle_core::Device::Cpu;
        let policy = Policy::new(PolicyConfig::tiny(), &device).unwrap();
        let critic = TwinCritic::build(policy.config(), true, 5, &device).unwrap();
        let env = dingo_env(EnvConfig {
            render_depth: true,
            cost_to_go_patch: true,
            ..EnvConfig::default()
        });
        let (n, seed) = (8, 11);
        let planner = PolicyPlanner::new(policy, n, seed).with_critic(critic);
        assert!(planner.needs_cost_to_go());
        let chosen = planner.fork().plan(&env).unwrap();
        let decision = first_decision(&planner, &env);
        let critic = planner.critic.as_ref().unwrap();
        for (i, chunk) in chosen.iter().enumerate() {
            let patch = &env.observations()[i].cost_to_go;
            assert_eq!(patch.len(), cost_to_go::CELLS);
            let patch = Tensor::from_vec(patch.clone(), (1, cost_to_go::CELLS), &device).unwrap();
            let memory = decision
                .memory
                .narrow(i, 1)
                .unwrap()
                .with_cost_to_go(patch)
                .unwrap();
            // Every candidate scored on its own, not in the planner's batch.
            let q: Vec<f32> = (0..n)
                .map(|j| {
                    let x = decision.network.narrow(0, i * n + j, 1).unwrap();
                    critic.q_min(&memory, &x).unwrap().to_vec1::<f32>().unwrap()[0]
                })
                .collect();
            let best = xnavdp_policy::perturb::argmax(&q).unwrap();
            assert_eq!(chunk, &decision.candidate(i, best), "env {i}: Q {q:?}");
        }
        assert_eq!("critic".parse::<Pick>(), Ok(Pick::Critic));
    }
}
