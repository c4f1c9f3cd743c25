//! Closed-loop evaluation on held-out scenes (docs/METHOD.md §6): asynchronous execution — a new
//! chunk whenever inference finishes, with a configured simulated latency so results are
//! deterministic — SR and SPL (geodesic, plus the straight-line variant) in the paper's
//! table layout with 95 % Wilson intervals, the `hard` subset, and every failure listed.

use std::collections::BTreeMap;
use std::fmt::Write as _;

use serde::{Deserialize, Serialize};
use xnavdp_env::embodiment::Embodiment;
use xnavdp_env::oracle::Oracle;
use xnavdp_env::progress::{JobCounter, Progress};
use xnavdp_env::reward::RewardConfig;
use xnavdp_env::rollout::{EpisodeOutcome, run_first_episodes};
use xnavdp_env::vec_env::{EnvConfig, EnvError, VecEnv};
use xnavdp_scenes::split::{self, Split};
use xnavdp_scenes::virtual_camera::VirtualMount;
use xnavdp_scenes::{RobotId, SceneKind};

/// What plans the chunks: the oracle here, the diffusion policy in the policy crate.
pub trait Planner: Send {
    /// A fresh planner for one scene's envs (the evaluator runs scenes in parallel).
    fn fork(&self) -> Box<dyn Planner>;
    /// Whether it looks at depth (the env then renders it).
    fn needs_depth(&self) -> bool;
    /// Whether it reads the privileged cost-to-go patch (the env then computes it).
    fn needs_cost_to_go(&self) -> bool {
        false
    }
    /// One chunk per env, robot frame.
    fn plan(&mut self, env: &VecEnv) -> Result<Vec<Vec<[f64; 2]>>, EnvError>;
}

/// The A* oracle as a planner: the upper reference of every table.
#[derive(Default)]
pub struct OraclePlanner(Oracle);

impl Planner for OraclePlanner {
    fn fork(&self) -> Box<dyn Planner> {
        Box::new(OraclePlanner::default())
    }

    fn needs_depth(&self) -> bool {
        false
    }

    fn plan(&mut self, env: &VecEnv) -> Result<Vec<Vec<[f64; 2]>>, EnvError> {
        Ok((0..env.len()).map(|i| self.0.chunk(env, i)).collect())
    }
}

/// Samples per decision when the evaluator runs a policy: the tables' "best of 8".
pub const EVAL_CANDIDATES: usize = 8;

/// What to evaluate.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EvalConfig {
    pub split: Split,
    pub robots: Vec<RobotId>,
    pub episodes_per_scene: usize,
    /// Only the first N scenes of each kind (all when `None`).
    pub scenes: Option<usize>,
    /// Simulated inference latency (s): how long each chunk runs before the next replaces
    /// it. A whole number of every robot's control steps (0.1 and 0.04 s).
    pub latency_s: f64,
    pub seed: u64,
    /// Robots simulated from a user's embodiment file instead of their shipped definition
    /// (`eval --embodiment FILE`), at most one per robot. Written into reports and
    /// journals (so a resume with other files is refused), never read back from them:
    /// a definition comes only from a file [`Embodiment::load`] checks.
    #[serde(skip_serializing_if = "Vec::is_empty", skip_deserializing)]
    pub embodiments: Vec<Embodiment>,
    /// Per robot, the camera its policy sees through where it is not its definition's
    /// `camera.virtual_forward_m` (`eval --virtual-camera ROBOT=M|off`; docs/METHOD.md,
    /// "Virtual camera"). Written like `embodiments`, never read back.
    #[serde(skip_serializing_if = "Vec::is_empty", skip_deserializing)]
    pub virtual_camera: Vec<VirtualMount>,
}

impl Default for EvalConfig {
    fn default() -> Self {
        EvalConfig {
            split: Split::Test,
            robots: RobotId::ALL.to_vec(),
            episodes_per_scene: 2,
            scenes: None,
            latency_s: 0.4,
            seed: 0,
            embodiments: Vec::new(),
            virtual_camera: Vec::new(),
        }
    }
}

impl EvalConfig {
    /// The definition `robot` is simulated with: the user's file, or the shipped one, seen
    /// through the camera `virtual_camera` names for it.
    pub fn embodiment(&self, robot: RobotId) -> Embodiment {
        self.embodiments
            .iter()
            .find(|e| e.id == robot)
            .cloned()
            .unwrap_or_else(|| Embodiment::builtin(robot))
            .seen_through(&self.virtual_camera)
    }

