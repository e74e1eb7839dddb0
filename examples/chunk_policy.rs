//! DiffusionPolicy's receding-horizon loop from the Rust API: a
//! CleanDiffuser action-horizon model steps several environments, sampling
//! each one's next `Ta` actions when its queue runs out (upstream
//! MultiStepWrapper + `actions[:, To-1 : To-1+Ta]`), in environment units
//! through upstream's min-max normalisers (PushT: positions in 0..512).
//!
//! scoreflow synth dp_pusht_transformer -o /tmp/dp.safetensors
//! cargo run --release --example chunk_policy -- /tmp/dp.safetensors

use scoreflow::{CdNormalizer, ChunkPolicy, ChunkSettings, Chunking, CleanDiffuser, Gpu};
use std::sync::Arc;

fn main() -> scoreflow::Result<()> {
    let Some(path) = std::env::args().nth(1) else {
        eprintln!("usage: chunk_policy MODEL.safetensors (e.g. from `scoreflow synth dp_pusht_transformer -o M`)");
        std::process::exit(2);
    };
    let model = Arc::new(CleanDiffuser::open(Gpu::new()?, &path)?);
    // To = 2 observation frames, Ta = 8 actions per sample (upstream pusht).
    let chunking = Chunking::diffusion_policy(&model, 2, 8);
    let policy = ChunkPolicy::new(model, 4, chunking, ChunkSettings::default())?;
    let (n, o, a) = (policy.n_envs(), policy.obs_dim(), policy.action_dim());
    // The data set's statistics (upstream recomputes them at start; export
    // them with the weights). Here: every coordinate spans 0..512.
    let mut policy = policy.with_normalizers(
        CdNormalizer::min_max(vec![0.0; o], vec![512.0; o])?,
        CdNormalizer::min_max(vec![0.0; a], vec![512.0; a])?,
    )?;
    for tick in 0..12 {
        // Observations [n_envs, obs_dim] from the environments, in their units.
        let obs: Vec<f32> = (0..n * o)
            .map(|i| 256.0 + 200.0 * ((tick * 31 + i) as f32 * 0.1).sin())
            .collect();
        let t = std::time::Instant::now();
        let actions = policy.act(&obs)?;
        println!(
            "tick {tick:2}: action of env 0 {:?}, {} sample calls so far, {:.1} ms",
            &actions[..a],
            policy.calls(),
            t.elapsed().as_secs_f64() * 1e3
        );
        if tick == 5 {
            policy.reset(1)?; // env 1's episode ended: it is sampled alone next tick
        }
    }
    Ok(())
}
