//! Noise schedules (helper fills this in).
