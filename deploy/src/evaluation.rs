//! One `xnavdp eval` run as the library runs it: the planner a checkpoint and a pick make,
//! the scenes, and the journal from which a stopped evaluation continues. The CLI only
//! parses its arguments into an [`Evaluation`] and prints what comes back.

use std::path::PathBuf;

use xnavdp_env::dataset::DatasetConfig;
use xnavdp_env::progress::Progress;
use xnavdp_env::vec_env::EnvError;
use xnavdp_policy::checkpoint::{CheckpointError, read_meta};
use xnavdp_policy::load::{LoadError, load_critic, load_policy};
use xnavdp_scenes::split::{SceneEntry, Split};

use crate::eval::{EvalConfig, EvalReport, OraclePlanner, Planner, SceneEpisodes};
use crate::eval::{first_scenes, report, run_remaining};
use crate::journal::{Journal, JournalError};
use crate::policy_planner::{Lookahead, Pick, PolicyPlanner};
use crate::rtc::RtcConfig;

#[derive(Debug, thiserror::Error)]
pub enum EvaluationError {
    #[error("{0}")]
    Invalid(String),
    #[error(transparent)]
    Load(#[from] LoadError),
    #[error(transparent)]
    Checkpoint(#[from] CheckpointError),
    #[error(transparent)]
    Journal(#[from] JournalError),
    #[error(transparent)]
    Env(#[from] EnvError),
}

/// What one evaluation runs and where it keeps its journal. Errors name the `xnavdp eval`
/// flag that set the value at fault.
#[derive(Clone, Debug)]
pub struct Evaluation {
    pub config: EvalConfig,
    /// The policy checkpoint; `None` evaluates the A* oracle.
    pub checkpoint: Option<PathBuf>,
    /// Which of `candidates` samples per decision runs.
    pub pick: Pick,
    pub candidates: usize,
    /// RTC guidance toward the previous chunk.
    pub rtc: bool,
    /// [`Pick::Lookahead`]'s horizon (its latency is the config's).
    pub lookahead: Lookahead,
    /// Only the train scenes pretraining held out of its data with `hold_out_every = N`.
    pub held_out_every: Option<usize>,
    /// The report's JSON file: every finished job goes to the journal beside it
    /// (extension `jobs.jsonl`).
    pub json: Option<PathBuf>,
    /// Continue the journal of `json` instead of starting over.
    pub resume: bool,
    /// Whether the jobs keep their episodes' traces (`eval --trace`).
    pub traces: bool,
}

/// An evaluation ready to run: its planner, scenes and the jobs a journal already holds.
pub struct Prepared {
    config: EvalConfig,
    planner: Box<dyn Planner>,
    /// How the table names what was evaluated.
    pub method: String,
    pub scenes: Vec<SceneEntry>,
    journal: Option<Journal>,
    done: Vec<SceneEpisodes>,
}

impl Evaluation {
    /// Loads the checkpoint (and its critic where the pick reads one), chooses the scenes
    /// and opens the journal; every input is checked here, before minutes of episodes.
    pub fn prepare(&self) -> Result<Prepared, EvaluationError> {
        if !(self.config.latency_s.is_finite() && self.config.latency_s > 0.0) {
            return Err(EvaluationError::Invalid(format!(
                "--latency must be positive, got {}",
                self.config.latency_s
            )));
        }
        if !(1..=256).contains(&self.candidates) {
            return Err(EvaluationError::Invalid(format!(
                "--candidates must be 1 to 256, got {}",
                self.candidates
            )));
        }
        let (planner, method) = self.planner()?;
        let scenes = match self.held_out_every {
            Some(n) if n == 0 || self.config.split != Split::Train => {
                return Err(EvaluationError::Invalid(
                    "--held-out-every needs N ≥ 1 and --split train".into(),
                ));
            }
            Some(n) => DatasetConfig {
                hold_out_every: Some(n),
                ..DatasetConfig::default()
            }
            .held_out_scenes(),
            None => first_scenes(self.config.split, self.config.scenes),
        };
        let (journal, done) = match &self.json {
            Some(json) => {
                let path = json.with_extension("jobs.jsonl");
                let mut evaluation = serde_json::json!({
                    "config": self.config,
                    "method": method,
                    "checkpoint": match &self.checkpoint {
                        Some(c) => Some(read_meta(c)?.content_hash),
                        None => None,
                    },
                    "pick": self.pick.as_str(),
                    "rtc": self.rtc,
                    "scenes": scenes.iter().map(|s| s.id.as_str()).collect::<Vec<_>>(),
                });
                if self.pick == Pick::Lookahead {
                    evaluation["lookahead"] = serde_json::json!([
                        self.lookahead.decisions,
                        self.lookahead.rollout_candidates
                    ]);
                }
                if self.resume {
                    let (journal, done) =
                        Journal::resume(&path, &evaluation, &scenes, self.traces)?;
                    (Some(journal), done)
                } else {
                    let journal = Journal::create(&path, &evaluation, &scenes, self.traces)?;
                    (Some(journal), Vec::new())
                }
            }
            None => (None, Vec::new()),
        };
        Ok(Prepared {
            config: self.config.clone(),
            planner,
            method,
            scenes,
            journal,
            done,
        })
    }

    fn planner(&self) -> Result<(Box<dyn Planner>, String), EvaluationError> {
        let Some(path) = &self.checkpoint else {
            return Ok((Box::new(OraclePlanner::default()), "A* oracle".into()));
        };
        let policy = load_policy(path)?;
        let critic = match self.pick {
            Pick::Critic => Some(load_critic(path, &policy)?.ok_or_else(|| {
                EvaluationError::Invalid(format!(
                    "--pick critic: {} holds no critic (a training run's checkpoint does)",
                    path.display()
                ))
            })?),
            _ => None,
        };
        let mut planner =
            PolicyPlanner::new(policy, self.candidates, self.config.seed).with_pick(self.pick);
        if let Some(critic) = critic {
            planner = planner.with_critic(critic);
        }
        if self.rtc {
            planner = planner.with_rtc(RtcConfig::default());
        }
        if self.pick == Pick::Lookahead {
            planner = planner.with_lookahead(Lookahead {
                latency_s: self.config.latency_s,
                ..self.lookahead
            });
        }
        let mut view = String::new();
        for &robot in &self.config.robots {
            if let Some(m) = self.config.embodiment(robot).camera.virtual_forward_m {
                view += &format!(", {} sees a virtual camera {m} m forward", robot.as_str());
            }
        }
        let method = format!(
            "policy {}{} ({}{view})",
            path.display(),
            if self.rtc { " + RTC" } else { "" },
            self.pick.describe(self.candidates)
        );
        Ok((Box::new(planner), method))
    }
}

impl Prepared {
    /// Jobs the journal already held (a resumed evaluation's), and all jobs.
    pub fn jobs(&self) -> (usize, usize) {
        (
            self.done.len(),
            self.scenes.len() * self.config.robots.len(),
        )
    }

    /// Runs the jobs not yet done, each into the journal as it finishes, and sums the
    /// table: the same report and episodes as one run that never stopped. Call it once: it
    /// hands the journal and the jobs already done to this run.
    pub fn run(
        &mut self,
        progress: Progress<'_>,
    ) -> Result<(EvalReport, Vec<SceneEpisodes>), EvaluationError> {
        let config = &self.config;
        let journal = self.journal.take();
        let record = |job: &SceneEpisodes| -> Result<(), EvaluationError> {
            match &journal {
                Some(j) => Ok(j.record(job)?),
                None => Ok(()),
            }
        };
        let episodes = run_remaining(
            self.planner.as_ref(),
            &self.scenes,
            config,
            std::mem::take(&mut self.done),
            &record,
            progress,
        )?;
        Ok((report(&self.scenes, config, &episodes), episodes))
    }
}
