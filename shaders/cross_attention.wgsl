// Multi-head cross-attention of a decoder's queries on a short memory
// (CleanDiffuser ChiTransformer's nn.TransformerDecoderLayer.multihead_attn).
// The memory is [time token, To observation tokens]: the time token's keys
// and values come from row `t_row` of kv_time (one row per evaluation), the
// observation tokens' from kv_obs (To rows per batch row); k at columns
// h hs.., v at d + h hs... Query i sees memory tokens 0..min(i + 1, To)
// (upstream's memory_mask: t >= s - 1). One invocation per (row, head,
// query); softmax with the max subtracted, the scale applied after the dot
// product as upstream.

struct Params {
    rows: u32,
    tokens: u32,    // queries per row
    heads: u32,
    head_size: u32,
    ld_q: u32,
    ld_kv: u32,
    ld_y: u32,
    d: u32,
    scale: f32,
    obs_tokens: u32,
    t_row: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> q: array<f32>;
@group(0) @binding(2) var<storage, read> kv_time: array<f32>;
@group(0) @binding(3) var<storage, read> kv_obs: array<f32>;
@group(0) @binding(4) var<storage, read_write> y: array<f32>;

const MAX_MEMORY: u32 = 64u;

// Start of memory token s's keys for row r (values at + d).
fn kv_at(r: u32, s: u32) -> u32 {
    return select((r * p.obs_tokens + s - 1u) * p.ld_kv, p.t_row * p.ld_kv, s == 0u);
}

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let id = gid.x + gid.y * nwg.x * 64u;
    if (id >= p.rows * p.heads * p.tokens) {
        return;
    }
    let i = id % p.tokens;
    let h = (id / p.tokens) % p.heads;
    let r = id / (p.tokens * p.heads);
    let qa = (r * p.tokens + i) * p.ld_q + h * p.head_size;
    let keys = min(i + 2u, p.obs_tokens + 1u);
    var prob: array<f32, MAX_MEMORY>;
    var m = -3.4028235e38;
    for (var s = 0u; s < keys; s++) {
        let k = kv_at(r, s) + h * p.head_size;
        var acc = 0.0;
        for (var c = 0u; c < p.head_size; c++) {
            var kc: f32;
            if (s == 0u) {
                kc = kv_time[k + c];
            } else {
                kc = kv_obs[k + c];
            }
            acc += q[qa + c] * kc;
        }
        acc = acc * p.scale;
        prob[s] = acc;
        m = max(m, acc);
    }
    var sum = 0.0;
    for (var s = 0u; s < keys; s++) {
        let e = exp(prob[s] - m);
        prob[s] = e;
        sum += e;
    }
    for (var s = 0u; s < keys; s++) {
        prob[s] = prob[s] / sum;
    }
    let out = (r * p.tokens + i) * p.ld_y + h * p.head_size;
    for (var c = 0u; c < p.head_size; c++) {
        var acc = 0.0;
        for (var s = 0u; s < keys; s++) {
            let v = kv_at(r, s) + p.d + h * p.head_size + c;
            var vc: f32;
            if (s == 0u) {
                vc = kv_time[v];
            } else {
                vc = kv_obs[v];
            }
            acc += prob[s] * vc;
        }
        y[out + c] = acc;
    }
}
