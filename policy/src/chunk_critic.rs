//! The chunk critic network (docs/METHOD.md §3): an action chunk's tokens attend to each other
//! and to the observation memory, mean-pooled, MLP, one scalar; the policy's filtering score
//! (`score.`) and each of the twin critics ([`TwinCritic`](crate::critic::TwinCritic)) is one.

use candle_core::{D, Module, Tensor};
use candle_nn::{Init, VarBuilder};

use crate::config::{PolicyConfig, PolicyError};
use crate::cost_to_go;
use crate::layers::{DecoderLayer, Linear, Norm, add_trailing, linear};
use crate::memory::Memory;

/// Attention layers of every critic.
pub const CRITIC_LAYERS: usize = 1;

/// Q(s, a) or the filtering score: chunk tokens attend to each other and to the memory.
#[derive(Debug, Clone)]
pub struct ChunkCritic {
    input: Linear,
    /// [d_model, 2], zeros at initialisation, with `score_positions`: the embedding of each
    /// waypoint's position (metres) added to its delta's.
    positions: Option<Tensor>,
    /// Network units per metre (the chunk's deltas are in network units).
    action_scale: f64,
    /// [H, d_model].
    pos: Tensor,
    layers: Vec<DecoderLayer>,
    norm: Norm,
    fc1: Linear,
    fc2: Linear,
    /// [d_model, 1], Q critics with the privileged input only: the embedding of the
    /// cost-to-go patch read at each waypoint (docs/METHOD.md §3, "Privileged input").
    cost_to_go: Option<Tensor>,
}

impl ChunkCritic {
    /// `cost_to_go`: whether the critic reads the privileged patch (never the score).
    pub(crate) fn new(
        c: &PolicyConfig,
        vb: VarBuilder,
        cost_to_go: bool,
    ) -> candle_core::Result<Self> {
        let d = c.d_model;
        let pos = vb.get_with_hints(
            (c.horizon, d),
            "pos",
            Init::Randn {
                mean: 0.0,
                stdev: 0.02,
            },
        )?;
        let layers = (0..CRITIC_LAYERS)
            .map(|i| DecoderLayer::new(c, vb.pp("layers").pp(i)))
            .collect::<candle_core::Result<_>>()?;
        let positions = c
            .score_positions
            .then(|| vb.get_with_hints((d, c.action_dim), "positions", Init::Const(0.0)))
            .transpose()?;
        let cost_to_go = cost_to_go
            .then(|| {
                vb.get_with_hints(
                    (d, 1),
                    "cost_to_go",
                    Init::Randn {
                        mean: 0.0,
                        stdev: 0.5,
                    },
                )
            })
            .transpose()?;
        Ok(Self {
            input: linear(c.action_dim, d, vb.pp("input"))?,
            positions,
            action_scale: c.action_scale,
            pos,
            layers,
            norm: Norm::new(d, vb.pp("norm"))?,
            fc1: linear(d, d, vb.pp("fc1"))?,
            fc2: linear(d, 1, vb.pp("fc2"))?,
            cost_to_go,
        })
    }

    /// Whether this critic reads the privileged cost-to-go patch.
    pub fn reads_cost_to_go(&self) -> bool {
        self.cost_to_go.is_some()
    }

    /// chunk [N, H, 2] (network units) with memory rows [N] → values [N]. Differentiable.
    pub fn forward(&self, memory: &Memory, chunk: &Tensor) -> Result<Tensor, PolicyError> {
        let n = memory.len();
        let (h, a) = (self.pos.dims2()?.0, self.input.weight().dims()[1]);
        if chunk.dims() != [n, h, a] {
            return Err(PolicyError::Shape {
                what: "critic chunk",
                expected: format!("[{n}, {h}, {a}]"),
                got: chunk.dims().to_vec(),
            });
        }
        let mem = memory.tokens()?;
        let mut x = add_trailing(&self.input.forward(chunk)?, &self.pos)?;
        if let Some(w) = &self.positions {
            let metres = (chunk.cumsum(1)? / self.action_scale)?;
            x = (x + metres.broadcast_matmul(&w.t()?)?)?;
        }
        if let Some(w) = &self.cost_to_go {
            let v = self.waypoint_cost_to_go(memory, chunk)?;
            x = (x + v.broadcast_matmul(&w.t()?)?)?;
        }
        for layer in &self.layers {
            // Non-causal: every chunk token sees every other.
            x = layer.forward(&x, &mem, false)?;
        }
        let pooled = self.norm.forward(&x)?.mean(1)?;
        let q = self.fc2.forward(&self.fc1.forward(&pooled)?.silu()?)?;
        Ok(q.squeeze(D::Minus1)?)
    }
}

impl ChunkCritic {
    /// The memory's patch read at every waypoint of `chunk` ([N, H, 2] network units),
    /// divided by its limit: [N, H, 1] in [-1, 1], no gradient (the critic's Q is a weight
    /// over candidates, never differentiated in the chunk).
    fn waypoint_cost_to_go(&self, memory: &Memory, chunk: &Tensor) -> Result<Tensor, PolicyError> {
        let patch = memory.cost_to_go().ok_or_else(|| {
            PolicyError::InvalidRequest(
                "this critic reads the privileged cost-to-go patch and the states carry none"
                    .into(),
            )
        })?;
        let patches = patch.to_vec2::<f32>()?;
        let deltas = chunk.to_vec3::<f32>()?;
        let (n, h) = (deltas.len(), deltas.first().map_or(0, Vec::len));
        let mut v = Vec::with_capacity(n * h);
        for (patch, chunk) in patches.iter().zip(&deltas) {
            let mut p = [0f64; 2];
            for d in chunk {
                p[0] += f64::from(d[0]) / self.action_scale;
                p[1] += f64::from(d[1]) / self.action_scale;
                v.push(cost_to_go::lookup(patch, p) / cost_to_go::LIMIT_M);
            }
        }
        Ok(Tensor::from_vec(v, (n, h, 1), chunk.device())?)
    }
}
