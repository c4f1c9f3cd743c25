//! Shared-memory message layouts between actors and the learner (`#[repr(C)]` records,
//! service names, versioning, validation). Built by the fleet issue; empty until then.
