//! BESO checkpoint converter: fixtures, the published upstream configs,
//! synthetic torch zips, malformed input.

mod common;
use common::{assert_has, err_text};
use scoreflow::convert::pickle::read_torch_zip;
use scoreflow::convert::{convert_beso, convert_main, read_state_dict, HydraConfig};
use scoreflow::model::beso_gpt::BesoGptConfig;
use scoreflow::weights::{
    read_safetensors, safetensors_bytes, write_model, ModelFile, ModelMeta, Tensor,
};
use std::collections::BTreeMap;
use std::io::{Read, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};

fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/fixtures/beso")
}

fn upstream() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/upstream/beso-configs")
}

/// A fresh folder under the system temp dir, removed when dropped.
struct TempDir(PathBuf);

impl TempDir {
    fn new(tag: &str) -> Self {
        static N: AtomicUsize = AtomicUsize::new(0);
        let n = N.fetch_add(1, Ordering::SeqCst);
        let p = std::env::temp_dir().join(format!(
            "scoreflow-convert-{}-{n}-{tag}",
            std::process::id()
        ));
        let _ = std::fs::remove_dir_all(&p);
        std::fs::create_dir_all(p.join(".hydra")).unwrap();
        TempDir(p)
    }
    fn path(&self) -> &Path {
        &self.0
    }
    fn write(&self, rel: &str, bytes: &[u8]) -> PathBuf {
        let p = self.0.join(rel);
        std::fs::write(&p, bytes).unwrap();
        p
    }
    fn config(&self, text: &str) {
        self.write(".hydra/config.yaml", text.as_bytes());
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

fn fixture_config(model: &str) -> String {
    std::fs::read_to_string(fixtures().join(model).join(".hydra/config.yaml")).unwrap()
}

fn fixture_safetensors(model: &str) -> BTreeMap<String, Tensor> {
    let p = fixtures().join(model).join("state_dict.safetensors");
    let bytes = std::fs::read(&p).unwrap();
    read_safetensors(&p, &bytes)
        .unwrap()
        .0
        .into_iter()
        .collect()
}

fn assert_bit_equal(a: &BTreeMap<String, Tensor>, b: &BTreeMap<String, Tensor>) {
    assert_eq!(a.keys().collect::<Vec<_>>(), b.keys().collect::<Vec<_>>());
    for (k, t) in a {
        let u = &b[k];
        assert_eq!(t.shape, u.shape, "{k}");
        let (x, y): (Vec<u32>, Vec<u32>) = (
            t.data.iter().map(|v| v.to_bits()).collect(),
            u.data.iter().map(|v| v.to_bits()).collect(),
        );
        assert!(x == y, "tensor {k} differs");
    }
}

fn gpt_config(meta: &ModelMeta) -> BesoGptConfig {
    serde_json::from_value(meta.config.clone()).unwrap()
}

// ---------------------------------------------------------------- fixtures

fn check_fixture(model: &str, dims: [usize; 7], sigma_min: f32) {
    let dir = fixtures().join(model);
    let (meta, tensors) = convert_beso(&dir, None).unwrap();

    // Every tensor bit-exact against the safetensors copy, masks dropped.
    let mut want = fixture_safetensors(model);
    want.retain(|k, _| !k.ends_with("attn.mask"));
    assert_bit_equal(&tensors, &want);

    let cfg = gpt_config(&meta);
    let [s, a, d, l, h, t, g] = dims;
    assert_eq!(
        cfg,
        BesoGptConfig {
            obs_dim: s,
            action_dim: a,
            embed_dim: d,
            n_layers: l,
            n_heads: h,
            obs_seq_len: t,
            goal_seq_len: g,
            linear_output: true,
        }
    );
    assert_eq!(meta.architecture, "beso_gpt");
    let df = &meta.diffusion;
    assert_eq!(df.sigma_min, sigma_min);
    assert_eq!(df.sigma_max, 1.0);
    assert_eq!(df.sigma_data, 0.5);
    assert_eq!(df.rho, 5.0);
    assert_eq!(df.sampler, "ddim");
    assert_eq!(df.schedule, "exponential");
    assert_eq!(df.steps, 3);
    // cond_mask_prob 0.1 but cond_lambda 1.
    assert_eq!(df.guidance, 1.0);
    assert_eq!(meta.normalizer.kind, "identity");
    assert!(meta.normalizer.goal_zero_dims.is_empty());

    // The raw reader keeps the masks: the whole state_dict matches.
    let raw = read_state_dict(&dir.join("model_state_dict.pth")).unwrap();
    assert_bit_equal(&raw, &fixture_safetensors(model));
}

#[test]
fn fixture_tiny_pth() {
    check_fixture("tiny", [6, 3, 64, 2, 4, 3, 1], 0.005);
}

#[test]
fn fixture_odd_pth() {
    check_fixture("odd", [7, 5, 90, 3, 6, 3, 2], 0.01);
}

#[test]
fn fixture_from_safetensors_and_plain_config() {
    let tmp = TempDir::new("st");
    std::fs::copy(
        fixtures().join("odd/state_dict.safetensors"),
        tmp.path().join("state_dict.safetensors"),
    )
    .unwrap();
    // config.yaml directly in the folder.
    tmp.write("config.yaml", fixture_config("odd").as_bytes());
    let (meta, tensors) = convert_beso(tmp.path(), None).unwrap();
    let (meta2, tensors2) = convert_beso(&fixtures().join("odd"), None).unwrap();
    assert_bit_equal(&tensors, &tensors2);
    assert_eq!(meta.config, meta2.config);
    assert_eq!(meta.diffusion, meta2.diffusion);
}

#[test]
fn convert_main_writes_a_model_file() {
    let tmp = TempDir::new("main");
    let out = tmp.path().join("tiny.safetensors");
    convert_main("beso", &fixtures().join("tiny"), &out, None).unwrap();
    let file = ModelFile::open(&out).unwrap();
    let cfg = gpt_config(&file.meta);
    file.check(&cfg.expected_tensors()).unwrap();
    let (meta, tensors) = convert_beso(&fixtures().join("tiny"), None).unwrap();
    assert_eq!(file.meta, meta);
    assert_bit_equal(&file.tensors.into_iter().collect(), &tensors);

    let e = err_text(convert_main(
        "diffuser",
        &fixtures().join("tiny"),
        &out,
        None,
    ));
    assert_has(&e, &["diffuser", "supported kinds: beso"]);
}

// ---------------------------------------------------------------- upstream configs

/// Deterministic pseudo-random numbers in [-0.5, 0.5).
struct Lcg(u64);

impl Lcg {
    fn next(&mut self) -> f32 {
        self.0 = self
            .0
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        ((self.0 >> 40) as f32 / (1u64 << 24) as f32) - 0.5
    }
}

fn random_state_dict(cfg: &BesoGptConfig, seed: u64) -> BTreeMap<String, Tensor> {
    let mut rng = Lcg(seed);
    let bs = cfg.block_size();
    cfg.expected_tensors()
        .into_iter()
        .map(|e| {
            let n: usize = e.shape.iter().product();
            let data = if e.name.ends_with("attn.mask") {
                (0..n)
                    .map(|i| if i % bs <= i / bs { 1.0 } else { 0.0 })
                    .collect()
            } else {
                (0..n).map(|_| rng.next()).collect()
            };
            (
                e.name,
                Tensor {
                    shape: e.shape,
                    data,
                },
            )
        })
        .collect()
}

fn write_state_dict(dir: &TempDir, tensors: &BTreeMap<String, Tensor>) {
    dir.write(
        "state_dict.safetensors",
        &safetensors_bytes(tensors, None).unwrap(),
    );
}

const KITCHEN: BesoGptConfig = BesoGptConfig {
    obs_dim: 30,
    action_dim: 9,
    embed_dim: 360,
    n_layers: 6,
    n_heads: 6,
    obs_seq_len: 4,
    goal_seq_len: 2,
    linear_output: true,
};

const BLOCK_PUSH: BesoGptConfig = BesoGptConfig {
    obs_dim: 10,
    action_dim: 2,
    embed_dim: 240,
    n_layers: 4,
    n_heads: 12,
    obs_seq_len: 5,
    goal_seq_len: 1,
    linear_output: true,
};

fn check_upstream(
    env: &str,
    run: &str,
    want: &BesoGptConfig,
    sigma_min: f32,
    guidance: f32,
    kind: &str,
) {
    let tmp = TempDir::new(run);
    let config =
        std::fs::read_to_string(upstream().join(env).join(run).join("config.yaml")).unwrap();
    tmp.config(&config);
    let sd = random_state_dict(want, 7);
    write_state_dict(&tmp, &sd);
    // A scaled config needs its scaler's statistics (convert refuses without),
    // and only those it reads (minmax has no action mean or std).
    let stats = (kind != "identity").then(|| {
        let mut json = serde_json::json!({
            "obs_mean": vec![0.0; want.obs_dim], "obs_std": vec![1.0; want.obs_dim],
            "action_mean": vec![0.0; want.action_dim], "action_std": vec![1.0; want.action_dim],
            "action_min": vec![-1.0; want.action_dim], "action_max": vec![1.0; want.action_dim],
        });
        if kind == "minmax" {
            let o = json.as_object_mut().unwrap();
            o.remove("action_mean");
            o.remove("action_std");
        }
        tmp.write("stats.json", json.to_string().as_bytes())
    });
    let (meta, tensors) = convert_beso(tmp.path(), stats.as_deref()).unwrap();
    let out = tmp.path().join("model.safetensors");
    write_model(&out, &meta, &tensors).unwrap();

    let file = ModelFile::open(&out).unwrap();
    let cfg = gpt_config(&file.meta);
    assert_eq!(&cfg, want, "{env}/{run}");
    let mut expected = cfg.expected_tensors();
    expected.extend(scoreflow::convert::beso::normalizer_expected(
        cfg.obs_dim,
        cfg.action_dim,
    ));
    file.check(&expected).unwrap();
    assert!(!file.tensors.keys().any(|k| k.ends_with("attn.mask")));
    let d = &file.meta.diffusion;
    assert_eq!(
        (d.sigma_min, d.sigma_max, d.sigma_data, d.rho),
        (sigma_min, 1.0, 0.5, 5.0)
    );
    assert_eq!(
        (d.sampler.as_str(), d.schedule.as_str(), d.steps),
        ("ddim", "exponential", 3)
    );
    assert_eq!(d.guidance, guidance, "{env}/{run}");
    assert_eq!(file.meta.normalizer.kind, kind);
    let zero: &[usize] = if env == "block_push" {
        &[2, 5, 6, 7, 8, 9]
    } else {
        &[]
    };
    assert_eq!(file.meta.normalizer.goal_zero_dims, zero);
    // Weights unchanged.
    let mut sd = sd;
    sd.retain(|k, _| !k.ends_with("attn.mask"));
    let mut got: BTreeMap<String, Tensor> = file.tensors.into_iter().collect();
    got.retain(|k, _| !k.starts_with("normalizer."));
    assert_bit_equal(&got, &sd);
}

#[test]
fn upstream_kitchen_c_beso() {
    check_upstream("kitchen", "c_beso_1", &KITCHEN, 0.005, 1.0, "identity");
}

#[test]
fn upstream_kitchen_cfg_beso() {
    check_upstream("kitchen", "cfg_beso_1", &KITCHEN, 0.005, 1.5, "identity");
}

#[test]
fn upstream_block_push_c_beso() {
    check_upstream("block_push", "c_beso_1", &BLOCK_PUSH, 0.05, 1.0, "minmax");
}

#[test]
fn upstream_block_push_cfg_beso() {
    check_upstream("block_push", "cfg_beso_1", &BLOCK_PUSH, 0.05, 2.0, "minmax");
}

#[test]
fn upstream_kitchen_config_resolves() {
    let c = HydraConfig::load(&upstream().join("kitchen/c_beso_1/config.yaml")).unwrap();
    assert_eq!(c.usize("agents.model.inner_model.embed_dim").unwrap(), 360);
    assert_eq!(c.str("agents.model.inner_model.device").unwrap(), "cuda");
    assert_eq!(c.f64("workspaces.dataset_fn.train_fraction").unwrap(), 0.95);
    // `${now:...}` is a custom resolver: only that key fails.
    assert_has(
        &err_text(c.str("plot_name")),
        &["plot_name", "resolver `now`"],
    );
    assert!(
        c.raw("agents.model.inner_model.embed_dim")
            .unwrap()
            .as_str()
            == Some("${hidden_dim}")
    );
}

// ---------------------------------------------------------------- normaliser

#[test]
fn normalizer_identity_json() {
    let tmp = TempDir::new("nid");
    let lo = [-0.7f32, -1.3, 0.25];
    let hi = [0.3f32, 2.0, 0.75];
    let json = serde_json::json!({ "action_min": lo, "action_max": hi });
    let n = tmp.write("stats.json", json.to_string().as_bytes());
    let (meta, t) = convert_beso(&fixtures().join("tiny"), Some(&n)).unwrap();
    assert_eq!(meta.normalizer.kind, "identity");
    let want_lo: Vec<f32> = lo.iter().map(|&v| (v as f64 * 1.1) as f32).collect();
    let want_hi: Vec<f32> = hi.iter().map(|&v| (v as f64 * 1.1) as f32).collect();
    assert_eq!(t["normalizer.clip_low"].data, want_lo);
    assert_eq!(t["normalizer.clip_high"].data, want_hi);
    assert_eq!(t["normalizer.action_min"].data, lo);
    assert_eq!(t["normalizer.clip_low"].shape, vec![3]);
    // A positive lower bound moves up (upstream multiplies each bound by 1.1).
    assert!(t["normalizer.clip_low"].data[2] > 0.25);

    let out = tmp.path().join("m.safetensors");
    write_model(&out, &meta, &t).unwrap();
    let file = ModelFile::open(&out).unwrap();
    let cfg = gpt_config(&file.meta);
    let mut expected = cfg.expected_tensors();
    expected.extend(scoreflow::convert::beso::normalizer_expected(
        cfg.obs_dim,
        cfg.action_dim,
    ));
    file.check(&expected).unwrap();
}

#[test]
fn normalizer_standard_safetensors() {
    let tmp = TempDir::new("nstd");
    tmp.config(&fixture_config("tiny").replace("scale_data: false", "scale_data: true"));
    std::fs::copy(
        fixtures().join("tiny/model_state_dict.pth"),
        tmp.path().join("model_state_dict.pth"),
    )
    .unwrap();
    let v = |x: &[f32]| Tensor {
        shape: vec![x.len()],
        data: x.to_vec(),
    };
    let mut stats = BTreeMap::new();
    stats.insert("normalizer.obs_mean".to_string(), v(&[0.1; 6]));
    stats.insert("normalizer.obs_std".to_string(), v(&[2.0; 6]));
    stats.insert("action_mean".to_string(), v(&[0.5, -0.5, 0.0]));
    stats.insert(
        "action_std".to_string(),
        Tensor {
            shape: vec![1, 3],
            data: vec![2.0, 0.5, 0.0],
        },
    );
    stats.insert("action_min".to_string(), v(&[-1.0, -1.0, -0.1]));
    stats.insert("action_max".to_string(), v(&[1.5, 1.0, 0.2]));
    let n = tmp.write(
        "stats.safetensors",
        &safetensors_bytes(&stats, None).unwrap(),
    );
    let (meta, t) = convert_beso(tmp.path(), Some(&n)).unwrap();
    assert_eq!(meta.normalizer.kind, "standard");
    let z = |x: f64, m: f64, s: f64| (((x - m) / (s + 1e-12)) * 1.1) as f32;
    assert_eq!(
        t["normalizer.clip_low"].data,
        vec![
            z(-1.0, 0.5, 2.0),
            z(-1.0, -0.5, 0.5),
            z(-0.1f32 as f64, 0.0, 0.0)
        ]
    );
    assert_eq!(
        t["normalizer.clip_high"].data,
        vec![
            z(1.5, 0.5, 2.0),
            z(1.0, -0.5, 0.5),
            z(0.2f32 as f64, 0.0, 0.0)
        ]
    );
    assert_eq!(t["normalizer.action_std"].shape, vec![3]);

    // Standard needs the action statistics.
    let json = serde_json::json!({ "obs_mean": vec![0.0; 6], "obs_std": vec![1.0; 6] });
    let n = tmp.write("partial.json", json.to_string().as_bytes());
    assert_has(
        &err_text(convert_beso(tmp.path(), Some(&n))),
        &["standard", "missing: action_mean, action_std"],
    );
}

#[test]
fn normalizer_minmax_block_push() {
    let tmp = TempDir::new("nmm");
    tmp.config(
        &std::fs::read_to_string(upstream().join("block_push/c_beso_1/config.yaml")).unwrap(),
    );
    write_state_dict(&tmp, &random_state_dict(&BLOCK_PUSH, 3));
    let json = serde_json::json!({
        "obs_mean": vec![0.0; 10], "obs_std": vec![1.0; 10],
        "action_min": [-0.3, -0.2], "action_max": [0.3, 0.4],
    });
    let n = tmp.write("stats.json", json.to_string().as_bytes());
    let (meta, t) = convert_beso(tmp.path(), Some(&n)).unwrap();
    assert_eq!(meta.normalizer.kind, "minmax");
    assert_eq!(meta.normalizer.goal_zero_dims, vec![2, 5, 6, 7, 8, 9]);
    assert_eq!(t["normalizer.clip_low"].data, vec![-1.1f64 as f32; 2]);
    assert_eq!(t["normalizer.clip_high"].data, vec![1.1f64 as f32; 2]);

    let bad = [
        (
            serde_json::json!({"obs_mean": vec![0.0; 10], "obs_std": vec![1.0; 10]}),
            vec!["minmax", "missing: action_min, action_max"],
        ),
        (
            serde_json::json!({"obs_mean": vec![0.0; 9]}),
            vec!["`obs_mean` has 9 values", "needs 10"],
        ),
        (
            serde_json::json!({"goal_mean": [0.0]}),
            vec!["unknown field `goal_mean`"],
        ),
        (
            serde_json::json!({"obs_mean": "x"}),
            vec!["`obs_mean` is a string: expected a list of numbers"],
        ),
        (serde_json::json!([1, 2]), vec!["JSON object"]),
    ];
    for (j, parts) in bad {
        let n = tmp.write("bad.json", j.to_string().as_bytes());
        assert_has(&err_text(convert_beso(tmp.path(), Some(&n))), &parts);
    }
}

// ---------------------------------------------------------------- conversion errors

/// A run folder with the tiny fixture's tensors (as safetensors) and config.
fn tiny_run(
    tag: &str,
    edit_config: impl Fn(String) -> String,
    edit: impl Fn(&mut BTreeMap<String, Tensor>),
) -> TempDir {
    let tmp = TempDir::new(tag);
    tmp.config(&edit_config(fixture_config("tiny")));
    let mut sd = fixture_safetensors("tiny");
    edit(&mut sd);
    write_state_dict(&tmp, &sd);
    tmp
}

#[test]
fn error_missing_config_key() {
    let tmp = tiny_run("nokey", |c| c.replace("  sampler_type: ddim\n", ""), |_| {});
    assert_has(
        &err_text(convert_beso(tmp.path(), None)),
        &["config.yaml", "missing config key `agents.sampler_type`"],
    );
}

#[test]
fn error_missing_interpolation_target() {
    let tmp = tiny_run("nointerp", |c| c.replace("hidden_dim: 64\n", ""), |_| {});
    let e = err_text(convert_beso(tmp.path(), None));
    assert_has(
        &e,
        &[
            "config.yaml",
            "agents.model.inner_model.embed_dim",
            "${hidden_dim}",
            "key `hidden_dim` not found",
        ],
    );
}

#[test]
fn error_interpolation_cycle() {
    let tmp = tiny_run(
        "cycle",
        |c| {
            c.replace(
                "hidden_dim: 64",
                "hidden_dim: ${n_heads}\nn_heads: ${hidden_dim}",
            )
            .replace("n_heads: 4\n", "")
        },
        |_| {},
    );
    assert_has(
        &err_text(convert_beso(tmp.path(), None)),
        &["interpolation cycle", "hidden_dim -> n_heads -> hidden_dim"],
    );
}

#[test]
fn error_config_disagrees_with_state_dict() {
    let tmp = tiny_run(
        "embed",
        |c| c.replace("hidden_dim: 64", "hidden_dim: 32"),
        |_| {},
    );
    let e = err_text(convert_beso(tmp.path(), None));
    assert_has(
        &e,
        &[
            "tensor `inner_model.tok_emb.weight`",
            "is 64",
            "`agents.model.inner_model.embed_dim` is 32",
        ],
    );

    let tmp = tiny_run(
        "layers",
        |c| c.replace("num_hidden_layers: 2", "num_hidden_layers: 3"),
        |_| {},
    );
    assert_has(
        &err_text(convert_beso(tmp.path(), None)),
        &["blocks {0, 1}", "`agents.model.inner_model.n_layers` is 3"],
    );

    let tmp = tiny_run(
        "window",
        |c| c.replace("window_size: 3", "window_size: 4"),
        |_| {},
    );
    assert_has(
        &err_text(convert_beso(tmp.path(), None)),
        &["inner_model.pos_emb", "obs_seq_len"],
    );

    let tmp = tiny_run("obs", |c| c.replace("obs_dim: 6", "obs_dim: 7"), |_| {});
    assert_has(
        &err_text(convert_beso(tmp.path(), None)),
        &["inner_model.tok_emb.weight", "state_dim` is 7"],
    );

    let tmp = tiny_run("heads", |c| c.replace("n_heads: 4", "n_heads: 5"), |_| {});
    assert_has(
        &err_text(convert_beso(tmp.path(), None)),
        &["embed_dim` (64) is not divisible", "n_heads` (5)"],
    );

    let tmp = tiny_run(
        "linear",
        |c| c.replace("      linear_output: true\n", ""),
        |_| {},
    );
    assert_has(
        &err_text(convert_beso(tmp.path(), None)),
        &["action_pred.weight", "linear_output"],
    );
}

#[test]
fn error_missing_tensor() {
    let tmp = tiny_run(
        "notensor",
        |c| c,
        |sd| {
            sd.remove("inner_model.ln_f.bias");
        },
    );
    let e = err_text(convert_beso(tmp.path(), None));
    assert_has(
        &e,
        &[
            "state_dict.safetensors",
            "missing tensor `inner_model.ln_f.bias` (expected shape [64])",
        ],
    );
}

#[test]
fn error_misshapen_and_unexpected_tensors() {
    let tmp = tiny_run(
        "shape",
        |c| c,
        |sd| {
            sd.insert(
                "inner_model.blocks.1.mlp.0.bias".into(),
                Tensor {
                    shape: vec![255],
                    data: vec![0.0; 255],
                },
            );
            sd.insert(
                "inner_model.time_emb.weight".into(),
                Tensor {
                    shape: vec![2],
                    data: vec![0.0; 2],
                },
            );
        },
    );
    let e = err_text(convert_beso(tmp.path(), None));
    assert_has(
        &e,
        &[
            "tensor `inner_model.blocks.1.mlp.0.bias` has shape [255], expected [256]",
            "unexpected tensor `inner_model.time_emb.weight`",
        ],
    );
}

#[test]
fn error_bad_values() {
    let tmp = tiny_run(
        "mask",
        |c| c,
        |sd| {
            let m = sd.get_mut("inner_model.blocks.1.attn.mask").unwrap();
            m.data[1] = 1.0; // above the diagonal
        },
    );
    assert_has(
        &err_text(convert_beso(tmp.path(), None)),
        &["inner_model.blocks.1.attn.mask", "causal mask", "[0, 1]"],
    );

    let tmp = tiny_run(
        "nan",
        |c| c,
        |sd| {
            sd.get_mut("inner_model.pos_emb").unwrap().data[3] = f32::NAN;
        },
    );
    assert_has(
        &err_text(convert_beso(tmp.path(), None)),
        &["inner_model.pos_emb", "non-finite"],
    );
}

#[test]
fn error_missing_files() {
    let tmp = TempDir::new("empty");
    assert_has(
        &err_text(convert_beso(tmp.path(), None)),
        &["no checkpoint", "model_state_dict.pth"],
    );
    write_state_dict(&tmp, &fixture_safetensors("tiny"));
    std::fs::remove_dir(tmp.path().join(".hydra")).unwrap();
    assert_has(
        &err_text(convert_beso(tmp.path(), None)),
        &["no Hydra config"],
    );
    assert_has(
        &err_text(convert_beso(&tmp.path().join("nope"), None)),
        &["no such file"],
    );
}

#[test]
fn error_truncated_pth() {
    let tmp = TempDir::new("trunc");
    tmp.config(&fixture_config("tiny"));
    let bytes = std::fs::read(fixtures().join("tiny/model_state_dict.pth")).unwrap();
    tmp.write("model_state_dict.pth", &bytes[..bytes.len() / 2]);
    let e = err_text(convert_beso(tmp.path(), None));
    assert_has(&e, &["model_state_dict.pth", "not a readable zip archive"]);
}

#[test]
fn error_unrecognised_checkpoint_files() {
    let tmp = TempDir::new("legacy");
    let old = tmp.write(
        "old.pth",
        &[0x80, 0x02, 0x8a, 0x0a, 0x6c, 0xfc, 0x9c, 0x46, 0xf9, 0x20],
    );
    assert_has(
        &err_text(read_state_dict(&old)),
        &["old.pth", "legacy (pre-1.6)"],
    );
    let junk = tmp.write("junk.pth", b"hello");
    assert_has(
        &err_text(read_state_dict(&junk)),
        &["junk.pth", "neither a torch zip"],
    );
    let bad = tmp.write("bad.safetensors", b"PK\x03\x04");
    assert_has(
        &err_text(read_state_dict(&bad)),
        &["bad.safetensors", "safetensors"],
    );
}

// ---------------------------------------------------------------- torch zips

/// The entries of a zip archive, in order.
fn unzip(bytes: &[u8]) -> Vec<(String, Vec<u8>)> {
    let mut z = zip::ZipArchive::new(std::io::Cursor::new(bytes)).unwrap();
    (0..z.len())
        .map(|i| {
            let mut f = z.by_index(i).unwrap();
            let mut b = Vec::new();
            f.read_to_end(&mut b).unwrap();
            (f.name().to_string(), b)
        })
        .collect()
}

fn make_zip(entries: &[(String, Vec<u8>)]) -> Vec<u8> {
    let mut w = zip::ZipWriter::new(std::io::Cursor::new(Vec::new()));
    let opts =
        zip::write::SimpleFileOptions::default().compression_method(zip::CompressionMethod::Stored);
    for (name, b) in entries {
        w.start_file(name.as_str(), opts).unwrap();
        w.write_all(b).unwrap();
    }
    w.finish().unwrap().into_inner()
}

fn fixture_entries() -> Vec<(String, Vec<u8>)> {
    unzip(&std::fs::read(fixtures().join("tiny/model_state_dict.pth")).unwrap())
}

/// The tiny fixture's zip (as `entries`) with its pickle replaced.
fn with_pickle_in(entries: &[(String, Vec<u8>)], pkl: &[u8]) -> Vec<u8> {
    let mut entries = entries.to_vec();
    for (name, b) in &mut entries {
        if name.ends_with("/data.pkl") {
            *b = pkl.to_vec();
        }
    }
    make_zip(&entries)
}

fn with_pickle(pkl: &[u8]) -> Vec<u8> {
    with_pickle_in(&fixture_entries(), pkl)
}

fn fixture_pickle() -> Vec<u8> {
    let bytes = std::fs::read(fixtures().join("tiny/model_state_dict.pth")).unwrap();
    unzip(&bytes)
        .into_iter()
        .find(|(n, _)| n.ends_with("/data.pkl"))
        .unwrap()
        .1
}

#[test]
fn error_corrupted_pickle() {
    let tmp = TempDir::new("pkl");
    tmp.config(&fixture_config("tiny"));
    let mut pkl = fixture_pickle();
    // Byte 34 starts the first key's BINUNICODE; 0xff is no opcode.
    assert_eq!(pkl[34], b'X');
    pkl[34] = 0xff;
    tmp.write("model_state_dict.pth", &with_pickle(&pkl));
    let e = err_text(convert_beso(tmp.path(), None));
    assert_has(
        &e,
        &[
            "model_state_dict.pth",
            "data.pkl",
            "unknown or unsupported pickle opcode 0xff",
            "byte 34",
        ],
    );

    // A pickle cut short.
    let pkl = fixture_pickle();
    tmp.write("model_state_dict.pth", &with_pickle(&pkl[..pkl.len() / 2]));
    assert_has(
        &err_text(convert_beso(tmp.path(), None)),
        &["data.pkl", "ends"],
    );
}

/// Writes the pickle opcodes of a state_dict by hand.
struct Pk(Vec<u8>);

impl Pk {
    fn new() -> Self {
        Pk(vec![0x80, 2])
    }
    fn op(&mut self, b: u8) -> &mut Self {
        self.0.push(b);
        self
    }
    fn global(&mut self, m: &str, n: &str) -> &mut Self {
        self.0.push(b'c');
        self.0.extend_from_slice(format!("{m}\n{n}\n").as_bytes());
        self
    }
    fn str(&mut self, s: &str) -> &mut Self {
        if s.len() < 256 && s.len().is_multiple_of(2) {
            // Exercise both string opcodes.
            self.0.push(0x8c);
            self.0.push(s.len() as u8);
        } else {
            self.0.push(b'X');
            self.0.extend_from_slice(&(s.len() as u32).to_le_bytes());
        }
        self.0.extend_from_slice(s.as_bytes());
        self
    }
    fn int(&mut self, i: i64) -> &mut Self {
        if (0..256).contains(&i) {
            self.0.extend_from_slice(&[b'K', i as u8]);
        } else if (0..65536).contains(&i) {
            self.0.push(b'M');
            self.0.extend_from_slice(&(i as u16).to_le_bytes());
        } else if i32::try_from(i).is_ok() {
            self.0.push(b'J');
            self.0.extend_from_slice(&(i as i32).to_le_bytes());
        } else {
            self.0.extend_from_slice(&[0x8a, 8]);
            self.0.extend_from_slice(&i.to_le_bytes());
        }
        self
    }
    fn tuple(&mut self, v: &[i64]) -> &mut Self {
        self.op(b'(');
        for &x in v {
            self.int(x);
        }
        self.op(b't')
    }
}

struct Entry<'a> {
    name: &'a str,
    storage_type: &'a str,
    key: &'a str,
    numel: i64,
    offset: i64,
    size: &'a [i64],
    stride: &'a [i64],
}

fn entry<'a>(
    name: &'a str,
    storage_type: &'a str,
    key: &'a str,
    numel: i64,
    size: &'a [i64],
    stride: &'a [i64],
) -> Entry<'a> {
    Entry {
        name,
        storage_type,
        key,
        numel,
        offset: 0,
        size,
        stride,
    }
}

