"""Run a grid of experiments (script x env ids x seeds x flags), locally or as a SLURM job array.

    python benchmarks/run_grid.py benchmarks/grids/ch4_scaling.json --dry-run      # list the runs
    python benchmarks/run_grid.py benchmarks/grids/ch4_scaling.json --budget-scale 0.1
    python benchmarks/run_grid.py benchmarks/grids/ch4_scaling.json --slurm --dry-run   # the job script
    python benchmarks/run_grid.py benchmarks/grids/ch4_scaling.json --slurm             # sbatch it

A grid file (JSON) names its experiments; each is one script with fixed flags, run on every
env id of `envs` (id -> frame budget) for every seed:

    {"name": "ch4_scaling", "table": "4.3",
     "experiments": [{"label": "COUNTS_ep", "script": "ppo_counts.py",
                      "flags": ["--episodic-scaling", "ep"],
                      "envs": {"MiniGrid-MultiRoom-N7-S4-v0": 20000000}, "seeds": [1, 2, 3]}]}

Every run goes to runs/{grid}/{label}/{env id}__seed{S}/ (the scripts' own layout), with the
script's stdout and stderr in stdout.log there. A run whose summary.json says it finished is
skipped when the grid is launched again; an interrupted one resumes from its checkpoint
(runs are started with --save-model; a script refuses a resume under another budget where the
run reads it, --anneal-lr or a parametric beta: relaunch those with the same --budget-scale and
--max-timesteps; a changed budget shortens those schedules, and run_grid notes it). With
--stop-at-optimal a run is stopped (SIGTERM, so it writes its summary) once the script prints
that it reached the optimal return (frames to optimal by its own rule, under the run's
--optimal-return): a frames-to-optimal table needs nothing after.

With more than one worker, each run gets `--torch-threads 1` (unless the grid sets it; the
MiniGrid scripts' default already) so that N runs share N cores without oversubscribing them.
"""
import argparse
import json
import os
import shlex
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@dataclass
class Run:
    label: str
    script: str
    env_id: str
    seed: int
    budget: int
    flags: list = field(default_factory=list)

    def name(self, grid):
        return f"{grid}/{self.label}/{self.env_id}__seed{self.seed}"


class GridError(Exception):
    pass


def load_grid(path):
    try:
        with open(path) as f:
            grid = json.load(f)
    except (OSError, json.JSONDecodeError) as e:
        raise GridError(f"cannot read grid file '{path}': {e}") from None
    for key in ("name", "experiments"):
        if key not in grid:
            raise GridError(f"{path}: the grid has no '{key}'")
    for i, exp in enumerate(grid["experiments"]):
        for key in ("label", "script", "envs", "seeds"):
            if key not in exp:
                raise GridError(f"{path}: experiment {i} has no '{key}'")
        if not os.path.isfile(os.path.join(ROOT, exp["script"])):
            raise GridError(f"{path}: experiment '{exp['label']}': no script {exp['script']}")
    return grid


def expand(grid, budget_scale=1.0, max_timesteps=None, only=None, envs=None, seeds=None):
    """The grid's runs in a fixed order (experiment, env, seed)."""
    runs = []
    for exp in grid["experiments"]:
        if only and exp["label"] not in only:
            continue
        for env_id, budget in exp["envs"].items():
            if envs and env_id not in envs:
                continue
            budget = int(float(budget) * budget_scale)
            if max_timesteps is not None:
                budget = min(budget, max_timesteps)
            for seed in exp["seeds"]:
                if seeds and seed not in seeds:
                    continue
                runs.append(Run(exp["label"], exp["script"], env_id, int(seed), budget, list(exp.get("flags", []))))
    return runs


