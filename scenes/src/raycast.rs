//! Fast exact ray casting against a scene's static geometry, for the depth camera.
//!
//! Parry's generic cylinder ray cast runs an iterative support-map (GJK) loop, which makes
//! cylinders far dearer than boxes. Here both are closed-form: a yawed box is a slab test in
//! its own frame and an upright cylinder is a quadratic in xy clipped by its two caps. A
//! median-split BVH over the primitives keeps the cost per ray logarithmic, and everything is
//! f32 since a depth image needs millimetres, not nanometres.

use crate::SceneError;
use crate::spec::{SceneSpec, Shape};

/// Primitives per BVH leaf: small, since the exact tests cost about what a node test does.
const LEAF_SIZE: usize = 2;

/// Traversal stack size. A median split halves every node, so the tree is at most
/// ⌈log2(n)⌉ + 1 ≤ 33 levels deep for any `u32` count, and the stack holds at most one entry
/// per level plus one.
const STACK_SIZE: usize = 64;

/// Slack added around each primitive's bounding box so that f32 rounding of the bounds can
/// never cull a ray that the exact test would hit.
const AABB_PAD: f32 = 1e-4;

/// The first surface a ray meets.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RayHit {
    /// Ray parameter of the hit, in units of the ray direction.
    pub t: f32,
    /// The index in `SceneSpec::primitives` of what was hit; `None` for the floor.
    pub primitive: Option<usize>,
}

/// A scene's static geometry, prepared for fast ray casts. Immutable, so it is shared freely
/// between threads.
#[derive(Clone, Debug)]
pub struct SceneRaycaster {
    nodes: Vec<Node>,
    /// The primitives in leaf order.
    solids: Vec<Solid>,
    /// The primitive index of each entry of `solids`.
    primitive_index: Vec<u32>,
    /// The floor rectangle `[x_min, y_min, x_max, y_max]`; the floor fills z ≤ 0 under it.
    floor: [f32; 4],
}

impl SceneRaycaster {
    /// Prepares a scene; fails when the spec does not validate.
    pub fn new(spec: &SceneSpec) -> Result<SceneRaycaster, SceneError> {
        spec.validate()?;
        let count = u32::try_from(spec.primitives.len())
            .map_err(|_| SceneError::invalid("too many primitives for the ray caster"))?;
        let mut items: Vec<BuildItem> = spec
            .primitives
            .iter()
            .zip(0..count)
            .flat_map(|(p, index)| pieces(&p.shape).map(move |s| BuildItem::new(&s, index)))
            .collect();
        let mut nodes = Vec::with_capacity(2 * items.len() / LEAF_SIZE + 1);
        if !items.is_empty() {
            build(&mut items, 0, &mut nodes);
        }
        let f = spec.floor;
        Ok(SceneRaycaster {
            nodes,
            solids: items.iter().map(|item| item.solid).collect(),
            primitive_index: items.iter().map(|item| item.index).collect(),
            floor: [f.min[0], f.min[1], f.max[0], f.max[1]].map(|v| v as f32),
        })
    }

    /// The ray parameter `t` of the first surface hit by `origin + t·dir` with
    /// `0 ≤ t ≤ max_t` (`t` in units of `dir`, which need not be normalised); `Some(0.0)` when
    /// the origin is inside a solid.
    pub fn cast(&self, origin: [f32; 3], dir: [f32; 3], max_t: f32) -> Option<f32> {
        self.cast_hit(origin, dir, max_t).map(|hit| hit.t)
    }

