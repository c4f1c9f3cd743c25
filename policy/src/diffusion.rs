//! DDPM with the cosine schedule, epsilon prediction, x0 clipping and the "fixed small"
//! posterior variance (docs/METHOD.md §1), and the encoding of waypoints into network units.

use candle_core::{D, Tensor};
use rand::Rng;

use crate::config::PolicyError;

/// The DDPM schedule: K steps of "squaredcos_cap_v2" (Nichol & Dhariwal 2021).
#[derive(Debug, Clone, PartialEq)]
pub struct Ddpm {
    betas: Vec<f64>,
    alpha_bar: Vec<f64>,
}

/// Largest beta the cosine schedule may take (docs/METHOD.md §1: betas capped at 0.999).
const MAX_BETA: f64 = 0.999;
/// Predicted x0 is clipped to [-X0_CLIP, X0_CLIP] (docs/METHOD.md §1).
const X0_CLIP: f64 = 1.0;

/// alpha_bar(t) of the cosine schedule, t in [0, 1].
fn cosine_alpha_bar(t: f64) -> f64 {
    ((t + 0.008) / 1.008 * std::f64::consts::FRAC_PI_2)
        .cos()
        .powi(2)
}

impl Ddpm {
    /// The cosine schedule with `steps` = K steps.
    pub fn cosine(steps: usize) -> Result<Self, PolicyError> {
        if steps == 0 {
            return Err(PolicyError::InvalidConfig(
                "the schedule needs at least one step".into(),
            ));
        }
        let k = steps as f64;
        let betas: Vec<f64> = (0..steps)
            .map(|i| {
                let t1 = i as f64 / k;
                let t2 = (i + 1) as f64 / k;
                (1.0 - cosine_alpha_bar(t2) / cosine_alpha_bar(t1)).min(MAX_BETA)
            })
            .collect();
        let alpha_bar = betas
            .iter()
            .scan(1.0, |prod, beta| {
                *prod *= 1.0 - beta;
                Some(*prod)
            })
            .collect();
        Ok(Self { betas, alpha_bar })
    }

    /// K.
    pub fn steps(&self) -> usize {
        self.betas.len()
    }

    fn check(&self, k: usize) -> Result<(), PolicyError> {
        if k >= self.steps() {
            return Err(PolicyError::Step {
                k,
                steps: self.steps(),
            });
        }
        Ok(())
    }

    /// alpha_bar_k, the signal fraction of x_k.
    pub fn alpha_bar(&self, k: usize) -> Result<f64, PolicyError> {
        self.check(k)?;
        Ok(self.alpha_bar[k])
    }

    /// alpha_bar_{k-1}, with alpha_bar_{-1} = 1.
    fn alpha_bar_prev(&self, k: usize) -> f64 {
        if k == 0 { 1.0 } else { self.alpha_bar[k - 1] }
    }

    /// sigma_k of the "fixed small" posterior variance: sqrt(beta~_k),
    /// beta~_k = (1 - alpha_bar_{k-1}) / (1 - alpha_bar_k) * beta_k.
    pub fn sigma(&self, k: usize) -> Result<f64, PolicyError> {
        self.check(k)?;
        let variance = (1.0 - self.alpha_bar_prev(k)) / (1.0 - self.alpha_bar[k]) * self.betas[k];
        Ok(variance.max(1e-20).sqrt())
    }

    /// Forward process: x_k = sqrt(alpha_bar_k) x0 + sqrt(1 - alpha_bar_k) eps.
    pub fn add_noise(&self, x0: &Tensor, eps: &Tensor, k: usize) -> Result<Tensor, PolicyError> {
        let ab = self.alpha_bar(k)?;
        Ok(((x0 * ab.sqrt())? + (eps * (1.0 - ab).sqrt())?)?)
    }

    /// [`Ddpm::add_noise`] with its own step for every row of x0 ([N, ...], `ks` [N]).
    pub fn add_noise_rows(
        &self,
        x0: &Tensor,
        eps: &Tensor,
        ks: &[usize],
    ) -> Result<Tensor, PolicyError> {
        let mut shape = vec![ks.len()];
        shape.resize(x0.rank(), 1);
        let mut signal = Vec::with_capacity(ks.len());
        let mut noise = Vec::with_capacity(ks.len());
        for &k in ks {
            let ab = self.alpha_bar(k)?;
            signal.push(ab.sqrt() as f32);
            noise.push((1.0 - ab).sqrt() as f32);
        }
        let signal = Tensor::from_vec(signal, shape.as_slice(), x0.device())?;
        let noise = Tensor::from_vec(noise, shape.as_slice(), x0.device())?;
        Ok((x0.broadcast_mul(&signal)? + eps.broadcast_mul(&noise)?)?)
    }

    /// x0 predicted from x_k and the predicted noise, clipped to [-1, 1] (docs/METHOD.md §1).
    pub fn predict_x0(
        &self,
        x_k: &Tensor,
        eps_hat: &Tensor,
        k: usize,
    ) -> Result<Tensor, PolicyError> {
        let ab = self.alpha_bar(k)?;
        let x0 = ((x_k - (eps_hat * (1.0 - ab).sqrt())?)? / ab.sqrt())?;
        Ok(x0.clamp(-X0_CLIP, X0_CLIP)?)
    }

