// @needs attention_common.wgsl attention_sg8_common.wgsl (prepended by gpu/kernels.rs)
// Multi-head self-attention (causal or not) for 17 to 32 tokens on
// adapters whose subgroups have exactly 8 lanes (lavapipe): the 32-token
// form of attention_sg8.wgsl (same Params and bindings), for DiT planners'
// horizons. One subgroup takes one (row, head); lane l owns queries and
// keys l, l + 8, l + 16, l + 24, loads each q, k and v element once and
// broadcasts keys and values across the lanes. Keys are summed in order.

// Softmax of one query's 32 scores (key 4g + c in s[g][c]) over keys
// 0..keys-1: exp(s - max) / sum, masked keys exactly 0.
fn softmax32(s: array<vec4<f32>, 8>, keys: u32) -> array<vec4<f32>, 8> {
    let base = vec4<u32>(0u, 1u, 2u, 3u);
    var m = -3.4028235e38;
    for (var g = 0u; g < 8u; g++) {
        let v = select(vec4<f32>(-3.4028235e38), s[g], base + 4u * g < vec4<u32>(keys));
        m = max(m, max(max(v.x, v.y), max(v.z, v.w)));
    }
    var e: array<vec4<f32>, 8>;
    var sum = 0.0;
    for (var g = 0u; g < 8u; g++) {
        e[g] = select(vec4<f32>(0.0), exp(s[g] - m), base + 4u * g < vec4<u32>(keys));
        sum += e[g].x;
        sum += e[g].y;
        sum += e[g].z;
        sum += e[g].w;
    }
    for (var g = 0u; g < 8u; g++) {
        e[g] = e[g] / sum;
    }
    return e;
}

@compute @workgroup_size(64)
fn main(
    @builtin(workgroup_id) wg: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(subgroup_id) sg: u32,
    @builtin(subgroup_invocation_id) lane: u32,
) {
    let unit = (wg.x + wg.y * nwg.x) * 8u + sg;
    if (unit >= p.rows * p.heads) {
        return;
    }
    let h = unit % p.heads;
    let row0 = (unit / p.heads) * p.tokens;
    let last = p.tokens - 1u;
    // The qkv offset of token lane + 8q; tokens past the end re-read the
    // last one (masked as keys, not stored as queries).
    var at: array<u32, 4>;
    for (var q = 0u; q < 4u; q++) {
        at[q] = (row0 + min(lane + 8u * q, last)) * p.ld_qkv + h * p.head_size;
    }
    // s[q][g]: query lane + 8q against keys 4g..4g+3.
    var s: array<array<vec4<f32>, 8>, 4>;
    for (var c = 0u; c < p.head_size; c++) {
        var k: array<mat2x4<f32>, 4>;
        for (var q = 0u; q < 4u; q++) {
            k[q] = spread(qkv[at[q] + p.d + c]);
        }
        for (var q = 0u; q < 4u; q++) {
            let x = vec4<f32>(qkv[at[q] + c]);
            for (var t = 0u; t < 4u; t++) {
                s[q][2u * t] = fma(x, k[t][0], s[q][2u * t]);
                s[q][2u * t + 1u] = fma(x, k[t][1], s[q][2u * t + 1u]);
            }
        }
    }
    let full = p.full != 0u;
    var pr: array<array<vec4<f32>, 8>, 4>;
    for (var q = 0u; q < 4u; q++) {
        for (var g = 0u; g < 8u; g++) {
            s[q][g] = s[q][g] * p.scale;
        }
        // Causal: query i sees keys j <= i; otherwise every real token.
        pr[q] = softmax32(s[q], select(lane + 8u * q + 1u, p.tokens, full));
    }
    for (var c = 0u; c < p.head_size; c++) {
        var v: array<vec4<f32>, 8>;
        for (var t = 0u; t < 4u; t++) {
            let vt = spread(qkv[at[t] + 2u * p.d + c]);
            v[2u * t] = vt[0];
            v[2u * t + 1u] = vt[1];
        }
        for (var q = 0u; q < 4u; q++) {
            var o = 0.0;
            for (var g = 0u; g < 8u; g++) {
                o = fma(pr[q][g].x, v[g].x, o);
                o = fma(pr[q][g].y, v[g].y, o);
                o = fma(pr[q][g].z, v[g].z, o);
                o = fma(pr[q][g].w, v[g].w, o);
            }
            if (lane + 8u * q < p.tokens) {
                y[(row0 + lane + 8u * q) * p.ld_y + h * p.head_size + c] = o;
            }
        }
    }
}
