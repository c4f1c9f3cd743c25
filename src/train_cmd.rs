//! `xnavdp train` (the launcher), `xnavdp actor` and `xnavdp learner`: one run folder,
//! one learner process and N actor processes talking over iceoryx2.
//!
//! Run folder `runs/NAME/`: `config.toml` (everything, editable before `--resume`),
//! `run.json` (the run id), `metrics.jsonl` (one line per round), `checkpoints/`, `logs/`
//! (one file per process), `actors/actor-I.jsonl` (each incarnation's summary),
//! `learner.json` and `plots/` (training curves, written when the run ends).

use std::io::{BufRead, IsTerminal, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use clap::Args;
use iceoryx2::prelude::*;
use iceoryx2::service::ipc::Service as Ipc;
use serde::{Deserialize, Serialize};
use xnavdp_actor::process::{ActorConfig, ActorRun, run_actor};
use xnavdp_env::vec_env::EnvConfig;
use xnavdp_learner::critic_update::CriticConfig;
use xnavdp_learner::gqrm::{ActorScore, GqrmConfig, Method};
use xnavdp_learner::process::{LearnerConfig, LearnerRun, run_learner};
use xnavdp_policy::perturb::PerturbConfig;
use xnavdp_scenes::split::{self, Split};

use crate::scenes_cmd::write_file;

/// Everything a run is, as `config.toml`.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainConfig {
    pub preset: String,
    pub actors: u32,
    pub seed: u64,
    /// The pretrained policy every process starts from.
    pub pretrained: PathBuf,
    /// How the fine-tuned path sees the embodiment (the paper's ablation).
    #[serde(default)]
    pub embodiment_conditioning: Conditioning,
    /// Which train scene each actor owns; a `config.toml` without it is a run made before
    /// the order alternated, and keeps the split order it ran with.
    #[serde(default = "SceneOrder::earlier_runs")]
    pub scene_order: SceneOrder,
    /// Stop after this many critic updates / minutes (the first reached).
    pub max_updates: Option<u64>,
    pub max_minutes: Option<f64>,
    /// Restarts of one actor before the launcher gives up on the run.
    pub max_restarts: u32,
    pub actor: ActorConfig,
    pub learner: LearnerConfig,
}

/// The embodiment conditioning of the ft path that RL trains.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Conditioning {
    /// z_e through the delta MLP on the action tokens and FiLM after the final norm, both
    /// zero-initialised, so training starts from exactly the pretrained policy.
    #[default]
    Film,
    /// "Soft-prompt concat": z_e as one extra memory token only. The untrained token changes
    /// the ft path from the first step.
    SoftPrompt,
}

/// Which train scene actor `a` owns.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum SceneOrder {
    /// Scene seed + a of [`split::alternating`]: neighbouring actors cover a home and a
    /// commercial floor (the presets).
    Alternating,
    /// Scene (seed + a) mod 56 in split order, homes first (47 of them): every run before
    /// the eighth session, so every post-training figure in docs/RESULTS.md.
    Split,
}

impl SceneOrder {
    fn earlier_runs() -> SceneOrder {
        SceneOrder::Split
    }
}

/// The checkpoint a run's processes load: the pretrained one, or for the soft-prompt
/// variant its conversion in the run folder (written when the run is created).
fn start_checkpoint(dir: &Path, config: &TrainConfig) -> PathBuf {
    match config.embodiment_conditioning {
        Conditioning::Film => config.pretrained.clone(),
        Conditioning::SoftPrompt => dir.join("start-soft-prompt.safetensors"),
    }
}

/// The shipped pretrained base post-training starts from, relative to the repository
/// (docs/RESULTS.md, seventh session; the post-training figures of earlier sessions started
/// from `checkpoints/navdp-tiny.safetensors`).
pub const SHIPPED_CHECKPOINT: &str = "checkpoints/navdp-tiny-onerun.safetensors";

