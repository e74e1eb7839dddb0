//! CleanDiffuser policies beyond the fixtures: the converter's typed errors
//! (missing / misshapen tensors, bad model.json), request validation, the
//! CLI conversion, the GPU noise path and classifier-free guidance.

mod common;
use common::*;
use scoreflow::cd::{CdRequest, CleanDiffuser, WarmStart};
use scoreflow::convert::cd::CdOverrides;
use scoreflow::convert::convert_cleandiffuser;
use scoreflow::weights::{ModelFile, Tensor};
use scoreflow::Error;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

fn idql_dir() -> PathBuf {
    fixtures().join("cleandiffuser").join("idql_small")
}

fn load(dir: &Path) -> CleanDiffuser {
    let (meta, tensors) = convert_cleandiffuser(dir, &CdOverrides::default()).unwrap();
    let bytes = scoreflow::weights::model_bytes(&meta, &tensors).unwrap();
    CleanDiffuser::from_file(gpu(), &ModelFile::from_bytes(dir.into(), &bytes).unwrap()).unwrap()
}

/// A copy of the idql_small folder with `model.json` edited and the state
/// dict rewritten by `tensors`.
fn variant(
    name: &str,
    json: impl FnOnce(&mut serde_json::Value),
    tensors: impl FnOnce(&mut BTreeMap<String, Tensor>),
) -> PathBuf {
    let dir = scratch(name);
    let src = idql_dir();
    let mut mj: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(src.join("model.json")).unwrap()).unwrap();
    json(&mut mj);
    std::fs::write(dir.join("model.json"), mj.to_string()).unwrap();
    let mut t: BTreeMap<String, Tensor> = read(&src.join("state_dict.safetensors"))
        .into_iter()
        .collect();
    tensors(&mut t);
    let bytes = scoreflow::weights::safetensors_bytes(&t, None).unwrap();
    std::fs::write(dir.join("state_dict.safetensors"), bytes).unwrap();
    dir
}

fn tensor_problems(r: scoreflow::Result<impl Sized>) -> Vec<String> {
    match r {
        Err(Error::Tensors { problems, .. }) => problems,
        Err(e) => panic!("expected Error::Tensors, got {e}"),
        Ok(_) => panic!("expected Error::Tensors, got a model"),
    }
}

#[test]
fn converter_names_missing_and_misshapen_tensors() {
    let dir = variant(
        "cd-missing",
        |_| {},
        |t| {
            t.remove("diffusion.ln_resnet.1.net.4.weight");
            t.insert(
                "diffusion.affine_out.bias".into(),
                Tensor {
                    shape: vec![3],
                    data: vec![0.0; 3],
                },
            );
        },
    );
    let p = tensor_problems(convert_cleandiffuser(&dir, &CdOverrides::default()));
    assert_eq!(p.len(), 2, "{p:?}");
    assert!(p
        .iter()
        .any(|s| s.contains("missing tensor `diffusion.ln_resnet.1.net.4.weight`")));
    assert!(p
        .iter()
        .any(|s| s.contains("`diffusion.affine_out.bias` has shape [3], expected [2]")));

    // A config with fewer blocks than the weights: the extra block is unexpected.
    let dir = variant(
        "cd-blocks",
        |j| j["net"]["kwargs"]["n_blocks"] = 1.into(),
        |_| {},
    );
    let p = tensor_problems(convert_cleandiffuser(&dir, &CdOverrides::default()));
    assert!(
        p.iter()
            .all(|s| s.contains("unexpected tensor `diffusion.ln_resnet.1.")),
        "{p:?}"
    );
    assert_eq!(p.len(), 6);
}

