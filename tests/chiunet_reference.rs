//! The engine's CleanDiffuser ChiUNet1d against an independent f64 CPU
//! forward (written from upstream nn_diffusion/chiunet.py and jannerunet.py's
//! Downsample1d / Upsample1d), on random models whose sizes are not in the
//! fixtures: kernel 5 and 3, two and four levels, widths whose GroupNorm
//! group counts are 2, 3, 4, 6 and 8, emb_dim not a multiple of 4, FiLM and
//! additive conditioning, positional and fourier time, int and float t,
//! with and without the condition, batch 3; convolutions as im2col + GEMM
//! (wide ones, and narrow ones at enough rows); and the portable kernels
//! against the adapter's fast ones.

mod common;
use common::reference::{map_noise, mish, random_model, Map, Rng, UnetRef};
use common::*;
use scoreflow::cd::sde::NetTime;
use scoreflow::cd::{BackboneConfig, CleanDiffuser};
use scoreflow::model::chi_unet::{ChiClass, ChiUnet1dConfig};
use scoreflow::model::dit1d::TimeEmbedding;
use scoreflow::weights::{ModelFile, Tensor};
use std::collections::BTreeMap;

/// A model file with random weights (GroupNorm weights around 1).
fn model(cfg: &ChiUnet1dConfig, seed: u64) -> (ModelFile, BTreeMap<String, Tensor>) {
    random_model(BackboneConfig::Chi(cfg.clone()), seed, |name, shape, r| {
        let fan_in: usize = shape[1..].iter().product::<usize>().max(1);
        if name.ends_with("freqs") {
            3.0 * r
        } else if name.ends_with(".1.weight") && shape.len() == 1 {
            1.0 + 0.3 * r
        } else if shape.len() == 1 {
            0.2 * r
        } else {
            1.5 * r / (fan_in as f32).sqrt()
        }
    })
}

struct Ref<'a> {
    c: &'a ChiUnet1dConfig,
    u: UnetRef<'a>,
}

impl<'a> Ref<'a> {
    fn new(c: &'a ChiUnet1dConfig, w: &'a BTreeMap<String, Tensor>) -> Self {
        let u = UnetRef {
            w,
            kernel: c.kernel_size,
            final_kernel: c.kernel_size,
            block_linear: "cond_encoder.1",
            film: c.cond_predict_scale,
            mids: ["mids.0", "mids.1"],
            resample: 2,
        };
        Ref { c, u }
    }

    /// x [horizon][act] -> [horizon][act].
    fn forward(&self, x: &[Vec<f64>], t: NetTime, cond: Option<&[f32]>) -> Vec<Vec<f64>> {
        let (c, u) = (self.c, &self.u);
        let pe = map_noise(c.timestep_emb_type, c.emb_dim, t, &|n| u.t(n));
        let h: Vec<f64> = u.linear("map_emb.0", &pe).into_iter().map(mish).collect();
        let mut emb = u.linear("map_emb.2", &h);
        let zeros = vec![0.0f32; c.cond_dim()];
        let cv: Vec<f64> = cond.unwrap_or(&zeros).iter().map(|&v| v as f64).collect();
        emb.extend(u.linear("global_cond_encoder", &cv));
        let me: Vec<f64> = emb.into_iter().map(mish).collect();
        let h: Map = (0..c.act_dim)
            .map(|a| x.iter().map(|row| row[a]).collect())
            .collect();
        let y = u.forward(h, &me, c.dim_mult.len());
        (0..c.horizon)
            .map(|p| (0..c.act_dim).map(|a| y[a][p]).collect())
            .collect()
    }
}

fn check(cfg: ChiUnet1dConfig, n: usize, seed: u64) {
    let (file, tensors) = model(&cfg, seed);
    let m = CleanDiffuser::from_file(gpu(), &file).unwrap();
    let r = Ref::new(&cfg, &tensors);
    let mut rng = Rng(seed + 7);
    let (h, a, cd) = (cfg.horizon, cfg.act_dim, cfg.cond_dim());
    let per = h * a;
    let x: Vec<f32> = (0..n * per).map(|_| rng.next()).collect();
    let cond: Vec<f32> = (0..n * cd).map(|_| rng.next()).collect();
    let mut worst = 0.0f64;
    let mut scale = 0.0f64;
    for t in [NetTime::Float(0.37), NetTime::Int(17)] {
        for with_cond in [true, false] {
            let got = m.predict_at(&x, t, with_cond.then_some(&cond[..])).unwrap();
            for s in 0..n {
                let xs: Vec<Vec<f64>> = (0..h)
                    .map(|p| (0..a).map(|j| x[s * per + p * a + j] as f64).collect())
                    .collect();
                let want = r.forward(&xs, t, with_cond.then(|| &cond[s * cd..(s + 1) * cd]));
                for p in 0..h {
                    for j in 0..a {
                        let g = got[s * per + p * a + j] as f64;
                        worst = worst.max((g - want[p][j]).abs());
                        scale = scale.max(want[p][j].abs());
                    }
                }
            }
        }
    }
    println!(
        "ChiUNet widths {:?} kernel {} horizon {} film {}: max abs {worst:.2e} (outputs up to {scale:.2})",
        cfg.widths(),
        cfg.kernel_size,
        cfg.horizon,
        cfg.cond_predict_scale
    );
    assert!(scale > 0.05, "a degenerate output tests nothing");
    assert!(worst < 2e-5 * scale.max(1.0), "max abs error {worst:.2e}");
}

