//! The critics IDQL / DQL / EDP rank their candidate actions with (spec §2.8,
//! §4), and the selection: IDQL `TwinQ` + `V` (`cleandiffuser/utils/iql.py`;
//! `iql_q_target`, `iql_v`), DQL's `DQLCritic` (`critic_target`). Small
//! MLPs on [candidates, obs + act] rows after the sampler's readback, so
//! they run on the host (f64 accumulation, f32 between layers as torch).

use crate::error::{Error, Result};
use crate::model::cd_mlp::mish;
use crate::weights::{read_safetensors, Tensor};
use std::path::Path;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum CriticKind {
    /// `iql_q_target.Q{1,2}.{0,1,3,4,6}`, `iql_v.V.*`: (Linear, LN, Mish) x 2, Linear.
    Iql,
    /// `critic_target.q{1,2}_model.{0,1,3,4,6,7,9}`: Linear, LN, Tanh, then (Linear, LN, Mish) x 2, Linear.
    Dql,
}

#[derive(Clone, Copy)]
enum Act {
    Tanh,
    Mish,
}

/// LayerNorm (weight, bias) and the activation after it.
type Norm = Option<(Vec<f32>, Vec<f32>, Act)>;

/// Linear(+ LayerNorm + activation) layers; the last is a plain Linear.
struct Mlp {
    layers: Vec<Layer>,
}

/// Linear weight [n, k] and bias, then the optional norm.
struct Layer {
    w: Vec<f32>,
    b: Vec<f32>,
    n: usize,
    k: usize,
    norm: Norm,
}

impl Mlp {
    fn forward(&self, x: &[f32]) -> f32 {
        let mut h = x.to_vec();
        for Layer { w, b, n, k, norm } in &self.layers {
            let mut y: Vec<f32> = (0..*n)
                .map(|r| {
                    (b[r] as f64
                        + (0..*k)
                            .map(|c| w[r * k + c] as f64 * h[c] as f64)
                            .sum::<f64>()) as f32
                })
                .collect();
            if let Some((g, beta, act)) = norm {
                let mean = y.iter().map(|&v| v as f64).sum::<f64>() / *n as f64;
                let var = y.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>() / *n as f64;
                let rstd = 1.0 / (var + 1e-5).sqrt();
                y = y
                    .iter()
                    .zip(g.iter().zip(beta))
                    .map(|(&v, (&g, &bb))| {
                        let z = (v as f64 - mean) * rstd * g as f64 + bb as f64;
                        (match act {
                            Act::Tanh => z.tanh(),
                            Act::Mish => mish(z),
                        }) as f32
                    })
                    .collect();
            }
            h = y;
        }
        h[0]
    }
}

/// A loaded critic.
pub struct Critic {
    pub kind: CriticKind,
    pub obs_dim: usize,
    pub act_dim: usize,
    q1: Mlp,
    q2: Mlp,
    v: Option<Mlp>,
}

/// Scores and the selection of one state's candidates, all [B, N].
#[derive(Clone, Debug, Default)]
pub struct Selection {
    pub q1: Vec<f32>,
    pub q2: Vec<f32>,
    /// min(q1, q2).
    pub q: Vec<f32>,
    /// IDQL: V(obs) and adv = q - v (empty for DQL).
    pub v: Vec<f32>,
    pub adv: Vec<f32>,
    /// softmax(score * temperature) over candidates, divided by its sum.
    pub weights: Vec<f32>,
    /// [B]: the most probable candidate, and the inverse-CDF pick of `uniform`.
    pub argmax: Vec<usize>,
    pub selected: Vec<usize>,
    /// [B, act].
    pub action: Vec<f32>,
}

impl Critic {
    /// Reads `critic.safetensors` (entries flattened as `<entry>.<key>`).
    pub fn open(
        path: impl AsRef<Path>,
        kind: CriticKind,
        obs_dim: usize,
        act_dim: usize,
    ) -> Result<Self> {
        let path = path.as_ref();
        let bytes = crate::weights::read_file(path)?;
        let (t, _) = read_safetensors(path, &bytes)?;
        let mut problems = Vec::new();
        let mut mlp = |prefix: &str, input: usize| -> Mlp {
            let idx: &[(usize, Option<(usize, Act)>)] = match kind {
                CriticKind::Iql => &[
                    (0, Some((1, Act::Mish))),
                    (3, Some((4, Act::Mish))),
                    (6, None),
                ],
                CriticKind::Dql => &[
                    (0, Some((1, Act::Tanh))),
                    (3, Some((4, Act::Mish))),
                    (6, Some((7, Act::Mish))),
                    (9, None),
                ],
            };
            let mut get = |name: String, shape: &[usize]| -> Vec<f32> {
                match t.get(&name) {
                    Some(Tensor { shape: s, data }) if s == shape => data.clone(),
                    Some(Tensor { shape: s, .. }) => {
                        problems.push(format!(
                            "tensor `{name}` has shape {s:?}, expected {shape:?}"
                        ));
                        vec![0.0; shape.iter().product()]
                    }
                    None => {
                        problems.push(format!(
                            "missing tensor `{name}` (expected shape {shape:?})"
                        ));
                        vec![0.0; shape.iter().product()]
                    }
                }
            };
            // Hidden width from the first layer (the checkpoint's hidden_dim).
            let hidden = t
                .get(&format!("{prefix}.0.bias"))
                .map_or(1, |b| b.data.len().max(1));
            let mut layers = Vec::new();
            let mut k = input;
            for &(li, norm) in idx {
                let n = if norm.is_some() { hidden } else { 1 };
                let w = get(format!("{prefix}.{li}.weight"), &[n, k]);
                let b = get(format!("{prefix}.{li}.bias"), &[n]);
                let norm = norm.map(|(ni, act)| {
                    (
                        get(format!("{prefix}.{ni}.weight"), &[n]),
                        get(format!("{prefix}.{ni}.bias"), &[n]),
                        act,
                    )
                });
                layers.push(Layer { w, b, n, k, norm });
                k = n;
            }
            Mlp { layers }
        };
        let (q1, q2, v) = match kind {
            CriticKind::Iql => (
                mlp("iql_q_target.Q1", obs_dim + act_dim),
                mlp("iql_q_target.Q2", obs_dim + act_dim),
                Some(mlp("iql_v.V", obs_dim)),
            ),
            CriticKind::Dql => (
                mlp("critic_target.q1_model", obs_dim + act_dim),
                mlp("critic_target.q2_model", obs_dim + act_dim),
                None,
            ),
        };
        if !problems.is_empty() {
            problems.sort();
            return Err(Error::Tensors {
                path: path.to_path_buf(),
                problems,
            });
        }
        Ok(Critic {
            kind,
            obs_dim,
            act_dim,
            q1,
            q2,
            v,
        })
    }

