//! The launcher of an actor host (docs/ARCHITECTURE.md, "Many machines"): joins the run whose
//! learner listens at an endpoint, mirrors what its actors read from the run folder, and
//! starts the host's gateway and actors, restarting any that die, until the learner stops
//! them or Ctrl-C.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};
use xnavdp_gateway::{Joined, join_run};
use xnavdp_scenes::files::{FileError, write_file};
use xnavdp_shm_protocol::services;

use crate::config::TrainConfig;
use crate::error::FleetError;
use crate::folder::{start_checkpoint, write_config, write_run_id};
use crate::supervisor::{Restarting, clean_stale};

/// What `xnavdp actors` runs.
pub struct ActorHost<'a> {
    /// The learner's endpoint (`train --listen`), e.g. `tcp/192.168.1.10:7447`.
    pub connect: &'a str,
    /// Actor processes on this host.
    pub count: u32,
    /// This host's mirror of the run folder.
    pub dir: &'a Path,
    /// The name the learner knows this host by: the same name gets the same actor ids back.
    pub host: &'a str,
    /// How long to wait for the learner to answer.
    pub join_timeout: Duration,
}

/// This host's part of a run, kept in its folder so that a restarted launcher continues
/// with new incarnations instead of repeating sequence numbers.
#[derive(Serialize, Deserialize)]
struct HostFile {
    run_id: u64,
    first_actor: u32,
    count: u32,
    /// The next incarnation of every actor of this host.
    next_incarnation: u64,
}

/// Writes what the actor processes read: `config.toml` (pointing at the local copy of the
/// starting checkpoint), that checkpoint, `run.json`.
fn mirror(dir: &Path, joined: &Joined) -> Result<TrainConfig, FleetError> {
    let mut config: TrainConfig =
        toml::from_str(&joined.config).map_err(FleetError::JoinedConfig)?;
    config.pretrained = dir.join("pretrained.safetensors");
    let start = start_checkpoint(dir, &config);
    std::fs::create_dir_all(dir.join("logs")).map_err(FileError::on("create", dir))?;
    std::fs::write(&start, &joined.checkpoint).map_err(FileError::on("write", &start))?;
    write_config(dir, &config)?;
    write_run_id(dir, joined.run_id)?;
    Ok(config)
}

/// A gateway of this host's earlier launch may still be draining its stopping actors (at
/// most 5 s): two gateways on one host would carry every record twice, so a new launch
/// waits for it to exit (its pid in `gateway.pid`; a pid that was reused by then only costs
/// the wait).
fn wait_for_earlier_gateway(dir: &Path) {
    let Some(pid) = std::fs::read_to_string(dir.join("gateway.pid"))
        .ok()
        .and_then(|t| t.trim().parse::<libc::pid_t>().ok())
        .filter(|&p| p > 0)
    else {
        return;
    };
    // SAFETY: kill(2) with signal 0 only checks that the process exists.
    let alive = || unsafe { libc::kill(pid, 0) } == 0;
    let deadline = Instant::now() + Duration::from_secs(6);
    if alive() {
        tracing::info!("waiting for this host's earlier gateway (pid {pid}) to finish…");
    }
    while alive() && Instant::now() < deadline {
        std::thread::sleep(Duration::from_millis(50));
    }
}

fn host_file(dir: &Path) -> PathBuf {
    dir.join("host.json")
}

/// Runs this host's share of the fleet; returns how many actors it ran.
pub fn run_actor_host(host: &ActorHost, exe: &Path) -> Result<u32, FleetError> {
    tracing::info!(
        "joining the run at {} with {} actors as {:?}…",
        host.connect,
        host.count,
        host.host
    );
    let joined = join_run(host.connect, host.host, host.count, host.join_timeout)?;
    let config = mirror(host.dir, &joined)?;
    // A launcher restarted in the same folder for the same run continues its incarnations.
    let path = host_file(host.dir);
    let earlier: Option<HostFile> = std::fs::read_to_string(&path)
        .ok()
        .and_then(|t| serde_json::from_str(&t).ok())
        .filter(|h: &HostFile| h.run_id == joined.run_id);
    let incarnation = earlier.map_or(0, |h| h.next_incarnation);
    let ids = joined.actors.clone();
    let record = HostFile {
        run_id: joined.run_id,
        first_actor: ids.start,
        count: ids.end - ids.start,
        // Every actor may restart up to `max_restarts` times in this launch.
        next_incarnation: incarnation + u64::from(config.max_restarts) + 1,
    };
    let text =
        serde_json::to_string(&record).map_err(|e| FleetError::Encode("host file", e.into()))?;
    write_file(&path, &text)?;
    tracing::info!(
        "run {:016x}: actors {:?} of {} on this host, folder {}",
        joined.run_id,
        ids,
        config.actors,
        host.dir.display()
    );

    let node = services::node("xnavdp-actors")?;
    clean_stale(&node);
    wait_for_earlier_gateway(host.dir);
    let mut gateway = Restarting::gateway(exe, host.dir, Some(host.connect))?;
    let mut actors: Vec<(u32, Restarting)> = ids
        .clone()
        .map(|i| {
            Restarting::actor(exe, host.dir, i, incarnation, config.actor.threads).map(|r| (i, r))
        })
        .collect::<Result<_, _>>()?;
    let mut interrupted = false;
    while !actors.iter().all(|(_, a)| a.done()) {
        if services::stop_requested(&node, Duration::from_millis(200)) && !interrupted {
            interrupted = true;
            tracing::info!("stopping this host's actors…");
            actors.iter().for_each(|(_, a)| a.stop());
        }
        let restarted = |what: &str, n: u32, status: std::process::ExitStatus| {
            clean_stale(&node);
            tracing::warn!("{what} died ({status}); restarting it (restart {n})");
        };
        let mut died = None;
        for (i, a) in &mut actors {
            if let Some(gave_up) = a.poll(exe, config.max_restarts, interrupted, |n, st| {
                restarted(&format!("actor {i}"), n, st)
            })? {
                died = Some((*i, gave_up, a.log.clone()));
                break;
            }
        }
        if let Some((i, (status, times), log)) = died {
            actors.iter().for_each(|(_, a)| a.stop());
            gateway.stop();
            return Err(FleetError::ActorDied {
                actor: i as usize,
                times,
                status,
                log,
            });
        }
        if let Some((status, times)) =
            gateway.poll(exe, config.max_restarts, interrupted, |n, st| {
                restarted("the gateway", n, st)
            })?
        {
            actors.iter().for_each(|(_, a)| a.stop());
            return Err(FleetError::GatewayDied {
                times,
                status,
                log: gateway.log.clone(),
            });
        }
    }
    // The actors' last records and heartbeats leave through the gateway before it stops.
    std::thread::sleep(Duration::from_millis(500));
    gateway.stop();
    gateway.wait_until(Instant::now() + Duration::from_secs(5))?;
    clean_stale(&node);
    Ok(ids.end - ids.start)
}
