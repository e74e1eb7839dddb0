//! Hardening: concurrency, binding limits, device loss, determinism.

mod common;
use common::*;
use scoreflow::{Error, Gpu, Model, SampleRequest, Settings};
use std::sync::Arc;

fn bits(v: &[f32]) -> Vec<u32> {
    v.iter().map(|x| x.to_bits()).collect()
}

/// A request of `batch` rows from the tiny fixture's inputs (rows repeat).
fn request(case: &Case, batch: usize, sampler: &str, seed: u64) -> (Vec<f32>, Vec<f32>, Settings) {
    let (s, g) = (3 * 6, 6);
    let obs = (0..batch)
        .flat_map(|i| case.input["obs"].data[(i % 4) * s..(i % 4 + 1) * s].to_vec())
        .collect();
    let goal = (0..batch)
        .flat_map(|i| case.input["goal"].data[(i % 4) * g..(i % 4 + 1) * g].to_vec())
        .collect();
    let settings = Settings {
        sampler: Some(sampler.into()),
        seed,
        guidance: Some(1.5),
        ..Default::default()
    };
    (obs, goal, settings)
}

fn sample(
    model: &Model,
    obs: &[f32],
    goal: &[f32],
    batch: usize,
    settings: &Settings,
) -> scoreflow::Result<Vec<f32>> {
    let req = SampleRequest {
        obs,
        goal,
        batch,
        x_init: None,
        step_noise: None,
        settings: settings.clone(),
    };
    Ok(model.sample(&req)?.x0)
}

#[test]
fn concurrent_calls_equal_sequential_calls() {
    let case = cases()
        .into_iter()
        .find(|c| c.name == "tiny_ddim_exp3")
        .unwrap();
    let model = Arc::new(load_model("tiny"));
    let configs: Vec<(usize, &str, u64)> = [1usize, 3, 8]
        .iter()
        .flat_map(|&b| ["ddim", "euler_ancestral", "dpmpp_2m", "heun"].map(move |s| (b, s)))
        .flat_map(|(b, s)| (0..3u64).map(move |seed| (b, s, seed)))
        .collect();
    let expected: Vec<Vec<u32>> = configs
        .iter()
        .map(|&(b, s, seed)| {
            let (o, g, st) = request(&case, b, s, seed);
            bits(&sample(&model, &o, &g, b, &st).unwrap())
        })
        .collect();
    let (threads, calls_per_thread) = (8, 125);
    let start = std::time::Instant::now();
    std::thread::scope(|scope| {
        for th in 0..threads {
            let (model, configs, expected, case) = (&model, &configs, &expected, &case);
            scope.spawn(move || {
                for i in 0..calls_per_thread {
                    let k = (th * 7919 + i * 104729) % configs.len();
                    let (b, s, seed) = configs[k];
                    let (o, g, st) = request(case, b, s, seed);
                    let got = bits(&sample(model, &o, &g, b, &st).unwrap());
                    assert_eq!(
                        got, expected[k],
                        "thread {th} call {i}: {b} rows, {s}, seed {seed}"
                    );
                }
            });
        }
    });
    println!(
        "{} concurrent calls on {threads} threads in {:.2} s, all bitwise equal to sequential calls",
        threads * calls_per_thread,
        start.elapsed().as_secs_f64()
    );
}

#[test]
fn a_lowered_binding_limit_splits_batches_with_identical_results() {
    let case = cases()
        .into_iter()
        .find(|c| c.name == "tiny_ddim_exp3")
        .unwrap();
    let (o, g, st) = request(&case, 16, "euler_ancestral", 3);
    let reference = sample(&load_model("tiny"), &o, &g, 16, &st).unwrap();
    // Room for 8 network rows (4 doubled CFG rows) of activations per chunk.
    let gpu = Gpu::with_options(adapter().as_deref(), Some(64 * 1024)).unwrap();
    let model = Model::from_file(gpu, &fixture_model("tiny")).unwrap();
    let req = SampleRequest {
        obs: &o,
        goal: &g,
        batch: 16,
        x_init: None,
        step_noise: None,
        settings: st,
    };
    let out = model.sample(&req).unwrap();
    assert_eq!(out.stats.chunks, 4);
    assert_eq!((out.stats.submits, out.stats.readbacks), (1, 1));
    assert_eq!(bits(&out.x0), bits(&reference));
}

#[test]
fn a_model_too_large_for_the_device_is_a_clear_error() {
    let gpu = Gpu::with_options(adapter().as_deref(), Some(16 * 1024)).unwrap();
    let e = Model::from_file(gpu, &fixture_model("tiny")).expect_err("too large");
    let m = e.to_string();
    assert!(
        matches!(e, Error::TooLarge(_)) && m.contains("tensor") && m.contains("bytes"),
        "{m}"
    );
}

