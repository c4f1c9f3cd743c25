//! Fused CPU kernels with their own backward pass: the Linear layer with its bias, layer
//! norm, and multi-head attention (scale, causal mask and softmax included).
//!
//! Why (docs/BENCHMARKS.md, "Where sampling and a training step go"): candle_nn's fused
//! layer norm and softmax have no backward, so training composed them from 13 and 7
//! primitives, and candle's backprop allocates a zero tensor and adds into it for every edge
//! of the graph; sampling spent a sixth of its time in the softmax's scalar `exp`, an eighth
//! spreading biases and a seventh in attention's head copies and batched matmuls. Here each
//! layer is one graph node for training and inference alike: layer norm one pass over the
//! rows each way, Linear one `gemm` forward and three matmuls back, attention two strided
//! `gemm` calls per row and head forward and four back (P recomputed). Values equal the
//! composed layers up to float rounding (unit tests below and in `layers.rs`).

use candle_core::{CpuStorage, CustomOp3, Layout, Shape, Tensor, bail};

type Result<T> = candle_core::Result<T>;

/// The contiguous f32 values of a `CustomOp3`'s three inputs, named `what` in errors.
fn three<'a>(
    (s1, l1): (&'a CpuStorage, &Layout),
    (s2, l2): (&'a CpuStorage, &Layout),
    (s3, l3): (&'a CpuStorage, &Layout),
    what: [&str; 3],
) -> Result<[&'a [f32]; 3]> {
    Ok([
        values(s1, l1, what[0])?,
        values(s2, l2, what[1])?,
        values(s3, l3, what[2])?,
    ])
}

/// The contiguous f32 values of a CPU tensor's storage.
fn values<'a>(storage: &'a CpuStorage, layout: &Layout, what: &str) -> Result<&'a [f32]> {
    let CpuStorage::F32(all) = storage else {
        bail!("{what}: the fused kernels take f32 tensors")
    };
    match layout.contiguous_offsets() {
        Some((start, end)) => Ok(&all[start..end]),
        None => bail!("{what}: the fused kernels take contiguous tensors"),
    }
}

/// Σ v with eight partial sums, so that the loop vectorises (a single f32 accumulator
/// keeps the additions in order and cannot).
#[inline(always)]
fn sum(v: &[f32]) -> f32 {
    lanes(v, 0.0, |a, b| a + b)
}

/// max v over eight lanes, as [`sum`].
#[inline(always)]
fn max(v: &[f32]) -> f32 {
    lanes(v, f32::NEG_INFINITY, f32::max)
}

#[inline(always)]
fn lanes(v: &[f32], init: f32, f: impl Fn(f32, f32) -> f32) -> f32 {
    let mut acc = [init; 8];
    let chunks = v.chunks_exact(8);
    let rest = chunks.remainder();
    for c in chunks {
        for i in 0..8 {
            acc[i] = f(acc[i], c[i]);
        }
    }
    let mut out = rest.iter().fold(init, |a, &b| f(a, b));
    for a in acc {
        out = f(out, a);
    }
    out
}

/// `exp(x)` for x ≤ 0 to about 2 ulp (Cephes' expf: x = n ln 2 + r, a degree-6 polynomial
/// in r), branch-free and without a float-to-int conversion so that loops over it
/// vectorise; x below −87 gives exp(−87).
#[inline(always)]
fn exp_nonpositive(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    // ln 2 split in a part exact in a few bits and the rest, for an exact n·ln 2.
    const LN2_HI: f32 = 0.693_359_4;
    const LN2_LO: f32 = -2.121_944_4e-4;
    // Adding 1.5·2²³ rounds to the nearest integer n in f32, which then sits in the low
    // mantissa bits of the sum.
    const ROUND: f32 = 12_582_912.0;
    let x = if x < -87.0 { -87.0 } else { x };
    let t = x * LOG2E + ROUND;
    let n = t - ROUND;
    let r = x - n * LN2_HI - n * LN2_LO;
    let p = 1.987_569_1e-4;
    let p = p * r + 1.398_199_9e-3;
    let p = p * r + 8.333_452e-3;
    let p = p * r + 4.166_579_6e-2;
    let p = p * r + 1.666_666_5e-1;
    let p = p * r + 0.5;
    let e = p * r * r + r + 1.0;
    let n = t.to_bits().wrapping_sub(ROUND.to_bits()) as i32;
    e * f32::from_bits(((n + 127) as u32) << 23)
}