    /// Like [`SceneRaycaster::cast`], also saying what was hit.
    pub fn cast_hit(&self, origin: [f32; 3], dir: [f32; 3], max_t: f32) -> Option<RayHit> {
        // NaN would slip through the min/max of the slab tests as "unbounded".
        if !origin.iter().chain(&dir).all(|v| v.is_finite()) {
            return None;
        }
        let ray = Ray::new(origin, dir);
        let mut best = max_t;
        // The floor first: it is hit by most downward rays and then bounds the traversal.
        let mut hit = self.cast_floor(&ray, best).map(|t| {
            best = t;
            RayHit { t, primitive: None }
        });
        if self.nodes.is_empty() {
            return hit;
        }
        let mut stack = [0u32; STACK_SIZE];
        let mut len = 1;
        while len > 0 {
            len -= 1;
            let index = stack[len] as usize;
            let node = &self.nodes[index];
            if !node.aabb.is_hit(&ray, best) {
                continue;
            }
            match node.kind {
                NodeKind::Leaf { first, count } => {
                    let range = first as usize..(first + count) as usize;
                    for (solid, &primitive) in self.solids[range.clone()]
                        .iter()
                        .zip(&self.primitive_index[range])
                    {
                        if let Some(t) = solid.cast(&ray, best) {
                            best = t;
                            hit = Some(RayHit {
                                t,
                                primitive: Some(primitive as usize),
                            });
                        }
                    }
                }
                NodeKind::Inner { right, axis } => {
                    // Visit the child on the ray's side first so `best` shrinks early.
                    let left = index as u32 + 1;
                    let (near, far) = if ray.dir[axis as usize] >= 0.0 {
                        (left, right)
                    } else {
                        (right, left)
                    };
                    stack[len] = far;
                    stack[len + 1] = near;
                    len += 2;
                }
            }
        }
        hit
    }

    /// The floor as the solid z ≤ 0 under the floor rectangle, seen from above.
    fn cast_floor(&self, ray: &Ray, max_t: f32) -> Option<f32> {
        let [x0, y0, x1, y1] = self.floor;
        let inside = |x: f32, y: f32| x >= x0 && x <= x1 && y >= y0 && y <= y1;
        let [ox, oy, oz] = ray.origin;
        if oz <= 0.0 {
            return (max_t >= 0.0 && inside(ox, oy)).then_some(0.0);
        }
        if ray.dir[2] >= 0.0 {
            return None;
        }
        let t = -oz / ray.dir[2];
        (t <= max_t && inside(ox + t * ray.dir[0], oy + t * ray.dir[1])).then_some(t)
    }
}

/// A ray with its reciprocal direction, for slab tests.
struct Ray {
    origin: [f32; 3],
    dir: [f32; 3],
    /// `1 / dir`, infinite along zero components.
    inv_dir: [f32; 3],
}

impl Ray {
    fn new(origin: [f32; 3], dir: [f32; 3]) -> Ray {
        Ray {
            origin,
            dir,
            inv_dir: dir.map(|d| 1.0 / d),
        }
    }
}

#[derive(Clone, Copy, Debug)]
struct Aabb {
    min: [f32; 3],
    max: [f32; 3],
}

impl Aabb {
    const EMPTY: Aabb = Aabb {
        min: [f32::INFINITY; 3],
        max: [f32::NEG_INFINITY; 3],
    };

    fn union(self, other: Aabb) -> Aabb {
        Aabb {
            min: [0, 1, 2].map(|k| self.min[k].min(other.min[k])),
            max: [0, 1, 2].map(|k| self.max[k].max(other.max[k])),
        }
    }

    /// Whether the ray meets the box at some `t` in `[0, max_t]`. Conservative only: the
    /// NaN of `0 · ∞` (origin on a face, direction parallel to it) is dropped by
    /// `f32::min`/`max`, which treats that slab as unbounded.
    fn is_hit(&self, ray: &Ray, max_t: f32) -> bool {
        let mut enter = 0.0f32;
        let mut exit = max_t;
        for k in 0..3 {
            let a = (self.min[k] - ray.origin[k]) * ray.inv_dir[k];
            let b = (self.max[k] - ray.origin[k]) * ray.inv_dir[k];
            enter = enter.max(a.min(b));
            exit = exit.min(a.max(b));
        }
        enter <= exit
    }
}

