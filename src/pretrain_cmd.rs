//! `xnavdp pretrain`: imitation pretraining from the A* oracle (nominal robot only).

use std::collections::BTreeMap;
use std::path::PathBuf;

use anyhow::{Context, Result, bail};
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};
use xnavdp_actor::dataset::{DatasetConfig, generate};
use xnavdp_learner::pretrain::{PretrainConfig, pretrain};
use xnavdp_policy::config::PolicyConfig;
use xnavdp_policy::model::Policy;
use xnavdp_policy::{checkpoint, dataset};

use crate::plot::{self, Series};
use crate::scenes_cmd::write_file;

#[derive(Args)]
pub struct PretrainArgs {
    /// `quick` (a few train scenes, minutes on a laptop) or `paper` (all 56 train scenes).
    #[arg(long, default_value = "quick")]
    preset: String,
    /// Where the checkpoint goes; the data is kept beside it as OUT.data.safetensors and
    /// the loss curves as OUT.loss.csv and OUT.loss.png (denoising blue, score orange).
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
    let start = std::time::Instant::now();
    let bar = ProgressBar::new(train.steps as u64).with_style(ProgressStyle::with_template(
        "{bar:30} {pos}/{len} steps  {msg}  [{elapsed_precise} < {eta_precise}]",
    )?);
    // Without a terminal the bar is hidden: print a line every 5 % for logs instead.
    let every = (train.steps / 20).max(1);
    let losses = pretrain(&policy, &data, &train, |step, loss| {
        bar.set_position(step as u64 + 1);
        if bar.is_hidden() && ((step + 1) % every == 0 || step + 1 == train.steps) {
            eprintln!(
                "step {:>6}/{}  denoise {:.4}  score {:.4}  lr {:.2e}  {:.0} s",
                step + 1,
                train.steps,
                loss.denoise,
                loss.score,
                train.lr_at(step),
                start.elapsed().as_secs_f64()
            );
        }
        if step % 10 == 0 {
            bar.set_message(format!(
                "denoise {:.4}  score {:.4}  lr {:.2e}",
                loss.denoise,
                loss.score,
                train.lr_at(step)
            ));
        }
    })?;
    bar.finish();
    let mut csv = String::from("step,denoise,score\n");
    for (i, l) in losses.iter().enumerate() {
        csv.push_str(&format!("{i},{},{}\n", l.denoise, l.score));
    }
    write_file(&args.out.with_extension("loss.csv"), &csv)?;
    let denoise: Vec<f32> = losses.iter().map(|l| l.denoise).collect();
    let score: Vec<f32> = losses.iter().map(|l| l.score).collect();
    let png = args.out.with_extension("loss.png");
    plot::write_loss_png(
        &png,
        &[
            Series {
                values: &denoise,
                color: [31, 119, 180],
            },
            Series {
                values: &score,
                color: [255, 127, 14],
            },
        ],
    )?;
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
    let mean = |s: &[f32]| s.iter().sum::<f32>() / s.len().max(1) as f32;
    let head = |s: &[f32]| mean(&s[..s.len().min(50)]);
    let tail = |s: &[f32]| mean(&s[s.len().saturating_sub(50)..]);
    println!(
        "wrote {}: denoising loss {:.4} -> {:.4}, score loss {:.4} -> {:.4} (mean of the first \
         and last 50 steps), {:.0} s, {:.1} samples/s",
        args.out.display(),
        head(&denoise),
        tail(&denoise),
        head(&score),
        tail(&score),
        start.elapsed().as_secs_f64(),
        (train.steps * train.batch) as f64 / start.elapsed().as_secs_f64()
    );
    Ok(())
}
