//! CleanDiffuser's `DiscreteDiffusionSDE` (cleandiffuser/diffusion/
//! diffusionsde.py; docs/cleandiffuser.md §5.1-5.3): its schedule tables,
//! step schedule and solvers, written against a small step API like
//! k-diffusion's `sampling.py`. A solver never touches the GPU: it records
//! [`Op`]s (the start, then one network evaluation plus fused update per
//! loop iteration) that the model turns into dispatches of one pass.
//!
//! Host scalars are f32 in upstream's operation order (`alphas[i - 1] /
//! alphas[i]`, `torch.expm1(-hs[i])`, ... on 0-d f32 tensors), transcendentals
//! correctly rounded as torch's (see `diffusion::coeffs`).

use crate::diffusion::coeffs::{exp_cr, expm1_cr, ln_cr};
use crate::diffusion::schedule::linspace;
use crate::{Error, Result};
use std::str::FromStr;

/// Upstream's `epsilon`: the first continuous time of the discrete table.
pub const EPSILON: f32 = 1e-3;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum NoiseSchedule {
    Linear,
    Cosine,
}

impl FromStr for NoiseSchedule {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        match s {
            "linear" => Ok(NoiseSchedule::Linear),
            "cosine" => Ok(NoiseSchedule::Cosine),
            _ => Err(Error::UnknownSchedule {
                found: s.into(),
                expected: "linear, cosine".into(),
            }),
        }
    }
}

/// `alpha(t), sigma(t)` of upstream's `linear_noise_schedule` (beta0 0.1,
/// beta1 20) or `cosine_noise_schedule` (s 0.008, t clipped at 0.9946),
/// in f32: Python-float constants rounded where they meet the tensor,
/// `alpha ** 2` rounded before `1 - ` (no fma).
pub fn alpha_sigma(schedule: NoiseSchedule, t: f32) -> (f32, f32) {
    let alpha = match schedule {
        NoiseSchedule::Linear => {
            let log_alpha = (-(20.0f64 - 0.1) / 4.0) as f32 * (t * t) - (0.1f64 / 2.0) as f32 * t;
            exp_cr(log_alpha)
        }
        NoiseSchedule::Cosine => {
            let s = 0.008f64;
            let arg = (std::f64::consts::PI / 2.0) as f32 * (t.clamp(0.0, 0.9946) + s as f32)
                / (1.0 + s) as f32;
            let num = (arg as f64).cos() as f32;
            num / (std::f64::consts::PI / 2.0 * s / (1.0 + s)).cos() as f32
        }
    };
    let a2 = alpha * alpha;
    (alpha, (1.0 - a2).sqrt())
}

/// The discrete tables `alpha[k], sigma[k]` at `t_k = linspace(eps, 1, T)`.
pub fn tables(schedule: NoiseSchedule, steps: usize) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    let t = linspace(EPSILON, 1.0, steps);
    let (a, s) = t.iter().map(|&t| alpha_sigma(schedule, t)).unzip();
    (t, a, s)
}

/// `torch.linspace(0, end, n, dtype=torch.long)`: the step in f64, the
/// first half forwards and the second backwards, truncated toward zero;
/// T = N = 5 gives [0, 0, 1, 2, 3, 4] (spec §5.2).
pub fn uniform_steps(end: usize, n: usize) -> Vec<usize> {
    if n == 1 {
        return vec![0];
    }
    let step = end as f64 / (n - 1) as f64;
    (0..n)
        .map(|i| {
            let v = if i < n / 2 {
                step * i as f64
            } else {
                end as f64 - step * (n - 1 - i) as f64
            };
            v as usize
        })
        .collect()
}

/// `sample_step_schedule`: where the N + 1 schedule points sit on [0, 1]
/// (spec §5.2): discrete processes scale it to levels 0..T-1 and truncate,
/// continuous ones to [t_min, t_max].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum StepSchedule {
    Uniform,
    /// `linspace(0, 1) ** 1.5`.
    Quad,
    /// `0.5 sign(u - 0.5) sin(pi |u - 0.5|) ** (1/2) + 0.5`.
    CatCos,
    /// `((sin(pi (u - 0.5)) + 1) / 2) ** 2`.
    QuadCos,
}