/// `fn $name(args) -> ret` running `$body(args)` compiled for AVX2 and FMA where the CPU
/// has them: the kernels' loops are written to vectorise, and the crate is built for
/// baseline x86-64 (SSE2), so without this they would run 4 lanes wide without fused
/// multiply-adds. `$body` and its helpers are `#[inline(always)]`, so they compile into the
/// wide function with its features.
macro_rules! wide {
    ($(#[$doc:meta])* fn $name:ident = $body:ident ($($arg:ident: $ty:ty),*) -> $ret:ty) => {
        $(#[$doc])*
        fn $name($($arg: $ty),*) -> $ret {
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx2,fma")]
                fn avx2_fma($($arg: $ty),*) -> $ret {
                    $body($($arg),*)
                }
                if std::arch::is_x86_feature_detected!("avx2")
                    && std::arch::is_x86_feature_detected!("fma")
                {
                    // SAFETY: the CPU has the features `avx2_fma` is compiled for.
                    return unsafe { avx2_fma($($arg),*) };
                }
            }
            $body($($arg),*)
        }
    };
}

/// The f32 values of a tensor, copied out (the backward passes read their inputs once).
fn to_vec(t: &Tensor) -> Result<Vec<f32>> {
    t.flatten_all()?.to_vec1::<f32>()
}

/// Softmax of one row in place, over its visible columns.
#[inline(always)]
fn softmax_in_place(row: &mut [f32]) {
    let top = max(row);
    for v in row.iter_mut() {
        *v = exp_nonpositive(*v - top);
    }
    let inv = 1.0 / sum(row);
    row.iter_mut().for_each(|v| *v *= inv);
}

/// Multi-head scaled dot-product attention of queries q [N, L, d] over keys k and values v
/// [N, S, d], the heads side by side in d: per row and head, P = softmax(qkᵀ/√dₕ + mask)
/// and y = P v, written straight into y [N, L, d]. With `causal` (S = L) query i sees keys
/// 0..=i. The backward pass recomputes P instead of keeping it.
struct Attention {
    heads: usize,
    causal: bool,
}

/// N, L, S, d and the head width dₕ of one attention call.
#[derive(Clone, Copy)]
struct AttentionDims {
    n: usize,
    l: usize,
    s: usize,
    d: usize,
    dh: usize,
}

impl Attention {
    fn dims(&self, q: &Shape, k: &Shape, v: &Shape) -> Result<AttentionDims> {
        let (&[n, l, d], &[nk, s, dk], &[nv, sv, dv]) = (q.dims(), k.dims(), v.dims()) else {
            bail!("attention: q {q:?}, k {k:?} and v {v:?} must be [N, len, d]")
        };
        if (nk, nv, sv, dk, dv) != (n, n, s, d, d) {
            bail!("attention: q {q:?}, k {k:?} and v {v:?} disagree")
        }
        if self.heads == 0 || d % self.heads != 0 {
            bail!(
                "attention: {} heads do not divide a width of {d}",
                self.heads
            )
        }
        if self.causal && l != s {
            bail!("attention: a causal mask needs as many keys as queries, got {l} and {s}")
        }
        Ok(AttentionDims {
            n,
            l,
            s,
            d,
            dh: d / self.heads,
        })
    }

    /// Keys query i sees.
    fn visible(&self, i: usize, s: usize) -> usize {
        if self.causal { i + 1 } else { s }
    }

    /// P [L, S] of row `n`, head `h` into `p` (zero where masked).
    #[inline(always)]
    fn probabilities(
        &self,
        q: &[f32],
        k: &[f32],
        m: AttentionDims,
        n: usize,
        h: usize,
        p: &mut [f32],
    ) {
        let AttentionDims { l, s, d, dh, .. } = m;
        let scale = 1.0 / (dh as f32).sqrt();
        // scale · q kᵀ: q's rows are d apart; kᵀ's columns are k's rows.
        let qh = Strided::new(&q[(n * l) * d + h * dh..], d, 1);
        let kt = Strided::new(&k[(n * s) * d + h * dh..], 1, d);
        matmul(p, s, qh, kt, (l, s, dh), scale);
        for i in 0..l {
            let row = &mut p[i * s..(i + 1) * s];
            let vis = self.visible(i, s);
            softmax_in_place(&mut row[..vis]);
            row[vis..].fill(0.0);
        }
    }
}

/// A matrix view into a slice: element (r, c) at `r · rs + c · cs`.
#[derive(Clone, Copy)]
struct Strided<'a> {
    data: &'a [f32],
    rs: usize,
    cs: usize,
}

