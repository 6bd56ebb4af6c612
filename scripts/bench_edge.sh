#!/usr/bin/env bash
# Edge load benchmark at 50, 200 and 500 pairs, batched then unbatched in the same run.
set -euo pipefail
cd "$(dirname "$0")/.."
mkdir -p runs/bench
for n in 50 200 500; do
  .venv/bin/ugvedge --log-level WARNING bench edge --pairs "$n" --rate 10 --duration 10 \
    --compare --json "runs/bench/edge_$n.json"
done
