//! Everything a pretraining run is made of (`OUT.pretrain/state.json`) and its presets.

use std::path::PathBuf;

use serde::{Deserialize, Serialize};
use xnavdp_deploy::dagger::{DaggerConfig, RoundStats};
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
    /// Seconds between resume points within a round (the policy, the optimiser and the
    /// position in the minibatch stream): a stopped run loses at most about this much.
    #[serde(default = "default_resume_every_s")]
    pub resume_every_s: f64,
}

fn default_resume_every_s() -> f64 {
    300.0
}

#[derive(Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RunState {
    pub config: RunConfig,
    /// Rounds finished (0 = the expert round), each with its checkpoint and data shard;
    /// none while the expert round trains.
    #[serde(default)]
    pub rounds_done: Option<usize>,
    /// How far the next round got, when the run stopped within it.
    #[serde(default)]
    pub partial: Option<Partial>,
}

/// The last resume point of an unfinished round: `--resume` continues from it to the same
/// weights and losses as a run that never stopped.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Partial {
    /// Steps of the round taken.
    pub steps: usize,
    /// The run's steps taken (the resume point's name, `OUT.pretrain/resume-SSSSSS.*`).
    pub step: usize,
    /// Words drawn from the minibatch stream of the segment holding the next step.
    pub stream_position: u128,
    /// The round's rollout statistics (a DAgger round; its shard is on disk).
    pub stats: RoundStats,
}

impl RunState {
    /// A run that has done nothing yet.
    pub fn new(config: RunConfig) -> RunState {
        RunState {
            config,
            rounds_done: None,
            partial: None,
        }
    }

    /// Whether the run has anything to continue from.
    pub fn is_fresh(&self) -> bool {
        self.rounds_done.is_none() && self.partial.is_none()
    }

    /// The round the run continues with.
    pub fn next_round(&self) -> usize {
        self.rounds_done.map_or(0, |done| done + 1)
    }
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
            resume_every_s: default_resume_every_s(),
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
        if !(self.resume_every_s.is_finite() && self.resume_every_s >= 0.0) {
            return Err(ConfigError::new("resume_every_s", "must be 0 or more seconds").into());
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{Partial, RunFiles, RunState};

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
        let mut c = quick.clone();
        c.resume_every_s = f64::NAN;
        assert!(matches!(c.validate(), Err(RunError::Invalid(e)) if e.key == "resume_every_s"));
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
        let partial = Partial {
            steps: 25,
            step: 5025,
            // Beyond u64: the position is a u128 and must survive JSON.
            stream_position: u128::from(u64::MAX) + 7,
            stats: RoundStats {
                episodes: 3,
                ..RoundStats::default()
            },
        };
        let state = RunState {
            config: RunConfig::preset("paper").unwrap(),
            rounds_done: Some(2),
            partial: Some(partial.clone()),
        };
        state.write(&files).unwrap();
        let back = RunState::read(&files).unwrap();
        assert_eq!((back.rounds_done, back.next_round()), (Some(2), 3));
        assert_eq!(back.partial, Some(partial));
        assert_eq!(back.config.dagger.rounds, state.config.dagger.rounds);
        // A state written before resume points existed: a number of rounds, no partial round.
        let mut old: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(files.state()).unwrap()).unwrap();
        old["rounds_done"] = 1.into();
        old.as_object_mut().unwrap().remove("partial");
        old["config"]
            .as_object_mut()
            .unwrap()
            .remove("resume_every_s");
        std::fs::write(files.state(), old.to_string()).unwrap();
        let back = RunState::read(&files).unwrap();
        assert_eq!((back.rounds_done, back.partial), (Some(1), None));
        assert_eq!(back.config.resume_every_s, 300.0);
        assert!(RunState::new(back.config).is_fresh());
        std::fs::write(files.state(), "{\"rounds_done\": \"two\"}").unwrap();
        assert!(matches!(
            RunState::read(&files),
            Err(RunError::State { .. })
        ));
    }
}
