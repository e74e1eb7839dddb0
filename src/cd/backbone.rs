//! What the CleanDiffuser sampler needs of a backbone, and how each
//! architecture provides it. A new backbone is a model file (config,
//! weights by checkpoint name, buffers, bind groups, dispatches) plus one
//! [`Backbone`] impl here and one [`BackboneConfig`] arm; `cd/mod.rs` only
//! talks to [`Net`].

use super::sde::NetTime;
use super::{padded_condition, BackboneConfig};
use crate::gpu::{gemm::GemmCaps, Dispatch, Gpu};
use crate::model::cd_mlp::{CdMlp, MlpBuffers};
use crate::model::chi_transformer::{self, ChiTransformer, ChiTransformerBuffers};
use crate::model::chi_unet::{self, ChiBuffers, ChiUnet1d};
use crate::model::dit1d::{self, ConditionConfig, Dit1d, DitBuffers};
use crate::model::janner_unet::{self, JannerBuffers, JannerUnet1d};
use crate::model::pearce_mlp::{self, PearceBuffers, PearceMlp};
use crate::weights::ModelFile;
use crate::Result;
use std::any::Any;

/// How the sampler's rows meet the network's input and output buffers.
#[derive(Clone, Copy, Debug)]
pub struct Io {
    /// Row strides (floats) of the network's input and output rows.
    pub ld_in: usize,
    pub ld_out: usize,
    /// Values per row: a sample is `per / seg` rows.
    pub seg: usize,
    /// Width of the time embedding the step kernel copies into each input
    /// row after x (the MLPs), or 0.
    pub temb: usize,
}

/// A call's network-side inputs, written before its dispatches run.
pub struct Stage<'a> {
    pub queue: &'a wgpu::Queue,
    pub gemm: &'a GemmCaps,
    /// The backbone's first bind group.
    pub net_bg: usize,
    /// The conditional samples' condition rows (before the condition net).
    pub cond: &'a [f32],
    pub n: usize,
    /// 2 when both CFG halves run as one doubled batch.
    pub passes: usize,
    /// Whether the first `n` rows are conditional (false: every row takes
    /// the null condition).
    pub conditional: bool,
    /// The network time of every evaluation of the call, in order.
    pub times: &'a [NetTime],
}

impl Stage<'_> {
    fn write(&self, buf: &wgpu::Buffer, v: &[f32]) {
        self.queue.write_buffer(buf, 0, bytemuck::cast_slice(v));
    }

    /// Writes every evaluation's time features, in order, to `buf`.
    fn write_times(&self, buf: &wgpu::Buffer, features: impl Fn(NetTime) -> Vec<f32>) {
        let v: Vec<f32> = self.times.iter().flat_map(|&t| features(t)).collect();
        self.write(buf, &v);
    }
}

/// One architecture as the sampler drives it; `Bufs` are a plan's
/// activation buffers.
pub trait Backbone: Send + Sync + 'static {
    type Bufs: Send + Sync + 'static;
    fn dispatches_per_eval(&self, rows: usize) -> usize;
    fn io(&self) -> Io;
    /// Bytes of the largest buffer a plan of `rows` rows and `evals`
    /// evaluations binds (checked against the device's binding limit).
    fn largest_buffer(&self, rows: usize, evals: usize) -> u64;
    fn buffers(&self, gpu: &Gpu, rows: usize, evals: usize) -> Self::Bufs;
    fn input(b: &Self::Bufs) -> &wgpu::Buffer;
    fn output(b: &Self::Bufs) -> &wgpu::Buffer;
    /// Appends the backbone's bind groups; returns the first's index.
    fn bind(
        &self,
        gpu: &Gpu,
        params: &wgpu::Buffer,
        b: &Self::Bufs,
        out: &mut Vec<wgpu::BindGroup>,
    ) -> usize;
    /// Writes the call's time and condition inputs; per-call dispatches
    /// (time MLPs, condition nets) go into `ds`.
    fn stage(&self, s: &Stage, b: &Self::Bufs, ds: &mut Vec<Dispatch>);
    /// One evaluation's dispatches (`eval`: its index in the call, at
    /// network time `t`; the first `cond_rows` rows conditional).
    #[allow(clippy::too_many_arguments)]
    fn encode(
        &self,
        gemm: &GemmCaps,
        net_bg: usize,
        rows: usize,
        eval: usize,
        t: NetTime,
        cond_rows: usize,
        ds: &mut Vec<Dispatch>,
    );
    /// Whether a plan's buffers grow with its evaluations (per-evaluation
    /// time rows); false shares one plan across step counts.
    fn buffers_per_eval(&self) -> bool {
        true
    }
    /// The embedding of every integer step, where the step kernel copies it
    /// into the input rows (the MLPs).
    fn time_table(&self) -> Option<&[f32]> {
        None
    }
    /// Whether the network takes integer steps only.
    fn integer_steps_only(&self) -> bool {
        false
    }
    /// For a single evaluation at `t`: the whole input rows when the host
    /// writes them (the MLPs: x's columns are filled in afterwards), or
    /// None when [`Backbone::stage`] stages the inputs.
    fn predict_input(&self, _cond: &[f32], _n: usize, _t: NetTime) -> Option<Vec<f32>> {
        None
    }
}

