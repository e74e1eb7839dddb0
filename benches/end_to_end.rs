//! End-to-end sample-call latency and throughput at the published BESO
//! sizes, one JSON line per setting (the fields of `scoreflow bench`).
//!
//! cargo bench --bench end_to_end
//! SCOREFLOW_BENCH_BATCHES=1,8,64,256,1024,4096 SCOREFLOW_BENCH_MODELS=kitchen cargo bench --bench end_to_end

use scoreflow::bench::{bench, BenchSetting};
use scoreflow::model::beso_gpt::{preset, random_model};
use scoreflow::weights::{model_bytes, ModelFile};
use scoreflow::{Gpu, Model};

fn list(var: &str, default: &str) -> Vec<String> {
    std::env::var(var)
        .unwrap_or_else(|_| default.into())
        .split(',')
        .map(|s| s.trim().to_string())
        .collect()
}

fn main() {
    let gpu = Gpu::new().expect("a GPU adapter");
    eprintln!("adapter: {}", gpu.adapter);
    for name in list("SCOREFLOW_BENCH_MODELS", "kitchen,block_push") {
        let cfg = preset(&name).unwrap_or_else(|| panic!("unknown preset {name}"));
        let (meta, tensors) = random_model(&cfg, 0);
        let bytes = model_bytes(&meta, &tensors).unwrap();
        let file = ModelFile::from_bytes(name.clone().into(), &bytes).unwrap();
        let model = Model::from_file(gpu.clone(), &file).unwrap();
        for batch in list("SCOREFLOW_BENCH_BATCHES", "1,8,64") {
            for guidance in [1.0, 1.25] {
                let s = BenchSetting {
                    batch: batch.parse().unwrap(),
                    guidance,
                    sampler: "ddim".into(),
                    steps: 3,
                };
                println!("{}", bench(&model, &name, &s, 2, 5, 200, 2.0).unwrap());
            }
        }
    }
}
