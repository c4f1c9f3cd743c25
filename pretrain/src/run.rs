//! The round loop: the expert data (round 0), then per DAgger round the current policy's
//! closed-loop rollouts relabelled by the oracle (docs/METHOD.md, "DAgger"), training over
//! the union, a checkpoint and a row of `OUT.rounds.csv` after every round.

use std::collections::BTreeMap;
use std::path::Path;
use std::time::Instant;

use xnavdp_deploy::dagger::{self, RoundStats};
use xnavdp_deploy::eval::{EVAL_CANDIDATES, EvalConfig, evaluate_on};
use xnavdp_deploy::policy_planner::PolicyPlanner;
use xnavdp_env::dataset::generate_counted;
use xnavdp_learner::pretrain::{Draw, PretrainConfig, Pretrainer, StepLoss};
use xnavdp_policy::checkpoint;
use xnavdp_policy::dataset::{self, Dataset};
use xnavdp_policy::load::load_policy;
use xnavdp_policy::model::Policy;
use xnavdp_scenes::RobotId;
use xnavdp_scenes::files::{FileError, append_file, write_file};
use xnavdp_scenes::split::SceneEntry;

use crate::config::{RunConfig, RunState};
use crate::error::RunError;
use crate::files::{ROUNDS_HEADER, RunFiles};

/// How a run shows what it does.
pub trait Report {
    /// A progress callback for a batch of jobs of `what` ("scenes"), called with `done` of
    /// `total` from any thread.
    fn jobs(&self, what: &str) -> Box<dyn Fn(usize, usize) + Sync + '_>;
    /// After every optimiser step.
    fn step(&self, step: &Step);
}

/// One optimiser step of a round.
pub struct Step {
    pub round: usize,
    /// Steps done in this round, of `steps`.
    pub done: usize,
    pub steps: usize,
    /// The step's index in the whole run, of `total`.
    pub step: usize,
    pub total: usize,
    pub loss: StepLoss,
    pub lr: f64,
    /// Since the run (this launch) started.
    pub seconds: f64,
}

/// A finished run: its checkpoint is the last round's.
pub struct Summary {
    pub round: usize,
    pub samples: usize,
    pub steps: usize,
    pub seconds: f64,
}

