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

#[derive(Clone, Debug)]
pub struct Normalizer {
    /// Observation statistics (inputs are `(x - mean) / (std + 1e-12)`), if scaled.
    pub obs: Option<(Vec<f32>, Vec<f32>)>,
    pub action: Scale,
    /// Model-space clamp bounds (upstream `clip_action`), if known.
    pub clip: Option<(Vec<f32>, Vec<f32>)>,
    pub goal_zero_dims: Vec<usize>,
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
        if let Some((mean, _)) = &self.obs {
            let s = mean.len();
            for (i, v) in out.iter_mut().enumerate() {
                if self.goal_zero_dims.contains(&(i % s)) {
                    *v = 0.0;
                }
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
    pub fn actions(&self, x0: &[f32], batch: usize, t: usize) -> Vec<f32> {
        let n = self.action_dim;
        let mut last = Vec::with_capacity(batch * n);
        for b in 0..batch {
            let at = (b * t + t - 1) * n;
            last.extend_from_slice(&x0[at..at + n]);
        }
        self.clip(&mut last);
        self.action_out(&last)
    }
}
