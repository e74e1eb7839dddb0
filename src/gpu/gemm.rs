//! Linear-layer (GEMM) kernels: which one an adapter gets, the tile shape
//! each dispatch uses, and its parameter record.
//!
//! All compute `Y[M,N] = epilogue(X[M,K] W[N,K]^T + b)` with the bindings of
//! `linear.wgsl` (0 params at a dynamic offset, 1 X, 2 W padded to `k4`
//! vec4s per row, 3 bias, 4 Y read_write; epilogue 0 bias, 1 exact-erf GELU,
//! 2 residual `Y += ...`, 3 Mish). Each family is one WGSL file with one entry point
//! `main`; the tile shape travels in the parameter record (word 8, `rows`),
//! and Sg8 also compiles one pipeline per tile height (`override ROWS`).
//! [`LinearFamily::keys`] names an adapter's set, keyed by `rows` (`Gpu`
//! compiles each on first use); [`pipeline_key`] reads the key back from a
//! dispatch's parameters.
//!
//! - [`LinearFamily::Sg8`] (`linear_sg8.wgsl`): subgroup broadcast, for CPU
//!   adapters (lavapipe) whose subgroup size is fixed at 8.
//! - [`LinearFamily::Tiled`] (`linear_tiled.wgsl`): workgroup-memory tiles,
//!   for discrete, integrated and virtual GPUs.
//! - [`LinearFamily::Portable`] (`linear.wgsl`, the 4x4 register block):
//!   everything else (GL, no subgroups, other subgroup sizes, unknown).
//!
//! Summation order: Sg8 and Tiled compute every output as one fma chain over
//! k = 0..4*k4 in order from 0, then add the bias, whatever the tile shape;
//! Portable sums `dot()`s of 4 k values. The family is fixed per adapter and
//! the planner varies only the tile shape within it, so row i of a batch
//! gives bitwise the same result at any M (checked on the device by the
//! unit test below and by `benches/gemm.rs`, which also finds Sg8 and Tiled
//! bitwise equal on lavapipe).

use super::{Dispatch, Gpu, Kernel};

pub const PORTABLE_SOURCE: &str = concat!(
    include_str!("../../shaders/activations.wgsl"),
    include_str!("../../shaders/linear.wgsl")
);
// The two tiled families share Params, bindings and the epilogue store:
// linear_epilogue.wgsl comes first (WGSL has no includes).
pub const SG8_SOURCE: &str = concat!(
    include_str!("../../shaders/activations.wgsl"),
    include_str!("../../shaders/linear_epilogue.wgsl"),
    include_str!("../../shaders/linear_sg8.wgsl")
);
pub const TILED_SOURCE: &str = concat!(
    include_str!("../../shaders/activations.wgsl"),
    include_str!("../../shaders/linear_epilogue.wgsl"),
    include_str!("../../shaders/linear_tiled.wgsl")
);

/// Tile heights `linear_sg8.wgsl` implements (`tile_r12` ...): 12 for a
/// batch-1 policy of 11 tokens, 24 for its CFG-doubled batch, 32 and 64
/// for large M (64 rows amortise each per-lane W load over twice the FMAs
/// of 32; its spilled accumulators cost less than the loads it saves).
pub const SG8_ROWS: [u32; 4] = [12, 24, 32, 64];

/// Which linear kernel (WGSL file) an adapter uses.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum LinearFamily {
    Portable,
    Sg8,
    Tiled,
}

impl LinearFamily {
    /// The WGSL file name and text; the entry point is `main` in all three.
    pub fn file(self) -> (&'static str, &'static str) {
        match self {
            LinearFamily::Portable => ("linear.wgsl", PORTABLE_SOURCE),
            LinearFamily::Sg8 => ("linear_sg8.wgsl", SG8_SOURCE),
            LinearFamily::Tiled => ("linear_tiled.wgsl", TILED_SOURCE),
        }
    }

    /// Builds the pipeline with `layout`, the bind group layout of
    /// `Kernel::Linear` (uniform at a dynamic offset, then read, read, read,
    /// read_write storage), so the engine's bind groups fit. One pipeline
    /// serves every plan of the family. Sg8 needs `Features::SUBGROUP` on
    /// the device.
    pub fn build(
        self,
        device: &wgpu::Device,
        layout: &wgpu::BindGroupLayout,
    ) -> wgpu::ComputePipeline {
        let (file, source) = self.file();
        build(device, layout, file, source, &[])
    }

