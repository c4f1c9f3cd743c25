//! The oracle: an A*-following chunk generator on the global map with nominal settings, to
//! drive the env in tests and to make pretraining data.

use std::collections::HashMap;

use xnavdp_scenes::astar::{CostGrid, CostToGo};
use xnavdp_scenes::{Cell, RobotId, RobotMap};

use crate::dataset::chunk_label;
use crate::frame::Frame;
use crate::rollout::{EpisodeOutcome, run_first_episodes};
use crate::vec_env::{VecEnv, nearest_reachable};

/// Waypoints per chunk (docs/METHOD.md §1).
pub const CHUNK_LEN: usize = xnavdp_policy::dataset::CHUNK_LEN;
/// Spacing of the oracle's waypoints along the path (m): a chunk covers 2.4 m, more than
/// the 1.5 m a 3 s macro step drives at 0.5 m/s.
pub const SPACING_M: f64 = 0.1;

/// Path points closer than this to the robot are skipped: the robot stands anywhere in its
/// cell, and the cell centre may lie behind it.
const SKIP_M: f64 = 0.2;
/// Beyond this bearing (rad) of the path 0.6 m ahead, the oracle turns before it drives.
const TURN_FIRST: f64 = std::f64::consts::FRAC_PI_4;
/// Shortest reverse manoeuvre when backing out of contact (m).
const BACK_OUT_M: f64 = 0.3;
/// Radius of the turning arc (m): tight, so the turn stays within the robot's clearance.
const TURN_RADIUS: f64 = 0.2;

/// Clearance weight of the oracle's own planner: ten times the paper's 0.1 (docs/METHOD.md §5),
/// so its paths keep to the middle of passages and meet doors square, which 3 s of
/// open-loop tracking needs; the reward keeps the paper's cost.
pub const CLEARANCE_WEIGHT: f64 = 1.0;
/// Cost-to-go fields kept per oracle before the cache is cleared (2.5 MB each on a 40 m
/// hall).
const CACHE: usize = 24;

/// The A*-following expert. It plans on the robot's own map with its own clearance cost
/// and caches one cost-to-go field per goal; use one oracle per [`VecEnv`].
#[derive(Default)]
pub struct Oracle {
    grids: HashMap<RobotId, CostGrid>,
    fields: HashMap<(RobotId, Cell), CostToGo>,
}

impl Oracle {
    pub fn new() -> Oracle {
        Oracle::default()
    }

    /// The next chunk for env `i`: the least-cost path to its goal in the robot frame,
    /// driven forwards; when the path lies far to the side or behind, a tight forward arc
    /// towards it; when the robot is pressed against an obstacle ahead, a short reverse.
    pub fn chunk(&mut self, env: &VecEnv, i: usize) -> Vec<[f64; 2]> {
        let (map, grid, field) = self.plan_inputs(env, i);
        expert_chunk(env, i, map, grid, field)
    }

    /// The filtering-score label ([`chunk_label`], progress read at `reach_m`) of robot-frame
    /// `chunks` driven from env `i`'s pose, on this oracle's cost-to-go field; `None` off the
    /// map.
    pub fn score_chunks(
        &mut self,
        env: &VecEnv,
        i: usize,
        chunks: &[Vec<[f64; 2]>],
        reach_m: Option<f64>,
    ) -> Option<Vec<f32>> {
        let (p, yaw) = env.pose(i);
        let (map, _, field) = self.plan_inputs(env, i);
        chunks
            .iter()
            .map(|c| chunk_label(map, field, p, yaw, c, reach_m))
            .collect()
    }

    /// Env `i`'s map, the oracle's grid for its robot and the cost-to-go field to its goal.
    fn plan_inputs<'a>(
        &'a mut self,
        env: &'a VecEnv,
        i: usize,
    ) -> (&'a RobotMap, &'a CostGrid, &'a CostToGo) {
        let (map, _, progress) = env.planning(i);
        let id = env.embodiment(i).id;
        let goal = progress.goal;
        let grid = self.grids.entry(id).or_insert_with(|| expert_grid(map));
        if self.fields.len() >= CACHE && !self.fields.contains_key(&(id, goal)) {
            self.fields.clear();
        }
        let field = self
            .fields
            .entry((id, goal))
            .or_insert_with(|| CostToGo::from_goal(grid, goal));
        (map, grid, field)
    }
}

/// The oracle's A* grid: the robot's free space with the clearance cost at
/// [`CLEARANCE_WEIGHT`].
pub fn expert_grid(map: &RobotMap) -> CostGrid {
    let mut grid = CostGrid::from_map(map);
    for (c, &clearance) in grid.cost.iter_mut().zip(&map.clearance) {
        *c = (1.0 + CLEARANCE_WEIGHT / (f64::from(clearance) + 1e-3)).clamp(1.0, 1000.0);
    }
    grid
}

