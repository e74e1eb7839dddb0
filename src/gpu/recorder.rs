//! Records a whole sample call (every step, both CFG halves, every chunk) as
//! a list of dispatches, then runs it as one encoder, one compute pass, one
//! submit and one readback. Parameters go into one uniform buffer, one
//! 256-byte record per dispatch, bound by dynamic offset.

use super::{grid, Gpu, Kernel};
use crate::error::{Error, Result};
use std::sync::Arc;

/// Bytes per parameter record (the common min_uniform_buffer_offset_alignment).
pub const PARAM_STRIDE: u64 = 256;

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

/// Per-plan state that lives across calls: the parameter buffer (grown only
/// when a call needs more records) and the readback buffer.
pub struct Recorder {
    gpu: Arc<Gpu>,
    pub params: wgpu::Buffer,
    capacity: u64,
    readback: Option<(wgpu::Buffer, u64)>,
    staging: Vec<u8>,
    pub stats: CallStats,
}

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
        }
    }

    fn param_buffer(gpu: &Gpu, records: u64) -> wgpu::Buffer {
        gpu.count_buffer();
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
            gpu.count_buffer();
            let buf = gpu.device.create_buffer(&wgpu::BufferDescriptor {
                label: Some("readback"),
                size,
                usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
                mapped_at_creation: false,
            });
            self.readback = Some((buf, size));
        }
        let readback = &self.readback.as_ref().unwrap().0;

        let validation = gpu.device.push_error_scope(wgpu::ErrorFilter::Validation);
        let oom = gpu.device.push_error_scope(wgpu::ErrorFilter::OutOfMemory);
        gpu.queue.write_buffer(&self.params, 0, &self.staging);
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
            let max_dim = gpu.limits.max_compute_workgroups_per_dimension;
            let mut current: Option<(Kernel, u32)> = None;
            for (i, d) in dispatches.iter().enumerate() {
                if current != Some((d.kernel, d.variant)) {
                    pass.set_pipeline(gpu.pipeline_variant(d.kernel, d.variant));
                    current = Some((d.kernel, d.variant));
                }
                pass.set_bind_group(
                    0,
                    &bind_groups[d.bind_group],
                    &[(i as u64 * PARAM_STRIDE) as u32],
                );
                let (x, y) = grid(d.invocations, max_dim);
                pass.dispatch_workgroups(x, y, 1);
            }
        }
        let mut at = 0;
        for (buf, offset, bytes) in outputs {
            encoder.copy_buffer_to_buffer(buf, *offset, readback, at, *bytes);
            at += bytes;
        }
        gpu.queue.submit(Some(encoder.finish()));
        let slice = readback.slice(0..total.max(4));
        let (tx, rx) = std::sync::mpsc::channel();
        slice.map_async(wgpu::MapMode::Read, move |r| {
            let _ = tx.send(r);
        });
        let poll = gpu.device.poll(wgpu::PollType::wait_indefinitely());
        let oom = pollster::block_on(oom.pop());
        let validation = pollster::block_on(validation.pop());
        if let Some(e) = validation.or(oom) {
            return Err(Error::Gpu {
                during: "sample".into(),
                reason: e.to_string(),
            });
        }
        poll.map_err(|e| Error::Gpu {
            during: "wait for the GPU".into(),
            reason: e.to_string(),
        })?;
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
        self.stats = CallStats {
            dispatches: dispatches.len(),
            passes: 1,
            submits: 1,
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
