//! The learner's update rule: what one round does with the shards. The rule owns its
//! optimisers, so a checkpoint stores and restores it as a whole. [`CriticTd`] is the
//! critics' TD update alone (issue 5); the GQRM actor update is the next rule.

use candle_core::Tensor;
use rand_chacha::ChaCha8Rng;
use xnavdp_policy::config::PolicyError;
use xnavdp_policy::critic::TwinCritic;
use xnavdp_policy::model::Policy;

use crate::critic_update::{CriticConfig, TdStats, critic_updates};
use crate::optim::{Adam, AdamConfig};
use crate::replay::Shard;

/// One learner round's update rule.
pub trait UpdateRule {
    /// Its name in logs and checkpoints.
    fn name(&self) -> &'static str;
    /// `updates` updates over the shards that may be sampled; `None` when none can be.
    fn round(
        &mut self,
        policy: &Policy,
        critic: &TwinCritic,
        shards: &[&Shard],
        updates: usize,
        rng: &mut ChaCha8Rng,
    ) -> Result<Option<TdStats>, PolicyError>;
    /// Optimiser updates taken so far.
    fn updates(&self) -> u64;
    /// The optimiser state as named tensors (under `prefix`).
    fn state(&self, prefix: &str) -> Vec<(String, Tensor)>;
    /// Restores [`UpdateRule::state`] and the update count.
    fn load_state(
        &mut self,
        tensors: &[(String, Tensor)],
        prefix: &str,
        updates: u64,
    ) -> Result<(), String>;
}

/// The critics' TD update (REFERENCE §3) with its Adam.
pub struct CriticTd {
    opt: Adam,
    config: CriticConfig,
}

impl CriticTd {
    pub fn new(critic: &TwinCritic, config: CriticConfig) -> Result<CriticTd, PolicyError> {
        Ok(CriticTd {
            opt: Adam::new(critic.trainable_vars()?, AdamConfig::default())?,
            config,
        })
    }
}

impl UpdateRule for CriticTd {
    fn name(&self) -> &'static str {
        "critic-td"
    }

    fn round(
        &mut self,
        policy: &Policy,
        critic: &TwinCritic,
        shards: &[&Shard],
        updates: usize,
        rng: &mut ChaCha8Rng,
    ) -> Result<Option<TdStats>, PolicyError> {
        critic_updates(
            policy,
            critic,
            &mut self.opt,
            shards,
            updates,
            &self.config,
            rng,
        )
    }

    fn updates(&self) -> u64 {
        self.opt.steps()
    }

    fn state(&self, prefix: &str) -> Vec<(String, Tensor)> {
        self.opt.state(prefix).0
    }

    fn load_state(
        &mut self,
        tensors: &[(String, Tensor)],
        prefix: &str,
        updates: u64,
    ) -> Result<(), String> {
        self.opt.load_state(tensors, prefix, updates)
    }
}
