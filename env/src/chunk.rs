//! Post-processing of the chosen waypoint chunk before the MPC tracks it (docs/METHOD.md §2):
//! validation, truncation of a backward start, kinematic feasibility (desired speed and the
//! turning circles) and smoothing with a weighted cubic smoothing spline; plus the MPC's
//! reference points along the result (docs/METHOD.md §5).
//!
//! Frame (docs/METHOD.md §1): robot frame, x forward, y left, metres, the robot at the origin
//! facing +x. The origin is the implicit first point of every polyline in this file: a chunk of H
//! waypoints is the path origin → w_0 → … → w_{H-1}.

use serde::{Deserialize, Serialize};

/// Segments shorter than this (m) have no direction; curvature and truncation skip them.
const MIN_SEGMENT: f64 = 1e-9;

/// Hyperparameters of the post-processing; `Default` = the reference values (docs/METHOD.md §2).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ChunkConfig {
    /// Top desired speed (m/s); also the MPC's |v| limit (docs/METHOD.md §5).
    pub v_max: f64,
    /// Lowest desired speed (m/s), for short or sharply curved chunks.
    pub v_min: f64,
    /// Path length (m) from which a chunk gets the full speed: v ≤ v_max · min(L / this, 1).
    pub full_speed_length: f64,
    /// Yaw-rate limit (rad/s): on curves v ≤ w_max / κ_max, and turning radii scale with v / w_max.
    pub w_max: f64,
    /// Number of leading waypoints whose curvature limits the speed.
    pub curvature_window: usize,
    /// Turning-circle radius = this · v / w_max (a little inside the unicycle's v / w_max).
    pub turning_circle_factor: f64,
    /// Length (m) of the straight run-out that replaces everything after a backward prefix.
    pub continuation_length: f64,
    /// Smoothing parameter λ of the spline (m³ per unit weight); 0 interpolates.
    pub smoothing: f64,
    /// Spline weight of the robot's own position, the origin (index 0).
    pub weight_near: f64,
    /// Factor by which the spline weight falls per waypoint index.
    pub weight_decay: f64,
    /// Floor of the spline weights, reached by the far waypoints.
    pub weight_far: f64,
}

impl Default for ChunkConfig {
    fn default() -> Self {
        ChunkConfig {
            v_max: 0.5,
            v_min: 0.05,
            full_speed_length: 2.0,
            w_max: 0.5,
            curvature_window: 12,
            turning_circle_factor: 0.85,
            // One waypoint step of a unit network delta (docs/METHOD.md §1: 0.25 m).
            continuation_length: 0.25,
            smoothing: 0.005,
            weight_near: 1000.0,
            weight_decay: 0.75,
            weight_far: 1.0,
        }
    }
}

impl ChunkConfig {
    /// Checks every field; the post-processing is only defined for a valid config.
    pub fn validate(&self) -> Result<(), ChunkError> {
        let positive = |field: &'static str, value: f64| {
            if value.is_finite() && value > 0.0 {
                Ok(())
            } else {
                Err(ChunkError::InvalidConfig {
                    field,
                    requirement: "a finite number > 0",
                })
            }
        };
        positive("v_min", self.v_min)?;
        positive("v_max", self.v_max)?;
        positive("full_speed_length", self.full_speed_length)?;
        positive("w_max", self.w_max)?;
        positive("turning_circle_factor", self.turning_circle_factor)?;
        positive("continuation_length", self.continuation_length)?;
        positive("weight_near", self.weight_near)?;
        positive("weight_decay", self.weight_decay)?;
        positive("weight_far", self.weight_far)?;
        if self.v_min > self.v_max {
            return Err(ChunkError::InvalidConfig {
                field: "v_min",
                requirement: "at most v_max",
            });
        }
        if self.curvature_window == 0 {
            return Err(ChunkError::InvalidConfig {
                field: "curvature_window",
                requirement: "at least 1",
            });
        }
        if !(self.smoothing.is_finite() && self.smoothing >= 0.0) {
            return Err(ChunkError::InvalidConfig {
                field: "smoothing",
                requirement: "a finite number >= 0",
            });
        }
        if self.weight_decay > 1.0 {
            return Err(ChunkError::InvalidConfig {
                field: "weight_decay",
                requirement: "at most 1 (weights must not grow with the index)",
            });
        }
        Ok(())
    }
}

