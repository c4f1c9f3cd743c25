use super::bench::representative_chunks;
use super::*;
use crate::chunk::{ChunkConfig, postprocess};
use proptest::prelude::{ProptestConfig, any, prop, prop_assert, proptest};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn mpc(solver: MpcSolver, dt: f64, horizon: usize) -> Mpc {
    let config = MpcConfig {
        solver,
        ..MpcConfig::for_control_step(dt, horizon)
    };
    Mpc::new(config).unwrap()
}

/// J of `controls` from x0 against `reference` (the quantity the solver minimises).
fn cost_of(mpc: &mut Mpc, x0: State, reference: &[[f64; 2]], controls: &[Control]) -> f64 {
    let config = MpcConfig {
        max_iterations: 1,
        tolerance: f64::MAX,
        ..mpc.config().clone()
    };
    let mut evaluator = Mpc::new(config).unwrap();
    evaluator.solve(x0, reference, Some(controls)).unwrap().cost
}

/// A random smooth reference of N points from the origin: heading random walk at a random
/// speed, sometimes in reverse.
fn random_reference(rng: &mut ChaCha8Rng, dt: f64, horizon: usize) -> Vec<[f64; 2]> {
    let speed = rng.random_range(0.05..0.6) * if rng.random_bool(0.2) { -1.0 } else { 1.0 };
    let (mut heading, mut p) = (rng.random_range(-0.5..0.5_f64), [0.0_f64, 0.0_f64]);
    (0..horizon)
        .map(|_| {
            heading += rng.random_range(-0.08..0.08) * dt / 0.1;
            p = [
                p[0] + speed * dt * heading.cos(),
                p[1] + speed * dt * heading.sin(),
            ];
            p
        })
        .collect()
}

#[test]
fn straight_chunk_drives_at_the_desired_speed_without_turning() {
    let points: Vec<[f64; 2]> = (1..=24).map(|i| [0.1 * i as f64, 0.0]).collect();
    let chunk = postprocess(&points, &ChunkConfig::default()).unwrap();
    assert_eq!(chunk.desired_speed, 0.5);
    for solver in [MpcSolver::Riccati, MpcSolver::Dense] {
        let solution = track_chunk(&mut mpc(solver, 0.1, 30), &chunk).unwrap();
        // The last steps slow down (only the terminal state still sees them): skip them.
        for u in &solution.controls[..20] {
            assert!((u[0] - 0.5).abs() < 0.02, "{solver:?}: v = {}", u[0]);
            assert!(u[1].abs() < 1e-9, "{solver:?}: w = {}", u[1]);
        }
    }
}

/// Within 1 cm over the first 80 % of the horizon and 4 cm at its end: the last controls
/// only move the last states, so the optimum relaxes them (an MPC end effect: w tapers
/// off, v drops over the last steps).
#[test]
fn arc_of_radius_2m_is_tracked_within_1cm_before_the_horizon_end() {
    let points: Vec<[f64; 2]> = (1..=30)
        .map(|i| {
            let angle = 0.1 * i as f64 / 2.0;
            [2.0 * angle.sin(), 2.0 * (1.0 - angle.cos())]
        })
        .collect();
    let chunk = postprocess(&points, &ChunkConfig::default()).unwrap();
    assert_eq!(chunk.desired_speed, 0.5);
    for (dt, horizon) in [(0.1, 30), (0.04, 75)] {
        let mut mpc = mpc(MpcSolver::default(), dt, horizon);
        let reference = reference_points(&chunk.waypoints, 0.5 * dt, horizon);
        let solution = mpc.solve([0.0; 3], &reference, None).unwrap();
        let errors: Vec<f64> = solution.states[1..]
            .iter()
            .zip(&reference)
            .map(|(x, r)| (x[0] - r[0]).hypot(x[1] - r[1]))
            .collect();
        let (early, late) = errors.split_at(horizon * 4 / 5);
        let worst_early = early.iter().fold(0.0_f64, |m, &e| m.max(e));
        let worst_late = late.iter().fold(0.0_f64, |m, &e| m.max(e));
        assert!(
            worst_early < 0.01,
            "N = {horizon}: {worst_early} m in the first 80 %"
        );
        assert!(
            worst_late < 0.04,
            "N = {horizon}: {worst_late} m at the end"
        );
        // Mid-horizon the yaw rate is v / R = 0.25 rad/s.
        let w = solution.controls[horizon / 2][1];
        assert!((w - 0.25).abs() < 0.02, "N = {horizon}: w = {w}");
    }
}

