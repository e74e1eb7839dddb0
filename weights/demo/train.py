"""Trains the demo BESO policy on the scripted demonstrations (seeded, CPU).

Recipe as upstream BESO: windows of T = 4 (state, action) pairs with the
demo's goal state [gx, gy, 0, 0] as the single goal token; MinMaxScaler
(scale_data true: observations and goals standardised, actions to [-1, 1]);
sigma from the truncated log-logistic density (loc ln 0.5, scale 0.5,
[sigma_min, sigma_max]); the preconditioned loss; AdamW; EMA 0.999 every
step; elementwise goal dropout cond_mask_prob = 0.1. Writes

    weights/demo/checkpoint/model_state_dict.pth   GCDenoiser.state_dict(), EMA weights
    weights/demo/checkpoint/.hydra/config.yaml     upstream Hydra layout
    weights/demo/normalizer.json                   scaler statistics
    weights/demo/train_log.json                    loss curve and eval rollouts

    python weights/demo/make_data.py && python weights/demo/train.py
"""

import argparse
import copy
import json
import math
import os
import time

import numpy as np
import torch

import beso
import rollout
import task

HERE = os.path.dirname(os.path.abspath(__file__))

CFG = dict(
    seed=7, obs_dim=task.OBS_DIM, action_dim=task.ACTION_DIM, hidden_dim=64, num_hidden_layers=2, n_heads=4,
    window_size=4, future_seq_length=1, sigma_data=0.5, sigma_min=0.1, sigma_max=1.0, n_timesteps=3,
    attn_pdrop=0.0, resid_pdrop=0.0, cond_mask_prob=0.1, cond_lambda=1, decay=0.999,
    lr=1e-3, weight_decay=1e-4, batch_size=256, max_train_steps=9000, warmup_steps=500,
)

CONFIG_YAML = """\
agents:
  model:
    _target_: beso.agents.diffusion_agents.k_diffusion.score_wrappers.GCDenoiser
    _recursive_: false
    sigma_data: ${{sigma_data}}
    inner_model:
      _target_: beso.agents.diffusion_agents.k_diffusion.score_gpts.DiffusionGPT
      state_dim: ${{obs_dim}}
      action_dim: ${{action_dim}}
      goal_conditioned: ${{goal_conditioning}}
      embed_dim: ${{hidden_dim}}
      n_layers: ${{num_hidden_layers}}
      goal_seq_len: ${{future_seq_length}}
      obs_seq_len: ${{window_size}}
      sigma_vocab_size: ${{n_timesteps}}
      embed_pdrob: 0
      goal_drop: ${{cond_mask_prob}}
      attn_pdrop: ${{attn_pdrop}}
      resid_pdrop: ${{resid_pdrop}}
      time_embedding_fn:
        _target_: beso.agents.diffusion_agents.k_diffusion.utils.return_time_sigma_embedding_model
        embedding_type: Linear
        time_embed_dim: ${{hidden_dim}}
        device: ${{device}}
      n_heads: ${{n_heads}}
      device: ${{device}}
      linear_output: true
  input_encoder:
    _target_: beso.agents.input_encoders.obs_encoder.NoEncoder
    device: ${{device}}
    state_modality: observation
    goal_modality: goal_observation
  _target_: beso.agents.diffusion_agents.beso_agent.BesoAgent
  _recursive_: false
  optimization:
    _target_: torch.optim.AdamW
    lr: {lr}
    weight_decay: {weight_decay}
  obs_modalities: ${{obs_modalities}}
  goal_modalities: ${{goal_modalities}}
  target_modality: ${{target_modality}}
  train_method: ${{train_method}}
  goal_conditioned: ${{goal_conditioning}}
  pred_last_action_only: false
  max_train_steps: ${{max_train_steps}}
  num_sampling_steps: ${{n_timesteps}}
  sampler_type: ddim
  sigma_data: ${{sigma_data}}
  rho: 5.0
  sigma_min: {sigma_min}
  sigma_max: {sigma_max}
  sigma_sample_density_type: loglogistic
  use_ema: ${{use_ema}}
  decay: ${{decay}}
  device: ${{device}}
  update_ema_every_n_steps: ${{update_ema_every_n_steps}}
  goal_window_size: ${{future_seq_length}}
  window_size: ${{window_size}}
workspaces:
  _target_: scoreflow_demo.PointMassWorkspace
  _recursive_: false
  seed: ${{seed}}
  train_batch_size: {batch_size}
  eval_n_times: 100
  eval_n_steps: {max_steps}
  device: ${{device}}
  scale_data: ${{scale_data}}
  use_minmax_scaler: true
device: cpu
seed: {seed}
scale_data: true
future_seq_length: {future_seq_length}
window_size: {window_size}
goal_conditioning: true
goal_conditional: fixed_goal_state
action_dim: {action_dim}
obs_dim: {obs_dim}
hidden_dim: {hidden_dim}
num_hidden_layers: {num_hidden_layers}
train_method: steps
max_train_steps: {max_train_steps}
obs_modalities:
- observation
goal_modalities:
- goal_observation
target_modality: action
attn_pdrop: {attn_pdrop}
resid_pdrop: {resid_pdrop}
n_heads: {n_heads}
use_ema: true
decay: {decay}
update_ema_every_n_steps: 1
sigma_data: {sigma_data}
cond_mask_prob: {cond_mask_prob}
cond_lambda: {cond_lambda}
n_timesteps: {n_timesteps}
"""