    /// One reverse step x_k -> x_{k-1}: the posterior mean from the clipped x0 plus sigma_k z
    /// for k > 0; at k = 0 the mean itself (which is the clipped x0). `noise` = z is required
    /// for k > 0 and ignored at k = 0.
    pub fn step(
        &self,
        x_k: &Tensor,
        eps_hat: &Tensor,
        k: usize,
        noise: Option<&Tensor>,
    ) -> Result<Tensor, PolicyError> {
        let x0 = self.predict_x0(x_k, eps_hat, k)?;
        let ab = self.alpha_bar[k];
        let ab_prev = self.alpha_bar_prev(k);
        let alpha = ab / ab_prev;
        let beta = 1.0 - alpha;
        // Posterior mean coefficients (Ho et al. 2020, eq. 7).
        let coef_x0 = ab_prev.sqrt() * beta / (1.0 - ab);
        let coef_xk = alpha.sqrt() * (1.0 - ab_prev) / (1.0 - ab);
        let mean = ((x0 * coef_x0)? + (x_k * coef_xk)?)?;
        if k == 0 {
            return Ok(mean);
        }
        let z = noise.ok_or(PolicyError::MissingNoise { k })?;
        Ok((mean + (z * self.sigma(k)?)?)?)
    }
}

/// One standard normal draw (Box–Muller), so that all noise comes from one seeded RNG.
pub fn standard_normal<R: Rng + ?Sized>(rng: &mut R) -> f64 {
    // 1 - u lies in (0, 1], so the log is finite.
    let u1 = 1.0 - rng.random::<f64>();
    let u2 = rng.random::<f64>();
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

/// Waypoints in metres (robot frame, [..., H, 2]) to network units: per-step deltas times
/// `scale` (docs/METHOD.md §1: waypoint k = cumsum(delta)[k] / 4).
pub fn waypoints_to_network(waypoints: &Tensor, scale: f64) -> Result<Tensor, PolicyError> {
    let dims = waypoints.dims();
    if dims.len() < 2 || dims[dims.len() - 2] == 0 {
        return Err(PolicyError::Shape {
            what: "waypoints",
            expected: "[..., H, channels] with H > 0".into(),
            got: dims.to_vec(),
        });
    }
    let h = dims[dims.len() - 2];
    let axis = dims.len() - 2;
    let first = waypoints.narrow(axis, 0, 1)?;
    let deltas = if h == 1 {
        first
    } else {
        let rest = (waypoints.narrow(axis, 1, h - 1)? - waypoints.narrow(axis, 0, h - 1)?)?;
        Tensor::cat(&[first, rest], axis)?
    };
    Ok((deltas * scale)?)
}

/// Network units ([..., H, 2] scaled deltas) to waypoints in metres: cumsum(delta) / `scale`.
pub fn network_to_waypoints(x: &Tensor, scale: f64) -> Result<Tensor, PolicyError> {
    if x.rank() < 2 {
        return Err(PolicyError::Shape {
            what: "network actions",
            expected: "[..., H, channels]".into(),
            got: x.dims().to_vec(),
        });
    }
    Ok((x.cumsum(D::Minus2)? / scale)?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn cosine_schedule_reproduces_reference_alpha_bar() {
        let ddpm = Ddpm::cosine(10).expect("schedule");
        let expected = [
            0.97209, 0.89871, 0.78691, 0.64748, 0.49384, 0.34081, 0.20312, 0.09405, 0.02409,
            0.00002,
        ];
        for (k, want) in expected.iter().enumerate() {
            let got = ddpm.alpha_bar(k).expect("k in range");
            assert!(
                (got - want).abs() < 1e-4,
                "alpha_bar[{k}] = {got}, want {want}"
            );
        }
        assert!(ddpm.alpha_bar(10).is_err());
    }

    #[test]
    fn step_at_zero_returns_the_clipped_x0() {
        let dev = Device::Cpu;
        let ddpm = Ddpm::cosine(10).expect("schedule");
        let x0 = Tensor::new(&[[0.5f32, -0.25], [2.0, -3.0]], &dev).expect("x0");
        let eps = Tensor::new(&[[0.1f32, 0.3], [-0.7, 1.2]], &dev).expect("eps");
        let x_k = ddpm.add_noise(&x0, &eps, 0).expect("noise");
        let back = ddpm.step(&x_k, &eps, 0, None).expect("step");
        let back: Vec<Vec<f32>> = back.to_vec2().expect("vec");
        let want = [[0.5f32, -0.25], [1.0, -1.0]];
        for (row, want_row) in back.iter().zip(want.iter()) {
            for (a, b) in row.iter().zip(want_row.iter()) {
                assert!((a - b).abs() < 1e-5, "{a} vs {b}");
            }
        }
        assert!(matches!(
            ddpm.step(&x_k, &eps, 3, None),
            Err(PolicyError::MissingNoise { k: 3 })
        ));
    }

    #[test]
    fn waypoint_encoding_round_trips() {
        let dev = Device::Cpu;
        let w = Tensor::new(&[[[0.25f32, 0.0], [0.5, 0.1], [0.6, 0.3]]], &dev).expect("w");
        let x = waypoints_to_network(&w, 4.0).expect("encode");
        let first: Vec<Vec<f32>> = x.get(0).and_then(|t| t.to_vec2()).expect("vec");
        assert!((first[0][0] - 1.0).abs() < 1e-6);
        assert!((first[1][1] - 0.4).abs() < 1e-6);
        let back = network_to_waypoints(&x, 4.0).expect("decode");
        let diff = (back - &w)
            .and_then(|d| d.abs())
            .and_then(|d| d.max_all())
            .and_then(|d| d.to_scalar::<f32>())
            .expect("diff");
        assert!(diff < 1e-6);
    }
}
