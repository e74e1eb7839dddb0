// GroupNorm (biased variance, eps inside the sqrt) followed by Mish, then an
// optional addend: the residual block's time embedding (one row of `tb` per
// batch row, broadcast over L), the block's residual read from another view,
// or what the output already holds (the 1x1 residual conv written first).
// Views into the activation arena as in conv1d.wgsl. One workgroup of 64 per
// (batch row, group); a group's C/G channels x L positions are contiguous.

struct Params {
    rows: u32,
    c: u32,
    l: u32,
    groups: u32,
    in_off: u32,
    in_bs: u32,
    out_off: u32,
    out_bs: u32,
    add: u32,      // 0 none, 1 tb row, 2 residual view, 3 existing output
    tb_ld: u32,    // row stride of tb (floats)
    tb_off: u32,   // this block's columns in tb
    res_off: u32,
    res_bs: u32,
    res_mod: u32,  // residual row = b % res_mod
    eps: f32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> affine: array<f32>; // weight[c] then bias[c]
@group(0) @binding(2) var<storage, read> tb: array<f32>;
@group(0) @binding(3) var<storage, read_write> act: array<f32>;

var<workgroup> part: array<f32, 64>;

// x * tanh(softplus(x)) with tanh(log(1 + e)) = n / (n + 2), n = e (e + 2):
// no cancellation, and exact for large x as torch's (exp overflows to x).
fn mish(x: f32) -> f32 {
    if (x > 20.0) {
        return x;
    }
    let e = exp(x);
    let n = e * (e + 2.0);
    return x * n / (n + 2.0);
}

fn reduce(v: f32, lane: u32) -> f32 {
    part[lane] = v;
    workgroupBarrier();
    for (var s = 32u; s > 0u; s >>= 1u) {
        if (lane < s) {
            part[lane] += part[lane + s];
        }
        workgroupBarrier();
    }
    let r = part[0];
    workgroupBarrier();
    return r;
}

@compute @workgroup_size(64)
fn main(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lane: u32,
) {
    // Uniform across the workgroup, so the early return keeps barriers uniform.
    let wg = wid.x + wid.y * nwg.x;
    if (wg >= p.rows * p.groups) {
        return;
    }
    let b = wg / p.groups;
    let g = wg % p.groups;
    let cg = p.c / p.groups;
    let n = cg * p.l;
    let base = p.in_off + b * p.in_bs + g * n;
    var s = 0.0;
    for (var i = lane; i < n; i += 64u) {
        s += act[base + i];
    }
    let mean = reduce(s, lane) / f32(n);
    var q = 0.0;
    for (var i = lane; i < n; i += 64u) {
        let d = act[base + i] - mean;
        q += d * d;
    }
    let rstd = 1.0 / sqrt(reduce(q, lane) / f32(n) + p.eps);
    let out = p.out_off + b * p.out_bs + g * n;
    for (var i = lane; i < n; i += 64u) {
        let ch = g * cg + i / p.l;
        // PyTorch's CPU kernel: y = x * scale + shift with scale = rstd * weight.
        let scale = rstd * affine[ch];
        let shift = affine[p.c + ch] - scale * mean;
        var v = mish(act[base + i] * scale + shift);
        if (p.add == 1u) {
            v += tb[b * p.tb_ld + p.tb_off + ch];
        } else if (p.add == 2u) {
            v += act[p.res_off + (b % p.res_mod) * p.res_bs + g * n + i];
        } else if (p.add == 3u) {
            v += act[out + i];
        }
        act[out + i] = v;
    }
}
