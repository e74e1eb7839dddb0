//! The 1-D U-Net trunk that Janner's `TemporalUnet` (Decision Diffuser,
//! [`crate::model::temporal_unet`]) and Chi's `ConditionalUnet1D`
//! (CleanDiffuser `ChiUNet1d`, [`crate::model::chi_unet`]) share: residual
//! blocks of two Conv1d + GroupNorm + Mish, conditioned per batch row, a
//! down path that keeps a skip per level, two middle blocks, an up path that
//! concatenates `[x, skip]` and upsamples on every level, and a final
//! Conv1d + GroupNorm + Mish + 1x1 Conv1d. What differs is configuration:
//! widths, kernel sizes, GroupNorm groups, tensor names, and how a block
//! takes its conditioning (Janner: `+ Linear(Mish(e))`; Chi: FiLM
//! `scale * h + bias` from `Linear(Mish(e))`).
//!
//! Layout: activations are channels-first rows `[C, L]` (upstream's own
//! layout), all of them views into one activation arena bound read_write, so
//! the skip concatenation `cat[x, skip]` costs nothing: both halves are
//! written straight into their channel ranges of one region. Convolutions
//! (`conv1d.wgsl`) and GroupNorm + Mish + addend (`groupnorm.wgsl`) are the
//! trunk's kernels; the conditioning `Linear(Mish(e))` of every residual
//! block is one `Kernel::Linear` GEMM per evaluation over rows of
//! `Mish(e) = [Mish(time part), Mish(condition part)]`, which
//! `temporal_embed.wgsl` gathers from a time table and per-row condition rows.

use crate::gpu::kernels::{CONV1D_SG8, CONV1D_SG8_TAPS, GROUPNORM_SUBGROUP};
use crate::gpu::{gemm, Dispatch, Gpu, Kernel};
use crate::weights::{Expected, ModelFile};
use crate::Result;

const GN_EPS: f32 = 1e-5;
/// conv1d.wgsl's input window holds 3 stride + k values (12).
pub const MAX_KERNEL: usize = 9;
/// Longest horizon and widest layer a trunk accepts: far past any pipeline,
/// and small enough that no size or offset computed from them overflows.
pub const MAX_HORIZON: usize = 1 << 16;
pub const MAX_WIDTH: usize = 1 << 16;

/// CleanDiffuser's U-Net widths: `[in_dim] + [model_dim * m for m in
/// cumprod(dim_mult)]` (saturating, so absurd sizes fail validation).
pub fn cumprod_widths(in_dim: usize, model_dim: usize, dim_mult: &[usize]) -> Vec<usize> {
    let mut w = vec![in_dim];
    let mut m = 1usize;
    for &k in dim_mult {
        m = m.saturating_mul(k);
        w.push(model_dim.saturating_mul(m));
    }
    w
}

/// What CleanDiffuser's U-Nets ask of `dim_mult` and the horizon (a power
/// of 2: `assertion` says how upstream asserts it).
pub fn check_cleandiffuser_shape(
    horizon: usize,
    dim_mult: &[usize],
    assertion: &str,
) -> Vec<String> {
    let mut bad = Vec::new();
    if dim_mult.is_empty() || dim_mult.contains(&0) || dim_mult.len() > 16 {
        bad.push(format!(
            "dim_mult {dim_mult:?} must be 1 to 16 positive integers"
        ));
    }
    if !horizon.is_power_of_two() {
        bad.push(format!(
            "horizon {horizon} must be a power of 2 ({assertion})"
        ));
    }
    bad
}

/// The upstream module whose tensor names the trunk reads.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Naming {
    /// `diffuser/models/temporal.py` (`blocks.{k}.block.{0,2}`, `time_mlp.1`,
    /// `mid_block{1,2}`, `final_conv.{0.block.0, 0.block.2, 1}`).
    Janner,
    /// CleanDiffuser `chiunet.py` (`conv{1,2}.{0,1}`, `cond_encoder.1`,
    /// `mids.{0,1}`, `final_conv.{0,1,3}`).
    Chi,
    /// CleanDiffuser `jannerunet.py` (`conv{1,2}.{0,1}`, `emb_mlp.1`,
    /// `mid_block{1,2}`, the resampling convs at module index 3 after the
    /// attention slot, `final_conv.{0,1,3}`).
    CdJanner,
}

/// GroupNorm groups of a layer of `c` channels.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Groups {
    /// `nn.GroupNorm(n, c)` (Janner: 8).
    Fixed(usize),
    /// CleanDiffuser `GroupNorm1d(c, 8, 4)`: `min(8, c // 4)`.
    MinChannels4,
}

impl Groups {
    pub fn of(self, c: usize) -> usize {
        match self {
            Groups::Fixed(n) => n,
            Groups::MinChannels4 => (c / 4).min(8),
        }
    }
}

