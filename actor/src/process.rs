//! The actor process (docs/ARCHITECTURE.md, "Processes and data flow", docs/METHOD.md §2): one
//! scene, M envs, the embodiment rotation, candidate generation with the newest weights, and every
//! macro step written in place into loaned iceoryx2 memory and sent to the learner.
//!
//! One decision, all envs at once:
//! 1. sample G goal-conditioned and P no-goal chunks per env (one call, shared encodings);
//! 2. perturb: P candidates tau = s ⊙ (tau_goal + lambda · tau_nogoal) ([`xnavdp_policy::perturb::perturb`]);
//! 3. choose: warm-up → the single perturbed candidate; evaluation episode → the best
//!    unperturbed by min(Q1, Q2); otherwise with probability `greedy_prob` the best perturbed,
//!    else a uniformly random perturbed one (the coin per env);
//! 4. step the envs one macro step and send one [`Transition`] per env.
//!
//! Synchronous rounds: after every `round_steps` vectorised steps the actor waits for the
//! weights of the next round (at most `max_policy_lag` rounds behind; 0 = the paper's
//! synchronous mode).

use std::path::Path;
use std::time::{Duration, Instant};

use candle_core::Tensor;
use iceoryx2::prelude::*;
use iceoryx2::service::ipc::Service as Ipc;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use xnavdp_policy::config::{ConfigError, PolicyError};
use xnavdp_policy::critic::{CriticSpec, TwinCritic};
use xnavdp_policy::load::{LoadError, load_policy};
use xnavdp_policy::memory::Memory;
use xnavdp_policy::model::Policy;
use xnavdp_policy::perturb::{
    Chunk, PerturbConfig, argmax, chunks_of, network_units, perturbed_candidates,
};
use xnavdp_policy::sample::sample;
use xnavdp_policy::weights;
use xnavdp_scenes::{RobotId, SceneSpec};
use xnavdp_shm_protocol::services::{self, IpcError, ipc};
use xnavdp_shm_protocol::{
    CHUNK_LEN, CONTROL_SHUTDOWN, COST_PATCH_CELLS, DEPTH_PIXELS, Heartbeat, RecordHeader,
    RewardTerms, ServiceLimits, ServiceNames, Transition, flags, validate_weights,
};

use xnavdp_env::embodiment::Embodiment;
use xnavdp_env::vec_env::{EnvConfig, EnvError, Observation, StepResult, VecEnv};

/// What an actor does (docs/METHOD.md §2 values as defaults; the quick preset scales them).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ActorConfig {
    pub env: EnvConfig,
    /// Unperturbed goal-conditioned candidates per state (8).
    pub goal_candidates: usize,
    /// Perturbed candidates per state, one no-goal sample each (8).
    pub perturbed_candidates: usize,
    /// Vectorised steps with one perturbed candidate and no critic (3000).
    pub warmup_steps: u64,
    /// Probability of executing the best perturbed candidate rather than a random one.
    pub greedy_prob: f64,
    /// Every `eval_every`-th episode of an env is an evaluation episode (3).
    pub eval_every: u64,
    /// Embodiment rotation: robot (actor id + switches) % 3, first switch after
    /// `first_switch` vectorised steps, then every `switch_every` (the paper counts 30,000 and
    /// 24,000 simulator steps).
    pub first_switch: u64,
    pub switch_every: u64,
    /// Vectorised steps per learner round (75).
    pub round_steps: u64,
    /// Rounds the actor may run ahead of the newest weights (0 = synchronous).
    pub max_policy_lag: u64,
    /// Give up waiting for a round's weights after this long (the learner may be gone).
    pub weight_timeout_s: f64,
    pub heartbeat_every_s: f64,
    pub perturb: PerturbConfig,
    /// Which chunk a transition records as its action.
    pub record_chunk: RecordedChunk,
    /// Threads of each actor process (1: an actor is one env loop, the fleet runs one per
    /// core; 0 = one per core); `xnavdp train` starts it with `RAYON_NUM_THREADS` set to
    /// this (docs/BENCHMARKS.md, "Threads of the fleet").
    pub threads: usize,
}

