// @needs linear_epilogue.wgsl (prepended by gpu/gemm.rs)
// Linear layer Y = epilogue(X W^T + b) for CPU adapters (lavapipe) whose
// subgroups have exactly 8 lanes; W packed by gemm::pack_weights: per
// 32-column tile, the 32 rows' vec4 at k side by side (vec4 index
// (tile K4 + k) 32 + column), K padded to K4*4 with zeros. Same bindings as linear.wgsl; Params adds wg_tiles
// and rows. The tile_rR functions are one template unrolled for each R:
// change them together.
//
// Why: on llvmpipe a storage load whose address differs per lane is a loop
// over the 8 lanes, while subgroupBroadcast with a constant lane is nearly
// free. So each lane loads one X row (4 k values) per 8 rows of the tile and
// its own 4 W rows, and the X vectors are broadcast to all lanes: each
// per-lane W load feeds R x 4 FMAs (docs/lavapipe-gemm.md). A subgroup
// computes R rows x 32 columns, lane l columns 4l..4l+3; R (12, 24 or 32)
// is picked per dispatch by src/gpu/gemm.rs. The planner only uses this
// file when the adapter's subgroup size is fixed at 8 (min == max == 8).
//
// Summation order: every output is one fma chain over k = 0, 1, ...,
// 4*k4-1 starting from 0, then + bias, then the epilogue: the same for every
// R, every M and linear_tiled.wgsl, so a row's result does not depend on the
// batch size or on the tile the planner chose.


// a[j] += x . w_j for the lane's 4 columns j, as 4 sequential fmas per
// column in k order. wt is the transpose of the 4 W vectors, wt[c] = k
// component c of each column (free in llvmpipe's SoA registers).
fn step(a: vec4<f32>, x: vec4<f32>, wt: mat4x4<f32>) -> vec4<f32> {
    var r = fma(vec4<f32>(x.x), wt[0], a);
    r = fma(vec4<f32>(x.y), wt[1], r);
    r = fma(vec4<f32>(x.z), wt[2], r);
    return fma(vec4<f32>(x.w), wt[3], r);
}

// @tile 12
// Rows m0..m0+11, the lane's columns n0..n0+3.
fn tile_r12(m0: u32, n0: u32, lane: u32) {
    // Rows and columns past the edge re-read the last valid one; their
    // results are dropped in store_row(), so loads stay in the buffers.
    let last_m = p.m - 1u;
    let last_n = p.n - 1u;
    let xr0 = min(m0 + lane, last_m) * p.ldx4;
    let xr1 = min(m0 + 8u + lane, last_m) * p.ldx4;
    // The lane's 4 columns at k sit at wp + 32 k (the packed layout).
    let wp = (n0 >> 5u) * p.k4 * 32u + (n0 & 31u);
    var a0 = vec4<f32>(0.0);
    var a1 = vec4<f32>(0.0);
    var a2 = vec4<f32>(0.0);
    var a3 = vec4<f32>(0.0);
    var a4 = vec4<f32>(0.0);
    var a5 = vec4<f32>(0.0);
    var a6 = vec4<f32>(0.0);
    var a7 = vec4<f32>(0.0);
    var a8 = vec4<f32>(0.0);
    var a9 = vec4<f32>(0.0);
    var a10 = vec4<f32>(0.0);
    var a11 = vec4<f32>(0.0);
    for (var k = 0u; k < p.k4; k++) {
        let x0 = x[xr0 + k];
        let x1 = x[xr1 + k];
        let wk = wp + 32u * k;
        let wt = transpose(mat4x4<f32>(w[wk], w[wk + 1u], w[wk + 2u], w[wk + 3u]));
        a0 = step(a0, subgroupBroadcast(x0, 0u), wt);
        a1 = step(a1, subgroupBroadcast(x0, 1u), wt);
        a2 = step(a2, subgroupBroadcast(x0, 2u), wt);
        a3 = step(a3, subgroupBroadcast(x0, 3u), wt);
        a4 = step(a4, subgroupBroadcast(x0, 4u), wt);
        a5 = step(a5, subgroupBroadcast(x0, 5u), wt);
        a6 = step(a6, subgroupBroadcast(x0, 6u), wt);
        a7 = step(a7, subgroupBroadcast(x0, 7u), wt);
        a8 = step(a8, subgroupBroadcast(x1, 0u), wt);
        a9 = step(a9, subgroupBroadcast(x1, 1u), wt);
        a10 = step(a10, subgroupBroadcast(x1, 2u), wt);
        a11 = step(a11, subgroupBroadcast(x1, 3u), wt);
    }
    let b = bias4(n0);
    store_row(m0, n0, a0 + b);
    store_row(m0 + 1u, n0, a1 + b);
    store_row(m0 + 2u, n0, a2 + b);
    store_row(m0 + 3u, n0, a3 + b);
    store_row(m0 + 4u, n0, a4 + b);
    store_row(m0 + 5u, n0, a5 + b);
    store_row(m0 + 6u, n0, a6 + b);
    store_row(m0 + 7u, n0, a7 + b);
    store_row(m0 + 8u, n0, a8 + b);
    store_row(m0 + 9u, n0, a9 + b);
    store_row(m0 + 10u, n0, a10 + b);
    store_row(m0 + 11u, n0, a11 + b);
}
// @end

