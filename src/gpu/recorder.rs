//! Records a whole sample call (every step, both CFG halves, every chunk) as
//! a list of dispatches, then runs it as one encoder, one compute pass, one
//! submit and one readback (or, with a bound set on the model's `Submits`,
//! consecutive submits of at most that many dispatches, one readback).
//! Parameters go into one uniform buffer, one 256-byte record per
//! dispatch, bound by dynamic offset.

use super::{grid, Gpu, Kernel};
use crate::error::{Error, Result};
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::Arc;

/// Bytes per parameter record (the common min_uniform_buffer_offset_alignment).
pub const PARAM_STRIDE: u64 = 256;

#[derive(Clone)]
pub struct Dispatch {
    pub kernel: Kernel,
    /// Which pipeline of the kernel's family (linear tile shapes); 0 otherwise.
    pub variant: u32,
    /// Index into the caller's bind groups.
    pub bind_group: usize,
    pub params: [u32; 64],
    pub invocations: u64,
}

impl Dispatch {
    /// `params` are the kernel's Params struct as 32-bit words (f32 as bits).
    pub fn new(kernel: Kernel, bind_group: usize, params: &[u32], invocations: u64) -> Self {
        let mut p = [0u32; 64];
        p[..params.len()].copy_from_slice(params);
        Dispatch {
            kernel,
            variant: 0,
            bind_group,
            params: p,
            invocations,
        }
    }
}

/// How a model's calls go to the device, shared by all its plans: by
/// default a call is one submit. A bound on the dispatches per submit
/// keeps each submit short (a GPU driver's watchdog may reset a device
/// whose submit runs for seconds), and lets `cancel` end a call between
/// submits: the call then waits for each submit before the next.
#[derive(Debug, Default)]
pub struct Submits {
    /// 0: the whole call in one submit.
    per_submit: AtomicUsize,
    /// Bumped by `cancel`; a call stops when it changes under it.
    generation: AtomicU64,
}

impl Submits {
    /// At most `n` dispatches per submit (`None`: one submit per call).
    /// `Some(0)` is refused.
    pub fn set_dispatches_per_submit(&self, n: Option<usize>) -> Result<()> {
        if n == Some(0) {
            return Err(Error::option(
                "dispatches_per_submit",
                "is 0: expected at least 1 dispatch per submit (or none for one submit per call)",
            ));
        }
        self.per_submit.store(n.unwrap_or(0), Ordering::Relaxed);
        Ok(())
    }

    pub fn dispatches_per_submit(&self) -> Option<usize> {
        Some(self.per_submit.load(Ordering::Relaxed)).filter(|&n| n > 0)
    }

    /// Ends every call of the model that is running now at its next submit
    /// boundary with `Error::Cancelled` (what was submitted finishes
    /// first). Calls that start later are not affected. With one submit
    /// per call (the default) a call has no boundary: set
    /// `set_dispatches_per_submit` for cancel to take effect.
    pub fn cancel(&self) {
        self.generation.fetch_add(1, Ordering::SeqCst);
    }

    /// The count of cancels so far: a model reads it when a call begins
    /// (`Recorder::call`), so a cancel while the call still builds its plan
    /// or runs an earlier part counts too.
    pub fn generation(&self) -> u64 {
        self.generation.load(Ordering::SeqCst)
    }
}

/// Per-plan state that lives across calls: the parameter buffer (grown only
/// when a call needs more records) and the readback buffer.
pub struct Recorder {
    gpu: Arc<Gpu>,
    pub params: wgpu::Buffer,
    capacity: u64,
    readback: Option<(wgpu::Buffer, u64)>,
    staging: Vec<u8>,
    pub stats: CallStats,
    /// When set (and the device has timestamps), the next calls also time
    /// each dispatch: `profile` then holds seconds per dispatch.
    pub profiling: bool,
    pub profile: Vec<f64>,
    timer: Option<Timer>,
    /// The owning model's submit bound and cancel switch.
    pub submits: Arc<Submits>,
    /// `submits.generation()` when the current call began, set by the
    /// model before `run` (taken by it); `None`: when `run` starts.
    pub call: Option<u64>,
}

