//! `xnavdp pretrain`: imitation pretraining from the A* oracle (nominal robot only), then
//! optional DAgger rounds (docs/METHOD.md, "DAgger"), resumable at round boundaries.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result, bail};
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};
use serde::{Deserialize, Serialize};
use xnavdp_deploy::dagger::{self, DaggerConfig, RoundStats};
use xnavdp_deploy::eval::{EVAL_CANDIDATES, EvalConfig, evaluate_on};
use xnavdp_deploy::policy_planner::PolicyPlanner;
use xnavdp_env::dataset::{DatasetConfig, generate_counted};
use xnavdp_learner::pretrain::{Draw, PretrainConfig, Pretrainer, StepLoss};
use xnavdp_policy::config::PolicyConfig;
use xnavdp_policy::dataset::Dataset;
use xnavdp_policy::load::{load_policy, read_model_config};
use xnavdp_policy::model::Policy;
use xnavdp_policy::{checkpoint, dataset};
use xnavdp_scenes::RobotId;
use xnavdp_scenes::split::SceneEntry;

use crate::overrides;
use crate::plot::{self, Series};
use crate::progress::Progress;
use crate::scenes_cmd::write_file;

#[derive(Args)]
pub struct PretrainArgs {
    /// `quick` (a few train scenes, minutes on a laptop) or `paper` (all 56 train scenes
    /// but the held-out ones, 10× the expert data, DAgger rounds).
    #[arg(long, default_value = "quick")]
    preset: String,
    /// Where the checkpoint goes; the expert data is kept beside it as OUT.data.safetensors,
    /// the loss curves as OUT.loss.csv and OUT.loss.png, the SR per round as OUT.rounds.csv
    /// and OUT.rounds.png, and the rounds' data shards and checkpoints in OUT.pretrain/.
    #[arg(long)]
    out: PathBuf,
    /// Train on this expert dataset instead of generating one.
    #[arg(long)]
    data: Option<PathBuf>,
    /// Continue the run of `--out` after its last finished round, with its own config,
    /// checkpoint, optimiser state and data (`--dagger-rounds` may raise the round count).
    #[arg(long)]
    resume: bool,
    /// Override the preset's optimiser steps on the expert data (round 0).
    #[arg(long)]
    steps: Option<usize>,
    /// Override the preset's number of train scenes.
    #[arg(long)]
    max_scenes: Option<usize>,
    /// Override the preset's expert episodes per train scene.
    #[arg(long)]
    episodes_per_scene: Option<usize>,
    /// Override the preset's number of DAgger rounds after the expert round.
    #[arg(long)]
    dagger_rounds: Option<usize>,
    /// Override the preset's optimiser steps after each DAgger round.
    #[arg(long)]
    steps_per_round: Option<usize>,
    /// Override the preset's envs per train scene in a DAgger round.
    #[arg(long)]
    dagger_envs: Option<usize>,
    /// Override the preset's β of DAgger round 1 (the oracle's share of decisions).
    #[arg(long)]
    beta: Option<f64>,
    /// Override the preset's share of every minibatch drawn from the DAgger rounds' states.
    #[arg(long)]
    dagger_share: Option<f64>,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Override any entry of the run's config, e.g. `--set train.batch=128` or
    /// `--set policy.d_model=96` (the value is TOML; repeatable; applied after the flags).
    /// A resumed run accepts only `dagger.*` and `eval_episodes_per_scene`: what is done
    /// stays as it was.
    #[arg(long = "set", value_name = "PATH=VALUE")]
    overrides: Vec<String>,
    /// Start a new run from this checkpoint's weights and model config (a fresh optimiser
    /// and schedule): longer training of a finished run, or a run on other data.
    #[arg(long)]
    init: Option<PathBuf>,
    /// Also save the policy every N steps within a round, as
    /// OUT.pretrain/round-RRR.step-SSSSSS.safetensors (loadable by `eval`).
    #[arg(long, value_name = "N")]
    checkpoint_every: Option<usize>,
}

