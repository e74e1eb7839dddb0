//! CleanDiffuser ChiUNet1d (DiffusionPolicy's U-Net) through the CLI and the
//! API: conversion of the fixture folder, `scoreflow sample` on a fixture
//! case, typed errors for unsupported configurations and bad requests, CFG
//! over the observation condition, and no allocation on a repeated call.

mod common;
use common::*;
use scoreflow::cd::sde::Solver;
use scoreflow::cd::{CdRequest, CleanDiffuser};
use scoreflow::weights::Tensor;
use scoreflow::Error;
use std::collections::BTreeMap;

fn converted(dir: &std::path::Path) -> std::path::PathBuf {
    let out = dir.join("model.safetensors");
    run_ok(
        scoreflow()
            .args(["convert", "cleandiffuser"])
            .arg(fixtures().join("cleandiffuser/dp_chiunet_small"))
            .arg("-o")
            .arg(&out),
    );
    out
}

#[test]
fn cli_samples_a_diffusion_policy_chiunet() {
    let dir = scratch("cd-chiunet-cli");
    let model = converted(&dir);
    let case = fixtures().join("cleandiffuser/cases/dp_chiunet_small_ddpm5");
    let input = read(&case.join("input.safetensors"));
    let keep: BTreeMap<String, Tensor> = ["condition", "init_noise", "step_noise"]
        .iter()
        .map(|k| (k.to_string(), input[*k].clone()))
        .collect();
    let inp = dir.join("in.safetensors");
    std::fs::write(
        &inp,
        scoreflow::weights::safetensors_bytes(&keep, None).unwrap(),
    )
    .unwrap();
    let res = dir.join("out.safetensors");
    run_ok(
        scoreflow()
            .arg("sample")
            .arg(&model)
            .arg("--input")
            .arg(&inp)
            .arg("--output")
            .arg(&res),
    );
    let got = read(&res);
    let want = read_floats(&case.join("expected.safetensors"));
    // The file's defaults: legacy DDPM over its 5 levels, temperature 1.
    assert_eq!(got["x0"].shape, [3, 8, 2]);
    let err = max_abs_diff(&got["x0"].data, &want["x0"].data);
    assert!(err < 1e-5, "{err:.2e}");
    // The info command names the backbone.
    let info = run_ok(scoreflow().arg("info").arg(&model));
    assert!(info.contains("ChiUNet1d"), "{info}");
    // bench: legacy DDPM's 5 levels are its steps; 4 residual blocks per level.
    let out = run_ok(scoreflow().arg("bench").arg(&model).args([
        "--batch",
        "2",
        "--min-iters",
        "1",
        "--seconds",
        "0",
    ]));
    let r: serde_json::Value = serde_json::from_str(out.lines().next().unwrap()).unwrap();
    assert_eq!(r["steps"], 5, "{r}");
    assert_eq!(r["layers"], 12, "{r}");
    assert_eq!(
        (
            r["submits_per_call"].as_u64(),
            r["readbacks_per_call"].as_u64()
        ),
        (Some(1), Some(1))
    );
}

/// The fixture folder with `model.json` edited by `edit`.
fn edited(name: &str, edit: impl Fn(&mut serde_json::Value)) -> std::path::PathBuf {
    common::cd::edited_fixture("dp_chiunet_small", &format!("cd-chiunet-{name}"), edit)
}

#[test]
fn unsupported_configurations_are_typed_errors() {
    let convert = |dir: &std::path::Path| {
        scoreflow::convert::convert_cleandiffuser(dir, &Default::default())
            .map(|_| ())
            .unwrap_err()
            .to_string()
    };
    let e = convert(&edited("local", |m| {
        m["net"]["kwargs"]["obs_as_global_cond"] = false.into()
    }));
    assert!(e.contains("obs_as_global_cond"), "{e}");
    let e = convert(&edited("horizon", |m| m["horizon"] = 6.into()));
    assert!(e.contains("power of 2"), "{e}");
    // Sizes no product may overflow from (a sample of 2^62 values).
    let e = convert(&edited("huge", |m| m["horizon"] = (1u64 << 61).into()));
    assert!(
        e.contains("horizon 2305843009213693952: expected 1 to 65536"),
        "{e}"
    );
    let e = convert(&edited("timeparams", |m| {
        m["net"]["kwargs"]["timestep_emb_params"] = serde_json::json!({"max_positions": 1000})
    }));
    assert!(e.contains("timestep_emb_params"), "{e}");
    let e = convert(&edited("kernel", |m| {
        m["net"]["kwargs"]["kernel_size"] = 4.into()
    }));
    assert!(e.contains("kernel_size 4"), "{e}");
    let e = convert(&edited("cond", |m| {
        m["cond"]["class"] = "MLPCondition".into()
    }));
    assert!(e.contains("IdentityCondition"), "{e}");
    // A wider model_dim than the weights: every misshapen tensor is named.
    let e = convert(&edited("width", |m| {
        m["net"]["kwargs"]["model_dim"] = 24.into()
    }));
    assert!(e.contains("diffusion.downs.0.0.conv1.0.weight"), "{e}");
    // A first width factor upstream's final_conv cannot take is named as
    // the config's fault (it was a misshapen final_conv tensor).
    let e = convert(&edited("mult", |m| {
        m["net"]["kwargs"]["dim_mult"] = serde_json::json!([2, 2])
    }));
    assert!(e.contains("dim_mult starts with 2"), "{e}");
    assert!(!e.contains("final_conv.3.weight"), "{e}");
    let e = convert(&edited("rows", |m| {
        m["fix_mask"] = serde_json::json!({"shape": [8, 2], "rows": [8]})
    }));
    assert!(e.contains("from -8 to 7"), "{e}");
}

#[test]
fn requests_cfg_and_repeats() {
    let dir = scratch("cd-chiunet-api");
    // A device of its own: the allocation counter below sees no other test.
    let m = CleanDiffuser::open(scoreflow::Gpu::new().unwrap(), converted(&dir)).unwrap();
    let cond: Vec<f32> = (0..12).map(|i| (i as f32 * 0.7).sin()).collect();
    let ok = CdRequest {
        condition: &cond,
        n: 2,
        seed: 3,
        ..Default::default()
    };
    match m.sample(&CdRequest {
        solver: Some(Solver::Ddim),
        ..ok.clone()
    }) {
        Err(Error::BadOption { name, .. }) => assert_eq!(name, "solver"),
        other => panic!("{:?}", other.map(|o| o.x0.len())),
    }
    match m.sample(&CdRequest {
        condition: &cond[..7],
        ..ok.clone()
    }) {
        Err(Error::BadInput { name, .. }) => assert_eq!(name, "condition"),
        other => panic!("{:?}", other.map(|o| o.x0.len())),
    }
    // CFG runs both halves as one batch: w = 1 and w = 0 are its ends.
    let at = |w: f32| {
        m.sample(&CdRequest {
            w_cfg: Some(w),
            ..ok.clone()
        })
        .unwrap()
    };
    let (c, u, g) = (at(1.0), at(0.0), at(1.5));
    assert_ne!(c.x0, u.x0, "the condition must matter");
    assert!(g.x0.iter().all(|v| v.is_finite()));
    assert_eq!(g.stats.submits, 1);
    // No allocation on a repeated call, and the same result.
    let before = m.gpu().created.snapshot();
    let g2 = at(1.5);
    assert_eq!(
        m.gpu().created.snapshot(),
        before,
        "a repeated call allocates"
    );
    assert_eq!(g.x0, g2.x0);
}
