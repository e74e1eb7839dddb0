#!/usr/bin/env python3
"""Golden runs of upstream CleanDiffuser's legacy DDPM `sample` with a
fractional `fix_mask` (entries strictly between 0 and 1) on the dp_dit_small
fixture of ../shared, every noise draw injected.

Why: upstream's `DDPM.predict_function` also masks the prediction (eps
(1 - m), or x0 (1 - m) + x m) before the step's blend with the prior. For a
0/1 mask the blend hides that; for a fractional one it does not.

Writes tests/fixtures/ddpm_fractional_mask/<case>.safetensors (condition,
prior, fix_mask, init_noise, step_noise, x0) and cases.json. The `x0_*`
cases read the same weights as a data-predicting model (predict_noise
False: an odd model, but the x0 branch's masking is what is checked). Needs torch and
a CleanDiffuser checkout (its `cleandiffuser` package; optional imports such
as torchvision may need stubbing). Run from the repository root:

    python3 scripts/ddpm_fractional_mask_golden.py /path/to/CleanDiffuser
"""
import json
import os
import sys

import torch
from safetensors.torch import load_file, save_file

sys.path.insert(0, sys.argv[1])
from cleandiffuser.diffusion.ddpm import DDPM  # noqa: E402
import cleandiffuser.nn_condition as nc  # noqa: E402
import cleandiffuser.nn_diffusion as nd  # noqa: E402

FIXTURE = "../shared/fixtures/cleandiffuser/dp_dit_small"
OUT = "tests/fixtures/ddpm_fractional_mask"

mj = json.load(open(f"{FIXTURE}/model.json"))
horizon, act = mj["horizon"], mj["act_dim"]
bound = mj["bounds"]["value"]
weights = load_file(f"{FIXTURE}/state_dict.safetensors")


def ddpm(predict_noise):
    torch.manual_seed(0)
    net = nd.DiT1d(**mj["net"]["kwargs"])
    ck = dict(mj["cond"]["kwargs"], act=torch.nn.ReLU())
    d = DDPM(
        net,
        nc.MLPCondition(**ck),
        device="cpu",
        x_min=torch.full([1, horizon, act], -bound),
        x_max=torch.full([1, horizon, act], bound),
        predict_noise=predict_noise,
        **mj["diffusion"]["kwargs"],
    )
    d.model.load_state_dict(weights)
    d.model_ema.load_state_dict(weights)
    return d


torch.manual_seed(5)
n = 3
condition = torch.randn(n, mj["obs_steps"] * mj["obs_dim"])
prior = 0.5 * torch.randn(n, horizon, act)
# Whole rows, single entries, and fractions, as a partly trusted history.
mask = torch.zeros(horizon, act)
mask[0] = 1.0
mask[1] = torch.tensor([0.5, 0.25, 0.75])
mask[3, 2] = 0.9
os.makedirs(OUT, exist_ok=True)
cases = []
for name, temperature, w_cfg in [
    ("eps_t1", 1.0, 0.0),
    ("eps_t05", 0.5, 0.0),
    ("x0_t1", 1.0, 0.0),
]:
    predict_noise = name.startswith("eps")
    diff = ddpm(predict_noise)
    diff.fix_mask = mask[None]
    steps = diff.diffusion_steps
    draws = [torch.randn(n, horizon, act) for _ in range(steps)]
    it = iter(draws)
    real = torch.randn_like
    torch.randn_like = lambda *a, **k: next(it).clone()
    with torch.no_grad():
        x0, _ = diff.sample(
            prior,
            n_samples=n,
            sample_steps=steps,
            temperature=temperature,
            condition_cfg=condition,
            w_cfg=w_cfg,
        )
    torch.randn_like = real
    assert next(it, None) is None, "upstream drew a different number of times"
    save_file(
        {
            "condition": condition,
            "prior": prior,
            "fix_mask": mask,
            "init_noise": draws[0],
            # sample draws at every level but the last (t = 0).
            "step_noise": torch.stack(draws[1:]),
            "x0": x0.contiguous(),
        },
        f"{OUT}/{name}.safetensors",
    )
    cases.append(
        {
            "name": name,
            "predict_noise": predict_noise,
            "temperature": temperature,
            "w_cfg": w_cfg,
        }
    )
json.dump(cases, open(f"{OUT}/cases.json", "w"), indent=1)
print(f"wrote {len(cases)} cases to {OUT}")
