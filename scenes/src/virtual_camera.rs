//! The policy's depth image from a virtual camera behind the real one (docs/METHOD.md,
//! "Virtual camera"): the points of an episode's last depth images, placed in the world by
//! odometry, drawn again from the real mount moved to another forward offset. A camera near
//! the front of a wide body does not see the space beside its own front corners; the same
//! camera further back does, and the images taken on the way there hold most of that space.
//! What no kept image saw reads as floor where the ray meets the floor within range (unseen
//! space is free), else as no reading.

use std::collections::VecDeque;
use std::str::FromStr;

use serde::Serialize;

use crate::camera::{CameraPose, DEFAULT_MAX_DEPTH, DEFAULT_MIN_DEPTH, ImageSizeError, Intrinsics};
use crate::{RobotBody, RobotId};

/// Depth images kept per episode: 4 s of decisions at the evaluator's 0.4 s latency.
pub const KEPT_FRAMES: usize = 10;

/// Farthest (m) a virtual camera may sit from the base.
const MAX_OFFSET_M: f64 = 2.0;

/// Why a virtual camera was refused, or could not take an image.
#[derive(Debug, PartialEq, thiserror::Error)]
pub enum VirtualCameraError {
    #[error("a virtual camera must be within ±{MAX_OFFSET_M} m of the base, got {0}")]
    Offset(f64),
    #[error(transparent)]
    Size(#[from] ImageSizeError),
}

/// Checks a virtual camera's forward offset (m from the base).
pub fn check_offset(forward_m: f64) -> Result<(), VirtualCameraError> {
    if forward_m.is_finite() && forward_m.abs() <= MAX_OFFSET_M {
        Ok(())
    } else {
        Err(VirtualCameraError::Offset(forward_m))
    }
}

/// Which camera a robot's policy sees through: `ROBOT=M` on the command line, a virtual
/// camera M m forward of its base (`dingo=0.0`), or `ROBOT=off`, the robot's own camera.
/// It overrides the embodiment's `camera.virtual_forward_m`.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct VirtualMount {
    pub robot: RobotId,
    /// `None`: the robot's own camera.
    pub forward_m: Option<f64>,
}

impl FromStr for VirtualMount {
    type Err = String;

    fn from_str(arg: &str) -> Result<VirtualMount, String> {
        let usage =
            || format!("takes ROBOT=M (metres forward of the base) or ROBOT=off, got `{arg}`");
        let (robot, m) = arg.split_once('=').ok_or_else(usage)?;
        let robot = match RobotId::parse_list(robot).map_err(|e| e.to_string())?[..] {
            [one] => one,
            _ => return Err(usage()),
        };
        let forward_m = match m.trim() {
            "off" => None,
            m => Some(m.parse::<f64>().map_err(|_| usage())?),
        };
        VirtualMount::new(robot, forward_m).map_err(|e| format!("`{arg}`: {e}"))
    }
}

impl VirtualMount {
    /// A mount within ±2 m of the base, or the robot's own camera.
    pub fn new(robot: RobotId, forward_m: Option<f64>) -> Result<VirtualMount, VirtualCameraError> {
        forward_m.map(check_offset).transpose()?;
        Ok(VirtualMount { robot, forward_m })
    }

    /// What `mounts` say of `robot`'s camera, the last word winning; `None` if nothing.
    pub fn find(mounts: &[VirtualMount], robot: RobotId) -> Option<Option<f64>> {
        mounts
            .iter()
            .rev()
            .find(|m| m.robot == robot)
            .map(|m| m.forward_m)
    }
}

/// Widest square (pixels) one kept reading is drawn as.
const MAX_SPLAT_PX: usize = 4;

/// A kept reading: its world position (m) and the width (m) of the pixel it was read by.
#[derive(Clone, Copy)]
struct Point {
    position: [f64; 3],
    width_m: f64,
}

/// One env's kept images, as world points.
#[derive(Clone)]
pub struct VirtualCamera {
    /// The virtual camera's forward offset from the base (m); height and pitch are the real
    /// mount's.
    forward_m: f64,
    frames: VecDeque<Vec<Point>>,
}

impl std::fmt::Debug for VirtualCamera {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("VirtualCamera")
            .field("forward_m", &self.forward_m)
            .field("kept", &self.frames.len())
            .finish()
    }
}

impl VirtualCamera {
    pub fn new(forward_m: f64) -> VirtualCamera {
        VirtualCamera {
            forward_m,
            frames: VecDeque::with_capacity(KEPT_FRAMES),
        }
    }

    /// How many images it keeps now.
    pub fn kept(&self) -> usize {
        self.frames.len()
    }

