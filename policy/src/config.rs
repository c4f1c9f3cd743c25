//! Hyperparameters of the diffusion policy (docs/METHOD.md §1) and the crate's error type.
//!
//! `Default` is a small model that trains and samples quickly on a CPU; the paper-scale sizes
//! are a matter of changing `d_model`, `decoder_layers` and friends.

use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};

/// A config value no run can use: its dotted key and the rule it breaks. Every crate's
/// `validate()` returns this, so a caller can tell which value was refused without parsing
/// a message.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{key}: {rule}")]
pub struct ConfigError {
    /// Where the value lives, e.g. `learner.critic.gamma` or `--actors`.
    pub key: String,
    /// What the value must satisfy, with the value given.
    pub rule: String,
}

impl ConfigError {
    pub fn new(key: impl Into<String>, rule: impl Into<String>) -> ConfigError {
        ConfigError {
            key: key.into(),
            rule: rule.into(),
        }
    }

    /// The same error for a struct that lives under `prefix` in a larger config.
    pub fn within(self, prefix: &str) -> ConfigError {
        ConfigError {
            key: format!("{prefix}.{}", self.key),
            ..self
        }
    }
}

/// `config` with `PATH=VALUE` applied (the CLI's `--set`, for any config that round-trips
/// through TOML): VALUE parses as TOML (a bare word is a string), PATH names a table entry;
/// the result must still deserialize as a `T`.
pub fn apply_override<T: Serialize + DeserializeOwned>(
    config: &T,
    assignment: &str,
) -> Result<T, ConfigError> {
    let refuse = |rule: String| ConfigError::new(format!("--set `{assignment}`"), rule);
    let (path, value) = assignment
        .split_once('=')
        .ok_or_else(|| refuse("expected PATH=VALUE".into()))?;
    let value: toml::Value = toml::from_str::<toml::Table>(&format!("v = {value}"))
        .ok()
        .and_then(|mut t| t.remove("v"))
        .unwrap_or_else(|| toml::Value::String(value.trim().to_string()));
    let mut root = toml::Value::try_from(config)
        .map_err(|e| refuse(format!("the config is not TOML: {e}")))?;
    let keys: Vec<&str> = path.trim().split('.').collect();
    let (last, parents) = keys
        .split_last()
        .filter(|(l, _)| !l.is_empty())
        .ok_or_else(|| refuse("empty path".into()))?;
    let mut table = &mut root;
    for k in parents {
        table = table
            .get_mut(*k)
            .filter(|t| t.is_table())
            .ok_or_else(|| refuse(format!("the config has no table `{k}`")))?;
    }
    table
        .as_table_mut()
        .ok_or_else(|| refuse("not a table entry".into()))?
        .insert((*last).to_string(), value);
    root.try_into()
        .map_err(|e: toml::de::Error| refuse(format!("does not give a valid config: {e}")))
}

