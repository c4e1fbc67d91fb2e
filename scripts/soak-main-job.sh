#!/usr/bin/env bash
# Runs the README's main job N times and prints completed/N with every stop cause.
#
#   scripts/soak-main-job.sh N [stack file] [-- extra supervisor args]
#
# Each run gets its own run directory under ${SOAK_DIR:-target/soak}/run-<i>; a run
# counts as completed only when it truly completed: `supervisor run` exits 0 AND its
# report says `outcome: completed` (the kernel ended the job on its course, the field
# exited 0 by itself and its true x agrees with the kernel's within the field's stated
# tolerance; docs/supervisor.md, "Run outcomes"). Anything else is listed with the
# report's outcome line (e.g. `field exited early (signal 15, SIGTERM) at 0.41 of 40 m`)
# and its safe stops. To measure under load, start the load yourself (e.g.
# `stress-ng --cpu 1 &` or a parallel `cargo build`).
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
    # every safe stop of the run, from the report's safety events
    # (`<t> s  <UTC>  safe stop: <cause>`; the job's own end is "safe stop: job done")
    stops=$(grep -E '^ +[0-9.]+ s  [0-9T:.Z-]+  safe stop: ' "$root/run-$i.out" |
        sed -E 's/^ +([0-9.]+) s  [0-9T:.Z-]+  safe stop: /\1 s: /' |
        grep -v ': job done' | paste -sd ';' - || true)
    outcome=$(grep -E '^outcome: ' "$root/run-$i.out" | tail -1 || true)
    if [[ $rc -eq 0 && $outcome == "outcome: completed"* ]]; then
        completed=$((completed + 1))
        echo "run $i/$n: completed in ${secs} s${stops:+ (stops: $stops)}"
    else
        last=$(grep -E '^error:' "$root/run-$i.out" | tail -1 || true)
        echo "run $i/$n: NOT completed (exit $rc, ${secs} s): ${outcome:-no outcome line}; stops: ${stops:-none}${last:+; $last}"
        causes+=("run $i: ${outcome:-exit $rc}${stops:+ (stops: $stops)}")
    fi
done
echo "completed $completed/$n"
for c in "${causes[@]}"; do
    echo "  $c"
done
[[ $completed -eq $n ]]
