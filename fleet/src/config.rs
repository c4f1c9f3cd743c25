//! Everything a run is (`config.toml`), its presets, and what each process derives from it.

use std::path::PathBuf;

use serde::{Deserialize, Serialize};
use xnavdp_actor::process::ActorConfig;
use xnavdp_env::vec_env::EnvConfig;
use xnavdp_learner::critic_update::CriticConfig;
use xnavdp_learner::gqrm::{ActorScore, GqrmConfig, Method};
use xnavdp_learner::process::LearnerConfig;
use xnavdp_policy::config::{ConfigError, apply_override};
use xnavdp_policy::perturb::PerturbConfig;
use xnavdp_scenes::split::{self, Split};

use crate::error::FleetError;

/// Everything a run is, as `config.toml`.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainConfig {
    pub preset: String,
    pub actors: u32,
    pub seed: u64,
    /// The pretrained policy every process starts from.
    pub pretrained: PathBuf,
    /// How the fine-tuned path sees the embodiment (the paper's ablation).
    #[serde(default)]
    pub embodiment_conditioning: Conditioning,
    /// Which train scene each actor owns; a `config.toml` without it is a run made before
    /// the order alternated, and keeps the split order it ran with.
    #[serde(default = "SceneOrder::earlier_runs")]
    pub scene_order: SceneOrder,
    /// Stop after this many critic updates / minutes (the first reached).
    pub max_updates: Option<u64>,
    pub max_minutes: Option<f64>,
    /// Restarts of one actor before the launcher gives up on the run.
    pub max_restarts: u32,
    /// Actors on other hosts (docs/ARCHITECTURE.md, "Many machines"): the last
    /// `remote.actors` of the `actors` ids, which this host's launcher does not start.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub remote: Option<RemoteConfig>,
    pub actor: ActorConfig,
    pub learner: LearnerConfig,
}

/// Where the learner's host meets the actor hosts.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RemoteConfig {
    /// The Zenoh endpoint the learner's gateway listens at, e.g. `tcp/0.0.0.0:7447`.
    pub listen: String,
    /// How many of the run's actors run on other hosts (`xnavdp actors --connect`).
    pub actors: u32,
}

/// The embodiment conditioning of the ft path that RL trains.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Conditioning {
    /// z_e through the delta MLP on the action tokens and FiLM after the final norm, both
    /// zero-initialised, so training starts from exactly the pretrained policy.
    #[default]
    Film,
    /// "Soft-prompt concat": z_e as one extra memory token only. The untrained token changes
    /// the ft path from the first step.
    SoftPrompt,
}

/// Which train scene actor `a` owns.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum SceneOrder {
    /// Scene seed + a of [`split::alternating`]: neighbouring actors cover a home and a
    /// commercial floor (the presets).
    Alternating,
    /// Scene (seed + a) mod 56 in split order, homes first (47 of them): every run before
    /// the eighth session, so every post-training figure in docs/RESULTS.md.
    Split,
}

impl SceneOrder {
    fn earlier_runs() -> SceneOrder {
        SceneOrder::Split
    }
}

/// The shipped pretrained base post-training starts from, relative to the repository
/// (docs/RESULTS.md, eighteenth session; the post-training figures of the eighth to the
/// seventeenth sessions started from `checkpoints/navdp-tiny-onerun.safetensors`, earlier
/// ones from `checkpoints/navdp-tiny.safetensors`).
pub const SHIPPED_CHECKPOINT: &str = "checkpoints/navdp-tiny-2x.safetensors";

impl TrainConfig {
    /// `paper`: docs/METHOD.md §2–§3 values. `quick`: the same algorithm scaled for a 2-core
    /// machine (paper values in the comments).
    pub fn preset(name: &str) -> Result<TrainConfig, FleetError> {
        let paper = TrainConfig {
            preset: name.into(),
            actors: 8,
            seed: 0,
            pretrained: SHIPPED_CHECKPOINT.into(),
            embodiment_conditioning: Conditioning::Film,
            scene_order: SceneOrder::Alternating,
            max_updates: Some(10_000),
            max_minutes: None,
            max_restarts: 10,
            remote: None,
            actor: ActorConfig::default(),
            learner: LearnerConfig::default(),
        };
        match name {
            "paper" => Ok(paper),
            "quick" => Ok(TrainConfig {
                actors: 2,
                max_updates: Some(1200),
                actor: ActorConfig {
                    env: EnvConfig {
                        envs: 2,          // 8
                        episode_pool: 16, // 64
                        ..EnvConfig::default()
                    },
                    goal_candidates: 4,      // 8
                    perturbed_candidates: 4, // 8
                    warmup_steps: 8,         // 3000
                    first_switch: 40,        // 30,000
                    switch_every: 30,        // 24,000
                    round_steps: 4,          // 75
                    weight_timeout_s: 60.0,
                    ..ActorConfig::default()
                },
                learner: LearnerConfig {
                    critic: CriticConfig {
                        lr: 3e-4,               // 2e-5
                        lr_final: 1e-4,         // 1e-5
                        lr_decay_updates: 1000, // 10,000
                        minibatch: 16,          // 24
                        ..CriticConfig::default()
                    },
                    actor: GqrmConfig {
                        candidates: 16,           // 64
                        samples: 8,               // 64
                        states: 8,                // 24
                        top_k: 3,                 // 5
                        lr: 3e-5,                 // 2e-5
                        lr_final: 1.5e-5,         // 1e-5
                        lr_decay_updates: 1000,   // 10,000
                        critic_only_updates: 400, // 100
                        // Not in the paper: without it the update collapses the base to a
                        // robot that stands still (RESULTS, tenth session).
                        anchor: 10.0,
                        ..GqrmConfig::default()
                    },
                    replay_warmup: 8,     // 192
                    checkpoint_every: 25, // 50
                    dump_every: 10,       // 50
                    ..LearnerConfig::default()
                },
                ..paper
            }),
            other => Err(FleetError::UnknownPreset(other.into())),
        }
    }

