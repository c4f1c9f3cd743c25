//! The gateway's loop: drain what this host's processes published into shared memory onto
//! the network, and publish what arrives from the network into shared memory, validating
//! everything it receives from either side.

use std::time::{Duration, Instant};

use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::prelude::*;
use iceoryx2::service::ipc::Service as Ipc;
use serde::Serialize;
use zenoh::Wait;
use zenoh::qos::CongestionControl;

use xnavdp_shm_protocol::services::{self, ipc};
use xnavdp_shm_protocol::{
    CONTROL_SHUTDOWN, Control, Expect, Heartbeat, MAGIC, PROTOCOL_VERSION, RecordError,
    ServiceLimits, ServiceNames, Transition, WeightHeader, file_format, validate_heartbeat,
    validate_transition, validate_weights, wire,
};

use crate::error::{GatewayError, zenoh};
use crate::join::{JOIN_KEY, JoinServer};
use crate::session::{self, Link};

/// Which host this gateway serves.
pub enum Side {
    /// The learner's host: listens at the endpoint and answers joins; carries the actor
    /// hosts' transitions and heartbeats in, the learner's weights and control out.
    Learner { listen: String, join: JoinServer },
    /// An actor host: connects to the learner's endpoint; carries the reverse.
    Actors { connect: String },
}

/// What a gateway process runs.
pub struct GatewayRun {
    pub run_id: u64,
    pub side: Side,
    /// The run's fleet (all its actors, local and remote) and its service limits, as the
    /// learner and the actors derive them.
    pub expect: Expect,
    pub limits: ServiceLimits,
    /// Stop after this long (tests); `None` runs until SIGINT or SIGTERM.
    pub max_seconds: Option<f64>,
}

/// Counters of one gateway's life.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct GatewayStats {
    /// Records carried from this host's shared memory onto the network.
    pub sent: Counts,
    /// Records carried from the network into this host's shared memory.
    pub received: Counts,
    /// Records dropped because they did not validate (corrupt, another run, out of range).
    pub rejected: u64,
    /// Payload bytes put on and taken off the network (Zenoh's framing not counted).
    pub bytes_sent: u64,
    pub bytes_received: u64,
    pub joins: u64,
    pub seconds: f64,
}

#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct Counts {
    pub transitions: u64,
    pub heartbeats: u64,
    pub weights: u64,
    pub controls: u64,
}

/// The longest a stopping gateway stays to carry the last records out.
const LINGER: Duration = Duration::from_secs(5);

type Sub<T, H = ()> = iceoryx2::port::subscriber::Subscriber<Ipc, T, H>;
type Pub<T, H = ()> = iceoryx2::port::publisher::Publisher<Ipc, T, H>;
type ZSub = zenoh::pubsub::Subscriber<zenoh::handlers::FifoChannelHandler<zenoh::sample::Sample>>;
type ZPub = zenoh::pubsub::Publisher<'static>;