/// Everything a run is made of, kept in OUT.pretrain/state.json so `--resume` continues it.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct RunConfig {
    data: DatasetConfig,
    train: PretrainConfig,
    dagger: DaggerConfig,
    policy: PolicyConfig,
    /// Episodes per held-out train scene in the SR after each round (0: none).
    eval_episodes_per_scene: usize,
    /// The expert data, when given with `--data` rather than generated.
    expert_data: Option<PathBuf>,
    /// The checkpoint whose weights the run started from (`--init`).
    #[serde(default)]
    init: Option<PathBuf>,
    /// Steps between the within-round checkpoints (`--checkpoint-every`).
    #[serde(default)]
    checkpoint_every: Option<usize>,
}

#[derive(Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct RunState {
    config: RunConfig,
    /// Rounds finished (0 = the expert round), each with its checkpoint and data shard.
    rounds_done: usize,
}

fn preset(name: &str) -> Result<RunConfig> {
    let (data, train, dagger, eval) = match name {
        "quick" => (
            DatasetConfig {
                max_scenes: Some(12),
                episodes_per_scene: 4,
                ..DatasetConfig::default()
            },
            PretrainConfig {
                steps: 1500,
                batch: 16,
                ..PretrainConfig::default()
            },
            DaggerConfig::default(),
            0,
        ),
        "paper" => (
            DatasetConfig {
                episodes_per_scene: 130,
                hold_out_every: Some(8),
                ..DatasetConfig::default()
            },
            PretrainConfig {
                steps: 5000,
                ..PretrainConfig::default()
            },
            DaggerConfig {
                rounds: 3,
                steps_per_round: 1500,
                ..DaggerConfig::default()
            },
            4,
        ),
        other => bail!("unknown preset `{other}` (expected quick or paper)"),
    };
    Ok(RunConfig {
        data,
        train,
        dagger,
        policy: PolicyConfig::pretrain(),
        eval_episodes_per_scene: eval,
        expert_data: None,
        init: None,
        checkpoint_every: None,
    })
}

/// "commercial 43009 poses from 7 scenes (6144 each), home …": how the data weighs the
/// scene kinds.
fn poses_by_kind(counts: &[(SceneEntry, usize)]) -> String {
    let mut kinds: BTreeMap<String, (usize, usize)> = BTreeMap::new();
    for (entry, n) in counts {
        let k = kinds.entry(entry.kind.to_string()).or_default();
        k.0 += n;
        k.1 += 1;
    }
    kinds
        .iter()
        .map(|(kind, (poses, scenes))| {
            format!(
                "{kind} {poses} poses from {scenes} scenes ({} each)",
                poses / scenes
            )
        })
        .collect::<Vec<_>>()
        .join(", ")
}

/// The files of a run whose checkpoint is `out`.
struct RunFiles {
    out: PathBuf,
    work: PathBuf,
}

impl RunFiles {
    fn new(out: &Path) -> RunFiles {
        RunFiles {
            out: out.to_path_buf(),
            work: out.with_extension("pretrain"),
        }
    }
    fn state(&self) -> PathBuf {
        self.work.join("state.json")
    }
    fn expert_data(&self) -> PathBuf {
        self.out.with_extension("data.safetensors")
    }
    fn shard(&self, round: usize) -> PathBuf {
        self.work.join(format!("data-{round:03}.safetensors"))
    }
    fn checkpoint(&self, round: usize) -> PathBuf {
        self.work.join(format!("round-{round:03}.safetensors"))
    }
    fn step_checkpoint(&self, round: usize, step: usize) -> PathBuf {
        self.work
            .join(format!("round-{round:03}.step-{step:06}.safetensors"))
    }
    fn optimiser(&self, round: usize) -> PathBuf {
        self.work
            .join(format!("round-{round:03}.optim.safetensors"))
    }
    fn losses(&self) -> PathBuf {
        self.out.with_extension("loss.csv")
    }
    fn rounds(&self) -> PathBuf {
        self.out.with_extension("rounds.csv")
    }
}

const ROUNDS_HEADER: &str = "round,beta,samples_added,samples_total,rollout_episodes,\
rollout_sr,expert_share,in_contact_share,heldout_episodes,heldout_sr,steps_total,seconds";

/// The index of a column of OUT.rounds.csv (a name of [`ROUNDS_HEADER`]).
fn rounds_column(name: &str) -> usize {
    ROUNDS_HEADER
        .split(',')
        .position(|c| c == name)
        .expect("a column name of ROUNDS_HEADER")
}

