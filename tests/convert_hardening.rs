//! Converter hardening from the user-acceptance run: a scaled BESO config
//! without statistics, BESO sequences past the attention kernel, the DD
//! horizon message, CleanDiffuser's upstream inverse-dynamics file, and
//! present-but-wrong-typed config values. Each bad folder is built in a
//! scratch dir from the fixtures.

mod common;
use common::*;
use scoreflow::convert::cd::CdOverrides;
use scoreflow::convert::dd::DdOverrides;
use scoreflow::convert::{convert_beso, convert_cleandiffuser, convert_dd, convert_main};
use scoreflow::model::beso_gpt::MAX_TOKENS;
use scoreflow::weights::{safetensors_bytes, Tensor};
use serde_json::{json, Value};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

fn copy(from: &Path, to: &Path) {
    std::fs::copy(from, to).unwrap_or_else(|e| panic!("{}: {e}", from.display()));
}

// ---------------------------------------------------------------- BESO

fn beso_fixture() -> PathBuf {
    fixtures().join("beso/tiny")
}

/// A BESO run folder: the tiny fixture's checkpoint, its config edited.
fn beso_run(tag: &str, edit: impl Fn(String) -> String) -> PathBuf {
    let dir = scratch(&format!("hard-beso-{tag}"));
    std::fs::create_dir_all(dir.join(".hydra")).unwrap();
    let cfg = std::fs::read_to_string(beso_fixture().join(".hydra/config.yaml")).unwrap();
    std::fs::write(dir.join(".hydra/config.yaml"), edit(cfg)).unwrap();
    copy(
        &beso_fixture().join("model_state_dict.pth"),
        &dir.join("model_state_dict.pth"),
    );
    dir
}

fn scaled(minmax: bool) -> impl Fn(String) -> String {
    move |c: String| {
        assert!(c.contains("scale_data: false"));
        let mut c = c.replace("scale_data: false", "scale_data: true");
        if minmax {
            if !c.ends_with('\n') {
                c.push('\n');
            }
            c.push_str("use_minmax_scaler: true\n");
        }
        c
    }
}

#[test]
fn beso_scaled_config_needs_a_normalizer() {
    // The fixtures (scale_data false) convert without statistics, as before.
    let (meta, _) = convert_beso(&beso_fixture(), None).unwrap();
    assert_eq!(meta.normalizer.kind, "identity");

    for (minmax, kind, stats) in [
        (false, "standard", "action_mean, action_std"),
        (true, "minmax", "action_min, action_max"),
    ] {
        let dir = beso_run(kind, scaled(minmax));
        let e = err_text(convert_beso(&dir, None));
        assert_has(
            &e,
            &[
                "config.yaml",
                &format!("`{kind}` scaler"),
                "scale_data: true",
                stats,
                "--normalizer stats.json",
                "safetensors",
            ],
        );
        // The command line stops before writing anything.
        let out = dir.join("model.safetensors");
        let e = err_text(convert_main("beso", &dir, &out, None));
        assert_has(&e, &[&format!("`{kind}` scaler"), "--normalizer"]);
        assert!(!out.exists(), "{kind}: a model file was written");

        // With the statistics it converts.
        let mut s = json!({ "obs_mean": vec![0.0; 6], "obs_std": vec![1.0; 6] });
        let (a, b) = if minmax {
            ("action_min", "action_max")
        } else {
            ("action_mean", "action_std")
        };
        s[a] = json!([-1.0, -1.0, -1.0]);
        s[b] = json!([1.0, 1.0, 1.0]);
        let n = dir.join("stats.json");
        std::fs::write(&n, s.to_string()).unwrap();
        let (meta, t) = convert_beso(&dir, Some(&n)).unwrap();
        assert_eq!(meta.normalizer.kind, kind);
        assert!(t.contains_key(&format!("normalizer.{a}")));
    }
}

#[test]
fn beso_scaled_config_via_the_cli() {
    let dir = beso_run("cli", scaled(true));
    let out = dir.join("m.safetensors");
    let res = scoreflow()
        .args(["convert", "beso"])
        .arg(&dir)
        .arg("-o")
        .arg(&out)
        .output()
        .unwrap();
    assert!(!res.status.success());
    let err = String::from_utf8_lossy(&res.stderr);
    assert_has(&err, &["minmax", "--normalizer stats.json"]);
    assert!(!out.exists());
}

#[test]
fn beso_sequences_past_the_attention_kernel_are_refused() {
    // tiny: G = 1, so T = 64 gives 1 + 1 + 128 = 130 tokens.
    let dir = beso_run("long", |c| c.replace("window_size: 3", "window_size: 64"));
    let e = err_text(convert_beso(&dir, None));
    let limit = format!("exceed the attention kernel's {MAX_TOKENS}");
    assert_has(
        &e,
        &[
            "config.yaml",
            "sequences of 130 tokens",
            "(1 + G + 2T",
            &limit,
            "obs_seq_len",
            "goal_seq_len",
        ],
    );
    // Exactly MAX_TOKENS passes this check (and then meets the tensors).
    let t = (MAX_TOKENS - 2) / 2;
    let dir = beso_run("fits", |c| {
        c.replace("window_size: 3", &format!("window_size: {t}"))
    });
    let e = err_text(convert_beso(&dir, None));
    assert!(!e.contains("attention kernel"), "{e}");
    assert_has(&e, &["inner_model.pos_emb"]);
}

/// Standard scaler statistics for the tiny fixture (S 6, A 3), which upstream's Scaler
/// could produce.
fn good_stats() -> Value {
    json!({
        "obs_mean": vec![0.1; 6], "obs_std": [1.0, 2.0, 0.0, 1.0, 1.0, 1.0],
        "action_mean": vec![0.0; 3], "action_std": vec![1.0; 3],
        "action_min": [-1.0, -1.0, 0.5], "action_max": [1.0, 1.0, 0.5],
    })
}