#[test]
fn converter_rejects_bad_configs() {
    type Edit = Box<dyn FnOnce(&mut serde_json::Value)>;
    let cases: Vec<(&str, Edit, &str)> = vec![
        (
            "cd-class",
            Box::new(|j| j["net"]["class"] = "SfBCUNet".into()),
            "SfBCUNet",
        ),
        (
            "cd-temb",
            Box::new(|j| j["net"]["kwargs"]["timestep_emb_type"] = "fourier".into()),
            "positional",
        ),
        (
            "cd-cond",
            Box::new(|j| j["cond"]["class"] = "MLPCondition".into()),
            "IdentityCondition",
        ),
        (
            "cd-diff",
            Box::new(|j| {
                // EDM's own kwargs: the SDE's predict_noise etc. are not its arguments.
                j["diffusion"]["class"] = "EDM".into();
                j["diffusion"]["kwargs"] = serde_json::json!({"ema_rate": 0.995});
                j["bounds"] = serde_json::Value::Null;
            }),
            "DVInvMlp embed integer steps",
        ),
        (
            "cd-edm-bounds",
            Box::new(|j| {
                // A clip the EDM sampler would never apply.
                j["diffusion"]["class"] = "EDM".into();
                j["diffusion"]["kwargs"] = serde_json::json!({"ema_rate": 0.995});
                j["bounds"] = serde_json::json!({"value": 1.0});
            }),
            "`bounds` on a legacy EDM model",
        ),
        (
            "cd-sched",
            Box::new(|j| j["diffusion"]["kwargs"]["noise_schedule"] = "quad".into()),
            "quad",
        ),
        (
            "cd-emb",
            Box::new(|j| j["net"]["kwargs"]["emb_dim"] = 15.into()),
            "emb_dim 15",
        ),
        (
            "cd-obs",
            Box::new(|j| j["net"]["kwargs"]["obs_dim"] = "four".into()),
            "obs_dim",
        ),
    ];
    for (name, edit, needle) in cases {
        let dir = variant(name, edit, |_| {});
        match convert_cleandiffuser(&dir, &CdOverrides::default()) {
            Err(e @ (Error::Checkpoint { .. } | Error::UnknownSchedule { .. })) => {
                assert!(e.to_string().contains(needle), "{name}: {e}")
            }
            Err(e) => panic!("{name}: unexpected error kind {e}"),
            Ok(_) => panic!("{name}: converted"),
        }
    }
    let empty = scratch("cd-empty");
    assert!(matches!(
        convert_cleandiffuser(&empty, &CdOverrides::default()),
        Err(Error::Io { .. })
    ));
}

#[test]
fn requests_are_validated() {
    let m = load(&idql_dir());
    let cond = vec![0.1f32; 4 * 4];
    let ok = CdRequest {
        condition: &cond,
        n: 4,
        ..Default::default()
    };
    assert!(m.sample(&ok).is_ok());
    let bad = |r: CdRequest, name: &str| match m.sample(&r) {
        Err(Error::BadInput { name: n, .. }) | Err(Error::BadOption { name: n, .. }) => {
            assert_eq!(n, name)
        }
        Err(e) => panic!("{name}: {e}"),
        Ok(_) => panic!("{name}: accepted"),
    };
    bad(CdRequest { n: 5, ..ok.clone() }, "condition");
    bad(CdRequest { n: 0, ..ok.clone() }, "n");
    bad(
        CdRequest {
            steps: Some(0),
            ..ok.clone()
        },
        "steps",
    );
    bad(
        CdRequest {
            w_cfg: Some(f32::NAN),
            ..ok.clone()
        },
        "w_cfg",
    );
    for t in [f32::INFINITY, 1e30, -0.5] {
        bad(
            CdRequest {
                temperature: Some(t),
                ..ok.clone()
            },
            "temperature",
        );
    }
    let noise = vec![0.0f32; 8];
    bad(
        CdRequest {
            init_noise: Some(&noise[..6]),
            ..ok.clone()
        },
        "init_noise",
    );
    // ddpm 5 steps on T = 5 draws 4 more tensors after init_noise.
    bad(
        CdRequest {
            init_noise: Some(&noise),
            step_noise: Some(&noise),
            ..ok.clone()
        },
        "step_noise",
    );
    let r = vec![0.0f32; 8];
    bad(
        CdRequest {
            warm_start: Some(WarmStart {
                reference: &r,
                level: 0.1,
            }),
            ..ok.clone()
        },
        "warm_start_forward_level",
    );
    assert!(matches!(
        "dpm_solver_3".parse::<scoreflow::cd::sde::Solver>(),
        Err(Error::UnknownSampler { .. })
    ));
}

