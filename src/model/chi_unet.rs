//! CleanDiffuser `ChiUNet1d` (cleandiffuser/nn_diffusion/chiunet.py; docs/
//! cleandiffuser.md §2.2): Chi et al.'s Diffusion Policy `ConditionalUnet1D`
//! with the observations as a global condition.
//!
//! ```text
//! x: (B, Ta, A) -> permute -> (B, A, Ta)
//! emb  = map_emb(map_noise(t))                 Linear(e,4e) Mish Linear(4e,e)
//! cond = global_cond_encoder(flatten(obs))     Linear(To obs, e)
//! e'   = cat[emb, cond]
//! each ChiResidualBlock(in, out):
//!   h = Mish(GN(conv1 x));  s, b = cond_encoder(e') = Linear(Mish(e'))
//!   h = s h + b            (FiLM, no +1; cond_predict_scale=False: h + s)
//!   y = Mish(GN(conv2 h)) + residual_conv(x)
//! the U-Net of model::unet1d over widths [A] + model_dim cumprod(dim_mult),
//! final_conv, permute back.
//! ```
//!
//! On the device: the time MLPs run once per call over every evaluation's
//! time row and `global_cond_encoder` once over the batch, each last layer
//! with a Mish epilogue (`e'` reaches the blocks only through Mish). Per
//! evaluation: a permute of the sampler's token-major x into the trunk's
//! channels-first arena, the trunk (its gather of `Mish(e')` rows, one GEMM
//! for every block's `cond_encoder`, the convs and GroupNorms), and a
//! permute of the output back.

use super::dit1d::{self, pad4, TimeEmbedding};
use super::unet1d::{
    check_cleandiffuser_shape, cumprod_widths, GatherBuffers, Groups, Naming, TrunkBuffers, Unet1d,
    Unet1dSpec, MAX_WIDTH,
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
pub enum ChiClass {
    ChiUNet1d,
}

/// `ChiUNet1d(act_dim, obs_dim, To, model_dim, emb_dim, kernel_size,
/// cond_predict_scale, obs_as_global_cond=True, dim_mult,
/// timestep_emb_type)` and the sample's horizon.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct ChiUnet1dConfig {
    pub class: ChiClass,
    pub act_dim: usize,
    pub obs_dim: usize,
    #[serde(rename = "To")]
    pub to: usize,
    pub model_dim: usize,
    pub emb_dim: usize,
    pub kernel_size: usize,
    pub cond_predict_scale: bool,
    pub dim_mult: Vec<usize>,
    /// Ta: actions per sample (a power of 2, as upstream asserts).
    pub horizon: usize,
    pub timestep_emb_type: TimeEmbedding,
}

impl ChiUnet1dConfig {
    /// Values per sample: horizon x act_dim.
    pub fn per(&self) -> usize {
        self.horizon.saturating_mul(self.act_dim)
    }

    /// Values of one sample's condition: the flattened (To, obs_dim) observations.
    pub fn cond_dim(&self) -> usize {
        self.to.saturating_mul(self.obs_dim)
    }

    /// `[act_dim] + [model_dim * m for m in cumprod(dim_mult)]`.
    pub fn widths(&self) -> Vec<usize> {
        cumprod_widths(self.act_dim, self.model_dim, &self.dim_mult)
    }

    pub fn spec(&self) -> Unet1dSpec {
        Unet1dSpec {
            prefix: "diffusion.",
            naming: Naming::Chi,
            widths: self.widths(),
            horizon: self.horizon,
            kernel: self.kernel_size,
            final_kernel: self.kernel_size,
            cond_in: 2 * self.emb_dim,
            gather: Some((self.emb_dim, pad4(self.emb_dim))),
            film: self.cond_predict_scale,
            groups: Groups::MinChannels4,
        }
    }

