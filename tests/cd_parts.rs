//! CleanDiffuser calls past the binding limit run in parts: the same
//! samples as one call, GPU noise included (it is keyed by the row), with
//! injected noise, inverse dynamics and warm start sliced per part.

mod common;
use common::*;
use scoreflow::cd::{CdRequest, CleanDiffuser, WarmStart};
use scoreflow::weights::{model_bytes, ModelFile};

fn file(name: &str) -> ModelFile {
    let dir = fixtures().join("cleandiffuser").join(name);
    let (meta, tensors) =
        scoreflow::convert::cd::convert_cleandiffuser(&dir, &Default::default()).unwrap();
    let bytes = model_bytes(&meta, &tensors).unwrap();
    ModelFile::from_bytes("test.safetensors".into(), &bytes).unwrap()
}

/// The model on the shared device and on one whose bindings hold about a
/// fifth of an `n`-sample guided call's buffers.
fn whole_and_cramped(name: &str, n: usize) -> (CleanDiffuser, CleanDiffuser, u64) {
    let f = file(name);
    let whole = CleanDiffuser::from_file(gpu(), &f).unwrap();
    let probe = scoreflow::Gpu::with_options(adapter().as_deref(), None).unwrap();
    let cd = CleanDiffuser::from_file(probe, &f).unwrap();
    let report = cd.memory_report(n).unwrap();
    let call = report["call_bytes"].as_u64().unwrap();
    // A limit well below the call's buffers, above the weights' largest.
    let limit = (call / 5).max(1 << 16);
    let small = scoreflow::Gpu::with_options(adapter().as_deref(), Some(limit)).unwrap();
    (whole, CleanDiffuser::from_file(small, &f).unwrap(), limit)
}

/// Bit for bit: each part runs the same kernels on the same rows.
fn close(a: &[f32], b: &[f32], what: &str) {
    assert_eq!(a.len(), b.len(), "{what}");
    let d = max_abs_diff(a, b);
    assert!(d == 0.0, "{what}: {d:.2e}");
}

#[test]
fn a_guided_planner_call_past_the_limit_runs_in_parts() {
    let n = 24;
    let (whole, parts, limit) = whole_and_cramped("dd_small", n);
    let per = whole.cfg.backbone.per();
    let cond: Vec<f32> = (0..n).map(|i| (i as f32 * 0.3).sin()).collect();
    let obs: Vec<f32> = (0..n * 5).map(|i| (i as f32 * 0.7).cos()).collect();
    let reference: Vec<f32> = (0..n * per).map(|i| (i as f32 * 0.11).sin()).collect();
    // Row 0 of each plan is the current state (the folder's fix_mask).
    let prior: Vec<f32> = (0..n * per).map(|i| (i as f32 * 0.05).cos()).collect();
    let base = CdRequest {
        condition: &cond,
        prior: Some(&prior),
        n,
        w_cfg: Some(1.5),
        steps: Some(4),
        seed: 11,
        obs: Some(&obs),
        ..Default::default()
    };
    for (what, r) in [
        ("gpu noise", base.clone()),
        (
            "warm start",
            CdRequest {
                warm_start: Some(WarmStart {
                    reference: &reference,
                    level: 0.5,
                }),
                ..base.clone()
            },
        ),
    ] {
        let a = whole.sample(&r).unwrap();
        let b = parts.sample(&r).unwrap();
        assert_eq!(a.stats.submits, 1);
        assert!(
            b.stats.submits > 1 && b.stats.chunks == b.stats.submits,
            "{what}: {} submits under a {limit}-byte limit",
            b.stats.submits
        );
        close(&a.x0, &b.x0, what);
        close(
            a.action.as_deref().unwrap(),
            b.action.as_deref().unwrap(),
            what,
        );
    }
}

