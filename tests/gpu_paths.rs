//! The kernels a discrete GPU runs ([`scoreflow::Gpu::gpu_paths`]: the
//! workgroup-memory GEMM tiles, with the U-Net convolution rules they imply,
//! and only the variants 32-lane subgroups qualify for), end to end on this
//! adapter against upstream: every BESO case, every CleanDiffuser case
//! (MLPs, DiT1d, ChiUNet1d, PearceMlp, ... through each process and solver)
//! and the Decision Diffuser chains.
//! A CPU adapter picks other kernels, so without this the GPU paths would
//! first run on a GPU. `SCOREFLOW_GPU_PATHS=1 cargo test --release` runs the
//! whole suite this way (slowly: the tiles' barriers are dear on llvmpipe).

mod common;
use common::*;
use scoreflow::dd::DdRequest;
use scoreflow::gpu::gemm::LinearFamily;
use scoreflow::gpu::kernels::{ATTENTION_SG8, CONV1D_SG8, LAYERNORM_SUBGROUP_VEC4};
use scoreflow::gpu::Kernel;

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

    check_beso_and_cd_cases();

    let mut failures = Vec::new();

    for name in [
        "tiny_sample_cfg_w1p2",
        "odd_sample_cfg_w1p2",
        "odd_sample_cond_w1",
    ] {
        let case = dd::load_case(name);
        let m = dd::model(case.json["model"].as_str().unwrap());
        let out = m
            .sample(&DdRequest {
                cond_obs: &case.input["cond_obs"].data,
                returns: &case.input["returns"].data,
                batch: case.input["cond_obs"].shape[0],
                guidance: Some(case.json["condition_guidance_w"].as_f64().unwrap() as f32),
                x_noise: Some(&case.input["x_noise"].data),
                step_noise: Some(&case.input["step_noise"].data),
                seed: 0,
                return_chain: false,
            })
            .unwrap();
        let err = case.check("samples", &out.samples, &mut failures);
        let act = case.check("action", &out.actions, &mut failures);
        println!("{name:<22} samples {err:.2e} action {act:.2e}");
    }
    assert!(
        failures.is_empty(),
        "Decision Diffuser above tolerance: {failures:?}"
    );
}
