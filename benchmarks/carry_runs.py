"""Carry the runs of long grids from one machine to the next: pack runs/ into one archive that can
be committed, and unpack it on the next machine, so that the grids resume from their checkpoints
(run_grid and table33_runs.sh skip finished runs and resume interrupted ones).

    python benchmarks/carry_runs.py pack results/carry/runs.tar.gz      # from the repo root
    python benchmarks/carry_runs.py unpack results/carry/runs.tar.gz

A run is a folder of runs/ that holds a config.json. A finished one (its summary.json says it was
not interrupted, or run_grid stopped it at the optimal return) keeps what the tables and plots read (config, summary, metrics, timing, logs) and
leaves its checkpoint out; an unfinished one keeps its checkpoint too. Only the files of the run
folder itself go (not its videos/ or wandb/ folders), and no half-written file (*.tmp).
"""

import argparse
import json
import os
import sys
import tarfile


def finished(run_dir):
    if os.path.isfile(os.path.join(run_dir, "stopped_at_optimal")):  # run_grid's --stop-at-optimal
        return True
    try:
        with open(os.path.join(run_dir, "summary.json")) as f:
            return not json.load(f).get("interrupted", True)
    except (OSError, ValueError):
        return False


def run_files(workdir):
    """Paths (relative to workdir) of the files to carry, run by run; and the runs' count."""
    files, runs = [], 0
    for root, dirs, names in os.walk(os.path.join(workdir, "runs")):
        dirs.sort()
        if "config.json" not in names:
            continue
        dirs[:] = []  # a run's own subfolders (videos/, wandb/) stay behind
        runs += 1
        done = finished(root)
        for name in sorted(names):
            if name.endswith(".tmp") or (done and name == "checkpoint.pt"):
                continue
            files.append(os.path.relpath(os.path.join(root, name), workdir))
    return files, runs


def pack(archive, workdir):
    files, runs = run_files(workdir)
    if not files:
        sys.exit(f"carry_runs: no runs under {os.path.join(workdir, 'runs')}")
    os.makedirs(os.path.dirname(os.path.abspath(archive)), exist_ok=True)
    with tarfile.open(archive + ".tmp", "w:gz") as tar:
        for path in files:
            tar.add(os.path.join(workdir, path), arcname=path)
    os.replace(archive + ".tmp", archive)
    print(f"{archive}: {runs} runs, {len(files)} files, {os.path.getsize(archive) / 1e6:.1f} MB")


def unpack(archive, workdir):
    with tarfile.open(archive) as tar:
        members = tar.getmembers()
        bad = [m.name for m in members if not m.name.startswith("runs/")]
        if bad:
            sys.exit(f"carry_runs: {archive} holds files outside runs/ ({bad[0]}); nothing unpacked")
        tar.extractall(workdir, filter="data")  # "data": no absolute paths, links out or devices
    print(f"{archive}: {len(members)} files unpacked into {os.path.join(workdir, 'runs')}")


if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("action", choices=("pack", "unpack"))
    p.add_argument("archive")
    p.add_argument("--workdir", default=".", help="the folder that holds runs/ (default: here)")
    a = p.parse_args()
    (pack if a.action == "pack" else unpack)(a.archive, a.workdir)
