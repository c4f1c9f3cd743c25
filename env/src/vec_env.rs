//! The vectorised navigation environment: M envs in one scene sharing one rapier3d world.
//!
//! One `step` is one macro step (docs/METHOD.md §2): every env's chunk is post-processed, tracked
//! by the MPC once, and its controls run open-loop for 3 s of physics at 0.01 s, through the
//! robot's locomotion model; rewards are collected per control step and the progress reward
//! at the end (docs/METHOD.md §5). An env that terminates mid-step gets zero commands for the rest
//! of it and is reset before the next one.

use std::collections::HashMap;
use std::sync::{Arc, Mutex};

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rapier3d::prelude::{
    ColliderBuilder, ColliderHandle, Group, InteractionGroups, InteractionTestMode, LockedAxes,
    Pose, RigidBodyBuilder, RigidBodyHandle, Rotation, Vector,
};
use serde::{Deserialize, Serialize};
use xnavdp_policy::cost_to_go;
use xnavdp_scenes::astar::{CostGrid, CostToGo, MOVES};
use xnavdp_scenes::camera::{CameraPose, DepthCamera};
use xnavdp_scenes::episode::{Episode, EpisodeConfig, sample_episodes};
use xnavdp_scenes::raycast::SceneRaycaster;
use xnavdp_scenes::virtual_camera::VirtualCamera;
use xnavdp_scenes::world::SceneWorld;
use xnavdp_scenes::{Cell, RobotId, RobotMap, SceneError, SceneSpec};

use crate::chunk::{ChunkConfig, ChunkError, postprocess};
use crate::embodiment::Embodiment;
use crate::frame::Frame;
use crate::locomotion::Locomotion;
use crate::mpc::{Mpc, MpcConfig, MpcError, track_chunk};
use crate::reward::{
    RewardConfig, RewardTerms, RewardTracker, StepInput, Termination, macro_reward, progress_phi,
};

/// Configuration of a vectorised env.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EnvConfig {
    /// Envs in the scene (M); the paper uses 8 per process.
    pub envs: usize,
    /// Length of one macro step (s): the chunk's open-loop execution (docs/METHOD.md §2).
    pub macro_step_s: f64,
    /// Physics step (s), docs/METHOD.md §5.
    pub physics_dt: f64,
    /// Episodes sampled per robot and scene, drawn from in turn.
    pub episode_pool: usize,
    pub episode: EpisodeConfig,
    pub reward: RewardConfig,
    pub chunk: ChunkConfig,
    /// Render depth observations; off for runs that plan from the map (oracle, benchmarks).
    pub render_depth: bool,
    /// Fill each observation's privileged cost-to-go patch (training critics only,
    /// docs/METHOD.md §3, "Privileged input").
    pub cost_to_go_patch: bool,
    /// Seeds episode draws, tracking noise and biases.
    pub seed: u64,
}

impl Default for EnvConfig {
    fn default() -> Self {
        EnvConfig {
            envs: 8,
            macro_step_s: 3.0,
            physics_dt: 0.01,
            episode_pool: 64,
            episode: EpisodeConfig::default(),
            reward: RewardConfig::default(),
            chunk: ChunkConfig::default(),
            render_depth: true,
            cost_to_go_patch: false,
            seed: 0,
        }
    }
}

impl EnvConfig {
    /// How far one macro step drives at full speed (m): where the critic probe reads a
    /// chunk's progress and the reach label ([`crate::dataset::chunk_label`]) reads it too.
    pub fn macro_reach_m(&self) -> f64 {
        self.chunk.v_max * self.macro_step_s
    }
}

