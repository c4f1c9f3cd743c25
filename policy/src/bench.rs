//! Policy figures for `xnavdp bench`.

use std::time::{Duration, Instant};

use candle_core::{Device, Tensor};
use serde::Serialize;

use crate::config::{PolicyConfig, PolicyError};
use crate::sample::decisions_per_second;

/// Decisions per second (16 candidates × K steps) for one state per call and for a batch
/// of 8, on the default config.
#[derive(Clone, Debug, Serialize)]
pub struct DecisionRates {
    pub single: f64,
    pub batch8: f64,
}

pub fn decision_rates(seconds: f64) -> Result<DecisionRates, PolicyError> {
    let config = PolicyConfig::default();
    Ok(DecisionRates {
        single: decisions_per_second(&config, 1, 16, seconds)?,
        batch8: decisions_per_second(&config, 8, 16, seconds)?,
    })
}

/// FLOP/s of a plain square f32 matmul of side `n` through candle on the current rayon
/// pool: the ceiling the networks' FLOP/s are compared with.
pub fn matmul_flops_per_second(n: usize, seconds: f64) -> Result<f64, PolicyError> {
    let a = Tensor::rand(-1f32, 1.0, (n, n), &Device::Cpu)?;
    let b = Tensor::rand(-1f32, 1.0, (n, n), &Device::Cpu)?;
    a.matmul(&b)?;
    let budget = Duration::from_secs_f64(seconds);
    let start = Instant::now();
    let mut calls = 0u64;
    while start.elapsed() < budget || calls == 0 {
        a.matmul(&b)?;
        calls += 1;
    }
    Ok(calls as f64 * 2.0 * (n * n * n) as f64 / start.elapsed().as_secs_f64())
}