impl<'a> Strided<'a> {
    fn new(data: &'a [f32], rs: usize, cs: usize) -> Strided<'a> {
        Strided { data, rs, cs }
    }

    /// Whether a rows × cols matrix fits in the slice.
    fn holds(&self, rows: usize, cols: usize) -> bool {
        rows == 0 || cols == 0 || (rows - 1) * self.rs + (cols - 1) * self.cs < self.data.len()
    }
}

/// `dst = beta · a b` for a [m, k], b [k, n] and dst [m, n] with rows `dst_rs` apart, on
/// this thread: attention's per-head products on the views, as candle's batched matmul
/// calls gemm, without copying the heads out first.
#[inline(always)]
fn matmul(
    dst: &mut [f32],
    dst_rs: usize,
    a: Strided<'_>,
    b: Strided<'_>,
    dims: (usize, usize, usize),
    beta: f32,
) {
    gemm_views(
        (dst, dst_rs),
        a,
        b,
        dims,
        beta,
        false,
        gemm::Parallelism::None,
    );
}

/// The one gemm call of the kernels: `dst (+)= beta · a b` on strided views (`accumulate`
/// adds to what dst holds instead of overwriting it).
#[inline(always)]
fn gemm_views(
    (dst, dst_rs): (&mut [f32], usize),
    a: Strided<'_>,
    b: Strided<'_>,
    (m, n, k): (usize, usize, usize),
    beta: f32,
    accumulate: bool,
    threads: gemm::Parallelism,
) {
    let fits = a.holds(m, k) && b.holds(k, n) && Strided::new(dst, dst_rs, 1).holds(m, n);
    assert!(fits, "a gemm view runs past its buffer");
    if m == 0 || n == 0 || k == 0 {
        return;
    }
    // SAFETY: every element the views address lies inside its slice (checked above), and
    // dst is borrowed mutably apart from a and b.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            1,
            dst_rs as isize,
            accumulate,
            a.data.as_ptr(),
            a.cs as isize,
            a.rs as isize,
            b.data.as_ptr(),
            b.cs as isize,
            b.rs as isize,
            if accumulate { 1.0 } else { 0.0 },
            beta,
            false,
            false,
            false,
            threads,
        );
    }
}

impl CustomOp3 for Attention {
    fn name(&self) -> &'static str {
        "xnavdp-attention"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let m = self.dims(l1.shape(), l2.shape(), l3.shape())?;
        let names = ["attention queries", "attention keys", "attention values"];
        let [q, k, v] = three((s1, l1), (s2, l2), (s3, l3), names)?;
        let y = attention_forward(self, m, q, k, v);
        Ok((CpuStorage::F32(y), l1.shape().clone()))
    }

    fn bwd(
        &self,
        q: &Tensor,
        k: &Tensor,
        v: &Tensor,
        _y: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let m = self.dims(q.shape(), k.shape(), v.shape())?;
        let (qv, kv, vv, g) = (to_vec(q)?, to_vec(k)?, to_vec(v)?, to_vec(grad)?);
        let [dq, dk, dv] = attention_backward(self, m, &qv, &kv, &vv, &g);
        let dev = q.device();
        Ok((
            Some(Tensor::from_vec(dq, q.shape(), dev)?),
            Some(Tensor::from_vec(dk, k.shape(), dev)?),
            Some(Tensor::from_vec(dv, v.shape(), dev)?),
        ))
    }
}