/// Runs the gateway until it is asked to stop (or `max_seconds`).
pub fn run_gateway(run: GatewayRun) -> Result<GatewayStats, GatewayError> {
    let names = ServiceNames::new(run.run_id);
    let node = services::node("xnavdp-gateway")?;
    let l = &run.limits;
    let (link, join) = match run.side {
        Side::Learner { listen, join } => (Link::Listen(listen), Some(join)),
        Side::Actors { connect } => (Link::Connect(connect), None),
    };
    let session = session::open(&link, session::CONNECT_TIMEOUT)?;
    let publisher = |key: &str| -> Result<ZPub, GatewayError> {
        session
            .declare_publisher(key.to_string())
            .congestion_control(CongestionControl::Block)
            .wait()
            .map_err(zenoh(format!("publish on {key}")))
    };
    let subscriber = |key: &str| -> Result<ZSub, GatewayError> {
        session
            .declare_subscriber(key.to_string())
            .wait()
            .map_err(zenoh(format!("subscribe to {key}")))
    };
    let mut stats = GatewayStats::default();
    let started = Instant::now();
    let mut logged = Instant::now();
    let stop = |node: &Node<Ipc>| {
        services::stop_requested(node, Duration::from_millis(1))
            || run
                .max_seconds
                .is_some_and(|s| started.elapsed().as_secs_f64() >= s)
    };
    tracing::info!(
        "gateway of run {:016x}: {} {}",
        run.run_id,
        if join.is_some() {
            "listening at"
        } else {
            "connecting to"
        },
        link.endpoint()
    );

    if let Some(mut join) = join {
        // The learner's host.
        let weights_in: Sub<[u8], WeightHeader> = services::weights(&node, &names, l)?
            .subscriber_builder()
            .create()
            .map_err(ipc("subscribe to the weights"))?;
        let control_in: Sub<Control> = services::control(&node, &names, l)?
            .subscriber_builder()
            .create()
            .map_err(ipc("subscribe to the control"))?;
        let transitions_out: Pub<Transition> = services::transitions(&node, &names, l)?
            .publisher_builder()
            .create()
            .map_err(ipc("publish transitions"))?;
        let heartbeat_out: Pub<Heartbeat> = services::heartbeat(&node, &names, l)?
            .publisher_builder()
            .create()
            .map_err(ipc("publish heartbeats"))?;
        let weights_net = publisher(&names.weights)?;
        let control_net = publisher(&names.control)?;
        let transitions_net = subscriber(&names.transitions)?;
        let heartbeat_net = subscriber(&names.heartbeat)?;
        // The newest blob, for an actor host that joins (or reconnects) between broadcasts.
        let latest_q = session
            .declare_queryable(names.weights.clone())
            .wait()
            .map_err(zenoh("answer weight queries"))?;
        let join_q = session
            .declare_queryable(JOIN_KEY)
            .wait()
            .map_err(zenoh("answer joins"))?;
        let mut latest: Option<Vec<u8>> = None;
        // A Ctrl-C reaches the learner and this gateway at once: the gateway stays until it
        // has carried the learner's shutdown to the actor hosts (or a few seconds).
        let mut stopping: Option<Instant> = None;
        let mut shutdown_sent = false;
        loop {
            if stopping.is_none() && stop(&node) {
                stopping = Some(Instant::now());
            }
            if let Some(t) = stopping {
                if shutdown_sent || t.elapsed() > LINGER {
                    break;
                }
                std::thread::sleep(Duration::from_millis(1));
            }
            while let Some(s) = weights_in.receive().map_err(ipc("receive weights"))? {
                let h = *s.user_header();
                if validate_weights(&h, s.payload(), run.run_id, h.byte_len).is_err() {
                    stats.rejected += 1;
                    continue;
                }
                let bytes = wire::encode_weights(&h, s.payload());
                stats.bytes_sent += bytes.len() as u64;
                weights_net
                    .put(bytes.clone())
                    .wait()
                    .map_err(zenoh("send weights"))?;
                latest = Some(bytes);
                stats.sent.weights += 1;
            }
            while let Some(s) = control_in.receive().map_err(ipc("receive control"))? {
                if check_control(s.payload(), run.run_id).is_err() {
                    stats.rejected += 1;
                    continue;
                }
                stats.bytes_sent += wire::CONTROL_BYTES as u64;
                control_net
                    .put(wire::encode_control(s.payload()))
                    .wait()
                    .map_err(zenoh("send control"))?;
                shutdown_sent |= s.payload().kind == CONTROL_SHUTDOWN;
                stats.sent.controls += 1;
            }
            while let Some(bytes) = next(&transitions_net)? {
                stats.bytes_received += bytes.len() as u64;
                match file_format::decode(&bytes)
                    .and_then(|t| validate_transition(&t, &run.expect).map(|()| t))
                {
                    Ok(t) => {
                        let sample = transitions_out
                            .loan_uninit()
                            .map_err(ipc("loan a transition"))?;
                        sample
                            .write_payload(t)
                            .send()
                            .map_err(ipc("publish a transition"))?;
                        stats.received.transitions += 1;
                    }
                    Err(_) => stats.rejected += 1,
                }
            }
            while let Some(bytes) = next(&heartbeat_net)? {
                stats.bytes_received += bytes.len() as u64;
                match wire::decode_heartbeat(&bytes)
                    .and_then(|b| validate_heartbeat(&b, &run.expect).map(|()| b))
                {
                    Ok(b) => {
                        heartbeat_out
                            .send_copy(b)
                            .map_err(ipc("publish a heartbeat"))?;
                        stats.received.heartbeats += 1;
                    }
                    Err(_) => stats.rejected += 1,
                }
            }
            while let Ok(Some(q)) = latest_q.try_recv() {
                if let Some(bytes) = &latest {
                    q.reply(names.weights.clone(), bytes.clone())
                        .wait()
                        .map_err(zenoh("answer a weight query"))?;
                }
            }
            while let Ok(Some(q)) = join_q.try_recv() {
                join.answer(&q)?;
                stats.joins += 1;
            }
            log_now(&mut logged, &stats, started);
        }
    } else {
        // An actor host.
        let transitions_in: Sub<Transition> = services::transitions(&node, &names, l)?
            .subscriber_builder()
            .buffer_size(l.transition_buffer)
            .create()
            .map_err(ipc("subscribe to the transitions"))?;
        let heartbeat_in: Sub<Heartbeat> = services::heartbeat(&node, &names, l)?
            .subscriber_builder()
            .create()
            .map_err(ipc("subscribe to the heartbeats"))?;
        let weight_service = services::weights(&node, &names, l)?;
        let control_out: Pub<Control> = services::control(&node, &names, l)?
            .publisher_builder()
            .create()
            .map_err(ipc("publish control"))?;
        let transitions_net = publisher(&names.transitions)?;
        let heartbeat_net = publisher(&names.heartbeat)?;
        let weights_net = subscriber(&names.weights)?;
        let control_net = subscriber(&names.control)?;
        // Created at the first blob, whose size the publisher's slice is made for.
        let mut weights_out: Option<(Pub<[u8], WeightHeader>, usize)> = None;
        // The version republished last (the learner's first broadcast is version 0).
        let mut newest: Option<u64> = None;
        let mut pending = None;
        let mut asked: Option<Instant> = None;
        let mut connections = Instant::now();
        // Stopping with the host (its launcher gone, a Ctrl-C), the gateway drains what the
        // host's actors still send as they stop, until they have been quiet a moment.
        let mut stopping: Option<Instant> = None;
        let mut heard = Instant::now();
        loop {
            if stopping.is_none() && stop(&node) {
                stopping = Some(Instant::now());
                heard = Instant::now();
            }
            if let Some(t) = stopping {
                if heard.elapsed() > Duration::from_millis(500) || t.elapsed() > LINGER {
                    break;
                }
                std::thread::sleep(Duration::from_millis(1));
            }
            while let Some(s) = transitions_in
                .receive()
                .map_err(ipc("receive transitions"))?
            {
                heard = Instant::now();
                if validate_transition(s.payload(), &run.expect).is_err() {
                    stats.rejected += 1;
                    continue;
                }
                let bytes = file_format::encode(s.payload());
                stats.bytes_sent += bytes.len() as u64;
                transitions_net
                    .put(bytes)
                    .wait()
                    .map_err(zenoh("send a transition"))?;
                stats.sent.transitions += 1;
            }
            while let Some(s) = heartbeat_in.receive().map_err(ipc("receive heartbeats"))? {
                heard = Instant::now();
                if validate_heartbeat(s.payload(), &run.expect).is_err() {
                    stats.rejected += 1;
                    continue;
                }
                let bytes = wire::encode_heartbeat(s.payload());
                stats.bytes_sent += bytes.len() as u64;
                heartbeat_net
                    .put(bytes)
                    .wait()
                    .map_err(zenoh("send a heartbeat"))?;
                stats.sent.heartbeats += 1;
            }
            // Until a first blob arrives, ask the learner's host for its newest (this gateway
            // may have started after the last broadcast); the answer is read as it comes.
            let mut blobs: Vec<Vec<u8>> = Vec::new();
            if newest.is_none()
                && pending.is_none()
                && asked.is_none_or(|t| t.elapsed() > Duration::from_secs(1))
            {
                asked = Some(Instant::now());
                pending = Some(
                    session
                        .get(names.weights.clone())
                        .timeout(Duration::from_secs(2))
                        .wait()
                        .map_err(zenoh("ask for the newest weights"))?,
                );
            }
            if let Some(replies) = &pending {
                let finished = loop {
                    match replies.try_recv() {
                        Ok(Some(r)) => {
                            if let Ok(sample) = r.into_result() {
                                blobs.push(sample.payload().to_bytes().into_owned());
                            }
                        }
                        Ok(None) => break false,
                        Err(_) => break true,
                    }
                };
                if finished {
                    pending = None;
                }
            }
            while let Some(bytes) = next(&weights_net)? {
                blobs.push(bytes);
            }
            for bytes in blobs {
                stats.bytes_received += bytes.len() as u64;
                let Ok((h, payload)) = wire::decode_weights(&bytes) else {
                    stats.rejected += 1;
                    continue;
                };
                if validate_weights(&h, payload, run.run_id, h.byte_len).is_err() {
                    stats.rejected += 1;
                    continue;
                }
                if newest.is_some_and(|v| h.policy_version <= v) {
                    continue;
                }
                if weights_out
                    .as_ref()
                    .is_none_or(|(_, len)| *len != payload.len())
                {
                    let p = weight_service
                        .publisher_builder()
                        .initial_max_slice_len(payload.len())
                        .max_loaned_samples(1)
                        .create()
                        .map_err(ipc("publish weights"))?;
                    weights_out = Some((p, payload.len()));
                }
                if let Some((p, _)) = &weights_out {
                    let mut sample = p
                        .loan_slice_uninit(payload.len())
                        .map_err(ipc("loan a weight blob"))?;
                    *sample.user_header_mut() = h;
                    sample
                        .write_from_slice(payload)
                        .send()
                        .map_err(ipc("publish weights"))?;
                }
                newest = Some(h.policy_version);
                stats.received.weights += 1;
            }
            while let Some(bytes) = next(&control_net)? {
                stats.bytes_received += bytes.len() as u64;
                match wire::decode_control(&bytes)
                    .and_then(|c| check_control(&c, run.run_id).map(|()| c))
                {
                    Ok(c) => {
                        control_out.send_copy(c).map_err(ipc("publish control"))?;
                        stats.received.controls += 1;
                    }
                    Err(_) => stats.rejected += 1,
                }
            }
            // A late or restarted actor gets the newest blob and the last control word from
            // the publishers' history only once they update their connections.
            if connections.elapsed() >= Duration::from_millis(10) {
                if let Some((p, _)) = &weights_out {
                    p.update_connections()
                        .map_err(ipc("connect the weight subscribers"))?;
                }
                control_out
                    .update_connections()
                    .map_err(ipc("connect the control subscribers"))?;
                connections = Instant::now();
            }
            log_now(&mut logged, &stats, started);
        }
    }
    stats.seconds = started.elapsed().as_secs_f64();
    tracing::info!("gateway stopped: {}", summary(&stats));
    Ok(stats)
}