impl TrainConfig {
    /// `paper`: docs/METHOD.md §2–§3 values. `quick`: the same algorithm scaled for a 2-core
    /// machine (paper values in the comments).
    pub fn preset(name: &str) -> Result<TrainConfig> {
        let paper = TrainConfig {
            preset: name.into(),
            actors: 8,
            seed: 0,
            pretrained: SHIPPED_CHECKPOINT.into(),
            embodiment_conditioning: Conditioning::Film,
            scene_order: SceneOrder::Alternating,
            max_updates: Some(10_000),
            max_minutes: None,
            max_restarts: 10,
            actor: ActorConfig::default(),
            learner: LearnerConfig::default(),
        };
        match name {
            "paper" => Ok(paper),
            "quick" => Ok(TrainConfig {
                actors: 2,
                max_updates: Some(1200),
                actor: ActorConfig {
                    env: EnvConfig {
                        envs: 2,          // 8
                        episode_pool: 16, // 64
                        ..EnvConfig::default()
                    },
                    goal_candidates: 4,      // 8
                    perturbed_candidates: 4, // 8
                    warmup_steps: 8,         // 3000
                    first_switch: 40,        // 30,000
                    switch_every: 30,        // 24,000
                    round_steps: 4,          // 75
                    weight_timeout_s: 60.0,
                    ..ActorConfig::default()
                },
                learner: LearnerConfig {
                    critic: CriticConfig {
                        lr: 3e-4,               // 2e-5
                        lr_final: 1e-4,         // 1e-5
                        lr_decay_updates: 1000, // 10,000
                        minibatch: 16,          // 24
                        ..CriticConfig::default()
                    },
                    actor: GqrmConfig {
                        candidates: 16,           // 64
                        samples: 8,               // 64
                        states: 8,                // 24
                        top_k: 3,                 // 5
                        lr: 3e-5,                 // 2e-5
                        lr_final: 1.5e-5,         // 1e-5
                        lr_decay_updates: 1000,   // 10,000
                        critic_only_updates: 400, // 100
                        // Not in the paper: without it the update collapses the base to a
                        // robot that stands still (RESULTS, tenth session).
                        anchor: 10.0,
                        ..GqrmConfig::default()
                    },
                    replay_warmup: 8,     // 192
                    checkpoint_every: 25, // 50
                    dump_every: 10,       // 50
                    ..LearnerConfig::default()
                },
                ..paper
            }),
            other => bail!("unknown preset `{other}` (expected quick or paper)"),
        }
    }

    /// The config with `PATH=VALUE` applied (see [`crate::overrides::apply`]).
    pub fn with_override(&self, assignment: &str) -> Result<TrainConfig> {
        crate::overrides::apply(self, assignment)
    }

    fn read(dir: &Path) -> Result<TrainConfig> {
        let path = dir.join("config.toml");
        let text = std::fs::read_to_string(&path)
            .with_context(|| format!("cannot read {}", path.display()))?;
        toml::from_str(&text)
            .with_context(|| format!("{} is not a valid run config", path.display()))
    }
}

#[derive(Serialize, Deserialize)]
struct RunInfo {
    run_id: u64,
}

fn read_run_id(dir: &Path) -> Result<u64> {
    let path = dir.join("run.json");
    let text = std::fs::read_to_string(&path)
        .with_context(|| format!("cannot read {}", path.display()))?;
    let info: RunInfo = serde_json::from_str(&text)
        .with_context(|| format!("{} is not a valid run file", path.display()))?;
    Ok(info.run_id)
}

