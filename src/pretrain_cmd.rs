//! `xnavdp pretrain`: imitation pretraining from the A* oracle (nominal robot only).

use std::collections::BTreeMap;
use std::path::PathBuf;

use anyhow::{Context, Result, bail};
use clap::Args;
use xnavdp_actor::dataset::{DatasetConfig, generate};
use xnavdp_learner::pretrain::{PretrainConfig, pretrain};
use xnavdp_policy::config::PolicyConfig;
use xnavdp_policy::model::Policy;
use xnavdp_policy::{checkpoint, dataset};

use crate::scenes_cmd::write_file;

#[derive(Args)]
pub struct PretrainArgs {
    /// `quick` (a few train scenes, minutes on a laptop) or `paper` (all 56 train scenes).
    #[arg(long, default_value = "quick")]
    preset: String,
    /// Where the checkpoint goes; the data is kept beside it as OUT.data.safetensors and
    /// the loss curve as OUT.loss.csv.
    #[arg(long)]
    out: PathBuf,
    /// Train on this dataset instead of generating one.
    #[arg(long)]
    data: Option<PathBuf>,
    /// Override the preset's optimiser steps.
    #[arg(long)]
    steps: Option<usize>,
    /// Override the preset's number of train scenes.
    #[arg(long)]
    max_scenes: Option<usize>,
    #[arg(long, default_value_t = 0)]
    seed: u64,
}

pub fn run(args: PretrainArgs) -> Result<()> {
    let (mut data_config, mut train) = match args.preset.as_str() {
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
        ),
        "paper" => (
            DatasetConfig::default(),
            PretrainConfig {
                steps: 20_000,
                ..PretrainConfig::default()
            },
        ),
        other => bail!("unknown preset `{other}` (expected quick or paper)"),
    };
    data_config.seed = args.seed;
    train.seed = args.seed;
    if let Some(n) = args.max_scenes {
        data_config.max_scenes = Some(n);
    }
    if let Some(s) = args.steps {
        train.steps = s;
    }
    let data = match &args.data {
        Some(path) => dataset::load(path)?,
        None => {
            eprintln!(
                "generating imitation data from the oracle ({:?} train scenes)…",
                data_config.max_scenes
            );
            let data = generate(&data_config)?;
            let path = args.out.with_extension("data.safetensors");
            dataset::save(&data, &path)?;
            eprintln!("wrote {} samples to {}", data.len(), path.display());
            data
        }
    };
    let config = PolicyConfig {
        seed: args.seed,
        ..PolicyConfig::default()
    };
    let policy = Policy::new(config.clone(), &candle_core::Device::Cpu)?;
    eprintln!(
        "training {} parameters for {} steps on {} samples…",
        policy.parameter_count(),
        train.steps,
        data.len()
    );
    let every = (train.steps / 20).max(1);
    let start = std::time::Instant::now();
    let losses = pretrain(&policy, &data, &train, |step, loss| {
        if (step + 1) % every == 0 || step + 1 == train.steps {
            eprintln!(
                "step {:>6}/{}  loss {loss:.4}  lr {:.2e}  {:.0} s",
                step + 1,
                train.steps,
                train.lr_at(step),
                start.elapsed().as_secs_f64()
            );
        }
    })?;
    let mut csv = String::from("step,loss\n");
    for (i, l) in losses.iter().enumerate() {
        csv.push_str(&format!("{i},{l}\n"));
    }
    write_file(&args.out.with_extension("loss.csv"), &csv)?;
    let extra = BTreeMap::from([
        ("pretrain_steps".to_string(), train.steps.to_string()),
        ("pretrain_samples".to_string(), data.len().to_string()),
        (
            "pretrain_config".to_string(),
            serde_json::to_string(&train)?,
        ),
        ("dataset_config".to_string(), data.config.clone()),
    ]);
    let model_config = serde_json::to_string(&config)?;
    checkpoint::save_varmap(&args.out, policy.varmap(), &model_config, &extra)
        .with_context(|| format!("cannot save {}", args.out.display()))?;
    let tail = &losses[losses.len().saturating_sub(50)..];
    let head = &losses[..losses.len().min(50)];
    let mean = |s: &[f32]| s.iter().sum::<f32>() / s.len().max(1) as f32;
    println!(
        "wrote {}: loss {:.4} (first 50 steps) -> {:.4} (last 50), {:.0} s",
        args.out.display(),
        mean(head),
        mean(tail),
        start.elapsed().as_secs_f64()
    );
    Ok(())
}
