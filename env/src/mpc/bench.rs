//! MPC throughput for `xnavdp bench`: a fixed set of representative chunks and solves per
//! second over them.

use std::hint::black_box;
use std::time::Instant;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::linalg::clamp;
use super::{Mpc, MpcConfig, MpcSolver, track_chunk};
use crate::chunk::{ChunkConfig, ProcessedChunk, postprocess};

/// A fixed, seeded set of post-processed chunks of 24 waypoints: straight (long and short),
/// arcs of radius 1, 2 and 4 m both ways, S-curves, a right-angle turn, reverse chunks (one
/// truncated) and random smooth chunks.
pub(super) fn representative_chunks() -> Vec<ProcessedChunk> {
    const H: usize = 24;
    let mut raw: Vec<Vec<[f64; 2]>> = vec![
        (1..=H).map(|i| [0.1 * i as f64, 0.0]).collect(),
        (1..=H).map(|i| [0.0125 * i as f64, 0.0]).collect(),
    ];
    for radius in [1.0, 2.0, 4.0, -1.0, -2.0, -4.0] {
        raw.push(
            (1..=H)
                .map(|i| {
                    let angle = 0.1 * i as f64 / radius;
                    [radius * angle.sin(), radius * (1.0 - angle.cos())]
                })
                .collect(),
        );
    }
    for amplitude in [0.3, -0.5] {
        raw.push(
            (1..=H)
                .map(|i| {
                    let x = 0.1 * i as f64;
                    [x, amplitude * (std::f64::consts::PI * x / 1.2).sin()]
                })
                .collect(),
        );
    }
    let mut corner: Vec<[f64; 2]> = (1..=8).map(|i| [0.1 * i as f64, 0.0]).collect();
    corner.extend((1..=H - 8).map(|i| [0.8, 0.1 * i as f64]));
    raw.push(corner);
    let mut reverse_then_forward: Vec<[f64; 2]> = (1..=6)
        .map(|i| [-0.1 * i as f64, 0.03 * i as f64])
        .collect();
    reverse_then_forward
        .extend((1..=H - 6).map(|i| [-0.6 + 0.1 * i as f64, 0.18 + 0.06 * i as f64]));
    raw.push(reverse_then_forward);
    raw.push(
        (1..=H)
            .map(|i| [-0.08 * i as f64, -0.02 * i as f64])
            .collect(),
    );
    let mut rng = ChaCha8Rng::seed_from_u64(0x5eed);
    for _ in 0..8 {
        let (mut heading, mut turn, mut p) = (0.0_f64, 0.0_f64, [0.0_f64, 0.0_f64]);
        let step = rng.random_range(0.05..0.15);
        raw.push(
            (0..H)
                .map(|_| {
                    turn = clamp(turn + rng.random_range(-0.15..0.15), -0.4, 0.4);
                    heading += turn;
                    p = [p[0] + step * heading.cos(), p[1] + step * heading.sin()];
                    p
                })
                .collect(),
        );
    }
    let config = ChunkConfig::default();
    raw.iter()
        .filter_map(|points| postprocess(points, &config).ok())
        .collect()
}

/// Solves per second of `solver` at (`horizon`, `dt`) over [`representative_chunks`] for about
/// `seconds` (at least one pass), each solve cold-started as [`track_chunk`] does. Used by
/// `xnavdp bench`; returns 0 if (`horizon`, `dt`) is not a valid configuration.
pub fn solves_per_second(solver: MpcSolver, horizon: usize, dt: f64, seconds: f64) -> f64 {
    let config = MpcConfig {
        solver,
        ..MpcConfig::for_control_step(dt, horizon)
    };
    let Ok(mut mpc) = Mpc::new(config) else {
        return 0.0;
    };
    let chunks = representative_chunks();
    let start = Instant::now();
    let mut solves = 0_u64;
    loop {
        for chunk in &chunks {
            if let Ok(solution) = track_chunk(&mut mpc, chunk) {
                black_box(solution.cost);
                solves += 1;
            }
        }
        let elapsed = start.elapsed().as_secs_f64();
        if elapsed >= seconds {
            return solves as f64 / elapsed;
        }
    }
}
