//! The closed-loop side of RTC guidance (docs/METHOD.md §6): remember each env's committed chunk in
//! the world frame, express what is left of it in the current robot frame as the guidance
//! target y with its prefix weights, and switch guidance off while the robot is stuck.

use std::collections::VecDeque;

use candle_core::{Device, Tensor};
use serde::{Deserialize, Serialize};
use xnavdp_env::frame::Frame;
use xnavdp_policy::config::{ConfigError, PolicyError};
use xnavdp_policy::guidance::{Guidance, prefix_weights};
use xnavdp_policy::perturb::network_units;

/// Guidance hyperparameters; the defaults are the reference's.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RtcConfig {
    /// η of most candidates.
    pub eta: f32,
    /// η of the weakly guided share (the reference: 0.05 on 2 of 8).
    pub eta_low: f32,
    /// Share of the candidates guided with `eta_low`.
    pub low_share: f64,
    /// Guided DDPM steps: k below this (the low-noise, fine-tuned steps).
    pub guided_steps: usize,
    /// Stuck = moved less than `stuck_distance_m` over the last `stuck_decisions` decisions.
    pub stuck_decisions: usize,
    pub stuck_distance_m: f64,
}

impl Default for RtcConfig {
    fn default() -> Self {
        RtcConfig {
            eta: 0.5,
            eta_low: 0.05,
            low_share: 0.25,
            guided_steps: 6,
            stuck_decisions: 5,
            stuck_distance_m: 0.1,
        }
    }
}

impl RtcConfig {
    pub fn validate(&self) -> Result<(), ConfigError> {
        let bad = |key: &str, rule: String| Err(ConfigError::new(format!("rtc.{key}"), rule));
        for (key, eta) in [("eta", self.eta), ("eta_low", self.eta_low)] {
            if !(eta.is_finite() && eta >= 0.0) {
                return bad(key, format!("must be finite and >= 0, got {eta}"));
            }
        }
        if !(0.0..=1.0).contains(&self.low_share) {
            return bad(
                "low_share",
                format!("must lie in [0, 1], got {}", self.low_share),
            );
        }
        if self.stuck_decisions < 2 {
            return bad(
                "stuck_decisions",
                format!("must be at least 2, got {}", self.stuck_decisions),
            );
        }
        if !(self.stuck_distance_m.is_finite() && self.stuck_distance_m >= 0.0) {
            return bad(
                "stuck_distance_m",
                format!("must be finite and >= 0, got {}", self.stuck_distance_m),
            );
        }
        Ok(())
    }

    /// η per candidate slot: `eta`, then the last ⌊low_share · n⌋ slots at `eta_low`.
    pub fn etas(&self, n: usize) -> Vec<f32> {
        let low = (self.low_share * n as f64).floor() as usize;
        (0..n)
            .map(|j| if j + low >= n { self.eta_low } else { self.eta })
            .collect()
    }
}

/// A planar pose in the world (odometry) frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Pose2 {
    pub xy: [f64; 2],
    pub yaw: f64,
}

impl Pose2 {
    fn frame(self) -> Frame {
        Frame::new(self.xy, self.yaw)
    }

    /// The yaw of an xyzw quaternion (roll and pitch ignored).
    pub fn from_quaternion(xy: [f64; 2], q: [f64; 4]) -> Pose2 {
        let [x, y, z, w] = q;
        Pose2 {
            xy,
            yaw: (2.0 * (w * z + x * y)).atan2(1.0 - 2.0 * (y * y + z * z)),
        }
    }
}

/// One env's memory between decisions.
#[derive(Clone, Debug, Default)]
pub struct ChunkMemory {
    /// Where the last committed chunk started and its waypoints, as world points.
    committed: Option<([f64; 2], Vec<[f64; 2]>)>,
    /// Positions at the last decisions, newest last.
    recent: VecDeque<[f64; 2]>,
}

impl ChunkMemory {
    pub fn clear(&mut self) {
        *self = ChunkMemory::default();
    }

    /// Records the robot's position at a decision (for the stuck test).
    pub fn observe(&mut self, pose: Pose2, config: &RtcConfig) {
        self.recent.push_back(pose.xy);
        while self.recent.len() > config.stuck_decisions {
            self.recent.pop_front();
        }
    }

