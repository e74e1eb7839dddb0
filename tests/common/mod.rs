#![allow(dead_code)]
//! Shared test helpers: fixture paths, safetensors I/O, one GPU per process.

use scoreflow::weights::{read_safetensors, Tensor};
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::{Arc, OnceLock};

pub fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/fixtures")
}

pub fn read(path: &Path) -> HashMap<String, Tensor> {
    let bytes = std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    read_safetensors(path, &bytes).unwrap().0
}

pub fn gpu() -> Arc<scoreflow::Gpu> {
    static GPU: OnceLock<Arc<scoreflow::Gpu>> = OnceLock::new();
    GPU.get_or_init(|| scoreflow::Gpu::new().expect("a GPU adapter (install mesa-vulkan-drivers)")).clone()
}

pub fn max_abs_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len(), "length mismatch");
    a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0, f32::max)
}

/// A unique scratch directory under the system temp dir.
pub fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("scoreflow-test-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}
