#!/usr/bin/env bash
# Per-thread run time and run-queue wait of a serving `ugvedge edge` under the benchmark load
# (/proc/<pid>/task/*/schedstat over 5 s), plus its inference totals from /metrics: tells
# whether the event loop's own work or waiting for a CPU limits it.
# Usage: PAIRS=200 bash tools/perf/edge_schedstat.sh
set -euo pipefail
cd "$(dirname "$0")/../.."
source tools/perf/edge_proc.sh
out=$(mktemp -d)
start_edge "$out" edge "$out/edge.sqlite3"
edge=${EDGE_PIDS[0]}
trap 'kill $edge 2>/dev/null || true; rm -rf "$out"' EXIT
ports=$(edge_ports "$out" edge); read -r grpc_port admin_port <<< "$ports"
snap() { for t in /proc/$edge/task/*; do echo "$(basename "$t") $(tr ' ' _ < "$t/comm") $(cat "$t/schedstat")"; done | sort; }
(sleep 6; snap > "$out/s0"; sleep 5; snap > "$out/s1") &
snaps=$!
.venv/bin/ugvedge --log-level WARNING bench edge --pairs "${PAIRS:-200}" --target "127.0.0.1:$grpc_port" \
  --admin "http://127.0.0.1:$admin_port" --json "$out/bench.json" 2>&1 | tail -1
wait "$snaps"
curl -s "http://127.0.0.1:$admin_port/metrics" | grep -E "^ugvedge_edge_(inference_seconds|batch_size)_(sum|count)"
echo "edge threads over 5 s of load (>= 1% of a core):"
join "$out/s0" "$out/s1" | awk '{run=($7-$3)/5e7; wait=($8-$4)/5e7; sw=($9-$5)/5;
  if (run>=1) printf "  %s %s run %.0f%% runq-wait %.0f%% switches/s %.0f\n",$1,$2,run,wait,sw}'