    /// Keeps `depth` (planar, m, row-major, 0 = no reading), taken by the camera `body`
    /// mounts on a robot at `xy`, `yaw`, and returns the image the virtual camera sees there.
    pub fn observe(
        &mut self,
        depth: &[f32],
        k: Intrinsics,
        body: &RobotBody,
        xy: [f64; 2],
        yaw: f64,
    ) -> Result<Vec<f32>, VirtualCameraError> {
        k.check_image(depth.len())?;
        let real = CameraPose::mounted(body, xy[0], xy[1], yaw);
        if self.frames.len() == KEPT_FRAMES {
            self.frames.pop_front();
        }
        self.frames.push_back(points(depth, k, &real));
        Ok(render(
            self.frames.iter().flatten(),
            k,
            &CameraPose::mounted(&self.body(body), xy[0], xy[1], yaw),
        ))
    }

    /// `body` with its camera where this virtual camera is: the mount its images are seen
    /// from.
    pub fn body(&self, body: &RobotBody) -> RobotBody {
        RobotBody {
            camera_forward: self.forward_m,
            ..*body
        }
    }
}

/// The world points of an image's readings.
fn points(depth: &[f32], k: Intrinsics, camera: &CameraPose) -> Vec<Point> {
    let [f, r, d] = camera.axes();
    depth
        .iter()
        .enumerate()
        .filter(|(_, z)| z.is_finite() && **z > 0.0)
        .map(|(i, &z)| {
            let (a, b) = ray(k, i % k.width as usize, i / k.width as usize);
            let z = f64::from(z);
            Point {
                position: std::array::from_fn(|j| {
                    camera.position[j] + z * (f[j] + a * r[j] + b * d[j])
                }),
                width_m: z / k.fx,
            }
        })
        .collect()
}

/// The pixel's ray slopes `(a, b)` (right and down per unit of forward).
fn ray(k: Intrinsics, u: usize, v: usize) -> (f64, f64) {
    (
        (u as f64 + 0.5 - k.cx) / k.fx,
        (v as f64 + 0.5 - k.cy) / k.fy,
    )
}

