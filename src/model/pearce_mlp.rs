//! CleanDiffuser `PearceMlp` with `PearceObsCondition` (nn_diffusion/
//! pearcemlp.py, nn_condition/pearce_obs_condition.py; docs/
//! cleandiffuser.md §2.7): DiffusionBC's single-action denoiser.
//!
//! ```text
//! cond = mlp(obs)  per frame: Linear(obs, e) LeakyReLU Linear(e, e) -> (B, To, e)
//! xe   = act_emb(x)           Linear(A, e) LeakyReLU Linear(e, e)
//! nn1  = FC0(cat[xe, map_noise(t), flatten(cond)])
//! nn2  = FC1(cat[nn1 / 1.414, x, t]) + nn1 / 1.414
//! nn3  = FC2(cat[nn2 / 1.414, x, t]) + nn2 / 1.414
//! out  = fcs.3(cat[nn3, x, t])
//! FC   = Linear, GroupNorm1d(h, 8, 4), exact GELU;  t = the raw time as a float
//! ```
//!
//! On the device: the condition net runs once per call over every frame,
//! fourier's time MLP once over every evaluation's time row; per evaluation
//! the five GEMMs, and `pearce.wgsl` for the concatenations and the
//! GroupNorm + GELU (+ residual) after FC0..FC2: 13 dispatches.

use super::dit1d::{self, pad4, TimeEmbedding};
use crate::cd::sde::NetTime;
use crate::gpu::gemm::{GemmCaps, Linear};
use crate::gpu::{Dispatch, Gpu, Kernel};
use crate::weights::{Expected, ModelFile};
use crate::{Error, Result};
use serde::{Deserialize, Serialize};

const BIAS: u32 = 0;
const MISH: u32 = 3;
const LEAKY_RELU: u32 = 7;
const GN_EPS: f32 = 1e-5;
/// Largest size of any dimension: far past any pipeline, small enough that
/// no product of them overflows.
const MAX_DIM: usize = 1 << 16;
/// The literal upstream divides the skip by.
const SKIP_DIV: f32 = 1.414;

#[derive(Clone, Copy, Debug, Serialize, Deserialize, PartialEq, Eq)]
pub enum PearceClass {
    PearceMlp,
}

/// `PearceMlp(act_dim, To, timestep_emb_type, emb_dim, hidden_dim)` with
/// `PearceObsCondition(obs_dim, emb_dim)` in front.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct PearceMlpConfig {
    pub class: PearceClass,
    pub act_dim: usize,
    #[serde(rename = "To")]
    pub to: usize,
    pub emb_dim: usize,
    pub hidden_dim: usize,
    pub timestep_emb_type: TimeEmbedding,
    /// PearceObsCondition's per-frame observation width.
    pub obs_dim: usize,
}

impl PearceMlpConfig {
    /// Values of one sample's condition: its (To, obs_dim) observations.
    pub fn cond_dim(&self) -> usize {
        self.to.saturating_mul(self.obs_dim)
    }

    /// GroupNorm1d(hidden, 8, 4)'s groups.
    pub fn groups(&self) -> usize {
        (self.hidden_dim / 4).min(8)
    }

    pub fn validate(&self) -> std::result::Result<(), String> {
        let mut bad = Vec::new();
        for (name, v) in [
            ("act_dim", self.act_dim),
            ("To", self.to),
            ("emb_dim", self.emb_dim),
            ("hidden_dim", self.hidden_dim),
            ("obs_dim", self.obs_dim),
        ] {
            if v == 0 || v > MAX_DIM {
                bad.push(format!("{name} {v}: expected 1 to {MAX_DIM}"));
            }
        }
        let g = self.groups();
        if g == 0 || !self.hidden_dim.is_multiple_of(g) {
            bad.push(format!(
                "hidden_dim {} does not split into its {g} GroupNorm groups (min(8, hidden / 4))",
                self.hidden_dim
            ));
        }
        bad.extend(self.timestep_emb_type.check_width("emb_dim", self.emb_dim));
        if bad.is_empty() {
            Ok(())
        } else {
            Err(bad.join("; "))
        }
    }

    /// Every linear layer: (checkpoint name, out, in).
    fn linears(&self) -> Vec<(String, usize, usize)> {
        let (a, e, h) = (self.act_dim, self.emb_dim, self.hidden_dim);
        let mut l = vec![
            ("condition.mlp.0".to_string(), e, self.obs_dim),
            ("condition.mlp.2".into(), e, e),
        ];
        if self.timestep_emb_type == TimeEmbedding::Fourier {
            l.push(("diffusion.map_noise.mlp.0".into(), e, e / 4));
            l.push(("diffusion.map_noise.mlp.2".into(), e, e));
        }
        l.push(("diffusion.act_emb.0".into(), e, a));
        l.push(("diffusion.act_emb.2".into(), e, e));
        l.push(("diffusion.fcs.0.model.0".into(), h, e * (2 + self.to)));
        l.push(("diffusion.fcs.1.model.0".into(), h, h + a + 1));
        l.push(("diffusion.fcs.2.model.0".into(), h, h + a + 1));
        l.push(("diffusion.fcs.3".into(), a, h + a + 1));
        l
    }

