//! Embodiments, locomotion models, MPC, rewards, vectorised environments and the actor
//! process. Built by the environment and fleet issues; empty until then.
