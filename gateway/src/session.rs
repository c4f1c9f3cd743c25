//! Opening the Zenoh session of a gateway or a join: a peer that listens on (the learner's
//! host) or connects to (an actor host) one endpoint, with multicast scouting off so that
//! hosts meet only where the user points them.

use std::time::Duration;

use zenoh::{Session, Wait};

use crate::error::{GatewayError, zenoh};

/// Which end of the link this process is.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Link {
    /// The learner's host: accepts actor hosts at this endpoint.
    Listen(String),
    /// An actor host: reaches the learner's host at this endpoint (and reconnects to it
    /// when the link drops).
    Connect(String),
}

impl Link {
    pub fn endpoint(&self) -> &str {
        match self {
            Link::Listen(e) | Link::Connect(e) => e,
        }
    }
}

/// An actor host's gateway waits this long for the learner's host before it fails (and its
/// launcher restarts it).
pub const CONNECT_TIMEOUT: Duration = Duration::from_secs(60);

/// The session of `link`; a connecting one fails if the endpoint does not answer within
/// `connect_timeout`, and once connected, reconnects by itself when the link drops.
pub fn open(link: &Link, connect_timeout: Duration) -> Result<Session, GatewayError> {
    let mut config = zenoh::Config::default();
    let endpoint = link.endpoint();
    let endpoints = serde_json::to_string(&[endpoint]).map_err(|e| GatewayError::Endpoint {
        endpoint: endpoint.into(),
        source: e.into(),
    })?;
    let key = match link {
        Link::Listen(_) => "listen/endpoints",
        Link::Connect(_) => "connect/endpoints",
    };
    let timeout = connect_timeout.as_millis().to_string();
    for (k, v) in [
        ("mode", "\"peer\""),
        ("scouting/multicast/enabled", "false"),
        ("connect/timeout_ms", timeout.as_str()),
        ("connect/exit_on_failure", "true"),
        (key, endpoints.as_str()),
    ] {
        config
            .insert_json5(k, v)
            .map_err(|source| GatewayError::Endpoint {
                endpoint: endpoint.into(),
                source,
            })?;
    }
    zenoh::open(config)
        .wait()
        .map_err(zenoh(format!("open a session on {endpoint}")))
}
