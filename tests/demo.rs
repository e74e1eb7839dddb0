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

#[test]
fn a_failed_step_leaves_the_policy_unchanged() {
    let model = demo_model();
    let (s, a) = (4, 2);
    let goal = vec![0.3; s];
    let obs = |k: usize| vec![0.1 * k as f32; s];
    let x_new = |k: usize| vec![0.05 * k as f32 - 0.1; a];
    // Reference: three steps in a row.
    let mut reference = Policy::new(model.clone(), 1, ddim3()).unwrap();
    let want: Vec<Vec<f32>> = (0..3)
        .map(|k| reference.act_with_noise(&obs(k), &goal, &x_new(k)).unwrap())
        .collect();
    // The same steps with a failing call (bad settings) between the first two.
    let mut policy = Policy::new(model.clone(), 1, ddim3()).unwrap();
    assert_eq!(
        policy.act_with_noise(&obs(0), &goal, &x_new(0)).unwrap(),
        want[0]
    );
    policy.settings.steps = Some(0);
    assert!(policy.act_with_noise(&obs(1), &goal, &x_new(1)).is_err());
    policy.settings = ddim3();
    for (k, w) in want.iter().enumerate().skip(1) {
        assert_eq!(
            &policy.act_with_noise(&obs(k), &goal, &x_new(k)).unwrap(),
            w
        );
    }
    // `act` draws its own noise: a failed call does not consume it either.
    let mut p1 = Policy::new(model.clone(), 1, ddim3()).unwrap();
    let mut p2 = Policy::new(model.clone(), 1, ddim3()).unwrap();
    let first = p1.act(&obs(0), &goal).unwrap();
    assert!(p1.act(&obs(1), &[f32::NAN; 4]).is_err());
    assert_eq!(p2.act(&obs(0), &goal).unwrap(), first);
    assert_eq!(
        p1.act(&obs(1), &goal).unwrap(),
        p2.act(&obs(1), &goal).unwrap()
    );
    // A seed changed on a policy takes effect for every draw: its next
    // action is a fresh policy's of that seed (with ddim, whose only noise
    // is the new action's start), and differs from the old seed's.
    let seeded = |seed| Settings { seed, ..ddim3() };
    let mut edited = Policy::new(model.clone(), 1, seeded(1)).unwrap();
    edited.settings.seed = 2;
    let mut fresh = Policy::new(model.clone(), 1, seeded(2)).unwrap();
    let mut old = Policy::new(model.clone(), 1, seeded(1)).unwrap();
    let got = edited.act(&obs(0), &goal).unwrap();
    assert_eq!(got, fresh.act(&obs(0), &goal).unwrap());
    assert_ne!(got, old.act(&obs(0), &goal).unwrap());
    // Bad settings and indices are errors, not panics.
    let bad = Settings {
        steps: Some(0),
        ..ddim3()
    };
    assert!(Policy::new(model.clone(), 1, bad).is_err());
    assert!(p1.reset(1).is_err());
    p1.reset(0).unwrap();
}

#[test]
fn stochastic_samplers_draw_fresh_step_noise_every_tick() {
    let model = demo_model();
    let ancestral = Settings {
        sampler: Some("euler_ancestral".into()),
        steps: Some(3),
        seed: 5,
        ..ddim3()
    };
    let (s, a) = (4, 2);
    let (obs, goal, x_new) = (vec![0.2; s], vec![0.3; s], vec![0.1; a]);
    // The same window and x_new twice (reset between): the step noise of
    // the second tick is not the first's.
    let mut p = Policy::new(model.clone(), 1, ancestral.clone()).unwrap();
    let first = p.act_with_noise(&obs, &goal, &x_new).unwrap();
    p.reset(0).unwrap();
    let second = p.act_with_noise(&obs, &goal, &x_new).unwrap();
    assert_ne!(first, second);
    // ...and a policy with the same seed replays both.
    let mut q = Policy::new(model.clone(), 1, ancestral).unwrap();
    assert_eq!(q.act_with_noise(&obs, &goal, &x_new).unwrap(), first);
    q.reset(0).unwrap();
    assert_eq!(q.act_with_noise(&obs, &goal, &x_new).unwrap(), second);
    // A finite observation the normaliser overflows is named as given.
    let mut r = Policy::new(model.clone(), 1, ddim3()).unwrap();
    let mut huge = obs.clone();
    huge[3] = -3.4e38;
    let why = err_text(r.act_with_noise(&huge, &goal, &x_new));
    assert!(
        why.contains("index 3") && why.contains("once the normaliser scales it"),
        "{why}"
    );
}

#[test]
fn staggered_resets_share_one_call_and_match_single_environment_policies() {
    // Its own device, so the buffer counters see only this test's work.
    let gpu = scoreflow::Gpu::new().unwrap();
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("weights/demo.safetensors");
    let model = Arc::new(Model::open(gpu.clone(), path).unwrap());
    let (s, a, n) = (4, 2, 3);
    let window = model.dims().obs_seq_len;
    assert!(window >= 2, "the test needs a window of several steps");
    let mut all = Policy::new(model.clone(), n, ddim3()).unwrap();
    let mut alone: Vec<Policy> = (0..n)
        .map(|_| Policy::new(model.clone(), 1, ddim3()).unwrap())
        .collect();
    let goal: Vec<f32> = (0..n * s).map(|i| 0.1 * (i % 5) as f32 - 0.2).collect();
    let ticks = 3 * window + 2;
    let mut created_after_warmup = None;
    let mut worst = 0f32;
    for tick in 0..ticks {
        // Environment e resets every window + e ticks: their history
        // lengths drift apart and mix at every tick.
        for (e, single) in alone.iter_mut().enumerate() {
            if tick > 0 && tick % (window + e) == 0 {
                all.reset(e).unwrap();
                single.reset(0).unwrap();
            }
        }
        let obs: Vec<f32> = (0..n * s)
            .map(|i| ((tick * 7 + i) % 11) as f32 * 0.05 - 0.25)
            .collect();
        let x_new: Vec<f32> = (0..n * a)
            .map(|i| ((tick * 3 + i) % 7) as f32 * 0.3 - 0.9)
            .collect();
        let got = all.act_with_noise(&obs, &goal, &x_new).unwrap();
        for e in 0..n {
            let want = alone[e]
                .act_with_noise(
                    &obs[e * s..(e + 1) * s],
                    &goal[e * s..(e + 1) * s],
                    &x_new[e * a..(e + 1) * a],
                )
                .unwrap();
            let err = max_abs_diff(&got[e * a..(e + 1) * a], &want);
            worst = worst.max(err);
            // Bitwise: the GEMMs' rows do not depend on M, and every call
            // here has few enough tokens for one attention kernel.
            assert_eq!(err, 0.0, "tick {tick} env {e}: {got:?} vs {want:?}");
        }
        if tick == window {
            created_after_warmup = Some(gpu.created.snapshot());
        }
    }
    // Once one environment has a full window, every tick is the same call
    // shape: staggered resets build nothing new. (The single-environment
    // policies share the device, but by then their shapes exist too.)
    assert_eq!(
        gpu.created.snapshot(),
        created_after_warmup.unwrap(),
        "a tick after the warm-up created buffers or bind groups"
    );
}
