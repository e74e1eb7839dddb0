//! End-to-end timing of sample calls, one JSON object per setting (the
//! field names are a contract: tests and outside scripts read them).

use crate::engine::{Model, SampleRequest, Settings};
use crate::error::Result;
use std::time::Instant;

#[derive(Clone, Debug)]
pub struct BenchSetting {
    pub batch: usize,
    pub guidance: f32,
    pub sampler: String,
    pub steps: usize,
}

/// Times `model.sample` for one setting after `warmup` calls: at least
/// `min_iters` calls, and until `min_seconds` have passed unless that would pass `max_iters`.
pub fn bench(
    model: &Model,
    model_name: &str,
    s: &BenchSetting,
    warmup: usize,
    min_iters: usize,
    max_iters: usize,
    min_seconds: f64,
) -> Result<serde_json::Value> {
    // The inputs are built here, before the engine's own size check.
    let c = model.dims();
    let per_row = (c.obs_seq_len * c.obs_dim.max(c.action_dim)).max(c.goal_seq_len * c.obs_dim);
    crate::engine::check_result_size(s.batch, per_row)?;
    let (obs, goal) = inputs(model, s.batch)?;
    let req = request(&obs, &goal, s);
    let (out, times) = time_calls(warmup, min_iters, max_iters, min_seconds, || {
        model.sample(&req)
    })?;
    let st = out.stats;
    let evals = (st.evals * st.chunks).max(1);
    let mut row = row(
        &model.gpu().adapter.to_string(),
        model_name,
        (s.batch, s.guidance, &s.sampler, s.steps),
        &times,
        &st,
        evals,
        model.net.layers(),
    );
    row["evals_per_call"] = st.evals.into();
    Ok(row)
}

/// Seconds per call of the timed calls: median, p99 and how many.
struct Times {
    median: f64,
    p99: f64,
    min: f64,
    /// Process CPU seconds per call, the mean over the timed calls (all
    /// threads, llvmpipe's included; /proc's 10 ms ticks), where the
    /// platform reports it: on a shared machine the wall clock also counts
    /// time other jobs took from us, this does not. None where the timed
    /// calls used under 0.1 s of CPU in all.
    cpu: Option<f64>,
    iters: usize,
}

/// The resolution of [`process_cpu_seconds`] (USER_HZ ticks).
const CPU_RESOLUTION_S: f64 = 0.01;

/// CPU seconds this process has used (user + system, all threads), from
/// /proc on Linux; None elsewhere.
pub fn process_cpu_seconds() -> Option<f64> {
    let stat = std::fs::read_to_string("/proc/self/stat").ok()?;
    let fields: Vec<&str> = stat.rsplit_once(')')?.1.split_whitespace().collect();
    let ticks = fields.get(11)?.parse::<f64>().ok()? + fields.get(12)?.parse::<f64>().ok()?;
    Some(ticks / 100.0) // USER_HZ
}

/// Runs `call` once plus `warmup - 1` more, then times it: at least
/// `min_iters` calls, and until `min_seconds` have passed unless that
/// would pass `max_iters`. Returns the last call's output.
fn time_calls<T>(
    warmup: usize,
    min_iters: usize,
    max_iters: usize,
    min_seconds: f64,
    mut call: impl FnMut() -> Result<T>,
) -> Result<(T, Times)> {
    let mut out = call()?;
    for _ in 1..warmup {
        out = call()?;
    }
    let mut times = Vec::new();
    let start = Instant::now();
    let cpu0 = process_cpu_seconds();
    while times.len() < min_iters
        || (times.len() < max_iters && start.elapsed().as_secs_f64() < min_seconds)
    {
        let t0 = Instant::now();
        out = call()?;
        times.push(t0.elapsed().as_secs_f64());
    }
    // /proc counts in 10 ms ticks: under 10 of them the mean would be off
    // by over 10% (or read 0), so there is no figure.
    let cpu = (cpu0.zip(process_cpu_seconds()))
        .filter(|(a, b)| ((b - a) / CPU_RESOLUTION_S).round() >= 10.0)
        .map(|(a, b)| (b - a) / times.len() as f64);
    times.sort_by(|a, b| a.partial_cmp(b).unwrap());
    let p99 = times[((times.len() as f64 * 0.99).ceil() as usize).clamp(1, times.len()) - 1];
    let mid = times.len() / 2;
    // The middle value, or the mean of the two middle ones (as Python's
    // statistics.median, which the PyTorch baseline uses).
    let median = if times.len() % 2 == 1 {
        times[mid]
    } else {
        0.5 * (times[mid - 1] + times[mid])
    };
    Ok((
        out,
        Times {
            median,
            p99,
            min: times[0],
            cpu,
            iters: times.len(),
        },
    ))
}

