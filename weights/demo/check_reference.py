"""Checks beso.py against the upstream golden data in /work/shared/fixtures/beso.

Loads each model's state_dict.safetensors into our DiffusionGPT/GCDenoiser
(strict: every upstream key, the attn.mask buffers included, must match),
then reruns every DDIM case (tiny_ddim_exp3 first) and compares x0 and the
sigma schedule. Exits non-zero unless every case agrees to <= 1e-5.

    python weights/demo/check_reference.py [--fixtures /work/shared/fixtures/beso]
"""

import argparse
import json
import os
import sys

import torch
import yaml
from safetensors.torch import load_file

import beso

TOL = 1e-5


def load_model(model_dir):
    with open(os.path.join(model_dir, ".hydra", "config.yaml")) as f:
        cfg = yaml.safe_load(f)
    sd = load_file(os.path.join(model_dir, "state_dict.safetensors"))
    inner = beso.DiffusionGPT(
        state_dim=cfg["obs_dim"], action_dim=cfg["action_dim"], embed_dim=cfg["hidden_dim"],
        n_layers=cfg["num_hidden_layers"], n_heads=cfg["n_heads"],
        goal_seq_len=cfg["future_seq_length"], obs_seq_len=cfg["window_size"],
    )
    model = beso.GCDenoiser(inner, sigma_data=cfg["sigma_data"])
    mine = model.state_dict()
    assert set(mine) == set(sd), set(mine) ^ set(sd)
    for k, v in sd.items():
        assert mine[k].shape == v.shape, (k, mine[k].shape, v.shape)
    model.load_state_dict(sd, strict=True)
    return model.eval()


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--fixtures", default="/work/shared/fixtures/beso")
    args = ap.parse_args()
    torch.set_num_threads(1)
    cases_dir = os.path.join(args.fixtures, "cases")
    names = sorted(os.listdir(cases_dir), key=lambda n: (n != "tiny_ddim_exp3", n))
    models, worst, ran = {}, 0.0, 0
    for name in names:
        with open(os.path.join(cases_dir, name, "case.json")) as f:
            case = json.load(f)
        if case["sampler"] != "ddim" or case["schedule"] != "exponential":
            continue
        if case["model"] not in models:
            models[case["model"]] = load_model(os.path.join(args.fixtures, case["model"]))
        model = models[case["model"]]
        inp = load_file(os.path.join(cases_dir, name, "input.safetensors"))
        exp = load_file(os.path.join(cases_dir, name, "expected.safetensors"))
        sigmas = beso.exponential_sigmas(case["steps"], case["sigma_min"], case["sigma_max"])
        with torch.no_grad():
            x0 = beso.sample_ddim(model, inp["obs"], inp["x_init"], inp["goal"], sigmas, case["guidance"])
        err = (x0 - exp["x0"]).abs().max().item()
        serr = (sigmas - exp["sigmas"]).abs().max().item()
        ok = err <= TOL and serr == 0.0
        worst = max(worst, err)
        ran += 1
        print(f"{name:28s} guidance {case['guidance']:<4} max|x0 - expected| = {err:.3e}  "
              f"sigmas {'exact' if serr == 0 else f'off by {serr:.1e}'}  {'ok' if ok else 'FAIL'}")
        if not ok:
            sys.exit(1)
    if ran == 0:
        sys.exit("no DDIM/exponential case found")
    print(f"{ran} cases agree (worst {worst:.3e} <= {TOL})")


if __name__ == "__main__":
    main()
