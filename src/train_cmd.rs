//! `xnavdp train` (the launcher), `xnavdp actors` (an actor host's launcher), `xnavdp actor`,
//! `xnavdp learner` and `xnavdp gateway`: arguments only; the run, its folder and its
//! processes are `xnavdp_fleet`.

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Args;
use xnavdp_fleet::RunFolder;
use xnavdp_fleet::config::TrainFlags;

#[derive(Args)]
pub struct TrainArgs {
    /// Built-in preset: quick (minutes on a laptop) or paper.
    #[arg(long, default_value = "quick")]
    preset: String,
    /// Actor processes on this host (default: the preset's).
    #[arg(long)]
    actors: Option<u32>,
    /// Also take actors from other hosts: listen at this Zenoh endpoint (e.g.
    /// tcp/0.0.0.0:7447) for `xnavdp actors --connect` (README, "Many machines").
    #[arg(long, requires = "remote_actors")]
    listen: Option<String>,
    /// How many actors the other hosts run together (with --listen).
    #[arg(long, requires = "listen")]
    remote_actors: Option<u32>,
    /// The run folder to create.
    #[arg(long, required_unless_present = "resume", conflicts_with = "resume")]
    out: Option<PathBuf>,
    /// Continue the run in this folder from its last checkpoint.
    #[arg(long)]
    resume: Option<PathBuf>,
    /// The pretrained checkpoint (default: the shipped one).
    #[arg(long)]
    checkpoint: Option<PathBuf>,
    /// Stop after this many minutes.
    #[arg(long)]
    minutes: Option<f64>,
    /// Stop after this many critic updates.
    #[arg(long)]
    updates: Option<u64>,
    #[arg(long)]
    seed: Option<u64>,
    /// Rounds an actor may run ahead of the newest weights (0 = synchronous, the paper's).
    #[arg(long)]
    max_policy_lag: Option<u64>,
    /// The actor update: gqrm (the paper's), dpmd (DPMD-original: minibatch-wide
    /// normalisation) or sft (uniform weights).
    #[arg(long)]
    method: Option<String>,
    /// The exploration perturbation: paper, reference (with the reference code's extras),
    /// none, reverse-only, nogoal-only or fixed-lambda (the paper's ablation).
    #[arg(long)]
    explore: Option<String>,
    /// Overrides one config value of a new run by its dotted path in config.toml, e.g.
    /// `--set learner.actor.top_k=3` (the value is TOML; repeatable; applied last).
    #[arg(long = "set", value_name = "PATH=VALUE")]
    overrides: Vec<String>,
}

#[derive(Args)]
pub struct ActorArgs {
    #[arg(long)]
    run_dir: PathBuf,
    #[arg(long)]
    actor_id: u32,
    /// How many times the launcher has started this actor (sequence numbers stay unique).
    #[arg(long, default_value_t = 0)]
    incarnation: u64,
    /// Stop after this many vectorised steps.
    #[arg(long)]
    max_steps: Option<u64>,
}

#[derive(Args)]
pub struct ActorsArgs {
    /// The learner host's endpoint (its `train --listen`), e.g. tcp/192.168.1.10:7447.
    #[arg(long)]
    connect: String,
    /// Actor processes on this host.
    #[arg(long, default_value_t = 1)]
    count: u32,
    /// This host's folder for the run (logs, the config and checkpoint it receives).
    #[arg(long)]
    out: PathBuf,
    /// The name the learner knows this host by (default: the host name); a host that
    /// joins again under the same name gets the same actor ids.
    #[arg(long)]
    host: Option<String>,
    /// Seconds to wait for the learner to answer.
    #[arg(long, default_value_t = 120.0)]
    join_timeout: f64,
}

#[derive(Args)]
pub struct GatewayArgs {
    #[arg(long)]
    run_dir: PathBuf,
    /// An actor host's gateway, reaching the learner's host here (without: the learner
    /// host's, listening where the run's config says).
    #[arg(long)]
    connect: Option<String>,
}

#[derive(Args)]
pub struct LearnerArgs {
    #[arg(long)]
    run_dir: PathBuf,
    #[arg(long)]
    resume: bool,
}

pub fn actor(args: ActorArgs) -> Result<()> {
    xnavdp_fleet::process::actor(
        &args.run_dir,
        args.actor_id,
        args.incarnation,
        args.max_steps,
    )?;
    Ok(())
}

pub fn gateway(args: GatewayArgs) -> Result<()> {
    xnavdp_fleet::process::gateway(&args.run_dir, args.connect.as_deref())?;
    Ok(())
}

pub fn actors(args: ActorsArgs) -> Result<()> {
    anyhow::ensure!(args.count > 0, "--count must be at least 1");
    anyhow::ensure!(
        args.join_timeout.is_finite() && args.join_timeout > 0.0,
        "--join-timeout must be a positive number of seconds, got {}",
        args.join_timeout
    );
    let host = match args.host {
        Some(h) => h,
        None => std::fs::read_to_string("/etc/hostname")
            .map(|h| h.trim().to_string())
            .unwrap_or_else(|_| "actor-host".into()),
    };
    let exe = std::env::current_exe().context("cannot find the xnavdp executable")?;
    let n = xnavdp_fleet::run_actor_host(
        &xnavdp_fleet::ActorHost {
            connect: &args.connect,
            count: args.count,
            dir: &args.out,
            host: &host,
            join_timeout: std::time::Duration::from_secs_f64(args.join_timeout),
        },
        &exe,
    )?;
    println!(
        "{n} actors finished; logs in {}",
        args.out.join("logs").display()
    );
    Ok(())
}

pub fn learner(args: LearnerArgs) -> Result<()> {
    xnavdp_fleet::process::learner(&args.run_dir, args.resume)?;
    Ok(())
}

pub fn train(args: TrainArgs) -> Result<()> {
    let run = match (&args.out, &args.resume) {
        (_, Some(dir)) => RunFolder::resume(dir, args.updates, args.minutes)?,
        (Some(dir), None) => {
            if dir.join("config.toml").exists() {
                // Before the config: a user continuing a run gets this, not a flag error.
                return Err(xnavdp_fleet::FleetError::Exists(dir.clone()).into());
            }
            let flags = TrainFlags {
                preset: args.preset,
                actors: args.actors,
                remote: args
                    .listen
                    .zip(args.remote_actors)
                    .map(|(listen, actors)| xnavdp_fleet::config::RemoteConfig { listen, actors }),
                checkpoint: args.checkpoint,
                seed: args.seed,
                max_policy_lag: args.max_policy_lag,
                method: args.method,
                explore: args.explore,
                updates: args.updates,
                minutes: args.minutes,
                overrides: args.overrides,
            };
            RunFolder::create(dir, flags.config()?)?
        }
        (None, None) => anyhow::bail!("give --out DIR for a new run or --resume DIR"),
    };
    let exe = std::env::current_exe().context("cannot find the xnavdp executable")?;
    let finished = xnavdp_fleet::supervise(&run, &exe)?;
    let plots = run.plots();
    let rows = xnavdp_fleet::curves::read_metrics(&run.metrics())?;
    xnavdp_fleet::curves::write_training_plots(&rows, &plots)?;
    println!(
        "run finished in {:.0} s: metrics in {}, curves in {}, checkpoints in {}",
        finished.seconds,
        run.metrics().display(),
        plots.display(),
        run.checkpoints().display()
    );
    Ok(())
}
