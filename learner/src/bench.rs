//! Learner figures for `xnavdp bench`.

use std::time::Instant;

use candle_core::Device;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use xnavdp_policy::config::PolicyConfig;
use xnavdp_policy::dataset::{CHUNK_LEN, Dataset, SCORE_CANDIDATES};
use xnavdp_policy::flops;
use xnavdp_policy::model::Policy;

use crate::pretrain::{PretrainConfig, PretrainError, pretrain};

/// Pretraining throughput on the default model: samples per second and achieved FLOP/s.
#[derive(Clone, Debug, serde::Serialize)]
pub struct TrainingRate {
    pub samples_per_second: f64,
    pub flops: f64,
}

/// Runs pretraining steps of `batch` random samples for at least `seconds`.
pub fn pretrain_rate(batch: usize, seconds: f64) -> Result<TrainingRate, PretrainError> {
    let config = PolicyConfig::default();
    let policy = Policy::new(config.clone(), &Device::Cpu)?;
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let pixels = config.depth_width * config.depth_height;
    let mut data = Dataset::new(config.depth_width as u32, config.depth_height as u32);
    for _ in 0..64 {
        data.depth_mm
            .extend((0..pixels).map(|_| rng.random_range(100..5000u16)));
        data.goals
            .push([rng.random_range(-5.0..5.0), rng.random_range(-5.0..5.0)]);
        let chunk = |rng: &mut ChaCha8Rng| {
            let mut wp = [[0.0f32; 2]; CHUNK_LEN];
            for (k, p) in wp.iter_mut().enumerate() {
                *p = [0.1 * k as f32, rng.random_range(-0.05..0.05) * k as f32];
            }
            wp
        };
        data.waypoints.push(chunk(&mut rng));
        for _ in 0..SCORE_CANDIDATES {
            data.candidates.push(chunk(&mut rng));
            data.scores.push(rng.random_range(-2.0..1.0));
        }
    }
    let train = PretrainConfig {
        steps: 4,
        batch,
        ..PretrainConfig::default()
    };
    pretrain(&policy, &data, &train, |_, _| {})?;
    let start = Instant::now();
    let mut samples = 0usize;
    while start.elapsed().as_secs_f64() < seconds || samples == 0 {
        pretrain(&policy, &data, &train, |_, _| samples += batch)?;
    }
    let rate = samples as f64 / start.elapsed().as_secs_f64();
    Ok(TrainingRate {
        samples_per_second: rate,
        flops: rate * flops::pretrain_sample(&config, SCORE_CANDIDATES),
    })
}
