//! Learner figures for `xnavdp bench`.

use std::time::Instant;

use candle_core::{Device, Var};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use xnavdp_policy::config::{PolicyConfig, PolicyError};
use xnavdp_policy::critic::TwinCritic;
use xnavdp_policy::dataset::{CHUNK_LEN, Dataset, SCORE_CANDIDATES};
use xnavdp_policy::model::Policy;
use xnavdp_policy::{flops, weights};
use xnavdp_scenes::bench::Figure;

use crate::pretrain::{PretrainConfig, PretrainError, pretrain};

/// Pretraining steps on the default model and random data, ready to be timed.
struct TrainingBench {
    policy: Policy,
    data: Dataset,
    train: PretrainConfig,
}

impl TrainingBench {
    /// Batches of `batch` samples, after a few untimed steps.
    fn new(batch: usize) -> Result<TrainingBench, PretrainError> {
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
            steps: 1,
            batch,
            ..PretrainConfig::default()
        };
        let bench = TrainingBench {
            policy,
            data,
            train,
        };
        bench.samples_per_second(0.0)?;
        Ok(bench)
    }

    /// Pretraining samples per second over steps taking at least `seconds`.
    fn samples_per_second(&self, seconds: f64) -> Result<f64, PretrainError> {
        let start = Instant::now();
        let mut samples = 0usize;
        while start.elapsed().as_secs_f64() < seconds || samples == 0 {
            pretrain(&self.policy, &self.data, &self.train, |_, _| {
                samples += self.train.batch
            })?;
        }
        Ok(samples as f64 / start.elapsed().as_secs_f64())
    }
}

/// Transport figures of `xnavdp bench ipc`: transitions through iceoryx2, a memcpy and a
/// Unix socket, and one weight blob through the learner's broadcast and a memcpy, all in
/// one run.
#[derive(Clone, Debug, serde::Serialize)]
pub struct IpcRates {
    pub record_bytes: usize,
    pub iceoryx2_transitions_per_s: f64,
    pub memcpy_transitions_per_s: f64,
    pub unix_socket_transitions_per_s: f64,
    pub weight_bytes: usize,
    pub iceoryx2_weight_broadcast_s: f64,
    pub memcpy_weight_s: f64,
}

