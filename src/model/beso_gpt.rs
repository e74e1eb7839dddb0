//! BESO's `DiffusionGPT` score transformer (upstream `score_gpts.py`).

use crate::weights::Expected;
use serde::{Deserialize, Serialize};

/// `__metadata__.config` of a `beso_gpt` model file (upstream names in comments).
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct BesoGptConfig {
    /// `state_dim` (S); goals share `tok_emb`, so they have this size too.
    pub obs_dim: usize,
    /// `action_dim` (A).
    pub action_dim: usize,
    /// `embed_dim` (D).
    pub embed_dim: usize,
    pub n_layers: usize,
    pub n_heads: usize,
    /// `obs_seq_len` = `window_size` (T).
    pub obs_seq_len: usize,
    /// `goal_seq_len` = `future_seq_length` (G).
    pub goal_seq_len: usize,
    /// `linear_output`: action head is one Linear (true) or Linear-SiLU-Linear(100).
    #[serde(default = "yes")]
    pub linear_output: bool,
}

fn yes() -> bool {
    true
}

impl BesoGptConfig {
    /// `file`'s config, with every check loading makes before the device:
    /// sizes, heads, tokens and the tensors.
    pub fn checked(file: &ModelFile) -> Result<BesoGptConfig> {
        let cfg: BesoGptConfig =
            serde_json::from_value(file.meta.config.clone()).map_err(|e| Error::BadMetadata {
                path: file.path.clone(),
                reason: format!("config of a beso_gpt model: {e}"),
            })?;
        let bad = |reason: String| Error::BadMetadata {
            path: file.path.clone(),
            reason,
        };
        if cfg.embed_dim == 0 || cfg.n_heads == 0 || !cfg.embed_dim.is_multiple_of(cfg.n_heads) {
            return Err(bad(format!(
                "embed_dim {} must be a positive multiple of n_heads {}",
                cfg.embed_dim, cfg.n_heads
            )));
        }
        if cfg.obs_dim == 0 || cfg.action_dim == 0 || cfg.obs_seq_len == 0 || cfg.n_layers == 0 {
            return Err(bad(
                "obs_dim, action_dim, obs_seq_len and n_layers must be positive".into(),
            ));
        }
        // Before anything is sized from them (a crafted file's 2^40 layers
        // would list tensors until memory runs out; 1 + G + 2T could wrap).
        for (name, v) in [
            ("obs_dim", cfg.obs_dim),
            ("action_dim", cfg.action_dim),
            ("embed_dim", cfg.embed_dim),
            ("n_layers", cfg.n_layers),
            ("obs_seq_len", cfg.obs_seq_len),
            ("goal_seq_len", cfg.goal_seq_len),
        ] {
            if v > MAX_DIM {
                return Err(bad(format!("{name} {v}: expected at most {MAX_DIM}")));
            }
        }
        if cfg.block_size() > MAX_TOKENS {
            return Err(bad(format!(
                "sequences of {} tokens (1 + G + 2T) exceed the attention kernel's {MAX_TOKENS}",
                cfg.block_size()
            )));
        }
        let mut expected = cfg.expected_tensors();
        expected.extend(crate::convert::beso::normalizer_expected(
            cfg.obs_dim,
            cfg.action_dim,
        ));
        file.check(&expected)?;
        Ok(cfg)
    }

    /// Upstream `block_size` = G + 2T + 1, the size of the causal mask buffer.
    pub fn block_size(&self) -> usize {
        self.goal_seq_len + 2 * self.obs_seq_len + 1
    }