/// What a trunk is built from.
#[derive(Clone, Debug, PartialEq)]
pub struct Unet1dSpec {
    /// Prefix of every tensor name (`model.`, `diffusion.`).
    pub prefix: &'static str,
    pub naming: Naming,
    /// Channel widths `[in, w_1, ..., w_n]` (the input's channels first).
    pub widths: Vec<usize>,
    pub horizon: usize,
    /// Taps of the residual blocks' convs and of final_conv's first conv.
    pub kernel: usize,
    pub final_kernel: usize,
    /// Width of the conditioning rows `Mish(e)` the blocks' Linears read.
    pub cond_in: usize,
    /// `Some((half, ld))`: the trunk gathers `Mish(e) = [time, condition]`
    /// itself (temporal_embed.wgsl), each half `half` wide, from tables of
    /// row stride `ld`; None: the caller writes the E rows.
    pub gather: Option<(usize, usize)>,
    /// Chi's `cond_predict_scale`: each block's Linear gives `2 out` columns,
    /// FiLM scale then bias (no +1); otherwise `out` columns added.
    pub film: bool,
    pub groups: Groups,
}

impl Unet1dSpec {
    pub fn levels(&self) -> usize {
        self.widths.len() - 1
    }

    /// Sequence length at each down level: H, ceil(H/2), ...
    pub fn lengths(&self) -> Vec<usize> {
        let mut l = vec![self.horizon];
        for i in 1..self.levels() {
            l.push(l[i - 1].div_ceil(2));
        }
        l
    }

    /// What the trunk needs of the shape (upstream fails, or misaligns the
    /// skips, otherwise); a message per problem.
    pub fn validate(&self) -> Vec<String> {
        let mut bad = Vec::new();
        if self.widths.len() < 2 || self.widths.contains(&0) || self.horizon == 0 {
            bad.push(
                "the input width, every level's width and the horizon must be positive".into(),
            );
            return bad;
        }
        if self.horizon > MAX_HORIZON || self.widths.iter().any(|&w| w > MAX_WIDTH) {
            bad.push(format!(
                "horizon {} and widths {:?} must be at most {MAX_HORIZON} and {MAX_WIDTH}",
                self.horizon, self.widths
            ));
            return bad;
        }
        for &w in &self.widths[1..] {
            let g = self.groups.of(w);
            if g == 0 || !w.is_multiple_of(g) {
                bad.push(format!(
                    "width {w} does not split into its {g} GroupNorm groups"
                ));
                break;
            }
        }
        for (what, k) in [
            ("kernel_size", self.kernel),
            ("final kernel", self.final_kernel),
        ] {
            if k.is_multiple_of(2) || k > MAX_KERNEL {
                bad.push(format!(
                    "{what} {k}: expected an odd size up to {MAX_KERNEL} (padding k // 2 keeps the length)"
                ));
            }
        }
        let f = 1usize << (self.levels() - 1).min(30);
        if !self.horizon.is_multiple_of(f) {
            bad.push(format!(
                "horizon {} must be divisible by 2^(levels-1) = {f} ({} levels): \
                 the up path doubles lengths the down path rounded up",
                self.horizon,
                self.levels()
            ));
        }
        bad
    }

    fn mid_name(&self, i: usize) -> String {
        match self.naming {
            Naming::Janner | Naming::CdJanner => format!("mid_block{}", i + 1),
            Naming::Chi => format!("mids.{i}"),
        }
    }

    /// Module index of a level's Downsample1d / Upsample1d.
    fn resample_index(&self) -> usize {
        match self.naming {
            Naming::CdJanner => 3,
            _ => 2,
        }
    }

    /// A block's conv `k` (0, 1) and the GroupNorm after it.
    fn block_conv(&self, block: &str, k: usize) -> (String, String) {
        let p = format!("{}{block}", self.prefix);
        match self.naming {
            Naming::Janner => (
                format!("{p}.blocks.{k}.block.0"),
                format!("{p}.blocks.{k}.block.2"),
            ),
            Naming::Chi | Naming::CdJanner => (
                format!("{p}.conv{}.0", k + 1),
                format!("{p}.conv{}.1", k + 1),
            ),
        }
    }

    fn block_linear(&self, block: &str) -> String {
        match self.naming {
            Naming::Janner => format!("{}{block}.time_mlp.1", self.prefix),
            Naming::Chi => format!("{}{block}.cond_encoder.1", self.prefix),
            Naming::CdJanner => format!("{}{block}.emb_mlp.1", self.prefix),
        }
    }

    /// final_conv's conv, its GroupNorm, and the 1x1 output conv.
    fn final_names(&self) -> [String; 3] {
        let p = format!("{}final_conv", self.prefix);
        match self.naming {
            Naming::Janner => [
                format!("{p}.0.block.0"),
                format!("{p}.0.block.2"),
                format!("{p}.1"),
            ],
            Naming::Chi | Naming::CdJanner => {
                [format!("{p}.0"), format!("{p}.1"), format!("{p}.3")]
            }
        }
    }

