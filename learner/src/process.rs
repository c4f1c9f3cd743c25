//! The learner process (docs/ARCHITECTURE.md, "Processes and data flow"): receives and validates
//! transitions into one replay shard per actor, runs a round of critic updates after every
//! `round_steps` vectorised steps of each live actor (the paper's synchronous mode; actors
//! may run `max_policy_lag` rounds ahead), broadcasts the versioned weights, and writes
//! metrics and atomic checkpoints (weights, Adam moments, RNG state, counters).

use std::collections::BTreeMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use candle_core::Tensor;
use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::prelude::*;
use iceoryx2::service::ipc::Service as Ipc;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use xnavdp_policy::checkpoint::{self, CheckpointError};
use xnavdp_policy::config::{ConfigError, PolicyError};
use xnavdp_policy::critic::{CriticSpec, TwinCritic};
use xnavdp_policy::load::{EMBODIMENT_TOKEN_KEY, LoadError, load_policy};
use xnavdp_policy::model::{Part, Policy};
use xnavdp_policy::perturb::PerturbConfig;
use xnavdp_policy::weights;
use xnavdp_shm_protocol::services::{self, IpcError, ipc};
use xnavdp_shm_protocol::{
    BlobChecksum, CONTROL_SHUTDOWN, Control, DEPTH_PIXELS, Expect, Heartbeat, MAGIC,
    PROTOCOL_VERSION, ServiceLimits, ServiceNames, WeightHeader, flags, incarnation_of,
    validate_heartbeat, validate_transition,
};

use crate::critic_update::{CriticConfig, TdStats};
use crate::dump::{DumpError, recover_transitions, write_shard};
use crate::gqrm::{ActorStats, GqrmConfig};
use crate::replay::Shard;
use crate::update::{Gqrm, UpdateRule};

/// What the learner does (docs/METHOD.md §2–§3 values as defaults).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LearnerConfig {
    pub critic: CriticConfig,
    /// The actor update (method, candidates, weights, temperature, schedule).
    pub actor: GqrmConfig,
    /// Transitions kept per env ring (250).
    pub replay_capacity: usize,
    /// Usable transitions a shard needs before it joins the updates.
    pub replay_warmup: usize,
    /// Updates per round (8 minibatches of 24 = 192 transitions per shard).
    pub updates_per_round: usize,
    /// A numbered checkpoint every this many rounds (`latest` is rewritten every round).
    pub checkpoint_every: u64,
    /// An actor silent this long is left out of the round's quorum (dead or restarting).
    pub stale_actor_s: f64,
    /// Every shard is dumped to `replay/shard-I.mcap` every this many rounds and at exit.
    pub dump_every: u64,
    /// Threads of the learner process's matrix products and per-shard gradients (0 = one
    /// per core); `xnavdp train` starts it with `RAYON_NUM_THREADS` set to this
    /// (docs/BENCHMARKS.md, "Threads of the fleet").
    pub threads: usize,
}

impl LearnerConfig {
    /// A clear message for a value the learner cannot run with (checked before it starts).
    pub fn validate(&self) -> Result<(), ConfigError> {
        let counts = [
            ("learner.replay_capacity", self.replay_capacity as u64),
            ("learner.updates_per_round", self.updates_per_round as u64),
            ("learner.checkpoint_every", self.checkpoint_every),
            ("learner.dump_every", self.dump_every),
            ("learner.critic.minibatch", self.critic.minibatch as u64),
            ("learner.critic.polyak_every", self.critic.polyak_every),
            ("learner.critic.n_step", self.critic.n_step as u64),
        ];
        if let Some((key, _)) = counts.iter().find(|(_, v)| *v == 0) {
            return Err(ConfigError::new(*key, "must be at least 1"));
        }
        let c = &self.critic;
        let rules = [
            (
                "learner.stale_actor_s",
                self.stale_actor_s.is_finite() && self.stale_actor_s > 0.0,
                "a positive number of seconds",
                self.stale_actor_s,
            ),
            (
                "learner.critic.gamma",
                (0.0..1.0).contains(&c.gamma),
                "in [0, 1)",
                c.gamma,
            ),
            (
                "learner.critic.tau",
                c.tau > 0.0 && c.tau <= 1.0,
                "in (0, 1]",
                c.tau,
            ),
            ("learner.critic.lr", c.lr >= 0.0, ">= 0", c.lr),
            (
                "learner.critic.lr_final",
                c.lr_final >= 0.0,
                ">= 0",
                c.lr_final,
            ),
            (
                "learner.critic.grad_clip",
                c.grad_clip > 0.0,
                "> 0",
                c.grad_clip,
            ),
        ];
        if let Some((key, _, rule, v)) = rules.iter().find(|(_, ok, _, _)| !ok) {
            return Err(ConfigError::new(*key, format!("must be {rule}, got {v}")));
        }
        self.actor.validate()
    }
}

