//! `ChunkPolicy`, DiffusionPolicy's receding-horizon loop (upstream
//! MultiStepWrapper + `actions[:, To-1 : To-1+Ta]`), against the same loop
//! written out with `CleanDiffuser::sample` calls: window padding after a
//! reset, one shared call for the environments due at a tick, staggered
//! resets, single-action models, and the errors.

mod common;
use common::*;
use scoreflow::cd::policy::{ChunkPolicy, ChunkSettings, Chunking};
use scoreflow::{CdRequest, CleanDiffuser, Error};
use std::collections::VecDeque;
use std::sync::Arc;

fn preset(name: &str) -> Arc<CleanDiffuser> {
    let (meta, tensors) = scoreflow::cd::presets::random_model(name, 4).unwrap();
    let bytes = scoreflow::weights::model_bytes(&meta, &tensors).unwrap();
    let file = scoreflow::weights::ModelFile::from_bytes(name.into(), &bytes).unwrap();
    Arc::new(CleanDiffuser::from_file(gpu(), &file).unwrap())
}

fn obs_at(tick: usize, env: usize, dim: usize) -> Vec<f32> {
    (0..dim)
        .map(|i| ((tick * 7 + env * 3 + i) as f32 * 0.37).sin())
        .collect()
}

/// The loop as upstream runs it, one environment's window and queue at a
/// time, sampling the due environments (in index order) in one call keyed
/// as the policy keys its calls.
struct Reference {
    windows: Vec<VecDeque<Vec<f32>>>,
    queues: Vec<VecDeque<Vec<f32>>>,
    calls: u64,
}

impl Reference {
    fn step(
        &mut self,
        m: &CleanDiffuser,
        c: Chunking,
        s: &ChunkSettings,
        obs: &[Vec<f32>],
    ) -> Vec<f32> {
        for (w, o) in self.windows.iter_mut().zip(obs) {
            if w.is_empty() {
                // stack_last_n_obs: the first observation fills the window.
                w.extend((0..c.obs_steps).map(|_| o.clone()));
            } else {
                w.pop_front();
                w.push_back(o.clone());
            }
        }
        let due: Vec<usize> = (0..obs.len())
            .filter(|&e| self.queues[e].is_empty())
            .collect();
        if !due.is_empty() {
            let cond: Vec<f32> = due
                .iter()
                .flat_map(|&e| self.windows[e].iter().flatten().copied())
                .collect();
            let out = m
                .sample(&CdRequest {
                    condition: &cond,
                    n: due.len(),
                    steps: s.steps,
                    seed: scoreflow::policy::call_seed(s.seed, self.calls),
                    ..Default::default()
                })
                .unwrap();
            self.calls += 1;
            let per = m.cfg.backbone.per();
            let a = *m.cfg.backbone.sample_shape().last().unwrap();
            for (k, &e) in due.iter().enumerate() {
                let horizon = &out.x0[k * per..(k + 1) * per];
                self.queues[e] = (c.first_action..c.first_action + c.action_steps)
                    .map(|j| horizon[j * a..(j + 1) * a].to_vec())
                    .collect();
            }
        }
        self.queues
            .iter_mut()
            .flat_map(|q| q.pop_front().unwrap())
            .collect()
    }
}

fn run_against_reference(
    name: &str,
    obs_steps: usize,
    action_steps: usize,
    resets: &[(usize, usize)],
) -> u64 {
    let m = preset(name);
    let n_envs = 3;
    let chunking = Chunking::diffusion_policy(&m, obs_steps, action_steps);
    let settings = ChunkSettings {
        steps: Some(2),
        seed: 9,
        ..Default::default()
    };
    let mut policy = ChunkPolicy::new(m.clone(), n_envs, chunking, settings.clone()).unwrap();
    let dim = policy.obs_dim();
    let mut reference = Reference {
        windows: vec![VecDeque::new(); n_envs],
        queues: vec![VecDeque::new(); n_envs],
        calls: 0,
    };
    for tick in 0..12 {
        for &(at, env) in resets {
            if at == tick {
                policy.reset(env).unwrap();
                reference.windows[env].clear();
                reference.queues[env].clear();
            }
        }
        let frames: Vec<Vec<f32>> = (0..n_envs).map(|e| obs_at(tick, e, dim)).collect();
        let flat: Vec<f32> = frames.concat();
        let got = policy.act(&flat).unwrap();
        let want = reference.step(&m, chunking, &settings, &frames);
        assert_eq!(got, want, "{name}, tick {tick}");
        assert!(got.iter().all(|v| v.is_finite()));
        for e in 0..n_envs {
            assert_eq!(policy.queued(e).unwrap(), reference.queues[e].len());
        }
    }
    assert_eq!(policy.calls(), reference.calls);
    policy.calls()
}

