//! The robots' depth camera: pinhole intrinsics, a camera pose from a robot's mount, and a
//! batched renderer of planar depth images.
//!
//! Depth is the distance along the optical axis (what a real depth camera and Isaac's
//! `distance_to_image_plane` report), in metres, with 0 for "no reading".

use rayon::prelude::*;

use crate::SceneError;
use crate::raycast::SceneRaycaster;
use crate::robot::RobotBody;
use crate::spec::SceneSpec;
use crate::world::SceneWorld;

/// The reference robots' camera: 640 x 360 pixels with fx = fy = 326.4 px (about 89° of
/// horizontal field of view).
pub const REFERENCE_WIDTH: u32 = 640;
pub const REFERENCE_HEIGHT: u32 = 360;
pub const REFERENCE_FOCAL_PX: f64 = 326.4;

/// Default valid depth range (m), that of the reference camera.
pub const DEFAULT_MIN_DEPTH: f32 = 0.1;
pub const DEFAULT_MAX_DEPTH: f32 = 5.0;

/// A depth image that is not the camera's size.
#[derive(Clone, Copy, Debug, PartialEq, thiserror::Error)]
#[error("depth image has {got} values, the camera {width}x{height} has {want}")]
pub struct ImageSizeError {
    pub got: usize,
    pub want: usize,
    pub width: u32,
    pub height: u32,
}

/// Pinhole intrinsics in pixels.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Intrinsics {
    pub width: u32,
    pub height: u32,
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
}

impl Intrinsics {
    /// Square pixels, principal point at the image centre, the given horizontal field of view.
    pub fn from_hfov(width: u32, height: u32, hfov_rad: f64) -> Result<Intrinsics, SceneError> {
        if !(hfov_rad > 0.0 && hfov_rad < std::f64::consts::PI) {
            return Err(SceneError::invalid(format!(
                "horizontal field of view must be in (0, π) rad, got {hfov_rad}"
            )));
        }
        Intrinsics::centred(
            width,
            height,
            f64::from(width) / 2.0 / (hfov_rad / 2.0).tan(),
        )
    }

    /// The reference camera scaled to `width` x `height`, keeping its horizontal field of view.
    pub fn reference(width: u32, height: u32) -> Result<Intrinsics, SceneError> {
        let focal = REFERENCE_FOCAL_PX * f64::from(width) / f64::from(REFERENCE_WIDTH);
        Intrinsics::centred(width, height, focal)
    }

    fn centred(width: u32, height: u32, focal: f64) -> Result<Intrinsics, SceneError> {
        let intrinsics = Intrinsics {
            width,
            height,
            fx: focal,
            fy: focal,
            cx: f64::from(width) / 2.0,
            cy: f64::from(height) / 2.0,
        };
        intrinsics.validate()?;
        Ok(intrinsics)
    }

    /// Checks what the fields allow but a camera cannot have: an empty image, a focal length
    /// that is not positive, non-finite numbers.
    pub fn validate(&self) -> Result<(), SceneError> {
        if self.width == 0 || self.height == 0 {
            return Err(SceneError::invalid(format!(
                "camera image must not be empty, got {} x {}",
                self.width, self.height
            )));
        }
        let focal_ok = [self.fx, self.fy].iter().all(|f| f.is_finite() && *f > 0.0);
        if !focal_ok || !self.cx.is_finite() || !self.cy.is_finite() {
            return Err(SceneError::invalid(format!(
                "camera intrinsics must be finite with positive focal lengths, got {self:?}"
            )));
        }
        Ok(())
    }

    /// Pixels per image.
    pub fn pixel_count(&self) -> usize {
        self.width as usize * self.height as usize
    }

    /// Refuses an image of `len` values that is not one of this camera's.
    pub fn check_image(&self, len: usize) -> Result<(), ImageSizeError> {
        if len == self.pixel_count() {
            Ok(())
        } else {
            Err(ImageSizeError {
                got: len,
                want: self.pixel_count(),
                width: self.width,
                height: self.height,
            })
        }
    }

    /// Horizontal field of view (rad).
    pub fn hfov(&self) -> f64 {
        2.0 * (f64::from(self.width) / 2.0 / self.fx).atan()
    }
}