/// Attention's forward pass: y [N, L, d], per row and head P from
/// [`Attention::probabilities`] and y = P v.
#[inline(always)]
fn attention_forward_loops(
    op: &Attention,
    m: AttentionDims,
    q: &[f32],
    k: &[f32],
    v: &[f32],
) -> Vec<f32> {
    let AttentionDims { n, l, s, d, dh } = m;
    let mut y = vec![0f32; n * l * d];
    let mut p = vec![0f32; l * s];
    for row in 0..n {
        for h in 0..op.heads {
            op.probabilities(q, k, m, row, h, &mut p);
            let vh = Strided::new(&v[(row * s) * d + h * dh..], d, 1);
            let yh = &mut y[(row * l) * d + h * dh..];
            matmul(yh, d, Strided::new(&p, s, 1), vh, (l, dh, s), 1.0);
        }
    }
    y
}

/// Attention's backward pass: [dq, dk, dv] from the inputs and the output's gradient g,
/// per row and head with P recomputed: dP = g vᵀ, dv = Pᵀ g,
/// dS = P ⊙ (dP − Σⱼ P ⊙ dP) / √dₕ, dq = dS k, dk = dSᵀ q.
#[inline(always)]
fn attention_backward_loops(
    op: &Attention,
    m: AttentionDims,
    q: &[f32],
    k: &[f32],
    v: &[f32],
    g: &[f32],
) -> [Vec<f32>; 3] {
    let AttentionDims { n, l, s, d, dh } = m;
    let scale = 1.0 / (dh as f32).sqrt();
    let (mut dq, mut dk, mut dv) = (
        vec![0f32; q.len()],
        vec![0f32; k.len()],
        vec![0f32; v.len()],
    );
    let (mut p, mut ds) = (vec![0f32; l * s], vec![0f32; l * s]);
    for row in 0..n {
        for h in 0..op.heads {
            op.probabilities(q, k, m, row, h, &mut p);
            let (at_q, at_k) = ((row * l) * d + h * dh, (row * s) * d + h * dh);
            let gh = Strided::new(&g[at_q..], d, 1);
            let vt = Strided::new(&v[at_k..], 1, d);
            matmul(&mut ds, s, gh, vt, (l, s, dh), 1.0);
            let pt = Strided::new(&p, 1, s);
            matmul(&mut dv[at_k..], d, pt, gh, (s, dh, l), 1.0);
            for (dsi, pi) in ds.chunks_exact_mut(s).zip(p.chunks_exact(s)) {
                let dot: f32 = pi.iter().zip(dsi.iter()).map(|(a, b)| a * b).sum();
                for (x, &pij) in dsi.iter_mut().zip(pi) {
                    *x = scale * pij * (*x - dot);
                }
            }
            let kh = Strided::new(&k[at_k..], d, 1);
            let qh = Strided::new(&q[at_q..], d, 1);
            matmul(
                &mut dq[at_q..],
                d,
                Strided::new(&ds, s, 1),
                kh,
                (l, dh, s),
                1.0,
            );
            matmul(
                &mut dk[at_k..],
                d,
                Strided::new(&ds, 1, s),
                qh,
                (s, dh, l),
                1.0,
            );
        }
    }
    [dq, dk, dv]
}

wide! {
    fn attention_forward = attention_forward_loops(
        op: &Attention, m: AttentionDims, q: &[f32], k: &[f32], v: &[f32]
    ) -> Vec<f32>
}

wide! {
    fn attention_backward = attention_backward_loops(
        op: &Attention, m: AttentionDims, q: &[f32], k: &[f32], v: &[f32], g: &[f32]
    ) -> [Vec<f32>; 3]
}

/// Multi-head attention of q [N, L, d] over k, v [N, S, d] with `heads` heads, causal or
/// not: softmax(qkᵀ/√dₕ + mask) v per head, one graph node.
pub(crate) fn attention(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    heads: usize,
    causal: bool,
) -> Result<Tensor> {
    #[cfg(test)]
    if composed::on() {
        return composed::attention(q, k, v, heads, causal);
    }
    q.contiguous()?.apply_op3(
        &k.contiguous()?,
        &v.contiguous()?,
        Attention { heads, causal },
    )
}

/// Layer norm over the last dimension with weight γ and bias β.
struct LayerNorm {
    eps: f32,
}

/// Mean and 1/σ of one row; `centred` is scratch of the row's length.
#[inline(always)]
fn moments(row: &[f32], centred: &mut [f32], eps: f32) -> (f32, f32) {
    let d = row.len() as f32;
    let mean = sum(row) / d;
    for (c, &v) in centred.iter_mut().zip(row) {
        *c = (v - mean) * (v - mean);
    }
    (mean, 1.0 / (sum(centred) / d + eps).sqrt())
}

