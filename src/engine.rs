//! A loaded model and its sample call: validate the request, record the
//! sampler's program, expand it into dispatches for every chunk of the
//! batch, run it as one pass and one submit, read x0 back once.

use crate::diffusion::program::{NoiseSource, Op, Program, Slot, X};
use crate::diffusion::samplers::{self, Sampler, SamplerOptions};
use crate::diffusion::schedule::{self, Schedule};
use crate::error::{finite, Error, Result};
use crate::gpu::{CallStats, Dispatch, Gpu, Kernel, Recorder};
use crate::model::{self, Activations, ChunkInputs, Dims, EvalArgs, Network};
use crate::policy::Normalizer;
use crate::weights::{ModelFile, ModelMeta};
use std::path::Path;
use std::sync::{Arc, Mutex};

/// Most denoising steps a call may ask for.
pub const MAX_STEPS: usize = 10_000;

/// `Ok` when a result of `rows` x `per_row` values is within
/// [`MAX_RESULT_VALUES`] (checked: no wrap-around), else `TooLarge`.
pub fn check_result_size(rows: usize, per_row: usize) -> Result<()> {
    match rows.checked_mul(per_row.max(1)) {
        Some(n) if n <= MAX_RESULT_VALUES => Ok(()),
        _ => Err(Error::TooLarge(format!(
            "a batch of {rows} rows of {per_row} values: the result would exceed \
             {MAX_RESULT_VALUES} values; split it into several calls"
        ))),
    }
}

/// Largest classifier-free guidance weight, either sign (every engine's).
pub const MAX_GUIDANCE: f32 = 1e3;

/// Largest `sigma_max`: its noise (several sigma) stays within the inputs'
/// +-1e8 model-space range.
pub const MAX_SIGMA: f32 = 1e6;

/// The most values one call's result may hold (2^32: 16 GiB of x0); a
/// larger batch is refused rather than allocated until memory runs out.
pub const MAX_RESULT_VALUES: usize = 1 << 32;

/// A model loaded onto a device: load once, sample many (from many threads).
pub struct Model {
    /// GL: the turn for freeing this model's buffers (see `DropTurn`);
    /// first and last so every other field drops between them.
    _turn_take: crate::gpu::DropTurn,
    gpu: Arc<Gpu>,
    pub meta: ModelMeta,
    pub net: Box<dyn Network>,
    pub normalizer: Normalizer,
    plans: crate::gpu::PlanCache<PlanKey, Plan>,
    /// Caps the rows of one chunk below what the device allows (tests).
    max_chunk_rows: Option<usize>,
    /// Time every dispatch of later calls (`SampleOutput::profile`).
    profiling: std::sync::atomic::AtomicBool,
    _turn_give: crate::gpu::DropTurn,
}

/// Everything a sample call takes. Tensors are row-major f32 in model space.
#[derive(Clone, Debug, Default)]
pub struct SampleRequest<'a> {
    /// [B, t, S] with 1 <= t <= T (a shorter history at episode start).
    /// The history length t is `obs.len() / (batch * S)`, so `batch` must
    /// be the rows actually passed: B environments, not one environment's
    /// window split into rows.
    pub obs: &'a [f32],
    /// [B, G, S].
    pub goal: &'a [f32],
    pub batch: usize,
    /// Starting point [B, t, A], already scaled by sigma_max; else drawn from the seed.
    pub x_init: Option<&'a [f32]>,
    /// The standard-normal draws [steps x draws, B, t, A] in the order the
    /// sampler takes them (`SamplerInfo::draws_per_step`: 2 for dpmpp_sde,
    /// else 1, used or not); else drawn from the seed.
    pub step_noise: Option<&'a [f32]>,
    pub settings: Settings,
}

/// Sampler settings; `None` takes the model file's default.
#[derive(Clone, Debug, Default)]
pub struct Settings {
    pub sampler: Option<String>,
    pub schedule: Option<String>,
    pub steps: Option<usize>,
    pub sigma_min: Option<f32>,
    pub sigma_max: Option<f32>,
    pub rho: Option<f32>,
    pub guidance: Option<f32>,
    pub seed: u64,
    pub options: SamplerOptions,
}

