//! Kernels that read the subgroup size, at widths other than lavapipe's
//! 8: GPUs run 16 (Intel, Mali), 32 (NVIDIA, Apple) or 64 (AMD) lanes.
//! `LP_NATIVE_VECTOR_WIDTH=512` makes llvmpipe's subgroups 16 lanes wide
//! and `=128` 4 lanes, so this test runs itself again both ways in child
//! processes and checks every BESO case and every CleanDiffuser case
//! against upstream there. (`=1024` is no 32-lane check: llvmpipe
//! then reports 32 lanes but runs 16; README, "Subgroup width".) At
//! those widths the adapter gets the portable GEMM and LayerNorm's
//! subgroup kernel (its `i += subgroup_size` strides and
//! row-per-subgroup split), not the 8-lane-only variants. A width
//! equal to the native one is left out. Elsewhere (another adapter, or GL
//! via `SCOREFLOW_ADAPTER`) it says why on stderr and passes, unless
//! `SCOREFLOW_REQUIRE_SUBGROUP_WIDTHS` is set (`.ci/run` sets it).

mod common;
use common::*;
use scoreflow::gpu::kernels::LAYERNORM_SUBGROUP_VEC4;
use scoreflow::gpu::Kernel;
use std::process::Command;

const CHILD: &str = "SCOREFLOW_SUBGROUP_WIDTH_CHILD";
const NAME: &str = "golden_cases_at_4_and_16_lane_subgroups";
/// Set (by .ci/run): an adapter this test cannot use is a failure, not a skip.
const REQUIRE: &str = "SCOREFLOW_REQUIRE_SUBGROUP_WIDTHS";

#[test]
fn golden_cases_at_4_and_16_lane_subgroups() {
    let gpu = gpu();
    if let Some(lanes) = std::env::var_os(CHILD) {
        // The child: llvmpipe with vectors of `lanes` floats.
        let lanes: u32 = lanes.to_str().unwrap().parse().unwrap();
        assert_eq!(gpu.subgroups, Some((lanes, lanes)), "{}", gpu.adapter);
        assert!(gpu.has_variant(Kernel::LayerNorm, LAYERNORM_SUBGROUP_VEC4));
        check_beso_and_cd_cases();
        println!("checked at subgroups {:?}", gpu.subgroups);
        return;
    }
    let a = &gpu.adapter;
    let native = match gpu.subgroups {
        Some((w, max)) if w == max && a.name.contains("llvmpipe") && a.backend == "Vulkan" => w,
        _ => {
            let why = format!(
                "needs lavapipe (Vulkan) with subgroups of a fixed size, have {a}, subgroups {:?}",
                gpu.subgroups
            );
            // .ci/run sets this: there a skip is a failure.
            assert!(
                std::env::var_os(REQUIRE).is_none(),
                "{REQUIRE} is set: {why}"
            );
            eprintln!("subgroup_width skipped: {why}");
            return;
        }
    };
    let mut checked = Vec::new();
    for lanes in [16u32, 4].into_iter().filter(|&w| w != native) {
        let out = Command::new(std::env::current_exe().unwrap())
            .args(["--exact", NAME, "--nocapture", "--test-threads=1"])
            .env(CHILD, lanes.to_string())
            .env("LP_NATIVE_VECTOR_WIDTH", (32 * lanes).to_string())
            // The same adapter, with its variants (the child checks they are on).
            .env("SCOREFLOW_ADAPTER", a.index.to_string())
            .env_remove("SCOREFLOW_NO_VARIANTS")
            .output()
            .unwrap();
        let text = format!(
            "{}{}",
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        );
        assert!(out.status.success(), "the {lanes}-lane run failed:\n{text}");
        assert!(
            text.contains(&format!("checked at subgroups Some(({lanes}, {lanes}))")),
            "the {lanes}-lane child did not run the cases:\n{text}"
        );
        checked.push(lanes);
    }
    eprintln!("subgroup_width: golden cases passed at {checked:?} lanes (native {native})");
}