def schedule_notes(grid, runs):
    """One line per experiment whose schedule runs over the run's budget (a parametric beta's F,
    --anneal-lr) where --budget-scale or --max-timesteps changed that budget: not the grid's setup."""
    notes = {}
    for run in runs:
        flags = run.flags
        scheduled = [name for name, on in (
            ("parametric beta (Eq. 4.7's F)", any(a == "--beta-schedule" and b == "parametric"
                                                 for a, b in zip(flags, flags[1:]))),
            ("--anneal-lr", "--anneal-lr" in flags)) if on]
        grid_budget = next(int(float(e["envs"][run.env_id])) for e in grid["experiments"] if e["label"] == run.label)
        if scheduled and run.budget != grid_budget and run.label not in notes:
            notes[run.label] = (f"run_grid.py: note: {run.label}'s {' and '.join(scheduled)} follows the run's "
                                f"budget, {run.budget:,} frames here, not the grid's {grid_budget:,}: "
                                "a shorter schedule than the thesis's")
    return list(notes.values())


def command(run, grid_name, workers, python=sys.executable, extra=()):
    cmd = [python, os.path.join(ROOT, run.script), "--env-id", run.env_id, "--seed", str(run.seed),
           "--total-timesteps", str(run.budget), "--run-name", run.name(grid_name), "--save-model",
           "--progress-interval", "60", *run.flags, *extra]
    if workers > 1 and "--torch-threads" not in cmd:
        cmd += ["--torch-threads", "1"]
    return cmd


def stopped_at_optimal(run_dir, summary):
    """Stopped by --stop-at-optimal: the marker is written before the SIGTERM, so it counts only
    with a summary (a dict) that has the frames to optimal, which the stop writes; a run that
    died in between has the marker alone and resumes."""
    return os.path.isfile(os.path.join(run_dir, "stopped_at_optimal")) and summary.get("frames_to_optimal") is not None


def status(run_dir):
    """'done', 'resume' (a checkpoint to continue from) or 'new'."""
    summary = os.path.join(run_dir, "summary.json")
    try:
        with open(summary) as f:
            s = json.load(f)
    except (OSError, ValueError):  # none yet, or half written by a killed script: no verdict
        s = {}
    if s.get("interrupted") is False:  # its budget's last whole batch may end short of it
        return "done"
    if stopped_at_optimal(run_dir, s):
        return "done"
    return "resume" if os.path.isfile(os.path.join(run_dir, "checkpoint.pt")) else "new"


def reached_optimal(run_dir):
    """Whether the script, since its last launch, printed that it reached the optimal return: its
    own frames-to-optimal rule (a full window of 100 episodes, after a resume of episodes that ended
    once every env could have played out a whole one; --optimal-return or the env's table value)."""
    try:
        with open(os.path.join(run_dir, "stdout.log"), errors="ignore") as f:
            text = f.read()
    except OSError:
        return False
    last_launch = text.rsplit("\n$ ", 1)[-1]
    return any(line.startswith("optimal return ") and " reached at step " in line
               for line in last_launch.splitlines())


def ends_a_line(path):
    """Whether the file is empty or ends with a newline (a run killed mid-line does not)."""
    try:
        with open(path, "rb") as f:
            f.seek(-1, os.SEEK_END)
            return f.read(1) == b"\n"
    except OSError:  # an empty file cannot seek before its start
        return True


def start(run, grid_name, workdir, workers, python, extra):
    run_dir = os.path.join(workdir, "runs", run.name(grid_name))
    state = status(run_dir)
    if state == "done":
        return None, run_dir, state
    os.makedirs(run_dir, exist_ok=True)
    cmd = command(run, grid_name, workers, python, extra)
    if state == "resume":
        # absolute: the run starts in workdir, where a relative run_dir would point elsewhere
        cmd += ["--resume", os.path.abspath(os.path.join(run_dir, "checkpoint.pt"))]
    path = os.path.join(run_dir, "stdout.log")
    log = open(path, "a")
    log.write(("" if ends_a_line(path) else "\n") + f"$ {shlex.join(cmd)}\n")  # a launch's first line
    log.flush()
    proc = subprocess.Popen(cmd, cwd=workdir, stdout=log, stderr=subprocess.STDOUT)
    log.close()
    return proc, run_dir, state


