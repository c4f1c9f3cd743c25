//! The layers the policy and its critics share: Linear, LayerNorm, multi-head attention, the
//! pre-norm decoder layer, and the 3×3 convolution of the depth encoder.
//!
//! Written for the backward pass on CPU. candle's gradient of a broadcast sums the
//! broadcast dimensions one element at a time, an index division per element, and its
//! convolution backward is a direct transposed convolution: together more than half of a
//! pretraining step (docs/BENCHMARKS.md, "Where a training step goes"). Here Linear (with
//! its bias), LayerNorm and multi-head attention are fused kernels with their own backward
//! ([`crate::fused`]), the positional embedding is spread over the rows by a matmul with
//! ones, so its gradient is one matmul too, and the convolution is an im2col gather and one
//! fused Linear, whose backward is a scatter-add and matmuls. Training and sampling run the
//! same kernels. The forward values are those of the candle_nn layers up to float rounding,
//! and the parameters keep their names and shapes, so checkpoints load unchanged.

use candle_core::{Module, Tensor};
use candle_nn::{Init, VarBuilder};

use crate::config::PolicyConfig;
use crate::fused;

/// `v` [shape of x's trailing dims] repeated over x's leading rows as `ones @ v`: the
/// same values as a broadcast, with a matmul for a gradient.
fn spread(x: &Tensor, v: &Tensor) -> candle_core::Result<Tensor> {
    let n = v.elem_count();
    if !x.dims().ends_with(v.dims()) {
        return Err(candle_core::Error::Msg(format!(
            "cannot spread {:?} over {:?}",
            v.dims(),
            x.dims()
        )));
    }
    let ones = Tensor::ones((x.elem_count() / n, 1), v.dtype(), v.device())?;
    ones.matmul(&v.reshape((1, n))?)?.reshape(x.shape())
}

/// `x + v`, `v` shaped like x's trailing dimensions (a positional embedding).
pub(crate) fn add_trailing(x: &Tensor, v: &Tensor) -> candle_core::Result<Tensor> {
    x + spread(x, v)?
}

/// `y = x Wᵀ + b` over the last dimension, as `candle_nn::Linear` (same parameters and
/// initialisation), one fused matmul-and-bias.
#[derive(Debug, Clone)]
pub struct Linear {
    weight: Tensor,
    bias: Tensor,
}

impl Linear {
    /// [out, in].
    pub fn weight(&self) -> &Tensor {
        &self.weight
    }
}

impl Module for Linear {
    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        fused::linear(x, &self.weight, &self.bias)
    }
}

/// A Linear `in_dim → out_dim` initialised as `candle_nn::linear`.
pub(crate) fn linear(in_dim: usize, out_dim: usize, vb: VarBuilder) -> candle_core::Result<Linear> {
    let l = candle_nn::linear(in_dim, out_dim, vb)?;
    let bias = l
        .bias()
        .cloned()
        .ok_or_else(|| candle_core::Error::Msg("candle_nn::linear without a bias".into()))?;
    Ok(Linear {
        weight: l.weight().clone(),
        bias,
    })
}

/// A 3×3 convolution with stride 2 and padding 1 on channels-last images of one size,
/// parameters as `candle_nn::conv2d` (`weight` [out, in, 3, 3], `bias` [out]).
#[derive(Debug, Clone)]
pub(crate) struct Conv3x3 {
    weight: Tensor,
    bias: Tensor,
    /// The input's (H, W).
    size: (usize, usize),
    /// The im2col gather over the padded image, built once: padded row oy·2 + ky, column
    /// ox·2 + kx, ordered (oy, ox, ky, kx).
    index: Tensor,
}