    /// Refuses two definitions of one robot, and a definition or a camera of a robot not
    /// evaluated.
    fn check_embodiments(&self) -> Result<(), EnvError> {
        if let Some(m) = self
            .virtual_camera
            .iter()
            .find(|m| !self.robots.contains(&m.robot))
        {
            return Err(EnvError::Config(format!(
                "a virtual camera for {}, which is not among the robots evaluated",
                m.robot.as_str()
            )));
        }
        for (i, e) in self.embodiments.iter().enumerate() {
            if self.embodiments[..i].iter().any(|o| o.id == e.id) {
                return Err(EnvError::Config(format!(
                    "two embodiment definitions of {}",
                    e.id.as_str()
                )));
            }
            if !self.robots.contains(&e.id) {
                return Err(EnvError::Config(format!(
                    "an embodiment definition of {}, which is not among the robots evaluated",
                    e.id.as_str()
                )));
            }
        }
        Ok(())
    }
}

/// SR and SPL of a set of episodes.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Rates {
    pub episodes: usize,
    pub successes: usize,
    /// Success rate in [0, 1] and its 95 % Wilson interval.
    pub sr: f64,
    pub sr_ci95: [f64; 2],
    /// SPL with the geodesic shortest path, and with the straight-line distance.
    pub spl: f64,
    pub spl_straight: f64,
}

impl Rates {
    fn of<'a>(outcomes: impl Iterator<Item = &'a EpisodeOutcome>) -> Rates {
        let (mut n, mut s, mut spl, mut spl_straight) = (0usize, 0usize, 0.0, 0.0);
        for o in outcomes {
            n += 1;
            s += usize::from(o.success);
            spl += o.spl;
            spl_straight += o.spl_straight;
        }
        let m = n.max(1) as f64;
        Rates {
            episodes: n,
            successes: s,
            sr: s as f64 / m,
            sr_ci95: wilson(s, n),
            spl: spl / m,
            spl_straight: spl_straight / m,
        }
    }
}

/// The 95 % Wilson score interval of `k` successes in `n` trials.
pub fn wilson(k: usize, n: usize) -> [f64; 2] {
    if n == 0 {
        return [0.0, 1.0];
    }
    let z = 1.959_963_984_540_054;
    let (n, p) = (n as f64, k as f64 / n as f64);
    let d = 1.0 + z * z / n;
    let centre = (p + z * z / (2.0 * n)) / d;
    let half = z * (p * (1.0 - p) / n + z * z / (4.0 * n * n)).sqrt() / d;
    [(centre - half).max(0.0), (centre + half).min(1.0)]
}

/// One failed episode, for the list under the table.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Failure {
    pub scene: String,
    pub robot: RobotId,
    pub episode: usize,
    /// The termination (`time_out`, `immobile`, `fallen`).
    pub cause: String,
    pub start: [f64; 2],
    pub goal: [f64; 2],
    pub hard: bool,
    /// Metres the robot travelled (an immobile end after 0.3 m and after 8 m are different
    /// failures) and the collisions it had.
    pub path_m: f64,
    pub collisions: usize,
    /// The closest the robot came to the goal (m, at a decision): under the arrival radius
    /// (0.5 m) it got there but did not stop.
    pub closest_m: f64,
}

/// The evaluation, laid out like the paper's tables.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EvalReport {
    pub config: EvalConfig,
    pub overall: Rates,
    /// `wheeled` / `quadruped` / `humanoid` → `commercial` / `home` / `all`.
    pub robots: BTreeMap<String, BTreeMap<String, Rates>>,
    /// Episodes tagged `hard` (blocked straight line, detour or dead end).
    pub hard: Rates,
    pub failures: Vec<Failure>,
}

/// The paper's name of each embodiment's column group.
pub fn kind_name(robot: RobotId) -> &'static str {
    match robot {
        RobotId::Dingo => "wheeled",
        RobotId::Go2 => "quadruped",
        RobotId::G1 => "humanoid",
    }
}

/// The first `n` scenes of each kind of `split` (all without `n`), home before commercial.
pub fn first_scenes(split: Split, n: Option<usize>) -> Vec<split::SceneEntry> {
    let mut scenes = Vec::new();
    for kind in [SceneKind::Home, SceneKind::Commercial] {
        let of_kind = split::entries(split).into_iter().filter(|e| e.kind == kind);
        scenes.extend(of_kind.take(n.unwrap_or(usize::MAX)));
    }
    scenes
}

