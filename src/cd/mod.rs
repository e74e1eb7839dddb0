//! CleanDiffuser policies (CleanDiffuserTeam/CleanDiffuser; docs/
//! cleandiffuser.md): a backbone with its condition network (IDQL's, DQL's
//! and DVInvMlp's MLPs, DiT1d, ChiUNet1d, PearceMlp, JannerUNet1d,
//! ChiTransformer; each a file under [`crate::model`], driven through
//! [`backbone::Net`]) sampled by `DiscreteDiffusionSDE`,
//! `ContinuousDiffusionSDE`, legacy DDPM / EDM or rectified flow ([`sde`]).
//! A model type of its own, like [`crate::dd`]: alpha/sigma schedules
//! rather than the engine's sigma parametrisation.
//!
//! One `sample` call records the whole chain (the start, every network
//! evaluation with both CFG halves as one doubled batch, each fused
//! clip + solver update + blend) as one encoder, one compute pass, one
//! submit and one readback.

pub mod backbone;
pub mod critic;
pub mod normalizer;
pub mod policy;
pub mod presets;
pub mod sde;

use crate::engine::MAX_GUIDANCE;
use crate::error::{finite, Error, Result};
use crate::gpu::{gemm::GemmCaps, CallStats, Dispatch, Gpu, Kernel, Recorder};
use crate::model::cd_mlp::{CdMlpConfig, MlpKind};
use crate::model::chi_transformer::ChiTransformerConfig;
use crate::model::chi_unet::ChiUnet1dConfig;
use crate::model::dit1d::{self, Dit1dConfig};
use crate::model::janner_unet::JannerUnet1dConfig;
use crate::model::pearce_mlp::PearceMlpConfig;
use crate::weights::{Expected, ModelFile, ModelMeta};
use backbone::{Io, Net, Stage};
use normalizer::CdNormalizer;
use sde::{Coeffs, EdmStage, NetTime, NoiseSchedule, Op, Solver, StepSchedule, Steps};
use serde::{Deserialize, Serialize};
use std::path::Path;
use std::sync::{Arc, Mutex};

/// `__metadata__.architecture` of an IDQL (`IDQLMlp`) policy.
pub const ARCH_IDQL: &str = "cd_idql_mlp";
/// `__metadata__.architecture` of a DQL / EDP (`DQLMlp`) policy.
pub const ARCH_DQL: &str = "cd_dql_mlp";
/// `__metadata__.architecture` of a `DVInvMlp` policy (Veteran's inverse dynamics).
pub const ARCH_DVINV: &str = "cd_dvinv_mlp";
/// `__metadata__.architecture` of a `DiT1d` policy or planner (CleanDiffuser's
/// Decision Diffuser, DiffusionPolicy, DiffuserLite).
pub const ARCH_DIT: &str = "cd_dit1d";
/// `__metadata__.architecture` of a `ChiUNet1d` policy (DiffusionPolicy's U-Net).
pub const ARCH_CHI: &str = "cd_chiunet1d";
/// `__metadata__.architecture` of a `PearceMlp` policy (DiffusionBC).
pub const ARCH_PEARCE: &str = "cd_pearce_mlp";
/// `__metadata__.architecture` of a `JannerUNet1d` planner (Diffuser).
pub const ARCH_JANNER: &str = "cd_jannerunet1d";
/// `__metadata__.architecture` of a `ChiTransformer` policy (DiffusionPolicy).
pub const ARCH_CHIT: &str = "cd_chitransformer";
pub const ARCHITECTURES: &[&str] = &[
    ARCH_IDQL,
    ARCH_DQL,
    ARCH_DVINV,
    ARCH_DIT,
    ARCH_CHI,
    ARCH_PEARCE,
    ARCH_JANNER,
    ARCH_CHIT,
];

/// The most sampling steps or Diffusion-X repeats a call may ask for.
pub const MAX_STEPS: usize = 10_000;
/// The largest `temperature` (the initial noise's scale) a call takes: past
/// it the start is far outside any data range a model was trained on.
pub const MAX_TEMPERATURE: f32 = 1e3;

/// The most discrete levels a DiscreteDiffusionSDE may have (its alpha /
/// sigma and time-embedding tables hold one row per level; upstream's
/// default is 1000).
pub const MAX_DIFFUSION_STEPS: usize = 100_000;

/// The diffusion process class.
#[derive(Clone, Copy, Debug, Serialize, Deserialize, PartialEq, Eq, Default)]
pub enum SdeClass {
    /// `T` discrete levels at `linspace(eps, 1, T)`; the network sees int steps.
    #[default]
    DiscreteDiffusionSDE,
    /// Times on [eps, 1] ([eps, 0.9946] for cosine); the network sees float t.
    ContinuousDiffusionSDE,
    /// `x_t = x0 + t (x1 - x0)` on [0, 1]; the network predicts the velocity
    /// x0 - x1 at float t (DiffuserLite).
    ContinuousRectifiedFlow,
    /// Legacy `EDM` (Karras preconditioning, sigma in [sigma_min, sigma_max],
    /// Euler or Heun; DiffusionPolicy's DiT on robomimic / kitchen).
    #[serde(rename = "EDM")]
    Edm,
    /// Legacy `DDPM` (ddpm.py; DiffusionPolicy, DiffusionBC): every one of
    /// its T levels, beta tables, no final clamp. `noise_schedule` is its
    /// `beta_schedule`.
    #[serde(rename = "DDPM")]
    Ddpm,
}

impl SdeClass {
    /// Upstream's class name.
    pub fn name(self) -> &'static str {
        match self {
            SdeClass::DiscreteDiffusionSDE => "DiscreteDiffusionSDE",
            SdeClass::ContinuousDiffusionSDE => "ContinuousDiffusionSDE",
            SdeClass::ContinuousRectifiedFlow => "ContinuousRectifiedFlow",
            SdeClass::Edm => "EDM",
            SdeClass::Ddpm => "DDPM",
        }
    }

    /// Whether the process runs on continuous time (float t, the
    /// `_continuous` step schedules) rather than T discrete levels.
    pub fn continuous_time(self) -> bool {
        match self {
            SdeClass::ContinuousDiffusionSDE
            | SdeClass::ContinuousRectifiedFlow
            | SdeClass::Edm => true,
            SdeClass::DiscreteDiffusionSDE | SdeClass::Ddpm => false,
        }
    }
}

/// Legacy `EDM`'s constructor arguments that inference uses.
#[derive(Clone, Copy, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct EdmConfig {
    pub sigma_data: f64,
    pub sigma_min: f64,
    pub sigma_max: f64,
    pub rho: f64,
}

impl Default for EdmConfig {
    fn default() -> Self {
        EdmConfig {
            sigma_data: 0.5,
            sigma_min: 0.002,
            sigma_max: 80.0,
            rho: 7.0,
        }
    }
}

/// `Discrete/ContinuousDiffusionSDE`'s constructor arguments that inference uses.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct SdeConfig {
    #[serde(default)]
    pub class: SdeClass,
    /// Discrete levels T (0 for a continuous process).
    #[serde(default)]
    pub diffusion_steps: usize,
    pub predict_noise: bool,
    /// `linear` or `cosine`.
    pub noise_schedule: String,
    /// Clip bounds per sample element (`x_min`, `x_max` broadcast over the
    /// batch); both or neither.
    #[serde(default)]
    pub x_min: Option<Vec<f32>>,
    #[serde(default)]
    pub x_max: Option<Vec<f32>>,
    /// The EDM class's parameters (None: the others').
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub edm: Option<EdmConfig>,
    /// `fix_mask` [...sample], DiffusionModel's argument: every call's mask
    /// unless the call gives one (a call on such a model gives its `prior`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub fix_mask: Option<Vec<f32>>,
}

/// The backbone, told apart by its `class`.
#[derive(Clone, Debug, Serialize, PartialEq)]
#[serde(untagged)]
pub enum BackboneConfig {
    Mlp(CdMlpConfig),
    Dit(Dit1dConfig),
    Chi(ChiUnet1dConfig),
    Pearce(PearceMlpConfig),
    Janner(JannerUnet1dConfig),
    ChiT(ChiTransformerConfig),
}

impl<'de> Deserialize<'de> for BackboneConfig {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> std::result::Result<Self, D::Error> {
        use serde::de::Error as _;
        let v = serde_json::Value::deserialize(d)?;
        match v.get("class").and_then(|c| c.as_str()) {
            Some("IDQLMlp" | "DQLMlp" | "DVInvMlp") => serde_json::from_value(v)
                .map(BackboneConfig::Mlp)
                .map_err(D::Error::custom),
            Some("DiT1d") => serde_json::from_value(v)
                .map(BackboneConfig::Dit)
                .map_err(D::Error::custom),
            Some("ChiUNet1d") => serde_json::from_value(v)
                .map(BackboneConfig::Chi)
                .map_err(D::Error::custom),
            Some("PearceMlp") => serde_json::from_value(v)
                .map(BackboneConfig::Pearce)
                .map_err(D::Error::custom),
            Some("JannerUNet1d") => serde_json::from_value(v)
                .map(BackboneConfig::Janner)
                .map_err(D::Error::custom),
            Some("ChiTransformer") => serde_json::from_value(v)
                .map(BackboneConfig::ChiT)
                .map_err(D::Error::custom),
            other => Err(D::Error::custom(format!(
                "backbone class {other:?}: expected IDQLMlp, DQLMlp, DVInvMlp, DiT1d, ChiUNet1d, \
                 PearceMlp, JannerUNet1d or ChiTransformer"
            ))),
        }
    }
}

