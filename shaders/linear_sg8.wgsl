// @needs linear_epilogue.wgsl (prepended by gpu/gemm.rs)
// Linear layer Y = epilogue(X W^T + b) for CPU adapters (lavapipe) whose
// subgroups have exactly 8 lanes; W packed by gemm::pack_weights: per
// 32-column tile, the 32 rows' vec4 at k side by side (vec4 index
// (tile K4 + k) 32 + column), K padded to K4*4 with zeros. Same bindings
// as linear.wgsl; Params adds wg_tiles and rows.
//
// Why: on llvmpipe a storage load whose address differs per lane is a loop
// over the 8 lanes, while subgroupBroadcast with a constant lane is nearly
// free. So each lane loads one X row (4 k values) per 8 rows of the tile and
// its own 4 W rows, and the X vectors are broadcast to all lanes: each
// per-lane W load feeds R x 4 FMAs (docs/lavapipe-gemm.md). A subgroup
// computes R rows x 32 columns, lane l columns 4l..4l+3; R (12, 24, 32 or
// 64) is picked per dispatch by src/gpu/gemm.rs. The planner only uses this
// file when the adapter's subgroup size is fixed at 8 (min == max == 8).
//
// Summation order: every output is one fma chain over k = 0, 1, ...,
// 4*k4-1 starting from 0, then + bias, then the epilogue: the same for every
// R, every M and linear_tiled.wgsl, so a row's result does not depend on the
// batch size or on the tile the planner chose.

// a += x . w_j for the lane's 4 columns j, as 4 sequential fmas per column
// in k order. wt is the transpose of the 4 W vectors, wt[c] = k component c
// of each column (free in llvmpipe's SoA registers).
fn step(a: vec4<f32>, x: vec4<f32>, wt: mat4x4<f32>) -> vec4<f32> {
    var r = fma(vec4<f32>(x.x), wt[0], a);
    r = fma(vec4<f32>(x.y), wt[1], r);
    r = fma(vec4<f32>(x.z), wt[2], r);
    return fma(vec4<f32>(x.w), wt[3], r);
}

// The accumulators of 8 rows (the rows whose X vectors lanes 0..7 loaded)
// for the lane's 4 columns. Passed by value: after inlining they are
// registers, as if every row had its own variable.
struct Acc8 {
    r0: vec4<f32>,
    r1: vec4<f32>,
    r2: vec4<f32>,
    r3: vec4<f32>,
    r4: vec4<f32>,
    r5: vec4<f32>,
    r6: vec4<f32>,
    r7: vec4<f32>,
}

// One k step for 8 rows: row i's X vector is lane i's `xv`.
fn fma8(a: Acc8, xv: vec4<f32>, wt: mat4x4<f32>) -> Acc8 {
    return Acc8(
        step(a.r0, subgroupBroadcast(xv, 0u), wt),
        step(a.r1, subgroupBroadcast(xv, 1u), wt),
        step(a.r2, subgroupBroadcast(xv, 2u), wt),
        step(a.r3, subgroupBroadcast(xv, 3u), wt),
        step(a.r4, subgroupBroadcast(xv, 4u), wt),
        step(a.r5, subgroupBroadcast(xv, 5u), wt),
        step(a.r6, subgroupBroadcast(xv, 6u), wt),
        step(a.r7, subgroupBroadcast(xv, 7u), wt),
    );
}

// The same for the first 4 of the 8 rows (the 12-row tile's last rows).
fn fma4(a: Acc8, xv: vec4<f32>, wt: mat4x4<f32>) -> Acc8 {
    var r = a;
    r.r0 = step(a.r0, subgroupBroadcast(xv, 0u), wt);
    r.r1 = step(a.r1, subgroupBroadcast(xv, 1u), wt);
    r.r2 = step(a.r2, subgroupBroadcast(xv, 2u), wt);
    r.r3 = step(a.r3, subgroupBroadcast(xv, 3u), wt);
    return r;
}

// Stores the first `count` (4 or 8) of the rows m0.. (store_row drops rows
// past M and columns past N).
fn store8(m0: u32, n0: u32, a: Acc8, count: u32) {
    let b = bias4(n0);
    store_row(m0, n0, a.r0 + b);
    store_row(m0 + 1u, n0, a.r1 + b);
    store_row(m0 + 2u, n0, a.r2 + b);
    store_row(m0 + 3u, n0, a.r3 + b);
    if (count == 8u) {
        store_row(m0 + 4u, n0, a.r4 + b);
        store_row(m0 + 5u, n0, a.r5 + b);
        store_row(m0 + 6u, n0, a.r6 + b);
        store_row(m0 + 7u, n0, a.r7 + b);
    }
}

