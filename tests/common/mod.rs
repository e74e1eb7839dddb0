#![allow(dead_code)]
//! Shared test helpers: fixture paths, safetensors I/O, one GPU per process.

pub mod cd;
pub mod dd;
pub mod reference;

use scoreflow::weights::{read_safetensors, Tensor};
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::{Arc, OnceLock};

/// The message of an expected error (panics on Ok).
pub fn err_text<T>(r: scoreflow::Result<T>) -> String {
    match r {
        Ok(_) => panic!("expected an error"),
        Err(e) => e.to_string(),
    }
}

/// Asserts that an error message names every one of `parts`.
pub fn assert_has(msg: &str, parts: &[&str]) {
    for p in parts {
        assert!(msg.contains(p), "error message lacks {p:?}:\n{msg}");
    }
}

pub fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/fixtures")
}

pub fn read(path: &Path) -> HashMap<String, Tensor> {
    let bytes = std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    read_safetensors(path, &bytes).unwrap().0
}

/// Like [`read`], skipping tensors of integer dtypes (index bookkeeping).
pub fn read_floats(path: &Path) -> HashMap<String, Tensor> {
    let bytes = std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    st.tensors()
        .into_iter()
        .filter(|(_, v)| v.dtype() == safetensors::Dtype::F32)
        .map(|(k, v)| {
            let data = v
                .data()
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect();
            (
                k,
                Tensor {
                    shape: v.shape().to_vec(),
                    data,
                },
            )
        })
        .collect()
}

/// The adapter `SCOREFLOW_ADAPTER` names, for tests that build their own
/// `Gpu` (so they compare against `gpu()` on the same adapter).
pub fn adapter() -> Option<String> {
    std::env::var("SCOREFLOW_ADAPTER").ok()
}

pub fn gpu() -> Arc<scoreflow::Gpu> {
    static GPU: OnceLock<Arc<scoreflow::Gpu>> = OnceLock::new();
    GPU.get_or_init(|| scoreflow::Gpu::new().expect("a GPU adapter (install mesa-vulkan-drivers)"))
        .clone()
}

/// The largest |a - b|; infinite where a difference is NaN (f32::max would
/// drop it, and a NaN error passes every `err > tol` test).
pub fn max_abs_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len(), "length mismatch");
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .map(|d| if d.is_nan() { f32::INFINITY } else { d })
        .fold(0.0, f32::max)
}

/// One golden case of a CleanDiffuser or Decision Diffuser fixture folder:
/// `ROOT/cases/NAME/` with case.json, input and expected safetensors.
/// `cd::load_case` and `dd::load_case` load them; each module adds its own methods.
pub struct GoldenCase {
    pub name: String,
    pub json: serde_json::Value,
    pub input: HashMap<String, Tensor>,
    pub expected: HashMap<String, Tensor>,
}

impl GoldenCase {
    pub fn load(root: &Path, name: &str) -> Self {
        let dir = root.join("cases").join(name);
        GoldenCase {
            name: name.into(),
            json: serde_json::from_str(&std::fs::read_to_string(dir.join("case.json")).unwrap())
                .unwrap(),
            input: read_floats(&dir.join("input.safetensors")),
            expected: read_floats(&dir.join("expected.safetensors")),
        }
    }
}

