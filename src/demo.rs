//! `scoreflow demo`: the bundled policy drives the point-mass task
//! (`sim.rs`), many episodes batched into one sample call per step.

use crate::engine::{Model, Settings};
use crate::error::Result;
use crate::policy::{NoiseStream, Policy};
use crate::sim::{self, Mode, PointMass, Trajectory};
use glam::Vec2;
use std::sync::Arc;
use std::time::Instant;

pub struct DemoReport {
    pub episodes: usize,
    pub successes: usize,
    pub left: usize,
    pub right: usize,
    pub none: usize,
    /// Calls and actions timed in `seconds`: those after the first
    /// `warmup_calls`, whose history lengths are new (each builds its
    /// shape's buffers and, on a cold shader cache, compiles kernels).
    pub policy_calls: usize,
    pub actions: usize,
    pub seconds: f64,
    pub warmup_calls: usize,
    pub warmup_seconds: f64,
    pub trajectories: Vec<Trajectory>,
}

impl DemoReport {
    pub fn success_rate(&self) -> f64 {
        self.successes as f64 / self.episodes as f64
    }

    pub fn json(&self, adapter: &str, settings: &Settings) -> serde_json::Value {
        let f = |n: usize| n as f64 / self.episodes as f64;
        serde_json::json!({
            "episodes": self.episodes,
            "success_rate": self.success_rate(),
            "mode_fractions": {"left": f(self.left), "right": f(self.right), "none": f(self.none)},
            "seconds_per_action": self.seconds / self.actions.max(1) as f64,
            "seconds_per_call": self.seconds / self.policy_calls.max(1) as f64,
            "policy_calls": self.policy_calls,
            "warmup_calls": self.warmup_calls,
            "warmup_seconds": self.warmup_seconds,
            "adapter": adapter,
            "sampler": settings.sampler,
            "steps": settings.steps,
            "guidance": settings.guidance,
            "seed": settings.seed,
        })
    }
}

/// Runs `episodes` episodes in lockstep: episode i heads for goal i % 4 from
/// a seeded start jitter; all of them share one policy call per step.
pub fn run(
    model: Arc<Model>,
    episodes: usize,
    settings: Settings,
    progress: bool,
) -> Result<DemoReport> {
    // Checked before the environments are allocated (Policy::new checks too).
    if episodes == 0 || episodes > crate::policy::MAX_ENVS {
        return Err(crate::Error::input(
            "episodes",
            format!(
                "is {episodes}: expected 1 to {} (one batch row each)",
                crate::policy::MAX_ENVS
            ),
        ));
    }
    // The point mass observes 4 values, takes 2 and has one goal state.
    let d = model.dims();
    if (d.obs_dim, d.action_dim, d.goal_seq_len) != (sim::OBS_DIM, sim::ACTION_DIM, 1) {
        return Err(crate::Error::input(
            "model",
            format!(
                "has obs_dim {}, action_dim {} and goal_seq_len {}: the demo's point mass \
                 needs a BESO policy with {}, {} and 1 (such as weights/demo.safetensors)",
                d.obs_dim,
                d.action_dim,
                d.goal_seq_len,
                sim::OBS_DIM,
                sim::ACTION_DIM
            ),
        ));
    }
    let mut jitter = NoiseStream::new(settings.seed.wrapping_add(1));
    let mut envs: Vec<PointMass> = (0..episodes)
        .map(|i| {
            let j = Vec2::new(jitter.uniform(), jitter.uniform()) * sim::START_JITTER;
            PointMass::new(i % sim::GOALS.len(), j)
        })
        .collect::<Result<_>>()?;
    let mut policy = Policy::new(model, episodes, settings)?;
    let goal: Vec<f32> = envs.iter().flat_map(|e| e.goal_state()).collect();
    let mut paths: Vec<Vec<Vec2>> = envs.iter().map(|e| vec![e.pos]).collect();
    let bar = progress.then(|| {
        let b = indicatif::ProgressBar::new(sim::MAX_STEPS as u64);
        b.set_style(
            indicatif::ProgressStyle::with_template("{bar:40} {pos}/{len} steps, {msg}")
                .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
        );
        b
    });
    // Every environment starts together, so the first obs_seq_len ticks
    // each see a new history length.
    let warmup = policy.model().dims().obs_seq_len;
    let (mut seconds, mut calls, mut warmup_seconds) = (0.0, 0, 0.0);
    for step in 0..sim::MAX_STEPS {
        if envs.iter().all(|e| e.done()) {
            break;
        }
        let obs: Vec<f32> = envs.iter().flat_map(|e| e.obs()).collect();
        let t0 = Instant::now();
        let actions = policy.act(&obs, &goal)?;
        if step < warmup {
            warmup_seconds += t0.elapsed().as_secs_f64();
        } else {
            seconds += t0.elapsed().as_secs_f64();
            calls += 1;
        }
        for (i, env) in envs.iter_mut().enumerate() {
            if !env.done() {
                env.step([actions[2 * i], actions[2 * i + 1]]);
                paths[i].push(env.pos);
            }
        }
        if let Some(b) = &bar {
            let done = envs.iter().filter(|e| e.success).count();
            b.set_position(step as u64 + 1);
            b.set_message(format!("{done}/{episodes} at their goal"));
        }
    }
    if let Some(b) = bar {
        b.finish_and_clear();
    }
    let count = |m: Mode| envs.iter().filter(|e| e.mode == m).count();
    Ok(DemoReport {
        episodes,
        successes: envs.iter().filter(|e| e.success).count(),
        left: count(Mode::Left),
        right: count(Mode::Right),
        none: count(Mode::None),
        policy_calls: calls,
        actions: calls * episodes,
        seconds,
        warmup_calls: warmup,
        warmup_seconds,
        trajectories: envs
            .iter()
            .zip(paths)
            .map(|(e, p)| (p, e.success, e.mode))
            .collect(),
    })
}

/// The picture of a run's trajectories.
pub fn svg(report: &DemoReport) -> String {
    sim::trajectories_svg(
        &report.trajectories,
        &sim::GOALS,
        (sim::OBSTACLE_CENTER, sim::OBSTACLE_RADIUS),
    )
}
