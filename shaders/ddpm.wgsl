// One reverse DDPM step of GaussianInvDynDiffusion.p_sample, in upstream's
// order of f32 operations, then inpainting of horizon position 0:
//   eps  = eps_u + w (eps_c - eps_u)        (one pass: eps = eps_c)
//   x0   = clamp(sqrt_recip x - sqrt_recipm1 eps, -1, 1)
//   mean = coef1 x0 + coef2 x
//   x'   = mean + noise_std (0.5 z)         (noise_std = 0 at t = 0)
// mode 0 starts the chain instead: x = 0.5 z. State is channels-first
// [B, O, H] in the activation arena; z is a standard-normal draw there.

struct Params {
    n: u32,         // B * O * H
    per_row: u32,   // O * H
    h: u32,
    obs: u32,       // O
    batch: u32,     // B: the unconditional eps rows follow the conditional ones
    passes: u32,
    mode: u32,      // 0 init, 1 step
    x_off: u32,
    eps_off: u32,
    noise_off: u32,
    cond_off: u32,  // [B, O]: the current state, imposed at position 0
    chain_off: u32, // 0xffffffff: do not record the step
    w: f32,
    sqrt_recip: f32,
    sqrt_recipm1: f32,
    coef1: f32,
    coef2: f32,
    noise_std: f32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read_write> act: array<f32>;

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let e = gid.x + gid.y * nwg.x * 64u;
    // gid.z is 0 (grids are 2D). Mixing it into every value a branch tests
    // hides them from lavapipe's uniform inlining (Mesa 22.3): when the
    // first dispatch's values drop most of the code, it compiles such a copy
    // again at every bind.
    let mode = p.mode + gid.z;
    let passes = p.passes + gid.z;
    let chain_off = p.chain_off | gid.z;
    if (e >= p.n) {
        return;
    }
    let b = e / p.per_row;
    let r = e % p.per_row;
    let half_z = 0.5 * act[p.noise_off + e];
    var v: f32;
    if (mode == 0u) {
        v = half_z;
    } else {
        let x = act[p.x_off + e];
        let ec = act[p.eps_off + e];
        var eps = ec;
        if (passes == 2u) {
            let eu = act[p.eps_off + p.batch * p.per_row + e];
            eps = eu + p.w * (ec - eu);
        }
        // Two products and a difference, as torch: at t = N-1 both are ~1e3 x.
        let a = p.sqrt_recip * x;
        let c = p.sqrt_recipm1 * eps;
        let x0 = clamp(a - c, -1.0, 1.0);
        let m1 = p.coef1 * x0;
        let m2 = p.coef2 * x;
        v = (m1 + m2) + p.noise_std * half_z;
    }
    if (r % p.h == 0u) {
        v = act[p.cond_off + b * p.obs + r / p.h];
    }
    act[p.x_off + e] = v;
    if (chain_off != 0xffffffffu) {
        act[p.chain_off + e] = v;
    }
}
