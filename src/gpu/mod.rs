//! Device and adapter choice, kernels, buffers and the one-pass recorder.

pub mod gemm;
pub mod kernels;
mod plans;
mod recorder;

pub use kernels::{Kernel, SHADERS};
pub use plans::{call_memory, PlanCache, DEFAULT_PLANS};
pub use recorder::{CallStats, Dispatch, Recorder, Submits, PARAM_STRIDE};

use crate::error::{Error, Result};
use std::sync::Arc;

/// One adapter as `scoreflow adapters` lists it.
#[derive(Clone, Debug)]
pub struct AdapterSummary {
    pub index: usize,
    pub name: String,
    pub backend: String,
    pub device_type: String,
    pub driver: String,
    /// The kernels a discrete GPU gets, on this adapter ([`Gpu::gpu_paths`]).
    pub gpu_paths: bool,
}

impl std::fmt::Display for AdapterSummary {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{}: {} ({}, {}{})",
            self.index,
            self.name,
            self.backend,
            self.device_type,
            if self.driver.is_empty() {
                String::new()
            } else {
                format!(", {}", self.driver)
            }
        )?;
        if self.gpu_paths {
            write!(f, " [GPU kernel paths]")?;
        }
        Ok(())
    }
}

fn instance() -> wgpu::Instance {
    let mut desc = wgpu::InstanceDescriptor::new_without_display_handle_from_env();
    // Vulkan first, GL (llvmpipe through EGL) as the fallback a fresh machine has.
    if std::env::var_os("WGPU_BACKEND").is_none() {
        desc.backends = wgpu::Backends::VULKAN
            | wgpu::Backends::METAL
            | wgpu::Backends::DX12
            | wgpu::Backends::GL;
    }
    wgpu::Instance::new(desc)
}

fn summary(index: usize, a: &wgpu::Adapter) -> AdapterSummary {
    let info = a.get_info();
    AdapterSummary {
        index,
        name: info.name.clone(),
        backend: format!("{:?}", info.backend),
        device_type: format!("{:?}", info.device_type),
        driver: format!("{} {}", info.driver, info.driver_info)
            .trim()
            .to_string(),
        gpu_paths: false,
    }
}

fn enumerate() -> Vec<wgpu::Adapter> {
    let mut adapters = pollster::block_on(instance().enumerate_adapters(wgpu::Backends::all()));
    // Stable order: hardware before software, Vulkan before GL.
    adapters.sort_by_key(|a| {
        let info = a.get_info();
        (rank_type(info.device_type), rank_backend(info.backend))
    });
    adapters
}

fn rank_type(t: wgpu::DeviceType) -> u8 {
    match t {
        wgpu::DeviceType::DiscreteGpu => 0,
        wgpu::DeviceType::IntegratedGpu => 1,
        wgpu::DeviceType::VirtualGpu => 2,
        wgpu::DeviceType::Other => 3,
        wgpu::DeviceType::Cpu => 4,
    }
}

fn rank_backend(b: wgpu::Backend) -> u8 {
    match b {
        wgpu::Backend::Vulkan | wgpu::Backend::Metal | wgpu::Backend::Dx12 => 0,
        wgpu::Backend::Gl => 1,
        _ => 2,
    }
}

/// Every adapter wgpu finds, in the order `SCOREFLOW_ADAPTER` indexes them.
pub fn list_adapters() -> Vec<AdapterSummary> {
    enumerate()
        .iter()
        .enumerate()
        .map(|(i, a)| summary(i, a))
        .collect()
}

