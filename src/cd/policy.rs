//! DiffusionPolicy's control loop for CleanDiffuser models: upstream's
//! `MultiStepWrapper` around a `dp_*` pipeline, for many environments at
//! once. Each environment keeps its last `obs_steps` (To) observations;
//! when its queue of actions is empty it is sampled, and positions
//! `first_action .. first_action + action_steps` of the sampled horizon
//! (upstream `actions[:, To-1 : To-1+Ta]`) are queued, one executed per
//! tick. All environments due at a tick share one sample call, however
//! their resets are staggered. Values are in model space (upstream
//! normalises observations and actions outside the model).

use super::{CdRequest, CleanDiffuser, Solver, StepSchedule};
use crate::error::{Error, Result};
use std::collections::VecDeque;
use std::sync::Arc;

/// Sampling settings of a [`ChunkPolicy`]'s calls; `None` takes the model
/// file's (or the config's temperature), as [`CdRequest`] does.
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
    /// horizon; a single-action sample (PearceMlp, the MLPs) is executed as
    /// it is.
    pub fn diffusion_policy(model: &CleanDiffuser, obs_steps: usize, action_steps: usize) -> Self {
        let horizon = model.cfg.backbone.sample_shape().len() == 2;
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

#[derive(Clone, Default)]
struct Env {
    /// The last To observations, oldest first (empty after a reset).
    obs: VecDeque<Vec<f32>>,
    /// Sampled actions not executed yet.
    queue: VecDeque<Vec<f32>>,
}

pub struct ChunkPolicy {
    model: Arc<CleanDiffuser>,
    pub settings: ChunkSettings,
    chunking: Chunking,
    obs_dim: usize,
    action_dim: usize,
    envs: Vec<Env>,
    /// Sample calls made so far (each keys its GPU noise by its index).
    calls: u64,
}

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
        let to = chunking.obs_steps;
        if model.invdyn.is_some() || model.cfg.diffusion.fix_mask.is_some() {
            return Err(Error::input(
                "model",
                "is a planner (inverse dynamics or a fix_mask prior): its actions come from the \
                 inverse dynamics of a planned trajectory; call CleanDiffuser::sample with `obs` \
                 and `prior`",
            ));
        }
        if let Some((model_to, _)) = bc.condition_frames() {
            if model_to != to {
                return Err(Error::option(
                    "obs_steps",
                    format!("is {to}: expected the model's To = {model_to}"),
                ));
            }
        }
        let cond = bc.cond_dim();
        if to == 0 || cond == 0 || !cond.is_multiple_of(to) {
            return Err(Error::option(
                "obs_steps",
                format!(
                    "is {to}: expected a positive divisor of the model's condition size {cond} \
                     (To observation frames; an unconditional model has none)"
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
        if ta == 0 || first.saturating_add(ta) > horizon {
            return Err(Error::option(
                "action_steps",
                format!(
                    "executes positions {first}..{} of each sample: expected at least one action \
                     within the model's horizon of {horizon}",
                    first.saturating_add(ta)
                ),
            ));
        }
        // Bad settings fail here, not at the first step.
        let d = &model.meta.diffusion;
        model.program(
            settings.solver.unwrap_or(model.default_solver),
            settings.steps.unwrap_or(d.steps),
            match settings.step_schedule {
                Some(s) => s,
                None => StepSchedule::parse(&d.schedule)?,
            },
            settings.temperature.unwrap_or(model.cfg.temperature),
            settings.diffusion_x,
            None,
        )?;
        Ok(ChunkPolicy {
            obs_dim: cond / to,
            action_dim,
            model,
            settings,
            chunking,
            envs: vec![Env::default(); n_envs],
            calls: 0,
        })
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
        self.envs.len()
    }

    /// Sample calls made so far.
    pub fn calls(&self) -> u64 {
        self.calls
    }

    /// Actions environment `env` has queued (0: it is sampled at its next step).
    pub fn queued(&self, env: usize) -> Result<usize> {
        Ok(self.env(env)?.queue.len())
    }

    /// Starts environment `env` over: its observation window and queued
    /// actions are dropped (upstream resets the wrapper with the env).
    pub fn reset(&mut self, env: usize) -> Result<()> {
        self.env(env)?;
        self.envs[env] = Env::default();
        Ok(())
    }

    fn env(&self, env: usize) -> Result<&Env> {
        let n = self.envs.len();
        self.envs.get(env).ok_or_else(|| {
            Error::input(
                "env",
                format!("is {env}: expected an environment index below {n}"),
            )
        })
    }

    /// One action per environment ([n_envs, A]) from this tick's
    /// observations ([n_envs, obs_dim]). A window not yet full (after a
    /// reset) is padded with its first observation, as upstream's
    /// `stack_last_n_obs`. An error leaves the policy as it was.
    pub fn act(&mut self, obs: &[f32]) -> Result<Vec<f32>> {
        let (n, o, a) = (self.envs.len(), self.obs_dim, self.action_dim);
        if obs.len() != n * o {
            return Err(Error::input(
                "obs",
                format!(
                    "has {} values: expected [n_envs={n}, obs_dim={o}] = {}",
                    obs.len(),
                    n * o
                ),
            ));
        }
        crate::error::finite("obs", obs)?;
        let to = self.chunking.obs_steps;
        let mut envs = self.envs.clone();
        for (e, env) in envs.iter_mut().enumerate() {
            let frame = obs[e * o..(e + 1) * o].to_vec();
            if env.obs.is_empty() {
                env.obs.extend(std::iter::repeat_n(frame, to));
            } else {
                env.obs.pop_front();
                env.obs.push_back(frame);
            }
        }
        let due: Vec<usize> = (0..n).filter(|&e| envs[e].queue.is_empty()).collect();
        let mut calls = self.calls;
        if !due.is_empty() {
            let condition: Vec<f32> = due
                .iter()
                .flat_map(|&e| envs[e].obs.iter().flatten().copied())
                .collect();
            let s = &self.settings;
            let out = self.model.sample(&CdRequest {
                condition: &condition,
                n: due.len(),
                solver: s.solver,
                steps: s.steps,
                step_schedule: s.step_schedule,
                temperature: s.temperature,
                w_cfg: s.w_cfg,
                diffusion_x: s.diffusion_x,
                seed: crate::policy::call_seed(s.seed, calls),
                ..Default::default()
            })?;
            calls += 1;
            let per = self.model.cfg.backbone.per();
            let (first, ta) = (self.chunking.first_action, self.chunking.action_steps);
            for (k, &e) in due.iter().enumerate() {
                let sample = &out.x0[k * per..(k + 1) * per];
                envs[e].queue = (first..first + ta)
                    .map(|j| sample[j * a..(j + 1) * a].to_vec())
                    .collect();
            }
        }
        let mut actions = Vec::with_capacity(n * a);
        for env in &mut envs {
            actions.extend(env.queue.pop_front().expect("sampled above"));
        }
        self.envs = envs;
        self.calls = calls;
        Ok(actions)
    }
}
