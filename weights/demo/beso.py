"""A from-scratch PyTorch BESO: DiffusionGPT, GCDenoiser, DDIM, the scalers and
the `predict` driver, written from /work/shared/docs/beso.md (sections 1-5).

The module tree reproduces upstream's state_dict layout exactly:

    inner_model.pos_emb                     (1, G+T+1, D)
    inner_model.tok_emb.{weight,bias}       shared by states and goals
    inner_model.blocks.N.{ln1,ln2}.*
    inner_model.blocks.N.attn.mask          buffer tril(block_size), (1,1,bs,bs)
    inner_model.blocks.N.attn.{key,query,value,proj}.*
    inner_model.blocks.N.mlp.{0,2}.*        Linear(D,4D), GELU (exact), Linear(4D,D)
    inner_model.ln_f.*, sigma_emb.*, action_emb.*, action_pred.*
"""

import math
from collections import deque

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F


class CausalSelfAttention(nn.Module):
    def __init__(self, embed_dim, n_heads, block_size, attn_pdrop=0.0, resid_pdrop=0.0):
        super().__init__()
        assert embed_dim % n_heads == 0
        self.n_heads = n_heads
        self.register_buffer("mask", torch.tril(torch.ones(block_size, block_size)).view(1, 1, block_size, block_size))
        self.key = nn.Linear(embed_dim, embed_dim)
        self.query = nn.Linear(embed_dim, embed_dim)
        self.value = nn.Linear(embed_dim, embed_dim)
        self.attn_drop = nn.Dropout(attn_pdrop)
        self.resid_drop = nn.Dropout(resid_pdrop)
        self.proj = nn.Linear(embed_dim, embed_dim)

    def forward(self, x):
        b, l, d = x.shape
        hs = d // self.n_heads
        k = self.key(x).view(b, l, self.n_heads, hs).transpose(1, 2)
        q = self.query(x).view(b, l, self.n_heads, hs).transpose(1, 2)
        v = self.value(x).view(b, l, self.n_heads, hs).transpose(1, 2)
        att = (q @ k.transpose(-2, -1)) * (1.0 / math.sqrt(hs))
        att = att.masked_fill(self.mask[:, :, :l, :l] == 0, float("-inf"))
        att = self.attn_drop(F.softmax(att, dim=-1))
        y = (att @ v).transpose(1, 2).contiguous().view(b, l, d)
        return self.resid_drop(self.proj(y))


class Block(nn.Module):
    def __init__(self, embed_dim, n_heads, block_size, attn_pdrop=0.0, resid_pdrop=0.0):
        super().__init__()
        self.ln1 = nn.LayerNorm(embed_dim)
        self.ln2 = nn.LayerNorm(embed_dim)
        self.attn = CausalSelfAttention(embed_dim, n_heads, block_size, attn_pdrop, resid_pdrop)
        self.mlp = nn.Sequential(
            nn.Linear(embed_dim, 4 * embed_dim),
            nn.GELU(),
            nn.Linear(4 * embed_dim, embed_dim),
            nn.Dropout(resid_pdrop),
        )

    def forward(self, x):
        x = x + self.attn(self.ln1(x))
        return x + self.mlp(self.ln2(x))


