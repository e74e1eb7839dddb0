//! The engine's CleanDiffuser ChiTransformer against an independent f64 CPU
//! forward (written from upstream nn_diffusion/chitransformer.py and
//! torch's nn.TransformerDecoderLayer with norm_first), on random models: 6,
//! 10 and 20 action tokens (both subgroup attention kernels and the
//! per-query one), 1 to 3 observation frames, head sizes 5 and 8, 1 to 3
//! layers, positional and fourier time, int and float t, with and without
//! the condition; and the portable kernels against the fast ones. No
//! upstream fixture covers this backbone.

mod common;
use common::reference::{gelu, map_noise, mish, random_model, Rng};
use common::*;
use scoreflow::cd::sde::NetTime;
use scoreflow::cd::{BackboneConfig, CleanDiffuser};
use scoreflow::model::chi_transformer::{ChiTransformerClass, ChiTransformerConfig};
use scoreflow::model::dit1d::TimeEmbedding;
use scoreflow::weights::{ModelFile, Tensor};
use std::collections::BTreeMap;

fn model(cfg: &ChiTransformerConfig, seed: u64) -> (ModelFile, BTreeMap<String, Tensor>) {
    random_model(BackboneConfig::ChiT(cfg.clone()), seed, |name, shape, r| {
        let fan_in = *shape.last().unwrap() as f32;
        let norm = shape.len() == 1 && name.contains("norm") && name.ends_with("weight")
            || name.ends_with("ln_f.weight");
        if name.ends_with("freqs") {
            3.0 * r
        } else if norm {
            1.0 + 0.3 * r
        } else if shape.len() == 1 {
            0.2 * r
        } else if name.ends_with("pos_emb") {
            0.5 * r
        } else {
            1.5 * r / fan_in.sqrt()
        }
    })
}

struct Ref<'a> {
    c: &'a ChiTransformerConfig,
    w: &'a BTreeMap<String, Tensor>,
}