fn state_dict_pickle(entries: &[Entry]) -> Vec<u8> {
    let mut p = Pk::new();
    p.global("collections", "OrderedDict")
        .op(b'q')
        .op(0)
        .op(b')')
        .op(b'R')
        .op(b'(');
    for e in entries {
        p.str(e.name);
        p.global("torch._utils", "_rebuild_tensor_v2").op(b'(');
        p.op(b'(')
            .str("storage")
            .global("torch", e.storage_type)
            .str(e.key)
            .str("cpu")
            .int(e.numel)
            .op(b't')
            .op(b'Q');
        p.int(e.offset).tuple(e.size).tuple(e.stride).op(0x89);
        p.op(b'h').op(0).op(b')').op(b'R'); // backward hooks: OrderedDict()
        p.op(b't').op(b'R');
    }
    p.op(b'u');
    // state_dict._metadata through BUILD, as torch writes it.
    p.op(b'}').str("_metadata").op(b'}').op(b's').op(b'b');
    p.op(b'.');
    p.0
}

fn torch_zip(pkl: Vec<u8>, records: &[(&str, Vec<u8>)], byteorder: &str) -> Vec<u8> {
    let mut entries = vec![("archive/data.pkl".to_string(), pkl)];
    entries.push((
        "archive/byteorder".to_string(),
        byteorder.as_bytes().to_vec(),
    ));
    for (k, b) in records {
        entries.push((format!("archive/data/{k}"), b.clone()));
    }
    entries.push(("archive/version".to_string(), b"3\n".to_vec()));
    make_zip(&entries)
}

