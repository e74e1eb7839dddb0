//! CleanDiffuser ChiUNet1d (DiffusionPolicy's U-Net) against the golden data
//! of the upstream PyTorch code (../shared/fixtures/cleandiffuser): every
//! recorded network evaluation and the full sampling call with the recorded
//! noise, through legacy `DDPM` and through `DiscreteDiffusionSDE` (DDIM, and
//! at temperature 0.5).

mod common;
use common::cd::{cd_cases, run_cases};

#[test]
fn diffusion_policy_chiunet_cases_match_upstream() {
    let names = cd_cases("dp_chiunet_small_");
    assert_eq!(names.len(), 3, "{names:?}");
    run_cases(&names);
}
