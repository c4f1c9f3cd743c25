//! The gateway's figure (`xnavdp bench gateway`): transitions per second from a Zenoh
//! session over loopback TCP through the learner host's gateway into shared memory, and,
//! in the same run, iceoryx2 alone (a publisher and a subscriber in one process).

use std::time::{Duration, Instant};

use zenoh::Wait;
use zenoh::qos::CongestionControl;

use iceoryx2::port::update_connections::UpdateConnections;
use xnavdp_shm_protocol::services;
use xnavdp_shm_protocol::{
    CHUNK_LEN, COST_PATCH_CELLS, DEPTH_PIXELS, Expect, RecordHeader, RewardTerms, ServiceLimits,
    ServiceNames, Transition, WeightHeader, file_format,
};

use crate::error::{GatewayError, zenoh};
use crate::{GatewayRun, JoinServer, Side, run_gateway};

/// Both rates, transitions per second, and the weight broadcast's latency both ways.
pub struct Throughput {
    pub gateway: f64,
    pub iceoryx2: f64,
    /// Bytes of one transition on the wire.
    pub wire_bytes: usize,
    /// A blob of [`BLOB_BYTES`] from the learner's publish to a network subscriber's copy,
    /// median over the run (seconds), and the same blob from publish to an iceoryx2
    /// subscriber's copy.
    pub broadcast_gateway_s: f64,
    pub broadcast_iceoryx2_s: f64,
}

/// The broadcast blob's size in the quick preset from the shipped base (its ft decoder,
/// embodiment modules and online critics).
pub const BLOB_BYTES: usize = 894_672;

fn record(run_id: u64, sequence: u64) -> Transition {
    let mut header = RecordHeader::new(run_id, 0);
    header.sequence = sequence;
    Transition {
        header,
        goal: [1.0, 2.0],
        pose: [0.0; 3],
        depth: [1.5; DEPTH_PIXELS],
        chunk: [[0.1, 0.0]; CHUNK_LEN],
        reward: 0.0,
        terms: RewardTerms::default(),
        steps: 30,
        cost_to_go: [0.0; COST_PATCH_CELLS],
    }
}

