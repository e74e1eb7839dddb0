// Conv1d and ConvTranspose1d over channels-first rows [C, L] with fused bias
// (TemporalUnet: k=5 pad 2, k=1, k=3 stride 2 pad 1 downsample, transposed
// k=4 stride 2 pad 1 upsample). Cross-correlation, zero padding, as PyTorch.
// Tensors are views into one activation arena: element (b, c, l) of a view
// is at off + b * bs + c * L + l, so a skip concatenation is just two views
// of one buffer. Weights [co, ci, k] then bias [co] (the host transposes
// ConvTranspose1d's [ci, co, k] to this order). One output per invocation.

struct Params {
    rows: u32,      // batch rows
    ci: u32,
    co: u32,
    lin: u32,
    lout: u32,
    k: u32,
    stride: u32,
    pad: u32,
    transposed: u32, // 1: ConvTranspose1d (output j gathers input n with j = n*stride - pad + kk)
    in_off: u32,
    in_bs: u32,
    in_mod: u32,     // input row = b % in_mod (both CFG halves read one x)
    out_off: u32,
    out_bs: u32,
    bias_off: u32,   // where the bias starts in w
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> w: array<f32>;
@group(0) @binding(2) var<storage, read_write> act: array<f32>;

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let e = gid.x + gid.y * nwg.x * 64u;
    if (e >= p.rows * p.co * p.lout) {
        return;
    }
    let b = e / (p.co * p.lout);
    let c = (e / p.lout) % p.co;
    let l = e % p.lout;
    let x0 = p.in_off + (b % p.in_mod) * p.in_bs;
    let lin = i32(p.lin);
    var acc = 0.0;
    for (var i = 0u; i < p.ci; i++) {
        let wrow = (c * p.ci + i) * p.k;
        let xrow = x0 + i * p.lin;
        for (var kk = 0u; kk < p.k; kk++) {
            var pos: i32;
            if (p.transposed == 1u) {
                let q = i32(l) + i32(p.pad) - i32(kk);
                if (q < 0 || q % i32(p.stride) != 0) {
                    continue;
                }
                pos = q / i32(p.stride);
            } else {
                pos = i32(l * p.stride + kk) - i32(p.pad);
            }
            if (pos >= 0 && pos < lin) {
                acc += w[wrow + kk] * act[xrow + u32(pos)];
            }
        }
    }
    act[p.out_off + b * p.out_bs + c * p.lout + l] = acc + w[p.bias_off + c];
}