#[test]
fn a_lost_device_is_an_error_and_a_new_engine_works() {
    let case = cases()
        .into_iter()
        .find(|c| c.name == "tiny_ddim_exp3")
        .unwrap();
    let gpu = Gpu::new().unwrap();
    let model = Model::from_file(gpu.clone(), &fixture_model("tiny")).unwrap();
    model.sample(&case.request()).unwrap();
    gpu.device.destroy();
    let e = model
        .sample(&case.request())
        .expect_err("error after device loss");
    assert!(matches!(e, Error::Gpu { .. }), "{e}");
    // Loading onto the lost device is refused, not a model that cannot run.
    match Model::from_file(gpu.clone(), &fixture_model("tiny")) {
        Err(Error::Gpu { reason, .. }) => assert!(reason.contains("lost"), "{reason}"),
        Err(e) => panic!("unexpected error {e}"),
        Ok(_) => panic!("a model loaded onto a lost device"),
    }
    // Recreate without restarting the process.
    let fresh = Model::from_file(Gpu::new().unwrap(), &fixture_model("tiny")).unwrap();
    let out = fresh.sample(&case.request()).unwrap();
    assert!(max_abs_diff(&out.x0, &case.expected["x0"].data) < 1e-4);
}

#[test]
fn same_seed_same_bits_across_processes() {
    let dir = scratch("determinism");
    let model = dir.join("tiny.safetensors");
    let bin = env!("CARGO_BIN_EXE_scoreflow");
    let st = std::process::Command::new(bin)
        .args(["convert", "beso"])
        .arg(fixtures().join("beso/tiny"))
        .arg("-o")
        .arg(&model)
        .status()
        .unwrap();
    assert!(st.success());
    // Only obs and goal: x_init and noise come from the seed.
    let case = cases()
        .into_iter()
        .find(|c| c.name == "tiny_ddim_exp3")
        .unwrap();
    let mut t = std::collections::BTreeMap::new();
    for k in ["obs", "goal"] {
        t.insert(k.to_string(), case.input[k].clone());
    }
    let input = dir.join("in.safetensors");
    std::fs::write(
        &input,
        scoreflow::weights::safetensors_bytes(&t, None).unwrap(),
    )
    .unwrap();
    let outs: Vec<Vec<u8>> = (0..2)
        .map(|i| {
            let out = dir.join(format!("out{i}.safetensors"));
            let st = std::process::Command::new(bin)
                .arg("sample")
                .arg(&model)
                .arg("--input")
                .arg(&input)
                .arg("--output")
                .arg(&out)
                .args(["--sampler", "euler_ancestral", "--seed", "42"])
                .status()
                .unwrap();
            assert!(st.success());
            std::fs::read(&out).unwrap()
        })
        .collect();
    assert_eq!(outs[0], outs[1]);
}

#[test]
fn gl_calls_from_two_threads_take_turns() {
    // wgpu's GL backend panics when a thread waits over 6 s for its context
    // lock during another thread's submit; Gpu::serial makes API calls take
    // turns there. This exercises the path (short calls) where GL exists.
    let Ok(gpu) = Gpu::with_adapter(Some("Gl")) else {
        eprintln!("no GL adapter: skipped");
        return;
    };
    assert!(gpu.serial().is_some(), "{}", gpu.adapter);
    let case = cases()
        .into_iter()
        .find(|c| c.name == "tiny_ddim_exp3")
        .unwrap();
    let model = Model::from_file(gpu.clone(), &fixture_model("tiny")).unwrap();
    let want = model.sample(&case.request()).unwrap().x0;
    std::thread::scope(|s| {
        let a = s.spawn(|| model.sample(&case.request()).unwrap().x0);
        let b = s.spawn(|| {
            let m2 = Model::from_file(gpu.clone(), &fixture_model("tiny")).unwrap();
            m2.sample(&case.request()).unwrap().x0
        });
        assert_eq!(a.join().unwrap(), want);
        assert_eq!(b.join().unwrap(), want);
    });
    // Vulkan (or any other backend) does not serialise.
    if let Ok(vk) = Gpu::with_adapter(Some("Vulkan")) {
        assert!(vk.serial().is_none());
    }
}

/// Calls long enough that a timed wait would time out, on several threads
/// at once, bitwise equal to one call alone. wgpu-core 30 asserts in
/// Device::maintain when another thread triages submissions beside a
/// timed-out wait (gfx-rs/wgpu#9958; seen once in the full suite), so waits
/// off GL run to completion; the race is narrow, and this guard did not
/// reproduce it on demand even with 1 ms waits.
#[test]
fn long_calls_on_several_threads_wait_without_tripping_wgpu() {
    let case = cases()
        .into_iter()
        .find(|c| c.name == "tiny_ddim_exp3")
        .unwrap();
    let model = Arc::new(load_model("tiny"));
    let (o, g, mut st) = request(&case, 8, "heun", 5);
    st.steps = Some(80);
    let expected = bits(&sample(&model, &o, &g, 8, &st).unwrap());
    std::thread::scope(|scope| {
        for _ in 0..4 {
            let (model, o, g, st, expected) = (&model, &o, &g, &st, &expected);
            scope.spawn(move || {
                for _ in 0..4 {
                    assert_eq!(&bits(&sample(model, o, g, 8, st).unwrap()), expected);
                }
            });
        }
    });
}
