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

/// With eta > 1 an ancestral step can reach sigma_down = 0 with sigma_up > 0:
/// upstream's dpm_2_ancestral (and euler_ancestral) then take a plain Euler
/// step and add no noise, so that step's noise row must change nothing.
#[test]
fn ancestral_steps_to_sigma_down_zero_add_no_noise() {
    use scoreflow::diffusion::coeffs::get_ancestral_step;
    let model = load_model("tiny");
    let c = case();
    let mut req = c.request();
    req.settings.steps = Some(2);
    req.settings.schedule = Some("karras".into());
    req.settings.options.eta = 1.7;
    let sigmas = model.resolve(&req.settings).unwrap().sigmas;
    let (i, _) = (sigmas.windows(2).enumerate())
        .find(|(_, w)| get_ancestral_step(w[0], w[1], 1.7).0 == 0.0 && w[1] > 0.0)
        .expect("a step with sigma_down 0 and sigma_up > 0");
    let per = c.input["x_init"].data.len();
    for sampler in ["dpm_2_ancestral", "euler_ancestral"] {
        req.settings.sampler = Some(sampler.into());
        let run = |row_i: f32| {
            let mut z = vec![0.3f32; 2 * per];
            z[i * per..(i + 1) * per]
                .iter_mut()
                .for_each(|v| *v = row_i);
            model
                .sample(&SampleRequest {
                    step_noise: Some(&z),
                    ..req.clone()
                })
                .unwrap()
                .x0
        };
        assert_eq!(run(0.3), run(-2.0), "{sampler}: step {i}'s noise was added");
    }
}

/// The drawn start is randn * sigma_max (upstream's x_new), not sigmas[0]:
/// the two differ for schedules that ignore sigma_max, such as vp, where
/// sigma_max then still scales the start.
#[test]
fn the_drawn_start_is_scaled_by_sigma_max_whatever_the_schedule() {
    let model = load_model("tiny");
    let c = case();
    let mut req = c.request();
    req.x_init = None;
    req.settings.sampler = Some("ddim".into());
    req.settings.schedule = Some("vp".into());
    let vp_sigmas = model.resolve(&req.settings).unwrap().sigmas;
    let at = |sigma_max: f32| {
        let mut r = req.clone();
        r.settings.sigma_max = Some(sigma_max);
        model.sample(&r).unwrap().x0
    };
    assert!(vp_sigmas[0] > 100.0, "vp starts at {}", vp_sigmas[0]);
    assert_ne!(at(1.0), at(5.0));
}
