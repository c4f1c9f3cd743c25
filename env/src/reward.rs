//! Rewards and terminations of one environment (docs/METHOD.md §5, paper appendix "Reward and
//! Termination Design"): a [`RewardTracker`] fed after every control step yields the weighted
//! per-step terms and any termination; [`progress_phi`] is the end-of-macro-step progress
//! signal (eq. app_progress_reward) and [`macro_reward`] the replay reward (docs/METHOD.md §2).

use std::collections::VecDeque;
use std::f64::consts::PI;
use std::ops::AddAssign;

use serde::{Deserialize, Serialize};

/// Slack on accumulated step times, far below any control step: 40 steps of 0.1 s are the
/// full 4 s despite float rounding.
const TIME_EPS: f64 = 1e-6;
/// η of eq. app_progress_reward: the progress per macro step below which φ penalises.
const PROGRESS_ETA: f64 = 4.0;
/// Bound on |φ| (eq. app_progress_reward).
const PROGRESS_CLIP: f64 = 15.0;
/// Slope of the insufficient-progress penalty (eq. app_progress_reward).
const PROGRESS_SLOPE: f64 = 1.5;
/// Bound on |r_macro| (docs/METHOD.md §2).
const MACRO_REWARD_CLIP: f64 = 100.0;

/// Weights, thresholds and durations of the rewards and terminations; `Default` is the
/// paper's preset.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct RewardConfig {
    /// Living regulariser weight (raw 1 every step).
    pub living_weight: f64,
    /// Goal arrival weight.
    pub arrival_weight: f64,
    /// Planar goal distance below which the arrival latch starts (m).
    pub arrival_radius: f64,
    /// Root speed below which the arrival latch starts (m/s).
    pub arrival_speed: f64,
    /// Offset `o` of the arrival shaping 1 + 1/(d + o) − g·speed (m).
    pub arrival_distance_offset: f64,
    /// Speed gain `g` of the arrival shaping (s/m).
    pub arrival_speed_gain: f64,
    /// Time the arrival latch must hold before arrival is declared (s).
    pub arrival_hold: f64,
    /// Collision weight.
    pub collision_weight: f64,
    /// Contact force above which a step is an impact (N).
    pub collision_force: f64,
    /// Rise of the contact force over the previous step above which a step is an impact (N).
    pub collision_rise: f64,
    /// Impacts within this distance of the previous impact are repeats (m).
    pub collision_repeat_radius: f64,
    /// Discount of the collision penalty per repeat.
    pub collision_discount: f64,
    /// Immobility weight (raw −1).
    pub immobility_weight: f64,
    /// The robot is immobile while every position in the window is closer than this to the
    /// current one (m).
    pub immobility_radius: f64,
    /// Window over which staying put is penalised (s).
    pub immobility_window: f64,
    /// Window over which staying put ends the episode (s).
    pub immobility_timeout: f64,
    /// Humanoid stability weight (raw 1 while the fall is latched).
    pub stability_weight: f64,
    /// Root height below which a humanoid's fall latches (m).
    pub fall_height: f64,
    /// Time after the fall latch at which the episode ends (s).
    pub fall_timeout: f64,
    /// Episode time limit (s).
    pub episode_limit: f64,
    /// Weight of the progress signal φ: r_prog = weight · φ.
    pub progress_weight: f64,
}

impl Default for RewardConfig {
    fn default() -> Self {
        Self {
            living_weight: -0.025,
            arrival_weight: 2.0,
            arrival_radius: 0.5,
            arrival_speed: 0.25,
            arrival_distance_offset: 0.5,
            arrival_speed_gain: 5.0,
            arrival_hold: 4.0,
            collision_weight: 2.0,
            collision_force: 6.5,
            collision_rise: 2.0,
            collision_repeat_radius: 1.0,
            collision_discount: 0.9,
            immobility_weight: 0.2,
            immobility_radius: 0.2,
            immobility_window: 6.0,
            immobility_timeout: 12.0,
            stability_weight: -0.4,
            fall_height: 0.4,
            fall_timeout: 4.0,
            episode_limit: 122.0,
            progress_weight: 0.075,
        }
    }
}