def describe(run_dir):
    try:
        with open(os.path.join(run_dir, "summary.json")) as f:
            s = json.load(f)
    except (OSError, ValueError):
        return "no summary"
    fto = s.get("frames_to_optimal")
    reached = f"optimal at {fto / 1e6:.2f}M frames" if fto is not None else "optimal not reached"
    return f"{reached}, final return {s.get('final_episodic_return', float('nan')):.3f}, {s.get('global_step', 0):,} frames"


def run_local(runs, grid_name, workdir, workers, stop_at_optimal, python=sys.executable, extra=(), poll_s=2.0):
    """Runs the grid with at most `workers` runs at a time. Returns {run name: return code}."""
    pending, running, results = list(runs), [], {}
    total = len(runs)
    # a SIGTERM (a cluster's time limit, kill) ends this loop through the finally below, which passes
    # it on to the runs: each checkpoints after its update and stops, none is left running alone
    old_handler = signal.signal(signal.SIGTERM, lambda signum, frame: sys.exit(128 + signum))
    forward = True
    try:
        return _run_local(pending, running, results, total, grid_name, workdir, workers, stop_at_optimal,
                          python, extra, poll_s)
    except KeyboardInterrupt:  # Ctrl-C reached the runs too (one process group); a second signal kills them
        forward = False
        raise
    finally:
        signal.signal(signal.SIGTERM, old_handler)
        for _, proc, _, _ in running:
            if forward and proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
        for _, proc, _, _ in running:
            proc.wait()


def _run_local(pending, running, results, total, grid_name, workdir, workers, stop_at_optimal, python, extra,
               poll_s):
    while pending or running:
        while pending and len(running) < workers:
            run = pending.pop(0)
            proc, run_dir, state = start(run, grid_name, workdir, workers, python, extra)
            if proc is None:
                results[run.name(grid_name)] = 0
                print(f"[{len(results)}/{total}] skip {run.name(grid_name)}: already done", flush=True)
            else:
                running.append((run, proc, run_dir, time.time()))
        time.sleep(poll_s if running else 0)
        for item in list(running):
            run, proc, run_dir, t0 = item
            marker = os.path.join(run_dir, "stopped_at_optimal")
            if (stop_at_optimal and proc.poll() is None and not os.path.exists(marker)
                    and reached_optimal(run_dir)):
                open(marker, "w").close()
                proc.send_signal(signal.SIGTERM)  # once: a second one would stop the script at once
            if proc.poll() is not None:
                running.remove(item)
                results[run.name(grid_name)] = proc.returncode
                print(f"[{len(results)}/{total}] {'done' if proc.returncode == 0 else f'FAILED (rc {proc.returncode})'}"
                      f" {run.name(grid_name)} in {time.time() - t0:.0f} s: {describe(run_dir)}", flush=True)
    return results


