//! The MPC's linear algebra: nalgebra's fixed-size matrices for the per-stage 3-state,
//! 2-control blocks, and dot products and quadratic forms on the dense solver's row-major
//! slices.

use nalgebra::{Matrix2, Matrix2x3, Matrix3, Matrix3x2, Vector2, Vector3};

pub(super) type Mat3 = Matrix3<f64>;
/// 3 × 2: ∂state/∂control (B and the shooting sensitivities).
pub(super) type Mat32 = Matrix3x2<f64>;
/// 2 × 3: control feedback gains and Q_ux.
pub(super) type Mat23 = Matrix2x3<f64>;
pub(super) type Mat2 = Matrix2<f64>;
pub(super) type Vec3 = Vector3<f64>;
pub(super) type Vec2 = Vector2<f64>;

/// `x.clamp(lo, hi)` without its panic on NaN.
pub(super) fn clamp(x: f64, lo: f64, hi: f64) -> f64 {
    x.max(lo).min(hi)
}

pub(super) fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

/// xᵀ H x for a square row-major H.
pub(super) fn quadratic_form(h: &[f64], x: &[f64]) -> f64 {
    let dim = x.len();
    (0..dim)
        .map(|i| x[i] * dot(&h[i * dim..(i + 1) * dim], x))
        .sum()
}

/// The symmetric part ½ (M + Mᵀ): rounding in the recursions must not make P or V_xx drift
/// away from symmetric.
pub(super) fn symmetric(m: Mat3) -> Mat3 {
    (m + m.transpose()) * 0.5
}