/// Runs `planner` on every (robot, scene) of `scenes` (the config's split and scene count
/// unused: [`first_scenes`] gives them), scenes in parallel, and sums the table.
pub fn evaluate_on(
    planner: &dyn Planner,
    scenes: &[split::SceneEntry],
    config: &EvalConfig,
    progress: Progress<'_>,
) -> Result<EvalReport, EnvError> {
    let episodes = run_episodes(planner, scenes, config, progress)?;
    Ok(report(scenes, config, &episodes))
}

/// One robot's episodes in one scene (`scene` indexes the scenes evaluated).
pub struct SceneEpisodes {
    pub scene: usize,
    pub robot: RobotId,
    pub outcomes: Vec<EpisodeOutcome>,
}

/// Every episode of an evaluation, in a fixed order (scene, then robot), before they are
/// summed into an [`EvalReport`] by [`report`].
pub fn run_episodes(
    planner: &dyn Planner,
    scenes: &[split::SceneEntry],
    config: &EvalConfig,
    progress: Progress<'_>,
) -> Result<Vec<SceneEpisodes>, EnvError> {
    run_remaining(planner, scenes, config, Vec::new(), &|_| Ok(()), progress)
}

/// [`run_episodes`] without running again the jobs of `done` (a stopped evaluation's,
/// from its [`crate::journal::Journal`]), calling `finished` with every job that ends,
/// from whichever thread ran it: the same episodes, in the same order, as one run, since
/// a job's episodes depend only on the config and the job.
pub fn run_remaining<E: From<EnvError> + Send>(
    planner: &dyn Planner,
    scenes: &[split::SceneEntry],
    config: &EvalConfig,
    done: Vec<SceneEpisodes>,
    finished: &(dyn Fn(&SceneEpisodes) -> Result<(), E> + Sync),
    progress: Progress<'_>,
) -> Result<Vec<SceneEpisodes>, E> {
    use rayon::prelude::*;
    if config.episodes_per_scene == 0 || config.robots.is_empty() || scenes.is_empty() {
        return Err(EnvError::Config(
            "evaluation needs at least one episode, robot and scene".into(),
        )
        .into());
    }
    config.check_embodiments()?;
    let order =
        |scene: usize, robot: RobotId| (scene, config.robots.iter().position(|&r| r == robot));
    let all: Vec<(usize, RobotId)> = (0..scenes.len())
        .flat_map(|k| config.robots.iter().map(move |&r| (k, r)))
        .collect();
    let jobs: Vec<(usize, RobotId)> = all
        .iter()
        .copied()
        .filter(|&(k, r)| !done.iter().any(|d| (d.scene, d.robot) == (k, r)))
        .collect();
    let forks: Vec<Box<dyn Planner>> = jobs.iter().map(|_| planner.fork()).collect();
    let counter = JobCounter::new(all.len(), progress).after(all.len() - jobs.len());
    let ran: Vec<SceneEpisodes> = jobs
        .into_par_iter()
        .zip(forks)
        .map(|((k, robot), mut planner)| -> Result<SceneEpisodes, E> {
            let env_config = EnvConfig {
                envs: config.episodes_per_scene,
                render_depth: planner.needs_depth(),
                cost_to_go_patch: planner.needs_cost_to_go(),
                seed: config.seed.wrapping_mul(7919).wrapping_add(k as u64),
                ..EnvConfig::default()
            };
            let mut env = VecEnv::new(
                scenes[k].generate(),
                env_config,
                &[config.embodiment(robot)],
            )?;
            let outcomes = run_first_episodes(&mut env, config.latency_s, |env| planner.plan(env))?;
            let job = SceneEpisodes {
                scene: k,
                robot,
                outcomes,
            };
            finished(&job)?;
            counter.finished_one();
            Ok(job)
        })
        .collect::<Result<_, E>>()?;
    let mut episodes: Vec<SceneEpisodes> = done
        .into_iter()
        .filter(|d| all.contains(&(d.scene, d.robot)))
        .chain(ran)
        .collect();
    episodes.sort_by_key(|e| order(e.scene, e.robot));
    Ok(episodes)
}

