//! `xnavdp`: the command line. Thin on purpose: it parses arguments and calls the crates.

mod bench_cmd;
mod env_cmd;
mod eval_cmd;
mod pretrain_cmd;
mod progress;
mod replay_cmd;
mod scenes_cmd;
mod score_cmd;
mod serve_cmd;
mod train_cmd;

use std::io::IsTerminal;
use std::process::ExitCode;

use clap::{Parser, Subcommand};
use tracing_subscriber::EnvFilter;

#[derive(Parser)]
#[command(
    name = "xnavdp",
    version,
    about = "RL post-training of a navigation diffusion policy across robot embodiments"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Procedural scenes: generate the split, draw, export/import ROS maps, plan A* paths.
    #[command(subcommand)]
    Scenes(scenes_cmd::ScenesCommand),
    /// The navigation environment: run the A* oracle through the full control stack.
    #[command(subcommand)]
    Env(env_cmd::EnvCommand),
    /// Solve the tracking MPC for one chunk.
    Mpc(env_cmd::MpcArgs),
    /// Imitation pretraining of the diffusion policy from the A* oracle.
    Pretrain(pretrain_cmd::PretrainArgs),
    /// The RL post-training run: a learner and a fleet of actor processes.
    Train(train_cmd::TrainArgs),
    /// Actor processes on another host that join a `train --listen` run over the network.
    Actors(train_cmd::ActorsArgs),
    /// One actor process (normally started by `train`).
    Actor(train_cmd::ActorArgs),
    /// A host's gateway between its shared memory and the network (started by `train
    /// --listen` and by `actors`).
    #[command(hide = true)]
    Gateway(train_cmd::GatewayArgs),
    /// The learner process (normally started by `train`).
    Learner(train_cmd::LearnerArgs),
    /// Closed-loop SR/SPL on held-out scenes for all three robots.
    Eval(eval_cmd::EvalArgs),
    /// Does a run's critic rank chunks by their path progress? (oracle rollouts)
    ProbeCritic(eval_cmd::ProbeArgs),
    /// Refit a base's filtering score on its own samples, labelled on the map.
    FitScore(score_cmd::ScoreArgs),
    /// Inspect MCAP replay dumps.
    #[command(subcommand)]
    Replay(replay_cmd::ReplayCommand),
    /// A NavDP-compatible HTTP inference server.
    Serve(serve_cmd::ServeArgs),
    /// Performance figures as JSON and a table.
    Bench(bench_cmd::BenchArgs),
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    init_logging();
    // iceoryx2 warns on every start that it runs without a config file: we want its defaults.
    iceoryx2::prelude::set_log_level(iceoryx2::prelude::LogLevel::Error);
    let result = match cli.command {
        Command::Scenes(cmd) => scenes_cmd::run(cmd),
        Command::Bench(args) => bench_cmd::bench(args),
        Command::Env(cmd) => env_cmd::run(cmd),
        Command::Mpc(args) => env_cmd::mpc(args),
        Command::Pretrain(args) => pretrain_cmd::run(args),
        Command::Train(args) => train_cmd::train(args),
        Command::Actors(args) => train_cmd::actors(args),
        Command::Actor(args) => train_cmd::actor(args),
        Command::Gateway(args) => train_cmd::gateway(args),
        Command::Learner(args) => train_cmd::learner(args),
        Command::Eval(args) => eval_cmd::run(args),
        Command::ProbeCritic(args) => eval_cmd::probe(args),
        Command::FitScore(args) => score_cmd::run(args),
        Command::Replay(cmd) => replay_cmd::run(cmd),
        Command::Serve(args) => serve_cmd::run(args),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {}", describe(&e));
            ExitCode::FAILURE
        }
    }
}

/// Our crates at `info`, the libraries (Zenoh's sessions and links among them) at `warn`.
const DEFAULT_LOG: &str = "warn,xnavdp=info,xnavdp_actor=info,xnavdp_deploy=info,\
xnavdp_env=info,xnavdp_fleet=info,xnavdp_gateway=info,xnavdp_learner=info,xnavdp_plots=info,\
xnavdp_policy=info,xnavdp_pretrain=info,xnavdp_scenes=info,xnavdp_shm_protocol=info";

/// Diagnostics go through `tracing` to stderr, which the launcher points at one file per
/// process under `RUN/logs/`. `XNAVDP_LOG` sets the filter (`debug`, `warn`,
/// `xnavdp_learner=debug`, …); the default is [`DEFAULT_LOG`].
fn init_logging() {
    let filter = match std::env::var("XNAVDP_LOG") {
        Err(_) => EnvFilter::new(DEFAULT_LOG),
        Ok(spec) => EnvFilter::try_new(&spec).unwrap_or_else(|e| {
            eprintln!("warning: XNAVDP_LOG={spec:?} is not a log filter ({e}); using the default");
            EnvFilter::new(DEFAULT_LOG)
        }),
    };
    tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_ansi(std::io::stderr().is_terminal())
        .with_target(false)
        .init();
}

/// The error and its causes, joined by ": ", leaving out a cause that the message before it
/// already quotes (library errors often print their source themselves).
fn describe(e: &anyhow::Error) -> String {
    let mut out = String::new();
    for cause in e.chain() {
        let text = cause.to_string();
        if out.contains(&text) {
            continue;
        }
        if !out.is_empty() {
            out.push_str(": ");
        }
        out.push_str(&text);
    }
    out
}
