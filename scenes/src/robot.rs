//! The geometry of each robot that the world needs: footprint, height band, camera mount.
//!
//! Sizes follow the real robots: Clearpath Dingo-D (0.68 x 0.57 m, camera mast 0.63 m),
//! Unitree Go2 (0.70 x 0.31 x 0.40 m standing, fits under a 0.7 m table), Unitree G1 (1.32 m
//! tall, 0.45 m across the arms). The footprint radius is the planning radius: free space is
//! where the clearance exceeds it.

use std::fmt;
use std::str::FromStr;

use serde::{Deserialize, Serialize};

use crate::SceneError;

/// The three embodiments of the paper.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum RobotId {
    Dingo,
    Go2,
    G1,
}

impl RobotId {
    pub const ALL: [RobotId; 3] = [RobotId::Dingo, RobotId::Go2, RobotId::G1];

    /// Position in [`RobotId::ALL`]: the row of the policy's embodiment table and the
    /// embodiment id in transition records.
    pub fn index(self) -> usize {
        match self {
            RobotId::Dingo => 0,
            RobotId::Go2 => 1,
            RobotId::G1 => 2,
        }
    }

    pub fn as_str(self) -> &'static str {
        match self {
            RobotId::Dingo => "dingo",
            RobotId::Go2 => "go2",
            RobotId::G1 => "g1",
        }
    }

    pub fn body(self) -> RobotBody {
        RobotBody::of(self)
    }
}

impl fmt::Display for RobotId {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

impl RobotId {
    /// A comma-separated list of ids or aliases ("dingo,go2" or "wheeled, humanoid").
    pub fn parse_list(list: &str) -> Result<Vec<RobotId>, SceneError> {
        list.split(',').map(|r| r.trim().parse()).collect()
    }
}

impl FromStr for RobotId {
    type Err = SceneError;

    /// Accepts the ids and the aliases `wheeled`, `quadruped`, `humanoid`.
    fn from_str(s: &str) -> Result<RobotId, SceneError> {
        match s.to_ascii_lowercase().as_str() {
            "dingo" | "wheeled" => Ok(RobotId::Dingo),
            "go2" | "quadruped" => Ok(RobotId::Go2),
            "g1" | "humanoid" => Ok(RobotId::G1),
            _ => Err(SceneError::UnknownRobot(s.to_string())),
        }
    }
}

/// Body geometry of one robot.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct RobotBody {
    pub id: RobotId,
    /// Planning radius of the footprint (m).
    pub footprint_radius: f64,
    /// Lowest point of the body that can hit something (m above the floor).
    pub band_min_z: f64,
    /// Top of the robot (m): anything overlapping `[band_min_z, height]` blocks it.
    pub height: f64,
    /// Camera position in the base frame: forward offset and height above the floor (m).
    pub camera_forward: f64,
    pub camera_height: f64,
    /// Camera pitch, positive looking down (rad).
    pub camera_pitch: f64,
}

impl RobotBody {
    pub fn of(id: RobotId) -> RobotBody {
        match id {
            RobotId::Dingo => RobotBody {
                id,
                footprint_radius: 0.30,
                band_min_z: 0.02,
                height: 0.75,
                camera_forward: 0.29,
                camera_height: 0.63,
                camera_pitch: 8f64.to_radians(),
            },
            RobotId::Go2 => RobotBody {
                id,
                footprint_radius: 0.25,
                band_min_z: 0.02,
                height: 0.45,
                camera_forward: 0.32,
                camera_height: 0.40,
                camera_pitch: 10f64.to_radians(),
            },
            RobotId::G1 => RobotBody {
                id,
                footprint_radius: 0.30,
                band_min_z: 0.02,
                height: 1.35,
                camera_forward: 0.08,
                camera_height: 1.25,
                camera_pitch: 10f64.to_radians(),
            },
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn robot_lists_take_ids_and_aliases_and_name_what_they_refuse() {
        assert_eq!(
            RobotId::parse_list("dingo, quadruped,G1").unwrap(),
            vec![RobotId::Dingo, RobotId::Go2, RobotId::G1]
        );
        match RobotId::parse_list("dingo,spot") {
            Err(SceneError::UnknownRobot(name)) => assert_eq!(name, "spot"),
            other => panic!("{other:?}"),
        }
        assert!(
            RobotId::parse_list("").is_err(),
            "an empty list names no robot"
        );
    }
}