    /// Every tensor of the upstream state_dict, with its shape.
    pub fn expected_tensors(&self) -> Vec<Expected> {
        let (s, a, d) = (self.obs_dim, self.action_dim, self.embed_dim);
        let p = "inner_model.";
        let mut e = vec![
            Expected::required(
                format!("{p}pos_emb"),
                &[1, self.goal_seq_len + self.obs_seq_len + 1, d],
            ),
            Expected::required(format!("{p}tok_emb.weight"), &[d, s]),
            Expected::required(format!("{p}tok_emb.bias"), &[d]),
            Expected::required(format!("{p}ln_f.weight"), &[d]),
            Expected::required(format!("{p}ln_f.bias"), &[d]),
            Expected::required(format!("{p}sigma_emb.weight"), &[d, 1]),
            Expected::required(format!("{p}sigma_emb.bias"), &[d]),
            Expected::required(format!("{p}action_emb.weight"), &[d, a]),
            Expected::required(format!("{p}action_emb.bias"), &[d]),
        ];
        if self.linear_output {
            e.push(Expected::required(
                format!("{p}action_pred.weight"),
                &[a, d],
            ));
            e.push(Expected::required(format!("{p}action_pred.bias"), &[a]));
        } else {
            e.push(Expected::required(
                format!("{p}action_pred.0.weight"),
                &[HEAD_HIDDEN, d],
            ));
            e.push(Expected::required(
                format!("{p}action_pred.0.bias"),
                &[HEAD_HIDDEN],
            ));
            e.push(Expected::required(
                format!("{p}action_pred.2.weight"),
                &[a, HEAD_HIDDEN],
            ));
            e.push(Expected::required(format!("{p}action_pred.2.bias"), &[a]));
        }
        for n in 0..self.n_layers {
            let b = format!("{p}blocks.{n}.");
            for ln in ["ln1", "ln2"] {
                e.push(Expected::required(format!("{b}{ln}.weight"), &[d]));
                e.push(Expected::required(format!("{b}{ln}.bias"), &[d]));
            }
            for lin in ["key", "query", "value", "proj"] {
                e.push(Expected::required(format!("{b}attn.{lin}.weight"), &[d, d]));
                e.push(Expected::required(format!("{b}attn.{lin}.bias"), &[d]));
            }
            e.push(Expected::required(format!("{b}mlp.0.weight"), &[4 * d, d]));
            e.push(Expected::required(format!("{b}mlp.0.bias"), &[4 * d]));
            e.push(Expected::required(format!("{b}mlp.2.weight"), &[d, 4 * d]));
            e.push(Expected::required(format!("{b}mlp.2.bias"), &[d]));
            // The causal mask buffer is a constant; converters may drop it.
            let bs = self.block_size();
            e.push(Expected::optional(format!("{b}attn.mask"), &[1, 1, bs, bs]));
        }
        e
    }
}

/// Rows of f32 padded to a multiple of 4 (vec4 loads along K).
fn pad4(n: usize) -> usize {
    n.next_multiple_of(4)
}

/// A linear layer's weight [N, K] copied into [N, pad4(K)] with zero padding.
use crate::gpu::gemm::{padded_rows, Linear};

struct Block {
    ln1: wgpu::Buffer,
    qkv: Linear,
    proj: Linear,
    ln2: wgpu::Buffer,
    fc1: Linear,
    fc2: Linear,
}

/// DiffusionGPT weights resident on the GPU.
pub struct BesoGpt {
    pub cfg: BesoGptConfig,
    embed: wgpu::Buffer,
    embed_off: [u32; 6], // tok_b, act_w, act_b, sig_w, sig_b, pos
    blocks: Vec<Block>,
    ln_f: wgpu::Buffer,
    /// The output layer [A, pad4(width)] then its bias, read by precond.wgsl.
    head: wgpu::Buffer,
    head_off_b: u32,
    /// `linear_output = false`: Linear(D, 100) + SiLU before the output layer.
    head_hidden: Option<Linear>,
    /// Bytes of weights resident on the device.
    pub weight_bytes: u64,
    gemm: crate::gpu::gemm::GemmCaps,
    /// Rows per workgroup of the subgroup LayerNorm (None: portable kernel).
    ln_rows_per_wg: Option<u32>,
    /// The 8-lane subgroup attention kernels run here (up to 16 / 32 tokens).
    attention_sg8: bool,
    attention_sg8_vec4: bool,
    attention_sg8x32: bool,
}

