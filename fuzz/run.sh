#!/usr/bin/env bash
# Run every fuzz target for SECONDS (default 60) each, from the corpus kept in
# fuzz/corpus/<target> (read only: new inputs go to a temporary directory).
# Prints one line per target with its executions; a crash fails the run and
# leaves the input in fuzz/artifacts/<target>/.
#
#   bash fuzz/run.sh [SECONDS] [TARGET…]
#
# cargo-fuzz needs a nightly compiler; RUSTC_BOOTSTRAP=1 lets the stable one
# take libFuzzer's flags. No sanitizer: the targets are safe Rust, and what
# they look for is a panic (overflow checks and debug assertions are on).
set -euo pipefail
cd "$(dirname "$0")"
secs=${1:-60}
shift || true
targets=("$@")
[ ${#targets[@]} -gt 0 ] || targets=(frame_decode candump_log config wits_block)
export RUSTC_BOOTSTRAP=1
if ! cargo fuzz --version >/dev/null 2>&1; then
    cargo install cargo-fuzz --locked --version 0.13.2
fi
cargo fuzz build -s none
status=0
for t in "${targets[@]}"; do
    new=$(mktemp -d)
    log=$(mktemp)
    if cargo fuzz run -s none "$t" "$new" "corpus/$t" -- -max_total_time="$secs" -print_final_stats=1 >"$log" 2>&1; then
        runs=$(awk '/stat::number_of_executed_units/ { print $2 }' "$log")
        echo "fuzz $t: ${secs} s, ${runs:-?} executions, no crash"
    else
        echo "fuzz $t: FAILED"
        grep -A20 -m1 "panicked\|ERROR: libFuzzer" "$log" || tail -40 "$log"
        status=1
    fi
    rm -rf "$new" "$log"
done
exit $status
