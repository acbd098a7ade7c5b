"""The throughput benchmark runs in its quick mode and reports every measurement."""
import os
import re
import subprocess
import sys

import pytest

from conftest import ROOT


def test_throughput_quick(tmp_path):
    out = subprocess.run([sys.executable, os.path.join(ROOT, "benchmarks", "throughput.py"), "--quick"],
                         cwd=tmp_path, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr
    assert f"{os.cpu_count()} cores" in out.stdout
    rows = {}
    for name in ["raw stepping", "ppo_counts alone", "ppo_counts pair (sum)", "ppo_counts pinned to 1 CPU"]:
        m = re.search(re.escape(name) + r"\s+([\d,]+)\s+([\d.]*)\s*([\d.]+)", out.stdout)
        assert m and float(m.group(1).replace(",", "")) > 0, out.stdout
        rows[name] = m
    # the ratios are of the medians printed beside them
    sps = {k: float(m.group(1).replace(",", "")) for k, m in rows.items()}
    assert float(rows["ppo_counts pair (sum)"].group(2)) == pytest.approx(
        sps["ppo_counts pair (sum)"] / sps["ppo_counts alone"], abs=0.006)


def test_hetero_throughput_quick(tmp_path):
    out = subprocess.run([sys.executable, os.path.join(ROOT, "benchmarks", "throughput_hetero.py"), "--quick",
                          "--json", str(tmp_path / "t.json")], cwd=tmp_path, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr
    assert f"{os.cpu_count()} cores" in out.stdout
    for name in ["raw (random actions)", "train (defaults)", "train --bf16", "PPO update alone (bound)",
                 "PPO update alone, --bf16 (bound)"]:
        m = re.search(re.escape(f"| {name} | ") + r"([\d,]+) \|", out.stdout)
        assert m and float(m.group(1).replace(",", "")) > 0, out.stdout
    import json
    saved = json.loads((tmp_path / "t.json").read_text())
    assert all(0 < f[0] < 1 for f in saved["learn_fraction"].values())
    cost = saved["cost"]
    # the bound is the one-line formula over the measured parts, and the update's work is ~100 MFLOP per step
    assert cost["bound_sps"] == pytest.approx(
        1 / (cost["env_cpu_s_per_step"] / cost["cores"] + cost["flops_per_step"] / cost["matmul_peak_flops"]))
    assert 5e7 < cost["flops_per_step"] < 2e8 and cost["env_cpu_s_per_step"] > 0
    assert re.search(r"bound from the cost of an agent step: [\d,]+ agent steps/s", out.stdout), out.stdout
