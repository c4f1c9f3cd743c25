//! The simulated world of xnavdp: procedural 3-D indoor scenes, per-robot occupancy and
//! clearance, A* with the paper's clearance cost, episode sampling, the rapier3d world and a
//! batched depth camera.
//!
//! It replaces GRScenes-100 + IsaacLab of the paper. Everything is deterministic from
//! `(kind, seed)`: the same scene id gives the same bytes on every machine.

pub mod astar;
pub mod bench;
pub mod camera;
pub mod edt;
pub mod episode;
pub mod files;
pub mod generate;
pub mod grid;
pub mod raycast;
pub mod render;
pub mod robot;
pub mod rosmap;
pub mod spec;
pub mod split;
pub mod virtual_camera;
pub mod world;

use std::path::PathBuf;

pub use grid::{Cell, GridGeometry, OccupancyGrid, RobotMap};
pub use robot::{RobotBody, RobotId};
pub use spec::{Floor, Primitive, SceneKind, SceneSpec, SemanticClass, Shape};

/// Everything that can go wrong with a scene or a map, as a value.
#[derive(Debug, thiserror::Error)]
pub enum SceneError {
    #[error("cannot read {path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("cannot write {path}: {source}")]
    Write {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: {source}")]
    InFile {
        path: PathBuf,
        source: Box<SceneError>,
    },
    #[error("malformed scene JSON: {0}")]
    Json(serde_json::Error),
    #[error("scene format version {found} is not supported (this build reads version {expected})")]
    Version { found: u32, expected: u32 },
    #[error("invalid scene: {0}")]
    Invalid(String),
    #[error("unknown robot `{0}` (expected dingo, go2, g1, or wheeled, quadruped, humanoid)")]
    UnknownRobot(String),
    #[error(
        "unknown scene `{0}`: expected an id such as train-home-000 or test-commercial-019, \
         or the path of a scene JSON file"
    )]
    UnknownScene(String),
    #[error(
        "point ({:.2}, {:.2}) is outside the map, which spans x {:.2}..{:.2}, y {:.2}..{:.2}",
        point[0], point[1], min[0], max[0], min[1], max[1]
    )]
    OffMap {
        point: [f64; 2],
        min: [f64; 2],
        max: [f64; 2],
    },
    #[error("({:.2}, {:.2}) is not in {robot}'s free space (clearance {clearance:.2} m, footprint radius {radius:.2} m)", point[0], point[1])]
    NotFree {
        point: [f64; 2],
        robot: RobotId,
        clearance: f32,
        radius: f64,
    },
    #[error("no path for {robot} from ({:.2}, {:.2}) to ({:.2}, {:.2})", from[0], from[1], to[0], to[1])]
    Unreachable {
        robot: RobotId,
        from: [f64; 2],
        to: [f64; 2],
    },
    #[error("ROS map: {0}")]
    RosMap(String),
}

impl SceneError {
    pub(crate) fn invalid(reason: impl Into<String>) -> SceneError {
        SceneError::Invalid(reason.into())
    }
}
