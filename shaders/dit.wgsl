// DiT1d's elementwise ops (CleanDiffuser nn_diffusion/dit.py; docs/
// cleandiffuser.md §2.1). Rows are (sample, token) pairs, `tokens` per
// sample; `table` holds per-sample vectors (the adaLN modulation rows, one
// per sample, at columns col_a / col_b) or a small broadcast table.
//
// mode 0 modulate: y = LN(x) (1 + table[b, col_b..]) + table[b, col_a..],
//   LN without affine (two passes as PyTorch, eps inside the sqrt); one
//   invocation per row.
// mode 1 gate:     y += table[b, col_a..] * x (the gated residual); one per element.
// mode 2 add:      y = x + table[t_off + (row % tokens) ld_t ..] (position
//   embeddings, or one time-embedding row when tokens = 1); one per element.

struct Params {
    mode: u32,
    rows: u32,
    d: u32,
    ld_x: u32,
    ld_y: u32,
    tokens: u32,
    ld_t: u32,
    col_a: u32,
    col_b: u32,
    t_off: u32,
    eps: f32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read> table: array<f32>;
@group(0) @binding(3) var<storage, read_write> y: array<f32>;

fn modulate(row: u32) {
    let base = row * p.ld_x;
    var sum = 0.0;
    for (var i = 0u; i < p.d; i++) {
        sum += x[base + i];
    }
    let mean = sum / f32(p.d);
    var sq = 0.0;
    for (var i = 0u; i < p.d; i++) {
        let c = x[base + i] - mean;
        sq += c * c;
    }
    let rstd = 1.0 / sqrt(sq / f32(p.d) + p.eps);
    let m = (row / p.tokens) * p.ld_t;
    for (var i = 0u; i < p.d; i++) {
        let n = (x[base + i] - mean) * rstd;
        y[row * p.ld_y + i] = n * (1.0 + table[m + p.col_b + i]) + table[m + p.col_a + i];
    }
}

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let id = gid.x + gid.y * nwg.x * 64u;
    // gid.z is 0 (grids are 2D). Adding it hides the mode from lavapipe's
    // uniform inlining (Mesa 22.3): when the first dispatch's mode drops
    // most of the code, it compiles a one-mode copy again at every bind.
    let mode = p.mode + gid.z;
    if (mode == 0u) {
        if (id < p.rows) {
            modulate(id);
        }
        return;
    }
    if (id >= p.rows * p.d) {
        return;
    }
    let row = id / p.d;
    let c = id % p.d;
    let xv = x[row * p.ld_x + c];
    let at = row * p.ld_y + c;
    if (mode == 1u) {
        y[at] = y[at] + table[(row / p.tokens) * p.ld_t + p.col_a + c] * xv;
    } else {
        y[at] = xv + table[p.t_off + (row % p.tokens) * p.ld_t + c];
    }
}