/// Why a chunk (or the config) cannot be post-processed.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum ChunkError {
    #[error("chunk has {0} waypoint(s), at least 2 are needed")]
    TooFewWaypoints(usize),
    #[error("waypoint {0} is not finite")]
    NonFinite(usize),
    #[error("invalid chunk config: `{field}` must be {requirement}")]
    InvalidConfig {
        field: &'static str,
        requirement: &'static str,
    },
}

/// A chunk ready for the MPC.
#[derive(Clone, Debug, PartialEq)]
pub struct ProcessedChunk {
    /// The post-processed waypoints (robot frame, m), as many as the input had.
    pub waypoints: Vec<[f64; 2]>,
    /// Speed (m/s) the MPC reference advances at.
    pub desired_speed: f64,
    /// Whether a backward start was truncated.
    pub truncated: bool,
}

/// Rejects chunks the post-processing cannot handle: fewer than 2 waypoints or a non-finite
/// coordinate.
pub fn validate(points: &[[f64; 2]]) -> Result<(), ChunkError> {
    if points.len() < 2 {
        return Err(ChunkError::TooFewWaypoints(points.len()));
    }
    match points
        .iter()
        .position(|p| !(p[0].is_finite() && p[1].is_finite()))
    {
        Some(index) => Err(ChunkError::NonFinite(index)),
        None => Ok(()),
    }
}

/// The whole post-processing of docs/METHOD.md §2, in its order: truncation, desired speed,
/// turning circles, smoothing.
pub fn postprocess(
    points: &[[f64; 2]],
    config: &ChunkConfig,
) -> Result<ProcessedChunk, ChunkError> {
    validate(points)?;
    config.validate()?;
    let (truncated_points, truncated) = truncate(points, config.continuation_length);
    let speed = desired_speed(&truncated_points, config);
    let radius = config.turning_circle_factor * speed / config.w_max;
    let feasible = push_out_of_turning_circles(&truncated_points, radius);
    Ok(ProcessedChunk {
        waypoints: smooth(&feasible, config),
        desired_speed: speed,
        truncated,
    })
}

/// docs/METHOD.md §2 truncation. The backward prefix is the longest run of leading segments
/// (starting with origin → w_0) whose x component is negative. If it is neither empty nor the
/// whole chunk, the waypoints after it are replaced by a straight run-out of
/// `continuation_length` along the prefix's last segment direction, the replaced waypoints
/// spaced evenly on it: the controller then executes one clean reverse manoeuvre instead of a
/// reverse followed by a u-turn, and the chunk keeps its waypoint count.
/// Note: a first waypoint even slightly behind the robot (x < 0) counts as a backward start.
fn truncate(points: &[[f64; 2]], continuation_length: f64) -> (Vec<[f64; 2]>, bool) {
    let mut previous = [0.0, 0.0];
    let mut prefix = 0;
    for p in points {
        if p[0] - previous[0] >= 0.0 {
            break;
        }
        previous = *p;
        prefix += 1;
    }
    if prefix == 0 || prefix == points.len() {
        return (points.to_vec(), false);
    }
    let last = points[prefix - 1];
    let before = if prefix >= 2 {
        points[prefix - 2]
    } else {
        [0.0, 0.0]
    };
    // Nonzero: the segment has a negative x component.
    let direction = normalized(sub(last, before));
    let replaced = points.len() - prefix;
    let mut out = points[..prefix].to_vec();
    out.extend((1..=replaced).map(|j| {
        let s = continuation_length * j as f64 / replaced as f64;
        [last[0] + s * direction[0], last[1] + s * direction[1]]
    }));
    (out, true)
}

