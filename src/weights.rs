//! Model files: one safetensors file, tensors under their upstream state_dict
//! names, and a `__metadata__["scoreflow"]` JSON object describing the model.

use crate::error::{Error, Result};
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

/// Key of the JSON object inside the safetensors `__metadata__` map.
pub const METADATA_KEY: &str = "scoreflow";
pub const FORMAT_VERSION: u32 = 1;

/// What `__metadata__["scoreflow"]` holds.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct ModelMeta {
    pub format_version: u32,
    /// `beso_gpt` (more architectures slot in here).
    pub architecture: String,
    /// Architecture-specific dimensions, parsed by the model file.
    pub config: serde_json::Value,
    pub diffusion: DiffusionDefaults,
    #[serde(default)]
    pub normalizer: NormalizerMeta,
    /// Free text: where the weights came from.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub source: Option<String>,
}

/// The sampling settings the model was trained/evaluated with; every one can
/// be overridden per call.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct DiffusionDefaults {
    pub sigma_data: f32,
    pub sigma_min: f32,
    pub sigma_max: f32,
    #[serde(default = "default_rho")]
    pub rho: f32,
    pub sampler: String,
    pub schedule: String,
    pub steps: usize,
    #[serde(default = "default_guidance")]
    pub guidance: f32,
}

fn default_rho() -> f32 {
    7.0
}
fn default_guidance() -> f32 {
    1.0
}

/// Upstream BESO's scalers. Statistics live in the file as tensors:
/// `normalizer.obs_mean`, `normalizer.obs_std` (standard, minmax: inputs are
/// `(x - mean) / (std + 1e-12)`), `normalizer.action_mean`,
/// `normalizer.action_std` (standard: output `y * (std + 1e-12) + mean`),
/// `normalizer.action_min`, `normalizer.action_max` (minmax: output
/// `(y + 1) / 2 * (max - min) + min`), and optionally `normalizer.clip_low`,
/// `normalizer.clip_high` (model-space clamp bounds, already `bound * 1.1`
/// rounded from f64 as upstream's `clip_action`).
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct NormalizerMeta {
    /// `identity` (upstream `Scaler` with scale_data false), `standard`
    /// (`Scaler`, scale_data true) or `minmax` (`MinMaxScaler`, scale_data true).
    #[serde(default = "identity")]
    pub kind: String,
    /// Goal feature indices zeroed after scaling (upstream block push).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub goal_zero_dims: Vec<usize>,
}

impl Default for NormalizerMeta {
    fn default() -> Self {
        NormalizerMeta {
            kind: identity(),
            goal_zero_dims: Vec::new(),
        }
    }
}

fn identity() -> String {
    "identity".to_string()
}

/// The statistics (short names, without `normalizer.`) a normaliser kind's
/// scaler needs: none for `identity` or an unknown kind (refused later, by
/// name, when the normaliser is built).
pub fn required_stats(kind: &str) -> &'static [&'static str] {
    match kind {
        "standard" => &["obs_mean", "obs_std", "action_mean", "action_std"],
        "minmax" => &["obs_mean", "obs_std", "action_min", "action_max"],
        _ => &[],
    }
}

pub const NORMALIZER_TENSORS: &[&str] = &[
    "normalizer.obs_mean",
    "normalizer.obs_std",
    "normalizer.action_mean",
    "normalizer.action_std",
    "normalizer.action_min",
    "normalizer.action_max",
    "normalizer.clip_low",
    "normalizer.clip_high",
];

/// A tensor read from the file, always converted to f32 row-major.
#[derive(Clone, Debug)]
pub struct Tensor {
    pub shape: Vec<usize>,
    pub data: Vec<f32>,
}

/// One expectation an architecture has of the file.
pub struct Expected {
    pub name: String,
    pub shape: Vec<usize>,
    pub required: bool,
}

impl Expected {
    pub fn required(name: impl Into<String>, shape: &[usize]) -> Self {
        Expected {
            name: name.into(),
            shape: shape.to_vec(),
            required: true,
        }
    }
    pub fn optional(name: impl Into<String>, shape: &[usize]) -> Self {
        Expected {
            name: name.into(),
            shape: shape.to_vec(),
            required: false,
        }
    }
}