impl Ref<'_> {
    fn t(&self, n: &str) -> Vec<f64> {
        let name = format!("diffusion.{n}");
        let t = self.w.get(&name).unwrap_or_else(|| panic!("{name}"));
        t.data.iter().map(|&v| v as f64).collect()
    }

    /// y = W x + b with W rows `r0..` of a [rows, k] matrix.
    fn affine(w: &[f64], b: &[f64], x: &[f64], r0: usize, n: usize) -> Vec<f64> {
        let k = x.len();
        (r0..r0 + n)
            .map(|o| b[o] + (0..k).map(|i| w[o * k + i] * x[i]).sum::<f64>())
            .collect()
    }

    fn linear(&self, name: &str, x: &[f64]) -> Vec<f64> {
        let (w, b) = (
            self.t(&format!("{name}.weight")),
            self.t(&format!("{name}.bias")),
        );
        Self::affine(&w, &b, x, 0, b.len())
    }

    fn ln(&self, name: &str, x: &[f64]) -> Vec<f64> {
        let (w, b) = (
            self.t(&format!("{name}.weight")),
            self.t(&format!("{name}.bias")),
        );
        let n = x.len() as f64;
        let mean = x.iter().sum::<f64>() / n;
        let var = x.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n;
        x.iter()
            .enumerate()
            .map(|(i, v)| (v - mean) / (var + 1e-5).sqrt() * w[i] + b[i])
            .collect()
    }

    /// Multi-head attention of queries `q` on keys / values, where query i
    /// sees keys 0..keys(i).
    fn attend(
        &self,
        q: &[Vec<f64>],
        k: &[Vec<f64>],
        v: &[Vec<f64>],
        keys: impl Fn(usize) -> usize,
    ) -> Vec<Vec<f64>> {
        let (d, heads) = (self.c.d_model, self.c.nhead);
        let hs = d / heads;
        let scale = 1.0 / (hs as f64).sqrt();
        q.iter()
            .enumerate()
            .map(|(i, qi)| {
                let mut out = vec![0.0; d];
                for h in 0..heads {
                    let r = h * hs..(h + 1) * hs;
                    let s: Vec<f64> = (0..keys(i))
                        .map(|j| {
                            qi[r.clone()]
                                .iter()
                                .zip(&k[j][r.clone()])
                                .map(|(a, b)| a * b)
                                .sum::<f64>()
                                * scale
                        })
                        .collect();
                    let m = s.iter().cloned().fold(f64::MIN, f64::max);
                    let e: Vec<f64> = s.iter().map(|x| (x - m).exp()).collect();
                    let z: f64 = e.iter().sum();
                    for (j, ej) in e.iter().enumerate() {
                        for c in r.clone() {
                            out[c] += ej / z * v[j][c];
                        }
                    }
                }
                out
            })
            .collect()
    }

    fn forward(&self, x: &[Vec<f64>], t: NetTime, obs: Option<&[f32]>) -> Vec<Vec<f64>> {
        let c = self.c;
        let d = c.d_model;
        let te = map_noise(c.timestep_emb_type, d, t, &|n| self.t(n));
        let cpe = self.t("cond_pos_emb");
        let zeros = vec![0.0f32; c.cond_dim()];
        let o = obs.unwrap_or(&zeros);
        let mut memory = vec![te];
        for f in 0..c.to {
            let frame: Vec<f64> = o[f * c.obs_dim..(f + 1) * c.obs_dim]
                .iter()
                .map(|&v| v as f64)
                .collect();
            memory.push(self.linear("obs_emb", &frame));
        }
        let memory: Vec<Vec<f64>> = memory
            .into_iter()
            .enumerate()
            .map(|(s, m)| {
                let m: Vec<f64> = m
                    .iter()
                    .enumerate()
                    .map(|(j, v)| v + cpe[s * d + j])
                    .collect();
                let h: Vec<f64> = self.linear("encoder.0", &m).into_iter().map(mish).collect();
                self.linear("encoder.2", &h)
            })
            .collect();
        let pe = self.t("pos_emb");
        let mut h: Vec<Vec<f64>> = x
            .iter()
            .enumerate()
            .map(|(i, xi)| {
                self.linear("act_emb", xi)
                    .iter()
                    .enumerate()
                    .map(|(j, v)| v + pe[i * d + j])
                    .collect()
            })
            .collect();
        let add = |h: &mut Vec<Vec<f64>>, y: Vec<Vec<f64>>| {
            for (a, b) in h.iter_mut().zip(y) {
                for (u, v) in a.iter_mut().zip(b) {
                    *u += v;
                }
            }
        };
        for l in 0..c.num_layers {
            let p = format!("decoder.layers.{l}");
            // Self-attention (causal).
            let (w, b) = (
                self.t(&format!("{p}.self_attn.in_proj_weight")),
                self.t(&format!("{p}.self_attn.in_proj_bias")),
            );
            let a: Vec<Vec<f64>> = h
                .iter()
                .map(|r| self.ln(&format!("{p}.norm1"), r))
                .collect();
            let q: Vec<Vec<f64>> = a.iter().map(|r| Self::affine(&w, &b, r, 0, d)).collect();
            let k: Vec<Vec<f64>> = a.iter().map(|r| Self::affine(&w, &b, r, d, d)).collect();
            let v: Vec<Vec<f64>> = a
                .iter()
                .map(|r| Self::affine(&w, &b, r, 2 * d, d))
                .collect();
            let sa = self.attend(&q, &k, &v, |i| i + 1);
            let y = sa
                .iter()
                .map(|r| self.linear(&format!("{p}.self_attn.out_proj"), r))
                .collect();
            add(&mut h, y);
            // Cross-attention: query i sees memory tokens s <= i + 1.
            let (w, b) = (
                self.t(&format!("{p}.multihead_attn.in_proj_weight")),
                self.t(&format!("{p}.multihead_attn.in_proj_bias")),
            );
            let a: Vec<Vec<f64>> = h
                .iter()
                .map(|r| self.ln(&format!("{p}.norm2"), r))
                .collect();
            let q: Vec<Vec<f64>> = a.iter().map(|r| Self::affine(&w, &b, r, 0, d)).collect();
            let k: Vec<Vec<f64>> = memory
                .iter()
                .map(|r| Self::affine(&w, &b, r, d, d))
                .collect();
            let v: Vec<Vec<f64>> = memory
                .iter()
                .map(|r| Self::affine(&w, &b, r, 2 * d, d))
                .collect();
            let ca = self.attend(&q, &k, &v, |i| (i + 2).min(c.to + 1));
            let y = ca
                .iter()
                .map(|r| self.linear(&format!("{p}.multihead_attn.out_proj"), r))
                .collect();
            add(&mut h, y);
            // Feed-forward.
            let y = h
                .iter()
                .map(|r| {
                    let a = self.ln(&format!("{p}.norm3"), r);
                    let f: Vec<f64> = self
                        .linear(&format!("{p}.linear1"), &a)
                        .into_iter()
                        .map(gelu)
                        .collect();
                    self.linear(&format!("{p}.linear2"), &f)
                })
                .collect();
            add(&mut h, y);
        }
        h.iter()
            .map(|r| self.linear("head", &self.ln("ln_f", r)))
            .collect()
    }
}

