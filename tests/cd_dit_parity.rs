//! CleanDiffuser DiT1d models (Decision Diffuser planners, DiffusionPolicy)
//! against the golden data of the upstream PyTorch code
//! (../shared/fixtures/cleandiffuser): the continuous schedule, every
//! recorded network evaluation (both CFG halves), and the full
//! `Discrete/ContinuousDiffusionSDE.sample` and `ContinuousRectifiedFlow.sample`
//! with the recorded noise.

mod common;
use common::cd::{cd_cases, run_cases as run};

#[test]
fn decision_diffuser_dit_cases_match_upstream() {
    let mut names = cd_cases("dd_small_");
    names.extend(cd_cases("dd_cosine_small_"));
    run(&names);
}

#[test]
fn diffusion_policy_dit_through_discrete_sde_matches_upstream() {
    run(&["dp_dit_small_sde_ddim4".to_string()]);
}

#[test]
fn diffusion_policy_dit_through_legacy_ddpm_matches_upstream() {
    run(&["dp_dit_small_ddpm8".to_string()]);
}

#[test]
fn diffusion_policy_dit_through_legacy_edm_matches_upstream() {
    run(&cd_cases("edm_dit_small_"));
}

#[test]
fn diffuserlite_rectified_flow_cases_match_upstream() {
    run(&cd_cases("rf_dit_small_"));
}
