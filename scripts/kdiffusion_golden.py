#!/usr/bin/env python3
"""Golden runs of k-diffusion's own samplers on an analytic denoiser.

The denoiser is exact for a Gaussian mixture in R^d, d = T*A (T = 2, A = 3):
K = 3 components with weights pi_k, means mu_k and isotropic std s_k. For
x = x0 + sigma*n, x0 ~ mixture, n ~ N(0, I):

    D(x, sigma) = sum_k gamma_k(x) * (mu_k + s_k^2/(s_k^2+sigma^2) * (x - mu_k))
    gamma_k     = softmax_k( log pi_k - d/2 log(s_k^2+sigma^2) - |x-mu_k|^2 / (2 (s_k^2+sigma^2)) )

computed in float32 exactly as `mixture_denoiser` below (max subtracted
before exp). No network, so the fixtures test a sampler implementation alone:
feed `x_init`, `sigmas` and `noise` (the noise_sampler draws in call order)
to your sampler with this denoiser and compare with `x0`.

Writes tests/fixtures/kdiff/: mixture.safetensors, one
<sampler>_<schedule><n>.safetensors per run, cases.json and (by hand)
README.md. Run from the repository root:

    pip install --no-deps k-diffusion==0.1.1.post1 scipy torchsde torchdiffeq tqdm trampoline
    python3 scripts/kdiffusion_golden.py [--out tests/fixtures/kdiff]

Only k_diffusion.sampling (and k_diffusion.utils, which it imports) is loaded;
the package __init__ (image models, CLIP, FID, wandb, ...) is bypassed, and
PIL / torchvision, imported at the top of utils.py but not used by the
samplers, are stubbed when absent.
"""

import argparse
import importlib.metadata
import importlib.util
import json
import math
import sys
import types
from pathlib import Path

import torch
from safetensors.torch import save_file

T, A = 2, 3
D = T * A
K = 3
B = 16
SIGMA_MIN, SIGMA_MAX = 0.01, 10.0
RHO = 7.0
STEPS = (5, 10)
SEED = 20240611


def load_kdiffusion_sampling():
    """Import k_diffusion.sampling without k_diffusion/__init__.py's heavy imports."""
    spec = importlib.util.find_spec("k_diffusion")
    if spec is None:
        sys.exit("k-diffusion is not installed: pip install --no-deps k-diffusion scipy torchsde torchdiffeq tqdm")
    for name in ("PIL", "torchvision"):
        try:
            __import__(name)
        except ImportError:
            pil = sys.modules.setdefault("PIL", types.ModuleType("PIL"))
            pil.Image = types.ModuleType("PIL.Image")
            sys.modules["PIL.Image"] = pil.Image
            if name == "torchvision":
                tv = types.ModuleType("torchvision")
                tv.transforms = types.ModuleType("torchvision.transforms")
                tv.transforms.functional = types.ModuleType("torchvision.transforms.functional")
                sys.modules.update({"torchvision": tv, "torchvision.transforms": tv.transforms,
                                    "torchvision.transforms.functional": tv.transforms.functional})
    pkg = types.ModuleType("k_diffusion")
    pkg.__path__ = list(spec.submodule_search_locations)
    sys.modules["k_diffusion"] = pkg
    import k_diffusion.sampling as sampling
    return sampling, importlib.metadata.version("k-diffusion")


def make_mixture():
    """Fixed, hand-picked mixture on the scale of normalised actions (|mu| <~ 1.5)."""
    pi = torch.tensor([0.5, 0.3, 0.2], dtype=torch.float32)
    mu = torch.tensor([
        [1.0, -0.5, 0.25, 0.75, -1.0, 0.5],
        [-1.25, 0.75, -0.5, -0.25, 1.0, -1.5],
        [0.25, 1.5, 1.0, -1.0, 0.0, 0.5],
    ], dtype=torch.float32)
    s = torch.tensor([0.1, 0.3, 0.05], dtype=torch.float32)
    return pi, mu, s