class DiffusionGPT(nn.Module):
    """BESO's score transformer. Tokens: [sigma, goals(G), s1, a1, ..., st, at]."""

    def __init__(self, state_dim, action_dim, embed_dim, n_layers, n_heads, goal_seq_len, obs_seq_len,
                 goal_drop=0.0, attn_pdrop=0.0, resid_pdrop=0.0, embed_pdrop=0.0):
        super().__init__()
        self.state_dim, self.action_dim = state_dim, action_dim
        self.goal_seq_len, self.obs_seq_len = goal_seq_len, obs_seq_len
        self.goal_drop = goal_drop
        block_size = goal_seq_len + 2 * obs_seq_len + 1
        self.pos_emb = nn.Parameter(torch.zeros(1, goal_seq_len + obs_seq_len + 1, embed_dim))
        self.tok_emb = nn.Linear(state_dim, embed_dim)
        self.drop = nn.Dropout(embed_pdrop)
        self.blocks = nn.Sequential(*[Block(embed_dim, n_heads, block_size, attn_pdrop, resid_pdrop)
                                      for _ in range(n_layers)])
        self.ln_f = nn.LayerNorm(embed_dim)
        self.sigma_emb = nn.Linear(1, embed_dim)
        self.action_emb = nn.Linear(action_dim, embed_dim)
        self.action_pred = nn.Linear(embed_dim, action_dim)
        self.apply(self._init_weights)
        nn.init.normal_(self.pos_emb, std=0.02)

    @staticmethod
    def _init_weights(m):
        if isinstance(m, nn.Linear):
            nn.init.normal_(m.weight, std=0.02)
            nn.init.zeros_(m.bias)
        elif isinstance(m, nn.LayerNorm):
            nn.init.ones_(m.weight)
            nn.init.zeros_(m.bias)

    def forward(self, states, actions, goals, sigma, uncond=False):
        b, t, _ = states.shape
        g = self.goal_seq_len
        emb_t = self.sigma_emb((torch.log(sigma) / 4).view(b, 1)).unsqueeze(1)
        if uncond:
            goals = torch.zeros_like(goals)
        elif self.training and self.goal_drop > 0:
            # elementwise Bernoulli over (B, G, S), as upstream's mask_cond
            keep = 1.0 - torch.bernoulli(torch.full_like(goals, self.goal_drop))
            goals = goals * keep
        pos = self.pos_emb
        state_x = self.drop(self.tok_emb(states) + pos[:, g:g + t])
        action_x = self.drop(self.action_emb(actions) + pos[:, g:g + t])
        goal_x = self.drop(self.tok_emb(goals) + pos[:, 0:g])
        sa = torch.stack([state_x, action_x], dim=1).permute(0, 2, 1, 3).reshape(b, 2 * t, -1)
        x = torch.cat([emb_t, goal_x, sa], dim=1)
        x = self.ln_f(self.blocks(x))
        x = x[:, g + 1:].reshape(b, t, 2, -1)[:, :, 1]
        return self.action_pred(x)


class GCDenoiser(nn.Module):
    """Karras preconditioning around the inner model (no parameters of its own)."""

    def __init__(self, inner_model, sigma_data=0.5):
        super().__init__()
        self.inner_model = inner_model
        self.sigma_data = sigma_data

    def scalings(self, sigma):
        sd = self.sigma_data
        c_skip = sd ** 2 / (sigma ** 2 + sd ** 2)
        c_out = sigma * sd / (sigma ** 2 + sd ** 2) ** 0.5
        c_in = 1 / (sigma ** 2 + sd ** 2) ** 0.5
        return [c.view(-1, 1, 1) for c in (c_skip, c_out, c_in)]

    def forward(self, states, x, goals, sigma, **kw):
        c_skip, c_out, c_in = self.scalings(sigma)
        return self.inner_model(states, x * c_in, goals, sigma, **kw) * c_out + x * c_skip

    def loss(self, states, actions, goals, sigma):
        c_skip, c_out, c_in = self.scalings(sigma)
        noised = actions + torch.randn_like(actions) * sigma.view(-1, 1, 1)
        out = self.inner_model(states, noised * c_in, goals, sigma)
        target = (actions - c_skip * noised) / c_out
        return (out - target).pow(2).flatten(1).mean(1).mean()


def cfg_denoise(model, states, x, goals, sigma, cond_lambda):
    if cond_lambda == 1:
        return model(states, x, goals, sigma)
    if cond_lambda == 0:
        return model(states, x, goals, sigma, uncond=True)
    d_u = model(states, x, goals, sigma, uncond=True)
    d_c = model(states, x, goals, sigma)
    return d_u + cond_lambda * (d_c - d_u)


def exponential_sigmas(n, sigma_min, sigma_max):
    s = torch.linspace(math.log(sigma_max), math.log(sigma_min), n).exp()
    return torch.cat([s, s.new_zeros([1])])


def sample_ddim(model, states, x, goals, sigmas, cond_lambda=1.0):
    s_in = x.new_ones([x.shape[0]])
    for i in range(len(sigmas) - 1):
        denoised = cfg_denoise(model, states, x, goals, sigmas[i] * s_in, cond_lambda)
        t, t_next = -sigmas[i].log(), -sigmas[i + 1].log()
        h = t_next - t
        x = ((-t_next).exp() / (-t).exp()) * x - (-h).expm1() * denoised
    return x


