//! CleanDiffuser PearceMlp (DiffusionBC) through the CLI: conversion of the
//! fixture folder, `scoreflow sample --extra-steps 3` (DDPM.sample_x) on a
//! fixture case, and typed errors for unsupported configurations.

mod common;
use common::*;
use scoreflow::weights::Tensor;
use std::collections::BTreeMap;

#[test]
fn cli_samples_a_diffusion_bc_pearce_with_extra_steps() {
    let dir = scratch("cd-pearce-cli");
    let model = dir.join("model.safetensors");
    run_ok(
        scoreflow()
            .args(["convert", "cleandiffuser"])
            .arg(fixtures().join("cleandiffuser/dbc_pearce_small"))
            .arg("-o")
            .arg(&model),
    );
    let case = fixtures().join("cleandiffuser/cases/dbc_pearce_small_ddpm10_x3");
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
            .args(["--extra-steps", "3", "--input"])
            .arg(&inp)
            .arg("--output")
            .arg(&res),
    );
    let got = read(&res);
    let want = read_floats(&case.join("expected.safetensors"));
    assert_eq!(got["x0"].shape, want["x0"].shape);
    // This case moves by 1.9e-5 for 1e-6 input noise (three t = 0 repeats).
    let err = max_abs_diff(&got["x0"].data, &want["x0"].data);
    assert!(err < 7.6e-5, "{err:.2e}");
    // Without the extra steps it is a different (DDPM.sample) result.
    run_ok(
        scoreflow()
            .arg("sample")
            .arg(&model)
            .arg("--input")
            .arg(&inp)
            .arg("--output")
            .arg(&res),
    );
    assert!(max_abs_diff(&read(&res)["x0"].data, &want["x0"].data) > 1e-3);
}

#[test]
fn unsupported_pearce_configurations_are_typed_errors() {
    let src = fixtures().join("cleandiffuser/dbc_pearce_small");
    let mj: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(src.join("model.json")).unwrap()).unwrap();
    type Edit = fn(&mut serde_json::Value);
    let edits: [(&str, Edit, &str); 3] = [
        (
            "cond",
            // Its own kwargs: PearceObsCondition's are not IdentityCondition's.
            |m| m["cond"] = serde_json::json!({"class": "IdentityCondition"}),
            "PearceObsCondition",
        ),
        (
            "emb",
            |m| m["cond"]["kwargs"]["emb_dim"] = 16.into(),
            "cond.kwargs.emb_dim = 16",
        ),
        (
            "hidden",
            |m| m["net"]["kwargs"]["hidden_dim"] = 18.into(),
            "hidden_dim 18",
        ),
    ];
    for (name, edit, needle) in edits {
        let dir = scratch(&format!("cd-pearce-{name}"));
        std::fs::copy(
            src.join("state_dict.safetensors"),
            dir.join("state_dict.safetensors"),
        )
        .unwrap();
        let mut m = mj.clone();
        edit(&mut m);
        std::fs::write(dir.join("model.json"), m.to_string()).unwrap();
        let e = scoreflow::convert::convert_cleandiffuser(&dir, &Default::default())
            .map(|_| ())
            .unwrap_err()
            .to_string();
        assert!(e.contains(needle), "{name}: {e}");
    }
}