/// One primitive, in the form its exact ray test wants.
#[derive(Clone, Copy, Debug)]
enum Solid {
    /// A box rotated by `yaw` about z: `cos`, `sin` of the yaw.
    Cuboid {
        center: [f32; 3],
        half_extents: [f32; 3],
        cos: f32,
        sin: f32,
    },
    /// An upright cylinder.
    Cylinder {
        center: [f32; 3],
        radius_sq: f32,
        half_height: f32,
    },
}

impl Solid {
    fn new(shape: &Shape) -> Solid {
        match *shape {
            Shape::Cuboid {
                center,
                half_extents,
                yaw,
            } => {
                let (sin, cos) = yaw.sin_cos();
                Solid::Cuboid {
                    center: center.map(|v| v as f32),
                    half_extents: half_extents.map(|v| v as f32),
                    cos: cos as f32,
                    sin: sin as f32,
                }
            }
            Shape::Cylinder {
                center,
                radius,
                half_height,
            } => Solid::Cylinder {
                center: center.map(|v| v as f32),
                radius_sq: (radius * radius) as f32,
                half_height: half_height as f32,
            },
        }
    }

    /// The entry parameter of the ray into the solid if it is in `[0, max_t]`; 0 when the
    /// origin is inside.
    fn cast(&self, ray: &Ray, max_t: f32) -> Option<f32> {
        let mut span = Span::ALL;
        match *self {
            Solid::Cuboid {
                center,
                half_extents,
                cos,
                sin,
            } => {
                // The ray in the box frame: translate, then rotate by -yaw.
                let p = [0, 1, 2].map(|k| ray.origin[k] - center[k]);
                let d = ray.dir;
                let local_p = [cos * p[0] + sin * p[1], cos * p[1] - sin * p[0], p[2]];
                let local_d = [cos * d[0] + sin * d[1], cos * d[1] - sin * d[0], d[2]];
                for k in 0..3 {
                    span.clip_slab(local_p[k], local_d[k], half_extents[k])?;
                }
            }
            Solid::Cylinder {
                center,
                radius_sq,
                half_height,
            } => {
                let p = [0, 1, 2].map(|k| ray.origin[k] - center[k]);
                let d = ray.dir;
                span.clip_disc(p, d, radius_sq)?;
                span.clip_slab(p[2], d[2], half_height)?;
            }
        }
        span.first_hit(max_t)
    }
}

/// The interval of ray parameters inside a convex solid, narrowed one constraint at a time.
struct Span {
    enter: f32,
    exit: f32,
}

impl Span {
    const ALL: Span = Span {
        enter: f32::NEG_INFINITY,
        exit: f32::INFINITY,
    };

    fn clip(&mut self, enter: f32, exit: f32) -> Option<()> {
        self.enter = self.enter.max(enter);
        self.exit = self.exit.min(exit);
        (self.enter <= self.exit).then_some(())
    }

    /// Keeps the part of the ray with `|o + t·d| ≤ half` along one axis.
    fn clip_slab(&mut self, o: f32, d: f32, half: f32) -> Option<()> {
        if d == 0.0 {
            return (o.abs() <= half).then_some(());
        }
        let a = (-half - o) / d;
        let b = (half - o) / d;
        self.clip(a.min(b), a.max(b))
    }

