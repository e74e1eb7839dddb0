//! CleanDiffuser DiT1d, ChiUNet1d, ChiTransformer, PearceMlp and JannerUNet1d models at the pipelines' published
//! sizes with random weights (`scoreflow synth dd_hopper`): benchmarks and
//! checks of sizes no fixture ships (docs/cleandiffuser.md §4).

use super::{BackboneConfig, CdConfig, InvDynConfig, SdeClass, SdeConfig};
use crate::model::chi_transformer::{ChiTransformerClass, ChiTransformerConfig};
use crate::model::chi_unet::{ChiClass, ChiUnet1dConfig};
use crate::model::dit1d::{ConditionConfig, Dit1dConfig, DitClass, TimeEmbedding};
use crate::model::janner_unet::{JannerClass, JannerUnet1dConfig};
use crate::model::pearce_mlp::{PearceClass, PearceMlpConfig};
use crate::weights::{ModelMeta, Tensor};
use std::collections::BTreeMap;

/// The preset names.
pub const PRESETS: &[&str] = &[
    "dd_hopper",
    "dp_pusht_dit",
    "dp_pusht_chiunet",
    "dbc_kitchen_pearce",
    "diffuser_hopper",
    "dp_pusht_transformer",
];

/// (config, sampler, steps, guidance) of a preset.
fn preset(name: &str) -> Option<(CdConfig, &'static str, usize, f32)> {
    let dit = |in_dim, emb_dim, d_model, n_heads, depth, horizon, condition| Dit1dConfig {
        class: DitClass::DiT1d,
        in_dim,
        emb_dim,
        d_model,
        n_heads,
        depth,
        horizon,
        timestep_emb_type: TimeEmbedding::Fourier,
        condition: Some(condition),
    };
    let sde = |class, noise_schedule: &str, bounds: Option<usize>| SdeConfig {
        class,
        diffusion_steps: 0,
        predict_noise: true,
        noise_schedule: noise_schedule.into(),
        x_min: bounds.map(|n| vec![-1.0; n]),
        x_max: bounds.map(|n| vec![1.0; n]),
        edm: None,
        fix_mask: None,
    };
    match name {
        // dd_d4rl_mujoco.py, hopper: DiT1d(11, 128, 320, 10 heads, depth 2),
        // horizon 32, return condition MLP(1 -> 128, [128], SiLU), linear
        // ContinuousDiffusionSDE, DDIM 20 at w 1.2; MlpInvDynamic(11, 3, 512).
        "dd_hopper" => Some((
            CdConfig {
                backbone: BackboneConfig::Dit(dit(
                    11,
                    128,
                    320,
                    10,
                    2,
                    32,
                    ConditionConfig::Mlp {
                        in_dim: 1,
                        hidden_dims: vec![128],
                        act: "SiLU".into(),
                    },
                )),
                invdyn: Some(InvDynConfig {
                    o_dim: 11,
                    a_dim: 3,
                    hidden_dim: 512,
                    out_activation: "Tanh".into(),
                }),
                diffusion: sde(SdeClass::ContinuousDiffusionSDE, "linear", None),
                temperature: 0.5,
            },
            "ddim",
            20,
            1.2,
        )),
        // dp_pusht.py with nn=dit: DiT1d(2, 128, 320, 10 heads, depth 2),
        // horizon 10, obs condition MLP(2 x 5 -> 256 -> 128, ReLU); the
        // pipeline's default process (configs/dp/pusht/dit: `diffusion:
        // ddpm`, `sample_steps: 5`): legacy DDPM T = 5 with bounds +-1.
        "dp_pusht_dit" => Some((
            CdConfig {
                backbone: BackboneConfig::Dit(dit(
                    2,
                    128,
                    320,
                    10,
                    2,
                    10,
                    ConditionConfig::Mlp {
                        in_dim: 10,
                        hidden_dims: vec![256],
                        act: "ReLU".into(),
                    },
                )),
                invdyn: None,
                diffusion: SdeConfig {
                    diffusion_steps: 5,
                    ..sde(SdeClass::Ddpm, "cosine", Some(20))
                },
                temperature: 1.0,
            },
            "ddpm",
            5,
            1.0,
        )),
        // dp_pusht.py with nn=chi_unet: ChiUNet1d(2, 5, To 2, model_dim 256,
        // emb 256, kernel 5, FiLM, dim_mult [1, 2, 2]) (68.9M parameters),
        // 16 actions, IdentityCondition, legacy DDPM T = 5 (cosine betas,
        // bounds +-1): 5 evaluations per call.
        "dp_pusht_chiunet" => Some((
            CdConfig {
                backbone: BackboneConfig::Chi(ChiUnet1dConfig {
                    class: ChiClass::ChiUNet1d,
                    act_dim: 2,
                    obs_dim: 5,
                    to: 2,
                    model_dim: 256,
                    emb_dim: 256,
                    kernel_size: 5,
                    cond_predict_scale: true,
                    dim_mult: vec![1, 2, 2],
                    horizon: 16,
                    timestep_emb_type: TimeEmbedding::Positional,
                }),
                invdyn: None,
                diffusion: SdeConfig {
                    diffusion_steps: 5,
                    ..sde(SdeClass::Ddpm, "cosine", Some(32))
                },
                temperature: 1.0,
            },
            "ddpm",
            5,
            1.0,
        )),
        // dbc_kitchen.py with nn=pearce_mlp: PearceMlp(9 actions, To 2,
        // emb 128, hidden 512) behind PearceObsCondition(60 -> 128), legacy
        // DDPM T = 50 (cosine) without bounds, as dbc_kitchen.py builds it
        // (the pipeline clips the actions instead: ChunkPolicy's default);
        // its sample_x adds 8 noise-free t = 0 steps (`--extra-steps 8`).
        "dbc_kitchen_pearce" => Some((
            CdConfig {
                backbone: BackboneConfig::Pearce(PearceMlpConfig {
                    class: PearceClass::PearceMlp,
                    act_dim: 9,
                    to: 2,
                    emb_dim: 128,
                    hidden_dim: 512,
                    timestep_emb_type: TimeEmbedding::Positional,
                    obs_dim: 60,
                }),
                invdyn: None,
                diffusion: SdeConfig {
                    diffusion_steps: 50,
                    ..sde(SdeClass::Ddpm, "cosine", None)
                },
                temperature: 1.0,
            },
            "ddpm",
            50,
            1.0,
        )),
        // diffuser_d4rl_mujoco.py, hopper: JannerUNet1d(11 + 3, model_dim
        // 32, emb 32, dim_mult [1, 2, 2, 2], kernel 5), horizon 32,
        // unconditional, DiscreteDiffusionSDE T = 20 predicting x0, ddpm 20
        // steps at temperature 0.5 (the pipeline's value classifier guidance
        // is not supported: this samples without it).
        "diffuser_hopper" => Some((
            CdConfig {
                backbone: BackboneConfig::Janner(JannerUnet1dConfig {
                    class: JannerClass::JannerUNet1d,
                    in_dim: 14,
                    model_dim: 32,
                    emb_dim: 32,
                    kernel_size: 5,
                    dim_mult: vec![1, 2, 2, 2],
                    horizon: 32,
                    timestep_emb_type: TimeEmbedding::Positional,
                    condition: None,
                }),
                invdyn: None,
                diffusion: SdeConfig {
                    diffusion_steps: 20,
                    predict_noise: false,
                    ..sde(SdeClass::DiscreteDiffusionSDE, "cosine", None)
                },
                temperature: 0.5,
            },
            "ddpm",
            20,
            1.0,
        )),
        // dp_pusht.py with nn=chi_transformer: ChiTransformer(2, 5, Ta 10,
        // To 2, d 256, 4 heads, 4 layers), legacy DDPM T = 5, bounds +-1.
        "dp_pusht_transformer" => Some((
            CdConfig {
                backbone: BackboneConfig::ChiT(ChiTransformerConfig {
                    class: ChiTransformerClass::ChiTransformer,
                    act_dim: 2,
                    obs_dim: 5,
                    ta: 10,
                    to: 2,
                    d_model: 256,
                    nhead: 4,
                    num_layers: 4,
                    timestep_emb_type: TimeEmbedding::Positional,
                }),
                invdyn: None,
                diffusion: SdeConfig {
                    diffusion_steps: 5,
                    ..sde(SdeClass::Ddpm, "cosine", Some(20))
                },
                temperature: 1.0,
            },
            "ddpm",
            5,
            1.0,
        )),
        _ => None,
    }
}

