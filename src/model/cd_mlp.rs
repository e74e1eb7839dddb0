//! CleanDiffuser's MLP backbones (`cleandiffuser/nn_diffusion/idqlmlp.py`,
//! `dqlmlp.py`, `dvinvmlp.py`; docs/cleandiffuser.md §2.4, §2.5, §2.8):
//! IDQL's LayerNorm residual MLP and DQL's (and Veteran's DVInvMlp's) plain
//! Mish MLP, all on the input
//! `cat[x_t, time_mlp(PE(t)), condition]`.
//!
//! The time branch depends only on the integer diffusion step, so it is
//! tabulated on the host at load for every step (f64, rounded to f32 per
//! layer as torch stores it); the sampler's step kernel copies the row of
//! the next evaluation into the input. Everything after the concatenation
//! runs on the GPU: `Kernel::Linear` GEMMs (bias, Mish or residual
//! epilogues) and `Kernel::LayerNorm`.

use crate::gpu::kernels::{layernorm, layernorm_rows_per_wg};
use crate::gpu::{gemm, Dispatch, Gpu, Kernel};
use crate::weights::{Expected, ModelFile};
use crate::{Error, Result};
use serde::{Deserialize, Serialize};

/// Which upstream class.
#[derive(Clone, Copy, Debug, Serialize, Deserialize, PartialEq, Eq)]
pub enum MlpKind {
    /// `IDQLMlp(obs_dim, act_dim, emb_dim, hidden_dim, n_blocks)`.
    #[serde(rename = "IDQLMlp")]
    Idql,
    /// `DQLMlp(obs_dim, act_dim, emb_dim)`: three Linear + Mish of width 256.
    #[serde(rename = "DQLMlp")]
    Dql,
    /// `DVInvMlp(obs_dim, act_dim, emb_dim, hidden_dim)` (Veteran's
    /// diffusion inverse dynamics): DQLMlp's layers at `hidden_dim` on the
    /// condition `[obs, next obs]` (2 obs_dim values).
    #[serde(rename = "DVInvMlp")]
    DvInv,
}

/// The constructor arguments of the backbone (upstream names).
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct CdMlpConfig {
    pub class: MlpKind,
    pub obs_dim: usize,
    pub act_dim: usize,
    pub emb_dim: usize,
    /// IDQL's and DVInvMlp's `hidden_dim`; DQLMlp's fixed 256.
    pub hidden_dim: usize,
    /// IDQL's `n_blocks` (0 for DQL).
    #[serde(default)]
    pub n_blocks: usize,
}

const LN_EPS: f32 = 1e-5;
/// Linear epilogues of the GEMM kernels.
const BIAS: u32 = 0;
const RESIDUAL: u32 = 2;
const MISH: u32 = 3;

pub fn pad4(n: usize) -> usize {
    n.div_ceil(4) * 4
}

impl CdMlpConfig {
    /// Values of the condition: the observation, or DVInvMlp's `[obs, next obs]`.
    pub fn cond_width(&self) -> usize {
        match self.class {
            MlpKind::DvInv => 2 * self.obs_dim,
            _ => self.obs_dim,
        }
    }

    /// Input width: x_t, the time embedding, the condition.
    pub fn in_dim(&self) -> usize {
        self.act_dim + self.emb_dim + self.cond_width()
    }

    pub fn validate(&self) -> std::result::Result<(), String> {
        let mut bad = Vec::new();
        if self.act_dim == 0 || self.hidden_dim == 0 {
            bad.push("act_dim and hidden_dim must be positive".to_string());
        }
        let big = crate::model::dit1d::MAX_DIM;
        if [
            self.obs_dim,
            self.act_dim,
            self.emb_dim,
            self.hidden_dim,
            self.n_blocks,
        ]
        .iter()
        .any(|&v| v > big)
        {
            bad.push(format!(
                "obs_dim, act_dim, emb_dim, hidden_dim and n_blocks must be at most {big}"
            ));
        }
        if self.emb_dim < 2 || !self.emb_dim.is_multiple_of(2) {
            bad.push(format!(
                "emb_dim {} must be even and at least 2 (PositionalEmbedding halves it)",
                self.emb_dim
            ));
        }
        match self.class {
            MlpKind::Idql if self.n_blocks == 0 => {
                bad.push("IDQLMlp needs n_blocks >= 1".to_string())
            }
            MlpKind::Dql | MlpKind::DvInv if self.n_blocks != 0 => {
                bad.push("DQLMlp and DVInvMlp have no n_blocks (give 0)".to_string())
            }
            _ => {}
        }
        if bad.is_empty() {
            Ok(())
        } else {
            Err(bad.join("; "))
        }
    }

    /// Every tensor of the backbone under its `diffusion.` state_dict name.
    pub fn expected_tensors(&self) -> Vec<Expected> {
        let mut e = Vec::new();
        for (name, n, k) in self.linears() {
            e.push(Expected::required(format!("{name}.weight"), &[n, k]));
            e.push(Expected::required(format!("{name}.bias"), &[n]));
        }
        for i in 0..self.n_blocks {
            for t in ["weight", "bias"] {
                e.push(Expected::required(
                    format!("diffusion.ln_resnet.{i}.net.1.{t}"),
                    &[self.hidden_dim],
                ));
            }
        }
        e
    }