/// A [`Backbone`] with its buffers' type erased: what `CleanDiffuser` holds.
pub trait Net: Send + Sync {
    fn dispatches_per_eval(&self, rows: usize) -> usize;
    fn io(&self) -> Io;
    fn largest_buffer(&self, rows: usize, evals: usize) -> u64;
    fn buffers(&self, gpu: &Gpu, rows: usize, evals: usize) -> Box<dyn Any + Send + Sync>;
    fn input<'a>(&self, b: &'a (dyn Any + Send + Sync)) -> &'a wgpu::Buffer;
    fn output<'a>(&self, b: &'a (dyn Any + Send + Sync)) -> &'a wgpu::Buffer;
    fn bind(
        &self,
        gpu: &Gpu,
        params: &wgpu::Buffer,
        b: &(dyn Any + Send + Sync),
        out: &mut Vec<wgpu::BindGroup>,
    ) -> usize;
    fn stage(&self, s: &Stage, b: &(dyn Any + Send + Sync), ds: &mut Vec<Dispatch>);
    #[allow(clippy::too_many_arguments)]
    fn encode(
        &self,
        gemm: &GemmCaps,
        net_bg: usize,
        rows: usize,
        eval: usize,
        t: NetTime,
        cond_rows: usize,
        ds: &mut Vec<Dispatch>,
    );
    fn buffers_per_eval(&self) -> bool;
    fn time_table(&self) -> Option<&[f32]>;
    fn integer_steps_only(&self) -> bool;
    fn predict_input(&self, cond: &[f32], n: usize, t: NetTime) -> Option<Vec<f32>>;
}

fn bufs<B: Backbone>(b: &(dyn Any + Send + Sync)) -> &B::Bufs {
    b.downcast_ref()
        .expect("a plan's buffers are its backbone's")
}

impl<B: Backbone> Net for B {
    fn dispatches_per_eval(&self, rows: usize) -> usize {
        Backbone::dispatches_per_eval(self, rows)
    }
    fn io(&self) -> Io {
        Backbone::io(self)
    }
    fn largest_buffer(&self, rows: usize, evals: usize) -> u64 {
        Backbone::largest_buffer(self, rows, evals)
    }
    fn buffers(&self, gpu: &Gpu, rows: usize, evals: usize) -> Box<dyn Any + Send + Sync> {
        Box::new(Backbone::buffers(self, gpu, rows, evals))
    }
    fn input<'a>(&self, b: &'a (dyn Any + Send + Sync)) -> &'a wgpu::Buffer {
        B::input(bufs::<B>(b))
    }
    fn output<'a>(&self, b: &'a (dyn Any + Send + Sync)) -> &'a wgpu::Buffer {
        B::output(bufs::<B>(b))
    }
    fn bind(
        &self,
        gpu: &Gpu,
        params: &wgpu::Buffer,
        b: &(dyn Any + Send + Sync),
        out: &mut Vec<wgpu::BindGroup>,
    ) -> usize {
        Backbone::bind(self, gpu, params, bufs::<B>(b), out)
    }
    fn stage(&self, s: &Stage, b: &(dyn Any + Send + Sync), ds: &mut Vec<Dispatch>) {
        Backbone::stage(self, s, bufs::<B>(b), ds)
    }
    fn encode(
        &self,
        gemm: &GemmCaps,
        net_bg: usize,
        rows: usize,
        eval: usize,
        t: NetTime,
        cond_rows: usize,
        ds: &mut Vec<Dispatch>,
    ) {
        Backbone::encode(self, gemm, net_bg, rows, eval, t, cond_rows, ds)
    }
    fn buffers_per_eval(&self) -> bool {
        Backbone::buffers_per_eval(self)
    }
    fn time_table(&self) -> Option<&[f32]> {
        Backbone::time_table(self)
    }
    fn integer_steps_only(&self) -> bool {
        Backbone::integer_steps_only(self)
    }
    fn predict_input(&self, cond: &[f32], n: usize, t: NetTime) -> Option<Vec<f32>> {
        Backbone::predict_input(self, cond, n, t)
    }
}