    /// Keeps the part of the ray whose xy lies within `radius_sq` of the axis.
    fn clip_disc(&mut self, p: [f32; 3], d: [f32; 3], radius_sq: f32) -> Option<()> {
        let a = d[0] * d[0] + d[1] * d[1];
        let c = p[0] * p[0] + p[1] * p[1] - radius_sq;
        if a == 0.0 {
            return (c <= 0.0).then_some(());
        }
        let b = p[0] * d[0] + p[1] * d[1];
        // b² - a·c rewritten as a·r² - (p × d)², which does not cancel for distant origins.
        let cross = p[0] * d[1] - p[1] * d[0];
        let disc = a * radius_sq - cross * cross;
        if disc < 0.0 {
            return None;
        }
        // The stable quadratic roots q / a and c / q.
        let q = -(b + disc.sqrt().copysign(b));
        if q == 0.0 {
            // Origin on the circle, moving along its tangent.
            return self.clip(0.0, 0.0);
        }
        let (t0, t1) = (q / a, c / q);
        self.clip(t0.min(t1), t0.max(t1))
    }

    fn first_hit(&self, max_t: f32) -> Option<f32> {
        let t = self.enter.max(0.0);
        (self.exit >= 0.0 && t <= max_t).then_some(t)
    }
}

#[derive(Clone, Copy, Debug)]
struct Node {
    aabb: Aabb,
    kind: NodeKind,
}

#[derive(Clone, Copy, Debug)]
enum NodeKind {
    /// `solids[first..first + count]`.
    Leaf { first: u32, count: u32 },
    /// The left child is the next node; `axis` is the split axis.
    Inner { right: u32, axis: u8 },
}

struct BuildItem {
    solid: Solid,
    index: u32,
    aabb: Aabb,
    centroid: [f32; 3],
}

impl BuildItem {
    fn new(shape: &Shape, index: u32) -> BuildItem {
        let [x0, y0, x1, y1] = shape.planar_bounds();
        let [z0, z1] = shape.z_range();
        let aabb = Aabb {
            min: [x0, y0, z0].map(|v| v as f32 - AABB_PAD),
            max: [x1, y1, z1].map(|v| v as f32 + AABB_PAD),
        };
        BuildItem {
            solid: Solid::new(shape),
            index,
            aabb,
            centroid: [0, 1, 2].map(|k| (aabb.min[k] + aabb.max[k]) / 2.0),
        }
    }
}

/// Longest box piece the BVH holds (m). The walls of a hall span it whole, and one box that
/// long makes every node that holds it as large as the hall; cut into pieces, far wall
/// segments are culled by the node test like any small object.
const PIECE_LENGTH: f64 = 2.0;
/// Overlap of neighbouring pieces across their cut, so f32 rounding leaves no crack.
const PIECE_OVERLAP: f64 = 1e-4;

/// A shape cut along its longer horizontal axis into boxes of at most [`PIECE_LENGTH`].
/// The first hit on the union of convex pieces is the first hit on the whole box.
fn pieces(shape: &Shape) -> impl Iterator<Item = Shape> + use<> {
    let (center, half, yaw, along_x, n) = match *shape {
        Shape::Cuboid {
            center,
            half_extents,
            yaw,
        } => {
            let along_x = half_extents[0] >= half_extents[1];
            let long = half_extents[0].max(half_extents[1]);
            let n = (2.0 * long / PIECE_LENGTH).ceil().max(1.0) as usize;
            (center, half_extents, yaw, along_x, n)
        }
        Shape::Cylinder { .. } => ([0.0; 3], [0.0; 3], 0.0, true, 1),
    };
    let whole = *shape;
    let (sin, cos) = yaw.sin_cos();
    let axis = if along_x { [cos, sin] } else { [-sin, cos] };
    let long = if along_x { half[0] } else { half[1] };
    let step = 2.0 * long / n as f64;
    (0..n).map(move |k| {
        if n == 1 {
            return whole;
        }
        let lo = -long + k as f64 * step - if k > 0 { PIECE_OVERLAP } else { 0.0 };
        let hi = -long + (k + 1) as f64 * step + if k + 1 < n { PIECE_OVERLAP } else { 0.0 };
        let mid = (lo + hi) / 2.0;
        let mut half_extents = half;
        half_extents[if along_x { 0 } else { 1 }] = (hi - lo) / 2.0;
        Shape::Cuboid {
            center: [
                center[0] + axis[0] * mid,
                center[1] + axis[1] * mid,
                center[2],
            ],
            half_extents,
            yaw,
        }
    })
}

