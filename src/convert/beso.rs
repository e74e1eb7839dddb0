//! BESO (`intuitive-robots/beso`) checkpoints to `beso_gpt` model files.
//!
//! Input: a training run folder with `model_state_dict.pth` (or
//! `state_dict.safetensors`) and `.hydra/config.yaml` (or `config.yaml`).
//! The state_dict is `GCDenoiser.state_dict()`, keys `inner_model.*`.
//!
//! Optional normaliser statistics (upstream exports them from Python; they
//! are not in the checkpoint) come as a safetensors file or a JSON object of
//! name → flat list of numbers, e.g.
//! `{"obs_mean": [..S], "obs_std": [..S], "action_min": [..A], "action_max": [..A]}`.
//! Names: `obs_mean`, `obs_std` (S values), `action_mean`, `action_std`,
//! `action_min`, `action_max` (A values), optionally prefixed `normalizer.`;
//! safetensors tensors may have any shape with that many elements. A file
//! gives what the config's scaler reads (without `scale_data`, the clip
//! bounds `action_min`/`action_max`); the statistics it does not read are
//! accepted and dropped, as upstream's Scaler always holds all six. Values
//! must be ones upstream's scaler could have computed from data (std >= 0
//! and not all 0, min <= max, and min < max for the minmax scaler); every
//! problem is reported at once.

use super::hydra::HydraConfig;
use super::pickle::read_state_dict;
use crate::error::{Error, Result};
use crate::model::beso_gpt::{BesoGptConfig, MAX_TOKENS};
use crate::weights::{
    required_stats, DiffusionDefaults, Expected, ModelFile, ModelMeta, NormalizerMeta, Tensor,
    FORMAT_VERSION,
};
use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::path::{Path, PathBuf};

/// `BesoAgent.sample_loop`'s sampler keys.
pub const UPSTREAM_SAMPLERS: &[&str] = &[
    "ddim",
    "euler",
    "heun",
    "dpm",
    "ancestral",
    "euler_ancestral",
    "dpmpp_2s",
    "dpmpp_2s_ancestral",
    "dpmpp_2m",
    "dpmpp_2m_sde",
    "lms",
    "dpm_fast",
    "dpm_adaptive",
];

/// Goal features upstream zeroes after scaling when goals have 10 dims
/// (`BaseAgent.process_batch`, block push).
pub const BLOCK_PUSH_GOAL_ZERO_DIMS: &[usize] = &[2, 5, 6, 7, 8, 9];

/// Names accepted in a normaliser statistics file.
pub const NORMALIZER_STATS: &[&str] = &[
    "obs_mean",
    "obs_std",
    "action_mean",
    "action_std",
    "action_min",
    "action_max",
];

const INNER: &str = "agents.model.inner_model";

/// Converts a BESO run folder (or a checkpoint file inside one) into model
/// metadata and tensors ready for [`crate::weights::write_model`].
pub fn convert_beso(
    checkpoint_dir: &Path,
    normalizer: Option<&Path>,
) -> Result<(ModelMeta, BTreeMap<String, Tensor>)> {
    let (dir, ckpt) = find_checkpoint(checkpoint_dir)?;
    let config_path = find_config(&dir)?;
    let cfg = HydraConfig::load(&config_path)?;

    let gpt = model_config(&cfg)?;
    let diffusion = diffusion_defaults(&cfg)?;
    let (kind, kind_from) = normalizer_kind(&cfg)?;
    if normalizer.is_none() && kind != "identity" {
        // The model file would be refused at load: its scaler needs statistics.
        let needs = required_stats(&kind).join(", ");
        return Err(cfg.error(format!(
            "the config scales data with the `{kind}` scaler ({kind_from}), so the model needs \
             that scaler's statistics ({needs}), which are not in the checkpoint: give them \
             with `--normalizer stats.json` (or a .safetensors file; README \"Using a BESO \
             checkpoint\")"
        )));
    }

    let mut tensors = read_state_dict(&ckpt)?;
    let fail = |reason: String| Error::Checkpoint {
        path: ckpt.clone(),
        reason,
    };
    if let Some(reason) = prefix_problem(&tensors) {
        return Err(fail(reason));
    }
    let problems = cross_check(&gpt, &tensors);
    if !problems.is_empty() {
        return Err(fail(format!(
            "the state_dict disagrees with {}:\n  {}",
            config_path.display(),
            problems.join("\n  ")
        )));
    }
    tensors = check_tensors(&ckpt, &gpt, tensors, &[])?;
    drop_masks(&ckpt, &gpt, &mut tensors)?;

    let mut goal_zero_dims = Vec::new();
    if gpt.obs_dim == 10 {
        goal_zero_dims = BLOCK_PUSH_GOAL_ZERO_DIMS.to_vec();
    }
    if let Some(npath) = normalizer {
        let mut stats = read_normalizer(npath, &gpt, &kind, &kind_from)?;
        stats.retain(|name, _| scaler_reads(&kind).contains(&name.as_str()));
        let extra = normalizer_tensors(npath, &kind, &stats)?;
        tensors.extend(extra);
        tensors = check_tensors(
            &ckpt,
            &gpt,
            tensors,
            &normalizer_expected(gpt.obs_dim, gpt.action_dim),
        )?;
    }

    let name_of = |p: &Path| -> String { p.strip_prefix(&dir).unwrap_or(p).display().to_string() };
    let meta = ModelMeta {
        format_version: FORMAT_VERSION,
        architecture: "beso_gpt".into(),
        config: serde_json::to_value(&gpt)
            .map_err(|e| fail(format!("cannot serialise the config: {e}")))?,
        diffusion,
        normalizer: NormalizerMeta {
            kind,
            goal_zero_dims,
        },
        source: Some(format!(
            "BESO run `{}`: {} with {}, converted by scoreflow",
            dir.file_name()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_default(),
            name_of(&ckpt),
            name_of(&config_path),
        )),
    };
    Ok((meta, tensors))
}

