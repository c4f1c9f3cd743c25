//! [`MpcSolver::Riccati`](super::MpcSolver::Riccati): Gauss-Newton iLQR with box-constrained
//! controls (Tassa, Mansard & Todorov 2014), an O(N) Riccati backward pass with a box QP per stage.

use super::dynamics::{half_cost, rk4, state_error};
use super::linalg::{Mat2, Mat3, Mat23, clamp, diagonal3, dot, mul2v, mul33, mul332, symmetrize};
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
        let qn = config.state_weights(n);
        let e = state_error(self.states[n], self.reference[n - 1]);
        let mut vx: [f64; 3] = std::array::from_fn(|i| qn[i] * e[i]);
        let mut vxx: Mat3 = diagonal3(qn);
        let (mut d1, mut d2) = (0.0, 0.0);
        for k in (0..n).rev() {
            let (a, b, u) = (&self.a[k], &self.b[k], self.controls[k]);
            // x_0 is given: only states 1..N carry a cost.
            let (lx, lxx) = if k >= 1 {
                let q = config.state_weights(k);
                let e = state_error(self.states[k], self.reference[k - 1]);
                (std::array::from_fn(|i| q[i] * e[i]), diagonal3(q))
            } else {
                ([0.0; 3], [[0.0; 3]; 3])
            };
            let vxx_a = mul33(&vxx, a);
            let vxx_b = mul332(&vxx, b);
            let qx: [f64; 3] =
                std::array::from_fn(|i| lx[i] + (0..3).map(|r| a[r][i] * vx[r]).sum::<f64>());
            let qu: [f64; 2] = std::array::from_fn(|i| {
                config.r[i] * u[i] + (0..3).map(|r| b[r][i] * vx[r]).sum::<f64>()
            });
            let qxx: Mat3 = std::array::from_fn(|i| {
                std::array::from_fn(|j| {
                    lxx[i][j] + (0..3).map(|r| a[r][i] * vxx_a[r][j]).sum::<f64>()
                })
            });
            let quu: Mat2 = std::array::from_fn(|i| {
                std::array::from_fn(|j| {
                    let r = if i == j { config.r[i] } else { 0.0 };
                    r + (0..3).map(|m| b[m][i] * vxx_b[m][j]).sum::<f64>()
                })
            });
            let qux: Mat23 = std::array::from_fn(|i| {
                std::array::from_fn(|j| (0..3).map(|m| b[m][i] * vxx_a[m][j]).sum::<f64>())
            });
            let lower = [-config.v_max - u[0], -config.w_max - u[1]];
            let upper = [config.v_max - u[0], config.w_max - u[1]];
            let (step, free) = box_qp_2(&quu, qu, lower, upper);
            let gain = free_gain(&quu, &qux, free);
            // V_x = Q_x + Kᵀ Q_uu k + Kᵀ Q_u + Q_uxᵀ k ; V_xx = Q_xx + Kᵀ Q_uu K + Kᵀ Q_ux + Q_uxᵀ K
            let quu_step = mul2v(&quu, step);
            vx = std::array::from_fn(|i| {
                qx[i]
                    + (0..2)
                        .map(|r| gain[r][i] * (quu_step[r] + qu[r]) + qux[r][i] * step[r])
                        .sum::<f64>()
            });
            let quu_gain: Mat23 = std::array::from_fn(|i| {
                std::array::from_fn(|j| (0..2).map(|m| quu[i][m] * gain[m][j]).sum::<f64>())
            });
            let mut next: Mat3 = std::array::from_fn(|i| {
                std::array::from_fn(|j| {
                    qxx[i][j]
                        + (0..2)
                            .map(|r| {
                                gain[r][i] * quu_gain[r][j]
                                    + gain[r][i] * qux[r][j]
                                    + qux[r][i] * gain[r][j]
                            })
                            .sum::<f64>()
                })
            });
            symmetrize(&mut next);
            vxx = next;
            d1 += step[0] * qu[0] + step[1] * qu[1];
            d2 += 0.5 * (step[0] * quu_step[0] + step[1] * quu_step[1]);
            self.ddp.steps[k] = step;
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
            let dx: [f64; 3] = std::array::from_fn(|i| x[i] - self.states[k][i]);
            let (step, gain) = (self.ddp.steps[k], &self.ddp.gains[k]);
            let u: Control = std::array::from_fn(|i| {
                self.controls[k][i]
                    + alpha * step[i]
                    + (0..3).map(|j| gain[i][j] * dx[j]).sum::<f64>()
            });
            let u = self.config.clamp_control(u);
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
pub(super) struct DdpScratch {
    pub(super) steps: Vec<Control>,
    pub(super) gains: Vec<Mat23>,
}

/// Exact minimiser of ½ dᵀ H d + gᵀ d over lower ≤ d ≤ upper for a 2 × 2 positive definite H
/// (lower ≤ 0 ≤ upper), and which coordinates are free (not on a bound). If the unconstrained
/// minimiser is outside the box, the optimum lies on an edge: on the edge d_i = bound the best
/// d_j is the clamped 1-D minimiser, and the best of the four edges is the optimum.
fn box_qp_2(h: &Mat2, g: [f64; 2], lower: [f64; 2], upper: [f64; 2]) -> ([f64; 2], [bool; 2]) {
    let det = h[0][0] * h[1][1] - h[0][1] * h[1][0];
    let unconstrained = [
        (-g[0] * h[1][1] + g[1] * h[0][1]) / det,
        (-g[1] * h[0][0] + g[0] * h[1][0]) / det,
    ];
    let inside = |d: [f64; 2]| (0..2).all(|i| d[i] >= lower[i] && d[i] <= upper[i]);
    if inside(unconstrained) {
        return (unconstrained, [true, true]);
    }
    let objective = |d: [f64; 2]| 0.5 * dot(&mul2v(h, d), &d) + dot(&g, &d);
    let mut best = ([0.0; 2], objective([0.0; 2]));
    for i in 0..2 {
        let j = 1 - i;
        for bound in [lower[i], upper[i]] {
            let mut d = [0.0; 2];
            d[i] = bound;
            d[j] = clamp((-g[j] - h[j][i] * bound) / h[j][j], lower[j], upper[j]);
            let value = objective(d);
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
    match free {
        [true, true] => {
            let det = quu[0][0] * quu[1][1] - quu[0][1] * quu[1][0];
            let inverse = [
                [quu[1][1] / det, -quu[0][1] / det],
                [-quu[1][0] / det, quu[0][0] / det],
            ];
            std::array::from_fn(|i| {
                std::array::from_fn(|j| -(inverse[i][0] * qux[0][j] + inverse[i][1] * qux[1][j]))
            })
        }
        [true, false] => [std::array::from_fn(|j| -qux[0][j] / quu[0][0]), [0.0; 3]],
        [false, true] => [[0.0; 3], std::array::from_fn(|j| -qux[1][j] / quu[1][1])],
        [false, false] => [[0.0; 3]; 2],
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn box_qp_2_is_exact() {
        // Against a fine grid over the box.
        let h = [[2.0, 0.6], [0.6, 0.5]];
        for g in [[3.0, -1.0], [-0.5, 0.2], [0.1, 0.1], [-4.0, -4.0]] {
            let (lower, upper) = ([-0.4, -1.0], [0.3, 0.2]);
            let (d, _) = box_qp_2(&h, g, lower, upper);
            let objective = |d: [f64; 2]| 0.5 * dot(&mul2v(&h, d), &d) + dot(&g, &d);
            let mut best = f64::INFINITY;
            for a in 0..=200 {
                for b in 0..=200 {
                    let p = [
                        lower[0] + (upper[0] - lower[0]) * a as f64 / 200.0,
                        lower[1] + (upper[1] - lower[1]) * b as f64 / 200.0,
                    ];
                    best = best.min(objective(p));
                }
            }
            assert!(objective(d) <= best + 1e-12, "g = {g:?}: {d:?}");
        }
    }
}
