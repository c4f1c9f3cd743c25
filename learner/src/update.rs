//! The learner's update rule: what one round does with the shards. The rule owns its
//! optimisers, so a checkpoint stores and restores it as a whole. [`Gqrm`] is the paper's
//! schedule (docs/METHOD.md §3): critic updates on every update, after `critic_only_updates` an
//! actor update (GQRM, DPMD-original or SFT) after every `actor_every`-th.

use candle_core::{Device, Tensor};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;
use xnavdp_policy::config::PolicyError;
use xnavdp_policy::critic::TwinCritic;
use xnavdp_policy::model::Policy;
use xnavdp_policy::perturb::PerturbConfig;

use crate::critic_update::{CriticConfig, TdStats, critic_updates};
use crate::gqrm::{ActorStats, ActorUpdate, GqrmConfig};
use crate::optim::{Adam, AdamConfig};
use crate::replay::Shard;

/// What one round measured.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct RoundStats {
    /// Means over the round's critic updates.
    pub critic: TdStats,
    /// Means over its actor updates; `None` in the critic-only warm-up.
    pub actor: Option<ActorStats>,
}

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
    ) -> Result<Option<RoundStats>, PolicyError>;
    /// Critic updates taken so far.
    fn updates(&self) -> u64;
    /// Actor updates taken so far (0 during the critic-only warm-up).
    fn actor_updates(&self) -> u64;
    /// The optimisers' state as named tensors (under `prefix`).
    fn state(&self, prefix: &str) -> Result<Vec<(String, Tensor)>, PolicyError>;
    /// Restores [`UpdateRule::state`] and the update count.
    fn load_state(
        &mut self,
        tensors: &[(String, Tensor)],
        prefix: &str,
        updates: u64,
    ) -> Result<(), String>;
}

/// Critic TD updates with the actor update of `config.method` interleaved.
pub struct Gqrm {
    critic_opt: Adam,
    critic_config: CriticConfig,
    actor: ActorUpdate,
}

impl Gqrm {
    pub fn new(
        policy: &Policy,
        critic: &TwinCritic,
        critic_config: CriticConfig,
        config: GqrmConfig,
        perturb: PerturbConfig,
    ) -> Result<Gqrm, PolicyError> {
        Ok(Gqrm {
            critic_opt: Adam::new(critic.trainable_vars()?, AdamConfig::default())?,
            critic_config,
            actor: ActorUpdate::new(policy, config, perturb)?,
        })
    }

    pub fn temperature(&self) -> f64 {
        self.actor.temperature()
    }
}

fn scalar(tensors: &[(String, Tensor)], name: &str) -> Result<f64, String> {
    let (_, t) = tensors
        .iter()
        .find(|(n, _)| n == name)
        .ok_or_else(|| format!("optimiser state {name} is missing"))?;
    t.to_dtype(candle_core::DType::F64)
        .and_then(|t| t.to_scalar::<f64>())
        .map_err(|e| format!("optimiser state {name}: {e}"))
}

impl UpdateRule for Gqrm {
    fn name(&self) -> &'static str {
        self.actor.config.method.name()
    }

    fn round(
        &mut self,
        policy: &Policy,
        critic: &TwinCritic,
        shards: &[&Shard],
        updates: usize,
        rng: &mut ChaCha8Rng,
    ) -> Result<Option<RoundStats>, PolicyError> {
        if updates == 0 {
            return Ok(None);
        }
        let mut critic_sum = TdStats::default();
        let mut actor_sum: Option<ActorStats> = None;
        for _ in 0..updates {
            let opt = &mut self.critic_opt;
            // `None` when no shard can be sampled yet; the actor update then has none either.
            let Some(td) =
                critic_updates(policy, critic, opt, shards, 1, &self.critic_config, rng)?
            else {
                return Ok(None);
            };
            critic_sum.add(&td);
            if self.actor.config.actor_after(self.critic_opt.steps()) {
                let a = self.actor.step(policy, critic, shards, rng)?;
                actor_sum.get_or_insert_with(ActorStats::default).add(&a);
            }
        }
        let critic = critic_sum.divided(updates as f64);
        let actor = actor_sum.map(ActorStats::mean);
        Ok(Some(RoundStats { critic, actor }))
    }

    fn updates(&self) -> u64 {
        self.critic_opt.steps()
    }

    fn actor_updates(&self) -> u64 {
        self.actor.opt.steps()
    }

    fn state(&self, prefix: &str) -> Result<Vec<(String, Tensor)>, PolicyError> {
        let mut out = self.critic_opt.state(&format!("{prefix}critic.")).0;
        out.extend(self.actor.opt.state(&format!("{prefix}actor.")).0);
        let cpu = &Device::Cpu;
        out.push((
            format!("{prefix}actor_steps"),
            Tensor::new(self.actor.opt.steps() as f64, cpu)?,
        ));
        out.push((
            format!("{prefix}log_temperature"),
            Tensor::new(self.actor.log_temperature, cpu)?,
        ));
        Ok(out)
    }

    fn load_state(
        &mut self,
        tensors: &[(String, Tensor)],
        prefix: &str,
        updates: u64,
    ) -> Result<(), String> {
        self.critic_opt
            .load_state(tensors, &format!("{prefix}critic."), updates)?;
        let actor_steps = scalar(tensors, &format!("{prefix}actor_steps"))?;
        if !(actor_steps >= 0.0 && actor_steps.fract() == 0.0) {
            return Err(format!(
                "optimiser state {prefix}actor_steps = {actor_steps}"
            ));
        }
        self.actor
            .opt
            .load_state(tensors, &format!("{prefix}actor."), actor_steps as u64)?;
        let log_t = scalar(tensors, &format!("{prefix}log_temperature"))?;
        if !log_t.is_finite() {
            return Err(format!("optimiser state {prefix}log_temperature = {log_t}"));
        }
        self.actor.log_temperature = log_t;
        self.actor.resumed();
        Ok(())
    }
}
