//! Embodiment-specific locomotion: how a robot turns an MPC command (v, w) into the body
//! velocity its wheels or legs try to produce. Different per robot so that one policy cannot
//! fit all without adapting (the paper's point): response lag and acceleration limits for
//! all; gait sway and tracking error for Go2 and G1; G1 turns slowly and can fall.

use std::f64::consts::TAU;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use xnavdp_policy::config::ConfigError;

/// Parameters of a locomotion model (one `[locomotion]` table of an embodiment file).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LocomotionParams {
    /// First-order response time constant to a new command (s).
    pub lag: f64,
    /// Linear acceleration limit (m/s²).
    pub accel: f64,
    /// Yaw acceleration limit (rad/s²).
    pub ang_accel: f64,
    /// Highest yaw rate the gait achieves (rad/s); G1 turns slowly, so commands beyond it
    /// saturate.
    pub max_yaw_rate: f64,
    /// Gait sway: lateral velocity amplitude (m/s) and yaw-rate amplitude (rad/s) at
    /// `gait_frequency` (Hz), scaled by walking speed.
    pub sway_lateral: f64,
    pub sway_yaw: f64,
    pub gait_frequency: f64,
    /// Tracking error: per-episode gain bias (std, fraction) and per-control-step noise
    /// (std, m/s and rad/s).
    pub gain_std: f64,
    pub noise_v: f64,
    pub noise_w: f64,
    /// Largest horizontal force the drive applies (N).
    pub max_drive_force: f64,
    /// Collider half extents, forward and lateral (m).
    pub collider_half_extents: [f64; 2],
    /// Present for robots that can fall.
    #[serde(default)]
    pub fall: Option<FallParams>,
}

/// When and how a humanoid falls.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FallParams {
    /// Contact force that knocks the robot over (N).
    pub impact_force: f64,
    /// Root height standing and lying (m).
    pub standing_height: f64,
    pub fallen_height: f64,
    /// Time from the impact to lying (s).
    pub fall_time: f64,
}

impl LocomotionParams {
    pub(crate) fn validate(&self) -> Result<(), ConfigError> {
        let non_negative = [
            ("lag", self.lag),
            ("sway_lateral", self.sway_lateral),
            ("sway_yaw", self.sway_yaw),
            ("gait_frequency", self.gait_frequency),
            ("gain_std", self.gain_std),
            ("noise_v", self.noise_v),
            ("noise_w", self.noise_w),
        ];
        let positive = [
            ("accel", self.accel),
            ("ang_accel", self.ang_accel),
            ("max_yaw_rate", self.max_yaw_rate),
            ("max_drive_force", self.max_drive_force),
            ("collider_half_extents[0]", self.collider_half_extents[0]),
            ("collider_half_extents[1]", self.collider_half_extents[1]),
        ];
        for (name, v) in non_negative {
            if !(v.is_finite() && v >= 0.0) {
                return Err(ConfigError::new(
                    format!("locomotion.{name}"),
                    format!("must be >= 0, got {v}"),
                ));
            }
        }
        for (name, v) in positive {
            if !(v.is_finite() && v > 0.0) {
                return Err(ConfigError::new(
                    format!("locomotion.{name}"),
                    format!("must be positive, got {v}"),
                ));
            }
        }
        if let Some(f) = &self.fall {
            let ok = [f.impact_force, f.standing_height, f.fall_time]
                .iter()
                .all(|v| v.is_finite() && *v > 0.0)
                && f.fallen_height.is_finite()
                && f.fallen_height < f.standing_height;
            if !ok {
                return Err(ConfigError::new(
                    "locomotion.fall",
                    format!("{f:?} must have positive values and fallen < standing height"),
                ));
            }
        }
        Ok(())
    }
}

/// Body-frame velocity the robot tries to reach: forward, lateral (m/s), yaw rate (rad/s).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct BodyVelocity {
    pub forward: f64,
    pub lateral: f64,
    pub yaw_rate: f64,
}

/// The running state of one robot's locomotion.
#[derive(Clone, Debug)]
pub struct Locomotion {
    params: LocomotionParams,
    rng: ChaCha8Rng,
    /// The lagged, acceleration-limited command (m/s, rad/s).
    v: f64,
    w: f64,
    gain_v: f64,
    gain_w: f64,
    noise: [f64; 2],
    gait_phase: f64,
    /// Seconds since the fall began, when fallen.
    fallen_for: Option<f64>,
}

impl Locomotion {
    pub fn new(params: LocomotionParams, seed: u64) -> Locomotion {
        let mut l = Locomotion {
            params,
            rng: ChaCha8Rng::seed_from_u64(seed),
            v: 0.0,
            w: 0.0,
            gain_v: 1.0,
            gain_w: 1.0,
            noise: [0.0; 2],
            gait_phase: 0.0,
            fallen_for: None,
        };
        l.reset();
        l
    }

    pub fn params(&self) -> &LocomotionParams {
        &self.params
    }

    /// A new episode: at rest, standing, with fresh tracking biases.
    pub fn reset(&mut self) {
        self.v = 0.0;
        self.w = 0.0;
        self.noise = [0.0; 2];
        self.fallen_for = None;
        self.gain_v = 1.0 + self.params.gain_std * gaussian(&mut self.rng);
        self.gain_w = 1.0 + self.params.gain_std * gaussian(&mut self.rng);
        self.gait_phase = self.rng.random_range(0.0..1.0);
    }

    /// Draws the tracking noise that holds for the next control step.
    pub fn begin_control_step(&mut self) {
        self.noise = [
            self.params.noise_v * gaussian(&mut self.rng),
            self.params.noise_w * gaussian(&mut self.rng),
        ];
    }

