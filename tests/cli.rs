//! The command-line contract: convert, info, sample on every DDIM case
//! (and the rest), errors on stderr with a non-zero exit.

mod common;
use common::*;
use std::path::Path;
use std::process::Command;

/// `scoreflow sample MODEL --input IN --output OUT EXTRA...`.
fn sample_cmd(model: &Path, input: &Path, output: &Path, extra: &[&str]) -> Command {
    let mut c = scoreflow();
    c.arg("sample")
        .arg(model)
        .arg("--input")
        .arg(input)
        .arg("--output")
        .arg(output)
        .args(extra);
    c
}

fn convert(dir: &Path, name: &str) -> std::path::PathBuf {
    let model = dir.join(format!("{name}.safetensors"));
    run_ok(
        scoreflow()
            .args(["convert", "beso"])
            .arg(fixtures().join("beso").join(name))
            .arg("-o")
            .arg(&model),
    );
    model
}

#[test]
fn convert_info_and_sample_every_case() {
    let dir = scratch("cli");
    let tiny = convert(&dir, "tiny");
    let odd = convert(&dir, "odd");
    let info: serde_json::Value =
        serde_json::from_str(&run_ok(scoreflow().arg("info").arg(&tiny))).unwrap();
    assert_eq!(info["architecture"], "beso_gpt");
    assert_eq!(info["config"]["embed_dim"], 64);
    assert_eq!(info["diffusion"]["sampler"], "ddim");
    for case in cases() {
        let model = if case.model() == "tiny" { &tiny } else { &odd };
        let out = dir.join(format!("{}.out.safetensors", case.name));
        let c = &case.json;
        let mut cmd = sample_cmd(model, &case.dir.join("input.safetensors"), &out, &[]);
        for (flag, key) in [("--sampler", "sampler"), ("--schedule", "schedule")] {
            cmd.arg(flag).arg(c[key].as_str().unwrap());
        }
        for (flag, key) in [
            ("--steps", "steps"),
            ("--sigma-min", "sigma_min"),
            ("--sigma-max", "sigma_max"),
            ("--guidance", "guidance"),
        ] {
            cmd.arg(flag).arg(c[key].to_string());
        }
        cmd.args(["--rho", "7"]);
        run_ok(&mut cmd);
        let got = read(&out);
        let err = max_abs_diff(&got["x0"].data, &case.expected["x0"].data);
        println!("cli {:<28} {err:.3e}", case.name);
        assert!(err <= 1e-4, "{}: {err}", case.name);
        assert_eq!(got["x0"].shape, case.expected["x0"].shape);
        assert_eq!(
            got["actions"].shape,
            vec![case.batch(), case.expected["x0"].shape[2]]
        );
    }
}

#[test]
fn cli_errors_go_to_stderr_with_nonzero_exit() {
    let dir = scratch("cli-errors");
    let tiny = convert(&dir, "tiny");
    let input = fixtures().join("beso/cases/tiny_ddim_exp3/input.safetensors");
    let odd_input = fixtures().join("beso/cases/odd_ddim_exp3/input.safetensors");
    let out = dir.join("o.safetensors");
    let sample = |extra: &[&str], input: &Path| sample_cmd(&tiny, input, &out, extra);
    assert!(
        run_err(&mut sample(&["--sampler", "nope"], &input)).contains("unknown sampler \"nope\"")
    );
    assert!(run_err(&mut sample(&["--steps", "0"], &input)).contains("steps"));
    assert!(run_err(&mut sample(&["--sigma-min", "2"], &input)).contains("--sigma-max"));
    assert!(run_err(&mut sample(&[], &odd_input)).contains("obs_dim is 6"));
    let e = run_err(&mut sample(&[], Path::new("/nonexistent.safetensors")));
    assert!(e.contains("/nonexistent.safetensors"), "{e}");
    let e = run_err(
        scoreflow()
            .arg("info")
            .arg(fixtures().join("beso/tiny/config.yaml")),
    );
    assert!(e.starts_with("error:"), "{e}");
    let e = run_err(
        scoreflow()
            .args(["convert", "diffuser9"])
            .arg(&dir)
            .arg("-o")
            .arg(&out),
    );
    assert!(e.contains("beso"), "{e}");
    assert!(!out.exists(), "no output is written on error");
}

#[test]
fn integer_inputs_are_refused_with_the_tensor_named() {
    let dir = scratch("cli-dtype");
    let tiny = convert(&dir, "tiny");
    // obs as int64: a dtype the engine does not take.
    let data: Vec<u8> = (0..4 * 3 * 6).flat_map(|i: i64| i.to_le_bytes()).collect();
    let goal: Vec<u8> = (0..4 * 6)
        .flat_map(|i: i32| (i as f32).to_le_bytes())
        .collect();
    let views = vec![
        (
            "obs",
            safetensors::tensor::TensorView::new(safetensors::Dtype::I64, vec![4, 3, 6], &data)
                .unwrap(),
        ),
        (
            "goal",
            safetensors::tensor::TensorView::new(safetensors::Dtype::F32, vec![4, 1, 6], &goal)
                .unwrap(),
        ),
    ];
    let input = dir.join("int.safetensors");
    std::fs::write(&input, safetensors::serialize(views, None).unwrap()).unwrap();
    let e = run_err(&mut sample_cmd(&tiny, &input, &dir.join("o"), &[]));
    assert!(
        e.contains("`obs`") && e.contains("I64") && e.contains("floating-point"),
        "{e}"
    );
}

#[test]
fn bench_prints_the_contract_fields_and_a_kernel_profile() {
    let dir = scratch("cli_bench");
    let tiny = convert(&dir, "tiny");
    let rows = bench_rows(
        &tiny,
        &[
            "--batch",
            "1,3",
            "--guidance",
            "1,1.25",
            "--min-iters",
            "2",
            "--seconds",
            "0",
            "--profile",
        ],
    );
    assert_eq!(rows.len(), 4, "{rows:?}");
    for (r, (batch, guidance)) in rows.iter().zip([(1, 1.0), (1, 1.25), (3, 1.0), (3, 1.25)]) {
        for key in [
            "adapter",
            "model",
            "sampler",
            "median_s",
            "p99_s",
            "actions_per_s",
        ] {
            assert!(!r[key].is_null(), "{key} missing: {r}");
        }
        assert_eq!(r["batch"], batch);
        assert_eq!(r["guidance"].as_f64(), Some(guidance));
        assert_eq!(r["steps"], 3);
        assert!(r["p99_s"].as_f64() >= r["median_s"].as_f64());
        assert_eq!(r["submits_per_call"], 1);
        assert_eq!(r["readbacks_per_call"], 1);
        assert_eq!(r["passes_per_call"], 1);
        // tiny has 2 layers: 7 each plus embedding, gather, LayerNorm, head.
        assert_eq!(r["layers"], 2);
        assert_eq!(r["dispatches_per_eval"].as_f64(), Some(18.0));
        // Where the adapter has timestamps: every kernel the call ran, in ms.
        if let Some(kernels) = r["kernel_ms"].as_object() {
            for k in [
                "Linear",
                "LayerNorm",
                "Attention",
                "BesoEmbed",
                "Precond",
                "GatherRows",
            ] {
                let ms = kernels[k].as_f64().unwrap_or(-1.0);
                assert!(ms >= 0.0 && ms.is_finite(), "{k}: {ms}");
            }
            let sum: f64 = kernels.values().map(|v| v.as_f64().unwrap()).sum();
            assert!(sum > 0.0 && r["device_ms"].as_f64().unwrap() > 0.0);
        }
    }
}

