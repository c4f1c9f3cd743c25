//! Each reward term and each termination on a scripted scenario, through the whole stack:
//! chunk post-processing, MPC, locomotion, rapier3d physics, rewards.

use xnavdp_env::embodiment::Embodiment;
use xnavdp_env::oracle::Oracle;
use xnavdp_env::reward::Termination;
use xnavdp_env::vec_env::{EnvConfig, StepResult, VecEnv};
use xnavdp_scenes::episode::{Episode, EpisodeConfig};
use xnavdp_scenes::virtual_camera::VirtualCamera;
use xnavdp_scenes::{RobotId, SceneSpec};

/// A 12 x 6 m room with a wall across it at x = 6.
fn room_with_wall() -> SceneSpec {
    let text = r#"{"format_version":1,"id":"room","kind":"imported","seed":0,
      "floor":{"min":[0,0],"max":[12,6]},
      "primitives":[
        {"class":"wall","type":"cuboid","center":[6,3,1.25],"half_extents":[0.1,3,1.25],"yaw":0,"color":[0,0,0]},
        {"class":"wall","type":"cuboid","center":[6,0.05,1.25],"half_extents":[6,0.05,1.25],"yaw":0,"color":[0,0,0]},
        {"class":"wall","type":"cuboid","center":[6,5.95,1.25],"half_extents":[6,0.05,1.25],"yaw":0,"color":[0,0,0]}
      ]}"#;
    SceneSpec::from_json(text).unwrap()
}

fn episode(start: [f64; 2], yaw: f64, goal: [f64; 2]) -> Episode {
    Episode {
        start,
        start_yaw: yaw,
        goal,
        geodesic_m: ((start[0] - goal[0]).powi(2) + (start[1] - goal[1]).powi(2)).sqrt(),
        euclidean_m: ((start[0] - goal[0]).powi(2) + (start[1] - goal[1]).powi(2)).sqrt(),
        hard: false,
        hardness: None,
    }
}

fn env_with(robot: RobotId, envs: usize, episodes: &[Episode]) -> VecEnv {
    env_from(room_config(envs), robot, episodes)
}

fn room_config(envs: usize) -> EnvConfig {
    // The room is small: a short episode range for the pool the env draws from.
    EnvConfig {
        envs,
        episode_pool: 4,
        episode: EpisodeConfig {
            min_geodesic_m: 1.0,
            max_geodesic_m: 5.0,
            ..EpisodeConfig::default()
        },
        ..EnvConfig::default()
    }
}

fn env_from(config: EnvConfig, robot: RobotId, episodes: &[Episode]) -> VecEnv {
    let mut env = VecEnv::new(room_with_wall(), config, &[Embodiment::builtin(robot)]).unwrap();
    for (i, e) in episodes.iter().enumerate() {
        env.reset_with(i, Some(e.clone())).unwrap();
    }
    env.refresh_observations();
    env
}

/// A straight chunk of 24 waypoints `length` metres ahead.
fn straight(length: f64) -> Vec<[f64; 2]> {
    (1..=24).map(|k| [length * k as f64 / 24.0, 0.0]).collect()
}

fn step1(env: &mut VecEnv, chunk: Vec<[f64; 2]>) -> StepResult {
    env.step(&[chunk]).unwrap().remove(0)
}

#[test]
fn driving_into_a_wall_is_penalised_and_repeated_contacts_are_discounted() {
    // Facing the wall 1.2 m ahead, the goal behind it.
    let mut env = env_with(RobotId::Dingo, 1, &[episode([4.5, 3.0], 0.0, [9.0, 3.0])]);
    let first = step1(&mut env, straight(3.0));
    assert!(first.collisions >= 1, "no impact recorded: {first:?}");
    assert!(first.terms.collision < 0.0);
    let (p, _) = env.pose(0);
    assert!(
        p[0] < 5.9 - 0.34 + 0.05,
        "the wall stops the robot, got x = {}",
        p[0]
    );
    let second = step1(&mut env, straight(3.0));
    assert!(second.collisions >= 1, "still pushing");
    let per_impact = |r: &StepResult| r.terms.collision / r.collisions as f64;
    assert!(
        per_impact(&second) > per_impact(&first),
        "repeats at the same spot are discounted: {} then {}",
        per_impact(&first),
        per_impact(&second)
    );
}