/// The layer norm's forward loop over rows of γ's length.
#[inline(always)]
fn layer_norm_forward_loops(x: &[f32], gamma: &[f32], beta: &[f32], eps: f32) -> Vec<f32> {
    let d = gamma.len();
    let mut y = vec![0f32; x.len()];
    for (xr, yr) in x.chunks_exact(d).zip(y.chunks_exact_mut(d)) {
        let (mean, rstd) = moments(xr, yr, eps);
        for (((yv, &xv), &g), &b) in yr.iter_mut().zip(xr).zip(gamma).zip(beta) {
            *yv = (xv - mean) * rstd * g + b;
        }
    }
    y
}

wide! {
    fn layer_norm_forward = layer_norm_forward_loops(
        x: &[f32], gamma: &[f32], beta: &[f32], eps: f32
    ) -> Vec<f32>
}

/// The layer norm's three gradients in one pass, [dx, dγ, dβ]: with x̂ = (x − μ)/σ and
/// h = g ⊙ γ, dx = (h − mean(h) − x̂ · mean(h ⊙ x̂)) / σ per row, dγ = Σ_rows g ⊙ x̂,
/// dβ = Σ_rows g.
#[inline(always)]
fn layer_norm_backward_loops(x: &[f32], gamma: &[f32], g: &[f32], eps: f32) -> [Vec<f32>; 3] {
    let d = gamma.len();
    let (mut dx, mut dgamma, mut dbeta) = (vec![0f32; x.len()], vec![0f32; d], vec![0f32; d]);
    let (mut xhat, mut h) = (vec![0f32; d], vec![0f32; d]);
    let rows = x.chunks_exact(d).zip(g.chunks_exact(d));
    for ((xr, gr), dr) in rows.zip(dx.chunks_exact_mut(d)) {
        let (mean, rstd) = moments(xr, dr, eps);
        for i in 0..d {
            xhat[i] = (xr[i] - mean) * rstd;
            h[i] = gr[i] * gamma[i];
            dgamma[i] += gr[i] * xhat[i];
            dbeta[i] += gr[i];
            dr[i] = h[i] * xhat[i];
        }
        let (mean_h, mean_hx) = (sum(&h) / d as f32, sum(dr) / d as f32);
        for i in 0..d {
            dr[i] = (h[i] - mean_h - xhat[i] * mean_hx) * rstd;
        }
    }
    [dx, dgamma, dbeta]
}

wide! {
    fn layer_norm_backward = layer_norm_backward_loops(
        x: &[f32], gamma: &[f32], g: &[f32], eps: f32
    ) -> [Vec<f32>; 3]
}

