#!/bin/bash
# Counts the shader builds lavapipe makes inside `scoreflow bench`: those of
# a 1-call run (pipelines compile at their first dispatch) and those of each
# further call, which should be 0. A later-call build means a pipeline
# llvmpipe compiles again at every bind (Mesa 22.3's uniform inlining; see
# docs/performance-log.md, "Shaders compiled at every call").
#
#   scripts/count_compiles.sh MODEL.safetensors [bench options...]
#   e.g. scripts/count_compiles.sh m.safetensors --batch 8 --sampler ddim
#
# Needs gdb and the release binary (cargo build --release). It counts calls
# of llvm::sys::getHostCPUName, which llvmpipe makes for every shader it
# builds or loads from its disk cache (2-3 per shader). Exit 1 when a later
# call builds any, 2 when gdb counted nothing.
set -euo pipefail
model=$1
shift
bin=${SCOREFLOW_BIN:-$(dirname "$0")/../target/release/scoreflow}
cmds=$(mktemp)
trap 'rm -f "$cmds"' EXIT
cat >"$cmds" <<'EOF'
set pagination off
set breakpoint pending on
break llvm::sys::getHostCPUName
commands
silent
set $n = $n + 1
continue
end
set $n = 0
run
print $n
quit
EOF
count() {
    local iters=$1
    shift
    { gdb -q -batch -x "$cmds" --args "$bin" bench "$model" --min-iters "$iters" --seconds 0 "$@" 2>&1 || true; } |
        awk '/^\$1 = /{print $3}'
}
one=$(count 1 "$@")
three=$(count 3 "$@")
# Every first call builds or loads its shaders, so 0 means gdb saw nothing.
if [ -z "$one" ] || [ -z "$three" ] || [ "$one" -eq 0 ]; then
    echo "gdb counted no shader builds (is gdb installed, can it trace, does the bench run?)" >&2
    exit 2
fi
later=$(((three - one) / 2))
echo "$(basename "$model") $*: a 1-call bench $one, each further call $later"
[ "$later" -eq 0 ]
