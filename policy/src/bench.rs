//! Policy figures for `xnavdp bench`.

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
