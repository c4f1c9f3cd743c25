//! The MPC's model (docs/METHOD.md §5): the unicycle integrated with explicit RK4, its Jacobians,
//! and the tracking cost J / 2 of a rollout.

use super::linalg::{Mat3, Mat32};
use super::{Control, MpcConfig, State};

/// One explicit RK4 step of the unicycle x' = v cos θ, y' = v sin θ, θ' = w (docs/METHOD.md §5).
pub(super) fn rk4(x: State, u: Control, dt: f64) -> State {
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
pub(super) fn rk4_jacobians(x: State, u: Control, dt: f64) -> (Mat3, Mat32) {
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
    #[rustfmt::skip]
    let a = Mat3::new(
        1.0, 0.0, -g * v * s,
        0.0, 1.0, g * v * c,
        0.0, 0.0, 1.0,
    );
    #[rustfmt::skip]
    let b = Mat32::new(
        g * c, g * v * dc_dw,
        g * s, g * v * ds_dw,
        0.0, dt,
    );
    (a, b)
}

pub(super) fn rollout(x0: State, controls: &[Control], dt: f64, states: &mut [State]) {
    states[0] = x0;
    for (k, u) in controls.iter().enumerate() {
        states[k + 1] = rk4(states[k], *u, dt);
    }
}

/// x − reference with the heading difference wrapped to (−π, π].
pub(super) fn state_error(x: State, reference: State) -> [f64; 3] {
    [
        x[0] - reference[0],
        x[1] - reference[1],
        wrap(x[2] - reference[2]),
    ]
}

/// J / 2 of a rollout: ½ Σ_{k=1..N} e_kᵀ Q_k e_k + ½ Σ_{k=0..N−1} u_kᵀ R u_k.
pub(super) fn half_cost(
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

pub(super) fn wrap(angle: f64) -> f64 {
    let pi = std::f64::consts::PI;
    let wrapped = (angle + pi).rem_euclid(2.0 * pi) - pi;
    if wrapped == -pi { pi } else { wrapped }
}

#[cfg(test)]
mod tests {
    use super::*;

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
                    ((fp[i] - fm[i]) / (2.0 * eps) - a[(i, j)]).abs() < 1e-8,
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
                    ((fp[i] - fm[i]) / (2.0 * eps) - b[(i, j)]).abs() < 1e-8,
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
}
