"""benchmarks/: the grid runner (local, resume, stop at optimal, SLURM script), the table
builder on hand-made run folders, and the plots."""
import io
import json
import os
import shutil
import signal
import subprocess
import sys
import time

import pytest

from conftest import ROOT

sys.path.insert(0, os.path.join(ROOT, "benchmarks"))
import plots  # noqa: E402
import run_grid  # noqa: E402
import tables  # noqa: E402

TINY = ["--num-envs", "4", "--num-steps", "32", "--num-minibatches", "2", "--progress-interval", "1000"]


def write_grid(tmp_path, experiments, name="tiny"):
    path = tmp_path / f"{name}.json"
    path.write_text(json.dumps({"name": name, "experiments": experiments}))
    return str(path)


def tiny_grid(tmp_path, budget=256, extra=()):
    return write_grid(tmp_path, [
        {"label": "counts", "script": "ppo_counts.py", "flags": TINY + list(extra),
         "envs": {"MiniGrid-Empty-5x5-v0": budget}, "seeds": [1, 2]},
    ])


def test_a_failed_run_makes_the_runner_fail(tmp_path, capsys):
    """A SLURM task or a CI job sees the exit status: a run that crashed must not read as done."""
    grid = tiny_grid(tmp_path, extra=["--num-steps", "0"])  # both runs stop at their argument check
    assert run_grid.main([grid, "--workers", "1", "--workdir", str(tmp_path)]) == 1
    assert "0 of 2 runs done; failed:" in capsys.readouterr().out


def test_runner_runs_a_grid_and_skips_finished_runs(tmp_path, capsys):
    grid = tiny_grid(tmp_path)
    assert run_grid.main([grid, "--workers", "2", "--workdir", str(tmp_path)]) == 0
    for seed in (1, 2):
        run = tmp_path / "runs" / "tiny" / "counts" / f"MiniGrid-Empty-5x5-v0__seed{seed}"
        summary = json.loads((run / "summary.json").read_text())
        assert summary["global_step"] == 256 and summary["seed"] == seed
        log = (run / "stdout.log").read_text()
        assert "--torch-threads 1" in log  # two workers share the cores
        assert "step 256/256" in log  # the script's own output went to the log
    out = capsys.readouterr().out
    assert out.count(" done tiny/counts/") == 2 and "2 of 2 runs done" in out
    # launched again: nothing to do
    assert run_grid.main([grid, "--workers", "2", "--workdir", str(tmp_path)]) == 0
    assert capsys.readouterr().out.count("skip") == 2