    pub fn expected_tensors(&self) -> Vec<Expected> {
        let mut e = Vec::new();
        for (name, n, k) in self.linears() {
            e.push(Expected::required(format!("{name}.weight"), &[n, k]));
            e.push(Expected::required(format!("{name}.bias"), &[n]));
        }
        for i in 0..3 {
            for t in ["weight", "bias"] {
                e.push(Expected::required(
                    format!("diffusion.fcs.{i}.model.1.{t}"),
                    &[self.hidden_dim],
                ));
            }
        }
        if self.timestep_emb_type == TimeEmbedding::Fourier {
            e.push(Expected::required(
                "diffusion.map_noise.freqs",
                &[self.emb_dim / 8],
            ));
        }
        e
    }
}

/// The per-plan buffers.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Buf {
    /// [rows, act]: x (written by the sampler step), and the prediction.
    In,
    Out,
    /// [evals, features], fourier's hidden rows, then map_noise(t) rows.
    TimeFeatures,
    TimeHidden,
    TimeEmb,
    /// [samples x To, obs]: the conditional rows' frames, then the
    /// condition net's hidden and output rows.
    CondIn,
    CondHidden,
    CondEmb,
    /// act_emb's hidden and output rows.
    XHidden,
    XEmb,
    /// FC0's input [xe, t_emb, cond]; the FCs' GEMM output; nn1..nn3; the
    /// later FCs' input [nn / 1.414, x, t].
    In0,
    Pre,
    N1,
    N2,
    N3,
    Cat,
}

const ALL: [Buf; 16] = [
    Buf::In,
    Buf::Out,
    Buf::TimeFeatures,
    Buf::TimeHidden,
    Buf::TimeEmb,
    Buf::CondIn,
    Buf::CondHidden,
    Buf::CondEmb,
    Buf::XHidden,
    Buf::XEmb,
    Buf::In0,
    Buf::Pre,
    Buf::N1,
    Buf::N2,
    Buf::N3,
    Buf::Cat,
];

pub type PearceBuffers = super::Buffers<Buf>;

/// One dispatch of the op list (besides its bind group).
enum Op {
    Linear {
        lin: Linear,
        src: Buf,
        dst: Buf,
        epilogue: u32,
    },
    /// pearce.wgsl: mode, its a, b, c sources (c's norm: the FC's
    /// GroupNorm weights instead of b), the output.
    Glue {
        mode: u32,
        a: Buf,
        b: Option<Buf>,
        c: Buf,
        norm: Option<usize>,
        dst: Buf,
    },
}

pub struct PearceMlp {
    pub cfg: PearceMlpConfig,
    freqs: Vec<f32>,
    /// Fourier's time MLP (per call, over evaluation rows).
    time_ops: Vec<Op>,
    /// The condition net (per call, over frames).
    cond_ops: Vec<Op>,
    eval_ops: Vec<Op>,
    /// Each FC's GroupNorm weight then bias.
    norms: Vec<wgpu::Buffer>,
}

