//! The diffusion policy as an evaluation planner: the "NavDP" row of the tables.

use std::path::Path;
use std::sync::Arc;

use candle_core::{Device, Tensor};
use xnavdp_actor::env::{EnvError, VecEnv};
use xnavdp_policy::checkpoint::{self, CheckpointError};
use xnavdp_policy::config::{PolicyConfig, PolicyError};
use xnavdp_policy::model::Policy;
use xnavdp_policy::sample::sample;
use xnavdp_scenes::RobotId;

use crate::eval::Planner;

#[derive(Debug, thiserror::Error)]
pub enum LoadError {
    #[error(transparent)]
    Checkpoint(#[from] CheckpointError),
    #[error(transparent)]
    Policy(#[from] PolicyError),
    #[error("{path}: the model config in the checkpoint does not parse: {source}")]
    Config {
        path: std::path::PathBuf,
        source: serde_json::Error,
    },
}

/// Loads a checkpoint written by `xnavdp pretrain` (or later training) onto the CPU.
pub fn load_policy(path: &Path) -> Result<Policy, LoadError> {
    let meta = checkpoint::read_meta(path)?;
    let config: PolicyConfig =
        serde_json::from_str(&meta.model_config).map_err(|source| LoadError::Config {
            path: path.to_path_buf(),
            source,
        })?;
    let policy = Policy::new(config, &Device::Cpu)?;
    checkpoint::load_into(path, policy.varmap(), &["base"])?;
    Ok(policy)
}

/// The embodiment index the policy's embedding table uses.
fn embodiment_index(robot: RobotId) -> u32 {
    match robot {
        RobotId::Dingo => 0,
        RobotId::Go2 => 1,
        RobotId::G1 => 2,
    }
}

/// Samples `candidates` goal-conditioned chunks per env and executes the first. Choosing
/// among them by a learned score (NavDP's filtering critic) is not built yet, so this is
/// the policy without selection.
pub struct PolicyPlanner {
    policy: Arc<Policy>,
    candidates: usize,
    seed: u64,
    calls: u64,
}

impl PolicyPlanner {
    pub fn new(policy: Policy, candidates: usize, seed: u64) -> PolicyPlanner {
        PolicyPlanner {
            policy: Arc::new(policy),
            candidates: candidates.max(1),
            seed,
            calls: 0,
        }
    }
}

fn env_err(e: impl std::fmt::Display) -> EnvError {
    EnvError::Config(format!("policy: {e}"))
}

impl Planner for PolicyPlanner {
    fn fork(&self) -> Box<dyn Planner> {
        Box::new(PolicyPlanner {
            policy: self.policy.clone(),
            candidates: self.candidates,
            seed: self.seed,
            calls: 0,
        })
    }

    fn needs_depth(&self) -> bool {
        true
    }

    fn plan(&mut self, env: &VecEnv) -> Result<Vec<Vec<[f64; 2]>>, EnvError> {
        let obs = env.observations();
        let c = self.policy.config();
        let (w, h) = (c.depth_width, c.depth_height);
        if let Some(o) = obs
            .iter()
            .find(|o| (o.width as usize, o.height as usize) != (w, h))
        {
            return Err(env_err(format!(
                "the robot's camera is {}x{}, the policy's {w}x{h}",
                o.width, o.height
            )));
        }
        let b = obs.len();
        let depth: Vec<f32> = obs.iter().flat_map(|o| o.depth.iter().copied()).collect();
        let goals: Vec<f32> = obs.iter().flat_map(|o| o.goal).collect();
        let ids: Vec<u32> = obs.iter().map(|o| embodiment_index(o.embodiment)).collect();
        let device = self.policy.device();
        let depth = Tensor::from_vec(depth, (b, 1, h, w), device).map_err(env_err)?;
        let goals = Tensor::from_vec(goals, (b, 2), device).map_err(env_err)?;
        self.calls += 1;
        let seed = self.seed.wrapping_mul(1_000_003).wrapping_add(self.calls);
        let samples = sample(&self.policy, &depth, &goals, &ids, self.candidates, 0, seed)
            .map_err(env_err)?;
        let first = samples
            .goal
            .narrow(1, 0, 1)
            .and_then(|t| t.squeeze(1))
            .map_err(env_err)?;
        let chunks: Vec<Vec<Vec<f32>>> = first.to_vec3().map_err(env_err)?;
        Ok(chunks
            .into_iter()
            .map(|chunk| {
                chunk
                    .into_iter()
                    .map(|p| [f64::from(p[0]), f64::from(p[1])])
                    .collect()
            })
            .collect())
    }
}