/// What the environment measured after one control step.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StepInput {
    /// Length of the control step (s), > 0.
    pub dt: f64,
    /// Planar root position in the world (m).
    pub position: [f64; 2],
    /// Planar root linear speed (m/s).
    pub speed: f64,
    /// Planar distance from the root to the goal (m).
    pub goal_distance: f64,
    /// Magnitude of the total contact force on the robot this step (N).
    pub contact_force: f64,
    /// Root height above the floor (m).
    pub root_height: f64,
}

/// The per-step reward terms, each already weight · raw · dt (docs/METHOD.md §5).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct RewardTerms {
    pub living: f64,
    pub arrival: f64,
    pub collision: f64,
    pub immobility: f64,
    pub stability: f64,
}

impl RewardTerms {
    /// The step's environment reward r_env.
    pub fn sum(&self) -> f64 {
        self.living + self.arrival + self.collision + self.immobility + self.stability
    }
}

impl AddAssign for RewardTerms {
    fn add_assign(&mut self, rhs: Self) {
        self.living += rhs.living;
        self.arrival += rhs.arrival;
        self.collision += rhs.collision;
        self.immobility += rhs.immobility;
        self.stability += rhs.stability;
    }
}

/// Why an episode ended (docs/METHOD.md §5). Collisions never end one.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum Termination {
    /// The arrival latch held for `arrival_hold`.
    Arrived,
    /// The episode reached `episode_limit`.
    TimeOut,
    /// The robot stayed put for `immobility_timeout`.
    Immobile,
    /// `fall_timeout` passed since a humanoid's fall latched.
    Fallen,
}

impl Termination {
    /// Only the time limit is a truncation, which the critic bootstraps through (docs/METHOD.md
    /// §2).
    pub fn is_truncation(self) -> bool {
        self == Self::TimeOut
    }
}

/// The result of one control step.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StepOutcome {
    pub terms: RewardTerms,
    pub termination: Option<Termination>,
}

/// Reward and termination state of one episode of one environment.
#[derive(Clone, Debug)]
pub struct RewardTracker {
    config: RewardConfig,
    /// Stability term and fall termination apply to the humanoid (G1) only.
    humanoid: bool,
    elapsed: f64,
    /// Time the arrival latch has held since it started; `None` before.
    arrival_held: Option<f64>,
    /// Time the fall latch has held since it started; `None` before.
    fall_held: Option<f64>,
    /// Zero after a reset: episodes start free of contact.
    previous_force: f64,
    last_impact: Option<[f64; 2]>,
    repeats: i32,
    collisions: usize,
    /// (time, position) after each step, oldest first, reaching back to the last sample at or
    /// before the start of the longest immobility window.
    history: VecDeque<(f64, [f64; 2])>,
}

impl RewardTracker {
    pub fn new(config: &RewardConfig, humanoid: bool) -> Self {
        Self {
            config: *config,
            humanoid,
            elapsed: 0.0,
            arrival_held: None,
            fall_held: None,
            previous_force: 0.0,
            last_impact: None,
            repeats: 0,
            collisions: 0,
            history: VecDeque::new(),
        }
    }

    /// Forgets the episode; call it whenever a step returned a termination.
    pub fn reset(&mut self) {
        *self = Self::new(&self.config, self.humanoid);
    }

    /// Records where the episode starts (t = 0), so the immobility windows count from the
    /// start rather than from the first step.
    pub fn begin(&mut self, position: [f64; 2]) {
        self.history.clear();
        self.history.push_back((0.0, position));
    }

    /// Episode time so far (s).
    pub fn elapsed(&self) -> f64 {
        self.elapsed
    }

    pub fn arrival_latched(&self) -> bool {
        self.arrival_held.is_some()
    }

    pub fn fall_latched(&self) -> bool {
        self.fall_held.is_some()
    }

    /// Penalised impacts this episode, repeats included.
    pub fn collisions(&self) -> usize {
        self.collisions
    }

