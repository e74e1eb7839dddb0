// The Params and bindings layernorm.wgsl and layernorm_sg.wgsl share (the engine
// writes one record for either): gpu/kernels.rs builds each of them as this
// file followed by its own (WGSL has no includes).

struct Params {
    rows: u32,
    d: u32,    // features
    ld: u32,   // row stride (floats) of x and y
    eps: f32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read> affine: array<f32>; // weight[d] then bias[d]
@group(0) @binding(3) var<storage, read_write> y: array<f32>;
