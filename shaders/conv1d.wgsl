// @needs conv1d_common.wgsl (prepended by gpu/kernels.rs)
// Conv1d and ConvTranspose1d over channels-first rows [C, L] with fused bias
// (TemporalUnet: k=5 pad 2, k=1, k=3 stride 2 pad 1 downsample, transposed
// k=4 stride 2 pad 1 upsample). Cross-correlation, zero padding, as PyTorch.
// Tensors are views into one activation arena: element (b, c, l) of a view
// is at off + b * bs + c * L + l, so a skip concatenation is just two views
// of one buffer. Weights [co, ci, k] then bias [co] (the host transposes
// ConvTranspose1d's [ci, co, k] to this order). Each invocation computes 4
// consecutive positions of one output channel: per input channel it loads
// the k weights once and the input window (3 stride + k values) once,
// instead of k loads of each per output. Sums run over ci, then the taps.

// Window of input positions a 4-output block reads (3 * stride + k <= 12).
const WIN: u32 = 12u;

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let e = gid.x + gid.y * nwg.x * 64u;
    let blocks = (p.lout + 3u) / 4u;
    if (e >= p.rows * p.co * blocks) {
        return;
    }
    let b = e / (p.co * blocks);
    let c = (e / blocks) % p.co;
    let l0 = (e % blocks) * 4u;
    let x0 = p.in_off + (b % p.in_mod) * p.in_bs;
    let lin = i32(p.lin);
    var acc = vec4<f32>(0.0);
    if (p.transposed == 0u) {
        // Output l reads input l * stride + kk - pad.
        let first = i32(l0 * p.stride) - i32(p.pad);
        let span = min(3u * p.stride + p.k, WIN);
        let s = p.stride;
        for (var i = 0u; i < p.ci; i++) {
            let xrow = x0 + i * p.lin;
            var win: array<f32, WIN>;
            for (var j = 0u; j < span; j++) {
                let pos = first + i32(j);
                var v = 0.0;
                if (pos >= 0 && pos < lin) {
                    v = act[xrow + u32(pos)];
                }
                win[j] = v;
            }
            let wrow = (c * p.ci + i) * p.k;
            for (var kk = 0u; kk < p.k; kk++) {
                let wv = w[wrow + kk];
                // fma: the GEMM path's order (unet1d.rs), bit for bit.
                acc = fma(vec4<f32>(wv), vec4<f32>(win[kk], win[s + kk], win[2u * s + kk], win[3u * s + kk]), acc);
            }
        }
    } else {
        // Output l gathers input n where l = n * stride - pad + kk.
        for (var i = 0u; i < p.ci; i++) {
            let xrow = x0 + i * p.lin;
            let wrow = (c * p.ci + i) * p.k;
            for (var kk = 0u; kk < p.k; kk++) {
                let wv = w[wrow + kk];
                for (var j = 0u; j < 4u; j++) {
                    let q = i32(l0 + j) + i32(p.pad) - i32(kk);
                    if (q >= 0 && q % i32(p.stride) == 0) {
                        let n = q / i32(p.stride);
                        if (n < lin) {
                            acc[j] += wv * act[xrow + u32(n)];
                        }
                    }
                }
            }
        }
    }
    let bias = w[p.bias_off + c];
    let out = p.out_off + b * p.out_bs + c * p.lout;
    for (var j = 0u; j < 4u; j++) {
        if (l0 + j < p.lout) {
            act[out + l0 + j] = acc[j] + bias;
        }
    }
}