    /// Advances the episode by one control step.
    pub fn step(&mut self, input: &StepInput) -> StepOutcome {
        self.elapsed += input.dt;
        self.record(input.position);
        // Arrival first: its latch switches immobility off on the very step it starts.
        let arrival = self.goal_arrival(input);
        let terms = RewardTerms {
            living: self.living(input.dt),
            arrival,
            collision: self.collision(input),
            immobility: self.immobility(input),
            stability: self.humanoid_stability(input),
        };
        StepOutcome {
            terms,
            termination: self.termination(input.position),
        }
    }

    /// Living regulariser (docs/METHOD.md §5): raw 1 every step.
    fn living(&self, dt: f64) -> f64 {
        self.config.living_weight * dt
    }

    /// Goal arrival (docs/METHOD.md §5): once latched, 1 + 1/(d + 0.5) − 5·speed every step, even
    /// if the robot later leaves the latch conditions.
    fn goal_arrival(&mut self, input: &StepInput) -> f64 {
        let c = &self.config;
        let trigger = input.goal_distance < c.arrival_radius && input.speed < c.arrival_speed;
        if !advance_latch(&mut self.arrival_held, trigger, input.dt) {
            return 0.0;
        }
        let raw = 1.0 + 1.0 / (input.goal_distance + c.arrival_distance_offset)
            - c.arrival_speed_gain * input.speed;
        c.arrival_weight * raw * input.dt
    }

    /// Collision (docs/METHOD.md §5): an impact farther than 1 m from the previous one costs −1,
    /// one within 1 m is the n-th repeat and costs −0.9^n, so sustained pushing decays. The
    /// robot's root stands in for the contact point, and every impact moves the reference
    /// point, so sliding along a wall stays one decaying contact.
    fn collision(&mut self, input: &StepInput) -> f64 {
        let c = &self.config;
        let rise = input.contact_force - self.previous_force;
        self.previous_force = input.contact_force;
        let impact = input.contact_force > c.collision_force || rise > c.collision_rise;
        if !impact {
            return 0.0;
        }
        let repeat = self
            .last_impact
            .is_some_and(|p| distance(p, input.position) <= c.collision_repeat_radius);
        self.last_impact = Some(input.position);
        self.collisions += 1;
        let raw = if repeat {
            self.repeats = self.repeats.saturating_add(1);
            -c.collision_discount.powi(self.repeats)
        } else {
            self.repeats = 0;
            -1.0
        };
        c.collision_weight * raw * input.dt
    }

    /// Immobility (docs/METHOD.md §5): raw −1 while the robot stayed put over the 6 s window; off
    /// once arrival is latched, since standing at the goal is the task.
    fn immobility(&self, input: &StepInput) -> f64 {
        if self.arrival_latched() || !self.stayed_put(input.position, self.config.immobility_window)
        {
            return 0.0;
        }
        -self.config.immobility_weight * input.dt
    }

    /// Humanoid stability (docs/METHOD.md §5): raw 1 every step from the fall latch on.
    fn humanoid_stability(&mut self, input: &StepInput) -> f64 {
        if !self.humanoid {
            return 0.0;
        }
        let trigger = input.root_height < self.config.fall_height;
        if !advance_latch(&mut self.fall_held, trigger, input.dt) {
            return 0.0;
        }
        self.config.stability_weight * input.dt
    }

    /// docs/METHOD.md §5 terminations. Priority when several fall on one step: Arrived (success is
    /// the outcome that matters) > Fallen (a fallen robot also lies still, the fall is the
    /// cause) > Immobile > TimeOut (a real end beats the truncation, so it is not
    /// bootstrapped through).
    fn termination(&self, position: [f64; 2]) -> Option<Termination> {
        let c = &self.config;
        let held = |latch: Option<f64>, limit: f64| latch.is_some_and(|h| h + TIME_EPS >= limit);
        if held(self.arrival_held, c.arrival_hold) {
            Some(Termination::Arrived)
        } else if held(self.fall_held, c.fall_timeout) {
            Some(Termination::Fallen)
        } else if !self.arrival_latched() && self.stayed_put(position, c.immobility_timeout) {
            // Off once arrival is latched, like the penalty: a latched arrival ends as Arrived.
            Some(Termination::Immobile)
        } else if self.elapsed + TIME_EPS >= c.episode_limit {
            Some(Termination::TimeOut)
        } else {
            None
        }
    }

