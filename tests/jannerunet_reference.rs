//! The engine's CleanDiffuser JannerUNet1d against an independent f64 CPU
//! forward (written from upstream nn_diffusion/jannerunet.py and
//! nn_condition's MLPCondition), on random models: kernel 5 and 3 (final
//! conv always 5), two and three levels, GroupNorm groups 2 to 8, the
//! condition added to the time embedding before map_emb (none, identity, a
//! two-layer MLP), positional and fourier time, int and float t, with and
//! without the condition, batch 3; and the portable kernels against the
//! adapter's fast ones. No upstream fixture covers this backbone.

mod common;
use common::reference::{map_noise, mish, random_model, Map, Rng, UnetRef};
use common::*;
use scoreflow::cd::sde::NetTime;
use scoreflow::cd::{BackboneConfig, CleanDiffuser};
use scoreflow::model::dit1d::{ConditionConfig, TimeEmbedding};
use scoreflow::model::janner_unet::{JannerClass, JannerUnet1dConfig};
use scoreflow::weights::{ModelFile, Tensor};
use std::collections::BTreeMap;

/// A model file with random weights (GroupNorm weights around 1).
fn model(cfg: &JannerUnet1dConfig, seed: u64) -> (ModelFile, BTreeMap<String, Tensor>) {
    random_model(
        BackboneConfig::Janner(cfg.clone()),
        seed,
        |name, shape, r| {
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
        },
    )
}

struct Ref<'a> {
    c: &'a JannerUnet1dConfig,
    u: UnetRef<'a>,
}

impl<'a> Ref<'a> {
    fn new(c: &'a JannerUnet1dConfig, w: &'a BTreeMap<String, Tensor>) -> Self {
        // final_conv's first conv has 5 taps whatever kernel_size is.
        let u = UnetRef {
            w,
            kernel: c.kernel_size,
            final_kernel: 5,
            block_linear: "emb_mlp.1",
            film: false,
            mids: ["mid_block1", "mid_block2"],
            resample: 3,
        };
        Ref { c, u }
    }

    /// x [horizon][in] -> [horizon][in].
    fn forward(&self, x: &[Vec<f64>], t: NetTime, cond: Option<&[f32]>) -> Vec<Vec<f64>> {
        let (c, u) = (self.c, &self.u);
        let pe = map_noise(c.timestep_emb_type, c.emb_dim, t, &|n| u.t(n));
        // The condition embedding (zeros without one) joins before map_emb.
        let cemb: Vec<f64> = match (&c.condition, cond) {
            (Some(ConditionConfig::Identity), Some(cv)) => cv.iter().map(|&v| v as f64).collect(),
            (Some(ConditionConfig::Mlp { hidden_dims, .. }), Some(cv)) => {
                let mut v: Vec<f64> = cv.iter().map(|&v| v as f64).collect();
                for i in 0..hidden_dims.len() {
                    v = u
                        .linear(&format!("condition.mlp.mlp.{i}.0"), &v)
                        .into_iter()
                        .map(|x| x.max(0.0))
                        .collect();
                }
                u.linear(&format!("condition.mlp.mlp.{}", hidden_dims.len()), &v)
            }
            _ => vec![0.0; c.emb_dim],
        };
        let pe: Vec<f64> = pe.iter().zip(&cemb).map(|(a, b)| a + b).collect();
        let h: Vec<f64> = u.linear("map_emb.0", &pe).into_iter().map(mish).collect();
        let me: Vec<f64> = u.linear("map_emb.2", &h).into_iter().map(mish).collect();
        let h: Map = (0..c.in_dim)
            .map(|a| x.iter().map(|row| row[a]).collect())
            .collect();
        let y = u.forward(h, &me, c.dim_mult.len());
        (0..c.horizon)
            .map(|p| (0..c.in_dim).map(|a| y[a][p]).collect())
            .collect()
    }
}

fn check(cfg: JannerUnet1dConfig, n: usize, seed: u64) {
    let (file, tensors) = model(&cfg, seed);
    let m = CleanDiffuser::from_file(gpu(), &file).unwrap();
    let r = Ref::new(&cfg, &tensors);
    let mut rng = Rng(seed + 7);
    let (h, a, cd) = (cfg.horizon, cfg.in_dim, cfg.cond_dim());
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
        "JannerUNet widths {:?} kernel {} horizon {} condition {:?}: max abs {worst:.2e} (outputs up to {scale:.2})",
        cfg.widths(),
        cfg.kernel_size,
        cfg.horizon,
        cfg.condition
    );
    assert!(scale > 0.05, "a degenerate output tests nothing");
    assert!(worst < 2e-5 * scale.max(1.0), "max abs error {worst:.2e}");
}

#[allow(clippy::too_many_arguments)]
fn cfg(
    in_dim: usize,
    model_dim: usize,
    emb_dim: usize,
    kernel_size: usize,
    dim_mult: &[usize],
    horizon: usize,
    time: TimeEmbedding,
    condition: Option<ConditionConfig>,
) -> JannerUnet1dConfig {
    JannerUnet1dConfig {
        class: JannerClass::JannerUNet1d,
        in_dim,
        model_dim,
        emb_dim,
        kernel_size,
        dim_mult: dim_mult.to_vec(),
        horizon,
        timestep_emb_type: time,
        condition,
    }
}

#[test]
fn jannerunet_matches_an_f64_reference() {
    use TimeEmbedding::*;
    let mlp = ConditionConfig::Mlp {
        in_dim: 3,
        hidden_dims: vec![7, 5],
        act: "ReLU".into(),
    };
    // Kernel 5, widths [3, 12, 24, 48] (3, 6, 8 groups), an MLP condition, 16 steps.
    check(
        cfg(3, 12, 10, 5, &[1, 2, 2], 16, Positional, Some(mlp)),
        3,
        1,
    );
    // Kernel 3 (final conv 5), widths [2, 8, 16], IdentityCondition, fourier, 8 steps.
    check(
        cfg(
            2,
            8,
            16,
            3,
            &[1, 2],
            8,
            Fourier,
            Some(ConditionConfig::Identity),
        ),
        3,
        2,
    );
    // Unconditional, 32 steps.
    check(cfg(4, 16, 8, 3, &[1, 2], 32, Positional, None), 2, 3);
}

#[test]
fn jannerunet_portable_kernels_match_too() {
    let c = cfg(
        3,
        12,
        10,
        5,
        &[1, 2],
        16,
        TimeEmbedding::Positional,
        Some(ConditionConfig::Identity),
    );
    let (file, _) = model(&c, 4);
    let portable =
        CleanDiffuser::from_file(scoreflow::Gpu::portable(None).unwrap(), &file).unwrap();
    let fast = CleanDiffuser::from_file(gpu(), &file).unwrap();
    let per = c.horizon * c.in_dim;
    let x: Vec<f32> = (0..2 * per)
        .map(|i| ((i * 37 % 101) as f32 / 50.0) - 1.0)
        .collect();
    let cond: Vec<f32> = (0..2 * c.cond_dim())
        .map(|i| (i as f32 * 0.37).sin())
        .collect();
    let a = portable
        .predict_at(&x, NetTime::Int(3), Some(&cond))
        .unwrap();
    let b = fast.predict_at(&x, NetTime::Int(3), Some(&cond)).unwrap();
    let d = max_abs_diff(&a, &b);
    println!("JannerUNet portable vs fast kernels: {d:.2e}");
    assert!(d < 1e-5, "{d:.2e}");
}
