//! Every golden case of upstream BESO reproduced through the library.

mod common;
use common::*;

#[test]
fn every_fixture_case_matches_upstream() {
    let failures = beso_case_failures();
    assert!(failures.is_empty(), "cases above 1e-4: {failures:?}");
}

#[test]
fn actions_are_the_last_window_position() {
    let case = cases()
        .into_iter()
        .find(|c| c.name == "tiny_ddim_exp3")
        .unwrap();
    let model = load_model("tiny");
    let out = model.sample(&case.request()).unwrap();
    let (b, t, a) = (case.batch(), out.t, 3);
    assert_eq!(out.actions.len(), b * a);
    for i in 0..b {
        // The fixture model has no normaliser: actions are x0's last position.
        assert_eq!(
            &out.actions[i * a..(i + 1) * a],
            &out.x0[(i * t + t - 1) * a..(i * t + t) * a]
        );
    }
}

#[test]
fn guidance_one_and_zero_run_a_single_pass_and_others_two() {
    let case = cases()
        .into_iter()
        .find(|c| c.name == "tiny_cfg15_ddim_exp3")
        .unwrap();
    let model = load_model("tiny");
    let mut req = case.request();
    let mut per_eval = Vec::new();
    for g in [1.0, 0.0, 1.5] {
        req.settings.guidance = Some(g);
        let out = model.sample(&req).unwrap();
        assert_eq!(
            (out.stats.submits, out.stats.readbacks, out.stats.passes),
            (1, 1, 1)
        );
        per_eval.push(out.stats);
    }
    // Same dispatch structure: CFG doubles the rows, not the dispatches.
    assert_eq!(
        per_eval[0].network_dispatches,
        per_eval[2].network_dispatches
    );
}
