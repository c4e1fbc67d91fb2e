#!/usr/bin/env bash
# Wake-up lateness of fieldctl-kernel beside cyclictest (Debian package rt-tests), same
# priority, period and pinning, run one after the other in the same session.
#
#   scripts/kernel-vs-cyclictest.sh [SECONDS] [PRIORITY] [CPU] [RATES...]
#
# Needs a release build (cargo build --release -p fieldctl-kernel --bin fieldctl-kernel) and
# the right to use SCHED_FIFO and mlockall (root or CAP_SYS_NICE + RLIMIT_MEMLOCK).
# The kernel runs with no bridges or supervisor: it stays SafeStopped but still drains,
# decides and publishes every port each cycle. Prints a markdown table.
set -euo pipefail
cd "$(dirname "$0")/.."
secs=${1:-30}
prio=${2:-80}
cpu=${3:-1}
shift $(( $# < 3 ? $# : 3 )) || true
rates=("$@")
[ ${#rates[@]} -eq 0 ] && rates=(100 1000)
bin=${KERNEL_BIN:-target/release/fieldctl-kernel}
command -v cyclictest >/dev/null || { echo "cyclictest not found (apt install rt-tests)" >&2; exit 1; }
[ -x "$bin" ] || { echo "$bin not built" >&2; exit 1; }
fieldctl=${FIELDCTL_BIN:-$(dirname "$bin")/fieldctl}
[ -x "$fieldctl" ] || { echo "$fieldctl not built (cargo build --release -p supervisor --bin fieldctl)" >&2; exit 1; }
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT

echo "| run | rate | samples | p50 us | p99 us | p99.9 us | max us | overruns | missed periods | step p50 / p99 / max us | allocs/cycle | RSS KiB |"
echo "|---|---|---|---|---|---|---|---|---|---|---|---|"
for rate in "${rates[@]}"; do
    inst="lat-$$-$rate"
    sed -e "s/^instance = .*/instance = \"$inst\"/" \
        -e "s/^loop_rate_hz = .*/loop_rate_hz = $rate/" \
        -e "s/^sched_fifo_priority = .*/sched_fifo_priority = $prio/" \
        -e "s/^sched_fifo_policy = .*/sched_fifo_policy = \"strict\"/" \
        -e "s/^mlockall_policy = .*/mlockall_policy = \"strict\"/" \
        -e "s/^cpu = .*/cpu = $cpu/" \
        -e "s/^cpu_policy = .*/cpu_policy = \"strict\"/" \
        -e "s/^snapshot_period_ms = .*/snapshot_period_ms = 5000/" \
        configs/kernel-irrigator.toml > "$tmp/k.toml"
    # the kernel seals and verifies every sample with a run key: hand it one as the
    # supervisor would (fieldctl with-key execs the kernel, so $! is the kernel)
    FIELDCTL_RUNTIME_DIR="$tmp" RUST_LOG=info "$fieldctl" with-key -- "$bin" --config "$tmp/k.toml" --hist-dir "$tmp" \
        2> "$tmp/k.err" &
    pid=$!
    sleep "$secs"
    kill -TERM "$pid"
    wait "$pid"
    h="$tmp/kernel.hgrm"
    wl=$(grep '^# WakeLateness ' "$h")
    sc=$(grep '^# StepCompute ' "$h")
    hdr=$(grep '^# period_ns' "$h")
    over=$(sed -E 's/.*overruns: ([0-9]+);.*/\1/' <<<"$hdr")
    missed=$(sed -E 's/.*missed_periods: ([0-9]+);.*/\1/' <<<"$hdr")
    allocs=$(sed -E 's/.*loop_allocations: ([0-9]+) over ([0-9]+) .*/\1 \2/' <<<"$hdr")
    apc=$(awk '{ if ($2 > 0) printf "%.2f", $1 / $2; else print "n/a" }' <<<"$allocs")
    rss=$(sed -nE 's/.*peak_rss_kib=([0-9]+).*/\1/p' "$tmp/k.err" | tail -1)
    read -r _ _ n p50 _ p99 p999 max _ <<<"$wl"
    read -r _ _ _ s50 _ s99 _ smax _ <<<"$sc"
    echo "| fieldctl-kernel | $rate Hz | $n | $p50 | $p99 | $p999 | $max | $over | $missed | $s50 / $s99 / $smax | $apc | ${rss:-?} |"

    interval=$(( 1000000 / rate ))
    cyclictest -m -q -p "$prio" -a "$cpu" -t 1 -i "$interval" -D "${secs}s" -h 20000 > "$tmp/ct.txt"
    awk -v rate="$rate" '
        /^[0-9]+ / { v = $1 + 0; c = $2 + 0; hist[v] = c; total += c; if (v > top) top = v; next }
        /^# Max Latencies:/ { max = $4 + 0 }
        /^# Histogram Overflows:/ { ovf = $4 + 0 }
        END {
            n = total + ovf; acc = 0; p50 = p99 = p999 = -1
            for (v = 0; v <= top; v++) {
                acc += hist[v]
                if (p50 < 0 && acc >= 0.5 * n) p50 = v
                if (p99 < 0 && acc >= 0.99 * n) p99 = v
                if (p999 < 0 && acc >= 0.999 * n) p999 = v
            }
            printf "| cyclictest | %s Hz | %d | %d | %d | %d | %d | - | - | - | - | - |\n", rate, n, p50, p99, p999, max
        }' "$tmp/ct.txt"
done
