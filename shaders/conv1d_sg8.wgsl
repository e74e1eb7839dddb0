// @needs conv1d_common.wgsl (prepended by gpu/kernels.rs)
// Conv1d with stride 1 and k <= 5 (TemporalUnet's k=5 pad 2 and k=1 convs)
// and ConvTranspose1d with k=4 stride 2 pad 1 (its upsampling) on adapters
// whose subgroups have exactly 8 lanes (lavapipe). Same Params and bindings
// as conv1d.wgsl, which keeps the other cases (the stride-2 downsampling).
//
// Why: on llvmpipe a storage load whose address differs per lane is a loop
// over the lanes, while subgroupBroadcast with a constant lane is nearly
// free (docs/lavapipe-gemm.md). One subgroup computes 8 output channels x 8
// positions: per input channel, lanes load the 12-value input window once
// (two loads each) and broadcast it, and each lane loads its channel's k
// taps, so 7 loads per lane feed 8 k FMAs. Sums run over ci, then the taps,
// as conv1d.wgsl.

// Input position l0 - pad + j of channel row `xrow`, zero outside [0, lin).
fn input(xrow: u32, first: i32, j: u32) -> f32 {
    let pos = first + i32(j);
    var v = 0.0;
    if (pos >= 0 && pos < i32(p.lin)) {
        v = act[xrow + u32(pos)];
    }
    return v;
}

fn taps4(v: array<f32, 12>, at: u32) -> vec4<f32> {
    return vec4<f32>(v[at], v[at + 1u], v[at + 2u], v[at + 3u]);
}

fn taps4w(v: array<f32, 24>, at: u32) -> vec4<f32> {
    return vec4<f32>(v[at], v[at + 1u], v[at + 2u], v[at + 3u]);
}

fn tap16(a: array<vec4<f32>, 4>, t: vec4<f32>, v: array<f32, 24>, kk: u32) -> array<vec4<f32>, 4> {
    return array<vec4<f32>, 4>(
        fma(t, taps4w(v, kk), a[0]),
        fma(t, taps4w(v, 4u + kk), a[1]),
        fma(t, taps4w(v, 8u + kk), a[2]),
        fma(t, taps4w(v, 12u + kk), a[3]),
    );
}

// Stride 1 with 16 positions per unit (long rows): a 20-value window in
// three loads per lane feeds 16 k FMAs, against 8 k for two loads.
fn plain16(unit: u32, lane: u32) {
    let cblocks = (p.co + 7u) / 8u;
    let lblocks = (p.lout + 15u) / 16u;
    let b = unit / (cblocks * lblocks);
    let c = ((unit / lblocks) % cblocks) * 8u + lane;
    let l0 = (unit % lblocks) * 16u;
    let cw = min(c, p.co - 1u);
    let x0 = p.in_off + (b % p.in_mod) * p.in_bs;
    let first = i32(l0) - i32(p.pad);
    var a = array<vec4<f32>, 4>(vec4<f32>(0.0), vec4<f32>(0.0), vec4<f32>(0.0), vec4<f32>(0.0));
    for (var i = 0u; i < p.ci; i++) {
        let xrow = x0 + i * p.lin;
        let xa = input(xrow, first, lane);
        let xb = input(xrow, first, 8u + lane);
        let xc = input(xrow, first, 16u + (lane & 3u));
        let v = array<f32, 24>(
            subgroupBroadcast(xa, 0u), subgroupBroadcast(xa, 1u),
            subgroupBroadcast(xa, 2u), subgroupBroadcast(xa, 3u),
            subgroupBroadcast(xa, 4u), subgroupBroadcast(xa, 5u),
            subgroupBroadcast(xa, 6u), subgroupBroadcast(xa, 7u),
            subgroupBroadcast(xb, 0u), subgroupBroadcast(xb, 1u),
            subgroupBroadcast(xb, 2u), subgroupBroadcast(xb, 3u),
            subgroupBroadcast(xb, 4u), subgroupBroadcast(xb, 5u),
            subgroupBroadcast(xb, 6u), subgroupBroadcast(xb, 7u),
            subgroupBroadcast(xc, 0u), subgroupBroadcast(xc, 1u),
            subgroupBroadcast(xc, 2u), subgroupBroadcast(xc, 3u),
            0.0, 0.0, 0.0, 0.0,
        );
        let wrow = (cw * p.ci + i) * p.k;
        // Taps unrolled with uniform guards, so every index is a constant
        // (a runtime index into v would go through scratch memory).
        if (p.k > 0u) {
            a = tap16(a, vec4<f32>(w[wrow]), v, 0u);
        }
        if (p.k > 1u) {
            a = tap16(a, vec4<f32>(w[wrow + 1u]), v, 1u);
        }
        if (p.k > 2u) {
            a = tap16(a, vec4<f32>(w[wrow + 2u]), v, 2u);
        }
        if (p.k > 3u) {
            a = tap16(a, vec4<f32>(w[wrow + 3u]), v, 3u);
        }
        if (p.k > 4u) {
            a = tap16(a, vec4<f32>(w[wrow + 4u]), v, 4u);
        }
    }
    if (c >= p.co) {
        return;
    }
    let bias = w[p.bias_off + c];
    let out = p.out_off + b * p.out_bs + c * p.lout + l0;
    for (var q = 0u; q < 4u; q++) {
        for (var j = 0u; j < 4u; j++) {
            if (l0 + 4u * q + j < p.lout) {
                act[out + 4u * q + j] = a[q][j] + bias;
            }
        }
    }
}

