// Rows of Mish(e), e = cat[time_emb(t), cond_emb] (a U-Net trunk's
// conditioning, 2*dim wide: TemporalUnet's returns, ChiUNet's observations),
// the input of one Linear that gives every residual block's conditioning.
// Both tables hold Mish already applied (TemporalUnet's come from the host,
// ChiUNet's from GEMM epilogues); rows at or past cond_rows are the
// unconditional CFG half, whose condition part is exactly 0.

struct Params {
    rows: u32,
    cond_rows: u32,
    dim: u32,     // width of time_emb and of returns_emb
    ld: u32,      // row stride of the output (floats, >= 2 dim)
    t: u32,       // timestep of every row, unless per_row
    per_row: u32, // 1: row r's timestep is rowt[r]
    time_ld: u32, // row strides of temb and remb (floats, >= dim)
    cond_ld: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> temb: array<f32>; // [N, dim]: Mish(time_mlp(t))
@group(0) @binding(2) var<storage, read> remb: array<f32>; // [cond_rows, dim]: Mish(returns_mlp(R))
@group(0) @binding(3) var<storage, read> rowt: array<u32>;
@group(0) @binding(4) var<storage, read_write> e: array<f32>;

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = gid.x + gid.y * nwg.x * 64u;
    if (i >= p.rows * p.ld) {
        return;
    }
    let row = i / p.ld;
    let j = i % p.ld;
    var t = p.t;
    if (p.per_row == 1u) {
        t = rowt[row];
    }
    var v = 0.0;
    if (j < p.dim) {
        v = temb[t * p.time_ld + j];
    } else if (j < 2u * p.dim && row < p.cond_rows) {
        v = remb[row * p.cond_ld + j - p.dim];
    }
    e[i] = v;
}
