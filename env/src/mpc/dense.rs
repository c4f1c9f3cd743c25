//! [`MpcSolver::Dense`](super::MpcSolver::Dense): condensed single shooting, the 2N × 2N
//! Gauss-Newton Hessian JᵀQJ + R and a projected-Newton box QP (Bertsekas 1982), O(N³).
//! The per-stage blocks are nalgebra's fixed-size matrices; the free set's dense Cholesky
//! factor is faer's.

use faer::linalg::solvers::{Llt, Solve};
use faer::{Col, Mat, Side};

use super::dynamics::{half_cost, rollout, state_error};
use super::linalg::{Mat2, Mat3, Mat32, Vec2, Vec3, clamp, dot, quadratic_form, symmetric};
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
                dense.sensitivity[k * n + j] = self.a[k] * dense.sensitivity[(k - 1) * n + j];
            }
        }
        let r = Mat2::from_diagonal(&Vec2::from(config.r));
        let qn = Vec3::from(config.state_weights(n));
        let e = Vec3::from(state_error(self.states[n], self.reference[n - 1]));
        let mut p = Mat3::from_diagonal(&qn);
        let mut lambda = qn.component_mul(&e);
        for j in (0..n).rev() {
            // Here p = P_{j+1}, lambda = λ_{j+1}.
            let b = &self.b[j];
            let pb = p * b;
            for i in 0..=j {
                let mut block = dense.sensitivity[j * n + i].tr_mul(&pb);
                if i == j {
                    block += r;
                }
                for (row, col) in [(0, 0), (0, 1), (1, 0), (1, 1)] {
                    let value = block[(row, col)];
                    dense.hessian[(2 * i + row) * dim + 2 * j + col] = value;
                    dense.hessian[(2 * j + col) * dim + 2 * i + row] = value;
                }
            }
            let gradient = r * Vec2::from(self.controls[j]) + b.tr_mul(&lambda);
            dense.gradient[2 * j..2 * j + 2].copy_from_slice(gradient.as_slice());
            if j >= 1 {
                let a = &self.a[j];
                let q = Vec3::from(config.state_weights(j));
                let e = Vec3::from(state_error(self.states[j], self.reference[j - 1]));
                p = symmetric(Mat3::from_diagonal(&q) + a.tr_mul(&(p * a)));
                lambda = q.component_mul(&e) + a.tr_mul(&lambda);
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
#[derive(Clone, Default)]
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
    /// Cholesky factor of H restricted to the free set.
    factor: Option<Llt<f64>>,
}

impl DenseScratch {
    pub(super) fn new(n: usize) -> Self {
        let dim = 2 * n;
        DenseScratch {
            sensitivity: vec![Mat32::zeros(); n * n],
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
            factor: None,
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
        // H changed since the last call: no factor carries over.
        self.factor = None;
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
            let nf = self.free.len();
            if self.factor.is_none() || self.factored != self.free {
                let free = &self.free;
                let block = Mat::from_fn(nf, nf, |r, c| self.hessian[free[r] * dim + free[c]]);
                // Not positive definite cannot happen with R > 0 unless numbers overflow.
                self.factor = block.llt(Side::Lower).ok();
                self.factored.clone_from(&self.free);
            }
            let Some(factor) = &self.factor else {
                break;
            };
            let mut newton = Col::from_fn(nf, |r| -self.qp_gradient[self.free[r]]);
            factor.solve_in_place(&mut newton);
            self.qp_direction.fill(0.0);
            for (&i, d) in self.free.iter().zip(newton.iter()) {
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