/// A parsed model file: metadata plus every tensor as f32.
#[derive(Clone)]
pub struct ModelFile {
    pub path: PathBuf,
    pub meta: ModelMeta,
    pub tensors: HashMap<String, Tensor>,
}

impl std::fmt::Debug for ModelFile {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ModelFile")
            .field("path", &self.path)
            .field("architecture", &self.meta.architecture)
            .field("tensors", &self.tensors.len())
            .finish_non_exhaustive()
    }
}

/// The bytes of a file or pipe (`<(gen)` ends when its writer does). A
/// device is refused before reading: /dev/zero has no end to read to.
pub fn read_file(path: &Path) -> Result<Vec<u8>> {
    let io = |source| Error::Io {
        path: path.to_path_buf(),
        source,
    };
    let meta = std::fs::metadata(path).map_err(io)?;
    if meta.is_dir() {
        return Err(io(std::io::Error::other("it is a folder; expected a file")));
    }
    #[cfg(unix)]
    {
        use std::os::unix::fs::FileTypeExt;
        if !(meta.is_file() || meta.file_type().is_fifo()) {
            return Err(io(std::io::Error::other(
                "it is a device, not a file or pipe; expected a file",
            )));
        }
    }
    if meta.is_file() {
        return std::fs::read(path).map_err(io);
    }
    // A pipe has no size to check: read at most half the host's free
    // memory (`<(yes)` would otherwise fill it).
    let cap = crate::gpu::host_memory_available().map_or(u64::MAX, |m| m / 2);
    let bytes = read_prefix(path, cap.saturating_add(1)).map_err(io)?;
    if bytes.len() as u64 > cap {
        return Err(io(std::io::Error::other(format!(
            "the pipe gave more than {cap} bytes (half the free memory) without ending"
        ))));
    }
    Ok(bytes)
}

/// The first `n` bytes of a file or pipe (fewer if it ends sooner).
pub fn read_prefix(path: &Path, n: u64) -> std::io::Result<Vec<u8>> {
    use std::io::Read as _;
    let mut bytes = Vec::new();
    std::fs::File::open(path)?.take(n).read_to_end(&mut bytes)?;
    Ok(bytes)
}

/// [`read_file`] as UTF-8 text.
pub fn read_text(path: &Path) -> Result<String> {
    String::from_utf8(read_file(path)?).map_err(|e| Error::BadFile {
        path: path.to_path_buf(),
        reason: format!("is not UTF-8 text: {e}"),
    })
}

impl ModelFile {
    pub fn open(path: impl AsRef<Path>) -> Result<Self> {
        let path = path.as_ref().to_path_buf();
        let bytes = read_file(&path)?;
        Self::from_bytes(path, &bytes)
    }

    /// Parses a model file held in memory (`path` only names it in errors).
    pub fn from_bytes(path: PathBuf, bytes: &[u8]) -> Result<Self> {
        let (tensors, metadata) = read_safetensors(&path, bytes)?;
        let meta_json = metadata.get(METADATA_KEY).ok_or_else(|| {
            // Network weights have dotted module paths; a sample call's
            // inputs and outputs have plain names (obs, goal, x0, ...).
            let mut names: Vec<&str> = tensors.keys().map(String::as_str).collect();
            names.sort_unstable();
            let plain = !names.is_empty() && names.iter().all(|n| !n.contains('.'));
            let what = if plain {
                let shown: Vec<String> = names.iter().take(6).map(|n| format!("`{n}`")).collect();
                let more = match names.len().saturating_sub(6) {
                    0 => String::new(),
                    n => format!(" and {n} more"),
                };
                format!(
                    "it holds only {}{more} (a sample input or output file?)",
                    shown.join(", ")
                )
            } else {
                "is this a raw state_dict? convert its run folder with `scoreflow convert beso`, \
                 `dd` or `cleandiffuser`"
                    .to_string()
            };
            Error::BadMetadata {
                path: path.clone(),
                reason: format!(
                    "no `{METADATA_KEY}` entry in __metadata__, so it is no scoreflow model file \
                     ({what}); expected a model written by `scoreflow convert` or `scoreflow synth`"
                ),
            }
        })?;
        let meta: ModelMeta = serde_json::from_str(meta_json).map_err(|e| Error::BadMetadata {
            path: path.clone(),
            reason: e.to_string(),
        })?;
        if meta.format_version != FORMAT_VERSION {
            return Err(Error::BadMetadata {
                path,
                reason: format!(
                    "format_version {} is not supported (expected {FORMAT_VERSION})",
                    meta.format_version
                ),
            });
        }
        Ok(ModelFile {
            path,
            meta,
            tensors,
        })
    }