/// What the engine knows about its device.
pub struct Gpu {
    pub device: wgpu::Device,
    pub queue: wgpu::Queue,
    pub adapter: AdapterSummary,
    pub limits: wgpu::Limits,
    pub is_cpu: bool,
    /// Subgroup operations are enabled, with this (min, max) subgroup size.
    pub subgroups: Option<(u32, u32)>,
    /// Timestamps can be written between dispatches (profiling).
    pub timestamps: bool,
    /// Every kernel family's pipeline, created on first use (a BESO
    /// policy needs a handful of the families), and its layout.
    pipelines: Vec<(Lazy, wgpu::BindGroupLayout)>,
    /// The linear family's pipelines by key, each created on first use (on
    /// lavapipe the Sg8 tiles take 0.05-0.33 s to create and 0.65-0.92 s
    /// to JIT at their first dispatch on a cold Mesa cache; a batch-1
    /// policy needs one or two of them).
    linear: Vec<(u32, Lazy)>,
    /// The kernel variants this adapter qualifies for (kernels::VARIANTS).
    variants: Vec<(&'static kernels::Variant, Lazy)>,
    /// What the GEMM variant choice depends on (see gemm.rs).
    pub gemm: gemm::GemmCaps,
    lost: Arc<std::sync::atomic::AtomicBool>,
    /// Buffers and bind groups created so far (a repeated call must add none).
    pub created: Counters,
    binding_cap: Option<u64>,
    /// GL only: one API call at a time. wgpu's GL backend holds its context
    /// lock through a whole submit, and a second thread that waits for it
    /// over 6 s panics; this lock makes it wait here instead.
    gl_serial: Option<Serial>,
}

/// A pipeline compiled on first use, and how to compile it.
type Lazy = std::sync::OnceLock<wgpu::ComputePipeline>;
type Compile<'a> = Box<dyn Fn() -> wgpu::ComputePipeline + 'a>;

/// Bytes of host memory still available (Linux `MemAvailable`, or less
/// where the cgroup v2 limit less its use, or the process's address-space
/// limit (`ulimit -v`) less its size, is less); `None` elsewhere.
pub fn host_memory_available() -> Option<u64> {
    let kib = kib_field(
        &std::fs::read_to_string("/proc/meminfo").ok()?,
        "MemAvailable:",
    )?;
    // In a container the cgroup's limit may be far below the host's.
    let cgroup = |name: &str| -> Option<u64> {
        std::fs::read_to_string(format!("/sys/fs/cgroup/{name}"))
            .ok()?
            .trim()
            .parse()
            .ok()
    };
    let left =
        cgroup("memory.max").map(|max| max.saturating_sub(cgroup("memory.current").unwrap_or(0)));
    // Under `ulimit -v` an allocation past the limit aborts the process
    // whatever the host has free.
    let address_space = address_space_left();
    Some(
        [left, address_space]
            .into_iter()
            .flatten()
            .fold(kib * 1024, u64::min),
    )
}

/// The soft address-space limit less the process's virtual size, where
/// there is a limit (Linux: /proc/self/limits and /proc/self/status).
fn address_space_left() -> Option<u64> {
    let limits = std::fs::read_to_string("/proc/self/limits").ok()?;
    // "Max address space   <soft>   <hard>   bytes"; "unlimited" parses as None.
    let soft: u64 = limits
        .lines()
        .find_map(|l| l.strip_prefix("Max address space"))?
        .split_whitespace()
        .next()?
        .parse()
        .ok()?;
    let size_kib = kib_field(
        &std::fs::read_to_string("/proc/self/status").ok()?,
        "VmSize:",
    )?;
    Some(soft.saturating_sub(size_kib * 1024))
}

/// The value of a `key   N kB` line of a /proc file (meminfo, status), in KiB.
fn kib_field(text: &str, key: &str) -> Option<u64> {
    text.lines()
        .find_map(|l| l.strip_prefix(key))?
        .trim()
        .trim_end_matches("kB")
        .trim()
        .parse()
        .ok()
}

/// `TooLarge` when `bytes` of host memory (for `what`) pass
/// [`host_memory_available`]: refused before the allocation aborts.
pub fn check_host_fits(what: &str, bytes: u64) -> Result<()> {
    within(host_memory_available(), what, bytes, |need, left| {
        format!("{need} of host memory, and {left} is available")
    })
}

/// [`check_host_fits`] for the host staging of a call's given noise
/// (`first` and `rest`, f32s, `copies` times over): write_buffer holds it
/// until the submit. Nothing is read when no noise is given (the per-call
/// path), and `what` is only built for an error.
pub fn check_given_noise(
    first: Option<&[f32]>,
    rest: Option<&[f32]>,
    copies: u64,
    what: impl FnOnce() -> String,
) -> Result<()> {
    let floats = first.map_or(0, <[f32]>::len) + rest.map_or(0, <[f32]>::len);
    if floats == 0 {
        return Ok(());
    }
    check_host_fits(&what(), copies * floats as u64 * 4)
}

/// `Ok` unless `bytes` pass `left` (where known); else `TooLarge` for
/// `what`, worded by `says` from the two sizes in GiB.
fn within(
    left: Option<u64>,
    what: &str,
    bytes: u64,
    says: impl FnOnce(String, String) -> String,
) -> Result<()> {
    match left {
        Some(left) if bytes > left => {
            let gib = |b: u64| format!("{:.1} GiB", b as f64 / (1u64 << 30) as f64);
            Err(Error::TooLarge(format!(
                "{what} needs about {}; split it into smaller calls",
                says(gib(bytes), gib(left))
            )))
        }
        _ => Ok(()),
    }
}

/// A reentrant turn for one thread at a time (GL only, see `gl_serial`):
/// the owner and its depth, so a call that drops a model (or a model's
/// drop inside a call) on the same thread does not deadlock. Turns go in
/// the order they were asked for (tickets): a thread that calls again and
/// again cannot keep another waiting (it kept a cancelled call waiting for
/// seconds behind calls that began after the cancel).
#[derive(Default)]
struct Serial {
    state: std::sync::Mutex<Turns>,
    free: std::sync::Condvar,
}

#[derive(Default)]
struct Turns {
    owner: Option<(std::thread::ThreadId, usize)>,
    /// The next ticket to hand out, and the one whose turn it is.
    next: u64,
    serving: u64,
}

impl Serial {
    fn acquire(&self) {
        let me = std::thread::current().id();
        let mut s = self.state.lock().unwrap_or_else(|e| e.into_inner());
        if let Some((t, depth)) = s.owner.as_mut() {
            if *t == me {
                *depth += 1;
                return;
            }
        }
        let ticket = s.next;
        s.next += 1;
        while s.owner.is_some() || s.serving != ticket {
            s = self.free.wait(s).unwrap_or_else(|e| e.into_inner());
        }
        s.owner = Some((me, 1));
    }

