//! The two kinds of process a run starts, each reading the run folder it is given.

use std::io::Write;
use std::path::Path;

use xnavdp_actor::process::{ActorRun, run_actor};
use xnavdp_learner::process::{LearnerRun, run_learner};

use xnavdp_gateway::{GatewayRun, JoinServer, Side, run_gateway};
use xnavdp_scenes::files::{FileError, write_file};
use xnavdp_shm_protocol::{Expect, ServiceLimits};

use crate::error::FleetError;
use crate::folder::{read_config, read_run_id, start_checkpoint};

/// Actor `actor_id`'s `incarnation` (how many times the launcher has started it, so its
/// sequence numbers stay unique): steps its envs and sends transitions until the learner
/// stops it or `max_steps` vectorised steps.
pub fn actor(
    run_dir: &Path,
    actor_id: u32,
    incarnation: u64,
    max_steps: Option<u64>,
) -> Result<(), FleetError> {
    let config = read_config(run_dir)?;
    let run_id = read_run_id(run_dir)?;
    if actor_id >= config.actors {
        return Err(FleetError::ActorId {
            id: actor_id,
            actors: config.actors,
        });
    }
    let entry = config.scene_of(actor_id);
    tracing::info!(
        "actor {actor_id} (incarnation {incarnation}): scene {}, {} envs",
        entry.id,
        config.actor.env.envs
    );
    // The pid lets operators (and the crash test) find this incarnation.
    let actors_dir = run_dir.join("actors");
    write_file(
        &actors_dir.join(format!("actor-{actor_id}.pid")),
        &std::process::id().to_string(),
    )?;
    let summary = run_actor(ActorRun {
        run_id,
        actor_id,
        actors: config.actors,
        scene: entry.generate(),
        checkpoint: &start_checkpoint(run_dir, &config),
        critic_seed: config.critic_seed(),
        critic: config.learner.critic.spec(),
        seed: config.actor_seed(actor_id, incarnation),
        sequence_start: xnavdp_shm_protocol::first_sequence(incarnation),
        max_steps,
        config: config.actor_config(),
    })?;
    append_line(
        &actors_dir.join(format!("actor-{actor_id}.jsonl")),
        &summary,
        "actor summary",
    )?;
    tracing::info!(
        "actor {actor_id}: {} steps, {} transitions sent, stopped ({})",
        summary.steps,
        summary.sent,
        summary.stop
    );
    // The actor gave up on a learner that may only be slow (a loaded machine): a failed
    // exit, so the launcher restarts it while the learner lives instead of leaving the
    // learner waiting for actors that are gone.
    if summary.stop == "learner-timeout" {
        return Err(FleetError::LearnerSilent {
            seconds: config.actor.weight_timeout_s,
        });
    }
    Ok(())
}

/// The run's learner: receives the actors' transitions, trains, broadcasts weights and
/// writes metrics and checkpoints until the run's budget is spent.
pub fn learner(run_dir: &Path, resume: bool) -> Result<(), FleetError> {
    let config = read_config(run_dir)?;
    let run_id = read_run_id(run_dir)?;
    let scenes: Vec<_> = (0..config.actors)
        .map(|a| config.scene_of(a).generate())
        .collect();
    let config_text =
        toml::to_string(&config).map_err(|e| FleetError::Encode("config", e.into()))?;
    let summary = run_learner(LearnerRun {
        run_id,
        actors: config.actors,
        envs_per_actor: config.actor.env.envs as u32,
        round_steps: config.actor.round_steps,
        pretrained: &start_checkpoint(run_dir, &config),
        critic_seed: config.critic_seed(),
        critic: config.learner.critic.spec(),
        seed: config.seed,
        run_dir,
        max_updates: config.max_updates,
        max_seconds: config.max_minutes.map(|m| m * 60.0),
        resume,
        scenes,
        config_text,
        config: config.learner.clone(),
        perturb: config.actor.perturb.clone(),
    })?;
    let text = serde_json::to_string_pretty(&summary)
        .map_err(|e| FleetError::Encode("learner summary", e.into()))?;
    write_file(&run_dir.join("learner.json"), &text)?;
    tracing::info!(
        "learner: {} rounds, {} updates, stopped ({})",
        summary.rounds,
        summary.updates,
        summary.stop
    );
    Ok(())
}

/// The run's gateway on this host (docs/ARCHITECTURE.md, "Many machines"): with `connect`,
/// an actor host's, reaching the learner's host there; without, the learner host's,
/// listening where the run's config says and handing the remote actor ids to the hosts
/// that join.
pub fn gateway(run_dir: &Path, connect: Option<&str>) -> Result<(), FleetError> {
    let config = read_config(run_dir)?;
    let run_id = read_run_id(run_dir)?;
    let side = match connect {
        Some(endpoint) => Side::Actors {
            connect: endpoint.into(),
        },
        None => {
            let remote = config
                .remote
                .as_ref()
                .ok_or_else(|| FleetError::NotListening(run_dir.into()))?;
            let path = run_dir.join("config.toml");
            let text = std::fs::read_to_string(&path).map_err(FileError::on("read", &path))?;
            let start = start_checkpoint(run_dir, &config);
            let checkpoint = std::fs::read(&start).map_err(FileError::on("read", &start))?;
            Side::Learner {
                listen: remote.listen.clone(),
                join: JoinServer::new(
                    run_id,
                    text,
                    checkpoint,
                    config.local_actors()..config.actors,
                ),
            }
        }
    };
    // The pid lets operators (and the restart test) find the gateway.
    write_file(
        &run_dir.join("gateway.pid"),
        &std::process::id().to_string(),
    )?;
    let envs = config.actor.env.envs;
    let stats = run_gateway(GatewayRun {
        run_id,
        side,
        expect: Expect {
            run_id,
            actors: config.actors,
            envs: envs as u32,
        },
        limits: ServiceLimits::for_fleet(
            config.actors as usize,
            envs,
            config.actor.round_steps as usize,
        ),
        max_seconds: None,
    })?;
    append_line(&run_dir.join("gateway.jsonl"), &stats, "gateway summary")
}

/// One JSON line appended to `path` (each process life adds its summary).
fn append_line(
    path: &Path,
    value: &impl serde::Serialize,
    what: &'static str,
) -> Result<(), FleetError> {
    let line = serde_json::to_string(value).map_err(|e| FleetError::Encode(what, e.into()))?;
    std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(path)
        .and_then(|mut file| writeln!(file, "{line}"))
        .map_err(FileError::on("append to", path))
        .map_err(FleetError::from)
}