    pub fn validate(&self) -> std::result::Result<(), String> {
        let mut bad = Vec::new();
        for (name, v) in [
            ("act_dim", self.act_dim),
            ("obs_dim", self.obs_dim),
            ("To", self.to),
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
            "ChiUNet1d asserts Ta = 2^n",
        ));
        bad.extend(self.timestep_emb_type.check_width("emb_dim", self.emb_dim));
        // Upstream's final_conv takes model_dim channels, but the up path
        // ends at model_dim x dim_mult[0]: any other first factor fails in
        // its forward, so no such checkpoint can have been trained.
        if let Some(&m) = self.dim_mult.first().filter(|&&m| m != 1) {
            bad.push(format!(
                "dim_mult starts with {m}: ChiUNet1d's final_conv takes model_dim ({}) \
                 channels and its up path ends with model_dim x {m}, so upstream runs \
                 only dim_mult[0] = 1",
                self.model_dim
            ));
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
        let e = self.emb_dim;
        let mut l = Vec::new();
        if self.timestep_emb_type == TimeEmbedding::Fourier {
            l.push(("diffusion.map_noise.mlp.0".to_string(), e, e / 4));
            l.push(("diffusion.map_noise.mlp.2".to_string(), e, e));
        }
        l.push(("diffusion.map_emb.0".into(), 4 * e, e));
        l.push(("diffusion.map_emb.2".into(), e, 4 * e));
        l.push(("diffusion.global_cond_encoder".into(), e, self.cond_dim()));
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
    /// [rows x horizon, act]: x, token-major (written by the sampler step).
    In,
    /// [rows x horizon, act]: the prediction, token-major.
    Out,
    /// [evals, features]; fourier's MLP rows; map_emb's hidden rows;
    /// Mish(emb) per evaluation.
    TimeFeatures,
    TimeHidden,
    TimeEmb,
    MapHidden,
    TimeMish,
    /// [rows, To obs] (zeros on the unconditional half), then
    /// Mish(global_cond_encoder(.)).
    CondIn,
    CondMish,
    /// The trunk's arena, then x channels-first; its E and TB rows; row times.
    Arena,
    E,
    Tb,
    /// The trunk's GEMM convolutions' im2col rows and outputs.
    Cols,
    ConvOut,
    RowT,
}

pub type ChiBuffers = super::Buffers<Buf>;

pub struct ChiUnet1d {
    pub cfg: ChiUnet1dConfig,
    pub trunk: Unet1d,
    /// map_noise's frequencies (dit1d::time_freqs).
    freqs: Vec<f32>,
    /// The time MLPs over evaluation rows: (layer, src, dst, epilogue).
    time_ops: Vec<(Linear, Buf, Buf, u32)>,
    global_cond: Linear,
}

impl ChiUnet1d {
    pub fn load(gpu: &Gpu, file: &ModelFile, cfg: ChiUnet1dConfig) -> Result<Self> {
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
        let e = cfg.emb_dim;
        let mut time_ops = Vec::new();
        let mut src = Buf::TimeFeatures;
        if cfg.timestep_emb_type == TimeEmbedding::Fourier {
            let mlp0 = lin("diffusion.map_noise.mlp.0", e, e / 4)?;
            time_ops.push((mlp0, Buf::TimeFeatures, Buf::TimeHidden, MISH));
            let mlp2 = lin("diffusion.map_noise.mlp.2", e, e)?;
            time_ops.push((mlp2, Buf::TimeHidden, Buf::TimeEmb, BIAS));
            src = Buf::TimeEmb;
        }
        let map0 = lin("diffusion.map_emb.0", 4 * e, e)?;
        time_ops.push((map0, src, Buf::MapHidden, MISH));
        // Mish(emb): the blocks' cond_encoder starts with Mish.
        let map2 = lin("diffusion.map_emb.2", e, 4 * e)?;
        time_ops.push((map2, Buf::MapHidden, Buf::TimeMish, MISH));
        Ok(ChiUnet1d {
            freqs: dit1d::time_freqs(cfg.timestep_emb_type, e, file)?,
            global_cond: lin("diffusion.global_cond_encoder", e, cfg.cond_dim())?,
            trunk: Unet1d::load(gpu, file, cfg.spec())?,
            time_ops,
            cfg,
        })
    }

    /// The time features of one evaluation, `pad4(features)` wide.
    pub fn time_features(&self, t: NetTime) -> Vec<f32> {
        dit1d::time_features(&self.freqs, t)
    }

    fn bytes(&self, b: Buf, rows: usize, evals: usize) -> u64 {
        let c = &self.cfg;
        let e = pad4(c.emb_dim);
        let floats = match b {
            Buf::In | Buf::Out => rows * c.per(),
            Buf::TimeFeatures => evals * pad4(2 * self.freqs.len()),
            Buf::TimeHidden | Buf::TimeEmb | Buf::TimeMish => evals * e,
            Buf::MapHidden => evals * pad4(4 * c.emb_dim),
            Buf::CondIn => rows * pad4(c.cond_dim()),
            Buf::CondMish => rows * e,
            Buf::Arena => self.trunk.sequence_arena_floats(rows),
            // plan_buffers sizes these.
            Buf::E | Buf::Tb | Buf::Cols | Buf::ConvOut => 0,
            Buf::RowT => rows,
        };
        (floats.max(1) * 4) as u64
    }