/// Writes `tensors` (name, shape, data) as a sample input file.
fn write_input(path: &Path, tensors: &[(&str, Vec<usize>, Vec<f32>)]) {
    let map: std::collections::BTreeMap<String, scoreflow::weights::Tensor> = tensors
        .iter()
        .map(|(name, shape, data)| {
            let t = scoreflow::weights::Tensor {
                shape: shape.clone(),
                data: data.clone(),
            };
            (name.to_string(), t)
        })
        .collect();
    std::fs::write(
        path,
        scoreflow::weights::safetensors_bytes(&map, None).unwrap(),
    )
    .unwrap();
}

#[test]
fn cli_checks_shapes_options_and_outputs() {
    let dir = scratch("cli-shapes");
    let tiny = convert(&dir, "tiny");
    let fixture = read(&fixtures().join("beso/cases/tiny_ddim_exp3/input.safetensors"));
    // B = 4, t = 3, S = 6, G = 1, A = 3.
    let (obs, goal, x_init) = (&fixture["obs"], &fixture["goal"], &fixture["x_init"]);
    let base = |extra: Vec<(&'static str, Vec<usize>, Vec<f32>)>| {
        let mut t = vec![
            ("obs", obs.shape.clone(), obs.data.clone()),
            ("goal", goal.shape.clone(), goal.data.clone()),
        ];
        t.extend(extra);
        t
    };
    let out = dir.join("out.safetensors");
    let sample = |input: &Path, extra: &[&str]| sample_cmd(&tiny, input, &out, extra);
    // Right element counts in the wrong layout are refused, naming the tensor.
    let bad = dir.join("bad.safetensors");
    for (name, shape) in [
        ("x_init", vec![4, 3, 3, 1]),
        ("x_init", vec![36]),
        ("goal", vec![4, 6, 1]),
        ("step_noise", vec![4, 3, 3, 3]),
    ] {
        let len = shape.iter().product();
        let mut t = base(vec![]);
        t.retain(|(n, _, _)| *n != name);
        t.push((name, shape.clone(), vec![0.1; len]));
        write_input(&bad, &t);
        let e = run_err(&mut sample(&bad, &[]));
        assert!(
            e.contains(&format!("input `{name}`")) && e.contains("expected"),
            "{e}"
        );
    }
    // The same values in the documented layout run.
    let good = dir.join("good.safetensors");
    write_input(
        &good,
        &base(vec![("x_init", x_init.shape.clone(), x_init.data.clone())]),
    );
    run_ok(&mut sample(&good, &[]));
    // A negative option value after a space parses (the engine judges it).
    run_ok(&mut sample(&good, &["--guidance", "-0.5"]));
    // An option the sampler does not take is reported, not silently dropped.
    let o = sample(&good, &["--sampler", "ddim", "--s-churn", "5"])
        .output()
        .unwrap();
    assert!(o.status.success());
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(
        stderr.contains("--s-churn is not used by sampler ddim"),
        "{stderr}"
    );
    // Upstream BESO's `dpmpp_2m_sde` key is another sampler: said so.
    let o = sample(&good, &["--sampler", "dpmpp_2m_sde"])
        .output()
        .unwrap();
    assert!(o.status.success());
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(stderr.contains("`--sampler dpmpp_sde`"), "{stderr}");
    // The output may not overwrite an input; the input stays as it was.
    let before = std::fs::read(&good).unwrap();
    assert!(run_err(&mut sample_cmd(&tiny, &good, &good, &[])).contains("refusing to overwrite"));
    assert_eq!(std::fs::read(&good).unwrap(), before);
    // A hard link to the input is named as given, and as the input's.
    let link = dir.join("link.safetensors");
    std::fs::hard_link(&good, &link).unwrap();
    let e = run_err(&mut sample_cmd(&tiny, &good, &link, &[]));
    assert!(
        e.contains("refusing to overwrite")
            && e.contains("link.safetensors: it is the same file as"),
        "{e}"
    );
    assert_eq!(std::fs::read(&good).unwrap(), before);
    // Nor may convert's output be one of the files it reads.
    let run = dir.join("run");
    std::fs::create_dir_all(&run).unwrap();
    for f in ["model_state_dict.pth", "state_dict.safetensors"] {
        std::fs::copy(fixtures().join("beso/tiny").join(f), run.join(f)).unwrap();
    }
    copy_dir(&fixtures().join("beso/tiny/.hydra"), &run.join(".hydra"));
    let sd = std::fs::read(run.join("state_dict.safetensors")).unwrap();
    let e = run_err(
        scoreflow()
            .args(["convert", "beso"])
            .arg(&run)
            .arg("-o")
            .arg(run.join("state_dict.safetensors")),
    );
    assert!(e.contains("refusing to overwrite"), "{e}");
    assert_eq!(
        std::fs::read(run.join("state_dict.safetensors")).unwrap(),
        sd
    );
    // A failed write says so.
    let missing = dir.join("no/such/dir/o.safetensors");
    assert!(run_err(&mut sample_cmd(&tiny, &good, &missing, &[])).contains("cannot write"));
}