#[test]
fn generated_noise_is_seeded_per_row_and_bounded() {
    let m = load(&idql_dir());
    let cond: Vec<f32> = (0..32 * 4)
        .map(|i| ((i * 7) % 11) as f32 / 11.0 - 0.5)
        .collect();
    let run = |n: usize, seed: u64, solver: &str| {
        m.sample(&CdRequest {
            condition: &cond[..n * 4],
            n,
            solver: Some(solver.parse().unwrap()),
            seed,
            ..Default::default()
        })
        .unwrap()
        .x0
    };
    for solver in ["ddpm", "sde_dpmsolver++_2M"] {
        let a = run(32, 7, solver);
        assert_eq!(a, run(32, 7, solver), "{solver}: not deterministic");
        assert_ne!(a, run(32, 8, solver), "{solver}: seed ignored");
        // A row's draws depend on (seed, row, draw) only, not on the batch.
        assert_eq!(&a[..16 * 2], &run(16, 7, solver)[..], "{solver}");
        assert!(
            a.iter().all(|v| v.abs() <= 1.0),
            "{solver}: outside x_min/x_max"
        );
        // Not a constant: rows differ.
        assert!(a.chunks(2).any(|r| r != &a[..2]));
    }
}

#[test]
fn guidance_zero_is_the_unconditional_pass() {
    let m = load(&idql_dir());
    let cond: Vec<f32> = (0..8 * 4).map(|i| (i % 5) as f32 * 0.3 - 0.6).collect();
    let zeros = vec![0.0f32; cond.len()];
    let run = |c: &[f32], w: f32| {
        m.sample(&CdRequest {
            condition: c,
            n: 8,
            solver: Some("ddim".parse().unwrap()),
            w_cfg: Some(w),
            seed: 3,
            ..Default::default()
        })
        .unwrap()
    };
    let uncond = run(&cond, 0.0);
    assert_eq!(uncond.x0, run(&zeros, 1.0).x0);
    let cond1 = run(&cond, 1.0);
    assert_ne!(uncond.x0, cond1.x0);
    // w = 2 runs both halves as one doubled batch.
    let w2 = run(&cond, 2.0);
    assert_eq!(w2.stats.submits, 1);
    assert!(w2.x0.iter().all(|v| v.is_finite()));
    assert_ne!(w2.x0, cond1.x0);
    // A w of 1 + tiny moves the result only a little from the conditional pass.
    let near = run(&cond, 1.0 + 1e-4);
    assert!(max_abs_diff(&near.x0, &cond1.x0) < 1e-2);
}

#[test]
fn cli_converts_a_cleandiffuser_folder() {
    let dir = scratch("cd-cli");
    let out = dir.join("idql.safetensors");
    let status = scoreflow()
        .args(["convert", "cleandiffuser"])
        .arg(idql_dir())
        .arg("-o")
        .arg(&out)
        .status()
        .unwrap();
    assert!(status.success());
    // `scoreflow sample` on a fixture case (its defaults: ddpm 5, temperature 0.5, w 1).
    let case = fixtures().join("cleandiffuser/cases/idql_small_ddpm5");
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
    let status = scoreflow()
        .arg("sample")
        .arg(&out)
        .arg("--input")
        .arg(&inp)
        .arg("--output")
        .arg(&res)
        .status()
        .unwrap();
    assert!(status.success());
    let got = read(&res);
    let want = read_floats(&case.join("expected.safetensors"));
    assert_eq!(got["x0"].shape, [32, 2]);
    assert!(max_abs_diff(&got["x0"].data, &want["x0"].data) < 1e-5);

    let m = CleanDiffuser::open(gpu(), &out).unwrap();
    assert_eq!(m.meta.architecture, "cd_idql_mlp");
    assert_eq!(m.meta.diffusion.sampler, "ddpm");
    assert_eq!(m.cfg.temperature, 0.5);
    // The engine's loader points at the right type instead of guessing.
    let file = ModelFile::open(&out).unwrap();
    assert!(matches!(
        scoreflow::model::load(&gpu(), &file),
        Err(Error::BadMetadata { .. })
    ));
}

