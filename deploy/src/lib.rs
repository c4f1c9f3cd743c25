//! The closed-loop evaluator and the NavDP-compatible HTTP server. Built by the evaluation
//! and deployment issues; empty until then.