pub fn run(args: PretrainArgs) -> Result<()> {
    let files = RunFiles::new(&args.out);
    let (mut config, rounds_done) = if args.resume {
        let path = files.state();
        let text = std::fs::read_to_string(&path).with_context(|| {
            format!(
                "nothing to resume for {}: cannot read {}",
                args.out.display(),
                path.display()
            )
        })?;
        let state: RunState = serde_json::from_str(&text)
            .with_context(|| format!("{} is not a pretraining state", path.display()))?;
        (state.config, Some(state.rounds_done))
    } else {
        let mut c = preset(&args.preset)?;
        c.data.seed = args.seed;
        c.train.seed = args.seed;
        c.policy.seed = args.seed;
        if let Some(n) = args.max_scenes {
            c.data.max_scenes = Some(n);
        }
        if let Some(n) = args.episodes_per_scene {
            c.data.episodes_per_scene = n;
        }
        if let Some(s) = args.steps {
            c.train.steps = s;
        }
        if let Some(b) = args.beta {
            c.dagger.beta = b;
        }
        c.expert_data = args.data.clone();
        if let Some(init) = &args.init {
            c.policy = read_model_config(init)
                .with_context(|| format!("--init {}", init.display()))?
                .1;
            c.init = Some(init.clone());
        }
        (c, None)
    };
    // How the rounds still to come run may change on resume; what is done stays as it was.
    if let Some(r) = args.dagger_rounds {
        config.dagger.rounds = r;
    }
    if let Some(s) = args.steps_per_round {
        config.dagger.steps_per_round = s;
    }
    if let Some(n) = args.dagger_envs {
        config.dagger.envs_per_scene = n;
    }
    if let Some(s) = args.dagger_share {
        config.dagger.share = s;
    }
    if let Some(n) = args.checkpoint_every {
        if n == 0 {
            bail!("--checkpoint-every needs at least 1 step");
        }
        config.checkpoint_every = Some(n);
    }
    if rounds_done.is_some() && args.init.is_some() {
        bail!("--init starts a new run; a resumed run continues from its own checkpoint");
    }
    for o in &args.overrides {
        let path = o.split_once('=').map_or(o.as_str(), |(p, _)| p).trim();
        if config.init.is_some() && path.starts_with("policy.") {
            bail!("--set `{o}`: with --init the model is the checkpoint's");
        }
        if rounds_done.is_some()
            && !(path.starts_with("dagger.") || path == "eval_episodes_per_scene")
        {
            bail!(
                "--set `{o}`: a resumed run keeps its data, model and schedule; only dagger.* and eval_episodes_per_scene may change"
            );
        }
        config = overrides::apply(&config, o)?;
    }
    config.policy.validate()?;
    config.data.validate()?;
    if config.train.batch == 0 || config.train.steps == 0 {
        bail!("pretraining needs train.batch and train.steps of at least 1");
    }
    if config.dagger.rounds > 0 {
        config.dagger.validate().map_err(anyhow::Error::msg)?;
    }
    std::fs::create_dir_all(&files.work)
        .with_context(|| format!("cannot create {}", files.work.display()))?;

    // The schedule spans every round's steps.
    let round0_steps = config.train.steps;
    let mut schedule = config.train.clone();
    schedule.steps = round0_steps + config.dagger.rounds * config.dagger.steps_per_round;

    // The expert data (round 0's shard) and, on resume, the rounds' shards.
    let mut data = match (&config.expert_data, rounds_done) {
        (Some(path), _) => dataset::load(path)?,
        (None, Some(_)) => dataset::load(&files.expert_data())?,
        (None, None) => {
            let each = match config.data.poses_per_scene {
                Some(n) => format!(
                    "{n} poses each, from at most {} episodes",
                    config.data.episodes_per_scene
                ),
                None => format!("{} episodes each", config.data.episodes_per_scene),
            };
            eprintln!(
                "generating imitation data from the oracle ({} train scenes, {each})…",
                config.data.data_scenes().len(),
            );
            let t = Instant::now();
            let progress = Progress::new("scenes");
            let (data, counts) =
                generate_counted(&config.data, &|done, total| progress.tell(done, total))?;
            dataset::save(&data, &files.expert_data())?;
            eprintln!(
                "wrote {} samples to {} ({:.0} s): {}",
                data.len(),
                files.expert_data().display(),
                t.elapsed().as_secs_f64(),
                poses_by_kind(&counts)
            );
            data
        }
    };
    let expert_samples = data.len();
    for r in 1..=rounds_done.unwrap_or(0) {
        data.extend(dataset::load(&files.shard(r))?)?;
    }

    let policy = Policy::new(config.policy.clone(), &candle_core::Device::Cpu)?;
    if let (Some(init), None) = (&config.init, rounds_done) {
        checkpoint::load_into(init, policy.varmap(), &[])
            .with_context(|| format!("--init {}", init.display()))?;
        eprintln!("starting from the weights of {}", init.display());
    }
    let mut trainer = Pretrainer::new(&policy, schedule.clone())?;
    let first = match rounds_done {
        Some(done) => {
            let ckpt = files.checkpoint(done);
            checkpoint::load_into(&ckpt, policy.varmap(), &[])
                .with_context(|| format!("cannot resume from {}", ckpt.display()))?;
            let optim = files.optimiser(done);
            let (meta, tensors) = checkpoint::load(&optim, &candle_core::Device::Cpu)
                .with_context(|| format!("cannot resume from {}", optim.display()))?;
            let number = |key: &str| -> Result<u64> {
                meta.extra
                    .get(key)
                    .and_then(|v| v.parse().ok())
                    .with_context(|| format!("{} has no {key}", optim.display()))
            };
            trainer.load_state(&tensors, number("adam_t")?, number("step")? as usize)?;
            eprintln!(
                "resuming after round {done} (step {}, {} samples)",
                trainer.steps_taken(),
                data.len()
            );
            done + 1
        }
        None => {
            write_file(&files.losses(), "step,denoise,score\n")?;
            write_file(&files.rounds(), &format!("{ROUNDS_HEADER}\n"))?;
            0
        }
    };
    if first > config.dagger.rounds {
        eprintln!("every round of this run is done");
    }
    eprintln!(
        "training {} parameters, {} steps in all; {} expert samples",
        policy.parameter_count(),
        schedule.steps,
        expert_samples
    );
    let start = Instant::now();
    let held_out = config.data.held_out_scenes();
    for round in first..=config.dagger.rounds {
        let beta = config.dagger.beta_at(round);
        let mut stats = RoundStats::default();
        let mut added = if round == 0 { data.len() } else { 0 };
        if round > 0 {
            let t = Instant::now();
            let current = load_policy(&files.checkpoint(round - 1))?;
            let progress = Progress::new("scenes");
            let (shard, s) = dagger::collect(
                &current,
                &config.data.data_scenes(),
                beta,
                &config.dagger,
                config.data.seed.wrapping_add(round as u64),
                &|done, total| progress.tell(done, total),
            )?;
            dataset::save(&shard, &files.shard(round))?;
            eprintln!(
                "round {round}: β {beta:.3}, {} samples ({} touching an obstacle) from {} episodes \
                 ({} reached the goal), {:.0} s",
                shard.len(),
                s.in_contact,
                s.episodes,
                s.successes,
                t.elapsed().as_secs_f64()
            );
            added = shard.len();
            data.extend(shard)?;
            stats = s;
        }
        let steps = if round == 0 {
            round0_steps
        } else {
            config.dagger.steps_per_round
        };
        let draw = Draw {
            from: expert_samples,
            share: config.dagger.share,
        };
        let segment = config.checkpoint_every.unwrap_or(steps);
        let losses = train_round(
            &mut trainer,
            &data,
            draw,
            (steps, segment),
            &schedule,
            round,
            start,
            |trainer| {
                policy.sync_ft_from_base()?;
                let step = trainer.steps_taken();
                let path = files.step_checkpoint(round, step);
                save_policy(&path, round, &policy, trainer, &config, data.len())?;
                eprintln!("round {round}: saved {}", path.display());
                Ok(())
            },
        )?;
        append_losses(&files.losses(), trainer.steps_taken() - steps, &losses)?;
        policy.sync_ft_from_base()?;
        save_round(&files, round, &policy, &trainer, &config, data.len())?;
        let heldout = if config.eval_episodes_per_scene > 0 && !held_out.is_empty() {
            let t = Instant::now();
            let planner =
                PolicyPlanner::new(load_policy(&files.checkpoint(round))?, EVAL_CANDIDATES, 0);
            let progress = Progress::new("held-out scenes");
            let report = evaluate_on(
                &planner,
                &held_out,
                &EvalConfig {
                    robots: vec![RobotId::Dingo],
                    episodes_per_scene: config.eval_episodes_per_scene,
                    ..EvalConfig::default()
                },
                &|done, total| progress.tell(done, total),
            )?;
            eprintln!(
                "round {round}: SR {:.1} % ({} of {}) on the {} held-out train scenes, {:.0} s",
                100.0 * report.overall.sr,
                report.overall.successes,
                report.overall.episodes,
                held_out.len(),
                t.elapsed().as_secs_f64()
            );
            Some(report.overall)
        } else {
            None
        };
        let decisions = (stats.expert_decisions + stats.policy_decisions).max(1) as f64;
        let row = format!(
            "{round},{beta},{added},{},{},{},{},{},{},{},{},{:.0}\n",
            data.len(),
            stats.episodes,
            stats.successes as f64 / stats.episodes.max(1) as f64,
            stats.expert_decisions as f64 / decisions,
            stats.in_contact as f64 / stats.samples.max(1) as f64,
            heldout.as_ref().map_or(0, |r| r.episodes),
            heldout.as_ref().map_or(f64::NAN, |r| r.sr),
            trainer.steps_taken(),
            start.elapsed().as_secs_f64()
        );
        append(&files.rounds(), &row)?;
        let state = RunState {
            config: config.clone(),
            rounds_done: round,
        };
        write_file(&files.state(), &serde_json::to_string_pretty(&state)?)?;
    }

    let last = config.dagger.rounds.max(first.saturating_sub(1));
    std::fs::copy(files.checkpoint(last), &files.out)
        .with_context(|| format!("cannot write {}", files.out.display()))?;
    write_plots(&files)?;
    println!(
        "wrote {} (round {last}, {} samples, {} steps), {:.0} s",
        files.out.display(),
        data.len(),
        trainer.steps_taken(),
        start.elapsed().as_secs_f64()
    );
    Ok(())
}