#[derive(Args)]
pub struct TrainArgs {
    /// Built-in preset: quick (minutes on a laptop) or paper.
    #[arg(long, default_value = "quick")]
    preset: String,
    /// Actor processes (default: the preset's).
    #[arg(long)]
    actors: Option<u32>,
    /// The run folder to create.
    #[arg(long, required_unless_present = "resume", conflicts_with = "resume")]
    out: Option<PathBuf>,
    /// Continue the run in this folder from its last checkpoint.
    #[arg(long)]
    resume: Option<PathBuf>,
    /// The pretrained checkpoint (default: the shipped one).
    #[arg(long)]
    checkpoint: Option<PathBuf>,
    /// Stop after this many minutes.
    #[arg(long)]
    minutes: Option<f64>,
    /// Stop after this many critic updates.
    #[arg(long)]
    updates: Option<u64>,
    #[arg(long)]
    seed: Option<u64>,
    /// Rounds an actor may run ahead of the newest weights (0 = synchronous, the paper's).
    #[arg(long)]
    max_policy_lag: Option<u64>,
    /// The actor update: gqrm (the paper's), dpmd (DPMD-original: minibatch-wide
    /// normalisation) or sft (uniform weights).
    #[arg(long)]
    method: Option<String>,
    /// The exploration perturbation: paper, reference (with the reference code's extras),
    /// none, reverse-only, nogoal-only or fixed-lambda (the paper's ablation).
    #[arg(long)]
    explore: Option<String>,
    /// Overrides one config value of a new run by its dotted path in config.toml, e.g.
    /// `--set learner.actor.top_k=3` (the value is TOML; repeatable; applied last).
    #[arg(long = "set", value_name = "PATH=VALUE")]
    overrides: Vec<String>,
}

#[derive(Args)]
pub struct ActorArgs {
    #[arg(long)]
    run_dir: PathBuf,
    #[arg(long)]
    actor_id: u32,
    /// How many times the launcher has started this actor (sequence numbers stay unique).
    #[arg(long, default_value_t = 0)]
    incarnation: u64,
    /// Stop after this many vectorised steps.
    #[arg(long)]
    max_steps: Option<u64>,
}

#[derive(Args)]
pub struct LearnerArgs {
    #[arg(long)]
    run_dir: PathBuf,
    #[arg(long)]
    resume: bool,
}

/// The train scene actor `a` owns ([`SceneOrder`]).
fn scene_of(c: &TrainConfig, a: u32) -> split::SceneEntry {
    let k = c.seed.wrapping_add(u64::from(a));
    match c.scene_order {
        SceneOrder::Alternating => split::alternating(Split::Train, k),
        SceneOrder::Split => {
            let scenes = split::entries(Split::Train);
            scenes[(k % scenes.len() as u64) as usize].clone()
        }
    }
}

fn critic_seed(c: &TrainConfig) -> u64 {
    c.seed.wrapping_add(0xc217)
}

pub fn actor(args: ActorArgs) -> Result<()> {
    let config = TrainConfig::read(&args.run_dir)?;
    let run_id = read_run_id(&args.run_dir)?;
    if args.actor_id >= config.actors {
        bail!(
            "actor id {} out of range: the run has {} actors",
            args.actor_id,
            config.actors
        );
    }
    let entry = scene_of(&config, args.actor_id);
    eprintln!(
        "actor {} (incarnation {}): scene {}, {} envs",
        args.actor_id, args.incarnation, entry.id, config.actor.env.envs
    );
    // The pid lets operators (and the crash test) find this incarnation.
    let actors_dir = args.run_dir.join("actors");
    std::fs::create_dir_all(&actors_dir)?;
    write_file(
        &actors_dir.join(format!("actor-{}.pid", args.actor_id)),
        &std::process::id().to_string(),
    )?;
    let summary = run_actor(ActorRun {
        run_id,
        actor_id: args.actor_id,
        actors: config.actors,
        scene: entry.generate(),
        checkpoint: &start_checkpoint(&args.run_dir, &config),
        critic_seed: critic_seed(&config),
        critic: config.learner.critic.spec(),
        seed: config
            .seed
            .wrapping_mul(1_000_003)
            .wrapping_add(u64::from(args.actor_id) << 16 | args.incarnation),
        sequence_start: xnavdp_shm_protocol::first_sequence(args.incarnation),
        max_steps: args.max_steps,
        config: actor_config(&config),
    })?;
    let path = actors_dir.join(format!("actor-{}.jsonl", args.actor_id));
    let mut file = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&path)?;
    writeln!(file, "{}", serde_json::to_string(&summary)?)?;
    eprintln!(
        "actor {}: {} steps, {} transitions sent, stopped ({})",
        args.actor_id, summary.steps, summary.sent, summary.stop
    );
    Ok(())
}

