//! Noise schedules, reproducing upstream BESO (`gc_sampling.py`, itself adapted from
//! k-diffusion) bit for bit in f32.
//!
//! Upstream builds every schedule as a float32 torch CPU tensor, so the arithmetic
//! here follows torch's rules rather than the textbook formulas:
//! - Python-float constants (`math.log(sigma_max)`, `sigma_min ** (1 / rho)`, `19.9`, ...)
//!   are computed in f64 and rounded to f32 where they meet a tensor;
//! - `torch.linspace` in f32 fills the first half forwards from `start` and the second half
//!   backwards from `end` (see [`linspace`]);
//! - `t ** 2` is `t * t` and `** 0.5` is `sqrt`; other exponents use the f64 `pow`
//!   ([`pow_scalar`]), as torch's scalar loop does;
//! - `exp`, `log` and `sin` are correctly rounded ([`exp_cr`] and friends), which models
//!   torch's MKL/Sleef kernels better than the platform's f32 libm does.
//!
//! Those kernels are specified to 1 ulp, not to correct rounding, and torch's `pow` switches
//! to Sleef's `powf` for the leading multiple of 16 elements once a tensor has 16 or more, so
//! an isolated 1-ulp difference from a given torch build remains possible for long schedules
//! (n >= 16), which the fixtures (n <= 8) do not cover.
//!
//! Every schedule returns `n` values followed by a single trailing 0.

use std::{fmt, str::FromStr};

use crate::diffusion::coeffs::{as_python_float, exp_cr, pow_scalar, sin_cr};
use crate::{Error, Result};

/// The most sampling steps [`sigmas`] accepts: far beyond any use, and small enough that a
/// typo cannot allocate gigabytes.
pub const MAX_STEPS: usize = 10_000;

/// A noise schedule, named as upstream's `noise_scheduler` strings.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Schedule {
    /// `exp(linspace(ln σmax, ln σmin, n))`; upstream BESO's default.
    Exponential,
    /// Karras et al. (2022): `(σmax^(1/ρ) + ramp·(σmin^(1/ρ) − σmax^(1/ρ)))^ρ`.
    Karras,
    /// `linspace(σmax, σmin, n)`.
    Linear,
    /// k-diffusion's polynomial in log σ: `exp(linspace(1, 0, n)^ρ·(ln σmax − ln σmin) + ln σmin)`.
    /// BESO's agent does not offer it, but `gc_sampling.py` defines it.
    PolyExponential,
    /// Continuous VP with k-diffusion's defaults (β_d 19.9, β_min 0.1, ε_s 1e-3).
    /// Ignores σmin and σmax, as upstream does.
    Vp,
    /// Upstream's VE schedule, bug included: its last value falls below σmin.
    Ve,
    /// Improved DDPM's discrete sigmas (M = 1000), restricted to [σmin, σmax].
    Iddpm,
    /// **Betas, not sigmas**: the cosine β schedule (Nichol & Dhariwal), flipped to decrease.
    /// Upstream offers it as a schedule although feeding it to a sigma sampler is meaningless.
    /// Ignores σmin and σmax.
    CosineBeta,
}

impl Schedule {
    /// Whether the schedule reads `sigma_min` / `sigma_max` (`"sigma"`) or
    /// `"rho"`; every schedule validates all three.
    pub fn uses(self, what: &str) -> bool {
        match what {
            "rho" => matches!(self, Schedule::Karras | Schedule::PolyExponential),
            "sigma" => !matches!(self, Schedule::Vp | Schedule::CosineBeta),
            _ => false,
        }
    }

    pub const ALL: [Schedule; 8] = [
        Schedule::Exponential,
        Schedule::Karras,
        Schedule::Linear,
        Schedule::PolyExponential,
        Schedule::Vp,
        Schedule::Ve,
        Schedule::Iddpm,
        Schedule::CosineBeta,
    ];

