//! CleanDiffuser PearceMlp with PearceObsCondition (DiffusionBC) against the
//! golden data of the upstream PyTorch code (../shared/fixtures/cleandiffuser):
//! every recorded network evaluation and the full legacy `DDPM.sample`, and
//! `DDPM.sample_x` with 3 extra noise-free steps at t = 0 (the engine's
//! Diffusion-X count for legacy DDPM), with the recorded noise.

mod common;
use common::cd::{cd_cases, run_cases};

#[test]
fn diffusion_bc_pearce_cases_match_upstream() {
    let names = cd_cases("dbc_pearce_small_");
    assert_eq!(names.len(), 3, "{names:?}");
    run_cases(&names);
}