impl Default for LearnerConfig {
    fn default() -> Self {
        LearnerConfig {
            critic: CriticConfig::default(),
            actor: GqrmConfig::default(),
            replay_capacity: 250,
            replay_warmup: 192,
            updates_per_round: 8,
            checkpoint_every: 50,
            stale_actor_s: 10.0,
            dump_every: 50,
            threads: 0,
        }
    }
}

/// Everything one learner process needs.
pub struct LearnerRun<'a> {
    pub run_id: u64,
    pub actors: u32,
    pub envs_per_actor: u32,
    /// Vectorised steps per round of each actor.
    pub round_steps: u64,
    pub pretrained: &'a Path,
    pub critic_seed: u64,
    /// How the critics start and what they read (the actors use the same).
    pub critic: CriticSpec,
    pub seed: u64,
    /// metrics.jsonl, checkpoints/ and learner.json go here.
    pub run_dir: &'a Path,
    /// Stop after this many updates or seconds (whichever comes first).
    pub max_updates: Option<u64>,
    pub max_seconds: Option<f64>,
    /// Continue from `run_dir/checkpoints/latest.safetensors`, refilling the shards from
    /// `run_dir/replay/`.
    pub resume: bool,
    /// Each actor's scene, for the occupancy grid of the dumps.
    pub scenes: Vec<xnavdp_scenes::SceneSpec>,
    /// The run's config as TOML, stored in every dump.
    pub config_text: String,
    pub config: LearnerConfig,
    /// The actors' perturbation, which the actor update's candidates use too.
    pub perturb: PerturbConfig,
}

/// Per-actor counters.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct ShardSummary {
    pub received: u64,
    /// Transitions refilled from an earlier learner's dump on resume.
    pub refilled: u64,
    pub dropped: u64,
    pub held: usize,
}

/// What the learner did.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct LearnerSummary {
    pub rounds: u64,
    pub updates: u64,
    pub version: u64,
    pub rejected: u64,
    pub shards: Vec<ShardSummary>,
    pub stop: String,
}

/// One line of metrics.jsonl (read back with defaults for what older runs did not write).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct RoundMetrics {
    pub round: u64,
    pub version: u64,
    pub updates: u64,
    pub seconds: f64,
    pub received: u64,
    pub rejected: u64,
    pub dropped: u64,
    pub replay: usize,
    pub env_steps: u64,
    pub env_steps_per_s: f64,
    pub episodes: u64,
    pub successes: u64,
    pub eval_episodes: u64,
    pub eval_successes: u64,
    pub critic: Option<TdStats>,
    /// `None` until the actor updates start.
    pub actor: Option<ActorStats>,
}