impl BackboneConfig {
    /// The backbone's own checks (sizes, kernels, groups, activations).
    pub fn validate(&self) -> std::result::Result<(), String> {
        match self {
            BackboneConfig::Mlp(c) => c.validate(),
            BackboneConfig::Dit(c) => c.validate(),
            BackboneConfig::Chi(c) => c.validate(),
            BackboneConfig::Pearce(c) => c.validate(),
            BackboneConfig::Janner(c) => c.validate(),
            BackboneConfig::ChiT(c) => c.validate(),
        }
    }

    /// Values per sample (the action, or horizon x in_dim).
    pub fn per(&self) -> usize {
        match self {
            BackboneConfig::Mlp(c) => c.act_dim,
            BackboneConfig::Dit(c) => c.per(),
            BackboneConfig::Chi(c) => c.per(),
            BackboneConfig::Pearce(c) => c.act_dim,
            BackboneConfig::Janner(c) => c.per(),
            BackboneConfig::ChiT(c) => c.per(),
        }
    }

    /// Values of one sample's condition input (0: unconditional).
    pub fn cond_dim(&self) -> usize {
        match self {
            BackboneConfig::Mlp(c) => c.cond_width(),
            BackboneConfig::Dit(c) => c.cond_dim(),
            BackboneConfig::Chi(c) => c.cond_dim(),
            BackboneConfig::Pearce(c) => c.cond_dim(),
            BackboneConfig::Janner(c) => c.cond_dim(),
            BackboneConfig::ChiT(c) => c.cond_dim(),
        }
    }

    /// `(To, obs_dim)` where one sample's condition is a window of
    /// observation frames (ChiUNet1d, PearceMlp, ChiTransformer), which may
    /// come as `[To, obs_dim]` rather than flat; IDQL's and DQL's MLPs see
    /// one observation (`IdentityCondition`), a window of 1 (DVInvMlp's
    /// [obs, next obs] is no window).
    pub fn condition_frames(&self) -> Option<(usize, usize)> {
        match self {
            BackboneConfig::Mlp(c) if c.obs_dim > 0 && c.class != MlpKind::DvInv => {
                Some((1, c.obs_dim))
            }
            BackboneConfig::Chi(c) => Some((c.to, c.obs_dim)),
            BackboneConfig::Pearce(c) => Some((c.to, c.obs_dim)),
            BackboneConfig::ChiT(c) => Some((c.to, c.obs_dim)),
            _ => None,
        }
    }

    /// The shape of one sample: `[act]` (MLPs), `[horizon, in]` (DiT) or
    /// `[horizon, act]` (ChiUNet).
    pub fn sample_shape(&self) -> Vec<usize> {
        match self {
            BackboneConfig::Mlp(c) => vec![c.act_dim],
            BackboneConfig::Dit(c) => vec![c.horizon, c.in_dim],
            BackboneConfig::Chi(c) => vec![c.horizon, c.act_dim],
            BackboneConfig::Pearce(c) => vec![c.act_dim],
            BackboneConfig::Janner(c) => vec![c.horizon, c.in_dim],
            BackboneConfig::ChiT(c) => vec![c.ta, c.act_dim],
        }
    }
}

/// `MlpInvDynamic(o_dim, a_dim, hidden_dim, out_activation)`: the Decision
/// Diffuser pipeline's inverse dynamics, `Mlp(2 o, [h, h], ReLU, out)` on
/// `[obs, next obs]` (tensors `invdyn.mlp.0.0`, `invdyn.mlp.1.0`, `invdyn.mlp.2`).
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct InvDynConfig {
    pub o_dim: usize,
    pub a_dim: usize,
    pub hidden_dim: usize,
    /// `Tanh` (upstream's default) or `Identity`.
    pub out_activation: String,
}

impl InvDynConfig {
    fn linears(&self) -> [(String, usize, usize); 3] {
        let (o, a, h) = (self.o_dim, self.a_dim, self.hidden_dim);
        [
            ("invdyn.mlp.0.0".into(), h, 2 * o),
            ("invdyn.mlp.1.0".into(), h, h),
            ("invdyn.mlp.2".into(), a, h),
        ]
    }
}

/// `__metadata__.config` of a CleanDiffuser model file.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct CdConfig {
    pub backbone: BackboneConfig,
    /// The inverse dynamics (Decision Diffuser planners); None: none.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub invdyn: Option<InvDynConfig>,
    pub diffusion: SdeConfig,
    /// The pipeline's sampling temperature (scales the initial noise only).
    #[serde(default = "one")]
    pub temperature: f32,
}

fn one() -> f32 {
    1.0
}

impl CdConfig {
    pub fn validate(&self) -> std::result::Result<(), String> {
        let mut bad: Vec<String> = self.backbone.validate().err().into_iter().collect();
        let d = &self.diffusion;
        match d.class {
            SdeClass::DiscreteDiffusionSDE | SdeClass::Ddpm if d.diffusion_steps < 2 => bad.push(
                format!("diffusion_steps {} must be at least 2", d.diffusion_steps),
            ),
            // Legacy DDPM runs every level; the tables hold one row per level.
            SdeClass::Ddpm if d.diffusion_steps > MAX_STEPS => bad.push(format!(
                "diffusion_steps {}: legacy DDPM samples every level, at most {MAX_STEPS}",
                d.diffusion_steps
            )),
            SdeClass::DiscreteDiffusionSDE if d.diffusion_steps > MAX_DIFFUSION_STEPS => {
                bad.push(format!(
                    "diffusion_steps {}: expected at most {MAX_DIFFUSION_STEPS}",
                    d.diffusion_steps
                ))
            }
            _ => {}
        }
        if d.class == SdeClass::Edm
            && d.edm.is_none_or(|e| {
                !(e.sigma_data > 0.0
                    && e.sigma_min > 0.0
                    && e.sigma_max > e.sigma_min
                    && e.sigma_max.is_finite()
                    && e.rho > 0.0
                    && e.rho.is_finite())
            })
        {
            bad.push(
                "EDM needs edm {sigma_data, sigma_min, sigma_max, rho}: all positive and \
                 finite, sigma_max > sigma_min"
                    .into(),
            );
        }
        // The MLPs tabulate integer-step embeddings at load.
        let discrete = matches!(d.class, SdeClass::DiscreteDiffusionSDE | SdeClass::Ddpm);
        if !discrete && matches!(self.backbone, BackboneConfig::Mlp(_)) {
            bad.push(format!(
                "IDQLMlp / DQLMlp / DVInvMlp embed integer steps: use DiscreteDiffusionSDE or DDPM, not {:?}",
                d.class
            ));
        }
        if let Err(e) = d.noise_schedule.parse::<NoiseSchedule>() {
            bad.push(e.to_string());
        }
        let per = self.backbone.per();
        match (&d.x_min, &d.x_max) {
            (None, None) => {}
            (Some(lo), Some(hi)) => {
                if lo.len() != per || hi.len() != per {
                    bad.push(format!(
                        "x_min/x_max have {}/{} values: expected {per} (one per sample element)",
                        lo.len(),
                        hi.len()
                    ));
                } else if lo
                    .iter()
                    .zip(hi)
                    .any(|(l, h)| l > h || !l.is_finite() || !h.is_finite())
                {
                    bad.push("x_min/x_max must be finite with x_min <= x_max".into());
                }
            }
            _ => bad.push("give both x_min and x_max, or neither".into()),
        }
        if let Some(m) = &d.fix_mask {
            if m.len() != per || m.iter().any(|v| !v.is_finite()) {
                bad.push(format!(
                    "fix_mask has {} values: expected {per} finite ones (one per sample element)",
                    m.len()
                ));
            }
        }
        if let Some(inv) = &self.invdyn {
            match &self.backbone {
                BackboneConfig::Dit(c) if c.in_dim == inv.o_dim && c.horizon >= 2 => {}
                BackboneConfig::Janner(c) if c.in_dim == inv.o_dim && c.horizon >= 2 => {}
                _ => bad.push(format!(
                    "invdyn o_dim {} needs a DiT1d planner over states of that width and a \
                     horizon of at least 2 (its action comes from rows 0 and 1)",
                    inv.o_dim
                )),
            }
            if inv.a_dim == 0 || inv.hidden_dim == 0 {
                bad.push("invdyn a_dim and hidden_dim must be positive".into());
            }
            if !matches!(inv.out_activation.as_str(), "Tanh" | "Identity") {
                bad.push(format!(
                    "invdyn out_activation {:?}: expected Tanh or Identity",
                    inv.out_activation
                ));
            }
        }
        if !(0.0..=MAX_TEMPERATURE).contains(&self.temperature) {
            bad.push(format!(
                "temperature {} must be within 0 to {MAX_TEMPERATURE}",
                self.temperature
            ));
        }
        if bad.is_empty() {
            Ok(())
        } else {
            Err(bad.join("; "))
        }
    }

