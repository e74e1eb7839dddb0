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
use std::path::Path;

/// `name` converted into a scratch folder of its own per `user` (tests
/// run in parallel, and a scratch folder is emptied when made).
fn converted(name: &str, user: &str) -> std::path::PathBuf {
    let dir = scratch(&format!("cd-dit-{name}-{user}"));
    convert_into(&fixtures().join("cleandiffuser").join(name), &dir)
}

/// `scoreflow convert cleandiffuser SRC -o DIR/model.safetensors`.
fn convert_into(src: &Path, dir: &Path) -> std::path::PathBuf {
    let out = dir.join("model.safetensors");
    run_ok(
        scoreflow()
            .args(["convert", "cleandiffuser"])
            .arg(src)
            .arg("-o")
            .arg(&out),
    );
    out
}

/// The folder of upstream golden runs `name` under tests/fixtures and its
/// cases.json (`count` cases).
fn golden_runs(name: &str, count: usize) -> (std::path::PathBuf, Vec<serde_json::Value>) {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures")
        .join(name);
    let cases: Vec<serde_json::Value> =
        serde_json::from_str(&std::fs::read_to_string(dir.join("cases.json")).unwrap()).unwrap();
    assert_eq!(cases.len(), count);
    (dir, cases)
}

#[test]
fn cli_samples_a_decision_diffuser_dit_with_inpainting() {
    let model = converted("dd_small", "cli");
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

/// `--schedule` names follow the process as upstream's do (a continuous
/// process takes the `_continuous` forms and fails on the others), and
/// `--output -` writes the same bytes to standard output.
#[test]
fn cli_step_schedules_follow_the_process_and_output_dash_is_stdout() {
    let model = converted("dd_small", "schedules");
    let dir = model.parent().unwrap().to_path_buf();
    let case = fixtures().join("cleandiffuser/cases/dd_small_quad_ddim10_w1.2");
    let input = case.join("input.safetensors");
    let run = |schedule: &str, output: &Path| {
        let mut cmd = scoreflow();
        cmd.arg("sample").arg(&model).arg("--input").arg(&input);
        cmd.arg("--output").arg(output);
        cmd.args(["--sampler", "ddim", "--steps", "10", "--guidance", "1.2"]);
        cmd.args(["--schedule", schedule]);
        cmd
    };
    let res = dir.join("quad.safetensors");
    run_ok(&mut run("quad_continuous", &res));
    let got = read(&res);
    let want = read_floats(&case.join("expected.safetensors"));
    let err = max_abs_diff(&got["x0"].data, &want["x0"].data);
    assert!(err < 1e-5, "{err:.2e}");
    // The discrete family's name: refused, naming the ones that apply.
    let other = dir.join("plain.safetensors");
    let e = run_err(&mut run("quad", &other));
    assert_has(
        &e,
        &["\"quad\"", "quad_continuous", "ContinuousDiffusionSDE"],
    );
    assert!(!other.exists());
    // Standard output: the file's bytes.
    let out = run("quad_continuous", Path::new("-")).output().unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert_eq!(out.stdout, std::fs::read(&res).unwrap());
    assert!(!Path::new("-").exists());
    // Where `-` is not an output `sample` can stream to: refused by name.
    let e = run_err(
        scoreflow()
            .args(["synth", "block_push", "-o", "-"])
            .current_dir(&dir),
    );
    assert_has(&e, &["--output", "sample --output"]);
    assert!(!dir.join("-").exists());
    // A batch size of 0 is named as the flag the user typed.
    let e = run_err(
        scoreflow()
            .arg("bench")
            .arg(&model)
            .args(["--batch", "1,0"]),
    );
    assert_has(&e, &["--batch", "\"1,0\"", "1 or more"]);
}

#[test]
fn mismatched_solvers_and_inputs_are_typed_errors() {
    // A device of its own: its allocation counter below must not see the
    // buffers of tests running beside it on the shared one.
    let own = scoreflow::Gpu::new().unwrap();
    let dd = CleanDiffuser::open(own.clone(), converted("dd_small", "errors")).unwrap();
    let rf = CleanDiffuser::open(own, converted("rf_dit_small", "errors")).unwrap();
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
    // Both models' folders give a fix_mask, so every call gives a prior.
    let why = err_text(dd.sample(&ok));
    assert!(why.contains("prior") && why.contains("fix_mask"), "{why}");
    let (dd_prior, rf_prior) = (vec![0.0f32; 2 * 40], vec![0.0f32; 2 * 25]);
    // obs is for a model with inverse dynamics, and must be [n, o_dim].
    match rf.sample(&CdRequest {
        obs: Some(&[0.0; 10]),
        prior: Some(&rf_prior),
        ..ok.clone()
    }) {
        Err(Error::BadInput { name, .. }) => assert_eq!(name, "obs"),
        other => panic!("{:?}", other.map(|o| o.x0.len())),
    }
    match dd.sample(&CdRequest {
        obs: Some(&[0.0; 9]),
        prior: Some(&dd_prior),
        ..ok.clone()
    }) {
        Err(Error::BadInput { name, .. }) => assert_eq!(name, "obs"),
        other => panic!("{:?}", other.map(|o| o.x0.len())),
    }
    // Both processes sample, with a seed, and repeat without allocating.
    for (m, prior) in [(&dd, &dd_prior), (&rf, &rf_prior)] {
        let r = CdRequest {
            w_cfg: Some(1.5),
            steps: Some(3),
            seed: 9,
            prior: Some(prior),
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

/// A copy of a fixture folder with its model.json edited by `edit`.
fn edited_folder(
    name: &str,
    tag: &str,
    edit: impl Fn(&mut serde_json::Value),
) -> std::path::PathBuf {
    let src = fixtures().join("cleandiffuser").join(name);
    let dir = scratch(&format!("cd-dit-{name}-{tag}"));
    for f in ["model.json", "state_dict.safetensors", "invdyn.safetensors"] {
        std::fs::copy(src.join(f), dir.join(f)).unwrap();
    }
    let path = dir.join("model.json");
    let mut mj: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    edit(&mut mj);
    std::fs::write(&path, mj.to_string()).unwrap();
    dir
}

#[test]
fn model_json_fix_mask_applies_to_every_call() {
    // dd_small's model.json: `fix_mask` {"shape": [8, 5], "rows": [0]}, the
    // pipeline's history inpainting, which upstream builds into the model.
    // Its own device: `mismatched_solvers_and_inputs_are_typed_errors`
    // counts the shared one's allocations.
    let gpu = scoreflow::Gpu::new().unwrap();
    let with_mask = CleanDiffuser::open(gpu.clone(), converted("dd_small", "mask")).unwrap();
    let without = edited_folder("dd_small", "nomask", |mj| {
        mj.as_object_mut().unwrap().remove("fix_mask");
    });
    let out = without.join("m.safetensors");
    convert_cli("cleandiffuser", &without, &out);
    let without = CleanDiffuser::open(gpu.clone(), &out).unwrap();
    // The same mask as upstream's constructor argument (nested lists).
    let kwarg = edited_folder("dd_small", "kwarg", |mj| {
        mj.as_object_mut().unwrap().remove("fix_mask");
        let rows: Vec<Vec<f32>> = (0..8).map(|r| vec![(r == 0) as u8 as f32; 5]).collect();
        mj["diffusion"]["kwargs"]["fix_mask"] = serde_json::json!(rows);
    });
    let out = kwarg.join("m.safetensors");
    convert_cli("cleandiffuser", &kwarg, &out);
    let kwarg = CleanDiffuser::open(gpu, &out).unwrap();

    let cond = [0.3f32, 0.9, -0.4];
    let mut mask = vec![0.0f32; 40];
    mask[..5].fill(1.0);
    let zeros = vec![0.0f32; 3 * 40];
    let prior: Vec<f32> = (0..120).map(|i| (i as f32 * 0.37).sin()).collect();
    let call = |m: &CleanDiffuser, prior: Option<&[f32]>, fix_mask: Option<&[f32]>| {
        m.sample(&CdRequest {
            condition: &cond,
            n: 3,
            prior,
            fix_mask,
            seed: 7,
            ..Default::default()
        })
    };
    // Neither given: upstream's sample(prior, ...) always takes a prior, so
    // a call on a model with a mask must give one.
    let why = err_text(call(&with_mask, None, None));
    assert!(
        why.contains("prior") && why.contains("5 of each sample's 40"),
        "{why}"
    );
    // The mask from model.json's {shape, rows} and from the kwarg agree.
    let default = call(&with_mask, Some(&zeros), None).unwrap().x0;
    assert_eq!(call(&kwarg, Some(&zeros), None).unwrap().x0, default);
    assert_eq!(
        default,
        call(&without, Some(&zeros), Some(&mask)).unwrap().x0
    );
    for s in 0..3 {
        assert_eq!(default[s * 40..s * 40 + 5], [0.0; 5]);
    }
    // A prior alone takes the model's mask.
    assert_eq!(
        call(&with_mask, Some(&prior), None).unwrap().x0,
        call(&without, Some(&prior), Some(&mask)).unwrap().x0
    );
    // The call's mask replaces the model's: zeros sample unmasked.
    let none = vec![0.0f32; 40];
    assert_eq!(
        call(&with_mask, Some(&prior), Some(&none)).unwrap().x0,
        call(&without, None, None).unwrap().x0
    );
    // Without a mask of its own, a prior alone is an error, as is a mask alone.
    assert!(err_text(call(&without, Some(&prior), None)).contains("fix_mask"));
    assert!(err_text(call(&with_mask, None, Some(&mask))).contains("prior"));
}

#[test]
fn bad_model_json_fix_masks_are_named() {
    // The converter's message for the edited folder `dir`.
    let convert_fails = |dir: &std::path::Path| {
        run_err(
            scoreflow()
                .args(["convert", "cleandiffuser"])
                .arg(dir)
                .arg("-o")
                .arg(dir.join("m.safetensors")),
        )
    };
    for (tag, edit, want) in [
        (
            "rows",
            serde_json::json!({"shape": [8, 5], "rows": [8]}),
            "fix_mask.rows",
        ),
        (
            "shape",
            serde_json::json!({"shape": [5, 8], "rows": [0]}),
            "[8, 5]",
        ),
        (
            "key",
            serde_json::json!({"shape": [8, 5], "rows": [0], "cols": [1]}),
            "fix_mask.cols",
        ),
    ] {
        let dir = edited_folder("dd_small", &format!("bad-{tag}"), |mj| {
            mj["fix_mask"] = edit.clone();
        });
        let msg = convert_fails(&dir);
        assert!(msg.contains(want), "{tag}: {msg}");
    }
    // A transposed kwarg mask (40 values, the wrong shape).
    let dir = edited_folder("dd_small", "bad-transposed", |mj| {
        mj.as_object_mut().unwrap().remove("fix_mask");
        mj["diffusion"]["kwargs"]["fix_mask"] = serde_json::json!(vec![vec![0.0; 8]; 5]);
    });
    let msg = convert_fails(&dir);
    assert!(msg.contains("shape [5, 8]"), "{msg}");
    let dir = edited_folder("dd_small", "bad-both", |mj| {
        mj["diffusion"]["kwargs"]["fix_mask"] = serde_json::json!(1.0);
    });
    let msg = convert_fails(&dir);
    assert!(msg.contains("give one"), "{msg}");
}

/// What a legacy pipeline would ignore is refused by name from the library
/// too (the CLI refuses the same flags): legacy DDPM runs all T levels and
/// has no step schedule; legacy EDM has no temperature, step schedule or
/// warm start.
#[test]
fn legacy_pipelines_refuse_what_they_would_ignore() {
    use scoreflow::cd::sde::StepSchedule;
    let ddpm = CleanDiffuser::open(gpu(), converted("dp_dit_small", "legacy")).unwrap();
    let edm = CleanDiffuser::open(gpu(), converted("edm_dit_small", "legacy")).unwrap();
    let t = ddpm.cfg.diffusion.diffusion_steps;
    let run = |m: &CleanDiffuser, r: CdRequest| {
        let cond = vec![0.1; m.cfg.backbone.cond_dim()];
        m.sample(&CdRequest {
            condition: &cond,
            n: 1,
            ..r
        })
    };
    let named = |r: scoreflow::Result<scoreflow::CdOutput>, name: &str| match r {
        Err(Error::BadOption { name: n, reason }) if n == name => reason,
        Err(e) => panic!("expected `{name}` refused, got {e}"),
        Ok(_) => panic!("expected `{name}` refused, got a result"),
    };
    let reason = named(
        run(
            &ddpm,
            CdRequest {
                steps: Some(t - 1),
                ..Default::default()
            },
        ),
        "steps",
    );
    assert_has(&reason, &[&format!("T = {t} levels"), &format!("give {t}")]);
    // T itself is what it runs: accepted, equal to the default.
    let given = run(
        &ddpm,
        CdRequest {
            steps: Some(t),
            ..Default::default()
        },
    )
    .unwrap();
    assert_eq!(given.x0, run(&ddpm, CdRequest::default()).unwrap().x0);
    let schedule = || CdRequest {
        step_schedule: Some(StepSchedule::Quad),
        ..Default::default()
    };
    assert_has(&named(run(&ddpm, schedule()), "step_schedule"), &["DDPM"]);
    assert_has(
        &named(run(&edm, schedule()), "step_schedule"),
        &["EDM", "Karras"],
    );
    let temperature = CdRequest {
        temperature: Some(0.5),
        ..Default::default()
    };
    assert_has(
        &named(run(&edm, temperature), "temperature"),
        &["sigma_max"],
    );
    // Diffusion-X is upstream's sample_x: extra Euler steps at the last level.
    let x = CdRequest {
        diffusion_x: 2,
        ..Default::default()
    };
    let plain = run(&edm, CdRequest::default()).unwrap().x0;
    assert_ne!(run(&edm, x).unwrap().x0, plain);
}

/// Legacy EDM's Diffusion-X is upstream's `sample_x`: `extra_sample_steps`
/// more Euler steps at the last level. Against upstream's own runs on the
/// edm_dit_small fixture (`scripts/edm_sample_x_golden.py`, Euler and Heun).
#[test]
fn legacy_edm_diffusion_x_matches_upstream_sample_x() {
    let m = CleanDiffuser::open(gpu(), converted("edm_dit_small", "sample_x")).unwrap();
    let (dir, cases) = golden_runs("edm_sample_x", 3);
    for case in &cases {
        let name = case["name"].as_str().unwrap();
        let t = read(&dir.join(format!("{name}.safetensors")));
        let n = t["x0"].shape[0];
        let out = m
            .sample(&CdRequest {
                condition: &t["condition"].data,
                n,
                solver: Some(case["solver"].as_str().unwrap().parse().unwrap()),
                steps: Some(case["steps"].as_u64().unwrap() as usize),
                w_cfg: Some(0.0),
                diffusion_x: case["extra_sample_steps"].as_u64().unwrap() as usize,
                init_noise: Some(&t["init_noise"].data),
                ..Default::default()
            })
            .unwrap();
        let err = max_abs_diff(&out.x0, &t["x0"].data);
        println!("{name}: x0 max abs {err:.2e}");
        assert!(err < 1e-5, "{name}: {err:.2e}");
    }
}

/// Legacy DDPM with a fractional fix_mask: upstream's predict_function masks
/// the prediction too (eps (1 - m), or x0 (1 - m) + x m), which a 0/1
/// mask's blend hides. Against upstream's own runs on dp_dit_small
/// (`scripts/ddpm_fractional_mask_golden.py`; its x0 case reads the same
/// weights as a data-predicting model).
#[test]
fn legacy_ddpm_fractional_fix_mask_matches_upstream() {
    let eps = CleanDiffuser::open(gpu(), converted("dp_dit_small", "fractional_mask")).unwrap();
    // The fixture with predict_noise false, converted as a user would.
    let dir = common::cd::edited_fixture("dp_dit_small", "cd-dit-fractional-x0", |mj| {
        mj["diffusion"]["kwargs"]["predict_noise"] = false.into()
    });
    let x0 = CleanDiffuser::open(gpu(), convert_into(&dir, &dir)).unwrap();
    let (dir, cases) = golden_runs("ddpm_fractional_mask", 3);
    for case in &cases {
        let name = case["name"].as_str().unwrap();
        let m = if case["predict_noise"].as_bool().unwrap() {
            &eps
        } else {
            &x0
        };
        let t = read(&dir.join(format!("{name}.safetensors")));
        let mask = &t["fix_mask"].data;
        assert!(
            mask.iter().any(|&v| v > 0.0 && v < 1.0),
            "{name}: no fraction"
        );
        let out = m
            .sample(&CdRequest {
                condition: &t["condition"].data,
                n: t["x0"].shape[0],
                temperature: Some(case["temperature"].as_f64().unwrap() as f32),
                w_cfg: Some(case["w_cfg"].as_f64().unwrap() as f32),
                prior: Some(&t["prior"].data),
                fix_mask: Some(mask),
                init_noise: Some(&t["init_noise"].data),
                step_noise: Some(&t["step_noise"].data),
                ..Default::default()
            })
            .unwrap();
        let err = max_abs_diff(&out.x0, &t["x0"].data);
        println!("{name}: x0 max abs {err:.2e}");
        assert!(err < 1e-5, "{name}: {err:.2e}");
    }
}
