#!/usr/bin/env bash
# Where the edge's CPU goes under load: py-spy samples a running `ugvedge edge` while
# `ugvedge bench edge --target` drives it, then scripts/pyspy_summary.py prints self/inclusive
# shares. Needs py-spy (`.venv/bin/pip install py-spy`). Usage:
#   PAIRS=150 NATIVE=1 bash scripts/profile_edge.sh [OUT_DIR]
set -euo pipefail
cd "$(dirname "$0")/.."
out=${1:-runs/profile}; mkdir -p "$out"; rm -f "$out/ready.json" "$out"/edge.sqlite3*
.venv/bin/python -m ugvedge_cli.main --log-level WARNING edge --host 127.0.0.1 --port 0 \
  --admin-port 0 --db "$out/edge.sqlite3" --strategy drl --ready-file "$out/ready.json" \
  > "$out/edge.log" 2>&1 &
edge=$!
trap 'kill $edge 2>/dev/null || true' EXIT
for _ in $(seq 200); do [[ -f "$out/ready.json" ]] && break; sleep 0.2; done
port() { .venv/bin/python -c "import json,sys;print(json.load(open(sys.argv[1]))[sys.argv[2]])" "$out/ready.json" "$1"; }
grpc_port=$(port grpc_port); admin_port=$(port admin_port)
(sleep 4; .venv/bin/py-spy record -p "$edge" -d 8 -r 200 -f raw -o "$out/edge.raw" \
  ${NATIVE:+--native} > "$out/py-spy.log" 2>&1) &
.venv/bin/ugvedge --log-level WARNING bench edge --pairs "${PAIRS:-150}" --rate 10 --duration 10 \
  --target "127.0.0.1:$grpc_port" --admin "http://127.0.0.1:$admin_port" --json "$out/bench.json"
wait %2 || true
.venv/bin/python scripts/pyspy_summary.py "$out/edge.raw" | tee "$out/summary.txt"
