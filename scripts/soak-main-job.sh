#!/usr/bin/env bash
# Runs the README's main job N times and prints completed/N with every stop cause.
#
#   scripts/soak-main-job.sh N [stack file] [-- extra supervisor args]
#
# Each run gets its own run directory under ${SOAK_DIR:-target/soak}/run-<i>; a run
# counts as completed when `supervisor run` exits 0 (the field covered the course and
# the drives stopped, no safe stop other than the job's own end). To measure under load,
# start the load yourself (e.g. `stress-ng --cpu 1 &` or a parallel `cargo build`).
set -euo pipefail
cd "$(dirname "$0")/.."

n=${1:?usage: $0 N [stack file] [-- supervisor args]}
shift
stack=configs/stack-irrigator.toml
if [[ $# -gt 0 && $1 != "--" ]]; then
    stack=$1
    shift
fi
[[ ${1:-} == "--" ]] && shift
if ! [[ $n =~ ^[1-9][0-9]*$ ]]; then
    echo "error: N must be a positive integer, got '$n'" >&2
    exit 2
fi
sup=target/release/supervisor
[[ -x $sup ]] || cargo build --release --bins
root=${SOAK_DIR:-target/soak}
mkdir -p "$root"

completed=0
declare -a causes=()
for i in $(seq 1 "$n"); do
    dir="$root/run-$i"
    rm -rf "$dir"
    start=$(date +%s)
    if "$sup" run "$stack" --run-dir "$dir" --quiet "$@" >"$root/run-$i.out" 2>&1; then
        rc=0
    else
        rc=$?
    fi
    secs=$(($(date +%s) - start))
    # every safe stop of the run, from the report's safety events (the job's own end
    # is "safe stop: job done")
    stops=$(grep -E '^ +[0-9.]+ s  safe stop: ' "$root/run-$i.out" | sed -E 's/^ +([0-9.]+) s  safe stop: /\1 s: /' |
        grep -v ': job done' | paste -sd ';' - || true)
    if [[ $rc -eq 0 ]]; then
        completed=$((completed + 1))
        echo "run $i/$n: completed in ${secs} s${stops:+ (stops: $stops)}"
    else
        last=$(grep -E '^error:' "$root/run-$i.out" | tail -1 || true)
        echo "run $i/$n: NOT completed (exit $rc, ${secs} s): ${stops:-no safe stop recorded}${last:+; $last}"
        causes+=("run $i: ${stops:-exit $rc}")
    fi
done
echo "completed $completed/$n"
for c in "${causes[@]}"; do
    echo "  $c"
done
[[ $completed -eq $n ]]
