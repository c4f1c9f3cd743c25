//! RTC-style guidance of the goal-conditioned candidates toward the previously committed chunk
//! (docs/METHOD.md §6), after Black et al. 2025, "Real-time execution of action chunking flow
//! policies": on the low-noise steps, x_{k-1} = μ_k + σ_k z + sqrt(ᾱ_k) η J^T (W ⊙ (y − x̂0)),
//! with J = ∂x̂0/∂x_k taken by one vector-Jacobian product through the denoiser.

use candle_core::{Tensor, Var};

use crate::config::PolicyError;
use crate::memory::Memory;
use crate::model::Policy;

/// The prefix weights W over a chunk of `horizon` steps of which the first `valid` continue the
/// previous chunk: 1 on the first m = ⌊L/3⌋, then RTC's exponential decay c (e^c − 1)/(e − 1)
/// with c = (L − i)/(L − m + 1), and 0 from L on.
pub fn prefix_weights(horizon: usize, valid: usize) -> Vec<f32> {
    let l = valid.min(horizon);
    let m = l / 3;
    (0..horizon)
        .map(|i| {
            if i < m {
                1.0
            } else if i < l {
                let c = (l - i) as f64 / (l - m + 1) as f64;
                (c * c.exp_m1() / (std::f64::consts::E - 1.0)) as f32
            } else {
                0.0
            }
        })
        .collect()
}

/// What the goal-conditioned candidates of one sampling call are pulled toward.
#[derive(Debug, Clone)]
pub struct Guidance {
    /// y: the previous chunk in the current robot frame, network units, [B, H, 2].
    pub target: Tensor,
    /// W per state and step, [B, H]; a state with all zeros is not guided.
    pub weights: Tensor,
    /// η per candidate slot (the same for every state), length n_goal.
    pub eta: Vec<f32>,
    /// Guided steps: k < steps.
    pub steps: usize,
}

impl Guidance {
    /// Checks the shapes against B states of `n_goal` candidates with horizon `h`.
    pub(crate) fn check(&self, b: usize, n_goal: usize, h: usize) -> Result<(), PolicyError> {
        let shape = |what: &'static str, expected: String, got: &[usize]| PolicyError::Shape {
            what,
            expected,
            got: got.to_vec(),
        };
        if self.target.dims() != [b, h, 2] {
            return Err(shape(
                "guidance target",
                format!("[{b}, {h}, 2]"),
                self.target.dims(),
            ));
        }
        if self.weights.dims() != [b, h] {
            return Err(shape(
                "guidance weights",
                format!("[{b}, {h}]"),
                self.weights.dims(),
            ));
        }
        if self.eta.len() != n_goal {
            return Err(shape(
                "guidance eta",
                format!("[{n_goal}]"),
                &[self.eta.len()],
            ));
        }
        Ok(())
    }

    /// J^T (W ⊙ (y − x̂0)) and ε̂ for the goal candidates x_k [B·N, H, 2] (rows state-major)
    /// on the ft path at step k.
    pub(crate) fn gradient(
        &self,
        policy: &Policy,
        x_k: &Tensor,
        k: usize,
        memory: &Memory,
        embodiment: &Tensor,
    ) -> Result<(Tensor, Tensor), PolicyError> {
        let n = self.eta.len();
        let x = Var::from_tensor(&x_k.detach())?;
        let eps = policy.epsilon(x.as_tensor(), k, &memory.detach(), embodiment, true)?;
        let ab = policy.ddpm().alpha_bar(k)?;
        // Unclipped x̂0: the clip of the DDPM step would zero the Jacobian where it saturates.
        let x0 = ((x.as_tensor() - (&eps * (1.0 - ab).sqrt())?)? / ab.sqrt())?;
        let y = repeat_rows(&self.target, n)?;
        let w = repeat_rows(&self.weights, n)?.unsqueeze(2)?;
        let residual = w.broadcast_mul(&(y - &x0)?)?.detach();
        // d/dx Σ r ⊙ x̂0(x) with r held fixed is J^T r.
        let grads = (residual * &x0)?.sum_all()?.backward()?;
        let g = grads.get(x.as_tensor()).cloned().ok_or_else(|| {
            PolicyError::InvalidRequest("guidance: no gradient reached x_k".into())
        })?;
        Ok((g, eps.detach()))
    }

    /// sqrt(ᾱ_k) η per row, [B·N, 1, 1], for `b` states.
    pub(crate) fn scale(&self, policy: &Policy, k: usize, b: usize) -> Result<Tensor, PolicyError> {
        let root = policy.ddpm().alpha_bar(k)?.sqrt() as f32;
        let rows: Vec<f32> = (0..b)
            .flat_map(|_| self.eta.iter().map(|e| e * root))
            .collect();
        Ok(Tensor::from_vec(
            rows,
            (b * self.eta.len(), 1, 1),
            self.target.device(),
        )?)
    }
}