fn f32_bytes(v: &[f32], big: bool) -> Vec<u8> {
    v.iter()
        .flat_map(|x| {
            if big {
                x.to_be_bytes()
            } else {
                x.to_le_bytes()
            }
        })
        .collect()
}

fn read(bytes: &[u8]) -> scoreflow::Result<BTreeMap<String, Tensor>> {
    read_torch_zip(Path::new("synthetic.pth"), bytes)
}

#[test]
fn torch_zip_dtypes_and_strides() {
    let six: Vec<f32> = (0..6).map(|i| i as f32 * 0.5 - 1.0).collect();
    let f16: Vec<u8> = [0x3c00u16, 0xc000, 0x3800, 0x0001]
        .iter()
        .flat_map(|h| h.to_le_bytes())
        .collect();
    let bf16: Vec<u8> = [1.5f32, -3.0, 1e-3]
        .iter()
        .flat_map(|x| ((x.to_bits() >> 16) as u16).to_le_bytes())
        .collect();
    let f64b: Vec<u8> = [0.1f64, -2.5]
        .iter()
        .flat_map(|x| x.to_le_bytes())
        .collect();
    let mut transposed = entry("t", "FloatStorage", "0", 6, &[3, 2], &[1, 3]);
    transposed.offset = 0;
    let mut tail = entry("tail", "FloatStorage", "0", 6, &[2, 2], &[2, 1]);
    tail.offset = 2;
    let pkl = state_dict_pickle(&[
        entry("w", "FloatStorage", "0", 6, &[2, 3], &[3, 1]),
        transposed,
        tail,
        entry("bcast", "FloatStorage", "0", 6, &[2, 3], &[0, 1]),
        entry("scalar", "FloatStorage", "0", 6, &[], &[]),
        entry("empty", "FloatStorage", "0", 6, &[0, 4], &[4, 1]),
        entry("half", "HalfStorage", "1", 4, &[4], &[1]),
        entry("bf", "BFloat16Storage", "2", 3, &[3], &[1]),
        entry("dbl", "DoubleStorage", "3", 2, &[2, 1], &[1, 1]),
    ]);
    let recs = [
        ("0", f32_bytes(&six, false)),
        ("1", f16.clone()),
        ("2", bf16.clone()),
        ("3", f64b.clone()),
    ];
    let sd = read(&torch_zip(pkl.clone(), &recs, "little")).unwrap();
    assert_eq!(sd["w"].data, six);
    assert_eq!(sd["w"].shape, vec![2, 3]);
    assert_eq!(sd["t"].data, vec![-1.0, 0.5, -0.5, 1.0, 0.0, 1.5]);
    assert_eq!(sd["t"].shape, vec![3, 2]);
    assert_eq!(sd["tail"].data, vec![0.0, 0.5, 1.0, 1.5]);
    assert_eq!(sd["bcast"].data, vec![-1.0, -0.5, 0.0, -1.0, -0.5, 0.0]);
    assert_eq!(
        (sd["scalar"].shape.clone(), sd["scalar"].data.clone()),
        (vec![], vec![-1.0])
    );
    assert_eq!(
        (sd["empty"].shape.clone(), sd["empty"].data.len()),
        (vec![0, 4], 0)
    );
    assert_eq!(sd["half"].data, vec![1.0, -2.0, 0.5, 2f32.powi(-24)]);
    assert_eq!(
        sd["bf"].data,
        vec![1.5, -3.0, f32::from_bits(1e-3f32.to_bits() & 0xffff_0000)]
    );
    assert_eq!(sd["dbl"].data, vec![0.1f64 as f32, -2.5]);

    // The same archive written big-endian.
    let swap = |b: &[u8], n: usize| -> Vec<u8> {
        b.chunks(n).flat_map(|c| c.iter().rev().copied()).collect()
    };
    let recs_be = [
        ("0", f32_bytes(&six, true)),
        ("1", swap(&f16, 2)),
        ("2", swap(&bf16, 2)),
        ("3", swap(&f64b, 8)),
    ];
    let be = read(&torch_zip(pkl, &recs_be, "big")).unwrap();
    for (k, t) in &sd {
        assert_eq!(be[k].data, t.data, "{k}");
    }
}

