//! [`MpcSolver::Riccati`](super::MpcSolver::Riccati): Gauss-Newton iLQR with box-constrained
//! controls (Tassa, Mansard & Todorov 2014), an O(N) Riccati backward pass with a box QP per stage.

use super::dynamics::{half_cost, rk4, state_error};
use super::linalg::{Mat2, Mat3, Mat23, Vec2, Vec3, clamp, symmetric};
use super::{Control, Mpc};

impl Mpc {
    /// One box-DDP iteration; the new half cost, or None when converged or stuck.
    pub(super) fn ddp_iteration(&mut self, cost: f64) -> Option<f64> {
        self.linearize();
        let (d1, d2) = self.ddp_backward();
        if self.converged(d1, d2, cost) {
            return None;
        }
        self.line_search(cost, d1, d2, Mpc::ddp_forward)
    }

    /// Riccati recursion of the Gauss-Newton model (ℓ_xx = Q, ℓ_uu = R, no second-order
    /// dynamics terms), with each stage's control step from an exact 2-variable box QP and
    /// feedback only on the controls not at a bound (Tassa et al. 2014, Alg. 2). Returns the
    /// predicted change of the half cost as (d1, d2): ΔJ/2 ≈ α·d1 + α²·d2.
    fn ddp_backward(&mut self) -> (f64, f64) {
        let config = &self.config;
        let n = config.horizon;
        let r = Mat2::from_diagonal(&Vec2::from(config.r));
        let qn = Vec3::from(config.state_weights(n));
        let e = Vec3::from(state_error(self.states[n], self.reference[n - 1]));
        let mut vx = qn.component_mul(&e);
        let mut vxx = Mat3::from_diagonal(&qn);
        let (mut d1, mut d2) = (0.0, 0.0);
        for k in (0..n).rev() {
            let (a, b, u) = (&self.a[k], &self.b[k], Vec2::from(self.controls[k]));
            // x_0 is given: only states 1..N carry a cost.
            let (lx, lxx) = if k >= 1 {
                let q = Vec3::from(config.state_weights(k));
                let e = Vec3::from(state_error(self.states[k], self.reference[k - 1]));
                (q.component_mul(&e), Mat3::from_diagonal(&q))
            } else {
                (Vec3::zeros(), Mat3::zeros())
            };
            let (vxx_a, vxx_b) = (vxx * a, vxx * b);
            let qx = lx + a.tr_mul(&vx);
            let qu = r * u + b.tr_mul(&vx);
            let qxx = lxx + a.tr_mul(&vxx_a);
            let quu = r + b.tr_mul(&vxx_b);
            let qux = b.tr_mul(&vxx_a);
            let lower = Vec2::new(-config.v_max - u[0], -config.w_max - u[1]);
            let upper = Vec2::new(config.v_max - u[0], config.w_max - u[1]);
            let (step, free) = box_qp_2(&quu, qu, lower, upper);
            let gain = free_gain(&quu, &qux, free);
            // V_x = Q_x + Kᵀ Q_uu k + Kᵀ Q_u + Q_uxᵀ k ; V_xx = Q_xx + Kᵀ Q_uu K + Kᵀ Q_ux + Q_uxᵀ K
            let quu_step = quu * step;
            vx = qx + gain.tr_mul(&(quu_step + qu)) + qux.tr_mul(&step);
            let cross = gain.tr_mul(&qux);
            vxx = symmetric(qxx + gain.tr_mul(&(quu * gain)) + cross + cross.transpose());
            d1 += step.dot(&qu);
            d2 += 0.5 * step.dot(&quu_step);
            self.ddp.steps[k] = step.into();
            self.ddp.gains[k] = gain;
        }
        (d1, d2)
    }