/// Loads the backbone `cfg` names from `file` (`steps`: the discrete
/// diffusion steps the MLPs tabulate their time embedding for).
pub fn load(
    gpu: &Gpu,
    file: &ModelFile,
    cfg: &BackboneConfig,
    steps: usize,
) -> Result<Box<dyn Net>> {
    Ok(match cfg {
        BackboneConfig::Mlp(c) => Box::new(CdMlp::load(gpu, file, c.clone(), steps)?),
        BackboneConfig::Dit(c) => Box::new(Dit1d::load(gpu, file, c.clone())?),
        BackboneConfig::Chi(c) => Box::new(ChiUnet1d::load(gpu, file, c.clone())?),
        BackboneConfig::Pearce(c) => Box::new(PearceMlp::load(gpu, file, c.clone())?),
        BackboneConfig::Janner(c) => Box::new(JannerUnet1d::load(gpu, file, c.clone())?),
        BackboneConfig::ChiT(c) => Box::new(ChiTransformer::load(gpu, file, c.clone())?),
    })
}

/// IDQL's, DQL's and DVInvMlp's MLP: the host writes each input row
/// `[x, time embedding, condition]`; the step kernel fills x and the
/// embedding.
impl CdMlp {
    /// The input rows: the condition on the conditional half, zeros on the
    /// unconditional one (CFG's null condition is zeros after the
    /// condition net).
    fn input_rows(&self, cond: &[f32], n: usize, passes: usize, conditional: bool) -> Vec<f32> {
        let c = &self.cfg;
        let ld = self.ld_in();
        let at = c.act_dim + c.emb_dim;
        let mut v = vec![0.0f32; n * passes * ld];
        if conditional {
            let w = c.cond_width();
            for r in 0..n {
                v[r * ld + at..r * ld + at + w].copy_from_slice(&cond[r * w..(r + 1) * w]);
            }
        }
        v
    }
}

impl Backbone for CdMlp {
    type Bufs = MlpBuffers;
    fn dispatches_per_eval(&self, _rows: usize) -> usize {
        CdMlp::dispatches_per_eval(self)
    }
    fn io(&self) -> Io {
        Io {
            ld_in: self.ld_in(),
            ld_out: self.ld_out(),
            seg: self.cfg.act_dim,
            temb: self.cfg.emb_dim,
        }
    }
    fn largest_buffer(&self, rows: usize, _evals: usize) -> u64 {
        rows as u64 * self.bytes_per_row()
    }
    fn buffers(&self, gpu: &Gpu, rows: usize, _evals: usize) -> MlpBuffers {
        CdMlp::buffers(self, gpu, rows)
    }
    fn input(b: &MlpBuffers) -> &wgpu::Buffer {
        &b.input
    }
    fn output(b: &MlpBuffers) -> &wgpu::Buffer {
        &b.out
    }
    fn bind(
        &self,
        gpu: &Gpu,
        params: &wgpu::Buffer,
        b: &MlpBuffers,
        out: &mut Vec<wgpu::BindGroup>,
    ) -> usize {
        CdMlp::bind(self, gpu, params, b, out)
    }
    fn stage(&self, s: &Stage, b: &MlpBuffers, _ds: &mut Vec<Dispatch>) {
        let v = self.input_rows(s.cond, s.n, s.passes, s.conditional);
        s.write(&b.input, &v);
    }
    fn encode(
        &self,
        gemm: &GemmCaps,
        net_bg: usize,
        rows: usize,
        _eval: usize,
        _t: NetTime,
        _cond_rows: usize,
        ds: &mut Vec<Dispatch>,
    ) {
        CdMlp::encode(self, gemm, net_bg, rows, ds)
    }
    fn buffers_per_eval(&self) -> bool {
        false
    }
    fn time_table(&self) -> Option<&[f32]> {
        Some(&self.temb)
    }
    fn integer_steps_only(&self) -> bool {
        true
    }
    fn predict_input(&self, cond: &[f32], n: usize, t: NetTime) -> Option<Vec<f32>> {
        let NetTime::Int(k) = t else {
            return None;
        };
        let (ld, per, emb) = (self.ld_in(), self.cfg.act_dim, self.cfg.emb_dim);
        let mut v = self.input_rows(cond, n, 1, true);
        let te = &self.temb[k as usize * emb..(k as usize + 1) * emb];
        for r in 0..n {
            v[r * ld + per..r * ld + per + emb].copy_from_slice(te);
        }
        Some(v)
    }
}