#[test]
fn critic_loading_names_every_missing_tensor() {
    use scoreflow::cd::critic::{Critic, CriticKind};
    // IDQL's critic file read as a DQL critic: every DQLCritic tensor is missing.
    let path = idql_dir().join("critic.safetensors");
    let p = tensor_problems(Critic::open(&path, CriticKind::Dql, 4, 2));
    assert_eq!(p.len(), 2 * 14, "{p:?}");
    assert!(p[0].starts_with("missing tensor `critic_target.q1_model.0.bias`"));
    // Wrong obs_dim: the first layers are misshapen.
    let p = tensor_problems(Critic::open(&path, CriticKind::Iql, 5, 2));
    assert_eq!(p.len(), 3, "{p:?}");
    assert!(p.iter().all(|s| s.contains(".0.weight` has shape")));
    let c = Critic::open(&path, CriticKind::Iql, 4, 2).unwrap();
    assert!(matches!(
        c.select(&[0.0; 8], &[0.0; 6], 2, 1.0, &[0.5, 0.5]),
        Err(Error::BadInput { .. })
    ));
    // Each wrong argument is named: NaN obs, a draw outside [0, 1), a NaN
    // temperature (each once picked the last candidate with NaN weights).
    let named = |r: scoreflow::Result<_>, want: &str| match r {
        Err(Error::BadInput { name, .. } | Error::BadOption { name, .. }) => {
            assert_eq!(name, want)
        }
        other => panic!("expected an error naming {want}, got {other:?}"),
    };
    let (obs, acts) = ([f32::NAN, 0.2, 0.3, 0.4], [0.1f32; 8]);
    named(c.select(&obs, &acts, 4, 1.0, &[0.3]), "obs");
    let obs = [0.1, 0.2, 0.3, 0.4];
    named(c.select(&obs, &acts, 4, 1.0, &[1.5]), "uniform");
    named(c.select(&obs, &acts, 4, 1.0, &[f32::NAN]), "uniform");
    named(c.select(&obs, &acts, 4, f32::NAN, &[0.3]), "temperature");
    named(c.select(&obs, &acts[..6], 4, 1.0, &[0.3]), "actions");
    named(c.select(&obs[..3], &acts, 4, 1.0, &[0.3]), "obs");
    let ok = c.select(&obs, &acts, 4, 1.0, &[0.3]).unwrap();
    assert!(ok.weights.iter().all(|w| w.is_finite()), "{:?}", ok.weights);
}

#[test]
fn cli_benches_a_cleandiffuser_model() {
    let model = scratch("cd-bench").join("idql.safetensors");
    convert_cli("cleandiffuser", &idql_dir(), &model);
    let rows = bench_rows(
        &model,
        &[
            "--batch",
            "1,8",
            "--guidance",
            "1",
            "--min-iters",
            "1",
            "--seconds",
            "0",
        ],
    );
    assert_eq!(rows.len(), 2);
    for r in &rows {
        assert_eq!(r["submits_per_call"], 1);
        assert_eq!(r["readbacks_per_call"], 1);
        assert_eq!(r["passes_per_call"], 1);
        assert!(r["median_s"].as_f64().unwrap() > 0.0);
        assert!(r["steps"].as_u64().unwrap() > 0);
    }
    // --sampler and --steps reach the CleanDiffuser solver.
    let rows = bench_rows(
        &model,
        &[
            "--batch",
            "2",
            "--sampler",
            "ddim",
            "--steps",
            "3",
            "--min-iters",
            "1",
            "--seconds",
            "0",
        ],
    );
    assert_eq!(
        (&rows[0]["sampler"], &rows[0]["steps"]),
        (&"ddim".into(), &3.into())
    );
    let e = run_err(scoreflow().arg("bench").arg(&model).args([
        "--sampler",
        "euler_ancestral",
        "--min-iters",
        "1",
        "--seconds",
        "0",
    ]));
    assert!(e.contains("euler_ancestral"), "{e}");
}

