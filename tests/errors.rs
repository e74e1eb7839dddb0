//! Every user error is a typed error naming the problem and the expectation.

mod common;
use common::*;
use scoreflow::weights::{model_bytes, ModelFile};
use scoreflow::Error;
use std::path::PathBuf;

fn tiny_bytes() -> Vec<u8> {
    let f = fixture_model("tiny");
    let tensors = f.tensors.into_iter().collect();
    model_bytes(&f.meta, &tensors).unwrap()
}

fn msg<T>(r: scoreflow::Result<T>) -> (Error, String) {
    match r {
        Ok(_) => panic!("expected an error"),
        Err(e) => {
            let m = e.to_string();
            (e, m)
        }
    }
}

#[test]
fn truncated_and_corrupt_files() {
    let bytes = tiny_bytes();
    for cut in [0, 4, 8, 100, bytes.len() / 2, bytes.len() - 1] {
        let (e, m) = msg(ModelFile::from_bytes(
            PathBuf::from("cut.safetensors"),
            &bytes[..cut],
        ));
        assert!(matches!(e, Error::BadFile { .. }), "cut at {cut}: {m}");
        assert!(m.contains("cut.safetensors"), "{m}");
    }
    let mut bad = bytes.clone();
    bad[10] = b'{';
    bad[11] = 0xff;
    let (_, m) = msg(ModelFile::from_bytes(PathBuf::from("x"), &bad));
    assert!(m.contains("safetensors"), "{m}");
    // A missing file names the path.
    let (e, m) = msg(ModelFile::open("/nonexistent/model.safetensors"));
    assert!(
        matches!(e, Error::Io { .. }) && m.contains("/nonexistent/model.safetensors"),
        "{m}"
    );
}

/// A safetensors file with tensors a (F32 [4]) and b (F32 [6]) at the given
/// data offsets and `data` bytes after the header.
fn laid_out(b_offsets: [u64; 2], data: usize) -> Vec<u8> {
    let header = format!(
        r#"{{"a":{{"dtype":"F32","shape":[4],"data_offsets":[0,16]}},"b":{{"dtype":"F32","shape":[6],"data_offsets":[{},{}]}}}}"#,
        b_offsets[0], b_offsets[1]
    );
    let mut out = (header.len() as u64).to_le_bytes().to_vec();
    out.extend_from_slice(header.as_bytes());
    out.resize(out.len() + data, 0);
    out
}

#[test]
fn bad_tensor_offsets_name_the_tensor_and_the_bytes() {
    for (offsets, data, want) in [
        (
            [16, 36],
            36,
            "tensor `b` (F32 [6]) needs 24 bytes, but its data_offsets [16, 36] span 20",
        ),
        (
            [20, 44],
            44,
            "tensor `b` starts at data byte 20 and leaves a gap after `a`",
        ),
        (
            [8, 32],
            32,
            "tensor `b` starts at data byte 8 and overlaps `a`",
        ),
        (
            [16, 40],
            26,
            "truncated: tensor `b` ends at data byte 40, but the data section holds 26",
        ),
        (
            [16, 40],
            48,
            "8 bytes follow the tensors' data (`b` ends at data byte 40 of 48)",
        ),
    ] {
        let (e, m) = msg(ModelFile::from_bytes(
            PathBuf::from("o.safetensors"),
            &laid_out(offsets, data),
        ));
        assert!(
            matches!(e, Error::BadFile { .. }) && m.contains(want),
            "{offsets:?}: {m}"
        );
    }
    // The right layout reads (the tensors are then not a model: another error).
    let (_, m) = msg(ModelFile::from_bytes(
        PathBuf::from("o.safetensors"),
        &laid_out([16, 40], 40),
    ));
    assert!(
        !m.contains("data_offsets") && !m.contains("data byte"),
        "{m}"
    );
}

#[test]
fn a_torch_checkpoint_is_pointed_at_convert() {
    let path = fixtures().join("beso/tiny/model_state_dict.pth");
    let (e, m) = msg(ModelFile::open(&path));
    assert!(
        matches!(e, Error::BadFile { .. }) && m.contains("scoreflow convert"),
        "{m}"
    );
}

#[test]
fn raw_state_dict_without_metadata_is_explained() {
    let path = fixtures().join("beso/tiny/state_dict.safetensors");
    let (e, m) = msg(ModelFile::open(&path));
    assert!(
        matches!(e, Error::BadMetadata { .. }) && m.contains("convert"),
        "{m}"
    );
}

