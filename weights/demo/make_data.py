"""Scripted, noisy demonstrations for the demo task (seeded, deterministic).

Each demo gets a goal and a side (left or right): every (goal, side) pair
equally often, in a random order (so 50/50 per goal), and a random start
jitter. A velocity-tracking controller first heads for a waypoint beside
the obstacle on that side, then for the goal once the straight line to it
clears the obstacle by a margin (else for a second waypoint above the
first). Noise: the waypoint, the cruise speed and the switch point vary per
demo. DART-style, the env executes the controller's action plus temporally
correlated (Ornstein-Uhlenbeck) noise, while the recorded label is the
controller's action plus a little white noise: the demos visit perturbed
states and show how to recover from them. Only demos that succeed without
collision on the intended side are kept.

    python weights/demo/make_data.py            # writes weights/demo/data/demos.npz
                                                 # and weights/demo/data_summary.json

The .npz (regenerable from the seed) is not committed; the summary is.
"""

import argparse
import json
import os

import numpy as np

import task

HERE = os.path.dirname(os.path.abspath(__file__))
F32 = np.float32


def segment_clearance(p, q):
    """Distance from the obstacle centre to the segment p-q."""
    c = task.OBSTACLE_CENTER.astype(np.float64)
    d = q - p
    t = np.clip(np.dot(c - p, d) / max(np.dot(d, d), 1e-12), 0.0, 1.0)
    return float(np.linalg.norm(p + t * d - c))


def scripted_demo(rng, goal_index, side):
    """Runs one demo; returns (obs [L,4], labels [L,2], env, executed [L,2]).

    obs[k] is seen before labels[k] (the recorded action) and executed[k]
    (what the env was stepped with)."""
    env = task.PointMass(goal_index, task.draw_jitter(rng))
    wp = np.array([side * rng.uniform(0.6, 0.8), rng.uniform(-0.45, -0.1)])
    speed = rng.uniform(0.8, 1.15)
    gain = rng.uniform(2.5, 4.0)
    switch_y = wp[1] - rng.uniform(0.0, 0.15)
    clearance = rng.uniform(0.5, 0.6)
    wp2 = np.array([side * rng.uniform(0.5, 0.65), rng.uniform(0.35, 0.55)])
    ou = np.zeros(2)
    ou_theta, ou_sigma, white = 0.3, rng.uniform(0.1, 0.3), rng.uniform(0.02, 0.06)
    obs, acts, done_acts = [], [], []
    reached_wp = False
    while not env.done:
        o = env.obs()
        p, v = o[:2].astype(np.float64), o[2:].astype(np.float64)
        if not reached_wp and p[1] >= switch_y:
            reached_wp = True
        goal = env.goal.astype(np.float64)
        if not reached_wp:
            target = wp
        elif segment_clearance(p, goal) >= clearance:
            target = goal
        else:
            target = wp2
        d = target - p
        dist = np.linalg.norm(d)
        v_des = d / max(dist, 1e-9) * min(speed, gain * dist)
        a = (v_des - float(task.DAMPING) * v) / float(task.ACCEL_GAIN)
        ou += -ou_theta * ou + ou_sigma * rng.standard_normal(2)
        label = np.clip(a + white * rng.standard_normal(2), -1.0, 1.0).astype(F32)
        executed = np.clip(a + ou, -1.0, 1.0).astype(F32)
        obs.append(o)
        acts.append(label)
        done_acts.append(executed)
        env.step(executed)
    return np.array(obs, dtype=F32), np.array(acts, dtype=F32), env, np.array(done_acts, dtype=F32)


def make_demos(n, seed):
    rng = np.random.default_rng(seed)
    # every (goal, side) pair equally often, in a random order
    combos = [(g, side) for g in range(len(task.GOALS)) for side in (-1.0, 1.0)]
    plan = [combos[i % len(combos)] for i in range(n)]
    order = rng.permutation(n)
    demos = []
    rejected = 0
    for goal_index, side in (plan[i] for i in order):
        while True:
            obs, acts, env, _ = scripted_demo(rng, goal_index, side)
            want = task.MODE_LEFT if side < 0 else task.MODE_RIGHT
            if env.success and env.mode == want:
                break
            rejected += 1
        demos.append(dict(obs=obs, actions=acts, goal_index=goal_index, mode=env.mode))
    return demos, rejected


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=600)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=os.path.join(HERE, "data", "demos.npz"))
    args = ap.parse_args()
    demos, rejected = make_demos(args.n, args.seed)
    lengths = np.array([len(d["obs"]) for d in demos])
    obs_all = np.concatenate([d["obs"] for d in demos])
    act_all = np.concatenate([d["actions"] for d in demos])
    os.makedirs(os.path.dirname(args.out), exist_ok=True)
    np.savez(
        args.out,
        obs=obs_all,
        actions=act_all,
        lengths=lengths,
        goal_index=np.array([d["goal_index"] for d in demos]),
        mode=np.array([task.MODE_CODE[d["mode"]] for d in demos], dtype=F32),
    )
    modes = [d["mode"] for d in demos]
    summary = {
        "seed": args.seed,
        "demos": len(demos),
        "rejected": rejected,
        "transitions": int(lengths.sum()),
        "length": {"min": int(lengths.min()), "mean": float(lengths.mean()), "max": int(lengths.max())},
        "mode_fractions": {m: modes.count(m) / len(modes) for m in (task.MODE_LEFT, task.MODE_RIGHT)},
        "goal_counts": [int(sum(d["goal_index"] == g for d in demos)) for g in range(len(task.GOALS))],
        "obs_mean": obs_all.mean(0).tolist(),
        "obs_std": obs_all.std(0).tolist(),
        "action_mean": act_all.mean(0).tolist(),
        "action_std": act_all.std(0).tolist(),
        "action_min": act_all.min(0).tolist(),
        "action_max": act_all.max(0).tolist(),
        "action_saturated_fraction": float((np.abs(act_all) >= 1.0).mean()),
    }
    with open(os.path.join(HERE, "data_summary.json"), "w") as f:
        json.dump(summary, f, indent=1)
    print(json.dumps(summary, indent=1))


if __name__ == "__main__":
    main()
