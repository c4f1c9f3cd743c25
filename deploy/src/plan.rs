//! One planning decision of the deployed policy, shared by the evaluator and the server: N
//! candidates per state, their filtering scores, and the best one (NavDP's selection).

use candle_core::Tensor;
use xnavdp_policy::config::PolicyError;
use xnavdp_policy::diffusion::waypoints_to_network;
use xnavdp_policy::guidance::Guidance;
use xnavdp_policy::memory::Memory;
use xnavdp_policy::model::Policy;
use xnavdp_policy::sample::sample_guided;

/// The candidates of one decision for B states.
#[derive(Debug, Clone)]
pub struct Plan {
    /// Robot-frame waypoints in metres, B × N × H.
    pub candidates: Vec<Vec<Vec<[f32; 2]>>>,
    /// The policy's filtering score of every candidate, B × N.
    pub values: Vec<Vec<f32>>,
    /// The index of each state's best candidate.
    pub best: Vec<usize>,
    /// The states' encoding the candidates were sampled and scored with (one per state).
    pub memory: Memory,
    /// The candidates in network units, [B·N, H, 2], as the filtering score read them.
    pub network: Tensor,
}

impl Plan {
    /// Candidate `j` of state `b` as the env takes it (f64 waypoints).
    pub fn candidate(&self, b: usize, j: usize) -> Vec<[f64; 2]> {
        self.candidates[b][j]
            .iter()
            .map(|p| [f64::from(p[0]), f64::from(p[1])])
            .collect()
    }

    /// Every state's candidates as the env takes them, B × N × H.
    pub fn all_candidates(&self) -> Vec<Vec<Vec<[f64; 2]>>> {
        (0..self.candidates.len())
            .map(|b| {
                (0..self.candidates[b].len())
                    .map(|j| self.candidate(b, j))
                    .collect()
            })
            .collect()
    }

    /// Each state's best candidate.
    pub fn chosen(&self) -> Vec<Vec<[f64; 2]>> {
        (0..self.best.len())
            .map(|b| self.candidate(b, self.best[b]))
            .collect()
    }
}

/// `n` candidates for each of the B states (depth [B, 1, h, w] in metres, goals [B, 2] in the
/// robot frame), goal-conditioned — or goal-agnostic when `goals` is `None` — scored by the
/// policy's filtering head under the same condition; guidance pulls the goal-conditioned ones.
pub fn plan(
    policy: &Policy,
    depth: &Tensor,
    goals: Option<&Tensor>,
    embodiments: &[u32],
    n: usize,
    seed: u64,
    guidance: Option<&Guidance>,
) -> Result<Plan, PolicyError> {
    let b = depth.dims().first().copied().unwrap_or(0);
    let zeros;
    let goal_tensor = match goals {
        Some(g) => g,
        None => {
            zeros = Tensor::zeros((b, 2), candle_core::DType::F32, depth.device())?;
            &zeros
        }
    };
    let (n_goal, n_nogoal) = if goals.is_some() { (n, 0) } else { (0, n) };
    let guidance = guidance.filter(|_| goals.is_some());
    let samples = sample_guided(
        policy,
        depth,
        goal_tensor,
        embodiments,
        n_goal,
        n_nogoal,
        seed,
        guidance,
    )?;
    let chunks = if goals.is_some() {
        &samples.goal
    } else {
        &samples.nogoal
    };
    let (_, _, h, a) = chunks.dims4()?;
    let memory = if goals.is_some() {
        samples.memory
    } else {
        samples.memory.without_goal()?
    };
    let flat = chunks.reshape((b * n, h, a))?;
    let net = waypoints_to_network(&flat, policy.config().action_scale)?;
    let values: Vec<f32> = policy
        .score(&memory.repeat_interleave(n)?, &net)?
        .to_vec1()?;
    let values: Vec<Vec<f32>> = values.chunks(n).map(<[f32]>::to_vec).collect();
    let best = values
        .iter()
        .map(|v| xnavdp_policy::perturb::argmax(v).unwrap_or(0))
        .collect();
    let raw: Vec<f32> = chunks.flatten_all()?.to_vec1()?;
    let candidates = raw
        .chunks(n * h * a)
        .map(|state| {
            state
                .chunks(h * a)
                .map(|c| c.chunks(a).map(|p| [p[0], p[1]]).collect())
                .collect()
        })
        .collect();
    Ok(Plan {
        candidates,
        values,
        best,
        memory,
        network: net,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;
    use xnavdp_policy::config::PolicyConfig;
    use xnavdp_policy::sample::sample;

    /// The filtering scores of one state's candidates, computed on their own.
    fn scores(policy: &Policy, depth: &Tensor, goal: Option<&Tensor>, chunks: &Tensor) -> Vec<f32> {
        let n = chunks.dims()[0];
        let zeros = Tensor::zeros((1, 2), candle_core::DType::F32, &Device::Cpu).unwrap();
        let memory = policy
            .encode_observation(depth, Some(goal.unwrap_or(&zeros)))
            .unwrap();
        let memory = if goal.is_some() {
            memory
        } else {
            memory.without_goal().unwrap()
        };
        let net = waypoints_to_network(chunks, 4.0).unwrap();
        policy
            .score(&memory.repeat_interleave(n).unwrap(), &net)
            .unwrap()
            .to_vec1()
            .unwrap()
    }

    #[test]
    fn a_plan_is_the_samples_their_filtering_scores_and_the_best_of_them() {
        let config = PolicyConfig::tiny();
        let (h, w) = (config.depth_height, config.depth_width);
        let policy = Policy::new(config, &Device::Cpu).unwrap();
        let cpu = &Device::Cpu;
        let depth = Tensor::rand(0.5f32, 5.0, (2, 1, h, w), cpu).unwrap();
        let goals = Tensor::new(&[[3f32, 1.0], [-2.0, 4.0]], cpu).unwrap();
        let ids = [0, 1];
        for goal_conditioned in [true, false] {
            let goals = goal_conditioned.then_some(&goals);
            let p = plan(&policy, &depth, goals, &ids, 6, 5, None).unwrap();
            let zeros = Tensor::zeros((2, 2), candle_core::DType::F32, cpu).unwrap();
            let g = goals.unwrap_or(&zeros);
            let (ng, nn) = if goal_conditioned { (6, 0) } else { (0, 6) };
            let s = sample(&policy, &depth, g, &ids, ng, nn, 5).unwrap();
            let drawn = if goal_conditioned { s.goal } else { s.nogoal };
            for st in 0..2 {
                let mine = drawn.get(st).unwrap();
                let want: Vec<Vec<Vec<f32>>> = mine.to_vec3().unwrap();
                let got: Vec<Vec<Vec<f32>>> = p.candidates[st]
                    .iter()
                    .map(|c| c.iter().map(|q| q.to_vec()).collect())
                    .collect();
                assert_eq!(got, want);
                let d = depth.narrow(0, st, 1).unwrap();
                let goal = goals.map(|g| g.narrow(0, st, 1).unwrap());
                let v = scores(&policy, &d, goal.as_ref(), &mine);
                for (a, b) in v.iter().zip(&p.values[st]) {
                    assert!((a - b).abs() < 1e-5, "{v:?} vs {:?}", p.values[st]);
                }
                let best = (0..6).max_by(|&a, &b| v[a].total_cmp(&v[b])).unwrap();
                assert_eq!(p.best[st], best);
                let chosen = &p.chosen()[st];
                assert_eq!(chosen[23][0], f64::from(want[best][23][0]));
            }
        }
    }
}
