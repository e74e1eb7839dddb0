//! Decision Diffuser against the golden data of the official PyTorch code
//! (../shared/fixtures/decision_diffuser): the network's two CFG passes
//! module by module, the full DDPM chains with recorded noise, and the
//! inverse-dynamics action, each at the case's suggested tolerance.

mod common;
use common::dd::{load_case, model, DdCase};
use common::*;
use scoreflow::dd::{DdRequest, DecisionDiffuser};
use std::collections::HashMap;

fn timesteps(case: &DdCase) -> Vec<usize> {
    case.json["timesteps"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_u64().unwrap() as usize)
        .collect()
}

#[test]
fn network_passes_match_upstream_module_by_module() {
    let mut failures = Vec::new();
    for (m, case) in [("tiny", "tiny_eps"), ("odd", "odd_eps")] {
        let net = model(m);
        let case = load_case(case);
        let t = timesteps(&case);
        let returns = &case.input["returns"].data;
        // Host parts: the sinusoid and both embedding MLPs.
        let dim = net.cfg.dim;
        let mut sin = Vec::new();
        let mut temb = Vec::new();
        let mut remb = Vec::new();
        for (i, &ti) in t.iter().enumerate() {
            sin.extend(scoreflow::model::temporal_unet::sinusoidal_emb(
                dim, ti as f32,
            ));
            temb.extend(net.net.time_emb(ti as f32));
            remb.extend(net.net.returns_emb(returns[i]));
        }
        for (key, got) in [
            ("sinusoidal_emb", &sin),
            ("time_emb", &temb),
            ("returns_emb", &remb),
        ] {
            let err = case.check(key, got, &mut failures);
            println!("{:<10} {key:<28} {err:.3e}", case.name);
        }
        let out = net.eps(&case.input["x"].data, &t, returns).unwrap();
        let mut worst = 0f32;
        for (name, cond, uncond) in &out.activations {
            for (half, got) in [("act_cond", cond), ("act_uncond", uncond)] {
                let key = format!("{half}.{name}");
                let err = case.check(&key, got, &mut failures);
                worst = worst.max(err);
            }
        }
        println!(
            "{:<10} {:<28} {worst:.3e}",
            case.name, "worst module output"
        );
        let n = out.activations.len();
        let listed = case
            .expected
            .keys()
            .filter(|k| k.starts_with("act_cond."))
            .count();
        assert_eq!(n, listed, "{}: modules compared", case.name);
        for (key, got) in [("eps_cond", &out.eps_cond), ("eps_uncond", &out.eps_uncond)] {
            let err = case.check(key, got, &mut failures);
            println!("{:<10} {key:<28} {err:.3e}", case.name);
        }
    }
    assert!(failures.is_empty(), "above tolerance: {failures:#?}");
}

#[test]
fn full_chains_match_upstream() {
    let mut failures = Vec::new();
    let mut models: HashMap<&str, DecisionDiffuser> = HashMap::new();
    for name in [
        "tiny_sample_cfg_w1p2",
        "tiny_sample_cond_w1",
        "tiny_sample_uncond_w0",
        "odd_sample_cfg_w1p2",
        "odd_sample_cond_w1",
    ] {
        let case = load_case(name);
        let m = case.json["model"].as_str().unwrap().to_string();
        let dd = models
            .entry(if m == "tiny" { "tiny" } else { "odd" })
            .or_insert_with(|| model(&m));
        let w = case.json["condition_guidance_w"].as_f64().unwrap() as f32;
        let out = dd
            .sample(&DdRequest {
                cond_obs: &case.input["cond_obs"].data,
                returns: &case.input["returns"].data,
                batch: case.input["cond_obs"].shape[0],
                guidance: Some(w),
                x_noise: Some(&case.input["x_noise"].data),
                step_noise: Some(&case.input["step_noise"].data),
                seed: 0,
                return_chain: true,
            })
            .unwrap();
        assert_eq!(
            (out.stats.submits, out.stats.readbacks, out.stats.passes),
            (1, 1, 1),
            "{name}: one pass, one submit, one readback"
        );
        let o = dd.cfg.obs_dim;
        let cond = &case.input["cond_obs"].data;
        let h = dd.cfg.horizon;
        for b in 0..cond.len() / o {
            assert_eq!(
                &out.samples[b * h * o..b * h * o + o],
                &cond[b * o..(b + 1) * o],
                "{name}: row 0 is the inpainted state, bit for bit"
            );
        }
        let mut line = format!("{name:<22}");
        for (key, got) in [
            ("samples", &out.samples),
            ("diffusion", out.chain.as_ref().unwrap()),
            ("obs_comb", &out.obs_comb),
            ("action", &out.actions),
        ] {
            let err = case.check(key, got, &mut failures);
            line += &format!(" {key} {err:.2e} (tol {:.1e})", case.atol(key));
        }
        println!("{line}");
    }
    assert!(failures.is_empty(), "above tolerance: {failures:#?}");
}

#[test]
fn inverse_dynamics_matches_upstream() {
    let mut failures = Vec::new();
    for (m, name) in [("tiny", "tiny_inv_dyn"), ("odd", "odd_inv_dyn")] {
        let dd = model(m);
        let case = load_case(name);
        let x = &case.input["x"].data;
        let (h, o) = (dd.cfg.horizon, dd.cfg.obs_dim);
        let comb: Vec<f32> = x.chunks(h * o).flat_map(|r| r[..2 * o].to_vec()).collect();
        case.check("obs_comb", &comb, &mut failures);
        let err = case.check(
            "action",
            &dd.inverse_dynamics(&comb).unwrap(),
            &mut failures,
        );
        println!("{name:<14} action {err:.3e}");
    }
    assert!(failures.is_empty(), "above tolerance: {failures:#?}");
}

#[test]
fn single_steps_match_upstream_p_sample() {
    let mut failures = Vec::new();
    for (m, name) in [("tiny", "tiny_p_sample_step"), ("odd", "odd_p_sample_step")] {
        let dd = model(m);
        let case = load_case(name);
        let t = timesteps(&case);
        let w = case.json["condition_guidance_w"].as_f64().unwrap() as f32;
        let n = case.input["x_t"].data.len() / t.len();
        let mut line = format!("{name:<20} x_prev");
        for (k, &tk) in t.iter().enumerate() {
            let got = dd
                .p_sample(
                    &case.input["x_t"].data[k * n..(k + 1) * n],
                    &case.input["cond_obs"].data,
                    &case.input["returns"].data,
                    tk,
                    &case.input["noise"].data[k * n..(k + 1) * n],
                    w,
                )
                .unwrap();
            let want = &case.expected["x_prev"].data[k * n..(k + 1) * n];
            let err = max_abs_diff(&got, want);
            let tol = case.json["suggested_atol"]["x_prev"][k].as_f64().unwrap() as f32;
            line += &format!(" t={tk}: {err:.2e}");
            if err > tol {
                failures.push(format!("{name} t={tk}: {err:.3e} > {tol:.1e}"));
            }
        }
        println!("{line}");
    }
    assert!(failures.is_empty(), "above tolerance: {failures:#?}");
}
