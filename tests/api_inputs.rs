//! Library calls an app makes with values the CLI never passes: network
//! times out of range, bare inverse-dynamics rows, crafted configs. Each is
//! a typed error, never a panic (which also poisoned the shape's plan) or a
//! plausible-looking result.

mod common;
use common::*;
use scoreflow::cd::sde::NetTime;
use scoreflow::cd::CleanDiffuser;
use scoreflow::weights::{model_bytes, ModelFile, ModelMeta, Tensor};
use scoreflow::Error;
use std::collections::BTreeMap;
use std::path::PathBuf;

fn file_of(meta: &ModelMeta, tensors: &BTreeMap<String, Tensor>) -> ModelFile {
    let bytes = model_bytes(meta, tensors).unwrap();
    ModelFile::from_bytes(PathBuf::from("test.safetensors"), &bytes).unwrap()
}

fn cd_fixture(name: &str) -> CleanDiffuser {
    let dir = fixtures().join("cleandiffuser").join(name);
    let (meta, tensors) =
        scoreflow::convert::cd::convert_cleandiffuser(&dir, &Default::default()).unwrap();
    CleanDiffuser::from_file(gpu(), &file_of(&meta, &tensors)).unwrap()
}

fn bad_input<T>(r: scoreflow::Result<T>, what: &str) -> String {
    match r {
        Err(Error::BadInput { name, reason }) if name == what => reason,
        Err(e) => panic!("expected a bad `{what}`, got {e}"),
        Ok(_) => panic!("expected a bad `{what}`, got a result"),
    }
}

#[test]
fn network_times_out_of_range_are_bad_inputs() {
    // IDQL: its MLP reads row k of a T-row time table.
    let idql = cd_fixture("idql_small");
    let t = idql.cfg.diffusion.diffusion_steps as i64;
    let per = idql.cfg.backbone.per();
    let x = vec![0.1f32; 2 * per];
    let cond = vec![0.2f32; 2 * idql.cfg.backbone.cond_dim()];
    for k in [t, -1, i64::MAX] {
        let why = bad_input(idql.predict_at(&x, NetTime::Int(k), Some(&cond)), "t");
        assert!(why.contains(&format!("expected 0 to {}", t - 1)), "{why}");
    }
    // The shape still works after the refused calls.
    let ok = idql.predict(&x, 3, Some(&cond)).unwrap();
    assert!(ok.iter().all(|v| v.is_finite()));

    // DiT on a continuous process: a float time must be finite.
    let dit = cd_fixture("dd_small");
    let per = dit.cfg.backbone.per();
    let x = vec![0.1f32; per];
    for f in [f32::NAN, f32::INFINITY] {
        bad_input(dit.predict_at(&x, NetTime::Float(f), None), "t");
    }
    // Inputs that would overflow float32 inside the network are refused,
    // not answered with an output that no longer depends on them.
    let huge = vec![1e30f32; per];
    let why = bad_input(dit.predict_at(&huge, NetTime::Float(0.5), None), "x");
    assert!(why.contains("within +-1e8"), "{why}");
    let p = dit.predict_at(&vec![1e7f32; per], NetTime::Float(0.5), None);
    assert!(p.unwrap().iter().all(|v| v.is_finite()));
}

