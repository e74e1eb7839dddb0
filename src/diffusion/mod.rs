//! Schedules, preconditioning, samplers and guidance.

pub mod coeffs;
pub mod program;
pub mod samplers;
pub mod schedule;