/// Optional expectations for the normaliser tensors of a model file.
pub fn normalizer_expected(obs_dim: usize, action_dim: usize) -> Vec<Expected> {
    let mut e: Vec<Expected> = ["obs_mean", "obs_std"]
        .iter()
        .map(|n| Expected::optional(format!("normalizer.{n}"), &[obs_dim]))
        .collect();
    for n in [
        "action_mean",
        "action_std",
        "action_min",
        "action_max",
        "clip_low",
        "clip_high",
    ] {
        e.push(Expected::optional(format!("normalizer.{n}"), &[action_dim]));
    }
    e
}

fn checkpoint_error(path: &Path, reason: impl Into<String>) -> Error {
    Error::Checkpoint {
        path: path.to_path_buf(),
        reason: reason.into(),
    }
}

/// The run folder and the state_dict file in it.
fn find_checkpoint(given: &Path) -> Result<(PathBuf, PathBuf)> {
    if given.is_file() {
        let dir = given
            .parent()
            .map(Path::to_path_buf)
            .unwrap_or_else(|| PathBuf::from("."));
        return Ok((dir, given.to_path_buf()));
    }
    if !given.is_dir() {
        return Err(checkpoint_error(given, "no such file or folder"));
    }
    let candidates = ["model_state_dict.pth", "state_dict.safetensors"];
    for c in candidates {
        let p = given.join(c);
        if p.is_file() {
            return Ok((given.to_path_buf(), p));
        }
    }
    Err(checkpoint_error(
        given,
        format!(
            "no checkpoint in this folder (looked for {})",
            candidates.join(", ")
        ),
    ))
}

fn find_config(dir: &Path) -> Result<PathBuf> {
    let candidates = [
        dir.join(".hydra").join("config.yaml"),
        dir.join("config.yaml"),
    ];
    for c in &candidates {
        if c.is_file() {
            return Ok(c.clone());
        }
    }
    Err(checkpoint_error(
        dir,
        "no Hydra config (looked for .hydra/config.yaml and config.yaml)",
    ))
}

/// A config value for an error message: a string in full (class paths
/// are long), anything else by its kind.
fn shown(v: &serde_yaml::Value) -> String {
    v.as_str()
        .map_or_else(|| super::hydra::kind(v), |s| format!("{s:?}"))
}

/// The classes (Hydra `_target_`s) and time embedding the converter
/// implements: another one would need other tensors or another forward,
/// so it is refused by name. An absent key is upstream's default.
fn check_classes(cfg: &HydraConfig) -> Result<()> {
    for (key, want) in [
        ("agents.model._target_", "GCDenoiser"),
        (&format!("{INNER}._target_") as &str, "DiffusionGPT"),
        ("agents.input_encoder._target_", "NoEncoder"),
    ] {
        if let Some(v) = cfg.get(key) {
            let class = v.as_str().map(|t| t.rsplit('.').next().unwrap_or(t));
            if class != Some(want) {
                return Err(cfg.error(format!(
                    "config `{key}` is {}: only upstream BESO's {want} is supported",
                    shown(v)
                )));
            }
        }
    }
    let key = format!("{INNER}.time_embedding_fn.embedding_type");
    if let Some(v) = cfg.get(&key) {
        if v.as_str() != Some("Linear") {
            return Err(cfg.error(format!(
                "config `{key}` is {}: only the Linear sigma embedding (every released \
                 BESO config's) is supported",
                shown(v)
            )));
        }
    }
    Ok(())
}

