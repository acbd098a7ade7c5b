#!/bin/bash
# Table 3.3's Setup 3 runs (issue: the thesis's Setup 3 task), with the script's defaults, seed 1:
# the centralized configuration for 2,500 episodes (the thesis's _OPT mark is at 2,378), then IC_IC
# for 1,500, past the centralized run's 90% marks in the thesis (1,208 and 858; IC_IC never gets
# there in 6,000, and its failing episodes are the longest). Resumable: each run checkpoints every
# 100 updates; launched again, a finished run is skipped and an interrupted one resumes. Then:
#   python benchmarks/table33.py runs/table33/* --out results/plots/table33.png
# Usage: bash benchmarks/table33_runs.sh [WORKDIR]
set -eu
WORKDIR="$(cd "${1:-.}" && pwd)"  # relative to where the script is run from
cd "$(dirname "$0")/.."
SCRIPT="$(pwd)/ppo_hetero_centralized.py"
cd "$WORKDIR"
for run in CC_CC_sh_action_filter:2500 IC_IC:1500; do
  config=${run%%:*} episodes=${run##*:}
  d="runs/table33/${config}__seed1"
  if [ -f "$d/summary.json" ] && ! grep -q '"interrupted": true' "$d/summary.json"; then
    echo "skip $config: done"; continue
  fi
  resume=()
  [ -f "$d/checkpoint.pt" ] && resume=(--resume "$d/checkpoint.pt")
  echo "start $config $(date) ${resume[*]}"
  python "$SCRIPT" --config "$config" --setup 3 --save-model --total-episodes "$episodes" \
      --run-name "table33/${config}__seed1" --progress-interval 300 "${resume[@]}" || exit $?
done