/// Timestamp queries and their resolve/readback buffers, kept across calls.
struct Timer {
    queries: wgpu::QuerySet,
    resolve: wgpu::Buffer,
    readback: wgpu::Buffer,
    count: u32,
}

/// wgpu's limit on queries in one set.
const MAX_QUERIES: u32 = 4096;

/// Structural counters of the last call (benchmarks report them).
#[derive(Clone, Copy, Debug, Default)]
pub struct CallStats {
    pub dispatches: usize,
    pub passes: usize,
    pub submits: usize,
    pub readbacks: usize,
    /// Network evaluations per chunk and the number of chunks.
    pub evals: usize,
    pub chunks: usize,
    /// Dispatches of the network (not solver updates or noise draws).
    pub network_dispatches: usize,
}

impl Recorder {
    pub fn new(gpu: Arc<Gpu>, records: u64) -> Self {
        let capacity = records.max(64);
        let params = Self::param_buffer(&gpu, capacity);
        Recorder {
            gpu,
            params,
            capacity,
            readback: None,
            staging: Vec::new(),
            stats: CallStats::default(),
            profiling: false,
            profile: Vec::new(),
            timer: None,
            submits: Arc::default(),
            call: None,
        }
    }

    /// The recorder with `submits` as its model's shared control.
    pub fn with_submits(mut self, submits: Arc<Submits>) -> Self {
        self.submits = submits;
        self
    }