    /// Whether the robot moved less than `stuck_distance_m` over the last decisions.
    pub fn stuck(&self, config: &RtcConfig) -> bool {
        let Some(first) = self.recent.front() else {
            return false;
        };
        self.recent.len() >= config.stuck_decisions
            && self
                .recent
                .iter()
                .all(|p| (p[0] - first[0]).hypot(p[1] - first[1]) < config.stuck_distance_m)
    }

    /// Remembers the chunk (robot frame at `pose`) the robot now executes.
    pub fn commit(&mut self, pose: Pose2, chunk: &[[f64; 2]]) {
        self.committed = Some((
            pose.xy,
            chunk.iter().map(|&p| pose.frame().to_world(p)).collect(),
        ));
    }

    /// What is left of the committed chunk in the frame of `pose`: the waypoints after the
    /// one nearest to the robot (the chunk's start counts as a waypoint), padded to `horizon`
    /// with the last, and how many are real. `None` when nothing is left.
    pub fn remaining(&self, pose: Pose2, horizon: usize) -> Option<(Vec<[f64; 2]>, usize)> {
        let (origin, chunk) = self.committed.as_ref()?;
        let local: Vec<[f64; 2]> = chunk.iter().map(|&p| pose.frame().to_robot(p)).collect();
        let norm = |p: [f64; 2]| p[0].hypot(p[1]);
        // Index 0 is the chunk's start, where the robot stood when it was committed.
        let mut nearest = 0;
        let mut best = norm(pose.frame().to_robot(*origin));
        for (i, &p) in local.iter().enumerate() {
            if norm(p) < best {
                best = norm(p);
                nearest = i + 1;
            }
        }
        let left: Vec<[f64; 2]> = local.into_iter().skip(nearest).take(horizon).collect();
        let valid = left.len();
        let last = *left.last()?;
        let mut padded = left;
        padded.resize(horizon, last);
        Some((padded, valid))
    }
}