    fn release(&self) {
        let mut s = self.state.lock().unwrap_or_else(|e| e.into_inner());
        if let Some((_, depth)) = s.owner.as_mut() {
            *depth -= 1;
            if *depth == 0 {
                s.owner = None;
                s.serving += 1;
                self.free.notify_all();
            }
        }
    }
}

/// A held turn (`Gpu::serial`); released when dropped.
pub struct SerialGuard<'a>(&'a Serial);

impl Drop for SerialGuard<'_> {
    fn drop(&mut self) {
        self.0.release();
    }
}

/// Brackets a model's field drops on GL: its first field takes the turn
/// (`DropTurn::Take`) and its last gives it back (`DropTurn::Give`), so
/// freeing the model's buffers waits for another thread's call instead of
/// timing out on wgpu's context lock.
pub enum DropTurn {
    Take(Arc<Gpu>),
    Give(Arc<Gpu>),
}

impl Drop for DropTurn {
    fn drop(&mut self) {
        match self {
            DropTurn::Take(g) => {
                if let Some(s) = &g.gl_serial {
                    s.acquire()
                }
            }
            DropTurn::Give(g) => {
                if let Some(s) = &g.gl_serial {
                    s.release()
                }
            }
        }
    }
}

#[derive(Default, Debug)]
pub struct Counters {
    pub buffers: std::sync::atomic::AtomicU64,
    pub bind_groups: std::sync::atomic::AtomicU64,
    /// Bytes of every buffer created, for the memory reports.
    pub buffer_bytes: std::sync::atomic::AtomicU64,
}

impl Counters {
    /// Bytes of every buffer created so far.
    pub fn bytes(&self) -> u64 {
        self.buffer_bytes.load(std::sync::atomic::Ordering::Relaxed)
    }

    pub fn snapshot(&self) -> (u64, u64) {
        use std::sync::atomic::Ordering::Relaxed;
        (self.buffers.load(Relaxed), self.bind_groups.load(Relaxed))
    }
}

impl Gpu {
    /// The adapter `SCOREFLOW_ADAPTER` names (index or part of the name), else
    /// the best one: a hardware GPU, then a software adapter.
    pub fn new() -> Result<Arc<Gpu>> {
        Self::with_adapter(std::env::var("SCOREFLOW_ADAPTER").ok().as_deref())
    }

    pub fn with_adapter(wanted: Option<&str>) -> Result<Arc<Gpu>> {
        Self::with_options(wanted, None)
    }

