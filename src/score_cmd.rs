//! `xnavdp fit-score`: the filtering score of a pretrained base refitted on its own samples
//! ([`xnavdp_pretrain::score_fit`]); this file is its arguments and its progress output.

use std::path::PathBuf;

use anyhow::Result;
use clap::Args;
use xnavdp_fleet::SHIPPED_CHECKPOINT;
use xnavdp_policy::config::apply_override;
use xnavdp_pretrain::score_fit::{self, ScoreFitRun, ScoreRunConfig};

use crate::progress::Progress;

#[derive(Args)]
pub struct ScoreArgs {
    /// The base whose filtering score is refitted.
    #[arg(long, default_value = SHIPPED_CHECKPOINT)]
    checkpoint: PathBuf,
    /// The refitted checkpoint; its data is kept as OUT.data.safetensors (reused when it
    /// exists), its loss as OUT.loss.csv and OUT.loss.png, its config as OUT.json.
    #[arg(long)]
    out: PathBuf,
    /// Fit on this data instead of collecting (or reusing OUT.data.safetensors).
    #[arg(long)]
    data: Option<PathBuf>,
    /// Seeds the rollouts and the fit.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Override any entry of the config, e.g. `--set collect.scored=8` or
    /// `--set fit.steps=1000` (TOML values; repeatable).
    #[arg(long = "set", value_name = "PATH=VALUE")]
    overrides: Vec<String>,
}

pub fn run(args: ScoreArgs) -> Result<()> {
    let mut config = ScoreRunConfig::default();
    config.fit.seed = args.seed;
    for o in &args.overrides {
        config = apply_override(&config, o)?;
    }
    let progress = Progress::new("scenes");
    score_fit::fit(
        &ScoreFitRun {
            checkpoint: &args.checkpoint,
            out: &args.out,
            data: args.data.as_deref(),
            seed: args.seed,
            config: &config,
        },
        &|done, total| progress.tell(done, total),
    )?;
    Ok(())
}
