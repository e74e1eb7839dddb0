//! CleanDiffuser's `DiT1d` (nn_diffusion/dit.py; docs/cleandiffuser.md
//! §2.1) with its condition network (`MLPCondition`, `IdentityCondition` or
//! none): the backbone of CleanDiffuser's Decision Diffuser, DiffusionPolicy
//! and DiffuserLite pipelines. Weights are looked up by their checkpoint
//! names (`diffusion.*`, `condition.*`).
//!
//! Per evaluation, on `rows` samples of `horizon` tokens:
//! ```text
//! emb   = map_noise(t) + cond                      (time rows computed per call)
//! semb  = SiLU(Mish(map_emb.2(Mish(map_emb.0(emb)))))   (only SiLU(emb) is used)
//! mods  = [blocks.i.adaLN_modulation.1 ; final_layer.adaLN_modulation.1](semb)
//! h     = x_proj(x) + pe                           (pe degenerate: int positions)
//! block: h = modulate(LN(h), sh1, sc1); h = h + g1 MHA(h)
//!        h = h + g2 mlp.3(GELU_tanh(mlp.0(modulate(LN(h), sh2, sc2))))
//! out   = final_layer.linear(modulate(LN(h), sh, sc))
//! ```
//! All adaLN modulations of all blocks are one GEMM (weights concatenated at
//! load); the time MLP runs once per call over every evaluation's time.

use crate::gpu::{gemm, Dispatch, Gpu, Kernel};
use crate::weights::{Expected, ModelFile};
use crate::{Error, Result};
use serde::{Deserialize, Serialize};

pub use super::cd_mlp::pad4;

const LN_EPS: f32 = 1e-6;
const BIAS: u32 = 0;
const MISH: u32 = 3;
const SILU: u32 = 4;
const GELU_TANH: u32 = 5;
const RELU: u32 = 6;
const LEAKY_RELU: u32 = 7;
const SILU_OF_MISH: u32 = 8;

#[derive(Clone, Copy, Debug, Serialize, Deserialize, PartialEq, Eq)]
pub enum DitClass {
    DiT1d,
}

/// `timestep_emb_type`.
#[derive(Clone, Copy, Debug, Serialize, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "lowercase")]
pub enum TimeEmbedding {
    /// `FourierEmbedding(emb_dim)`: `freqs` (emb/8), [cos, sin], then an MLP.
    Fourier,
    /// `PositionalEmbedding(emb_dim)`: [cos, sin] of t f_j, no parameters.
    Positional,
}

impl TimeEmbedding {
    /// Why a `width`-wide embedding of this kind cannot be built, if it
    /// cannot: fourier's [cos, sin] of width / 8 freqs feed a Linear of
    /// width / 4 inputs (so width % 8 < 4, as upstream's shapes require),
    /// positional's halves are width / 2.
    pub fn check_width(self, name: &str, width: usize) -> Option<String> {
        match self {
            TimeEmbedding::Fourier if width < 8 || width % 8 >= 4 => Some(format!(
                "{name} {width}: the fourier embedding needs at least 8 with {name} % 8 < 4 \
                 (its 2 x ({name} / 8) features feed a Linear of {name} / 4 inputs)"
            )),
            TimeEmbedding::Positional if !width.is_multiple_of(2) => Some(format!(
                "{name} {width} must be even for the positional embedding"
            )),
            _ => None,
        }
    }
}

/// The condition network in front of the backbone.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(tag = "class", deny_unknown_fields)]
pub enum ConditionConfig {
    /// `MLPCondition(in_dim, out_dim = emb_dim, hidden_dims, act)`.
    #[serde(rename = "MLPCondition")]
    Mlp {
        in_dim: usize,
        hidden_dims: Vec<usize>,
        /// `SiLU`, `ReLU`, `LeakyReLU` or `Mish`.
        act: String,
    },
    /// `IdentityCondition`: the condition is the embedding (emb_dim values).
    #[serde(rename = "IdentityCondition")]
    Identity,
}