#[derive(Debug, thiserror::Error)]
pub enum LearnerError {
    #[error(transparent)]
    Ipc(#[from] IpcError),
    #[error(transparent)]
    Policy(#[from] PolicyError),
    #[error(transparent)]
    Load(#[from] LoadError),
    #[error(transparent)]
    Checkpoint(#[from] CheckpointError),
    #[error("candle: {0}")]
    Candle(#[from] candle_core::Error),
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error(transparent)]
    Dump(#[from] DumpError),
    #[error("cannot resume: {0}")]
    Resume(String),
    #[error("{0}")]
    Config(String),
}

/// Counters that a checkpoint carries across a resume.
#[derive(Clone, Copy, Debug, Default)]
struct Counters {
    rounds: u64,
    version: u64,
}

struct State {
    policy: Policy,
    critic: TwinCritic,
    rule: Box<dyn UpdateRule>,
    rng: ChaCha8Rng,
    counters: Counters,
}

const OPT_PREFIX: &str = "optim.";

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> LearnerError + '_ {
    move |source| LearnerError::Io {
        path: path.to_path_buf(),
        source,
    }
}

fn save_checkpoint(state: &State, path: &Path, run_id: u64) -> Result<(), LearnerError> {
    let mut tensors: Vec<(String, Tensor)> = Vec::new();
    for varmap in [state.policy.varmap(), state.critic.varmap()] {
        let data = varmap
            .data()
            .lock()
            .map_err(|_| LearnerError::Config("variable map lock poisoned".into()))?;
        tensors.extend(data.iter().map(|(n, v)| (n.clone(), v.as_tensor().clone())));
    }
    tensors.extend(state.rule.state(OPT_PREFIX)?);
    let t = state.rule.updates();
    let extra = BTreeMap::from([
        ("run_id".to_string(), run_id.to_string()),
        ("rounds".to_string(), state.counters.rounds.to_string()),
        (
            "policy_version".to_string(),
            state.counters.version.to_string(),
        ),
        ("optimizer_steps".to_string(), t.to_string()),
        ("update_rule".to_string(), state.rule.name().to_string()),
        (
            EMBODIMENT_TOKEN_KEY.to_string(),
            if state.policy.embodiment_token() {
                "on"
            } else {
                "off"
            }
            .to_string(),
        ),
        ("rng_seed".to_string(), hex(&state.rng.get_seed())),
        ("rng_stream".to_string(), state.rng.get_stream().to_string()),
        (
            "rng_word_pos".to_string(),
            state.rng.get_word_pos().to_string(),
        ),
    ]);
    let config = serde_json::to_string(state.policy.config())
        .map_err(|e| LearnerError::Config(e.to_string()))?;
    checkpoint::save(path, &tensors, &config, &extra)?;
    Ok(())
}

fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

fn unhex(s: &str) -> Option<[u8; 32]> {
    let mut out = [0u8; 32];
    if s.len() != 64 {
        return None;
    }
    for (i, o) in out.iter_mut().enumerate() {
        *o = u8::from_str_radix(s.get(2 * i..2 * i + 2)?, 16).ok()?;
    }
    Some(out)
}

fn resume_state(path: &Path, run_id: u64, state: &mut State) -> Result<(), LearnerError> {
    let meta = checkpoint::read_meta(path)?;
    let get = |k: &str| {
        meta.extra
            .get(k)
            .ok_or_else(|| LearnerError::Resume(format!("{} has no `{k}` entry", path.display())))
    };
    let num = |k: &str| -> Result<u64, LearnerError> {
        get(k)?
            .parse()
            .map_err(|_| LearnerError::Resume(format!("{}: `{k}` is not a number", path.display())))
    };
    if num("run_id")? != run_id {
        return Err(LearnerError::Resume(format!(
            "{} belongs to another run",
            path.display()
        )));
    }
    let parts: Vec<&str> = Part::ALL
        .iter()
        .map(|p| p.prefix().trim_end_matches('.'))
        .collect();
    checkpoint::load_parts_into(path, state.policy.varmap(), &parts)?;
    checkpoint::load_parts_into(path, state.critic.varmap(), &["critic"])?;
    let (_, tensors) = checkpoint::load(path, state.policy.device())?;
    let moments: Vec<(String, Tensor)> = tensors
        .into_iter()
        .filter(|(n, _)| n.starts_with(OPT_PREFIX))
        .collect();
    if get("update_rule")? != state.rule.name() {
        return Err(LearnerError::Resume(format!(
            "{} was written by the update rule {:?}, this learner runs {:?}",
            path.display(),
            get("update_rule")?,
            state.rule.name()
        )));
    }
    state
        .rule
        .load_state(&moments, OPT_PREFIX, num("optimizer_steps")?)
        .map_err(LearnerError::Resume)?;
    let seed = unhex(get("rng_seed")?)
        .ok_or_else(|| LearnerError::Resume("rng_seed is not 32 hex bytes".into()))?;
    let word_pos: u128 = get("rng_word_pos")?
        .parse()
        .map_err(|_| LearnerError::Resume("rng_word_pos is not a number".into()))?;
    state.rng = ChaCha8Rng::from_seed(seed);
    state.rng.set_stream(num("rng_stream")?);
    state.rng.set_word_pos(word_pos);
    state.counters = Counters {
        rounds: num("rounds")?,
        version: num("policy_version")?,
    };
    Ok(())
}

struct Ports {
    node: Node<Ipc>,
    transitions: iceoryx2::port::subscriber::Subscriber<Ipc, xnavdp_shm_protocol::Transition, ()>,
    weights: WeightPublisher,
    control: iceoryx2::port::publisher::Publisher<Ipc, Control, ()>,
    heartbeat: iceoryx2::port::subscriber::Subscriber<Ipc, Heartbeat, ()>,
}

fn open_ports(run: &LearnerRun<'_>, blob_len: usize) -> Result<Ports, LearnerError> {
    let names = ServiceNames::new(run.run_id);
    let limits = ServiceLimits::for_fleet(
        run.actors as usize,
        run.envs_per_actor as usize,
        run.round_steps as usize,
    );
    let node = services::node("xnavdp-learner")?;
    let transitions = services::transitions(&node, &names, &limits)?
        .subscriber_builder()
        .buffer_size(limits.transition_buffer)
        .create()
        .map_err(ipc("create the transition subscriber"))?;
    let weights = services::weights(&node, &names, &limits)?
        .publisher_builder()
        .initial_max_slice_len(blob_len)
        .max_loaned_samples(1)
        .create()
        .map_err(ipc("create the weight publisher"))?;
    let control = services::control(&node, &names, &limits)?
        .publisher_builder()
        .create()
        .map_err(ipc("create the control publisher"))?;
    let heartbeat = services::heartbeat(&node, &names, &limits)?
        .subscriber_builder()
        .create()
        .map_err(ipc("create the heartbeat subscriber"))?;
    Ok(Ports {
        node,
        transitions,
        weights,
        control,
        heartbeat,
    })
}

/// The weight service's publisher.
pub type WeightPublisher = iceoryx2::port::publisher::Publisher<Ipc, [u8], WeightHeader>;

/// Publishes `vars` as version `version` of the run's weights: the values written once,
/// straight into the loaned blob, its checksum, the header (docs/ARCHITECTURE.md,
/// "Processes and data flow").
pub fn broadcast(
    publisher: &WeightPublisher,
    vars: &[candle_core::Var],
    run_id: u64,
    version: u64,
    (updates, actor_updates): (u64, u64),
) -> Result<(), LearnerError> {
    let len = weights::byte_len(vars);
    let mut sample = publisher
        .loan_slice_uninit(len)
        .map_err(ipc("loan the weight blob"))?;
    let mut sum = BlobChecksum::new();
    weights::write(vars, sample.payload_mut(), |values| sum.f32s(values))?;
    // SAFETY: `weights::write` returned Ok, so it wrote every byte of the payload.
    let mut sample = unsafe { sample.assume_init() };
    *sample.user_header_mut() = WeightHeader {
        magic: MAGIC,
        version: PROTOCOL_VERSION,
        run_id,
        policy_version: version,
        updates,
        byte_len: len as u64,
        checksum: sum.finish(),
        actor_updates: u32::try_from(actor_updates).unwrap_or(u32::MAX),
        _pad: 0,
    };
    sample.send().map_err(ipc("send the weight blob"))?;
    Ok(())
}

/// Drains the transition subscriber: valid records go to their actor's shard (the actor
/// ids are returned, one per record), the others are counted in `rejected`.
fn receive(
    ports: &Ports,
    expect: &Expect,
    shards: &mut [Shard],
    rejected: &mut u64,
) -> Result<Vec<usize>, LearnerError> {
    let mut from = Vec::new();
    while let Some(sample) = ports
        .transitions
        .receive()
        .map_err(ipc("receive transitions"))?
    {
        let t = sample.payload();
        match validate_transition(t, expect) {
            Ok(()) => {
                let a = t.header.actor_id as usize;
                shards[a].push(t);
                // FINAL observations are not steps: the round quota counts transitions.
                if t.header.flags & flags::FINAL == 0 {
                    from.push(a);
                }
            }
            Err(e) => {
                *rejected += 1;
                if *rejected <= 10 {
                    tracing::warn!("learner: rejected a transition: {e}");
                }
            }
        }
    }
    Ok(from)
}

/// The newest heartbeat of every actor, and the counters of its earlier incarnations: a
/// restarted actor counts its env steps and episodes from zero again.
struct Beats {
    newest: Vec<Option<Heartbeat>>,
    earlier: Vec<Vec<Heartbeat>>,
}

impl Beats {
    fn new(actors: usize) -> Beats {
        Beats {
            newest: vec![None; actors],
            earlier: vec![Vec::new(); actors],
        }
    }

    fn record(&mut self, actor: usize, beat: Heartbeat) {
        if let Some(old) = self.newest[actor] {
            if incarnation_of(old.header.sequence) < incarnation_of(beat.header.sequence) {
                self.earlier[actor].push(old);
            } else if incarnation_of(old.header.sequence) > incarnation_of(beat.header.sequence) {
                return;
            }
        }
        self.newest[actor] = Some(beat);
    }

    /// A counter summed over every actor and incarnation.
    fn total(&self, counter: fn(&Heartbeat) -> u64) -> u64 {
        let newest = self.newest.iter().flatten();
        newest
            .chain(self.earlier.iter().flatten())
            .map(counter)
            .sum()
    }
}

/// Runs the learner until a budget is spent or SIGINT/SIGTERM; then tells the actors to
/// stop, writes the last checkpoint and returns its counters.
pub fn run_learner(run: LearnerRun<'_>) -> Result<LearnerSummary, LearnerError> {
    let c = &run.config;
    if run.actors == 0 || run.envs_per_actor == 0 || run.round_steps == 0 {
        return Err(LearnerError::Config(
            "actors, envs per actor and round steps must be positive".into(),
        ));
    }
    let policy = load_policy(run.pretrained)?;
    let pc = policy.config().clone();
    if pc.depth_width * pc.depth_height != DEPTH_PIXELS {
        return Err(LearnerError::Config(format!(
            "the policy's camera is {}x{}, transition records carry {DEPTH_PIXELS} pixels",
            pc.depth_width, pc.depth_height
        )));
    }
    let critic = TwinCritic::for_policy(&policy, run.critic_seed, run.critic)?;
    let rule: Box<dyn UpdateRule> = Box::new(Gqrm::new(
        &policy,
        &critic,
        c.critic.clone(),
        c.actor.clone(),
        run.perturb.clone(),
    )?);
    let mut state = State {
        policy,
        critic,
        rule,
        rng: ChaCha8Rng::seed_from_u64(run.seed ^ 0x1ea7_0000),
        counters: Counters::default(),
    };
    let ckpt_dir = run.run_dir.join("checkpoints");
    std::fs::create_dir_all(&ckpt_dir).map_err(io_err(&ckpt_dir))?;
    let latest = ckpt_dir.join("latest.safetensors");
    if run.resume {
        resume_state(&latest, run.run_id, &mut state)?;
        tracing::info!(
            "learner: resumed from {} at round {}, version {}",
            latest.display(),
            state.counters.rounds,
            state.counters.version
        );
    }
    let vars = weights::broadcast_vars(&state.policy, &state.critic)?;
    let ports = open_ports(&run, weights::byte_len(&vars))?;
    let publish = |state: &State| {
        broadcast(
            &ports.weights,
            &vars,
            run.run_id,
            state.counters.version,
            (state.rule.updates(), state.rule.actor_updates()),
        )
    };
    // Every actor waits for this blob before its first step: its rounds count from here.
    publish(&state)?;
    let mut connections_updated = Instant::now();

    let expect = Expect {
        run_id: run.run_id,
        actors: run.actors,
        envs: run.envs_per_actor,
    };
    let n = run.actors as usize;
    let mut shards: Vec<Shard> = (0..n)
        .map(|_| Shard::new(run.envs_per_actor as usize, c.replay_capacity))
        .collect();
    let dump_path = |a: usize| run.run_dir.join(format!("replay/shard-{a}.mcap"));
    let mut refilled = vec![0u64; n];
    if run.resume {
        for (a, shard) in shards.iter_mut().enumerate() {
            let path = dump_path(a);
            if !path.exists() {
                continue;
            }
            let recovered = recover_transitions(&path)?;
            let mut foreign = 0u64;
            for t in &recovered.transitions {
                if validate_transition(t, &expect).is_ok() && t.header.actor_id as usize == a {
                    shard.refill(t);
                    refilled[a] += 1;
                } else {
                    foreign += 1;
                }
            }
            if !recovered.is_whole() || foreign > 0 {
                tracing::warn!(
                    "learner: {} is damaged ({}): kept its {} whole records, skipped {} \
                     that failed their checksum and {} of another run or actor (or an older \
                     protocol), lost {} in \
                     unreadable chunks. The run goes on; the next dump rewrites the file whole.",
                    path.display(),
                    recovered
                        .damage
                        .as_deref()
                        .unwrap_or("records of another run"),
                    refilled[a],
                    recovered.corrupt,
                    foreign,
                    recovered.lost
                );
            }
        }
        tracing::info!(
            "learner: refilled {} transitions from the replay dumps",
            refilled.iter().sum::<u64>()
        );
    }
    let dump = |shards: &[Shard]| -> Result<(), LearnerError> {
        for (a, shard) in shards.iter().enumerate() {
            write_shard(
                &dump_path(a),
                shard,
                run.scenes.get(a),
                &run.config_text,
                pc.action_scale,
            )?;
        }
        Ok(())
    };
    let mut new_since_round = vec![0u64; n];
    // Every actor counts as live from the start, so the first rounds wait for an actor that
    // is still loading instead of running without it (which made runs of the same seed
    // differ); one that never shows up drops out after `stale_actor_s`.
    let mut last_seen: Vec<Instant> = vec![Instant::now(); n];
    let mut beats = Beats::new(n);
    let mut rejected = 0u64;
    let quota = run.round_steps * u64::from(run.envs_per_actor);
    let stale = Duration::from_secs_f64(c.stale_actor_s);
    let metrics_path = run.run_dir.join("metrics.jsonl");
    let mut metrics = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&metrics_path)
        .map_err(io_err(&metrics_path))?;
    let start = Instant::now();
    let mut round_started = Instant::now();

    let stop = loop {
        if services::stop_requested(&ports.node, Duration::from_millis(1)) {
            break "signal";
        }
        // iceoryx2 hands its history (the latest blob, a shutdown) to an actor that
        // subscribed after the send only when the publisher updates its connections: a
        // started or restarted actor would otherwise wait a whole round for its weights.
        if connections_updated.elapsed() >= Duration::from_millis(10) {
            ports
                .weights
                .update_connections()
                .map_err(ipc("connect the weight subscribers"))?;
            ports
                .control
                .update_connections()
                .map_err(ipc("connect the control subscribers"))?;
            connections_updated = Instant::now();
        }
        for a in receive(&ports, &expect, &mut shards, &mut rejected)? {
            new_since_round[a] += 1;
            last_seen[a] = Instant::now();
        }
        while let Some(sample) = ports
            .heartbeat
            .receive()
            .map_err(ipc("receive heartbeats"))?
        {
            let b = *sample.payload();
            if validate_heartbeat(&b, &expect).is_ok() {
                let a = b.header.actor_id as usize;
                last_seen[a] = Instant::now();
                beats.record(a, b);
            } else {
                rejected += 1;
            }
        }
        let live: Vec<usize> = (0..n).filter(|&a| last_seen[a].elapsed() < stale).collect();
        let ready = live
            .iter()
            .filter(|&&a| new_since_round[a] >= quota)
            .count();
        let due = ready > 0 && (ready == live.len() || round_started.elapsed() > stale);
        if !due {
            if run
                .max_seconds
                .is_some_and(|s| start.elapsed().as_secs_f64() >= s)
            {
                break "max-seconds";
            }
            continue;
        }

        // One round: the update rule on the shards past their warm-up, then the broadcast.
        let busy_from = Instant::now();
        let warm: Vec<&Shard> = shards
            .iter()
            .filter(|s| s.usable_len() >= c.replay_warmup.max(1))
            .collect();
        let updates = if warm.is_empty() {
            0
        } else {
            c.updates_per_round
        };
        let stats =
            state
                .rule
                .round(&state.policy, &state.critic, &warm, updates, &mut state.rng)?;
        state.counters.rounds += 1;
        state.counters.version += 1;
        for count in &mut new_since_round {
            *count = count.saturating_sub(quota);
        }
        round_started = Instant::now();
        publish(&state)?;

        let sum = |f: fn(&Heartbeat) -> u64| beats.total(f);
        let seconds = start.elapsed().as_secs_f64();
        let line = RoundMetrics {
            round: state.counters.rounds,
            version: state.counters.version,
            updates: state.rule.updates(),
            seconds,
            received: shards.iter().map(|s| s.received).sum(),
            rejected,
            dropped: shards.iter().map(|s| s.dropped).sum(),
            replay: shards.iter().map(Shard::len).sum(),
            env_steps: sum(|b| b.env_steps),
            env_steps_per_s: sum(|b| b.env_steps) as f64 / seconds.max(1e-9),
            episodes: sum(|b| b.episodes),
            successes: sum(|b| b.successes),
            eval_episodes: sum(|b| b.eval_episodes),
            eval_successes: sum(|b| b.eval_successes),
            critic: stats.map(|s| s.critic),
            actor: stats.and_then(|s| s.actor),
        };
        let json = serde_json::to_string(&line).map_err(|e| LearnerError::Config(e.to_string()))?;
        writeln!(metrics, "{json}").map_err(io_err(&metrics_path))?;
        save_checkpoint(&state, &latest, run.run_id)?;
        if c.checkpoint_every > 0 && state.counters.rounds.is_multiple_of(c.checkpoint_every) {
            let numbered = ckpt_dir.join(format!("round-{:06}.safetensors", state.counters.rounds));
            save_checkpoint(&state, &numbered, run.run_id)?;
        }
        if c.dump_every > 0 && state.counters.rounds.is_multiple_of(c.dump_every) {
            dump(&shards)?;
        }
        // The round's time is the learner's, not the actors' silence: without this a long
        // round made every actor look stale, and the next round (or the drain) ran
        // without them.
        let busy = busy_from.elapsed();
        for seen in &mut last_seen {
            *seen += busy;
        }
        if run.max_updates.is_some_and(|u| state.rule.updates() >= u) {
            break "max-updates";
        }
        if run
            .max_seconds
            .is_some_and(|s| start.elapsed().as_secs_f64() >= s)
        {
            break "max-seconds";
        }
    };

    ports
        .control
        .send_copy(Control::new(run.run_id, CONTROL_SHUTDOWN))
        .map_err(ipc("send shutdown"))?;
    // Drain: every live actor finishes its step, sends its last heartbeat, and everything it
    // sent before is received here (or counted as dropped).
    let drain_until = Instant::now() + Duration::from_secs_f64(c.stale_actor_s);
    let mut finished = vec![false; n];
    while Instant::now() < drain_until {
        receive(&ports, &expect, &mut shards, &mut rejected)?;
        while let Some(sample) = ports
            .heartbeat
            .receive()
            .map_err(ipc("receive heartbeats"))?
        {
            let b = *sample.payload();
            if validate_heartbeat(&b, &expect).is_ok() && b.last == 1 {
                let a = b.header.actor_id as usize;
                shards[a].dropped += shards[a].behind(b.header.sequence);
                finished[a] = true;
            }
        }
        let pending = (0..n).any(|a| !finished[a] && last_seen[a].elapsed() < stale);
        if !pending {
            break;
        }
        std::thread::sleep(Duration::from_millis(2));
    }
    save_checkpoint(&state, &latest, run.run_id)?;
    dump(&shards)?;
    Ok(LearnerSummary {
        rounds: state.counters.rounds,
        updates: state.rule.updates(),
        version: state.counters.version,
        rejected,
        shards: shards
            .iter()
            .zip(&refilled)
            .map(|(s, &refilled)| ShardSummary {
                received: s.received,
                refilled,
                dropped: s.dropped,
                held: s.len(),
            })
            .collect(),
        stop: stop.to_string(),
    })
}
