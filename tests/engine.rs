//! Engine properties no fixture covers: chunking, plan reuse, history
//! prefixes, GPU noise reproducibility, published sizes, the GL backend.

mod common;
use common::*;
use scoreflow::{Model, SampleRequest, Settings};

fn tiny_case() -> Case {
    cases()
        .into_iter()
        .find(|c| c.name == "tiny_cfg15_ddim_exp3")
        .unwrap()
}

fn bits(v: &[f32]) -> Vec<u32> {
    v.iter().map(|x| x.to_bits()).collect()
}

#[test]
fn chunked_batches_equal_unchunked() {
    let case = tiny_case();
    let whole = load_model("tiny").sample(&case.request()).unwrap();
    let mut model = load_model("tiny");
    model.set_max_chunk_rows(Some(1));
    let chunked = model.sample(&case.request()).unwrap();
    assert_eq!(chunked.stats.chunks, case.batch());
    assert_eq!((chunked.stats.submits, chunked.stats.readbacks), (1, 1));
    assert_eq!(bits(&chunked.x0), bits(&whole.x0));
    // Ancestral noise rows are split the same way.
    let case = cases()
        .into_iter()
        .find(|c| c.name == "tiny_dpmpp2sa_exp4")
        .unwrap();
    let whole = load_model("tiny").sample(&case.request()).unwrap();
    model.set_max_chunk_rows(Some(3));
    let chunked = model.sample(&case.request()).unwrap();
    assert_eq!(bits(&chunked.x0), bits(&whole.x0));
}

#[test]
fn repeated_calls_allocate_nothing_and_submit_once() {
    let case = tiny_case();
    // Its own device: other tests share the common one concurrently.
    let model = Model::from_file(scoreflow::Gpu::new().unwrap(), &fixture_model("tiny")).unwrap();
    let first = model.sample(&case.request()).unwrap();
    let before = model.gpu().created.snapshot();
    for _ in 0..5 {
        let again = model.sample(&case.request()).unwrap();
        assert_eq!(bits(&again.x0), bits(&first.x0));
        assert_eq!(
            (
                again.stats.submits,
                again.stats.readbacks,
                again.stats.passes
            ),
            (1, 1, 1)
        );
    }
    assert_eq!(
        model.gpu().created.snapshot(),
        before,
        "buffers or bind groups created on a repeated call"
    );
}

#[test]
fn short_history_is_a_causal_prefix_of_the_full_window() {
    let case = tiny_case();
    let model = load_model("tiny");
    let (b, t, s, a) = (case.batch(), 3, 6, 3);
    let full = model.sample(&case.request()).unwrap();
    for tp in 1..t {
        let obs: Vec<f32> = (0..b)
            .flat_map(|i| case.input["obs"].data[i * t * s..(i * t + tp) * s].to_vec())
            .collect();
        let x: Vec<f32> = (0..b)
            .flat_map(|i| case.input["x_init"].data[i * t * a..(i * t + tp) * a].to_vec())
            .collect();
        let out = model
            .sample(&SampleRequest {
                obs: &obs,
                x_init: Some(&x),
                ..case.request()
            })
            .unwrap();
        assert_eq!(out.t, tp);
        let prefix: Vec<f32> = (0..b)
            .flat_map(|i| full.x0[i * t * a..(i * t + tp) * a].to_vec())
            .collect();
        assert!(max_abs_diff(&out.x0, &prefix) < 1e-6, "t = {tp}");
    }
}

