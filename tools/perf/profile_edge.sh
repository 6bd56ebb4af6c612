#!/usr/bin/env bash
# Where the edge's CPU goes under load: per-thread CPU from /proc and py-spy samples of a
# running `ugvedge edge` while `ugvedge bench edge --target` drives it; tools/perf/pyspy_summary.py
# prints the loop thread's self/inclusive shares. Needs py-spy (`.venv/bin/pip install py-spy`).
# Usage:
#   PAIRS=150 NATIVE=1 bash tools/perf/profile_edge.sh [OUT_DIR]
set -euo pipefail
cd "$(dirname "$0")/../.."
source tools/perf/edge_proc.sh
out=${1:-runs/profile}; mkdir -p "$out"; rm -f "$out"/edge.sqlite3*
start_edge "$out" edge "$out/edge.sqlite3" --strategy drl
edge=${EDGE_PIDS[0]}
trap 'kill $edge 2>/dev/null || true' EXIT
ports=$(edge_ports "$out" edge); read -r grpc_port admin_port <<< "$ports"
snap() { for t in /proc/$edge/task/*; do echo "$(basename "$t") $(tr ' ' _ < "$t/comm") $(awk '{print $14+$15}' "$t/stat")"; done; }
(sleep 4; snap | sort > "$out/ticks0"; sleep 5; snap | sort > "$out/ticks1") &
ticks=$!
(sleep 4; .venv/bin/py-spy record -p "$edge" -d 8 -r 200 -f raw --threads -o "$out/edge.raw" \
  ${NATIVE:+--native} > "$out/py-spy.log" 2>&1) &
spy=$!
.venv/bin/ugvedge --log-level WARNING bench edge --pairs "${PAIRS:-150}" --rate 10 --duration 10 \
  --target "127.0.0.1:$grpc_port" --admin "http://127.0.0.1:$admin_port" --json "$out/bench.json"
wait "$ticks" "$spy" || true
echo "edge threads, % of a core over 5 s under load:" | tee "$out/summary.txt"
join "$out/ticks0" "$out/ticks1" | awk -v hz="$(getconf CLK_TCK)" \
  '{d=($5-$3)*100/hz/5; if (d>=1) printf "  %s %s %.0f%%\n",$1,$2,d}' | tee -a "$out/summary.txt"
.venv/bin/python tools/perf/pyspy_summary.py "$out/edge.raw" | tee -a "$out/summary.txt"