impl ConditionConfig {
    /// What upstream's MLPCondition needs of its sizes and activation.
    pub fn check(&self) -> Vec<String> {
        let mut bad = Vec::new();
        if let ConditionConfig::Mlp {
            in_dim,
            hidden_dims,
            act,
        } = self
        {
            if *in_dim == 0 || hidden_dims.contains(&0) {
                bad.push("MLPCondition in_dim and hidden_dims must be positive".into());
            }
            if let Err(e) = activation(act) {
                bad.push(e);
            }
        }
        bad
    }
}

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Dit1dConfig {
    pub class: DitClass,
    pub in_dim: usize,
    pub emb_dim: usize,
    pub d_model: usize,
    pub n_heads: usize,
    pub depth: usize,
    /// Tokens per sample (the trajectory or action horizon).
    pub horizon: usize,
    pub timestep_emb_type: TimeEmbedding,
    /// None: unconditional (the backbone adds zeros).
    #[serde(default)]
    pub condition: Option<ConditionConfig>,
}

/// Largest size of any dimension: far past any pipeline, small enough that
/// no product of them overflows.
pub const MAX_DIM: usize = 1 << 16;

/// Longest horizon the attention kernel holds (attention.wgsl's MAX_TOKENS).
pub const MAX_HORIZON: usize = 128;

pub fn activation(name: &str) -> std::result::Result<u32, String> {
    match name {
        "SiLU" => Ok(SILU),
        "ReLU" => Ok(RELU),
        "LeakyReLU" => Ok(LEAKY_RELU),
        "Mish" => Ok(MISH),
        _ => Err(format!(
            "condition act {name:?}: expected SiLU, ReLU, LeakyReLU or Mish"
        )),
    }
}

impl Dit1dConfig {
    /// Values per sample: horizon x in_dim.
    pub fn per(&self) -> usize {
        self.horizon.saturating_mul(self.in_dim)
    }

    /// Values of one sample's condition input (0: unconditional).
    pub fn cond_dim(&self) -> usize {
        match &self.condition {
            None => 0,
            Some(ConditionConfig::Mlp { in_dim, .. }) => *in_dim,
            Some(ConditionConfig::Identity) => self.emb_dim,
        }
    }

    pub fn validate(&self) -> std::result::Result<(), String> {
        let mut bad = Vec::new();
        for (name, v) in [
            ("in_dim", self.in_dim),
            ("emb_dim", self.emb_dim),
            ("d_model", self.d_model),
            ("n_heads", self.n_heads),
            ("horizon", self.horizon),
        ] {
            // The cap keeps every size computed from these (6 d, 4 d, ...) in range.
            if v == 0 || v > MAX_DIM {
                bad.push(format!("{name} {v}: expected 1 to {MAX_DIM}"));
            }
        }
        if self.n_heads > 0 && !self.d_model.is_multiple_of(self.n_heads) {
            bad.push(format!(
                "d_model {} must be a multiple of n_heads {}",
                self.d_model, self.n_heads
            ));
        }
        if !self.d_model.is_multiple_of(2) {
            bad.push(format!(
                "d_model {} must be even (the sinusoidal position table halves it)",
                self.d_model
            ));
        }
        bad.extend(self.timestep_emb_type.check_width("emb_dim", self.emb_dim));
        if self.horizon > MAX_HORIZON {
            bad.push(format!(
                "horizon {} exceeds the attention kernel's {MAX_HORIZON} tokens",
                self.horizon
            ));
        }
        if let Some(c) = &self.condition {
            bad.extend(c.check());
        }
        if bad.is_empty() {
            Ok(())
        } else {
            Err(bad.join("; "))
        }
    }

    /// Width of the time features the first time-MLP layer reads.
    fn time_features(&self) -> usize {
        match self.timestep_emb_type {
            TimeEmbedding::Fourier => self.emb_dim / 4,
            TimeEmbedding::Positional => self.emb_dim,
        }
    }

