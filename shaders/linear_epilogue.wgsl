// @needs activations.wgsl (prepended by gpu/gemm.rs)
// What linear_sg8.wgsl and linear_tiled.wgsl share: Params, the bindings
// (as linear.wgsl's, Y viewed as vec4s) and the epilogue store. gemm.rs
// builds each of them as activations.wgsl, this file and its own (WGSL has
// no includes); tests/shaders.rs validates them the same way.

struct Params {
    m: u32,        // rows of X and Y
    n: u32,        // output features
    k4: u32,       // padded K / 4: the row stride of W in vec4s
    ldx4: u32,     // row stride of X in vec4s
    ldy: u32,      // row stride of Y in floats
    tiles_n: u32,  // ceil(n / columns per tile)
    epilogue: u32, // see activations.wgsl; 2: Y += (+bias)
    wg_tiles: u32, // linear_sg8.wgsl: tiles (busy subgroups) per workgroup, 1..8
    rows: u32,     // tile height: sg8 12, 24, 32 or 64 (unless ROWS is set); tiled 64 or 16
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> w: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read> bias: array<f32>;
// Y viewed as vec4s so a row's 4 columns go out in one store; scalar
// elements are written as components. The binding must be a multiple of 16
// bytes long (Gpu::storage rounds every buffer up to 16).
@group(0) @binding(4) var<storage, read_write> y: array<vec4<f32>>;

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
// Epilogues 5..9 are applied afterwards by finish_tile().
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

// Epilogues 5..9 (activations.wgsl's activate_rare) over the rows m0..m0+rows-1
// a tile stored, columns col0..col0+3: one loop, so the activation is
// compiled once rather than once per row store. Each value is activated
// exactly once, in place.
fn finish_tile(m0: u32, rows: u32, col0: u32) {
    let n = select(0u, min(4u, p.n - min(col0, p.n)), p.epilogue >= 5u);
    let end = min(m0 + rows, p.m);
    for (var row = m0; row < end && n > 0u; row++) {
        let at = row * p.ldy + col0;
        var v = vec4<f32>(0.0);
        for (var j = 0u; j < n; j++) {
            v[j] = y[(at + j) >> 2u][(at + j) & 3u];
        }
        v = activate_rare(v, p.epilogue, true);
        for (var j = 0u; j < n; j++) {
            y[(at + j) >> 2u][(at + j) & 3u] = v[j];
        }
    }
}