/// docs/METHOD.md §2 desired speed: v = min(clamp(v_max · min(L / full_speed_length, 1)),
/// clamp(w_max / κ_max)), both clamped to [v_min, v_max], with L the path length from the
/// origin and κ_max the largest curvature at the first `curvature_window` waypoints.
pub fn desired_speed(points: &[[f64; 2]], config: &ChunkConfig) -> f64 {
    // max/min instead of clamp: never panics, even for a config that failed validation.
    let bounded = |v: f64| v.max(config.v_min).min(config.v_max);
    let length = path_length(points);
    let from_length = config.v_max * (length / config.full_speed_length).min(1.0);
    let from_curvature = config.w_max / max_curvature(points, config.curvature_window);
    bounded(from_length).min(bounded(from_curvature))
}

/// Length (m) of origin → w_0 → … → w_last.
fn path_length(points: &[[f64; 2]]) -> f64 {
    let mut previous = [0.0, 0.0];
    let mut length = 0.0;
    for p in points {
        length += norm(sub(*p, previous));
        previous = *p;
    }
    length
}

/// Largest discrete curvature (1/m) at waypoints w_0 … w_{window-1}: the turning angle between
/// the segments into and out of a waypoint over their mean length. Unlike the circumscribed
/// circle (Menger) formula it stays large at a cusp, where the path doubles back.
fn max_curvature(points: &[[f64; 2]], window: usize) -> f64 {
    let mut max = 0.0_f64;
    for i in 0..window.min(points.len().saturating_sub(1)) {
        let before = if i == 0 { [0.0, 0.0] } else { points[i - 1] };
        let incoming = sub(points[i], before);
        let outgoing = sub(points[i + 1], points[i]);
        let (a, b) = (norm(incoming), norm(outgoing));
        if a < MIN_SEGMENT || b < MIN_SEGMENT {
            continue;
        }
        let turn = cross(incoming, outgoing)
            .atan2(dot(incoming, outgoing))
            .abs();
        max = max.max(turn / (0.5 * (a + b)));
    }
    max
}

/// docs/METHOD.md §2 turning circles: a unicycle at speed v with |w| ≤ w_max cannot reach the
/// inside of the two circles of radius v / w_max tangent to its heading, centred at (0, ±r);
/// waypoints inside one are moved radially out onto it. (The circles touch only at the
/// origin, so a point is inside at most one.)
fn push_out_of_turning_circles(points: &[[f64; 2]], radius: f64) -> Vec<[f64; 2]> {
    points
        .iter()
        .map(|&p| {
            for centre in [[0.0, radius], [0.0, -radius]] {
                let offset = sub(p, centre);
                let distance = norm(offset);
                if distance < radius {
                    // A point exactly at a centre has no radial direction: send it ahead.
                    let direction = if distance > MIN_SEGMENT {
                        [offset[0] / distance, offset[1] / distance]
                    } else {
                        [1.0, 0.0]
                    };
                    return [
                        centre[0] + radius * direction[0],
                        centre[1] + radius * direction[1],
                    ];
                }
            }
            p
        })
        .collect()
}