/// The guidance for B envs at their current poses (`None` where an env has no pose), or
/// `None` when no env is guided: stuck or without a committed chunk.
pub fn guidance(
    config: &RtcConfig,
    envs: &[(&ChunkMemory, Option<Pose2>)],
    n: usize,
    scale: f64,
    device: &Device,
) -> Result<Option<Guidance>, PolicyError> {
    const H: usize = xnavdp_policy::dataset::CHUNK_LEN;
    let mut target = Vec::with_capacity(envs.len() * H * 2);
    let mut weights = Vec::with_capacity(envs.len() * H);
    let mut any = false;
    for (memory, pose) in envs {
        let left = pose
            .filter(|_| !memory.stuck(config))
            .and_then(|pose| memory.remaining(pose, H));
        match left {
            Some((chunk, valid)) => {
                any = true;
                target.extend(network_units::<H>(&chunk, scale).into_iter().flatten());
                weights.extend(prefix_weights(H, valid));
            }
            None => {
                target.extend([0.0; H * 2]);
                weights.extend([0.0; H]);
            }
        }
    }
    if !any {
        return Ok(None);
    }
    let b = envs.len();
    Ok(Some(Guidance {
        target: Tensor::from_vec(target, (b, H, 2), device)?,
        weights: Tensor::from_vec(weights, (b, H), device)?,
        eta: config.etas(n),
        steps: config.guided_steps,
    }))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: [f64; 2], b: [f64; 2]) -> bool {
        (a[0] - b[0]).abs() < 1e-9 && (a[1] - b[1]).abs() < 1e-9
    }

    #[test]
    fn the_rest_of_the_committed_chunk_is_expressed_in_the_current_frame() {
        let mut m = ChunkMemory::default();
        let start = Pose2 {
            xy: [1.0, 2.0],
            yaw: std::f64::consts::FRAC_PI_2,
        };
        // Straight ahead, 0.25 m apart: in the world it runs along +y from (1, 2).
        let chunk: Vec<[f64; 2]> = (1..=24).map(|k| [0.25 * k as f64, 0.0]).collect();
        assert!(m.remaining(start, 24).is_none());
        m.commit(start, &chunk);
        let (left, valid) = m.remaining(start, 24).unwrap();
        assert_eq!(valid, 24);
        assert!(close(left[0], [0.25, 0.0]) && close(left[23], [6.0, 0.0]));
        // 0.5 m on along the chunk and turned left by 90°: the rest lies on the robot's right.
        let moved = Pose2 {
            xy: [1.0, 2.5],
            yaw: std::f64::consts::PI,
        };
        let (left, valid) = m.remaining(moved, 24).unwrap();
        assert_eq!(valid, 22);
        assert!(close(left[0], [0.0, -0.25]), "{:?}", left[0]);
        assert!(close(left[21], [0.0, -5.5]) && close(left[23], [0.0, -5.5]));
        // Past the end: nothing left.
        let beyond = Pose2 {
            xy: [1.0, 9.0],
            yaw: 0.0,
        };
        assert!(m.remaining(beyond, 24).is_none());
        m.clear();
        assert!(m.remaining(start, 24).is_none());
    }

    #[test]
    fn a_robot_that_stops_moving_is_stuck_and_unguided() {
        let config = RtcConfig::default();
        let mut m = ChunkMemory::default();
        let at = |x: f64| Pose2 {
            xy: [x, 0.0],
            yaw: 0.0,
        };
        let chunk: Vec<[f64; 2]> = (1..=24).map(|k| [0.25 * k as f64, 0.0]).collect();
        m.commit(at(0.0), &chunk);
        for i in 0..5 {
            m.observe(at(0.3 * f64::from(i)), &config);
        }
        assert!(!m.stuck(&config));
        let dev = Device::Cpu;
        // At x = 1.1 the nearest waypoint is the 4th (1.0 m): 20 are left, from 1.25 m on.
        let g = guidance(&config, &[(&m, Some(at(1.1)))], 8, 4.0, &dev)
            .unwrap()
            .unwrap();
        assert_eq!(g.eta, [0.5, 0.5, 0.5, 0.5, 0.5, 0.5, 0.05, 0.05]);
        let w: Vec<Vec<f32>> = g.weights.to_vec2().unwrap();
        assert_eq!(w[0], prefix_weights(24, 20));
        // Network units: the first delta 0.15 m × 4, then 0.25 m steps are deltas of 1.
        let y: Vec<Vec<Vec<f32>>> = g.target.to_vec3().unwrap();
        assert!(
            (y[0][0][0] - 0.6).abs() < 1e-5 && (y[0][1][0] - 1.0).abs() < 1e-5,
            "{:?}",
            y[0]
        );
        assert!(y[0].iter().all(|d| d[1].abs() < 1e-6));
        for _ in 0..5 {
            m.observe(at(1.25), &config);
        }
        assert!(m.stuck(&config));
        assert!(
            guidance(&config, &[(&m, Some(at(1.25)))], 8, 4.0, &dev)
                .unwrap()
                .is_none()
        );
        // No pose, no guidance; a second env that is guided keeps the call guided.
        let fresh = ChunkMemory::default();
        let mut other = ChunkMemory::default();
        other.commit(at(0.0), &chunk);
        let g = guidance(
            &config,
            &[(&fresh, None), (&other, Some(at(0.0)))],
            4,
            4.0,
            &dev,
        )
        .unwrap()
        .unwrap();
        let w: Vec<Vec<f32>> = g.weights.to_vec2().unwrap();
        assert!(w[0].iter().all(|&x| x == 0.0) && w[1][0] == 1.0);
    }

    #[test]
    fn quaternion_yaw_and_config_validation() {
        let half = std::f64::consts::FRAC_PI_4;
        let p = Pose2::from_quaternion([0.0, 0.0], [0.0, 0.0, half.sin(), half.cos()]);
        assert!((p.yaw - std::f64::consts::FRAC_PI_2).abs() < 1e-12);
        assert!(RtcConfig::default().validate().is_ok());
        let bad = RtcConfig {
            eta: f32::NAN,
            ..RtcConfig::default()
        };
        assert_eq!(bad.validate().unwrap_err().key, "rtc.eta");
        let bad = RtcConfig {
            stuck_decisions: 1,
            ..RtcConfig::default()
        };
        assert_eq!(bad.validate().unwrap_err().key, "rtc.stuck_decisions");
    }
}