#[test]
fn optimum_is_no_worse_than_hand_made_controls() {
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    for (dt, horizon) in [(0.1, 30), (0.04, 75)] {
        for solver in [MpcSolver::Riccati, MpcSolver::Dense] {
            let mut mpc = mpc(solver, dt, horizon);
            for _ in 0..10 {
                let reference = random_reference(&mut rng, dt, horizon);
                // Hand-made: constant speed towards the end of the reference, no turning.
                let end = reference[horizon - 1];
                let v = end[0].hypot(end[1]) / (dt * horizon as f64) * end[0].signum();
                let hand_made = vec![[v.clamp(-0.5, 0.5), 0.0]; horizon];
                let hand_cost = cost_of(&mut mpc, [0.0; 3], &reference, &hand_made);
                let cold = mpc.solve([0.0; 3], &reference, None).unwrap();
                assert!(
                    cold.cost <= hand_cost * (1.0 + 1e-9),
                    "{solver:?}: {} > {hand_cost}",
                    cold.cost
                );
                let warm = mpc.solve([0.0; 3], &reference, Some(&hand_made)).unwrap();
                assert!(
                    warm.cost <= hand_cost,
                    "{solver:?}: {} > {hand_cost}",
                    warm.cost
                );
            }
        }
    }
}

#[test]
fn both_solvers_reach_the_same_optimum() {
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    for (dt, horizon) in [(0.1, 30), (0.04, 75)] {
        let tight = |solver| MpcConfig {
            solver,
            tolerance: 1e-12,
            max_iterations: 200,
            ..MpcConfig::for_control_step(dt, horizon)
        };
        let mut ddp = Mpc::new(tight(MpcSolver::Riccati)).unwrap();
        let mut dense = Mpc::new(tight(MpcSolver::Dense)).unwrap();
        let mut references: Vec<Vec<[f64; 2]>> = (0..20)
            .map(|_| random_reference(&mut rng, dt, horizon))
            .collect();
        references.extend(
            representative_chunks()
                .iter()
                .map(|c| reference_points(&c.waypoints, c.desired_speed * dt, horizon)),
        );
        for reference in &references {
            let a = ddp.solve([0.0; 3], reference, None).unwrap();
            let b = dense.solve([0.0; 3], reference, None).unwrap();
            let relative = (a.cost - b.cost).abs() / a.cost.max(b.cost).max(1e-9);
            assert!(
                relative < 1e-4,
                "N = {horizon}: box-DDP {} vs dense {}",
                a.cost,
                b.cost
            );
        }
    }
}

#[test]
fn horizons_of_30_and_75_both_work() {
    for (dt, horizon) in [(0.1, 30), (0.04, 75)] {
        for solver in [MpcSolver::Riccati, MpcSolver::Dense] {
            let mut mpc = mpc(solver, dt, horizon);
            for chunk in representative_chunks() {
                let solution = track_chunk(&mut mpc, &chunk).unwrap();
                assert_eq!(solution.controls.len(), horizon);
                assert_eq!(solution.states.len(), horizon + 1);
                assert_eq!(solution.states[0], [0.0; 3]);
                assert!(solution.cost.is_finite());
                assert!(solution.iterations >= 1 && solution.iterations <= 50);
            }
        }
    }
}

#[test]
fn reverse_chunk_is_driven_in_reverse() {
    let points: Vec<[f64; 2]> = (1..=24).map(|i| [-0.05 * i as f64, 0.0]).collect();
    let chunk = postprocess(&points, &ChunkConfig::default()).unwrap();
    let solution = track_chunk(&mut mpc(MpcSolver::default(), 0.1, 30), &chunk).unwrap();
    assert!(
        solution.controls[..10]
            .iter()
            .all(|u| u[0] < 0.0 && u[1].abs() < 1e-9)
    );
    assert!(solution.states.iter().all(|x| x[2].abs() < 1e-9));
}

