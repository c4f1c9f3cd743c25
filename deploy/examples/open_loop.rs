//! Open-loop fit of a policy checkpoint on the states of an imitation dataset (the expert
//! data or a DAgger shard): per state, 8 samples of the policy (as `xnavdp eval` draws them)
//! against the state's label, the oracle's chunk.
//!
//!   cargo run --release -p xnavdp-deploy --example open_loop -- \
//!       CHECKPOINT DATA.safetensors [states = 400] [seed = 7]
//!
//! Prints, averaged over the states: the label's reach (distance from the robot to its end
//! point, which is also the end-point error of a chunk that stays put), the end-point error
//! (FDE) of the samples on average,
//! of the best sample and of the one the filtering score picks, that pick's mean waypoint
//! error (ADE) and reach, and the angle between the pick's and the label's sixth waypoint
//! (about the first 0.6 m, what runs before the next decision); and how the filtering head
//! ranks each state's scored candidates against their labels (mean Spearman ρ): its fit on
//! the data, where `probe-critic` measures it on the policy's samples.

use std::path::Path;

use anyhow::{Context, Result, bail};
use candle_core::{Device, Tensor};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use xnavdp_deploy::eval::EVAL_CANDIDATES as SAMPLES;
use xnavdp_deploy::plan::plan;
use xnavdp_env::vec_env::wrap_angle;
use xnavdp_policy::dataset::{self, CHUNK_LEN};
use xnavdp_policy::diffusion::waypoints_to_network;
use xnavdp_policy::load::load_policy;
use xnavdp_policy::rank::spearman;

const BATCH: usize = 20;

fn dist(a: [f32; 2], b: [f32; 2]) -> f64 {
    f64::from(a[0] - b[0]).hypot(f64::from(a[1] - b[1]))
}

fn main() -> Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    if args.len() < 2 {
        bail!("usage: open_loop CHECKPOINT DATA.safetensors [states] [seed]");
    }
    let policy = load_policy(Path::new(&args[0]))?;
    let data = dataset::load(Path::new(&args[1]))?;
    let number = |i: usize, default: u64| -> Result<u64> {
        args.get(i).map_or(Ok(default), |s| {
            s.parse()
                .with_context(|| format!("argument {}: {s:?} is not a count", i + 1))
        })
    };
    let states = number(2, 400)? as usize;
    let mut rng = ChaCha8Rng::seed_from_u64(number(3, 7)?);
    if data.is_empty() {
        bail!("{} holds no samples", args[1]);
    }
    let c = policy.config();
    let (w, h) = (c.depth_width, c.depth_height);
    if (data.width as usize, data.height as usize) != (w, h) {
        bail!(
            "the dataset's depth is {}x{}, the policy's {w}x{h}",
            data.width,
            data.height
        );
    }
    let end = CHUNK_LEN - 1;
    let mut sums = [0.0f64; 7];
    let (mut rho_sum, mut rho_states) = (0.0, 0usize);
    let mut done = 0;
    while done < states {
        let index: Vec<usize> = (0..BATCH)
            .map(|_| rng.random_range(0..data.len()))
            .collect();
        let depth: Vec<f32> = index.iter().flat_map(|&i| data.depth_m(i)).collect();
        let goals: Vec<f32> = index.iter().flat_map(|&i| data.goals[i]).collect();
        let depth = Tensor::from_vec(depth, (BATCH, 1, h, w), &Device::Cpu)?;
        let goals = Tensor::from_vec(goals, (BATCH, 2), &Device::Cpu)?;
        let decision = plan(
            &policy,
            &depth,
            Some(&goals),
            &[0; BATCH],
            SAMPLES,
            done as u64,
            None,
        )?;
        let m = data.scored(index[0]).0.len();
        let scored: Vec<f32> = index
            .iter()
            .flat_map(|&i| data.scored(i).0.iter().flatten().flatten().copied())
            .collect();
        let scored = Tensor::from_vec(scored, (BATCH * m, CHUNK_LEN, 2), &Device::Cpu)?;
        let memory = policy.encode_observation(&depth, Some(&goals))?;
        let head: Vec<f32> = policy
            .score(
                &memory.repeat_interleave(m)?,
                &waypoints_to_network(&scored, c.action_scale)?,
            )?
            .to_vec1()?;
        for (b, &i) in index.iter().enumerate() {
            let labels: Vec<f64> = data.scored(i).1.iter().map(|&v| f64::from(v)).collect();
            let scores: Vec<f64> = head[b * m..(b + 1) * m]
                .iter()
                .map(|&v| f64::from(v))
                .collect();
            if let Some(rho) = spearman(&labels, &scores) {
                rho_sum += rho;
                rho_states += 1;
            }
            let label = &data.waypoints[i];
            let fde: Vec<f64> = decision.candidates[b]
                .iter()
                .map(|c| dist(c[end], label[end]))
                .collect();
            let pick = &decision.candidates[b][decision.best[b]];
            let heading = |p: [f32; 2]| f64::from(p[1]).atan2(f64::from(p[0]));
            let turn = wrap_angle(heading(pick[5]) - heading(label[5]));
            let values = [
                dist(label[end], [0.0; 2]),
                fde.iter().sum::<f64>() / SAMPLES as f64,
                fde.iter().copied().fold(f64::INFINITY, f64::min),
                fde[decision.best[b]],
                pick.iter()
                    .zip(label)
                    .map(|(p, l)| dist(*p, *l))
                    .sum::<f64>()
                    / CHUNK_LEN as f64,
                dist(pick[end], [0.0; 2]),
                turn.abs(),
            ];
            for (s, v) in sums.iter_mut().zip(values) {
                *s += v;
            }
        }
        done += BATCH;
    }
    let m = sums.map(|s| s / done as f64);
    println!(
        "{done} states of {}: label reach {:.3} m (the FDE of staying put); FDE (m): samples \
         {:.3}, best of {SAMPLES} {:.3}, filtering pick {:.3}; pick ADE {:.3} m, reach {:.3} m, \
         heading error at waypoint 6 {:.3} rad; filtering head against the labels of the \
         scored candidates: ρ {:.3} ({rho_states} states)",
        args[1],
        m[0],
        m[1],
        m[2],
        m[3],
        m[4],
        m[5],
        m[6],
        rho_sum / rho_states.max(1) as f64
    );
    Ok(())
}
