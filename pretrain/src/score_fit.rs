//! The filtering score of a pretrained base refitted on its own samples (docs/METHOD.md,
//! "Filtering-score fit"). Closed-loop rollouts on the train scenes with every robot (the
//! oracle drives a share β of the decisions); at every recorded state `collect.scored` of
//! the policy's samples and the oracle's chunk are labelled on the map; then the score
//! alone trains on them, so the policy's samples stay bit-identical and only the pick
//! among them changes. The data is kept beside the checkpoint: a second call reuses it.
//!
//! Files, for `out = OUT.safetensors`: the checkpoint, `OUT.data.safetensors`,
//! `OUT.loss.csv`, `OUT.loss.png`, `OUT.validation.csv` (step, ρ) and `OUT.json` (the config).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use serde::{Deserialize, Serialize};
use xnavdp_deploy::dagger::{self, DaggerConfig};
use xnavdp_env::dataset::{DatasetConfig, LabelAt};
use xnavdp_learner::pretrain::{ScoreFitConfig, fit_score};
use xnavdp_plots::{Axis, Figure, Series};
use xnavdp_policy::config::ConfigError;
use xnavdp_policy::load::{load_policy, read_model_config};
use xnavdp_policy::{checkpoint, dataset};
use xnavdp_scenes::RobotId;
use xnavdp_scenes::files::{FileError, write_file};

use crate::error::RunError;

/// What a fit does: which scenes, how the states are collected, how the score trains.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ScoreRunConfig {
    /// Train scenes left out as pretraining left them out (`data.hold_out_every`), so that
    /// `eval --held-out-every` still compares on unseen scenes.
    pub hold_out_every: Option<usize>,
    /// Only the first N train scenes.
    pub max_scenes: Option<usize>,
    /// The oracle's share of the decisions.
    pub beta: f64,
    /// Give the score every waypoint's position beside its delta
    /// (`PolicyConfig::score_positions`; zero-initialised, so the fit starts from the base's
    /// score).
    pub positions: bool,
    pub collect: DaggerConfig,
    pub fit: ScoreFitConfig,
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

impl ScoreRunConfig {
    pub fn validate(&self) -> Result<(), RunError> {
        self.collect.validate().map_err(|e| e.within("collect"))?;
        let bad = |key: &str, rule: String| Err(ConfigError::new(key, rule).into());
        if !(0.0..=1.0).contains(&self.beta) {
            return bad("beta", format!("must lie in [0, 1], got {}", self.beta));
        }
        for (key, n) in [("fit.steps", self.fit.steps), ("fit.batch", self.fit.batch)] {
            if n == 0 {
                return bad(key, "must be at least 1".into());
            }
        }
        if self.fit.temperature.is_nan() || self.fit.temperature <= 0.0 {
            return bad(
                "fit.temperature",
                format!("must be > 0, got {}", self.fit.temperature),
            );
        }
        Ok(())
    }
}

/// One fit: the base, where it goes, the data to reuse (else `OUT.data.safetensors`, or
/// fresh rollouts), the seed of the rollouts and the fit.
pub struct ScoreFitRun<'a> {
    pub checkpoint: &'a Path,
    pub out: &'a Path,
    pub data: Option<&'a Path>,
    pub seed: u64,
    pub config: &'a ScoreRunConfig,
}