#[test]
fn missing_misshapen_and_unexpected_tensors_are_all_named() {
    let mut f = fixture_model("tiny");
    f.tensors.remove("inner_model.blocks.1.mlp.0.bias");
    f.tensors.get_mut("inner_model.ln_f.weight").unwrap().shape = vec![63];
    f.tensors
        .get_mut("inner_model.ln_f.weight")
        .unwrap()
        .data
        .pop();
    f.tensors.insert(
        "inner_model.extra".into(),
        scoreflow::weights::Tensor {
            shape: vec![1],
            data: vec![0.0],
        },
    );
    let (e, m) = msg(scoreflow::Model::from_file(gpu(), &f));
    assert!(matches!(e, Error::Tensors { .. }), "{m}");
    assert!(
        m.contains("missing tensor `inner_model.blocks.1.mlp.0.bias` (expected shape [256])"),
        "{m}"
    );
    assert!(
        m.contains("`inner_model.ln_f.weight` has shape [63], expected [64]"),
        "{m}"
    );
    assert!(m.contains("unexpected tensor `inner_model.extra`"), "{m}");
}

#[test]
fn every_missing_normaliser_tensor_is_named_at_once() {
    // A `standard` model file without its four statistics: all four are
    // named in one error (they were reported one at a time).
    let mut f = fixture_model("tiny");
    f.meta.normalizer.kind = "standard".into();
    let (e, m) = msg(scoreflow::Model::from_file(gpu(), &f));
    assert!(matches!(e, Error::Tensors { .. }), "{m}");
    for (name, len) in [
        ("obs_mean", 6),
        ("obs_std", 6),
        ("action_mean", 3),
        ("action_std", 3),
    ] {
        assert_has(
            &m,
            &[&format!(
                "missing tensor `normalizer.{name}` (expected shape [{len}]), required by \
                 normalizer kind \"standard\""
            )],
        );
    }
    // Together with any other problem of the file, in the same error.
    f.tensors.remove("inner_model.ln_f.bias");
    f.meta.normalizer.kind = "minmax".into();
    let (_, m) = msg(scoreflow::Model::from_file(gpu(), &f));
    assert_has(
        &m,
        &[
            "`inner_model.ln_f.bias`",
            "`normalizer.action_min`",
            "`normalizer.action_max`",
            "`normalizer.obs_std`",
        ],
    );
    assert!(!m.contains("normalizer.action_mean"), "{m}");
}

#[test]
fn non_finite_weights_are_rejected() {
    let mut f = fixture_model("tiny");
    f.tensors.get_mut("inner_model.tok_emb.bias").unwrap().data[3] = f32::NAN;
    let (_, m) = msg(scoreflow::Model::from_file(gpu(), &f));
    assert!(
        m.contains("inner_model.tok_emb.bias") && m.contains("non-finite"),
        "{m}"
    );
}

#[test]
fn a_float64_weight_past_f32_max_is_named() {
    // The tiny model's file with one tensor rewritten as F64 (1e300 first).
    let bytes = tiny_bytes();
    let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let mut header: serde_json::Map<String, serde_json::Value> =
        serde_json::from_slice(&bytes[8..8 + n]).unwrap();
    let data = &bytes[8 + n..];
    let offsets = |v: &serde_json::Value| {
        let o = v["data_offsets"].as_array().unwrap();
        (
            o[0].as_u64().unwrap() as usize,
            o[1].as_u64().unwrap() as usize,
        )
    };
    let mut names: Vec<String> = (header.keys())
        .filter(|k| *k != "__metadata__")
        .cloned()
        .collect();
    names.sort_by_key(|k| offsets(&header[k]).0);
    let target = "inner_model.tok_emb.bias";
    let mut out = Vec::new();
    for k in names {
        let (b, e) = offsets(&header[&k]);
        let mut raw = data[b..e].to_vec();
        if k == target {
            let mut wide: Vec<f64> = (raw.chunks_exact(4))
                .map(|c| f32::from_le_bytes(c.try_into().unwrap()) as f64)
                .collect();
            wide[0] = 1e300;
            raw = wide.iter().flat_map(|v| v.to_le_bytes()).collect();
            header[&k]["dtype"] = "F64".into();
        }
        header[&k]["data_offsets"] = serde_json::json!([out.len(), out.len() + raw.len()]);
        out.extend(raw);
    }
    let h = serde_json::to_vec(&serde_json::Value::Object(header)).unwrap();
    let mut file = (h.len() as u64).to_le_bytes().to_vec();
    file.extend(h);
    file.extend(out);
    let f = ModelFile::from_bytes(PathBuf::from("wide.safetensors"), &file);
    let (_, m) = msg(f.and_then(|f| scoreflow::Model::from_file(gpu(), &f)));
    assert!(
        m.contains(target) && m.contains("float64 value past"),
        "{m}"
    );
}