fn model_config(cfg: &HydraConfig) -> Result<BesoGptConfig> {
    check_classes(cfg)?;
    let k = |name: &str| format!("{INNER}.{name}");
    let goal_conditioned = cfg.bool(&k("goal_conditioned"))?;
    // DiffusionGPT drops the goal tokens entirely without goal conditioning.
    let goal_seq_len = if goal_conditioned {
        cfg.usize(&k("goal_seq_len"))?
    } else {
        0
    };
    let gpt = BesoGptConfig {
        obs_dim: cfg.usize(&k("state_dim"))?,
        action_dim: cfg.usize(&k("action_dim"))?,
        embed_dim: cfg.usize(&k("embed_dim"))?,
        n_layers: cfg.usize(&k("n_layers"))?,
        n_heads: cfg.usize(&k("n_heads"))?,
        obs_seq_len: cfg.usize(&k("obs_seq_len"))?,
        goal_seq_len,
        // DiffusionGPT's default when the key is absent.
        linear_output: cfg.opt_bool(&k("linear_output"))?.unwrap_or(false),
    };
    for (name, v) in [
        ("state_dim", gpt.obs_dim),
        ("action_dim", gpt.action_dim),
        ("embed_dim", gpt.embed_dim),
        ("n_layers", gpt.n_layers),
        ("n_heads", gpt.n_heads),
        ("obs_seq_len", gpt.obs_seq_len),
    ] {
        if v == 0 {
            return Err(cfg.error(format!("config `{}` is 0", k(name))));
        }
    }
    if gpt.block_size() > MAX_TOKENS {
        return Err(cfg.error(format!(
            "sequences of {} tokens (1 + G + 2T: 1 + `{}` {} + 2 x `{}` {}) exceed the \
             attention kernel's {MAX_TOKENS}; expected at most {MAX_TOKENS} tokens",
            gpt.block_size(),
            k("goal_seq_len"),
            gpt.goal_seq_len,
            k("obs_seq_len"),
            gpt.obs_seq_len,
        )));
    }
    if !gpt.embed_dim.is_multiple_of(gpt.n_heads) {
        return Err(cfg.error(format!(
            "config `{}` ({}) is not divisible by `{}` ({})",
            k("embed_dim"),
            gpt.embed_dim,
            k("n_heads"),
            gpt.n_heads
        )));
    }
    Ok(gpt)
}