    /// The upstream name.
    pub fn name(self) -> &'static str {
        match self {
            Schedule::Exponential => "exponential",
            Schedule::Karras => "karras",
            Schedule::Linear => "linear",
            Schedule::PolyExponential => "polyexponential",
            Schedule::Vp => "vp",
            Schedule::Ve => "ve",
            Schedule::Iddpm => "iddpm",
            Schedule::CosineBeta => "cosine_beta",
        }
    }

    /// The fewest steps the schedule is defined for: `ve` and `iddpm` divide
    /// by `steps − 1` upstream (`get_sigmas_ve(1, ..)` is `[nan, 0]`,
    /// `get_iddpm_sigmas(1, ..)` raises ZeroDivisionError), so they need 2.
    pub fn min_steps(self) -> usize {
        match self {
            Schedule::Ve | Schedule::Iddpm => 2,
            _ => 1,
        }
    }

    /// Whether [`sigmas`] returns noise levels; false for [`Schedule::CosineBeta`]'s betas.
    pub fn yields_sigmas(self) -> bool {
        self != Schedule::CosineBeta
    }
}

impl fmt::Display for Schedule {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Schedule {
    type Err = Error;

    fn from_str(s: &str) -> Result<Self> {
        Schedule::ALL
            .into_iter()
            .find(|schedule| schedule.name() == s)
            .ok_or_else(|| Error::UnknownSchedule {
                found: s.to_string(),
                expected: Schedule::ALL.map(Schedule::name).join(", "),
            })
    }
}

/// `torch.linspace(start, end, n)` in f32 on the CPU: `step = (end − start)/(n − 1)`, index
/// `k < n/2` is `start + step·k` and every other index is `end − step·(n − 1 − k)`, so both
/// endpoints are exact. `n = 1` gives `[start]`, as torch does (no division by zero);
/// `n = 0` gives nothing.
///
/// The multiply-adds are **fused**: torch's x86 kernel is compiled for AVX2 with FMA
/// contraction, and the CleanDiffuser fixtures' f32 `schedule_t` (torch.linspace with a
/// non-zero start) match only the fused form. BESO's fixtures cannot tell the two apart.
/// A torch build running its non-FMA kernel would differ by an ulp at some indices.
pub fn linspace(start: f32, end: f32, n: usize) -> Vec<f32> {
    match n {
        0 => return Vec::new(),
        1 => return vec![start],
        _ => {}
    }
    let step = (end - start) / (n - 1) as f32;
    (0..n)
        .map(|k| {
            if k < n / 2 {
                step.mul_add(k as f32, start)
            } else {
                (-step).mul_add((n - 1 - k) as f32, end)
            }
        })
        .collect()
}

/// `n` values of `schedule` and a trailing 0 (n + 1 in all), bit-identical to upstream.
///
/// `sigma_min`, `sigma_max` and `rho` are Python floats upstream; each is widened to f64 as
/// the shortest decimal that round-trips the f32 (`0.005f32` → `0.005`), which is the value
/// a config file holds, before the f64 parts of a formula use it. `rho` is used by
/// [`Schedule::Karras`] (BESO's agent default 5, k-diffusion's 7) and
/// [`Schedule::PolyExponential`] (k-diffusion's default 1); the other schedules ignore it,
/// and [`Schedule::Vp`] and [`Schedule::CosineBeta`] ignore the sigma bounds, but all
/// arguments are validated the same way for every schedule.
///
/// `n = 1`: upstream divides by `n − 1` in `ve` (giving NaN) and `iddpm` (raising
/// `ZeroDivisionError`), so both are an error naming [`Schedule::min_steps`]; every other
/// schedule follows `linspace`'s `[start]`, as upstream's does.
pub fn sigmas(
    schedule: Schedule,
    n: usize,
    sigma_min: f32,
    sigma_max: f32,
    rho: f32,
) -> Result<Vec<f32>> {
    validate(n, sigma_min, sigma_max, rho)?;
    if n < schedule.min_steps() {
        return Err(Error::option(
            "steps",
            format!(
                "the {} schedule needs at least {} steps (upstream divides by steps - 1), got {n}",
                schedule.name(),
                schedule.min_steps()
            ),
        ));
    }
    let (smin, smax, rho) = (
        as_python_float(sigma_min),
        as_python_float(sigma_max),
        as_python_float(rho),
    );
    let mut out = match schedule {
        Schedule::Exponential => linspace(smax.ln() as f32, smin.ln() as f32, n)
            .into_iter()
            .map(exp_cr)
            .collect(),
        Schedule::Karras => {
            let min_inv_rho = smin.powf(1.0 / rho);
            let max_inv_rho = smax.powf(1.0 / rho);
            let span = (min_inv_rho - max_inv_rho) as f32;
            linspace(0.0, 1.0, n)
                .into_iter()
                .map(|ramp| pow_scalar(max_inv_rho as f32 + ramp * span, rho))
                .collect()
        }
        Schedule::Linear => linspace(sigma_max, sigma_min, n),
        Schedule::PolyExponential => {
            let span = (smax.ln() - smin.ln()) as f32;
            let offset = smin.ln() as f32;
            linspace(1.0, 0.0, n)
                .into_iter()
                .map(|ramp| exp_cr(pow_scalar(ramp, rho) * span + offset))
                .collect()
        }
        Schedule::Vp => {
            let (beta_d, beta_min) = (19.9_f64 as f32, 0.1_f64 as f32);
            linspace(1.0, 1e-3_f64 as f32, n)
                .into_iter()
                .map(|t| (exp_cr(beta_d * (t * t) / 2.0 + beta_min * t) - 1.0).sqrt())
                .collect()
        }
        Schedule::Ve => {
            // Upstream: t = linspace(0, n + 1, n) (meant: 0..n-1), so t/(n − 1) overshoots 1.
            // `float ** tensor` is torch's tensor-tensor pow, whose scalar path is the f32
            // `powf` of the platform (glibc's here, as in upstream's Linux runs).
            let ratio = (smin * smin / (smax * smax)) as f32;
            let scale = (smax * smax) as f32;
            linspace(0.0, (n + 1) as f32, n)
                .into_iter()
                // n >= 2 (min_steps).
                .map(|t| (scale * ratio.powf(t / (n - 1) as f32)).sqrt())
                .collect()
        }
        Schedule::Iddpm => iddpm(n, smin, smax)?,
        Schedule::CosineBeta => cosine_betas(n),
    };
    // The network is evaluated at every sigma but the appended 0: one that
    // underflowed to 0 (karras at a tiny rho) or whose square overflows f32
    // (the preconditioning's sigma^2 + sigma_data^2) would make it NaN.
    if let Some((i, s)) = out
        .iter()
        .enumerate()
        .find(|(_, &s)| !(s > 0.0 && (s * s).is_finite()))
    {
        return Err(Error::option(
            "schedule",
            format!(
                "{} with sigma_min {sigma_min}, sigma_max {sigma_max}, rho {rho} and {n} steps \
                 gives sigma {s} at step {i}: expected every sigma positive with a finite \
                 square in f32 (raise rho or sigma_min, or lower sigma_max)",
                schedule.name()
            ),
        ));
    }
    out.push(0.0);
    Ok(out)
}

fn validate(n: usize, sigma_min: f32, sigma_max: f32, rho: f32) -> Result<()> {
    if !(1..=MAX_STEPS).contains(&n) {
        return Err(Error::option(
            "steps",
            format!("must be between 1 and {MAX_STEPS}, got {n}"),
        ));
    }
    for (name, value) in [
        ("sigma_min", sigma_min),
        ("sigma_max", sigma_max),
        ("rho", rho),
    ] {
        if !(value.is_finite() && value > 0.0) {
            return Err(Error::option(
                name,
                format!("must be finite and positive, got {value}"),
            ));
        }
    }
    if sigma_min >= sigma_max {
        return Err(Error::option(
            "sigma_min",
            format!("must be below sigma_max ({sigma_max}), got {sigma_min}"),
        ));
    }
    Ok(())
}

/// iDDPM sigmas (Karras et al. 2022, appendix C.3.4). The recursion runs in f64, but ᾱ(j) is
/// evaluated in **f32** upstream because `j` is an integer tensor and a Python float times an
/// integer tensor makes a float32 tensor; the f32 ratio is then promoted back to f64.
fn iddpm(n: usize, smin: f64, smax: f64) -> Result<Vec<f32>> {
    const M: usize = 1000;
    const C1: f64 = 0.001;
    const C2: f64 = 0.008;
    let alpha_bar = |j: usize| {
        let x = (0.5 * std::f64::consts::PI) as f32 * j as f32 / M as f32 / (C2 + 1.0) as f32;
        let s = sin_cr(x);
        s * s
    };
    let mut u = vec![0.0_f64; M + 1];
    for j in (1..=M).rev() {
        let ratio = (alpha_bar(j - 1) / alpha_bar(j)).max(C1 as f32);
        u[j - 1] = ((u[j] * u[j] + 1.0) / f64::from(ratio) - 1.0).sqrt();
    }
    // u decreases with j, so the filtered list is already in sampling order.
    let kept: Vec<f64> = u.into_iter().filter(|&v| v >= smin && v <= smax).collect();
    if kept.is_empty() {
        return Err(Error::option(
            "sigma_min",
            format!("no iDDPM sigma lies in [{smin}, {smax}]; widen the range"),
        ));
    }
    // n >= 2 (min_steps).
    let stride = (kept.len() - 1) as f64 / (n - 1) as f64;
    // torch.round rounds half to even.
    Ok((0..n)
        .map(|k| kept[(stride * k as f64).round_ties_even() as usize] as f32)
        .collect())
}

/// Upstream `cosine_beta_schedule` in f64 (numpy), cast to f32: n betas, largest first.
/// Note `np.linspace(0, n + 1, n + 1)`, whose spacing is (n + 1)/n rather than 1.
fn cosine_betas(n: usize) -> Vec<f32> {
    const S: f64 = 0.008;
    let steps = (n + 1) as f64;
    let spacing = steps / n as f64;
    let alpha_bar: Vec<f64> = (0..=n)
        .map(|k| {
            // numpy's linspace sets the last point to `stop` exactly.
            let x = if k == n { steps } else { k as f64 * spacing };
            let c = ((x / steps + S) / (1.0 + S) * std::f64::consts::PI * 0.5).cos();
            c * c
        })
        .collect();
    let a0 = alpha_bar[0];
    let normed: Vec<f64> = alpha_bar.iter().map(|a| a / a0).collect();
    normed
        .windows(2)
        .map(|w| (1.0 - w[1] / w[0]).clamp(0.0, 0.999) as f32)
        .rev()
        .collect()
}

#[cfg(test)]
// Reference values are quoted as upstream printed them.
#[allow(clippy::excessive_precision)]
mod tests {
    use super::*;