/// The expert path from pose `(p, yaw)` in the robot frame, starting at the origin, with
/// the path points closer than [`SKIP_M`] dropped.
pub fn local_path(
    map: &RobotMap,
    grid: &CostGrid,
    field: &CostToGo,
    p: [f64; 2],
    yaw: f64,
) -> Vec<[f64; 2]> {
    let path = descend(map, grid, field, p, CHUNK_LEN as f64 * SPACING_M + 0.5);
    let frame = Frame::new(p, yaw);
    let local = path.into_iter().map(|q| frame.to_robot(q));
    std::iter::once([0.0, 0.0])
        .chain(local.skip_while(|q| q[0].hypot(q[1]) < SKIP_M))
        .collect()
}

/// The chunk along a local path: rounded, then [`CHUNK_LEN`] points at [`SPACING_M`].
pub fn path_chunk(line: &[[f64; 2]]) -> Vec<[f64; 2]> {
    resample(&smooth(line), SPACING_M, CHUNK_LEN)
}

fn expert_chunk(
    env: &VecEnv,
    i: usize,
    map: &RobotMap,
    grid: &CostGrid,
    field: &CostToGo,
) -> Vec<[f64; 2]> {
    let (p, yaw) = env.pose(i);
    let sweep = turn_sweep(env.embodiment(i).locomotion.collider_half_extents);
    expert_chunk_at(map, grid, field, sweep, p, yaw, env.contact_force(i))
}

/// The radius a turning body with these collider half extents sweeps (through its corners).
pub fn turn_sweep([hx, hy]: [f64; 2]) -> f64 {
    0.9 * hx.hypot(hy)
}

/// The oracle's chunk from pose `(p, yaw)` with planar contact force `contact` (world frame,
/// N): what it executes there, and the imitation label of that state. Pressed against an
/// obstacle ahead: a short reverse along the push; the path far to the side or behind: a
/// tight turning arc that stays clear of obstacles by `sweep`; otherwise the path itself.
pub fn expert_chunk_at(
    map: &RobotMap,
    grid: &CostGrid,
    field: &CostToGo,
    sweep: f64,
    p: [f64; 2],
    yaw: f64,
    contact: [f64; 2],
) -> Vec<[f64; 2]> {
    let f = contact;
    let norm = f[0].hypot(f[1]);
    let local = Frame::new(p, yaw).unrotate(f);
    let push = [local[0] / norm.max(1e-9), local[1] / norm.max(1e-9)];
    if norm > 1e-6 && push[0] < -0.5 {
        let dir = push;
        return (1..=CHUNK_LEN)
            .map(|k| {
                let d = BACK_OUT_M * k as f64 / CHUNK_LEN as f64;
                [dir[0] * d, dir[1] * d]
            })
            .collect();
    }
    let line = local_path(map, grid, field, p, yaw);
    if let Some(ahead) = line
        .iter()
        .find(|q| q[0].hypot(q[1]) >= 0.6)
        .or(line.last())
    {
        let bearing = ahead[1].atan2(ahead[0]);
        if bearing.abs() > TURN_FIRST {
            return clear_turn(map, sweep, p, yaw, bearing);
        }
    }
    path_chunk(&line)
}

/// The first turning arc towards `bearing` that stays in free space: forwards on the near
/// side, backwards with the same turn, then the long way round; the near forward arc when
/// none is clear.
fn clear_turn(map: &RobotMap, sweep: f64, p: [f64; 2], yaw: f64, bearing: f64) -> Vec<[f64; 2]> {
    let side = bearing.signum();
    let angle = bearing.abs();
    let long_way = std::f64::consts::TAU - angle;
    let candidates = [
        turning_arc(side, angle, 1.0),
        turning_arc(side, angle, -1.0),
        turning_arc(-side, long_way.min(std::f64::consts::PI), 1.0),
        turning_arc(-side, long_way.min(std::f64::consts::PI), -1.0),
    ];
    let frame = Frame::new(p, yaw);
    let g = map.geometry();
    let clear = |arc: &Vec<[f64; 2]>| {
        arc.iter().all(|&q| {
            g.cell_at(frame.to_world(q))
                .is_some_and(|cell| f64::from(map.clearance_at(cell)) >= sweep)
        })
    };
    candidates
        .iter()
        .find(|arc| clear(arc))
        .unwrap_or(&candidates[0])
        .clone()
}

