"""Result tables in the thesis's format from a grid's run folders, as Markdown and CSV.

    python benchmarks/tables.py benchmarks/grids/ch4_scaling.json            # prints Markdown
    python benchmarks/tables.py benchmarks/grids/ch4_scaling.json --out results/

A cell is the mean over seeds of the frames (in millions) at which the run's 100-episode
mean extrinsic return first reached the optimal return, with the frames at 95% of it in
parentheses (thesis Tables 4.2 to 4.5). A mean needs every seed to have reached it; where
one did not, the cell says "> budget" (budget in millions), keeping the 95% figure when all
seeds reached that ("> 30 (29.96)", as Table 4.5 does), and "[1/3 reached]" says how many
did reach the optimal return. "[2/3 seeds]" marks a cell with fewer finished runs than the
grid has seeds, and "-" one with none; "n/a" an env without an optimal return (MN12S10: the
thesis gives none; a script's --optimal-return sets one). Next to each env column stands the thesis's published
cell, where benchmarks/thesis_results.json has it.

`--per-run` lists each run instead: its frames, frames to the optimal return and to 95%, its
final 100-episode mean, and the lowest 100-episode mean it logged after first reaching the
optimal return (whether a run that got there stayed there; a run stopped at optimal has none).
"""
import argparse
import csv
import io
import json
import os
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
SHORT = {  # the thesis's names for the envs
    "MiniGrid-MultiRoom-N7-S4-v0": "MN7S4", "MiniGrid-MultiRoom-N10-S4-v0": "MN10S4",
    "MiniGrid-MultiRoom-N7-S8-v0": "MN7S8", "MiniGrid-MultiRoom-N12-S10-v0": "MN12S10",
    "MiniGrid-KeyCorridorS3R3-v0": "KS3R3", "MiniGrid-KeyCorridorS4R3-v0": "KS4R3",
    "MiniGrid-ObstructedMaze-2Dlh-v0": "O2Dlh",
}


def read_metrics(path):
    """A metrics.jsonl's rows, up to a half-written last line (a run killed while writing it)."""
    rows = []
    with open(path) as f:
        for line in f:
            try:
                rows.append(json.loads(line))
            except ValueError:
                break
    return rows


def read_summaries(workdir, grid, label, env_id, seeds):
    out = []
    for seed in seeds:
        path = os.path.join(workdir, "runs", grid, label, f"{env_id}__seed{seed}", "summary.json")
        if os.path.isfile(path):
            try:
                with open(path) as f:
                    summary = json.load(f)
            except ValueError:  # half written by a run killed while writing it: no verdict yet
                summary = {"_unfinished": True}
            # stopped before its budget and before the optimal return: no verdict yet (not "> budget");
            # run_grid's stopped_at_optimal marker alone is none (the run may have died before its summary)
            summary.setdefault("_unfinished", summary.get("interrupted", False)
                               and summary.get("frames_to_optimal") is None)
            out.append(summary)
    return out


def cell(summaries, n_seeds):
    """(text, numbers) for one (experiment, env) cell; numbers feed the CSV. Unfinished runs are
    left out of it and counted in a note."""
    unfinished = sum(s.get("_unfinished", False) for s in summaries)
    summaries = [s for s in summaries if not s.get("_unfinished", False)]
    note = f" [{unfinished} unfinished]" if unfinished else ""
    if not summaries:
        return "-" + note, {"seeds": 0, "unfinished": unfinished}
    if all(s.get("optimal_return") is None for s in summaries):  # e.g. MN12S10 (none in the thesis)
        return "n/a (no optimal return)" + note, {"seeds": len(summaries), "unfinished": unfinished}
    budget = max(s["total_timesteps"] for s in summaries) / 1e6
    opt = [s.get("frames_to_optimal") for s in summaries]
    p95 = [s.get("frames_to_95_optimal") for s in summaries]
    mean = lambda xs: sum(xs) / len(xs) / 1e6  # noqa: E731
    opt_m = mean(opt) if None not in opt else None
    p95_m = mean(p95) if None not in p95 else None
    budget_s = f"{budget:g}"
    if opt_m is not None:
        text = f"{opt_m:.2f} ({p95_m:.2f})"
    elif p95_m is not None:
        text = f"> {budget_s} ({p95_m:.2f})"
    else:
        text = f"> {budget_s}"
    reached = sum(x is not None for x in opt)
    if 0 < reached < len(summaries):
        text += f" [{reached}/{len(summaries)} reached]"
    if len(summaries) < n_seeds:  # a mean over fewer seeds than the grid runs
        text += f" [{len(summaries)}/{n_seeds} seeds]"
    text += note
    numbers = {"seeds": len(summaries), "budget_M": budget, "optimal_M": opt_m, "optimal95_M": p95_m,
               "reached": reached, "per_seed_optimal_M": [None if x is None else x / 1e6 for x in opt]}
    return text, numbers