impl Conv3x3 {
    /// For inputs of `size` (H, W).
    pub(crate) fn new(
        c_in: usize,
        c_out: usize,
        size: (usize, usize),
        vb: VarBuilder,
    ) -> candle_core::Result<Self> {
        let cfg = candle_nn::Conv2dConfig {
            padding: 1,
            stride: 2,
            ..Default::default()
        };
        let conv = candle_nn::conv2d(c_in, c_out, 3, cfg, vb.clone())?;
        let bias = conv
            .bias()
            .cloned()
            .ok_or_else(|| candle_core::Error::Msg("conv2d without a bias".into()))?;
        let (ho, wo) = Self::output(size);
        let wp = size.1 + 2;
        let mut index = Vec::with_capacity(ho * wo * 9);
        for oy in 0..ho {
            for ox in 0..wo {
                for ky in 0..3 {
                    for kx in 0..3 {
                        index.push(((oy * 2 + ky) * wp + ox * 2 + kx) as u32);
                    }
                }
            }
        }
        Ok(Self {
            weight: conv.weight().clone(),
            bias,
            size,
            index: Tensor::from_vec(index, ho * wo * 9, vb.device())?,
        })
    }

    /// The output's (H, W) for an input of `size`: ⌈H/2⌉ × ⌈W/2⌉.
    pub(crate) fn output((h, w): (usize, usize)) -> (usize, usize) {
        (h.div_ceil(2), w.div_ceil(2))
    }

    /// x [B, H, W, C_in] → [B, ⌈H/2⌉, ⌈W/2⌉, C_out].
    pub(crate) fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let (b, h, w, c) = x.dims4()?;
        if (h, w) != self.size {
            return Err(candle_core::Error::Msg(format!(
                "a convolution built for {:?} images got {h}x{w}",
                self.size
            )));
        }
        let (c_out, _, _, _) = self.weight.dims4()?;
        let (ho, wo) = Self::output(self.size);
        let padded = x.pad_with_zeros(1, 1, 1)?.pad_with_zeros(2, 1, 1)?;
        let patches = padded
            .reshape((b, (h + 2) * (w + 2), c))?
            .index_select(&self.index, 1)?
            .reshape((b * ho * wo, 9 * c))?;
        // [out, in, ky, kx] → rows (ky, kx, in), as the patches.
        let kernel = self
            .weight
            .permute((0, 2, 3, 1))?
            .contiguous()?
            .reshape((c_out, 9 * c))?;
        fused::linear(&patches, &kernel, &self.bias)?.reshape((b, ho, wo, c_out))
    }
}

/// LayerNorm with `weight` and `bias`.
#[derive(Debug, Clone)]
pub(crate) struct Norm {
    weight: Tensor,
    bias: Tensor,
}

impl Norm {
    const EPS: f32 = 1e-5;

    pub(crate) fn new(d: usize, vb: VarBuilder) -> candle_core::Result<Self> {
        Ok(Self {
            weight: vb.get_with_hints(d, "weight", Init::Const(1.0))?,
            bias: vb.get_with_hints(d, "bias", Init::Const(0.0))?,
        })
    }

    pub(crate) fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        fused::layer_norm(x, &self.weight, &self.bias, Self::EPS)
    }
}

pub(crate) fn zero_linear(
    in_dim: usize,
    out_dim: usize,
    vb: VarBuilder,
) -> candle_core::Result<Linear> {
    let w = vb.get_with_hints((out_dim, in_dim), "weight", Init::Const(0.0))?;
    let b = vb.get_with_hints(out_dim, "bias", Init::Const(0.0))?;
    Ok(Linear { weight: w, bias: b })
}

/// Multi-head attention with separate q, k, v and output projections.
#[derive(Debug, Clone)]
struct Attention {
    q: Linear,
    k: Linear,
    v: Linear,
    out: Linear,
    heads: usize,
}

impl Attention {
    fn new(c: &PolicyConfig, vb: VarBuilder) -> candle_core::Result<Self> {
        let d = c.d_model;
        Ok(Self {
            q: linear(d, d, vb.pp("q"))?,
            k: linear(d, d, vb.pp("k"))?,
            v: linear(d, d, vb.pp("v"))?,
            out: linear(d, d, vb.pp("out"))?,
            heads: c.heads,
        })
    }