#[test]
fn a_bad_default_is_the_files_fault_at_load() {
    let mut f = fixture_model("tiny");
    f.meta.diffusion.steps = 0;
    let (e, m) = msg(scoreflow::Model::from_file(gpu(), &f));
    assert!(
        matches!(e, Error::BadMetadata { .. }) && m.contains("default `steps`"),
        "{m}"
    );
}

#[test]
fn unknown_architecture() {
    let mut f = fixture_model("tiny");
    f.meta.architecture = "unet9000".into();
    let (e, m) = msg(scoreflow::Model::from_file(gpu(), &f));
    assert!(
        matches!(e, Error::UnknownArchitecture { .. }) && m.contains("beso_gpt"),
        "{m}"
    );
}

#[test]
fn bad_requests() {
    let model = load_model("tiny");
    let case = cases()
        .into_iter()
        .find(|c| c.name == "tiny_ddim_exp3")
        .unwrap();
    let ok = case.request();
    let check = |req: scoreflow::SampleRequest, what: &str, expect: &[&str]| {
        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        let before = (bits(req.obs), bits(req.goal));
        let (_, m) = msg(model.sample(&req));
        for e in expect {
            assert!(m.contains(e), "{what}: {m:?} lacks {e:?}");
        }
        // The caller's input is never modified.
        assert_eq!((bits(req.obs), bits(req.goal)), before);
    };
    let short_obs = &ok.obs[..ok.obs.len() - 1];
    check(
        scoreflow::SampleRequest {
            obs: short_obs,
            ..ok.clone()
        },
        "obs size",
        &["obs", "S=6"],
    );
    let long_goal = [ok.goal, &[0.0]].concat();
    check(
        scoreflow::SampleRequest {
            goal: &long_goal,
            ..ok.clone()
        },
        "goal size",
        &["goal", "G=1", "S=6"],
    );
    let mut nan_obs = ok.obs.to_vec();
    nan_obs[5] = f32::NAN;
    check(
        scoreflow::SampleRequest {
            obs: &nan_obs,
            ..ok.clone()
        },
        "NaN obs",
        &["obs", "index 5", "finite"],
    );
    let mut inf_goal = ok.goal.to_vec();
    inf_goal[0] = f32::INFINITY;
    check(
        scoreflow::SampleRequest {
            goal: &inf_goal,
            ..ok.clone()
        },
        "inf goal",
        &["goal", "inf"],
    );
    check(
        scoreflow::SampleRequest {
            batch: 0,
            ..ok.clone()
        },
        "batch 0",
        &["batch", "0"],
    );
    let x = &ok.x_init.unwrap()[1..];
    check(
        scoreflow::SampleRequest {
            x_init: Some(x),
            ..ok.clone()
        },
        "x_init",
        &["x_init", "A=3"],
    );
    let noise = vec![0.0; 5];
    check(
        scoreflow::SampleRequest {
            step_noise: Some(&noise),
            ..ok.clone()
        },
        "noise",
        &["step_noise", "steps=3"],
    );
    let long_obs = [ok.obs, ok.obs].concat();
    check(
        scoreflow::SampleRequest {
            obs: &long_obs,
            ..ok.clone()
        },
        "window",
        &["obs", "window is 3"],
    );
    let with = |f: &dyn Fn(&mut scoreflow::Settings)| {
        let mut r = ok.clone();
        f(&mut r.settings);
        r
    };
    check(
        with(&|s| s.sampler = Some("ddpm9".into())),
        "sampler",
        &["ddpm9", "ddim", "euler_ancestral"],
    );
    check(
        with(&|s| s.schedule = Some("cosine9".into())),
        "schedule",
        &["cosine9", "karras"],
    );
    check(
        with(&|s| s.steps = Some(0)),
        "steps 0",
        &["steps", "expected 1 to"],
    );
    check(
        with(&|s| s.steps = Some(1_000_000)),
        "steps huge",
        &["steps", "10000"],
    );
    check(
        with(&|s| {
            s.sigma_min = Some(1.0);
            s.sigma_max = Some(0.5)
        }),
        "sigma order",
        &["sigma_max", "above sigma_min"],
    );
    check(
        with(&|s| s.sigma_min = Some(-1.0)),
        "sigma_min",
        &["sigma_min", "positive"],
    );
    check(
        with(&|s| s.guidance = Some(f32::NAN)),
        "guidance",
        &["guidance", "finite"],
    );
    check(with(&|s| s.options.eta = -1.0), "eta", &["eta", ">= 0"]);
    // The valid request still works after all of that.
    model.sample(&ok).unwrap();
}