/// Measures [`IpcRates`] with `n` transitions (publisher and subscriber in two threads of
/// this process: the same shared-memory path two processes take) and the blob of `vars`.
pub fn ipc_rates(n: usize, vars: &[Var]) -> Result<IpcRates, String> {
    let weight_bytes = weights::byte_len(vars);
    use iceoryx2::prelude::*;
    use std::io::{Read, Write};
    use xnavdp_shm_protocol::{
        DEPTH_PIXELS, RecordHeader, RewardTerms, ServiceLimits, ServiceNames, Transition, services,
    };
    let e = |e: &dyn std::fmt::Debug| format!("{e:?}");
    let record = Transition {
        header: RecordHeader::new(0, 0),
        goal: [1.0, 2.0],
        pose: [0.0; 3],
        depth: [1.5; DEPTH_PIXELS],
        chunk: [[0.1, 0.0]; CHUNK_LEN],
        reward: 0.0,
        terms: RewardTerms::default(),
        steps: 30,
        cost_to_go: [0.0; xnavdp_shm_protocol::COST_PATCH_CELLS],
    };
    let bytes = std::mem::size_of::<Transition>();
    let run_id = u64::from(std::process::id()) << 32 | 0xbe_c4;
    let names = ServiceNames::new(run_id);
    let limits = ServiceLimits::for_fleet(1, 8, 75);
    let node = NodeBuilder::new()
        .create::<ipc::Service>()
        .map_err(|x| e(&x))?;

    // iceoryx2: loan, write in place, send; the subscriber reads a field of each.
    let service = services::transitions(&node, &names, &limits).map_err(|x| e(&x))?;
    let publisher = service.publisher_builder().create().map_err(|x| e(&x))?;
    let subscriber = service
        .subscriber_builder()
        .buffer_size(limits.transition_buffer)
        .create()
        .map_err(|x| e(&x))?;
    let start = Instant::now();
    let mut received = 0usize;
    let mut sent = 0usize;
    while received < n {
        if sent < n && sent - received < limits.transition_buffer {
            let sample = publisher.loan_uninit().map_err(|x| e(&x))?;
            let mut sample = sample.write_payload(record);
            sample.payload_mut().header.sequence = sent as u64;
            sample.send().map_err(|x| e(&x))?;
            sent += 1;
        }
        while let Some(s) = subscriber.receive().map_err(|x| e(&x))? {
            received += usize::from(s.payload().header.sequence < n as u64);
        }
    }
    let ice = n as f64 / start.elapsed().as_secs_f64();

    // memcpy into a ring of records.
    let mut ring = vec![record; 256];
    let start = Instant::now();
    for i in 0..n {
        ring[i % 256] = std::hint::black_box(record);
    }
    std::hint::black_box(&ring);
    let memcpy = n as f64 / start.elapsed().as_secs_f64();

    // A Unix socket: the same bytes written by one thread, read by another.
    let (mut a, mut b) = std::os::unix::net::UnixStream::pair().map_err(|x| e(&x))?;
    let payload: Vec<u8> = xnavdp_shm_protocol::file_format::encode(&record);
    let start = Instant::now();
    let reader = std::thread::spawn(move || {
        let mut buf = vec![0u8; payload.len()];
        for _ in 0..n {
            if b.read_exact(&mut buf).is_err() {
                return false;
            }
        }
        true
    });
    let out = xnavdp_shm_protocol::file_format::encode(&record);
    for _ in 0..n {
        a.write_all(&out).map_err(|x| e(&x))?;
    }
    if !reader
        .join()
        .map_err(|_| "socket reader panicked".to_string())?
    {
        return Err("socket reader failed".into());
    }
    let socket = n as f64 / start.elapsed().as_secs_f64();

    // The weight blob through the learner's broadcast (written from the variables, its
    // checksum, the latest-only service), against a memcpy of the same bytes.
    let weights = services::weights(&node, &names, &limits).map_err(|x| e(&x))?;
    let wpub = weights
        .publisher_builder()
        .initial_max_slice_len(weight_bytes)
        .create()
        .map_err(|x| e(&x))?;
    let wsub = weights.subscriber_builder().create().map_err(|x| e(&x))?;
    // One broadcast and one memcpy in turn, the fastest of each kept: a shared host's
    // drift would otherwise land in the ratio.
    let blob = vec![7u8; weight_bytes];
    let mut copy = vec![0u8; weight_bytes];
    let (mut broadcast, mut memcpy_weight) = (f64::INFINITY, f64::INFINITY);
    for rep in 0..200 {
        let start = Instant::now();
        crate::process::broadcast(&wpub, vars, run_id, rep, (0, 0)).map_err(|x| e(&x))?;
        loop {
            if let Some(s) = wsub.receive().map_err(|x| e(&x))? {
                std::hint::black_box(s.payload()[weight_bytes / 2]);
                break;
            }
        }
        broadcast = broadcast.min(start.elapsed().as_secs_f64());
        let start = Instant::now();
        copy.copy_from_slice(std::hint::black_box(&blob));
        std::hint::black_box(&copy);
        memcpy_weight = memcpy_weight.min(start.elapsed().as_secs_f64());
    }
    Ok(IpcRates {
        record_bytes: bytes,
        iceoryx2_transitions_per_s: ice,
        memcpy_transitions_per_s: memcpy,
        unix_socket_transitions_per_s: socket,
        weight_bytes,
        iceoryx2_weight_broadcast_s: broadcast,
        memcpy_weight_s: memcpy_weight,
    })
}

/// Length of one slice of the interleaved network figures.
const SLICE_S: f64 = 0.25;

