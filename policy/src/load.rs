//! Loading a policy from a checkpoint written by `xnavdp pretrain` or a training run.

use std::path::{Path, PathBuf};

use candle_core::Device;

use crate::checkpoint::{self, CheckpointError};
use crate::config::{PolicyConfig, PolicyError};
use crate::critic::TwinCritic;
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
    #[error("{}: the model config says {what}, but {tensor} is {}", .path.display(), describe_shape(.found))]
    Mismatch {
        path: PathBuf,
        what: String,
        tensor: String,
        found: Option<Vec<usize>>,
    },
}

fn describe_shape(shape: &Option<Vec<usize>>) -> String {
    match shape {
        Some(dims) => format!("stored as {dims:?}"),
        None => "not in the file".to_string(),
    }
}

/// The checkpoint metadata key that switches the ft path's embodiment memory token on.
pub const EMBODIMENT_TOKEN_KEY: &str = "embodiment_token";

/// A checkpoint's metadata and the model config it names, checked against the stored shapes
/// before anything is allocated: a header that claims a far larger model than its tensors
/// would otherwise make the loader build that model first.
/// A checkpoint's metadata and model config, from its header alone, checked against the
/// shapes of its tensors (nothing is built or read beyond the header).
pub fn read_model_config(
    path: &Path,
) -> Result<(checkpoint::CheckpointMeta, PolicyConfig), LoadError> {
    let meta = checkpoint::read_meta(path)?;
    let config: PolicyConfig =
        serde_json::from_str(&meta.model_config).map_err(|source| LoadError::Config {
            path: path.to_path_buf(),
            source,
        })?;
    config.validate()?;
    let c = &config;
    // (what the config says, the tensor that shows it, the shape it must have; None: absent)
    let expected = [
        (
            format!("d_model {}", c.d_model),
            "time.fc2.weight".to_string(),
            Some(vec![c.d_model, c.d_model]),
        ),
        (
            format!("action_dim {}", c.action_dim),
            "base.head.weight".to_string(),
            Some(vec![c.action_dim, c.d_model]),
        ),
        (
            format!("horizon {}", c.horizon),
            "score.pos".to_string(),
            Some(vec![c.horizon, c.d_model]),
        ),
        (
            format!(
                "obs_tokens {} over a {}x{} image",
                c.obs_tokens, c.depth_width, c.depth_height
            ),
            "encoder.pool.weight".to_string(),
            Some(vec![c.obs_tokens, c.encoder_positions()]),
        ),
        (
            format!("ff {} in {} decoder layers", c.ff, c.decoder_layers),
            format!("base.layers.{}.ff.fc1.weight", c.decoder_layers - 1),
            Some(vec![c.ff, c.d_model]),
        ),
        (
            format!("{} decoder layers", c.decoder_layers),
            format!("base.layers.{}.ff.fc1.weight", c.decoder_layers),
            None,
        ),
        (
            format!(
                "{} embodiments of width {}",
                c.embodiments, c.embodiment_dim
            ),
            "embodiment.table.weight".to_string(),
            Some(vec![c.embodiments, c.embodiment_dim]),
        ),
    ];
    for (what, tensor, want) in expected {
        let found = meta.shapes.get(&tensor).cloned();
        if found != want {
            return Err(LoadError::Mismatch {
                path: path.to_path_buf(),
                what,
                tensor,
                found,
            });
        }
    }
    Ok((meta, config))
}