    pub fn architecture(&self) -> &'static str {
        match &self.backbone {
            BackboneConfig::Mlp(c) => match c.class {
                MlpKind::Idql => ARCH_IDQL,
                MlpKind::Dql => ARCH_DQL,
                MlpKind::DvInv => ARCH_DVINV,
            },
            BackboneConfig::Dit(_) => ARCH_DIT,
            BackboneConfig::Chi(_) => ARCH_CHI,
            BackboneConfig::Pearce(_) => ARCH_PEARCE,
            BackboneConfig::Janner(_) => ARCH_JANNER,
            BackboneConfig::ChiT(_) => ARCH_CHIT,
        }
    }

    /// A model file's metadata for this config with the call defaults
    /// (`sampler`, its `steps`, `guidance`). The engine's sigma fields are
    /// unused: CleanDiffuser processes carry their own schedules.
    pub fn meta(
        &self,
        sampler: &str,
        steps: usize,
        guidance: f32,
        source: Option<String>,
    ) -> ModelMeta {
        ModelMeta {
            format_version: crate::weights::FORMAT_VERSION,
            architecture: self.architecture().into(),
            config: serde_json::to_value(self).expect("config serialises"),
            diffusion: crate::weights::DiffusionDefaults {
                sigma_data: 1.0,
                sigma_min: 0.0,
                sigma_max: 0.0,
                rho: 7.0,
                sampler: sampler.into(),
                // Upstream's default `sample_step_schedule` for the class.
                schedule: if self.diffusion.class.continuous_time() {
                    "uniform_continuous".into()
                } else {
                    "uniform".into()
                },
                steps,
                guidance,
            },
            normalizer: Default::default(),
            source,
        }
    }

    pub fn expected_tensors(&self) -> Vec<Expected> {
        let mut e = match &self.backbone {
            BackboneConfig::Mlp(c) => c.expected_tensors(),
            BackboneConfig::Dit(c) => c.expected_tensors(),
            BackboneConfig::Chi(c) => c.expected_tensors(),
            BackboneConfig::Pearce(c) => c.expected_tensors(),
            BackboneConfig::Janner(c) => c.expected_tensors(),
            BackboneConfig::ChiT(c) => c.expected_tensors(),
        };
        for (name, n, k) in self.invdyn.iter().flat_map(|i| i.linears()) {
            e.push(Expected::required(format!("{name}.weight"), &[n, k]));
            e.push(Expected::required(format!("{name}.bias"), &[n]));
        }
        e
    }
}

/// Warm start (`warm_start_reference`, `warm_start_forward_level`).
#[derive(Clone, Copy, Debug)]
pub struct WarmStart<'a> {
    /// [n, ...sample]: the previous plan.
    pub reference: &'a [f32],
    pub level: f64,
}

/// One sampling call. Tensors are row-major f32 in model space.
#[derive(Clone, Debug, Default)]
pub struct CdRequest<'a> {
    /// [n, cond]: `condition_cfg` before the condition network (empty for
    /// an unconditional model).
    pub condition: &'a [f32],
    /// Samples (`n_samples`: states x candidates).
    pub n: usize,
    /// Defaults: the file's sampler, steps and guidance, the config's temperature.
    pub solver: Option<Solver>,
    pub steps: Option<usize>,
    /// `sample_step_schedule` (default: the model file's; refused by the
    /// legacy DDPM and EDM processes, which have none).
    pub step_schedule: Option<StepSchedule>,
    pub temperature: Option<f32>,
    pub w_cfg: Option<f32>,
    pub diffusion_x: usize,
    pub warm_start: Option<WarmStart<'a>>,
    /// [n, ...sample] and [...sample]: the `prior` kept where `fix_mask` is 1.
    pub prior: Option<&'a [f32]>,
    pub fix_mask: Option<&'a [f32]>,
    /// [n, ...sample]: draw 0 (unscaled), and [draws - 1, n, ...sample] the later draws
    /// in the order the solver consumes them; both or neither.
    pub init_noise: Option<&'a [f32]>,
    pub step_noise: Option<&'a [f32]>,
    /// Keys the GPU's Philox draws when no noise is given: counter (element
    /// of the sample, sample row, draw number).
    pub seed: u64,
    /// [n, o_dim]: the current observations, for the inverse-dynamics action
    /// `invdyn(obs, x0[:, 1])` (models with one).
    pub obs: Option<&'a [f32]>,
}

#[derive(Clone, Debug)]
pub struct CdOutput {
    /// [n, per]: the samples, after the final clamp to x_min/x_max where
    /// the process has one (legacy DDPM has none, as upstream: its samples
    /// may pass the bounds by rounding).
    pub x0: Vec<f32>,
    /// The step schedule used (`sample_step_schedule`): discrete levels
    /// (zeros for a continuous process) and the times the network saw.
    pub schedule: Vec<usize>,
    pub schedule_t: Vec<f32>,
    /// [n, a_dim]: the inverse-dynamics action, when `obs` was given.
    pub action: Option<Vec<f32>>,
    pub stats: CallStats,
    /// With profiling on: (kernel, variant, seconds) per dispatch, in order.
    pub profile: Vec<(Kernel, u32, f64)>,
}

#[derive(Clone, Copy, PartialEq, Eq, Hash)]
struct PlanKey {
    n: usize,
    passes: usize,
    noise_slots: usize,
    /// Evaluations per call (DiT's time rows; 0 for the MLPs).
    evals: usize,
}

/// Offsets (floats) into the state buffer.
#[derive(Clone, Copy)]
struct Layout {
    x: u32,
    prev: u32,
    prior: u32,
    bounds: u32,
    reference: u32,
    noise: u32,
    total: usize,
}

impl Layout {
    /// `n` elements of x (samples x per), `per` per sample, after `inv`
    /// floats of inverse-dynamics input rows (at offset 0, so a GEMM reads
    /// them through the whole-buffer binding).
    fn new(n: usize, per: usize, noise_slots: usize, inv: usize) -> Self {
        let x = inv;
        let prev = x + n;
        let prior = x + 2 * n;
        let bounds = x + 3 * n + per;
        let reference = bounds + 2 * per;
        let noise = reference + n;
        Layout {
            x: x as u32,
            prev: prev as u32,
            prior: prior as u32,
            bounds: bounds as u32,
            reference: reference as u32,
            noise: noise as u32,
            total: noise + noise_slots * n,
        }
    }
}

/// The inverse dynamics on the device.
pub struct InvDyn {
    pub cfg: InvDynConfig,
    layers: Vec<crate::gpu::gemm::Linear>,
}

impl InvDyn {
    fn load(gpu: &Gpu, file: &ModelFile, cfg: InvDynConfig) -> Result<Self> {
        let mut layers = Vec::new();
        for (name, n, k) in cfg.linears() {
            let w = &file.get(&format!("{name}.weight"))?.data;
            let b = &file.get(&format!("{name}.bias"))?.data;
            layers.push(crate::gpu::gemm::Linear::upload(gpu, &name, w, b, n, k)?);
        }
        Ok(InvDyn { cfg, layers })
    }

    /// ReLU, ReLU, then the output activation (Tanh: 9, Identity: none).
    fn epilogue(&self, layer: usize) -> u32 {
        match (layer, self.cfg.out_activation.as_str()) {
            (0 | 1, _) => 6,
            (_, "Tanh") => 9,
            _ => 0,
        }
    }
}

struct Plan {
    layout: Layout,
    rows: usize,
    /// The backbone's activation buffers ([`Net::buffers`]).
    bufs: Box<dyn std::any::Any + Send + Sync>,
    /// The inverse dynamics' hidden and output rows ([n, h], [n, h], [n, a]).
    inv_bufs: Vec<wgpu::Buffer>,
    inv_bg: usize,
    state: wgpu::Buffer,
    recorder: Recorder,
    bind_groups: Vec<wgpu::BindGroup>,
    net_bg: usize,
    step_bg: usize,
    rng_bg: usize,
}

const NONE: u32 = u32::MAX;
const PREDICT_NOISE: u32 = 1;
const FINAL_CLAMP: u32 = 2;
const KEEP_X0: u32 = 4;
const VELOCITY: u32 = 8;
const EDM_PREDICT: u32 = 16;
const EDM_CORRECT: u32 = 32;
const LEGACY_DDPM: u32 = 64;
const SPLIT: u32 = 128;

/// EDM's `c_skip, c_out, c_in` at `sigma` in torch's f32 order
/// (`sigma_data ** 2` a Python float).
fn edm_pre(sigma: f32, sigma_data: f64) -> (f32, f32, f32) {
    let sd2 = (sigma_data * sigma_data) as f32;
    let den = sd2 + sigma * sigma;
    (
        sd2 / den,
        sigma * sigma_data as f32 / den.sqrt(),
        1.0 / den.sqrt(),
    )
}

/// A CleanDiffuser policy loaded onto a device.
pub struct CleanDiffuser {
    /// GL: the turn for freeing this model's buffers (see `DropTurn`);
    /// first and last so every other field drops between them.
    _turn_take: crate::gpu::DropTurn,
    gpu: Arc<Gpu>,
    pub meta: ModelMeta,
    pub cfg: CdConfig,
    pub net: Box<dyn Net>,
    schedule: NoiseSchedule,
    pub alpha_table: Vec<f32>,
    pub sigma_table: Vec<f32>,
    default_solver: Solver,
    temb: wgpu::Buffer,
    pub invdyn: Option<InvDyn>,
    /// The dataset normalisers the file carries (`convert --normalizer`;
    /// `Empty` where it has none): [`policy::ChunkPolicy`] applies them.
    pub obs_normalizer: CdNormalizer,
    pub action_normalizer: CdNormalizer,
    gemm: GemmCaps,
    /// Time every dispatch of later calls (`CdOutput::profile`).
    profiling: std::sync::atomic::AtomicBool,
    plans: crate::gpu::PlanCache<PlanKey, Plan>,
    /// Bytes of the buffers created at load (weights and tables).
    weight_bytes: u64,
    _turn_give: crate::gpu::DropTurn,
}

/// `rows` rows of `width` values at the padded stride `pad4(width)`: the
/// rows of `src` first, zeros after (the unconditional CFG half, the null
/// condition).
fn padded_condition(src: &[f32], width: usize, rows: usize) -> Vec<f32> {
    let ld = dit1d::pad4(width);
    let mut v = vec![0.0f32; rows.max(1) * ld];
    for (r, row) in src.chunks_exact(width.max(1)).take(rows).enumerate() {
        v[r * ld..r * ld + width].copy_from_slice(row);
    }
    v
}