/// Where a camera is and where it looks. World z is up; at `yaw = 0` the camera looks along
/// +x, and positive `pitch` tilts it down.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CameraPose {
    pub position: [f64; 3],
    pub yaw: f64,
    pub pitch: f64,
}

impl CameraPose {
    /// The camera of a robot standing at `(x, y)` with heading `yaw`.
    pub fn mounted(body: &RobotBody, x: f64, y: f64, yaw: f64) -> CameraPose {
        let (sin, cos) = yaw.sin_cos();
        CameraPose {
            position: [
                x + cos * body.camera_forward,
                y + sin * body.camera_forward,
                body.camera_height,
            ],
            yaw,
            pitch: body.camera_pitch,
        }
    }

    fn validate(&self) -> Result<(), SceneError> {
        let mut numbers = self.position.iter().chain([&self.yaw, &self.pitch]);
        if numbers.all(|v| v.is_finite()) {
            Ok(())
        } else {
            Err(SceneError::invalid(format!(
                "camera pose must be finite, got {self:?}"
            )))
        }
    }
}

/// A depth camera: intrinsics plus the range it reads.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct DepthCamera {
    pub intrinsics: Intrinsics,
    /// Nearer surfaces read 0 (m).
    pub min_depth: f32,
    /// Farther surfaces read 0 (m).
    pub max_depth: f32,
}

impl DepthCamera {
    /// A camera with the default depth range.
    pub fn new(intrinsics: Intrinsics) -> DepthCamera {
        DepthCamera {
            intrinsics,
            min_depth: DEFAULT_MIN_DEPTH,
            max_depth: DEFAULT_MAX_DEPTH,
        }
    }

    /// Renders one planar depth image, row-major, top row first, into `out`
    /// (`width · height` values), with the fast caster, on the calling thread.
    pub fn render(
        &self,
        caster: &SceneRaycaster,
        pose: &CameraPose,
        out: &mut [f32],
    ) -> Result<(), SceneError> {
        self.render_with(std::slice::from_ref(pose), out, false, |o, d, max_t| {
            caster.cast(o, d, max_t)
        })
    }

    /// [`DepthCamera::render`] into a new image.
    pub fn image(
        &self,
        caster: &SceneRaycaster,
        pose: &CameraPose,
    ) -> Result<Vec<f32>, SceneError> {
        let mut image = vec![0.0; self.intrinsics.pixel_count()];
        self.render(caster, pose, &mut image)?;
        Ok(image)
    }

    /// The image this camera, mounted as `body` says on a robot at `xy`, `yaw`, takes in a
    /// room of axis-aligned `walls` ([`SceneSpec::walls`]): a view built in code.
    pub fn image_in_walls(
        &self,
        walls: &[([f64; 3], [f64; 3])],
        body: &RobotBody,
        xy: [f64; 2],
        yaw: f64,
    ) -> Result<Vec<f32>, SceneError> {
        let spec = SceneSpec::walls("walls", walls);
        let pose = CameraPose::mounted(body, xy[0], xy[1], yaw);
        self.image(&SceneRaycaster::new(&spec)?, &pose)
    }

    /// Renders one image per pose, one after the other in `out`, in parallel over cameras.
    pub fn render_batch(
        &self,
        caster: &SceneRaycaster,
        poses: &[CameraPose],
        out: &mut [f32],
    ) -> Result<(), SceneError> {
        self.render_with(poses, out, true, |o, d, max_t| caster.cast(o, d, max_t))
    }

    /// Like [`DepthCamera::render`], through rapier's query pipeline: the benchmark baseline.
    pub fn render_with_world(
        &self,
        world: &SceneWorld,
        pose: &CameraPose,
        out: &mut [f32],
    ) -> Result<(), SceneError> {
        self.render_with(std::slice::from_ref(pose), out, false, |o, d, max_t| {
            world.cast_ray(o, d, max_t)
        })
    }

