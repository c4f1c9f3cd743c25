//! `xnavdp fit-score`: the filtering score of a pretrained base refitted on its own samples
//! (docs/METHOD.md, "Filtering-score fit"). Closed-loop rollouts on the train scenes with
//! every robot (the oracle drives a share β of the decisions), at every recorded state
//! `collect.scored` of the policy's samples and the oracle's chunk labelled on the map; then
//! the score alone trains on them, so the policy's samples stay bit-identical and only the
//! pick among them changes. The data is kept beside the checkpoint: a second call reuses it.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result, bail};
use clap::Args;
use serde::{Deserialize, Serialize};
use xnavdp_deploy::dagger::{self, DaggerConfig};
use xnavdp_env::dataset::{DatasetConfig, LabelAt};
use xnavdp_learner::pretrain::{ScoreFitConfig, fit_score};
use xnavdp_policy::load::{load_policy, read_model_config};
use xnavdp_policy::{checkpoint, dataset};
use xnavdp_scenes::RobotId;

use crate::overrides;
use crate::plot::{self, Series};
use crate::progress::Progress;
use xnavdp_fleet::SHIPPED_CHECKPOINT;
use xnavdp_scenes::files::write_file;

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

/// What a fit does: which scenes, how the states are collected, how the score trains.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
struct ScoreRunConfig {
    /// Train scenes left out as pretraining left them out (`data.hold_out_every`), so that
    /// `eval --held-out-every` still compares on unseen scenes.
    hold_out_every: Option<usize>,
    /// Only the first N train scenes.
    max_scenes: Option<usize>,
    /// The oracle's share of the decisions.
    beta: f64,
    /// Give the score every waypoint's position beside its delta
    /// (`PolicyConfig::score_positions`; zero-initialised, so the fit starts from the base's
    /// score).
    positions: bool,
    collect: DaggerConfig,
    fit: ScoreFitConfig,
}

impl Default for ScoreRunConfig {
    fn default() -> Self {
        ScoreRunConfig {
            hold_out_every: Some(8),
            max_scenes: None,
            beta: 0.5,
            positions: false,
            collect: DaggerConfig {
                envs_per_scene: 3,
                candidates: 16,
                scored: 16,
                label: LabelAt::MacroStep,
                robots: vec![RobotId::Dingo, RobotId::Go2, RobotId::G1],
                ..DaggerConfig::default()
            },
            fit: ScoreFitConfig::default(),
        }
    }
}