fn diffusion_defaults(cfg: &HydraConfig) -> Result<DiffusionDefaults> {
    // GCDenoiser (the preconditioner) has its own sigma_data; the agent's
    // copy only shapes the training noise. They must agree if both exist.
    let model_sd = cfg.opt_f64("agents.model.sigma_data")?;
    let agent_sd = cfg.opt_f64("agents.sigma_data")?;
    let sigma_data = match (model_sd, agent_sd) {
        (Some(m), Some(a)) if m != a => {
            return Err(cfg.error(format!(
                "config `agents.model.sigma_data` ({m}) and `agents.sigma_data` ({a}) differ"
            )))
        }
        (Some(v), _) | (None, Some(v)) => v,
        (None, None) => {
            return Err(
                cfg.error("missing config key `agents.model.sigma_data` (or `agents.sigma_data`)")
            )
        }
    };
    let sigma_min = cfg.f64("agents.sigma_min")?;
    let sigma_max = cfg.f64("agents.sigma_max")?;
    let rho = cfg.f64("agents.rho")?;
    let steps = cfg.usize("agents.num_sampling_steps")?;
    let sampler = cfg.str("agents.sampler_type")?.to_string();
    if !UPSTREAM_SAMPLERS.contains(&sampler.as_str()) {
        return Err(cfg.error(format!(
            "config `agents.sampler_type` is {sampler:?}; upstream BESO knows {}",
            UPSTREAM_SAMPLERS.join(", ")
        )));
    }
    // Upstream keys to scoreflow's sampler names: `dpmpp_2m_sde` runs
    // sample_dpmpp_sde upstream (beso.md §4), the others are aliases.
    let sampler = match sampler.as_str() {
        "dpm" => "dpm_2".to_string(),
        "ancestral" => "dpm_2_ancestral".to_string(),
        "dpmpp_2m_sde" => "dpmpp_sde".to_string(),
        "dpm_fast" | "dpm_adaptive" => {
            return Err(cfg.error(format!(
                "config `agents.sampler_type` is {sampler:?}, which scoreflow does not implement; \
                 edit the config to another sampler (e.g. ddim)"
            )))
        }
        _ => sampler,
    };
    if !(sigma_data.is_finite() && sigma_data > 0.0) {
        return Err(cfg.error(format!(
            "config sigma_data is {sigma_data}; expected a positive number"
        )));
    }
    if !(sigma_min.is_finite() && sigma_max.is_finite() && 0.0 < sigma_min && sigma_min < sigma_max)
    {
        return Err(cfg.error(format!(
            "config `agents.sigma_min` ({sigma_min}) and `agents.sigma_max` ({sigma_max}) must satisfy 0 < min < max"
        )));
    }
    if !(rho.is_finite() && rho > 0.0) {
        return Err(cfg.error(format!(
            "config `agents.rho` is {rho}; expected a positive number"
        )));
    }
    if steps == 0 {
        return Err(cfg.error("config `agents.num_sampling_steps` is 0"));
    }
    // training.py wraps the model for classifier-free guidance only when it
    // was trained with goal dropout.
    let cond_mask_prob = cfg.f64("cond_mask_prob")?;
    let guidance = if cond_mask_prob > 0.0 {
        let l = cfg.f64("cond_lambda")?;
        if !l.is_finite() {
            return Err(cfg.error(format!("config `cond_lambda` is {l}")));
        }
        l
    } else {
        1.0
    };
    Ok(DiffusionDefaults {
        sigma_data: sigma_data as f32,
        sigma_min: sigma_min as f32,
        sigma_max: sigma_max as f32,
        rho: rho as f32,
        sampler,
        // BesoAgent hard-codes `self.noise_scheduler = 'exponential'`.
        schedule: "exponential".into(),
        steps,
        guidance: guidance as f32,
    })
}

/// The upstream scaler as a normaliser kind, with the config keys it came from.
fn normalizer_kind(cfg: &HydraConfig) -> Result<(String, String)> {
    let Some(scale_key) = cfg.first_present(&["workspaces.scale_data", "scale_data"]) else {
        return Err(cfg.error("missing config key `workspaces.scale_data` (or `scale_data`)"));
    };
    if !cfg.bool(scale_key)? {
        return Ok(("identity".into(), format!("{scale_key}: false")));
    }
    // The workspace constructor's use_minmax_scaler defaults to False.
    let mm_key = cfg.first_present(&[
        "workspaces.use_minmax_scaler",
        "agents.use_minmax_scaler",
        "use_minmax_scaler",
    ]);
    let minmax = match mm_key {
        Some(k) => cfg.bool(k)?,
        None => false,
    };
    let from = match mm_key {
        Some(k) => format!("{scale_key}: true, {k}: {minmax}"),
        None => format!("{scale_key}: true, no use_minmax_scaler"),
    };
    Ok((if minmax { "minmax" } else { "standard" }.into(), from))
}

/// A state_dict none of whose names starts with `inner_model.` was saved
/// from another module (the DiffusionGPT itself, or a wrapper): say so, with
/// a few names and the prefix to rename, rather than "no blocks".
fn prefix_problem(t: &BTreeMap<String, Tensor>) -> Option<String> {
    const PREFIX: &str = "inner_model.";
    if t.keys().any(|k| k.starts_with(PREFIX)) {
        return None;
    }
    if t.is_empty() {
        return Some("the state_dict holds no tensors".into());
    }
    let mut names: Vec<String> = t.keys().take(4).map(|k| format!("`{k}`")).collect();
    if t.len() > names.len() {
        names.push("...".into());
    }
    let mut reason = format!(
        "no tensor name starts with `{PREFIX}`, as in upstream's GCDenoiser.state_dict() \
         (e.g. `{PREFIX}tok_emb.weight`); its {} tensors are named {}",
        t.len(),
        names.join(", ")
    );
    // Every DiffusionGPT has a token embedding: what precedes it is the prefix used.
    const PROBE: &str = "tok_emb.weight";
    if let Some(k) = t.keys().find(|k| k.ends_with(PROBE)) {
        let found = &k[..k.len() - PROBE.len()];
        if found.is_empty() {
            reason.push_str(&format!(
                "; the names carry no prefix (saved from `inner_model.state_dict()`?): \
                 prefix each with `{PREFIX}`, or save the GCDenoiser's state_dict"
            ));
        } else {
            reason.push_str(&format!(
                "; they start with `{found}` instead: rename that prefix to `{PREFIX}` \
                 (`{found}{PROBE}` -> `{PREFIX}{PROBE}`)"
            ));
        }
    }
    Some(reason)
}