impl CustomOp3 for LayerNorm {
    fn name(&self) -> &'static str {
        "xnavdp-layer-norm"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let names = ["layer norm input", "layer norm weight", "layer norm bias"];
        let [x, gamma, beta] = three((s1, l1), (s2, l2), (s3, l3), names)?;
        let d = gamma.len();
        if d == 0 || beta.len() != d || l1.shape().dims().last() != Some(&d) {
            bail!(
                "layer norm: {:?} with a weight of {d} and a bias of {}",
                l1.shape(),
                beta.len()
            )
        }
        let y = layer_norm_forward(x, gamma, beta, self.eps);
        Ok((CpuStorage::F32(y), l1.shape().clone()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        gamma: &Tensor,
        _beta: &Tensor,
        _y: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (xv, gv) = (to_vec(x)?, to_vec(gamma)?);
        let [dx, dgamma, dbeta] = layer_norm_backward(&xv, &gv, &to_vec(grad)?, self.eps);
        let dev = x.device();
        Ok((
            Some(Tensor::from_vec(dx, x.shape(), dev)?),
            Some(Tensor::from_vec(dgamma, gamma.shape(), dev)?),
            Some(Tensor::from_vec(dbeta, gamma.shape(), dev)?),
        ))
    }
}

/// Layer norm of `x` over its last dimension, one graph node.
pub(crate) fn layer_norm(x: &Tensor, gamma: &Tensor, beta: &Tensor, eps: f32) -> Result<Tensor> {
    #[cfg(test)]
    if composed::on() {
        return candle_nn::ops::layer_norm_slow(x, gamma, beta, eps);
    }
    x.contiguous()?.apply_op3(gamma, beta, LayerNorm { eps })
}

/// `y = x Wᵀ + b` over the last dimension of x [.., k], W [n, k], b [n]: the bias written
/// into the output and the product accumulated onto it by one gemm call, as candle's own
/// matmul calls it.
struct Linear;

/// gemm's thread setting, as candle's matmul chooses it, read once: candle's
/// `get_num_threads` reads the environment (and, without `RAYON_NUM_THREADS`, the CPU
/// mask) on every call: 7.5 % of a learner's samples at these matrix sizes.
fn parallelism() -> gemm::Parallelism {
    static THREADS: std::sync::OnceLock<usize> = std::sync::OnceLock::new();
    match *THREADS.get_or_init(candle_core::utils::get_num_threads) {
        0 | 1 => gemm::Parallelism::None,
        n => gemm::Parallelism::Rayon(n),
    }
}

impl CustomOp3 for Linear {
    fn name(&self) -> &'static str {
        "xnavdp-linear"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let names = ["linear input", "linear weight", "linear bias"];
        let [x, w, b] = three((s1, l1), (s2, l2), (s3, l3), names)?;
        let (Some(&k), &[n, kw]) = (l1.shape().dims().last(), l2.shape().dims()) else {
            bail!("linear: input {:?} and weight {:?}", l1.shape(), l2.shape())
        };
        let m = x.len() / k.max(1);
        if k == 0 || k != kw || b.len() != n || w.len() != n * k {
            bail!(
                "linear: input {:?}, weight {n}x{kw}, bias {}",
                l1.shape(),
                b.len()
            )
        }
        let mut out = l1.shape().dims().to_vec();
        if let Some(last) = out.last_mut() {
            *last = n;
        }
        let mut y = Vec::with_capacity(m * n);
        for _ in 0..m {
            y.extend_from_slice(b);
        }
        // W [n, k] read as its [k, n] transpose: row stride 1, column stride k.
        let (xv, wt) = (Strided::new(x, k, 1), Strided::new(w, 1, k));
        gemm_views((&mut y, n), xv, wt, (m, n, k), 1.0, true, parallelism());
        Ok((CpuStorage::F32(y), Shape::from(out)))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _b: &Tensor,
        _y: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (n, k) = w.dims2()?;
        let g = grad.reshape(((), n))?;
        let x2 = x.reshape(((), k))?;
        let ones = Tensor::ones((1, g.dim(0)?), grad.dtype(), grad.device())?;
        let dx = g.matmul(w)?.reshape(x.shape())?;
        let dw = g.t()?.matmul(&x2)?;
        let db = ones.matmul(&g)?.flatten_all()?;
        Ok((Some(dx), Some(dw), Some(db)))
    }
}

/// `x Wᵀ + b` over the last dimension of x [.., k], W [n, k], b [n]: one graph node.
pub(crate) fn linear(x: &Tensor, w: &Tensor, b: &Tensor) -> Result<Tensor> {
    #[cfg(test)]
    if composed::on() {
        return x.broadcast_matmul(&w.t()?)?.broadcast_add(b);
    }
    x.contiguous()?
        .apply_op3(&w.contiguous()?, &b.contiguous()?, Linear)
}

/// The composed layers these kernels replace (candle primitives, as the project ran before
/// them): the whole-network tests run a policy through both and compare.
#[cfg(test)]
pub(crate) mod composed {
    use std::cell::Cell;

    use candle_core::{D, Tensor};

    thread_local! {
        static ON: Cell<bool> = const { Cell::new(false) };
    }

    /// Runs `f` with the composed layers in place of the fused kernels on this thread.
    pub(crate) fn with<T>(f: impl FnOnce() -> T) -> T {
        ON.with(|on| on.set(true));
        let out = f();
        ON.with(|on| on.set(false));
        out
    }

    pub(super) fn on() -> bool {
        ON.with(Cell::get)
    }