def sample_sigma_loglogistic(n, loc, scale, sigma_min, sigma_max, generator=None):
    """Log-logistic sigmas truncated to [sigma_min, sigma_max] (inverse CDF)."""
    lo = torch.sigmoid(torch.tensor((math.log(sigma_min) - loc) / scale))
    hi = torch.sigmoid(torch.tensor((math.log(sigma_max) - loc) / scale))
    u = torch.rand(n, generator=generator) * (hi - lo) + lo
    return (torch.logit(u) * scale + loc).exp()


class MinMaxScaler:
    """Upstream MinMaxScaler with scale_data=True: inputs standardised,
    actions mapped [min, max] -> [-1, 1]; clip bounds +-1 (times 1.1)."""

    def __init__(self, stats):
        t = lambda k: torch.tensor(stats[k], dtype=torch.float32)
        self.x_mean, self.x_std = t("obs_mean"), t("obs_std")
        self.y_min, self.y_max = t("action_min"), t("action_max")
        self.y_lo = -torch.ones_like(self.y_min, dtype=torch.float64)
        self.y_hi = torch.ones_like(self.y_min, dtype=torch.float64)

    @staticmethod
    def stats(obs, actions):
        """Statistics as upstream computes them (numpy float32, std ddof=0)."""
        obs, actions = np.asarray(obs, np.float32), np.asarray(actions, np.float32)
        return {
            "obs_mean": obs.mean(0).tolist(), "obs_std": obs.std(0).tolist(),
            "action_mean": actions.mean(0).tolist(), "action_std": actions.std(0).tolist(),
            "action_min": actions.min(0).tolist(), "action_max": actions.max(0).tolist(),
        }

    def scale_input(self, x):
        return ((x - self.x_mean) / (self.x_std + 1e-12 * torch.ones(self.x_std.shape))).to(torch.float32)

    def scale_output(self, y):
        one = torch.ones_like(self.y_max)
        return ((y - self.y_min) / (self.y_max - self.y_min) * (one - (-one)) + (-one)).to(torch.float32)

    def inverse_scale_output(self, y):
        one = torch.ones_like(self.y_max)
        return (y - (-one)) / (one - (-one)) * (self.y_max - self.y_min) + self.y_min

    def clip_action(self, y):
        return torch.clamp(y, self.y_lo * 1.1, self.y_hi * 1.1).to(torch.float32)


class Policy:
    """Upstream `BesoAgent.predict` for B environments stepped in lockstep.

    `noise_fn(shape)` returns the fresh standard-normal draw for x_new; by
    default torch.randn. Record it to replay the exact call elsewhere.
    """

    def __init__(self, model, scaler, window, sigma_min, sigma_max, steps=3, cond_lambda=1.0):
        self.model, self.scaler, self.window = model, scaler, window
        self.sigma_max = sigma_max
        self.sigmas = exponential_sigmas(steps, sigma_min, sigma_max)
        self.cond_lambda = cond_lambda
        self.reset()

    def reset(self):
        self.obs_context = deque(maxlen=self.window)
        self.action_context = deque(maxlen=self.window - 1)

    @torch.no_grad()
    def predict(self, obs, goal, noise=None):
        """obs (B,S), goal (B,G,S) in env units -> (action (B,A) env units, info)."""
        state = self.scaler.scale_input(torch.as_tensor(obs, dtype=torch.float32))
        goal = self.scaler.scale_input(torch.as_tensor(goal, dtype=torch.float32))
        self.obs_context.append(state)
        states = torch.stack(tuple(self.obs_context), dim=1)
        b, a_dim = states.shape[0], self.model.inner_model.action_dim
        if noise is None:
            noise = torch.randn(b, 1, a_dim)
        noise = torch.as_tensor(noise, dtype=torch.float32).reshape(b, 1, a_dim)
        x_new = noise * self.sigma_max
        if len(self.action_context) > 0:
            x = torch.cat([torch.cat(tuple(self.action_context), dim=1), x_new], dim=1)
        else:
            x = x_new
        x0 = sample_ddim(self.model, states, x, goal, self.sigmas, self.cond_lambda)
        a = x0[:, -1, :]
        a = self.scaler.clip_action(a)
        self.action_context.append(a.view(b, 1, a_dim))
        action = self.scaler.inverse_scale_output(a)
        return action, {"x0": x0, "noise": noise, "x_init": x, "states": states, "goal_scaled": goal}