fn check_len(name: &str, v: &[f32], want: usize, shape: &str) -> Result<()> {
    if v.len() != want {
        return Err(Error::input(
            name,
            format!("has {} values: expected {shape} = {want}", v.len()),
        ));
    }
    finite(name, v)
}

impl CleanDiffuser {
    pub fn open(gpu: Arc<Gpu>, path: impl AsRef<Path>) -> Result<Self> {
        Self::from_file(gpu, &ModelFile::open(path)?)
    }

    /// The shape of one sample (`CdOutput::x0` is [n, ..this]): `[act]`,
    /// `[horizon, in]` or `[horizon, act]`.
    pub fn sample_shape(&self) -> Vec<usize> {
        self.cfg.backbone.sample_shape()
    }

    /// Values of one sample's condition (`CdRequest::condition` is [n,
    /// this]; 0 for an unconditional model).
    pub fn cond_dim(&self) -> usize {
        self.cfg.backbone.cond_dim()
    }

    /// Every check loading `file` makes before the device: architecture,
    /// config, call defaults and tensors.
    pub fn check_file(file: &ModelFile) -> Result<CdConfig> {
        Self::checked(file).map(|(cfg, _)| cfg)
    }

    /// The (obs, action) normalisers `file` carries, checked as loading
    /// checks them (`Empty` where it has none).
    pub fn file_normalizers(file: &ModelFile) -> Result<(CdNormalizer, CdNormalizer)> {
        Self::checked(file).map(|(_, n)| n)
    }

    /// [`Self::check_file`], with the normalisers it reads.
    fn checked(file: &ModelFile) -> Result<(CdConfig, (CdNormalizer, CdNormalizer))> {
        let bad = |reason: String| Error::BadMetadata {
            path: file.path.clone(),
            reason,
        };
        if !ARCHITECTURES.contains(&file.meta.architecture.as_str()) {
            return Err(bad(format!(
                "architecture {:?} is not a CleanDiffuser policy ({})",
                file.meta.architecture,
                ARCHITECTURES.join(", ")
            )));
        }
        let cfg: CdConfig = serde_json::from_value(file.meta.config.clone())
            .map_err(|e| bad(format!("config of a {} model: {e}", file.meta.architecture)))?;
        cfg.validate().map_err(bad)?;
        if cfg.architecture() != file.meta.architecture {
            return Err(bad(format!(
                "backbone {} does not match architecture {:?}",
                cfg.architecture(),
                file.meta.architecture
            )));
        }
        let d = &file.meta.diffusion;
        // The file's fault, not an option the caller gave.
        (d.sampler.parse::<Solver>()).map_err(|e| bad(format!("default sampler: {e}")))?;
        // The defaults are checked as a call's values are.
        if d.steps == 0
            || d.steps > MAX_STEPS
            || !d.guidance.is_finite()
            || d.guidance.abs() > MAX_GUIDANCE
        {
            return Err(bad(format!(
                "default steps {} (1 to {MAX_STEPS}) and guidance {} (finite, within +-{MAX_GUIDANCE})",
                d.steps, d.guidance
            )));
        }
        StepSchedule::parse(&d.schedule).map_err(|e| bad(format!("default schedule: {e}")))?;
        // Normaliser tensors are optional and checked as statistics below.
        if let Some((k, t)) = (file.tensors.iter())
            .find(|(k, t)| CdNormalizer::is_tensor_name(k) && t.shape.len() != 1)
        {
            return Err(bad(format!(
                "tensor `{k}` has shape {:?}: a normaliser statistic is 1-D",
                t.shape
            )));
        }
        let mut expected = cfg.expected_tensors();
        expected.extend(
            (file.tensors.iter())
                .filter(|(k, _)| CdNormalizer::is_tensor_name(k))
                .map(|(k, t)| Expected {
                    required: false,
                    ..Expected::required(k.clone(), &t.shape)
                }),
        );
        file.check(&expected)?;
        let normalizers = Self::normalizers_of(file, &cfg)?;
        Ok((cfg, normalizers))
    }

    /// The file's (obs, action) normalisers, each pair complete and each
    /// width the model's where the config fixes it (the action; the
    /// observation frame of a windowed condition).
    fn normalizers_of(file: &ModelFile, cfg: &CdConfig) -> Result<(CdNormalizer, CdNormalizer)> {
        let bad = |reason: String| Error::BadMetadata {
            path: file.path.clone(),
            reason,
        };
        let stats: std::collections::BTreeMap<String, Vec<f32>> = (file.tensors.iter())
            .filter(|(k, _)| CdNormalizer::is_tensor_name(k))
            .map(|(k, t)| (k.clone(), t.data.clone()))
            .collect();
        let side = |name: &str| {
            CdNormalizer::from_stats(name, &stats).map_err(|e| bad(format!("normalizer: {e}")))
        };
        let (obs, action) = (side("obs")?, side("action")?);
        let planner = cfg.invdyn.is_some() || cfg.diffusion.fix_mask.is_some();
        if planner && (obs.dim().is_some() || action.dim().is_some()) {
            return Err(bad(
                "normalizer.* on a planner (inverse dynamics or a fix_mask prior), whose samples \
                 are states: the normalisers serve ChunkPolicy, which takes action models"
                    .into(),
            ));
        }
        let widths = [
            ("obs", &obs, cfg.backbone.condition_frames().map(|f| f.1)),
            (
                "action",
                &action,
                cfg.backbone.sample_shape().last().copied(),
            ),
        ];
        for (name, n, want) in widths {
            if let (Some(d), Some(w)) = (n.dim(), want) {
                if d != w {
                    return Err(bad(format!(
                        "normalizer.{name}_* has {d} values per row: expected the model's {w}"
                    )));
                }
            }
        }
        let cond = cfg.backbone.cond_dim();
        if let Some(d) = obs.dim().filter(|&d| cond == 0 || !cond.is_multiple_of(d)) {
            return Err(bad(format!(
                "normalizer.obs_* has {d} values per frame: expected a width that divides the \
                 model's condition of {cond} (To frames)"
            )));
        }
        Ok((obs, action))
    }

    pub fn from_file(gpu: Arc<Gpu>, file: &ModelFile) -> Result<Self> {
        // GL: one API call at a time (Gpu::serial).
        let serial_gpu = gpu.clone();
        let _serial = serial_gpu.serial();
        gpu.check_alive("loading a model")?;
        let bytes_before = gpu.created.bytes();
        let (cfg, (obs_normalizer, action_normalizer)) = Self::checked(file)?;
        let default_solver: Solver = file.meta.diffusion.sampler.parse()?;
        let schedule: NoiseSchedule = cfg.diffusion.noise_schedule.parse()?;
        let (_, alpha_table, sigma_table) = sde::tables(schedule, cfg.diffusion.diffusion_steps);
        let net = backbone::load(&gpu, file, &cfg.backbone, cfg.diffusion.diffusion_steps)?;
        // The step kernel's time-embedding binding; unused (a stub) where
        // the backbone computes its time rows per call.
        let temb = match net.time_table() {
            Some(table) => gpu.upload("cd time embeddings", table),
            None => gpu.storage("cd unused time table", 16),
        };
        let invdyn = match &cfg.invdyn {
            Some(c) => Some(InvDyn::load(&gpu, file, c.clone())?),
            None => None,
        };
        let weight_bytes = gpu.created.bytes().saturating_sub(bytes_before);
        Ok(CleanDiffuser {
            _turn_take: crate::gpu::DropTurn::Take(gpu.clone()),
            _turn_give: crate::gpu::DropTurn::Give(gpu.clone()),
            profiling: Default::default(),
            invdyn,
            obs_normalizer,
            action_normalizer,
            gemm: GemmCaps::of(&gpu),
            gpu,
            meta: file.meta.clone(),
            cfg,
            net,
            schedule,
            alpha_table,
            sigma_table,
            default_solver,
            temb,
            plans: Default::default(),
            weight_bytes,
        })
    }

    /// GPU memory a sample call of `n` samples allocates (the file's solver
    /// and steps, both CFG halves, GPU noise), measured by building that
    /// call's buffers once; they are dropped again.
    pub fn memory_report(&self, n: usize) -> Result<serde_json::Value> {
        // GL: one API call at a time (Gpu::serial).
        let _serial = self.gpu.serial();
        if n == 0 {
            return Err(Error::input("n", "is 0: expected at least one sample"));
        }
        let per = self.cfg.backbone.per();
        crate::engine::check_result_size(n, per)?;
        let d = &self.meta.diffusion;
        let (_, prog) = self.program(
            self.default_solver,
            d.steps,
            StepSchedule::parse(&d.schedule)?,
            self.cfg.temperature,
            0,
            None,
        )?;
        let key = PlanKey {
            n,
            passes: 2,
            noise_slots: 1,
            evals: if self.net.buffers_per_eval() {
                prog.evaluations()
            } else {
                0
            },
        };
        // A call past the binding limit runs in parts of the largest size
        // that fits, and a last, smaller part: a plan of each.
        let part = self.part_size(key).max(1).min(n);
        let last = n % part;
        crate::gpu::call_memory(
            &self.gpu,
            n,
            self.weight_bytes,
            || {
                let whole = self.build_plan(PlanKey { n: part, ..key })?;
                let rest = (last > 0)
                    .then(|| self.build_plan(PlanKey { n: last, ..key }))
                    .transpose()?;
                Ok((whole, rest))
            },
            |_| n.div_ceil(part),
        )
    }

