//! DiffusionPolicy's control loop for CleanDiffuser models: upstream's
//! `MultiStepWrapper` around a `dp_*` pipeline, for many environments at
//! once. Each environment keeps its last `obs_steps` (To) observations;
//! when its queue of actions is empty it is sampled, and positions
//! `first_action .. first_action + action_steps` of the sampled horizon
//! (upstream `actions[:, To-1 : To-1+Ta]`) are queued, one executed per
//! tick. All environments due at a tick share one sample call, however
//! their resets are staggered (an environment's GPU noise is keyed by its
//! row in that call, so its draws depend on which others are due with it).
//! Values are in environment units where the policy has upstream's dataset
//! normalisers (the model file's, from `convert --normalizer`, or
//! [`ChunkPolicy::with_normalizers`]), else in model space: upstream
//! normalises observations and unnormalises actions outside the model.

use super::critic::Critic;
use super::normalizer::CdNormalizer;
use super::{CdRequest, CleanDiffuser, Solver, StepSchedule};
use crate::error::{show, Error, Result, MAX_INPUT};
use std::sync::Arc;

/// Sampling settings of a [`ChunkPolicy`]'s calls; `None` takes the model
/// file's (or the config's temperature), as [`CdRequest`] does.
/// `diffusion_x` has no file default: DiffusionBC's pipeline runs 8.
#[derive(Clone, Debug, Default)]
pub struct ChunkSettings {
    pub solver: Option<Solver>,
    pub steps: Option<usize>,
    pub step_schedule: Option<StepSchedule>,
    pub temperature: Option<f32>,
    pub w_cfg: Option<f32>,
    pub diffusion_x: usize,
    /// Keys every call's GPU noise (with the call's index).
    pub seed: u64,
}

impl ChunkSettings {
    /// The sample request of the policy's `call`-th call.
    fn request<'a>(&self, condition: &'a [f32], n: usize, call: u64) -> CdRequest<'a> {
        CdRequest {
            condition,
            n,
            solver: self.solver,
            steps: self.steps,
            step_schedule: self.step_schedule,
            temperature: self.temperature,
            w_cfg: self.w_cfg,
            diffusion_x: self.diffusion_x,
            seed: crate::policy::call_seed(self.seed, call),
            ..Default::default()
        }
    }
}

/// How a sample becomes actions.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Chunking {
    /// Observation frames per condition (To).
    pub obs_steps: usize,
    /// Horizon position of the first executed action (upstream To - 1).
    pub first_action: usize,
    /// Actions executed per sample (Ta).
    pub action_steps: usize,
}

impl Chunking {
    /// Upstream DiffusionPolicy's rule: `actions[To-1 : To-1+Ta]` of a
    /// horizon; a single action (PearceMlp, the MLPs, a horizon of 1) is
    /// executed as it is.
    pub fn diffusion_policy(model: &CleanDiffuser, obs_steps: usize, action_steps: usize) -> Self {
        let horizon = matches!(model.cfg.backbone.sample_shape()[..], [h, _] if h > 1);
        Chunking {
            obs_steps,
            first_action: if horizon {
                obs_steps.saturating_sub(1)
            } else {
                0
            },
            action_steps,
        }
    }
}

/// Most values the windows and queues of one policy hold (1 GiB).
pub const MAX_STATE: usize = 1 << 28;

#[derive(Clone)]
pub struct ChunkPolicy {
    model: Arc<CleanDiffuser>,
    pub settings: ChunkSettings,
    chunking: Chunking,
    obs_dim: usize,
    action_dim: usize,
    /// [n_envs, To, obs_dim]: each environment's last To observations,
    /// oldest first.
    windows: Vec<f32>,
    /// Whether an environment's window holds observations (false after a reset).
    started: Vec<bool>,
    /// [n_envs, Ta, A]: each environment's sampled actions, of which
    /// `next[e]..Ta` are not executed yet.
    queues: Vec<f32>,
    next: Vec<usize>,
    /// Sample calls made so far (each keys its GPU noise by its index).
    calls: u64,
    /// Environment units to model space and back (default: none).
    obs_normalizer: CdNormalizer,
    action_normalizer: CdNormalizer,
    /// [`ChunkPolicy::with_action_clip`]'s choice; None: clip where the
    /// action normaliser is min-max.
    action_clip: Option<bool>,
    ranking: Option<Ranking>,
}

