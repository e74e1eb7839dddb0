// Conv1d as a GEMM (src/model/unet1d.rs): the im2col rows of a
// channels-first input. Row (r, l) of `cols` holds, at column c k + j, input
// channel c at position l stride + j - pad (zero outside the input row, and
// in the padding columns past ci k), so `cols` W^T with W viewed as
// [co, ci k], upstream's own weight layout, is the convolution. The GEMM
// kernels reach far higher FLOP rates than a direct convolution can (each W
// load feeds a whole tile of rows), which pays for writing k copies of x.
// One invocation per 4 columns.

struct Params {
    rows: u32,
    ci: u32,
    lin: u32,
    lout: u32,
    k: u32,
    stride: u32,
    pad: u32,
    in_off: u32,
    in_bs: u32,
    in_mod: u32, // input row = r % in_mod (both CFG halves read one x)
    ld4: u32,    // row stride of `cols` in vec4s: ceil(ci k / 4)
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> act: array<f32>;
@group(0) @binding(2) var<storage, read_write> cols: array<vec4<f32>>;

fn tap(x0: u32, l: u32, col: u32) -> f32 {
    let c = col / p.k;
    let pos = i32(l * p.stride + col % p.k) - i32(p.pad);
    var v = 0.0;
    if (c < p.ci && pos >= 0 && pos < i32(p.lin)) {
        v = act[x0 + c * p.lin + u32(pos)];
    }
    return v;
}

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let e = gid.x + gid.y * nwg.x * 64u;
    if (e >= p.rows * p.lout * p.ld4) {
        return;
    }
    let col = (e % p.ld4) * 4u;
    let rl = e / p.ld4;
    let l = rl % p.lout;
    let x0 = p.in_off + ((rl / p.lout) % p.in_mod) * p.in_bs;
    cols[e] = vec4<f32>(tap(x0, l, col), tap(x0, l, col + 1u), tap(x0, l, col + 2u), tap(x0, l, col + 3u));
}
