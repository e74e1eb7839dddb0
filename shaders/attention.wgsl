// @needs attention_common.wgsl (prepended by gpu/kernels.rs)
// Multi-head self-attention for short sequences, any head size, causal or
// not. One invocation per (row, head, query token): scores against its keys,
// softmax with the max subtracted, then probabilities times values.
// q, k, v sit side by side in one buffer (the fused QKV linear's output).

const MAX_TOKENS: u32 = 128u;

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let id = gid.x + gid.y * nwg.x * 64u;
    if (id >= p.rows * p.heads * p.tokens) {
        return;
    }
    let i = id % p.tokens;
    let h = (id / p.tokens) % p.heads;
    let r = id / (p.tokens * p.heads);
    let row0 = r * p.tokens;
    let q = (row0 + i) * p.ld_qkv + h * p.head_size;
    let kcol = p.d + h * p.head_size;
    let vcol = 2u * p.d + h * p.head_size;

    // Keys 0..keys-1: j <= i when causal, all of them otherwise.
    let keys = select(i + 1u, p.tokens, p.full != 0u);
    var prob: array<f32, MAX_TOKENS>;
    var m = -3.4028235e38;
    for (var j = 0u; j < keys; j++) {
        let k = (row0 + j) * p.ld_qkv + kcol;
        var s = 0.0;
        for (var c = 0u; c < p.head_size; c++) {
            s += qkv[q + c] * qkv[k + c];
        }
        s = s * p.scale;
        prob[j] = s;
        m = max(m, s);
    }
    var sum = 0.0;
    for (var j = 0u; j < keys; j++) {
        let e = exp(prob[j] - m);
        prob[j] = e;
        sum += e;
    }
    for (var j = 0u; j < keys; j++) {
        prob[j] = prob[j] / sum;
    }
    let out = (row0 + i) * p.ld_y + h * p.head_size;
    for (var c = 0u; c < p.head_size; c++) {
        var acc = 0.0;
        for (var j = 0u; j < keys; j++) {
            acc += prob[j] * qkv[(row0 + j) * p.ld_qkv + vcol + c];
        }
        y[out + c] = acc;
    }
}