#[test]
fn injected_noise_is_sliced_per_draw() {
    let n = 40;
    let (whole, parts, _) = whole_and_cramped("idql_small", n);
    let per = whole.cfg.backbone.per();
    let cond: Vec<f32> = (0..n * whole.cfg.backbone.cond_dim())
        .map(|i| (i as f32 * 0.13).sin())
        .collect();
    let base = CdRequest {
        condition: &cond,
        n,
        w_cfg: Some(2.0),
        steps: Some(5),
        solver: Some(scoreflow::cd::sde::Solver::Ddpm),
        ..Default::default()
    };
    // The initial draw, then the solver's later ones.
    let schedule = scoreflow::cd::sde::StepSchedule::Uniform;
    let (_, program) = whole
        .program(scoreflow::cd::sde::Solver::Ddpm, 5, schedule, 1.0, 0, None)
        .unwrap();
    let init: Vec<f32> = (0..n * per).map(|i| (i as f32 * 0.37).cos()).collect();
    let step: Vec<f32> = (0..(program.draws() - 1) * n * per)
        .map(|i| (i as f32 * 0.21).sin())
        .collect();
    assert!(!step.is_empty());
    let r = CdRequest {
        init_noise: Some(&init),
        step_noise: Some(&step),
        ..base.clone()
    };
    let (a, b) = (whole.sample(&r).unwrap(), parts.sample(&r).unwrap());
    assert!(b.stats.submits > 1, "{} submits", b.stats.submits);
    close(&a.x0, &b.x0, "injected noise");
    // GPU noise too, unguided.
    let r = CdRequest {
        w_cfg: Some(1.0),
        ..base.clone()
    };
    close(
        &whole.sample(&r).unwrap().x0,
        &parts.sample(&r).unwrap().x0,
        "gpu noise, w 1",
    );
    // The memory report counts the parts and the bytes a split call with
    // the file's defaults allocates (its part's plan and the last part's).
    let report = parts.memory_report(n).unwrap();
    let chunks = report["chunks"].as_u64().unwrap() as usize;
    assert!(chunks > 1, "{report}");
    parts.clear_plans();
    let before = parts.gpu().created.bytes();
    let call = parts
        .sample(&CdRequest {
            condition: &cond,
            n,
            w_cfg: Some(2.0),
            ..Default::default()
        })
        .unwrap();
    assert_eq!(call.stats.submits, chunks);
    // (The run adds its small readback buffers, which the report leaves out.)
    let (real, reported) = (
        parts.gpu().created.bytes() - before,
        report["call_bytes"].as_u64().unwrap(),
    );
    assert!(
        (reported..reported + 4096).contains(&real),
        "{real} bytes allocated: {report}"
    );
}

#[test]
fn a_device_too_small_for_one_sample_says_so() {
    // 5000 stochastic steps: one sample's noise slots and per-evaluation
    // time rows outgrow a 512 KiB binding that still holds the weights.
    let f = file("dd_small");
    let gpu = scoreflow::Gpu::with_options(adapter().as_deref(), Some(512 << 10)).unwrap();
    let m = CleanDiffuser::from_file(gpu, &f).unwrap();
    let (prior, cond) = (vec![0.0f32; 4 * 40], [0.1f32; 4]);
    let r = CdRequest {
        condition: &cond,
        prior: Some(&prior),
        n: 4,
        solver: Some(scoreflow::cd::sde::Solver::SdeDpmpp2M),
        steps: Some(5000),
        ..Default::default()
    };
    // The message is about one sample, not the call's four.
    match m.sample(&r) {
        Err(scoreflow::Error::TooLarge(why)) => {
            assert!(why.contains("not even one sample fits"), "{why}")
        }
        other => panic!("{:?}", other.map(|o| o.stats.submits)),
    }
    // A few steps fit.
    let few = CdRequest {
        steps: Some(5),
        ..r.clone()
    };
    assert!(m
        .sample(&few)
        .is_ok_and(|o| o.x0.iter().all(|v| v.is_finite())));
}

