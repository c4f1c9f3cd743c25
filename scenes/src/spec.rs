//! Scene specifications: serde data, saved as JSON with a format version.
//!
//! World frame: x and y on the floor, z up, metres. A scene is a floor rectangle plus static
//! primitives (yaw-oriented cuboids and vertical cylinders), each with a semantic class and a
//! colour. Furniture has real vertical extents (a table is a top slab on legs), so which robot
//! can pass where follows from heights, not from labels.

use std::fmt;
use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::SceneError;

/// The scene file format this build reads and writes.
pub const SCENE_FORMAT_VERSION: u32 = 1;

/// Which procedural family produced a scene (`imported` for ROS maps).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum SceneKind {
    Home,
    Commercial,
    Imported,
}

impl fmt::Display for SceneKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            SceneKind::Home => "home",
            SceneKind::Commercial => "commercial",
            SceneKind::Imported => "imported",
        })
    }
}

/// What a primitive is, for rendering and for later semantic use.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SemanticClass {
    Wall,
    DoorFrame,
    Table,
    Chair,
    Shelf,
    Sofa,
    Bed,
    Cabinet,
    Pillar,
    Counter,
    Obstacle,
}

impl SemanticClass {
    pub const ALL: [SemanticClass; 11] = [
        SemanticClass::Wall,
        SemanticClass::DoorFrame,
        SemanticClass::Table,
        SemanticClass::Chair,
        SemanticClass::Shelf,
        SemanticClass::Sofa,
        SemanticClass::Bed,
        SemanticClass::Cabinet,
        SemanticClass::Pillar,
        SemanticClass::Counter,
        SemanticClass::Obstacle,
    ];

    /// The default display colour of the class (sRGB).
    pub fn color(self) -> [u8; 3] {
        match self {
            SemanticClass::Wall => [90, 90, 100],
            SemanticClass::DoorFrame => [150, 110, 70],
            SemanticClass::Table => [196, 140, 80],
            SemanticClass::Chair => [220, 180, 120],
            SemanticClass::Shelf => [60, 120, 180],
            SemanticClass::Sofa => [170, 70, 90],
            SemanticClass::Bed => [120, 90, 170],
            SemanticClass::Cabinet => [110, 150, 110],
            SemanticClass::Pillar => [70, 70, 70],
            SemanticClass::Counter => [200, 120, 40],
            SemanticClass::Obstacle => [40, 40, 40],
        }
    }
}

/// A static solid. Cuboids rotate about z only; cylinders stand upright.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "type", rename_all = "snake_case")]
pub enum Shape {
    /// `center` is the box centre; `half_extents` along its local axes; `yaw` in radians.
    Cuboid {
        center: [f64; 3],
        half_extents: [f64; 3],
        yaw: f64,
    },
    /// Upright cylinder: `center` is its centre (mid-height).
    Cylinder {
        center: [f64; 3],
        radius: f64,
        half_height: f64,
    },
}

impl Shape {
    /// Axis-aligned cuboid from its minimum and maximum corners.
    pub fn aabb(min: [f64; 3], max: [f64; 3]) -> Shape {
        Shape::Cuboid {
            center: [
                (min[0] + max[0]) / 2.0,
                (min[1] + max[1]) / 2.0,
                (min[2] + max[2]) / 2.0,
            ],
            half_extents: [
                (max[0] - min[0]) / 2.0,
                (max[1] - min[1]) / 2.0,
                (max[2] - min[2]) / 2.0,
            ],
            yaw: 0.0,
        }
    }

    /// Vertical extent `[z_min, z_max]`.
    pub fn z_range(&self) -> [f64; 2] {
        match *self {
            Shape::Cuboid {
                center,
                half_extents,
                ..
            } => [center[2] - half_extents[2], center[2] + half_extents[2]],
            Shape::Cylinder {
                center,
                half_height,
                ..
            } => [center[2] - half_height, center[2] + half_height],
        }
    }

    /// Planar bounding box `[x_min, y_min, x_max, y_max]`.
    pub fn planar_bounds(&self) -> [f64; 4] {
        match *self {
            Shape::Cuboid {
                center,
                half_extents,
                yaw,
            } => {
                let (s, c) = yaw.sin_cos();
                let ex = (c * half_extents[0]).abs() + (s * half_extents[1]).abs();
                let ey = (s * half_extents[0]).abs() + (c * half_extents[1]).abs();
                [
                    center[0] - ex,
                    center[1] - ey,
                    center[0] + ex,
                    center[1] + ey,
                ]
            }
            Shape::Cylinder { center, radius, .. } => [
                center[0] - radius,
                center[1] - radius,
                center[0] + radius,
                center[1] + radius,
            ],
        }
    }

    fn numbers(&self) -> Vec<f64> {
        match *self {
            Shape::Cuboid {
                center,
                half_extents,
                yaw,
            } => center
                .into_iter()
                .chain(half_extents)
                .chain([yaw])
                .collect(),
            Shape::Cylinder {
                center,
                radius,
                half_height,
            } => center.into_iter().chain([radius, half_height]).collect(),
        }
    }