/// IDQL's and DQL's candidate ranking (their pipelines' inference): each
/// due environment samples `candidates` actions from its repeated
/// condition, and the critic picks one ([`Critic::select`]: softmax of the
/// scores times `weight_temperature`, an inverse-CDF draw).
#[derive(Clone)]
struct Ranking {
    critic: Arc<Critic>,
    candidates: usize,
    weight_temperature: f32,
}

/// Most candidates per environment [`ChunkPolicy::with_critic`] takes.
pub const MAX_CANDIDATES: usize = 1 << 16;

impl ChunkPolicy {
    /// A policy stepping `n_envs` environments. The model's condition must
    /// be `chunking.obs_steps` observation frames (the frame width follows
    /// from its condition size), and its sample an action or a horizon of
    /// actions that holds the executed span.
    pub fn new(
        model: Arc<CleanDiffuser>,
        n_envs: usize,
        chunking: Chunking,
        settings: ChunkSettings,
    ) -> Result<Self> {
        let max = crate::policy::MAX_ENVS;
        if n_envs == 0 || n_envs > max {
            return Err(Error::input(
                "n_envs",
                format!("is {n_envs}: expected 1 to {max} environments"),
            ));
        }
        let bc = &model.cfg.backbone;
        if model.invdyn.is_some() || model.cfg.diffusion.fix_mask.is_some() {
            return Err(Error::input(
                "model",
                "is a planner (inverse dynamics or a fix_mask prior): its actions come from the \
                 inverse dynamics of a planned trajectory; call CleanDiffuser::sample with `obs` \
                 and `prior`",
            ));
        }
        let cond = bc.cond_dim();
        if cond == 0 {
            return Err(Error::input(
                "model",
                "is unconditional: a ChunkPolicy conditions each sample on the environment's \
                 last observations; call CleanDiffuser::sample",
            ));
        }
        let to = chunking.obs_steps;
        if let Some((model_to, _)) = bc.condition_frames() {
            if model_to != to {
                return Err(Error::option(
                    "obs_steps",
                    format!("is {to}: expected the model's To = {model_to}"),
                ));
            }
        }
        if to == 0 || !cond.is_multiple_of(to) {
            return Err(Error::option(
                "obs_steps",
                format!(
                    "is {to}: expected a positive divisor of the model's condition size {cond} \
                     (To observation frames)"
                ),
            ));
        }
        let shape = bc.sample_shape();
        let (horizon, action_dim) = match shape[..] {
            [a] => (1, a),
            [h, a] => (h, a),
            _ => {
                return Err(Error::input(
                    "model",
                    format!("has samples of shape {shape:?}: expected [act] or [horizon, act]"),
                ))
            }
        };
        let (first, ta) = (chunking.first_action, chunking.action_steps);
        if first >= horizon {
            return Err(Error::option(
                "first_action",
                format!("is {first}: expected a position below the model's horizon of {horizon}"),
            ));
        }
        if ta == 0 || ta > horizon - first {
            return Err(Error::option(
                "action_steps",
                format!(
                    "is {ta}: expected 1 to {} actions from position {first} of the model's \
                     horizon of {horizon}",
                    horizon - first
                ),
            ));
        }
        // Windows and queues are allocated up front: bound them.
        let per_env = cond + ta * action_dim;
        if n_envs.checked_mul(per_env).is_none_or(|v| v > MAX_STATE) {
            return Err(Error::input(
                "n_envs",
                format!(
                    "is {n_envs}: {per_env} values of window and queue each would pass \
                     {MAX_STATE} in all; expected at most {} environments for this model",
                    MAX_STATE / per_env
                ),
            ));
        }
        // Bad settings fail here, not at the first step.
        model.settings(&settings.request(&[], 1, 0))?;
        let obs_dim = cond / to;
        // The file's normalisers (if any) are the default; the observation
        // frame width is known only now for a flattened window.
        if let Some(d) = model.obs_normalizer.dim().filter(|&d| d != obs_dim) {
            return Err(Error::option(
                "obs_steps",
                format!(
                    "is {to}: frames of {obs_dim} values, but the model file's normalizer.obs_* \
                     has {d} per frame"
                ),
            ));
        }
        let (obs_normalizer, action_normalizer) = (
            model.obs_normalizer.clone(),
            model.action_normalizer.clone(),
        );
        Ok(ChunkPolicy {
            windows: vec![0.0; n_envs * cond],
            started: vec![false; n_envs],
            queues: vec![0.0; n_envs * ta * action_dim],
            next: vec![ta; n_envs],
            obs_dim,
            action_dim,
            model,
            settings,
            chunking,
            calls: 0,
            obs_normalizer,
            action_normalizer,
            action_clip: None,
            ranking: None,
        })
    }