    /// Appends the step's position and drops samples older than the longest window needs.
    fn record(&mut self, position: [f64; 2]) {
        self.history.push_back((self.elapsed, position));
        let keep_from = self.elapsed
            - self
                .config
                .immobility_window
                .max(self.config.immobility_timeout)
            + TIME_EPS;
        while self.history.get(1).is_some_and(|&(t, _)| t <= keep_from) {
            self.history.pop_front();
        }
    }

    /// Whether the robot stayed put over the last `window` seconds: a position at least
    /// `window` old was recorded (so the first recorded position, after the first step, must
    /// be `window` old), and every recorded position from the last one at or before the
    /// window's start up to now is strictly closer than `immobility_radius` to the current
    /// one.
    fn stayed_put(&self, current: [f64; 2], window: f64) -> bool {
        let start = self.elapsed - window + TIME_EPS;
        for &(t, p) in self.history.iter().rev() {
            if distance(p, current) >= self.config.immobility_radius {
                return false;
            }
            if t <= start {
                return true;
            }
        }
        false
    }
}

/// Starts a latch (held 0 s) on `trigger`, or adds `dt` to one that holds; whether it holds.
fn advance_latch(latch: &mut Option<f64>, trigger: bool, dt: f64) -> bool {
    match latch {
        Some(held) => {
            *held += dt;
            true
        }
        None if trigger => {
            *latch = Some(0.0);
            true
        }
        None => false,
    }
}

fn distance(a: [f64; 2], b: [f64; 2]) -> f64 {
    (a[0] - b[0]).hypot(a[1] - b[1])
}

/// Path progress φ(Δ, h, δψ) of eq. app_progress_reward, cases in the paper's order: Δ is
/// the drop of the A* cost-to-go over the macro step, `forward` is h (displacement along
/// the heading), `heading_change` is δψ (rad; its absolute value is used). Scale it by
/// `RewardConfig::progress_weight` for r_prog.
pub fn progress_phi(delta: f64, forward: bool, heading_change: f64) -> f64 {
    let dpsi = heading_change.abs();
    if delta > 2.0 {
        let h = if forward { 1.0 } else { 0.0 };
        (delta * h).clamp(0.0, PROGRESS_CLIP)
    } else if delta < -1.0 && dpsi > PI / 3.0 {
        // Large recovery turns are not penalised.
        0.0
    } else if delta >= -1.0 && dpsi > PI / 9.0 {
        0.0
    } else {
        (PROGRESS_SLOPE * (delta - PROGRESS_ETA)).clamp(-PROGRESS_CLIP, 0.0)
    }
}

/// Macro-step reward (docs/METHOD.md §2): clip((Σ r_env + r_prog) · 3κ / L, −100, 100) over the L
/// executed control steps; 3κ/L puts every robot's full 3 s chunk on one scale. L = 0
/// cannot follow a step and counts as 1 to stay finite.
pub fn macro_reward(
    step_reward_sum: f64,
    progress_reward: f64,
    kappa: f64,
    executed_steps: usize,
) -> f64 {
    let steps = executed_steps.max(1) as f64;
    ((step_reward_sum + progress_reward) * 3.0 * kappa / steps)
        .clamp(-MACRO_REWARD_CLIP, MACRO_REWARD_CLIP)
}

#[cfg(test)]
mod tests {
    use super::*;

    const DINGO_DT: f64 = 0.1;
    const LEGGED_DT: f64 = 0.04;

    fn close(a: f64, b: f64) -> bool {
        (a - b).abs() < 1e-9
    }

    /// A robot standing still at the origin, far from the goal, upright and free of contact.
    fn still(dt: f64) -> StepInput {
        StepInput {
            dt,
            position: [0.0, 0.0],
            speed: 0.0,
            goal_distance: 10.0,
            contact_force: 0.0,
            root_height: 0.8,
        }
    }