    /// Scores the `n` candidates of each state of `obs` [B, obs] (rows
    /// `b n .. b n + n - 1` of `actions` [B n, act]) and picks one per state:
    /// the first k with `cumsum(weights)[k] > uniform[b]`.
    pub fn select(
        &self,
        obs: &[f32],
        actions: &[f32],
        n: usize,
        temperature: f32,
        uniform: &[f32],
    ) -> Result<Selection> {
        let (o, a) = (self.obs_dim, self.act_dim);
        let b = uniform.len();
        let shape = |name: &str, expected: String, got: usize| {
            Error::input(name, format!("expected {expected} values, got {got}"))
        };
        if b == 0 {
            return Err(Error::input(
                "uniform",
                "is empty: expected one draw per state (B >= 1)",
            ));
        }
        if n == 0 {
            return Err(Error::option(
                "n",
                "is 0: expected at least 1 candidate per state",
            ));
        }
        if obs.len() != b * o {
            return Err(shape(
                "obs",
                format!("[B = {b}, {o}] = {}", b * o),
                obs.len(),
            ));
        }
        if actions.len() != b * n * a {
            let want = format!("[B * n = {b} * {n}, {a}] = {}", b * n * a);
            return Err(shape("actions", want, actions.len()));
        }
        crate::error::finite("obs", obs)?;
        crate::error::finite("actions", actions)?;
        if !temperature.is_finite() {
            return Err(Error::option(
                "temperature",
                format!("is {temperature}: expected a finite number"),
            ));
        }
        // torch.rand's draws: a value outside [0, 1) would pick the last
        // candidate whatever the weights.
        if let Some(i) = uniform.iter().position(|u| !(0.0..1.0).contains(u)) {
            return Err(Error::input(
                "uniform",
                format!("value {i} is {}: expected a draw in [0, 1)", uniform[i]),
            ));
        }
        let mut s = Selection::default();
        for st in 0..b {
            let ob = &obs[st * o..(st + 1) * o];
            let v = self.v.as_ref().map(|v| v.forward(ob));
            let mut score = Vec::with_capacity(n);
            for c in 0..n {
                let row = st * n + c;
                let mut x = ob.to_vec();
                x.extend_from_slice(&actions[row * a..(row + 1) * a]);
                let (q1, q2) = (self.q1.forward(&x), self.q2.forward(&x));
                let q = q1.min(q2);
                s.q1.push(q1);
                s.q2.push(q2);
                s.q.push(q);
                score.push(match v {
                    Some(v) => {
                        s.v.push(v);
                        s.adv.push(q - v);
                        q - v
                    }
                    None => q,
                });
            }
            // softmax(score * temperature), stable, then / sum as upstream.
            let z: Vec<f64> = score.iter().map(|&x| (x * temperature) as f64).collect();
            let m = z.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
            let e: Vec<f64> = z.iter().map(|&x| (x - m).exp()).collect();
            let sum: f64 = e.iter().sum();
            let w: Vec<f32> = e.iter().map(|&x| (x / sum) as f32).collect();
            // Scores past float range (huge inputs, temperature) leave no weights.
            crate::error::finite_output("the critic's candidate weights", &w)?;
            let (mut best, mut cdf, mut pick) = (0, 0.0f64, n - 1);
            let mut picked = false;
            for (k, &wk) in w.iter().enumerate() {
                if wk > w[best] {
                    best = k;
                }
                cdf += wk as f64;
                if !picked && cdf > uniform[st] as f64 {
                    pick = k;
                    picked = true;
                }
            }
            s.weights.extend_from_slice(&w);
            s.argmax.push(best);
            s.selected.push(pick);
            let row = st * n + pick;
            s.action.extend_from_slice(&actions[row * a..(row + 1) * a]);
        }
        Ok(s)
    }
}
