//! Replay shards, critics' TD, GQRM, gradient averaging, checkpoints, weight broadcast and
//! MCAP replay dumps. Built by the fleet and GQRM issues; empty until then.
