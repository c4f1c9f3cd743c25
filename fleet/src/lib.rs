//! One post-training run (docs/ARCHITECTURE.md): its config and presets ([`config`]), the
//! run folder ([`folder`]), its training curves ([`curves`]), the two process entry points ([`process`]) and the launcher
//! that starts and supervises them ([`supervisor`]). The `xnavdp` binary only parses
//! arguments and calls these.
//!
//! Run folder `runs/NAME/`: `config.toml` (everything, editable before `--resume`),
//! `run.json` (the run id), `metrics.jsonl` (one line per round), `checkpoints/`, `logs/`
//! (one file per process), `actors/actor-I.jsonl` (each incarnation's summary),
//! `learner.json` and `plots/` (training curves, written when the run ends).

pub mod config;
pub mod curves;
pub mod error;
pub mod folder;
pub mod process;
pub mod supervisor;

pub use config::{Conditioning, SHIPPED_CHECKPOINT, SceneOrder, TrainConfig};
pub use error::FleetError;
pub use folder::RunFolder;
pub use supervisor::{Finished, supervise};
