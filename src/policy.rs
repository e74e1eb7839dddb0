//! Normalisation between environment units and model space, as upstream
//! BESO's scalers do it (`scaler_class.py`), and action clipping.

use crate::error::{Error, Result};
use crate::weights::ModelFile;

#[derive(Clone, Debug, PartialEq)]
pub enum Scale {
    /// Upstream `Scaler` with scale_data false: values pass unchanged.
    Identity,
    /// `Scaler`, scale_data true: outputs `y * (std + 1e-12) + mean`.
    Standard { mean: Vec<f32>, std: Vec<f32> },
    /// `MinMaxScaler`, scale_data true: outputs `(y + 1) / 2 * (max - min) + min`.
    MinMax { min: Vec<f32>, max: Vec<f32> },
}

/// `Err` naming the caller's value (at flat index `at + i` of input `name`)
/// when scaling took it past the engine's model-space bound: a dimension
/// whose std is (near) 0 multiplies any departure from its mean by 1e12.
fn past_model_space(
    name: &str,
    given: &[f32],
    scaled: &[f32],
    at: usize,
    norm: &Normalizer,
) -> Result<()> {
    let bound = crate::error::MAX_INPUT;
    let Some(i) = scaled
        .iter()
        .position(|x| !x.is_finite() || x.abs() > bound)
    else {
        return Ok(());
    };
    let std = norm.obs.as_ref().map(|(_, std)| {
        format!(
            " (normalizer.obs_std[{}] = {})",
            i % std.len(),
            std[i % std.len()]
        )
    });
    Err(Error::input(
        name,
        format!(
            "value at flat index {} ({}) becomes {} once the normaliser scales it{}: expected \
             values whose model-space form is within +-{bound:e}",
            at + i,
            crate::error::show(given[i]),
            crate::error::show(scaled[i]),
            std.unwrap_or_default()
        ),
    ))
}

/// Most environments one [`Policy`] steps (one batch row each): beyond it
/// the per-environment histories alone would take gigabytes.
pub const MAX_ENVS: usize = 1 << 20;

#[derive(Clone, Debug)]
pub struct Normalizer {
    /// Observation statistics (inputs are `(x - mean) / (std + 1e-12)`), if scaled.
    pub obs: Option<(Vec<f32>, Vec<f32>)>,
    pub action: Scale,
    /// Model-space clamp bounds (upstream `clip_action`), if known.
    pub clip: Option<(Vec<f32>, Vec<f32>)>,
    pub goal_zero_dims: Vec<usize>,
    pub obs_dim: usize,
    pub action_dim: usize,
}

