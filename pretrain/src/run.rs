//! The round loop: the expert data (round 0), then per DAgger round the current policy's
//! closed-loop rollouts relabelled by the oracle (docs/METHOD.md, "DAgger"), training over
//! the union, a checkpoint and a row of `OUT.rounds.csv` after every round.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::{Duration, Instant};

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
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

use crate::config::{Partial, RunConfig, RunState};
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

/// Runs the run of `files` from `state` (a new run: [`RunState::new`]; a resumed one: where
/// it stopped) until its last round, and copies that round's checkpoint to `files.out`.
pub fn run(files: &RunFiles, state: &RunState, report: &dyn Report) -> Result<Summary, RunError> {
    let config = &state.config;
    config.validate()?;
    std::fs::create_dir_all(&files.work).map_err(FileError::on("create", &files.work))?;

    // The schedule spans every round's steps.
    let round0_steps = config.train.steps;
    let mut schedule = config.train.clone();
    schedule.steps = round0_steps + config.dagger.rounds * config.dagger.steps_per_round;

    // The expert data (round 0's shard) and, on resume, the finished rounds' shards.
    let mut data = match (&config.expert_data, state.is_fresh()) {
        (Some(path), _) => dataset::load(path)?,
        (None, false) => dataset::load(&files.expert_data())?,
        (None, true) => {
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
    for r in 1..=state.rounds_done.unwrap_or(0) {
        data.extend(dataset::load(&files.shard(r))?)?;
    }

    let policy = Policy::new(config.policy.clone(), &candle_core::Device::Cpu)?;
    let mut trainer = Pretrainer::new(&policy, schedule.clone())?;
    let first = state.next_round();
    match (&state.partial, state.rounds_done) {
        (Some(p), _) => {
            let (ckpt, optim) = files.resume_point(p.step);
            restore(&mut trainer, &policy, &ckpt, &optim)?;
            eprintln!(
                "resuming round {first} at its step {} (step {} of the run)",
                p.steps,
                trainer.steps_taken()
            );
        }
        (None, Some(done)) => {
            restore(
                &mut trainer,
                &policy,
                &files.checkpoint(done),
                &files.optimiser(done),
            )?;
            eprintln!(
                "resuming after round {done} (step {}, {} samples)",
                trainer.steps_taken(),
                data.len()
            );
        }
        (None, None) => {
            if let Some(init) = &config.init {
                checkpoint::load_into(init, policy.varmap(), &[])
                    .map_err(RunError::checkpoint("--init", init))?;
                eprintln!("starting from the weights of {}", init.display());
            }
            write_file(&files.losses(), "step,denoise,score\n")?;
            write_file(&files.rounds(), &format!("{ROUNDS_HEADER}\n"))?;
        }
    }
    if !state.is_fresh() {
        // Losses a stopped run wrote after its last resume point come again.
        keep_losses_before(&files.losses(), trainer.steps_taken())?;
    }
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
    let mut last_point = state.partial.as_ref().map(|p| p.step);
    for round in first..=config.dagger.rounds {
        let resumed = state.partial.as_ref().filter(|_| round == first);
        let beta = config.dagger.beta_at(round);
        let mut stats = RoundStats::default();
        let mut added = if round == 0 { data.len() } else { 0 };
        if round > 0 {
            let shard = match resumed {
                Some(p) => {
                    stats = p.stats.clone();
                    dataset::load(&files.shard(round))?
                }
                None => {
                    let t = Instant::now();
                    let current = Arc::new(load_policy(&files.checkpoint(round - 1))?);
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
                        "round {round}: β {beta:.3}, {} samples ({} touching an obstacle) from \
                         {} episodes ({} reached the goal), {:.0} s",
                        shard.len(),
                        s.in_contact,
                        s.episodes,
                        s.successes,
                        t.elapsed().as_secs_f64()
                    );
                    stats = s;
                    shard
                }
            };
            added = shard.len();
            data.extend(shard)?;
        }
        let steps = if round == 0 {
            round0_steps
        } else {
            config.dagger.steps_per_round
        };
        let plan = RoundPlan {
            steps,
            segment: config.checkpoint_every.unwrap_or(steps),
            done: resumed.map_or(0, |p| p.steps),
            position: resumed.map_or(0, |p| p.stream_position),
            save_every: Duration::from_secs_f64(config.resume_every_s),
        };
        let draw = Draw {
            from: expert_samples,
            share: config.dagger.share,
        };
        train_round(
            &mut trainer,
            &data,
            draw,
            &plan,
            &schedule,
            round,
            (start, report),
            |trainer, pause| {
                append_losses(&files.losses(), trainer.steps_taken(), pause.losses())?;
                let Pause::Point {
                    done,
                    position,
                    segment_end,
                    ..
                } = pause
                else {
                    return Ok(());
                };
                policy.sync_ft_from_base()?;
                let step = trainer.steps_taken();
                if segment_end {
                    let path = files.step_checkpoint(round, step);
                    save_policy(&path, round, &policy, trainer, config, data.len())?;
                    eprintln!("round {round}: saved {}", path.display());
                }
                let point = files.resume_point(step);
                save_with_optimiser(&point, round, &policy, trainer, config, data.len())?;
                let partial = Partial {
                    steps: done,
                    step,
                    stream_position: position,
                    stats: stats.clone(),
                };
                RunState {
                    config: config.clone(),
                    rounds_done: round.checked_sub(1),
                    partial: Some(partial),
                }
                .write(files)?;
                if let Some(old) = last_point.replace(step).filter(|&old| old != step) {
                    remove_resume_point(files, old)?;
                }
                Ok(())
            },
        )?;
        policy.sync_ft_from_base()?;
        save_with_optimiser(
            &(files.checkpoint(round), files.optimiser(round)),
            round,
            &policy,
            &trainer,
            config,
            data.len(),
        )?;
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
        RunState {
            config: config.clone(),
            rounds_done: Some(round),
            partial: None,
        }
        .write(files)?;
        if let Some(old) = last_point.take() {
            remove_resume_point(files, old)?;
        }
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

/// Steps per call of the trainer: how often a round looks at the clock for a resume point.
const STEPS_PER_CALL: usize = 25;

/// How a round trains: `steps` in segments of `segment` steps, each drawing from its own
/// minibatch stream, from step `done` and `position` words into the stream of the segment
/// that holds it (a resumed round), with a resume point at every segment's end and at
/// least every `save_every` between.
struct RoundPlan {
    steps: usize,
    segment: usize,
    done: usize,
    position: u128,
    save_every: Duration,
}

/// Where `train_round` stops between steps, with the losses since the last stop.
enum Pause<'a> {
    /// A resume point after `done` steps of the round, `position` words into the stream of
    /// the segment holding the next step; at a segment's end also a step checkpoint.
    Point {
        done: usize,
        position: u128,
        segment_end: bool,
        losses: &'a [StepLoss],
    },
    /// The round's last step.
    End { losses: &'a [StepLoss] },
}

impl Pause<'_> {
    fn losses(&self) -> &[StepLoss] {
        match self {
            Pause::Point { losses, .. } | Pause::End { losses } => losses,
        }
    }
}

/// One round's steps on `data` as `plan` says, with progress output and `pause` called at
/// every resume point and after the last step; `schedule` is the whole run's. Resumed
/// anywhere, the round takes the same steps on the same minibatches as in one go.
#[allow(clippy::too_many_arguments)]
fn train_round(
    trainer: &mut Pretrainer<'_>,
    data: &Dataset,
    draw: Draw,
    plan: &RoundPlan,
    schedule: &PretrainConfig,
    round: usize,
    (start, report): (Instant, &dyn Report),
    mut pause: impl FnMut(&Pretrainer<'_>, Pause<'_>) -> Result<(), RunError>,
) -> Result<(), RunError> {
    let seed = schedule
        .seed
        .wrapping_mul(1_000_003)
        .wrapping_add(round as u64);
    let offset = trainer.steps_taken() - plan.done;
    let total = schedule.steps;
    let mut losses = Vec::new();
    let mut saved = Instant::now();
    let mut done = plan.done;
    while done < plan.steps {
        let segment_start = done - done % plan.segment;
        let segment_end = (segment_start + plan.segment).min(plan.steps);
        // Each segment draws from its own stream; one segment keeps the round's seed.
        let mut rng = ChaCha8Rng::seed_from_u64(
            seed.wrapping_add((segment_start as u64).wrapping_mul(0x9E37_79B9)),
        );
        if done == plan.done {
            rng.set_word_pos(plan.position);
        }
        while done < segment_end {
            let n = STEPS_PER_CALL.min(segment_end - done);
            losses.extend(trainer.train(data, draw, n, &mut rng, |step, loss| {
                report.step(&Step {
                    round,
                    done: step + 1 - offset,
                    steps: plan.steps,
                    step,
                    total,
                    loss,
                    lr: schedule.lr_at(step),
                    seconds: start.elapsed().as_secs_f64(),
                });
            })?);
            done += n;
            let segment_end_reached = done == segment_end;
            if done < plan.steps && (segment_end_reached || saved.elapsed() >= plan.save_every) {
                pause(
                    trainer,
                    Pause::Point {
                        done,
                        // The next step opens a new segment's stream.
                        position: if segment_end_reached {
                            0
                        } else {
                            rng.get_word_pos()
                        },
                        segment_end: segment_end_reached,
                        losses: &losses,
                    },
                )?;
                losses.clear();
                saved = Instant::now();
            }
        }
    }
    pause(trainer, Pause::End { losses: &losses })
}

/// Appends the losses of the steps before `steps_taken`.
fn append_losses(path: &Path, steps_taken: usize, losses: &[StepLoss]) -> Result<(), RunError> {
    let first_step = steps_taken - losses.len();
    let mut csv = String::new();
    for (i, l) in losses.iter().enumerate() {
        csv.push_str(&format!("{},{},{}\n", first_step + i, l.denoise, l.score));
    }
    Ok(append_file(path, &csv)?)
}

/// Keeps the header and the losses of the steps before `steps` in the loss CSV at `path`.
fn keep_losses_before(path: &Path, steps: usize) -> Result<(), RunError> {
    let text = std::fs::read_to_string(path).map_err(FileError::on("read", path))?;
    let kept: String = text
        .lines()
        .enumerate()
        .filter(|(i, line)| {
            *i == 0
                || line
                    .split(',')
                    .next()
                    .and_then(|s| s.parse::<usize>().ok())
                    .is_some_and(|s| s < steps)
        })
        .map(|(_, line)| format!("{line}\n"))
        .collect();
    Ok(write_file(path, &kept)?)
}

/// Loads a policy and its optimiser state saved by [`save_with_optimiser`].
fn restore(
    trainer: &mut Pretrainer<'_>,
    policy: &Policy,
    ckpt: &Path,
    optim: &Path,
) -> Result<(), RunError> {
    checkpoint::load_into(ckpt, policy.varmap(), &[])
        .map_err(RunError::checkpoint("cannot resume from", ckpt))?;
    let (meta, tensors) = checkpoint::load(optim, &candle_core::Device::Cpu)
        .map_err(RunError::checkpoint("cannot resume from", optim))?;
    let number = |key: &'static str| -> Result<u64, RunError> {
        meta.extra
            .get(key)
            .and_then(|v| v.parse().ok())
            .ok_or_else(|| RunError::MissingMeta {
                path: optim.to_path_buf(),
                key,
            })
    };
    trainer.load_state(&tensors, number("adam_t")?, number("step")? as usize)?;
    Ok(())
}

/// Removes the resume point after `step` steps (already gone is fine).
fn remove_resume_point(files: &RunFiles, step: usize) -> Result<(), RunError> {
    let (ckpt, optim) = files.resume_point(step);
    for path in [ckpt, optim] {
        match std::fs::remove_file(&path) {
            Err(e) if e.kind() != std::io::ErrorKind::NotFound => {
                return Err(FileError::on("remove", &path)(e).into());
            }
            _ => {}
        }
    }
    Ok(())
}

/// The policy after `round` (loadable by `eval`) at `paths.0` and the optimiser state
/// `--resume` needs at `paths.1`.
fn save_with_optimiser(
    paths: &(PathBuf, PathBuf),
    round: usize,
    policy: &Policy,
    trainer: &Pretrainer<'_>,
    config: &RunConfig,
    samples: usize,
) -> Result<(), RunError> {
    save_policy(&paths.0, round, policy, trainer, config, samples)?;
    let model_config = json(&config.policy)?;
    let (tensors, t, step) = trainer.state();
    let extra = BTreeMap::from([
        ("adam_t".to_string(), t.to_string()),
        ("step".to_string(), step.to_string()),
    ]);
    checkpoint::save(&paths.1, &tensors, &model_config, &extra)
        .map_err(RunError::checkpoint("cannot save", &paths.1))?;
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
