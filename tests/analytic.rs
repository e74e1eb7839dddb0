//! Solvers on an analytic denoiser (the exact posterior mean of a Gaussian
//! mixture): convergence order of the deterministic ones, and the mixture's
//! weights and moments from the stochastic ones.

mod common;
use common::*;
use scoreflow::weights::{model_bytes, DiffusionDefaults, ModelFile};
use scoreflow::{Model, SampleRequest, Settings};

const T: usize = 2;
const A: usize = 3;
const D: usize = T * A;
const PI: [f32; 3] = [0.5, 0.3, 0.2];
const STD: [f32; 3] = [0.3, 0.4, 0.25];

fn means() -> Vec<f32> {
    vec![
        2.0, 0.0, 1.0, -1.0, 0.5, 0.0, //
        -2.0, 1.0, 0.0, 1.0, -0.5, 0.5, //
        0.0, -2.0, -1.0, 0.0, 1.5, -1.0,
    ]
}

fn mixture() -> Model {
    let diffusion = mixture_defaults();
    let (meta, tensors) = scoreflow::model::gmm::model(&PI, &means(), &STD, T, A, diffusion);
    let bytes = model_bytes(&meta, &tensors).unwrap();
    Model::from_file(gpu(), &ModelFile::from_bytes("gmm".into(), &bytes).unwrap()).unwrap()
}

fn run(
    model: &Model,
    sampler: &str,
    steps: usize,
    x_init: Option<&[f32]>,
    batch: usize,
    seed: u64,
) -> Vec<f32> {
    model
        .sample(&SampleRequest {
            obs: &[],
            goal: &[],
            batch,
            x_init,
            step_noise: None,
            settings: Settings {
                sampler: Some(sampler.into()),
                schedule: Some("karras".into()),
                steps: Some(steps),
                seed,
                ..Default::default()
            },
        })
        .unwrap()
        .x0
}

fn rms(a: &[f32], b: &[f32]) -> f64 {
    let s: f64 = a.iter().zip(b).map(|(x, y)| ((x - y) as f64).powi(2)).sum();
    (s / a.len() as f64).sqrt()
}

#[test]
fn deterministic_solvers_converge_at_their_order() {
    let model = mixture();
    let batch = 64;
    // A fixed start at sigma_max: deterministic pseudo-normal values.
    let x: Vec<f32> = (0..batch * D)
        .map(|i| 10.0 * ((i as f32 * 0.7548777).fract() * 2.0 - 1.0) * 1.7)
        .collect();
    let reference = run(&model, "dpmpp_2m", 2048, Some(&x), batch, 0);
    for (sampler, order) in [
        ("euler", 1.0),
        ("ddim", 1.0),
        ("heun", 2.0),
        ("dpm_2", 2.0),
        ("dpmpp_2s", 2.0),
        ("dpmpp_2m", 2.0),
        ("lms", 2.0),
    ] {
        let e: Vec<f64> = [16, 32, 64]
            .iter()
            .map(|&n| rms(&run(&model, sampler, n, Some(&x), batch, 0), &reference))
            .collect();
        let observed = ((e[0] / e[1]).log2() + (e[1] / e[2]).log2()) / 2.0;
        println!("{sampler:<10} rms error at 16/32/64 steps: {:.2e} {:.2e} {:.2e}; observed order {observed:.2}", e[0], e[1], e[2]);
        assert!(e[2] < e[0], "{sampler} does not converge");
        assert!(
            observed > order - 0.4,
            "{sampler}: observed order {observed:.2}, expected about {order}"
        );
    }
}

/// Assigns each sample to its nearest mean; returns the weights and the
/// per-component sample mean and standard deviation.
fn moments(x: &[f32]) -> (Vec<f64>, Vec<[f64; D]>, Vec<f64>) {
    let mu = means();
    let n = x.len() / D;
    let mut count = [0usize; 3];
    let mut sum = [[0f64; D]; 3];
    let mut sq = [0f64; 3];
    for r in x.chunks(D) {
        let k = (0..3)
            .min_by(|&a, &b| {
                let d = |k: usize| (0..D).map(|j| (r[j] - mu[k * D + j]).powi(2)).sum::<f32>();
                d(a).partial_cmp(&d(b)).unwrap()
            })
            .unwrap();
        count[k] += 1;
        for j in 0..D {
            sum[k][j] += r[j] as f64;
            sq[k] += ((r[j] - mu[k * D + j]) as f64).powi(2);
        }
    }
    let w = count.iter().map(|&c| c as f64 / n as f64).collect();
    let m = (0..3)
        .map(|k| sum[k].map(|s| s / count[k].max(1) as f64))
        .collect();
    let s = (0..3)
        .map(|k| (sq[k] / (count[k].max(1) * D) as f64).sqrt())
        .collect();
    (w, m, s)
}