/// Runs (or, with `rounds_done`, continues) the run of `files` with `config` until its
/// last round, and copies that round's checkpoint to `files.out`.
pub fn run(
    files: &RunFiles,
    config: &RunConfig,
    rounds_done: Option<usize>,
    report: &dyn Report,
) -> Result<Summary, RunError> {
    config.validate()?;
    std::fs::create_dir_all(&files.work).map_err(FileError::on("create", &files.work))?;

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
            let progress = report.jobs("scenes");
            let (data, counts) = generate_counted(&config.data, &*progress)?;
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
            .map_err(RunError::checkpoint("--init", init))?;
        eprintln!("starting from the weights of {}", init.display());
    }
    let mut trainer = Pretrainer::new(&policy, schedule.clone())?;
    let first = match rounds_done {
        Some(done) => {
            let ckpt = files.checkpoint(done);
            checkpoint::load_into(&ckpt, policy.varmap(), &[])
                .map_err(RunError::checkpoint("cannot resume from", &ckpt))?;
            let optim = files.optimiser(done);
            let (meta, tensors) = checkpoint::load(&optim, &candle_core::Device::Cpu)
                .map_err(RunError::checkpoint("cannot resume from", &optim))?;
            let number = |key: &'static str| -> Result<u64, RunError> {
                meta.extra
                    .get(key)
                    .and_then(|v| v.parse().ok())
                    .ok_or_else(|| RunError::MissingMeta {
                        path: optim.clone(),
                        key,
                    })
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
            let progress = report.jobs("scenes");
            let (shard, s) = dagger::collect(
                &current,
                &config.data.data_scenes(),
                beta,
                &config.dagger,
                config.data.seed.wrapping_add(round as u64),
                &*progress,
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
            (start, report),
            |trainer| {
                policy.sync_ft_from_base()?;
                let step = trainer.steps_taken();
                let path = files.step_checkpoint(round, step);
                save_policy(&path, round, &policy, trainer, config, data.len())?;
                eprintln!("round {round}: saved {}", path.display());
                Ok(())
            },
        )?;
        append_losses(&files.losses(), trainer.steps_taken() - steps, &losses)?;
        policy.sync_ft_from_base()?;
        save_round(files, round, &policy, &trainer, config, data.len())?;
        let heldout = if config.eval_episodes_per_scene > 0 && !held_out.is_empty() {
            let t = Instant::now();
            let planner =
                PolicyPlanner::new(load_policy(&files.checkpoint(round))?, EVAL_CANDIDATES, 0);
            let progress = report.jobs("held-out scenes");
            let report = evaluate_on(
                &planner,
                &held_out,
                &EvalConfig {
                    robots: vec![RobotId::Dingo],
                    episodes_per_scene: config.eval_episodes_per_scene,
                    ..EvalConfig::default()
                },
                &*progress,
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
        append_file(&files.rounds(), &row)?;
        let state = RunState {
            config: config.clone(),
            rounds_done: round,
        };
        state.write(files)?;
    }

    let last = config.dagger.rounds.max(first.saturating_sub(1));
    std::fs::copy(files.checkpoint(last), &files.out)
        .map_err(FileError::on("write", &files.out))?;
    Ok(Summary {
        round: last,
        samples: data.len(),
        steps: trainer.steps_taken(),
        seconds: start.elapsed().as_secs_f64(),
    })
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
    (start, report): (Instant, &dyn Report),
    mut at_segment: impl FnMut(&Pretrainer<'_>) -> Result<(), RunError>,
) -> Result<Vec<StepLoss>, RunError> {
    let seed = schedule
        .seed
        .wrapping_mul(1_000_003)
        .wrapping_add(round as u64);
    let offset = trainer.steps_taken();
    let total = schedule.steps;
    let mut losses = Vec::with_capacity(steps);
    let mut done_before = 0;
    while done_before < steps {
        let len = segment.min(steps - done_before);
        // Each segment draws from its own stream; one segment keeps the round's seed.
        let segment_seed = seed.wrapping_add((done_before as u64).wrapping_mul(0x9E37_79B9));
        losses.extend(trainer.train(data, draw, len, segment_seed, |step, loss| {
            report.step(&Step {
                round,
                done: step + 1 - offset,
                steps,
                step,
                total,
                loss,
                lr: schedule.lr_at(step),
                seconds: start.elapsed().as_secs_f64(),
            });
        })?);
        done_before += len;
        if done_before < steps {
            at_segment(trainer)?;
        }
    }
    Ok(losses)
}

fn append_losses(path: &Path, first_step: usize, losses: &[StepLoss]) -> Result<(), RunError> {
    let mut csv = String::new();
    for (i, l) in losses.iter().enumerate() {
        csv.push_str(&format!("{},{},{}\n", first_step + i, l.denoise, l.score));
    }
    Ok(append_file(path, &csv)?)
}

/// The policy after `round` (loadable by `eval`) and the optimiser state `--resume` needs.
fn save_round(
    files: &RunFiles,
    round: usize,
    policy: &Policy,
    trainer: &Pretrainer<'_>,
    config: &RunConfig,
    samples: usize,
) -> Result<(), RunError> {
    save_policy(
        &files.checkpoint(round),
        round,
        policy,
        trainer,
        config,
        samples,
    )?;
    let model_config = json(&config.policy)?;
    let (tensors, t, step) = trainer.state();
    let extra = BTreeMap::from([
        ("adam_t".to_string(), t.to_string()),
        ("step".to_string(), step.to_string()),
    ]);
    let path = files.optimiser(round);
    checkpoint::save(&path, &tensors, &model_config, &extra)
        .map_err(RunError::checkpoint("cannot save", &path))?;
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
) -> Result<(), RunError> {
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
        ("pretrain_config".to_string(), json(&config.train)?),
        ("dataset_config".to_string(), json(&config.data)?),
        ("dagger_config".to_string(), json(&config.dagger)?),
    ]);
    checkpoint::save_varmap(path, policy.varmap(), &json(&config.policy)?, &extra)
        .map_err(RunError::checkpoint("cannot save", path))?;
    Ok(())
}

fn json<T: serde::Serialize>(value: &T) -> Result<String, RunError> {
    serde_json::to_string(value).map_err(|e| RunError::Encode("config", e.into()))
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