def mixture_denoiser(pi, mu, s, dtype=torch.float32):
    pi, mu, s = pi.to(dtype), mu.to(dtype), s.to(dtype)
    log_pi = pi.log()
    var = s * s  # [K]

    def model(x, sigma):
        """x [B, T, A] (any trailing shape, flattened per row), sigma [B] -> D(x, sigma), same shape as x."""
        b = x.shape[0]
        xf = x.reshape(b, -1).to(dtype)                              # [B, d]
        sig = sigma.to(dtype).reshape(b, 1)                          # [B, 1]
        v = var.reshape(1, K) + sig * sig                            # [B, K]   s_k^2 + sigma^2
        diff = xf.reshape(b, 1, D) - mu.reshape(1, K, D)             # [B, K, d] x - mu_k
        sq = (diff * diff).sum(-1)                                   # [B, K]
        logw = log_pi.reshape(1, K) - (D / 2) * v.log() - sq / (2 * v)
        logw = logw - logw.max(dim=1, keepdim=True).values
        w = logw.exp()
        gamma = w / w.sum(dim=1, keepdim=True)                       # [B, K]
        comp = mu.reshape(1, K, D) + (var.reshape(1, K) / v).reshape(b, K, 1) * diff  # [B, K, d]
        out = (gamma.reshape(b, K, 1) * comp).sum(1)                 # [B, d]
        return out.reshape(x.shape)

    return model


class RecordingNoise:
    """noise_sampler(sigma, sigma_next) returning pre-drawn N(0,1) [B,T,A] in call order."""

    def __init__(self, pool, step_of_call):
        self.pool, self.used, self.args, self.steps = pool, 0, [], []
        self.step_of_call = step_of_call

    def __call__(self, sigma, sigma_next):
        z = self.pool[self.used]
        self.used += 1
        self.args.append([float(torch.as_tensor(sigma)), float(torch.as_tensor(sigma_next))])
        self.steps.append(self.step_of_call())
        return z.clone()


# sampler name -> (kwargs, stochastic via noise_sampler?)
SAMPLERS = {
    "euler": ({}, False),
    "heun": ({}, False),
    "dpm_2": ({}, False),
    "lms": ({}, False),
    "dpmpp_2m": ({}, False),
    "euler_ancestral": ({"eta": 1.0, "s_noise": 1.0}, True),
    "dpm_2_ancestral": ({"eta": 1.0, "s_noise": 1.0}, True),
    "dpmpp_2s_ancestral": ({"eta": 1.0, "s_noise": 1.0}, True),
    "dpmpp_sde": ({"eta": 1.0, "s_noise": 1.0, "r": 0.5}, True),
    "dpmpp_2m_sde": ({"eta": 1.0, "s_noise": 1.0, "solver_type": "midpoint"}, True),
}


# --------------------------------------------------------------------------- replay check
# Independent re-statements of the stochastic samplers, written from the noise
# conventions in tests/fixtures/kdiff/README.md, consuming `noise` strictly in
# order. They confirm that the recorded draws and their order are what x0 needs.

def _anc(sf, st):
    su = torch.minimum(st, (st ** 2 * (sf ** 2 - st ** 2) / sf ** 2) ** 0.5)
    return (st ** 2 - su ** 2) ** 0.5, su


