//! The actor process: steps its vectorised envs (`xnavdp-env`) with the policy, sends
//! every transition to the learner through iceoryx2 shared memory and takes the learner's
//! weights as they come.

pub mod process;
