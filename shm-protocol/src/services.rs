//! Opening a run's four services with the same quality of service in every process (a
//! service only opens when the opener's settings fit the creator's).

use iceoryx2::node::Node;
use iceoryx2::prelude::{Config, FileName, NodeBuilder, NodeName, SemanticString, ServiceName};
use iceoryx2::service::ipc::Service as Ipc;
use iceoryx2::service::port_factory::publish_subscribe::PortFactory;

use crate::{Control, Heartbeat, ServiceLimits, ServiceNames, Transition, WeightHeader};

/// Sleeps `cycle` on `node`; true once SIGINT or SIGTERM asked the process to stop. Any
/// other signal that cuts the sleep short (SIGCONT after a Ctrl-Z or a debugger's stop,
/// SIGWINCH, …) is not a stop: iceoryx2 reports it as `Interrupt`, and the next call sees
/// a real termination request first.
pub fn stop_requested(node: &Node<Ipc>, cycle: std::time::Duration) -> bool {
    matches!(
        node.wait(cycle),
        Err(iceoryx2::node::NodeWaitFailure::TerminationRequest)
    )
}

/// An iceoryx2 failure, with what was being done and iceoryx2's own error as the source.
#[derive(Debug, thiserror::Error)]
#[error("iceoryx2: cannot {what}: {source}")]
pub struct IpcError {
    pub what: String,
    #[source]
    pub source: Box<dyn std::error::Error + Send + Sync>,
}

/// Wraps any iceoryx2 error with a description of the step.
pub fn ipc<E: std::error::Error + Send + Sync + 'static>(
    what: impl Into<String>,
) -> impl FnOnce(E) -> IpcError {
    let what = what.into();
    move |e| IpcError {
        what,
        source: Box::new(e),
    }
}

/// The environment variable that names this host's iceoryx2 namespace (a file-name prefix,
/// iceoryx2's own default `iox2_` when unset). Processes meet only within one namespace, so
/// two namespaces on one machine behave as two hosts (the gateway's tests; docs/ARCHITECTURE.md,
/// "Many machines").
pub const NAMESPACE_VAR: &str = "XNAVDP_IPC_NAMESPACE";

/// A node named `name` in this host's namespace ([`NAMESPACE_VAR`]).
pub fn node(name: &str) -> Result<Node<Ipc>, IpcError> {
    let node_name = NodeName::new(name).map_err(ipc(format!("name the node {name}")))?;
    let mut builder = NodeBuilder::new().name(&node_name);
    if let Ok(namespace) = std::env::var(NAMESPACE_VAR) {
        let mut config = Config::global_config().clone();
        config.global.prefix = FileName::new(namespace.as_bytes()).map_err(ipc(format!(
            "use {NAMESPACE_VAR}={namespace:?} as an iceoryx2 file-name prefix"
        )))?;
        builder = builder.config(&config);
    }
    builder
        .create::<Ipc>()
        .map_err(ipc(format!("create the node {name}")))
}

fn name(s: &str) -> Result<ServiceName, IpcError> {
    ServiceName::new(s).map_err(ipc(format!("use the service name {s}")))
}

pub type TransitionService = PortFactory<Ipc, Transition, ()>;
pub type WeightService = PortFactory<Ipc, [u8], WeightHeader>;
pub type ControlService = PortFactory<Ipc, Control, ()>;
pub type HeartbeatService = PortFactory<Ipc, Heartbeat, ()>;

/// Transitions: many actors publish, the learner subscribes; a full buffer overwrites the
/// oldest record, which the learner then counts as dropped from the sequence numbers.
pub fn transitions(
    node: &Node<Ipc>,
    names: &ServiceNames,
    l: &ServiceLimits,
) -> Result<TransitionService, IpcError> {
    node.service_builder(&name(&names.transitions)?)
        .publish_subscribe::<Transition>()
        .max_publishers(l.max_publishers)
        .max_subscribers(l.max_subscribers)
        .max_nodes(l.max_nodes)
        .subscriber_max_buffer_size(l.transition_buffer)
        .history_size(0)
        .enable_safe_overflow(true)
        .open_or_create()
        .map_err(ipc("open the transition service"))
}

/// Weights: latest-only (buffer and history of one), so a new or restarted actor gets the
/// newest blob at once.
pub fn weights(
    node: &Node<Ipc>,
    names: &ServiceNames,
    l: &ServiceLimits,
) -> Result<WeightService, IpcError> {
    node.service_builder(&name(&names.weights)?)
        .publish_subscribe::<[u8]>()
        .user_header::<WeightHeader>()
        .max_publishers(2)
        .max_subscribers(l.max_subscribers)
        .max_nodes(l.max_nodes)
        .subscriber_max_buffer_size(1)
        .history_size(1)
        .enable_safe_overflow(true)
        .open_or_create()
        .map_err(ipc("open the weight service"))
}

/// Control: the learner and the launcher tell the actors to stop; history keeps the last
/// word for actors that connect late.
pub fn control(
    node: &Node<Ipc>,
    names: &ServiceNames,
    l: &ServiceLimits,
) -> Result<ControlService, IpcError> {
    node.service_builder(&name(&names.control)?)
        .publish_subscribe::<Control>()
        .max_publishers(4)
        .max_subscribers(l.max_subscribers)
        .max_nodes(l.max_nodes)
        .subscriber_max_buffer_size(4)
        .history_size(1)
        .enable_safe_overflow(true)
        .open_or_create()
        .map_err(ipc("open the control service"))
}

/// Heartbeats: actors to the learner, newest wins.
pub fn heartbeat(
    node: &Node<Ipc>,
    names: &ServiceNames,
    l: &ServiceLimits,
) -> Result<HeartbeatService, IpcError> {
    node.service_builder(&name(&names.heartbeat)?)
        .publish_subscribe::<Heartbeat>()
        .max_publishers(l.max_publishers)
        .max_subscribers(l.max_subscribers)
        .max_nodes(l.max_nodes)
        .subscriber_max_buffer_size(64)
        .history_size(0)
        .enable_safe_overflow(true)
        .open_or_create()
        .map_err(ipc("open the heartbeat service"))
}
