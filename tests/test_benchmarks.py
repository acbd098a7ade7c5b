"""The throughput benchmark runs in its quick mode and reports every measurement."""
import os
import re
import subprocess
import sys

from conftest import ROOT


def test_throughput_quick(tmp_path):
    out = subprocess.run([sys.executable, os.path.join(ROOT, "benchmarks", "throughput.py"), "--quick"],
                         cwd=tmp_path, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr
    assert f"{os.cpu_count()} cores" in out.stdout
    scripts = ["ppo_bebold", "ppo_counts", "ppo_icm", "ppo_rapid_bebold", "ppo_ride", "ppo_rnd"]
    for name in ["raw, SyncVectorEnv", "raw, grouped (default)"] + [f"train {s}" for s in scripts]:
        m = re.search(re.escape(name) + r"\s+([\d,]+)\s+([\d.]+)", out.stdout)
        assert m and float(m.group(1).replace(",", "")) > 0, out.stdout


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
    fractions = json.loads((tmp_path / "t.json").read_text())["learn_fraction"]
    assert all(0 < f[0] < 1 for f in fractions.values())
