// The Params and bindings attention.wgsl and attention_sg8.wgsl share (the engine
// writes one record for either): gpu/kernels.rs builds each of them as this
// file followed by its own (WGSL has no includes).

struct Params {
    rows: u32,
    tokens: u32,
    heads: u32,
    head_size: u32,
    ld_qkv: u32, // row stride of qkv (floats); q at 0, k at d, v at 2d
    ld_y: u32,
    d: u32,
    scale: f32,  // f32(1/sqrt(head_size)), applied after the dot product as upstream
    full: u32,   // 0: causal (query i sees keys j <= i, BESO); 1: every key (DiT)
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> qkv: array<f32>;
@group(0) @binding(2) var<storage, read_write> y: array<f32>;