/// Finite values past float32's reach inside the network (obs 1e20 and
/// -1e20 gave the same action), and a CleanDiffuser condition of 1e30, are
/// bad inputs naming the input.
#[test]
fn inputs_beyond_the_networks_float32_range_are_refused() {
    let m = scoreflow::Model::from_file(gpu(), &fixture_model("tiny")).unwrap();
    let c = m.dims();
    let goal = vec![0.2f32; c.goal_seq_len * c.obs_dim];
    let run = |v: f32, goal_v: f32| {
        let mut obs = vec![0.1f32; c.obs_seq_len * c.obs_dim];
        obs[1] = v;
        let goal: Vec<f32> = goal.iter().map(|_| goal_v).collect();
        m.sample(&scoreflow::SampleRequest {
            obs: &obs,
            goal: &goal,
            batch: 1,
            x_init: None,
            step_noise: None,
            settings: scoreflow::Settings {
                seed: 1,
                ..Default::default()
            },
        })
    };
    for v in [1e20f32, -1e20, 3e38] {
        let why = bad_input(run(v, 0.2), "obs");
        assert!(
            why.contains("flat index 1") && why.contains("within +-1e8"),
            "{why}"
        );
    }
    bad_input(run(0.1, 1e9), "goal");
    // Large but representable values still sample.
    assert!(run(1e4, 0.2).unwrap().x0.iter().all(|v| v.is_finite()));

    let idql = cd_fixture("idql_small");
    let cond_dim = idql.cfg.backbone.cond_dim();
    let cond = vec![1e30f32; 2 * cond_dim];
    let r = scoreflow::cd::CdRequest {
        condition: &cond,
        n: 2,
        ..scoreflow::cd::CdRequest::default()
    };
    bad_input(idql.sample(&r), "condition");
}

/// A tensor built in memory whose shape disagrees with its values is an
/// error from the writers and the checks, not a panic.
#[test]
fn tensors_whose_shape_disagrees_with_their_values_are_errors() {
    let mut t = BTreeMap::new();
    t.insert(
        "w".to_string(),
        Tensor {
            shape: vec![2, 3],
            data: vec![0.0; 5],
        },
    );
    match scoreflow::weights::safetensors_bytes(&t, None) {
        Err(e) => assert_has(&e.to_string(), &["`w`", "[2, 3]", "5 values"]),
        Ok(_) => panic!("wrote a tensor of 5 values as [2, 3]"),
    }
    let d = mixture_defaults();
    // Two components of [t = 2, A = 3]: means need 12 values.
    let (meta, tensors) =
        scoreflow::model::gmm::model(&[0.5, 0.5], &[1.0; 11], &[0.3, 0.3], 2, 3, d);
    assert!(model_bytes(&meta, &tensors).is_err());
    let file = ModelFile {
        path: PathBuf::from("in memory"),
        meta,
        tensors: tensors.into_iter().collect(),
    };
    let why = err_text(scoreflow::engine::check_model_file(&file));
    assert!(
        why.contains("`gmm.means` has shape [2, 6] but 11 values"),
        "{why}"
    );
}

/// A Policy keeps observation histories: an unconditional model is refused
/// at construction, naming why, rather than failing every act on an input
/// the caller never passed.
#[test]
fn a_policy_refuses_a_model_without_observations() {
    let d = mixture_defaults();
    let (meta, tensors) =
        scoreflow::model::gmm::model(&[0.5, 0.5], &[1.0; 12], &[0.3, 0.3], 2, 3, d);
    let m = scoreflow::Model::from_file(gpu(), &file_of(&meta, &tensors)).unwrap();
    match scoreflow::Policy::new(std::sync::Arc::new(m), 2, Default::default()) {
        Err(Error::BadInput { name, reason }) => {
            assert_eq!(name, "model");
            assert!(reason.contains("takes no observations"), "{reason}");
        }
        Err(e) => panic!("{e}"),
        Ok(_) => panic!("a Policy over an unconditional model"),
    }
}

#[test]
fn inverse_dynamics_checks_its_rows() {
    let dir = fixtures().join("decision_diffuser").join("tiny");
    let (meta, tensors) = scoreflow::convert::convert_dd(&dir, &Default::default()).unwrap();
    let dd = scoreflow::dd::DecisionDiffuser::from_file(gpu(), &file_of(&meta, &tensors)).unwrap();
    let k = 2 * dd.cfg.obs_dim;
    for len in [0, k - 3, k + 1] {
        let why = bad_input(dd.inverse_dynamics(&vec![0.5; len]), "obs_comb");
        assert!(why.contains(&format!("{k}")), "{why}");
    }
    // ReLU would have turned the NaN into an ordinary action.
    bad_input(dd.inverse_dynamics(&vec![f32::NAN; k]), "obs_comb");
    assert_eq!(
        dd.inverse_dynamics(&vec![0.5; 2 * k]).unwrap().len(),
        2 * dd.cfg.action_dim
    );
}