#[test]
fn torch_zip_errors() {
    let four = f32_bytes(&[1.0, 2.0, 3.0, 4.0], false);
    let case = |entries: &[Entry], recs: &[(&str, Vec<u8>)], parts: &[&str]| {
        let e = err_text(read(&torch_zip(state_dict_pickle(entries), recs, "little")));
        assert_has(&e, &["synthetic.pth"]);
        assert_has(&e, parts);
    };
    let ok = [("0", four.clone())];
    case(
        &[entry("a", "FloatStorage", "../0", 4, &[4], &[1])],
        &ok,
        &["bad storage key"],
    );
    case(
        &[entry("a", "FloatStorage", "7", 4, &[4], &[1])],
        &ok,
        &["tensor `a`", "archive/data/7", "missing"],
    );
    case(
        &[entry("a", "FloatStorage", "0", 5, &[5], &[1])],
        &ok,
        &["tensor `a`", "holds 16 bytes", "should hold 20"],
    );
    case(
        &[entry("a", "FloatStorage", "0", 4, &[2, 2], &[2, 2])],
        &ok,
        &["tensor `a`", "reach element 4", "4 elements"],
    );
    case(
        &[entry(
            "a",
            "FloatStorage",
            "0",
            4,
            &[1 << 40, 1 << 40],
            &[0, 0],
        )],
        &ok,
        &["tensor `a`", "overflows"],
    );
    case(
        &[entry(
            "a",
            "FloatStorage",
            "0",
            4,
            &[1 << 20, 1 << 10],
            &[0, 0],
        )],
        &ok,
        &["tensor `a`", "far more"],
    );
    case(
        &[entry("a", "FloatStorage", "0", 1 << 40, &[4], &[1])],
        &ok,
        &["tensor `a`", "should hold"],
    );
    case(
        &[entry("a", "FloatStorage", "0", 4, &[4], &[1, 1])],
        &ok,
        &["differ in length"],
    );
    case(
        &[entry("a", "FloatStorage", "0", 4, &[-4], &[1])],
        &ok,
        &["non-negative"],
    );
    case(
        &[entry("a", "LongStorage", "0", 2, &[2], &[1])],
        &ok,
        &["tensor `a`", "torch.LongStorage is not supported"],
    );
    // Two tensors reading one storage as different types.
    case(
        &[
            entry("a", "FloatStorage", "0", 4, &[4], &[1]),
            entry("b", "HalfStorage", "0", 8, &[8], &[1]),
        ],
        &ok,
        &["tensor `b`", "storage `0`"],
    );

    // Not a dict of tensors.
    let mut p = Pk::new();
    p.op(b'}').str("epoch").int(3).op(b's').op(b'.');
    assert_has(
        &err_text(read(&torch_zip(p.0, &[], "little"))),
        &["`epoch` is int 3, not a tensor"],
    );
    let mut p = Pk::new();
    p.op(b']').op(b'.');
    assert_has(
        &err_text(read(&torch_zip(p.0, &[], "little"))),
        &["a list, not a state_dict"],
    );
    // Memo misuse, stack underflow, missing MARK.
    for (body, want) in [
        (vec![b'h', 9], "memo key 9"),
        (vec![b's'], "stack underflow"),
        (vec![b't'], "no MARK"),
        (vec![b'K'], "ends early"),
        (vec![b'N'], "without STOP"),
        (vec![0x80, 9], "protocol 9"),
    ] {
        let mut pkl = vec![0x80, 2];
        pkl.extend(body);
        assert_has(&err_text(read(&torch_zip(pkl, &[], "little"))), &[want]);
    }
    assert_has(
        &err_text(read(&torch_zip(vec![b'.'], &[], "middle"))),
        &["byteorder"],
    );
    // No data.pkl at all.
    let z = make_zip(&[("x/other".to_string(), vec![1, 2])]);
    assert_has(&err_text(read(&z)), &["no `data.pkl`"]);
}