impl Normalizer {
    pub fn from_file(file: &ModelFile, obs_dim: usize, action_dim: usize) -> Result<Self> {
        let get = |name: &str, len: usize| -> Result<Option<Vec<f32>>> {
            match file.tensors.get(&format!("normalizer.{name}")) {
                None => Ok(None),
                Some(t) if t.data.len() == len => Ok(Some(t.data.clone())),
                Some(t) => Err(Error::Tensors {
                    path: file.path.clone(),
                    problems: vec![format!(
                        "tensor `normalizer.{name}` has shape {:?}, expected [{len}]",
                        t.shape
                    )],
                }),
            }
        };
        let need = |name: &str, len: usize| -> Result<Vec<f32>> {
            get(name, len)?.ok_or_else(|| Error::Tensors {
                path: file.path.clone(),
                problems: vec![format!(
                    "missing tensor `normalizer.{name}` (shape [{len}]) required by normalizer kind {:?}",
                    file.meta.normalizer.kind
                )],
            })
        };
        let kind = file.meta.normalizer.kind.as_str();
        let (obs, action) = match kind {
            "identity" => (None, Scale::Identity),
            "standard" => (
                Some((need("obs_mean", obs_dim)?, need("obs_std", obs_dim)?)),
                Scale::Standard {
                    mean: need("action_mean", action_dim)?,
                    std: need("action_std", action_dim)?,
                },
            ),
            "minmax" => (
                Some((need("obs_mean", obs_dim)?, need("obs_std", obs_dim)?)),
                Scale::MinMax {
                    min: need("action_min", action_dim)?,
                    max: need("action_max", action_dim)?,
                },
            ),
            other => {
                return Err(Error::BadMetadata {
                    path: file.path.clone(),
                    reason: format!(
                        "normalizer kind {other:?}: expected identity, standard or minmax"
                    ),
                })
            }
        };
        let clip = match (get("clip_low", action_dim)?, get("clip_high", action_dim)?) {
            (Some(lo), Some(hi)) => Some((lo, hi)),
            (None, None) => None,
            _ => {
                return Err(Error::Tensors {
                    path: file.path.clone(),
                    problems: vec![
                        "normalizer.clip_low and normalizer.clip_high must come together".into(),
                    ],
                })
            }
        };
        // What convert refuses in a normaliser file, so a file edited (or
        // written by another tool) afterwards cannot scale by them either.
        let mut bad = Vec::new();
        let mut stds: Vec<(&str, &Vec<f32>)> = Vec::new();
        if let Some((_, std)) = &obs {
            stds.push(("obs_std", std));
        }
        if let Scale::Standard { std, .. } = &action {
            stds.push(("action_std", std));
        }
        for (name, std) in stds {
            if let Some(i) = std.iter().position(|&s| s < 0.0) {
                bad.push(format!(
                    "`normalizer.{name}`[{i}] is {}: a standard deviation cannot be negative",
                    std[i]
                ));
            } else if std.iter().all(|&s| s == 0.0) {
                bad.push(format!(
                    "`normalizer.{name}` is 0 in every dimension: no data has that spread"
                ));
            }
        }
        let ordered = |lo_name: &str, lo: &[f32], hi_name: &str, hi: &[f32], strict: bool| {
            let i = (0..lo.len()).find(|&i| lo[i] > hi[i] || (strict && lo[i] == hi[i]))?;
            Some(format!(
                "`normalizer.{lo_name}`[{i}] ({}) is not below `normalizer.{hi_name}`[{i}] ({}): \
                 expected min {} max",
                lo[i],
                hi[i],
                if strict { "<" } else { "<=" }
            ))
        };
        if let Scale::MinMax { min, max } = &action {
            // MinMaxScaler divides by max - min.
            bad.extend(ordered("action_min", min, "action_max", max, true));
        }
        if let Some((lo, hi)) = &clip {
            bad.extend(ordered("clip_low", lo, "clip_high", hi, false));
        }
        if !bad.is_empty() {
            return Err(Error::Tensors {
                path: file.path.clone(),
                problems: bad,
            });
        }
        if let Some(&d) = file
            .meta
            .normalizer
            .goal_zero_dims
            .iter()
            .find(|&&d| d >= obs_dim)
        {
            return Err(Error::BadMetadata {
                path: file.path.clone(),
                reason: format!("goal_zero_dims has {d}, beyond the goal size {obs_dim}"),
            });
        }
        Ok(Normalizer {
            obs,
            action,
            clip,
            goal_zero_dims: file.meta.normalizer.goal_zero_dims.clone(),
            obs_dim,
            action_dim,
        })
    }

    /// Environment observation (or goal) to model space, into a new vector.
    pub fn scale_obs(&self, x: &[f32]) -> Vec<f32> {
        match &self.obs {
            None => x.to_vec(),
            Some((mean, std)) => {
                let s = mean.len();
                x.iter()
                    .enumerate()
                    .map(|(i, v)| (v - mean[i % s]) / (std[i % s] + 1e-12))
                    .collect()
            }
        }
    }

    /// A goal to model space: scaled, then upstream's zeroed dimensions.
    pub fn scale_goal(&self, g: &[f32]) -> Vec<f32> {
        let mut out = self.scale_obs(g);
        let s = self.obs_dim;
        for (i, v) in out.iter_mut().enumerate() {
            if self.goal_zero_dims.contains(&(i % s)) {
                *v = 0.0;
            }
        }
        out
    }