impl StepSchedule {
    pub const ALL: [StepSchedule; 4] = [
        StepSchedule::Uniform,
        StepSchedule::Quad,
        StepSchedule::CatCos,
        StepSchedule::QuadCos,
    ];

    /// Upstream's name without the `_continuous` suffix.
    fn base_name(self) -> &'static str {
        match self {
            StepSchedule::Uniform => "uniform",
            StepSchedule::Quad => "quad",
            StepSchedule::CatCos => "cat_cos",
            StepSchedule::QuadCos => "quad_cos",
        }
    }

    /// Upstream's name, with or without the `_continuous` suffix (the
    /// process decides which family applies).
    pub fn parse(s: &str) -> Result<Self> {
        let base = s.strip_suffix("_continuous").unwrap_or(s);
        (Self::ALL.into_iter())
            .find(|k| k.base_name() == base)
            .ok_or_else(|| Error::UnknownSchedule {
                found: s.into(),
                expected: "uniform, quad, cat_cos, quad_cos (each also with _continuous)".into(),
            })
    }

    /// A name a caller gave for a model of process `class`: as upstream,
    /// discrete-time processes take the plain names and continuous-time
    /// ones the `_continuous` forms (upstream fails on the other family).
    pub fn parse_for(s: &str, class: super::SdeClass) -> Result<Self> {
        let schedule = Self::parse(s)?;
        let continuous = class.continuous_time();
        if s.ends_with("_continuous") != continuous {
            let names = Self::ALL.map(|k| k.name_for(class));
            return Err(Error::UnknownSchedule {
                found: s.into(),
                expected: format!(
                    "{} (this model's process, {}, runs on {} time)",
                    names.join(", "),
                    class.name(),
                    if continuous { "continuous" } else { "discrete" },
                ),
            });
        }
        Ok(schedule)
    }

    /// Upstream's name of this schedule for a model of process `class`.
    pub fn name_for(self, class: super::SdeClass) -> String {
        if class.continuous_time() {
            format!("{}_continuous", self.base_name())
        } else {
            self.base_name().into()
        }
    }

    /// The fractions u_i in [0, 1] (f32, torch's operation order).
    fn fractions(self, n: usize) -> Vec<f32> {
        let u = linspace(0.0, 1.0, n);
        let pi = std::f64::consts::PI;
        match self {
            StepSchedule::Uniform => u,
            StepSchedule::Quad => u.iter().map(|&x| (x as f64).powf(1.5) as f32).collect(),
            StepSchedule::CatCos => u
                .iter()
                .map(|&x| {
                    let sign = if x > 0.5 { 1.0f32 } else { -1.0 };
                    let sn = ((pi as f32 * (x - 0.5).abs()) as f64).sin() as f32;
                    0.5 * sign * (sn as f64).powf(0.5) as f32 + 0.5
                })
                .collect(),
            StepSchedule::QuadCos => u
                .iter()
                .map(|&x| {
                    let sn = ((pi as f32 * (x - 0.5)) as f64).sin() as f32;
                    (((sn + 1.0) / 2.0) as f64).powi(2) as f32
                })
                .collect(),
        }
    }

    /// Discrete levels of a T-level table: `(T - 1) u` truncated (uniform:
    /// torch's integer linspace, [`uniform_steps`]).
    pub fn discrete(self, end: usize, n: usize) -> Vec<usize> {
        match self {
            StepSchedule::Uniform => uniform_steps(end, n),
            _ => self
                .fractions(n)
                .iter()
                .map(|&u| (end as f32 * u) as usize)
                .collect(),
        }
    }

    /// Continuous times on [lo, hi]: `linspace(lo, hi)` (uniform) or
    /// `(hi - lo) u + lo`.
    pub fn continuous(self, lo: f32, hi: f32, n: usize) -> Vec<f32> {
        match self {
            StepSchedule::Uniform => linspace(lo, hi, n),
            _ => {
                let span = (hi as f64 - lo as f64) as f32;
                self.fractions(n).iter().map(|&u| span * u + lo).collect()
            }
        }
    }
}

