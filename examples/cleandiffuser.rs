//! A CleanDiffuser model (IDQL/DQL MLP, DiT1d, ChiUNet1d, ChiTransformer,
//! PearceMlp or JannerUNet1d) from the Rust API: load once, sample a batch
//! of plans or actions per tick.
//!
//! scoreflow synth dp_pusht_transformer -o /tmp/dp.safetensors
//! cargo run --release --example cleandiffuser -- /tmp/dp.safetensors

use scoreflow::cd::{CdRequest, CleanDiffuser};
use scoreflow::Gpu;

fn main() -> scoreflow::Result<()> {
    let Some(path) = std::env::args().nth(1) else {
        eprintln!("usage: cleandiffuser MODEL.safetensors (e.g. from `scoreflow synth dp_pusht_transformer -o M`)");
        std::process::exit(2);
    };
    let model = CleanDiffuser::open(Gpu::new()?, &path)?;
    let bc = &model.cfg.backbone;
    let n = 4;
    // Model-space conditions [n, cond] (observations, returns, ...).
    let condition: Vec<f32> = (0..n * bc.cond_dim())
        .map(|i| (i as f32 * 0.1).sin())
        .collect();
    for tick in 0..3 {
        let t = std::time::Instant::now();
        let out = model.sample(&CdRequest {
            condition: &condition,
            n,
            seed: tick,
            ..Default::default() // the file's solver, steps, guidance, temperature
        })?;
        println!(
            "tick {tick}: x0 [{n}, {:?}], first values {:?}, {:.1} ms, {} network evaluations in {} submit",
            bc.sample_shape(),
            &out.x0[..2.min(out.x0.len())],
            t.elapsed().as_secs_f64() * 1e3,
            out.stats.evals,
            out.stats.submits
        );
    }
    Ok(())
}