    /// Every linear layer: (checkpoint name, out, in).
    fn linears(&self) -> Vec<(String, usize, usize)> {
        let (e, d) = (self.emb_dim, self.d_model);
        let mut l = Vec::new();
        if self.timestep_emb_type == TimeEmbedding::Fourier {
            l.push(("diffusion.map_noise.mlp.0".to_string(), e, e / 4));
            l.push(("diffusion.map_noise.mlp.2".to_string(), e, e));
        }
        if let Some(ConditionConfig::Mlp {
            in_dim,
            hidden_dims,
            ..
        }) = &self.condition
        {
            let mut k = *in_dim;
            for (i, &h) in hidden_dims.iter().enumerate() {
                l.push((format!("condition.mlp.mlp.{i}.0"), h, k));
                k = h;
            }
            l.push((format!("condition.mlp.mlp.{}", hidden_dims.len()), e, k));
        }
        l.push(("diffusion.map_emb.0".into(), d, e));
        l.push(("diffusion.map_emb.2".into(), d, d));
        l.push(("diffusion.x_proj".into(), d, self.in_dim));
        for i in 0..self.depth {
            let b = format!("diffusion.blocks.{i}");
            l.push((format!("{b}.adaLN_modulation.1"), 6 * d, d));
            l.push((format!("{b}.attn.out_proj"), d, d));
            l.push((format!("{b}.mlp.0"), 4 * d, d));
            l.push((format!("{b}.mlp.3"), d, 4 * d));
        }
        l.push(("diffusion.final_layer.adaLN_modulation.1".into(), 2 * d, d));
        l.push(("diffusion.final_layer.linear".into(), self.in_dim, d));
        l
    }

    pub fn expected_tensors(&self) -> Vec<Expected> {
        let mut e = Vec::new();
        for (name, n, k) in self.linears() {
            e.push(Expected::required(format!("{name}.weight"), &[n, k]));
            e.push(Expected::required(format!("{name}.bias"), &[n]));
        }
        let d = self.d_model;
        for i in 0..self.depth {
            let b = format!("diffusion.blocks.{i}.attn");
            e.push(Expected::required(
                format!("{b}.in_proj_weight"),
                &[3 * d, d],
            ));
            e.push(Expected::required(format!("{b}.in_proj_bias"), &[3 * d]));
        }
        if self.timestep_emb_type == TimeEmbedding::Fourier {
            e.push(Expected::required(
                "diffusion.map_noise.freqs",
                &[self.emb_dim / 8],
            ));
        }
        e
    }

    /// Modulation columns: (6 blocks + 2) x d.
    fn mod_cols(&self) -> usize {
        (6 * self.depth + 2) * self.d_model
    }
}

pub use crate::cd::sde::NetTime;

/// `map_noise`'s frequencies for a time embedding `emb_dim` wide: f32(2 pi
/// freqs) with `freqs` the checkpoint's `diffusion.map_noise.freqs`
/// (fourier), or `(1 / 10000) ** (arange(half) / half)` in f32 (positional).
pub fn time_freqs(kind: TimeEmbedding, emb_dim: usize, file: &ModelFile) -> Result<Vec<f32>> {
    Ok(match kind {
        TimeEmbedding::Fourier => {
            // (2 * np.pi * freqs): the Python float meets an f32 tensor.
            let two_pi = (2.0 * std::f64::consts::PI) as f32;
            file.get("diffusion.map_noise.freqs")?
                .data
                .iter()
                .map(|&f| two_pi * f)
                .collect()
        }
        TimeEmbedding::Positional => {
            let half = emb_dim / 2;
            (0..half)
                .map(|j| {
                    let x = j as f32 / half as f32;
                    (1e-4f32 as f64).powf(x as f64) as f32
                })
                .collect()
        }
    })
}

