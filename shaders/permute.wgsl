// Copies [rows, a, b] blocks between layouts, transposing the last two axes:
//   dst[dst_off + r * dst_bs + j * dst_ld + i] = src[src_off + r * src_bs + i * src_ld + j]
// for i < a, j < b. A sequence sampler's token-major rows [H, C] become a
// U-Net's channels-first [C, H] view and back (CleanDiffuser ChiUNet1d's
// permute(0, 2, 1) at its input and output). One invocation per element.

struct Params {
    rows: u32,
    a: u32,
    b: u32,
    src_off: u32,
    src_bs: u32,
    src_ld: u32,
    dst_off: u32,
    dst_bs: u32,
    dst_ld: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> src: array<f32>;
@group(0) @binding(2) var<storage, read_write> dst: array<f32>;

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let e = gid.x + gid.y * nwg.x * 64u;
    if (e >= p.rows * p.a * p.b) {
        return;
    }
    let r = e / (p.a * p.b);
    let i = (e / p.b) % p.a;
    let j = e % p.b;
    dst[p.dst_off + r * p.dst_bs + j * p.dst_ld + i] = src[p.src_off + r * p.src_bs + i * p.src_ld + j];
}
