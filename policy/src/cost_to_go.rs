//! The privileged critic input (docs/METHOD.md §3, "Privileged input"): the oracle's
//! cost-to-go on a grid around the robot, a training-only option the deployed policy never
//! reads. The env fills the patch ([`point`] says where each cell lies), the replay carries
//! it, and a critic that reads it looks up every waypoint of a chunk in it ([`lookup`]).

use candle_core::Tensor;

use crate::config::PolicyError;
use crate::diffusion::network_to_waypoints;

/// Cells per side of the square patch.
pub const SIDE: usize = 17;
/// Cells of one patch, row-major (`i * SIDE + j`).
pub const CELLS: usize = SIDE * SIDE;
/// Spacing between cell centres (m): the patch spans ±2.4 m, beyond the 1.5–1.8 m a
/// chunk reaches.
pub const SPACING_M: f64 = 0.3;
/// Cell values are the cost-to-go relative to the robot's own, in metres of free path,
/// clipped to ±LIMIT_M; an obstacle or a cell off the map reads +LIMIT_M.
pub const LIMIT_M: f32 = 3.0;

/// Where cell `(i, j)` lies in the robot frame (x forward, y left, metres): row `i` along
/// x, column `j` along y, the robot at the centre cell.
pub fn point(i: usize, j: usize) -> [f64; 2] {
    let centre = (SIDE / 2) as f64;
    [
        (i as f64 - centre) * SPACING_M,
        (j as f64 - centre) * SPACING_M,
    ]
}

/// The patch bilinearly interpolated at a robot-frame point, clamped to the patch's edge.
///
/// # Panics
///
/// If `patch` does not hold [`CELLS`] values.
pub fn lookup(patch: &[f32], p: [f64; 2]) -> f32 {
    assert_eq!(patch.len(), CELLS, "a cost-to-go patch has {CELLS} cells");
    let centre = (SIDE / 2) as f64;
    let last = (SIDE - 1) as f64;
    let u = (p[0] / SPACING_M + centre).clamp(0.0, last);
    let v = (p[1] / SPACING_M + centre).clamp(0.0, last);
    let (i0, j0) = (u.floor() as usize, v.floor() as usize);
    let (i1, j1) = ((i0 + 1).min(SIDE - 1), (j0 + 1).min(SIDE - 1));
    let (fu, fv) = ((u - i0 as f64) as f32, (v - j0 as f64) as f32);
    let at = |i: usize, j: usize| patch[i * SIDE + j];
    let top = at(i0, j0) * (1.0 - fv) + at(i0, j1) * fv;
    let bottom = at(i1, j0) * (1.0 - fv) + at(i1, j1) * fv;
    top * (1.0 - fu) + bottom * fu
}

/// A privileged score of a robot-frame chunk (metres): the progress its end makes (minus
/// the patch's value there) less its worst climb above the robot's own value along the
/// way, so a chunk through an obstacle (+[`LIMIT_M`]) or up a detour scores below one that
/// runs downhill toward the goal. Training only (docs/METHOD.md §4, "Privileged score").
pub fn chunk_score(patch: &[f32], chunk: &[[f64; 2]]) -> f32 {
    let (mut climb, mut end) = (0f32, 0f32);
    for &p in chunk {
        end = lookup(patch, p);
        climb = climb.max(end);
    }
    -end - climb
}

/// [`chunk_score`] of every row of `chunks` ([rows, H, 2] in network units, `scale` per
/// metre), row r read in row r / `per_patch` of `patches` ([states, CELLS]).
pub fn chunk_scores(
    patches: &Tensor,
    chunks: &Tensor,
    scale: f64,
    per_patch: usize,
) -> Result<Vec<f32>, PolicyError> {
    let patches = patches.to_vec2::<f32>()?;
    let waypoints = network_to_waypoints(chunks, scale)?.to_vec3::<f32>()?;
    waypoints
        .iter()
        .enumerate()
        .map(|(r, chunk)| {
            let patch = patches.get(r / per_patch.max(1)).ok_or_else(|| {
                PolicyError::InvalidRequest(format!("no cost-to-go patch for chunk {r}"))
            })?;
            let chunk: Vec<[f64; 2]> = chunk
                .iter()
                .map(|p| [f64::from(p[0]), f64::from(p[1])])
                .collect();
            Ok(chunk_score(patch, &chunk))
        })
        .collect()
}

