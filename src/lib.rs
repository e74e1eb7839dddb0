//! scoreflow: diffusion-policy inference on any GPU through wgpu and WGSL.
//!
//! ```no_run
//! let gpu = scoreflow::Gpu::new()?;
//! let model = scoreflow::Model::open(gpu, "weights/demo.safetensors")?;
//! # Ok::<(), scoreflow::Error>(())
//! ```

pub mod bench;
pub mod cd;
pub mod convert;
pub mod dd;
pub mod demo;
pub mod diffusion;
pub mod engine;
pub mod error;
pub mod fuzz;
pub mod gpu;
pub mod model;
pub mod policy;
pub mod sim;
pub mod weights;

pub use cd::critic::{Critic, CriticKind};
pub use cd::normalizer::CdNormalizer;
pub use cd::policy::{ChunkPolicy, ChunkSettings, Chunking};
pub use cd::sde::{Solver, StepSchedule};
pub use cd::{CdOutput, CdRequest, CleanDiffuser, WarmStart};
pub use dd::{DdOutput, DdRequest, DecisionDiffuser};
pub use diffusion::samplers::SamplerOptions;
pub use engine::{Model, SampleOutput, SampleRequest, Settings};
pub use error::{Error, Result};
/// The glam version of the public API (`sim::PointMass` takes `glam::Vec2`).
pub use glam;
pub use gpu::{CallStats, Gpu};
pub use model::Dims;
pub use policy::Policy;
/// The serde_json version of the public API (`ModelMeta::config`, memory reports).
pub use serde_json;