def replay(sampler, model, x, sigmas, noise):
    it = iter(noise)
    ones = x.new_ones([x.shape[0]])
    n = len(sigmas) - 1
    old, h_last = None, None
    for i in range(n):
        si, sn = sigmas[i], sigmas[i + 1]
        den = model(x, si * ones)
        if sampler == "euler_ancestral":
            sd, su = _anc(si, sn)
            x = x + (x - den) / si * (sd - si)
            if sn > 0:
                x = x + next(it) * su
        elif sampler == "dpm_2_ancestral":
            sd, su = _anc(si, sn)
            d = (x - den) / si
            if sd == 0:
                x = x + d * (sd - si)
            else:
                sm = si.log().lerp(sd.log(), 0.5).exp()
                x2 = x + d * (sm - si)
                d2 = (x2 - model(x2, sm * ones)) / sm
                x = x + d2 * (sd - si)
                x = x + next(it) * su
        elif sampler == "dpmpp_2s_ancestral":
            sd, su = _anc(si, sn)
            if sd == 0:
                x = x + (x - den) / si * (sd - si)
            else:
                t, tn = -si.log(), -sd.log()
                h = tn - t
                s_ = t + 0.5 * h
                x2 = ((-s_).exp() / (-t).exp()) * x - (-h * 0.5).expm1() * den
                d2 = model(x2, (-s_).exp() * ones)
                x = ((-tn).exp() / (-t).exp()) * x - (-h).expm1() * d2
            if sn > 0:
                x = x + next(it) * su
        elif sampler == "dpmpp_sde":
            if sn == 0:
                x = x + (x - den) / si * (sn - si)
            else:
                t, tn = -si.log(), -sn.log()
                h = tn - t
                s_ = t + h * 0.5
                sd, su = _anc((-t).exp(), (-s_).exp())
                sp = -sd.log()
                x2 = ((-sp).exp() / (-t).exp()) * x - (t - sp).expm1() * den
                x2 = x2 + next(it) * su                      # draw 1 of the step
                d2 = model(x2, (-s_).exp() * ones)
                sd, su = _anc((-t).exp(), (-tn).exp())
                tp = -sd.log()
                x = ((-tp).exp() / (-t).exp()) * x - (t - tp).expm1() * (0 * den + 1 * d2)
                x = x + next(it) * su                        # draw 2 of the step
        elif sampler == "dpmpp_2m_sde":
            if sn == 0:
                x = den
            else:
                t, s_ = -si.log(), -sn.log()
                h = s_ - t
                x = sn / si * (-h).exp() * x + (-2 * h).expm1().neg() * den
                if old is not None:
                    x = x + 0.5 * (-2 * h).expm1().neg() * (1 / (h_last / h)) * (den - old)
                x = x + next(it) * sn * (-2 * h).expm1().neg().sqrt()
            h_last = None if sn == 0 else h
            old = den
        else:
            raise ValueError(sampler)
    assert next(it, None) is None, "unused noise draws"
    return x


