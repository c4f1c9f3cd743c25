//! Running every env of a [`VecEnv`] through its first episode with any planner: the loop
//! shared by the oracle's report and the closed-loop evaluator.

use serde::{Deserialize, Serialize};
use xnavdp_scenes::episode::Episode;

use crate::frame::Frame;
use crate::reward::{RewardTerms, Termination};
use crate::vec_env::{EnvError, VecEnv};

/// One finished episode.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct EpisodeOutcome {
    pub success: bool,
    /// Success weighted by the geodesic shortest path (Anderson et al. 2018).
    pub spl: f64,
    /// The straight-line variant of the reference code.
    pub spl_straight: f64,
    /// Undiscounted sum of macro rewards.
    pub ret: f64,
    pub terms: RewardTerms,
    pub progress: f64,
    pub collisions: usize,
    pub termination: Option<Termination>,
    pub path_length: f64,
    /// The closest the robot came to the goal (planar, m) after any decision interval, the
    /// last included: a failure that came within the arrival radius reached the goal but
    /// did not stop there.
    pub closest_m: f64,
    pub episode: Episode,
    /// What the robot did, for pictures (`eval --trace`).
    #[serde(skip)]
    pub trace: EpisodeTrace,
}

/// An episode as driven, in world metres.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct EpisodeTrace {
    /// The robot's position at every decision, then where it ended.
    pub path: Vec<[f64; 2]>,
    /// Every committed chunk, post-processed, from the pose it was planned at; the robot
    /// drove only its first part (one decision interval) before the next replaced it.
    pub chunks: Vec<Vec<[f64; 2]>>,
    /// Where the robot was after each decision interval with a penalised impact.
    pub collisions: Vec<[f64; 2]>,
}

/// Steps all envs, `seconds` of each new plan at a time, until each has ended one episode;
/// `plan` returns one chunk per env. Envs that finished keep running (they share the
/// world) but their later episodes are not recorded.
pub fn run_first_episodes(
    env: &mut VecEnv,
    seconds: f64,
    mut plan: impl FnMut(&VecEnv) -> Result<Vec<Vec<[f64; 2]>>, EnvError>,
) -> Result<Vec<EpisodeOutcome>, EnvError> {
    let n = env.len();
    let mut acc: Vec<(f64, RewardTerms, f64, usize)> =
        vec![(0.0, RewardTerms::default(), 0.0, 0); n];
    let mut closest = vec![f64::INFINITY; n];
    let mut traces = vec![EpisodeTrace::default(); n];
    let mut out: Vec<Option<EpisodeOutcome>> = vec![None; n];
    while out.iter().any(Option::is_none) {
        let chunks = plan(env)?;
        let before: Vec<([f64; 2], f64)> = (0..n).map(|i| env.pose(i)).collect();
        for (i, r) in env.step_for(&chunks, seconds)?.into_iter().enumerate() {
            if out[i].is_some() {
                continue;
            }
            let (p0, yaw0) = before[i];
            let trace = &mut traces[i];
            trace.path.push(p0);
            let frame = Frame::new(p0, yaw0);
            trace
                .chunks
                .push(r.chunk.iter().map(|&w| frame.to_world(w)).collect());
            // After a terminal step the env has reset: its pose is the next episode's, and
            // where this one ended comes with the result.
            let p = match r.end_pose {
                Some((end, _)) => {
                    trace.path.push(end);
                    end
                }
                None => env.pose(i).0,
            };
            let g = r.episode.goal;
            closest[i] = closest[i].min((p[0] - g[0]).hypot(p[1] - g[1]));
            if r.collisions > 0 {
                trace.collisions.push(p);
            }
            let a = &mut acc[i];
            a.0 += r.reward;
            a.1 += r.terms;
            a.2 += r.progress;
            a.3 += r.collisions;
            if r.terminal {
                let (d, e) = (r.episode.geodesic_m, r.episode.euclidean_m);
                let weighted = |shortest: f64| {
                    if r.success {
                        shortest / r.path_length.max(shortest)
                    } else {
                        0.0
                    }
                };
                out[i] = Some(EpisodeOutcome {
                    success: r.success,
                    spl: weighted(d),
                    spl_straight: weighted(e),
                    ret: a.0,
                    terms: a.1,
                    progress: a.2,
                    collisions: a.3,
                    termination: r.termination,
                    path_length: r.path_length,
                    closest_m: closest[i],
                    episode: r.episode,
                    trace: std::mem::take(&mut traces[i]),
                });
            }
        }
    }
    Ok(out.into_iter().flatten().collect())
}