    /// Advances by one physics step `dt` under the held command `[v, w]`.
    pub fn step(&mut self, command: [f64; 2], dt: f64) -> BodyVelocity {
        let p = &self.params;
        if let Some(t) = self.fallen_for.as_mut() {
            *t += dt;
            self.v = 0.0;
            self.w = 0.0;
            return BodyVelocity::default();
        }
        let target_v = self.gain_v * command[0] + self.noise[0];
        let target_w =
            (self.gain_w * command[1] + self.noise[1]).clamp(-p.max_yaw_rate, p.max_yaw_rate);
        // First-order lag, then the acceleration limits.
        let alpha = if p.lag > 0.0 { dt / (p.lag + dt) } else { 1.0 };
        let dv = (alpha * (target_v - self.v)).clamp(-p.accel * dt, p.accel * dt);
        let dw = (alpha * (target_w - self.w)).clamp(-p.ang_accel * dt, p.ang_accel * dt);
        self.v += dv;
        self.w += dw;
        // Gait sway grows with walking speed; zero when standing still.
        self.gait_phase = (self.gait_phase + p.gait_frequency * dt).fract();
        let gait = (self.v.abs() / 0.5).min(1.0);
        let s = (TAU * self.gait_phase).sin();
        let c = (TAU * self.gait_phase).cos();
        BodyVelocity {
            forward: self.v,
            lateral: p.sway_lateral * gait * s,
            yaw_rate: self.w + p.sway_yaw * gait * c,
        }
    }

    /// Reports the contact force of the last physics step: a hard hit knocks a humanoid over.
    pub fn observe_contact(&mut self, force: f64) {
        if let Some(f) = &self.params.fall
            && self.fallen_for.is_none()
            && force > f.impact_force
        {
            self.fallen_for = Some(0.0);
        }
    }

    pub fn is_fallen(&self) -> bool {
        self.fallen_for.is_some()
    }

    /// Height of the root (pelvis or base) above the floor (m): drops during a fall.
    pub fn root_height(&self, standing: f64) -> f64 {
        match (&self.params.fall, self.fallen_for) {
            (Some(f), Some(t)) => {
                let k = (t / f.fall_time).min(1.0);
                f.standing_height + (f.fallen_height - f.standing_height) * k
            }
            (Some(f), None) => f.standing_height,
            (None, _) => standing,
        }
    }
}

/// A standard normal draw (Box–Muller), so no distribution crate is needed.
pub(crate) fn gaussian(rng: &mut ChaCha8Rng) -> f64 {
    let u1: f64 = rng.random_range(f64::EPSILON..1.0);
    let u2: f64 = rng.random_range(0.0..1.0);
    (-2.0 * u1.ln()).sqrt() * (TAU * u2).cos()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::embodiment::Embodiment;
    use xnavdp_scenes::RobotId;

    fn run(id: RobotId, command: [f64; 2], seconds: f64) -> BodyVelocity {
        let e = Embodiment::builtin(id);
        let mut l = Locomotion::new(e.locomotion.clone(), 1);
        let mut out = BodyVelocity::default();
        for k in 0..(seconds / 0.01) as usize {
            if k % 4 == 0 {
                l.begin_control_step();
            }
            out = l.step(command, 0.01);
        }
        out
    }

    #[test]
    fn every_robot_reaches_a_held_command_and_respects_its_acceleration_limit() {
        for id in RobotId::ALL {
            let v = run(id, [0.5, 0.0], 5.0);
            assert!((v.forward - 0.5).abs() < 0.1, "{id}: {v:?}");
            let e = Embodiment::builtin(id);
            let mut l = Locomotion::new(e.locomotion.clone(), 2);
            let first = l.step([0.5, 0.0], 0.01);
            assert!(
                first.forward <= e.locomotion.accel * 0.01 + 1e-12,
                "{id} jumps to {first:?}"
            );
        }
    }

    #[test]
    fn g1_turns_slower_than_dingo_and_legged_robots_sway() {
        let dingo = run(RobotId::Dingo, [0.0, 0.5], 5.0);
        let g1 = run(RobotId::G1, [0.0, 0.5], 5.0);
        assert!(
            g1.yaw_rate.abs() < 0.8 * dingo.yaw_rate.abs(),
            "g1 {g1:?} dingo {dingo:?}"
        );
        let e = Embodiment::builtin(RobotId::Go2);
        let mut l = Locomotion::new(e.locomotion.clone(), 3);
        let lateral: Vec<f64> = (0..400).map(|_| l.step([0.5, 0.0], 0.01).lateral).collect();
        let (lo, hi) = lateral
            .iter()
            .fold((0.0f64, 0.0f64), |(a, b), &x| (a.min(x), b.max(x)));
        assert!(lo < -0.02 && hi > 0.02, "go2 sways sideways while walking");
        assert_eq!(
            run(RobotId::Dingo, [0.5, 0.0], 3.0).lateral,
            0.0,
            "wheels do not sway"
        );
    }

    #[test]
    fn a_hard_hit_latches_a_humanoid_fall_and_lowers_its_root() {
        let e = Embodiment::builtin(RobotId::G1);
        let mut l = Locomotion::new(e.locomotion.clone(), 4);
        l.observe_contact(100.0);
        assert!(!l.is_fallen(), "a light touch does not topple it");
        l.observe_contact(5000.0);
        assert!(l.is_fallen());
        for _ in 0..100 {
            assert_eq!(
                l.step([0.5, 0.3], 0.01),
                BodyVelocity::default(),
                "a fallen robot does not walk"
            );
        }
        assert!(l.root_height(0.0) < 0.4);
        let mut dingo = Locomotion::new(Embodiment::builtin(RobotId::Dingo).locomotion, 5);
        dingo.observe_contact(1e6);
        assert!(!dingo.is_fallen(), "wheeled robots cannot fall");
    }
}
