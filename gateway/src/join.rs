//! How an actor host joins a run: it asks the learner's gateway (a Zenoh query on
//! [`JOIN_KEY`]) for `count` actors, and the answer is everything its actor processes read
//! from a run folder — the run id, the run's config and its starting checkpoint — plus the
//! actor ids the learner gives it. A host that asks again (its launcher restarted) gets the
//! same ids back, so its actors continue their shards.

use std::ops::Range;
use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};
use zenoh::Wait;
use zenoh::query::Query;

use crate::error::{GatewayError, zenoh};
use crate::session::{self, Link};

/// The key the learner's gateway answers joins on (not run-scoped: the host does not know
/// the run yet).
pub const JOIN_KEY: &str = "xnavdp/join";

#[derive(Serialize, Deserialize)]
struct Request {
    host: String,
    count: u32,
}

#[derive(Serialize, Deserialize)]
struct Answer {
    run_id: u64,
    config: String,
    first_actor: u32,
    count: u32,
}

/// What a host that joined a run needs to start its actors.
#[derive(Clone, Debug, PartialEq)]
pub struct Joined {
    pub run_id: u64,
    /// The run's `config.toml`.
    pub config: String,
    /// The ids of this host's actors.
    pub actors: Range<u32>,
    /// The run's starting checkpoint (safetensors bytes).
    pub checkpoint: Vec<u8>,
}

/// The learner side: the run to hand out and which remote ids went to which host.
pub struct JoinServer {
    run_id: u64,
    config: String,
    checkpoint: Vec<u8>,
    free: Range<u32>,
    hosts: Vec<(String, Range<u32>)>,
}

impl JoinServer {
    /// `remote`: the actor ids of the run that no local process runs.
    pub fn new(run_id: u64, config: String, checkpoint: Vec<u8>, remote: Range<u32>) -> JoinServer {
        JoinServer {
            run_id,
            config,
            checkpoint,
            free: remote,
            hosts: Vec::new(),
        }
    }

    /// The ids of `host`'s `count` actors: the ones it had if it joined before, else the
    /// next free ones.
    pub fn assign(&mut self, host: &str, count: u32) -> Result<Range<u32>, String> {
        if count == 0 {
            return Err("a host must ask for at least one actor".into());
        }
        if let Some((_, ids)) = self.hosts.iter().find(|(h, _)| h == host) {
            return if ids.len() == count as usize {
                Ok(ids.clone())
            } else {
                Err(format!(
                    "host {host:?} joined before with {} actors, not {count}",
                    ids.len()
                ))
            };
        }
        let left = self.free.end - self.free.start;
        if count > left {
            return Err(format!(
                "{count} actors asked, {left} of the run's remote actors left unassigned (start the learner with a larger --remote-actors)"
            ));
        }
        let ids = self.free.start..self.free.start + count;
        self.free.start += count;
        self.hosts.push((host.to_string(), ids.clone()));
        tracing::info!("host {host:?} joined with actors {ids:?}");
        Ok(ids)
    }

    /// Answers one join query; a malformed or refused one gets an error reply.
    pub(crate) fn answer(&mut self, query: &Query) -> Result<(), GatewayError> {
        let request = query
            .payload()
            .ok_or_else(|| "no request".to_string())
            .and_then(|p| {
                serde_json::from_slice::<Request>(&p.to_bytes()).map_err(|e| e.to_string())
            });
        let ids = request.and_then(|r| self.assign(&r.host, r.count));
        match ids {
            Ok(ids) => {
                let answer = Answer {
                    run_id: self.run_id,
                    config: self.config.clone(),
                    first_actor: ids.start,
                    count: ids.end - ids.start,
                };
                let json = serde_json::to_vec(&answer)
                    .map_err(|e| GatewayError::BadAnswer(e.to_string()))?;
                let mut bytes = Vec::with_capacity(4 + json.len() + self.checkpoint.len());
                bytes.extend((json.len() as u32).to_le_bytes());
                bytes.extend(json);
                bytes.extend_from_slice(&self.checkpoint);
                query
                    .reply(JOIN_KEY, bytes)
                    .wait()
                    .map_err(zenoh("answer a join"))
            }
            Err(reason) => {
                tracing::warn!("refused a join: {reason}");
                query
                    .reply_err(reason)
                    .wait()
                    .map_err(zenoh("refuse a join"))
            }
        }
    }
}

