//! CleanDiffuser (CleanDiffuserTeam/CleanDiffuser) policies to `cd_idql_mlp`,
//! `cd_dql_mlp`, `cd_dit1d`, `cd_chiunet1d`, `cd_pearce_mlp` and
//! `cd_jannerunet1d` and `cd_chitransformer` model files.
//!
//! Input: a folder with `model.json` (the backbone / condition / diffusion
//! classes with their constructor arguments, upstream names; the fixtures'
//! format) and the weights: `state_dict.safetensors` (= `model_ema`) or
//! `diffusion_ckpt_latest.pt` (`DiffusionModel.save`, of which inference
//! uses `model_ema`, as every upstream pipeline does). Only the backbone's
//! `diffusion.*` tensors are kept; `IdentityCondition` has none.

use super::pickle::{read_safetensors_state_dict, read_state_dict, read_torch_zip_entry};
use crate::cd::{
    BackboneConfig, CdConfig, EdmConfig, InvDynConfig, SdeClass, SdeConfig, MAX_STEPS,
};
use crate::error::{Error, Result};
use crate::model::cd_mlp::{CdMlpConfig, MlpKind};
use crate::model::chi_transformer::{ChiTransformerClass, ChiTransformerConfig};
use crate::model::chi_unet::{ChiClass, ChiUnet1dConfig};
use crate::model::dit1d::{ConditionConfig, Dit1dConfig, DitClass, TimeEmbedding};
use crate::model::janner_unet::{JannerClass, JannerUnet1dConfig};
use crate::model::pearce_mlp::{PearceClass, PearceMlpConfig};
use crate::weights::{ModelFile, ModelMeta, Tensor};
use serde_json::Value;
use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

/// The inverse dynamics' weights, first found wins: a safetensors copy, or
/// upstream's `MlpInvDynamic.save` (`torch.save(mlp.state_dict())`).
pub const INVDYN_FILES: &[&str] = &["invdyn.safetensors", "invdyn_ckpt_latest.pt"];

/// Every keyword argument of upstream's constructor `class` (a backbone,
/// condition or diffusion class), or `None` for a class scoreflow lacks.
/// Upstream rejects any other keyword (TypeError), so one here must not
/// silently become its default: a misspelt `n_heads` or `act` would run
/// another network.
pub fn upstream_kwargs(class: &str) -> Option<Vec<&'static str>> {
    // Every diffusion class also takes its base DiffusionModel's arguments.
    let diffusion = |own: &[&'static str]| Some([DIFFUSION_MODEL_KWARGS, own].concat());
    let own: &[&'static str] = match class {
        "IDQLMlp" => &[
            "obs_dim",
            "act_dim",
            "emb_dim",
            "hidden_dim",
            "n_blocks",
            "dropout",
            "timestep_emb_type",
            "timestep_emb_params",
        ],
        "DQLMlp" => &[
            "obs_dim",
            "act_dim",
            "emb_dim",
            "timestep_emb_type",
            "timestep_emb_params",
        ],
        "DVInvMlp" => &[
            "obs_dim",
            "act_dim",
            "emb_dim",
            "hidden_dim",
            "timestep_emb_type",
            "timestep_emb_params",
        ],
        "DiT1d" => &[
            "in_dim",
            "emb_dim",
            "d_model",
            "n_heads",
            "depth",
            "dropout",
            "timestep_emb_type",
            "timestep_emb_params",
        ],
        "ChiUNet1d" => &[
            "act_dim",
            "obs_dim",
            "To",
            "model_dim",
            "emb_dim",
            "kernel_size",
            "cond_predict_scale",
            "obs_as_global_cond",
            "dim_mult",
            "timestep_emb_type",
            "timestep_emb_params",
        ],
        "PearceMlp" => &[
            "act_dim",
            "To",
            "timestep_emb_type",
            "emb_dim",
            "hidden_dim",
            "timestep_emb_params",
        ],
        "JannerUNet1d" => &[
            "in_dim",
            "model_dim",
            "emb_dim",
            "kernel_size",
            "dim_mult",
            "norm_type",
            "attention",
            "timestep_emb_type",
            "timestep_emb_params",
        ],
        "ChiTransformer" => &[
            "act_dim",
            "obs_dim",
            "Ta",
            "To",
            "d_model",
            "nhead",
            "num_layers",
            "p_drop_emb",
            "p_drop_attn",
            "n_cond_layers",
            "timestep_emb_type",
            "timestep_emb_params",
        ],
        "IdentityCondition" => &["dropout"],
        "MLPCondition" => &["in_dim", "out_dim", "hidden_dims", "act", "dropout"],
        "PearceObsCondition" => &["obs_dim", "emb_dim", "flatten", "dropout"],
        "DiscreteDiffusionSDE" => {
            return diffusion(&[
                "epsilon",
                "diffusion_steps",
                "discretization",
                "noise_schedule",
                "noise_schedule_params",
                "x_max",
                "x_min",
                "predict_noise",
            ])
        }
        // The continuous classes have no levels and no discretization.
        "ContinuousDiffusionSDE" => {
            return diffusion(&[
                "epsilon",
                "noise_schedule",
                "noise_schedule_params",
                "x_max",
                "x_min",
                "predict_noise",
            ])
        }
        "ContinuousRectifiedFlow" => return diffusion(&["x_max", "x_min"]),
        "EDM" => {
            return diffusion(&[
                "diffusion_steps",
                "sigma_data",
                "sigma_min",
                "sigma_max",
                "rho",
                "P_mean",
                "P_std",
            ])
        }
        "DDPM" => {
            return diffusion(&[
                "diffusion_steps",
                "x_max",
                "x_min",
                "predict_noise",
                "beta_schedule",
                "beta_schedule_params",
            ])
        }
        _ => return None,
    };
    Some(own.to_vec())
}

