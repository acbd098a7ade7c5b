#!/bin/bash
# The MiniGrid reproduction runs of docs/results.md still to make, two at a time with one torch
# thread each (Table 3.3's ViZDoom runs have their own runner, benchmarks/table33_runs.sh). Done
# (docs/results.md): Table 4.3's MN7S4 column (3 seeds), Table 4.5's RIDE rows, Fig. 5.4 at T = 128,
# the RIDE --int-reward-norm study. Resumable: launched again, finished runs
# are skipped and interrupted ones resume from their checkpoints (from one machine to the next:
# benchmarks/carry_runs.py).
# Usage: bash benchmarks/reproduction_queue.sh [WORKDIR]
set -eu
WORKDIR="$(cd "${1:-.}" && pwd)"  # relative to where the script is run from
cd "$(dirname "$0")/.."
G=(python benchmarks/run_grid.py)
W=(--workers 2 --workdir "$WORKDIR")
# optional: RIDE on KS3R3 with the thesis code's IM networks and c1 = 0.5 too, beside the study's two
"${G[@]}" benchmarks/grids/ride_int_reward_norm.json --only RIDE_ep_thesis --stop-at-optimal "${W[@]}"
# the headline command's check (KS4R3, 10M): seeds 1 and 2 reached 0.9, the target; seed 3 (its
# checkpoint was lost with a machine) started again and is carried at 3.79M. Seed 1's carried folder
# is from before its last launch (stopped at 6.60M, no checkpoint): named seeds keep it from a restart
"${G[@]}" benchmarks/grids/repo_checks.json --only BeBold --envs MiniGrid-KeyCorridorS4R3-v0 --seeds 3 \
    --stop-at-optimal "${W[@]}"
