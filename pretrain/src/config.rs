//! Everything a pretraining run is made of (`OUT.pretrain/state.json`) and its presets.

use std::path::PathBuf;

use serde::{Deserialize, Serialize};
use xnavdp_deploy::dagger::DaggerConfig;
use xnavdp_env::dataset::DatasetConfig;
use xnavdp_learner::pretrain::PretrainConfig;
use xnavdp_policy::config::{ConfigError, PolicyConfig};

use crate::error::RunError;

/// Everything a run is made of, kept in OUT.pretrain/state.json so `--resume` continues it.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RunConfig {
    pub data: DatasetConfig,
    pub train: PretrainConfig,
    pub dagger: DaggerConfig,
    pub policy: PolicyConfig,
    /// Episodes per held-out train scene in the SR after each round (0: none).
    pub eval_episodes_per_scene: usize,
    /// The expert data, when given with `--data` rather than generated.
    pub expert_data: Option<PathBuf>,
    /// The checkpoint whose weights the run started from (`--init`).
    #[serde(default)]
    pub init: Option<PathBuf>,
    /// Steps between the within-round checkpoints (`--checkpoint-every`).
    #[serde(default)]
    pub checkpoint_every: Option<usize>,
}

#[derive(Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RunState {
    pub config: RunConfig,
    /// Rounds finished (0 = the expert round), each with its checkpoint and data shard.
    pub rounds_done: usize,
}

impl RunConfig {
    /// `quick` (a few train scenes, minutes on a laptop) or `paper` (all 56 train scenes but
    /// the held-out ones, 10× the expert data, DAgger rounds).
    pub fn preset(name: &str) -> Result<RunConfig, RunError> {
        let (data, train, dagger, eval) = match name {
            "quick" => (
                DatasetConfig {
                    max_scenes: Some(12),
                    episodes_per_scene: 4,
                    ..DatasetConfig::default()
                },
                PretrainConfig {
                    steps: 1500,
                    batch: 16,
                    ..PretrainConfig::default()
                },
                DaggerConfig::default(),
                0,
            ),
            "paper" => (
                DatasetConfig {
                    episodes_per_scene: 130,
                    hold_out_every: Some(8),
                    ..DatasetConfig::default()
                },
                PretrainConfig {
                    steps: 5000,
                    ..PretrainConfig::default()
                },
                DaggerConfig {
                    rounds: 3,
                    steps_per_round: 1500,
                    ..DaggerConfig::default()
                },
                4,
            ),
            other => return Err(RunError::UnknownPreset(other.into())),
        };
        Ok(RunConfig {
            data,
            train,
            dagger,
            policy: PolicyConfig::pretrain(),
            eval_episodes_per_scene: eval,
            expert_data: None,
            init: None,
            checkpoint_every: None,
        })
    }

    /// Every value the run would fail on, refused before anything is written.
    pub fn validate(&self) -> Result<(), RunError> {
        self.policy.validate()?;
        self.data.validate()?;
        for (key, n) in [
            ("train.batch", self.train.batch),
            ("train.steps", self.train.steps),
        ] {
            if n == 0 {
                return Err(ConfigError::new(key, "must be at least 1").into());
            }
        }
        if self.dagger.rounds > 0 {
            self.dagger.validate().map_err(|e| e.within("dagger"))?;
        }
        if self.checkpoint_every == Some(0) {
            return Err(ConfigError::new("--checkpoint-every", "must be at least 1 step").into());
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{RunFiles, RunState};

    #[test]
    fn presets_validate_and_bad_values_are_refused_before_anything_runs() {
        for name in ["quick", "paper"] {
            RunConfig::preset(name).unwrap().validate().unwrap();
        }
        assert!(matches!(
            RunConfig::preset("huge"),
            Err(RunError::UnknownPreset(p)) if p == "huge"
        ));
        let quick = RunConfig::preset("quick").unwrap();
        let mut c = quick.clone();
        c.train.batch = 0;
        assert!(matches!(c.validate(), Err(RunError::Invalid(e)) if e.key == "train.batch"));
        let mut c = quick.clone();
        c.checkpoint_every = Some(0);
        assert!(matches!(
            c.validate(),
            Err(RunError::Invalid(e)) if e.key == "--checkpoint-every"
        ));
        let mut c = quick;
        c.dagger.rounds = 1;
        c.dagger.beta = 2.0;
        assert!(matches!(c.validate(), Err(RunError::Invalid(e)) if e.key == "dagger.beta"));
    }

    #[test]
    fn a_run_resumes_from_its_state_and_a_missing_or_foreign_state_is_named() {
        let tmp = tempfile::tempdir().unwrap();
        let files = RunFiles::new(&tmp.path().join("p.safetensors"));
        assert_eq!(files.state(), tmp.path().join("p.pretrain/state.json"));
        assert_eq!(
            files.checkpoint(2),
            tmp.path().join("p.pretrain/round-002.safetensors")
        );
        match RunState::read(&files) {
            Err(e @ RunError::NothingToResume { .. }) => {
                assert!(e.to_string().contains("nothing to resume"), "{e}")
            }
            other => panic!("expected NothingToResume, got {:?}", other.err()),
        }
        let state = RunState {
            config: RunConfig::preset("paper").unwrap(),
            rounds_done: 2,
        };
        state.write(&files).unwrap();
        let back = RunState::read(&files).unwrap();
        assert_eq!(back.rounds_done, 2);
        assert_eq!(back.config.dagger.rounds, state.config.dagger.rounds);
        std::fs::write(files.state(), "{\"rounds_done\": \"two\"}").unwrap();
        assert!(matches!(
            RunState::read(&files),
            Err(RunError::State { .. })
        ));
    }
}