impl PearceMlp {
    pub fn load(gpu: &Gpu, file: &ModelFile, cfg: PearceMlpConfig) -> Result<Self> {
        cfg.validate().map_err(|reason| Error::BadMetadata {
            path: file.path.clone(),
            reason,
        })?;
        let (a, e, h) = (cfg.act_dim, cfg.emb_dim, cfg.hidden_dim);
        let lin = |name: &str, n: usize, k: usize, src, dst, epilogue| -> Result<Op> {
            Ok(Op::Linear {
                lin: Linear::upload(
                    gpu,
                    name,
                    &file.get(&format!("{name}.weight"))?.data,
                    &file.get(&format!("{name}.bias"))?.data,
                    n,
                    k,
                )?,
                src,
                dst,
                epilogue,
            })
        };
        let mut time_ops = Vec::new();
        if cfg.timestep_emb_type == TimeEmbedding::Fourier {
            time_ops.push(lin(
                "diffusion.map_noise.mlp.0",
                e,
                e / 4,
                Buf::TimeFeatures,
                Buf::TimeHidden,
                MISH,
            )?);
            time_ops.push(lin(
                "diffusion.map_noise.mlp.2",
                e,
                e,
                Buf::TimeHidden,
                Buf::TimeEmb,
                BIAS,
            )?);
        }
        let cond_ops = vec![
            lin(
                "condition.mlp.0",
                e,
                cfg.obs_dim,
                Buf::CondIn,
                Buf::CondHidden,
                LEAKY_RELU,
            )?,
            lin("condition.mlp.2", e, e, Buf::CondHidden, Buf::CondEmb, BIAS)?,
        ];
        // Positional: the features are map_noise(t).
        let temb = match cfg.timestep_emb_type {
            TimeEmbedding::Fourier => Buf::TimeEmb,
            TimeEmbedding::Positional => Buf::TimeFeatures,
        };
        let k = h + a + 1;
        let glue = |mode, a, b, c, norm, dst| Op::Glue {
            mode,
            a,
            b,
            c,
            norm,
            dst,
        };
        let eval_ops = vec![
            lin(
                "diffusion.act_emb.0",
                e,
                a,
                Buf::In,
                Buf::XHidden,
                LEAKY_RELU,
            )?,
            lin("diffusion.act_emb.2", e, e, Buf::XHidden, Buf::XEmb, BIAS)?,
            glue(2, Buf::XEmb, Some(temb), Buf::CondEmb, None, Buf::In0),
            lin(
                "diffusion.fcs.0.model.0",
                h,
                e * (2 + cfg.to),
                Buf::In0,
                Buf::Pre,
                BIAS,
            )?,
            glue(1, Buf::Pre, None, Buf::Pre, Some(0), Buf::N1),
            glue(0, Buf::N1, Some(Buf::In), Buf::N1, None, Buf::Cat),
            lin("diffusion.fcs.1.model.0", h, k, Buf::Cat, Buf::Pre, BIAS)?,
            glue(1, Buf::Pre, None, Buf::N1, Some(1), Buf::N2),
            glue(0, Buf::N2, Some(Buf::In), Buf::N2, None, Buf::Cat),
            lin("diffusion.fcs.2.model.0", h, k, Buf::Cat, Buf::Pre, BIAS)?,
            glue(1, Buf::Pre, None, Buf::N2, Some(2), Buf::N3),
            glue(0, Buf::N3, Some(Buf::In), Buf::N3, None, Buf::Cat),
            lin("diffusion.fcs.3", a, k, Buf::Cat, Buf::Out, BIAS)?,
        ];
        let mut norms = Vec::new();
        for i in 0..3 {
            let p = format!("diffusion.fcs.{i}.model.1");
            let v = [
                &file.get(&format!("{p}.weight"))?.data[..],
                &file.get(&format!("{p}.bias"))?.data[..],
            ]
            .concat();
            norms.push(gpu.upload_weights(&p, &v)?);
        }
        Ok(PearceMlp {
            freqs: dit1d::time_freqs(cfg.timestep_emb_type, e, file)?,
            time_ops,
            cond_ops,
            eval_ops,
            norms,
            cfg,
        })
    }

    /// The time features of one evaluation, `pad4(features)` wide.
    pub fn time_features(&self, t: NetTime) -> Vec<f32> {
        dit1d::time_features(&self.freqs, t)
    }

    /// (rows, row stride) of buffer `b` for `rows` network rows, `samples`
    /// samples (the condition frames) and `evals` evaluations.
    fn shape(&self, b: Buf, rows: usize, samples: usize, evals: usize) -> (usize, usize) {
        let c = &self.cfg;
        let (e, h) = (pad4(c.emb_dim), pad4(c.hidden_dim));
        match b {
            Buf::In | Buf::Out => (rows, pad4(c.act_dim)),
            Buf::TimeFeatures => (evals, pad4(2 * self.freqs.len())),
            Buf::TimeHidden | Buf::TimeEmb => (evals, e),
            Buf::CondIn => (samples * c.to, pad4(c.obs_dim)),
            Buf::CondHidden | Buf::CondEmb => (samples * c.to, e),
            Buf::XHidden | Buf::XEmb => (rows, e),
            Buf::In0 => (rows, pad4(c.emb_dim * (2 + c.to))),
            Buf::Pre | Buf::N1 | Buf::N2 | Buf::N3 => (rows, h),
            Buf::Cat => (rows, pad4(c.hidden_dim + c.act_dim + 1)),
        }
    }

    fn ld(&self, b: Buf) -> u32 {
        self.shape(b, 1, 1, 1).1 as u32
    }

    /// Bytes of the largest single buffer, for the binding-size check.
    pub fn largest_buffer(&self, rows: usize, evals: usize) -> u64 {
        ALL.iter()
            .map(|&b| {
                let (r, ld) = self.shape(b, rows, rows, evals);
                (r.max(1) * ld * 4) as u64
            })
            .max()
            .unwrap_or(0)
    }

    /// Buffers for `rows` network rows (at most `rows` conditional samples).
    pub fn buffers(&self, gpu: &Gpu, rows: usize, evals: usize) -> PearceBuffers {
        let bufs = ALL
            .iter()
            .map(|&b| {
                let (r, ld) = self.shape(b, rows, rows, evals);
                (
                    b,
                    gpu.storage("pearce activations", (r.max(1) * ld * 4) as u64),
                )
            })
            .collect();
        PearceBuffers::new(bufs)
    }

