//! Kernels that read the subgroup size, at a width other than lavapipe's
//! 8: GPUs run 16 (Intel), 32 (NVIDIA) or 64 (AMD) lanes.
//! `LP_NATIVE_VECTOR_WIDTH=512` makes llvmpipe's subgroups 16 lanes wide,
//! so this test runs itself again that way in a child process and checks
//! every BESO case and every CleanDiffuser case against upstream there. At
//! 16 lanes the adapter gets the portable GEMM and LayerNorm's subgroup
//! kernel (its `i += subgroup_size` strides and row-per-subgroup split),
//! not the 8-lane-only variants. Elsewhere (another adapter, or GL via
//! `SCOREFLOW_ADAPTER`) it says why and passes.

mod common;
use common::*;
use scoreflow::gpu::kernels::LAYERNORM_SUBGROUP_VEC4;
use scoreflow::gpu::Kernel;
use std::process::Command;

const CHILD: &str = "SCOREFLOW_SUBGROUP_WIDTH_CHILD";
const NAME: &str = "sixteen_lane_subgroups_match_upstream";

#[test]
fn sixteen_lane_subgroups_match_upstream() {
    let gpu = gpu();
    if std::env::var_os(CHILD).is_some() {
        // The child: llvmpipe at 512 bits.
        assert_eq!(gpu.subgroups, Some((16, 16)), "{}", gpu.adapter);
        assert!(gpu.has_variant(Kernel::LayerNorm, LAYERNORM_SUBGROUP_VEC4));
        let failures = beso_case_failures();
        assert!(failures.is_empty(), "BESO cases above 1e-4: {failures:?}");
        let names = cd::cd_cases("");
        assert!(names.len() >= 40, "{} CleanDiffuser cases", names.len());
        cd::run_cases(&names);
        println!("checked at subgroups {:?}", gpu.subgroups);
        return;
    }
    let a = &gpu.adapter;
    if !(a.name.contains("llvmpipe") && a.backend == "Vulkan") || gpu.subgroups != Some((8, 8)) {
        println!("skipped: needs lavapipe with 8-lane subgroups, have {a}");
        return;
    }
    let out = Command::new(std::env::current_exe().unwrap())
        .args(["--exact", NAME, "--nocapture", "--test-threads=1"])
        .env(CHILD, "1")
        .env("LP_NATIVE_VECTOR_WIDTH", "512")
        .output()
        .unwrap();
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(out.status.success(), "the 16-lane run failed:\n{text}");
    assert!(
        text.contains("checked at subgroups Some((16, 16))"),
        "the child did not run the cases:\n{text}"
    );
}
