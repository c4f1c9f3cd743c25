//! [`MpcSolver::Dense`](super::MpcSolver::Dense): condensed single shooting, the 2N × 2N
//! Gauss-Newton Hessian JᵀQJ + R and a projected-Newton box QP (Bertsekas 1982), O(N³).

use super::dynamics::{half_cost, rollout, state_error};
use super::linalg::{Mat32, clamp, diagonal3, dot, mul33, mul332, quadratic_form, symmetrize};
use super::{ARMIJO, LINE_SEARCH_STEPS, Mpc};

/// Iteration cap of the dense projected-Newton box QP.
const QP_MAX_ITERATIONS: usize = 50;

impl Mpc {
    /// One dense single-shooting iteration; the new half cost, or None when converged or stuck.
    pub(super) fn dense_iteration(&mut self, cost: f64) -> Option<f64> {
        self.linearize();
        self.condense();
        let config = &self.config;
        let dense = &mut self.dense;
        for (k, u) in self.controls.iter().enumerate() {
            dense.lower[2 * k] = -config.v_max - u[0];
            dense.upper[2 * k] = config.v_max - u[0];
            dense.lower[2 * k + 1] = -config.w_max - u[1];
            dense.upper[2 * k + 1] = config.w_max - u[1];
        }
        dense.solve_box_qp();
        let dim = 2 * config.horizon;
        let d1: f64 = (0..dim).map(|i| dense.gradient[i] * dense.step[i]).sum();
        let d2 = 0.5 * quadratic_form(&dense.hessian, &dense.step);
        if self.converged(d1, d2, cost) {
            return None;
        }
        self.line_search(cost, d1, d2, Mpc::dense_trial)
    }

    /// Condensed Gauss-Newton model of the half cost in the control step d:
    /// ½ dᵀ H d + gᵀ d with H = Sᵀ Q̄ S + R̄, g = Sᵀ Q̄ e + R̄ u, S_{k,j} = ∂x_k/∂u_j.
    /// O(N²) instead of the naive O(N³): H_ij = S_{j+1,i}ᵀ P_{j+1} B_j for i ≤ j, where
    /// P_k = Q_k + A_kᵀ P_{k+1} A_k collects the weights of all later states, and g by the
    /// adjoint recursion λ_k = Q_k e_k + A_kᵀ λ_{k+1}.
    fn condense(&mut self) {
        let config = &self.config;
        let n = config.horizon;
        let dim = 2 * n;
        let dense = &mut self.dense;
        // Sensitivities S_{k,j} for k > j at index (k − 1)·N + j.
        for j in 0..n {
            dense.sensitivity[j * n + j] = self.b[j];
            for k in j + 1..n {
                dense.sensitivity[k * n + j] =
                    mul332(&self.a[k], &dense.sensitivity[(k - 1) * n + j]);
            }
        }
        let qn = config.state_weights(n);
        let e = state_error(self.states[n], self.reference[n - 1]);
        let mut p = diagonal3(qn);
        let mut lambda: [f64; 3] = std::array::from_fn(|i| qn[i] * e[i]);
        for j in (0..n).rev() {
            // Here p = P_{j+1}, lambda = λ_{j+1}.
            let b = &self.b[j];
            let pb = mul332(&p, b);
            for i in 0..=j {
                let s = &dense.sensitivity[j * n + i];
                for (r, c) in [(0, 0), (0, 1), (1, 0), (1, 1)] {
                    let value: f64 = (0..3).map(|m| s[m][r] * pb[m][c]).sum();
                    let value = if i == j && r == c {
                        value + config.r[r]
                    } else {
                        value
                    };
                    dense.hessian[(2 * i + r) * dim + 2 * j + c] = value;
                    dense.hessian[(2 * j + c) * dim + 2 * i + r] = value;
                }
            }
            let gradient: [f64; 2] = std::array::from_fn(|r| {
                config.r[r] * self.controls[j][r] + (0..3).map(|m| b[m][r] * lambda[m]).sum::<f64>()
            });
            dense.gradient[2 * j..2 * j + 2].copy_from_slice(&gradient);
            if j >= 1 {
                let a = &self.a[j];
                let q = config.state_weights(j);
                let e = state_error(self.states[j], self.reference[j - 1]);
                let pa = mul33(&p, a);
                p = std::array::from_fn(|r| {
                    std::array::from_fn(|c| {
                        let diagonal = if r == c { q[r] } else { 0.0 };
                        diagonal + (0..3).map(|m| a[m][r] * pa[m][c]).sum::<f64>()
                    })
                });
                symmetrize(&mut p);
                lambda = std::array::from_fn(|r| {
                    q[r] * e[r] + (0..3).map(|m| a[m][r] * lambda[m]).sum::<f64>()
                });
            }
        }
    }

    /// Open-loop trial u + α d (feasible for α ∈ [0, 1]: the box is convex).
    fn dense_trial(&mut self, alpha: f64) -> f64 {
        for (k, u) in self.trial_controls.iter_mut().enumerate() {
            let step = [self.dense.step[2 * k], self.dense.step[2 * k + 1]];
            *u = [
                self.controls[k][0] + alpha * step[0],
                self.controls[k][1] + alpha * step[1],
            ];
        }
        for k in 0..self.config.horizon {
            self.trial_controls[k] = self.config.clamp_control(self.trial_controls[k]);
        }
        rollout(
            self.x0,
            &self.trial_controls,
            self.config.dt,
            &mut self.trial_states,
        );
        half_cost(
            &self.config,
            &self.reference,
            &self.trial_states,
            &self.trial_controls,
        )
    }
}

