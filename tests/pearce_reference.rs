//! The engine's CleanDiffuser PearceMlp + PearceObsCondition against an
//! independent f64 CPU forward (written from upstream pearcemlp.py and
//! pearce_obs_condition.py) on random models whose sizes are not in the
//! fixtures: hidden widths with 5 and 8 GroupNorm groups of odd sizes,
//! emb_dim not a multiple of 4, To 3, positional and fourier time, int and
//! float t, with and without the condition, batch 4.

mod common;
use common::reference::{gelu, map_noise, random_model, Rng};
use common::*;
use scoreflow::cd::sde::NetTime;
use scoreflow::cd::{BackboneConfig, CleanDiffuser};
use scoreflow::model::dit1d::TimeEmbedding;
use scoreflow::model::pearce_mlp::{PearceClass, PearceMlpConfig};
use scoreflow::weights::{ModelFile, Tensor};
use std::collections::BTreeMap;

fn model(cfg: &PearceMlpConfig, seed: u64) -> (ModelFile, BTreeMap<String, Tensor>) {
    random_model(
        BackboneConfig::Pearce(cfg.clone()),
        seed,
        |name, shape, r| {
            let fan_in = shape[1..].iter().product::<usize>().max(1) as f32;
            if name.ends_with("freqs") {
                3.0 * r
            } else if name.ends_with("model.1.weight") {
                1.0 + 0.3 * r
            } else if shape.len() == 1 {
                0.2 * r
            } else {
                1.5 * r / fan_in.sqrt()
            }
        },
    )
}

fn leaky(x: f64) -> f64 {
    if x >= 0.0 {
        x
    } else {
        0.01 * x
    }
}
struct Ref<'a> {
    c: &'a PearceMlpConfig,
    w: &'a BTreeMap<String, Tensor>,
}

impl Ref<'_> {
    fn t(&self, n: &str) -> Vec<f64> {
        let t = self.w.get(n).unwrap_or_else(|| panic!("{n}"));
        t.data.iter().map(|&v| v as f64).collect()
    }

    fn linear(&self, name: &str, x: &[f64]) -> Vec<f64> {
        let (w, b) = (
            self.t(&format!("{name}.weight")),
            self.t(&format!("{name}.bias")),
        );
        let k = x.len();
        (0..b.len())
            .map(|o| b[o] + (0..k).map(|i| w[o * k + i] * x[i]).sum::<f64>())
            .collect()
    }

    /// FCBlock: Linear, GroupNorm1d(h, 8, 4), GELU.
    fn fc(&self, i: usize, x: &[f64]) -> Vec<f64> {
        let y = self.linear(&format!("diffusion.fcs.{i}.model.0"), x);
        let (w, b) = (
            self.t(&format!("diffusion.fcs.{i}.model.1.weight")),
            self.t(&format!("diffusion.fcs.{i}.model.1.bias")),
        );
        let h = y.len();
        let g = (h / 4).min(8);
        let cg = h / g;
        let mut out = vec![0.0; h];
        for gi in 0..g {
            let v = &y[gi * cg..(gi + 1) * cg];
            let mean = v.iter().sum::<f64>() / cg as f64;
            let var = v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / cg as f64;
            for j in 0..cg {
                let ch = gi * cg + j;
                out[ch] = gelu((y[ch] - mean) / (var + 1e-5).sqrt() * w[ch] + b[ch]);
            }
        }
        out
    }

    fn forward(&self, x: &[f64], t: NetTime, obs: Option<&[f32]>) -> Vec<f64> {
        let c = self.c;
        let e = c.emb_dim;
        let traw = match t {
            NetTime::Int(k) => k as f64,
            NetTime::Float(t) => t as f64,
        };
        let te = map_noise(c.timestep_emb_type, e, t, &|n| {
            self.t(&format!("diffusion.{n}"))
        });
        let h: Vec<f64> = self
            .linear("diffusion.act_emb.0", x)
            .into_iter()
            .map(leaky)
            .collect();
        let mut in0 = self.linear("diffusion.act_emb.2", &h);
        in0.extend(te);
        for f in 0..c.to {
            match obs {
                Some(o) => {
                    let frame: Vec<f64> = o[f * c.obs_dim..(f + 1) * c.obs_dim]
                        .iter()
                        .map(|&v| v as f64)
                        .collect();
                    let h: Vec<f64> = self
                        .linear("condition.mlp.0", &frame)
                        .into_iter()
                        .map(leaky)
                        .collect();
                    in0.extend(self.linear("condition.mlp.2", &h));
                }
                None => in0.extend(std::iter::repeat_n(0.0, e)),
            }
        }
        let cat = |n: &[f64], div: f64| -> Vec<f64> {
            let mut v: Vec<f64> = n.iter().map(|a| a / div).collect();
            v.extend_from_slice(x);
            v.push(traw);
            v
        };
        let d = 1.414f32 as f64;
        let nn1 = self.fc(0, &in0);
        let nn2: Vec<f64> = self
            .fc(1, &cat(&nn1, d))
            .iter()
            .zip(&nn1)
            .map(|(a, b)| a + b / d)
            .collect();
        let nn3: Vec<f64> = self
            .fc(2, &cat(&nn2, d))
            .iter()
            .zip(&nn2)
            .map(|(a, b)| a + b / d)
            .collect();
        self.linear("diffusion.fcs.3", &cat(&nn3, 1.0))
    }
}