/// Builds the subtree over `items` (which sit at `solids[first..]`) depth-first, so a node's
/// left child directly follows it.
fn build(items: &mut [BuildItem], first: u32, nodes: &mut Vec<Node>) {
    let aabb = items
        .iter()
        .fold(Aabb::EMPTY, |acc, item| acc.union(item.aabb));
    let me = nodes.len();
    if items.len() <= LEAF_SIZE {
        nodes.push(Node {
            aabb,
            kind: NodeKind::Leaf {
                first,
                count: items.len() as u32,
            },
        });
        return;
    }
    // Split at the median centroid along the axis where the centroids spread most.
    let spread = |k: usize| {
        let (lo, hi) = items
            .iter()
            .fold((f32::INFINITY, f32::NEG_INFINITY), |(lo, hi), item| {
                (lo.min(item.centroid[k]), hi.max(item.centroid[k]))
            });
        hi - lo
    };
    let axis = (0..3)
        .max_by(|&a, &b| spread(a).total_cmp(&spread(b)))
        .unwrap_or(0);
    let mid = items.len() / 2;
    items.select_nth_unstable_by(mid, |a, b| a.centroid[axis].total_cmp(&b.centroid[axis]));
    nodes.push(Node {
        aabb,
        kind: NodeKind::Inner {
            right: 0,
            axis: axis as u8,
        },
    });
    let (left, right) = items.split_at_mut(mid);
    build(left, first, nodes);
    let right_index = nodes.len() as u32;
    build(right, first + mid as u32, nodes);
    nodes[me].kind = NodeKind::Inner {
        right: right_index,
        axis: axis as u8,
    };
}

#[cfg(test)]
mod tests {
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    use super::*;
    use crate::spec::{Floor, Primitive, SCENE_FORMAT_VERSION, SceneKind, SemanticClass};
    use crate::world::SceneWorld;

    fn spec(primitives: Vec<Primitive>) -> SceneSpec {
        SceneSpec {
            format_version: SCENE_FORMAT_VERSION,
            id: "raycast-test".into(),
            kind: SceneKind::Imported,
            seed: 0,
            floor: Floor {
                min: [-6.0, -6.0],
                max: [6.0, 6.0],
            },
            primitives,
        }
    }

    fn cylinder(center: [f64; 3], radius: f64, half_height: f64) -> Primitive {
        Primitive::new(
            SemanticClass::Pillar,
            Shape::Cylinder {
                center,
                radius,
                half_height,
            },
        )
    }

    fn cuboid(center: [f64; 3], half_extents: [f64; 3], yaw: f64) -> Primitive {
        Primitive::new(
            SemanticClass::Cabinet,
            Shape::Cuboid {
                center,
                half_extents,
                yaw,
            },
        )
    }

    fn assert_close(got: Option<f32>, want: f32) {
        let got = got.unwrap_or_else(|| panic!("expected a hit at {want}, got none"));
        assert!((got - want).abs() < 1e-5, "got {got}, want {want}");
    }