/// An arc of `TURN_RADIUS` through `angle` that turns the heading left (`side` > 0) or
/// right, driven forwards (`direction` 1) or in reverse (−1).
fn turning_arc(side: f64, angle: f64, direction: f64) -> Vec<[f64; 2]> {
    (1..=CHUNK_LEN)
        .map(|k| {
            let a = angle * k as f64 / CHUNK_LEN as f64;
            [
                direction * TURN_RADIUS * a.sin(),
                direction * side * TURN_RADIUS * (1.0 - a.cos()),
            ]
        })
        .collect()
}

/// Rounds the 45°-staircase of a grid path into a curve a robot can drive at speed: the
/// chunk's desired speed falls with curvature (docs/METHOD.md §2), and a raw grid corner every
/// 0.1 m would cap it near the minimum. Densify to 5 cm, then two passes of a 0.25 m
/// moving average with both ends pinned: enough to round the staircase, little enough not
/// to cut the corners at doors.
fn smooth(line: &[[f64; 2]]) -> Vec<[f64; 2]> {
    let total: f64 = line.windows(2).map(|w| dist(w[0], w[1])).sum();
    let n = (total / 0.05).ceil() as usize;
    if n < 3 {
        return line.to_vec();
    }
    let mut pts = std::iter::once(line[0])
        .chain(resample(line, 0.05, n))
        .collect::<Vec<_>>();
    let half = 2;
    for _ in 0..2 {
        let prev = pts.clone();
        for k in 1..prev.len() - 1 {
            // The window shrinks near the ends so they stay put.
            let h = half.min(k).min(prev.len() - 1 - k);
            let window = &prev[k - h..=k + h];
            let m = window.len() as f64;
            pts[k] = [
                window.iter().map(|q| q[0]).sum::<f64>() / m,
                window.iter().map(|q| q[1]).sum::<f64>() / m,
            ];
        }
    }
    pts
}

/// Follows the cost-to-go field downhill from `p` for about `length` metres: each step
/// moves to the neighbour with the least (step cost + cost-to-go), the A* optimal move.
/// Returns world points (cell centres), ending at the goal when it is near.
pub fn descend(
    map: &RobotMap,
    grid: &CostGrid,
    field: &CostToGo,
    p: [f64; 2],
    length: f64,
) -> Vec<[f64; 2]> {
    let g = map.geometry();
    let Some((mut cell, _)) = nearest_reachable(map, field, p) else {
        return Vec::new();
    };
    let mut out = vec![g.cell_center(cell)];
    let mut travelled = 0.0;
    while cell != field.goal && travelled < length {
        let Some((next, len)) = best_move(grid, field, cell) else {
            break;
        };
        travelled += len * g.resolution;
        cell = next;
        out.push(g.cell_center(cell));
    }
    out
}

/// The optimal move out of `cell`: neighbour and step length in cells.
fn best_move(grid: &CostGrid, field: &CostToGo, cell: Cell) -> Option<(Cell, f64)> {
    let index = grid.index_of(cell)?;
    let mut best: Option<(usize, f64)> = None;
    let mut best_total = f64::INFINITY;
    grid.for_each_move(index, |n, len| {
        let total = grid.cost[n] * len + field.cost[n];
        if total < best_total {
            best_total = total;
            best = Some((n, len));
        }
    });
    best.map(|(n, len)| ((n % grid.width, n / grid.width), len))
}

/// `n` points along a polyline at arc spacing `spacing`, starting one spacing after its first
/// point; if the polyline is shorter, the spacing shrinks so all `n` points are distinct and
/// the last one is its end.
pub fn resample(line: &[[f64; 2]], spacing: f64, n: usize) -> Vec<[f64; 2]> {
    let total: f64 = line.windows(2).map(|w| dist(w[0], w[1])).sum();
    if line.len() < 2 || total < 1e-9 {
        // At the goal: a short straight stub keeps the chunk well-formed.
        return (1..=n).map(|k| [0.002 * k as f64, 0.0]).collect();
    }
    let step = spacing.min(total / n as f64);
    let mut out = Vec::with_capacity(n);
    let (mut seg, mut seg_start) = (0usize, 0.0f64);
    for k in 1..=n {
        let s = (k as f64 * step).min(total);
        while seg + 1 < line.len() - 1 && seg_start + dist(line[seg], line[seg + 1]) < s {
            seg_start += dist(line[seg], line[seg + 1]);
            seg += 1;
        }
        let len = dist(line[seg], line[seg + 1]).max(1e-12);
        let t = ((s - seg_start) / len).clamp(0.0, 1.0);
        let (a, b) = (line[seg], line[seg + 1]);
        out.push([a[0] + (b[0] - a[0]) * t, a[1] + (b[1] - a[1]) * t]);
    }
    out
}