impl Backbone for Dit1d {
    type Bufs = DitBuffers;
    fn dispatches_per_eval(&self, _rows: usize) -> usize {
        Dit1d::dispatches_per_eval(self)
    }
    fn io(&self) -> Io {
        let w = self.cfg.in_dim;
        Io {
            ld_in: dit1d::pad4(w),
            ld_out: dit1d::pad4(w),
            seg: w,
            temb: 0,
        }
    }
    fn largest_buffer(&self, rows: usize, evals: usize) -> u64 {
        Dit1d::largest_buffer(self, rows, evals)
    }
    fn buffers(&self, gpu: &Gpu, rows: usize, evals: usize) -> DitBuffers {
        Dit1d::buffers(self, gpu, rows, evals)
    }
    fn input(b: &DitBuffers) -> &wgpu::Buffer {
        b.get(dit1d::Buf::In)
    }
    fn output(b: &DitBuffers) -> &wgpu::Buffer {
        b.get(dit1d::Buf::Out)
    }
    fn bind(
        &self,
        gpu: &Gpu,
        params: &wgpu::Buffer,
        b: &DitBuffers,
        out: &mut Vec<wgpu::BindGroup>,
    ) -> usize {
        Dit1d::bind(self, gpu, params, b, out)
    }
    fn stage(&self, s: &Stage, b: &DitBuffers, ds: &mut Vec<Dispatch>) {
        use dit1d::Buf;
        let target = match self.cfg.timestep_emb_type {
            // Positional: the features are the embedding.
            dit1d::TimeEmbedding::Positional => Buf::Time,
            dit1d::TimeEmbedding::Fourier => Buf::TimeFeatures,
        };
        s.write_times(b.get(target), |t| self.time_features(t));
        let ld = dit1d::pad4(self.cfg.emb_dim);
        let padded = |w: usize| padded_condition(s.cond, w, s.n);
        match (&self.cfg.condition, s.conditional) {
            (Some(ConditionConfig::Mlp { in_dim, .. }), true) => {
                s.write(b.get(Buf::CondIn), &padded(*in_dim))
            }
            (Some(ConditionConfig::Identity), true) => {
                s.write(b.get(Buf::Cond), &padded(self.cfg.emb_dim))
            }
            // Unconditional rows are zeros (the null condition); a plan
            // may have held conditional rows on an earlier call.
            _ => s.write(b.get(Buf::Cond), &vec![0.0f32; s.n * ld]),
        }
        let mlp = matches!(self.cfg.condition, Some(ConditionConfig::Mlp { .. }));
        self.encode_start(
            s.gemm,
            s.net_bg,
            s.times.len(),
            s.n,
            s.conditional && mlp,
            ds,
        );
    }
    fn encode(
        &self,
        gemm: &GemmCaps,
        net_bg: usize,
        rows: usize,
        eval: usize,
        _t: NetTime,
        _cond_rows: usize,
        ds: &mut Vec<Dispatch>,
    ) {
        Dit1d::encode(self, gemm, net_bg, rows, eval, ds)
    }
}