    /// `max_binding` lowers the largest storage binding the engine uses
    /// below the device's (to exercise chunking and size errors).
    /// `SCOREFLOW_NO_SUBGROUPS=1` is [`Gpu::portable`], `SCOREFLOW_GPU_PATHS=1`
    /// [`Gpu::gpu_paths`].
    pub fn with_options(wanted: Option<&str>, max_binding: Option<u64>) -> Result<Arc<Gpu>> {
        let subgroups = std::env::var_os("SCOREFLOW_NO_SUBGROUPS").is_none();
        let gpu_paths = std::env::var_os("SCOREFLOW_GPU_PATHS").is_some();
        Self::build(wanted, max_binding, subgroups, gpu_paths)
    }

    /// The adapter with subgroup operations off: the portable kernels only
    /// (what adapters without subgroups run; tests compare the two paths).
    pub fn portable(wanted: Option<&str>) -> Result<Arc<Gpu>> {
        Self::build(wanted, None, false, false)
    }

    /// The adapter running the kernel choices of a discrete GPU with
    /// 32-lane subgroups: the workgroup-memory GEMM tiles, no 8-lane
    /// variants. On a CPU adapter this runs the GPU code paths end to end
    /// (tests, before a GPU is at hand); they are slower there than its
    /// own. Subgroup kernels still run at the adapter's own width.
    pub fn gpu_paths(wanted: Option<&str>) -> Result<Arc<Gpu>> {
        Self::build(wanted, None, true, true)
    }

    fn build(
        wanted: Option<&str>,
        max_binding: Option<u64>,
        subgroups: bool,
        gpu_paths: bool,
    ) -> Result<Arc<Gpu>> {
        let adapters = enumerate();
        if adapters.is_empty() {
            return Err(Error::NoAdapter(
                "wgpu enumerated no Vulkan, Metal, DX12 or GL adapter".into(),
            ));
        }
        let index = match wanted.map(str::trim).filter(|w| !w.is_empty()) {
            None => 0,
            Some(w) => {
                let lower = w.to_lowercase();
                // A number is an index only: "5" must not match the "15" in
                // an adapter's name when there are fewer adapters.
                match w.parse::<usize>() {
                    Ok(i) => (i < adapters.len()).then_some(i),
                    Err(_) => adapters.iter().position(|a| {
                        let s = summary(0, a);
                        s.name.to_lowercase().contains(&lower) || s.backend.to_lowercase() == lower
                    }),
                }
                .ok_or_else(|| Error::AdapterNotFound {
                    wanted: w.to_string(),
                    available: adapters
                        .iter()
                        .enumerate()
                        .map(|(i, a)| summary(i, a).to_string())
                        .collect::<Vec<_>>()
                        .join("; "),
                })?
            }
        };
        let adapter = &adapters[index];
        let info = adapter.get_info();
        let limits = adapter.limits();
        // Subgroup operations feed the fast GEMM variants; SCOREFLOW_NO_SUBGROUPS=1 turns them off.
        let mut want = if subgroups {
            wgpu::Features::SUBGROUP
        } else {
            wgpu::Features::empty()
        };
        // Per-dispatch timestamps for `scoreflow bench --profile`, where offered.
        want |= wgpu::Features::TIMESTAMP_QUERY | wgpu::Features::TIMESTAMP_QUERY_INSIDE_PASSES;
        let features = adapter.features() & want;
        let desc = wgpu::DeviceDescriptor {
            label: Some("scoreflow"),
            required_features: features,
            required_limits: limits.clone(),
            experimental_features: wgpu::ExperimentalFeatures::disabled(),
            memory_hints: wgpu::MemoryHints::Performance,
            trace: wgpu::Trace::Off,
        };
        let (device, queue) = pollster::block_on(adapter.request_device(&desc))
            .map_err(|e| Error::Device(format!("{}: {e}", info.name)))?;
        let lost = Arc::new(std::sync::atomic::AtomicBool::new(false));
        {
            let lost = lost.clone();
            device.set_device_lost_callback(move |_reason, _msg| {
                lost.store(true, std::sync::atomic::Ordering::SeqCst);
            });
        }
        // Errors are caught per call by error scopes; anything that escapes
        // them must not abort the host process.
        device.on_uncaptured_error(Arc::new(|e| {
            eprintln!("scoreflow: uncaptured wgpu error: {e}");
        }));
        let scope = device.push_error_scope(wgpu::ErrorFilter::Validation);
        let pipelines: Vec<_> = (Kernel::ALL.iter())
            .map(|k| (std::sync::OnceLock::new(), k.layout(&device)))
            .collect();
        let mut gemm = gemm::GemmCaps::from_adapter(&info, features, &limits);
        if gpu_paths {
            gemm.device_type = wgpu::DeviceType::DiscreteGpu;
        }
        let family = gemm.family();
        let mut shared: Vec<u32> = (family.keys().iter())
            .map(|&key| family.shared_key(key))
            .collect();
        shared.dedup();
        let linear = (shared.into_iter())
            .map(|key| (key, std::sync::OnceLock::new()))
            .collect();
        let subgroups = features
            .contains(wgpu::Features::SUBGROUP)
            .then_some((info.subgroup_min_size, info.subgroup_max_size));
        // GPU paths: only the variants 32-lane subgroups qualify for too
        // (the kernels read the real size at run time).
        let variants = kernels::VARIANTS
            .iter()
            .filter(|v| v.fits(subgroups) && (!gpu_paths || v.fits(Some((32, 32)))))
            .filter(|_| std::env::var_os("SCOREFLOW_NO_VARIANTS").is_none())
            .map(|v| (v, std::sync::OnceLock::new()))
            .collect();
        if let Some(e) = pollster::block_on(scope.pop()) {
            return Err(Error::Gpu {
                during: "pipeline creation".into(),
                reason: e.to_string(),
            });
        }
        let gl_serial = (info.backend == wgpu::Backend::Gl).then(Default::default);
        Ok(Arc::new(Gpu {
            gl_serial,
            device,
            queue,
            adapter: AdapterSummary {
                gpu_paths,
                ..summary(index, adapter)
            },
            limits,
            is_cpu: info.device_type == wgpu::DeviceType::Cpu,
            subgroups,
            timestamps: features.contains(
                wgpu::Features::TIMESTAMP_QUERY | wgpu::Features::TIMESTAMP_QUERY_INSIDE_PASSES,
            ),
            pipelines,
            linear,
            variants,
            gemm,
            lost,
            created: Counters::default(),
            binding_cap: max_binding,
        }))
    }

