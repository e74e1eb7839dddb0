#!/usr/bin/env python3
"""PyTorch eager baseline for BESO inference, to set scoreflow's numbers against.

Times what upstream BESO runs per control step: DDIM, 3 steps on the
exponential schedule (sigma 0.005 .. 1, then the appended 0), the Karras
preconditioner around DiffusionGPT, full history window (t = T), random
weights at the published kitchen and block-push sizes, float32, under
torch.inference_mode().

Guidance: 1.0 is one network pass per step. 1.25 is classifier-free guidance,
timed two ways:
  two_pass       upstream's ClassifierFreeSampleModel: an unconditional and a
                 conditional forward per step, one after the other (B rows each);
  doubled_batch  both halves as one forward of 2B rows (goals zeroed in the
                 first half), split and combined afterwards.
Guidance 1.0 is reported with cfg_mode "none".

The model code is weights/demo/beso.py (imported read-only), which has
upstream's module tree and forward.

Output: one JSON object per line, on stdout and into --out (default
benches/results/pytorch_cpu.jsonl, or pytorch_cuda.jsonl for --device cuda).
Fields: framework, model, batch, guidance, cfg_mode, median_s, p99_s, min_s,
actions_per_s (= batch / median_s: one action per environment per sample
call), threads, torch_version, wait (default, passive, or the inherited
OMP_WAIT_POLICY) and omp_wait_policy, plus reps, net_passes_per_call
(forwards per call) and rows_per_pass, device,
loadavg_1m before and after the measurement, the host's cpu count, and
cpu_s_median (process CPU seconds per call, all threads: less sensitive to
other load on the host than wall time).

  python3 benches/pytorch_baseline.py                      # CPU, 2 threads
  python3 benches/pytorch_baseline.py --device cuda        # GPU (synchronised)
  python3 benches/pytorch_baseline.py --onnx               # also ONNX Runtime CPU
  python3 benches/pytorch_baseline.py --onnx-only          # only ONNX Runtime -> onnxruntime_cpu.jsonl
  python3 benches/pytorch_baseline.py --batches 1,8 --models kitchen --quick
"""

import argparse
import json
import math
import os
import platform
import statistics
import sys
import time
from pathlib import Path

# --wait passive: on a loaded host (more runnable threads than cores) OpenMP's
# spin-waiting barrier makes 2 threads 10-40x slower than 1 (a descheduled
# thread stalls the other at every barrier); passive waiting avoids that, but
# on a quiet host it makes batch 1 about 2.8x slower (12.7 against 35.5 ms for
# kitchen, 2026-12-14). The default is each framework's own setting, what a
# user gets. Read before torch loads, as OpenMP reads it once.
_pre = argparse.ArgumentParser(add_help=False, allow_abbrev=False)
_pre.add_argument("--wait", choices=["default", "passive"], default="default",
                  help="thread waiting between ops: the frameworks' own (default), or passive "
                       "(OMP_WAIT_POLICY=PASSIVE, no ORT spinning) for a loaded host")
WAIT = _pre.parse_known_args()[0].wait
if WAIT == "passive":
    os.environ["OMP_WAIT_POLICY"] = "PASSIVE"
elif "OMP_WAIT_POLICY" in os.environ:
    # Not the frameworks' own then: say so in every line.
    WAIT = f"env OMP_WAIT_POLICY={os.environ['OMP_WAIT_POLICY']}"

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "weights" / "demo"))
sys.dont_write_bytecode = True  # leave no __pycache__ in weights/demo (not ours)
import beso  # noqa: E402  (the DiffusionGPT / GCDenoiser of weights/demo, read-only)

SIZES = {
    # S, A, D, layers, heads, T, G  (/work/shared/docs/beso.md section 0)
    "kitchen": dict(state_dim=30, action_dim=9, embed_dim=360, n_layers=6, n_heads=6, obs_seq_len=4, goal_seq_len=2),
    "block_push": dict(state_dim=10, action_dim=2, embed_dim=240, n_layers=4, n_heads=12, obs_seq_len=5, goal_seq_len=1),
}
SIGMA_MIN, SIGMA_MAX, STEPS = 0.005, 1.0, 3


