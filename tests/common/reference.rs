//! What the f64 reference tests of the CleanDiffuser backbones share: the
//! random model files they run, the activations, and the 1-D U-Net trunk
//! ChiUNet1d and JannerUNet1d have in common.

use scoreflow::cd::sde::NetTime;
use scoreflow::cd::{BackboneConfig, CdConfig, SdeClass, SdeConfig};
use scoreflow::model::dit1d::TimeEmbedding;
use scoreflow::weights::{model_bytes, ModelFile, Tensor};
use std::collections::BTreeMap;

/// xorshift uniform in [-1, 1).
pub struct Rng(pub u64);

impl Rng {
    pub fn next(&mut self) -> f32 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        ((self.0 >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
    }
}

/// `n` values uniform in [-1, 1) from a hashed `seed` (any seed, 0 included).
pub fn uniform(seed: u64, n: usize) -> Vec<f32> {
    let mut r = Rng(seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1);
    (0..n).map(|_| r.next()).collect()
}

/// A model file of `backbone` (under a continuous SDE) with every tensor it
/// expects drawn as `init(name, shape, r)`, r uniform in [-1, 1).
pub fn random_model(
    backbone: BackboneConfig,
    seed: u64,
    init: impl Fn(&str, &[usize], f32) -> f32,
) -> (ModelFile, BTreeMap<String, Tensor>) {
    let mut rng = Rng(seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1);
    let cd = CdConfig {
        invdyn: None,
        backbone,
        diffusion: SdeConfig {
            class: SdeClass::ContinuousDiffusionSDE,
            diffusion_steps: 0,
            predict_noise: true,
            noise_schedule: "linear".into(),
            x_min: None,
            x_max: None,
            edm: None,
            fix_mask: None,
        },
        temperature: 1.0,
    };
    let mut tensors = BTreeMap::new();
    for e in cd.expected_tensors() {
        let n: usize = e.shape.iter().product();
        let data = (0..n)
            .map(|_| init(&e.name, &e.shape, rng.next()))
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
    let file = ModelFile::from_bytes("reference model".into(), &bytes).unwrap();
    (file, tensors)
}

pub fn mish(x: f64) -> f64 {
    x * x.exp().ln_1p().tanh()
}

/// std has no erf: Simpson's rule on 2/sqrt(pi) exp(-t^2) (error far below f32's).
pub fn erf(x: f64) -> f64 {
    let n = 2000;
    let h = x / n as f64;
    let f = |t: f64| (-t * t).exp();
    let mut s = f(0.0) + f(x);
    for i in 1..n {
        s += f(i as f64 * h) * if i % 2 == 1 { 4.0 } else { 2.0 };
    }
    s * h / 3.0 * 2.0 / std::f64::consts::PI.sqrt()
}

/// nn.GELU() (exact erf).
pub fn gelu(x: f64) -> f64 {
    0.5 * x * (1.0 + erf(x / std::f64::consts::SQRT_2))
}

/// A channels-first activation: [channels][positions].
pub type Map = Vec<Vec<f64>>;

/// CleanDiffuser's 1-D U-Net trunk in f64 (chiunet.py / jannerunet.py):
/// residual blocks `Mish(GN(conv1 x))` conditioned by `block_linear(Mish(e))`
/// (FiLM scale then bias, or added), `Mish(GN(conv2 .)) + residual`; the
/// down path keeping a skip per level, two middle blocks, the `cat[x,
/// skip]` up path, final conv.
pub struct UnetRef<'a> {
    pub w: &'a BTreeMap<String, Tensor>,
    /// The blocks' taps, and final_conv's first conv's.
    pub kernel: usize,
    pub final_kernel: usize,
    /// The block's conditioning Linear (`cond_encoder.1`, `emb_mlp.1`).
    pub block_linear: &'static str,
    pub film: bool,
    pub mids: [&'static str; 2],
    /// Module index of the Downsample1d / Upsample1d in a level.
    pub resample: usize,
}

impl UnetRef<'_> {
    /// Tensor `diffusion.{n}`, or `n` itself (the condition net's).
    pub fn t(&self, n: &str) -> Vec<f64> {
        let name = format!("diffusion.{n}");
        let t = self
            .w
            .get(&name)
            .or(self.w.get(n))
            .unwrap_or_else(|| panic!("{name}"));
        t.data.iter().map(|&v| v as f64).collect()
    }

    pub fn linear(&self, name: &str, x: &[f64]) -> Vec<f64> {
        affine(
            &self.t(&format!("{name}.weight")),
            &self.t(&format!("{name}.bias")),
            x,
        )
    }

    /// Conv1d(ci, co, k, stride, padding), zero padded.
    pub fn conv(&self, name: &str, x: &Map, stride: usize, pad: usize) -> Map {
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
    pub fn up(&self, name: &str, x: &Map) -> Map {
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
    pub fn gn_mish(&self, name: &str, x: &Map) -> Map {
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
        let k = self.kernel;
        let mut h = self.gn_mish(
            &format!("{name}.conv1.1"),
            &self.conv(&format!("{name}.conv1.0"), x, 1, k / 2),
        );
        let e = self.linear(&format!("{name}.{}", self.block_linear), me);
        let co = h.len();
        for (ch, row) in h.iter_mut().enumerate() {
            for v in row.iter_mut() {
                *v = if self.film {
                    e[ch] * *v + e[co + ch]
                } else {
                    *v + e[ch]
                };
            }
        }
        let mut y = self.gn_mish(
            &format!("{name}.conv2.1"),
            &self.conv(&format!("{name}.conv2.0"), &h, 1, k / 2),
        );
        let res = if x.len() != co {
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

    /// The trunk over `levels` levels: channels-first x to the final conv's
    /// output, every block conditioned on `me` = Mish(e).
    pub fn forward(&self, mut h: Map, me: &[f64], levels: usize) -> Map {
        let r = self.resample;
        let mut skips = Vec::new();
        for i in 0..levels {
            h = self.block(&format!("downs.{i}.0"), &h, me);
            h = self.block(&format!("downs.{i}.1"), &h, me);
            skips.push(h.clone());
            if i + 1 < levels {
                h = self.conv(&format!("downs.{i}.{r}.conv"), &h, 2, 1);
            }
        }
        h = self.block(self.mids[0], &h, me);
        h = self.block(self.mids[1], &h, me);
        for j in 0..levels - 1 {
            h.extend(skips.pop().unwrap());
            h = self.block(&format!("ups.{j}.0"), &h, me);
            h = self.block(&format!("ups.{j}.1"), &h, me);
            h = self.up(&format!("ups.{j}.{r}.conv"), &h);
        }
        let fk = self.final_kernel;
        h = self.gn_mish("final_conv.1", &self.conv("final_conv.0", &h, 1, fk / 2));
        self.conv("final_conv.3", &h, 1, 0)
    }
}

/// y = W x + b for row-major W [b.len(), x.len()].
pub fn affine(w: &[f64], b: &[f64], x: &[f64]) -> Vec<f64> {
    let k = x.len();
    (0..b.len())
        .map(|o| b[o] + (0..k).map(|i| w[o * k + i] * x[i]).sum::<f64>())
        .collect()
}

/// BaseNNDiffusion's `map_noise(t)` for a `width`-wide embedding: `[cos,
/// sin]` of t f (an int t meets truncated frequencies), then fourier's MLP.
/// `get` gives a `map_noise.*` tensor by its name after `diffusion.`.
pub fn map_noise(
    kind: TimeEmbedding,
    width: usize,
    t: NetTime,
    get: &dyn Fn(&str) -> Vec<f64>,
) -> Vec<f64> {
    let freqs: Vec<f64> = match kind {
        TimeEmbedding::Positional => (0..width / 2)
            .map(|j| (1e-4f64).powf(j as f64 / (width / 2) as f64))
            .collect(),
        TimeEmbedding::Fourier => get("map_noise.freqs")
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
    if kind == TimeEmbedding::Fourier {
        let lin = |n: &str, x: &[f64]| {
            affine(&get(&format!("{n}.weight")), &get(&format!("{n}.bias")), x)
        };
        let h: Vec<f64> = lin("map_noise.mlp.0", &pe).into_iter().map(mish).collect();
        pe = lin("map_noise.mlp.2", &h);
    }
    pe
}