/// `[cos(t f), sin(t f)]` for the frequencies `freqs`, zero-padded to a
/// multiple of 4 (host: f32 products, trig correctly rounded; spec §7.6).
/// Integer t meets `freqs.to(int64)`: truncated frequencies, exact products.
pub fn time_features(freqs: &[f32], t: NetTime) -> Vec<f32> {
    let half = freqs.len();
    let mut v = vec![0.0f32; pad4(2 * half)];
    for (j, &w) in freqs.iter().enumerate() {
        let arg = match t {
            // The int product is exact in f32 for any step count a schedule holds.
            NetTime::Int(k) => (k * (w.trunc() as i64)) as f32,
            NetTime::Float(t) => t * w,
        };
        v[j] = (arg as f64).cos() as f32;
        v[half + j] = (arg as f64).sin() as f32;
    }
    v
}

/// The activation buffers.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Buf {
    /// [rows x horizon, in]: x (written by the sampler step).
    In,
    /// [evals, features], then the time MLP's hidden and output rows.
    TimeFeatures,
    TimeHidden,
    Time,
    /// [samples, cond_dim] and the condition MLP's hidden layers.
    CondIn,
    CondHidden(usize),
    /// [rows, emb]: the condition embedding (zeros on the unconditional half).
    Cond,
    Emb,
    E1,
    SiluEmb,
    Mods,
    A,
    H0,
    H1,
    H2,
    Qkv,
    Att,
    Inner,
    Out,
    /// [horizon, d]: the position table (a weight).
    Pe,
}

use crate::gpu::gemm::Linear;

/// What a dispatch is, besides its bind group.
enum Op {
    Linear {
        lin: Linear,
        src: Buf,
        dst: Buf,
        epilogue: u32,
    },
    /// dit.wgsl (modes: 0 modulate, 1 gate, 2 add).
    Dit {
        src: Buf,
        table: Buf,
        dst: Buf,
    },
    Attention {
        src: Buf,
        dst: Buf,
    },
}

pub type DitBuffers = super::Buffers<Buf>;

pub struct Dit1d {
    pub cfg: Dit1dConfig,
    /// Time MLP (fourier), condition MLP, then the per-evaluation ops.
    time_ops: Vec<Op>,
    cond_ops: Vec<Op>,
    eval_ops: Vec<Op>,
    /// f32(2 pi freqs) (fourier) or the positional frequencies.
    freqs: Vec<f32>,
    pe: wgpu::Buffer,
    /// The 8-lane subgroup attention kernels run here (up to 16 / 32 tokens).
    attention_sg8: bool,
    attention_sg8x32: bool,
}

