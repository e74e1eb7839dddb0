//! The engine's CleanDiffuser JannerUNet1d against an independent f64 CPU
//! forward (written from upstream nn_diffusion/jannerunet.py and
//! nn_condition's MLPCondition), on random models: kernel 5 and 3 (final
//! conv always 5), two and three levels, GroupNorm groups 2 to 8, the
//! condition added to the time embedding before map_emb (none, identity, a
//! two-layer MLP), positional and fourier time, int and float t, with and
//! without the condition, batch 3; and the portable kernels against the
//! adapter's fast ones. No upstream fixture covers this backbone.

mod common;
use common::*;
use scoreflow::cd::sde::NetTime;
use scoreflow::cd::{BackboneConfig, CdConfig, CleanDiffuser, SdeClass, SdeConfig};
use scoreflow::model::dit1d::{ConditionConfig, TimeEmbedding};
use scoreflow::model::janner_unet::{JannerClass, JannerUnet1dConfig};
use scoreflow::weights::{model_bytes, ModelFile, Tensor};
use std::collections::BTreeMap;

struct Rng(u64);
impl Rng {
    fn next(&mut self) -> f32 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        ((self.0 >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
    }
}

/// A model file with random weights (GroupNorm weights around 1).
fn model(cfg: &JannerUnet1dConfig, seed: u64) -> (ModelFile, BTreeMap<String, Tensor>) {
    let mut rng = Rng(seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1);
    let cd = CdConfig {
        invdyn: None,
        backbone: BackboneConfig::Janner(cfg.clone()),
        diffusion: SdeConfig {
            class: SdeClass::ContinuousDiffusionSDE,
            diffusion_steps: 0,
            predict_noise: true,
            noise_schedule: "linear".into(),
            x_min: None,
            x_max: None,
            edm: None,
        },
        temperature: 1.0,
    };
    let mut tensors = BTreeMap::new();
    for e in cd.expected_tensors() {
        let n: usize = e.shape.iter().product();
        let fan_in: usize = e.shape[1..].iter().product::<usize>().max(1);
        let gn_weight = e.name.ends_with(".1.weight") && e.shape.len() == 1;
        let data = (0..n)
            .map(|_| {
                let r = rng.next();
                if e.name.ends_with("freqs") {
                    3.0 * r
                } else if gn_weight {
                    1.0 + 0.3 * r
                } else if e.shape.len() == 1 {
                    0.2 * r
                } else {
                    1.5 * r / (fan_in as f32).sqrt()
                }
            })
            .collect();
        tensors.insert(
            e.name.clone(),
            Tensor {
                shape: e.shape.clone(),
                data,
            },
        );
    }
    let meta = cd.meta("ddim", 4, 1.0, None);
    let bytes = model_bytes(&meta, &tensors).unwrap();
    let file = ModelFile::from_bytes("jannerunet reference".into(), &bytes).unwrap();
    (file, tensors)
}

fn mish(x: f64) -> f64 {
    x * x.exp().ln_1p().tanh()
}

type Map = Vec<Vec<f64>>; // [channels][positions]

struct Ref<'a> {
    c: &'a JannerUnet1dConfig,
    w: &'a BTreeMap<String, Tensor>,
}

