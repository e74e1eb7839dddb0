"""Writes the golden data in tests/fixtures/demo/ (see its README.md).

    python weights/demo/make_fixtures.py            # both files
    python weights/demo/make_fixtures.py --sim-only # sim_trace.safetensors only (no checkpoint needed)
"""

import argparse
import os

import numpy as np
import torch
from safetensors.numpy import save_file

import make_data
import task

HERE = os.path.dirname(os.path.abspath(__file__))
FIXTURES = os.path.join(HERE, "..", "..", "tests", "fixtures", "demo")
F32 = np.float32
TRACE_STEPS = task.MAX_STEPS


def trace_episode(goal_index, jitter, actions):
    """Steps a PointMass through `actions` (all of them, past `done`), recording everything."""
    env = task.PointMass(goal_index, jitter)
    obs, flags = [env.obs()], []
    for a in actions:
        o, collided, success, done = env.step(a)
        obs.append(o)
        flags.append([collided, success, done, task.MODE_CODE[env.mode]])
    return np.array(obs, F32), np.array(flags, F32)


def sim_trace():
    rng = np.random.default_rng(12345)
    n = TRACE_STEPS
    episodes = []
    # 1. random actions beyond the clip range (exercises clamping), goal 2
    episodes.append((2, task.draw_jitter(rng), rng.uniform(-1.6, 1.6, size=(n, 2)).astype(F32)))
    # 2. straight up into the obstacle with a small sideways drift, goal 1
    episodes.append((1, task.draw_jitter(rng), np.tile(np.array([[0.05, 1.0]], F32), (n, 1))))
    # 3-4. scripted demos, left to goal 2 and right to goal 0 (cross over), zero-padded after done
    for goal_index, side in ((2, -1.0), (0, 1.0)):
        sub = np.random.default_rng(int(rng.integers(1 << 31)))
        while True:
            obs, _, env, acts = make_data.scripted_demo(sub, goal_index, side)
            if env.success:
                break
        jitter = (obs[0, :2] - task.START).astype(F32)
        assert np.array_equal(task.START + jitter, obs[0, :2])
        pad = np.zeros((n - len(acts), 2), F32)
        episodes.append((goal_index, jitter, np.concatenate([acts, pad]).astype(F32)))
    out = {k: [] for k in ("obs", "collided", "success", "done", "mode")}
    for goal_index, jitter, actions in episodes:
        obs, flags = trace_episode(goal_index, jitter, actions)
        out["obs"].append(obs)
        for i, k in enumerate(("collided", "success", "done", "mode")):
            out[k].append(flags[:, i])
    tensors = {k: np.stack(v).astype(F32) for k, v in out.items()}
    tensors["actions"] = np.stack([e[2] for e in episodes]).astype(F32)
    tensors["jitter"] = np.stack([e[1] for e in episodes]).astype(F32)
    tensors["goal_index"] = np.array([e[0] for e in episodes], F32)
    tensors["constants"] = np.array([task.DT, task.DAMPING, task.ACCEL_GAIN, task.ACTION_LIMIT, task.OBSTACLE_RADIUS,
                                     task.GOAL_TOLERANCE, task.MAX_STEPS, task.START_JITTER], F32)
    tensors["start"] = task.START.astype(F32)
    tensors["goals"] = task.GOALS.astype(F32)
    tensors["obstacle_center"] = task.OBSTACLE_CENTER.astype(F32)
    meta = {
        "what": "weights/demo/task.py stepped through fixed actions; see tests/fixtures/demo/README.md",
        "constants": "DT, DAMPING, ACCEL_GAIN, ACTION_LIMIT, OBSTACLE_RADIUS, GOAL_TOLERANCE, MAX_STEPS, START_JITTER",
        "mode_code": "none 0, left -1, right 1",
    }
    for e, (g, _, _) in enumerate(episodes):
        f = tensors
        print(f"trace episode {e}: goal {g}, collided {bool(f['collided'][e, -1])}, "
              f"success {bool(f['success'][e, -1])}, mode {f['mode'][e, -1]}, "
              f"done at step {int(np.argmax(f['done'][e])) + 1 if f['done'][e].any() else None}")
    save_file(tensors, os.path.join(FIXTURES, "sim_trace.safetensors"), metadata=meta)


def policy_steps(k_steps=8, specs=((0, 2024), (3, 2025))):
    import rollout  # needs torch and the checkpoint

    policy, cfg = rollout.load_policy()
    T, A, S = cfg["window_size"], cfg["action_dim"], cfg["obs_dim"]
    E = len(specs)
    t = {
        "obs": np.zeros((E, k_steps, S), F32), "goal": np.zeros((E, 1, S), F32),
        "x_new": np.zeros((E, k_steps, 1, 1, A), F32), "action": np.zeros((E, k_steps, A), F32),
        "x0": np.zeros((E, k_steps, T, A), F32), "x_init": np.zeros((E, k_steps, T, A), F32),
        "history_len": np.zeros((k_steps,), F32), "obs_scaled": np.zeros((E, k_steps, S), F32),
        "goal_scaled": np.zeros((E, 1, S), F32), "action_scaled": np.zeros((E, k_steps, A), F32),
        "jitter": np.zeros((E, 2), F32), "goal_index": np.zeros((E,), F32),
    }
    for e, (goal_index, seed) in enumerate(specs):
        rng = np.random.default_rng(seed)
        gen = torch.Generator().manual_seed(seed)
        jitter = task.draw_jitter(rng)
        env = task.PointMass(goal_index, jitter)
        goal = env.goal_state()[None, None, :]
        t["goal"][e], t["jitter"][e], t["goal_index"][e] = goal[0], jitter, goal_index
        policy.reset()
        for k in range(k_steps):
            obs = env.obs()
            noise = torch.randn(1, 1, A, generator=gen)
            action, info = policy.predict(obs[None], goal, noise=noise)
            n = info["x0"].shape[1]
            t["obs"][e, k] = obs
            t["x_new"][e, k] = noise.numpy()
            t["action"][e, k] = action.numpy()[0]
            t["x0"][e, k, :n] = info["x0"].numpy()[0]
            t["x_init"][e, k, :n] = info["x_init"].numpy()[0]
            t["history_len"][k] = n
            t["obs_scaled"][e, k] = info["states"].numpy()[0, -1]
            t["goal_scaled"][e] = info["goal_scaled"].numpy()[0]
            t["action_scaled"][e, k] = policy.action_context[-1].numpy()[0, 0]
            env.step(t["action"][e, k])
    agent = cfg["agents"]
    meta = {
        "what": "weights/demo/rollout.py's policy (upstream BesoAgent.predict) with recorded noise; "
                "see tests/fixtures/demo/README.md",
        "model": "weights/demo/checkpoint (EMA), normalizer weights/demo/normalizer.json (minmax)",
        "sampler": "ddim", "schedule": "exponential", "steps": str(cfg["n_timesteps"]),
        "sigma_min": str(agent["sigma_min"]), "sigma_max": str(agent["sigma_max"]), "guidance": "1",
        "window": str(T), "goal_window": str(cfg["future_seq_length"]),
    }
    save_file(t, os.path.join(FIXTURES, "policy_steps.safetensors"), metadata=meta)
    print("policy_steps: actions", t["action"].round(4).tolist())


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--sim-only", action="store_true")
    args = ap.parse_args()
    torch.set_num_threads(1)
    os.makedirs(FIXTURES, exist_ok=True)
    sim_trace()
    if not args.sim_only:
        policy_steps()


if __name__ == "__main__":
    main()