/// The patch of one robot pose from the cost-to-go `cost(world point)` (infinite where the
/// goal cannot be reached), `metres_per_unit` converting the field's units to metres.
/// `position` and `yaw` place the robot frame in the world.
pub fn patch(
    position: [f64; 2],
    yaw: f64,
    metres_per_unit: f64,
    cost: impl Fn([f64; 2]) -> f64,
) -> Vec<f32> {
    let (s, c) = yaw.sin_cos();
    let raw: Vec<f64> = (0..CELLS)
        .map(|k| {
            let q = point(k / SIDE, k % SIDE);
            cost([
                position[0] + c * q[0] - s * q[1],
                position[1] + s * q[0] + c * q[1],
            ])
        })
        .collect();
    // The robot's own value; pressed into a wall it may read infinite, then the best cell
    // around it stands in.
    let own = raw[CELLS / 2];
    let reference = if own.is_finite() {
        own
    } else {
        raw.iter()
            .copied()
            .filter(|v| v.is_finite())
            .fold(f64::INFINITY, f64::min)
    };
    if !reference.is_finite() {
        return vec![0.0; CELLS];
    }
    let limit = f64::from(LIMIT_M);
    raw.iter()
        .map(|&v| {
            if v.is_finite() {
                ((v - reference) * metres_per_unit).clamp(-limit, limit) as f32
            } else {
                LIMIT_M
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_lookup_is_exact_at_cells_linear_between_and_clamped_outside() {
        let patch: Vec<f32> = (0..CELLS)
            .map(|k| {
                let p = point(k / SIDE, k % SIDE);
                (2.0 * p[0] - p[1]) as f32
            })
            .collect();
        assert_eq!(lookup(&patch, [0.0, 0.0]), 0.0);
        assert!((lookup(&patch, point(12, 3)) - (2.0 * 1.2 + 1.5) as f32).abs() < 1e-5);
        // A plane is reproduced exactly by bilinear interpolation.
        let v = lookup(&patch, [0.47, -1.13]);
        assert!((v - (2.0 * 0.47 + 1.13) as f32).abs() < 1e-5, "{v}");
        // Beyond the edge: the edge's value.
        assert!((lookup(&patch, [9.0, 0.0]) - lookup(&patch, [2.4, 0.0])).abs() < 1e-6);
    }

    #[test]
    fn the_chunk_score_prefers_progress_toward_the_goal_and_free_space() {
        // The goal lies ahead (+x): the cost-to-go falls 1 m per metre forward; a wall
        // fills the cells 0.9 m and more to the left (+y) from x = 0.6 m on.
        let patch: Vec<f32> = (0..CELLS)
            .map(|k| {
                let p = point(k / SIDE, k % SIDE);
                if p[1] >= 0.9 && p[0] >= 0.6 {
                    LIMIT_M
                } else {
                    (-p[0]) as f32
                }
            })
            .collect();
        let line = |dx: f64, dy: f64| -> Vec<[f64; 2]> {
            (1..=8)
                .map(|k| [dx * k as f64 / 8.0, dy * k as f64 / 8.0])
                .collect()
        };
        let ahead = chunk_score(&patch, &line(1.5, -0.3));
        let shorter = chunk_score(&patch, &line(0.7, 0.0));
        let away = chunk_score(&patch, &line(-1.0, 0.0));
        let into_wall = chunk_score(&patch, &line(1.5, 1.5));
        assert!((ahead - 1.5).abs() < 1e-5, "{ahead}");
        assert!(
            ahead > shorter && shorter > away,
            "{ahead} {shorter} {away}"
        );
        // Turning toward the goal beats turning away from it.
        assert!(chunk_score(&patch, &line(0.3, -1.0)) > chunk_score(&patch, &line(-0.3, -1.0)));
        // Through the wall: below standing still (0) and below going backwards.
        assert!(into_wall < away && into_wall < -LIMIT_M, "{into_wall}");
        // Backing out: the end's value counts once as lost progress, once as climb.
        assert!((away + 2.0).abs() < 1e-5, "{away}");
    }

    #[test]
    fn the_patch_is_relative_to_the_robot_in_metres_rotated_and_clipped() {
        // A field falling along world +y by 40 units per metre (0.05 m cells: 2 m of path
        // per metre), a wall at world y < -1.
        let field = |p: [f64; 2]| {
            if p[1] < -1.0 {
                f64::INFINITY
            } else {
                100.0 - 40.0 * p[1]
            }
        };
        // Facing +y: forward (+x of the robot) is downhill.
        let patch = patch([3.0, 0.0], std::f64::consts::FRAC_PI_2, 0.05, field);
        assert_eq!(patch[CELLS / 2], 0.0);
        let ahead = patch[(SIDE / 2 + 2) * SIDE + SIDE / 2];
        assert!((ahead + 1.2).abs() < 1e-5, "{ahead}");
        // Robot +y (left) is world -x: flat.
        assert!(patch[(SIDE / 2) * SIDE + SIDE / 2 + 3].abs() < 1e-5);
        // Far ahead is clipped; behind beyond the wall reads the limit.
        assert_eq!(patch[(SIDE - 1) * SIDE + SIDE / 2], -LIMIT_M);
        assert_eq!(patch[SIDE / 2], LIMIT_M);
        // Unreachable everywhere: all zeros, nothing infinite.
        assert!(patch_of_nothing().iter().all(|&v| v == 0.0));
    }

    fn patch_of_nothing() -> Vec<f32> {
        patch([0.0, 0.0], 0.0, 0.05, |_| f64::INFINITY)
    }

    #[test]
    fn a_robot_in_a_wall_is_measured_from_the_best_cell_around_it() {
        let field = |p: [f64; 2]| {
            if p[0].abs() < 0.2 && p[1].abs() < 0.2 {
                f64::INFINITY
            } else {
                40.0 + 10.0 * p[0]
            }
        };
        let patch = patch([0.0, 0.0], 0.0, 0.1, field);
        assert!(patch.iter().all(|v| v.is_finite()));
        assert!(patch.iter().copied().fold(f32::INFINITY, f32::min) == 0.0);
    }
}
