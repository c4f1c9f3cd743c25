//! What can stop a pretraining run, as one type for the binary to report.

use std::path::PathBuf;

use xnavdp_env::vec_env::EnvError;
use xnavdp_policy::checkpoint::CheckpointError;
use xnavdp_policy::config::{ConfigError, PolicyError};
use xnavdp_policy::load::LoadError;
use xnavdp_scenes::files::FileError;

#[derive(Debug, thiserror::Error)]
pub enum RunError {
    #[error("unknown preset `{0}` (expected quick or paper)")]
    UnknownPreset(String),
    /// A value the run cannot use, refused before anything is written.
    #[error(transparent)]
    Invalid(#[from] ConfigError),
    #[error("--data {} does not exist", .0.display())]
    MissingData(PathBuf),
    #[error("nothing to resume for {}: cannot read {}", out.display(), path.display())]
    NothingToResume {
        out: PathBuf,
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{} is not a pretraining state", path.display())]
    State {
        path: PathBuf,
        #[source]
        source: serde_json::Error,
    },
    #[error(transparent)]
    File(#[from] FileError),
    /// A checkpoint the run reads or writes (`--init`, a round's, the optimiser state).
    #[error("{what} {}", path.display())]
    Checkpoint {
        what: &'static str,
        path: PathBuf,
        #[source]
        source: CheckpointError,
    },
    #[error("{} has no {key}", path.display())]
    MissingMeta { path: PathBuf, key: &'static str },
    #[error("cannot draw the run's curves")]
    Plot(#[source] Box<xnavdp_plots::PlotError>),
    #[error("cannot encode the run's {0}")]
    Encode(
        &'static str,
        #[source] Box<dyn std::error::Error + Send + Sync>,
    ),
    #[error(transparent)]
    Load(#[from] LoadError),
    #[error(transparent)]
    Policy(#[from] PolicyError),
    #[error(transparent)]
    Data(#[from] xnavdp_policy::dataset::DatasetError),
    #[error(transparent)]
    Generate(#[from] xnavdp_env::dataset::DatasetError),
    #[error(transparent)]
    Env(#[from] EnvError),
    #[error(transparent)]
    Train(#[from] xnavdp_learner::pretrain::PretrainError),
}

impl RunError {
    pub(crate) fn checkpoint(
        what: &'static str,
        path: impl Into<PathBuf>,
    ) -> impl FnOnce(CheckpointError) -> Self {
        let path = path.into();
        move |source| RunError::Checkpoint { what, path, source }
    }
}
