//! Decision Diffuser's noise network `TemporalUnet` (upstream
//! `diffuser/models/temporal.py`, `helpers.py`; docs/decision-diffuser.md §1),
//! returns-conditioned, evaluated for both classifier-free guidance halves as
//! one doubled batch.
//!
//! Layout: activations are channels-first rows `[C, L]` (upstream's own
//! layout), all of them views into one activation arena bound read_write, so
//! the skip concatenation `cat[x, skip]` costs nothing: both halves are
//! written straight into their channel ranges of one region. Convolutions
//! (`conv1d.wgsl`) and GroupNorm + Mish + addend (`groupnorm.wgsl`) are the
//! network's kernels; the per-block `Linear(Mish(e))` time biases of every
//! residual block are one `Kernel::Linear` GEMM per evaluation over
//! `Mish(e)` rows (`temporal_embed.wgsl` gathers them). The sinusoid and the
//! time and returns MLPs run on the host in f64 (they depend only on t and on
//! the returns value): the time MLP is tabulated for every t at load.

use crate::gpu::kernels::{CONV1D_SG8, CONV1D_SG8_TAPS, GROUPNORM_SUBGROUP};
use crate::gpu::{gemm, Dispatch, Gpu, Kernel};
use crate::weights::{Expected, ModelFile};
use crate::{Error, Result};
use serde::{Deserialize, Serialize};

/// The network's shape: what `TemporalUnet(horizon, transition_dim,
/// dim, dim_mults)` was built with (returns_condition on, kernel size 5,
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
}