#[test]
fn cli_refuses_what_a_decision_diffuser_would_ignore() {
    let dir = scratch("cli-dd");
    let model = dir.join("dd.safetensors");
    run_ok(
        scoreflow()
            .args(["convert", "dd"])
            .arg(fixtures().join("decision_diffuser/tiny"))
            .arg("-o")
            .arg(&model),
    );
    let info: serde_json::Value =
        serde_json::from_str(&run_ok(scoreflow().arg("info").arg(&model))).unwrap();
    let (h, o) = (
        info["config"]["horizon"].as_u64().unwrap() as usize,
        info["config"]["obs_dim"].as_u64().unwrap() as usize,
    );
    let input = dir.join("in.safetensors");
    let out = dir.join("out.safetensors");
    let sample = |extra: &[&str]| sample_cmd(&model, &input, &out, extra);
    write_input(&input, &[("cond_obs", vec![2, o], vec![0.1; 2 * o])]);
    run_ok(&mut sample(&[]));
    for flag in ["--eta", "--s-churn", "--extra-steps", "--steps"] {
        let e = run_err(&mut sample(&[flag, "1"]));
        assert!(e.contains(flag) && e.contains("Decision Diffuser"), "{e}");
    }
    // x_noise [B, O, H] instead of [B, H, O].
    write_input(
        &input,
        &[
            ("cond_obs", vec![2, o], vec![0.1; 2 * o]),
            ("x_noise", vec![2, o, h], vec![0.0; 2 * o * h]),
            ("step_noise", vec![1, 2, h, o], vec![0.0; 2 * o * h]),
        ],
    );
    let e = run_err(&mut sample(&[]));
    assert!(
        e.contains("input `x_noise`") && e.contains("[B, H, O]"),
        "{e}"
    );
}

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        std::fs::copy(e.path(), to.join(e.file_name())).unwrap();
    }
}

#[test]
fn cli_injects_noise_into_a_model_without_observations() {
    // The analytic mixture (obs_dim 0, window T = 2, A = 3): t is its window,
    // whatever obs says, so x_init is [B, T, A].
    let dir = scratch("cli-gmm");
    let diffusion = scoreflow::weights::DiffusionDefaults {
        sigma_data: 1.0,
        sigma_min: 0.01,
        sigma_max: 10.0,
        rho: 7.0,
        sampler: "ddim".into(),
        schedule: "karras".into(),
        steps: 4,
        guidance: 1.0,
    };
    let (meta, tensors) = scoreflow::model::gmm::model(
        &[0.5, 0.5],
        &[
            1.0, 0.0, -1.0, 0.5, 0.0, 0.0, -1.0, 0.0, 1.0, -0.5, 0.0, 0.0,
        ],
        &[0.3, 0.4],
        2,
        3,
        diffusion,
    );
    let model = dir.join("gmm.safetensors");
    scoreflow::weights::write_model(&model, &meta, &tensors).unwrap();
    let input = dir.join("in.safetensors");
    write_input(
        &input,
        &[
            ("obs", vec![2, 1, 0], vec![]),
            ("goal", vec![2, 0, 0], vec![]),
            ("x_init", vec![2, 2, 3], vec![0.5; 12]),
        ],
    );
    let out = dir.join("out.safetensors");
    run_ok(&mut sample_cmd(&model, &input, &out, &[]));
    assert_eq!(read(&out)["x0"].shape, vec![2, 2, 3]);
    // convert overwrites an earlier model file, but no other existing file.
    let run = fixtures().join("beso/tiny");
    let target = dir.join("model.safetensors");
    for _ in 0..2 {
        run_ok(
            scoreflow()
                .args(["convert", "beso"])
                .arg(&run)
                .arg("-o")
                .arg(&target),
        );
    }
    let other = dir.join("notes.txt");
    std::fs::write(&other, "keep me").unwrap();
    let e = run_err(
        scoreflow()
            .args(["convert", "beso"])
            .arg(&run)
            .arg("-o")
            .arg(&other),
    );
    assert!(e.contains("refusing to overwrite"), "{e}");
    assert_eq!(std::fs::read_to_string(&other).unwrap(), "keep me");
    // A file of the checkpoint folder is named as one.
    let copy = dir.join("run_copy");
    std::fs::create_dir_all(copy.join(".hydra")).unwrap();
    for f in ["model_state_dict.pth", ".hydra/config.yaml"] {
        std::fs::copy(run.join(f), copy.join(f)).unwrap();
    }
    let config = copy.join(".hydra/config.yaml");
    let before = std::fs::read(&config).unwrap();
    let e = run_err(
        scoreflow()
            .args(["convert", "beso"])
            .arg(&copy)
            .arg("-o")
            .arg(&config),
    );
    assert!(e.contains("a file of the checkpoint folder"), "{e}");
    assert_eq!(std::fs::read(&config).unwrap(), before);
}

#[test]
fn temperature_reaches_cleandiffuser_and_is_refused_elsewhere() {
    let dir = scratch("cli-temp");
    let model = dir.join("idql.safetensors");
    convert_cli(
        "cleandiffuser",
        &fixtures().join("cleandiffuser/idql_small"),
        &model,
    );
    // idql_small: obs 4 -> act 2 (README); deterministic DDIM from injected noise.
    let (n, obs, act) = (3, 4, 2);
    let input = dir.join("in.safetensors");
    write_input(
        &input,
        &[
            (
                "condition",
                vec![n, obs],
                (0..n * obs).map(|i| i as f32 * 0.1).collect(),
            ),
            (
                "init_noise",
                vec![n, act],
                (0..n * act).map(|i| 1.0 - i as f32 * 0.3).collect(),
            ),
        ],
    );
    let x0 = |extra: &[&str], tag: &str| {
        let out = dir.join(format!("{tag}.safetensors"));
        run_ok(&mut sample_cmd(
            &model,
            &input,
            &out,
            &[&["--sampler", "ddim"], extra].concat(),
        ));
        read(&out)["x0"].data.clone()
    };
    let default = x0(&[], "default");
    // A discrete process takes the plain step schedule names only.
    assert_eq!(x0(&["--schedule", "uniform"], "uniform"), default);
    let e = run_err(&mut sample_cmd(
        &model,
        &input,
        &dir.join("qc.safetensors"),
        &["--schedule", "quad_continuous"],
    ));
    assert_has(
        &e,
        &[
            "\"quad_continuous\"",
            "quad, cat_cos",
            "DiscreteDiffusionSDE",
        ],
    );
    // The pipeline's 0.5, given explicitly, is the default; 1.0 differs.
    assert_eq!(x0(&["--temperature", "0.5"], "t05"), default);
    assert_ne!(x0(&["--temperature", "1.0"], "t1"), default);
    // BESO has no temperature.
    let beso = convert(&dir, "tiny");
    let e = run_err(&mut sample_cmd(
        &beso,
        &input,
        &dir.join("b.safetensors"),
        &["--temperature", "1"],
    ));
    assert!(
        e.contains("--temperature") && e.contains("CleanDiffuser models only"),
        "{e}"
    );
}

