"""benchmarks/table33.py (Table 3.3 from ppo_hetero_centralized.py runs) and
benchmarks/random_agent_hetero.py (random play): the cases tests/test_tooling.py leaves open."""
import json
import os
import sys

import numpy as np
import pytest

from conftest import ROOT

sys.path.insert(0, os.path.join(ROOT, "benchmarks"))
import random_agent_hetero as rah  # noqa: E402
import table33  # noqa: E402


def run(tmp_path, name, config, rows, summary=None, **flags):
    """A hand-made run folder of ppo_hetero_centralized.py."""
    d = tmp_path / name
    d.mkdir()
    (d / "config.json").write_text(json.dumps({"config": config, **flags}))
    (d / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    if summary is not None:
        (d / "summary.json").write_text(json.dumps(summary))
    return str(d)


def r(ep_s, sr_s, opt, ep_n, sr_n, **extra):
    return {"skilled/episodes": ep_s, "skilled/success_rate": sr_s, "skilled/success_rate_opt": opt,
            "non_skilled/episodes": ep_n, "non_skilled/success_rate": sr_n, **extra}


# Table rows ---------------------------------------------------------------------------------------
def test_unreached_marks_name_each_agents_own_episode_count(tmp_path):
    """'> N' is the episodes that agent has had, not the other agent's."""
    d = run(tmp_path, "a", "CC_IC", [r(150, 0.5, 0.1, 130, 0.6)])
    _, _, cells, _ = table33.row(d)
    assert cells[:3] == ["> 150", "> 130", "> 150"]


def test_the_scripts_own_counts_are_read_from_the_last_row_after_a_resume(tmp_path):
    """A run begun before Dec 18 2026 (rows without the script's counts) and resumed since: the
    last row's counts are the script's and win over a crossing found in the older rows."""
    old = r(150, 0.95, 0.85, 150, 0.95)  # crosses every mark, without the script's counts
    new = r(200, 0.95, 0.85, 200, 0.95, **{"skilled/episodes_to_90_success": None,
                                            "non_skilled/episodes_to_90_success": 190,
                                            "skilled/episodes_to_80_success_opt": 180})
    _, _, cells, _ = table33.row(run(tmp_path, "a", "CC_IC", [old, new]))
    assert cells[:3] == ["> 200", "190", "180"]
    first = r(120, 0.5, 0.1, 120, 0.5, **{"skilled/episodes_to_90_success": None,
                                           "non_skilled/episodes_to_90_success": None,
                                           "skilled/episodes_to_80_success_opt": None})
    _, _, cells, _ = table33.row(run(tmp_path, "b", "CC_IC", [first, new]))
    assert cells[:3] == ["> 200", "190", "180"]


def _thesis_table():
    for path in (os.path.join(ROOT, "..", "shared", "reference", "thesis.txt"),
                 os.path.join(ROOT, "shared", "reference", "thesis.txt")):
        if os.path.exists(path):
            text = open(path, encoding="utf-8").read()
            break
    else:
        pytest.skip("no shared/reference/thesis.txt")
    start = text.index("TABLE 3.3:")
    rows = {}
    for line in text[start:start + 3000].splitlines():
        cols = [c.strip() for c in line.split("\t")]
        if len(cols) >= 7 and cols[0].startswith(("IC_", "CC_")):
            rows[cols[0]] = cols[:7]
    return rows


def test_the_thesis_rows_are_table_3_3s():
    """Every reference number beside a run is the thesis's (Table 3.3, ≥ as >=, ± as +-; the
    empty corridor column of the non-skilled agent left out)."""
    table = _thesis_table()
    assert set(table) == set(table33.THESIS)
    for name, cols in table.items():
        want = tuple(c.replace("≥", ">=").replace("±", "+-") for c in cols[1:4] + cols[5:7])
        assert table33.THESIS[name] == want, name


def test_run_names_keep_a_curiosity_off_after_0_suffix():
    """--curiosity-off-after-episodes 0 (curiosity off from the start) is a suffix too; unset is none."""
    assert table33.thesis_name({"config": "CC_CC_sh_action", "curiosity_off_after_episodes": 0}) \
        == "CC_CC_sh_action_0"
    assert table33.thesis_name({"config": "CC_CC_sh_action", "curiosity_off_after_episodes": 3000}) \
        == "CC_CC_sh_action_3000"
    assert table33.thesis_name({"config": "CC_CC_sh_action", "curiosity_off_after_episodes": None}) \
        == "CC_CC_sh_action"
    assert table33.thesis_name({"config": "IC_IC", "num_envs_per_agent": None}) == "IC_IC_3r"


def test_a_bf16_run_is_named_so_beside_the_thesis_row_of_its_configuration(tmp_path, monkeypatch):
    rows = [r(150, 0.5, 0.1, 130, 0.6)]
    runs = [run(tmp_path, "a", "CC_CC_sh_action_filter", rows),
            run(tmp_path, "b", "CC_CC_sh_action_filter", rows, bf16=True)]
    drawn = []
    monkeypatch.setattr(table33, "curves", lambda runs, out: drawn.extend(name for name, _ in runs))
    lines = table33.main(runs + ["--out", str(tmp_path / "c.png")])
    assert [line.split(" | ")[0] for line in lines[2:]] == [
        "| CC_CC_sh_action_filter (running)", "| CC_CC_sh_action_filter, thesis",
        "| CC_CC_sh_action_filter --bf16 (running)", "| CC_CC_sh_action_filter, thesis"]
    assert drawn == ["CC_CC_sh_action_filter", "CC_CC_sh_action_filter --bf16"]


def test_a_run_folder_without_metrics_is_a_clean_error_naming_it(tmp_path):
    """A run just started (config.json, no metrics.jsonl yet) is named in the error, not a traceback."""
    d = tmp_path / "fresh"
    d.mkdir()
    (d / "config.json").write_text(json.dumps({"config": "CC_IC"}))
    with pytest.raises(SystemExit) as e:
        table33.main([str(d)])
    assert "no metrics.jsonl" in str(e.value.code) and str(d) in str(e.value.code)


# The curves ---------------------------------------------------------------------------------------
def test_curves_plot_each_agents_own_rates_from_100_episodes_on(tmp_path, monkeypatch):
    """Each panel plots its agent's 100-episode success against its episodes, from the first row with
    100 episodes (100 included) to the last row; the skilled panel alone has the dashed _OPT curve."""
    figs = []
    monkeypatch.setattr(table33.plt, "close", lambda fig: figs.append(fig))
    rows = [r(50, 0.1, 0.0, 60, 0.2), r(100, 0.3, 0.1, 110, 0.4), r(150, 0.5, 0.2, 160, 0.6),
            r(200, 0.7, 0.3, 210, 0.8)]
    table33.curves([("CC_IC", rows)], str(tmp_path / "c.png"))
    assert (tmp_path / "c.png").exists()
    skilled, non_skilled = figs[0].axes

    def data(ax):
        return {ln.get_label(): (list(ln.get_xdata()), list(ln.get_ydata())) for ln in ax.lines
                if not ln.get_label().startswith("_")}
    s, n = data(skilled), data(non_skilled)
    assert set(s) == {"CC_IC", "CC_IC _OPT"} and set(n) == {"CC_IC"}
    assert s["CC_IC"][0] == [100, 150, 200] and np.allclose(s["CC_IC"][1], [0.3, 0.5, 0.7])
    assert s["CC_IC _OPT"][0] == [100, 150, 200] and np.allclose(s["CC_IC _OPT"][1], [0.1, 0.2, 0.3])
    assert n["CC_IC"][0] == [110, 160, 210] and np.allclose(n["CC_IC"][1], [0.4, 0.6, 0.8])


# Random play --------------------------------------------------------------------------------------
class ScriptedEnv:
    """Stands in for ph.MyWayHome: game k plays GAMES[k % len(GAMES)], a list of (shortcut, terminated)
    per step; past its end the game goes on without reaching the goal."""
    GAMES = [[(False, False), (True, False), (False, False), (False, True)],  # won at step 4, via shortcut
             [],  # never won
             [(False, False), (False, False), (False, True)]]  # won at step 3, the other way

    class action_space:
        n = 3

    made, seeds = [], []

    def __init__(self, wad, setup, skilled):
        ScriptedEnv.made.append((setup, skilled))
        self.game = -1

    def reset(self, seed=None):
        ScriptedEnv.seeds.append(seed)
        self.game, self.t = self.game + 1, 0
        return None, {}

    def step(self, action):
        script = self.GAMES[self.game % len(self.GAMES)]
        shortcut, done = script[self.t] if self.t < len(script) else (False, False)
        self.t += 1
        return None, float(done), done, False, {"shortcut": shortcut}

    def close(self):
        pass


@pytest.fixture
def scripted(monkeypatch):
    ScriptedEnv.made, ScriptedEnv.seeds = [], []
    monkeypatch.setattr(rah.ph, "MyWayHome", ScriptedEnv)
    monkeypatch.setattr(rah.ph, "build_map", lambda *a, **k: None)
    return ScriptedEnv


def test_random_play_counts_a_shortcut_anywhere_in_a_won_game_and_its_steps(scripted):
    """A game won after passing the corridor counts as through the shortcut even when the last step
    is not in it; the steps of a won game are the steps taken, the goal's included."""
    row = rah.play(3, True, games=3, seed=1, max_steps=6)
    assert (row["games"], row["success_rate"]) == (3, pytest.approx(2 / 3))
    assert row["success_through_shortcut"] == pytest.approx(1 / 3)
    assert row["mean_steps_of_successes"] == 3.5


def test_random_play_reports_every_50_games_for_the_agent_asked_on_fresh_seeds(scripted):
    """Running figures at 50, 100 and the last game; the non-skilled agent plays as itself; each
    game starts from its own seed."""
    reports = []
    rah.play(3, False, games=120, seed=7, max_steps=5, report=reports.append)
    assert [x["games"] for x in reports] == [50, 100, 120]
    assert scripted.made == [(3, False)]
    assert len(set(scripted.seeds)) == 120


def test_old_logs_count_episodes_not_games_at_the_crossing(tmp_path):
    """A log from before Dec 18 2026 (no script counts): the crossing is read in episodes (3 games
    each), not in games, though the rows log both."""
    rows = [r(90, 0.95, 0.9, 90, 0.95, **{"skilled/games": 270, "non_skilled/games": 270}),
            r(120, 0.92, 0.85, 110, 0.91, **{"skilled/games": 360, "non_skilled/games": 330})]
    _, _, cells, _ = table33.row(run(tmp_path, "a", "CC_IC", rows))
    assert cells[:3] == ["120", "110", "120"]
