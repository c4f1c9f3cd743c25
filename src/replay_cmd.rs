//! `xnavdp replay`: what is in an MCAP replay dump.

use std::path::PathBuf;

use anyhow::Result;
use clap::Subcommand;
use xnavdp_learner::dump::{inspect, read_transitions};
use xnavdp_scenes::RobotId;

#[derive(Subcommand)]
pub enum ReplayCommand {
    /// Message counts per channel, embodiments, rewards, episodes, versions, time range.
    Inspect {
        file: PathBuf,
        /// Print JSON instead of text.
        #[arg(long)]
        json: bool,
    },
    /// Print the transition records as JSON lines (without the depth image).
    Cat {
        file: PathBuf,
        #[arg(long, default_value_t = 10)]
        limit: usize,
    },
}

pub fn run(cmd: ReplayCommand) -> Result<()> {
    match cmd {
        ReplayCommand::Inspect { file, json } => {
            let r = inspect(&file)?;
            if json {
                println!("{}", serde_json::to_string_pretty(&r)?);
                return Ok(());
            }
            println!("{}: {} messages", file.display(), r.messages);
            for (topic, n) in &r.channels {
                println!("  {topic:<22} {n}");
            }
            println!("transitions: {}", r.transitions);
            let robots: Vec<String> = r
                .embodiments
                .iter()
                .map(|(k, v)| format!("{k} {v}"))
                .collect();
            println!("embodiments: {}", robots.join(", "));
            println!(
                "reward: min {:.3}, mean {:.3}, max {:.3}",
                r.reward_min, r.reward_mean, r.reward_max
            );
            println!(
                "episode ends: {} ({} successes); evaluation transitions: {}",
                r.episodes, r.successes, r.eval_transitions
            );
            println!(
                "policy versions: {}–{}; time: {:.0}–{:.0} s",
                r.policy_versions[0],
                r.policy_versions[1],
                r.time_range_ns[0] as f64 * 1e-9,
                r.time_range_ns[1] as f64 * 1e-9
            );
            Ok(())
        }
        ReplayCommand::Cat { file, limit } => {
            for t in read_transitions(&file)?.iter().take(limit) {
                let h = &t.header;
                let robot = RobotId::ALL
                    .get(h.embodiment as usize)
                    .map_or("unknown", |r| r.as_str());
                let line = serde_json::json!({
                    "actor": h.actor_id, "env": h.env_id, "sequence": h.sequence,
                    "policy_version": h.policy_version, "actor_steps": h.actor_steps,
                    "embodiment": robot, "flags": h.flags, "goal": t.goal, "pose": t.pose,
                    "reward": t.reward, "terms": {
                        "living": t.terms.living, "arrival": t.terms.arrival,
                        "collision": t.terms.collision, "immobility": t.terms.immobility,
                        "stability": t.terms.stability, "progress": t.terms.progress,
                    },
                    "steps": t.steps, "chunk": t.chunk,
                });
                println!("{line}");
            }
            Ok(())
        }
    }
}
