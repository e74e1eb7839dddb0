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
//! one readback (by default: see `Submits`); the inverse-dynamics MLP (three small layers on two rows of
//! the plan) then runs on the host.

use crate::engine::MAX_GUIDANCE;
use crate::error::{finite, Error, Result};
use crate::gpu::{gemm::GemmCaps, CallStats, Dispatch, Gpu, Kernel, Recorder};
use crate::model::temporal_unet::{Input, NetBuffers, TemporalUnet, TemporalUnetConfig};
use crate::weights::{Expected, ModelFile, ModelMeta};
use serde::{Deserialize, Serialize};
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
    /// TemporalUnet's `kernel_size` (files from before it was read: 5).
    /// Written only when not 5, so such files still load in older builds.
    #[serde(
        default = "crate::model::temporal_unet::default_kernel",
        skip_serializing_if = "crate::model::temporal_unet::is_default_kernel"
    )]
    pub kernel_size: usize,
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
            kernel_size: self.kernel_size,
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
        // The inverse dynamics read the first two states of the plan.
        if self.horizon < 2 {
            bad.push(format!(
                "horizon {}: expected at least 2 (the inverse dynamics take states 0 and 1)",
                self.horizon
            ));
        }
        if !(self.test_ret.is_finite() && self.test_ret.abs() <= MAX_RETURN) {
            bad.push(format!(
                "test_ret {} must be a finite return within +-{MAX_RETURN:e}",
                self.test_ret
            ));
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
#[derive(Clone, Debug, Default)]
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
    /// Keys the GPU's Philox draws when no noise is given: counter (element
    /// of the row in [O, H] order, global batch row, draw), draw 0 for x_K
    /// and k + 1 for loop iteration k, so a row's plan does not depend on
    /// the batch size or the chunking.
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
    /// With profiling on ([`DecisionDiffuser::set_profiling`]): (kernel,
    /// variant, seconds) per dispatch, in order; empty otherwise.
    pub profile: Vec<(Kernel, u32, f64)>,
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
    /// Noise draws held at once: N + 1 when given, else 1 (drawn per step).
    noise_slots: usize,
    chain: bool,
}

/// One chunk of a batch: batch rows `b0..b0 + batch`, with an arena that
/// fits one storage binding.
struct Chunk {
    b0: usize,
    batch: usize,
    arena: wgpu::Buffer,
    remb: wgpu::Buffer,
    rowt: wgpu::Buffer,
    /// The trunk's Mish(e) rows, time biases and GEMM-convolution scratch.
    buffers: crate::model::unet1d::TrunkScratch,
    net_bg: usize,
    ddpm_bg: usize,
    rng_bg: usize,
    x_off: u32,
    noise_off: u32,
    cond_off: u32,
    chain_off: u32,
}

/// Buffers and bind groups of one (batch, passes, noise source, chain),
/// built on first use and reused by every later call with the same key.
struct Plan {
    chunks: Vec<Chunk>,
    recorder: Recorder,
    bind_groups: Vec<wgpu::BindGroup>,
    dispatches: Vec<Dispatch>,
}

/// A Decision Diffuser model loaded onto a device.
pub struct DecisionDiffuser {
    /// GL: the turn for freeing this model's buffers (see `DropTurn`);
    /// first and last so every other field drops between them.
    _turn_take: crate::gpu::DropTurn,
    gpu: Arc<Gpu>,
    pub meta: ModelMeta,
    pub cfg: DdConfig,
    pub net: TemporalUnet,
    sched: Schedule,
    inv: Vec<(Vec<f32>, Vec<f32>, usize, usize)>,
    gemm: GemmCaps,
    plans: crate::gpu::PlanCache<PlanKey, Plan>,
    /// Bytes of the buffers created at load (weights and tables).
    weight_bytes: u64,
    /// Time every dispatch of later calls (`DdOutput::profile`).
    profiling: std::sync::atomic::AtomicBool,
    _turn_give: crate::gpu::DropTurn,
}

