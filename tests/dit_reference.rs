//! The engine's CleanDiffuser DiT1d against an independent f64 CPU forward
//! (written from upstream nn_diffusion/dit.py and nn_condition: fourier
//! time MLP, MLPCondition, adaLN blocks with the replaced-residual quirk,
//! MHA, GELU-tanh, final layer), on random models whose sizes are not in
//! the fixtures: horizons past the 16-token subgroup kernel, head sizes 5
//! and 12, widths not multiples of 4, two condition layers, batch 5.

mod common;
use common::reference::{mish, random_model, Rng};
use common::*;
use scoreflow::cd::sde::NetTime;
use scoreflow::cd::{BackboneConfig, CleanDiffuser};
use scoreflow::model::dit1d::{ConditionConfig, Dit1dConfig, DitClass, TimeEmbedding};
use scoreflow::weights::{ModelFile, Tensor};
use std::collections::BTreeMap;

fn model(cfg: &Dit1dConfig, seed: u64) -> (ModelFile, BTreeMap<String, Tensor>) {
    random_model(BackboneConfig::Dit(cfg.clone()), seed, |name, shape, r| {
        let fan_in = *shape.last().unwrap() as f32;
        let scale = if name.ends_with("freqs") {
            3.0
        } else if shape.len() == 1 {
            0.2
        } else {
            1.5 / fan_in.sqrt()
        };
        r * scale
    })
}

struct Ref<'a> {
    c: &'a Dit1dConfig,
    w: &'a BTreeMap<String, Tensor>,
}

fn silu(x: f64) -> f64 {
    x / (1.0 + (-x).exp())
}

