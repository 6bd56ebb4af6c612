#!/usr/bin/env bash
# The edge's load split over N independent `ugvedge edge` processes (N = 1 or 2), each driven by
# its own `ugvedge bench edge --target` with PAIRS/N pairs: what owning disjoint pair sets per
# process would buy, measured before building it (docs/EDGE.md). Two load-generator processes in
# all, as `ugvedge bench edge` uses; shipped models; one SQLite file (WAL) shared by the edges.
# Usage: tools/perf/bench_edge_split.sh N OUTDIR [PAIRS]   (prints one line per edge)
set -euo pipefail
cd "$(dirname "$0")/../.."
n=$1; out=$2; pairs=${3:-200}
mkdir -p "$out"
source tools/perf/edge_proc.sh
work=$(mktemp -d); trap 'kill ${EDGE_PIDS[*]:-} 2>/dev/null || true; rm -rf "$work"' EXIT
for i in $(seq 1 "$n"); do
  start_edge "$work" "edge$i" "$work/edge.sqlite3" --models-dir models
done
loads=()
for i in $(seq 1 "$n"); do
  ports=$(edge_ports "$work" "edge$i"); read -r g a <<< "$ports"
  .venv/bin/ugvedge --log-level WARNING bench edge --target "127.0.0.1:$g" \
    --admin "http://127.0.0.1:$a" --pairs $((pairs / n)) --clients $((2 / n)) \
    --json "$out/split${n}_edge$i.json" > /dev/null 2> "$work/bench$i.err" &
  loads+=($!)
done
wait "${loads[@]}"
for i in $(seq 1 "$n"); do
  .venv/bin/python -c "
import json, sys
r = json.load(open(sys.argv[1]))
print(f\"edges={sys.argv[2]} edge={sys.argv[3]} pairs={r['pairs']} lost={r['frames_lost']} \"
      f\"p50={r['slot_latency_ms_p50']}ms p99={r['slot_latency_ms_p99']}ms \"
      f\"send_lag_p99={r['client_send_lag_ms_p99']}ms\")" "$out/split${n}_edge$i.json" "$n" "$i"
done
