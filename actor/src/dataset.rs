//! Imitation data from the oracle, like NavDP's embodiment-blind data (issue 4, REFERENCE §1):
//! poses along and near expert paths of the nominal robot on the train scenes, the depth
//! image there, the goal in the robot frame, and the label = the expert's next 24 waypoints
//! in the robot frame; beside it, scored candidate chunks (the expert's and perturbed ones)
//! that train the filtering score ([`chunk_score`]). Generated in parallel over scenes into the
//! policy's
//! [`Dataset`](xnavdp_policy::dataset::Dataset), which saves itself as safetensors.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use xnavdp_policy::dataset::{Dataset, SCORE_CANDIDATES};
use xnavdp_scenes::astar::CostToGo;
use xnavdp_scenes::camera::{CameraPose, DepthCamera};
use xnavdp_scenes::episode::{EpisodeConfig, sample_episodes};
use xnavdp_scenes::raycast::SceneRaycaster;
use xnavdp_scenes::split::{self, Split};
use xnavdp_scenes::{RobotId, RobotMap, SceneError};

use crate::embodiment::Embodiment;
use crate::locomotion::gaussian;
use crate::oracle::{CHUNK_LEN, descend, expert_grid, local_path, path_chunk};

/// How the data is drawn.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DatasetConfig {
    pub split: Split,
    /// Use only the first `max_scenes` scenes of the split (all when `None`).
    pub max_scenes: Option<usize>,
    /// The nominal robot (REFERENCE: pretraining is Dingo only).
    pub robot: RobotId,
    pub episodes_per_scene: usize,
    /// Spacing of sampled poses along each expert path (m).
    pub stride_m: f64,
    /// Gaussian noise on the pose off the path (m) and on the heading off the path tangent
    /// (rad): "near expert paths".
    pub position_noise_m: f64,
    pub heading_noise_rad: f64,
    pub seed: u64,
}

impl Default for DatasetConfig {
    fn default() -> Self {
        DatasetConfig {
            split: Split::Train,
            max_scenes: None,
            robot: RobotId::Dingo,
            episodes_per_scene: 8,
            stride_m: 0.5,
            position_noise_m: 0.1,
            heading_noise_rad: 0.3,
            seed: 0,
        }
    }
}

/// Why the data could not be made.
#[derive(Debug, thiserror::Error)]
pub enum DatasetError {
    #[error(transparent)]
    Scene(#[from] SceneError),
}

/// Runs the expert over the split's scenes, scenes in parallel, in a fixed order.
pub fn generate(config: &DatasetConfig) -> Result<Dataset, DatasetError> {
    use rayon::prelude::*;
    let embodiment = Embodiment::builtin(config.robot);
    let mut entries = split::entries(config.split);
    entries.truncate(config.max_scenes.unwrap_or(entries.len()));
    let parts: Vec<Dataset> = entries
        .par_iter()
        .enumerate()
        .map(|(k, e)| {
            scene_samples(
                &e.generate(),
                &embodiment,
                config,
                config.seed.wrapping_add(k as u64),
            )
        })
        .collect::<Result<_, _>>()?;
    let camera = embodiment.intrinsics();
    // Plain data serialises.
    let mut all = Dataset::new(camera.width, camera.height);
    all.config = serde_json::to_string(config).expect("config serialises");
    for p in parts {
        all.extend(p);
    }
    Ok(all)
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
    let g = map.geometry();
    let metres = |cell| field.length_cells_at(cell).map(|l| l * g.resolution);
    let start = metres(g.cell_at(p)?)?;
    let (s, c) = yaw.sin_cos();
    let mut reached = start;
    let mut closeness = 0.0;
    let mut valid = 0usize;
    let mut collided = false;
    for q in chunk {
        let world = [p[0] + c * q[0] - s * q[1], p[1] + s * q[0] + c * q[1]];
        let Some(cell) = g.cell_at(world).filter(|&cell| map.is_free(cell)) else {
            collided = true;
            break;
        };
        let Some(l) = metres(cell) else {
            collided = true;
            break;
        };
        reached = l;
        let margin = f64::from(map.clearance_at(cell)) - map.body.footprint_radius;
        closeness += (1.0 - margin / NEAR_M).max(0.0);
        valid += 1;
    }
    let progress = (start - reached) / CHUNK_REACH_M;
    let near = if valid > 0 {
        closeness / valid as f64
    } else {
        1.0
    };
    Some((progress - 2.0 * f64::from(u8::from(collided)) - 0.5 * near) as f32)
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

fn to_f32(chunk: &[[f64; 2]]) -> [[f32; 2]; CHUNK_LEN] {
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
    let g = map.geometry();
    let mut out = Dataset::new(camera.intrinsics.width, camera.intrinsics.height);
    let mut image = vec![0.0f32; camera.intrinsics.pixel_count()];
    for episode in &episodes {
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
            let label = path_chunk(&local_path(&map, &grid, &field, p, yaw));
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
            camera.render(
                &caster,
                &CameraPose::mounted(&embodiment.body, p[0], p[1], yaw),
                &mut image,
            )?;
            out.depth_mm.extend(
                image
                    .iter()
                    .map(|&d| (d * 1000.0).round().clamp(0.0, 65535.0) as u16),
            );
            let (s, c) = yaw.sin_cos();
            let (dx, dy) = (episode.goal[0] - p[0], episode.goal[1] - p[1]);
            out.goals
                .push([(c * dx + s * dy) as f32, (-s * dx + c * dy) as f32]);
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
}