    /// Closed-loop rollout u = clamp(ū + α k + K (x − x̄)); returns the trial's half cost.
    fn ddp_forward(&mut self, alpha: f64) -> f64 {
        let dt = self.config.dt;
        self.trial_states[0] = self.x0;
        for k in 0..self.config.horizon {
            let x = self.trial_states[k];
            let dx = Vec3::from(x) - Vec3::from(self.states[k]);
            let (step, gain) = (Vec2::from(self.ddp.steps[k]), &self.ddp.gains[k]);
            let u = Vec2::from(self.controls[k]) + alpha * step + gain * dx;
            let u = self.config.clamp_control(u.into());
            self.trial_controls[k] = u;
            self.trial_states[k + 1] = rk4(x, u, dt);
        }
        half_cost(
            &self.config,
            &self.reference,
            &self.trial_states,
            &self.trial_controls,
        )
    }
}

/// Box-DDP's per-stage results: control steps k and feedback gains K.
#[derive(Clone)]
pub(super) struct DdpScratch {
    pub(super) steps: Vec<Control>,
    pub(super) gains: Vec<Mat23>,
}

/// Exact minimiser of ½ dᵀ H d + gᵀ d over lower ≤ d ≤ upper for a 2 × 2 positive definite H
/// (lower ≤ 0 ≤ upper), and which coordinates are free (not on a bound). If the unconstrained
/// minimiser is outside the box, the optimum lies on an edge: on the edge d_i = bound the best
/// d_j is the clamped 1-D minimiser, and the best of the four edges is the optimum.
fn box_qp_2(h: &Mat2, g: Vec2, lower: Vec2, upper: Vec2) -> (Vec2, [bool; 2]) {
    let inside = |d: &Vec2| (0..2).all(|i| d[i] >= lower[i] && d[i] <= upper[i]);
    // H is positive definite (R > 0), so the inverse exists unless numbers overflow; then
    // the edges below decide.
    if let Some(unconstrained) = h.try_inverse().map(|inverse| -(inverse * g))
        && inside(&unconstrained)
    {
        return (unconstrained, [true, true]);
    }
    let objective = |d: &Vec2| 0.5 * d.dot(&(h * d)) + g.dot(d);
    let mut best = (Vec2::zeros(), 0.0);
    for i in 0..2 {
        let j = 1 - i;
        for bound in [lower[i], upper[i]] {
            let mut d = Vec2::zeros();
            d[i] = bound;
            d[j] = clamp((-g[j] - h[(j, i)] * bound) / h[(j, j)], lower[j], upper[j]);
            let value = objective(&d);
            if value < best.1 {
                best = (d, value);
            }
        }
    }
    let d = best.0;
    (
        d,
        std::array::from_fn(|i| d[i] > lower[i] && d[i] < upper[i]),
    )
}

/// Feedback K = −Q_uu⁻¹ Q_ux on the free controls, zero rows for the clamped ones.
fn free_gain(quu: &Mat2, qux: &Mat23, free: [bool; 2]) -> Mat23 {
    let mut gain = Mat23::zeros();
    match free {
        [true, true] => {
            if let Some(inverse) = quu.try_inverse() {
                gain = -(inverse * qux);
            }
        }
        [true, false] => gain.set_row(0, &(-qux.row(0) / quu[(0, 0)])),
        [false, true] => gain.set_row(1, &(-qux.row(1) / quu[(1, 1)])),
        [false, false] => {}
    }
    gain
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn box_qp_2_is_exact() {
        // Against a fine grid over the box.
        let h = Mat2::new(2.0, 0.6, 0.6, 0.5);
        for g in [[3.0, -1.0], [-0.5, 0.2], [0.1, 0.1], [-4.0, -4.0]] {
            let g = Vec2::from(g);
            let (lower, upper) = (Vec2::new(-0.4, -1.0), Vec2::new(0.3, 0.2));
            let (d, _) = box_qp_2(&h, g, lower, upper);
            let objective = |d: &Vec2| 0.5 * d.dot(&(h * d)) + g.dot(d);
            let mut best = f64::INFINITY;
            for a in 0..=200 {
                for b in 0..=200 {
                    let p = lower
                        + (upper - lower).component_mul(&Vec2::new(a as f64, b as f64)) / 200.0;
                    best = best.min(objective(&p));
                }
            }
            assert!(objective(&d) <= best + 1e-12, "g = {g:?}: {d:?}");
        }
    }
}