    /// (name, out, in) of every Linear, time_mlp first.
    fn linears(&self) -> Vec<(String, usize, usize)> {
        let (e, h) = (self.emb_dim, self.hidden_dim);
        let mut l = vec![
            ("diffusion.time_mlp.0".to_string(), 2 * e, e),
            ("diffusion.time_mlp.2".to_string(), e, 2 * e),
        ];
        match self.class {
            MlpKind::Idql => {
                l.push(("diffusion.affine_in".into(), h, self.in_dim()));
                for i in 0..self.n_blocks {
                    l.push((format!("diffusion.ln_resnet.{i}.net.2"), 4 * h, h));
                    l.push((format!("diffusion.ln_resnet.{i}.net.4"), h, 4 * h));
                }
                l.push(("diffusion.affine_out".into(), self.act_dim, h));
            }
            MlpKind::Dql | MlpKind::DvInv => {
                l.push(("diffusion.mid_layer.0".into(), h, self.in_dim()));
                l.push(("diffusion.mid_layer.2".into(), h, h));
                l.push(("diffusion.mid_layer.4".into(), h, h));
                l.push(("diffusion.final_layer".into(), self.act_dim, h));
            }
        }
        l
    }
}

/// Activation buffers of one plan; `In` is the concatenated input.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Buf {
    In,
    A,
    B,
    Inner,
    Out,
}

use crate::gpu::gemm::Linear;

enum Op {
    Linear {
        lin: Linear,
        src: Buf,
        dst: Buf,
        epilogue: u32,
    },
    LayerNorm {
        affine: wgpu::Buffer,
        src: Buf,
        dst: Buf,
    },
}

/// The network's buffers for `rows` rows.
pub struct MlpBuffers {
    pub rows: usize,
    pub input: wgpu::Buffer,
    a: wgpu::Buffer,
    b: wgpu::Buffer,
    inner: wgpu::Buffer,
    pub out: wgpu::Buffer,
}

impl MlpBuffers {
    fn get(&self, b: Buf) -> &wgpu::Buffer {
        match b {
            Buf::In => &self.input,
            Buf::A => &self.a,
            Buf::B => &self.b,
            Buf::Inner => &self.inner,
            Buf::Out => &self.out,
        }
    }
}

pub fn mish(x: f64) -> f64 {
    x * x.exp().ln_1p().tanh()
}

/// A loaded backbone.
pub struct CdMlp {
    pub cfg: CdMlpConfig,
    ops: Vec<Op>,
    /// [steps, emb_dim]: `time_mlp(PE(k))` for every integer step k.
    pub temb: Vec<f32>,
    /// Rows per workgroup of the subgroup LayerNorm kernels, where the adapter has them.
    ln_rows_per_wg: Option<u32>,
}

impl CdMlp {
    /// `PositionalEmbedding(emb_dim)` of an int64 step: upstream casts the
    /// frequencies to the step's dtype, truncating them to [1, 0, 0, ...]
    /// (spec §1), so the features are `[cos k, 1, ..., sin k, 0, ...]`.
    pub fn positional_int(dim: usize, k: usize) -> Vec<f32> {
        let half = dim / 2;
        let mut v = vec![1.0f32; half];
        v.extend(std::iter::repeat_n(0.0f32, half));
        v[0] = (k as f64).cos() as f32;
        v[half] = (k as f64).sin() as f32;
        v
    }