use super::{Activations, ChunkInputs, Dims, EvalArgs, Network};
use crate::diffusion::coeffs::{karras_precond, ln_cr};
use crate::gpu::kernels::{
    attention_sg8, layernorm, layernorm_rows_per_wg, ATTENTION_SG8, ATTENTION_SG8X32,
    ATTENTION_SG8X32_TOKENS, ATTENTION_SG8_TOKENS, ATTENTION_SG8_VEC4,
};
use crate::gpu::{Dispatch, Gpu, Kernel};
use crate::weights::ModelFile;
use crate::{Error, Result};

fn f(v: f32) -> u32 {
    v.to_bits()
}

impl BesoGpt {
    pub fn load(gpu: &Gpu, file: &ModelFile) -> Result<Self> {
        let cfg = BesoGptConfig::checked(file)?;
        let t =
            |name: &str| -> Result<&[f32]> { Ok(&file.get(&format!("inner_model.{name}"))?.data) };
        let (a, d) = (cfg.action_dim, cfg.embed_dim);

        // Packed embedding weights: tok_emb W [D,S] at 0, then the rest.
        let mut emb: Vec<f32> = t("tok_emb.weight")?.to_vec();
        let mut off = [0u32; 6];
        for (i, name) in [
            "tok_emb.bias",
            "action_emb.weight",
            "action_emb.bias",
            "sigma_emb.weight",
            "sigma_emb.bias",
            "pos_emb",
        ]
        .iter()
        .enumerate()
        {
            off[i] = emb.len() as u32;
            emb.extend_from_slice(t(name)?);
        }
        let embed = gpu.upload_weights("embedding tensors", &emb)?;

        let linear = |w: &[f32], b: &[f32], n: usize, k: usize, label: &str| {
            Linear::upload(gpu, label, w, b, n, k)
        };
        let affine = |w: &[f32], b: &[f32], label: &str| gpu.upload(label, &[w, b].concat());
        let mut blocks = Vec::new();
        for n in 0..cfg.n_layers {
            let p = |x: &str| format!("blocks.{n}.{x}");
            // One GEMM for Q, K and V: rows [query; key; value].
            let qkv_w = [
                t(&p("attn.query.weight"))?,
                t(&p("attn.key.weight"))?,
                t(&p("attn.value.weight"))?,
            ]
            .concat();
            let qkv_b = [
                t(&p("attn.query.bias"))?,
                t(&p("attn.key.bias"))?,
                t(&p("attn.value.bias"))?,
            ]
            .concat();
            blocks.push(Block {
                ln1: affine(t(&p("ln1.weight"))?, t(&p("ln1.bias"))?, "ln1"),
                qkv: linear(&qkv_w, &qkv_b, 3 * d, d, &p("attn.{query,key,value}"))?,
                proj: linear(
                    t(&p("attn.proj.weight"))?,
                    t(&p("attn.proj.bias"))?,
                    d,
                    d,
                    &p("attn.proj.weight"),
                )?,
                ln2: affine(t(&p("ln2.weight"))?, t(&p("ln2.bias"))?, "ln2"),
                fc1: linear(
                    t(&p("mlp.0.weight"))?,
                    t(&p("mlp.0.bias"))?,
                    4 * d,
                    d,
                    &p("mlp.0.weight"),
                )?,
                fc2: linear(
                    t(&p("mlp.2.weight"))?,
                    t(&p("mlp.2.bias"))?,
                    d,
                    4 * d,
                    &p("mlp.2.weight"),
                )?,
            });
        }
        let ln_f = affine(t("ln_f.weight")?, t("ln_f.bias")?, "ln_f");
        // The output layer reads D features, or HEAD_HIDDEN after the
        // two-layer head's Linear + SiLU (upstream `action_pred.0`, `.2`).
        let (head_hidden, out_w, out_b, width) = if cfg.linear_output {
            (None, t("action_pred.weight")?, t("action_pred.bias")?, d)
        } else {
            let hidden = linear(
                t("action_pred.0.weight")?,
                t("action_pred.0.bias")?,
                HEAD_HIDDEN,
                d,
                "action_pred.0",
            )?;
            let (w, b) = (t("action_pred.2.weight")?, t("action_pred.2.bias")?);
            (Some(hidden), w, b, HEAD_HIDDEN)
        };
        let mut head = padded_rows(out_w, a, width);
        let head_off_b = head.len() as u32;
        head.extend_from_slice(out_b);
        let head = gpu.upload_weights("action_pred", &head)?;
        // What is resident is what was allocated.
        let weight_bytes = [&embed, &head, &ln_f].iter().map(|b| b.size()).sum::<u64>()
            + (head_hidden.iter())
                .map(|l| l.weight.size() + l.bias.size())
                .sum::<u64>()
            + blocks
                .iter()
                .flat_map(|b| {
                    [&b.ln1, &b.ln2].into_iter().chain(
                        [&b.qkv, &b.proj, &b.fc1, &b.fc2]
                            .into_iter()
                            .flat_map(|l| [&l.weight, &l.bias]),
                    )
                })
                .map(|b| b.size())
                .sum::<u64>();
        Ok(BesoGpt {
            cfg,
            embed,
            embed_off: off,
            blocks,
            ln_f,
            head,
            head_off_b,
            head_hidden,
            weight_bytes,
            gemm: gpu.gemm.clone(),
            // At least 64 / (largest subgroup) subgroups share a workgroup.
            ln_rows_per_wg: layernorm_rows_per_wg(gpu),
            attention_sg8: gpu.has_variant(Kernel::Attention, ATTENTION_SG8),
            attention_sg8_vec4: gpu.has_variant(Kernel::Attention, ATTENTION_SG8_VEC4),
            attention_sg8x32: gpu.has_variant(Kernel::Attention, ATTENTION_SG8X32),
        })
    }

