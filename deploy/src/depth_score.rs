//! Selectors read off the depth images (docs/METHOD.md, "Depth score"): the oracle's label
//! rule with the scene's map replaced by what the camera sees. [`DepthView::score`] reads one
//! image, with the straight line to the goal for progress; [`SeenMap`] keeps what the images
//! of an episode showed, placed by odometry, and reads the geodesic progress on that map
//! (unseen space counts as free). Both read only what a deployed robot has (depth, the goal,
//! its pose by odometry, its camera and footprint), unlike the privileged picks.

use xnavdp_env::dataset::{chunk_label, label_along};
use xnavdp_env::frame::Frame;
use xnavdp_env::oracle::expert_grid;
use xnavdp_env::vec_env::EnvError;
use xnavdp_scenes::astar::CostToGo;
use xnavdp_scenes::camera::{ImageSizeError, Intrinsics};
use xnavdp_scenes::grid::RESOLUTION_M;
use xnavdp_scenes::{GridGeometry, OccupancyGrid, RobotBody, RobotMap};

/// Obstacle points are kept one per cell of this size (m): the footprint test needs no more.
const CELL_M: f64 = 0.05;
/// Lowest height (m) a point must have to count as an obstacle rather than floor.
const FLOOR_M: f64 = 0.05;
/// A waypoint's floor point whose pixel reads nearer than its own depth by more than this
/// share (and at least 0.1 m) lies behind something the camera sees.
const OCCLUSION_SHARE: f64 = 0.05;

/// Why a depth image cannot be read.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum DepthScoreError {
    #[error(transparent)]
    Size(#[from] ImageSizeError),
}

impl From<DepthScoreError> for EnvError {
    fn from(e: DepthScoreError) -> EnvError {
        EnvError::Config(format!("depth score: {e}"))
    }
}

/// What one depth image says about the space around the robot, in the robot frame at the
/// image's time (x forward, y left, z up, origin on the floor under the base).
pub struct DepthView<'a> {
    depth: &'a [f32],
    intrinsics: Intrinsics,
    /// The camera's optical centre and its forward, right and down axes.
    centre: [f64; 3],
    axes: [[f64; 3]; 3],
    footprint_radius: f64,
    /// The floor-plan positions of the points the camera sees inside the body's height band.
    obstacles: Vec<[f64; 2]>,
}