    /// Checks presence and shape of every expected tensor and flags any
    /// tensor nobody expects; all problems are reported together.
    ///
    /// An optional `normalizer.*` expectation counts as required when the
    /// metadata's normaliser kind reads that statistic, so a file missing
    /// several is told about all of them here rather than one at a time
    /// when the normaliser is built.
    pub fn check(&self, expected: &[Expected]) -> Result<()> {
        let mut problems = Vec::new();
        let mut known: BTreeMap<&str, ()> = BTreeMap::new();
        let scaler_needs = |name: &str| {
            name.strip_prefix("normalizer.")
                .is_some_and(|n| required_stats(&self.meta.normalizer.kind).contains(&n))
        };
        for e in expected {
            known.insert(&e.name, ());
            match self.tensors.get(&e.name) {
                None if scaler_needs(&e.name) => problems.push(format!(
                    "missing tensor `{}` (expected shape {:?}), required by normalizer kind {:?}",
                    e.name, e.shape, self.meta.normalizer.kind
                )),
                None if e.required => problems.push(format!(
                    "missing tensor `{}` (expected shape {:?})",
                    e.name, e.shape
                )),
                None => {}
                Some(t) if t.shape != e.shape => problems.push(format!(
                    "tensor `{}` has shape {:?}, expected {:?}",
                    e.name, t.shape, e.shape
                )),
                Some(_) => {}
            }
        }
        let mut unexpected: Vec<&String> = self
            .tensors
            .keys()
            .filter(|k| !known.contains_key(k.as_str()))
            .collect();
        unexpected.sort();
        for k in unexpected {
            problems.push(format!(
                "unexpected tensor `{k}` (shape {:?})",
                self.tensors[k].shape
            ));
        }
        for (name, t) in &self.tensors {
            // A file's tensors always agree; one built in memory may not.
            let count = t.shape.iter().try_fold(1usize, |a, &d| a.checked_mul(d));
            if count != Some(t.data.len()) {
                problems.push(format!(
                    "tensor `{name}` has shape {:?} but {} values",
                    t.shape,
                    t.data.len()
                ));
            }
            if let Some(i) = t.data.iter().position(|v| !v.is_finite()) {
                // Weights stored wider than f32 arrive here converted: a
                // finite float64 past f32::MAX is inf by now.
                let why = if t.data[i].is_nan() {
                    "NaN"
                } else {
                    "inf as float32 (inf in the file, or a float64 value past +-3.4e38)"
                };
                problems.push(format!(
                    "tensor `{name}` has a non-finite value at flat index {i}: {why}; \
                     expected finite float32 values"
                ));
            }
        }
        if problems.is_empty() {
            Ok(())
        } else {
            problems.sort();
            Err(Error::Tensors {
                path: self.path.clone(),
                problems,
            })
        }
    }

    /// A tensor the caller has already checked is present.
    pub fn get(&self, name: &str) -> Result<&Tensor> {
        self.tensors.get(name).ok_or_else(|| Error::Tensors {
            path: self.path.clone(),
            problems: vec![format!("missing tensor `{name}`")],
        })
    }
}

/// Reads every tensor of a safetensors buffer as f32 (f16, bf16 and f64 are
/// widened or rounded), with the raw `__metadata__` map.
/// A statistics file (a normaliser export): JSON text, or safetensors.
pub enum StatsFile {
    Json(Vec<u8>),
    Tensors(HashMap<String, Tensor>),
}

/// Reads `path` as a statistics file: `.json` is JSON; anything else is
/// read as safetensors first (its 8-byte header length can begin with the
/// byte `{`), and as JSON where that fails and the text starts with `{`.
pub fn read_stats_file(path: &Path) -> Result<StatsFile> {
    let bytes = read_file(path)?;
    if path
        .extension()
        .is_some_and(|e| e.eq_ignore_ascii_case("json"))
    {
        return Ok(StatsFile::Json(bytes));
    }
    match read_safetensors(path, &bytes) {
        Ok((t, _)) => Ok(StatsFile::Tensors(t)),
        Err(_) if bytes.trim_ascii_start().starts_with(b"{") => Ok(StatsFile::Json(bytes)),
        Err(e) => Err(e),
    }
}

