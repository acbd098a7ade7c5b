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
    for name in ("raw, SyncVectorEnv", "raw, grouped (default)", "train ppo_counts"):
        m = re.search(re.escape(name) + r"\s+([\d,]+)\s+([\d.]+)", out.stdout)
        assert m and float(m.group(1).replace(",", "")) > 0, out.stdout