/// `DiffusionModel.__init__`'s arguments, which every diffusion class passes on.
const DIFFUSION_MODEL_KWARGS: &[&str] = &[
    "nn_diffusion",
    "nn_condition",
    "fix_mask",
    "loss_weight",
    "classifier",
    "grad_clip_norm",
    "ema_rate",
    "optim_params",
    "device",
];

/// Diffusion settings to take instead of model.json's (a case may sample
/// the weights through another `DiscreteDiffusionSDE`), and call defaults.
#[derive(Clone, Debug, Default)]
pub struct CdOverrides {
    /// The diffusion class (`DiscreteDiffusionSDE`, `ContinuousDiffusionSDE`).
    pub class: Option<String>,
    pub diffusion_steps: Option<usize>,
    pub noise_schedule: Option<String>,
    pub predict_noise: Option<bool>,
    pub solver: Option<String>,
    pub steps: Option<usize>,
    pub temperature: Option<f32>,
    pub w_cfg: Option<f32>,
    /// Clip bounds `-b..b` on every sample element (model.json's `bounds`).
    pub bounds: Option<f32>,
}

fn fail(path: &Path, reason: impl Into<String>) -> Error {
    Error::Checkpoint {
        path: path.to_path_buf(),
        reason: reason.into(),
    }
}

/// Reads the weights: `model_ema` of a torch checkpoint, or a flat safetensors.
fn read_weights(dir: &Path) -> Result<BTreeMap<String, Tensor>> {
    for name in [
        "state_dict.safetensors",
        "diffusion_ckpt_latest.pt",
        "model_final.pt",
        "diffusion0_ckpt_latest.pt",
    ] {
        let path = dir.join(name);
        if path.is_file() {
            let bytes = crate::weights::read_file(&path)?;
            return if bytes.starts_with(b"PK") {
                read_torch_zip_entry(&path, &bytes, "model_ema")
            } else {
                read_safetensors_state_dict(&path, &bytes)
            };
        }
    }
    Err(fail(
        dir,
        "no state_dict.safetensors, diffusion_ckpt_latest.pt, model_final.pt or \
         diffusion0_ckpt_latest.pt in this folder",
    ))
}

