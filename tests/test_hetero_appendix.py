"""ppo_hetero_centralized.py's appendix: the game's info fields and action repeat, the cached maps,
the input and resume checks, the Table 3.3 tracker and what it logs and summarises (as
benchmarks/table33.py reads it), and the figure maps (Figs. 3.1, 3.17)."""
import json
import os
import signal
import sys
import time
import types

import numpy as np
import pytest
import torch

from conftest import ROOT, assert_one_line_error
import ppo_hetero_centralized as ph
from test_hetero import game_at, walk  # noqa: F401  (game_at: a fixture)

FORWARD, USE = 0, 4


# The game ----------------------------------------------------------------------------------------
def test_setup_3_door_is_irreproducible_once_when_it_starts_to_open(game_at):  # noqa: F811
    """The tree filter (Sec. 3.3.2.2) cuts the skilled steps up to its last irreproducible one: the
    USE that starts the door, not the steps while it lowers (the agent walks through afterwards)."""
    env = game_at(3, True, 700, -176, 0)
    walk(env, FORWARD, 12)  # up to the door
    _, at_use = walk(env, USE, 1)
    info, after = walk(env, FORWARD, 40)
    assert at_use == [True] and not any(after)
    assert info["x"] > ph.shortcut_box(3)[1]  # through the opened door into the right room


def test_frame_skip_is_the_games_action_repeat(tmp_path):
    """--frame-skip reaches the game: one agent step is that many tics (35 tics/s)."""
    wad = str(tmp_path / "m.wad")
    ph.build_map(wad, 1, "sparse")
    env = ph.make_env(wad, 1, False, 100, 2)()
    try:
        env.reset(seed=1)
        game = env.unwrapped.game
        before = game.get_episode_time()
        env.step(FORWARD)
        assert game.get_episode_time() - before == 2
        assert env.unwrapped.metadata["render_fps"] == pytest.approx(35 / 2)
    finally:
        env.close()


def test_capture_video_records_game_0_only(tmp_path):
    """--capture-video: each agent's game 0 is recorded; its other games are not rendered or
    recorded (another recorder would overwrite game 0's file in the same folder)."""
    wad = str(tmp_path / "m.wad")
    ph.build_map(wad, 1, "sparse")
    args = types.SimpleNamespace(capture_video=True, setup=1, max_episode_steps=50, frame_skip=4,
                                 num_envs_per_agent=2)
    envs = ph.make_agent_envs(args, wad, True, run_dir=str(tmp_path))
    try:
        recorded = []
        for env in envs.envs:
            chain = []
            while hasattr(env, "env"):
                chain.append(type(env).__name__)
                env = env.env
            recorded.append(("RecordVideo" in chain, env.render_mode))
        assert recorded == [(True, "rgb_array"), (False, None)]
    finally:
        envs.close()


# Maps --------------------------------------------------------------------------------------------
def test_cached_maps_are_one_per_setup_and_spawn(tmp_path):
    """A run with another --spawn in the same --map-dir must not reuse the cached map of the first:
    a sparse run after a dense one starts at the sparse spawn."""
    args = types.SimpleNamespace(map_dir=str(tmp_path), setup=1, spawn="dense")
    dense = ph.map_path(args)
    args.spawn = "sparse"
    sparse = ph.map_path(args)
    assert dense != sparse
    env = ph.MyWayHome(sparse, 1, False)
    try:
        for seed in (1, 2, 3):
            _, info = env.reset(seed=seed)
            assert (round(info["x"]), round(info["y"])) == (240, -176)
    finally:
        env.close()


# Input and resume checks -------------------------------------------------------------------------
@pytest.mark.parametrize("argv, message", [
    (["--map-interval", "0"], "--map-interval must be positive"),  # else a ZeroDivisionError mid-run
    (["--config", "CC_CC_sh", "--tree-filter", "True", "--curiosity-type", "rnd"],
     "--tree-filter needs --curiosity centralized --curiosity-type counts"),  # the filter acts on counts
])
def test_more_bad_input_is_one_line(argv, message, capsys, monkeypatch):
    monkeypatch.setattr(ph, "make_envs", ph.make_agent_envs, raising=False)  # the helper patches make_envs
    monkeypatch.setattr(ph, "make_agent_envs", lambda *a, **k: pytest.fail("an env was built"))
    assert_one_line_error(ph, argv, message, capsys, monkeypatch)


def test_gamma_and_lambda_of_one_are_accepted():
    """[0, 1] includes 1: undiscounted returns and lambda = 1 (Monte Carlo advantages) are valid."""
    args = ph.resolve_args(ph.Args(gamma=1.0, gae_lambda=1.0))
    assert (args.gamma, args.gae_lambda) == (1.0, 1.0)