    /// The policy ranking `candidates` sampled actions per due environment
    /// with `critic` (IDQL's TwinQ + V or DQL's critic, on the model-space
    /// condition and actions) and executing its pick, as upstream's IDQL and
    /// DQL pipelines do (`num_candidates`, `weight_temperature`). Needs a
    /// single-action model (one action per sample) and a critic of its
    /// condition and action sizes. The pick's uniform draw comes from the
    /// call's seed, so a run is reproducible; upstream's `multinomial`
    /// draws from torch's generator instead.
    pub fn with_critic(
        mut self,
        critic: Arc<Critic>,
        candidates: usize,
        weight_temperature: f32,
    ) -> Result<Self> {
        let bc = &self.model.cfg.backbone;
        if !matches!(bc.sample_shape()[..], [_] | [1, _]) || self.chunking.action_steps != 1 {
            return Err(Error::input(
                "model",
                format!(
                    "has samples of shape {:?} with {} actions executed per sample: candidate \
                     ranking needs a single-action model (IDQL, DQL, EDP) executing 1",
                    bc.sample_shape(),
                    self.chunking.action_steps
                ),
            ));
        }
        let cond = bc.cond_dim();
        if (critic.obs_dim, critic.act_dim) != (cond, self.action_dim) {
            return Err(Error::option(
                "critic",
                format!(
                    "scores obs of {} and actions of {}: expected the model's condition of {cond} \
                     and action of {}",
                    critic.obs_dim, critic.act_dim, self.action_dim
                ),
            ));
        }
        if candidates == 0 || candidates > MAX_CANDIDATES {
            return Err(Error::option(
                "candidates",
                format!("is {candidates}: expected 1 to {MAX_CANDIDATES}"),
            ));
        }
        if !weight_temperature.is_finite() {
            return Err(Error::option(
                "weight_temperature",
                format!("is {weight_temperature}: expected a finite number"),
            ));
        }
        self.ranking = Some(Ranking {
            critic,
            candidates,
            weight_temperature,
        });
        Ok(self)
    }

    /// The policy taking observations and giving actions in environment
    /// units: `obs` (per observation frame) normalises each observation as
    /// upstream's pipelines do before conditioning, and `action` (per
    /// action) unnormalises each sampled action before it is executed.
    /// [`CdNormalizer::Empty`] leaves that side in model space. The
    /// default is the model file's (`convert --normalizer`), else Empty.
    pub fn with_normalizers(mut self, obs: CdNormalizer, action: CdNormalizer) -> Result<Self> {
        for (name, n, want) in [
            ("obs normalizer", &obs, self.obs_dim),
            ("action normalizer", &action, self.action_dim),
        ] {
            if let Some(d) = n.dim().filter(|&d| d != want) {
                return Err(Error::option(
                    name,
                    format!("has {d} dimensions: expected the model's {want}"),
                ));
            }
        }
        self.obs_normalizer = obs;
        self.action_normalizer = action;
        Ok(self)
    }

