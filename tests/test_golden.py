"""Behaviour preserved: short fixed runs of every script must write the metrics.jsonl recorded in
tests/golden/ line for line (a refactor that changes no number passes; a change of numbers on
purpose re-records the files it changes and says why in its commit).

Recorded with `python tests/test_golden.py --record [NAME ...]` (single-process loop, one torch
thread) into tests/golden/{CPU}/, CPU the SIMD level torch's kernels use here
(torch.backends.cpu.get_cpu_capability(): AVX512, AVX2, ...) and the CPU's vendor: the same code
gives other last bits with other kernels, and an AMD CPU with AVX512 gets other matmul and conv
kernels than an Intel one (measured Dec 24 2026: bebold_defaults' first update differs). On a
CPU with its own recorded set every key must be equal to the bit; on
another the numbers must agree to float rounding (rel. 1e-4, abs. 1e-6) with a recorded set, and
counters and strings exactly. ppo_hetero_centralized logs charts/SPS in its metrics lines: that
key is left out of the comparison.
"""
import json
import math
import os
import sys

import pytest
import torch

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
    "ride_normalised": ("ppo_ride", SMALL + ["--int-reward-norm"]),  # the default until Dec 17 2026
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
GOLDEN_DIR = os.path.join(HERE, "golden")


def cpu_kernels():
    vendor = ""
    if os.path.isfile("/proc/cpuinfo"):
        with open("/proc/cpuinfo") as f:
            vendor = next((line.split(":")[1].strip() for line in f if line.startswith("vendor_id")), "")
    return "-".join(filter(None, [torch.backends.cpu.get_cpu_capability(), vendor]))


CPU = cpu_kernels()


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


def close(a, b):
    """Equal, or both floats equal to rounding (NaN equals NaN)."""
    if isinstance(a, float) and isinstance(b, float):
        return (math.isnan(a) and math.isnan(b)) or math.isclose(a, b, rel_tol=1e-4, abs_tol=1e-6)
    return type(a) is type(b) and a == b


def rounding_apart(got, recorded):
    got, recorded = comparable(got), comparable(recorded)
    return len(got) == len(recorded) and all(
        g.keys() == r.keys() and all(close(g[k], r[k]) for k in g) for g, r in zip(got, recorded))


def recorded_sets():
    return sorted(d for d in os.listdir(GOLDEN_DIR) if os.path.isdir(os.path.join(GOLDEN_DIR, d)))


@pytest.mark.parametrize("name", sorted(GOLDEN))
def test_metrics_match_the_recorded_run(name, tmp_path):
    got = run(name, str(tmp_path), str(tmp_path / "maps"))
    own = os.path.join(GOLDEN_DIR, CPU, f"{name}.jsonl")
    if os.path.isfile(own):  # recorded with this CPU's kernels: equal to the bit
        with open(own) as f:
            recorded = f.read()
        if GOLDEN[name][0] == "ppo_hetero_centralized":
            assert comparable(got) == comparable(recorded)
        else:
            assert got == recorded  # byte for byte
        return
    others = []
    for cpu in recorded_sets():  # a file recorded since on one CPU only is in that CPU's set alone
        if os.path.isfile(os.path.join(GOLDEN_DIR, cpu, f"{name}.jsonl")):
            with open(os.path.join(GOLDEN_DIR, cpu, f"{name}.jsonl")) as f:
                others.append(f.read())
    assert others, f"no recorded set for {name}"
    assert any(rounding_apart(got, recorded) for recorded in others), f"{name}: not the recorded numbers"


def test_rounding_apart_tells_rounding_from_a_change():
    line = {"global_step": 128, "update": 1, "losses/value_loss": 0.0028828177601099014,
            "charts/episodic_return": math.nan}
    text = lambda **changes: json.dumps({**line, **changes}) + "\n"
    # the value loss of counts_ep_adaptive's first update with AVX2 and with AVX512 kernels
    assert rounding_apart(text(), text(**{"losses/value_loss": 0.0028828103095293045}))
    assert not rounding_apart(text(), text(**{"losses/value_loss": 0.00289}))
    assert not rounding_apart(text(), text(update=2))
    assert not rounding_apart(text(), text(**{"charts/episodic_return": 0.5}))
    assert not rounding_apart(text(), text() + text())


if __name__ == "__main__":
    import tempfile

    assert sys.argv[1:2] == ["--record"], "usage: python tests/test_golden.py --record [NAME ...]"
    os.environ.setdefault("WANDB_MODE", "offline")
    os.makedirs(os.path.join(GOLDEN_DIR, CPU), exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        for name in sys.argv[2:] or sorted(GOLDEN):
            text = run(name, tmp, os.path.join(tmp, "maps"))
            with open(os.path.join(GOLDEN_DIR, CPU, f"{name}.jsonl"), "w") as f:
                f.write(text)
            print(f"recorded {name} ({CPU}): {len(text.splitlines())} lines")