/// GroupNorm groups in every `Conv1dBlock` (upstream `n_groups=8`).
pub const GROUPS: usize = 8;
/// Kernel size of every `Conv1dBlock` (upstream `kernel_size=5`).
pub const KERNEL: usize = 5;
const GN_EPS: f32 = 1e-5;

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
        for s in self.stages() {
            match s {
                Stage::Block { name, ci, co, .. } => {
                    let p = format!("model.{name}");
                    for (k, cin) in [(0, ci), (1, co)] {
                        e.push(Expected::required(
                            format!("{p}.blocks.{k}.block.0.weight"),
                            &[co, cin, KERNEL],
                        ));
                        e.push(Expected::required(
                            format!("{p}.blocks.{k}.block.0.bias"),
                            &[co],
                        ));
                        for t in ["weight", "bias"] {
                            e.push(Expected::required(
                                format!("{p}.blocks.{k}.block.2.{t}"),
                                &[co],
                            ));
                        }
                    }
                    e.push(Expected::required(
                        format!("{p}.time_mlp.1.weight"),
                        &[co, 2 * d],
                    ));
                    e.push(Expected::required(format!("{p}.time_mlp.1.bias"), &[co]));
                    if ci != co {
                        e.push(Expected::required(
                            format!("{p}.residual_conv.weight"),
                            &[co, ci, 1],
                        ));
                        e.push(Expected::required(format!("{p}.residual_conv.bias"), &[co]));
                    }
                }
                Stage::Down { name, c, .. } => {
                    e.push(Expected::required(
                        format!("model.{name}.conv.weight"),
                        &[c, c, 3],
                    ));
                    e.push(Expected::required(format!("model.{name}.conv.bias"), &[c]));
                }
                Stage::Up { name, c, .. } => {
                    e.push(Expected::required(
                        format!("model.{name}.conv.weight"),
                        &[c, c, 4],
                    ));
                    e.push(Expected::required(format!("model.{name}.conv.bias"), &[c]));
                }
            }
        }
        e.push(Expected::required(
            "model.final_conv.0.block.0.weight",
            &[d, d, KERNEL],
        ));
        e.push(Expected::required("model.final_conv.0.block.0.bias", &[d]));
        e.push(Expected::required(
            "model.final_conv.0.block.2.weight",
            &[d],
        ));
        e.push(Expected::required("model.final_conv.0.block.2.bias", &[d]));
        e.push(Expected::required(
            "model.final_conv.1.weight",
            &[self.obs_dim, d, 1],
        ));
        e.push(Expected::required(
            "model.final_conv.1.bias",
            &[self.obs_dim],
        ));
        e
    }

    /// The network's stages in forward order, with where each reads and
    /// writes (final_conv aside).
    fn stages(&self) -> Vec<Stage> {
        let w = self.widths();
        let l = self.lengths();
        let n = self.levels();
        // Up level j concatenates onto the skip of down level n-1-j: region
        // Cat(j) holds [x (w[i+1] channels), skip (w[i+1])] at length l[i].
        let skip_of = |i: usize| -> Src {
            if i == 0 {
                Src::Region(Reg::Skip0, 0)
            } else {
                Src::Region(Reg::Cat(n - 1 - i), w[i + 1])
            }
        };
        let mut s = Vec::new();
        for i in 0..n {
            let (ci, co, len) = (w[i], w[i + 1], l[i]);
            let input = if i == 0 {
                Src::Input
            } else {
                Src::Region(Reg::Down(i - 1), 0)
            };
            s.push(Stage::Block {
                name: format!("downs.{i}.0"),
                ci,
                co,
                len,
                input,
                output: Src::Region(Reg::Block(format!("downs.{i}.0")), 0),
            });
            s.push(Stage::Block {
                name: format!("downs.{i}.1"),
                ci: co,
                co,
                len,
                input: Src::Region(Reg::Block(format!("downs.{i}.0")), 0),
                output: skip_of(i),
            });
            if i + 1 < n {
                s.push(Stage::Down {
                    name: format!("downs.{i}.2"),
                    c: co,
                    len,
                    input: skip_of(i),
                    output: Src::Region(Reg::Down(i), 0),
                });
            }
        }
        let deep = w[n];
        let len = l[n - 1];
        // The stage feeding up level j (or final_conv after the last one).
        let up_input = |j: usize| -> Src {
            if j + 1 < n {
                Src::Region(Reg::Cat(j), 0)
            } else {
                Src::Region(Reg::FinalIn, 0)
            }
        };
        s.push(Stage::Block {
            name: "mid_block1".into(),
            ci: deep,
            co: deep,
            len,
            input: skip_of(n - 1),
            output: Src::Region(Reg::Block("mid_block1".into()), 0),
        });
        s.push(Stage::Block {
            name: "mid_block2".into(),
            ci: deep,
            co: deep,
            len,
            input: Src::Region(Reg::Block("mid_block1".into()), 0),
            output: up_input(0),
        });
        for j in 0..n.saturating_sub(1) {
            let i = n - 1 - j;
            let (cin, cout, len) = (2 * w[i + 1], w[i], l[i]);
            let a = Src::Region(Reg::Block(format!("ups.{j}.0")), 0);
            let b = Src::Region(Reg::Block(format!("ups.{j}.1")), 0);
            s.push(Stage::Block {
                name: format!("ups.{j}.0"),
                ci: cin,
                co: cout,
                len,
                input: Src::Region(Reg::Cat(j), 0),
                output: a.clone(),
            });
            s.push(Stage::Block {
                name: format!("ups.{j}.1"),
                ci: cout,
                co: cout,
                len,
                input: a,
                output: b.clone(),
            });
            s.push(Stage::Up {
                name: format!("ups.{j}.2"),
                c: cout,
                len,
                input: b,
                output: up_input(j + 1),
            });
        }
        s
    }
}

/// Where a stage reads or writes: the network input (the sampler's x, shared
/// by both CFG halves) or a region at a channel offset.
#[derive(Clone, Debug, PartialEq)]
enum Src {
    Input,
    Region(Reg, usize),
}

#[derive(Clone, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
enum Reg {
    /// A residual block's own output.
    Block(String),
    /// The skip of down level 0 (upstream pushes it and never uses it).
    Skip0,
    /// Down level i's downsampled output.
    Down(usize),
    /// Up level j's input: [x, skip of level n-1-j].
    Cat(usize),
    FinalIn,
    FinalConv0,
    Eps,
    Scratch1,
    Scratch2,
}

#[derive(Clone, Debug)]
enum Stage {
    Block {
        name: String,
        ci: usize,
        co: usize,
        len: usize,
        input: Src,
        output: Src,
    },
    Down {
        name: String,
        c: usize,
        len: usize,
        input: Src,
        output: Src,
    },
    Up {
        name: String,
        c: usize,
        len: usize,
        input: Src,
        output: Src,
    },
}

