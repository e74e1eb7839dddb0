//! The kernel families: one WGSL file each, explicit bind group layouts
//! (binding 0 is the parameter record at a dynamic offset).

/// Every WGSL file, for validation and for building pipelines.
pub const SHADERS: &[(&str, &str)] = &[
    ("linear.wgsl", crate::gpu::gemm::PORTABLE_SOURCE),
    (
        "layernorm.wgsl",
        concat!(
            include_str!("../../shaders/layernorm_common.wgsl"),
            include_str!("../../shaders/layernorm.wgsl")
        ),
    ),
    (
        "attention.wgsl",
        concat!(
            include_str!("../../shaders/attention_common.wgsl"),
            include_str!("../../shaders/attention.wgsl")
        ),
    ),
    (
        "beso_embed.wgsl",
        include_str!("../../shaders/beso_embed.wgsl"),
    ),
    ("precond.wgsl", include_str!("../../shaders/precond.wgsl")),
    ("solver.wgsl", include_str!("../../shaders/solver.wgsl")),
    ("rng.wgsl", include_str!("../../shaders/rng.wgsl")),
    ("gmm.wgsl", include_str!("../../shaders/gmm.wgsl")),
    (
        "gather_rows.wgsl",
        include_str!("../../shaders/gather_rows.wgsl"),
    ),
    // Decision Diffuser (TemporalUnet and its DDPM step).
    (
        "conv1d.wgsl",
        concat!(
            include_str!("../../shaders/conv1d_common.wgsl"),
            include_str!("../../shaders/conv1d.wgsl")
        ),
    ),
    (
        "groupnorm.wgsl",
        concat!(
            include_str!("../../shaders/groupnorm_common.wgsl"),
            include_str!("../../shaders/groupnorm.wgsl")
        ),
    ),
    (
        "temporal_embed.wgsl",
        include_str!("../../shaders/temporal_embed.wgsl"),
    ),
    ("ddpm.wgsl", include_str!("../../shaders/ddpm.wgsl")),
    // CleanDiffuser (DiffusionSDE sampler step).
    ("cd_sde.wgsl", include_str!("../../shaders/cd_sde.wgsl")),
    // CleanDiffuser DiT1d (adaLN modulation, gated residual, broadcast add).
    ("dit.wgsl", include_str!("../../shaders/dit.wgsl")),
    // Layout changes between a sampler's rows and a U-Net's channels.
    ("permute.wgsl", include_str!("../../shaders/permute.wgsl")),
    // CleanDiffuser PearceMlp (concatenations, GroupNorm + GELU).
    (
        "pearce.wgsl",
        concat!(
            include_str!("../../shaders/activations.wgsl"),
            include_str!("../../shaders/pearce.wgsl")
        ),
    ),
    // CleanDiffuser ChiTransformer (decoder queries on a time + obs memory).
    (
        "cross_attention.wgsl",
        include_str!("../../shaders/cross_attention.wgsl"),
    ),
    // The U-Nets' wide convolutions as im2col rows + a GEMM.
    ("im2col.wgsl", include_str!("../../shaders/im2col.wgsl")),
];

/// Faster kernels for some adapters, each a variant of a family above with
/// the same bindings and Params: (family, variant number, file, source).
/// `Gpu` builds the ones its adapter qualifies for ([`Variant::fits`]).
pub const VARIANTS: &[Variant] = &[
    Variant {
        kernel: Kernel::LayerNorm,
        variant: LAYERNORM_SUBGROUP,
        file: "layernorm_sg.wgsl",
        source: concat!(
            include_str!("../../shaders/layernorm_common.wgsl"),
            include_str!("../../shaders/layernorm_sg.wgsl")
        ),
    },
    Variant {
        kernel: Kernel::LayerNorm,
        variant: LAYERNORM_SUBGROUP_VEC4,
        file: "layernorm_sg4.wgsl",
        source: include_str!("../../shaders/layernorm_sg4.wgsl"),
    },
    Variant {
        kernel: Kernel::Attention,
        variant: ATTENTION_SG8,
        file: "attention_sg8.wgsl",
        source: concat!(
            include_str!("../../shaders/attention_common.wgsl"),
            include_str!("../../shaders/attention_sg8_common.wgsl"),
            include_str!("../../shaders/attention_sg8.wgsl")
        ),
    },
    Variant {
        kernel: Kernel::Attention,
        variant: ATTENTION_SG8_VEC4,
        file: "attention_sg8v4.wgsl",
        source: concat!(
            include_str!("../../shaders/attention_sg8_common.wgsl"),
            include_str!("../../shaders/attention_sg8v4.wgsl")
        ),
    },
    Variant {
        kernel: Kernel::Attention,
        variant: ATTENTION_SG8X32,
        file: "attention_sg8x32.wgsl",
        source: concat!(
            include_str!("../../shaders/attention_common.wgsl"),
            include_str!("../../shaders/attention_sg8_common.wgsl"),
            include_str!("../../shaders/attention_sg8x32.wgsl")
        ),
    },
    Variant {
        kernel: Kernel::Conv1d,
        variant: CONV1D_SG8,
        file: "conv1d_sg8.wgsl",
        source: concat!(
            include_str!("../../shaders/conv1d_common.wgsl"),
            include_str!("../../shaders/conv1d_sg8.wgsl")
        ),
    },
    Variant {
        kernel: Kernel::GroupNorm,
        variant: GROUPNORM_SUBGROUP,
        file: "groupnorm_sg.wgsl",
        source: concat!(
            include_str!("../../shaders/groupnorm_common.wgsl"),
            include_str!("../../shaders/groupnorm_sg.wgsl")
        ),
    },
];

