//! CleanDiffuser `ChiTransformer` (cleandiffuser/nn_diffusion/
//! chitransformer.py; docs/cleandiffuser.md §2.3): DiffusionPolicy's
//! transformer, a decoder over the Ta action tokens that cross-attends to a
//! memory of [time token, To observation tokens].
//!
//! ```text
//! memory = encoder(cat[map_noise(t), obs_emb(obs)] + cond_pos_emb)   encoder: Linear Mish Linear per token
//! h = act_emb(x) + pos_emb
//! per nn.TransformerDecoderLayer (norm_first, exact GELU, LN eps 1e-5):
//!   h += SA(LN1 h)                causal
//!   h += CA(LN2 h, memory)        query t sees memory tokens s <= t + 1
//!   h += linear2(GELU(linear1(LN3 h)))
//! out = head(ln_f(h))
//! ```
//!
//! On the device the memory is split by what it depends on: the time token
//! depends on t only, so its encoder and every layer's cross-attention K, V
//! projection run once per call over the evaluations' time rows; the
//! observation tokens depend on the row only, so theirs run once per call
//! over the batch. Per evaluation: act_emb + pos_emb, then per layer LN /
//! QKV / causal attention / out_proj + residual / LN / Q / cross-attention
//! (cross_attention.wgsl) / out_proj + residual / LN / linear1 + GELU /
//! linear2 + residual (11 dispatches), ln_f and the head.

use super::dit1d::{self, pad4, TimeEmbedding};
use crate::cd::sde::NetTime;
use crate::gpu::gemm::{GemmCaps, Linear};
use crate::gpu::kernels::{
    attention_sg8, layernorm, layernorm_rows_per_wg, ATTENTION_SG8, ATTENTION_SG8X32,
    ATTENTION_SG8X32_TOKENS, ATTENTION_SG8_TOKENS, ATTENTION_SG8_VEC4,
};
use crate::gpu::{Dispatch, Gpu, Kernel};
use crate::weights::{Expected, ModelFile};
use crate::{Error, Result};
use serde::{Deserialize, Serialize};

const BIAS: u32 = 0;
const GELU: u32 = 1;
const RESIDUAL: u32 = 2;
const MISH: u32 = 3;
const LN_EPS: f32 = 1e-5;
/// attention.wgsl's MAX_TOKENS and cross_attention.wgsl's MAX_MEMORY.
pub const MAX_TA: usize = 128;
pub const MAX_TO: usize = 63;
const MAX_DIM: usize = 1 << 16;

#[derive(Clone, Copy, Debug, Serialize, Deserialize, PartialEq, Eq)]
pub enum ChiTransformerClass {
    ChiTransformer,
}

/// `ChiTransformer(act_dim, obs_dim, Ta, To, d_model, nhead, num_layers,
/// n_cond_layers=0, timestep_emb_type)`.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct ChiTransformerConfig {
    pub class: ChiTransformerClass,
    pub act_dim: usize,
    pub obs_dim: usize,
    #[serde(rename = "Ta")]
    pub ta: usize,
    #[serde(rename = "To")]
    pub to: usize,
    pub d_model: usize,
    pub nhead: usize,
    pub num_layers: usize,
    pub timestep_emb_type: TimeEmbedding,
}

impl ChiTransformerConfig {
    pub fn per(&self) -> usize {
        self.ta.saturating_mul(self.act_dim)
    }

    /// The (To, obs_dim) observations of one sample.
    pub fn cond_dim(&self) -> usize {
        self.to.saturating_mul(self.obs_dim)
    }