    #[test]
    fn boxes_cylinders_and_floor_are_exact() {
        let caster = SceneRaycaster::new(&spec(vec![
            cuboid([3.0, 0.0, 0.5], [0.5, 1.0, 0.5], 0.0),
            cuboid(
                [0.0, 3.0, 0.5],
                [0.5, 0.5, 0.5],
                std::f64::consts::FRAC_PI_4,
            ),
            cylinder([-3.0, 0.0, 1.0], 0.4, 1.0),
        ]))
        .unwrap();
        let up = [0.0, 0.0, 0.5];
        // Box face, with an unnormalised direction: t is in units of dir.
        assert_close(caster.cast(up, [1.0, 0.0, 0.0], 10.0), 2.5);
        assert_close(caster.cast(up, [2.0, 0.0, 0.0], 10.0), 1.25);
        // Yawed box: its corner points at the origin.
        assert_close(
            caster.cast(up, [0.0, 1.0, 0.0], 10.0),
            3.0 - 0.5 * 2f32.sqrt(),
        );
        // Cylinder side along the axis line, and off-axis by 0.2: 3 - √(0.4² - 0.2²).
        assert_close(caster.cast(up, [-1.0, 0.0, 0.0], 10.0), 2.6);
        let chord = (0.4f32 * 0.4 - 0.2 * 0.2).sqrt();
        assert_close(
            caster.cast([0.0, 0.2, 0.5], [-1.0, 0.0, 0.0], 10.0),
            3.0 - chord,
        );
        // Cylinder top cap from straight above, and a vertical ray that misses it.
        assert_close(caster.cast([-3.1, 0.1, 3.0], [0.0, 0.0, -1.0], 10.0), 1.0);
        assert_close(caster.cast([-3.5, 0.0, 3.0], [0.0, 0.0, -1.0], 10.0), 3.0);
        // Floor, and off the floor rectangle.
        assert_close(caster.cast([1.0, -1.0, 2.0], [0.5, 0.0, -1.0], 10.0), 2.0);
        assert_eq!(caster.cast([7.0, 0.0, 2.0], [0.0, 0.0, -1.0], 10.0), None);
        // Looking up or level into empty space.
        assert_eq!(caster.cast(up, [0.0, 0.0, 1.0], 100.0), None);
        assert_eq!(caster.cast(up, [0.0, -1.0, 0.0], 100.0), None);
        // Beyond max_t.
        assert_eq!(caster.cast(up, [1.0, 0.0, 0.0], 2.4), None);
        assert_close(caster.cast(up, [1.0, 0.0, 0.0], 2.5), 2.5);
    }

    #[test]
    fn origins_inside_and_degenerate_rays() {
        let caster = SceneRaycaster::new(&spec(vec![
            cuboid([3.0, 0.0, 0.5], [0.5, 1.0, 0.5], 0.3),
            cylinder([-3.0, 0.0, 1.0], 0.4, 1.0),
        ]))
        .unwrap();
        // Inside a box, a cylinder and the floor: 0 whatever the direction.
        for dir in [[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, 0.0, 0.0]] {
            assert_eq!(caster.cast([3.0, 0.0, 0.5], dir, 10.0), Some(0.0));
            assert_eq!(caster.cast([-3.0, 0.1, 1.5], dir, 10.0), Some(0.0));
            assert_eq!(caster.cast([0.0, 0.0, -0.1], dir, 10.0), Some(0.0));
        }
        // A zero direction outside everything never gets anywhere.
        assert_eq!(caster.cast([0.0, 0.0, 1.0], [0.0; 3], 10.0), None);
        // Rays parallel to faces, just outside and just inside the slabs.
        assert_eq!(caster.cast([-1.0, 0.0, 1.01], [1.0, 0.0, 0.0], 10.0), None);
        assert!(
            caster
                .cast([-1.0, 0.0, 0.99], [1.0, 0.0, 0.0], 10.0)
                .is_some()
        );
        assert_eq!(
            caster.cast([-3.0, 0.41, 1.0], [0.0, 0.0, -1.0], 10.0),
            Some(1.0)
        );
        assert_close(caster.cast([-3.0, 0.39, 3.0], [0.0, 0.0, -1.0], 10.0), 1.0);
        // Non-finite input is a miss, not a panic.
        assert_eq!(
            caster.cast([f32::NAN, 0.0, 1.0], [1.0, 0.0, 0.0], 10.0),
            None
        );
        assert_eq!(
            caster.cast([0.0, 0.0, 1.0], [1.0, 0.0, 0.0], f32::NAN),
            None
        );
        assert_eq!(caster.cast([0.0, 0.0, 1.0], [0.0, 0.0, -1.0], -1.0), None);
    }

