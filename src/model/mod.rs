//! Network architectures, one file each, behind one interface the engine
//! drives: buffers for a number of rows, bind groups, and the dispatches of
//! one denoiser evaluation D(x, sigma) written into a sampler slot.

pub mod beso_gpt;
pub mod cd_mlp;
pub mod chi_transformer;
pub mod chi_unet;
pub mod dit1d;
pub mod gmm;
pub mod janner_unet;
pub mod pearce_mlp;
pub mod temporal_unet;
pub mod unet1d;

use crate::gpu::{Dispatch, Gpu};

/// Shapes of a denoiser's inputs and outputs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Dims {
    /// S: observation features per step (0: no observation input).
    pub obs_dim: usize,
    /// A: action features per step.
    pub action_dim: usize,
    /// T: the longest history (window) x spans.
    pub obs_seq_len: usize,
    /// G: goal tokens of S features each (0: unconditional model).
    pub goal_seq_len: usize,
}

/// Network-owned GPU buffers for a number of rows.
pub struct Activations {
    pub rows: usize,
    pub buffers: Vec<wgpu::Buffer>,
}

/// Per-chunk input buffers the engine fills before each call.
pub struct ChunkInputs<'a> {
    pub obs: &'a wgpu::Buffer,
    pub goal: &'a wgpu::Buffer,
    pub state: &'a wgpu::Buffer,
}

/// One denoiser evaluation on one chunk.
pub struct EvalArgs {
    /// Network rows: batch rows times CFG passes.
    pub rows: usize,
    pub batch: usize,
    pub cond_rows: usize,
    pub passes: usize,
    pub t: usize,
    pub x_off: u32,
    pub out_off: u32,
    pub sigma: f32,
    pub sigma_data: f32,
    pub guidance: f32,
    /// The solver update fused into the output: out = .0 * x + .1 * D.
    pub update: (f32, f32),
    /// First of this chunk's bind groups (from `bind_chunk`).
    pub chunk_bg: usize,
    /// First of the shared layer bind groups (from `bind_layers`).
    pub layers_bg: usize,
}

pub trait Network: Send + Sync {
    fn dims(&self) -> Dims;
    fn weight_bytes(&self) -> u64;
    /// Bytes of the largest activation buffer per network row (chunking).
    fn bytes_per_row(&self, t: usize) -> u64;
    fn activation_bytes(&self, rows: usize, t: usize) -> u64;
    fn activations(&self, gpu: &Gpu, rows: usize, t: usize) -> Activations;
    /// Bind groups shared by every chunk; returns the index of the first.
    fn bind_layers(
        &self,
        gpu: &Gpu,
        params: &wgpu::Buffer,
        act: &Activations,
        out: &mut Vec<wgpu::BindGroup>,
    ) -> usize;
    /// Bind groups of one chunk; returns the index of the first.
    fn bind_chunk(
        &self,
        gpu: &Gpu,
        params: &wgpu::Buffer,
        inputs: &ChunkInputs,
        act: &Activations,
        out: &mut Vec<wgpu::BindGroup>,
    ) -> usize;
    /// Dispatches computing `D(x, sigma)` (preconditioning and guidance included).
    fn encode(&self, e: &EvalArgs, out: &mut Vec<Dispatch>);
    /// Dispatches per evaluation that are the network proper.
    fn layers(&self) -> usize;
    /// True when position i's output depends on positions 0..=i only (a
    /// causal mask), so a shorter history run as the prefix of a longer
    /// window, with anything after it, gives the same outputs there.
    fn causal(&self) -> bool {
        false
    }
}

/// A plan's activation buffers under the model's own buffer names (each
/// CleanDiffuser backbone has a `Buf` enum).
pub struct Buffers<B> {
    bufs: Vec<(B, wgpu::Buffer)>,
}

impl<B: Copy + PartialEq + std::fmt::Debug> Buffers<B> {
    pub fn new(bufs: Vec<(B, wgpu::Buffer)>) -> Self {
        Buffers { bufs }
    }

    pub fn get(&self, b: B) -> &wgpu::Buffer {
        match self.bufs.iter().find(|(k, _)| *k == b) {
            Some((_, buf)) => buf,
            None => panic!("no {b:?} buffer in this plan"),
        }
    }
}

/// Loads the network a model file describes.
pub fn load(gpu: &Gpu, file: &crate::weights::ModelFile) -> crate::Result<Box<dyn Network>> {
    match file.meta.architecture.as_str() {
        "beso_gpt" => Ok(Box::new(beso_gpt::BesoGpt::load(gpu, file)?)),
        "gmm" => Ok(Box::new(gmm::Gmm::load(gpu, file)?)),
        crate::dd::ARCHITECTURE => Err(crate::Error::BadMetadata {
            path: file.path.clone(),
            reason: format!(
                "{} is a Decision Diffuser (DDPM planner) model: load it with \
                 scoreflow::dd::DecisionDiffuser",
                crate::dd::ARCHITECTURE
            ),
        }),
        a if crate::cd::ARCHITECTURES.contains(&a) => Err(crate::Error::BadMetadata {
            path: file.path.clone(),
            reason: format!(
                "{a} is a CleanDiffuser (DiscreteDiffusionSDE) policy: load it with \
                 scoreflow::cd::CleanDiffuser"
            ),
        }),
        other => Err(crate::Error::UnknownArchitecture {
            found: other.to_string(),
            expected: ARCHITECTURES.join(", "),
        }),
    }
}

pub const ARCHITECTURES: &[&str] = &["beso_gpt", "gmm"];