fn check(cfg: PearceMlpConfig, n: usize, seed: u64) {
    let (file, tensors) = model(&cfg, seed);
    let m = CleanDiffuser::from_file(gpu(), &file).unwrap();
    let r = Ref {
        c: &cfg,
        w: &tensors,
    };
    let mut rng = Rng(seed + 7);
    let (a, cd) = (cfg.act_dim, cfg.cond_dim());
    let x: Vec<f32> = (0..n * a).map(|_| rng.next()).collect();
    let obs: Vec<f32> = (0..n * cd).map(|_| rng.next()).collect();
    let (mut worst, mut scale) = (0.0f64, 0.0f64);
    for t in [NetTime::Float(0.37), NetTime::Int(17)] {
        for with_cond in [true, false] {
            let got = m.predict_at(&x, t, with_cond.then_some(&obs[..])).unwrap();
            for s in 0..n {
                let xs: Vec<f64> = x[s * a..(s + 1) * a].iter().map(|&v| v as f64).collect();
                let want = r.forward(&xs, t, with_cond.then(|| &obs[s * cd..(s + 1) * cd]));
                for j in 0..a {
                    worst = worst.max((got[s * a + j] as f64 - want[j]).abs());
                    scale = scale.max(want[j].abs());
                }
            }
        }
    }
    println!(
        "PearceMlp hidden {} emb {} To {} {:?}: max abs {worst:.2e} (outputs up to {scale:.2})",
        cfg.hidden_dim, cfg.emb_dim, cfg.to, cfg.timestep_emb_type
    );
    assert!(scale > 0.05, "a degenerate output tests nothing");
    assert!(worst < 2e-5 * scale.max(1.0), "max abs error {worst:.2e}");
}

fn cfg(
    act_dim: usize,
    to: usize,
    emb_dim: usize,
    hidden_dim: usize,
    obs_dim: usize,
    time: TimeEmbedding,
) -> PearceMlpConfig {
    PearceMlpConfig {
        class: PearceClass::PearceMlp,
        act_dim,
        to,
        emb_dim,
        hidden_dim,
        timestep_emb_type: time,
        obs_dim,
    }
}

#[test]
fn pearce_matches_an_f64_reference_at_unusual_sizes() {
    // hidden 20: 5 groups of 4; emb 10; To 3; obs 7.
    check(cfg(5, 3, 10, 20, 7, TimeEmbedding::Positional), 4, 1);
    // hidden 40: 8 groups of 5; fourier time; one frame.
    check(cfg(2, 1, 16, 40, 3, TimeEmbedding::Fourier), 4, 2);
    // Wider layers: 8 groups of 33 and of 32 channels.
    check(cfg(3, 2, 12, 264, 5, TimeEmbedding::Positional), 3, 3);
    check(cfg(3, 2, 16, 256, 5, TimeEmbedding::Fourier), 9, 4);
}