    /// The keys ([`pipeline_key`]: the `rows` of the plans they serve) of
    /// the family's pipelines: Sg8 one per tile height, Tiled 64, 16 and 4,
    /// Portable 4.
    pub fn keys(self) -> &'static [u32] {
        match self {
            LinearFamily::Sg8 => &SG8_ROWS,
            LinearFamily::Tiled => &[64, 16, 4],
            LinearFamily::Portable => &[4],
        }
    }

    /// The key whose pipeline serves plans with key `key`: Tiled's plans
    /// share one (the tile height is a run-time parameter).
    pub fn shared_key(self, key: u32) -> u32 {
        match self {
            LinearFamily::Tiled => 64,
            _ => key,
        }
    }

    /// The pipeline for plans with key `key` (one of [`LinearFamily::keys`]).
    pub fn pipeline(
        self,
        device: &wgpu::Device,
        layout: &wgpu::BindGroupLayout,
        key: u32,
    ) -> wgpu::ComputePipeline {
        match self {
            LinearFamily::Sg8 => LinearFamily::build_sg8_rows(device, layout, key),
            LinearFamily::Tiled | LinearFamily::Portable => self.build(device, layout),
        }
    }

    /// Every pipeline of the family, keyed as [`LinearFamily::keys`].
    pub fn pipelines(
        self,
        device: &wgpu::Device,
        layout: &wgpu::BindGroupLayout,
    ) -> Vec<(u32, wgpu::ComputePipeline)> {
        (self.keys().iter())
            .map(|&key| (key, self.pipeline(device, layout, key)))
            .collect()
    }

    /// An Sg8 pipeline for plans with `rows` only (it ignores Params.rows),
    /// from [`sg8_source`]: about 10% faster on lavapipe than
    /// [`LinearFamily::build`], which carries every tile height.
    pub fn build_sg8_rows(
        device: &wgpu::Device,
        layout: &wgpu::BindGroupLayout,
        rows: u32,
    ) -> wgpu::ComputePipeline {
        assert!(
            SG8_ROWS.contains(&rows),
            "linear_sg8.wgsl has no {rows}-row tile"
        );
        let source = sg8_source(rows);
        build(
            device,
            layout,
            "linear_sg8.wgsl",
            &source,
            &[("ROWS", rows as f64)],
        )
    }
}

pub(super) fn build(
    device: &wgpu::Device,
    layout: &wgpu::BindGroupLayout,
    file: &str,
    source: &str,
    constants: &[(&str, f64)],
) -> wgpu::ComputePipeline {
    let module = device.create_shader_module(wgpu::ShaderModuleDescriptor {
        label: Some(file),
        source: wgpu::ShaderSource::Wgsl(source.into()),
    });
    let pipeline_layout = device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
        label: Some(file),
        bind_group_layouts: &[Some(layout)],
        immediate_size: 0,
    });
    device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
        label: Some(file),
        layout: Some(&pipeline_layout),
        module: &module,
        entry_point: Some("main"),
        compilation_options: wgpu::PipelineCompilationOptions {
            constants,
            ..Default::default()
        },
        cache: None,
    })
}

/// `linear_sg8.wgsl` without the `// @tile R` ... `// @end` blocks of the
/// other tile heights: what a pipeline with `ROWS = rows` compiles.
pub fn sg8_source(rows: u32) -> String {
    let keep = format!("// @tile {rows}");
    let mut out = String::with_capacity(SG8_SOURCE.len());
    let mut skipping = false;
    for line in SG8_SOURCE.lines() {
        let t = line.trim();
        if t.starts_with("// @tile ") {
            skipping = t != keep;
        } else if t == "// @end" {
            skipping = false;
            continue;
        }
        if !skipping {
            out.push_str(line);
            out.push('\n');
        }
    }
    out
}

/// How one linear dispatch runs: the family and its tile shape.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct LinearPlan {
    pub family: LinearFamily,
    /// Output rows per tile (Portable 4; Sg8 one of [`SG8_ROWS`]; Tiled 64, 16 or 4).
    pub rows: u32,
    /// Sg8: tiles (subgroups of 8 lanes) per 64-invocation workgroup, 1..=8.
    pub wg_tiles: u32,
}

impl LinearPlan {
    /// Output columns per tile.
    pub fn cols(&self) -> u32 {
        match self.family {
            LinearFamily::Portable => 4,
            LinearFamily::Sg8 => 32,
            LinearFamily::Tiled => 64,
        }
    }

    pub fn name(&self) -> String {
        match self.family {
            LinearFamily::Portable => "portable4x4".into(),
            LinearFamily::Sg8 => format!("sg8_r{}_w{}", self.rows, self.wg_tiles),
            LinearFamily::Tiled => format!("tiled{}x64", self.rows),
        }
    }

