//! `xnavdp scenes …` and `xnavdp bench`.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use clap::Subcommand;
use xnavdp_scenes::astar::plan;
use xnavdp_scenes::episode::{EpisodeConfig, sample_episodes};
use xnavdp_scenes::files::write_file;
use xnavdp_scenes::render::{Overlay, render};
use xnavdp_scenes::split::{self, Split};
use xnavdp_scenes::{RobotId, RobotMap, rosmap};

#[derive(Subcommand)]
pub enum ScenesCommand {
    /// Write every scene of the split as DIR/ID.json plus DIR/index.json.
    Generate {
        #[arg(long)]
        out: PathBuf,
        /// train, test or all.
        #[arg(long, default_value = "all")]
        split: String,
    },
    /// Draw a top-down PNG: obstacles by class, a robot's free space, an A* path.
    Show {
        /// A split id (train-home-000 …) or a scene JSON file.
        scene: String,
        #[arg(long)]
        png: PathBuf,
        /// Tint this robot's free space.
        #[arg(long)]
        robot: Option<String>,
        /// Plan and draw an A* path `X,Y:X,Y` (needs --robot; dingo if omitted).
        #[arg(long)]
        path: Option<String>,
        #[arg(long, default_value_t = 20.0)]
        px_per_m: f64,
    },
    /// Write the robot's raw obstacle grid as a ROS map_server map (PREFIX.pgm + PREFIX.yaml).
    ExportMap {
        scene: String,
        #[arg(long)]
        robot: String,
        #[arg(long)]
        out: PathBuf,
    },
    /// Turn a ROS map_server map into a scene of extruded walls.
    ImportMap {
        #[arg(long)]
        yaml: PathBuf,
        #[arg(long)]
        out: PathBuf,
        /// Height of the extruded walls (m).
        #[arg(long, default_value_t = rosmap::DEFAULT_WALL_HEIGHT)]
        wall_height: f64,
    },
    /// Plan an A* path with the paper's clearance cost.
    Path {
        scene: String,
        #[arg(long)]
        robot: String,
        #[arg(long, value_parser = parse_point, allow_hyphen_values = true)]
        from: [f64; 2],
        #[arg(long, value_parser = parse_point, allow_hyphen_values = true)]
        to: [f64; 2],
        /// Print {"cost", "length_m", "path"} as JSON.
        #[arg(long)]
        json: bool,
    },
    /// Sample start/goal episodes for a robot.
    Episodes {
        scene: String,
        #[arg(long)]
        robot: String,
        #[arg(long, default_value_t = 20)]
        count: usize,
        #[arg(long, default_value_t = 0)]
        seed: u64,
    },
}

fn parse_point(s: &str) -> Result<[f64; 2], String> {
    let err = || format!("expected a point `X,Y` in metres, got `{s}`");
    let (x, y) = s.split_once(',').ok_or_else(err)?;
    let x: f64 = x.trim().parse().map_err(|_| err())?;
    let y: f64 = y.trim().parse().map_err(|_| err())?;
    if !(x.is_finite() && y.is_finite()) {
        return Err(err());
    }
    Ok([x, y])
}

fn robot(s: &str) -> Result<RobotId> {
    Ok(s.parse::<RobotId>()?)
}

pub fn run(cmd: ScenesCommand) -> Result<()> {
    match cmd {
        ScenesCommand::Generate { out, split } => generate(&out, &split),
        ScenesCommand::Show {
            scene,
            png,
            robot: r,
            path,
            px_per_m,
        } => {
            if !(px_per_m.is_finite() && px_per_m > 0.0 && px_per_m <= 200.0) {
                bail!("--px-per-m must be in (0, 200], got {px_per_m}");
            }
            let spec = split::resolve(&scene)?;
            let robot_id = r.as_deref().map(robot).transpose()?;
            let map = match (robot_id, &path) {
                (Some(id), _) => Some(RobotMap::build(&spec, id.body())),
                (None, Some(_)) => Some(RobotMap::build(&spec, RobotId::Dingo.body())),
                (None, None) => None,
            };
            let planned = match (&path, &map) {
                (Some(p), Some(map)) => {
                    let (a, b) = p
                        .split_once(':')
                        .with_context(|| format!("--path expects `X,Y:X,Y`, got `{p}`"))?;
                    let from = parse_point(a).map_err(anyhow::Error::msg)?;
                    let to = parse_point(b).map_err(anyhow::Error::msg)?;
                    Some(plan(map, from, to)?.path)
                }
                _ => None,
            };
            let overlay = Overlay {
                map: if robot_id.is_some() {
                    map.as_ref()
                } else {
                    None
                },
                path: planned.as_deref(),
                ..Overlay::default()
            };
            render(&spec, overlay, px_per_m).write_png(&png)?;
            println!("wrote {}", png.display());
            Ok(())
        }
        ScenesCommand::ExportMap {
            scene,
            robot: r,
            out,
        } => {
            let spec = split::resolve(&scene)?;
            let map = RobotMap::build(&spec, robot(&r)?.body());
            let (pgm, yaml) = rosmap::export_map(&map.obstacles, &out)?;
            println!("wrote {} and {}", pgm.display(), yaml.display());
            Ok(())
        }
        ScenesCommand::ImportMap {
            yaml,
            out,
            wall_height,
        } => {
            let spec = rosmap::import_map(&yaml, wall_height)?;
            write_file(&out, &spec.to_json())?;
            println!(
                "wrote {} ({} walls, floor {:.1} x {:.1} m)",
                out.display(),
                spec.primitives.len(),
                spec.floor.size()[0],
                spec.floor.size()[1]
            );
            Ok(())
        }
        ScenesCommand::Path {
            scene,
            robot: r,
            from,
            to,
            json,
        } => {
            let spec = split::resolve(&scene)?;
            let map = RobotMap::build(&spec, robot(&r)?.body());
            let p = plan(&map, from, to)?;
            if json {
                let value = serde_json::json!({
                    "cost": p.cost,
                    "length_m": p.length_m,
                    "path": p.path,
                });
                println!("{value}");
            } else {
                println!(
                    "cost {:.2}, length {:.2} m, {} cells",
                    p.cost,
                    p.length_m,
                    p.path.len()
                );
            }
            Ok(())
        }
        ScenesCommand::Episodes {
            scene,
            robot: r,
            count,
            seed,
        } => {
            let spec = split::resolve(&scene)?;
            let map = RobotMap::build(&spec, robot(&r)?.body());
            let config = EpisodeConfig {
                count,
                ..EpisodeConfig::default()
            };
            let episodes = sample_episodes(&map, &config, seed)?;
            println!("{}", serde_json::to_string_pretty(&episodes)?);
            Ok(())
        }
    }
}

fn generate(out: &Path, which: &str) -> Result<()> {
    let splits = match which {
        "all" => vec![Split::Train, Split::Test],
        other => vec![other.parse::<Split>().map_err(anyhow::Error::msg)?],
    };
    let n = split::write_all(out, &splits)?;
    println!("wrote {n} scenes and index.json to {}", out.display());
    Ok(())
}
