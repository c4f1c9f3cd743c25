//! Candidate chunks of one decision (docs/METHOD.md §2): the self-bootstrapped perturbation of
//! the policy's own goal and no-goal samples, and the choice of the chunk to execute. The
//! actor explores with it and the GQRM update (learner) draws its candidates with it.
//!
//!   tau = s ⊙ (tau_goal + lambda · tau_nogoal),  s = ((-1)^B1, (-1)^B2),  B ~ Bernoulli(eps)
//!
//! with lambda = ±U(0, lambda_max) (fair sign) and tau_nogoal rescaled to tau_goal's path
//! length first. The ablations switch parts off: "w/o extrapolation" = lambda fixed to 1,
//! "w/o reverse" = eps = 0, "w/o no-goal perturbation" = lambda = 0. The reference code's
//! extras, which the paper does not mention, are options that default to off
//! ([`PerturbConfig::reference`] turns them all on).

use crate::config::ConfigError;
use candle_core::Tensor;
use rand::Rng;
use serde::{Deserialize, Serialize};

/// Waypoints of one chunk in the robot frame (m).
pub type Chunk = Vec<[f64; 2]>;

/// The perturbation's constants, ablation switches and the reference code's extras.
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
    /// Extra: probability that the candidate is the goal sample, unperturbed (ref. 0.2).
    pub keep_prob: f64,
    /// Extra: probability that the candidate is the pure no-goal sample (ref. 0.15).
    pub pure_nogoal_prob: f64,
    /// Extra: probability that a straight forward line replaces tau_goal (ref. 0.25) and
    /// the range of its length in metres (ref. 1.5–3.5).
    pub straight_prob: f64,
    pub straight_length_m: [f64; 2],
    /// Extra: x and y each scaled by U(1 − a, 1 + a) (ref. a = 0.25; 0 = off).
    pub axis_scale: f64,
    /// Extra: negate the no-goal sample's x when its first steps point opposite in x to
    /// the goal sample's (ref. on).
    pub align_nogoal: bool,
}

impl Default for PerturbConfig {
    fn default() -> Self {
        PerturbConfig {
            lambda_max: 0.5,
            flip_prob: 0.25,
            extrapolation: true,
            nogoal: true,
            keep_prob: 0.0,
            pure_nogoal_prob: 0.0,
            straight_prob: 0.0,
            straight_length_m: [1.5, 3.5],
            axis_scale: 0.0,
            align_nogoal: false,
        }
    }
}

impl PerturbConfig {
    /// The paper formula plus every extra of the reference code at its values.
    pub fn reference() -> PerturbConfig {
        PerturbConfig {
            keep_prob: 0.2,
            pure_nogoal_prob: 0.15,
            straight_prob: 0.25,
            axis_scale: 0.25,
            align_nogoal: true,
            ..PerturbConfig::default()
        }
    }

    /// A named exploration setting of the paper's ablation (Table 6).
    pub fn named(name: &str) -> Option<PerturbConfig> {
        let d = PerturbConfig::default();
        Some(match name {
            "paper" => d,
            "reference" => PerturbConfig::reference(),
            "none" => PerturbConfig {
                flip_prob: 0.0,
                nogoal: false,
                ..d
            },
            "reverse-only" => PerturbConfig { nogoal: false, ..d },
            "nogoal-only" => PerturbConfig {
                flip_prob: 0.0,
                ..d
            },
            "fixed-lambda" => PerturbConfig {
                extrapolation: false,
                ..d
            },
            _ => return None,
        })
    }

    /// The names [`PerturbConfig::named`] knows.
    pub const NAMES: [&'static str; 6] = [
        "paper",
        "reference",
        "none",
        "reverse-only",
        "nogoal-only",
        "fixed-lambda",
    ];

    /// Whether a candidate can read its no-goal partner: not when every one is kept as
    /// drawn ([`perturb`]'s first rule), so a caller need not sample the partners.
    pub fn reads_nogoal(&self) -> bool {
        self.keep_prob < 1.0
    }

