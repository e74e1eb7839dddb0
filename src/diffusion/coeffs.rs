//! Host-side scalar math of the samplers, in f32 and in upstream torch's operation order, so
//! that the per-step coefficients a GPU kernel receives are the ones upstream computed.
//!
//! Upstream keeps each sigma as a 0-d float32 tensor, so `log`, `exp`, `expm1`, `sqrt` and
//! `min` on it are f32 operations; a Python float meeting such a tensor is rounded to f32
//! first. torch's `scalar / tensor` is `reciprocal(tensor) * scalar`, `x ** 2` is `x * x` and
//! `x ** 0.5` is `sqrt(x)`.
//!
//! Transcendentals: torch's CPU `exp`, `log`, `expm1` and `sin` run through MKL VML (high
//! accuracy) or Sleef u10 kernels, and `tensor ** float` calls the f64 `pow` per element; all
//! of them are correctly rounded in practice (the CleanDiffuser fixtures found torch's f32
//! `exp` correctly rounded at every point). Rust's `f32::exp` & co. call the platform's f32
//! libm instead, which is not: on inputs we sampled glibc's `expm1f` was 1 ulp off for about
//! 6%, `logf` for 0.7% and `expf` for 0.06%, and other platforms differ again. So [`exp_cr`]
//! and friends compute in f64 and round once: correctly rounded but for about one input in
//! 2²⁸ (an f64 result within an f64 ulp of an f32 rounding tie).

/// The f64 a Python config most likely held for this f32: the shortest decimal that
/// round-trips it (`0.005f32` → `0.005`, not `0.004999999888241291`). Upstream computes some
/// constants (`math.log(sigma_min)`, `sigma_min ** (1 / rho)`) in f64 from such values.
pub fn as_python_float(x: f32) -> f64 {
    // f32's Display is the shortest round-trip representation; it always parses.
    x.to_string().parse().unwrap_or(f64::from(x))
}

/// f32 `exp`, correctly rounded (see the module notes).
pub fn exp_cr(x: f32) -> f32 {
    f64::from(x).exp() as f32
}

/// f32 natural log, correctly rounded; ln 0 = −inf.
pub fn ln_cr(x: f32) -> f32 {
    f64::from(x).ln() as f32
}

/// f32 `expm1`, correctly rounded; expm1(−inf) = −1.
pub fn expm1_cr(x: f32) -> f32 {
    f64::from(x).exp_m1() as f32
}

/// f32 `sin`, correctly rounded.
pub fn sin_cr(x: f32) -> f32 {
    f64::from(x).sin() as f32
}

/// `tensor ** exponent` for a Python-float exponent, as torch's CPU kernel computes it: a few
/// exponents become exact operations (copy, square, cube, sqrt, reciprocals) and every other
/// one is the f64 `pow` rounded to f32.
pub fn pow_scalar(x: f32, exponent: f64) -> f32 {
    match exponent {
        1.0 => x,
        2.0 => x * x,
        3.0 => x * x * x,
        0.5 => x.sqrt(),
        -0.5 => 1.0 / x.sqrt(),
        -1.0 => 1.0 / x,
        -2.0 => 1.0 / (x * x),
        _ => f64::from(x).powf(exponent) as f32,
    }
}

/// `t_fn(σ) = −ln σ` (`sigma.log().neg()`); +inf at σ = 0.
pub fn t_fn(sigma: f32) -> f32 {
    -ln_cr(sigma)
}

/// `σ_fn(t) = exp(−t)` (`t.neg().exp()`). Note `σ_fn(t_fn(σ))` need not equal σ exactly.
pub fn sigma_fn(t: f32) -> f32 {
    exp_cr(-t)
}

/// `torch.lerp(start, end, weight)`: `start + w·(end − start)` only for |w| < 0.5, otherwise
/// `end − (end − start)·(1 − w)`. At w = 0.5 (dpm_2's midpoint) the product is exact, so the
/// result is also immune to torch's vectorised FMA variant.
pub fn lerp(start: f32, end: f32, weight: f32) -> f32 {
    if weight.abs() < 0.5 {
        start + weight * (end - start)
    } else {
        end - (end - start) * (1.0 - weight)
    }
}

