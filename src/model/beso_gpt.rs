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
    /// Upstream `block_size` = G + 2T + 1, the size of the causal mask buffer.
    pub fn block_size(&self) -> usize {
        self.goal_seq_len + 2 * self.obs_seq_len + 1
    }

    /// Every tensor of the upstream state_dict, with its shape.
    pub fn expected_tensors(&self) -> Vec<Expected> {
        let (s, a, d) = (self.obs_dim, self.action_dim, self.embed_dim);
        let p = "inner_model.";
        let mut e = vec![
            Expected::required(format!("{p}pos_emb"), &[1, self.goal_seq_len + self.obs_seq_len + 1, d]),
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
            e.push(Expected::required(format!("{p}action_pred.weight"), &[a, d]));
            e.push(Expected::required(format!("{p}action_pred.bias"), &[a]));
        } else {
            e.push(Expected::required(format!("{p}action_pred.0.weight"), &[100, d]));
            e.push(Expected::required(format!("{p}action_pred.0.bias"), &[100]));
            e.push(Expected::required(format!("{p}action_pred.2.weight"), &[a, 100]));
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
