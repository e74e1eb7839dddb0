//! Decision Diffuser (upstream `anuragajay/decision-diffuser`,
//! `GaussianInvDynDiffusion`; docs/decision-diffuser.md): a returns-
//! conditioned DDPM planner over observation trajectories with an
//! inverse-dynamics head giving the action.
//!
//! A discrete-time DDPM with its own schedule tables, so it is a model type
//! of its own rather than another sampler of the sigma-parametrised
//! [`crate::engine`]. One `sample` call records the whole chain (initial
//! draw, N steps of both CFG halves as one doubled batch, the fused step
//! update and inpainting) as one encoder, one compute pass, one submit and
//! one readback; the inverse-dynamics MLP (three small layers on two rows of
//! the plan) then runs on the host.

use crate::error::{Error, Result};
use crate::gpu::{gemm::GemmCaps, CallStats, Dispatch, Gpu, Kernel, Recorder};
use crate::model::temporal_unet::{Input, NetBuffers, TemporalUnet, TemporalUnetConfig};
use crate::weights::{Expected, ModelFile, ModelMeta};
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::path::Path;
use std::sync::{Arc, Mutex};

/// `__metadata__.architecture` of a Decision Diffuser model file.
pub const ARCHITECTURE: &str = "dd_temporal_unet";

/// The diffusion buffers of `GaussianInvDynDiffusion`, all `[N]`.
pub const SCHEDULE_BUFFERS: &[&str] = &[
    "betas",
    "alphas_cumprod",
    "alphas_cumprod_prev",
    "sqrt_alphas_cumprod",
    "sqrt_one_minus_alphas_cumprod",
    "log_one_minus_alphas_cumprod",
    "sqrt_recip_alphas_cumprod",
    "sqrt_recipm1_alphas_cumprod",
    "posterior_variance",
    "posterior_log_variance_clipped",
    "posterior_mean_coef1",
    "posterior_mean_coef2",
];

/// `__metadata__.config` of a `dd_temporal_unet` model file.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct DdConfig {
    /// `observation_dim` (O).
    pub obs_dim: usize,
    /// `action_dim` (A).
    pub action_dim: usize,
    /// `horizon` (H), not in the checkpoint.
    pub horizon: usize,
    pub dim: usize,
    pub dim_mults: Vec<usize>,
    /// `hidden_dim` of the inverse-dynamics MLP.
    pub inv_hidden: usize,
    /// `n_timesteps` (N).
    pub n_timesteps: usize,
    /// The returns value upstream's evaluation conditions on (`test_ret`).
    #[serde(default = "default_returns")]
    pub test_ret: f32,
}

fn default_returns() -> f32 {
    0.9
}

impl DdConfig {
    pub fn unet(&self) -> TemporalUnetConfig {
        TemporalUnetConfig {
            obs_dim: self.obs_dim,
            horizon: self.horizon,
            dim: self.dim,
            dim_mults: self.dim_mults.clone(),
        }
    }

    /// Shape problems upstream would fail on, one message.
    pub fn validate(&self) -> std::result::Result<(), String> {
        let mut bad: Vec<String> = self.unet().validate().err().into_iter().collect();
        if self.action_dim == 0 || self.inv_hidden == 0 {
            bad.push("action_dim and inv_hidden must be positive".into());
        }
        if self.n_timesteps == 0 {
            bad.push("n_timesteps must be positive".into());
        }
        if !self.test_ret.is_finite() {
            bad.push(format!("test_ret {} must be finite", self.test_ret));
        }
        if bad.is_empty() {
            Ok(())
        } else {
            Err(bad.join("; "))
        }
    }

    /// Every tensor of `GaussianInvDynDiffusion.state_dict()`.
    pub fn expected_tensors(&self) -> Vec<Expected> {
        let (o, a, h) = (self.obs_dim, self.action_dim, self.inv_hidden);
        let mut e = self.unet().expected_tensors();
        for (name, n, k) in [
            ("inv_model.0", h, 2 * o),
            ("inv_model.2", h, h),
            ("inv_model.4", a, h),
        ] {
            e.push(Expected::required(format!("{name}.weight"), &[n, k]));
            e.push(Expected::required(format!("{name}.bias"), &[n]));
        }
        for b in SCHEDULE_BUFFERS {
            e.push(Expected::required(*b, &[self.n_timesteps]));
        }
        // Training-only loss weights; converters may drop them.
        e.push(Expected::optional("loss_fn.weights", &[self.horizon, o]));
        e
    }
}

