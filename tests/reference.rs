//! The engine against an independent f64 CPU forward of BESO's DiffusionGPT
//! (written from upstream `score_gpts.py`: tokens, causal blocks, head,
//! Karras preconditioning, CFG), on random models whose sizes are not in
//! the fixtures: more than 16 tokens, head sizes 5 to 12, D not a multiple
//! of 4, G = 0, a window shorter than T. One DDIM step from a given x gives
//! x0 = D(x, sigma_max), so this checks one denoiser evaluation exactly.

mod common;
use common::*;
use scoreflow::model::beso_gpt::{random_model, BesoGptConfig};
use scoreflow::weights::{model_bytes, ModelFile, Tensor};
use std::collections::BTreeMap;

struct Net<'a> {
    cfg: &'a BesoGptConfig,
    w: &'a BTreeMap<String, Tensor>,
}

impl Net<'_> {
    fn t(&self, name: &str) -> &[f32] {
        &self.w[&format!("inner_model.{name}")].data
    }

    /// y = x W^T + b for one row; W is [n, k].
    fn linear(&self, name: &str, x: &[f64]) -> Vec<f64> {
        let (w, b) = (
            self.t(&format!("{name}.weight")),
            self.t(&format!("{name}.bias")),
        );
        let k = x.len();
        (0..b.len())
            .map(|o| b[o] as f64 + (0..k).map(|i| w[o * k + i] as f64 * x[i]).sum::<f64>())
            .collect()
    }

    fn layer_norm(&self, name: &str, x: &[f64]) -> Vec<f64> {
        let (g, b) = (
            self.t(&format!("{name}.weight")),
            self.t(&format!("{name}.bias")),
        );
        let n = x.len() as f64;
        let mean = x.iter().sum::<f64>() / n;
        let var = x.iter().map(|v| (v - mean) * (v - mean)).sum::<f64>() / n;
        let r = 1.0 / (var + 1e-5).sqrt();
        (0..x.len())
            .map(|i| (x[i] - mean) * r * g[i] as f64 + b[i] as f64)
            .collect()
    }

    /// The network output F at the t action tokens: [t][A].
    fn forward(
        &self,
        obs: &[f32],
        goal: Option<&[f32]>,
        x: &[f64],
        c_in: f64,
        c_noise: f64,
    ) -> Vec<Vec<f64>> {
        let c = self.cfg;
        let (s, a, d, g) = (c.obs_dim, c.action_dim, c.embed_dim, c.goal_seq_len);
        let t = x.len() / a;
        let pos = self.t("pos_emb");
        let add_pos = |mut v: Vec<f64>, p: usize| {
            v.iter_mut()
                .enumerate()
                .for_each(|(i, e)| *e += pos[p * d + i] as f64);
            v
        };
        let sw = self.t("sigma_emb.weight");
        let sb = self.t("sigma_emb.bias");
        let mut tok: Vec<Vec<f64>> = vec![(0..d)
            .map(|i| sw[i] as f64 * c_noise + sb[i] as f64)
            .collect()];
        for gi in 0..g {
            // The unconditional pass sees a zero goal.
            let v: Vec<f64> = match goal {
                Some(goal) => goal[gi * s..(gi + 1) * s]
                    .iter()
                    .map(|&v| v as f64)
                    .collect(),
                None => vec![0.0; s],
            };
            tok.push(add_pos(self.linear("tok_emb", &v), gi));
        }
        for i in 0..t {
            let st: Vec<f64> = obs[i * s..(i + 1) * s].iter().map(|&v| v as f64).collect();
            tok.push(add_pos(self.linear("tok_emb", &st), g + i));
            let act: Vec<f64> = x[i * a..(i + 1) * a].iter().map(|v| v * c_in).collect();
            tok.push(add_pos(self.linear("action_emb", &act), g + i));
        }
        let n = tok.len();
        let (heads, hs) = (c.n_heads, d / c.n_heads);
        for l in 0..c.n_layers {
            let p = |x: &str| format!("blocks.{l}.{x}");
            let h: Vec<Vec<f64>> = tok.iter().map(|v| self.layer_norm(&p("ln1"), v)).collect();
            let q: Vec<_> = h.iter().map(|v| self.linear(&p("attn.query"), v)).collect();
            let k: Vec<_> = h.iter().map(|v| self.linear(&p("attn.key"), v)).collect();
            let vv: Vec<_> = h.iter().map(|v| self.linear(&p("attn.value"), v)).collect();
            let mut att = vec![vec![0.0; d]; n];
            for hd in 0..heads {
                let r = hd * hs..(hd + 1) * hs;
                for i in 0..n {
                    let sc: Vec<f64> = (0..=i)
                        .map(|j| {
                            r.clone().map(|c| q[i][c] * k[j][c]).sum::<f64>() / (hs as f64).sqrt()
                        })
                        .collect();
                    let m = sc.iter().cloned().fold(f64::MIN, f64::max);
                    let e: Vec<f64> = sc.iter().map(|v| (v - m).exp()).collect();
                    let z: f64 = e.iter().sum();
                    for c in r.clone() {
                        att[i][c] = (0..=i).map(|j| e[j] / z * vv[j][c]).sum();
                    }
                }
            }
            for i in 0..n {
                let o = self.linear(&p("attn.proj"), &att[i]);
                tok[i].iter_mut().zip(o).for_each(|(x, o)| *x += o);
                let h2 = self.layer_norm(&p("ln2"), &tok[i]);
                let hidden: Vec<f64> = self
                    .linear(&p("mlp.0"), &h2)
                    .into_iter()
                    .map(|v| 0.5 * v * (1.0 + erf(v / std::f64::consts::SQRT_2)))
                    .collect();
                let o = self.linear(&p("mlp.2"), &hidden);
                tok[i].iter_mut().zip(o).for_each(|(x, o)| *x += o);
            }
        }
        (0..t)
            .map(|i| {
                let h = self.layer_norm("ln_f", &tok[g + 2 + 2 * i]);
                if c.linear_output {
                    self.linear("action_pred", &h)
                } else {
                    // Sequential(Linear(D, 100), SiLU, Linear(100, A)).
                    let hidden: Vec<f64> = (self.linear("action_pred.0", &h).into_iter())
                        .map(|v| v / (1.0 + (-v).exp()))
                        .collect();
                    self.linear("action_pred.2", &hidden)
                }
            })
            .collect()
    }
}