#[test]
fn a_model_without_a_condition_needs_no_condition_tensor() {
    let dir = scratch("cli-nocond");
    let model = dir.join("diffuser.safetensors");
    run_ok(
        scoreflow()
            .args(["synth", "diffuser_hopper", "-o"])
            .arg(&model),
    );
    // JannerUNet1d without a condition net: horizon 32, 14 channels.
    let noise: Vec<f32> = (0..2 * 32 * 14)
        .map(|i| ((i % 13) as f32 - 6.0) * 0.2)
        .collect();
    let (a, b) = (dir.join("a.safetensors"), dir.join("b.safetensors"));
    write_input(&a, &[("init_noise", vec![2, 32, 14], noise.clone())]);
    write_input(
        &b,
        &[
            ("condition", vec![2, 0], vec![]),
            ("init_noise", vec![2, 32, 14], noise),
        ],
    );
    let x0 = |input: &Path, tag: &str| {
        let out = dir.join(format!("{tag}.safetensors"));
        run_ok(&mut sample_cmd(
            &model,
            input,
            &out,
            &["--sampler", "ddim", "--steps", "2"],
        ));
        read(&out)["x0"].clone()
    };
    let (xa, xb) = (x0(&a, "oa"), x0(&b, "ob"));
    assert_eq!(xa.shape, vec![2, 32, 14]);
    assert_eq!(xa.data, xb.data);
    // Without noise or prior there is no n: the error says what to give.
    let c = dir.join("c.safetensors");
    write_input(&c, &[("fix_mask", vec![32, 14], vec![0.0; 32 * 14])]);
    let e = run_err(&mut sample_cmd(
        &model,
        &c,
        &dir.join("oc.safetensors"),
        &[],
    ));
    assert!(e.contains("to set n"), "{e}");
}

#[test]
fn cli_protects_files_and_checks_bench_and_demo_options() {
    let dir = scratch("cli-protect");
    let tiny = convert(&dir, "tiny");
    let case = fixtures().join("beso/cases/tiny_ddim_exp3/input.safetensors");
    let fixture = read(&case);
    let (obs, goal) = (&fixture["obs"], &fixture["goal"]);
    let input = dir.join("in.safetensors");
    write_input(
        &input,
        &[
            ("obs", obs.shape.clone(), obs.data.clone()),
            ("goal", goal.shape.clone(), goal.data.clone()),
        ],
    );
    let out = dir.join("out.safetensors");
    // A hard link to an input (or to the model) is that input.
    #[cfg(unix)]
    for target in [&input, &tiny] {
        let link = dir.join("link.safetensors");
        let _ = std::fs::remove_file(&link);
        std::fs::hard_link(target, &link).unwrap();
        let before = std::fs::read(target).unwrap();
        let e = run_err(&mut sample_cmd(&tiny, &input, &link, &[]));
        assert!(e.contains("refusing to overwrite"), "{e}");
        assert_eq!(std::fs::read(target).unwrap(), before);
    }
    // synth replaces an earlier model file only.
    let notes = dir.join("notes.txt");
    std::fs::write(&notes, "mine").unwrap();
    let e = run_err(scoreflow().args(["synth", "block_push", "-o"]).arg(&notes));
    assert!(e.contains("not a scoreflow model file"), "{e}");
    assert_eq!(std::fs::read_to_string(&notes).unwrap(), "mine");
    // step_noise of the wrong shape: the message gives the right one
    // (3 steps x 1 draw of euler_ancestral, B 4, t 3, A 3).
    let bad = dir.join("bad.safetensors");
    write_input(
        &bad,
        &[
            ("obs", obs.shape.clone(), obs.data.clone()),
            ("goal", goal.shape.clone(), goal.data.clone()),
            ("step_noise", vec![4, 3, 3, 3], vec![0.1; 108]),
        ],
    );
    let e = run_err(&mut sample_cmd(
        &tiny,
        &bad,
        &out,
        &["--sampler", "euler_ancestral", "--steps", "3"],
    ));
    assert!(e.contains("= [3, 4, 3, 3]"), "{e}");
    // bench: bad counts and sizes are errors, not panics or aborts.
    for (args, want) in [
        (vec!["--min-iters", "0"], "--min-iters"),
        (vec!["--seconds", "nan"], "--seconds"),
        (vec!["--batch", "1000000000"], "split it into several calls"),
        (vec!["--dispatches-per-submit", "0"], "0 is not in 1.."),
    ] {
        let e = run_err(scoreflow().arg("bench").arg(&tiny).args(&args));
        assert!(e.contains(want), "{args:?}: {e}");
    }
    // Split submits show in bench's counters.
    let out = scoreflow()
        .arg("bench")
        .arg(&tiny)
        .args(["--batch", "2", "--seconds", "0", "--min-iters", "1"])
        .args(["--dispatches-per-submit", "5"])
        .output()
        .unwrap();
    assert!(out.status.success());
    let row: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let (submits, dispatches) = (
        row["submits_per_call"].as_u64().unwrap(),
        row["dispatches_per_call"].as_u64().unwrap(),
    );
    assert_eq!(submits, dispatches.div_ceil(5), "{row}");
    // A bad value is named by the flag that set it.
    let e = run_err(
        scoreflow()
            .arg("bench")
            .arg(&tiny)
            .args(["--guidance", "nan"]),
    );
    assert!(e.contains("`--guidance`"), "{e}");
    // ...and only by a flag bench has: a bad default sigma_min is the
    // option's own name (bench has no --sigma-min).
    let (mut meta, tensors) =
        scoreflow::convert::convert_beso(&fixtures().join("beso/tiny"), None).unwrap();
    meta.diffusion.sigma_min = -1.0;
    let bad_default = dir.join("bad_default.safetensors");
    scoreflow::weights::write_model(&bad_default, &meta, &tensors).unwrap();
    let e = run_err(
        scoreflow()
            .arg("bench")
            .arg(&bad_default)
            .args(["--seconds", "0"]),
    );
    assert!(
        e.contains("`sigma_min`") && !e.contains("--sigma-min"),
        "{e}"
    );
    let e = run_err(scoreflow().args(["bench", "no_such_preset"]));
    assert!(e.contains("kitchen, block_push"), "{e}");
    // demo: the picture may not replace the model or a file that is not a
    // picture, its folder must exist, and --temperature is CleanDiffuser's.
    let demo = |args: &[&str]| {
        let mut c = scoreflow();
        c.args(["demo", "--episodes", "1"]).args(args);
        c
    };
    let model = tiny.to_str().unwrap();
    let e = run_err(&mut demo(&["--model", model, "--svg", model]));
    assert!(e.contains("refusing to overwrite"), "{e}");
    let e = run_err(&mut demo(&["--svg", notes.to_str().unwrap()]));
    assert!(e.contains("not an SVG"), "{e}");
    // A model of other sizes is refused by what the point mass needs.
    let e = run_err(&mut demo(&["--model", model, "--svg", "/dev/null"]));
    assert!(e.contains("the demo's point mass needs"), "{e}");
    // A folder is named as one.
    let e = run_err(&mut demo(&["--svg", dir.to_str().unwrap()]));
    assert!(e.contains("it is a folder; expected a file path"), "{e}");
    // Any XML file is not a picture: its first element must be <svg.
    let pom = dir.join("pom.xml");
    let xml = "<?xml version=\"1.0\"?>\n<!-- a build file -->\n<project></project>\n";
    std::fs::write(&pom, xml).unwrap();
    let e = run_err(&mut demo(&["--svg", pom.to_str().unwrap()]));
    assert!(e.contains("not an SVG"), "{e}");
    assert_eq!(std::fs::read_to_string(&pom).unwrap(), xml);
    // An SVG with a doctype whose internal subset holds '>'s is a picture.
    let dtd_svg = dir.join("dtd.svg");
    std::fs::write(
        &dtd_svg,
        "<?xml version=\"1.0\"?>\n<!DOCTYPE svg [ <!ENTITY e \"x\"> ]>\n<svg></svg>",
    )
    .unwrap();
    run_ok(&mut demo(&["--svg", dtd_svg.to_str().unwrap()]));
    // An earlier picture (BOM, declaration, comment first) is replaced.
    let old_svg = dir.join("old.svg");
    std::fs::write(
        &old_svg,
        "\u{feff}<?xml version=\"1.0\"?><!-- x --><svg></svg>",
    )
    .unwrap();
    run_ok(&mut demo(&["--svg", old_svg.to_str().unwrap()]));
    assert_eq!(std::fs::read_to_string(&notes).unwrap(), "mine");
    let e = run_err(&mut demo(&[
        "--svg",
        dir.join("no/x.svg").to_str().unwrap(),
    ]));
    assert!(e.contains("does not exist"), "{e}");
    let e = run_err(&mut demo(&["--temperature", "0.5"]));
    assert!(e.contains("--temperature"), "{e}");
    // A closed pipe ends the command quietly (it panicked): the read end is
    // closed before the command starts, so its first write fails.
    #[cfg(unix)]
    {
        let (reader, writer) = std::io::pipe().unwrap();
        drop(reader);
        let o = scoreflow().arg("samplers").stdout(writer).output().unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!err.contains("panicked"), "{err}");
        assert!(o.status.success(), "{:?}: {err}", o.status);
    }
}