// ConvTranspose1d k=4 stride 2 pad 1 (weights as [co, ci, 4]): output 2m
// gathers taps 1 (input m) and 3 (input m - 1), output 2m + 1 taps 0 (input
// m + 1) and 2 (input m), each in conv1d.wgsl's tap order. The unit is 8
// channels x inputs m0..m0+7, i.e. outputs 2 m0 .. 2 m0 + 15.
fn up(unit: u32, lane: u32) {
    let cblocks = (p.co + 7u) / 8u;
    let mblocks = (p.lin + 7u) / 8u;
    let b = unit / (cblocks * mblocks);
    let c = ((unit / mblocks) % cblocks) * 8u + lane;
    let m0 = (unit % mblocks) * 8u;
    let cw = min(c, p.co - 1u);
    let x0 = p.in_off + (b % p.in_mod) * p.in_bs;
    let first = i32(m0) - 1;
    var even_lo = vec4<f32>(0.0);
    var even_hi = vec4<f32>(0.0);
    var odd_lo = vec4<f32>(0.0);
    var odd_hi = vec4<f32>(0.0);
    for (var i = 0u; i < p.ci; i++) {
        let xrow = x0 + i * p.lin;
        // v[j] = input m0 - 1 + j, j = 0..9 (zero outside the row).
        let xa = input(xrow, first, lane);
        let xb = input(xrow, first, 8u + (lane & 1u));
        let v = array<f32, 12>(
            subgroupBroadcast(xa, 0u), subgroupBroadcast(xa, 1u),
            subgroupBroadcast(xa, 2u), subgroupBroadcast(xa, 3u),
            subgroupBroadcast(xa, 4u), subgroupBroadcast(xa, 5u),
            subgroupBroadcast(xa, 6u), subgroupBroadcast(xa, 7u),
            subgroupBroadcast(xb, 0u), subgroupBroadcast(xb, 1u),
            0.0, 0.0,
        );
        let wrow = (cw * p.ci + i) * 4u;
        let t0 = vec4<f32>(w[wrow]);
        let t1 = vec4<f32>(w[wrow + 1u]);
        let t2 = vec4<f32>(w[wrow + 2u]);
        let t3 = vec4<f32>(w[wrow + 3u]);
        // Even outputs of inputs m: tap 1 on v[q + 1], then tap 3 on v[q].
        even_lo = fma(t1, taps4(v, 1u), even_lo);
        even_hi = fma(t1, taps4(v, 5u), even_hi);
        even_lo = fma(t3, taps4(v, 0u), even_lo);
        even_hi = fma(t3, taps4(v, 4u), even_hi);
        // Odd outputs: tap 0 on v[q + 2], then tap 2 on v[q + 1].
        odd_lo = fma(t0, taps4(v, 2u), odd_lo);
        odd_hi = fma(t0, taps4(v, 6u), odd_hi);
        odd_lo = fma(t2, taps4(v, 1u), odd_lo);
        odd_hi = fma(t2, taps4(v, 5u), odd_hi);
    }
    if (c >= p.co) {
        return;
    }
    let bias = w[p.bias_off + c];
    let out = p.out_off + b * p.out_bs + c * p.lout + 2u * m0;
    for (var j = 0u; j < 4u; j++) {
        if (2u * (m0 + j) < p.lout) {
            act[out + 2u * j] = even_lo[j] + bias;
        }
        if (2u * (m0 + j) + 1u < p.lout) {
            act[out + 2u * j + 1u] = odd_lo[j] + bias;
        }
        if (2u * (m0 + 4u + j) < p.lout) {
            act[out + 2u * (4u + j)] = even_hi[j] + bias;
        }
        if (2u * (m0 + 4u + j) + 1u < p.lout) {
            act[out + 2u * (4u + j) + 1u] = odd_hi[j] + bias;
        }
    }
}