/// The time a network evaluation sees. Discrete processes feed int64 steps,
/// which truncate the embedding frequencies toward zero (spec §1,
/// "INTEGER-t QUIRK"); continuous ones feed float times.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum NetTime {
    Int(i64),
    Float(f32),
}

/// `DiscreteDiffusionSDE.sample`'s `solver` strings.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Solver {
    Ddpm,
    Ddim,
    OdeDpm1,
    OdeDpmpp1,
    OdeDpmpp2M,
    SdeDpm1,
    SdeDpmpp1,
    SdeDpmpp2M,
    /// Rectified flow's only solver, and EDM's first-order one.
    Euler,
    /// EDM's second-order (Heun) solver.
    Heun,
}

impl Solver {
    pub const ALL: [Solver; 10] = [
        Solver::Ddpm,
        Solver::Ddim,
        Solver::OdeDpm1,
        Solver::OdeDpmpp1,
        Solver::OdeDpmpp2M,
        Solver::SdeDpm1,
        Solver::SdeDpmpp1,
        Solver::SdeDpmpp2M,
        Solver::Euler,
        Solver::Heun,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Solver::Ddpm => "ddpm",
            Solver::Ddim => "ddim",
            Solver::OdeDpm1 => "ode_dpmsolver_1",
            Solver::OdeDpmpp1 => "ode_dpmsolver++_1",
            Solver::OdeDpmpp2M => "ode_dpmsolver++_2M",
            Solver::SdeDpm1 => "sde_dpmsolver_1",
            Solver::SdeDpmpp1 => "sde_dpmsolver++_1",
            Solver::SdeDpmpp2M => "sde_dpmsolver++_2M",
            Solver::Euler => "euler",
            Solver::Heun => "heun",
        }
    }
}

impl std::fmt::Display for Solver {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// Either family's names ([`StepSchedule::parse`]; a model's own process
/// is checked by [`StepSchedule::parse_for`]).
impl FromStr for StepSchedule {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        StepSchedule::parse(s)
    }
}

impl FromStr for Solver {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        Solver::ALL
            .into_iter()
            .find(|v| v.name() == s)
            .ok_or_else(|| Error::UnknownSampler {
                found: s.into(),
                expected: Solver::ALL.map(|v| v.name()).join(", "),
            })
    }
}

/// The per-call coefficients over the step schedule `s[0..=N]`.
#[derive(Clone, Debug)]
pub struct Coeffs {
    /// The integer steps of a discrete table (`sample_step_schedule`);
    /// zeros for a continuous process.
    pub k: Vec<usize>,
    /// What the network sees at each point.
    pub time: Vec<NetTime>,
    pub alpha: Vec<f32>,
    pub sigma: Vec<f32>,
    /// `h[i] = logSNR[i - 1] - logSNR[i]` (h[0] = 0).
    pub h: Vec<f32>,
    /// `std[i] = sigma[i - 1] / sigma[i] * sqrt(1 - (alpha[i] / alpha[i - 1])^2)`.
    pub std: Vec<f32>,
}

impl Coeffs {
    /// A discrete process: table rows `k`.
    pub fn new(k: Vec<usize>, alpha_table: &[f32], sigma_table: &[f32]) -> Self {
        let alpha: Vec<f32> = k.iter().map(|&k| alpha_table[k]).collect();
        let sigma: Vec<f32> = k.iter().map(|&k| sigma_table[k]).collect();
        let time = k.iter().map(|&k| NetTime::Int(k as i64)).collect();
        Self::from_parts(k, time, alpha, sigma)
    }

    /// A continuous process at times `t`.
    pub fn continuous(t: &[f32], schedule: NoiseSchedule) -> Self {
        let (alpha, sigma) = t.iter().map(|&t| alpha_sigma(schedule, t)).unzip();
        let time = t.iter().map(|&t| NetTime::Float(t)).collect();
        Self::from_parts(vec![0; t.len()], time, alpha, sigma)
    }