impl Ref<'_> {
    fn t(&self, n: &str) -> Vec<f64> {
        let name = format!("diffusion.{n}");
        let t = self
            .w
            .get(&name)
            .or(self.w.get(n))
            .unwrap_or_else(|| panic!("{name}"));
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

    /// Conv1d(ci, co, k, stride, padding), zero padded.
    fn conv(&self, name: &str, x: &Map, stride: usize, pad: usize) -> Map {
        let w = self.t(&format!("{name}.weight"));
        let b = self.t(&format!("{name}.bias"));
        let (ci, lin, co) = (x.len(), x[0].len(), b.len());
        let k = w.len() / (co * ci);
        let lout = (lin + 2 * pad - k) / stride + 1;
        (0..co)
            .map(|o| {
                (0..lout)
                    .map(|l| {
                        let mut s = b[o];
                        for i in 0..ci {
                            for kk in 0..k {
                                let p = (l * stride + kk) as isize - pad as isize;
                                if p >= 0 && (p as usize) < lin {
                                    s += w[(o * ci + i) * k + kk] * x[i][p as usize];
                                }
                            }
                        }
                        s
                    })
                    .collect()
            })
            .collect()
    }

    /// ConvTranspose1d(c, c, 4, 2, 1): weight [in, out, k]; output j gets
    /// input n through tap j - 2 n + 1.
    fn up(&self, name: &str, x: &Map) -> Map {
        let w = self.t(&format!("{name}.weight"));
        let b = self.t(&format!("{name}.bias"));
        let (c, lin) = (x.len(), x[0].len());
        (0..c)
            .map(|o| {
                (0..2 * lin)
                    .map(|j| {
                        let mut s = b[o];
                        for i in 0..c {
                            for (n, xn) in x[i].iter().enumerate() {
                                let kk = j as isize - 2 * n as isize + 1;
                                if (0..4).contains(&kk) {
                                    s += w[(i * c + o) * 4 + kk as usize] * xn;
                                }
                            }
                        }
                        s
                    })
                    .collect()
            })
            .collect()
    }

    /// GroupNorm1d(c, 8, 4) then Mish.
    fn gn_mish(&self, name: &str, x: &Map) -> Map {
        let (w, b) = (
            self.t(&format!("{name}.weight")),
            self.t(&format!("{name}.bias")),
        );
        let (c, l) = (x.len(), x[0].len());
        let g = (c / 4).min(8);
        let cg = c / g;
        let mut y = x.clone();
        for gi in 0..g {
            let vals: Vec<f64> = (gi * cg..(gi + 1) * cg)
                .flat_map(|ch| x[ch].iter().copied())
                .collect();
            let mean = vals.iter().sum::<f64>() / vals.len() as f64;
            let var = vals.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / vals.len() as f64;
            for ch in gi * cg..(gi + 1) * cg {
                for p in 0..l {
                    y[ch][p] = mish((x[ch][p] - mean) / (var + 1e-5).sqrt() * w[ch] + b[ch]);
                }
            }
        }
        y
    }

    fn block(&self, name: &str, x: &Map, me: &[f64]) -> Map {
        let k = self.c.kernel_size;
        let mut h = self.gn_mish(
            &format!("{name}.conv1.1"),
            &self.conv(&format!("{name}.conv1.0"), x, 1, k / 2),
        );
        let e = self.linear(&format!("{name}.emb_mlp.1"), me);
        for (ch, row) in h.iter_mut().enumerate() {
            for v in row.iter_mut() {
                *v += e[ch];
            }
        }
        let mut y = self.gn_mish(
            &format!("{name}.conv2.1"),
            &self.conv(&format!("{name}.conv2.0"), &h, 1, k / 2),
        );
        let res = if x.len() != y.len() {
            self.conv(&format!("{name}.residual_conv"), x, 1, 0)
        } else {
            x.clone()
        };
        for (yr, rr) in y.iter_mut().zip(&res) {
            for (v, r) in yr.iter_mut().zip(rr) {
                *v += r;
            }
        }
        y
    }

    /// x [horizon][act] -> [horizon][act].
    fn forward(&self, x: &[Vec<f64>], t: NetTime, cond: Option<&[f32]>) -> Vec<Vec<f64>> {
        let c = self.c;
        let e = c.emb_dim;
        // map_noise: [cos, sin] of t f (int t: truncated frequencies).
        let freqs: Vec<f64> = match c.timestep_emb_type {
            TimeEmbedding::Positional => (0..e / 2)
                .map(|j| (1e-4f64).powf(j as f64 / (e / 2) as f64))
                .collect(),
            TimeEmbedding::Fourier => self
                .t("map_noise.freqs")
                .iter()
                .map(|f| 2.0 * std::f64::consts::PI * f)
                .collect(),
        };
        let args: Vec<f64> = freqs
            .iter()
            .map(|&f| match t {
                NetTime::Int(k) => (k as f64) * f.trunc(),
                NetTime::Float(t) => t as f64 * f,
            })
            .collect();
        let mut pe: Vec<f64> = args.iter().map(|a| a.cos()).collect();
        pe.extend(args.iter().map(|a| a.sin()));
        if c.timestep_emb_type == TimeEmbedding::Fourier {
            let h: Vec<f64> = self
                .linear("map_noise.mlp.0", &pe)
                .into_iter()
                .map(mish)
                .collect();
            pe = self.linear("map_noise.mlp.2", &h);
        }
        // The condition embedding (zeros without one) joins before map_emb.
        let cemb: Vec<f64> = match (&c.condition, cond) {
            (Some(ConditionConfig::Identity), Some(cv)) => cv.iter().map(|&v| v as f64).collect(),
            (Some(ConditionConfig::Mlp { hidden_dims, .. }), Some(cv)) => {
                let mut v: Vec<f64> = cv.iter().map(|&v| v as f64).collect();
                for i in 0..hidden_dims.len() {
                    v = self
                        .linear(&format!("condition.mlp.mlp.{i}.0"), &v)
                        .into_iter()
                        .map(|x| x.max(0.0))
                        .collect();
                }
                self.linear(&format!("condition.mlp.mlp.{}", hidden_dims.len()), &v)
            }
            _ => vec![0.0; e],
        };
        let pe: Vec<f64> = pe.iter().zip(&cemb).map(|(a, b)| a + b).collect();
        let h: Vec<f64> = self
            .linear("map_emb.0", &pe)
            .into_iter()
            .map(mish)
            .collect();
        let me: Vec<f64> = self.linear("map_emb.2", &h).into_iter().map(mish).collect();

        let mut h: Map = (0..c.in_dim)
            .map(|a| x.iter().map(|row| row[a]).collect())
            .collect();
        let n = c.dim_mult.len();
        let mut skips = Vec::new();
        for i in 0..n {
            h = self.block(&format!("downs.{i}.0"), &h, &me);
            h = self.block(&format!("downs.{i}.1"), &h, &me);
            skips.push(h.clone());
            if i + 1 < n {
                h = self.conv(&format!("downs.{i}.3.conv"), &h, 2, 1);
            }
        }
        h = self.block("mid_block1", &h, &me);
        h = self.block("mid_block2", &h, &me);
        for j in 0..n - 1 {
            h.extend(skips.pop().unwrap());
            h = self.block(&format!("ups.{j}.0"), &h, &me);
            h = self.block(&format!("ups.{j}.1"), &h, &me);
            h = self.up(&format!("ups.{j}.3.conv"), &h);
        }
        // final_conv's first conv has 5 taps whatever kernel_size is.
        h = self.gn_mish("final_conv.1", &self.conv("final_conv.0", &h, 1, 2));
        let y = self.conv("final_conv.3", &h, 1, 0);
        (0..c.horizon)
            .map(|p| (0..c.in_dim).map(|a| y[a][p]).collect())
            .collect()
    }
}

fn check(cfg: JannerUnet1dConfig, n: usize, seed: u64) {
    let (file, tensors) = model(&cfg, seed);
    let m = CleanDiffuser::from_file(gpu(), &file).unwrap();
    let r = Ref {
        c: &cfg,
        w: &tensors,
    };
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