@compute @workgroup_size(64)
fn main(
    @builtin(workgroup_id) wg: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(subgroup_id) sg: u32,
    @builtin(subgroup_invocation_id) lane: u32,
) {
    // One (row, 8 channels, 8 positions) unit per subgroup, 8 per workgroup.
    let unit = (wg.x + wg.y * nwg.x) * 8u + sg;
    let cblocks = (p.co + 7u) / 8u;
    // Blocks of 8 outputs (16 when wide; 8 inputs, 16 outputs when transposed).
    let width = select(8u, 16u, p.wide == 1u);
    let lblocks = (select(p.lout, p.lin, p.transposed == 1u) + width - 1u) / width;
    if (unit >= p.rows * cblocks * lblocks) {
        return;
    }
    if (p.transposed == 1u) {
        up(unit, lane);
        return;
    }
    if (p.wide == 1u) {
        plain16(unit, lane);
        return;
    }
    let b = unit / (cblocks * lblocks);
    let c = ((unit / lblocks) % cblocks) * 8u + lane;
    let l0 = (unit % lblocks) * 8u;
    let cw = min(c, p.co - 1u); // channels past co load the last one's taps
    let x0 = p.in_off + (b % p.in_mod) * p.in_bs;
    let first = i32(l0) - i32(p.pad);
    var lo = vec4<f32>(0.0);
    var hi = vec4<f32>(0.0);
    for (var i = 0u; i < p.ci; i++) {
        let xrow = x0 + i * p.lin;
        let xa = input(xrow, first, lane);
        let xb = input(xrow, first, 8u + (lane & 3u));
        let v = array<f32, 12>(
            subgroupBroadcast(xa, 0u), subgroupBroadcast(xa, 1u),
            subgroupBroadcast(xa, 2u), subgroupBroadcast(xa, 3u),
            subgroupBroadcast(xa, 4u), subgroupBroadcast(xa, 5u),
            subgroupBroadcast(xa, 6u), subgroupBroadcast(xa, 7u),
            subgroupBroadcast(xb, 0u), subgroupBroadcast(xb, 1u),
            subgroupBroadcast(xb, 2u), subgroupBroadcast(xb, 3u),
        );
        let wrow = (cw * p.ci + i) * p.k;
        // Taps unrolled with uniform guards: k is the same for every lane.
        if (p.k > 0u) {
            let t = w[wrow];
            lo = fma(vec4<f32>(t), taps4(v, 0u), lo);
            hi = fma(vec4<f32>(t), taps4(v, 4u), hi);
        }
        if (p.k > 1u) {
            let t = w[wrow + 1u];
            lo = fma(vec4<f32>(t), taps4(v, 1u), lo);
            hi = fma(vec4<f32>(t), taps4(v, 5u), hi);
        }
        if (p.k > 2u) {
            let t = w[wrow + 2u];
            lo = fma(vec4<f32>(t), taps4(v, 2u), lo);
            hi = fma(vec4<f32>(t), taps4(v, 6u), hi);
        }
        if (p.k > 3u) {
            let t = w[wrow + 3u];
            lo = fma(vec4<f32>(t), taps4(v, 3u), lo);
            hi = fma(vec4<f32>(t), taps4(v, 7u), hi);
        }
        if (p.k > 4u) {
            let t = w[wrow + 4u];
            lo = fma(vec4<f32>(t), taps4(v, 4u), lo);
            hi = fma(vec4<f32>(t), taps4(v, 8u), hi);
        }
    }
    if (c >= p.co) {
        return;
    }
    let bias = w[p.bias_off + c];
    let out = p.out_off + b * p.out_bs + c * p.lout + l0;
    for (var j = 0u; j < 4u; j++) {
        if (l0 + j < p.lout) {
            act[out + j] = lo[j] + bias;
        }
        if (l0 + 4u + j < p.lout) {
            act[out + 4u + j] = hi[j] + bias;
        }
    }
}
