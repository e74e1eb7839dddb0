//! Fuzz targets and a small mutation engine (no nightly toolchain needed):
//! every target takes arbitrary bytes and must return, never panic or hang.
//! `examples/fuzz.rs` runs them for millions of executions; `tests/fuzz.rs`
//! replays the committed corpus plus fresh mutations in CI.

use crate::engine::{Model, SampleRequest, Settings};
use crate::gpu::Gpu;
use crate::weights::ModelFile;
use std::path::PathBuf;
use std::sync::Arc;

pub const TARGETS: &[&str] = &[
    "model_file",
    "request",
    "cd_request",
    "torch_zip",
    "hydra_config",
];

/// Model files: safetensors header, metadata JSON, tensor table, dtypes,
/// shapes, offsets; files that parse are also loaded onto the GPU.
/// Returns whether the file loaded.
pub fn model_file(gpu: &Arc<Gpu>, data: &[u8]) -> bool {
    let Ok(file) = ModelFile::from_bytes(PathBuf::from("fuzz.safetensors"), data) else {
        return false;
    };
    if crate::cd::ARCHITECTURES.contains(&file.meta.architecture.as_str()) {
        crate::cd::CleanDiffuser::from_file(gpu.clone(), &file).is_ok()
    } else {
        Model::from_file(gpu.clone(), &file).is_ok()
    }
}

