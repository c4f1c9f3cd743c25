//! `xnavdp pretrain`: imitation pretraining from the A* oracle (nominal robot only), then
//! optional DAgger rounds (docs/METHOD.md, "DAgger"), resumable from its last resume point
//! (every round's end, every `--checkpoint-every` steps, at least every
//! `resume_every_s` seconds). The run
//! is `xnavdp_pretrain`; this file is its arguments and its progress output.

use std::path::PathBuf;
use std::sync::Mutex;

use anyhow::Result;
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};
use xnavdp_pretrain::{Flags, Report, RunFiles, Step};

use crate::progress::Progress;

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
    /// Continue the run of `--out` where it stopped (its last resume point: a round's end,
    /// a `--checkpoint-every` checkpoint, or the last of the saves every `resume_every_s`
    /// seconds), with its own config, weights, optimiser state, data and minibatch stream,
    /// to the same result as a run that never stopped (`--dagger-rounds` may raise the
    /// round count).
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
    /// A resumed run accepts only `dagger.*`, `eval_episodes_per_scene` and
    /// `resume_every_s`: what is done stays as it was.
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

pub fn run(args: PretrainArgs) -> Result<()> {
    let files = RunFiles::new(&args.out);
    let flags = Flags {
        preset: args.preset,
        seed: args.seed,
        data: args.data,
        init: args.init,
        steps: args.steps,
        max_scenes: args.max_scenes,
        episodes_per_scene: args.episodes_per_scene,
        beta: args.beta,
        checkpoint_every: args.checkpoint_every,
        dagger_rounds: args.dagger_rounds,
        steps_per_round: args.steps_per_round,
        dagger_envs: args.dagger_envs,
        dagger_share: args.dagger_share,
        overrides: args.overrides,
    };
    let state = flags.state(&files, args.resume)?;
    let report = Terminal::default();
    let done = xnavdp_pretrain::run(&files, &state, &report)?;
    xnavdp_pretrain::curves::write_plots(&files)?;
    println!(
        "wrote {} (round {}, {} samples, {} steps), {:.0} s",
        files.out.display(),
        done.round,
        done.samples,
        done.steps,
        done.seconds
    );
    Ok(())
}

/// Progress on stderr: a bar per batch of jobs and per round's training on a terminal, a
/// line every 5 % in a log.
#[derive(Default)]
struct Terminal {
    bar: Mutex<Option<ProgressBar>>,
}

impl Report for Terminal {
    fn jobs(&self, what: &str) -> Box<dyn Fn(usize, usize) + Sync + '_> {
        let progress = Progress::new(what);
        Box::new(move |done, total| progress.tell(done, total))
    }

    fn step(&self, s: &Step) {
        let mut guard = self.bar.lock().unwrap_or_else(|e| e.into_inner());
        let bar = guard.get_or_insert_with(|| {
            ProgressBar::new(s.steps as u64).with_style(
                ProgressStyle::with_template(
                    "{bar:30} {pos}/{len} steps  {msg}  [{elapsed_precise} < {eta_precise}]",
                )
                .expect("the template is valid"),
            )
        });
        bar.set_position(s.done as u64);
        let every = (s.steps / 20).max(1);
        if bar.is_hidden() && (s.done.is_multiple_of(every) || s.done == s.steps) {
            eprintln!(
                "round {} step {:>6}/{}  denoise {:.4}  score {:.4}  lr {:.2e}  {:.0} s",
                s.round,
                s.step + 1,
                s.total,
                s.loss.denoise,
                s.loss.score,
                s.lr,
                s.seconds
            );
        }
        if s.step.is_multiple_of(10) {
            bar.set_message(format!(
                "round {}  denoise {:.4}  score {:.4}  lr {:.2e}",
                s.round, s.loss.denoise, s.loss.score, s.lr
            ));
        }
        if s.done == s.steps {
            bar.finish_and_clear();
            *guard = None;
        }
    }
}
