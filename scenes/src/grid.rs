//! 2-D grids over a scene's floor and the per-robot map: occupancy of the robot's height
//! band, clearance (exact Euclidean distance transform) and free space.

use serde::{Deserialize, Serialize};

use crate::SceneError;
use crate::edt::distance_transform;
use crate::robot::RobotBody;
use crate::spec::{SceneSpec, Shape};

/// Map resolution used everywhere (m per cell), as in the paper's A* reward.
pub const RESOLUTION_M: f64 = 0.1;

/// Placement of a row-major grid in the world: cell `(i, j)` covers
/// `[origin + i·res, origin + (i+1)·res) × [origin + j·res, …)`, `i` along x, `j` along y.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct GridGeometry {
    pub origin: [f64; 2],
    pub resolution: f64,
    pub width: usize,
    pub height: usize,
}

/// A cell address: `i` along x, `j` along y.
pub type Cell = (usize, usize);

impl GridGeometry {
    /// The grid that covers a scene's floor.
    pub fn covering(spec: &SceneSpec, resolution: f64) -> GridGeometry {
        let size = spec.floor.size();
        // The epsilon keeps an exact multiple of the resolution from gaining a sliver cell.
        let cells = |len: f64| ((len / resolution) - 1e-9).ceil().max(1.0) as usize;
        GridGeometry {
            origin: spec.floor.min,
            resolution,
            width: cells(size[0]),
            height: cells(size[1]),
        }
    }

    pub fn len(&self) -> usize {
        self.width * self.height
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    pub fn index(&self, (i, j): Cell) -> usize {
        j * self.width + i
    }

    pub fn cell_of_index(&self, index: usize) -> Cell {
        (index % self.width, index / self.width)
    }

    pub fn cell_center(&self, (i, j): Cell) -> [f64; 2] {
        [
            self.origin[0] + (i as f64 + 0.5) * self.resolution,
            self.origin[1] + (j as f64 + 0.5) * self.resolution,
        ]
    }

    /// The cell containing a world point, if it is on the grid.
    pub fn cell_at(&self, p: [f64; 2]) -> Option<Cell> {
        let fx = (p[0] - self.origin[0]) / self.resolution;
        let fy = (p[1] - self.origin[1]) / self.resolution;
        if !(fx >= 0.0 && fy >= 0.0) {
            return None;
        }
        let (i, j) = (fx as usize, fy as usize);
        (i < self.width && j < self.height).then_some((i, j))
    }

    /// Like [`GridGeometry::cell_at`], with an error that says where the map is.
    pub fn require_cell(&self, p: [f64; 2]) -> Result<Cell, SceneError> {
        self.cell_at(p).ok_or_else(|| SceneError::OffMap {
            point: p,
            min: self.origin,
            max: [
                self.origin[0] + self.width as f64 * self.resolution,
                self.origin[1] + self.height as f64 * self.resolution,
            ],
        })
    }
}

/// Which cells hold an obstacle.
#[derive(Clone, Debug, PartialEq)]
pub struct OccupancyGrid {
    pub geometry: GridGeometry,
    pub occupied: Vec<bool>,
}

impl OccupancyGrid {
    /// Cells overlapped by a primitive whose vertical extent meets `[z_min, z_max]`.
    /// Touching is not overlapping, so boxes that end exactly on cell edges mark exactly the
    /// cells they cover (this makes ROS map export → import exact).
    pub fn rasterize(spec: &SceneSpec, geometry: GridGeometry, z_min: f64, z_max: f64) -> Self {
        let mut occupied = vec![false; geometry.len()];
        let res = geometry.resolution;
        for primitive in &spec.primitives {
            let [lo, hi] = primitive.shape.z_range();
            if hi <= z_min || lo >= z_max {
                continue;
            }
            let [x0, y0, x1, y1] = primitive.shape.planar_bounds();
            let to_cell = |v: f64, o: f64, n: usize| ((v - o) / res).floor().clamp(0.0, n as f64);
            let i0 = to_cell(x0, geometry.origin[0], geometry.width) as usize;
            let i1 =
                (to_cell(x1, geometry.origin[0], geometry.width) as usize + 1).min(geometry.width);
            let j0 = to_cell(y0, geometry.origin[1], geometry.height) as usize;
            let j1 = (to_cell(y1, geometry.origin[1], geometry.height) as usize + 1)
                .min(geometry.height);
            for j in j0..j1 {
                for i in i0..i1 {
                    let c = geometry.cell_center((i, j));
                    if square_overlaps(&primitive.shape, c, res / 2.0) {
                        occupied[geometry.index((i, j))] = true;
                    }
                }
            }
        }
        OccupancyGrid { geometry, occupied }
    }

