// nn.LayerNorm over the last axis as layernorm_sg.wgsl computes it (one
// subgroup per row, two passes, biased variance, eps inside the sqrt), for
// d and ld multiples of 4. The Params and binding slots of
// layernorm_common.wgsl, with the buffers viewed as vec4 (the engine binds
// the same buffers; affine is weight[d] then bias[d], so bias starts at
// vec4 d/4).
//
// Why: on llvmpipe a per-lane storage load is a loop over the lanes with a
// bounds check per component, so a vec4 load shares one loop among 4
// features. Each lane sums its 4 components before subgroupAdd joins the
// lanes: only the order of the partial sums differs from layernorm_sg.wgsl.

struct Params {
    rows: u32,
    d: u32,
    ld: u32,
    eps: f32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> affine: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read_write> y: array<vec4<f32>>;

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
    let d4 = p.d / 4u;
    let base = row * (p.ld / 4u);
    var sum = vec4<f32>(0.0);
    for (var i = lane; i < d4; i += lanes) {
        sum += x[base + i];
    }
    let mean = subgroupAdd((sum.x + sum.y) + (sum.z + sum.w)) / f32(p.d);
    var sq = vec4<f32>(0.0);
    for (var i = lane; i < d4; i += lanes) {
        let c = x[base + i] - mean;
        sq += c * c;
    }
    let rstd = 1.0 / sqrt(subgroupAdd((sq.x + sq.y) + (sq.z + sq.w)) / f32(p.d) + p.eps);
    for (var i = lane; i < d4; i += lanes) {
        y[base + i] = (x[base + i] - mean) * rstd * affine[i] + affine[d4 + i];
    }
}