// @tile 24
// Rows m0..m0+23, the lane's columns n0..n0+3.
fn tile_r24(m0: u32, n0: u32, lane: u32) {
    // Rows and columns past the edge re-read the last valid one; their
    // results are dropped in store_row(), so loads stay in the buffers.
    let last_m = p.m - 1u;
    let last_n = p.n - 1u;
    let xr0 = min(m0 + lane, last_m) * p.ldx4;
    let xr1 = min(m0 + 8u + lane, last_m) * p.ldx4;
    let xr2 = min(m0 + 16u + lane, last_m) * p.ldx4;
    // The lane's 4 columns at k sit at wp + 32 k (the packed layout).
    let wp = (n0 >> 5u) * p.k4 * 32u + (n0 & 31u);
    var a0 = vec4<f32>(0.0);
    var a1 = vec4<f32>(0.0);
    var a2 = vec4<f32>(0.0);
    var a3 = vec4<f32>(0.0);
    var a4 = vec4<f32>(0.0);
    var a5 = vec4<f32>(0.0);
    var a6 = vec4<f32>(0.0);
    var a7 = vec4<f32>(0.0);
    var a8 = vec4<f32>(0.0);
    var a9 = vec4<f32>(0.0);
    var a10 = vec4<f32>(0.0);
    var a11 = vec4<f32>(0.0);
    var a12 = vec4<f32>(0.0);
    var a13 = vec4<f32>(0.0);
    var a14 = vec4<f32>(0.0);
    var a15 = vec4<f32>(0.0);
    var a16 = vec4<f32>(0.0);
    var a17 = vec4<f32>(0.0);
    var a18 = vec4<f32>(0.0);
    var a19 = vec4<f32>(0.0);
    var a20 = vec4<f32>(0.0);
    var a21 = vec4<f32>(0.0);
    var a22 = vec4<f32>(0.0);
    var a23 = vec4<f32>(0.0);
    for (var k = 0u; k < p.k4; k++) {
        let x0 = x[xr0 + k];
        let x1 = x[xr1 + k];
        let x2 = x[xr2 + k];
        let wk = wp + 32u * k;
        let wt = transpose(mat4x4<f32>(w[wk], w[wk + 1u], w[wk + 2u], w[wk + 3u]));
        a0 = step(a0, subgroupBroadcast(x0, 0u), wt);
        a1 = step(a1, subgroupBroadcast(x0, 1u), wt);
        a2 = step(a2, subgroupBroadcast(x0, 2u), wt);
        a3 = step(a3, subgroupBroadcast(x0, 3u), wt);
        a4 = step(a4, subgroupBroadcast(x0, 4u), wt);
        a5 = step(a5, subgroupBroadcast(x0, 5u), wt);
        a6 = step(a6, subgroupBroadcast(x0, 6u), wt);
        a7 = step(a7, subgroupBroadcast(x0, 7u), wt);
        a8 = step(a8, subgroupBroadcast(x1, 0u), wt);
        a9 = step(a9, subgroupBroadcast(x1, 1u), wt);
        a10 = step(a10, subgroupBroadcast(x1, 2u), wt);
        a11 = step(a11, subgroupBroadcast(x1, 3u), wt);
        a12 = step(a12, subgroupBroadcast(x1, 4u), wt);
        a13 = step(a13, subgroupBroadcast(x1, 5u), wt);
        a14 = step(a14, subgroupBroadcast(x1, 6u), wt);
        a15 = step(a15, subgroupBroadcast(x1, 7u), wt);
        a16 = step(a16, subgroupBroadcast(x2, 0u), wt);
        a17 = step(a17, subgroupBroadcast(x2, 1u), wt);
        a18 = step(a18, subgroupBroadcast(x2, 2u), wt);
        a19 = step(a19, subgroupBroadcast(x2, 3u), wt);
        a20 = step(a20, subgroupBroadcast(x2, 4u), wt);
        a21 = step(a21, subgroupBroadcast(x2, 5u), wt);
        a22 = step(a22, subgroupBroadcast(x2, 6u), wt);
        a23 = step(a23, subgroupBroadcast(x2, 7u), wt);
    }
    let b = bias4(n0);
    store_row(m0, n0, a0 + b);
    store_row(m0 + 1u, n0, a1 + b);
    store_row(m0 + 2u, n0, a2 + b);
    store_row(m0 + 3u, n0, a3 + b);
    store_row(m0 + 4u, n0, a4 + b);
    store_row(m0 + 5u, n0, a5 + b);
    store_row(m0 + 6u, n0, a6 + b);
    store_row(m0 + 7u, n0, a7 + b);
    store_row(m0 + 8u, n0, a8 + b);
    store_row(m0 + 9u, n0, a9 + b);
    store_row(m0 + 10u, n0, a10 + b);
    store_row(m0 + 11u, n0, a11 + b);
    store_row(m0 + 12u, n0, a12 + b);
    store_row(m0 + 13u, n0, a13 + b);
    store_row(m0 + 14u, n0, a14 + b);
    store_row(m0 + 15u, n0, a15 + b);
    store_row(m0 + 16u, n0, a16 + b);
    store_row(m0 + 17u, n0, a17 + b);
    store_row(m0 + 18u, n0, a18 + b);
    store_row(m0 + 19u, n0, a19 + b);
    store_row(m0 + 20u, n0, a20 + b);
    store_row(m0 + 21u, n0, a21 + b);
    store_row(m0 + 22u, n0, a22 + b);
    store_row(m0 + 23u, n0, a23 + b);
}
// @end

