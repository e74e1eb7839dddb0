//! The 8-lane subgroup attention kernel and its vec4 form against an f64
//! reference, causal and not, at several head sizes and token counts; the
//! two give bitwise the same result (the same fma chain per output).

mod common;
use common::reference::uniform as fill;
use scoreflow::gpu::kernels::{ATTENTION_SG8, ATTENTION_SG8_VEC4};
use scoreflow::gpu::{Dispatch, Gpu, Kernel, Recorder};

#[test]
fn vec4_attention_matches_the_scalar_kernel_bitwise() {
    let gpu = Gpu::new().expect("adapter");
    if !gpu.has_variant(Kernel::Attention, ATTENTION_SG8_VEC4) {
        eprintln!("adapter without 8-lane subgroups: skipped");
        return;
    }
    // (rows, tokens, heads, head_size, full)
    for &(rows, tokens, heads, hs, full) in &[
        (1usize, 11usize, 6usize, 60usize, 0u32),
        (3, 12, 12, 20, 0),
        (2, 16, 2, 4, 1),
        (5, 7, 3, 8, 1),
        (1, 1, 1, 4, 0),
    ] {
        let d = heads * hs;
        let (ld_qkv, ld_y) = (3 * d + 4, d + 8);
        let m = rows * tokens;
        let qkv = fill((rows * 131 + tokens * 7 + hs) as u64, m * ld_qkv);
        let scale = (1.0f64 / (hs as f64).sqrt()) as f32;
        let words = [
            rows as u32,
            tokens as u32,
            heads as u32,
            hs as u32,
            ld_qkv as u32,
            ld_y as u32,
            d as u32,
            scale.to_bits(),
            full,
        ];
        let mut outs = Vec::new();
        for variant in [ATTENTION_SG8, ATTENTION_SG8_VEC4] {
            let qb = gpu.upload("qkv", &qkv);
            let yb = gpu.upload("y", &vec![-3.5f32; m * ld_y]);
            let mut rec = Recorder::new(gpu.clone(), 1);
            rec.ensure_capacity(1);
            let bg = gpu.bind(Kernel::Attention, &rec.params, &[&qb, &yb]);
            let mut dsp = Dispatch::new(Kernel::Attention, 0, &words, (rows * heads * 8) as u64);
            dsp.variant = variant;
            outs.push(
                rec.run(&[bg], &[dsp], &[(&yb, 0, (m * ld_y * 4) as u64)])
                    .expect("run"),
            );
        }
        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        assert_eq!(
            bits(&outs[0]),
            bits(&outs[1]),
            "rows {rows} tokens {tokens} hs {hs}"
        );
        // f64 reference; padding columns keep their value.
        let mut worst = 0f64;
        for r in 0..rows {
            for h in 0..heads {
                for i in 0..tokens {
                    let q = |t: usize, c: usize| qkv[(r * tokens + t) * ld_qkv + h * hs + c] as f64;
                    let k =
                        |t: usize, c: usize| qkv[(r * tokens + t) * ld_qkv + d + h * hs + c] as f64;
                    let v = |t: usize, c: usize| {
                        qkv[(r * tokens + t) * ld_qkv + 2 * d + h * hs + c] as f64
                    };
                    let keys = if full == 1 { tokens } else { i + 1 };
                    let s: Vec<f64> = (0..keys)
                        .map(|j| (0..hs).map(|c| q(i, c) * k(j, c)).sum::<f64>() * scale as f64)
                        .collect();
                    let mx = s.iter().cloned().fold(f64::MIN, f64::max);
                    let e: Vec<f64> = s.iter().map(|x| (x - mx).exp()).collect();
                    let z: f64 = e.iter().sum();
                    for c in 0..hs {
                        let want: f64 = (0..keys).map(|j| e[j] / z * v(j, c)).sum();
                        let got = outs[1][(r * tokens + i) * ld_y + h * hs + c] as f64;
                        worst = worst.max((got - want).abs());
                    }
                }
            }
            for t in 0..tokens {
                for c in d..ld_y {
                    assert_eq!(
                        outs[1][(r * tokens + t) * ld_y + c],
                        -3.5,
                        "padding written"
                    );
                }
            }
        }
        assert!(
            worst < 1e-5,
            "rows {rows} tokens {tokens} hs {hs}: {worst:e}"
        );
    }
}
