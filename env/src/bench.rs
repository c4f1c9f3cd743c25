//! Environment and MPC figures for `xnavdp bench`, each against a baseline of the same run.

use rapier3d::prelude::{ColliderBuilder, RigidBodyBuilder, Vector};
use xnavdp_scenes::bench::{Figure, rate};
use xnavdp_scenes::world::SceneWorld;
use xnavdp_scenes::{RobotId, split};

use crate::embodiment::Embodiment;
use crate::mpc::{MpcSolver, solves_per_second};
use crate::oracle::Oracle;
use crate::vec_env::{EnvConfig, VecEnv};

/// All figures; `seconds` per measurement. Environment figures run on one thread.
pub fn run(seconds: f64) -> Vec<Figure> {
    let mut figures = mpc(seconds);
    let one_core = rayon::ThreadPoolBuilder::new().num_threads(1).build();
    match one_core {
        Ok(pool) => figures.extend(pool.install(|| env(seconds))),
        Err(_) => figures.extend(env(seconds)),
    }
    figures
}

fn mpc(seconds: f64) -> Vec<Figure> {
    [(30, 0.1, "dingo"), (75, 0.04, "go2/g1")]
        .into_iter()
        .map(|(n, dt, who)| {
            let riccati = solves_per_second(MpcSolver::Riccati, n, dt, seconds);
            let dense = solves_per_second(MpcSolver::Dense, n, dt, seconds);
            Figure::new(
                &format!("MPC solves/s, N = {n} at {dt} s ({who}), Riccati (box-DDP)"),
                riccati,
                "solves/s",
                "dense condensed Gauss-Newton",
                dense,
            )
        })
        .collect()
}

fn env(seconds: f64) -> Vec<Figure> {
    let spec = split::entry("test-commercial-000")
        .expect("split id")
        .generate();
    let envs = 8;
    // Dingo's policy sees through a virtual camera: timed apart, against its own camera.
    let seeing_through = Embodiment::builtin(RobotId::Dingo);
    let mut dingo = seeing_through.clone();
    dingo.camera.virtual_forward_m = None;
    let make_for = |render_depth: bool, embodiment: &Embodiment| {
        let config = EnvConfig {
            envs,
            render_depth,
            seed: 1,
            ..EnvConfig::default()
        };
        VecEnv::new(spec.clone(), config, std::slice::from_ref(embodiment)).expect("valid scene")
    };
    let make = |render_depth: bool| make_for(render_depth, &dingo);
    let macro_rate = |env: &mut VecEnv| {
        let mut oracle = Oracle::new();
        rate(seconds, || {
            let chunks: Vec<_> = (0..env.len()).map(|i| oracle.chunk(env, i)).collect();
            env.step(&chunks).expect("oracle chunks are valid");
        })
    };
    let blind = macro_rate(&mut make(false));
    let seeing = macro_rate(&mut make(true));
    let virtual_view = macro_rate(&mut make_for(true, &seeing_through));
    let control_steps = (envs * dingo.steps_per_macro(3.0)) as f64;
    let physics = bare_physics_rate(&spec, envs, seconds);
    vec![
        Figure::new(
            "env control steps/s per core, 8 dingo envs, test-commercial-000 (oracle chunks, MPC + locomotion + physics + rewards, no depth)",
            blind * control_steps,
            "control steps/s",
            "bare rapier: the same 8 bodies at constant velocity, same physics steps",
            physics * control_steps,
        ),
        Figure::new(
            "env macro steps/s per core, 8 dingo envs, with one 64x48 depth frame per env",
            seeing * envs as f64,
            "env macro steps/s",
            "the same without depth",
            blind * envs as f64,
        ),
        Figure::new(
            "env macro steps/s per core, 8 dingo envs, each frame drawn again through the virtual camera from the last 10 (Dingo's default)",
            virtual_view * envs as f64,
            "env macro steps/s",
            "the same with the real camera's frame",
            seeing * envs as f64,
        ),
    ]
}

/// Macro steps per second of a rapier world with `n` free boxes and nothing else of ours.
fn bare_physics_rate(spec: &xnavdp_scenes::SceneSpec, n: usize, seconds: f64) -> f64 {
    let mut world = SceneWorld::new(spec).expect("valid scene");
    let map = xnavdp_scenes::RobotMap::build(spec, RobotId::Dingo.body());
    let g = map.geometry();
    let free: Vec<usize> = (0..g.len())
        .filter(|&i| map.free[i])
        .step_by(97)
        .take(n)
        .collect();
    let bodies: Vec<_> = free
        .iter()
        .map(|&i| {
            let [x, y] = g.cell_center(g.cell_of_index(i));
            let b = world.physics.insert_body(
                RigidBodyBuilder::dynamic()
                    .translation(Vector::new(x as f32, y as f32, 0.4))
                    .gravity_scale(0.0)
                    .linvel(Vector::new(0.3, 0.0, 0.0)),
            );
            world.physics.insert_collider(
                ColliderBuilder::cuboid(0.34, 0.285, 0.36).mass(17.0),
                Some(b),
            );
            b
        })
        .collect();
    rate(seconds, || {
        for _ in 0..300 {
            world.physics.step();
        }
        std::hint::black_box(&bodies);
    })
}