/// docs/METHOD.md §2 smoothing: a weighted cubic smoothing spline through origin, w_0, …, fitted to
/// x(t) and y(t) separately, t = cumulative chord length. It minimises
/// Σ_i ω_i |p_i − f(t_i)|² + λ ∫ |f''(t)|² dt with ω_i = max(weight_near · weight_decay^i,
/// weight_far): the robot's position and the near waypoints, which the MPC executes first,
/// barely move, the far ones are smoothed most. Solved with Reinsch's algorithm (Green &
/// Silverman 1994, §2.3): one symmetric pentadiagonal system for the second derivatives at
/// the interior knots. Returns the fitted waypoints (the origin's fit is dropped).
fn smooth(points: &[[f64; 2]], config: &ChunkConfig) -> Vec<[f64; 2]> {
    // Knot spacing floor (m): coincident waypoints would make the system singular.
    const MIN_KNOT_SPACING: f64 = 1e-3;
    let mut data = Vec::with_capacity(points.len() + 1);
    data.push([0.0, 0.0]);
    data.extend_from_slice(points);
    let n = data.len();
    if n < 3 || config.smoothing == 0.0 {
        return points.to_vec();
    }
    let h: Vec<f64> = data
        .windows(2)
        .map(|pair| norm(sub(pair[1], pair[0])).max(MIN_KNOT_SPACING))
        .collect();
    let inverse_weight: Vec<f64> = (0..n)
        .map(|i| {
            let weight =
                (config.weight_near * config.weight_decay.powi(i as i32)).max(config.weight_far);
            1.0 / weight
        })
        .collect();
    // Column j of Q (interior knot j + 1) has entries at rows j, j + 1, j + 2.
    let m = n - 2;
    let q = |j: usize| [1.0 / h[j], -1.0 / h[j] - 1.0 / h[j + 1], 1.0 / h[j + 1]];
    let lambda = config.smoothing;
    // M = R + λ Qᵀ W⁻¹ Q as its diagonal and first two super-diagonals.
    let mut band = vec![[0.0; 3]; m];
    for j in 0..m {
        let qj = q(j);
        band[j][0] = (h[j] + h[j + 1]) / 3.0
            + lambda
                * (0..3)
                    .map(|r| qj[r] * qj[r] * inverse_weight[j + r])
                    .sum::<f64>();
        if j + 1 < m {
            let qk = q(j + 1);
            band[j][1] = h[j + 1] / 6.0
                + lambda
                    * (qj[1] * qk[0] * inverse_weight[j + 1]
                        + qj[2] * qk[1] * inverse_weight[j + 2]);
        }
        if j + 2 < m {
            band[j][2] = lambda * qj[2] * q(j + 2)[0] * inverse_weight[j + 2];
        }
    }
    let factor = PentadiagonalLdl::factor(&band);
    let mut fitted = data.clone();
    for axis in 0..2 {
        let mut gamma: Vec<f64> = (0..m)
            .map(|j| {
                let qj = q(j);
                (0..3).map(|r| qj[r] * data[j + r][axis]).sum::<f64>()
            })
            .collect();
        factor.solve(&mut gamma);
        // f = y − λ W⁻¹ Q γ
        for (j, g) in gamma.iter().enumerate() {
            let qj = q(j);
            for r in 0..3 {
                fitted[j + r][axis] -= lambda * inverse_weight[j + r] * qj[r] * g;
            }
        }
    }
    fitted.split_off(1)
}

/// LDLᵀ factor of a symmetric positive definite pentadiagonal matrix.
struct PentadiagonalLdl {
    d: Vec<f64>,
    l1: Vec<f64>,
    l2: Vec<f64>,
}

impl PentadiagonalLdl {
    /// `band[i] = [M(i, i), M(i, i + 1), M(i, i + 2)]`.
    fn factor(band: &[[f64; 3]]) -> Self {
        let m = band.len();
        let (mut d, mut l1, mut l2) = (vec![0.0; m], vec![0.0; m], vec![0.0; m]);
        for i in 0..m {
            let mut di = band[i][0];
            let mut e = band[i][1];
            if i >= 1 {
                di -= l1[i - 1] * l1[i - 1] * d[i - 1];
                e -= l2[i - 1] * d[i - 1] * l1[i - 1];
            }
            if i >= 2 {
                di -= l2[i - 2] * l2[i - 2] * d[i - 2];
            }
            d[i] = di;
            l1[i] = e / di;
            l2[i] = band[i][2] / di;
        }
        PentadiagonalLdl { d, l1, l2 }
    }