def build(grid_path, workdir=".", thesis_path=os.path.join(HERE, "thesis_results.json")):
    with open(grid_path) as f:
        grid = json.load(f)
    thesis = {}
    if os.path.isfile(thesis_path):
        with open(thesis_path) as f:
            thesis = json.load(f).get(grid["name"], {})
    envs = []
    for exp in grid["experiments"]:
        envs += [e for e in exp["envs"] if e not in envs]
    rows = []
    for exp in grid["experiments"]:
        cells = {}
        for env_id in envs:
            if env_id in exp["envs"]:
                s = read_summaries(workdir, grid["name"], exp["label"], env_id, exp["seeds"])
                cells[env_id] = cell(s, len(exp["seeds"]))
            else:
                cells[env_id] = ("", {"seeds": 0})
        rows.append((exp["label"], cells, thesis.get(exp["label"], {})))
    return grid, envs, rows


def per_run(grid_path, workdir="."):
    """One row per finished or interrupted run: (label, env, seed, numbers)."""
    with open(grid_path) as f:
        grid = json.load(f)
    rows = []
    for exp in grid["experiments"]:
        for env_id in exp["envs"]:
            for seed in exp["seeds"]:
                run_dir = os.path.join(workdir, "runs", grid["name"], exp["label"], f"{env_id}__seed{seed}")
                summary = read_summaries(workdir, grid["name"], exp["label"], env_id, [seed])
                if not summary:
                    continue
                s, after, metrics = summary[0], [], os.path.join(run_dir, "metrics.jsonl")
                if s.get("frames_to_optimal") is not None and os.path.isfile(metrics):
                    logged = read_metrics(metrics)
                    after = [r["charts/episodic_return"] for r in logged
                             if "charts/episodic_return" in r and r["global_step"] >= s["frames_to_optimal"]]
                rows.append((exp["label"], env_id, seed, {
                    "frames_M": s["global_step"] / 1e6, "final_return": s.get("final_episodic_return"),
                    "optimal_M": _millions(s.get("frames_to_optimal")),
                    "optimal95_M": _millions(s.get("frames_to_95_optimal")),
                    "lowest_after_optimal": min(after) if after else None}))
    return rows


def _millions(frames):
    return None if frames is None else frames / 1e6


def per_run_markdown(rows):
    fmt = lambda x, spec: "-" if x is None else format(x, spec)  # noqa: E731
    lines = ["| experiment | env | seed | frames (M) | to optimal (M) | to 95% (M) | final return "
             "| lowest after optimal |", "|" + "---|" * 8]
    for label, env_id, seed, n in rows:
        lines.append(f"| {label} | {SHORT.get(env_id, env_id)} | {seed} | {n['frames_M']:.2f} | "
                     f"{fmt(n['optimal_M'], '.2f')} | {fmt(n['optimal95_M'], '.2f')} | "
                     f"{fmt(n['final_return'], '.3f')} | {fmt(n['lowest_after_optimal'], '.3f')} |")
    return "\n".join(lines) + "\n"


def markdown(grid, envs, rows):
    with_thesis = any(t for _, _, t in rows)
    head = ["experiment"]
    for e in envs:
        head.append(SHORT.get(e, e))
        if with_thesis:
            head.append(f"{SHORT.get(e, e)} thesis")
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for label, cells, thesis in rows:
        row = [label]
        for e in envs:
            row.append(cells[e][0])
            if with_thesis:
                row.append(thesis.get(e, ""))
        lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines) + "\n"


def csv_text(grid, envs, rows):
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(["experiment", "env_id", "cell", "seeds", "reached", "optimal_M", "optimal95_M", "budget_M",
                "per_seed_optimal_M", "thesis"])
    for label, cells, thesis in rows:
        for e in envs:
            text, n = cells[e]
            if not text:
                continue
            w.writerow([label, e, text, n["seeds"], n.get("reached", ""), n.get("optimal_M", ""),
                        n.get("optimal95_M", ""), n.get("budget_M", ""),
                        " ".join("" if x is None else f"{x:.4f}" for x in n.get("per_seed_optimal_M", [])),
                        thesis.get(e, "")])
    return buf.getvalue()


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("grid", help="grid file (JSON)")
    p.add_argument("--workdir", default=".", help="the folder that holds runs/")
    p.add_argument("--out", default=None, help="write {grid}.md and {grid}.csv into this folder")
    p.add_argument("--per-run", action="store_true", help="one row per run, with its return after optimal")
    a = p.parse_args(argv)
    if not os.path.isfile(a.grid):
        print(f"tables.py: error: no grid file '{a.grid}'", file=sys.stderr)
        return 2
    if a.per_run:
        print(per_run_markdown(per_run(a.grid, a.workdir)), end="")
        return 0
    grid, envs, rows = build(a.grid, a.workdir)
    md = markdown(grid, envs, rows)
    print(md, end="")
    if a.out:
        os.makedirs(a.out, exist_ok=True)
        with open(os.path.join(a.out, f"{grid['name']}.md"), "w") as f:
            f.write(md)
        with open(os.path.join(a.out, f"{grid['name']}.csv"), "w", newline="") as f:
            f.write(csv_text(grid, envs, rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
