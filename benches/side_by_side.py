"""scoreflow and PyTorch (and ONNX Runtime, when installed) on the same
model sizes, batch sizes and settings, back to back in one run, with ratios.

    python3 benches/side_by_side.py [--models kitchen] [--batches 1,64] [--guidances 1,1.25] [--device cpu|cuda]

scoreflow runs `target/release/scoreflow bench` (build it first with
`cargo build --release`); PyTorch runs benches/pytorch_baseline.py (eager,
upstream BESO's two-pass CFG). Prints a markdown table; the raw JSON lines
go to benches/results/side_by_side.jsonl.
"""
import argparse, json, os, subprocess, sys

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)


def run_lines(cmd):
    out = subprocess.run(cmd, cwd=ROOT, check=True, capture_output=True, text=True).stdout
    return [json.loads(l) for l in out.splitlines() if l.startswith("{")]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--models", default="kitchen")
    ap.add_argument("--batches", default="1,64")
    ap.add_argument("--guidances", default="1,1.25")
    ap.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    ap.add_argument("--onnx", action="store_true")
    ap.add_argument("--seconds", default="2")
    a = ap.parse_args()
    rows = []
    for model in a.models.split(","):
        rows += run_lines([os.path.join(ROOT, "target/release/scoreflow"), "bench", model,
                           "--batch", a.batches, "--guidance", a.guidances, "--seconds", a.seconds])
        cmd = [sys.executable, os.path.join(HERE, "pytorch_baseline.py"), "--device", a.device,
               "--models", model, "--batches", a.batches, "--guidances", a.guidances,
               "--min-seconds", a.seconds,
               "--out", os.path.join(HERE, "results", f"side_by_side_{a.device}_{model}.peer.jsonl")]
        if a.onnx:
            cmd.append("--onnx")
        rows += run_lines(cmd)
    os.makedirs(os.path.join(HERE, "results"), exist_ok=True)
    with open(os.path.join(HERE, "results", "side_by_side.jsonl"), "w") as f:
        for r in rows:
            f.write(json.dumps(r) + "\n")
    ours = {(r["model"], r["batch"], float(r["guidance"])): r for r in rows if "adapter" in r}
    print(f"adapter: {next(iter(ours.values()))['adapter'] if ours else '?'}\n")
    print("| model | batch | guidance | peer | peer median s | scoreflow median s | speed-up | peer actions/s | scoreflow actions/s |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        if "framework" not in r:
            continue
        key = (r["model"], r["batch"], float(r["guidance"]))
        if key not in ours:
            continue
        s = ours[key]
        peer = r["framework"] + ("" if r.get("cfg_mode") in (None, "none") else f" ({r['cfg_mode']})")
        print(f"| {key[0]} | {key[1]} | {key[2]:g} | {peer} | {r['median_s']:.4f} | {s['median_s']:.4f} | "
              f"{r['median_s'] / s['median_s']:.2f}x | {r['actions_per_s']:.1f} | {s['actions_per_s']:.1f} |")


if __name__ == "__main__":
    main()