    pub fn validate(&self) -> std::result::Result<(), String> {
        let mut bad = Vec::new();
        for (name, v) in [
            ("act_dim", self.act_dim),
            ("obs_dim", self.obs_dim),
            ("d_model", self.d_model),
            ("nhead", self.nhead),
            ("num_layers", self.num_layers),
        ] {
            if v == 0 || v > MAX_DIM {
                bad.push(format!("{name} {v}: expected 1 to {MAX_DIM}"));
            }
        }
        if self.ta == 0 || self.ta > MAX_TA {
            bad.push(format!(
                "Ta {}: expected 1 to {MAX_TA} action tokens",
                self.ta
            ));
        }
        if self.to == 0 || self.to > MAX_TO {
            bad.push(format!(
                "To {}: expected 1 to {MAX_TO} observation frames",
                self.to
            ));
        }
        if self.nhead > 0 && !self.d_model.is_multiple_of(self.nhead) {
            bad.push(format!(
                "d_model {} must be a multiple of nhead {}",
                self.d_model, self.nhead
            ));
        }
        bad.extend(self.timestep_emb_type.check_width("d_model", self.d_model));
        if bad.is_empty() {
            Ok(())
        } else {
            Err(bad.join("; "))
        }
    }

    pub fn expected_tensors(&self) -> Vec<Expected> {
        let (a, o, d) = (self.act_dim, self.obs_dim, self.d_model);
        let mut lin = vec![
            ("act_emb".to_string(), d, a),
            ("obs_emb".into(), d, o),
            // In every checkpoint, unused by the forward.
            ("cond_encoder.0".into(), 4 * d, d),
            ("cond_encoder.2".into(), d, 4 * d),
            ("encoder.0".into(), 4 * d, d),
            ("encoder.2".into(), d, 4 * d),
            ("head".into(), a, d),
        ];
        if self.timestep_emb_type == TimeEmbedding::Fourier {
            lin.push(("map_noise.mlp.0".into(), d, d / 4));
            lin.push(("map_noise.mlp.2".into(), d, d));
        }
        for i in 0..self.num_layers {
            let l = format!("decoder.layers.{i}");
            lin.push((format!("{l}.self_attn.out_proj"), d, d));
            lin.push((format!("{l}.multihead_attn.out_proj"), d, d));
            lin.push((format!("{l}.linear1"), 4 * d, d));
            lin.push((format!("{l}.linear2"), d, 4 * d));
        }
        let mut e = Vec::new();
        for (name, n, k) in lin {
            e.push(Expected::required(
                format!("diffusion.{name}.weight"),
                &[n, k],
            ));
            e.push(Expected::required(format!("diffusion.{name}.bias"), &[n]));
        }
        let mut vec_d = vec!["ln_f".to_string()];
        for i in 0..self.num_layers {
            let l = format!("decoder.layers.{i}");
            for attn in ["self_attn", "multihead_attn"] {
                e.push(Expected::required(
                    format!("diffusion.{l}.{attn}.in_proj_weight"),
                    &[3 * d, d],
                ));
                e.push(Expected::required(
                    format!("diffusion.{l}.{attn}.in_proj_bias"),
                    &[3 * d],
                ));
            }
            vec_d.extend((1..=3).map(|k| format!("{l}.norm{k}")));
        }
        for n in vec_d {
            e.push(Expected::required(format!("diffusion.{n}.weight"), &[d]));
            e.push(Expected::required(format!("diffusion.{n}.bias"), &[d]));
        }
        e.push(Expected::required("diffusion.pos_emb", &[1, self.ta, d]));
        e.push(Expected::required(
            "diffusion.cond_pos_emb",
            &[1, 1 + self.to, d],
        ));
        if self.timestep_emb_type == TimeEmbedding::Fourier {
            e.push(Expected::required("diffusion.map_noise.freqs", &[d / 8]));
        }
        e
    }

    /// Upstream's `mask` (causal) and `memory_mask` (query t sees memory s
    /// when t >= s - 1), 0 or -inf: the converter checks a checkpoint's
    /// against these and drops them (the kernels apply them by construction).
    pub fn masks(&self) -> (Vec<f32>, Vec<f32>) {
        let (ta, tc) = (self.ta, self.to + 1);
        let m = |ok: bool| if ok { 0.0 } else { f32::NEG_INFINITY };
        (
            (0..ta * ta).map(|e| m(e % ta <= e / ta)).collect(),
            (0..ta * tc).map(|e| m(e / tc + 1 >= e % tc)).collect(),
        )
    }
}

