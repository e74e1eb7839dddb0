// @needs groupnorm_common.wgsl (prepended by gpu/kernels.rs)
// GroupNorm (biased variance, eps inside the sqrt) followed by Mish, then an
// optional addend: the residual block's time embedding (one row of `tb` per
// batch row, broadcast over L), the block's residual read from another view,
// or what the output already holds (the 1x1 residual conv written first);
// or FiLM, scale * y + bias from two column ranges of the `tb` row.
// Views into the activation arena as in conv1d.wgsl. One workgroup of 64 per
// (batch row, group); a group's C/G channels x L positions are contiguous.

var<workgroup> part: array<f32, 64>;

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
    normalize_group(b, g, mean, rstd, lane, 64u);
}
