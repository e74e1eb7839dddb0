"""Rolls the trained demo policy out in the Python task (upstream `predict` semantics).

Loads weights/demo/checkpoint/model_state_dict.pth (EMA weights), the config
and normalizer.json, runs N episodes with fixed seeds (episode i: goal i % 4,
start jitter from numpy seed SEED + i, torch noise from torch seed SEED) and
writes weights/demo/pytorch_rollout.json. Episodes run in lockstep as a batch
(each row has its own observation and action history; a finished episode's
row keeps running but is ignored).

    python weights/demo/rollout.py [--episodes 100] [--svg-data trajectories.json]
"""

import argparse
import json
import os

import numpy as np
import torch
import yaml

import beso
import task

HERE = os.path.dirname(os.path.abspath(__file__))
CKPT = os.path.join(HERE, "checkpoint")


def load_policy(ckpt_dir=CKPT, normalizer=os.path.join(HERE, "normalizer.json"), steps=None, cond_lambda=1.0):
    with open(os.path.join(ckpt_dir, ".hydra", "config.yaml")) as f:
        cfg = yaml.safe_load(f)
    inner = beso.DiffusionGPT(
        state_dim=cfg["obs_dim"], action_dim=cfg["action_dim"], embed_dim=cfg["hidden_dim"],
        n_layers=cfg["num_hidden_layers"], n_heads=cfg["n_heads"],
        goal_seq_len=cfg["future_seq_length"], obs_seq_len=cfg["window_size"],
    )
    model = beso.GCDenoiser(inner, sigma_data=cfg["sigma_data"])
    model.load_state_dict(torch.load(os.path.join(ckpt_dir, "model_state_dict.pth")), strict=True)
    model.eval()
    with open(normalizer) as f:
        scaler = beso.MinMaxScaler(json.load(f))
    agent = cfg["agents"]
    policy = beso.Policy(model, scaler, cfg["window_size"], float(agent["sigma_min"]), float(agent["sigma_max"]),
                         steps=steps or cfg["n_timesteps"], cond_lambda=cond_lambda)
    return policy, cfg


def episode_setup(i, seed):
    rng = np.random.default_rng(seed + i)
    return i % len(task.GOALS), task.draw_jitter(rng)


def run_episodes(policy, episodes, seed=0, record=False):
    """Runs `episodes` episodes in lockstep; returns per-episode results."""
    torch.manual_seed(seed)
    envs = [task.PointMass(*episode_setup(i, seed)) for i in range(episodes)]
    goals = np.stack([e.goal_state() for e in envs])[:, None, :]
    paths = [[e.pos.copy()] for e in envs]
    policy.reset()
    for _ in range(task.MAX_STEPS):
        if all(e.done for e in envs):
            break
        obs = np.stack([e.obs() for e in envs])
        action, _ = policy.predict(obs, goals)
        action = action.numpy()
        for k, e in enumerate(envs):
            if not e.done:
                e.step(action[k])
                paths[k].append(e.pos.copy())
    out = []
    for i, e in enumerate(envs):
        r = {"goal_index": e.goal_index, "success": bool(e.success), "collided": bool(e.collided),
             "mode": e.mode, "steps": e.steps}
        if record:
            r["path"] = np.array(paths[i]).tolist()
        out.append(r)
    return out


def summarize(results):
    n = len(results)
    succ = [r for r in results if r["success"]]
    modes = [r["mode"] for r in results]
    per_goal = {}
    for g in range(len(task.GOALS)):
        rs = [r for r in results if r["goal_index"] == g]
        per_goal[str(g)] = {
            "episodes": len(rs),
            "success_rate": sum(r["success"] for r in rs) / max(len(rs), 1),
            "left": sum(r["mode"] == task.MODE_LEFT for r in rs) / max(len(rs), 1),
            "right": sum(r["mode"] == task.MODE_RIGHT for r in rs) / max(len(rs), 1),
        }
    return {
        "episodes": n,
        "success_rate": len(succ) / n,
        "collision_rate": sum(r["collided"] for r in results) / n,
        "mode_fractions": {m: modes.count(m) / n for m in (task.MODE_LEFT, task.MODE_RIGHT, task.MODE_NONE)},
        "success_mode_fractions": {m: sum(r["mode"] == m for r in succ) / max(len(succ), 1)
                                   for m in (task.MODE_LEFT, task.MODE_RIGHT)},
        "mean_steps_success": float(np.mean([r["steps"] for r in succ])) if succ else None,
        "per_goal": per_goal,
    }


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--seed", type=int, default=1000)
    ap.add_argument("--out", default=os.path.join(HERE, "pytorch_rollout.json"))
    ap.add_argument("--paths", default=None, help="also write every episode's xy path to this JSON file")
    args = ap.parse_args()
    torch.set_num_threads(1)
    policy, cfg = load_policy()
    results = run_episodes(policy, args.episodes, args.seed, record=args.paths is not None)
    summary = summarize(results)
    agent = cfg["agents"]
    summary["settings"] = {
        "sampler": "ddim", "schedule": "exponential", "steps": int(cfg["n_timesteps"]),
        "sigma_min": float(agent["sigma_min"]), "sigma_max": float(agent["sigma_max"]),
        "guidance": 1.0, "window": int(cfg["window_size"]), "seed": args.seed,
        "episodes": "episode i: goal i % 4, jitter from numpy default_rng(seed + i), "
                    "noise torch.manual_seed(seed), all episodes batched in lockstep",
        "max_steps": task.MAX_STEPS, "weights": "EMA (checkpoint/model_state_dict.pth)",
    }
    with open(args.out, "w") as f:
        json.dump(summary, f, indent=1)
    if args.paths:
        with open(args.paths, "w") as f:
            json.dump(results, f)
    print(json.dumps(summary, indent=1))


if __name__ == "__main__":
    main()
