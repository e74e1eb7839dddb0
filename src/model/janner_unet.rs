//! CleanDiffuser `JannerUNet1d` (cleandiffuser/nn_diffusion/jannerunet.py;
//! docs/cleandiffuser.md §2.6): Janner et al.'s Diffuser U-Net as
//! CleanDiffuser's Diffuser, AdaptDiffuser and Veteran pipelines build it.
//!
//! ```text
//! x: (B, H, in) -> permute -> (B, in, H)
//! emb = map_emb(map_noise(t) + cond)        Linear(e, 4m) Mish Linear(4m, m)
//! each ResidualBlock(in, out):
//!   h = Mish(GN(conv1 x)) + emb_mlp(emb)    emb_mlp = Mish, Linear(m, out)
//!   y = Mish(GN(conv2 h)) + residual_conv(x)
//! the U-Net of model::unet1d over widths [in] + model_dim cumprod(dim_mult),
//! final_conv (kernel 5 whatever kernel_size), permute back.
//! ```
//!
//! The condition (None, `IdentityCondition` or `MLPCondition`, as DiT1d's)
//! enters before `map_emb`, so `emb` depends on both the time and the row:
//! per evaluation, a broadcast add (dit.wgsl mode 2) of the evaluation's time
//! row onto the condition rows, `map_emb` as two GEMMs (the second's Mish
//! epilogue gives the `Mish(emb)` every block's `emb_mlp` reads), then the
//! trunk (one GEMM for every block's `emb_mlp`, the convs and GroupNorms)
//! between two permutes. `norm_type="layernorm"` and `attention=True` (both
//! off in every pipeline) are not supported.

use super::dit1d::{self, pad4, ConditionConfig, TimeEmbedding};
use super::unet1d::{
    check_cleandiffuser_shape, cumprod_widths, Groups, Naming, TrunkBuffers, Unet1d, Unet1dSpec,
    MAX_WIDTH,
};
use crate::cd::sde::NetTime;
use crate::gpu::gemm::{GemmCaps, Linear};
use crate::gpu::{Dispatch, Gpu, Kernel};
use crate::weights::{Expected, ModelFile};
use crate::{Error, Result};
use serde::{Deserialize, Serialize};

const BIAS: u32 = 0;
const MISH: u32 = 3;

#[derive(Clone, Copy, Debug, Serialize, Deserialize, PartialEq, Eq)]
pub enum JannerClass {
    JannerUNet1d,
}

/// `JannerUNet1d(in_dim, model_dim, emb_dim, kernel_size, dim_mult,
/// norm_type="groupnorm", attention=False, timestep_emb_type)`, the
/// horizon, and the condition net in front.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct JannerUnet1dConfig {
    pub class: JannerClass,
    pub in_dim: usize,
    pub model_dim: usize,
    pub emb_dim: usize,
    pub kernel_size: usize,
    pub dim_mult: Vec<usize>,
    /// Trajectory length (a power of 2, as upstream asserts).
    pub horizon: usize,
    pub timestep_emb_type: TimeEmbedding,
    /// None: unconditional (the backbone adds zeros).
    #[serde(default)]
    pub condition: Option<ConditionConfig>,
}

/// final_conv's first conv has 5 taps whatever `kernel_size` is.
const FINAL_KERNEL: usize = 5;

impl JannerUnet1dConfig {
    pub fn per(&self) -> usize {
        self.horizon.saturating_mul(self.in_dim)
    }

    pub fn cond_dim(&self) -> usize {
        match &self.condition {
            None => 0,
            Some(ConditionConfig::Mlp { in_dim, .. }) => *in_dim,
            Some(ConditionConfig::Identity) => self.emb_dim,
        }
    }

    /// `[in_dim] + [model_dim * m for m in cumprod(dim_mult)]`.
    pub fn widths(&self) -> Vec<usize> {
        cumprod_widths(self.in_dim, self.model_dim, &self.dim_mult)
    }

    pub fn spec(&self) -> Unet1dSpec {
        Unet1dSpec {
            prefix: "diffusion.",
            naming: Naming::CdJanner,
            widths: self.widths(),
            horizon: self.horizon,
            kernel: self.kernel_size,
            final_kernel: FINAL_KERNEL,
            cond_in: self.model_dim,
            gather: None,
            film: false,
            groups: Groups::MinChannels4,
        }
    }