    /// Queries from `x` [N, L, d], keys and values from `ctx` [N, S, d]; with `causal`
    /// (self-attention, S = L) query i sees keys 0..=i.
    fn forward(&self, x: &Tensor, ctx: &Tensor, causal: bool) -> candle_core::Result<Tensor> {
        let (q, k, v) = (
            self.q.forward(x)?,
            self.k.forward(ctx)?,
            self.v.forward(ctx)?,
        );
        self.out
            .forward(&fused::attention(&q, &k, &v, self.heads, causal)?)
    }
}

/// Pre-norm decoder layer: causal self-attention, cross-attention to the memory, ReLU
/// feed-forward (PyTorch's TransformerDecoderLayer default, as NavDP uses).
#[derive(Debug, Clone)]
pub(crate) struct DecoderLayer {
    norm1: Norm,
    self_attn: Attention,
    norm2: Norm,
    cross_attn: Attention,
    norm3: Norm,
    fc1: Linear,
    fc2: Linear,
}

impl DecoderLayer {
    pub(crate) fn new(c: &PolicyConfig, vb: VarBuilder) -> candle_core::Result<Self> {
        let d = c.d_model;
        Ok(Self {
            norm1: Norm::new(d, vb.pp("norm1"))?,
            self_attn: Attention::new(c, vb.pp("self_attn"))?,
            norm2: Norm::new(d, vb.pp("norm2"))?,
            cross_attn: Attention::new(c, vb.pp("cross_attn"))?,
            norm3: Norm::new(d, vb.pp("norm3"))?,
            fc1: linear(d, c.ff, vb.pp("ff").pp("fc1"))?,
            fc2: linear(c.ff, d, vb.pp("ff").pp("fc2"))?,
        })
    }