    /// Tokens for a history of length t: sigma, G goals, t (state, action) pairs.
    pub fn tokens(&self, t: usize) -> usize {
        1 + self.cfg.goal_seq_len + 2 * t
    }
}

impl Network for BesoGpt {
    /// Upstream's attention mask is tril(ones): token i sees j <= i only.
    fn causal(&self) -> bool {
        true
    }
    fn dims(&self) -> Dims {
        Dims {
            obs_dim: self.cfg.obs_dim,
            action_dim: self.cfg.action_dim,
            obs_seq_len: self.cfg.obs_seq_len,
            goal_seq_len: self.cfg.goal_seq_len,
        }
    }

    fn weight_bytes(&self) -> u64 {
        self.weight_bytes
    }

    fn bytes_per_row(&self, t: usize) -> u64 {
        let d = self.cfg.embed_dim;
        (self.tokens(t) * pad4(4 * d).max(pad4(3 * d)).max(pad4(HEAD_HIDDEN)) * 4) as u64
    }

    fn activation_bytes(&self, rows: usize, t: usize) -> u64 {
        let d = self.cfg.embed_dim;
        let m = (rows * self.tokens(t)) as u64;
        m * 4 * (3 * pad4(d) + pad4(3 * d) + pad4((4 * d).max(HEAD_HIDDEN))) as u64
            + (rows * t * pad4(d) * 4) as u64
    }

