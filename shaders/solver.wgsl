// One solver update: out = sum_k coef_k * slot_k over the sampler state,
// coefficients computed on the host in upstream's order. Slots are offsets
// (floats) into one state buffer; out may alias an input (same element).

struct Params {
    n: u32,
    terms: u32,
    out_off: u32,
    _pad: u32,
    offs: vec4<u32>,
    coefs: vec4<f32>,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read_write> state: array<f32>;

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let e = gid.x + gid.y * nwg.x * 64u;
    if (e >= p.n) {
        return;
    }
    var v = p.coefs.x * state[p.offs.x + e];
    if (p.terms > 1u) {
        v = v + p.coefs.y * state[p.offs.y + e];
    }
    if (p.terms > 2u) {
        v = v + p.coefs.z * state[p.offs.z + e];
    }
    if (p.terms > 3u) {
        v = v + p.coefs.w * state[p.offs.w + e];
    }
    state[p.out_off + e] = v;
}
