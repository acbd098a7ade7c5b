#!/bin/bash
# The thesis reproduction slices of docs/results.md, in order, two runs at a time with one torch
# thread each. Resumable: launched again, run_grid skips finished runs and resumes interrupted
# ones from their checkpoints. Usage: bash benchmarks/reproduction_queue.sh [WORKDIR]
set -u
cd "$(dirname "$0")/.."
G="python benchmarks/run_grid.py"
W="--workers 2 --workdir ${1:-.}"
MN7S4=MiniGrid-MultiRoom-N7-S4-v0
MN7S8=MiniGrid-MultiRoom-N7-S8-v0
# Table 4.3's MN7S4 column (capped at 4M frames), Table 4.5's RIDE rows, Fig. 5.4 at T = 128 (seed 1)
$G benchmarks/grids/ch4_scaling.json --envs $MN7S4 --seeds 1 --max-timesteps 4000000 --stop-at-optimal $W
$G benchmarks/grids/ch4_networks.json --only RIDE_lw_im RIDE_lw_tot --envs $MN7S4 --seeds 1 \
    --max-timesteps 4000000 --stop-at-optimal $W
$G benchmarks/grids/ch5_fig5_4.json --only BeBold RAPID+BeBold --envs $MN7S8 --seeds 1 --max-timesteps 3000000 $W
$G benchmarks/grids/ch4_scaling.json --envs $MN7S4 --seeds 2 3 --max-timesteps 4000000 --stop-at-optimal $W
$G benchmarks/grids/ch4_networks.json --only RIDE_lw_im RIDE_lw_tot --envs $MN7S4 --seeds 2 3 \
    --max-timesteps 4000000 --stop-at-optimal $W
# the headline command's check (KS4R3, 10M) and the RIDE --int-reward-norm study (KS3R3, 7M)
$G benchmarks/grids/repo_checks.json --only BeBold --envs MiniGrid-KeyCorridorS4R3-v0 --stop-at-optimal $W
$G benchmarks/grids/ride_int_reward_norm.json --stop-at-optimal $W