/// The normaliser-file error for `stats` with the run folder `dir`.
fn normaliser_err(dir: &Path, stats: &Value) -> (scoreflow::Error, String) {
    let n = dir.join("stats.json");
    std::fs::write(&n, stats.to_string()).unwrap();
    let e = convert_beso(dir, Some(&n)).expect_err("expected an error");
    let m = e.to_string();
    // Named as the normaliser file, not as a checkpoint (item of the UA run).
    assert!(
        matches!(&e, scoreflow::Error::BadInput { name, .. } if name == "normaliser file"),
        "{m}"
    );
    assert!(m.contains(&n.display().to_string()), "{m}");
    assert!(!m.contains("checkpoint"), "{m}");
    (e, m)
}

#[test]
fn beso_unscaled_config_reads_only_the_clip_bounds() {
    // scale_data false: upstream's Scaler passes values through and reads only
    // the clip bounds; a file without them was silently a no-op.
    let dir = beso_run("unscaled", |c| c);
    let (_, m) = normaliser_err(&dir, &json!({ "obs_mean": vec![0.0; 6] }));
    assert_has(
        &m,
        &[
            "does not scale data",
            "scale_data: false",
            "lacks `action_min`, `action_max`",
        ],
    );
    // An empty file gives nothing the model would use either.
    let (_, m) = normaliser_err(&dir, &json!({}));
    assert_has(
        &m,
        &["scale_data: false", "lacks `action_min`, `action_max`"],
    );
    // The command line writes nothing.
    let out = dir.join("m.safetensors");
    let n = dir.join("stats.json");
    assert_has(
        &err_text(convert_main("beso", &dir, &out, Some(&n))),
        &["scale_data"],
    );
    assert!(!out.exists());
    // All six, as upstream's Scaler object holds them even for kitchen's
    // unscaled runs: accepted, and only the clip bounds are kept.
    std::fs::write(&n, good_stats().to_string()).unwrap();
    let (meta, t) = convert_beso(&dir, Some(&n)).unwrap();
    assert_eq!(meta.normalizer.kind, "identity");
    assert!(t.contains_key("normalizer.clip_high"));
    assert!(!t.contains_key("normalizer.obs_mean"));
    // The clip bounds alone are what such a file is for.
    let bounds = json!({ "action_min": vec![-1.0; 3], "action_max": vec![1.0; 3] });
    std::fs::write(&n, bounds.to_string()).unwrap();
    let (meta, t) = convert_beso(&dir, Some(&n)).unwrap();
    assert_eq!(meta.normalizer.kind, "identity");
    assert!(t.contains_key("normalizer.clip_high"));
}

#[test]
fn beso_normaliser_values_upstreams_scaler_cannot_produce_are_refused() {
    let dir = beso_run("nvalues", scaled(false));
    // Per-dimension zero std (a constant feature, upstream's + 1e-12) and
    // min == max under the standard scaler are what real data gives.
    let n = dir.join("good.json");
    std::fs::write(&n, good_stats().to_string()).unwrap();
    let (meta, _) = convert_beso(&dir, Some(&n)).unwrap();
    assert_eq!(meta.normalizer.kind, "standard");

    let edit = |key: &str, v: Value| {
        let mut s = good_stats();
        s[key] = v;
        s
    };
    let cases: Vec<(Value, Vec<&str>)> = vec![
        (
            edit("action_min", json!([2.0, -1.0, 3.0])),
            vec![
                "`action_min`[0] (2) is above `action_max`[0] (1)",
                "min <= max",
                "and at 1 more indices",
            ],
        ),
        (
            edit("obs_std", json!(vec![0.0; 6])),
            vec!["`obs_std` is 0 in every dimension"],
        ),
        (
            edit("action_std", json!([1.0, -0.5, 1.0])),
            vec!["`action_std`[1] is -0.5", "cannot be negative"],
        ),
        (
            edit("extra_field", json!(1)),
            vec!["unknown field `extra_field`", "obs_mean, obs_std"],
        ),
        (
            edit("obs_std", json!([1.0, 1e300, 1.0, 1.0, 1.0, -1e39])),
            vec![
                "`obs_std`[1] is 1e300, outside the f32 range",
                "and at 1 more indices",
            ],
        ),
        (
            edit("kind", json!(3)),
            vec!["`kind` is a number: expected a string"],
        ),
    ];
    for (stats, parts) in cases {
        let (_, m) = normaliser_err(&dir, &stats);
        assert_has(&m, &parts);
        assert!(!m.contains("non-finite"), "{m}");
    }
    // Several problems come together, one line each.
    let mut s = edit("action_min", json!(vec![5.0; 3]));
    s["obs_std"] = json!(vec![-1.0; 6]);
    let (_, m) = normaliser_err(&dir, &s);
    assert_has(&m, &["`obs_std`[0] is -1", "`action_min`[0] (5) is above"]);
    assert_eq!(m.lines().count(), 3, "{m}");
    s["typo"] = json!([1.0]);
    s["obs_mean"] = json!([0.0]);
    let (_, m) = normaliser_err(&dir, &s);
    assert_has(&m, &["unknown field `typo`", "`obs_mean` has 1 values"]);

    // The minmax scaler divides by max - min: equal bounds cannot have trained.
    let dir = beso_run("nvalues-mm", scaled(true));
    let mut s = good_stats();
    let o = s.as_object_mut().unwrap();
    o.remove("action_mean");
    o.remove("action_std");
    let (_, m) = normaliser_err(&dir, &s);
    assert_has(
        &m,
        &["`action_min`[2] equals `action_max`[2] (0.5)", "max - min"],
    );
    // The standard scaler's action statistics, which it does not read, are
    // accepted and left out.
    let mut all = good_stats();
    all["action_min"] = json!(vec![-2.0; 3]);
    all["action_max"] = json!(vec![2.0; 3]);
    let n = dir.join("stats.json");
    std::fs::write(&n, all.to_string()).unwrap();
    let (_, t) = convert_beso(&dir, Some(&n)).unwrap();
    assert!(!t.contains_key("normalizer.action_mean"));
}