    fn ops(&self) -> impl Iterator<Item = &Op> {
        self.time_ops
            .iter()
            .chain(&self.cond_ops)
            .chain(&self.eval_ops)
    }

    /// One bind group per op, appended; returns the first's index.
    pub fn bind(
        &self,
        gpu: &Gpu,
        params: &wgpu::Buffer,
        bufs: &PearceBuffers,
        out: &mut Vec<wgpu::BindGroup>,
    ) -> usize {
        let first = out.len();
        for op in self.ops() {
            out.push(match op {
                Op::Linear { lin, src, dst, .. } => gpu.bind(
                    Kernel::Linear,
                    params,
                    &[bufs.get(*src), &lin.weight, &lin.bias, bufs.get(*dst)],
                ),
                Op::Glue {
                    a, b, c, norm, dst, ..
                } => {
                    let b = match (b, norm) {
                        (_, Some(i)) => &self.norms[*i],
                        (Some(b), None) => bufs.get(*b),
                        (None, None) => bufs.get(*a),
                    };
                    gpu.bind(
                        Kernel::Pearce,
                        params,
                        &[bufs.get(*a), b, bufs.get(*c), bufs.get(*dst)],
                    )
                }
            });
        }
        first
    }

    pub fn dispatches_per_eval(&self) -> usize {
        self.eval_ops.len()
    }

    /// The per-call start: fourier's time MLP over `evals` feature rows and
    /// the condition net over the `samples` conditional samples' frames
    /// (none for an unconditional call).
    pub fn encode_start(
        &self,
        caps: &GemmCaps,
        first_bg: usize,
        evals: usize,
        samples: usize,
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
                if samples > 0 {
                    out.push(lin.dispatch(caps, bg, samples * self.cfg.to, *epilogue));
                }
            }
            bg += 1;
        }
    }

    /// One evaluation at time `t` (`eval`: its time row) over `rows`
    /// network rows of `In`, the first `cond_rows` conditional.
    #[allow(clippy::too_many_arguments)]
    pub fn encode(
        &self,
        caps: &GemmCaps,
        first_bg: usize,
        rows: usize,
        cond_rows: usize,
        eval: usize,
        t: NetTime,
        out: &mut Vec<Dispatch>,
    ) {
        let c = &self.cfg;
        let t_raw = match t {
            NetTime::Int(k) => k as f32,
            NetTime::Float(t) => t,
        };
        let bg0 = first_bg + self.time_ops.len() + self.cond_ops.len();
        let mut fc = 0;
        for (i, op) in self.eval_ops.iter().enumerate() {
            let bg = bg0 + i;
            match op {
                Op::Linear { lin, epilogue, .. } => {
                    out.push(lin.dispatch(caps, bg, rows, *epilogue))
                }
                Op::Glue {
                    mode,
                    a,
                    b,
                    c: cb,
                    dst,
                    ..
                } => {
                    let (width, ld_out, w, act, div, residual, ldb, invocations) = match mode {
                        2 => {
                            let ld = self.ld(*dst);
                            let b = b.expect("a time source");
                            (
                                (c.emb_dim * (2 + c.to)) as u32,
                                ld,
                                c.emb_dim as u32,
                                c.to as u32,
                                1.0,
                                0,
                                self.ld(b),
                                rows * ld as usize,
                            )
                        }
                        0 => {
                            let ld = self.ld(*dst);
                            // The head's input takes nn3 undivided.
                            let div = if *a == Buf::N3 { 1.0 } else { SKIP_DIV };
                            (
                                ld,
                                ld,
                                c.hidden_dim as u32,
                                c.act_dim as u32,
                                div,
                                0,
                                self.ld(Buf::In),
                                rows * ld as usize,
                            )
                        }
                        _ => {
                            fc += 1;
                            let groups = c.groups();
                            (
                                c.hidden_dim as u32,
                                self.ld(*dst),
                                groups as u32,
                                0,
                                SKIP_DIV,
                                u32::from(fc > 1),
                                0,
                                rows * groups,
                            )
                        }
                    };
                    let words = [
                        *mode,
                        rows as u32,
                        width,
                        ld_out,
                        self.ld(*a),
                        ldb,
                        self.ld(*cb),
                        w,
                        act,
                        eval as u32,
                        cond_rows as u32,
                        residual,
                        div.to_bits(),
                        t_raw.to_bits(),
                        GN_EPS.to_bits(),
                    ];
                    out.push(Dispatch::new(
                        Kernel::Pearce,
                        bg,
                        &words,
                        invocations as u64,
                    ));
                }
            }
        }
    }
}