#[test]
fn gpu_noise_is_reproducible_and_independent_of_batch_size() {
    let case = tiny_case();
    let model = load_model("tiny");
    let seeded = |batch: usize, seed: u64, sampler: &str| {
        let (s, g) = (3 * 6, 6);
        let obs: Vec<f32> = (0..batch)
            .flat_map(|i| case.input["obs"].data[(i % 4) * s..(i % 4 + 1) * s].to_vec())
            .collect();
        let goal: Vec<f32> = (0..batch)
            .flat_map(|i| case.input["goal"].data[(i % 4) * g..(i % 4 + 1) * g].to_vec())
            .collect();
        let req = SampleRequest {
            obs: &obs,
            goal: &goal,
            batch,
            x_init: None,
            step_noise: None,
            settings: Settings {
                seed,
                sampler: Some(sampler.into()),
                ..case.settings()
            },
        };
        model.sample(&req).unwrap().x0
    };
    for sampler in ["ddim", "euler_ancestral"] {
        let a = seeded(4, 7, sampler);
        assert_eq!(
            bits(&a),
            bits(&seeded(4, 7, sampler)),
            "{sampler}: same seed, same bits"
        );
        assert_ne!(
            bits(&a),
            bits(&seeded(4, 8, sampler)),
            "{sampler}: another seed"
        );
        let big = seeded(64, 7, sampler);
        assert_eq!(
            bits(&big[..a.len()]),
            bits(&a),
            "{sampler}: rows do not depend on the batch size"
        );
        assert!(a.iter().all(|v| v.is_finite()));
    }
}

#[test]
fn published_sizes_run() {
    for (name, batch) in [("kitchen", 1), ("block_push", 3)] {
        let cfg = scoreflow::model::beso_gpt::preset(name).unwrap();
        let (meta, tensors) = scoreflow::model::beso_gpt::random_model(&cfg, 1);
        let bytes = scoreflow::weights::model_bytes(&meta, &tensors).unwrap();
        let file = scoreflow::weights::ModelFile::from_bytes(name.into(), &bytes).unwrap();
        let model = Model::from_file(gpu(), &file).unwrap();
        let obs = vec![0.1; batch * cfg.obs_seq_len * cfg.obs_dim];
        let goal = vec![-0.2; batch * cfg.goal_seq_len * cfg.obs_dim];
        for guidance in [1.0, 1.25] {
            let out = model
                .sample(&SampleRequest {
                    obs: &obs,
                    goal: &goal,
                    batch,
                    x_init: None,
                    step_noise: None,
                    settings: Settings {
                        guidance: Some(guidance),
                        ..Default::default()
                    },
                })
                .unwrap();
            assert_eq!(out.x0.len(), batch * cfg.obs_seq_len * cfg.action_dim);
            assert!(out.x0.iter().all(|v| v.is_finite()), "{name}");
        }
    }
}

#[test]
fn gl_backend_smoke() {
    let adapters = scoreflow::gpu::list_adapters();
    if !adapters.iter().any(|a| a.backend == "Gl") {
        println!("no GL adapter on this machine: {adapters:?}");
        return;
    }
    let gpu = scoreflow::Gpu::with_adapter(Some("gl")).unwrap();
    assert_eq!(gpu.adapter.backend, "Gl");
    let model = Model::from_file(gpu, &fixture_model("odd")).unwrap();
    for name in ["odd_ddim_exp3", "odd_cfg3_dpmpp2m_karras8"] {
        let case = cases().into_iter().find(|c| c.name == name).unwrap();
        let out = model.sample(&case.request()).unwrap();
        let err = max_abs_diff(&out.x0, &case.expected["x0"].data);
        println!("GL {name}: {err:.3e}");
        assert!(err < 1e-4, "{name} on GL: {err}");
    }
}

#[test]
fn adapter_selection_errors_name_the_choices() {
    let e = scoreflow::Gpu::with_adapter(Some("no-such-gpu-xyz")).expect_err("no such adapter");
    let m = e.to_string();
    assert!(
        m.contains("no-such-gpu-xyz") && m.contains("available"),
        "{m}"
    );
}