#[test]
fn chitransformer_horizon_with_staggered_resets() {
    // Ta = 4 from horizon position To - 1 = 1. Calls at ticks 0 and 4 (all
    // three), 5 (env 2, reset), 6 (env 0, reset), 8 (env 1), 9 (env 2) and
    // 10 (env 0).
    let calls = run_against_reference("dp_pusht_transformer", 2, 4, &[(5, 2), (6, 0)]);
    assert_eq!(calls, 7);
}

#[test]
fn dit_with_a_flattened_window() {
    // Calls at ticks 0 (all), 3 (env 1, reset), 8 (envs 0 and 2), 11 (env 1).
    let calls = run_against_reference("dp_pusht_dit", 2, 8, &[(3, 1)]);
    assert_eq!(calls, 4);
}

#[test]
fn single_action_model_samples_every_tick() {
    let m = preset("dbc_kitchen_pearce");
    let c = Chunking::diffusion_policy(&m, 2, 1);
    assert_eq!(c.first_action, 0);
    assert_eq!(
        run_against_reference("dbc_kitchen_pearce", 2, 1, &[(4, 1)]),
        12
    );
}

fn err(r: scoreflow::Result<impl Sized>) -> String {
    match r {
        Err(e @ (Error::BadInput { .. } | Error::BadOption { .. })) => e.to_string(),
        Err(e) => panic!("unexpected error kind: {e}"),
        Ok(_) => panic!("accepted"),
    }
}

#[test]
fn errors_name_what_was_wrong_and_change_nothing() {
    let m = preset("dp_pusht_transformer");
    let ok = Chunking::diffusion_policy(&m, 2, 8);
    let s = ChunkSettings::default;
    let new = |n, c| ChunkPolicy::new(m.clone(), n, c, s());
    assert!(err(new(0, ok)).contains("n_envs"));
    let e = err(new(2, Chunking { obs_steps: 3, ..ok }));
    assert!(e.contains("obs_steps") && e.contains("To = 2"), "{e}");
    let e = err(new(
        2,
        Chunking {
            action_steps: 10,
            ..ok
        },
    ));
    assert!(e.contains("action_steps") && e.contains("1..11"), "{e}");
    assert!(err(new(
        2,
        Chunking {
            action_steps: 0,
            ..ok
        }
    ))
    .contains("action_steps"));
    let bad_steps = ChunkSettings {
        steps: Some(0),
        ..Default::default()
    };
    assert!(err(ChunkPolicy::new(m.clone(), 2, ok, bad_steps)).contains("steps"));
    // The DiT's condition is 10 values: 3 frames do not divide it.
    let dit = preset("dp_pusht_dit");
    let e = err(ChunkPolicy::new(
        dit.clone(),
        1,
        Chunking::diffusion_policy(&dit, 3, 1),
        s(),
    ));
    assert!(e.contains("divisor") && e.contains("10"), "{e}");
    // A planner's actions come from its inverse dynamics.
    let dd = preset("dd_hopper");
    let e = err(ChunkPolicy::new(
        dd.clone(),
        1,
        Chunking::diffusion_policy(&dd, 1, 1),
        s(),
    ));
    assert!(e.contains("planner"), "{e}");

    let settings = ChunkSettings {
        steps: Some(2),
        ..Default::default()
    };
    let mut p = ChunkPolicy::new(m.clone(), 2, ok, settings.clone()).unwrap();
    let mut twin = ChunkPolicy::new(m.clone(), 2, ok, settings).unwrap();
    let dim = p.obs_dim();
    assert_eq!(dim, 5);
    let good: Vec<f32> = [obs_at(0, 0, dim), obs_at(0, 1, dim)].concat();
    assert_eq!(p.act(&good).unwrap(), twin.act(&good).unwrap());
    let e = err(p.act(&good[..dim]));
    assert!(
        e.contains("obs") && e.contains("expected [n_envs=2, obs_dim=5] = 10"),
        "{e}"
    );
    let mut nan = good.clone();
    nan[7] = f32::NAN;
    let e = err(p.act(&nan));
    assert!(e.contains("flat index 7"), "{e}");
    assert!(err(p.reset(2)).contains("below 2"));
    assert!(err(p.queued(5)).contains("below 2"));
    // The failed steps left the windows, queues and call count as they were.
    assert_eq!(p.calls(), 1);
    assert_eq!(p.queued(0).unwrap(), 7);
    for tick in 1..10 {
        let o: Vec<f32> = [obs_at(tick, 0, dim), obs_at(tick, 1, dim)].concat();
        assert_eq!(p.act(&o).unwrap(), twin.act(&o).unwrap(), "tick {tick}");
    }
}
