//! The learner host's gateway with real iceoryx2 shared memory on one side and a real Zenoh
//! session over loopback TCP on the other: what arrives valid is published, what is corrupt
//! or from another run is counted and dropped, weights go out and are served to late hosts,
//! and a joining host gets its actor ids and the run.

use std::time::{Duration, Instant};

use iceoryx2::port::update_connections::UpdateConnections;
use zenoh::Wait;

use xnavdp_gateway::{GatewayRun, JoinServer, Side, join_run, run_gateway};
use xnavdp_shm_protocol::services;
use xnavdp_shm_protocol::{
    CHUNK_LEN, COST_PATCH_CELLS, DEPTH_PIXELS, Expect, RecordHeader, RewardTerms, ServiceLimits,
    ServiceNames, Transition, WeightHeader, file_format, validate_weights, wire,
};

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

fn transition(run_id: u64, actor_id: u32, sequence: u64) -> Transition {
    let mut header = RecordHeader::new(run_id, actor_id);
    header.sequence = sequence;
    Transition {
        header,
        goal: [1.0, 2.0],
        pose: [0.0, 0.0, 0.5],
        depth: [1.5; DEPTH_PIXELS],
        chunk: [[0.5, -0.25]; CHUNK_LEN],
        reward: -1.0,
        terms: RewardTerms::default(),
        steps: 10,
        cost_to_go: [0.0; COST_PATCH_CELLS],
    }
}

#[test]
fn the_learner_hosts_gateway_carries_valid_records_and_drops_the_rest() {
    // A run id of its own: its own service names.
    let run_id = 0x6a7e_0000_0000_0000 | u64::from(std::process::id());
    let expect = Expect {
        run_id,
        actors: 2,
        envs: 2,
    };
    let limits = ServiceLimits::for_fleet(2, 2, 4);
    let names = ServiceNames::new(run_id);
    let endpoint = format!("tcp/127.0.0.1:{}", free_port());

    // The learner's side of shared memory: a transition subscriber, a weight publisher.
    let node = services::node("gateway-test").unwrap();
    let transitions = services::transitions(&node, &names, &limits)
        .unwrap()
        .subscriber_builder()
        .create()
        .unwrap();
    let blob: Vec<u8> = (0..4096u32).map(|i| (i % 251) as u8).collect();
    let weights = services::weights(&node, &names, &limits)
        .unwrap()
        .publisher_builder()
        .initial_max_slice_len(blob.len())
        .max_loaned_samples(1)
        .create()
        .unwrap();

    let gateway = {
        let endpoint = endpoint.clone();
        std::thread::spawn(move || {
            run_gateway(GatewayRun {
                run_id,
                side: Side::Learner {
                    listen: endpoint,
                    join: JoinServer::new(run_id, "actors = 2".into(), b"ckpt".to_vec(), 1..2),
                },
                expect,
                limits,
                max_seconds: Some(6.0),
            })
        })
    };

    // A host joins: it gets the remote id and the run.
    let joined = join_run(&endpoint, "host-a", 1, Duration::from_secs(5)).unwrap();
    assert_eq!(joined.run_id, run_id);
    assert_eq!(joined.actors, 1..2);
    assert_eq!(joined.config, "actors = 2");
    assert_eq!(joined.checkpoint, b"ckpt");
    let refused = join_run(&endpoint, "host-b", 1, Duration::from_secs(5)).unwrap_err();
    assert!(refused.to_string().contains("left unassigned"), "{refused}");

    // An actor host's network side.
    let mut config = zenoh::Config::default();
    config.insert_json5("mode", "\"peer\"").unwrap();
    config
        .insert_json5("scouting/multicast/enabled", "false")
        .unwrap();
    config
        .insert_json5("connect/endpoints", &format!("[\"{endpoint}\"]"))
        .unwrap();
    let session = zenoh::open(config).wait().unwrap();
    let weights_net = session
        .declare_subscriber(names.weights.clone())
        .wait()
        .unwrap();
    std::thread::sleep(Duration::from_millis(500));

    let good = transition(run_id, 1, 7);
    let foreign = transition(run_id ^ 1, 1, 8);
    let out_of_range = transition(run_id, 5, 9);
    let mut bad_depth = transition(run_id, 1, 10);
    bad_depth.depth[3] = f32::NAN;
    for t in [&foreign, &good, &out_of_range, &bad_depth] {
        session
            .put(names.transitions.clone(), file_format::encode(t))
            .wait()
            .unwrap();
    }
    session
        .put(names.transitions.clone(), vec![1u8, 2, 3])
        .wait()
        .unwrap();

    // The learner publishes weights: they reach the network, checksum intact.
    let header = WeightHeader::of_blob(run_id, 3, 24, &blob);
    let mut sample = weights.loan_slice_uninit(blob.len()).unwrap();
    *sample.user_header_mut() = header;
    sample.write_from_slice(&blob).send().unwrap();

    let mut received = Vec::new();
    let mut blob_seen = None;
    let start = Instant::now();
    while start.elapsed() < Duration::from_secs(4) && (received.is_empty() || blob_seen.is_none()) {
        weights.update_connections().unwrap();
        while let Some(s) = transitions.receive().unwrap() {
            received.push(*s.payload());
        }
        if let Ok(Some(s)) = weights_net.try_recv() {
            blob_seen = Some(s.payload().to_bytes().into_owned());
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    assert_eq!(received.len(), 1, "only the valid record is published");
    assert_eq!(received[0].header.sequence, 7);
    assert_eq!(received[0].depth, good.depth);
    let bytes = blob_seen.expect("the weights reached the network");
    let (h, payload) = wire::decode_weights(&bytes).unwrap();
    assert_eq!(h, header);
    assert!(validate_weights(&h, payload, run_id, h.byte_len).is_ok());

    // A host that connects after the broadcast asks for the newest blob.
    let late = session.get(names.weights.clone()).wait().unwrap();
    let reply = late.recv().unwrap().into_result().unwrap();
    assert_eq!(reply.payload().to_bytes().into_owned(), bytes);

    let stats = gateway.join().unwrap().unwrap();
    assert_eq!(stats.received.transitions, 1);
    assert_eq!(stats.rejected, 4, "{stats:?}");
    assert_eq!(stats.sent.weights, 1);
    assert_eq!(stats.joins, 2);
}