    /// Invocations to dispatch for M = `m`, N = `n` (the engine's `grid()`
    /// rounds up to workgroups of 64; surplus tiles do nothing).
    pub fn invocations(&self, m: usize, n: usize) -> u64 {
        let tiles = (m.div_ceil(self.rows as usize) * n.div_ceil(self.cols() as usize)) as u64;
        match self.family {
            LinearFamily::Portable => tiles,
            LinearFamily::Sg8 => tiles.div_ceil(self.wg_tiles.clamp(1, 8) as u64) * 64,
            LinearFamily::Tiled => tiles * 64,
        }
    }

    /// The Params record (u32 words). `k` is the unpadded K (W rows hold
    /// `k.div_ceil(4)` vec4s), `ldx4` the row stride of X in vec4s, `ldy`
    /// the row stride of Y in floats. Words 0..7 are linear.wgsl's layout.
    pub fn params(
        &self,
        m: usize,
        n: usize,
        k: usize,
        ldx4: usize,
        ldy: usize,
        epilogue: u32,
    ) -> [u32; 9] {
        [
            m as u32,
            n as u32,
            k.div_ceil(4) as u32,
            ldx4 as u32,
            ldy as u32,
            n.div_ceil(self.cols() as usize).max(1) as u32,
            epilogue,
            if self.family == LinearFamily::Sg8 {
                self.wg_tiles
            } else {
                0
            },
            self.rows,
        ]
    }
}

/// The pipeline a linear dispatch needs, from its parameter words (as made
/// by [`LinearPlan::params`]): one of [`LinearFamily::keys`].
pub fn pipeline_key(params: &[u32]) -> u32 {
    params[8]
}

/// What the choice depends on.
#[derive(Clone, Debug, PartialEq)]
pub struct GemmCaps {
    pub device_type: wgpu::DeviceType,
    /// Subgroups enabled on the device, with the adapter's (min, max) size.
    pub subgroups: Option<(u32, u32)>,
    pub max_workgroup_bytes: u32,
    /// Host threads a CPU adapter runs workgroups on (llvmpipe: one per
    /// CPU, or LP_NUM_THREADS).
    pub threads: u32,
}

fn host_threads() -> u32 {
    std::env::var("LP_NUM_THREADS")
        .ok()
        .and_then(|s| s.trim().parse::<u32>().ok())
        .filter(|&t| t > 0)
        .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get() as u32))
}

impl GemmCaps {
    /// For the engine's device (what [`GemmCaps::from_adapter`] gave when
    /// the device was created, GPU paths included).
    pub fn of(gpu: &Gpu) -> Self {
        gpu.gemm.clone()
    }

    /// For a device created from an adapter with `info` and `limits`, with
    /// `features` enabled.
    pub fn from_adapter(
        info: &wgpu::AdapterInfo,
        features: wgpu::Features,
        limits: &wgpu::Limits,
    ) -> Self {
        GemmCaps {
            device_type: info.device_type,
            subgroups: features
                .contains(wgpu::Features::SUBGROUP)
                .then_some((info.subgroup_min_size, info.subgroup_max_size)),
            max_workgroup_bytes: limits.max_compute_workgroup_storage_size,
            threads: host_threads(),
        }
    }

    /// Every pipeline [`plan`] can ask for on this device, keyed as
    /// [`pipeline_key`] reads them. `layout` is the bind group layout of
    /// `Kernel::Linear`. On lavapipe the four Sg8 pipelines take 0.5-1 s
    /// together (the engine compiles each on first use instead).
    pub fn build_pipelines(
        &self,
        device: &wgpu::Device,
        layout: &wgpu::BindGroupLayout,
    ) -> Vec<(u32, wgpu::ComputePipeline)> {
        self.family().pipelines(device, layout)
    }

    /// The adapter's linear kernel.
    pub fn family(&self) -> LinearFamily {
        let gpu = matches!(
            self.device_type,
            wgpu::DeviceType::DiscreteGpu
                | wgpu::DeviceType::IntegratedGpu
                | wgpu::DeviceType::VirtualGpu
        );
        // Sg8 maps lanes to rows with the size baked in: only a fixed 8.
        if self.device_type == wgpu::DeviceType::Cpu && self.subgroups == Some((8, 8)) {
            LinearFamily::Sg8
        } else if gpu && self.max_workgroup_bytes >= 2 * 256 * 16 {
            LinearFamily::Tiled
        } else {
            LinearFamily::Portable
        }
    }
}

/// Sg8 time of one tile per k4 step, in microseconds on one core of the
/// lavapipe machine (fitted: a fixed part for the 4 per-lane W loads, a part
/// per row for its FMAs and broadcasts).
fn sg8_tile_us(rows: u32) -> f64 {
    0.083 + 0.009 * rows as f64
}

