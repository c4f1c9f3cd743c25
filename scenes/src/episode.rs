//! Start/goal episodes per scene and robot: both in the robot's free space, connected,
//! geodesic distance in a configured range, with a `hard` tag where the straight line is
//! blocked by a long obstacle or the way to the goal starts away from it (a dead end).

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::SceneError;
use crate::astar::{AStar, CostGrid, CostToGo, GridPath};
use crate::grid::{Cell, RobotMap};

/// How episodes are drawn.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EpisodeConfig {
    /// Episodes per scene and robot.
    pub count: usize,
    /// Geodesic start–goal distance range (m).
    pub min_geodesic_m: f64,
    pub max_geodesic_m: f64,
    /// Fraction of episodes the sampler tries to make `hard`.
    pub hard_fraction: f64,
    /// Goals tried before giving up (each costs one Dijkstra over the map).
    pub max_goals: usize,
}

impl Default for EpisodeConfig {
    fn default() -> Self {
        EpisodeConfig {
            count: 20,
            min_geodesic_m: 3.0,
            max_geodesic_m: 25.0,
            hard_fraction: 0.3,
            max_goals: 200,
        }
    }
}

/// Why an episode is hard.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Hardness {
    /// The straight line is blocked and the shortest path is at least 1.5× longer.
    Detour,
    /// The straight line is blocked and the shortest path's first 1.5 m lead away from the
    /// goal (more than 90° off its bearing): greedy motion runs into a trap.
    DeadEnd,
}

/// One navigation task.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Episode {
    pub start: [f64; 2],
    /// Initial heading (rad, world frame).
    pub start_yaw: f64,
    pub goal: [f64; 2],
    /// Length of the least-cost A* path (m).
    pub geodesic_m: f64,
    pub euclidean_m: f64,
    pub hard: bool,
    pub hardness: Option<Hardness>,
}

/// Samples `config.count` episodes; fails if the map cannot hold that many.
pub fn sample_episodes(
    map: &RobotMap,
    config: &EpisodeConfig,
    seed: u64,
) -> Result<Vec<Episode>, SceneError> {
    if !(config.min_geodesic_m >= 0.0 && config.max_geodesic_m > config.min_geodesic_m) {
        return Err(SceneError::invalid(format!(
            "episode geodesic range [{}, {}] m is empty",
            config.min_geodesic_m, config.max_geodesic_m
        )));
    }
    let g = map.geometry();
    let free: Vec<usize> = (0..g.len()).filter(|&i| map.free[i]).collect();
    if free.is_empty() {
        return Err(SceneError::invalid(format!(
            "{} has no free space",
            map.body.id
        )));
    }
    let grid = CostGrid::from_map(map);
    let mut astar = AStar::new(&grid);
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let want_hard = (config.count as f64 * config.hard_fraction).ceil() as usize;
    let mut episodes: Vec<Episode> = Vec::with_capacity(config.count);
    let mut hard = 0;
    let per_goal = 3;
    for round in 0..config.max_goals {
        // Hard episodes are a target: in the second half of the budget, take what exists.
        let reserve_hard = round < config.max_goals / 2;
        if episodes.len() >= config.count {
            break;
        }
        let goal = g.cell_of_index(free[rng.random_range(0..free.len())]);
        let field = CostToGo::from_goal(&grid, goal);
        let in_range: Vec<usize> = free
            .iter()
            .copied()
            .filter(|&i| {
                let m = field.length_cells[i] * g.resolution;
                m >= config.min_geodesic_m && m <= config.max_geodesic_m
            })
            .collect();
        if in_range.is_empty() {
            continue;
        }
        let mut taken = 0;
        // Look at a handful of starts; while hard ones are short, keep only hard ones.
        for _ in 0..12 {
            if taken == per_goal || episodes.len() >= config.count {
                break;
            }
            let start = g.cell_of_index(in_range[rng.random_range(0..in_range.len())]);
            let yaw = rng.random_range(-std::f64::consts::PI..std::f64::consts::PI);
            let Some(path) = astar.search(&grid, start, goal) else {
                continue;
            };
            let hardness = classify(map, start, goal, &path);
            let need_hard = hard < want_hard;
            let slots_left = config.count - episodes.len();
            if reserve_hard && hardness.is_none() && need_hard && slots_left <= want_hard - hard {
                continue;
            }
            hard += usize::from(hardness.is_some());
            let (s, e) = (g.cell_center(start), g.cell_center(goal));
            episodes.push(Episode {
                start: s,
                start_yaw: yaw,
                goal: e,
                geodesic_m: path.length_cells * g.resolution,
                euclidean_m: ((s[0] - e[0]).powi(2) + (s[1] - e[1]).powi(2)).sqrt(),
                hard: hardness.is_some(),
                hardness,
            });
            taken += 1;
        }
    }
    if episodes.len() < config.count {
        return Err(SceneError::invalid(format!(
            "only {} of {} episodes for {} in range {}..{} m after {} goals",
            episodes.len(),
            config.count,
            map.body.id,
            config.min_geodesic_m,
            config.max_geodesic_m,
            config.max_goals
        )));
    }
    Ok(episodes)
}

/// The hardness of a start–goal pair given its least-cost path.
pub fn classify(map: &RobotMap, start: Cell, goal: Cell, path: &GridPath) -> Option<Hardness> {
    let g = map.geometry();
    let (s, e) = (g.cell_center(start), g.cell_center(goal));
    let euclid = ((s[0] - e[0]).powi(2) + (s[1] - e[1]).powi(2)).sqrt();
    if line_of_sight(map, s, e) {
        return None;
    }
    // The first path point 1.5 m (straight-line) from the start shows where the path heads.
    let ahead = path
        .cells
        .iter()
        .map(|&c| g.cell_center(c))
        .find(|p| (p[0] - s[0]).powi(2) + (p[1] - s[1]).powi(2) >= 1.5 * 1.5);
    if let Some(p) = ahead {
        let dot = (p[0] - s[0]) * (e[0] - s[0]) + (p[1] - s[1]) * (e[1] - s[1]);
        if dot < 0.0 {
            return Some(Hardness::DeadEnd);
        }
    }
    (path.length_cells * g.resolution >= 1.5 * euclid).then_some(Hardness::Detour)
}

/// Whether the straight segment stays in the robot's free space (sampled every 5 cm).
pub fn line_of_sight(map: &RobotMap, a: [f64; 2], b: [f64; 2]) -> bool {
    let g = map.geometry();
    let len = ((b[0] - a[0]).powi(2) + (b[1] - a[1]).powi(2)).sqrt();
    let steps = (len / (g.resolution / 2.0)).ceil().max(1.0) as usize;
    (0..=steps).all(|k| {
        let t = k as f64 / steps as f64;
        g.cell_at([a[0] + (b[0] - a[0]) * t, a[1] + (b[1] - a[1]) * t])
            .is_some_and(|c| map.is_free(c))
    })
}