    /// Drops the buffers and bind groups built for earlier call shapes
    /// (the next call of each shape builds them again).
    pub fn clear_plans(&self) {
        // GL: one API call at a time (Gpu::serial).
        let _serial = self.gpu.serial();
        self.plans.clear();
    }

    /// Keeps the buffers of at most `n` call shapes (default
    /// [`crate::gpu::DEFAULT_PLANS`]), dropping the least recently used; 0
    /// counts as 1, since a call's own buffers stay until the next call.
    pub fn set_plan_capacity(&self, n: usize) {
        // GL: one API call at a time (Gpu::serial).
        let _serial = self.gpu.serial();
        self.plans.set_capacity(n);
    }

    /// Call shapes whose buffers are held now.
    pub fn cached_plans(&self) -> usize {
        self.plans.len()
    }

    pub fn gpu(&self) -> &Arc<Gpu> {
        &self.gpu
    }

    /// Time every dispatch of later `sample` calls with timestamp queries
    /// (where the adapter has them): `CdOutput::profile`.
    pub fn set_profiling(&self, on: bool) {
        self.profiling
            .store(on, std::sync::atomic::Ordering::Relaxed);
    }

    /// How this model's calls are submitted: `submits().set_dispatches_per_submit`
    /// bounds each submit, and `submits().cancel()` (from any thread) ends
    /// the calls in flight at their next submit boundary.
    pub fn submits(&self) -> &Arc<crate::gpu::Submits> {
        &self.plans.submits
    }

    pub fn noise_schedule(&self) -> NoiseSchedule {
        self.schedule
    }

    fn plan(&self, key: PlanKey) -> Result<Arc<Mutex<Plan>>> {
        self.plans.get_or_build(key, || self.build_plan(key))
    }

    /// A call shape's state layout and its largest binding in bytes.
    fn plan_size(&self, key: PlanKey) -> (Layout, u64) {
        let per = self.cfg.backbone.per();
        let inv_len = self
            .invdyn
            .as_ref()
            .map_or(0, |i| key.n * dit1d::pad4(2 * i.cfg.o_dim));
        let layout = Layout::new(key.n * per, per, key.noise_slots, inv_len);
        let net_bytes = self.net.largest_buffer(key.n * key.passes, key.evals);
        // The inverse dynamics' widest layer is bound whole too.
        let inv_bytes = (self.invdyn.iter())
            .flat_map(|i| i.layers.iter().map(|l| l.n))
            .map(|width| (key.n * dit1d::pad4(width) * 4) as u64)
            .max()
            .unwrap_or(0);
        (
            layout,
            (layout.total as u64 * 4).max(net_bytes).max(inv_bytes),
        )
    }

    /// The most samples of `key`'s shape one plan holds within the
    /// binding limit (0: not even one).
    fn part_size(&self, key: PlanKey) -> usize {
        let fits = |n: usize| self.plan_size(PlanKey { n, ..key }).1 <= self.gpu.max_binding();
        if fits(key.n) {
            return key.n;
        }
        // Sizes grow with n: the largest n that fits, by bisection.
        let (mut lo, mut hi) = (0, key.n);
        while lo + 1 < hi {
            let mid = lo + (hi - lo) / 2;
            if fits(mid) {
                lo = mid;
            } else {
                hi = mid;
            }
        }
        lo
    }

    /// The buffers and bind groups of one call shape.
    fn build_plan(&self, key: PlanKey) -> Result<Plan> {
        let gpu = &self.gpu;
        let (layout, biggest) = self.plan_size(key);
        let rows = key.n * key.passes;
        if biggest > gpu.max_binding() {
            return Err(Error::TooLarge(format!(
                "{} samples need a {biggest}-byte buffer; this device binds at most {} bytes ({})",
                key.n,
                gpu.max_binding(),
                gpu.adapter.name
            )));
        }
        let bufs = self.net.buffers(gpu, rows, key.evals);
        let state = gpu.storage("cd sampler state", layout.total as u64 * 4);
        let inv_bufs = self
            .invdyn
            .iter()
            .flat_map(|i| i.layers.iter().map(|l| l.n))
            .map(|width| {
                gpu.storage(
                    "cd inverse dynamics",
                    (key.n * dit1d::pad4(width) * 4) as u64,
                )
            })
            .collect();
        let mut plan = Plan {
            layout,
            rows,
            bufs,
            inv_bufs,
            inv_bg: 0,
            state,
            recorder: Recorder::new(gpu.clone(), 64).with_submits(self.plans.submits.clone()),
            bind_groups: Vec::new(),
            net_bg: 0,
            step_bg: 0,
            rng_bg: 0,
        };
        self.rebind(&mut plan);
        Ok(plan)
    }

    fn rebind(&self, plan: &mut Plan) {
        let gpu = &self.gpu;
        let params = &plan.recorder.params;
        plan.bind_groups.clear();
        plan.net_bg = self
            .net
            .bind(gpu, params, &*plan.bufs, &mut plan.bind_groups);
        plan.step_bg = plan.bind_groups.len();
        plan.bind_groups.push(gpu.bind(
            Kernel::CdSde,
            params,
            &[
                self.net.output(&*plan.bufs),
                &self.temb,
                &plan.state,
                self.net.input(&*plan.bufs),
            ],
        ));
        plan.rng_bg = plan.bind_groups.len();
        plan.bind_groups
            .push(gpu.bind(Kernel::Rng, params, &[&plan.state]));
        // Inverse dynamics: [obs, x0 row 1] rows at the state's offset 0.
        plan.inv_bg = plan.bind_groups.len();
        if let Some(inv) = &self.invdyn {
            for (i, l) in inv.layers.iter().enumerate() {
                let src = if i == 0 {
                    &plan.state
                } else {
                    &plan.inv_bufs[i - 1]
                };
                plan.bind_groups.push(gpu.bind(
                    Kernel::Linear,
                    params,
                    &[src, &l.weight, &l.bias, &plan.inv_bufs[i]],
                ));
            }
        }
    }

    /// Writes a call's network-side inputs ([`Net::stage`]).
    #[allow(clippy::too_many_arguments)]
    fn stage_inputs(
        &self,
        plan: &Plan,
        cond: &[f32],
        n: usize,
        passes: usize,
        conditional: bool,
        times: &[NetTime],
        ds: &mut Vec<Dispatch>,
    ) {
        let stage = Stage {
            queue: &self.gpu.queue,
            gemm: &self.gemm,
            net_bg: plan.net_bg,
            cond,
            n,
            passes,
            conditional,
            times,
        };
        self.net.stage(&stage, &*plan.bufs, ds);
    }

    /// One network evaluation's dispatches (`eval`: its index in the call,
    /// at network time `t`; the first `cond_rows` rows conditional).
    fn encode_eval(
        &self,
        plan: &Plan,
        eval: usize,
        t: NetTime,
        cond_rows: usize,
        ds: &mut Vec<Dispatch>,
    ) {
        self.net
            .encode(&self.gemm, plan.net_bg, plan.rows, eval, t, cond_rows, ds);
    }

    /// One backbone evaluation on `x` [n, act] at integer step `k` with
    /// condition [n, obs] (None: zeros): `trace_out` of a fixture. One submit.
    pub fn predict(&self, x: &[f32], k: usize, condition: Option<&[f32]>) -> Result<Vec<f32>> {
        let levels = self.cfg.diffusion.diffusion_steps;
        if levels == 0 {
            return Err(Error::input(
                "k",
                "this model's time is continuous: use predict_at with NetTime::Float",
            ));
        }
        if k >= levels {
            return Err(Error::input(
                "k",
                format!("step {k}: expected 0 to {}", levels - 1),
            ));
        }
        self.predict_at(x, NetTime::Int(k as i64), condition)
    }

    /// One backbone evaluation on `x` [n, per] at network time `t`, with
    /// the condition [n, cond] before the condition net (None: the null
    /// condition). One submit.
    pub fn predict_at(&self, x: &[f32], t: NetTime, condition: Option<&[f32]>) -> Result<Vec<f32>> {
        // GL: one API call at a time (Gpu::serial).
        let _serial = self.gpu.serial();
        let bc = &self.cfg.backbone;
        let per = bc.per();
        let n = x.len() / per.max(1);
        let sample = bc.sample_shape();
        if n == 0 || !x.len().is_multiple_of(per.max(1)) {
            return Err(Error::input(
                "x",
                format!(
                    "has {} values: expected [n, {}] with n >= 1, a multiple of {per}",
                    x.len(),
                    sample
                        .iter()
                        .map(|d| d.to_string())
                        .collect::<Vec<_>>()
                        .join(", ")
                ),
            ));
        }
        if let Some(cv) = condition {
            check_len(
                "condition",
                cv,
                n * bc.cond_dim(),
                &format!("[n={n}, {}]", bc.cond_dim()),
            )?;
        }
        finite("x", x)?;
        if self.net.integer_steps_only() && matches!(t, NetTime::Float(_)) {
            return Err(Error::input("t", "the MLP backbones take integer steps"));
        }
        // The MLPs index a table of T rows with the step; a discrete
        // process's steps are 0..T for every backbone.
        let levels = self.cfg.diffusion.diffusion_steps;
        match t {
            NetTime::Int(k) if levels > 0 && !(0..levels as i64).contains(&k) => {
                return Err(Error::input(
                    "t",
                    format!("step {k}: expected 0 to {}", levels - 1),
                ))
            }
            NetTime::Int(k) if levels == 0 && k < 0 => {
                return Err(Error::input("t", format!("step {k}: expected 0 or more")))
            }
            NetTime::Float(f) if !f.is_finite() => {
                return Err(Error::input("t", format!("{f}: expected a finite time")))
            }
            _ => {}
        }
        let plan = self.plan(PlanKey {
            n,
            passes: 1,
            noise_slots: 1,
            evals: 1,
        })?;
        let mut plan = plan.lock().unwrap();
        let plan = &mut *plan;
        let Io {
            ld_in,
            ld_out: ldo,
            seg,
            ..
        } = self.net.io();
        let mut ds = Vec::new();
        let zeros = vec![0.0; n * bc.cond_dim()];
        let tokens = per / seg;
        // The input rows: the MLP's hold the condition and time embedding
        // beside x (written whole below); DiT's time and condition rows are
        // staged, with their dispatches, like a sample call's.
        let cond = condition.unwrap_or(&zeros);
        let mut input = match self.net.predict_input(cond, n, t) {
            Some(v) => v,
            None => {
                self.stage_inputs(plan, cond, n, 1, condition.is_some(), &[t], &mut ds);
                vec![0.0f32; n * tokens * ld_in]
            }
        };
        for r in 0..n * tokens {
            input[r * ld_in..r * ld_in + seg].copy_from_slice(&x[r * seg..(r + 1) * seg]);
        }
        self.gpu
            .queue
            .write_buffer(self.net.input(&*plan.bufs), 0, bytemuck::cast_slice(&input));
        self.encode_eval(plan, 0, t, if condition.is_some() { n } else { 0 }, &mut ds);
        if !plan.recorder.ensure_capacity(ds.len() as u64) {
            self.rebind(plan);
        }
        let rows = n * tokens;
        let out = plan.recorder.run(
            &plan.bind_groups,
            &ds,
            &[(self.net.output(&*plan.bufs), 0, (rows * ldo * 4) as u64)],
        )?;
        let prediction: Vec<f32> = (0..rows)
            .flat_map(|r| out[r * ldo..r * ldo + seg].to_vec())
            .collect();
        crate::error::finite_output("prediction", &prediction)?;
        Ok(prediction)
    }