/// Runs the fit, printing what it does; `progress` hears (scenes done, scenes) while
/// rollouts collect. Returns the number of steps taken.
pub fn fit(
    run: &ScoreFitRun<'_>,
    progress: &(dyn Fn(usize, usize) + Sync),
) -> Result<usize, RunError> {
    let config = run.config;
    config.validate()?;
    let mut policy = load_policy(run.checkpoint)?;
    let (meta, _) = read_model_config(run.checkpoint)?;
    if let Some(dir) = run.out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(FileError::on("create", dir))?;
    }
    let own_data = run.out.with_extension("data.safetensors");
    let data_path = run.data.map_or(own_data.clone(), Path::to_path_buf);
    let data = if data_path.exists() {
        let data = dataset::load(&data_path)?;
        eprintln!(
            "fitting on {} ({} states, {} scored candidates each)",
            data_path.display(),
            data.len(),
            data.scored_per_sample
        );
        data
    } else if run.data.is_some() {
        return Err(RunError::MissingData(data_path));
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
        let (data, stats) = dagger::collect(
            &Arc::new(load_policy(run.checkpoint)?),
            &scenes,
            config.beta,
            &config.collect,
            run.seed,
            progress,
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
    let steps = config.fit.steps;
    let every = (steps / 20).max(1);
    let fit = fit_score(&policy, &data, &config.fit, |step, loss, rho| {
        if let Some(rho) = rho {
            eprintln!(
                "  step {}/{steps}: ρ(score, label) on the kept-out states {rho:.3}",
                step + 1
            );
        }
        if (step + 1) % every == 0 {
            eprintln!(
                "  step {}/{steps}: score loss {loss:.4}, {:.0} s",
                step + 1,
                t.elapsed().as_secs_f64()
            );
        }
    })?;
    if let Some((_, rho)) = fit.validation.first() {
        eprintln!("before the fit: ρ(score, label) on the kept-out states {rho:.3}");
    }
    let encode = |what, e: serde_json::Error| RunError::Encode(what, Box::new(e));
    let mut extra = meta.extra.clone();
    extra.extend(BTreeMap::from([
        (
            "score_fit_base".to_string(),
            run.checkpoint.display().to_string(),
        ),
        ("score_fit_states".to_string(), data.len().to_string()),
        (
            "score_fit_config".to_string(),
            serde_json::to_string(config).map_err(|e| encode("config", e))?,
        ),
        ("score_fit_seed".to_string(), run.seed.to_string()),
        (
            "score_fit_validation_rho".to_string(),
            fit.validation
                .last()
                .map_or(String::new(), |(_, r)| format!("{r:.4}")),
        ),
    ]));
    let model_config =
        serde_json::to_string(policy.config()).map_err(|e| encode("model config", e))?;
    checkpoint::save_varmap(run.out, policy.varmap(), &model_config, &extra).map_err(|source| {
        RunError::Checkpoint {
            what: "cannot save",
            path: run.out.to_path_buf(),
            source,
        }
    })?;
    write_curves(run.out, &fit.losses, &fit.validation)?;
    write_file(
        &run.out.with_extension("json"),
        &serde_json::to_string_pretty(config).map_err(|e| encode("config", e))?,
    )?;
    eprintln!(
        "wrote {} ({} steps in {:.0} s)",
        run.out.display(),
        fit.losses.len(),
        t.elapsed().as_secs_f64()
    );
    Ok(fit.losses.len())
}

/// OUT.loss.csv (step, loss), OUT.loss.png and OUT.validation.csv (step, ρ).
fn write_curves(out: &Path, losses: &[f32], validation: &[(usize, f64)]) -> Result<(), RunError> {
    let csv: String = std::iter::once("step,score_loss\n".to_string())
        .chain(losses.iter().enumerate().map(|(i, l)| format!("{i},{l}\n")))
        .collect();
    write_file(&out.with_extension("loss.csv"), &csv)?;
    let csv: String = std::iter::once("step,rho_score_label\n".to_string())
        .chain(validation.iter().map(|(s, r)| format!("{s},{r}\n")))
        .collect();
    write_file(&out.with_extension("validation.csv"), &csv)?;
    let png: PathBuf = out.with_extension("loss.png");
    Figure {
        title: "Filtering score loss",
        x_label: "step",
        y_label: "loss",
        x0: 0.0,
        axis: Axis::Log,
        series: vec![Series {
            name: "score loss",
            values: losses,
        }],
    }
    .write_png(&png)
    .map_err(|e| RunError::Plot(Box::new(e)))
}
