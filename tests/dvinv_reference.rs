//! CleanDiffuser DVInvMlp (Veteran's diffusion inverse dynamics) against an
//! f64 CPU forward written from upstream nn_diffusion/dvinvmlp.py: the
//! integer-step positional embedding through time_mlp, then
//! cat[x, t, [obs, next obs]] through three Linear + Mish and the final
//! Linear; through the converter from an upstream-layout folder, and
//! sampled by DiscreteDiffusionSDE. No upstream fixture covers this backbone.

mod common;
use common::*;
use scoreflow::cd::{BackboneConfig, CdConfig, CdRequest, CleanDiffuser, SdeClass, SdeConfig};
use scoreflow::model::cd_mlp::{CdMlpConfig, MlpKind};

fn mish(x: f64) -> f64 {
    x * x.exp().ln_1p().tanh()
}

#[test]
fn dvinv_mlp_matches_an_f64_reference() {
    let c = CdMlpConfig {
        class: MlpKind::DvInv,
        obs_dim: 5,
        act_dim: 3,
        emb_dim: 10,
        hidden_dim: 24,
        n_blocks: 0,
    };
    let cfg = CdConfig {
        invdyn: None,
        backbone: BackboneConfig::Mlp(c.clone()),
        diffusion: SdeConfig {
            class: SdeClass::DiscreteDiffusionSDE,
            diffusion_steps: 10,
            predict_noise: true,
            noise_schedule: "cosine".into(),
            x_min: None,
            x_max: None,
            edm: None,
            fix_mask: None,
        },
        temperature: 0.5,
    };
    // An upstream-layout folder, converted by the CLI's converter.
    let dir = scratch("dvinv");
    // The preset init, with weights scaled up so outputs are O(1).
    let mut tensors = scoreflow::cd::presets::random_tensors(&cfg, 11);
    for t in tensors.values_mut().filter(|t| t.shape.len() == 2) {
        t.data.iter_mut().for_each(|v| *v *= 2.5);
    }
    std::fs::write(
        dir.join("state_dict.safetensors"),
        scoreflow::weights::safetensors_bytes(&tensors, None).unwrap(),
    )
    .unwrap();
    let mj = serde_json::json!({
        "pipeline": "veteran",
        "net": {"class": "DVInvMlp", "kwargs": {"obs_dim": 5, "act_dim": 3, "emb_dim": 10,
            "hidden_dim": 24, "timestep_emb_type": "positional"}},
        "cond": {"class": "IdentityCondition", "kwargs": {"dropout": 0.0}},
        "diffusion": {"class": "DiscreteDiffusionSDE", "kwargs": {"diffusion_steps": 10,
            "predict_noise": true, "noise_schedule": "cosine"}}
    });
    std::fs::write(dir.join("model.json"), mj.to_string()).unwrap();
    let model = dir.join("m.safetensors");
    run_ok(
        scoreflow()
            .args(["convert", "cleandiffuser"])
            .arg(&dir)
            .arg("-o")
            .arg(&model),
    );
    let m = CleanDiffuser::open(gpu(), &model).unwrap();
    assert_eq!(m.meta.architecture, "cd_dvinv_mlp");

    let w = |n: &str| -> Vec<f64> {
        tensors[&format!("diffusion.{n}")]
            .data
            .iter()
            .map(|&v| v as f64)
            .collect()
    };
    let linear = |n: &str, x: &[f64]| -> Vec<f64> {
        let (wt, b) = (w(&format!("{n}.weight")), w(&format!("{n}.bias")));
        (0..b.len())
            .map(|o| {
                b[o] + x
                    .iter()
                    .enumerate()
                    .map(|(i, v)| wt[o * x.len() + i] * v)
                    .sum::<f64>()
            })
            .collect()
    };
    let n = 4;
    let x: Vec<f32> = (0..n * 3).map(|i| (i as f32 * 0.37).sin()).collect();
    let cond: Vec<f32> = (0..n * 10).map(|i| (i as f32 * 0.21).cos()).collect();
    let (mut worst, mut scale) = (0.0f64, 0.0f64);
    for k in [0usize, 3, 9] {
        let got = m.predict(&x, k, Some(&cond)).unwrap();
        for s in 0..n {
            // PositionalEmbedding of an int64 step: frequencies truncated to [1, 0, ...].
            let mut pe = vec![1.0f64; 5];
            pe.extend([0.0; 5]);
            pe[0] = (k as f64).cos();
            pe[5] = (k as f64).sin();
            let h: Vec<f64> = linear("time_mlp.0", &pe).into_iter().map(mish).collect();
            let t = linear("time_mlp.2", &h);
            let mut v: Vec<f64> = x[s * 3..s * 3 + 3].iter().map(|&a| a as f64).collect();
            v.extend(t);
            v.extend(cond[s * 10..s * 10 + 10].iter().map(|&a| a as f64));
            for l in ["mid_layer.0", "mid_layer.2", "mid_layer.4"] {
                v = linear(l, &v).into_iter().map(mish).collect();
            }
            let want = linear("final_layer", &v);
            for j in 0..3 {
                worst = worst.max((got[s * 3 + j] as f64 - want[j]).abs());
                scale = scale.max(want[j].abs());
            }
        }
    }
    println!("DVInvMlp: max abs {worst:.2e} (outputs up to {scale:.3})");
    assert!(scale > 0.3, "a degenerate output tests nothing");
    assert!(worst < 1e-5, "{worst:.2e}");
    // It samples: DDPM 5 steps (the file's default), one submit.
    let out = m
        .sample(&CdRequest {
            condition: &cond,
            n,
            seed: 1,
            ..Default::default()
        })
        .unwrap();
    assert_eq!(out.x0.len(), n * 3);
    assert!(out.x0.iter().all(|v| v.is_finite()));
    assert_eq!(out.stats.submits, 1);
}