/// `get_ancestral_step(σ_from, σ_to, eta)` → `(σ_down, σ_up)`, computed literally:
/// `σ_up = min(σ_to, eta·sqrt(σ_to²·(σ_from² − σ_to²)/σ_from²))`, `σ_down = sqrt(σ_to² − σ_up²)`.
/// The cancellation in σ_down is upstream's (e.g. 4.9774124e-5 where the exact value is
/// 4.9751e-5); do not replace it by σ_to²/σ_from. eta = 0 gives `(σ_to, 0)`.
pub fn get_ancestral_step(sigma_from: f32, sigma_to: f32, eta: f32) -> (f32, f32) {
    if eta == 0.0 {
        return (sigma_to, 0.0);
    }
    let (from2, to2) = (sigma_from * sigma_from, sigma_to * sigma_to);
    let candidate = eta * (to2 * (from2 - to2) / from2).sqrt();
    // Python's min(a, b) keeps a unless b < a.
    let sigma_up = if candidate < sigma_to {
        candidate
    } else {
        sigma_to
    };
    let sigma_down = (to2 - sigma_up * sigma_up).sqrt();
    (sigma_down, sigma_up)
}

/// The Karras et al. preconditioner scalings of `GCDenoiser.get_scalings`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Precond {
    pub c_skip: f32,
    pub c_out: f32,
    pub c_in: f32,
}

/// `c_skip = σd²/(σ² + σd²)`, `c_out = σ·σd/sqrt(σ² + σd²)`, `c_in = 1/sqrt(σ² + σd²)`, where
/// σd² is squared in f64 (a Python float) and both `scalar / tensor` divisions are torch's
/// `reciprocal(tensor)·scalar`. With σd = 0.5 that equals a direct division; not in general.
pub fn karras_precond(sigma: f32, sigma_data: f32) -> Precond {
    let sd = as_python_float(sigma_data);
    let sd2 = (sd * sd) as f32;
    let denom = sigma * sigma + sd2;
    let root = denom.sqrt();
    Precond {
        c_skip: (1.0 / denom) * sd2,
        c_out: sigma * sd as f32 / root,
        c_in: 1.0 / root,
    }
}

/// One DDIM / DPM-Solver-1 step from σ to σ_next: `(ratio, expm1(−h))` with the update
/// `x ← ratio·x − expm1(−h)·D`, where `ratio = σ_fn(t')/σ_fn(t)` and `h = t' − t`.
/// The same pair serves dpmpp_2m's and dpmpp_2s's full steps. σ_next = 0 (upstream: t' = +inf)
/// gives `(0, −1)` exactly, i.e. x = D; it is special-cased so no inf is involved.
pub fn ddim_coeffs(sigma: f32, sigma_next: f32) -> (f32, f32) {
    if sigma_next == 0.0 {
        return (0.0, -1.0);
    }
    let (t, t_next) = (t_fn(sigma), t_fn(sigma_next));
    let h = t_next - t;
    (sigma_fn(t_next) / sigma_fn(t), expm1_cr(-h))
}

/// dpmpp_2s's half step (r = 1/2) from σ toward σ_next (> 0): `(σ_s, ratio, expm1(−h/2))`
/// with `s = t + h/2`, `x₂ = ratio·x − expm1(−h/2)·D` and the model evaluated at `σ_s = σ_fn(s)`.
pub fn dpmpp_2s_half_step(sigma: f32, sigma_next: f32) -> (f32, f32, f32) {
    let (t, t_next) = (t_fn(sigma), t_fn(sigma_next));
    let h = t_next - t;
    let s = t + 0.5 * h;
    let sigma_s = sigma_fn(s);
    (sigma_s, sigma_s / sigma_fn(t), expm1_cr(-h * 0.5))
}