pub fn run(args: ScoreArgs) -> Result<()> {
    let mut config = ScoreRunConfig::default();
    config.fit.seed = args.seed;
    for o in &args.overrides {
        config = overrides::apply(&config, o)?;
    }
    config.collect.validate().map_err(anyhow::Error::msg)?;
    if !(0.0..=1.0).contains(&config.beta) {
        bail!("beta {} must lie in [0, 1]", config.beta);
    }
    if config.fit.steps == 0 || config.fit.batch == 0 {
        bail!("fit.steps and fit.batch must be at least 1");
    }
    if config.fit.temperature.is_nan() || config.fit.temperature <= 0.0 {
        bail!("fit.temperature {} must be > 0", config.fit.temperature);
    }
    let mut policy = load_policy(&args.checkpoint)
        .with_context(|| format!("cannot load {}", args.checkpoint.display()))?;
    let (meta, _) = read_model_config(&args.checkpoint)?;
    if let Some(dir) = args.out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    }
    let own_data = args.out.with_extension("data.safetensors");
    let data_path = args.data.clone().unwrap_or_else(|| own_data.clone());
    let data = if data_path.exists() {
        let data = dataset::load(&data_path)?;
        eprintln!(
            "fitting on {} ({} states, {} scored candidates each)",
            data_path.display(),
            data.len(),
            data.scored_per_sample
        );
        data
    } else if args.data.is_some() {
        bail!("--data {} does not exist", data_path.display());
    } else {
        let scenes = DatasetConfig {
            hold_out_every: config.hold_out_every,
            max_scenes: config.max_scenes,
            ..DatasetConfig::default()
        }
        .data_scenes();
        eprintln!(
            "collecting on {} train scenes with {} robots, β {}: {} policy samples scored per state…",
            scenes.len(),
            config.collect.robots.len(),
            config.beta,
            config.collect.scored
        );
        let t = Instant::now();
        let progress = Progress::new("scenes");
        let (data, stats) = dagger::collect(
            &policy,
            &scenes,
            config.beta,
            &config.collect,
            args.seed,
            &|done, total| progress.tell(done, total),
        )?;
        dataset::save(&data, &own_data)?;
        eprintln!(
            "{} states ({} touching an obstacle) from {} episodes ({} reached the goal) in {:.0} s, kept in {}",
            data.len(),
            stats.in_contact,
            stats.episodes,
            stats.successes,
            t.elapsed().as_secs_f64(),
            own_data.display()
        );
        data
    };
    if config.positions && !policy.config().score_positions {
        policy = policy.with_score_positions()?;
    }
    let t = Instant::now();
    let every = (config.fit.steps / 20).max(1);
    let fit = fit_score(&policy, &data, &config.fit, |step, loss, rho| {
        if let Some(rho) = rho {
            eprintln!(
                "  step {}/{}: ρ(score, label) on the kept-out states {rho:.3}",
                step + 1,
                config.fit.steps
            );
        }
        if (step + 1) % every == 0 {
            eprintln!(
                "  step {}/{}: score loss {loss:.4}, {:.0} s",
                step + 1,
                config.fit.steps,
                t.elapsed().as_secs_f64()
            );
        }
    })?;
    if let Some((_, rho)) = fit.validation.first() {
        eprintln!("before the fit: ρ(score, label) on the kept-out states {rho:.3}");
    }
    let mut extra = meta.extra.clone();
    extra.extend(BTreeMap::from([
        (
            "score_fit_base".to_string(),
            args.checkpoint.display().to_string(),
        ),
        ("score_fit_states".to_string(), data.len().to_string()),
        (
            "score_fit_config".to_string(),
            serde_json::to_string(&config)?,
        ),
        ("score_fit_seed".to_string(), args.seed.to_string()),
        (
            "score_fit_validation_rho".to_string(),
            fit.validation
                .last()
                .map_or(String::new(), |(_, r)| format!("{r:.4}")),
        ),
    ]));
    checkpoint::save_varmap(
        &args.out,
        policy.varmap(),
        &serde_json::to_string(policy.config())?,
        &extra,
    )
    .with_context(|| format!("cannot save {}", args.out.display()))?;
    write_curves(&args.out, &fit.losses, &fit.validation)?;
    write_file(
        &args.out.with_extension("json"),
        &serde_json::to_string_pretty(&config)?,
    )?;
    eprintln!(
        "wrote {} ({} steps in {:.0} s)",
        args.out.display(),
        fit.losses.len(),
        t.elapsed().as_secs_f64()
    );
    Ok(())
}

/// OUT.loss.csv (step, loss), OUT.loss.png and OUT.validation.csv (step, ρ).
fn write_curves(out: &Path, losses: &[f32], validation: &[(usize, f64)]) -> Result<()> {
    let csv: String = std::iter::once("step,score_loss\n".to_string())
        .chain(losses.iter().enumerate().map(|(i, l)| format!("{i},{l}\n")))
        .collect();
    write_file(&out.with_extension("loss.csv"), &csv)?;
    let csv: String = std::iter::once("step,rho_score_label\n".to_string())
        .chain(validation.iter().map(|(s, r)| format!("{s},{r}\n")))
        .collect();
    write_file(&out.with_extension("validation.csv"), &csv)?;
    plot::write_loss_png(
        &out.with_extension("loss.png"),
        &[Series {
            values: losses,
            color: [255, 127, 14],
        }],
    )?;
    Ok(())
}