#[test]
fn torch_zip_folder_name_varies() {
    let bytes = std::fs::read(fixtures().join("odd/model_state_dict.pth")).unwrap();
    let renamed: Vec<(String, Vec<u8>)> = unzip(&bytes)
        .into_iter()
        .map(|(n, b)| (n.replacen("model_state_dict/", "some_other_name/", 1), b))
        .collect();
    let sd = read(&make_zip(&renamed)).unwrap();
    assert_bit_equal(&sd, &fixture_safetensors("odd"));
}

// ---------------------------------------------------------------- fuzz-ish

#[test]
fn fuzz_truncated_and_flipped_pth() {
    let bytes = std::fs::read(fixtures().join("tiny/model_state_dict.pth")).unwrap();
    let n = bytes.len();
    let mut rng = Lcg(99);
    for i in 0..400 {
        let cut = i * n / 400;
        assert!(
            read(&bytes[..cut]).is_err(),
            "truncation at {cut} was accepted"
        );
    }
    for i in 0..400 {
        let mut b = bytes.clone();
        let pos = (i * 7919 + (rng.next() * 1000.0) as usize) % n;
        b[pos] ^= 1 << (i % 8);
        let _ = read(&b);
    }
    // The tail (central directory) holds most of the structure.
    for pos in n.saturating_sub(3000)..n {
        let mut b = bytes.clone();
        b[pos] = b[pos].wrapping_add(0x41);
        let _ = read(&b);
    }
}

#[test]
fn fuzz_pickle_bytes() {
    let pkl = fixture_pickle();
    let entries = fixture_entries();
    let with_pickle = |p: &[u8]| with_pickle_in(&entries, p);
    let n = pkl.len();
    let mut rng = Lcg(5);
    // Rebuilding the zip keeps the CRCs valid, so the pickle parser sees the damage.
    for pos in (0..n).step_by(3) {
        let mut p = pkl.clone();
        p[pos] = match pos % 4 {
            0 => p[pos] ^ 0xff,
            1 => ((rng.next() + 0.5) * 256.0) as u8,
            2 => p[pos].wrapping_add(1),
            _ => 0x80,
        };
        let _ = read(&with_pickle(&p));
    }
    for cut in (0..n).step_by(37) {
        assert!(read(&with_pickle(&pkl[..cut])).is_err());
    }
}
