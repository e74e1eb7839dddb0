//! CI's share of fuzzing: every committed corpus input and a few thousand
//! fresh mutations of each, per target; any panic fails the test.

mod common;
use scoreflow::fuzz::{self, Mutator};
use std::path::Path;

fn corpus(target: &str) -> Vec<Vec<u8>> {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("fuzz/corpus")
        .join(target);
    let mut v: Vec<Vec<u8>> = std::fs::read_dir(&dir)
        .unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
        .map(|e| std::fs::read(e.unwrap().path()).unwrap())
        .collect();
    assert!(!v.is_empty(), "empty corpus {}", dir.display());
    v.sort();
    v
}

fn replay(target: &str, mutations: usize, mut run: impl FnMut(&[u8])) {
    let seeds = corpus(target);
    for s in &seeds {
        run(s);
    }
    let mut m = Mutator::new(target.len() as u64);
    for i in 0..mutations {
        run(&m.mutate(&seeds[i % seeds.len()]));
    }
}

#[test]
fn model_file_target() {
    let gpu = common::gpu();
    let mut accepted = 0;
    replay("model_file", 3000, |d| {
        accepted += fuzz::model_file(&gpu, d) as usize
    });
    // The valid seeds at least load.
    assert!(accepted > 0, "no model file loaded");
}

#[test]
fn request_target() {
    let dir =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("fuzz/corpus/model_file/small_beso.safetensors");
    let model = scoreflow::Model::open(common::gpu(), dir).unwrap();
    let mut accepted = 0;
    replay("request", 1500, |d| {
        accepted += fuzz::request(&model, d) as usize
    });
    // Most decoded requests are valid, so the GPU path is exercised.
    assert!(accepted > 300, "only {accepted} requests were accepted");
}

#[test]
fn cd_request_target() {
    let models = fuzz::cd_models(&common::gpu());
    let mut accepted = 0;
    replay("cd_request", 600, |d| {
        accepted += fuzz::cd_request(&models, d) as usize
    });
    // Enough decoded requests are valid that every process's GPU path runs.
    assert!(accepted > 100, "only {accepted} requests were accepted");
}

#[test]
fn torch_zip_target() {
    let mut accepted = 0;
    replay("torch_zip", 5000, |d| {
        accepted += fuzz::torch_zip(d) as usize
    });
    assert!(accepted > 0, "no checkpoint read");
}

#[test]
fn hydra_config_target() {
    let mut accepted = 0;
    replay("hydra_config", 5000, |d| {
        accepted += fuzz::hydra_config(d) as usize
    });
    assert!(accepted > 0, "no config parsed");
}
