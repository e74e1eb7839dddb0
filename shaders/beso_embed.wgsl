// BESO DiffusionGPT input tokens, one invocation per (row, token, channel):
//   token 0        sigma_emb(ln(sigma)/4)                 (no position embedding)
//   tokens 1..G    tok_emb(goal_g) + pos[g]               (goal zeroed in unconditional rows)
//   then per step  tok_emb(s_i) + pos[G+i], action_emb(x_i * c_in) + pos[G+i]
// Rows [0, cond_rows) are conditional; the rest repeat the batch with the
// goal zeroed (the CFG half of one doubled batch).

struct Params {
    rows: u32,       // network rows in this dispatch
    batch: u32,      // sample rows; network row r reads sample row r % batch
    cond_rows: u32,
    tokens: u32,     // 1 + G + 2t
    t: u32,          // history length in this call
    g: u32,
    s_dim: u32,
    a_dim: u32,
    d: u32,
    ld: u32,         // row stride of the token buffer
    x_off: u32,      // offset of the sampler state x in `state`
    off_tok_b: u32,  // offsets into the packed embedding weights
    off_act_w: u32,
    off_act_b: u32,
    off_sig_w: u32,
    off_sig_b: u32,
    off_pos: u32,    // tok_emb weight sits at offset 0
    c_in: f32,
    c_noise: f32,    // ln(sigma) / 4, computed on the host in f32
    _pad: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> obs: array<f32>;   // [batch, t, S]
@group(0) @binding(2) var<storage, read> goal: array<f32>;  // [batch, G, S]
@group(0) @binding(3) var<storage, read> state: array<f32>; // sampler slots
@group(0) @binding(4) var<storage, read> emb: array<f32>;   // packed embedding weights
@group(0) @binding(5) var<storage, read_write> tokens: array<f32>;

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let id = gid.x + gid.y * nwg.x * 64u;
    if (id >= p.rows * p.tokens * p.d) {
        return;
    }
    let c = id % p.d;
    let tok = (id / p.d) % p.tokens;
    let r = id / (p.d * p.tokens);
    let b = r % p.batch;
    var v = 0.0;
    if (tok == 0u) {
        v = emb[p.off_sig_w + c] * p.c_noise + emb[p.off_sig_b + c];
    } else if (tok <= p.g) {
        let gi = tok - 1u;
        var acc = 0.0;
        if (r < p.cond_rows) {
            let src = (b * p.g + gi) * p.s_dim;
            for (var s = 0u; s < p.s_dim; s++) {
                acc += emb[c * p.s_dim + s] * goal[src + s];
            }
        }
        v = (acc + emb[p.off_tok_b + c]) + emb[p.off_pos + gi * p.d + c];
    } else {
        let j = tok - p.g - 1u;
        let i = j / 2u;
        let pos = emb[p.off_pos + (p.g + i) * p.d + c];
        var acc = 0.0;
        if (j % 2u == 0u) {
            let src = (b * p.t + i) * p.s_dim;
            for (var s = 0u; s < p.s_dim; s++) {
                acc += emb[c * p.s_dim + s] * obs[src + s];
            }
            v = (acc + emb[p.off_tok_b + c]) + pos;
        } else {
            let src = p.x_off + (b * p.t + i) * p.a_dim;
            for (var a = 0u; a < p.a_dim; a++) {
                acc += emb[p.off_act_w + c * p.a_dim + a] * (state[src + a] * p.c_in);
            }
            v = (acc + emb[p.off_act_b + c]) + pos;
        }
    }
    tokens[(r * p.tokens + tok) * p.ld + c] = v;
}