    /// resid, h (LayerNorm output), qkv, att (attention output), mlp, and
    /// the last block's compact residual (action tokens only).
    fn activations(&self, gpu: &Gpu, rows: usize, t: usize) -> Activations {
        let d = self.cfg.embed_dim;
        let m = (rows * self.tokens(t)) as u64;
        let buf = |label: &str, width: usize| gpu.storage(label, m * pad4(width) as u64 * 4);
        Activations {
            rows,
            buffers: vec![
                buf("resid", d),
                buf("h", d),
                buf("qkv", 3 * d),
                buf("att", d),
                buf("mlp", (4 * d).max(HEAD_HIDDEN)),
                gpu.storage("resid (action tokens)", (rows * t * pad4(d) * 4) as u64),
            ],
        }
    }

    fn bind_layers(
        &self,
        gpu: &Gpu,
        params: &wgpu::Buffer,
        act: &Activations,
        out: &mut Vec<wgpu::BindGroup>,
    ) -> usize {
        let first = out.len();
        let [resid, h, qkv, att, mlp, resid_c] = [0, 1, 2, 3, 4, 5].map(|i| &act.buffers[i]);
        let last = self.blocks.len() - 1;
        for (i, b) in self.blocks.iter().enumerate() {
            out.push(gpu.bind(Kernel::LayerNorm, params, &[resid, &b.ln1, h]));
            out.push(gpu.bind(
                Kernel::Linear,
                params,
                &[h, &b.qkv.weight, &b.qkv.bias, qkv],
            ));
            out.push(gpu.bind(Kernel::Attention, params, &[qkv, att]));
            // The last block goes on with the action tokens only: its
            // attention output and residual are gathered, the attention
            // output into qkv (no longer needed), the residual into resid_c.
            let (att, resid) = if i == last {
                out.push(gpu.bind(Kernel::GatherRows, params, &[att, resid, qkv, resid_c]));
                (qkv, resid_c)
            } else {
                (att, resid)
            };
            out.push(gpu.bind(
                Kernel::Linear,
                params,
                &[att, &b.proj.weight, &b.proj.bias, resid],
            ));
            out.push(gpu.bind(Kernel::LayerNorm, params, &[resid, &b.ln2, h]));
            out.push(gpu.bind(
                Kernel::Linear,
                params,
                &[h, &b.fc1.weight, &b.fc1.bias, mlp],
            ));
            out.push(gpu.bind(
                Kernel::Linear,
                params,
                &[mlp, &b.fc2.weight, &b.fc2.bias, resid],
            ));
        }
        out.push(gpu.bind(Kernel::LayerNorm, params, &[resid_c, &self.ln_f, h]));
        if let Some(l) = &self.head_hidden {
            out.push(gpu.bind(Kernel::Linear, params, &[h, &l.weight, &l.bias, mlp]));
        }
        first
    }

    /// The embedding (obs, goal, x) and the head (final LayerNorm output, x slot).
    fn bind_chunk(
        &self,
        gpu: &Gpu,
        params: &wgpu::Buffer,
        inputs: &ChunkInputs,
        act: &Activations,
        out: &mut Vec<wgpu::BindGroup>,
    ) -> usize {
        let first = out.len();
        out.push(gpu.bind(
            Kernel::BesoEmbed,
            params,
            &[
                inputs.obs,
                inputs.goal,
                inputs.state,
                &self.embed,
                &act.buffers[0],
            ],
        ));
        out.push(gpu.bind(
            Kernel::Precond,
            params,
            // The head's input: ln_f's output, or the hidden layer's in mlp.
            &[
                &act.buffers[if self.head_hidden.is_some() { 4 } else { 1 }],
                &self.head,
                inputs.state,
            ],
        ));
        first
    }

    fn layers(&self) -> usize {
        self.cfg.n_layers
    }