    /// Clamps a model-space action in place (upstream `clip_action`).
    pub fn clip(&self, a: &mut [f32]) {
        if let Some((lo, hi)) = &self.clip {
            for (i, v) in a.iter_mut().enumerate() {
                let k = i % self.action_dim;
                *v = v.max(lo[k]).min(hi[k]);
            }
        }
    }

    /// A clipped model-space action to environment units.
    pub fn action_out(&self, a: &[f32]) -> Vec<f32> {
        let n = self.action_dim;
        a.iter()
            .enumerate()
            .map(|(i, &y)| match &self.action {
                Scale::Identity => y,
                Scale::Standard { mean, std } => y * (std[i % n] + 1e-12) + mean[i % n],
                Scale::MinMax { min, max } => {
                    (y - -1.0) / (1.0 - -1.0) * (max[i % n] - min[i % n]) + min[i % n]
                }
            })
            .collect()
    }

    /// The last window position of x0 [B, t, A], clipped and mapped out: [B, A].
    pub fn actions(&self, x0: &[f32], batch: usize, t: usize) -> Result<Vec<f32>> {
        let n = self.action_dim;
        if t == 0 || t.checked_mul(n).and_then(|tn| batch.checked_mul(tn)) != Some(x0.len()) {
            return Err(Error::input(
                "x0",
                format!(
                    "has {} values: expected [batch={batch}, t={t}, action_dim={n}] with t >= 1",
                    x0.len()
                ),
            ));
        }
        let mut last = Vec::with_capacity(batch * n);
        for b in 0..batch {
            let at = (b * t + t - 1) * n;
            last.extend_from_slice(&x0[at..at + n]);
        }
        self.clip(&mut last);
        Ok(self.action_out(&last))
    }
}

/// Upstream BESO's `predict` for many environments at once: per-environment
/// observation window and action history, the normaliser on the way in and
/// out, and one sample call per step for all environments, however their
/// resets are staggered (the network is causal; otherwise one call per
/// history length in use).
#[derive(Clone)]
pub struct Policy {
    model: std::sync::Arc<crate::engine::Model>,
    pub settings: crate::engine::Settings,
    envs: Vec<History>,
    /// Sample calls made so far. Each call keys its GPU step noise by its
    /// own seed, so the stochastic samplers draw fresh noise every tick, as
    /// upstream's `randn_like` inside the sampler loop does.
    calls: u64,
}

#[derive(Clone, Default)]
struct History {
    /// Scaled observations, at most T (upstream `obs_context`).
    obs: std::collections::VecDeque<Vec<f32>>,
    /// Clipped model-space actions, at most T - 1 (upstream `action_context`).
    actions: std::collections::VecDeque<Vec<f32>>,
}

impl Policy {
    pub fn new(
        model: std::sync::Arc<crate::engine::Model>,
        n_envs: usize,
        settings: crate::engine::Settings,
    ) -> Result<Self> {
        if n_envs == 0 || n_envs > MAX_ENVS {
            return Err(Error::input(
                "n_envs",
                format!("is {n_envs}: expected 1 to {MAX_ENVS} environments"),
            ));
        }
        // The policy keeps an observation history per environment; a model
        // that takes no observations has nothing to keep (sample it directly).
        if model.dims().obs_dim == 0 {
            return Err(Error::input(
                "model",
                "takes no observations (obs_dim 0): a Policy conditions on each environment's \
                 observation history; sample an unconditional model with Model::sample",
            ));
        }
        // Bad settings fail here, not at the first step.
        model.resolve(&settings)?;
        Ok(Policy {
            model,
            settings,
            envs: vec![History::default(); n_envs],
            calls: 0,
        })
    }

    pub fn model(&self) -> &std::sync::Arc<crate::engine::Model> {
        &self.model
    }

    pub fn n_envs(&self) -> usize {
        self.envs.len()
    }

    /// Clears one environment's history (upstream `agent.reset()`).
    pub fn reset(&mut self, env: usize) -> Result<()> {
        let n = self.envs.len();
        let h = self.envs.get_mut(env).ok_or_else(|| {
            Error::input(
                "env",
                format!("is {env}: expected an environment index below {n}"),
            )
        })?;
        *h = History::default();
        Ok(())
    }

