//! The learner: imitation pretraining now; replay shards, critics' TD, GQRM, gradient
//! averaging, checkpoints and weight broadcast with the fleet and RL issues.

pub mod pretrain;