def build(name, device, seed=0):
    torch.manual_seed(seed)
    cfg = SIZES[name]
    inner = beso.DiffusionGPT(cfg["state_dim"], cfg["action_dim"], cfg["embed_dim"], cfg["n_layers"],
                              cfg["n_heads"], cfg["goal_seq_len"], cfg["obs_seq_len"])
    model = beso.GCDenoiser(inner, sigma_data=0.5).eval().to(device)
    return model, cfg


def sample_ddim(model, states, x, goals, sigmas, guidance, cfg_mode):
    """Upstream gc_sampling.sample_ddim around the CFG wrapper (one of three ways)."""
    b = x.shape[0]
    s_in = x.new_ones([b])
    if cfg_mode == "doubled_batch":
        states2 = torch.cat([states, states], 0)
        goals2 = torch.cat([torch.zeros_like(goals), goals], 0)
    for i in range(len(sigmas) - 1):
        sigma = sigmas[i] * s_in
        if cfg_mode == "doubled_batch":
            d = model(states2, torch.cat([x, x], 0), goals2, torch.cat([sigma, sigma], 0))
            d_u, d_c = d[:b], d[b:]
            denoised = d_u + guidance * (d_c - d_u)
        else:  # "none" (guidance 1: one pass) or "two_pass" (upstream ClassifierFreeSampleModel)
            denoised = beso.cfg_denoise(model, states, x, goals, sigma, guidance)
        t, t_next = -sigmas[i].log(), -sigmas[i + 1].log()
        h = t_next - t
        x = ((-t_next).exp() / (-t).exp()) * x - (-h).expm1() * denoised
    return x


def passes(batch, guidance, cfg_mode):
    """Network forwards per call and rows per forward (a doubled batch is one forward of 2B rows;
    guidance 0 is one unconditional pass)."""
    two = cfg_mode == "two_pass" and guidance != 0
    return dict(net_passes_per_call=STEPS * (2 if two else 1),
                rows_per_pass=batch * (2 if cfg_mode == "doubled_batch" else 1))


def loadavg():
    try:
        return round(os.getloadavg()[0], 2)
    except OSError:
        return None


def time_calls(fn, sync, min_reps, min_seconds, max_reps, warmup):
    for _ in range(warmup):
        fn()
    sync()
    times, cpu = [], []
    t_start = time.perf_counter()
    while True:
        c0, t0 = time.process_time(), time.perf_counter()
        fn()
        sync()
        times.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
        total = time.perf_counter() - t_start
        if len(times) >= max_reps or (len(times) >= min_reps and total >= min_seconds):
            break
    time_calls.last_cpu = cpu
    return times


def p99(times):
    s = sorted(times)
    # nearest-rank p99: with few reps this is the maximum
    return s[min(len(s) - 1, math.ceil(0.99 * len(s)) - 1)]


def make_inputs(cfg, batch, device, seed=1):
    g = torch.Generator().manual_seed(seed + batch)
    t, gl, s, a = cfg["obs_seq_len"], cfg["goal_seq_len"], cfg["state_dim"], cfg["action_dim"]
    states = torch.randn(batch, t, s, generator=g).to(device)
    goals = torch.randn(batch, gl, s, generator=g).to(device)
    x = (torch.randn(batch, t, a, generator=g) * SIGMA_MAX).to(device)
    return states, goals, x


# --------------------------------------------------------------------------- ONNX Runtime (optional)

class _OnnxWrap(torch.nn.Module):
    """One conditional GCDenoiser forward with goals as an input (uncond = zero goals)."""

    def __init__(self, model):
        super().__init__()
        self.model = model

    def forward(self, states, x, goals, sigma):
        return self.model(states, x, goals, sigma)