    pub(crate) fn from_parts(
        k: Vec<usize>,
        time: Vec<NetTime>,
        alpha: Vec<f32>,
        sigma: Vec<f32>,
    ) -> Self {
        let logsnr: Vec<f32> = alpha
            .iter()
            .zip(&sigma)
            .map(|(a, s)| ln_cr(a / s))
            .collect();
        let mut h = vec![0.0f32];
        let mut std = vec![0.0f32];
        for i in 1..k.len() {
            h.push(logsnr[i - 1] - logsnr[i]);
            let r = alpha[i] / alpha[i - 1];
            std.push(sigma[i - 1] / sigma[i] * (1.0 - r * r).sqrt());
        }
        Coeffs {
            k,
            time,
            alpha,
            sigma,
            h,
            std,
        }
    }

    /// A flow over times `t` (rectified flow): no alpha/sigma schedule.
    pub fn flow(t: &[f32]) -> Self {
        let n = t.len();
        Coeffs {
            k: vec![0; n],
            time: t.iter().map(|&t| NetTime::Float(t)).collect(),
            alpha: vec![1.0; n],
            sigma: vec![0.0; n],
            h: vec![0.0; n],
            std: vec![0.0; n],
        }
    }

    /// Sampling steps N.
    pub fn steps(&self) -> usize {
        self.alpha.len() - 1
    }
}

/// `x_new = x·x + eps·eps + x0·x0 + x0_prev·prev + z·N(0, 1)`: every
/// DiffusionSDE update is this linear form in the step's tensors.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Update {
    pub x: f32,
    pub eps: f32,
    pub x0: f32,
    pub x0_prev: f32,
    /// Scale of a fresh standard-normal draw (None: no draw this step).
    pub z: Option<f32>,
    /// ddpm / ddim in upstream's order: with `d = x - s_i eps`,
    /// `x_new = x·d + x0·(d / a_i) + eps·eps` (+ z). Folding the two eps
    /// terms into one coefficient, `x r + (s_p - r s_i) eps`, is the same
    /// sum but cancels in f32 where r = a_p / a_i is large (~100 at the
    /// noisy end of a cosine table): 3e-5 off upstream instead of 3e-6.
    pub split: bool,
}

/// What the GPU does, in order.
#[derive(Clone, Debug, PartialEq)]
pub enum Op {
    /// Legacy `EDM`: the network at `sigma` (input `c_in x`, time `c_noise`),
    /// `D = c_skip x + c_out F`, `dot = x / sigma - D / sigma`, then `stage`
    /// with step `delta = t_i - t_{i+1}`.
    Edm {
        time: NetTime,
        sigma: f32,
        delta: f32,
        stage: EdmStage,
    },
    /// `x = ref_coef·ref + noise·z0` (ref_coef: warm start only), then the blend.
    Start { ref_coef: Option<f32>, noise: f32 },
    /// Network at step `k`, CFG, clip, eps/x0 with (alpha, sigma), then
    /// `update`; `keep_x0` stores x0 as the next step's `x0_prev`.
    Step {
        k: usize,
        time: NetTime,
        alpha: f32,
        sigma: f32,
        update: Update,
        keep_x0: bool,
    },
}

/// Which part of an EDM step an evaluation serves.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum EdmStage {
    /// `x = x - dot(x, sigma_i) (t_i - t_{i+1})`.
    Euler,
    /// The same, keeping the step's start x and its dot for the corrector.
    Predict,
    /// `x = x_start - (dot + dot(x, sigma_{i+1})) / 2 (t_i - t_{i+1})`.
    Correct,
}

/// The step API solvers are written against.
#[derive(Default, Debug)]
pub struct Steps {
    pub ops: Vec<Op>,
}

impl Steps {
    /// One loop iteration at schedule index `i`.
    pub fn step(&mut self, c: &Coeffs, i: usize, update: Update, keep_x0: bool) {
        self.ops.push(Op::Step {
            k: c.k[i],
            time: c.time[i],
            alpha: c.alpha[i],
            sigma: c.sigma[i],
            update,
            keep_x0,
        });
    }

