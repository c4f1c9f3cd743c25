use xnavdp_shm_protocol::services::IpcError;

/// Why a gateway or a join could not go on.
#[derive(Debug, thiserror::Error)]
pub enum GatewayError {
    #[error(transparent)]
    Ipc(#[from] IpcError),
    #[error("zenoh: cannot {what}: {source}")]
    Zenoh {
        what: String,
        #[source]
        source: Box<dyn std::error::Error + Send + Sync>,
    },
    #[error(
        "the endpoint {endpoint:?} is not a Zenoh endpoint (for example tcp/192.168.1.10:7447): {source}"
    )]
    Endpoint {
        endpoint: String,
        #[source]
        source: Box<dyn std::error::Error + Send + Sync>,
    },
    #[error(
        "no learner answered at {endpoint} within {seconds} s (is `xnavdp train --listen` running there, and the port open?)"
    )]
    NoLearner { endpoint: String, seconds: f64 },
    #[error("the learner at {endpoint} refused to let this host join: {reason}")]
    Refused { endpoint: String, reason: String },
    #[error("the learner's answer to a join is malformed: {0}")]
    BadAnswer(String),
}

/// Wraps a Zenoh error with the step that failed.
pub(crate) fn zenoh(
    what: impl Into<String>,
) -> impl FnOnce(Box<dyn std::error::Error + Send + Sync>) -> GatewayError {
    let what = what.into();
    move |source| GatewayError::Zenoh { what, source }
}