/// Random tensors for every tensor `cfg` expects (deterministic in `seed`):
/// weights uniform in +-1/sqrt(fan_in) (fan_in: every axis after the first,
/// so a conv's in x taps), norm scales (1-D weights) 1 +- 0.05, biases in
/// +-0.05, FourierEmbedding's freqs in +-16 (upstream draws randn * 16).
pub fn random_tensors(cfg: &CdConfig, seed: u64) -> BTreeMap<String, Tensor> {
    let mut state = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    let mut uniform = move || {
        state ^= state >> 12;
        state ^= state << 25;
        state ^= state >> 27;
        ((state.wrapping_mul(0x2545_F491_4F6C_DD1D) >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
    };
    let mut tensors = BTreeMap::new();
    for e in cfg.expected_tensors() {
        let n: usize = e.shape.iter().product();
        let fan_in = e.shape[1..].iter().product::<usize>().max(1) as f32;
        let (scale, offset) = if e.name.ends_with("freqs") {
            (16.0, 0.0)
        } else if e.shape.len() == 1 && e.name.ends_with(".weight") {
            (0.05, 1.0)
        } else if e.shape.len() == 1 {
            (0.05, 0.0)
        } else {
            (1.0 / fan_in.sqrt(), 0.0)
        };
        let data = (0..n).map(|_| offset + uniform() * scale).collect();
        tensors.insert(
            e.name.clone(),
            Tensor {
                shape: e.shape.clone(),
                data,
            },
        );
    }
    tensors
}

/// A model file's metadata and random tensors (deterministic in `seed`).
pub fn random_model(name: &str, seed: u64) -> Option<(ModelMeta, BTreeMap<String, Tensor>)> {
    let (cfg, sampler, steps, guidance) = preset(name)?;
    let meta = cfg.meta(
        sampler,
        steps,
        guidance,
        Some(format!(
            "random weights at the {name} preset's size (seed {seed})"
        )),
    );
    Some((meta, random_tensors(&cfg, seed)))
}