    /// Whether every probability lies in [0, 1] and the ranges are ordered.
    pub fn validate(&self) -> Result<(), ConfigError> {
        for (name, p) in [
            ("flip_prob", self.flip_prob),
            ("keep_prob", self.keep_prob),
            ("pure_nogoal_prob", self.pure_nogoal_prob),
            ("straight_prob", self.straight_prob),
        ] {
            if !(0.0..=1.0).contains(&p) {
                return Err(ConfigError::new(
                    format!("perturb.{name}"),
                    format!("must be a probability, got {p}"),
                ));
            }
        }
        if self.lambda_max.is_nan() || self.lambda_max < 0.0 {
            return Err(ConfigError::new(
                "perturb.lambda_max",
                format!("must be >= 0, got {}", self.lambda_max),
            ));
        }
        let [lo, hi] = self.straight_length_m;
        if !(lo > 0.0 && lo <= hi) {
            return Err(ConfigError::new(
                "perturb.straight_length_m",
                format!("must be positive and ordered, got {lo}..{hi}"),
            ));
        }
        if !(0.0..1.0).contains(&self.axis_scale) {
            return Err(ConfigError::new(
                "perturb.axis_scale",
                format!("must lie in [0, 1), got {}", self.axis_scale),
            ));
        }
        Ok(())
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

fn sign<R: Rng>(flip_prob: f64, rng: &mut R) -> f64 {
    if rng.random_bool(flip_prob) {
        -1.0
    } else {
        1.0
    }
}

/// One perturbed candidate from a goal sample and a no-goal sample of the same state.
pub fn perturb<R: Rng>(
    goal: &[[f64; 2]],
    nogoal: &[[f64; 2]],
    c: &PerturbConfig,
    rng: &mut R,
) -> Chunk {
    if c.keep_prob > 0.0 && rng.random_bool(c.keep_prob) {
        return goal.to_vec();
    }
    if c.pure_nogoal_prob > 0.0 && rng.random_bool(c.pure_nogoal_prob) {
        return nogoal.to_vec();
    }
    let straight: Chunk;
    let base = if c.straight_prob > 0.0 && rng.random_bool(c.straight_prob) {
        let [lo, hi] = c.straight_length_m;
        let length = rng.random_range(lo..=hi);
        let n = goal.len().max(1) as f64;
        straight = (1..=goal.len())
            .map(|k| [length * k as f64 / n, 0.0])
            .collect();
        &straight[..]
    } else {
        goal
    };
    let lambda = if !c.nogoal {
        0.0
    } else if !c.extrapolation {
        1.0
    } else {
        sign(0.5, rng) * rng.random_range(0.0..=c.lambda_max)
    };
    let probe = base.len().min(3).saturating_sub(1);
    let opposite = c.align_nogoal
        && !nogoal.is_empty()
        && base
            .get(probe)
            .zip(nogoal.get(probe))
            .is_some_and(|(g, n)| g[0] * n[0] < 0.0);
    let nx = if opposite { -1.0 } else { 1.0 };
    let (lg, ln) = (path_length(base), path_length(nogoal));
    let rescale = if ln > 1e-9 { lg / ln } else { 0.0 };
    let mut sx = sign(c.flip_prob, rng);
    let mut sy = sign(c.flip_prob, rng);
    if c.axis_scale > 0.0 {
        sx *= rng.random_range(1.0 - c.axis_scale..=1.0 + c.axis_scale);
        sy *= rng.random_range(1.0 - c.axis_scale..=1.0 + c.axis_scale);
    }
    base.iter()
        .zip(nogoal)
        .map(|(g, n)| {
            [
                sx * (g[0] + lambda * rescale * nx * n[0]),
                sy * (g[1] + lambda * rescale * n[1]),
            ]
        })
        .collect()
}

/// `n` perturbed candidates per state: candidate j of state i perturbs goal sample
/// j mod G with no-goal sample j mod P (G, P = the samples per state).
pub fn perturbed_candidates<R: Rng>(
    goal: &[Vec<Chunk>],
    nogoal: &[Vec<Chunk>],
    n: usize,
    c: &PerturbConfig,
    rng: &mut R,
) -> Vec<Vec<Chunk>> {
    goal.iter()
        .zip(nogoal)
        .map(|(g, ng)| {
            (0..n)
                .map(|j| perturb(&g[j % g.len()], &ng[j % ng.len()], c, rng))
                .collect()
        })
        .collect()
}

/// The policy's chunk units: per-step deltas × scale, clipped to [-1, 1] (docs/METHOD.md §1).
pub fn network_units<const H: usize>(chunk: &[[f64; 2]], scale: f64) -> [[f32; 2]; H] {
    let mut out = [[0f32; 2]; H];
    let mut last = [0.0, 0.0];
    for (dst, p) in out.iter_mut().zip(chunk) {
        *dst = [
            ((p[0] - last[0]) * scale).clamp(-1.0, 1.0) as f32,
            ((p[1] - last[1]) * scale).clamp(-1.0, 1.0) as f32,
        ];
        last = *p;
    }
    out
}

/// [B, N, H, 2] waypoints → B lists of N chunks.
pub fn chunks_of(t: &Tensor) -> candle_core::Result<Vec<Vec<Chunk>>> {
    let (b, n, h, a) = t.dims4()?;
    let flat = t.flatten_all()?.to_vec1::<f32>()?;
    Ok((0..b)
        .map(|i| {
            (0..n)
                .map(|j| {
                    (0..h)
                        .map(|k| {
                            let at = ((i * n + j) * h + k) * a;
                            [f64::from(flat[at]), f64::from(flat[at + 1])]
                        })
                        .collect()
                })
                .collect()
        })
        .collect())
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

    #[test]
    fn the_reference_extras_do_what_their_names_say() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(2);
        let (g, n) = (line(0.1, 0.02), line(-0.05, 0.05));
        let only = |f: fn(&mut PerturbConfig)| {
            let mut c = PerturbConfig {
                flip_prob: 0.0,
                nogoal: false,
                ..PerturbConfig::default()
            };
            f(&mut c);
            c
        };
        assert_eq!(perturb(&g, &n, &only(|c| c.keep_prob = 1.0), &mut rng), g);
        assert!(!only(|c| c.keep_prob = 1.0).reads_nogoal());
        assert!(only(|c| c.keep_prob = 0.99).reads_nogoal());
        assert_eq!(
            perturb(&g, &n, &only(|c| c.pure_nogoal_prob = 1.0), &mut rng),
            n
        );
        let s = perturb(&g, &n, &only(|c| c.straight_prob = 1.0), &mut rng);
        assert!(s.iter().all(|p| p[1] == 0.0));
        assert!((1.5..=3.5).contains(&s[23][0]), "{:?}", s[23]);
        let scaled = perturb(&g, &n, &only(|c| c.axis_scale = 0.25), &mut rng);
        let (fx, fy) = (scaled[23][0] / g[23][0], scaled[23][1] / g[23][1]);
        assert!((0.75..=1.25).contains(&fx) && (0.75..=1.25).contains(&fy));
        assert!((fx - fy).abs() > 1e-6, "x and y scale independently");
        // Aligned: the backward no-goal sample's x is negated before it is added.
        let aligned = PerturbConfig {
            flip_prob: 0.0,
            extrapolation: false,
            align_nogoal: true,
            ..PerturbConfig::default()
        };
        let a = perturb(&g, &n, &aligned, &mut rng);
        assert!(a[23][0] > g[23][0], "{:?} vs {:?}", a[23], g[23]);
        for name in PerturbConfig::NAMES {
            PerturbConfig::named(name).unwrap().validate().unwrap();
        }
        assert!(PerturbConfig::named("bogus").is_none());
        let refused = only(|c| c.keep_prob = 1.5).validate().unwrap_err();
        assert_eq!(refused.key, "perturb.keep_prob");
        let refused = only(|c| c.straight_length_m = [2.0, 1.0]).validate();
        assert_eq!(refused.unwrap_err().key, "perturb.straight_length_m");
        let cands = perturbed_candidates(
            &[vec![g.clone()]],
            &[vec![n.clone(), g.clone()]],
            5,
            &PerturbConfig::default(),
            &mut rng,
        );
        assert_eq!((cands.len(), cands[0].len()), (1, 5));
    }

    #[test]
    fn network_units_are_clipped_scaled_deltas() {
        let chunk: Vec<[f64; 2]> = (1..=24)
            .map(|k| [0.1 * k as f64, if k == 3 { 1.0 } else { 0.0 }])
            .collect();
        let u: [[f32; 2]; 24] = network_units(&chunk, 4.0);
        assert!((u[0][0] - 0.4).abs() < 1e-6 && (u[5][0] - 0.4).abs() < 1e-6);
        assert_eq!(u[2][1], 1.0);
        assert_eq!(u[3][1], -1.0);
    }
}