    pub fn validate(&self) -> std::result::Result<(), String> {
        let mut bad = Vec::new();
        for (name, v) in [
            ("in_dim", self.in_dim),
            ("model_dim", self.model_dim),
            ("emb_dim", self.emb_dim),
            ("horizon", self.horizon),
        ] {
            if v == 0 || v > MAX_WIDTH {
                bad.push(format!("{name} {v}: expected 1 to {MAX_WIDTH}"));
            }
        }
        bad.extend(check_cleandiffuser_shape(
            self.horizon,
            &self.dim_mult,
            "JannerUNet1d asserts it",
        ));
        bad.extend(self.timestep_emb_type.check_width("emb_dim", self.emb_dim));
        if let Some(c) = &self.condition {
            bad.extend(c.check());
        }
        if bad.is_empty() {
            bad = self.spec().validate();
        }
        if bad.is_empty() {
            Ok(())
        } else {
            Err(bad.join("; "))
        }
    }

    /// The linear layers outside the trunk: (checkpoint name, out, in).
    fn linears(&self) -> Vec<(String, usize, usize)> {
        let (e, m) = (self.emb_dim, self.model_dim);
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
        l.push(("diffusion.map_emb.0".into(), 4 * m, e));
        l.push(("diffusion.map_emb.2".into(), m, 4 * m));
        l
    }

    pub fn expected_tensors(&self) -> Vec<Expected> {
        let mut e = Vec::new();
        for (name, n, k) in self.linears() {
            e.push(Expected::required(format!("{name}.weight"), &[n, k]));
            e.push(Expected::required(format!("{name}.bias"), &[n]));
        }
        if self.timestep_emb_type == TimeEmbedding::Fourier {
            e.push(Expected::required(
                "diffusion.map_noise.freqs",
                &[self.emb_dim / 8],
            ));
        }
        e.extend(self.spec().expected_tensors());
        e
    }
}

/// The per-plan buffers.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Buf {
    /// [rows x horizon, in]: x and the prediction, token-major.
    In,
    Out,
    /// [evals, features], fourier's hidden rows, then map_noise(t) rows.
    TimeFeatures,
    TimeHidden,
    Time,
    /// [rows, cond_dim], the condition MLP's hidden rows, and the condition
    /// embedding (zeros on the unconditional half).
    CondIn,
    CondHidden(usize),
    Cond,
    /// map_noise(t) + cond, and map_emb's hidden rows.
    Emb,
    MapHidden,
    /// The trunk's arena (then x channels-first), E (Mish(emb)) and TB.
    Arena,
    E,
    Tb,
    /// The trunk's GEMM convolutions' im2col rows and outputs.
    Cols,
    ConvOut,
}

pub type JannerBuffers = super::Buffers<Buf>;

type LinearOp = (Linear, Buf, Buf, u32);

pub struct JannerUnet1d {
    pub cfg: JannerUnet1dConfig,
    pub trunk: Unet1d,
    freqs: Vec<f32>,
    time_ops: Vec<LinearOp>,
    cond_ops: Vec<LinearOp>,
    map_emb: [LinearOp; 2],
}