#[test]
fn ddim_updates_are_fused_into_the_denoiser_output() {
    let case = cases()
        .into_iter()
        .find(|c| c.name == "tiny_cfg15_ddim_exp3")
        .unwrap();
    let out = load_model("tiny").sample(&case.request()).unwrap();
    // 3 evaluations of 4 + 7 * 2 dispatches (embedding, 7 per block, the
    // last block's action-token gather, final LayerNorm, head), and no
    // separate solver update.
    assert_eq!(out.stats.network_dispatches, 3 * (4 + 7 * 2));
    assert_eq!(out.stats.dispatches, out.stats.network_dispatches);
}

#[test]
fn profiling_times_every_dispatch_and_changes_no_result() {
    let case = cases()
        .into_iter()
        .find(|c| c.name == "tiny_cfg15_ddim_exp3")
        .unwrap();
    let model = load_model("tiny");
    let plain = model.sample(&case.request()).unwrap();
    assert!(plain.profile.is_empty());
    model.set_profiling(true);
    let timed = model.sample(&case.request()).unwrap();
    model.set_profiling(false);
    assert_eq!(plain.x0, timed.x0);
    if model.gpu().timestamps {
        assert_eq!(timed.profile.len(), timed.stats.dispatches);
        assert!(timed.profile.iter().all(|p| p.2.is_finite() && p.2 >= 0.0));
        assert!(timed.profile.iter().map(|p| p.2).sum::<f64>() > 0.0);
    }
    assert!(model.sample(&case.request()).unwrap().profile.is_empty());
}

#[test]
fn the_plan_cache_is_bounded() {
    let model = load_model("tiny");
    let c = model.dims();
    let call = |b: usize| {
        let obs = vec![0.1; b * c.obs_seq_len * c.obs_dim];
        let goal = vec![0.2; b * c.goal_seq_len * c.obs_dim];
        let r = scoreflow::SampleRequest {
            obs: &obs,
            goal: &goal,
            batch: b,
            x_init: None,
            step_noise: None,
            settings: scoreflow::Settings {
                steps: Some(2),
                ..Default::default()
            },
        };
        model.sample(&r).unwrap().x0
    };
    let first = call(3);
    for b in 1..=(scoreflow::gpu::DEFAULT_PLANS + 4) {
        call(b);
    }
    assert_eq!(model.cached_plans(), scoreflow::gpu::DEFAULT_PLANS);
    model.set_plan_capacity(4);
    assert_eq!(model.cached_plans(), 4);
    model.clear_plans();
    assert_eq!(model.cached_plans(), 0);
    // A rebuilt plan gives the same bits.
    assert_eq!(call(3), first);
}

#[test]
fn more_noise_slots_rechunk_instead_of_outgrowing_a_binding() {
    // Wide actions and a narrow network: the state (slots x t x A per row)
    // is what fills a binding.
    let cfg = scoreflow::model::beso_gpt::BesoGptConfig {
        obs_dim: 2,
        action_dim: 64,
        embed_dim: 16,
        n_layers: 1,
        n_heads: 2,
        obs_seq_len: 8,
        goal_seq_len: 0,
        linear_output: true,
    };
    let (meta, tensors) = scoreflow::model::beso_gpt::random_model(&cfg, 5);
    let bytes = scoreflow::weights::model_bytes(&meta, &tensors).unwrap();
    let file =
        scoreflow::weights::ModelFile::from_bytes("wide.safetensors".into(), &bytes).unwrap();
    let batch = 40;
    // A binding that holds 8 state slots of the whole batch, not 21.
    let limit = 8 * batch as u64 * 8 * 64 * 4 + 4096;
    let open = || {
        let gpu = scoreflow::Gpu::with_options(adapter().as_deref(), Some(limit)).unwrap();
        Model::from_file(gpu, &file).unwrap()
    };
    let obs: Vec<f32> = (0..batch * 8 * 2).map(|i| (i as f32 * 0.1).sin()).collect();
    let noise: Vec<f32> = (0..20 * batch * 8 * 64)
        .map(|i| (i as f32 * 0.37).cos())
        .collect();
    let plain = scoreflow::SampleRequest {
        obs: &obs,
        goal: &[],
        batch,
        x_init: None,
        step_noise: None,
        settings: scoreflow::Settings {
            sampler: Some("ddim".into()),
            steps: Some(3),
            seed: 1,
            ..Default::default()
        },
    };
    let noisy = scoreflow::SampleRequest {
        step_noise: Some(&noise),
        settings: scoreflow::Settings {
            sampler: Some("euler_ancestral".into()),
            steps: Some(20),
            seed: 1,
            ..Default::default()
        },
        ..plain.clone()
    };
    let m = open();
    let a = m.sample(&plain).unwrap();
    assert_eq!(a.stats.chunks, 1);
    // The same shape with 21 noise slots: smaller chunks, not a state
    // buffer past the binding limit (which broke this shape for good).
    let b = m.sample(&noisy).unwrap();
    assert!(b.stats.chunks > 1, "{} chunks", b.stats.chunks);
    assert_eq!(bits(&b.x0), bits(&open().sample(&noisy).unwrap().x0));
    assert_eq!(bits(&m.sample(&plain).unwrap().x0), bits(&a.x0));
}