    fn half_sizes(&self) -> Vec<f64> {
        match *self {
            Shape::Cuboid { half_extents, .. } => half_extents.to_vec(),
            Shape::Cylinder {
                radius,
                half_height,
                ..
            } => vec![radius, half_height],
        }
    }
}

/// One static solid of the scene.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Primitive {
    pub class: SemanticClass,
    #[serde(flatten)]
    pub shape: Shape,
    /// sRGB colour.
    pub color: [u8; 3],
}

impl Primitive {
    pub fn new(class: SemanticClass, shape: Shape) -> Primitive {
        Primitive {
            class,
            shape,
            color: class.color(),
        }
    }
}

/// The walkable floor rectangle, `min` and `max` corners in metres.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Floor {
    pub min: [f64; 2],
    pub max: [f64; 2],
}

impl Floor {
    pub fn size(&self) -> [f64; 2] {
        [self.max[0] - self.min[0], self.max[1] - self.min[1]]
    }

    pub fn contains(&self, p: [f64; 2]) -> bool {
        p[0] >= self.min[0] && p[0] <= self.max[0] && p[1] >= self.min[1] && p[1] <= self.max[1]
    }
}

/// A whole scene, as stored in `ID.json`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SceneSpec {
    pub format_version: u32,
    pub id: String,
    pub kind: SceneKind,
    /// The generator seed (0 for imported scenes).
    pub seed: u64,
    pub floor: Floor,
    pub primitives: Vec<Primitive>,
}

/// Largest floor side accepted, to keep grids bounded (a 200 m side is 4 M cells at 0.1 m).
pub const MAX_FLOOR_SIDE_M: f64 = 200.0;

impl SceneSpec {
    /// An imported scene of axis-aligned walls (`(min, max)` corners, m) on a 20 m floor
    /// centred on the origin: a room built in code.
    pub fn walls(id: &str, walls: &[([f64; 3], [f64; 3])]) -> SceneSpec {
        SceneSpec {
            format_version: SCENE_FORMAT_VERSION,
            id: id.into(),
            kind: SceneKind::Imported,
            seed: 0,
            floor: Floor {
                min: [-10.0, -10.0],
                max: [10.0, 10.0],
            },
            primitives: walls
                .iter()
                .map(|&(min, max)| Primitive::new(SemanticClass::Wall, Shape::aabb(min, max)))
                .collect(),
        }
    }

    /// Parses and validates a scene from JSON text.
    pub fn from_json(text: &str) -> Result<SceneSpec, SceneError> {
        #[derive(Deserialize)]
        struct Version {
            format_version: Option<u32>,
        }
        // Check the version before the body so a file from another format version gets a
        // version error, not a confusing field error.
        let version: Version = serde_json::from_str(text).map_err(SceneError::Json)?;
        match version.format_version {
            Some(SCENE_FORMAT_VERSION) => {}
            Some(found) => {
                return Err(SceneError::Version {
                    found,
                    expected: SCENE_FORMAT_VERSION,
                });
            }
            None => return Err(SceneError::invalid("missing field `format_version`")),
        }
        let spec: SceneSpec = serde_json::from_str(text).map_err(SceneError::Json)?;
        spec.validate()?;
        Ok(spec)
    }

    /// Reads a scene file; the error names the file.
    pub fn load(path: &Path) -> Result<SceneSpec, SceneError> {
        let text = std::fs::read_to_string(path).map_err(|source| SceneError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        SceneSpec::from_json(&text).map_err(|e| SceneError::InFile {
            path: path.to_path_buf(),
            source: Box::new(e),
        })
    }

    pub fn to_json(&self) -> String {
        // Serialising plain data with string keys cannot fail.
        serde_json::to_string_pretty(self).expect("scene serialises")
    }

    /// Checks everything serde cannot: finite numbers, positive sizes, bounded floor.
    pub fn validate(&self) -> Result<(), SceneError> {
        let size = self.floor.size();
        let floor_ok = self
            .floor
            .min
            .iter()
            .chain(&self.floor.max)
            .all(|v| v.is_finite());
        if !floor_ok || size[0] <= 0.0 || size[1] <= 0.0 {
            return Err(SceneError::invalid(format!(
                "floor must be a non-empty finite rectangle, got min {:?} max {:?}",
                self.floor.min, self.floor.max
            )));
        }
        if size[0] > MAX_FLOOR_SIDE_M || size[1] > MAX_FLOOR_SIDE_M {
            return Err(SceneError::invalid(format!(
                "floor is {:.1} x {:.1} m; at most {MAX_FLOOR_SIDE_M} m per side is supported",
                size[0], size[1]
            )));
        }
        for (i, p) in self.primitives.iter().enumerate() {
            if !p.shape.numbers().iter().all(|v| v.is_finite()) {
                return Err(SceneError::invalid(format!(
                    "primitive {i} ({:?}) has a non-finite number",
                    p.class
                )));
            }
            if !p.shape.half_sizes().iter().all(|&v| v > 0.0) {
                return Err(SceneError::invalid(format!(
                    "primitive {i} ({:?}) has a size that is not positive",
                    p.class
                )));
            }
        }
        Ok(())
    }
}
