"""Carry the runs of long grids from one machine to the next: pack runs/ into archives that can be
committed, and unpack them on the next machine, so that the grids resume from their checkpoints
(run_grid and table33_runs.sh skip finished runs and resume interrupted ones).

    python benchmarks/carry_runs.py pack results/carry      # from the repo root
    python benchmarks/carry_runs.py unpack results/carry

A run is a folder of runs/ that holds a config.json; each becomes one archive, named after its
path (runs/a/b/c -> a__b__c.tar.gz). A finished run (its summary.json says it was not
interrupted, or run_grid stopped it at the optimal return) keeps what the tables and plots read
(config, summary, metrics, timing, logs) and leaves its checkpoint out; an unfinished one keeps
its checkpoint too. Only the files of the run folder itself go (not its videos/ or wandb/
folders), and no half-written file (*.tmp). An archive's bytes depend only on its files, so a run
that did not change packs to the same archive again (and git stores it once). Unpack leaves a run
alone where the one already here has come as far or further (its metrics.jsonl's last step).
"""

import argparse
import glob
import gzip
import io
import json
import os
import sys
import tarfile

import run_grid  # noqa: E402  (benchmarks/ is on the path when run as a script)


def finished(run_dir):
    """Run to its budget, or stopped by run_grid at the optimal return (run_grid's own rule)."""
    return run_grid.status(run_dir) == "done"


def runs(workdir):
    """{run folder relative to workdir: the names of its files to carry}."""
    found = {}
    for root, dirs, names in os.walk(os.path.join(workdir, "runs")):
        dirs.sort()
        if "config.json" not in names:
            continue
        dirs[:] = []  # a run's own subfolders (videos/, wandb/) stay behind
        done = finished(root)
        found[os.path.relpath(root, workdir)] = [
            n for n in sorted(names) if not n.endswith(".tmp") and not (done and n == "checkpoint.pt")]
    return found


def pack(folder, workdir):
    found = runs(workdir)
    if not found:
        sys.exit(f"carry_runs: no runs under {os.path.join(workdir, 'runs')}")
    os.makedirs(folder, exist_ok=True)
    total = 0
    for run, names in found.items():
        buf = io.BytesIO()
        with gzip.GzipFile(fileobj=buf, mode="wb", mtime=0) as gz:  # no time stamp of its own
            with tarfile.open(fileobj=gz, mode="w", format=tarfile.PAX_FORMAT) as tar:
                for name in names:
                    info = tar.gettarinfo(os.path.join(workdir, run, name), arcname=os.path.join(run, name))
                    info.uid = info.gid = 0
                    info.uname = info.gname = ""
                    with open(os.path.join(workdir, run, name), "rb") as f:
                        tar.addfile(info, f)
        path = os.path.join(folder, os.path.relpath(run, "runs").replace(os.sep, "__") + ".tar.gz")
        with open(path + ".tmp", "wb") as f:
            f.write(buf.getvalue())
        os.replace(path + ".tmp", path)
        total += len(buf.getvalue())
    print(f"{folder}: {len(found)} runs, {sum(map(len, found.values()))} files, {total / 1e6:.1f} MB")


def last_step(lines):
    """The global_step of a metrics.jsonl's last whole row (-1 if none)."""
    step = -1
    for line in lines:
        try:
            step = json.loads(line)["global_step"]
        except (ValueError, TypeError, KeyError):  # a half-written last line
            break
    return step


def unpack(folder, workdir):
    """Puts the archives' runs into workdir/runs, except where the run there has come as far or
    further (its metrics.jsonl's last step): an older archive never overwrites newer work."""
    archives = sorted(glob.glob(os.path.join(folder, "*.tar.gz")))
    if not archives:
        sys.exit(f"carry_runs: no archives in {folder}")
    for archive in archives:  # all checked before any is unpacked
        with tarfile.open(archive) as tar:
            bad = [m.name for m in tar.getmembers()  # runs/../x would climb out of runs/
                   if not m.name.startswith("runs/") or ".." in m.name.split("/")]
        if bad:
            sys.exit(f"carry_runs: {archive} holds files outside runs/ ({bad[0]}); nothing unpacked")
    kept = 0
    for archive in archives:
        with tarfile.open(archive) as tar:
            metrics = next((m for m in tar.getmembers() if m.name.endswith("/metrics.jsonl")), None)
            here = os.path.join(workdir, metrics.name) if metrics is not None else None
            if here is not None and os.path.isfile(here):
                with open(here) as f:
                    ours = last_step(f)
                theirs = last_step(tar.extractfile(metrics).read().decode().splitlines())
                if ours >= theirs:
                    print(f"{os.path.dirname(here)}: kept (at step {ours:,} here, {theirs:,} in {archive})")
                    kept += 1
                    continue
            tar.extractall(workdir, filter="data")  # "data": no absolute paths, links out or devices
    print(f"{folder}: {len(archives) - kept} runs unpacked into {os.path.join(workdir, 'runs')}, {kept} kept")


if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("action", choices=("pack", "unpack"))
    p.add_argument("folder", help="where the archives go (pack) or are (unpack)")
    p.add_argument("--workdir", default=".", help="the folder that holds runs/ (default: here)")
    a = p.parse_args()
    (pack if a.action == "pack" else unpack)(a.folder, a.workdir)