    /// Standard-normal draws the ops consume (the start's included).
    pub fn draws(&self) -> usize {
        1 + self
            .ops
            .iter()
            .filter(|o| matches!(o, Op::Step { update, .. } if update.z.is_some()))
            .count()
    }

    pub fn evaluations(&self) -> usize {
        self.ops
            .iter()
            .filter(|o| matches!(o, Op::Step { .. } | Op::Edm { .. }))
            .count()
    }
}

/// Legacy `DDPM`'s tables (ddpm.py, utils.py): betas in f64 (`cosine_beta_schedule`:
/// `f = cos((k/T + s)/(1 + s) pi/2)^2`, `beta = 1 - abar_k / abar_{k-1}`
/// clipped at 0.999; `linear_beta_schedule`: linspace(1e-4, 0.02, T)),
/// then in f32 `alpha = 1 - beta` and `bar_alpha = cumprod(alpha)`.
pub fn legacy_ddpm_tables(
    beta_schedule: NoiseSchedule,
    t: usize,
) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    let beta: Vec<f32> = match beta_schedule {
        NoiseSchedule::Cosine => {
            let s = 0.008f64;
            let f: Vec<f64> = (0..=t)
                .map(|k| {
                    let c =
                        ((k as f64 / t as f64 + s) / (1.0 + s) * std::f64::consts::PI / 2.0).cos();
                    c * c
                })
                .collect();
            let abar: Vec<f64> = f.iter().map(|v| v / f[0]).collect();
            (0..t)
                .map(|k| (1.0 - abar[k + 1] / abar[k]).min(0.999) as f32)
                .collect()
        }
        NoiseSchedule::Linear => (0..t)
            .map(|k| {
                if t == 1 {
                    1e-4f32
                } else {
                    (1e-4 + (0.02 - 1e-4) * k as f64 / (t - 1) as f64) as f32
                }
            })
            .collect(),
    };
    let alpha: Vec<f32> = beta.iter().map(|b| 1.0 - b).collect();
    let mut bar = Vec::with_capacity(t);
    let mut acc = 1.0f32;
    for (k, a) in alpha.iter().enumerate() {
        acc = if k == 0 { *a } else { acc * a };
        bar.push(acc);
    }
    (beta, alpha, bar)
}

impl Coeffs {
    /// Legacy DDPM's levels 0..T-1: alpha = sqrt(bar_alpha), sigma =
    /// sqrt(1 - bar_alpha) (what its eps clip and x0 use).
    pub fn legacy(bar_alpha: &[f32]) -> Self {
        let k: Vec<usize> = (0..bar_alpha.len()).collect();
        let time = k.iter().map(|&k| NetTime::Int(k as i64)).collect();
        let a = bar_alpha.iter().map(|b| b.sqrt()).collect();
        let s = bar_alpha.iter().map(|b| (1.0 - b).sqrt()).collect();
        Self::from_parts(k, time, a, s)
    }
}

/// Legacy `DDPM.sample` (it ignores `sample_steps`): t = T-1 .. 0, with
/// predict-noise `x = 1/sqrt(alpha) (x - beta/sqrt(1 - abar) eps)` or
/// predict-x0 `x = 1/(1 - abar) (sqrt(alpha)(1 - abar_p) x + beta sqrt(abar_p) x0)`,
/// plus `sqrt(beta (1 - abar_p)/(1 - abar)) z` for t > 0. The step kernel's
/// legacy flag evaluates these in upstream's order: `x: outer, eps: inner`
/// or `x: outer, x0: x weight, x0_prev: x0 weight`. `DDPM.sample_x` then
/// repeats the t = 0 update `extra` times (`extra_sample_steps`), noise-free.
pub fn legacy_ddpm(
    p: &mut Steps,
    c: &Coeffs,
    beta: &[f32],
    alpha: &[f32],
    bar: &[f32],
    predict_noise: bool,
    extra: usize,
) {
    let levels = (0..beta.len()).rev().chain(std::iter::repeat_n(0, extra));
    for t in levels {
        let (b, a, ab) = (beta[t], alpha[t], bar[t]);
        let abp = if t > 0 { bar[t - 1] } else { 1.0 };
        let u = if predict_noise {
            Update {
                x: 1.0 / a.sqrt(),
                eps: b / (1.0 - ab).sqrt(),
                ..Default::default()
            }
        } else {
            Update {
                x: 1.0 / (1.0 - ab),
                x0: a.sqrt() * (1.0 - abp),
                x0_prev: b * abp.sqrt(),
                ..Default::default()
            }
        };
        let z = (t != 0).then(|| (b * (1.0 - abp) / (1.0 - ab)).sqrt());
        p.step(c, t, Update { z, ..u }, false);
    }
}

