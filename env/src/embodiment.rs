//! The three embodiments as data: TOML files with documented defaults (`env/embodiments/`),
//! built in, and loadable from a user's file.

use std::path::Path;

use serde::{Deserialize, Serialize};
use xnavdp_policy::config::ConfigError;
use xnavdp_scenes::camera::Intrinsics;
use xnavdp_scenes::virtual_camera::{VirtualCamera, VirtualMount, check_offset};
use xnavdp_scenes::{RobotBody, RobotId};

use crate::locomotion::LocomotionParams;

/// Why an embodiment file was refused.
#[derive(Debug, thiserror::Error)]
pub enum EmbodimentError {
    #[error("cannot read {path}: {source}")]
    Io {
        path: std::path::PathBuf,
        source: std::io::Error,
    },
    #[error("malformed embodiment TOML: {0}")]
    Toml(#[from] toml::de::Error),
    #[error("invalid embodiment `{id}`: {reason}")]
    Invalid { id: RobotId, reason: String },
    #[error("invalid embodiment `{id}`: {source}")]
    Locomotion { id: RobotId, source: ConfigError },
}

/// The depth camera of a robot; its mount comes from the body.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraConfig {
    pub width: u32,
    pub height: u32,
    /// Horizontal field of view (degrees); square pixels.
    pub hfov_deg: f64,
    /// The policy sees through a virtual camera this far forward of the base (m) instead of
    /// this one (docs/METHOD.md, "Virtual camera"); absent: through this camera.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub virtual_forward_m: Option<f64>,
}

/// Optional overrides of the world's body geometry of a robot ([`RobotBody::of`]).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct BodyOverride {
    footprint_radius: Option<f64>,
    band_min_z: Option<f64>,
    height: Option<f64>,
    camera_forward: Option<f64>,
    camera_height: Option<f64>,
    camera_pitch_deg: Option<f64>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct EmbodimentFile {
    id: RobotId,
    mass: f64,
    control_dt: f64,
    kappa: f64,
    mpc_horizon: usize,
    camera: CameraConfig,
    locomotion: LocomotionParams,
    #[serde(default)]
    body: BodyOverride,
}

/// Everything the environment needs to simulate one robot.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Embodiment {
    pub id: RobotId,
    /// Geometry shared with the world: footprint, height band, camera mount.
    pub body: RobotBody,
    /// Mass (kg).
    pub mass: f64,
    /// Control step (s): 0.1 wheeled, 0.04 legged (docs/METHOD.md §5).
    pub control_dt: f64,
    /// Macro-reward normalisation (docs/METHOD.md §2): 1 Dingo, 2.5 Go2 and G1.
    pub kappa: f64,
    /// MPC horizon in control steps (3 s).
    pub mpc_horizon: usize,
    pub camera: CameraConfig,
    pub locomotion: LocomotionParams,
}

impl Embodiment {
    /// The shipped definition of a robot.
    pub fn builtin(id: RobotId) -> Embodiment {
        let text = match id {
            RobotId::Dingo => include_str!("../embodiments/dingo.toml"),
            RobotId::Go2 => include_str!("../embodiments/go2.toml"),
            RobotId::G1 => include_str!("../embodiments/g1.toml"),
        };
        // A test parses every shipped file.
        Embodiment::from_toml(text).expect("shipped embodiment files are valid")
    }

    pub fn from_toml(text: &str) -> Result<Embodiment, EmbodimentError> {
        let file: EmbodimentFile = toml::from_str(text)?;
        let mut body = RobotBody::of(file.id);
        let o = file.body;
        body.footprint_radius = o.footprint_radius.unwrap_or(body.footprint_radius);
        body.band_min_z = o.band_min_z.unwrap_or(body.band_min_z);
        body.height = o.height.unwrap_or(body.height);
        body.camera_forward = o.camera_forward.unwrap_or(body.camera_forward);
        body.camera_height = o.camera_height.unwrap_or(body.camera_height);
        body.camera_pitch = o
            .camera_pitch_deg
            .map_or(body.camera_pitch, f64::to_radians);
        let e = Embodiment {
            id: file.id,
            body,
            mass: file.mass,
            control_dt: file.control_dt,
            kappa: file.kappa,
            mpc_horizon: file.mpc_horizon,
            camera: file.camera,
            locomotion: file.locomotion,
        };
        e.validate()?;
        Ok(e)
    }

