//! `xnavdp env …` and `xnavdp mpc`.

use std::path::PathBuf;

use anyhow::{Context, Result, bail};
use clap::{Args, Subcommand};
use xnavdp_env::chunk::{ChunkConfig, postprocess};
use xnavdp_env::embodiment::Embodiment;
use xnavdp_env::mpc::{Mpc, MpcConfig, track_chunk};
use xnavdp_env::oracle;
use xnavdp_scenes::RobotId;
use xnavdp_scenes::split::Split;

#[derive(Subcommand)]
pub enum EnvCommand {
    /// Run the A* oracle through the full stack (MPC, locomotion, physics, rewards).
    Oracle {
        #[arg(long)]
        robot: String,
        #[arg(long, default_value = "test")]
        split: String,
        #[arg(long, default_value_t = 40)]
        episodes: usize,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Write the report here as JSON (it is printed either way).
        #[arg(long)]
        json: Option<PathBuf>,
    },
}

#[derive(Args)]
pub struct MpcArgs {
    #[arg(long)]
    robot: String,
    /// `{"waypoints": [[x, y], …]}` in the robot frame (x forward, y left, metres).
    #[arg(long)]
    chunk: PathBuf,
    /// Print JSON (the default output is a short summary).
    #[arg(long)]
    json: bool,
}

fn robot(s: &str) -> Result<RobotId> {
    Ok(s.parse::<RobotId>()?)
}

pub fn run(cmd: EnvCommand) -> Result<()> {
    match cmd {
        EnvCommand::Oracle {
            robot: r,
            split,
            episodes,
            seed,
            json,
        } => {
            let split: Split = split.parse().map_err(anyhow::Error::msg)?;
            if episodes == 0 {
                bail!("--episodes must be at least 1");
            }
            let id = robot(&r)?;
            eprintln!(
                "running {episodes} oracle episodes for {id} on the {} split…",
                split.as_str()
            );
            let start = std::time::Instant::now();
            let report = oracle::evaluate(id, split, episodes, seed)?;
            eprintln!(
                "SR {:.1} %, SPL {:.1} %, {:.1} collisions/episode, in {:.1} s",
                100.0 * report.sr,
                100.0 * report.spl,
                report.collisions_per_episode,
                start.elapsed().as_secs_f64()
            );
            let text = serde_json::to_string_pretty(&report)?;
            if let Some(path) = json {
                std::fs::write(&path, &text)
                    .with_context(|| format!("cannot write {}", path.display()))?;
            }
            println!("{text}");
            Ok(())
        }
    }
}

pub fn mpc(args: MpcArgs) -> Result<()> {
    #[derive(serde::Deserialize)]
    #[serde(deny_unknown_fields)]
    struct ChunkFile {
        waypoints: Vec<[f64; 2]>,
    }
    let e = Embodiment::builtin(robot(&args.robot)?);
    let text = std::fs::read_to_string(&args.chunk)
        .with_context(|| format!("cannot read {}", args.chunk.display()))?;
    let file: ChunkFile = serde_json::from_str(&text).with_context(|| {
        format!(
            "{}: expected {{\"waypoints\": [[x, y], …]}}",
            args.chunk.display()
        )
    })?;
    let processed = postprocess(&file.waypoints, &ChunkConfig::default())?;
    let mut mpc = Mpc::new(MpcConfig::for_control_step(e.control_dt, e.mpc_horizon))?;
    let solution = track_chunk(&mut mpc, &processed)?;
    if args.json {
        let controls: Vec<_> = solution
            .controls
            .iter()
            .map(|u| serde_json::json!({"v": u[0], "w": u[1]}))
            .collect();
        let out = serde_json::json!({
            "controls": controls,
            "states": solution.states,
            "cost": solution.cost,
            "desired_speed": processed.desired_speed,
            "waypoints": processed.waypoints,
            "dt": e.control_dt,
        });
        println!("{out}");
    } else {
        println!(
            "{}: {} controls at {} s, desired speed {:.2} m/s, cost {:.4}, {} SQP iterations",
            e.id,
            solution.controls.len(),
            e.control_dt,
            processed.desired_speed,
            solution.cost,
            solution.iterations
        );
    }
    Ok(())
}
