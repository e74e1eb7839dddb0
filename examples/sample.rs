//! Load a model once, sample many times: what an app's control loop does.
//!
//! cargo run --release --example sample -- weights/demo.safetensors

use scoreflow::{Gpu, Model, SampleRequest, Settings};

fn main() -> scoreflow::Result<()> {
    let path = std::env::args()
        .nth(1)
        .unwrap_or_else(|| "weights/demo.safetensors".into());
    let gpu = Gpu::new()?; // SCOREFLOW_ADAPTER picks an adapter by index or name
    println!("adapter: {}", gpu.adapter);
    let model = Model::open(gpu, &path)?;
    let c = model.dims();
    let batch = 8;
    // Model-space observations [B, T, S] and goals [B, G, S].
    let obs = vec![0.1f32; batch * c.obs_seq_len * c.obs_dim];
    let goal = vec![0.5f32; batch * c.goal_seq_len * c.obs_dim];
    for tick in 0..5 {
        let out = model.sample(&SampleRequest {
            obs: &obs,
            goal: &goal,
            batch,
            x_init: None, // drawn on the GPU from the seed
            step_noise: None,
            settings: Settings {
                sampler: Some("ddim".into()),
                steps: Some(3),
                guidance: Some(1.0),
                seed: tick,
                ..Default::default()
            },
        })?;
        println!(
            "tick {tick}: first action {:?} ({} dispatches, {} submit)",
            &out.actions[..c.action_dim],
            out.stats.dispatches,
            out.stats.submits
        );
    }
    Ok(())
}