    pub fn is_occupied(&self, cell: Cell) -> bool {
        self.occupied[self.geometry.index(cell)]
    }
}

/// Whether the open square of half-size `h` centred at `c` overlaps the shape's footprint.
fn square_overlaps(shape: &Shape, c: [f64; 2], h: f64) -> bool {
    const EPS: f64 = 1e-6;
    match *shape {
        Shape::Cuboid {
            center,
            half_extents,
            yaw,
        } => {
            // Separating axes: the square's two and the box's two.
            let (s, co) = yaw.sin_cos();
            let d = [center[0] - c[0], center[1] - c[1]];
            let (u, v) = ([co, s], [-s, co]);
            let (ex, ey) = (half_extents[0], half_extents[1]);
            let box_on_x = (co * ex).abs() + (s * ey).abs();
            let box_on_y = (s * ex).abs() + (co * ey).abs();
            let sq_on = |a: [f64; 2]| h * (a[0].abs() + a[1].abs());
            let dot = |a: [f64; 2], b: [f64; 2]| a[0] * b[0] + a[1] * b[1];
            d[0].abs() < h + box_on_x - EPS
                && d[1].abs() < h + box_on_y - EPS
                && dot(d, u).abs() < ex + sq_on(u) - EPS
                && dot(d, v).abs() < ey + sq_on(v) - EPS
        }
        Shape::Cylinder { center, radius, .. } => {
            let dx = (center[0] - c[0]).abs() - h;
            let dy = (center[1] - c[1]).abs() - h;
            let (dx, dy) = (dx.max(0.0), dy.max(0.0));
            dx * dx + dy * dy < (radius - EPS) * (radius - EPS)
        }
    }
}

/// One robot's view of a scene: what blocks it, how far every cell is from an obstacle,
/// and where its footprint fits.
#[derive(Clone, Debug)]
pub struct RobotMap {
    pub body: RobotBody,
    /// Obstacles that intersect the robot's height band, before footprint inflation.
    pub obstacles: OccupancyGrid,
    /// Distance from each cell centre to the nearest obstacle cell centre (m).
    pub clearance: Vec<f32>,
    /// Clearance above the footprint radius.
    pub free: Vec<bool>,
}

impl RobotMap {
    pub fn build(spec: &SceneSpec, body: RobotBody) -> RobotMap {
        let geometry = GridGeometry::covering(spec, RESOLUTION_M);
        let obstacles = OccupancyGrid::rasterize(spec, geometry, body.band_min_z, body.height);
        RobotMap::from_obstacles(obstacles, body)
    }

    pub fn from_obstacles(obstacles: OccupancyGrid, body: RobotBody) -> RobotMap {
        let g = obstacles.geometry;
        let clearance: Vec<f32> = distance_transform(&obstacles.occupied, g.width, g.height)
            .into_iter()
            .map(|cells| (cells * g.resolution) as f32)
            .collect();
        let free = clearance
            .iter()
            .map(|&c| f64::from(c) > body.footprint_radius)
            .collect();
        RobotMap {
            body,
            obstacles,
            clearance,
            free,
        }
    }

    pub fn geometry(&self) -> GridGeometry {
        self.obstacles.geometry
    }

    pub fn is_free(&self, cell: Cell) -> bool {
        self.free[self.geometry().index(cell)]
    }

    pub fn clearance_at(&self, cell: Cell) -> f32 {
        self.clearance[self.geometry().index(cell)]
    }
}