    /// Heads split out, scores scaled, an additive 0 / −∞ causal mask, candle_nn's
    /// composed softmax, the heads merged back.
    pub(super) fn attention(
        q: &Tensor,
        k: &Tensor,
        v: &Tensor,
        heads: usize,
        causal: bool,
    ) -> candle_core::Result<Tensor> {
        let (n, l, d) = q.dims3()?;
        let split = |x: &Tensor| -> candle_core::Result<Tensor> {
            let (n, len, d) = x.dims3()?;
            x.reshape((n, len, heads, d / heads))?
                .transpose(1, 2)?
                .contiguous()
        };
        let (q, k, v) = (split(q)?, split(k)?, split(v)?);
        let mut scores = (q.matmul(&k.t()?)? / ((d / heads) as f64).sqrt())?;
        if causal {
            let mask: Vec<f32> = (0..l * l)
                .map(|i| {
                    if i % l > i / l {
                        f32::NEG_INFINITY
                    } else {
                        0.0
                    }
                })
                .collect();
            scores = scores.broadcast_add(&Tensor::from_vec(mask, (l, l), q.device())?)?;
        }
        candle_nn::ops::softmax(&scores, D::Minus1)?
            .matmul(&v)?
            .transpose(1, 2)?
            .reshape((n, l, d))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::layers::tests::{diffs, random};
    use candle_core::{Device, Var};

    #[test]
    fn the_exponential_is_within_float_noise_of_libm() {
        let mut worst = 0f32;
        for i in 0..=200_000 {
            let x = -87.0 * i as f32 / 200_000.0;
            let (got, want) = (exp_nonpositive(x), x.exp());
            worst = worst.max((got - want).abs() / want);
        }
        assert!(worst < 3e-7, "relative error {worst}");
        assert!(exp_nonpositive(-1e30) >= 0.0 && exp_nonpositive(-1e30) < 1e-37);
    }

    #[test]
    fn the_attention_equals_the_composed_one_in_value_and_gradient() {
        // Sampling's and training's shapes: self-attention over the 24 action tokens,
        // cross-attention to 10 memory tokens, and odd sizes.
        for (n, l, s, d, heads, causal) in [
            (128, 24, 24, 64, 4, true),
            (32, 24, 10, 64, 4, false),
            (3, 5, 5, 6, 2, true),
            (2, 3, 7, 4, 1, false),
        ] {
            let q = Var::from_tensor(&random(&[n, l, d], 1)).unwrap();
            let k = Var::from_tensor(&random(&[n, s, d], 2)).unwrap();
            let v = Var::from_tensor(&random(&[n, s, d], 3)).unwrap();
            let fused = attention(&q, &k, &v, heads, causal).unwrap();
            let reference = composed::attention(&q, &k, &v, heads, causal).unwrap();
            let (value, grads) = diffs(&[&q, &k, &v], &fused, &reference);
            assert!(value < 1e-5, "{n}x{l}x{s}x{d}: value differs by {value}");
            for (g, name) in grads.iter().zip(["q", "k", "v"]) {
                assert!(
                    *g < 1e-4,
                    "{n}x{l}x{s}x{d}: gradient of {name} differs by {g}"
                );
            }
        }
        let q = random(&[2, 3, 6], 4);
        assert!(attention(&q, &random(&[2, 4, 6], 5), &random(&[2, 4, 6], 6), 2, true).is_err());
        assert!(attention(&q, &q, &q, 4, false).is_err());
    }

    #[test]
    fn the_layer_norm_equals_the_composed_one_in_value_and_gradient() {
        for shape in [vec![128, 24, 64], vec![32, 10, 64], vec![5, 3], vec![1, 7]] {
            let d = *shape.last().unwrap();
            let x = Var::from_tensor(&random(&shape, 2)).unwrap();
            let gamma = Var::from_tensor(&random(&[d], 3)).unwrap();
            let beta = Var::from_tensor(&random(&[d], 4)).unwrap();
            let fused = layer_norm(&x, &gamma, &beta, 1e-5).unwrap();
            let composed = candle_nn::ops::layer_norm_slow(&x, &gamma, &beta, 1e-5).unwrap();
            let (value, grads) = diffs(&[&x, &gamma, &beta], &fused, &composed);
            assert!(value < 1e-5, "{shape:?}: value differs by {value}");
            for (g, name) in grads.iter().zip(["x", "γ", "β"]) {
                assert!(*g < 1e-4, "{shape:?}: gradient of {name} differs by {g}");
            }
        }
    }

    #[test]
    fn the_linear_equals_matmul_plus_bias_in_value_and_gradient() {
        for (m, k, n) in [
            (3072, 64, 64),
            (3072, 64, 128),
            (384, 128, 64),
            (5, 3, 2),
            (1, 1, 1),
        ] {
            // Matrices, and the same rows as [2, m / 2 …] blocks where m is even.
            let shape = if m % 2 == 0 {
                vec![2, m / 2, k]
            } else {
                vec![m, k]
            };
            let x = Var::from_tensor(&random(&shape, 5)).unwrap();
            let w = Var::from_tensor(&random(&[n, k], 6)).unwrap();
            let b = Var::from_tensor(&random(&[n], 8)).unwrap();
            let fused = linear(&x, &w, &b).unwrap();
            let composed = x
                .broadcast_matmul(&w.t().unwrap())
                .unwrap()
                .broadcast_add(&b)
                .unwrap();
            let (value, grads) = diffs(&[&x, &w, &b], &fused, &composed);
            assert!(value < 1e-5, "{m}x{k}x{n}: value differs by {value}");
            for (g, name) in grads.iter().zip(["x", "W", "b"]) {
                assert!(*g < 1e-4, "{m}x{k}x{n}: gradient of {name} differs by {g}");
            }
        }
    }

    /// Central differences in f64 of a scalar loss of one input, against the fused backward.
    fn finite_difference(loss: impl Fn(&Tensor) -> Tensor, input: &Var, what: &str) {
        let grad = loss(input).backward().unwrap();
        let grad: Vec<f32> = grad
            .get(input)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        let base: Vec<f32> = input.flatten_all().unwrap().to_vec1().unwrap();
        let h = 1e-2f32;
        for i in (0..base.len()).step_by(base.len().div_ceil(12)) {
            let at = |delta: f32| {
                let mut v = base.clone();
                v[i] += delta;
                let t = Tensor::from_vec(v, input.shape(), &Device::Cpu).unwrap();
                f64::from(loss(&t).to_scalar::<f32>().unwrap())
            };
            let numeric = (at(h) - at(-h)) / (2.0 * f64::from(h));
            let err = (numeric - f64::from(grad[i])).abs();
            assert!(
                err < 2e-3 * numeric.abs().max(1.0),
                "{what}[{i}]: {numeric} vs {}",
                grad[i]
            );
        }
    }

    #[test]
    fn the_backward_passes_agree_with_finite_differences() {
        let (k, v, w) = (
            random(&[2, 5, 6], 18),
            random(&[2, 5, 6], 19),
            random(&[2, 5, 6], 9),
        );
        let q = Var::from_tensor(&random(&[2, 5, 6], 10)).unwrap();
        for causal in [true, false] {
            let of_q = |t: &Tensor| {
                let y = attention(t, &k, &v, 2, causal).unwrap();
                (y * &w).unwrap().sum_all().unwrap()
            };
            finite_difference(of_q, &q, "attention q");
            let of_k = |t: &Tensor| {
                let y = attention(&q, t, &v, 2, causal).unwrap();
                (y * &w).unwrap().sum_all().unwrap()
            };
            finite_difference(of_k, &Var::from_tensor(&k).unwrap(), "attention k");
            let of_v = |t: &Tensor| {
                let y = attention(&q, &k, t, 2, causal).unwrap();
                (y * &w).unwrap().sum_all().unwrap()
            };
            finite_difference(of_v, &Var::from_tensor(&v).unwrap(), "attention v");
        }

        let (gamma, beta) = (random(&[6], 11), random(&[6], 12));
        let wn = random(&[4, 6], 13);
        let x = Var::from_tensor(&random(&[4, 6], 14)).unwrap();
        let norm = |t: &Tensor| {
            let y = layer_norm(t, &gamma, &beta, 1e-5).unwrap();
            (y * &wn).unwrap().sum_all().unwrap()
        };
        finite_difference(norm, &x, "layer norm");

        let (weight, bias) = (random(&[3, 6], 15), random(&[3], 16));
        let wl = random(&[4, 3], 17);
        let lin = |t: &Tensor| {
            let y = linear(t, &weight, &bias).unwrap();
            (y * &wl).unwrap().sum_all().unwrap()
        };
        finite_difference(lin, &x, "linear");
    }
}
