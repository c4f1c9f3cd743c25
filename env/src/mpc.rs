//! The nonlinear MPC that turns a post-processed chunk into (v, w) commands (docs/METHOD.md §5):
//! unicycle dynamics integrated with explicit RK4, box limits on v and w, tracking cost
//! Σ (p_k − ref_k)ᵀ Q (p_k − ref_k) + u_kᵀ R u_k, solved by a Gauss-Newton SQP.
//!
//! Two formulations of the SQP's subproblem, the same optimum:
//! - [`MpcSolver::Riccati`]: Gauss-Newton iLQR with box-constrained controls (Tassa, Mansard &
//!   Todorov 2014): an O(N) Riccati backward pass that solves a 2-variable box QP per stage.
//! - [`MpcSolver::Dense`]: condensed single shooting, the 2N × 2N Gauss-Newton Hessian
//!   JᵀQJ + R and a projected-Newton box QP (Bertsekas 1982), O(N³).
//!
//! Internally the quadratic models are for J / 2; [`MpcSolution::cost`] is J.

use std::hint::black_box;
use std::time::Instant;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::chunk::{ChunkConfig, ProcessedChunk, postprocess, reference_points};

/// (x, y, θ): robot-frame position (m) and heading (rad).
type State = [f64; 3];
/// (v, w): forward speed (m/s) and yaw rate (rad/s).
type Control = [f64; 2];
type Mat3 = [[f64; 3]; 3];
/// 3 × 2: ∂state/∂control (B and the shooting sensitivities).
type Mat32 = [[f64; 2]; 3];
/// 2 × 3: control feedback gains and Q_ux.
type Mat23 = [[f64; 3]; 2];
type Mat2 = [[f64; 2]; 2];

/// Armijo constant: a step must realise this fraction of the decrease its model predicts.
const ARMIJO: f64 = 1e-4;
/// Step halvings tried by the SQP line search before it declares no progress.
const LINE_SEARCH_STEPS: usize = 12;
/// Iteration cap of the dense projected-Newton box QP.
const QP_MAX_ITERATIONS: usize = 50;
/// Largest horizon accepted: the dense solver's scratch grows as N².
const MAX_HORIZON: usize = 1000;
/// Reference segments shorter than this (m) keep the previous reference heading.
const MIN_SEGMENT: f64 = 1e-9;

/// Which formulation of the Gauss-Newton subproblem the SQP solves.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum MpcSolver {
    /// Box-DDP: O(N) Riccati recursion with a box QP per stage; the faster one at both
    /// N = 30 and N = 75 (`xnavdp bench`), hence the default.
    #[default]
    Riccati,
    /// Condensed single shooting: dense 2N × 2N Hessian and a projected-Newton box QP.
    Dense,
}

/// MPC hyperparameters; `Default` = Dingo (docs/METHOD.md §5: N = 30 at 0.1 s).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MpcConfig {
    /// Number of control steps N (30 for Dingo, 75 for G1 and Go2).
    pub horizon: usize,
    /// Control step (s): 0.1 for Dingo, 0.04 for G1 and Go2.
    pub dt: f64,
    /// |v| limit (m/s).
    pub v_max: f64,
    /// |w| limit (rad/s).
    pub w_max: f64,
    /// State weights on (x, y, θ) for states 1..N−1; θ is compared with the reference heading.
    pub q: [f64; 3],
    /// State weights on (x, y, θ) for the terminal state N.
    pub q_terminal: [f64; 3],
    /// Control weights on (v, w); must be > 0 (they make every subproblem strictly convex).
    pub r: [f64; 2],
    /// Most SQP iterations (linearisations) per solve.
    pub max_iterations: usize,
    /// Stop once the subproblem predicts a cost decrease below tolerance · (1 + cost).
    pub tolerance: f64,
    /// Formulation of the subproblem.
    pub solver: MpcSolver,
}

impl MpcConfig {
    /// The docs/METHOD.md §5 controller for a control step `dt` (s) and `horizon` steps.
    pub fn for_control_step(dt: f64, horizon: usize) -> Self {
        MpcConfig {
            horizon,
            dt,
            v_max: 0.5,
            w_max: 0.5,
            q: [10.0, 10.0, 0.0],
            q_terminal: [10.0, 10.0, 0.0],
            r: [0.05, 0.05],
            max_iterations: 50,
            tolerance: 1e-6,
            solver: MpcSolver::default(),
        }
    }