/// The per-plan buffers.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Buf {
    In,
    Out,
    /// [evals, ...]: time features, fourier's hidden, map_noise(t), + cond_pos_emb[0],
    /// the encoder's hidden and output rows.
    TimeFeatures,
    TimeHidden,
    TimeEmb,
    TimeMem0,
    TimeMemHidden,
    TimeMem,
    /// [rows x To, ...]: observations, obs_emb, + cond_pos_emb[1..], encoder.
    ObsIn,
    ObsEmb,
    ObsMem0,
    ObsMemHidden,
    ObsMem,
    /// Layer l's cross-attention K, V of the time token ([evals, 2d]) and of
    /// the observation tokens ([rows x To, 2d]).
    KvTime(usize),
    KvObs(usize),
    /// [rows x Ta, ...]: the residual stream and its scratch.
    X0,
    X,
    Norm,
    Qkv,
    Att,
    Q,
    Ff,
}

pub type ChiTransformerBuffers = super::Buffers<Buf>;

/// Which rows an op runs over.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Rows {
    Evals,
    Obs,
    Tokens,
}

/// A weight-side buffer of the model.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum W {
    PosEmb,
    CondPosEmb,
    /// A LayerNorm's weight then bias.
    Norm(usize),
}

enum Op {
    Linear {
        lin: Linear,
        src: Buf,
        dst: Buf,
        epilogue: u32,
        rows: Rows,
    },
    /// dit.wgsl mode 2: dst = src + table row (row % tokens) + first.
    Add {
        src: Buf,
        table: W,
        dst: Buf,
        rows: Rows,
        tokens: usize,
        first: usize,
    },
    LayerNorm {
        src: Buf,
        affine: W,
        dst: Buf,
    },
    SelfAttention,
    CrossAttention {
        layer: usize,
    },
}

pub struct ChiTransformer {
    pub cfg: ChiTransformerConfig,
    freqs: Vec<f32>,
    /// Per call over the evaluations' time rows, then over the observation rows.
    time_ops: Vec<Op>,
    obs_ops: Vec<Op>,
    eval_ops: Vec<Op>,
    pos_emb: wgpu::Buffer,
    cond_pos_emb: wgpu::Buffer,
    norms: Vec<wgpu::Buffer>,
    ln_rows_per_wg: Option<u32>,
    attention_sg8: bool,
    attention_sg8_vec4: bool,
    attention_sg8x32: bool,
}