/// Dense single shooting's buffers (empty unless that solver is configured).
#[derive(Default)]
pub(super) struct DenseScratch {
    /// S_{k,j} at (k − 1)·N + j.
    sensitivity: Vec<Mat32>,
    /// 2N × 2N, row-major.
    hessian: Vec<f64>,
    gradient: Vec<f64>,
    lower: Vec<f64>,
    upper: Vec<f64>,
    step: Vec<f64>,
    /// Scratch of the box QP: its gradient, a trial point, the free set and its Cholesky factor.
    qp_gradient: Vec<f64>,
    qp_trial: Vec<f64>,
    qp_direction: Vec<f64>,
    free: Vec<usize>,
    /// The free set `factor` belongs to (refactored only when the free set changes).
    factored: Vec<usize>,
    factor: Vec<f64>,
    newton: Vec<f64>,
}

impl DenseScratch {
    pub(super) fn new(n: usize) -> Self {
        let dim = 2 * n;
        DenseScratch {
            sensitivity: vec![[[0.0; 2]; 3]; n * n],
            hessian: vec![0.0; dim * dim],
            gradient: vec![0.0; dim],
            lower: vec![0.0; dim],
            upper: vec![0.0; dim],
            step: vec![0.0; dim],
            qp_gradient: vec![0.0; dim],
            qp_trial: vec![0.0; dim],
            qp_direction: vec![0.0; dim],
            free: Vec::with_capacity(dim),
            factored: Vec::with_capacity(dim),
            factor: vec![0.0; dim * dim],
            newton: vec![0.0; dim],
        }
    }

    /// Projected Newton (Bertsekas 1982) for min ½ dᵀ H d + gᵀ d, lower ≤ d ≤ upper, from
    /// d = 0 (feasible: the current controls are). A coordinate is clamped when it sits on a
    /// bound and the gradient pushes it outwards; the Newton step is taken on the free ones,
    /// then projected onto the box with an Armijo backtrack. The result is feasible and never
    /// raises the model above 0, so it is a descent step even if the cap is hit.
    fn solve_box_qp(&mut self) {
        let dim = self.gradient.len();
        self.step.fill(0.0);
        let scale = 1.0 + self.gradient.iter().fold(0.0_f64, |m, g| m.max(g.abs()));
        let mut value = 0.0;
        let mut have_factor = false;
        for _ in 0..QP_MAX_ITERATIONS {
            for i in 0..dim {
                let row = &self.hessian[i * dim..(i + 1) * dim];
                self.qp_gradient[i] = self.gradient[i] + dot(row, &self.step);
            }
            self.free.clear();
            let mut largest = 0.0_f64;
            for i in 0..dim {
                let g = self.qp_gradient[i];
                let clamped = (self.step[i] <= self.lower[i] && g > 0.0)
                    || (self.step[i] >= self.upper[i] && g < 0.0);
                if !clamped {
                    self.free.push(i);
                    largest = largest.max(g.abs());
                }
            }
            if largest <= 1e-12 * scale {
                break;
            }
            if !have_factor || self.factored != self.free {
                if !cholesky(&self.hessian, dim, &self.free, &mut self.factor) {
                    break;
                }
                self.factored.clone_from(&self.free);
                have_factor = true;
            }
            let nf = self.free.len();
            for (r, &i) in self.free.iter().enumerate() {
                self.newton[r] = -self.qp_gradient[i];
            }
            cholesky_solve(&self.factor, nf, &mut self.newton[..nf]);
            self.qp_direction.fill(0.0);
            for (&i, d) in self.free.iter().zip(&self.newton) {
                self.qp_direction[i] = *d;
            }
            let mut beta = 1.0;
            let mut accepted = false;
            for _ in 0..LINE_SEARCH_STEPS {
                for i in 0..dim {
                    self.qp_trial[i] = clamp(
                        self.step[i] + beta * self.qp_direction[i],
                        self.lower[i],
                        self.upper[i],
                    );
                }
                let trial_value = 0.5 * quadratic_form(&self.hessian, &self.qp_trial)
                    + dot(&self.gradient, &self.qp_trial);
                let decrease: f64 = (0..dim)
                    .map(|i| self.qp_gradient[i] * (self.qp_trial[i] - self.step[i]))
                    .sum();
                if trial_value <= value + ARMIJO * decrease {
                    accepted = trial_value < value;
                    value = trial_value;
                    std::mem::swap(&mut self.step, &mut self.qp_trial);
                    break;
                }
                beta *= 0.5;
            }
            if !accepted {
                break;
            }
        }
    }
}

/// Cholesky factor L (row-major, |free| × |free|) of H restricted to `free`; false if that
/// block is not positive definite (cannot happen with R > 0 unless numbers overflow).
fn cholesky(h: &[f64], dim: usize, free: &[usize], factor: &mut [f64]) -> bool {
    let nf = free.len();
    for r in 0..nf {
        for c in 0..=r {
            let mut sum = h[free[r] * dim + free[c]];
            for m in 0..c {
                sum -= factor[r * nf + m] * factor[c * nf + m];
            }
            if r == c {
                if sum.is_nan() || sum <= 0.0 {
                    return false;
                }
                factor[r * nf + r] = sum.sqrt();
            } else {
                factor[r * nf + c] = sum / factor[c * nf + c];
            }
        }
    }
    true
}

/// Solves L Lᵀ x = b in place with the factor of [`cholesky`].
fn cholesky_solve(factor: &[f64], nf: usize, b: &mut [f64]) {
    for r in 0..nf {
        let sum: f64 = (0..r).map(|m| factor[r * nf + m] * b[m]).sum();
        b[r] = (b[r] - sum) / factor[r * nf + r];
    }
    for r in (0..nf).rev() {
        let sum: f64 = (r + 1..nf).map(|m| factor[m * nf + r] * b[m]).sum();
        b[r] = (b[r] - sum) / factor[r * nf + r];
    }
}