// b where take, else a (WGSL's select has no struct form). The tiles store
// their 8-row groups in a loop that picks the group's accumulators with
// this, so store8 (8 inlined copies of store_row's epilogue) is compiled
// once, not once per group: llvmpipe JITs a shader at its first dispatch,
// and with a store8 per group the 64-row tile took 197 s there, the
// 12-row one 10 s (0.9 s and 0.7 s this way, at the same speed).
fn pick8(a: Acc8, b: Acc8, take: bool) -> Acc8 {
    return Acc8(
        select(a.r0, b.r0, take),
        select(a.r1, b.r1, take),
        select(a.r2, b.r2, take),
        select(a.r3, b.r3, take),
        select(a.r4, b.r4, take),
        select(a.r5, b.r5, take),
        select(a.r6, b.r6, take),
        select(a.r7, b.r7, take),
    );
}

fn zero8() -> Acc8 {
    let z = vec4<f32>(0.0);
    return Acc8(z, z, z, z, z, z, z, z);
}

// The lane's X row offset for rows m0 + i*8 + lane: rows past the edge
// re-read the last valid one (their results are dropped in store_row), so
// loads stay in the buffer.
fn x_row(m0: u32, lane: u32) -> u32 {
    return min(m0 + lane, p.m - 1u) * p.ldx4;
}

// The transposed W vectors of the lane's 4 columns at k (the packed layout
// puts them at wp + 32 k).
fn w_at(wp: u32, k: u32) -> mat4x4<f32> {
    let wk = wp + 32u * k;
    return transpose(mat4x4<f32>(w[wk], w[wk + 1u], w[wk + 2u], w[wk + 3u]));
}

fn w_base(n0: u32) -> u32 {
    return (n0 >> 5u) * p.k4 * 32u + (n0 & 31u);
}

// @tile 12
// Rows m0..m0+11, the lane's columns n0..n0+3.
fn tile_r12(m0: u32, n0: u32, lane: u32) {
    let xr0 = x_row(m0, lane);
    let xr1 = x_row(m0 + 8u, lane);
    let wp = w_base(n0);
    var a0 = zero8();
    var a1 = zero8();
    for (var k = 0u; k < p.k4; k++) {
        let wt = w_at(wp, k);
        a0 = fma8(a0, x[xr0 + k], wt);
        a1 = fma4(a1, x[xr1 + k], wt);
    }
    let groups = min(2u, (p.m - m0 + 7u) / 8u);
    for (var g = 0u; g < groups; g++) {
        var a = a0;
        a = pick8(a, a1, g == 1u);
        store8(m0 + 8u * g, n0, a, min(8u, 12u - 8u * g));
    }
}
// @end

// @tile 24
// Rows m0..m0+23, the lane's columns n0..n0+3.
fn tile_r24(m0: u32, n0: u32, lane: u32) {
    let xr0 = x_row(m0, lane);
    let xr1 = x_row(m0 + 8u, lane);
    let xr2 = x_row(m0 + 16u, lane);
    let wp = w_base(n0);
    var a0 = zero8();
    var a1 = zero8();
    var a2 = zero8();
    for (var k = 0u; k < p.k4; k++) {
        let wt = w_at(wp, k);
        a0 = fma8(a0, x[xr0 + k], wt);
        a1 = fma8(a1, x[xr1 + k], wt);
        a2 = fma8(a2, x[xr2 + k], wt);
    }
    let groups = min(3u, (p.m - m0 + 7u) / 8u);
    for (var g = 0u; g < groups; g++) {
        var a = a0;
        a = pick8(a, a1, g == 1u);
        a = pick8(a, a2, g == 2u);
        store8(m0 + 8u * g, n0, a, min(8u, 24u - 8u * g));
    }
}
// @end

// @tile 32
// Rows m0..m0+31, the lane's columns n0..n0+3.
fn tile_r32(m0: u32, n0: u32, lane: u32) {
    let xr0 = x_row(m0, lane);
    let xr1 = x_row(m0 + 8u, lane);
    let xr2 = x_row(m0 + 16u, lane);
    let xr3 = x_row(m0 + 24u, lane);
    let wp = w_base(n0);
    var a0 = zero8();
    var a1 = zero8();
    var a2 = zero8();
    var a3 = zero8();
    for (var k = 0u; k < p.k4; k++) {
        let wt = w_at(wp, k);
        a0 = fma8(a0, x[xr0 + k], wt);
        a1 = fma8(a1, x[xr1 + k], wt);
        a2 = fma8(a2, x[xr2 + k], wt);
        a3 = fma8(a3, x[xr3 + k], wt);
    }
    let groups = min(4u, (p.m - m0 + 7u) / 8u);
    for (var g = 0u; g < groups; g++) {
        var a = a0;
        a = pick8(a, a1, g == 1u);
        a = pick8(a, a2, g == 2u);
        a = pick8(a, a3, g == 3u);
        store8(m0 + 8u * g, n0, a, min(8u, 32u - 8u * g));
    }
}
// @end