/// A unique scratch directory under the system temp dir.
pub fn scratch(name: &str) -> PathBuf {
    static SWEEP: std::sync::Once = std::sync::Once::new();
    SWEEP.call_once(sweep_stale_scratch);
    let dir = std::env::temp_dir().join(format!("scoreflow-test-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// Removes the scratch folders of test processes that have exited (their
/// pid is gone from /proc), so repeated runs do not pile model files up in
/// the temp dir; a folder of a running process (this one, a parallel run)
/// stays. Where there is no /proc it does nothing.
fn sweep_stale_scratch() {
    if !std::path::Path::new("/proc/self").exists() {
        return;
    }
    let Ok(entries) = std::fs::read_dir(std::env::temp_dir()) else {
        return;
    };
    for e in entries.flatten() {
        let name = e.file_name();
        let pid = name
            .to_str()
            .and_then(|n| n.strip_prefix("scoreflow-test-"))
            .and_then(|rest| rest.split('-').next())
            .and_then(|p| p.parse::<u32>().ok());
        if let Some(pid) = pid {
            if pid != std::process::id() && !std::path::Path::new(&format!("/proc/{pid}")).exists()
            {
                let _ = std::fs::remove_dir_all(e.path());
            }
        }
    }
}

/// A fixture checkpoint converted to a scoreflow model file (in memory).
pub fn fixture_model(name: &str) -> scoreflow::weights::ModelFile {
    let dir = fixtures().join("beso").join(name);
    let (meta, tensors) = scoreflow::convert::convert_beso(&dir, None).expect("convert fixture");
    let bytes = scoreflow::weights::model_bytes(&meta, &tensors).unwrap();
    scoreflow::weights::ModelFile::from_bytes(dir, &bytes).unwrap()
}

/// One golden sampling run of ../shared/fixtures/beso/cases.
pub struct Case {
    pub name: String,
    pub dir: PathBuf,
    pub json: serde_json::Value,
    pub input: HashMap<String, Tensor>,
    pub expected: HashMap<String, Tensor>,
}

impl Case {
    pub fn model(&self) -> &str {
        self.json["model"].as_str().unwrap()
    }
    pub fn batch(&self) -> usize {
        self.json["batch"].as_u64().unwrap() as usize
    }
    pub fn settings(&self) -> scoreflow::Settings {
        let c = &self.json;
        let f = |k: &str| c[k].as_f64().map(|v| v as f32);
        scoreflow::Settings {
            sampler: Some(c["sampler"].as_str().unwrap().into()),
            schedule: Some(c["schedule"].as_str().unwrap().into()),
            steps: Some(c["steps"].as_u64().unwrap() as usize),
            sigma_min: f("sigma_min"),
            sigma_max: f("sigma_max"),
            // The fixtures' karras schedule uses rho 7 (fixtures README).
            rho: f("rho").or(Some(7.0)),
            guidance: f("guidance"),
            ..Default::default()
        }
    }
    pub fn request(&self) -> scoreflow::SampleRequest<'_> {
        scoreflow::SampleRequest {
            obs: &self.input["obs"].data,
            goal: &self.input["goal"].data,
            batch: self.batch(),
            x_init: Some(&self.input["x_init"].data),
            step_noise: self.input.get("step_noise").map(|t| t.data.as_slice()),
            settings: self.settings(),
        }
    }
}

pub fn cases() -> Vec<Case> {
    let mut dirs: Vec<PathBuf> = std::fs::read_dir(fixtures().join("beso/cases"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    dirs.sort();
    dirs.into_iter()
        .map(|dir| Case {
            name: dir.file_name().unwrap().to_string_lossy().into_owned(),
            json: serde_json::from_str(&std::fs::read_to_string(dir.join("case.json")).unwrap())
                .unwrap(),
            input: read(&dir.join("input.safetensors")),
            expected: read(&dir.join("expected.safetensors")),
            dir,
        })
        .collect()
}

pub fn load_model(name: &str) -> scoreflow::Model {
    scoreflow::Model::from_file(gpu(), &fixture_model(name)).unwrap()
}

/// Every upstream BESO case (at least the 13) through `gpu()`: the schedule
/// must match exactly; returns the cases whose x0 is off by more than 1e-4.
pub fn beso_case_failures() -> Vec<String> {
    let mut models: HashMap<String, scoreflow::Model> = HashMap::new();
    let mut failures = Vec::new();
    let all = cases();
    assert!(
        all.len() >= 13,
        "expected the 13 upstream cases, found {}",
        all.len()
    );
    for case in &all {
        let model = models
            .entry(case.model().to_string())
            .or_insert_with(|| load_model(case.model()));
        let out = model
            .sample(&case.request())
            .unwrap_or_else(|e| panic!("{}: {e}", case.name));
        assert_eq!(
            out.sigmas, case.expected["sigmas"].data,
            "{}: schedule",
            case.name
        );
        let err = max_abs_diff(&out.x0, &case.expected["x0"].data);
        println!("{:<28} max |x0 - upstream| = {err:.3e}", case.name);
        if err > 1e-4 {
            failures.push(format!("{}: {err:.3e}", case.name));
        }
    }
    failures
}

/// Every upstream BESO case (within 1e-4) and every CleanDiffuser case (at
/// least 40, each at its own tolerance) through `gpu()`: what the tests of
/// other kernel paths (GPU paths, subgroup widths) run.
pub fn check_beso_and_cd_cases() {
    let failures = beso_case_failures();
    assert!(failures.is_empty(), "BESO cases above 1e-4: {failures:?}");
    let names = cd::cd_cases("");
    assert!(names.len() >= 40, "{} CleanDiffuser cases", names.len());
    cd::run_cases(&names);
}

/// Heun on a 10-step Karras schedule over sigma 0.01 to 10: the diffusion
/// defaults the tests' Gaussian-mixture models carry.
pub fn mixture_defaults() -> scoreflow::weights::DiffusionDefaults {
    scoreflow::weights::DiffusionDefaults {
        sigma_data: 1.0,
        sigma_min: 0.01,
        sigma_max: 10.0,
        rho: 7.0,
        sampler: "heun".into(),
        schedule: "karras".into(),
        steps: 10,
        guidance: 1.0,
    }
}

/// Runs `call` on another thread and cancels through `submits` until it
/// returns (a cancel before the call begins does not count, and the thread
/// may not have begun at the first); returns the `done` of the
/// `Error::Cancelled` it must end with.
pub fn cancel_during<T: Send>(
    submits: &scoreflow::gpu::Submits,
    call: impl FnOnce() -> scoreflow::Result<T> + Send,
) -> usize {
    let result = std::thread::scope(|scope| {
        let call = scope.spawn(call);
        while !call.is_finished() {
            submits.cancel();
            std::thread::sleep(std::time::Duration::from_millis(1));
        }
        call.join().unwrap()
    });
    match result {
        Err(scoreflow::Error::Cancelled { done }) => done,
        Err(e) => panic!("expected a cancelled call, got {e}"),
        Ok(_) => panic!("expected a cancelled call, got a result"),
    }
}

/// The `scoreflow` binary of this build.
pub fn scoreflow() -> std::process::Command {
    std::process::Command::new(env!("CARGO_BIN_EXE_scoreflow"))
}

/// Runs `cmd`, failing the test with its stderr unless it succeeds; returns stdout.
pub fn run_ok(cmd: &mut std::process::Command) -> String {
    let out = cmd.output().unwrap();
    assert!(
        out.status.success(),
        "{:?} failed: {}",
        cmd,
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout).unwrap()
}

/// Runs `cmd`, failing the test unless it fails; returns its stderr.
pub fn run_err(cmd: &mut std::process::Command) -> String {
    let out = cmd.output().unwrap();
    assert!(!out.status.success(), "{cmd:?} succeeded");
    String::from_utf8_lossy(&out.stderr).into_owned()
}

/// `scoreflow convert KIND SRC -o OUT`, which must succeed.
pub fn convert_cli(kind: &str, src: &Path, out: &Path) {
    run_ok(
        scoreflow()
            .args(["convert", kind])
            .arg(src)
            .arg("-o")
            .arg(out),
    );
}

/// The per-batch JSON lines of `scoreflow info MODEL --memory`.
pub fn memory_rows(model: &Path) -> Vec<serde_json::Value> {
    run_ok(scoreflow().arg("info").arg(model).arg("--memory"))
        .lines()
        .filter(|l| l.starts_with("{\"batch\""))
        .map(|l| serde_json::from_str(l).unwrap())
        .collect()
}

/// The JSON objects `scoreflow bench MODEL ARGS` prints, one per line.
pub fn bench_rows(model: &Path, args: &[&str]) -> Vec<serde_json::Value> {
    run_ok(scoreflow().arg("bench").arg(model).args(args))
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect()
}
