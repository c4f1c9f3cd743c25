//! The NavDP-style diffusion navigation policy, shared by actor, learner and deploy
//! (docs/METHOD.md §1): depth and goal encoders, a transformer decoder over 24 action tokens,
//! DDPM with K = 10, the frozen base and fine-tuned decoders with embodiment conditioning,
//! batched sampling, the chunk critics (twin Q and the filtering score), and checkpoints.

pub mod bench;
pub mod checkpoint;
pub mod chunk_critic;
pub mod config;
pub mod cost_to_go;
pub mod critic;
pub mod dataset;
pub mod diffusion;
pub mod flops;
mod fused;
pub mod guidance;
pub mod layers;
pub mod load;
pub mod memory;
pub mod model;
pub mod perturb;
pub mod rank;
pub mod sample;
mod varmaps;
pub mod weights;
