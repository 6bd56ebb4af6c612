#!/usr/bin/env bash
# Alternating A/B of the 200-pair edge benchmark: an older commit against the working tree, N
# runs each, same machine and minute (the machine's speed drifts: only alternating runs compare).
# Usage: bash tools/perf/bench_edge_ab.sh OLD_REV [N] [OUT_DIR]
set -euo pipefail
cd "$(dirname "$0")/../.."
old_rev=$1; n=${2:-5}; out=${3:-runs/bench/ab_200}
here=$(pwd); wt=$(mktemp -d /tmp/ugvedge-ab-XXXXXX)
git worktree add -f --detach "$wt" "$old_rev" >/dev/null
trap 'git worktree remove --force "$wt"' EXIT
mkdir -p "$out"
for i in $(seq "$n"); do
  (cd "$wt" && PYTHONPATH="$wt" "$here/.venv/bin/python" -m ugvedge_cli.main --log-level WARNING \
    bench edge --pairs 200 --rate 10 --duration 10 --json "$here/$out/old_$i.json" 2>&1 | tail -1 | sed 's/^/old /')
  .venv/bin/ugvedge --log-level WARNING bench edge --pairs 200 --rate 10 --duration 10 \
    --json "$out/new_$i.json" 2>&1 | tail -1 | sed 's/^/new /'
done
