//! Schedules, preconditioning, samplers and guidance.

pub mod schedule;