/// One planning call. Tensors are row-major f32 in the model's normalised space.
#[derive(Clone, Debug)]
pub struct DdRequest<'a> {
    /// [B, O]: the current state, imposed at horizon position 0.
    pub cond_obs: &'a [f32],
    /// [B] (or [B, 1]): the returns each row is conditioned on.
    pub returns: &'a [f32],
    pub batch: usize,
    /// Classifier-free guidance w; `None`: the model's default.
    pub guidance: Option<f32>,
    /// [B, H, O] standard-normal start (scaled by 0.5 here); else drawn from the seed.
    pub x_noise: Option<&'a [f32]>,
    /// [N, B, H, O]: row k is the draw of loop iteration k (t = N-1-k); else drawn.
    pub step_noise: Option<&'a [f32]>,
    pub seed: u64,
    /// Also return every state of the chain (upstream `return_diffusion`).
    pub return_chain: bool,
}

/// What a planning call returns.
#[derive(Clone, Debug)]
pub struct DdOutput {
    /// [B, H, O]: the planned trajectory (row 0 equals `cond_obs`).
    pub samples: Vec<f32>,
    /// [B, 2 O]: `cat[samples[:, 0], samples[:, 1]]`.
    pub obs_comb: Vec<f32>,
    /// [B, A]: the inverse-dynamics action (normalised space).
    pub actions: Vec<f32>,
    /// [B, N + 1, H, O] when asked: the inpainted start, then each step's state.
    pub chain: Option<Vec<f32>>,
    pub stats: CallStats,
}

/// Both network passes of one guided step, with every module's output.
#[derive(Clone, Debug)]
pub struct EpsOutput {
    /// [B, H, O] each.
    pub eps_cond: Vec<f32>,
    pub eps_uncond: Vec<f32>,
    /// (upstream module name under `model.`, cond [B, C, L], uncond [B, C, L]).
    pub activations: Vec<(String, Vec<f32>, Vec<f32>)>,
}

struct Schedule {
    sqrt_recip: Vec<f32>,
    sqrt_recipm1: Vec<f32>,
    coef1: Vec<f32>,
    coef2: Vec<f32>,
    log_var: Vec<f32>,
}

impl Schedule {
    /// The step's noise std, `(t > 0) * exp(0.5 * log_var[t])` as torch (f32).
    fn std(&self, t: usize) -> f32 {
        if t == 0 {
            0.0
        } else {
            ((0.5 * self.log_var[t]) as f64).exp() as f32
        }
    }
}

#[derive(Clone, Copy, PartialEq, Eq, Hash)]
struct PlanKey {
    batch: usize,
    passes: usize,
    noise_slots: usize,
    chain: bool,
}

/// Buffers and bind groups of one (batch, passes, noise source, chain).
struct Plan {
    arena: wgpu::Buffer,
    remb: wgpu::Buffer,
    rowt: wgpu::Buffer,
    recorder: Recorder,
    bind_groups: Vec<wgpu::BindGroup>,
    net_bg: usize,
    ddpm_bg: usize,
    rng_bg: usize,
    x_off: u32,
    noise_off: u32,
    cond_off: u32,
    chain_off: u32,
    dispatches: Vec<Dispatch>,
    #[allow(dead_code)]
    buffers: (wgpu::Buffer, wgpu::Buffer),
}

/// A Decision Diffuser model loaded onto a device.
pub struct DecisionDiffuser {
    gpu: Arc<Gpu>,
    pub meta: ModelMeta,
    pub cfg: DdConfig,
    pub net: TemporalUnet,
    sched: Schedule,
    inv: Vec<(Vec<f32>, Vec<f32>, usize, usize)>,
    gemm: GemmCaps,
    plans: Mutex<HashMap<PlanKey, Arc<Mutex<Plan>>>>,
}

fn finite(name: &str, v: &[f32]) -> Result<()> {
    match v.iter().position(|x| !x.is_finite()) {
        None => Ok(()),
        Some(i) => Err(Error::input(
            name,
            format!(
                "value at flat index {i} is {}: expected finite numbers",
                v[i]
            ),
        )),
    }
}