/// Small CleanDiffuser DiT1d models, one per process (continuous SDE with
/// inverse dynamics, rectified flow, EDM, legacy DDPM, discrete SDE), two
/// ChiUNet1d models (legacy DDPM; continuous SDE), a PearceMlp (legacy
/// DDPM), a JannerUNet1d (discrete SDE) and a ChiTransformer (EDM), for
/// [`cd_request`].
pub fn cd_models(gpu: &Arc<Gpu>) -> Vec<crate::cd::CleanDiffuser> {
    use crate::cd::{
        BackboneConfig, CdConfig, CleanDiffuser, EdmConfig, InvDynConfig, SdeClass, SdeConfig,
    };
    use crate::model::dit1d::{ConditionConfig, Dit1dConfig, DitClass, TimeEmbedding};
    let classes = [
        SdeClass::ContinuousDiffusionSDE,
        SdeClass::ContinuousRectifiedFlow,
        SdeClass::Edm,
        SdeClass::Ddpm,
        SdeClass::DiscreteDiffusionSDE,
    ];
    let chi = |i: usize, class: SdeClass| CdConfig {
        backbone: BackboneConfig::Chi(crate::model::chi_unet::ChiUnet1dConfig {
            class: crate::model::chi_unet::ChiClass::ChiUNet1d,
            act_dim: 2,
            obs_dim: 3,
            to: 2,
            model_dim: 8,
            emb_dim: 8,
            kernel_size: 3,
            cond_predict_scale: i == 0,
            dim_mult: vec![1, 2],
            horizon: 4 << i,
            timestep_emb_type: [TimeEmbedding::Positional, TimeEmbedding::Fourier][i],
        }),
        invdyn: None,
        diffusion: SdeConfig {
            class,
            diffusion_steps: if class == SdeClass::Ddpm { 5 } else { 0 },
            predict_noise: true,
            noise_schedule: "cosine".into(),
            x_min: (i == 0).then(|| vec![-1.0; 8]),
            x_max: (i == 0).then(|| vec![1.0; 8]),
            edm: None,
            fix_mask: None,
        },
        temperature: 1.0,
    };
    let pearce = CdConfig {
        backbone: BackboneConfig::Pearce(crate::model::pearce_mlp::PearceMlpConfig {
            class: crate::model::pearce_mlp::PearceClass::PearceMlp,
            act_dim: 3,
            to: 2,
            emb_dim: 6,
            hidden_dim: 12,
            timestep_emb_type: TimeEmbedding::Positional,
            obs_dim: 2,
        }),
        invdyn: None,
        diffusion: SdeConfig {
            class: SdeClass::Ddpm,
            diffusion_steps: 6,
            predict_noise: true,
            noise_schedule: "cosine".into(),
            x_min: Some(vec![-1.0; 3]),
            x_max: Some(vec![1.0; 3]),
            edm: None,
            fix_mask: None,
        },
        temperature: 1.0,
    };
    let janner = CdConfig {
        backbone: BackboneConfig::Janner(crate::model::janner_unet::JannerUnet1dConfig {
            class: crate::model::janner_unet::JannerClass::JannerUNet1d,
            in_dim: 3,
            model_dim: 8,
            emb_dim: 8,
            kernel_size: 5,
            dim_mult: vec![1, 2],
            horizon: 8,
            timestep_emb_type: TimeEmbedding::Fourier,
            condition: Some(ConditionConfig::Mlp {
                in_dim: 2,
                hidden_dims: vec![4],
                act: "Mish".into(),
            }),
        }),
        invdyn: None,
        diffusion: SdeConfig {
            class: SdeClass::DiscreteDiffusionSDE,
            diffusion_steps: 8,
            predict_noise: false,
            noise_schedule: "linear".into(),
            x_min: None,
            x_max: None,
            edm: None,
            fix_mask: None,
        },
        temperature: 0.5,
    };
    let chit = CdConfig {
        backbone: BackboneConfig::ChiT(crate::model::chi_transformer::ChiTransformerConfig {
            class: crate::model::chi_transformer::ChiTransformerClass::ChiTransformer,
            act_dim: 2,
            obs_dim: 3,
            ta: 6,
            to: 2,
            d_model: 8,
            nhead: 2,
            num_layers: 1,
            timestep_emb_type: TimeEmbedding::Positional,
        }),
        invdyn: None,
        diffusion: SdeConfig {
            class: SdeClass::Edm,
            diffusion_steps: 0,
            predict_noise: true,
            noise_schedule: "linear".into(),
            x_min: None,
            x_max: None,
            edm: Some(EdmConfig::default()),
            fix_mask: None,
        },
        temperature: 1.0,
    };
    let chis = [
        (chi(0, SdeClass::Ddpm), "ddpm"),
        (chi(1, SdeClass::ContinuousDiffusionSDE), "ddim"),
        (pearce, "ddpm"),
        (janner, "ddim"),
        (chit, "euler"),
    ];
    classes
        .iter()
        .enumerate()
        .map(|(i, &class)| {
            let cfg = CdConfig {
                backbone: BackboneConfig::Dit(Dit1dConfig {
                    class: DitClass::DiT1d,
                    in_dim: 3,
                    emb_dim: 8,
                    d_model: 8,
                    n_heads: 2,
                    depth: 1,
                    horizon: 3 + i,
                    timestep_emb_type: TimeEmbedding::Fourier,
                    condition: Some(ConditionConfig::Mlp {
                        in_dim: 2,
                        hidden_dims: vec![5],
                        act: "ReLU".into(),
                    }),
                }),
                invdyn: (i == 0).then(|| InvDynConfig {
                    o_dim: 3,
                    a_dim: 2,
                    hidden_dim: 4,
                    out_activation: "Tanh".into(),
                }),
                diffusion: SdeConfig {
                    class,
                    diffusion_steps: if matches!(
                        class,
                        SdeClass::Ddpm | SdeClass::DiscreteDiffusionSDE
                    ) {
                        6
                    } else {
                        0
                    },
                    predict_noise: i != 4,
                    noise_schedule: ["linear", "cosine"][i % 2].into(),
                    x_min: (i == 4).then(|| vec![-1.0; 3 * (3 + i)]),
                    x_max: (i == 4).then(|| vec![1.0; 3 * (3 + i)]),
                    edm: (class == SdeClass::Edm).then(EdmConfig::default),
                    fix_mask: None,
                },
                temperature: 0.5,
            };
            let solver = match class {
                SdeClass::ContinuousRectifiedFlow | SdeClass::Edm => "euler",
                SdeClass::Ddpm => "ddpm",
                _ => "ddim",
            };
            (cfg, solver)
        })
        .chain(chis)
        .enumerate()
        .map(|(i, (cfg, solver))| {
            let meta = cfg.meta(solver, 3, 1.0, None);
            let tensors = crate::cd::presets::random_tensors(&cfg, i as u64 + 1);
            let bytes = crate::weights::model_bytes(&meta, &tensors).expect("model bytes");
            let file = ModelFile::from_bytes(PathBuf::from("fuzz.safetensors"), &bytes)
                .expect("valid model");
            CleanDiffuser::from_file(gpu.clone(), &file).expect("loads")
        })
        .collect()
}