#[test]
fn beso_state_dict_without_the_inner_model_prefix_is_named() {
    let sd =
        scoreflow::convert::read_state_dict(&beso_fixture().join("model_state_dict.pth")).unwrap();
    for (tag, rename, hint) in [
        ("noprefix", "", "carry no prefix"),
        ("model", "model.", "start with `model.` instead"),
        (
            "wrapped",
            "module.model.",
            "start with `module.model.` instead",
        ),
    ] {
        let dir = scratch(&format!("hard-beso-prefix-{tag}"));
        std::fs::create_dir_all(dir.join(".hydra")).unwrap();
        copy(
            &beso_fixture().join(".hydra/config.yaml"),
            &dir.join(".hydra/config.yaml"),
        );
        let renamed: BTreeMap<String, Tensor> = sd
            .iter()
            .map(|(k, t)| {
                let k = k.strip_prefix("inner_model.").unwrap();
                (format!("{rename}{k}"), t.clone())
            })
            .collect();
        std::fs::write(
            dir.join("state_dict.safetensors"),
            safetensors_bytes(&renamed, None).unwrap(),
        )
        .unwrap();
        let e = err_text(convert_beso(&dir, None));
        assert_has(
            &e,
            &[
                "no tensor name starts with `inner_model.`",
                &format!("`{rename}action_emb.bias`"),
                hint,
                "`inner_model.tok_emb.weight`",
            ],
        );
        assert!(!e.contains("blocks {}"), "{e}");
    }
}

// ---------------------------------------------------------------- Decision Diffuser

fn dd_fixture() -> PathBuf {
    fixtures().join("decision_diffuser/tiny")
}

fn dd_config() -> Value {
    serde_json::from_str(&std::fs::read_to_string(dd_fixture().join("config.json")).unwrap())
        .unwrap()
}

/// A DD folder: the tiny fixture's flat state_dict (edited) and, if given,
/// a config.json.
fn dd_run(
    tag: &str,
    config: Option<&Value>,
    edit: impl Fn(&mut BTreeMap<String, Tensor>),
) -> PathBuf {
    let dir = scratch(&format!("hard-dd-{tag}"));
    let mut sd: BTreeMap<String, Tensor> = read(&dd_fixture().join("state_dict.safetensors"))
        .into_iter()
        .collect();
    edit(&mut sd);
    std::fs::write(
        dir.join("state_dict.safetensors"),
        safetensors_bytes(&sd, None).unwrap(),
    )
    .unwrap();
    if let Some(c) = config {
        std::fs::write(dir.join("config.json"), c.to_string()).unwrap();
    }
    dir
}

fn no_loss_weights(sd: &mut BTreeMap<String, Tensor>) {
    assert!(sd.remove("loss_fn.weights").is_some());
}

#[test]
fn dd_missing_horizon_says_what_to_do() {
    let o = DdOverrides::default();
    // Neither config.json nor loss_fn.weights.
    let dir = dd_run("nohorizon", None, no_loss_weights);
    let e = err_text(convert_dd(&dir, &o));
    assert!(
        !e.contains("--horizon"),
        "names an option convert lacks: {e}"
    );
    assert_has(
        &e,
        &[
            "horizon",
            "loss_fn.weights",
            "there is no",
            "config.json",
            "expected a config.json",
            "\"horizon\"",
        ],
    );
    // The CLI path says the same.
    let out = dir.join("m.safetensors");
    let e = err_text(convert_main("dd", &dir, &out, None));
    assert!(!e.contains("--horizon"), "{e}");

    // A config.json without any horizon key.
    let mut c = dd_config();
    for k in [
        "model_kwargs_eval",
        "diffusion_kwargs_eval",
        "model_kwargs_train",
        "diffusion_kwargs_train",
        "Config",
    ] {
        if let Some(section) = c.get_mut(k).and_then(|v| v.as_object_mut()) {
            section.remove("horizon");
        }
    }
    let dir = dd_run("cfgnohorizon", Some(&c), no_loss_weights);
    let e = err_text(convert_dd(&dir, &o));
    assert!(!e.contains("--horizon"), "{e}");
    assert_has(&e, &["has none of", "`Config.horizon`", "loss_fn.weights"]);

    // Either source is enough.
    let dir = dd_run(
        "cfghorizon",
        Some(&json!({"Config": {"horizon": 12}})),
        no_loss_weights,
    );
    let (meta, _) = convert_dd(&dir, &o).unwrap();
    assert_eq!(meta.config["horizon"], 12);
    let dir = dd_run("losshorizon", None, |_| {});
    let (meta, _) = convert_dd(&dir, &o).unwrap();
    assert_eq!(meta.config["horizon"], 12);
}