def onnx_session(model, cfg, path, threads):
    import onnxruntime as ort
    states, goals, x = make_inputs(cfg, 2, "cpu")
    sigma = torch.ones(2)
    kw = dict(input_names=["states", "x", "goals", "sigma"], output_names=["denoised"],
              dynamic_axes={k: {0: "b"} for k in ["states", "x", "goals", "sigma", "denoised"]},
              opset_version=17)
    try:
        torch.onnx.export(_OnnxWrap(model), (states, x, goals, sigma), str(path), dynamo=False, **kw)
    except TypeError:
        torch.onnx.export(_OnnxWrap(model), (states, x, goals, sigma), str(path), **kw)
    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    if WAIT != "default":
        # no spin-waiting between ops, as OMP_WAIT_POLICY=PASSIVE for torch
        so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    sess = ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
    # check against eager
    with torch.inference_mode():
        ref = model(states, x, goals, sigma).numpy()
    out = sess.run(None, {"states": states.numpy(), "x": x.numpy(), "goals": goals.numpy(), "sigma": sigma.numpy()})[0]
    err = float(abs(out - ref).max())
    return sess, err, ort.__version__


def onnx_sample(sess, states, x, goals, sigmas_np, guidance, cfg_mode):
    """The DDIM loop in numpy around ONNX Runtime forwards (host scalars as upstream computes them)."""
    import numpy as np
    b = x.shape[0]
    if cfg_mode == "doubled_batch":
        states2 = np.concatenate([states, states], 0)
        goals2 = np.concatenate([np.zeros_like(goals), goals], 0)
    zeros = np.zeros_like(goals)
    for i in range(len(sigmas_np) - 1):
        sig = np.full([b], sigmas_np[i], np.float32)
        run = lambda st, xx, gg, ss: sess.run(None, {"states": st, "x": xx, "goals": gg, "sigma": ss})[0]
        if cfg_mode == "doubled_batch":
            d = run(states2, np.concatenate([x, x], 0), goals2, np.concatenate([sig, sig], 0))
            denoised = d[:b] + np.float32(guidance) * (d[b:] - d[:b])
        elif guidance == 1:
            denoised = run(states, x, goals, sig)
        else:
            d_u = run(states, x, zeros, sig)
            d_c = run(states, x, goals, sig)
            denoised = d_u + np.float32(guidance) * (d_c - d_u)
        s, s_next = torch.tensor(sigmas_np[i]), torch.tensor(sigmas_np[i + 1])
        t, t_next = -s.log(), -s_next.log()
        h = t_next - t
        ratio = float((-t_next).exp() / (-t).exp())
        em1 = float((-h).expm1())
        x = (np.float32(ratio) * x - np.float32(em1) * denoised).astype(np.float32)
    return x


# --------------------------------------------------------------------------- markdown table

def table(paths):
    rows = [json.loads(l) for p in paths for l in open(p) if l.strip()]
    out = ["| framework | model | batch | guidance | cfg_mode | median_s | p99_s | min_s | actions_per_s | reps | load 1m |",
           "|---|---|---:|---:|---|---:|---:|---:|---:|---:|---|"]
    for r in rows:
        out.append(f"| {r['framework']} | {r['model']} | {r['batch']} | {r['guidance']:g} | {r['cfg_mode']} | "
                   f"{r['median_s']:.4g} | {r['p99_s']:.4g} | {r.get('min_s', float('nan')):.4g} | "
                   f"{r['actions_per_s']:.4g} | {r['reps']} | {r['loadavg_1m_before']}-{r['loadavg_1m_after']} |")
    return "\n".join(out) + "\n"


# --------------------------------------------------------------------------- main