impl Dit1d {
    pub fn load(gpu: &Gpu, file: &ModelFile, cfg: Dit1dConfig) -> Result<Self> {
        cfg.validate().map_err(|reason| Error::BadMetadata {
            path: file.path.clone(),
            reason,
        })?;
        let get = |n: &str| -> Result<&[f32]> { Ok(&file.get(n)?.data) };
        let (d, e) = (cfg.d_model, cfg.emb_dim);
        let lin = |name: &str, n: usize, k: usize| -> Result<Linear> {
            Linear::upload(
                gpu,
                name,
                get(&format!("{name}.weight"))?,
                get(&format!("{name}.bias"))?,
                n,
                k,
            )
        };
        let linear = |name: &str, n, k, src, dst, epilogue| -> Result<Op> {
            Ok(Op::Linear {
                lin: lin(name, n, k)?,
                src,
                dst,
                epilogue,
            })
        };

        let mut time_ops = Vec::new();
        if cfg.timestep_emb_type == TimeEmbedding::Fourier {
            time_ops.push(linear(
                "diffusion.map_noise.mlp.0",
                e,
                e / 4,
                Buf::TimeFeatures,
                Buf::TimeHidden,
                MISH,
            )?);
            time_ops.push(linear(
                "diffusion.map_noise.mlp.2",
                e,
                e,
                Buf::TimeHidden,
                Buf::Time,
                BIAS,
            )?);
        }
        let freqs = time_freqs(cfg.timestep_emb_type, e, file)?;

        let mut cond_ops = Vec::new();
        if let Some(ConditionConfig::Mlp {
            in_dim,
            hidden_dims,
            act,
        }) = &cfg.condition
        {
            let act = activation(act).expect("validated");
            let mut k = *in_dim;
            let mut src = Buf::CondIn;
            for (i, &h) in hidden_dims.iter().enumerate() {
                let name = format!("condition.mlp.mlp.{i}.0");
                cond_ops.push(linear(&name, h, k, src, Buf::CondHidden(i), act)?);
                src = Buf::CondHidden(i);
                k = h;
            }
            let name = format!("condition.mlp.mlp.{}", hidden_dims.len());
            cond_ops.push(linear(&name, e, k, src, Buf::Cond, BIAS)?);
        }

        // The per-evaluation chain, in order (encode() gives each its params).
        let mut ops = vec![
            Op::Dit {
                src: Buf::Cond,
                table: Buf::Time,
                dst: Buf::Emb,
            },
            linear("diffusion.map_emb.0", d, e, Buf::Emb, Buf::E1, MISH)?,
            linear(
                "diffusion.map_emb.2",
                d,
                d,
                Buf::E1,
                Buf::SiluEmb,
                SILU_OF_MISH,
            )?,
        ];
        // All modulations: blocks' (6d each) then the final layer's (2d).
        let mut mw = Vec::with_capacity(cfg.mod_cols() * d);
        let mut mb = Vec::with_capacity(cfg.mod_cols());
        for i in 0..=cfg.depth {
            let name = if i < cfg.depth {
                format!("diffusion.blocks.{i}.adaLN_modulation.1")
            } else {
                "diffusion.final_layer.adaLN_modulation.1".into()
            };
            mw.extend_from_slice(get(&format!("{name}.weight"))?);
            mb.extend_from_slice(get(&format!("{name}.bias"))?);
        }
        ops.push(Op::Linear {
            lin: Linear::upload(gpu, "adaLN_modulation (all)", &mw, &mb, cfg.mod_cols(), d)?,
            src: Buf::SiluEmb,
            dst: Buf::Mods,
            epilogue: BIAS,
        });
        ops.push(linear(
            "diffusion.x_proj",
            d,
            cfg.in_dim,
            Buf::In,
            Buf::A,
            BIAS,
        )?);
        ops.push(Op::Dit {
            src: Buf::A,
            table: Buf::Pe,
            dst: Buf::H0,
        });
        let (mut cur, mut other) = (Buf::H0, Buf::H1);
        for i in 0..cfg.depth {
            let b = format!("diffusion.blocks.{i}");
            ops.push(Op::Dit {
                src: cur,
                table: Buf::Mods,
                dst: other,
            });
            ops.push(Op::Linear {
                lin: Linear::upload(
                    gpu,
                    &format!("{b}.attn.in_proj"),
                    get(&format!("{b}.attn.in_proj_weight"))?,
                    get(&format!("{b}.attn.in_proj_bias"))?,
                    3 * d,
                    d,
                )?,
                src: other,
                dst: Buf::Qkv,
                epilogue: BIAS,
            });
            ops.push(Op::Attention {
                src: Buf::Qkv,
                dst: Buf::Att,
            });
            ops.push(linear(
                &format!("{b}.attn.out_proj"),
                d,
                d,
                Buf::Att,
                Buf::A,
                BIAS,
            )?);
            ops.push(Op::Dit {
                src: Buf::A,
                table: Buf::Mods,
                dst: other,
            });
            ops.push(Op::Dit {
                src: other,
                table: Buf::Mods,
                dst: Buf::H2,
            });
            ops.push(linear(
                &format!("{b}.mlp.0"),
                4 * d,
                d,
                Buf::H2,
                Buf::Inner,
                GELU_TANH,
            )?);
            ops.push(linear(
                &format!("{b}.mlp.3"),
                d,
                4 * d,
                Buf::Inner,
                Buf::A,
                BIAS,
            )?);
            ops.push(Op::Dit {
                src: Buf::A,
                table: Buf::Mods,
                dst: other,
            });
            std::mem::swap(&mut cur, &mut other);
        }
        ops.push(Op::Dit {
            src: cur,
            table: Buf::Mods,
            dst: Buf::H2,
        });
        ops.push(linear(
            "diffusion.final_layer.linear",
            cfg.in_dim,
            d,
            Buf::H2,
            Buf::Out,
            BIAS,
        )?);

        // SinusoidalEmbedding(d) at int64 positions: frequencies truncate to
        // [1, 0, ...], so pe[p] = [sin p, 0.., cos p, 1..] (spec §1).
        let (half, dp) = (d / 2, pad4(d));
        let mut pe = vec![0.0f32; cfg.horizon * dp];
        for p in 0..cfg.horizon {
            let row = &mut pe[p * dp..p * dp + d];
            row[0] = (p as f32 as f64).sin() as f32;
            for v in &mut row[half..] {
                *v = 1.0;
            }
            row[half] = (p as f32 as f64).cos() as f32;
        }
        let pe = gpu.upload_weights("dit position table", &pe)?;
        Ok(Dit1d {
            cfg,
            time_ops,
            cond_ops,
            eval_ops: ops,
            freqs,
            pe,
            attention_sg8: gpu.has_variant(Kernel::Attention, crate::gpu::kernels::ATTENTION_SG8),
            attention_sg8x32: gpu
                .has_variant(Kernel::Attention, crate::gpu::kernels::ATTENTION_SG8X32),
        })
    }