/// The next sample's bytes waiting on a network subscriber, if any.
fn next(sub: &ZSub) -> Result<Option<Vec<u8>>, GatewayError> {
    match sub.try_recv() {
        Ok(s) => Ok(s.map(|s| s.payload().to_bytes().into_owned())),
        Err(e) => Err(zenoh("receive from the network")(e)),
    }
}

fn check_control(c: &Control, run_id: u64) -> Result<(), RecordError> {
    if c.magic != MAGIC {
        return Err(RecordError::Magic(c.magic));
    }
    if c.version != PROTOCOL_VERSION {
        return Err(RecordError::Version { found: c.version });
    }
    if c.run_id != run_id {
        return Err(RecordError::ForeignRun {
            found: c.run_id,
            expected: run_id,
        });
    }
    Ok(())
}

fn summary(s: &GatewayStats) -> String {
    format!(
        "sent {} transitions, {} heartbeats, {} weight blobs, {} control records ({} B); received {}, {}, {}, {} ({} B); {} rejected",
        s.sent.transitions,
        s.sent.heartbeats,
        s.sent.weights,
        s.sent.controls,
        s.bytes_sent,
        s.received.transitions,
        s.received.heartbeats,
        s.received.weights,
        s.received.controls,
        s.bytes_received,
        s.rejected
    )
}

fn log_now(logged: &mut Instant, stats: &GatewayStats, started: Instant) {
    if logged.elapsed() >= Duration::from_secs(10) {
        *logged = Instant::now();
        tracing::info!(
            "gateway, {:.0} s: {}",
            started.elapsed().as_secs_f64(),
            summary(stats)
        );
    }
}