impl ChiTransformer {
    pub fn load(gpu: &Gpu, file: &ModelFile, cfg: ChiTransformerConfig) -> Result<Self> {
        cfg.validate().map_err(|reason| Error::BadMetadata {
            path: file.path.clone(),
            reason,
        })?;
        let get = |n: &str| -> Result<&[f32]> { Ok(&file.get(&format!("diffusion.{n}"))?.data) };
        let upload = |name: &str, w: &[f32], b: &[f32], n: usize, k: usize| {
            Linear::upload(gpu, name, w, b, n, k)
        };
        let lin = |name: &str, n: usize, k: usize| -> Result<Linear> {
            upload(
                name,
                get(&format!("{name}.weight"))?,
                get(&format!("{name}.bias"))?,
                n,
                k,
            )
        };
        let (a, d) = (cfg.act_dim, cfg.d_model);
        let linear = |lin, src, dst, epilogue, rows| Op::Linear {
            lin,
            src,
            dst,
            epilogue,
            rows,
        };
        // Rows of [n, d] padded to pad4(d): the broadcast tables.
        let padded = |v: &[f32], n: usize| -> Vec<f32> {
            let mut out = vec![0.0f32; n * pad4(d)];
            for r in 0..n {
                out[r * pad4(d)..r * pad4(d) + d].copy_from_slice(&v[r * d..(r + 1) * d]);
            }
            out
        };
        let pos_emb = gpu.upload_weights("pos_emb", &padded(get("pos_emb")?, cfg.ta))?;
        let cond_pos_emb =
            gpu.upload_weights("cond_pos_emb", &padded(get("cond_pos_emb")?, cfg.to + 1))?;
        let mut norms = Vec::new();
        let mut norm = |name: &str| -> Result<usize> {
            let v = [
                get(&format!("{name}.weight"))?,
                get(&format!("{name}.bias"))?,
            ]
            .concat();
            norms.push(gpu.upload_weights(name, &v)?);
            Ok(norms.len() - 1)
        };

        let mut time_ops = Vec::new();
        let mut src = Buf::TimeEmb;
        if cfg.timestep_emb_type == TimeEmbedding::Fourier {
            let l0 = lin("map_noise.mlp.0", d, d / 4)?;
            time_ops.push(linear(
                l0,
                Buf::TimeFeatures,
                Buf::TimeHidden,
                MISH,
                Rows::Evals,
            ));
            let l2 = lin("map_noise.mlp.2", d, d)?;
            time_ops.push(linear(l2, Buf::TimeHidden, Buf::TimeEmb, BIAS, Rows::Evals));
        } else {
            src = Buf::TimeFeatures;
        }
        // Memory token 0 = encoder(map_noise(t) + cond_pos_emb[0]).
        time_ops.push(Op::Add {
            src,
            table: W::CondPosEmb,
            dst: Buf::TimeMem0,
            rows: Rows::Evals,
            tokens: 1,
            first: 0,
        });
        let mut obs_ops = vec![
            linear(
                lin("obs_emb", d, cfg.obs_dim)?,
                Buf::ObsIn,
                Buf::ObsEmb,
                BIAS,
                Rows::Obs,
            ),
            Op::Add {
                src: Buf::ObsEmb,
                table: W::CondPosEmb,
                dst: Buf::ObsMem0,
                rows: Rows::Obs,
                tokens: cfg.to,
                first: 1,
            },
        ];
        // The encoder (and below each layer's K, V) serves both memory parts:
        // one upload, two ops.
        let (enc0, enc2) = (lin("encoder.0", 4 * d, d)?, lin("encoder.2", d, 4 * d)?);
        let memory = [
            (Rows::Evals, Buf::TimeMem0, Buf::TimeMemHidden, Buf::TimeMem),
            (Rows::Obs, Buf::ObsMem0, Buf::ObsMemHidden, Buf::ObsMem),
        ];
        for (ops, (rows, m0, mh, m)) in [&mut time_ops, &mut obs_ops].into_iter().zip(memory) {
            ops.push(linear(enc0.clone(), m0, mh, MISH, rows));
            ops.push(linear(enc2.clone(), mh, m, BIAS, rows));
        }
        let mut eval_ops = vec![
            linear(lin("act_emb", d, a)?, Buf::In, Buf::X0, BIAS, Rows::Tokens),
            Op::Add {
                src: Buf::X0,
                table: W::PosEmb,
                dst: Buf::X,
                rows: Rows::Tokens,
                tokens: cfg.ta,
                first: 0,
            },
        ];
        for i in 0..cfg.num_layers {
            let l = format!("decoder.layers.{i}");
            // The cross-attention's in_proj rows: q, then k and v.
            let ca_w = get(&format!("{l}.multihead_attn.in_proj_weight"))?;
            let ca_b = get(&format!("{l}.multihead_attn.in_proj_bias"))?;
            let kv = upload(&l, &ca_w[d * d..], &ca_b[d..], 2 * d, d)?;
            time_ops.push(linear(
                kv.clone(),
                Buf::TimeMem,
                Buf::KvTime(i),
                BIAS,
                Rows::Evals,
            ));
            obs_ops.push(linear(kv, Buf::ObsMem, Buf::KvObs(i), BIAS, Rows::Obs));
            let sa_in = upload(
                &l,
                get(&format!("{l}.self_attn.in_proj_weight"))?,
                get(&format!("{l}.self_attn.in_proj_bias"))?,
                3 * d,
                d,
            )?;
            let q_in = upload(&l, &ca_w[..d * d], &ca_b[..d], d, d)?;
            let t = Rows::Tokens;
            eval_ops.extend([
                Op::LayerNorm {
                    src: Buf::X,
                    affine: W::Norm(norm(&format!("{l}.norm1"))?),
                    dst: Buf::Norm,
                },
                linear(sa_in, Buf::Norm, Buf::Qkv, BIAS, t),
                Op::SelfAttention,
                linear(
                    lin(&format!("{l}.self_attn.out_proj"), d, d)?,
                    Buf::Att,
                    Buf::X,
                    RESIDUAL,
                    t,
                ),
                Op::LayerNorm {
                    src: Buf::X,
                    affine: W::Norm(norm(&format!("{l}.norm2"))?),
                    dst: Buf::Norm,
                },
                linear(q_in, Buf::Norm, Buf::Q, BIAS, t),
                Op::CrossAttention { layer: i },
                linear(
                    lin(&format!("{l}.multihead_attn.out_proj"), d, d)?,
                    Buf::Att,
                    Buf::X,
                    RESIDUAL,
                    t,
                ),
                Op::LayerNorm {
                    src: Buf::X,
                    affine: W::Norm(norm(&format!("{l}.norm3"))?),
                    dst: Buf::Norm,
                },
                linear(
                    lin(&format!("{l}.linear1"), 4 * d, d)?,
                    Buf::Norm,
                    Buf::Ff,
                    GELU,
                    t,
                ),
                linear(
                    lin(&format!("{l}.linear2"), d, 4 * d)?,
                    Buf::Ff,
                    Buf::X,
                    RESIDUAL,
                    t,
                ),
            ]);
        }
        eval_ops.push(Op::LayerNorm {
            src: Buf::X,
            affine: W::Norm(norm("ln_f")?),
            dst: Buf::Norm,
        });
        eval_ops.push(linear(
            lin("head", a, d)?,
            Buf::Norm,
            Buf::Out,
            BIAS,
            Rows::Tokens,
        ));
        Ok(ChiTransformer {
            freqs: dit1d::time_freqs(cfg.timestep_emb_type, d, file)?,
            time_ops,
            obs_ops,
            eval_ops,
            pos_emb,
            cond_pos_emb,
            norms,
            ln_rows_per_wg: layernorm_rows_per_wg(gpu),
            attention_sg8: gpu.has_variant(Kernel::Attention, ATTENTION_SG8),
            attention_sg8_vec4: gpu.has_variant(Kernel::Attention, ATTENTION_SG8_VEC4),
            attention_sg8x32: gpu.has_variant(Kernel::Attention, ATTENTION_SG8X32),
            cfg,
        })
    }

