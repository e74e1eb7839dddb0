// @needs activations.wgsl (prepended by gpu/gemm.rs)
// Linear layer Y = epilogue(X W^T + b), W in PyTorch layout [N, K] padded to
// K4*4 columns with zeros. Each invocation computes a 4x4 output tile with
// vec4 loads along K (register blocking: the portable baseline, see
// docs/lavapipe-gemm.md). Epilogues fuse bias, an activation (activations.wgsl)
// or a residual add.

struct Params {
    m: u32,        // rows of X and Y
    n: u32,        // output features
    k4: u32,       // padded K / 4: the row stride of W in vec4s
    ldx4: u32,     // row stride of X in vec4s
    ldy: u32,      // row stride of Y in floats
    tiles_n: u32,  // ceil(n / 4)
    epilogue: u32, // see activations.wgsl; 2: Y += (+bias)
    _pad: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> w: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read> bias: array<f32>;
@group(0) @binding(4) var<storage, read_write> y: array<f32>;

fn store(row: u32, n0: u32, acc: vec4<f32>) {
    if (row >= p.m) {
        return;
    }
    let last = p.n - 1u;
    let b = vec4<f32>(bias[min(n0, last)], bias[min(n0 + 1u, last)],
                      bias[min(n0 + 2u, last)], bias[min(n0 + 3u, last)]);
    let v = activate(acc + b, p.epilogue, true);
    for (var j = 0u; j < 4u; j++) {
        let col = n0 + j;
        if (col < p.n) {
            let at = row * p.ldy + col;
            if (p.epilogue == 2u) {
                y[at] = y[at] + v[j];
            } else {
                y[at] = v[j];
            }
        }
    }
}

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let tile = gid.x + gid.y * nwg.x * 64u;
    let m0 = (tile / p.tiles_n) * 4u;
    let n0 = (tile % p.tiles_n) * 4u;
    if (m0 >= p.m) {
        return;
    }
    // Rows and columns past the edge re-read the last valid one; their
    // results are dropped in store(), so loads never leave the buffers.
    let last_m = p.m - 1u;
    let last_n = p.n - 1u;
    let x0 = m0 * p.ldx4;
    let x1 = min(m0 + 1u, last_m) * p.ldx4;
    let x2 = min(m0 + 2u, last_m) * p.ldx4;
    let x3 = min(m0 + 3u, last_m) * p.ldx4;
    let w0 = n0 * p.k4;
    let w1 = min(n0 + 1u, last_n) * p.k4;
    let w2 = min(n0 + 2u, last_n) * p.k4;
    let w3 = min(n0 + 3u, last_n) * p.k4;
    var a0 = vec4<f32>(0.0);
    var a1 = vec4<f32>(0.0);
    var a2 = vec4<f32>(0.0);
    var a3 = vec4<f32>(0.0);
    for (var k = 0u; k < p.k4; k++) {
        let xr0 = x[x0 + k];
        let xr1 = x[x1 + k];
        let xr2 = x[x2 + k];
        let xr3 = x[x3 + k];
        let wc0 = w[w0 + k];
        let wc1 = w[w1 + k];
        let wc2 = w[w2 + k];
        let wc3 = w[w3 + k];
        a0 += vec4<f32>(dot(xr0, wc0), dot(xr0, wc1), dot(xr0, wc2), dot(xr0, wc3));
        a1 += vec4<f32>(dot(xr1, wc0), dot(xr1, wc1), dot(xr1, wc2), dot(xr1, wc3));
        a2 += vec4<f32>(dot(xr2, wc0), dot(xr2, wc1), dot(xr2, wc2), dot(xr2, wc3));
        a3 += vec4<f32>(dot(xr3, wc0), dot(xr3, wc1), dot(xr3, wc2), dot(xr3, wc3));
    }
    store(m0, n0, a0);
    store(m0 + 1u, n0, a1);
    store(m0 + 2u, n0, a2);
    store(m0 + 3u, n0, a3);
}