/// The actors' config: the run's, recording the cost-to-go patch where the actor update
/// scores by it.
fn actor_config(config: &TrainConfig) -> ActorConfig {
    let mut actor = config.actor.clone();
    actor.env.cost_to_go_patch |= config.learner.actor.score == ActorScore::CostToGo;
    actor
}

pub fn learner(args: LearnerArgs) -> Result<()> {
    let config = TrainConfig::read(&args.run_dir)?;
    let run_id = read_run_id(&args.run_dir)?;
    let scenes: Vec<_> = (0..config.actors)
        .map(|a| scene_of(&config, a).generate())
        .collect();
    let summary = run_learner(LearnerRun {
        run_id,
        actors: config.actors,
        envs_per_actor: config.actor.env.envs as u32,
        round_steps: config.actor.round_steps,
        pretrained: &start_checkpoint(&args.run_dir, &config),
        critic_seed: critic_seed(&config),
        critic: config.learner.critic.spec(),
        seed: config.seed,
        run_dir: &args.run_dir,
        max_updates: config.max_updates,
        max_seconds: config.max_minutes.map(|m| m * 60.0),
        resume: args.resume,
        scenes,
        config_text: toml::to_string(&config)?,
        config: config.learner.clone(),
        perturb: config.actor.perturb.clone(),
    })?;
    write_file(
        &args.run_dir.join("learner.json"),
        &serde_json::to_string_pretty(&summary)?,
    )?;
    eprintln!(
        "learner: {} rounds, {} updates, stopped ({})",
        summary.rounds, summary.updates, summary.stop
    );
    Ok(())
}

/// One child process the launcher owns.
struct Proc {
    child: Child,
    log: PathBuf,
}

fn spawn(args: Vec<String>, log: PathBuf) -> Result<Proc> {
    let exe = std::env::current_exe().context("cannot find the xnavdp executable")?;
    let file = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&log)
        .with_context(|| format!("cannot open {}", log.display()))?;
    let mut command = Command::new(exe);
    command
        .args(&args)
        .stdin(Stdio::null())
        .stdout(file.try_clone()?)
        .stderr(file);
    die_with_launcher(&mut command);
    let child = command.spawn().context("cannot start a child process")?;
    Ok(Proc { child, log })
}

/// The child gets SIGTERM when the launcher dies, however it dies (a `kill -9` of
/// `xnavdp train` must not leave a fleet training under pid 1). The launcher spawns every
/// child from its main thread, whose exit is what the kernel watches.
#[cfg(target_os = "linux")]
fn die_with_launcher(command: &mut Command) {
    use std::os::unix::process::CommandExt;
    let launcher = std::process::id();
    // SAFETY: between fork and exec the closure only makes async-signal-safe calls
    // (prctl, getppid, raise) and touches no memory the parent shares.
    unsafe {
        command.pre_exec(move || {
            if libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM) != 0 {
                return Err(std::io::Error::last_os_error());
            }
            // The launcher may have died before prctl took effect.
            if libc::getppid() as u32 != launcher {
                libc::raise(libc::SIGTERM);
            }
            Ok(())
        });
    }
}

#[cfg(not(target_os = "linux"))]
fn die_with_launcher(_command: &mut Command) {}

