//! Imitation data from the oracle, like NavDP's embodiment-blind data (issue 4, docs/METHOD.md,
//! Imitation pretraining): poses along and near expert paths of the nominal robot on the train
//! scenes, the depth image there, the goal in the robot frame, and the label = the expert's next 24
//! waypoints in the robot frame; beside it, scored candidate chunks (the expert's and perturbed
//! ones) that train the filtering score ([`chunk_score`]). Generated in parallel over scenes into
//! the policy's [`Dataset`](xnavdp_policy::dataset::Dataset), which saves itself as safetensors.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use xnavdp_policy::dataset::{Dataset, SCORE_CANDIDATES};
use xnavdp_scenes::astar::CostToGo;
use xnavdp_scenes::camera::{CameraPose, DepthCamera};
use xnavdp_scenes::episode::{EpisodeConfig, sample_episodes};
use xnavdp_scenes::raycast::SceneRaycaster;
use xnavdp_scenes::split::{self, Split};
use xnavdp_scenes::{RobotBody, RobotId, RobotMap, SceneError};

use crate::embodiment::Embodiment;
use crate::frame::Frame;
use crate::locomotion::gaussian;
use crate::oracle::{CHUNK_LEN, descend, expert_chunk_at, expert_grid, turn_sweep};
use crate::progress::{JobCounter, Progress};

/// How the data is drawn.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DatasetConfig {
    pub split: Split,
    /// Use only the first `max_scenes` scenes of the split (all when `None`).
    pub max_scenes: Option<usize>,
    /// The nominal robot (docs/METHOD.md, Imitation pretraining: Dingo only).
    pub robot: RobotId,
    pub episodes_per_scene: usize,
    /// Stop taking a scene's episodes once it has given this many poses (`episodes_per_scene`
    /// is then the cap): a small home then weighs as much as a large commercial floor,
    /// whose paths are several times longer. `None` takes every episode.
    pub poses_per_scene: Option<usize>,
    /// Spacing of sampled poses along each expert path (m).
    pub stride_m: f64,
    /// Gaussian noise on the pose off the path (m) and on the heading off the path tangent
    /// (rad): "near expert paths".
    pub position_noise_m: f64,
    pub heading_noise_rad: f64,
    /// Keep every n-th scene of the split (indices n−1, 2n−1, …) out of the data, for
    /// choosing configurations on train scenes the policy never saw; `None` uses them all.
    pub hold_out_every: Option<usize>,
    /// Camera mount drawn per pose, uniformly in `[low, high]`, instead of the nominal
    /// robot's (docs/METHOD.md, "Camera mounts"): height above the floor (m), pitch down
    /// (degrees), forward offset (m). The oracle, footprint and labels stay the nominal
    /// robot's; only the view changes. `None` keeps the nominal mount.
    pub camera_height_m: Option<[f64; 2]>,
    pub camera_pitch_deg: Option<[f64; 2]>,
    pub camera_forward_m: Option<[f64; 2]>,
    /// Share of the poses that keep the nominal robot's own mount when mount ranges are
    /// set, so the nominal robot's view is not one mount among many.
    pub nominal_mount_share: f64,
    pub seed: u64,
}

impl Default for DatasetConfig {
    fn default() -> Self {
        DatasetConfig {
            split: Split::Train,
            max_scenes: None,
            robot: RobotId::Dingo,
            episodes_per_scene: 8,
            poses_per_scene: None,
            stride_m: 0.5,
            position_noise_m: 0.15,
            heading_noise_rad: 0.5,
            hold_out_every: None,
            camera_height_m: None,
            camera_pitch_deg: None,
            camera_forward_m: None,
            nominal_mount_share: 0.0,
            seed: 0,
        }
    }
}

