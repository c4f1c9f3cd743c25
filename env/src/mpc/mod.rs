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

mod bench;
mod dense;
mod dynamics;
mod linalg;
mod riccati;
#[cfg(test)]
mod tests;

use serde::{Deserialize, Serialize};

use crate::chunk::{ProcessedChunk, reference_points};
use dense::DenseScratch;
use dynamics::{half_cost, rk4_jacobians, rollout, wrap};
use linalg::{Mat3, Mat23, Mat32, clamp};
use riccati::DdpScratch;

pub use bench::solves_per_second;

/// (x, y, θ): robot-frame position (m) and heading (rad).
type State = [f64; 3];
/// (v, w): forward speed (m/s) and yaw rate (rad/s).
type Control = [f64; 2];

/// Armijo constant: a step must realise this fraction of the decrease its model predicts.
const ARMIJO: f64 = 1e-4;
/// Step halvings tried by the SQP line search before it declares no progress.
const LINE_SEARCH_STEPS: usize = 12;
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
#[derive(Clone)]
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
            a: vec![Mat3::zeros(); n],
            b: vec![Mat32::zeros(); n],
            ddp: DdpScratch {
                steps: vec![[0.0; 2]; n],
                gains: vec![Mat23::zeros(); n],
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