/// Rough costs, in microseconds, of an idle subgroup in a workgroup (llvmpipe
/// still runs its masked-off code) and of a workgroup launch: what makes
/// `wg_tiles` = 1 about a third slower than 8 at the same balance.
const SG8_IDLE_US: f64 = 1.0;
const SG8_WG_US: f64 = 0.5;

/// Estimated time of `tiles` tiles of `tile_us` each, `per_wg` to a
/// workgroup, on `threads` threads that each take the next workgroup when
/// free (llvmpipe's pool).
fn sg8_time(tiles: u64, per_wg: u64, threads: u64, tile_us: f64) -> f64 {
    let wgs = tiles.div_ceil(per_wg);
    let full_rounds = (wgs - 1) / threads;
    // Workgroups go out in order, so the last round holds the short one; the
    // round ends with a full workgroup unless the short one is alone in it.
    let last = tiles - (wgs - 1) * per_wg;
    let tail = if wgs - full_rounds * threads > 1 {
        per_wg
    } else {
        last
    };
    let per_thread = wgs.div_ceil(threads) as f64;
    (full_rounds * per_wg + tail) as f64 * tile_us
        + per_thread * (SG8_WG_US + (8 - per_wg) as f64 * SG8_IDLE_US)
}

/// The plan for one linear layer of `m` rows, `n` outputs and `k` inputs.
/// Only the tile shape depends on the sizes, never the summation order.
/// W as the family's kernel reads it, from PyTorch's row-major layout
/// padded to `k4` vec4s per row ([n, 4 k4] floats). Sg8 wants each
/// 32-column tile's rows interleaved by k: vec4 (tile, k, column c) at
/// ((tile k4 + k) 32 + c), so a subgroup's loads at one k are 512
/// contiguous bytes and each lane's 4 columns one cache line (on lavapipe
/// about 10-15% faster than strided rows once the weights are out of cache);
/// columns past n repeat the last row (their results are dropped). The
/// other families read the row-major layout as it is.
pub fn pack_weights(family: LinearFamily, w: &[f32], n: usize, k4: usize) -> Vec<f32> {
    assert_eq!(w.len(), n * k4 * 4, "W must be [n, 4 k4]");
    if family != LinearFamily::Sg8 || n == 0 {
        return w.to_vec();
    }
    let tiles = n.div_ceil(32);
    let mut out = vec![0.0; tiles * 32 * k4 * 4];
    for tile in 0..tiles {
        for k in 0..k4 {
            for c in 0..32 {
                let row = (tile * 32 + c).min(n - 1);
                let dst = ((tile * k4 + k) * 32 + c) * 4;
                out[dst..dst + 4].copy_from_slice(&w[(row * k4 + k) * 4..(row * k4 + k) * 4 + 4]);
            }
        }
    }
    out
}

/// Rows of `w` [n, k] zero-padded to a multiple of 4 columns ([n, 4 k4]):
/// the layout every GEMM family's W starts from.
pub fn padded_rows(w: &[f32], n: usize, k: usize) -> Vec<f32> {
    let kp = k.div_ceil(4) * 4;
    let mut out = vec![0.0; n * kp];
    for r in 0..n {
        out[r * kp..r * kp + k].copy_from_slice(&w[r * k..(r + 1) * k]);
    }
    out
}

/// A PyTorch `Linear` (weight [n, k], bias [n]) on the device, W laid out
/// for the adapter's GEMM family.
#[derive(Clone)]
pub struct Linear {
    pub weight: wgpu::Buffer,
    pub bias: wgpu::Buffer,
    pub n: usize,
    pub k: usize,
}

impl Linear {
    /// Uploads row-major `w` and `b` (padded, then [`pack_weights`]); a
    /// tensor past one binding is `Error::TooLarge`.
    pub fn upload(
        gpu: &Gpu,
        name: &str,
        w: &[f32],
        b: &[f32],
        n: usize,
        k: usize,
    ) -> crate::Result<Self> {
        let packed = pack_weights(gpu.gemm.family(), &padded_rows(w, n, k), n, k.div_ceil(4));
        Ok(Linear {
            weight: gpu.upload_weights(name, &packed)?,
            bias: gpu.upload_weights(name, b)?,
            n,
            k,
        })
    }

