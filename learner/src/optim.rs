//! Adam (Kingma & Ba) with its state visible, so that checkpoints can hold the moments and
//! a resumed run continues exactly; and the global gradient-norm clip.

use candle_core::backprop::GradStore;
use candle_core::{Tensor, Var};

/// Adam's hyperparameters (no weight decay: neither pretraining nor the RL updates use it).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct AdamConfig {
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
}

impl Default for AdamConfig {
    fn default() -> Self {
        AdamConfig {
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
        }
    }
}

/// Adam over a fixed list of variables.
pub struct Adam {
    vars: Vec<Var>,
    m: Vec<Tensor>,
    v: Vec<Tensor>,
    /// Steps taken.
    t: u64,
    config: AdamConfig,
}

impl Adam {
    pub fn new(vars: Vec<Var>, config: AdamConfig) -> candle_core::Result<Adam> {
        let m = vars
            .iter()
            .map(|v| v.as_tensor().zeros_like())
            .collect::<candle_core::Result<Vec<_>>>()?;
        Ok(Adam {
            v: m.clone(),
            m,
            vars,
            t: 0,
            config,
        })
    }

    pub fn steps(&self) -> u64 {
        self.t
    }

    /// One update at learning rate `lr`; variables without a gradient keep their values
    /// and moments.
    pub fn step(&mut self, grads: &GradStore, lr: f64) -> candle_core::Result<()> {
        self.t += 1;
        let AdamConfig { beta1, beta2, eps } = self.config;
        let t = self.t as i32;
        let (c1, c2) = (1.0 - beta1.powi(t), 1.0 - beta2.powi(t));
        for ((var, m), v) in self.vars.iter().zip(&mut self.m).zip(&mut self.v) {
            let Some(g) = grads.get(var.as_tensor()) else {
                continue;
            };
            // Gradients carry their backward graph (they are computed from tracked
            // variables); detached moments keep one step's graph from holding every
            // earlier one alive (it grew by ~5 MB per pretraining step).
            let g = g.detach();
            *m = ((&*m * beta1)? + (&g * (1.0 - beta1))?)?.detach();
            *v = ((&*v * beta2)? + (g.sqr()? * (1.0 - beta2))?)?.detach();
            let update = ((&*m / c1)? / ((&*v / c2)?.sqrt()? + eps)?)?;
            var.set(&(var.as_tensor() - (update * lr)?)?)?;
        }
        Ok(())
    }

    /// The moments as named tensors (`{prefix}m.{i}`, `{prefix}v.{i}`) and the step count.
    pub fn state(&self, prefix: &str) -> (Vec<(String, Tensor)>, u64) {
        let mut out = Vec::with_capacity(2 * self.m.len());
        for (i, (m, v)) in self.m.iter().zip(&self.v).enumerate() {
            out.push((format!("{prefix}m.{i:04}"), m.clone()));
            out.push((format!("{prefix}v.{i:04}"), v.clone()));
        }
        (out, self.t)
    }

    /// Restores [`Adam::state`]; every moment must be present with its variable's shape.
    pub fn load_state(
        &mut self,
        tensors: &[(String, Tensor)],
        prefix: &str,
        t: u64,
    ) -> Result<(), String> {
        let find = |name: String, like: &Tensor| -> Result<Tensor, String> {
            let (_, x) = tensors
                .iter()
                .find(|(n, _)| *n == name)
                .ok_or_else(|| format!("optimiser state {name} is missing"))?;
            if x.dims() != like.dims() {
                return Err(format!(
                    "optimiser state {name} has shape {:?}, the variable {:?}",
                    x.dims(),
                    like.dims()
                ));
            }
            Ok(x.clone())
        };
        let mut m = Vec::with_capacity(self.m.len());
        let mut v = Vec::with_capacity(self.v.len());
        for (i, var) in self.vars.iter().enumerate() {
            m.push(find(format!("{prefix}m.{i:04}"), var.as_tensor())?);
            v.push(find(format!("{prefix}v.{i:04}"), var.as_tensor())?);
        }
        (self.m, self.v, self.t) = (m, v, t);
        Ok(())
    }
}

/// A learning rate going linearly from `lr` to `lr_final` over `span` steps, then
/// constant; `t` = steps taken.
pub fn linear_decay(lr: f64, lr_final: f64, t: f64, span: f64) -> f64 {
    let frac = (t / span.max(1.0)).min(1.0);
    lr + (lr_final - lr) * frac
}

