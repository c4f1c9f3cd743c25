//! The diffusion navigation policy and its critics, shared by actor, learner and deploy.
//! Built by the policy issue; empty until then.