fn decode(bytes: &[u8]) -> Result<Joined, GatewayError> {
    let bad = |m: &str| GatewayError::BadAnswer(m.to_string());
    let len = bytes
        .get(..4)
        .map(|b| u32::from_le_bytes([b[0], b[1], b[2], b[3]]) as usize)
        .ok_or_else(|| bad("shorter than its length field"))?;
    let json = bytes
        .get(4..4 + len)
        .ok_or_else(|| bad("shorter than its length field says"))?;
    let a: Answer = serde_json::from_slice(json).map_err(|e| bad(&e.to_string()))?;
    let end = a
        .first_actor
        .checked_add(a.count)
        .ok_or_else(|| bad("actor ids out of range"))?;
    Ok(Joined {
        run_id: a.run_id,
        config: a.config,
        actors: a.first_actor..end,
        checkpoint: bytes[4 + len..].to_vec(),
    })
}

/// Joins the run whose learner listens at `endpoint` with `count` actors named after
/// `host`, trying until `timeout` (the learner may still be starting).
pub fn join_run(
    endpoint: &str,
    host: &str,
    count: u32,
    timeout: Duration,
) -> Result<Joined, GatewayError> {
    let session = session::open(&Link::Connect(endpoint.into()), timeout).map_err(|e| match e {
        GatewayError::Zenoh { .. } => GatewayError::NoLearner {
            endpoint: endpoint.into(),
            seconds: timeout.as_secs_f64(),
        },
        e => e,
    })?;
    let request = serde_json::to_vec(&Request {
        host: host.into(),
        count,
    })
    .map_err(|e| GatewayError::BadAnswer(e.to_string()))?;
    let deadline = Instant::now() + timeout;
    while Instant::now() < deadline {
        let replies = session
            .get(JOIN_KEY)
            .payload(request.clone())
            .timeout(Duration::from_secs(2))
            .wait()
            .map_err(zenoh("ask to join"))?;
        if let Ok(reply) = replies.recv() {
            return match reply.into_result() {
                Ok(sample) => decode(&sample.payload().to_bytes()),
                Err(e) => Err(GatewayError::Refused {
                    endpoint: endpoint.into(),
                    reason: String::from_utf8_lossy(&e.payload().to_bytes()).into_owned(),
                }),
            };
        }
        std::thread::sleep(Duration::from_millis(300));
    }
    Err(GatewayError::NoLearner {
        endpoint: endpoint.into(),
        seconds: timeout.as_secs_f64(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hosts_get_disjoint_ids_the_same_ids_again_and_a_clear_refusal_past_the_remote_range() {
        let mut s = JoinServer::new(1, String::new(), Vec::new(), 2..5);
        assert_eq!(s.assign("a", 2), Ok(2..4));
        assert_eq!(s.assign("b", 1), Ok(4..5));
        assert_eq!(s.assign("a", 2), Ok(2..4));
        assert!(
            s.assign("a", 1)
                .unwrap_err()
                .contains("joined before with 2")
        );
        assert!(
            s.assign("c", 1)
                .unwrap_err()
                .contains("0 of the run's remote actors left")
        );
        assert!(s.assign("d", 0).is_err());
    }

    #[test]
    fn an_answer_decodes_and_a_truncated_one_is_an_error() {
        let json = serde_json::to_vec(&Answer {
            run_id: 7,
            config: "actors = 3".into(),
            first_actor: 2,
            count: 1,
        })
        .unwrap();
        let mut bytes = (json.len() as u32).to_le_bytes().to_vec();
        bytes.extend(&json);
        bytes.extend(b"ckpt");
        let j = decode(&bytes).unwrap();
        assert_eq!(
            (j.run_id, j.actors, &j.checkpoint[..]),
            (7, 2..3, &b"ckpt"[..])
        );
        assert!(matches!(
            decode(&bytes[..3]),
            Err(GatewayError::BadAnswer(_))
        ));
        assert!(matches!(
            decode(&bytes[..10]),
            Err(GatewayError::BadAnswer(_))
        ));
    }
}