/// Everything that can go wrong in the policy crate.
#[derive(Debug, thiserror::Error)]
pub enum PolicyError {
    /// A configuration value is out of range or inconsistent with another.
    #[error("invalid policy config: {0}")]
    InvalidConfig(String),
    /// An input tensor does not have the shape the operation needs.
    #[error("{what}: expected shape {expected}, got {got:?}")]
    Shape {
        /// Which input.
        what: &'static str,
        /// The expected shape, in words.
        expected: String,
        /// The shape that was passed.
        got: Vec<usize>,
    },
    /// An embodiment id is not one of the configured robots.
    #[error("embodiment id {id} out of range: the policy knows {count} embodiments")]
    Embodiment {
        /// The offending id.
        id: u32,
        /// How many embodiments the config has.
        count: usize,
    },
    /// A diffusion step index is outside 0..K.
    #[error("diffusion step {k} out of range: the schedule has {steps} steps")]
    Step {
        /// The offending step.
        k: usize,
        /// K.
        steps: usize,
    },
    /// `step` was asked to go from k > 0 to k - 1 without the noise it needs.
    #[error("diffusion step {k} > 0 needs a noise tensor")]
    MissingNoise {
        /// The step.
        k: usize,
    },
    /// A sampling or benchmark request asks for nothing or for a nonsensical amount.
    #[error("invalid request: {0}")]
    InvalidRequest(String),
    /// A config struct of an update or a perturbation refused its values.
    #[error(transparent)]
    Config(#[from] ConfigError),
    /// An error from candle.
    #[error("candle: {0}")]
    Candle(#[from] candle_core::Error),
}

/// Sizes and constants of the policy network and its diffusion process (docs/METHOD.md §1).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PolicyConfig {
    /// Width in pixels of the depth image the encoder takes.
    pub depth_width: usize,
    /// Height in pixels of the depth image the encoder takes.
    pub depth_height: usize,
    /// Depth in metres that maps to 1.0 after normalisation (valid depth is 0.1–5 m, docs/METHOD.md
    /// §5).
    pub depth_max_m: f64,
    /// Width of every token (memory and action tokens).
    pub d_model: usize,
    /// Attention heads; must divide `d_model`.
    pub heads: usize,
    /// Transformer decoder layers in each of the base and fine-tuned decoders.
    pub decoder_layers: usize,
    /// Hidden width of the decoder's feed-forward blocks.
    pub ff: usize,
    /// Observation tokens produced by the depth encoder.
    pub obs_tokens: usize,
    /// H: waypoints per action chunk (24).
    pub horizon: usize,
    /// Channels per waypoint: (x, y) (docs/METHOD.md §1, Departures).
    pub action_dim: usize,
    /// K: DDPM training and inference steps (10).
    pub diffusion_steps: usize,
    /// The lowest-noise steps k = 0..finetuned_steps that use the fine-tuned decoder (6).
    pub finetuned_steps: usize,
    /// Number of robot embodiments with a learned embedding z_e (3).
    pub embodiments: usize,
    /// Width of the embodiment embedding z_e.
    pub embodiment_dim: usize,
    /// The point goal's norm is clipped to this many metres (25).
    pub goal_clip_m: f64,
    /// The goal encoder's input unit (m): the clipped goal is divided by it (25 = the clip:
    /// the Linear sees the unit disc; the shipped checkpoint uses it).
    pub goal_scale_m: f64,
    /// Network units per metre of per-step delta (4: a delta of 1 is 0.25 m).
    pub action_scale: f64,
    /// The ablation's "soft-prompt concat" variant: embodiment memory token only, no delta MLP
    /// and no FiLM.
    pub soft_prompt_only: bool,
    /// The filtering score and the critics also see every waypoint's position (the running
    /// sum of the chunk's deltas), not only the deltas (docs/METHOD.md, "Filtering-score
    /// fit"): where a chunk goes is what its progress depends on.
    pub score_positions: bool,
    /// Seed of the parameter initialisation.
    pub seed: u64,
}

impl Default for PolicyConfig {
    fn default() -> Self {
        Self {
            depth_width: 64,
            depth_height: 48,
            depth_max_m: 5.0,
            d_model: 64,
            heads: 4,
            decoder_layers: 2,
            ff: 128,
            obs_tokens: 8,
            horizon: 24,
            action_dim: 2,
            diffusion_steps: 10,
            finetuned_steps: 6,
            embodiments: 3,
            embodiment_dim: 16,
            goal_clip_m: 25.0,
            goal_scale_m: 25.0,
            action_scale: 4.0,
            soft_prompt_only: false,
            score_positions: false,
            seed: 0,
        }
    }
}

/// Output size of one 3×3, stride-2, padding-1 convolution of the depth encoder.
pub(crate) fn conv_out(n: usize) -> usize {
    n.div_ceil(2)
}

impl PolicyConfig {
    /// A small network of the default shapes (d_model 32, one decoder layer, ff 64): fast
    /// enough for unit tests and toy problems.
    pub fn tiny() -> PolicyConfig {
        PolicyConfig {
            d_model: 32,
            decoder_layers: 1,
            ff: 64,
            ..PolicyConfig::default()
        }
    }

    /// What `xnavdp pretrain` trains: the default shapes with the goal in units of 5 m, so
    /// the goal encoder's input spans ±5 instead of the unit disc and the goal token varies
    /// as much as the observation tokens do (docs/RESULTS.md, "A base worth post-training").
    pub fn pretrain() -> PolicyConfig {
        PolicyConfig {
            goal_scale_m: 5.0,
            ..PolicyConfig::default()
        }
    }

