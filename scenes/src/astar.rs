//! A* with the paper's clearance cost on the robot's 0.1 m grid.
//!
//! Moves are 8-connected without corner cutting: a diagonal step needs both orthogonal
//! neighbours passable, so a path never squeezes between two diagonal obstacles. Entering a
//! cell costs [`cell_cost`] of its clearance times the step length in cells, which keeps paths
//! away from walls. Every cell cost is at least 1, so the octile distance is an admissible and
//! consistent heuristic.
//!
//! The move relation is symmetric (the corners of `a → b` are those of `b → a`), so
//! [`CostToGo`] runs Dijkstra from the goal over the same moves, charging the cost of the cell
//! being left towards the goal.

use std::cmp::Ordering;
use std::collections::BinaryHeap;
use std::f64::consts::SQRT_2;

use crate::SceneError;
use crate::grid::{Cell, GridGeometry, RobotMap};

/// The cost cap; with non-negative clearance the cost never exceeds 101, so the cap only
/// guards against nonsense input.
const MAX_CELL_COST: f64 = 1000.0;

/// Cost of entering a cell with this clearance: `clip(1 + 0.1 / (clearance + 1e-3), 1, 1000)`.
/// The 8-connected moves, orthogonal first, in the order searches try them.
pub const MOVES: [(isize, isize); 8] = [
    (1, 0),
    (0, 1),
    (-1, 0),
    (0, -1),
    (1, 1),
    (-1, 1),
    (-1, -1),
    (1, -1),
];

pub fn cell_cost(clearance_m: f32) -> f64 {
    let raw = 1.0 + 0.1 / (f64::from(clearance_m) + 1e-3);
    // A NaN clearance must not poison the search; `clamp` would pass it through.
    if raw.is_nan() {
        1.0
    } else {
        raw.clamp(1.0, MAX_CELL_COST)
    }
}

/// What the planners read: which cells can be entered and what entering each one costs.
///
/// Row-major like the maps (`j * width + i`). Costs must be at least 1 (as [`cell_cost`]
/// guarantees) or the octile heuristic overestimates and A* may return a costlier path.
#[derive(Clone, Debug, PartialEq)]
pub struct CostGrid {
    pub width: usize,
    pub height: usize,
    pub passable: Vec<bool>,
    pub cost: Vec<f64>,
}

impl CostGrid {
    /// The robot's free space with the paper's clearance cost.
    pub fn from_map(map: &RobotMap) -> CostGrid {
        let g = map.geometry();
        CostGrid {
            width: g.width,
            height: g.height,
            passable: map.free.clone(),
            cost: map.clearance.iter().map(|&c| cell_cost(c)).collect(),
        }
    }

