//! The MPC's small linear algebra: fixed-size 2 × 2, 2 × 3, 3 × 2 and 3 × 3 matrices, and dot
//! products and quadratic forms on row-major slices.

pub(super) type Mat3 = [[f64; 3]; 3];
/// 3 × 2: ∂state/∂control (B and the shooting sensitivities).
pub(super) type Mat32 = [[f64; 2]; 3];
/// 2 × 3: control feedback gains and Q_ux.
pub(super) type Mat23 = [[f64; 3]; 2];
pub(super) type Mat2 = [[f64; 2]; 2];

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

pub(super) fn diagonal3(d: [f64; 3]) -> Mat3 {
    [[d[0], 0.0, 0.0], [0.0, d[1], 0.0], [0.0, 0.0, d[2]]]
}

pub(super) fn mul33(a: &Mat3, b: &Mat3) -> Mat3 {
    std::array::from_fn(|i| std::array::from_fn(|j| (0..3).map(|m| a[i][m] * b[m][j]).sum()))
}

pub(super) fn mul332(a: &Mat3, b: &Mat32) -> Mat32 {
    std::array::from_fn(|i| std::array::from_fn(|j| (0..3).map(|m| a[i][m] * b[m][j]).sum()))
}

pub(super) fn mul2v(a: &Mat2, x: [f64; 2]) -> [f64; 2] {
    [
        a[0][0] * x[0] + a[0][1] * x[1],
        a[1][0] * x[0] + a[1][1] * x[1],
    ]
}

pub(super) fn symmetrize(m: &mut Mat3) {
    for (i, j) in [(0, 1), (0, 2), (1, 2)] {
        let mean = 0.5 * (m[i][j] + m[j][i]);
        m[i][j] = mean;
        m[j][i] = mean;
    }
}