/// Checks the dimensions the config names against the tensors, so that a
/// mismatch reports the config key rather than a cascade of shape errors.
fn cross_check(gpt: &BesoGptConfig, t: &BTreeMap<String, Tensor>) -> Vec<String> {
    let mut p = Vec::new();
    let k = |name: &str| format!("`{INNER}.{name}`");
    let mut dim = |tensor: &str, axis: usize, what: &str, want: usize, key: String| {
        let name = format!("inner_model.{tensor}");
        if let Some(x) = t.get(&name) {
            match x.shape.get(axis) {
                Some(&got) if got != want => p.push(format!(
                    "tensor `{name}` has shape {:?}: its {what} is {got}, but config {key} is {want}",
                    x.shape
                )),
                None => p.push(format!("tensor `{name}` has shape {:?}, expected at least {} dims", x.shape, axis + 1)),
                _ => {}
            }
        }
    };
    dim(
        "tok_emb.weight",
        0,
        "embed dim (dim 0)",
        gpt.embed_dim,
        k("embed_dim"),
    );
    dim(
        "tok_emb.weight",
        1,
        "state dim (dim 1)",
        gpt.obs_dim,
        k("state_dim"),
    );
    dim(
        "action_emb.weight",
        1,
        "action dim (dim 1)",
        gpt.action_dim,
        k("action_dim"),
    );
    dim(
        "pos_emb",
        1,
        "position count (dim 1)",
        gpt.goal_seq_len + gpt.obs_seq_len + 1,
        format!("{} + {} + 1", k("goal_seq_len"), k("obs_seq_len")),
    );
    dim(
        "blocks.0.attn.mask",
        2,
        "block size (dim 2)",
        gpt.block_size(),
        format!("{} + 2 * {} + 1", k("goal_seq_len"), k("obs_seq_len")),
    );
    let blocks: BTreeSet<usize> = t
        .keys()
        .filter_map(|n| {
            n.strip_prefix("inner_model.blocks.")?
                .split('.')
                .next()?
                .parse()
                .ok()
        })
        .collect();
    let count = blocks.iter().next_back().map_or(0, |m| m + 1);
    if blocks.is_empty() {
        p.push(format!(
            "the state_dict has no `inner_model.blocks.N.*` tensors, but config {} is {}",
            k("n_layers"),
            gpt.n_layers
        ));
    } else if count != gpt.n_layers || blocks.len() != count {
        p.push(format!(
            "the state_dict has blocks {:?} (`inner_model.blocks.N.*`), but config {} is {}",
            blocks,
            k("n_layers"),
            gpt.n_layers
        ));
    }
    let linear = t.contains_key("inner_model.action_pred.weight");
    let mlp = t.contains_key("inner_model.action_pred.0.weight");
    if gpt.linear_output && mlp && !linear {
        p.push(format!(
            "the state_dict has the two-layer head `inner_model.action_pred.0.*`, but config {} is true",
            k("linear_output")
        ));
    }
    if !gpt.linear_output && linear && !mlp {
        p.push(format!(
            "the state_dict has the linear head `inner_model.action_pred.weight`, but config {} is false (or absent)",
            k("linear_output")
        ));
    }
    p
}

/// Presence, shapes, no strays, all finite: the model file's own check.
fn check_tensors(
    ckpt: &Path,
    gpt: &BesoGptConfig,
    tensors: BTreeMap<String, Tensor>,
    extra: &[Expected],
) -> Result<BTreeMap<String, Tensor>> {
    let mut expected = gpt.expected_tensors();
    expected.extend(extra.iter().map(|e| Expected {
        name: e.name.clone(),
        shape: e.shape.clone(),
        required: e.required,
    }));
    let file = ModelFile {
        path: ckpt.to_path_buf(),
        // Only the tensors are checked; the metadata is a placeholder.
        meta: placeholder_meta(),
        tensors: tensors.into_iter().collect::<HashMap<_, _>>(),
    };
    match file.check(&expected) {
        Ok(()) => Ok(file.tensors.into_iter().collect()),
        Err(Error::Tensors { problems, .. }) => Err(checkpoint_error(
            ckpt,
            format!(
                "the state_dict does not match the config:\n  {}",
                problems.join("\n  ")
            ),
        )),
        Err(e) => Err(e),
    }
}