/// The network figures on the calling thread's pool: sampling decisions/s and FLOP/s,
/// pretraining samples/s and FLOP/s, each against its baseline. The four rates are taken in
/// turn in slices of [`SLICE_S`] for about `seconds` each, and each keeps its best slice:
/// on a shared host the speed drifts by up to 2× within a minute (docs/BENCHMARKS.md), and
/// a ratio means something only if both of its figures saw the same machine.
pub fn network_figures(seconds: f64) -> Result<Vec<Figure>, PretrainError> {
    let config = PolicyConfig::default();
    let training = TrainingBench::new(32)?;
    let (mut single, mut batch8, mut samples, mut matmul) = (0f64, 0f64, 0f64, 0f64);
    for _ in 0..((seconds / SLICE_S).round() as usize).max(3) {
        let rates = xnavdp_policy::bench::decision_rates(SLICE_S)?;
        single = single.max(rates.single);
        batch8 = batch8.max(rates.batch8);
        samples = samples.max(training.samples_per_second(SLICE_S)?);
        matmul = matmul.max(xnavdp_policy::bench::matmul_flops_per_second(512, SLICE_S)?);
    }
    let batch8_flops = batch8 * flops::decision(&config, 16);
    let training_flops = samples * flops::pretrain_sample(&config, SCORE_CANDIDATES);
    Ok(vec![
        Figure::new(
            "policy decisions/s per core, 16 candidates x 10 denoising steps, batch of 8 states",
            batch8,
            "decisions/s",
            "one state per call",
            single,
        ),
        Figure::new(
            "policy sampling FLOP/s per core (batch of 8 states)",
            batch8_flops,
            "FLOP/s",
            "512x512 f32 matmul",
            matmul,
        ),
        Figure::new(
            "pretraining samples/s per core (batch 32, both branches + filtering score)",
            samples,
            "samples/s",
            "sampling decisions/s, batch of 8",
            batch8,
        ),
        Figure::new(
            "pretraining FLOP/s per core (forward + backward)",
            training_flops,
            "FLOP/s",
            "512x512 f32 matmul",
            matmul,
        ),
    ])
}

/// The transport figures for about `seconds`: transitions through iceoryx2 against a memcpy
/// and a Unix socket, and the broadcast of the default model's real weight blob.
pub fn ipc_figures(seconds: f64) -> Result<Vec<Figure>, String> {
    let config = PolicyConfig::default();
    let vars = || -> Result<Vec<Var>, PolicyError> {
        let policy = Policy::new(config.clone(), &Device::Cpu)?;
        let critic = TwinCritic::new(&config, 0, &Device::Cpu)?;
        weights::broadcast_vars(&policy, &critic)
    };
    let vars = vars().map_err(|e| e.to_string())?;
    let n = (20_000.0 * seconds) as usize;
    let r = ipc_rates(n.max(1000), &vars)?;
    let gb = |rate: f64| rate * r.record_bytes as f64 / 1e9;
    Ok(vec![
        Figure::new(
            &format!(
                "transitions/s through iceoryx2 ({} B records, loan + write in place)",
                r.record_bytes
            ),
            r.iceoryx2_transitions_per_s,
            "transitions/s",
            "memcpy of the same record",
            r.memcpy_transitions_per_s,
        ),
        Figure::new(
            "transitions/s through iceoryx2",
            r.iceoryx2_transitions_per_s,
            "transitions/s",
            "a Unix socket copy between two threads",
            r.unix_socket_transitions_per_s,
        ),
        Figure::new(
            "GB/s through iceoryx2",
            gb(r.iceoryx2_transitions_per_s),
            "GB/s",
            "Unix socket GB/s",
            gb(r.unix_socket_transitions_per_s),
        ),
        Figure::new(
            &format!("weight broadcast, {} B blob, ms", r.weight_bytes),
            r.iceoryx2_weight_broadcast_s * 1e3,
            "ms",
            "memcpy of the blob, ms",
            r.memcpy_weight_s * 1e3,
        ),
    ])
}