/// The paper's table of `episodes` run on `scenes`.
pub fn report(
    scenes: &[split::SceneEntry],
    config: &EvalConfig,
    episodes: &[SceneEpisodes],
) -> EvalReport {
    let results: Vec<(usize, RobotId, &[EpisodeOutcome])> = episodes
        .iter()
        .map(|e| (e.scene, e.robot, e.outcomes.as_slice()))
        .collect();

    let all = || results.iter().flat_map(|(_, _, o)| o.iter());
    let mut robots = BTreeMap::new();
    for &robot in &config.robots {
        let mut cells = BTreeMap::new();
        for (name, kind) in [
            ("commercial", Some(SceneKind::Commercial)),
            ("home", Some(SceneKind::Home)),
            ("all", None),
        ] {
            let of = results
                .iter()
                .filter(|(k, r, _)| *r == robot && kind.is_none_or(|kind| scenes[*k].kind == kind))
                .flat_map(|(_, _, o)| o.iter());
            cells.insert(name.to_string(), Rates::of(of));
        }
        robots.insert(kind_name(robot).to_string(), cells);
    }
    let mut failures = Vec::new();
    for (k, robot, outcomes) in &results {
        for (i, o) in outcomes.iter().enumerate().filter(|(_, o)| !o.success) {
            failures.push(Failure {
                scene: scenes[*k].id.clone(),
                robot: *robot,
                episode: i,
                cause: o
                    .termination
                    .map_or("none".into(), |t| format!("{t:?}").to_lowercase()),
                start: o.episode.start,
                goal: o.episode.goal,
                hard: o.episode.hard,
                path_m: o.path_length,
                collisions: o.collisions,
                closest_m: o.closest_m,
            });
        }
    }
    EvalReport {
        config: config.clone(),
        overall: Rates::of(all()),
        robots,
        hard: Rates::of(all().filter(|o| o.episode.hard)),
        failures,
    }
}