    pub fn len(&self) -> usize {
        self.width * self.height
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The index of a cell, if it is on the grid.
    pub fn index_of(&self, (i, j): Cell) -> Option<usize> {
        (i < self.width && j < self.height).then_some(j * self.width + i)
    }

    pub fn is_passable(&self, cell: Cell) -> bool {
        self.index_of(cell).is_some_and(|k| self.passable[k])
    }

    fn check_shape(&self) {
        assert!(
            self.passable.len() == self.len() && self.cost.len() == self.len(),
            "cost grid is {} x {} but has {} passable flags and {} costs",
            self.width,
            self.height,
            self.passable.len(),
            self.cost.len()
        );
    }

    /// Calls `visit(neighbour index, step_length)` for every legal move out of a passable
    /// cell, in a fixed order so that searches break ties the same way every time.
    pub fn for_each_move(&self, index: usize, mut visit: impl FnMut(usize, f64)) {
        let (w, h) = (self.width, self.height);
        let (i, j) = (index % w, index / w);
        for (di, dj) in MOVES {
            let (Some(ni), Some(nj)) = (i.checked_add_signed(di), j.checked_add_signed(dj)) else {
                continue;
            };
            if ni >= w || nj >= h {
                continue;
            }
            let n = nj * w + ni;
            if !self.passable[n] {
                continue;
            }
            let step = if di != 0 && dj != 0 {
                if !self.passable[j * w + ni] || !self.passable[nj * w + i] {
                    continue;
                }
                SQRT_2
            } else {
                1.0
            };
            visit(n, step);
        }
    }
}

/// A path on the grid, start to goal inclusive.
#[derive(Clone, Debug, PartialEq)]
pub struct GridPath {
    pub cells: Vec<Cell>,
    /// Sum of entry costs times step lengths; the start cell costs nothing.
    pub cost: f64,
    /// Sum of step lengths (1 or √2), in cells.
    pub length_cells: f64,
}

/// A heap entry; `BinaryHeap` is a max-heap, so the order is reversed to pop the lowest `f`.
/// Ties go to the larger `g` (nearer the goal, fewer expansions), then the lower index, so
/// the search is deterministic.
#[derive(Clone, Copy, Debug)]
struct Open {
    f: f64,
    g: f64,
    index: usize,
}

impl Ord for Open {
    fn cmp(&self, other: &Self) -> Ordering {
        other
            .f
            .total_cmp(&self.f)
            .then_with(|| self.g.total_cmp(&other.g))
            .then_with(|| other.index.cmp(&self.index))
    }
}

impl PartialOrd for Open {
    fn partial_cmp(&self, other: &Self) -> Option<Ordering> {
        Some(self.cmp(other))
    }
}

impl PartialEq for Open {
    fn eq(&self, other: &Self) -> bool {
        self.cmp(other) == Ordering::Equal
    }
}

impl Eq for Open {}

/// Octile distance in cells, the exact path length on an empty 8-connected grid.
fn octile(a: usize, b: usize, width: usize) -> f64 {
    let dx = (a % width).abs_diff(b % width) as f64;
    let dy = (a / width).abs_diff(b / width) as f64;
    dx.max(dy) + (SQRT_2 - 1.0) * dx.min(dy)
}

/// A reusable A* searcher. Its buffers are stamped with a query generation instead of being
/// cleared, so a query costs only the cells it touches, not the size of the map.
#[derive(Clone, Debug)]
pub struct AStar {
    g: Vec<f64>,
    parent: Vec<usize>,
    /// `g` and `parent` of a cell are valid only when its stamp is the current generation.
    seen: Vec<u32>,
    closed: Vec<u32>,
    generation: u32,
    heap: BinaryHeap<Open>,
}

impl AStar {
    /// A searcher sized for `grid`; it grows by itself if later given a larger grid.
    pub fn new(grid: &CostGrid) -> AStar {
        let n = grid.len();
        AStar {
            g: vec![0.0; n],
            parent: vec![0; n],
            seen: vec![0; n],
            closed: vec![0; n],
            generation: 0,
            heap: BinaryHeap::new(),
        }
    }

    /// Starts a query over `n` cells.
    fn begin(&mut self, n: usize) {
        if self.seen.len() < n {
            self.g.resize(n, 0.0);
            self.parent.resize(n, 0);
            self.seen.resize(n, 0);
            self.closed.resize(n, 0);
        }
        if self.generation == u32::MAX {
            // Once every 4 billion queries the stamps would wrap and old ones look current.
            self.seen.fill(0);
            self.closed.fill(0);
            self.generation = 0;
        }
        self.generation += 1;
        self.heap.clear();
    }

    /// The cheapest path from `start` to `goal`, or `None` when either is off the grid,
    /// impassable, or they are not connected.
    ///
    /// # Panics
    ///
    /// If the grid's vectors do not have `width * height` entries.
    pub fn search(&mut self, grid: &CostGrid, start: Cell, goal: Cell) -> Option<GridPath> {
        grid.check_shape();
        let s = grid.index_of(start)?;
        let t = grid.index_of(goal)?;
        if !grid.passable[s] || !grid.passable[t] {
            return None;
        }
        self.begin(grid.len());
        let generation = self.generation;
        self.g[s] = 0.0;
        self.parent[s] = s;
        self.seen[s] = generation;
        self.heap.push(Open {
            f: octile(s, t, grid.width),
            g: 0.0,
            index: s,
        });

        while let Some(Open { g, index, .. }) = self.heap.pop() {
            if self.closed[index] == generation {
                continue;
            }
            self.closed[index] = generation;
            if index == t {
                return Some(self.path(grid, s, t));
            }
            let Self {
                g: gs,
                parent,
                seen,
                closed,
                heap,
                ..
            } = self;
            grid.for_each_move(index, |n, step| {
                if closed[n] == generation {
                    return;
                }
                let ng = g + grid.cost[n] * step;
                if seen[n] != generation || ng < gs[n] {
                    seen[n] = generation;
                    gs[n] = ng;
                    parent[n] = index;
                    heap.push(Open {
                        f: ng + octile(n, t, grid.width),
                        g: ng,
                        index: n,
                    });
                }
            });
        }
        None
    }