def build_windows(data, T):
    """All windows of T consecutive steps inside each demo (the first starts at step 0)."""
    obs, acts, lengths, goal_index = data["obs"], data["actions"], data["lengths"], data["goal_index"]
    S, A, G = [], [], []
    start = 0
    for L, g in zip(lengths, goal_index):
        for k in range(L - T + 1):
            S.append(obs[start + k:start + k + T])
            A.append(acts[start + k:start + k + T])
            G.append(task.goal_state(g)[None])
        start += L
    return np.array(S, np.float32), np.array(A, np.float32), np.array(G, np.float32)


def make_model(c):
    inner = beso.DiffusionGPT(
        state_dim=c["obs_dim"], action_dim=c["action_dim"], embed_dim=c["hidden_dim"],
        n_layers=c["num_hidden_layers"], n_heads=c["n_heads"], goal_seq_len=c["future_seq_length"],
        obs_seq_len=c["window_size"], goal_drop=c["cond_mask_prob"], attn_pdrop=c["attn_pdrop"],
        resid_pdrop=c["resid_pdrop"],
    )
    return beso.GCDenoiser(inner, sigma_data=c["sigma_data"])


def evaluate(ema, scaler, c, episodes=60, seed=50_000):
    ema.eval()
    policy = beso.Policy(ema, scaler, c["window_size"], c["sigma_min"], c["sigma_max"], c["n_timesteps"])
    with torch.random.fork_rng():
        s = rollout.summarize(rollout.run_episodes(policy, episodes, seed))
    return {k: s[k] for k in ("success_rate", "collision_rate", "mode_fractions")}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", default=os.path.join(HERE, "data", "demos.npz"))
    ap.add_argument("--steps", type=int, default=CFG["max_train_steps"])
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--eval-every", type=int, default=5000)
    args = ap.parse_args()
    c = dict(CFG, max_train_steps=args.steps)
    torch.set_num_threads(args.threads)
    torch.manual_seed(c["seed"])
    np.random.seed(c["seed"])

    data = dict(np.load(args.data))
    stats = beso.MinMaxScaler.stats(data["obs"], data["actions"])
    with open(os.path.join(HERE, "normalizer.json"), "w") as f:
        json.dump(dict(kind="minmax", **stats), f, indent=1)
    scaler = beso.MinMaxScaler(stats)
    S, A, G = build_windows(data, c["window_size"])
    S = scaler.scale_input(torch.from_numpy(S))
    G = scaler.scale_input(torch.from_numpy(G))
    A = scaler.scale_output(torch.from_numpy(A))
    print(f"{len(S)} windows; actions scaled to [{A.min():.3f}, {A.max():.3f}]")

    model = make_model(c)
    ema = copy.deepcopy(model)
    for p in ema.parameters():
        p.requires_grad_(False)
    n_params = sum(p.numel() for p in model.parameters())
    print(f"{n_params} parameters")
    opt = torch.optim.AdamW(model.parameters(), lr=c["lr"], weight_decay=c["weight_decay"])
    total = c["max_train_steps"]
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda s: min(1.0, (s + 1) / c["warmup_steps"]) * 0.5 * (1 + math.cos(math.pi * min(s, total) / total)))
    log = {"config": c, "windows": len(S), "parameters": n_params, "loss": [], "eval": []}
    gen = torch.Generator().manual_seed(c["seed"])
    t0, run = time.time(), 0.0
    for step in range(1, total + 1):
        model.train()
        idx = torch.randint(len(S), (c["batch_size"],), generator=gen)
        sigma = beso.sample_sigma_loglogistic(c["batch_size"], math.log(c["sigma_data"]), 0.5,
                                              c["sigma_min"], c["sigma_max"], generator=gen)
        loss = model.loss(S[idx], A[idx], G[idx], sigma)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        with torch.no_grad():
            for pe, pm in zip(ema.parameters(), model.parameters()):
                pe.mul_(c["decay"]).add_(pm.detach(), alpha=1 - c["decay"])
        run = 0.98 * run + 0.02 * loss.item() if step > 1 else loss.item()
        if step % 500 == 0:
            log["loss"].append([step, run])
            print(f"step {step} loss {run:.4f} lr {sched.get_last_lr()[0]:.2e} {time.time() - t0:.0f}s", flush=True)
        if step % args.eval_every == 0 or step == total:
            e = evaluate(ema, scaler, c)
            log["eval"].append(dict(step=step, **e))
            print(f"  eval {e}", flush=True)
    log["train_seconds"] = time.time() - t0

    out = os.path.join(HERE, "checkpoint")
    os.makedirs(os.path.join(out, ".hydra"), exist_ok=True)
    ema.eval()
    torch.save(ema.state_dict(), os.path.join(out, "model_state_dict.pth"))
    with open(os.path.join(out, ".hydra", "config.yaml"), "w") as f:
        f.write(CONFIG_YAML.format(max_steps=task.MAX_STEPS, **c))
    with open(os.path.join(HERE, "train_log.json"), "w") as f:
        json.dump(log, f, indent=1)


if __name__ == "__main__":
    main()