impl Ref<'_> {
    fn t(&self, n: &str) -> &[f32] {
        &self.w[n].data
    }
    fn lin(&self, name: &str, x: &[f64]) -> Vec<f64> {
        let w = self.t(&format!("{name}.weight"));
        let b = self.t(&format!("{name}.bias"));
        self.lin_wb(w, b, x)
    }
    fn lin_wb(&self, w: &[f32], b: &[f32], x: &[f64]) -> Vec<f64> {
        let k = x.len();
        (0..b.len())
            .map(|o| b[o] as f64 + (0..k).map(|i| w[o * k + i] as f64 * x[i]).sum::<f64>())
            .collect()
    }
    fn ln(x: &[f64]) -> Vec<f64> {
        let n = x.len() as f64;
        let m = x.iter().sum::<f64>() / n;
        let v = x.iter().map(|a| (a - m) * (a - m)).sum::<f64>() / n;
        x.iter().map(|a| (a - m) / (v + 1e-6).sqrt()).collect()
    }

    /// DiT1d(x [H][in], t, condition before the condition net) for one sample.
    fn forward(&self, x: &[Vec<f64>], t: NetTime, cond: Option<&[f32]>) -> Vec<Vec<f64>> {
        let c = self.c;
        let (d, h) = (c.d_model, c.horizon);
        // map_noise: fourier features in f32 as upstream, then its MLP.
        let freqs = self.t("diffusion.map_noise.freqs");
        let two_pi = (2.0 * std::f64::consts::PI) as f32;
        let mut feat = vec![0.0f64; 2 * freqs.len()];
        for (j, &f) in freqs.iter().enumerate() {
            let w = two_pi * f;
            let arg = match t {
                NetTime::Int(k) => (k * w.trunc() as i64) as f32,
                NetTime::Float(t) => t * w,
            } as f64;
            feat[j] = arg.cos();
            feat[freqs.len() + j] = arg.sin();
        }
        let hid: Vec<f64> = self
            .lin("diffusion.map_noise.mlp.0", &feat)
            .into_iter()
            .map(mish)
            .collect();
        let mut emb = self.lin("diffusion.map_noise.mlp.2", &hid);
        if let (Some(cv), Some(ConditionConfig::Mlp { hidden_dims, .. })) = (cond, &c.condition) {
            let mut v: Vec<f64> = cv.iter().map(|&a| a as f64).collect();
            for i in 0..hidden_dims.len() {
                v = self
                    .lin(&format!("condition.mlp.mlp.{i}.0"), &v)
                    .into_iter()
                    .map(|a| if a > 0.0 { a } else { 0.01 * a })
                    .collect();
            }
            let cvec = self.lin(&format!("condition.mlp.mlp.{}", hidden_dims.len()), &v);
            for (e, cc) in emb.iter_mut().zip(cvec) {
                *e += cc;
            }
        }
        let e1: Vec<f64> = self
            .lin("diffusion.map_emb.0", &emb)
            .into_iter()
            .map(mish)
            .collect();
        let semb: Vec<f64> = self
            .lin("diffusion.map_emb.2", &e1)
            .into_iter()
            .map(|a| silu(mish(a)))
            .collect();
        // x_proj + degenerate sinusoidal positions.
        let mut hs: Vec<Vec<f64>> = (0..h)
            .map(|p| {
                let mut r = self.lin("diffusion.x_proj", &x[p]);
                for (j, v) in r.iter_mut().enumerate() {
                    *v += if j == 0 {
                        (p as f64).sin()
                    } else if j < d / 2 {
                        0.0
                    } else if j == d / 2 {
                        (p as f64).cos()
                    } else {
                        1.0
                    };
                }
                r
            })
            .collect();
        let modulate = |v: &[f64], sh: &[f64], sc: &[f64]| -> Vec<f64> {
            Self::ln(v)
                .iter()
                .enumerate()
                .map(|(j, a)| a * (1.0 + sc[j]) + sh[j])
                .collect()
        };
        let heads = c.n_heads;
        let hd = d / heads;
        for i in 0..c.depth {
            let b = format!("diffusion.blocks.{i}");
            let m = self.lin(&format!("{b}.adaLN_modulation.1"), &semb);
            let ch = |k: usize| &m[k * d..(k + 1) * d];
            // The residual base is the modulated LN output (upstream's quirk).
            let hm: Vec<Vec<f64>> = hs.iter().map(|r| modulate(r, ch(0), ch(1))).collect();
            let qkv: Vec<Vec<f64>> = hm
                .iter()
                .map(|r| {
                    self.lin_wb(
                        self.t(&format!("{b}.attn.in_proj_weight")),
                        self.t(&format!("{b}.attn.in_proj_bias")),
                        r,
                    )
                })
                .collect();
            let mut att = vec![vec![0.0f64; d]; h];
            for hh in 0..heads {
                for q in 0..h {
                    let s: Vec<f64> = (0..h)
                        .map(|k| {
                            (0..hd)
                                .map(|j| qkv[q][hh * hd + j] * qkv[k][d + hh * hd + j])
                                .sum::<f64>()
                                / (hd as f64).sqrt()
                        })
                        .collect();
                    let mx = s.iter().cloned().fold(f64::MIN, f64::max);
                    let e: Vec<f64> = s.iter().map(|v| (v - mx).exp()).collect();
                    let z: f64 = e.iter().sum();
                    for j in 0..hd {
                        att[q][hh * hd + j] =
                            (0..h).map(|k| e[k] / z * qkv[k][2 * d + hh * hd + j]).sum();
                    }
                }
            }
            hs = (0..h)
                .map(|p| {
                    let o = self.lin(&format!("{b}.attn.out_proj"), &att[p]);
                    (0..d).map(|j| hm[p][j] + ch(2)[j] * o[j]).collect()
                })
                .collect();
            hs = hs
                .iter()
                .map(|r| {
                    let z = modulate(r, ch(3), ch(4));
                    let inner: Vec<f64> = self
                        .lin(&format!("{b}.mlp.0"), &z)
                        .into_iter()
                        .map(|a| {
                            let k = (2.0 / std::f64::consts::PI).sqrt();
                            0.5 * a * (1.0 + (k * (a + 0.044715 * a * a * a)).tanh())
                        })
                        .collect();
                    let y = self.lin(&format!("{b}.mlp.3"), &inner);
                    (0..d).map(|j| r[j] + ch(5)[j] * y[j]).collect()
                })
                .collect();
        }
        let m = self.lin("diffusion.final_layer.adaLN_modulation.1", &semb);
        hs.iter()
            .map(|r| {
                let z = modulate(r, &m[..d], &m[d..]);
                self.lin("diffusion.final_layer.linear", &z)
            })
            .collect()
    }
}