    /// Embedding, the blocks (the last one narrowed to the action tokens
    /// after its attention), the final LayerNorm, the hidden layer of a
    /// two-layer head, then head + preconditioning + guidance: 4 + 7 per
    /// layer dispatches (5 + 7 per layer with `linear_output = false`).
    fn encode(&self, e: &EvalArgs, out: &mut Vec<Dispatch>) {
        let c = &self.cfg;
        let d = c.embed_dim;
        let tokens = self.tokens(e.t);
        let m = (e.rows * tokens) as u32;
        let pre = karras_precond(e.sigma, e.sigma_data);
        let c_noise = ln_cr(e.sigma) / 4.0;
        let o = &self.embed_off;
        out.push(Dispatch::new(
            Kernel::BesoEmbed,
            e.chunk_bg,
            &[
                e.rows as u32,
                e.batch as u32,
                e.cond_rows as u32,
                tokens as u32,
                e.t as u32,
                c.goal_seq_len as u32,
                c.obs_dim as u32,
                c.action_dim as u32,
                d as u32,
                pad4(d) as u32,
                e.x_off,
                o[0],
                o[1],
                o[2],
                o[3],
                o[4],
                o[5],
                f(pre.c_in),
                f(c_noise),
                0,
            ],
            (m as u64) * d as u64,
        ));
        let ln = |bg: usize, m: u32, out: &mut Vec<Dispatch>| {
            out.push(layernorm(
                bg,
                m as usize,
                d,
                pad4(d),
                1e-5,
                self.ln_rows_per_wg,
            ));
        };
        // The adapter's GEMM family; only the tile shape follows the sizes.
        let lin = |bg: usize, m: u32, l: &Linear, epilogue: u32, out: &mut Vec<Dispatch>| {
            out.push(l.dispatch(&self.gemm, bg, m as usize, epilogue));
        };
        let hs = d / c.n_heads;
        let scale = (1.0f64 / (hs as f64).sqrt()) as f32;
        // Rows of the last block after its attention: the action tokens.
        let m_actions = (e.rows * e.t) as u32;
        let last = self.blocks.len() - 1;
        for (i, b) in self.blocks.iter().enumerate() {
            let bg = e.layers_bg + 7 * i;
            ln(bg, m, out);
            lin(bg + 1, m, &b.qkv, 0, out);
            let mut attention = Dispatch::new(
                Kernel::Attention,
                bg + 2,
                &[
                    e.rows as u32,
                    tokens as u32,
                    c.n_heads as u32,
                    hs as u32,
                    pad4(3 * d) as u32,
                    pad4(d) as u32,
                    d as u32,
                    f(scale),
                ],
                (e.rows * c.n_heads * tokens) as u64,
            );
            // One (row, head) per 8-lane subgroup, up to 16 or 32 tokens.
            let variant = if self.attention_sg8 && tokens <= ATTENTION_SG8_TOKENS {
                Some(attention_sg8(&attention.params, self.attention_sg8_vec4))
            } else if self.attention_sg8x32 && tokens <= ATTENTION_SG8X32_TOKENS {
                Some(ATTENTION_SG8X32)
            } else {
                None
            };
            if let Some(v) = variant {
                attention.variant = v;
                attention.invocations = (e.rows * c.n_heads * 8) as u64;
            }
            out.push(attention);
            let (bg, m) = if i == last {
                // Action token j of row r sits at r * tokens + G + 2 + 2j.
                out.push(Dispatch::new(
                    Kernel::GatherRows,
                    bg + 3,
                    &[
                        m_actions,
                        d as u32,
                        pad4(d) as u32,
                        e.t as u32,
                        tokens as u32,
                        c.goal_seq_len as u32 + 2,
                        2,
                    ],
                    m_actions as u64 * d as u64,
                ));
                (bg + 1, m_actions)
            } else {
                (bg, m)
            };
            lin(bg + 3, m, &b.proj, 2, out);
            ln(bg + 4, m, out);
            lin(bg + 5, m, &b.fc1, 1, out);
            lin(bg + 6, m, &b.fc2, 2, out);
        }
        // h now holds the action tokens only, t per row, in order.
        ln(e.layers_bg + 7 * self.blocks.len() + 1, m_actions, out);
        let head_in = match &self.head_hidden {
            Some(l) => {
                lin(
                    e.layers_bg + 7 * self.blocks.len() + 2,
                    m_actions,
                    l,
                    4,
                    out,
                );
                HEAD_HIDDEN
            }
            None => d,
        };
        out.push(Dispatch::new(
            Kernel::Precond,
            e.chunk_bg + 1,
            &[
                e.batch as u32,
                e.t as u32,
                c.action_dim as u32,
                0,
                e.t as u32,
                head_in as u32,
                pad4(head_in) as u32,
                e.passes as u32,
                e.x_off,
                e.out_off,
                self.head_off_b,
                1,
                f(pre.c_skip),
                f(pre.c_out),
                f(e.guidance),
                f(e.update.0),
                f(e.update.1),
            ],
            (e.batch * e.t * c.action_dim) as u64,
        ));
    }
}

