//! Chunk critics (docs/METHOD.md §3): a network that scores an action chunk in a state, used
//! twice over.
//!
//! - [`ChunkCritic`]: attention over the observation memory and the chunk's tokens
//!   (non-causal), mean-pooled, MLP, one scalar. The policy owns one under `score.`: the
//!   NavDP-style filtering score, trained in pretraining on clearance labels, with which the
//!   pretrained baseline picks among its own samples.
//! - [`TwinCritic`]: two independent Q(s, a) critics, each with its own Polyak target copy
//!   (TD3-style; the reference shares a trunk, docs/METHOD.md §3, Departures). Tensor names
//!   `critic.q{1,2}.…` and `critic.target{1,2}.…`, in their own [`VarMap`] so that the
//!   policy's optimiser never sees them; a checkpoint stores them as part `critic`.
//!
//! Chunks enter as the policy's network units ([N, H, 2] scaled per-step deltas, as the
//! replay stores them), memory as [`Memory`] rows, one per chunk.

use candle_core::{Device, Tensor, Var};
use candle_nn::VarMap;

use crate::chunk_critic::ChunkCritic;
use crate::config::{PolicyConfig, PolicyError};
use crate::memory::Memory;
use crate::model::Policy;
use crate::varmaps::{copy_prefix, seeded_builder};

/// Twin critics with Polyak targets (docs/METHOD.md §3).
pub struct TwinCritic {
    varmap: VarMap,
    q: [ChunkCritic; 2],
    target: [ChunkCritic; 2],
}

impl std::fmt::Debug for TwinCritic {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("TwinCritic").finish_non_exhaustive()
    }
}

/// How the twin critics start (docs/METHOD.md §3, "Initialisation").
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum CriticInit {
    /// Fresh random weights from the critic seed.
    #[default]
    Fresh,
    /// Both critics and their targets copies of the policy's filtering score (the same
    /// network shape): Q starts out ranking chunks as the score does. The reference code
    /// warm-starts its critic from the pretrained policy in the same spirit.
    Score,
}

/// What the twin critics are: how they start and what they read.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct CriticSpec {
    pub init: CriticInit,
    /// Read the privileged cost-to-go patch (training only, docs/METHOD.md §3).
    pub cost_to_go: bool,
}

/// The variable of a critic that reads the privileged patch.
const COST_TO_GO_VAR: &str = "cost_to_go";

const ONLINE: [&str; 2] = ["critic.q1.", "critic.q2."];
const TARGET: [&str; 2] = ["critic.target1.", "critic.target2."];

impl TwinCritic {
    /// Two independently initialised critics sized like `config` (seeded by `seed`), each
    /// target an exact copy of its critic.
    pub fn new(config: &PolicyConfig, seed: u64, device: &Device) -> Result<Self, PolicyError> {
        TwinCritic::build(config, false, seed, device)
    }

    /// [`TwinCritic::new`], reading the privileged cost-to-go patch when `cost_to_go`.
    pub fn build(
        config: &PolicyConfig,
        cost_to_go: bool,
        seed: u64,
        device: &Device,
    ) -> Result<Self, PolicyError> {
        config.validate()?;
        let varmap = VarMap::new();
        let vb = seeded_builder(&varmap, seed, device);
        let critic = |name: &str| ChunkCritic::new(config, vb.pp("critic").pp(name), cost_to_go);
        let q = [critic("q1")?, critic("q2")?];
        for (from, to) in ONLINE.iter().zip(TARGET) {
            copy_prefix(&varmap, from, to)?;
        }
        let target = [critic("target1")?, critic("target2")?];
        Ok(Self { varmap, q, target })
    }

    /// The critics for `policy` as `spec` says (seeded by `seed` either way, so the
    /// variables exist with the same names and shapes).
    pub fn for_policy(policy: &Policy, seed: u64, spec: CriticSpec) -> Result<Self, PolicyError> {
        let critic = TwinCritic::build(policy.config(), spec.cost_to_go, seed, policy.device())?;
        if spec.init == CriticInit::Score {
            critic.copy_score(policy)?;
        }
        Ok(critic)
    }

