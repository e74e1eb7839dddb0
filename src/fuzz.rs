//! Fuzz targets and a small mutation engine (no nightly toolchain needed):
//! every target takes arbitrary bytes and must return, never panic or hang.
//! `examples/fuzz.rs` runs them for millions of executions; `tests/fuzz.rs`
//! replays the committed corpus plus fresh mutations in CI.

use crate::engine::{Model, SampleRequest, Settings};
use crate::gpu::Gpu;
use crate::weights::ModelFile;
use std::path::PathBuf;
use std::sync::Arc;

pub const TARGETS: &[&str] = &["model_file", "request", "torch_zip", "hydra_config"];

/// Model files: safetensors header, metadata JSON, tensor table, dtypes,
/// shapes, offsets; files that parse are also loaded onto the GPU.
pub fn model_file(gpu: &Arc<Gpu>, data: &[u8]) {
    if let Ok(file) = ModelFile::from_bytes(PathBuf::from("fuzz.safetensors"), data) {
        let _ = Model::from_file(gpu.clone(), &file);
    }
}

/// Checkpoint readers: torch zip-pickle.
pub fn torch_zip(data: &[u8]) {
    let _ = crate::convert::pickle::read_torch_zip(std::path::Path::new("fuzz.pth"), data);
}

/// Hydra configs with `${...}` interpolation.
pub fn hydra_config(data: &[u8]) {
    if let Ok(text) = std::str::from_utf8(data) {
        if let Ok(cfg) =
            crate::convert::HydraConfig::parse(std::path::Path::new("config.yaml"), text)
        {
            for key in [
                "agents.model.inner_model.embed_dim",
                "agents.sigma_min",
                "obs_dim",
                "a.b.c",
            ] {
                let _ = cfg.lookup(key);
            }
        }
    }
}

/// A sample request decoded from bytes (shapes, values, sampler options)
/// on a small valid model. Most decoded requests are valid, so the GPU path
/// runs; flag bits break shapes, values or options. Returns whether the
/// request was accepted.
pub fn request(model: &Model, data: &[u8]) -> bool {
    let mut r = Reader { data, at: 0 };
    let d = model.dims();
    let flags = r.byte();
    let broken = flags & 0x80 != 0;
    let batch = 1 + r.byte() as usize % 8 - usize::from(broken && r.byte().is_multiple_of(4));
    let t =
        1 + r.byte() as usize % d.obs_seq_len + usize::from(broken && r.byte().is_multiple_of(4));
    let len = |r: &mut Reader, base: usize| {
        let j = r.byte();
        if broken && j.is_multiple_of(3) {
            base.saturating_add(j as usize % 5).saturating_sub(2)
        } else {
            base
        }
    };
    let n_obs = len(&mut r, batch * t * d.obs_dim);
    let n_goal = len(&mut r, batch * d.goal_seq_len * d.obs_dim);
    let samplers = crate::diffusion::samplers::SAMPLERS;
    let info = &samplers[r.byte() as usize % samplers.len()];
    let steps = 1 + r.byte() as usize % 6 - usize::from(broken && r.byte().is_multiple_of(5));
    let n_x = len(&mut r, batch * t * d.action_dim);
    let n_noise = len(
        &mut r,
        steps * info.draws_per_step * batch * t * d.action_dim,
    );
    let value = |r: &mut Reader| {
        if flags & 0x40 != 0 {
            r.value()
        } else {
            r.finite()
        }
    };
    let obs: Vec<f32> = (0..n_obs).map(|_| value(&mut r)).collect();
    let goal: Vec<f32> = (0..n_goal).map(|_| value(&mut r)).collect();
    let x_init: Vec<f32> = (0..n_x).map(|_| value(&mut r)).collect();
    let noise: Vec<f32> = (0..n_noise).map(|_| value(&mut r)).collect();
    let schedules = crate::diffusion::schedule::Schedule::ALL;
    let mut settings = Settings {
        sampler: Some(if broken && r.byte().is_multiple_of(7) {
            "nonsense".into()
        } else {
            info.name.into()
        }),
        schedule: Some(
            schedules[r.byte() as usize % schedules.len()]
                .name()
                .to_string(),
        ),
        steps: Some(steps),
        seed: r.byte() as u64,
        guidance: Some([1.0, 0.0, 1.5, 3.0][r.byte() as usize % 4]),
        ..Default::default()
    };
    if flags & 1 != 0 {
        settings.sigma_min = Some(r.value());
    }
    if flags & 2 != 0 {
        settings.sigma_max = Some(r.value());
    }
    if flags & 4 != 0 {
        settings.guidance = Some(r.value());
    }
    if flags & 8 != 0 {
        settings.rho = Some(r.value());
    }
    if flags & 16 != 0 {
        settings.options.s_churn = r.value().abs();
        settings.options.eta = r.value().abs();
        settings.options.extra_steps = r.byte() as usize % 4;
    }
    let req = SampleRequest {
        obs: &obs,
        goal: &goal,
        batch,
        x_init: (flags & 32 != 0).then_some(x_init.as_slice()),
        step_noise: r.byte().is_multiple_of(2).then_some(noise.as_slice()),
        settings,
    };
    match model.sample(&req) {
        Ok(out) => {
            // Accepted inputs give outputs of the promised shape.
            assert_eq!(out.x0.len(), batch * out.t * d.action_dim);
            true
        }
        Err(_) => false,
    }
}

