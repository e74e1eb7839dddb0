// @needs attention_common.wgsl (prepended by gpu/kernels.rs)
// What the 8-lane subgroup attention kernels (attention_sg8.wgsl up to 16
// tokens, attention_sg8x32.wgsl up to 32) share besides Params and bindings.

// Lanes 0..3 and 4..7 of v as two vec4s: the 8 tokens one load covers.
fn spread(v: f32) -> mat2x4<f32> {
    return mat2x4<f32>(
        vec4<f32>(subgroupBroadcast(v, 0u), subgroupBroadcast(v, 1u),
                  subgroupBroadcast(v, 2u), subgroupBroadcast(v, 3u)),
        vec4<f32>(subgroupBroadcast(v, 4u), subgroupBroadcast(v, 5u),
                  subgroupBroadcast(v, 6u), subgroupBroadcast(v, 7u)),
    );
}