    /// A checked call as consecutive calls of at most `part` samples: each
    /// input's rows are sliced (`step_noise` per draw), the results joined.
    fn sample_in_parts(
        &self,
        r: &CdRequest,
        part: usize,
        row0: usize,
        call: u64,
    ) -> Result<CdOutput> {
        let n = r.n;
        let per = self.cfg.backbone.per();
        // Rows a..b of an [n, width] input.
        let rows = |v: &[f32], a: usize, b: usize| {
            let width = v.len() / n;
            v[a * width..b * width].to_vec()
        };
        let mut joined: Option<CdOutput> = None;
        for a in (0..n).step_by(part) {
            let b = (a + part).min(n);
            let condition = rows(r.condition, a, b);
            let prior = r.prior.map(|p| rows(p, a, b));
            let init_noise = r.init_noise.map(|x| rows(x, a, b));
            let step_noise = r.step_noise.map(|z| {
                let draws = z.len() / (n * per);
                (0..draws)
                    .flat_map(|d| z[(d * n + a) * per..(d * n + b) * per].to_vec())
                    .collect::<Vec<f32>>()
            });
            let obs = r.obs.map(|o| rows(o, a, b));
            let reference = r.warm_start.map(|w| rows(w.reference, a, b));
            let sub = CdRequest {
                condition: &condition,
                n: b - a,
                prior: prior.as_deref(),
                init_noise: init_noise.as_deref(),
                step_noise: step_noise.as_deref(),
                obs: obs.as_deref(),
                warm_start: r
                    .warm_start
                    .zip(reference.as_deref())
                    .map(|(w, reference)| WarmStart { reference, ..w }),
                ..r.clone()
            };
            let out = self
                .sample_rows(&sub, row0 + a, call)
                .map_err(|e| match e {
                    // `done` counts the earlier parts' dispatches too.
                    Error::Cancelled { done } => Error::Cancelled {
                        done: done + joined.as_ref().map_or(0, |j| j.stats.dispatches),
                    },
                    e => e,
                })?;
            match &mut joined {
                None => joined = Some(out),
                Some(j) => {
                    j.x0.extend(out.x0);
                    if let (Some(ja), Some(oa)) = (&mut j.action, out.action) {
                        ja.extend(oa);
                    }
                    let (js, os) = (&mut j.stats, out.stats);
                    js.dispatches += os.dispatches;
                    js.passes += os.passes;
                    js.submits += os.submits;
                    js.readbacks += os.readbacks;
                    js.chunks += os.chunks;
                    js.network_dispatches += os.network_dispatches;
                    j.profile.extend(out.profile);
                }
            }
        }
        Ok(joined.expect("n >= 1 gives a part"))
    }

    /// Refuses what a legacy pipeline would ignore, rather than a call
    /// silently running without it (the CLI refuses the same flags).
    fn refuse_unused(&self, r: &CdRequest) -> Result<()> {
        let t = self.cfg.diffusion.diffusion_steps;
        match self.cfg.diffusion.class {
            SdeClass::Ddpm => {
                if let Some(steps) = r.steps.filter(|&s| s != t) {
                    return Err(Error::option(
                        "steps",
                        format!(
                            "{steps}: a legacy DDPM model runs all its T = {t} levels (upstream \
                             warns and uses T); leave steps unset or give {t}"
                        ),
                    ));
                }
                if r.step_schedule.is_some() {
                    return Err(Error::option(
                        "step_schedule",
                        "legacy DDPM sampling runs every level; it has no step schedule",
                    ));
                }
            }
            SdeClass::Edm => {
                if r.temperature.is_some() {
                    return Err(Error::option(
                        "temperature",
                        "legacy EDM sampling starts from noise at sigma_max; it has no temperature",
                    ));
                }
                if r.step_schedule.is_some() {
                    return Err(Error::option(
                        "step_schedule",
                        "legacy EDM sampling steps through its Karras sigmas; it has no step \
                         schedule",
                    ));
                }
            }
            _ => {}
        }
        Ok(())
    }

    /// The step schedule, coefficients and start of a call.
    pub fn program(
        &self,
        solver: Solver,
        steps: usize,
        schedule: StepSchedule,
        temperature: f32,
        diffusion_x: usize,
        warm_level: Option<f64>,
    ) -> Result<(Coeffs, Steps)> {
        if steps == 0 || steps > MAX_STEPS {
            return Err(Error::option(
                "steps",
                format!("{steps}: expected 1 to {MAX_STEPS}"),
            ));
        }
        if diffusion_x > MAX_STEPS {
            return Err(Error::option(
                "diffusion_x",
                format!("{diffusion_x}: expected at most {MAX_STEPS}"),
            ));
        }
        if !(0.0..=MAX_TEMPERATURE).contains(&temperature) {
            return Err(Error::option(
                "temperature",
                format!(
                    "{temperature}: expected 0 to {MAX_TEMPERATURE} (it scales the initial \
                     noise; 0 starts from zero)"
                ),
            ));
        }
        let class = self.cfg.diffusion.class;
        let allowed: &[Solver] = match class {
            SdeClass::ContinuousRectifiedFlow => &[Solver::Euler],
            SdeClass::Ddpm => &[Solver::Ddpm],
            SdeClass::Edm => &[Solver::Euler, Solver::Heun],
            _ => &Solver::ALL[..8],
        };
        if !allowed.contains(&solver) {
            return Err(Error::option(
                "solver",
                format!(
                    "{}: a {} model takes {}",
                    solver.name(),
                    class.name(),
                    allowed
                        .iter()
                        .map(|s| s.name())
                        .collect::<Vec<_>>()
                        .join(", ")
                ),
            ));
        }
        if class == SdeClass::Ddpm {
            // Legacy DDPM: all T levels whatever `steps` says (as upstream,
            // which warns and uses T); no warm start. Diffusion-X is
            // `sample_x`'s `extra_sample_steps` (DiffusionBC: 8).
            if warm_level.is_some() {
                return Err(Error::option("warm_start", "legacy DDPM sampling has none"));
            }
            let (beta, alpha, bar) =
                sde::legacy_ddpm_tables(self.schedule, self.cfg.diffusion.diffusion_steps);
            let c = Coeffs::legacy(&bar);
            let mut p = Steps::default();
            p.ops.push(Op::Start {
                ref_coef: None,
                noise: temperature,
            });
            sde::legacy_ddpm(
                &mut p,
                &c,
                &beta,
                &alpha,
                &bar,
                self.cfg.diffusion.predict_noise,
                diffusion_x,
            );
            return Ok((c, p));
        }
        if class == SdeClass::Edm {
            // Legacy EDM: no temperature, warm start or step schedule.
            if warm_level.is_some() {
                return Err(Error::option("warm_start", "legacy EDM sampling has none"));
            }
            let e = self.cfg.diffusion.edm.expect("validated");
            let sigmas = sde::edm_sigmas(steps, e.sigma_min, e.sigma_max, e.rho);
            let mut p = Steps::default();
            p.ops.push(Op::Start {
                ref_coef: None,
                noise: sigmas[0],
            });
            // Diffusion-X is `sample_x`'s extra Euler steps at the last level.
            sde::edm(&mut p, &sigmas, solver == Solver::Heun, diffusion_x);
            return Ok((Coeffs::flow(&sigmas), p));
        }
        let mut p = Steps::default();
        let c = match class {
            SdeClass::DiscreteDiffusionSDE => {
                let t = self.cfg.diffusion.diffusion_steps;
                // Warm start: k = int(level T) levels, x = ref alpha[k] + sigma[k] z.
                let levels = match warm_level {
                    None => {
                        p.ops.push(Op::Start {
                            ref_coef: None,
                            noise: temperature,
                        });
                        t
                    }
                    Some(level) => {
                        let k = (level * t as f64) as i64;
                        if !level.is_finite() || k < 1 || k >= t as i64 {
                            return Err(Error::option(
                                "warm_start_forward_level",
                                format!(
                                    "{level}: int(level * {t}) must be 1 to {} (a diffusion level below T)",
                                    t - 1
                                ),
                            ));
                        }
                        let k = k as usize;
                        p.ops.push(Op::Start {
                            ref_coef: Some(self.alpha_table[k]),
                            noise: self.sigma_table[k],
                        });
                        k
                    }
                };
                Coeffs::new(
                    schedule.discrete(levels - 1, steps + 1),
                    &self.alpha_table,
                    &self.sigma_table,
                )
            }
            SdeClass::ContinuousDiffusionSDE => {
                let eps = sde::EPSILON;
                let mut hi = match self.schedule {
                    NoiseSchedule::Cosine => 0.9946f32,
                    NoiseSchedule::Linear => 1.0,
                };
                match warm_level {
                    None => p.ops.push(Op::Start {
                        ref_coef: None,
                        noise: temperature,
                    }),
                    // t* = eps + level (1 - eps); x = ref alpha(t*) + sigma(t*) z.
                    Some(level) => {
                        if !level.is_finite() || level <= 0.0 || level > 1.0 {
                            return Err(Error::option(
                                "warm_start_forward_level",
                                format!("{level}: expected a level in (0, 1]"),
                            ));
                        }
                        hi = (eps as f64 + level * (1.0 - eps as f64)) as f32;
                        let (a, s) = sde::alpha_sigma(self.schedule, hi);
                        p.ops.push(Op::Start {
                            ref_coef: Some(a),
                            noise: s,
                        });
                    }
                }
                Coeffs::continuous(&schedule.continuous(eps, hi, steps + 1), self.schedule)
            }
            SdeClass::Edm | SdeClass::Ddpm => unreachable!("returned above"),
            SdeClass::ContinuousRectifiedFlow => {
                let final_t = match warm_level {
                    None => {
                        p.ops.push(Op::Start {
                            ref_coef: None,
                            noise: temperature,
                        });
                        1.0
                    }
                    // x1 = z level + ref (1 - level), and the flow from t = level.
                    Some(level) => {
                        if !level.is_finite() || level <= 0.0 || level > 1.0 {
                            return Err(Error::option(
                                "warm_start_forward_level",
                                format!("{level}: expected a level in (0, 1]"),
                            ));
                        }
                        let l = level as f32;
                        p.ops.push(Op::Start {
                            ref_coef: Some(1.0 - l),
                            noise: l,
                        });
                        l
                    }
                };
                Coeffs::flow(&schedule.continuous(0.0, final_t, steps + 1))
            }
        };
        sde::record(solver, &mut p, &c, diffusion_x);
        Ok((c, p))
    }

