//! Decision Diffuser loading, conversion, errors and the GPU-noise path
//! (parity with upstream is tests/dd_parity.rs).

mod common;
use common::*;
use scoreflow::dd::{DdRequest, DecisionDiffuser, ARCHITECTURE};
use scoreflow::weights::{model_bytes, ModelFile, ModelMeta, Tensor};
use scoreflow::Error;
use std::collections::BTreeMap;
use std::path::PathBuf;

fn dd_dir(name: &str) -> PathBuf {
    fixtures().join("decision_diffuser").join(name)
}

fn converted(name: &str) -> (ModelMeta, BTreeMap<String, Tensor>) {
    scoreflow::convert::convert_dd(&dd_dir(name), &Default::default()).unwrap()
}

fn file_of(meta: &ModelMeta, tensors: &BTreeMap<String, Tensor>) -> ModelFile {
    let bytes = model_bytes(meta, tensors).unwrap();
    ModelFile::from_bytes(PathBuf::from("test.safetensors"), &bytes).unwrap()
}

fn load(
    meta: &ModelMeta,
    tensors: &BTreeMap<String, Tensor>,
) -> scoreflow::Result<DecisionDiffuser> {
    DecisionDiffuser::from_file(gpu(), &file_of(meta, tensors))
}

#[test]
fn config_is_inferred_from_the_tensors_and_config_json() {
    for (name, o, a, h, dim, mults, hidden, n) in [
        ("tiny", 4, 2, 12, 16, vec![1, 4, 8], 32, 20),
        ("odd", 7, 3, 24, 24, vec![1, 2, 3, 4], 40, 50),
    ] {
        let (meta, tensors) = converted(name);
        assert_eq!(meta.architecture, ARCHITECTURE);
        let cfg: scoreflow::dd::DdConfig = serde_json::from_value(meta.config.clone()).unwrap();
        assert_eq!(
            (
                cfg.obs_dim,
                cfg.action_dim,
                cfg.horizon,
                cfg.dim,
                cfg.inv_hidden,
                cfg.n_timesteps
            ),
            (o, a, h, dim, hidden, n),
            "{name}"
        );
        assert_eq!(cfg.dim_mults, mults, "{name}");
        assert_eq!(cfg.test_ret, 0.9);
        assert_eq!(meta.diffusion.guidance, 1.2);
        assert_eq!(meta.diffusion.steps, n);
        // The parameter count of the fixtures' README (buffers and loss weights aside).
        let params: usize = tensors
            .iter()
            .filter(|(k, _)| k.starts_with("model.") || k.starts_with("inv_model."))
            .map(|(_, t)| t.data.len())
            .sum();
        let want = if name == "tiny" { 940_726 } else { 897_762 };
        assert_eq!(params, want, "{name}: parameters");
    }
}

#[test]
fn the_torch_checkpoint_gives_its_ema_weights() {
    let dir = dd_dir("tiny");
    let (_, from_pt) =
        scoreflow::convert::convert_dd(&dir.join("checkpoint/state.pt"), &Default::default())
            .unwrap();
    let (_, from_st) =
        scoreflow::convert::convert_dd(&dir.join("state_dict.safetensors"), &Default::default())
            .unwrap();
    assert_eq!(from_pt.len(), from_st.len());
    for (k, t) in &from_st {
        let p = &from_pt[k];
        assert_eq!(p.shape, t.shape, "{k}");
        assert!(
            p.data
                .iter()
                .zip(&t.data)
                .all(|(a, b)| a.to_bits() == b.to_bits()),
            "{k}: state.pt['ema'] differs from state_dict.safetensors"
        );
    }
    // 'model' (the raw weights) is a different dict: reading it would fail the cases.
    let path = dir.join("checkpoint/state.pt");
    let bytes = std::fs::read(&path).unwrap();
    let raw = scoreflow::convert::pickle::read_torch_zip_entry(&path, &bytes, "model").unwrap();
    let bias = "model.final_conv.1.bias";
    assert_ne!(raw[bias].data, from_st[bias].data);
    match scoreflow::convert::pickle::read_torch_zip_entry(&path, &bytes, "nope") {
        Err(Error::Checkpoint { reason, .. }) => {
            assert!(
                reason.contains("no `nope` entry") && reason.contains("ema"),
                "{reason}"
            )
        }
        other => panic!(
            "expected a checkpoint error, got {:?}",
            other.map(|m| m.len())
        ),
    }
}