#[test]
fn bad_input_is_rejected() {
    let mut mpc = mpc(MpcSolver::default(), 0.1, 30);
    let reference = vec![[0.1, 0.0]; 30];
    assert_eq!(
        mpc.solve([0.0; 3], &reference[..29], None),
        Err(MpcError::ReferenceLength {
            expected: 30,
            got: 29
        })
    );
    assert_eq!(
        mpc.solve([f64::NAN, 0.0, 0.0], &reference, None),
        Err(MpcError::NonFiniteState)
    );
    let mut bad = reference.clone();
    bad[7][1] = f64::INFINITY;
    assert_eq!(
        mpc.solve([0.0; 3], &bad, None),
        Err(MpcError::NonFiniteReference(7))
    );
    assert_eq!(
        mpc.solve([0.0; 3], &reference, Some(&[[0.0, 0.0]; 3])),
        Err(MpcError::WarmStartLength {
            expected: 30,
            got: 3
        })
    );
    let mut warm = vec![[0.0, 0.0]; 30];
    warm[2][0] = f64::NAN;
    assert_eq!(
        mpc.solve([0.0; 3], &reference, Some(&warm)),
        Err(MpcError::NonFiniteWarmStart(2))
    );
    let base = MpcConfig::default();
    for config in [
        MpcConfig {
            horizon: 0,
            ..base.clone()
        },
        MpcConfig {
            dt: 0.0,
            ..base.clone()
        },
        MpcConfig {
            dt: f64::NAN,
            ..base.clone()
        },
        MpcConfig {
            v_max: -1.0,
            ..base.clone()
        },
        MpcConfig {
            r: [0.05, 0.0],
            ..base.clone()
        },
        MpcConfig {
            q: [10.0, -1.0, 0.0],
            ..base.clone()
        },
        MpcConfig {
            max_iterations: 0,
            ..base.clone()
        },
    ] {
        assert!(matches!(
            Mpc::new(config),
            Err(MpcError::InvalidConfig { .. })
        ));
    }
    assert_eq!(
        Mpc::new(MpcConfig { horizon: 0, ..base })
            .err()
            .unwrap()
            .to_string(),
        "invalid MPC config: `horizon` must be between 1 and 1000"
    );
    assert_eq!(solves_per_second(MpcSolver::Riccati, 30, -0.1, 0.01), 0.0);
}

#[test]
fn heading_weight_uses_the_reference_direction() {
    // With q_θ > 0 a reference along +y from a robot facing +y costs nothing to follow.
    let config = MpcConfig {
        q: [10.0, 10.0, 1.0],
        q_terminal: [10.0, 10.0, 1.0],
        ..MpcConfig::default()
    };
    let mut mpc = Mpc::new(config).unwrap();
    let reference: Vec<[f64; 2]> = (1..=30).map(|k| [0.0, 0.05 * k as f64]).collect();
    let x0 = [0.0, 0.0, std::f64::consts::FRAC_PI_2];
    let solution = mpc.solve(x0, &reference, None).unwrap();
    assert!(
        solution.controls[..25]
            .iter()
            .all(|u| (u[0] - 0.5).abs() < 0.02 && u[1].abs() < 1e-6)
    );
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(48))]
    #[test]
    fn controls_stay_within_the_box(
        seed in any::<u64>(),
        scale in 0.1..3.0_f64,
        dense in any::<bool>(),
        x0 in prop::array::uniform3(-1.0..1.0_f64),
    ) {
        let solver = if dense { MpcSolver::Dense } else { MpcSolver::Riccati };
        let mut mpc = mpc(solver, 0.1, 30);
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        // Random, possibly wild references (far jumps force both limits).
        let reference: Vec<[f64; 2]> =
            (0..30).map(|_| [rng.random_range(-scale..scale), rng.random_range(-scale..scale)]).collect();
        let solution = mpc.solve(x0, &reference, None).unwrap();
        for u in &solution.controls {
            prop_assert!(u[0].abs() <= 0.5 && u[1].abs() <= 0.5, "{u:?}");
        }
        prop_assert!(solution.cost.is_finite());
    }
}
