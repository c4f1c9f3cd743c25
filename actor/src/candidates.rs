//! Candidate chunks of one decision (REFERENCE §2): the self-bootstrapped perturbation of
//! the policy's own goal and no-goal samples, and the choice of the chunk to execute.
//!
//!   tau = s ⊙ (tau_goal + lambda · tau_nogoal),  s = ((-1)^B1, (-1)^B2),  B ~ Bernoulli(eps)
//!
//! with lambda = ±U(0, lambda_max) (fair sign) and tau_nogoal rescaled to tau_goal's path
//! length first. The ablations switch parts off: "w/o extrapolation" = lambda fixed to 1,
//! "w/o reverse" = eps = 0, "w/o no-goal perturbation" = lambda = 0.

use rand::Rng;
use serde::{Deserialize, Serialize};

/// Waypoints of one chunk in the robot frame (m).
pub type Chunk = Vec<[f64; 2]>;

/// The perturbation's constants and ablation switches.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PerturbConfig {
    /// |lambda| ~ U(0, lambda_max) (0.5).
    pub lambda_max: f64,
    /// eps: probability of flipping x, and independently y, of the whole chunk (0.25).
    pub flip_prob: f64,
    /// false = "w/o extrapolation": lambda = 1.
    pub extrapolation: bool,
    /// false = "w/o no-goal perturbation": lambda = 0.
    pub nogoal: bool,
}

impl Default for PerturbConfig {
    fn default() -> Self {
        PerturbConfig {
            lambda_max: 0.5,
            flip_prob: 0.25,
            extrapolation: true,
            nogoal: true,
        }
    }
}

fn path_length(c: &[[f64; 2]]) -> f64 {
    let mut last = [0.0, 0.0];
    let mut total = 0.0;
    for p in c {
        total += (p[0] - last[0]).hypot(p[1] - last[1]);
        last = *p;
    }
    total
}

/// One perturbed candidate from a goal sample and a no-goal sample of the same state.
pub fn perturb<R: Rng>(
    goal: &[[f64; 2]],
    nogoal: &[[f64; 2]],
    c: &PerturbConfig,
    rng: &mut R,
) -> Chunk {
    let lambda = if !c.nogoal {
        0.0
    } else if !c.extrapolation {
        1.0
    } else {
        let sign = if rng.random::<bool>() { 1.0 } else { -1.0 };
        sign * rng.random_range(0.0..=c.lambda_max)
    };
    let (lg, ln) = (path_length(goal), path_length(nogoal));
    let rescale = if ln > 1e-9 { lg / ln } else { 0.0 };
    let sx = if rng.random_bool(c.flip_prob) {
        -1.0
    } else {
        1.0
    };
    let sy = if rng.random_bool(c.flip_prob) {
        -1.0
    } else {
        1.0
    };
    goal.iter()
        .zip(nogoal)
        .map(|(g, n)| {
            [
                sx * (g[0] + lambda * rescale * n[0]),
                sy * (g[1] + lambda * rescale * n[1]),
            ]
        })
        .collect()
}

/// The index of the largest value (first on ties); `None` for an empty slice.
pub fn argmax(values: &[f32]) -> Option<usize> {
    (0..values.len()).reduce(|best, i| if values[i] > values[best] { i } else { best })
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    fn line(dx: f64, dy: f64) -> Chunk {
        (1..=24).map(|k| [dx * k as f64, dy * k as f64]).collect()
    }

    #[test]
    fn the_ablation_switches_give_the_paper_special_cases() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
        let (g, n) = (line(0.1, 0.0), line(0.0, 0.05));
        let none = PerturbConfig {
            flip_prob: 0.0,
            nogoal: false,
            ..PerturbConfig::default()
        };
        assert_eq!(perturb(&g, &n, &none, &mut rng), g);
        let sum = PerturbConfig {
            flip_prob: 0.0,
            extrapolation: false,
            ..PerturbConfig::default()
        };
        // lambda = 1 with the no-goal sample rescaled to the goal sample's length (2.4 m).
        let p = perturb(&g, &n, &sum, &mut rng);
        assert!(
            (p[23][0] - 2.4).abs() < 1e-9 && (p[23][1] - 2.4).abs() < 1e-9,
            "{:?}",
            p[23]
        );
    }

    #[test]
    fn flips_happen_at_the_configured_rate_and_lambda_stays_in_range() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let (g, n) = (line(0.1, 0.0), line(0.1, 0.0));
        let c = PerturbConfig::default();
        let mut back = 0;
        for _ in 0..4000 {
            let p = perturb(&g, &n, &c, &mut rng);
            let scale = p[23][0].abs() / 2.4;
            assert!((0.5 - 1e-9..=1.5 + 1e-9).contains(&scale), "{scale}");
            back += usize::from(p[23][0] < 0.0);
        }
        assert!((800..1200).contains(&back), "{back} of 4000 reversed");
        assert_eq!(argmax(&[0.1, 3.0, 3.0, -1.0]), Some(1));
        assert_eq!(argmax(&[]), None);
    }
}