/// [B, H, O] -> [B, O, H] (the network's channels-first rows).
fn to_channels_first(x: &[f32], b: usize, h: usize, o: usize) -> Vec<f32> {
    let mut out = vec![0.0; x.len()];
    for r in 0..b {
        for t in 0..h {
            for c in 0..o {
                out[(r * o + c) * h + t] = x[(r * h + t) * o + c];
            }
        }
    }
    out
}

/// [B, C, L] -> [B, L, C].
fn to_channels_last(x: &[f32], b: usize, c: usize, l: usize) -> Vec<f32> {
    let mut out = vec![0.0; x.len()];
    for r in 0..b {
        for ch in 0..c {
            for t in 0..l {
                out[(r * l + t) * c + ch] = x[(r * c + ch) * l + t];
            }
        }
    }
    out
}

impl DecisionDiffuser {
    pub fn open(gpu: Arc<Gpu>, path: impl AsRef<Path>) -> Result<Self> {
        let file = ModelFile::open(path)?;
        Self::from_file(gpu, &file)
    }

    pub fn from_file(gpu: Arc<Gpu>, file: &ModelFile) -> Result<Self> {
        let bad = |reason: String| Error::BadMetadata {
            path: file.path.clone(),
            reason,
        };
        if file.meta.architecture != ARCHITECTURE {
            return Err(bad(format!(
                "architecture {:?} is not a Decision Diffuser model ({ARCHITECTURE:?})",
                file.meta.architecture
            )));
        }
        let cfg: DdConfig = serde_json::from_value(file.meta.config.clone())
            .map_err(|e| bad(format!("config of a {ARCHITECTURE} model: {e}")))?;
        cfg.validate().map_err(bad)?;
        let g = file.meta.diffusion.guidance;
        if !g.is_finite() {
            return Err(bad(format!("default guidance {g} must be finite")));
        }
        file.check(&cfg.expected_tensors())?;
        let get = |n: &str| -> Result<Vec<f32>> { Ok(file.get(n)?.data.clone()) };
        let sched = Schedule {
            sqrt_recip: get("sqrt_recip_alphas_cumprod")?,
            sqrt_recipm1: get("sqrt_recipm1_alphas_cumprod")?,
            coef1: get("posterior_mean_coef1")?,
            coef2: get("posterior_mean_coef2")?,
            log_var: get("posterior_log_variance_clipped")?,
        };
        let (o, a, h) = (cfg.obs_dim, cfg.action_dim, cfg.inv_hidden);
        let mut inv = Vec::new();
        for (name, n, k) in [
            ("inv_model.0", h, 2 * o),
            ("inv_model.2", h, h),
            ("inv_model.4", a, h),
        ] {
            inv.push((
                get(&format!("{name}.weight"))?,
                get(&format!("{name}.bias"))?,
                n,
                k,
            ));
        }
        let net = TemporalUnet::load(&gpu, file, cfg.unet(), cfg.n_timesteps)?;
        Ok(DecisionDiffuser {
            gemm: GemmCaps::of(&gpu),
            gpu,
            meta: file.meta.clone(),
            cfg,
            net,
            sched,
            inv,
            plans: Mutex::new(HashMap::new()),
        })
    }

    pub fn gpu(&self) -> &Arc<Gpu> {
        &self.gpu
    }

    /// `inv_model(obs_comb)`: [B, 2 O] -> [B, A]. Linear, ReLU, Linear,
    /// ReLU, Linear with f64 accumulation, f32 between layers as torch.
    pub fn inverse_dynamics(&self, obs_comb: &[f32]) -> Vec<f32> {
        let k0 = 2 * self.cfg.obs_dim;
        obs_comb
            .chunks(k0)
            .flat_map(|row| {
                let mut x: Vec<f32> = row.to_vec();
                for (i, (w, b, n, k)) in self.inv.iter().enumerate() {
                    x = (0..*n)
                        .map(|r| {
                            let s = b[r] as f64
                                + w[r * k..(r + 1) * k]
                                    .iter()
                                    .zip(&x)
                                    .map(|(&a, &v)| a as f64 * v as f64)
                                    .sum::<f64>();
                            let s = s as f32;
                            if i + 1 < self.inv.len() {
                                s.max(0.0)
                            } else {
                                s
                            }
                        })
                        .collect();
                }
                x
            })
            .collect()
    }

