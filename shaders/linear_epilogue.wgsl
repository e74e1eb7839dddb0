// What linear_sg8.wgsl and linear_tiled.wgsl share: Params, the bindings
// (as linear.wgsl's, Y viewed as vec4s) and the epilogue store. gemm.rs
// builds each of them as this file followed by its own (WGSL has no
// includes); tests/shaders.rs validates them the same way.

struct Params {
    m: u32,        // rows of X and Y
    n: u32,        // output features
    k4: u32,       // padded K / 4: the row stride of W in vec4s
    ldx4: u32,     // row stride of X in vec4s
    ldy: u32,      // row stride of Y in floats
    tiles_n: u32,  // ceil(n / columns per tile)
    epilogue: u32, // 0: +bias, 1: gelu(+bias), 2: Y += (+bias), 3: mish(+bias), 4: silu(+bias)
    wg_tiles: u32, // linear_sg8.wgsl: tiles (busy subgroups) per workgroup, 1..8
    rows: u32,     // tile height: sg8 12, 24 or 32 (unless ROWS is set); tiled 64 or 16
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> w: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read> bias: array<f32>;
// Y viewed as vec4s so a row's 4 columns go out in one store; scalar
// elements are written as components. The binding must be a multiple of 16
// bytes long (Gpu::storage rounds every buffer up to 16).
@group(0) @binding(4) var<storage, read_write> y: array<vec4<f32>>;

// erf with ~1 ulp error (the polynomials of linear.wgsl), on 4 values with
// both ranges evaluated and selected, as SIMD code runs both sides anyway.
// WGSL has no erf, and nn.GELU() is the exact-erf form.
fn erf4(a: vec4<f32>) -> vec4<f32> {
    let t = abs(a);
    let s = a * a;
    var r = fma(vec4<f32>(-1.72853470e-5), t, vec4<f32>(3.83197126e-4));
    let u = fma(vec4<f32>(-3.88396438e-3), t, vec4<f32>(2.42546219e-2));
    r = fma(r, s, u);
    r = fma(r, t, vec4<f32>(-1.06777877e-1));
    r = fma(r, t, vec4<f32>(-6.34846687e-1));
    r = fma(r, t, vec4<f32>(-1.28717512e-1));
    r = fma(r, t, -t);
    r = 1.0 - exp(r);
    let big = select(r, -r, a < vec4<f32>(0.0));
    var q = vec4<f32>(-5.96761703e-4);
    q = fma(q, s, vec4<f32>(4.99119423e-3));
    q = fma(q, s, vec4<f32>(-2.67681349e-2));
    q = fma(q, s, vec4<f32>(1.12819925e-1));
    q = fma(q, s, vec4<f32>(-3.76125336e-1));
    q = fma(q, s, vec4<f32>(1.28379166e-1));
    let small = fma(q, a, a);
    return select(small, big, t > vec4<f32>(0.927734375));
}

fn gelu4(v: vec4<f32>) -> vec4<f32> {
    return 0.5 * v * (1.0 + erf4(v * 0.70710678118654752));
}

// nn.Mish x tanh(softplus(x)) = x n / (n + 2) with n = e^x (e^x + 2): no
// log or tanh to overflow; above 20 it is x in f32 (and e^x could overflow).
fn mish4(v: vec4<f32>) -> vec4<f32> {
    let e = exp(min(v, vec4<f32>(20.0)));
    let n = e * (e + 2.0);
    return select(v * n / (n + 2.0), v, v > vec4<f32>(20.0));
}

// nn.SiLU x sigmoid(x) = x / (1 + e^-x) (BESO's two-layer action head).
fn silu4(v: vec4<f32>) -> vec4<f32> {
    return v / (1.0 + exp(-v));
}

// Bias of columns col0..col0+3, clamped at the last column (those results
// are dropped).
fn bias4(col0: u32) -> vec4<f32> {
    let last = p.n - 1u;
    return vec4<f32>(
        bias[min(col0, last)],
        bias[min(col0 + 1u, last)],
        bias[min(col0 + 2u, last)],
        bias[min(col0 + 3u, last)],
    );
}

// Applies the epilogue to v = row `row`, columns col0..col0+3 of X W^T + b
// and writes what is inside Y's M x N. Paths are guarded by loop trip
// counts, not ifs: llvmpipe executes both sides of an if under a lane mask
// (a masked load or store still walks all 8 lanes), but leaves a loop at
// once when no lane is in it, so an unused path costs one check.
fn store_row(row: u32, col0: u32, v: vec4<f32>) {
    let live = row < p.m && col0 < p.n;
    var r = v;
    for (var t = u32(live && p.epilogue == 1u); t > 0u; t--) {
        r = gelu4(r);
    }
    if (p.epilogue == 3u) {
        r = mish4(r);
    }
    if (p.epilogue == 4u) {
        r = silu4(r);
    }
    let at = row * p.ldy + col0;
    // Whole vec4: n and ldy multiples of 4 (the engine's padded layout).
    let whole = live && ((p.n | p.ldy) & 3u) == 0u;
    var old = vec4<f32>(0.0);
    for (var t = u32(whole && p.epilogue == 2u); t > 0u; t--) {
        old = y[at >> 2u];
    }
    for (var t = u32(whole); t > 0u; t--) {
        y[at >> 2u] = old + r;
    }
    // Anything else element by element.
    let count = select(0u, min(4u, p.n - min(col0, p.n)), live && !whole);
    for (var j = 0u; j < count; j++) {
        let a = at + j;
        var s = r[j];
        if (p.epilogue == 2u) {
            s = y[a >> 2u][a & 3u] + s;
        }
        y[a >> 2u][a & 3u] = s;
    }
}
