//! The files of a pretraining run, beside and under its checkpoint `OUT.safetensors`.

use std::path::{Path, PathBuf};

use xnavdp_scenes::files::write_file;

use crate::config::RunState;
use crate::error::RunError;

/// The files of a run whose checkpoint is `out`.
#[derive(Clone, Debug)]
pub struct RunFiles {
    /// The checkpoint the run ends with (`--out`).
    pub out: PathBuf,
    /// `OUT.pretrain/`: the rounds' shards, checkpoints and state.
    pub work: PathBuf,
}

impl RunFiles {
    pub fn new(out: &Path) -> RunFiles {
        RunFiles {
            out: out.to_path_buf(),
            work: out.with_extension("pretrain"),
        }
    }
    pub fn state(&self) -> PathBuf {
        self.work.join("state.json")
    }
    pub fn expert_data(&self) -> PathBuf {
        self.out.with_extension("data.safetensors")
    }
    pub fn shard(&self, round: usize) -> PathBuf {
        self.work.join(format!("data-{round:03}.safetensors"))
    }
    pub fn checkpoint(&self, round: usize) -> PathBuf {
        self.work.join(format!("round-{round:03}.safetensors"))
    }
    pub fn step_checkpoint(&self, round: usize, step: usize) -> PathBuf {
        self.work
            .join(format!("round-{round:03}.step-{step:06}.safetensors"))
    }
    pub fn optimiser(&self, round: usize) -> PathBuf {
        self.work
            .join(format!("round-{round:03}.optim.safetensors"))
    }
    /// A resume point after `step` steps of the run: the policy, and the optimiser beside it.
    pub fn resume_point(&self, step: usize) -> (PathBuf, PathBuf) {
        (
            self.work.join(format!("resume-{step:06}.safetensors")),
            self.work
                .join(format!("resume-{step:06}.optim.safetensors")),
        )
    }
    pub fn losses(&self) -> PathBuf {
        self.out.with_extension("loss.csv")
    }
    pub fn rounds(&self) -> PathBuf {
        self.out.with_extension("rounds.csv")
    }
}

pub const ROUNDS_HEADER: &str = "round,beta,samples_added,samples_total,rollout_episodes,\
rollout_sr,expert_share,in_contact_share,heldout_episodes,heldout_sr,steps_total,seconds";

/// The index of a column of OUT.rounds.csv (a name of [`ROUNDS_HEADER`]).
pub fn rounds_column(name: &str) -> usize {
    ROUNDS_HEADER
        .split(',')
        .position(|c| c == name)
        .expect("a column name of ROUNDS_HEADER")
}

impl RunState {
    /// The state of the run of `files`, to resume it.
    pub fn read(files: &RunFiles) -> Result<RunState, RunError> {
        let path = files.state();
        let text = std::fs::read_to_string(&path).map_err(|source| RunError::NothingToResume {
            out: files.out.clone(),
            path: path.clone(),
            source,
        })?;
        serde_json::from_str(&text).map_err(|source| RunError::State { path, source })
    }

    pub(crate) fn write(&self, files: &RunFiles) -> Result<(), RunError> {
        let text =
            serde_json::to_string_pretty(self).map_err(|e| RunError::Encode("state", e.into()))?;
        Ok(write_file(&files.state(), &text)?)
    }
}