    /// `Discrete/ContinuousDiffusionSDE.sample`: one submit, one readback;
    /// a call too large for one binding runs as parts of as many samples as
    /// fit, one submit each, with the rows a single call would give.
    pub fn sample(&self, r: &CdRequest) -> Result<CdOutput> {
        // A cancel from here on ends this call, parts included (Submits::cancel).
        let call = self.plans.submits.generation();
        self.sample_rows(r, 0, call)
    }

    /// A call's guidance and step program from its settings (the model
    /// file's solver, steps, guidance and schedule and the config's
    /// temperature where it gives none), each checked.
    fn settings(&self, r: &CdRequest) -> Result<(f32, Coeffs, Steps)> {
        let d = &self.meta.diffusion;
        let w = crate::engine::checked_guidance("w_cfg", r.w_cfg, d.guidance)?;
        self.refuse_unused(r)?;
        let step_schedule = match r.step_schedule {
            Some(s) => s,
            None => StepSchedule::parse(&d.schedule)?,
        };
        let (coeffs, prog) = self.program(
            r.solver.unwrap_or(self.default_solver),
            r.steps.unwrap_or(d.steps),
            step_schedule,
            r.temperature.unwrap_or(self.cfg.temperature),
            r.diffusion_x,
            r.warm_start.map(|ws| ws.level),
        )?;
        Ok((w, coeffs, prog))
    }

