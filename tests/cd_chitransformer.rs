//! CleanDiffuser ChiTransformer (DiffusionPolicy) through the converter and
//! the CLI: a folder in the upstream layout (model.json + a `model_ema`
//! state dict with random weights and upstream's mask parameters; no fixture
//! ships this backbone) converts and samples; custom masks and unsupported
//! options are typed errors.

mod common;
use common::*;
use scoreflow::cd::{BackboneConfig, CdConfig, CleanDiffuser, SdeClass, SdeConfig};
use scoreflow::model::chi_transformer::{ChiTransformerClass, ChiTransformerConfig};
use scoreflow::model::dit1d::TimeEmbedding;
use scoreflow::weights::Tensor;
use std::collections::BTreeMap;

fn folder(
    name: &str,
    edit: impl Fn(&mut serde_json::Value, &mut BTreeMap<String, Tensor>),
) -> std::path::PathBuf {
    let dir = scratch(&format!("cd-chit-{name}"));
    let c = ChiTransformerConfig {
        class: ChiTransformerClass::ChiTransformer,
        act_dim: 2,
        obs_dim: 3,
        ta: 8,
        to: 2,
        d_model: 16,
        nhead: 2,
        num_layers: 2,
        timestep_emb_type: TimeEmbedding::Positional,
    };
    let cfg = CdConfig {
        invdyn: None,
        backbone: BackboneConfig::ChiT(c.clone()),
        diffusion: SdeConfig {
            class: SdeClass::Ddpm,
            diffusion_steps: 5,
            predict_noise: true,
            noise_schedule: "cosine".into(),
            x_min: None,
            x_max: None,
            edm: None,
            fix_mask: None,
        },
        temperature: 1.0,
    };
    let mut tensors = scoreflow::cd::presets::random_tensors(&cfg, 3);
    let (mask, memory_mask) = c.masks();
    tensors.insert(
        "diffusion.mask".into(),
        Tensor {
            shape: vec![8, 8],
            data: mask,
        },
    );
    tensors.insert(
        "diffusion.memory_mask".into(),
        Tensor {
            shape: vec![8, 3],
            data: memory_mask,
        },
    );
    let mut mj = serde_json::json!({
        "pipeline": "diffusion_policy",
        "horizon": 8,
        "net": {"class": "ChiTransformer", "kwargs": {
            "act_dim": 2, "obs_dim": 3, "Ta": 8, "To": 2, "d_model": 16, "nhead": 2,
            "num_layers": 2, "p_drop_emb": 0.0, "p_drop_attn": 0.3, "n_cond_layers": 0,
            "timestep_emb_type": "positional"}},
        "cond": {"class": "IdentityCondition", "kwargs": {"dropout": 0.0}},
        "diffusion": {"class": "DDPM", "kwargs": {"diffusion_steps": 5}},
        "bounds": {"value": 1.0, "shape": [1, 8, 2]}
    });
    edit(&mut mj, &mut tensors);
    std::fs::write(
        dir.join("state_dict.safetensors"),
        scoreflow::weights::safetensors_bytes(&tensors, None).unwrap(),
    )
    .unwrap();
    std::fs::write(dir.join("model.json"), mj.to_string()).unwrap();
    dir
}

#[test]
fn a_chitransformer_folder_converts_and_samples() {
    let dir = folder("ok", |_, _| {});
    let model = dir.join("m.safetensors");
    run_ok(
        scoreflow()
            .args(["convert", "cleandiffuser"])
            .arg(&dir)
            .arg("-o")
            .arg(&model),
    );
    let m = CleanDiffuser::open(gpu(), &model).unwrap();
    assert_eq!(m.meta.diffusion.sampler, "ddpm");
    let cond: Vec<f32> = (0..3 * 6).map(|i| (i as f32 * 0.3).cos()).collect();
    let req = scoreflow::cd::CdRequest {
        condition: &cond,
        n: 3,
        seed: 2,
        ..Default::default()
    };
    let a = m.sample(&req).unwrap();
    assert_eq!(a.x0.len(), 3 * 8 * 2);
    // Legacy DDPM: every level, and the bounds clip the x0 prediction only.
    assert_eq!(
        (a.stats.submits, a.stats.readbacks, a.stats.evals),
        (1, 1, 5)
    );
    assert!(a.x0.iter().all(|v| v.is_finite()));
    let before = m.gpu().created.snapshot();
    let g = m
        .sample(&scoreflow::cd::CdRequest {
            w_cfg: Some(1.5),
            ..req.clone()
        })
        .unwrap();
    let g2 = m
        .sample(&scoreflow::cd::CdRequest {
            w_cfg: Some(1.5),
            ..req.clone()
        })
        .unwrap();
    assert!(m.gpu().created.snapshot() != before, "the CFG plan is new");
    assert_eq!(g.x0, g2.x0);
    assert_ne!(g.x0, a.x0);
}

#[test]
fn custom_masks_and_unsupported_options_are_typed_errors() {
    let convert = |dir: &std::path::Path| {
        scoreflow::convert::convert_cleandiffuser(dir, &Default::default())
            .map(|_| ())
            .unwrap_err()
            .to_string()
    };
    let e = convert(&folder("mask", |_, t| {
        // Entry [0, 2]: query 0 would see the second observation frame.
        t.get_mut("diffusion.memory_mask").unwrap().data[2] = 0.0
    }));
    assert!(e.contains("custom masks"), "{e}");
    let e = convert(&folder("enc", |m, _| {
        m["net"]["kwargs"]["n_cond_layers"] = 2.into()
    }));
    assert!(e.contains("n_cond_layers"), "{e}");
    let e = convert(&folder("ta", |m, _| m["horizon"] = 10.into()));
    assert!(e.contains("differs from net.kwargs.Ta"), "{e}");
    let e = convert(&folder("heads", |m, _| {
        m["net"]["kwargs"]["nhead"] = 3.into()
    }));
    assert!(e.contains("multiple of nhead 3"), "{e}");
}

#[test]
fn bench_takes_a_cleandiffuser_preset_name() {
    let out = run_ok(scoreflow().args([
        "bench",
        "dp_pusht_transformer",
        "--batch",
        "1",
        "--min-iters",
        "1",
        "--seconds",
        "0",
    ]));
    let r: serde_json::Value = serde_json::from_str(out.lines().next().unwrap()).unwrap();
    // ChiTransformer(d 256, 4 layers) under legacy DDPM T = 5: 11 per layer + 4.
    assert_eq!(r["layers"], 4, "{r}");
    assert_eq!(r["dispatches_per_eval"].as_f64(), Some(48.0), "{r}");
    assert_eq!(r["steps"], 5, "{r}");
}
