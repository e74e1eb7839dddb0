//! Long fuzz runs: `cargo run --release --example fuzz -- TARGET [EXECS] [SECONDS] [SEED]`
//! (TARGET: model_file, request, cd_request, torch_zip, hydra_config, or `init` to write
//! the generated seeds into fuzz/corpus). Mutates the corpus, catches
//! panics, flags executions over 10 s as hangs, saves findings to
//! fuzz/crashes/, and prints one JSON line of counts.

use scoreflow::fuzz::{self, Mutator};
use scoreflow::{Gpu, Model};
use std::path::Path;
use std::time::{Duration, Instant};

fn small_beso() -> Vec<u8> {
    let cfg = scoreflow::model::beso_gpt::BesoGptConfig {
        obs_dim: 3,
        action_dim: 2,
        embed_dim: 8,
        n_layers: 1,
        n_heads: 2,
        obs_seq_len: 2,
        goal_seq_len: 1,
        linear_output: true,
    };
    let (meta, tensors) = scoreflow::model::beso_gpt::random_model(&cfg, 3);
    scoreflow::weights::model_bytes(&meta, &tensors).unwrap()
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let target = args.first().map(String::as_str).unwrap_or("model_file");
    let corpus = Path::new("fuzz/corpus");
    if target == "init" {
        std::fs::write(
            corpus.join("model_file/small_beso.safetensors"),
            small_beso(),
        )
        .unwrap();
        return;
    }
    let execs: u64 = args
        .get(1)
        .and_then(|v| v.parse().ok())
        .unwrap_or(1_000_000);
    let seconds: f64 = args.get(2).and_then(|v| v.parse().ok()).unwrap_or(1800.0);
    let seeds: Vec<Vec<u8>> = std::fs::read_dir(corpus.join(target))
        .unwrap_or_else(|e| panic!("fuzz/corpus/{target}: {e}"))
        .map(|e| std::fs::read(e.unwrap().path()).unwrap())
        .collect();
    let gpu = Gpu::new().expect("a GPU adapter");
    let model = Model::open(
        gpu.clone(),
        corpus.join("model_file/small_beso.safetensors"),
    )
    .unwrap();
    let cd_models = fuzz::cd_models(&gpu);
    std::panic::set_hook(Box::new(|_| {}));
    let seed: u64 = args.get(3).and_then(|v| v.parse().ok()).unwrap_or(0x5EED);
    let mut m = Mutator::new(seed);
    let (mut n, mut crashes, mut hangs, mut slowest) = (0u64, 0u64, 0u64, Duration::ZERO);
    let mut accepted = 0u64;
    let start = Instant::now();
    while n < execs && start.elapsed().as_secs_f64() < seconds {
        let seed = &seeds[(m.next_u64() % seeds.len() as u64) as usize];
        let input = m.mutate(seed);
        let t0 = Instant::now();
        let r = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| match target {
            "model_file" => fuzz::model_file(&gpu, &input),
            "request" => {
                if fuzz::request(&model, &input) {
                    accepted += 1;
                }
            }
            "cd_request" => {
                if fuzz::cd_request(&cd_models, &input) {
                    accepted += 1;
                }
            }
            "torch_zip" => fuzz::torch_zip(&input),
            "hydra_config" => fuzz::hydra_config(&input),
            other => panic!("unknown target {other}"),
        }));
        let dt = t0.elapsed();
        slowest = slowest.max(dt);
        if r.is_err() || dt > Duration::from_secs(10) {
            if r.is_err() {
                crashes += 1
            } else {
                hangs += 1
            }
            std::fs::create_dir_all("fuzz/crashes").unwrap();
            std::fs::write(format!("fuzz/crashes/{target}-{n}"), &input).unwrap();
        }
        n += 1;
    }
    println!(
        "{{\"target\":\"{target}\",\"executions\":{n},\"seconds\":{:.1},\"crashes\":{crashes},\"hangs\":{hangs},\"slowest_s\":{:.4},\"accepted\":{accepted}}}",
        start.elapsed().as_secs_f64(),
        slowest.as_secs_f64()
    );
}