    #[test]
    fn names_round_trip() {
        for schedule in Schedule::ALL {
            assert_eq!(schedule.name().parse::<Schedule>().unwrap(), schedule);
        }
        let err = "cosine".parse::<Schedule>().unwrap_err().to_string();
        assert!(
            err.contains("\"cosine\"") && err.ends_with("iddpm, cosine_beta"),
            "{err}"
        );
    }

    #[test]
    fn linspace_matches_torch() {
        assert_eq!(linspace(2.0, 5.0, 1), [2.0]);
        assert_eq!(linspace(1.0, 0.005, 3), [1.0, 0.5025, 0.005]);
        // pytorch/pytorch#94809: torch's CPU linspace(-0.5, 0.5, 11)[5] is -7.4506e-9, the
        // fused `end - step*5`; unfused it would be 0.
        let v = linspace(-0.5, 0.5, 11);
        assert_eq!((v[0], v[5], v[10]), (-0.5, -7.450_580_6e-9, 0.5));
    }

    #[test]
    fn reference_values_n3() {
        let s = |sch, smin| sigmas(sch, 3, smin, 1.0, 7.0).unwrap();
        assert_eq!(s(Schedule::Linear, 0.005), [1.0, 0.502_5, 0.005, 0.0]);
        assert_eq!(s(Schedule::Linear, 0.1), [1.0, 0.550_000_01, 0.1, 0.0]);
        assert_eq!(s(Schedule::Linear, 0.05), [1.0, 0.524_999_98, 0.05, 0.0]);
        assert_eq!(
            s(Schedule::Exponential, 0.005),
            [1.0, 0.070_710_674, 0.004_999_999_9, 0.0]
        );
        assert_eq!(
            s(Schedule::Exponential, 0.05),
            [1.0, 0.223_606_8, 0.049_999_997, 0.0]
        );
    }
}
