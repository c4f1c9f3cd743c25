//! Closed-loop evaluation with optional RTC guidance, DAgger rollouts for pretraining, and the
//! NavDP-compatible HTTP server.

pub mod critic_probe;
pub mod dagger;
pub mod depth_score;
pub mod eval;
pub mod evaluation;
pub mod journal;
pub mod plan;
pub mod policy_planner;
pub mod rtc;
pub mod server;
pub mod trace;