struct Reader<'a> {
    data: &'a [u8],
    at: usize,
}

impl Reader<'_> {
    fn byte(&mut self) -> u8 {
        let b = self.data.get(self.at).copied().unwrap_or(0);
        self.at += 1;
        b
    }
    fn finite(&mut self) -> f32 {
        (self.byte() as f32 - 128.0) / 40.0
    }

    /// Mostly ordinary numbers, sometimes NaN, inf or huge ones.
    fn value(&mut self) -> f32 {
        match self.byte() {
            250 => f32::NAN,
            251 => f32::INFINITY,
            252 => -1e30,
            253 => 1e-30,
            254 => 0.0,
            b => (b as f32 - 125.0) / 50.0,
        }
    }
}

/// Deterministic byte mutations (xorshift64*), libFuzzer-style.
pub struct Mutator {
    state: u64,
}

impl Mutator {
    pub fn new(seed: u64) -> Self {
        Mutator {
            state: seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1,
        }
    }

    pub fn next_u64(&mut self) -> u64 {
        self.state ^= self.state >> 12;
        self.state ^= self.state << 25;
        self.state ^= self.state >> 27;
        self.state.wrapping_mul(0x2545_F491_4F6C_DD1D)
    }

    fn below(&mut self, n: usize) -> usize {
        (self.next_u64() % n.max(1) as u64) as usize
    }

    /// A mutated copy of `input`: 1 to 4 edits.
    pub fn mutate(&mut self, input: &[u8]) -> Vec<u8> {
        let mut v = input.to_vec();
        for _ in 0..1 + self.below(4) {
            let n = v.len();
            match self.below(8) {
                0 if n > 0 => {
                    let i = self.below(n);
                    v[i] ^= 1 << self.below(8);
                }
                1 if n > 0 => {
                    let i = self.below(n);
                    v[i] = [0u8, 0xff, 0x7f, 0x80, b'0', b'9', b'-', b'{'][self.below(8)];
                }
                2 if n > 0 => v.truncate(self.below(n)),
                3 => {
                    let i = self.below(n + 1);
                    let k = 1 + self.below(16);
                    let bytes: Vec<u8> = (0..k).map(|_| self.next_u64() as u8).collect();
                    v.splice(i..i, bytes);
                }
                4 if n >= 8 => {
                    let i = self.below(n - 7);
                    let word: u64 =
                        [0, 1, u32::MAX as u64, u64::MAX, 1 << 40, 0x7fff_ffff][self.below(6)];
                    v[i..i + 8].copy_from_slice(&word.to_le_bytes());
                }
                5 if n > 0 => {
                    let (a, b) = (self.below(n), self.below(n));
                    let (lo, hi) = (a.min(b), a.max(b).min(a.min(b) + 64));
                    let chunk = v[lo..hi].to_vec();
                    let at = self.below(v.len() + 1);
                    v.splice(at..at, chunk);
                }
                6 if n > 0 => {
                    // Rewrite a decimal digit (JSON numbers, YAML values).
                    if let Some(i) = (0..8)
                        .map(|_| self.below(n))
                        .find(|&i| v[i].is_ascii_digit())
                    {
                        v[i] = b'0' + self.below(10) as u8;
                    }
                }
                _ if n > 1 => {
                    let i = self.below(n - 1);
                    v.remove(i);
                }
                _ => v.push(self.next_u64() as u8),
            }
        }
        v
    }
}