def verify(out, model):
    from safetensors.torch import load_file
    meta = json.loads((out / "cases.json").read_text())
    worst = 0.0
    for c in meta["cases"]:
        if c["n_draws"] == 0:
            continue
        t = load_file(str(out / c["file"]))
        x = replay(c["sampler"], model, t["x_init"], t["sigmas"], t["noise"])
        err = float((x - t["x0"]).abs().max())
        worst = max(worst, err)
        assert err < 1e-4, (c["name"], err)
    print(f"replay of the stochastic cases from the recorded noise: max abs diff {worst:.3g}", file=sys.stderr)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default=str(Path(__file__).resolve().parents[1] / "tests" / "fixtures" / "kdiff"))
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(1)

    sampling, kd_version = load_kdiffusion_sampling()
    pi, mu, s = make_mixture()
    model = mixture_denoiser(pi, mu, s)
    model64 = mixture_denoiser(pi, mu, s, torch.float64)

    gen = torch.Generator().manual_seed(SEED)
    x_init = torch.randn(B, T, A, generator=gen) * SIGMA_MAX

    # probe points for checking a reimplementation of the denoiser by itself
    probe_sigma = torch.tensor([10.0, 3.0, 1.0, 0.3, 0.1, 0.03, 0.01, 0.001], dtype=torch.float32)
    probe_x = torch.cat([mu[torch.arange(8) % K].reshape(8, T, A) + probe_sigma.reshape(8, 1, 1)
                         * torch.randn(8, T, A, generator=gen)], 0)
    probe_d = model(probe_x, probe_sigma)
    save_file({"pi": pi, "mu": mu, "s": s, "probe_x": probe_x.contiguous(), "probe_sigma": probe_sigma,
               "probe_denoised": probe_d.contiguous()}, str(out / "mixture.safetensors"),
              metadata={"k_diffusion_version": kd_version, "T": str(T), "A": str(A)})

    schedules = {
        "karras": lambda n: sampling.get_sigmas_karras(n, SIGMA_MIN, SIGMA_MAX, rho=RHO),
        "exponential": lambda n: sampling.get_sigmas_exponential(n, SIGMA_MIN, SIGMA_MAX),
    }
    cases = []
    for name, (kwargs, stochastic) in SAMPLERS.items():
        fn = getattr(sampling, f"sample_{name}", None)
        if fn is None:
            print(f"skip {name}: not in this k-diffusion", file=sys.stderr)
            continue
        for sched, make in schedules.items():
            for n in STEPS:
                sigmas = make(n)
                case = f"{name}_{sched}{n}"
                pool = torch.randn(4 * n, B, T, A, generator=gen)
                # count the model evaluations; the callback (called once per step, after the
                # step's first evaluation and before any noise draw) gives the step of each draw
                nfe = {"calls": 0}
                state = {"step": -1}

                def counted(x, sigma, _m=model):
                    nfe["calls"] += 1
                    return _m(x, sigma)

                def on_step(info):
                    state["step"] = int(info["i"])

                ns = RecordingNoise(pool, lambda: state["step"]) if stochastic else None
                # count draws from torch's global RNG (euler/heun/dpm_2 draw an unused eps each step)
                real_randn_like, global_draws = torch.randn_like, [0]

                def randn_like_counter(*a, **k):
                    global_draws[0] += 1
                    return real_randn_like(*a, **k)

                torch.randn_like = randn_like_counter
                try:
                    kw = dict(kwargs, disable=True, callback=on_step)
                    if stochastic:
                        kw["noise_sampler"] = ns
                    x0 = fn(counted, x_init.clone(), sigmas, **kw)
                finally:
                    torch.randn_like = real_randn_like

                tensors = {"sigmas": sigmas.to(torch.float32).contiguous(), "x_init": x_init.contiguous(),
                           "x0": x0.to(torch.float32).contiguous()}
                rec = {"name": case, "file": f"{case}.safetensors", "sampler": name, "function": f"sample_{name}",
                       "kwargs": {k: v for k, v in kwargs.items()}, "schedule": sched, "n": n,
                       "sigma_min": SIGMA_MIN, "sigma_max": SIGMA_MAX, "rho": RHO if sched == "karras" else None,
                       "model_evals": nfe["calls"], "global_randn_like_draws": global_draws[0],
                       "n_draws": 0, "draws_per_step": [0] * n}
                if stochastic:
                    tensors["noise"] = pool[:ns.used].contiguous()
                    tensors["noise_step"] = torch.tensor(ns.steps, dtype=torch.int32)
                    tensors["noise_sigmas"] = torch.tensor(ns.args, dtype=torch.float32).reshape(-1, 2)
                    per = [0] * n
                    for st in ns.steps:
                        per[st] += 1
                    rec["n_draws"], rec["draws_per_step"] = ns.used, per
                    # the same draws in a fixed per-step layout (scoreflow's `step_noise`):
                    # row i*dps + j = draw j of step i, zero rows where nothing is drawn
                    dps = max(per)
                    slot = torch.zeros(n * dps, B, T, A)
                    seen = [0] * n
                    for j, st in enumerate(ns.steps):
                        slot[st * dps + seen[st]] = pool[j]
                        seen[st] += 1
                    tensors["step_noise"] = slot.contiguous()
                    rec["step_noise_draws_per_step"] = dps
                assert torch.isfinite(x0).all(), case
                # conditioning: the same run in float64 (same draws), for choosing test tolerances
                kw64 = dict(kwargs, disable=True)
                if stochastic:
                    kw64["noise_sampler"] = RecordingNoise(pool.double(), lambda: 0)
                x0_64 = fn(model64, x_init.double(), sigmas.double(), **kw64)
                rec["x0_vs_float64_max_abs"] = float((x0.double() - x0_64).abs().max())
                save_file(tensors, str(out / rec["file"]), metadata={"k_diffusion_version": kd_version, "case": case})
                cases.append(rec)
                print(f"{case:32s} evals {nfe['calls']:3d} draws {rec['n_draws']:3d} per step {rec['draws_per_step']}"
                      f"  |x0| max {float(x0.abs().max()):.3f}  f32 vs f64 {rec['x0_vs_float64_max_abs']:.2g}",
                      file=sys.stderr)

    meta = {
        "k_diffusion_version": kd_version, "torch_version": torch.__version__, "seed": SEED,
        "B": B, "T": T, "A": A, "d": D, "K": K, "sigma_min": SIGMA_MIN, "sigma_max": SIGMA_MAX,
        "x_init": "randn(B,T,A) * sigma_max (same for every case)",
        "mixture_file": "mixture.safetensors", "cases": cases,
    }
    (out / "cases.json").write_text(json.dumps(meta, indent=1) + "\n")
    total = sum(p.stat().st_size for p in out.iterdir() if p.is_file())
    print(f"{len(cases)} cases, {total / 1024:.1f} KiB in {out}", file=sys.stderr)
    verify(out, model)


if __name__ == "__main__":
    main()
