//! Decision Diffuser's noise network `TemporalUnet` (upstream
//! `diffuser/models/temporal.py`, `helpers.py`; docs/decision-diffuser.md §1),
//! returns-conditioned, evaluated for both classifier-free guidance halves as
//! one doubled batch.
//!
//! The convolutional trunk is [`crate::model::unet1d`] (Janner naming, 8
//! GroupNorm groups, the blocks' `Linear(Mish(e))` time biases
//! added after the first GroupNorm). The sinusoid and the time and returns
//! MLPs run on the host in f64 (they depend only on t and on the returns
//! value): the time MLP is tabulated for every t at load.

use super::unet1d::{GatherBuffers, Groups, Naming, TrunkBuffers, Unet1d, Unet1dSpec};
pub use super::unet1d::{Input, View};
use crate::gpu::{gemm, Dispatch, Gpu};
use crate::weights::{Expected, ModelFile};
use crate::{Error, Result};
use serde::{Deserialize, Serialize};

/// The network's shape: what `TemporalUnet(horizon, transition_dim,
/// dim, dim_mults, kernel_size)` was built with (returns_condition on,
/// GroupNorm with 8 groups, Mish: upstream's fixed choices).
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct TemporalUnetConfig {
    /// `transition_dim` = `observation_dim` (O): the diffused array holds observations only.
    pub obs_dim: usize,
    /// `horizon` (H).
    pub horizon: usize,
    pub dim: usize,
    pub dim_mults: Vec<usize>,
    /// Width of every `Conv1dBlock`, final_conv's included (upstream default 5).
    #[serde(default = "default_kernel")]
    pub kernel_size: usize,
}

pub fn default_kernel() -> usize {
    KERNEL
}

pub fn is_default_kernel(k: &usize) -> bool {
    *k == KERNEL
}

/// GroupNorm groups in every `Conv1dBlock` (upstream `n_groups=8`).
pub const GROUPS: usize = 8;
/// Upstream's default `kernel_size`.
pub const KERNEL: usize = 5;

impl TemporalUnetConfig {
    /// Channel widths `[O, dim * m_1, dim * m_2, ...]`.
    pub fn widths(&self) -> Vec<usize> {
        std::iter::once(self.obs_dim)
            .chain(self.dim_mults.iter().map(|m| self.dim * m))
            .collect()
    }

    pub fn levels(&self) -> usize {
        self.dim_mults.len()
    }

    /// Sequence length at each down level: H, ceil(H/2), ...
    pub fn lengths(&self) -> Vec<usize> {
        let mut l = vec![self.horizon];
        for i in 1..self.levels() {
            l.push(l[i - 1].div_ceil(2));
        }
        l
    }

    /// What upstream needs of the shape (it fails, or misaligns the skips,
    /// otherwise); a message per problem.
    pub fn validate(&self) -> std::result::Result<(), String> {
        let mut bad = Vec::new();
        if self.obs_dim == 0 || self.horizon == 0 || self.dim == 0 {
            bad.push("obs_dim, horizon and dim must be positive".to_string());
        }
        if self.dim_mults.is_empty() || self.dim_mults.contains(&0) {
            bad.push(format!(
                "dim_mults {:?} must be a non-empty list of positive integers",
                self.dim_mults
            ));
        }
        if !self.dim.is_multiple_of(2) || self.dim < 4 {
            bad.push(format!(
                "dim {} must be even and at least 4 (the sinusoidal embedding has dim/2 - 1 > 0)",
                self.dim
            ));
        }
        // final_conv is Conv1dBlock(dim, dim): the last up block (or, with one
        // level, the mid blocks) must give dim channels.
        if self.dim_mults.first().is_some_and(|&m| m != 1) {
            bad.push(format!(
                "dim_mults {:?}: the first multiplier must be 1 (upstream's final_conv takes \
                 dim channels)",
                self.dim_mults
            ));
        }
        let k = self.kernel_size;
        if k.is_multiple_of(2) || k > super::unet1d::MAX_KERNEL {
            bad.push(format!(
                "kernel_size {k}: expected an odd size up to {} (padding k // 2 keeps the length)",
                super::unet1d::MAX_KERNEL
            ));
        }
        for w in self.widths().iter().skip(1) {
            if w % GROUPS != 0 {
                bad.push(format!(
                    "width {w} (dim x mult) is not divisible by the {GROUPS} GroupNorm groups"
                ));
                break;
            }
        }
        if !self.dim_mults.is_empty() {
            let f = 1usize << (self.levels() - 1).min(30);
            if !self.horizon.is_multiple_of(f) {
                bad.push(format!(
                    "horizon {} must be divisible by 2^(levels-1) = {f} ({} levels): \
                     the up path doubles lengths the down path rounded up",
                    self.horizon,
                    self.levels()
                ));
            }
        }
        if bad.is_empty() {
            Ok(())
        } else {
            Err(bad.join("; "))
        }
    }