/// The action a transition carries, which the critics learn Q of.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum RecordedChunk {
    /// The chunk after post-processing, as the MPC tracked it (the reference code's).
    Executed,
    /// The candidate the actor chose, before post-processing: the kind of chunk the actor's
    /// selection and the GQRM update score with Q.
    Planned,
}

impl Default for ActorConfig {
    fn default() -> Self {
        ActorConfig {
            env: EnvConfig::default(),
            goal_candidates: 8,
            perturbed_candidates: 8,
            warmup_steps: 3000,
            greedy_prob: 0.5,
            eval_every: 3,
            first_switch: 30_000,
            switch_every: 24_000,
            round_steps: 75,
            max_policy_lag: 0,
            weight_timeout_s: 120.0,
            heartbeat_every_s: 1.0,
            perturb: PerturbConfig::default(),
            record_chunk: RecordedChunk::Executed,
            threads: 1,
        }
    }
}

impl ActorConfig {
    /// The robot of `actor` after `steps` vectorised steps.
    pub fn robot_at(&self, actor: u32, steps: u64) -> RobotId {
        let switches = if steps < self.first_switch {
            0
        } else {
            1 + (steps - self.first_switch) / self.switch_every.max(1)
        };
        RobotId::ALL[((u64::from(actor) + switches) % 3) as usize]
    }

    /// A clear message for a value no actor can run with (checked before any starts).
    pub fn validate(&self) -> Result<(), ConfigError> {
        let counts = [
            ("actor.env.envs", self.env.envs as u64),
            ("actor.goal_candidates", self.goal_candidates as u64),
            (
                "actor.perturbed_candidates",
                self.perturbed_candidates as u64,
            ),
            ("actor.round_steps", self.round_steps),
        ];
        if let Some((key, _)) = counts.iter().find(|(_, v)| *v == 0) {
            return Err(ConfigError::new(*key, "must be at least 1"));
        }
        let seconds = [
            ("actor.weight_timeout_s", self.weight_timeout_s),
            ("actor.heartbeat_every_s", self.heartbeat_every_s),
        ];
        if let Some((key, v)) = seconds.iter().find(|(_, v)| !(v.is_finite() && *v > 0.0)) {
            return Err(ConfigError::new(
                *key,
                format!("must be a positive number of seconds, got {v}"),
            ));
        }
        if !(0.0..=1.0).contains(&self.greedy_prob) {
            return Err(ConfigError::new(
                "actor.greedy_prob",
                format!("must lie in [0, 1], got {}", self.greedy_prob),
            ));
        }
        self.perturb.validate().map_err(|e| e.within("actor"))
    }
}

/// Everything one actor process needs.
pub struct ActorRun<'a> {
    pub run_id: u64,
    pub actor_id: u32,
    pub actors: u32,
    pub scene: SceneSpec,
    pub checkpoint: &'a Path,
    /// Seeds the critics' initialisation: the learner uses the same.
    pub critic_seed: u64,
    /// How the critics start and what they read (the learner uses the same).
    pub critic: CriticSpec,
    pub seed: u64,
    /// The first sequence number: a restarted actor continues above its predecessor's.
    pub sequence_start: u64,
    /// Stop after this many vectorised steps (else on shutdown or a signal).
    pub max_steps: Option<u64>,
    pub config: ActorConfig,
}

/// What the actor did, written by the launcher's tests and logs.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct ActorSummary {
    pub actor_id: u32,
    pub steps: u64,
    pub sent: u64,
    pub send_failures: u64,
    pub episodes: u64,
    pub successes: u64,
    pub eval_episodes: u64,
    pub eval_successes: u64,
    /// Every weight version adopted, in order.
    pub versions: Vec<u64>,
    pub rejected_weights: u64,
    /// Why it stopped: "max-steps", "shutdown", "signal", "learner-timeout".
    pub stop: String,
}

