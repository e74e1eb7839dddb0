//! The kernels a discrete GPU runs ([`scoreflow::Gpu::gpu_paths`]: the
//! workgroup-memory GEMM tiles, with the U-Net convolution rules they imply,
//! and only the variants 32-lane subgroups qualify for), end to end on this
//! adapter against upstream: every BESO case and every CleanDiffuser case
//! (MLPs, DiT1d, ChiUNet1d, PearceMlp, ... through each process and solver).
//! A CPU adapter picks other kernels, so without this the GPU paths would
//! first run on a GPU. `SCOREFLOW_GPU_PATHS=1 cargo test --release` runs the
//! whole suite this way (slowly: the tiles' barriers are dear on llvmpipe).

mod common;
use common::*;
use scoreflow::gpu::gemm::LinearFamily;
use scoreflow::gpu::kernels::{ATTENTION_SG8, CONV1D_SG8, LAYERNORM_SUBGROUP_VEC4};
use scoreflow::gpu::Kernel;
use std::collections::HashMap;

#[test]
fn gpu_kernel_paths_match_upstream() {
    // Before the first `gpu()`: the only test in this binary.
    std::env::set_var("SCOREFLOW_GPU_PATHS", "1");
    let gpu = gpu();
    assert!(gpu.adapter.gpu_paths);
    assert!(gpu.adapter.to_string().ends_with("[GPU kernel paths]"));
    assert_eq!(gpu.gemm.family(), LinearFamily::Tiled);
    assert!(!gpu.has_variant(Kernel::Attention, ATTENTION_SG8));
    assert!(!gpu.has_variant(Kernel::Conv1d, CONV1D_SG8));
    if gpu.subgroups.is_some() {
        assert!(gpu.has_variant(Kernel::LayerNorm, LAYERNORM_SUBGROUP_VEC4));
    }

    let mut models: HashMap<String, scoreflow::Model> = HashMap::new();
    let mut failures = Vec::new();
    for case in &cases() {
        let model = models
            .entry(case.model().to_string())
            .or_insert_with(|| load_model(case.model()));
        let out = model
            .sample(&case.request())
            .unwrap_or_else(|e| panic!("{}: {e}", case.name));
        let err = max_abs_diff(&out.x0, &case.expected["x0"].data);
        println!("{:<28} max |x0 - upstream| = {err:.3e}", case.name);
        if err > 1e-4 {
            failures.push(format!("{}: {err:.3e}", case.name));
        }
    }
    assert!(failures.is_empty(), "BESO cases above 1e-4: {failures:?}");

    let names = cd::cd_cases("");
    assert!(names.len() >= 40, "{} CleanDiffuser cases", names.len());
    cd::run_cases(&names);
}
