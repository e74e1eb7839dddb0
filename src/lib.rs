//! scoreflow: diffusion-policy inference on any GPU through wgpu and WGSL.

pub mod convert;
pub mod diffusion;
pub mod error;
pub mod model;
pub mod weights;

pub use error::{Error, Result};