/// erf to ~1e-16 (Abramowitz-Stegun would be too coarse): series / continued fraction.
fn erf(x: f64) -> f64 {
    if x.abs() < 3.0 {
        let mut sum = x;
        let mut term = x;
        for n in 1..200 {
            term *= -x * x / n as f64;
            let add = term / (2 * n + 1) as f64;
            sum += add;
            if add.abs() < 1e-17 {
                break;
            }
        }
        sum * 2.0 / std::f64::consts::PI.sqrt()
    } else {
        // erfc continued fraction (Lentz), accurate for |x| >= 3.
        let z = x.abs();
        let mut f = z;
        let (mut c, mut dd) = (z, 0.0);
        for n in 1..200 {
            let an = n as f64 / 2.0;
            dd = 1.0 / (z + an * dd);
            c = z + an / c;
            let delta = c * dd;
            f *= delta;
            if (delta - 1.0).abs() < 1e-16 {
                break;
            }
        }
        let erfc = (-z * z).exp() / (f * std::f64::consts::PI.sqrt());
        (1.0 - erfc).copysign(x)
    }
}

/// Both kernel paths: the adapter's fastest, and the portable one.
fn check(cfg: BesoGptConfig, batch: usize, t: usize, guidance: f32) {
    check_on(gpu(), "fastest", &cfg, batch, t, guidance);
    let adapter = std::env::var("SCOREFLOW_ADAPTER").ok();
    let portable = scoreflow::Gpu::portable(adapter.as_deref()).unwrap();
    check_on(portable, "portable", &cfg, batch, t, guidance);
}

