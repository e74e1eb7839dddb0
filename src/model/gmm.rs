//! An analytic denoiser: the exact posterior mean of a Gaussian mixture,
//! behind the same interface as a network. Solvers can then be tested
//! against a known data distribution (convergence order, sample moments,
//! mode weights) with no trained model.

use super::{Activations, ChunkInputs, Dims, EvalArgs, Network};
use crate::gpu::{Dispatch, Gpu, Kernel};
use crate::weights::{DiffusionDefaults, Expected, ModelFile, ModelMeta, Tensor};
use crate::{Error, Result};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

/// `__metadata__.config` of a `gmm` model: x is [T, A] flattened to T*A dims.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct GmmConfig {
    pub action_dim: usize,
    pub obs_seq_len: usize,
    pub components: usize,
}

/// Most mixture components (the kernel's MAX_COMPONENTS).
pub const MAX_COMPONENTS: usize = 64;

pub struct Gmm {
    cfg: GmmConfig,
    mix: wgpu::Buffer,
    bytes: u64,
}

impl GmmConfig {
    pub fn dim(&self) -> usize {
        self.action_dim * self.obs_seq_len
    }

    pub fn expected_tensors(&self) -> Vec<Expected> {
        let k = self.components;
        vec![
            Expected::required("gmm.weights", &[k]),
            Expected::required("gmm.means", &[k, self.dim()]),
            Expected::required("gmm.stds", &[k]),
        ]
    }
}

impl GmmConfig {
    /// `file`'s config with every check loading makes before the device.
    pub fn checked(file: &ModelFile) -> Result<GmmConfig> {
        let bad = |reason: String| Error::BadMetadata {
            path: file.path.clone(),
            reason,
        };
        let cfg: GmmConfig = serde_json::from_value(file.meta.config.clone())
            .map_err(|e| bad(format!("config of a gmm model: {e}")))?;
        if cfg.components == 0 || cfg.components > MAX_COMPONENTS || cfg.dim() == 0 {
            return Err(bad(format!(
                "a gmm needs 1 to {MAX_COMPONENTS} components and a positive action_dim * obs_seq_len"
            )));
        }
        file.check(&cfg.expected_tensors())?;
        let w = &file.get("gmm.weights")?.data;
        let s = &file.get("gmm.stds")?.data;
        if w.iter().chain(s).any(|v| *v <= 0.0) {
            return Err(Error::Tensors {
                path: file.path.clone(),
                problems: vec!["gmm.weights and gmm.stds must be positive".into()],
            });
        }
        Ok(cfg)
    }
}

impl Gmm {
    pub fn load(gpu: &Gpu, file: &ModelFile) -> Result<Self> {
        let cfg = GmmConfig::checked(file)?;
        let w = &file.get("gmm.weights")?.data;
        let s = &file.get("gmm.stds")?.data;
        let mix = [w.as_slice(), &file.get("gmm.means")?.data, s].concat();
        Ok(Gmm {
            bytes: mix.len() as u64 * 4,
            mix: gpu.upload("gmm", &mix),
            cfg,
        })
    }
}

impl Network for Gmm {
    fn dims(&self) -> Dims {
        Dims {
            obs_dim: 0,
            action_dim: self.cfg.action_dim,
            obs_seq_len: self.cfg.obs_seq_len,
            goal_seq_len: 0,
        }
    }
    fn weight_bytes(&self) -> u64 {
        self.bytes
    }
    fn bytes_per_row(&self, _t: usize) -> u64 {
        4
    }
    fn activation_bytes(&self, _rows: usize, _t: usize) -> u64 {
        0
    }
    fn activations(&self, _gpu: &Gpu, rows: usize, _t: usize) -> Activations {
        Activations {
            rows,
            buffers: Vec::new(),
        }
    }
    fn bind_layers(
        &self,
        _gpu: &Gpu,
        _params: &wgpu::Buffer,
        _act: &Activations,
        out: &mut Vec<wgpu::BindGroup>,
    ) -> usize {
        out.len()
    }
    fn bind_chunk(
        &self,
        gpu: &Gpu,
        params: &wgpu::Buffer,
        inputs: &ChunkInputs,
        _act: &Activations,
        out: &mut Vec<wgpu::BindGroup>,
    ) -> usize {
        out.push(gpu.bind(Kernel::Gmm, params, &[&self.mix, inputs.state]));
        out.len() - 1
    }
    fn encode(&self, e: &EvalArgs, out: &mut Vec<Dispatch>) {
        let p = [
            e.batch as u32,
            self.cfg.dim() as u32,
            self.cfg.components as u32,
            e.x_off,
            e.out_off,
            0,
            0,
            0,
            e.sigma.to_bits(),
            e.update.0.to_bits(),
            e.update.1.to_bits(),
        ];
        out.push(Dispatch::new(Kernel::Gmm, e.chunk_bg, &p, e.batch as u64));
    }
    fn layers(&self) -> usize {
        0
    }
}

/// A gmm model file in memory: `means` is [K, T*A].
pub fn model(
    weights: &[f32],
    means: &[f32],
    stds: &[f32],
    obs_seq_len: usize,
    action_dim: usize,
    diffusion: DiffusionDefaults,
) -> (ModelMeta, BTreeMap<String, Tensor>) {
    let k = weights.len();
    let cfg = GmmConfig {
        action_dim,
        obs_seq_len,
        components: k,
    };
    let mut t = BTreeMap::new();
    t.insert(
        "gmm.weights".into(),
        Tensor {
            shape: vec![k],
            data: weights.to_vec(),
        },
    );
    t.insert(
        "gmm.means".into(),
        Tensor {
            shape: vec![k, cfg.dim()],
            data: means.to_vec(),
        },
    );
    t.insert(
        "gmm.stds".into(),
        Tensor {
            shape: vec![k],
            data: stds.to_vec(),
        },
    );
    let meta = ModelMeta {
        format_version: crate::weights::FORMAT_VERSION,
        architecture: "gmm".into(),
        config: serde_json::to_value(&cfg).unwrap(),
        diffusion,
        normalizer: Default::default(),
        source: Some("analytic Gaussian-mixture denoiser".into()),
    };
    (meta, t)
}
