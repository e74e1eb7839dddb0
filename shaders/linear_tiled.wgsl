// @needs linear_epilogue.wgsl (prepended by gpu/gemm.rs)
// Linear layer Y = epilogue(X W^T + b) for hardware GPUs: workgroup-memory
// tiles with a register block per thread. W in PyTorch layout [N, K] padded
// to K4*4 columns with zeros. Same bindings as linear.wgsl; Params adds
// rows. 64 invocations per workgroup (the engine's grid()), one 64-column
// tile per workgroup.
//
// Why: on a GPU the X and W tiles are read from global memory once per
// workgroup instead of once per thread, and each thread's block of outputs
// reuses every workgroup-memory read several times. (On llvmpipe this is
// the worst choice, see linear_sg8.wgsl.) rows = 64 for large M; rows = 16
// gives 4x the workgroups when M is smaller, and rows = 4 (one column of 4
// rows per thread, no tiles) 4x more again for the smallest (a batch-1
// policy has M = 11).
//
// Summation order: every output is one fma chain over k = 0, 1, ...,
// 4*k4-1 starting from 0, then + bias, then the epilogue: the same for all
// three tile heights, every M and linear_sg8.wgsl, so a row's result does not
// depend on the batch size or on the tile the planner chose.


// K tile: 16 k values (4 vec4s). Workgroup arrays hold the tile transposed,
// [k][row], so the inner loop reads a thread's 4 consecutive rows (or W
// columns) as one vec4 load (not 4 scalar ones). Each loader transposes a
// 4 x 4 block in registers so that it too writes whole vec4s (a write to
// one component would access the whole vector, racing with the others).
const BK: u32 = 16u;
var<workgroup> xs: array<vec4<f32>, 256>; // BK x 16 row groups, at k * 16 + row / 4
var<workgroup> ws: array<vec4<f32>, 256>; // BK x 16 column groups

// One vec4 (4 k values) of a row of X or W, the row index already clamped
// to a valid row; vec4s past the end of K read as zero.
fn ld_x(row: u32, kq: u32) -> vec4<f32> {
    return select(vec4<f32>(0.0), x[row * p.ldx4 + min(kq, p.k4 - 1u)], kq < p.k4);
}

fn ld_w(row: u32, kq: u32) -> vec4<f32> {
    return select(vec4<f32>(0.0), w[row * p.k4 + min(kq, p.k4 - 1u)], kq < p.k4);
}

// The 4 x 4 block of rows (or columns) 4g..4g+3 by k = 4q..4q+3 of the tile,
// from 4 rows' vec4s along k, stored as 4 vec4s along rows.
fn block_t(v0: vec4<f32>, v1: vec4<f32>, v2: vec4<f32>, v3: vec4<f32>) -> mat4x4<f32> {
    return transpose(mat4x4<f32>(v0, v1, v2, v3));
}

// Loads tile rows 4g..4g+3 of X (from row m0, clamped at M) at vec4 kq of
// K into k values 4q..4q+3 of xs.
fn put_x(g: u32, q: u32, m0: u32, kq: u32) {
    let r = m0 + 4u * g;
    let last = p.m - 1u;
    let b = block_t(
        ld_x(min(r, last), kq),
        ld_x(min(r + 1u, last), kq),
        ld_x(min(r + 2u, last), kq),
        ld_x(min(r + 3u, last), kq),
    );
    for (var c = 0u; c < 4u; c++) {
        xs[(4u * q + c) * 16u + g] = b[c];
    }
}

fn put_w(g: u32, q: u32, n0: u32, kq: u32) {
    let r = n0 + 4u * g;
    let last = p.n - 1u;
    let b = block_t(
        ld_w(min(r, last), kq),
        ld_w(min(r + 1u, last), kq),
        ld_w(min(r + 2u, last), kq),
        ld_w(min(r + 3u, last), kq),
    );
    for (var c = 0u; c < 4u; c++) {
        ws[(4u * q + c) * 16u + g] = b[c];
    }
}