fn placeholder_meta() -> ModelMeta {
    ModelMeta {
        format_version: FORMAT_VERSION,
        architecture: "beso_gpt".into(),
        config: serde_json::Value::Null,
        diffusion: DiffusionDefaults {
            sigma_data: 0.0,
            sigma_min: 0.0,
            sigma_max: 0.0,
            rho: 0.0,
            sampler: String::new(),
            schedule: String::new(),
            steps: 0,
            guidance: 0.0,
        },
        normalizer: NormalizerMeta::default(),
        source: None,
    }
}

/// The causal masks are constants the engine rebuilds; drop them once they
/// are known to be what upstream registers (`tril(ones)`).
fn drop_masks(
    ckpt: &Path,
    gpt: &BesoGptConfig,
    tensors: &mut BTreeMap<String, Tensor>,
) -> Result<()> {
    let bs = gpt.block_size();
    for n in 0..gpt.n_layers {
        let name = format!("inner_model.blocks.{n}.attn.mask");
        let Some(m) = tensors.remove(&name) else {
            continue;
        };
        // Shape already checked: [1, 1, bs, bs].
        for (i, &v) in m.data.iter().enumerate() {
            let (r, c) = (i / bs, i % bs);
            let want = if c <= r { 1.0 } else { 0.0 };
            if v != want {
                return Err(checkpoint_error(
                    ckpt,
                    format!(
                        "tensor `{name}` is not the causal mask tril(ones({bs}, {bs})): entry [{r}, {c}] is {v}, expected {want}"
                    ),
                ));
            }
        }
    }
    Ok(())
}

/// Errors about the `--normalizer` file: they name it as the normaliser
/// file (an input the caller gave), not as a checkpoint.
fn normalizer_error(path: &Path, problems: &[String]) -> Error {
    let reason = match problems {
        [one] => format!("{}: {one}", path.display()),
        many => format!("{}:\n  {}", path.display(), many.join("\n  ")),
    };
    Error::BadInput {
        name: "normaliser file".into(),
        reason,
    }
}

/// How many values a statistic has, or `None` for a name that is not one.
fn stat_len(short: &str, gpt: &BesoGptConfig) -> Option<usize> {
    match short {
        "obs_mean" | "obs_std" => Some(gpt.obs_dim),
        "action_mean" | "action_std" | "action_min" | "action_max" => Some(gpt.action_dim),
        _ => None,
    }
}

fn unknown_stat(name: &str) -> String {
    format!(
        "unknown field `{name}`: expected {} (optionally prefixed `normalizer.`)",
        NORMALIZER_STATS.join(", ")
    )
}

/// A JSON normaliser file's statistics; every problem goes to `problems`.
fn json_stats(
    path: &Path,
    bytes: &[u8],
    gpt: &BesoGptConfig,
    problems: &mut Vec<String>,
) -> Result<Vec<(String, Vec<f32>)>> {
    let one = |reason: String| normalizer_error(path, &[reason]);
    let v: serde_json::Value =
        serde_json::from_slice(bytes).map_err(|e| one(format!("invalid JSON: {e}")))?;
    let obj = v
        .as_object()
        .ok_or_else(|| one("expected a JSON object of name -> list of numbers".into()))?;
    let mut out = Vec::new();
    for (name, val) in obj {
        if name == "kind" {
            // A scaler name may ride along for readers; the config decides the kind.
            if !val.is_string() {
                problems.push(format!(
                    "`kind` is {}: expected a string (the scaler's name; the config decides \
                     the kind)",
                    super::json_kind(val)
                ));
            }
            continue;
        }
        // The name first: an unknown field is named as such whatever it holds.
        if stat_len(name.strip_prefix("normalizer.").unwrap_or(name), gpt).is_none() {
            problems.push(unknown_stat(name));
            continue;
        }
        let Some(list) = val.as_array() else {
            problems.push(format!(
                "`{name}` is {}: expected a list of numbers",
                super::json_kind(val)
            ));
            continue;
        };
        let nums: Vec<Option<f64>> = list.iter().map(serde_json::Value::as_f64).collect();
        let not_numbers: Vec<usize> = (0..list.len()).filter(|&i| nums[i].is_none()).collect();
        // JSON has no NaN or inf: a finite number that rounds to inf in f32
        // is out of range, not "non-finite".
        let too_big: Vec<usize> = (0..list.len())
            .filter(|&i| nums[i].is_some_and(|f| (f as f32).is_infinite()))
            .collect();
        let n1 = at_indices(name, &not_numbers, |i| {
            format!("is {}: expected a number", super::json_kind(&list[i]))
        });
        let n2 = at_indices(name, &too_big, |i| {
            format!(
                "is {:e}, outside the f32 range (magnitude at most {:e})",
                nums[i].unwrap_or_default(),
                f32::MAX
            )
        });
        if n1.is_none() && n2.is_none() {
            out.push((
                name.clone(),
                nums.iter().map(|f| f.unwrap_or_default() as f32).collect(),
            ));
        }
        problems.extend(n1.into_iter().chain(n2));
    }
    Ok(out)
}