    /// Every value a process would fail on, refused before any process starts.
    pub fn validate(&self) -> Result<(), FleetError> {
        if self.actors == 0 {
            return Err(ConfigError::new("--actors", "must be at least 1").into());
        }
        if let Some(r) = self
            .remote
            .as_ref()
            .filter(|r| r.actors == 0 || r.actors > self.actors)
        {
            return Err(ConfigError::new(
                "--remote-actors",
                format!(
                    "must be 1 to the run's {} actors, got {}",
                    self.actors, r.actors
                ),
            )
            .into());
        }
        if let Some(m) = self.max_minutes.filter(|m| !(m.is_finite() && *m > 0.0)) {
            return Err(ConfigError::new("--minutes", format!("must be positive, got {m}")).into());
        }
        self.learner.validate()?;
        Ok(self.actor.validate()?)
    }

    /// The actors this host's launcher starts: ids `0..local_actors()`.
    pub fn local_actors(&self) -> u32 {
        self.actors - self.remote.as_ref().map_or(0, |r| r.actors)
    }

    /// The train scene actor `a` owns ([`SceneOrder`]).
    pub fn scene_of(&self, a: u32) -> split::SceneEntry {
        let k = self.seed.wrapping_add(u64::from(a));
        match self.scene_order {
            SceneOrder::Alternating => split::alternating(Split::Train, k),
            SceneOrder::Split => {
                let scenes = split::entries(Split::Train);
                scenes[(k % scenes.len() as u64) as usize].clone()
            }
        }
    }

    /// The seed of the critics' initialisation, the same in the learner and every actor.
    pub fn critic_seed(&self) -> u64 {
        self.seed.wrapping_add(0xc217)
    }

    /// Actor `id`'s seed in its `incarnation`: a restarted actor draws new episodes.
    pub fn actor_seed(&self, id: u32, incarnation: u64) -> u64 {
        self.seed
            .wrapping_mul(1_000_003)
            .wrapping_add(u64::from(id) << 16 | incarnation)
    }

    /// The actors' config: the run's, recording the cost-to-go patch where the actor update
    /// scores by it.
    pub fn actor_config(&self) -> ActorConfig {
        let mut actor = self.actor.clone();
        actor.env.cost_to_go_patch |= self.learner.actor.score == ActorScore::CostToGo;
        actor
    }
}

/// What `xnavdp train`'s flags set in a new run (every `None` keeps the preset's value).
#[derive(Clone, Debug, Default)]
pub struct TrainFlags {
    pub preset: String,
    pub actors: Option<u32>,
    /// `--listen ENDPOINT` with `--remote-actors K`: K more actors on other hosts.
    pub remote: Option<RemoteConfig>,
    pub checkpoint: Option<PathBuf>,
    pub seed: Option<u64>,
    pub max_policy_lag: Option<u64>,
    pub method: Option<String>,
    pub explore: Option<String>,
    /// Either stop condition replaces both of the preset's.
    pub updates: Option<u64>,
    pub minutes: Option<f64>,
    /// `--set PATH=VALUE`, applied last, in order.
    pub overrides: Vec<String>,
}