/// Legacy `EDM.set_sample_steps`: sigma_i = (smax^(1/rho) + (i/N) (smin^(1/rho)
/// minus smax^(1/rho)))^rho for i = 0..N (sigma_N = sigma_min, not 0), in
/// f32 as torch evaluates it: Python-float constants are rounded where they
/// meet the tensor.
pub fn edm_sigmas(n: usize, sigma_min: f64, sigma_max: f64, rho: f64) -> Vec<f32> {
    let a = sigma_max.powf(1.0 / rho);
    let b = (sigma_min.powf(1.0 / rho) - a) as f32;
    (0..=n)
        .map(|i| {
            let u = i as f32 / n as f32;
            let base = u * b + a as f32;
            crate::diffusion::coeffs::pow_scalar(base, rho)
        })
        .collect()
}

/// Legacy `EDM.sample` with `euler` or `heun`: for i = 0..N-1, an Euler step
/// from sigma_i to sigma_{i+1}; Heun corrects it with a second evaluation at
/// sigma_{i+1} except on the last step (and where sigma_{i+1} <= 0.005).
/// The network's time is `c_noise = ln(sigma) / 4`. `extra`: `sample_x`'s
/// extra_sample_steps (Diffusion-X).
pub fn edm(p: &mut Steps, sigmas: &[f32], heun: bool, extra: usize) {
    let n = sigmas.len() - 1;
    let c_noise = |s: f32| NetTime::Float(0.25 * crate::diffusion::coeffs::ln_cr(s));
    for i in 0..n {
        let delta = sigmas[i] - sigmas[i + 1];
        let correct = heun && i != n - 1 && sigmas[i + 1] > 0.005;
        p.ops.push(Op::Edm {
            time: c_noise(sigmas[i]),
            sigma: sigmas[i],
            delta,
            stage: if correct {
                EdmStage::Predict
            } else {
                EdmStage::Euler
            },
        });
        if correct {
            p.ops.push(Op::Edm {
                time: c_noise(sigmas[i + 1]),
                sigma: sigmas[i + 1],
                delta,
                stage: EdmStage::Correct,
            });
        }
    }
    // `sample_x`'s extra_sample_steps: the last Euler step again, from the
    // last level's sigma over the same delta (never Heun).
    for _ in 0..extra {
        p.ops.push(Op::Edm {
            time: c_noise(sigmas[n - 1]),
            sigma: sigmas[n - 1],
            delta: sigmas[n - 1] - sigmas[n],
            stage: EdmStage::Euler,
        });
    }
}

/// `reversed([1] * diffusion_x + [1 .. N])`: N, ..., 1, then the Diffusion-X repeats of 1.
pub fn loop_indices(n: usize, diffusion_x: usize) -> Vec<usize> {
    let mut v: Vec<usize> = (1..=n).rev().collect();
    v.extend(std::iter::repeat_n(1, diffusion_x));
    v
}

/// `ddpm`: `x = (a_p/a_i)(x - s_i eps) + sqrt(s_p^2 - std_i^2 + 1e-8) eps + [i > 1] std_i z`.
pub fn ddpm(p: &mut Steps, c: &Coeffs, loop_i: &[usize]) {
    for &i in loop_i {
        let (ap, ai, sp, std) = (c.alpha[i - 1], c.alpha[i], c.sigma[i - 1], c.std[i]);
        let r = ap / ai;
        let dir = (sp * sp - std * std + 1e-8).sqrt();
        let z = (i > 1).then_some(std);
        p.step(
            c,
            i,
            Update {
                x: r,
                eps: dir,
                z,
                split: true,
                ..Default::default()
            },
            false,
        );
    }
}

