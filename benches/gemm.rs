//! Linear-layer kernel benchmark: `cargo bench --bench gemm`.
//!
//! First correctness lines: edge shapes (odd M, N, K, wide strides) with
//! every epilogue for every tile shape, against a CPU f64 reference, and a
//! bitwise check that a row's result depends neither on M nor on the tile
//! shape. Then, for each kitchen BESO shape, the plan `src/gpu/gemm.rs`
//! picks on this adapter and the portable 4x4 kernel (GEMM_PLANS adds
//! others) as JSON lines: variant, M, N, K, GFLOP/s from the best wall time
//! (one dispatch per timing, many in one pass and submit), GFLOP per
//! CPU-second of this process (on a shared machine the wall clock also
//! counts other jobs), max abs and relative error. Exits 1 if a check fails.
//!
//! A `first_dispatch` line per tile shape gives its first dispatch's
//! milliseconds: llvmpipe's JIT compile when MESA_SHADER_CACHE_DIR is a new
//! folder.
//!
//! It uses the engine's device (`Features::SUBGROUP` when the adapter has
//! it) and builds every family's pipelines through gemm.rs.
//!
//! Env: GEMM_ADAPTER (part of the adapter name, or a backend name),
//! GEMM_PLANS (`all`, or names such as `sg8_r12_w6,tiled16x64`),
//! GEMM_SHAPES (`M:K:N,...`), GEMM_SECONDS (per timing, default 0.25),
//! GEMM_RUNS (best of, default 3), GEMM_CHECKS=0 (timings only).

use scoreflow::gpu::gemm::{self, GemmCaps, LinearFamily, LinearPlan};
use scoreflow::gpu::{grid, Gpu, Kernel};
use std::time::Instant;

/// Deterministic uniform values in [-1, 1) (xorshift; no rand dependency).
fn fill(seed: u64, len: usize, scale: f32) -> Vec<f32> {
    let mut s = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    (0..len)
        .map(|_| {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            ((s >> 40) as f32 / (1u64 << 24) as f32 * 2.0 - 1.0) * scale
        })
        .collect()
}

/// One problem: X [m, ldx4*4] with zero padding past k, W [n, k4*4] padded,
/// bias [n], Y [m, ldy] initial contents.
struct Problem {
    m: usize,
    n: usize,
    k: usize,
    ldx4: usize,
    ldy: usize,
    x: Vec<f32>,
    w: Vec<f32>,
    b: Vec<f32>,
    y0: Vec<f32>,
}

impl Problem {
    fn new(m: usize, k: usize, n: usize, ldx4: usize, ldy: usize, seed: u64) -> Self {
        let k4 = k.div_ceil(4);
        assert!(ldx4 >= k4 && ldy >= n);
        let pad = |rows: usize, stride: usize, v: Vec<f32>| {
            let mut out = vec![0.0; rows * stride];
            for r in 0..rows {
                out[r * stride..r * stride + k].copy_from_slice(&v[r * k..(r + 1) * k]);
            }
            out
        };
        Problem {
            m,
            n,
            k,
            ldx4,
            ldy,
            x: pad(m, ldx4 * 4, fill(seed, m * k, 1.0)),
            w: pad(n, k4 * 4, fill(seed + 1, n * k, 1.0 / (k as f32).sqrt())),
            b: fill(seed + 2, n, 0.1),
            y0: fill(seed + 3, m * ldy, 1.0),
        }
    }

    /// Rows used for the reference check (all when small).
    fn check_rows(&self) -> Vec<usize> {
        if self.m <= 64 {
            return (0..self.m).collect();
        }
        let mut r: Vec<usize> = (0..16).chain((16..self.m).step_by(37)).collect();
        r.push(self.m - 1);
        r.dedup();
        r
    }

    fn reference(&self, row: usize, col: usize, epilogue: u32) -> f64 {
        let k4 = self.k.div_ceil(4);
        let mut s = self.b[col] as f64;
        for i in 0..self.k {
            s += self.x[row * self.ldx4 * 4 + i] as f64 * self.w[col * k4 * 4 + i] as f64;
        }
        let mish = |s: f64| s * s.exp().ln_1p().tanh();
        let silu = |s: f64| s / (1.0 + (-s).exp());
        match epilogue {
            1 => 0.5 * s * (1.0 + libm::erf(s / std::f64::consts::SQRT_2)),
            2 => self.y0[row * self.ldy + col] as f64 + s,
            3 => mish(s),
            4 => silu(s),
            5 => {
                let c = (2.0 / std::f64::consts::PI).sqrt();
                0.5 * s * (1.0 + (c * (s + 0.044715 * s * s * s)).tanh())
            }
            6 => s.max(0.0),
            7 => {
                if s > 0.0 {
                    s
                } else {
                    0.01 * s
                }
            }
            8 => silu(mish(s)),
            9 => s.tanh(),
            _ => s,
        }
    }

