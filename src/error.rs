//! One error type for everything a caller can get wrong (or a device can lose).

use std::path::PathBuf;

#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum Error {
    #[error("cannot read {path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("cannot write {path}: {source}")]
    Write {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("refusing to overwrite {path}: {why}; give another output path")]
    Overwrite { path: PathBuf, why: String },
    #[error("{path}: not a valid safetensors file: {reason}")]
    BadFile { path: PathBuf, reason: String },
    #[error("{path}: model metadata: {reason}")]
    BadMetadata { path: PathBuf, reason: String },
    /// Every tensor problem found in a model file, one line each.
    #[error("{path}: the model's tensors do not match its metadata:\n  {}", problems.join("\n  "))]
    Tensors {
        path: PathBuf,
        problems: Vec<String>,
    },
    #[error("unsupported architecture {found:?}: expected one of {expected}")]
    UnknownArchitecture { found: String, expected: String },
    #[error("input `{name}`: {reason}")]
    BadInput { name: String, reason: String },
    #[error("unknown sampler {found:?}: expected one of {expected}")]
    UnknownSampler { found: String, expected: String },
    #[error("unknown schedule {found:?}: expected one of {expected}")]
    UnknownSchedule { found: String, expected: String },
    #[error("invalid option `{name}`: {reason}")]
    BadOption { name: String, reason: String },
    #[error("checkpoint {path}: {reason}")]
    Checkpoint { path: PathBuf, reason: String },
    #[error("no GPU adapter found ({0}); install a Vulkan driver (e.g. `apt-get install mesa-vulkan-drivers`) or Mesa's EGL for the GL fallback")]
    NoAdapter(String),
    #[error("SCOREFLOW_ADAPTER={wanted:?} matches no adapter; available: {available}")]
    AdapterNotFound { wanted: String, available: String },
    #[error("GPU device request failed: {0}")]
    Device(String),
    #[error("too large: {0}")]
    TooLarge(String),
    #[error("GPU error during {during}: {reason}")]
    Gpu { during: String, reason: String },
    /// A result came back with NaN or inf: never returned as a sample.
    #[error(
        "the sampled `{what}` has {value} at flat index {index}: the model's weights or \
             the call's settings overflow float32"
    )]
    NonFinite {
        what: String,
        index: usize,
        value: f32,
    },
    /// `Submits::cancel` ended the call at a submit boundary, after `done`
    /// dispatches had run; the model is unchanged and the next call runs
    /// normally.
    #[error("the call was cancelled at a submit boundary, after {done} dispatches had run")]
    Cancelled { done: usize },
}

pub type Result<T> = std::result::Result<T, Error>;

impl Error {
    pub fn input(name: &str, reason: impl Into<String>) -> Self {
        Error::BadInput {
            name: name.to_string(),
            reason: reason.into(),
        }
    }
    pub fn option(name: &str, reason: impl Into<String>) -> Self {
        Error::BadOption {
            name: name.to_string(),
            reason: reason.into(),
        }
    }
}

/// `Ok` when every value of the result `what` is finite, else
/// [`Error::NonFinite`] at the first that is not.
pub fn finite_output(what: &str, v: &[f32]) -> Result<()> {
    match v.iter().position(|x| !x.is_finite()) {
        None => Ok(()),
        Some(index) => Err(Error::NonFinite {
            what: what.to_string(),
            index,
            value: v[index],
        }),
    }
}

/// Largest magnitude an input value may have. Inputs are model-space
/// (normalised) values and noise; near 1e19 float32 squares overflow inside
/// the networks' norms, and the output stops depending on the input.
pub const MAX_INPUT: f32 = 1e8;

/// A user's number as a message shows it: plain where that is short, else
/// in exponent form (1e30, not thirty-one digits).
pub fn show(v: f32) -> String {
    if v == 0.0 || !v.is_finite() || (1e-4..1e6).contains(&v.abs()) {
        format!("{v}")
    } else {
        format!("{v:e}")
    }
}

/// `Ok` when every value of input `name` is finite and within
/// [`MAX_INPUT`], else an error naming the first that is not.
pub fn finite(name: &str, v: &[f32]) -> Result<()> {
    match v.iter().position(|x| !x.is_finite() || x.abs() > MAX_INPUT) {
        None => Ok(()),
        Some(i) => Err(Error::input(
            name,
            format!(
                "value at flat index {i} is {}: expected finite numbers within +-{MAX_INPUT:e} \
                 (model-space values; far larger ones overflow float32 inside the network)",
                show(v[i])
            ),
        )),
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn large_and_tiny_numbers_show_in_exponent_form() {
        use super::show;
        assert_eq!(show(1e30), "1e30");
        assert_eq!(show(-2.5e7), "-2.5e7");
        assert_eq!(show(1e-7), "1e-7");
        assert_eq!(show(1.25), "1.25");
        assert_eq!(show(0.0), "0");
        assert_eq!(show(f32::NAN), "NaN");
    }
}