    /// `Y = epilogue(X W^T + b)` over `m` rows, X and Y at their padded row
    /// strides (pad4(k), pad4(n)), through `bind_group`: the planned tile
    /// shape and its pipeline.
    pub fn dispatch(
        &self,
        caps: &GemmCaps,
        bind_group: usize,
        m: usize,
        epilogue: u32,
    ) -> Dispatch {
        let (n, k) = (self.n, self.k);
        dispatch(
            caps,
            bind_group,
            m,
            n,
            k,
            k.div_ceil(4),
            n.div_ceil(4) * 4,
            epilogue,
        )
    }
}

/// The linear dispatch of `m` x `n` outputs over `k` through `bind_group`
/// (X at `ldx4` vec4s a row, Y at `ldy` floats): the planned tile shape and
/// its pipeline.
#[allow(clippy::too_many_arguments)]
pub fn dispatch(
    caps: &GemmCaps,
    bind_group: usize,
    m: usize,
    n: usize,
    k: usize,
    ldx4: usize,
    ldy: usize,
    epilogue: u32,
) -> Dispatch {
    let plan = plan(caps, m, n, k);
    let params = plan.params(m, n, k, ldx4, ldy, epilogue);
    let mut d = Dispatch::new(Kernel::Linear, bind_group, &params, plan.invocations(m, n));
    d.variant = pipeline_key(&params);
    d
}

pub fn plan(caps: &GemmCaps, m: usize, n: usize, k: usize) -> LinearPlan {
    let (m, n, k4) = (
        m.max(1) as u64,
        n.max(1) as u64,
        k.div_ceil(4).max(1) as f64,
    );
    match caps.family() {
        LinearFamily::Portable => LinearPlan {
            family: LinearFamily::Portable,
            rows: 4,
            wg_tiles: 0,
        },
        LinearFamily::Tiled => {
            // 64-row tiles leave most of a GPU idle at small M (a 128-SM
            // part wants hundreds of workgroups); 16-row tiles give 4x more,
            // and below that the 4-row tile (no barriers) 4x more again:
            // N = 360 at M = 11 is 6 workgroups of 16 rows, 18 of 4. The
            // thresholds are reasoned, not yet timed on a GPU.
            let tiles = |rows: u64| m.div_ceil(rows) * n.div_ceil(64);
            LinearPlan {
                family: LinearFamily::Tiled,
                rows: if tiles(64) >= 256 {
                    64
                } else if tiles(16) >= 128 {
                    16
                } else {
                    4
                },
                wg_tiles: 0,
            }
        }
        LinearFamily::Sg8 => {
            let threads = caps.threads.max(1) as u64;
            let mut best = (f64::INFINITY, 32, 8);
            for rows in SG8_ROWS {
                let tiles = m.div_ceil(rows as u64) * n.div_ceil(32);
                for per_wg in (1..=8u64).rev() {
                    let t = sg8_time(tiles, per_wg, threads, k4 * sg8_tile_us(rows));
                    // Ties (within 1%) go to the earlier: fewer, fuller workgroups.
                    if t < best.0 * 0.99 {
                        best = (t, rows, per_wg as u32);
                    }
                }
            }
            LinearPlan {
                family: LinearFamily::Sg8,
                rows: best.1,
                wg_tiles: best.2,
            }
        }
    }
}

/// [`plan`] for the engine's device.
pub fn plan_linear(gpu: &Gpu, m: usize, n: usize, k: usize) -> LinearPlan {
    plan(&GemmCaps::of(gpu), m, n, k)
}

#[cfg(test)]
mod tests {
    use super::super::{grid, Kernel};
    use super::*;

    fn validate(file: &str, source: &str) -> naga::Module {
        let module = naga::front::wgsl::parse_str(source)
            .unwrap_or_else(|e| panic!("{file}: {}", e.emit_to_string(source)));
        naga::valid::Validator::new(
            naga::valid::ValidationFlags::all(),
            naga::valid::Capabilities::all(),
        )
        .validate(&module)
        .unwrap_or_else(|e| panic!("{file}: {}", e.emit_to_string(source)));
        module
    }

    #[test]
    fn shaders_validate_with_naga() {
        for family in [
            LinearFamily::Sg8,
            LinearFamily::Tiled,
            LinearFamily::Portable,
        ] {
            let (file, source) = family.file();
            let module = validate(file, source);
            let main = module
                .entry_points
                .iter()
                .find(|e| e.name == "main")
                .expect("main");
            assert_eq!(
                main.workgroup_size,
                [64, 1, 1],
                "{file}: the engine dispatches workgroups of 64"
            );
        }
        // What the per-height pipelines compile: valid, with that tile only.
        for rows in SG8_ROWS {
            let source = sg8_source(rows);
            validate(&format!("linear_sg8.wgsl, rows {rows}"), &source);
            for other in SG8_ROWS {
                assert_eq!(
                    source.contains(&format!("tile_r{other}(")),
                    other == rows,
                    "rows {rows}: tile_r{other}"
                );
                assert!(SG8_SOURCE.contains(&format!("fn tile_r{other}(")));
            }
        }
    }