    /// Checks that every size is usable and the sizes agree with each other.
    pub fn validate(&self) -> Result<(), PolicyError> {
        let bad = |msg: String| Err(PolicyError::InvalidConfig(msg));
        let positive = [
            ("depth_width", self.depth_width),
            ("depth_height", self.depth_height),
            ("d_model", self.d_model),
            ("heads", self.heads),
            ("decoder_layers", self.decoder_layers),
            ("ff", self.ff),
            ("obs_tokens", self.obs_tokens),
            ("horizon", self.horizon),
            ("action_dim", self.action_dim),
            ("diffusion_steps", self.diffusion_steps),
            ("embodiments", self.embodiments),
            ("embodiment_dim", self.embodiment_dim),
        ];
        // A bound on every size keeps the arithmetic on them (and a model built from a
        // checkpoint header that lies) far from overflow: the paper's model is below all.
        const MAX_SIZE: usize = 1 << 16;
        for (name, value) in positive {
            if value == 0 {
                return bad(format!("{name} must be positive"));
            }
            if value > MAX_SIZE {
                return bad(format!("{name} = {value} is over the limit of {MAX_SIZE}"));
            }
        }
        if self.depth_width < 8 || self.depth_height < 8 {
            return bad(format!(
                "depth image {}x{} is smaller than the encoder's 8x8 minimum",
                self.depth_width, self.depth_height
            ));
        }
        if !self.d_model.is_multiple_of(self.heads) {
            return bad(format!(
                "heads ({}) must divide d_model ({})",
                self.heads, self.d_model
            ));
        }
        if !self.d_model.is_multiple_of(2) {
            return bad(format!(
                "d_model ({}) must be even for the sinusoidal time embedding",
                self.d_model
            ));
        }
        if self.finetuned_steps > self.diffusion_steps {
            return bad(format!(
                "finetuned_steps ({}) exceeds diffusion_steps ({})",
                self.finetuned_steps, self.diffusion_steps
            ));
        }
        let reals = [
            ("depth_max_m", self.depth_max_m),
            ("goal_clip_m", self.goal_clip_m),
            ("goal_scale_m", self.goal_scale_m),
            ("action_scale", self.action_scale),
        ];
        for (name, value) in reals {
            if !(value.is_finite() && value > 0.0) {
                return bad(format!("{name} must be finite and positive, got {value}"));
            }
        }
        u32::try_from(self.embodiments)
            .map_err(|_| PolicyError::InvalidConfig("too many embodiments".into()))?;
        Ok(())
    }

    /// Spatial positions of the depth encoder's last feature map (three stride-2 convolutions).
    pub(crate) fn encoder_positions(&self) -> usize {
        let h = conv_out(conv_out(conv_out(self.depth_height)));
        let w = conv_out(conv_out(conv_out(self.depth_width)));
        h * w
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn default_config_is_valid_and_round_trips_through_json() {
        let config = PolicyConfig::default();
        config.validate().expect("default config must validate");
        let json = serde_json::to_string(&config).expect("serialise");
        let back: PolicyConfig = serde_json::from_str(&json).expect("deserialise");
        assert_eq!(back, config);
        assert_eq!(config.encoder_positions(), 6 * 8);
    }

    #[test]
    fn inconsistent_configs_are_rejected() {
        let heads = PolicyConfig {
            heads: 5,
            ..PolicyConfig::default()
        };
        assert!(matches!(
            heads.validate(),
            Err(PolicyError::InvalidConfig(_))
        ));
        let steps = PolicyConfig {
            finetuned_steps: 11,
            ..PolicyConfig::default()
        };
        assert!(steps.validate().is_err());
        let clip = PolicyConfig {
            goal_clip_m: f64::NAN,
            ..PolicyConfig::default()
        };
        assert!(clip.validate().is_err());
        let tiny = PolicyConfig {
            depth_width: 4,
            ..PolicyConfig::default()
        };
        assert!(tiny.validate().is_err());
        // A size no model has (the header fuzz found u64::MAX overflowing the encoder's
        // position count).
        let huge = PolicyConfig {
            depth_height: usize::MAX,
            ..PolicyConfig::default()
        };
        let e = huge.validate().unwrap_err().to_string();
        assert!(e.contains("depth_height") && e.contains("limit"), "{e}");
    }
}
