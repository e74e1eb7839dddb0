// @needs layernorm_common.wgsl (prepended by gpu/kernels.rs)
// nn.LayerNorm over the last axis: biased variance, eps inside the sqrt,
// two passes (mean, then centred squares) as PyTorch does. One row per invocation.

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let row = gid.x + gid.y * nwg.x * 64u;
    if (row >= p.rows) {
        return;
    }
    let base = row * p.ld;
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
    for (var i = 0u; i < p.d; i++) {
        y[base + i] = (x[base + i] - mean) * rstd * affine[i] + affine[p.d + i];
    }
}