    fn path(&self, grid: &CostGrid, s: usize, t: usize) -> GridPath {
        let mut indices = vec![t];
        let mut k = t;
        while k != s {
            k = self.parent[k];
            indices.push(k);
        }
        indices.reverse();
        let cells: Vec<Cell> = indices
            .iter()
            .map(|&k| (k % grid.width, k / grid.width))
            .collect();
        let length_cells = cells
            .windows(2)
            .map(|w| {
                if w[0].0 != w[1].0 && w[0].1 != w[1].1 {
                    SQRT_2
                } else {
                    1.0
                }
            })
            .sum();
        GridPath {
            cells,
            cost: self.g[t],
            length_cells,
        }
    }
}

/// Cost and length of the cheapest path from every cell to one goal, for progress rewards
/// and geodesic distances without a search per query.
#[derive(Clone, Debug, PartialEq)]
pub struct CostToGo {
    pub goal: Cell,
    pub width: usize,
    pub height: usize,
    /// What A* from each cell to the goal would cost; `INFINITY` where the goal is unreachable.
    pub cost: Vec<f64>,
    /// Length in cells of that cheapest path (geodesic metres = this × resolution).
    pub length_cells: Vec<f64>,
}

impl CostToGo {
    /// Dijkstra from the goal. An off-grid or impassable goal leaves everything unreachable.
    ///
    /// # Panics
    ///
    /// If the grid's vectors do not have `width * height` entries.
    pub fn from_goal(grid: &CostGrid, goal: Cell) -> CostToGo {
        grid.check_shape();
        let n = grid.len();
        let mut cost = vec![f64::INFINITY; n];
        let mut length_cells = vec![f64::INFINITY; n];
        if let Some(t) = grid.index_of(goal).filter(|&t| grid.passable[t]) {
            let mut done = vec![false; n];
            let mut heap = BinaryHeap::new();
            cost[t] = 0.0;
            length_cells[t] = 0.0;
            heap.push(Open {
                f: 0.0,
                g: 0.0,
                index: t,
            });
            while let Some(Open { g, index, .. }) = heap.pop() {
                if std::mem::replace(&mut done[index], true) {
                    continue;
                }
                // Stepping from a neighbour into `index` costs what entering `index` costs.
                let entry = grid.cost[index];
                let length = length_cells[index];
                grid.for_each_move(index, |m, step| {
                    let c = g + entry * step;
                    if !done[m] && c < cost[m] {
                        cost[m] = c;
                        length_cells[m] = length + step;
                        heap.push(Open {
                            f: c,
                            g: c,
                            index: m,
                        });
                    }
                });
            }
        }
        CostToGo {
            goal,
            width: grid.width,
            height: grid.height,
            cost,
            length_cells,
        }
    }

    fn index_of(&self, (i, j): Cell) -> Option<usize> {
        (i < self.width && j < self.height).then_some(j * self.width + i)
    }

    /// The cost to go from `cell`, or `None` when it is off the grid or cannot reach the goal.
    pub fn cost_at(&self, cell: Cell) -> Option<f64> {
        let c = self.cost[self.index_of(cell)?];
        c.is_finite().then_some(c)
    }

