//! The samplers of upstream BESO (`gc_sampling.py`, after k-diffusion), each
//! a short function whose lines follow its paper's update. They record a
//! [`Program`]; every scalar is computed here in f32, in upstream's order.

use super::coeffs::{
    exp_cr, expm1_cr, get_ancestral_step, lerp, lms_coefficient, ln_cr, sigma_fn, t_fn,
};
use super::program::{Program, Slot, X};
use crate::error::{Error, Result};

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Sampler {
    Ddim,
    Euler,
    EulerAncestral,
    Heun,
    Dpm2,
    Dpm2Ancestral,
    Dpmpp2s,
    Dpmpp2sAncestral,
    Dpmpp2m,
    Lms,
    DpmppSde,
    Dpmpp2mSde,
}

pub struct SamplerInfo {
    pub sampler: Sampler,
    pub name: &'static str,
    /// Other names upstream dispatches to the same function.
    pub aliases: &'static [&'static str],
    /// Network evaluations per step (the last step may use fewer).
    pub evals_per_step: usize,
    /// Standard-normal draws per step (rows of `step_noise` per step).
    pub draws_per_step: usize,
    pub stochastic: bool,
    pub paper: &'static str,
}

#[rustfmt::skip]
pub const SAMPLERS: &[SamplerInfo] = &[
    info(Sampler::Ddim, "ddim", &[], 1, 0, "Song et al. 2021, DDIM (as DPM-Solver-1)"),
    info(Sampler::Euler, "euler", &[], 1, 1, "Karras et al. 2022, Alg. 2 (Euler; noise only with s_churn)"),
    info(Sampler::EulerAncestral, "euler_ancestral", &[], 1, 1, "k-diffusion, ancestral Euler"),
    info(Sampler::Heun, "heun", &[], 2, 1, "Karras et al. 2022, Alg. 2 (noise only with s_churn)"),
    info(Sampler::Dpm2, "dpm_2", &["dpm"], 2, 1, "Karras et al. 2022, DPM-Solver-2 midpoint (noise only with s_churn)"),
    info(Sampler::Dpm2Ancestral, "dpm_2_ancestral", &["ancestral"], 2, 1, "k-diffusion, ancestral DPM-2"),
    info(Sampler::Dpmpp2s, "dpmpp_2s", &[], 2, 0, "Lu et al. 2022, DPM-Solver++(2S)"),
    info(Sampler::Dpmpp2sAncestral, "dpmpp_2s_ancestral", &[], 2, 1, "Lu et al. 2022, DPM-Solver++(2S) ancestral"),
    info(Sampler::Dpmpp2m, "dpmpp_2m", &[], 1, 0, "Lu et al. 2022, DPM-Solver++(2M)"),
    info(Sampler::Lms, "lms", &[], 1, 0, "Karras et al. 2022 / k-diffusion, linear multistep (order 4)"),
    info(Sampler::DpmppSde, "dpmpp_sde", &[], 2, 2, "Lu et al. 2022, DPM-Solver++ SDE (upstream BESO's `dpmpp_2m_sde` key)"),
    info(Sampler::Dpmpp2mSde, "dpmpp_2m_sde", &[], 1, 1, "Lu et al. 2022, DPM-Solver++(2M) SDE, midpoint (k-diffusion)"),
];

const fn info(
    sampler: Sampler,
    name: &'static str,
    aliases: &'static [&'static str],
    evals_per_step: usize,
    draws_per_step: usize,
    paper: &'static str,
) -> SamplerInfo {
    let stochastic =
        !matches!(sampler, Sampler::Euler | Sampler::Heun | Sampler::Dpm2) && draws_per_step > 0;
    SamplerInfo {
        sampler,
        name,
        aliases,
        evals_per_step,
        draws_per_step: if draws_per_step == 0 {
            1
        } else {
            draws_per_step
        },
        stochastic,
        paper,
    }
}

