#!/usr/bin/env bash
# The evaluations behind the README results table (in-process pipeline, evaluation seeds).
# Episodes per row are what fits a 2-core machine in about an hour; raise N for tighter CIs.
# Usage: bash scripts/eval_results.sh [N_MAIN] [N_BASELINE] [N_PAPER]
set -euo pipefail
cd "$(dirname "$0")/.."
N_MAIN=${1:-100}; N_BASE=${2:-20}; N_PAPER=${3:-20}
U=.venv/bin/ugvedge
mkdir -p runs/eval
ev() {  # name strategy episodes preset
  $U --log-level WARNING eval --strategy "$2" --controller policies -n "$3" --seeds eval \
    --lidar-preset "$4" --workers 2 --no-per-episode --json "runs/eval/$1.json"
}
ev drl_light drl "$N_MAIN" light
ev full_light full "$N_MAIN" light
ev drl_paper drl "$N_PAPER" paper
for k in 5 10 20 40; do ev "fixed${k}_light" "fixed:$k" "$N_BASE" light; done
ev random_light random "$N_BASE" light
ev greedy_light greedy "$N_BASE" light
ev full_paper full "$N_PAPER" paper
