#!/usr/bin/env bash
# Packs what scripts/gpu_check.sh needs on a GPU machine that has no Rust
# toolchain, no network and no ../shared: the release binary, the test and
# bench executables that exercise the GPU path, the fixtures, and the
# Vulkan loader packages. Run here, from the repository root:
#
#     bash scripts/gpu_kit.sh          # writes .gpu/kit.tar.xz and .gl/*.deb
#
# then, on the device tool: run(command="bash scripts/gpu_check.sh",
# carry=[".gpu", ".gl"], timeout_s=540). Both folders are git-ignored.
set -euo pipefail
cd "$(dirname "$0")/.."
root=$PWD
stage=$(mktemp -d)
trap 'rm -rf "$stage"' EXIT
mkdir -p "$stage/bin" .gl
# .gpu holds the archive alone: it is what travels to the device.
rm -rf .gpu && mkdir -p .gpu

# Test and bench executables by name (cargo prints their paths as JSON).
tests="beso_parity cd_parity cd_dit_parity cd_chiunet_parity cd_pearce_parity dd_parity reference engine attention layernorm"
benches="gemm kernels end_to_end"
cargo build --release --bin scoreflow
# stdout is cargo's JSON; stderr (progress, compile errors) stays visible.
json=$(cargo test --release --no-run --message-format=json && cargo bench --no-run --message-format=json)
for name in $tests $benches; do
    exe=$(printf '%s\n' "$json" | python3 -c '
import json, sys
name = sys.argv[1]
for line in sys.stdin:
    try:
        m = json.loads(line)
    except ValueError:
        continue
    t = m.get("target") or {}
    if m.get("executable") and t.get("name") == name and t.get("kind") in (["test"], ["bench"]):
        print(m["executable"])
' "$name" | tail -1)
    [ -n "$exe" ] || { echo "no executable for $name" >&2; exit 1; }
    cp "$exe" "$stage/bin/$name"
done
cp target/release/scoreflow "$stage/bin/scoreflow"
strip "$stage"/bin/*
cp -r "$root/../shared/fixtures" "$stage/fixtures"
git rev-parse HEAD > "$stage/commit"
tar -C "$stage" -cJf .gpu/kit.tar.xz bin fixtures commit

# The Vulkan loader (the GPU image has the NVIDIA driver but may lack it).
(cd .gl && rm -f ./*.deb && apt-get download libvulkan1 >/dev/null 2>&1) ||
    echo "warning: could not download libvulkan1 into .gl" >&2
du -sh .gpu .gl
echo "kit for $(cat "$stage/commit")"