impl std::str::FromStr for Sampler {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        SAMPLERS
            .iter()
            .find(|i| i.name == s || i.aliases.contains(&s))
            .map(|i| i.sampler)
            .ok_or_else(|| Error::UnknownSampler {
                found: s.to_string(),
                expected: SAMPLERS
                    .iter()
                    .map(|i| i.name)
                    .collect::<Vec<_>>()
                    .join(", "),
            })
    }
}

impl Sampler {
    pub fn info(self) -> &'static SamplerInfo {
        SAMPLERS.iter().find(|i| i.sampler == self).unwrap()
    }
}

/// Churn and ancestral options, upstream names and defaults.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SamplerOptions {
    pub s_churn: f32,
    pub s_tmin: f32,
    pub s_tmax: f32,
    pub s_noise: f32,
    pub eta: f32,
    /// Diffusion-X: extra denoising steps at the last noise level.
    pub extra_steps: usize,
}

impl Default for SamplerOptions {
    fn default() -> Self {
        SamplerOptions {
            s_churn: 0.0,
            s_tmin: 0.0,
            s_tmax: f32::INFINITY,
            s_noise: 1.0,
            eta: 1.0,
            extra_steps: 0,
        }
    }
}

/// Records `sampler` over `sigmas` (ending in 0) into `p`.
impl Sampler {
    /// The [`SamplerOptions`] fields this sampler reads, as upstream's
    /// signatures take them (`extra_steps`, Diffusion-X, applies to all).
    pub fn options(self) -> &'static [&'static str] {
        match self {
            Sampler::Euler | Sampler::Heun | Sampler::Dpm2 => {
                &["s_churn", "s_tmin", "s_tmax", "s_noise"]
            }
            Sampler::EulerAncestral
            | Sampler::Dpm2Ancestral
            | Sampler::Dpmpp2sAncestral
            | Sampler::DpmppSde
            | Sampler::Dpmpp2mSde => &["eta", "s_noise"],
            Sampler::Ddim | Sampler::Dpmpp2s | Sampler::Dpmpp2m | Sampler::Lms => &[],
        }
    }
}

pub fn record(sampler: Sampler, p: &mut Program, sigmas: &[f32], o: &SamplerOptions) {
    match sampler {
        Sampler::Ddim => sample_ddim(p, sigmas),
        Sampler::Euler => sample_euler(p, sigmas, o),
        Sampler::EulerAncestral => sample_euler_ancestral(p, sigmas, o),
        Sampler::Heun => sample_heun(p, sigmas, o),
        Sampler::Dpm2 => sample_dpm_2(p, sigmas, o),
        Sampler::Dpm2Ancestral => sample_dpm_2_ancestral(p, sigmas, o),
        Sampler::Dpmpp2s => sample_dpmpp_2s(p, sigmas),
        Sampler::Dpmpp2sAncestral => sample_dpmpp_2s_ancestral(p, sigmas, o),
        Sampler::Dpmpp2m => sample_dpmpp_2m(p, sigmas),
        Sampler::Lms => sample_lms(p, sigmas, 4),
        Sampler::DpmppSde => sample_dpmpp_sde(p, sigmas, o),
        Sampler::Dpmpp2mSde => sample_dpmpp_2m_sde(p, sigmas, o),
    }
    diffusion_x(p, sigmas, o.extra_steps);
}

/// Diffusion-X (CX-Diff in the BESO paper, CleanDiffuser's `diffusion_x`):
/// `extra` more noise-free denoising steps from the last noise level to 0.
pub fn diffusion_x(p: &mut Program, sigmas: &[f32], extra: usize) {
    let n = sigmas.len() - 1;
    let Some(&sigma_last) = sigmas[..n].iter().rev().find(|&&s| s > 0.0) else {
        return;
    };
    for _ in 0..extra {
        p.denoise(X, sigma_last, X);
    }
}

/// `d = (x - denoised) / sigma`.
fn to_d(p: &mut Program, d: Slot, x: Slot, sigma: f32, denoised: Slot) {
    p.combine(d, &[(1.0 / sigma, x), (-1.0 / sigma, denoised)]);
}