    /// Whether the critics read the privileged cost-to-go patch (the memory must carry it).
    pub fn reads_cost_to_go(&self) -> bool {
        self.q[0].reads_cost_to_go()
    }

    /// Whether a checkpoint's critic, by its tensor names, reads the privileged patch.
    pub fn names_read_cost_to_go<'a>(mut names: impl Iterator<Item = &'a str>) -> bool {
        names.any(|n| n.starts_with(ONLINE[0]) && n.ends_with(COST_TO_GO_VAR))
    }

    /// Sets every critic and target variable to the policy's `score.` variable of the same
    /// name; the privileged input, which the score does not have, keeps its initialisation.
    fn copy_score(&self, policy: &Policy) -> Result<(), PolicyError> {
        let score =
            policy.varmap().data().lock().map_err(|_| {
                PolicyError::InvalidRequest("policy variable map lock poisoned".into())
            })?;
        let data =
            self.varmap.data().lock().map_err(|_| {
                PolicyError::InvalidRequest("critic variable map lock poisoned".into())
            })?;
        for prefix in ONLINE.iter().chain(&TARGET) {
            for (name, var) in data
                .iter()
                .filter(|(n, _)| n.starts_with(prefix) && !n.ends_with(COST_TO_GO_VAR))
            {
                let from = format!("score.{}", &name[prefix.len()..]);
                let source = score.get(&from).ok_or_else(|| {
                    PolicyError::InvalidRequest(format!("the policy has no {from} for {name}"))
                })?;
                var.set(&source.as_tensor().detach())?;
            }
        }
        Ok(())
    }

    /// Every variable (online and target), for checkpoints.
    pub fn varmap(&self) -> &VarMap {
        &self.varmap
    }

    /// (Q1, Q2)(s, a), each [N]. Differentiable in the online critics.
    pub fn q(&self, memory: &Memory, chunk: &Tensor) -> Result<(Tensor, Tensor), PolicyError> {
        Ok((
            self.q[0].forward(memory, chunk)?,
            self.q[1].forward(memory, chunk)?,
        ))
    }

    /// min(Q1, Q2)(s, a) of the online critics, no gradient: candidate selection.
    pub fn q_min(&self, memory: &Memory, chunk: &Tensor) -> Result<Tensor, PolicyError> {
        let (q1, q2) = self.q(memory, chunk)?;
        Ok(q1.minimum(&q2)?.detach())
    }

    /// min(Q1', Q2')(s', a') of the targets, no gradient: the TD bootstrap.
    pub fn target_min(&self, memory: &Memory, chunk: &Tensor) -> Result<Tensor, PolicyError> {
        let q1 = self.target[0].forward(memory, chunk)?;
        let q2 = self.target[1].forward(memory, chunk)?;
        Ok(q1.minimum(&q2)?.detach())
    }

    /// The online critics' variables, sorted by name: what the optimiser updates.
    pub fn trainable_vars(&self) -> Result<Vec<Var>, PolicyError> {
        self.vars_under(&ONLINE)
    }

    fn vars_under(&self, prefixes: &[&str]) -> Result<Vec<Var>, PolicyError> {
        let data =
            self.varmap.data().lock().map_err(|_| {
                PolicyError::InvalidRequest("critic variable map lock poisoned".into())
            })?;
        let mut named: Vec<(&String, &Var)> = data
            .iter()
            .filter(|(name, _)| prefixes.iter().any(|p| name.starts_with(p)))
            .collect();
        named.sort_by(|a, b| a.0.cmp(b.0));
        Ok(named.into_iter().map(|(_, v)| v.clone()).collect())
    }

    /// theta' <- tau * theta + (1 - tau) * theta' for both targets (docs/METHOD.md §3).
    pub fn polyak(&self, tau: f64) -> Result<(), PolicyError> {
        let data =
            self.varmap.data().lock().map_err(|_| {
                PolicyError::InvalidRequest("critic variable map lock poisoned".into())
            })?;
        for (online, target) in ONLINE.iter().zip(TARGET) {
            for (name, var) in data.iter().filter(|(n, _)| n.starts_with(online)) {
                let tname = format!("{target}{}", &name[online.len()..]);
                let tvar = data.get(&tname).ok_or_else(|| {
                    PolicyError::InvalidRequest(format!("critic target {tname} is missing"))
                })?;
                let mixed = ((var.as_tensor() * tau)? + (tvar.as_tensor() * (1.0 - tau))?)?;
                tvar.set(&mixed.detach())?;
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cost_to_go;
    use crate::model::tests::max_abs_diff;

    fn spec(init: CriticInit) -> CriticSpec {
        CriticSpec {
            init,
            cost_to_go: false,
        }
    }

    fn memory(policy: &Policy, n: usize) -> Memory {
        let c = policy.config();
        let depth = Tensor::rand(
            0f32,
            5.0,
            (n, 1, c.depth_height, c.depth_width),
            &Device::Cpu,
        )
        .unwrap();
        let goal = Tensor::rand(-5f32, 5.0, (n, 2), &Device::Cpu).unwrap();
        policy.encode_observation(&depth, Some(&goal)).unwrap()
    }

    #[test]
    fn twin_critics_are_independent_with_exact_targets_and_polyak_mixes() {
        let config = PolicyConfig::tiny();
        let policy = Policy::new(config.clone(), &Device::Cpu).unwrap();
        let critic = TwinCritic::new(&config, 1, &Device::Cpu).unwrap();
        let m = memory(&policy, 5);
        let chunk = Tensor::rand(-1f32, 1.0, (5, config.horizon, 2), &Device::Cpu).unwrap();
        let (q1, q2) = critic.q(&m, &chunk).unwrap();
        assert_eq!(q1.dims(), [5]);
        assert!(max_abs_diff(&q1, &q2) > 1e-4, "the two critics differ");
        let online_min = critic.q_min(&m, &chunk).unwrap();
        assert_eq!(
            max_abs_diff(&critic.target_min(&m, &chunk).unwrap(), &online_min),
            0.0
        );

        // Move the online critics, then mix half way: the target lands exactly in between.
        let vars = critic.trainable_vars().unwrap();
        assert!(!vars.is_empty());
        let before: Vec<Tensor> = vars.iter().map(|v| v.as_tensor().copy().unwrap()).collect();
        for v in &vars {
            v.set(&(v.as_tensor() + 0.5).unwrap()).unwrap();
        }
        critic.polyak(0.5).unwrap();
        let data = critic.varmap().data().lock().unwrap();
        let name = "critic.q1.fc2.bias";
        let online = data[name].as_tensor().to_vec1::<f32>().unwrap()[0];
        let target = data["critic.target1.fc2.bias"]
            .as_tensor()
            .to_vec1::<f32>()
            .unwrap()[0];
        let old = before[vars
            .iter()
            .position(|v| v.as_tensor().id() == data[name].as_tensor().id())
            .unwrap()]
        .to_vec1::<f32>()
        .unwrap()[0];
        assert!((online - old - 0.5).abs() < 1e-6);
        assert!((target - (old + 0.25)).abs() < 1e-6, "{target} vs {old}");
    }

    #[test]
    fn gradients_of_the_td_loss_reach_only_the_online_critics() {
        let config = PolicyConfig::tiny();
        let policy = Policy::new(config.clone(), &Device::Cpu).unwrap();
        let critic = TwinCritic::new(&config, 2, &Device::Cpu).unwrap();
        let m = memory(&policy, 4).detach();
        let chunk = Tensor::rand(-1f32, 1.0, (4, config.horizon, 2), &Device::Cpu).unwrap();
        let y = critic.target_min(&m, &chunk).unwrap();
        let (q1, q2) = critic.q(&m, &chunk).unwrap();
        let loss = ((q1 - (&y + 1.0))
            .unwrap()
            .sqr()
            .unwrap()
            .mean_all()
            .unwrap()
            + (q2 - (&y + 1.0))
                .unwrap()
                .sqr()
                .unwrap()
                .mean_all()
                .unwrap())
        .unwrap();
        let grads = loss.backward().unwrap();
        let data = critic.varmap().data().lock().unwrap();
        for (name, var) in data.iter() {
            let has = grads.get(var.as_tensor()).is_some();
            assert_eq!(has, !name.contains("target"), "{name}");
        }
        for var in policy.varmap().all_vars() {
            assert!(
                grads.get(var.as_tensor()).is_none(),
                "the policy got a gradient"
            );
        }
    }

    #[test]
    fn the_privileged_patch_is_read_only_by_a_critic_built_for_it() {
        let config = PolicyConfig::tiny();
        let policy = Policy::new(config.clone(), &Device::Cpu).unwrap();
        let plain = TwinCritic::new(&config, 4, &Device::Cpu).unwrap();
        let privileged = TwinCritic::build(&config, true, 4, &Device::Cpu).unwrap();
        assert!(!plain.reads_cost_to_go() && privileged.reads_cost_to_go());
        let names = |t: &TwinCritic| -> Vec<String> {
            let mut v: Vec<String> = t.varmap().data().lock().unwrap().keys().cloned().collect();
            v.sort();
            v
        };
        let extra: Vec<String> = names(&privileged)
            .into_iter()
            .filter(|n| !names(&plain).contains(n))
            .collect();
        assert_eq!(extra.len(), 4, "{extra:?}");
        assert!(extra.iter().all(|n| n.ends_with(".cost_to_go")));
        assert!(TwinCritic::names_read_cost_to_go(
            extra.iter().map(String::as_str)
        ));
        assert!(!TwinCritic::names_read_cost_to_go(
            names(&plain).iter().map(String::as_str)
        ));

        let m = memory(&policy, 3);
        let chunk = Tensor::rand(-1f32, 1.0, (3, config.horizon, 2), &Device::Cpu).unwrap();
        let e = privileged.q_min(&m, &chunk).unwrap_err();
        assert!(e.to_string().contains("cost-to-go"), "{e}");
        let flat = Tensor::zeros(
            (3, cost_to_go::CELLS),
            candle_core::DType::F32,
            &Device::Cpu,
        )
        .unwrap();
        let ramp: Vec<f32> = (0..3 * cost_to_go::CELLS)
            .map(|k| (k % cost_to_go::SIDE) as f32 / 8.0 - 1.0)
            .collect();
        let ramp = Tensor::from_vec(ramp, (3, cost_to_go::CELLS), &Device::Cpu).unwrap();
        let on = |t: &TwinCritic, p: &Tensor| {
            t.q_min(&m.clone().with_cost_to_go(p.clone()).unwrap(), &chunk)
                .unwrap()
        };
        assert!(max_abs_diff(&on(&privileged, &flat), &on(&privileged, &ramp)) > 1e-4);
        assert_eq!(max_abs_diff(&on(&plain, &flat), &on(&plain, &ramp)), 0.0);
        assert_eq!(
            max_abs_diff(&on(&plain, &flat), &plain.q_min(&m, &chunk).unwrap()),
            0.0
        );
        // The memory's row operations carry the patch along.
        let rows = m.clone().with_cost_to_go(ramp.clone()).unwrap();
        let picked = rows.repeat_interleave(2).unwrap().narrow(2, 2).unwrap();
        assert_eq!(
            max_abs_diff(
                picked.cost_to_go().unwrap(),
                &ramp.narrow(0, 1, 1).unwrap().repeat((2, 1)).unwrap()
            ),
            0.0
        );
        let bad = Tensor::zeros(
            (2, cost_to_go::CELLS),
            candle_core::DType::F32,
            &Device::Cpu,
        )
        .unwrap();
        assert!(m.clone().with_cost_to_go(bad).is_err());

        // A score warm start copies everything but the privileged input.
        let warm = TwinCritic::for_policy(
            &policy,
            4,
            CriticSpec {
                init: CriticInit::Score,
                cost_to_go: true,
            },
        )
        .unwrap();
        let data = warm.varmap().data().lock().unwrap();
        let score = policy.varmap().data().lock().unwrap();
        let w = &data["critic.q1.fc2.weight"];
        assert_eq!(
            max_abs_diff(w.as_tensor(), score["score.fc2.weight"].as_tensor()),
            0.0
        );
    }

    #[test]
    fn a_wrong_chunk_shape_is_an_error() {
        let config = PolicyConfig::tiny();
        let policy = Policy::new(config.clone(), &Device::Cpu).unwrap();
        let critic = TwinCritic::new(&config, 3, &Device::Cpu).unwrap();
        let m = memory(&policy, 2);
        let chunk = Tensor::zeros((2, 12, 2), candle_core::DType::F32, &Device::Cpu).unwrap();
        let e = critic.q(&m, &chunk).unwrap_err();
        assert!(e.to_string().contains("critic chunk"), "{e}");
    }

    #[test]
    fn a_critic_started_from_the_score_scores_as_the_score_does() {
        let policy = Policy::new(PolicyConfig::tiny(), &Device::Cpu).unwrap();
        let c = policy.config();
        let mem = memory(&policy, 5);
        let x = Tensor::rand(-1f32, 1.0, (5, c.horizon, c.action_dim), &Device::Cpu).unwrap();
        let score = policy.score(&mem, &x).unwrap();
        let warm = TwinCritic::for_policy(&policy, 7, spec(CriticInit::Score)).unwrap();
        let (q1, q2) = warm.q(&mem, &x).unwrap();
        for v in [&q1, &q2, &warm.target_min(&mem, &x).unwrap()] {
            assert_eq!(max_abs_diff(v, &score), 0.0);
        }
        let fresh = TwinCritic::for_policy(&policy, 7, spec(CriticInit::Fresh)).unwrap();
        let (f1, _) = fresh.q(&mem, &x).unwrap();
        assert!(max_abs_diff(&f1, &score) > 1e-3);
        let names = |t: &TwinCritic| -> Vec<String> {
            let mut v: Vec<String> = t.varmap().data().lock().unwrap().keys().cloned().collect();
            v.sort();
            v
        };
        assert_eq!(names(&warm), names(&fresh));
        // Copies, not aliases: training the critic leaves the score as it was.
        let var = warm.trainable_vars().unwrap().remove(0);
        var.set(&var.as_tensor().affine(2.0, 1.0).unwrap()).unwrap();
        assert_eq!(max_abs_diff(&policy.score(&mem, &x).unwrap(), &score), 0.0);
    }

    #[test]
    fn waypoint_positions_start_at_zero_then_train_and_carry_into_the_critics() {
        let policy = Policy::new(PolicyConfig::tiny(), &Device::Cpu).unwrap();
        let wider = policy.with_score_positions().unwrap();
        assert!(wider.config().score_positions && !policy.config().score_positions);
        let c = policy.config();
        let mem = memory(&policy, 4);
        let x = Tensor::rand(-1f32, 1.0, (4, c.horizon, c.action_dim), &Device::Cpu).unwrap();
        let (narrow, wide) = (
            policy.score(&mem, &x).unwrap(),
            wider.score(&mem, &x).unwrap(),
        );
        assert_eq!(max_abs_diff(&narrow, &wide), 0.0);
        let vars = wider.trainable_vars(crate::model::Mode::Score).unwrap();
        let w = vars
            .iter()
            .find(|v| {
                v.dims() == [c.d_model, c.action_dim]
                    && v.as_tensor()
                        .abs()
                        .unwrap()
                        .sum_all()
                        .unwrap()
                        .to_scalar::<f32>()
                        .unwrap()
                        == 0.0
            })
            .expect("the zero position embedding is a score variable");
        let grads = wider
            .score(&mem, &x)
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        assert!(
            grads.get(w.as_tensor()).is_some(),
            "no gradient reaches the positions"
        );
        // (Not a constant: the layer norms remove a shift shared by every feature.)
        w.set(&Tensor::randn(0f32, 1.0, (c.d_model, c.action_dim), &Device::Cpu).unwrap())
            .unwrap();
        assert!(max_abs_diff(&wider.score(&mem, &x).unwrap(), &narrow) > 1e-4);
        // The critics take the same shape and a warm start copies the positions too.
        let warm = TwinCritic::for_policy(&wider, 1, spec(CriticInit::Score)).unwrap();
        let (q1, _) = warm.q(&mem, &x).unwrap();
        assert_eq!(max_abs_diff(&q1, &wider.score(&mem, &x).unwrap()), 0.0);
    }
}