    #[test]
    fn empty_scene_has_only_the_floor_and_bad_specs_are_refused() {
        let caster = SceneRaycaster::new(&spec(Vec::new())).unwrap();
        assert_eq!(
            caster.cast_hit([0.0, 0.0, 1.0], [0.0, 0.0, -1.0], 5.0),
            Some(RayHit {
                t: 1.0,
                primitive: None
            })
        );
        assert_eq!(caster.cast([0.0, 0.0, 1.0], [1.0, 0.0, 0.0], 5.0), None);
        let bad = spec(vec![cylinder([0.0, 0.0, 1.0], -0.4, 1.0)]);
        assert!(SceneRaycaster::new(&bad).is_err());
    }

    /// A room of boxes, yawed boxes and cylinders, some stacked or overlapping.
    fn random_scene(rng: &mut ChaCha8Rng, count: usize) -> SceneSpec {
        let primitives = (0..count)
            .map(|i| {
                let center = [
                    rng.random_range(-5.0..5.0),
                    rng.random_range(-5.0..5.0),
                    rng.random_range(0.1..1.5),
                ];
                match i % 3 {
                    0 => cuboid(
                        center,
                        [0.05, 0.05, 0.05].map(|lo: f64| rng.random_range(lo..0.8)),
                        0.0,
                    ),
                    1 => cuboid(
                        center,
                        [0.05, 0.05, 0.05].map(|lo: f64| rng.random_range(lo..0.8)),
                        rng.random_range(-3.2..3.2),
                    ),
                    _ => cylinder(
                        center,
                        rng.random_range(0.05..0.6),
                        rng.random_range(0.05..1.0),
                    ),
                }
            })
            .collect();
        spec(primitives)
    }

    /// A ray from above the floor rectangle (from outside it, rapier's floor slab would also
    /// show its sides below z = 0, which the camera never sees).
    fn random_ray(rng: &mut ChaCha8Rng) -> ([f32; 3], [f32; 3]) {
        let origin = [
            rng.random_range(-6.0..6.0),
            rng.random_range(-6.0..6.0),
            rng.random_range(0.02..2.5),
        ];
        // Uniform on the sphere, then an arbitrary length.
        let z: f32 = rng.random_range(-1.0..1.0);
        let phi: f32 = rng.random_range(0.0..std::f32::consts::TAU);
        let r = (1.0 - z * z).sqrt();
        let len: f32 = rng.random_range(0.5..2.0);
        (origin, [r * phi.cos(), r * phi.sin(), z].map(|v| v * len))
    }

    #[test]
    fn bvh_agrees_with_a_linear_scan() {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let spec = random_scene(&mut rng, 200);
        let caster = SceneRaycaster::new(&spec).unwrap();
        let solids: Vec<Solid> = spec
            .primitives
            .iter()
            .map(|p| Solid::new(&p.shape))
            .collect();
        for _ in 0..5000 {
            let (origin, dir) = random_ray(&mut rng);
            let ray = Ray::new(origin, dir);
            let mut want: Option<f32> = caster.cast_floor(&ray, 8.0);
            for solid in &solids {
                if let Some(t) = solid.cast(&ray, want.unwrap_or(8.0)) {
                    want = Some(t);
                }
            }
            assert_eq!(caster.cast(origin, dir, 8.0), want, "{origin:?} {dir:?}");
        }
    }