    /// Max abs error and max abs error relative to max |reference|.
    fn error(&self, y: &[f32], epilogue: u32) -> (f64, f64) {
        let (mut err, mut mag) = (0.0f64, 0.0f64);
        for row in self.check_rows() {
            for col in 0..self.n {
                let r = self.reference(row, col, epilogue);
                let v = y[row * self.ldy + col] as f64;
                err = if v.is_finite() {
                    err.max((v - r).abs())
                } else {
                    f64::INFINITY
                };
                mag = mag.max(r.abs());
            }
        }
        (err, err / mag.max(1e-30))
    }

    fn flops(&self) -> f64 {
        2.0 * self.m as f64 * self.n as f64 * self.k as f64
    }
}

struct Bound {
    bind_group: wgpu::BindGroup,
    y: wgpu::Buffer,
    readback: wgpu::Buffer,
    params: wgpu::Buffer,
}

fn storage(gpu: &Gpu, data: &[f32]) -> wgpu::Buffer {
    let buf = gpu.device.create_buffer(&wgpu::BufferDescriptor {
        label: None,
        size: (data.len() as u64 * 4).max(16).next_multiple_of(16),
        usage: wgpu::BufferUsages::STORAGE
            | wgpu::BufferUsages::COPY_DST
            | wgpu::BufferUsages::COPY_SRC,
        mapped_at_creation: false,
    });
    gpu.queue.write_buffer(&buf, 0, bytemuck::cast_slice(data));
    buf
}

fn bind(gpu: &Gpu, layout: &wgpu::BindGroupLayout, p: &Problem, family: LinearFamily) -> Bound {
    let params = gpu.device.create_buffer(&wgpu::BufferDescriptor {
        label: Some("params"),
        size: 256,
        usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
        mapped_at_creation: false,
    });
    let (x, w, b, y) = (
        storage(gpu, &p.x),
        storage(gpu, &gemm::pack_weights(family, &p.w, p.n, p.k.div_ceil(4))),
        storage(gpu, &p.b),
        storage(gpu, &p.y0),
    );
    let readback = gpu.device.create_buffer(&wgpu::BufferDescriptor {
        label: Some("readback"),
        size: y.size(),
        usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
        mapped_at_creation: false,
    });
    fn entry(
        binding: u32,
        buffer: &wgpu::Buffer,
        size: Option<std::num::NonZeroU64>,
    ) -> wgpu::BindGroupEntry<'_> {
        wgpu::BindGroupEntry {
            binding,
            resource: wgpu::BindingResource::Buffer(wgpu::BufferBinding {
                buffer,
                offset: 0,
                size,
            }),
        }
    }
    let bind_group = gpu.device.create_bind_group(&wgpu::BindGroupDescriptor {
        label: None,
        layout,
        entries: &[
            entry(0, &params, std::num::NonZeroU64::new(256)),
            entry(1, &x, None),
            entry(2, &w, None),
            entry(3, &b, None),
            entry(4, &y, None),
        ],
    });
    Bound {
        bind_group,
        y,
        readback,
        params,
    }
}

/// Runs `reps` dispatches in one pass and one submit; returns the seconds
/// from submit to completion.
fn run(
    gpu: &Gpu,
    pipeline: &wgpu::ComputePipeline,
    bound: &Bound,
    invocations: u64,
    reps: usize,
) -> f64 {
    let mut enc = gpu.device.create_command_encoder(&Default::default());
    {
        let mut pass = enc.begin_compute_pass(&Default::default());
        pass.set_pipeline(pipeline);
        pass.set_bind_group(0, &bound.bind_group, &[0]);
        let (gx, gy) = grid(invocations, gpu.limits.max_compute_workgroups_per_dimension);
        for _ in 0..reps {
            pass.dispatch_workgroups(gx, gy, 1);
        }
    }
    let cmd = enc.finish();
    let t = Instant::now();
    gpu.queue.submit(Some(cmd));
    gpu.device
        .poll(wgpu::PollType::wait_indefinitely())
        .expect("poll");
    t.elapsed().as_secs_f64()
}

