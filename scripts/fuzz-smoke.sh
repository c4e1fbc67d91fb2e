#!/usr/bin/env bash
# Runs every cargo-fuzz target in fuzz/ for SECONDS each (default 20): a smoke run in
# CI, not a fuzzing campaign (run a target for hours with
# `cd fuzz && cargo +nightly fuzz run <target> -- -max_total_time=3600`).
# Needs a nightly toolchain; installs cargo-fuzz from crates.io when it is missing.
# A crash fails the script and leaves the input in fuzz/artifacts/<target>/.
set -euo pipefail
cd "$(dirname "$0")/../fuzz"
secs="${1:-20}"
if ! rustup toolchain list | grep -q '^nightly'; then
    echo "fuzz-smoke: no nightly toolchain (rustup toolchain list); libFuzzer needs one" >&2
    exit 1
fi
if ! cargo fuzz --version >/dev/null 2>&1; then
    echo "== installing cargo-fuzz"
    cargo install cargo-fuzz --locked
fi
targets=$(cargo +nightly fuzz list)
echo "== fuzz targets: $(echo $targets)"
cargo +nightly fuzz build
for t in $targets; do
    echo "== fuzz $t for ${secs}s"
    log="$(mktemp)"
    # -rss_limit_mb: a decoder that grows without bound fails the run too
    if ! cargo +nightly fuzz run "$t" -- -max_total_time="$secs" -rss_limit_mb=1024 >"$log" 2>&1; then
        tail -n 60 "$log" >&2
        echo "fuzz-smoke: $t FAILED (input in fuzz/artifacts/$t/)" >&2
        exit 1
    fi
    grep -E '^(#[0-9]+ +DONE|Done [0-9]+ runs)' "$log" || tail -n 3 "$log"
    rm -f "$log"
done
echo "fuzz-smoke: every target ran ${secs}s without a crash"
