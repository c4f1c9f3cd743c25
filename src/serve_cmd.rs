//! `xnavdp serve`: the NavDP-compatible HTTP inference server.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::Arc;

use anyhow::{Context, Result, bail};
use clap::Args;
use xnavdp_deploy::rtc::RtcConfig;
use xnavdp_deploy::server::{Server, ServerConfig, serve};
use xnavdp_env::embodiment::Embodiment;
use xnavdp_policy::load::load_policy;
use xnavdp_scenes::RobotId;
use xnavdp_scenes::virtual_camera::VirtualMount;

#[derive(Args)]
pub struct ServeArgs {
    /// The policy checkpoint to serve.
    #[arg(long)]
    checkpoint: PathBuf,
    /// Address to listen on; loopback unless you mean otherwise (port 0 picks a free one).
    #[arg(long, default_value = "127.0.0.1:8888")]
    bind: SocketAddr,
    /// The embodiment when a reset names none (id or wheeled, quadruped, humanoid).
    #[arg(long, default_value = "dingo")]
    robot: RobotId,
    /// Candidates per state (N of all_trajectory).
    #[arg(long, default_value_t = 8)]
    candidates: usize,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// No RTC guidance, even where a request carries state_data.
    #[arg(long)]
    no_rtc: bool,
    /// `ROBOT=M`: that robot's policy sees through a virtual camera M m forward of its base
    /// (the real camera's height and pitch), drawn from its recent depth images placed by
    /// the requests' `state_data` (docs/METHOD.md, "Virtual camera"), e.g. `dingo=0.0`;
    /// `ROBOT=off`: through the robot's own camera. Overrides the embodiment's
    /// `camera.virtual_forward_m` (Dingo's is 0.0). Repeatable, one per robot.
    #[arg(long, value_name = "ROBOT=M|off")]
    virtual_camera: Vec<VirtualMount>,
    /// Largest request body (MiB).
    #[arg(long, default_value_t = 32)]
    max_body_mib: usize,
    /// No line per request on stderr.
    #[arg(long)]
    quiet: bool,
}

pub fn run(args: ServeArgs) -> Result<()> {
    if args.candidates == 0 || args.max_body_mib == 0 {
        bail!("--candidates and --max-body-mib must be at least 1");
    }
    let policy = load_policy(&args.checkpoint)?;
    let config = ServerConfig {
        robot: args.robot,
        candidates: args.candidates,
        seed: args.seed,
        rtc: (!args.no_rtc).then(RtcConfig::default),
        virtual_camera: args.virtual_camera.clone(),
        max_body_bytes: args.max_body_mib << 20,
        log_requests: !args.quiet,
        ..ServerConfig::default()
    };
    let server = Arc::new(Server::new(policy, config)?);
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .context("starting the async runtime")?;
    runtime.block_on(async move {
        let listener = tokio::net::TcpListener::bind(args.bind)
            .await
            .with_context(|| format!("binding {}", args.bind))?;
        let addr = listener.local_addr()?;
        if !addr.ip().is_loopback() {
            eprintln!(
                "warning: listening on {addr}, reachable from other machines (no authentication)"
            );
        }
        println!("listening on http://{addr}");
        eprintln!(
            "serving {} for {} with {} candidates{}; Ctrl-C stops",
            args.checkpoint.display(),
            args.robot.as_str(),
            args.candidates,
            if args.no_rtc {
                ""
            } else {
                ", RTC guidance where state_data is sent"
            }
        );
        for robot in RobotId::ALL {
            let e = Embodiment::builtin(robot).seen_through(&args.virtual_camera);
            if let Some(m) = e.camera.virtual_forward_m {
                eprintln!(
                    "{}'s policy sees a virtual camera {m} m forward of its base",
                    robot.as_str()
                );
            }
        }
        serve(listener, server, shutdown_signal()).await?;
        eprintln!("server stopped");
        Ok(())
    })
}

/// Ctrl-C or SIGTERM.
async fn shutdown_signal() {
    let interrupt = async {
        let _ = tokio::signal::ctrl_c().await;
    };
    #[cfg(unix)]
    let terminate = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(_) => std::future::pending::<()>().await,
        }
    };
    #[cfg(not(unix))]
    let terminate = std::future::pending::<()>();
    tokio::select! {
        () = interrupt => {},
        () = terminate => {},
    }
}
