//! The navigation environment an actor steps, with the paper's hierarchical control stack:
//! the policy's waypoint chunk → chunk post-processing → a nonlinear MPC → an
//! embodiment-specific locomotion model → the rapier3d physics; plus the rewards and
//! terminations of REFERENCE §5 and an A*-following oracle.

pub mod bench;
pub mod chunk;
pub mod dataset;
pub mod embodiment;
pub mod env;
pub mod locomotion;
pub mod mpc;
pub mod oracle;
pub mod process;
pub mod progress;
pub mod reward;
pub mod rollout;
