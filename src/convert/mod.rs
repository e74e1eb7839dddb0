//! Converters from upstream checkpoints to scoreflow model files.

pub mod beso;
pub mod hydra;
pub mod pickle;

pub use beso::convert_beso;
pub use hydra::HydraConfig;
pub use pickle::read_state_dict;

use crate::error::{Error, Result};
use std::path::Path;

/// Checkpoint kinds `convert_main` understands.
pub const SUPPORTED_KINDS: &[&str] = &["beso"];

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
    crate::weights::write_model(output, &meta, &tensors)
}