    fn plan(&self, key: PlanKey) -> Result<Arc<Mutex<Plan>>> {
        let mut plans = self.plans.lock().unwrap();
        if let Some(p) = plans.get(&key) {
            return Ok(p.clone());
        }
        let gpu = &self.gpu;
        let c = &self.cfg;
        let b = key.batch;
        let rows = b * key.passes;
        let n = b * c.obs_dim * c.horizon;
        let steps = c.n_timesteps;
        let net_floats = self.net.arena_floats(rows);
        let x_off = net_floats;
        let noise_off = x_off + n;
        let cond_off = noise_off + key.noise_slots * n;
        let chain_off = cond_off + b * c.obs_dim;
        let total = chain_off + if key.chain { (steps + 1) * n } else { 0 };
        let bytes = total as u64 * 4;
        if bytes > gpu.max_binding() || total > u32::MAX as usize / 2 {
            return Err(Error::TooLarge(format!(
                "a batch of {b} ({} network rows) needs a {bytes}-byte activation arena; this \
                 device binds at most {} bytes: use a smaller batch",
                rows,
                gpu.max_binding()
            )));
        }
        let arena = gpu.storage("dd arena", bytes);
        let remb = gpu.storage("returns embedding", (b * c.dim * 4) as u64);
        let rowt = gpu.storage("row timesteps", (rows * 4) as u64);
        let buffers = self.net.plan_buffers(gpu, rows);
        let records = (steps * (self.net.dispatches_per_eval() + 2) + 2) as u64;
        let recorder = Recorder::new(gpu.clone(), records);
        let mut plan = Plan {
            arena,
            remb,
            rowt,
            recorder,
            bind_groups: Vec::new(),
            net_bg: 0,
            ddpm_bg: 0,
            rng_bg: 0,
            x_off: x_off as u32,
            noise_off: noise_off as u32,
            cond_off: cond_off as u32,
            chain_off: chain_off as u32,
            dispatches: Vec::new(),
            buffers,
        };
        self.rebind(&mut plan);
        let plan = Arc::new(Mutex::new(plan));
        plans.insert(key, plan.clone());
        Ok(plan)
    }

    fn rebind(&self, plan: &mut Plan) {
        let gpu = &self.gpu;
        let params = &plan.recorder.params;
        plan.bind_groups.clear();
        plan.net_bg = self.net.bind(
            gpu,
            params,
            &NetBuffers {
                arena: &plan.arena,
                e: &plan.buffers.0,
                tb: &plan.buffers.1,
                remb: &plan.remb,
                rowt: &plan.rowt,
            },
            &mut plan.bind_groups,
        );
        plan.ddpm_bg = plan.bind_groups.len();
        plan.bind_groups
            .push(gpu.bind(Kernel::Ddpm, params, &[&plan.arena]));
        plan.rng_bg = plan.bind_groups.len();
        plan.bind_groups
            .push(gpu.bind(Kernel::Rng, params, &[&plan.arena]));
    }

    fn check_common(
        &self,
        cond_or_x: (&str, &[f32], usize),
        returns: &[f32],
        batch: usize,
    ) -> Result<()> {
        if batch == 0 {
            return Err(Error::input("batch", "is 0: expected at least one row"));
        }
        let (name, v, per) = cond_or_x;
        if v.len() != batch * per {
            return Err(Error::input(
                name,
                format!(
                    "has {} values: expected {} (batch {batch} x {per})",
                    v.len(),
                    batch * per
                ),
            ));
        }
        finite(name, v)?;
        if returns.len() != batch {
            return Err(Error::input(
                "returns",
                format!(
                    "has {} values: expected one per batch row ({batch})",
                    returns.len()
                ),
            ));
        }
        finite("returns", returns)
    }

