// The Params and bindings conv1d.wgsl and conv1d_sg8.wgsl share (the engine
// writes one record for either): gpu/kernels.rs builds each of them as this
// file followed by its own (WGSL has no includes).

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
    wide: u32,       // conv1d_sg8.wgsl, stride 1: 16 positions per unit instead of 8
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> w: array<f32>;
@group(0) @binding(2) var<storage, read_write> act: array<f32>;