    pub fn count_buffer(&self, bytes: u64) {
        use std::sync::atomic::Ordering::Relaxed;
        self.created.buffers.fetch_add(1, Relaxed);
        self.created.buffer_bytes.fetch_add(bytes, Relaxed);
    }

    pub fn pipeline(&self, k: Kernel) -> &wgpu::ComputePipeline {
        let (slot, layout) = &self.pipelines[k as usize];
        slot.get_or_init(|| k.compile(&self.device, layout))
    }

    /// The slot of a non-linear pipeline, and how to compile it.
    fn lazy_pipeline(&self, k: Kernel, variant: u32) -> Option<(&Lazy, Compile<'_>)> {
        let layout = self.layout(k);
        if variant == 0 {
            let slot = &self.pipelines[k as usize].0;
            return Some((slot, Box::new(move || k.compile(&self.device, layout))));
        }
        let (v, slot) = self
            .variants
            .iter()
            .find(|(v, _)| (v.kernel, v.variant) == (k, variant))?;
        Some((
            slot,
            Box::new(move || gemm::build(&self.device, layout, v.file, v.source, &[])),
        ))
    }

    /// Compiles the pipelines `dispatches` use that are not built yet, each
    /// under its own error scopes, so a failure is an error that names the
    /// kernel (and is not cached: a later call tries again).
    pub fn prepare(&self, dispatches: &[Dispatch]) -> Result<()> {
        for d in dispatches.iter().filter(|d| d.kernel != Kernel::Linear) {
            let Some((slot, compile)) = self.lazy_pipeline(d.kernel, d.variant) else {
                return Err(Error::Gpu {
                    during: "pipeline choice".into(),
                    reason: format!("{:?} variant {} was not offered", d.kernel, d.variant),
                });
            };
            self.compile_scoped(slot, compile, || {
                format!("pipeline creation ({:?}, variant {})", d.kernel, d.variant)
            })?;
        }
        for d in dispatches.iter().filter(|d| d.kernel == Kernel::Linear) {
            let family = self.gemm.family();
            let wanted = family.shared_key(d.variant);
            let known = family.keys().contains(&d.variant);
            let Some((key, slot)) = (self.linear.iter()).find(|(v, _)| known && *v == wanted)
            else {
                return Err(Error::Gpu {
                    during: "linear pipeline choice".into(),
                    reason: format!("no {:?} pipeline has key {}", self.gemm.family(), d.variant),
                });
            };
            let compile =
                || (self.gemm.family()).pipeline(&self.device, self.layout(Kernel::Linear), *key);
            self.compile_scoped(slot, compile, || {
                format!(
                    "pipeline creation ({:?} linear, key {key})",
                    self.gemm.family()
                )
            })?;
        }
        Ok(())
    }