#[test]
fn standing_still_is_penalised_then_terminated_after_12_s() {
    let mut env = env_with(RobotId::Go2, 1, &[episode([2.0, 3.0], 0.0, [4.5, 3.0])]);
    let stub: Vec<[f64; 2]> = (1..=24).map(|k| [0.0005 * k as f64, 0.0]).collect();
    let mut results = Vec::new();
    for _ in 0..5 {
        let r = step1(&mut env, stub.clone());
        let end = r.terminal;
        results.push(r);
        if end {
            break;
        }
    }
    assert_eq!(
        results[0].terms.immobility, 0.0,
        "no penalty in the first 3 s"
    );
    assert!(
        results[2].terms.immobility < 0.0,
        "penalised once 6 s have passed"
    );
    let last = results.last().unwrap();
    assert_eq!(last.termination, Some(Termination::Immobile));
    assert_eq!(
        results.len(),
        4,
        "terminates at 12 s, the end of the 4th macro step"
    );
    assert!(!last.truncated && !last.success);
    assert!(
        last.final_state.is_none(),
        "a true terminal has no final state"
    );
}

#[test]
fn a_time_out_is_truncated_and_carries_the_observation_before_the_reset() {
    let mut config = room_config(1);
    config.reward.episode_limit = 6.0;
    let start = episode([1.0, 3.0], 0.0, [5.0, 3.0]);
    let mut env = env_from(config, RobotId::Dingo, &[start]);
    let first = step1(&mut env, straight(0.6));
    assert!(!first.terminal && first.final_state.is_none());
    let last = step1(&mut env, straight(0.6));
    assert_eq!(last.termination, Some(Termination::TimeOut));
    assert!(last.terminal && last.truncated);
    let fin = last
        .final_state
        .expect("a time-out carries its final state");
    assert!(fin.pose.0[0] > 1.2, "the robot drove: {:?}", fin.pose);
    let fin = fin.observation;
    // The robot drove towards the goal: the final goal is nearer than the planned-from one,
    // and differs from the new episode's first observation.
    assert!(
        fin.goal[0] < last.observation.goal[0] - 0.2,
        "{:?} vs {:?}",
        fin.goal,
        last.observation.goal
    );
    assert_eq!(fin.depth.len(), last.observation.depth.len());
    assert_ne!(env.observations()[0].goal, fin.goal);
}

#[test]
fn g1_driven_hard_into_a_wall_falls_and_terminates_4_s_later() {
    let mut env = env_with(RobotId::G1, 1, &[episode([3.5, 3.0], 0.0, [9.0, 3.0])]);
    let mut results = Vec::new();
    for _ in 0..5 {
        let r = step1(&mut env, straight(3.0));
        let end = r.terminal;
        results.push(r);
        if end {
            break;
        }
    }
    let last = results.last().unwrap();
    assert_eq!(last.termination, Some(Termination::Fallen), "{results:#?}");
    let stability: f64 = results.iter().map(|r| r.terms.stability).sum();
    assert!(stability < 0.0, "the stability penalty runs while fallen");
    // The fall latch holds 4 s before termination: at least 100 of G1's 0.04 s steps.
    let penalised_steps = (-stability / (0.4 * 0.04)).round() as usize;
    assert!(
        (99..=101).contains(&penalised_steps),
        "{penalised_steps} fallen steps"
    );
}

#[test]
fn the_oracle_stops_at_the_goal_and_arrival_is_declared_after_4_s() {
    for robot in RobotId::ALL {
        let mut env = env_with(robot, 1, &[episode([2.0, 2.0], 0.5, [3.5, 3.5])]);
        let mut arrived = None;
        let mut oracle = Oracle::new();
        for k in 0..10 {
            let chunk = oracle.chunk(&env, 0);
            let r = step1(&mut env, chunk);
            if r.terminal {
                arrived = Some((k, r));
                break;
            }
        }
        let (k, r) = arrived.unwrap_or_else(|| panic!("{robot} never finished"));
        assert_eq!(r.termination, Some(Termination::Arrived), "{robot}: {r:?}");
        assert!(r.success && r.terms.arrival > 0.0);
        assert!(
            k >= 1,
            "{robot}: 2.1 m plus a 4 s latch cannot finish in one macro step"
        );
    }
}

#[test]
fn robots_of_different_envs_never_touch() {
    // Two robots start on top of each other and drive the same way.
    let e = episode([2.0, 3.0], 0.0, [5.0, 3.0]);
    let mut env = env_with(RobotId::Dingo, 2, &[e.clone(), e]);
    let results = env.step(&[straight(2.0), straight(2.0)]).unwrap();
    for r in &results {
        assert_eq!(
            r.collisions, 0,
            "open floor, only the other robot could be hit"
        );
    }
    let (a, b) = (env.pose(0).0, env.pose(1).0);
    assert!(a[0] > 2.8 && b[0] > 2.8, "both drove on: {a:?} {b:?}");
}

