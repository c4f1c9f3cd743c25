//! Analytic FLOP counts of the networks (multiply-adds count 2), for the achieved-FLOP/s
//! figures of `xnavdp bench`. Only matrix products and convolutions are counted: norms,
//! activations and softmax are a few percent on top.

use crate::chunk_critic::CRITIC_LAYERS;
use crate::config::{PolicyConfig, conv_out};

/// A [m, k] × [k, n] product.
fn mm(m: usize, k: usize, n: usize) -> f64 {
    2.0 * (m * k * n) as f64
}

/// The depth encoder on `states` images.
pub fn encoder(c: &PolicyConfig, states: usize) -> f64 {
    let widths = [1, 16, 32, c.d_model];
    let (mut h, mut w) = (c.depth_height, c.depth_width);
    let mut total = 0.0;
    for i in 0..3 {
        (h, w) = (conv_out(h), conv_out(w));
        total += mm(h * w, 9 * widths[i], widths[i + 1]);
    }
    total += mm(c.d_model, c.encoder_positions(), c.obs_tokens);
    total += mm(c.obs_tokens, c.d_model, c.d_model);
    total * states as f64
}

/// One pre-norm decoder layer over `rows` sequences of `len` tokens attending to `memory`
/// tokens.
fn layer(c: &PolicyConfig, rows: usize, len: usize, memory: usize) -> f64 {
    let d = c.d_model;
    let self_attn = 4.0 * mm(len, d, d) + 2.0 * mm(len, d, len);
    let cross = 2.0 * mm(len, d, d) + 2.0 * mm(memory, d, d) + 2.0 * mm(len, d, memory);
    let ff = mm(len, d, c.ff) + mm(len, c.ff, d);
    (self_attn + cross + ff) * rows as f64
}

/// One epsilon prediction for `rows` chunks (the base path; the ft path's embodiment
/// modules add under 1 %).
pub fn epsilon(c: &PolicyConfig, rows: usize) -> f64 {
    let (h, d) = (c.horizon, c.d_model);
    let memory = 2 + c.obs_tokens;
    let io = (mm(h, c.action_dim, d) + mm(h, d, c.action_dim)) * rows as f64;
    io + c.decoder_layers as f64 * layer(c, rows, h, memory)
}

/// One chunk-critic evaluation (Q or the filtering score) for `rows` chunks.
pub fn critic(c: &PolicyConfig, rows: usize) -> f64 {
    let (h, d) = (c.horizon, c.d_model);
    let head = (mm(h, c.action_dim, d) + mm(1, d, d) + mm(1, d, 1)) * rows as f64;
    head + CRITIC_LAYERS as f64 * layer(c, rows, h, 1 + c.obs_tokens)
}

/// One planning decision: encode a state, denoise `candidates` chunks through all K steps.
pub fn decision(c: &PolicyConfig, candidates: usize) -> f64 {
    encoder(c, 1) + c.diffusion_steps as f64 * epsilon(c, candidates)
}

/// One pretraining sample: encoder, both branches' epsilon and `scored` critic rows, forward
/// and backward (backward ≈ 2 × forward).
pub fn pretrain_sample(c: &PolicyConfig, scored: usize) -> f64 {
    3.0 * (encoder(c, 1) + 2.0 * epsilon(c, 1) + critic(c, scored))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn counts_scale_with_rows_and_match_a_hand_count() {
        let c = PolicyConfig::default();
        assert_eq!(epsilon(&c, 8), 8.0 * epsilon(&c, 1));
        assert_eq!(decision(&c, 16) - encoder(&c, 1), 10.0 * epsilon(&c, 16));
        // Outputs x channels out x 3x3 taps x channels in x 2 per convolution, then the
        // spatial pool (48 positions -> 1 token) and the 2 x 2 projection.
        let one_conv = PolicyConfig {
            d_model: 2,
            obs_tokens: 1,
            ..c.clone()
        };
        let convs = 24.0 * 32.0 * 16.0 * 9.0 * 1.0 * 2.0
            + 12.0 * 16.0 * 32.0 * 9.0 * 16.0 * 2.0
            + 6.0 * 8.0 * 2.0 * 9.0 * 32.0 * 2.0;
        let expect = convs + 2.0 * 2.0 * 48.0 + 2.0 * 2.0 * 2.0;
        assert_eq!(encoder(&one_conv, 1), expect);
    }
}