#[test]
fn multistep_solvers_survive_repeated_step_levels() {
    // No bounds, so a NaN could not hide behind the final clamp.
    let dir = variant(
        "cd-no-bounds",
        |j| {
            j.as_object_mut().unwrap().remove("bounds");
        },
        |_| {},
    );
    let m = load(&dir);
    let cond: Vec<f32> = (0..3 * 4).map(|i| (i % 7) as f32 * 0.2 - 0.6).collect();
    // T = 5 levels: 8 uniform steps must repeat some, and so can rounded
    // quad and cosine schedules; DPM-Solver++(2M)'s r = h_prev / h is then
    // 0 or inf.
    for (steps, schedule) in [(8, "uniform"), (7, "quad"), (6, "cat_cos")] {
        for solver in ["ode_dpmsolver++_2M", "sde_dpmsolver++_2M"] {
            let out = m
                .sample(&CdRequest {
                    condition: &cond,
                    n: 3,
                    solver: Some(solver.parse().unwrap()),
                    steps: Some(steps),
                    step_schedule: Some(scoreflow::cd::sde::StepSchedule::parse(schedule).unwrap()),
                    seed: 5,
                    ..Default::default()
                })
                .unwrap();
            let levels = &out.schedule;
            if schedule == "uniform" {
                assert!(
                    levels.windows(2).any(|w| w[0] == w[1]),
                    "{levels:?}: no repeated level"
                );
            }
            assert!(
                out.x0.iter().all(|v| v.is_finite()),
                "{solver} {steps} {schedule} {levels:?}: {:?}",
                out.x0
            );
        }
    }
}

#[test]
fn a_cleandiffuser_file_given_to_model_points_to_cleandiffuser() {
    let (meta, tensors) = convert_cleandiffuser(&idql_dir(), &CdOverrides::default()).unwrap();
    let bytes = scoreflow::weights::model_bytes(&meta, &tensors).unwrap();
    let file = scoreflow::weights::ModelFile::from_bytes(idql_dir(), &bytes).unwrap();
    let e = match scoreflow::Model::from_file(gpu(), &file) {
        Ok(_) => panic!("a CleanDiffuser file loaded as a BESO model"),
        Err(e) => e.to_string(),
    };
    assert!(e.contains("scoreflow::cd::CleanDiffuser"), "{e}");
    assert!(!e.contains("unknown sampler"), "{e}");
}

#[test]
fn info_memory_reports_cleandiffuser_call_buffers() {
    let model = scratch("cd-info-memory").join("idql.safetensors");
    convert_cli("cleandiffuser", &idql_dir(), &model);
    let rows = memory_rows(&model);
    assert_eq!(rows.len(), 4, "{rows:?}");
    let call: Vec<u64> = rows
        .iter()
        .map(|r| r["call_bytes"].as_u64().unwrap())
        .collect();
    assert!(call.windows(2).all(|w| w[0] < w[1]), "{call:?}");
    for r in &rows {
        assert!(r["weights_bytes"].as_u64().unwrap() > 0);
        assert_eq!(
            r["total_bytes"].as_u64().unwrap(),
            r["weights_bytes"].as_u64().unwrap() + r["call_bytes"].as_u64().unwrap()
        );
    }
}