#[test]
fn missing_and_misshapen_tensors_are_all_named() {
    let (meta, mut tensors) = converted("tiny");
    tensors.remove("model.ups.0.2.conv.bias");
    tensors.remove("posterior_mean_coef2");
    tensors
        .get_mut("model.mid_block1.blocks.0.block.0.weight")
        .unwrap()
        .shape = vec![128, 640];
    tensors.insert(
        "model.extra".into(),
        Tensor {
            shape: vec![1],
            data: vec![0.0],
        },
    );
    match load(&meta, &tensors) {
        Err(Error::Tensors { problems, .. }) => {
            let all = problems.join("\n");
            for needle in [
                "missing tensor `model.ups.0.2.conv.bias`",
                "missing tensor `posterior_mean_coef2` (expected shape [20])",
                "`model.mid_block1.blocks.0.block.0.weight` has shape [128, 640], expected [128, 128, 5]",
                "unexpected tensor `model.extra`",
            ] {
                assert!(all.contains(needle), "{needle:?} not in:\n{all}");
            }
        }
        Err(e) => panic!("expected Error::Tensors, got {e}"),
        Ok(_) => panic!("loaded a broken model"),
    }
    // The converter checks the same before writing anything.
    let dir = scratch("dd-broken");
    let (_, mut t) = converted("tiny");
    t.remove("inv_model.2.weight");
    let bytes = scoreflow::weights::safetensors_bytes(&t, None).unwrap();
    std::fs::write(dir.join("state_dict.safetensors"), bytes).unwrap();
    match scoreflow::convert::convert_dd(&dir, &Default::default()) {
        Err(Error::Tensors { problems, .. }) => {
            assert!(
                problems.iter().any(|p| p.contains("inv_model.2.weight")),
                "{problems:?}"
            )
        }
        other => panic!("expected Error::Tensors, got {:?}", other.err()),
    }
}