impl JannerUnet1d {
    pub fn load(gpu: &Gpu, file: &ModelFile, cfg: JannerUnet1dConfig) -> Result<Self> {
        cfg.validate().map_err(|reason| Error::BadMetadata {
            path: file.path.clone(),
            reason,
        })?;
        let lin = |name: &str, n: usize, k: usize| -> Result<Linear> {
            Linear::upload(
                gpu,
                name,
                &file.get(&format!("{name}.weight"))?.data,
                &file.get(&format!("{name}.bias"))?.data,
                n,
                k,
            )
        };
        let (e, m) = (cfg.emb_dim, cfg.model_dim);
        let mut time_ops = Vec::new();
        if cfg.timestep_emb_type == TimeEmbedding::Fourier {
            let l0 = lin("diffusion.map_noise.mlp.0", e, e / 4)?;
            time_ops.push((l0, Buf::TimeFeatures, Buf::TimeHidden, MISH));
            let l2 = lin("diffusion.map_noise.mlp.2", e, e)?;
            time_ops.push((l2, Buf::TimeHidden, Buf::Time, BIAS));
        }
        let mut cond_ops = Vec::new();
        if let Some(ConditionConfig::Mlp {
            in_dim,
            hidden_dims,
            act,
        }) = &cfg.condition
        {
            let act = dit1d::activation(act).expect("validated");
            let (mut k, mut src) = (*in_dim, Buf::CondIn);
            for (i, &h) in hidden_dims.iter().enumerate() {
                let l = lin(&format!("condition.mlp.mlp.{i}.0"), h, k)?;
                cond_ops.push((l, src, Buf::CondHidden(i), act));
                (k, src) = (h, Buf::CondHidden(i));
            }
            let l = lin(&format!("condition.mlp.mlp.{}", hidden_dims.len()), e, k)?;
            cond_ops.push((l, src, Buf::Cond, BIAS));
        }
        let map_emb = [
            (
                lin("diffusion.map_emb.0", 4 * m, e)?,
                Buf::Emb,
                Buf::MapHidden,
                MISH,
            ),
            // Mish(emb): every block's emb_mlp starts with Mish.
            (
                lin("diffusion.map_emb.2", m, 4 * m)?,
                Buf::MapHidden,
                Buf::E,
                MISH,
            ),
        ];
        Ok(JannerUnet1d {
            freqs: dit1d::time_freqs(cfg.timestep_emb_type, e, file)?,
            trunk: Unet1d::load(gpu, file, cfg.spec())?,
            time_ops,
            cond_ops,
            map_emb,
            cfg,
        })
    }

    /// The time features of one evaluation, `pad4(features)` wide.
    pub fn time_features(&self, t: NetTime) -> Vec<f32> {
        dit1d::time_features(&self.freqs, t)
    }

    /// Where the host writes an evaluation's time rows: the embedding itself
    /// (positional) or the fourier MLP's input.
    pub fn time_target(&self) -> Buf {
        match self.cfg.timestep_emb_type {
            TimeEmbedding::Fourier => Buf::TimeFeatures,
            TimeEmbedding::Positional => Buf::Time,
        }
    }

    fn all_bufs(&self) -> Vec<Buf> {
        let mut v = vec![
            Buf::In,
            Buf::Out,
            Buf::TimeFeatures,
            Buf::TimeHidden,
            Buf::Time,
            Buf::CondIn,
            Buf::Cond,
            Buf::Emb,
            Buf::MapHidden,
            Buf::Arena,
        ];
        if let Some(ConditionConfig::Mlp { hidden_dims, .. }) = &self.cfg.condition {
            v.extend((0..hidden_dims.len()).map(Buf::CondHidden));
        }
        v
    }

    fn bytes(&self, b: Buf, rows: usize, evals: usize) -> u64 {
        let c = &self.cfg;
        let e = pad4(c.emb_dim);
        let floats = match b {
            Buf::In | Buf::Out => rows * c.per(),
            Buf::TimeFeatures => evals * pad4(2 * self.freqs.len()),
            Buf::TimeHidden | Buf::Time => evals * e,
            Buf::CondIn => rows * pad4(c.cond_dim().max(1)),
            Buf::CondHidden(i) => match &c.condition {
                Some(ConditionConfig::Mlp { hidden_dims, .. }) => rows * pad4(hidden_dims[i]),
                _ => 1,
            },
            Buf::Cond | Buf::Emb => rows * e,
            Buf::MapHidden => rows * pad4(4 * c.model_dim),
            Buf::Arena => self.trunk.sequence_arena_floats(rows),
            Buf::E | Buf::Tb | Buf::Cols | Buf::ConvOut => 0,
        };
        (floats.max(1) * 4) as u64
    }

    pub fn largest_buffer(&self, rows: usize, evals: usize) -> u64 {
        self.all_bufs()
            .into_iter()
            .map(|b| self.bytes(b, rows, evals))
            .max()
            .unwrap_or(0)
            .max((rows * self.trunk.scratch_floats_per_row() * 4) as u64)
    }