#[derive(Debug, thiserror::Error)]
pub enum ActorError {
    #[error(transparent)]
    Ipc(#[from] IpcError),
    #[error(transparent)]
    Env(#[from] EnvError),
    #[error(transparent)]
    Policy(#[from] PolicyError),
    #[error(transparent)]
    Load(#[from] LoadError),
    #[error("candle: {0}")]
    Candle(#[from] candle_core::Error),
    #[error("{0}")]
    Config(String),
}

/// The actor's view of the fleet's services.
struct Ports {
    node: Node<Ipc>,
    transitions: iceoryx2::port::publisher::Publisher<Ipc, Transition, ()>,
    weights: iceoryx2::port::subscriber::Subscriber<Ipc, [u8], xnavdp_shm_protocol::WeightHeader>,
    control: iceoryx2::port::subscriber::Subscriber<Ipc, xnavdp_shm_protocol::Control, ()>,
    heartbeat: iceoryx2::port::publisher::Publisher<Ipc, Heartbeat, ()>,
}

impl Ports {
    fn open(run: &ActorRun<'_>) -> Result<Ports, ActorError> {
        let names = ServiceNames::new(run.run_id);
        let c = &run.config;
        let limits =
            ServiceLimits::for_fleet(run.actors as usize, c.env.envs, c.round_steps as usize);
        let node = services::node(&format!("xnavdp-actor-{}", run.actor_id))?;
        let service = services::transitions(&node, &names, &limits)?;
        // Records sent before the learner subscribes are lost without a trace (no history, no
        // sequence gap the learner could count): wait for it first.
        let waited = Instant::now();
        while service.dynamic_config().number_of_subscribers() == 0 {
            if services::stop_requested(&node, Duration::from_millis(10))
                || waited.elapsed().as_secs_f64() > run.config.weight_timeout_s
            {
                return Err(ActorError::Config(
                    "no learner subscribed to the transitions".into(),
                ));
            }
        }
        let transitions = service
            .publisher_builder()
            .create()
            .map_err(ipc("create the transition publisher"))?;
        let weights = services::weights(&node, &names, &limits)?
            .subscriber_builder()
            .create()
            .map_err(ipc("create the weight subscriber"))?;
        let control = services::control(&node, &names, &limits)?
            .subscriber_builder()
            .create()
            .map_err(ipc("create the control subscriber"))?;
        let heartbeat = services::heartbeat(&node, &names, &limits)?
            .publisher_builder()
            .create()
            .map_err(ipc("create the heartbeat publisher"))?;
        Ok(Ports {
            node,
            transitions,
            weights,
            control,
            heartbeat,
        })
    }
}

/// The policy and critics the actor decides with, and the weight list the blob fills.
struct Brain {
    policy: Policy,
    critic: TwinCritic,
    vars: Vec<candle_core::Var>,
    blob_len: u64,
    version: u64,
    /// Whether a blob from the learner was adopted yet (the first one sets where the
    /// actor's rounds count from, whatever its version).
    synced: bool,
}

impl Brain {
    /// Adopts the newest valid blob waiting, if it is newer than what the actor has.
    fn adopt(
        &mut self,
        ports: &Ports,
        run_id: u64,
        summary: &mut ActorSummary,
    ) -> Result<bool, ActorError> {
        let mut adopted = false;
        while let Some(sample) = ports.weights.receive().map_err(ipc("receive weights"))? {
            let header = *sample.user_header();
            if let Err(e) = validate_weights(&header, sample.payload(), run_id, self.blob_len) {
                tracing::warn!("actor: rejected a weight blob: {e}");
                summary.rejected_weights += 1;
                continue;
            }
            if self.synced && header.policy_version <= self.version {
                continue;
            }
            weights::read(&self.vars, sample.payload())?;
            self.synced = true;
            self.version = header.policy_version;
            summary.versions.push(self.version);
            adopted = true;
        }
        Ok(adopted)
    }
}

/// min(Q1, Q2) of `chunks` (network units, grouped per state) for the states' memory (the
/// encoding the sampling made; with their privileged patches when the critic reads them).
fn q_values(
    brain: &Brain,
    memory: &Memory,
    patches: Option<&Tensor>,
    chunks: &[Vec<[[f32; 2]; CHUNK_LEN]>],
) -> Result<Vec<Vec<f32>>, ActorError> {
    let n = chunks.first().map_or(0, Vec::len);
    let mut memory = memory.clone();
    if let Some(p) = patches {
        memory = memory.with_cost_to_go(p.clone())?;
    }
    let memory = memory.repeat_interleave(n)?;
    let flat: Vec<f32> = chunks
        .iter()
        .flatten()
        .flatten()
        .flatten()
        .copied()
        .collect();
    let rows = chunks.len() * n;
    let x = Tensor::from_vec(flat, (rows, CHUNK_LEN, 2), brain.policy.device())?;
    let q = brain.critic.q_min(&memory, &x)?.to_vec1::<f32>()?;
    Ok(q.chunks(n.max(1)).map(<[f32]>::to_vec).collect())
}

fn stopped(mut summary: ActorSummary, why: &str) -> ActorSummary {
    summary.stop = why.to_string();
    summary
}

/// Runs the actor until `max_steps`, a shutdown message, SIGINT/SIGTERM, or a learner that
/// stopped answering.
pub fn run_actor(run: ActorRun<'_>) -> Result<ActorSummary, ActorError> {
    let c = run.config.clone();
    if c.goal_candidates == 0 || c.perturbed_candidates == 0 {
        return Err(ActorError::Config(
            "goal_candidates and perturbed_candidates must be positive".into(),
        ));
    }
    let policy = load_policy(run.checkpoint)?;
    let pc = policy.config().clone();
    if pc.depth_width * pc.depth_height != DEPTH_PIXELS {
        return Err(ActorError::Config(format!(
            "the policy's camera is {}x{}, transition records carry {DEPTH_PIXELS} pixels",
            pc.depth_width, pc.depth_height
        )));
    }
    let critic = TwinCritic::for_policy(&policy, run.critic_seed, run.critic)?;
    let vars = weights::broadcast_vars(&policy, &critic)?;
    let blob_len = weights::byte_len(&vars) as u64;
    let mut brain = Brain {
        policy,
        critic,
        vars,
        blob_len,
        version: 0,
        synced: false,
    };
    let ports = Ports::open(&run)?;
    let mut summary = ActorSummary {
        actor_id: run.actor_id,
        ..ActorSummary::default()
    };

    let robot = c.robot_at(run.actor_id, 0);
    let mut env_config = c.env.clone();
    env_config.render_depth = true;
    // Recorded for a critic that reads it, or when the config asks (the privileged actor
    // score, docs/METHOD.md §4).
    env_config.cost_to_go_patch |= run.critic.cost_to_go;
    env_config.seed = run.seed;
    let mut env = VecEnv::new(run.scene.clone(), env_config, &[Embodiment::builtin(robot)])?;
    let m = env.len();
    let mut rng = ChaCha8Rng::seed_from_u64(run.seed ^ 0xac70_0000);
    let mut header = RecordHeader::new(run.run_id, run.actor_id);
    header.sequence = run.sequence_start;
    let mut episode_index = vec![0u64; m];
    let mut env_steps = 0u64;
    let mut current_robot = robot;
    let heartbeat_every = Duration::from_secs_f64(c.heartbeat_every_s.max(0.05));
    let mut last_beat = Instant::now() - heartbeat_every;
    // The learner broadcasts its weights when it starts (version 0 in a new run, its
    // checkpoint's version on resume): the actor's rounds count from there. An actor that
    // counted from 0 on a resumed run at version V ran V rounds ahead unsynchronised and had
    // most of its records dropped (issue 17).
    let waited = Instant::now();
    while !brain.adopt(&ports, run.run_id, &mut summary)? {
        if services::stop_requested(&ports.node, Duration::from_millis(2)) {
            return Ok(stopped(summary, "signal"));
        }
        if shutdown_requested(&ports, run.run_id)? {
            return Ok(stopped(summary, "shutdown"));
        }
        if waited.elapsed().as_secs_f64() > c.weight_timeout_s {
            return Err(ActorError::Config(format!(
                "no weights from the learner within {} s",
                c.weight_timeout_s
            )));
        }
    }
    let start_version = brain.version;
    let scale = pc.action_scale;

    let stop = 'run: loop {
        if run.max_steps.is_some_and(|n| summary.steps >= n) {
            break 'run "max-steps";
        }
        if services::stop_requested(&ports.node, Duration::ZERO) {
            break 'run "signal";
        }
        if shutdown_requested(&ports, run.run_id)? {
            break 'run "shutdown";
        }
        brain.adopt(&ports, run.run_id, &mut summary)?;
        if last_beat.elapsed() >= heartbeat_every {
            beat(&ports, &header, env_steps, &summary, false)?;
            last_beat = Instant::now();
        }

        // Rotation (docs/METHOD.md §2): switch at each env's next reset.
        let robot = c.robot_at(run.actor_id, summary.steps);
        if robot != current_robot {
            for i in 0..m {
                env.set_embodiment(i, Embodiment::builtin(robot));
            }
            current_robot = robot;
        }

        let chunks = decide(&brain, &env, &c, &episode_index, summary.steps, &mut rng)?;
        let poses: Vec<([f64; 2], f64)> = (0..m).map(|i| env.pose(i)).collect();
        let results = env.step(&chunks)?;
        summary.steps += 1;
        for (i, r) in results.iter().enumerate() {
            env_steps += r.steps as u64;
            let eval = c.eval_every > 0 && episode_index[i] % c.eval_every == c.eval_every - 1;
            header.env_id = i as u32;
            header.policy_version = brain.version;
            header.embodiment = r.observation.embodiment.index() as u32;
            header.actor_steps = summary.steps;
            header.flags = record_flags(r, eval);
            let action = match c.record_chunk {
                RecordedChunk::Executed => &r.chunk,
                RecordedChunk::Planned => &chunks[i],
            };
            let sent = send(&ports, |t| {
                write_transition(t, &header, r, action, poses[i], scale);
            });
            count_send(sent, &mut summary, run.actor_id);
            header.sequence += 1;
            if let Some(fin) = &r.final_state {
                let mut last = header;
                last.flags = flags::FINAL | (header.flags & flags::EVAL);
                let sent = send(&ports, |t| {
                    t.header = last;
                    write_observation(t, &fin.observation, fin.pose);
                });
                count_send(sent, &mut summary, run.actor_id);
                header.sequence += 1;
            }
            if r.terminal {
                episode_index[i] += 1;
                summary.episodes += 1;
                summary.successes += u64::from(r.success);
                if eval {
                    summary.eval_episodes += 1;
                    summary.eval_successes += u64::from(r.success);
                }
            }
        }

        // Synchronous rounds: wait for the weights of the round just finished.
        if c.round_steps > 0 && summary.steps.is_multiple_of(c.round_steps) {
            let rounds = summary.steps / c.round_steps;
            let needed = (start_version + rounds).saturating_sub(c.max_policy_lag);
            let waited = Instant::now();
            while brain.version < needed {
                if services::stop_requested(&ports.node, Duration::from_millis(2)) {
                    break 'run "signal";
                }
                if shutdown_requested(&ports, run.run_id)? {
                    break 'run "shutdown";
                }
                brain.adopt(&ports, run.run_id, &mut summary)?;
                if last_beat.elapsed() >= heartbeat_every {
                    beat(&ports, &header, env_steps, &summary, false)?;
                    last_beat = Instant::now();
                }
                if waited.elapsed().as_secs_f64() > c.weight_timeout_s {
                    break 'run "learner-timeout";
                }
            }
        }
    };
    beat(&ports, &header, env_steps, &summary, true)?;
    summary.stop = stop.to_string();
    Ok(summary)
}

fn count_send(sent: Result<(), IpcError>, summary: &mut ActorSummary, actor: u32) {
    match sent {
        Ok(()) => summary.sent += 1,
        Err(e) => {
            summary.send_failures += 1;
            tracing::warn!("actor {actor}: {e}");
        }
    }
}

fn record_flags(r: &StepResult, eval: bool) -> u32 {
    let mut f = 0;
    if r.terminal {
        f |= flags::TERMINAL;
    }
    if r.truncated {
        f |= flags::TRUNCATED;
    }
    if r.success {
        f |= flags::SUCCESS;
    }
    if eval {
        f |= flags::EVAL;
    }
    f
}

fn shutdown_requested(ports: &Ports, run_id: u64) -> Result<bool, ActorError> {
    while let Some(msg) = ports.control.receive().map_err(ipc("receive control"))? {
        let msg = *msg.payload();
        if msg.magic == xnavdp_shm_protocol::MAGIC
            && msg.run_id == run_id
            && msg.kind == CONTROL_SHUTDOWN
        {
            return Ok(true);
        }
    }
    Ok(false)
}

fn beat(
    ports: &Ports,
    header: &RecordHeader,
    env_steps: u64,
    s: &ActorSummary,
    last: bool,
) -> Result<(), ActorError> {
    let beat = Heartbeat {
        header: *header,
        env_steps,
        episodes: s.episodes,
        successes: s.successes,
        eval_episodes: s.eval_episodes,
        eval_successes: s.eval_successes,
        last: u32::from(last),
        _pad: 0,
    };
    ports
        .heartbeat
        .send_copy(beat)
        .map_err(ipc("send a heartbeat"))?;
    Ok(())
}

/// Loans a record, zeroes it, lets `fill` write it in place in shared memory, and sends it.
fn send(ports: &Ports, fill: impl FnOnce(&mut Transition)) -> Result<(), IpcError> {
    let mut sample = ports
        .transitions
        .loan_uninit()
        .map_err(ipc("loan a transition sample"))?;
    // SAFETY: `Transition` is plain old data (integers and floats only), for which the
    // all-zero bit pattern is a valid value.
    let mut sample = unsafe {
        sample.payload_mut().as_mut_ptr().write_bytes(0, 1);
        sample.assume_init()
    };
    fill(sample.payload_mut());
    sample.send().map_err(ipc("send a transition"))?;
    Ok(())
}

fn write_observation(t: &mut Transition, o: &Observation, (p, yaw): ([f64; 2], f64)) {
    t.goal = o.goal;
    t.pose = [p[0] as f32, p[1] as f32, yaw as f32];
    let n = o.depth.len().min(DEPTH_PIXELS);
    t.depth[..n].copy_from_slice(&o.depth[..n]);
    let n = o.cost_to_go.len().min(COST_PATCH_CELLS);
    t.cost_to_go[..n].copy_from_slice(&o.cost_to_go[..n]);
}

// The record's patch is the policy crate's patch.
const _: () = assert!(xnavdp_policy::cost_to_go::CELLS == COST_PATCH_CELLS);

fn write_transition(
    t: &mut Transition,
    header: &RecordHeader,
    r: &StepResult,
    action: &[[f64; 2]],
    pose: ([f64; 2], f64),
    scale: f64,
) {
    t.header = *header;
    write_observation(t, &r.observation, pose);
    t.chunk = network_units(action, scale);
    t.reward = r.reward as f32;
    t.terms = RewardTerms {
        living: r.terms.living as f32,
        arrival: r.terms.arrival as f32,
        collision: r.terms.collision as f32,
        immobility: r.terms.immobility as f32,
        stability: r.terms.stability as f32,
        progress: r.progress as f32,
    };
    t.steps = r.steps as u32;
}

/// The chunk every env executes this decision (module docs, steps 1–3).
fn decide(
    brain: &Brain,
    env: &VecEnv,
    c: &ActorConfig,
    episode_index: &[u64],
    steps: u64,
    rng: &mut ChaCha8Rng,
) -> Result<Vec<Chunk>, ActorError> {
    let obs = env.observations();
    let pc = brain.policy.config();
    let (h, w) = (pc.depth_height, pc.depth_width);
    let b = obs.len();
    let depth: Vec<f32> = obs.iter().flat_map(|o| o.depth.iter().copied()).collect();
    let goals: Vec<f32> = obs.iter().flat_map(|o| o.goal).collect();
    let ids: Vec<u32> = obs.iter().map(|o| o.embodiment.index() as u32).collect();
    let device = brain.policy.device();
    let depth = Tensor::from_vec(depth, (b, 1, h, w), device)?;
    let goals = Tensor::from_vec(goals, (b, 2), device)?;
    let warm = steps < c.warmup_steps;
    let (n_goal, n_pert) = if warm {
        (1, 1)
    } else {
        (c.goal_candidates, c.perturbed_candidates)
    };
    let samples = sample(
        &brain.policy,
        &depth,
        &goals,
        &ids,
        n_goal,
        n_pert,
        rng.random(),
    )?;
    let goal = chunks_of(&samples.goal)?;
    let nogoal = chunks_of(&samples.nogoal)?;
    let perturbed = perturbed_candidates(&goal, &nogoal, n_pert, &c.perturb, rng);
    if warm {
        return Ok(perturbed
            .into_iter()
            .map(|mut p| p.swap_remove(0))
            .collect());
    }
    let scale = pc.action_scale;
    let units = |set: &[Vec<Chunk>]| -> Vec<Vec<[[f32; 2]; CHUNK_LEN]>> {
        set.iter()
            .map(|cs| cs.iter().map(|ch| network_units(ch, scale)).collect())
            .collect()
    };
    let patches = if brain.critic.reads_cost_to_go() {
        let flat: Vec<f32> = obs.iter().flat_map(|o| o.cost_to_go.clone()).collect();
        if flat.len() != b * COST_PATCH_CELLS {
            return Err(ActorError::Config(
                "the critic reads the cost-to-go patch and the env renders none".into(),
            ));
        }
        Some(Tensor::from_vec(flat, (b, COST_PATCH_CELLS), device)?)
    } else {
        None
    };
    let memory = &samples.memory;
    let q_goal = q_values(brain, memory, patches.as_ref(), &units(&goal))?;
    let q_pert = q_values(brain, memory, patches.as_ref(), &units(&perturbed))?;
    Ok((0..b)
        .map(|i| {
            let eval = c.eval_every > 0 && episode_index[i] % c.eval_every == c.eval_every - 1;
            if eval {
                goal[i][argmax(&q_goal[i]).unwrap_or(0)].clone()
            } else if rng.random_bool(c.greedy_prob) {
                perturbed[i][argmax(&q_pert[i]).unwrap_or(0)].clone()
            } else {
                perturbed[i][rng.random_range(0..n_pert)].clone()
            }
        })
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rotation_follows_the_reference_schedule() {
        let c = ActorConfig {
            first_switch: 10,
            switch_every: 5,
            ..ActorConfig::default()
        };
        let robots: Vec<RobotId> = [0, 9, 10, 14, 15, 20]
            .iter()
            .map(|&s| c.robot_at(1, s))
            .collect();
        assert_eq!(
            robots,
            [
                RobotId::Go2,
                RobotId::Go2,
                RobotId::G1,
                RobotId::G1,
                RobotId::Dingo,
                RobotId::Go2
            ]
        );
    }
}