pub fn read_safetensors(
    path: &Path,
    bytes: &[u8],
) -> Result<(HashMap<String, Tensor>, HashMap<String, String>)> {
    let bad = |reason: String| Error::BadFile {
        path: path.to_path_buf(),
        reason,
    };
    // torch.save writes a zip archive: say what to do with it.
    if bytes.starts_with(b"PK\x03\x04") {
        return Err(bad(
            "this is a zip archive, as torch.save writes (a PyTorch checkpoint?): \
             convert its run folder first with `scoreflow convert beso|dd|cleandiffuser`"
                .into(),
        ));
    }
    // The crate's offset errors name no tensor, or not the one at fault:
    // on a failure, say which tensor's bytes are wrong where we can.
    let (_, header) = safetensors::SafeTensors::read_metadata(bytes)
        .map_err(|e| bad(explain_layout(bytes).unwrap_or_else(|| e.to_string())))?;
    let st = safetensors::SafeTensors::deserialize(bytes).map_err(|e| bad(e.to_string()))?;
    let mut out = HashMap::new();
    for (name, view) in st.tensors() {
        let data = to_f32(view.dtype(), view.data()).ok_or_else(|| {
            bad(format!(
                "tensor `{name}` has dtype {:?}; expected a floating-point dtype (F32, F16, BF16 or F64)",
                view.dtype()
            ))
        })?;
        out.insert(
            name,
            Tensor {
                shape: view.shape().to_vec(),
                data,
            },
        );
    }
    let metadata = header.metadata().clone().unwrap_or_default();
    Ok((out, metadata))
}

/// The first tensor whose `data_offsets` do not fit its dtype and shape,
/// the tensors before it, or the file's length, in words; `None` when the
/// layout looks right (the crate's own error then stands).
fn explain_layout(bytes: &[u8]) -> Option<String> {
    let n = u64::from_le_bytes(bytes.get(..8)?.try_into().ok()?);
    if n > bytes.len() as u64 - 8 {
        return Some(format!(
            "its first 8 bytes give a header of {n} bytes, but only {} bytes follow them \
             (a truncated file, or not a safetensors file)",
            bytes.len() - 8
        ));
    }
    let end = 8 + n as usize;
    let header: serde_json::Map<String, serde_json::Value> =
        serde_json::from_slice(bytes.get(8..end)?).ok()?;
    let data_len = (bytes.len() - end) as u64;
    let mut spans = Vec::new();
    for (name, info) in header.iter().filter(|(k, _)| *k != "__metadata__") {
        let dtype = info.get("dtype")?.as_str()?;
        let size: u64 = match dtype {
            "F64" | "I64" | "U64" => 8,
            "F32" | "I32" | "U32" => 4,
            "F16" | "BF16" | "I16" | "U16" => 2,
            "I8" | "U8" | "BOOL" | "F8_E4M3" | "F8_E5M2" => 1,
            _ => return None,
        };
        let shape: Vec<u64> = (info.get("shape")?.as_array()?.iter())
            .map(|d| d.as_u64())
            .collect::<Option<_>>()?;
        let offsets = info.get("data_offsets")?.as_array()?;
        if offsets.len() != 2 {
            return None;
        }
        let (b, e) = (offsets[0].as_u64()?, offsets[1].as_u64()?);
        let want = shape.iter().try_fold(size, |a, &d| a.checked_mul(d));
        if e < b || want != Some(e - b) {
            return Some(format!(
                "tensor `{name}` ({dtype} {shape:?}) needs {} bytes, but its data_offsets \
                 [{b}, {e}] span {}",
                want.map_or("more than 2^64".into(), |w| w.to_string()),
                e as i128 - b as i128
            ));
        }
        spans.push((b, e, name));
    }
    spans.sort();
    // (end of the tensors so far, the last of them)
    let mut at: (u64, Option<&String>) = (0, None);
    for &(b, e, name) in &spans {
        if b != at.0 {
            return Some(match at.1 {
                None => format!(
                    "tensor `{name}` starts at data byte {b}: expected the first to start at 0"
                ),
                Some(prev) => {
                    format!(
                    "tensor `{name}` starts at data byte {b} and {} `{prev}`, which ends at {}: \
                     expected it to start there",
                    if b < at.0 { "overlaps" } else { "leaves a gap after" },
                    at.0
                )
                }
            });
        }
        at = (e, Some(name));
    }
    let last =
        at.1.map_or_else(|| "no tensor".to_string(), |n| format!("`{n}`"));
    if at.0 > data_len {
        return Some(format!(
            "the file is truncated: tensor {last} ends at data byte {}, but the data section \
             holds {data_len} bytes ({} of {} bytes in all)",
            at.0,
            bytes.len(),
            end as u64 + at.0
        ));
    }
    if at.0 < data_len {
        return Some(format!(
            "{} bytes follow the tensors' data ({last} ends at data byte {} of {data_len})",
            data_len - at.0,
            at.0
        ));
    }
    None
}

