//! One post-training run (docs/ARCHITECTURE.md): its config and presets ([`config`]), the
//! run folder ([`folder`]), its training curves ([`curves`]), the two process entry points ([`process`]) and the launcher
//! that starts and supervises them ([`supervisor`]), and the launcher of an actor host that
//! joins a run on another machine ([`remote`]). The `xnavdp` binary only parses
//! arguments and calls these.
//!
//! Run folder `runs/NAME/`: `config.toml` (everything, editable before `--resume`),
//! `run.json` (the run id), `metrics.jsonl` (one line per round), `checkpoints/`, `logs/`
//! (one file per process), `actors/actor-I.jsonl` (each incarnation's summary),
//! `learner.json` and `plots/` (training curves, written when the run ends); with actors on
//! other hosts, `gateway.jsonl` (each gateway life's counters).

pub mod config;
pub mod curves;
pub mod error;
pub mod folder;
pub mod process;
pub mod remote;
pub mod supervisor;

pub use config::{Conditioning, SHIPPED_CHECKPOINT, SceneOrder, TrainConfig};
pub use error::FleetError;
pub use folder::RunFolder;
pub use remote::{ActorHost, run_actor_host};
pub use supervisor::{Finished, supervise};
pub use xnavdp_gateway::bench as gateway_bench;

use xnavdp_scenes::bench::Figure;

/// `xnavdp bench gateway`: transitions through a host's gateway over Zenoh, and a weight
/// broadcast's latency through it, each against iceoryx2 alone in the same run.
pub fn gateway_figures(seconds: f64) -> Result<Vec<Figure>, xnavdp_gateway::GatewayError> {
    let t = gateway_bench::throughput(seconds)?;
    Ok(vec![
        Figure::new(
            &format!(
                "transitions through the gateway (Zenoh, loopback TCP, {} B each)",
                t.wire_bytes
            ),
            t.gateway,
            "/s",
            "iceoryx2 alone",
            t.iceoryx2,
        ),
        Figure::new(
            &format!(
                "weight broadcast through the gateway ({} B, publish to a network copy)",
                gateway_bench::BLOB_BYTES
            ),
            t.broadcast_gateway_s * 1e3,
            "ms",
            "iceoryx2 alone, publish to a subscriber's copy",
            t.broadcast_iceoryx2_s * 1e3,
        ),
    ])
}