/// Why the data could not be made.
#[derive(Debug, thiserror::Error)]
pub enum DatasetError {
    #[error(transparent)]
    Scene(#[from] SceneError),
    #[error(transparent)]
    Data(#[from] xnavdp_policy::dataset::DatasetError),
    #[error("data.{field} = {range:?} is not a range [low, high] of finite numbers{extra}")]
    MountRange {
        field: &'static str,
        range: [f64; 2],
        extra: &'static str,
    },
    #[error("data.nominal_mount_share = {0} is not a share in [0, 1]")]
    NominalShare(f64),
    #[error("data.poses_per_scene = 0 leaves every scene out; give a positive count or none")]
    NoPoses,
}

impl DatasetConfig {
    /// Checks the camera-mount ranges and shares.
    pub fn validate(&self) -> Result<(), DatasetError> {
        if !(0.0..=1.0).contains(&self.nominal_mount_share) {
            return Err(DatasetError::NominalShare(self.nominal_mount_share));
        }
        if self.poses_per_scene == Some(0) {
            return Err(DatasetError::NoPoses);
        }
        let ranges = [
            (
                "camera_height_m",
                self.camera_height_m,
                0.05,
                " within 0.05–3 m",
                3.0,
            ),
            (
                "camera_pitch_deg",
                self.camera_pitch_deg,
                -60.0,
                " within ±60°",
                60.0,
            ),
            (
                "camera_forward_m",
                self.camera_forward_m,
                -1.0,
                " within ±1 m",
                1.0,
            ),
        ];
        for (field, range, min, extra, max) in ranges {
            if let Some(r @ [lo, hi]) = range
                && !(lo.is_finite() && hi.is_finite() && min <= lo && lo <= hi && hi <= max)
            {
                return Err(DatasetError::MountRange {
                    field,
                    range: r,
                    extra,
                });
            }
        }
        Ok(())
    }

    /// The camera mount of one pose: the nominal body's, or drawn from the configured
    /// ranges (from an RNG of its own, so poses and labels do not depend on the mounts).
    fn mount(&self, nominal: RobotBody, rng: &mut ChaCha8Rng) -> RobotBody {
        // No draw at share 0, so data made before the share existed is made again unchanged.
        if self.nominal_mount_share > 0.0 && rng.random_bool(self.nominal_mount_share) {
            return nominal;
        }
        let mut draw = |range: Option<[f64; 2]>, value: f64| match range {
            Some([lo, hi]) if lo < hi => rng.random_range(lo..=hi),
            Some([lo, _]) => lo,
            None => value,
        };
        RobotBody {
            camera_height: draw(self.camera_height_m, nominal.camera_height),
            camera_pitch: draw(self.camera_pitch_deg, nominal.camera_pitch.to_degrees())
                .to_radians(),
            camera_forward: draw(self.camera_forward_m, nominal.camera_forward),
            ..nominal
        }
    }

    /// Whether scene `k` of the split is held out of the data.
    fn held_out(&self, k: usize) -> bool {
        self.hold_out_every.is_some_and(|n| n > 0 && k % n == n - 1)
    }

    /// The scenes the data comes from, with their index in the split.
    pub fn data_scenes(&self) -> Vec<(usize, split::SceneEntry)> {
        let mut entries: Vec<_> = split::entries(self.split).into_iter().enumerate().collect();
        entries.truncate(self.max_scenes.unwrap_or(entries.len()));
        entries.retain(|(k, _)| !self.held_out(*k));
        entries
    }

    /// The split's scenes kept out of the data (empty without `hold_out_every`).
    pub fn held_out_scenes(&self) -> Vec<split::SceneEntry> {
        split::entries(self.split)
            .into_iter()
            .enumerate()
            .filter(|(k, _)| self.held_out(*k))
            .map(|(_, e)| e)
            .collect()
    }
}

/// Runs the expert over the split's scenes, scenes in parallel, in a fixed order.
pub fn generate(config: &DatasetConfig) -> Result<Dataset, DatasetError> {
    generate_counted(config, &|_, _| ()).map(|(data, _)| data)
}

/// [`generate`], telling `progress` of each scene done, with the number of poses each
/// scene gave (in the data's order).
pub fn generate_counted(
    config: &DatasetConfig,
    progress: Progress<'_>,
) -> Result<(Dataset, Vec<(split::SceneEntry, usize)>), DatasetError> {
    use rayon::prelude::*;
    config.validate()?;
    let embodiment = Embodiment::builtin(config.robot);
    let scenes = config.data_scenes();
    let counter = JobCounter::new(scenes.len(), progress);
    let parts: Vec<Dataset> = scenes
        .par_iter()
        .map(|(k, e)| {
            let part = scene_samples(
                &e.generate(),
                &embodiment,
                config,
                config.seed.wrapping_add(*k as u64),
            );
            counter.finished_one();
            part
        })
        .collect::<Result<_, _>>()?;
    let camera = embodiment.intrinsics();
    // Plain data serialises.
    let mut all = Dataset::new(camera.width, camera.height);
    all.config = serde_json::to_string(config).expect("config serialises");
    let mut counts = Vec::with_capacity(parts.len());
    for ((_, entry), p) in scenes.into_iter().zip(parts) {
        counts.push((entry, p.len()));
        all.extend(p)?;
    }
    Ok((all, counts))
}

/// Nominal length of a chunk: [`CHUNK_LEN`] waypoints at the expert's 0.1 m spacing.
const CHUNK_REACH_M: f64 = 0.1 * CHUNK_LEN as f64;
/// Margin over the footprint below which a waypoint counts as close to an obstacle.
const NEAR_M: f64 = 0.3;

/// The filtering-score label of a robot-frame `chunk` driven from pose `(p, yaw)` (ours, in
/// the spirit of NavDP's ESDF-based critic labels): the geodesic progress towards the goal up
/// to the last waypoint where the robot fits, over the nominal reach; minus 2 when the chunk
/// enters space the robot does not fit; minus 0.5 × the mean closeness
/// max(0, 1 − margin / 0.3 m) of the waypoints before that. About 1 for a clear expert
/// chunk, negative for one that turns away or collides.
pub fn chunk_score(
    map: &RobotMap,
    field: &CostToGo,
    p: [f64; 2],
    yaw: f64,
    chunk: &[[f64; 2]],
) -> Option<f32> {
    chunk_label(map, field, p, yaw, chunk, None)
}

/// Where a filtering-score label reads a chunk's progress ([`chunk_label`]).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum LabelAt {
    /// At the chunk's end (the expert data's label, [`chunk_score`]).
    #[default]
    ChunkEnd,
    /// One macro step along it at full speed ([`crate::vec_env::EnvConfig::macro_reach_m`]).
    MacroStep,
}

impl LabelAt {
    /// The `reach_m` of [`chunk_label`] for envs configured as `env`.
    pub fn reach_m(self, env: &crate::vec_env::EnvConfig) -> Option<f64> {
        match self {
            LabelAt::ChunkEnd => None,
            LabelAt::MacroStep => Some(env.macro_reach_m()),
        }
    }
}

/// [`chunk_score`] with its progress read where `reach_m` says: `None`, at the chunk's last
/// free waypoint over the nominal reach (the expert data's label); `Some(r)`, at the last free
/// waypoint within arc length `r` over `r` (the part of the chunk one macro step drives at
/// full speed, where the critic probe reads its progress Δ). Safety is read over the whole
/// chunk either way.
pub fn chunk_label(
    map: &RobotMap,
    field: &CostToGo,
    p: [f64; 2],
    yaw: f64,
    chunk: &[[f64; 2]],
    reach_m: Option<f64>,
) -> Option<f32> {
    let g = map.geometry();
    let metres = |cell| field.length_cells_at(cell).map(|l| l * g.resolution);
    let start = metres(g.cell_at(p)?)?;
    let frame = Frame::new(p, yaw);
    Some(label_along(start, chunk, reach_m, |q| {
        let cell = g
            .cell_at(frame.to_world(q))
            .filter(|&cell| map.is_free(cell))?;
        let margin = f64::from(map.clearance_at(cell)) - map.body.footprint_radius;
        Some((metres(cell)?, margin))
    }))
}

/// The rule of [`chunk_label`] for any reading of the world: `at(q)` gives, for a robot-frame
/// waypoint, the distance still to go from it and its margin over the footprint (m), or
/// `None` where the robot does not fit; `start` is the distance to go from the robot. The
/// map gives the privileged label, the depth image a deployable score
/// (docs/METHOD.md, "Depth score").
pub fn label_along(
    start: f64,
    chunk: &[[f64; 2]],
    reach_m: Option<f64>,
    mut at: impl FnMut([f64; 2]) -> Option<(f64, f64)>,
) -> f32 {
    let mut reached = start;
    let mut closeness = 0.0;
    let mut valid = 0usize;
    let mut collided = false;
    let (mut arc, mut last) = (0.0, [0.0, 0.0]);
    for q in chunk {
        arc += (q[0] - last[0]).hypot(q[1] - last[1]);
        last = *q;
        let Some((to_go, margin)) = at(*q) else {
            collided = true;
            break;
        };
        if reach_m.is_none_or(|r| arc <= r) {
            reached = to_go;
        }
        closeness += (1.0 - margin / NEAR_M).max(0.0);
        valid += 1;
    }
    let progress = (start - reached) / reach_m.unwrap_or(CHUNK_REACH_M);
    let near = if valid > 0 {
        closeness / valid as f64
    } else {
        1.0
    };
    (progress - 2.0 * f64::from(u8::from(collided)) - 0.5 * near) as f32
}

/// The expert chunk and [`SCORE_CANDIDATES`] − 1 perturbations of it: turned away by
/// 0.3–1.2 rad, stretched or shrunk (×0.4–1.6, ±0.3 rad), and a constant-curvature arc.
fn score_candidates(expert: &[[f64; 2]], rng: &mut ChaCha8Rng) -> Vec<Vec<[f64; 2]>> {
    let rotate = |chunk: &[[f64; 2]], a: f64, scale: f64| -> Vec<[f64; 2]> {
        let (s, c) = a.sin_cos();
        chunk
            .iter()
            .map(|q| [scale * (c * q[0] - s * q[1]), scale * (s * q[0] + c * q[1])])
            .collect()
    };
    let sign = if rng.random::<bool>() { 1.0 } else { -1.0 };
    let turned = rotate(expert, sign * rng.random_range(0.3..1.2), 1.0);
    let stretched = rotate(
        expert,
        rng.random_range(-0.3..0.3),
        rng.random_range(0.4..1.6),
    );
    let length: f64 = rng.random_range(0.5..CHUNK_REACH_M);
    let kappa: f64 = rng.random_range(-1.5..1.5);
    let arc = (1..=CHUNK_LEN)
        .map(|k| {
            let s = length * k as f64 / CHUNK_LEN as f64;
            if kappa.abs() < 1e-6 {
                [s, 0.0]
            } else {
                [(kappa * s).sin() / kappa, (1.0 - (kappa * s).cos()) / kappa]
            }
        })
        .collect();
    let out = vec![expert.to_vec(), turned, stretched, arc];
    debug_assert_eq!(out.len(), SCORE_CANDIDATES);
    out
}

/// A robot-frame chunk as the dataset stores it (the first [`CHUNK_LEN`] waypoints, f32).
pub fn to_f32(chunk: &[[f64; 2]]) -> [[f32; 2]; CHUNK_LEN] {
    let mut wp = [[0.0f32; 2]; CHUNK_LEN];
    for (dst, src) in wp.iter_mut().zip(chunk) {
        *dst = [src[0] as f32, src[1] as f32];
    }
    wp
}

fn scene_samples(
    spec: &xnavdp_scenes::SceneSpec,
    embodiment: &Embodiment,
    config: &DatasetConfig,
    seed: u64,
) -> Result<Dataset, DatasetError> {
    let map = RobotMap::build(spec, embodiment.body);
    let grid = expert_grid(&map);
    let sweep = turn_sweep(embodiment.locomotion.collider_half_extents);
    let caster = SceneRaycaster::new(spec)?;
    let camera = DepthCamera::new(embodiment.intrinsics());
    let episodes = sample_episodes(
        &map,
        &EpisodeConfig {
            count: config.episodes_per_scene,
            ..EpisodeConfig::default()
        },
        seed,
    )?;
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5eed);
    let mut mounts = ChaCha8Rng::seed_from_u64(seed ^ 0x6d0e17);
    let g = map.geometry();
    let mut out = Dataset::new(camera.intrinsics.width, camera.intrinsics.height);
    let mut image = vec![0.0f32; camera.intrinsics.pixel_count()];
    let enough = |out: &Dataset| config.poses_per_scene.is_some_and(|n| out.len() >= n);
    for episode in &episodes {
        if enough(&out) {
            break;
        }
        let goal = g.require_cell(episode.goal)?;
        let field = CostToGo::from_goal(&grid, goal);
        let path = descend(&map, &grid, &field, episode.start, f64::INFINITY);
        let mut since = f64::INFINITY;
        for w in path.windows(2) {
            since += (w[1][0] - w[0][0]).hypot(w[1][1] - w[0][1]);
            if since < config.stride_m {
                continue;
            }
            since = 0.0;
            let tangent = (w[1][1] - w[0][1]).atan2(w[1][0] - w[0][0]);
            let p = [
                w[0][0] + config.position_noise_m * gaussian(&mut rng),
                w[0][1] + config.position_noise_m * gaussian(&mut rng),
            ];
            let yaw = tangent + config.heading_noise_rad * gaussian(&mut rng);
            // Perturbed poses stay where the robot could stand.
            if !g.cell_at(p).is_some_and(|c| map.is_free(c)) {
                continue;
            }
            // The oracle's own action there (no contact: poses are in free space).
            let label = expert_chunk_at(&map, &grid, &field, sweep, p, yaw, [0.0; 2]);
            let mut scored = Vec::with_capacity(SCORE_CANDIDATES);
            for chunk in score_candidates(&label, &mut rng) {
                match chunk_score(&map, &field, p, yaw, &chunk) {
                    Some(score) => scored.push((to_f32(&chunk), score)),
                    None => break,
                }
            }
            if scored.len() != SCORE_CANDIDATES {
                continue;
            }
            let mount = config.mount(embodiment.body, &mut mounts);
            camera.render(
                &caster,
                &CameraPose::mounted(&mount, p[0], p[1], yaw),
                &mut image,
            )?;
            out.push_depth_m(&image);
            let goal = Frame::new(p, yaw).to_robot(episode.goal);
            out.goals.push([goal[0] as f32, goal[1] as f32]);
            out.waypoints.push(to_f32(&label));
            for (chunk, score) in scored {
                out.candidates.push(chunk);
                out.scores.push(score);
            }
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn small() -> DatasetConfig {
        DatasetConfig {
            max_scenes: Some(2),
            episodes_per_scene: 2,
            seed: 3,
            ..DatasetConfig::default()
        }
    }

    /// A 6 m × 4 m room with a wall across x = 3 m from y = 0 to y = 2.5 m: the way to the
    /// far side goes round its end.
    fn walled_room() -> RobotMap {
        use xnavdp_scenes::{GridGeometry, OccupancyGrid};
        let geometry = GridGeometry {
            origin: [0.0, 0.0],
            resolution: 0.1,
            width: 60,
            height: 40,
        };
        let mut occupied = vec![false; geometry.len()];
        for j in 0..25 {
            occupied[geometry.index((30, j))] = true;
        }
        RobotMap::from_obstacles(OccupancyGrid { geometry, occupied }, RobotId::Dingo.body())
    }

    fn field_to(map: &RobotMap, goal: [f64; 2]) -> (xnavdp_scenes::astar::CostGrid, CostToGo) {
        let grid = expert_grid(map);
        let cell = map.geometry().cell_at(goal).unwrap();
        let field = CostToGo::from_goal(&grid, cell);
        (grid, field)
    }

    fn dingo_sweep() -> f64 {
        let body = Embodiment::builtin(RobotId::Dingo).locomotion;
        turn_sweep(body.collider_half_extents)
    }

    fn arc(kappa: f64) -> Vec<[f64; 2]> {
        (1..=CHUNK_LEN)
            .map(|k| {
                let s = 0.08 * k as f64;
                [(kappa * s).sin() / kappa, (1.0 - (kappa * s).cos()) / kappa]
            })
            .collect()
    }

    #[test]
    fn the_filtering_label_prefers_the_path_to_the_wall_and_the_goal_side_to_the_other() {
        let map = walled_room();
        let (grid, field) = field_to(&map, [5.0, 1.0]);
        let sweep = dingo_sweep();
        // 1.2 m before the wall, facing it: straight on runs into it, the oracle's chunk
        // heads for the wall's open end.
        let (p, yaw) = ([1.8, 1.0], 0.0);
        let straight: Vec<[f64; 2]> = (1..=CHUNK_LEN).map(|k| [0.1 * k as f64, 0.0]).collect();
        let along = expert_chunk_at(&map, &grid, &field, sweep, p, yaw, [0.0; 2]);
        let into_wall = chunk_score(&map, &field, p, yaw, &straight).unwrap();
        let on_path = chunk_score(&map, &field, p, yaw, &along).unwrap();
        assert!(into_wall < -1.5, "into the wall {into_wall}");
        assert!(on_path > into_wall + 2.0, "along the path {on_path}");
        // In the open with the goal to the left: turning left beats turning right.
        let (_, field) = field_to(&map, [1.5, 3.5]);
        let (p, yaw) = ([1.5, 1.0], 0.0);
        let left = chunk_score(&map, &field, p, yaw, &arc(0.8)).unwrap();
        let right = chunk_score(&map, &field, p, yaw, &arc(-0.8)).unwrap();
        assert!(left > right + 0.3, "left {left}, right {right}");
        assert!(chunk_score(&map, &field, [-1.0, 1.0], 0.0, &arc(0.8)).is_none());
    }

    #[test]
    fn the_macro_step_label_reads_progress_where_one_macro_step_ends() {
        let map = walled_room();
        let (_, field) = field_to(&map, [5.5, 3.3]);
        let (p, yaw) = ([0.5, 3.3], 0.0);
        // Out 1.5 m towards the goal and most of the way back, against a short 0.8 m chunk.
        let hook: Vec<[f64; 2]> = (1..=CHUNK_LEN)
            .map(|k| match k {
                ..=15 => [0.1 * k as f64, 0.0],
                _ => [1.5 - 0.13 * (k - 15) as f64, 0.05],
            })
            .collect();
        let short: Vec<[f64; 2]> = (1..=8).map(|k| [0.1 * k as f64, 0.0]).collect();
        let reach = Some(crate::vec_env::EnvConfig::default().macro_reach_m());
        assert_eq!(reach, Some(1.5));
        let label = |c: &[[f64; 2]], at| chunk_label(&map, &field, p, yaw, c, at).unwrap();
        assert!(
            label(&hook, None) < label(&short, None),
            "at the end, the short one"
        );
        assert!(
            label(&hook, reach) > label(&short, reach) + 0.3,
            "a step along, the hook"
        );
        assert_eq!(
            label(&hook, None),
            chunk_score(&map, &field, p, yaw, &hook).unwrap()
        );
        assert_eq!(LabelAt::MacroStep.reach_m(&Default::default()), reach);
        assert_eq!(LabelAt::ChunkEnd.reach_m(&Default::default()), None);
    }

    #[test]
    fn a_pose_off_the_expert_path_is_labelled_with_the_oracles_chunk_from_there() {
        let map = walled_room();
        let (grid, field) = field_to(&map, [5.0, 1.0]);
        let sweep = dingo_sweep();
        let label = |p: [f64; 2], yaw: f64, contact: [f64; 2]| {
            expert_chunk_at(&map, &grid, &field, sweep, p, yaw, contact)
        };
        // Off the path, 0.6 m before the wall and facing it: the label turns left towards
        // the wall's open end instead of driving on into it; the same pose gives the same
        // label.
        let (p, yaw) = ([2.4, 0.6], 0.0);
        let chunk = label(p, yaw, [0.0; 2]);
        assert_eq!(chunk, label(p, yaw, [0.0; 2]));
        assert_eq!(chunk.len(), CHUNK_LEN);
        let end = chunk[CHUNK_LEN - 1];
        assert!(end[1] > 0.2 && end[0] < 0.5, "{end:?}");
        let straight: Vec<[f64; 2]> = (1..=CHUNK_LEN).map(|k| [0.1 * k as f64, 0.0]).collect();
        let turned = chunk_score(&map, &field, p, yaw, &chunk).unwrap();
        assert!(turned > chunk_score(&map, &field, p, yaw, &straight).unwrap() + 1.0);
        // Further back on the same side the path itself is the label, and it gains ground.
        let (p, yaw) = ([1.0, 1.2], 0.6);
        let path = label(p, yaw, [0.0; 2]);
        let gain = chunk_score(&map, &field, p, yaw, &path).unwrap();
        assert!(gain > 0.3, "{gain}: {path:?}");
        // Facing away from the path: a short turning arc, not the path behind the robot.
        let turn = label([1.0, 1.5], std::f64::consts::PI, [0.0; 2]);
        let reach = turn[CHUNK_LEN - 1][0].hypot(turn[CHUNK_LEN - 1][1]);
        assert!(reach < 0.5, "turning arc reaches {reach} m");
        // Pressed against an obstacle ahead (the push points backwards): a reverse.
        let back = label([2.6, 1.0], 0.0, [-50.0, 0.0]);
        assert!(back.iter().all(|q| q[0] < 0.0), "{back:?}");
    }

    #[test]
    fn generation_is_seeded_and_labels_lead_along_the_expert_path() {
        let a = generate(&small()).unwrap();
        assert!(a.len() > 10, "only {} samples", a.len());
        assert_eq!(a, generate(&small()).unwrap());
        let other = generate(&DatasetConfig { seed: 4, ..small() }).unwrap();
        assert_ne!(a.goals, other.goals);
        for wp in &a.waypoints {
            // The first waypoint is near the robot and the chunk heads forwards on average:
            // the pose's heading is the path tangent plus noise.
            assert!(wp[0][0].hypot(wp[0][1]) < 0.5, "{:?}", wp[0]);
            let steps: f32 = wp
                .windows(2)
                .map(|s| (s[1][0] - s[0][0]).hypot(s[1][1] - s[0][1]))
                .sum();
            assert!(steps <= 0.1 * CHUNK_LEN as f32 + 1e-3);
        }
        let forward = a
            .waypoints
            .iter()
            .filter(|wp| wp[CHUNK_LEN - 1][0] > 0.0)
            .count();
        assert!(
            forward * 10 > a.len() * 7,
            "{forward} of {} labels lead forwards",
            a.len()
        );
        // The expert's chunk scores above every perturbation of it on most samples, and
        // colliding candidates exist and score below zero.
        let best = (0..a.len())
            .filter(|&i| {
                let (_, s) = a.scored(i);
                s[1..].iter().all(|&x| s[0] >= x)
            })
            .count();
        assert!(
            best * 10 > a.len() * 6,
            "expert best on {best} of {}",
            a.len()
        );
        assert!(
            a.scores.iter().any(|&s| s < -1.5),
            "some candidates collide"
        );
        assert_eq!(a.candidates.len(), a.len() * SCORE_CANDIDATES);
        let seen = a.depth_mm.iter().filter(|&&d| d > 0).count();
        assert!(seen * 2 > a.depth_mm.len(), "most pixels see something");
    }

    #[test]
    fn camera_mounts_change_the_view_and_nothing_else() {
        let nominal = generate(&small()).unwrap();
        let high = DatasetConfig {
            camera_height_m: Some([1.25, 1.25]),
            ..small()
        };
        let drawn = DatasetConfig {
            camera_height_m: Some([0.35, 1.35]),
            camera_pitch_deg: Some([6.0, 12.0]),
            camera_forward_m: Some([0.05, 0.35]),
            ..small()
        };
        let high_data = generate(&high).unwrap();
        let drawn_data = generate(&drawn).unwrap();
        assert_eq!(drawn_data, generate(&drawn).unwrap());
        for d in [&high_data, &drawn_data] {
            assert_eq!(d.goals, nominal.goals);
            assert_eq!(d.waypoints, nominal.waypoints);
            assert_eq!(d.scores, nominal.scores);
            assert_ne!(d.depth_mm, nominal.depth_mm);
        }
        // Seen from 1.25 m instead of 0.63 m, the floor at the bottom of the image is
        // about twice as far.
        let bottom = |d: &Dataset| {
            let (w, h) = (d.width as usize, d.height as usize);
            let rows = d.depth_mm.chunks(w * h).map(|img| &img[(h - 1) * w..]);
            let (sum, n) = rows
                .flatten()
                .filter(|&&v| v > 0)
                .fold((0.0, 0), |(s, n), &v| (s + f64::from(v), n + 1));
            sum / f64::from(n)
        };
        let ratio = bottom(&high_data) / bottom(&nominal);
        assert!(
            (1.6..2.4).contains(&ratio),
            "bottom-row depth ratio {ratio}"
        );
        for bad in [[1.0, 0.5], [f64::NAN, 1.0], [0.0, 1.0]] {
            let config = DatasetConfig {
                camera_height_m: Some(bad),
                ..small()
            };
            let err = generate(&config).unwrap_err().to_string();
            assert!(err.contains("data.camera_height_m"), "{err}");
        }
        // A nominal share keeps that share of the views the nominal robot's own.
        let images = |d: &Dataset| {
            let n = (d.width * d.height) as usize;
            d.depth_mm
                .chunks(n)
                .map(<[u16]>::to_vec)
                .collect::<Vec<_>>()
        };
        let all_nominal = DatasetConfig {
            nominal_mount_share: 1.0,
            ..drawn.clone()
        };
        assert_eq!(generate(&all_nominal).unwrap().depth_mm, nominal.depth_mm);
        let half = generate(&DatasetConfig {
            nominal_mount_share: 0.5,
            ..drawn.clone()
        })
        .unwrap();
        assert_eq!(half.waypoints, nominal.waypoints);
        let kept = images(&half)
            .iter()
            .zip(images(&nominal))
            .filter(|(a, b)| **a == *b)
            .count();
        assert!(
            kept * 4 > half.len() && kept * 4 < half.len() * 3,
            "{kept} of {} views nominal at share 0.5",
            half.len()
        );
        for bad in [-0.1, 1.5, f64::NAN] {
            let err = generate(&DatasetConfig {
                nominal_mount_share: bad,
                ..drawn.clone()
            })
            .unwrap_err()
            .to_string();
            assert!(err.contains("data.nominal_mount_share"), "{err}");
        }
    }

    #[test]
    fn a_pose_target_takes_each_scenes_first_episodes_until_it_is_met() {
        let all = DatasetConfig {
            episodes_per_scene: 6,
            ..small()
        };
        let (full, full_counts) = generate_counted(&all, &|_, _| ()).unwrap();
        let target = DatasetConfig {
            poses_per_scene: Some(full_counts[0].1 / 3),
            ..all.clone()
        };
        let (part, counts) = generate_counted(&target, &|_, _| ()).unwrap();
        assert_eq!(counts.len(), full_counts.len());
        let mut at = (0, 0);
        for ((entry, n), (_, full_n)) in counts.iter().zip(&full_counts) {
            assert!(
                *n >= full_counts[0].1 / 3 && n < full_n,
                "{}: {n} of {full_n} poses",
                entry.id
            );
            // The same poses, in order: the scene's first episodes.
            assert_eq!(
                part.waypoints[at.0..at.0 + n],
                full.waypoints[at.1..at.1 + n]
            );
            at = (at.0 + n, at.1 + full_n);
        }
        assert_eq!(counts.iter().map(|c| c.1).sum::<usize>(), part.len());
        // It stops at the first episode boundary past the target: exactly the poses of the
        // fewest first episodes that reach it.
        let target_n = full_counts[0].1 / 3;
        let by_episodes: Vec<Vec<usize>> = (1..=6)
            .map(|k| {
                let config = DatasetConfig {
                    episodes_per_scene: k,
                    ..small()
                };
                let (_, c) = generate_counted(&config, &|_, _| ()).unwrap();
                c.into_iter().map(|(_, n)| n).collect()
            })
            .collect();
        for (j, (_, n)) in counts.iter().enumerate() {
            let expected = by_episodes.iter().map(|c| c[j]).find(|&m| m >= target_n);
            assert_eq!(Some(*n), expected, "scene {j}");
        }
        let err = generate(&DatasetConfig {
            poses_per_scene: Some(0),
            ..all
        })
        .unwrap_err()
        .to_string();
        assert!(err.contains("data.poses_per_scene"), "{err}");
    }
}