/// LayerNorm with one subgroup per row (any subgroup size).
pub const LAYERNORM_SUBGROUP: u32 = 1;
/// The same with vec4 loads, for features and row stride multiples of 4.
pub const LAYERNORM_SUBGROUP_VEC4: u32 = 2;

/// Rows per 64-invocation workgroup of the subgroup LayerNorm kernels (at
/// least 64 / the largest subgroup size), or None where the adapter lacks
/// them: the argument [`layernorm`] takes.
pub fn layernorm_rows_per_wg(gpu: &super::Gpu) -> Option<u32> {
    gpu.subgroups
        .filter(|_| {
            gpu.has_variant(Kernel::LayerNorm, LAYERNORM_SUBGROUP)
                && gpu.has_variant(Kernel::LayerNorm, LAYERNORM_SUBGROUP_VEC4)
        })
        .map(|(_, max)| (64 / max.clamp(1, 64)).max(1))
}

/// The LayerNorm dispatch for `rows` rows of `d` features at a stride of `ld`
/// floats: the vec4 subgroup kernel where d and ld are multiples of 4, the
/// scalar subgroup one otherwise, and the portable one (a row per
/// invocation) where `rows_per_wg` is None.
pub fn layernorm(
    bind_group: usize,
    rows: usize,
    d: usize,
    ld: usize,
    eps: f32,
    rows_per_wg: Option<u32>,
) -> super::recorder::Dispatch {
    let words = [rows as u32, d as u32, ld as u32, eps.to_bits()];
    let mut dispatch =
        super::recorder::Dispatch::new(Kernel::LayerNorm, bind_group, &words, rows as u64);
    if let Some(per) = rows_per_wg {
        dispatch.variant = if d.is_multiple_of(4) && ld.is_multiple_of(4) {
            LAYERNORM_SUBGROUP_VEC4
        } else {
            LAYERNORM_SUBGROUP
        };
        dispatch.invocations = (rows as u64).div_ceil(per.max(1) as u64) * 64;
    }
    dispatch
}
/// Attention for at most [`ATTENTION_SG8_TOKENS`] tokens, subgroups of exactly 8.
pub const ATTENTION_SG8: u32 = 1;
pub const ATTENTION_SG8_TOKENS: usize = 16;
/// Attention for at most [`ATTENTION_SG8X32_TOKENS`] tokens, subgroups of exactly 8.
pub const ATTENTION_SG8X32: u32 = 2;
pub const ATTENTION_SG8X32_TOKENS: usize = 32;
/// [`ATTENTION_SG8`] with vec4 loads and stores (bitwise the same results),
/// for head sizes, d and row strides multiples of 4.
pub const ATTENTION_SG8_VEC4: u32 = 3;

/// [`ATTENTION_SG8`], or [`ATTENTION_SG8_VEC4`] where the adapter has it
/// (`vec4`) and the dispatch's record (attention_common.wgsl's Params:
/// head_size, ld_qkv, ld_y, d at words 3..=6) is 4-aligned.
pub fn attention_sg8(params: &[u32], vec4: bool) -> u32 {
    if vec4 && params[3..=6].iter().all(|w| w.is_multiple_of(4)) {
        ATTENTION_SG8_VEC4
    } else {
        ATTENTION_SG8
    }
}
/// Conv1d with stride 1 and at most [`CONV1D_SG8_TAPS`] taps, and the
/// k=4 stride-2 pad-1 ConvTranspose1d, subgroups of exactly 8.
pub const CONV1D_SG8: u32 = 1;
pub const CONV1D_SG8_TAPS: usize = 5;
/// GroupNorm with one subgroup per (row, group), subgroups of exactly 8.
pub const GROUPNORM_SUBGROUP: u32 = 1;

pub struct Variant {
    pub kernel: Kernel,
    pub variant: u32,
    pub file: &'static str,
    pub source: &'static str,
}

