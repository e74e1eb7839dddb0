//! Converters from upstream checkpoints to scoreflow model files.

pub mod beso;
pub mod cd;
pub mod dd;
pub mod hydra;
pub mod pickle;

pub use beso::convert_beso;
pub use cd::convert_cleandiffuser;
pub use dd::convert_dd;
pub use hydra::HydraConfig;
pub use pickle::read_state_dict;

use crate::error::{Error, Result};
use std::path::Path;

/// A JSON value's type, for the converters' error messages.
pub(crate) fn json_kind(v: &serde_json::Value) -> &'static str {
    use serde_json::Value;
    match v {
        Value::Null => "null",
        Value::Bool(_) => "a boolean",
        Value::Number(_) => "a number",
        Value::String(_) => "a string",
        Value::Array(_) => "a list",
        Value::Object(_) => "an object",
    }
}

/// Checkpoint kinds `convert_main` understands.
pub const SUPPORTED_KINDS: &[&str] = &["beso", "dd", "cleandiffuser"];

/// `scoreflow convert KIND DIR -o OUTPUT [--normalizer FILE]`: converts and
/// writes one model file.
pub fn convert_main(
    kind: &str,
    dir: &Path,
    output: &Path,
    normalizer: Option<&Path>,
) -> Result<()> {
    let (meta, tensors) = match kind {
        "beso" => convert_beso(dir, normalizer)?,
        "dd" => {
            if let Some(n) = normalizer {
                return Err(Error::Checkpoint {
                    path: n.to_path_buf(),
                    reason: "dd models take no normaliser file (their CDF normaliser is not \
                             supported; inputs and outputs are in normalised space)"
                        .into(),
                });
            }
            convert_dd(dir, &dd::DdOverrides::default())?
        }
        "cleandiffuser" => {
            let (meta, mut tensors) = convert_cleandiffuser(dir, &cd::CdOverrides::default())?;
            if let Some(path) = normalizer {
                // Upstream recomputes its normalisers from the data set at
                // start: their exported statistics ride along in the file.
                let sides = crate::cd::normalizer::SIDES
                    .map(|side| crate::cd::normalizer::CdNormalizer::from_file(path, side));
                let [obs, action] = sides;
                let (obs, action) = (obs?, action?);
                if obs.dim().is_none() && action.dim().is_none() {
                    return Err(Error::Checkpoint {
                        path: path.to_path_buf(),
                        reason: "has no obs_mean/obs_std, obs_min/obs_max or the action_ \
                                 equivalents: expected a CleanDiffuser pipeline's normaliser \
                                 statistics"
                            .into(),
                    });
                }
                for (side, n) in [("obs", &obs), ("action", &action)] {
                    for (name, data) in n.tensors(side) {
                        let shape = vec![data.len()];
                        tensors.insert(name, crate::weights::Tensor { shape, data });
                    }
                }
                let stats_error = |reason: String| Error::Checkpoint {
                    path: path.to_path_buf(),
                    reason,
                };
                // A flattened observation window (DiT1d, the MLPs' condition
                // nets) leaves the frame width to model.json's `obs_dim`.
                let text = crate::weights::read_text(&dir.join("model.json"))?;
                let mj: serde_json::Value = serde_json::from_str(&text).unwrap_or_default();
                if let (Some(d), Some(want)) = (obs.dim(), mj["obs_dim"].as_u64()) {
                    if d as u64 != want {
                        return Err(stats_error(format!(
                            "normalizer obs_* has {d} values: expected model.json's obs_dim = \
                             {want}"
                        )));
                    }
                }
                // The widths against the model, as loading will check them.
                let file = crate::weights::ModelFile {
                    path: path.to_path_buf(),
                    meta: meta.clone(),
                    tensors: tensors.clone().into_iter().collect(),
                };
                crate::cd::CleanDiffuser::check_file(&file).map_err(|e| match e {
                    Error::BadMetadata { reason, .. } => stats_error(reason),
                    other => other,
                })?;
            }
            (meta, tensors)
        }
        _ => {
            return Err(Error::Checkpoint {
                path: dir.to_path_buf(),
                reason: format!(
                    "unknown checkpoint kind `{kind}`; supported kinds: {}",
                    SUPPORTED_KINDS.join(", ")
                ),
            })
        }
    };
    // What `info` and the loaders check, so no file is written that they
    // would then refuse.
    let file = crate::weights::ModelFile {
        path: output.to_path_buf(),
        meta,
        tensors: tensors.into_iter().collect(),
    };
    crate::engine::check_model_file(&file).map_err(|e| Error::Checkpoint {
        path: dir.to_path_buf(),
        reason: format!("the converted model would not load: {e}"),
    })?;
    let tensors = file.tensors.into_iter().collect();
    crate::weights::write_model(output, &file.meta, &tensors)
}