/// The nearest reading per pixel seen from `camera`, in the real camera's range, each drawn
/// as wide as the pixel that read it (so an image from further away leaves no gaps); the
/// floor where none falls.
fn render<'a>(
    points: impl Iterator<Item = &'a Point>,
    k: Intrinsics,
    camera: &CameraPose,
) -> Vec<f32> {
    let [f, r, d] = camera.axes();
    let dot = |a: &[f64; 3], b: &[f64; 3]| a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
    let (min, max) = (f64::from(DEFAULT_MIN_DEPTH), f64::from(DEFAULT_MAX_DEPTH));
    let (w, h) = (k.width as usize, k.height as usize);
    let mut image = vec![f32::INFINITY; w * h];
    for p in points {
        let q = [0, 1, 2].map(|j| p.position[j] - camera.position[j]);
        let z = dot(&q, &f);
        if !(min..=max).contains(&z) {
            continue;
        }
        let n = ((p.width_m * k.fx / z).ceil() as usize).clamp(1, MAX_SPLAT_PX);
        let half = (n - 1) as f64 / 2.0;
        let u0 = (k.fx * dot(&q, &r) / z + k.cx - half).floor();
        let v0 = (k.fy * dot(&q, &d) / z + k.cy - half).floor();
        for v in (0..n).map(|dv| v0 + dv as f64) {
            for u in (0..n).map(|du| u0 + du as f64) {
                if (0.0..w as f64).contains(&u) && (0.0..h as f64).contains(&v) {
                    let px = &mut image[v as usize * w + u as usize];
                    *px = px.min(z as f32);
                }
            }
        }
    }
    for (i, px) in image.iter_mut().enumerate() {
        if px.is_infinite() {
            let (a, b) = ray(k, i % w, i / w);
            // The ray's height change per unit of planar depth; the floor is z = 0.
            let dz = f[2] + a * r[2] + b * d[2];
            let t = -camera.position[2] / dz;
            *px = if dz < 0.0 && (min..=max).contains(&t) {
                t as f32
            } else {
                0.0
            };
        }
    }
    image
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::camera::DepthCamera;

    /// Dingo's camera: 64 x 48, 89° wide.
    fn dingo_camera() -> Intrinsics {
        Intrinsics::from_hfov(64, 48, 89f64.to_radians()).unwrap()
    }

    /// The image `body`'s camera takes at `xy`, `yaw` in a room of axis-aligned `walls`.
    fn image_in(
        walls: &[([f64; 3], [f64; 3])],
        body: &RobotBody,
        xy: [f64; 2],
        yaw: f64,
    ) -> Vec<f32> {
        DepthCamera::new(dingo_camera())
            .image_in_walls(walls, body, xy, yaw)
            .unwrap()
    }

    /// A wall 1.2 m ahead and a box to the right of the robot's front corner.
    const ROOM: [([f64; 3], [f64; 3]); 2] = [
        ([1.2, -1.5, 0.0], [1.4, 1.5, 2.0]),
        ([0.3, -0.9, 0.0], [0.6, -0.45, 0.5]),
    ];

    /// The share of `truth`'s readings nearer than 4.5 m that `image` reads within 10 % (at
    /// the 5 m far limit a hair's difference is a reading or none; a drawn point's depth is
    /// its own, not its pixel centre's, and on the far floor one row spans 15 %).
    fn agreement(image: &[f32], truth: &[f32]) -> f64 {
        let near = |b: f32| b > 0.0 && b < 4.5;
        let (mut n, mut close) = (0, 0);
        for (&a, &b) in image.iter().zip(truth).filter(|&(_, &b)| near(b)) {
            n += 1;
            close += usize::from((a - b).abs() <= 0.1 * b);
        }
        close as f64 / n as f64
    }

    #[test]
    fn the_virtual_camera_sees_what_a_real_camera_there_sees() {
        let (dingo, k) = (RobotId::Dingo.body(), dingo_camera());
        let back = RobotBody {
            camera_forward: 0.08,
            ..dingo
        };
        let truth = image_in(&ROOM, &back, [0.0, 0.0], 0.0);
        let real = image_in(&ROOM, &dingo, [0.0, 0.0], 0.0);
        // What the real camera misses of the view from behind it.
        let missed = agreement(&real, &truth);
        let mut one = VirtualCamera::new(0.08);
        let from_one = agreement(
            &one.observe(&real, k, &dingo, [0.0, 0.0], 0.0).unwrap(),
            &truth,
        );
        // The robot drove up from 0.6 m behind: that image saw the box beside the front.
        let mut two = VirtualCamera::new(0.08);
        let earlier = image_in(&ROOM, &dingo, [-0.6, 0.0], 0.0);
        two.observe(&earlier, k, &dingo, [-0.6, 0.0], 0.0).unwrap();
        let virtual_two = two.observe(&real, k, &dingo, [0.0, 0.0], 0.0).unwrap();
        let from_two = agreement(&virtual_two, &truth);
        assert!(
            missed < 0.6 && from_one > 0.7 && from_two > from_one + 0.1 && from_two > 0.95,
            "real {missed:.3}, virtual from one image {from_one:.3}, from two {from_two:.3}"
        );
        // In the open every pixel below the horizon is floor, seen or not.
        let open = image_in(&[], &dingo, [0.0, 0.0], 0.0);
        let floor = VirtualCamera::new(0.08)
            .observe(&open, k, &dingo, [0.0, 0.0], 0.0)
            .unwrap();
        let open_truth = image_in(&[], &back, [0.0, 0.0], 0.0);
        assert!(agreement(&floor, &open_truth) > 0.99);
        // At its own mount the virtual camera gives back the image.
        let same = VirtualCamera::new(dingo.camera_forward)
            .observe(&real, k, &dingo, [0.0, 0.0], 0.0)
            .unwrap();
        assert!(agreement(&same, &real) > 0.99);
    }

    #[test]
    fn a_mount_is_a_robot_and_an_offset_and_anything_else_is_refused() {
        assert_eq!(
            "dingo=0.0".parse(),
            Ok(VirtualMount {
                robot: RobotId::Dingo,
                forward_m: Some(0.0)
            })
        );
        let off: VirtualMount = "dingo=off".parse().unwrap();
        assert_eq!(off.forward_m, None);
        // The last word on a robot wins; a robot not named is left to its embodiment.
        let mounts = [VirtualMount::new(RobotId::Dingo, Some(0.1)).unwrap(), off];
        assert_eq!(VirtualMount::find(&mounts, RobotId::Dingo), Some(None));
        assert_eq!(VirtualMount::find(&mounts, RobotId::G1), None);
        assert_eq!(
            VirtualMount::new(RobotId::G1, Some(2.5)),
            Err(VirtualCameraError::Offset(2.5))
        );
        assert_eq!(
            "quadruped=-0.1".parse::<VirtualMount>().map(|m| m.robot),
            Ok(RobotId::Go2)
        );
        for (bad, says) in [
            ("dingo", "takes ROBOT=M"),
            ("spot=0.1", "spot"),
            ("dingo,g1=0.1", "takes ROBOT=M"),
            ("dingo=far", "takes ROBOT=M"),
            ("dingo=3", "within ±2 m"),
            ("dingo=NaN", "within ±2 m"),
        ] {
            let e = bad.parse::<VirtualMount>().unwrap_err();
            assert!(e.contains(says), "{bad}: {e}");
        }
    }

    #[test]
    fn an_image_of_another_size_is_refused_and_old_images_are_dropped() {
        let (dingo, k) = (RobotId::Dingo.body(), dingo_camera());
        let mut camera = VirtualCamera::new(0.08);
        let e = camera
            .observe(&[1.0; 10], k, &dingo, [0.0, 0.0], 0.0)
            .unwrap_err();
        assert!(
            matches!(e, VirtualCameraError::Size(ImageSizeError { got: 10, .. })),
            "{e}"
        );
        let open = image_in(&[], &dingo, [0.0, 0.0], 0.0);
        for _ in 0..KEPT_FRAMES + 3 {
            camera.observe(&open, k, &dingo, [0.0, 0.0], 0.0).unwrap();
        }
        assert_eq!(camera.kept(), KEPT_FRAMES);
    }
}
