//! Decision Diffuser (`anuragajay/decision-diffuser`) checkpoints to
//! `dd_temporal_unet` model files.
//!
//! Input: a run folder holding `checkpoint/state.pt` (what upstream's
//! `Trainer.save()` writes: `{'step', 'model', 'ema'}`; evaluation uses
//! `'ema'`, and so does this), or a flat `state_dict.safetensors` of
//! `ckpt['ema']`, or either file itself. The network shape is inferred from
//! the tensor shapes (`kernel_size` too). The horizon, guidance w and test return are not in the
//! checkpoint (docs/decision-diffuser.md §5): they come from an optional
//! `config.json` beside it (the fixtures' format: `model_kwargs_eval`,
//! `diffusion_kwargs_eval`, `Config`), else the horizon from the training
//! loss weights `loss_fn.weights` [H, O] and upstream's defaults w = 1.2,
//! test_ret = 0.9.

use super::pickle::{read_safetensors_state_dict, read_torch_zip_entry};
use crate::dd::{DdConfig, ARCHITECTURE};
use crate::engine::MAX_GUIDANCE;
use crate::error::{Error, Result};
use crate::weights::{DiffusionDefaults, ModelFile, ModelMeta, Tensor, FORMAT_VERSION};
use serde_json::Value;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// Upstream `condition_guidance_w` and `test_ret` defaults (locomotion config).
pub const DEFAULT_GUIDANCE: f32 = 1.2;
pub const DEFAULT_TEST_RET: f32 = 0.9;

/// Settings the checkpoint does not hold; `None` takes config.json, then the defaults.
#[derive(Clone, Debug, Default)]
pub struct DdOverrides {
    pub horizon: Option<usize>,
    pub guidance: Option<f32>,
    pub test_ret: Option<f32>,
}

fn fail(path: &Path, reason: impl Into<String>) -> Error {
    Error::Checkpoint {
        path: path.to_path_buf(),
        reason: reason.into(),
    }
}

/// The checkpoint file and the folder to look for config.json in.
fn find_checkpoint(path: &Path) -> Result<(PathBuf, PathBuf)> {
    if path.is_file() {
        let dir = path.parent().unwrap_or(Path::new(".")).to_path_buf();
        // checkpoint/state.pt sits one level below the run folder.
        let dir = if dir.file_name().is_some_and(|n| n == "checkpoint") {
            dir.parent().unwrap_or(Path::new(".")).to_path_buf()
        } else {
            dir
        };
        return Ok((path.to_path_buf(), dir));
    }
    if !path.is_dir() {
        return Err(fail(path, "no such file or folder"));
    }
    for name in ["checkpoint/state.pt", "state.pt", "state_dict.safetensors"] {
        let p = path.join(name);
        if p.is_file() {
            return Ok((p, path.to_path_buf()));
        }
    }
    Err(fail(
        path,
        "no checkpoint/state.pt, state.pt or state_dict.safetensors in this folder",
    ))
}

/// Reads `ckpt['ema']` of a torch checkpoint, or a flat safetensors state_dict.
pub fn read_dd_state_dict(path: &Path) -> Result<BTreeMap<String, Tensor>> {
    let bytes = crate::weights::read_file(path)?;
    if bytes.starts_with(b"PK") {
        read_torch_zip_entry(path, &bytes, "ema")
    } else if bytes.starts_with(&[0x80, 0x02, 0x8a, 0x0a]) {
        // Pickled magic number: the legacy (pre-1.6) torch.save format.
        Err(fail(
            path,
            "this is the legacy (pre-1.6) torch.save format, which is not supported; re-save \
             it with torch >= 1.6 (`torch.save(torch.load(f), f)`) or export safetensors",
        ))
    } else {
        read_safetensors_state_dict(path, &bytes)
    }
}