    const PLAIN: [Buf; 10] = [
        Buf::In,
        Buf::Out,
        Buf::TimeFeatures,
        Buf::TimeHidden,
        Buf::TimeEmb,
        Buf::MapHidden,
        Buf::TimeMish,
        Buf::CondIn,
        Buf::CondMish,
        Buf::Arena,
    ];

    /// Bytes of the largest single buffer, for the binding-size check.
    pub fn largest_buffer(&self, rows: usize, evals: usize) -> u64 {
        Self::PLAIN
            .iter()
            .map(|&b| self.bytes(b, rows, evals))
            .max()
            .unwrap_or(0)
            .max((rows * self.trunk.scratch_floats_per_row() * 4) as u64)
    }

    pub fn buffers(&self, gpu: &Gpu, rows: usize, evals: usize) -> ChiBuffers {
        let mut bufs: Vec<(Buf, wgpu::Buffer)> = Self::PLAIN
            .iter()
            .map(|&b| {
                (
                    b,
                    gpu.storage("chiunet activations", self.bytes(b, rows, evals)),
                )
            })
            .collect();
        bufs.extend((self.trunk.plan_buffers(gpu, rows)).tagged([
            Buf::E,
            Buf::Tb,
            Buf::Cols,
            Buf::ConvOut,
        ]));
        bufs.push((
            Buf::RowT,
            gpu.storage("chiunet row times", self.bytes(Buf::RowT, rows, evals)),
        ));
        ChiBuffers::new(bufs)
    }

    /// Bind groups: time MLPs, the condition encoder, the input permute,
    /// the trunk, the output permute; appended, returns the first's index.
    pub fn bind(
        &self,
        gpu: &Gpu,
        params: &wgpu::Buffer,
        b: &ChiBuffers,
        out: &mut Vec<wgpu::BindGroup>,
    ) -> usize {
        let first = out.len();
        for (l, src, dst, _) in &self.time_ops {
            out.push(gpu.bind(
                Kernel::Linear,
                params,
                &[b.get(*src), &l.weight, &l.bias, b.get(*dst)],
            ));
        }
        let g = &self.global_cond;
        out.push(gpu.bind(
            Kernel::Linear,
            params,
            &[b.get(Buf::CondIn), &g.weight, &g.bias, b.get(Buf::CondMish)],
        ));
        out.push(gpu.bind(
            Kernel::Permute,
            params,
            &[b.get(Buf::In), b.get(Buf::Arena)],
        ));
        self.trunk.bind(
            gpu,
            params,
            &TrunkBuffers {
                arena: b.get(Buf::Arena),
                e: b.get(Buf::E),
                tb: b.get(Buf::Tb),
                cols: b.get(Buf::Cols),
                conv_out: b.get(Buf::ConvOut),
                gather: Some(GatherBuffers {
                    time: b.get(Buf::TimeMish),
                    cond: b.get(Buf::CondMish),
                    rowt: b.get(Buf::RowT),
                }),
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
        2 + self.trunk.dispatches_per_eval(rows)
    }

    /// The per-call start: the time MLPs over `evals` feature rows (written
    /// to `TimeFeatures` by the host) and `global_cond_encoder` over the
    /// `rows` rows of `CondIn`.
    pub fn encode_start(
        &self,
        caps: &GemmCaps,
        first_bg: usize,
        evals: usize,
        rows: usize,
        out: &mut Vec<Dispatch>,
    ) {
        for (i, (l, _, _, epilogue)) in self.time_ops.iter().enumerate() {
            out.push(l.dispatch(caps, first_bg + i, evals, *epilogue));
        }
        out.push(
            self.global_cond
                .dispatch(caps, first_bg + self.time_ops.len(), rows, MISH),
        );
    }

    /// One evaluation (`eval`: its time row) over `rows` network rows of
    /// `In`, writing the prediction to `Out`.
    pub fn encode(
        &self,
        caps: &GemmCaps,
        first_bg: usize,
        rows: usize,
        eval: usize,
        out: &mut Vec<Dispatch>,
    ) {
        let bg = first_bg + self.time_ops.len() + 1;
        out.push(self.trunk.permute_in(bg, rows));
        let input = self.trunk.sequence_input(rows);
        self.trunk
            .encode(caps, bg + 1, rows, rows, eval, false, input, out);
        let bg_out = bg + 1 + self.trunk.bind_groups();
        out.push(self.trunk.permute_out(bg_out, rows));
    }
}
