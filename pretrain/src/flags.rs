//! What `xnavdp pretrain`'s flags set: a new run's choices, and the few a resumed run may
//! change (how the rounds still to come run); what is done stays as it was.

use std::path::PathBuf;

use xnavdp_policy::config::{ConfigError, apply_override};
use xnavdp_policy::load::read_model_config;

use crate::config::{RunConfig, RunState};
use crate::error::RunError;
use crate::files::RunFiles;

/// The command line of one `xnavdp pretrain` (every `Option` unset keeps the preset's value).
#[derive(Clone, Debug, Default)]
pub struct Flags {
    pub preset: String,
    pub seed: u64,
    /// Train on this expert dataset instead of generating one.
    pub data: Option<PathBuf>,
    /// Start from this checkpoint's weights and model config.
    pub init: Option<PathBuf>,
    pub steps: Option<usize>,
    pub max_scenes: Option<usize>,
    pub episodes_per_scene: Option<usize>,
    pub beta: Option<f64>,
    pub checkpoint_every: Option<usize>,
    pub dagger_rounds: Option<usize>,
    pub steps_per_round: Option<usize>,
    pub dagger_envs: Option<usize>,
    pub dagger_share: Option<f64>,
    /// `--set PATH=VALUE`, applied after the flags.
    pub overrides: Vec<String>,
}

/// What `--set` may change in a resumed run.
fn may_change_on_resume(path: &str) -> bool {
    path.starts_with("dagger.") || path == "eval_episodes_per_scene" || path == "resume_every_s"
}

impl Flags {
    /// A new run's state from the flags, or with `resume` the state of the run in `files`
    /// with what the flags may still change; a flag a resumed run cannot honour is refused.
    pub fn state(&self, files: &RunFiles, resume: bool) -> Result<RunState, RunError> {
        let refuse = |key: &str, rule: String| RunError::Invalid(ConfigError::new(key, rule));
        let mut state = if resume {
            if self.init.is_some() {
                return Err(refuse(
                    "--init",
                    "it starts a new run; a resumed run continues from its own checkpoint".into(),
                ));
            }
            let state = RunState::read(files)?;
            if self
                .checkpoint_every
                .is_some_and(|n| Some(n) != state.config.checkpoint_every)
            {
                return Err(refuse(
                    "--checkpoint-every",
                    format!(
                        "a resumed run keeps its segments ({:?}), which its minibatches depend on",
                        state.config.checkpoint_every
                    ),
                ));
            }
            state
        } else {
            RunState::new(self.new_config()?)
        };
        let config = &mut state.config;
        if let Some(r) = self.dagger_rounds {
            config.dagger.rounds = r;
        }
        if let Some(s) = self.steps_per_round {
            config.dagger.steps_per_round = s;
        }
        if let Some(n) = self.dagger_envs {
            config.dagger.envs_per_scene = n;
        }
        if let Some(s) = self.dagger_share {
            config.dagger.share = s;
        }
        for o in &self.overrides {
            let path = o.split_once('=').map_or(o.as_str(), |(p, _)| p).trim();
            let key = format!("--set `{o}`");
            if config.init.is_some() && path.starts_with("policy.") {
                return Err(refuse(
                    &key,
                    "with --init the model is the checkpoint's".into(),
                ));
            }
            if resume && !may_change_on_resume(path) {
                return Err(refuse(
                    &key,
                    "a resumed run keeps its data, model and schedule; only dagger.*, \
                     eval_episodes_per_scene and resume_every_s may change"
                        .into(),
                ));
            }
            *config = apply_override(config, o)?;
        }
        Ok(state)
    }

    fn new_config(&self) -> Result<RunConfig, RunError> {
        let mut c = RunConfig::preset(&self.preset)?;
        c.data.seed = self.seed;
        c.train.seed = self.seed;
        c.policy.seed = self.seed;
        if let Some(n) = self.max_scenes {
            c.data.max_scenes = Some(n);
        }
        if let Some(n) = self.episodes_per_scene {
            c.data.episodes_per_scene = n;
        }
        if let Some(s) = self.steps {
            c.train.steps = s;
        }
        if let Some(b) = self.beta {
            c.dagger.beta = b;
        }
        c.expert_data = self.data.clone();
        if let Some(init) = &self.init {
            c.policy = read_model_config(init)?.1;
            c.init = Some(init.clone());
        }
        c.checkpoint_every = self.checkpoint_every;
        Ok(c)
    }
}