    /// The time features of one evaluation, `pad4(features)` wide.
    pub fn time_features(&self, t: NetTime) -> Vec<f32> {
        time_features(&self.freqs, t)
    }

    fn dims(&self, b: Buf) -> usize {
        let c = &self.cfg;
        let (d, e) = (c.d_model, c.emb_dim);
        pad4(match b {
            Buf::In | Buf::Out => c.in_dim,
            Buf::TimeFeatures => c.time_features(),
            Buf::TimeHidden | Buf::Time | Buf::Cond | Buf::Emb => e,
            Buf::CondIn => c.cond_dim().max(1),
            Buf::CondHidden(i) => match &c.condition {
                Some(ConditionConfig::Mlp { hidden_dims, .. }) => hidden_dims[i],
                _ => 1,
            },
            Buf::E1 | Buf::SiluEmb | Buf::A | Buf::H0 | Buf::H1 | Buf::H2 | Buf::Att | Buf::Pe => d,
            Buf::Mods => c.mod_cols(),
            Buf::Qkv => 3 * d,
            Buf::Inner => 4 * d,
        })
    }

    /// Rows of buffer `b` for `rows` network rows (samples x CFG halves) and
    /// `evals` evaluations.
    fn rows_of(&self, b: Buf, rows: usize, evals: usize) -> usize {
        match b {
            Buf::TimeFeatures | Buf::TimeHidden | Buf::Time => evals.max(1),
            Buf::CondIn | Buf::CondHidden(_) | Buf::Cond | Buf::Emb | Buf::E1 | Buf::SiluEmb => {
                rows
            }
            Buf::Mods => rows,
            Buf::Pe => self.cfg.horizon,
            _ => rows * self.cfg.horizon,
        }
    }

    fn all_bufs(&self) -> Vec<Buf> {
        let mut v = vec![
            Buf::In,
            Buf::TimeFeatures,
            Buf::TimeHidden,
            Buf::Time,
            Buf::CondIn,
            Buf::Cond,
            Buf::Emb,
            Buf::E1,
            Buf::SiluEmb,
            Buf::Mods,
            Buf::A,
            Buf::H0,
            Buf::H1,
            Buf::H2,
            Buf::Qkv,
            Buf::Att,
            Buf::Inner,
            Buf::Out,
        ];
        if let Some(ConditionConfig::Mlp { hidden_dims, .. }) = &self.cfg.condition {
            v.extend((0..hidden_dims.len()).map(Buf::CondHidden));
        }
        v
    }

