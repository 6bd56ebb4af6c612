#!/usr/bin/env bash
# The evaluations behind the README results table (in-process pipeline, evaluation seeds).
# Episode counts are what fitted a 2-core machine in about an hour; raise them for tighter CIs.
# Usage: bash scripts/eval_results.sh [N_MAIN] [N_FULL] [N_BASELINE] [N_PAPER]
set -euo pipefail
cd "$(dirname "$0")/.."
N_MAIN=${1:-100}; N_FULL=${2:-30}; N_BASE=${3:-10}; N_PAPER=${4:-10}
U=.venv/bin/ugvedge
mkdir -p runs/eval
ev() {  # name strategy episodes preset
  if [[ -f "runs/eval/$1.json" && -z "${FORCE:-}" ]]; then return; fi  # FORCE=1 reruns
  $U --log-level WARNING eval --strategy "$2" --controller policies -n "$3" --seeds eval \
    --lidar-preset "$4" --workers 2 --no-per-episode --json "runs/eval/$1.json"
}
ev drl_light drl "$N_MAIN" light
ev full_light full "$N_FULL" light
ev drl_paper drl "$N_PAPER" paper
for k in 10 20 40; do ev "fixed${k}_light" "fixed:$k" "$N_BASE" light; done
ev random_light random "$N_BASE" light
ev greedy_light greedy "$N_BASE" light