/// Karras churn: gamma, sigma_hat, and x moved up to sigma_hat with fresh noise.
fn churn(p: &mut Program, sigmas: &[f32], i: usize, o: &SamplerOptions) -> f32 {
    let n = (sigmas.len() - 1) as f32;
    let gamma = if o.s_tmin <= sigmas[i] && sigmas[i] <= o.s_tmax {
        (o.s_churn / n).min(2f32.sqrt() - 1.0)
    } else {
        0.0
    };
    let sigma_hat = sigmas[i] * (gamma + 1.0);
    if gamma > 0.0 {
        // Upstream draws eps every step; unused draws change nothing.
        let eps = p.noise(i);
        let scale = o.s_noise * (sigma_hat * sigma_hat - sigmas[i] * sigmas[i]).sqrt();
        p.combine(X, &[(1.0, X), (scale, eps)]);
    }
    sigma_hat
}

/// DDIM in its exponential-integrator form: x <- (sigma_{i+1}/sigma_i) x - expm1(-h) D.
pub fn sample_ddim(p: &mut Program, sigmas: &[f32]) {
    let denoised = p.slot();
    for i in 0..sigmas.len() - 1 {
        if sigmas[i + 1] == 0.0 {
            // t_{i+1} = inf: the ratio is 0 and expm1(-inf) = -1, so x = D.
            p.denoise(X, sigmas[i], X);
            continue;
        }
        p.denoise(X, sigmas[i], denoised);
        let (t, t_next) = (t_fn(sigmas[i]), t_fn(sigmas[i + 1]));
        let h = t_next - t;
        p.combine(
            X,
            &[
                (sigma_fn(t_next) / sigma_fn(t), X),
                (-expm1_cr(-h), denoised),
            ],
        );
    }
}

/// Karras et al. Alg. 2 with the Euler step (churn optional).
pub fn sample_euler(p: &mut Program, sigmas: &[f32], o: &SamplerOptions) {
    let (denoised, d) = (p.slot(), p.slot());
    for i in 0..sigmas.len() - 1 {
        let sigma_hat = churn(p, sigmas, i, o);
        p.denoise(X, sigma_hat, denoised);
        to_d(p, d, X, sigma_hat, denoised);
        let dt = sigmas[i + 1] - sigma_hat;
        p.combine(X, &[(1.0, X), (dt, d)]);
    }
}

/// Ancestral Euler: step down to sigma_down, then add noise of sigma_up.
pub fn sample_euler_ancestral(p: &mut Program, sigmas: &[f32], o: &SamplerOptions) {
    let (denoised, d) = (p.slot(), p.slot());
    for i in 0..sigmas.len() - 1 {
        p.denoise(X, sigmas[i], denoised);
        let (sigma_down, sigma_up) = get_ancestral_step(sigmas[i], sigmas[i + 1], o.eta);
        to_d(p, d, X, sigmas[i], denoised);
        let dt = sigma_down - sigmas[i];
        p.combine(X, &[(1.0, X), (dt, d)]);
        if sigma_down > 0.0 {
            let noise = p.noise(i);
            p.combine(X, &[(1.0, X), (o.s_noise * sigma_up, noise)]);
        }
    }
}

/// Heun's second-order method (Karras et al. Alg. 2); Euler on the last step.
pub fn sample_heun(p: &mut Program, sigmas: &[f32], o: &SamplerOptions) {
    let (denoised, d, x_2, d_2) = (p.slot(), p.slot(), p.slot(), p.slot());
    for i in 0..sigmas.len() - 1 {
        let sigma_hat = churn(p, sigmas, i, o);
        p.denoise(X, sigma_hat, denoised);
        to_d(p, d, X, sigma_hat, denoised);
        let dt = sigmas[i + 1] - sigma_hat;
        if sigmas[i + 1] == 0.0 {
            p.combine(X, &[(1.0, X), (dt, d)]);
        } else {
            p.combine(x_2, &[(1.0, X), (dt, d)]);
            p.denoise(x_2, sigmas[i + 1], denoised);
            to_d(p, d_2, x_2, sigmas[i + 1], denoised);
            // d' = (d + d_2) / 2; x = x + d' dt
            p.combine(d, &[(0.5, d), (0.5, d_2)]);
            p.combine(X, &[(1.0, X), (dt, d)]);
        }
    }
}