/// Converts a CleanDiffuser MLP policy folder into model metadata and tensors.
pub fn convert_cleandiffuser(
    dir: &Path,
    o: &CdOverrides,
) -> Result<(ModelMeta, BTreeMap<String, Tensor>)> {
    let json_path = dir.join("model.json");
    let text = crate::weights::read_text(&json_path)?;
    let mj: Value = serde_json::from_str(&text)
        .map_err(|e| fail(&json_path, format!("not valid JSON: {e}")))?;
    let bad = |reason: String| fail(&json_path, reason);
    if !mj.is_object() {
        return Err(bad(format!(
            "model.json is {}: expected a JSON object",
            super::json_kind(&mj)
        )));
    }
    // The class entries and their kwargs are objects when present.
    for k in ["net", "cond", "diffusion", "invdyn"] {
        let v = &mj[k];
        if !v.is_null() && !v.is_object() {
            return Err(bad(format!("{k} = {v}: expected a JSON object")));
        }
        let kwargs = &v["kwargs"];
        if !kwargs.is_null() && !kwargs.is_object() {
            return Err(bad(format!(
                "{k}.kwargs = {kwargs}: expected a JSON object of constructor arguments"
            )));
        }
    }
    // A string at `key` (a path `a.b`) of model.json: absent or null is
    // `None`, another type an error naming the key, the value and the type.
    let str_at = |key: &str| -> Result<Option<String>> {
        let v = key.split('.').fold(&mj, |v, part| &v[part]);
        match v {
            Value::Null => Ok(None),
            Value::String(s) => Ok(Some(s.clone())),
            other => Err(bad(format!("{key} = {other}: expected a string"))),
        }
    };
    let net_class = str_at("net.class")?.unwrap_or_default();
    let cond = str_at("cond.class")?.unwrap_or_default();
    let diffusion_class = str_at("diffusion.class")?.unwrap_or_default();
    // Upstream's `pipeline_name`s (dp_pusht, dd_d4rl_mujoco, ...) map to
    // the method they run.
    let pipeline = str_at("pipeline")?.map(|p| {
        [
            ("dd_", "decision_diffuser"),
            ("dp_", "diffusion_policy"),
            ("dbc_", "diffusion_bc"),
            ("diffuserlite_", "diffuserlite"),
            ("idql_", "idql"),
            ("dql_", "dql"),
            ("edp_", "edp"),
            ("veteran_", "veteran"),
            ("adaptdiffuser_", "adaptdiffuser"),
            ("diffuser_", "diffuser"),
        ]
        .iter()
        .find(|(prefix, _)| p.starts_with(prefix))
        .map_or(p.clone(), |(_, name)| name.to_string())
    });
    // The pipeline names whose sampling defaults this converter knows; a
    // misspelt one must not silently take another pipeline's.
    const PIPELINES: &[&str] = &[
        "adaptdiffuser",
        "decision_diffuser",
        "diffuser",
        "diffuserlite",
        "diffusion_bc",
        "diffusion_policy",
        "dql",
        "edp",
        "idql",
        "veteran",
    ];
    if let Some(p) = pipeline.as_deref().filter(|p| !PIPELINES.contains(p)) {
        return Err(bad(format!(
            "pipeline = {p:?}: expected one of {} or an upstream pipeline_name that starts \
             with one (dp_pusht, dd_d4rl_mujoco, ...; it picks the pipeline's sampling \
             defaults), or leave it out and give `temperature` (and the solver at sample time)",
            PIPELINES.join(", ")
        )));
    }
    // Upstream's `temperature` (the initial noise's scale) varies by task
    // config, so model.json may give it; otherwise DiffusionPolicy /
    // DiffusionBC's pusht and kitchen scripts call sample() without one
    // (its default 1) and the D4RL pipelines' configs mostly give 0.5.
    let temperature = match (
        o.temperature,
        mj.get("temperature").filter(|v| !v.is_null()),
    ) {
        (Some(t), _) => t,
        (None, Some(v)) => match v.as_f64() {
            Some(t) if t.is_finite() => t as f32,
            _ => return Err(bad(format!("temperature = {v}: expected a finite number"))),
        },
        (None, None) => match pipeline.as_deref() {
            Some("diffusion_policy" | "diffusion_bc") => 1.0,
            _ => 0.5,
        },
    };
    // Each class's kwargs are its constructor's (an unknown class is
    // reported below, where the class is matched).
    for (k, class) in [
        ("net", &net_class),
        ("cond", &cond),
        ("diffusion", &diffusion_class),
    ] {
        let (Some(allowed), Some(kwargs)) = (upstream_kwargs(class), mj[k]["kwargs"].as_object())
        else {
            continue;
        };
        if let Some(name) = kwargs.keys().find(|n| !allowed.contains(&n.as_str())) {
            return Err(bad(format!(
                "{k}.kwargs.{name} is not an argument of {class}: expected one of {}",
                allowed.join(", ")
            )));
        }
    }
    // model.json's top-level `horizon`: `what` says what it counts.
    let horizon_at = |what: &str| -> Result<Option<usize>> {
        match &mj["horizon"] {
            Value::Null => Ok(None),
            v => v.as_u64().map(|h| Some(h as usize)).ok_or_else(|| {
                bad(format!(
                    "horizon = {v}: expected a non-negative integer ({what})"
                ))
            }),
        }
    };
    let horizon = |what: &str| -> Result<usize> {
        horizon_at(what)?.ok_or_else(|| bad(format!("horizon ({what}) is missing from model.json")))
    };
    let kw = |k: &str, name: &str| -> Option<&Value> {
        mj[k]["kwargs"].get(name).filter(|v| !v.is_null())
    };
    let usize_kw = |k: &str, name: &str, default: Option<usize>| -> Result<usize> {
        match kw(k, name) {
            Some(v) => v.as_u64().map(|v| v as usize).ok_or_else(|| {
                bad(format!(
                    "{k}.kwargs.{name} = {v}: expected a non-negative integer"
                ))
            }),
            None => default.ok_or_else(|| bad(format!("{k}.kwargs.{name} is missing"))),
        }
    };
    let usize_list_kw = |k: &str, name: &str, default: &[usize]| -> Result<Vec<usize>> {
        match kw(k, name) {
            None => Ok(default.to_vec()),
            Some(v) => v
                .as_array()
                .and_then(|a| {
                    a.iter()
                        .map(|x| x.as_u64().map(|x| x as usize))
                        .collect::<Option<Vec<_>>>()
                })
                .ok_or_else(|| {
                    bad(format!(
                        "{k}.kwargs.{name} = {v}: expected a list of non-negative integers"
                    ))
                }),
        }
    };
    // `timestep_emb_type` and its `timestep_emb_params`: the positional
    // embedding's max_positions and endpoint change its frequencies, so only
    // upstream's defaults (10000, false) are accepted; fourier's `scale` only
    // sets the init of `freqs`, which the checkpoint holds.
    let time_embedding = || -> Result<TimeEmbedding> {
        let kind = match kw("net", "timestep_emb_type")
            .map(|v| {
                v.as_str().ok_or_else(|| {
                    bad(format!(
                        "net.kwargs.timestep_emb_type = {v}: expected a string (fourier or positional)"
                    ))
                })
            })
            .transpose()?
            .unwrap_or("positional")
        {
            "fourier" => TimeEmbedding::Fourier,
            // Upstream's UntrainablePositionalEmbedding computes the same
            // features as PositionalEmbedding (neither has parameters).
            "positional" | "untrainable_positional" => TimeEmbedding::Positional,
            other => {
                return Err(bad(format!(
                    "net.kwargs.timestep_emb_type = {other:?}: expected fourier, positional or \
                     untrainable_positional"
                )))
            }
        };
        if let (TimeEmbedding::Positional, Some(p)) = (kind, kw("net", "timestep_emb_params")) {
            let ok = p.as_object().is_some_and(|o| {
                o.iter().all(|(k, v)| match k.as_str() {
                    "max_positions" => v.as_f64() == Some(10000.0),
                    "endpoint" => v.as_bool() == Some(false),
                    _ => false,
                })
            });
            if !ok {
                return Err(bad(format!(
                    "net.kwargs.timestep_emb_params = {p}: only the positional defaults \
                     (max_positions 10000, endpoint false) are supported"
                )));
            }
        }
        Ok(kind)
    };
    // DiT1d's and JannerUNet1d's condition nets: none, IdentityCondition, or
    // MLPCondition(in, emb_dim, hidden_dims, act).
    let condition_net = |emb_dim: usize, backbone: &str| -> Result<Option<ConditionConfig>> {
        Ok(match cond.as_str() {
            "" => None,
            "IdentityCondition" => Some(ConditionConfig::Identity),
            "MLPCondition" => {
                let out = usize_kw("cond", "out_dim", None)?;
                if out != emb_dim {
                    return Err(bad(format!(
                        "cond.kwargs.out_dim = {out}: {backbone} adds it to its {emb_dim}-wide time embedding"
                    )));
                }
                let hidden_dims = usize_list_kw("cond", "hidden_dims", &[])?;
                let act = match kw("cond", "act") {
                    // Upstream's default, act=nn.LeakyReLU() (DiffuserLite relies on it).
                    None => "LeakyReLU".to_string(),
                    Some(v) => v
                        .as_str()
                        .map(|s| s.trim_start_matches("nn.").trim_end_matches("()").to_string())
                        .ok_or_else(|| bad(format!("cond.kwargs.act = {v}: expected a class name")))?,
                };
                Some(ConditionConfig::Mlp {
                    in_dim: usize_kw("cond", "in_dim", None)?,
                    hidden_dims,
                    act,
                })
            }
            other => {
                return Err(bad(format!(
                    "condition class {other:?} is not supported with {backbone}: expected MLPCondition or IdentityCondition"
                )))
            }
        })
    };
    let backbone = match net_class.as_str() {
        "IDQLMlp" | "DQLMlp" | "DVInvMlp" => {
            let kind = match net_class.as_str() {
                "IDQLMlp" => MlpKind::Idql,
                "DQLMlp" => MlpKind::Dql,
                _ => MlpKind::DvInv,
            };
            // The MLPs tabulate integer steps: positional only (a non-default
            // type is given, so `kw` has it).
            if time_embedding()? != TimeEmbedding::Positional {
                return Err(bad(format!(
                    "net.kwargs.timestep_emb_type = {}: only \"positional\" is supported for {net_class}",
                    kw("net", "timestep_emb_type").unwrap_or(&Value::Null)
                )));
            }
            if !cond.is_empty() && cond != "IdentityCondition" {
                return Err(bad(format!(
                    "condition class {cond:?} is not supported with {net_class}: expected IdentityCondition"
                )));
            }
            // Upstream constructor defaults: IDQLMlp(emb 64, hidden 256, 3
            // blocks), DQLMlp(emb 16, hidden 256).
            let (emb_default, blocks_default) = match kind {
                MlpKind::Idql => (64, 3),
                MlpKind::Dql | MlpKind::DvInv => (16, 0),
            };
            BackboneConfig::Mlp(CdMlpConfig {
                class: kind,
                obs_dim: usize_kw("net", "obs_dim", None)?,
                act_dim: usize_kw("net", "act_dim", None)?,
                emb_dim: usize_kw("net", "emb_dim", Some(emb_default))?,
                hidden_dim: match kind {
                    MlpKind::Idql | MlpKind::DvInv => usize_kw("net", "hidden_dim", Some(256))?,
                    MlpKind::Dql => 256,
                },
                n_blocks: match kind {
                    MlpKind::Idql => usize_kw("net", "n_blocks", Some(blocks_default))?,
                    MlpKind::Dql | MlpKind::DvInv => 0,
                },
            })
        }
        "DiT1d" => {
            let emb_dim = usize_kw("net", "emb_dim", None)?;
            let timestep_emb_type = time_embedding()?;
            let condition = condition_net(emb_dim, "DiT1d")?;
            let horizon = horizon("tokens per sample")?;
            BackboneConfig::Dit(Dit1dConfig {
                class: DitClass::DiT1d,
                in_dim: usize_kw("net", "in_dim", None)?,
                emb_dim,
                d_model: usize_kw("net", "d_model", Some(384))?,
                n_heads: usize_kw("net", "n_heads", Some(6))?,
                depth: usize_kw("net", "depth", Some(12))?,
                horizon,
                timestep_emb_type,
                condition,
            })
        }
        "ChiUNet1d" => {
            if !cond.is_empty() && cond != "IdentityCondition" {
                return Err(bad(format!(
                    "condition class {cond:?} is not supported with ChiUNet1d: expected IdentityCondition"
                )));
            }
            let bool_kw = |name: &str, default: bool| -> Result<bool> {
                match kw("net", name) {
                    None => Ok(default),
                    Some(v) => v.as_bool().ok_or_else(|| {
                        bad(format!("net.kwargs.{name} = {v}: expected true or false"))
                    }),
                }
            };
            if !bool_kw("obs_as_global_cond", true)? {
                return Err(bad(
                    "net.kwargs.obs_as_global_cond = false (the local-condition branch) is not \
                     supported: upstream's own forward fails on it"
                        .into(),
                ));
            }
            let dim_mult = usize_list_kw("net", "dim_mult", &[1, 2, 2])?;
            let timestep_emb_type = time_embedding()?;
            let horizon = horizon("actions per sample")?;
            BackboneConfig::Chi(ChiUnet1dConfig {
                class: ChiClass::ChiUNet1d,
                act_dim: usize_kw("net", "act_dim", None)?,
                obs_dim: usize_kw("net", "obs_dim", None)?,
                to: usize_kw("net", "To", None)?,
                model_dim: usize_kw("net", "model_dim", Some(256))?,
                emb_dim: usize_kw("net", "emb_dim", Some(256))?,
                kernel_size: usize_kw("net", "kernel_size", Some(5))?,
                cond_predict_scale: bool_kw("cond_predict_scale", true)?,
                dim_mult,
                horizon,
                timestep_emb_type,
            })
        }
        "PearceMlp" => {
            if cond != "PearceObsCondition" {
                return Err(bad(format!(
                    "condition class {cond:?} is not supported with PearceMlp: expected PearceObsCondition"
                )));
            }
            let emb_dim = usize_kw("net", "emb_dim", Some(128))?;
            let cond_emb = usize_kw("cond", "emb_dim", Some(128))?;
            if cond_emb != emb_dim {
                return Err(bad(format!(
                    "cond.kwargs.emb_dim = {cond_emb}: PearceMlp flattens (To, {emb_dim}) condition frames"
                )));
            }
            let timestep_emb_type = time_embedding()?;
            BackboneConfig::Pearce(PearceMlpConfig {
                class: PearceClass::PearceMlp,
                act_dim: usize_kw("net", "act_dim", None)?,
                to: usize_kw("net", "To", Some(1))?,
                emb_dim,
                hidden_dim: usize_kw("net", "hidden_dim", Some(512))?,
                timestep_emb_type,
                obs_dim: usize_kw("cond", "obs_dim", None)?,
            })
        }
        "JannerUNet1d" => {
            for (name, ok) in [("norm_type", "groupnorm"), ("attention", "false")] {
                if let Some(v) = kw("net", name) {
                    let text = v.as_str().map_or_else(|| v.to_string(), str::to_string);
                    if text != ok {
                        return Err(bad(format!(
                            "net.kwargs.{name} = {v}: only {ok} (every pipeline's) is supported"
                        )));
                    }
                }
            }
            let emb_dim = usize_kw("net", "emb_dim", Some(32))?;
            let dim_mult = usize_list_kw("net", "dim_mult", &[1, 2, 2, 2])?;
            let timestep_emb_type = time_embedding()?;
            let horizon = horizon("trajectory length")?;
            BackboneConfig::Janner(JannerUnet1dConfig {
                class: JannerClass::JannerUNet1d,
                in_dim: usize_kw("net", "in_dim", None)?,
                model_dim: usize_kw("net", "model_dim", Some(32))?,
                emb_dim,
                kernel_size: usize_kw("net", "kernel_size", Some(3))?,
                dim_mult,
                horizon,
                timestep_emb_type,
                condition: condition_net(emb_dim, "JannerUNet1d")?,
            })
        }
        "ChiTransformer" => {
            if !cond.is_empty() && cond != "IdentityCondition" {
                return Err(bad(format!(
                    "condition class {cond:?} is not supported with ChiTransformer: expected IdentityCondition"
                )));
            }
            let n_cond = usize_kw("net", "n_cond_layers", Some(0))?;
            if n_cond != 0 {
                return Err(bad(format!(
                    "net.kwargs.n_cond_layers = {n_cond}: only 0 (the MLP memory encoder, every \
                     pipeline's) is supported"
                )));
            }
            let ta = usize_kw("net", "Ta", None)?;
            if let Some(h) = horizon_at("the action tokens, net.kwargs.Ta")? {
                if h != ta {
                    return Err(bad(format!(
                        "horizon {h} differs from net.kwargs.Ta = {ta} (the action tokens)"
                    )));
                }
            }
            BackboneConfig::ChiT(ChiTransformerConfig {
                class: ChiTransformerClass::ChiTransformer,
                act_dim: usize_kw("net", "act_dim", None)?,
                obs_dim: usize_kw("net", "obs_dim", None)?,
                ta,
                to: usize_kw("net", "To", None)?,
                d_model: usize_kw("net", "d_model", Some(256))?,
                nhead: usize_kw("net", "nhead", Some(4))?,
                num_layers: usize_kw("net", "num_layers", Some(8))?,
                timestep_emb_type: time_embedding()?,
            })
        }
        other => {
            return Err(bad(format!(
                "backbone class {other:?} is not supported: expected IDQLMlp, DQLMlp, DVInvMlp, DiT1d, \
                 ChiUNet1d, PearceMlp, JannerUNet1d or ChiTransformer"
            )))
        }
    };
    // Sizes are checked before anything is allocated from them.
    backbone.validate().map_err(&bad)?;
    let dclass = o.class.clone().unwrap_or(diffusion_class);
    let sde_class = match dclass.as_str() {
        "DiscreteDiffusionSDE" => SdeClass::DiscreteDiffusionSDE,
        "ContinuousDiffusionSDE" => SdeClass::ContinuousDiffusionSDE,
        "ContinuousRectifiedFlow" => SdeClass::ContinuousRectifiedFlow,
        "EDM" => SdeClass::Edm,
        "DDPM" => SdeClass::Ddpm,
        _ => {
            return Err(bad(format!(
                "diffusion class {dclass:?} is not supported: expected DiscreteDiffusionSDE, \
                 ContinuousDiffusionSDE, ContinuousRectifiedFlow, EDM or DDPM"
            )))
        }
    };
    // Only upstream's defaults of the arguments that change sampling (the
    // class lists above say which class takes which).
    if let Some(d) = kw("diffusion", "discretization") {
        if d.as_str() != Some("uniform") {
            return Err(bad(format!(
                "diffusion.kwargs.discretization = {d}: only upstream's default \"uniform\" \
                 is supported"
            )));
        }
    }
    for name in ["noise_schedule_params", "beta_schedule_params"] {
        if let Some(p) = kw("diffusion", name) {
            if p.as_object().is_none_or(|o| !o.is_empty()) {
                return Err(bad(format!(
                    "diffusion.kwargs.{name} = {p}: only the schedules' default parameters \
                     are supported"
                )));
            }
        }
    }
    if let Some(c) = kw("diffusion", "classifier") {
        return Err(bad(format!(
            "diffusion.kwargs.classifier = {c}: classifier guidance is not supported \
             (classifier-free guidance is, by --guidance)"
        )));
    }
    if let Some(e) = kw("diffusion", "epsilon") {
        if e.as_f64().is_none_or(|e| (e - 1e-3).abs() > 1e-12) {
            return Err(bad(format!(
                "diffusion.kwargs.epsilon = {e}: only upstream's 1e-3 is supported"
            )));
        }
    }
    let act = backbone.per();
    // Upstream's own constructor arguments `diffusion.kwargs.x_min/x_max`
    // (a number, or nested lists shaped like one sample), or our `bounds`.
    let bound_kw = |name: &str| -> Result<Option<Vec<f32>>> {
        let Some(v) = kw("diffusion", name).filter(|v| !v.is_null()) else {
            return Ok(None);
        };
        let mut flat = Vec::new();
        let mut stack = vec![v];
        while let Some(x) = stack.pop() {
            match (x.as_f64(), x.as_array()) {
                (Some(n), _) => flat.push(n as f32),
                (None, Some(a)) => stack.extend(a.iter().rev()),
                _ => {
                    return Err(bad(format!(
                        "diffusion.kwargs.{name} = {v}: expected a number or lists of numbers"
                    )))
                }
            }
        }
        match flat.len() {
            1 => Ok(Some(vec![flat[0]; act])),
            n if n == act => Ok(Some(flat)),
            n => Err(bad(format!(
                "diffusion.kwargs.{name} has {n} values: expected 1 or one per sample \
                 element ({act})"
            ))),
        }
    };
    let kw_bounds = match (bound_kw("x_min")?, bound_kw("x_max")?) {
        (None, None) => None,
        (Some(lo), Some(hi)) => Some((lo, hi)),
        _ => {
            return Err(bad(
                "diffusion.kwargs gives only one of x_min and x_max: one-sided clipping \
                 is not supported; give both or neither"
                    .into(),
            ))
        }
    };
    // The mask upstream's pipelines build into the model (Decision
    // Diffuser's `fix_mask[0] = 1`, the history inpainting):
    // diffusion.kwargs.fix_mask, or model.json's `fix_mask` {"shape": one
    // sample's, "rows": indices along its first axis, negative from the end}.
    let top_mask = match mj.get("fix_mask").filter(|m| !m.is_null()) {
        None => None,
        Some(m) => {
            let sample = backbone.sample_shape();
            let dims = |v: &Value| -> Option<Vec<usize>> {
                (v.as_array()?.iter())
                    .map(|d| d.as_u64().map(|d| d as usize))
                    .collect()
            };
            let want = format!(
                "[{}]",
                sample
                    .iter()
                    .map(|d| d.to_string())
                    .collect::<Vec<_>>()
                    .join(", ")
            );
            if let Some(k) = m
                .as_object()
                .and_then(|o| o.keys().find(|k| !["shape", "rows"].contains(&k.as_str())))
            {
                return Err(bad(format!(
                    "fix_mask.{k}: expected only \"shape\" and \"rows\""
                )));
            }
            let fits = dims(&m["shape"])
                .is_some_and(|d| d == sample || (d.first() == Some(&1) && d[1..] == sample[..]));
            if !fits {
                return Err(bad(format!(
                    "fix_mask = {m}: expected {{\"shape\": {want} (one sample), \"rows\": \
                     [row indices]}}"
                )));
            }
            let (h, w) = (sample[0] as i64, (act / sample[0]).max(1));
            let rows = m["rows"].as_array().ok_or_else(|| {
                bad(format!(
                    "fix_mask.rows = {}: expected a list of row indices",
                    m["rows"]
                ))
            })?;
            let mut mask = vec![0.0f32; act];
            for r in rows {
                let i = match r.as_i64() {
                    Some(i) if (-h..h).contains(&i) => i.rem_euclid(h) as usize,
                    _ => {
                        return Err(bad(format!(
                            "fix_mask.rows has {r}: expected row indices from -{h} to {} \
                             (the sample's first axis, {h} rows)",
                            h - 1
                        )))
                    }
                };
                mask[i * w..(i + 1) * w].fill(1.0);
            }
            Some(mask)
        }
    };
    // Nested lists must be shaped like one sample (or [1, ...sample]), not
    // merely hold as many values: a transposed mask would pin the wrong ones.
    if let Some(v) = kw("diffusion", "fix_mask").filter(|v| v.is_array()) {
        let mut dims = Vec::new();
        let mut at = v;
        while let Some(a) = at.as_array() {
            dims.push(a.len());
            match a.first() {
                Some(first) => at = first,
                None => break,
            }
        }
        let sample = backbone.sample_shape();
        if dims != sample && !(dims.first() == Some(&1) && dims[1..] == sample[..]) {
            return Err(bad(format!(
                "diffusion.kwargs.fix_mask has shape {dims:?}: expected {sample:?} (one sample)"
            )));
        }
    }
    let fix_mask = match (bound_kw("fix_mask")?, top_mask) {
        (Some(_), Some(_)) => {
            return Err(bad(
                "both `fix_mask` and diffusion.kwargs.fix_mask are given: give one".into(),
            ))
        }
        (a, b) => a.or(b),
    };
    let has_bounds = mj.get("bounds").is_some_and(|b| !b.is_null());
    if has_bounds && sde_class == SdeClass::Edm {
        // The file would record a clip that sampling never applies.
        return Err(bad(
            "`bounds` on a legacy EDM model: its sampling has no x_min/x_max clip (upstream's \
             EDM takes none); remove bounds"
                .into(),
        ));
    }
    if kw_bounds.is_some() && has_bounds {
        return Err(bad(
            "both `bounds` and diffusion.kwargs.x_min/x_max are given: give one".into(),
        ));
    }
    let (x_min, x_max) = match mj.get("bounds").filter(|b| !b.is_null()) {
        _ if o.bounds.is_some() => {
            let v = o.bounds.unwrap_or_default();
            (Some(vec![-v; act]), Some(vec![v; act]))
        }
        None => match kw_bounds {
            Some((lo, hi)) => (Some(lo), Some(hi)),
            None => (None, None),
        },
        Some(b) => {
            let v = b["value"]
                .as_f64()
                .ok_or_else(|| bad(format!("bounds = {b}: expected {{\"value\": number}}")))?
                as f32;
            // `shape` is the clip tensor's: [1, ...one sample] (or the sample's).
            if let Some(shape) = b.get("shape").filter(|s| !s.is_null()) {
                let dims: Option<Vec<usize>> = (shape.as_array())
                    .and_then(|a| a.iter().map(|d| d.as_u64().map(|d| d as usize)).collect());
                let sample = backbone.sample_shape();
                let fits = dims.as_ref().is_some_and(|d| {
                    *d == sample || (d.first() == Some(&1) && d[1..] == sample[..])
                });
                if !fits {
                    return Err(bad(format!(
                        "bounds.shape = {shape}: expected [1, {}] (one sample)",
                        sample
                            .iter()
                            .map(|d| d.to_string())
                            .collect::<Vec<_>>()
                            .join(", ")
                    )));
                }
            }
            (Some(vec![-v; act]), Some(vec![v; act]))
        }
    };
    let f64_kw = |name: &str, default: f64| -> Result<f64> {
        match kw("diffusion", name) {
            None => Ok(default),
            Some(v) => v
                .as_f64()
                .ok_or_else(|| bad(format!("diffusion.kwargs.{name} = {v}: expected a number"))),
        }
    };
    let edm = match sde_class {
        SdeClass::Edm => {
            let d = EdmConfig::default();
            Some(EdmConfig {
                sigma_data: f64_kw("sigma_data", d.sigma_data)?,
                sigma_min: f64_kw("sigma_min", d.sigma_min)?,
                sigma_max: f64_kw("sigma_max", d.sigma_max)?,
                rho: f64_kw("rho", d.rho)?,
            })
        }
        _ => None,
    };
    let diffusion = SdeConfig {
        edm,
        fix_mask,
        class: sde_class,
        diffusion_steps: match (sde_class, o.diffusion_steps) {
            (SdeClass::DiscreteDiffusionSDE | SdeClass::Ddpm, Some(t)) => t,
            (SdeClass::DiscreteDiffusionSDE | SdeClass::Ddpm, None) => {
                usize_kw("diffusion", "diffusion_steps", Some(1000))?
            }
            _ => 0,
        },
        predict_noise: match o.predict_noise {
            Some(p) => p,
            None => kw("diffusion", "predict_noise")
                .map(|v| {
                    v.as_bool().ok_or_else(|| {
                        bad(format!(
                            "diffusion.kwargs.predict_noise = {v}: expected true or false"
                        ))
                    })
                })
                .transpose()?
                .unwrap_or(true),
        },
        noise_schedule: match &o.noise_schedule {
            Some(s) => s.clone(),
            // Legacy DDPM calls it beta_schedule.
            None => {
                let key = if kw("diffusion", "noise_schedule").is_some() {
                    "noise_schedule"
                } else {
                    "beta_schedule"
                };
                match kw("diffusion", key) {
                    None => "cosine".to_string(),
                    Some(v) => v.as_str().map(str::to_string).ok_or_else(|| {
                        bad(format!(
                            "diffusion.kwargs.{key} = {v}: expected a string (a schedule name)"
                        ))
                    })?,
                }
            }
        },
        x_min,
        x_max,
    };
    // The pipelines' sampling calls (spec §4): IDQL / DQL ddpm 5 steps, EDP
    // DPM-Solver++(2M) 15 steps, DiT planners DDIM 20 steps; all at
    // temperature 0.5 and w_cfg 1.
    let edp = pipeline.as_deref() == Some("edp");
    // The planners (DiT1d, JannerUNet1d) default to 20 DDIM steps.
    let dit = matches!(backbone, BackboneConfig::Dit(_) | BackboneConfig::Janner(_));
    let solver = o.solver.clone().unwrap_or_else(|| {
        if matches!(sde_class, SdeClass::ContinuousRectifiedFlow | SdeClass::Edm) {
            "euler".into()
        } else if sde_class == SdeClass::Ddpm {
            "ddpm".into()
        } else if edp {
            "ode_dpmsolver++_2M".into()
        } else if dit {
            "ddim".into()
        } else {
            "ddpm".into()
        }
    });
    // DiffuserLite's planners sample 3 quad_continuous steps (its scripts'
    // `sample_steps=3, sample_step_schedule="quad_continuous"`).
    let diffuserlite = pipeline.as_deref() == Some("diffuserlite");
    let mut steps = o.steps.unwrap_or(if edp {
        15
    } else if diffuserlite {
        3
    } else if dit {
        20
    } else {
        5
    });
    match sde_class {
        SdeClass::DiscreteDiffusionSDE => steps = steps.min(diffusion.diffusion_steps),
        // Legacy DDPM always runs its T levels.
        SdeClass::Ddpm => steps = diffusion.diffusion_steps,
        _ => {}
    }
    // The Decision Diffuser pipeline's inverse dynamics: model.json's
    // `invdyn` entry needs its weights in the folder.
    let (invdyn, invdyn_path) = match mj.get("invdyn").filter(|v| !v.is_null()) {
        None => {
            // Weights the entry would have read are not dropped silently.
            // (DiffuserLite saves a FancyMlpInvDynamic, keys `model.*`, which
            // scoreflow does not run: its planner converts alone.)
            let mlp_invdyn = |name: &&&str| {
                let path = dir.join(name);
                path.is_file()
                    && read_state_dict(&path)
                        .map(|t| t.keys().any(|k| k.starts_with("mlp.")))
                        .unwrap_or(true)
            };
            if let Some(name) = INVDYN_FILES.iter().find(mlp_invdyn) {
                return Err(bad(format!(
                    "this folder has {name} (inverse dynamics) but model.json has no `invdyn` \
                     entry: add {{\"invdyn\": {{\"o_dim\": .., \"a_dim\": .., \"hidden_dim\": \
                     .., \"out_activation\": \"Tanh\"}}}} (MlpInvDynamic's arguments), or move \
                     {name} out of the folder to convert the planner alone"
                )));
            }
            (None, None)
        }
        Some(v) => {
            // MlpInvDynamic's arguments (optim_params and device do not
            // change inference).
            const INVDYN_KEYS: &[&str] = &[
                "o_dim",
                "a_dim",
                "hidden_dim",
                "out_activation",
                "optim_params",
                "device",
            ];
            if let Some(k) =
                (v.as_object()).and_then(|o| o.keys().find(|k| !INVDYN_KEYS.contains(&k.as_str())))
            {
                return Err(bad(format!(
                    "invdyn.{k} is not an argument of MlpInvDynamic: expected one of {}",
                    INVDYN_KEYS.join(", ")
                )));
            }
            let get = |k: &str| {
                v[k].as_u64().map(|x| x as usize).ok_or_else(|| {
                    bad(format!(
                        "invdyn.{k} = {}: expected a non-negative integer",
                        v[k]
                    ))
                })
            };
            let config = InvDynConfig {
                o_dim: get("o_dim")?,
                a_dim: get("a_dim")?,
                hidden_dim: get("hidden_dim")?,
                out_activation: str_at("invdyn.out_activation")?.unwrap_or_else(|| "Tanh".into()),
            };
            let path = invdyn_weights(dir)?;
            (Some(config), Some(path))
        }
    };
    let cfg = CdConfig {
        invdyn,
        backbone,
        diffusion,
        temperature,
    };
    cfg.validate().map_err(&bad)?;
    // After the config's checks, so a huge level count is named as such.
    if steps == 0 || steps > MAX_STEPS {
        return Err(bad(format!(
            "sampling steps {steps}: expected 1 to {MAX_STEPS}"
        )));
    }
    let mut meta = cfg.meta(
        &solver,
        steps,
        o.w_cfg.unwrap_or(1.0),
        Some(format!(
            "CleanDiffuser {} ({}), model_ema of {}",
            net_class,
            pipeline.as_deref().unwrap_or("?"),
            dir.display()
        )),
    );
    // Legacy EDM has no step schedule; the name follows the process's
    // time family (a discrete one takes "quad").
    if diffuserlite && sde_class != SdeClass::Edm {
        meta.diffusion.schedule = crate::cd::sde::StepSchedule::Quad.name_for(sde_class);
    }
    let all = read_weights(dir)?;
    let expected = cfg.expected_tensors();
    // The network's tensors (backbone and condition net): any the config
    // does not expect is reported with the missing and misshapen ones.
    let mut tensors: BTreeMap<String, Tensor> = all
        .into_iter()
        .filter(|(k, _)| k.starts_with("diffusion.") || k.starts_with("condition."))
        .collect();
    if let BackboneConfig::ChiT(c) = &cfg.backbone {
        // ChiTransformer's attention masks are parameters; the kernels apply
        // upstream's by construction, so a checkpoint's must be those.
        let (mask, memory_mask) = c.masks();
        for (name, want) in [
            ("diffusion.mask", mask),
            ("diffusion.memory_mask", memory_mask),
        ] {
            if let Some(t) = tensors.remove(name) {
                if t.data != want {
                    return Err(bad(format!(
                        "{name} is not upstream's causal / memory mask for Ta {} and To {}: \
                         custom masks are not supported",
                        c.ta, c.to
                    )));
                }
            }
        }
    }
    if let Some(path) = &invdyn_path {
        // `invdyn.save` = `Mlp.state_dict()`: keys mlp.*, kept under invdyn.
        for (k, v) in read_state_dict(path)? {
            tensors.insert(format!("invdyn.{k}"), v);
        }
    }
    let file = ModelFile {
        path: dir.to_path_buf(),
        meta: meta.clone(),
        tensors: tensors
            .iter()
            .map(|(k, v)| (k.clone(), v.clone()))
            .collect::<HashMap<_, _>>(),
    };
    file.check(&expected)?;
    Ok((meta, tensors))
}

/// The inverse dynamics' weights file of `dir` (the first of [`INVDYN_FILES`]).
fn invdyn_weights(dir: &Path) -> Result<PathBuf> {
    INVDYN_FILES
        .iter()
        .map(|name| dir.join(name))
        .find(|p| p.is_file())
        .ok_or_else(|| {
            fail(
                dir,
                format!(
                    "model.json has an `invdyn` entry (the pipeline's inverse dynamics), but \
                     this folder has no {}: expected one of them (upstream's \
                     MlpInvDynamic.save writes invdyn_ckpt_latest.pt), or remove `invdyn` \
                     from model.json to convert the planner without inverse dynamics",
                    INVDYN_FILES.join(" or ")
                ),
            )
        })
}
