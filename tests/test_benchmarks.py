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
    for name in ["raw (random actions)", "train (defaults)", "train --no-critic-thread", "train --no-game-thread",
                 "train --bf16", "train (defaults), one busy process beside it",
                 "train --no-critic-thread, one busy process beside it",
                 "train --no-game-thread, one busy process beside it", "train (defaults), one CPU",
                 "train --no-game-thread, one CPU",
                 "PPO update alone", "PPO update alone, --no-critic-thread", "PPO update alone, --bf16"]:
        m = re.search(re.escape(f"| {name} | ") + r"([\d,]+) \|", out.stdout)
        assert m and float(m.group(1).replace(",", "")) > 0, out.stdout
    import json
    saved = json.loads((tmp_path / "t.json").read_text())
    assert all(0 < f[0] < 1 for f in saved["learn_fraction"].values())
    m = saved["medians"]  # the printed ratios are the medians' own
    assert saved["ratios"]["train / raw"] == pytest.approx(m["train (defaults)"] / m["raw (random actions)"])
    assert saved["ratios"]["shared / idle"] == pytest.approx(
        m["train (defaults), one busy process beside it"] / m["train (defaults)"])
    assert saved["ratios"]["critic thread / none"] == pytest.approx(
        m["train (defaults)"] / m["train --no-critic-thread"])
    assert saved["ratios"]["game thread / none"] == pytest.approx(m["train (defaults)"] / m["train --no-game-thread"])
    assert saved["ratios"]["one CPU / idle"] == pytest.approx(m["train (defaults), one CPU"] / m["train (defaults)"])
    assert re.search(r"ratios: train / raw [\d.]+, shared / idle [\d.]+, critic thread / none [\d.]+, "
                     r"game thread / none [\d.]+, one CPU / idle [\d.]+", out.stdout), out.stdout
    assert "bound" not in out.stdout



def test_hetero_throughput_runs_each_row_with_its_own_flags(monkeypatch, capsys):
    # each row measures what its name says: the flags reach the training run, the busy rows run
    # beside the spinning process, the update rows time the critic with or without its thread
    sys.path.insert(0, os.path.join(ROOT, "benchmarks"))
    import throughput_hetero as th
    calls = []
    fake_sps = {(): 300.0, ("--no-critic-thread",): 200.0, ("--no-game-thread",): 250.0, ("--bf16",): 400.0}
    slow = {"idle": 1, "busy": 2, "one-cpu": 3}
    monkeypatch.setattr(th, "raw_sps", lambda steps, map_dir: 3000.0)
    monkeypatch.setattr(th, "update_sps", lambda bf16, repeats, critic_thread=True:
                        calls.append(("update", bf16, critic_thread)) or 100.0 * (1 + bf16 + critic_thread))
    monkeypatch.setattr(th, "train", lambda steps, map_dir, extra=(), where="idle":
                        calls.append(("train", tuple(extra), where)) or (fake_sps[tuple(extra)] / slow[where], 0.5))
    monkeypatch.setattr(sys, "argv", ["throughput_hetero.py", "--quick"])
    medians = th.main()
    assert sorted(c for c in calls if c[0] == "train") == sorted([
        ("train", (), "idle"), ("train", ("--no-critic-thread",), "idle"), ("train", ("--no-game-thread",), "idle"),
        ("train", ("--bf16",), "idle"), ("train", (), "busy"), ("train", ("--no-critic-thread",), "busy"),
        ("train", ("--no-game-thread",), "busy"), ("train", (), "one-cpu"), ("train", ("--no-game-thread",), "one-cpu")])
    assert sorted(c for c in calls if c[0] == "update") == [("update", False, False), ("update", False, True),
                                                             ("update", True, True)]
    assert medians["train --no-critic-thread"] == 200
    assert medians["train --no-critic-thread, one busy process beside it"] == 100
    assert medians["train --no-game-thread"] == 250 and medians["train --no-game-thread, one busy process beside it"] == 125
    assert medians["train (defaults), one CPU"] == 100 and medians["train --no-game-thread, one CPU"] == 250 / 3
    assert medians["PPO update alone, --no-critic-thread"] == 100 and medians["PPO update alone"] == 200
    out = capsys.readouterr().out
    assert "critic thread / none 1.50" in out and "game thread / none 1.20" in out and "one CPU / idle 0.33" in out

def test_hetero_throughput_one_cpu_row_runs_the_script_on_cpu_0_only(monkeypatch):
    sys.path.insert(0, os.path.join(ROOT, "benchmarks"))
    import json

    import throughput_hetero as th
    pinned = []

    def fake_run(cmd, cwd, preexec_fn=None, **kwargs):  # what the child would run with, in a fork
        pid = os.fork()
        if pid == 0:
            if preexec_fn:
                preexec_fn()
            os._exit(0 if os.sched_getaffinity(0) == {0} else 1)
        pinned.append(os.waitpid(pid, 0)[1] == 0)
        os.makedirs(os.path.join(cwd, "runs", "bench"))
        with open(os.path.join(cwd, "runs", "bench", "summary.json"), "w") as f:
            json.dump({"SPS": 100.0, "wall_time_learn_s": 1.0, "wall_time_s": 2.0}, f)

    monkeypatch.setattr(th.subprocess, "run", fake_run)
    assert th.train(10, "maps", where="one-cpu") == (100.0, 0.5)
    th.train(10, "maps", where="idle")
    assert pinned == [True, os.cpu_count() == 1]


def test_throughput_profile_splits_a_run_into_disjoint_parts(capsys):
    sys.path.insert(0, os.path.join(ROOT, "benchmarks"))
    import throughput

    parts = throughput.profile("ppo_counts", "MiniGrid-Empty-5x5-v0", 4096)
    assert set(parts) == {"env step (SyncVectorEnv)", "PPO update", "network forward, rollout",
                          "Categorical, rollout", "autoreset, state keys", "GAE", "rest of the loop"}
    assert all(v > 0 for k, v in parts.items() if k != "rest of the loop")
    # the parts do not overlap (the update's forward is counted in the update only): the rest of
    # the loop is what the timers left, never negative, and the parts add up to the whole run
    assert parts["rest of the loop"] >= 0
    out = capsys.readouterr().out
    sps = float(re.search(r"frames, ([\d,]+) SPS \(timers on\)", out).group(1).replace(",", ""))
    assert sum(parts.values()) == pytest.approx(1e3 / sps, rel=1e-3)  # SPS is printed rounded