/// Every one of `keys` (paths like `a.b`) present in config.json, in
/// order, each parsed by `parse`; a present value of another type is an
/// error naming its key and `expected`. So is null: upstream reads None as
/// false (`predict_epsilon`, `clip_denoised`) or fails on it, so "not set"
/// would be the wrong reading.
fn typed<'k, T>(
    config: Option<&Value>,
    path: &Path,
    keys: &'k [impl AsRef<str>],
    parse: impl Fn(&Value) -> Option<T>,
    expected: &str,
) -> Result<Vec<(&'k str, T)>> {
    let Some(config) = config else {
        return Ok(Vec::new());
    };
    let present = keys.iter().map(AsRef::as_ref).filter_map(|k| {
        k.split('.')
            .try_fold(config, |v, part| v.get(part))
            .map(|x| (k, x))
    });
    present
        .map(|(k, v)| {
            parse(v)
                .map(|t| (k, t))
                .ok_or_else(|| fail(path, format!("`{k}` is {v}: expected {expected}")))
        })
        .collect()
}

/// The first of `values` (a setting as [`typed`] found it); every other
/// must agree: which section wins is not upstream's to say, so two that
/// differ are an error naming both.
fn agreed<'k, T: PartialEq + std::fmt::Debug>(
    path: &Path,
    values: Vec<(&'k str, T)>,
) -> Result<Option<(&'k str, T)>> {
    let mut values = values.into_iter();
    let Some(first) = values.next() else {
        return Ok(None);
    };
    if let Some((k, v)) = values.find(|(_, v)| *v != first.1) {
        return Err(fail(
            path,
            format!(
                "`{}` is {:?} but `{k}` is {v:?}: expected them to agree",
                first.0, first.1
            ),
        ));
    }
    Ok(Some(first))
}

fn as_usize(v: &Value) -> Option<usize> {
    v.as_u64().map(|x| x as usize)
}

const AS_USIZE: &str = "a non-negative integer";

/// config.json's value of a setting given under any of `keys`, as a
/// non-negative integer.
fn config_usize(config: Option<&Value>, path: &Path, keys: &[&str]) -> Result<Option<usize>> {
    let values = typed(config, path, keys, as_usize, AS_USIZE)?;
    Ok(agreed(path, values)?.map(|(_, v)| v))
}

/// config.json's number for a sampling setting (guidance, test return),
/// with its key: the first of `keys` present wins. Evaluating at another w
/// or return than training used is normal, so the sections need not agree;
/// every present value must still be a number.
fn config_f32<'k>(
    config: Option<&Value>,
    path: &Path,
    keys: &'k [&str],
) -> Result<Option<(&'k str, f32)>> {
    let values = typed(
        config,
        path,
        keys,
        |v| v.as_f64().map(|x| x as f32),
        "a number",
    )?;
    Ok(values.into_iter().next())
}

/// The sections of config.json scoreflow reads.
const SECTIONS: [&str; 5] = [
    "model_kwargs_eval",
    "model_kwargs_train",
    "diffusion_kwargs_eval",
    "diffusion_kwargs_train",
    "Config",
];

/// config.json is an object whose known sections are objects; a name that
/// looks like a section but is none (`diffusion_kwargs`, `Confg`) is an
/// error rather than settings silently dropped. Other top-level entries
/// (the fixtures' provenance notes) are left alone.
fn check_config_layout(config: &Value, path: &Path) -> Result<()> {
    let Some(top) = config.as_object() else {
        return Err(fail(
            path,
            format!(
                "is {}: expected a JSON object with the sections {}",
                super::json_kind(config),
                SECTIONS.join(", ")
            ),
        ));
    };
    for (k, v) in top {
        let known = SECTIONS.contains(&k.as_str());
        if known && !v.is_object() && !v.is_null() {
            return Err(fail(
                path,
                format!(
                    "`{k}` is {}: expected an object of arguments",
                    super::json_kind(v)
                ),
            ));
        }
        let lower = k.to_ascii_lowercase();
        if !known && (lower.contains("kwargs") || lower.starts_with("conf")) {
            return Err(fail(
                path,
                format!(
                    "`{k}` is not a section scoreflow reads: expected {} (its settings would be \
                     ignored)",
                    SECTIONS.join(", ")
                ),
            ));
        }
    }
    Ok(())
}