    /// One planning run (upstream `conditional_sample` + the evaluation's
    /// inverse dynamics): one submit, one readback.
    pub fn sample(&self, r: &DdRequest) -> Result<DdOutput> {
        let c = &self.cfg;
        let (b, h, o) = (r.batch, c.horizon, c.obs_dim);
        let steps = c.n_timesteps;
        self.check_common(("cond_obs", r.cond_obs, o), r.returns, b)?;
        let n = b * h * o;
        if let Some(x) = r.x_noise {
            if x.len() != n {
                return Err(Error::input(
                    "x_noise",
                    format!(
                        "has {} values: expected [B={b}, H={h}, O={o}] = {n}",
                        x.len()
                    ),
                ));
            }
            finite("x_noise", x)?;
        }
        if let Some(z) = r.step_noise {
            if z.len() != steps * n {
                return Err(Error::input(
                    "step_noise",
                    format!(
                        "has {} values: expected [N={steps}, B={b}, H={h}, O={o}] = {}",
                        z.len(),
                        steps * n
                    ),
                ));
            }
            finite("step_noise", z)?;
        }
        if r.x_noise.is_some() != r.step_noise.is_some() {
            return Err(Error::input(
                if r.x_noise.is_some() {
                    "step_noise"
                } else {
                    "x_noise"
                },
                "give both x_noise and step_noise, or neither (then both are drawn from the seed)",
            ));
        }
        let w = r.guidance.unwrap_or(self.meta.diffusion.guidance);
        if !w.is_finite() || w.abs() > 1e3 {
            return Err(Error::option(
                "guidance",
                format!("{w}: expected a finite number within +-1000"),
            ));
        }
        // w = 1 is the conditional pass alone, w = 0 the unconditional one
        // (upstream runs both and combines; the results differ by rounding).
        let (passes, cond_rows) = if w == 1.0 {
            (1, b)
        } else if w == 0.0 {
            (1, 0)
        } else {
            (2, b)
        };
        let injected = r.x_noise.is_some();
        let key = PlanKey {
            batch: b,
            passes,
            noise_slots: if injected { steps + 1 } else { 1 },
            chain: r.return_chain,
        };
        let plan = self.plan(key)?;
        let mut plan = plan.lock().unwrap();
        let plan = &mut *plan;

        let q = &self.gpu.queue;
        q.write_buffer(
            &plan.remb,
            0,
            bytemuck::cast_slice(&self.net.returns_table(r.returns)),
        );
        q.write_buffer(
            &plan.arena,
            plan.cond_off as u64 * 4,
            bytemuck::cast_slice(r.cond_obs),
        );
        if let (Some(x), Some(z)) = (r.x_noise, r.step_noise) {
            let mut all = to_channels_first(x, b, h, o);
            for k in 0..steps {
                all.extend(to_channels_first(&z[k * n..(k + 1) * n], b, h, o));
            }
            q.write_buffer(
                &plan.arena,
                plan.noise_off as u64 * 4,
                bytemuck::cast_slice(&all),
            );
        }

        plan.dispatches.clear();
        let rows = b * passes;
        let no_chain = u32::MAX;
        let chain_at = |k: usize| {
            if r.return_chain {
                plan.chain_off + (k * n) as u32
            } else {
                no_chain
            }
        };
        let mut ds = Vec::with_capacity(plan.recorder_capacity_hint(steps, &self.net));
        let noise_at = |k: usize, ds: &mut Vec<Dispatch>| -> u32 {
            if injected {
                plan.noise_off + (k * n) as u32
            } else {
                ds.push(Dispatch::new(
                    Kernel::Rng,
                    plan.rng_bg,
                    &[
                        n as u32,
                        (h * o) as u32,
                        0,
                        k as u32,
                        r.seed as u32,
                        (r.seed >> 32) as u32,
                        plan.noise_off,
                        1f32.to_bits(),
                    ],
                    n as u64,
                ));
                plan.noise_off
            }
        };
        let step = |mode: u32, t: usize, noise: u32, chain: u32| {
            self.step_dispatch(plan, b, passes, w, (mode, t), noise, chain)
        };
        let z0 = noise_at(0, &mut ds);
        ds.push(step(0, 0, z0, chain_at(0)));
        let input = Input {
            off: plan.x_off,
            batch: b,
        };
        for k in 0..steps {
            let t = steps - 1 - k;
            self.net.encode(
                &self.gemm,
                plan.net_bg,
                rows,
                cond_rows,
                t,
                false,
                input,
                &mut ds,
            );
            let z = noise_at(k + 1, &mut ds);
            ds.push(step(1, t, z, chain_at(k + 1)));
        }
        plan.dispatches = ds;
        if !plan.recorder.ensure_capacity(plan.dispatches.len() as u64) {
            self.rebind(plan);
        }
        let mut outputs = vec![(&plan.arena, plan.x_off as u64 * 4, n as u64 * 4)];
        if r.return_chain {
            outputs.push((
                &plan.arena,
                plan.chain_off as u64 * 4,
                ((steps + 1) * n) as u64 * 4,
            ));
        }
        let out = plan
            .recorder
            .run(&plan.bind_groups, &plan.dispatches, &outputs)?;
        let mut stats = plan.recorder.stats;
        stats.evals = steps;
        stats.chunks = 1;
        stats.network_dispatches = steps * self.net.dispatches_per_eval();
        let samples = to_channels_last(&out[..n], b, o, h);
        let chain = r.return_chain.then(|| {
            // [N+1, B, O, H] -> [B, N+1, H, O].
            let per = h * o;
            let mut ch = vec![0.0; (steps + 1) * n];
            for k in 0..=steps {
                let s = to_channels_last(&out[n + k * n..n + (k + 1) * n], b, o, h);
                for row in 0..b {
                    ch[(row * (steps + 1) + k) * per..(row * (steps + 1) + k + 1) * per]
                        .copy_from_slice(&s[row * per..(row + 1) * per]);
                }
            }
            ch
        });
        let obs_comb: Vec<f32> = (0..b)
            .flat_map(|row| samples[row * h * o..row * h * o + 2 * o].to_vec())
            .collect();
        let actions = self.inverse_dynamics(&obs_comb);
        Ok(DdOutput {
            samples,
            obs_comb,
            actions,
            chain,
            stats,
        })
    }

