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

/// The checkpoint metadata key that switches the ft path's embodiment memory token on.
pub const EMBODIMENT_TOKEN_KEY: &str = "embodiment_token";

/// Builds the policy a checkpoint describes on the CPU and loads its policy tensors (every
/// part of the model must be present; other parts such as `critic` are left to their owners).
///
/// The embodiment memory token stays off unless the checkpoint says `embodiment_token = on`:
/// an untrained token changes the ft path (with zero FiLM and delta the ft path equals the
/// base only without it), and on the shipped checkpoint it moves the samples' end points
/// 1.18 m from the labels instead of 0.76 m. RL training that learns the token turns it on.
pub fn load_policy(path: &Path) -> Result<Policy, LoadError> {
    let meta = checkpoint::read_meta(path)?;
    let config: PolicyConfig =
        serde_json::from_str(&meta.model_config).map_err(|source| LoadError::Config {
            path: path.to_path_buf(),
            source,
        })?;
    let mut policy = Policy::new(config, &Device::Cpu)?;
    policy.set_embodiment_token(
        meta.extra
            .get(EMBODIMENT_TOKEN_KEY)
            .is_some_and(|v| v == "on"),
    );
    let parts: Vec<&str> = crate::model::Part::ALL
        .iter()
        .map(|p| p.prefix().trim_end_matches('.'))
        .collect();
    checkpoint::load_parts_into(path, policy.varmap(), &parts)?;
    Ok(policy)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::BTreeMap;

    #[test]
    fn the_embodiment_token_is_off_unless_the_checkpoint_turns_it_on() {
        let config = PolicyConfig::tiny();
        let policy = Policy::new(config.clone(), &Device::Cpu).unwrap();
        let dir = tempfile::tempdir().unwrap();
        let json = serde_json::to_string(&config).unwrap();
        let plain = dir.path().join("plain.safetensors");
        checkpoint::save_varmap(&plain, policy.varmap(), &json, &BTreeMap::new()).unwrap();
        assert!(!load_policy(&plain).unwrap().embodiment_token());
        let on = dir.path().join("on.safetensors");
        let extra = BTreeMap::from([(EMBODIMENT_TOKEN_KEY.to_string(), "on".to_string())]);
        checkpoint::save_varmap(&on, policy.varmap(), &json, &extra).unwrap();
        assert!(load_policy(&on).unwrap().embodiment_token());
    }
}
