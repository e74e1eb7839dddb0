// The denoiser output: the action head on each action token, Karras
// preconditioning D = F * c_out + x * c_skip, and classifier-free guidance
// D = D_uncond + guidance * (D_cond - D_uncond) when the batch was doubled,
// then the solver update that follows it when it is linear in (x, D):
// out = update_x * x + update_d * D (plain D: 0 and 1).
// One invocation per element of the sampler state x [batch, t, A].

struct Params {
    batch: u32,
    t: u32,
    a_dim: u32,
    first: u32,    // token of action 0 in a row of h; action i at first + step * i
    tokens: u32,   // tokens per row of h
    d: u32,
    ld_h: u32,
    passes: u32,   // 1: rows are the batch; 2: rows [batch, 2 batch) are unconditional
    x_off: u32,
    out_off: u32,
    off_b: u32,    // head weight [A, ld_h] at 0, bias after it
    step: u32,
    c_skip: f32,
    c_out: f32,
    guidance: f32,
    update_x: f32,
    update_d: f32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> h: array<f32>;      // final LayerNorm output
@group(0) @binding(2) var<storage, read> head: array<f32>;
@group(0) @binding(3) var<storage, read_write> state: array<f32>;

fn action_pred(row: u32, i: u32, a: u32) -> f32 {
    let src = (row * p.tokens + p.first + p.step * i) * p.ld_h;
    var acc = 0.0;
    for (var c = 0u; c < p.d; c++) {
        acc += h[src + c] * head[a * p.ld_h + c];
    }
    return acc + head[p.off_b + a];
}

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let e = gid.x + gid.y * nwg.x * 64u;
    if (e >= p.batch * p.t * p.a_dim) {
        return;
    }
    let a = e % p.a_dim;
    let i = (e / p.a_dim) % p.t;
    let b = e / (p.a_dim * p.t);
    let x = state[p.x_off + e];
    let skip = x * p.c_skip;
    var den = action_pred(b, i, a) * p.c_out + skip;
    if (p.passes == 2u) {
        let uncond = action_pred(b + p.batch, i, a) * p.c_out + skip;
        den = uncond + p.guidance * (den - uncond);
    }
    state[p.out_off + e] = p.update_x * x + p.update_d * den;
}