#[test]
fn crafted_beso_configs_are_refused_before_anything_is_sized() {
    let cfg = scoreflow::model::beso_gpt::preset("block_push").unwrap();
    let (meta, tensors) = scoreflow::model::beso_gpt::random_model(
        &scoreflow::model::beso_gpt::BesoGptConfig {
            embed_dim: 24,
            n_layers: 1,
            n_heads: 2,
            ..cfg
        },
        1,
    );
    for (field, value) in [
        // 2^40 layers: listing their tensors exhausted memory.
        ("n_layers", serde_json::json!(1u64 << 40)),
        // 1 + G + 2T wrapped around to a small token count.
        ("goal_seq_len", serde_json::json!(u64::MAX)),
        ("obs_seq_len", serde_json::json!(1u64 << 63)),
    ] {
        let mut m = meta.clone();
        m.config[field] = value;
        match scoreflow::Model::from_file(gpu(), &file_of(&m, &tensors)) {
            Err(Error::BadMetadata { reason, .. }) => {
                assert!(reason.contains(field), "{field}: {reason}")
            }
            Err(e) => panic!("{field}: {e}"),
            Ok(_) => panic!("{field}: loaded"),
        }
    }
}

#[test]
fn files_that_would_not_load_or_sample_fail_the_device_free_check() {
    use scoreflow::engine::check_model_file;
    let beso = fixture_model("tiny");
    check_model_file(&beso).unwrap();
    let cd_dir = fixtures().join("cleandiffuser").join("dd_small");
    let (meta, tensors) =
        scoreflow::convert::cd::convert_cleandiffuser(&cd_dir, &Default::default()).unwrap();
    check_model_file(&file_of(&meta, &tensors)).unwrap();
    let dd_dir = fixtures().join("decision_diffuser").join("tiny");
    let (dd_meta, dd_tensors) =
        scoreflow::convert::convert_dd(&dd_dir, &Default::default()).unwrap();
    check_model_file(&file_of(&dd_meta, &dd_tensors)).unwrap();

    let beso_parts = || {
        let dir = fixtures().join("beso").join("tiny");
        scoreflow::convert::convert_beso(&dir, None).unwrap()
    };
    // A NaN weight, a default of 0 steps, a negative default sigma_min.
    let (meta, mut tensors) = beso_parts();
    tensors.values_mut().next().unwrap().data[0] = f32::NAN;
    assert!(err_text(check_model_file(&file_of(&meta, &tensors))).contains("non-finite"));
    // A float64 weight past f32::MAX is inf once converted: said so.
    let (meta, mut tensors) = beso_parts();
    tensors.values_mut().next().unwrap().data[0] = 1e300f64 as f32;
    let why = err_text(check_model_file(&file_of(&meta, &tensors)));
    assert!(why.contains("float64 value past"), "{why}");
    let (mut meta, tensors) = beso_parts();
    meta.diffusion.steps = 0;
    assert!(err_text(check_model_file(&file_of(&meta, &tensors))).contains("steps"));
    let (mut meta, tensors) = beso_parts();
    meta.diffusion.sigma_min = -1.0;
    assert!(err_text(check_model_file(&file_of(&meta, &tensors))).contains("sigma_min"));
    // A normaliser block loading refuses: an unknown kind.
    let (mut meta, tensors) = beso_parts();
    meta.normalizer.kind = "bogus".into();
    assert!(err_text(check_model_file(&file_of(&meta, &tensors))).contains("bogus"));
    // A Gaussian-mixture file with a tensor missing.
    let defaults = mixture_defaults();
    let (gmm_meta, mut gmm_tensors) =
        scoreflow::model::gmm::model(&[0.5, 0.5], &[1.0, -1.0], &[0.3, 0.3], 1, 1, defaults);
    check_model_file(&file_of(&gmm_meta, &gmm_tensors)).unwrap();
    gmm_tensors.remove("gmm.stds");
    assert!(err_text(check_model_file(&file_of(&gmm_meta, &gmm_tensors))).contains("gmm.stds"));
    // Decision Diffuser: a default guidance a call would refuse.
    let mut m = dd_meta.clone();
    m.diffusion.guidance = 5000.0;
    assert!(err_text(check_model_file(&file_of(&m, &dd_tensors))).contains("5000"));
    // CleanDiffuser defaults a call would refuse: guidance past +-1000, an
    // unknown step schedule.
    for edit in [
        |m: &mut ModelMeta| m.diffusion.guidance = 2000.0,
        |m: &mut ModelMeta| m.diffusion.schedule = "bogus".into(),
    ] {
        let (mut meta, tensors) =
            scoreflow::convert::cd::convert_cleandiffuser(&cd_dir, &Default::default()).unwrap();
        edit(&mut meta);
        assert!(check_model_file(&file_of(&meta, &tensors)).is_err());
    }
    // CleanDiffuser and DD: a missing tensor.
    let (meta, mut tensors) =
        scoreflow::convert::cd::convert_cleandiffuser(&cd_dir, &Default::default()).unwrap();
    let k = tensors.keys().next().unwrap().clone();
    tensors.remove(&k);
    assert!(err_text(check_model_file(&file_of(&meta, &tensors))).contains(&k));
    let mut dd_tensors = dd_tensors;
    let k = dd_tensors.keys().last().unwrap().clone();
    dd_tensors.remove(&k);
    assert!(err_text(check_model_file(&file_of(&dd_meta, &dd_tensors))).contains(&k));
    // `scoreflow info` fails on such a file.
    let dir = scratch("api-inputs-info");
    let path = dir.join("nan.safetensors");
    let (meta, mut tensors) = beso_parts();
    tensors.values_mut().next().unwrap().data[0] = f32::NAN;
    scoreflow::weights::write_model(&path, &meta, &tensors).unwrap();
    let e = run_err(scoreflow().arg("info").arg(&path));
    assert!(e.contains("non-finite"), "{e}");
}