    /// Checks every field.
    pub fn validate(&self) -> Result<(), MpcError> {
        let invalid = |field, requirement| Err(MpcError::InvalidConfig { field, requirement });
        let positive = |x: f64| x.is_finite() && x > 0.0;
        let non_negative = |x: f64| x.is_finite() && x >= 0.0;
        if self.horizon == 0 || self.horizon > MAX_HORIZON {
            return invalid("horizon", "between 1 and 1000");
        }
        if !positive(self.dt) {
            return invalid("dt", "a finite number > 0");
        }
        if !positive(self.v_max) {
            return invalid("v_max", "a finite number > 0");
        }
        if !positive(self.w_max) {
            return invalid("w_max", "a finite number > 0");
        }
        if !self.q.iter().all(|&x| non_negative(x)) {
            return invalid("q", "finite numbers >= 0");
        }
        if !self.q_terminal.iter().all(|&x| non_negative(x)) {
            return invalid("q_terminal", "finite numbers >= 0");
        }
        if !self.r.iter().all(|&x| positive(x)) {
            return invalid("r", "finite numbers > 0");
        }
        if self.max_iterations == 0 {
            return invalid("max_iterations", "at least 1");
        }
        if !non_negative(self.tolerance) {
            return invalid("tolerance", "a finite number >= 0");
        }
        Ok(())
    }

    /// `u` clamped into the box |v| ≤ v_max, |w| ≤ w_max.
    fn clamp_control(&self, u: Control) -> Control {
        let (v, w) = (self.v_max, self.w_max);
        [clamp(u[0], -v, v), clamp(u[1], -w, w)]
    }

    /// State weights of state k (1..=N).
    fn state_weights(&self, k: usize) -> [f64; 3] {
        if k == self.horizon {
            self.q_terminal
        } else {
            self.q
        }
    }
}

impl Default for MpcConfig {
    fn default() -> Self {
        MpcConfig::for_control_step(0.1, 30)
    }
}

/// Why the MPC cannot be built or cannot solve.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum MpcError {
    #[error("invalid MPC config: `{field}` must be {requirement}")]
    InvalidConfig {
        field: &'static str,
        requirement: &'static str,
    },
    #[error("reference has {got} points, the horizon needs exactly {expected}")]
    ReferenceLength { expected: usize, got: usize },
    #[error("warm start has {got} controls, the horizon needs exactly {expected}")]
    WarmStartLength { expected: usize, got: usize },
    #[error("initial state is not finite")]
    NonFiniteState,
    #[error("reference point {0} is not finite")]
    NonFiniteReference(usize),
    #[error("warm-start control {0} is not finite")]
    NonFiniteWarmStart(usize),
}

/// The optimal open-loop plan.
#[derive(Clone, Debug, PartialEq)]
pub struct MpcSolution {
    /// N controls (v, w), one per control step, within the box limits.
    pub controls: Vec<[f64; 2]>,
    /// N + 1 states (x, y, θ) from x0, the RK4 rollout of `controls`.
    pub states: Vec<[f64; 3]>,
    /// The tracking cost J of this plan.
    pub cost: f64,
    /// SQP iterations (linearisations) used.
    pub iterations: usize,
}

/// A reusable MPC: owns every buffer a solve needs.
pub struct Mpc {
    config: MpcConfig,
    x0: State,
    /// (x, y, θ) for states 1..=N; θ is the heading of a unicycle driving the reference
    /// polyline forwards or backwards, whichever turns less (used when q[2] > 0 and for the
    /// initial guess).
    reference: Vec<State>,
    controls: Vec<Control>,
    states: Vec<State>,
    trial_controls: Vec<Control>,
    trial_states: Vec<State>,
    /// RK4 Jacobians ∂x_{k+1}/∂x_k and ∂x_{k+1}/∂u_k along the current trajectory.
    a: Vec<Mat3>,
    b: Vec<Mat32>,
    ddp: DdpScratch,
    dense: DenseScratch,
}

impl Mpc {
    /// Validates `config` and allocates the buffers.
    pub fn new(config: MpcConfig) -> Result<Mpc, MpcError> {
        config.validate()?;
        let n = config.horizon;
        let dense = match config.solver {
            MpcSolver::Dense => DenseScratch::new(n),
            MpcSolver::Riccati => DenseScratch::default(),
        };
        Ok(Mpc {
            x0: [0.0; 3],
            reference: vec![[0.0; 3]; n],
            controls: vec![[0.0; 2]; n],
            states: vec![[0.0; 3]; n + 1],
            trial_controls: vec![[0.0; 2]; n],
            trial_states: vec![[0.0; 3]; n + 1],
            a: vec![[[0.0; 3]; 3]; n],
            b: vec![[[0.0; 2]; 3]; n],
            ddp: DdpScratch {
                steps: vec![[0.0; 2]; n],
                gains: vec![[[0.0; 3]; 2]; n],
            },
            dense,
            config,
        })
    }

    /// The configuration it was built with.
    pub fn config(&self) -> &MpcConfig {
        &self.config
    }

