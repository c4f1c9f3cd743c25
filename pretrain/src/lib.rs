//! One pretraining run of the diffusion policy (docs/METHOD.md, "Pretraining" and
//! "DAgger"): the config and its presets ([`config`]), the run's files ([`files`]) and the
//! round loop ([`run`]) and its curves ([`curves`]); what the command's flags set
//! ([`flags`]); the refit of a base's filtering score on
//! its own samples ([`score_fit`]). `xnavdp pretrain` parses arguments and
//! shows progress.
//!
//! Files, for `--out OUT.safetensors`: the checkpoint, the expert data
//! `OUT.data.safetensors`, `OUT.loss.csv` and `OUT.rounds.csv`, and `OUT.pretrain/` with
//! each round's data shard, policy, optimiser state and `state.json`, and the last resume
//! point of an unfinished round (`resume-SSSSSS.*`, at least every `resume_every_s`).

pub mod config;
pub mod curves;
pub mod error;
pub mod files;
pub mod flags;
pub mod run;
pub mod score_fit;

pub use config::{Partial, RunConfig, RunState};
pub use error::RunError;
pub use files::RunFiles;
pub use flags::Flags;
pub use run::{Report, Step, Summary, run};
