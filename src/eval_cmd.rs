//! `xnavdp eval`: closed-loop SR/SPL on held-out scenes in the paper's table layout.

use std::path::PathBuf;

use anyhow::{Result, bail};
use clap::Args;
use xnavdp_deploy::eval::{EvalConfig, OraclePlanner, Planner, evaluate};
use xnavdp_deploy::policy_planner::PolicyPlanner;
use xnavdp_deploy::rtc::RtcConfig;
use xnavdp_policy::load::load_policy;
use xnavdp_scenes::RobotId;

use crate::scenes_cmd::write_file;

/// Candidates sampled per decision.
const CANDIDATES: usize = 8;

#[derive(Args)]
pub struct EvalArgs {
    /// The policy checkpoint to evaluate.
    #[arg(long, conflicts_with = "oracle", required_unless_present = "oracle")]
    checkpoint: Option<PathBuf>,
    /// Evaluate the A* oracle instead: the reference row of the table.
    #[arg(long)]
    oracle: bool,
    #[arg(long, default_value = "test")]
    split: String,
    /// Comma-separated robots (ids or wheeled, quadruped, humanoid).
    #[arg(long, default_value = "dingo,go2,g1")]
    robots: String,
    #[arg(long, default_value_t = 2)]
    episodes_per_scene: usize,
    /// Only the first N scenes of each kind.
    #[arg(long)]
    scenes: Option<usize>,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Simulated inference latency (s): each chunk runs this long before the next.
    #[arg(long, default_value_t = 0.4)]
    latency: f64,
    /// RTC guidance toward the previous chunk (REFERENCE §6, the reference's η and steps).
    #[arg(long, conflicts_with = "oracle")]
    rtc: bool,
    #[arg(long)]
    json: Option<PathBuf>,
    #[arg(long)]
    markdown: Option<PathBuf>,
}

pub fn run(args: EvalArgs) -> Result<()> {
    let robots = args
        .robots
        .split(',')
        .map(|r| r.trim().parse::<RobotId>())
        .collect::<Result<Vec<_>, _>>()?;
    if !(args.latency.is_finite() && args.latency > 0.0) {
        bail!("--latency must be positive, got {}", args.latency);
    }
    let config = EvalConfig {
        split: args.split.parse().map_err(anyhow::Error::msg)?,
        robots,
        episodes_per_scene: args.episodes_per_scene,
        scenes: args.scenes,
        latency_s: args.latency,
        seed: args.seed,
    };
    let (planner, method): (Box<dyn Planner>, String) = match &args.checkpoint {
        Some(path) => {
            let policy = load_policy(path)?;
            let mut planner = PolicyPlanner::new(policy, CANDIDATES, args.seed);
            if args.rtc {
                planner = planner.with_rtc(RtcConfig::default());
            }
            let method = format!(
                "policy {}{} (best of {CANDIDATES} samples by its filtering score)",
                path.display(),
                if args.rtc { " + RTC" } else { "" }
            );
            (Box::new(planner), method)
        }
        None => (Box::new(OraclePlanner::default()), "A* oracle".to_string()),
    };
    eprintln!(
        "evaluating {method}: {} robots x {} episodes per scene on the {} split…",
        config.robots.len(),
        config.episodes_per_scene,
        config.split.as_str()
    );
    let report = evaluate(planner.as_ref(), &config)?;
    let table = report.markdown(&method);
    println!("{table}");
    if let Some(path) = args.json {
        write_file(&path, &serde_json::to_string_pretty(&report)?)?;
    }
    if let Some(path) = args.markdown {
        write_file(&path, &table)?;
    }
    Ok(())
}
