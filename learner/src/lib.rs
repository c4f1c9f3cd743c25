//! The learner: imitation pretraining, replay shards, the critics' TD update and the GQRM
//! actor update with DDP-style gradient averaging, Adam with checkpointable state, and the
//! learner process that receives transitions and broadcasts weights over iceoryx2.

pub mod bench;
pub mod critic_update;
pub mod dump;
pub mod gqrm;
pub mod optim;
pub mod pretrain;
pub mod process;
pub mod replay;
pub mod update;