#[allow(clippy::too_many_arguments)]
fn cfg(
    act_dim: usize,
    obs_dim: usize,
    to: usize,
    model_dim: usize,
    emb_dim: usize,
    kernel_size: usize,
    film: bool,
    dim_mult: &[usize],
    horizon: usize,
    time: TimeEmbedding,
) -> ChiUnet1dConfig {
    ChiUnet1dConfig {
        class: ChiClass::ChiUNet1d,
        act_dim,
        obs_dim,
        to,
        model_dim,
        emb_dim,
        kernel_size,
        cond_predict_scale: film,
        dim_mult: dim_mult.to_vec(),
        horizon,
        timestep_emb_type: time,
    }
}

#[test]
fn chiunet_matches_an_f64_reference_at_unusual_sizes() {
    use TimeEmbedding::*;
    // Kernel 5, widths [3, 12, 24] (3 and 6 groups), emb 10, 16 actions.
    check(cfg(3, 5, 3, 12, 10, 5, true, &[1, 2], 16, Positional), 3, 1);
    // Four levels (widths [2, 8, 16, 32, 64]: 2, 4, 8, 8 groups), additive
    // conditioning, fourier time, 8 actions (lengths 8, 4, 2, 1).
    check(
        cfg(2, 4, 1, 8, 16, 3, false, &[1, 2, 2, 2], 8, Fourier),
        3,
        2,
    );
    // One level: no down or up path at all; 32 actions.
    check(cfg(4, 3, 2, 16, 8, 3, true, &[1], 32, Positional), 2, 3);
    // The GEMM convolutions (im2col + GEMM): widths [2, 96, 384], so the
    // 384-wide convs are wide (GEMM only) and the rest narrow; batch 9 puts
    // the 16-position level's narrow convs on the GEMM (144 rows) and
    // leaves the 8-position level's direct (72).
    check(gemm_cfg(), 9, 5);
}

fn gemm_cfg() -> ChiUnet1dConfig {
    cfg(
        2,
        4,
        2,
        96,
        16,
        5,
        true,
        &[1, 4],
        16,
        TimeEmbedding::Positional,
    )
}

#[test]
fn convolutions_take_the_gemm_by_width_and_rows() {
    use scoreflow::cd::CdRequest;
    let c = gemm_cfg();
    let (file, _) = model(&c, 6);
    let m = CleanDiffuser::from_file(gpu(), &file).unwrap();
    let sample = |n: usize| {
        let cond: Vec<f32> = (0..n * c.cond_dim())
            .map(|i| (i as f32 * 0.3).sin())
            .collect();
        m.sample(&CdRequest {
            condition: &cond,
            n,
            seed: 1,
            ..Default::default()
        })
        .unwrap()
    };
    let (one, nine, many) = (sample(1), sample(9), sample(16));
    let per_eval = |o: &scoreflow::cd::CdOutput| o.stats.network_dispatches / o.stats.evals;
    let (d1, d9, d16) = (per_eval(&one), per_eval(&nine), per_eval(&many));
    // A conv on the GEMM is 3 dispatches (im2col, GEMM, permute), a direct
    // one 1: more rows move more convs onto the GEMM. The portable GEMM
    // family (GL) sums in another order, so there narrow convs stay direct.
    if gpu().gemm.family() == scoreflow::gpu::gemm::LinearFamily::Portable {
        assert!(d1 == d9 && d9 == d16, "{d1} {d9} {d16}");
    } else {
        assert!(d1 < d9 && d9 < d16, "{d1} {d9} {d16}");
    }
    // Both paths sum in one order: row 0 is bitwise the same at batch 1
    // (direct) and 16 (GEMM).
    assert_eq!(one.x0, many.x0[..c.per()]);
}

#[test]
fn chiunet_portable_kernels_match_too() {
    portable_matches(gemm_cfg(), 9);
    let c = cfg(
        3,
        5,
        3,
        12,
        10,
        5,
        true,
        &[1, 2],
        16,
        TimeEmbedding::Positional,
    );
    portable_matches(c, 2);
}

/// The portable kernels (and GEMM family) against the adapter's fast ones.
fn portable_matches(c: ChiUnet1dConfig, n: usize) {
    let (file, _) = model(&c, 4);
    let portable =
        CleanDiffuser::from_file(scoreflow::Gpu::portable(None).unwrap(), &file).unwrap();
    let fast = CleanDiffuser::from_file(gpu(), &file).unwrap();
    let per = c.horizon * c.act_dim;
    let x: Vec<f32> = (0..n * per)
        .map(|i| ((i * 37 % 101) as f32 / 50.0) - 1.0)
        .collect();
    let cond: Vec<f32> = (0..n * c.cond_dim())
        .map(|i| (i as f32 * 0.37).sin())
        .collect();
    let a = portable
        .predict_at(&x, NetTime::Int(3), Some(&cond))
        .unwrap();
    let b = fast.predict_at(&x, NetTime::Int(3), Some(&cond)).unwrap();
    let d = max_abs_diff(&a, &b);
    println!("ChiUNet portable vs fast kernels: {d:.2e}");
    assert!(d < 1e-5, "{d:.2e}");
}