    /// Bytes of the largest single buffer, for the binding-size check.
    pub fn largest_buffer(&self, rows: usize, evals: usize) -> u64 {
        self.all_bufs()
            .into_iter()
            .map(|b| (self.rows_of(b, rows, evals) * self.dims(b) * 4) as u64)
            .max()
            .unwrap_or(0)
    }

    pub fn buffers(&self, gpu: &Gpu, rows: usize, evals: usize) -> DitBuffers {
        let bufs = self
            .all_bufs()
            .into_iter()
            .map(|b| {
                let bytes = (self.rows_of(b, rows, evals) * self.dims(b) * 4) as u64;
                (b, gpu.storage("dit activations", bytes))
            })
            .collect();
        DitBuffers::new(bufs)
    }

    fn buf<'a>(&'a self, bufs: &'a DitBuffers, b: Buf) -> &'a wgpu::Buffer {
        if b == Buf::Pe {
            &self.pe
        } else {
            bufs.get(b)
        }
    }

    fn ops(&self) -> impl Iterator<Item = &Op> {
        self.time_ops
            .iter()
            .chain(&self.cond_ops)
            .chain(&self.eval_ops)
    }

    /// One bind group per op (time MLP, condition MLP, evaluation),
    /// appended; returns the first's index.
    pub fn bind(
        &self,
        gpu: &Gpu,
        params: &wgpu::Buffer,
        bufs: &DitBuffers,
        out: &mut Vec<wgpu::BindGroup>,
    ) -> usize {
        let first = out.len();
        for op in self.ops() {
            out.push(match op {
                Op::Linear { lin, src, dst, .. } => gpu.bind(
                    Kernel::Linear,
                    params,
                    &[
                        self.buf(bufs, *src),
                        &lin.weight,
                        &lin.bias,
                        self.buf(bufs, *dst),
                    ],
                ),
                Op::Dit { src, table, dst } => gpu.bind(
                    Kernel::Dit,
                    params,
                    &[
                        self.buf(bufs, *src),
                        self.buf(bufs, *table),
                        self.buf(bufs, *dst),
                    ],
                ),
                Op::Attention { src, dst } => gpu.bind(
                    Kernel::Attention,
                    params,
                    &[self.buf(bufs, *src), self.buf(bufs, *dst)],
                ),
            });
        }
        first
    }

    pub fn dispatches_per_eval(&self) -> usize {
        self.eval_ops.len()
    }

    /// The per-call start: the time MLP over `evals` feature rows (written
    /// to `TimeFeatures` by the host) and the condition MLP over the
    /// `samples` conditional rows of `CondIn`.
    pub fn encode_start(
        &self,
        caps: &gemm::GemmCaps,
        first_bg: usize,
        evals: usize,
        samples: usize,
        conditional: bool,
        out: &mut Vec<Dispatch>,
    ) {
        let mut bg = first_bg;
        for op in &self.time_ops {
            if let Op::Linear { lin, epilogue, .. } = op {
                out.push(lin.dispatch(caps, bg, evals, *epilogue));
            }
            bg += 1;
        }
        for op in &self.cond_ops {
            if let Op::Linear { lin, epilogue, .. } = op {
                if conditional {
                    out.push(lin.dispatch(caps, bg, samples, *epilogue));
                }
            }
            bg += 1;
        }
    }