#[test]
fn split_submits_give_the_same_samples() {
    let n = 6;
    let f = file("dd_small");
    // Its own model: the submit control is per model.
    let cd = CleanDiffuser::from_file(gpu(), &f).unwrap();
    let cond: Vec<f32> = (0..n).map(|i| (i as f32 * 0.3).sin()).collect();
    let prior: Vec<f32> = (0..n * cd.cfg.backbone.per())
        .map(|i| (i as f32 * 0.05).cos())
        .collect();
    let r = CdRequest {
        condition: &cond,
        prior: Some(&prior),
        n,
        w_cfg: Some(1.5),
        steps: Some(4),
        seed: 3,
        ..Default::default()
    };
    let whole = cd.sample(&r).unwrap();
    assert_eq!(whole.stats.submits, 1);
    let total = whole.stats.dispatches;
    for per in [1, 5, total] {
        cd.submits().set_dispatches_per_submit(Some(per)).unwrap();
        let split = cd.sample(&r).unwrap();
        close(&whole.x0, &split.x0, &format!("{per} per submit"));
        assert_eq!(split.stats.submits, total.div_ceil(per));
    }
}

#[test]
fn a_cancel_between_parts_ends_the_call() {
    let n = 24;
    let (_, parts, _) = whole_and_cramped("dd_small", n);
    let per = parts.cfg.backbone.per();
    let cond: Vec<f32> = (0..n).map(|i| (i as f32 * 0.3).sin()).collect();
    let prior: Vec<f32> = (0..n * per).map(|i| (i as f32 * 0.05).cos()).collect();
    let r = CdRequest {
        condition: &cond,
        prior: Some(&prior),
        n,
        w_cfg: Some(1.5),
        steps: Some(40),
        seed: 2,
        ..Default::default()
    };
    let whole = parts.sample(&r).unwrap();
    assert!(whole.stats.submits > 1, "the call runs in parts");
    // A bound no part reaches: every part is one submit, so a cancel can
    // only act between parts.
    parts
        .submits()
        .set_dispatches_per_submit(Some(1 << 30))
        .unwrap();
    let done = cancel_during(parts.submits(), || parts.sample(&r));
    assert!(
        done < whole.stats.dispatches,
        "{done} of {}",
        whole.stats.dispatches
    );
    close(&parts.sample(&r).unwrap().x0, &whole.x0, "after the cancel");
}

#[test]
fn bench_counts_dispatches_per_evaluation_across_parts() {
    // A call split into parts runs the same network: its bench line's
    // dispatches per evaluation must equal the whole call's.
    let n = 40;
    let (whole, parts, _) = whole_and_cramped("idql_small", n);
    let run = scoreflow::bench::CdRun::default();
    let line = |cd: &CleanDiffuser| {
        scoreflow::bench::bench_cd(cd, "idql_small", n, 2.5, run, 1, 1, 1, 0.0).unwrap()
    };
    let (a, b) = (line(&whole), line(&parts));
    assert_eq!(a["chunks"], 1, "{a}");
    assert!(b["chunks"].as_u64().unwrap() > 1, "{b}");
    assert_eq!(
        a["dispatches_per_eval"], b["dispatches_per_eval"],
        "{a}\n{b}"
    );
    assert_eq!(a["evals_per_call"], b["evals_per_call"], "{a}\n{b}");
}

#[test]
fn a_file_with_an_unknown_default_solver_is_the_files_fault() {
    // Not an option the caller gave: the CLI must not blame --sampler.
    let dir = fixtures().join("cleandiffuser").join("idql_small");
    let (mut meta, tensors) =
        scoreflow::convert::cd::convert_cleandiffuser(&dir, &Default::default()).unwrap();
    meta.diffusion.sampler = "foo".into();
    let bytes = model_bytes(&meta, &tensors).unwrap();
    let f = ModelFile::from_bytes("bad.safetensors".into(), &bytes).unwrap();
    let e = CleanDiffuser::from_file(gpu(), &f).unwrap_err();
    assert!(
        matches!(e, scoreflow::Error::BadMetadata { .. })
            && e.to_string().contains("default sampler"),
        "{e}"
    );
}