def _checkpoint_of(tmp_path, **flags):
    """A checkpoint file holding a resolved Args (what resolve_args reads from it)."""
    ph.save_checkpoint(str(tmp_path), {"args": vars(ph.resolve_args(ph.Args(**flags)))})
    return str(tmp_path / "checkpoint.pt")


def test_a_resume_may_extend_the_episode_budget_but_not_change_the_game(tmp_path):
    """table33_runs.sh resumes a run to its budget: --total-episodes is a run option; the spawn, the
    episode cap and the games per agent make another experiment (the trackers hold the old one)."""
    path = _checkpoint_of(tmp_path, setup=3, total_episodes=100)
    assert ph.resolve_args(ph.Args(setup=3, total_episodes=6000, resume=path)).total_episodes == 6000
    for flags, name in ((dict(spawn="dense"), "--spawn"),
                        (dict(max_episode_steps=2100), "--max-episode-steps"),
                        (dict(num_envs_per_agent=6), "--num-envs-per-agent")):
        with pytest.raises(ph.ConfigError, match=f"the checkpoint has {name} "):
            ph.resolve_args(ph.Args(setup=3, total_episodes=100, resume=path, **flags))


# The Table 3.3 tracker ---------------------------------------------------------------------------
def test_opt_success_counts_wins_through_the_shortcut_and_marks_80_percent():
    """_OPT (Table 3.3) is success through the shortcut: a game that used it and timed out is no
    success; episodes to 80% _OPT is the first full window at or above 0.8."""
    tr = ph.AgentTracker()
    for g in range(100):  # every game goes through the corridor, half of them reach the goal
        tr.add(g % 2 == 0, True, 300 if g % 2 == 0 else 2600)
    assert tr.opt_rate() == pytest.approx(0.5) and tr.episodes_to_80_opt is None
    tr = ph.AgentTracker()
    for g in range(100):  # all won, 85 of them through the corridor
        tr.add(True, g < 85, 300)
    assert tr.opt_rate() == pytest.approx(0.85) and tr.episodes_to_80_opt == 100
    assert tr.episodes_to_90 == 100


def test_steps_to_goal_is_over_the_successful_games_not_per_episode():
    """Table 3.3's steps to the goal: the mean over every successful game of the last 100 episodes,
    so an episode with two wins weighs twice as much as one with one."""
    tr = ph.AgentTracker(games=2)
    for won, length in ((True, 100), (True, 300), (True, 600), (False, 2600)):
        tr.add(won, False, length)
    assert tr.episodes == 2 and tr.steps_to_goal() == pytest.approx(1000 / 3)


def test_success_windows_are_the_last_100_also_after_a_resume():
    """success over the last 100 episodes and game success over the last 100 games, in a fresh
    tracker and in one restored from a checkpoint's state (whose windows must stay 100 long)."""
    tr = ph.AgentTracker()
    for _ in range(100):
        tr.add(False, False, 2600)
    restored = ph.AgentTracker()
    restored.load_state_dict(tr.state_dict())
    for t in (tr, restored):
        for _ in range(100):
            t.add(True, True, 400)
        assert t.success_rate() == 1.0 and t.game_success_rate() == 1.0 and t.opt_rate() == 1.0
        assert t.steps_to_goal() == 400.0 and t.episodes_to_90 == 190  # 90 wins in the last 100


def _trained_trackers():
    """Skilled: 100 episodes of 3 games, all won, 90 episodes through the corridor, then one
    game of a new episode lost; non-skilled: 100 episodes with 2 of 3 games won."""
    trackers = [ph.AgentTracker(games=3) for _ in ph.AGENTS]
    for e in range(100):
        for g in range(3):
            trackers[0].add(True, e < 90, 300 + g)
            trackers[1].add(g < 2, False, 500)
    trackers[0].add(False, False, 2600)  # in flight: not in the episode rates
    return trackers


def test_logged_metrics_are_per_episode_and_per_agent():
    """tracker_metrics: the success rates are per episode (an agent's 3 games, the thesis's unit),
    game success per game; _OPT is the skilled agent's; charts/episodic_return the mean success."""
    logs = ph.tracker_metrics(_trained_trackers())
    assert logs["skilled/success_rate"] == 1.0 and logs["skilled/game_success_rate"] == pytest.approx(0.99)
    assert logs["non_skilled/success_rate"] == pytest.approx(2 / 3)
    assert logs["skilled/success_rate_opt"] == pytest.approx(0.9)
    assert logs["skilled/episodes_to_80_success_opt"] == 100
    assert logs["skilled/episodes_to_90_success"] == 100
    assert logs["non_skilled/episodes_to_90_success"] is None
    assert logs["skilled/games"] == 301 and logs["skilled/episodes"] == 100
    assert logs["charts/episodic_return"] == pytest.approx((1 + 2 / 3) / 2)


