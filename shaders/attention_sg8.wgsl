// @needs attention_common.wgsl attention_sg8_common.wgsl (prepended by gpu/kernels.rs)
// Multi-head self-attention (causal or not) for at most 16 tokens, any head size,
// on adapters whose subgroups have exactly 8 lanes (lavapipe). Same Params
// and bindings as attention.wgsl.
//
// Why: on llvmpipe a storage load whose address differs per lane is a loop
// over the lanes, while subgroupBroadcast with a constant lane is nearly
// free (docs/lavapipe-gemm.md). So one subgroup takes one (row, head): lane
// l owns queries l and l + 8 and loads keys and values l and l + 8, one
// channel at a time, and broadcasts them; the 16 x 16 scores and the
// softmax stay in registers. Each q, k and v element is loaded once.

@compute @workgroup_size(64)
fn main(
    @builtin(workgroup_id) wg: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(subgroup_id) sg: u32,
    @builtin(subgroup_invocation_id) lane: u32,
) {
    // One (row, head) per subgroup, 8 subgroups per workgroup.
    let unit = (wg.x + wg.y * nwg.x) * 8u + sg;
    if (unit >= p.rows * p.heads) {
        return;
    }
    let h = unit % p.heads;
    let row0 = (unit / p.heads) * p.tokens;
    let last = p.tokens - 1u;
    // Tokens past the end re-read the last one; masked or not stored.
    let ta = row0 + min(lane, last);
    let tb = row0 + min(lane + 8u, last);
    let qa = ta * p.ld_qkv + h * p.head_size;
    let qb = tb * p.ld_qkv + h * p.head_size;
    let kd = p.d;
    let vd = 2u * p.d;

    // Scores: sa[g][c] = q_lane . k_{4g+c}, sb the same for query lane + 8.
    var sa: array<vec4<f32>, 4>;
    var sb: array<vec4<f32>, 4>;
    for (var c = 0u; c < p.head_size; c++) {
        let ka = spread(qkv[qa + kd + c]);
        let kb = spread(qkv[qb + kd + c]);
        let xa = vec4<f32>(qkv[qa + c]);
        let xb = vec4<f32>(qkv[qb + c]);
        sa[0] = fma(xa, ka[0], sa[0]);
        sa[1] = fma(xa, ka[1], sa[1]);
        sa[2] = fma(xa, kb[0], sa[2]);
        sa[3] = fma(xa, kb[1], sa[3]);
        sb[0] = fma(xb, ka[0], sb[0]);
        sb[1] = fma(xb, ka[1], sb[1]);
        sb[2] = fma(xb, kb[0], sb[2]);
        sb[3] = fma(xb, kb[1], sb[3]);
    }
    for (var g = 0u; g < 4u; g++) {
        sa[g] = sa[g] * p.scale;
        sb[g] = sb[g] * p.scale;
    }
    // Causal: query i sees keys j <= i; otherwise every real token.
    let full = p.full != 0u;
    let pa = softmax(sa, select(lane + 1u, p.tokens, full));
    let pb = softmax(sb, select(lane + 9u, p.tokens, full));

    // Outputs: o = sum_j p_j v_j, j in order.
    let ya = (row0 + lane) * p.ld_y + h * p.head_size;
    let yb = (row0 + lane + 8u) * p.ld_y + h * p.head_size;
    let store_b = lane + 8u < p.tokens;
    for (var c = 0u; c < p.head_size; c++) {
        let va = spread(qkv[qa + vd + c]);
        let vb = spread(qkv[qb + vd + c]);
        let v = array<vec4<f32>, 4>(va[0], va[1], vb[0], vb[1]);
        var oa = 0.0;
        var ob = 0.0;
        for (var g = 0u; g < 4u; g++) {
            oa = fma(pa[g].x, v[g].x, oa);
            oa = fma(pa[g].y, v[g].y, oa);
            oa = fma(pa[g].z, v[g].z, oa);
            oa = fma(pa[g].w, v[g].w, oa);
            ob = fma(pb[g].x, v[g].x, ob);
            ob = fma(pb[g].y, v[g].y, ob);
            ob = fma(pb[g].z, v[g].z, ob);
            ob = fma(pb[g].w, v[g].w, ob);
        }
        if (lane < p.tokens) {
            y[ya + c] = oa;
        }
        if (store_b) {
            y[yb + c] = ob;
        }
    }
}
