//! Closed-loop evaluation with optional RTC guidance, and the NavDP-compatible HTTP server.

pub mod critic_probe;
pub mod eval;
pub mod plan;
pub mod policy_planner;
pub mod rtc;
pub mod server;