impl Backbone for ChiUnet1d {
    type Bufs = ChiBuffers;
    fn dispatches_per_eval(&self, rows: usize) -> usize {
        ChiUnet1d::dispatches_per_eval(self, rows)
    }
    // Token-major rows of act_dim; the net permutes them itself.
    fn io(&self) -> Io {
        let a = self.cfg.act_dim;
        Io {
            ld_in: a,
            ld_out: a,
            seg: a,
            temb: 0,
        }
    }
    fn largest_buffer(&self, rows: usize, evals: usize) -> u64 {
        ChiUnet1d::largest_buffer(self, rows, evals)
    }
    fn buffers(&self, gpu: &Gpu, rows: usize, evals: usize) -> ChiBuffers {
        ChiUnet1d::buffers(self, gpu, rows, evals)
    }
    fn input(b: &ChiBuffers) -> &wgpu::Buffer {
        b.get(chi_unet::Buf::In)
    }
    fn output(b: &ChiBuffers) -> &wgpu::Buffer {
        b.get(chi_unet::Buf::Out)
    }
    fn bind(
        &self,
        gpu: &Gpu,
        params: &wgpu::Buffer,
        b: &ChiBuffers,
        out: &mut Vec<wgpu::BindGroup>,
    ) -> usize {
        ChiUnet1d::bind(self, gpu, params, b, out)
    }
    fn stage(&self, s: &Stage, b: &ChiBuffers, ds: &mut Vec<Dispatch>) {
        use chi_unet::Buf;
        s.write_times(b.get(Buf::TimeFeatures), |t| self.time_features(t));
        // Every row's observations (zeros on the unconditional half and for
        // an unconditional call: the null condition).
        let src = if s.conditional { s.cond } else { &[] };
        let v = padded_condition(src, self.cfg.cond_dim(), s.n * s.passes);
        s.write(b.get(Buf::CondIn), &v);
        self.encode_start(s.gemm, s.net_bg, s.times.len(), s.n * s.passes, ds);
    }
    fn encode(
        &self,
        gemm: &GemmCaps,
        net_bg: usize,
        rows: usize,
        eval: usize,
        _t: NetTime,
        _cond_rows: usize,
        ds: &mut Vec<Dispatch>,
    ) {
        ChiUnet1d::encode(self, gemm, net_bg, rows, eval, ds)
    }
}

impl Backbone for PearceMlp {
    type Bufs = PearceBuffers;
    fn dispatches_per_eval(&self, _rows: usize) -> usize {
        PearceMlp::dispatches_per_eval(self)
    }
    fn io(&self) -> Io {
        let a = self.cfg.act_dim;
        Io {
            ld_in: dit1d::pad4(a),
            ld_out: dit1d::pad4(a),
            seg: a,
            temb: 0,
        }
    }
    fn largest_buffer(&self, rows: usize, evals: usize) -> u64 {
        PearceMlp::largest_buffer(self, rows, evals)
    }
    fn buffers(&self, gpu: &Gpu, rows: usize, evals: usize) -> PearceBuffers {
        PearceMlp::buffers(self, gpu, rows, evals)
    }
    fn input(b: &PearceBuffers) -> &wgpu::Buffer {
        b.get(pearce_mlp::Buf::In)
    }
    fn output(b: &PearceBuffers) -> &wgpu::Buffer {
        b.get(pearce_mlp::Buf::Out)
    }
    fn bind(
        &self,
        gpu: &Gpu,
        params: &wgpu::Buffer,
        b: &PearceBuffers,
        out: &mut Vec<wgpu::BindGroup>,
    ) -> usize {
        PearceMlp::bind(self, gpu, params, b, out)
    }
    fn stage(&self, s: &Stage, b: &PearceBuffers, ds: &mut Vec<Dispatch>) {
        use pearce_mlp::Buf;
        s.write_times(b.get(Buf::TimeFeatures), |t| self.time_features(t));
        // The conditional samples' frames, one row per frame.
        let src = if s.conditional { s.cond } else { &[] };
        let v = padded_condition(src, self.cfg.obs_dim, s.n * self.cfg.to);
        s.write(b.get(Buf::CondIn), &v);
        let cond_rows = if s.conditional { s.n } else { 0 };
        self.encode_start(s.gemm, s.net_bg, s.times.len(), cond_rows, ds);
    }
    fn encode(
        &self,
        gemm: &GemmCaps,
        net_bg: usize,
        rows: usize,
        eval: usize,
        t: NetTime,
        cond_rows: usize,
        ds: &mut Vec<Dispatch>,
    ) {
        PearceMlp::encode(self, gemm, net_bg, rows, cond_rows, eval, t, ds)
    }
}

