//! The policy's depth image from a virtual camera behind the real one (docs/METHOD.md,
//! "Virtual camera"): the points of an episode's last depth images, placed in the world by
//! odometry, drawn again from the real mount moved to another forward offset. A camera near
//! the front of a wide body does not see the space beside its own front corners; the same
//! camera further back does, and the images taken on the way there hold most of that space.
//! What no kept image saw reads as floor where the ray meets the floor within range (unseen
//! space is free, as on [`crate::depth_score::SeenMap`]), else as no reading.

use std::collections::VecDeque;
use std::str::FromStr;

use candle_core::{Device, Tensor};
use serde::Serialize;
use xnavdp_env::vec_env::{EnvError, VecEnv};
use xnavdp_scenes::camera::{CameraPose, DEFAULT_MAX_DEPTH, DEFAULT_MIN_DEPTH, Intrinsics};
use xnavdp_scenes::{RobotBody, RobotId};

use crate::depth_score::DepthScoreError;

/// Depth images kept per episode: 4 s of decisions at the evaluator's 0.4 s latency.
pub const KEPT_FRAMES: usize = 10;

/// Farthest (m) a virtual camera may sit from the base.
const MAX_OFFSET_M: f64 = 2.0;

/// A robot whose policy sees through a virtual camera at `forward_m` (m) forward of its base:
/// `ROBOT=M` on the command line (`--virtual-camera dingo=0.0`).
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct VirtualMount {
    pub robot: RobotId,
    pub forward_m: f64,
}

impl FromStr for VirtualMount {
    type Err = String;

    fn from_str(arg: &str) -> Result<VirtualMount, String> {
        let usage = || format!("takes ROBOT=M (metres forward of the base), got `{arg}`");
        let (robot, m) = arg.split_once('=').ok_or_else(usage)?;
        let robot = match RobotId::parse_list(robot).map_err(|e| e.to_string())?[..] {
            [one] => one,
            _ => return Err(usage()),
        };
        let forward_m: f64 = m.trim().parse().map_err(|_| usage())?;
        VirtualMount::new(robot, forward_m).map_err(|e| format!("`{arg}`: {e}"))
    }
}

impl VirtualMount {
    /// A mount within ±2 m of the base.
    pub fn new(robot: RobotId, forward_m: f64) -> Result<VirtualMount, String> {
        if !(forward_m.is_finite() && forward_m.abs() <= MAX_OFFSET_M) {
            return Err(format!(
                "the virtual camera of {} must be within ±{MAX_OFFSET_M} m of the base, got {forward_m}",
                robot.as_str()
            ));
        }
        Ok(VirtualMount { robot, forward_m })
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
    ) -> Result<Vec<f32>, DepthScoreError> {
        if depth.len() != k.pixel_count() {
            return Err(DepthScoreError::Size {
                got: depth.len(),
                want: k.pixel_count(),
                width: k.width,
                height: k.height,
            });
        }
        let real = CameraPose::mounted(body, xy[0], xy[1], yaw);
        if self.frames.len() == KEPT_FRAMES {
            self.frames.pop_front();
        }
        self.frames.push_back(points(depth, k, &real));
        let moved = RobotBody {
            camera_forward: self.forward_m,
            ..*body
        };
        Ok(render(
            self.frames.iter().flatten(),
            k,
            &CameraPose::mounted(&moved, xy[0], xy[1], yaw),
        ))
    }
}

/// The virtual cameras of a batch of envs: per robot a mount, per env the kept images of
/// the episode it is in (a new episode starts them afresh).
#[derive(Debug, Default)]
pub struct VirtualViews {
    mounts: Vec<VirtualMount>,
    cameras: Vec<Option<(Episode, VirtualCamera)>>,
}

/// An episode as its start and goal.
type Episode = ([f64; 2], [f64; 2]);

impl VirtualViews {
    /// One mount per robot (a later one for the same robot replaces an earlier).
    pub fn new(mounts: &[VirtualMount]) -> VirtualViews {
        let mut views = VirtualViews::default();
        for &m in mounts {
            views.mounts.retain(|o| o.robot != m.robot);
            views.mounts.push(m);
        }
        views
    }

    pub fn mounts(&self) -> &[VirtualMount] {
        &self.mounts
    }

    /// How many images each env keeps now (0 for an env whose robot has no virtual camera).
    pub fn kept(&self) -> Vec<usize> {
        let kept = |s: &Option<(_, VirtualCamera)>| s.as_ref().map_or(0, |(_, c)| c.kept());
        self.cameras.iter().map(kept).collect()
    }