#[test]
fn stochastic_samplers_reproduce_the_mixture() {
    let model = mixture();
    let batch = 4096;
    let mu = means();
    // First-order samplers get more steps for the same discretisation bias.
    for (sampler, steps) in [
        ("euler_ancestral", 100),
        ("dpm_2_ancestral", 40),
        ("dpmpp_2s_ancestral", 40),
        ("dpmpp_sde", 100),
        ("dpmpp_2m_sde", 40),
        ("heun", 40),
        ("ddim", 100),
    ] {
        let x = run(&model, sampler, steps, None, batch, 11);
        let (w, m, s) = moments(&x);
        println!("{sampler:<20} weights {:.3?} stds {:.3?}", w, s);
        for k in 0..3 {
            assert!(
                (w[k] - PI[k] as f64).abs() < 0.03,
                "{sampler}: weight {k} = {:.3}, expected {}",
                w[k],
                PI[k]
            );
            for j in 0..D {
                assert!(
                    (m[k][j] - mu[k * D + j] as f64).abs() < 0.05,
                    "{sampler}: mean {k},{j} = {:.3}",
                    m[k][j]
                );
            }
            assert!(
                (s[k] - STD[k] as f64).abs() < 0.03,
                "{sampler}: std {k} = {:.3}, expected {}",
                s[k],
                STD[k]
            );
        }
    }
}

/// k-diffusion's own samplers (PyPI k-diffusion, see
/// tests/fixtures/kdiff/README.md) on the same kind of mixture, with the
/// noise they drew replayed as `step_noise`.
#[test]
fn samplers_match_k_diffusion_on_the_mixture() {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/kdiff");
    let mix = read(&dir.join("mixture.safetensors"));
    let cases: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("cases.json")).unwrap()).unwrap();
    let diffusion = DiffusionDefaults {
        sigma_data: 1.0,
        sigma_min: 0.01,
        sigma_max: 10.0,
        rho: 7.0,
        sampler: "euler".into(),
        schedule: "karras".into(),
        steps: 5,
        guidance: 1.0,
    };
    let (meta, tensors) = scoreflow::model::gmm::model(
        &mix["pi"].data,
        &mix["mu"].data,
        &mix["s"].data,
        2,
        3,
        diffusion,
    );
    let bytes = model_bytes(&meta, &tensors).unwrap();
    let model = Model::from_file(
        gpu(),
        &ModelFile::from_bytes("kdiff".into(), &bytes).unwrap(),
    )
    .unwrap();
    let mut worst = 0f32;
    for c in cases["cases"].as_array().unwrap() {
        let name = c["name"].as_str().unwrap();
        let run = read_floats(&dir.join(c["file"].as_str().unwrap()));
        let n = c["n"].as_u64().unwrap() as usize;
        let sampler = c["sampler"].as_str().unwrap();
        let info = sampler
            .parse::<scoreflow::diffusion::samplers::Sampler>()
            .unwrap()
            .info();
        // Our given noise has draws_per_step rows for every step; k-diffusion
        // draws none on the last step, whose rows stay 0 (weight 0 anyway).
        let per_row = 16 * 2 * 3;
        let mut noise = vec![0f32; n * info.draws_per_step * per_row];
        if let Some(drawn) = run.get("noise") {
            noise[..drawn.data.len()].copy_from_slice(&drawn.data);
        }
        let out = model
            .sample(&SampleRequest {
                obs: &[],
                goal: &[],
                batch: 16,
                x_init: Some(&run["x_init"].data),
                step_noise: Some(&noise),
                settings: Settings {
                    sampler: Some(sampler.into()),
                    schedule: Some(c["schedule"].as_str().unwrap().into()),
                    steps: Some(n),
                    sigma_min: Some(0.01),
                    sigma_max: Some(10.0),
                    rho: Some(7.0),
                    ..Default::default()
                },
            })
            .unwrap();
        let sig = max_abs_diff(&out.sigmas, &run["sigmas"].data);
        let err = max_abs_diff(&out.x0, &run["x0"].data);
        let scale = run["x0"].data.iter().fold(1f32, |m, v| m.max(v.abs()));
        println!(
            "{name:<32} sigmas {sig:.1e}  max |x0 - k-diffusion| {err:.2e} (|x0| <= {scale:.1})"
        );
        assert!(sig <= 1e-6 * 10.0, "{name}: schedule differs by {sig}");
        assert!(err <= 1e-4 * scale, "{name}: {err}");
        worst = worst.max(err / scale);
    }
    println!("worst relative error {worst:.2e}");
}