impl<'a> DepthView<'a> {
    /// `depth`: planar depth (m, row-major, 0 = no reading) of a camera with `intrinsics`
    /// mounted as `body` says.
    pub fn new(
        depth: &'a [f32],
        intrinsics: Intrinsics,
        body: &RobotBody,
    ) -> Result<DepthView<'a>, DepthScoreError> {
        intrinsics.check_image(depth.len())?;
        let (sp, cp) = body.camera_pitch.sin_cos();
        let axes = [[cp, 0.0, -sp], [0.0, -1.0, 0.0], [-sp, 0.0, -cp]];
        let centre = [body.camera_forward, 0.0, body.camera_height];
        let band = (body.band_min_z.max(FLOOR_M), body.height);
        let k = intrinsics;
        let mut cells = std::collections::BTreeSet::new();
        for (i, &d) in depth.iter().enumerate() {
            if !(d.is_finite() && d > 0.0) {
                continue;
            }
            let (u, v) = (i % k.width as usize, i / k.width as usize);
            let a = (u as f64 + 0.5 - k.cx) / k.fx;
            let b = (v as f64 + 0.5 - k.cy) / k.fy;
            let d = f64::from(d);
            let p: [f64; 3] = std::array::from_fn(|j| {
                centre[j] + d * (axes[0][j] + a * axes[1][j] + b * axes[2][j])
            });
            if p[2] >= band.0 && p[2] <= band.1 {
                cells.insert((
                    (p[0] / CELL_M).floor() as i64,
                    (p[1] / CELL_M).floor() as i64,
                ));
            }
        }
        let obstacles = cells
            .into_iter()
            .map(|(x, y)| [(x as f64 + 0.5) * CELL_M, (y as f64 + 0.5) * CELL_M])
            .collect();
        Ok(DepthView {
            depth,
            intrinsics,
            centre,
            axes,
            footprint_radius: body.footprint_radius,
            obstacles,
        })
    }

    /// The floor-plan positions (robot frame, m) of the obstacle cells.
    pub fn obstacles(&self) -> &[[f64; 2]] {
        &self.obstacles
    }

    /// The distance (m) from `q` to the nearest obstacle the camera sees (infinite when it
    /// sees none).
    pub fn clearance(&self, q: [f64; 2]) -> f64 {
        self.obstacles
            .iter()
            .map(|o| (o[0] - q[0]).hypot(o[1] - q[1]))
            .fold(f64::INFINITY, f64::min)
    }

    /// Whether the floor at `q` is hidden behind something the camera sees. Floor outside the
    /// image, or where the pixel has no reading (beyond range), is not.
    pub fn occluded(&self, q: [f64; 2]) -> bool {
        let rel = [
            q[0] - self.centre[0],
            q[1] - self.centre[1],
            -self.centre[2],
        ];
        let dot = |axis: &[f64; 3]| axis.iter().zip(&rel).map(|(a, r)| a * r).sum::<f64>();
        let d = dot(&self.axes[0]);
        if d <= 0.0 {
            return false;
        }
        let k = &self.intrinsics;
        let u = (dot(&self.axes[1]) / d * k.fx + k.cx).floor();
        let v = (dot(&self.axes[2]) / d * k.fy + k.cy).floor();
        if u < 0.0 || v < 0.0 || u >= f64::from(k.width) || v >= f64::from(k.height) {
            return false;
        }
        let seen = f64::from(self.depth[v as usize * k.width as usize + u as usize]);
        seen > 0.0 && seen < d - (OCCLUSION_SHARE * d).max(0.1)
    }

    /// The score of a robot-frame `chunk` (m) toward `goal` (robot frame, m): the label rule
    /// with straight-line progress, and a waypoint the robot does not fit in where it is
    /// within the footprint of an obstacle point or hidden behind one.
    pub fn score(&self, goal: [f64; 2], chunk: &[[f64; 2]], reach_m: Option<f64>) -> f32 {
        let to_go = |q: [f64; 2]| (goal[0] - q[0]).hypot(goal[1] - q[1]);
        label_along(to_go([0.0, 0.0]), chunk, reach_m, |q| {
            let margin = self.clearance(q) - self.footprint_radius;
            (margin >= 0.0 && !self.occluded(q)).then(|| (to_go(q), margin))
        })
    }
}

/// How far (m) a [`SeenMap`] reaches beyond the box of its episode's start and goal.
const MAP_MARGIN_M: f64 = 6.0;
/// The smallest footprint radius (m) a [`SeenMap`] plans with when the robot stands closer
/// than its radius to something it saw.
const MIN_RADIUS_M: f64 = 0.05;

/// The obstacles the depth images of one episode showed, on a world grid at the maps'
/// resolution placed around its start and goal.
#[derive(Clone, Debug)]
pub struct SeenMap {
    body: RobotBody,
    obstacles: OccupancyGrid,
}

impl SeenMap {
    /// An empty map around `start` and `goal` (world, m) for a robot with `body`.
    pub fn around(start: [f64; 2], goal: [f64; 2], body: RobotBody) -> SeenMap {
        let lo = [0, 1].map(|k| start[k].min(goal[k]) - MAP_MARGIN_M);
        let cells = |k: usize| {
            (((start[k].max(goal[k]) + MAP_MARGIN_M - lo[k]) / RESOLUTION_M).ceil() as usize).max(1)
        };
        let geometry = GridGeometry {
            origin: lo,
            resolution: RESOLUTION_M,
            width: cells(0),
            height: cells(1),
        };
        SeenMap {
            body,
            obstacles: OccupancyGrid {
                geometry,
                occupied: vec![false; geometry.len()],
            },
        }
    }

    /// Adds the obstacles of `view`, taken at world pose `(p, yaw)`; what falls off the
    /// map is dropped.
    pub fn observe(&mut self, view: &DepthView, p: [f64; 2], yaw: f64) {
        let frame = Frame::new(p, yaw);
        let g = self.obstacles.geometry;
        for &o in view.obstacles() {
            if let Some(cell) = g.cell_at(frame.to_world(o)) {
                self.obstacles.occupied[g.index(cell)] = true;
            }
        }
    }

