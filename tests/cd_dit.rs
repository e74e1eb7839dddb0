//! CleanDiffuser DiT1d models through the CLI and the API: conversion of
//! the fixture folders, `scoreflow sample` with inpainting inputs, typed
//! errors for mismatched solvers and inputs, and no allocation on a
//! repeated call.

mod common;
use common::*;
use scoreflow::cd::sde::Solver;
use scoreflow::cd::{CdRequest, CleanDiffuser};
use scoreflow::weights::Tensor;
use scoreflow::Error;
use std::collections::BTreeMap;

fn converted(name: &str) -> std::path::PathBuf {
    let dir = scratch(&format!("cd-dit-{name}"));
    let out = dir.join("model.safetensors");
    run_ok(
        scoreflow()
            .args(["convert", "cleandiffuser"])
            .arg(fixtures().join("cleandiffuser").join(name))
            .arg("-o")
            .arg(&out),
    );
    out
}

#[test]
fn cli_samples_a_decision_diffuser_dit_with_inpainting() {
    let model = converted("dd_small");
    let dir = model.parent().unwrap().to_path_buf();
    let case = fixtures().join("cleandiffuser/cases/dd_small_ddim20_w1.2");
    let input = read(&case.join("input.safetensors"));
    let keep: BTreeMap<String, Tensor> = ["condition", "prior", "fix_mask", "init_noise", "obs"]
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
            .args(["--guidance", "1.2", "--input"])
            .arg(&inp)
            .arg("--output")
            .arg(&res),
    );
    let got = read(&res);
    let want = read_floats(&case.join("expected.safetensors"));
    // The file's defaults are the pipeline's: DDIM 20 steps, temperature 0.5.
    assert_eq!(got["x0"].shape, [3, 8, 5]);
    let err = max_abs_diff(&got["x0"].data, &want["x0"].data);
    assert!(err < 1e-5, "{err:.2e}");
    // The inverse dynamics' action from obs and the plan's row 1.
    assert_eq!(got["action"].shape, [3, 3]);
    let err = max_abs_diff(&got["action"].data, &want["action"].data);
    assert!(err < 1e-5, "action {err:.2e}");
    // Row 0 of every sample is the prior (fix_mask).
    for s in 0..3 {
        assert_eq!(
            got["x0"].data[s * 40..s * 40 + 5],
            input["prior"].data[s * 40..s * 40 + 5]
        );
    }
}

#[test]
fn mismatched_solvers_and_inputs_are_typed_errors() {
    let dd = CleanDiffuser::open(gpu(), converted("dd_small")).unwrap();
    let rf = CleanDiffuser::open(gpu(), converted("rf_dit_small")).unwrap();
    let cond = [0.8f32; 2];
    let ok = CdRequest {
        condition: &cond,
        n: 2,
        ..Default::default()
    };
    let option = |r: scoreflow::Result<scoreflow::cd::CdOutput>, what: &str| match r {
        Err(Error::BadOption { name, .. }) if name == what => {}
        other => panic!("expected a bad {what}, got {:?}", other.map(|o| o.x0.len())),
    };
    option(
        dd.sample(&CdRequest {
            solver: Some(Solver::Euler),
            ..ok.clone()
        }),
        "solver",
    );
    option(
        rf.sample(&CdRequest {
            solver: Some(Solver::Ddim),
            ..ok.clone()
        }),
        "solver",
    );
    match dd.sample(&CdRequest {
        condition: &cond[..1],
        ..ok.clone()
    }) {
        Err(Error::BadInput { name, .. }) => assert_eq!(name, "condition"),
        other => panic!("{:?}", other.map(|o| o.x0.len())),
    }
    let prior = vec![0.0f32; 2 * 40];
    match dd.sample(&CdRequest {
        prior: Some(&prior),
        fix_mask: Some(&[1.0; 5]),
        ..ok.clone()
    }) {
        Err(Error::BadInput { name, reason }) => {
            assert_eq!(name, "fix_mask");
            assert!(reason.contains("[8, 5]"), "{reason}");
        }
        other => panic!("{:?}", other.map(|o| o.x0.len())),
    }
    // obs is for a model with inverse dynamics, and must be [n, o_dim].
    match rf.sample(&CdRequest {
        obs: Some(&[0.0; 10]),
        ..ok.clone()
    }) {
        Err(Error::BadInput { name, .. }) => assert_eq!(name, "obs"),
        other => panic!("{:?}", other.map(|o| o.x0.len())),
    }
    match dd.sample(&CdRequest {
        obs: Some(&[0.0; 9]),
        ..ok.clone()
    }) {
        Err(Error::BadInput { name, .. }) => assert_eq!(name, "obs"),
        other => panic!("{:?}", other.map(|o| o.x0.len())),
    }
    // Both processes sample, with a seed, and repeat without allocating.
    for m in [&dd, &rf] {
        let r = CdRequest {
            w_cfg: Some(1.5),
            steps: Some(3),
            seed: 9,
            ..ok.clone()
        };
        let a = m.sample(&r).unwrap();
        let before = m.gpu().created.snapshot();
        let b = m.sample(&r).unwrap();
        assert_eq!(
            m.gpu().created.snapshot(),
            before,
            "a repeated call allocates"
        );
        assert_eq!(a.x0, b.x0);
        assert!(a.x0.iter().all(|v| v.is_finite()));
        assert_eq!((b.stats.submits, b.stats.readbacks), (1, 1));
    }
}
