// @needs groupnorm_common.wgsl (prepended by gpu/kernels.rs)
// GroupNorm + Mish + optional addend as groupnorm.wgsl (same Params and
// bindings), with one 8-lane subgroup per (batch row, group) instead of a
// workgroup of 64, for adapters whose subgroups have exactly 8 lanes.
//
// Why: the workgroup reduction's barriers are costly on llvmpipe (each is a
// coroutine switch for every invocation); shuffles need none, and 8 (row,
// group) units share a workgroup. Each lane keeps 8 of groupnorm.wgsl's 64
// partial sums (virtual lane lane + 8a) and the tree adds them in the same
// order, so the results are bitwise those of groupnorm.wgsl: DD's chain
// amplifies eps differences by up to 4e3 at its first steps.

// The sum over the group of x (or of (x - mean)^2) exactly as groupnorm.wgsl
// forms it: its lane l (here virtual lane l = lane + 8a) adds elements l,
// l + 64, l + 128, ... in order, then the tree halves 64 partials to 1.
fn tree_sum(base: u32, n: u32, lane: u32, mean: f32, squares: bool) -> f32 {
    var a = array<f32, 8>(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0);
    for (var i0 = 0u; i0 < n; i0 += 64u) {
        for (var v = 0u; v < 8u; v++) {
            let i = i0 + lane + 8u * v;
            if (i < n) {
                // The same expressions as groupnorm.wgsl, so the same fma
                // contraction; `squares` is uniform.
                if (squares) {
                    let d = act[base + i] - mean;
                    a[v] += d * d;
                } else {
                    a[v] += act[base + i];
                }
            }
        }
    }
    // Steps 32, 16 and 8 stay inside a lane; 4, 2 and 1 cross lanes.
    a[0] += a[4];
    a[1] += a[5];
    a[2] += a[6];
    a[3] += a[7];
    a[0] += a[2];
    a[1] += a[3];
    var t = a[0] + a[1];
    t += subgroupShuffle(t, min(lane + 4u, 7u));
    t += subgroupShuffle(t, min(lane + 2u, 7u));
    t += subgroupShuffle(t, min(lane + 1u, 7u));
    return subgroupBroadcast(t, 0u);
}

@compute @workgroup_size(64)
fn main(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(subgroup_id) sg: u32,
    @builtin(subgroup_invocation_id) lane: u32,
) {
    // Uniform across the subgroup: the unit depends on sg only.
    let unit = (wid.x + wid.y * nwg.x) * 8u + sg;
    if (unit >= p.rows * p.groups) {
        return;
    }
    let b = unit / p.groups;
    let g = unit % p.groups;
    let cg = p.c / p.groups;
    let n = cg * p.l;
    let base = p.in_off + b * p.in_bs + g * n;
    let mean = tree_sum(base, n, lane, 0.0, false) / f32(n);
    let rstd = 1.0 / sqrt(tree_sum(base, n, lane, mean, true) / f32(n) + p.eps);
    normalize_group(b, g, mean, rstd, lane, 8u);
}