    /// Whether sampled actions are clipped to [-1, 1] (model space) before
    /// they are unnormalised, as upstream's DiffusionBC pipelines and
    /// dp_kitchen do (`naction.clip(-1, 1)`): a sampler without bounds
    /// (DiffusionBC's DDPM, any EDM) can leave the data's range. The
    /// default clips where the action normaliser is min-max of either kind
    /// (whose [-1, 1] is the data's range): the kind does not tell the
    /// pipeline (dbc_pusht clips, dp_pusht does not, both with
    /// dataset_utils' normaliser). `false` gives dp_pusht's and
    /// dp_robomimic's unclipped actions, which differ only where the
    /// sampler has no bounds (their EDM; their DDPM clamps to +-1).
    pub fn with_action_clip(mut self, clip: bool) -> Self {
        self.action_clip = Some(clip);
        self
    }

    /// Whether [`ChunkPolicy::act`] clips (see [`ChunkPolicy::with_action_clip`]).
    pub fn clips_actions(&self) -> bool {
        (self.action_clip).unwrap_or(matches!(
            self.action_normalizer,
            CdNormalizer::MinMax { .. } | CdNormalizer::MinMaxUnmasked { .. }
        ))
    }

    pub fn model(&self) -> &Arc<CleanDiffuser> {
        &self.model
    }

    pub fn chunking(&self) -> Chunking {
        self.chunking
    }

    /// Values per observation frame and per action.
    pub fn obs_dim(&self) -> usize {
        self.obs_dim
    }

    pub fn action_dim(&self) -> usize {
        self.action_dim
    }

    pub fn n_envs(&self) -> usize {
        self.started.len()
    }

    /// Sample calls made so far.
    pub fn calls(&self) -> u64 {
        self.calls
    }

    /// Actions environment `env` has queued (0: it is sampled at its next step).
    pub fn queued(&self, env: usize) -> Result<usize> {
        self.check_env(env)?;
        Ok(self.chunking.action_steps - self.next[env])
    }

    /// Starts environment `env` over: its observation window and queued
    /// actions are dropped (upstream resets the wrapper with the env).
    pub fn reset(&mut self, env: usize) -> Result<()> {
        self.check_env(env)?;
        self.started[env] = false;
        self.next[env] = self.chunking.action_steps;
        Ok(())
    }

    fn check_env(&self, env: usize) -> Result<()> {
        let n = self.n_envs();
        if env >= n {
            return Err(Error::input(
                "env",
                format!("is {env}: expected an environment index below {n}"),
            ));
        }
        Ok(())
    }

    /// Environment `e`'s window after this tick's observation `frame`: a
    /// window not yet started is `frame` To times (upstream's
    /// `stack_last_n_obs` pads with the first observation), else the last
    /// To - 1 frames, then `frame`.
    fn window_with(&self, e: usize, frame: &[f32], out: &mut Vec<f32>) {
        let w = self.chunking.obs_steps * self.obs_dim;
        let window = &self.windows[e * w..(e + 1) * w];
        if self.started[e] {
            out.extend_from_slice(&window[self.obs_dim..]);
            out.extend_from_slice(frame);
        } else {
            (0..self.chunking.obs_steps).for_each(|_| out.extend_from_slice(frame));
        }
    }

    /// The picked action of each of the `due` environments whose
    /// conditions are `condition` ([due, cond]): their candidates sampled
    /// in one call (environment k's at rows k N .. k N + N - 1).
    fn ranked(&self, r: &Ranking, condition: &[f32], due: usize) -> Result<Vec<f32>> {
        let n = r.candidates;
        let cond = condition.len() / due;
        let repeated: Vec<f32> = (condition.chunks_exact(cond))
            .flat_map(|c| std::iter::repeat_n(c, n).flatten().copied())
            .collect();
        let request = self.settings.request(&repeated, due * n, self.calls);
        let x0 = self.model.sample(&request)?.x0;
        let uniform = ranking_uniforms(self.settings.seed, self.calls, due);
        let pick = r
            .critic
            .select(condition, &x0, n, r.weight_temperature, &uniform)?;
        Ok(pick.action)
    }