def test_a_damaged_summary_is_no_verdict(tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    (run / "summary.json").write_text('{"interrupted": fal')  # a script killed while writing it
    assert run_grid.status(str(run)) == "new"
    (run / "checkpoint.pt").write_bytes(b"")
    assert run_grid.status(str(run)) == "resume"


def test_the_optimal_marker_counts_only_with_a_summary_that_reached_it(tmp_path):
    """run_grid writes stopped_at_optimal before its SIGTERM; a run that died before writing its
    summary (an earlier launch's, or none) resumes, in the runner and in carry_runs."""
    sys.path.insert(0, os.path.join(ROOT, "benchmarks"))
    import carry_runs

    run = tmp_path / "run"
    run.mkdir()
    (run / "checkpoint.pt").write_bytes(b"")
    (run / "stopped_at_optimal").write_text("")
    for summary, verdict in ((None, "resume"), ({"interrupted": True, "frames_to_optimal": None}, "resume"),
                             ({"interrupted": True, "frames_to_optimal": 5000}, "done")):
        if summary is not None:
            (run / "summary.json").write_text(json.dumps(summary))
        assert run_grid.status(str(run)) == verdict
        assert carry_runs.finished(str(run)) == (verdict == "done")


def test_a_finished_run_whose_budget_is_not_a_whole_number_of_batches_is_done(tmp_path):
    # 3M frames in batches of 128 end at 2,999,936: relaunched, such a run was resumed for nothing,
    # and the empty launch's summary (wall time 0, SPS 0) replaced the run's
    run = tmp_path / "run"
    run.mkdir()
    (run / "checkpoint.pt").write_bytes(b"")
    summary = {"interrupted": False, "global_step": 2_999_936, "total_timesteps": 3_000_000}
    (run / "summary.json").write_text(json.dumps(summary))
    assert run_grid.status(str(run)) == "done"
    (run / "summary.json").write_text(json.dumps({**summary, "interrupted": True}))
    assert run_grid.status(str(run)) == "resume"
    del summary["interrupted"]  # as carry_runs reads it: a summary that does not say is not finished
    (run / "summary.json").write_text(json.dumps(summary))
    assert run_grid.status(str(run)) == "resume"


def test_runner_resumes_an_interrupted_run(tmp_path, capsys, monkeypatch):
    grid = tiny_grid(tmp_path, budget=512)
    run = tmp_path / "runs" / "tiny" / "counts" / "MiniGrid-Empty-5x5-v0__seed1"
    # a run interrupted after 2 updates: its checkpoint and an interrupted summary
    cmd = run_grid.command(run_grid.expand(run_grid.load_grid(grid))[0], "tiny", 1)
    cmd[cmd.index("--total-timesteps") + 1] = "256"
    subprocess.run(cmd, cwd=tmp_path, check=True, capture_output=True)
    summary = json.loads((run / "summary.json").read_text())
    summary["interrupted"] = True
    (run / "summary.json").write_text(json.dumps(summary))
    assert run_grid.status(str(run)) == "resume"
    monkeypatch.chdir(tmp_path.parent)  # a relative --workdir: the run starts in it, so --resume must not be relative
    assert run_grid.main([grid, "--workers", "1", "--workdir", tmp_path.name, "--seeds", "1"]) == 0
    assert "--resume" in (run / "stdout.log").read_text()
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert [r["update"] for r in rows] == [1, 2, 3, 4]  # went on from update 2
    assert run_grid.status(str(run)) == "done"


def test_a_sigterm_to_the_runner_stops_its_runs_with_a_checkpoint(tmp_path):
    """A cluster's time limit or a kill: the runner passes the signal on and waits, so no run goes on
    alone (orphaned, a core busy and nobody to stop it) and each can be resumed."""
    grid = tiny_grid(tmp_path, budget=50_000_000)
    run = tmp_path / "runs" / "tiny" / "counts" / "MiniGrid-Empty-5x5-v0__seed1"
    runner = subprocess.Popen([sys.executable, os.path.join(ROOT, "benchmarks", "run_grid.py"), grid, "--workers", "1",
                               "--workdir", str(tmp_path), "--seeds", "1"], stdout=subprocess.DEVNULL)
    try:
        deadline = time.time() + 120
        while time.time() < deadline and not (run / "metrics.jsonl").is_file():
            time.sleep(0.5)
        runner.send_signal(signal.SIGTERM)
        runner.wait(timeout=120)
        summary = json.loads((run / "summary.json").read_text())
        assert summary["interrupted"] is True and (run / "checkpoint.pt").is_file()
        assert run_grid.status(str(run)) == "resume"
    finally:
        runner.kill()
        subprocess.run(["pkill", "-f", str(tmp_path)], check=False)  # an orphan, had the runner left one


def test_runner_stops_a_run_at_the_optimal_return(tmp_path, monkeypatch, capsys):
    # Empty-5x5 with a tiny "optimal" return is reached as soon as 100 episodes are in
    grid = tiny_grid(tmp_path, budget=2_000_000, extra=["--optimal-return", "0.01"])
    t0 = time.time()
    assert run_grid.main([grid, "--workers", "2", "--workdir", str(tmp_path), "--stop-at-optimal"]) == 0
    assert time.time() - t0 < 300
    run = tmp_path / "runs" / "tiny" / "counts" / "MiniGrid-Empty-5x5-v0__seed1"
    summary = json.loads((run / "summary.json").read_text())
    assert summary["interrupted"] and summary["global_step"] < 2_000_000
    assert summary["frames_to_optimal"] is not None
    assert (run / "stopped_at_optimal").exists() and run_grid.status(str(run)) == "done"


def test_runner_reads_the_optimal_line_of_the_last_launch_only(tmp_path):
    log = tmp_path / "stdout.log"
    assert not run_grid.reached_optimal(str(tmp_path))  # no log yet
    log.write_text("$ python ppo_counts.py\n[ 1.0%] step 2,048 | return 0.9\n")
    assert not run_grid.reached_optimal(str(tmp_path))  # a mean of 0.9 is not the tracker's crossing
    log.write_text(log.read_text() + "optimal return 0.9 reached at step 4,096\n")
    assert run_grid.reached_optimal(str(tmp_path))
    log.write_text(log.read_text() + "$ python ppo_counts.py --resume x\n[ 2.0%] step 6,144\n")
    assert not run_grid.reached_optimal(str(tmp_path))  # that was an earlier launch


def test_runner_starts_a_launch_on_a_new_line(tmp_path, monkeypatch):
    """A run killed mid-line (SIGKILL, out of memory) leaves no newline: the next launch's header
    must still start a line, or reached_optimal would read an earlier launch's."""
    run = run_grid.Run("x", "ppo_counts.py", "MiniGrid-Empty-5x5-v0", 1, 1000)
    run_dir = tmp_path / "runs" / run.name("g")
    run_dir.mkdir(parents=True)
    (run_dir / "stdout.log").write_text("$ python a\noptimal return 0.9 reached at step 4,096\n[ 9.0%] ste")
    monkeypatch.setattr(run_grid.subprocess, "Popen", lambda *a, **k: None)
    run_grid.start(run, "g", str(tmp_path), 1, "python", ())
    assert (run_dir / "stdout.log").read_text().splitlines()[-1].startswith("$ python ")
    assert not run_grid.reached_optimal(str(run_dir))
    run_grid.start(run, "g", str(tmp_path), 1, "python", ())  # after a whole line: no blank one
    assert "" not in (run_dir / "stdout.log").read_text().splitlines()


def test_runner_signals_a_run_that_reached_the_optimal_return_once(tmp_path, monkeypatch):
    """A second SIGTERM would stop the script at once, before its summary is written."""
    class SlowToStop:  # still running for a few polls after the signal
        signals, polls, returncode = [], 0, None

        def poll(self):
            self.polls += 1
            if self.polls > 6:
                self.returncode = 0
            return self.returncode

        def send_signal(self, sig):
            self.signals.append(sig)

    proc = SlowToStop()
    run = run_grid.Run("x", "ppo_counts.py", "MiniGrid-Empty-5x5-v0", 1, 1000)
    monkeypatch.setattr(run_grid, "start", lambda *a: (proc, str(tmp_path), "new"))
    monkeypatch.setattr(run_grid, "reached_optimal", lambda run_dir: True)
    monkeypatch.setattr(run_grid, "describe", lambda run_dir: "")
    assert run_grid.run_local([run], "g", str(tmp_path), 1, True, poll_s=0.0) == {run.name("g"): 0}
    assert proc.signals == [signal.SIGTERM]


def test_budget_scaling_and_selection(tmp_path):
    grid = run_grid.load_grid(os.path.join(ROOT, "benchmarks", "grids", "ch4_scaling.json"))
    runs = run_grid.expand(grid)
    assert len(runs) == 12 * 5 * 3
    small = run_grid.expand(grid, budget_scale=0.1, only=["RIDE_ep"], envs=["MiniGrid-KeyCorridorS3R3-v0"], seeds=[2])
    assert [(r.label, r.env_id, r.seed, r.budget) for r in small] == [
        ("RIDE_ep", "MiniGrid-KeyCorridorS3R3-v0", 2, 3_000_000)]
    assert run_grid.expand(grid, max_timesteps=1000)[0].budget == 1000


@pytest.mark.parametrize("name", sorted(os.listdir(os.path.join(ROOT, "benchmarks", "grids"))))
def test_every_grid_file_loads_and_its_flags_parse(name):
    grid = run_grid.load_grid(os.path.join(ROOT, "benchmarks", "grids", name))
    import importlib

    for exp in grid["experiments"]:
        module = importlib.import_module(exp["script"][:-3])
        for env_id in exp["envs"]:
            args = module.tyro.cli(module.Args, args=["--env-id", env_id] + exp["flags"])
            module.check_args(args)  # a valid configuration, before any run starts


def test_bad_grid_input_is_one_line(tmp_path, capsys):
    assert run_grid.main([str(tmp_path / "nope.json")]) == 2
    assert "cannot read grid file" in capsys.readouterr().err
    bad = write_grid(tmp_path, [{"label": "x", "script": "ppo_nothing.py", "envs": {}, "seeds": [1]}], "bad")
    assert run_grid.main([bad]) == 2
    assert "no script ppo_nothing.py" in capsys.readouterr().err
    assert run_grid.main([tiny_grid(tmp_path), "--index", "5"]) == 2
    assert "out of range" in capsys.readouterr().err


def test_a_changed_budget_is_noted_where_a_schedule_follows_it(capsys):
    """Eq. 4.7's F (and --anneal-lr) is the run's --total-timesteps: under --max-timesteps or
    --budget-scale such a run decays faster than the grid's setup, and run_grid says so."""
    grid = os.path.join(ROOT, "benchmarks", "grids", "ch4_beta.json")
    assert run_grid.main([grid, "--dry-run", "--only", "COUNTS_pd", "COUNTS_s"]) == 0
    assert "note" not in capsys.readouterr().err  # the grid's own budgets
    assert run_grid.main([grid, "--dry-run", "--only", "COUNTS_pd", "COUNTS_s", "--max-timesteps", "1000"]) == 0
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 1 and "COUNTS_pd's parametric beta" in err[0] and "1,000 frames here" in err[0], err
    tiny = {"name": "t", "experiments": [{"label": "lr", "script": "ppo_counts.py", "flags": ["--anneal-lr"],
                                          "envs": {"E": 100}, "seeds": [1]}]}
    assert run_grid.schedule_notes(tiny, run_grid.expand(tiny, budget_scale=0.5))[0].startswith(
        "run_grid.py: note: lr's --anneal-lr follows the run's budget, 50 frames")


def test_slurm_script(tmp_path, capsys):
    grid = os.path.join(ROOT, "benchmarks", "grids", "repo_checks.json")
    assert run_grid.main([grid, "--slurm", "--dry-run", "--workdir", str(tmp_path), "--partition", "cpu",
                          "--budget-scale", "0.5", "--stop-at-optimal", "--max-parallel", "4"]) == 0
    script = capsys.readouterr().out
    n = len(run_grid.expand(run_grid.load_grid(grid)))
    assert script.startswith("#!/bin/bash\n")
    assert f"#SBATCH --array=0-{n - 1}%4" in script
    assert "#SBATCH --partition=cpu" in script and "#SBATCH --cpus-per-task=2" in script
    assert '--index "$SLURM_ARRAY_TASK_ID"' in script and "--budget-scale 0.5" in script
    assert "--stop-at-optimal" in script
    assert subprocess.run(["bash", "-n"], input=script, text=True).returncode == 0  # valid bash
    # a filtered array: each task must expand the same filtered list, or task i runs another run
    assert run_grid.main([grid, "--slurm", "--dry-run", "--workdir", str(tmp_path), "--only", "BeBold", "RND_1st",
                          "--envs", "MiniGrid-KeyCorridorS4R3-v0", "--seeds", "2", "3", "--max-timesteps", "1000"]) == 0
    script = capsys.readouterr().out
    assert "#SBATCH --array=0-1\n" in script  # BeBold on KS4R3, seeds 2 and 3
    for part in ("--only BeBold RND_1st", "--envs MiniGrid-KeyCorridorS4R3-v0", "--seeds 2 3", "--max-timesteps 1000"):
        assert part in script, part


def test_an_array_task_runs_exactly_its_run(tmp_path):
    grid = tiny_grid(tmp_path)
    assert run_grid.main([grid, "--index", "1", "--workdir", str(tmp_path)]) == 0
    runs = tmp_path / "runs" / "tiny" / "counts"
    assert sorted(os.listdir(runs)) == ["MiniGrid-Empty-5x5-v0__seed2"]


@pytest.mark.skipif(shutil.which("sbatch") is None or shutil.which("slurmctld") is None,
                    reason="SLURM is not installed here")
def test_a_real_slurm_submission(tmp_path):
    from slurm_local import local_slurm

    grid = tiny_grid(tmp_path)
    with local_slurm(tmp_path / "slurm") as env:
        out = subprocess.run([sys.executable, os.path.join(ROOT, "benchmarks", "run_grid.py"), grid, "--slurm",
                              "--workdir", str(tmp_path), "--cpus-per-task", "1", "--mem", "500M", "--time", "00:10:00"],
                             capture_output=True, text=True, env=env, timeout=60)
        assert out.returncode == 0 and "Submitted batch job" in out.stdout, out.stdout + out.stderr
        deadline = time.time() + 300
        summaries = [tmp_path / "runs" / "tiny" / "counts" / f"MiniGrid-Empty-5x5-v0__seed{s}" / "summary.json" for s in (1, 2)]
        while time.time() < deadline and not all(p.exists() for p in summaries):
            time.sleep(2)
        assert all(p.exists() for p in summaries), os.listdir(tmp_path / "runs" / "slurm")


# Tables ---------------------------------------------------------------------------------------
def fake_run(root, grid, label, env_id, seed, opt, p95, budget=1_000_000):
    run = root / "runs" / grid / label / f"{env_id}__seed{seed}"
    run.mkdir(parents=True)
    (run / "summary.json").write_text(json.dumps({
        "frames_to_optimal": opt, "frames_to_95_optimal": p95, "total_timesteps": budget, "global_step": budget,
        "optimal_return": 0.77}))
    return run


def test_table_cells_reached_only_95_and_never(tmp_path):
    env = "MiniGrid-MultiRoom-N7-S4-v0"
    grid = write_grid(tmp_path, [
        {"label": "reached", "script": "ppo_counts.py", "flags": [], "envs": {env: 1_000_000}, "seeds": [1, 2]},
        {"label": "only95", "script": "ppo_counts.py", "flags": [], "envs": {env: 1_000_000}, "seeds": [1, 2]},
        {"label": "never", "script": "ppo_counts.py", "flags": [], "envs": {env: 1_000_000}, "seeds": [1, 2]},
        {"label": "partial", "script": "ppo_counts.py", "flags": [], "envs": {env: 1_000_000}, "seeds": [1, 2, 3]},
        {"label": "missing", "script": "ppo_counts.py", "flags": [], "envs": {env: 1_000_000}, "seeds": [1]},
        {"label": "running", "script": "ppo_counts.py", "flags": [], "envs": {env: 1_000_000}, "seeds": [1, 2, 3]},
        {"label": "stopped", "script": "ppo_counts.py", "flags": [], "envs": {env: 1_000_000}, "seeds": [1]},
        {"label": "budgets", "script": "ppo_counts.py", "flags": [], "envs": {env: 1_000_000}, "seeds": [1, 2]},
        {"label": "atopt", "script": "ppo_counts.py", "flags": [], "envs": {env: 1_000_000}, "seeds": [1]},
        {"label": "noopt", "script": "ppo_counts.py", "flags": [], "envs": {env: 1_000_000}, "seeds": [1]},
        {"label": "half", "script": "ppo_counts.py", "flags": [], "envs": {env: 1_000_000}, "seeds": [1, 2]},
    ], "hand")
    run = fake_run(tmp_path, "hand", "atopt", env, 1, 700_000, 500_000)  # stopped by run_grid at optimal
    summary = json.loads((run / "summary.json").read_text())
    (run / "summary.json").write_text(json.dumps({**summary, "interrupted": True, "global_step": 710_000}))
    (run / "stopped_at_optimal").write_text("")
    run = fake_run(tmp_path, "hand", "noopt", env, 1, None, None)  # no optimal return (MN12S10)
    summary = json.loads((run / "summary.json").read_text())
    (run / "summary.json").write_text(json.dumps({**summary, "optimal_return": None}))
    fake_run(tmp_path, "hand", "half", env, 1, 400_000, 300_000)
    run = fake_run(tmp_path, "hand", "half", env, 2, 600_000, 500_000)
    (run / "summary.json").write_text((run / "summary.json").read_text()[:30])  # killed while writing it
    # interrupted after it reached the optimal return (no run_grid marker): a result, not unfinished
    run = fake_run(tmp_path, "hand", "stopped", env, 1, 800_000, 600_000)
    summary = json.loads((run / "summary.json").read_text())
    (run / "summary.json").write_text(json.dumps({**summary, "interrupted": True, "global_step": 810_000}))
    for seed, budget in ((1, 1_000_000), (2, 2_000_000)):  # never reached, under two budgets: the larger
        run = fake_run(tmp_path, "hand", "budgets", env, seed, None, None)
        summary = json.loads((run / "summary.json").read_text())
        (run / "summary.json").write_text(json.dumps({**summary, "total_timesteps": budget}))
    fake_run(tmp_path, "hand", "reached", env, 1, 500_000, 400_000)
    fake_run(tmp_path, "hand", "reached", env, 2, 700_000, 500_000)
    fake_run(tmp_path, "hand", "only95", env, 1, None, 800_000)
    fake_run(tmp_path, "hand", "only95", env, 2, 900_000, 600_000)
    fake_run(tmp_path, "hand", "never", env, 1, None, None)
    fake_run(tmp_path, "hand", "never", env, 2, None, 900_000)
    fake_run(tmp_path, "hand", "partial", env, 1, 300_000, 200_000)
    fake_run(tmp_path, "hand", "running", env, 1, 500_000, 400_000)
    # stopped mid-run; and with run_grid's optimal marker but a summary without the frames to optimal
    # (the run died after the marker, before its stop wrote the summary): both unfinished
    for seed, marker in ((2, False), (3, True)):
        run = fake_run(tmp_path, "hand", "running", env, seed, None, 300_000)
        summary = json.loads((run / "summary.json").read_text())
        (run / "summary.json").write_text(json.dumps({**summary, "interrupted": True, "global_step": 400_000}))
        if marker:
            (run / "stopped_at_optimal").write_text("")
    _, envs, rows = tables.build(grid, str(tmp_path), thesis_path=str(tmp_path / "none.json"))
    cells = {label: c[env][0] for label, c, _ in rows}
    assert cells == {"reached": "0.60 (0.45)", "only95": "> 1 (0.70) [1/2 reached]", "never": "> 1", "partial": "0.30 (0.20) [1/3 seeds]",
                     "missing": "-", "running": "0.50 (0.40) [1/3 seeds] [2 unfinished]", "stopped": "0.80 (0.60)",
                     "budgets": "> 2", "atopt": "0.70 (0.50)", "noopt": "n/a (no optimal return)",
                     "half": "0.40 (0.30) [1/2 seeds] [1 unfinished]"}
    md = tables.markdown(*tables.build(grid, str(tmp_path), thesis_path=str(tmp_path / "none.json")))
    assert md.splitlines()[0] == "| experiment | MN7S4 |" and "| reached | 0.60 (0.45) |" in md
    csv_rows = tables.csv_text(*tables.build(grid, str(tmp_path))).splitlines()
    assert csv_rows[1].startswith("reached,MiniGrid-MultiRoom-N7-S4-v0,0.60 (0.45),2,2,0.6,0.45,1.0,0.5000 0.7000")


def test_per_run_table_gives_the_lowest_return_after_optimal(tmp_path, capsys):
    env = "MiniGrid-KeyCorridorS3R3-v0"
    grid = write_grid(tmp_path, [{"label": "raw", "script": "ppo_ride.py", "flags": [], "envs": {env: 1_000_000},
                                  "seeds": [1, 2, 3]}], "hand")
    logged = [(100, 0.2), (200, 0.91), (300, 0.5), (400, 0.8)]  # reached at 200, collapsed to 0.5
    run = fake_run(tmp_path, "hand", "raw", env, 1, 200, 150)
    (run / "metrics.jsonl").write_text("".join(json.dumps({"global_step": g, "charts/episodic_return": r}) + "\n"
                                               for g, r in logged) + '{"global_step": 5')  # killed mid-line
    summary = json.loads((run / "summary.json").read_text())
    (run / "summary.json").write_text(json.dumps({**summary, "final_episodic_return": 0.8}))
    fake_run(tmp_path, "hand", "raw", env, 2, None, None)
    rows = tables.per_run(grid, str(tmp_path))
    assert [(seed, n["lowest_after_optimal"], n["optimal_M"]) for _, _, seed, n in rows] == [
        (1, 0.5, 0.0002), (2, None, None)]
    assert tables.main([grid, "--workdir", str(tmp_path), "--per-run"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[2] == "| raw | KS3R3 | 1 | 1.00 | 0.00 | 0.00 | 0.800 | 0.500 |" and out[3].endswith("| - | - |")


def test_table_puts_the_thesis_numbers_beside(tmp_path, capsys):
    env = "MiniGrid-MultiRoom-N7-S4-v0"
    grid = write_grid(tmp_path, [{"label": "COUNTS_ep", "script": "ppo_counts.py", "flags": [], "envs": {env: 1e6},
                                  "seeds": [1]}], "ch4_scaling")
    fake_run(tmp_path, "ch4_scaling", "COUNTS_ep", env, 1, 600_000, 300_000)
    assert tables.main([grid, "--workdir", str(tmp_path), "--out", str(tmp_path / "out")]) == 0
    md = (tmp_path / "out" / "ch4_scaling.md").read_text()
    assert "| experiment | MN7S4 | MN7S4 thesis |" in md and "| COUNTS_ep | 0.60 (0.30) | 0.76 (0.56) |" in md
    assert (tmp_path / "out" / "ch4_scaling.csv").read_text().strip().endswith("0.76 (0.56)")


# Plots ----------------------------------------------------------------------------------------
def test_curves_and_heatmaps_are_written(tmp_path):
    import numpy as np

    env = "MiniGrid-MultiRoom-N7-S4-v0"
    grid = write_grid(tmp_path, [{"label": "a", "script": "ppo_counts.py", "flags": [], "envs": {env: 1e6},
                                  "seeds": [1, 2]}], "curves")
    for seed, slope in ((1, 1.0), (2, 0.5)):
        run = fake_run(tmp_path, "curves", "a", env, seed, None, None)
        with open(run / "metrics.jsonl", "w") as f:
            f.write(json.dumps({"global_step": 0, "charts/episodic_return": float("nan")}) + "\n")
            for k in range(1, 11):
                f.write(json.dumps({"global_step": 1000 * k, "charts/episodic_return": slope * k / 10}) + "\n")
            f.write('{"global_step": 11000, "charts/epis')  # a run killed while writing its last line
    written = plots.curves(grid, str(tmp_path), str(tmp_path / "png"))
    assert [os.path.basename(p) for p in written] == ["curves__MN7S4.png"]
    assert open(written[0], "rb").read(8) == b"\x89PNG\r\n\x1a\n"
    frames, returns = plots.load_curve(tmp_path / "runs" / "curves" / "a" / f"{env}__seed1")
    assert frames[0] == 1000 and returns[-1] == 1.0  # the NaN row before any episode is dropped
    x, ys = plots.on_common_axis([(np.array([0.0, 10.0]), np.array([0.0, 1.0])), (np.array([0.0, 5.0]), np.array([0.0, 1.0]))], 11)
    assert ys[0, 5] == pytest.approx(0.5) and np.isnan(ys[1, 6])  # a shorter run ends, it is not extended
    x, ys = plots.on_common_axis([(np.array([0.0, 10.0]), np.array([0.0, 1.0])),
                                  (np.array([0.0, 5.0]), np.array([0.0, 1.0]))], 11, hold=[False, True])
    assert ys[1, 10] == 1.0  # one stopped at the optimal return holds it
    solved = fake_run(tmp_path, "curves", "b", env, 1, None, None)
    assert not plots.solved(solved)
    (solved / "stopped_at_optimal").write_text("")
    assert not plots.solved(solved)  # the marker alone: it may have died before its summary
    (solved / "summary.json").write_text(json.dumps({"interrupted": True, "frames_to_optimal": 5000}))
    assert plots.solved(solved)
    mean, lo, hi = plots.band(np.array([[0.0, 1.0], [2.0, np.nan], [4.0, np.nan]]))  # the thesis's mean +- std
    assert mean.tolist() == [2.0, 1.0] and lo[0] == pytest.approx(2 - np.sqrt(8 / 3)) and hi[1] == 1.0
    np.save(tmp_path / "visits_agent0.npy", np.arange(30 * 26).reshape(30, 26))
    np.save(tmp_path / "not_a_map.npy", np.arange(5))
    png = plots.heatmaps(str(tmp_path), str(tmp_path / "maps"))
    assert [os.path.basename(p) for p in png] == ["visits_agent0.png"]


def _flag_values(flags):
    return {a: b for a, b in zip(flags, flags[1:] + [None]) if a.startswith("--")}


@pytest.mark.parametrize("name, steps, minibatch", [
    ("ch5_fig5_4.json", "128", "32"), ("ch5_im_variants.json", "128", "32"), ("ch5_fig5_7.json", "128", "32"),
    ("ch5_fig5_8.json", "2048", "512"), ("ch5_ratios.json", "2048", "512"),
])
def test_chapter_5_grids_run_the_thesis_setup(name, steps, minibatch):
    """Sec. 5.4: one agent, T = 128, 4 minibatches of 32, lr 1e-4, c2 0.01, tanh MLPs; Sec. 5.4.5:
    T = 2048 with 4 minibatches of 512 (Figs. 5.8, 5.9)."""
    runs = run_grid.expand(run_grid.load_grid(os.path.join(ROOT, "benchmarks", "grids", name)))
    assert runs
    for run in runs:
        f = _flag_values(run.flags)
        assert (f["--num-envs"], f["--num-steps"], f["--num-minibatches"]) == ("1", steps, "4"), run.flags
        assert int(steps) // int(f["--num-minibatches"]) == int(minibatch)
        assert (f["--learning-rate"], f["--ent-coef"], f["--activation"]) == ("1e-4", "0.01", "tanh")
        assert f["--vf-coef"] == "0.5"  # c1 of Eq. 2.22 (the scripts' default is 0.25)


@pytest.mark.parametrize("name", ["ch4_beta.json", "ch4_networks.json", "ch4_scaling.json"])
def test_chapter_4_grids_use_raw_bonuses(name):
    """The thesis's ch. 4 runs: no Eq. 3.7 in RND, no Eq. 3.6 anywhere (beta was searched on raw bonuses)."""
    for run in run_grid.expand(run_grid.load_grid(os.path.join(ROOT, "benchmarks", "grids", name))):
        if run.script == "ppo_rnd.py":
            assert {"--no-rnd-obs-norm", "--no-int-reward-norm"} <= set(run.flags)
        if run.script == "ppo_ride.py":
            assert "--no-int-reward-norm" in run.flags
        assert "--int-reward-norm" not in run.flags
        assert _flag_values(run.flags)["--vf-coef"] == "0.5"  # c1 of Eq. 2.22 (the scripts' default is 0.25)
        if run.script in ("ppo_rnd.py", "ppo_ride.py", "ppo_icm.py"):  # the raw 7x7x3 codes, as the thesis's code
            assert "--im-thesis-nets" in run.flags
        flags = _flag_values(run.flags)
        if flags.get("--beta-schedule") == "adaptive":  # Table 4.2's G: the bonus before the episodic factor
            assert run.script == "ppo_ride.py" and "--adaptive-raw-bonus" in run.flags or flags["--episodic-scaling"] == "none"


def test_small_mazes_runs_both_variants_and_reads_the_return_at_a_frame(tmp_path, capsys, monkeypatch):
    import small_mazes

    monkeypatch.chdir(tmp_path)
    small_mazes.main(["ppo_counts", "--rooms", "3", "--frames", "4096", "--at", "2048", "--seeds", "1",
                      "--a", "--num-envs 4 --num-minibatches 2", "--b", "--num-envs 4 --num-minibatches 2 --beta 0"])
    rows = [json.loads(line) for line in capsys.readouterr().out.splitlines() if line.startswith("{")]
    assert [(r["variant"], r["seed"]) for r in rows] == [("a", 1), ("b", 1)]
    metrics = tmp_path / "m.jsonl"
    metrics.write_text("\n".join(json.dumps({"global_step": g, "charts/episodic_return": r})
                                 for g, r in [(1000, float("nan")), (2000, 0.25), (3000, 0.5)]) + "\n"
                       + json.dumps({"global_step": 2200, "eval/episodic_return": 0.9}) + "\n")  # an eval row
    assert small_mazes.return_at(str(metrics), 2500) == 0.25
    assert small_mazes.return_at(str(metrics), 3000) == 0.5


def test_random_agent_hetero_counts_games_and_wins(monkeypatch, capsys):
    import random_agent_hetero as rah

    row = rah.play(3, True, games=2, seed=1, max_steps=20)  # 20 steps never reach the goal
    assert (row["games"], row["success_rate"], row["success_through_shortcut"]) == (2, 0.0, 0.0)
    row = rah.totals(4, 2, 1, [300, 200])  # 2 of 4 won, 1 of them through the shortcut
    assert (row["success_rate"], row["success_through_shortcut"], row["mean_steps_of_successes"]) == (0.5, 0.25, 250)
    assert row["standard_error"] == pytest.approx((0.5 * 0.5 / 4) ** 0.5)
    rah.main(["--games", "1", "--max-steps", "5"])
    assert json.loads(capsys.readouterr().out.splitlines()[-1])["games"] == 1
    caps = {}  # the default cap is the training script's for that setup (thesis: 2100 in Setups 1, 2)
    monkeypatch.setattr(rah, "play", lambda setup, skilled, games, seed, max_steps, report:
                        caps.update({setup: max_steps}))
    for setup in (1, 2, 3):
        rah.main(["--setup", str(setup)])
    assert caps == {1: 2100, 2: 2100, 3: 2600}


def test_the_reproduction_queue_names_runnable_grids(capsys):
    """Every run_grid line of benchmarks/reproduction_queue.sh expands to runs (checked with --dry-run)."""
    import shlex

    text = open(os.path.join(ROOT, "benchmarks", "reproduction_queue.sh")).read().replace("\\\n", " ")
    env = {"MN7S4": "MiniGrid-MultiRoom-N7-S4-v0", "MN7S8": "MiniGrid-MultiRoom-N7-S8-v0"}
    lines = [line.strip() for line in text.splitlines() if line.strip().startswith('"${G[@]}" ')]
    assert lines
    for line in lines:
        words = [w for w in shlex.split(line)[1:] if w != "${W[@]}"]
        argv = [env.get(w, w) for w in words]
        assert run_grid.main(argv + ["--dry-run"]) == 0, line
        assert "ppo_" in capsys.readouterr().out, line  # at least one run listed


def test_table33_reads_hetero_runs_beside_the_thesis(tmp_path, capsys):
    """A running run's marks come from metrics.jsonl (the first update at or above them, with 100
    episodes in the window), a finished one's from summary.json; unreached marks read '> N'; a run
    is named and set beside the thesis's row as Table 3.3 names it; a line or summary half written
    by a killed run is left out."""
    sys.path.insert(0, os.path.join(ROOT, "benchmarks"))
    import table33

    def run(name, config, rows, summary=None, **flags):
        d = tmp_path / name
        d.mkdir()
        (d / "config.json").write_text(json.dumps({"config": config, **flags}))
        (d / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
        if summary is not None:
            (d / "summary.json").write_text(summary if isinstance(summary, str) else json.dumps(summary))
        return str(d)

    def r(ep_s, sr_s, opt, ep_n, sr_n, steps=(float("nan"), 500.0)):
        return {"skilled/episodes": ep_s, "skilled/success_rate": sr_s, "skilled/success_rate_opt": opt,
                "non_skilled/episodes": ep_n, "non_skilled/success_rate": sr_n,
                "skilled/steps_to_goal": steps[0], "non_skilled/steps_to_goal": steps[1]}
    # 0.95 at 50 episodes does not count (no full window); skilled reaches 0.9 at 150, non-skilled at 120
    running = run("cc", "CC_CC_sh_action_filter", [r(50, 0.95, 0.9, 40, 0.95), r(110, 0.85, 0.1, 120, 0.9),
                                                    r(150, 0.91, 0.5, 160, 0.99, (420.5, 480.25))])
    done = run("ic", "IC_IC", [r(300, 0.2, 0.0, 300, 0.3)], summary={
        "interrupted": False,
        "skilled": {"episodes_to_90_success": None, "episodes_to_80_success_opt": None, "steps_to_goal": 1200.0},
        "non_skilled": {"episodes_to_90_success": 2, "steps_to_goal": 999.0}})
    # an interrupted run's summary is not the end: it is read from metrics.jsonl, as a running one;
    # a window of exactly 100 episodes counts
    stopped = run("stopped", "CC_IC", [r(99, 0.95, 0.0, 99, 0.1), r(100, 0.9, 0.0, 100, 0.2)], summary={
        "interrupted": True,
        "skilled": {"episodes_to_90_success": 7, "episodes_to_80_success_opt": 7, "steps_to_goal": 1.0},
        "non_skilled": {"episodes_to_90_success": 7, "steps_to_goal": 1.0}})
    # since Dec 18 2026 the script logs its own counts: after a resume its window rule can leave a
    # crossing in the rows uncounted (None here), and the table follows the script
    resumed = run("resumed", "PPO", [{**r(150, 0.91, 0.0, 150, 0.95), "skilled/episodes_to_90_success": None,
                                      "non_skilled/episodes_to_90_success": 140,
                                      "skilled/episodes_to_80_success_opt": None}])
    # killed while writing: the last metrics line and the summary are cut short
    off = run("off", "CC_CC_sh_action", [r(120, 0.95, 0.0, 120, 0.5)], summary='{"interrupted": fa',
              curiosity_off_after_episodes=1000)
    with open(os.path.join(off, "metrics.jsonl"), "a") as f:
        f.write('{"skilled/episodes": 13')
    six = run("six", "IC_IC", [r(10, 0.0, 0.0, 10, 0.0)], num_envs_per_agent=6)
    png = tmp_path / "plots" / "t.png"
    lines = table33.main([running, done, stopped, resumed, off, six, "--out", str(png)])
    assert "| PPO (running) | > 150 | 140 | > 150 |" in "\n".join(lines), lines
    assert lines[2] == "| CC_CC_sh_action_filter (running) | 150 | 120 | > 150 | 420.5 | 480.2 |"
    assert lines[3].startswith("| CC_CC_sh_action_filter, thesis | 1208 | 858 | 2378 |")
    assert lines[4] == "| IC_IC_3r | > 300 | 2 | > 300 | 1200.0 | 999.0 |"
    assert lines[5].startswith("| IC_IC_3r, thesis | >= 6000 | >= 6000 | >= 6000 |")
    assert lines[6] == "| CC_IC (running) | 100 | > 100 | > 100 | - | 500.0 |"
    assert lines[9] == "| CC_CC_sh_action_1000 (running) | 120 | > 120 | > 120 | - | 500.0 |"
    assert lines[10].startswith("| CC_CC_sh_action_1000, thesis | 1213 | 937 | >= 6000 | 314.45")
    assert lines[11].startswith("| IC_IC_6r (running) |") and lines[12].startswith("| IC_IC_6r, thesis |")
    assert png.stat().st_size > 10_000
    with pytest.raises(SystemExit):
        table33.main([str(tmp_path / "nothing")])


@pytest.mark.parametrize("script", ["ppo_rnd.py", "ppo_ride.py", "ppo_icm.py"])
def test_the_docstrings_thesis_setting_is_what_the_chapter_4_grids_run(script):
    """The thesis's setting is one command away: the flags a script's docstring names for it are in
    every chapter 4 grid experiment of that script."""
    import re

    doc = open(os.path.join(ROOT, script)).read().split('"""')[1]
    text = " ".join(doc.split())
    m = re.search(r"The thesis's ch\. 4 runs \(benchmarks/grids/\) pass ((?:--[\w-]+(?: \d+(?:\.\d+)?)? ?)+)", text)
    assert m, f"{script}: no line naming the thesis's ch. 4 setting"
    named = m.group(1).split()
    seen = 0
    for grid in ("ch4_scaling", "ch4_beta", "ch4_networks"):
        for e in json.load(open(os.path.join(ROOT, "benchmarks", "grids", f"{grid}.json")))["experiments"]:
            if e["script"] == script:
                seen += 1
                flags = " ".join(e["flags"])
                for i, flag in enumerate(named):
                    if flag.startswith("--"):
                        value = named[i + 1] if i + 1 < len(named) and not named[i + 1].startswith("--") else None
                        assert (f"{flag} {value}" if value else flag) in flags, (grid, e["label"], flag)
    assert seen >= 3


def test_table33_runs_script_runs_each_config_once_and_resumes(tmp_path):
    """benchmarks/table33_runs.sh with a stand-in python: both configs start with the thesis's
    Setup 3 flags; launched again, a finished run is skipped and an interrupted one resumes."""
    import shlex
    import stat

    import ppo_hetero_centralized as ph

    log = tmp_path / "calls.txt"
    stub = tmp_path / "bin" / "python"
    stub.parent.mkdir()
    stub.write_text(f"""#!/bin/bash
echo "$@" >> {log}
name=$(echo "$@" | sed -E 's/.*--run-name ([^ ]+).*/\\1/')
mkdir -p runs/$name && echo '{{"interrupted": false}}' > runs/$name/summary.json
""")
    stub.chmod(stub.stat().st_mode | stat.S_IEXEC)
    work = tmp_path / "work"
    work.mkdir()
    env = {**os.environ, "PATH": f"{stub.parent}:{os.environ['PATH']}"}
    script = os.path.join(ROOT, "benchmarks", "table33_runs.sh")
    run = lambda: subprocess.run(["bash", script, str(work)], env=env, capture_output=True, text=True, timeout=60)
    missing = subprocess.run(["bash", script, str(tmp_path / "no such dir")], env=env, capture_output=True, timeout=60)
    assert missing.returncode != 0 and not log.exists()  # no run started in the wrong folder
    assert run().returncode == 0
    calls = log.read_text().splitlines()
    assert [c.split("--config ")[1].split()[0] for c in calls] == ["CC_CC_sh_action_filter", "IC_IC"]
    for call, episodes in zip(calls, (2500, 1500)):
        argv = shlex.split(call)[1:]
        assert argv[argv.index("--setup") + 1] == "3" and "--save-model" in argv and "--resume" not in argv
        args = ph.tyro.cli(ph.Args, args=argv)  # the script's own parser takes every flag
        assert args.total_episodes == episodes and args.run_name.startswith("table33/")
    # IC_IC was interrupted after a checkpoint: only it runs again, from that checkpoint
    ic = work / "runs" / "table33" / "IC_IC__seed1"
    (ic / "summary.json").write_text('{"interrupted": true}')
    (ic / "checkpoint.pt").write_text("")
    log.write_text("")
    out = run()
    assert out.returncode == 0 and "skip CC_CC_sh_action_filter" in out.stdout
    (again,) = log.read_text().splitlines()
    assert "--config IC_IC" in again and f"--resume runs/table33/IC_IC__seed1/checkpoint.pt" in again
    # the centralized run interrupted, IC_IC never started: each config gets its own resume or none
    cc = work / "runs" / "table33" / "CC_CC_sh_action_filter__seed1"
    (cc / "summary.json").write_text('{"interrupted": true}')
    (cc / "checkpoint.pt").write_text("")
    shutil.rmtree(ic)
    log.write_text("")
    assert run().returncode == 0
    first, second = log.read_text().splitlines()
    assert "--resume runs/table33/CC_CC_sh_action_filter__seed1/checkpoint.pt" in first
    assert "--config IC_IC" in second and "--resume" not in second


def test_carry_runs_keeps_the_checkpoints_of_unfinished_runs_only(tmp_path):
    """benchmarks/carry_runs.py: pack, then unpack on a "new machine": every run's results come
    back byte for byte, the unfinished run's checkpoint too, the finished runs' checkpoints, videos
    and a half-written file do not; packed again, an unchanged run gives the same archive; an
    archive with a path outside runs/ is refused."""
    import tarfile

    script = os.path.join(ROOT, "benchmarks", "carry_runs.py")
    old, new = tmp_path / "old", tmp_path / "new"
    done, going = old / "runs" / "g" / "A" / "env__seed1", old / "runs" / "table33" / "CC__seed1"
    optimal = old / "runs" / "g" / "A" / "env__seed2"  # stopped by run_grid at the optimal return
    for d, summary in ((done, '{"interrupted": false}'), (going, '{"interrupted": true}'),
                       (optimal, '{"interrupted": true, "frames_to_optimal": 1}')):
        (d / "videos").mkdir(parents=True)
        (d / "videos" / "ep0.mp4").write_bytes(b"\0" * 10)
        (d / "config.json").write_text("{}")
        (d / "summary.json").write_text(summary)
        (d / "metrics.jsonl").write_text('{"global_step": 1}\n' * 3)
        (d / "checkpoint.pt").write_bytes(os.urandom(64))
        (d / "checkpoint.pt.tmp").write_bytes(b"half")
    (optimal / "stopped_at_optimal").write_text("")
    (old / "runs" / "stray.txt").write_text("not a run")
    carry = tmp_path / "carry"
    run = lambda *a: subprocess.run([sys.executable, script, *a], capture_output=True, text=True, timeout=60)
    out = run("pack", str(carry), "--workdir", str(old))
    assert out.returncode == 0 and "3 runs, 11 files" in out.stdout
    assert sorted(p.name for p in carry.iterdir()) == ["g__A__env__seed1.tar.gz", "g__A__env__seed2.tar.gz",
                                                       "table33__CC__seed1.tar.gz"]
    first = {p.name: p.read_bytes() for p in carry.iterdir()}
    time.sleep(1.1)
    (going / "metrics.jsonl").write_text('{"global_step": 2}\n')  # the unfinished run goes on
    assert run("pack", str(carry), "--workdir", str(old)).returncode == 0
    again = {p.name: p.read_bytes() for p in carry.iterdir()}
    assert [n for n in first if first[n] != again[n]] == ["table33__CC__seed1.tar.gz"]
    new.mkdir()
    assert run("unpack", str(carry), "--workdir", str(new)).returncode == 0
    carried = sorted(str(p.relative_to(new)) for p in new.rglob("*") if p.is_file())
    expect = [f"{d.relative_to(old)}/{n}" for d in (done, going, optimal)
              for n in ("config.json", "metrics.jsonl", "summary.json")]
    expect += [f"{going.relative_to(old)}/checkpoint.pt", f"{optimal.relative_to(old)}/stopped_at_optimal"]
    assert carried == sorted(expect)
    for path in carried:
        assert (new / path).read_bytes() == (old / path).read_bytes()
    # a run that went on here is kept; one that is behind the archive is brought up to it
    (new / going.relative_to(old) / "metrics.jsonl").write_text('{"global_step": 2}\n{"global_step": 3}\n')
    (new / done.relative_to(old) / "metrics.jsonl").write_text('{"global_step": 0}\n')
    out = run("unpack", str(carry), "--workdir", str(new))
    assert out.returncode == 0 and "1 runs unpacked" in out.stdout and "2 kept" in out.stdout, out.stdout  # the same: kept
    assert (new / going.relative_to(old) / "metrics.jsonl").read_text().count("\n") == 2
    assert (new / done.relative_to(old) / "metrics.jsonl").read_bytes() == (done / "metrics.jsonl").read_bytes()
    for name in ("ppo_counts.py", "runs/../ppo_counts.py", "/runs/x"):  # paths that climb out or are absolute
        bad = tmp_path / "bad"
        bad.mkdir(exist_ok=True)
        with tarfile.open(bad / "x.tar.gz", "w:gz") as tar:
            data = (done / "config.json").read_bytes()
            member = tarfile.TarInfo(name)  # by hand: tar.add would strip a leading /
            member.size = len(data)
            tar.addfile(member, io.BytesIO(data))
        out = run("unpack", str(bad), "--workdir", str(tmp_path / "x"))
        assert out.returncode != 0 and "outside runs/" in out.stderr and not (tmp_path / "x").exists(), name
    assert run("pack", str(carry), "--workdir", str(tmp_path / "x")).returncode != 0  # no runs: an error