impl Backbone for JannerUnet1d {
    type Bufs = JannerBuffers;
    fn dispatches_per_eval(&self, rows: usize) -> usize {
        JannerUnet1d::dispatches_per_eval(self, rows)
    }
    fn io(&self) -> Io {
        let w = self.cfg.in_dim;
        Io {
            ld_in: w,
            ld_out: w,
            seg: w,
            temb: 0,
        }
    }
    fn largest_buffer(&self, rows: usize, evals: usize) -> u64 {
        JannerUnet1d::largest_buffer(self, rows, evals)
    }
    fn buffers(&self, gpu: &Gpu, rows: usize, evals: usize) -> JannerBuffers {
        JannerUnet1d::buffers(self, gpu, rows, evals)
    }
    fn input(b: &JannerBuffers) -> &wgpu::Buffer {
        b.get(janner_unet::Buf::In)
    }
    fn output(b: &JannerBuffers) -> &wgpu::Buffer {
        b.get(janner_unet::Buf::Out)
    }
    fn bind(
        &self,
        gpu: &Gpu,
        params: &wgpu::Buffer,
        b: &JannerBuffers,
        out: &mut Vec<wgpu::BindGroup>,
    ) -> usize {
        JannerUnet1d::bind(self, gpu, params, b, out)
    }
    fn stage(&self, s: &Stage, b: &JannerBuffers, ds: &mut Vec<Dispatch>) {
        use janner_unet::Buf;
        s.write_times(b.get(self.time_target()), |t| self.time_features(t));
        // Every row's condition embedding starts at zero (the null
        // condition, and the unconditional half); the conditional rows then
        // get the condition or the condition MLP's output.
        let (e, cd) = (self.cfg.emb_dim, self.cfg.cond_dim());
        let rows = s.n * s.passes;
        let mut rows_v = padded_condition(&[], e, rows);
        match (&self.cfg.condition, s.conditional) {
            (Some(ConditionConfig::Identity), true) => {
                rows_v = padded_condition(s.cond, e, rows);
            }
            (Some(ConditionConfig::Mlp { .. }), true) => {
                let v = padded_condition(s.cond, cd, s.n);
                s.write(b.get(Buf::CondIn), &v);
            }
            _ => {}
        }
        s.write(b.get(Buf::Cond), &rows_v);
        let mlp = matches!(self.cfg.condition, Some(ConditionConfig::Mlp { .. }));
        let cond_rows = if s.conditional && mlp { s.n } else { 0 };
        self.encode_start(s.gemm, s.net_bg, s.times.len(), cond_rows, ds);
    }
    fn encode(
        &self,
        gemm: &GemmCaps,
        net_bg: usize,
        rows: usize,
        eval: usize,
        _t: NetTime,
        _cond_rows: usize,
        ds: &mut Vec<Dispatch>,
    ) {
        JannerUnet1d::encode(self, gemm, net_bg, rows, eval, ds)
    }
}

impl Backbone for ChiTransformer {
    type Bufs = ChiTransformerBuffers;
    fn dispatches_per_eval(&self, _rows: usize) -> usize {
        ChiTransformer::dispatches_per_eval(self)
    }
    fn io(&self) -> Io {
        let a = self.cfg.act_dim;
        Io {
            ld_in: dit1d::pad4(a),
            ld_out: dit1d::pad4(a),
            seg: a,
            temb: 0,
        }
    }
    fn largest_buffer(&self, rows: usize, evals: usize) -> u64 {
        ChiTransformer::largest_buffer(self, rows, evals)
    }
    fn buffers(&self, gpu: &Gpu, rows: usize, evals: usize) -> ChiTransformerBuffers {
        ChiTransformer::buffers(self, gpu, rows, evals)
    }
    fn input(b: &ChiTransformerBuffers) -> &wgpu::Buffer {
        b.get(chi_transformer::Buf::In)
    }
    fn output(b: &ChiTransformerBuffers) -> &wgpu::Buffer {
        b.get(chi_transformer::Buf::Out)
    }
    fn bind(
        &self,
        gpu: &Gpu,
        params: &wgpu::Buffer,
        b: &ChiTransformerBuffers,
        out: &mut Vec<wgpu::BindGroup>,
    ) -> usize {
        ChiTransformer::bind(self, gpu, params, b, out)
    }
    fn stage(&self, s: &Stage, b: &ChiTransformerBuffers, ds: &mut Vec<Dispatch>) {
        use chi_transformer::Buf;
        s.write_times(b.get(Buf::TimeFeatures), |t| self.time_features(t));
        // One row per (sample, frame): the conditional half's observations,
        // zeros elsewhere (the null condition).
        let src = if s.conditional { s.cond } else { &[] };
        let v = padded_condition(src, self.cfg.obs_dim, s.n * s.passes * self.cfg.to);
        s.write(b.get(Buf::ObsIn), &v);
        self.encode_start(s.gemm, s.net_bg, s.times.len(), s.n * s.passes, ds);
    }
    fn encode(
        &self,
        gemm: &GemmCaps,
        net_bg: usize,
        rows: usize,
        eval: usize,
        _t: NetTime,
        _cond_rows: usize,
        ds: &mut Vec<Dispatch>,
    ) {
        ChiTransformer::encode(self, gemm, net_bg, rows, eval, ds)
    }
}