#[test]
fn dd_config_values_of_the_wrong_type_are_errors() {
    let o = DdOverrides::default();
    let good = dd_run("typesok", Some(&dd_config()), |_| {});
    let (meta, _) = convert_dd(&good, &o).unwrap();
    assert_eq!(meta.diffusion.guidance, 1.2);

    let cases: Vec<(&str, Value, Vec<&str>)> = vec![
        (
            "/diffusion_kwargs_eval/condition_guidance_w",
            json!("1.5"),
            vec![
                "`diffusion_kwargs_eval.condition_guidance_w`",
                "\"1.5\"",
                "expected a number",
            ],
        ),
        (
            "/test_ret",
            json!("0.9"),
            vec!["`test_ret`", "\"0.9\"", "expected a number"],
        ),
        (
            "/model_kwargs_eval/horizon",
            json!("12"),
            vec![
                "`model_kwargs_eval.horizon`",
                "\"12\"",
                "expected a non-negative integer",
            ],
        ),
        (
            "/model_kwargs_eval/dim",
            json!(16.5),
            vec!["`model_kwargs_eval.dim`", "16.5", "non-negative integer"],
        ),
        (
            "/diffusion_kwargs_eval/n_timesteps",
            json!(true),
            vec!["`diffusion_kwargs_eval.n_timesteps`", "true", "integer"],
        ),
        (
            "/model_kwargs_eval/dim_mults",
            json!([1, "4", 8]),
            vec![
                "`model_kwargs_eval.dim_mults`",
                "[1,\"4\",8]",
                "expected a list of non-negative integers",
            ],
        ),
    ];
    for (ptr, value, parts) in cases {
        let mut c = dd_config();
        *c.pointer_mut(ptr).unwrap_or_else(|| panic!("{ptr}")) = value;
        let dir = dd_run("types", Some(&c), |_| {});
        let e = err_text(convert_dd(&dir, &o));
        assert_has(&e, &["config.json"]);
        assert_has(&e, &parts);
    }
    // A typed check holds even when an override replaces the value.
    let mut c = dd_config();
    c["diffusion_kwargs_eval"]["condition_guidance_w"] = json!("1.5");
    let dir = dd_run("typesover", Some(&c), |_| {});
    let over = DdOverrides {
        guidance: Some(2.0),
        ..Default::default()
    };
    assert_has(
        &err_text(convert_dd(&dir, &over)),
        &["condition_guidance_w", "expected a number"],
    );
}

// ---------------------------------------------------------------- CleanDiffuser

fn cd_fixture(name: &str) -> PathBuf {
    fixtures().join("cleandiffuser").join(name)
}

fn cd_model_json(name: &str) -> Value {
    serde_json::from_str(&std::fs::read_to_string(cd_fixture(name).join("model.json")).unwrap())
        .unwrap()
}

/// A folder with `files` of fixture `name` and its model.json edited.
fn cd_run(tag: &str, name: &str, files: &[&str], edit: impl Fn(&mut Value)) -> PathBuf {
    let dir = scratch(&format!("hard-cd-{tag}"));
    for f in files {
        copy(&cd_fixture(name).join(f), &dir.join(f));
    }
    let mut mj = cd_model_json(name);
    edit(&mut mj);
    std::fs::write(dir.join("model.json"), mj.to_string()).unwrap();
    dir
}

#[test]
fn cd_invdyn_from_upstreams_pt_file() {
    let o = CdOverrides::default();
    let (meta_ref, t_ref) = convert_cleandiffuser(&cd_fixture("dd_small"), &o).unwrap();
    assert!(meta_ref.config["invdyn"].is_object());

    // Only upstream's files: diffusion_ckpt_latest.pt and invdyn_ckpt_latest.pt.
    let dir = cd_run(
        "invdynpt",
        "dd_small",
        &["diffusion_ckpt_latest.pt", "invdyn_ckpt_latest.pt"],
        |_| {},
    );
    let (meta, t) = convert_cleandiffuser(&dir, &o).unwrap();
    assert_eq!(meta.config["invdyn"], meta_ref.config["invdyn"]);
    let inv: Vec<&String> = t.keys().filter(|k| k.starts_with("invdyn.")).collect();
    assert_eq!(inv.len(), 6, "{inv:?}");
    assert_eq!(
        t.keys().collect::<Vec<_>>(),
        t_ref.keys().collect::<Vec<_>>()
    );
    for (k, v) in &t {
        let bits = |x: &Tensor| x.data.iter().map(|f| f.to_bits()).collect::<Vec<_>>();
        assert_eq!(v.shape, t_ref[k].shape, "{k}");
        assert!(bits(v) == bits(&t_ref[k]), "tensor {k} differs");
    }
    // The written file loads with its inverse dynamics.
    let out = dir.join("model.safetensors");
    convert_main("cleandiffuser", &dir, &out, None).unwrap();
    let file = scoreflow::weights::ModelFile::open(&out).unwrap();
    assert!(file.meta.config["invdyn"].is_object());
    assert!(file.tensors.contains_key("invdyn.mlp.2.weight"));
}

#[test]
fn cd_invdyn_without_weights_is_an_error() {
    let dir = cd_run(
        "invdynnone",
        "dd_small",
        &["diffusion_ckpt_latest.pt"],
        |_| {},
    );
    let e = err_text(convert_cleandiffuser(&dir, &CdOverrides::default()));
    assert_has(
        &e,
        &[
            "`invdyn`",
            "invdyn.safetensors",
            "invdyn_ckpt_latest.pt",
            "expected one of them",
        ],
    );
    // Without the entry the planner converts (no inverse dynamics), as before.
    let dir = cd_run(
        "invdynnojson",
        "dd_small",
        &["diffusion_ckpt_latest.pt"],
        |m| {
            m.as_object_mut().unwrap().remove("invdyn");
        },
    );
    let (meta, _) = convert_cleandiffuser(&dir, &CdOverrides::default()).unwrap();
    assert!(meta.config["invdyn"].is_null());
}