    fn render_with(
        &self,
        poses: &[CameraPose],
        out: &mut [f32],
        parallel: bool,
        cast: impl Fn([f32; 3], [f32; 3], f32) -> Option<f32> + Sync,
    ) -> Result<(), SceneError> {
        self.validate()?;
        let pixels = self.intrinsics.pixel_count();
        if poses.len().checked_mul(pixels) != Some(out.len()) {
            return Err(SceneError::invalid(format!(
                "depth buffer holds {} values, {} images of {} x {} need {}",
                out.len(),
                poses.len(),
                self.intrinsics.width,
                self.intrinsics.height,
                poses.len().saturating_mul(pixels)
            )));
        }
        poses.iter().try_for_each(CameraPose::validate)?;
        // `pixels > 0` after validation, as chunking requires.
        if parallel {
            out.par_chunks_mut(pixels)
                .zip(poses.par_iter())
                .for_each(|(image, pose)| self.fill(pose, image, &cast));
        } else {
            for (image, pose) in out.chunks_mut(pixels).zip(poses) {
                self.fill(pose, image, &cast);
            }
        }
        Ok(())
    }

    fn validate(&self) -> Result<(), SceneError> {
        self.intrinsics.validate()?;
        if !(self.min_depth >= 0.0 && self.min_depth < self.max_depth && self.max_depth.is_finite())
        {
            return Err(SceneError::invalid(format!(
                "depth range must satisfy 0 <= min < max < inf, got {} .. {}",
                self.min_depth, self.max_depth
            )));
        }
        Ok(())
    }

    fn fill(
        &self,
        pose: &CameraPose,
        image: &mut [f32],
        cast: &(impl Fn([f32; 3], [f32; 3], f32) -> Option<f32> + Sync),
    ) {
        let k = &self.intrinsics;
        let [forward, right, down] = pose.axes();
        let origin = pose.position.map(|v| v as f32);
        image
            .chunks_mut(k.width as usize)
            .enumerate()
            .for_each(|(v, row)| {
                let b = (v as f64 + 0.5 - k.cy) / k.fy;
                for (u, depth) in row.iter_mut().enumerate() {
                    let a = (u as f64 + 0.5 - k.cx) / k.fx;
                    // The forward component is 1, so the ray parameter is the planar depth
                    // and casting up to `max_depth` cuts at the far plane.
                    let dir = [0, 1, 2].map(|i| (forward[i] + a * right[i] + b * down[i]) as f32);
                    *depth = match cast(origin, dir, self.max_depth) {
                        Some(t) if t >= self.min_depth => t,
                        _ => 0.0,
                    };
                }
            });
    }
}

impl CameraPose {
    /// The optical frame's z (forward), x (right) and y (down) axes in the world: a pixel
    /// `(u, v)` with planar depth `d` is at `position + d · (forward + a · right + b · down)`,
    /// `a = (u + 0.5 − cx) / fx`, `b = (v + 0.5 − cy) / fy`.
    pub fn axes(&self) -> [[f64; 3]; 3] {
        let (sy, cy) = self.yaw.sin_cos();
        let (sp, cp) = self.pitch.sin_cos();
        let forward = [cy * cp, sy * cp, -sp];
        let right = [sy, -cy, 0.0];
        // forward × right.
        let down = [-cy * sp, -sy * sp, -cp];
        [forward, right, down]
    }
}