#[test]
fn bad_configs_are_typed_errors() {
    let (meta, tensors) = converted("tiny");
    let with = |f: &dyn Fn(&mut serde_json::Value)| {
        let mut m = meta.clone();
        f(&mut m.config);
        load(&m, &tensors)
    };
    let reason = |r: scoreflow::Result<DecisionDiffuser>| match r {
        Err(Error::BadMetadata { reason, .. }) => reason,
        Err(e) => panic!("expected BadMetadata, got {e}"),
        Ok(_) => panic!("accepted a bad config"),
    };
    // Three levels: the horizon must be divisible by 4.
    let r = reason(with(&|c| c["horizon"] = 10.into()));
    assert!(r.contains("divisible by 2^(levels-1) = 4"), "{r}");
    let r = reason(with(&|c| c["dim_mults"] = serde_json::json!([])));
    assert!(r.contains("dim_mults"), "{r}");
    let r = reason(with(&|c| {
        c.as_object_mut().unwrap().remove("horizon");
    }));
    assert!(r.contains("missing field `horizon`"), "{r}");
    // Sampling metadata the chain would not follow (hand-edited) is refused.
    for (sampler, steps) in [("ddim", meta.diffusion.steps), ("ddpm", 3)] {
        let mut m = meta.clone();
        m.diffusion.sampler = sampler.into();
        m.diffusion.steps = steps;
        let r = reason(load(&m, &tensors));
        assert!(r.contains("runs its full DDPM chain"), "{r}");
    }
    // GroupNorm's 8 groups must divide every width.
    let cfg = scoreflow::model::temporal_unet::TemporalUnetConfig {
        obs_dim: 3,
        horizon: 8,
        dim: 12,
        dim_mults: vec![1, 2],
        kernel_size: 5,
    };
    assert!(cfg.validate().unwrap_err().contains("8 GroupNorm groups"));
    // A horizon in config.json that disagrees with the loss weights.
    let dir = scratch("dd-horizon");
    std::fs::copy(
        dd_dir("tiny").join("state_dict.safetensors"),
        dir.join("state_dict.safetensors"),
    )
    .unwrap();
    std::fs::write(
        dir.join("config.json"),
        r#"{"model_kwargs_eval": {"horizon": 16, "dim": 16}}"#,
    )
    .unwrap();
    match scoreflow::convert::convert_dd(&dir, &Default::default()) {
        Err(Error::Checkpoint { reason, .. }) => {
            assert!(
                reason.contains("horizon 16 disagrees with loss_fn.weights"),
                "{reason}"
            )
        }
        other => panic!("expected a checkpoint error, got {:?}", other.err()),
    }
    // config.json that is not the sections' object, a section of another
    // type, a misnamed section and an impossible dropout: each named, where
    // they were read as no config at all.
    for (text, want) in [
        ("[1, 2]", "is a list: expected a JSON object"),
        ("null", "is null: expected a JSON object"),
        (
            r#"{"Config": 5}"#,
            "`Config` is a number: expected an object",
        ),
        (
            r#"{"model_kwargs_eval": [1]}"#,
            "`model_kwargs_eval` is a list",
        ),
        (
            r#"{"diffusion_kwargs": {"condition_guidance_w": 3}}"#,
            "`diffusion_kwargs` is not a section scoreflow reads",
        ),
        (r#"{"Confg": {}}"#, "`Confg` is not a section"),
        (
            r#"{"model_kwargs_eval": {"condition_dropout": 2.0}}"#,
            "`model_kwargs_eval.condition_dropout` is 2: expected a probability",
        ),
    ] {
        std::fs::write(dir.join("config.json"), text).unwrap();
        match scoreflow::convert::convert_dd(&dir, &Default::default()) {
            Err(Error::Checkpoint { reason, .. }) => assert!(reason.contains(want), "{reason}"),
            other => panic!("{text}: expected a checkpoint error, got {:?}", other.err()),
        }
    }
    // Other top-level notes (the fixtures' provenance) are left alone.
    std::fs::write(
        dir.join("config.json"),
        r#"{"dataset": "x", "upstream": {}}"#,
    )
    .unwrap();
    scoreflow::convert::convert_dd(&dir, &Default::default()).unwrap();
    // The k-diffusion engine refuses a DD file with a pointer to the right type.
    match scoreflow::Model::from_file(gpu(), &file_of(&meta, &tensors)) {
        Err(Error::BadMetadata { reason, .. }) => assert!(reason.contains("DecisionDiffuser")),
        Err(e) => panic!("unexpected error {e}"),
        Ok(_) => panic!("the engine loaded a DD model"),
    }
}

fn request<'a>(cond: &'a [f32], returns: &'a [f32], batch: usize, seed: u64) -> DdRequest<'a> {
    DdRequest {
        cond_obs: cond,
        returns,
        batch,
        guidance: None,
        x_noise: None,
        step_noise: None,
        seed,
        return_chain: true,
    }
}

#[test]
fn bad_requests_are_typed_errors() {
    let (meta, tensors) = converted("tiny");
    let dd = load(&meta, &tensors).unwrap();
    let cond = vec![0.1f32; 8];
    let ret = vec![0.9f32; 2];
    let name = |r: scoreflow::Result<scoreflow::dd::DdOutput>| match r {
        Err(Error::BadInput { name, .. }) => name,
        Err(Error::BadOption { name, .. }) => name,
        Err(e) => panic!("unexpected error {e}"),
        Ok(_) => panic!("accepted a bad request"),
    };
    assert_eq!(name(dd.sample(&request(&cond, &ret, 0, 0))), "batch");
    assert_eq!(
        name(dd.sample(&request(&cond[..7], &ret, 2, 0))),
        "cond_obs"
    );
    assert_eq!(name(dd.sample(&request(&cond, &ret[..1], 2, 0))), "returns");
    let nan = [0.9, f32::NAN];
    assert_eq!(name(dd.sample(&request(&cond, &nan, 2, 0))), "returns");
    let x = vec![0.0f32; 2 * 12 * 4];
    let mut r = request(&cond, &ret, 2, 0);
    r.x_noise = Some(&x);
    assert_eq!(name(dd.sample(&r)), "step_noise");
    let z = vec![0.0f32; 19 * 2 * 12 * 4];
    r.step_noise = Some(&z);
    assert_eq!(name(dd.sample(&r)), "step_noise");
    let mut r = request(&cond, &ret, 2, 0);
    r.guidance = Some(f32::INFINITY);
    assert_eq!(name(dd.sample(&r)), "guidance");
    assert!(matches!(
        dd.eps(&x, &[0, 20], &ret),
        Err(Error::BadInput { name, .. }) if name == "t"
    ));
}

#[test]
fn gpu_noise_is_reproducible_per_seed_and_per_row() {
    let (meta, tensors) = converted("tiny");
    // A device of its own: its creation counters see no other test.
    let own = scoreflow::Gpu::new().unwrap();
    let dd = DecisionDiffuser::from_file(own, &file_of(&meta, &tensors)).unwrap();
    let (h, o) = (12, 4);
    let cond: Vec<f32> = (0..12).map(|i| (i as f32 * 0.37).sin() * 0.8).collect();
    let ret = vec![0.9f32; 3];
    let a = dd.sample(&request(&cond, &ret, 3, 7)).unwrap();
    // Build once, run many: a repeated call creates no buffers or bind groups.
    let before = dd.gpu().created.snapshot();
    let b = dd.sample(&request(&cond, &ret, 3, 7)).unwrap();
    assert_eq!(
        dd.gpu().created.snapshot(),
        before,
        "the second call allocated"
    );
    let c = dd.sample(&request(&cond, &ret, 3, 8)).unwrap();
    assert_eq!(a.samples, b.samples, "same seed, same plan");
    assert_ne!(a.samples, c.samples, "another seed, another plan");
    assert_eq!(
        (a.stats.submits, a.stats.readbacks, a.stats.passes),
        (1, 1, 1)
    );
    // Noise is keyed by (element, row, draw): row 0 alone plans the same.
    let one = dd.sample(&request(&cond[..o], &ret[..1], 1, 7)).unwrap();
    let err = max_abs_diff(&one.samples, &a.samples[..h * o]);
    assert!(err <= 1e-6, "row 0 depends on the batch: {err:e}");
    for row in 0..3 {
        assert_eq!(
            &a.samples[row * h * o..row * h * o + o],
            &cond[row * o..(row + 1) * o]
        );
    }
    // The chain starts at 0.5 x a standard normal (upstream's low temperature).
    let chain = a.chain.as_ref().unwrap();
    let per = h * o;
    let start: Vec<f32> = (0..3)
        .flat_map(|row| chain[row * 21 * per + o..row * 21 * per + per].to_vec())
        .collect();
    let n = start.len() as f32;
    let mean = start.iter().sum::<f32>() / n;
    let std = (start.iter().map(|v| (v - mean) * (v - mean)).sum::<f32>() / n).sqrt();
    assert!(
        mean.abs() < 0.15 && (std - 0.5).abs() < 0.12,
        "start mean {mean}, std {std}"
    );
    assert!(a.samples.iter().all(|v| v.is_finite()));
    assert!(a.actions.iter().all(|v| v.is_finite()) && a.actions.len() == 3 * 2);
}

#[test]
fn split_submits_give_the_same_plan() {
    let (meta, tensors) = converted("tiny");
    let dd = load(&meta, &tensors).unwrap();
    let cond: Vec<f32> = (0..8).map(|i| (i as f32 * 0.37).sin() * 0.8).collect();
    let ret = vec![0.9f32; 2];
    let whole = dd.sample(&request(&cond, &ret, 2, 5)).unwrap();
    let total = whole.stats.dispatches;
    for per in [1, 9, total] {
        dd.submits().set_dispatches_per_submit(Some(per)).unwrap();
        let split = dd.sample(&request(&cond, &ret, 2, 5)).unwrap();
        assert_eq!(split.samples, whole.samples, "{per} per submit");
        assert_eq!(split.chain, whole.chain, "{per} per submit");
        assert_eq!(split.stats.submits, total.div_ceil(per));
    }
}

#[test]
fn cli_converts_and_samples_a_dd_model() {
    let dir = scratch("dd-cli");
    let model = dir.join("tiny_dd.safetensors");
    convert_cli("dd", &dd_dir("tiny"), &model);
    let info = scoreflow().arg("info").arg(&model).output().unwrap();
    let info = String::from_utf8(info.stdout).unwrap();
    let info: serde_json::Value = serde_json::from_str(&info).unwrap();
    assert_eq!(info["architecture"], ARCHITECTURE);
    assert_eq!(info["parameters"], 940_726, "the fixtures' README count");
    assert_eq!(info["config"]["horizon"], 12);

    let case = fixtures().join("decision_diffuser/cases/tiny_sample_cfg_w1p2");
    let input = read_floats(&case.join("input.safetensors"));
    let expected = read_floats(&case.join("expected.safetensors"));
    let inp: BTreeMap<String, Tensor> = input.into_iter().collect();
    let in_path = dir.join("in.safetensors");
    std::fs::write(
        &in_path,
        scoreflow::weights::safetensors_bytes(&inp, None).unwrap(),
    )
    .unwrap();
    let out_path = dir.join("out.safetensors");
    let out = scoreflow()
        .arg("sample")
        .arg(&model)
        .arg("--input")
        .arg(&in_path)
        .arg("--output")
        .arg(&out_path)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let got = read(&out_path);
    assert_eq!(got["samples"].shape, vec![3, 12, 4]);
    assert_eq!(got["actions"].shape, vec![3, 2]);
    let err = max_abs_diff(&got["samples"].data, &expected["samples"].data);
    assert!(err < 2.5e-5, "samples {err:e}");
    let err = max_abs_diff(&got["actions"].data, &expected["action"].data);
    assert!(err < 1e-5, "actions {err:e}");

    let msg = run_err(
        scoreflow()
            .arg("sample")
            .arg(&model)
            .args(["--steps", "3", "--input"])
            .arg(&in_path)
            .arg("--output")
            .arg(&out_path),
    );
    assert!(
        msg.contains("steps") && msg.contains("Decision Diffuser"),
        "{msg}"
    );
}

#[test]
fn batches_past_one_binding_run_in_chunks_in_one_submit() {
    let (meta, tensors) = converted("tiny");
    let file = file_of(&meta, &tensors);
    let whole = DecisionDiffuser::from_file(gpu(), &file).unwrap();
    let case = fixtures().join("decision_diffuser/cases/tiny_sample_cfg_w1p2");
    let input = read_floats(&case.join("input.safetensors"));
    let expected = read_floats(&case.join("expected.safetensors"));
    // A binding that holds the largest weight tensor (plus its bias) but
    // only `per_chunk` batch rows' arenas (2 network rows, x, 21 noise
    // slots, the state, the 21-state chain).
    let per = 12 * 4;
    let one_row = 2 * whole.net.floats_per_row() + 22 * per + 4 + 21 * per;
    let largest = tensors.values().map(|t| t.data.len()).max().unwrap() + 1024;
    let per_chunk = largest / one_row;
    assert!(per_chunk >= 1);
    let small =
        scoreflow::Gpu::with_options(adapter().as_deref(), Some(largest as u64 * 4)).unwrap();
    let chunked = DecisionDiffuser::from_file(small, &file).unwrap();
    // The case's 3 rows repeated past two chunks.
    let reps = (2 * per_chunk + 1).div_ceil(3);
    let batch = 3 * reps;
    let rep = |v: &[f32], k: usize| -> Vec<f32> {
        (0..k)
            .flat_map(|s| {
                (0..reps).flat_map(move |_| v[s * v.len() / k..(s + 1) * v.len() / k].to_vec())
            })
            .collect()
    };
    // [B, ...] tensors tile along B; step_noise tiles inside each step.
    let tile = |v: &[f32]| -> Vec<f32> { (0..reps).flat_map(|_| v.to_vec()).collect() };
    let cond = tile(&input["cond_obs"].data);
    let returns = tile(&input["returns"].data);
    let x_noise = tile(&input["x_noise"].data);
    let step_noise = rep(&input["step_noise"].data, 20);
    let req = DdRequest {
        cond_obs: &cond,
        returns: &returns,
        batch,
        guidance: Some(1.2),
        x_noise: Some(&x_noise),
        step_noise: Some(&step_noise),
        seed: 3,
        return_chain: true,
    };
    let b = chunked.sample(&req).unwrap();
    assert!(b.stats.chunks >= 3, "{} chunks", b.stats.chunks);
    assert_eq!((b.stats.submits, b.stats.readbacks), (1, 1));
    // Every repetition reproduces upstream, chain included.
    assert!(max_abs_diff(&b.samples, &tile(&expected["samples"].data)) <= 2.5e-5);
    let chain = b.chain.as_ref().unwrap();
    assert!(max_abs_diff(chain, &tile(&expected["diffusion"].data)) <= 3.2e-5);
    assert!(max_abs_diff(&b.actions, &tile(&expected["action"].data)) <= 1e-5);
    // GPU noise is keyed by the global row, so chunking does not change it.
    let mut gen = req.clone();
    gen.x_noise = None;
    gen.step_noise = None;
    gen.return_chain = false;
    let a = whole.sample(&gen).unwrap();
    let b = chunked.sample(&gen).unwrap();
    assert!(b.stats.chunks > 1);
    assert!(max_abs_diff(&a.samples, &b.samples) <= 1e-6);
    // The network diagnostics chunk too.
    let x = tile(&expected["samples"].data);
    let t: Vec<usize> = (0..batch).map(|i| i % 20).collect();
    let e1 = whole.eps(&x, &t, &returns).unwrap();
    let e2 = chunked.eps(&x, &t, &returns).unwrap();
    assert!(max_abs_diff(&e1.eps_cond, &e2.eps_cond) <= 1e-6);
    assert!(max_abs_diff(&e1.eps_uncond, &e2.eps_uncond) <= 1e-6);
    // A device whose binding cannot hold a weight tensor: a typed error.
    let cramped = scoreflow::Gpu::with_options(adapter().as_deref(), Some(4096)).unwrap();
    match DecisionDiffuser::from_file(cramped, &file) {
        Err(Error::TooLarge(msg)) => assert!(msg.contains("in one binding"), "{msg}"),
        Err(e) => panic!("expected TooLarge, got {e}"),
        Ok(_) => panic!("loaded past the binding limit"),
    }
}

#[test]
fn subgroup_kernels_match_the_portable_ones() {
    // Where the adapter has the subgroup conv/GroupNorm variants, every
    // module output of both passes equals the portable kernels' (same
    // addition order; the GEMM family may differ, hence a tolerance).
    for name in ["tiny", "odd"] {
        let (meta, tensors) = converted(name);
        let file = file_of(&meta, &tensors);
        let fast = DecisionDiffuser::from_file(gpu(), &file).unwrap();
        let adapter = std::env::var("SCOREFLOW_ADAPTER").ok();
        let portable = scoreflow::Gpu::portable(adapter.as_deref()).unwrap();
        let portable = DecisionDiffuser::from_file(portable, &file).unwrap();
        let (h, o) = (fast.net.cfg.horizon, fast.net.cfg.obs_dim);
        let batch = 3;
        let x: Vec<f32> = (0..batch * h * o)
            .map(|i| (i as f32 * 0.61).sin())
            .collect();
        let t = [0usize, 7, 19];
        let ret = [0.9f32, 0.5, -0.2];
        let a = fast.eps(&x, &t, &ret).unwrap();
        let b = portable.eps(&x, &t, &ret).unwrap();
        let worst =
            max_abs_diff(&a.eps_cond, &b.eps_cond).max(max_abs_diff(&a.eps_uncond, &b.eps_uncond));
        assert!(worst <= 1e-5, "{name} eps: {worst:e}");
        // Relative to each module output's scale (the deep blocks reach ~10).
        let mut worst_rel = 0f32;
        for ((m, c1, u1), (_, c2, u2)) in a.activations.iter().zip(&b.activations) {
            let scale = c1.iter().chain(u1).fold(1f32, |s, v| s.max(v.abs()));
            let e = max_abs_diff(c1, c2).max(max_abs_diff(u1, u2)) / scale;
            assert!(e <= 1e-5, "{name} {m}: {e:e} relative");
            worst_rel = worst_rel.max(e);
        }
        println!("{name}: fast vs portable kernels, eps max abs {worst:.2e}, modules max rel {worst_rel:.2e}");
    }
}

#[test]
fn cli_benches_a_dd_model() {
    let model = scratch("dd-bench").join("tiny_dd.safetensors");
    convert_cli("dd", &dd_dir("tiny"), &model);
    let rows = bench_rows(
        &model,
        &[
            "--batch",
            "2",
            "--guidance",
            "1,1.2",
            "--min-iters",
            "1",
            "--seconds",
            "0",
        ],
    );
    assert_eq!(rows.len(), 2);
    for r in &rows {
        assert_eq!(r["sampler"], "ddpm");
        assert_eq!(r["steps"], 20);
        assert_eq!(r["batch"], 2);
        assert_eq!(
            (
                &r["submits_per_call"],
                &r["readbacks_per_call"],
                &r["passes_per_call"]
            ),
            (&1.into(), &1.into(), &1.into())
        );
        assert!(r["median_s"].as_f64().unwrap() > 0.0);
        assert!(r["dispatches_per_eval"].as_f64().unwrap() > 0.0);
    }
    // The planner's chain is fixed: a sampler or step count is refused.
    let e = run_err(scoreflow().arg("bench").arg(&model).args([
        "--steps",
        "3",
        "--min-iters",
        "1",
        "--seconds",
        "0",
    ]));
    assert!(
        e.contains("--steps") && e.contains("Decision Diffuser"),
        "{e}"
    );
}

#[test]
fn info_memory_reports_dd_call_buffers() {
    let model = scratch("dd-info-memory").join("tiny_dd.safetensors");
    convert_cli("dd", &dd_dir("tiny"), &model);
    let rows = memory_rows(&model);
    assert_eq!(rows.len(), 4, "{rows:?}");
    assert!(rows[3]["call_bytes"].as_u64() > rows[0]["call_bytes"].as_u64());
}

#[test]
fn returns_far_beyond_normalised_ones_are_refused() {
    // Near 1e20 the returns MLP and GroupNorm lose float32 precision
    // (upstream gives NaN): a result there would be garbage.
    let (meta, tensors) = converted("tiny");
    let dd = load(&meta, &tensors).unwrap();
    let o = dd.cfg.obs_dim;
    let cond = vec![0.1; 2 * o];
    let ok = [0.9f32, -3.0];
    let mut req = DdRequest {
        cond_obs: &cond,
        returns: &ok,
        batch: 2,
        guidance: None,
        x_noise: None,
        step_noise: None,
        seed: 1,
        return_chain: false,
    };
    dd.sample(&req).unwrap();
    let huge = [0.9f32, 1e22];
    req.returns = &huge;
    match dd.sample(&req) {
        Err(Error::BadInput { name, reason }) => {
            assert_eq!(name, "returns");
            assert!(reason.contains("normalised return"), "{reason}");
        }
        other => panic!(
            "expected BadInput, got {:?}",
            other.map(|o| o.samples.len())
        ),
    }
}

/// `kernel_size` 3 and 7 (upstream's TemporalUnet argument, final_conv's
/// Conv1dBlock included): Conv1d(k, padding k // 2) equals Conv1d(k + 2,
/// padding k // 2 + 1) with a zero tap at each end, so a kernel-3 model's
/// noise prediction must equal that of its taps zero-padded into the
/// kernel-5 model (checked against upstream in dd_parity), and the kernel-5
/// model's that of its taps padded into a kernel-7 one.
#[test]
fn kernel_sizes_3_and_7_match_the_zero_padded_kernel_5_model() {
    let (meta5, t5) = converted("tiny");
    let cfg5: scoreflow::dd::DdConfig = serde_json::from_value(meta5.config.clone()).unwrap();
    assert_eq!(cfg5.kernel_size, 5);
    // Every Conv1dBlock's conv: [co, ci, k] tensors named `*.block.0.weight`.
    let is_block_conv =
        |name: &str, t: &Tensor| name.ends_with(".block.0.weight") && t.shape.len() == 3;
    let retap =
        |tensors: &BTreeMap<String, Tensor>, k_to: usize, map: &dyn Fn(&[f32]) -> Vec<f32>| {
            let mut out = tensors.clone();
            for (name, t) in out.iter_mut().filter(|(n, t)| is_block_conv(n, t)) {
                let k = t.shape[2];
                t.data = t.data.chunks(k).flat_map(map).collect();
                t.shape[2] = k_to;
                assert_eq!(t.data.len(), t.shape.iter().product::<usize>(), "{name}");
            }
            out
        };
    let with_kernel = |k: usize| {
        let mut m = meta5.clone();
        m.config["kernel_size"] = k.into();
        m
    };
    let pad = |taps: &[f32]| {
        let mut v = vec![0.0];
        v.extend_from_slice(taps);
        v.push(0.0);
        v
    };
    // The kernel-3 model takes the middle taps of the kernel-5 weights.
    let t3 = retap(&t5, 3, &|taps: &[f32]| taps[1..4].to_vec());
    let t5_from_3 = retap(&t3, 5, &pad);
    let t7 = retap(&t5, 7, &pad);

    let (b, h, o) = (3, cfg5.horizon, cfg5.obs_dim);
    // A fixed spread of values in [-1.5, 1.5).
    let x: Vec<f32> = (0..b * h * o)
        .map(|i| ((i * 37 + 11) % 101) as f32 / 101.0 * 3.0 - 1.5)
        .collect();
    let t = [0, 7, cfg5.n_timesteps - 1];
    let returns = [0.9, -0.3, 2.0];
    let eps = |meta: &ModelMeta, tensors: &BTreeMap<String, Tensor>| {
        let m = load(meta, tensors).unwrap();
        let e = m.eps(&x, &t, &returns).unwrap();
        (e.eps_cond, e.eps_uncond)
    };
    for (what, (a, b)) in [
        (
            "kernel 3 against kernel 5 padded",
            (eps(&with_kernel(3), &t3), eps(&meta5, &t5_from_3)),
        ),
        (
            "kernel 7 padded against kernel 5",
            (eps(&with_kernel(7), &t7), eps(&meta5, &t5)),
        ),
    ] {
        for (half, (p, q)) in [("cond", (&a.0, &b.0)), ("uncond", (&a.1, &b.1))] {
            let err = max_abs_diff(p, q);
            assert!(err < 1e-5, "{what}, {half}: max |diff| {err}");
            // The padded taps change nothing only if the ends are really zero:
            // a model with its taps dropped differs.
            assert!(
                p.iter().any(|v| v.abs() > 1e-3),
                "{what}: eps all near zero"
            );
        }
    }
    // The kernel-3 model is a different network from the kernel-5 one.
    let (e3, _) = eps(&with_kernel(3), &t3);
    let (e5, _) = eps(&meta5, &t5);
    assert!(max_abs_diff(&e3, &e5) > 1e-3);
}

/// convert reads `kernel_size` from the tensors, refuses config.json
/// sections that disagree (rather than picking one), and refuses a guidance
/// the loader would refuse, naming its key.
#[test]
fn convert_reads_the_kernel_size_and_refuses_contradictions() {
    let (_, t5) = converted("tiny");
    let mut t3 = t5.clone();
    for (_, t) in t3
        .iter_mut()
        .filter(|(n, t)| n.ends_with(".block.0.weight") && t.shape.len() == 3)
    {
        t.data = t
            .data
            .chunks(5)
            .flat_map(|taps| taps[1..4].to_vec())
            .collect();
        t.shape[2] = 3;
    }
    let dir = scratch("dd-kernel3");
    std::fs::write(
        dir.join("state_dict.safetensors"),
        scoreflow::weights::safetensors_bytes(&t3, None).unwrap(),
    )
    .unwrap();
    let convert = |config: &str| {
        std::fs::write(dir.join("config.json"), config).unwrap();
        scoreflow::convert::convert_dd(&dir, &Default::default())
    };
    let reason = |r: scoreflow::Result<(ModelMeta, BTreeMap<String, Tensor>)>| match r {
        Err(Error::Checkpoint { reason, .. }) => reason,
        Err(e) => panic!("expected a checkpoint error, got {e}"),
        Ok(_) => panic!("converted"),
    };
    let (meta, _) = convert(r#"{"Config": {"kernel_size": 3}}"#).unwrap();
    let cfg: scoreflow::dd::DdConfig = serde_json::from_value(meta.config).unwrap();
    assert_eq!((cfg.kernel_size, cfg.horizon), (3, 12));
    // Upstream's default 5 is not written: such files load in older builds.
    let (meta5, _) = converted("tiny");
    assert!(
        meta5.config.get("kernel_size").is_none(),
        "{}",
        meta5.config
    );
    let r = reason(convert(r#"{"Config": {"kernel_size": 5}}"#));
    assert!(
        r.contains("kernel_size is 5 in config.json (`Config.kernel_size`) but 3 in the tensors"),
        "{r}"
    );
    let r = reason(convert(
        r#"{"model_kwargs_eval": {"horizon": 12}, "diffusion_kwargs_eval": {"horizon": 24}}"#,
    ));
    assert_has(
        &r,
        &[
            "`model_kwargs_eval.horizon` is 12 but `diffusion_kwargs_eval.horizon` is 24",
            "agree",
        ],
    );
    // Sampling settings: evaluation's section wins over Config and training.
    let (meta, _) = convert(
        r#"{"diffusion_kwargs_eval": {"condition_guidance_w": 3.0}, "Config": {"condition_guidance_w": 1.2}}"#,
    )
    .unwrap();
    assert_eq!(meta.diffusion.guidance, 3.0);
    let r = reason(convert(r#"{"Config": {"condition_guidance_w": 1001}}"#));
    assert_has(
        &r,
        &["guidance 1001", "`Config.condition_guidance_w`", "+-1000"],
    );
    // Training sections' shapes are checked against the tensors too.
    let r = reason(convert(
        r#"{"diffusion_kwargs_train": {"observation_dim": 7}}"#,
    ));
    assert!(
        r.contains("(`diffusion_kwargs_train.observation_dim`)"),
        "{r}"
    );
    // A training-section guidance is read when no other is given.
    let (meta, _) =
        convert(r#"{"diffusion_kwargs_train": {"condition_guidance_w": 1.7}}"#).unwrap();
    assert_eq!(meta.diffusion.guidance, 1.7);
    // Upstream's final_conv takes dim channels.
    let cfg = scoreflow::model::temporal_unet::TemporalUnetConfig {
        obs_dim: 3,
        horizon: 8,
        dim: 8,
        dim_mults: vec![2, 1],
        kernel_size: 5,
    };
    assert!(cfg
        .validate()
        .unwrap_err()
        .contains("the first multiplier must be 1"));
    let cfg = scoreflow::model::temporal_unet::TemporalUnetConfig {
        dim_mults: vec![1, 2],
        kernel_size: 4,
        ..cfg
    };
    assert!(cfg
        .validate()
        .unwrap_err()
        .contains("kernel_size 4: expected an odd size"));
}