/// A config whose interpolations double a string 40 times is an error on
/// the keys that pass the bound, not an allocation until the process aborts;
/// its other keys still resolve.
#[test]
fn hydra_string_bombs_are_bounded() {
    let mut text = String::from("model:\n  device: cpu\nx0: \"");
    text.push_str(&"a".repeat(100));
    text.push_str("\"\n");
    for i in 0..40 {
        text.push_str(&format!("x{}: \"${{x{i}}}${{x{i}}}\"\n", i + 1));
    }
    let cfg =
        scoreflow::convert::HydraConfig::parse(std::path::Path::new("config.yaml"), &text).unwrap();
    assert_eq!(
        cfg.get("model.device").and_then(|v| v.as_str()),
        Some("cpu")
    );
    assert_eq!(
        cfg.get("x3").and_then(|v| v.as_str()).map(str::len),
        Some(800)
    );
    let e = err_text(cfg.lookup("x40"));
    assert!(e.contains("passes 1048576 bytes"), "{e}");
    // One 800 KB value copied into 100 keys passes the 64 MiB total.
    for i in 0..100 {
        text.push_str(&format!("y{i}: \"${{x13}}\"\n"));
    }
    let cfg =
        scoreflow::convert::HydraConfig::parse(std::path::Path::new("config.yaml"), &text).unwrap();
    assert_eq!(
        cfg.get("y0").and_then(|v| v.as_str()).map(str::len),
        Some(819_200)
    );
    let e = err_text(cfg.lookup("y99"));
    assert!(e.contains("more than 67108864 bytes"), "{e}");
}