    /// The shared trunk's shape.
    pub fn spec(&self) -> Unet1dSpec {
        Unet1dSpec {
            prefix: "model.",
            naming: Naming::Janner,
            widths: self.widths(),
            horizon: self.horizon,
            kernel: self.kernel_size,
            final_kernel: self.kernel_size,
            cond_in: 2 * self.dim,
            gather: Some((self.dim, self.dim)),
            film: false,
            groups: Groups::Fixed(GROUPS),
        }
    }

    /// Every `model.*` tensor of the upstream state_dict, with its shape.
    pub fn expected_tensors(&self) -> Vec<Expected> {
        let d = self.dim;
        let mut e = vec![
            Expected::required("model.time_mlp.1.weight", &[4 * d, d]),
            Expected::required("model.time_mlp.1.bias", &[4 * d]),
            Expected::required("model.time_mlp.3.weight", &[d, 4 * d]),
            Expected::required("model.time_mlp.3.bias", &[d]),
            Expected::required("model.returns_mlp.0.weight", &[d, 1]),
            Expected::required("model.returns_mlp.0.bias", &[d]),
            Expected::required("model.returns_mlp.2.weight", &[4 * d, d]),
            Expected::required("model.returns_mlp.2.bias", &[4 * d]),
            Expected::required("model.returns_mlp.4.weight", &[d, 4 * d]),
            Expected::required("model.returns_mlp.4.bias", &[d]),
        ];
        e.extend(self.spec().expected_tensors());
        e
    }
}

/// The per-plan buffers the network's bind groups name.
pub struct NetBuffers<'a> {
    /// The activation arena (the sampler state lives in it too).
    pub arena: &'a wgpu::Buffer,
    /// Mish(e) rows and the time biases (from [`Unet1d::plan_buffers`]).
    pub e: &'a wgpu::Buffer,
    pub tb: &'a wgpu::Buffer,
    /// The trunk's GEMM convolutions' im2col rows and outputs.
    pub cols: &'a wgpu::Buffer,
    pub conv_out: &'a wgpu::Buffer,
    /// [batch, dim] Mish(returns_emb) rows of the conditional half.
    pub remb: &'a wgpu::Buffer,
    /// Per-row timesteps (u32), read when an evaluation asks for them.
    pub rowt: &'a wgpu::Buffer,
}

/// TemporalUnet: the shared trunk plus its host-side time and returns MLPs.
pub struct TemporalUnet {
    pub cfg: TemporalUnetConfig,
    pub trunk: Unet1d,
    /// Mish(time_mlp(sinusoid(t))) for t = 0..steps: [steps, dim].
    temb: wgpu::Buffer,
    steps: usize,
    host: HostMlps,
    pub weight_bytes: u64,
}

impl std::ops::Deref for TemporalUnet {
    type Target = Unet1d;
    fn deref(&self) -> &Unet1d {
        &self.trunk
    }
}

/// The two small MLPs upstream runs before the U-Net, kept on the host.
struct HostMlps {
    time: [(Vec<f32>, Vec<f32>, usize, usize); 2],
    returns: [(Vec<f32>, Vec<f32>, usize, usize); 3],
}

/// Mish in f64: x tanh(softplus(x)) (torch: x * tanh(log1p(exp(x)))).
pub fn mish(x: f64) -> f64 {
    if x > 20.0 {
        return x;
    }
    x * x.exp().ln_1p().tanh()
}

/// y = W x + b with W [n, k] row-major, accumulated in f64.
fn linear64(w: &[f32], b: &[f32], n: usize, k: usize, x: &[f64]) -> Vec<f64> {
    (0..n)
        .map(|r| {
            let row = &w[r * k..(r + 1) * k];
            b[r] as f64 + row.iter().zip(x).map(|(&a, &v)| a as f64 * v).sum::<f64>()
        })
        .collect()
}

fn round(v: &[f64]) -> Vec<f32> {
    v.iter().map(|&x| x as f32).collect()
}

/// Upstream `SinusoidalPosEmb(dim)(t)` in torch's f32 recipe: frequencies
/// `exp(j * -(ln 1e4 / (half - 1)))` with the product in f32, arguments
/// `f32(t) * f_j` in f32, then `[sin, cos]` (sin first) of those arguments.
pub fn sinusoidal_emb(dim: usize, t: f32) -> Vec<f32> {
    let half = dim / 2;
    let c = -((10000f64).ln() / (half as f64 - 1.0)) as f32;
    let args: Vec<f32> = (0..half)
        .map(|j| {
            let f = ((j as f32 * c) as f64).exp() as f32;
            t * f
        })
        .collect();
    let mut out: Vec<f32> = args.iter().map(|&a| (a as f64).sin() as f32).collect();
    out.extend(args.iter().map(|&a| (a as f64).cos() as f32));
    out
}