    /// Fills `slot` with `compile()`'s pipeline, built under validation and
    /// internal error scopes; a failure is an error (`during`) and leaves
    /// the slot empty, so a later call tries again.
    fn compile_scoped(
        &self,
        slot: &Lazy,
        compile: impl FnOnce() -> wgpu::ComputePipeline,
        during: impl FnOnce() -> String,
    ) -> Result<()> {
        if slot.get().is_some() {
            return Ok(());
        }
        let validation = self.device.push_error_scope(wgpu::ErrorFilter::Validation);
        let internal = self.device.push_error_scope(wgpu::ErrorFilter::Internal);
        let pipeline = compile();
        let internal = pollster::block_on(internal.pop());
        let validation = pollster::block_on(validation.pop());
        if let Some(e) = validation.or(internal) {
            return Err(Error::Gpu {
                during: during(),
                reason: e.to_string(),
            });
        }
        let _ = slot.set(pipeline);
        Ok(())
    }

    /// The pipeline of `variant` (a linear tile shape) within kernel `k`.
    /// Linear pipelines are compiled here if [`Gpu::prepare`] did not.
    pub fn pipeline_variant(&self, k: Kernel, variant: u32) -> &wgpu::ComputePipeline {
        if k == Kernel::Linear {
            let wanted = self.gemm.family().shared_key(variant);
            let (key, p) = (self.linear.iter())
                .find(|(v, _)| *v == wanted)
                .unwrap_or_else(|| panic!("no linear pipeline has key {variant}"));
            return p
                .get_or_init(|| (self.gemm.family()).pipeline(&self.device, self.layout(k), *key));
        }
        // Callers ask only for what `has_variant` offered: a variant's
        // Params differ from the family's own, so no silent fallback.
        let (slot, compile) = (self.lazy_pipeline(k, variant))
            .unwrap_or_else(|| panic!("{k:?} variant {variant} was not offered"));
        slot.get_or_init(compile)
    }

    /// Whether this adapter has variant `variant` of kernel `k` (kernels::VARIANTS).
    pub fn has_variant(&self, k: Kernel, variant: u32) -> bool {
        (self.variants.iter()).any(|(v, _)| (v.kernel, v.variant) == (k, variant))
    }

    pub fn layout(&self, k: Kernel) -> &wgpu::BindGroupLayout {
        &self.pipelines[k as usize].1
    }

    pub fn is_lost(&self) -> bool {
        self.lost.load(std::sync::atomic::Ordering::SeqCst)
    }

    /// Bytes of memory the device can still give buffers, where known: a
    /// CPU adapter's memory is the host's ([`host_memory_available`]); a
    /// GPU's is not reported through wgpu (an allocation past it fails with
    /// an error).
    pub fn memory_budget(&self) -> Option<u64> {
        self.is_cpu.then(host_memory_available).flatten()
    }

    /// `TooLarge` when `bytes` (of `what`) pass [`Gpu::memory_budget`]:
    /// refused up front rather than allocated until the process aborts.
    pub fn check_fits(&self, what: &str, bytes: u64) -> Result<()> {
        within(self.memory_budget(), what, bytes, |need, left| {
            format!("{need}, and this adapter's memory (the host's) has {left} available")
        })
    }

    /// The GL backend (one call at a time: see `gl_serial`).
    pub fn is_gl(&self) -> bool {
        self.gl_serial.is_some()
    }