    /// One action per environment, in environment units. `obs` is
    /// [n_envs, S] and `goal` [n_envs, G, S], both in environment units.
    pub fn act(&mut self, obs: &[f32], goal: &[f32]) -> Result<Vec<f32>> {
        let a = self.model.dims().action_dim;
        // Keyed by the seed and the call count, as the GPU step noise is: a
        // changed `settings.seed` takes effect at once, and a failed step
        // (which makes no call) draws the same again.
        let mut noise = NoiseStream::new(call_seed(self.settings.seed, self.calls) ^ HOST_NOISE);
        let x_new: Vec<f32> = (0..self.envs.len() * a).map(|_| noise.normal()).collect();
        self.act_with_noise(obs, goal, &x_new)
    }

    /// As [`act`](Self::act), with the fresh standard-normal draw for each
    /// environment's new action given ([n_envs, A]; upstream's
    /// `randn(1, 1, A)` before the sigma_max scaling).
    pub fn act_with_noise(&mut self, obs: &[f32], goal: &[f32], x_new: &[f32]) -> Result<Vec<f32>> {
        let c = self.model.dims();
        let (n, s, a, g) = (self.envs.len(), c.obs_dim, c.action_dim, c.goal_seq_len);
        for (name, v, want) in [
            ("obs", obs, n * s),
            ("goal", goal, n * g * s),
            ("x_new", x_new, n * a),
        ] {
            if v.len() != want {
                return Err(Error::input(
                    name,
                    format!(
                        "has {} values: expected {want} for {n} environments",
                        v.len()
                    ),
                ));
            }
            if let Some(i) = v.iter().position(|x| !x.is_finite()) {
                return Err(Error::input(
                    name,
                    format!(
                        "value at flat index {i} is {}: expected finite numbers",
                        crate::error::show(v[i])
                    ),
                ));
            }
        }
        // Bad settings first (a public field the caller may have edited),
        // so a bad sigma_max is not blamed on the draws it scales.
        self.model.resolve(&self.settings)?;
        let sigma_max = self
            .settings
            .sigma_max
            .unwrap_or(self.model.meta.diffusion.sigma_max);
        // The draw enters the sampler as x_new * sigma_max: judged here, by
        // the caller's name and index, not as the window the policy builds.
        let bound = crate::error::MAX_INPUT;
        let past = |v: &f32| {
            let x = v * sigma_max;
            !x.is_finite() || x.abs() > bound
        };
        if let Some(i) = x_new.iter().position(past) {
            return Err(Error::input(
                "x_new",
                format!(
                    "value at flat index {i} ({}) becomes {} once scaled by sigma_max = {}: \
                     expected standard-normal draws, within +-{bound:e} once scaled",
                    crate::error::show(x_new[i]),
                    crate::error::show(x_new[i] * sigma_max),
                    crate::error::show(sigma_max)
                ),
            ));
        }
        // The step works on a copy of the histories, kept only if every
        // sample call succeeds: an error leaves the policy unchanged.
        let mut envs = self.envs.clone();
        let norm = &self.model.normalizer;
        for (e, h) in envs.iter_mut().enumerate() {
            if h.obs.len() == c.obs_seq_len {
                h.obs.pop_front();
            }
            let scaled = norm.scale_obs(&obs[e * s..(e + 1) * s]);
            past_model_space("obs", &obs[e * s..(e + 1) * s], &scaled, e * s, norm)?;
            h.obs.push_back(scaled);
        }
        let scaled_goal = norm.scale_goal(goal);
        past_model_space("goal", goal, &scaled_goal, 0, norm)?;
        let mut out = vec![0.0; n * a];
        // One sample call per history length in use; with a causal network
        // (BESO's GPT) one call for all, at the longest: a shorter history
        // is the prefix of that window (zeros after it), and its action is
        // read at its own last position. Environments that reset at
        // different ticks then still share one call and one plan.
        let mut calls = self.calls;
        let mut lengths: Vec<usize> = envs.iter().map(|h| h.obs.len()).collect();
        lengths.sort_unstable();
        lengths.dedup();
        let causal = self.model.net.causal();
        if causal {
            lengths = vec![*lengths.last().expect("n_envs >= 1")];
        }
        for t in lengths {
            let members: Vec<usize> = (0..n)
                .filter(|&e| envs[e].obs.len() == t || causal)
                .collect();
            let mut o = Vec::with_capacity(members.len() * t * s);
            let mut gl = Vec::with_capacity(members.len() * g * s);
            let mut x = Vec::with_capacity(members.len() * t * a);
            for &e in &members {
                let h = &envs[e];
                let pad = t - h.obs.len();
                h.obs.iter().for_each(|v| o.extend_from_slice(v));
                o.resize(o.len() + pad * s, 0.0);
                gl.extend_from_slice(&scaled_goal[e * g * s..(e + 1) * g * s]);
                // Previous clipped actions, then fresh noise at sigma_max.
                h.actions.iter().for_each(|v| x.extend_from_slice(v));
                x.extend(x_new[e * a..(e + 1) * a].iter().map(|v| v * sigma_max));
                x.resize(x.len() + pad * a, 0.0);
            }
            let res = self.model.sample(&crate::engine::SampleRequest {
                obs: &o,
                goal: &gl,
                batch: members.len(),
                x_init: Some(&x),
                step_noise: None,
                settings: crate::engine::Settings {
                    seed: call_seed(self.settings.seed, calls),
                    ..self.settings.clone()
                },
            })?;
            calls += 1;
            for (k, &e) in members.iter().enumerate() {
                let at = (k * t + envs[e].obs.len() - 1) * a;
                let mut act = res.x0[at..at + a].to_vec();
                norm.clip(&mut act);
                out[e * a..(e + 1) * a].copy_from_slice(&norm.action_out(&act));
                let h = &mut envs[e];
                if h.actions.len() == c.obs_seq_len - 1 {
                    h.actions.pop_front();
                }
                if c.obs_seq_len > 1 {
                    h.actions.push_back(act);
                }
            }
        }
        self.envs = envs;
        self.calls = calls;
        Ok(out)
    }
}