@compute @workgroup_size(64)
fn main(
    @builtin(workgroup_id) wg: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) t: u32,
) {
    let tile = wg.x + wg.y * nwg.x;
    let m0 = (tile / p.tiles_n) * p.rows;
    // Uniform per workgroup, so every barrier below is reached by all or none.
    if (m0 >= p.m) {
        return;
    }
    let n0 = (tile % p.tiles_n) * 64u;
    // Loader role: one 4 x 4 block each; the 4 threads of a row group read
    // its rows' 4 consecutive vec4s (64 contiguous bytes a row).
    let lg = t / 4u;
    let lq = t % 4u;
    if (p.rows == 64u) {
        // 8 x 8 outputs per thread: rows 4ty.. and 32+4ty.., columns 4tx..
        // and 32+4tx.. (ty, tx in 0..8).
        let ty = t / 8u;
        let tx = t % 8u;
        var acc: array<vec4<f32>, 16>; // row i (0..8) of the block, column half h, at 2i + h
        for (var k0 = 0u; k0 < p.k4; k0 += 4u) {
            put_x(lg, lq, m0, k0 + lq);
            put_w(lg, lq, n0, k0 + lq);
            workgroupBarrier();
            // The last tile stops at K: zero-filled steps would turn a -0
            // sum into +0, unlike linear_sg8.wgsl.
            for (var kk = 0u; kk < min(BK, 4u * (p.k4 - k0)); kk++) {
                let xa = xs[kk * 16u + ty];
                let xb = xs[kk * 16u + 8u + ty];
                let wa = ws[kk * 16u + tx];
                let wb = ws[kk * 16u + 8u + tx];
                for (var i = 0u; i < 4u; i++) {
                    acc[2u * i] = fma(vec4<f32>(xa[i]), wa, acc[2u * i]);
                    acc[2u * i + 1u] = fma(vec4<f32>(xa[i]), wb, acc[2u * i + 1u]);
                    acc[8u + 2u * i] = fma(vec4<f32>(xb[i]), wa, acc[8u + 2u * i]);
                    acc[9u + 2u * i] = fma(vec4<f32>(xb[i]), wb, acc[9u + 2u * i]);
                }
            }
            workgroupBarrier();
        }
        let ba = bias4(n0 + 4u * tx);
        let bb = bias4(n0 + 32u + 4u * tx);
        for (var i = 0u; i < 4u; i++) {
            store_row(m0 + 4u * ty + i, n0 + 4u * tx, acc[2u * i] + ba);
            store_row(m0 + 4u * ty + i, n0 + 32u + 4u * tx, acc[2u * i + 1u] + bb);
            store_row(m0 + 32u + 4u * ty + i, n0 + 4u * tx, acc[8u + 2u * i] + ba);
            store_row(m0 + 32u + 4u * ty + i, n0 + 32u + 4u * tx, acc[9u + 2u * i] + bb);
        }
        finish_tile(m0 + 4u * ty, 4u, n0 + 4u * tx);
        finish_tile(m0 + 4u * ty, 4u, n0 + 32u + 4u * tx);
        finish_tile(m0 + 32u + 4u * ty, 4u, n0 + 4u * tx);
        finish_tile(m0 + 32u + 4u * ty, 4u, n0 + 32u + 4u * tx);
    } else if (p.rows == 4u) {
        // Small M (a batch-1 policy): each thread one column of 4 rows, the
        // whole K loop with no workgroup tile and no barrier, so 4x the
        // workgroups of the 16-row tile and no thread waits for another's
        // loads. The 4 X reads of a step are the same address across the
        // workgroup (a broadcast); each thread walks its own W row.
        let wr = min(n0 + t, p.n - 1u) * p.k4;
        let last = p.m - 1u;
        let xr = vec4<u32>(
            min(m0, last),
            min(m0 + 1u, last),
            min(m0 + 2u, last),
            min(m0 + 3u, last),
        ) * p.ldx4;
        var acc = vec4<f32>(0.0); // rows m0..m0+3 of this column
        for (var kq = 0u; kq < p.k4; kq++) {
            let wv = w[wr + kq];
            let x0 = x[xr.x + kq];
            let x1 = x[xr.y + kq];
            let x2 = x[xr.z + kq];
            let x3 = x[xr.w + kq];
            acc = fma(vec4<f32>(x0.x, x1.x, x2.x, x3.x), vec4<f32>(wv.x), acc);
            acc = fma(vec4<f32>(x0.y, x1.y, x2.y, x3.y), vec4<f32>(wv.y), acc);
            acc = fma(vec4<f32>(x0.z, x1.z, x2.z, x3.z), vec4<f32>(wv.z), acc);
            acc = fma(vec4<f32>(x0.w, x1.w, x2.w, x3.w), vec4<f32>(wv.w), acc);
        }
        // Through workgroup memory, so each thread stores 4 consecutive
        // columns of one row (store_row's vec4, coalesced).
        ws[t] = acc;
        workgroupBarrier();
        let i = t / 16u;
        let c = 4u * (t % 16u);
        let v = vec4<f32>(ws[c][i], ws[c + 1u][i], ws[c + 2u][i], ws[c + 3u][i]);
        store_row(m0 + i, n0 + c, v + bias4(n0 + c));
        finish_tile(m0 + i, 1u, n0 + c);
    } else {
        // 4 x 4 outputs per thread: rows 4ty.. (ty in 0..4), columns 4tx..
        // (tx in 0..16). Only the first 4 of each k's 16 xs vec4s are used,
        // so 16 threads load X.
        let ty = t / 16u;
        let tx = t % 16u;
        var acc: array<vec4<f32>, 4>;
        for (var k0 = 0u; k0 < p.k4; k0 += 4u) {
            if (lg < 4u) {
                put_x(lg, lq, m0, k0 + lq);
            }
            put_w(lg, lq, n0, k0 + lq);
            workgroupBarrier();
            // The last tile stops at K: zero-filled steps would turn a -0
            // sum into +0, unlike linear_sg8.wgsl.
            for (var kk = 0u; kk < min(BK, 4u * (p.k4 - k0)); kk++) {
                let xa = xs[kk * 16u + ty];
                let wa = ws[kk * 16u + tx];
                for (var i = 0u; i < 4u; i++) {
                    acc[i] = fma(vec4<f32>(xa[i]), wa, acc[i]);
                }
            }
            workgroupBarrier();
        }
        let b = bias4(n0 + 4u * tx);
        for (var i = 0u; i < 4u; i++) {
            store_row(m0 + 4u * ty + i, n0 + 4u * tx, acc[i] + b);
        }
        finish_tile(m0 + 4u * ty, 4u, n0 + 4u * tx);
    }
}