#[test]
fn split_submits_give_the_same_result_and_cancel_ends_a_call() {
    let case = tiny_case();
    // Its own device and model: the submit control is per model.
    let model = Model::from_file(scoreflow::Gpu::new().unwrap(), &fixture_model("tiny")).unwrap();
    let whole = model.sample(&case.request()).unwrap();
    let total = whole.stats.dispatches;
    assert_eq!(whole.stats.submits, 1);
    for n in [1, 7, total - 1, total, total + 5] {
        model.submits().set_dispatches_per_submit(Some(n)).unwrap();
        let split = model.sample(&case.request()).unwrap();
        assert_eq!(bits(&split.x0), bits(&whole.x0), "{n} per submit");
        assert_eq!(split.stats.submits, total.div_ceil(n), "{n} per submit");
        assert_eq!(split.stats.readbacks, 1);
    }
    assert!(model.submits().set_dispatches_per_submit(Some(0)).is_err());

    // A long call, one dispatch per submit, cancelled from another thread.
    let long = Settings {
        sampler: Some("heun".into()),
        steps: Some(200),
        ..case.settings()
    };
    let request = SampleRequest {
        settings: long,
        step_noise: None,
        ..case.request()
    };
    model.submits().set_dispatches_per_submit(None).unwrap();
    let long_total = model.sample(&request).unwrap().stats.dispatches;
    model.submits().set_dispatches_per_submit(Some(1)).unwrap();
    let done = cancel_during(model.submits(), || model.sample(&request));
    assert!(done < long_total, "{done} of {long_total}");
    // The model is unchanged: the next calls run and give the same result.
    let after = model.sample(&case.request()).unwrap();
    assert_eq!(bits(&after.x0), bits(&whole.x0));
    model.submits().set_dispatches_per_submit(None).unwrap();
    let after = model.sample(&case.request()).unwrap();
    assert_eq!((after.stats.submits, bits(&after.x0)), (1, bits(&whole.x0)));
}

#[test]
fn memory_report_follows_the_default_guidance() {
    // One pass where the model's default guidance is 1 (or 0), both CFG
    // halves where it guides: the report said two passes for every model.
    let report = |guidance: f32| {
        let mut f = fixture_model("tiny");
        f.meta.diffusion.guidance = guidance;
        let model = scoreflow::Model::from_file(gpu(), &f).unwrap();
        model.memory_report(64).unwrap()
    };
    let (one, two) = (report(1.0), report(1.5));
    assert_eq!(one["passes"], 1);
    assert_eq!(one["guidance"], 1.0);
    assert_eq!(two["passes"], 2);
    let act = |r: &serde_json::Value| r["activation_bytes"].as_u64().unwrap();
    assert!(act(&one) < act(&two), "{one} {two}");
    assert_eq!(report(0.0)["passes"], 1);
}