    /// The envs' images as the policy sees them, [B, 1, h, w]: through their robot's
    /// virtual camera, or the real image for a robot without one.
    pub fn depth(&mut self, env: &VecEnv, device: &Device) -> Result<Tensor, EnvError> {
        let observations = env.observations();
        self.cameras.resize_with(env.len(), || None);
        let mut depth = Vec::new();
        for (i, slot) in self.cameras.iter_mut().enumerate() {
            let (o, e) = (observations[i], env.embodiment(i));
            let Some(forward_m) = self
                .mounts
                .iter()
                .find_map(|m| (m.robot == e.id).then_some(m.forward_m))
            else {
                depth.extend_from_slice(&o.depth);
                continue;
            };
            let episode = env.episode(i);
            let key = (episode.start, episode.goal);
            if slot.as_ref().is_some_and(|(k, _)| *k != key) {
                *slot = None;
            }
            let (_, camera) = slot.get_or_insert_with(|| (key, VirtualCamera::new(forward_m)));
            let (xy, yaw) = env.pose(i);
            depth.extend(camera.observe(&o.depth, e.intrinsics(), &e.body, xy, yaw)?);
        }
        let (h, w) = observations
            .first()
            .map_or((0, 0), |o| (o.height as usize, o.width as usize));
        Ok(Tensor::from_vec(depth, (env.len(), 1, h, w), device)?)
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
    use xnavdp_env::embodiment::Embodiment;
    use xnavdp_scenes::RobotId;

    use super::*;
    use crate::depth_score::tests::image_in;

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
        let dingo = Embodiment::builtin(RobotId::Dingo);
        let k = dingo.intrinsics();
        let back = RobotBody {
            camera_forward: 0.08,
            ..dingo.body
        };
        let truth = image_in(&ROOM, &back, [0.0, 0.0], 0.0);
        let real = image_in(&ROOM, &dingo.body, [0.0, 0.0], 0.0);
        // What the real camera misses of the view from behind it.
        let missed = agreement(&real, &truth);
        let mut one = VirtualCamera::new(0.08);
        let from_one = agreement(
            &one.observe(&real, k, &dingo.body, [0.0, 0.0], 0.0).unwrap(),
            &truth,
        );
        // The robot drove up from 0.6 m behind: that image saw the box beside the front.
        let mut two = VirtualCamera::new(0.08);
        let earlier = image_in(&ROOM, &dingo.body, [-0.6, 0.0], 0.0);
        two.observe(&earlier, k, &dingo.body, [-0.6, 0.0], 0.0)
            .unwrap();
        let virtual_two = two.observe(&real, k, &dingo.body, [0.0, 0.0], 0.0).unwrap();
        let from_two = agreement(&virtual_two, &truth);
        assert!(
            missed < 0.6 && from_one > 0.7 && from_two > from_one + 0.1 && from_two > 0.95,
            "real {missed:.3}, virtual from one image {from_one:.3}, from two {from_two:.3}"
        );
        // In the open every pixel below the horizon is floor, seen or not.
        let open = image_in(&[], &dingo.body, [0.0, 0.0], 0.0);
        let floor = VirtualCamera::new(0.08)
            .observe(&open, k, &dingo.body, [0.0, 0.0], 0.0)
            .unwrap();
        let open_truth = image_in(&[], &back, [0.0, 0.0], 0.0);
        assert!(agreement(&floor, &open_truth) > 0.99);
        // At its own mount the virtual camera gives back the image.
        let same = VirtualCamera::new(dingo.body.camera_forward)
            .observe(&real, k, &dingo.body, [0.0, 0.0], 0.0)
            .unwrap();
        assert!(agreement(&same, &real) > 0.99);
    }

    #[test]
    fn a_mount_is_a_robot_and_an_offset_and_anything_else_is_refused() {
        assert_eq!(
            "dingo=0.0".parse(),
            Ok(VirtualMount {
                robot: RobotId::Dingo,
                forward_m: 0.0
            })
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
        let dingo = Embodiment::builtin(RobotId::Dingo);
        let k = dingo.intrinsics();
        let mut camera = VirtualCamera::new(0.08);
        let e = camera
            .observe(&[1.0; 10], k, &dingo.body, [0.0, 0.0], 0.0)
            .unwrap_err();
        assert!(matches!(e, DepthScoreError::Size { got: 10, .. }), "{e}");
        let open = image_in(&[], &dingo.body, [0.0, 0.0], 0.0);
        for _ in 0..KEPT_FRAMES + 3 {
            camera
                .observe(&open, k, &dingo.body, [0.0, 0.0], 0.0)
                .unwrap();
        }
        assert_eq!(camera.kept(), KEPT_FRAMES);
    }
}
