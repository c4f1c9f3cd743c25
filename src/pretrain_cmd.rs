//! `xnavdp pretrain`: imitation pretraining from the A* oracle (nominal robot only), then
//! optional DAgger rounds (docs/METHOD.md, "DAgger"), resumable from its last resume point
//! (every round's end, every `--checkpoint-every` steps, at least every
//! `resume_every_s` seconds). The run
//! is `xnavdp_pretrain`; this file is its arguments and its progress output.

use std::path::PathBuf;
use std::sync::Mutex;

use anyhow::{Context, Result, bail};
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};
use xnavdp_policy::config::apply_override;
use xnavdp_policy::load::read_model_config;
use xnavdp_pretrain::{Report, RunConfig, RunFiles, RunState, Step};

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
    let mut state = if args.resume {
        let state = RunState::read(&files)?;
        if args
            .checkpoint_every
            .is_some_and(|n| Some(n) != state.config.checkpoint_every)
        {
            bail!(
                "--checkpoint-every: a resumed run keeps its segments ({:?}), which its minibatches depend on",
                state.config.checkpoint_every
            );
        }
        state
    } else {
        let mut c = RunConfig::preset(&args.preset)?;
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
        if let Some(n) = args.checkpoint_every {
            c.checkpoint_every = Some(n);
        }
        RunState::new(c)
    };
    let resumed = args.resume;
    let config = &mut state.config;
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
    if resumed && args.init.is_some() {
        bail!("--init starts a new run; a resumed run continues from its own checkpoint");
    }
    for o in &args.overrides {
        let path = o.split_once('=').map_or(o.as_str(), |(p, _)| p).trim();
        if config.init.is_some() && path.starts_with("policy.") {
            bail!("--set `{o}`: with --init the model is the checkpoint's");
        }
        if resumed
            && !(path.starts_with("dagger.")
                || path == "eval_episodes_per_scene"
                || path == "resume_every_s")
        {
            bail!(
                "--set `{o}`: a resumed run keeps its data, model and schedule; only dagger.*, eval_episodes_per_scene and resume_every_s may change"
            );
        }
        *config = apply_override(config, o)?;
    }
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