def main():
    # --wait comes from _pre, the parser that read it before torch loaded.
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter,
                                 allow_abbrev=False, parents=[_pre])
    ap.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    ap.add_argument("--threads", type=int, default=2, help="torch.set_num_threads while timing (CPU)")
    ap.add_argument("--models", default="kitchen,block_push")
    ap.add_argument("--batches", default="1,8,64,256,1024")
    ap.add_argument("--guidances", default="1,1.25")
    ap.add_argument("--min-reps", type=int, default=5)
    ap.add_argument("--min-seconds", type=float, default=2.0)
    ap.add_argument("--max-reps", type=int, default=200)
    ap.add_argument("--warmup", type=int, default=2, help="warm-up calls (1 for batch >= 256)")
    ap.add_argument("--onnx", action="store_true", help="also time ONNX Runtime CPU (needs onnxruntime, onnx)")
    ap.add_argument("--onnx-only", action="store_true", help="time ONNX Runtime CPU only (implies --onnx)")
    ap.add_argument("--quick", action="store_true", help="min 3 reps, 0.5 s: a smoke run")
    ap.add_argument("--out", default=None)
    ap.add_argument("--append", action="store_true")
    ap.add_argument("--table", nargs="+", metavar="JSONL", help="print a markdown table of result files and exit")
    args = ap.parse_args()
    try:
        batches = [int(b) for b in args.batches.split(",")]
        guidances = [float(g) for g in args.guidances.split(",")]
    except ValueError as e:
        ap.error(f"--batches/--guidances: {e}")
    if any(b < 1 for b in batches):
        ap.error(f"--batches {args.batches}: expected batch sizes of 1 or more")
    unknown = [m for m in args.models.split(",") if m not in SIZES]
    if unknown:
        ap.error(f"--models: unknown {', '.join(unknown)}; expected some of {', '.join(SIZES)}")
    if args.threads < 1 or args.min_reps < 1 or args.max_reps < args.min_reps or args.warmup < 0:
        ap.error("expected --threads >= 1, 1 <= --min-reps <= --max-reps and --warmup >= 0")
    if args.table:
        print(table(args.table), end="")
        return
    if args.onnx_only:
        args.onnx = True
    if args.quick:
        # A smoke run: fewer calls, unless asked for more.
        args.min_reps, args.min_seconds, args.warmup = min(args.min_reps, 3), min(args.min_seconds, 0.5), min(args.warmup, 1)

    device = torch.device(args.device)
    if device.type == "cuda":
        assert torch.cuda.is_available(), "--device cuda but torch.cuda.is_available() is False"
        torch.backends.cuda.matmul.allow_tf32 = False
        torch.backends.cudnn.allow_tf32 = False
        sync = torch.cuda.synchronize
        framework = "pytorch-cuda"
        dev_name = torch.cuda.get_device_name(0)
    else:
        sync = lambda: None
        framework = "pytorch-cpu"
        dev_name = platform.processor() or platform.machine()
    threads_before = torch.get_num_threads()
    torch.set_num_threads(args.threads)

    default_name = "onnxruntime_cpu.jsonl" if args.onnx_only else f"pytorch_{device.type}.jsonl"
    out = Path(args.out) if args.out else ROOT / "benches" / "results" / default_name
    out.parent.mkdir(parents=True, exist_ok=True)
    fh = open(out, "a" if args.append else "w")

    def emit(rec):
        line = json.dumps(rec)
        print(line, flush=True)
        fh.write(line + "\n")
        fh.flush()

    sigmas = beso.exponential_sigmas(STEPS, SIGMA_MIN, SIGMA_MAX)
    common = dict(wait=WAIT, threads=torch.get_num_threads(), torch_version=torch.__version__, device=dev_name,
                  cpu_count=os.cpu_count(), steps=STEPS, sampler="ddim", schedule="exponential",
                  sigma_min=SIGMA_MIN, sigma_max=SIGMA_MAX,
                  omp_wait_policy=os.environ.get("OMP_WAIT_POLICY"))

    for name in args.models.split(","):
        model, cfg = build(name, device)
        sig_dev = sigmas.to(device)
        # correctness: doubled batch == two passes (to float rounding)
        with torch.inference_mode():
            st, go, x = make_inputs(cfg, 4, device)
            a = sample_ddim(model, st, x, go, sig_dev, 1.25, "two_pass")
            b = sample_ddim(model, st, x, go, sig_dev, 1.25, "doubled_batch")
            check = float((a - b).abs().max())
        print(f"# {name}: |two_pass - doubled_batch| max = {check:.3g}", file=sys.stderr)
        modes = []
        for g in guidances:
            modes += [(g, "none")] if g == 1 else [(g, "two_pass"), (g, "doubled_batch")]
        for batch in ([] if args.onnx_only else batches):
            st, go, x = make_inputs(cfg, batch, device)
            for g, mode in modes:
                with torch.inference_mode():
                    # As a scoreflow call: the inputs go to the device, the
                    # initial noise is drawn there, the result comes back.
                    host = (st.cpu(), go.cpu())

                    def fn():
                        s_d, g_d = (t.to(device) for t in host)
                        x0 = torch.randn(x.shape, device=device) * SIGMA_MAX
                        return sample_ddim(model, s_d, x0, g_d, sig_dev, g, mode).cpu()
                    la0 = loadavg()
                    times = time_calls(fn, sync, args.min_reps, args.min_seconds, args.max_reps,
                                       args.warmup if batch < 256 else min(args.warmup, 1))
                    la1 = loadavg()
                med = statistics.median(times)
                emit(dict(framework=framework, model=name, batch=batch, guidance=g, cfg_mode=mode,
                          median_s=med, p99_s=p99(times), actions_per_s=batch / med, min_s=min(times),
                          cpu_s_median=statistics.median(time_calls.last_cpu), reps=len(times),
                          **passes(batch, g, mode),
                          loadavg_1m_before=la0, loadavg_1m_after=la1, check_cfg_max_abs=check, **common))

        if args.onnx and device.type == "cpu":
            try:
                import numpy as np
                import tempfile
                path = Path(tempfile.gettempdir()) / f"scoreflow_beso_{name}.onnx"
                sess, err, ort_version = onnx_session(model, cfg, path, args.threads)
                print(f"# {name}: onnx vs eager one forward max abs err {err:.3g}", file=sys.stderr)
            except Exception as e:  # optional: skip when it does not install or export
                print(f"# onnxruntime skipped: {type(e).__name__}: {e}", file=sys.stderr)
                continue
            sig_np = sigmas.numpy()
            for batch in batches:
                st, go, x = (t.cpu().numpy() for t in make_inputs(cfg, batch, "cpu"))
                for g, mode in modes:
                    # The initial noise is drawn per call, as for eager and scoreflow.
                    fn = lambda: onnx_sample(sess, st, (np.random.standard_normal(x.shape) * SIGMA_MAX)
                                             .astype(np.float32), go, sig_np, g, mode)
                    la0 = loadavg()
                    times = time_calls(fn, lambda: None, args.min_reps, args.min_seconds, args.max_reps,
                                       args.warmup if batch < 256 else min(args.warmup, 1))
                    la1 = loadavg()
                    med = statistics.median(times)
                    emit(dict(framework="onnxruntime-cpu", model=name, batch=batch, guidance=g, cfg_mode=mode,
                              median_s=med, p99_s=p99(times), actions_per_s=batch / med, min_s=min(times),
                          cpu_s_median=statistics.median(time_calls.last_cpu), reps=len(times),
                              **passes(batch, g, mode),
                              loadavg_1m_before=la0, loadavg_1m_after=la1, onnxruntime_version=ort_version,
                              onnx_vs_eager_max_abs=err, **{**common, "torch_version": torch.__version__}))

    torch.set_num_threads(threads_before)
    fh.close()
    print(f"# wrote {out}", file=sys.stderr)


if __name__ == "__main__":
    main()