#[test]
fn cd_model_json_values_of_the_wrong_type_are_errors() {
    let o = CdOverrides::default();
    type Edit = Box<dyn Fn(&mut Value)>;
    let cases: Vec<(&str, Edit, Vec<&str>)> = vec![
        (
            "dd_small",
            Box::new(|m| m["horizon"] = json!("8")),
            vec!["horizon = \"8\"", "expected a non-negative integer"],
        ),
        (
            "dp_chiunet_small",
            Box::new(|m| m["horizon"] = json!(4.5)),
            vec!["horizon = 4.5", "expected a non-negative integer"],
        ),
        (
            "dd_small",
            Box::new(|m| m["net"]["class"] = json!(3)),
            vec!["net.class = 3", "expected a string"],
        ),
        (
            "dd_small",
            Box::new(|m| m["cond"]["class"] = json!(["MLPCondition"])),
            vec!["cond.class = [\"MLPCondition\"]", "expected a string"],
        ),
        (
            "dd_small",
            Box::new(|m| m["diffusion"]["class"] = json!(false)),
            vec!["diffusion.class = false", "expected a string"],
        ),
        (
            "dd_small",
            Box::new(|m| m["pipeline"] = json!(7)),
            vec!["pipeline = 7", "expected a string"],
        ),
        (
            "dd_small",
            Box::new(|m| m["net"]["kwargs"]["timestep_emb_type"] = json!(1)),
            vec!["net.kwargs.timestep_emb_type = 1", "expected a string"],
        ),
        (
            "dd_small",
            Box::new(|m| m["diffusion"]["kwargs"]["noise_schedule"] = json!(0)),
            vec!["diffusion.kwargs.noise_schedule = 0", "expected a string"],
        ),
        (
            "dd_small",
            Box::new(|m| m["diffusion"]["kwargs"]["predict_noise"] = json!("true")),
            vec![
                "diffusion.kwargs.predict_noise = \"true\"",
                "expected true or false",
            ],
        ),
        (
            "dd_small",
            Box::new(|m| m["invdyn"]["out_activation"] = json!(2)),
            vec!["invdyn.out_activation = 2", "expected a string"],
        ),
        (
            "dd_small",
            Box::new(|m| m["invdyn"]["o_dim"] = json!("5")),
            vec!["invdyn.o_dim = \"5\"", "expected a non-negative integer"],
        ),
        (
            "dd_small",
            Box::new(|m| m["invdyn"] = json!([5, 3, 64])),
            vec!["invdyn = [5,3,64]", "expected a JSON object"],
        ),
        (
            "dd_small",
            Box::new(|m| m["net"]["kwargs"] = json!([7, 24])),
            vec!["net.kwargs = [7,24]", "expected a JSON object"],
        ),
        (
            "dd_small",
            Box::new(|m| m["net"]["kwargs"]["depth"] = json!("3")),
            vec![
                "net.kwargs.depth = \"3\"",
                "expected a non-negative integer",
            ],
        ),
    ];
    for (name, edit, parts) in cases {
        let files: &[&str] = if name == "dd_small" {
            &["state_dict.safetensors", "invdyn.safetensors"]
        } else {
            &["state_dict.safetensors"]
        };
        // The unedited copy converts.
        let ok = cd_run("typesok", name, files, |_| {});
        convert_cleandiffuser(&ok, &o).unwrap_or_else(|e| panic!("{name}: {e}"));
        let dir = cd_run("types", name, files, &edit);
        let e = err_text(convert_cleandiffuser(&dir, &o));
        assert_has(&e, &["model.json"]);
        assert!(
            !e.contains("missing"),
            "a wrong type reported as missing: {e}"
        );
        assert_has(&e, &parts);
    }
    // An absent horizon is still reported as missing.
    let dir = cd_run(
        "nohorizon",
        "dd_small",
        &["state_dict.safetensors", "invdyn.safetensors"],
        |m| {
            m.as_object_mut().unwrap().remove("horizon");
        },
    );
    assert_has(
        &err_text(convert_cleandiffuser(&dir, &o)),
        &["horizon", "missing from model.json"],
    );
}

#[test]
fn cd_bounds_from_upstreams_x_min_x_max_kwargs() {
    let o = CdOverrides::default();
    let files = &["state_dict.safetensors"];
    let clip = |meta: &scoreflow::weights::ModelMeta| {
        let d = &meta.config["diffusion"];
        (d["x_min"].clone(), d["x_max"].clone())
    };
    // idql_small: bounds +-1 on 2 action values; the same as upstream's kwargs.
    let (reference, _) = convert_cleandiffuser(&cd_fixture("idql_small"), &o).unwrap();
    let dir = cd_run("xkw", "idql_small", files, |m| {
        m.as_object_mut().unwrap().remove("bounds");
        m["diffusion"]["kwargs"]["x_min"] = json!([[-1.0, -1.0]]);
        m["diffusion"]["kwargs"]["x_max"] = json!(1.0);
    });
    let (meta, _) = convert_cleandiffuser(&dir, &o).unwrap();
    assert_eq!(clip(&meta), clip(&reference));
    assert_eq!(clip(&meta).0, json!([-1.0, -1.0]));
    // One without the other, both spellings at once, or the wrong count: errors.
    for (tag, edit, want) in [
        (
            "xkw1",
            Box::new(|m: &mut Value| {
                m.as_object_mut().unwrap().remove("bounds");
                m["diffusion"]["kwargs"]["x_max"] = json!(1.0);
            }) as Box<dyn Fn(&mut Value)>,
            "only one of x_min and x_max",
        ),
        (
            "xkw2",
            Box::new(|m: &mut Value| {
                m["diffusion"]["kwargs"]["x_min"] = json!(-1.0);
                m["diffusion"]["kwargs"]["x_max"] = json!(1.0);
            }),
            "give one",
        ),
        (
            "xkw3",
            Box::new(|m: &mut Value| {
                m.as_object_mut().unwrap().remove("bounds");
                m["diffusion"]["kwargs"]["x_min"] = json!([-1.0, -1.0, -1.0]);
                m["diffusion"]["kwargs"]["x_max"] = json!(1.0);
            }),
            "has 3 values",
        ),
    ] {
        let dir = cd_run(tag, "idql_small", files, edit);
        let e = err_text(convert_cleandiffuser(&dir, &o));
        assert!(e.contains(want), "{tag}: {e}");
    }
}