    /// Solves M x = b in place.
    fn solve(&self, b: &mut [f64]) {
        let m = b.len();
        for i in 0..m {
            if i >= 1 {
                b[i] -= self.l1[i - 1] * b[i - 1];
            }
            if i >= 2 {
                b[i] -= self.l2[i - 2] * b[i - 2];
            }
        }
        for (x, d) in b.iter_mut().zip(&self.d) {
            *x /= d;
        }
        for i in (0..m).rev() {
            if i + 1 < m {
                b[i] -= self.l1[i] * b[i + 1];
            }
            if i + 2 < m {
                b[i] -= self.l2[i] * b[i + 2];
            }
        }
    }
}

/// docs/METHOD.md §5 MPC reference: `n` points along origin → w_0 → … at arc lengths
/// spacing, 2 · spacing, …, n · spacing (spacing = desired_v · control_dt), clamped at the
/// chunk's end, so the tail repeats the last waypoint. A negative or NaN spacing counts as 0
/// and an empty chunk as the origin alone.
pub fn reference_points(waypoints: &[[f64; 2]], spacing: f64, n: usize) -> Vec<[f64; 2]> {
    let spacing = spacing.max(0.0);
    let mut out = Vec::with_capacity(n);
    let mut start = [0.0, 0.0];
    let mut travelled = 0.0;
    let mut segment = 0;
    for k in 1..=n {
        let target = k as f64 * spacing;
        loop {
            let Some(&end) = waypoints.get(segment) else {
                out.push(start);
                break;
            };
            let length = norm(sub(end, start));
            if target <= travelled + length {
                let t = if length > 0.0 {
                    (target - travelled) / length
                } else {
                    1.0
                };
                out.push([
                    start[0] + t * (end[0] - start[0]),
                    start[1] + t * (end[1] - start[1]),
                ]);
                break;
            }
            travelled += length;
            start = end;
            segment += 1;
        }
    }
    out
}

fn sub(a: [f64; 2], b: [f64; 2]) -> [f64; 2] {
    [a[0] - b[0], a[1] - b[1]]
}

fn dot(a: [f64; 2], b: [f64; 2]) -> f64 {
    a[0] * b[0] + a[1] * b[1]
}

fn cross(a: [f64; 2], b: [f64; 2]) -> f64 {
    a[0] * b[1] - a[1] * b[0]
}

fn norm(a: [f64; 2]) -> f64 {
    a[0].hypot(a[1])
}

