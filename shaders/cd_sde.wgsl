// CleanDiffuser DiffusionSDE sampler step (cleandiffuser/diffusion/
// diffusionsde.py, docs/cleandiffuser.md §5.3), one element per invocation.
//
// mode 0 (start): x = c_x * ref + c_z * z (cold start: ref absent, c_z the
//   temperature; warm start: alpha[k] and sigma[k]), then the fix_mask blend.
// mode 1 (update): the network's prediction (CFG-combined when it ran both
//   halves), clipped as upstream's clip_prediction, gives eps and x0; then
//   x = c_x x + c_eps eps + c_x0 x0 + c_prev x0_prev + c_z z (the host puts
//   each solver's coefficients in), the blend, and the final clamp.
// mode 2 (legacy EDM): from each CFG half's F, D = c_skip x + c_out F
//   (a, s), combined as w Dc + (1 - w) Du; dot = (x_w x - d_w D)(1 - m)
//   (c_x, c_eps); then x = x - dot delta (c_x0), or with flag 32 the Heun
//   corrector x = x_start - (dot_start + dot) / 2 delta; flag 16 keeps x
//   and dot for it (at ref_off and prev_off).
// Every mode then copies in_scale x (EDM's c_in of the next evaluation,
// else 1) and the next step's time embedding into the network's input
// rows (every CFG half), so no other kernel touches them.

struct Params {
    n: u32,         // elements of x: rows * per
    per: u32,       // elements per sample
    mode: u32,
    passes: u32,    // network rows = passes * rows (conditional half first)
    rows: u32,
    ldo: u32,       // row stride of the network output (per network row)
    ldx: u32,       // row stride of the network input (per network row)
    emb: u32,       // time-embedding width (written at columns per..per+emb)
    t_row: u32,     // row of the time-embedding table for the next evaluation
    x_off: u32,
    ref_off: u32,   // NONE: no reference
    z_off: u32,     // NONE: no noise term
    prev_off: u32,  // x0 of the previous step (2M solvers)
    prior_off: u32, // prior (n) then fix_mask (per); NONE: no fix_mask
    lo_off: u32,    // x_min then x_max (per each); NONE: no bounds
    flags: u32,     // 1 predict_noise, 2 final clamp, 4 store x0 in prev, 16/32 Heun
                    // predictor/corrector (mode 2), 64 legacy DDPM update,
                    // 128 ddpm/ddim in upstream's order (Update::split),
                    // 8 velocity (rectified flow: eps is the output, unclipped)
    w: f32,         // CFG weight (passes == 2)
    a: f32,         // alpha_i
    s: f32,         // sigma_i
    c_x: f32,
    c_eps: f32,
    c_x0: f32,
    c_prev: f32,
    c_z: f32,
    seg: u32,       // a sample is per / seg network rows of seg values (a
                    // sequence model's tokens); 0: one row (seg = per)
    in_scale: f32,  // the network input is in_scale x
    inv_off: u32,   // NONE, or (last step) where token 1 of each sample goes:
    inv_ld: u32,    // columns seg.. of row `row` (stride inv_ld) of the inverse
                    // dynamics' input [obs, next obs]
}

