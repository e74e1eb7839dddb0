//! Samplers no upstream fixture covers, checked against identities.

mod common;
use common::*;
use scoreflow::diffusion::samplers::SAMPLERS;
use scoreflow::SampleRequest;

fn case() -> Case {
    cases()
        .into_iter()
        .find(|c| c.name == "tiny_ddim_exp3")
        .unwrap()
}

#[test]
fn every_sampler_runs_with_given_and_generated_noise() {
    let model = load_model("tiny");
    let case = case();
    for info in SAMPLERS {
        for steps in [1, 2, 5] {
            let mut req = case.request();
            req.settings.sampler = Some(info.name.into());
            req.settings.steps = Some(steps);
            let noise = vec![0.5f32; steps * info.draws_per_step * case.input["x_init"].data.len()];
            let given = model.sample(&SampleRequest {
                step_noise: Some(&noise),
                ..req.clone()
            });
            let given = given.unwrap_or_else(|e| panic!("{} {steps}: {e}", info.name));
            assert!(given.x0.iter().all(|v| v.is_finite()), "{}", info.name);
            let drawn = model.sample(&req).unwrap();
            assert!(drawn.x0.iter().all(|v| v.is_finite()), "{}", info.name);
            if !info.stochastic {
                // Deterministic samplers ignore the noise source.
                assert_eq!(given.x0, drawn.x0, "{} with {steps} steps", info.name);
            }
            // Evaluations per call: evals_per_step on all but the last step.
            let evals = drawn.stats.evals;
            assert!(
                evals >= steps && evals <= steps * info.evals_per_step,
                "{}: {evals}",
                info.name
            );
        }
    }
}

#[test]
fn dpmpp_2m_sde_without_noise_is_dpmpp_2m() {
    let model = load_model("tiny");
    let c = case();
    let mut req = c.request();
    req.settings.steps = Some(6);
    req.settings.sampler = Some("dpmpp_2m".into());
    let ode = model.sample(&req).unwrap();
    req.settings.sampler = Some("dpmpp_2m_sde".into());
    req.settings.options.eta = 0.0;
    let sde = model.sample(&req).unwrap();
    assert!(max_abs_diff(&ode.x0, &sde.x0) < 1e-5);
}

#[test]
fn eta_zero_ancestral_samplers_are_their_ode_versions() {
    let model = load_model("tiny");
    for (ancestral, ode) in [
        ("euler_ancestral", "euler"),
        ("dpm_2_ancestral", "dpm_2"),
        ("dpmpp_2s_ancestral", "dpmpp_2s"),
    ] {
        let c = case();
        let mut req = c.request();
        req.settings.steps = Some(4);
        req.settings.sampler = Some(ode.into());
        let a = model.sample(&req).unwrap();
        req.settings.sampler = Some(ancestral.into());
        req.settings.options.eta = 0.0;
        let b = model.sample(&req).unwrap();
        assert!(max_abs_diff(&a.x0, &b.x0) < 1e-5, "{ancestral} vs {ode}");
    }
}

#[test]
fn diffusion_x_adds_denoising_steps_at_the_last_level() {
    let model = load_model("tiny");
    let c = case();
    let mut req = c.request();
    let plain = model.sample(&req).unwrap();
    req.settings.options.extra_steps = 4;
    let x = model.sample(&req).unwrap();
    assert_eq!(x.stats.evals, plain.stats.evals + 4);
    assert_ne!(x.x0, plain.x0);
}

#[test]
fn churn_draws_noise() {
    let model = load_model("tiny");
    let c = case();
    let mut req = c.request();
    req.settings.sampler = Some("euler".into());
    let plain = model.sample(&req).unwrap();
    req.settings.options.s_churn = 0.5;
    let churned = model.sample(&req).unwrap();
    assert_ne!(plain.x0, churned.x0);
    assert!(churned.x0.iter().all(|v| v.is_finite()));
}