    /// The dispatches of one evaluation (`eval`: its time row) over `rows`
    /// network rows of `In`, writing the prediction to `Out`.
    pub fn encode(
        &self,
        caps: &gemm::GemmCaps,
        first_bg: usize,
        rows: usize,
        eval: usize,
        out: &mut Vec<Dispatch>,
    ) {
        let c = &self.cfg;
        let (d, t) = (c.d_model, c.horizon);
        let bg0 = first_bg + self.time_ops.len() + self.cond_ops.len();
        let ld_mods = pad4(c.mod_cols()) as u32;
        let dit = |bg: usize, words: [u32; 10], eps: f32, invocations: u64| {
            let mut w = words.to_vec();
            w.push(eps.to_bits());
            Dispatch::new(Kernel::Dit, bg, &w, invocations)
        };
        // Modulation column of chunk `j` (0..6) of block `i` (depth: final).
        let col = |i: usize, j: usize| ((6 * i + j) * d) as u32;
        let (rt, pd) = ((rows * t) as u32, pad4(d) as u32);
        let mut block = 0;
        let mut stage = 0;
        for (n, op) in self.eval_ops.iter().enumerate() {
            let bg = bg0 + n;
            match op {
                Op::Linear {
                    lin, src, epilogue, ..
                } => {
                    let m = match src {
                        Buf::Emb | Buf::E1 | Buf::SiluEmb => rows,
                        _ => rows * t,
                    };
                    out.push(lin.dispatch(caps, bg, m, *epilogue));
                }
                Op::Attention { .. } => {
                    let hs = d / c.n_heads;
                    let mut a = Dispatch::new(
                        Kernel::Attention,
                        bg,
                        &[
                            rows as u32,
                            t as u32,
                            c.n_heads as u32,
                            hs as u32,
                            pad4(3 * d) as u32,
                            pd,
                            d as u32,
                            ((1.0 / (hs as f64).sqrt()) as f32).to_bits(),
                            1,
                        ],
                        (rows * c.n_heads * t) as u64,
                    );
                    // One (row, head) per 8-lane subgroup, up to 16 or 32 tokens.
                    use crate::gpu::kernels as k;
                    let variant = if t <= k::ATTENTION_SG8_TOKENS && self.attention_sg8 {
                        Some(k::ATTENTION_SG8)
                    } else if t <= k::ATTENTION_SG8X32_TOKENS && self.attention_sg8x32 {
                        Some(k::ATTENTION_SG8X32)
                    } else {
                        None
                    };
                    if let Some(v) = variant {
                        a.variant = v;
                        a.invocations = (rows * c.n_heads * 8) as u64;
                    }
                    out.push(a);
                }
                Op::Dit { src, table, .. } => {
                    let pe = pad4(c.emb_dim) as u32;
                    out.push(match (src, table) {
                        // emb = time row `eval` + cond.
                        (Buf::Cond, Buf::Time) => dit(
                            bg,
                            [
                                2,
                                rows as u32,
                                c.emb_dim as u32,
                                pe,
                                pe,
                                1,
                                pe,
                                0,
                                0,
                                eval as u32 * pe,
                            ],
                            0.0,
                            (rows * c.emb_dim) as u64,
                        ),
                        (Buf::A, Buf::Pe) => dit(
                            bg,
                            [2, rt, d as u32, pd, pd, t as u32, pd, 0, 0, 0],
                            0.0,
                            (rows * t * d) as u64,
                        ),
                        // In a block: modulate 1, gate 1, modulate 2, gate 2;
                        // after the blocks, the final modulation.
                        _ => {
                            let (mode, a, b) = if block == c.depth {
                                (0, col(block, 0), col(block, 1))
                            } else {
                                match stage {
                                    0 => (0, col(block, 0), col(block, 1)),
                                    1 => (1, col(block, 2), 0),
                                    2 => (0, col(block, 3), col(block, 4)),
                                    _ => (1, col(block, 5), 0),
                                }
                            };
                            let invocations = if mode == 0 {
                                rt as u64
                            } else {
                                (rt * d as u32) as u64
                            };
                            let w = [mode, rt, d as u32, pd, pd, t as u32, ld_mods, a, b, 0];
                            if block < c.depth {
                                stage += 1;
                                if stage == 4 {
                                    stage = 0;
                                    block += 1;
                                }
                            }
                            dit(bg, w, LN_EPS, invocations)
                        }
                    });
                }
            }
        }
    }
}