// @tile 32
// Rows m0..m0+31, the lane's columns n0..n0+3.
fn tile_r32(m0: u32, n0: u32, lane: u32) {
    // Rows and columns past the edge re-read the last valid one; their
    // results are dropped in store_row(), so loads stay in the buffers.
    let last_m = p.m - 1u;
    let last_n = p.n - 1u;
    let xr0 = min(m0 + lane, last_m) * p.ldx4;
    let xr1 = min(m0 + 8u + lane, last_m) * p.ldx4;
    let xr2 = min(m0 + 16u + lane, last_m) * p.ldx4;
    let xr3 = min(m0 + 24u + lane, last_m) * p.ldx4;
    // The lane's 4 columns at k sit at wp + 32 k (the packed layout).
    let wp = (n0 >> 5u) * p.k4 * 32u + (n0 & 31u);
    var a0 = vec4<f32>(0.0);
    var a1 = vec4<f32>(0.0);
    var a2 = vec4<f32>(0.0);
    var a3 = vec4<f32>(0.0);
    var a4 = vec4<f32>(0.0);
    var a5 = vec4<f32>(0.0);
    var a6 = vec4<f32>(0.0);
    var a7 = vec4<f32>(0.0);
    var a8 = vec4<f32>(0.0);
    var a9 = vec4<f32>(0.0);
    var a10 = vec4<f32>(0.0);
    var a11 = vec4<f32>(0.0);
    var a12 = vec4<f32>(0.0);
    var a13 = vec4<f32>(0.0);
    var a14 = vec4<f32>(0.0);
    var a15 = vec4<f32>(0.0);
    var a16 = vec4<f32>(0.0);
    var a17 = vec4<f32>(0.0);
    var a18 = vec4<f32>(0.0);
    var a19 = vec4<f32>(0.0);
    var a20 = vec4<f32>(0.0);
    var a21 = vec4<f32>(0.0);
    var a22 = vec4<f32>(0.0);
    var a23 = vec4<f32>(0.0);
    var a24 = vec4<f32>(0.0);
    var a25 = vec4<f32>(0.0);
    var a26 = vec4<f32>(0.0);
    var a27 = vec4<f32>(0.0);
    var a28 = vec4<f32>(0.0);
    var a29 = vec4<f32>(0.0);
    var a30 = vec4<f32>(0.0);
    var a31 = vec4<f32>(0.0);
    for (var k = 0u; k < p.k4; k++) {
        let x0 = x[xr0 + k];
        let x1 = x[xr1 + k];
        let x2 = x[xr2 + k];
        let x3 = x[xr3 + k];
        let wk = wp + 32u * k;
        let wt = transpose(mat4x4<f32>(w[wk], w[wk + 1u], w[wk + 2u], w[wk + 3u]));
        a0 = step(a0, subgroupBroadcast(x0, 0u), wt);
        a1 = step(a1, subgroupBroadcast(x0, 1u), wt);
        a2 = step(a2, subgroupBroadcast(x0, 2u), wt);
        a3 = step(a3, subgroupBroadcast(x0, 3u), wt);
        a4 = step(a4, subgroupBroadcast(x0, 4u), wt);
        a5 = step(a5, subgroupBroadcast(x0, 5u), wt);
        a6 = step(a6, subgroupBroadcast(x0, 6u), wt);
        a7 = step(a7, subgroupBroadcast(x0, 7u), wt);
        a8 = step(a8, subgroupBroadcast(x1, 0u), wt);
        a9 = step(a9, subgroupBroadcast(x1, 1u), wt);
        a10 = step(a10, subgroupBroadcast(x1, 2u), wt);
        a11 = step(a11, subgroupBroadcast(x1, 3u), wt);
        a12 = step(a12, subgroupBroadcast(x1, 4u), wt);
        a13 = step(a13, subgroupBroadcast(x1, 5u), wt);
        a14 = step(a14, subgroupBroadcast(x1, 6u), wt);
        a15 = step(a15, subgroupBroadcast(x1, 7u), wt);
        a16 = step(a16, subgroupBroadcast(x2, 0u), wt);
        a17 = step(a17, subgroupBroadcast(x2, 1u), wt);
        a18 = step(a18, subgroupBroadcast(x2, 2u), wt);
        a19 = step(a19, subgroupBroadcast(x2, 3u), wt);
        a20 = step(a20, subgroupBroadcast(x2, 4u), wt);
        a21 = step(a21, subgroupBroadcast(x2, 5u), wt);
        a22 = step(a22, subgroupBroadcast(x2, 6u), wt);
        a23 = step(a23, subgroupBroadcast(x2, 7u), wt);
        a24 = step(a24, subgroupBroadcast(x3, 0u), wt);
        a25 = step(a25, subgroupBroadcast(x3, 1u), wt);
        a26 = step(a26, subgroupBroadcast(x3, 2u), wt);
        a27 = step(a27, subgroupBroadcast(x3, 3u), wt);
        a28 = step(a28, subgroupBroadcast(x3, 4u), wt);
        a29 = step(a29, subgroupBroadcast(x3, 5u), wt);
        a30 = step(a30, subgroupBroadcast(x3, 6u), wt);
        a31 = step(a31, subgroupBroadcast(x3, 7u), wt);
    }
    let b = bias4(n0);
    store_row(m0, n0, a0 + b);
    store_row(m0 + 1u, n0, a1 + b);
    store_row(m0 + 2u, n0, a2 + b);
    store_row(m0 + 3u, n0, a3 + b);
    store_row(m0 + 4u, n0, a4 + b);
    store_row(m0 + 5u, n0, a5 + b);
    store_row(m0 + 6u, n0, a6 + b);
    store_row(m0 + 7u, n0, a7 + b);
    store_row(m0 + 8u, n0, a8 + b);
    store_row(m0 + 9u, n0, a9 + b);
    store_row(m0 + 10u, n0, a10 + b);
    store_row(m0 + 11u, n0, a11 + b);
    store_row(m0 + 12u, n0, a12 + b);
    store_row(m0 + 13u, n0, a13 + b);
    store_row(m0 + 14u, n0, a14 + b);
    store_row(m0 + 15u, n0, a15 + b);
    store_row(m0 + 16u, n0, a16 + b);
    store_row(m0 + 17u, n0, a17 + b);
    store_row(m0 + 18u, n0, a18 + b);
    store_row(m0 + 19u, n0, a19 + b);
    store_row(m0 + 20u, n0, a20 + b);
    store_row(m0 + 21u, n0, a21 + b);
    store_row(m0 + 22u, n0, a22 + b);
    store_row(m0 + 23u, n0, a23 + b);
    store_row(m0 + 24u, n0, a24 + b);
    store_row(m0 + 25u, n0, a25 + b);
    store_row(m0 + 26u, n0, a26 + b);
    store_row(m0 + 27u, n0, a27 + b);
    store_row(m0 + 28u, n0, a28 + b);
    store_row(m0 + 29u, n0, a29 + b);
    store_row(m0 + 30u, n0, a30 + b);
    store_row(m0 + 31u, n0, a31 + b);
}
// @end