/// Normaliser statistics convert refuses are refused at load too (a file
/// edited afterwards sampled actions outside its own bounds).
#[test]
fn impossible_normaliser_statistics_in_a_model_file_are_refused() {
    // The bundled demo model carries standard-scaler statistics and clip bounds.
    let file = ModelFile::open(
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("weights/demo.safetensors"),
    )
    .unwrap();
    let with = |name: &str, f: &dyn Fn(&mut Vec<f32>)| {
        let mut file = ModelFile {
            path: file.path.clone(),
            meta: file.meta.clone(),
            tensors: file.tensors.clone(),
        };
        let t = file
            .tensors
            .get_mut(name)
            .unwrap_or_else(|| panic!("{name}"));
        f(&mut t.data);
        let c = scoreflow::model::beso_gpt::BesoGptConfig::checked(&file).unwrap();
        err_text(scoreflow::policy::Normalizer::from_file(
            &file,
            c.obs_dim,
            c.action_dim,
        ))
    };
    assert!(
        file.tensors.contains_key("normalizer.obs_std"),
        "the demo model has a normaliser"
    );
    let e = with("normalizer.obs_std", &|v| v[0] = -1.0);
    assert!(
        e.contains("`normalizer.obs_std`[0] is -1: a standard deviation cannot be negative"),
        "{e}"
    );
    let e = with("normalizer.obs_std", &|v| {
        v.iter_mut().for_each(|x| *x = 0.0)
    });
    assert!(e.contains("0 in every dimension"), "{e}");
    if file.tensors.contains_key("normalizer.clip_low") {
        let e = with("normalizer.clip_low", &|v| v[0] = 1e6);
        assert!(
            e.contains("`normalizer.clip_low`[0] (1000000) is not below"),
            "{e}"
        );
    }
    // The untouched file loads.
    let c = scoreflow::model::beso_gpt::BesoGptConfig::checked(&file).unwrap();
    scoreflow::policy::Normalizer::from_file(&file, c.obs_dim, c.action_dim).unwrap();
}

/// On a CPU adapter the device memory is the host's: a call past what is
/// available is TooLarge up front.
#[test]
fn calls_past_the_hosts_memory_are_too_large() {
    let g = gpu();
    match g.memory_budget() {
        Some(budget) => {
            assert!(budget > 0);
            match g.check_fits("a call of batch 7", budget + 1) {
                Err(Error::TooLarge(why)) => assert_has(&why, &["a call of batch 7", "GiB"]),
                other => panic!("{:?}", other.err()),
            }
            g.check_fits("a call", budget / 2).unwrap();
        }
        // A GPU reports no budget; its allocations fail with an error instead.
        None => assert!(!g.is_cpu),
    }
}

/// CleanDiffuser: init_noise without the step_noise the solver needs names
/// the missing input, as the reverse case does.
#[test]
fn init_noise_without_step_noise_names_the_missing_input() {
    let idql = cd_fixture("idql_small");
    let n = 3;
    let per = idql.cfg.backbone.per();
    let cond = vec![0.1f32; n * idql.cfg.backbone.cond_dim()];
    let x = vec![0.0f32; n * per];
    let r = scoreflow::cd::CdRequest {
        condition: &cond,
        n,
        solver: Some(scoreflow::cd::sde::Solver::Ddpm),
        steps: Some(4),
        init_noise: Some(&x),
        ..Default::default()
    };
    let why = bad_input(idql.sample(&r), "step_noise");
    assert_has(
        &why,
        &["missing", "draws 3 more", "give step_noise with init_noise"],
    );
}