    /// Solves from state `x0` to track `reference` (exactly N points, the targets of states
    /// 1..=N). `warm_start` (N controls, clamped into the box) replaces the built-in initial
    /// guess, a feed-forward of the reference; the solution never costs more than it.
    pub fn solve(
        &mut self,
        x0: [f64; 3],
        reference: &[[f64; 2]],
        warm_start: Option<&[[f64; 2]]>,
    ) -> Result<MpcSolution, MpcError> {
        let n = self.config.horizon;
        if !x0.iter().all(|x| x.is_finite()) {
            return Err(MpcError::NonFiniteState);
        }
        if reference.len() != n {
            return Err(MpcError::ReferenceLength {
                expected: n,
                got: reference.len(),
            });
        }
        if let Some(i) = reference
            .iter()
            .position(|p| !(p[0].is_finite() && p[1].is_finite()))
        {
            return Err(MpcError::NonFiniteReference(i));
        }
        if let Some(warm) = warm_start {
            if warm.len() != n {
                return Err(MpcError::WarmStartLength {
                    expected: n,
                    got: warm.len(),
                });
            }
            if let Some(i) = warm
                .iter()
                .position(|u| !(u[0].is_finite() && u[1].is_finite()))
            {
                return Err(MpcError::NonFiniteWarmStart(i));
            }
        }
        self.x0 = x0;
        self.set_reference(reference);
        match warm_start {
            Some(warm) => {
                for (u, w) in self.controls.iter_mut().zip(warm) {
                    *u = self.config.clamp_control(*w);
                }
            }
            None => self.feedforward_guess(),
        }
        rollout(self.x0, &self.controls, self.config.dt, &mut self.states);
        let mut cost = half_cost(&self.config, &self.reference, &self.states, &self.controls);
        let mut iterations = 0;
        while iterations < self.config.max_iterations {
            iterations += 1;
            let accepted = match self.config.solver {
                MpcSolver::Riccati => self.ddp_iteration(cost),
                MpcSolver::Dense => self.dense_iteration(cost),
            };
            match accepted {
                Some(new_cost) => cost = new_cost,
                None => break,
            }
        }
        Ok(MpcSolution {
            controls: self.controls.clone(),
            states: self.states.clone(),
            cost: 2.0 * cost,
            iterations,
        })
    }

    fn set_reference(&mut self, reference: &[[f64; 2]]) {
        let mut previous = [self.x0[0], self.x0[1]];
        let mut heading = self.x0[2];
        for (target, p) in self.reference.iter_mut().zip(reference) {
            let d = [p[0] - previous[0], p[1] - previous[1]];
            if d[0].hypot(d[1]) > MIN_SEGMENT {
                let forward = heading + wrap(d[1].atan2(d[0]) - heading);
                let backward = heading + wrap(d[1].atan2(d[0]) + std::f64::consts::PI - heading);
                heading = if (forward - heading).abs() <= (backward - heading).abs() {
                    forward
                } else {
                    backward
                };
            }
            *target = [p[0], p[1], heading];
            previous = *p;
        }
    }

    /// Initial guess: the (v, w) that would move a unicycle from one reference state to the
    /// next in one step, signed so that reverse references are driven in reverse.
    fn feedforward_guess(&mut self) {
        let dt = self.config.dt;
        let mut previous = self.x0;
        for k in 0..self.config.horizon {
            let target = self.reference[k];
            let (dx, dy) = (target[0] - previous[0], target[1] - previous[1]);
            let v = (dx * target[2].cos() + dy * target[2].sin()) / dt;
            let w = (target[2] - previous[2]) / dt;
            self.controls[k] = self.config.clamp_control([v, w]);
            previous = target;
        }
    }

    fn linearize(&mut self) {
        let dt = self.config.dt;
        for (k, (a, b)) in self.a.iter_mut().zip(self.b.iter_mut()).enumerate() {
            (*a, *b) = rk4_jacobians(self.states[k], self.controls[k], dt);
        }
    }

    /// Backtracking line search on the true cost. `trial(self, α)` fills the trial buffers
    /// and returns their half cost; the model predicts the change α·d1 + α²·d2 (≤ 0).
    fn line_search(
        &mut self,
        cost: f64,
        d1: f64,
        d2: f64,
        trial: fn(&mut Mpc, f64) -> f64,
    ) -> Option<f64> {
        let mut alpha = 1.0;
        for _ in 0..LINE_SEARCH_STEPS {
            let trial_cost = trial(self, alpha);
            let predicted = -(alpha * d1 + alpha * alpha * d2);
            if cost - trial_cost >= ARMIJO * predicted {
                std::mem::swap(&mut self.controls, &mut self.trial_controls);
                std::mem::swap(&mut self.states, &mut self.trial_states);
                return Some(trial_cost);
            }
            alpha *= 0.5;
        }
        None
    }

    fn converged(&self, d1: f64, d2: f64, cost: f64) -> bool {
        let predicted = -(d1 + d2);
        predicted.is_nan() || predicted <= self.config.tolerance * (1.0 + cost)
    }