/// What a sample call returns.
#[derive(Clone, Debug)]
pub struct SampleOutput {
    /// [B, t, A]: the sampler's raw output, model space, unclipped.
    pub x0: Vec<f32>,
    /// [B, A]: the last window position, clipped and mapped to environment units.
    pub actions: Vec<f32>,
    pub t: usize,
    pub sigmas: Vec<f32>,
    pub stats: CallStats,
    /// With profiling on: (kernel, variant, seconds) per dispatch, in order.
    pub profile: Vec<(Kernel, u32, f64)>,
}

/// The resolved settings of one call.
#[derive(Clone, Debug)]
pub struct Resolved {
    pub sampler: Sampler,
    pub schedule: Schedule,
    pub steps: usize,
    pub sigmas: Vec<f32>,
    /// The scale of the drawn start (upstream `randn * sigma_max`), which
    /// is sigmas[0] only for the schedules that start at sigma_max.
    pub sigma_max: f32,
    pub guidance: f32,
}

#[derive(Clone, Copy, PartialEq, Eq, Hash)]
struct PlanKey {
    batch: usize,
    t: usize,
    passes: usize,
}

struct Chunk {
    b0: usize,
    rows: usize,
    obs: wgpu::Buffer,
    goal: wgpu::Buffer,
    state: wgpu::Buffer,
    state_slots: u32,
}

/// Buffers and bind groups for one (batch, history length, passes); built on
/// first use and reused by every later call with the same key.
struct Plan {
    chunks: Vec<Chunk>,
    act: Activations,
    recorder: Recorder,
    bind_groups: Vec<wgpu::BindGroup>,
    /// First of the network's shared bind groups.
    layers: usize,
    /// Per chunk: (network, solver, rng) bind group indices.
    chunk_bgs: Vec<[usize; 3]>,
    dispatches: Vec<Dispatch>,
}

impl Model {
    pub fn open(gpu: Arc<Gpu>, path: impl AsRef<Path>) -> Result<Model> {
        let file = ModelFile::open(path)?;
        Self::from_file(gpu, &file)
    }

    pub fn from_file(gpu: Arc<Gpu>, file: &ModelFile) -> Result<Model> {
        // GL: one API call at a time (Gpu::serial).
        let serial_gpu = gpu.clone();
        let _serial = serial_gpu.serial();
        gpu.check_alive("loading a model")?;
        let arch = file.meta.architecture.as_str();
        // DDPM / CleanDiffuser planners have their own sampling loops, not a
        // k-diffusion denoiser's.
        let other = if arch == crate::dd::ARCHITECTURE {
            Some("a Decision Diffuser model: load it with scoreflow::dd::DecisionDiffuser")
        } else if crate::cd::ARCHITECTURES.contains(&arch) {
            Some("a CleanDiffuser model: load it with scoreflow::cd::CleanDiffuser")
        } else {
            None
        };
        if let Some(what) = other {
            return Err(Error::BadMetadata {
                path: file.path.clone(),
                reason: format!("{arch} is {what}"),
            });
        }
        check_defaults(file)?;
        let net = model::load(&gpu, file)?;
        let dims = net.dims();
        let normalizer = Normalizer::from_file(file, dims.obs_dim, dims.action_dim)?;
        let total: u64 = file.tensors.values().map(|t| t.data.len() as u64 * 4).sum();
        if total > gpu.limits.max_buffer_size.saturating_mul(64) {
            return Err(Error::TooLarge(format!("{total} bytes of weights")));
        }
        Ok(Model {
            _turn_take: crate::gpu::DropTurn::Take(gpu.clone()),
            _turn_give: crate::gpu::DropTurn::Give(gpu.clone()),
            gpu,
            meta: file.meta.clone(),
            net,
            normalizer,
            plans: Default::default(),
            max_chunk_rows: None,
            profiling: Default::default(),
        })
    }

    /// Caps the batch rows per chunk (to test chunking on small batches).
    pub fn set_max_chunk_rows(&mut self, rows: Option<usize>) {
        self.max_chunk_rows = rows;
        self.plans.clear();
    }

    /// Later calls also time each dispatch on the device, where the adapter
    /// offers timestamps inside passes (`Gpu::timestamps`); it costs a little.
    pub fn set_profiling(&self, on: bool) {
        self.profiling
            .store(on, std::sync::atomic::Ordering::Relaxed);
    }

