"""Short learning runs, one per MiniGrid script family, on envs where the method matters: with
its bonus the script reaches a 100-episode mean return that the same script with --beta 0 does
not reach in the same budget. MultiRoom with 3 or 4 rooms of size 4 pays only at the goal and
ends after 20 steps a room, so plain PPO rarely sees a reward.

Measured here (seed 1, one torch thread, the single-process loop, so a run repeats exactly;
`python ppo_X.py --env ... --total-timesteps ... --seed 1 --torch-threads 1`,
100-episode mean at the end of the budget, with the bonus / with --beta 0):
  ppo_counts --episodic-scaling ep, MN3S4, 170k frames: 0.53 / 0.01 (0.03 still at 200k)
  ppo_rnd --episodic-scaling first, MN3S4, 120k frames: 0.60 / 0.00 (0.00 still at 250k)
  ppo_bebold (defaults), MN4S4, 160k frames: 0.70 / 0.00 (0.00 still at 280k)
The ViZDoom script has no such test: its agents need hundreds of episodes (hours here).
"""
import os
import sys

import pytest

import ppo_bebold as pb
import ppo_counts as pc
import ppo_rnd as prnd
from conftest import ROOT

sys.path.insert(0, os.path.join(ROOT, "benchmarks"))
from small_mazes import register as multiroom  # noqa: E402  (the small mazes, registered once)


@pytest.mark.parametrize("module, rooms, frames, extra", [
    (pc, 3, 170_000, ["--episodic-scaling", "ep"]),
    (prnd, 3, 120_000, ["--episodic-scaling", "first"]),
    (pb, 4, 160_000, []),
], ids=["counts", "rnd", "bebold"])
def test_the_bonus_solves_a_sparse_maze_that_plain_ppo_does_not(module, rooms, frames, extra, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    summary = module.main(["--env", multiroom(rooms), "--total-timesteps", str(frames), "--seed", "1",
                           "--torch-threads", "1", "--run-name", "learn",
                           "--progress-interval", "1000"] + extra)
    assert summary["final_episodic_return"] >= 0.3, summary
