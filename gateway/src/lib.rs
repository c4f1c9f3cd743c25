//! A run's four services carried between hosts over Zenoh (docs/ARCHITECTURE.md, "Many
//! machines"). Within a host everything stays zero-copy iceoryx2: one gateway per host
//! copies records between the host's shared memory and the network, so the learner and the
//! actors are the same processes as in an all-local run.
//!
//! | key                          | carries                           | from → to            |
//! |------------------------------|-----------------------------------|----------------------|
//! | `xnavdp/{run}/transitions`   | `file_format` transitions          | actor hosts → learner |
//! | `xnavdp/{run}/heartbeat`     | `wire` heartbeats                  | actor hosts → learner |
//! | `xnavdp/{run}/weights`       | `wire` weight header + blob        | learner → actor hosts |
//! | `xnavdp/{run}/control`       | `wire` control records             | learner → actor hosts |
//! | `xnavdp/join` (query)        | the run an actor host joins        | learner → actor host  |
//!
//! Every record is decoded and validated on arrival as a record from shared memory would be
//! (magic, version, run id, ids, finite values, the weights' checksum); one that fails is
//! counted and dropped.

pub mod bench;
mod bridge;
mod error;
pub mod join;
mod session;

pub use bridge::{GatewayRun, GatewayStats, Side, run_gateway};
pub use error::GatewayError;
pub use join::{JoinServer, Joined, join_run};