fn check(cfg: Dit1dConfig, n: usize, seed: u64) {
    let (file, tensors) = model(&cfg, seed);
    let m = CleanDiffuser::from_file(gpu(), &file).unwrap();
    let r = Ref {
        c: &cfg,
        w: &tensors,
    };
    let mut rng = Rng(seed + 7);
    let per = cfg.horizon * cfg.in_dim;
    let x: Vec<f32> = (0..n * per).map(|_| rng.next()).collect();
    let cd = cfg.cond_dim();
    let cond: Vec<f32> = (0..n * cd).map(|_| rng.next()).collect();
    let mut worst = 0.0f64;
    for t in [NetTime::Float(0.37), NetTime::Int(17)] {
        for with_cond in [true, false] {
            let got = m.predict_at(&x, t, with_cond.then_some(&cond[..])).unwrap();
            for s in 0..n {
                let xs: Vec<Vec<f64>> = (0..cfg.horizon)
                    .map(|p| {
                        (0..cfg.in_dim)
                            .map(|j| x[s * per + p * cfg.in_dim + j] as f64)
                            .collect()
                    })
                    .collect();
                let want = r.forward(&xs, t, with_cond.then(|| &cond[s * cd..(s + 1) * cd]));
                for p in 0..cfg.horizon {
                    for j in 0..cfg.in_dim {
                        let g = got[s * per + p * cfg.in_dim + j] as f64;
                        worst = worst.max((g - want[p][j]).abs());
                    }
                }
            }
        }
    }
    println!(
        "DiT d {} heads {} horizon {} in {} depth {}: max abs {worst:.2e}",
        cfg.d_model, cfg.n_heads, cfg.horizon, cfg.in_dim, cfg.depth
    );
    assert!(worst < 2e-5, "max abs error {worst:.2e}");
}

fn cfg(d_model: usize, n_heads: usize, horizon: usize, in_dim: usize) -> Dit1dConfig {
    Dit1dConfig {
        class: DitClass::DiT1d,
        in_dim,
        emb_dim: 24,
        d_model,
        n_heads,
        depth: 2,
        horizon,
        timestep_emb_type: TimeEmbedding::Fourier,
        condition: Some(ConditionConfig::Mlp {
            in_dim: 3,
            hidden_dims: vec![10, 7],
            act: "LeakyReLU".into(),
        }),
    }
}

#[test]
fn dit1d_matches_an_f64_reference_at_unusual_sizes() {
    // 20 and 32 tokens: the 32-token subgroup attention on lavapipe; 40
    // tokens: the per-query kernel.
    check(cfg(36, 3, 20, 3), 5, 1);
    check(cfg(24, 2, 32, 2), 2, 4);
    check(cfg(16, 2, 40, 2), 2, 5);
    // 7 tokens, head size 5, widths not multiples of 4.
    check(cfg(30, 6, 7, 7), 3, 2);
    // A fourier embedding 10 wide: 1 frequency, 2 features, as upstream
    // builds it (width % 8 < 4).
    check(
        Dit1dConfig {
            emb_dim: 10,
            ..cfg(16, 2, 4, 3)
        },
        2,
        3,
    );
}

#[test]
fn dit1d_portable_kernels_match_too() {
    // 7 tokens (16-token subgroup attention) and 27 (32-token one).
    portable_matches(cfg(30, 6, 7, 7), 3);
    portable_matches(cfg(24, 4, 27, 7), 6);
}

fn portable_matches(c: Dit1dConfig, seed: u64) {
    let gpu = scoreflow::Gpu::portable(None).unwrap();
    let (file, _) = model(&c, seed);
    let m = CleanDiffuser::from_file(gpu, &file).unwrap();
    let fast = CleanDiffuser::from_file(common::gpu(), &file).unwrap();
    let per = c.horizon * c.in_dim;
    let x: Vec<f32> = (0..2 * per)
        .map(|i| ((i * 37 % 101) as f32 / 50.0) - 1.0)
        .collect();
    let cond = [0.3f32, -0.2, 0.9, 0.1, 0.5, -0.7];
    let a = m.predict_at(&x, NetTime::Float(0.6), Some(&cond)).unwrap();
    let b = fast
        .predict_at(&x, NetTime::Float(0.6), Some(&cond))
        .unwrap();
    let d = max_abs_diff(&a, &b);
    println!("horizon {}: portable vs fast kernels: {d:.2e}", c.horizon);
    assert!(d < 1e-5, "{d:.2e}");
}