fn read(gpu: &Gpu, bound: &Bound) -> Vec<f32> {
    let mut enc = gpu.device.create_command_encoder(&Default::default());
    enc.copy_buffer_to_buffer(&bound.y, 0, &bound.readback, 0, bound.y.size());
    gpu.queue.submit(Some(enc.finish()));
    let slice = bound.readback.slice(..);
    slice.map_async(wgpu::MapMode::Read, |r| r.expect("map"));
    gpu.device
        .poll(wgpu::PollType::wait_indefinitely())
        .expect("poll");
    let out = bytemuck::pod_collect_to_vec::<u8, f32>(&slice.get_mapped_range().expect("mapped"));
    bound.readback.unmap();
    out
}

/// One dispatch of `plan` on `p` with `epilogue`; returns Y and the bindings.
fn once(
    gpu: &Gpu,
    pipe: &Pipe,
    plan: &LinearPlan,
    p: &Problem,
    epilogue: u32,
) -> (Vec<f32>, Bound) {
    let bound = bind(gpu, &pipe.layout, p, plan.family);
    let params = plan.params(p.m, p.n, p.k, p.ldx4, p.ldy, epilogue);
    gpu.queue
        .write_buffer(&bound.params, 0, bytemuck::cast_slice(&params));
    run(gpu, &pipe.pipeline, &bound, plan.invocations(p.m, p.n), 1);
    (read(gpu, &bound), bound)
}

struct Pipe {
    pipeline: wgpu::ComputePipeline,
    layout: wgpu::BindGroupLayout,
}

fn env_f64(name: &str, default: f64) -> f64 {
    std::env::var(name)
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(default)
}