    /// The time features of one evaluation, `pad4(features)` wide.
    pub fn time_features(&self, t: NetTime) -> Vec<f32> {
        dit1d::time_features(&self.freqs, t)
    }

    fn shape(&self, b: Buf, rows: usize, evals: usize) -> (usize, usize) {
        let c = &self.cfg;
        let d = pad4(c.d_model);
        let (obs, tok) = (rows * c.to, rows * c.ta);
        match b {
            Buf::In | Buf::Out => (tok, pad4(c.act_dim)),
            Buf::TimeFeatures => (evals, pad4(2 * self.freqs.len())),
            Buf::TimeHidden | Buf::TimeEmb | Buf::TimeMem0 | Buf::TimeMem => (evals, d),
            Buf::TimeMemHidden => (evals, pad4(4 * c.d_model)),
            Buf::ObsIn => (obs, pad4(c.obs_dim)),
            Buf::ObsEmb | Buf::ObsMem0 | Buf::ObsMem => (obs, d),
            Buf::ObsMemHidden => (obs, pad4(4 * c.d_model)),
            Buf::KvTime(_) => (evals, pad4(2 * c.d_model)),
            Buf::KvObs(_) => (obs, pad4(2 * c.d_model)),
            Buf::X0 | Buf::X | Buf::Norm | Buf::Att | Buf::Q => (tok, d),
            Buf::Qkv => (tok, pad4(3 * c.d_model)),
            Buf::Ff => (tok, pad4(4 * c.d_model)),
        }
    }