/// DPM-Solver-2 (midpoint in log sigma); Euler on the last step.
pub fn sample_dpm_2(p: &mut Program, sigmas: &[f32], o: &SamplerOptions) {
    let (denoised, d, x_2) = (p.slot(), p.slot(), p.slot());
    for i in 0..sigmas.len() - 1 {
        let sigma_hat = churn(p, sigmas, i, o);
        p.denoise(X, sigma_hat, denoised);
        to_d(p, d, X, sigma_hat, denoised);
        if sigmas[i + 1] == 0.0 {
            p.combine(X, &[(1.0, X), (sigmas[i + 1] - sigma_hat, d)]);
        } else {
            let sigma_mid = exp_cr(lerp(ln_cr(sigma_hat), ln_cr(sigmas[i + 1]), 0.5));
            let (dt_1, dt_2) = (sigma_mid - sigma_hat, sigmas[i + 1] - sigma_hat);
            p.combine(x_2, &[(1.0, X), (dt_1, d)]);
            p.denoise(x_2, sigma_mid, denoised);
            to_d(p, d, x_2, sigma_mid, denoised);
            p.combine(X, &[(1.0, X), (dt_2, d)]);
        }
    }
}

/// Ancestral DPM-2: the midpoint step to sigma_down, then noise of sigma_up.
pub fn sample_dpm_2_ancestral(p: &mut Program, sigmas: &[f32], o: &SamplerOptions) {
    let (denoised, d, x_2) = (p.slot(), p.slot(), p.slot());
    for i in 0..sigmas.len() - 1 {
        p.denoise(X, sigmas[i], denoised);
        let (sigma_down, sigma_up) = get_ancestral_step(sigmas[i], sigmas[i + 1], o.eta);
        to_d(p, d, X, sigmas[i], denoised);
        if sigma_down == 0.0 {
            p.combine(X, &[(1.0, X), (sigma_down - sigmas[i], d)]);
        } else {
            let sigma_mid = exp_cr(lerp(ln_cr(sigmas[i]), ln_cr(sigma_down), 0.5));
            let (dt_1, dt_2) = (sigma_mid - sigmas[i], sigma_down - sigmas[i]);
            p.combine(x_2, &[(1.0, X), (dt_1, d)]);
            p.denoise(x_2, sigma_mid, denoised);
            to_d(p, d, x_2, sigma_mid, denoised);
            p.combine(X, &[(1.0, X), (dt_2, d)]);
            // Upstream adds noise in this branch only: with eta > 1,
            // sigma_down = 0 has sigma_up > 0 and still no noise.
            if sigma_up != 0.0 {
                let noise = p.noise(i);
                p.combine(X, &[(1.0, X), (o.s_noise * sigma_up, noise)]);
            }
        }
    }
}

/// One DPM-Solver++ first-order update from sigma to sigma_to with `denoised`.
fn dpmpp_1(p: &mut Program, out: Slot, x: Slot, sigma: f32, sigma_to: f32, denoised: Slot) {
    let (t, t_to) = (t_fn(sigma), t_fn(sigma_to));
    let h = t_to - t;
    p.combine(
        out,
        &[(sigma_fn(t_to) / sigma_fn(t), x), (-expm1_cr(-h), denoised)],
    );
}

/// The shared body of DPM-Solver++(2S): midpoint s = t + h/2, then the full step.
fn dpmpp_2s_step(p: &mut Program, sigma: f32, sigma_to: f32, denoised: Slot, x_2: Slot) {
    let (t, t_next) = (t_fn(sigma), t_fn(sigma_to));
    let r = 0.5f32;
    let h = t_next - t;
    let s = t + r * h;
    p.combine(
        x_2,
        &[
            (sigma_fn(s) / sigma_fn(t), X),
            (-expm1_cr(-h * r), denoised),
        ],
    );
    p.denoise(x_2, sigma_fn(s), denoised);
    p.combine(
        X,
        &[
            (sigma_fn(t_next) / sigma_fn(t), X),
            (-expm1_cr(-h), denoised),
        ],
    );
}