/// An advisory lock on the run folder, held by the launcher while it runs (and released by
/// the kernel when it dies): a second launcher on the same folder would start a second
/// fleet with the same run id.
fn lock_run(dir: &Path) -> Result<std::fs::File> {
    use std::io::Write;
    use std::os::fd::AsRawFd;
    let path = dir.join("launcher.lock");
    let mut file = std::fs::OpenOptions::new()
        .read(true)
        .write(true)
        .create(true)
        .truncate(false)
        .open(&path)
        .with_context(|| format!("cannot open {}", path.display()))?;
    // SAFETY: flock(2) on a descriptor this function owns.
    if unsafe { libc::flock(file.as_raw_fd(), libc::LOCK_EX | libc::LOCK_NB) } != 0 {
        let holder = std::fs::read_to_string(&path).unwrap_or_default();
        bail!(
            "{} is in use by another launcher (pid {}): stop it, or wait for it to finish",
            dir.display(),
            holder.trim()
        );
    }
    file.set_len(0)?;
    write!(file, "{}", std::process::id())?;
    Ok(file)
}

/// Asks a child to stop (SIGTERM: iceoryx2 nodes see it as a termination request).
fn terminate(child: &Child) {
    // SAFETY: kill(2) with a pid we own and a valid signal number has no memory effects.
    unsafe {
        libc::kill(child.id() as libc::pid_t, libc::SIGTERM);
    }
}

/// Removes the iceoryx2 resources of dead processes (a killed earlier run, a crashed actor).
fn clean_stale(node: &Node<Ipc>) {
    let state = node.try_cleanup_dead_nodes();
    if state.cleanups > 0 || state.failed_cleanups > 0 {
        eprintln!(
            "cleaned the iceoryx2 resources of {} dead processes ({} failed)",
            state.cleanups, state.failed_cleanups
        );
    }
}

/// The newest complete line of metrics.jsonl since `offset`.
/// The whole lines appended to `path` since `offset` (which moves past them).
fn new_lines(path: &Path, offset: &mut u64) -> Vec<String> {
    let mut lines = Vec::new();
    let Ok(mut file) = std::fs::File::open(path) else {
        return lines;
    };
    if file.seek(SeekFrom::Start(*offset)).is_err() {
        return lines;
    }
    let mut reader = std::io::BufReader::new(file);
    let mut line = Vec::new();
    // Bytes, not text: a line that is not UTF-8 must not stop the tail there.
    while reader.read_until(b'\n', &mut line).is_ok_and(|n| n > 0) && line.ends_with(b"\n") {
        *offset += line.len() as u64;
        lines.push(String::from_utf8_lossy(&line).into_owned());
        line.clear();
    }
    lines
}

/// The learner's warnings (a damaged replay dump on resume) reach the user on the
/// launcher's stderr, not only in its log.
fn forward_warnings(log: &Path, offset: &mut u64, tty: bool) {
    for line in new_lines(log, offset) {
        if line.contains("warning:") {
            eprint!("{}{line}", if tty { "\r\x1b[K" } else { "" });
        }
    }
}

fn newest_metrics(path: &Path, offset: &mut u64) -> Option<serde_json::Value> {
    new_lines(path, offset)
        .iter()
        .rev()
        .find_map(|l| serde_json::from_str(l).ok())
}

fn status_line(m: &serde_json::Value) -> String {
    let f = |k: &str| m[k].as_f64().unwrap_or(0.0);
    let eval = if f("eval_episodes") > 0.0 {
        format!(
            "{:.0}% of {}",
            100.0 * f("eval_successes") / f("eval_episodes"),
            f("eval_episodes")
        )
    } else {
        "-".into()
    };
    let num = |v: &serde_json::Value, digits: usize| {
        v.as_f64().map_or("-".into(), |x| format!("{x:.digits$}"))
    };
    let actor = &m["actor"];
    format!(
        "round {:>4}  v{:<4} updates {:>5}  env steps/s {:>6.0}  replay {:>5}  critic loss {}  q {}  actor loss {}  λ {}  q spread {}  behind kept/all {}/{}  length kept/all {}/{} m  eval SR {eval}  ({:.0} s)",
        f("round"),
        f("version"),
        f("updates"),
        f("env_steps_per_s"),
        f("replay"),
        num(&m["critic"]["loss"], 3),
        num(&m["critic"]["q"], 2),
        num(&actor["loss"], 4),
        num(&actor["temperature"], 2),
        num(&actor["q_spread"], 3),
        num(&actor["backward_kept"], 2),
        num(&actor["backward_all"], 2),
        num(&actor["length_kept"], 2),
        num(&actor["length_all"], 2),
        f("seconds"),
    )
}