    /// With `causal`, action token i attends to tokens 0..=i in the self-attention (the
    /// policy's decoders); without, every token sees every other (the critics).
    pub(crate) fn forward(
        &self,
        x: &Tensor,
        memory: &Tensor,
        causal: bool,
    ) -> candle_core::Result<Tensor> {
        let h = self.norm1.forward(x)?;
        let x = (x + self.self_attn.forward(&h, &h, causal)?)?;
        let h = self.norm2.forward(&x)?;
        let x = (&x + self.cross_attn.forward(&h, memory, false)?)?;
        let h = self
            .fc2
            .forward(&self.fc1.forward(&self.norm3.forward(&x)?)?.relu()?)?;
        x + h
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use candle_core::{Device, Var};
    use candle_nn::VarMap;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// Seeded values in [−1, 1); shared by the kernels' tests.
    pub(crate) fn random(shape: &[usize], seed: u64) -> Tensor {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let n = shape.iter().product();
        let v: Vec<f32> = (0..n).map(|_| rng.random_range(-1.0..1.0)).collect();
        Tensor::from_vec(v, shape, &Device::Cpu).expect("tensor")
    }

    /// Largest difference relative to the largest magnitude of `want`.
    pub(crate) fn rel_diff(got: &Tensor, want: &Tensor) -> f32 {
        let scale = want
            .abs()
            .and_then(|a| a.max_all())
            .and_then(|m| m.to_scalar::<f32>());
        let diff = (got - want)
            .and_then(|d| d.abs())
            .and_then(|d| d.max_all())
            .and_then(|m| m.to_scalar::<f32>());
        diff.expect("diff") / scale.expect("scale").max(1e-12)
    }

    /// How far `ours` is from `theirs` (relative, [`rel_diff`]) in value and in the gradient
    /// of a fixed weighting of it with respect to each of `inputs`; shared by the kernels'
    /// tests.
    pub(crate) fn diffs(inputs: &[&Var], ours: &Tensor, theirs: &Tensor) -> (f32, Vec<f32>) {
        let w = random(ours.dims(), 99);
        let g_ours = (ours * &w).unwrap().sum_all().unwrap().backward().unwrap();
        let g_theirs = (theirs * &w)
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        let grads = inputs
            .iter()
            .map(|v| rel_diff(g_ours.get(v).unwrap(), g_theirs.get(v).unwrap()))
            .collect();
        (rel_diff(ours, theirs), grads)
    }

    /// A layer's output and the gradients of a fixed weighting of it with respect to its
    /// input and every parameter, against the candle_nn layer on the same parameters.
    fn compare(input: &Var, params: &VarMap, ours: &Tensor, theirs: &Tensor, what: &str) {
        let mut vars: Vec<(String, Var)> =
            params.data().lock().unwrap().clone().into_iter().collect();
        vars.push(("input".into(), input.clone()));
        let refs: Vec<&Var> = vars.iter().map(|(_, v)| v).collect();
        let (value, grads) = diffs(&refs, ours, theirs);
        assert!(value < 1e-5, "{what}: forward differs");
        for ((name, _), g) in vars.iter().zip(grads) {
            assert!(g < 1e-4, "{what}: gradient of {name} differs");
        }
    }

    #[test]
    fn the_convolution_matches_candle_conv2d_in_values_and_gradients() {
        // Odd and even sizes: the output is ⌈H/2⌉ × ⌈W/2⌉ either way (candle's own conv
        // backward needs H and W of one parity: it pads both by the height's remainder).
        for (h, w) in [(7, 9), (8, 6)] {
            let params = VarMap::new();
            let vb = VarBuilder::from_varmap(&params, candle_core::DType::F32, &Device::Cpu);
            let ours = Conv3x3::new(3, 5, (h, w), vb.clone()).unwrap();
            let cfg = candle_nn::Conv2dConfig {
                padding: 1,
                stride: 2,
                ..Default::default()
            };
            let theirs = candle_nn::conv2d(3, 5, 3, cfg, vb).unwrap();
            let x = Var::from_tensor(&random(&[2, 3, h, w], 1)).unwrap();
            let nhwc = x.permute((0, 2, 3, 1)).unwrap();
            let got = ours.forward(&nhwc).unwrap().permute((0, 3, 1, 2)).unwrap();
            let want = theirs.forward(x.as_tensor()).unwrap();
            assert_eq!(got.dims(), want.dims());
            compare(&x, &params, &got, &want, "conv");
        }
    }

    #[test]
    fn linear_and_norm_match_candle_nn_in_values_and_gradients() {
        let params = VarMap::new();
        let vb = VarBuilder::from_varmap(&params, candle_core::DType::F32, &Device::Cpu);
        let ours = linear(6, 4, vb.pp("l")).unwrap();
        let theirs = candle_nn::Linear::new(ours.weight.clone(), Some(ours.bias.clone()));
        let x = Var::from_tensor(&random(&[3, 5, 6], 2)).unwrap();
        let (got, want) = (ours.forward(&x).unwrap(), theirs.forward(&x).unwrap());
        compare(&x, &params, &got, &want, "linear");

        let params = VarMap::new();
        let vb = VarBuilder::from_varmap(&params, candle_core::DType::F32, &Device::Cpu);
        let norm = Norm::new(6, vb).unwrap();
        // Away from the defaults γ = 1, β = 0.
        for (i, var) in params.data().lock().unwrap().values().enumerate() {
            var.set(&random(&[6], 10 + i as u64)).unwrap();
        }
        let x = Var::from_tensor(&random(&[3, 5, 6], 3)).unwrap();
        let got = norm.forward(&x).unwrap();
        let want =
            candle_nn::ops::layer_norm_slow(&x, &norm.weight, &norm.bias, Norm::EPS).unwrap();
        compare(&x, &params, &got, &want, "norm");
    }
}
