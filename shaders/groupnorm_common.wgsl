// What groupnorm.wgsl and groupnorm_sg.wgsl share: Params, the bindings,
// Mish and the normalise + Mish + addend pass. gpu/kernels.rs builds each of
// them as this file followed by its own (WGSL has no includes).

struct Params {
    rows: u32,
    c: u32,
    l: u32,
    groups: u32,
    in_off: u32,
    in_bs: u32,
    out_off: u32,
    out_bs: u32,
    add: u32,      // 0 none, 1 tb row, 2 residual view, 3 existing output,
                   // 4 FiLM: tb scale then bias columns (ChiUNet, no +1)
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

// y = mish(x * scale + shift) (+ the addend) over the group's n elements of
// batch row b, group g, given its mean and rstd; this invocation takes
// elements lane, lane + lanes, ...
fn normalize_group(b: u32, g: u32, mean: f32, rstd: f32, lane: u32, lanes: u32) {
    let cg = p.c / p.groups;
    let n = cg * p.l;
    let base = p.in_off + b * p.in_bs + g * n;
    let out = p.out_off + b * p.out_bs + g * n;
    for (var i = lane; i < n; i += lanes) {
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
        } else if (p.add == 4u) {
            let row = b * p.tb_ld + p.tb_off;
            v = tb[row + ch] * v + tb[row + p.c + ch];
        }
        act[out + i] = v;
    }
}