/// A region of the arena: `channels` x `len` floats per network row, for all
/// rows, after the regions laid out before it.
#[derive(Clone, Copy, Debug)]
struct Region {
    /// Floats per row of every region before this one.
    before: usize,
    channels: usize,
    len: usize,
}

/// A resolved view: element (b, c, l) at `off + (b % modulo) * bs + c * L + l`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct View {
    pub off: u32,
    pub bs: u32,
    pub modulo: u32,
}

/// The sampler's x as the network sees it: [B, O, H] rows shared by the
/// `passes` CFG halves.
#[derive(Clone, Copy, Debug)]
pub struct Input {
    pub off: u32,
    pub batch: usize,
}

#[derive(Clone, Copy, Debug)]
enum Add {
    None,
    Time(usize),
    Residual,
    Existing,
}

#[derive(Clone, Debug)]
enum Op {
    Conv {
        weights: usize,
        ci: usize,
        co: usize,
        lin: usize,
        lout: usize,
        k: usize,
        stride: usize,
        pad: usize,
        transposed: bool,
        input: Src,
        output: Src,
    },
    Norm {
        weights: usize,
        c: usize,
        len: usize,
        input: Src,
        output: Src,
        add: Add,
        residual: Src,
    },
}

/// The per-plan buffers the network's bind groups name.
pub struct NetBuffers<'a> {
    /// The activation arena (the sampler state lives in it too).
    pub arena: &'a wgpu::Buffer,
    /// Mish(e) rows and the time biases (from [`TemporalUnet::plan_buffers`]).
    pub e: &'a wgpu::Buffer,
    pub tb: &'a wgpu::Buffer,
    /// [batch, dim] Mish(returns_emb) rows of the conditional half.
    pub remb: &'a wgpu::Buffer,
    /// Per-row timesteps (u32), read when an evaluation asks for them.
    pub rowt: &'a wgpu::Buffer,
}

/// TemporalUnet weights resident on the GPU, and the op list of one pass.
pub struct TemporalUnet {
    pub cfg: TemporalUnetConfig,
    /// Stride-1 convs run conv1d_sg8.wgsl (8-lane subgroups).
    conv_sg8: bool,
    /// GroupNorm runs groupnorm_sg.wgsl (8-lane subgroups, 8 per workgroup).
    groupnorm_sg8: bool,
    /// Per conv: [W (co, ci, k); bias]; per GroupNorm: [weight; bias].
    layers: Vec<wgpu::Buffer>,
    ops: Vec<Op>,
    regions: std::collections::BTreeMap<Reg, Region>,
    per_row: usize,
    /// Every residual block's `time_mlp.1`, stacked: [tb_width, pad4(2 dim)].
    time_w: wgpu::Buffer,
    time_b: wgpu::Buffer,
    tb_width: usize,
    /// Mish(time_mlp(sinusoid(t))) for t = 0..steps: [steps, dim].
    temb: wgpu::Buffer,
    steps: usize,
    host: HostMlps,
    /// Module name -> (region, channel offset, channels, length) of its output.
    outputs: Vec<(String, Reg, usize, usize, usize)>,
    pub weight_bytes: u64,
}

/// The two small MLPs upstream runs before the U-Net, kept on the host.
struct HostMlps {
    time: [(Vec<f32>, Vec<f32>, usize, usize); 2],
    returns: [(Vec<f32>, Vec<f32>, usize, usize); 3],
}