/// `ddim`: `x = a_p (x - s_i eps) / a_i + s_p eps`.
pub fn ddim(p: &mut Steps, c: &Coeffs, loop_i: &[usize]) {
    for &i in loop_i {
        let (ap, sp) = (c.alpha[i - 1], c.sigma[i - 1]);
        p.step(
            c,
            i,
            Update {
                x0: ap,
                eps: sp,
                split: true,
                ..Default::default()
            },
            false,
        );
    }
}

/// `ode_dpmsolver_1` (DPM-Solver-1): `x = (a_p/a_i) x - s_p expm1(h) eps`.
pub fn ode_dpm1(p: &mut Steps, c: &Coeffs, loop_i: &[usize]) {
    for &i in loop_i {
        let (ap, ai, sp) = (c.alpha[i - 1], c.alpha[i], c.sigma[i - 1]);
        let u = Update {
            x: ap / ai,
            eps: -(sp * expm1_cr(c.h[i])),
            ..Default::default()
        };
        p.step(c, i, u, false);
    }
}

/// `sde_dpmsolver_1`: `x = (a_p/a_i) x - 2 s_p expm1(h) eps + s_p sqrt(expm1(2h)) z`.
pub fn sde_dpm1(p: &mut Steps, c: &Coeffs, loop_i: &[usize]) {
    for &i in loop_i {
        let (ap, ai, sp, h) = (c.alpha[i - 1], c.alpha[i], c.sigma[i - 1], c.h[i]);
        let u = Update {
            x: ap / ai,
            eps: -(2.0 * sp * expm1_cr(h)),
            z: Some(sp * expm1_cr(2.0 * h).sqrt()),
            ..Default::default()
        };
        p.step(c, i, u, false);
    }
}

/// DPM-Solver++(2M)'s data term `D = (1 + 1/2r) x0 - 1/2r x0_prev`,
/// `r = h[i+1] / h[i]`, for all but the first step (i = N): as (x0, prev)
/// weights. A step schedule can repeat a level (discrete t, more steps than
/// T, or a rounded quad/cosine schedule), so an h is 0: where h[i] = 0 this
/// step leaves x as it is (r = inf, D = x0); where the previous step had
/// h[i+1] = 0, r = 0 and the formula is inf * (x0 - x0_prev) = NaN upstream,
/// so D falls back to x0 (first order), the limit of the two points merging.
fn multistep(c: &Coeffs, i: usize) -> (f32, f32) {
    if i < c.steps() && c.h[i + 1] != 0.0 {
        let r = c.h[i + 1] / c.h[i];
        let q = 0.5 / r;
        (1.0 + q, -q)
    } else {
        (1.0, 0.0)
    }
}

/// `ode_dpmsolver++_1` / `_2M`: `x = (s_p/s_i) x - a_p expm1(-h) D`.
pub fn ode_dpmpp(p: &mut Steps, c: &Coeffs, loop_i: &[usize], second_order: bool) {
    for &i in loop_i {
        let (ap, sp, si) = (c.alpha[i - 1], c.sigma[i - 1], c.sigma[i]);
        let (d0, d1) = if second_order {
            multistep(c, i)
        } else {
            (1.0, 0.0)
        };
        let a = -(ap * expm1_cr(-c.h[i]));
        let u = Update {
            x: sp / si,
            x0: a * d0,
            x0_prev: a * d1,
            ..Default::default()
        };
        p.step(c, i, u, second_order);
    }
}