    /// One action per environment ([n_envs, A]) from this tick's
    /// observations ([n_envs, obs_dim]), both in environment units when the
    /// policy has normalisers. An error leaves the policy as it was: the
    /// sample call comes before any change.
    pub fn act(&mut self, obs: &[f32]) -> Result<Vec<f32>> {
        let (n, o, a) = (self.n_envs(), self.obs_dim, self.action_dim);
        super::check_len("obs", obs, n * o, &format!("[n_envs={n}, obs_dim={o}]"))?;
        let scaled = self.obs_normalizer.normalize(obs)?;
        if let Some(i) = (scaled.iter()).position(|v| !v.is_finite() || v.abs() > MAX_INPUT) {
            return Err(Error::input(
                "obs",
                format!(
                    "value at flat index {i} ({}) becomes {} once normalised: expected \
                     observations whose model-space form is within +-{MAX_INPUT:e}",
                    show(obs[i]),
                    show(scaled[i])
                ),
            ));
        }
        let obs = &scaled[..];
        let (to, first, ta) = (
            self.chunking.obs_steps,
            self.chunking.first_action,
            self.chunking.action_steps,
        );
        let frame = |e: usize| &obs[e * o..(e + 1) * o];
        let due: Vec<usize> = (0..n).filter(|&e| self.next[e] == ta).collect();
        let sampled = if due.is_empty() {
            None
        } else {
            let mut condition = Vec::with_capacity(due.len() * to * o);
            for &e in &due {
                self.window_with(e, frame(e), &mut condition);
            }
            match &self.ranking {
                None => {
                    let request = self.settings.request(&condition, due.len(), self.calls);
                    Some(self.model.sample(&request)?.x0)
                }
                Some(r) => Some(self.ranked(r, &condition, due.len())?),
            }
        };
        // Nothing can fail from here on.
        let w = to * o;
        for e in 0..n {
            let window = &mut self.windows[e * w..(e + 1) * w];
            if self.started[e] {
                window.copy_within(o.., 0);
                window[w - o..].copy_from_slice(frame(e));
            } else {
                window
                    .chunks_exact_mut(o)
                    .for_each(|f| f.copy_from_slice(frame(e)));
                self.started[e] = true;
            }
        }
        if let Some(x0) = sampled {
            // Ranked: one picked action per due environment.
            let per = if self.ranking.is_some() {
                a
            } else {
                self.model.cfg.backbone.per()
            };
            for (k, &e) in due.iter().enumerate() {
                let span = &x0[k * per + first * a..k * per + (first + ta) * a];
                self.queues[e * ta * a..(e + 1) * ta * a].copy_from_slice(span);
                self.next[e] = 0;
            }
            self.calls += 1;
        }
        let mut actions = Vec::with_capacity(n * a);
        for e in 0..n {
            let at = (e * ta + self.next[e]) * a;
            actions.extend_from_slice(&self.queues[at..at + a]);
            self.next[e] += 1;
        }
        if self.clips_actions() {
            actions.iter_mut().for_each(|v| *v = v.clamp(-1.0, 1.0));
        }
        self.action_normalizer.unnormalize(&actions)
    }
}

/// The uniform draws in [0, 1) that pick the candidates of a ranked
/// policy's `call`-th call, one per due environment in index order.
pub fn ranking_uniforms(seed: u64, call: u64, due: usize) -> Vec<f32> {
    let mut stream = crate::policy::NoiseStream::new(crate::policy::call_seed(seed, call));
    (0..due).map(|_| (stream.uniform() + 1.0) * 0.5).collect()
}

impl std::fmt::Debug for ChunkPolicy {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ChunkPolicy")
            .field("model", &self.model)
            .field("settings", &self.settings)
            .field("chunking", &self.chunking)
            .field("n_envs", &self.n_envs())
            .field("calls", &self.calls)
            .field("ranked", &self.ranking.is_some())
            .finish_non_exhaustive()
    }
}