/// The contract fields of one bench line; `evals` is the number of network
/// evaluations `st.network_dispatches` spans.
fn row(
    adapter: &str,
    model_name: &str,
    (batch, guidance, sampler, steps): (usize, f32, &str, usize),
    t: &Times,
    st: &crate::gpu::CallStats,
    evals: usize,
    layers: usize,
) -> serde_json::Value {
    serde_json::json!({
        "adapter": adapter,
        "model": model_name,
        "batch": batch,
        // The f32's shortest decimal (1.2, not 1.2000000476837158).
        "guidance": guidance.to_string().parse::<f64>().unwrap_or(guidance as f64),
        "sampler": sampler,
        "steps": steps,
        "median_s": t.median,
        "p99_s": t.p99,
        "min_s": t.min,
        "cpu_s_per_call": t.cpu,
        "actions_per_s": batch as f64 / t.median,
        "iters": t.iters,
        "submits_per_call": st.submits,
        "readbacks_per_call": st.readbacks,
        "passes_per_call": st.passes,
        "dispatches_per_call": st.dispatches,
        "dispatches_per_eval": st.network_dispatches as f64 / evals.max(1) as f64,
        "chunks": st.chunks,
        "layers": layers,
    })
}

/// Device time per kernel for one setting: `calls` profiled calls (after
/// one warm-up), the per-call sum of each kernel's dispatches, median over
/// calls, in milliseconds; null where the adapter has no timestamps.
pub fn profile(model: &Model, s: &BenchSetting, calls: usize) -> Result<serde_json::Value> {
    let (obs, goal) = inputs(model, s.batch)?;
    let req = request(&obs, &goal, s);
    profile_calls(
        model.gpu().timestamps,
        calls,
        |on| model.set_profiling(on),
        || Ok(model.sample(&req)?.profile),
    )
}

/// [`profile`] for a CleanDiffuser model at `batch` and `guidance`.
pub fn profile_cd(
    cd: &crate::cd::CleanDiffuser,
    batch: usize,
    guidance: f32,
    run: CdRun,
    calls: usize,
) -> Result<serde_json::Value> {
    crate::engine::check_result_size(batch, cd.cfg.backbone.cond_dim())?;
    cd_host_fits(cd, batch)?;
    let condition = cd_condition(cd, batch);
    let prior = cd_prior(cd, batch);
    let req = cd_request(&condition, prior.as_deref(), batch, guidance, run);
    profile_calls(
        cd.gpu().timestamps,
        calls,
        |on| cd.set_profiling(on),
        || Ok(cd.sample(&req)?.profile),
    )
}

/// Runs one warm-up call, then `calls` with profiling on; per-kernel and
/// total device milliseconds, medians over the calls.
fn profile_calls(
    timestamps: bool,
    calls: usize,
    set: impl Fn(bool),
    mut run: impl FnMut() -> Result<Vec<(crate::gpu::Kernel, u32, f64)>>,
) -> Result<serde_json::Value> {
    if !timestamps {
        return Ok(serde_json::Value::Null);
    }
    run()?;
    set(true);
    let mut per_kernel: std::collections::BTreeMap<String, Vec<f64>> = Default::default();
    let mut totals = Vec::new();
    let result = (|| {
        for _ in 0..calls.max(1) {
            let profile = run()?;
            let mut sums: std::collections::BTreeMap<String, f64> = Default::default();
            for (kernel, _, secs) in &profile {
                *sums.entry(format!("{kernel:?}")).or_default() += secs;
            }
            totals.push(profile.iter().map(|p| p.2).sum::<f64>());
            for (k, v) in sums {
                per_kernel.entry(k).or_default().push(v);
            }
        }
        Ok(())
    })();
    set(false);
    result?;
    let median_ms = |mut v: Vec<f64>| {
        v.sort_by(|a, b| a.partial_cmp(b).unwrap());
        v[v.len() / 2] * 1e3
    };
    let mut kernels = serde_json::Map::new();
    for (k, v) in per_kernel {
        kernels.insert(k, median_ms(v).into());
    }
    Ok(serde_json::json!({ "device_ms": median_ms(totals), "kernel_ms": kernels }))
}