/// DPM-Solver++(2S); Euler on the last step.
pub fn sample_dpmpp_2s(p: &mut Program, sigmas: &[f32]) {
    let (denoised, d, x_2) = (p.slot(), p.slot(), p.slot());
    for i in 0..sigmas.len() - 1 {
        p.denoise(X, sigmas[i], denoised);
        if sigmas[i + 1] == 0.0 {
            to_d(p, d, X, sigmas[i], denoised);
            p.combine(X, &[(1.0, X), (sigmas[i + 1] - sigmas[i], d)]);
        } else {
            dpmpp_2s_step(p, sigmas[i], sigmas[i + 1], denoised, x_2);
        }
    }
}

/// Ancestral DPM-Solver++(2S): targets sigma_down, then adds noise of
/// sigma_up after every step (upstream draws on the last step too).
pub fn sample_dpmpp_2s_ancestral(p: &mut Program, sigmas: &[f32], o: &SamplerOptions) {
    let (denoised, d, x_2) = (p.slot(), p.slot(), p.slot());
    for i in 0..sigmas.len() - 1 {
        p.denoise(X, sigmas[i], denoised);
        let (sigma_down, sigma_up) = get_ancestral_step(sigmas[i], sigmas[i + 1], o.eta);
        if sigma_down == 0.0 {
            to_d(p, d, X, sigmas[i], denoised);
            p.combine(X, &[(1.0, X), (sigma_down - sigmas[i], d)]);
        } else {
            dpmpp_2s_step(p, sigmas[i], sigma_down, denoised, x_2);
        }
        let noise = p.noise(i);
        p.combine(X, &[(1.0, X), (o.s_noise * sigma_up, noise)]);
    }
}

/// DPM-Solver++(2M): the multistep correction from the previous denoised.
pub fn sample_dpmpp_2m(p: &mut Program, sigmas: &[f32]) {
    let (denoised, old_denoised, denoised_d) = (p.slot(), p.slot(), p.slot());
    for i in 0..sigmas.len() - 1 {
        if sigmas[i + 1] == 0.0 {
            // t_next = inf: x = D exactly (see ddim).
            p.denoise(X, sigmas[i], X);
            continue;
        }
        p.denoise(X, sigmas[i], denoised);
        if i == 0 {
            dpmpp_1(p, X, X, sigmas[i], sigmas[i + 1], denoised);
        } else {
            let (t, t_next) = (t_fn(sigmas[i]), t_fn(sigmas[i + 1]));
            let h = t_next - t;
            let h_last = t - t_fn(sigmas[i - 1]);
            let r = h_last / h;
            let w = 1.0 / (2.0 * r);
            p.combine(denoised_d, &[(1.0 + w, denoised), (-w, old_denoised)]);
            dpmpp_1(p, X, X, sigmas[i], sigmas[i + 1], denoised_d);
        }
        p.combine(old_denoised, &[(1.0, denoised)]);
    }
}

/// Linear multistep (order 4): x += sum_j c_j d_{i-j}, the c_j integrals of
/// the Lagrange basis over [sigma_i, sigma_{i+1}].
pub fn sample_lms(p: &mut Program, sigmas: &[f32], order: usize) {
    let denoised = p.slot();
    let ds: Vec<Slot> = (0..order).map(|_| p.slot()).collect();
    for i in 0..sigmas.len() - 1 {
        p.denoise(X, sigmas[i], denoised);
        // d_{i-j} lives in ds[(i - j) % order].
        to_d(p, ds[i % order], X, sigmas[i], denoised);
        let cur_order = (i + 1).min(order);
        let mut terms = vec![(1.0, X)];
        for j in 0..cur_order {
            terms.push((
                lms_coefficient(cur_order, sigmas, i, j),
                ds[(i - j) % order],
            ));
        }
        p.combine(X, &terms);
    }
}