#[test]
fn sample_replaces_only_an_earlier_output() {
    let dir = scratch("cli-output-policy");
    let tiny = convert(&dir, "tiny");
    let fixture = read(&fixtures().join("beso/cases/tiny_ddim_exp3/input.safetensors"));
    let input = dir.join("in.safetensors");
    write_input(
        &input,
        &[
            (
                "obs",
                fixture["obs"].shape.clone(),
                fixture["obs"].data.clone(),
            ),
            (
                "goal",
                fixture["goal"].shape.clone(),
                fixture["goal"].data.clone(),
            ),
        ],
    );
    let out = dir.join("out.safetensors");
    run_ok(&mut sample_cmd(&tiny, &input, &out, &[]));
    // A second run replaces its own earlier output...
    run_ok(&mut sample_cmd(&tiny, &input, &out, &["--seed", "3"]));
    // A device holds nothing to lose.
    #[cfg(unix)]
    run_ok(&mut sample_cmd(&tiny, &input, Path::new("/dev/null"), &[]));
    // ...but not a note, another model or another run's inputs.
    let other_input = dir.join("in2.safetensors");
    std::fs::copy(&input, &other_input).unwrap();
    let note = dir.join("notes.txt");
    std::fs::write(&note, "mine").unwrap();
    let other_model = dir.join("other.safetensors");
    std::fs::copy(&tiny, &other_model).unwrap();
    // A user's file whose tensors happen to have our output names.
    let recorded = dir.join("recorded.safetensors");
    write_input(&recorded, &[("actions", vec![3, 2], vec![1.0; 6])]);
    for victim in [&note, &other_model, &other_input, &recorded] {
        let before = std::fs::read(victim).unwrap();
        let e = run_err(&mut sample_cmd(&tiny, &input, victim, &[]));
        assert!(e.contains("not an earlier sample output"), "{e}");
        assert_eq!(std::fs::read(victim).unwrap(), before);
    }
}

/// Inputs with no end (/dev/zero) are refused before reading, and an
/// existing output is judged by its first bytes: a 4 GiB file of the
/// user's is refused at once (it was read whole, and /dev/full grew the
/// process until memory ran out); devices are fine as outputs.
#[test]
fn endless_inputs_and_huge_outputs_are_judged_without_reading_them() {
    let dir = scratch("cli-endless");
    let model = convert(&dir, "tiny");
    for args in [
        vec!["info", "/dev/zero"],
        vec![
            "sample",
            model.to_str().unwrap(),
            "--input",
            "/dev/zero",
            "--output",
            "/dev/null",
        ],
    ] {
        let e = run_err(scoreflow().args(&args));
        assert!(
            e.contains("cannot read /dev/zero: it is a device"),
            "{args:?}: {e}"
        );
    }
    let e = run_err(scoreflow().arg("info").arg(&dir));
    assert!(e.contains("it is a folder"), "{e}");

    let big = dir.join("big.bin");
    let f = std::fs::File::create(&big).unwrap();
    f.set_len(4 << 30).unwrap();
    drop(f);
    let started = std::time::Instant::now();
    let e = run_err(scoreflow().args(["synth", "kitchen", "-o"]).arg(&big));
    assert!(
        e.contains("refusing to overwrite") && e.contains("not a scoreflow model file"),
        "{e}"
    );
    let e = run_err(&mut sample_cmd(&model, &model, &big, &[]));
    assert!(e.contains("refusing to overwrite"), "{e}");
    assert!(
        started.elapsed().as_secs() < 20,
        "took {:?}",
        started.elapsed()
    );
    assert_eq!(std::fs::metadata(&big).unwrap().len(), 4 << 30);
    std::fs::remove_file(&big).unwrap();
    // A model written to a device, as a sample output may be.
    run_ok(scoreflow().args(["synth", "block_push", "-o", "/dev/null"]));
    // A pipe ends when its writer does: `--input <(gen)` works.
    let input = dir.join("in.safetensors");
    write_input(
        &input,
        &[
            ("obs", vec![2, 3, 6], vec![0.1; 36]),
            ("goal", vec![2, 1, 6], vec![0.2; 12]),
        ],
    );
    let fifo = dir.join("in.fifo");
    let made = Command::new("mkfifo").arg(&fifo).status();
    if made.is_ok_and(|s| s.success()) {
        let (from, to) = (input.clone(), fifo.clone());
        let writer = std::thread::spawn(move || std::fs::write(to, std::fs::read(from).unwrap()));
        let out = dir.join("piped.safetensors");
        run_ok(&mut sample_cmd(&model, &fifo, &out, &["--seed", "3"]));
        writer.join().unwrap().unwrap();
        let direct = dir.join("direct.safetensors");
        run_ok(&mut sample_cmd(&model, &input, &direct, &["--seed", "3"]));
        assert_eq!(read(&out)["actions"].data, read(&direct)["actions"].data);
    }
    // One batch row per episode: a count past Policy's bound is an error, not an abort.
    let e = run_err(scoreflow().args(["demo", "--episodes", "100000000"]));
    assert!(e.contains("expected 1 to 1048576 episodes"), "{e}");
}