    /// Conditioning columns of a block with `co` output channels.
    fn cond_cols(&self, co: usize) -> usize {
        if self.film {
            2 * co
        } else {
            co
        }
    }

    /// Every trunk tensor of the upstream state_dict, with its shape.
    pub fn expected_tensors(&self) -> Vec<Expected> {
        let mut e = Vec::new();
        let conv = |e: &mut Vec<Expected>, name: &str, co: usize, ci: usize, k: usize| {
            e.push(Expected::required(format!("{name}.weight"), &[co, ci, k]));
            e.push(Expected::required(format!("{name}.bias"), &[co]));
        };
        let norm = |e: &mut Vec<Expected>, name: &str, c: usize| {
            for t in ["weight", "bias"] {
                e.push(Expected::required(format!("{name}.{t}"), &[c]));
            }
        };
        for s in self.stages() {
            match s {
                Stage::Block { name, ci, co, .. } => {
                    for (k, cin) in [(0, ci), (1, co)] {
                        let (c, g) = self.block_conv(&name, k);
                        conv(&mut e, &c, co, cin, self.kernel);
                        norm(&mut e, &g, co);
                    }
                    let l = self.block_linear(&name);
                    let cols = self.cond_cols(co);
                    e.push(Expected::required(
                        format!("{l}.weight"),
                        &[cols, self.cond_in],
                    ));
                    e.push(Expected::required(format!("{l}.bias"), &[cols]));
                    if ci != co {
                        conv(
                            &mut e,
                            &format!("{}{name}.residual_conv", self.prefix),
                            co,
                            ci,
                            1,
                        );
                    }
                }
                Stage::Down { name, c, .. } => {
                    conv(&mut e, &format!("{}{name}.conv", self.prefix), c, c, 3)
                }
                Stage::Up { name, c, .. } => {
                    // ConvTranspose1d: [in, out, k].
                    conv(&mut e, &format!("{}{name}.conv", self.prefix), c, c, 4)
                }
            }
        }
        let d = self.widths[1];
        let [f0, g0, f1] = self.final_names();
        conv(&mut e, &f0, d, d, self.final_kernel);
        norm(&mut e, &g0, d);
        conv(&mut e, &f1, self.widths[0], d, 1);
        e
    }

