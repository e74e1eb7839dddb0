// @needs layernorm_common.wgsl (prepended by gpu/kernels.rs)
// nn.LayerNorm over the last axis with one subgroup per row, for adapters
// with subgroups (any size). Same Params and bindings as layernorm.wgsl.
//
// Why: at small batch the one-row-per-invocation kernel runs a 3-pass loop
// over D in a handful of lanes; here the lanes of a subgroup split the row
// and subgroupAdd joins their partial sums, so a row takes D / lanes steps.
// Same two-pass arithmetic (mean, then centred squares, biased variance,
// eps inside the sqrt); a row's result depends only on that row.

@compute @workgroup_size(64)
fn main(
    @builtin(workgroup_id) wg: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(subgroup_id) sg: u32,
    @builtin(num_subgroups) subgroups: u32,
    @builtin(subgroup_invocation_id) lane: u32,
    @builtin(subgroup_size) lanes: u32,
) {
    // The whole subgroup takes the same branch: row depends on sg only.
    let row = (wg.x + wg.y * nwg.x) * subgroups + sg;
    if (row >= p.rows) {
        return;
    }
    let base = row * p.ld;
    var sum = 0.0;
    for (var i = lane; i < p.d; i += lanes) {
        sum += x[base + i];
    }
    let mean = subgroupAdd(sum) / f32(p.d);
    var sq = 0.0;
    for (var i = lane; i < p.d; i += lanes) {
        let c = x[base + i] - mean;
        sq += c * c;
    }
    let rstd = 1.0 / sqrt(subgroupAdd(sq) / f32(p.d) + p.eps);
    for (var i = lane; i < p.d; i += lanes) {
        y[base + i] = (x[base + i] - mean) * rstd * affine[i] + affine[p.d + i];
    }
}