// @tile 64
// Rows m0..m0+63, the lane's columns n0..n0+3.
fn tile_r64(m0: u32, n0: u32, lane: u32) {
    // Rows and columns past the edge re-read the last valid one; their
    // results are dropped in store_row(), so loads stay in the buffers.
    let last_m = p.m - 1u;
    let last_n = p.n - 1u;
    let xr0 = min(m0 + lane, last_m) * p.ldx4;
    let xr1 = min(m0 + 8u + lane, last_m) * p.ldx4;
    let xr2 = min(m0 + 16u + lane, last_m) * p.ldx4;
    let xr3 = min(m0 + 24u + lane, last_m) * p.ldx4;
    let xr4 = min(m0 + 32u + lane, last_m) * p.ldx4;
    let xr5 = min(m0 + 40u + lane, last_m) * p.ldx4;
    let xr6 = min(m0 + 48u + lane, last_m) * p.ldx4;
    let xr7 = min(m0 + 56u + lane, last_m) * p.ldx4;
    // The lane's 4 columns at k sit at wp + 32 k (the packed layout).
    let wp = (n0 >> 5u) * p.k4 * 32u + (n0 & 31u);
    var a0 = vec4<f32>(0.0);
    var a1 = vec4<f32>(0.0);
    var a2 = vec4<f32>(0.0);
    var a3 = vec4<f32>(0.0);
    var a4 = vec4<f32>(0.0);
    var a5 = vec4<f32>(0.0);
    var a6 = vec4<f32>(0.0);
    var a7 = vec4<f32>(0.0);
    var a8 = vec4<f32>(0.0);
    var a9 = vec4<f32>(0.0);
    var a10 = vec4<f32>(0.0);
    var a11 = vec4<f32>(0.0);
    var a12 = vec4<f32>(0.0);
    var a13 = vec4<f32>(0.0);
    var a14 = vec4<f32>(0.0);
    var a15 = vec4<f32>(0.0);
    var a16 = vec4<f32>(0.0);
    var a17 = vec4<f32>(0.0);
    var a18 = vec4<f32>(0.0);
    var a19 = vec4<f32>(0.0);
    var a20 = vec4<f32>(0.0);
    var a21 = vec4<f32>(0.0);
    var a22 = vec4<f32>(0.0);
    var a23 = vec4<f32>(0.0);
    var a24 = vec4<f32>(0.0);
    var a25 = vec4<f32>(0.0);
    var a26 = vec4<f32>(0.0);
    var a27 = vec4<f32>(0.0);
    var a28 = vec4<f32>(0.0);
    var a29 = vec4<f32>(0.0);
    var a30 = vec4<f32>(0.0);
    var a31 = vec4<f32>(0.0);
    var a32 = vec4<f32>(0.0);
    var a33 = vec4<f32>(0.0);
    var a34 = vec4<f32>(0.0);
    var a35 = vec4<f32>(0.0);
    var a36 = vec4<f32>(0.0);
    var a37 = vec4<f32>(0.0);
    var a38 = vec4<f32>(0.0);
    var a39 = vec4<f32>(0.0);
    var a40 = vec4<f32>(0.0);
    var a41 = vec4<f32>(0.0);
    var a42 = vec4<f32>(0.0);
    var a43 = vec4<f32>(0.0);
    var a44 = vec4<f32>(0.0);
    var a45 = vec4<f32>(0.0);
    var a46 = vec4<f32>(0.0);
    var a47 = vec4<f32>(0.0);
    var a48 = vec4<f32>(0.0);
    var a49 = vec4<f32>(0.0);
    var a50 = vec4<f32>(0.0);
    var a51 = vec4<f32>(0.0);
    var a52 = vec4<f32>(0.0);
    var a53 = vec4<f32>(0.0);
    var a54 = vec4<f32>(0.0);
    var a55 = vec4<f32>(0.0);
    var a56 = vec4<f32>(0.0);
    var a57 = vec4<f32>(0.0);
    var a58 = vec4<f32>(0.0);
    var a59 = vec4<f32>(0.0);
    var a60 = vec4<f32>(0.0);
    var a61 = vec4<f32>(0.0);
    var a62 = vec4<f32>(0.0);
    var a63 = vec4<f32>(0.0);
    for (var k = 0u; k < p.k4; k++) {
        let x0 = x[xr0 + k];
        let x1 = x[xr1 + k];
        let x2 = x[xr2 + k];
        let x3 = x[xr3 + k];
        let x4 = x[xr4 + k];
        let x5 = x[xr5 + k];
        let x6 = x[xr6 + k];
        let x7 = x[xr7 + k];
        let wk = wp + 32u * k;
        let wt = transpose(mat4x4<f32>(w[wk], w[wk + 1u], w[wk + 2u], w[wk + 3u]));
        a0 = step(a0, subgroupBroadcast(x0, 0u), wt);
        a1 = step(a1, subgroupBroadcast(x0, 1u), wt);
        a2 = step(a2, subgroupBroadcast(x0, 2u), wt);
        a3 = step(a3, subgroupBroadcast(x0, 3u), wt);
        a4 = step(a4, subgroupBroadcast(x0, 4u), wt);
        a5 = step(a5, subgroupBroadcast(x0, 5u), wt);
        a6 = step(a6, subgroupBroadcast(x0, 6u), wt);
        a7 = step(a7, subgroupBroadcast(x0, 7u), wt);
        a8 = step(a8, subgroupBroadcast(x1, 0u), wt);
        a9 = step(a9, subgroupBroadcast(x1, 1u), wt);
        a10 = step(a10, subgroupBroadcast(x1, 2u), wt);
        a11 = step(a11, subgroupBroadcast(x1, 3u), wt);
        a12 = step(a12, subgroupBroadcast(x1, 4u), wt);
        a13 = step(a13, subgroupBroadcast(x1, 5u), wt);
        a14 = step(a14, subgroupBroadcast(x1, 6u), wt);
        a15 = step(a15, subgroupBroadcast(x1, 7u), wt);
        a16 = step(a16, subgroupBroadcast(x2, 0u), wt);
        a17 = step(a17, subgroupBroadcast(x2, 1u), wt);
        a18 = step(a18, subgroupBroadcast(x2, 2u), wt);
        a19 = step(a19, subgroupBroadcast(x2, 3u), wt);
        a20 = step(a20, subgroupBroadcast(x2, 4u), wt);
        a21 = step(a21, subgroupBroadcast(x2, 5u), wt);
        a22 = step(a22, subgroupBroadcast(x2, 6u), wt);
        a23 = step(a23, subgroupBroadcast(x2, 7u), wt);
        a24 = step(a24, subgroupBroadcast(x3, 0u), wt);
        a25 = step(a25, subgroupBroadcast(x3, 1u), wt);
        a26 = step(a26, subgroupBroadcast(x3, 2u), wt);
        a27 = step(a27, subgroupBroadcast(x3, 3u), wt);
        a28 = step(a28, subgroupBroadcast(x3, 4u), wt);
        a29 = step(a29, subgroupBroadcast(x3, 5u), wt);
        a30 = step(a30, subgroupBroadcast(x3, 6u), wt);
        a31 = step(a31, subgroupBroadcast(x3, 7u), wt);
        a32 = step(a32, subgroupBroadcast(x4, 0u), wt);
        a33 = step(a33, subgroupBroadcast(x4, 1u), wt);
        a34 = step(a34, subgroupBroadcast(x4, 2u), wt);
        a35 = step(a35, subgroupBroadcast(x4, 3u), wt);
        a36 = step(a36, subgroupBroadcast(x4, 4u), wt);
        a37 = step(a37, subgroupBroadcast(x4, 5u), wt);
        a38 = step(a38, subgroupBroadcast(x4, 6u), wt);
        a39 = step(a39, subgroupBroadcast(x4, 7u), wt);
        a40 = step(a40, subgroupBroadcast(x5, 0u), wt);
        a41 = step(a41, subgroupBroadcast(x5, 1u), wt);
        a42 = step(a42, subgroupBroadcast(x5, 2u), wt);
        a43 = step(a43, subgroupBroadcast(x5, 3u), wt);
        a44 = step(a44, subgroupBroadcast(x5, 4u), wt);
        a45 = step(a45, subgroupBroadcast(x5, 5u), wt);
        a46 = step(a46, subgroupBroadcast(x5, 6u), wt);
        a47 = step(a47, subgroupBroadcast(x5, 7u), wt);
        a48 = step(a48, subgroupBroadcast(x6, 0u), wt);
        a49 = step(a49, subgroupBroadcast(x6, 1u), wt);
        a50 = step(a50, subgroupBroadcast(x6, 2u), wt);
        a51 = step(a51, subgroupBroadcast(x6, 3u), wt);
        a52 = step(a52, subgroupBroadcast(x6, 4u), wt);
        a53 = step(a53, subgroupBroadcast(x6, 5u), wt);
        a54 = step(a54, subgroupBroadcast(x6, 6u), wt);
        a55 = step(a55, subgroupBroadcast(x6, 7u), wt);
        a56 = step(a56, subgroupBroadcast(x7, 0u), wt);
        a57 = step(a57, subgroupBroadcast(x7, 1u), wt);
        a58 = step(a58, subgroupBroadcast(x7, 2u), wt);
        a59 = step(a59, subgroupBroadcast(x7, 3u), wt);
        a60 = step(a60, subgroupBroadcast(x7, 4u), wt);
        a61 = step(a61, subgroupBroadcast(x7, 5u), wt);
        a62 = step(a62, subgroupBroadcast(x7, 6u), wt);
        a63 = step(a63, subgroupBroadcast(x7, 7u), wt);
    }
    let b = bias4(n0);
    store_row(m0, n0, a0 + b);
    store_row(m0 + 1u, n0, a1 + b);
    store_row(m0 + 2u, n0, a2 + b);
    store_row(m0 + 3u, n0, a3 + b);
    store_row(m0 + 4u, n0, a4 + b);
    store_row(m0 + 5u, n0, a5 + b);
    store_row(m0 + 6u, n0, a6 + b);
    store_row(m0 + 7u, n0, a7 + b);
    store_row(m0 + 8u, n0, a8 + b);
    store_row(m0 + 9u, n0, a9 + b);
    store_row(m0 + 10u, n0, a10 + b);
    store_row(m0 + 11u, n0, a11 + b);
    store_row(m0 + 12u, n0, a12 + b);
    store_row(m0 + 13u, n0, a13 + b);
    store_row(m0 + 14u, n0, a14 + b);
    store_row(m0 + 15u, n0, a15 + b);
    store_row(m0 + 16u, n0, a16 + b);
    store_row(m0 + 17u, n0, a17 + b);
    store_row(m0 + 18u, n0, a18 + b);
    store_row(m0 + 19u, n0, a19 + b);
    store_row(m0 + 20u, n0, a20 + b);
    store_row(m0 + 21u, n0, a21 + b);
    store_row(m0 + 22u, n0, a22 + b);
    store_row(m0 + 23u, n0, a23 + b);
    store_row(m0 + 24u, n0, a24 + b);
    store_row(m0 + 25u, n0, a25 + b);
    store_row(m0 + 26u, n0, a26 + b);
    store_row(m0 + 27u, n0, a27 + b);
    store_row(m0 + 28u, n0, a28 + b);
    store_row(m0 + 29u, n0, a29 + b);
    store_row(m0 + 30u, n0, a30 + b);
    store_row(m0 + 31u, n0, a31 + b);
    store_row(m0 + 32u, n0, a32 + b);
    store_row(m0 + 33u, n0, a33 + b);
    store_row(m0 + 34u, n0, a34 + b);
    store_row(m0 + 35u, n0, a35 + b);
    store_row(m0 + 36u, n0, a36 + b);
    store_row(m0 + 37u, n0, a37 + b);
    store_row(m0 + 38u, n0, a38 + b);
    store_row(m0 + 39u, n0, a39 + b);
    store_row(m0 + 40u, n0, a40 + b);
    store_row(m0 + 41u, n0, a41 + b);
    store_row(m0 + 42u, n0, a42 + b);
    store_row(m0 + 43u, n0, a43 + b);
    store_row(m0 + 44u, n0, a44 + b);
    store_row(m0 + 45u, n0, a45 + b);
    store_row(m0 + 46u, n0, a46 + b);
    store_row(m0 + 47u, n0, a47 + b);
    store_row(m0 + 48u, n0, a48 + b);
    store_row(m0 + 49u, n0, a49 + b);
    store_row(m0 + 50u, n0, a50 + b);
    store_row(m0 + 51u, n0, a51 + b);
    store_row(m0 + 52u, n0, a52 + b);
    store_row(m0 + 53u, n0, a53 + b);
    store_row(m0 + 54u, n0, a54 + b);
    store_row(m0 + 55u, n0, a55 + b);
    store_row(m0 + 56u, n0, a56 + b);
    store_row(m0 + 57u, n0, a57 + b);
    store_row(m0 + 58u, n0, a58 + b);
    store_row(m0 + 59u, n0, a59 + b);
    store_row(m0 + 60u, n0, a60 + b);
    store_row(m0 + 61u, n0, a61 + b);
    store_row(m0 + 62u, n0, a62 + b);
    store_row(m0 + 63u, n0, a63 + b);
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
