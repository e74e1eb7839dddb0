//! Network architectures, one file each.

pub mod beso_gpt;