    fn caps(
        device_type: wgpu::DeviceType,
        subgroups: Option<(u32, u32)>,
        threads: u32,
    ) -> GemmCaps {
        GemmCaps {
            device_type,
            subgroups,
            max_workgroup_bytes: 32768,
            threads,
        }
    }

    #[test]
    fn families() {
        use wgpu::DeviceType as D;
        assert_eq!(caps(D::Cpu, Some((8, 8)), 2).family(), LinearFamily::Sg8);
        assert_eq!(
            caps(D::Cpu, Some((4, 4)), 2).family(),
            LinearFamily::Portable
        );
        assert_eq!(
            caps(D::Cpu, Some((8, 16)), 2).family(),
            LinearFamily::Portable
        );
        assert_eq!(caps(D::Cpu, None, 2).family(), LinearFamily::Portable);
        assert_eq!(
            caps(D::DiscreteGpu, Some((32, 32)), 2).family(),
            LinearFamily::Tiled
        );
        assert_eq!(
            caps(D::IntegratedGpu, None, 2).family(),
            LinearFamily::Tiled
        );
        assert_eq!(caps(D::Other, None, 2).family(), LinearFamily::Portable);
        let mut tiny = caps(D::DiscreteGpu, None, 2);
        tiny.max_workgroup_bytes = 4096;
        assert_eq!(tiny.family(), LinearFamily::Portable);
    }

    #[test]
    fn plans_cover_every_output_once() {
        for c in [
            caps(wgpu::DeviceType::Cpu, Some((8, 8)), 2),
            caps(wgpu::DeviceType::Cpu, Some((8, 8)), 16),
            caps(wgpu::DeviceType::DiscreteGpu, None, 2),
            caps(wgpu::DeviceType::Other, None, 2),
        ] {
            for m in [1, 7, 11, 22, 64, 100, 704, 1408, 5000] {
                for n in [1, 3, 33, 360, 1080, 1440] {
                    let p = plan(&c, m, n, 360);
                    assert_eq!(p.family, c.family());
                    let words = p.params(m, n, 361, 91, n.next_multiple_of(4), 2);
                    assert_eq!(words[2], 91);
                    // Tiles reachable by the dispatched invocations cover M x N.
                    let tiles = m.div_ceil(p.rows as usize) * n.div_ceil(p.cols() as usize);
                    let per_tile = match p.family {
                        LinearFamily::Portable => 1.0,
                        LinearFamily::Sg8 => {
                            assert!(SG8_ROWS.contains(&p.rows) && (1..=8).contains(&p.wg_tiles));
                            64.0 / p.wg_tiles as f64
                        }
                        LinearFamily::Tiled => {
                            assert!([64, 16, 4].contains(&p.rows));
                            64.0
                        }
                    };
                    assert!(
                        p.invocations(m, n) as f64 >= tiles as f64 * per_tile - 1e-9,
                        "{c:?} {m} {n}"
                    );
                }
            }
        }
    }

    #[test]
    fn kitchen_plans() {
        // Batch 1 of 11 tokens: 12-row tiles, 24 for its CFG-doubled batch;
        // large batches: 64-row tiles.
        let c = caps(wgpu::DeviceType::Cpu, Some((8, 8)), 2);
        assert_eq!(plan(&c, 11, 1080, 360).rows, 12);
        assert_eq!(plan(&c, 22, 1080, 360).rows, 24);
        // 12 tiles on 2 threads: two full workgroups of 6, not 8 + 4.
        assert_eq!(plan(&c, 11, 360, 360).wg_tiles, 6);
        assert_eq!(plan(&c, 704, 1080, 360).rows, 64);
        assert_eq!(plan(&c, 1408, 360, 1440).rows, 64);
        // A GPU: 4-row tiles at batch 1 with or without CFG, 16 from batch 64
        // (M = 704), 64 once those fill 256 workgroups.
        let g = caps(wgpu::DeviceType::DiscreteGpu, Some((32, 32)), 2);
        assert_eq!(plan(&g, 11, 1080, 360).rows, 4);
        assert_eq!(plan(&g, 22, 360, 1440).rows, 4);
        assert_eq!(plan(&g, 704, 360, 1440).rows, 16);
        assert_eq!(plan(&g, 704, 1440, 360).rows, 16);
        assert_eq!(plan(&g, 45056, 360, 1440).rows, 64);
    }