    pub fn buffers(&self, gpu: &Gpu, rows: usize, evals: usize) -> JannerBuffers {
        let mut bufs: Vec<(Buf, wgpu::Buffer)> = self
            .all_bufs()
            .into_iter()
            .map(|b| {
                (
                    b,
                    gpu.storage("jannerunet activations", self.bytes(b, rows, evals)),
                )
            })
            .collect();
        bufs.extend((self.trunk.plan_buffers(gpu, rows)).tagged([
            Buf::E,
            Buf::Tb,
            Buf::Cols,
            Buf::ConvOut,
        ]));
        JannerBuffers::new(bufs)
    }

    /// Bind groups: time MLP, condition MLP, then per evaluation the input
    /// permute, the time + condition add, map_emb, the trunk, the output
    /// permute; appended, returns the first's index.
    pub fn bind(
        &self,
        gpu: &Gpu,
        params: &wgpu::Buffer,
        b: &JannerBuffers,
        out: &mut Vec<wgpu::BindGroup>,
    ) -> usize {
        let first = out.len();
        let linear = |(l, src, dst, _): &LinearOp| {
            gpu.bind(
                Kernel::Linear,
                params,
                &[b.get(*src), &l.weight, &l.bias, b.get(*dst)],
            )
        };
        for op in self.time_ops.iter().chain(&self.cond_ops) {
            out.push(linear(op));
        }
        out.push(gpu.bind(
            Kernel::Permute,
            params,
            &[b.get(Buf::In), b.get(Buf::Arena)],
        ));
        out.push(gpu.bind(
            Kernel::Dit,
            params,
            &[b.get(Buf::Cond), b.get(Buf::Time), b.get(Buf::Emb)],
        ));
        for op in &self.map_emb {
            out.push(linear(op));
        }
        self.trunk.bind(
            gpu,
            params,
            &TrunkBuffers {
                arena: b.get(Buf::Arena),
                e: b.get(Buf::E),
                tb: b.get(Buf::Tb),
                cols: b.get(Buf::Cols),
                conv_out: b.get(Buf::ConvOut),
                gather: None,
            },
            out,
        );
        out.push(gpu.bind(
            Kernel::Permute,
            params,
            &[b.get(Buf::Arena), b.get(Buf::Out)],
        ));
        first
    }

    pub fn dispatches_per_eval(&self, rows: usize) -> usize {
        5 + self.trunk.dispatches_per_eval(rows)
    }

    /// The per-call start: the fourier time MLP over `evals` rows and the
    /// condition MLP over the `samples` conditional rows (0: none).
    pub fn encode_start(
        &self,
        caps: &GemmCaps,
        first_bg: usize,
        evals: usize,
        samples: usize,
        out: &mut Vec<Dispatch>,
    ) {
        for (i, (l, _, _, epilogue)) in self.time_ops.iter().enumerate() {
            out.push(l.dispatch(caps, first_bg + i, evals, *epilogue));
        }
        if samples > 0 {
            let bg = first_bg + self.time_ops.len();
            for (i, (l, _, _, epilogue)) in self.cond_ops.iter().enumerate() {
                out.push(l.dispatch(caps, bg + i, samples, *epilogue));
            }
        }
    }

    /// One evaluation (`eval`: its time row) over `rows` network rows.
    pub fn encode(
        &self,
        caps: &GemmCaps,
        first_bg: usize,
        rows: usize,
        eval: usize,
        out: &mut Vec<Dispatch>,
    ) {
        let mut bg = first_bg + self.time_ops.len() + self.cond_ops.len();
        out.push(self.trunk.permute_in(bg, rows));
        bg += 1;
        // emb = cond + time row `eval` (dit.wgsl's broadcast add).
        let pe = pad4(self.cfg.emb_dim) as u32;
        let words = [
            2,
            rows as u32,
            self.cfg.emb_dim as u32,
            pe,
            pe,
            1,
            pe,
            0,
            0,
            eval as u32 * pe,
            0,
        ];
        out.push(Dispatch::new(
            Kernel::Dit,
            bg,
            &words,
            (rows * self.cfg.emb_dim) as u64,
        ));
        bg += 1;
        for (l, _, _, epilogue) in &self.map_emb {
            out.push(l.dispatch(caps, bg, rows, *epilogue));
            bg += 1;
        }
        let input = self.trunk.sequence_input(rows);
        self.trunk
            .encode(caps, bg, rows, rows, 0, false, input, out);
        bg += self.trunk.bind_groups();
        out.push(self.trunk.permute_out(bg, rows));
    }
}