    fn all_bufs(&self) -> Vec<Buf> {
        let mut v = vec![
            Buf::In,
            Buf::Out,
            Buf::TimeFeatures,
            Buf::TimeHidden,
            Buf::TimeEmb,
            Buf::TimeMem0,
            Buf::TimeMemHidden,
            Buf::TimeMem,
            Buf::ObsIn,
            Buf::ObsEmb,
            Buf::ObsMem0,
            Buf::ObsMemHidden,
            Buf::ObsMem,
            Buf::X0,
            Buf::X,
            Buf::Norm,
            Buf::Qkv,
            Buf::Att,
            Buf::Q,
            Buf::Ff,
        ];
        for l in 0..self.cfg.num_layers {
            v.push(Buf::KvTime(l));
            v.push(Buf::KvObs(l));
        }
        v
    }

    fn bytes(&self, b: Buf, rows: usize, evals: usize) -> u64 {
        let (r, ld) = self.shape(b, rows, evals);
        (r.max(1) * ld * 4) as u64
    }

    pub fn largest_buffer(&self, rows: usize, evals: usize) -> u64 {
        self.all_bufs()
            .into_iter()
            .map(|b| self.bytes(b, rows, evals))
            .max()
            .unwrap_or(0)
    }

    pub fn buffers(&self, gpu: &Gpu, rows: usize, evals: usize) -> ChiTransformerBuffers {
        let bufs = self
            .all_bufs()
            .into_iter()
            .map(|b| {
                (
                    b,
                    gpu.storage("chitransformer activations", self.bytes(b, rows, evals)),
                )
            })
            .collect();
        ChiTransformerBuffers::new(bufs)
    }

    fn weight(&self, w: W) -> &wgpu::Buffer {
        match w {
            W::PosEmb => &self.pos_emb,
            W::CondPosEmb => &self.cond_pos_emb,
            W::Norm(i) => &self.norms[i],
        }
    }

    fn ops(&self) -> impl Iterator<Item = &Op> {
        self.time_ops
            .iter()
            .chain(&self.obs_ops)
            .chain(&self.eval_ops)
    }

    /// One bind group per op; returns the first's index.
    pub fn bind(
        &self,
        gpu: &Gpu,
        params: &wgpu::Buffer,
        b: &ChiTransformerBuffers,
        out: &mut Vec<wgpu::BindGroup>,
    ) -> usize {
        let first = out.len();
        for op in self.ops() {
            out.push(match op {
                Op::Linear { lin, src, dst, .. } => gpu.bind(
                    Kernel::Linear,
                    params,
                    &[b.get(*src), &lin.weight, &lin.bias, b.get(*dst)],
                ),
                Op::Add {
                    src, table, dst, ..
                } => gpu.bind(
                    Kernel::Dit,
                    params,
                    &[b.get(*src), self.weight(*table), b.get(*dst)],
                ),
                Op::LayerNorm { src, affine, dst } => gpu.bind(
                    Kernel::LayerNorm,
                    params,
                    &[b.get(*src), self.weight(*affine), b.get(*dst)],
                ),
                Op::SelfAttention => gpu.bind(
                    Kernel::Attention,
                    params,
                    &[b.get(Buf::Qkv), b.get(Buf::Att)],
                ),
                Op::CrossAttention { layer } => gpu.bind(
                    Kernel::CrossAttention,
                    params,
                    &[
                        b.get(Buf::Q),
                        b.get(Buf::KvTime(*layer)),
                        b.get(Buf::KvObs(*layer)),
                        b.get(Buf::Att),
                    ],
                ),
            });
        }
        first
    }

