//! CleanDiffuser JannerUNet1d (Diffuser planners) through the converter and
//! the CLI: a folder in the upstream layout (model.json + a `model_ema`
//! state dict with random weights; no fixture ships this backbone) converts
//! and samples, with CFG; unsupported options are typed errors.

mod common;
use common::*;
use scoreflow::cd::{BackboneConfig, CdConfig, CleanDiffuser, SdeClass, SdeConfig};
use scoreflow::model::dit1d::{ConditionConfig, TimeEmbedding};
use scoreflow::model::janner_unet::{JannerClass, JannerUnet1dConfig};
use scoreflow::weights::Tensor;
use std::collections::BTreeMap;

fn folder(name: &str, edit: impl Fn(&mut serde_json::Value)) -> std::path::PathBuf {
    let dir = scratch(&format!("cd-janner-{name}"));
    let cfg = CdConfig {
        invdyn: None,
        backbone: BackboneConfig::Janner(JannerUnet1dConfig {
            class: JannerClass::JannerUNet1d,
            in_dim: 4,
            model_dim: 8,
            emb_dim: 8,
            kernel_size: 5,
            dim_mult: vec![1, 2, 2],
            horizon: 8,
            timestep_emb_type: TimeEmbedding::Positional,
            condition: Some(ConditionConfig::Identity),
        }),
        diffusion: SdeConfig {
            class: SdeClass::DiscreteDiffusionSDE,
            diffusion_steps: 20,
            predict_noise: true,
            noise_schedule: "cosine".into(),
            x_min: None,
            x_max: None,
            edm: None,
            fix_mask: None,
        },
        temperature: 0.5,
    };
    let tensors: BTreeMap<String, Tensor> = scoreflow::cd::presets::random_tensors(&cfg, 5);
    std::fs::write(
        dir.join("state_dict.safetensors"),
        scoreflow::weights::safetensors_bytes(&tensors, None).unwrap(),
    )
    .unwrap();
    let mut mj = serde_json::json!({
        "pipeline": "diffuser",
        "horizon": 8,
        "net": {"class": "JannerUNet1d", "kwargs": {
            "in_dim": 4, "model_dim": 8, "emb_dim": 8, "kernel_size": 5,
            "dim_mult": [1, 2, 2], "norm_type": "groupnorm", "attention": false,
            "timestep_emb_type": "positional"}},
        "cond": {"class": "IdentityCondition", "kwargs": {"dropout": 0.0}},
        "diffusion": {"class": "DiscreteDiffusionSDE", "kwargs": {
            "diffusion_steps": 20, "predict_noise": true, "noise_schedule": "cosine"}}
    });
    edit(&mut mj);
    std::fs::write(dir.join("model.json"), mj.to_string()).unwrap();
    dir
}

#[test]
fn a_jannerunet_folder_converts_and_samples() {
    let dir = folder("ok", |_| {});
    let model = dir.join("m.safetensors");
    run_ok(
        scoreflow()
            .args(["convert", "cleandiffuser"])
            .arg(&dir)
            .arg("-o")
            .arg(&model),
    );
    let info = run_ok(scoreflow().arg("info").arg(&model));
    assert!(info.contains("cd_jannerunet1d"), "{info}");
    // A device of its own: the allocation counter below sees no other test.
    let m = CleanDiffuser::open(scoreflow::Gpu::new().unwrap(), &model).unwrap();
    // The planners' default: DDIM, 20 steps.
    assert_eq!(m.meta.diffusion.sampler, "ddim");
    assert_eq!(m.meta.diffusion.steps, 20);
    let cond: Vec<f32> = (0..3 * 8).map(|i| (i as f32 * 0.3).cos()).collect();
    let req = scoreflow::cd::CdRequest {
        condition: &cond,
        n: 3,
        w_cfg: Some(1.5),
        seed: 2,
        ..Default::default()
    };
    let a = m.sample(&req).unwrap();
    assert_eq!(a.x0.len(), 3 * 8 * 4);
    assert!(a.x0.iter().all(|v| v.is_finite()));
    assert_eq!(
        (a.stats.submits, a.stats.readbacks, a.stats.evals),
        (1, 1, 20)
    );
    let before = m.gpu().created.snapshot();
    let b = m.sample(&req).unwrap();
    assert_eq!(
        m.gpu().created.snapshot(),
        before,
        "a repeated call allocates"
    );
    assert_eq!(a.x0, b.x0);
    let u = m
        .sample(&scoreflow::cd::CdRequest {
            w_cfg: Some(0.0),
            ..req.clone()
        })
        .unwrap();
    assert_ne!(u.x0, a.x0, "the condition must matter");
}

#[test]
fn unsupported_jannerunet_options_are_typed_errors() {
    let convert = |dir: &std::path::Path| {
        scoreflow::convert::convert_cleandiffuser(dir, &Default::default())
            .map(|_| ())
            .unwrap_err()
            .to_string()
    };
    let e = convert(&folder("ln", |m| {
        m["net"]["kwargs"]["norm_type"] = "layernorm".into()
    }));
    assert!(e.contains("norm_type"), "{e}");
    let e = convert(&folder("attn", |m| {
        m["net"]["kwargs"]["attention"] = true.into()
    }));
    assert!(e.contains("attention"), "{e}");
    let e = convert(&folder("h", |m| m["horizon"] = 12.into()));
    assert!(e.contains("power of 2"), "{e}");
    let e = convert(&folder("cond", |m| {
        m["cond"]["class"] = "PearceObsCondition".into()
    }));
    assert!(e.contains("JannerUNet1d"), "{e}");
}