/// A CleanDiffuser sample request decoded from bytes on one of
/// [`cd_models`]: sample count, solver, steps, step schedule, guidance,
/// temperature, Diffusion-X, warm start, prior/fix_mask, injected noise and
/// obs, with flag bits that break lengths or values. Returns whether the
/// request was accepted.
pub fn cd_request(models: &[crate::cd::CleanDiffuser], data: &[u8]) -> bool {
    use crate::cd::sde::{Solver, StepSchedule};
    use crate::cd::{CdRequest, WarmStart};
    let mut r = Reader { data, at: 0 };
    let m = &models[r.byte() as usize % models.len()];
    let flags = r.byte();
    let broken = flags & 0x80 != 0;
    let n = r.byte() as usize % 6 + usize::from(!broken);
    let bc = &m.cfg.backbone;
    let (per, cd) = (bc.per(), bc.cond_dim());
    let len = |r: &mut Reader, base: usize| {
        let j = r.byte();
        if broken && j.is_multiple_of(3) {
            base.saturating_add(j as usize % 5).saturating_sub(2)
        } else {
            base
        }
    };
    let value = |r: &mut Reader| {
        if flags & 0x40 != 0 {
            r.value()
        } else {
            r.finite()
        }
    };
    let vec = |r: &mut Reader, base: usize| -> Vec<f32> {
        let k = len(r, base);
        (0..k).map(|_| value(r)).collect()
    };
    let condition = vec(&mut r, n * cd);
    let solver = Solver::ALL[r.byte() as usize % Solver::ALL.len()];
    let steps = r.byte() as usize % 5 + usize::from(!broken);
    let schedule = StepSchedule::ALL[r.byte() as usize % StepSchedule::ALL.len()];
    let w = [1.0, 0.0, 1.5, -0.5][r.byte() as usize % 4];
    let diffusion_x = if flags & 1 != 0 {
        r.byte() as usize % 3
    } else {
        0
    };
    let level = if flags & 2 != 0 {
        r.value() as f64
    } else {
        0.4
    };
    let reference = vec(&mut r, n * per);
    let prior = vec(&mut r, n * per);
    let mask = vec(&mut r, per);
    let obs = vec(&mut r, n * 3);
    let init = vec(&mut r, n * per);
    let rows = r.byte() as usize % 8;
    let step_noise = vec(&mut r, rows * n * per);
    // The legacy pipelines refuse what they would ignore (steps other than
    // T, a step schedule; EDM a temperature): given only in broken requests.
    let class = m.cfg.diffusion.class;
    let legacy = matches!(class, crate::cd::SdeClass::Ddpm | crate::cd::SdeClass::Edm);
    let given = !legacy || broken;
    let temperature = (flags & 8 != 0).then(|| value(&mut r));
    let req = CdRequest {
        condition: &condition,
        n,
        solver: (flags & 4 != 0).then_some(solver),
        steps: (given || class == crate::cd::SdeClass::Edm).then_some(steps),
        step_schedule: given.then_some(schedule),
        temperature: temperature.filter(|_| given || class == crate::cd::SdeClass::Ddpm),
        w_cfg: Some(if flags & 16 != 0 { value(&mut r) } else { w }),
        diffusion_x,
        warm_start: (flags & 2 != 0).then_some(WarmStart {
            reference: &reference,
            level,
        }),
        prior: (flags & 32 != 0).then_some(prior.as_slice()),
        fix_mask: (flags & 32 != 0).then_some(mask.as_slice()),
        init_noise: r.byte().is_multiple_of(2).then_some(init.as_slice()),
        step_noise: r.byte().is_multiple_of(2).then_some(step_noise.as_slice()),
        seed: r.byte() as u64,
        obs: r.byte().is_multiple_of(2).then_some(obs.as_slice()),
    };
    match m.sample(&req) {
        Ok(out) => {
            // Accepted inputs give outputs of the promised shapes.
            assert_eq!(out.x0.len(), n * per);
            if let Some(a) = &out.action {
                assert_eq!(a.len(), n * m.cfg.invdyn.as_ref().expect("invdyn").a_dim);
            }
            true
        }
        Err(_) => false,
    }
}

/// Checkpoint readers: torch zip-pickle. Returns whether it read.
pub fn torch_zip(data: &[u8]) -> bool {
    crate::convert::pickle::read_torch_zip(std::path::Path::new("fuzz.pth"), data).is_ok()
}

/// Hydra configs with `${...}` interpolation. Returns whether it parsed.
pub fn hydra_config(data: &[u8]) -> bool {
    let Ok(text) = std::str::from_utf8(data) else {
        return false;
    };
    let Ok(cfg) = crate::convert::HydraConfig::parse(std::path::Path::new("config.yaml"), text)
    else {
        return false;
    };
    for key in [
        "agents.model.inner_model.embed_dim",
        "agents.sigma_min",
        "obs_dim",
        "a.b.c",
    ] {
        let _ = cfg.lookup(key);
    }
    true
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
