"""Table 3.3 of the thesis (Setup 3) from ppo_hetero_centralized.py runs, beside the published rows,
and the success curves of both agents against episodes as a PNG.

    python benchmarks/table33.py runs/table33/* --out results/plots/table33.png

A run is a folder with config.json and metrics.jsonl (and summary.json once it has ended). Its
row: episodes (an agent's 3 games each) to 90% success over the last 100 episodes, per agent; the
skilled agent's episodes to 80% success through the corridor (_OPT); the steps to the goal of the
successful games of the last 100 episodes. A finished run's figures are its tracker's
(summary.json); a run still going is read from metrics.jsonl, at the first update whose logged
100-episode rate reaches the mark (the episode count then, so at most one update late), and is
marked "running". `> N` means not reached within the N episodes the run has had. One row per
run (the thesis's rows are one seed each). A run is named as the thesis names it: IC_IC with 3 or
6 games per agent is IC_IC_3r / IC_IC_6r, a preset with --curiosity-off-after-episodes 1000 gets
_1000 (CC_CC_sh_action_1000 is `--config CC_CC_sh_action --curiosity-off-after-episodes 1000`).
"""
import argparse
import json
import os
import sys

import numpy as np

import matplotlib

matplotlib.use("Agg")  # files only, no display
import matplotlib.pyplot as plt  # noqa: E402

AGENTS = ("skilled", "non_skilled")
# Thesis Table 3.3 (../shared/reference/thesis.txt, lines 1237-1249): episodes to 90% success
# (skilled, non-skilled), to 80% through the corridor (skilled), steps to the goal (mean +- std).
THESIS = {
    "IC_IC_3r": (">= 6000", ">= 6000", ">= 6000", "-", "-"),
    "IC_IC_6r": (">= 6000", ">= 6000", ">= 6000", "-", "-"),
    "CC_IC": ("1522", "1110", "3668", "410.72 +- 12.15", "470.98 +- 19.15"),
    "CC_CC_sh": ("1309", "1026", "3445", "403.07 +- 9.25", "455.88 +- 5.05"),
    "CC_CC_sh_action": ("1412", "1007", "2389", "456.81 +- 6.24", "530.27 +- 8.47"),
    "CC_CC_sh_action_filter": ("1208", "858", "2378", "418.47 +- 7.91", "492.2 +- 21.06"),
    "CC_CC_sh_action_1000": ("1213", "937", ">= 6000", "314.45 +- 7.17", "267 +- 3.17"),
    "CC_CC_sh_action_3000": ("1722", "886", "2472", "267.9 +- 7.57", "294.64 +- 3.44"),
}


def thesis_name(config):
    """The run's name in Table 3.3 (Sec. 3.4.2: IC_IC ran with 3 and with 6 games per agent)."""
    name = config["config"]
    if name == "IC_IC":
        name += f"_{config.get('num_envs_per_agent') or 3}r"
    if config.get("curiosity_off_after_episodes") is not None:
        name += f"_{config['curiosity_off_after_episodes']}"
    return name


def read_run(run_dir):
    """The run's config, its metrics rows and its summary (None while it runs). A line or a summary
    half written by a run killed while writing it is left out (the run reads as running)."""
    with open(os.path.join(run_dir, "config.json")) as f:
        config = json.load(f)
    rows = []
    with open(os.path.join(run_dir, "metrics.jsonl")) as f:
        for line in f:
            try:
                rows.append(json.loads(line))
            except ValueError:
                pass
    summary = None
    try:
        with open(os.path.join(run_dir, "summary.json")) as f:
            summary = json.load(f)
    except (OSError, ValueError):
        pass
    return config, rows, summary


def first_episode(rows, agent, key, mark):
    """The agent's episode count at the first row whose 100-episode `key` reaches mark."""
    for r in rows:
        v = r.get(f"{agent}/{key}")
        if r.get(f"{agent}/episodes", 0) >= 100 and v is not None and v == v and v >= mark:
            return r[f"{agent}/episodes"]
    return None


def row(run_dir):
    config, rows, summary = read_run(run_dir)
    last = rows[-1] if rows else {}
    finished = summary is not None and not summary.get("interrupted", False)
    cells = []
    for agent, key, mark, field in (("skilled", "success_rate", 0.9, "episodes_to_90_success"),
                                    ("non_skilled", "success_rate", 0.9, "episodes_to_90_success"),
                                    ("skilled", "success_rate_opt", 0.8, "episodes_to_80_success_opt")):
        if finished:
            n = summary[agent][field]
        elif rows and f"{agent}/{field}" in rows[-1]:  # the script's own count, with its rule after a resume
            n = rows[-1][f"{agent}/{field}"]
        else:  # logs from before Dec 18 2026
            n = first_episode(rows, agent, key, mark)
        cells.append(f"{n:,}" if n is not None else f"> {last.get(f'{agent}/episodes', 0):,}")
    for agent in AGENTS:
        steps = summary[agent]["steps_to_goal"] if finished else last.get(f"{agent}/steps_to_goal")
        cells.append(f"{steps:.1f}" if steps is not None and steps == steps else "-")
    label = thesis_name(config) + (" --bf16" if config.get("bf16") else "")  # a float32 row otherwise
    return thesis_name(config), label + ("" if finished else " (running)"), cells, rows


def curves(runs, out):
    """Success over the last 100 episodes against episodes, one panel per agent; the skilled
    panel also has the success through the corridor (dashed)."""
    fig, axes = plt.subplots(1, 2, figsize=(11, 4), sharey=True)
    for ax, agent in zip(axes, AGENTS):
        for config, rows in runs:
            ep = np.array([r.get(f"{agent}/episodes", 0) for r in rows], float)
            keep = ep >= 100  # the rate is over the last 100 episodes: shown once there are 100
            sr = np.array([r.get(f"{agent}/success_rate", np.nan) for r in rows], float)
            line, = ax.plot(ep[keep], sr[keep], label=config)
            if agent == "skilled":
                opt = np.array([r.get("skilled/success_rate_opt", np.nan) for r in rows], float)
                ax.plot(ep[keep], opt[keep], "--", color=line.get_color(), label=f"{config} _OPT")
        ax.axhline(0.9, color="black", lw=0.8)
        if agent == "skilled":
            ax.axhline(0.8, color="brown", lw=0.8, ls="--")
        ax.set_title(f"{agent} agent, Setup 3")
        ax.set_xlabel("episodes (3 games each)")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("success rate, last 100 episodes")
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)
    fig.savefig(out, dpi=120)
    plt.close(fig)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("runs", nargs="+", help="run folders of ppo_hetero_centralized.py")
    p.add_argument("--out", default=None, help="the PNG of the success curves (none if not given)")
    a = p.parse_args(argv)
    missing = [r for r in a.runs if not os.path.exists(os.path.join(r, "metrics.jsonl"))]
    if missing:
        sys.exit(f"table33.py: error: no metrics.jsonl in {', '.join(missing)}")
    head = ("| run | 90% SR skilled | 90% SR non-skilled | 80% SR corridor, skilled | steps to goal, skilled "
            "| steps to goal, non-skilled |")
    lines = [head, "|" + "---|" * 6]
    drawn = []
    for r in a.runs:
        config, name, cells, rows = row(r)
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
        if config in THESIS:
            lines.append(f"| {config}, thesis | " + " | ".join(THESIS[config]) + " |")
        drawn.append((name.removesuffix(" (running)"), rows))
    print("\n".join(lines))
    if a.out:
        curves(drawn, a.out)
        print(f"curves: {a.out}")
    return lines


if __name__ == "__main__":
    main()