/// Width of the hidden layer of the `linear_output = false` action head.
pub const HEAD_HIDDEN: usize = 100;

/// Largest size of one config field: far past any policy, small enough
/// that no size computed from them overflows.
const MAX_DIM: usize = 1 << 16;

/// Longest token sequence the attention kernel holds (its MAX_TOKENS).
pub const MAX_TOKENS: usize = 128;

/// Published BESO sizes (beso.md §0), for benchmarks and synthetic models.
pub fn preset(name: &str) -> Option<BesoGptConfig> {
    let (obs_dim, action_dim, embed_dim, n_layers, n_heads, obs_seq_len, goal_seq_len) = match name
    {
        "kitchen" => (30, 9, 360, 6, 6, 4, 2),
        "block_push" => (10, 2, 240, 4, 12, 5, 1),
        _ => return None,
    };
    Some(BesoGptConfig {
        obs_dim,
        action_dim,
        embed_dim,
        n_layers,
        n_heads,
        obs_seq_len,
        goal_seq_len,
        linear_output: true,
    })
}

/// A model file with random weights of the given shape (deterministic in
/// `seed`): benchmarks and tests of sizes no checkpoint ships.
pub fn random_model(
    cfg: &BesoGptConfig,
    seed: u64,
) -> (
    crate::weights::ModelMeta,
    std::collections::BTreeMap<String, crate::weights::Tensor>,
) {
    let mut state = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    let mut uniform = move || {
        // xorshift64*: fast, reproducible, good enough for weights.
        state ^= state >> 12;
        state ^= state << 25;
        state ^= state >> 27;
        ((state.wrapping_mul(0x2545_F491_4F6C_DD1D) >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
    };
    let mut tensors = std::collections::BTreeMap::new();
    for e in cfg.expected_tensors().into_iter().filter(|e| e.required) {
        let n: usize = e.shape.iter().product();
        let fan_in = *e.shape.last().unwrap() as f32;
        let data: Vec<f32> = if e.name.contains(".ln") && e.name.ends_with(".weight") {
            (0..n).map(|_| 1.0 + 0.1 * uniform()).collect()
        } else {
            let scale = if e.name.ends_with("pos_emb") {
                0.1
            } else {
                1.0 / fan_in.sqrt()
            };
            (0..n).map(|_| scale * uniform()).collect()
        };
        tensors.insert(
            e.name,
            crate::weights::Tensor {
                shape: e.shape,
                data,
            },
        );
    }
    let meta = crate::weights::ModelMeta {
        format_version: crate::weights::FORMAT_VERSION,
        architecture: "beso_gpt".into(),
        config: serde_json::to_value(cfg).unwrap(),
        diffusion: crate::weights::DiffusionDefaults {
            sigma_data: 0.5,
            sigma_min: 0.005,
            sigma_max: 1.0,
            rho: 5.0,
            sampler: "ddim".into(),
            schedule: "exponential".into(),
            steps: 3,
            guidance: 1.0,
        },
        normalizer: Default::default(),
        source: Some(format!("random weights, seed {seed}")),
    };
    (meta, tensors)
}
