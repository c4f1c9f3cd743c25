//! The NavDP-style diffusion navigation policy, shared by actor, learner and deploy
//! (REFERENCE §1): depth and goal encoders, a transformer decoder over 24 action tokens,
//! DDPM with K = 10, the frozen base and fine-tuned decoders with embodiment conditioning,
//! batched sampling, and checkpoints. The critics come with the RL issue.

pub mod bench;
pub mod checkpoint;
pub mod config;
pub mod dataset;
pub mod diffusion;
pub mod model;
pub mod sample;
