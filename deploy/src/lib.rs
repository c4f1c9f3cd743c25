//! Closed-loop evaluation and (later) the NavDP-compatible HTTP server.

pub mod eval;
pub mod policy_planner;