/// One round's `steps` on `data` with progress output, in segments of `segment` steps
/// (`steps` itself: one segment) with `at_segment` called between them; `schedule` is the
/// whole run's.
#[allow(clippy::too_many_arguments)]
fn train_round(
    trainer: &mut Pretrainer<'_>,
    data: &Dataset,
    draw: Draw,
    (steps, segment): (usize, usize),
    schedule: &PretrainConfig,
    round: usize,
    start: Instant,
    mut at_segment: impl FnMut(&Pretrainer<'_>) -> Result<()>,
) -> Result<Vec<StepLoss>> {
    let seed = schedule
        .seed
        .wrapping_mul(1_000_003)
        .wrapping_add(round as u64);
    let bar = ProgressBar::new(steps as u64).with_style(ProgressStyle::with_template(
        "{bar:30} {pos}/{len} steps  {msg}  [{elapsed_precise} < {eta_precise}]",
    )?);
    // Without a terminal the bar is hidden: print a line every 5 % for logs instead.
    let every = (steps / 20).max(1);
    let offset = trainer.steps_taken();
    let total = schedule.steps;
    let mut losses = Vec::with_capacity(steps);
    let mut done_before = 0;
    while done_before < steps {
        let len = segment.min(steps - done_before);
        // Each segment draws from its own stream; one segment keeps the round's seed.
        let segment_seed = seed.wrapping_add((done_before as u64).wrapping_mul(0x9E37_79B9));
        losses.extend(trainer.train(data, draw, len, segment_seed, |step, loss| {
            let done = step + 1 - offset;
            bar.set_position(done as u64);
            if bar.is_hidden() && (done.is_multiple_of(every) || done == steps) {
                eprintln!(
                    "round {round} step {:>6}/{total}  denoise {:.4}  score {:.4}  lr {:.2e}  {:.0} s",
                    step + 1,
                    loss.denoise,
                    loss.score,
                    schedule.lr_at(step),
                    start.elapsed().as_secs_f64()
                );
            }
            if step % 10 == 0 {
                bar.set_message(format!(
                    "round {round}  denoise {:.4}  score {:.4}  lr {:.2e}",
                    loss.denoise,
                    loss.score,
                    schedule.lr_at(step)
                ));
            }
        })?);
        done_before += len;
        if done_before < steps {
            at_segment(trainer)?;
        }
    }
    bar.finish_and_clear();
    Ok(losses)
}

fn append(path: &Path, text: &str) -> Result<()> {
    use std::io::Write;
    let mut f = std::fs::OpenOptions::new()
        .append(true)
        .create(true)
        .open(path)
        .with_context(|| format!("cannot write {}", path.display()))?;
    f.write_all(text.as_bytes())
        .with_context(|| format!("cannot write {}", path.display()))
}

fn append_losses(path: &Path, first_step: usize, losses: &[StepLoss]) -> Result<()> {
    let mut csv = String::new();
    for (i, l) in losses.iter().enumerate() {
        csv.push_str(&format!("{},{},{}\n", first_step + i, l.denoise, l.score));
    }
    append(path, &csv)
}

/// The policy after `round` (loadable by `eval`) and the optimiser state `--resume` needs.
fn save_round(
    files: &RunFiles,
    round: usize,
    policy: &Policy,
    trainer: &Pretrainer<'_>,
    config: &RunConfig,
    samples: usize,
) -> Result<()> {
    save_policy(
        &files.checkpoint(round),
        round,
        policy,
        trainer,
        config,
        samples,
    )?;
    let model_config = serde_json::to_string(&config.policy)?;
    let (tensors, t, step) = trainer.state();
    let extra = BTreeMap::from([
        ("adam_t".to_string(), t.to_string()),
        ("step".to_string(), step.to_string()),
    ]);
    let path = files.optimiser(round);
    checkpoint::save(&path, &tensors, &model_config, &extra)
        .with_context(|| format!("cannot save {}", path.display()))?;
    Ok(())
}

/// The policy with the run's provenance in its header.
fn save_policy(
    path: &Path,
    round: usize,
    policy: &Policy,
    trainer: &Pretrainer<'_>,
    config: &RunConfig,
    samples: usize,
) -> Result<()> {
    let extra = BTreeMap::from([
        (
            "pretrain_steps".to_string(),
            trainer.steps_taken().to_string(),
        ),
        ("pretrain_samples".to_string(), samples.to_string()),
        ("pretrain_round".to_string(), round.to_string()),
        (
            "pretrain_init".to_string(),
            config
                .init
                .as_ref()
                .map_or(String::new(), |p| p.display().to_string()),
        ),
        (
            "pretrain_config".to_string(),
            serde_json::to_string(&config.train)?,
        ),
        (
            "dataset_config".to_string(),
            serde_json::to_string(&config.data)?,
        ),
        (
            "dagger_config".to_string(),
            serde_json::to_string(&config.dagger)?,
        ),
    ]);
    let model_config = serde_json::to_string(&config.policy)?;
    checkpoint::save_varmap(path, policy.varmap(), &model_config, &extra)
        .with_context(|| format!("cannot save {}", path.display()))?;
    Ok(())
}

/// OUT.loss.png (denoising blue, score orange) and OUT.rounds.png (held-out SR blue, rollout
/// SR orange, per round), from the CSVs so a resumed run plots its whole history.
fn write_plots(files: &RunFiles) -> Result<()> {
    let read = |path: &Path| -> Result<Vec<Vec<f32>>> {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("cannot read {}", path.display()))?;
        Ok(text
            .lines()
            .skip(1)
            .map(|l| {
                l.split(',')
                    .map(|v| v.parse().unwrap_or(f32::NAN))
                    .collect()
            })
            .collect())
    };
    let col = |rows: &[Vec<f32>], i: usize| -> Vec<f32> {
        rows.iter()
            .map(|r| r.get(i).copied().unwrap_or(f32::NAN))
            .collect()
    };
    let losses = read(&files.losses())?;
    plot::write_loss_png(
        &files.out.with_extension("loss.png"),
        &[
            Series {
                values: &col(&losses, 1),
                color: [31, 119, 180],
            },
            Series {
                values: &col(&losses, 2),
                color: [255, 127, 14],
            },
        ],
    )?;
    let rounds = read(&files.rounds())?;
    plot::write_curves_png(
        &files.out.with_extension("rounds.png"),
        &[
            Series {
                values: &col(&rounds, rounds_column("heldout_sr")),
                color: [31, 119, 180],
            },
            Series {
                values: &col(&rounds, rounds_column("rollout_sr")),
                color: [255, 127, 14],
            },
        ],
        plot::Axis::Linear,
    )?;
    Ok(())
}