def slurm_script(grid_path, runs, args):
    """A job array with one task per run; each task runs this file with --index."""
    passthrough = [f"--budget-scale {args.budget_scale}"]
    if args.max_timesteps is not None:
        passthrough.append(f"--max-timesteps {args.max_timesteps}")
    if args.stop_at_optimal:
        passthrough.append("--stop-at-optimal")
    for opt, values in (("--only", args.only), ("--envs", args.envs), ("--seeds", args.seeds)):
        if values:
            passthrough.append(f"{opt} {' '.join(map(str, values))}")
    throttle = f"%{args.max_parallel}" if args.max_parallel else ""
    lines = [
        "#!/bin/bash",
        f"#SBATCH --job-name={args.job_name or 'im-' + load_grid(grid_path)['name']}",
        f"#SBATCH --array=0-{len(runs) - 1}{throttle}",
        f"#SBATCH --cpus-per-task={args.cpus_per_task}",
        f"#SBATCH --mem={args.mem}",
        f"#SBATCH --time={args.time}",
        f"#SBATCH --output={os.path.join(os.path.abspath(args.workdir), 'runs', 'slurm', '%A_%a.out')}",
    ]
    if args.partition:
        lines.append(f"#SBATCH --partition={args.partition}")
    lines += [
        "set -euo pipefail",
        f"cd {shlex.quote(os.path.abspath(args.workdir))}",
        f"{shlex.quote(args.python)} {shlex.quote(os.path.abspath(__file__))} {shlex.quote(os.path.abspath(grid_path))}"
        f" --index \"$SLURM_ARRAY_TASK_ID\" --workers {args.cpus_per_task} {' '.join(passthrough)}",
        "",
    ]
    return "\n".join(lines)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("grid", help="grid file (JSON)")
    p.add_argument("--workers", type=int, default=os.cpu_count() or 1, help="runs at a time (default: cores)")
    p.add_argument("--budget-scale", type=float, default=1.0, help="multiply every frame budget (e.g. 0.1)")
    p.add_argument("--max-timesteps", type=int, default=None, help="cap every frame budget")
    p.add_argument("--only", nargs="+", default=None, help="experiment labels to run")
    p.add_argument("--envs", nargs="+", default=None, help="env ids to run")
    p.add_argument("--seeds", nargs="+", type=int, default=None, help="seeds to run")
    p.add_argument("--stop-at-optimal", action="store_true", help="stop a run once it reaches the optimal return")
    p.add_argument("--workdir", default=".", help="where runs/ goes (default: here)")
    p.add_argument("--python", default=sys.executable, help="the Python that runs the scripts")
    p.add_argument("--index", type=int, default=None, help="run only the run with this index (SLURM array task)")
    p.add_argument("--dry-run", action="store_true", help="print the runs (or the SLURM script) and stop")
    p.add_argument("--slurm", action="store_true", help="submit the grid as a SLURM job array with sbatch")
    p.add_argument("--partition", default=None)
    p.add_argument("--time", default="24:00:00", help="SLURM time limit per run")
    p.add_argument("--mem", default="8G", help="SLURM memory per run")
    p.add_argument("--cpus-per-task", type=int, default=2)
    p.add_argument("--max-parallel", type=int, default=0, help="SLURM array throttle (0 = none)")
    p.add_argument("--job-name", default=None)
    args = p.parse_args(argv)
    try:
        if args.workers < 1:
            raise GridError(f"--workers must be positive, got {args.workers}")
        if args.budget_scale <= 0:
            raise GridError(f"--budget-scale must be positive, got {args.budget_scale}")
        grid = load_grid(args.grid)
        runs = expand(grid, args.budget_scale, args.max_timesteps, args.only, args.envs, args.seeds)
        if not runs:
            raise GridError("no run matches the selection")
        if args.index is not None and not 0 <= args.index < len(runs):
            raise GridError(f"--index {args.index} is out of range: the grid has {len(runs)} runs")
    except GridError as e:
        print(f"run_grid.py: error: {e}", file=sys.stderr)
        return 2
    for note in schedule_notes(grid, runs):
        print(note, file=sys.stderr)
    if args.slurm:
        script = slurm_script(args.grid, runs, args)
        if args.dry_run:
            print(script, end="")
            return 0
        os.makedirs(os.path.join(args.workdir, "runs", "slurm"), exist_ok=True)
        path = os.path.join(args.workdir, "runs", "slurm", f"{grid['name']}.sbatch")
        with open(path, "w") as f:
            f.write(script)
        out = subprocess.run(["sbatch", path], capture_output=True, text=True)
        print(out.stdout.strip() or out.stderr.strip())
        return out.returncode
    if args.index is not None:
        runs = [runs[args.index]]
    if args.dry_run:
        for run in runs:
            state = status(os.path.join(args.workdir, "runs", run.name(grid["name"])))
            print(f"{state:6s} {shlex.join(command(run, grid['name'], args.workers, args.python))}")
        return 0
    results = run_local(runs, grid["name"], args.workdir, min(args.workers, len(runs)), args.stop_at_optimal,
                        args.python)
    failed = [k for k, rc in results.items() if rc != 0]
    print(f"{len(results) - len(failed)} of {len(results)} runs done" + (f"; failed: {', '.join(failed)}" if failed else ""))
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