    /// [`Self::sample`] for samples `row0..row0 + r.n` of a larger call (the
    /// GPU noise is keyed by the row).
    fn sample_rows(&self, r: &CdRequest, row0: usize, call: u64) -> Result<CdOutput> {
        // GL: one API call at a time (Gpu::serial).
        let _serial = self.gpu.serial();
        let bc = &self.cfg.backbone;
        let (n, per) = (r.n, bc.per());
        let shape = format!(
            "[n={n}, {}]",
            bc.sample_shape()
                .iter()
                .map(|d| d.to_string())
                .collect::<Vec<_>>()
                .join(", ")
        );
        if n == 0 {
            return Err(Error::input("n", "is 0: expected at least one sample"));
        }
        crate::engine::check_result_size(n, per)?;
        check_len(
            "condition",
            r.condition,
            n * bc.cond_dim(),
            &format!("[n={n}, cond={}]", bc.cond_dim()),
        )?;
        let (w, coeffs, prog) = self.settings(r)?;
        if let Some(ws) = r.warm_start {
            check_len("warm_start_reference", ws.reference, n * per, &shape)?;
        }
        // The model's own fix_mask (model.json) applies unless the call
        // gives one; a mask needs its prior, as upstream's `sample(prior,
        // ...)` always takes one.
        let (prior, fix_mask) = match (r.prior, r.fix_mask, &self.cfg.diffusion.fix_mask) {
            (None, None, None) => (None, None),
            (None, None, Some(m)) => {
                return Err(Error::input(
                    "prior",
                    format!(
                        "is missing: this model's fix_mask (from its model.json) keeps {} of \
                         each sample's {per} values at the prior, so give prior {shape} (a \
                         Decision Diffuser planner's row 0 is the current observation; with \
                         it, a fix_mask of zeros samples unmasked)",
                        m.iter().filter(|&&v| v != 0.0).count()
                    ),
                ))
            }
            (Some(p), None, Some(m)) => (Some(p), Some(m.as_slice())),
            (Some(p), Some(m), _) => (Some(p), Some(m)),
            (None, Some(_), _) => {
                return Err(Error::input(
                    "prior",
                    "is missing: a call that gives fix_mask gives its prior too",
                ))
            }
            (Some(_), None, None) => {
                return Err(Error::input(
                    "fix_mask",
                    "is missing: this model has no fix_mask of its own, so a call that \
                     gives a prior gives its fix_mask too",
                ))
            }
        };
        if let (Some(p), Some(m)) = (prior, fix_mask) {
            check_len("prior", p, n * per, &shape)?;
            check_len(
                "fix_mask",
                m,
                per,
                &shape.replacen(&format!("n={n}, "), "", 1),
            )?;
        }
        let draws = prog.draws();
        match (r.init_noise, r.step_noise) {
            (None, None) => {}
            (Some(x), z) => {
                check_len("init_noise", x, n * per, &shape)?;
                let rows = draws - 1;
                if z.is_none() && rows > 0 {
                    return Err(Error::input(
                        "step_noise",
                        format!(
                            "missing: this solver draws {rows} more time(s) after init_noise \
                             (expected [{rows}, {}); give step_noise with init_noise, or \
                             neither (then both are drawn from the seed)",
                            &shape[1..]
                        ),
                    ));
                }
                let z = z.unwrap_or(&[]);
                check_len(
                    "step_noise",
                    z,
                    rows * n * per,
                    &format!("[{rows}, {}", &shape[1..]),
                )?;
            }
            (None, Some(_)) => return Err(Error::input(
                "init_noise",
                "give init_noise with step_noise, or neither (then both are drawn from the seed)",
            )),
        }
        let inv = match (&self.invdyn, r.obs) {
            (_, None) => None,
            (Some(i), Some(o)) => {
                check_len(
                    "obs",
                    o,
                    n * i.cfg.o_dim,
                    &format!("[n={n}, o_dim={}]", i.cfg.o_dim),
                )?;
                Some(i)
            }
            (None, Some(_)) => {
                return Err(Error::input(
                    "obs",
                    "this model has no inverse dynamics (its action comes from the plan)",
                ))
            }
        };
        let injected = r.init_noise.is_some();
        let (passes, conditional) = crate::engine::guidance_passes(w);
        let key = PlanKey {
            n,
            passes,
            noise_slots: if injected { draws } else { 1 },
            evals: if self.net.buffers_per_eval() {
                prog.evaluations()
            } else {
                0
            },
        };
        let part = self.part_size(key);
        if part == 0 {
            let (_, one) = self.plan_size(PlanKey { n: 1, ..key });
            return Err(Error::TooLarge(format!(
                "not even one sample fits: one needs a {one}-byte buffer; this device binds \
                 at most {} bytes ({})",
                self.gpu.max_binding(),
                self.gpu.adapter.name
            )));
        }
        if part < n {
            return self.sample_in_parts(r, part, row0, call);
        }
        let plan = self.plan(key)?;
        let mut plan = plan.lock().unwrap();
        let plan = &mut *plan;
        let l = plan.layout;
        // Given noise is staged in host memory by write_buffer until the
        // submit (as BESO's and DD's calls check it).
        crate::gpu::check_given_noise(r.init_noise, r.step_noise, 1, || {
            format!("the given init_noise/step_noise of a call of {n} samples")
        })?;
        let q = &self.gpu.queue;
        let write = |off: u32, v: &[f32]| {
            q.write_buffer(&plan.state, off as u64 * 4, bytemuck::cast_slice(v))
        };
        let times: Vec<NetTime> = prog
            .ops
            .iter()
            .filter_map(|o| match o {
                Op::Step { time, .. } | Op::Edm { time, .. } => Some(*time),
                _ => None,
            })
            .collect();
        let mut ds = Vec::new();
        self.stage_inputs(plan, r.condition, n, passes, conditional, &times, &mut ds);
        let cond_rows = if conditional { n } else { 0 };
        let bounds = match (&self.cfg.diffusion.x_min, &self.cfg.diffusion.x_max) {
            (Some(lo), Some(hi)) => {
                write(l.bounds, lo);
                write(l.bounds + per as u32, hi);
                l.bounds
            }
            _ => NONE,
        };
        let prior = match (prior, fix_mask) {
            (Some(p), Some(m)) => {
                write(l.prior, p);
                write(l.prior + (n * per) as u32, m);
                l.prior
            }
            _ => NONE,
        };
        if let (Some(i), Some(o)) = (inv, r.obs) {
            // [obs, next obs] rows; the last step fills the next-obs half.
            let (od, ld) = (i.cfg.o_dim, dit1d::pad4(2 * i.cfg.o_dim));
            let mut rows = vec![0.0f32; n * ld];
            for k in 0..n {
                rows[k * ld..k * ld + od].copy_from_slice(&o[k * od..(k + 1) * od]);
            }
            q.write_buffer(&plan.state, 0, bytemuck::cast_slice(&rows));
        }
        if let Some(ws) = r.warm_start {
            write(l.reference, ws.reference);
        }
        if let Some(x) = r.init_noise {
            write(l.noise, x);
            if let Some(z) = r.step_noise {
                write(l.noise + (n * per) as u32, z);
            }
        }

        let nn = (n * per) as u32;
        let Io {
            ld_in,
            ld_out,
            seg,
            temb: emb,
        } = self.net.io();
        let mut draw = 0u32;
        // The slot of the next draw (drawn here when not injected).
        let mut noise = |ds: &mut Vec<Dispatch>| -> u32 {
            let d = draw;
            draw += 1;
            if injected {
                return l.noise + d * nn;
            }
            ds.push(Dispatch::new(
                Kernel::Rng,
                plan.rng_bg,
                &[
                    nn,
                    per as u32,
                    row0 as u32,
                    d,
                    r.seed as u32,
                    (r.seed >> 32) as u32,
                    l.noise,
                    1f32.to_bits(),
                ],
                nn as u64,
            ));
            l.noise
        };
        let step_ks: Vec<usize> = prog
            .ops
            .iter()
            .filter_map(|o| match o {
                Op::Step { k, .. } => Some(*k),
                _ => None,
            })
            .collect();
        let predict_noise = self.cfg.diffusion.predict_noise;
        let flow = self.cfg.diffusion.class == SdeClass::ContinuousRectifiedFlow;
        let sigma_data = self.cfg.diffusion.edm.map_or(0.5, |e| e.sigma_data);
        // Legacy DDPM has no final clamp (spec §5.4).
        let legacy = self.cfg.diffusion.class == SdeClass::Ddpm;
        let mut evals = 0;
        let last = prog.ops.len() - 1;
        for (j, op) in prog.ops.iter().enumerate() {
            // The time-embedding row the next evaluation needs.
            let next_k = step_ks.get(evals).copied().unwrap_or(0) as u32;
            let words = |mode: u32, z: u32, flags: u32, f: [f32; 8], in_scale: f32| -> Vec<u32> {
                let mut v = vec![
                    nn,
                    per as u32,
                    mode,
                    passes as u32,
                    n as u32,
                    ld_out as u32,
                    ld_in as u32,
                    emb as u32,
                    0,
                    l.x,
                    NONE,
                    z,
                    l.prev,
                    prior,
                    bounds,
                    flags,
                ];
                v.extend(f.iter().map(|x| x.to_bits()));
                v.push(seg as u32);
                v.push(in_scale.to_bits());
                // The inverse dynamics' input (at state offset 0) on the last op.
                v.push(if inv.is_some() && j == last { 0 } else { NONE });
                v.push(inv.map_or(0, |i| dit1d::pad4(2 * i.cfg.o_dim)) as u32);
                v
            };
            // EDM's network input is c_in x at the next evaluation's sigma.
            let next_in_scale = prog.ops[j + 1..]
                .iter()
                .find_map(|o| match o {
                    Op::Edm { sigma, .. } => Some(edm_pre(*sigma, sigma_data).2),
                    _ => None,
                })
                .unwrap_or(1.0);
            match op {
                Op::Start {
                    ref_coef,
                    noise: c_z,
                } => {
                    let z = noise(&mut ds);
                    let mut p = words(
                        0,
                        z,
                        0,
                        [w, 1.0, 1.0, ref_coef.unwrap_or(0.0), 0.0, 0.0, 0.0, *c_z],
                        next_in_scale,
                    );
                    p[8] = next_k;
                    if ref_coef.is_some() {
                        p[10] = l.reference;
                    }
                    ds.push(Dispatch::new(Kernel::CdSde, plan.step_bg, &p, nn as u64));
                }
                Op::Step {
                    alpha,
                    sigma,
                    update: u,
                    keep_x0,
                    ..
                } => {
                    self.encode_eval(plan, evals, times[evals], cond_rows, &mut ds);
                    evals += 1;
                    let next_k = step_ks.get(evals).copied().unwrap_or(0) as u32;
                    let z = match u.z {
                        Some(_) => noise(&mut ds),
                        None => NONE,
                    };
                    let flags = ((predict_noise as u32) * PREDICT_NOISE)
                        | if flow { VELOCITY } else { 0 }
                        | if legacy { LEGACY_DDPM } else { 0 }
                        | if j == last && !legacy { FINAL_CLAMP } else { 0 }
                        | if *keep_x0 { KEEP_X0 } else { 0 }
                        | if u.split { SPLIT } else { 0 };
                    let mut p = words(
                        1,
                        z,
                        flags,
                        [
                            w,
                            *alpha,
                            *sigma,
                            u.x,
                            u.eps,
                            u.x0,
                            u.x0_prev,
                            u.z.unwrap_or(0.0),
                        ],
                        1.0,
                    );
                    p[8] = next_k;
                    ds.push(Dispatch::new(Kernel::CdSde, plan.step_bg, &p, nn as u64));
                }
                Op::Edm {
                    sigma,
                    delta,
                    stage,
                    ..
                } => {
                    self.encode_eval(plan, evals, times[evals], cond_rows, &mut ds);
                    evals += 1;
                    let (c_skip, c_out, _) = edm_pre(*sigma, sigma_data);
                    // x_weight = dot_sigma / sigma + dot_scale / scale = 1 / sigma (+ 0).
                    let inv = 1.0 / sigma;
                    let flags = match stage {
                        EdmStage::Euler => 0,
                        EdmStage::Predict => EDM_PREDICT,
                        EdmStage::Correct => EDM_CORRECT,
                    };
                    let mut p = words(
                        2,
                        NONE,
                        flags,
                        [w, c_skip, c_out, inv, inv, *delta, 0.0, 0.0],
                        next_in_scale,
                    );
                    p[10] = l.reference;
                    ds.push(Dispatch::new(Kernel::CdSde, plan.step_bg, &p, nn as u64));
                }
            }
        }
        // action = invdyn(obs, x0[:, 1]): Linear-ReLU, Linear-ReLU, Linear-Tanh.
        let mut act_bytes = None;
        if let Some(i) = inv {
            for (k, l) in i.layers.iter().enumerate() {
                ds.push(l.dispatch(&self.gemm, plan.inv_bg + k, n, i.epilogue(k)));
            }
            act_bytes = Some((n * dit1d::pad4(i.cfg.a_dim) * 4) as u64);
        }
        if !plan.recorder.ensure_capacity(ds.len() as u64) {
            self.rebind(plan);
            // Bind group indices are stable across a rebind.
        }
        let mut outputs = vec![(&plan.state, l.x as u64 * 4, nn as u64 * 4)];
        if let Some(bytes) = act_bytes {
            outputs.push((&plan.inv_bufs[2], 0, bytes));
        }
        plan.recorder.profiling = self.profiling.load(std::sync::atomic::Ordering::Relaxed);
        plan.recorder.call = Some(call);
        let mut read = plan.recorder.run(&plan.bind_groups, &ds, &outputs)?;
        let profile = plan.recorder.kernel_profile(&ds);
        let action: Option<Vec<f32>> = inv.map(|i| {
            let (a, la) = (i.cfg.a_dim, dit1d::pad4(i.cfg.a_dim));
            let rows = read.split_off(n * per);
            (0..n)
                .flat_map(|k| rows[k * la..k * la + a].to_vec())
                .collect()
        });
        let x0 = read;
        crate::error::finite_output("x0", &x0)?;
        if let Some(a) = &action {
            crate::error::finite_output("action", a)?;
        }
        let mut stats = plan.recorder.stats;
        stats.evals = prog.evaluations();
        stats.chunks = 1;
        stats.network_dispatches = stats.evals * self.net.dispatches_per_eval(plan.rows);
        Ok(CdOutput {
            x0,
            schedule_t: coeffs
                .time
                .iter()
                .map(|t| match t {
                    NetTime::Int(k) => *k as f32,
                    NetTime::Float(t) => *t,
                })
                .collect(),
            schedule: coeffs.k,
            action,
            stats,
            profile,
        })
    }
}

impl std::fmt::Debug for CleanDiffuser {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("CleanDiffuser")
            .field("architecture", &self.meta.architecture)
            .field("cfg", &self.cfg)
            .finish_non_exhaustive()
    }
}