def test_a_finished_runs_summary_gives_table_3_3s_row(tmp_path, monkeypatch):
    """summary.json holds what benchmarks/table33.py reads for a finished run (episodes to 90% per
    agent, to 80% _OPT, steps to the goal) and where the wall time went."""
    sys.path.insert(0, os.path.join(ROOT, "benchmarks"))
    import table33

    monkeypatch.setattr(ph.time, "time", lambda: 110.0)
    trackers = _trained_trackers()
    args = ph.resolve_args(ph.Args(setup=3))
    (tmp_path / "config.json").write_text(json.dumps(vars(args)))
    (tmp_path / "metrics.jsonl").write_text(json.dumps(ph.tracker_metrics(trackers)) + "\n")
    clock = {"start_step": 0, "start": 100.0, "rollout": 6.0, "learn": 3.5}
    summary = ph.write_summary(args, str(tmp_path), 1000, 10, False, clock, trackers)
    wall = (summary["wall_time_s"], summary["wall_time_rollout_s"], summary["wall_time_learn_s"])
    assert wall == (10.0, 6.0, 3.5)
    assert summary["skilled"]["episodes_to_90_success"] == 100
    assert summary["skilled"]["game_success_rate"] == pytest.approx(0.99)  # the lost game in flight
    _, name, cells, _ = table33.row(str(tmp_path))
    assert name == "CC_CC_sh_action_filter" and cells == ["100", "> 100", "100", "301.0", "500.0"]


# The figure maps ---------------------------------------------------------------------------------
def test_figure_maps_name_each_agents_visits_and_which_advantage_dominates():
    """Fig. 3.17: +1 where |A_ext| is larger than |beta A_int| on average, -1 where the weighted
    intrinsic one is, whatever their signs; NaN where no advantage landed. The visits map of each
    agent is its own."""
    maps = ph.FigureMaps()
    maps.visits[0][1, 1], maps.visits[1][2, 2] = 5, 7
    cells = np.array([[[3, 3], [4, 4]]])  # T = 1, N = 2
    maps.add_advantages(0, cells, np.array([[-2.0, 0.1]]), np.array([[0.5, -0.3]]))
    out = maps.arrays()
    assert out["visits_skilled"][1, 1] == 5 and out["visits_non_skilled"][2, 2] == 7
    assert out["visits_skilled"].sum() == 5 and out["visits_non_skilled"].sum() == 7
    dom = out["advantage_dominance_skilled"]
    assert dom[3, 3] == 1.0 and dom[4, 4] == -1.0 and np.isnan(dom[0, 0])
    assert np.isnan(out["advantage_dominance_non_skilled"]).all()


# Run management ----------------------------------------------------------------------------------
def test_runs_of_two_seeds_started_together_get_their_own_folders(tmp_path, monkeypatch):
    """run_grid starts the seeds of a grid at once: the default run name holds the seed, so two
    seeds started in the same second do not write into one folder."""
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(ph.time, "time", lambda: 1_700_000_000.0)
    monkeypatch.setattr(torch, "set_num_threads", lambda n: None)
    dirs = [ph.open_run(ph.resolve_args(ph.Args(seed=seed))) for seed in (1, 2)]
    assert dirs[0] != dirs[1]
    assert [json.loads(open(os.path.join(d, "config.json")).read())["seed"] for d in dirs] == [1, 2]


def test_a_resume_writes_its_own_config(tmp_path, monkeypatch):
    """config.json says what this launch runs with: a resume that extends --total-episodes (as
    table33_runs.sh does) rewrites it in the checkpoint's folder, and drops a finished run's summary."""
    monkeypatch.setattr(torch, "set_num_threads", lambda n: None)
    path = _checkpoint_of(tmp_path, setup=3, total_episodes=100)
    (tmp_path / "config.json").write_text(json.dumps({"total_episodes": 100}))
    (tmp_path / "summary.json").write_text(json.dumps({"interrupted": False}))  # it had finished
    run_dir = ph.open_run(ph.resolve_args(ph.Args(setup=3, total_episodes=6000, resume=path)))
    assert run_dir == str(tmp_path)
    assert not (tmp_path / "summary.json").exists()  # table33.py reads it as running again
    config = json.loads((tmp_path / "config.json").read_text())
    assert config["total_episodes"] == 6000 and config["resume"] == path


def test_a_second_signal_interrupts_at_once():
    """Ctrl-C or SIGTERM stops after the update; a second one does not wait for it (an update of
    a long rollout can take minutes); restore() puts the old handlers back."""
    before = signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)
    flag = ph.StopFlag()
    try:
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(0.05)
        assert flag.stop
        with pytest.raises(KeyboardInterrupt):
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(0.05)
    finally:
        flag.restore()
    assert (signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)) == before