/// Warm start from the command line: `warm_start_reference` with
/// `--warm-start-level` gives what the library's `CdRequest::warm_start`
/// gives for the same seed; either alone is an error naming the other, and
/// other models refuse the flag.
#[test]
fn warm_start_reaches_cleandiffuser_from_the_cli() {
    let dir = scratch("cli-warm");
    let model = dir.join("idql.safetensors");
    convert_cli(
        "cleandiffuser",
        &fixtures().join("cleandiffuser/idql_small"),
        &model,
    );
    let (n, obs, act) = (3, 4, 2);
    let condition: Vec<f32> = (0..n * obs).map(|i| i as f32 * 0.1).collect();
    let reference: Vec<f32> = (0..n * act).map(|i| 0.5 - i as f32 * 0.15).collect();
    let input = dir.join("in.safetensors");
    write_input(
        &input,
        &[
            ("condition", vec![n, obs], condition.clone()),
            ("warm_start_reference", vec![n, act], reference.clone()),
        ],
    );
    let out = dir.join("out.safetensors");
    let args = ["--sampler", "ddim", "--steps", "5", "--seed", "11"];
    run_ok(&mut sample_cmd(
        &model,
        &input,
        &out,
        &[&args[..], &["--warm-start-level", "0.4"]].concat(),
    ));
    let cli = read(&out)["x0"].data.clone();

    let cd = scoreflow::cd::CleanDiffuser::open(gpu(), &model).unwrap();
    let request = |level: f64| scoreflow::cd::CdRequest {
        condition: &condition,
        n,
        solver: Some(scoreflow::cd::sde::Solver::Ddim),
        steps: Some(5),
        seed: 11,
        warm_start: Some(scoreflow::cd::WarmStart {
            reference: &reference,
            level,
        }),
        ..Default::default()
    };
    assert_eq!(cli, cd.sample(&request(0.4)).unwrap().x0);
    // The level matters (so the equality above is not the no-warm-start result).
    assert_ne!(cli, cd.sample(&request(0.9)).unwrap().x0);

    let e = run_err(&mut sample_cmd(
        &model,
        &input,
        &dir.join("a.safetensors"),
        &args,
    ));
    assert!(
        e.contains("--warm-start-level") && e.contains("missing"),
        "{e}"
    );
    let plain = dir.join("plain.safetensors");
    write_input(&plain, &[("condition", vec![n, obs], condition.clone())]);
    let e = run_err(&mut sample_cmd(
        &model,
        &plain,
        &dir.join("b.safetensors"),
        &[&args[..], &["--warm-start-level", "0.4"]].concat(),
    ));
    assert!(
        e.contains("warm_start_reference") && e.contains("missing"),
        "{e}"
    );
    let e = run_err(&mut sample_cmd(
        &model,
        &input,
        &dir.join("c.safetensors"),
        &[&args[..], &["--warm-start-level", "0"]].concat(),
    ));
    assert!(e.contains("--warm-start-level"), "{e}");
    let beso = convert(&dir, "tiny");
    let e = run_err(&mut sample_cmd(
        &beso,
        &plain,
        &dir.join("d.safetensors"),
        &["--warm-start-level", "0.4"],
    ));
    assert!(
        e.contains("--warm-start-level") && e.contains("CleanDiffuser models only"),
        "{e}"
    );
}

/// step_noise given to a sampler that draws none (ddim, or euler without
/// churn) is shape-checked and then ignored, aloud; a stochastic one uses it.
#[test]
fn step_noise_a_sampler_does_not_use_is_warned_about() {
    let dir = scratch("cli-unused-noise");
    let model = convert(&dir, "tiny");
    let input = dir.join("in.safetensors");
    write_input(
        &input,
        &[
            ("obs", vec![2, 3, 6], vec![0.1; 36]),
            ("goal", vec![2, 1, 6], vec![0.2; 12]),
            ("step_noise", vec![3, 2, 3, 3], vec![0.5; 54]),
        ],
    );
    let stderr = |extra: &[&str], tag: &str| {
        let out = sample_cmd(
            &model,
            &input,
            &dir.join(format!("{tag}.safetensors")),
            extra,
        )
        .output()
        .unwrap();
        assert!(out.status.success(), "{tag}");
        String::from_utf8_lossy(&out.stderr).into_owned()
    };
    let steps = ["--steps", "3"];
    let e = stderr(&[&steps[..], &["--sampler", "ddim"]].concat(), "ddim");
    assert!(e.contains("step_noise is not used by sampler ddim"), "{e}");
    let e = stderr(&[&steps[..], &["--sampler", "euler"]].concat(), "euler");
    assert!(e.contains("sampler euler without --s-churn"), "{e}");
    // Ignored means ignored: its values are not checked either (a NaN
    // there was said to be ignored and then refused).
    let mut noise = vec![0.5; 54];
    noise[7] = f32::NAN;
    let nan_input = dir.join("nan.safetensors");
    write_input(
        &nan_input,
        &[
            ("obs", vec![2, 3, 6], vec![0.1; 36]),
            ("goal", vec![2, 1, 6], vec![0.2; 12]),
            ("step_noise", vec![3, 2, 3, 3], noise),
        ],
    );
    let out = sample_cmd(&model, &nan_input, &dir.join("nan-out.safetensors"), &steps)
        .output()
        .unwrap();
    let e = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success() && e.contains("ignored"), "{e}");
    // --seed with every draw given (x_init, and ddim draws nothing else) is
    // said to be without effect; without --seed nothing is said.
    let x_input = dir.join("x.safetensors");
    write_input(
        &x_input,
        &[
            ("obs", vec![2, 3, 6], vec![0.1; 36]),
            ("goal", vec![2, 1, 6], vec![0.2; 12]),
            ("x_init", vec![2, 3, 3], vec![0.3; 18]),
        ],
    );
    for (seed, said) in [(&["--seed", "3"][..], true), (&[][..], false)] {
        let args = [&steps[..], &["--sampler", "ddim"], seed].concat();
        let out = sample_cmd(&model, &x_input, &dir.join("x-out.safetensors"), &args)
            .output()
            .unwrap();
        let e = String::from_utf8_lossy(&out.stderr);
        assert!(out.status.success(), "{e}");
        assert_eq!(e.contains("--seed is not used"), said, "{seed:?}: {e}");
    }
    for extra in [
        &["--sampler", "euler", "--s-churn", "0.5"][..],
        &["--sampler", "euler_ancestral"],
    ] {
        let e = stderr(&[&steps[..], extra].concat(), extra[1]);
        assert!(!e.contains("step_noise"), "{extra:?}: {e}");
    }
}