impl Variant {
    /// Whether an adapter with these subgroup sizes (min, max) can run it.
    pub fn fits(&self, subgroups: Option<(u32, u32)>) -> bool {
        match (self.kernel, subgroups) {
            // A 64-invocation workgroup fills whole subgroups only up to 64
            // lanes; wider ones (Adreno reports 128) would leave the kernel's
            // `i += subgroup_size` stride skipping features.
            (Kernel::LayerNorm, Some((_, max))) => max <= 64,
            (Kernel::Attention | Kernel::Conv1d | Kernel::GroupNorm, s) => s == Some((8, 8)),
            _ => false,
        }
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Kernel {
    Linear = 0,
    LayerNorm,
    Attention,
    BesoEmbed,
    Precond,
    Solver,
    Rng,
    Gmm,
    GatherRows,
    Conv1d,
    GroupNorm,
    TemporalEmbed,
    Ddpm,
    CdSde,
    Dit,
    Permute,
    Pearce,
    CrossAttention,
    Im2col,
}

impl Kernel {
    pub const ALL: [Kernel; 19] = [
        Kernel::Linear,
        Kernel::LayerNorm,
        Kernel::Attention,
        Kernel::BesoEmbed,
        Kernel::Precond,
        Kernel::Solver,
        Kernel::Rng,
        Kernel::Gmm,
        Kernel::GatherRows,
        Kernel::Conv1d,
        Kernel::GroupNorm,
        Kernel::TemporalEmbed,
        Kernel::Ddpm,
        Kernel::CdSde,
        Kernel::Dit,
        Kernel::Permute,
        Kernel::Pearce,
        Kernel::CrossAttention,
        Kernel::Im2col,
    ];

    pub fn name(self) -> &'static str {
        SHADERS[self as usize].0
    }

    fn source(self) -> &'static str {
        SHADERS[self as usize].1
    }

    /// Read-only flag of each storage binding, in binding order from 1.
    fn storage(self) -> &'static [bool] {
        match self {
            Kernel::Linear => &[true, true, true, false],
            Kernel::LayerNorm => &[true, true, false],
            Kernel::Attention => &[true, false],
            Kernel::BesoEmbed => &[true, true, true, true, false],
            Kernel::Precond => &[true, true, false],
            Kernel::Solver | Kernel::Rng => &[false],
            Kernel::Gmm => &[true, false],
            Kernel::GatherRows => &[true, true, false, false],
            Kernel::Conv1d => &[true, false],
            Kernel::GroupNorm => &[true, true, false],
            Kernel::TemporalEmbed => &[true, true, true, false],
            Kernel::Ddpm => &[false],
            Kernel::CdSde => &[true, true, false, false],
            Kernel::Dit => &[true, true, false],
            Kernel::Permute | Kernel::Im2col => &[true, false],
            Kernel::Pearce | Kernel::CrossAttention => &[true, true, true, false],
        }
    }

    /// The family's bind group layout (cheap: no shader is compiled).
    pub(super) fn layout(self, device: &wgpu::Device) -> wgpu::BindGroupLayout {
        let mut entries = vec![wgpu::BindGroupLayoutEntry {
            binding: 0,
            visibility: wgpu::ShaderStages::COMPUTE,
            ty: wgpu::BindingType::Buffer {
                ty: wgpu::BufferBindingType::Uniform,
                has_dynamic_offset: true,
                min_binding_size: None,
            },
            count: None,
        }];
        for (i, &read_only) in self.storage().iter().enumerate() {
            entries.push(wgpu::BindGroupLayoutEntry {
                binding: i as u32 + 1,
                visibility: wgpu::ShaderStages::COMPUTE,
                ty: wgpu::BindingType::Buffer {
                    ty: wgpu::BufferBindingType::Storage { read_only },
                    has_dynamic_offset: false,
                    min_binding_size: None,
                },
                count: None,
            });
        }
        device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
            label: Some(self.name()),
            entries: &entries,
        })
    }

    /// The family's own pipeline.
    pub(super) fn compile(
        self,
        device: &wgpu::Device,
        layout: &wgpu::BindGroupLayout,
    ) -> wgpu::ComputePipeline {
        let module = device.create_shader_module(wgpu::ShaderModuleDescriptor {
            label: Some(self.name()),
            source: wgpu::ShaderSource::Wgsl(self.source().into()),
        });
        let pipeline_layout = device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
            label: Some(self.name()),
            bind_group_layouts: &[Some(layout)],
            immediate_size: 0,
        });
        device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
            label: Some(self.name()),
            layout: Some(&pipeline_layout),
            module: &module,
            entry_point: Some("main"),
            compilation_options: Default::default(),
            cache: None,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn variants_fit_only_the_subgroup_sizes_they_assume() {
        let of = |kernel| VARIANTS.iter().find(|v| v.kernel == kernel).unwrap();
        let layernorm = of(Kernel::LayerNorm);
        for sizes in [(8, 8), (32, 32), (8, 32), (64, 64)] {
            assert!(layernorm.fits(Some(sizes)), "{sizes:?}");
        }
        // Subgroups wider than the 64-invocation workgroup, or none.
        assert!(!layernorm.fits(Some((4, 128))));
        assert!(!layernorm.fits(None));
        for kernel in [Kernel::Attention, Kernel::Conv1d, Kernel::GroupNorm] {
            assert!(of(kernel).fits(Some((8, 8))), "{kernel:?}");
            for sizes in [(8, 16), (16, 16), (32, 32), (4, 8)] {
                assert!(!of(kernel).fits(Some(sizes)), "{kernel:?} {sizes:?}");
            }
        }
    }
}
