//! Loading a policy from a checkpoint written by `xnavdp pretrain` or a training run.

use std::path::{Path, PathBuf};

use candle_core::Device;

use crate::checkpoint::{self, CheckpointError};
use crate::config::{PolicyConfig, PolicyError};
use crate::model::Policy;

#[derive(Debug, thiserror::Error)]
pub enum LoadError {
    #[error(transparent)]
    Checkpoint(#[from] CheckpointError),
    #[error(transparent)]
    Policy(#[from] PolicyError),
    #[error("{path}: the model config in the checkpoint does not parse: {source}")]
    Config {
        path: PathBuf,
        source: serde_json::Error,
    },
}

/// Builds the policy a checkpoint describes on the CPU and loads its policy tensors (every
/// part of the model must be present; other parts such as `critic` are left to their owners).
pub fn load_policy(path: &Path) -> Result<Policy, LoadError> {
    let meta = checkpoint::read_meta(path)?;
    let config: PolicyConfig =
        serde_json::from_str(&meta.model_config).map_err(|source| LoadError::Config {
            path: path.to_path_buf(),
            source,
        })?;
    let policy = Policy::new(config, &Device::Cpu)?;
    let parts: Vec<&str> = crate::model::Part::ALL
        .iter()
        .map(|p| p.prefix().trim_end_matches('.'))
        .collect();
    checkpoint::load_parts_into(path, policy.varmap(), &parts)?;
    Ok(policy)
}