#[test]
fn cd_unknown_or_unsupported_diffusion_kwargs_are_errors() {
    let o = CdOverrides::default();
    let files = &["state_dict.safetensors"];
    for (tag, edit, want) in [
        (
            "kwtypo",
            Box::new(|m: &mut Value| m["diffusion"]["kwargs"]["predict_nosie"] = json!(false))
                as Box<dyn Fn(&mut Value)>,
            "diffusion.kwargs.predict_nosie is not an argument of DiscreteDiffusionSDE",
        ),
        (
            "kwdisc",
            Box::new(|m: &mut Value| m["diffusion"]["kwargs"]["discretization"] = json!("sigmoid")),
            "discretization = \"sigmoid\"",
        ),
        (
            "kwparams",
            Box::new(|m: &mut Value| {
                m["diffusion"]["kwargs"]["noise_schedule_params"] = json!({"s": 0.01})
            }),
            "noise_schedule_params",
        ),
    ] {
        let dir = cd_run(tag, "idql_small", files, edit);
        let e = err_text(convert_cleandiffuser(&dir, &o));
        assert!(e.contains(want), "{tag}: {e}");
    }
    // Upstream's defaults, spelt out, still convert.
    let dir = cd_run("kwdefaults", "idql_small", files, |m| {
        m["diffusion"]["kwargs"]["discretization"] = json!("uniform");
        m["diffusion"]["kwargs"]["noise_schedule_params"] = json!(null);
        m["diffusion"]["kwargs"]["epsilon"] = json!(1e-3);
    });
    convert_cleandiffuser(&dir, &o).unwrap();
}

#[test]
fn cd_bounds_shape_must_fit_one_sample() {
    let o = CdOverrides::default();
    // dp_chiunet_small samples [8, 2]; its bounds.shape is [1, 8, 2].
    let dir = cd_run(
        "bshape",
        "dp_chiunet_small",
        &["state_dict.safetensors"],
        |m| {
            m["bounds"]["shape"] = json!([1, 8, 3]);
        },
    );
    let e = err_text(convert_cleandiffuser(&dir, &o));
    assert!(
        e.contains("bounds.shape = [1,8,3]: expected [1, 8, 2]"),
        "{e}"
    );
    // Without the leading 1 it is the sample's shape: accepted.
    let dir = cd_run(
        "bshape2",
        "dp_chiunet_small",
        &["state_dict.safetensors"],
        |m| {
            m["bounds"]["shape"] = json!([8, 2]);
        },
    );
    convert_cleandiffuser(&dir, &o).unwrap();
}

#[test]
fn cd_unknown_net_and_cond_kwargs_are_errors() {
    let o = CdOverrides::default();
    let files = &["state_dict.safetensors", "invdyn.safetensors"];
    type Edit = Box<dyn Fn(&mut Value)>;
    let cases: Vec<(&str, &str, Edit, &str)> = vec![
        (
            "netkw",
            "dd_small",
            Box::new(|m| m["net"]["kwargs"]["n_head"] = json!(3)),
            "net.kwargs.n_head is not an argument of DiT1d",
        ),
        (
            "condkw",
            "dd_small",
            Box::new(|m| m["cond"]["kwargs"]["activation"] = json!("SiLU")),
            "cond.kwargs.activation is not an argument of MLPCondition",
        ),
        (
            "invdynkw",
            "dd_small",
            Box::new(|m| m["invdyn"]["hidden"] = json!(64)),
            "invdyn.hidden is not an argument of MlpInvDynamic",
        ),
        (
            "mlpparams",
            "idql_small",
            Box::new(|m| m["net"]["kwargs"]["timestep_emb_params"] = json!({"max_positions": 100})),
            "timestep_emb_params",
        ),
        (
            "edmxmin",
            "edm_dit_small",
            Box::new(|m| m["diffusion"]["kwargs"]["x_min"] = json!(-1.0)),
            "diffusion.kwargs.x_min is not an argument of EDM",
        ),
        (
            "classifier",
            "idql_small",
            Box::new(|m| m["diffusion"]["kwargs"]["classifier"] = json!("CumRewClassifier")),
            "classifier guidance is not supported",
        ),
        (
            "ddpmparams",
            "dp_dit_small",
            Box::new(|m| m["diffusion"]["kwargs"]["beta_schedule_params"] = json!({"s": 0.01})),
            "beta_schedule_params",
        ),
        (
            "rfdisc",
            "rf_dit_small",
            Box::new(|m| m["diffusion"]["kwargs"]["discretization"] = json!("sigmoid")),
            "discretization",
        ),
    ];
    for (tag, name, edit, want) in cases {
        let present: Vec<&str> = files
            .iter()
            .copied()
            .filter(|f| cd_fixture(name).join(f).is_file())
            .collect();
        let dir = cd_run(tag, name, &present, edit);
        let e = err_text(convert_cleandiffuser(&dir, &o));
        assert!(e.contains(want), "{tag}: {e}");
    }
}

#[test]
fn cd_mlp_condition_act_defaults_to_upstreams_leaky_relu() {
    // DiffuserLite builds MLPCondition(1, emb, hidden_dims=[emb]) with no act.
    let dir = cd_run(
        "noact",
        "dd_small",
        &["state_dict.safetensors", "invdyn.safetensors"],
        |m| {
            m["cond"]["kwargs"].as_object_mut().unwrap().remove("act");
        },
    );
    let (meta, _) = convert_cleandiffuser(&dir, &CdOverrides::default()).unwrap();
    let text = meta.config.to_string();
    assert!(text.contains("\"act\":\"LeakyReLU\""), "{text}");
}