fn normalized(a: [f64; 2]) -> [f64; 2] {
    let length = norm(a);
    [a[0] / length, a[1] / length]
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `n` waypoints along +x at `spacing`.
    fn straight(n: usize, spacing: f64) -> Vec<[f64; 2]> {
        (1..=n).map(|i| [i as f64 * spacing, 0.0]).collect()
    }

    /// `n` waypoints on a left arc of `radius` from the origin, `spacing` apart along it.
    fn arc(n: usize, radius: f64, spacing: f64) -> Vec<[f64; 2]> {
        (1..=n)
            .map(|i| {
                let angle = i as f64 * spacing / radius;
                [radius * angle.sin(), radius * (1.0 - angle.cos())]
            })
            .collect()
    }

    /// Sum of |turning angle| at each waypoint from `from` on.
    fn total_turning(points: &[[f64; 2]], from: usize) -> f64 {
        (from.max(1)..points.len() - 1)
            .map(|i| {
                let a = sub(points[i], points[i - 1]);
                let b = sub(points[i + 1], points[i]);
                cross(a, b).atan2(dot(a, b)).abs()
            })
            .sum()
    }

    #[test]
    fn bad_input_is_rejected_with_a_clear_error() {
        let config = ChunkConfig::default();
        let one = postprocess(&[[1.0, 0.0]], &config).unwrap_err();
        assert_eq!(
            one.to_string(),
            "chunk has 1 waypoint(s), at least 2 are needed"
        );
        assert_eq!(validate(&[]), Err(ChunkError::TooFewWaypoints(0)));
        let mut points = straight(24, 0.1);
        points[3][1] = f64::NAN;
        let nan = postprocess(&points, &config).unwrap_err();
        assert_eq!(nan.to_string(), "waypoint 3 is not finite");
        points[3][1] = f64::INFINITY;
        assert_eq!(validate(&points), Err(ChunkError::NonFinite(3)));
        let bad = ChunkConfig {
            v_min: 0.6,
            ..ChunkConfig::default()
        };
        assert!(matches!(
            postprocess(&straight(24, 0.1), &bad),
            Err(ChunkError::InvalidConfig { field: "v_min", .. })
        ));
        let bad = ChunkConfig {
            smoothing: f64::NAN,
            ..ChunkConfig::default()
        };
        assert!(bad.validate().is_err());
        assert!(ChunkConfig::default().validate().is_ok());
    }

    #[test]
    fn backward_start_is_truncated_into_a_clean_reverse() {
        // 6 waypoints backwards, then a u-turn forwards.
        let mut points: Vec<[f64; 2]> = (1..=6)
            .map(|i| [-0.1 * i as f64, 0.02 * i as f64])
            .collect();
        points.extend((1..=18).map(|i| [-0.6 + 0.1 * i as f64, 0.12 + 0.05 * i as f64]));
        let (cut, truncated) = truncate(&points, 0.25);
        assert!(truncated);
        assert_eq!(cut.len(), 24);
        assert_eq!(&cut[..6], &points[..6]);
        // The run-out continues the last backward segment's direction for 0.25 m.
        let direction = normalized([-0.1, 0.02]);
        for w in cut.windows(2) {
            assert!(w[1][0] < w[0][0], "x must keep decreasing: {w:?}");
        }
        let end = [
            points[5][0] + 0.25 * direction[0],
            points[5][1] + 0.25 * direction[1],
        ];
        assert!(norm(sub(cut[23], end)) < 1e-12);
        let processed = postprocess(&points, &ChunkConfig::default()).unwrap();
        assert!(processed.truncated);
        assert!(processed.waypoints.iter().all(|p| p[0] < 0.0));
    }

    #[test]
    fn forward_and_fully_backward_chunks_are_not_truncated() {
        let forward = arc(24, 2.0, 0.1);
        assert_eq!(truncate(&forward, 0.25), (forward.clone(), false));
        let backward: Vec<[f64; 2]> = forward.iter().map(|p| [-p[0], p[1]]).collect();
        assert_eq!(truncate(&backward, 0.25), (backward.clone(), false));
        assert!(
            !postprocess(&backward, &ChunkConfig::default())
                .unwrap()
                .truncated
        );
    }

    #[test]
    fn long_straight_chunk_gets_full_speed_and_short_one_less() {
        let config = ChunkConfig::default();
        assert_eq!(desired_speed(&straight(24, 2.0 / 24.0), &config), 0.5);
        // 0.3 m: 0.5 · 0.3 / 2 = 0.075 m/s.
        let short = postprocess(&straight(24, 0.3 / 24.0), &config).unwrap();
        assert!(
            (short.desired_speed - 0.075).abs() < 1e-12,
            "{}",
            short.desired_speed
        );
        // Barely moving: the floor.
        assert_eq!(desired_speed(&straight(24, 1e-4), &config), 0.05);
    }

    #[test]
    fn sharp_turns_reduce_the_speed() {
        let config = ChunkConfig::default();
        // Curvature 2 /m → 0.5 / 2 = 0.25 m/s (the chord approximation is a little above 1/R).
        let v = desired_speed(&arc(24, 0.5, 0.1), &config);
        assert!((v - 0.25).abs() < 0.005, "{v}");
        assert_eq!(desired_speed(&arc(24, 2.0, 0.1), &config), 0.5);
        // A right angle at the 5th waypoint: the floor.
        let mut corner = straight(5, 0.1);
        corner.extend((1..=19).map(|i| [0.5, -0.1 * i as f64]));
        assert_eq!(desired_speed(&corner, &config), 0.05);
        // The same corner after the curvature window does not count.
        let mut late = straight(14, 0.1);
        late.extend((1..=10).map(|i| [1.4, 0.1 * i as f64]));
        assert_eq!(desired_speed(&late, &config), 0.5);
    }

    #[test]
    fn points_inside_a_turning_circle_end_up_on_it() {
        let r = 0.85;
        let points = [
            [0.1, 0.3],
            [0.2, -0.5],
            [0.0, 0.85],
            [2.0, 0.0],
            [0.0, 2.0],
            [-0.3, 0.2],
        ];
        let pushed = push_out_of_turning_circles(&points, r);
        for (before, after) in points.iter().zip(&pushed) {
            let d_left = norm(sub(*after, [0.0, r]));
            let d_right = norm(sub(*after, [0.0, -r]));
            assert!(d_left >= r - 1e-12 && d_right >= r - 1e-12, "{after:?}");
            let was_inside = norm(sub(*before, [0.0, r])) < r || norm(sub(*before, [0.0, -r])) < r;
            if was_inside {
                assert!(
                    (d_left.min(d_right) - r).abs() < 1e-12,
                    "{after:?} is not on the circle"
                );
            } else {
                assert_eq!(before, after);
            }
        }
        // Radially: (0.1, 0.3) moves along the ray from the left centre.
        let offset = sub(pushed[0], [0.0, r]);
        assert!(cross(offset, sub([0.1, 0.3], [0.0, r])).abs() < 1e-12);
        assert_eq!(pushed[2], [r, r]);
    }

    #[test]
    fn smoothing_flattens_a_zig_zag_but_keeps_the_first_points() {
        let config = ChunkConfig::default();
        let zig_zag: Vec<[f64; 2]> = (1..=24)
            .map(|i| [0.1 * i as f64, if i % 2 == 0 { 0.03 } else { -0.03 }])
            .collect();
        let smoothed = smooth(&zig_zag, &config);
        assert_eq!(smoothed.len(), 24);
        let (before, after) = (total_turning(&zig_zag, 8), total_turning(&smoothed, 8));
        assert!(after < 0.25 * before, "turning {before} → {after}");
        for i in 0..2 {
            let moved = norm(sub(smoothed[i], zig_zag[i]));
            assert!(moved < 0.01, "waypoint {i} moved {moved} m");
        }
        // A straight line is a spline already.
        let line = straight(24, 0.1);
        for (a, b) in smooth(&line, &config).iter().zip(&line) {
            assert!(norm(sub(*a, *b)) < 1e-9);
        }
    }

    /// Solves the dense system `a x = b` (row-major, small) by Gaussian elimination.
    fn dense_solve(mut a: Vec<Vec<f64>>, mut b: Vec<Vec<f64>>) -> Vec<Vec<f64>> {
        let n = a.len();
        for col in 0..n {
            let pivot = (col..n)
                .max_by(|&i, &j| a[i][col].abs().total_cmp(&a[j][col].abs()))
                .unwrap();
            a.swap(col, pivot);
            b.swap(col, pivot);
            for row in col + 1..n {
                let f = a[row][col] / a[col][col];
                let (pivot_a, pivot_b) = (a[col].clone(), b[col].clone());
                for (x, p) in a[row].iter_mut().zip(&pivot_a).skip(col) {
                    *x -= f * p;
                }
                for (x, p) in b[row].iter_mut().zip(&pivot_b) {
                    *x -= f * p;
                }
            }
        }
        for col in (0..n).rev() {
            for k in 0..b[col].len() {
                let tail: f64 = (col + 1..n).map(|j| a[col][j] * b[j][k]).sum();
                b[col][k] = (b[col][k] - tail) / a[col][col];
            }
        }
        b
    }

    #[test]
    fn reinsch_matches_the_dense_penalised_least_squares() {
        // g = (W + λ Q R⁻¹ Qᵀ)⁻¹ W y (Green & Silverman eq. 2.18), solved densely.
        let config = ChunkConfig {
            smoothing: 0.02,
            ..ChunkConfig::default()
        };
        let points = [
            [0.1, 0.02],
            [0.25, -0.03],
            [0.3, 0.1],
            [0.5, 0.05],
            [0.55, 0.2],
            [0.8, 0.1],
        ];
        let mut data = vec![[0.0, 0.0]];
        data.extend_from_slice(&points);
        let n = data.len();
        let m = n - 2;
        let h: Vec<f64> = data.windows(2).map(|w| norm(sub(w[1], w[0]))).collect();
        let mut q = vec![vec![0.0; m]; n];
        let mut r = vec![vec![0.0; m]; m];
        for j in 0..m {
            q[j][j] = 1.0 / h[j];
            q[j + 1][j] = -1.0 / h[j] - 1.0 / h[j + 1];
            q[j + 2][j] = 1.0 / h[j + 1];
            r[j][j] = (h[j] + h[j + 1]) / 3.0;
            if j + 1 < m {
                r[j][j + 1] = h[j + 1] / 6.0;
                r[j + 1][j] = h[j + 1] / 6.0;
            }
        }
        let qt: Vec<Vec<f64>> = (0..m).map(|j| (0..n).map(|i| q[i][j]).collect()).collect();
        let r_inv_qt = dense_solve(r, qt);
        let weight = |i: usize| {
            (config.weight_near * config.weight_decay.powi(i as i32)).max(config.weight_far)
        };
        let system: Vec<Vec<f64>> = (0..n)
            .map(|i| {
                (0..n)
                    .map(|k| {
                        let penalty: f64 = (0..m).map(|j| q[i][j] * r_inv_qt[j][k]).sum();
                        config.smoothing * penalty + if i == k { weight(i) } else { 0.0 }
                    })
                    .collect()
            })
            .collect();
        let rhs: Vec<Vec<f64>> = (0..n)
            .map(|i| vec![weight(i) * data[i][0], weight(i) * data[i][1]])
            .collect();
        let expected = dense_solve(system, rhs);
        let smoothed = smooth(&points, &config);
        for (i, p) in smoothed.iter().enumerate() {
            let e = &expected[i + 1];
            assert!(
                norm(sub(*p, [e[0], e[1]])) < 1e-10,
                "waypoint {i}: {p:?} vs {e:?}"
            );
        }
    }

    #[test]
    fn smoothing_survives_coincident_waypoints() {
        let mut points = straight(24, 0.1);
        points[5] = points[4];
        points[6] = points[4];
        let smoothed = smooth(&points, &ChunkConfig::default());
        assert!(
            smoothed
                .iter()
                .all(|p| p[0].is_finite() && p[1].is_finite())
        );
    }

    #[test]
    fn reference_points_are_equally_spaced_and_end_at_the_last_waypoint() {
        let chunk = straight(24, 0.1);
        let reference = reference_points(&chunk, 0.05, 30);
        assert_eq!(reference.len(), 30);
        assert!((reference[0][0] - 0.05).abs() < 1e-12);
        for w in reference.windows(2) {
            assert!((norm(sub(w[1], w[0])) - 0.05).abs() < 1e-12);
        }
        // 75 · 0.05 = 3.75 m > 2.4 m: clamped at the end.
        let clamped = reference_points(&chunk, 0.05, 75);
        assert_eq!(clamped.len(), 75);
        assert_eq!(*clamped.last().unwrap(), chunk[23]);
        assert_eq!(clamped[48], chunk[23]);
        assert!(clamped[46][0] < 2.4);
        // Along a bent polyline the arc length between points is the spacing.
        let bent = [[0.3, 0.0], [0.3, 0.3]];
        let points = reference_points(&bent, 0.2, 3);
        let expected = [[0.2, 0.0], [0.3, 0.1], [0.3, 0.3]];
        for (p, e) in points.iter().zip(&expected) {
            assert!(norm(sub(*p, *e)) < 1e-12, "{p:?} vs {e:?}");
        }
        assert_eq!(reference_points(&[], 0.1, 2), vec![[0.0, 0.0]; 2]);
        assert_eq!(reference_points(&chunk, f64::NAN, 1), vec![[0.0, 0.0]]);
    }
}
