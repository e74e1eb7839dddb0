// @needs attention_sg8_common.wgsl (prepended by gpu/kernels.rs)
// attention_sg8.wgsl with vec4 loads and stores, for head sizes, d and both
// row strides multiples of 4: the Params of attention_common.wgsl with qkv
// and y viewed as vec4 (the engine binds the same buffers).
//
// Why: on llvmpipe a per-lane storage load is a loop over the lanes with a
// bounds check per component, so one vec4 load shares that loop among 4
// channels. Channels are still taken one at a time in order, so every score
// and output is the same fma chain as in attention_sg8.wgsl, bit for bit.

struct Params {
    rows: u32,
    tokens: u32,
    heads: u32,
    head_size: u32,
    ld_qkv: u32,
    ld_y: u32,
    d: u32,
    scale: f32,
    full: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> qkv: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read_write> y: array<vec4<f32>>;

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
    // vec4 indices of the lane's q rows (k at + d/4, v at + d/2).
    let qa = (ta * p.ld_qkv + h * p.head_size) / 4u;
    let qb = (tb * p.ld_qkv + h * p.head_size) / 4u;
    let kd = p.d / 4u;
    let vd = p.d / 2u;
    let hs4 = p.head_size / 4u;

    // Scores: sa[g][c] = q_lane . k_{4g+c}, sb the same for query lane + 8.
    var sa: array<vec4<f32>, 4>;
    var sb: array<vec4<f32>, 4>;
    for (var c4 = 0u; c4 < hs4; c4++) {
        let k4a = qkv[qa + kd + c4];
        let k4b = qkv[qb + kd + c4];
        let q4a = qkv[qa + c4];
        let q4b = qkv[qb + c4];
        for (var j = 0u; j < 4u; j++) {
            let ka = spread(k4a[j]);
            let kb = spread(k4b[j]);
            let xa = vec4<f32>(q4a[j]);
            let xb = vec4<f32>(q4b[j]);
            sa[0] = fma(xa, ka[0], sa[0]);
            sa[1] = fma(xa, ka[1], sa[1]);
            sa[2] = fma(xa, kb[0], sa[2]);
            sa[3] = fma(xa, kb[1], sa[3]);
            sb[0] = fma(xb, ka[0], sb[0]);
            sb[1] = fma(xb, ka[1], sb[1]);
            sb[2] = fma(xb, kb[0], sb[2]);
            sb[3] = fma(xb, kb[1], sb[3]);
        }
    }
    for (var g = 0u; g < 4u; g++) {
        sa[g] = sa[g] * p.scale;
        sb[g] = sb[g] * p.scale;
    }
    // Causal: query i sees keys j <= i; otherwise every real token.
    let full = p.full != 0u;
    let pa = softmax(sa, select(lane + 1u, p.tokens, full));
    let pb = softmax(sb, select(lane + 9u, p.tokens, full));

    // Outputs: o = sum_j p_j v_j, j in order; 4 channels per store.
    let ya = ((row0 + lane) * p.ld_y + h * p.head_size) / 4u;
    let yb = ((row0 + lane + 8u) * p.ld_y + h * p.head_size) / 4u;
    let store_b = lane + 8u < p.tokens;
    for (var c4 = 0u; c4 < hs4; c4++) {
        let v4a = qkv[qa + vd + c4];
        let v4b = qkv[qb + vd + c4];
        var oa4 = vec4<f32>(0.0);
        var ob4 = vec4<f32>(0.0);
        for (var j = 0u; j < 4u; j++) {
            let va = spread(v4a[j]);
            let vb = spread(v4b[j]);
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
            oa4[j] = oa;
            ob4[j] = ob;
        }
        if (lane < p.tokens) {
            y[ya + c4] = oa4;
        }
        if (store_b) {
            y[yb + c4] = ob4;
        }
    }
}