fn pad4(n: usize) -> usize {
    n.next_multiple_of(4)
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
        let get = |name: &str| -> Result<&[f32]> { Ok(&file.get(name)?.data) };
        let mut layers: Vec<wgpu::Buffer> = Vec::new();
        let mut ops = Vec::new();
        let mut upload = |label: &str, data: Vec<f32>| -> Result<usize> {
            layers.push(gpu.upload_weights(label, &data)?);
            Ok(layers.len() - 1)
        };
        let packed = |p: &str| -> Result<Vec<f32>> {
            Ok([get(&format!("{p}.weight"))?, get(&format!("{p}.bias"))?].concat())
        };
        let mut time_w = Vec::new();
        let mut time_b = Vec::new();
        let kp = pad4(2 * d);
        let mut outputs = Vec::new();
        // The largest block-internal tensor sizes the two scratch regions.
        let mut scratch = cfg.horizon * d;
        for s in cfg.stages() {
            match s {
                Stage::Block {
                    name,
                    ci,
                    co,
                    len,
                    input,
                    output,
                } => {
                    scratch = scratch.max(co * len);
                    let p = format!("model.{name}");
                    let toff = time_w.len() / kp;
                    let w = get(&format!("{p}.time_mlp.1.weight"))?;
                    for r in 0..co {
                        time_w.extend_from_slice(&w[r * 2 * d..(r + 1) * 2 * d]);
                        time_w.resize(time_w.len() + kp - 2 * d, 0.0);
                    }
                    time_b.extend_from_slice(get(&format!("{p}.time_mlp.1.bias"))?);
                    let s1 = Src::Region(Reg::Scratch1, 0);
                    let s2 = Src::Region(Reg::Scratch2, 0);
                    let conv = |weights, ci, input: Src, output: Src| Op::Conv {
                        weights,
                        ci,
                        co,
                        lin: len,
                        lout: len,
                        k: KERNEL,
                        stride: 1,
                        pad: KERNEL / 2,
                        transposed: false,
                        input,
                        output,
                    };
                    let c0 = upload(&p, packed(&format!("{p}.blocks.0.block.0"))?)?;
                    ops.push(conv(c0, ci, input.clone(), s1.clone()));
                    let n0 = upload(&p, packed(&format!("{p}.blocks.0.block.2"))?)?;
                    ops.push(Op::Norm {
                        weights: n0,
                        c: co,
                        len,
                        input: s1.clone(),
                        output: s2.clone(),
                        add: Add::Time(toff),
                        residual: Src::Input,
                    });
                    let c1 = upload(&p, packed(&format!("{p}.blocks.1.block.0"))?)?;
                    ops.push(conv(c1, co, s2, s1.clone()));
                    let add = if ci != co {
                        let r = upload(&p, packed(&format!("{p}.residual_conv"))?)?;
                        ops.push(Op::Conv {
                            weights: r,
                            ci,
                            co,
                            lin: len,
                            lout: len,
                            k: 1,
                            stride: 1,
                            pad: 0,
                            transposed: false,
                            input: input.clone(),
                            output: output.clone(),
                        });
                        Add::Existing
                    } else {
                        Add::Residual
                    };
                    let n1 = upload(&p, packed(&format!("{p}.blocks.1.block.2"))?)?;
                    ops.push(Op::Norm {
                        weights: n1,
                        c: co,
                        len,
                        input: s1,
                        output: output.clone(),
                        add,
                        residual: input,
                    });
                    if let Src::Region(reg, at) = output {
                        outputs.push((name, reg, at, co, len));
                    }
                }
                Stage::Down {
                    name,
                    c,
                    len,
                    input,
                    output,
                } => {
                    let w = upload(&name, packed(&format!("model.{name}.conv"))?)?;
                    ops.push(Op::Conv {
                        weights: w,
                        ci: c,
                        co: c,
                        lin: len,
                        lout: len.div_ceil(2),
                        k: 3,
                        stride: 2,
                        pad: 1,
                        transposed: false,
                        input,
                        output: output.clone(),
                    });
                    if let Src::Region(reg, at) = output {
                        outputs.push((name, reg, at, c, len.div_ceil(2)));
                    }
                }
                Stage::Up {
                    name,
                    c,
                    len,
                    input,
                    output,
                } => {
                    // ConvTranspose1d weight [ci, co, 4] -> [co, ci, 4].
                    let w = get(&format!("model.{name}.conv.weight"))?;
                    let mut t = vec![0.0; c * c * 4];
                    for i in 0..c {
                        for o in 0..c {
                            for k in 0..4 {
                                t[(o * c + i) * 4 + k] = w[(i * c + o) * 4 + k];
                            }
                        }
                    }
                    t.extend_from_slice(get(&format!("model.{name}.conv.bias"))?);
                    let w = upload(&name, t)?;
                    ops.push(Op::Conv {
                        weights: w,
                        ci: c,
                        co: c,
                        lin: len,
                        lout: 2 * len,
                        k: 4,
                        stride: 2,
                        pad: 1,
                        transposed: true,
                        input,
                        output: output.clone(),
                    });
                    if let Src::Region(reg, at) = output {
                        outputs.push((name, reg, at, c, 2 * len));
                    }
                }
            }
        }
        let h = cfg.horizon;
        let f0 = upload("final_conv.0", packed("model.final_conv.0.block.0")?)?;
        ops.push(Op::Conv {
            weights: f0,
            ci: d,
            co: d,
            lin: h,
            lout: h,
            k: KERNEL,
            stride: 1,
            pad: KERNEL / 2,
            transposed: false,
            input: Src::Region(Reg::FinalIn, 0),
            output: Src::Region(Reg::Scratch1, 0),
        });
        let g0 = upload("final_conv.0", packed("model.final_conv.0.block.2")?)?;
        ops.push(Op::Norm {
            weights: g0,
            c: d,
            len: h,
            input: Src::Region(Reg::Scratch1, 0),
            output: Src::Region(Reg::FinalConv0, 0),
            add: Add::None,
            residual: Src::Input,
        });
        outputs.push(("final_conv.0".into(), Reg::FinalConv0, 0, d, h));
        let f1 = upload("final_conv.1", packed("model.final_conv.1")?)?;
        ops.push(Op::Conv {
            weights: f1,
            ci: d,
            co: cfg.obs_dim,
            lin: h,
            lout: h,
            k: 1,
            stride: 1,
            pad: 0,
            transposed: false,
            input: Src::Region(Reg::FinalConv0, 0),
            output: Src::Region(Reg::Eps, 0),
        });
        outputs.push(("final_conv".into(), Reg::Eps, 0, cfg.obs_dim, h));

        // Region sizes per row.
        let w = cfg.widths();
        let l = cfg.lengths();
        let n = cfg.levels();
        let mut sizes: Vec<(Reg, usize, usize)> = vec![
            (Reg::Scratch1, scratch, 1),
            (Reg::Scratch2, scratch, 1),
            (Reg::Skip0, w[1], l[0]),
            (Reg::FinalIn, d, h),
            (Reg::FinalConv0, d, h),
            (Reg::Eps, cfg.obs_dim, h),
        ];
        for i in 0..n.saturating_sub(1) {
            sizes.push((Reg::Down(i), w[i + 1], l[i + 1]));
        }
        for j in 0..n.saturating_sub(1) {
            let i = n - 1 - j;
            sizes.push((Reg::Cat(j), 2 * w[i + 1], l[i]));
        }
        for (name, reg, _, co, len) in &outputs {
            if let Reg::Block(b) = reg {
                debug_assert_eq!(b, name);
                sizes.push((reg.clone(), *co, *len));
            }
        }
        let mut regions = std::collections::BTreeMap::new();
        let mut per_row = 0;
        for (reg, c, len) in sizes {
            regions.insert(
                reg,
                Region {
                    before: per_row,
                    channels: c,
                    len,
                },
            );
            per_row += c * len;
        }

        let tb_width = time_b.len();
        let host = HostMlps::load(file, d)?;
        let mut table = Vec::with_capacity(steps * d);
        for t in 0..steps {
            let temb = host.time(&sinusoidal_emb(d, t as f32));
            table.extend(temb.iter().map(|&v| mish(v as f64) as f32));
        }
        // In the layout the adapter's GEMM family reads (gemm::pack_weights).
        let time_w = gemm::pack_weights(gpu.gemm.family(), &time_w, tb_width, kp / 4);
        let time_w = gpu.upload_weights("residual blocks' time_mlp.1", &time_w)?;
        let time_b = gpu.upload_weights("residual blocks' time_mlp.1 bias", &time_b)?;
        let temb = gpu.upload_weights("time embedding table", &table)?;
        let weight_bytes = layers.iter().map(|b| b.size()).sum::<u64>()
            + time_w.size()
            + time_b.size()
            + temb.size();
        Ok(TemporalUnet {
            conv_sg8: gpu.has_variant(Kernel::Conv1d, CONV1D_SG8),
            groupnorm_sg8: gpu.has_variant(Kernel::GroupNorm, GROUPNORM_SUBGROUP),
            cfg,
            layers,
            ops,
            regions,
            per_row,
            time_w,
            time_b,
            tb_width,
            temb,
            steps,
            host,
            outputs,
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

    /// Arena floats the network uses for `rows` network rows.
    pub fn arena_floats(&self, rows: usize) -> usize {
        rows * self.per_row
    }

    /// Floats per network row.
    pub fn floats_per_row(&self) -> usize {
        self.per_row
    }

    /// Where the network writes eps: [rows, O, H] at this arena offset.
    pub fn eps_offset(&self, rows: usize) -> u32 {
        self.view(&Src::Region(Reg::Eps, 0), rows, None).off
    }

    /// Module outputs (upstream names under `model.`) as
    /// (name, arena offset, row stride, channels, length) for `rows` rows.
    pub fn module_outputs(&self, rows: usize) -> Vec<(String, usize, usize, usize, usize)> {
        self.outputs
            .iter()
            .map(|(name, reg, at, c, len)| {
                let v = self.view(&Src::Region(reg.clone(), *at), rows, None);
                (name.clone(), v.off as usize, v.bs as usize, *c, *len)
            })
            .collect()
    }

    fn view(&self, s: &Src, rows: usize, input: Option<Input>) -> View {
        match s {
            Src::Input => {
                let i = input.expect("the network input");
                View {
                    off: i.off,
                    bs: (self.cfg.obs_dim * self.cfg.horizon) as u32,
                    modulo: i.batch as u32,
                }
            }
            Src::Region(reg, at) => {
                let r = self.regions[reg];
                View {
                    off: (rows * r.before + at * r.len) as u32,
                    bs: (r.channels * r.len) as u32,
                    modulo: rows as u32,
                }
            }
        }
    }

    /// Buffers one plan of `rows` network rows needs besides the arena:
    /// (conditioning rows E, time biases TB).
    pub fn plan_buffers(&self, gpu: &Gpu, rows: usize) -> (wgpu::Buffer, wgpu::Buffer) {
        let e = gpu.storage("Mish(e)", (rows * pad4(2 * self.cfg.dim) * 4) as u64);
        let tb = gpu.storage("time biases", (rows * pad4(self.tb_width) * 4) as u64);
        (e, tb)
    }

    /// Bind groups of one plan, pushed onto `out`; returns the first index.
    pub fn bind(
        &self,
        gpu: &Gpu,
        params: &wgpu::Buffer,
        b: &NetBuffers,
        out: &mut Vec<wgpu::BindGroup>,
    ) -> usize {
        let first = out.len();
        let (arena, e, tb) = (b.arena, b.e, b.tb);
        out.push(gpu.bind(
            Kernel::TemporalEmbed,
            params,
            &[&self.temb, b.remb, b.rowt, e],
        ));
        out.push(gpu.bind(Kernel::Linear, params, &[e, &self.time_w, &self.time_b, tb]));
        for op in &self.ops {
            out.push(match op {
                Op::Conv { weights, .. } => {
                    gpu.bind(Kernel::Conv1d, params, &[&self.layers[*weights], arena])
                }
                Op::Norm { weights, .. } => gpu.bind(
                    Kernel::GroupNorm,
                    params,
                    &[&self.layers[*weights], tb, arena],
                ),
            });
        }
        first
    }

    /// Dispatches per network evaluation.
    pub fn dispatches_per_eval(&self) -> usize {
        2 + self.ops.len()
    }

    /// The dispatches of one evaluation of `rows` rows (the first
    /// `cond_rows` conditional) at timestep `t` (or per row from `rowt` when
    /// `per_row_t`), reading x from `input`, writing eps to
    /// [`TemporalUnet::eps_offset`].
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
        let d = self.cfg.dim;
        let ld = pad4(2 * d);
        debug_assert!(t < self.steps);
        out.push(Dispatch::new(
            Kernel::TemporalEmbed,
            first_bg,
            &[
                rows as u32,
                cond_rows as u32,
                d as u32,
                ld as u32,
                t as u32,
                per_row_t as u32,
            ],
            (rows * ld) as u64,
        ));
        let plan = gemm::plan(gemm_caps, rows, self.tb_width, 2 * d);
        let params = plan.params(rows, self.tb_width, 2 * d, ld / 4, pad4(self.tb_width), 0);
        let mut lin = Dispatch::new(
            Kernel::Linear,
            first_bg + 1,
            &params,
            plan.invocations(rows, self.tb_width),
        );
        lin.variant = gemm::pipeline_key(&params);
        out.push(lin);
        let tb_ld = pad4(self.tb_width) as u32;
        for (i, op) in self.ops.iter().enumerate() {
            let bg = first_bg + 2 + i;
            match op {
                Op::Conv {
                    ci,
                    co,
                    lin,
                    lout,
                    k,
                    stride,
                    pad,
                    transposed,
                    input: src,
                    output,
                    ..
                } => {
                    // conv1d.wgsl's input window holds 3 stride + k values.
                    debug_assert!(*transposed || 3 * stride + k <= 12);
                    let x = self.view(src, rows, Some(input));
                    let y = self.view(output, rows, Some(input));
                    let mut conv = Dispatch::new(
                        Kernel::Conv1d,
                        bg,
                        &[
                            rows as u32,
                            *ci as u32,
                            *co as u32,
                            *lin as u32,
                            *lout as u32,
                            *k as u32,
                            *stride as u32,
                            *pad as u32,
                            *transposed as u32,
                            x.off,
                            x.bs,
                            x.modulo,
                            y.off,
                            y.bs,
                            (co * ci * k) as u32,
                        ],
                        // 4 output positions per invocation.
                        (rows * co * lout.div_ceil(4)) as u64,
                    );
                    let plain = *stride == 1 && !*transposed && *k <= CONV1D_SG8_TAPS;
                    let upsample = *transposed && (*k, *stride, *pad) == (4, 2, 1);
                    if self.conv_sg8 && (plain || upsample) {
                        // 8 channels x 8 positions (inputs when upsampling)
                        // per 8-lane subgroup.
                        // Rows of 16 or more: 16 positions per unit.
                        let wide = plain && *lout >= 16;
                        let width = if wide { 16 } else { 8 };
                        let blocks = if upsample { lin } else { lout }.div_ceil(width);
                        conv.variant = CONV1D_SG8;
                        conv.params[15] = wide as u32;
                        conv.invocations = (rows * co.div_ceil(8) * blocks * 8) as u64;
                    }
                    out.push(conv);
                }
                Op::Norm {
                    c,
                    len,
                    input: src,
                    output,
                    add,
                    residual,
                    ..
                } => {
                    let x = self.view(src, rows, Some(input));
                    let y = self.view(output, rows, Some(input));
                    let (mode, toff) = match add {
                        Add::None => (0, 0),
                        Add::Time(o) => (1, *o as u32),
                        Add::Residual => (2, 0),
                        Add::Existing => (3, 0),
                    };
                    let r = match add {
                        Add::Residual => self.view(residual, rows, Some(input)),
                        _ => View {
                            off: 0,
                            bs: 0,
                            modulo: 1,
                        },
                    };
                    let mut norm = Dispatch::new(
                        Kernel::GroupNorm,
                        bg,
                        &[
                            rows as u32,
                            *c as u32,
                            *len as u32,
                            GROUPS as u32,
                            x.off,
                            x.bs,
                            y.off,
                            y.bs,
                            mode,
                            tb_ld,
                            toff,
                            r.off,
                            r.bs,
                            r.modulo,
                            GN_EPS.to_bits(),
                        ],
                        (rows * GROUPS * 64) as u64,
                    );
                    if self.groupnorm_sg8 {
                        // One (row, group) per 8-lane subgroup: 8 per workgroup of 64.
                        norm.variant = GROUPNORM_SUBGROUP;
                        norm.invocations = ((rows * GROUPS) as u64).div_ceil(8) * 64;
                    }
                    out.push(norm);
                }
            }
        }
    }
}
