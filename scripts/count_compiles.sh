#!/bin/bash
# Counts the shaders llvmpipe builds inside `scoreflow bench`: in a run of 1
# timed call and in one of 3, which must be equal (no shader built again on
# a repeated call). A difference means a pipeline llvmpipe compiles again at
# every bind (Mesa 22.3's uniform inlining; docs/performance-log.md,
# "Shaders compiled at every call").
#
#   scripts/count_compiles.sh MODEL.safetensors [bench options...]
#   e.g. scripts/count_compiles.sh m.safetensors --batch 8 --sampler ddim
#
# Needs gdb and the release binary (cargo build --release; SCOREFLOW_BIN
# overrides). It counts hits of a breakpoint on llvm::sys::getHostCPUName,
# which llvmpipe calls 2-3 times for every shader it compiles or loads from
# its disk cache. The adapter is llvmpipe unless SCOREFLOW_ADAPTER says
# otherwise. Exit 0: equal; 1: a later call built shaders; 2: gdb counted
# nothing (no gdb, no ptrace, or not llvmpipe); 3: the bench failed; 64:
# usage.
set -uo pipefail
if [ $# -lt 1 ]; then
    echo "usage: $0 MODEL.safetensors [bench options...]" >&2
    exit 64
fi
model=$1
shift
bin=${SCOREFLOW_BIN:-$(dirname "$0")/../target/release/scoreflow}
export SCOREFLOW_ADAPTER=${SCOREFLOW_ADAPTER:-llvmpipe}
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
print $_exitcode
print $n
quit
EOF
# Prints the hit count; fails (3) unless the bench exited 0.
count() {
    local iters=$1 out
    shift
    out=$(gdb -q -batch -x "$cmds" --args "$bin" bench "$model" --min-iters "$iters" --seconds 0 "$@" 2>&1)
    if ! grep -q '^\$1 = 0$' <<<"$out"; then
        if grep -q '^\$1 = ' <<<"$out"; then
            echo "the bench failed:" >&2
            grep -v '^\$[0-9]* = ' <<<"$out" | tail -5 >&2
            return 3
        fi
        echo "gdb ran no bench: $(tail -3 <<<"$out")" >&2
        return 2
    fi
    awk '/^\$2 = /{print $3}' <<<"$out"
}
one=$(count 1 "$@") || exit $?
three=$(count 3 "$@") || exit $?
if [ -z "$one" ] || [ "$one" -eq 0 ]; then
    echo "gdb counted no shader builds (is gdb allowed to trace, is the adapter llvmpipe?)" >&2
    exit 2
fi
echo "$(basename "$model") $*: breakpoint hits with 1 timed call $one, with 3 $three"
[ "$three" -eq "$one" ]