fn to_f32(dtype: safetensors::Dtype, raw: &[u8]) -> Option<Vec<f32>> {
    use safetensors::Dtype;
    Some(match dtype {
        Dtype::F32 => raw
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect(),
        Dtype::F64 => raw
            .chunks_exact(8)
            .map(|c| f64::from_le_bytes(c.try_into().unwrap()) as f32)
            .collect(),
        Dtype::F16 => raw
            .chunks_exact(2)
            .map(|c| f16_to_f32(u16::from_le_bytes([c[0], c[1]])))
            .collect(),
        Dtype::BF16 => raw
            .chunks_exact(2)
            .map(|c| f32::from_bits((u16::from_le_bytes([c[0], c[1]]) as u32) << 16))
            .collect(),
        _ => return None,
    })
}

fn f16_to_f32(h: u16) -> f32 {
    let sign = ((h >> 15) as u32) << 31;
    let exp = ((h >> 10) & 0x1f) as u32;
    let frac = (h & 0x3ff) as u32;
    let bits = match (exp, frac) {
        (0, 0) => sign,
        (0, f) => {
            // Subnormal: value = f * 2^-24.
            let v = f as f32 * 2f32.powi(-24);
            return if sign != 0 { -v } else { v };
        }
        (0x1f, f) => sign | 0x7f80_0000 | (f << 13),
        (e, f) => sign | ((e + 112) << 23) | (f << 13),
    };
    f32::from_bits(bits)
}

/// Writes f32 tensors plus metadata as a model file (converters, tests).
pub fn write_model(
    path: &Path,
    meta: &ModelMeta,
    tensors: &BTreeMap<String, Tensor>,
) -> Result<()> {
    let bytes = model_bytes(meta, tensors)?;
    std::fs::write(path, bytes).map_err(|source| Error::Write {
        path: path.to_path_buf(),
        source,
    })
}

/// The bytes of a model file.
pub fn model_bytes(meta: &ModelMeta, tensors: &BTreeMap<String, Tensor>) -> Result<Vec<u8>> {
    let json = serde_json::to_string(meta).expect("metadata serialises");
    let mut md = HashMap::new();
    md.insert(METADATA_KEY.to_string(), json);
    safetensors_bytes(tensors, Some(md))
}

/// Plain safetensors bytes for f32 tensors (also used for sample inputs/outputs).
pub fn safetensors_bytes(
    tensors: &BTreeMap<String, Tensor>,
    metadata: Option<HashMap<String, String>>,
) -> Result<Vec<u8>> {
    let raw: Vec<(String, Vec<u8>, Vec<usize>)> = tensors
        .iter()
        .map(|(k, t)| {
            (
                k.clone(),
                bytemuck::cast_slice(&t.data).to_vec(),
                t.shape.clone(),
            )
        })
        .collect();
    let views = raw
        .iter()
        .map(|(k, b, s)| {
            safetensors::tensor::TensorView::new(safetensors::Dtype::F32, s.clone(), b)
                .map(|v| (k.clone(), v))
                .map_err(|_| Error::BadFile {
                    path: PathBuf::from("<memory>"),
                    reason: format!(
                        "tensor `{k}` has shape {s:?} but {} values: expected the product \
                         of its shape",
                        b.len() / 4
                    ),
                })
        })
        .collect::<Result<Vec<_>>>()?;
    safetensors::serialize(views, metadata).map_err(|e| Error::BadFile {
        path: PathBuf::from("<memory>"),
        reason: e.to_string(),
    })
}
