//! `xnavdp bench`: every crate's performance figures as a table and JSON.

use std::path::PathBuf;

use anyhow::{Result, bail};
use clap::Args;

use xnavdp_scenes::files::write_file;

#[derive(Args)]
pub struct BenchArgs {
    /// `ipc`: only the transport figures (iceoryx2 against memcpy and a Unix socket);
    /// `serve`: only the inference server's (HTTP against the same decision in-process);
    /// `network`: only the networks' (sampling and training against a matmul); `env`: only
    /// the control stack's and the environment's (MPC, physics, depth, virtual camera);
    /// `gateway`: transitions through a host's gateway over Zenoh against iceoryx2 alone.
    what: Option<String>,
    /// The checkpoint the `serve` figures load.
    #[arg(long, default_value = "checkpoints/navdp-tiny.safetensors")]
    checkpoint: PathBuf,
    /// Also write the figures as JSON here.
    #[arg(long)]
    json: Option<PathBuf>,
    /// Seconds spent on each figure.
    #[arg(long, default_value_t = 2.0)]
    seconds: f64,
}

pub fn bench(args: BenchArgs) -> Result<()> {
    if !(args.seconds.is_finite() && args.seconds > 0.0) {
        bail!("--seconds must be positive, got {}", args.seconds);
    }
    let figures = match args.what.as_deref() {
        Some("ipc") => {
            xnavdp_learner::bench::ipc_figures(args.seconds).map_err(anyhow::Error::msg)?
        }
        Some("serve") => xnavdp_deploy::server::bench::figures(&args.checkpoint, args.seconds)
            .map_err(anyhow::Error::msg)?,
        Some("network") => single_thread(|| xnavdp_learner::bench::network_figures(args.seconds))?,
        Some("env") => xnavdp_env::bench::run(args.seconds),
        Some("gateway") => xnavdp_fleet::gateway_figures(args.seconds)?,
        Some(what) => bail!(
            "unknown benchmark `{what}` (expected ipc, serve, network, env, gateway, or nothing for all figures)"
        ),
        None => {
            eprintln!("measuring, about {:.0} s per figure…", args.seconds);
            let mut figures = xnavdp_scenes::bench::run(args.seconds);
            figures.extend(xnavdp_env::bench::run(args.seconds));
            figures.extend(single_thread(|| {
                xnavdp_learner::bench::network_figures(args.seconds)
            })?);
            figures
        }
    };
    println!("{}", xnavdp_scenes::bench::table(&figures));
    if let Some(path) = args.json {
        write_file(&path, &serde_json::to_string_pretty(&figures)?)?;
        println!("wrote {}", path.display());
    }
    Ok(())
}

/// Runs `f` on a one-thread pool, as the other figures: the actors run one env loop per core.
fn single_thread<T>(
    f: impl FnOnce() -> Result<T, xnavdp_learner::pretrain::PretrainError> + Send,
) -> Result<T>
where
    T: Send,
{
    let pool = rayon::ThreadPoolBuilder::new().num_threads(1).build()?;
    Ok(pool.install(f)?)
}