#[test]
fn cd_invdyn_weights_without_an_entry_are_an_error() {
    let dir = cd_run(
        "invdynnoentry",
        "dd_small",
        &["state_dict.safetensors", "invdyn_ckpt_latest.pt"],
        |m| {
            m.as_object_mut().unwrap().remove("invdyn");
        },
    );
    let e = err_text(convert_cleandiffuser(&dir, &CdOverrides::default()));
    assert_has(
        &e,
        &[
            "invdyn_ckpt_latest.pt",
            "no `invdyn` entry",
            "o_dim",
            "to convert the planner alone",
        ],
    );
}

#[test]
fn cd_untrainable_positional_is_positional() {
    // Upstream's UntrainablePositionalEmbedding has PositionalEmbedding's forward.
    let o = CdOverrides::default();
    let files = &["state_dict.safetensors"];
    for name in ["idql_small", "dp_chiunet_small"] {
        let (meta_ref, t_ref) = convert_cleandiffuser(&cd_fixture(name), &o).unwrap();
        let dir = cd_run(&format!("untrainpos-{name}"), name, files, |m| {
            m["net"]["kwargs"]["timestep_emb_type"] = json!("untrainable_positional")
        });
        let (meta, t) = convert_cleandiffuser(&dir, &o).unwrap();
        assert_eq!(meta.config, meta_ref.config, "{name}");
        assert_eq!(t.len(), t_ref.len(), "{name}");
    }
}

/// Without config.json the loss weights still tell: upstream zeroes their
/// row 0 only for a noise-predicting model.
#[test]
fn dd_checkpoint_trained_with_predict_epsilon_false_is_refused() {
    let dir = dd_run("x0-pred", None, |sd| {
        let w = sd.get_mut("loss_fn.weights").unwrap();
        let o = w.shape[1];
        assert!(
            w.data[..o].iter().all(|&v| v == 0.0),
            "the fixture predicts eps"
        );
        w.data[..o].fill(1.0);
    });
    let e = err_text(convert_dd(&dir, &DdOverrides::default()));
    assert_has(
        &e,
        &["loss_fn.weights row 0 is not zero", "predict_epsilon=False"],
    );
}

#[test]
fn dd_unsupported_switches_are_errors() {
    let o = DdOverrides::default();
    for (ptr, value, parts) in [
        (
            "/diffusion_kwargs_eval/predict_epsilon",
            json!(false),
            vec![
                "`diffusion_kwargs_eval.predict_epsilon` is false",
                "predict_epsilon = true",
            ],
        ),
        (
            "/diffusion_kwargs_eval/clip_denoised",
            json!(false),
            vec![
                "`diffusion_kwargs_eval.clip_denoised` is false",
                "clip_denoised = true",
            ],
        ),
        (
            "/diffusion_kwargs_train/ar_inv",
            json!(true),
            vec!["`diffusion_kwargs_train.ar_inv` is true", "ARInvModel"],
        ),
        (
            "/model_kwargs_train/calc_energy",
            json!(true),
            vec![
                "`model_kwargs_train.calc_energy` is true",
                "calc_energy = false",
            ],
        ),
        (
            "/Config/predict_epsilon",
            json!("yes"),
            vec!["`Config.predict_epsilon`", "expected true or false"],
        ),
        // Upstream reads None as false: null is no "not set".
        (
            "/diffusion_kwargs_eval/clip_denoised",
            json!(null),
            vec![
                "`diffusion_kwargs_eval.clip_denoised` is null",
                "expected true or false",
            ],
        ),
        (
            "/diffusion_kwargs_eval/horizon",
            json!(null),
            vec!["`diffusion_kwargs_eval.horizon` is null"],
        ),
    ] {
        let mut c = dd_config();
        if ptr.starts_with("/Config/") {
            // Config is the last place looked: drop the earlier sections' key.
            for s in ["diffusion_kwargs_eval", "diffusion_kwargs_train"] {
                c[s].as_object_mut().unwrap().remove("predict_epsilon");
            }
        }
        *c.pointer_mut(ptr).unwrap_or_else(|| panic!("{ptr}")) = value;
        let dir = dd_run("switches", Some(&c), |_| {});
        let e = err_text(convert_dd(&dir, &o));
        assert_has(&e, &parts);
    }
}

#[test]
fn beso_other_classes_and_embeddings_are_refused_by_name() {
    for (tag, from, to, want) in [
        (
            "vision",
            "score_gpts.DiffusionGPT",
            "score_gpts.VisionDiffusionGPT",
            "`agents.model.inner_model._target_` is \"beso.agents.diffusion_agents.k_diffusion.score_gpts.VisionDiffusionGPT\": only upstream BESO's DiffusionGPT",
        ),
        (
            "fourier",
            "embedding_type: Linear",
            "embedding_type: GaussianFourier",
            "`agents.model.inner_model.time_embedding_fn.embedding_type` is \"GaussianFourier\": only the Linear sigma embedding",
        ),
        (
            "wrapper",
            "score_wrappers.GCDenoiser",
            "score_wrappers.OtherDenoiser",
            "`agents.model._target_`",
        ),
    ] {
        let dir = beso_run(tag, |c| {
            assert!(c.contains(from), "{from}");
            c.replace(from, to)
        });
        let e = err_text(convert_beso(&dir, None));
        assert!(e.contains(want), "{tag}: {e}");
    }
}