#[test]
fn the_oracle_reaches_the_goal_in_90_percent_of_test_episodes_for_every_robot() {
    use xnavdp_env::oracle::evaluate;
    use xnavdp_scenes::split::Split;
    for robot in RobotId::ALL {
        // One episode in each of the 40 held-out scenes.
        let report = evaluate(robot, Split::Test, 40, 7).unwrap();
        assert_eq!(report.episodes, 40);
        assert!(report.sr >= 0.9, "{robot}: {report:#?}");
        assert!(report.spl > 0.5 && report.spl <= report.sr);
    }
}

#[test]
fn bad_chunks_and_embodiment_files_are_clear_errors() {
    let mut env = env_with(RobotId::Dingo, 1, &[episode([2.0, 3.0], 0.0, [4.5, 3.0])]);
    let e = env.step(&[vec![[0.5, 0.0]]]).unwrap_err().to_string();
    assert!(e.contains("env 0") && e.contains("waypoint"), "{e}");
    let e = env
        .step(&[vec![[0.5, f64::NAN], [1.0, 0.0]]])
        .unwrap_err()
        .to_string();
    assert!(e.contains("finite"), "{e}");
    assert!(
        env.step(&[])
            .unwrap_err()
            .to_string()
            .contains("0 chunks for 1 envs")
    );

    assert!(Embodiment::from_toml("id = \"dingo\"\nmass = ").is_err());
    let unknown =
        include_str!("../embodiments/dingo.toml").replace("kappa = 1.0", "kappa = 1.0\nspeed = 3");
    assert!(
        Embodiment::from_toml(&unknown)
            .unwrap_err()
            .to_string()
            .contains("speed")
    );
    let robot =
        include_str!("../embodiments/dingo.toml").replace("id = \"dingo\"", "id = \"drone\"");
    assert!(Embodiment::from_toml(&robot).is_err());
    let negative = include_str!("../embodiments/go2.toml").replace("mass = 15.0", "mass = -1.0");
    assert!(
        Embodiment::from_toml(&negative)
            .unwrap_err()
            .to_string()
            .contains("mass")
    );
    let odd_dt =
        include_str!("../embodiments/go2.toml").replace("control_dt = 0.04", "control_dt = 0.045");
    assert!(
        Embodiment::from_toml(&odd_dt)
            .unwrap_err()
            .to_string()
            .contains("control_dt")
    );
    let far = include_str!("../embodiments/dingo.toml")
        .replace("virtual_forward_m = 0.0", "virtual_forward_m = 2.5");
    let e = Embodiment::from_toml(&far).unwrap_err().to_string();
    assert!(
        e.contains("camera.virtual_forward_m") && e.contains("±2 m"),
        "{e}"
    );
    for id in RobotId::ALL {
        let e = Embodiment::builtin(id);
        assert_eq!(
            e.body,
            id.body(),
            "{id}: the shipped file keeps the world's geometry"
        );
        assert_eq!(
            e.steps_per_macro(3.0),
            e.mpc_horizon,
            "{id}: the MPC covers the macro step"
        );
    }
}

#[test]
fn an_episode_records_how_close_the_robot_came_to_the_goal() {
    use xnavdp_env::rollout::run_first_episodes;
    let task = episode([2.0, 3.0], 0.0, [4.5, 3.0]);
    let mut env = env_with(RobotId::Dingo, 1, std::slice::from_ref(&task));
    let mut oracle = Oracle::new();
    let reached = run_first_episodes(&mut env, 0.4, |env| Ok(vec![oracle.chunk(env, 0)])).unwrap();
    assert!(reached[0].success, "{:?}", reached[0].termination);
    // The arrival latch held for 4 s inside the 0.5 m radius before the episode ended.
    assert!(reached[0].closest_m < 0.5, "{}", reached[0].closest_m);

    // A robot that backs away from the goal was closest at its first decision, 2.5 m away.
    let mut env = env_with(RobotId::Dingo, 1, &[task]);
    let stuck =
        run_first_episodes(&mut env, 0.4, |_| Ok(vec![vec![[-0.1, 0.0], [-0.2, 0.0]]])).unwrap();
    assert!(!stuck[0].success);
    assert!(
        (stuck[0].closest_m - 2.5).abs() < 0.2,
        "{}",
        stuck[0].closest_m
    );
}