fn main() {
    // The engine's device: GEMM_ADAPTER picks one as SCOREFLOW_ADAPTER does.
    let gpu = Gpu::with_adapter(std::env::var("GEMM_ADAPTER").ok().as_deref()).expect("adapter");
    let gpu = &*gpu;
    let caps = GemmCaps::of(gpu);
    println!(
        "{{\"adapter\":{:?},\"family\":\"{:?}\",\"threads\":{}}}",
        format!("{} (subgroups {:?})", gpu.adapter, gpu.subgroups),
        caps.family(),
        caps.threads
    );
    let planned_family = caps.family();
    let wanted = std::env::var("GEMM_PLANS").unwrap_or_default();
    // Families this device can run at all (Tiled runs anywhere, if slowly).
    let mut families = vec![LinearFamily::Portable, LinearFamily::Tiled];
    if caps.subgroups == Some((8, 8)) {
        families.push(LinearFamily::Sg8);
    }
    families.retain(|&f| f != LinearFamily::Tiled || caps.max_workgroup_bytes >= 8192);
    let layout = gpu.layout(Kernel::Linear).clone();
    let mut pipes: Vec<(LinearFamily, u32, wgpu::ComputePipeline)> = Vec::new();
    for &f in &families {
        let t = Instant::now();
        let set = f.pipelines(&gpu.device, &layout);
        gpu.device
            .poll(wgpu::PollType::wait_indefinitely())
            .expect("poll");
        println!(
            "{{\"build\":\"{}\",\"pipelines\":{},\"ms\":{:.1}}}",
            f.file().0,
            set.len(),
            t.elapsed().as_secs_f64() * 1e3
        );
        pipes.extend(set.into_iter().map(|(key, p)| (f, key, p)));
    }
    if families.contains(&LinearFamily::Sg8) {
        // The single all-heights pipeline, for comparison of build time.
        let t = Instant::now();
        let _all = LinearFamily::Sg8.build(&gpu.device, &layout);
        gpu.device
            .poll(wgpu::PollType::wait_indefinitely())
            .expect("poll");
        println!(
            "{{\"build\":\"linear_sg8.wgsl, ROWS=0\",\"pipelines\":1,\"ms\":{:.1}}}",
            t.elapsed().as_secs_f64() * 1e3
        );
    }
    // The pipeline a plan's dispatch needs, as the engine's recorder looks it up.
    let pipe = |plan: &LinearPlan| -> Pipe {
        let key = gemm::pipeline_key(&plan.params(1, 1, 1, 1, 4, 0));
        let p = pipes
            .iter()
            .find(|p| p.0 == plan.family && p.1 == key)
            .expect("pipeline for plan");
        Pipe {
            pipeline: p.2.clone(),
            layout: layout.clone(),
        }
    };
    // Every tile shape of every runnable family.
    let mut all: Vec<LinearPlan> = vec![LinearPlan {
        family: LinearFamily::Portable,
        rows: 4,
        wg_tiles: 0,
    }];
    if families.contains(&LinearFamily::Sg8) {
        for rows in gemm::SG8_ROWS {
            all.push(LinearPlan {
                family: LinearFamily::Sg8,
                rows,
                wg_tiles: 8,
            });
        }
    }
    if families.contains(&LinearFamily::Tiled) {
        for rows in [64, 16, 4] {
            all.push(LinearPlan {
                family: LinearFamily::Tiled,
                rows,
                wg_tiles: 0,
            });
        }
    }
    // The first dispatch of each tile shape: llvmpipe compiles a pipeline's
    // machine code there, not at creation, so with an empty Mesa cache
    // (MESA_SHADER_CACHE_DIR=$(mktemp -d)) this is what a cold first run
    // pays per tile; with a warm one, the cache load.
    for plan in &all {
        let p = Problem::new(plan.rows as usize + 1, 36, 40, 9, 40, 7);
        let t = Instant::now();
        once(gpu, &pipe(plan), plan, &p, 1);
        println!(
            "{{\"first_dispatch\":\"{}\",\"ms\":{:.1}}}",
            plan.name(),
            t.elapsed().as_secs_f64() * 1e3
        );
    }
    // The plans to time at a shape: the planner's, portable, and the asked-for.
    let plans_at = |m: usize, k: usize, n: usize| -> Vec<LinearPlan> {
        let planned = gemm::plan_linear(gpu, m, n, k);
        let mut v = vec![planned];
        let extra: Vec<LinearPlan> = match wanted.as_str() {
            "" => vec![all[0]],
            "all" => all.clone(),
            list => list
                .split(',')
                .filter_map(|name| {
                    let name = name.trim();
                    if let Some(rest) = name.strip_prefix("sg8_r") {
                        let (r, w) = rest.split_once("_w").unwrap_or((rest, "8"));
                        Some(LinearPlan {
                            family: LinearFamily::Sg8,
                            rows: r.parse().ok()?,
                            wg_tiles: w.parse().ok()?,
                        })
                    } else {
                        all.iter().copied().find(|p| p.name() == name)
                    }
                })
                .filter(|p| families.contains(&p.family))
                .collect(),
        };
        for p in extra {
            if !v.contains(&p) {
                v.push(p);
            }
        }
        v
    };
    let seconds = env_f64("GEMM_SECONDS", 0.25);
    let runs = env_f64("GEMM_RUNS", 3.0) as usize;
    let checks = std::env::var("GEMM_CHECKS").map_or(true, |v| v != "0");

    let mut failures = 0usize;
    // Edge shapes (odd M, N, K; X and Y strides wider than needed, then the
    // engine's padded layout, where n and ldy multiples of 4 take the vec4
    // store) and every epilogue, for every tile shape and the planner's.
    let edge = [
        (1usize, 3usize, 1usize),
        (37, 45, 77),
        (70, 130, 65),
        (33, 64, 100),
    ];
    for &(m, k, n) in edge.iter().filter(|_| checks) {
        let planned = gemm::plan_linear(gpu, m, n, k);
        let mut plans = all.clone();
        for p in [
            planned,
            LinearPlan {
                wg_tiles: 1,
                ..planned
            },
        ] {
            if families.contains(&p.family) && !plans.contains(&p) {
                plans.push(p);
            }
        }
        for plan in &plans {
            for (ldx4, ldy) in [
                (k.div_ceil(4) + 1, n + 3),
                (k.div_ceil(4), n.next_multiple_of(4)),
            ] {
                let p = Problem::new(m, k, n, ldx4, ldy, 7);
                for epilogue in 0..10 {
                    let (y, _) = once(gpu, &pipe(plan), plan, &p, epilogue);
                    let (err, rel) = p.error(&y, epilogue);
                    // Padding columns of Y must keep their contents.
                    let kept = (0..m).all(|r| {
                        (n..p.ldy)
                            .all(|c| y[r * p.ldy + c].to_bits() == p.y0[r * p.ldy + c].to_bits())
                    });
                    let ok = rel < 2e-6 && kept;
                    failures += usize::from(!ok);
                    println!(
                        "{{\"check\":\"edge\",\"variant\":\"{}\",\"M\":{m},\"N\":{n},\"K\":{k},\"ldy\":{ldy},\"epilogue\":{epilogue},\"max_abs_err\":{err:.3e},\"rel_err\":{rel:.3e},\"padding_kept\":{kept},\"ok\":{ok}}}",
                        plan.name(),
                    );
                }
            }
        }
    }

    // A row's result must not depend on M nor on the tile shape the planner
    // picks: compare rows 0..11 across M and every tile shape of the
    // adapter's family (and, on this adapter, the other fma-chain family).
    let sizes = [11usize, 64, 704];
    for &(k, n) in [(360usize, 1080usize), (1440, 360)]
        .iter()
        .filter(|_| checks)
    {
        let big = Problem::new(
            *sizes.last().unwrap(),
            k,
            n,
            k.div_ceil(4),
            n.next_multiple_of(4),
            3,
        );
        let chain = |f: LinearFamily| f != LinearFamily::Portable;
        let mut first: Option<Vec<f32>> = None;
        let mut equal = true;
        let mut tried = Vec::new();
        let mut shapes: Vec<(LinearPlan, usize)> = Vec::new();
        for &m in &sizes {
            shapes.push((gemm::plan_linear(gpu, m, n, k), m));
            for plan in all
                .iter()
                .filter(|p| chain(p.family) == chain(planned_family))
            {
                shapes.push((*plan, m));
            }
        }
        for (plan, m) in shapes {
            let mut p = Problem::new(m, k, n, k.div_ceil(4), n.next_multiple_of(4), 3);
            let len = p.x.len();
            p.x.copy_from_slice(&big.x[..len]);
            let (y, _) = once(gpu, &pipe(&plan), &plan, &p, 0);
            let rows = y[..11 * p.ldy].to_vec();
            tried.push(format!("{}@{m}", plan.name()));
            match &first {
                None => first = Some(rows),
                Some(r0) => {
                    equal &= r0
                        .iter()
                        .zip(&rows)
                        .all(|(a, b)| a.to_bits() == b.to_bits())
                }
            }
        }
        failures += usize::from(!equal);
        println!(
            "{{\"check\":\"bitwise_rows\",\"N\":{n},\"K\":{k},\"runs\":{:?},\"equal\":{equal}}}",
            tried.join(" ")
        );
    }

    let shapes: Vec<(usize, usize, usize)> = match std::env::var("GEMM_SHAPES") {
        Ok(s) if !s.is_empty() => s
            .split(',')
            .map(|t| {
                let v: Vec<usize> = t
                    .split(':')
                    .map(|x| x.trim().parse().expect("GEMM_SHAPES: M:K:N"))
                    .collect();
                (v[0], v[1], v[2])
            })
            .collect(),
        _ => {
            // qkv, proj, fc1, fc2 of the kitchen model (d = 360) at batch 1,
            // 64 and 128 of 11 tokens.
            let mut s = Vec::new();
            for m in [11, 704, 1408] {
                for (k, n) in [(360, 1080), (360, 360), (360, 1440), (1440, 360)] {
                    s.push((m, k, n));
                }
            }
            s
        }
    };
    for &(m, k, n) in &shapes {
        let planned = gemm::plan_linear(gpu, m, n, k);
        for plan in plans_at(m, k, n) {
            let pp = pipe(&plan);
            let p = Problem::new(m, k, n, k.div_ceil(4), n.next_multiple_of(4), 1);
            let (y, bound) = once(gpu, &pp, &plan, &p, 0);
            let (err, rel) = p.error(&y, 0);
            let inv = plan.invocations(m, n);
            let t1 = run(gpu, &pp.pipeline, &bound, inv, 1);
            let reps = ((seconds / t1) as usize).clamp(1, 500);
            let mut best = f64::INFINITY;
            let cpu0 = scoreflow::bench::process_cpu_seconds();
            for _ in 0..runs.max(1) {
                best = best.min(run(gpu, &pp.pipeline, &bound, inv, reps) / reps as f64);
            }
            // CPU seconds per dispatch (all threads): on a shared machine the
            // wall clock also counts other jobs, this does not.
            let cpu = match (cpu0, scoreflow::bench::process_cpu_seconds()) {
                (Some(a), Some(b)) if b > a => (b - a) / (reps * runs.max(1)) as f64,
                _ => 0.0,
            };
            println!(
                "{{\"variant\":\"{}\",\"M\":{m},\"N\":{n},\"K\":{k},\"gflops\":{:.2},\"gflop_per_cpu_s\":{:.2},\"us\":{:.1},\"reps\":{reps},\"max_abs_err\":{err:.3e},\"rel_err\":{rel:.3e},\"planned\":{}}}",
                plan.name(),
                p.flops() / best * 1e-9,
                if cpu > 0.0 { p.flops() / cpu * 1e-9 } else { 0.0 },
                best * 1e6,
                plan == planned
            );
        }
    }

    if checks {
        println!("{{\"checks_failed\":{failures}}}");
        if failures > 0 {
            std::process::exit(1);
        }
    }
}