/// DPM-Solver++ SDE (r = 1/2, k-diffusion `sample_dpmpp_sde`): two ancestral
/// half steps per step. Upstream draws from a Brownian tree (torchsde);
/// scoreflow draws two independent standard normals per step instead.
pub fn sample_dpmpp_sde(p: &mut Program, sigmas: &[f32], o: &SamplerOptions) {
    let (denoised, d, x_2, denoised_d) = (p.slot(), p.slot(), p.slot(), p.slot());
    let r = 0.5f32;
    for i in 0..sigmas.len() - 1 {
        p.denoise(X, sigmas[i], denoised);
        if sigmas[i + 1] == 0.0 {
            to_d(p, d, X, sigmas[i], denoised);
            p.combine(X, &[(1.0, X), (sigmas[i + 1] - sigmas[i], d)]);
            continue;
        }
        let (t, t_next) = (t_fn(sigmas[i]), t_fn(sigmas[i + 1]));
        let h = t_next - t;
        let s = t + h * r;
        let fac = 1.0 / (2.0 * r);
        // Step 1: to s, ancestrally.
        let (sd, su) = get_ancestral_step(sigma_fn(t), sigma_fn(s), o.eta);
        let s_ = t_fn(sd);
        let noise = p.noise(2 * i);
        p.combine(
            x_2,
            &[
                (sigma_fn(s_) / sigma_fn(t), X),
                (-expm1_cr(t - s_), denoised),
                (o.s_noise * su, noise),
            ],
        );
        let denoised_2 = d;
        p.denoise(x_2, sigma_fn(s), denoised_2);
        // Step 2: to t_next with the blended denoised.
        let (sd, su) = get_ancestral_step(sigma_fn(t), sigma_fn(t_next), o.eta);
        let t_next_ = t_fn(sd);
        p.combine(denoised_d, &[(1.0 - fac, denoised), (fac, denoised_2)]);
        let noise = p.noise(2 * i + 1);
        p.combine(
            X,
            &[
                (sigma_fn(t_next_) / sigma_fn(t), X),
                (-expm1_cr(t - t_next_), denoised_d),
                (o.s_noise * su, noise),
            ],
        );
    }
}

/// DPM-Solver++(2M) SDE with the midpoint correction (k-diffusion
/// `sample_dpmpp_2m_sde`); eta = 0 makes it the deterministic 2M solver.
pub fn sample_dpmpp_2m_sde(p: &mut Program, sigmas: &[f32], o: &SamplerOptions) {
    let (denoised, old_denoised) = (p.slot(), p.slot());
    let mut h_last: Option<f32> = None;
    for i in 0..sigmas.len() - 1 {
        if sigmas[i + 1] == 0.0 {
            // Denoising step: x = D.
            p.denoise(X, sigmas[i], X);
            continue;
        }
        p.denoise(X, sigmas[i], denoised);
        let (t, s) = (t_fn(sigmas[i]), t_fn(sigmas[i + 1]));
        let h = s - t;
        let eta_h = o.eta * h;
        let w = -expm1_cr(-h - eta_h);
        let mut terms = vec![
            (sigmas[i + 1] / sigmas[i] * exp_cr(-eta_h), X),
            (w, denoised),
        ];
        if let Some(h_last) = h_last {
            // x += 0.5 w (1/r) (denoised - old_denoised), r = h_last / h.
            let c = 0.5 * w * (1.0 / (h_last / h));
            terms.push((c, denoised));
            terms.push((-c, old_denoised));
        }
        p.combine(X, &terms);
        if o.eta != 0.0 {
            let noise = p.noise(i);
            let scale = sigmas[i + 1] * (-expm1_cr(-2.0 * eta_h)).sqrt() * o.s_noise;
            p.combine(X, &[(1.0, X), (scale, noise)]);
        }
        p.combine(old_denoised, &[(1.0, denoised)]);
        h_last = Some(h);
    }
}