/// `sde_dpmsolver++_1` / `_2M`:
/// `x = (s_p/s_i) e^-h x - a_p expm1(-2h) D + s_p sqrt(-expm1(-2h)) z`.
pub fn sde_dpmpp(p: &mut Steps, c: &Coeffs, loop_i: &[usize], second_order: bool) {
    for &i in loop_i {
        let (ap, sp, si, h) = (c.alpha[i - 1], c.sigma[i - 1], c.sigma[i], c.h[i]);
        let (d0, d1) = if second_order {
            multistep(c, i)
        } else {
            (1.0, 0.0)
        };
        let e2 = expm1_cr(-2.0 * h);
        let a = -(ap * e2);
        let u = Update {
            x: sp / si * exp_cr(-h),
            x0: a * d0,
            x0_prev: a * d1,
            z: Some(sp * (-e2).sqrt()),
            ..Default::default()
        };
        p.step(c, i, u, second_order);
    }
}

/// Records the whole `sample` loop of `solver` after the start op.
/// `ContinuousRectifiedFlow.sample`'s Euler step: `x = x + (t_i - t_{i-1}) v`,
/// the network's velocity v used as it is (the step kernel's velocity flag).
pub fn rectified_flow(p: &mut Steps, c: &Coeffs, loop_i: &[usize]) {
    for &i in loop_i {
        let (NetTime::Float(ti), NetTime::Float(tp)) = (c.time[i], c.time[i - 1]) else {
            unreachable!("a flow's times are continuous")
        };
        let u = Update {
            x: 1.0,
            eps: ti - tp,
            ..Default::default()
        };
        p.step(c, i, u, false);
    }
}

/// Records `solver`'s loop; `Euler` is rectified flow's (the caller checks
/// that the process and solver go together).
pub fn record(solver: Solver, p: &mut Steps, c: &Coeffs, diffusion_x: usize) {
    let l = loop_indices(c.steps(), diffusion_x);
    match solver {
        Solver::Euler => rectified_flow(p, c, &l),
        Solver::Heun => unreachable!("Heun is EDM's (cd::program records it)"),
        Solver::Ddpm => ddpm(p, c, &l),
        Solver::Ddim => ddim(p, c, &l),
        Solver::OdeDpm1 => ode_dpm1(p, c, &l),
        Solver::OdeDpmpp1 => ode_dpmpp(p, c, &l, false),
        Solver::OdeDpmpp2M => ode_dpmpp(p, c, &l, true),
        Solver::SdeDpm1 => sde_dpm1(p, c, &l),
        Solver::SdeDpmpp1 => sde_dpmpp(p, c, &l, false),
        Solver::SdeDpmpp2M => sde_dpmpp(p, c, &l, true),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn uniform_steps_match_torch() {
        assert_eq!(uniform_steps(4, 6), [0, 0, 1, 2, 3, 4]);
        assert_eq!(uniform_steps(999, 6), [0, 199, 399, 599, 799, 999]);
        assert_eq!(uniform_steps(4, 4), [0, 1, 2, 4]);
    }

    #[test]
    fn cosine_table_matches_spec() {
        let (_, a, s) = tables(NoiseSchedule::Cosine, 5);
        let want_a = [0.999979, 0.919875, 0.702186, 0.379471, 0.008416];
        let want_s = [0.006422, 0.392212, 0.711994, 0.925204, 0.999965];
        for k in 0..5 {
            assert!((a[k] - want_a[k]).abs() < 1e-6, "{a:?}");
            assert!((s[k] - want_s[k]).abs() < 1e-6, "{s:?}");
        }
    }

    #[test]
    fn ddpm_draws_no_noise_at_the_last_step() {
        let (_, a, s) = tables(NoiseSchedule::Cosine, 5);
        let c = Coeffs::new(uniform_steps(4, 6), &a, &s);
        let mut p = Steps::default();
        record(Solver::Ddpm, &mut p, &c, 2);
        // 5 loop steps + 2 Diffusion-X repeats; draws only at i > 1.
        assert_eq!(p.evaluations(), 7);
        assert_eq!(p.draws() - 1, 4);
        let mut q = Steps::default();
        record(Solver::SdeDpmpp2M, &mut q, &c, 0);
        assert_eq!(q.draws() - 1, 5);
    }
}