    pub fn dispatches_per_eval(&self) -> usize {
        self.eval_ops.len()
    }

    fn encode_op(
        &self,
        caps: &GemmCaps,
        bg: usize,
        op: &Op,
        (rows, evals, eval): (usize, usize, usize),
        out: &mut Vec<Dispatch>,
    ) {
        let c = &self.cfg;
        let d = c.d_model;
        let count = |r: Rows| match r {
            Rows::Evals => evals,
            Rows::Obs => rows * c.to,
            Rows::Tokens => rows * c.ta,
        };
        let tok = rows * c.ta;
        let hs = d / c.nhead;
        let scale = ((1.0 / (hs as f64).sqrt()) as f32).to_bits();
        match op {
            Op::Linear {
                lin,
                epilogue,
                rows: r,
                ..
            } => out.push(lin.dispatch(caps, bg, count(*r), *epilogue)),
            Op::Add {
                rows: r,
                tokens,
                first,
                ..
            } => {
                let (m, pd) = (count(*r) as u32, pad4(d) as u32);
                let words = [
                    2,
                    m,
                    d as u32,
                    pd,
                    pd,
                    *tokens as u32,
                    pd,
                    0,
                    0,
                    *first as u32 * pd,
                    0,
                ];
                out.push(Dispatch::new(Kernel::Dit, bg, &words, m as u64 * d as u64));
            }
            Op::LayerNorm { .. } => {
                out.push(layernorm(bg, tok, d, pad4(d), LN_EPS, self.ln_rows_per_wg));
            }
            Op::SelfAttention => {
                let words = [
                    rows as u32,
                    c.ta as u32,
                    c.nhead as u32,
                    hs as u32,
                    pad4(3 * d) as u32,
                    pad4(d) as u32,
                    d as u32,
                    scale,
                    0,
                ];
                let mut att = Dispatch::new(
                    Kernel::Attention,
                    bg,
                    &words,
                    (rows * c.nhead * c.ta) as u64,
                );
                let variant = if self.attention_sg8 && c.ta <= ATTENTION_SG8_TOKENS {
                    Some(attention_sg8(&att.params, self.attention_sg8_vec4))
                } else if self.attention_sg8x32 && c.ta <= ATTENTION_SG8X32_TOKENS {
                    Some(ATTENTION_SG8X32)
                } else {
                    None
                };
                if let Some(v) = variant {
                    att.variant = v;
                    att.invocations = (rows * c.nhead * 8) as u64;
                }
                out.push(att);
            }
            Op::CrossAttention { .. } => {
                let words = [
                    rows as u32,
                    c.ta as u32,
                    c.nhead as u32,
                    hs as u32,
                    pad4(d) as u32,
                    pad4(2 * d) as u32,
                    pad4(d) as u32,
                    d as u32,
                    scale,
                    c.to as u32,
                    eval as u32,
                ];
                out.push(Dispatch::new(
                    Kernel::CrossAttention,
                    bg,
                    &words,
                    (rows * c.nhead * c.ta) as u64,
                ));
            }
        }
    }

    /// The per-call start: the time token's memory and K, V over `evals`
    /// feature rows, and the observation tokens' over `rows` rows of ObsIn.
    pub fn encode_start(
        &self,
        caps: &GemmCaps,
        first_bg: usize,
        evals: usize,
        rows: usize,
        out: &mut Vec<Dispatch>,
    ) {
        for (i, op) in self.time_ops.iter().chain(&self.obs_ops).enumerate() {
            self.encode_op(caps, first_bg + i, op, (rows, evals, 0), out);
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
        let bg0 = first_bg + self.time_ops.len() + self.obs_ops.len();
        for (i, op) in self.eval_ops.iter().enumerate() {
            self.encode_op(caps, bg0 + i, op, (rows, 0, eval), out);
        }
    }
}