    /// Runs `plan` once on the engine's device; returns Y.
    #[allow(clippy::too_many_arguments)]
    fn run(
        gpu: &Gpu,
        pipeline: &wgpu::ComputePipeline,
        plan: &LinearPlan,
        (m, n, k): (usize, usize, usize),
        x: &[f32],
        w: &[f32],
        b: &[f32],
        y0: &[f32],
        epilogue: u32,
    ) -> Vec<f32> {
        use wgpu::util::DeviceExt;
        let dev = &gpu.device;
        let buf = |data: &[f32], usage| {
            dev.create_buffer_init(&wgpu::util::BufferInitDescriptor {
                label: None,
                contents: bytemuck::cast_slice(data),
                usage,
            })
        };
        let st = wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_SRC;
        let pad16 = |v: &[f32]| [v, &vec![0.0; v.len().next_multiple_of(4) - v.len()]].concat();
        let (xb, wb, bb, yb) = (
            buf(&pad16(x), st),
            buf(&pad16(&pack_weights(plan.family, w, n, k.div_ceil(4))), st),
            buf(&pad16(b), st),
            buf(&pad16(y0), st),
        );
        let mut words = [0u32; 64];
        words[..9].copy_from_slice(&plan.params(
            m,
            n,
            k,
            k.div_ceil(4),
            n.next_multiple_of(4),
            epilogue,
        ));
        let params = dev.create_buffer_init(&wgpu::util::BufferInitDescriptor {
            label: None,
            contents: bytemuck::cast_slice(&words),
            usage: wgpu::BufferUsages::UNIFORM,
        });
        fn entry(binding: u32, buffer: &wgpu::Buffer) -> wgpu::BindGroupEntry<'_> {
            wgpu::BindGroupEntry {
                binding,
                resource: buffer.as_entire_binding(),
            }
        }
        let bind_group = dev.create_bind_group(&wgpu::BindGroupDescriptor {
            label: None,
            layout: gpu.layout(Kernel::Linear),
            entries: &[
                entry(0, &params),
                entry(1, &xb),
                entry(2, &wb),
                entry(3, &bb),
                entry(4, &yb),
            ],
        });
        let read = dev.create_buffer(&wgpu::BufferDescriptor {
            label: None,
            size: yb.size(),
            usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let mut enc = dev.create_command_encoder(&Default::default());
        {
            let mut pass = enc.begin_compute_pass(&Default::default());
            pass.set_pipeline(pipeline);
            pass.set_bind_group(0, &bind_group, &[0]);
            let (gx, gy) = grid(
                plan.invocations(m, n),
                gpu.limits.max_compute_workgroups_per_dimension,
            );
            pass.dispatch_workgroups(gx, gy, 1);
        }
        enc.copy_buffer_to_buffer(&yb, 0, &read, 0, yb.size());
        gpu.queue.submit(Some(enc.finish()));
        read.slice(..)
            .map_async(wgpu::MapMode::Read, |r| r.unwrap());
        dev.poll(wgpu::PollType::wait_indefinitely()).unwrap();
        let out = bytemuck::pod_collect_to_vec(&read.slice(..).get_mapped_range().unwrap());
        out
    }

    /// Every plan of every family the device can run (the portable and the
    /// GPU tiled kernels run anywhere, Sg8 on 8-lane CPU adapters), on odd
    /// shapes and every epilogue, against an f64 reference; and rows equal
    /// bitwise across M and tile shapes. Skips without an adapter.
    #[test]
    fn on_device_matches_reference_and_is_independent_of_m() {
        let Ok(gpu) = Gpu::new() else {
            eprintln!("no adapter: skipped");
            return;
        };
        let caps = GemmCaps::of(&gpu);
        let mut families = vec![LinearFamily::Tiled, LinearFamily::Portable];
        if caps.family() == LinearFamily::Sg8 {
            families.insert(0, LinearFamily::Sg8);
        }
        let pipelines: Vec<(LinearFamily, u32, wgpu::ComputePipeline)> = (families.iter())
            .flat_map(|&f| {
                (f.pipelines(&gpu.device, gpu.layout(Kernel::Linear))
                    .into_iter())
                .map(move |(key, p)| (f, key, p))
            })
            .collect();
        let pipeline = |p: &LinearPlan| {
            let key = p.family.shared_key(p.rows);
            &(pipelines.iter())
                .find(|(f, k, _)| *f == p.family && *k == key)
                .expect("pipeline")
                .2
        };
        let mut plans: Vec<LinearPlan> = Vec::new();
        if caps.family() == LinearFamily::Sg8 {
            plans.extend(SG8_ROWS.iter().map(|&rows| LinearPlan {
                family: LinearFamily::Sg8,
                rows,
                wg_tiles: 8,
            }));
            plans.push(LinearPlan {
                family: LinearFamily::Sg8,
                rows: 12,
                wg_tiles: 3,
            });
        }
        plans.extend([64, 16, 4].map(|rows| LinearPlan {
            family: LinearFamily::Tiled,
            rows,
            wg_tiles: 0,
        }));
        plans.push(LinearPlan {
            family: LinearFamily::Portable,
            rows: 4,
            wg_tiles: 0,
        });
        // Deterministic values in [-1, 1).
        let vals = |seed: u32, len: usize| -> Vec<f32> {
            (0..len as u32)
                .map(|i| {
                    ((i.wrapping_mul(2654435761)
                        .wrapping_add(seed.wrapping_mul(40503))
                        >> 8) as f32
                        / (1 << 24) as f32)
                        * 2.0
                        - 1.0
                })
                .collect()
        };
        // Odd N (element stores), N a multiple of 4 (whole-vec4 stores), K
        // past a whole 16-k tile (the partial last tile and the zero-filled
        // loads beyond K).
        for (m, n, k) in [(37usize, 70usize, 45usize), (37, 72, 50), (13, 128, 61)] {
            let (k4, ldy) = (k.div_ceil(4), n.next_multiple_of(4));
            let mut x = vec![0.0; m * k4 * 4];
            let mut w = vec![0.0; n * k4 * 4];
            let xv = vals(1, m * k);
            let wv = vals(2, n * k);
            for r in 0..m {
                x[r * k4 * 4..r * k4 * 4 + k].copy_from_slice(&xv[r * k..(r + 1) * k]);
            }
            for r in 0..n {
                w[r * k4 * 4..r * k4 * 4 + k].copy_from_slice(&wv[r * k..(r + 1) * k]);
            }
            let b = vals(3, n);
            let y0 = vals(4, m * ldy);
            let erf = |v: f64| {
                // Abramowitz-Stegun 7.1.26 is too coarse; integrate instead.
                let steps = 2000;
                let h = v / steps as f64;
                let f = |t: f64| (-t * t).exp();
                let mut s = f(0.0) + f(v);
                for i in 1..steps {
                    s += f(i as f64 * h) * if i % 2 == 1 { 4.0 } else { 2.0 };
                }
                s * h / 3.0 * 2.0 / std::f64::consts::PI.sqrt()
            };
            let mut first: Option<Vec<f32>> = None;
            for plan in &plans {
                for epilogue in 0..5 {
                    let y = run(
                        &gpu,
                        pipeline(plan),
                        plan,
                        (m, n, k),
                        &x,
                        &w,
                        &b,
                        &y0,
                        epilogue,
                    );
                    for r in 0..m {
                        for c in 0..ldy {
                            let got = y[r * ldy + c];
                            if c >= n {
                                assert_eq!(
                                    got.to_bits(),
                                    y0[r * ldy + c].to_bits(),
                                    "padding {plan:?}"
                                );
                                continue;
                            }
                            let mut s = b[c] as f64;
                            for i in 0..k {
                                s += x[r * k4 * 4 + i] as f64 * w[c * k4 * 4 + i] as f64;
                            }
                            let want = match epilogue {
                                1 => 0.5 * s * (1.0 + erf(s / std::f64::consts::SQRT_2)),
                                2 => y0[r * ldy + c] as f64 + s,
                                3 => s * (s.exp().ln_1p()).tanh(),
                                4 => s / (1.0 + (-s).exp()),
                                _ => s,
                            };
                            assert!(
                                (got as f64 - want).abs() < 2e-6 * (1.0 + want.abs()),
                                "{plan:?} e{epilogue} ({r},{c}): {got} vs {want}"
                            );
                        }
                    }
                    if epilogue == 0 {
                        // Rows 0..11 alone (M = 11) match the M = 37 run bitwise.
                        let small = run(
                            &gpu,
                            pipeline(plan),
                            plan,
                            (11, n, k),
                            &x[..11 * k4 * 4],
                            &w,
                            &b,
                            &y0[..11 * ldy],
                            0,
                        );
                        assert!(
                            small
                                .iter()
                                .zip(&y)
                                .all(|(a, b)| a.to_bits() == b.to_bits()),
                            "{plan:?}: M changes row results"
                        );
                        match &first {
                            None => first = Some(y),
                            Some(y1) => assert!(
                                plan.family == LinearFamily::Portable
                                    || y1.iter().zip(&y).all(|(a, b)| a.to_bits() == b.to_bits()),
                                "{plan:?}: tile shape changes results"
                            ),
                        }
                    }
                }
            }
        }
    }
}