    /// The filtering label ([`chunk_label`]) of robot-frame `chunks` from world pose
    /// `(p, yaw)` toward the world `goal`, on this map: geodesic progress around what was
    /// seen. Where the robot stands closer than its radius to a seen obstacle it plans with
    /// the radius it has there. `None` when the robot or the goal is off the map or the goal
    /// cannot be reached on it.
    pub fn labels(
        &self,
        p: [f64; 2],
        yaw: f64,
        goal: [f64; 2],
        chunks: &[Vec<[f64; 2]>],
    ) -> Option<Vec<f32>> {
        let g = self.obstacles.geometry;
        let (here, goal) = (g.cell_at(p)?, g.cell_at(goal)?);
        let mut map = RobotMap::from_obstacles(self.obstacles.clone(), self.body);
        if !map.is_free(here) {
            let room = f64::from(map.clearance_at(here)) - RESOLUTION_M / 2.0;
            let mut body = self.body;
            body.footprint_radius = room.max(MIN_RADIUS_M);
            map = RobotMap::from_obstacles(self.obstacles.clone(), body);
        }
        let field = CostToGo::from_goal(&expert_grid(&map), goal);
        chunks
            .iter()
            .map(|c| chunk_label(&map, &field, p, yaw, c, None))
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use xnavdp_env::embodiment::Embodiment;
    use xnavdp_scenes::RobotId;
    use xnavdp_scenes::camera::DepthCamera;

    /// Dingo's depth image at the origin facing +x, in a room holding `walls` (min, max).
    fn dingo_image(walls: &[([f64; 3], [f64; 3])]) -> (Vec<f32>, Embodiment) {
        let dingo = Embodiment::builtin(RobotId::Dingo);
        (image_in(walls, &dingo.body, [0.0, 0.0], 0.0), dingo)
    }

    /// The depth image Dingo's camera, mounted as `body` says, takes at `xy`, `yaw` in a
    /// room holding `walls` (min, max).
    fn image_in(
        walls: &[([f64; 3], [f64; 3])],
        body: &RobotBody,
        xy: [f64; 2],
        yaw: f64,
    ) -> Vec<f32> {
        DepthCamera::new(Embodiment::builtin(RobotId::Dingo).intrinsics())
            .image_in_walls(walls, body, xy, yaw)
            .unwrap()
    }

    /// A straight chunk of 24 waypoints 0.1 m apart heading `angle` rad from the robot's x.
    fn straight(angle: f64) -> Vec<[f64; 2]> {
        let (s, c) = angle.sin_cos();
        (1..=24)
            .map(|i| [0.1 * f64::from(i) * c, 0.1 * f64::from(i) * s])
            .collect()
    }

    /// A wall 1.5 m ahead, 1.2 m wide, between the robot and a goal 4 m ahead.
    const WALL: ([f64; 3], [f64; 3]) = ([1.5, -0.6, 0.0], [1.7, 0.6, 1.0]);

    #[test]
    fn a_wall_seen_ahead_blocks_the_chunk_into_it_and_not_the_one_beside_it() {
        let (image, dingo) = dingo_image(&[WALL]);
        let view = DepthView::new(&image, dingo.intrinsics(), &dingo.body).unwrap();
        assert!(view.obstacles().len() > 10, "{}", view.obstacles().len());
        assert!((view.clearance([1.4, 0.0]) - 0.1).abs() < 0.06);
        let goal = [4.0, 0.0];
        let (into, beside) = (
            view.score(goal, &straight(0.0), None),
            view.score(goal, &straight(0.8), None),
        );
        assert!(into < -1.0, "a chunk into the wall scores {into}");
        assert!(
            beside > -0.5 && beside > into + 1.0,
            "beside {beside}, into {into}"
        );
        // Behind the wall the floor is hidden; before it and out of view it is not.
        assert!(view.occluded([2.5, 0.0]));
        assert!(!view.occluded([1.0, 0.0]) && !view.occluded([0.0, 2.0]));
    }

    #[test]
    fn in_the_open_a_chunk_toward_the_goal_scores_above_one_that_turns_away() {
        let (image, dingo) = dingo_image(&[]);
        let view = DepthView::new(&image, dingo.intrinsics(), &dingo.body).unwrap();
        assert!(view.obstacles().is_empty());
        let goal = [3.0, 1.0];
        let toward = view.score(goal, &straight(goal[1].atan2(goal[0])), None);
        assert!((toward - 1.0).abs() < 1e-3, "{toward}");
        let scores: Vec<f32> = [0.0, 0.8, 1.6, 3.0]
            .map(|a| view.score(goal, &straight(a), None))
            .to_vec();
        assert!(
            scores.iter().all(|&s| s < toward),
            "{scores:?} against {toward}"
        );
        assert!(scores.windows(2).all(|w| w[0] > w[1]), "{scores:?}");
        // One macro step along, progress is read to the last waypoint within that reach
        // (the twelfth, 1.2 m), over the reach.
        let reach = view.score(goal, &straight(goal[1].atan2(goal[0])), Some(1.25));
        assert!((reach - 0.96).abs() < 1e-3, "{reach}");
    }

    /// A chunk of `n` waypoints 0.1 m apart heading `angle` rad from the robot's x.
    fn short(angle: f64, n: usize) -> Vec<[f64; 2]> {
        straight(angle).into_iter().take(n).collect()
    }

    #[test]
    fn the_seen_map_reads_progress_around_what_was_seen_where_one_image_reads_a_straight_line() {
        // A wall 1.5 m ahead reaching 1.1 m to the left and 0.5 m to the right: around its
        // right end is the shorter way to a goal behind it.
        let (image, dingo) = dingo_image(&[([1.5, -0.5, 0.0], [1.7, 1.1, 1.0])]);
        let view = DepthView::new(&image, dingo.intrinsics(), &dingo.body).unwrap();
        let goal = [4.0, 0.0];
        let (left, right) = (short(0.7, 10), short(-0.7, 10));
        let straight_line = (
            view.score(goal, &left, None),
            view.score(goal, &right, None),
        );
        assert!(
            (straight_line.0 - straight_line.1).abs() < 1e-4,
            "{straight_line:?}"
        );
        let mut map = SeenMap::around([0.0, 0.0], goal, dingo.body);
        map.observe(&view, [0.0, 0.0], 0.0);
        let labels = map
            .labels([0.0, 0.0], 0.0, goal, &[left, right, straight(0.0)])
            .unwrap();
        assert!(labels[1] > labels[0] + 0.05, "{labels:?}");
        assert!(labels[2] < -1.0, "into the wall: {labels:?}");
    }

    #[test]
    fn the_seen_map_remembers_a_wall_the_camera_no_longer_sees() {
        let (image, dingo) = dingo_image(&[WALL]);
        let view = DepthView::new(&image, dingo.intrinsics(), &dingo.body).unwrap();
        let goal = [4.0, 0.0];
        let mut map = SeenMap::around([0.0, 0.0], goal, dingo.body);
        map.observe(&view, [0.0, 0.0], 0.0);
        // Turned to face +y, the wall is on the robot's right: a chunk to the right runs into
        // it, one ahead does not.
        let (empty, _) = dingo_image(&[]);
        let turned = DepthView::new(&empty, dingo.intrinsics(), &dingo.body).unwrap();
        let yaw = std::f64::consts::FRAC_PI_2;
        map.observe(&turned, [0.0, 0.0], yaw);
        let labels = map
            .labels(
                [0.0, 0.0],
                yaw,
                goal,
                &[straight(-std::f64::consts::FRAC_PI_2), straight(0.0)],
            )
            .unwrap();
        assert!(labels[0] < -1.0 && labels[1] > -1.0, "{labels:?}");
        // A fresh map knows nothing of it.
        let fresh = SeenMap::around([0.0, 0.0], goal, dingo.body)
            .labels(
                [0.0, 0.0],
                yaw,
                goal,
                &[straight(-std::f64::consts::FRAC_PI_2)],
            )
            .unwrap();
        assert!(fresh[0] > 0.5, "{fresh:?}");
    }

    #[test]
    fn an_image_of_the_wrong_size_is_an_error() {
        let dingo = Embodiment::builtin(RobotId::Dingo);
        let err = DepthView::new(&[1.0; 10], dingo.intrinsics(), &dingo.body).err();
        assert_eq!(
            err,
            Some(DepthScoreError::Size(ImageSizeError {
                got: 10,
                want: 64 * 48,
                width: 64,
                height: 48
            }))
        );
    }
}