    /// The fused DDPM update (mode 1) at timestep t, or the chain's start
    /// (mode 0), for `batch` rows whose eps the network wrote for `passes` halves.
    #[allow(clippy::too_many_arguments)]
    fn step_dispatch(
        &self,
        plan: &Plan,
        batch: usize,
        passes: usize,
        w: f32,
        (mode, t): (u32, usize),
        noise: u32,
        chain: u32,
    ) -> Dispatch {
        let (h, o) = (self.cfg.horizon, self.cfg.obs_dim);
        let n = batch * h * o;
        let s = &self.sched;
        let (sr, srm1, c1, c2, std) = if mode == 0 {
            (0.0, 0.0, 0.0, 0.0, 0.0)
        } else {
            (
                s.sqrt_recip[t],
                s.sqrt_recipm1[t],
                s.coef1[t],
                s.coef2[t],
                s.std(t),
            )
        };
        Dispatch::new(
            Kernel::Ddpm,
            plan.ddpm_bg,
            &[
                n as u32,
                (o * h) as u32,
                h as u32,
                o as u32,
                batch as u32,
                passes as u32,
                mode,
                plan.x_off,
                self.net.eps_offset(batch * passes),
                noise,
                plan.cond_off,
                chain,
                w.to_bits(),
                sr.to_bits(),
                srm1.to_bits(),
                c1.to_bits(),
                c2.to_bits(),
                std.to_bits(),
            ],
            n as u64,
        )
    }

    /// One upstream `p_sample` at timestep `t` from `x_t` [B, H, O] with the
    /// step's standard-normal draw `noise` [B, H, O], then the inpainting of
    /// row 0 with `cond_obs` (`x_prev` of the p_sample_step fixtures), both
    /// CFG passes at guidance `w`. One submit.
    pub fn p_sample(
        &self,
        x_t: &[f32],
        cond_obs: &[f32],
        returns: &[f32],
        t: usize,
        noise: &[f32],
        w: f32,
    ) -> Result<Vec<f32>> {
        let c = &self.cfg;
        let (h, o) = (c.horizon, c.obs_dim);
        let b = returns.len();
        self.check_common(("cond_obs", cond_obs, o), returns, b)?;
        for (name, v) in [("x_t", x_t), ("noise", noise)] {
            if v.len() != b * h * o {
                return Err(Error::input(
                    name,
                    format!("has {} values: expected [B={b}, H={h}, O={o}]", v.len()),
                ));
            }
            finite(name, v)?;
        }
        if t >= c.n_timesteps {
            return Err(Error::input(
                "t",
                format!("timestep {t}: expected 0 to {}", c.n_timesteps - 1),
            ));
        }
        if !w.is_finite() {
            return Err(Error::option(
                "guidance",
                format!("{w}: expected a finite number"),
            ));
        }
        let key = PlanKey {
            batch: b,
            passes: 2,
            noise_slots: 1,
            chain: false,
        };
        let plan = self.plan(key)?;
        let mut plan = plan.lock().unwrap();
        let plan = &mut *plan;
        let q = &self.gpu.queue;
        q.write_buffer(
            &plan.remb,
            0,
            bytemuck::cast_slice(&self.net.returns_table(returns)),
        );
        q.write_buffer(
            &plan.arena,
            plan.cond_off as u64 * 4,
            bytemuck::cast_slice(cond_obs),
        );
        let mut state = to_channels_first(x_t, b, h, o);
        state.extend(to_channels_first(noise, b, h, o));
        q.write_buffer(
            &plan.arena,
            plan.x_off as u64 * 4,
            bytemuck::cast_slice(&state),
        );
        debug_assert_eq!(plan.noise_off as usize, plan.x_off as usize + b * h * o);
        let mut ds = Vec::new();
        let input = Input {
            off: plan.x_off,
            batch: b,
        };
        self.net
            .encode(&self.gemm, plan.net_bg, 2 * b, b, t, false, input, &mut ds);
        ds.push(self.step_dispatch(plan, b, 2, w, (1, t), plan.noise_off, u32::MAX));
        plan.dispatches = ds;
        if !plan.recorder.ensure_capacity(plan.dispatches.len() as u64) {
            self.rebind(plan);
        }
        let n = b * h * o;
        let out = plan.recorder.run(
            &plan.bind_groups,
            &plan.dispatches,
            &[(&plan.arena, plan.x_off as u64 * 4, n as u64 * 4)],
        )?;
        Ok(to_channels_last(&out, b, o, h))
    }