/// Under an address-space limit (`ulimit -v`, as batch schedulers set) the
/// memory check counts the limit, not only the host's free memory: a batch
/// past it is TooLarge, not an allocation abort (SIGABRT) in the middle.
#[cfg(target_os = "linux")]
#[test]
fn an_address_space_limit_is_part_of_the_memory_check() {
    let Some(free) = scoreflow::gpu::host_memory_available() else {
        return;
    };
    // demo: about 500 bytes a row, so 1.3e7 rows need about 6.1 GiB, past
    // the limit itself whatever the process's own size (about 2.6 GiB of
    // address space here at start).
    let limit_kib = 5_000_000u64;
    if free < 2 * limit_kib * 1024 {
        eprintln!("skipped: {free} bytes free leaves no room above the limit to test");
        return;
    }
    let model = Path::new(env!("CARGO_MANIFEST_DIR")).join("weights/demo.safetensors");
    let out = Command::new("sh")
        .arg("-c")
        .arg(format!(
            "ulimit -v {limit_kib} && exec \"$0\" bench \"$1\" --batch 13000000 --min-iters 1 --seconds 0"
        ))
        .arg(env!("CARGO_BIN_EXE_scoreflow"))
        .arg(&model)
        .output()
        .unwrap();
    let e = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{e}");
    assert!(e.contains("too large") && e.contains("needs about"), "{e}");
}

/// bench sizes its host inputs before building them (a huge batch aborted
/// in the allocation), and a pipe of garbage is refused as such.
#[test]
fn endless_pipes_and_huge_bench_batches_are_refused() {
    let Some(free) = scoreflow::gpu::host_memory_available() else {
        return; // not Linux: no figure to check against
    };
    let dir = scratch("cli-endless-pipe");
    let model = convert(&dir, "tiny");
    // bench: a batch whose inputs alone pass the free memory (tiny: 24 + 9
    // values a row) is TooLarge before anything is allocated.
    // Up to twice the free memory (other tests free and take memory
    // meanwhile), within the 2^32-value result bound (18 values a row).
    let batch = (2 * free / (33 * 4)).min((1 << 32) / 18).to_string();
    let e =
        run_err(
            scoreflow()
                .arg("bench")
                .arg(&model)
                .args(["--batch", &batch, "--seconds", "0"]),
        );
    // Refused with a size, not an abort: by the host check before the inputs
    // are built, or on a machine with over 31 GB free by the engine's.
    assert!(e.contains("too large") && e.contains("needs about"), "{e}");
    // Feeding a FIFO past half the free memory would take minutes here, so
    // the cap is not exercised; a short pipe of garbage is read and refused.
    let fifo = dir.join("zeros.fifo");
    if Command::new("mkfifo")
        .arg(&fifo)
        .status()
        .is_ok_and(|s| s.success())
    {
        let to = fifo.clone();
        let writer = std::thread::spawn(move || std::fs::write(to, vec![0u8; 1 << 20]));
        let e = run_err(scoreflow().arg("info").arg(&fifo));
        writer.join().unwrap().unwrap();
        assert!(e.contains("safetensors") || e.contains("header"), "{e}");
    }
}

/// A legacy EDM model has no warm start: its reference input is refused by
/// name at once (it used to ask for the level, which was then refused).
#[test]
fn a_legacy_model_refuses_a_warm_start_reference_by_name() {
    let dir = scratch("cli-warm-legacy");
    let model = dir.join("edm.safetensors");
    convert_cli(
        "cleandiffuser",
        &fixtures().join("cleandiffuser/edm_dit_small"),
        &model,
    );
    // edm_dit_small: obs 4 x obs_steps 2 -> horizon 6 x act 3.
    let n = 2;
    let input = dir.join("in.safetensors");
    write_input(
        &input,
        &[
            ("condition", vec![n, 8], vec![0.1; n * 8]),
            ("warm_start_reference", vec![n, 6, 3], vec![0.2; n * 18]),
        ],
    );
    let e = run_err(&mut sample_cmd(
        &model,
        &input,
        &dir.join("o.safetensors"),
        &[],
    ));
    assert!(
        e.contains("warm_start_reference") && e.contains("legacy EDM model has no warm start"),
        "{e}"
    );
}

/// `info` shows a step schedule only where `sample --schedule` takes one:
/// not for the legacy EDM (or DDPM) pipelines.
#[test]
fn info_shows_no_step_schedule_for_legacy_pipelines() {
    let dir = scratch("cli-info-legacy");
    for (fixture, has_schedule) in [("edm_dit_small", false), ("idql_small", true)] {
        let model = dir.join(format!("{fixture}.safetensors"));
        convert_cli(
            "cleandiffuser",
            &fixtures().join("cleandiffuser").join(fixture),
            &model,
        );
        let info: serde_json::Value =
            serde_json::from_str(&run_ok(scoreflow().arg("info").arg(&model))).unwrap();
        assert_eq!(
            info["diffusion"].get("schedule").is_some(),
            has_schedule,
            "{fixture}: {info}"
        );
    }
    // The name `--schedule` takes for the process, also for a file that
    // recorded the plain name for a continuous-time model (as files did
    // before the two families were told apart).
    let dd = dir.join("dd_small.safetensors");
    convert_cli(
        "cleandiffuser",
        &fixtures().join("cleandiffuser/dd_small"),
        &dd,
    );
    let mut file = scoreflow::weights::ModelFile::open(&dd).unwrap();
    assert_eq!(file.meta.diffusion.schedule, "uniform_continuous");
    file.meta.diffusion.schedule = "uniform".into();
    let tensors: std::collections::BTreeMap<_, _> = file.tensors.clone().into_iter().collect();
    let old = dir.join("dd_old.safetensors");
    scoreflow::weights::write_model(&old, &file.meta, &tensors).unwrap();
    for (model, want) in [(&dd, "uniform_continuous"), (&old, "uniform_continuous")] {
        let info: serde_json::Value =
            serde_json::from_str(&run_ok(scoreflow().arg("info").arg(model))).unwrap();
        assert_eq!(info["diffusion"]["schedule"], want, "{}", model.display());
    }
    let idql = dir.join("idql_small.safetensors");
    let info: serde_json::Value =
        serde_json::from_str(&run_ok(scoreflow().arg("info").arg(&idql))).unwrap();
    assert_eq!(info["diffusion"]["schedule"], "uniform");
}

