//! The rapier3d physics world of a scene: every primitive as a static collider on one fixed
//! body, plus a floor slab, ready for robot bodies to be added and stepped.
//!
//! Its ray cast goes through rapier's own query pipeline. The depth camera uses the faster
//! [`crate::raycast::SceneRaycaster`]; this one is the benchmark baseline and the reference
//! that the fast caster is checked against.

use std::collections::HashMap;

use rapier3d::prelude::{
    Collider, ColliderBuilder, ColliderHandle, PhysicsWorld, Pose, QueryFilter, Ray,
    RigidBodyBuilder, RigidBodyHandle, Rotation, Vector,
};

use crate::SceneError;
use crate::spec::{SceneSpec, Shape};

/// Simulation time step (s).
pub const PHYSICS_DT: f32 = 0.01;

/// Standard gravity (m/s²), along -z since the world is z-up.
pub const GRAVITY: f32 = 9.81;

/// Thickness of the floor slab below z = 0 (m); thick enough that nothing tunnels through.
pub const FLOOR_THICKNESS: f32 = 0.2;

/// A scene's physics world.
pub struct SceneWorld {
    /// Everything rapier needs to step. Gravity is -z and the time step [`PHYSICS_DT`].
    pub physics: PhysicsWorld,
    /// The fixed body that carries the floor and every primitive.
    pub scene_body: RigidBodyHandle,
    /// The floor slab: its top face is z = 0 and it covers the floor rectangle.
    pub floor: ColliderHandle,
    /// The collider of each primitive, in the order of `SceneSpec::primitives`.
    primitive_colliders: Vec<ColliderHandle>,
    primitive_of: HashMap<ColliderHandle, usize>,
}

/// rapier's `PhysicsWorld` is not `Clone`: its sets and contact state are, and its pipelines
/// are caches a fresh one rebuilds.
impl Clone for SceneWorld {
    fn clone(&self) -> SceneWorld {
        let w = &self.physics;
        SceneWorld {
            physics: PhysicsWorld {
                gravity: w.gravity,
                integration_parameters: w.integration_parameters,
                physics_pipeline: Default::default(),
                collision_pipeline: Default::default(),
                islands: w.islands.clone(),
                broad_phase: w.broad_phase.clone(),
                narrow_phase: w.narrow_phase.clone(),
                bodies: w.bodies.clone(),
                colliders: w.colliders.clone(),
                impulse_joints: w.impulse_joints.clone(),
                multibody_joints: w.multibody_joints.clone(),
                soft_bodies: w.soft_bodies.clone(),
                ccd_solver: Default::default(),
            },
            scene_body: self.scene_body,
            floor: self.floor,
            primitive_colliders: self.primitive_colliders.clone(),
            primitive_of: self.primitive_of.clone(),
        }
    }
}

impl SceneWorld {
    /// Builds the world of a scene; fails when the spec does not validate, since rapier would
    /// accept non-positive or non-finite sizes and misbehave later.
    pub fn new(spec: &SceneSpec) -> Result<SceneWorld, SceneError> {
        spec.validate()?;
        let mut physics = PhysicsWorld::new();
        physics.gravity = Vector::new(0.0, 0.0, -GRAVITY);
        physics.integration_parameters.dt = PHYSICS_DT;

        let scene_body = physics.insert_body(RigidBodyBuilder::fixed());
        let floor = physics.insert_collider(floor_collider(spec), Some(scene_body));
        let primitive_colliders: Vec<ColliderHandle> = spec
            .primitives
            .iter()
            .map(|p| physics.insert_collider(shape_collider(&p.shape), Some(scene_body)))
            .collect();
        let primitive_of = primitive_colliders
            .iter()
            .enumerate()
            .map(|(i, &h)| (h, i))
            .collect();
        // The broad-phase BVH that scene queries traverse is only filled by a pipeline pass;
        // run one now so that ray casts work before the first simulation step.
        physics.detect_collisions(&(), &());

        Ok(SceneWorld {
            physics,
            scene_body,
            floor,
            primitive_colliders,
            primitive_of,
        })
    }

