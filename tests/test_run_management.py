"""Run management and tooling: the checks, the tracker's window and bounds, signals, the
summary, config.json and wandb of the shared run block, and run_grid, tables, carry_runs and
plots at their edges. Written from a mutation sweep (Dec 25 2026): each test failed on a
hand-made bug that the rest of the suite let through."""
import json
import os
import re
import signal
import sys
import tarfile
import types

import numpy as np
import pytest

from conftest import ROOT  # noqa: E402

sys.path.insert(0, os.path.join(ROOT, "benchmarks"))
import conftest  # noqa: E402
from conftest import read_jsonl, run_main  # noqa: E402
import ppo_bebold as pb  # noqa: E402
import ppo_counts as pc  # noqa: E402
import ppo_icm as picm  # noqa: E402
import ppo_rapid_bebold as pr  # noqa: E402
import ppo_ride as pride  # noqa: E402
import ppo_rnd as prnd  # noqa: E402
import carry_runs  # noqa: E402
import plots  # noqa: E402
import run_grid  # noqa: E402
import tables  # noqa: E402
from test_tooling import write_grid  # noqa: E402

MINIGRID = [pc, pb, pr, prnd, pride, picm]
SMALL = ["--env", "MiniGrid-Empty-5x5-v0", "--num-envs", "2", "--num-steps", "32", "--num-minibatches", "2",
         "--total-timesteps", "128", "--torch-threads", "1", "--progress-interval", "1000"]


# --- run block -------------------------------------------------------------------------------
def test_checkpoint_interval_0_is_refused(capsys, monkeypatch):
    conftest.assert_one_line_error(pc, ["--checkpoint-interval", "0", "--save-model"],
                                   "--checkpoint-interval must be positive", capsys, monkeypatch)


