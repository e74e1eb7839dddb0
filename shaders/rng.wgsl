// Standard normal draws from Philox4x32-10 (Salmon et al., SC'11) keyed by
// the seed, counted by (element in row, global batch row, draw): a row's
// noise does not depend on the batch size or the chunking. Box-Muller turns
// two 24-bit uniforms into one normal.

struct Params {
    n: u32,        // elements to write
    per_row: u32,  // elements per batch row
    row0: u32,     // global batch row of element 0
    draw: u32,     // which draw (step and purpose) this is
    seed_lo: u32,
    seed_hi: u32,
    out_off: u32,
    scale: f32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read_write> state: array<f32>;

// High 32 bits of a 32x32-bit product, from 16-bit halves (WGSL has no u64).
fn mulhi(a: u32, b: u32) -> u32 {
    let al = a & 0xffffu;
    let ah = a >> 16u;
    let bl = b & 0xffffu;
    let bh = b >> 16u;
    let ll = al * bl;
    let hl = ah * bl;
    let lh = al * bh;
    let hh = ah * bh;
    let cross = (ll >> 16u) + (hl & 0xffffu) + lh;
    return hh + (hl >> 16u) + (cross >> 16u);
}

fn philox(counter: vec4<u32>, key: vec2<u32>) -> vec4<u32> {
    var c = counter;
    var k = key;
    for (var round = 0u; round < 10u; round++) {
        let hi0 = mulhi(0xD2511F53u, c.x);
        let lo0 = 0xD2511F53u * c.x;
        let hi1 = mulhi(0xCD9E8D57u, c.z);
        let lo1 = 0xCD9E8D57u * c.z;
        c = vec4<u32>(hi1 ^ c.y ^ k.x, lo1, hi0 ^ c.w ^ k.y, lo0);
        k = k + vec2<u32>(0x9E3779B9u, 0xBB67AE85u);
    }
    return c;
}

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let e = gid.x + gid.y * nwg.x * 64u;
    if (e >= p.n) {
        return;
    }
    let row = p.row0 + e / p.per_row;
    let r = philox(vec4<u32>(e % p.per_row, row, p.draw, 0u), vec2<u32>(p.seed_lo, p.seed_hi));
    let u1 = (f32(r.x >> 8u) + 1.0) * 5.9604645e-8; // (0, 1]
    let u2 = f32(r.y >> 8u) * 5.9604645e-8;         // [0, 1)
    let z = sqrt(-2.0 * log(u1)) * cos(6.2831853 * u2);
    state[p.out_off + e] = z * p.scale;
}