/// Reads normaliser statistics (JSON or safetensors), checked against the
/// dims and against what the config's scaler reads; every problem at once.
fn read_normalizer(
    path: &Path,
    gpt: &BesoGptConfig,
    kind: &str,
    kind_from: &str,
) -> Result<BTreeMap<String, Vec<f32>>> {
    let mut problems = Vec::new();
    let raw: Vec<(String, Vec<f32>)> = match crate::weights::read_stats_file(path)? {
        crate::weights::StatsFile::Json(bytes) => json_stats(path, &bytes, gpt, &mut problems)?,
        crate::weights::StatsFile::Tensors(t) => {
            let mut v: Vec<_> = t.into_iter().map(|(k, v)| (k, v.data)).collect();
            v.sort_by(|a, b| a.0.cmp(&b.0));
            v
        }
    };
    let mut stats = BTreeMap::new();
    for (name, data) in raw {
        let short = name
            .strip_prefix("normalizer.")
            .unwrap_or(&name)
            .to_string();
        let Some(want) = stat_len(&short, gpt) else {
            problems.push(unknown_stat(&name));
            continue;
        };
        if data.len() != want {
            problems.push(format!(
                "`{name}` has {} values; the model needs {want}",
                data.len()
            ));
            continue;
        }
        if let Some(i) = data.iter().position(|v| !v.is_finite()) {
            // Only safetensors can get here (f64 beyond f32 range included).
            problems.push(format!(
                "`{name}` has {} at index {i}: expected finite f32 values",
                data[i]
            ));
            continue;
        }
        if stats.insert(short.clone(), data).is_some() {
            problems.push(format!("`{short}` is given twice"));
        }
    }
    if problems.is_empty() {
        problems = check_stats(&stats, kind, kind_from);
    }
    if problems.is_empty() {
        Ok(stats)
    } else {
        Err(normalizer_error(path, &problems))
    }
}

/// The statistics a normaliser kind reads from a normaliser file. Without
/// scaling (`identity`) upstream's Scaler still clips actions to the data's
/// min/max, so those two are what such a file is for.
fn scaler_reads(kind: &str) -> &'static [&'static str] {
    match kind {
        "standard" => NORMALIZER_STATS,
        "minmax" => &["obs_mean", "obs_std", "action_min", "action_max"],
        _ => &["action_min", "action_max"],
    }
}

/// `what` at the first of `bad` indices, and how many more there are.
fn at_indices(name: &str, bad: &[usize], what: impl Fn(usize) -> String) -> Option<String> {
    let (&first, rest) = bad.split_first()?;
    let more = match rest.len() {
        0 => String::new(),
        n => format!(" (and at {n} more indices)"),
    };
    Some(format!("`{name}`[{first}] {}{more}", what(first)))
}