impl TrainFlags {
    /// The config of a new run: the preset, then the flags, then every `--set` in order.
    pub fn config(&self) -> Result<TrainConfig, FleetError> {
        let refuse = |key: &str, rule: String| FleetError::Invalid(ConfigError::new(key, rule));
        let mut config = TrainConfig::preset(&self.preset)?;
        if let Some(n) = self.actors {
            config.actors = n;
        }
        if let Some(remote) = &self.remote {
            config.actors += remote.actors;
            config.remote = Some(remote.clone());
        }
        if let Some(p) = &self.checkpoint {
            config.pretrained = p.clone();
        }
        if let Some(s) = self.seed {
            config.seed = s;
        }
        if let Some(lag) = self.max_policy_lag {
            config.actor.max_policy_lag = lag;
        }
        if let Some(m) = &self.method {
            config.learner.actor.method = Method::parse(m).ok_or_else(|| {
                refuse(
                    "--method",
                    format!("unknown `{m}` (expected gqrm, dpmd or sft)"),
                )
            })?;
        }
        if let Some(e) = &self.explore {
            config.actor.perturb = PerturbConfig::named(e).ok_or_else(|| {
                refuse(
                    "--explore",
                    format!(
                        "unknown `{e}` (expected one of {})",
                        PerturbConfig::NAMES.join(", ")
                    ),
                )
            })?;
        }
        if self.updates.is_some() || self.minutes.is_some() {
            config.max_updates = self.updates;
            config.max_minutes = self.minutes;
        }
        for o in &self.overrides {
            config = apply_override(&config, o)?;
        }
        Ok(config)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn overrides_set_nested_values_and_refuse_unknown_paths_and_bad_values() {
        let apply = xnavdp_policy::config::apply_override::<TrainConfig>;
        let quick = TrainConfig::preset("quick").unwrap();
        let c = [
            "learner.actor.critic_only_updates=4",
            "learner.actor.method = \"dpmd\"",
            "actor.perturb.flip_prob=0",
            "max_minutes=2.5",
        ]
        .iter()
        .fold(quick.clone(), |c, o| apply(&c, o).unwrap());
        assert_eq!(c.learner.actor.critic_only_updates, 4);
        assert_eq!(c.learner.actor.method, xnavdp_learner::gqrm::Method::Dpmd);
        assert_eq!(c.actor.perturb.flip_prob, 0.0);
        assert_eq!(c.max_minutes, Some(2.5));
        // A bare word is a string.
        let c = apply(&quick, "learner.actor.method=sft").unwrap();
        assert_eq!(c.learner.actor.method, xnavdp_learner::gqrm::Method::Sft);
        for bad in [
            "learner.actor.top_kk=3",
            "learner.nothing.top_k=3",
            "learner.actor.top_k=three",
            "learner.actor.method=bogus",
            "no-equals-sign",
        ] {
            assert!(apply(&quick, bad).is_err(), "{bad}");
        }
    }

    #[test]
    fn two_actors_cover_both_scene_kinds_and_earlier_runs_keep_their_scenes() {
        use xnavdp_scenes::SceneKind;
        let quick = TrainConfig::preset("quick").unwrap();
        for seed in [0, 30, 20_261_216, u64::MAX] {
            let c = TrainConfig {
                seed,
                ..quick.clone()
            };
            let kinds = [c.scene_of(0).kind, c.scene_of(1).kind];
            assert!(
                kinds.contains(&SceneKind::Home) && kinds.contains(&SceneKind::Commercial),
                "seed {seed}: {kinds:?}"
            );
        }
        // A config.toml written before the field existed runs the split order it ran with.
        let mut table: toml::Table = toml::from_str(&toml::to_string(&quick).unwrap()).unwrap();
        table.remove("scene_order");
        let earlier: TrainConfig = toml::from_str(&toml::to_string(&table).unwrap()).unwrap();
        assert_eq!(earlier.scene_order, SceneOrder::Split);
        assert_eq!(earlier.scene_of(0).id, "train-home-000");
        assert_eq!(earlier.scene_of(1).id, "train-home-001");
    }

    #[test]
    fn presets_validate_and_bad_values_are_refused_by_name() {
        for name in ["quick", "paper"] {
            TrainConfig::preset(name).unwrap().validate().unwrap();
        }
        assert!(matches!(
            TrainConfig::preset("fast"),
            Err(FleetError::UnknownPreset(p)) if p == "fast"
        ));
        let quick = TrainConfig::preset("quick").unwrap();
        let no_actors = TrainConfig {
            actors: 0,
            ..quick.clone()
        };
        assert!(matches!(
            no_actors.validate(),
            Err(FleetError::Invalid(e)) if e.key == "--actors"
        ));
        let minutes = TrainConfig {
            max_minutes: Some(f64::NAN),
            ..quick
        };
        assert!(matches!(
            minutes.validate(),
            Err(FleetError::Invalid(e)) if e.key == "--minutes"
        ));
    }

    #[test]
    fn actors_record_the_patch_only_when_the_update_scores_by_it() {
        let mut c = TrainConfig::preset("quick").unwrap();
        assert!(!c.actor_config().env.cost_to_go_patch);
        c.learner.actor.score = ActorScore::CostToGo;
        assert!(c.actor_config().env.cost_to_go_patch);
        // Restarted actors draw new episodes; different actors differ.
        assert_ne!(c.actor_seed(0, 0), c.actor_seed(0, 1));
        assert_ne!(c.actor_seed(0, 0), c.actor_seed(1, 0));
    }
}
