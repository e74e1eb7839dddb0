//! `ChunkPolicy`, DiffusionPolicy's receding-horizon loop (upstream
//! MultiStepWrapper + `actions[:, To-1 : To-1+Ta]`), against the same loop
//! written out from upstream's rules with `CleanDiffuser::sample` calls,
//! bit for bit: window padding after a reset (2 and 5 frames), one shared
//! call for the environments due at a tick, staggered resets, a
//! single-action model; and the errors, a failed sample call included,
//! which leave the policy as it was.

mod common;
use common::*;
use scoreflow::cd::policy::{ChunkPolicy, ChunkSettings, Chunking};
use scoreflow::{CdNormalizer, CdRequest, CleanDiffuser, Error};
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
/// as the policy keys its calls. The executed span is upstream's
/// `actions[:, To-1 : To-1+Ta]` (position 0 for a single action).
struct Reference {
    windows: Vec<VecDeque<Vec<f32>>>,
    queues: Vec<VecDeque<Vec<f32>>>,
    calls: u64,
}

impl Reference {
    fn step(
        &mut self,
        m: &CleanDiffuser,
        (to, ta): (usize, usize),
        s: &ChunkSettings,
        obs: &[Vec<f32>],
    ) -> Vec<f32> {
        for (w, o) in self.windows.iter_mut().zip(obs) {
            if w.is_empty() {
                // stack_last_n_obs: the first observation fills the window.
                w.extend((0..to).map(|_| o.clone()));
            } else {
                w.pop_front();
                w.push_back(o.clone());
            }
        }
        let shape = m.cfg.backbone.sample_shape();
        let first = if shape.len() == 2 && shape[0] > 1 {
            to - 1
        } else {
            0
        };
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
                self.queues[e] = (first..first + ta)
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
    let single = m.cfg.backbone.sample_shape().len() == 1;
    assert_eq!(
        chunking.first_action,
        if single { 0 } else { obs_steps - 1 }
    );
    // Legacy DDPM runs all its levels and refuses another step count.
    let legacy = m.cfg.diffusion.class == scoreflow::cd::SdeClass::Ddpm;
    let settings = ChunkSettings {
        steps: (!legacy).then_some(2),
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
        let want = reference.step(&m, (obs_steps, action_steps), &settings, &frames);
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
fn dit_with_one_frame_executes_the_whole_horizon() {
    // To = 1 (one frame of 10), Ta = 10 from position 0: calls at ticks 0
    // and 10 (all), 4 (env 1, reset).
    let calls = run_against_reference("dp_pusht_dit", 1, 10, &[(4, 1)]);
    assert_eq!(calls, 3);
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
fn dit_with_five_frames_pads_a_new_window() {
    // The DiT's 10 condition values as 5 frames of 2, Ta = 3 from position
    // 4: partial windows ([o0 x 4, o1], ...) are sampled after each reset.
    // Env 1 is due at ticks 0, 3, 6, 9; env 0 (reset at 2) at 0, 2, 5, 8,
    // 11; env 2 (reset at 7) at 0, 3, 6, 7, 10: one call per tick in the union.
    let calls = run_against_reference("dp_pusht_dit", 5, 3, &[(2, 0), (7, 2)]);
    assert_eq!(calls, 10);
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
    let span = |first_action, action_steps| Chunking {
        first_action,
        action_steps,
        ..ok
    };
    let e = err(new(2, span(1, 10)));
    assert!(
        e.contains("action_steps") && e.contains("1 to 9 actions from position 1"),
        "{e}"
    );
    assert!(err(new(2, span(1, 0))).contains("action_steps"));
    let e = err(new(2, span(10, 1)));
    assert!(
        e.contains("first_action") && e.contains("horizon of 10"),
        "{e}"
    );
    let with = |settings| ChunkPolicy::new(m.clone(), 2, ok, settings);
    let e = err(with(ChunkSettings {
        steps: Some(0),
        ..Default::default()
    }));
    assert!(e.contains("steps"), "{e}");
    let e = err(with(ChunkSettings {
        w_cfg: Some(f32::NAN),
        ..Default::default()
    }));
    assert!(e.contains("w_cfg"), "{e}");
    let other = |name: &str, to| {
        let model = preset(name);
        let c = Chunking::diffusion_policy(&model, to, 1);
        err(ChunkPolicy::new(model, 1, c, s()))
    };
    // The DiT's condition is 10 values: 3 frames do not divide it.
    let e = other("dp_pusht_dit", 3);
    assert!(e.contains("divisor") && e.contains("10"), "{e}");
    // A planner's actions come from its inverse dynamics.
    assert!(other("dd_hopper", 1).contains("planner"));
    assert!(other("diffuser_hopper", 1).contains("unconditional"));

    let settings = ChunkSettings::default();
    let mut p = ChunkPolicy::new(m.clone(), 2, ok, settings.clone()).unwrap();
    let mut twin = ChunkPolicy::new(m.clone(), 2, ok, settings).unwrap();
    let dim = p.obs_dim();
    assert_eq!(dim, 5);
    let tick = |t: usize| [obs_at(t, 0, dim), obs_at(t, 1, dim)].concat();
    assert_eq!(p.act(&tick(0)).unwrap(), twin.act(&tick(0)).unwrap());
    let e = err(p.act(&tick(1)[..dim]));
    assert!(
        e.contains("obs") && e.contains("expected [n_envs=2, obs_dim=5] = 10"),
        "{e}"
    );
    let mut nan = tick(1);
    nan[7] = f32::NAN;
    let e = err(p.act(&nan));
    assert!(e.contains("flat index 7"), "{e}");
    assert!(err(p.reset(2)).contains("below 2"));
    assert!(err(p.queued(5)).contains("below 2"));
    // The failed steps left the windows, queues and call count as they were.
    assert_eq!((p.calls(), p.queued(0).unwrap()), (1, 7));
    for t in 1..8 {
        assert_eq!(
            p.act(&tick(t)).unwrap(),
            twin.act(&tick(t)).unwrap(),
            "tick {t}"
        );
    }
    // So does a sample call that fails (the queues ran out at tick 8).
    assert_eq!(p.queued(0).unwrap(), 0);
    p.settings.w_cfg = Some(f32::NAN);
    assert!(err(p.act(&tick(8))).contains("w_cfg"));
    p.settings.w_cfg = None;
    assert_eq!((p.calls(), p.queued(1).unwrap()), (1, 0));
    for t in 8..18 {
        assert_eq!(
            p.act(&tick(t)).unwrap(),
            twin.act(&tick(t)).unwrap(),
            "tick {t}"
        );
    }
}

/// With upstream's normalisers the policy takes observations and gives
/// actions in environment units: the same actions as a model-space policy
/// fed `(x - mean) / std` (a std of 0 taken as 1) and unnormalised by
/// `(y + 1) / 2 * range + min` (upstream's formulas written out here), and
/// a normalised observation past the model-space bound is refused by name.
#[test]
fn normalisers_map_environment_units_bitwise() {
    let m = preset("dp_pusht_transformer");
    let chunking = Chunking::diffusion_policy(&m, 2, 3);
    let settings = ChunkSettings {
        seed: 5,
        ..Default::default()
    };
    let mut plain = ChunkPolicy::new(m.clone(), 2, chunking, settings.clone()).unwrap();
    let (o, a) = (plain.obs_dim(), plain.action_dim());
    let mean: Vec<f32> = (0..o).map(|i| i as f32 * 3.0 - 10.0).collect();
    let mut std: Vec<f32> = (0..o).map(|i| 0.5 + i as f32 * 0.25).collect();
    std[1] = 0.0;
    let (lo, hi): (Vec<f32>, Vec<f32>) = (0..a).map(|i| (-2.0 - i as f32, 5.0 + i as f32)).unzip();
    let mut scaled = ChunkPolicy::new(m.clone(), 2, chunking, settings)
        .unwrap()
        .with_normalizers(
            CdNormalizer::gaussian(mean.clone(), std.clone()).unwrap(),
            CdNormalizer::min_max(lo.clone(), hi.clone()).unwrap(),
        )
        .unwrap();
    for tick in 0..5 {
        let env: Vec<f32> = (0..2)
            .flat_map(|e| obs_at(tick, e, o))
            .enumerate()
            .map(|(i, v)| v * 40.0 + mean[i % o])
            .collect();
        let model_space: Vec<f32> = (env.iter().enumerate())
            .map(|(i, &v)| {
                let s = if std[i % o] == 0.0 { 1.0 } else { std[i % o] };
                (v - mean[i % o]) / s
            })
            .collect();
        // Clipped to [-1, 1] first: the default with a min-max action side.
        let want: Vec<f32> = (plain.act(&model_space).unwrap().iter().enumerate())
            .map(|(i, &y)| (y.clamp(-1.0, 1.0) + 1.0) / 2.0 * (hi[i % a] - lo[i % a]) + lo[i % a])
            .collect();
        assert_eq!(scaled.act(&env).unwrap(), want, "tick {tick}");
    }
    // Dimensions must be the model's.
    let e = err(
        ChunkPolicy::new(m.clone(), 2, chunking, ChunkSettings::default())
            .unwrap()
            .with_normalizers(
                CdNormalizer::Empty,
                CdNormalizer::min_max(vec![0.0], vec![1.0]).unwrap(),
            ),
    );
    assert_has(
        &e,
        &["action normalizer", "1 dimensions", &format!("model's {a}")],
    );
    // A value the std blows past the bound: refused, the policy unchanged.
    let mut tiny = std.clone();
    tiny[0] = 1e-30;
    let mut p = ChunkPolicy::new(m, 1, chunking, ChunkSettings::default())
        .unwrap()
        .with_normalizers(
            CdNormalizer::gaussian(mean.clone(), tiny).unwrap(),
            CdNormalizer::Empty,
        )
        .unwrap();
    let mut obs = mean.clone();
    obs[0] += 1.0;
    let e = err(p.act(&obs));
    assert_has(&e, &["`obs`", "flat index 0", "once normalised"]);
    assert_eq!((p.calls(), p.queued(0).unwrap()), (0, 0));
    assert_eq!(p.act(&mean).unwrap().len(), a);
}

/// DiffusionBC's pipelines clip the sampled actions to [-1, 1] before
/// unnormalising (their DDPM has no bounds): so does a policy with a
/// min-max action normaliser, unless told not to.
#[test]
fn min_max_actions_are_clipped_to_the_data_range_as_upstream() {
    let m = preset("dbc_kitchen_pearce");
    let chunking = Chunking::diffusion_policy(&m, 2, 1);
    let policy = |clip: Option<bool>| {
        let p = ChunkPolicy::new(m.clone(), 6, chunking, ChunkSettings::default())
            .unwrap()
            .with_normalizers(
                CdNormalizer::Empty,
                CdNormalizer::min_max(vec![0.0; 9], vec![10.0; 9]).unwrap(),
            )
            .unwrap();
        match clip {
            Some(c) => p.with_action_clip(c),
            None => p,
        }
    };
    let o = policy(None).obs_dim();
    // Observations far outside the training range push samples past +-1.
    let obs: Vec<f32> = (0..6)
        .flat_map(|e| obs_at(3, e, o))
        .map(|v| v * 200.0)
        .collect();
    let (mut clipped, mut raw) = (policy(None), policy(Some(false)));
    assert!(clipped.clips_actions() && !raw.clips_actions());
    assert!(policy(Some(true)).clips_actions());
    let (c, r) = (clipped.act(&obs).unwrap(), raw.act(&obs).unwrap());
    assert!(c.iter().all(|v| (0.0..=10.0).contains(v)), "{c:?}");
    assert!(
        r.iter().any(|v| !(0.0..=10.0).contains(v)),
        "nothing to clip: {r:?}"
    );
    for (c, r) in c.iter().zip(&r) {
        assert_eq!(*c, r.clamp(0.0, 10.0));
    }
}

/// IDQL's pipeline in the loop: each due environment's condition repeated
/// `candidates` times in one call, the critic's pick executed. Against the
/// same steps written out (one `sample` call keyed as the policy keys it,
/// `Critic::select` with the policy's draws), bit for bit, over a reset.
#[test]
fn critic_ranks_the_candidates_of_an_idql_policy() {
    use scoreflow::cd::critic::{Critic, CriticKind};
    use scoreflow::cd::policy::ranking_uniforms;
    let dir = fixtures().join("cleandiffuser/idql_small");
    let (meta, tensors) =
        scoreflow::convert::cd::convert_cleandiffuser(&dir, &Default::default()).unwrap();
    let bytes = scoreflow::weights::model_bytes(&meta, &tensors).unwrap();
    let file = scoreflow::weights::ModelFile::from_bytes("idql".into(), &bytes).unwrap();
    let m = Arc::new(CleanDiffuser::from_file(gpu(), &file).unwrap());
    let (cond, act) = (m.cfg.backbone.cond_dim(), m.cfg.backbone.per());
    let critic =
        Arc::new(Critic::open(dir.join("critic.safetensors"), CriticKind::Iql, cond, act).unwrap());
    let chunking = Chunking::diffusion_policy(&m, 1, 1);
    let settings = ChunkSettings {
        seed: 3,
        ..Default::default()
    };
    let (n_envs, candidates, temp) = (3, 5, 10.0);
    let mut policy = ChunkPolicy::new(m.clone(), n_envs, chunking, settings.clone())
        .unwrap()
        .with_critic(critic.clone(), candidates, temp)
        .unwrap();
    let mut picked_other_than_first = false;
    for tick in 0..4 {
        if tick == 2 {
            policy.reset(1).unwrap();
        }
        let obs: Vec<f32> = (0..n_envs).flat_map(|e| obs_at(tick, e, cond)).collect();
        let got = policy.act(&obs).unwrap();
        // Every environment is due every tick (one action per sample).
        let repeated: Vec<f32> = (obs.chunks_exact(cond))
            .flat_map(|c| std::iter::repeat_n(c, candidates).flatten().copied())
            .collect();
        let call = tick as u64;
        let out = m
            .sample(&CdRequest {
                condition: &repeated,
                n: n_envs * candidates,
                seed: scoreflow::policy::call_seed(settings.seed, call),
                ..Default::default()
            })
            .unwrap();
        let uniform = ranking_uniforms(settings.seed, call, n_envs);
        let sel = critic
            .select(&obs, &out.x0, candidates, temp, &uniform)
            .unwrap();
        assert_eq!(got, sel.action, "tick {tick}");
        picked_other_than_first |= sel.selected.iter().any(|&k| k != 0);
    }
    assert_eq!(policy.calls(), 4);
    // The draws pick more than the first candidate, so the ranking is exercised.
    assert!(picked_other_than_first);
    // A horizon model, or a critic of other sizes, is refused by name.
    let dp = preset("dp_pusht_transformer");
    let e = err(ChunkPolicy::new(
        dp.clone(),
        1,
        Chunking::diffusion_policy(&dp, 2, 8),
        ChunkSettings::default(),
    )
    .unwrap()
    .with_critic(critic.clone(), 4, 1.0));
    assert_has(&e, &["single-action model"]);
    let pearce = preset("dbc_kitchen_pearce");
    let e = err(ChunkPolicy::new(
        pearce.clone(),
        1,
        Chunking::diffusion_policy(&pearce, 2, 1),
        ChunkSettings::default(),
    )
    .unwrap()
    .with_critic(critic.clone(), 4, 1.0));
    assert_has(&e, &["`critic`", &format!("obs of {cond}")]);
    let e = err(
        ChunkPolicy::new(m.clone(), 1, chunking, ChunkSettings::default())
            .unwrap()
            .with_critic(critic, 0, 1.0),
    );
    assert_has(&e, &["`candidates`", "is 0"]);
    // IDQL's condition is one observation: a window of 2 is refused.
    let two = Chunking {
        obs_steps: 2,
        ..chunking
    };
    let e = err(ChunkPolicy::new(m, 1, two, ChunkSettings::default()));
    assert_has(&e, &["`obs_steps`", "To = 1"]);
}

/// `convert cleandiffuser --normalizer stats.json` carries the pipeline's
/// normalisers in the model file, and a ChunkPolicy on that file applies
/// them by default: the same actions as the plain file's policy given the
/// same normalisers by hand. Widths that are not the model's, a planner
/// and a file with no statistics are refused by convert.
#[test]
fn a_model_file_carries_its_normalisers() {
    let dir = scratch("cd-policy-normalizer-file");
    let src = fixtures().join("cleandiffuser/idql_small");
    let stats = dir.join("stats.json");
    // idql_small: obs 4 -> act 2.
    std::fs::write(
        &stats,
        r#"{"obs_mean": [0.5, -1, 2, 0], "obs_std": [2, 0.5, 1, 0],
            "action_min": [-2, 0], "action_max": [2, 5]}"#,
    )
    .unwrap();
    let convert = |src: &std::path::Path, out: &std::path::Path, stats: &std::path::Path| {
        let mut cmd = scoreflow();
        cmd.args(["convert", "cleandiffuser"])
            .arg(src)
            .arg("-o")
            .arg(out);
        cmd.arg("--normalizer").arg(stats);
        cmd
    };
    let with = dir.join("with.safetensors");
    run_ok(&mut convert(&src, &with, &stats));
    let plain = dir.join("plain.safetensors");
    convert_cli("cleandiffuser", &src, &plain);
    let info: serde_json::Value =
        serde_json::from_str(&run_ok(scoreflow().arg("info").arg(&with))).unwrap();
    assert_eq!(
        info["normalizer"],
        serde_json::json!({"obs": "gaussian (4 dims)", "action": "min_max (2 dims)"})
    );
    let m = Arc::new(CleanDiffuser::open(gpu(), &with).unwrap());
    let obs_n = CdNormalizer::from_file(&stats, "obs").unwrap();
    let act_n = CdNormalizer::from_file(&stats, "action").unwrap();
    assert_eq!((&m.obs_normalizer, &m.action_normalizer), (&obs_n, &act_n));
    let p = Arc::new(CleanDiffuser::open(gpu(), &plain).unwrap());
    assert_eq!(p.obs_normalizer, CdNormalizer::Empty);
    let chunking = Chunking::diffusion_policy(&m, 1, 1);
    let mut a = ChunkPolicy::new(m, 2, chunking, ChunkSettings::default()).unwrap();
    let mut b = ChunkPolicy::new(p, 2, chunking, ChunkSettings::default())
        .unwrap()
        .with_normalizers(obs_n, act_n)
        .unwrap();
    for tick in 0..3 {
        let obs: Vec<f32> = (0..2).flat_map(|e| obs_at(tick, e, 4)).collect();
        assert_eq!(a.act(&obs).unwrap(), b.act(&obs).unwrap(), "tick {tick}");
    }
    for (text, want) in [
        (
            r#"{"action_min": [0, 0, 0], "action_max": [1, 1, 1]}"#,
            "normalizer.action_* has 3 values per row: expected the model's 2",
        ),
        (
            r#"{"obs_mean": [0, 0, 0], "obs_std": [1, 1, 1]}"#,
            "has 3 values: expected model.json's obs_dim = 4",
        ),
        (r#"{"dataset": "hopper"}"#, "has no obs_mean/obs_std"),
    ] {
        std::fs::write(&stats, text).unwrap();
        let e = run_err(&mut convert(&src, &dir.join("bad.safetensors"), &stats));
        assert!(e.contains(want), "{e}");
        assert!(!dir.join("bad.safetensors").exists());
    }
    std::fs::write(
        &stats,
        r#"{"obs_mean": [0, 0, 0, 0, 0], "obs_std": [1, 1, 1, 1, 1]}"#,
    )
    .unwrap();
    let e = run_err(&mut convert(
        &fixtures().join("cleandiffuser/dd_small"),
        &dir.join("planner.safetensors"),
        &stats,
    ));
    assert!(e.contains("planner"), "{e}");
    // A flattened window (dp_dit_small: To 2 x obs 4 as one condition of 8):
    // the frame width is model.json's obs_dim, and the error names the file.
    std::fs::write(&stats, r#"{"obs_mean": [0, 0, 0], "obs_std": [1, 1, 1]}"#).unwrap();
    let e = run_err(&mut convert(
        &fixtures().join("cleandiffuser/dp_dit_small"),
        &dir.join("dit.safetensors"),
        &stats,
    ));
    assert!(
        e.contains("model.json's obs_dim = 4") && e.contains("stats.json"),
        "{e}"
    );
}
