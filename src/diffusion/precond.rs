//! Karras et al. (2022) preconditioning as BESO's `GCDenoiser` computes it:
//! D(x, sigma) = F(x * c_in, sigma) * c_out + x * c_skip.

#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Precond {
    pub c_skip: f32,
    pub c_out: f32,
    pub c_in: f32,
}

/// f32 throughout, in torch's order: `scalar / tensor` is
/// `reciprocal(tensor) * scalar`, `x ** 0.5` is sqrt.
pub fn karras(sigma: f32, sigma_data: f32) -> Precond {
    let sd2 = sigma_data * sigma_data;
    let denom = sigma * sigma + sd2;
    Precond {
        c_skip: (1.0 / denom) * sd2,
        c_out: sigma * sigma_data / denom.sqrt(),
        c_in: 1.0 / denom.sqrt(),
    }
}
