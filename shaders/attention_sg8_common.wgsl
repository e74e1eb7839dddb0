// What the 8-lane subgroup attention kernels (attention_sg8.wgsl and its
// vec4 form attention_sg8v4.wgsl up to 16 tokens, attention_sg8x32.wgsl up
// to 32) share besides Params and bindings: no bindings of its own.

// Lanes 0..3 and 4..7 of v as two vec4s: the 8 tokens one load covers.
fn spread(v: f32) -> mat2x4<f32> {
    return mat2x4<f32>(
        vec4<f32>(subgroupBroadcast(v, 0u), subgroupBroadcast(v, 1u),
                  subgroupBroadcast(v, 2u), subgroupBroadcast(v, 3u)),
        vec4<f32>(subgroupBroadcast(v, 4u), subgroupBroadcast(v, 5u),
                  subgroupBroadcast(v, 6u), subgroupBroadcast(v, 7u)),
    );
}

// Masked softmax of a query's scores over keys 0..15 (key j counts when
// j < keys): exp(s - max) / sum, masked keys exactly 0.
fn softmax(s: array<vec4<f32>, 4>, keys: u32) -> array<vec4<f32>, 4> {
    let base = vec4<u32>(0u, 1u, 2u, 3u);
    var m = -3.4028235e38;
    for (var g = 0u; g < 4u; g++) {
        let keep = base + 4u * g < vec4<u32>(keys);
        let v = select(vec4<f32>(-3.4028235e38), s[g], keep);
        m = max(m, max(max(v.x, v.y), max(v.z, v.w)));
    }
    var e: array<vec4<f32>, 4>;
    var sum = 0.0;
    for (var g = 0u; g < 4u; g++) {
        let keep = base + 4u * g < vec4<u32>(keys);
        e[g] = select(vec4<f32>(0.0), exp(s[g] - m), keep);
        sum += e[g].x;
        sum += e[g].y;
        sum += e[g].z;
        sum += e[g].w;
    }
    for (var g = 0u; g < 4u; g++) {
        e[g] = e[g] / sum;
    }
    return e;
}