    /// The index in `SceneSpec::primitives` of a scene collider (`None` for the floor and for
    /// colliders that are not part of the scene).
    pub fn primitive_of(&self, collider: ColliderHandle) -> Option<usize> {
        self.primitive_of.get(&collider).copied()
    }

    /// The collider of primitive `index`.
    pub fn collider_of(&self, index: usize) -> Option<ColliderHandle> {
        self.primitive_colliders.get(index).copied()
    }

    /// Whether a collider is static scene geometry (the floor or a primitive).
    pub fn is_scene_collider(&self, collider: &Collider) -> bool {
        collider.parent() == Some(self.scene_body)
    }

    /// The first scene collider hit by `origin + t·dir` with `0 ≤ t ≤ max_toi`, with `t` in
    /// units of `dir`; `Some(0.0)` when the origin is inside a solid. Robot bodies added
    /// later are ignored, so this sees exactly what [`crate::raycast::SceneRaycaster`] sees.
    pub fn cast_ray_hit(
        &self,
        origin: [f32; 3],
        dir: [f32; 3],
        max_toi: f32,
    ) -> Option<(ColliderHandle, f32)> {
        let ray = Ray::new(Vector::from_array(origin), Vector::from_array(dir));
        let scene_only = |_: ColliderHandle, c: &Collider| self.is_scene_collider(c);
        let filter = QueryFilter::default().predicate(&scene_only);
        self.physics.cast_ray(&ray, max_toi, true, filter)
    }

    /// Like [`SceneWorld::cast_ray_hit`], without saying what was hit.
    pub fn cast_ray(&self, origin: [f32; 3], dir: [f32; 3], max_toi: f32) -> Option<f32> {
        self.cast_ray_hit(origin, dir, max_toi).map(|(_, t)| t)
    }
}

/// A slab under the floor rectangle whose top face is z = 0.
fn floor_collider(spec: &SceneSpec) -> Collider {
    let [sx, sy] = spec.floor.size();
    let center = Vector::new(
        ((spec.floor.min[0] + spec.floor.max[0]) / 2.0) as f32,
        ((spec.floor.min[1] + spec.floor.max[1]) / 2.0) as f32,
        -FLOOR_THICKNESS / 2.0,
    );
    ColliderBuilder::cuboid((sx / 2.0) as f32, (sy / 2.0) as f32, FLOOR_THICKNESS / 2.0)
        .translation(center)
        .build()
}

/// The static collider of one primitive, positioned in the body (= world) frame.
fn shape_collider(shape: &Shape) -> Collider {
    match *shape {
        Shape::Cuboid {
            center,
            half_extents: [hx, hy, hz],
            yaw,
        } => ColliderBuilder::cuboid(hx as f32, hy as f32, hz as f32)
            .position(Pose::from_parts(
                to_vector(center),
                Rotation::from_rotation_z(yaw as f32),
            ))
            .build(),
        // Parry's cylinder axis is y: a quarter turn about x stands it upright along z.
        Shape::Cylinder {
            center,
            radius,
            half_height,
        } => ColliderBuilder::cylinder(half_height as f32, radius as f32)
            .position(Pose::from_parts(
                to_vector(center),
                Rotation::from_rotation_x(std::f32::consts::FRAC_PI_2),
            ))
            .build(),
    }
}