    /// The two network passes of a guided step on `x` [B, H, O], row i at
    /// timestep `t[i]` with returns `returns[i]`, and every module's output
    /// (a diagnostic of the network alone; one submit).
    pub fn eps(&self, x: &[f32], t: &[usize], returns: &[f32]) -> Result<EpsOutput> {
        let c = &self.cfg;
        let (h, o) = (c.horizon, c.obs_dim);
        let b = t.len();
        self.check_common(("x", x, h * o), returns, b)?;
        if let Some(&bad) = t.iter().find(|&&v| v >= c.n_timesteps) {
            return Err(Error::input(
                "t",
                format!("timestep {bad}: expected 0 to {}", c.n_timesteps - 1),
            ));
        }
        let key = PlanKey {
            batch: b,
            passes: 2,
            noise_slots: 1,
            chain: false,
        };
        let plan = self.plan(key)?;
        let mut plan = plan.lock().unwrap();
        let plan = &mut *plan;
        let rows = 2 * b;
        let q = &self.gpu.queue;
        q.write_buffer(
            &plan.remb,
            0,
            bytemuck::cast_slice(&self.net.returns_table(returns)),
        );
        let rowt: Vec<u32> = t.iter().chain(t).map(|&v| v as u32).collect();
        q.write_buffer(&plan.rowt, 0, bytemuck::cast_slice(&rowt));
        q.write_buffer(
            &plan.arena,
            plan.x_off as u64 * 4,
            bytemuck::cast_slice(&to_channels_first(x, b, h, o)),
        );
        let mut ds = Vec::new();
        let input = Input {
            off: plan.x_off,
            batch: b,
        };
        self.net
            .encode(&self.gemm, plan.net_bg, rows, b, 0, true, input, &mut ds);
        plan.dispatches = ds;
        if !plan.recorder.ensure_capacity(plan.dispatches.len() as u64) {
            self.rebind(plan);
        }
        let floats = self.net.arena_floats(rows);
        let out = plan.recorder.run(
            &plan.bind_groups,
            &plan.dispatches,
            &[(&plan.arena, 0, floats as u64 * 4)],
        )?;
        let view = |off: usize, bs: usize, c: usize, l: usize, half: usize| -> Vec<f32> {
            (half * b..(half + 1) * b)
                .flat_map(|row| out[off + row * bs..off + row * bs + c * l].to_vec())
                .collect()
        };
        let e = self.net.eps_offset(rows) as usize;
        let eps_cond = to_channels_last(&view(e, h * o, o, h, 0), b, o, h);
        let eps_uncond = to_channels_last(&view(e, h * o, o, h, 1), b, o, h);
        let activations = self
            .net
            .module_outputs(rows)
            .into_iter()
            .map(|(name, off, bs, c, l)| (name, view(off, bs, c, l, 0), view(off, bs, c, l, 1)))
            .collect();
        Ok(EpsOutput {
            eps_cond,
            eps_uncond,
            activations,
        })
    }
}

impl Plan {
    fn recorder_capacity_hint(&self, steps: usize, net: &TemporalUnet) -> usize {
        steps * (net.dispatches_per_eval() + 2) + 2
    }
}
