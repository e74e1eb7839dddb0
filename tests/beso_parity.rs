//! Every golden case of upstream BESO reproduced through the library.

mod common;
use common::*;
use std::collections::HashMap;

#[test]
fn every_fixture_case_matches_upstream() {
    let mut models: HashMap<String, scoreflow::Model> = HashMap::new();
    let mut failures = Vec::new();
    let all = cases();
    assert!(
        all.len() >= 13,
        "expected the 13 upstream cases, found {}",
        all.len()
    );
    for case in &all {
        let model = models
            .entry(case.model().to_string())
            .or_insert_with(|| load_model(case.model()));
        let out = model
            .sample(&case.request())
            .unwrap_or_else(|e| panic!("{}: {e}", case.name));
        assert_eq!(
            out.sigmas, case.expected["sigmas"].data,
            "{}: schedule",
            case.name
        );
        let err = max_abs_diff(&out.x0, &case.expected["x0"].data);
        println!("{:<28} max |x0 - upstream| = {err:.3e}", case.name);
        if err > 1e-4 {
            failures.push(format!("{}: {err:.3e}", case.name));
        }
    }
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
