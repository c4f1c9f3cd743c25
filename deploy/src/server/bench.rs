//! Benchmark: `/pointgoal_step` over loopback HTTP against the same decision in-process, one
//! closed-loop client, so the ratio is the server's overhead (decoding, remapping, JSON, HTTP);
//! and the virtual camera's image against the same decision.

use std::sync::Arc;
use std::time::{Duration, Instant};

use candle_core::{Device, Tensor};
use xnavdp_env::embodiment::Embodiment;
use xnavdp_policy::model::Policy;
use xnavdp_scenes::RobotId;

use super::client::{Frame, NavdpClient, step_parts};
use super::metrics::quantile;
use super::{Server, ServerConfig, ServerError, serve};
use crate::plan::plan;
use xnavdp_scenes::virtual_camera::{KEPT_FRAMES, VirtualCamera};

/// Requests per second and latency percentiles of one way of planning.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Rate {
    pub per_second: f64,
    pub p50_ms: f64,
    pub p99_ms: f64,
}

/// One closed-loop client: requests/s is the inverse of the mean latency.
fn rate(latencies: &[Duration]) -> Rate {
    let mut ms: Vec<f64> = latencies.iter().map(|d| d.as_secs_f64() * 1e3).collect();
    ms.sort_by(f64::total_cmp);
    let total_s: f64 = ms.iter().sum::<f64>() / 1e3;
    Rate {
        per_second: ms.len() as f64 / total_s,
        p50_ms: quantile(&ms, 0.5),
        p99_ms: quantile(&ms, 0.99),
    }
}

/// Times each call of `f` for about `seconds` (at least 5 calls), adding to `latencies`.
fn timed(
    seconds: f64,
    latencies: &mut Vec<Duration>,
    mut f: impl FnMut() -> Result<(), String>,
) -> Result<(), String> {
    let start = Instant::now();
    let mut calls = 0;
    while start.elapsed().as_secs_f64() < seconds || calls < 5 {
        let t = Instant::now();
        f()?;
        latencies.push(t.elapsed());
        calls += 1;
    }
    Ok(())
}

/// Slices in which the two ways take turns, so that drifts of a shared machine hit both.
const SLICES: usize = 6;

/// (HTTP, in-process) rates at batch `batch` with the policy's own 64x48 camera.
pub fn pointgoal_rates(policy: Policy, batch: usize, seconds: f64) -> Result<(Rate, Rate), String> {
    let config = ServerConfig {
        log_requests: false,
        ..ServerConfig::default()
    };
    let candidates = config.candidates;
    let server = Arc::new(Server::new(policy, config).map_err(|e| e.to_string())?);
    let policy = server.policy.clone();
    let k = Embodiment::builtin(RobotId::Dingo).intrinsics();
    let (w, h) = (k.width as usize, k.height as usize);
    let frames: Vec<Frame> = (0..batch)
        .map(|i| Frame {
            width: w,
            height: h,
            bgr: vec![100; w * h * 3],
            depth_m: (0..w * h)
                .map(|p| 0.5 + ((p + i) % 40) as f32 * 0.1)
                .collect(),
        })
        .collect();
    let goals: Vec<[f64; 2]> = (0..batch).map(|i| [3.0, i as f64 - 1.0]).collect();

    // In-process: the same decision on the same tensors.
    let dev = Device::Cpu;
    let depth: Vec<f32> = frames.iter().flat_map(|f| f.depth_m.clone()).collect();
    let depth = Tensor::from_vec(depth, (batch, 1, h, w), &dev).map_err(|e| e.to_string())?;
    let g: Vec<f32> = goals
        .iter()
        .flat_map(|g| [g[0] as f32, g[1] as f32])
        .collect();
    let g = Tensor::from_vec(g, (batch, 2), &dev).map_err(|e| e.to_string())?;
    let ids = vec![0; batch];
    let mut seed = 0;
    let mut direct = move || {
        seed += 1;
        plan(&policy, &depth, Some(&g), &ids, candidates, seed, None)
            .map(|_| ())
            .map_err(|e| e.to_string())
    };

    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .enable_all()
        .build()
        .map_err(|e| e.to_string())?;
    let listener = runtime
        .block_on(tokio::net::TcpListener::bind("127.0.0.1:0"))
        .map_err(|e| e.to_string())?;
    let addr = listener.local_addr().map_err(|e| e.to_string())?;
    let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
    let serving = runtime.spawn(serve(listener, server, async {
        let _ = stopped.await;
    }));
    let client = NavdpClient::new(addr);
    let intrinsic = [[k.fx, 0.0, k.cx], [0.0, k.fy, k.cy], [0.0, 0.0, 1.0]];
    let parts = step_parts(&frames, Some(&goals), None).map_err(|e| e.to_string())?;
    let step = || {
        let r = client
            .post_multipart("/pointgoal_step", &parts)
            .map_err(|e| e.to_string())?;
        if r.status == 200 {
            Ok(())
        } else {
            Err(format!("step: {:?}", r.body))
        }
    };
    // Off the main thread, as the server's inference and the evaluator's are: on the main
    // thread the in-process baseline measured 20–60 % slower than the same decision behind
    // HTTP (cause not pinned down), which would flatter the server.
    let measure = || {
        let reset = client.reset(intrinsic, batch).map_err(|e| e.to_string())?;
        if reset.status != 200 {
            return Err(format!("reset: {:?}", reset.body));
        }
        direct()?;
        step()?;
        let (mut over_http, mut in_process) = (Vec::new(), Vec::new());
        let slice = seconds / SLICES as f64;
        for _ in 0..SLICES {
            timed(slice, &mut in_process, &mut direct)?;
            timed(slice, &mut over_http, step)?;
        }
        Ok((rate(&over_http), rate(&in_process)))
    };
    let measured = std::thread::scope(|scope| {
        scope
            .spawn(measure)
            .join()
            .unwrap_or_else(|_| Err("the measuring thread panicked".into()))
    });
    let _ = stop.send(());
    let served: Result<Result<(), ServerError>, _> = runtime.block_on(serving);
    served
        .map_err(|e| e.to_string())?
        .map_err(|e| e.to_string())?;
    measured
}