fn to_vector(p: [f64; 3]) -> Vector {
    Vector::new(p[0] as f32, p[1] as f32, p[2] as f32)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::spec::{Floor, Primitive, SCENE_FORMAT_VERSION, SceneKind, SemanticClass};

    fn spec(primitives: Vec<Primitive>) -> SceneSpec {
        SceneSpec {
            format_version: SCENE_FORMAT_VERSION,
            id: "world-test".into(),
            kind: SceneKind::Imported,
            seed: 0,
            floor: Floor {
                min: [-5.0, -5.0],
                max: [5.0, 5.0],
            },
            primitives,
        }
    }

    #[test]
    fn rays_hit_floor_box_and_upright_cylinder() {
        let world = SceneWorld::new(&spec(vec![
            Primitive::new(
                SemanticClass::Cabinet,
                Shape::aabb([2.0, -0.5, 0.0], [2.5, 0.5, 1.0]),
            ),
            Primitive::new(
                SemanticClass::Pillar,
                Shape::Cylinder {
                    center: [0.0, 3.0, 1.0],
                    radius: 0.25,
                    half_height: 1.0,
                },
            ),
        ]))
        .unwrap();

        let (hit, t) = world
            .cast_ray_hit([0.0, 0.0, 0.5], [1.0, 0.0, 0.0], 10.0)
            .unwrap();
        assert_eq!(world.primitive_of(hit), Some(0));
        assert!((t - 2.0).abs() < 1e-5, "{t}");

        // Side of the cylinder: upright means a horizontal ray at z = 1.9 still hits it.
        let (hit, t) = world
            .cast_ray_hit([0.0, 0.0, 1.9], [0.0, 1.0, 0.0], 10.0)
            .unwrap();
        assert_eq!(world.primitive_of(hit), Some(1));
        assert_eq!(world.collider_of(1), Some(hit));
        assert!((t - 2.75).abs() < 1e-4, "{t}");
        assert_eq!(world.cast_ray([0.0, 0.0, 2.1], [0.0, 1.0, 0.0], 10.0), None);

        // The floor's top face is z = 0 and it ends at the floor rectangle.
        let (hit, t) = world
            .cast_ray_hit([1.0, 1.0, 2.0], [0.0, 0.0, -2.0], 10.0)
            .unwrap();
        assert_eq!(hit, world.floor);
        assert!((t - 1.0).abs() < 1e-5, "{t}");
        assert_eq!(
            world.cast_ray([6.0, 0.0, 2.0], [0.0, 0.0, -1.0], 10.0),
            None
        );

        // Beyond max_toi, and from inside a solid.
        assert_eq!(world.cast_ray([0.0, 0.0, 0.5], [1.0, 0.0, 0.0], 1.5), None);
        assert_eq!(
            world.cast_ray([2.2, 0.0, 0.5], [1.0, 0.0, 0.0], 10.0),
            Some(0.0)
        );
    }

    #[test]
    fn yawed_box_and_invalid_spec() {
        let yaw = std::f64::consts::FRAC_PI_4;
        let world = SceneWorld::new(&spec(vec![Primitive::new(
            SemanticClass::Obstacle,
            Shape::Cuboid {
                center: [3.0, 0.0, 0.5],
                half_extents: [0.5, 0.5, 0.5],
                yaw,
            },
        )]))
        .unwrap();
        // Rotated 45°, the box's corner points at the origin: 3 - 0.5·√2.
        let t = world
            .cast_ray([0.0, 0.0, 0.5], [1.0, 0.0, 0.0], 10.0)
            .unwrap();
        assert!((t - (3.0 - 0.5 * 2f32.sqrt())).abs() < 1e-4, "{t}");

        let mut bad = spec(vec![Primitive::new(
            SemanticClass::Obstacle,
            Shape::aabb([1.0, 1.0, 1.0], [1.0, 2.0, 2.0]),
        )]);
        assert!(SceneWorld::new(&bad).is_err());
        bad.primitives.clear();
        bad.floor.max = [f64::NAN, 1.0];
        assert!(SceneWorld::new(&bad).is_err());
    }

    #[test]
    fn dynamic_bodies_fall_along_minus_z_onto_the_floor() {
        let mut world = SceneWorld::new(&spec(Vec::new())).unwrap();
        let ball = world
            .physics
            .insert_body(RigidBodyBuilder::dynamic().translation(Vector::new(0.5, 0.5, 1.0)));
        world
            .physics
            .insert_collider(ColliderBuilder::ball(0.2), Some(ball));
        for _ in 0..300 {
            world.physics.step();
        }
        let p = world.physics.bodies[ball].translation();
        assert!(
            (p.z - 0.2).abs() < 0.02 && (p.x - 0.5).abs() < 1e-3,
            "{p:?}"
        );
        // Robot bodies are not scene geometry: the ray still reads the floor under the ball.
        let t = world
            .cast_ray([0.5, 0.5, 2.0], [0.0, 0.0, -1.0], 10.0)
            .unwrap();
        assert!((t - 2.0).abs() < 1e-5, "{t}");
    }
}