/// Converts a Decision Diffuser checkpoint into model metadata and tensors.
pub fn convert_dd(
    path: &Path,
    overrides: &DdOverrides,
) -> Result<(ModelMeta, BTreeMap<String, Tensor>)> {
    let (ckpt, dir) = find_checkpoint(path)?;
    let config_path = dir.join("config.json");
    let config: Option<Value> = if config_path.is_file() {
        let text = crate::weights::read_text(&config_path)?;
        Some(
            serde_json::from_str(&text)
                .map_err(|e| fail(&config_path, format!("not valid JSON: {e}")))?,
        )
    } else {
        None
    };
    if let Some(c) = &config {
        check_config_layout(c, &config_path)?;
    }
    let mut tensors = read_dd_state_dict(&ckpt)?;
    let shape = |name: &str| -> Result<Vec<usize>> {
        tensors.get(name).map(|t| t.shape.clone()).ok_or_else(|| {
            fail(
                &ckpt,
                format!(
                    "missing tensor `{name}`: not a GaussianInvDynDiffusion state_dict \
                     with a returns-conditioned TemporalUnet"
                ),
            )
        })
    };
    let dim_of = |name: &str, s: &[usize], rank: usize| -> Result<()> {
        if s.len() == rank {
            Ok(())
        } else {
            Err(fail(
                &ckpt,
                format!("tensor `{name}` has shape {s:?}: expected {rank} dimensions"),
            ))
        }
    };
    let t1 = shape("model.time_mlp.1.weight")?;
    dim_of("model.time_mlp.1.weight", &t1, 2)?;
    let dim = t1[1];
    let f1 = shape("model.final_conv.1.weight")?;
    dim_of("model.final_conv.1.weight", &f1, 3)?;
    let obs_dim = f1[0];
    let inv4 = shape("inv_model.4.weight")?;
    dim_of("inv_model.4.weight", &inv4, 2)?;
    let (action_dim, inv_hidden) = (inv4[0], inv4[1]);
    let betas = shape("betas")?;
    dim_of("betas", &betas, 1)?;
    let n_timesteps = betas[0];
    let first_conv = "model.downs.0.0.blocks.0.block.0.weight";
    let kernel_size = match tensors.get(first_conv).map(|t| t.shape.as_slice()) {
        Some(&[_, _, k]) => k,
        // Named by the shape check below.
        _ => crate::model::temporal_unet::KERNEL,
    };
    let mut dim_mults = Vec::new();
    while let Some(t) = tensors.get(&format!(
        "model.downs.{}.0.blocks.0.block.0.weight",
        dim_mults.len()
    )) {
        let co = t.shape.first().copied().unwrap_or(0);
        if dim == 0 || co % dim != 0 {
            return Err(fail(
                &ckpt,
                format!(
                    "down level {} has width {co}, not a multiple of dim {dim}",
                    dim_mults.len()
                ),
            ));
        }
        dim_mults.push(co / dim);
    }
    if dim_mults.is_empty() {
        return Err(fail(
            &ckpt,
            "no `model.downs.0.*` tensors: not a TemporalUnet",
        ));
    }
    if !tensors.contains_key("model.returns_mlp.0.weight") {
        return Err(fail(
            &ckpt,
            "no `model.returns_mlp.*`: only returns-conditioned models (returns_condition=True) \
             are supported",
        ));
    }

    // The kwargs sections hold upstream's constructor arguments
    // (anuragajay/decision-diffuser, models/temporal.py and diffusion.py):
    // another key would be upstream's TypeError, so a misspelt switch is
    // not silently its default.
    const TEMPORAL_UNET: &[&str] = &[
        "horizon",
        "transition_dim",
        "cond_dim",
        "dim",
        "dim_mults",
        "returns_condition",
        "condition_dropout",
        "calc_energy",
        "kernel_size",
    ];
    const INV_DYN_DIFFUSION: &[&str] = &[
        "horizon",
        "observation_dim",
        "action_dim",
        "n_timesteps",
        "loss_type",
        "clip_denoised",
        "predict_epsilon",
        "hidden_dim",
        "action_weight",
        "loss_discount",
        "loss_weights",
        "returns_condition",
        "condition_guidance_w",
        "ar_inv",
        "train_only_inv",
    ];
    for (section, class, allowed) in [
        ("model_kwargs_eval", "TemporalUnet", TEMPORAL_UNET),
        ("model_kwargs_train", "TemporalUnet", TEMPORAL_UNET),
        (
            "diffusion_kwargs_eval",
            "GaussianInvDynDiffusion",
            INV_DYN_DIFFUSION,
        ),
        (
            "diffusion_kwargs_train",
            "GaussianInvDynDiffusion",
            INV_DYN_DIFFUSION,
        ),
    ] {
        let keys = config
            .as_ref()
            .and_then(|c| c.get(section))
            .and_then(Value::as_object);
        if let Some(k) = keys.and_then(|o| o.keys().find(|k| !allowed.contains(&k.as_str()))) {
            return Err(fail(
                &config_path,
                format!(
                    "`{section}.{k}` is not an argument of upstream's {class}: expected one of {}",
                    allowed.join(", ")
                ),
            ));
        }
    }
    // Training-only, but upstream builds Bernoulli(1 - p) from it: a value
    // outside [0, 1] is a model upstream could not have constructed.
    let keys: Vec<String> = SECTIONS
        .iter()
        .map(|section| format!("{section}.condition_dropout"))
        .collect();
    let dropouts = typed(
        config.as_ref(),
        &config_path,
        &keys,
        Value::as_f64,
        "a number",
    )?;
    if let Some((k, p)) = dropouts
        .into_iter()
        .find(|&(_, p)| !(0.0..=1.0).contains(&p))
    {
        return Err(fail(
            &config_path,
            format!("`{k}` is {p}: expected a probability in [0, 1] (upstream's Bernoulli)"),
        ));
    }
    // Switches of upstream's model and diffusion that change inference: only
    // the released models' settings are implemented, so another is an error
    // rather than a silently different sampler.
    for (name, want, what) in [
        ("predict_epsilon", true, "the network predicts the noise"),
        ("clip_denoised", true, "x0 is clipped to [-1, 1]"),
        ("returns_condition", true, "returns-conditioned"),
        ("ar_inv", false, "the MLP inverse dynamics, not ARInvModel"),
        ("calc_energy", false, "no energy parameterisation"),
    ] {
        let keys: Vec<String> = ["diffusion_kwargs_eval", "model_kwargs_eval"]
            .iter()
            .chain(&["diffusion_kwargs_train", "model_kwargs_train", "Config"])
            .map(|section| format!("{section}.{name}"))
            .collect();
        // Each key the config gives: a wrong value anywhere is named as such.
        let values = typed(
            config.as_ref(),
            &config_path,
            &keys,
            Value::as_bool,
            "true or false",
        )?;
        if let Some((key, v)) = values.into_iter().find(|&(_, v)| v != want) {
            {
                return Err(fail(
                    &config_path,
                    format!(
                        "`{key}` is {v}: only {name} = {want} ({what}; the released \
                         configs' value) is supported"
                    ),
                ));
            }
        }
    }
    let cfg_usize = |keys: &[&str]| config_usize(config.as_ref(), &config_path, keys);
    // Whatever config.json says must agree with the tensors.
    let mut problems = Vec::new();
    for (what, keys, inferred) in [
        (
            "dim",
            &[
                "model_kwargs_eval.dim",
                "model_kwargs_train.dim",
                "Config.dim",
            ][..],
            dim,
        ),
        (
            "observation_dim",
            &[
                "diffusion_kwargs_eval.observation_dim",
                "diffusion_kwargs_train.observation_dim",
                "observation_dim",
                "Config.observation_dim",
            ][..],
            obs_dim,
        ),
        (
            "action_dim",
            &[
                "diffusion_kwargs_eval.action_dim",
                "diffusion_kwargs_train.action_dim",
                "action_dim",
                "Config.action_dim",
            ][..],
            action_dim,
        ),
        (
            "hidden_dim",
            &[
                "diffusion_kwargs_eval.hidden_dim",
                "diffusion_kwargs_train.hidden_dim",
                "Config.hidden_dim",
            ][..],
            inv_hidden,
        ),
        // TemporalUnet's channels are the states (actions live in the
        // inverse dynamics).
        (
            "transition_dim",
            &[
                "model_kwargs_eval.transition_dim",
                "model_kwargs_train.transition_dim",
            ][..],
            obs_dim,
        ),
        (
            "kernel_size",
            &[
                "model_kwargs_eval.kernel_size",
                "model_kwargs_train.kernel_size",
                "Config.kernel_size",
            ][..],
            kernel_size,
        ),
        (
            "n_timesteps",
            &[
                "diffusion_kwargs_eval.n_timesteps",
                "diffusion_kwargs_train.n_timesteps",
                "Config.n_diffusion_steps",
            ][..],
            n_timesteps,
        ),
    ] {
        // Each key the config gives, so every wrong one is named.
        for (key, v) in typed(config.as_ref(), &config_path, keys, as_usize, AS_USIZE)? {
            if v != inferred {
                problems.push(format!(
                    "{what} is {v} in config.json (`{key}`) but {inferred} in the tensors"
                ));
            }
        }
    }
    let dim_mults_keys = [
        "model_kwargs_eval.dim_mults",
        "model_kwargs_train.dim_mults",
        "Config.dim_mults",
    ];
    let as_list = |v: &Value| {
        (v.as_array()?.iter())
            .map(as_usize)
            .collect::<Option<Vec<usize>>>()
    };
    for (key, listed) in typed(
        config.as_ref(),
        &config_path,
        &dim_mults_keys,
        as_list,
        "a list of non-negative integers",
    )? {
        if listed != dim_mults {
            problems.push(format!(
                "dim_mults is {listed:?} in config.json (`{key}`) but {dim_mults:?} in the tensors"
            ));
        }
    }
    let loss_h = tensors
        .get("loss_fn.weights")
        .and_then(|t| (t.shape.len() == 2).then_some(t.shape[0]));
    const HORIZON_KEYS: &[&str] = &[
        "model_kwargs_eval.horizon",
        "diffusion_kwargs_eval.horizon",
        "model_kwargs_train.horizon",
        "diffusion_kwargs_train.horizon",
        "Config.horizon",
    ];
    // An override replaces config.json's horizon, disagreeing sections and all.
    let cfg_h = match overrides.horizon {
        Some(_) => None,
        None => cfg_usize(HORIZON_KEYS)?,
    };
    let horizon = match (overrides.horizon, cfg_h, loss_h) {
        (Some(h), _, _) | (None, Some(h), _) | (None, None, Some(h)) => h,
        (None, None, None) => {
            let keys = HORIZON_KEYS
                .iter()
                .map(|k| format!("`{k}`"))
                .collect::<Vec<_>>()
                .join(", ");
            let found = if config.is_some() {
                format!("{} has none of {keys}", config_path.display())
            } else {
                format!("there is no {}", config_path.display())
            };
            return Err(fail(
                &ckpt,
                format!(
                    "the planning horizon is not in the checkpoint: it has no `loss_fn.weights` \
                     [H, O] to read it from, and {found}; expected a config.json beside the \
                     checkpoint giving the horizon (e.g. {{\"Config\": {{\"horizon\": H}}}})"
                ),
            ));
        }
    };
    // Upstream zeroes row 0 of the loss weights exactly when
    // predict_epsilon is on: a checkpoint without config.json still says
    // how it was trained.
    if let Some(w) = tensors.get("loss_fn.weights") {
        let o = w.shape.get(1).copied().unwrap_or(0);
        if w.shape.len() == 2 && o > 0 && w.data.len() >= o && w.data[..o].iter().any(|&v| v != 0.0)
        {
            return Err(fail(
                &ckpt,
                "loss_fn.weights row 0 is not zero, so the model was trained with \
                 predict_epsilon=False (upstream zeroes that row only when the network predicts \
                 the noise): expected a noise-predicting model, the only kind scoreflow runs"
                    .to_string(),
            ));
        }
    }
    if let Some(lh) = loss_h {
        if lh != horizon {
            problems.push(format!(
                "horizon {horizon} disagrees with loss_fn.weights, which has {lh} rows"
            ));
        }
    }
    if !problems.is_empty() {
        return Err(fail(
            &ckpt,
            format!(
                "the checkpoint and {} disagree:\n  {}",
                config_path.display(),
                problems.join("\n  ")
            ),
        ));
    }
    // Typed even when overridden: a malformed config.json is reported.
    // Evaluation's sections first, training's last.
    const GUIDANCE_KEYS: &[&str] = &[
        "diffusion_kwargs_eval.condition_guidance_w",
        "condition_guidance_w",
        "Config.condition_guidance_w",
        "diffusion_kwargs_train.condition_guidance_w",
    ];
    let cfg_guidance = config_f32(config.as_ref(), &config_path, GUIDANCE_KEYS)?;
    let cfg_test_ret = config_f32(
        config.as_ref(),
        &config_path,
        &["test_ret", "Config.test_ret"],
    )?;
    let guidance = (overrides.guidance)
        .or(cfg_guidance.map(|(_, w)| w))
        .unwrap_or(DEFAULT_GUIDANCE);
    let test_ret = (overrides.test_ret)
        .or(cfg_test_ret.map(|(_, r)| r))
        .unwrap_or(DEFAULT_TEST_RET);
    let cfg = DdConfig {
        obs_dim,
        action_dim,
        horizon,
        dim,
        dim_mults,
        inv_hidden,
        n_timesteps,
        test_ret,
        kernel_size,
    };
    cfg.validate().map_err(|e| fail(&ckpt, e))?;
    // As the loader and every call check it, named by where it came from.
    if !(guidance.is_finite() && guidance.abs() <= MAX_GUIDANCE) {
        let source = if overrides.guidance.is_some() {
            "the guidance override".to_string()
        } else {
            let key = cfg_guidance.map_or("condition_guidance_w", |(k, _)| k);
            format!("`{key}` in {}", config_path.display())
        };
        return Err(fail(
            &ckpt,
            format!(
                "guidance {guidance} ({source}): expected a finite number within +-{MAX_GUIDANCE}"
            ),
        ));
    }
    // The training-only mask buffer of a different horizon would be flagged;
    // every other tensor must be what the architecture expects.
    let srm1 = tensors
        .get("sqrt_recipm1_alphas_cumprod")
        .map(|t| t.data.clone())
        .unwrap_or_default();
    let meta = ModelMeta {
        format_version: FORMAT_VERSION,
        architecture: ARCHITECTURE.into(),
        config: serde_json::to_value(&cfg).expect("config serialises"),
        // The DDPM expressed as its equivalent VE sigma range
        // (sigma_t = sqrt(1/alphabar_t - 1)); sampling uses the tables.
        diffusion: DiffusionDefaults {
            sigma_data: 1.0,
            sigma_min: srm1.first().copied().unwrap_or(1.0),
            sigma_max: srm1.last().copied().unwrap_or(1.0),
            rho: 7.0,
            sampler: "ddpm".into(),
            schedule: "cosine".into(),
            steps: n_timesteps,
            guidance,
        },
        normalizer: Default::default(),
        source: Some(format!(
            "Decision Diffuser checkpoint `{}` ({}), converted by scoreflow",
            ckpt.display(),
            if ckpt.extension().is_some_and(|e| e == "pt") {
                "'ema' weights"
            } else {
                "state_dict"
            }
        )),
    };
    let file = ModelFile {
        path: ckpt.clone(),
        meta,
        tensors: std::mem::take(&mut tensors).into_iter().collect(),
    };
    file.check(&cfg.expected_tensors())?;
    Ok((file.meta, file.tensors.into_iter().collect()))
}