/// dpm_2's midpoint `exp(lerp(ln σ̂, ln σ_next, 0.5))`.
pub fn dpm2_sigma_mid(sigma_hat: f32, sigma_next: f32) -> f32 {
    exp_cr(lerp(ln_cr(sigma_hat), ln_cr(sigma_next), 0.5))
}

/// dpmpp_2m's second-order correction at step i (σ_prev = σ_{i−1}, σ = σ_i, σ_next = σ_{i+1}):
/// `r = (t − t_fn(σ_prev))/h` and `D' = w_denoised·D − w_old·D_old`, with
/// `w_old = 1/(2r)` (torch's `reciprocal(2r)·1`) and `w_denoised = 1 + w_old`.
/// Use it for i ≥ 1 with σ_next > 0, together with [`ddim_coeffs`] for the step itself.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Dpmpp2m {
    pub r: f32,
    pub w_denoised: f32,
    pub w_old: f32,
}

pub fn dpmpp_2m_weights(sigma_prev: f32, sigma: f32, sigma_next: f32) -> Dpmpp2m {
    let t = t_fn(sigma);
    let h = t_fn(sigma_next) - t;
    let r = (t - t_fn(sigma_prev)) / h;
    let w_old = 1.0 / (2.0 * r);
    Dpmpp2m {
        r,
        w_denoised: 1.0 + w_old,
        w_old,
    }
}

/// `linear_multistep_coeff(order, t, i, j)`: ∫_{t[i]}^{t[i+1]} ∏_{k≠j} (τ − t[i−k])/(t[i−j] − t[i−k]) dτ,
/// the weight of the derivative from j steps back. Upstream integrates with scipy `quad` on
/// f64 copies of the f32 sigmas; the integrand is a polynomial of degree ≤ 3, so two-point
/// Gauss–Legendre in f64 is exact to rounding, and the result is rounded to f32 as upstream
/// does when it multiplies a tensor.
///
/// # Panics
/// If `order` is 0 or above 4, `j >= order`, `order − 1 > i` (upstream raises there too), or
/// `t` has no index `i + 1`.
pub fn lms_coefficient(order: usize, t: &[f32], i: usize, j: usize) -> f32 {
    assert!(
        (1..=4).contains(&order) && j < order && order - 1 <= i && i + 1 < t.len(),
        "lms_coefficient: order {order}, j {j}, step {i} with {} sigmas",
        t.len()
    );
    let t = |k: usize| f64::from(t[k]);
    let basis = |tau: f64| {
        (0..order)
            .filter(|&k| k != j)
            .map(|k| (tau - t(i - k)) / (t(i - j) - t(i - k)))
            .product::<f64>()
    };
    let (a, b) = (t(i), t(i + 1));
    let (mid, half) = ((a + b) / 2.0, (b - a) / 2.0);
    let offset = half / 3.0_f64.sqrt();
    (half * (basis(mid - offset) + basis(mid + offset))) as f32
}

#[cfg(test)]
// Reference values are quoted as upstream printed them.
#[allow(clippy::excessive_precision)]
mod tests {
    use super::*;

    #[test]
    fn euler_ancestral_reference() {
        // beso.md §5, sigmas [1, 0.5025, 0.005, 0].
        assert_eq!(
            get_ancestral_step(1.0, 0.5025, 1.0),
            (0.252_506_29, 0.434_450_03)
        );
        assert_eq!(
            get_ancestral_step(0.5025, 0.005, 1.0),
            (4.977_412_4e-5, 0.004_999_752_2)
        );
        assert_eq!(get_ancestral_step(0.005, 0.0, 1.0), (0.0, 0.0));
        assert_eq!(get_ancestral_step(1.0, 0.5, 0.0), (0.5, 0.0));
    }