/// The largest |return| a call takes (see `check_common`).
pub const MAX_RETURN: f32 = 1e6;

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

    /// Every check loading `file` makes before the device: architecture,
    /// config, default guidance and tensors.
    pub fn check_file(file: &ModelFile) -> Result<DdConfig> {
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
        // Checked as a call's guidance is.
        let g = file.meta.diffusion.guidance;
        if !g.is_finite() || g.abs() > MAX_GUIDANCE {
            return Err(bad(format!(
                "default guidance {g}: expected a finite number within +-{MAX_GUIDANCE}"
            )));
        }
        // The chain is always upstream's full DDPM: metadata that says
        // otherwise (hand-edited) would be shown by `info` and not run.
        let d = &file.meta.diffusion;
        if d.sampler != "ddpm" || d.steps != cfg.n_timesteps {
            return Err(bad(format!(
                "sampler {:?} with {} steps: a Decision Diffuser model runs its full DDPM chain \
                 (expected sampler \"ddpm\" and steps = n_timesteps = {})",
                d.sampler, d.steps, cfg.n_timesteps
            )));
        }
        file.check(&cfg.expected_tensors())?;
        Ok(cfg)
    }

    pub fn from_file(gpu: Arc<Gpu>, file: &ModelFile) -> Result<Self> {
        // GL: one API call at a time (Gpu::serial).
        let serial_gpu = gpu.clone();
        let _serial = serial_gpu.serial();
        gpu.check_alive("loading a model")?;
        let bytes_before = gpu.created.bytes();
        let cfg = Self::check_file(file)?;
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
        let weight_bytes = gpu.created.bytes().saturating_sub(bytes_before);
        Ok(DecisionDiffuser {
            _turn_take: crate::gpu::DropTurn::Take(gpu.clone()),
            _turn_give: crate::gpu::DropTurn::Give(gpu.clone()),
            weight_bytes,
            gemm: GemmCaps::of(&gpu),
            gpu,
            meta: file.meta.clone(),
            cfg,
            net,
            sched,
            inv,
            plans: Default::default(),
            profiling: Default::default(),
        })
    }

    /// GPU memory a planning call of `batch` rows allocates (guided, GPU
    /// noise), measured by building that call's buffers once; they are
    /// dropped again.
    pub fn memory_report(&self, batch: usize) -> Result<serde_json::Value> {
        // GL: one API call at a time (Gpu::serial).
        let _serial = self.gpu.serial();
        if batch == 0 {
            return Err(Error::input("batch", "is 0: expected at least one row"));
        }
        crate::engine::check_result_size(batch, self.cfg.horizon * self.cfg.obs_dim)?;
        let key = PlanKey {
            batch,
            passes: 2,
            noise_slots: 1,
            chain: false,
        };
        crate::gpu::call_memory(
            &self.gpu,
            batch,
            self.weight_bytes,
            || self.build_plan(key),
            |p| p.chunks.len(),
        )
    }

    /// Drops the buffers and bind groups built for earlier call shapes
    /// (the next call of each shape builds them again).
    pub fn clear_plans(&self) {
        // GL: one API call at a time (Gpu::serial).
        let _serial = self.gpu.serial();
        self.plans.clear();
    }

    /// Keeps the buffers of at most `n` call shapes (default
    /// [`crate::gpu::DEFAULT_PLANS`]), dropping the least recently used; 0
    /// counts as 1, since a call's own buffers stay until the next call.
    pub fn set_plan_capacity(&self, n: usize) {
        // GL: one API call at a time (Gpu::serial).
        let _serial = self.gpu.serial();
        self.plans.set_capacity(n);
    }

    /// Call shapes whose buffers are held now.
    pub fn cached_plans(&self) -> usize {
        self.plans.len()
    }

    /// How this model's calls are submitted: `submits().set_dispatches_per_submit`
    /// bounds each submit, and `submits().cancel()` (from any thread) ends
    /// the calls in flight at their next submit boundary.
    pub fn submits(&self) -> &Arc<crate::gpu::Submits> {
        &self.plans.submits
    }

    /// Time every dispatch of later `sample` calls with timestamp queries
    /// (where the adapter has them): `DdOutput::profile`.
    pub fn set_profiling(&self, on: bool) {
        self.profiling
            .store(on, std::sync::atomic::Ordering::Relaxed);
    }

    pub fn gpu(&self) -> &Arc<Gpu> {
        &self.gpu
    }

    /// `inv_model(obs_comb)`: [B, 2 O] -> [B, A]. Linear, ReLU, Linear,
    /// ReLU, Linear with f64 accumulation, f32 between layers as torch.
    pub fn inverse_dynamics(&self, obs_comb: &[f32]) -> Result<Vec<f32>> {
        let k0 = 2 * self.cfg.obs_dim;
        if obs_comb.is_empty() || !obs_comb.len().is_multiple_of(k0) {
            return Err(Error::input(
                "obs_comb",
                format!(
                    "has {} values: expected [B, 2 x obs_dim = {k0}] with B >= 1",
                    obs_comb.len()
                ),
            ));
        }
        // ReLU's max(0) would turn a NaN into a plausible action.
        crate::error::finite("obs_comb", obs_comb)?;
        Ok(obs_comb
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
            .collect())
    }

    /// Arena floats of a chunk of `batch` rows: the network's rows, then x,
    /// the noise slots, the current state and the optional chain.
    fn arena_floats(&self, key: &PlanKey, batch: usize) -> usize {
        let n = batch * self.cfg.obs_dim * self.cfg.horizon;
        self.net.arena_floats(batch * key.passes)
            + (1 + key.noise_slots) * n
            + batch * self.cfg.obs_dim
            + if key.chain {
                (self.cfg.n_timesteps + 1) * n
            } else {
                0
            }
    }

    /// Batch rows per chunk: the most whose arena fits one binding.
    fn chunk_rows(&self, key: &PlanKey) -> Result<usize> {
        // The arena, or the trunk's largest scratch buffer, per batch row.
        let scratch = self.net.trunk.scratch_floats_per_row() * key.passes;
        let per_row = self.arena_floats(key, 1).max(scratch) as u64 * 4;
        let limit = self.gpu.max_binding().min(u32::MAX as u64 / 2);
        let rows = (limit / per_row) as usize;
        if rows == 0 {
            return Err(Error::TooLarge(format!(
                "one batch row needs a {per_row}-byte activation arena; this device binds at \
                 most {} bytes ({})",
                self.gpu.max_binding(),
                self.gpu.adapter.name
            )));
        }
        Ok(rows.min(key.batch))
    }

    fn plan(&self, key: PlanKey) -> Result<Arc<Mutex<Plan>>> {
        self.plans.get_or_build(key, || self.build_plan(key))
    }

    /// The buffers and bind groups of one call shape.
    fn build_plan(&self, key: PlanKey) -> Result<Plan> {
        let gpu = &self.gpu;
        let c = &self.cfg;
        let per_chunk = self.chunk_rows(&key)?;
        let mut chunks = Vec::new();
        let mut b0 = 0;
        let before = gpu.created.bytes();
        let n_chunks = key.batch.div_ceil(per_chunk);
        while b0 < key.batch {
            let b = per_chunk.min(key.batch - b0);
            let n = b * c.obs_dim * c.horizon;
            let x_off = self.net.arena_floats(b * key.passes);
            let noise_off = x_off + n;
            let cond_off = noise_off + key.noise_slots * n;
            let chain_off = cond_off + b * c.obs_dim;
            chunks.push(Chunk {
                b0,
                batch: b,
                arena: gpu.storage("dd arena", self.arena_floats(&key, b) as u64 * 4),
                remb: gpu.storage("returns embedding", (b * c.dim * 4) as u64),
                rowt: gpu.storage("row timesteps", (b * key.passes * 4) as u64),
                buffers: self.net.plan_buffers(gpu, b * key.passes),
                net_bg: 0,
                ddpm_bg: 0,
                rng_bg: 0,
                x_off: x_off as u32,
                noise_off: noise_off as u32,
                cond_off: cond_off as u32,
                chain_off: chain_off as u32,
            });
            b0 += b;
            // Every chunk holds buffers of its own: once the first is built
            // (counted on the device's tally, so another thread's buffers
            // meanwhile count too: an estimate), all of them and the result
            // (read back and copied) must fit.
            if chunks.len() == 1 {
                let per = gpu.created.bytes().saturating_sub(before);
                let result = (key.batch * c.horizon * (c.obs_dim + c.action_dim) * 4) as u64;
                gpu.check_fits(
                    &format!("a call of batch {}", key.batch),
                    per * n_chunks as u64 + 2 * result,
                )?;
            }
        }
        // The first chunk is the largest (the most GEMM convolutions).
        let rows = chunks[0].batch * key.passes;
        let per_chain = c.n_timesteps * (self.net.dispatches_per_eval(rows) + 2) + 2;
        let recorder = Recorder::new(gpu.clone(), (per_chain * chunks.len()) as u64)
            .with_submits(self.plans.submits.clone());
        let mut plan = Plan {
            chunks,
            recorder,
            bind_groups: Vec::new(),
            dispatches: Vec::new(),
        };
        self.rebind(&mut plan);
        Ok(plan)
    }

    /// (Re)creates every bind group; only when buffers were (re)allocated.
    fn rebind(&self, plan: &mut Plan) {
        let gpu = &self.gpu;
        let params = &plan.recorder.params;
        plan.bind_groups.clear();
        for ch in &mut plan.chunks {
            ch.net_bg = self.net.bind(
                gpu,
                params,
                &NetBuffers {
                    arena: &ch.arena,
                    e: &ch.buffers.e,
                    tb: &ch.buffers.tb,
                    cols: &ch.buffers.cols,
                    conv_out: &ch.buffers.conv_out,
                    remb: &ch.remb,
                    rowt: &ch.rowt,
                },
                &mut plan.bind_groups,
            );
            ch.ddpm_bg = plan.bind_groups.len();
            plan.bind_groups
                .push(gpu.bind(Kernel::Ddpm, params, &[&ch.arena]));
            ch.rng_bg = plan.bind_groups.len();
            plan.bind_groups
                .push(gpu.bind(Kernel::Rng, params, &[&ch.arena]));
        }
    }

    /// Runs the plan's dispatches (one submit by default); returns, per chunk, the
    /// regions `region(chunk)` names as (offset, floats), read back once.
    fn run(
        &self,
        plan: &mut Plan,
        region: impl Fn(&Chunk) -> Vec<(u32, usize)>,
    ) -> Result<Vec<Vec<Vec<f32>>>> {
        if !plan.recorder.ensure_capacity(plan.dispatches.len() as u64) {
            self.rebind(plan);
        }
        let mut outputs = Vec::new();
        let mut sizes = Vec::new();
        for ch in &plan.chunks {
            let regions = region(ch);
            for &(off, floats) in &regions {
                outputs.push((&ch.arena, off as u64 * 4, floats as u64 * 4));
            }
            sizes.push(regions.iter().map(|r| r.1).collect::<Vec<_>>());
        }
        plan.recorder.profiling = self.profiling.load(std::sync::atomic::Ordering::Relaxed);
        let flat = plan
            .recorder
            .run(&plan.bind_groups, &plan.dispatches, &outputs)?;
        let mut at = 0;
        Ok(sizes
            .into_iter()
            .map(|s| {
                s.into_iter()
                    .map(|floats| {
                        at += floats;
                        flat[at - floats..at].to_vec()
                    })
                    .collect()
            })
            .collect())
    }

    /// Writes each chunk's rows of `returns` (as Mish(returns_emb)) and
    /// `cond_obs`, and `state(chunk)` at x_off.
    fn upload(
        &self,
        plan: &Plan,
        returns: &[f32],
        cond_obs: &[f32],
        state: impl Fn(&Chunk) -> Vec<f32>,
    ) {
        let q = &self.gpu.queue;
        let o = self.cfg.obs_dim;
        for ch in &plan.chunks {
            let rows = ch.b0..ch.b0 + ch.batch;
            q.write_buffer(
                &ch.remb,
                0,
                bytemuck::cast_slice(&self.net.returns_table(&returns[rows.clone()])),
            );
            q.write_buffer(
                &ch.arena,
                ch.cond_off as u64 * 4,
                bytemuck::cast_slice(&cond_obs[rows.start * o..rows.end * o]),
            );
            let s = state(ch);
            if !s.is_empty() {
                q.write_buffer(&ch.arena, ch.x_off as u64 * 4, bytemuck::cast_slice(&s));
            }
        }
    }
    fn check_common(
        &self,
        cond_or_x: (&str, &[f32], usize),
        returns: &[f32],
        batch: usize,
    ) -> Result<()> {
        let (name, v, per) = cond_or_x;
        if batch == 0 {
            return Err(Error::input(
                "batch",
                format!("is 0 (`{name}` has no rows): expected at least one sample"),
            ));
        }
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
        if let Some(i) = returns.iter().position(|r| !r.is_finite()) {
            return Err(Error::input(
                "returns",
                format!(
                    "value at flat index {i} is {}: expected finite numbers",
                    returns[i]
                ),
            ));
        }
        // Upstream's returns are normalised (test_ret 0.9); far beyond that
        // the returns MLP and GroupNorm lose float32 precision (upstream
        // itself gives NaN near 1e20), so such a return would be garbage.
        if let Some(r) = returns.iter().find(|r| r.abs() > MAX_RETURN) {
            return Err(Error::input(
                "returns",
                format!(
                    "has {}: expected a normalised return within +-{MAX_RETURN:e}",
                    crate::error::show(*r)
                ),
            ));
        }
        Ok(())
    }

    /// One planning run (upstream `conditional_sample` + the evaluation's
    /// inverse dynamics): one submit (by default) and one readback, whatever the chunking.
    pub fn sample(&self, r: &DdRequest) -> Result<DdOutput> {
        // A cancel from here on ends this call (Submits::cancel).
        let call = self.plans.submits.generation();
        // GL: one API call at a time (Gpu::serial).
        let _serial = self.gpu.serial();
        let c = &self.cfg;
        let (b, h, o) = (r.batch, c.horizon, c.obs_dim);
        let steps = c.n_timesteps;
        crate::engine::check_result_size(b, h * o)?;
        self.check_common(("cond_obs", r.cond_obs, o), r.returns, b)?;
        let per = h * o;
        let n = b * per;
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
        let w =
            crate::engine::checked_guidance("guidance", r.guidance, self.meta.diffusion.guidance)?;
        let (passes, cond) = crate::engine::guidance_passes(w);
        let key = PlanKey {
            batch: b,
            passes,
            noise_slots: if r.x_noise.is_some() { steps + 1 } else { 1 },
            chain: r.return_chain,
        };
        let plan = self.plan(key)?;
        let mut plan = plan.lock().unwrap();
        let plan = &mut *plan;

        // Given noise: this chunk's rows of every draw, channels-first, in
        // the slots after x (the first is x_K's).
        let noise = |ch: &Chunk| -> Vec<f32> {
            let (Some(x), Some(z)) = (r.x_noise, r.step_noise) else {
                return Vec::new();
            };
            let rows = ch.b0 * per..(ch.b0 + ch.batch) * per;
            let mut all = vec![0.0; ch.batch * per];
            all.extend(to_channels_first(&x[rows.clone()], ch.batch, h, o));
            for k in 0..steps {
                let zk = &z[k * n..(k + 1) * n];
                all.extend(to_channels_first(&zk[rows.clone()], ch.batch, h, o));
            }
            all
        };
        // Given noise is staged in host memory by write_buffer until the
        // submit, after a channels-first copy per chunk: at most twice its
        // size, checked now the plan's own buffers exist.
        crate::gpu::check_given_noise(r.x_noise, r.step_noise, 2, || {
            format!(
                "the given x_noise/step_noise of a call of batch {}",
                r.batch
            )
        })?;
        self.upload(plan, r.returns, r.cond_obs, noise);

        let mut ds = std::mem::take(&mut plan.dispatches);
        ds.clear();
        for ch in &plan.chunks {
            let nc = (ch.batch * per) as u32;
            let chain_at = |k: usize| {
                if r.return_chain {
                    ch.chain_off + k as u32 * nc
                } else {
                    u32::MAX
                }
            };
            // Draw k (0: x_K, k + 1: loop iteration k) for this chunk's rows.
            let noise_at = |k: usize, ds: &mut Vec<Dispatch>| -> u32 {
                if r.x_noise.is_some() {
                    return ch.noise_off + k as u32 * nc;
                }
                ds.push(Dispatch::new(
                    Kernel::Rng,
                    ch.rng_bg,
                    &[
                        nc,
                        per as u32,
                        ch.b0 as u32,
                        k as u32,
                        r.seed as u32,
                        (r.seed >> 32) as u32,
                        ch.noise_off,
                        1f32.to_bits(),
                    ],
                    nc as u64,
                ));
                ch.noise_off
            };
            let z0 = noise_at(0, &mut ds);
            ds.push(self.step_dispatch(ch, passes, w, (0, 0), z0, chain_at(0)));
            let input = Input {
                off: ch.x_off,
                batch: ch.batch,
            };
            let cond_rows = if cond { ch.batch } else { 0 };
            for k in 0..steps {
                let t = steps - 1 - k;
                self.net.encode(
                    &self.gemm,
                    ch.net_bg,
                    ch.batch * passes,
                    cond_rows,
                    t,
                    false,
                    input,
                    &mut ds,
                );
                let z = noise_at(k + 1, &mut ds);
                ds.push(self.step_dispatch(ch, passes, w, (1, t), z, chain_at(k + 1)));
            }
        }
        plan.dispatches = ds;
        plan.recorder.call = Some(call);
        let chain = r.return_chain;
        let out = self.run(plan, |ch| {
            let nc = ch.batch * per;
            let mut v = vec![(ch.x_off, nc)];
            if chain {
                v.push((ch.chain_off, (steps + 1) * nc));
            }
            v
        })?;
        let profile = plan.recorder.kernel_profile(&plan.dispatches);
        let mut stats = plan.recorder.stats;
        stats.evals = steps;
        stats.chunks = plan.chunks.len();
        stats.network_dispatches = (plan.chunks.iter())
            .map(|ch| steps * self.net.dispatches_per_eval(ch.batch * passes))
            .sum();

        let mut samples = Vec::with_capacity(n);
        let mut chain_out = r.return_chain.then(|| vec![0.0; (steps + 1) * n]);
        for (ch, regions) in plan.chunks.iter().zip(&out) {
            samples.extend(to_channels_last(&regions[0], ch.batch, o, h));
            if let Some(all) = chain_out.as_mut() {
                // [N+1, b, O, H] -> [B, N+1, H, O].
                let nc = ch.batch * per;
                for k in 0..=steps {
                    let s = to_channels_last(&regions[1][k * nc..(k + 1) * nc], ch.batch, o, h);
                    for row in 0..ch.batch {
                        let at = ((ch.b0 + row) * (steps + 1) + k) * per;
                        all[at..at + per].copy_from_slice(&s[row * per..(row + 1) * per]);
                    }
                }
            }
        }
        crate::error::finite_output("samples", &samples)?;
        let obs_comb: Vec<f32> = (0..b)
            .flat_map(|row| samples[row * per..row * per + 2 * o].to_vec())
            .collect();
        let actions = self.inverse_dynamics(&obs_comb)?;
        crate::error::finite_output("actions", &actions)?;
        Ok(DdOutput {
            samples,
            obs_comb,
            actions,
            chain: chain_out,
            stats,
            profile,
        })
    }

    /// The fused DDPM update (mode 1) at timestep t, or the chain's start
    /// (mode 0), for a chunk whose eps the network wrote for `passes` halves.
    fn step_dispatch(
        &self,
        ch: &Chunk,
        passes: usize,
        w: f32,
        (mode, t): (u32, usize),
        noise: u32,
        chain: u32,
    ) -> Dispatch {
        let (h, o) = (self.cfg.horizon, self.cfg.obs_dim);
        let n = ch.batch * h * o;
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
            ch.ddpm_bg,
            &[
                n as u32,
                (o * h) as u32,
                h as u32,
                o as u32,
                ch.batch as u32,
                passes as u32,
                mode,
                ch.x_off,
                self.net.eps_offset(ch.batch * passes),
                noise,
                ch.cond_off,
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
        let per = h * o;
        let b = returns.len();
        self.check_common(("cond_obs", cond_obs, o), returns, b)?;
        for (name, v) in [("x_t", x_t), ("noise", noise)] {
            if v.len() != b * per {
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
        // x then its noise slot, which follows it.
        self.upload(plan, returns, cond_obs, |ch| {
            let rows = ch.b0 * per..(ch.b0 + ch.batch) * per;
            let mut s = to_channels_first(&x_t[rows.clone()], ch.batch, h, o);
            s.extend(to_channels_first(&noise[rows], ch.batch, h, o));
            s
        });
        let mut ds = Vec::new();
        for ch in &plan.chunks {
            let input = Input {
                off: ch.x_off,
                batch: ch.batch,
            };
            self.net.encode(
                &self.gemm,
                ch.net_bg,
                2 * ch.batch,
                ch.batch,
                t,
                false,
                input,
                &mut ds,
            );
            ds.push(self.step_dispatch(ch, 2, w, (1, t), ch.noise_off, u32::MAX));
        }
        plan.dispatches = ds;
        let out = self.run(plan, |ch| vec![(ch.x_off, ch.batch * per)])?;
        Ok(plan
            .chunks
            .iter()
            .zip(&out)
            .flat_map(|(ch, r)| to_channels_last(&r[0], ch.batch, o, h))
            .collect())
    }

    /// The two network passes of a guided step on `x` [B, H, O], row i at
    /// timestep `t[i]` with returns `returns[i]`, and every module's output
    /// (a diagnostic of the network alone; one submit).
    pub fn eps(&self, x: &[f32], t: &[usize], returns: &[f32]) -> Result<EpsOutput> {
        let c = &self.cfg;
        let (h, o) = (c.horizon, c.obs_dim);
        let per = h * o;
        let b = t.len();
        self.check_common(("x", x, per), returns, b)?;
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
        let cond_obs = vec![0.0; b * o];
        self.upload(plan, returns, &cond_obs, |ch| {
            to_channels_first(&x[ch.b0 * per..(ch.b0 + ch.batch) * per], ch.batch, h, o)
        });
        let q = &self.gpu.queue;
        let mut ds = Vec::new();
        for ch in &plan.chunks {
            // Both halves of row i at t[i].
            let rt = &t[ch.b0..ch.b0 + ch.batch];
            let rowt: Vec<u32> = rt.iter().chain(rt).map(|&v| v as u32).collect();
            q.write_buffer(&ch.rowt, 0, bytemuck::cast_slice(&rowt));
            let input = Input {
                off: ch.x_off,
                batch: ch.batch,
            };
            self.net.encode(
                &self.gemm,
                ch.net_bg,
                2 * ch.batch,
                ch.batch,
                0,
                true,
                input,
                &mut ds,
            );
        }
        plan.dispatches = ds;
        let out = self.run(plan, |ch| vec![(0, self.net.arena_floats(2 * ch.batch))])?;
        // (off, bs, c, l) views of one chunk's arena, its cond or uncond half.
        let mut eps_cond = Vec::new();
        let mut eps_uncond = Vec::new();
        let mut acts: Vec<(String, Vec<f32>, Vec<f32>)> = Vec::new();
        for (ch, r) in plan.chunks.iter().zip(&out) {
            let arena = &r[0];
            let rows = 2 * ch.batch;
            let view = |off: usize, bs: usize, c: usize, l: usize, half: usize| -> Vec<f32> {
                (half * ch.batch..(half + 1) * ch.batch)
                    .flat_map(|row| arena[off + row * bs..off + row * bs + c * l].to_vec())
                    .collect()
            };
            let e = self.net.eps_offset(rows) as usize;
            eps_cond.extend(to_channels_last(&view(e, per, o, h, 0), ch.batch, o, h));
            eps_uncond.extend(to_channels_last(&view(e, per, o, h, 1), ch.batch, o, h));
            for (i, (name, off, bs, c, l)) in self.net.module_outputs(rows).into_iter().enumerate()
            {
                if acts.len() <= i {
                    acts.push((name, Vec::new(), Vec::new()));
                }
                acts[i].1.extend(view(off, bs, c, l, 0));
                acts[i].2.extend(view(off, bs, c, l, 1));
            }
        }
        Ok(EpsOutput {
            eps_cond,
            eps_uncond,
            activations: acts,
        })
    }
}

impl std::fmt::Debug for DecisionDiffuser {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("DecisionDiffuser")
            .field("architecture", &self.meta.architecture)
            .field("cfg", &self.cfg)
            .finish_non_exhaustive()
    }
}