/// Keeps [`Policy::act`]'s host draws apart from the GPU stream of the
/// same call seed.
const HOST_NOISE: u64 = 0x0A5C_1F7E_5EED_0001;

/// The GPU-noise seed of a policy's `call`-th sample call (SplitMix64 of
/// the two): distinct per call, reproducible from the policy's seed.
pub fn call_seed(seed: u64, call: u64) -> u64 {
    let mut z = seed ^ call.wrapping_mul(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Host-side standard normals for the policy's fresh action noise
/// (SplitMix64 + Box-Muller): reproducible from the seed.
#[derive(Clone, Debug)]
pub struct NoiseStream {
    state: u64,
    spare: Option<f32>,
}

impl NoiseStream {
    pub fn new(seed: u64) -> Self {
        NoiseStream {
            state: seed ^ 0x5DEE_CE66_D1CE_4E5B,
            spare: None,
        }
    }

    fn next_u64(&mut self) -> u64 {
        self.state = self.state.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.state;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in [-1, 1).
    pub fn uniform(&mut self) -> f32 {
        ((self.next_u64() >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
    }

    pub fn normal(&mut self) -> f32 {
        if let Some(v) = self.spare.take() {
            return v;
        }
        let u1 = ((self.next_u64() >> 11) as f64 + 1.0) / (1u64 << 53) as f64;
        let u2 = (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64;
        let r = (-2.0 * u1.ln()).sqrt();
        let th = std::f64::consts::TAU * u2;
        self.spare = Some((r * th.sin()) as f32);
        (r * th.cos()) as f32
    }
}

impl std::fmt::Debug for Policy {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Policy")
            .field("model", &self.model)
            .field("settings", &self.settings)
            .field("n_envs", &self.envs.len())
            .field("calls", &self.calls)
            .finish_non_exhaustive()
    }
}