#[test]
fn cd_temperature_from_model_json_and_pipeline_names_checked() {
    let o = CdOverrides::default();
    let files = &["state_dict.safetensors"];
    // dp_chiunet_small: pipeline diffusion_policy, temperature 1 by default.
    let t_of = |meta: &scoreflow::weights::ModelMeta| meta.config["temperature"].as_f64();
    let (meta, _) = convert_cleandiffuser(&cd_fixture("dp_chiunet_small"), &o).unwrap();
    assert_eq!(t_of(&meta), Some(1.0));
    let dir = cd_run("temp-json", "dp_chiunet_small", files, |m| {
        m["temperature"] = json!(0.7)
    });
    let (meta, _) = convert_cleandiffuser(&dir, &o).unwrap();
    assert!((t_of(&meta).unwrap() - 0.7).abs() < 1e-6);
    for (tag, edit, want) in [
        (
            "temp-bad",
            Box::new(|m: &mut Value| m["temperature"] = json!("1.0")) as Box<dyn Fn(&mut Value)>,
            "temperature = \"1.0\": expected a finite number",
        ),
        (
            "pipe-bad",
            Box::new(|m: &mut Value| m["pipeline"] = json!("pusht")),
            "pipeline = \"pusht\": expected one of",
        ),
    ] {
        let dir = cd_run(tag, "dp_chiunet_small", files, edit);
        let e = err_text(convert_cleandiffuser(&dir, &o));
        assert!(e.contains(want), "{tag}: {e}");
    }
}

#[test]
fn cd_diffuserlite_defaults_are_its_scripts() {
    // rf_dit_small is a DiffuserLite planner: 3 quad_continuous Euler steps.
    let (meta, _) =
        convert_cleandiffuser(&cd_fixture("rf_dit_small"), &CdOverrides::default()).unwrap();
    assert_eq!(
        (
            meta.diffusion.steps,
            meta.diffusion.schedule.as_str(),
            meta.diffusion.sampler.as_str()
        ),
        (3, "quad_continuous", "euler")
    );
}

#[test]
fn cd_huge_level_counts_are_named() {
    let dir = cd_run("huge-t", "idql_small", &["state_dict.safetensors"], |m| {
        m["diffusion"]["kwargs"]["diffusion_steps"] = json!(1_000_000_000u64)
    });
    let e = err_text(convert_cleandiffuser(&dir, &CdOverrides::default()));
    assert!(
        e.contains("diffusion_steps 1000000000: expected at most"),
        "{e}"
    );
    assert!(!e.contains("sampling steps"), "{e}");
}

#[test]
fn cd_diffuserlite_folder_with_its_fancy_invdyn_converts_the_planner() {
    // DiffuserLite saves a FancyMlpInvDynamic (keys model.*) beside the
    // planner; scoreflow does not run it, so the planner converts alone.
    let fancy: BTreeMap<String, Tensor> = [(
        "model.0.weight".to_string(),
        Tensor {
            shape: vec![2, 2],
            data: vec![0.0; 4],
        },
    )]
    .into_iter()
    .collect();
    let dir = cd_run(
        "dlite-fancy",
        "rf_dit_small",
        &["diffusion0_ckpt_latest.pt"],
        |_| {},
    );
    std::fs::write(
        dir.join("invdyn.safetensors"),
        safetensors_bytes(&fancy, None).unwrap(),
    )
    .unwrap();
    let (meta, _) = convert_cleandiffuser(&dir, &CdOverrides::default()).unwrap();
    assert!(meta.config["invdyn"].is_null());
    // Upstream pipeline_names map to their method.
    let dir = cd_run(
        "pipe-name",
        "dp_chiunet_small",
        &["state_dict.safetensors"],
        |m| m["pipeline"] = json!("dp_pusht"),
    );
    let (meta, _) = convert_cleandiffuser(&dir, &CdOverrides::default()).unwrap();
    assert_eq!(meta.config["temperature"].as_f64(), Some(1.0));
    // The continuous classes take no level count.
    let dir = cd_run(
        "rf-steps",
        "rf_dit_small",
        &["diffusion0_ckpt_latest.pt"],
        |m| m["diffusion"]["kwargs"]["diffusion_steps"] = json!(1000),
    );
    let e = err_text(convert_cleandiffuser(&dir, &CdOverrides::default()));
    assert!(
        e.contains(
            "diffusion.kwargs.diffusion_steps is not an argument of ContinuousRectifiedFlow"
        ),
        "{e}"
    );
}

#[test]
fn dd_short_horizons_and_config_disagreements_are_refused() {
    let o = DdOverrides::default();
    // Horizon 1: the inverse dynamics need states 0 and 1.
    let dir = dd_run(
        "h1",
        Some(&json!({"Config": {"horizon": 1}})),
        no_loss_weights,
    );
    let e = err_text(convert_dd(&dir, &o));
    assert!(e.contains("horizon 1: expected at least 2"), "{e}");
    // transition_dim is the state width; kernel_size is 5.
    for (ptr, value, want) in [
        (
            "/model_kwargs_eval/transition_dim",
            json!(9),
            "transition_dim is 9",
        ),
        (
            "/model_kwargs_eval/kernel_size",
            json!(3),
            "kernel_size is 3",
        ),
    ] {
        let mut c = dd_config();
        c.pointer_mut("/model_kwargs_eval")
            .unwrap()
            .as_object_mut()
            .unwrap()
            .insert(ptr.rsplit('/').next().unwrap().into(), value);
        let dir = dd_run("disagree", Some(&c), |_| {});
        let e = err_text(convert_dd(&dir, &o));
        assert!(e.contains(want), "{ptr}: {e}");
    }
}

#[test]
fn dd_unknown_constructor_kwargs_are_errors() {
    let mut c = dd_config();
    c["diffusion_kwargs_eval"]["predict_epsion"] = json!(false);
    let dir = dd_run("dd-typo", Some(&c), |_| {});
    let e = err_text(convert_dd(&dir, &DdOverrides::default()));
    assert!(
        e.contains(
            "`diffusion_kwargs_eval.predict_epsion` is not an argument of upstream's GaussianInvDynDiffusion"
        ),
        "{e}"
    );
    let mut c = dd_config();
    c["model_kwargs_train"]["dims"] = json!(16);
    let dir = dd_run("dd-typo2", Some(&c), |_| {});
    let e = err_text(convert_dd(&dir, &DdOverrides::default()));
    assert!(
        e.contains("`model_kwargs_train.dims` is not an argument of upstream's TemporalUnet"),
        "{e}"
    );
}