/// Deterministic observation and goal inputs in [-1, 1) for `batch` rows.
/// (Checked first against the host's memory, with the result they bring.)
fn inputs(model: &Model, batch: usize) -> Result<(Vec<f32>, Vec<f32>)> {
    let c = model.dims();
    let t = c.obs_seq_len;
    let row_values = (t + c.goal_seq_len) * c.obs_dim + t * c.action_dim;
    host_fits(batch, row_values)?;
    // The call's own buffers too (at one pass: a guided setting adds its
    // second when it runs), before minutes of building inputs for it.
    model.check_call_fits(batch, 1.0)?;
    let obs: Vec<f32> = (0..batch * t * c.obs_dim)
        .map(|i| ((i % 97) as f32 / 48.5) - 1.0)
        .collect();
    let goal: Vec<f32> = (0..batch * c.goal_seq_len * c.obs_dim)
        .map(|i| ((i % 89) as f32 / 44.5) - 1.0)
        .collect();
    Ok((obs, goal))
}

fn request<'a>(obs: &'a [f32], goal: &'a [f32], s: &BenchSetting) -> SampleRequest<'a> {
    SampleRequest {
        obs,
        goal,
        batch: s.batch,
        x_init: None,
        step_noise: None,
        settings: Settings {
            sampler: Some(s.sampler.clone()),
            steps: Some(s.steps),
            guidance: Some(s.guidance),
            ..Default::default()
        },
    }
}

/// [`bench`] for a Decision Diffuser model: the whole N-step guided DDPM
/// chain plus the inverse dynamics per call (`sampler` "ddpm", `steps` N),
/// with the same fields; `dispatches_per_eval` counts one doubled-batch
/// network evaluation and `layers` the U-Net's levels.
#[allow(clippy::too_many_arguments)]
pub fn bench_dd(
    dd: &crate::dd::DecisionDiffuser,
    model_name: &str,
    batch: usize,
    guidance: f32,
    warmup: usize,
    min_iters: usize,
    max_iters: usize,
    min_seconds: f64,
) -> Result<serde_json::Value> {
    let (cond, returns) = dd_inputs(dd, batch)?;
    let req = dd_request(&cond, &returns, batch, guidance);
    let (out, times) = time_calls(warmup, min_iters, max_iters, min_seconds, || {
        dd.sample(&req)
    })?;
    let steps = dd.cfg.n_timesteps;
    let st = out.stats;
    let mut row = row(
        &dd.gpu().adapter.to_string(),
        model_name,
        (batch, guidance, "ddpm", steps),
        &times,
        &st,
        steps * st.chunks.max(1),
        // U-Net levels (dim_mults), the nearest thing to a layer count.
        dd.cfg.dim_mults.len(),
    );
    // One (doubled-batch) network evaluation per DDPM step.
    row["evals_per_call"] = steps.into();
    Ok(row)
}

/// A Decision Diffuser bench call's deterministic observations and the
/// file's test return, after the size checks.
fn dd_inputs(dd: &crate::dd::DecisionDiffuser, batch: usize) -> Result<(Vec<f32>, Vec<f32>)> {
    let o = dd.cfg.obs_dim;
    crate::engine::check_result_size(batch, o)?;
    let (h, a) = (dd.cfg.horizon, dd.cfg.action_dim);
    host_fits(batch, o + 1 + h * o + a)?;
    let cond: Vec<f32> = (0..batch * o)
        .map(|i| ((i % 97) as f32 / 48.5) - 1.0)
        .collect();
    Ok((cond, vec![dd.cfg.test_ret; batch]))
}

fn dd_request<'a>(
    cond: &'a [f32],
    returns: &'a [f32],
    batch: usize,
    guidance: f32,
) -> crate::dd::DdRequest<'a> {
    crate::dd::DdRequest {
        cond_obs: cond,
        returns,
        batch,
        guidance: Some(guidance),
        x_noise: None,
        step_noise: None,
        seed: 0,
        return_chain: false,
    }
}

/// [`profile`] for a Decision Diffuser model.
pub fn profile_dd(
    dd: &crate::dd::DecisionDiffuser,
    batch: usize,
    guidance: f32,
    calls: usize,
) -> Result<serde_json::Value> {
    let (cond, returns) = dd_inputs(dd, batch)?;
    let req = dd_request(&cond, &returns, batch, guidance);
    profile_calls(
        dd.gpu().timestamps,
        calls,
        |on| dd.set_profiling(on),
        || Ok(dd.sample(&req)?.profile),
    )
}

/// [`bench`] for a CleanDiffuser model: `batch` samples (states x
/// candidates) through the file's default solver and steps at guidance
/// `w_cfg` per call, with the same fields (`guidance` is w_cfg).
/// [`crate::gpu::check_host_fits`] for a CleanDiffuser bench call's
/// condition, prior and result.
fn cd_host_fits(cd: &crate::cd::CleanDiffuser, batch: usize) -> Result<()> {
    let (cond, per) = (cd.cfg.backbone.cond_dim(), cd.cfg.backbone.per());
    let prior = cd.cfg.diffusion.fix_mask.is_some() as usize;
    host_fits(batch, cond + (1 + prior) * per)
}

