//! The navigation environment, with the paper's hierarchical control stack: the policy's
//! waypoint chunk → chunk post-processing → a nonlinear MPC → an embodiment-specific
//! locomotion model → the rapier3d physics; plus the rewards and terminations of
//! docs/METHOD.md §5, an A*-following oracle and the imitation data it labels. No IPC: the actor
//! process (`xnavdp-actor`) and the evaluator (`xnavdp-deploy`) both step it.

pub mod bench;
pub mod chunk;
pub mod dataset;
pub mod embodiment;
pub mod frame;
pub mod locomotion;
pub mod mpc;
pub mod oracle;
pub mod progress;
pub mod reward;
pub mod rollout;
pub mod vec_env;