#[test]
fn an_episode_trace_holds_the_driven_path_and_world_frame_chunks() {
    use xnavdp_env::rollout::run_first_episodes;
    // Facing the goal at 45°, with nothing between: the oracle drives the diagonal.
    let (start, goal) = ([2.0, 1.0], [4.0, 3.0]);
    let task = episode(start, std::f64::consts::FRAC_PI_4, goal);
    let mut env = env_with(RobotId::Dingo, 1, &[task]);
    let mut oracle = Oracle::new();
    let out = run_first_episodes(&mut env, 0.4, |env| Ok(vec![oracle.chunk(env, 0)])).unwrap();
    assert!(out[0].success, "{:?}", out[0].termination);
    let t = &out[0].trace;
    // A position per decision, then where the episode ended.
    assert_eq!(t.path.len(), t.chunks.len() + 1);
    assert!((t.path[0][0] - start[0]).hypot(t.path[0][1] - start[1]) < 1e-6);
    let end = t.path[t.path.len() - 1];
    assert!((end[0] - goal[0]).hypot(end[1] - goal[1]) < 0.5, "{end:?}");
    assert!(t.collisions.is_empty(), "{:?}", t.collisions);
    // The first chunk, in world metres, starts at the robot and runs along the diagonal
    // (in the robot frame, unrotated, it would run along +x instead).
    let off_line = |q: [f64; 2]| ((q[0] - start[0]) - (q[1] - start[1])).abs() / 2f64.sqrt();
    for q in &t.chunks[0] {
        assert!(
            off_line(*q) < 0.2,
            "{q:?} is {} m off the diagonal",
            off_line(*q)
        );
    }
    for (chunk, p) in t.chunks.iter().zip(&t.path) {
        let first = chunk[0];
        assert!(
            (first[0] - p[0]).hypot(first[1] - p[1]) < 0.35,
            "{first:?} vs {p:?}"
        );
    }
}

#[test]
fn the_privileged_patch_reads_the_cost_to_go_around_the_robot_only_when_asked() {
    use xnavdp_policy::cost_to_go::{CELLS, LIMIT_M, SIDE, lookup, point};
    let (start, goal) = ([2.0, 3.0], [5.0, 3.0]);
    let plain = env_with(RobotId::Dingo, 1, &[episode(start, 0.0, goal)]);
    assert!(plain.observations()[0].cost_to_go.is_empty());

    let config = EnvConfig {
        cost_to_go_patch: true,
        ..room_config(2)
    };
    let episodes = [
        episode(start, 0.0, goal),
        episode(start, std::f64::consts::PI, goal),
    ];
    let mut env = env_from(config, RobotId::Dingo, &episodes);
    let resolution = env.robot_map(RobotId::Dingo).unwrap().geometry().resolution;
    let obs = env.observations();
    let (facing, away) = (obs[0].cost_to_go.clone(), obs[1].cost_to_go.clone());
    assert_eq!(facing.len(), CELLS);
    // Exactly the env's own progress field at each cell, relative to the robot, in metres.
    let own = env.cost_to_goal(0);
    for (i, j) in [(8, 8), (12, 8), (3, 11), (16, 0)] {
        let q = point(i, j);
        let world = [start[0] + q[0], start[1] + q[1]];
        let expected = ((env.cost_to_goal_at(0, world) - own) * resolution).clamp(-3.0, 3.0);
        let got = f64::from(facing[i * 17 + j]);
        assert!(
            (got - expected).abs() < 1e-4,
            "cell ({i}, {j}): {got} vs {expected}"
        );
    }
    // 1.5 m toward the goal is about 1.5 m of path saved; turned around, it is behind
    // (the same point, to the field's 0.05 m cells: points on a cell border may fall
    // either side for the robot and for the point).
    let ahead = lookup(&facing, [1.5, 0.0]);
    assert!((-1.8..-1.4).contains(&ahead), "{ahead}");
    assert!((lookup(&away, [-1.5, 0.0]) - ahead).abs() < 0.15);
    assert!(lookup(&away, [1.5, 0.0]) > 1.4);

    // 1.2 m ahead of a robot at x = 4.5 lies 0.2 m from the wall's face at x = 5.9, where
    // Dingo (radius 0.3 m) does not fit: an obstacle (+3 m), though free floor lies 0.1 m
    // nearer; 0.9 m ahead it fits, and the cell reads the path it saves or costs.
    let config = EnvConfig {
        cost_to_go_patch: true,
        ..room_config(1)
    };
    let env = env_from(
        config,
        RobotId::Dingo,
        &[episode([4.5, 3.0], 0.0, [3.0, 3.0])],
    );
    let patch = &env.observations()[0].cost_to_go;
    let on_axis = |row: usize| patch[row * SIDE + SIDE / 2];
    assert_eq!(on_axis(12), LIMIT_M, "{}", on_axis(12));
    assert!(on_axis(11) < 2.0, "{}", on_axis(11));
}

