//! An app's control loop: every tick, ask the policy for one action per
//! environment and step the environments with it.
//!
//! cargo run --release --example control_loop

use scoreflow::policy::Policy;
use scoreflow::sim::{PointMass, GOALS, MAX_STEPS};
use scoreflow::{Gpu, Model, Settings};
use std::sync::Arc;

fn main() -> scoreflow::Result<()> {
    let model = Arc::new(Model::open(Gpu::new()?, "weights/demo.safetensors")?);
    let n = GOALS.len();
    let mut envs: Vec<PointMass> = (0..n)
        .map(|g| PointMass::new(g, glam::Vec2::ZERO))
        .collect::<scoreflow::Result<_>>()?;
    let goal: Vec<f32> = envs.iter().flat_map(|e| e.goal_state()).collect();
    let mut policy = Policy::new(
        model,
        n,
        Settings {
            seed: 1,
            ..Default::default()
        },
    )?;
    for tick in 0..MAX_STEPS {
        let obs: Vec<f32> = envs.iter().flat_map(|e| e.obs()).collect();
        let actions = policy.act(&obs, &goal)?; // one sample call for all environments
        for (i, env) in envs.iter_mut().enumerate() {
            if !env.done() {
                env.step([actions[2 * i], actions[2 * i + 1]]);
            }
        }
        if envs.iter().all(|e| e.done()) {
            println!("all done after {} ticks", tick + 1);
            break;
        }
    }
    for (i, e) in envs.iter().enumerate() {
        println!("goal {i}: success {} via {}", e.success, e.mode.name());
    }
    Ok(())
}