    fn param_buffer(gpu: &Gpu, records: u64) -> wgpu::Buffer {
        gpu.count_buffer(records * PARAM_STRIDE);
        gpu.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("params"),
            size: records * PARAM_STRIDE,
            usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        })
    }

    /// True when `records` dispatches fit the current parameter buffer; when
    /// not, the buffer is regrown and the caller must rebuild its bind groups.
    pub fn ensure_capacity(&mut self, records: u64) -> bool {
        if records <= self.capacity {
            return true;
        }
        self.capacity = records.next_power_of_two();
        self.params = Self::param_buffer(&self.gpu, self.capacity);
        false
    }

    /// The last run's device seconds per dispatch with each dispatch's
    /// kernel and variant, in order (empty unless it ran profiled).
    pub fn kernel_profile(&self, dispatches: &[Dispatch]) -> Vec<(Kernel, u32, f64)> {
        (dispatches.iter())
            .zip(&self.profile)
            .map(|(d, secs)| (d.kernel, d.variant, *secs))
            .collect()
    }

    /// Runs `dispatches`, then copies each `(buffer, offset, bytes)` region
    /// into one readback buffer and returns their concatenated contents.
    pub fn run(
        &mut self,
        bind_groups: &[wgpu::BindGroup],
        dispatches: &[Dispatch],
        outputs: &[(&wgpu::Buffer, u64, u64)],
    ) -> Result<Vec<f32>> {
        let gpu = self.gpu.clone();
        if gpu.is_lost() {
            return Err(Error::Gpu {
                during: "sample".into(),
                reason: "the device was lost; create a new engine".into(),
            });
        }
        assert!(
            dispatches.len() as u64 <= self.capacity,
            "ensure_capacity not called"
        );
        self.staging.clear();
        for d in dispatches {
            self.staging
                .extend_from_slice(bytemuck::cast_slice(&d.params));
        }
        let total: u64 = outputs.iter().map(|o| o.2).sum();
        if self.readback.as_ref().is_none_or(|(_, size)| *size < total) {
            let size = total.max(16).next_multiple_of(16);
            gpu.count_buffer(size);
            let buf = gpu.device.create_buffer(&wgpu::BufferDescriptor {
                label: Some("readback"),
                size,
                usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
                mapped_at_creation: false,
            });
            self.readback = Some((buf, size));
        }
        let readback = &self.readback.as_ref().unwrap().0;
        let generation = self
            .call
            .take()
            .unwrap_or_else(|| self.submits.generation());
        let per_submit = self.submits.dispatches_per_submit();
        let per_submit = per_submit.unwrap_or(dispatches.len()).max(1);
        let segments: Vec<std::ops::Range<usize>> = (0..dispatches.len().max(1))
            .step_by(per_submit)
            .map(|i| i..(i + per_submit).min(dispatches.len()))
            .collect();
        // Timestamp i is written before dispatch i, and one at the end of
        // each segment (query `timed + segment`), so no dispatch's time
        // takes in the wait between submits; dispatches past the query
        // limit go untimed.
        let ends = segments.len() as u32;
        let timed = if self.profiling && gpu.timestamps && ends < MAX_QUERIES {
            (dispatches.len() as u32).min(MAX_QUERIES - ends)
        } else {
            0
        };
        let queries = timed + ends;
        if timed > 0 && self.timer.as_ref().is_none_or(|t| t.count < queries) {
            let count = queries.next_power_of_two().min(MAX_QUERIES);
            let bytes = count as u64 * 8;
            let buffer = |label, usage| {
                gpu.device.create_buffer(&wgpu::BufferDescriptor {
                    label: Some(label),
                    size: bytes,
                    usage,
                    mapped_at_creation: false,
                })
            };
            self.timer = Some(Timer {
                queries: gpu.device.create_query_set(&wgpu::QuerySetDescriptor {
                    label: Some("profile"),
                    ty: wgpu::QueryType::Timestamp,
                    count,
                }),
                resolve: buffer(
                    "profile resolve",
                    wgpu::BufferUsages::QUERY_RESOLVE | wgpu::BufferUsages::COPY_SRC,
                ),
                readback: buffer(
                    "profile readback",
                    wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
                ),
                count,
            });
        }
        let timer = self.timer.as_ref().filter(|_| timed > 0);
        gpu.prepare(dispatches)?;

        let validation = gpu.device.push_error_scope(wgpu::ErrorFilter::Validation);
        let oom = gpu.device.push_error_scope(wgpu::ErrorFilter::OutOfMemory);
        gpu.queue.write_buffer(&self.params, 0, &self.staging);
        let max_dim = gpu.limits.max_compute_workgroups_per_dimension;
        let mut submitted = None;
        let mut poll = Ok(wgpu::PollStatus::QueueEmpty);
        let mut cancelled = None;
        for (n, range) in segments.iter().enumerate() {
            if let Some(index) = submitted.take() {
                // Each submit waits for the last, so a cancel takes effect
                // at the next boundary.
                poll = wait(&gpu, index);
                if poll.is_err() {
                    break;
                }
            }
            if gpu.is_lost() {
                break;
            }
            if self.submits.generation() != generation {
                cancelled = Some(range.start);
                break;
            }
            let last = n + 1 == segments.len();
            let mut encoder = gpu
                .device
                .create_command_encoder(&wgpu::CommandEncoderDescriptor {
                    label: Some("sample"),
                });
            {
                let mut pass = encoder.begin_compute_pass(&wgpu::ComputePassDescriptor {
                    label: Some("sample"),
                    timestamp_writes: None,
                });
                let mut current: Option<(Kernel, u32)> = None;
                for (i, d) in range.clone().zip(&dispatches[range.clone()]) {
                    if current != Some((d.kernel, d.variant)) {
                        pass.set_pipeline(gpu.pipeline_variant(d.kernel, d.variant));
                        current = Some((d.kernel, d.variant));
                    }
                    pass.set_bind_group(
                        0,
                        &bind_groups[d.bind_group],
                        &[(i as u64 * PARAM_STRIDE) as u32],
                    );
                    if let Some(t) = timer.filter(|_| (i as u32) < timed) {
                        pass.write_timestamp(&t.queries, i as u32);
                    }
                    let (x, y) = grid(d.invocations, max_dim);
                    pass.dispatch_workgroups(x, y, 1);
                }
                if let Some(t) = timer {
                    pass.write_timestamp(&t.queries, timed + n as u32);
                }
            }
            if last {
                if let Some(t) = timer {
                    encoder.resolve_query_set(&t.queries, 0..queries, &t.resolve, 0);
                    encoder.copy_buffer_to_buffer(
                        &t.resolve,
                        0,
                        &t.readback,
                        0,
                        queries as u64 * 8,
                    );
                }
                let mut at = 0;
                for (buf, offset, bytes) in outputs {
                    encoder.copy_buffer_to_buffer(buf, *offset, readback, at, *bytes);
                    at += bytes;
                }
            }
            submitted = Some(gpu.queue.submit(Some(encoder.finish())));
        }
        let slice = readback.slice(0..total.max(4));
        let (tx, rx) = std::sync::mpsc::channel();
        if let Some(index) = submitted {
            slice.map_async(wgpu::MapMode::Read, move |r| {
                let _ = tx.send(r);
            });
            if let Some(t) = timer {
                t.readback
                    .slice(0..queries as u64 * 8)
                    .map_async(wgpu::MapMode::Read, |_| {});
            }
            poll = wait(&gpu, index);
        }
        let oom = pollster::block_on(oom.pop());
        let validation = pollster::block_on(validation.pop());
        if let Some(e) = validation.or(oom) {
            return Err(Error::Gpu {
                during: "sample".into(),
                reason: e.to_string(),
            });
        }
        self.profile.clear();
        if gpu.is_lost() {
            return Err(Error::Gpu {
                during: "sample".into(),
                reason: "the device was lost during the call; create a new engine".into(),
            });
        }
        poll.map_err(|e| Error::Gpu {
            during: "wait for the GPU".into(),
            reason: e.to_string(),
        })?;
        if let Some(done) = cancelled {
            return Err(Error::Cancelled { done });
        }
        match rx.recv() {
            Ok(Ok(())) => {}
            Ok(Err(e)) => {
                return Err(Error::Gpu {
                    during: "readback".into(),
                    reason: e.to_string(),
                })
            }
            Err(_) => {
                return Err(Error::Gpu {
                    during: "readback".into(),
                    reason: "the map callback never ran".into(),
                })
            }
        }
        let out = {
            let view = slice.get_mapped_range().map_err(|e| Error::Gpu {
                during: "readback".into(),
                reason: e.to_string(),
            })?;
            bytemuck::pod_collect_to_vec::<u8, f32>(&view[..total as usize])
        };
        readback.unmap();
        if let Some(t) = timer {
            let slice = t.readback.slice(0..queries as u64 * 8);
            if let Ok(view) = slice.get_mapped_range() {
                let ticks: Vec<u64> = bytemuck::pod_collect_to_vec(&view[..]);
                let period = gpu.queue.get_timestamp_period() as f64 * 1e-9;
                // A dispatch ends where the next one starts, or at its
                // segment's end stamp when it is the segment's last timed one.
                let timed = timed as usize;
                self.profile = (0..timed)
                    .map(|i| {
                        let segment = i / per_submit;
                        let end = if i + 1 < timed && i + 1 < segments[segment].end {
                            ticks[i + 1]
                        } else {
                            ticks[timed + segment]
                        };
                        end.saturating_sub(ticks[i]) as f64 * period
                    })
                    .collect();
            }
            t.readback.unmap();
        }
        self.stats = CallStats {
            dispatches: dispatches.len(),
            passes: segments.len(),
            submits: segments.len(),
            readbacks: 1,
            network_dispatches: dispatches
                .iter()
                .filter(|d| !matches!(d.kernel, Kernel::Solver | Kernel::Rng))
                .count(),
            ..CallStats::default()
        };
        Ok(out)
    }
}

/// Waits for `index` to complete. GL: in short slices (its context lock is
/// held through one wait, and another thread that needs the device panics
/// after 6 s without it; calls there are serialised anyway). Elsewhere one
/// wait to completion: a wait that times out trips wgpu-core 30's
/// queue-empty assert in Device::maintain when another thread triages
/// meanwhile (gfx-rs/wgpu#9958, fixed after 30).
fn wait(
    gpu: &Gpu,
    index: wgpu::SubmissionIndex,
) -> std::result::Result<wgpu::PollStatus, wgpu::PollError> {
    let wait_slice = gpu.is_gl().then(|| std::time::Duration::from_millis(50));
    loop {
        match gpu.device.poll(wgpu::PollType::Wait {
            submission_index: Some(index.clone()),
            timeout: wait_slice,
        }) {
            Err(wgpu::PollError::Timeout) if !gpu.is_lost() => continue,
            Err(e) => {
                // The submit did not go through (a destroyed device, say):
                // one plain wait lets wgpu notice and report the loss.
                let _ = gpu.device.poll(wgpu::PollType::wait_indefinitely());
                break Err(e);
            }
            ok => break ok,
        }
    }
}