    /// The same robot driving along x at 0.5 m/s, at its position after step `i` (from 1).
    fn moving(dt: f64, i: usize) -> StepInput {
        StepInput {
            position: [0.5 * dt * i as f64, 0.0],
            speed: 0.5,
            ..still(dt)
        }
    }

    fn dingo() -> RewardTracker {
        RewardTracker::new(&RewardConfig::default(), false)
    }

    fn g1() -> RewardTracker {
        RewardTracker::new(&RewardConfig::default(), true)
    }

    #[test]
    fn defaults_are_the_papers_and_missing_fields_take_them() -> Result<(), serde_json::Error> {
        let c = RewardConfig::default();
        assert_eq!(
            (c.living_weight, c.arrival_weight, c.collision_weight),
            (-0.025, 2.0, 2.0)
        );
        assert_eq!(
            (c.immobility_weight, c.stability_weight, c.progress_weight),
            (0.2, -0.4, 0.075)
        );
        assert_eq!(c.episode_limit, 122.0);
        let partial: RewardConfig = serde_json::from_str(r#"{"arrival_hold": 3.0}"#)?;
        assert_eq!(
            partial,
            RewardConfig {
                arrival_hold: 3.0,
                ..c
            }
        );
        Ok(())
    }

    #[test]
    fn living_term_is_weight_times_dt_every_step() {
        let mut t = dingo();
        for i in 1..=5 {
            let out = t.step(&moving(DINGO_DT, i));
            assert!(close(out.terms.living, -0.025 * 0.1));
            assert!(close(out.terms.sum(), out.terms.living));
            assert_eq!(out.termination, None);
        }
        assert!(close(t.elapsed(), 0.5));
    }

    #[test]
    fn collision_repeats_are_discounted_and_a_far_impact_resets() {
        let mut t = dingo();
        let wall = |x: f64| StepInput {
            position: [x, 0.0],
            contact_force: 20.0,
            ..still(DINGO_DT)
        };
        assert_eq!(t.step(&still(DINGO_DT)).terms.collision, 0.0);
        // Pushing into the wall: the force stays high, every step is a repeat nearby.
        let got: Vec<f64> = [1.0, 1.0, 1.05, 1.1]
            .iter()
            .map(|&x| t.step(&wall(x)).terms.collision / (2.0 * DINGO_DT))
            .collect();
        for (g, want) in got.iter().zip([-1.0, -0.9, -0.81, -0.729]) {
            assert!(close(*g, want), "{got:?}");
        }
        // More than 1 m from the last impact (1.1): a new contact at full penalty.
        let out = t.step(&wall(2.2));
        assert!(close(out.terms.collision, -2.0 * DINGO_DT));
        let out = t.step(&wall(2.2));
        assert!(close(out.terms.collision, -0.9 * 2.0 * DINGO_DT));
        assert_eq!(t.collisions(), 6);
        assert_eq!(out.termination, None);
    }

    #[test]
    fn collision_exactly_one_metre_away_is_a_repeat() {
        let mut t = dingo();
        let hit = |x: f64| StepInput {
            position: [x, 0.0],
            contact_force: 10.0,
            ..still(DINGO_DT)
        };
        t.step(&hit(0.0));
        assert!(close(t.step(&hit(1.0)).terms.collision, -0.9 * 0.2));
    }

    #[test]
    fn force_rise_below_threshold_is_an_impact() {
        let mut t = dingo();
        let force = |f: f64| StepInput {
            contact_force: f,
            ..still(DINGO_DT)
        };
        assert!(close(t.step(&force(3.0)).terms.collision, -0.2)); // rise 3 N from rest
        assert_eq!(t.step(&force(3.5)).terms.collision, 0.0); // steady, below 6.5 N
        assert_eq!(t.step(&force(5.5)).terms.collision, 0.0); // rise exactly 2 N
        assert_eq!(t.step(&force(3.0)).terms.collision, 0.0);
        assert!(close(t.step(&force(5.5)).terms.collision, -0.9 * 0.2)); // rise 2.5 N
        assert_eq!(t.collisions(), 2);
    }

    #[test]
    fn standing_still_penalised_after_six_seconds_and_ends_after_twelve() {
        let mut t = dingo();
        for i in 1..=130 {
            let out = t.step(&still(DINGO_DT));
            // The first position is recorded after step 1, so the windows close one step
            // after 6 s and 12 s of episode time.
            let penalised = i >= 61;
            assert_eq!(out.terms.immobility != 0.0, penalised, "step {i}");
            if penalised {
                assert!(close(out.terms.immobility, -0.2 * DINGO_DT));
            }
            let want = (i >= 121).then_some(Termination::Immobile);
            assert_eq!(out.termination, want, "step {i}");
        }
    }

    #[test]
    fn immobility_window_includes_every_position_since_its_start() {
        let mut t = dingo();
        for i in 1..=95 {
            let mut input = still(DINGO_DT);
            // A 0.25 m excursion at 3.0 s keeps the robot mobile until it leaves the window.
            if i == 30 {
                input.position = [0.25, 0.0];
            }
            let out = t.step(&input);
            assert_eq!(out.terms.immobility != 0.0, i >= 91, "step {i}");
        }
    }

    #[test]
    fn creeping_below_radius_is_immobile_but_driving_is_not() {
        let mut creep = dingo();
        let mut drive = dingo();
        for i in 1..=70 {
            let c = creep.step(&StepInput {
                position: [0.03 * DINGO_DT * i as f64, 0.0], // 0.18 m in 6 s
                ..still(DINGO_DT)
            });
            let d = drive.step(&StepInput {
                position: [0.05 * DINGO_DT * i as f64, 0.0], // 0.3 m in 6 s
                ..still(DINGO_DT)
            });
            assert_eq!(c.terms.immobility != 0.0, i >= 61, "step {i}");
            assert_eq!(d.terms.immobility, 0.0, "step {i}");
        }
    }

    #[test]
    fn no_immobility_once_arrival_is_latched() {
        let mut t = dingo();
        let near = StepInput {
            goal_distance: 0.55,
            ..still(DINGO_DT)
        };
        for i in 1..=100 {
            assert_eq!(t.step(&near).terms.immobility != 0.0, i >= 61, "step {i}");
        }
        let arrived = StepInput {
            position: [0.1, 0.0],
            goal_distance: 0.45,
            speed: 0.1,
            ..still(DINGO_DT)
        };
        // Still within 0.2 m for 12 s at step 121, yet neither penalised nor Immobile.
        for i in 101..=141 {
            let out = t.step(&arrived);
            assert!(t.arrival_latched());
            assert_eq!(out.terms.immobility, 0.0, "step {i}");
            let want = (i == 141).then_some(Termination::Arrived);
            assert_eq!(out.termination, want, "step {i}");
        }
    }

    #[test]
    fn arrival_latches_on_distance_and_speed_and_stays_latched() {
        let mut t = dingo();
        let at = |d: f64, v: f64| StepInput {
            goal_distance: d,
            speed: v,
            ..moving(DINGO_DT, 1)
        };
        assert_eq!(t.step(&at(0.4, 0.3)).terms.arrival, 0.0); // too fast
        assert_eq!(t.step(&at(0.6, 0.1)).terms.arrival, 0.0); // too far
        assert!(!t.arrival_latched());
        let out = t.step(&at(0.4, 0.1));
        assert!(t.arrival_latched());
        assert!(close(
            out.terms.arrival,
            2.0 * (1.0 + 1.0 / 0.9 - 0.5) * DINGO_DT
        ));
        // Leaving the conditions keeps the latch; the shaping then turns negative.
        let out = t.step(&at(0.7, 0.4));
        assert!(t.arrival_latched());
        assert!(close(
            out.terms.arrival,
            2.0 * (1.0 + 1.0 / 1.2 - 2.0) * DINGO_DT
        ));
    }

    #[test]
    fn arrival_declared_after_exactly_four_seconds_of_latch() {
        for (dt, steps) in [(DINGO_DT, 40), (LEGGED_DT, 100)] {
            let mut t = dingo();
            for i in 1..=10 {
                t.step(&moving(dt, i));
            }
            let stop = StepInput {
                goal_distance: 0.2,
                ..still(dt)
            };
            assert_eq!(t.step(&stop).termination, None); // the latch starts here
            for k in 1..=steps {
                let want = (k == steps).then_some(Termination::Arrived);
                assert_eq!(
                    t.step(&stop).termination,
                    want,
                    "dt {dt}, {k} steps after latch"
                );
            }
        }
    }

    #[test]
    fn humanoid_fall_is_penalised_every_step_and_ends_four_seconds_later() {
        let mut t = g1();
        for i in 1..=10 {
            assert_eq!(t.step(&moving(LEGGED_DT, i)).terms.stability, 0.0);
        }
        let fallen = StepInput {
            root_height: 0.3,
            ..moving(LEGGED_DT, 11)
        };
        let out = t.step(&fallen);
        assert!(t.fall_latched());
        assert!(close(out.terms.stability, -0.4 * LEGGED_DT));
        // Standing back up does not clear the latch.
        for k in 1..=100 {
            let out = t.step(&moving(LEGGED_DT, 11 + k));
            assert!(close(out.terms.stability, -0.4 * LEGGED_DT));
            let want = (k == 100).then_some(Termination::Fallen);
            assert_eq!(out.termination, want, "{k} steps after the fall");
        }
    }

    #[test]
    fn non_humanoid_never_falls() {
        let mut t = dingo();
        for i in 1..=200 {
            let out = t.step(&StepInput {
                root_height: 0.1,
                ..moving(LEGGED_DT, i)
            });
            assert_eq!(out.terms.stability, 0.0);
            assert_eq!(out.termination, None);
        }
        assert!(!t.fall_latched());
    }

    #[test]
    fn time_out_at_122_seconds_is_a_truncation() {
        for (dt, steps) in [(DINGO_DT, 1220), (LEGGED_DT, 3050)] {
            let mut t = g1();
            for i in 1..steps {
                assert_eq!(t.step(&moving(dt, i)).termination, None, "dt {dt} step {i}");
            }
            let end = t.step(&moving(dt, steps)).termination;
            assert_eq!(end, Some(Termination::TimeOut), "dt {dt}");
            assert!(end.is_some_and(Termination::is_truncation));
        }
        for end in [
            Termination::Arrived,
            Termination::Immobile,
            Termination::Fallen,
        ] {
            assert!(!end.is_truncation());
        }
    }

    #[test]
    fn arrival_beats_time_out_on_the_same_step() {
        let mut t = dingo();
        for i in 1..=1179 {
            t.step(&moving(DINGO_DT, i));
        }
        let stop = StepInput {
            goal_distance: 0.3,
            ..still(DINGO_DT)
        };
        let ends: Vec<_> = (1180..=1220).map(|_| t.step(&stop).termination).collect();
        assert!(ends[..40].iter().all(Option::is_none));
        assert_eq!(ends[40], Some(Termination::Arrived));
    }

    #[test]
    fn fall_beats_immobility_on_the_same_step() {
        let mut t = g1();
        for _ in 1..=200 {
            t.step(&still(LEGGED_DT));
        }
        let down = StepInput {
            root_height: 0.2,
            ..still(LEGGED_DT)
        };
        for i in 201..=300 {
            assert_eq!(t.step(&down).termination, None, "step {i}");
        }
        // Both the 12 s stillness and the 4 s fall complete on step 301.
        assert_eq!(t.step(&down).termination, Some(Termination::Fallen));
    }

    #[test]
    fn reset_forgets_the_episode() {
        let mut t = g1();
        for _ in 1..=100 {
            t.step(&StepInput {
                goal_distance: 0.1,
                contact_force: 9.0,
                root_height: 0.1,
                ..still(LEGGED_DT)
            });
        }
        t.reset();
        assert_eq!(t.elapsed(), 0.0);
        assert!(!t.arrival_latched() && !t.fall_latched());
        assert_eq!(t.collisions(), 0);
        let out = t.step(&StepInput {
            contact_force: 9.0,
            ..still(LEGGED_DT)
        });
        assert!(close(out.terms.collision, -2.0 * LEGGED_DT));
        // The history is gone too: 6 s of stillness are needed afresh.
        for _ in 2..=150 {
            assert_eq!(t.step(&still(LEGGED_DT)).terms.immobility, 0.0);
        }
        assert!(t.step(&still(LEGGED_DT)).terms.immobility < 0.0);
    }

    #[test]
    fn reward_terms_sum_and_accumulate() {
        let a = RewardTerms {
            living: -0.1,
            arrival: 1.0,
            collision: -0.5,
            immobility: -0.2,
            stability: -0.4,
        };
        assert!(close(a.sum(), -0.2));
        let mut acc = RewardTerms::default();
        acc += a;
        acc += a;
        assert!(close(acc.sum(), -0.4));
        assert!(close(acc.collision, -1.0));
    }

    #[test]
    fn progress_rewards_clear_forward_progress() {
        assert_eq!(progress_phi(3.0, true, 0.0), 3.0);
        assert_eq!(progress_phi(3.0, true, 2.0), 3.0); // turning does not matter here
        assert_eq!(progress_phi(3.0, false, 0.0), 0.0); // backwards
        assert_eq!(progress_phi(20.0, true, 0.0), 15.0);
    }

    #[test]
    fn progress_ignores_large_turns_while_losing_ground() {
        assert_eq!(progress_phi(-2.0, true, 1.1), 0.0);
        assert_eq!(progress_phi(-2.0, true, -1.1), 0.0); // absolute heading change
        // Boundary: exactly π/3 is not more than π/3.
        assert_eq!(progress_phi(-2.0, true, PI / 3.0), -9.0);
        // Between π/9 and π/3 still penalised when Δ < −1.
        assert!(close(progress_phi(-1.01, true, 0.5), 1.5 * (-5.01)));
    }

    #[test]
    fn progress_ignores_moderate_turns_with_small_progress() {
        assert_eq!(progress_phi(0.0, true, 0.5), 0.0);
        assert_eq!(progress_phi(2.0, true, 0.5), 0.0); // Δ = 2 is in this band
        assert_eq!(progress_phi(-1.0, false, 0.5), 0.0); // so is Δ = −1
        assert_eq!(progress_phi(0.0, true, PI / 9.0), -6.0); // exactly π/9: penalised
    }

    #[test]
    fn progress_penalises_insufficient_progress() {
        assert_eq!(progress_phi(0.0, true, 0.0), -6.0);
        assert_eq!(progress_phi(2.0, true, 0.0), -3.0);
        assert_eq!(progress_phi(-20.0, true, 0.0), -15.0);
        let r_prog = RewardConfig::default().progress_weight * progress_phi(0.0, true, 0.0);
        assert!(close(r_prog, -0.45));
    }

    #[test]
    fn macro_reward_has_one_scale_across_embodiments() {
        // The same per-second reward r over a full 3 s chunk: Dingo 30 steps of 0.1 s,
        // G1 75 steps of 0.04 s.
        let r = 1.7;
        let dingo = macro_reward(r * DINGO_DT * 30.0, 0.3, 1.0, 30);
        let g1 = macro_reward(r * LEGGED_DT * 75.0, 0.3, 2.5, 75);
        assert!(close(dingo, (3.0 * r + 0.3) * 3.0 / 30.0));
        assert!(close(dingo, g1));
        // A chunk cut short by a termination is scaled by its own length.
        assert!(close(macro_reward(-1.0, 0.0, 1.0, 10), -0.3));
        assert_eq!(macro_reward(1e4, 0.0, 1.0, 30), 100.0);
        assert_eq!(macro_reward(-1e4, 0.0, 2.5, 75), -100.0);
        assert!(macro_reward(0.0, -1.0, 1.0, 0).is_finite());
    }
}