/// Each row of `t` repeated `n` times in place ([B, ...] → [B·n, ...]).
fn repeat_rows(t: &Tensor, n: usize) -> Result<Tensor, PolicyError> {
    let dims = t.dims();
    let mut wide = dims.to_vec();
    wide.insert(1, n);
    let mut flat = dims.to_vec();
    flat[0] *= n;
    Ok(t.unsqueeze(1)?
        .broadcast_as(wide)?
        .contiguous()?
        .reshape(flat)?)
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::config::PolicyConfig;
    use candle_core::Device;

    /// Uniform values in [lo, hi) from a seeded RNG (candle's own RNG is not seeded).
    pub(crate) fn seeded(shape: &[usize], lo: f32, hi: f32, seed: u64) -> Tensor {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let n: usize = shape.iter().product();
        let v: Vec<f32> = (0..n).map(|_| rng.random_range(lo..hi)).collect();
        Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
    }

    #[test]
    fn prefix_weights_hold_a_third_then_decay_to_zero_at_the_valid_length() {
        let w = prefix_weights(24, 24);
        assert!(w[..8].iter().all(|&x| x == 1.0), "{w:?}");
        assert!(w[8] < 1.0 && w[8] > 0.8, "{w:?}");
        assert!(w[8..].windows(2).all(|p| p[1] < p[0]), "{w:?}");
        // c = 1/17 at the last step: c (e^c − 1)/(e − 1).
        let c = 1.0f64 / 17.0;
        assert!((f64::from(w[23]) - c * c.exp_m1() / (std::f64::consts::E - 1.0)).abs() < 1e-7);
        let short = prefix_weights(24, 10);
        assert_eq!(&short[..3], &[1.0, 1.0, 1.0]);
        assert!(short[3] < 1.0 && short[9] > 0.0);
        assert!(short[10..].iter().all(|&x| x == 0.0));
        assert!(prefix_weights(24, 0).iter().all(|&x| x == 0.0));
        assert_eq!(prefix_weights(24, 40), w);
    }

    #[test]
    fn the_guidance_gradient_is_the_vector_jacobian_product_of_x0() {
        let policy = Policy::new(PolicyConfig::tiny(), &Device::Cpu).unwrap();
        let c = policy.config().clone();
        let dev = Device::Cpu;
        let depth = seeded(&[1, 1, c.depth_height, c.depth_width], 0.5, 4.0, 1);
        let goal = Tensor::new(&[[2f32, 1.0]], &dev).unwrap();
        let memory = policy
            .encode_observation(&depth, Some(&goal))
            .unwrap()
            .repeat_interleave(2)
            .unwrap();
        let ids = Tensor::new(&[0u32, 0], &dev).unwrap();
        let guide = Guidance {
            target: seeded(&[1, 24, 2], -0.5, 0.5, 2),
            weights: Tensor::new(prefix_weights(24, 18).as_slice(), &dev)
                .unwrap()
                .unsqueeze(0)
                .unwrap(),
            eta: vec![0.5, 0.05],
            steps: 6,
        };
        let k = 2;
        let x = seeded(&[2, 24, 2], -1.5, 1.5, 3);
        let (g, _) = guide.gradient(&policy, &x, k, &memory, &ids).unwrap();
        // f(x) = Σ r ⊙ x̂0(x) with r fixed at x: its directional derivative along v is g · v.
        let ab = policy.ddpm().alpha_bar(k).unwrap();
        let x0_of = |x: &Tensor| -> Tensor {
            let eps = policy.epsilon(x, k, &memory, &ids, true).unwrap();
            ((x - (eps * (1.0 - ab).sqrt()).unwrap()).unwrap() / ab.sqrt()).unwrap()
        };
        let y = repeat_rows(&guide.target, 2).unwrap();
        let w = repeat_rows(&guide.weights, 2)
            .unwrap()
            .unsqueeze(2)
            .unwrap();
        let r = w.broadcast_mul(&(y - x0_of(&x)).unwrap()).unwrap();
        let v = seeded(&[2, 24, 2], -1.0, 1.0, 4);
        let h = 2e-3;
        let f = |t: f64| -> f64 {
            let xt = (&x + (&v * t).unwrap()).unwrap();
            let s = (&r * x0_of(&xt)).unwrap().sum_all().unwrap();
            f64::from(s.to_scalar::<f32>().unwrap())
        };
        let fd = (f(h) - f(-h)) / (2.0 * h);
        let analytic = f64::from(
            (g * v)
                .unwrap()
                .sum_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap(),
        );
        assert!(
            (fd - analytic).abs() < 2e-2 * analytic.abs().max(1.0),
            "finite difference {fd} vs vjp {analytic}"
        );
    }
}