/// A normaliser dimension with std 0 (a constant feature, which convert
/// accepts) turns any departure from its mean into ~1e12 model-space units:
/// the Policy names the caller's value and the std, not a model-space index.
#[test]
fn a_policy_names_observations_its_normaliser_blows_up() {
    let mut file = ModelFile::open(
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("weights/demo.safetensors"),
    )
    .unwrap();
    file.tensors.get_mut("normalizer.obs_std").unwrap().data[1] = 0.0;
    let model = std::sync::Arc::new(scoreflow::Model::from_file(gpu(), &file).unwrap());
    let c = model.dims();
    let mean = file.tensors["normalizer.obs_mean"].data.clone();
    let mut p = scoreflow::Policy::new(model, 2, Default::default()).unwrap();
    // At the mean the constant feature scales to 0 and the policy acts.
    let at_mean: Vec<f32> = (0..2).flat_map(|_| mean.clone()).collect();
    let goal: Vec<f32> = (0..2 * c.goal_seq_len).flat_map(|_| mean.clone()).collect();
    p.act(&at_mean, &goal).unwrap();
    let mut off = at_mean.clone();
    off[c.obs_dim + 1] += 0.5;
    let why = bad_input(p.act(&off, &goal), "obs");
    assert_has(
        &why,
        &[
            &format!("flat index {}", c.obs_dim + 1),
            "normalizer.obs_std[1] = 0",
            "+-1e8",
        ],
    );
}

/// sigma_max past 1e6 would start x outside the inputs' model-space range:
/// the setting is named, whether the noise is drawn or given.
#[test]
fn sigma_max_is_bounded() {
    let m = scoreflow::Model::from_file(gpu(), &fixture_model("tiny")).unwrap();
    let s = scoreflow::Settings {
        sigma_max: Some(2e6),
        ..Default::default()
    };
    match m.resolve(&s) {
        Err(Error::BadOption { name, reason }) => {
            assert_eq!(name, "sigma_max");
            assert!(reason.contains("at most 1e6"), "{reason}");
        }
        other => panic!("{:?}", other.err()),
    }
    let s = scoreflow::Settings {
        sigma_max: Some(1e6),
        ..Default::default()
    };
    m.resolve(&s).unwrap();
}

/// The public helpers a caller may reach: a zero history or pass count, a
/// short x0 and a policy draw that sigma_max scales past the bound are
/// errors (or counted as 1) naming what the caller passed, not panics or
/// the policy's internal window; a cloned policy steps as the original.
#[test]
fn helpers_and_policy_draws_fail_by_the_callers_names() {
    let m = scoreflow::Model::from_file(gpu(), &fixture_model("tiny")).unwrap();
    assert!(m.chunk_rows(3, 0, 8) >= 1 && m.chunk_rows(0, 1, 8) >= 1);
    let a = m.dims().action_dim;
    let why = bad_input(m.normalizer.actions(&[0.0; 2], 1, 3), "x0");
    assert_has(&why, &["has 2 values", "t=3"]);
    bad_input(m.normalizer.actions(&[], 1, 0), "x0");
    assert_eq!(
        m.normalizer.actions(&vec![0.5; 3 * a], 1, 3).unwrap().len(),
        a
    );
    assert!(format!("{m:?}").contains("architecture"));

    let model = std::sync::Arc::new(m);
    let c = model.dims();
    let mut p = scoreflow::Policy::new(model, 2, Default::default()).unwrap();
    let obs = vec![0.1; 2 * c.obs_dim];
    let goal = vec![0.2; 2 * c.goal_seq_len * c.obs_dim];
    let mut x_new = vec![0.3; 2 * a];
    p.act_with_noise(&obs, &goal, &x_new).unwrap();
    let mut twin = p.clone();
    assert_eq!(
        p.act_with_noise(&obs, &goal, &x_new).unwrap(),
        twin.act_with_noise(&obs, &goal, &x_new).unwrap()
    );
    x_new[a + 1] = 1e30;
    let why = bad_input(p.act_with_noise(&obs, &goal, &x_new), "x_new");
    assert_has(
        &why,
        &[&format!("flat index {}", a + 1), "(1e30)", "sigma_max"],
    );
    assert!(format!("{p:?}").contains("n_envs: 2"));
    // A sigma_max past its own bound is the setting's error, not the draw's.
    p.settings.sigma_max = Some(1e9);
    match p.act(&obs, &goal) {
        Err(Error::BadOption { name, .. }) => assert_eq!(name, "sigma_max"),
        other => panic!("expected sigma_max refused, got {:?}", other.err()),
    }
}
