// Copies the rows a network still needs into compact buffers, from two
// sources at once: y1[m] = x1[src(m)] and y2[m] = x2[src(m)] with
//   src(m) = (m / per) * stride + first + step * (m % per).
// BESO's last block uses it: only the action tokens reach the head, so the
// block's attention output and residual are narrowed to them (per = t,
// stride = tokens, first = G + 2, step = 2) before its projection and MLP.
// One invocation per element.

struct Params {
    rows: u32,   // compact rows
    width: u32,  // floats per row copied
    ld: u32,     // row stride of all four buffers (floats)
    per: u32,
    stride: u32,
    first: u32,
    step: u32,
    _pad: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x1: array<f32>;
@group(0) @binding(2) var<storage, read> x2: array<f32>;
@group(0) @binding(3) var<storage, read_write> y1: array<f32>;
@group(0) @binding(4) var<storage, read_write> y2: array<f32>;

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let id = gid.x + gid.y * nwg.x * 64u;
    if (id >= p.rows * p.width) {
        return;
    }
    let c = id % p.width;
    let m = id / p.width;
    let src = ((m / p.per) * p.stride + p.first + p.step * (m % p.per)) * p.ld + c;
    let dst = m * p.ld + c;
    y1[dst] = x1[src];
    y2[dst] = x2[src];
}
