//! Every LayerNorm kernel the adapter has (portable, subgroup, subgroup vec4)
//! against an f64 reference, at feature counts that are and are not
//! multiples of 4, row strides with padding, and row counts that leave
//! workgroups part-full. Padding past d in each output row is left as it was.

mod common;
use common::reference::uniform;
use scoreflow::gpu::kernels::{
    layernorm, layernorm_rows_per_wg, LAYERNORM_SUBGROUP, LAYERNORM_SUBGROUP_VEC4,
};
use scoreflow::gpu::{Gpu, Kernel, Recorder};

/// Uniform values in [-1, 1) plus `offset`.
fn fill(seed: u64, n: usize, offset: f32) -> Vec<f32> {
    uniform(seed, n).into_iter().map(|v| v + offset).collect()
}

#[test]
fn every_layernorm_kernel_matches_the_reference() {
    let gpu = Gpu::new().expect("adapter");
    let per_wg = layernorm_rows_per_wg(&gpu);
    let mut seen = std::collections::BTreeSet::new();
    for &(rows, d, ld) in &[
        (1usize, 4usize, 4usize),
        (11, 360, 360),
        (9, 7, 8),
        (3, 13, 20),
        (17, 240, 244),
        (70, 64, 64),
        (2, 1030, 1032),
    ] {
        // An offset mean makes the two-pass variance matter.
        let x = fill(rows as u64 * 31 + d as u64, rows * ld, 3.0);
        let affine = fill(d as u64 + 7, 2 * d, 0.5);
        let sentinel = -7.25f32;
        let y0 = vec![sentinel; rows * ld];
        let mut want = y0.clone();
        for r in 0..rows {
            let row = &x[r * ld..r * ld + d];
            let mean = row.iter().map(|&v| v as f64).sum::<f64>() / d as f64;
            let var = row.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>() / d as f64;
            let rstd = 1.0 / (var + 1e-5).sqrt();
            for i in 0..d {
                want[r * ld + i] = (((row[i] as f64 - mean) * rstd) * affine[i] as f64
                    + affine[d + i] as f64) as f32;
            }
        }
        // The portable kernel always; the adapter's subgroup pick when it has one.
        for rows_per_wg in [None, per_wg] {
            let xb = gpu.upload("x", &x);
            let ab = gpu.upload("affine", &affine);
            let yb = gpu.upload("y", &y0);
            let mut rec = Recorder::new(gpu.clone(), 1);
            rec.ensure_capacity(1);
            let bg = gpu.bind(Kernel::LayerNorm, &rec.params, &[&xb, &ab, &yb]);
            let dispatch = layernorm(0, rows, d, ld, 1e-5, rows_per_wg);
            let got = rec
                .run(
                    &[bg],
                    std::slice::from_ref(&dispatch),
                    &[(&yb, 0, (rows * ld) as u64)],
                )
                .expect("run");
            let mut worst = 0f32;
            for (i, (&g, &w)) in got.iter().zip(&want).enumerate() {
                if i % ld >= d {
                    assert_eq!(
                        g, sentinel,
                        "padding written at {i} (rows {rows}, d {d}, ld {ld})"
                    );
                } else {
                    worst = worst.max((g - w).abs());
                }
            }
            assert!(
                worst < 2e-5,
                "variant {} rows {rows} d {d} ld {ld}: max abs error {worst:e}",
                dispatch.variant
            );
            seen.insert(dispatch.variant);
        }
    }
    assert!(seen.contains(&0));
    if per_wg.is_some() {
        assert!(seen.contains(&LAYERNORM_SUBGROUP) && seen.contains(&LAYERNORM_SUBGROUP_VEC4));
    }
}

/// A linear dispatch whose tile key the adapter's GEMM family lacks is a
/// typed error naming the key, not a panic or a silent fallback; the
/// recorder stays usable afterwards.
#[test]
fn an_unknown_linear_tile_is_an_error() {
    let gpu = Gpu::new().expect("adapter");
    let mut rec = Recorder::new(gpu.clone(), 1);
    rec.ensure_capacity(1);
    let buf = gpu.upload("x", &[0.0f32; 16]);
    let bg = gpu.bind(Kernel::Linear, &rec.params, &[&buf, &buf, &buf, &buf]);
    let mut d = scoreflow::gpu::Dispatch::new(Kernel::Linear, 0, &[1, 1, 1, 1, 4, 1, 0, 1, 7], 1);
    d.variant = 7; // no family has a 7-row tile
    let err = rec
        .run(std::slice::from_ref(&bg), &[d], &[(&buf, 0, 16)])
        .expect_err("an unknown tile");
    assert!(err.to_string().contains("key 7"), "{err}");
    // A valid LayerNorm dispatch on the same recorder still runs.
    let ab = gpu.upload("affine", &[1.0f32, 1.0, 1.0, 1.0, 0.0, 0.0, 0.0, 0.0]);
    let y = gpu.upload("y", &[0.0f32; 16]);
    let bg = gpu.bind(Kernel::LayerNorm, &rec.params, &[&buf, &ab, &y]);
    let ln = layernorm(0, 1, 4, 4, 1e-5, layernorm_rows_per_wg(&gpu));
    rec.run(&[bg], &[ln], &[(&y, 0, 16)]).expect("a valid call");
}