pub fn throughput(seconds: f64) -> Result<Throughput, GatewayError> {
    let run_id = u64::from(std::process::id()) << 32 | 0x9a7e;
    let names = ServiceNames::new(run_id);
    let limits = ServiceLimits::for_fleet(1, 8, 75);
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .map_err(|e| GatewayError::Zenoh {
            what: "find a free port".into(),
            source: e.into(),
        })?
        .port();
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let node = services::node("xnavdp-bench-gateway")?;
    let transitions = services::transitions(&node, &names, &limits)?;
    let subscriber = transitions
        .subscriber_builder()
        .buffer_size(limits.transition_buffer)
        .create()
        .map_err(services::ipc("subscribe to the transitions"))?;
    let gateway = {
        let endpoint = endpoint.clone();
        std::thread::spawn(move || {
            run_gateway(GatewayRun {
                run_id,
                side: Side::Learner {
                    listen: endpoint,
                    join: JoinServer::new(run_id, String::new(), Vec::new(), 0..0),
                },
                expect: Expect {
                    run_id,
                    actors: 1,
                    envs: 1,
                },
                limits,
                max_seconds: Some(2.0 * seconds + 6.0),
            })
        })
    };
    let session = crate::session::open(
        &crate::session::Link::Connect(endpoint),
        Duration::from_secs(10),
    )?;
    let publisher = session
        .declare_publisher(names.transitions.clone())
        .congestion_control(CongestionControl::Block)
        .wait()
        .map_err(zenoh("publish transitions"))?;
    std::thread::sleep(Duration::from_millis(500));

    // The gateway path: one thread sends as fast as the link takes, this one receives.
    let wire_bytes = file_format::encode(&record(run_id, 0)).len();
    let sender = std::thread::spawn(move || {
        let start = Instant::now();
        let mut sent = 0u64;
        while start.elapsed().as_secs_f64() < seconds {
            if publisher
                .put(file_format::encode(&record(run_id, sent)))
                .wait()
                .is_err()
            {
                break;
            }
            sent += 1;
        }
        sent
    });
    let start = Instant::now();
    let mut received = 0u64;
    let mut last = start;
    while start.elapsed().as_secs_f64() < seconds + 2.0 {
        let mut any = false;
        while let Some(s) = subscriber
            .receive()
            .map_err(services::ipc("receive transitions"))?
        {
            std::hint::black_box(s.payload().header.sequence);
            received += 1;
            any = true;
        }
        if any {
            last = Instant::now();
        } else if sender.is_finished() && last.elapsed() > Duration::from_millis(500) {
            break;
        }
    }
    let gateway_rate = received as f64 / (last - start).as_secs_f64().max(1e-9);
    let _ = sender.join();

    // The broadcast: a blob published into shared memory until its copy leaves a network
    // subscriber, one at a time, then the same blob to a subscriber in shared memory.
    let blob: Vec<u8> = (0..BLOB_BYTES).map(|i| (i % 253) as u8).collect();
    let weight_service = services::weights(&node, &names, &limits)?;
    let weights = weight_service
        .publisher_builder()
        .initial_max_slice_len(BLOB_BYTES)
        .max_loaned_samples(1)
        .create()
        .map_err(services::ipc("publish weights"))?;
    let blobs_net = session
        .declare_subscriber(names.weights.clone())
        .wait()
        .map_err(zenoh("subscribe to the weights"))?;
    std::thread::sleep(Duration::from_millis(300));
    let publish = |version: u64| -> Result<(), GatewayError> {
        let mut sample = weights
            .loan_slice_uninit(BLOB_BYTES)
            .map_err(services::ipc("loan a weight blob"))?;
        *sample.user_header_mut() = WeightHeader::of_blob(run_id, version, version, &blob);
        sample
            .write_from_slice(&blob)
            .send()
            .map_err(services::ipc("publish weights"))?;
        Ok(())
    };
    let mut over_gateway = Vec::new();
    let until = Instant::now() + Duration::from_secs_f64(seconds.min(2.0));
    let mut version = 1;
    while Instant::now() < until {
        weights
            .update_connections()
            .map_err(services::ipc("connect the weight subscribers"))?;
        let t = Instant::now();
        publish(version)?;
        version += 1;
        let copy = blobs_net
            .recv_timeout(Duration::from_secs(2))
            .map_err(zenoh("receive weights"))?
            .map(|s| s.payload().to_bytes().into_owned());
        if copy.is_none() {
            break;
        }
        over_gateway.push(t.elapsed().as_secs_f64());
        std::hint::black_box(copy);
    }
    let _ = gateway.join();
    let local = weight_service
        .subscriber_builder()
        .create()
        .map_err(services::ipc("subscribe to the weights"))?;
    let mut over_iceoryx2 = Vec::new();
    for _ in 0..over_gateway.len().max(1) {
        weights
            .update_connections()
            .map_err(services::ipc("connect the weight subscribers"))?;
        let t = Instant::now();
        publish(version)?;
        version += 1;
        loop {
            if let Some(s) = local.receive().map_err(services::ipc("receive weights"))? {
                std::hint::black_box(s.payload().to_vec());
                break;
            }
        }
        over_iceoryx2.push(t.elapsed().as_secs_f64());
    }

    // iceoryx2 alone, the same record through the same service.
    let publisher = transitions
        .publisher_builder()
        .create()
        .map_err(services::ipc("publish transitions"))?;
    let start = Instant::now();
    let mut n = 0u64;
    while start.elapsed().as_secs_f64() < seconds {
        let sample = publisher
            .loan_uninit()
            .map_err(services::ipc("loan a transition"))?;
        sample
            .write_payload(record(run_id, n))
            .send()
            .map_err(services::ipc("send a transition"))?;
        while let Some(s) = subscriber
            .receive()
            .map_err(services::ipc("receive transitions"))?
        {
            std::hint::black_box(s.payload().header.sequence);
            n += 1;
        }
    }
    Ok(Throughput {
        gateway: gateway_rate,
        iceoryx2: n as f64 / start.elapsed().as_secs_f64(),
        wire_bytes,
        broadcast_gateway_s: median(&mut over_gateway),
        broadcast_iceoryx2_s: median(&mut over_iceoryx2),
    })
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    v.get(v.len() / 2).copied().unwrap_or(f64::NAN)
}
