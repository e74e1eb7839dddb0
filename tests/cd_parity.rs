//! CleanDiffuser MLP policies against the golden data of the upstream
//! PyTorch code (../shared/fixtures/cleandiffuser): schedule tables, every
//! recorded network evaluation, and the full `DiscreteDiffusionSDE.sample`
//! with the recorded noise, per case.

mod common;
use common::cd::*;
use common::*;
use scoreflow::cd::critic::{Critic, CriticKind};
use scoreflow::cd::{CdRequest, CleanDiffuser, WarmStart};

impl CdCase {
    fn sample(&self, m: &CleanDiffuser) -> Vec<f32> {
        let call = &self.json["call"];
        let n = call["n_samples"].as_u64().unwrap() as usize;
        let warm = self.input.get("warm_start_reference").map(|r| WarmStart {
            reference: &r.data,
            level: call["warm_start_forward_level"].as_f64().unwrap(),
        });
        let out = m
            .sample(&CdRequest {
                condition: &self.input["condition"].data,
                n,
                solver: Some(call["solver"].as_str().unwrap().parse().unwrap()),
                steps: Some(call["sample_steps"].as_u64().unwrap() as usize),
                temperature: Some(call["temperature"].as_f64().unwrap() as f32),
                w_cfg: Some(call["w_cfg"].as_f64().unwrap() as f32),
                diffusion_x: call["diffusion_x_sampling_steps"].as_u64().unwrap_or(0) as usize,
                warm_start: warm,
                init_noise: Some(&self.input["init_noise"].data),
                step_noise: Some(self.input.get("step_noise").map_or(&[][..], |t| &t.data)),
                ..Default::default()
            })
            .unwrap_or_else(|e| panic!("sample {}: {e}", self.name));
        let want: Vec<usize> = read_ints(&self.name, "schedule_k");
        assert_eq!(out.schedule, want, "{} step schedule", self.name);
        assert_eq!(out.stats.submits, 1);
        assert_eq!(out.stats.readbacks, 1);
        assert_eq!(
            out.stats.evals,
            self.json["network_calls"].as_u64().unwrap() as usize
        );
        out.x0
    }
}

/// An int64 tensor of a case's expected file.
fn read_ints(case: &str, key: &str) -> Vec<usize> {
    let path = cd_dir()
        .join("cases")
        .join(case)
        .join("expected.safetensors");
    let bytes = std::fs::read(path).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let v = st.tensor(key).unwrap();
    v.data()
        .chunks_exact(8)
        .map(|c| i64::from_le_bytes(c.try_into().unwrap()) as usize)
        .collect()
}

/// Tolerance on x0: 1e-5, or 5e-5 where the case itself amplifies 1e-6
/// input changes beyond 1e-5 (README "Tolerance").
fn x0_tol(case: &CdCase) -> f32 {
    let amp = case.json["checks"]["x0_change_for_1e-6_input_noise"]
        .as_f64()
        .unwrap_or(0.0);
    if amp > 1e-5 {
        5e-5
    } else {
        1e-5
    }
}

fn run_cases(prefix: &str) {
    let names = cd_cases(prefix);
    assert!(!names.is_empty(), "no {prefix} cases");
    let mut failures = Vec::new();
    for name in &names {
        let case = load_case(name);
        let m = case.model();
        let e = &case.expected;
        // Schedule tables: the f32 formulas reproduce upstream's to 1 ulp
        // (T = 10 differs by one ulp at one point; the others are exact).
        let ta = max_abs_diff(&m.alpha_table, &e["alpha_table"].data);
        let ts = max_abs_diff(&m.sigma_table, &e["sigma_table"].data);
        if ta > 2.5e-7 || ts > 2.5e-7 {
            failures.push(format!("{name}: tables alpha {ta:.2e} sigma {ts:.2e}"));
        }
        // Every network evaluation alone.
        let (calls, rows, act) = {
            let s = &e["trace_x"].shape;
            (s[0], s[1], s[2])
        };
        let cond = &case.input["condition"].data;
        let mut net_err = 0.0f32;
        for j in 0..calls {
            let x = &e["trace_x"].data[j * rows * act..(j + 1) * rows * act];
            let k = e["trace_t"].data[j * rows] as usize;
            let got = m.predict(x, k, Some(cond)).unwrap();
            let want = &e["trace_out"].data[j * rows * act..(j + 1) * rows * act];
            net_err = net_err.max(max_abs_diff(&got, want));
        }
        if net_err > 1e-5 {
            failures.push(format!("{name}: network {net_err:.2e}"));
        }
        let x0 = case.sample(&m);
        let err = max_abs_diff(&x0, &e["x0"].data);
        let tol = x0_tol(&case);
        println!(
            "{name}: x0 max abs {err:.2e} (tol {tol:.0e}), network {net_err:.2e}, tables {:.1e}",
            ta.max(ts)
        );
        if err > tol {
            failures.push(format!("{name}: x0 {err:.2e} > {tol:.0e}"));
        }
        // The pipeline's candidate scoring and selection on our samples.
        let kind = match case.json["pipeline"].as_str().unwrap() {
            "idql" => CriticKind::Iql,
            _ => CriticKind::Dql,
        };
        let bc = &m.cfg.backbone;
        let critic = Critic::open(
            cd_dir()
                .join(case.json["model"].as_str().unwrap())
                .join("critic.safetensors"),
            kind,
            bc.cond_dim(),
            bc.per(),
        )
        .unwrap();
        let sel = critic
            .select(
                &case.input["obs"].data,
                &x0,
                case.json["candidates"].as_u64().unwrap() as usize,
                case.json["weight_temperature"].as_f64().unwrap() as f32,
                &case.input["select_uniform"].data,
            )
            .unwrap();
        let mut score_err = 0.0f32;
        let mut scores = vec![("q1", &sel.q1), ("q2", &sel.q2), ("weights", &sel.weights)];
        scores.push(if kind == CriticKind::Iql {
            ("q", &sel.q)
        } else {
            ("q_min", &sel.q)
        });
        if kind == CriticKind::Iql {
            scores.push(("v", &sel.v));
            scores.push(("adv", &sel.adv));
        }
        for (key, got) in scores {
            score_err = score_err.max(max_abs_diff(got, &e[key].data));
        }
        let picks_ok = sel.selected == read_ints(name, "selected_index")
            && sel.argmax == read_ints(name, "argmax_index");
        println!(
            "{name}: critic scores/weights max abs {score_err:.2e}, selection equal {picks_ok}"
        );
        if score_err > 1e-5 || !picks_ok {
            failures.push(format!(
                "{name}: critic {score_err:.2e}, selection equal {picks_ok}"
            ));
        }
    }
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}

#[test]
fn idql_cases_match_upstream() {
    run_cases("idql_small_");
}

#[test]
fn dql_and_edp_cases_match_upstream() {
    // DQLMlp; EDP samples it predicting x0 (predict_noise = False).
    run_cases("dql_small_");
    run_cases("edp_small_");
}