/// Every value a process would fail on, refused before any process starts.
fn validate(config: &TrainConfig) -> Result<()> {
    if config.actors == 0 {
        bail!("--actors must be at least 1");
    }
    if let Some(m) = config.max_minutes.filter(|m| !(m.is_finite() && *m > 0.0)) {
        bail!("--minutes must be positive, got {m}");
    }
    config.learner.validate().map_err(anyhow::Error::msg)?;
    config.actor.validate().map_err(anyhow::Error::msg)
}

pub fn train(args: TrainArgs) -> Result<()> {
    let (dir, config, run_id, resume, _lock) = match (&args.out, &args.resume) {
        (_, Some(dir)) => {
            let lock = lock_run(dir)?;
            let mut config = TrainConfig::read(dir)?;
            validate(&config)?;
            let run_id = read_run_id(dir)?;
            if !dir.join("checkpoints/latest.safetensors").exists() {
                bail!("{} has no checkpoint to resume from", dir.display());
            }
            // A new budget for the continued run (counted from the run's start).
            if args.updates.is_some() || args.minutes.is_some() {
                config.max_updates = args.updates;
                config.max_minutes = args.minutes;
                write_file(&dir.join("config.toml"), &toml::to_string(&config)?)?;
            }
            (dir.clone(), config, run_id, true, lock)
        }
        (Some(dir), None) => {
            if dir.join("config.toml").exists() {
                bail!(
                    "{} already holds a run: continue it with --resume {0} or choose another --out",
                    dir.display()
                );
            }
            let mut config = TrainConfig::preset(&args.preset)?;
            if let Some(n) = args.actors {
                config.actors = n;
            }
            if let Some(p) = &args.checkpoint {
                config.pretrained = p.clone();
            }
            if let Some(s) = args.seed {
                config.seed = s;
            }
            if let Some(lag) = args.max_policy_lag {
                config.actor.max_policy_lag = lag;
            }
            if let Some(m) = &args.method {
                config.learner.actor.method = Method::parse(m).with_context(|| {
                    format!("unknown --method `{m}` (expected gqrm, dpmd or sft)")
                })?;
            }
            if let Some(e) = &args.explore {
                config.actor.perturb = PerturbConfig::named(e).with_context(|| {
                    format!(
                        "unknown --explore `{e}` (expected one of {})",
                        PerturbConfig::NAMES.join(", ")
                    )
                })?;
            }
            if args.updates.is_some() || args.minutes.is_some() {
                config.max_updates = args.updates;
                config.max_minutes = args.minutes;
            }
            for o in &args.overrides {
                config = config.with_override(o)?;
            }
            validate(&config)?;
            if !config.pretrained.exists() {
                bail!(
                    "the pretrained checkpoint {} does not exist (run from the repository root, or pass --checkpoint)",
                    config.pretrained.display()
                );
            }
            config.pretrained = config.pretrained.canonicalize()?;
            // Every process loads it: refuse a bad file before starting any.
            xnavdp_policy::load::load_policy(&config.pretrained).with_context(|| {
                format!(
                    "cannot use {} as the pretrained policy",
                    config.pretrained.display()
                )
            })?;
            // Everything is checked: the folder is made, and locked before anything is written.
            std::fs::create_dir_all(dir.join("logs"))?;
            let lock = lock_run(dir)?;
            if dir.join("config.toml").exists() {
                bail!("{} was just started by another launcher", dir.display());
            }
            if config.embodiment_conditioning == Conditioning::SoftPrompt {
                let start = start_checkpoint(dir, &config);
                xnavdp_policy::load::write_soft_prompt_variant(&config.pretrained, &start)
                    .with_context(|| format!("cannot write {}", start.display()))?;
            }
            write_file(&dir.join("config.toml"), &toml::to_string(&config)?)?;
            let run_id = std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)?
                .as_nanos() as u64
                ^ u64::from(std::process::id()) << 32;
            write_file(
                &dir.join("run.json"),
                &serde_json::to_string(&RunInfo { run_id })?,
            )?;
            (dir.clone(), config, run_id, false, lock)
        }
        (None, None) => bail!("give --out DIR for a new run or --resume DIR"),
    };
    let dir_s = dir.to_string_lossy().into_owned();
    let node = NodeBuilder::new()
        .name(&NodeName::new("xnavdp-train").map_err(|e| anyhow::anyhow!("{e:?}"))?)
        .create::<Ipc>()
        .map_err(|e| anyhow::anyhow!("cannot create the launcher's iceoryx2 node: {e:?}"))?;
    clean_stale(&node);
    std::fs::create_dir_all(dir.join("logs"))?;
    eprintln!(
        "run {run_id:016x} in {}: {} actors x {} envs, preset {}, {}",
        dir.display(),
        config.actors,
        config.actor.env.envs,
        config.preset,
        if resume { "resumed" } else { "new" }
    );

    let mut learner_args = vec!["learner".to_string(), "--run-dir".into(), dir_s.clone()];
    if resume {
        learner_args.push("--resume".into());
    }
    let learner_log = dir.join("logs/learner.log");
    let mut log_offset = std::fs::metadata(&learner_log).map_or(0, |m| m.len());
    let mut learner = spawn(learner_args, learner_log)?;
    let actor_args = |i: u32, incarnation: u64| {
        vec![
            "actor".to_string(),
            "--run-dir".into(),
            dir_s.clone(),
            "--actor-id".into(),
            i.to_string(),
            "--incarnation".into(),
            incarnation.to_string(),
        ]
    };
    let mut incarnation: Vec<u64> = vec![0; config.actors as usize];
    let mut restarts = vec![0u32; config.actors as usize];
    let mut actors: Vec<Option<Proc>> = (0..config.actors)
        .map(|i| spawn(actor_args(i, 0), dir.join(format!("logs/actor-{i}.log"))).map(Some))
        .collect::<Result<_>>()?;

    let tty = std::io::stderr().is_terminal();
    let metrics = dir.join("metrics.jsonl");
    let mut offset = std::fs::metadata(&metrics).map_or(0, |m| m.len());
    let started = Instant::now();
    let mut interrupted = false;
    let learner_status = loop {
        if node.wait(Duration::from_millis(200)).is_err() && !interrupted {
            interrupted = true;
            eprintln!("\nstopping: asking the learner and actors to finish…");
            terminate(&learner.child);
            for p in actors.iter().flatten() {
                terminate(&p.child);
            }
        }
        if let Some(status) = learner.child.try_wait()? {
            break status;
        }
        for i in 0..actors.len() {
            let Some(p) = actors[i].as_mut() else {
                continue;
            };
            let Some(status) = p.child.try_wait()? else {
                continue;
            };
            if interrupted || status.success() {
                actors[i] = None;
                continue;
            }
            clean_stale(&node);
            restarts[i] += 1;
            if restarts[i] > config.max_restarts {
                terminate(&learner.child);
                bail!(
                    "actor {i} died {} times (last: {status}); see {}",
                    restarts[i],
                    p.log.display()
                );
            }
            incarnation[i] += 1;
            eprintln!(
                "\nactor {i} died ({status}); restarting it (restart {})",
                restarts[i]
            );
            let args = actor_args(i as u32, incarnation[i]);
            let log = p.log.clone();
            actors[i] = Some(spawn(args, log)?);
        }
        forward_warnings(&learner.log, &mut log_offset, tty);
        if let Some(m) = newest_metrics(&metrics, &mut offset) {
            let line = status_line(&m);
            if tty {
                eprint!("\r{line}\x1b[K");
            } else {
                eprintln!("{line}");
            }
        }
    };
    forward_warnings(&learner.log, &mut log_offset, tty);
    // A learner that finished sent the actors their shutdown; one that died did not.
    if !learner_status.success() {
        for p in actors.iter().flatten() {
            terminate(&p.child);
        }
    }
    let deadline = Instant::now() + Duration::from_secs(20);
    for p in actors.iter_mut().flatten() {
        while p.child.try_wait()?.is_none() {
            if Instant::now() > deadline {
                let _ = p.child.kill();
                let _ = p.child.wait();
                break;
            }
            std::thread::sleep(Duration::from_millis(50));
        }
    }
    clean_stale(&node);
    if tty {
        eprintln!();
    }
    if !learner_status.success() {
        bail!(
            "the learner failed ({learner_status}); see {}. Continue with --resume {}",
            learner.log.display(),
            dir.display()
        );
    }
    let plots = dir.join("plots");
    crate::plot::write_training_plots(&metrics, &plots)?;
    println!(
        "run finished in {:.0} s: metrics in {}, curves in {}, checkpoints in {}",
        started.elapsed().as_secs_f64(),
        metrics.display(),
        plots.display(),
        dir.join("checkpoints").display()
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn overrides_set_nested_values_and_refuse_unknown_paths_and_bad_values() {
        let quick = TrainConfig::preset("quick").unwrap();
        let c = quick
            .with_override("learner.actor.critic_only_updates=4")
            .unwrap()
            .with_override("learner.actor.method = \"dpmd\"")
            .unwrap()
            .with_override("actor.perturb.flip_prob=0")
            .unwrap()
            .with_override("max_minutes=2.5")
            .unwrap();
        assert_eq!(c.learner.actor.critic_only_updates, 4);
        assert_eq!(c.learner.actor.method, Method::Dpmd);
        assert_eq!(c.actor.perturb.flip_prob, 0.0);
        assert_eq!(c.max_minutes, Some(2.5));
        // A bare word is a string.
        let c = quick.with_override("learner.actor.method=sft").unwrap();
        assert_eq!(c.learner.actor.method, Method::Sft);
        for bad in [
            "learner.actor.top_kk=3",
            "learner.nothing.top_k=3",
            "learner.actor.top_k=three",
            "learner.actor.method=bogus",
            "no-equals-sign",
        ] {
            assert!(quick.with_override(bad).is_err(), "{bad}");
        }
    }

    #[test]
    fn two_actors_cover_both_scene_kinds_and_earlier_runs_keep_their_scenes() {
        use xnavdp_scenes::SceneKind;
        let quick = TrainConfig::preset("quick").unwrap();
        for seed in [0, 30, 20_261_216, u64::MAX] {
            let c = TrainConfig {
                seed,
                ..quick.clone()
            };
            let kinds = [scene_of(&c, 0).kind, scene_of(&c, 1).kind];
            assert!(
                kinds.contains(&SceneKind::Home) && kinds.contains(&SceneKind::Commercial),
                "seed {seed}: {kinds:?}"
            );
        }
        // A config.toml written before the field existed runs the split order it ran with.
        let mut table: toml::Table = toml::from_str(&toml::to_string(&quick).unwrap()).unwrap();
        table.remove("scene_order");
        let earlier: TrainConfig = toml::from_str(&toml::to_string(&table).unwrap()).unwrap();
        assert_eq!(earlier.scene_order, SceneOrder::Split);
        assert_eq!(scene_of(&earlier, 0).id, "train-home-000");
        assert_eq!(scene_of(&earlier, 1).id, "train-home-001");
    }
}