    /// Held by each public call that uses the device (load, sample,
    /// predict, memory report, plan eviction): `Some` on GL, where calls
    /// must not overlap (see `gl_serial`), `None` elsewhere.
    pub fn serial(&self) -> Option<SerialGuard<'_>> {
        self.gl_serial.as_ref().map(|s| {
            s.acquire();
            SerialGuard(s)
        })
    }

    /// `Err` once the device is lost: nothing built on it would run.
    pub fn check_alive(&self, during: &str) -> Result<()> {
        if self.is_lost() {
            return Err(Error::Gpu {
                during: during.into(),
                reason: "the device was lost; create a new Gpu".into(),
            });
        }
        Ok(())
    }

    /// Largest storage binding, in bytes, a kernel may see: at most 2 GiB,
    /// so every float index and slot offset fits the shaders' u32 arithmetic
    /// (Metal reports its whole buffer size, many GiB, as the binding limit).
    pub fn max_binding(&self) -> u64 {
        let device = self
            .limits
            .max_storage_buffer_binding_size
            .min(self.limits.max_buffer_size)
            .min(1 << 31);
        self.binding_cap.map_or(device, |c| c.min(device))
    }

    /// A weight buffer holding `data`, or a clear error when one binding
    /// cannot hold it.
    pub fn upload_weights(&self, name: &str, data: &[f32]) -> Result<wgpu::Buffer> {
        let bytes = data.len() as u64 * 4;
        if bytes > self.max_binding() {
            return Err(Error::TooLarge(format!(
                "tensor `{name}` needs {bytes} bytes in one binding; this device allows {} ({})",
                self.max_binding(),
                self.adapter.name
            )));
        }
        Ok(self.upload(name, data))
    }

    /// A storage buffer holding `data` (rounded up to 16 bytes for vec4 views).
    pub fn upload(&self, label: &str, data: &[f32]) -> wgpu::Buffer {
        let buf = self.storage(label, data.len() as u64 * 4);
        self.queue.write_buffer(&buf, 0, bytemuck::cast_slice(data));
        buf
    }

    /// A zeroed storage buffer of at least `bytes` bytes.
    pub fn storage(&self, label: &str, bytes: u64) -> wgpu::Buffer {
        let size = bytes.max(16).next_multiple_of(16);
        self.count_buffer(size);
        self.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some(label),
            size,
            usage: wgpu::BufferUsages::STORAGE
                | wgpu::BufferUsages::COPY_DST
                | wgpu::BufferUsages::COPY_SRC,
            mapped_at_creation: false,
        })
    }

    /// A bind group for kernel `k`: the parameter record first, then `buffers`
    /// in binding order.
    pub fn bind(
        &self,
        k: Kernel,
        params: &wgpu::Buffer,
        buffers: &[&wgpu::Buffer],
    ) -> wgpu::BindGroup {
        let mut entries = vec![wgpu::BindGroupEntry {
            binding: 0,
            resource: wgpu::BindingResource::Buffer(wgpu::BufferBinding {
                buffer: params,
                offset: 0,
                size: Some(std::num::NonZeroU64::new(PARAM_STRIDE).unwrap()),
            }),
        }];
        for (i, b) in buffers.iter().enumerate() {
            entries.push(wgpu::BindGroupEntry {
                binding: i as u32 + 1,
                resource: b.as_entire_binding(),
            });
        }
        self.created
            .bind_groups
            .fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        self.device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some(k.name()),
            layout: self.layout(k),
            entries: &entries,
        })
    }
}

/// Splits `invocations` (workgroups of 64) into a 2-D grid within the
/// per-dimension dispatch limit; kernels rebuild the linear index.
pub fn grid(invocations: u64, max_dim: u32) -> (u32, u32) {
    let groups = invocations.div_ceil(64).max(1);
    let x = groups.min(max_dim as u64);
    let y = groups.div_ceil(x);
    (x as u32, y as u32)
}

// Debug for apps that derive it on structs holding a device: what it is,
// not its wgpu handles.
impl std::fmt::Debug for Gpu {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Gpu")
            .field("adapter", &self.adapter.to_string())
            .field("subgroups", &self.subgroups)
            .finish_non_exhaustive()
    }
}

#[cfg(test)]
mod serial_tests {
    use super::Serial;
    use std::sync::{Arc, Mutex};

    #[test]
    fn turns_go_in_the_order_they_were_asked_for() {
        let s = Arc::new(Serial::default());
        s.acquire();
        // Reentrant on the owning thread.
        s.acquire();
        s.release();
        let order = Arc::new(Mutex::new(Vec::new()));
        let (s2, o2) = (s.clone(), order.clone());
        let waiter = std::thread::spawn(move || {
            s2.acquire();
            o2.lock().unwrap().push("waiter");
            s2.release();
        });
        // Once the waiter holds its ticket, give the turn back and ask
        // again at once: the waiter goes first.
        while s.state.lock().unwrap().next < 2 {
            std::thread::yield_now();
        }
        s.release();
        s.acquire();
        order.lock().unwrap().push("owner again");
        s.release();
        waiter.join().unwrap();
        assert_eq!(*order.lock().unwrap(), ["waiter", "owner again"]);
    }
}
