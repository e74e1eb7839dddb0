#!/usr/bin/env python3
"""Golden runs of upstream CleanDiffuser's legacy EDM `sample_x` (Diffusion-X:
`extra_sample_steps` repeats of the last Euler step) on the edm_dit_small
fixture of ../shared, with the start noise injected.

Writes tests/fixtures/edm_sample_x/<case>.safetensors (condition, init_noise,
x0) and cases.json. Needs torch and a CleanDiffuser checkout (its
`cleandiffuser` package; the image-condition imports of nn_condition may
have to be dropped where torchvision is missing). Run from the repository
root:

    python3 scripts/edm_sample_x_golden.py /path/to/CleanDiffuser
"""
import json
import os
import sys

import torch
from safetensors.torch import load_file, save_file

sys.path.insert(0, sys.argv[1])
import cleandiffuser.diffusion.edm as edm  # noqa: E402
import cleandiffuser.nn_condition as nc  # noqa: E402
import cleandiffuser.nn_diffusion as nd  # noqa: E402

FIXTURE = "../shared/fixtures/cleandiffuser/edm_dit_small"
OUT = "tests/fixtures/edm_sample_x"
CASES = [("euler", 6, 2), ("heun", 4, 3), ("euler", 5, 8)]

mj = json.load(open(f"{FIXTURE}/model.json"))
net = nd.DiT1d(**mj["net"]["kwargs"])
ck = dict(mj["cond"]["kwargs"], act=torch.nn.ReLU())
diff = edm.EDM(net, nc.MLPCondition(**ck), device="cpu", **mj["diffusion"]["kwargs"])
weights = load_file(f"{FIXTURE}/state_dict.safetensors")
diff.model.load_state_dict(weights)
diff.model_ema.load_state_dict(weights)

torch.manual_seed(3)
n, horizon, act = 3, mj["horizon"], mj["act_dim"]
condition = torch.randn(n, mj["obs_steps"] * mj["obs_dim"])
init = torch.randn(n, horizon, act)
os.makedirs(OUT, exist_ok=True)
cases = []
for solver, steps, extra in CASES:
    # sample_x draws its start as randn_like(prior) * sigma_max.
    real = torch.randn_like
    torch.randn_like = lambda *a, **k: init.clone()
    with torch.no_grad():
        x0, _ = diff.sample_x(
            torch.zeros(n, horizon, act),
            n_samples=n,
            sample_steps=steps,
            extra_sample_steps=extra,
            solver=solver,
            condition_cfg=condition,
            w_cfg=0.0,
        )
    torch.randn_like = real
    name = f"{solver}{steps}_x{extra}"
    save_file(
        {"condition": condition, "init_noise": init, "x0": x0.contiguous()},
        f"{OUT}/{name}.safetensors",
    )
    cases.append({"name": name, "solver": solver, "steps": steps, "extra_sample_steps": extra})
json.dump(cases, open(f"{OUT}/cases.json", "w"), indent=1)
print(f"wrote {len(cases)} cases to {OUT}")
