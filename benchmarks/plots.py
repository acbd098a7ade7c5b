"""Learning-curve plots of a grid (thesis Fig. 4.5 style) and heatmaps of saved arrays, as PNG.

    python benchmarks/plots.py curves benchmarks/grids/repo_checks.json --out results/plots
    python benchmarks/plots.py heatmaps runs/some_run --out results/plots

curves: one figure per env id of the grid; per experiment, the mean over seeds of the
100-episode mean extrinsic return against frames, with a band of one standard deviation over
seeds either side (the thesis reports mean and standard deviation, lines 1533 and 1758), and the
optimal return (black) and 95% of it (brown) as horizontal lines. Seeds are put on a common
frame axis; a run that run_grid stopped at the optimal return holds its last value from there
(it has solved the env), and a run that ended otherwise short of the others (still running, or
killed) leaves the mean and band there to the seeds that go on.

heatmaps: every 2-D array saved as a .npy file in the run folder (for example the visitation
counts and value-difference maps of ppo_hetero_centralized.py) becomes one image.
"""
import argparse
import glob
import json
import os
import sys
import warnings

import numpy as np

import matplotlib

matplotlib.use("Agg")  # files only, no display
import matplotlib.pyplot as plt  # noqa: E402

from run_grid import stopped_at_optimal  # noqa: E402  (benchmarks/ is on the path when run as a script)
from tables import SHORT, read_metrics  # noqa: E402


def load_curve(run_dir):
    """(frames, returns) of one run, from its metrics.jsonl (NaN rows, before any episode, dropped)."""
    frames, returns = [], []
    for m in read_metrics(os.path.join(run_dir, "metrics.jsonl")):
        r = m.get("charts/episodic_return")
        if r is not None and r == r:
            frames.append(m["global_step"])
            returns.append(r)
    return np.asarray(frames, dtype=np.float64), np.asarray(returns, dtype=np.float64)


def band(ys):
    """Per frame, over seeds (rows; NaN where a seed has stopped): mean, mean - std, mean + std."""
    mean, std = np.nanmean(ys, 0), np.nanstd(ys, 0)
    return mean, mean - std, mean + std


def on_common_axis(curves, points=200, hold=None):
    """Resamples each (frames, returns) curve on one frame axis; past its end a curve is NaN, or
    its last value where hold[i] is true."""
    end = max(f[-1] for f, _ in curves if len(f))
    x = np.linspace(0, end, points)
    ys = []
    for i, (f, r) in enumerate(curves):
        y = np.interp(x, f, r, left=0.0) if len(f) else np.full_like(x, np.nan)
        if not (hold is not None and hold[i] and len(f)):
            y[x > (f[-1] if len(f) else -1)] = np.nan
        ys.append(y)
    return x, np.vstack(ys)


def solved(run_dir):
    """Stopped by run_grid at the optimal return (its marker, and a summary that reached it)."""
    try:
        with open(os.path.join(run_dir, "summary.json")) as f:
            return stopped_at_optimal(run_dir, json.load(f))
    except (OSError, ValueError):
        return False


def curves(grid_path, workdir=".", out="."):
    with open(grid_path) as f:
        grid = json.load(f)
    optimal = {}
    written = []
    envs = []
    for exp in grid["experiments"]:
        envs += [e for e in exp["envs"] if e not in envs]
    os.makedirs(out, exist_ok=True)
    for env_id in envs:
        fig, ax = plt.subplots(figsize=(6, 4))
        drawn = False
        for exp in grid["experiments"]:
            if env_id not in exp["envs"]:
                continue
            runs = [os.path.join(workdir, "runs", grid["name"], exp["label"], f"{env_id}__seed{s}") for s in exp["seeds"]]
            runs = [r for r in runs if os.path.isfile(os.path.join(r, "metrics.jsonl"))]
            runs = [r for r in runs if len(load_curve(r)[0])]
            if not runs:
                continue
            data = [load_curve(r) for r in runs]
            for r in runs:
                summary = os.path.join(r, "summary.json")
                try:
                    with open(summary) as f:
                        optimal[env_id] = json.load(f).get("optimal_return") or optimal.get(env_id)
                except (OSError, ValueError):  # none yet, or half written by a killed run
                    pass
            x, ys = on_common_axis(data, hold=[solved(r) for r in runs])
            with warnings.catch_warnings():  # columns past every run's end are all-NaN
                warnings.simplefilter("ignore", RuntimeWarning)
                mean, lo, hi = band(ys)
            line, = ax.plot(x / 1e6, mean, label=f"{exp['label']} ({len(data)} seeds)")
            ax.fill_between(x / 1e6, lo, hi, color=line.get_color(), alpha=0.2)
            drawn = True
        if not drawn:
            plt.close(fig)
            continue
        if optimal.get(env_id):
            ax.axhline(optimal[env_id], color="black", lw=1)
            ax.axhline(0.95 * optimal[env_id], color="brown", lw=1, ls="--")
        ax.set_xlabel("frames (millions)")
        ax.set_ylabel("mean extrinsic return (100 episodes)")
        ax.set_title(f"{grid['name']}: {SHORT.get(env_id, env_id)}")
        ax.legend(fontsize=7)
        written.append(save(fig, os.path.join(out, f"{grid['name']}__{SHORT.get(env_id, env_id)}.png")))
    return written


def save(fig, path):
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)  # figures left open pile up over a big grid
    return path


def heatmaps(run_dir, out="."):
    os.makedirs(out, exist_ok=True)
    written = []
    for path in sorted(glob.glob(os.path.join(run_dir, "*.npy"))):
        a = np.load(path)
        if a.ndim != 2:
            continue
        fig, ax = plt.subplots(figsize=(5, 4))
        im = ax.imshow(a.T, origin="lower", cmap="viridis")  # x along the horizontal axis
        fig.colorbar(im, ax=ax)
        name = os.path.splitext(os.path.basename(path))[0]
        ax.set_title(name)
        written.append(save(fig, os.path.join(out, f"{name}.png")))
    return written


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="what", required=True)
    c = sub.add_parser("curves", help="learning curves of a grid")
    c.add_argument("grid")
    c.add_argument("--workdir", default=".")
    c.add_argument("--out", default="plots")
    h = sub.add_parser("heatmaps", help="the 2-D .npy arrays of a run folder")
    h.add_argument("run_dir")
    h.add_argument("--out", default=None, help="default: the run folder")
    a = p.parse_args(argv)
    if a.what == "curves":
        if not os.path.isfile(a.grid):
            print(f"plots.py: error: no grid file '{a.grid}'", file=sys.stderr)
            return 2
        written = curves(a.grid, a.workdir, a.out)
    else:
        if not os.path.isdir(a.run_dir):
            print(f"plots.py: error: no run folder '{a.run_dir}'", file=sys.stderr)
            return 2
        written = heatmaps(a.run_dir, a.out or a.run_dir)
    for path in written:
        print(path)
    if not written:
        print("nothing to plot", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