/// [`crate::gpu::check_host_fits`] for a bench call's host inputs and
/// result: `values_per_row` f32s for each of `batch` rows.
fn host_fits(batch: usize, values_per_row: usize) -> Result<()> {
    crate::gpu::check_host_fits(
        &format!("a bench call of batch {batch}"),
        (batch as u64).saturating_mul(values_per_row as u64 * 4),
    )
}

/// A deterministic condition input for `batch` samples.
fn cd_condition(cd: &crate::cd::CleanDiffuser, batch: usize) -> Vec<f32> {
    let o = cd.cfg.backbone.cond_dim();
    (0..batch * o)
        .map(|i| ((i % 97) as f32 / 48.5) - 1.0)
        .collect()
}

/// A CleanDiffuser bench's solver and steps; `None` is the model file's.
#[derive(Clone, Copy, Debug, Default)]
pub struct CdRun {
    pub solver: Option<crate::cd::sde::Solver>,
    pub steps: Option<usize>,
}

/// `run`'s solver and steps (else the file's), the file's temperature, at
/// `guidance`, GPU noise.
fn cd_request<'a>(
    condition: &'a [f32],
    prior: Option<&'a [f32]>,
    batch: usize,
    guidance: f32,
    run: CdRun,
) -> crate::cd::CdRequest<'a> {
    crate::cd::CdRequest {
        condition,
        prior,
        n: batch,
        w_cfg: Some(guidance),
        solver: run.solver,
        steps: run.steps,
        ..Default::default()
    }
}

/// A zero prior for a model whose fix_mask needs one (its values do not
/// change the timing).
fn cd_prior(cd: &crate::cd::CleanDiffuser, batch: usize) -> Option<Vec<f32>> {
    (cd.cfg.diffusion.fix_mask.as_ref()).map(|_| vec![0.0; batch * cd.cfg.backbone.per()])
}

#[allow(clippy::too_many_arguments)]
pub fn bench_cd(
    cd: &crate::cd::CleanDiffuser,
    model_name: &str,
    batch: usize,
    guidance: f32,
    run: CdRun,
    warmup: usize,
    min_iters: usize,
    max_iters: usize,
    min_seconds: f64,
) -> Result<serde_json::Value> {
    crate::engine::check_result_size(batch, cd.cfg.backbone.cond_dim())?;
    cd_host_fits(cd, batch)?;
    let condition = cd_condition(cd, batch);
    let prior = cd_prior(cd, batch);
    let req = cd_request(&condition, prior.as_deref(), batch, guidance, run);
    let (out, times) = time_calls(warmup, min_iters, max_iters, min_seconds, || {
        cd.sample(&req)
    })?;
    let st = out.stats;
    let mut row = row(
        &cd.gpu().adapter.to_string(),
        model_name,
        (
            batch,
            guidance,
            &run.solver.map_or_else(
                || cd.meta.diffusion.sampler.clone(),
                |s| s.name().to_string(),
            ),
            // Legacy DDPM's schedule is its T levels, all of them steps;
            // the others' holds steps + 1 times.
            if cd.cfg.diffusion.class == crate::cd::SdeClass::Ddpm {
                out.schedule.len()
            } else {
                out.schedule.len().saturating_sub(1)
            },
        ),
        &times,
        &st,
        // A call split into parts reports one part's evaluations and all
        // parts' dispatches (as BESO's chunks): the mean over the parts.
        st.evals * st.chunks.max(1),
        // Residual blocks of IDQLMlp (0 for DQLMlp's plain MLP), DiT's
        // depth, ChiUNet's residual blocks (4 per level), PearceMlp's FCs.
        match &cd.cfg.backbone {
            crate::cd::BackboneConfig::Mlp(c) => c.n_blocks,
            crate::cd::BackboneConfig::Dit(c) => c.depth,
            crate::cd::BackboneConfig::Chi(c) => 4 * c.dim_mult.len(),
            // PearceMlp's three FC blocks.
            crate::cd::BackboneConfig::Pearce(_) => 3,
            crate::cd::BackboneConfig::Janner(c) => 4 * c.dim_mult.len(),
            crate::cd::BackboneConfig::ChiT(c) => c.num_layers,
        },
    );
    row["evals_per_call"] = st.evals.into();
    Ok(row)
}