    /// The network's stages in forward order, with where each reads and
    /// writes (final_conv aside).
    fn stages(&self) -> Vec<Stage> {
        let w = &self.widths;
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
        let block = |name: &str| Src::Region(Reg::Block(name.to_string()), 0);
        let mut s = Vec::new();
        for i in 0..n {
            let (ci, co, len) = (w[i], w[i + 1], l[i]);
            let input = if i == 0 {
                Src::Input
            } else {
                Src::Region(Reg::Down(i - 1), 0)
            };
            let first = format!("downs.{i}.0");
            s.push(Stage::Block {
                name: first.clone(),
                ci,
                co,
                len,
                input,
                output: block(&first),
            });
            s.push(Stage::Block {
                name: format!("downs.{i}.1"),
                ci: co,
                co,
                len,
                input: block(&first),
                output: skip_of(i),
            });
            if i + 1 < n {
                s.push(Stage::Down {
                    name: format!("downs.{i}.{}", self.resample_index()),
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
        let (mid0, mid1) = (self.mid_name(0), self.mid_name(1));
        s.push(Stage::Block {
            name: mid0.clone(),
            ci: deep,
            co: deep,
            len,
            input: skip_of(n - 1),
            output: block(&mid0),
        });
        s.push(Stage::Block {
            name: mid1,
            ci: deep,
            co: deep,
            len,
            input: block(&mid0),
            output: up_input(0),
        });
        for j in 0..n.saturating_sub(1) {
            let i = n - 1 - j;
            let (cin, cout, len) = (2 * w[i + 1], w[i], l[i]);
            let (a, b) = (format!("ups.{j}.0"), format!("ups.{j}.1"));
            s.push(Stage::Block {
                name: a.clone(),
                ci: cin,
                co: cout,
                len,
                input: Src::Region(Reg::Cat(j), 0),
                output: block(&a),
            });
            s.push(Stage::Block {
                name: b.clone(),
                ci: cout,
                co: cout,
                len,
                input: block(&a),
                output: block(&b),
            });
            s.push(Stage::Up {
                name: format!("ups.{j}.{}", self.resample_index()),
                c: cout,
                len,
                input: block(&b),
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

/// The sampler's x as the network sees it: [B, C_in, H] rows at arena
/// offset `off`, shared by the `passes` CFG halves when `batch` < rows.
#[derive(Clone, Copy, Debug)]
pub struct Input {
    pub off: u32,
    pub batch: usize,
}

#[derive(Clone, Copy, Debug)]
enum Add {
    None,
    /// Conditioning columns from this offset of the block's TB row: a bias
    /// (Janner) or FiLM scale and bias (Chi).
    Cond(usize),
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
        /// Whether `weights` ([W (co, ci, k); bias]) is resident: the direct
        /// kernel can run this conv.
        direct: bool,
        /// `Some((W, bias))` layers where the conv can run as im2col rows + a
        /// GEMM, W as [co, ci k] in the GEMM family's layout.
        gemm: Option<(usize, usize)>,
        input: Src,
        output: Src,
    },
    Norm {
        weights: usize,
        c: usize,
        groups: usize,
        len: usize,
        input: Src,
        output: Src,
        add: Add,
        residual: Src,
    },
}

impl Op {
    /// Bind groups of the op: a conv has its direct and its GEMM path's
    /// (im2col, GEMM, permute) where it has them.
    fn bind_groups(&self) -> usize {
        match self {
            Op::Conv { direct, gemm, .. } => usize::from(*direct) + 3 * usize::from(gemm.is_some()),
            Op::Norm { .. } => 1,
        }
    }
}

/// The per-plan buffers the trunk's bind groups name.
pub struct TrunkBuffers<'a> {
    /// The activation arena.
    pub arena: &'a wgpu::Buffer,
    /// Mish(e) rows and the blocks' conditioning columns (from
    /// [`Unet1d::plan_buffers`]).
    pub e: &'a wgpu::Buffer,
    pub tb: &'a wgpu::Buffer,
    /// The GEMM convolutions' im2col rows and outputs.
    pub cols: &'a wgpu::Buffer,
    pub conv_out: &'a wgpu::Buffer,
    /// What E is gathered from (a spec with `gather`).
    pub gather: Option<GatherBuffers<'a>>,
}

/// The buffers one plan of the trunk needs besides the arena.
pub struct TrunkScratch {
    /// Conditioning rows E and block conditioning columns TB.
    pub e: wgpu::Buffer,
    pub tb: wgpu::Buffer,
    /// See [`TrunkBuffers`].
    pub cols: wgpu::Buffer,
    pub conv_out: wgpu::Buffer,
}

impl TrunkScratch {
    /// The four buffers under a wrapper's own names for them, given in
    /// field order (e, tb, cols, conv_out).
    pub fn tagged<B>(self, [e, tb, cols, conv_out]: [B; 4]) -> [(B, wgpu::Buffer); 4] {
        [
            (e, self.e),
            (tb, self.tb),
            (cols, self.cols),
            (conv_out, self.conv_out),
        ]
    }
}

pub struct GatherBuffers<'a> {
    /// [T, half] Mish(time part) rows, picked per evaluation (or per row).
    pub time: &'a wgpu::Buffer,
    /// [cond_rows, half] Mish(condition part) rows.
    pub cond: &'a wgpu::Buffer,
    /// Per-row time-table rows (u32), read when an evaluation asks for them.
    pub rowt: &'a wgpu::Buffer,
}

/// A trunk's weights resident on the GPU, and the op list of one pass.
pub struct Unet1d {
    pub spec: Unet1dSpec,
    /// Stride-1 convs run conv1d_sg8.wgsl (8-lane subgroups).
    conv_sg8: bool,
    /// GroupNorm runs groupnorm_sg.wgsl (8-lane subgroups, 8 per workgroup).
    groupnorm_sg8: bool,
    /// Per conv: [W (co, ci, k); bias]; per GroupNorm: [weight; bias].
    layers: Vec<wgpu::Buffer>,
    ops: Vec<Op>,
    regions: std::collections::BTreeMap<Reg, Region>,
    per_row: usize,
    /// Every residual block's conditioning Linear, stacked: [tb_width, pad4(cond_in)].
    cond_w: wgpu::Buffer,
    cond_b: wgpu::Buffer,
    tb_width: usize,
    /// Module name -> (region, channel offset, channels, length) of its output.
    outputs: Vec<(String, Reg, usize, usize, usize)>,
    pub weight_bytes: u64,
    /// Floats per network row of the im2col rows and of the GEMM output
    /// (channels last) of the widest GEMM convolution; 0 without one.
    cols_per_row: usize,
    conv_out_per_row: usize,
    /// [`CONV_GEMM_ROWS`] (or `SCOREFLOW_CONV_GEMM_ROWS`).
    gemm_rows: usize,
}

/// Convolutions at least this wide (ci x k x co multiply-adds per output
/// position, 1 MiB of weights) always run as im2col rows + a GEMM, whose
/// kernels reach several times the direct kernels' FLOP rate, and keep only
/// the GEMM's copy of their weights. Narrower ones keep both copies.
pub const CONV_GEMM_WIDE: usize = 1 << 18;
/// A narrower convolution runs as a GEMM when it has at least this many
/// output rows (network rows x positions); below, the two extra dispatches
/// and the im2col copy cost more than the GEMM saves, so it stays direct.
pub const CONV_GEMM_ROWS: usize = 128;

fn env_usize(name: &str, default: usize) -> usize {
    (std::env::var(name).ok())
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

fn pad4(n: usize) -> usize {
    n.next_multiple_of(4)
}

/// permute.wgsl over `rows` blocks of `[a, b]` (offset, block stride, row
/// stride of the source, then of the destination).
fn permute(
    bg: usize,
    rows: usize,
    a: usize,
    b: usize,
    src: [usize; 3],
    dst: [usize; 3],
) -> Dispatch {
    let w = [rows, a, b, src[0], src[1], src[2], dst[0], dst[1], dst[2]].map(|v| v as u32);
    Dispatch::new(Kernel::Permute, bg, &w, (rows * a * b) as u64)
}

impl Unet1d {
    /// Uploads the trunk's tensors of `file` (already checked against
    /// [`Unet1dSpec::expected_tensors`]).
    pub fn load(gpu: &Gpu, file: &ModelFile, spec: Unet1dSpec) -> Result<Self> {
        let get = |name: &str| -> Result<&[f32]> { Ok(&file.get(name)?.data) };
        // Host copies first: which convs run as GEMMs decides their layout.
        let mut host: Vec<(String, Vec<f32>)> = Vec::new();
        let mut ops = Vec::new();
        let mut upload = |label: &str, data: Vec<f32>| -> Result<usize> {
            host.push((label.to_string(), data));
            Ok(host.len() - 1)
        };
        let packed = |p: &str| -> Result<Vec<f32>> {
            Ok([get(&format!("{p}.weight"))?, get(&format!("{p}.bias"))?].concat())
        };
        let emb = spec.cond_in;
        let kp = pad4(emb);
        let mut cond_w = Vec::new();
        let mut cond_b = Vec::new();
        let mut outputs = Vec::new();
        let (kernel, pre) = (spec.kernel, spec.prefix);
        // The largest block-internal tensor sizes the two scratch regions.
        let mut scratch = spec.horizon * spec.widths[1];
        for s in spec.stages() {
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
                    let toff = cond_w.len() / kp;
                    let lname = spec.block_linear(&name);
                    let w = get(&format!("{lname}.weight"))?;
                    for r in 0..spec.cond_cols(co) {
                        cond_w.extend_from_slice(&w[r * emb..(r + 1) * emb]);
                        cond_w.resize(cond_w.len() + kp - emb, 0.0);
                    }
                    cond_b.extend_from_slice(get(&format!("{lname}.bias"))?);
                    let s1 = Src::Region(Reg::Scratch1, 0);
                    let s2 = Src::Region(Reg::Scratch2, 0);
                    let conv = |weights, ci, input: Src, output: Src| Op::Conv {
                        weights,
                        ci,
                        co,
                        lin: len,
                        lout: len,
                        k: kernel,
                        stride: 1,
                        pad: kernel / 2,
                        transposed: false,
                        direct: true,
                        gemm: None,
                        input,
                        output,
                    };
                    let groups = spec.groups.of(co);
                    let (c0, n0) = spec.block_conv(&name, 0);
                    let c0 = upload(&c0, packed(&c0)?)?;
                    ops.push(conv(c0, ci, input.clone(), s1.clone()));
                    let n0 = upload(&n0, packed(&n0)?)?;
                    ops.push(Op::Norm {
                        weights: n0,
                        c: co,
                        groups,
                        len,
                        input: s1.clone(),
                        output: s2.clone(),
                        add: Add::Cond(toff),
                        residual: Src::Input,
                    });
                    let (c1, n1) = spec.block_conv(&name, 1);
                    let c1 = upload(&c1, packed(&c1)?)?;
                    ops.push(conv(c1, co, s2, s1.clone()));
                    let add = if ci != co {
                        let rname = format!("{pre}{name}.residual_conv");
                        let r = upload(&rname, packed(&rname)?)?;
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
                            direct: true,
                            gemm: None,
                            input: input.clone(),
                            output: output.clone(),
                        });
                        Add::Existing
                    } else {
                        Add::Residual
                    };
                    let n1 = upload(&n1, packed(&n1)?)?;
                    ops.push(Op::Norm {
                        weights: n1,
                        c: co,
                        groups,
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
                    let w = upload(&name, packed(&format!("{pre}{name}.conv"))?)?;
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
                        direct: true,
                        gemm: None,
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
                    let w = get(&format!("{pre}{name}.conv.weight"))?;
                    let mut t = vec![0.0; c * c * 4];
                    for i in 0..c {
                        for o in 0..c {
                            for k in 0..4 {
                                t[(o * c + i) * 4 + k] = w[(i * c + o) * 4 + k];
                            }
                        }
                    }
                    t.extend_from_slice(get(&format!("{pre}{name}.conv.bias"))?);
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
                        direct: true,
                        gemm: None,
                        input,
                        output: output.clone(),
                    });
                    if let Src::Region(reg, at) = output {
                        outputs.push((name, reg, at, c, 2 * len));
                    }
                }
            }
        }
        let (h, d, out_c) = (spec.horizon, spec.widths[1], spec.widths[0]);
        let [f0_name, g0_name, f1_name] = spec.final_names();
        let fk = spec.final_kernel;
        let f0 = upload(&f0_name, packed(&f0_name)?)?;
        ops.push(Op::Conv {
            weights: f0,
            ci: d,
            co: d,
            lin: h,
            lout: h,
            k: fk,
            stride: 1,
            pad: fk / 2,
            transposed: false,
            direct: true,
            gemm: None,
            input: Src::Region(Reg::FinalIn, 0),
            output: Src::Region(Reg::Scratch1, 0),
        });
        let g0 = upload(&g0_name, packed(&g0_name)?)?;
        ops.push(Op::Norm {
            weights: g0,
            c: d,
            groups: spec.groups.of(d),
            len: h,
            input: Src::Region(Reg::Scratch1, 0),
            output: Src::Region(Reg::FinalConv0, 0),
            add: Add::None,
            residual: Src::Input,
        });
        outputs.push(("final_conv.0".into(), Reg::FinalConv0, 0, d, h));
        let f1 = upload(&f1_name, packed(&f1_name)?)?;
        ops.push(Op::Conv {
            weights: f1,
            ci: d,
            co: out_c,
            lin: h,
            lout: h,
            k: 1,
            stride: 1,
            pad: 0,
            transposed: false,
            direct: true,
            gemm: None,
            input: Src::Region(Reg::FinalConv0, 0),
            output: Src::Region(Reg::Eps, 0),
        });
        outputs.push(("final_conv".into(), Reg::Eps, 0, out_c, h));

        // Region sizes per row.
        let w = &spec.widths;
        let l = spec.lengths();
        let n = spec.levels();
        let mut sizes: Vec<(Reg, usize, usize)> = vec![
            (Reg::Scratch1, scratch, 1),
            (Reg::Scratch2, scratch, 1),
            (Reg::Skip0, w[1], l[0]),
            (Reg::FinalIn, d, h),
            (Reg::FinalConv0, d, h),
            (Reg::Eps, out_c, h),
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

        // The GEMM path's weights: W [co, ci k] with K padded to 4, in the
        // GEMM family's layout, and the bias apart.
        let (mut cols_per_row, mut conv_out_per_row) = (0, 0);
        let wide = env_usize("SCOREFLOW_CONV_GEMM_WIDE", CONV_GEMM_WIDE);
        for op in &mut ops {
            if let Op::Conv {
                weights,
                ci,
                co,
                lout,
                k,
                transposed: false,
                direct,
                gemm,
                ..
            } = op
            {
                let (kk, kp) = (*ci * *k, pad4(*ci * *k));
                // A narrow conv may change path with the batch only where
                // both paths sum in one order (one fma chain over ci, then
                // the taps, + bias: bitwise equal, so a row's result still
                // does not depend on the batch); the portable GEMM sums
                // dot products of 4, so there it stays direct.
                if kk * *co < wide && gpu.gemm.family() == gemm::LinearFamily::Portable {
                    continue;
                }
                let (label, data) = &host[*weights];
                let mut w = vec![0.0f32; *co * kp];
                for (o, row) in w.chunks_exact_mut(kp).enumerate() {
                    row[..kk].copy_from_slice(&data[o * kk..(o + 1) * kk]);
                }
                let w = gemm::pack_weights(gpu.gemm.family(), &w, *co, kp / 4);
                let bias = (label.clone() + " bias", data[*co * kk..].to_vec());
                // A wide conv keeps only the GEMM's copy (in the direct
                // layer's place); a narrow one, small by definition, both.
                *direct = kk * *co < wide;
                let w_layer = if *direct {
                    host.push((label.clone() + " as GEMM", w));
                    host.len() - 1
                } else {
                    host[*weights].1 = w;
                    *weights
                };
                host.push(bias);
                *gemm = Some((w_layer, host.len() - 1));
                cols_per_row = cols_per_row.max(*lout * kp);
                conv_out_per_row = conv_out_per_row.max(*lout * pad4(*co));
            }
        }
        let layers = (host.iter())
            .map(|(label, data)| gpu.upload_weights(label, data))
            .collect::<Result<Vec<_>>>()?;

        let tb_width = cond_b.len();
        // In the layout the adapter's GEMM family reads (gemm::pack_weights).
        let cond_w = gemm::pack_weights(gpu.gemm.family(), &cond_w, tb_width, kp / 4);
        let cond_w = gpu.upload_weights("residual blocks' conditioning Linear", &cond_w)?;
        let cond_b = gpu.upload_weights("residual blocks' conditioning bias", &cond_b)?;
        let weight_bytes =
            layers.iter().map(|b| b.size()).sum::<u64>() + cond_w.size() + cond_b.size();
        Ok(Unet1d {
            conv_sg8: gpu.has_variant(Kernel::Conv1d, CONV1D_SG8),
            groupnorm_sg8: gpu.has_variant(Kernel::GroupNorm, GROUPNORM_SUBGROUP),
            spec,
            layers,
            ops,
            regions,
            per_row,
            cond_w,
            cond_b,
            tb_width,
            outputs,
            weight_bytes,
            cols_per_row,
            conv_out_per_row,
            gemm_rows: env_usize("SCOREFLOW_CONV_GEMM_ROWS", CONV_GEMM_ROWS),
        })
    }

    /// Arena floats the network uses for `rows` network rows.
    pub fn arena_floats(&self, rows: usize) -> usize {
        rows * self.per_row
    }

    /// Arena floats for `rows` rows plus the channels-first input region the
    /// sequence wrappers (ChiUNet1d, JannerUNet1d) permute x into.
    pub fn sequence_arena_floats(&self, rows: usize) -> usize {
        self.arena_floats(rows) + rows * self.spec.widths[0] * self.spec.horizon
    }

    /// That input region's view, after the trunk's regions.
    pub fn sequence_input(&self, rows: usize) -> Input {
        Input {
            off: self.arena_floats(rows) as u32,
            batch: rows,
        }
    }

    /// The permute of a sampler's token-major rows `[rows, H, C]` (the bind
    /// group's source) into [`Unet1d::sequence_input`], channels-first.
    pub fn permute_in(&self, bg: usize, rows: usize) -> Dispatch {
        let (h, c) = (self.spec.horizon, self.spec.widths[0]);
        let x = self.arena_floats(rows);
        // (r, t, c) at r h c + t c + c  ->  (r, c, t) at x + r c h + c h + t.
        permute(bg, rows, h, c, [0, h * c, c], [x, c * h, h])
    }

    /// The permute of the output `[rows, C, H]` back to token-major rows.
    pub fn permute_out(&self, bg: usize, rows: usize) -> Dispatch {
        let (h, c) = (self.spec.horizon, self.spec.widths[0]);
        let eps = self.eps_offset(rows) as usize;
        permute(bg, rows, c, h, [eps, c * h, h], [0, h * c, c])
    }

    /// Columns of every block's conditioning (the TB row width).
    pub fn cond_cols(&self) -> usize {
        self.tb_width
    }

    /// Floats per network row.
    pub fn floats_per_row(&self) -> usize {
        self.per_row
    }

    /// Where the network writes its output: [rows, C_in, H] at this arena offset.
    pub fn eps_offset(&self, rows: usize) -> u32 {
        self.view(&Src::Region(Reg::Eps, 0), rows, None).off
    }

    /// Module outputs (upstream names after the prefix) as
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
                    bs: (self.spec.widths[0] * self.spec.horizon) as u32,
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

    /// Buffers one plan of `rows` network rows needs besides the arena.
    pub fn plan_buffers(&self, gpu: &Gpu, rows: usize) -> TrunkScratch {
        let floats = |per_row: usize| (rows * per_row * 4) as u64;
        TrunkScratch {
            e: gpu.storage("Mish(e)", floats(pad4(self.spec.cond_in))),
            tb: gpu.storage("block conditioning", floats(pad4(self.tb_width))),
            cols: gpu.storage("im2col rows", floats(self.cols_per_row)),
            conv_out: gpu.storage("GEMM conv output", floats(self.conv_out_per_row)),
        }
    }

    /// Floats per network row of the largest buffer [`Unet1d::plan_buffers`]
    /// makes (for the one-binding limits).
    pub fn scratch_floats_per_row(&self) -> usize {
        (self.cols_per_row)
            .max(self.conv_out_per_row)
            .max(pad4(self.spec.cond_in))
            .max(pad4(self.tb_width))
    }

    /// Bind groups of one plan, pushed onto `out`; returns the first index.
    pub fn bind(
        &self,
        gpu: &Gpu,
        params: &wgpu::Buffer,
        b: &TrunkBuffers,
        out: &mut Vec<wgpu::BindGroup>,
    ) -> usize {
        let first = out.len();
        let (arena, e, tb) = (b.arena, b.e, b.tb);
        if self.spec.gather.is_some() {
            let g = b.gather.as_ref().expect("the gather's tables");
            out.push(gpu.bind(Kernel::TemporalEmbed, params, &[g.time, g.cond, g.rowt, e]));
        }
        out.push(gpu.bind(Kernel::Linear, params, &[e, &self.cond_w, &self.cond_b, tb]));
        for op in &self.ops {
            match op {
                Op::Conv {
                    weights,
                    direct,
                    gemm,
                    ..
                } => {
                    // Both paths' bind groups where both exist: each
                    // evaluation picks by its rows (Unet1d::conv_gemm).
                    if *direct {
                        let w = &self.layers[*weights];
                        out.push(gpu.bind(Kernel::Conv1d, params, &[w, arena]));
                    }
                    if let Some((w, bias)) = gemm {
                        let (w, bias) = (&self.layers[*w], &self.layers[*bias]);
                        out.push(gpu.bind(Kernel::Im2col, params, &[arena, b.cols]));
                        out.push(gpu.bind(Kernel::Linear, params, &[b.cols, w, bias, b.conv_out]));
                        out.push(gpu.bind(Kernel::Permute, params, &[b.conv_out, arena]));
                    }
                }
                Op::Norm { weights, .. } => out.push(gpu.bind(
                    Kernel::GroupNorm,
                    params,
                    &[&self.layers[*weights], tb, arena],
                )),
            }
        }
        first
    }

    /// Dispatches per network evaluation of `rows` rows.
    pub fn dispatches_per_eval(&self, rows: usize) -> usize {
        let per_op = |op: &Op| 1 + 2 * usize::from(self.conv_gemm(op, rows));
        usize::from(self.spec.gather.is_some()) + 1 + self.ops.iter().map(per_op).sum::<usize>()
    }

    /// Bind groups per evaluation (a conv with both paths has both's).
    pub fn bind_groups(&self) -> usize {
        let ops = self.ops.iter().map(Op::bind_groups).sum::<usize>();
        usize::from(self.spec.gather.is_some()) + 1 + ops
    }

    /// Whether conv `op` runs as im2col + GEMM in an evaluation of `rows` rows.
    fn conv_gemm(&self, op: &Op, rows: usize) -> bool {
        match op {
            Op::Conv {
                direct,
                gemm: Some(_),
                lout,
                k,
                stride,
                ..
            } => {
                // Where the adapter has the 8-lane direct kernel, a conv it
                // cannot take (k > 5, stride 2) would run the generic one,
                // slower than the GEMM at any batch (measured on lavapipe).
                let generic = self.conv_sg8 && (*stride != 1 || *k > CONV1D_SG8_TAPS);
                !direct || generic || rows * lout >= self.gemm_rows
            }
            _ => false,
        }
    }

    /// The dispatches of one evaluation of `rows` rows (the first
    /// `cond_rows` conditional) at time-table row `t` (or per row from
    /// `rowt` when `per_row_t`), reading x from `input`, writing the output
    /// to [`Unet1d::eps_offset`].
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
        let k = self.spec.cond_in;
        let ld = pad4(k);
        let mut bg = first_bg;
        if let Some((half, table_ld)) = self.spec.gather {
            out.push(Dispatch::new(
                Kernel::TemporalEmbed,
                bg,
                &[
                    rows as u32,
                    cond_rows as u32,
                    half as u32,
                    ld as u32,
                    t as u32,
                    per_row_t as u32,
                    table_ld as u32,
                    table_ld as u32,
                ],
                (rows * ld) as u64,
            ));
            bg += 1;
        }
        let (n, ldy) = (self.tb_width, pad4(self.tb_width));
        out.push(gemm::dispatch(gemm_caps, bg, rows, n, k, ld / 4, ldy, 0));
        let tb_ld = pad4(self.tb_width) as u32;
        let mut bg = bg + 1;
        for op in &self.ops {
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
                    direct,
                    input: src,
                    output,
                    ..
                } => {
                    let x = self.view(src, rows, Some(input));
                    let y = self.view(output, rows, Some(input));
                    if self.conv_gemm(op, rows) {
                        // After the direct path's bind group, where it has one.
                        let gbg = bg + usize::from(*direct);
                        let (m, kk, ld) = (rows * lout, ci * k, pad4(ci * k));
                        let geometry = [rows, *ci, *lin, *lout, *k, *stride, *pad];
                        let mut im2col = geometry.map(|v| v as u32).to_vec();
                        im2col.extend([x.off, x.bs, x.modulo, (ld / 4) as u32]);
                        out.push(Dispatch::new(
                            Kernel::Im2col,
                            gbg,
                            &im2col,
                            (m * ld / 4) as u64,
                        ));
                        let ldy = pad4(*co);
                        out.push(gemm::dispatch(
                            gemm_caps,
                            gbg + 1,
                            m,
                            *co,
                            kk,
                            ld / 4,
                            ldy,
                            0,
                        ));
                        // [rows, lout, co] (ld pad4(co)) -> the channels-first output.
                        out.push(permute(
                            gbg + 2,
                            rows,
                            *lout,
                            *co,
                            [0, lout * ldy, ldy],
                            [y.off as usize, y.bs as usize, *lout],
                        ));
                    } else {
                        debug_assert!(*transposed || 3 * stride + k <= 12);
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
                }
                Op::Norm {
                    c,
                    groups,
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
                        Add::Cond(o) if self.spec.film => (4, *o as u32),
                        Add::Cond(o) => (1, *o as u32),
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
                            *groups as u32,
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
                        (rows * groups * 64) as u64,
                    );
                    if self.groupnorm_sg8 {
                        // One (row, group) per 8-lane subgroup: 8 per workgroup of 64.
                        norm.variant = GROUPNORM_SUBGROUP;
                        norm.invocations = ((rows * groups) as u64).div_ceil(8) * 64;
                    }
                    out.push(norm);
                }
            }
            bg += op.bind_groups();
        }
    }
}