/// A planar depth image of camera `from` resampled onto camera `to` (same optical centre and
/// axes, other resolution and intrinsics). Each target pixel takes the median of the valid
/// source readings whose centres fall inside its footprint (the nearest source pixel when the
/// footprint holds none); readings outside `[min_depth, max_depth]` and target pixels outside
/// the source's field of view become 0, "no reading", as the simulator renders them.
pub fn remap_depth(
    depth: &[f32],
    from: &Intrinsics,
    to: &Intrinsics,
    min_depth: f32,
    max_depth: f32,
) -> Vec<f32> {
    // One image axis: the source pixel range whose centres lie in target pixel i's span.
    let span = |i: u32, to_f: f64, to_c: f64, f: f64, c: f64, n: u32| {
        let a = (f64::from(i) - to_c) / to_f * f + c;
        let b = (f64::from(i) + 1.0 - to_c) / to_f * f + c;
        let (first, last) = (
            (a - 0.5).ceil().max(0.0),
            ((b - 0.5).ceil() - 1.0).min(f64::from(n) - 1.0),
        );
        if first <= last {
            Some((first as usize, last as usize))
        } else {
            let centre = ((a + b) / 2.0).floor();
            (centre >= 0.0 && centre < f64::from(n)).then_some((centre as usize, centre as usize))
        }
    };
    let sw = from.width as usize;
    let mut out = Vec::with_capacity(to.pixel_count());
    let mut window = Vec::new();
    for v in 0..to.height {
        let rows = span(v, to.fy, to.cy, from.fy, from.cy, from.height);
        for u in 0..to.width {
            let cols = span(u, to.fx, to.cx, from.fx, from.cx, from.width);
            let (Some((r0, r1)), Some((c0, c1))) = (rows, cols) else {
                out.push(0.0);
                continue;
            };
            window.clear();
            for r in r0..=r1 {
                let row = &depth[r * sw..(r + 1) * sw];
                window.extend(
                    row[c0..=c1]
                        .iter()
                        .copied()
                        .filter(|d| *d > 0.0 && d.is_finite()),
                );
            }
            let d = if window.is_empty() {
                0.0
            } else {
                let mid = window.len() / 2;
                *window.select_nth_unstable_by(mid, f32::total_cmp).1
            };
            out.push(if d >= min_depth && d <= max_depth {
                d
            } else {
                0.0
            });
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::robot::RobotId;
    use crate::spec::{
        Floor, Primitive, SCENE_FORMAT_VERSION, SceneKind, SceneSpec, SemanticClass, Shape,
    };

    fn spec(primitives: Vec<Primitive>) -> SceneSpec {
        SceneSpec {
            format_version: SCENE_FORMAT_VERSION,
            id: "camera-test".into(),
            kind: SceneKind::Imported,
            seed: 0,
            floor: Floor {
                min: [-10.0, -10.0],
                max: [10.0, 10.0],
            },
            primitives,
        }
    }

    fn wall(min: [f64; 3], max: [f64; 3]) -> Primitive {
        Primitive::new(SemanticClass::Wall, Shape::aabb(min, max))
    }

    /// Odd sizes, so that the centre pixel's ray is the optical axis.
    fn camera() -> DepthCamera {
        DepthCamera::new(Intrinsics::reference(65, 37).unwrap())
    }

    fn render(camera: &DepthCamera, spec: &SceneSpec, pose: CameraPose) -> Vec<f32> {
        let caster = SceneRaycaster::new(spec).unwrap();
        let mut out = vec![f32::NAN; camera.intrinsics.pixel_count()];
        camera.render(&caster, &pose, &mut out).unwrap();
        out
    }

    fn level(position: [f64; 3], yaw: f64) -> CameraPose {
        CameraPose {
            position,
            yaw,
            pitch: 0.0,
        }
    }

    /// The ray direction of pixel `(u, v)` in the optical frame, with unit forward component.
    fn pixel_ray(k: &Intrinsics, u: u32, v: u32) -> (f64, f64) {
        (
            (f64::from(u) + 0.5 - k.cx) / k.fx,
            (f64::from(v) + 0.5 - k.cy) / k.fy,
        )
    }

    #[test]
    fn intrinsics_follow_the_reference_camera() {
        let k = Intrinsics::reference(REFERENCE_WIDTH, REFERENCE_HEIGHT).unwrap();
        assert_eq!((k.fx, k.fy, k.cx, k.cy), (326.4, 326.4, 320.0, 180.0));
        assert!((k.hfov().to_degrees() - 88.87).abs() < 0.01, "{}", k.hfov());
        let half = Intrinsics::reference(320, 180).unwrap();
        assert!((half.fx - 163.2).abs() < 1e-9 && (half.hfov() - k.hfov()).abs() < 1e-12);
        let ninety = Intrinsics::from_hfov(100, 50, std::f64::consts::FRAC_PI_2).unwrap();
        assert!((ninety.fx - 50.0).abs() < 1e-9 && ninety.fy == ninety.fx);
        assert_eq!((ninety.cx, ninety.cy), (50.0, 25.0));

        assert!(Intrinsics::reference(0, 360).is_err());
        assert!(Intrinsics::from_hfov(640, 0, 1.5).is_err());
        for hfov in [0.0, -1.0, std::f64::consts::PI, f64::NAN] {
            assert!(Intrinsics::from_hfov(640, 360, hfov).is_err(), "{hfov}");
        }
    }

    #[test]
    fn mounted_pose_uses_the_robot_camera() {
        let body = RobotId::Go2.body();
        let yaw = std::f64::consts::FRAC_PI_2;
        let pose = CameraPose::mounted(&body, 1.0, 2.0, yaw);
        assert!((pose.position[0] - 1.0).abs() < 1e-12);
        assert!((pose.position[1] - (2.0 + body.camera_forward)).abs() < 1e-12);
        assert_eq!(pose.position[2], body.camera_height);
        assert_eq!((pose.yaw, pose.pitch), (yaw, body.camera_pitch));
    }

    #[test]
    fn wall_reads_its_planar_distance_in_every_pixel() {
        let camera = camera();
        // Facing +x, and facing +y at a quarter turn.
        let walls = spec(vec![
            wall([2.0, -5.0, 0.0], [2.2, 5.0, 4.0]),
            wall([-5.0, 7.0, 0.0], [5.0, 7.2, 4.0]),
        ]);
        let image = render(&camera, &walls, level([0.0, 0.0, 1.5], 0.0));
        assert!(image.iter().all(|&d| (d - 2.0).abs() < 1e-4), "{image:?}");
        let image = render(
            &camera,
            &walls,
            level([-1.0, 5.0, 1.5], std::f64::consts::FRAC_PI_2),
        );
        assert!(image.iter().all(|&d| (d - 2.0).abs() < 1e-4), "{image:?}");
    }

    #[test]
    fn depth_outside_the_range_reads_zero() {
        let camera = camera();
        let k = camera.intrinsics;
        // A wall 6 m away: nothing in the upper half (which cannot see the floor) reads.
        let far = spec(vec![wall([6.0, -9.0, 0.0], [6.2, 9.0, 3.0])]);
        let image = render(&camera, &far, level([0.0, 0.0, 1.0], 0.0));
        assert!(
            image[..k.width as usize * (k.height as usize / 2)]
                .iter()
                .all(|&d| d == 0.0)
        );
        // The planar depth, not the Euclidean one, is cut: a wall at 4.99 m reads everywhere.
        let near_limit = spec(vec![wall([4.99, -9.0, 0.0], [5.2, 9.0, 9.0])]);
        let image = render(&camera, &near_limit, level([0.0, 0.0, 4.0], 0.0));
        assert!(image.iter().all(|&d| (d - 4.99).abs() < 1e-4));
        // Closer than 0.1 m reads zero too, even though the wall is hit first.
        let close = spec(vec![wall([0.05, -9.0, 0.0], [0.2, 9.0, 3.0])]);
        let image = render(&camera, &close, level([0.0, 0.0, 1.0], 0.0));
        assert!(image.iter().all(|&d| d == 0.0));
    }

    #[test]
    fn box_and_cylinder_read_their_analytic_depths() {
        let camera = camera();
        let k = camera.intrinsics;
        let (d, r) = (2.5, 0.3);
        let scene = spec(vec![
            Primitive::new(
                SemanticClass::Pillar,
                Shape::Cylinder {
                    center: [d, 0.0, 1.0],
                    radius: r,
                    half_height: 1.0,
                },
            ),
            // A box turned 45°, its corner towards the camera, looking along -x.
            Primitive::new(
                SemanticClass::Cabinet,
                Shape::Cuboid {
                    center: [-3.0, 0.0, 1.0],
                    half_extents: [0.4, 0.4, 1.0],
                    yaw: std::f64::consts::FRAC_PI_4,
                },
            ),
        ]);
        let (cu, cv) = (k.width / 2, k.height / 2);
        let at = |image: &[f32], u: u32, v: u32| image[(v * k.width + u) as usize];

        let image = render(&camera, &scene, level([0.0, 0.0, 1.0], 0.0));
        assert!((at(&image, cu, cv) - (d - r) as f32).abs() < 1e-4);
        for du in [-3i32, -1, 2, 3] {
            let u = cu.saturating_add_signed(du);
            // The ray (1, -a) in xy meets the circle |p - (d, 0)| = r at the smaller root of
            // (1 + a²)t² - 2dt + d² - r² = 0; t is the planar depth.
            let (a, _) = pixel_ray(&k, u, cv);
            let q = 1.0 + a * a;
            let want = (d - (d * d - q * (d * d - r * r)).sqrt()) / q;
            for v in [cv - 3, cv, cv + 4] {
                assert!((f64::from(at(&image, u, v)) - want).abs() < 1e-4, "{u} {v}");
            }
        }
        // Beside the cylinder there is nothing at eye level.
        assert_eq!(at(&image, cu + 8, cv), 0.0);

        let image = render(
            &camera,
            &scene,
            level([0.0, 0.0, 1.0], std::f64::consts::PI),
        );
        // The near faces are |y| = x - c with the corner at c = 3 - 0.4·√2 ahead, so the
        // pixel with lateral slope a reads c / (1 - |a|).
        let c = 3.0 - 0.4 * 2f64.sqrt();
        for du in [-5i32, -3, 0, 2, 5] {
            let u = cu.saturating_add_signed(du);
            let (a, _) = pixel_ray(&k, u, cv);
            let want = c / (1.0 - a.abs());
            assert!(
                (f64::from(at(&image, u, cv - 2)) - want).abs() < 1e-4,
                "{u}"
            );
        }
    }

    #[test]
    fn pitched_camera_sees_the_floor_at_its_analytic_depth() {
        let camera = camera();
        let k = camera.intrinsics;
        let body = RobotId::Dingo.body();
        let pose = CameraPose::mounted(&body, 0.0, 0.0, 0.7);
        let image = render(&camera, &spec(Vec::new()), pose);
        // A ray with optical-frame slope b descends sin p + b cos p per unit of depth.
        let (sp, cp) = body.camera_pitch.sin_cos();
        let mut seen = 0;
        for v in 0..k.height {
            let (_, b) = pixel_ray(&k, 0, v);
            let want = body.camera_height / (sp + b * cp);
            let valid = want > 0.0 && want <= f64::from(DEFAULT_MAX_DEPTH);
            for u in 0..k.width {
                let got = f64::from(image[(v * k.width + u) as usize]);
                if valid {
                    assert!((got - want).abs() < 1e-4, "{u} {v}: {got} vs {want}");
                    seen += 1;
                } else {
                    assert_eq!(got, 0.0, "{u} {v}");
                }
            }
        }
        assert!(seen > 0 && seen < k.pixel_count());
        let centre = image[(k.height / 2 * k.width + k.width / 2) as usize];
        assert!((f64::from(centre) - body.camera_height / sp).abs() < 1e-4);
    }

    /// A room with boxes, a yawed box and cylinders, seen from a few robots.
    fn room() -> (SceneSpec, Vec<CameraPose>) {
        let cylinder = |center, radius| {
            Primitive::new(
                SemanticClass::Pillar,
                Shape::Cylinder {
                    center,
                    radius,
                    half_height: 0.6,
                },
            )
        };
        let scene = spec(vec![
            wall([3.0, -4.0, 0.0], [3.2, 4.0, 2.5]),
            wall([-3.2, -4.0, 0.0], [-3.0, 4.0, 2.5]),
            wall([-3.0, 3.8, 0.0], [3.0, 4.0, 2.5]),
            cylinder([1.5, 0.5, 0.6], 0.3),
            cylinder([-1.0, 2.0, 0.6], 0.5),
            Primitive::new(
                SemanticClass::Table,
                Shape::Cuboid {
                    center: [1.0, -1.5, 0.7],
                    half_extents: [0.6, 0.4, 0.03],
                    yaw: 0.4,
                },
            ),
        ]);
        let poses = RobotId::ALL
            .iter()
            .zip([0.0, 1.2, 2.5])
            .map(|(id, yaw)| CameraPose::mounted(&id.body(), -0.5, 0.0, yaw))
            .collect();
        (scene, poses)
    }

    #[test]
    fn batch_matches_single_renders_and_rapier_baseline() {
        let camera = DepthCamera::new(Intrinsics::reference(160, 90).unwrap());
        let pixels = camera.intrinsics.pixel_count();
        let (scene, poses) = room();
        let caster = SceneRaycaster::new(&scene).unwrap();
        let world = SceneWorld::new(&scene).unwrap();
        let mut batch = vec![f32::NAN; pixels * poses.len()];
        camera.render_batch(&caster, &poses, &mut batch).unwrap();
        for (pose, image) in poses.iter().zip(batch.chunks(pixels)) {
            let mut single = vec![f32::NAN; pixels];
            camera.render(&caster, pose, &mut single).unwrap();
            assert_eq!(single, image);

            let mut baseline = vec![f32::NAN; pixels];
            camera
                .render_with_world(&world, pose, &mut baseline)
                .unwrap();
            // Rapier's GJK cylinders may disagree on the few rays that graze a silhouette.
            let agree = image
                .iter()
                .zip(&baseline)
                .filter(|(a, b)| (*a - *b).abs() < 1e-3)
                .count();
            assert!(agree * 1000 >= pixels * 995, "{agree} of {pixels}");
            assert!(image.iter().filter(|&&d| d > 0.0).count() * 2 > pixels);
        }
    }

    #[test]
    fn bad_buffers_and_parameters_are_errors() {
        let camera = camera();
        let (scene, poses) = room();
        let caster = SceneRaycaster::new(&scene).unwrap();
        let world = SceneWorld::new(&scene).unwrap();
        let pixels = camera.intrinsics.pixel_count();
        let mut short = vec![0.0; pixels - 1];
        assert!(camera.render(&caster, &poses[0], &mut short).is_err());
        assert!(
            camera
                .render_with_world(&world, &poses[0], &mut short)
                .is_err()
        );
        let mut one = vec![0.0; pixels];
        assert!(camera.render_batch(&caster, &poses, &mut one).is_err());
        assert!(camera.render_batch(&caster, &[], &mut []).is_ok());

        let mut bad_pose = poses[0];
        bad_pose.yaw = f64::NAN;
        assert!(camera.render(&caster, &bad_pose, &mut one).is_err());
        let mut bad = camera;
        bad.min_depth = 6.0;
        assert!(bad.render(&caster, &poses[0], &mut one).is_err());
        bad = camera;
        bad.intrinsics.fx = 0.0;
        assert!(bad.render(&caster, &poses[0], &mut one).is_err());
        bad.intrinsics = Intrinsics {
            width: 0,
            ..camera.intrinsics
        };
        assert!(bad.render(&caster, &poses[0], &mut []).is_err());
    }

    #[test]
    fn remapping_onto_the_same_camera_is_the_identity_and_a_wider_one_gives_no_reading_outside() {
        let k = Intrinsics::reference(64, 48).unwrap();
        let depth: Vec<f32> = (0..64 * 48).map(|i| 0.5 + (i % 97) as f32 * 0.04).collect();
        assert_eq!(remap_depth(&depth, &k, &k, 0.1, 5.0), depth);
        // A 10x finer source with a constant plane reads the plane everywhere it overlaps.
        let fine = Intrinsics::reference(640, 480).unwrap();
        let plane = vec![2.5f32; 640 * 480];
        let out = remap_depth(&plane, &fine, &k, 0.1, 5.0);
        assert!(out.iter().all(|&d| d == 2.5), "{out:?}");
        // A narrower source leaves the target's border without readings.
        let narrow = Intrinsics::from_hfov(64, 48, 45f64.to_radians()).unwrap();
        let out = remap_depth(&vec![2.0; 64 * 48], &narrow, &k, 0.1, 5.0);
        assert_eq!(out[0], 0.0);
        assert_eq!(out[24 * 64 + 32], 2.0);
        // Out-of-range readings and holes are "no reading"; a median ignores isolated holes.
        let mut noisy = vec![3.0f32; 640 * 480];
        noisy[0] = 0.0;
        noisy[1] = 9.0;
        let out = remap_depth(&noisy, &fine, &k, 0.1, 5.0);
        assert_eq!(out[0], 3.0);
        let far = remap_depth(&vec![7.0; 64 * 48], &k, &k, 0.1, 5.0);
        assert!(far.iter().all(|&d| d == 0.0));
    }
}
