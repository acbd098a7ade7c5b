"""Behaviour preserved: short fixed runs of every script must write the metrics.jsonl recorded in
tests/golden/ line for line (a refactor that changes no number passes; a change of numbers on
purpose re-records the files it changes and says why in its commit).

Recorded with `python tests/test_golden.py --record [NAME ...]` (single-process loop, one torch
thread). ppo_hetero_centralized logs charts/SPS in its metrics lines: that key is left out of
the comparison; every other key must be equal to the bit.
"""
import json
import os
import sys

import pytest

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(HERE))
sys.path.insert(0, HERE)

from conftest import run_main  # noqa: E402

SMALL = ["--num-envs", "4", "--num-steps", "32", "--total-timesteps", "512", "--num-minibatches", "2",
         "--seed", "3", "--torch-threads", "1", "--progress-interval", "1000"]  # recorded with --env-workers 0
EMPTY = ["--env", "MiniGrid-Empty-5x5-v0"]  # short episodes: RAPID's buffer fills and BC runs
HETERO = ["--num-steps", "8", "--total-timesteps", "32", "--num-envs-per-agent", "2", "--obs-norm-init-steps", "4",
          "--torch-threads", "1", "--progress-interval", "1000", "--no-save-images", "--seed", "3"]
GOLDEN = {
    "counts_ep_adaptive": ("ppo_counts", SMALL + ["--episodic-scaling", "ep", "--beta-schedule", "adaptive"]),
    "counts_ngu_lightweight": ("ppo_counts", SMALL + [
        "--beta-schedule", "ngu", "--network", "lightweight", "--count-key", "grid", "--norm-adv",
        "--clip-vloss", "--anneal-lr", "--divide-by-one-plus-beta"]),
    "counts_parametric_first": ("ppo_counts", SMALL + [
        "--beta-schedule", "parametric", "--episodic-scaling", "first", "--target-kl", "0.001"]),
    "bebold_defaults": ("ppo_bebold", SMALL),
    "bebold_levels_grid": ("ppo_bebold", SMALL + ["--num-levels", "3", "--count-key", "grid", "--episodic-scaling", "ep"]),
    "rapid_defaults": ("ppo_rapid_bebold", SMALL + EMPTY + ["--bc-batch-size", "32"]),
    "rapid_ratio_levels": ("ppo_rapid_bebold", SMALL + EMPTY + [
        "--bc-batch-size", "32", "--bc-schedule", "ratio", "--bc-ratio", "2:1", "--im", "counts-first",
        "--num-levels", "2", "--buffer-size", "200"]),
    "rnd_defaults": ("ppo_rnd", SMALL),
    "rnd_first_lightweight": ("ppo_rnd", SMALL + ["--episodic-scaling", "first", "--im-network", "lightweight",
                                                  "--beta-schedule", "ngu"]),
    "ride_defaults": ("ppo_ride", SMALL),
    "ride_lightweight_raw": ("ppo_ride", SMALL + ["--im-network", "lightweight", "--no-int-reward-norm",
                                                  "--episodic-scaling", "first"]),
    "icm_defaults": ("ppo_icm", SMALL),
    "icm_normalised_lightweight": ("ppo_icm", SMALL + ["--int-reward-norm", "--network", "lightweight",
                                                       "--episodic-scaling", "first"]),
    "hetero_defaults": ("ppo_hetero_centralized", HETERO),
    "hetero_rnd_setup1": ("ppo_hetero_centralized", HETERO + ["--config", "IC_CC", "--setup", "1",
                                                              "--curiosity-type", "rnd"]),
}
UNTIMED_OUT = {"charts/SPS"}  # wall-clock figures that hetero logs with its metrics


def run(name, workdir, map_dir):
    import importlib

    module_name, argv = GOLDEN[name]
    module = importlib.import_module(module_name)
    extra = ["--map-dir", map_dir] if module_name == "ppo_hetero_centralized" else []
    old = os.getcwd()
    os.chdir(workdir)
    try:
        summary = run_main(module, argv + extra + ["--run-name", name])
    finally:
        os.chdir(old)
    assert isinstance(summary, dict), f"{name} did not run: {summary}"
    with open(os.path.join(workdir, "runs", name, "metrics.jsonl")) as f:
        return f.read()


def comparable(text):
    return [{k: v for k, v in json.loads(line).items() if k not in UNTIMED_OUT} for line in text.splitlines()]


@pytest.mark.parametrize("name", sorted(GOLDEN))
def test_metrics_match_the_recorded_run(name, tmp_path):
    with open(os.path.join(HERE, "golden", f"{name}.jsonl")) as f:
        recorded = f.read()
    got = run(name, str(tmp_path), str(tmp_path / "maps"))
    if GOLDEN[name][0] == "ppo_hetero_centralized":
        assert comparable(got) == comparable(recorded)
    else:
        assert got == recorded  # byte for byte


if __name__ == "__main__":
    import tempfile

    assert sys.argv[1:2] == ["--record"], "usage: python tests/test_golden.py --record [NAME ...]"
    os.environ.setdefault("WANDB_MODE", "offline")
    os.makedirs(os.path.join(HERE, "golden"), exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        for name in sys.argv[2:] or sorted(GOLDEN):
            text = run(name, tmp, os.path.join(tmp, "maps"))
            with open(os.path.join(HERE, "golden", f"{name}.jsonl"), "w") as f:
                f.write(text)
            print(f"recorded {name}: {len(text.splitlines())} lines")