/// Linear warm-up to `lr` over `warmup` steps, then [`linear_decay`] to `lr_final` at `steps`.
pub fn warmup_then_decay(lr: f64, lr_final: f64, warmup: usize, steps: usize, step: usize) -> f64 {
    if step < warmup {
        return lr * (step + 1) as f64 / warmup as f64;
    }
    let span = steps.saturating_sub(warmup) as f64;
    linear_decay(lr, lr_final, (step - warmup) as f64, span)
}

/// The all-reduce mean of DDP: the elementwise mean over `parts` of each variable's
/// gradient (a variable missing from a part counts as a zero there).
pub fn mean_gradients(parts: Vec<GradStore>, vars: &[Var]) -> candle_core::Result<GradStore> {
    let n = parts.len().max(1) as f64;
    let mut parts = parts.into_iter();
    let Some(mut out) = parts.next() else {
        return Err(candle_core::Error::Msg("no gradients to average".into()));
    };
    let mut sums: Vec<Option<Tensor>> = vars.iter().map(|v| out.remove(v.as_tensor())).collect();
    for mut g in parts {
        for (sum, v) in sums.iter_mut().zip(vars) {
            if let Some(x) = g.remove(v.as_tensor()) {
                *sum = Some(match sum.take() {
                    Some(acc) => (acc + x)?,
                    None => x,
                });
            }
        }
    }
    for (sum, v) in sums.into_iter().zip(vars) {
        if let Some(sum) = sum {
            out.insert(v.as_tensor(), (sum / n)?);
        }
    }
    Ok(out)
}

/// Scales every gradient of `vars` so that their global norm is at most `max_norm`; returns
/// the norm before clipping.
pub fn clip_grad_norm(
    grads: &mut GradStore,
    vars: &[Var],
    max_norm: f64,
) -> candle_core::Result<f64> {
    let mut total = 0.0f64;
    for v in vars {
        if let Some(g) = grads.get(v.as_tensor()) {
            total += f64::from(g.sqr()?.sum_all()?.to_scalar::<f32>()?);
        }
    }
    let norm = total.sqrt();
    if norm > max_norm && norm.is_finite() {
        let scale = max_norm / norm;
        for v in vars {
            if let Some(g) = grads.remove(v.as_tensor()) {
                grads.insert(v.as_tensor(), (g * scale)?);
            }
        }
    }
    Ok(norm)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn adam_minimises_a_quadratic_and_its_state_resumes_exactly() {
        let x = Var::new(&[3f32, -2.0], &Device::Cpu).unwrap();
        let mut opt = Adam::new(vec![x.clone()], AdamConfig::default()).unwrap();
        let loss = |x: &Var| x.as_tensor().sqr().unwrap().sum_all().unwrap();
        for _ in 0..300 {
            let grads = loss(&x).backward().unwrap();
            opt.step(&grads, 0.05).unwrap();
        }
        assert!(loss(&x).to_scalar::<f32>().unwrap() < 1e-3);

        // Two optimisers, the second restored from the first's state, take identical steps.
        let y = Var::new(&[1f32, 1.0], &Device::Cpu).unwrap();
        let (state, t) = opt.state("opt.");
        let mut again = Adam::new(vec![y.clone()], AdamConfig::default()).unwrap();
        again.load_state(&state, "opt.", t).unwrap();
        x.set(y.as_tensor()).unwrap();
        for _ in 0..3 {
            opt.step(&loss(&x).backward().unwrap(), 0.05).unwrap();
            again.step(&loss(&y).backward().unwrap(), 0.05).unwrap();
        }
        let (a, b) = (x.to_vec1::<f32>().unwrap(), y.to_vec1::<f32>().unwrap());
        assert_eq!(a, b);
        assert!(again.load_state(&state[1..], "opt.", t).is_err());
    }

    #[test]
    fn clipping_bounds_the_global_norm() {
        let x = Var::new(&[3f32, 4.0], &Device::Cpu).unwrap();
        let mut grads = (x.as_tensor() * 10.0)
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        let norm = clip_grad_norm(&mut grads, std::slice::from_ref(&x), 1.0).unwrap();
        assert!((norm - 200f64.sqrt()).abs() < 1e-4);
        let g = grads.get(x.as_tensor()).unwrap().to_vec1::<f32>().unwrap();
        assert!((g[0].hypot(g[1]) - 1.0).abs() < 1e-5);
    }
}