#[test]
fn dingos_policy_sees_through_its_virtual_camera_and_a_reset_starts_it_afresh() {
    let dingo = Embodiment::builtin(RobotId::Dingo);
    assert_eq!(dingo.camera.virtual_forward_m, Some(0.0));
    assert_eq!(dingo.policy_body().camera_forward, 0.0);
    // The same robot looking through its own camera.
    let mut own = dingo.clone();
    own.camera.virtual_forward_m = None;
    assert_eq!(own.policy_body(), own.body);
    let go2 = Embodiment::builtin(RobotId::Go2);
    assert_eq!(go2.camera.virtual_forward_m, None);
    // Facing the wall at x = 6 from 1.2 m, with the goal beside it.
    let start = episode([4.8, 2.0], 0.3, [4.0, 4.5]);
    let make = |e: &Embodiment| {
        let mut env =
            VecEnv::new(room_with_wall(), room_config(1), std::slice::from_ref(e)).unwrap();
        env.reset_with(0, Some(start.clone())).unwrap();
        env.refresh_observations();
        env
    };
    let (mut seen, mut real) = (make(&dingo), make(&own));
    let k = dingo.intrinsics();
    // The env's image is a virtual camera's view of the real images of this episode.
    let mut camera = VirtualCamera::new(0.0);
    for step in 0..3 {
        let (xy, yaw) = real.pose(0);
        assert_eq!(
            seen.pose(0),
            (xy, yaw),
            "step {step}: the view changes nothing else"
        );
        let real_image = &real.observations()[0].depth;
        let want = camera.observe(real_image, k, &dingo.body, xy, yaw).unwrap();
        assert_eq!(seen.observations()[0].depth, want, "step {step}");
        assert_ne!(&want, real_image);
        let turn: Vec<[f64; 2]> = (1..=24)
            .map(|i| [0.01 * i as f64, 0.015 * i as f64])
            .collect();
        step1(&mut seen, turn.clone());
        step1(&mut real, turn);
    }
    assert_eq!(camera.kept(), 3);
    // A new episode keeps nothing of the last one.
    seen.reset_with(0, Some(start.clone())).unwrap();
    real.reset_with(0, Some(start)).unwrap();
    seen.refresh_observations();
    real.refresh_observations();
    let (xy, yaw) = real.pose(0);
    let fresh = VirtualCamera::new(0.0)
        .observe(&real.observations()[0].depth, k, &dingo.body, xy, yaw)
        .unwrap();
    assert_eq!(seen.observations()[0].depth, fresh);
}

#[test]
fn a_clone_runs_on_its_own_and_as_the_original_would() {
    // Facing the wall 1.2 m ahead: the step ends in contact, so the copy carries contacts.
    let mut env = env_with(
        RobotId::Dingo,
        2,
        &[
            episode([4.5, 3.0], 0.0, [9.0, 3.0]),
            episode([2.0, 2.0], 0.5, [4.0, 4.0]),
        ],
    );
    env.step(&[straight(3.0), straight(1.0)]).unwrap();
    let before: Vec<_> = (0..2).map(|i| env.pose(i)).collect();
    let mut copy = env.clone();
    let chunks = [straight(2.0), straight(1.5)];
    let ahead = copy.step(&chunks).unwrap();
    assert_ne!(copy.pose(1), before[1], "the copy moved");
    for (i, pose) in before.iter().enumerate() {
        assert_eq!(
            env.pose(i),
            *pose,
            "env {i}: stepping the copy moved the original"
        );
    }
    let same = env.step(&chunks).unwrap();
    for i in 0..2 {
        let ((a, ya), (b, yb)) = (env.pose(i), copy.pose(i));
        assert!(
            (a[0] - b[0]).abs() < 1e-6 && (a[1] - b[1]).abs() < 1e-6 && (ya - yb).abs() < 1e-6,
            "env {i}: the original went to {a:?} {ya}, its copy to {b:?} {yb}"
        );
        assert_eq!(same[i].collisions, ahead[i].collisions, "env {i}");
    }
}