    /// One box-DDP iteration; the new half cost, or None when converged or stuck.
    fn ddp_iteration(&mut self, cost: f64) -> Option<f64> {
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

    /// One dense single-shooting iteration; the new half cost, or None when converged or stuck.
    fn dense_iteration(&mut self, cost: f64) -> Option<f64> {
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

/// Box-DDP's per-stage results: control steps k and feedback gains K.
struct DdpScratch {
    steps: Vec<Control>,
    gains: Vec<Mat23>,
}

/// Dense single shooting's buffers (empty unless that solver is configured).
#[derive(Default)]
struct DenseScratch {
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
    fn new(n: usize) -> Self {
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

/// One explicit RK4 step of the unicycle x' = v cos θ, y' = v sin θ, θ' = w (docs/METHOD.md §5).
fn rk4(x: State, u: Control, dt: f64) -> State {
    let f = |s: State| [u[0] * s[2].cos(), u[0] * s[2].sin(), u[1]];
    let along = |k: State, h: f64| std::array::from_fn(|i| x[i] + h * k[i]);
    let k1 = f(x);
    let k2 = f(along(k1, 0.5 * dt));
    let k3 = f(along(k2, 0.5 * dt));
    let k4 = f(along(k3, dt));
    std::array::from_fn(|i| x[i] + dt / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]))
}

/// Jacobians of [`rk4`] with respect to x and u. θ' does not depend on the state, so the four
/// stage headings are exactly θ, θ + w·dt/2 (twice) and θ + w·dt: the step is Simpson's rule
/// x⁺ = x + dt/6 · v · Σ c_s (cos θ_s, sin θ_s), c = (1, 4, 1), which differentiates in
/// closed form.
fn rk4_jacobians(x: State, u: Control, dt: f64) -> (Mat3, Mat32) {
    let (v, w) = (u[0], u[1]);
    let (mut c, mut s, mut dc_dw, mut ds_dw) = (0.0, 0.0, 0.0, 0.0);
    for (weight, fraction) in [(1.0, 0.0), (4.0, 0.5), (1.0, 1.0)] {
        let (sin, cos) = (x[2] + fraction * dt * w).sin_cos();
        c += weight * cos;
        s += weight * sin;
        dc_dw -= weight * sin * fraction * dt;
        ds_dw += weight * cos * fraction * dt;
    }
    let g = dt / 6.0;
    let a = [
        [1.0, 0.0, -g * v * s],
        [0.0, 1.0, g * v * c],
        [0.0, 0.0, 1.0],
    ];
    let b = [[g * c, g * v * dc_dw], [g * s, g * v * ds_dw], [0.0, dt]];
    (a, b)
}

fn rollout(x0: State, controls: &[Control], dt: f64, states: &mut [State]) {
    states[0] = x0;
    for (k, u) in controls.iter().enumerate() {
        states[k + 1] = rk4(states[k], *u, dt);
    }
}

/// x − reference with the heading difference wrapped to (−π, π].
fn state_error(x: State, reference: State) -> [f64; 3] {
    [
        x[0] - reference[0],
        x[1] - reference[1],
        wrap(x[2] - reference[2]),
    ]
}

/// J / 2 of a rollout: ½ Σ_{k=1..N} e_kᵀ Q_k e_k + ½ Σ_{k=0..N−1} u_kᵀ R u_k.
fn half_cost(
    config: &MpcConfig,
    reference: &[State],
    states: &[State],
    controls: &[Control],
) -> f64 {
    let mut sum = 0.0;
    for k in 1..=config.horizon {
        let q = config.state_weights(k);
        let e = state_error(states[k], reference[k - 1]);
        sum += (0..3).map(|i| q[i] * e[i] * e[i]).sum::<f64>();
    }
    for u in controls {
        sum += config.r[0] * u[0] * u[0] + config.r[1] * u[1] * u[1];
    }
    0.5 * sum
}

fn wrap(angle: f64) -> f64 {
    let pi = std::f64::consts::PI;
    let wrapped = (angle + pi).rem_euclid(2.0 * pi) - pi;
    if wrapped == -pi { pi } else { wrapped }
}

/// `x.clamp(lo, hi)` without its panic on NaN.
fn clamp(x: f64, lo: f64, hi: f64) -> f64 {
    x.max(lo).min(hi)
}

fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

/// xᵀ H x for a square row-major H.
fn quadratic_form(h: &[f64], x: &[f64]) -> f64 {
    let dim = x.len();
    (0..dim)
        .map(|i| x[i] * dot(&h[i * dim..(i + 1) * dim], x))
        .sum()
}

fn diagonal3(d: [f64; 3]) -> Mat3 {
    [[d[0], 0.0, 0.0], [0.0, d[1], 0.0], [0.0, 0.0, d[2]]]
}

fn mul33(a: &Mat3, b: &Mat3) -> Mat3 {
    std::array::from_fn(|i| std::array::from_fn(|j| (0..3).map(|m| a[i][m] * b[m][j]).sum()))
}

fn mul332(a: &Mat3, b: &Mat32) -> Mat32 {
    std::array::from_fn(|i| std::array::from_fn(|j| (0..3).map(|m| a[i][m] * b[m][j]).sum()))
}

fn mul2v(a: &Mat2, x: [f64; 2]) -> [f64; 2] {
    [
        a[0][0] * x[0] + a[0][1] * x[1],
        a[1][0] * x[0] + a[1][1] * x[1],
    ]
}

fn symmetrize(m: &mut Mat3) {
    for (i, j) in [(0, 1), (0, 2), (1, 2)] {
        let mean = 0.5 * (m[i][j] + m[j][i]);
        m[i][j] = mean;
        m[j][i] = mean;
    }
}

/// Tracks a post-processed chunk from the robot's pose (the origin, facing +x): the reference
/// is N points along it at arc-length spacing desired_speed · dt (docs/METHOD.md §5).
pub fn track_chunk(mpc: &mut Mpc, chunk: &ProcessedChunk) -> Result<MpcSolution, MpcError> {
    let config = mpc.config();
    let reference = reference_points(
        &chunk.waypoints,
        chunk.desired_speed * config.dt,
        config.horizon,
    );
    mpc.solve([0.0; 3], &reference, None)
}

/// A fixed, seeded set of post-processed chunks of 24 waypoints: straight (long and short),
/// arcs of radius 1, 2 and 4 m both ways, S-curves, a right-angle turn, reverse chunks (one
/// truncated) and random smooth chunks.
fn representative_chunks() -> Vec<ProcessedChunk> {
    const H: usize = 24;
    let mut raw: Vec<Vec<[f64; 2]>> = vec![
        (1..=H).map(|i| [0.1 * i as f64, 0.0]).collect(),
        (1..=H).map(|i| [0.0125 * i as f64, 0.0]).collect(),
    ];
    for radius in [1.0, 2.0, 4.0, -1.0, -2.0, -4.0] {
        raw.push(
            (1..=H)
                .map(|i| {
                    let angle = 0.1 * i as f64 / radius;
                    [radius * angle.sin(), radius * (1.0 - angle.cos())]
                })
                .collect(),
        );
    }
    for amplitude in [0.3, -0.5] {
        raw.push(
            (1..=H)
                .map(|i| {
                    let x = 0.1 * i as f64;
                    [x, amplitude * (std::f64::consts::PI * x / 1.2).sin()]
                })
                .collect(),
        );
    }
    let mut corner: Vec<[f64; 2]> = (1..=8).map(|i| [0.1 * i as f64, 0.0]).collect();
    corner.extend((1..=H - 8).map(|i| [0.8, 0.1 * i as f64]));
    raw.push(corner);
    let mut reverse_then_forward: Vec<[f64; 2]> = (1..=6)
        .map(|i| [-0.1 * i as f64, 0.03 * i as f64])
        .collect();
    reverse_then_forward
        .extend((1..=H - 6).map(|i| [-0.6 + 0.1 * i as f64, 0.18 + 0.06 * i as f64]));
    raw.push(reverse_then_forward);
    raw.push(
        (1..=H)
            .map(|i| [-0.08 * i as f64, -0.02 * i as f64])
            .collect(),
    );
    let mut rng = ChaCha8Rng::seed_from_u64(0x5eed);
    for _ in 0..8 {
        let (mut heading, mut turn, mut p) = (0.0_f64, 0.0_f64, [0.0_f64, 0.0_f64]);
        let step = rng.random_range(0.05..0.15);
        raw.push(
            (0..H)
                .map(|_| {
                    turn = clamp(turn + rng.random_range(-0.15..0.15), -0.4, 0.4);
                    heading += turn;
                    p = [p[0] + step * heading.cos(), p[1] + step * heading.sin()];
                    p
                })
                .collect(),
        );
    }
    let config = ChunkConfig::default();
    raw.iter()
        .filter_map(|points| postprocess(points, &config).ok())
        .collect()
}

/// Solves per second of `solver` at (`horizon`, `dt`) over [`representative_chunks`] for about
/// `seconds` (at least one pass), each solve cold-started as [`track_chunk`] does. Used by
/// `xnavdp bench`; returns 0 if (`horizon`, `dt`) is not a valid configuration.
pub fn solves_per_second(solver: MpcSolver, horizon: usize, dt: f64, seconds: f64) -> f64 {
    let config = MpcConfig {
        solver,
        ..MpcConfig::for_control_step(dt, horizon)
    };
    let Ok(mut mpc) = Mpc::new(config) else {
        return 0.0;
    };
    let chunks = representative_chunks();
    let start = Instant::now();
    let mut solves = 0_u64;
    loop {
        for chunk in &chunks {
            if let Ok(solution) = track_chunk(&mut mpc, chunk) {
                black_box(solution.cost);
                solves += 1;
            }
        }
        let elapsed = start.elapsed().as_secs_f64();
        if elapsed >= seconds {
            return solves as f64 / elapsed;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::{ProptestConfig, any, prop, prop_assert, proptest};

    fn mpc(solver: MpcSolver, dt: f64, horizon: usize) -> Mpc {
        let config = MpcConfig {
            solver,
            ..MpcConfig::for_control_step(dt, horizon)
        };
        Mpc::new(config).unwrap()
    }

    /// J of `controls` from x0 against `reference` (the quantity the solver minimises).
    fn cost_of(mpc: &mut Mpc, x0: State, reference: &[[f64; 2]], controls: &[Control]) -> f64 {
        let config = MpcConfig {
            max_iterations: 1,
            tolerance: f64::MAX,
            ..mpc.config().clone()
        };
        let mut evaluator = Mpc::new(config).unwrap();
        evaluator.solve(x0, reference, Some(controls)).unwrap().cost
    }

    /// A random smooth reference of N points from the origin: heading random walk at a random
    /// speed, sometimes in reverse.
    fn random_reference(rng: &mut ChaCha8Rng, dt: f64, horizon: usize) -> Vec<[f64; 2]> {
        let speed = rng.random_range(0.05..0.6) * if rng.random_bool(0.2) { -1.0 } else { 1.0 };
        let (mut heading, mut p) = (rng.random_range(-0.5..0.5_f64), [0.0_f64, 0.0_f64]);
        (0..horizon)
            .map(|_| {
                heading += rng.random_range(-0.08..0.08) * dt / 0.1;
                p = [
                    p[0] + speed * dt * heading.cos(),
                    p[1] + speed * dt * heading.sin(),
                ];
                p
            })
            .collect()
    }

    #[test]
    fn rk4_jacobians_match_finite_differences() {
        let (x, u, dt) = ([0.3, -0.2, 0.7], [0.4, -0.35], 0.1);
        let (a, b) = rk4_jacobians(x, u, dt);
        let eps = 1e-6;
        for j in 0..3 {
            let (mut plus, mut minus) = (x, x);
            plus[j] += eps;
            minus[j] -= eps;
            let (fp, fm) = (rk4(plus, u, dt), rk4(minus, u, dt));
            for i in 0..3 {
                assert!(
                    ((fp[i] - fm[i]) / (2.0 * eps) - a[i][j]).abs() < 1e-8,
                    "A[{i}][{j}]"
                );
            }
        }
        for j in 0..2 {
            let (mut plus, mut minus) = (u, u);
            plus[j] += eps;
            minus[j] -= eps;
            let (fp, fm) = (rk4(x, plus, dt), rk4(x, minus, dt));
            for i in 0..3 {
                assert!(
                    ((fp[i] - fm[i]) / (2.0 * eps) - b[i][j]).abs() < 1e-8,
                    "B[{i}][{j}]"
                );
            }
        }
    }

    #[test]
    fn rk4_follows_the_exact_arc() {
        // Constant (v, w) drives a circle of radius v / w; RK4 is accurate to O(dt⁵) per step.
        let (v, w, dt) = (0.5, 0.25, 0.1);
        let mut x = [0.0; 3];
        for _ in 0..30 {
            x = rk4(x, [v, w], dt);
        }
        let (radius, angle) = (v / w, w * 3.0);
        let exact = [radius * angle.sin(), radius * (1.0 - angle.cos()), angle];
        for i in 0..3 {
            assert!((x[i] - exact[i]).abs() < 1e-9, "{x:?} vs {exact:?}");
        }
    }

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

    #[test]
    fn straight_chunk_drives_at_the_desired_speed_without_turning() {
        let points: Vec<[f64; 2]> = (1..=24).map(|i| [0.1 * i as f64, 0.0]).collect();
        let chunk = postprocess(&points, &ChunkConfig::default()).unwrap();
        assert_eq!(chunk.desired_speed, 0.5);
        for solver in [MpcSolver::Riccati, MpcSolver::Dense] {
            let solution = track_chunk(&mut mpc(solver, 0.1, 30), &chunk).unwrap();
            // The last steps slow down (only the terminal state still sees them): skip them.
            for u in &solution.controls[..20] {
                assert!((u[0] - 0.5).abs() < 0.02, "{solver:?}: v = {}", u[0]);
                assert!(u[1].abs() < 1e-9, "{solver:?}: w = {}", u[1]);
            }
        }
    }

    /// Within 1 cm over the first 80 % of the horizon and 4 cm at its end: the last controls
    /// only move the last states, so the optimum relaxes them (an MPC end effect: w tapers
    /// off, v drops over the last steps).
    #[test]
    fn arc_of_radius_2m_is_tracked_within_1cm_before_the_horizon_end() {
        let points: Vec<[f64; 2]> = (1..=30)
            .map(|i| {
                let angle = 0.1 * i as f64 / 2.0;
                [2.0 * angle.sin(), 2.0 * (1.0 - angle.cos())]
            })
            .collect();
        let chunk = postprocess(&points, &ChunkConfig::default()).unwrap();
        assert_eq!(chunk.desired_speed, 0.5);
        for (dt, horizon) in [(0.1, 30), (0.04, 75)] {
            let mut mpc = mpc(MpcSolver::default(), dt, horizon);
            let reference = reference_points(&chunk.waypoints, 0.5 * dt, horizon);
            let solution = mpc.solve([0.0; 3], &reference, None).unwrap();
            let errors: Vec<f64> = solution.states[1..]
                .iter()
                .zip(&reference)
                .map(|(x, r)| (x[0] - r[0]).hypot(x[1] - r[1]))
                .collect();
            let (early, late) = errors.split_at(horizon * 4 / 5);
            let worst_early = early.iter().fold(0.0_f64, |m, &e| m.max(e));
            let worst_late = late.iter().fold(0.0_f64, |m, &e| m.max(e));
            assert!(
                worst_early < 0.01,
                "N = {horizon}: {worst_early} m in the first 80 %"
            );
            assert!(
                worst_late < 0.04,
                "N = {horizon}: {worst_late} m at the end"
            );
            // Mid-horizon the yaw rate is v / R = 0.25 rad/s.
            let w = solution.controls[horizon / 2][1];
            assert!((w - 0.25).abs() < 0.02, "N = {horizon}: w = {w}");
        }
    }

    #[test]
    fn optimum_is_no_worse_than_hand_made_controls() {
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        for (dt, horizon) in [(0.1, 30), (0.04, 75)] {
            for solver in [MpcSolver::Riccati, MpcSolver::Dense] {
                let mut mpc = mpc(solver, dt, horizon);
                for _ in 0..10 {
                    let reference = random_reference(&mut rng, dt, horizon);
                    // Hand-made: constant speed towards the end of the reference, no turning.
                    let end = reference[horizon - 1];
                    let v = end[0].hypot(end[1]) / (dt * horizon as f64) * end[0].signum();
                    let hand_made = vec![[v.clamp(-0.5, 0.5), 0.0]; horizon];
                    let hand_cost = cost_of(&mut mpc, [0.0; 3], &reference, &hand_made);
                    let cold = mpc.solve([0.0; 3], &reference, None).unwrap();
                    assert!(
                        cold.cost <= hand_cost * (1.0 + 1e-9),
                        "{solver:?}: {} > {hand_cost}",
                        cold.cost
                    );
                    let warm = mpc.solve([0.0; 3], &reference, Some(&hand_made)).unwrap();
                    assert!(
                        warm.cost <= hand_cost,
                        "{solver:?}: {} > {hand_cost}",
                        warm.cost
                    );
                }
            }
        }
    }

    #[test]
    fn both_solvers_reach_the_same_optimum() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        for (dt, horizon) in [(0.1, 30), (0.04, 75)] {
            let tight = |solver| MpcConfig {
                solver,
                tolerance: 1e-12,
                max_iterations: 200,
                ..MpcConfig::for_control_step(dt, horizon)
            };
            let mut ddp = Mpc::new(tight(MpcSolver::Riccati)).unwrap();
            let mut dense = Mpc::new(tight(MpcSolver::Dense)).unwrap();
            let mut references: Vec<Vec<[f64; 2]>> = (0..20)
                .map(|_| random_reference(&mut rng, dt, horizon))
                .collect();
            references.extend(
                representative_chunks()
                    .iter()
                    .map(|c| reference_points(&c.waypoints, c.desired_speed * dt, horizon)),
            );
            for reference in &references {
                let a = ddp.solve([0.0; 3], reference, None).unwrap();
                let b = dense.solve([0.0; 3], reference, None).unwrap();
                let relative = (a.cost - b.cost).abs() / a.cost.max(b.cost).max(1e-9);
                assert!(
                    relative < 1e-4,
                    "N = {horizon}: box-DDP {} vs dense {}",
                    a.cost,
                    b.cost
                );
            }
        }
    }

    #[test]
    fn horizons_of_30_and_75_both_work() {
        for (dt, horizon) in [(0.1, 30), (0.04, 75)] {
            for solver in [MpcSolver::Riccati, MpcSolver::Dense] {
                let mut mpc = mpc(solver, dt, horizon);
                for chunk in representative_chunks() {
                    let solution = track_chunk(&mut mpc, &chunk).unwrap();
                    assert_eq!(solution.controls.len(), horizon);
                    assert_eq!(solution.states.len(), horizon + 1);
                    assert_eq!(solution.states[0], [0.0; 3]);
                    assert!(solution.cost.is_finite());
                    assert!(solution.iterations >= 1 && solution.iterations <= 50);
                }
            }
        }
    }

    #[test]
    fn reverse_chunk_is_driven_in_reverse() {
        let points: Vec<[f64; 2]> = (1..=24).map(|i| [-0.05 * i as f64, 0.0]).collect();
        let chunk = postprocess(&points, &ChunkConfig::default()).unwrap();
        let solution = track_chunk(&mut mpc(MpcSolver::default(), 0.1, 30), &chunk).unwrap();
        assert!(
            solution.controls[..10]
                .iter()
                .all(|u| u[0] < 0.0 && u[1].abs() < 1e-9)
        );
        assert!(solution.states.iter().all(|x| x[2].abs() < 1e-9));
    }

    #[test]
    fn bad_input_is_rejected() {
        let mut mpc = mpc(MpcSolver::default(), 0.1, 30);
        let reference = vec![[0.1, 0.0]; 30];
        assert_eq!(
            mpc.solve([0.0; 3], &reference[..29], None),
            Err(MpcError::ReferenceLength {
                expected: 30,
                got: 29
            })
        );
        assert_eq!(
            mpc.solve([f64::NAN, 0.0, 0.0], &reference, None),
            Err(MpcError::NonFiniteState)
        );
        let mut bad = reference.clone();
        bad[7][1] = f64::INFINITY;
        assert_eq!(
            mpc.solve([0.0; 3], &bad, None),
            Err(MpcError::NonFiniteReference(7))
        );
        assert_eq!(
            mpc.solve([0.0; 3], &reference, Some(&[[0.0, 0.0]; 3])),
            Err(MpcError::WarmStartLength {
                expected: 30,
                got: 3
            })
        );
        let mut warm = vec![[0.0, 0.0]; 30];
        warm[2][0] = f64::NAN;
        assert_eq!(
            mpc.solve([0.0; 3], &reference, Some(&warm)),
            Err(MpcError::NonFiniteWarmStart(2))
        );
        let base = MpcConfig::default();
        for config in [
            MpcConfig {
                horizon: 0,
                ..base.clone()
            },
            MpcConfig {
                dt: 0.0,
                ..base.clone()
            },
            MpcConfig {
                dt: f64::NAN,
                ..base.clone()
            },
            MpcConfig {
                v_max: -1.0,
                ..base.clone()
            },
            MpcConfig {
                r: [0.05, 0.0],
                ..base.clone()
            },
            MpcConfig {
                q: [10.0, -1.0, 0.0],
                ..base.clone()
            },
            MpcConfig {
                max_iterations: 0,
                ..base.clone()
            },
        ] {
            assert!(matches!(
                Mpc::new(config),
                Err(MpcError::InvalidConfig { .. })
            ));
        }
        assert_eq!(
            Mpc::new(MpcConfig { horizon: 0, ..base })
                .err()
                .unwrap()
                .to_string(),
            "invalid MPC config: `horizon` must be between 1 and 1000"
        );
        assert_eq!(solves_per_second(MpcSolver::Riccati, 30, -0.1, 0.01), 0.0);
    }

    #[test]
    fn heading_weight_uses_the_reference_direction() {
        // With q_θ > 0 a reference along +y from a robot facing +y costs nothing to follow.
        let config = MpcConfig {
            q: [10.0, 10.0, 1.0],
            q_terminal: [10.0, 10.0, 1.0],
            ..MpcConfig::default()
        };
        let mut mpc = Mpc::new(config).unwrap();
        let reference: Vec<[f64; 2]> = (1..=30).map(|k| [0.0, 0.05 * k as f64]).collect();
        let x0 = [0.0, 0.0, std::f64::consts::FRAC_PI_2];
        let solution = mpc.solve(x0, &reference, None).unwrap();
        assert!(
            solution.controls[..25]
                .iter()
                .all(|u| (u[0] - 0.5).abs() < 0.02 && u[1].abs() < 1e-6)
        );
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(48))]
        #[test]
        fn controls_stay_within_the_box(
            seed in any::<u64>(),
            scale in 0.1..3.0_f64,
            dense in any::<bool>(),
            x0 in prop::array::uniform3(-1.0..1.0_f64),
        ) {
            let solver = if dense { MpcSolver::Dense } else { MpcSolver::Riccati };
            let mut mpc = mpc(solver, 0.1, 30);
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            // Random, possibly wild references (far jumps force both limits).
            let reference: Vec<[f64; 2]> =
                (0..30).map(|_| [rng.random_range(-scale..scale), rng.random_range(-scale..scale)]).collect();
            let solution = mpc.solve(x0, &reference, None).unwrap();
            for u in &solution.controls {
                prop_assert!(u[0].abs() <= 0.5 && u[1].abs() <= 0.5, "{u:?}");
            }
            prop_assert!(solution.cost.is_finite());
        }
    }
}
