//! The bundled demo policy: its first actions against the PyTorch policy on
//! fixed noise (upstream predict semantics over a growing, then sliding
//! window), and its behaviour in the task.

mod common;
use common::*;
use scoreflow::policy::Policy;
use scoreflow::{Model, Settings};
use std::path::Path;
use std::sync::Arc;

fn demo_model() -> Arc<Model> {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("weights/demo.safetensors");
    Arc::new(Model::open(gpu(), path).unwrap())
}

fn ddim3() -> Settings {
    Settings {
        sampler: Some("ddim".into()),
        schedule: Some("exponential".into()),
        steps: Some(3),
        guidance: Some(1.0),
        ..Default::default()
    }
}

#[test]
fn policy_matches_pytorch_predict_on_fixed_noise() {
    let g = read(
        &Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/demo/policy_steps.safetensors"),
    );
    let (e_n, k_n) = (g["action"].shape[0], g["action"].shape[1]);
    let (s, a) = (4, 2);
    let model = demo_model();
    let mut worst = 0f32;
    for e in 0..e_n {
        let mut policy = Policy::new(model.clone(), 1, ddim3()).unwrap();
        let goal = &g["goal"].data[e * s..(e + 1) * s];
        for k in 0..k_n {
            let at = (e * k_n + k) * s;
            let obs = &g["obs"].data[at..at + s];
            let x_new = &g["x_new"].data[(e * k_n + k) * a..(e * k_n + k + 1) * a];
            let got = policy.act_with_noise(obs, goal, x_new).unwrap();
            let want = &g["action"].data[(e * k_n + k) * a..(e * k_n + k + 1) * a];
            let err = max_abs_diff(&got, want);
            worst = worst.max(err);
            assert!(err < 1e-4, "episode {e} step {k}: {got:?} vs {want:?}");
        }
    }
    println!("max |action - pytorch| over {e_n} episodes x {k_n} steps: {worst:.3e}");
}

#[test]
fn demo_policy_reaches_goals_both_ways() {
    let report =
        scoreflow::demo::run(demo_model(), 100, Settings { seed: 0, ..ddim3() }, false).unwrap();
    let (left, right) = (report.left as f64 / 100.0, report.right as f64 / 100.0);
    println!(
        "success {:.2}, left {left:.2}, right {right:.2}",
        report.success_rate()
    );
    assert!(
        report.success_rate() >= 0.9,
        "success rate {}",
        report.success_rate()
    );
    assert!(
        left >= 0.2 && right >= 0.2,
        "modes left {left}, right {right}"
    );
}