    /// The length in cells of the cheapest path from `cell`, under the same conditions.
    pub fn length_cells_at(&self, cell: Cell) -> Option<f64> {
        let l = self.length_cells[self.index_of(cell)?];
        l.is_finite().then_some(l)
    }
}

/// A planned path in world coordinates.
#[derive(Clone, Debug, PartialEq)]
pub struct WorldPath {
    pub cost: f64,
    pub length_m: f64,
    /// Cell centres (m), start to goal.
    pub path: Vec<[f64; 2]>,
}

impl WorldPath {
    pub fn from_grid(path: &GridPath, geometry: &GridGeometry) -> WorldPath {
        WorldPath {
            cost: path.cost,
            length_m: path.length_cells * geometry.resolution,
            path: path
                .cells
                .iter()
                .map(|&c| geometry.cell_center(c))
                .collect(),
        }
    }
}

/// Plans between two world points on the robot's map, with errors that say what is wrong.
///
/// Builds the cost grid and the searcher on every call; for many queries on one map keep a
/// [`CostGrid`] and an [`AStar`] instead.
pub fn plan(map: &RobotMap, from: [f64; 2], to: [f64; 2]) -> Result<WorldPath, SceneError> {
    let geometry = map.geometry();
    let start = geometry.require_cell(from)?;
    let goal = geometry.require_cell(to)?;
    for (point, cell) in [(from, start), (to, goal)] {
        if !map.is_free(cell) {
            return Err(SceneError::NotFree {
                point,
                robot: map.body.id,
                clearance: map.clearance_at(cell),
                radius: map.body.footprint_radius,
            });
        }
    }
    let grid = CostGrid::from_map(map);
    let path = AStar::new(&grid)
        .search(&grid, start, goal)
        .ok_or(SceneError::Unreachable {
            robot: map.body.id,
            from,
            to,
        })?;
    Ok(WorldPath::from_grid(&path, &geometry))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::grid::OccupancyGrid;
    use crate::robot::RobotId;
    use proptest::prelude::*;

    /// Textbook Dijkstra over an explicit edge list, written independently of the planner.
    fn reference_cost(grid: &CostGrid, start: Cell, goal: Cell) -> Option<f64> {
        let (w, h) = (grid.width as i64, grid.height as i64);
        let ok = |i: i64, j: i64| {
            i >= 0 && j >= 0 && i < w && j < h && grid.passable[(j * w + i) as usize]
        };
        let (si, sj) = (start.0 as i64, start.1 as i64);
        let (gi, gj) = (goal.0 as i64, goal.1 as i64);
        if !ok(si, sj) || !ok(gi, gj) {
            return None;
        }
        let n = grid.len();
        let mut dist = vec![f64::INFINITY; n];
        let mut done = vec![false; n];
        dist[(sj * w + si) as usize] = 0.0;
        loop {
            // O(n²) selection of the closest unfinished cell: slow and obviously right.
            let mut best: Option<usize> = None;
            for k in 0..n {
                if !done[k] && dist[k].is_finite() && best.is_none_or(|b| dist[k] < dist[b]) {
                    best = Some(k);
                }
            }
            let Some(u) = best else { break };
            done[u] = true;
            let (ui, uj) = ((u % grid.width) as i64, (u / grid.width) as i64);
            for di in -1..=1 {
                for dj in -1..=1 {
                    let (vi, vj) = (ui + di, uj + dj);
                    if (di, dj) == (0, 0) || !ok(vi, vj) {
                        continue;
                    }
                    let diagonal = di != 0 && dj != 0;
                    if diagonal && !(ok(ui + di, uj) && ok(ui, uj + dj)) {
                        continue;
                    }
                    let v = (vj * w + vi) as usize;
                    let step = if diagonal { 2f64.sqrt() } else { 1.0 };
                    dist[v] = dist[v].min(dist[u] + grid.cost[v] * step);
                }
            }
        }
        let d = dist[(gj * w + gi) as usize];
        d.is_finite().then_some(d)
    }

    fn close(a: f64, b: f64) -> bool {
        (a - b).abs() <= 1e-9 * b.abs().max(1.0)
    }

    /// Checks the path's shape and that its own cost and length add up to what it reports.
    fn check_path(grid: &CostGrid, path: &GridPath, start: Cell, goal: Cell) {
        assert_eq!(path.cells.first(), Some(&start));
        assert_eq!(path.cells.last(), Some(&goal));
        assert!(path.cells.iter().all(|&c| grid.is_passable(c)));
        let (mut cost, mut length) = (0.0, 0.0);
        for w in path.cells.windows(2) {
            let (a, b) = (w[0], w[1]);
            let (di, dj) = (a.0.abs_diff(b.0), a.1.abs_diff(b.1));
            assert!(
                di <= 1 && dj <= 1 && di + dj > 0,
                "{a:?} -> {b:?} is not a move"
            );
            let step = if di == 1 && dj == 1 {
                assert!(
                    grid.is_passable((b.0, a.1)) && grid.is_passable((a.0, b.1)),
                    "{a:?} -> {b:?} cuts a corner"
                );
                SQRT_2
            } else {
                1.0
            };
            cost += grid.cost[grid.index_of(b).unwrap()] * step;
            length += step;
        }
        assert!(
            close(cost, path.cost),
            "summed {cost} vs reported {}",
            path.cost
        );
        assert!(close(length, path.length_cells));
    }

    fn uniform(width: usize, height: usize, blocked: &[Cell]) -> CostGrid {
        let mut passable = vec![true; width * height];
        for &(i, j) in blocked {
            passable[j * width + i] = false;
        }
        CostGrid {
            width,
            height,
            passable,
            cost: vec![1.0; width * height],
        }
    }

    fn random_case() -> impl Strategy<Value = (CostGrid, Vec<(Cell, Cell)>)> {
        (1usize..=30, 1usize..=30, 0.3f64..=1.0).prop_flat_map(|(w, h, open)| {
            let cells =
                proptest::collection::vec((proptest::bool::weighted(open), 1.0f64..=50.0), w * h);
            let pairs = proptest::collection::vec(((0..w, 0..h), (0..w, 0..h)), 1..6);
            (cells, pairs).prop_map(move |(cells, pairs)| {
                let (passable, cost) = cells.into_iter().unzip();
                let grid = CostGrid {
                    width: w,
                    height: h,
                    passable,
                    cost,
                };
                (grid, pairs)
            })
        })
    }

    proptest! {
        #[test]
        fn astar_matches_dijkstra_and_cost_to_go((grid, pairs) in random_case()) {
            // One searcher for every query, so stale scratch from earlier ones would show.
            let mut astar = AStar::new(&grid);
            for (start, goal) in pairs {
                let found = astar.search(&grid, start, goal);
                let reference = reference_cost(&grid, start, goal);
                let to_go = CostToGo::from_goal(&grid, goal);
                match (&found, reference) {
                    (None, None) => prop_assert_eq!(to_go.cost_at(start), None),
                    (Some(path), Some(best)) => {
                        prop_assert!(close(path.cost, best), "A* {} vs Dijkstra {best}", path.cost);
                        let c = to_go.cost_at(start);
                        prop_assert!(c.is_some_and(|c| close(c, best)), "to-go {c:?} vs {best}");
                        check_path(&grid, path, start, goal);
                    }
                    _ => prop_assert!(false, "A* {found:?} vs Dijkstra {reference:?}"),
                }
                // The stored length belongs to a cheapest path: some move out of `start`
                // lands where both cost and length continue exactly.
                if let (Some(c), Some(l)) = (to_go.cost_at(start), to_go.length_cells_at(start)) {
                    if start == goal {
                        prop_assert_eq!((c, l), (0.0, 0.0));
                    } else {
                        let s = grid.index_of(start).unwrap();
                        let mut consistent = false;
                        grid.for_each_move(s, |n, step| {
                            consistent |= to_go.cost[n] + grid.cost[n] * step == c
                                && to_go.length_cells[n] + step == l;
                        });
                        prop_assert!(consistent);
                    }
                }
            }
        }
    }

    #[test]
    fn wall_with_gap_forces_detour() {
        // A wall down column 3 with a gap in the top row.
        let wall: Vec<Cell> = (0..6).map(|j| (3, j)).collect();
        let grid = uniform(7, 7, &wall);
        let path = AStar::new(&grid).search(&grid, (1, 3), (5, 3)).unwrap();
        check_path(&grid, &path, (1, 3), (5, 3));
        assert!(path.cells.contains(&(3, 6)));
        // Up to the gap (2 + √2, the last step straight since (3, 5) is wall), through it (2),
        // and down again (2 + √2).
        let expected = 6.0 + 2.0 * SQRT_2;
        assert!(close(path.cost, expected), "{}", path.cost);
        assert!(close(path.length_cells, expected));
        let to_go = CostToGo::from_goal(&grid, (5, 3));
        assert!(close(to_go.cost_at((1, 3)).unwrap(), expected));
        assert!(close(to_go.length_cells_at((1, 3)).unwrap(), expected));
    }

    #[test]
    fn corner_cutting_is_refused() {
        // (1, 0) blocked: the diagonal (0, 0) -> (1, 1) would clip it.
        let grid = uniform(3, 3, &[(1, 0)]);
        let path = AStar::new(&grid).search(&grid, (0, 0), (1, 1)).unwrap();
        assert_eq!(path.cells, vec![(0, 0), (0, 1), (1, 1)]);
        assert_eq!(path.cost, 2.0);

        // Both corners blocked: (0, 0) has no legal move at all.
        let grid = uniform(3, 3, &[(1, 0), (0, 1)]);
        assert_eq!(AStar::new(&grid).search(&grid, (0, 0), (1, 1)), None);
        assert_eq!(CostToGo::from_goal(&grid, (1, 1)).cost_at((0, 0)), None);
    }

    #[test]
    fn degenerate_queries() {
        let grid = uniform(4, 3, &[(2, 2)]);
        let mut astar = AStar::new(&grid);
        let here = astar.search(&grid, (1, 1), (1, 1)).unwrap();
        assert_eq!(
            (here.cells, here.cost, here.length_cells),
            (vec![(1, 1)], 0.0, 0.0)
        );
        assert_eq!(astar.search(&grid, (0, 0), (2, 2)), None);
        assert_eq!(astar.search(&grid, (0, 0), (4, 0)), None);
        assert_eq!(astar.search(&grid, (0, 3), (0, 0)), None);
        let to_go = CostToGo::from_goal(&grid, (9, 9));
        assert!(to_go.cost.iter().all(|c| c.is_infinite()));
        assert_eq!(to_go.cost_at((9, 9)), None);
    }

    #[test]
    fn generation_wrap_forgets_old_queries() {
        let grid = uniform(5, 5, &[(2, 1), (2, 2), (2, 3)]);
        let mut astar = AStar::new(&grid);
        let before = astar.search(&grid, (0, 2), (4, 2)).unwrap();
        astar.generation = u32::MAX - 1;
        for _ in 0..3 {
            assert_eq!(astar.search(&grid, (0, 2), (4, 2)).as_ref(), Some(&before));
        }
        // A larger grid grows the buffers.
        let big = uniform(9, 9, &[]);
        let path = astar.search(&big, (0, 0), (8, 8)).unwrap();
        assert!(close(path.cost, 8.0 * SQRT_2));
    }

    #[test]
    fn cell_cost_follows_the_paper() {
        assert!((cell_cost(0.0) - 101.0).abs() < 1e-9);
        assert!((cell_cost(0.1) - (1.0 + 0.1 / 0.101)).abs() < 1e-6);
        assert!((cell_cost(0.1) - 1.99).abs() < 1e-3);
        assert!((cell_cost(1e6) - 1.0).abs() < 1e-6);
        assert_eq!(cell_cost(f32::INFINITY), 1.0);
        // Clearance is never negative, but the clip holds for any input.
        assert_eq!(cell_cost(-9.5e-4), MAX_CELL_COST);
        assert_eq!(cell_cost(-1.0), 1.0);
        assert_eq!(cell_cost(f32::NAN), 1.0);
    }

    /// A 3 m x 2 m room at the origin with a 0.1 m wall across x = 1.5 m open above y = 1.2.
    fn room() -> RobotMap {
        let geometry = GridGeometry {
            origin: [0.0, 0.0],
            resolution: 0.1,
            width: 30,
            height: 20,
        };
        let mut occupied = vec![false; geometry.len()];
        for j in 0..12 {
            occupied[geometry.index((15, j))] = true;
        }
        RobotMap::from_obstacles(OccupancyGrid { geometry, occupied }, RobotId::Go2.body())
    }

    #[test]
    fn plan_finds_paths_and_explains_failures() {
        let map = room();
        let path = plan(&map, [0.75, 0.45], [2.25, 0.45]).unwrap();
        let g = map.geometry();
        assert_eq!(path.path.first(), Some(&g.cell_center((7, 4))));
        assert_eq!(path.path.last(), Some(&g.cell_center((22, 4))));
        // It must go round the wall end near y = 1.2 m and back down.
        assert!(path.path.iter().any(|p| p[1] > 1.2));
        assert!(path.length_m > 2.5, "{}", path.length_m);
        assert!(path.cost > path.length_m / 0.1);

        assert!(matches!(
            plan(&map, [-0.1, 0.5], [2.25, 0.45]),
            Err(SceneError::OffMap { .. })
        ));
        assert!(matches!(
            plan(&map, [0.75, 0.45], [2.25, 2.05]),
            Err(SceneError::OffMap { .. })
        ));
        match plan(&map, [0.75, 0.45], [1.45, 0.45]) {
            Err(SceneError::NotFree {
                point,
                robot,
                clearance,
                radius,
            }) => {
                assert_eq!((point, robot, radius), ([1.45, 0.45], RobotId::Go2, 0.25));
                assert!((clearance - 0.1).abs() < 1e-6);
            }
            other => panic!("expected NotFree, got {other:?}"),
        }

        // Closing the gap makes the two halves unreachable from each other.
        let mut occupied = map.obstacles.occupied.clone();
        for j in 12..20 {
            occupied[map.geometry().index((15, j))] = true;
        }
        let closed = RobotMap::from_obstacles(
            OccupancyGrid {
                geometry: map.geometry(),
                occupied,
            },
            RobotId::Go2.body(),
        );
        assert!(matches!(
            plan(&closed, [0.75, 0.45], [2.25, 0.45]),
            Err(SceneError::Unreachable { .. })
        ));
    }
}