/// What went wrong in the environment.
#[derive(Debug, thiserror::Error)]
pub enum EnvError {
    #[error(transparent)]
    Scene(#[from] SceneError),
    #[error("env {env}: {source}")]
    Chunk { env: usize, source: ChunkError },
    #[error("env {env}: {source}")]
    Mpc { env: usize, source: MpcError },
    #[error("{0}")]
    Config(String),
    /// A config struct refused its values.
    #[error(transparent)]
    Invalid(#[from] xnavdp_policy::config::ConfigError),
    /// A network the env's planner runs (the policy, a critic) failed.
    #[error("policy: {0}")]
    Policy(#[from] xnavdp_policy::config::PolicyError),
}

impl From<candle_core::Error> for EnvError {
    fn from(e: candle_core::Error) -> Self {
        EnvError::Policy(e.into())
    }
}

/// What the policy sees before planning.
#[derive(Clone, Debug, PartialEq)]
pub struct Observation {
    /// Planar depth (m), row-major, top row first; 0 = no reading. Empty when the env
    /// does not render. Seen from [`Embodiment::policy_body`]'s mount: through the
    /// embodiment's virtual camera where it has one (docs/METHOD.md, "Virtual camera").
    pub depth: Vec<f32>,
    pub width: u32,
    pub height: u32,
    /// The goal in the robot frame (x forward, y left), metres.
    pub goal: [f32; 2],
    pub embodiment: RobotId,
    /// The oracle's cost-to-go around the robot (`xnavdp_policy::cost_to_go`), with
    /// [`EnvConfig::cost_to_go_patch`]; empty otherwise. Never a policy input.
    pub cost_to_go: Vec<f32>,
}

/// The state a time-out left the robot in.
#[derive(Clone, Debug)]
pub struct FinalState {
    pub observation: Observation,
    /// World position (m) and yaw (rad).
    pub pose: ([f64; 2], f64),
}

/// The result of one macro step of one env.
#[derive(Clone, Debug)]
pub struct StepResult {
    /// The observation the chunk was planned from.
    pub observation: Observation,
    /// The chunk as executed: post-processed waypoints in the robot frame at planning time.
    pub chunk: Vec<[f64; 2]>,
    /// R = clip((Σ r + r_prog) · 3κ / L, −100, 100) (docs/METHOD.md §2).
    pub reward: f64,
    /// The per-step terms (weight · raw · dt) summed over the macro step, before the
    /// macro scaling.
    pub terms: RewardTerms,
    /// Impacts penalised during this macro step.
    pub collisions: usize,
    /// r_prog = 0.075 φ.
    pub progress: f64,
    /// Control steps executed (L).
    pub steps: usize,
    /// The episode ended here (any cause, time-out included).
    pub terminal: bool,
    /// It ended by time-out: bootstrap through it (docs/METHOD.md §2, Departures).
    pub truncated: bool,
    /// After a time-out: where the robot ended and what it saw there, taken before the
    /// reset, for the bootstrap target. `None` otherwise.
    pub final_state: Option<FinalState>,
    /// Where a terminal step left the robot (world position, yaw), taken before the reset.
    pub end_pose: Option<([f64; 2], f64)>,
    pub termination: Option<Termination>,
    pub success: bool,
    /// Path driven so far in this episode (m).
    pub path_length: f64,
    /// The episode this step belongs to.
    pub episode: Episode,
}

/// A robot's map and A* grid in this scene, shared by all envs running that robot.
struct RobotAssets {
    map: RobotMap,
    grid: CostGrid,
    episodes: Vec<Episode>,
    /// Progress fields by goal: pool episodes share goals, and one Dijkstra over a hall
    /// costs milliseconds, more than a macro step of physics.
    fields: Mutex<HashMap<Cell, Arc<CostToGo>>>,
}

/// Progress fields kept per robot before the cache is cleared (2.5 MB each on a 40 m hall).
const FIELD_CACHE: usize = 24;

impl RobotAssets {
    fn field(&self, goal: Cell) -> Arc<CostToGo> {
        // A poisoned lock only means another thread panicked mid-insert: the map is intact.
        let mut fields = self.fields.lock().unwrap_or_else(|e| e.into_inner());
        if let Some(f) = fields.get(&goal) {
            return f.clone();
        }
        if fields.len() >= FIELD_CACHE {
            fields.clear();
        }
        let f = Arc::new(CostToGo::from_goal(&self.grid, goal));
        fields.insert(goal, f.clone());
        f
    }
}

#[derive(Clone)]
struct Robot {
    embodiment: Arc<Embodiment>,
    body: RigidBodyHandle,
    collider: ColliderHandle,
    locomotion: Locomotion,
    mpc: Mpc,
}

#[derive(Clone)]
struct Slot {
    robot: Robot,
    /// Takes effect at the next reset.
    pending: Option<Arc<Embodiment>>,
    episode: Episode,
    progress_field: Arc<CostToGo>,
    tracker: RewardTracker,
    path_length: f64,
    /// The planar contact force on the robot in the last physics step (N).
    contact: [f64; 2],
    observation: Option<Observation>,
    /// The virtual camera the policy sees through this episode, if the embodiment has one.
    view: Option<VirtualCamera>,
    rng: ChaCha8Rng,
}

/// Per-env bookkeeping during one macro step.
struct Running {
    controls: Vec<[f64; 2]>,
    steps_per_control: usize,
    control_steps: usize,
    terms: RewardTerms,
    max_force: f64,
    termination: Option<Termination>,
    start: ([f64; 2], f64),
    d_start: f64,
    collisions_before: usize,
}

/// M navigation envs in one scene. A clone is an independent copy of the whole simulation
/// (physics, robots, episodes, random streams) that can be stepped ahead and dropped: what
/// a lookahead selector runs its candidates in.
#[derive(Clone)]
pub struct VecEnv {
    spec: SceneSpec,
    config: EnvConfig,
    world: SceneWorld,
    caster: SceneRaycaster,
    assets: HashMap<RobotId, Arc<RobotAssets>>,
    slots: Vec<Slot>,
}

const SCENE_GROUP: Group = Group::GROUP_1;
const ROBOT_GROUP: Group = Group::GROUP_2;

impl VecEnv {
    /// Builds the envs, env `i` running `embodiments[i % len]`, and resets them all.
    pub fn new(
        spec: SceneSpec,
        config: EnvConfig,
        embodiments: &[Embodiment],
    ) -> Result<VecEnv, EnvError> {
        if config.envs == 0 || embodiments.is_empty() {
            return Err(EnvError::Config(
                "need at least one env and one embodiment".into(),
            ));
        }
        let steps = config.macro_step_s / config.physics_dt;
        if !(config.physics_dt > 0.0 && steps >= 1.0 && (steps - steps.round()).abs() < 1e-9) {
            return Err(EnvError::Config(format!(
                "macro step {} s must be a whole number of physics steps of {} s",
                config.macro_step_s, config.physics_dt
            )));
        }
        let world = SceneWorld::new(&spec)?;
        let caster = SceneRaycaster::new(&spec)?;
        let mut env = VecEnv {
            spec,
            world,
            caster,
            assets: HashMap::new(),
            slots: Vec::with_capacity(config.envs),
            config,
        };
        for i in 0..env.config.envs {
            let embodiment = Arc::new(embodiments[i % embodiments.len()].clone());
            let seed = env
                .config
                .seed
                .wrapping_mul(1_000_003)
                .wrapping_add(i as u64);
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            let robot = env.spawn(embodiment.clone(), rng.random())?;
            let assets = env.assets(embodiment.id)?;
            let episode = assets.episodes[0].clone();
            // Filled by the reset below.
            let progress_field = Arc::new(CostToGo {
                goal: (0, 0),
                width: 0,
                height: 0,
                cost: Vec::new(),
                length_cells: Vec::new(),
            });
            let tracker =
                RewardTracker::new(&env.config.reward, embodiment.locomotion.fall.is_some());
            env.slots.push(Slot {
                robot,
                pending: None,
                episode,
                progress_field,
                tracker,
                path_length: 0.0,
                contact: [0.0; 2],
                observation: None,
                view: None,
                rng,
            });
            env.reset(i)?;
        }
        env.render_missing();
        Ok(env)
    }

    pub fn len(&self) -> usize {
        self.slots.len()
    }

    pub fn is_empty(&self) -> bool {
        self.slots.is_empty()
    }

    pub fn spec(&self) -> &SceneSpec {
        &self.spec
    }

    pub fn config(&self) -> &EnvConfig {
        &self.config
    }

    /// The robot's map of this scene (built on first use).
    pub fn robot_map(&mut self, robot: RobotId) -> Result<&RobotMap, EnvError> {
        self.assets(robot)?;
        Ok(&self.assets[&robot].map)
    }

    /// What the oracle needs of env `i`: its robot's map and A* grid, and the episode's
    /// cost-to-go field.
    pub(crate) fn planning(&self, i: usize) -> (&RobotMap, &CostGrid, &CostToGo) {
        let slot = &self.slots[i];
        let assets = &self.assets[&slot.robot.embodiment.id];
        (&assets.map, &assets.grid, &slot.progress_field)
    }

    pub fn embodiment(&self, env: usize) -> &Embodiment {
        &self.slots[env].robot.embodiment
    }

    pub fn episode(&self, env: usize) -> &Episode {
        &self.slots[env].episode
    }

    /// The current observation of every env (what the next chunks are planned from).
    pub fn observations(&self) -> Vec<&Observation> {
        self.slots
            .iter()
            .map(|s| {
                s.observation
                    .as_ref()
                    .expect("rendered after every reset and step")
            })
            .collect()
    }

    /// Planar pose `(x, y, yaw)` of an env's robot.
    pub fn pose(&self, env: usize) -> ([f64; 2], f64) {
        let body = &self.world.physics.bodies[self.slots[env].robot.body];
        let t = body.translation();
        let q = body.rotation();
        // Roll and pitch are locked, so the rotation is about z only.
        let yaw = 2.0 * f64::from(q.z).atan2(f64::from(q.w));
        ([f64::from(t.x), f64::from(t.y)], wrap_angle(yaw))
    }

    /// The least-cost A* distance from an env's robot to its goal (progress field units).
    pub fn cost_to_goal(&self, env: usize) -> f64 {
        self.cost_to_goal_at(env, self.pose(env).0)
    }

    /// The progress field of env `i`'s episode at world point `p` (the value φ's Δ is
    /// measured on); infinite in an obstacle or off the map.
    pub fn cost_to_goal_at(&self, env: usize, p: [f64; 2]) -> f64 {
        let slot = &self.slots[env];
        let assets = &self.assets[&slot.robot.embodiment.id];
        field_value(&assets.map, &slot.progress_field, p)
    }

    /// The planar contact force the scene exerted on env `i`'s robot in the last physics
    /// step (N, world frame); zero when it touches nothing.
    pub fn contact_force(&self, i: usize) -> [f64; 2] {
        self.slots[i].contact
    }

    /// Switches an env's robot at its next reset (docs/METHOD.md §2 rotation).
    pub fn set_embodiment(&mut self, env: usize, embodiment: Embodiment) {
        self.slots[env].pending = Some(Arc::new(embodiment));
    }

    /// Starts a new episode in env `i`, drawn from the robot's pool (applying a pending
    /// embodiment switch first).
    pub fn reset(&mut self, i: usize) -> Result<(), EnvError> {
        self.reset_with(i, None)
    }

    /// Starts env `i` on a given episode (a scripted scenario), or a drawn one.
    pub fn reset_with(&mut self, i: usize, episode: Option<Episode>) -> Result<(), EnvError> {
        if let Some(next) = self.slots[i].pending.take() {
            let seed = self.slots[i].rng.random();
            let old = &self.slots[i].robot;
            self.world
                .physics
                .remove_body_with_colliders(old.body, true);
            let robot = self.spawn(next.clone(), seed)?;
            self.slots[i].tracker =
                RewardTracker::new(&self.config.reward, next.locomotion.fall.is_some());
            self.slots[i].robot = robot;
        }
        let id = self.slots[i].robot.embodiment.id;
        let assets = self.assets(id)?;
        let slot = &mut self.slots[i];
        let episode = match episode {
            Some(e) => e,
            None => assets.episodes[slot.rng.random_range(0..assets.episodes.len())].clone(),
        };
        let g = assets.map.geometry();
        g.require_cell(episode.start)?;
        let goal: Cell = g.require_cell(episode.goal)?;
        slot.progress_field = assets.field(goal);
        slot.tracker.reset();
        slot.tracker.begin(episode.start);
        slot.robot.locomotion.reset();
        slot.path_length = 0.0;
        slot.contact = [0.0; 2];
        slot.observation = None;
        slot.view = slot.robot.embodiment.virtual_camera();
        let z = body_z(&slot.robot.embodiment);
        let body = &mut self.world.physics.bodies[slot.robot.body];
        body.set_position(
            Pose::from_parts(
                Vector::new(episode.start[0] as f32, episode.start[1] as f32, z),
                Rotation::from_rotation_z(episode.start_yaw as f32),
            ),
            true,
        );
        body.set_linvel(Vector::ZERO, true);
        body.set_angvel(Vector::ZERO, true);
        slot.episode = episode;
        Ok(())
    }

    /// Renders fresh observations after scripted resets (`step` does this itself).
    pub fn refresh_observations(&mut self) {
        self.render_missing();
    }

    /// Executes one chunk per env (robot frame waypoints) for one macro step.
    pub fn step(&mut self, chunks: &[Vec<[f64; 2]>]) -> Result<Vec<StepResult>, EnvError> {
        self.step_for(chunks, self.config.macro_step_s)
    }

    /// Like [`VecEnv::step`], but executes only the first `seconds` of each chunk: the
    /// asynchronous execution of evaluation, where a new chunk replaces the old one whenever
    /// inference finishes (docs/METHOD.md §6). `seconds` must be a whole number of every env's
    /// control steps and at most the macro step.
    pub fn step_for(
        &mut self,
        chunks: &[Vec<[f64; 2]>],
        seconds: f64,
    ) -> Result<Vec<StepResult>, EnvError> {
        let whole = |x: f64| x >= 1.0 - 1e-9 && (x - x.round()).abs() < 1e-6;
        for (i, slot) in self.slots.iter().enumerate() {
            let dt = slot.robot.embodiment.control_dt;
            if !(whole(seconds / dt) && seconds <= self.config.macro_step_s + 1e-9) {
                return Err(EnvError::Config(format!(
                    "env {i}: {seconds} s is not a whole number of {dt} s control steps within the {} s macro step",
                    self.config.macro_step_s
                )));
            }
        }
        if chunks.len() != self.slots.len() {
            return Err(EnvError::Config(format!(
                "step got {} chunks for {} envs",
                chunks.len(),
                self.slots.len()
            )));
        }
        let dt = self.config.physics_dt;
        let mut executed = Vec::with_capacity(chunks.len());
        let mut running = Vec::with_capacity(chunks.len());
        for (i, chunk) in chunks.iter().enumerate() {
            let processed = postprocess(chunk, &self.config.chunk)
                .map_err(|source| EnvError::Chunk { env: i, source })?;
            let slot = &mut self.slots[i];
            let solution = track_chunk(&mut slot.robot.mpc, &processed)
                .map_err(|source| EnvError::Mpc { env: i, source })?;
            executed.push(processed.waypoints);
            let e = &slot.robot.embodiment;
            running.push(Running {
                controls: solution.controls,
                steps_per_control: (e.control_dt / dt).round() as usize,
                control_steps: 0,
                terms: RewardTerms::default(),
                max_force: 0.0,
                termination: None,
                start: ([0.0; 2], 0.0),
                d_start: 0.0,
                collisions_before: slot.tracker.collisions(),
            });
        }
        for (i, run) in running.iter_mut().enumerate() {
            run.start = self.pose(i);
            run.d_start = self.cost_to_goal(i);
        }
        let physics_steps = (seconds / dt).round() as usize;
        let mut last = self.poses();
        for k in 0..physics_steps {
            for (slot, run) in self.slots.iter_mut().zip(&running) {
                let active = run.termination.is_none();
                let c = k / run.steps_per_control;
                if k % run.steps_per_control == 0 {
                    slot.robot.locomotion.begin_control_step();
                }
                let command = match run.controls.get(c) {
                    Some(&u) if active => u,
                    _ => [0.0, 0.0],
                };
                let v = slot.robot.locomotion.step(command, dt);
                drive(&mut self.world, &slot.robot, v, dt);
            }
            self.world.physics.step();
            let poses = self.poses();
            for (i, (slot, run)) in self.slots.iter_mut().zip(running.iter_mut()).enumerate() {
                slot.contact = contact_force(&self.world, slot.robot.collider, dt);
                let force = slot.contact[0].hypot(slot.contact[1]);
                slot.robot.locomotion.observe_contact(force);
                run.max_force = run.max_force.max(force);
                if run.termination.is_some() {
                    continue;
                }
                let (p, q) = (poses[i].0, last[i].0);
                slot.path_length += ((p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2)).sqrt();
                if (k + 1) % run.steps_per_control != 0 {
                    continue;
                }
                // One control step done: the per-step rewards (docs/METHOD.md §5).
                let body = &self.world.physics.bodies[slot.robot.body];
                let lv = body.linvel();
                let e = &slot.robot.embodiment;
                let goal = slot.episode.goal;
                let outcome = slot.tracker.step(&StepInput {
                    dt: e.control_dt,
                    position: p,
                    speed: f64::from(lv.x).hypot(f64::from(lv.y)),
                    goal_distance: (p[0] - goal[0]).hypot(p[1] - goal[1]),
                    contact_force: run.max_force,
                    root_height: slot.robot.locomotion.root_height(e.body.height),
                });
                run.max_force = 0.0;
                run.terms += outcome.terms;
                run.control_steps += 1;
                run.termination = outcome.termination;
            }
            last = poses;
        }
        let mut results = Vec::with_capacity(self.slots.len());
        for (i, (run, chunk)) in running.into_iter().zip(executed).enumerate() {
            let (p1, yaw1) = self.pose(i);
            let d_end = self.cost_to_goal(i);
            let (p0, yaw0) = run.start;
            // φ's inputs (eq. app_progress_reward): A*-cost progress, whether the displacement
            // points along the initial heading, and the absolute heading change.
            let delta = run.d_start - d_end;
            let forward = (p1[0] - p0[0]) * yaw0.cos() + (p1[1] - p0[1]) * yaw0.sin();
            let dpsi = wrap_angle(yaw1 - yaw0).abs();
            let progress =
                self.config.reward.progress_weight * progress_phi(delta, forward > 0.0, dpsi);
            let slot = &mut self.slots[i];
            let e = &slot.robot.embodiment;
            let reward = macro_reward(run.terms.sum(), progress, e.kappa, run.control_steps);
            let observation = slot
                .observation
                .take()
                .expect("rendered after every reset and step");
            let termination = run.termination;
            results.push(StepResult {
                observation,
                chunk,
                reward,
                terms: run.terms,
                collisions: slot.tracker.collisions() - run.collisions_before,
                progress,
                steps: run.control_steps,
                terminal: termination.is_some(),
                truncated: termination.is_some_and(|t| t.is_truncation()),
                final_state: None,
                end_pose: None,
                termination,
                success: termination == Some(Termination::Arrived),
                path_length: slot.path_length,
                episode: slot.episode.clone(),
            });
        }
        if results.iter().any(|r| r.truncated) {
            self.render_missing();
            for (i, r) in results.iter_mut().enumerate() {
                if r.truncated {
                    r.final_state =
                        self.slots[i]
                            .observation
                            .clone()
                            .map(|observation| FinalState {
                                observation,
                                pose: self.pose(i),
                            });
                }
            }
        }
        let ended: Vec<usize> = (0..results.len())
            .filter(|&i| results[i].terminal)
            .collect();
        for i in ended {
            results[i].end_pose = Some(self.pose(i));
            self.reset(i)?;
        }
        self.render_missing();
        Ok(results)
    }

    fn poses(&self) -> Vec<([f64; 2], f64)> {
        (0..self.slots.len()).map(|i| self.pose(i)).collect()
    }

    /// Renders the observation of every env that has none (after a reset or a step).
    fn render_missing(&mut self) {
        let poses: Vec<([f64; 2], f64)> = self.poses();
        let caster = &self.caster;
        let assets = &self.assets;
        let render = self.config.render_depth;
        let patch = self.config.cost_to_go_patch;
        use rayon::prelude::*;
        self.slots
            .par_iter_mut()
            .zip(poses)
            .filter(|(s, _)| s.observation.is_none())
            .for_each(|(slot, (p, yaw))| {
                let e = &slot.robot.embodiment;
                let camera = DepthCamera::new(e.intrinsics());
                let pose = CameraPose::mounted(&e.body, p[0], p[1], yaw);
                let mut depth = Vec::new();
                if render {
                    depth.resize(camera.intrinsics.pixel_count(), 0.0);
                    // The buffer is sized for the camera and the pose is finite.
                    camera
                        .render(caster, &pose, &mut depth)
                        .expect("depth buffer sized for the camera");
                    if let Some(view) = &mut slot.view {
                        depth = view
                            .observe(&depth, camera.intrinsics, &e.body, p, yaw)
                            .expect("depth buffer sized for the camera");
                    }
                }
                let goal = Frame::new(p, yaw).to_robot(slot.episode.goal);
                let cost_to_go = if patch {
                    let map = &assets[&e.id].map;
                    let field = &slot.progress_field;
                    // The field itself, infinite where the robot does not fit (its grid is
                    // the robot's free space), so such a cell reads as an obstacle, as in the
                    // filtering label (docs/METHOD.md §3, "Privileged input"): the progress
                    // reward's nearest reachable value would read it as the floor beside it.
                    cost_to_go::patch(p, yaw, map.geometry().resolution, |q| {
                        let cell = map.geometry().cell_at(q);
                        cell.and_then(|c| field.cost_at(c)).unwrap_or(f64::INFINITY)
                    })
                } else {
                    Vec::new()
                };
                slot.observation = Some(Observation {
                    depth,
                    width: camera.intrinsics.width,
                    height: camera.intrinsics.height,
                    goal: [goal[0] as f32, goal[1] as f32],
                    embodiment: e.id,
                    cost_to_go,
                });
            });
    }

    fn assets(&mut self, id: RobotId) -> Result<Arc<RobotAssets>, EnvError> {
        if let Some(a) = self.assets.get(&id) {
            return Ok(a.clone());
        }
        let body = Embodiment::builtin(id).body;
        let map = RobotMap::build(&self.spec, body);
        let grid = CostGrid::from_map(&map);
        let config = EpisodeConfig {
            count: self.config.episode_pool,
            ..self.config.episode.clone()
        };
        let seed = self.config.seed ^ (0x9e37_79b9 * (id as u64 + 1));
        let episodes = sample_episodes(&map, &config, seed)?;
        let assets = Arc::new(RobotAssets {
            map,
            grid,
            episodes,
            fields: Mutex::new(HashMap::new()),
        });
        self.assets.insert(id, assets.clone());
        Ok(assets)
    }

    /// A robot body in the shared world: dynamic, roll and pitch locked, sliding on the floor
    /// at a fixed height; it collides with the scene but never with other envs' robots.
    fn spawn(&mut self, embodiment: Arc<Embodiment>, seed: u64) -> Result<Robot, EnvError> {
        let e = &embodiment;
        let [hx, hy] = e.locomotion.collider_half_extents;
        let hz = (e.body.height - e.body.band_min_z) / 2.0;
        let body = self.world.physics.insert_body(
            RigidBodyBuilder::dynamic()
                .translation(Vector::new(0.0, 0.0, body_z(e)))
                .locked_axes(
                    LockedAxes::ROTATION_LOCKED_X
                        | LockedAxes::ROTATION_LOCKED_Y
                        | LockedAxes::TRANSLATION_LOCKED_Z,
                )
                .gravity_scale(0.0)
                .ccd_enabled(true),
        );
        let collider = self.world.physics.insert_collider(
            ColliderBuilder::cuboid(hx as f32, hy as f32, hz as f32)
                .mass(e.mass as f32)
                .friction(0.3)
                .collision_groups(InteractionGroups::new(
                    ROBOT_GROUP,
                    SCENE_GROUP,
                    InteractionTestMode::And,
                )),
            Some(body),
        );
        let mpc = Mpc::new(MpcConfig::for_control_step(e.control_dt, e.mpc_horizon))
            .map_err(|err| EnvError::Config(format!("{}: {err}", e.id)))?;
        Ok(Robot {
            locomotion: Locomotion::new(e.locomotion.clone(), seed),
            embodiment,
            body,
            collider,
            mpc,
        })
    }
}

/// Height of a robot body's centre: its collider spans the height band.
fn body_z(e: &Embodiment) -> f32 {
    ((e.body.band_min_z + e.body.height) / 2.0) as f32
}

/// Pushes the body towards the locomotion's target velocity with at most the drive's force;
/// the yaw rate is imposed directly (legs and wheels turn the body, contacts rarely do).
fn drive(world: &mut SceneWorld, robot: &Robot, v: crate::locomotion::BodyVelocity, dt: f64) {
    let body = &mut world.physics.bodies[robot.body];
    let q = body.rotation();
    let yaw = 2.0 * f64::from(q.z).atan2(f64::from(q.w));
    let target = Frame::new([0.0; 2], yaw).rotate([v.forward, v.lateral]);
    let lv = body.linvel();
    let m = robot.embodiment.mass;
    let mut impulse = [
        m * (target[0] - f64::from(lv.x)),
        m * (target[1] - f64::from(lv.y)),
    ];
    let limit = robot.embodiment.locomotion.max_drive_force * dt;
    let norm = impulse[0].hypot(impulse[1]);
    if norm > limit {
        impulse = [impulse[0] * limit / norm, impulse[1] * limit / norm];
    }
    body.apply_impulse(Vector::new(impulse[0] as f32, impulse[1] as f32, 0.0), true);
    body.set_angvel(Vector::new(0.0, 0.0, v.yaw_rate as f32), true);
}

/// The planar contact force the scene exerted on a robot in the last physics step (N).
fn contact_force(world: &SceneWorld, collider: ColliderHandle, dt: f64) -> [f64; 2] {
    let mut total = Vector::ZERO;
    for pair in world.physics.narrow_phase.contact_pairs_with(collider) {
        // The impulse acts on collider 1 along the manifold normal; flip it so the result
        // is the force the scene exerts on the robot.
        let sign = if pair.collider1 == collider {
            -1.0
        } else {
            1.0
        };
        total += pair.total_impulse() * sign;
    }
    [f64::from(total.x) / dt, f64::from(total.y) / dt]
}

/// The progress field at a point. Off the robot's free space (hugging an obstacle) it is
/// the best free cell within 0.5 m plus the distance to it, so the reward stays defined.
pub(crate) fn field_value(map: &RobotMap, field: &CostToGo, p: [f64; 2]) -> f64 {
    nearest_reachable(map, field, p).map_or(f64::INFINITY, |(_, v)| v)
}

/// The free cell that minimises (cost-to-go + distance) among those reachable from `p`
/// within 0.5 m without crossing an obstacle cell (a thin wall must not leak the cost of
/// the room behind it), and that value.
pub(crate) fn nearest_reachable(
    map: &RobotMap,
    field: &CostToGo,
    p: [f64; 2],
) -> Option<(Cell, f64)> {
    let g = map.geometry();
    let here = g.cell_at(p)?;
    if let Some(v) = field.cost_at(here) {
        return Some((here, v));
    }
    let reach = 0.5 / g.resolution;
    let mut dist = HashMap::from([(here, 0.0f64)]);
    let mut frontier = vec![here];
    let mut best: Option<(Cell, f64)> = None;
    // Breadth-first with exact step lengths; the region is tiny (about 300 cells).
    while let Some((i, j)) = frontier.pop() {
        let d = dist[&(i, j)];
        for (di, dj) in MOVES {
            let (Some(ni), Some(nj)) = (i.checked_add_signed(di), j.checked_add_signed(dj)) else {
                continue;
            };
            if ni >= g.width || nj >= g.height {
                continue;
            }
            let n = (ni, nj);
            let nd = d + if di != 0 && dj != 0 {
                std::f64::consts::SQRT_2
            } else {
                1.0
            };
            if nd > reach
                || map.obstacles.is_occupied(n)
                || dist.get(&n).is_some_and(|&old| old <= nd)
            {
                continue;
            }
            dist.insert(n, nd);
            match field.cost_at(n) {
                Some(v) if best.is_none_or(|(_, b)| v + nd < b) => best = Some((n, v + nd)),
                Some(_) => {}
                None => frontier.push(n),
            }
        }
    }
    best
}

/// An angle in (−π, π].
pub fn wrap_angle(a: f64) -> f64 {
    let t = std::f64::consts::TAU;
    let r = a.rem_euclid(t);
    if r > std::f64::consts::PI { r - t } else { r }
}