fn dist(a: [f64; 2], b: [f64; 2]) -> f64 {
    (a[0] - b[0]).hypot(a[1] - b[1])
}

/// Summary of oracle episodes through the full stack.
#[derive(Clone, Debug, serde::Serialize)]
pub struct OracleReport {
    pub robot: xnavdp_scenes::RobotId,
    pub split: String,
    pub episodes: usize,
    /// Success rate in [0, 1].
    pub sr: f64,
    /// Success weighted by (geodesic) path length, in [0, 1].
    pub spl: f64,
    /// Mean undiscounted sum of macro rewards per episode.
    pub mean_return: f64,
    /// Mean per-episode sum of each reward term (weight · raw · dt), and of r_prog.
    pub reward_terms: std::collections::BTreeMap<String, f64>,
    pub collisions_per_episode: f64,
    /// Termination causes and their counts.
    pub terminations: std::collections::BTreeMap<String, usize>,
}

/// Runs the oracle in one scene until each of `count` envs has finished one episode, in
/// macro steps of the training protocol.
pub fn run_scene(
    spec: xnavdp_scenes::SceneSpec,
    embodiment: &crate::embodiment::Embodiment,
    count: usize,
    seed: u64,
) -> Result<Vec<EpisodeOutcome>, crate::vec_env::EnvError> {
    let config = crate::vec_env::EnvConfig {
        envs: count,
        render_depth: false,
        seed,
        ..Default::default()
    };
    let mut env = VecEnv::new(spec, config, std::slice::from_ref(embodiment))?;
    let mut oracle = Oracle::new();
    let seconds = env.config().macro_step_s;
    run_first_episodes(&mut env, seconds, |env| {
        Ok((0..env.len()).map(|i| oracle.chunk(env, i)).collect())
    })
}

/// `episodes` oracle episodes spread over the scenes of a split, scenes in parallel.
pub fn evaluate(
    robot: xnavdp_scenes::RobotId,
    split: xnavdp_scenes::split::Split,
    episodes: usize,
    seed: u64,
) -> Result<OracleReport, crate::vec_env::EnvError> {
    use rayon::prelude::*;
    let embodiment = crate::embodiment::Embodiment::builtin(robot);
    let scenes = xnavdp_scenes::split::entries(split);
    // Episode j goes to scene j·S/N (rounded down), so fewer episodes than scenes still
    // cover home and commercial alike.
    let mut per_scene: Vec<(usize, usize)> = Vec::new();
    for j in 0..episodes {
        let k = j * scenes.len() / episodes;
        match per_scene.last_mut() {
            Some((last, n)) if *last == k => *n += 1,
            _ => per_scene.push((k, 1)),
        }
    }
    let outcomes: Vec<Vec<EpisodeOutcome>> = per_scene
        .par_iter()
        .map(|&(k, n)| {
            run_scene(
                scenes[k].generate(),
                &embodiment,
                n,
                seed.wrapping_add(k as u64),
            )
        })
        .collect::<Result<_, _>>()?;
    let all: Vec<EpisodeOutcome> = outcomes.into_iter().flatten().collect();
    let n = all.len().max(1) as f64;
    let mean = |f: &dyn Fn(&EpisodeOutcome) -> f64| all.iter().map(f).sum::<f64>() / n;
    let mut terms = std::collections::BTreeMap::new();
    terms.insert("living".into(), mean(&|o| o.terms.living));
    terms.insert("arrival".into(), mean(&|o| o.terms.arrival));
    terms.insert("collision".into(), mean(&|o| o.terms.collision));
    terms.insert("immobility".into(), mean(&|o| o.terms.immobility));
    terms.insert("stability".into(), mean(&|o| o.terms.stability));
    terms.insert("progress".into(), mean(&|o| o.progress));
    let mut terminations = std::collections::BTreeMap::new();
    for o in &all {
        let key = o
            .termination
            .map_or("none".to_string(), |t| format!("{t:?}").to_lowercase());
        *terminations.entry(key).or_insert(0) += 1;
    }
    Ok(OracleReport {
        robot,
        split: split.as_str().into(),
        episodes: all.len(),
        sr: mean(&|o| f64::from(u8::from(o.success))),
        spl: mean(&|o| o.spl),
        mean_return: mean(&|o| o.ret),
        reward_terms: terms,
        collisions_per_episode: mean(&|o| o.collisions as f64),
        terminations,
    })
}
