//! The diffusion policy as an evaluation planner: the "NavDP" row of the tables.

use std::sync::Arc;

use candle_core::Tensor;
use xnavdp_actor::env::{EnvError, VecEnv};
use xnavdp_policy::config::PolicyError;
use xnavdp_policy::diffusion::waypoints_to_network;
use xnavdp_policy::model::Policy;
use xnavdp_policy::sample::sample;

use crate::eval::Planner;

/// Samples `candidates` goal-conditioned chunks per env and executes the one the policy's
/// filtering score rates highest (NavDP's selection among its own samples).
pub struct PolicyPlanner {
    policy: Arc<Policy>,
    candidates: usize,
    seed: u64,
    calls: u64,
}

impl PolicyPlanner {
    /// The highest-scoring of each state's candidates [B, N, H, 2] → [B, H, 2].
    fn select(
        &self,
        depth: &Tensor,
        goals: &Tensor,
        candidates: &Tensor,
    ) -> Result<Tensor, PolicyError> {
        let (b, n, h, a) = candidates.dims4()?;
        let policy = &self.policy;
        let memory = policy
            .encode_observation(depth, Some(goals))?
            .repeat_interleave(n)?;
        let flat = candidates.reshape((b * n, h, a))?;
        let net = waypoints_to_network(&flat, policy.config().action_scale)?;
        let scores = policy.score(&memory, &net)?.reshape((b, n))?;
        let best = scores.argmax(1)?;
        let index = best.unsqueeze(1)?.unsqueeze(2)?.unsqueeze(3)?;
        let index = index.broadcast_as((b, 1, h, a))?.contiguous()?;
        Ok(candidates.gather(&index, 1)?.squeeze(1)?)
    }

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
        let ids: Vec<u32> = obs.iter().map(|o| o.embodiment.index() as u32).collect();
        let device = self.policy.device();
        let depth = Tensor::from_vec(depth, (b, 1, h, w), device).map_err(env_err)?;
        let goals = Tensor::from_vec(goals, (b, 2), device).map_err(env_err)?;
        self.calls += 1;
        let seed = self.seed.wrapping_mul(1_000_003).wrapping_add(self.calls);
        let samples = sample(&self.policy, &depth, &goals, &ids, self.candidates, 0, seed)
            .map_err(env_err)?;
        let best = self
            .select(&depth, &goals, &samples.goal)
            .map_err(env_err)?;
        let chunks: Vec<Vec<Vec<f32>>> = best.to_vec3().map_err(env_err)?;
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

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;
    use xnavdp_policy::config::PolicyConfig;

    #[test]
    fn the_planner_executes_the_candidate_with_the_highest_filtering_score() {
        let config = PolicyConfig::tiny();
        let (h, w) = (config.depth_height, config.depth_width);
        let planner = PolicyPlanner::new(Policy::new(config, &Device::Cpu).unwrap(), 6, 0);
        let cpu = &Device::Cpu;
        let depth = Tensor::rand(0.5f32, 5.0, (2, 1, h, w), cpu).unwrap();
        let goals = Tensor::new(&[[3f32, 1.0], [-2.0, 4.0]], cpu).unwrap();
        let candidates = Tensor::rand(-1f32, 1.0, (2, 6, 24, 2), cpu).unwrap();
        let chosen = planner.select(&depth, &goals, &candidates).unwrap();
        let policy = &planner.policy;
        for s in 0..2 {
            let memory = policy
                .encode_observation(
                    &depth.narrow(0, s, 1).unwrap(),
                    Some(&goals.narrow(0, s, 1).unwrap()),
                )
                .unwrap()
                .repeat_interleave(6)
                .unwrap();
            let mine = candidates.get(s).unwrap();
            let net = waypoints_to_network(&mine, 4.0).unwrap();
            let scores: Vec<f32> = policy.score(&memory, &net).unwrap().to_vec1().unwrap();
            let best = (0..6)
                .max_by(|&a, &b| scores[a].total_cmp(&scores[b]))
                .unwrap();
            let want: Vec<Vec<f32>> = mine.get(best).unwrap().to_vec2().unwrap();
            let got: Vec<Vec<f32>> = chosen.get(s).unwrap().to_vec2().unwrap();
            assert_eq!(got, want, "state {s}: scores {scores:?}");
        }
    }
}
