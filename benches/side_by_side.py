"""scoreflow and PyTorch (and ONNX Runtime, when installed) on the same
model sizes, batch sizes and settings, back to back in one run, with ratios.

    python3 benches/side_by_side.py [--models kitchen] [--batches 1,64] [--guidances 1,1.25]
                                    [--device cpu|cuda] [--onnx] [--rounds N]

scoreflow runs `target/release/scoreflow bench` (build it first with
`cargo build --release`); PyTorch runs benches/pytorch_baseline.py (eager,
upstream BESO's two-pass CFG, and the same CFG as one doubled batch, as
scoreflow runs it). Prints a markdown table and writes it, headed by the
command, date and versions, to benches/results/side_by_side_TAG.md, with the
raw JSON lines in side_by_side_TAG.jsonl (TAG: --tag, default the UTC time;
--results-dir DIR elsewhere). Earlier results are never replaced.

Both sides get the same thread count (--threads, default 2): LP_NUM_THREADS
for lavapipe, torch.set_num_threads and ONNX Runtime's intra-op threads.
--wait passive makes the peers wait passively between ops (for a loaded
host, where spinning threads collapse; on a quiet one it slows PyTorch's
batch 1 about 2.8x, so it is not the default).

With --rounds N the two sides alternate N times (scoreflow, peer, scoreflow,
peer, ...). On a shared machine the speed available to a process drifts by
2x within minutes, so one back-to-back pair can favour either side; the
table then gives each side's median over the rounds and the median, min and
max of the per-round ratios (each ratio from one scoreflow run and the peer
run right after it).
"""
import argparse, json, os, shlex, statistics, subprocess, sys, time

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)


def run_lines(cmd, env=None):
    """The JSON lines of `cmd`'s stdout; None (with its stderr shown) if it fails."""
    p = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, env=env)
    if p.returncode != 0:
        print(f"# failed (exit {p.returncode}): {' '.join(cmd)}\n{p.stderr.strip()}", file=sys.stderr)
        return None
    return [json.loads(l) for l in p.stdout.splitlines() if l.startswith("{")]


def load1():
    try:
        return float(open("/proc/loadavg").read().split()[0])
    except OSError:
        return None


def peer_name(r):
    return r["framework"] + ("" if r.get("cfg_mode") in (None, "none") else f" ({r['cfg_mode']})")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--models", default="kitchen")
    ap.add_argument("--batches", default="1,64")
    ap.add_argument("--guidances", default="1,1.25")
    ap.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    ap.add_argument("--onnx", action="store_true")
    ap.add_argument("--seconds", default="2")
    ap.add_argument("--rounds", type=int, default=1, help="alternate the two sides this many times")
    ap.add_argument("--results-dir", default=os.path.join(HERE, "results"),
                    help="where the results go (default benches/results)")
    ap.add_argument("--tag", default=time.strftime("%Y%m%dT%H%M%SZ", time.gmtime()),
                    help="names the result files (default: the UTC time)")
    ap.add_argument("--threads", type=int, default=2, help="threads for every side (default 2)")
    ap.add_argument("--wait", choices=["default", "passive"], default="default",
                    help="the peers' thread waiting (see pytorch_baseline.py --wait)")
    a = ap.parse_args()
    if a.rounds < 1 or a.threads < 1:
        ap.error("--rounds and --threads must be at least 1")
    if not a.tag.strip(".") or not all(c.isalnum() or c in "-_." for c in a.tag):
        ap.error("--tag: letters, digits, '-', '_' and '.' only")
    os.makedirs(a.results_dir, exist_ok=True)
    stem = os.path.join(a.results_dir, f"side_by_side_{a.tag}")
    base = os.path.basename(stem)
    taken = sorted(f for f in os.listdir(a.results_dir) if f.startswith((base + ".", base + "_")))
    if taken:
        ap.error(f"--tag {a.tag}: {', '.join(taken)} exist in {a.results_dir}; pick another tag")
    rows, failed = [], False
    peer_file = lambda model: f"{stem}_{a.device}_{model}.peer.jsonl"
    env = dict(os.environ, LP_NUM_THREADS=str(a.threads))
    for rnd in range(a.rounds):
        if failed:
            break
        for model in a.models.split(","):
            before = load1()
            ours = run_lines([os.path.join(ROOT, "target/release/scoreflow"), "bench", model,
                              "--batch", a.batches, "--guidance", a.guidances, "--seconds", a.seconds],
                             env)
            if ours is None:
                failed = True
                break
            for r in ours:
                r["lp_num_threads"] = a.threads
            cmd = [sys.executable, os.path.join(HERE, "pytorch_baseline.py"), "--device", a.device,
                   "--models", model, "--batches", a.batches, "--guidances", a.guidances,
                   "--min-seconds", a.seconds, "--out", peer_file(model), "--append",
                   "--threads", str(a.threads), "--wait", a.wait]
            if a.onnx:
                cmd.append("--onnx")
            peers = run_lines(cmd)
            if peers is None:
                failed = True
                break
            for r in ours + peers:
                r["round"] = rnd
                r["load1_round_start"] = before
            rows += ours + peers
    with open(stem + ".jsonl", "w") as f:
        for r in rows:
            f.write(json.dumps(r) + "\n")
    ours = {}
    for r in rows:
        if "adapter" in r:
            ours[(r["round"], r["model"], r["batch"], float(r["guidance"]))] = r
    adapter = next(iter(ours.values()))["adapter"] if ours else "?"
    peer = next((r for r in rows if "framework" in r), {})
    out = []
    say = lambda line="": (print(line), out.append(line))
    say(f"`python3 benches/side_by_side.py {shlex.join(sys.argv[1:])}`")
    say()
    say(f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}; adapter: {adapter}; rounds: {a.rounds}"
        f"{' (stopped early: a run failed)' if failed else ''}; "
        f"threads: {a.threads}; peer wait: {peer.get('wait', a.wait)}; torch {peer.get('torch_version', '?')}; "
        f"onnxruntime {next((r['onnxruntime_version'] for r in rows if 'onnxruntime_version' in r), '-')}; "
        f"raw lines: {os.path.basename(stem)}.jsonl")
    say()
    # (model, batch, guidance, peer) -> [(peer median, our median)] over rounds
    pairs = {}
    for r in rows:
        if "framework" not in r:
            continue
        key = (r["model"], r["batch"], float(r["guidance"]))
        s = ours.get((r["round"],) + key)
        if s is not None:
            pairs.setdefault(key + (peer_name(r),), []).append((r["median_s"], s["median_s"], s["batch"]))
    say("| model | batch | guidance | peer | peer median s | scoreflow median s | speed-up"
        + (" (median of rounds) | min | max" if a.rounds > 1 else "")
        + " | peer actions/s | scoreflow actions/s |")
    say("|---|---|---|---|---|---|---|" + ("---|---|" if a.rounds > 1 else "") + "---|---|")
    for (model, batch, g, peer), ps in pairs.items():
        pm = statistics.median(p for p, _, _ in ps)
        sm = statistics.median(s for _, s, _ in ps)
        ratios = [p / s for p, s, _ in ps]
        extra = f" | {min(ratios):.2f}x | {max(ratios):.2f}x" if a.rounds > 1 else ""
        say(f"| {model} | {batch} | {g:g} | {peer} | {pm:.4f} | {sm:.4f} | "
            f"{statistics.median(ratios):.2f}x{extra} | {batch / pm:.1f} | {batch / sm:.1f} |")
    with open(stem + ".md", "w") as f:
        f.write("\n".join(out) + "\n")
    if failed:
        sys.exit(1)


if __name__ == "__main__":
    main()
