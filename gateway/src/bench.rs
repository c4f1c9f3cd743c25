//! The gateway's figure (`xnavdp bench gateway`): transitions per second from a Zenoh
//! session over loopback TCP through the learner host's gateway into shared memory, and,
//! in the same run, iceoryx2 alone (a publisher and a subscriber in one process).

use std::time::{Duration, Instant};

use zenoh::Wait;
use zenoh::qos::CongestionControl;

use xnavdp_shm_protocol::services;
use xnavdp_shm_protocol::{
    CHUNK_LEN, COST_PATCH_CELLS, DEPTH_PIXELS, Expect, RecordHeader, RewardTerms, ServiceLimits,
    ServiceNames, Transition, file_format,
};

use crate::error::{GatewayError, zenoh};
use crate::{GatewayRun, JoinServer, Side, run_gateway};

/// Both rates, transitions per second.
pub struct Throughput {
    pub gateway: f64,
    pub iceoryx2: f64,
    /// Bytes of one transition on the wire.
    pub wire_bytes: usize,
}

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
                max_seconds: Some(seconds + 4.0),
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
    let _ = gateway.join();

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
    })
}