/// What upstream's scaler could not have produced, or needs and lacks.
fn check_stats(stats: &BTreeMap<String, Vec<f32>>, kind: &str, kind_from: &str) -> Vec<String> {
    let mut p = Vec::new();
    let reads = scaler_reads(kind);
    let list = |names: &[&str]| {
        names
            .iter()
            .map(|n| format!("`{n}`"))
            .collect::<Vec<_>>()
            .join(", ")
    };
    // Upstream's scaler objects hold every statistic whatever the config
    // (kitchen's runs have scale_data false): the ones this kind does not
    // read are accepted and left out of the model file.
    if kind == "identity" {
        // Without scaling, the file is read for the clip bounds only.
        let lacks: Vec<&str> = reads
            .iter()
            .copied()
            .filter(|n| !stats.contains_key(*n))
            .collect();
        if !lacks.is_empty() {
            p.push(format!(
                "the config does not scale data ({kind_from}), so a normaliser file is read \
                 only for action_min and action_max (upstream's clip bounds), and this file \
                 lacks {}: add them, or drop --normalizer",
                list(&lacks)
            ));
        }
    } else {
        let needs = required_stats(kind);
        let missing: Vec<&str> = needs
            .iter()
            .copied()
            .filter(|n| !stats.contains_key(*n))
            .collect();
        if !missing.is_empty() {
            p.push(format!(
                "the config's scaler is `{kind}` ({kind_from}), which needs {}; missing: {}",
                needs.join(", "),
                missing.join(", ")
            ));
        }
        if stats.contains_key("action_min") != stats.contains_key("action_max") {
            p.push("give both action_min and action_max, or neither".into());
        }
    }
    // Upstream's std is numpy's std of the data: never negative. One zero is a
    // constant feature (hence the scaler's + 1e-12); all zeros is no data.
    for name in ["obs_std", "action_std"] {
        let Some(std) = stats.get(name) else { continue };
        let negative: Vec<usize> = (0..std.len()).filter(|&i| std[i] < 0.0).collect();
        if let Some(m) = at_indices(name, &negative, |i| {
            format!("is {}: a standard deviation cannot be negative", std[i])
        }) {
            p.push(m);
        } else if std.iter().all(|&s| s == 0.0) {
            p.push(format!(
                "`{name}` is 0 in every dimension: every feature would be constant in the \
                 data, and upstream's scaler would divide by its 1e-12 guard (is this the \
                 right file?)"
            ));
        }
    }
    if let (Some(lo), Some(hi)) = (stats.get("action_min"), stats.get("action_max")) {
        // The data's min and max: min > max cannot happen (upstream's clamp
        // would pin every action to one value).
        let above: Vec<usize> = (0..lo.len()).filter(|&i| lo[i] > hi[i]).collect();
        p.extend(at_indices("action_min", &above, |i| {
            format!(
                "({}) is above `action_max`[{i}] ({}): expected min <= max",
                lo[i], hi[i]
            )
        }));
        if kind == "minmax" {
            // MinMaxScaler divides by (max - min) when scaling training
            // targets: that dimension's targets would have been NaN.
            let equal: Vec<usize> = (0..lo.len()).filter(|&i| lo[i] == hi[i]).collect();
            p.extend(at_indices("action_min", &equal, |i| {
                format!(
                    "equals `action_max`[{i}] ({}): the minmax scaler divides by max - min, \
                     so expected min < max",
                    lo[i]
                )
            }));
        }
    }
    p
}

/// `normalizer.*` tensors: the statistics plus the clamp bounds
/// `f32(bound * 1.1)` computed in f64 from upstream's `y_bounds`.
fn normalizer_tensors(
    path: &Path,
    kind: &str,
    stats: &BTreeMap<String, Vec<f32>>,
) -> Result<BTreeMap<String, Tensor>> {
    let (min, max) = (stats.get("action_min"), stats.get("action_max"));
    let f64s = |v: &Vec<f32>| v.iter().map(|&x| x as f64).collect::<Vec<f64>>();
    let bounds: Option<(Vec<f64>, Vec<f64>)> = match (kind, min, max) {
        ("minmax", _, _) => {
            let a = stats.get("action_min").map_or(0, Vec::len);
            Some((vec![-1.0; a], vec![1.0; a]))
        }
        ("standard", Some(lo), Some(hi)) => {
            let (mean, std) = (f64s(&stats["action_mean"]), f64s(&stats["action_std"]));
            let z = |v: &Vec<f32>| -> Vec<f64> {
                f64s(v)
                    .iter()
                    .zip(mean.iter().zip(&std))
                    .map(|(x, (m, s))| (x - m) / (s + 1e-12))
                    .collect()
            };
            Some((z(lo), z(hi)))
        }
        (_, Some(lo), Some(hi)) => Some((f64s(lo), f64s(hi))),
        _ => None,
    };
    let mut out = BTreeMap::new();
    for (name, data) in stats {
        out.insert(
            format!("normalizer.{name}"),
            Tensor {
                shape: vec![data.len()],
                data: data.clone(),
            },
        );
    }
    if let Some((lo, hi)) = bounds {
        for (name, b) in [("clip_low", lo), ("clip_high", hi)] {
            let data: Vec<f32> = b.iter().map(|x| (x * 1.1) as f32).collect();
            if let Some(i) = data.iter().position(|v| !v.is_finite()) {
                return Err(normalizer_error(
                    path,
                    &[format!(
                        "the clip bound {name}[{i}] (1.1 x {}, upstream's `clip_action`) \
                         overflows f32",
                        if kind == "standard" {
                            "the standardised action bound"
                        } else {
                            "the action bound"
                        }
                    )],
                ));
            }
            out.insert(
                format!("normalizer.{name}"),
                Tensor {
                    shape: vec![data.len()],
                    data,
                },
            );
        }
    }
    Ok(out)
}