impl HostMlps {
    fn load(file: &ModelFile, d: usize) -> Result<Self> {
        let t = |name: &str, n: usize, k: usize| -> Result<(Vec<f32>, Vec<f32>, usize, usize)> {
            Ok((
                file.get(&format!("model.{name}.weight"))?.data.clone(),
                file.get(&format!("model.{name}.bias"))?.data.clone(),
                n,
                k,
            ))
        };
        Ok(HostMlps {
            time: [t("time_mlp.1", 4 * d, d)?, t("time_mlp.3", d, 4 * d)?],
            returns: [
                t("returns_mlp.0", d, 1)?,
                t("returns_mlp.2", 4 * d, d)?,
                t("returns_mlp.4", d, 4 * d)?,
            ],
        })
    }

    /// `time_mlp`: Linear, Mish, Linear on the sinusoid.
    fn time(&self, sinusoid: &[f32]) -> Vec<f32> {
        let [(w1, b1, n1, k1), (w2, b2, n2, k2)] = &self.time;
        let x: Vec<f64> = sinusoid.iter().map(|&v| v as f64).collect();
        let h: Vec<f64> = round(&linear64(w1, b1, *n1, *k1, &x))
            .iter()
            .map(|&v| mish(v as f64) as f32 as f64)
            .collect();
        round(&linear64(w2, b2, *n2, *k2, &h))
    }

    /// `returns_mlp`: Linear, Mish, Linear, Mish, Linear on the scalar return.
    fn returns(&self, r: f32) -> Vec<f32> {
        let mut x = vec![r as f64];
        for (i, (w, b, n, k)) in self.returns.iter().enumerate() {
            let y = round(&linear64(w, b, *n, *k, &x));
            x = if i < 2 {
                y.iter().map(|&v| mish(v as f64) as f32 as f64).collect()
            } else {
                y.iter().map(|&v| v as f64).collect()
            };
        }
        x.iter().map(|&v| v as f32).collect()
    }
}

impl TemporalUnet {
    /// Uploads the `model.*` tensors of `file` (already checked against
    /// [`TemporalUnetConfig::expected_tensors`]); `steps` timesteps get a
    /// time-embedding table.
    pub fn load(
        gpu: &Gpu,
        file: &ModelFile,
        cfg: TemporalUnetConfig,
        steps: usize,
    ) -> Result<Self> {
        cfg.validate().map_err(|reason| Error::BadMetadata {
            path: file.path.clone(),
            reason,
        })?;
        let d = cfg.dim;
        let trunk = Unet1d::load(gpu, file, cfg.spec())?;
        let host = HostMlps::load(file, d)?;
        let mut table = Vec::with_capacity(steps * d);
        for t in 0..steps {
            let temb = host.time(&sinusoidal_emb(d, t as f32));
            table.extend(temb.iter().map(|&v| mish(v as f64) as f32));
        }
        let temb = gpu.upload_weights("time embedding table", &table)?;
        let weight_bytes = trunk.weight_bytes + temb.size();
        Ok(TemporalUnet {
            cfg,
            trunk,
            temb,
            steps,
            host,
            weight_bytes,
        })
    }

    /// `time_mlp(sinusoid(t))` (upstream's `t`, before the U-Net).
    pub fn time_emb(&self, t: f32) -> Vec<f32> {
        self.host.time(&sinusoidal_emb(self.cfg.dim, t))
    }

    /// `returns_mlp(returns)`.
    pub fn returns_emb(&self, r: f32) -> Vec<f32> {
        self.host.returns(r)
    }

    /// Mish(returns_mlp(r)) for each row: the conditional rows of the
    /// conditioning the GPU gathers ([rows, dim]).
    pub fn returns_table(&self, returns: &[f32]) -> Vec<f32> {
        returns
            .iter()
            .flat_map(|&r| {
                self.returns_emb(r)
                    .into_iter()
                    .map(|v| mish(v as f64) as f32)
            })
            .collect()
    }

    /// Bind groups of one plan, pushed onto `out`; returns the first index.
    pub fn bind(
        &self,
        gpu: &Gpu,
        params: &wgpu::Buffer,
        b: &NetBuffers,
        out: &mut Vec<wgpu::BindGroup>,
    ) -> usize {
        self.trunk.bind(
            gpu,
            params,
            &TrunkBuffers {
                arena: b.arena,
                e: b.e,
                tb: b.tb,
                cols: b.cols,
                conv_out: b.conv_out,
                gather: Some(GatherBuffers {
                    time: &self.temb,
                    cond: b.remb,
                    rowt: b.rowt,
                }),
            },
            out,
        )
    }

    /// The dispatches of one evaluation of `rows` rows (the first
    /// `cond_rows` conditional) at timestep `t` (or per row from `rowt` when
    /// `per_row_t`), reading x from `input`, writing eps to
    /// [`Unet1d::eps_offset`].
    #[allow(clippy::too_many_arguments)]
    pub fn encode(
        &self,
        gemm_caps: &gemm::GemmCaps,
        first_bg: usize,
        rows: usize,
        cond_rows: usize,
        t: usize,
        per_row_t: bool,
        input: Input,
        out: &mut Vec<Dispatch>,
    ) {
        debug_assert!(t < self.steps);
        self.trunk.encode(
            gemm_caps, first_bg, rows, cond_rows, t, per_row_t, input, out,
        );
    }
}