/// Builds the policy a checkpoint describes on the CPU and loads its policy tensors (every
/// part of the model must be present; other parts such as `critic` are left to their owners).
///
/// The embodiment memory token stays off unless the checkpoint says `embodiment_token = on`:
/// an untrained token changes the ft path (with zero FiLM and delta the ft path equals the
/// base only without it), and on the shipped checkpoint it moves the samples' end points
/// 1.18 m from the labels instead of 0.76 m. Only the soft-prompt conditioning, which trains
/// the token, writes `embodiment_token = on`.
pub fn load_policy(path: &Path) -> Result<Policy, LoadError> {
    let (meta, config) = read_model_config(path)?;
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

/// The critic of a training run's checkpoint (with the cost-to-go input when its tensors
/// have one), for `policy`'s config; `None` for a checkpoint without one (a pretrained base).
pub fn load_critic(path: &Path, policy: &Policy) -> Result<Option<TwinCritic>, LoadError> {
    let meta = checkpoint::read_meta(path)?;
    if !meta.parts.iter().any(|p| p == "critic") {
        return Ok(None);
    }
    let privileged = TwinCritic::names_read_cost_to_go(meta.shapes.keys().map(String::as_str));
    let critic = TwinCritic::build(policy.config(), privileged, 0, policy.device())?;
    checkpoint::load_parts_into(path, critic.varmap(), &["critic"])?;
    Ok(Some(critic))
}

/// Writes `src` as the "soft-prompt concat" variant of the paper's embodiment ablation to
/// `dst`: the same encoder, decoders, goal and time layers, z_e and memory-token projection,
/// no delta MLP and no FiLM, and the memory token switched on (it is the variant's only
/// embodiment input). Only the policy's parts are written.
pub fn write_soft_prompt_variant(src: &Path, dst: &Path) -> Result<(), LoadError> {
    let (_, config) = read_model_config(src)?;
    let config = PolicyConfig {
        soft_prompt_only: true,
        ..config
    };
    let policy = Policy::new(config.clone(), &Device::Cpu)?;
    let (_, tensors) = checkpoint::load(src, &Device::Cpu)?;
    let by_name: std::collections::HashMap<&str, &candle_core::Tensor> =
        tensors.iter().map(|(n, t)| (n.as_str(), t)).collect();
    {
        let vars = policy
            .varmap()
            .data()
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        for (name, var) in vars.iter() {
            let tensor = by_name
                .get(name.as_str())
                .ok_or_else(|| CheckpointError::Malformed {
                    path: src.to_path_buf(),
                    reason: format!("has no tensor {name:?}"),
                })?;
            var.set(tensor).map_err(|e| CheckpointError::Malformed {
                path: src.to_path_buf(),
                reason: format!("tensor {name:?}: {e}"),
            })?;
        }
    }
    let json = serde_json::to_string(&config).map_err(|source| LoadError::Config {
        path: src.to_path_buf(),
        source,
    })?;
    let extra =
        std::collections::BTreeMap::from([(EMBODIMENT_TOKEN_KEY.to_string(), "on".to_string())]);
    checkpoint::save_varmap(dst, policy.varmap(), &json, &extra)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::BTreeMap;

    #[test]
    fn a_header_that_claims_another_model_than_its_tensors_is_refused_before_building_it() {
        let config = PolicyConfig::tiny();
        let policy = Policy::new(config.clone(), &Device::Cpu).unwrap();
        let dir = tempfile::tempdir().unwrap();
        let save = |name: &str, claimed: &PolicyConfig| {
            let path = dir.path().join(name);
            let json = serde_json::to_string(claimed).unwrap();
            checkpoint::save_varmap(&path, policy.varmap(), &json, &BTreeMap::new()).unwrap();
            path
        };
        assert!(load_policy(&save("ok.safetensors", &config)).is_ok());
        // The 7 GB header of the fault report: it must fail on the shapes, not on memory.
        let huge = PolicyConfig {
            d_model: 8192,
            ff: 65_536,
            ..config.clone()
        };
        let claims = [
            (huge, "d_model 8192"),
            (
                PolicyConfig {
                    decoder_layers: config.decoder_layers + 1,
                    ..config.clone()
                },
                "decoder layers",
            ),
            (
                PolicyConfig {
                    ff: 2 * config.ff,
                    ..config.clone()
                },
                "ff",
            ),
            (
                PolicyConfig {
                    obs_tokens: 64,
                    ..config.clone()
                },
                "obs_tokens 64",
            ),
            (
                PolicyConfig {
                    embodiments: 300,
                    ..config.clone()
                },
                "300 embodiments",
            ),
        ];
        for (i, (claimed, says)) in claims.iter().enumerate() {
            let path = save(&format!("claim-{i}.safetensors"), claimed);
            let Err(e) = load_policy(&path) else {
                panic!("the header claiming {says} loaded");
            };
            let e = e.to_string();
            assert!(e.contains(says) && e.contains("claim-"), "{e}");
        }
    }

    #[test]
    fn the_soft_prompt_variant_keeps_every_shared_tensor_and_drops_delta_and_film() {
        let config = PolicyConfig::tiny();
        let full = Policy::new(config.clone(), &Device::Cpu).unwrap();
        let dir = tempfile::tempdir().unwrap();
        let (src, dst) = (
            dir.path().join("full.safetensors"),
            dir.path().join("soft.safetensors"),
        );
        let json = serde_json::to_string(&config).unwrap();
        checkpoint::save_varmap(&src, full.varmap(), &json, &BTreeMap::new()).unwrap();
        write_soft_prompt_variant(&src, &dst).unwrap();
        let soft = load_policy(&dst).unwrap();
        assert!(soft.config().soft_prompt_only && soft.embodiment_token());
        let (_, a) = checkpoint::load(&src, &Device::Cpu).unwrap();
        let (_, b) = checkpoint::load(&dst, &Device::Cpu).unwrap();
        let a: BTreeMap<_, _> = a.into_iter().collect();
        assert!(a.keys().any(|k| k.starts_with("embodiment.film")));
        assert_eq!(
            b.len() + 3 * 2,
            a.len(),
            "delta fc1, fc2 and film, weight and bias each"
        );
        for (name, t) in &b {
            assert!(!name.starts_with("embodiment.film") && !name.starts_with("embodiment.delta"));
            let diff = (t - &a[name]).unwrap().abs().unwrap().sum_all().unwrap();
            assert_eq!(diff.to_scalar::<f32>().unwrap(), 0.0, "{name}");
        }
        let broken = dir.path().join("broken.safetensors");
        std::fs::write(&broken, b"not a checkpoint").unwrap();
        let e = write_soft_prompt_variant(&broken, &dst)
            .unwrap_err()
            .to_string();
        assert!(e.contains("broken.safetensors"), "{e}");
    }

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