def test_a_resume_refuses_another_seed(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    run_main(pc, SMALL + ["--run-name", "c", "--save-model"])
    capsys.readouterr()
    assert run_main(pc, SMALL + ["--seed", "2", "--resume", "runs/c/checkpoint.pt"]) == 2
    assert "seed" in capsys.readouterr().err


def test_default_run_folder_is_env_exp_seed_time(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    run_main(pc, SMALL + ["--seed", "7"])
    (name,) = os.listdir("runs")
    assert re.fullmatch(r"MiniGrid-Empty-5x5-v0__ppo_counts__7__\d{10}", name), name


@pytest.mark.parametrize("module", MINIGRID, ids=lambda m: m.__name__)
def test_the_scripts_tracker_window_is_100_episodes(module):
    tr = module.OptimalTracker(0.5)  # as Run builds it
    for i in range(99):
        tr.add(1.0, 10, i + 1)
    assert tr.frames_to_optimal is None
    tr.add(1.0, 10, 100)
    assert tr.frames_to_optimal == 100


def test_a_mean_exactly_at_the_optimal_return_reaches_it():
    tr = pc.OptimalTracker(0.5, window=100)
    for i in range(100):
        tr.add(0.5, 10, i + 1)
    assert tr.frames_to_optimal == 100 and tr.frames_to_95 == 100
    tr = pc.OptimalTracker(0.5, window=100)
    for i in range(100):
        tr.add(0.95 * 0.5, 10, i + 1)  # exactly 95%
    assert tr.frames_to_95 == 100 and tr.frames_to_optimal is None


def test_the_tracker_restores_its_episode_lengths():
    tr = pc.OptimalTracker(0.5, window=3)
    for length in (10, 20, 30):
        tr.add(0.0, length, 1)
    back = pc.OptimalTracker(0.5, window=3)
    back.load_state_dict(tr.state_dict())
    assert back.mean_length() == tr.mean_length() == 20.0


def test_a_second_signal_stops_at_once():
    run = types.SimpleNamespace(stop=False)
    pc.Run._on_signal(run, signal.SIGTERM, None)
    assert run.stop
    with pytest.raises(KeyboardInterrupt):
        pc.Run._on_signal(run, signal.SIGTERM, None)


def test_evaluation_samples_the_policy_not_its_argmax(tmp_path, monkeypatch):
    import torch

    actions, real_make_envs = [], pc.make_envs

    def make_envs(*a, **k):
        envs = real_make_envs(*a, **k)
        step = envs.step
        envs.step = lambda act: (actions.extend(np.asarray(act).tolist()), step(act))[1]
        return envs

    monkeypatch.setattr(pc, "make_envs", make_envs)
    args = pc.Args(env_id="MiniGrid-Empty-5x5-v0", num_envs=2)
    pc.evaluate(lambda obs: torch.zeros(len(obs), 7), args, str(tmp_path), torch.device("cpu"), 2)  # uniform
    assert len(set(actions)) > 1, set(actions)


def test_sps_counts_only_this_launchs_frames(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    run_main(pc, SMALL + ["--run-name", "c", "--save-model"])
    s = run_main(pc, SMALL + ["--total-timesteps", "256", "--resume", "runs/c/checkpoint.pt"])
    assert s["SPS"] * s["wall_time_s"] == pytest.approx(128, rel=0.2)


def test_the_summary_counts_every_episode_not_the_window(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(pc.OptimalTracker.__init__, "__defaults__", (2,))  # a window of 2
    s = run_main(pc, SMALL + ["--total-timesteps", "512", "--run-name", "e"])
    last = read_jsonl(tmp_path / "runs" / "e" / "metrics.jsonl")[-1]
    assert s["episodes"] == last["charts/episodes"] > 2


def test_wandb_run_is_finished_once(tmp_path, monkeypatch):
    import wandb

    monkeypatch.chdir(tmp_path)
    finished = []

    class FakeRun:
        summary = {}

        def log(self, row, step):
            pass

        def finish(self):
            finished.append(1)

    monkeypatch.setattr(wandb, "init", lambda **kw: FakeRun())
    run_main(pc, SMALL + ["--run-name", "w", "--track"])
    assert finished == [1]


def test_a_resume_writes_its_own_config(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    run_main(pc, SMALL + ["--run-name", "c", "--save-model"])
    run_main(pc, SMALL + ["--total-timesteps", "256", "--resume", "runs/c/checkpoint.pt"])
    config = json.loads((tmp_path / "runs" / "c" / "config.json").read_text())
    assert config["total_timesteps"] == 256 and config["resume"] == "runs/c/checkpoint.pt"


def test_a_resumed_run_reads_as_running_until_it_writes_its_summary(tmp_path, monkeypatch):
    """A finished run resumed to a larger budget drops its old summary.json (interrupted: false), so
    that run_grid and tables.py do not take it for finished while it trains on, or once it is killed."""
    monkeypatch.chdir(tmp_path)
    run_main(pc, SMALL + ["--run-name", "c", "--save-model"])
    summary = tmp_path / "runs" / "c" / "summary.json"
    assert summary.exists()
    seen, real_log = [], pc.Run.log
    monkeypatch.setattr(pc.Run, "log", lambda run, *a: (seen.append(summary.exists()), real_log(run, *a)))
    s = run_main(pc, SMALL + ["--total-timesteps", "256", "--resume", "runs/c/checkpoint.pt"])
    assert seen == [False, False] and s["global_step"] == 256
    assert json.loads(summary.read_text())["global_step"] == 256


def test_an_interrupted_run_is_not_evaluated(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    called = []
    monkeypatch.setattr(pc, "evaluate", lambda *a, **k: called.append(1) or {})
    real_log = pc.Run.log
    monkeypatch.setattr(pc.Run, "log", lambda run, *a: (real_log(run, *a), setattr(run, "stop", True)))
    s = run_main(pc, SMALL + ["--total-timesteps", "256", "--run-name", "c", "--eval-episodes", "2"])
    assert s["interrupted"] is True and s["updates"] == 1 and not called


# --- benchmarks --------------------------------------------------------------------------------
def test_index_equal_to_the_number_of_runs_is_one_line(tmp_path, capsys):
    grid = write_grid(tmp_path, [{"label": "a", "script": "ppo_counts.py", "flags": [],
                                  "envs": {"MiniGrid-Empty-5x5-v0": 256}, "seeds": [1, 2]}], "g")
    assert run_grid.main([grid, "--index", "2", "--dry-run"]) == 2
    assert "out of range" in capsys.readouterr().err


def test_the_runner_keeps_to_its_workers(tmp_path, monkeypatch):
    running, most = [], []

    class Proc:
        returncode = None

        def __init__(self):
            self.polls = 0

        def poll(self):
            self.polls += 1
            if self.polls > 3:
                self.returncode = 0
                if self in running:
                    running.remove(self)
            return self.returncode

    def start(*a):
        p = Proc()
        running.append(p)
        most.append(len(running))
        return p, str(tmp_path), "new"

    monkeypatch.setattr(run_grid, "start", start)
    monkeypatch.setattr(run_grid, "describe", lambda run_dir: "")
    runs = [run_grid.Run("x", "ppo_counts.py", "E", s, 100) for s in (1, 2, 3)]
    assert run_grid.run_local(runs, "g", str(tmp_path), 1, False, poll_s=0.0) == {r.name("g"): 0 for r in runs}
    assert max(most) == 1


def test_a_grids_own_torch_threads_are_kept(tmp_path):
    run = run_grid.Run("x", "ppo_counts.py", "E", 1, 100, ["--torch-threads", "4"])
    cmd = run_grid.command(run, "g", workers=2)
    assert cmd.count("--torch-threads") == 1 and cmd[cmd.index("--torch-threads") + 1] == "4"


def test_lowest_after_optimal_includes_the_row_at_the_crossing(tmp_path):
    env = "MiniGrid-KeyCorridorS3R3-v0"
    grid = write_grid(tmp_path, [{"label": "a", "script": "ppo_counts.py", "flags": [], "envs": {env: 1000},
                                  "seeds": [1]}], "g")
    run = tmp_path / "runs" / "g" / "a" / f"{env}__seed1"
    run.mkdir(parents=True)
    (run / "summary.json").write_text(json.dumps({"frames_to_optimal": 200, "frames_to_95_optimal": 100,
                                                  "total_timesteps": 1000, "global_step": 1000}))
    (run / "metrics.jsonl").write_text("".join(json.dumps({"global_step": g, "charts/episodic_return": r}) + "\n"
                                               for g, r in [(100, 0.2), (200, 0.91), (300, 0.95)]))
    (row,) = tables.per_run(grid, str(tmp_path))
    assert row[3]["lowest_after_optimal"] == 0.91


def test_unpack_checks_every_archive_before_it_unpacks_any(tmp_path):
    import io

    carry = tmp_path / "carry"
    carry.mkdir()
    for archive, name in (("a.tar.gz", "runs/g/x/config.json"), ("b.tar.gz", "ppo_counts.py")):
        with tarfile.open(carry / archive, "w:gz") as tar:
            member = tarfile.TarInfo(name)
            member.size = 2
            tar.addfile(member, io.BytesIO(b"{}"))
    with pytest.raises(SystemExit):
        carry_runs.unpack(str(carry), str(tmp_path / "new"))
    assert not (tmp_path / "new").exists()  # a.tar.gz (sorted first, good) was not unpacked either


def test_a_curve_keeps_its_last_point():
    x, ys = plots.on_common_axis([(np.array([0.0, 10.0]), np.array([0.0, 1.0])),
                                  (np.array([0.0, 5.0]), np.array([0.0, 1.0]))], 11)
    assert ys[0, -1] == 1.0 and ys[1, 5] == 1.0 and np.isnan(ys[1, 6])


def test_curves_hold_a_run_stopped_at_the_optimal_return(tmp_path, monkeypatch):
    env = "MiniGrid-MultiRoom-N7-S4-v0"
    grid = write_grid(tmp_path, [{"label": "a", "script": "ppo_counts.py", "flags": [], "envs": {env: 1e6},
                                  "seeds": [1, 2]}], "g")
    for seed in (1, 2):
        run = tmp_path / "runs" / "g" / "a" / f"{env}__seed{seed}"
        run.mkdir(parents=True)
        (run / "metrics.jsonl").write_text("".join(json.dumps({"global_step": 1000 * k, "charts/episodic_return": 0.1 * k})
                                                   + "\n" for k in range(1, 4 + 4 * seed)))
        (run / "summary.json").write_text(json.dumps({"interrupted": seed == 1, "optimal_return": 0.77,
                                                      "frames_to_optimal": 3000 if seed == 1 else None}))
    (tmp_path / "runs" / "g" / "a" / f"{env}__seed1" / "stopped_at_optimal").write_text("")
    holds, real = [], plots.on_common_axis
    monkeypatch.setattr(plots, "on_common_axis", lambda curves, points=200, hold=None: (holds.append(hold),
                                                                                       real(curves, points, hold))[1])
    plots.curves(grid, str(tmp_path), str(tmp_path / "png"))
    assert holds == [[True, False]]