    pub fn load(gpu: &Gpu, file: &ModelFile, cfg: CdMlpConfig, steps: usize) -> Result<Self> {
        cfg.validate().map_err(|reason| Error::BadMetadata {
            path: file.path.clone(),
            reason,
        })?;
        let get = |n: &str| -> Result<&[f32]> { Ok(&file.get(n)?.data) };
        let linears = cfg.linears();
        // Host time branch: Linear, Mish, Linear (f64, f32 between layers).
        let host_linear = |idx: usize, x: &[f32]| -> Result<Vec<f32>> {
            let (name, n, k) = &linears[idx];
            let w = get(&format!("{name}.weight"))?;
            let b = get(&format!("{name}.bias"))?;
            Ok((0..*n)
                .map(|r| {
                    let s: f64 = b[r] as f64
                        + (0..*k)
                            .map(|c| w[r * k + c] as f64 * x[c] as f64)
                            .sum::<f64>();
                    s as f32
                })
                .collect())
        };
        let mut temb = Vec::with_capacity(steps * cfg.emb_dim);
        for k in 0..steps {
            let pe = Self::positional_int(cfg.emb_dim, k);
            let h: Vec<f32> = host_linear(0, &pe)?
                .iter()
                .map(|&v| mish(v as f64) as f32)
                .collect();
            temb.extend(host_linear(1, &h)?);
        }
        let upload = |idx: usize| -> Result<Linear> {
            let (name, n, k) = &linears[idx];
            let (n, k) = (*n, *k);
            let w = get(&format!("{name}.weight"))?;
            let b = get(&format!("{name}.bias"))?;
            Linear::upload(gpu, name, w, b, n, k)
        };
        let mut ops = Vec::new();
        let lin = |idx: usize, src: Buf, dst: Buf, epilogue: u32| -> Result<Op> {
            Ok(Op::Linear {
                lin: upload(idx)?,
                src,
                dst,
                epilogue,
            })
        };
        match cfg.class {
            MlpKind::Idql => {
                ops.push(lin(2, Buf::In, Buf::A, BIAS)?);
                for i in 0..cfg.n_blocks {
                    // ln_resnet.i: h + net.4(Mish(net.2(LN(h)))); dropout off.
                    let p = format!("diffusion.ln_resnet.{i}.net.1");
                    let mut affine = get(&format!("{p}.weight"))?.to_vec();
                    affine.extend_from_slice(get(&format!("{p}.bias"))?);
                    ops.push(Op::LayerNorm {
                        affine: gpu.upload_weights(&p, &affine)?,
                        src: Buf::A,
                        dst: Buf::B,
                    });
                    ops.push(lin(3 + 2 * i, Buf::B, Buf::Inner, MISH)?);
                    ops.push(lin(4 + 2 * i, Buf::Inner, Buf::A, RESIDUAL)?);
                }
                ops.push(lin(3 + 2 * cfg.n_blocks, Buf::A, Buf::Out, BIAS)?);
            }
            MlpKind::Dql | MlpKind::DvInv => {
                ops.push(lin(2, Buf::In, Buf::A, MISH)?);
                ops.push(lin(3, Buf::A, Buf::B, MISH)?);
                ops.push(lin(4, Buf::B, Buf::A, MISH)?);
                ops.push(lin(5, Buf::A, Buf::Out, BIAS)?);
            }
        }
        Ok(CdMlp {
            cfg,
            ops,
            temb,
            ln_rows_per_wg: layernorm_rows_per_wg(gpu),
        })
    }

    /// Row strides (floats) of the input and output buffers.
    pub fn ld_in(&self) -> usize {
        pad4(self.cfg.in_dim())
    }
    pub fn ld_out(&self) -> usize {
        pad4(self.cfg.act_dim)
    }

    pub fn buffers(&self, gpu: &Gpu, rows: usize) -> MlpBuffers {
        let h = pad4(self.cfg.hidden_dim);
        let f = |n: usize| (rows * n * 4) as u64;
        MlpBuffers {
            rows,
            input: gpu.storage("cd mlp input", f(self.ld_in())),
            a: gpu.storage("cd mlp a", f(h)),
            b: gpu.storage("cd mlp b", f(h)),
            inner: gpu.storage("cd mlp inner", f(4 * h)),
            out: gpu.storage("cd mlp out", f(self.ld_out())),
        }
    }

    /// Bytes of activations per network row.
    pub fn bytes_per_row(&self) -> u64 {
        let h = pad4(self.cfg.hidden_dim);
        ((self.ld_in() + 6 * h + self.ld_out()) * 4) as u64
    }

    /// One bind group per op, appended; returns the first's index.
    pub fn bind(
        &self,
        gpu: &Gpu,
        params: &wgpu::Buffer,
        bufs: &MlpBuffers,
        out: &mut Vec<wgpu::BindGroup>,
    ) -> usize {
        let first = out.len();
        for op in &self.ops {
            out.push(match op {
                Op::Linear { lin, src, dst, .. } => gpu.bind(
                    Kernel::Linear,
                    params,
                    &[bufs.get(*src), &lin.weight, &lin.bias, bufs.get(*dst)],
                ),
                Op::LayerNorm { affine, src, dst } => gpu.bind(
                    Kernel::LayerNorm,
                    params,
                    &[bufs.get(*src), affine, bufs.get(*dst)],
                ),
            });
        }
        first
    }

    pub fn dispatches_per_eval(&self) -> usize {
        self.ops.len()
    }

    /// The dispatches of one evaluation over `rows` rows of the input buffer
    /// (x, time embedding and condition already in place), writing the
    /// prediction to the output buffer.
    pub fn encode(
        &self,
        caps: &gemm::GemmCaps,
        first_bg: usize,
        rows: usize,
        out: &mut Vec<Dispatch>,
    ) {
        let h = self.cfg.hidden_dim;
        for (i, op) in self.ops.iter().enumerate() {
            match op {
                Op::Linear { lin, epilogue, .. } => {
                    out.push(lin.dispatch(caps, first_bg + i, rows, *epilogue))
                }
                Op::LayerNorm { .. } => out.push(layernorm(
                    first_bg + i,
                    rows,
                    h,
                    pad4(h),
                    LN_EPS,
                    self.ln_rows_per_wg,
                )),
            }
        }
    }
}