    /// Signed distance from `p` to a primitive (negative inside), exact, in f64.
    fn signed_distance(shape: &Shape, p: [f64; 3]) -> f64 {
        // Per-axis excess over the half size, in the primitive's frame.
        let excess: Vec<f64> = match *shape {
            Shape::Cuboid {
                center,
                half_extents,
                yaw,
            } => {
                let (s, c) = yaw.sin_cos();
                let d = [0, 1, 2].map(|k| p[k] - center[k]);
                let local = [c * d[0] + s * d[1], c * d[1] - s * d[0], d[2]];
                (0..3).map(|k| local[k].abs() - half_extents[k]).collect()
            }
            Shape::Cylinder {
                center,
                radius,
                half_height,
            } => {
                let rho = (p[0] - center[0]).hypot(p[1] - center[1]);
                vec![rho - radius, (p[2] - center[2]).abs() - half_height]
            }
        };
        let outside = excess
            .iter()
            .map(|e| e.max(0.0).powi(2))
            .sum::<f64>()
            .sqrt();
        outside + excess.iter().copied().fold(f64::MIN, f64::max).min(0.0)
    }

    /// Rapier's cylinders are GJK support maps that stop within about a millimetre of the
    /// surface, which along a grazing ray can move the hit by centimetres or turn a near miss
    /// into a hit. Where the two casters disagree, this checks that the ray is such a grazing
    /// ray: rapier's early hit lies within 2 mm of a solid, or the ray enters our solid no
    /// deeper than 2 mm before rapier's later answer.
    fn is_grazing(
        spec: &SceneSpec,
        origin: [f32; 3],
        dir: [f32; 3],
        ours: Option<RayHit>,
        theirs: Option<f32>,
        max_t: f32,
    ) -> bool {
        const TOLERANCE: f64 = 2e-3;
        let at = |t: f32| [0, 1, 2].map(|k| f64::from(origin[k]) + f64::from(t * dir[k]));
        let ours_t = ours.map_or(max_t, |hit| hit.t);
        let theirs_t = theirs.unwrap_or(max_t);
        if theirs_t < ours_t {
            let p = at(theirs_t);
            return spec
                .primitives
                .iter()
                .any(|prim| signed_distance(&prim.shape, p) < TOLERANCE);
        }
        let Some(shape) = ours
            .and_then(|hit| hit.primitive)
            .map(|i| spec.primitives[i].shape)
        else {
            return false;
        };
        (0..=200).all(|i| {
            let t = ours_t + (theirs_t - ours_t) * i as f32 / 200.0;
            signed_distance(&shape, at(t)) > -TOLERANCE
        })
    }

    #[test]
    fn agrees_with_rapier_on_random_rays() {
        const MAX_T: f32 = 6.0;
        let mut rng = ChaCha8Rng::seed_from_u64(42);
        let spec = random_scene(&mut rng, 45);
        let caster = SceneRaycaster::new(&spec).unwrap();
        let world = SceneWorld::new(&spec).unwrap();
        let (mut hits, mut misses, mut cylinders, mut grazing) = (0, 0, 0, 0);
        let rays = 20_000;
        for _ in 0..rays {
            let (origin, dir) = random_ray(&mut rng);
            let ours = caster.cast_hit(origin, dir, MAX_T);
            let theirs = world.cast_ray(origin, dir, MAX_T);
            let len = dir.iter().map(|v| v * v).sum::<f32>().sqrt();
            match (ours, theirs) {
                (Some(a), Some(b)) if (a.t - b).abs() * len < 1e-3 => {
                    hits += 1;
                    if let Some(Shape::Cylinder { .. }) =
                        a.primitive.map(|i| spec.primitives[i].shape)
                    {
                        cylinders += 1;
                    }
                }
                (None, None) => misses += 1,
                (a, b) => {
                    assert!(
                        is_grazing(&spec, origin, dir, a, b, MAX_T),
                        "{origin:?} {dir:?}: ours {a:?}, rapier {b:?}"
                    );
                    grazing += 1;
                }
            }
        }
        // Every case is exercised, and disagreements are rare.
        assert!(
            hits > 5000 && misses > 2000 && cylinders > 500 && grazing * 1000 < rays,
            "{hits} hits ({cylinders} on cylinders), {misses} misses, {grazing} grazing"
        );
    }
}