impl EvalReport {
    /// The paper's table (percentages): Overall, then Wheeled / Quadruped / Humanoid ×
    /// Commercial / Home, SR and SPL each; then the hard subset and the failures.
    pub fn markdown(&self, method: &str) -> String {
        let pct = |x: f64| format!("{:.2}", 100.0 * x);
        let mut head = String::from("| Method | Overall SR | Overall SPL |");
        let mut rule = String::from("|---|---|---|");
        let mut row = format!(
            "| {method} | {} | {} |",
            pct(self.overall.sr),
            pct(self.overall.spl)
        );
        for robot in &self.config.robots {
            let name = kind_name(*robot);
            for place in ["commercial", "home"] {
                let title = |s: &str| {
                    let mut c = s.chars();
                    c.next()
                        .map_or(String::new(), |f| f.to_uppercase().chain(c).collect())
                };
                let _ = write!(head, " {} {} SR | SPL |", title(name), title(place));
                rule.push_str("---|---|");
                let r = &self.robots[name][place];
                let _ = write!(row, " {} | {} |", pct(r.sr), pct(r.spl));
            }
        }
        let mut s = format!("{head}\n{rule}\n{row}\n\n");
        let ci = self.overall.sr_ci95;
        let _ = writeln!(
            s,
            "Overall: {} of {} episodes, SR {}% (95% Wilson {}–{}%), SPL {}%, straight-line SPL {}%.",
            self.overall.successes,
            self.overall.episodes,
            pct(self.overall.sr),
            pct(ci[0]),
            pct(ci[1]),
            pct(self.overall.spl),
            pct(self.overall.spl_straight)
        );
        let _ = writeln!(
            s,
            "Hard subset: {} of {} episodes, SR {}%, SPL {}%.\n",
            self.hard.successes,
            self.hard.episodes,
            pct(self.hard.sr),
            pct(self.hard.spl)
        );
        if !self.failures.is_empty() {
            let radius = RewardConfig::default().arrival_radius;
            let near = self
                .failures
                .iter()
                .filter(|f| f.closest_m < radius)
                .count();
            let _ = writeln!(
                s,
                "{near} of {} failed episodes came within {radius} m of the goal and did not \
                 stop there.\n",
                self.failures.len()
            );
            s.push_str("| Failed episode | Robot | Cause | Start | Goal | Hard | Path (m) | Collisions | Closest (m) |\n|---|---|---|---|---|---|---|---|---|\n");
            for f in &self.failures {
                let _ = writeln!(
                    s,
                    "| {} #{} | {} | {} | ({:.2}, {:.2}) | ({:.2}, {:.2}) | {} | {:.1} | {} | {:.2} |",
                    f.scene,
                    f.episode,
                    f.robot,
                    f.cause,
                    f.start[0],
                    f.start[1],
                    f.goal[0],
                    f.goal[1],
                    f.hard,
                    f.path_m,
                    f.collisions,
                    f.closest_m
                );
            }
        }
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wilson_intervals_match_known_values() {
        let [lo, hi] = wilson(8, 10);
        assert!(
            (lo - 0.4902).abs() < 1e-3 && (hi - 0.9433).abs() < 1e-3,
            "{lo} {hi}"
        );
        assert_eq!(wilson(0, 0), [0.0, 1.0]);
        let [lo, hi] = wilson(10, 10);
        assert!(
            (hi - 1.0).abs() < 1e-12 && (lo - 0.7225).abs() < 1e-3,
            "{lo} {hi}"
        );
    }

    fn oracle_table(config: &EvalConfig) -> Result<EvalReport, EnvError> {
        let scenes = first_scenes(config.split, config.scenes);
        evaluate_on(&OraclePlanner::default(), &scenes, config, &|_, _| ())
    }

    #[test]
    fn the_oracle_table_is_deterministic_and_well_formed() {
        let config = EvalConfig {
            scenes: Some(1),
            episodes_per_scene: 2,
            seed: 5,
            ..EvalConfig::default()
        };
        let a = oracle_table(&config).unwrap();
        let b = oracle_table(&config).unwrap();
        assert_eq!(a, b, "same seed, same table");
        assert_eq!(a.overall.episodes, 2 * 2 * 3);
        assert!(a.overall.sr >= 0.75, "{}", a.markdown("oracle"));
        for robot in ["wheeled", "quadruped", "humanoid"] {
            for place in ["commercial", "home"] {
                let r = &a.robots[robot][place];
                assert_eq!(r.episodes, 2);
                assert!((0.0..=1.0).contains(&r.sr) && r.spl <= r.sr + 1e-12);
                assert!(r.sr_ci95[0] <= r.sr && r.sr <= r.sr_ci95[1]);
            }
        }
        assert_eq!(a.failures.len(), a.overall.episodes - a.overall.successes);
        let md = a.markdown("oracle");
        assert!(md.contains("| Method | Overall SR | Overall SPL | Wheeled Commercial SR |"));
        let json: serde_json::Value = serde_json::to_value(&a).unwrap();
        assert!(json["overall"]["sr"].as_f64().unwrap() <= 1.0);
    }

    #[test]
    fn a_robot_runs_as_its_users_file_defines_it() {
        let config = EvalConfig {
            scenes: Some(1),
            episodes_per_scene: 1,
            robots: vec![RobotId::Dingo],
            seed: 5,
            ..EvalConfig::default()
        };
        let with = |e: Embodiment| EvalConfig {
            embodiments: vec![e],
            ..config.clone()
        };
        let shipped = oracle_table(&config).unwrap();
        let dingo = Embodiment::builtin(RobotId::Dingo);
        let same = oracle_table(&with(dingo.clone())).unwrap();
        assert_eq!(same.failures, shipped.failures);
        assert_eq!(same.overall, shipped.overall);
        // A Dingo that can barely turn drives another episode than the shipped one.
        let mut stiff = dingo.clone();
        stiff.locomotion.max_yaw_rate = 0.02;
        let other = oracle_table(&with(stiff)).unwrap();
        assert_ne!(
            (other.overall.spl, other.overall.successes),
            (shipped.overall.spl, shipped.overall.successes)
        );
        let twice = EvalConfig {
            embodiments: vec![dingo.clone(), dingo.clone()],
            ..config.clone()
        };
        let e = oracle_table(&twice).unwrap_err().to_string();
        assert!(e.contains("two embodiment definitions of dingo"), "{e}");
        let go2 = with(Embodiment::builtin(RobotId::Go2));
        let e = oracle_table(&go2).unwrap_err().to_string();
        assert!(e.contains("go2, which is not among the robots"), "{e}");
    }

    #[test]
    fn a_latency_that_is_not_whole_control_steps_is_refused() {
        let config = EvalConfig {
            scenes: Some(1),
            episodes_per_scene: 1,
            robots: vec![RobotId::Dingo],
            latency_s: 0.25,
            ..EvalConfig::default()
        };
        let e = oracle_table(&config).unwrap_err().to_string();
        assert!(e.contains("control steps"), "{e}");
    }
}
