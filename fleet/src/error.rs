//! What can go wrong with a run, as one type for the binary to report.

use std::path::PathBuf;
use std::process::ExitStatus;

use xnavdp_actor::process::ActorError;
use xnavdp_learner::process::LearnerError;
use xnavdp_policy::config::ConfigError;
use xnavdp_policy::load::LoadError;
use xnavdp_scenes::files::FileError;

#[derive(Debug, thiserror::Error)]
pub enum FleetError {
    #[error(transparent)]
    File(#[from] FileError),
    #[error("{} is not a valid run config", path.display())]
    Config {
        path: PathBuf,
        #[source]
        source: toml::de::Error,
    },
    #[error("{} is not a valid run file", path.display())]
    RunFile {
        path: PathBuf,
        #[source]
        source: serde_json::Error,
    },
    /// A value no process could run with, refused before any starts.
    #[error(transparent)]
    Invalid(#[from] ConfigError),
    #[error("unknown preset `{0}` (expected quick or paper)")]
    UnknownPreset(String),
    #[error("{d} already holds a run: continue it with --resume {d} or choose another --out", d = .0.display())]
    Exists(PathBuf),
    #[error("{} was just started by another launcher", .0.display())]
    Raced(PathBuf),
    #[error("{} has no checkpoint to resume from", .0.display())]
    NothingToResume(PathBuf),
    #[error("{} is in use by another launcher (pid {pid}): stop it, or wait for it to finish", dir.display())]
    InUse { dir: PathBuf, pid: String },
    #[error(
        "the pretrained checkpoint {} does not exist (run from the repository root, or pass --checkpoint)",
        .0.display()
    )]
    NoPretrained(PathBuf),
    #[error("cannot use {} as the pretrained policy", path.display())]
    Pretrained {
        path: PathBuf,
        #[source]
        source: LoadError,
    },
    #[error("no new weights from the learner within {seconds} s")]
    LearnerSilent { seconds: f64 },
    #[error("actor id {id} out of range: the run has {actors} actors")]
    ActorId { id: u32, actors: u32 },
    #[error(transparent)]
    Ipc(#[from] xnavdp_shm_protocol::services::IpcError),
    #[error("cannot start a child process")]
    Spawn(#[source] std::io::Error),
    #[error("cannot wait for a child process")]
    Wait(#[source] std::io::Error),
    #[error("actor {actor} died {times} times (last: {status}); see {}", log.display())]
    ActorDied {
        actor: usize,
        times: u32,
        status: ExitStatus,
        log: PathBuf,
    },
    #[error("the learner failed ({status}); see {}. Continue with --resume {}", log.display(), dir.display())]
    LearnerFailed {
        status: ExitStatus,
        log: PathBuf,
        dir: PathBuf,
    },
    #[error(transparent)]
    Gateway(#[from] xnavdp_gateway::GatewayError),
    #[error("the run in {} takes no actors from other hosts: start it with --listen and --remote-actors", .0.display())]
    NotListening(PathBuf),
    #[error("the learner's host sent a run config this host cannot read")]
    JoinedConfig(#[source] toml::de::Error),
    #[error("the gateway died {times} times (last: {status}); see {}", log.display())]
    GatewayDied {
        times: u32,
        status: ExitStatus,
        log: PathBuf,
    },
    #[error(transparent)]
    Actor(#[from] ActorError),
    #[error(transparent)]
    Learner(#[from] LearnerError),
    #[error("{}, line {line}: not a metrics record", path.display())]
    Metrics {
        path: PathBuf,
        line: usize,
        #[source]
        source: serde_json::Error,
    },
    #[error("cannot draw the training curves")]
    Plot(#[source] Box<xnavdp_plots::PlotError>),
    #[error("cannot encode the run's {0}")]
    Encode(
        &'static str,
        #[source] Box<dyn std::error::Error + Send + Sync>,
    ),
}
