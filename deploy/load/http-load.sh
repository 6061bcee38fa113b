#!/usr/bin/env bash
# HTTP under load while the stations cycle (issue 6, docs/load.md).
#
#   bash deploy/load/http-load.sh [RHEOD] [SECONDS]
#
# Starts `rheod demo --http` (the service against the simulated rig: a
# Marsh and a helical station), lets it run SECONDS (default 30) without
# load, then drives /status, /metrics and /measurements for SECONDS each
# with wrk (1 thread, 32 connections), and prints wrk's latency percentiles
# beside the stations' timer lateness in each window (from the
# rheod_timer_lateness_seconds histogram in /metrics): the HTTP thread must
# not make the station loop late.
set -euo pipefail
cd "$(dirname "$0")/../.."
bin=${1:-target/release/rheod}
secs=${2:-30}
command -v wrk >/dev/null || { echo "wrk is not installed (apt-get install wrk)" >&2; exit 1; }
port=18090
dir=$(mktemp -d)
"$bin" demo --http 127.0.0.1:$port --data-dir "$dir" >"$dir/out.jsonl" 2>"$dir/err" &
pid=$!
trap 'kill $pid 2>/dev/null; wait $pid 2>/dev/null; rm -rf "$dir"' EXIT
for _ in $(seq 1 120); do
    curl -sf localhost:$port/readyz >/dev/null 2>&1 && break
    sleep 0.5
done
snap() { curl -sf localhost:$port/metrics | grep '^rheod_timer_lateness_seconds_\(bucket\|count\|sum\)' > "$dir/$1"; }
window() { # name before after: p99 bucket and mean of the timers run between
    python3 - "$dir/$2" "$dir/$3" "$1" <<'PY'
import sys, re
def read(p):
    b, c, s = {}, 0, 0.0
    for l in open(p):
        m = re.match(r'rheod_timer_lateness_seconds_bucket\{le="([^"]+)"\} (\d+)', l)
        if m: b[m.group(1)] = int(m.group(2))
        elif l.startswith('rheod_timer_lateness_seconds_count'): c = int(l.split()[1])
        elif l.startswith('rheod_timer_lateness_seconds_sum'): s = float(l.split()[1])
    return b, c, s
(b0, c0, s0), (b1, c1, s1) = read(sys.argv[1]), read(sys.argv[2])
n = c1 - c0
p99 = next((le for le in b1 if n and (b1[le] - b0.get(le, 0)) >= 0.99 * n), '+Inf')
print(f"  station timers in {sys.argv[3]}: {n} run, mean {((s1 - s0) / max(n, 1)) * 1e3:.3f} ms late, p99 <= {float(p99) * 1e3 if p99 != '+Inf' else float('inf'):g} ms")
PY
}
echo "rheod: $bin ($(nproc) cores: $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2 | xargs))"
snap q0; sleep "$secs"; snap q1
window "the quiet window (${secs} s)" q0 q1
prev=q1
for path in /status /metrics "/measurements?limit=100"; do
    echo "== wrk -t1 -c32 -d${secs}s --latency http://127.0.0.1:$port$path"
    wrk -t1 -c32 -d"${secs}s" --latency "http://127.0.0.1:$port$path" \
        | grep -E "Requests/sec|Latency  |^ +(50|90|99)%|Non-2xx|Socket errors"
    snap w
    window "that window" "$prev" w
    cp "$dir/w" "$dir/p"; prev=p
done
kill -0 $pid && echo "rheod still running; stations cycled through it all: $(grep -c '"record":"cycle"\|"record":"interval"' "$dir/out.jsonl") measurements"