#[allow(clippy::too_many_arguments)]
fn cfg(
    act_dim: usize,
    obs_dim: usize,
    ta: usize,
    to: usize,
    d_model: usize,
    nhead: usize,
    num_layers: usize,
    time: TimeEmbedding,
) -> ChiTransformerConfig {
    ChiTransformerConfig {
        class: ChiTransformerClass::ChiTransformer,
        act_dim,
        obs_dim,
        ta,
        to,
        d_model,
        nhead,
        num_layers,
        timestep_emb_type: time,
    }
}

fn check(c: ChiTransformerConfig, n: usize, seed: u64) {
    let (file, tensors) = model(&c, seed);
    let m = CleanDiffuser::from_file(gpu(), &file).unwrap();
    let r = Ref { c: &c, w: &tensors };
    let mut rng = Rng(seed + 7);
    let (ta, a, cd) = (c.ta, c.act_dim, c.cond_dim());
    let per = ta * a;
    let x: Vec<f32> = (0..n * per).map(|_| rng.next()).collect();
    let obs: Vec<f32> = (0..n * cd).map(|_| rng.next()).collect();
    let (mut worst, mut scale) = (0.0f64, 0.0f64);
    for t in [NetTime::Float(0.37), NetTime::Int(17)] {
        for with_cond in [true, false] {
            let got = m.predict_at(&x, t, with_cond.then_some(&obs[..])).unwrap();
            for s in 0..n {
                let xs: Vec<Vec<f64>> = (0..ta)
                    .map(|p| (0..a).map(|j| x[s * per + p * a + j] as f64).collect())
                    .collect();
                let want = r.forward(&xs, t, with_cond.then(|| &obs[s * cd..(s + 1) * cd]));
                for p in 0..ta {
                    for j in 0..a {
                        worst = worst.max((got[s * per + p * a + j] as f64 - want[p][j]).abs());
                        scale = scale.max(want[p][j].abs());
                    }
                }
            }
        }
    }
    println!(
        "ChiTransformer Ta {} To {} d {} heads {} layers {} {:?}: max abs {worst:.2e} (outputs up to {scale:.2})",
        c.ta, c.to, c.d_model, c.nhead, c.num_layers, c.timestep_emb_type
    );
    assert!(scale > 0.05, "a degenerate output tests nothing");
    assert!(worst < 2e-5 * scale.max(1.0), "max abs error {worst:.2e}");
}

#[test]
fn chitransformer_matches_an_f64_reference() {
    use TimeEmbedding::*;
    // 10 tokens (16-token subgroup attention), head size 8, two layers.
    check(cfg(3, 5, 10, 2, 24, 3, 2, Positional), 3, 1);
    // 20 tokens (the 32-token kernel), head size 8, fourier, three frames.
    check(cfg(2, 3, 20, 3, 16, 2, 1, Fourier), 2, 2);
    // 6 tokens, head size 5, one frame, three layers.
    check(cfg(4, 2, 6, 1, 20, 4, 3, Positional), 2, 3);
    // 40 tokens: the per-query attention kernel.
    check(cfg(2, 2, 40, 2, 16, 2, 1, Positional), 1, 4);
    // The limits: 128 action tokens, 63 frames (64 memory keys).
    check(cfg(2, 2, 128, 63, 8, 2, 1, Positional), 1, 6);
}

#[test]
fn chitransformer_portable_kernels_match_too() {
    let c = cfg(3, 5, 10, 2, 24, 3, 2, TimeEmbedding::Positional);
    let (file, _) = model(&c, 5);
    let portable =
        CleanDiffuser::from_file(scoreflow::Gpu::portable(None).unwrap(), &file).unwrap();
    let fast = CleanDiffuser::from_file(gpu(), &file).unwrap();
    let per = c.ta * c.act_dim;
    let x: Vec<f32> = (0..2 * per)
        .map(|i| ((i * 37 % 101) as f32 / 50.0) - 1.0)
        .collect();
    let obs: Vec<f32> = (0..2 * c.cond_dim())
        .map(|i| (i as f32 * 0.37).sin())
        .collect();
    let a = portable
        .predict_at(&x, NetTime::Int(3), Some(&obs))
        .unwrap();
    let b = fast.predict_at(&x, NetTime::Int(3), Some(&obs)).unwrap();
    let d = max_abs_diff(&a, &b);
    println!("ChiTransformer portable vs fast kernels: {d:.2e}");
    assert!(d < 1e-5, "{d:.2e}");
}