/// The server figures for `checkpoint`: `/pointgoal_step` requests/s and p50 / p99 latency
/// at batch 1 and 8 over loopback HTTP, each against the same decision in-process.
pub fn figures(
    checkpoint: &std::path::Path,
    seconds: f64,
) -> Result<Vec<xnavdp_scenes::bench::Figure>, String> {
    use xnavdp_scenes::bench::Figure;
    let mut figures = Vec::new();
    for batch in [1, 8] {
        let policy = xnavdp_policy::load::load_policy(checkpoint).map_err(|e| e.to_string())?;
        let (http, direct) = pointgoal_rates(policy, batch, seconds)?;
        let what = format!("/pointgoal_step, batch {batch}, 8 candidates");
        let direct_name = "the same decision in-process";
        for (stat, unit, h, d) in [
            (
                "requests/s",
                "requests/s",
                http.per_second,
                direct.per_second,
            ),
            ("p50 latency", "ms", http.p50_ms, direct.p50_ms),
            ("p99 latency", "ms", http.p99_ms, direct.p99_ms),
        ] {
            figures.push(Figure::new(
                &format!("{what}: {stat}"),
                h,
                unit,
                direct_name,
                d,
            ));
        }
    }
    // The virtual camera's share of a decision: one env's image from ten kept images.
    let dingo = Embodiment::builtin(RobotId::Dingo);
    let k = dingo.intrinsics();
    let image: Vec<f32> = (0..k.pixel_count())
        .map(|p| 0.5 + (p % 40) as f32 * 0.1)
        .collect();
    let mut camera = VirtualCamera::new(0.0);
    let mut x = 0.0;
    let mut view = || {
        x += 0.05;
        camera
            .observe(&image, k, &dingo.body, [x, 0.0], 0.0)
            .map(|_| ())
            .map_err(|e| e.to_string())
    };
    for _ in 0..KEPT_FRAMES {
        view()?;
    }
    let mut latencies = Vec::new();
    timed(seconds, &mut latencies, view)?;
    let policy = xnavdp_policy::load::load_policy(checkpoint).map_err(|e| e.to_string())?;
    let (_, direct) = pointgoal_rates(policy, 1, seconds)?;
    figures.push(Figure::new(
        &format!("virtual camera, one 64x48 image from {KEPT_FRAMES} kept: p50 latency"),
        rate(&latencies).p50_ms,
        "ms",
        "the batch-1 decision in-process",
        direct.p50_ms,
    ));
    Ok(figures)
}