// @tile 64
// Rows m0..m0+63, the lane's columns n0..n0+3.
fn tile_r64(m0: u32, n0: u32, lane: u32) {
    let xr0 = x_row(m0, lane);
    let xr1 = x_row(m0 + 8u, lane);
    let xr2 = x_row(m0 + 16u, lane);
    let xr3 = x_row(m0 + 24u, lane);
    let xr4 = x_row(m0 + 32u, lane);
    let xr5 = x_row(m0 + 40u, lane);
    let xr6 = x_row(m0 + 48u, lane);
    let xr7 = x_row(m0 + 56u, lane);
    let wp = w_base(n0);
    var a0 = zero8();
    var a1 = zero8();
    var a2 = zero8();
    var a3 = zero8();
    var a4 = zero8();
    var a5 = zero8();
    var a6 = zero8();
    var a7 = zero8();
    for (var k = 0u; k < p.k4; k++) {
        let wt = w_at(wp, k);
        a0 = fma8(a0, x[xr0 + k], wt);
        a1 = fma8(a1, x[xr1 + k], wt);
        a2 = fma8(a2, x[xr2 + k], wt);
        a3 = fma8(a3, x[xr3 + k], wt);
        a4 = fma8(a4, x[xr4 + k], wt);
        a5 = fma8(a5, x[xr5 + k], wt);
        a6 = fma8(a6, x[xr6 + k], wt);
        a7 = fma8(a7, x[xr7 + k], wt);
    }
    let groups = min(8u, (p.m - m0 + 7u) / 8u);
    for (var g = 0u; g < groups; g++) {
        var a = a0;
        a = pick8(a, a1, g == 1u);
        a = pick8(a, a2, g == 2u);
        a = pick8(a, a3, g == 3u);
        a = pick8(a, a4, g == 4u);
        a = pick8(a, a5, g == 5u);
        a = pick8(a, a6, g == 6u);
        a = pick8(a, a7, g == 7u);
        store8(m0 + 8u * g, n0, a, min(8u, 64u - 8u * g));
    }
}
// @end

// The tile height. src/gpu/gemm.rs builds one pipeline per height: it sets
// ROWS and drops the other heights' "@tile" blocks from the source, so only
// that tile is compiled (LLVM takes ~3x longer on all of them together) and
// runs. Left at 0 with the whole file, Params.rows picks the tile at run
// time: one pipeline for all, but ~10% slower on llvmpipe, which executes
// every tile's code (masked off, on rows past the end so it skips quickly).
override ROWS: u32 = 0u;

@compute @workgroup_size(64)
fn main(
    @builtin(workgroup_id) wg: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(subgroup_id) sg: u32,
    @builtin(subgroup_invocation_id) lane: u32,
) {
    let per_wg = clamp(p.wg_tiles, 1u, 8u);
    let tile = (wg.x + wg.y * nwg.x) * per_wg + sg;
    let rows = select(p.rows, ROWS, ROWS != 0u);
    // Idle subgroups (beyond wg_tiles) get rows past the end: their masked-off
    // epilogue then skips its stores (see store_row).
    let m0 = select((tile / p.tiles_n) * rows, p.m, sg >= per_wg);
    let n0 = (tile % p.tiles_n) * 32u + lane * 4u;
    if (m0 >= p.m) {
        return;
    }
    // @tile 12
    if (ROWS == 0u || ROWS == 12u) {
        if (rows == 12u) {
            tile_r12(select(p.m, m0, rows == 12u), n0, lane);
            finish_tile(m0, 12u, n0);
        }
    }
    // @end
    // @tile 24
    if (ROWS == 0u || ROWS == 24u) {
        if (rows == 24u) {
            tile_r24(select(p.m, m0, rows == 24u), n0, lane);
            finish_tile(m0, 24u, n0);
        }
    }
    // @end
    // @tile 32
    if (ROWS == 0u || ROWS == 32u) {
        if (rows == 32u) {
            tile_r32(select(p.m, m0, rows == 32u), n0, lane);
            finish_tile(m0, 32u, n0);
        }
    }
    // @end
    // @tile 64
    if (ROWS == 0u || ROWS == 64u) {
        if (rows == 64u) {
            tile_r64(select(p.m, m0, rows == 64u), n0, lane);
            finish_tile(m0, 64u, n0);
        }
    }
    // @end
}