const NONE: u32 = 0xffffffffu;

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> pred: array<f32>;
@group(0) @binding(2) var<storage, read> temb: array<f32>;
@group(0) @binding(3) var<storage, read_write> state: array<f32>;
@group(0) @binding(4) var<storage, read_write> xin: array<f32>;

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let e = gid.x + gid.y * nwg.x * 64u;
    // gid.z is 0 (grids are 2D). Mixing it into every value a branch or a
    // loop tests hides them from lavapipe's uniform inlining (Mesa 22.3),
    // which would otherwise compile a copy specialised to them again at
    // every bind of this pipeline.
    let z = gid.z;
    let mode = p.mode + z;
    let flags = p.flags | z;
    let passes = p.passes + z;
    let has_ref = (p.ref_off | z) != NONE;
    let has_z = (p.z_off | z) != NONE;
    let has_prior = (p.prior_off | z) != NONE;
    let bounded = (p.lo_off | z) != NONE;
    let has_inv = (p.inv_off | z) != NONE;
    let has_prev = bitcast<f32>(bitcast<u32>(p.c_prev) | z) != 0.0;
    if (e >= p.n + z) {
        return;
    }
    let row = e / p.per;
    let j = e % p.per;
    // Element j of a sample: network row j / seg of the sample's rows.
    let seg = select(p.seg, p.per, p.seg == 0u);
    let net_rows = p.per / seg;
    let tok = j / seg;
    let col = j % seg;
    var x = state[p.x_off + e];
    // fix_mask of element j (0 without one).
    var m = 0.0;
    if (has_prior) {
        m = state[p.prior_off + p.n + j];
    }
    if (mode == 2u) {
        let fc = pred[(row * net_rows + tok) * p.ldo + col];
        var d = p.a * x + p.s * fc;
        if (passes == 2u) {
            let du = p.a * x + p.s * pred[((p.rows + row) * net_rows + tok) * p.ldo + col];
            d = p.w * d + (1.0 - p.w) * du;
        }
        let dot = (p.c_x * x - p.c_eps * d) * (1.0 - m);
        if ((flags & 32u) != 0u) {
            x = state[p.ref_off + e] - (state[p.prev_off + e] + dot) / 2.0 * p.c_x0;
        } else {
            if ((flags & 16u) != 0u) {
                state[p.ref_off + e] = x;
                state[p.prev_off + e] = dot;
            }
            x = x - dot * p.c_x0;
        }
    } else if (mode == 0u) {
        var v = p.c_z * state[p.z_off + e];
        if (has_ref) {
            v = p.c_x * state[p.ref_off + e] + v;
        }
        x = v;
    } else {
        var out = pred[(row * net_rows + tok) * p.ldo + col];
        if (passes == 2u) {
            let un = pred[((p.rows + row) * net_rows + tok) * p.ldo + col];
            out = p.w * out + (1.0 - p.w) * un;
        }
        var eps: f32;
        var x0: f32;
        if ((flags & 8u) != 0u) {
            // Rectified flow: only the final clamp uses the bounds.
            eps = out;
            x0 = x;
        } else if ((flags & 1u) != 0u) {
            eps = out;
            if (bounded) {
                let lo = state[p.lo_off + j];
                let hi = state[p.lo_off + p.per + j];
                eps = min(max(eps, (x - p.a * hi) / p.s), (x - p.a * lo) / p.s);
            }
            x0 = (x - p.s * eps) / p.a;
        } else {
            x0 = out;
            if (bounded) {
                x0 = min(max(x0, state[p.lo_off + j]), state[p.lo_off + p.per + j]);
            }
            eps = (x - p.a * x0) / p.s;
        }
        var v: f32;
        if ((flags & 64u) != 0u) {
            // Legacy DDPM, in upstream's order: c_x (x - c_eps eps), or
            // c_x (c_x0 x + c_prev x0). Its predict_function also masks the
            // prediction (eps (1 - m), or x0 (1 - m) + x m): the same as the
            // blend below for a 0/1 mask, not for a fractional one.
            if ((flags & 1u) != 0u) {
                if (has_prior) {
                    eps = eps * (1.0 - m);
                }
                v = p.c_x * (x - p.c_eps * eps);
            } else {
                if (has_prior) {
                    x0 = x0 * (1.0 - m) + x * m;
                }
                v = p.c_x * (p.c_x0 * x + p.c_prev * x0);
            }
        } else if ((flags & 128u) != 0u) {
            // ddpm: (a_p/a_i) d + dir eps; ddim: a_p (d / a_i) + s_p eps;
            // d = x - s_i eps, as upstream (one of c_x, c_x0 is 0).
            let d = x - p.s * eps;
            v = p.c_x * d + p.c_x0 * (d / p.a);
            v = v + p.c_eps * eps;
        } else {
            v = p.c_x * x + p.c_eps * eps;
            v = v + p.c_x0 * x0;
            if (has_prev) {
                v = v + p.c_prev * state[p.prev_off + e];
            }
        }
        if (has_z) {
            v = v + p.c_z * state[p.z_off + e];
        }
        if ((flags & 4u) != 0u) {
            state[p.prev_off + e] = x0;
        }
        x = v;
    }
    if (has_prior) {
        x = x * (1.0 - m) + state[p.prior_off + e] * m;
    }
    if ((flags & 2u) != 0u && bounded) {
        x = min(max(x, state[p.lo_off + j]), state[p.lo_off + p.per + j]);
    }
    state[p.x_off + e] = x;
    if (has_inv && tok == 1u) {
        state[p.inv_off + row * p.inv_ld + seg + col] = x;
    }
    for (var h = 0u; h < passes; h++) {
        let r = h * p.rows + row;
        xin[(r * net_rows + tok) * p.ldx + col] = p.in_scale * x;
        for (var c = j; c < p.emb + z; c += p.per + z) {
            xin[r * p.ldx + p.per + c] = temb[p.t_row * p.emb + c];
        }
    }
}