    /// How this model's calls are submitted: `submits().set_dispatches_per_submit`
    /// bounds each submit, and `submits().cancel()` (from any thread) ends
    /// the calls in flight at their next submit boundary.
    pub fn submits(&self) -> &Arc<crate::gpu::Submits> {
        &self.plans.submits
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

    pub fn gpu(&self) -> &Arc<Gpu> {
        &self.gpu
    }

    /// The shapes of the model's inputs and outputs.
    pub fn dims(&self) -> Dims {
        self.net.dims()
    }

    /// Resolves a call's settings against the model's defaults and checks them.
    pub fn resolve(&self, s: &Settings) -> Result<Resolved> {
        resolve_settings(&self.meta.diffusion, s)
    }

    /// Validates the request's tensors; returns the history length t.
    fn check_request(&self, r: &SampleRequest) -> Result<usize> {
        let c = self.net.dims();
        let b = r.batch;
        if b == 0 {
            return Err(Error::input("batch", "is 0: expected at least one row"));
        }
        // Sizes in checked arithmetic: a huge batch must not wrap around
        // into a length that some small slice happens to match. The obs
        // check comes first: a batch that disagrees with its obs is that
        // mistake, not a call too large.
        let times = |a: usize, k: usize| {
            a.checked_mul(k)
                .ok_or_else(|| Error::TooLarge(format!("a batch of {b} rows")))
        };
        let per_obs = b.checked_mul(c.obs_dim);
        if c.obs_dim == 0 {
            // An unconditional model: x spans the whole window.
            if !r.obs.is_empty() || !r.goal.is_empty() {
                return Err(Error::input(
                    "obs",
                    "given, but this model takes no observations or goals",
                ));
            }
        } else if per_obs.is_none_or(|p| r.obs.is_empty() || !r.obs.len().is_multiple_of(p)) {
            return Err(Error::input(
                "obs",
                format!(
                    "has {} values: expected [B={b}, t, S={}] with 1 <= t <= {}",
                    r.obs.len(),
                    c.obs_dim,
                    c.obs_seq_len
                ),
            ));
        }
        let t = match per_obs {
            Some(p) if c.obs_dim > 0 => r.obs.len() / p,
            _ => c.obs_seq_len,
        };
        if t > c.obs_seq_len {
            return Err(Error::input(
                "obs",
                format!(
                    "has a history of {t} steps: the model's window is {}",
                    c.obs_seq_len
                ),
            ));
        }
        check_result_size(b, c.obs_seq_len * c.action_dim)?;
        let goal_len = times(b, c.goal_seq_len * c.obs_dim)?;
        if r.goal.len() != goal_len {
            let why = if c.goal_seq_len == 0 {
                " (the model has no goal tokens, G = 0: goal conditioning off or a goal \
                 window of 0; pass an empty goal)"
            } else {
                ""
            };
            return Err(Error::input(
                "goal",
                format!(
                    "has {} values: expected [B={b}, G={}, S={}] = {goal_len}{why}",
                    r.goal.len(),
                    c.goal_seq_len,
                    c.obs_dim
                ),
            ));
        }
        let n = times(b, t * c.action_dim)?;
        finite("obs", r.obs)?;
        finite("goal", r.goal)?;
        if let Some(x) = r.x_init {
            if x.len() != n {
                return Err(Error::input(
                    "x_init",
                    format!(
                        "has {} values: expected [B={b}, t={t}, A={}] = {n}",
                        x.len(),
                        c.action_dim
                    ),
                ));
            }
            finite("x_init", x)?;
        }
        Ok(t)
    }

    /// One sampling run for the whole batch: one submit, one readback.
    pub fn sample(&self, r: &SampleRequest) -> Result<SampleOutput> {
        // A cancel from here on ends this call (Submits::cancel).
        let call = self.plans.submits.generation();
        // GL: one API call at a time (Gpu::serial).
        let _serial = self.gpu.serial();
        let t = self.check_request(r)?;
        let res = self.resolve(&r.settings)?;
        let c = self.net.dims();
        let n_row = t * c.action_dim;
        let noise_rows = res.steps * res.sampler.info().draws_per_step;
        if let Some(noise) = r.step_noise {
            let want = noise_rows * r.batch * n_row;
            if noise.len() != want {
                return Err(Error::input(
                    "step_noise",
                    format!(
                        "has {} values: expected [steps={}{}, B={}, t={t}, A={}] = {want}",
                        noise.len(),
                        res.steps,
                        match res.sampler.info().draws_per_step {
                            1 => String::new(),
                            k => format!(" x {k} draws"),
                        },
                        r.batch,
                        c.action_dim
                    ),
                ));
            }
            finite("step_noise", noise)?;
        }
        let (passes, cond) = guidance_passes(res.guidance);

        // The sampler's program; given noise occupies slots 1..=steps.
        let noise = match r.step_noise {
            Some(_) => NoiseSource::Given {
                first: 1,
                rows: noise_rows as u32,
            },
            None => NoiseSource::Generated,
        };
        let reserved = if r.step_noise.is_some() {
            noise_rows as u32
        } else {
            0
        };
        let mut program = Program::new(noise, reserved);
        samplers::record(res.sampler, &mut program, &res.sigmas, &r.settings.options);

        let key = PlanKey {
            batch: r.batch,
            t,
            passes,
        };
        let plan = self.plan(key, program.slots)?;
        let mut plan = plan.lock().unwrap();
        let plan = &mut *plan;
        if program.slots > plan.chunks[0].state_slots {
            let rows = plan.chunks.iter().map(|c| c.rows).max().unwrap_or(0);
            if self.chunk_rows(key.t, key.passes, program.slots) >= rows {
                self.check_fits(key, program.slots)?;
                self.grow_state(plan, key, program.slots);
            } else {
                // The chunks would outgrow a binding with these slots: the
                // shape's plan is rebuilt with smaller ones.
                *plan = self.build_plan(key, program.slots)?;
            }
        }

        // Given noise is staged in host memory by write_buffer until the
        // submit: checked now the plan's own buffers exist (the plan's
        // check counts obs and goal's staging, not these).
        crate::gpu::check_given_noise(r.x_init, r.step_noise, 1, || {
            format!("the given x_init/step_noise of a call of batch {}", r.batch)
        })?;
        // Uploads: queue writes land before the one submit below.
        let q = &self.gpu.queue;
        let (s_dim, g_len) = (c.obs_dim, c.goal_seq_len * c.obs_dim);
        for ch in &plan.chunks {
            let rows = ch.b0..ch.b0 + ch.rows;
            q.write_buffer(
                &ch.obs,
                0,
                bytemuck::cast_slice(&r.obs[rows.start * t * s_dim..rows.end * t * s_dim]),
            );
            q.write_buffer(
                &ch.goal,
                0,
                bytemuck::cast_slice(&r.goal[rows.start * g_len..rows.end * g_len]),
            );
            let n = (ch.rows * n_row) as u64 * 4;
            if let Some(x) = r.x_init {
                q.write_buffer(
                    &ch.state,
                    0,
                    bytemuck::cast_slice(&x[rows.start * n_row..rows.end * n_row]),
                );
            }
            if let Some(noise) = r.step_noise {
                for s in 0..noise_rows {
                    let base = s * r.batch * n_row;
                    let src = &noise[base + rows.start * n_row..base + rows.end * n_row];
                    q.write_buffer(&ch.state, (1 + s) as u64 * n, bytemuck::cast_slice(src));
                }
            }
        }

        // Dispatches, chunk after chunk.
        let fused = program.fused();
        plan.dispatches.clear();
        let sigma_max = res.sigma_max;
        for (ci, ch) in plan.chunks.iter().enumerate() {
            let [net_bg, state_bg, rng_bg] = plan.chunk_bgs[ci];
            let n = (ch.rows * n_row) as u32;
            let off = |s: Slot| s.0 * n;
            if r.x_init.is_none() {
                plan.dispatches.push(rng(
                    rng_bg,
                    n,
                    n_row,
                    ch.b0,
                    0,
                    r.settings.seed,
                    off(X),
                    sigma_max,
                ));
            }
            for (op, update) in &fused {
                match op {
                    Op::Denoise { x, sigma, out } => self.net.encode(
                        &EvalArgs {
                            rows: ch.rows * passes,
                            batch: ch.rows,
                            cond_rows: if cond { ch.rows } else { 0 },
                            passes,
                            t,
                            x_off: off(*x),
                            out_off: off(*out),
                            sigma: *sigma,
                            sigma_data: self.meta.diffusion.sigma_data,
                            guidance: res.guidance,
                            update: *update,
                            chunk_bg: net_bg,
                            layers_bg: plan.layers,
                        },
                        &mut plan.dispatches,
                    ),
                    Op::Combine { out, terms } => {
                        let mut offs = [0u32; 4];
                        let mut coefs = [0u32; 4];
                        for (k, (cf, s)) in terms.iter().enumerate() {
                            offs[k] = off(*s);
                            coefs[k] = cf.to_bits();
                        }
                        let mut params = vec![n, terms.len() as u32, off(*out), 0];
                        params.extend_from_slice(&offs);
                        params.extend_from_slice(&coefs);
                        plan.dispatches.push(Dispatch::new(
                            Kernel::Solver,
                            state_bg,
                            &params,
                            n as u64,
                        ));
                    }
                    Op::Noise { out, draw, scale } => plan.dispatches.push(rng(
                        rng_bg,
                        n,
                        n_row,
                        ch.b0,
                        *draw,
                        r.settings.seed,
                        off(*out),
                        *scale,
                    )),
                }
            }
        }
        if !plan.recorder.ensure_capacity(plan.dispatches.len() as u64) {
            self.rebind(plan);
        }
        let outputs: Vec<(&wgpu::Buffer, u64, u64)> = plan
            .chunks
            .iter()
            .map(|ch| (&ch.state, 0, (ch.rows * n_row) as u64 * 4))
            .collect();
        plan.recorder.profiling = self.profiling.load(std::sync::atomic::Ordering::Relaxed);
        plan.recorder.call = Some(call);
        let x0 = plan
            .recorder
            .run(&plan.bind_groups, &plan.dispatches, &outputs)?;
        crate::error::finite_output("x0", &x0).map_err(|e| {
            // A schedule that repeats a level makes the multistep samplers'
            // step ratio 0/0 (upstream gives NaN too): say so.
            let repeated = (res.sigmas.windows(2)).find(|w| w[0] == w[1] && w[0] > 0.0);
            match repeated {
                Some(w) => Error::option(
                    "schedule",
                    format!(
                        "the {:?} schedule repeats sigma {} ({:?}), and {:?} divides by the \
                         step between levels, giving NaN as upstream does: widen \
                         sigma_min..sigma_max, take fewer steps, or use a one-step sampler \
                         (euler, heun, ddim)",
                        res.schedule, w[0], res.sigmas, res.sampler
                    ),
                ),
                None => e,
            }
        })?;
        let profile = plan.recorder.kernel_profile(&plan.dispatches);
        let actions = self.normalizer.actions(&x0, r.batch, t)?;
        let mut stats = plan.recorder.stats;
        stats.evals = program.evaluations();
        stats.chunks = plan.chunks.len();
        Ok(SampleOutput {
            x0,
            actions,
            t,
            sigmas: res.sigmas,
            stats,
            profile,
        })
    }

    /// GPU memory a sample call of `batch` rows (full window, the model's
    /// default guidance: two passes where it guides) allocates, by part.
    pub fn memory_report(&self, batch: usize) -> Result<serde_json::Value> {
        if batch == 0 {
            return Err(Error::input("batch", "is 0: expected at least one row"));
        }
        let c = self.net.dims();
        let t = c.obs_seq_len;
        check_result_size(batch, t * c.action_dim)?;
        let guidance = self.meta.diffusion.guidance;
        let (passes, _) = guidance_passes(guidance);
        let slots = 8u64;
        let rows = self.chunk_rows(t, passes, slots as u32).min(batch);
        let chunks = batch.div_ceil(rows);
        let act = self.net.activation_bytes(rows * passes, t);
        let state = slots * (batch as u64 * (t * c.action_dim) as u64 * 4);
        let inputs = batch as u64 * ((t + c.goal_seq_len) * c.obs_dim) as u64 * 4;
        Ok(serde_json::json!({
            "batch": batch,
            "guidance": guidance,
            "passes": passes,
            "chunks": chunks,
            "rows_per_chunk": rows,
            "weights_bytes": self.net.weight_bytes(),
            "activation_bytes": act,
            "state_bytes": state,
            "input_bytes": inputs,
            "total_bytes": self.net.weight_bytes() + act + state + inputs,
            "max_binding_bytes": self.gpu.max_binding(),
        }))
    }

    /// Batch rows per chunk: the largest that keeps every binding in limits
    /// (a history `t` or `passes` of 0 counts as 1).
    pub fn chunk_rows(&self, t: usize, passes: usize, slots: u32) -> usize {
        let (t, passes) = (t.max(1), passes.max(1) as u64);
        let limit = self.gpu.max_binding();
        let per_net_row = self.net.bytes_per_row(t).max(1);
        let per_state_row =
            ((slots.max(8) as u64) * (t * self.net.dims().action_dim) as u64 * 4).max(1);
        let rows = (limit / per_net_row / passes).min(limit / per_state_row) as usize;
        let rows = rows.max(1);
        self.max_chunk_rows.map_or(rows, |m| rows.min(m.max(1)))
    }

    fn plan(&self, key: PlanKey, slots: u32) -> Result<Arc<Mutex<Plan>>> {
        self.plans.get_or_build(key, || self.build_plan(key, slots))
    }

    /// The buffers and bind groups of one call shape, chunked so that each
    /// binding, `slots` state slots included, stays within the limit.
    fn build_plan(&self, key: PlanKey, slots: u32) -> Result<Plan> {
        let gpu = &self.gpu;
        let c = self.net.dims();
        let slots = slots.max(8);
        let per_chunk = self.chunk_rows(key.t, key.passes, slots);
        self.check_fits(key, slots)?;
        let mut chunks = Vec::new();
        let mut b0 = 0;
        while b0 < key.batch {
            let rows = per_chunk.min(key.batch - b0);
            chunks.push(Chunk {
                b0,
                rows,
                obs: gpu.storage("obs", (rows * key.t * c.obs_dim * 4) as u64),
                goal: gpu.storage("goal", (rows * c.goal_seq_len * c.obs_dim * 4) as u64),
                state: gpu.storage(
                    "state",
                    slots as u64 * (rows * key.t * c.action_dim * 4) as u64,
                ),
                state_slots: slots,
            });
            b0 += rows;
        }
        let act = self
            .net
            .activations(gpu, per_chunk.min(key.batch) * key.passes, key.t);
        let layers_per_eval = 3 + 7 * self.net.layers() as u64;
        let recorder = Recorder::new(gpu.clone(), layers_per_eval * 4 * chunks.len() as u64)
            .with_submits(self.plans.submits.clone());
        let mut plan = Plan {
            chunks,
            act,
            recorder,
            bind_groups: Vec::new(),
            layers: 0,
            chunk_bgs: Vec::new(),
            dispatches: Vec::new(),
        };
        self.rebind(&mut plan);
        Ok(plan)
    }

    /// `TooLarge` when a full-window call of `batch` rows at `guidance`
    /// would pass the device memory left ([`Gpu::check_fits`]): what a
    /// caller that builds large inputs (bench) asks first.
    pub fn check_call_fits(&self, batch: usize, guidance: f32) -> Result<()> {
        let t = self.net.dims().obs_seq_len;
        check_result_size(batch, t * self.net.dims().action_dim)?;
        let (passes, _) = guidance_passes(guidance);
        self.check_fits(PlanKey { batch, t, passes }, 8)
    }

    /// [`Gpu::check_fits`] for a plan of `key` with `slots` state slots:
    /// the slots, inputs twice (the buffer and write_buffer's staging copy),
    /// one chunk's activations, and the result twice (readback buffer and
    /// host copy).
    fn check_fits(&self, key: PlanKey, slots: u32) -> Result<()> {
        let c = self.net.dims();
        let per_chunk = self.chunk_rows(key.t, key.passes, slots);
        let result = (key.batch * key.t * c.action_dim * 4) as u64;
        let inputs = (key.batch * (key.t + c.goal_seq_len) * c.obs_dim * 4) as u64;
        let act = (self.net).activation_bytes(per_chunk.min(key.batch) * key.passes, key.t);
        self.gpu.check_fits(
            &format!("a call of batch {}", key.batch),
            slots.max(8) as u64 * result + 2 * inputs + act + 2 * result,
        )
    }

    fn grow_state(&self, plan: &mut Plan, key: PlanKey, slots: u32) {
        let c = self.net.dims();
        for ch in &mut plan.chunks {
            ch.state = self.gpu.storage(
                "state",
                slots as u64 * (ch.rows * key.t * c.action_dim * 4) as u64,
            );
            ch.state_slots = slots;
        }
        self.rebind(plan);
    }

    /// (Re)creates every bind group; only when buffers were (re)allocated.
    fn rebind(&self, plan: &mut Plan) {
        let gpu = &self.gpu;
        let params = &plan.recorder.params;
        plan.bind_groups.clear();
        plan.layers = self
            .net
            .bind_layers(gpu, params, &plan.act, &mut plan.bind_groups);
        plan.chunk_bgs.clear();
        for ch in &plan.chunks {
            let inputs = ChunkInputs {
                obs: &ch.obs,
                goal: &ch.goal,
                state: &ch.state,
            };
            let net = self
                .net
                .bind_chunk(gpu, params, &inputs, &plan.act, &mut plan.bind_groups);
            let i = plan.bind_groups.len();
            plan.bind_groups
                .push(gpu.bind(Kernel::Solver, params, &[&ch.state]));
            plan.bind_groups
                .push(gpu.bind(Kernel::Rng, params, &[&ch.state]));
            plan.chunk_bgs.push([net, i, i + 1]);
        }
    }
}

#[allow(clippy::too_many_arguments)]
fn rng(
    bg: usize,
    n: u32,
    per_row: usize,
    row0: usize,
    draw: u32,
    seed: u64,
    out: u32,
    scale: f32,
) -> Dispatch {
    Dispatch::new(
        Kernel::Rng,
        bg,
        &[
            n,
            per_row as u32,
            row0 as u32,
            draw,
            seed as u32,
            (seed >> 32) as u32,
            out,
            scale.to_bits(),
        ],
        n as u64,
    )
}

/// Network passes at CFG weight `guidance`, and whether the first is the
/// conditional one: 1 is one conditional pass, 0 one unconditional pass,
/// anything else both halves as one doubled batch (upstream BESO, Decision
/// Diffuser and CleanDiffuser alike; where upstream runs both passes at 1
/// or 0, the results differ by rounding only).
pub(crate) fn guidance_passes(guidance: f32) -> (usize, bool) {
    if guidance == 1.0 {
        (1, true)
    } else if guidance == 0.0 {
        (1, false)
    } else {
        (2, true)
    }
}

/// The CFG weight a call gives, else the model file's `default`: finite and
/// within +-[`MAX_GUIDANCE`], or an error on option `name` that says which.
pub(crate) fn checked_guidance(name: &str, given: Option<f32>, default: f32) -> Result<f32> {
    let w = given.unwrap_or(default);
    if !w.is_finite() || w.abs() > MAX_GUIDANCE {
        return Err(Error::option(
            name,
            format!(
                "{}{}: expected a finite number within +-{MAX_GUIDANCE}",
                crate::error::show(w),
                if given.is_some() {
                    ""
                } else {
                    " (the model file's default)"
                }
            ),
        ));
    }
    Ok(w)
}

/// A call's settings resolved against a model file's defaults `d`, checked.
pub fn resolve_settings(d: &crate::weights::DiffusionDefaults, s: &Settings) -> Result<Resolved> {
    // A bad value the call did not give is the model file's default.
    let from = |given: bool| {
        if given {
            ""
        } else {
            " (the model file's default)"
        }
    };
    let sampler: Sampler = s.sampler.as_deref().unwrap_or(&d.sampler).parse()?;
    let schedule: Schedule = s.schedule.as_deref().unwrap_or(&d.schedule).parse()?;
    let steps = s.steps.unwrap_or(d.steps);
    if steps == 0 || steps > MAX_STEPS {
        return Err(Error::option(
            "steps",
            format!(
                "{steps}{}: expected 1 to {MAX_STEPS}",
                from(s.steps.is_some())
            ),
        ));
    }
    let sigma_min = s.sigma_min.unwrap_or(d.sigma_min);
    let sigma_max = s.sigma_max.unwrap_or(d.sigma_max);
    if !(sigma_min > 0.0 && sigma_min.is_finite()) {
        return Err(Error::option(
            "sigma_min",
            format!(
                "{sigma_min}{}: expected a positive finite number",
                from(s.sigma_min.is_some())
            ),
        ));
    }
    if !(sigma_max.is_finite() && sigma_min < sigma_max) {
        return Err(Error::option(
            "sigma_max",
            format!(
                "{sigma_max}{}: expected a finite number above sigma_min ({sigma_min}{})",
                from(s.sigma_max.is_some()),
                from(s.sigma_min.is_some())
            ),
        ));
    }
    // x starts at sigma_max noise: past this it would leave the model-space
    // range inputs are held to (crate::error::MAX_INPUT), drawn or given.
    if sigma_max > MAX_SIGMA {
        return Err(Error::option(
            "sigma_max",
            format!(
                "{}{}: expected at most {MAX_SIGMA:e}",
                crate::error::show(sigma_max),
                from(s.sigma_max.is_some())
            ),
        ));
    }
    let rho = s.rho.unwrap_or(d.rho);
    let guidance = checked_guidance("guidance", s.guidance, d.guidance)?;
    let o = &s.options;
    for (name, v) in [
        ("s_churn", o.s_churn),
        ("s_noise", o.s_noise),
        ("eta", o.eta),
    ] {
        if !(v.is_finite() && v >= 0.0) {
            return Err(Error::option(
                name,
                format!("{v}: expected a finite number >= 0"),
            ));
        }
    }
    if o.extra_steps > MAX_STEPS {
        return Err(Error::option(
            "extra_steps",
            format!("{}: expected at most {MAX_STEPS}", o.extra_steps),
        ));
    }
    // The churn window's sigma bounds; +-inf are k-diffusion's "no bound".
    for (name, v) in [("s_tmin", o.s_tmin), ("s_tmax", o.s_tmax)] {
        if v.is_nan() {
            return Err(Error::option(
                name,
                "NaN: expected a sigma (a number; inf for no upper bound)",
            ));
        }
    }
    let sigmas = schedule::sigmas(schedule, steps, sigma_min, sigma_max, rho)?;
    Ok(Resolved {
        sampler,
        schedule,
        steps,
        sigmas,
        sigma_max,
        guidance,
    })
}

/// What loading a BESO-family file checks of its sampling defaults: a
/// positive sigma_data and a sampler and schedule that exist (the rest is
/// checked per call, against the call's own settings).
fn check_defaults(file: &ModelFile) -> Result<()> {
    let d = &file.meta.diffusion;
    let bad = |reason: String| Error::BadMetadata {
        path: file.path.clone(),
        reason,
    };
    if !(d.sigma_data > 0.0 && d.sigma_data.is_finite()) {
        return Err(bad(format!(
            "sigma_data must be positive, got {}",
            d.sigma_data
        )));
    }
    d.sampler
        .parse::<Sampler>()
        .map_err(|e| bad(format!("default sampler: {e}")))?;
    d.schedule
        .parse::<Schedule>()
        .map_err(|e| bad(format!("default schedule: {e}")))?;
    // The defaults alone must make a valid call: a bad one is the file's
    // fault, not an option the caller gave.
    resolve_settings(d, &Settings::default()).map_err(|e| match e {
        Error::BadOption { name, reason } => bad(format!("default `{name}`: {reason}")),
        e => e,
    })?;
    Ok(())
}

/// The error for a model file of architecture `found`, naming every one
/// the engine runs (BESO's, Decision Diffuser's and CleanDiffuser's).
pub fn unknown_architecture(found: &str) -> Error {
    Error::UnknownArchitecture {
        found: found.to_string(),
        expected: [
            model::ARCHITECTURES,
            &[crate::dd::ARCHITECTURE],
            crate::cd::ARCHITECTURES,
        ]
        .concat()
        .join(", "),
    }
}

/// Every check loading `file` makes that needs no device (its config, call
/// defaults and tensors), for a file of any architecture; `scoreflow info`
/// runs it, so a file that would not load or sample is reported there.
pub fn check_model_file(file: &ModelFile) -> Result<()> {
    let arch = file.meta.architecture.as_str();
    if arch == crate::dd::ARCHITECTURE {
        return crate::dd::DecisionDiffuser::check_file(file).map(|_| ());
    }
    if crate::cd::ARCHITECTURES.contains(&arch) {
        return crate::cd::CleanDiffuser::check_file(file).map(|_| ());
    }
    if !model::ARCHITECTURES.contains(&arch) {
        return Err(unknown_architecture(arch));
    }
    check_defaults(file)?;
    let (obs_dim, action_dim) = if arch == "beso_gpt" {
        let c = model::beso_gpt::BesoGptConfig::checked(file)?;
        (c.obs_dim, c.action_dim)
    } else {
        (0, model::gmm::GmmConfig::checked(file)?.action_dim)
    };
    Normalizer::from_file(file, obs_dim, action_dim)?;
    Ok(())
}

impl std::fmt::Debug for Model {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Model")
            .field("architecture", &self.meta.architecture)
            .field("dims", &self.net.dims())
            .field("cached_plans", &self.plans.len())
            .finish_non_exhaustive()
    }
}