fn check_on(
    gpu: std::sync::Arc<scoreflow::Gpu>,
    kernels: &str,
    cfg: &BesoGptConfig,
    batch: usize,
    t: usize,
    guidance: f32,
) {
    let (meta, tensors) = random_model(cfg, 7);
    let bytes = model_bytes(&meta, &tensors).unwrap();
    let file = ModelFile::from_bytes("random".into(), &bytes).unwrap();
    let model = scoreflow::Model::from_file(gpu, &file).unwrap();
    let (s, a, g) = (cfg.obs_dim, cfg.action_dim, cfg.goal_seq_len);
    let wave = |n: usize, f: f32| {
        (0..n)
            .map(|i| (i as f32 * f).sin() * 0.9)
            .collect::<Vec<f32>>()
    };
    let obs = wave(batch * t * s, 0.37);
    let goal = wave(batch * g * s, 0.53);
    let sigma_max = 0.8f32;
    let x_init = wave(batch * t * a, 0.71);
    let req = scoreflow::SampleRequest {
        obs: &obs,
        goal: &goal,
        batch,
        x_init: Some(&x_init),
        step_noise: None,
        settings: scoreflow::Settings {
            sampler: Some("ddim".into()),
            steps: Some(1),
            sigma_max: Some(sigma_max),
            guidance: Some(guidance),
            ..Default::default()
        },
    };
    let out = model.sample(&req).unwrap();
    let net = Net { cfg, w: &tensors };
    let (sd, sg) = (0.5f64, sigma_max as f64);
    let c_skip = sd * sd / (sg * sg + sd * sd);
    let c_out = sg * sd / (sg * sg + sd * sd).sqrt();
    let c_in = 1.0 / (sg * sg + sd * sd).sqrt();
    let c_noise = sg.ln() / 4.0;
    let mut worst = 0f64;
    for b in 0..batch {
        let x: Vec<f64> = x_init[b * t * a..(b + 1) * t * a]
            .iter()
            .map(|&v| v as f64)
            .collect();
        let o = &obs[b * t * s..(b + 1) * t * s];
        let den = |f: Vec<Vec<f64>>| -> Vec<f64> {
            f.concat()
                .iter()
                .zip(&x)
                .map(|(f, x)| f * c_out + x * c_skip)
                .collect()
        };
        let cond = den(net.forward(
            o,
            Some(&goal[b * g * s..(b + 1) * g * s]),
            &x,
            c_in,
            c_noise,
        ));
        let want: Vec<f64> = if guidance == 1.0 {
            cond
        } else {
            let unc = den(net.forward(o, None, &x, c_in, c_noise));
            unc.iter()
                .zip(&cond)
                .map(|(u, c)| u + guidance as f64 * (c - u))
                .collect()
        };
        for (i, w) in want.iter().enumerate() {
            worst = worst.max((out.x0[b * t * a + i] as f64 - w).abs());
        }
    }
    let tokens = 1 + g + 2 * t;
    println!(
        "{kernels:<8} S{s} A{a} D{} L{} H{} T{} t{t} G{g} ({tokens} tokens) batch {batch} guidance {guidance}: max err {worst:.2e}",
        cfg.embed_dim, cfg.n_layers, cfg.n_heads, cfg.obs_seq_len
    );
    assert!(worst < 2e-5, "max error {worst}");
}

fn cfg(s: usize, a: usize, d: usize, l: usize, h: usize, t: usize, g: usize) -> BesoGptConfig {
    cfg_head(s, a, d, l, h, t, g, true)
}

#[allow(clippy::too_many_arguments)]
fn cfg_head(
    s: usize,
    a: usize,
    d: usize,
    l: usize,
    h: usize,
    t: usize,
    g: usize,
    linear_output: bool,
) -> BesoGptConfig {
    BesoGptConfig {
        obs_dim: s,
        action_dim: a,
        embed_dim: d,
        n_layers: l,
        n_heads: h,
        obs_seq_len: t,
        goal_seq_len: g,
        linear_output,
    }
}

#[test]
fn more_than_16_tokens_with_guidance() {
    // 1 + 2 + 2 * 8 = 19 tokens: past the 16-token subgroup attention (the
    // 32-token one on lavapipe, causal).
    check(cfg(5, 3, 48, 2, 4, 8, 2), 3, 8, 1.5);
    // Exactly 32 tokens, then a 10-step history of that window (22 tokens),
    // then 40 tokens (the per-query kernel).
    check(cfg(4, 2, 24, 1, 3, 15, 1), 2, 15, 1.5);
    check(cfg(4, 2, 24, 1, 3, 15, 1), 3, 10, 1.0);
    check(cfg(3, 2, 16, 1, 2, 19, 1), 2, 19, 1.0);
}

#[test]
fn unpadded_width_and_odd_head_size() {
    // D = 30 (rows padded to 32), head size 6; then D = 35, head size 5, 7 tokens.
    check(cfg(4, 2, 30, 2, 5, 3, 1), 2, 3, 2.0);
    check(cfg(3, 5, 35, 1, 7, 2, 2), 5, 2, 1.0);
}

#[test]
fn no_goal_tokens_and_a_short_window() {
    // G = 0, and a history of 2 of the window's 4 steps (episode start).
    check(cfg(6, 2, 24, 3, 2, 4, 0), 4, 2, 1.0);
    check(cfg(6, 2, 24, 3, 2, 4, 1), 4, 2, 1.25);
}

#[test]
fn exactly_16_tokens_and_larger_batch() {
    // 1 + 1 + 2 * 7 = 16 tokens, head size 12, batch past one workgroup.
    check(cfg(7, 4, 36, 2, 3, 7, 1), 33, 7, 1.25);
}

#[test]
fn two_layer_action_head() {
    // linear_output = false (upstream's default): Linear(D, 100), SiLU, Linear(100, A);
    // D = 12 makes the hidden layer wider than the MLP buffer's 4 D.
    check(cfg_head(5, 3, 24, 2, 3, 3, 1, false), 3, 3, 1.5);
    check(cfg_head(4, 2, 12, 1, 2, 2, 1, false), 2, 2, 1.0);
}