#[test]
fn a_model_without_goal_tokens_ignores_upstreams_goal_aloud() {
    // Upstream's DiffusionGPT without goal conditioning still takes the
    // workspace's [B, G, S] goal and ignores it; sample does the same and
    // says so, with results equal to those without a goal.
    let dir = scratch("cli-no-goal");
    let cfg = scoreflow::model::beso_gpt::BesoGptConfig {
        obs_dim: 5,
        action_dim: 2,
        embed_dim: 24,
        n_layers: 1,
        n_heads: 2,
        obs_seq_len: 3,
        goal_seq_len: 0,
        linear_output: true,
    };
    let (meta, tensors) = scoreflow::model::beso_gpt::random_model(&cfg, 3);
    let model = dir.join("g0.safetensors");
    scoreflow::weights::write_model(&model, &meta, &tensors).unwrap();
    let obs: Vec<f32> = (0..2 * 3 * 5).map(|i| (i as f32 * 0.37).sin()).collect();
    let x_init = vec![0.5; 2 * 3 * 2];
    let (plain, with_goal) = (dir.join("plain.safetensors"), dir.join("goal.safetensors"));
    write_input(
        &plain,
        &[
            ("obs", vec![2, 3, 5], obs.clone()),
            ("x_init", vec![2, 3, 2], x_init.clone()),
        ],
    );
    write_input(
        &with_goal,
        &[
            ("obs", vec![2, 3, 5], obs.clone()),
            ("goal", vec![2, 2, 5], vec![0.7; 20]),
            ("x_init", vec![2, 3, 2], x_init.clone()),
        ],
    );
    let (out_plain, out_goal) = (dir.join("o1.safetensors"), dir.join("o2.safetensors"));
    run_ok(&mut sample_cmd(&model, &plain, &out_plain, &[]));
    let mut cmd = sample_cmd(&model, &with_goal, &out_goal, &[]);
    let out = cmd.output().unwrap();
    assert!(out.status.success(), "{out:?}");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains("no goal tokens") && stderr.contains("ignored"),
        "{stderr}"
    );
    assert_eq!(read(&out_plain)["x0"].data, read(&out_goal)["x0"].data);
    // A goal of the wrong width is still refused, by name.
    let bad = dir.join("bad.safetensors");
    write_input(
        &bad,
        &[
            ("obs", vec![2, 3, 5], obs),
            ("goal", vec![2, 2, 4], vec![0.7; 16]),
        ],
    );
    let e = run_err(&mut sample_cmd(
        &model,
        &bad,
        &dir.join("o3.safetensors"),
        &[],
    ));
    assert!(e.contains("goal"), "{e}");
}

#[test]
fn bench_runs_min_iters_refuses_repeats_and_names_its_flags() {
    let dir = scratch("cli_bench_flags");
    let tiny = convert(&dir, "tiny");
    // --min-iters past the 1000-call cap of --seconds is honoured.
    let rows = bench_rows(
        &tiny,
        &["--batch", "1", "--min-iters", "1001", "--seconds", "0"],
    );
    assert_eq!(rows[0]["iters"], 1001, "{:?}", rows[0]);
    // So few calls use under 0.1 s of CPU: no cpu figure rather than 0.
    let rows = bench_rows(
        &tiny,
        &["--batch", "1", "--min-iters", "1", "--seconds", "0"],
    );
    let cpu = &rows[0]["cpu_s_per_call"];
    assert!(cpu.is_null(), "{cpu}");
    let bench = |extra: &[&str]| {
        let mut c = scoreflow();
        c.arg("bench").arg(&tiny).args(extra);
        run_err(&mut c)
    };
    let e = bench(&["--batch", "1,2,1"]);
    assert!(e.contains("--batch") && e.contains("twice"), "{e}");
    let e = bench(&["--guidance", "1.25,1.25"]);
    assert!(e.contains("--guidance") && e.contains("twice"), "{e}");
    let e = bench(&["--sampler", "foo"]);
    assert!(
        e.contains("--sampler") && e.contains("unknown sampler"),
        "{e}"
    );
    let e = bench(&["--min-iters", "1000001"]);
    assert!(e.contains("--min-iters"), "{e}");
    // Decision Diffuser models profile per kernel too, where the adapter
    // has timestamps: the U-Net's kernels and the DDPM step.
    let dd = dir.join("dd.safetensors");
    convert_cli("dd", &fixtures().join("decision_diffuser/tiny"), &dd);
    let rows = bench_rows(&dd, &["--profile", "--min-iters", "1", "--seconds", "0"]);
    if let Some(kernels) = rows[0]["kernel_ms"].as_object() {
        assert!(kernels.len() >= 3, "{kernels:?}");
        for (k, ms) in kernels {
            let ms = ms.as_f64().unwrap_or(-1.0);
            assert!(ms >= 0.0 && ms.is_finite(), "{k}: {ms}");
        }
        assert!(rows[0]["device_ms"].as_f64().unwrap() > 0.0);
    }
}

/// A NaN churn bound names its own flag and what it expects.
#[test]
fn a_nan_churn_bound_names_its_flag() {
    let dir = scratch("cli-nan-tmax");
    let model = convert(&dir, "tiny");
    let input = dir.join("in.safetensors");
    write_input(
        &input,
        &[
            ("obs", vec![1, 3, 6], vec![0.1; 18]),
            ("goal", vec![1, 1, 6], vec![0.2; 6]),
        ],
    );
    for flag in ["--s-tmin", "--s-tmax"] {
        let args = ["--sampler", "euler", "--s-churn", "0.5", flag, "nan"];
        let e = run_err(&mut sample_cmd(
            &model,
            &input,
            &dir.join("o.safetensors"),
            &args,
        ));
        assert!(e.contains(flag) && e.contains("expected a sigma"), "{e}");
        assert!(!e.contains("--s-tmin/--s-tmax"), "{e}");
    }
}

/// A file that is not a model says what it looks like: a sample input given
/// as the model (arguments swapped), or an unconverted state_dict.
#[test]
fn a_file_that_is_no_model_says_what_it_looks_like() {
    let dir = scratch("cli-not-a-model");
    let input = dir.join("in.safetensors");
    write_input(
        &input,
        &[
            ("obs", vec![1, 3, 6], vec![0.1; 18]),
            ("goal", vec![1, 1, 6], vec![0.2; 6]),
        ],
    );
    let model = convert(&dir, "tiny");
    let e = run_err(&mut sample_cmd(
        &input,
        &model,
        &dir.join("o.safetensors"),
        &[],
    ));
    assert!(
        e.contains("`goal`, `obs` (a sample input or output file?)"),
        "{e}"
    );
    let raw = fixtures().join("beso/tiny/state_dict.safetensors");
    let e = run_err(scoreflow().arg("info").arg(&raw));
    assert!(
        e.contains("raw state_dict") && e.contains("scoreflow convert"),
        "{e}"
    );
}