    pub fn load(path: &Path) -> Result<Embodiment, EmbodimentError> {
        let text = std::fs::read_to_string(path).map_err(|source| EmbodimentError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        Embodiment::from_toml(&text)
    }

    /// The virtual camera the policy sees through, fresh for an episode; `None` for the
    /// robot's own camera.
    pub fn virtual_camera(&self) -> Option<VirtualCamera> {
        self.camera.virtual_forward_m.map(VirtualCamera::new)
    }

    /// The body whose camera mount the policy's images are seen from: the robot's, with
    /// the camera moved to the virtual camera where there is one.
    pub fn policy_body(&self) -> RobotBody {
        match self.virtual_camera() {
            Some(v) => v.body(&self.body),
            None => self.body,
        }
    }

    /// The same robot with the camera `mounts` name for it (unchanged if they name none).
    pub fn seen_through(mut self, mounts: &[VirtualMount]) -> Embodiment {
        if let Some(m) = VirtualMount::find(mounts, self.id) {
            self.camera.virtual_forward_m = m;
        }
        self
    }

    /// The camera intrinsics at the configured resolution.
    pub fn intrinsics(&self) -> Intrinsics {
        // Validated in `validate`, so this cannot fail.
        Intrinsics::from_hfov(
            self.camera.width,
            self.camera.height,
            self.camera.hfov_deg.to_radians(),
        )
        .expect("validated camera")
    }

    /// Control steps in one 3 s macro step.
    pub fn steps_per_macro(&self, macro_s: f64) -> usize {
        (macro_s / self.control_dt).round() as usize
    }

    fn validate(&self) -> Result<(), EmbodimentError> {
        let bad = |reason: String| EmbodimentError::Invalid {
            id: self.id,
            reason,
        };
        let positive = [
            ("mass", self.mass),
            ("control_dt", self.control_dt),
            ("kappa", self.kappa),
            ("body.footprint_radius", self.body.footprint_radius),
            ("body.height", self.body.height),
            ("camera.hfov_deg", self.camera.hfov_deg),
        ];
        for (name, v) in positive {
            if !(v.is_finite() && v > 0.0) {
                return Err(bad(format!("{name} must be positive, got {v}")));
            }
        }
        if self.control_dt < 0.01
            || (self.control_dt / 0.01 - (self.control_dt / 0.01).round()).abs() > 1e-9
        {
            return Err(bad(format!(
                "control_dt {} must be a whole number of 0.01 s physics steps",
                self.control_dt
            )));
        }
        if self.mpc_horizon == 0 || self.mpc_horizon > 1000 {
            return Err(bad(format!(
                "mpc_horizon {} is outside 1..=1000",
                self.mpc_horizon
            )));
        }
        if self.camera.hfov_deg >= 180.0 || self.camera.width == 0 || self.camera.height == 0 {
            return Err(bad(format!(
                "camera {:?} is not a valid pinhole camera",
                self.camera
            )));
        }
        if let Some(m) = self.camera.virtual_forward_m {
            check_offset(m).map_err(|e| bad(format!("camera.virtual_forward_m: {e}")))?;
        }
        if self.camera.width * self.camera.height > 1 << 22 {
            return Err(bad("camera has more than 4 M pixels".into()));
        }
        self.locomotion
            .validate()
            .map_err(|source| EmbodimentError::Locomotion {
                id: self.id,
                source,
            })
    }
}