    #[test]
    fn ddim_reference() {
        // beso.md §5, sigmas [1, 0.55, 0.1, 0].
        assert_eq!(ddim_coeffs(1.0, 0.55), (0.550_000_01, -0.449_999_99));
        assert_eq!(ddim_coeffs(0.55, 0.1), (0.181_818_17, -0.818_181_81));
        let last = ddim_coeffs(0.1, 0.0);
        assert_eq!(last, (0.0, -1.0));
        assert!(last.0.is_sign_positive());
    }

    #[test]
    fn ddim_special_case_matches_ieee() {
        // The σ_next = 0 special case is what the literal inf arithmetic would give.
        let t_next = t_fn(0.0);
        assert_eq!(t_next, f32::INFINITY);
        assert_eq!(sigma_fn(t_next) / sigma_fn(t_fn(0.1)), 0.0);
        assert_eq!(expm1_cr(-(t_next - t_fn(0.1))), -1.0);
    }

    #[test]
    fn lerp_branches() {
        assert_eq!(lerp(1.0, 3.0, 0.25), 1.5);
        assert_eq!(lerp(1.0, 3.0, 0.5), 2.0);
        assert_eq!(lerp(1.0, 3.0, 1.0), 3.0);
        // The large-weight branch is anchored at `end`.
        let (a, b) = (0.1_f32, 0.7_f32);
        assert_eq!(lerp(a, b, 0.75), b - (b - a) * 0.25);
    }

    #[test]
    fn precond_at_sigma_data_half() {
        let p = karras_precond(1.0, 0.5);
        assert_eq!(p.c_skip, 0.25 / 1.25);
        assert_eq!(p.c_in, 1.0 / 1.25_f32.sqrt());
        assert_eq!(p.c_out, 0.5 / 1.25_f32.sqrt());
        // For σd = 0.5 the reciprocal rule is bit-identical to direct division.
        for sigma in [0.005_f32, 0.0707, 0.3, 0.5025, 0.9, 80.0] {
            let denom = sigma * sigma + 0.25;
            assert_eq!(karras_precond(sigma, 0.5).c_skip, 0.25 / denom);
        }
    }

    #[test]
    fn dpmpp_2m_uniform_log_steps() {
        // Equal steps in log σ give r = 1: D' = 1.5·D − 0.5·D_old.
        let w = dpmpp_2m_weights(1.0, 0.25, 0.0625);
        assert_eq!((w.r, w.w_denoised, w.w_old), (1.0, 1.5, 0.5));
    }

    #[test]
    fn lms_first_order_is_euler_step() {
        let t = [1.0_f32, 0.5, 0.1, 0.0];
        assert_eq!(lms_coefficient(1, &t, 0, 0), -0.5);
        // Each order's coefficients sum to the step length (the basis sums to 1).
        for (order, i) in [(2, 1), (3, 2)] {
            let sum: f64 = (0..order)
                .map(|j| f64::from(lms_coefficient(order, &t, i, j)))
                .sum();
            assert!((sum - f64::from(t[i + 1] - t[i])).abs() < 1e-7, "{sum}");
        }
    }

    #[test]
    fn lms_second_order_closed_form() {
        // order 2, j = 0: ∫ (τ − t0)/(t1 − t0) dτ over [t1, t2] = (t2 − t1)(t1 + t2 − 2 t0)/(2 (t1 − t0)).
        let t = [1.0_f32, 0.5, 0.1, 0.0];
        let (t0, t1, t2) = (1.0_f64, 0.5_f64, f64::from(0.1_f32));
        let exact = (t2 - t1) * (t1 + t2 - 2.0 * t0) / (2.0 * (t1 - t0));
        assert_eq!(lms_coefficient(2, &t, 1, 0), exact as f32);
    }

    #[test]
    fn python_float_recovery() {
        assert_eq!(as_python_float(0.005), 0.005);
        assert_eq!(as_python_float(1.0), 1.0);
        assert_eq!(as_python_float(7.0), 7.0);
        assert_eq!(as_python_float(1e-30) as f32, 1e-30);
    }
}