#[test]
fn schedules_that_underflow_or_overflow_are_refused() {
    let model = load_model("tiny");
    let c = model.dims();
    let (obs, goal) = (
        vec![0.1; c.obs_seq_len * c.obs_dim],
        vec![0.2; c.goal_seq_len * c.obs_dim],
    );
    for (schedule, sigma_max, rho) in [("karras", 1.0, 0.05), ("ve", 1e30, 7.0)] {
        let r = scoreflow::SampleRequest {
            obs: &obs,
            goal: &goal,
            batch: 1,
            x_init: None,
            step_noise: None,
            settings: scoreflow::Settings {
                sampler: Some("euler".into()),
                schedule: Some(schedule.into()),
                steps: Some(10),
                sigma_max: Some(sigma_max),
                rho: Some(rho),
                ..Default::default()
            },
        };
        let (e, m) = msg(model.sample(&r));
        assert!(matches!(e, Error::BadOption { .. }), "{schedule}: {m}");
        if sigma_max > 1e6 {
            // Refused before any schedule is built: the start would leave
            // the model-space range.
            assert_has(&m, &["sigma_max", "at most 1e6"]);
        } else {
            assert_has(&m, &[schedule, "expected every sigma positive"]);
        }
    }
}

#[test]
fn batches_whose_sizes_overflow_are_refused_not_wrapped() {
    let model = load_model("tiny");
    let c = model.dims();
    // 2^62 + 1 rows: batch x S wraps to S in release builds, which one
    // row of obs would match. Refused as what it is: obs that do not fit
    // the batch (not "too large", which would send the user splitting).
    let batch = (1usize << 62) + 1;
    let (obs, goal) = (
        vec![0.1; c.obs_seq_len * c.obs_dim],
        vec![0.2; c.goal_seq_len * c.obs_dim],
    );
    let r = scoreflow::SampleRequest {
        obs: &obs,
        goal: &goal,
        batch,
        x_init: None,
        step_noise: None,
        settings: Default::default(),
    };
    let (e, m) = msg(model.sample(&r));
    assert!(
        matches!(&e, Error::BadInput { name, .. } if name == "obs"),
        "{m}"
    );
    assert_has(&m, &[&format!("expected [B={batch}, t, S={}]", c.obs_dim)]);
    // 2^40 rows with one row's obs: the same (it was TooLarge).
    let r = scoreflow::SampleRequest {
        batch: 1 << 40,
        ..r
    };
    let (e, m) = msg(model.sample(&r));
    assert!(
        matches!(&e, Error::BadInput { name, .. } if name == "obs"),
        "{m}"
    );
    let (e, _) = msg(model.memory_report(usize::MAX));
    assert!(matches!(e, Error::TooLarge(_)));
}

#[test]
fn a_result_that_overflows_is_an_error_not_a_sample() {
    // Weights that overflow float32 in the head: x0 would be inf or NaN.
    let mut f = fixture_model("tiny");
    let name = f
        .tensors
        .keys()
        .find(|k| k.ends_with("action_pred.weight"))
        .unwrap()
        .clone();
    let t = f.tensors.get_mut(&name).unwrap();
    t.data.iter_mut().for_each(|w| *w = w.signum() * 3e38);
    let model = scoreflow::Model::from_file(gpu(), &f).unwrap();
    let c = model.dims();
    let (obs, goal) = (
        vec![0.1; 2 * c.obs_seq_len * c.obs_dim],
        vec![0.2; 2 * c.goal_seq_len * c.obs_dim],
    );
    let r = scoreflow::SampleRequest {
        obs: &obs,
        goal: &goal,
        batch: 2,
        x_init: None,
        step_noise: None,
        settings: Default::default(),
    };
    let (e, m) = msg(model.sample(&r));
    assert!(matches!(e, Error::NonFinite { .. }), "{m}");
    assert_has(&m, &["`x0`", "overflow float32"]);
}
