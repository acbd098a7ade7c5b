"""ppo_hetero_centralized.py: the modified maps in the real game, the critic and curiosity
formulas on hand-made values, presets, bad input and smoke runs of every mode."""
import copy
import json
import types

import numpy as np
import pytest
import torch
import vizdoom

from conftest import assert_one_line_error, hide_module, run_main
import ppo_hetero_centralized as ph

FORWARD, USE_OR_CROUCH = 0, 4


def face(env, angle):
    """Turn in place until the agent looks at `angle` degrees (0 = east)."""
    for _ in range(300):
        d = (angle - env.game.get_game_variable(vizdoom.GameVariable.ANGLE) + 540) % 360 - 180
        if abs(d) < 4:
            return
        env.game.make_action([0, 0, 1, 0] if d > 0 else [0, 1, 0, 0], 1)
    raise AssertionError("could not turn")


def walk(env, action, steps):
    info = {}
    irreproducibles = []
    for _ in range(steps):
        _, reward, terminated, _, info = env.step(action)
        irreproducibles.append(info["irreproducible"])
        if terminated:
            break
    return info, irreproducibles


@pytest.fixture
def game_at(tmp_path):
    envs = []

    def make(setup, skilled, x, y, angle):
        wad = str(tmp_path / f"s{setup}_{x}_{y}.wad")
        ph.build_map(wad, setup, "dense", extra_spot=(x, y, 27))
        env = ph.MyWayHome(wad, setup, skilled)
        envs.append(env)
        env.reset(seed=1)
        face(env, angle)
        return env

    yield make
    for env in envs:
        env.close()


def test_bilinear_matrix_by_hand():
    assert np.allclose(ph.bilinear_matrix(2, 4), [[0.5, 0.5, 0, 0], [0, 0, 0.5, 0.5]])
    assert np.allclose(ph.bilinear_matrix(3, 2), [[1, 0], [0.5, 0.5], [0, 1]])


def test_frames_are_resized_bilinearly_so_a_thin_wall_is_never_dropped(game_at):
    rows, cols = ph.resize_matrices(42)
    assert np.allclose(rows @ np.full((120, 160), 7.0) @ cols, 7.0)  # weights sum to 1
    for c in range(160):  # a 1-pixel vertical line anywhere stays visible (nearest keeps 42 of 160)
        screen = np.zeros((120, 160), np.float32)
        screen[:, c] = 1.0
        assert (rows @ screen @ cols).max() > 0.02, c
    env = game_at(3, True, 544, -672, 90)  # the frames the agents get are made that way
    frame = env._read()[0]
    assert np.allclose(frame, rows @ env.game.get_state().screen_buffer.astype(np.float32) @ cols / 255.0)


@pytest.mark.parametrize("setup", [1, 2, 3])
def test_every_sidedef_is_used_once(setup, tmp_path):
    m = ph.build_map(str(tmp_path / "m.wad"), setup, "dense")
    used = sorted(int(line[k]) for line in m.lines for k in ("sidefront", "sideback") if k in line)
    assert used == list(range(len(m.sides)))
    # the stock map and the corridor's three boxes; Setup 3: five rooms and the door block (24, as
    # the author's published map)
    assert len(m.sectors) == {1: 18 + 3, 2: 18 + 3, 3: 24}[setup]


@pytest.mark.parametrize("setup, start, angle, passed", [
    (1, (700, -176), 0, lambda x, y: x > 960),      # into the right room
    (2, (500, -448), 0, lambda x, y: x > 1000),     # under the goal alcove
    (3, (700, -176), 0, lambda x, y: x > 960),
])
def test_the_corridor_blocks_the_non_skilled_and_lets_the_skilled_pass(game_at, setup, start, angle, passed):
    x0 = ph.shortcut_box(setup)[0]
    env = game_at(setup, False, *start, angle)
    info, irreproducibles = walk(env, FORWARD, 40)
    assert info["x"] < x0 and not passed(info["x"], info["y"]) and not any(irreproducibles)
    env = game_at(setup, True, *start, angle)
    if setup == 3:
        walk(env, FORWARD, 12)  # up to the door
        _, irreproducibles = walk(env, USE_OR_CROUCH, 1)
        assert irreproducibles == [True]  # the door started to open: not reproducible
        info, _ = walk(env, FORWARD, 40)
    else:
        info, irreproducibles = walk(env, USE_OR_CROUCH, 60)
        assert any(irreproducibles)  # inside the low section
    assert passed(info["x"], info["y"]), info


def test_the_door_stays_shut_when_only_pushed(game_at):
    env = game_at(3, True, 700, -176, 0)
    info, _ = walk(env, FORWARD, 40)
    assert info["x"] < ph.shortcut_box(3)[0]


def test_the_door_opens_from_the_middle_right_room_only(game_at):
    env = game_at(3, True, 1000, -176, 180)  # in the right room, facing the block
    walk(env, FORWARD, 12)
    _, irreproducibles = walk(env, USE_OR_CROUCH, 3)
    info, _ = walk(env, FORWARD, 40)
    assert not any(irreproducibles) and info["x"] > ph.shortcut_box(3)[1]  # USE did nothing: still in the right room


def test_the_goal_step_returns_a_blank_frame_as_the_thesis_code(game_at):
    env = game_at(3, False, 1040, -400, 270)  # above the armour in the lengthened goal alcove, facing it
    for _ in range(20):
        frame, reward, terminated, _, info = env.step(FORWARD)
        if terminated:
            break
    assert terminated and reward == 1.0 and not frame.any()  # RND's s' there: zeros, not the last view
    assert (info["x"], info["y"]) == ph.GOAL_XY[3]


def test_setup_3_starts_in_the_far_room_facing_north(tmp_path):
    wad = str(tmp_path / "s3.wad")
    ph.build_map(wad, 3, "very-sparse")
    env = ph.MyWayHome(wad, 3, True)
    try:
        for seed in (1, 2, 3):
            _, info = env.reset(seed=seed)
            angle = env.game.get_game_variable(vizdoom.GameVariable.ANGLE)
            assert (round(info["x"]), round(info["y"]), round(angle)) == (656, -896, 90)
    finally:
        env.close()


def test_setup_3_spawns_very_sparse_by_default():
    assert ph.resolve_args(ph.Args(setup=3)).spawn == "very-sparse"
    assert ph.resolve_args(ph.Args(setup=1)).spawn == "dense"


@pytest.mark.parametrize("spawn, where", [("sparse", (240, -176)), ("very-sparse", (544, -672))])
def test_fixed_spawns(spawn, where, tmp_path):
    wad = str(tmp_path / f"{spawn}.wad")
    ph.build_map(wad, 1, spawn)
    env = ph.MyWayHome(wad, 1, False)
    try:
        for seed in (1, 2):
            _, info = env.reset(seed=seed)
            assert abs(info["x"] - where[0]) < 1 and abs(info["y"] - where[1]) < 1
    finally:
        env.close()


def test_dense_spawn_varies(tmp_path):
    wad = str(tmp_path / "dense.wad")
    ph.build_map(wad, 3, "dense")
    env = ph.MyWayHome(wad, 3, False)
    try:
        starts = {tuple(np.round([info["x"], info["y"]])) for info in (env.reset(seed=s)[1] for s in range(8))}
    finally:
        env.close()
    assert len(starts) >= 4


def test_state_values_sum_pi_q_over_each_agents_actions():
    q = torch.tensor([[1.0, 2.0, 3.0, 4.0, 10.0]])
    skilled = torch.tensor([[0.1, 0.2, 0.3, 0.2, 0.2]])
    non_skilled = torch.tensor([[0.25, 0.25, 0.25, 0.25]])
    # Eq. 3.3 by hand: 0.1 + 0.4 + 0.9 + 0.8 + 2.0 = 4.2 and (1 + 2 + 3 + 4) / 4 = 2.5
    assert ph.state_values(q, skilled).item() == pytest.approx(4.2)
    assert ph.state_values(q, non_skilled).item() == pytest.approx(2.5)


@pytest.mark.parametrize("setup, special", [(1, [1, 0, 0, 1]), (3, [0, 0, 0, 1])])
def test_the_non_skilled_agent_has_no_special_action(setup, special, tmp_path):
    assert ph.Actor(ph.N_UNION - 1)(torch.zeros(2, 4, 42, 42)).shape == (2, 4)
    assert ph.Actor(ph.N_UNION)(torch.zeros(2, 4, 42, 42)).shape == (2, 5)
    wad = str(tmp_path / "m.wad")
    ph.build_map(wad, setup, "dense")
    moves = [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 0]]  # forward, right, left, nothing
    for skilled, n in ((True, 5), (False, 4)):
        env = ph.MyWayHome(wad, setup, skilled)
        try:  # crouch + forward (Setups 1, 2) or USE (Setup 3) is the skilled agent's fifth action only
            assert env.action_space.n == n and env.actions == moves + ([special] if skilled else [])
        finally:
            env.close()


def test_cells_and_keys():
    assert ph.cell_of(160.0, -976.0) == (0, 0)  # Setup 3's extended map's corner
    assert ph.cell_of(1119.9, 127.9) == (29, 34)
    assert ph.cell_of(240.0, -176.0) == (2, 25)  # (80 // 32, 800 // 32)
    assert ph.cell_of(5000.0, -5000.0) == (29, 0)  # clipped to the grid
    assert ph.count_key((2, 25), 3, (3, 25), state_action=False) == (3, 25, 0)
    assert ph.count_key((2, 25), 3, (3, 25), state_action=True) == (2, 25, 3)


def test_counts_bonus_and_sharing():
    ind = ph.CountCuriosity("independent", False, 1)
    assert [ind.step(0, 0, (1, 1, 0)) for _ in range(4)] == pytest.approx([1, 1 / 2 ** 0.5, 1 / 3 ** 0.5, 0.5])
    assert ind.step(1, 0, (1, 1, 0)) == 1.0  # the other agent's table is its own
    cen = ph.CountCuriosity("centralized", False, 1)
    cen.step(0, 0, (1, 1, 0))
    assert cen.step(1, 0, (1, 1, 0)) == pytest.approx(1 / 2 ** 0.5)


def test_tree_filter_drops_the_skilled_steps_up_to_the_last_irreproducible_one():
    c = ph.CountCuriosity("centralized", True, 1)
    a, b, s, d, e = (1, 1, 0), (2, 1, 0), (3, 1, 4), (4, 1, 0), (5, 1, 0)
    c.step(0, 0, a)
    c.step(0, 0, b)
    c.step(0, 0, s, irreproducible=True)
    c.step(0, 0, d)
    assert c.views[1].sum() == 0  # held back until the episode ends
    c.step(0, 0, e, done=True)
    assert c.views[1][d] == 1 and c.views[1][e] == 1
    assert c.views[1][a] == c.views[1][b] == c.views[1][s] == 0
    assert all(c.views[0][k] == 1 for k in (a, b, s, d, e))
    c.step(1, 0, a)  # the non-skilled agent's own steps count in both views
    assert c.views[0][a] == 2 and c.views[1][a] == 1


def test_gae_bootstraps_truncations_and_not_terminals():
    r = np.array([[0.0], [1.0]], np.float32)
    v = np.array([[0.5], [0.5]], np.float32)
    nv = np.array([[0.5], [2.0]], np.float32)
    term = np.array([[0.0], [1.0]], np.float32)
    adv = ph.gae(r, v, nv, term, term, 0.9, 1.0)
    assert adv[1, 0] == pytest.approx(0.5)  # 1 - 0.5, no bootstrap
    assert adv[0, 0] == pytest.approx(0.0 + 0.9 * 0.5 - 0.5 + 0.9 * 0.5)
    trunc = ph.gae(r, v, nv, np.zeros_like(term), term, 0.9, 1.0)
    assert trunc[1, 0] == pytest.approx(1.0 + 0.9 * 2.0 - 0.5)


@pytest.mark.parametrize("config, setup, expected", [
    ("PPO", 3, ("independent", "none", "state", False, "counts")),
    ("IC_IC", 1, ("independent", "independent", "state", False, "rnd")),  # Sec. 3.4.1: RND in Setups 1, 2
    ("IC_CC", 1, ("independent", "centralized", "state", False, "rnd")),
    ("CC_CC_sh_action", 1, ("centralized", "centralized", "state-action", False, "counts")),
    ("CC_IC", 3, ("uvfa", "independent", "state", False, "counts")),
    ("CC_IC", 2, ("centralized", "independent", "state", False, "rnd")),
    ("CC_CC_sh", 3, ("uvfa", "centralized", "state", False, "counts")),
    ("CC_CC_sh_action", 3, ("uvfa", "centralized", "state-action", False, "counts")),
    ("CC_CC_sh_action_filter", 3, ("uvfa", "centralized", "state-action", True, "counts")),
])
def test_presets(config, setup, expected):
    args = ph.resolve_args(ph.Args(config=config, setup=setup))
    assert (args.critic, args.curiosity, args.curiosity_input, args.tree_filter, args.curiosity_type) == expected


def test_explicit_flags_override_a_preset():
    args = ph.resolve_args(ph.Args(config="CC_CC_sh_action_filter", critic="centralized", tree_filter=False))
    assert (args.critic, args.tree_filter, args.curiosity_input) == ("centralized", False, "state-action")


def test_setup_defaults():
    assert (ph.resolve_args(ph.Args(setup=3)).num_envs_per_agent, ph.resolve_args(ph.Args(setup=3)).max_episode_steps) == (3, 2600)
    assert (ph.resolve_args(ph.Args(setup=1)).num_envs_per_agent, ph.resolve_args(ph.Args(setup=2)).max_episode_steps) == (1, 2100)


@pytest.mark.parametrize("argv, message", [
    (["--beta", "-1"], "--beta must not be negative"),
    (["--num-steps", "0"], "--num-steps must be positive"),
    (["--max-grad-norm", "0"], "--max-grad-norm must be positive"),  # 0 would zero every gradient
    (["--tree-filter", "True", "--curiosity", "independent"], "--tree-filter needs --curiosity centralized"),
    (["--curiosity-type", "rnd", "--tree-filter", "False"], "--curiosity-input state-action needs --curiosity-type counts"),
    (["--gamma", "1.5"], "--gamma must be in [0, 1]"),
    (["--setup", "3", "--spawn", "sparse"], "--setup 3 (the thesis's extended map) has --spawn very-sparse"),
])
def test_bad_input_is_one_line(argv, message, capsys, monkeypatch):
    monkeypatch.setattr(ph, "make_envs", ph.make_agent_envs, raising=False)  # the helper patches make_envs
    monkeypatch.setattr(ph, "make_agent_envs", lambda *a, **k: pytest.fail("an env was built"))
    assert_one_line_error(ph, argv, message, capsys, monkeypatch)


TINY = ["--num-steps", "8", "--total-timesteps", "32", "--num-envs-per-agent", "2", "--obs-norm-init-steps", "4",
        "--progress-interval", "1000", "--no-save-images"]


@pytest.mark.parametrize("extra", [
    ["--config", "PPO"],
    ["--config", "IC_IC"],
    ["--config", "IC_CC", "--setup", "1", "--curiosity-type", "rnd"],
    ["--config", "CC_IC", "--setup", "2", "--curiosity-type", "rnd"],
    ["--config", "CC_CC_sh"],
    ["--config", "CC_CC_sh_action_filter"],
    ["--config", "CC_CC_sh_action_filter", "--bf16"],
    ["--critic", "centralized", "--curiosity", "centralized", "--curiosity-type", "counts", "--setup", "1"],
])
def test_smoke_runs(extra, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    summary = run_main(ph, TINY + extra + ["--map-dir", str(tmp_path / "maps"), "--run-name", "r"])
    assert summary["global_step"] == 32 and summary["agent_steps_total"] == 64  # 2 updates of 8 steps x 2 envs
    # SPS counts both agents' steps, over the same wall time as wall_time_s (a fresh run)
    assert summary["SPS"] == pytest.approx(summary["agent_steps_total"] / summary["wall_time_s"])
    run = tmp_path / "runs" / "r"
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert len(rows) == 2 and "skilled/success_rate" in rows[-1] and "non_skilled/entropy" in rows[-1]
    visits = np.load(run / "visits_skilled.npy")
    assert visits.shape == (30, 35) and visits.sum() == 32
    for name in ("visits_non_skilled", "value_diff", "advantage_dominance_skilled", "advantage_dominance_non_skilled"):
        assert np.load(run / f"{name}.npy").shape == (30, 35)


def test_bf16_trunk_is_close_to_float32_and_keeps_float32_weights():
    torch.manual_seed(0)
    actor = ph.Actor(5)
    fast = ph.Actor(5, bf16=True)
    fast.load_state_dict(actor.state_dict())
    obs = torch.rand(16, 4, 42, 42)
    h32, h16 = actor.net[0](obs), fast.net[0](obs)
    assert h16.dtype == torch.float32 and not torch.equal(h32, h16)  # it did run in bfloat16
    assert (h16 - h32).abs().max() < 0.03 * h32.abs().max()
    fast(obs).sum().backward()
    assert all(p.dtype == torch.float32 and p.grad is not None and p.grad.dtype == torch.float32 for p in fast.parameters())


def _update_batch(actor, T=4, N=2, ratio=1.0, adv=None, seed=0, n_actions=5):
    """A hand-made rollout whose old log-probs make the first epoch's ratio exactly `ratio`."""
    torch.manual_seed(seed)
    with torch.no_grad():
        obs = torch.rand(T, N, 4, 42, 42)
        act = torch.randint(0, n_actions, (T, N))
        logp = torch.distributions.Categorical(logits=actor(obs.reshape(T * N, 4, 42, 42))).log_prob(act.reshape(-1))
    if adv is None:
        adv = np.array([[0.5, -0.3], [0.0, 0.1], [-0.2, 0.0], [1.0, 0.2]], np.float32)
    return {"obs": obs.numpy(), "act": act.numpy(), "logp": (logp.reshape(T, N) - np.log(ratio)).numpy(),
            "adv": adv, "ret_ext": np.full((T, N), 0.7, np.float32), "ret_int": np.full((T, N), -0.4, np.float32)}


def ppo_update(actor, actor_opt, critic, critic_opt, b, args, agent_id):
    """The script's PPO update on one agent's batch: its actor's half and its critic's, the logs of both."""
    return {**ph.actor_update(actor, actor_opt, b, args, agent_id),
            **ph.critic_update(critic, critic_opt, b, args, agent_id)}


@pytest.mark.parametrize("norm_adv", [False, True])
def test_ppo_update_uses_the_advantages_as_they_are_unless_norm_adv(norm_adv):
    args = ph.resolve_args(ph.Args(update_epochs=1, norm_adv=norm_adv))
    actor, critic = ph.Actor(5), ph.Critic("centralized")
    b = _update_batch(actor, ratio=1.5, adv=np.array([[0.5, 0.0], [0.0, 0.1], [0.0, 0.0], [1.0, -0.2]], np.float32))
    logs = ppo_update(actor, torch.optim.Adam(actor.parameters()), critic, torch.optim.Adam(critic.parameters()),
                         b, args, 0)
    # first epoch: ratio 1.5 for every sample, clipped to 1.2 where A > 0, so the loss depends on the
    # advantages' scale as well as their centre: mean over samples of max(-1.5 A, -1.2 A)
    A = torch.as_tensor(b["adv"]).reshape(-1)
    if norm_adv:
        A = (A - A.mean()) / (A.std() + 1e-8)
    expected = torch.maximum(-1.5 * A, -1.2 * A).mean().item()
    assert logs["skilled/policy_loss"] == pytest.approx(expected, abs=1e-5)


@pytest.mark.parametrize("starts_at, cut", [([(0, 0), (3, 1)], 2), ([(1, 0)], 0)], ids=["t0-t3", "t1"])
def test_uvfa_lstm_in_stretches_equals_step_by_step(starts_at, cut):
    # cut: the step after which the first stretch ends (a start at t = 1 cuts after t = 0)
    torch.manual_seed(0)
    critic = ph.Critic("uvfa")
    T, N = 6, 2
    obs = torch.rand(T, N, 4, 42, 42)
    act = torch.randint(0, 5, (T, N))
    starts = torch.zeros(T, N)
    for t, n in starts_at:
        starts[t, n] = 1.0
    states = {}
    e, i, last = critic(obs, act, 1, starts, critic.initial_state(N), states=states)
    assert sorted(states) == [cut, T - 1]
    # by hand, one step at a time, clearing the state where an episode starts
    state = critic.initial_state(N)
    for t in range(T):
        keep = (1.0 - starts[t]).view(1, N, 1)
        state = (state[0] * keep, state[1] * keep)
        e_t, i_t, state = critic(obs[t:t + 1], act[t:t + 1], 1, torch.zeros(1, N), state)
        assert torch.allclose(e_t[0], e[t], atol=1e-5) and torch.allclose(i_t[0], i[t], atol=1e-5)
        if t == cut:
            assert torch.allclose(state[0], states[cut][0], atol=1e-6)
    assert torch.allclose(state[1], last[1], atol=1e-6)


def test_checkpoint_resume_and_a_refused_resume(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    first = TINY + ["--map-dir", str(tmp_path / "maps"), "--run-name", "r", "--save-model", "--checkpoint-interval", "1"]
    run_main(ph, first)
    path = tmp_path / "runs" / "r" / "checkpoint.pt"
    ckpt = ph.load_checkpoint(path)
    # the skilled view counts both agents' steps; the non-skilled one its own and the skilled
    # agent's that the tree filter held back: a resume restarts the games in flight, so the
    # checkpoint counts them as those games' end would
    assert ckpt["update"] == 2 and ckpt["global_step"] == 32
    assert json.loads((tmp_path / "runs" / "r" / "config.json").read_text())["num_envs_per_agent"] == 2
    assert {o["param_groups"][0]["eps"] for o in ckpt["actor_optimizers"] + ckpt["critic_optimizers"]} == {1e-8}
    assert ckpt["counts"][0].sum() == 64 and ckpt["counts"][1].sum() == 64
    # a run killed after its checkpoint had logged one more update; the resumed run redoes it
    metrics = tmp_path / "runs" / "r" / "metrics.jsonl"
    metrics.write_text(metrics.read_text() + json.dumps({"global_step": 48, "update": 3, "stale": True}) + "\n"
                       + '{"global_st')  # and a half-written line
    more = [a if a != "32" else "64" for a in TINY] + ["--map-dir", str(tmp_path / "maps"), "--resume", str(path),
                                                      "--save-model"]
    summary = run_main(ph, more)
    assert summary["global_step"] == 64 and summary["updates"] == 4
    rows = (tmp_path / "runs" / "r" / "metrics.jsonl").read_text().splitlines()
    assert [json.loads(r)["update"] for r in rows] == [1, 2, 3, 4] and "stale" not in rows[2]
    after = ph.load_checkpoint(path)
    assert after["counts"][0].sum() == 128  # the counts carried over
    # the games in flight were lost: the episodes-to marks wait until every game could have ended
    assert [t["hold_until"] for t in after["trackers"]] == [32 + 2 * 2600] * 2  # Setup 3's 2600 steps
    assert run_main(ph, more + ["--setup", "1"]) == 2


def test_sigterm_stops_after_the_update_and_writes_a_checkpoint(tmp_path, monkeypatch):
    import os
    import signal
    monkeypatch.chdir(tmp_path)
    calls = []
    real = ph.actor_update

    def update_then_signal(*a, **k):
        calls.append(1)
        if len(calls) == 2:  # during the first update's second agent
            os.kill(os.getpid(), signal.SIGTERM)
        return real(*a, **k)

    monkeypatch.setattr(ph, "actor_update", update_then_signal)
    argv = [a if a != "32" else "1600" for a in TINY] + ["--map-dir", str(tmp_path / "maps"), "--run-name", "s"]
    summary = run_main(ph, argv)
    assert summary["interrupted"] and summary["updates"] == 1
    assert (tmp_path / "runs" / "s" / "checkpoint.pt").exists()


def test_capture_video_records_game_0_of_each_agent(tmp_path, monkeypatch):
    import moviepy  # noqa: F401  (pinned in requirements.txt: this test must run, not skip)
    monkeypatch.chdir(tmp_path)
    run_main(ph, TINY + ["--map-dir", str(tmp_path / "maps"), "--run-name", "v", "--capture-video"])
    for agent in ("skilled", "non_skilled"):
        videos = list((tmp_path / "runs" / "v" / "videos" / agent).glob("*.mp4"))
        assert videos and all(v.stat().st_size > 0 for v in videos), agent


def test_capture_video_without_moviepy_is_one_line(capsys, monkeypatch):
    hide_module(monkeypatch, "moviepy")
    monkeypatch.setattr(ph, "make_envs", ph.make_agent_envs, raising=False)  # the helper patches make_envs
    monkeypatch.setattr(ph, "make_agent_envs", lambda *a, **k: pytest.fail("an env was built"))
    monkeypatch.setattr(ph, "map_path", lambda *a, **k: pytest.fail("a map was built"))
    assert_one_line_error(ph, ["--capture-video"], "--capture-video needs the optional package moviepy", capsys, monkeypatch)


def test_wandb_offline(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("WANDB_MODE", "offline")
    summary = run_main(ph, TINY + ["--map-dir", str(tmp_path / "maps"), "--run-name", "w", "--track"])
    assert summary["global_step"] == 32
    assert list((tmp_path / "runs" / "w" / "wandb").glob("offline-run-*"))


def walking_distance(m, start, goal, skilled, step=8.0, radius=15.0):
    """Shortest walking route (map units) on an 8-unit grid of the map's floor; a crouched
    step costs 2 (half speed), the low section and the door are the skilled agent's only.
    A grid point must be `radius` from any blocking wall (the player is 32 units wide)."""
    import heapq
    xs, ys = np.arange(160.0, 1120.0, step) + step / 2, np.arange(-976.0, 128.0, step) + step / 2
    px, py = np.meshgrid(xs, ys, indexing="ij")
    ends = [m.ends(i) for i in range(len(m.lines))]
    cost = np.full(px.shape, np.inf)
    for s, sector in enumerate(m.sectors):
        inside = np.zeros(px.shape, bool)
        for i, line in enumerate(m.lines):
            sides = [int(line[k]) for k in ("sidefront", "sideback") if k in line]
            if [int(m.sides[d]["sector"]) for d in sides].count(s) != 1:
                continue  # not on this sector's boundary
            (x1, y1), (x2, y2) = ends[i]
            crosses = ((y1 > py) != (y2 > py)) & (px < x1 + (py - y1) * (x2 - x1) / (y2 - y1 + 1e-12))
            inside ^= crosses
        room = float(sector["heightceiling"]) - float(sector["heightfloor"])
        c = 1.0 if room >= 56 else (2.0 if room >= 28 else 1.0)  # standing, crouched, or the door (opened)
        if room < 56 and not skilled:
            c = np.inf
        cost[inside] = c
    for i, line in enumerate(m.lines):  # keep the player's radius off the blocking walls
        if "sideback" in line:
            continue
        (x1, y1), (x2, y2) = ends[i]
        d = np.array([x2 - x1, y2 - y1])
        t = np.clip(((px - x1) * d[0] + (py - y1) * d[1]) / (d @ d), 0, 1)
        cost[np.hypot(px - (x1 + t * d[0]), py - (y1 + t * d[1])) < radius] = np.inf
    node = lambda x, y: (int((x - 160) // step), int((y + 976) // step))  # noqa: E731
    src, dst = node(*start), node(*goal)
    best, heap = {src: 0.0}, [(0.0, src)]
    while heap:
        dist, (i, j) = heapq.heappop(heap)
        if (i, j) == dst:
            return dist
        if dist > best[(i, j)]:
            continue
        for di in (-1, 0, 1):
            for dj in (-1, 0, 1):
                a, b = i + di, j + dj
                if (di or dj) and 0 <= a < px.shape[0] and 0 <= b < px.shape[1] and np.isfinite(cost[a, b]):
                    nd = dist + step * np.hypot(di, dj) * max(cost[a, b], cost[i, j])
                    if nd < best.get((a, b), np.inf):
                        best[(a, b)] = nd
                        heapq.heappush(heap, (nd, (a, b)))
    return np.inf


@pytest.mark.parametrize("setup", [1, 2, 3])
def test_the_shortcut_is_shorter_for_the_skilled_agent_only(setup, tmp_path):
    stock = ph.UdmfMap(dict(ph.read_wad(ph.STOCK_WAD))["TEXTMAP"].decode())
    m = ph.build_map(str(tmp_path / "m.wad"), setup, "very-sparse")
    goal = ph.GOAL_XY[setup]
    if setup == 3:  # the extended map: the far start; without the door the route is the non-skilled one
        start = ph.SETUP3_THINGS["10", "9001"][:2]
        normal = walking_distance(m, start, goal, skilled=False)
        assert normal > walking_distance(stock, (544.0, -672.0), ph.GOAL_XY[1], skilled=False) + 300  # farther
    else:
        start = (544.0, -672.0)  # the very sparse spawn
        normal = walking_distance(stock, start, goal, skilled=False)
        assert walking_distance(m, start, goal, skilled=False) == normal
    assert np.isfinite(normal)
    assert walking_distance(m, start, goal, skilled=True) < 0.85 * normal  # crouching counted at half speed


def test_setup_3_counts_through_the_corridor_only_inside_the_lowered_block():
    # a player (radius 16) touching the closed block from the middle-right room, or hugging the right
    # room's west wall on the long route, is not through the corridor; inside the block it is
    assert not ph.in_shortcut(752.0, -176.0, 3) and not ph.in_shortcut(976.0, -176.0, 3)
    assert ph.in_shortcut(864.0, -176.0, 3) and ph.in_shortcut(770.0, -160.0, 3)
    # Setups 1, 2: the low section give or take a radius of the corridor around it
    assert ph.in_shortcut(820.0, -176.0, 1) and not ph.in_shortcut(790.0, -176.0, 1)


def test_agent_tracker_table_3_3_metrics():
    tr = ph.AgentTracker()
    tr.add(True, False, 300)
    tr.add(False, False, 2600)  # a timeout: no steps to the goal
    tr.add(True, True, 100)
    assert tr.success_rate() == pytest.approx(2 / 3) and tr.opt_rate() == pytest.approx(1 / 3)
    assert tr.steps_to_goal() == 200.0
    for _ in range(97):
        tr.add(True, True, 50)
    assert tr.episodes == 100 and tr.episodes_to_90 == 100 and tr.episodes_to_80_opt == 100
    for _ in range(3):
        tr.add(True, True, 50)  # the first three episodes leave the window
    assert tr.steps_to_goal() == 50.0 and tr.success_rate() == 1.0 and tr.episodes_to_90 == 100


def test_an_episode_is_an_agents_games_as_in_the_thesis():
    tr = ph.AgentTracker(games=3)
    tr.add(True, True, 300)
    tr.add(False, False, 2600)
    assert tr.episodes == 0 and tr.games == 2 and np.isnan(tr.success_rate())
    tr.add(True, False, 500)  # the third game closes the episode: success 2/3, _OPT 1/3
    assert tr.episodes == 1 and tr.success_rate() == pytest.approx(2 / 3) and tr.opt_rate() == pytest.approx(1 / 3)
    assert tr.steps_to_goal() == 400.0 and tr.game_success_rate() == pytest.approx(2 / 3)
    for _ in range(99 * 3):
        tr.add(True, True, 100)
    assert tr.episodes == 100 and tr.episodes_to_90 == 100 and tr.episodes_to_80_opt == 100
    assert tr.success_rate() == pytest.approx((2 / 3 + 99) / 100) and tr.opt_rate() == pytest.approx((1 / 3 + 99) / 100)
    restored = ph.AgentTracker(games=3)
    restored.load_state_dict(tr.state_dict())
    assert vars(restored) == vars(tr)


def test_agent_tracker_after_a_resume_counts_only_episodes_whose_games_all_ended_after_the_hold():
    tr = ph.AgentTracker(games=2)
    tr.hold_until = 1000
    tr.add(True, True, 10, global_step=990)  # before the hold: its episode is not clean
    for _ in range(2 * 100 - 1):
        tr.add(True, True, 10, global_step=1000)
    assert tr.episodes == 100 and tr.success_rate() == 1.0 and tr.episodes_to_90 is None
    tr.add(True, True, 10, global_step=1000)
    tr.add(True, True, 10, global_step=1000)
    assert tr.episodes_to_90 == 101 and tr.episodes_to_80_opt == 101


def test_intrinsic_return_norm_by_hand():
    norm = ph.IntrinsicReturnNorm(num_envs=1, gamma=0.5)
    out = norm(np.array([[1.0], [1.0]]))
    # G = 1, 1.5; running stats start from mean 0, var 1 with weight 1e-4
    returns = np.array([1.0, 1.5])
    mean = returns.mean() * 2 / (2 + 1e-4)
    var = (1e-4 * 1.0 + 2 * returns.var() + returns.mean() ** 2 * 1e-4 * 2 / (2 + 1e-4)) / (2 + 1e-4)
    assert norm.rms.mean == pytest.approx(mean) and out[:, 0] == pytest.approx(1.0 / np.sqrt(var + 1e-8))
    norm(np.array([[2.0]]))
    assert norm.G[0] == pytest.approx(0.5 * 1.5 + 2.0)  # the return runs on across rollouts


def test_rnd_input_standardised_clipped_shared_and_bonus_is_feature_mse():
    torch.manual_seed(0)
    shared = ph.RNDCuriosity("centralized", 8, 1e-4)
    own = ph.RNDCuriosity("independent", 8, 1e-4)
    frames = np.random.default_rng(0).random((20, 1, 42, 42))
    shared.observe(0, frames)
    own.observe(0, frames)
    assert shared.norms[0] is shared.norms[shared.index(1)] and own.index(1) == 1
    norm = own.norms[0]
    x = own._input(0, frames[:2]).numpy()
    assert x == pytest.approx(np.clip((frames[:2] - norm.mean) / np.sqrt(norm.var + 1e-8), -5, 5), abs=1e-5)
    assert np.abs(own._input(0, frames[:2] + 100.0).numpy()).max() == pytest.approx(5.0)  # Eq. 3.7 clip
    assert own._input(1, frames[:2]).numpy() == pytest.approx(frames[:2], abs=1e-6)  # agent 1's own, unseen stats
    m = own.models[0]
    with torch.no_grad():
        expected = ((m.predictor(torch.as_tensor(x)) - m.target(torch.as_tensor(x))) ** 2).mean(-1).numpy()
    assert own.bonus(0, frames[:2]) == pytest.approx(expected, rel=1e-5)
    before = own.bonus(0, frames).mean()
    for _ in range(20):
        own.update([frames, frames], 1.0)
    assert own.bonus(0, frames).mean() < before  # the predictor learns the seen frames


def test_episode_budget_curiosity_off_truncation_and_pictures(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    argv = ["--num-steps", "8", "--num-envs-per-agent", "2", "--max-episode-steps", "4", "--total-episodes", "6",
            "--curiosity-off-after-episodes", "4", "--map-interval", "1", "--frame-skip", "2",
            "--progress-interval", "1000", "--map-dir", str(tmp_path / "maps"), "--run-name", "e"]
    summary = run_main(ph, argv)
    # every game is truncated after 4 steps: 4 games per agent and update, 2 episodes of 2 games (the
    # thesis's unit: an agent's games), and the run stops once both agents have 6 episodes
    assert summary["updates"] == 3 and summary["skilled"]["episodes"] == summary["non_skilled"]["episodes"] == 6
    assert summary["skilled"]["games"] == 12
    rows = [json.loads(line) for line in (tmp_path / "runs" / "e" / "metrics.jsonl").read_text().splitlines()]
    # off from the update at which the agent has its 4th episode (2 episodes, then 4 >= 4: off, not one late)
    assert [r["skilled/beta"] for r in rows] == [pytest.approx(1 / 3), 0.0, 0.0]
    assert [r["skilled/games"] for r in rows] == [4, 8, 12]
    assert (tmp_path / "runs" / "e" / "value_diff.png").exists()
    assert np.isfinite(np.load(tmp_path / "runs" / "e" / "value_diff.npy")).sum() > 0


def test_gae_lambda_by_hand():
    # three steps, no ends: delta_t = r_t + gamma V(s_t+1) - V(s_t); A_t = delta_t + gamma lambda A_t+1
    r = np.array([[0.0], [0.0], [1.0]], np.float32)
    v = np.array([[0.2], [0.4], [0.6]], np.float32)
    nv = np.array([[0.4], [0.6], [0.8]], np.float32)
    zero = np.zeros_like(r)
    adv = ph.gae(r, v, nv, zero, zero, 0.9, 0.5)
    d = [0.9 * 0.4 - 0.2, 0.9 * 0.6 - 0.4, 1.0 + 0.9 * 0.8 - 0.6]
    a2 = d[2]
    a1 = d[1] + 0.45 * a2
    a0 = d[0] + 0.45 * a1
    assert adv[:, 0] == pytest.approx([a0, a1, a2], abs=1e-6)


@pytest.mark.parametrize("config", ["CC_CC_sh_action_filter", "IC_IC"])
def test_the_critic_learns_in_a_second_thread_to_the_same_numbers(config, tmp_path, monkeypatch):
    # the default runs critic_update beside the actors; given the advantages the two are independent,
    # so the metrics (losses, values, rewards) are those of the critic learning after the actors
    import threading
    monkeypatch.chdir(tmp_path)
    real, where = ph.critic_update, []

    def critic_update(critic, critic_opt, b, args, agent_id):
        where.append((threading.current_thread() is threading.main_thread(), agent_id))
        return real(critic, critic_opt, b, args, agent_id)

    monkeypatch.setattr(ph, "critic_update", critic_update)
    rows, seen = {}, {}
    for name, flags in (("default", []), ("off", ["--no-critic-thread"])):
        where.clear()
        run_main(ph, TINY + ["--config", config, "--map-dir", str(tmp_path / "maps"), "--run-name", name] + flags)
        text = (tmp_path / "runs" / name / "metrics.jsonl").read_text().splitlines()
        rows[name] = [{k: v for k, v in json.loads(line).items() if k != "charts/SPS"} for line in text]
        seen[name] = list(where)
    assert seen["default"] == [(False, 0), (False, 1)] * 2  # 2 updates: agent 0's batch, then agent 1's
    assert seen["off"] == [(True, 0), (True, 1)] * 2
    assert json.dumps(rows["default"]) == json.dumps(rows["off"])  # to the bit (NaN too)
    assert {"skilled/value_loss", "non_skilled/value_loss", "skilled/policy_loss"} <= rows["default"][-1].keys()


@pytest.mark.parametrize("config", ["CC_CC_sh_action_filter", "IC_IC"])
def test_the_games_step_in_a_second_thread_to_the_same_numbers(config, tmp_path, monkeypatch):
    # by default an agent's games step in a thread while the other agent acts, and each step is
    # recorded one turn later: the same steps, counts (shared ones too) and episode ends in the same
    # order, so the same metrics. Games of 5 steps end inside the run (truncations, their bootstraps)
    import threading
    monkeypatch.chdir(tmp_path)
    real_step, real_add, where, ends = ph.MyWayHome.step, ph.AgentTracker.add, [], []

    def step(self, action):
        where.append(threading.current_thread() is threading.main_thread())
        return real_step(self, action)

    def add(self, success, through_shortcut, length, global_step=0):
        ends.append((success, length, global_step))
        return real_add(self, success, through_shortcut, length, global_step)

    monkeypatch.setattr(ph.MyWayHome, "step", step)
    monkeypatch.setattr(ph.AgentTracker, "add", add)
    rows = {}
    for name, flags in (("default", []), ("off", ["--no-game-thread"])):
        where.clear(), ends.clear()
        run_main(ph, TINY + ["--config", config, "--map-dir", str(tmp_path / "maps"), "--run-name", name,
                             "--max-episode-steps", "5"] + flags)
        text = (tmp_path / "runs" / name / "metrics.jsonl").read_text().splitlines()
        rows[name] = [{k: v for k, v in json.loads(line).items() if k != "charts/SPS"} for line in text]
        assert len(where) == 2 * 32 and set(where) == {name == "off"}  # 32 steps per agent
        # each game of each agent ends at its 5th, 10th and 15th step: t = 4 of the first rollout
        # (global step 4 * 2), t = 1 and 6 of the second (16 + 2, 16 + 12)
        assert ends == [(False, 5, 8)] * 4 + [(False, 5, 18)] * 4 + [(False, 5, 28)] * 4
    assert json.dumps(rows["default"]) == json.dumps(rows["off"])  # to the bit (NaN too)
    assert rows["default"][-1]["skilled/intrinsic_reward_raw"] > 0


@pytest.mark.parametrize("clip_coef", [0.2, 0.6])
def test_ppo_clip_coef_by_hand(clip_coef):
    # ratio 1.5 for every sample: with clip 0.2 the surrogate takes 1.2 A where A > 0 and 1.5 A where
    # A < 0 (the pessimistic bound); with clip 0.6 the ratio is inside the interval, so 1.5 A throughout
    actor, critic = ph.Actor(5), ph.Critic("centralized")
    b = _update_batch(actor, ratio=1.5)
    args = ph.resolve_args(ph.Args(update_epochs=1, clip_coef=clip_coef))
    logs = ppo_update(actor, torch.optim.Adam(actor.parameters()), critic, torch.optim.Adam(critic.parameters()),
                         b, args, 0)
    a = b["adv"].reshape(-1)
    if clip_coef == 0.2:
        expected = np.mean(np.where(a > 0, -1.2 * a, -1.5 * a))
    else:
        expected = np.mean(-1.5 * a)
    assert logs["skilled/policy_loss"] == pytest.approx(expected, abs=1e-5)


@pytest.mark.parametrize("ent_coef", [0.0, 0.5])
def test_ppo_ent_coef_is_the_only_actor_signal_when_advantages_are_zero(ent_coef):
    actor, critic = ph.Actor(4), ph.Critic("centralized")
    b = _update_batch(actor, adv=np.zeros((4, 2), np.float32), n_actions=4)
    before = [p.detach().clone() for p in actor.parameters()]
    args = ph.resolve_args(ph.Args(update_epochs=2, ent_coef=ent_coef, learning_rate=1e-3))
    logs = ppo_update(actor, torch.optim.Adam(actor.parameters(), lr=1e-3), critic,
                         torch.optim.Adam(critic.parameters()), b, args, 1)
    moved = any(not torch.equal(p0, p) for p0, p in zip(before, actor.parameters()))
    assert moved == (ent_coef > 0)
    obs = torch.as_tensor(b["obs"]).reshape(8, 4, 42, 42)
    with torch.no_grad():
        after = torch.distributions.Categorical(logits=actor(obs)).entropy().mean().item()
    if ent_coef > 0:  # gradient ascent on the entropy
        assert after > logs["non_skilled/entropy"]


class _RecordingSGD(torch.optim.SGD):
    """SGD that keeps the total gradient norm seen at each step (after any clipping)."""

    def __init__(self, params, **kw):
        super().__init__(params, **kw)
        self.norms = []

    def step(self, closure=None):
        grads = [p.grad for g in self.param_groups for p in g["params"] if p.grad is not None]
        self.norms.append(torch.linalg.vector_norm(torch.stack([torch.linalg.vector_norm(g) for g in grads])).item())
        return super().step(closure)


def test_ppo_max_grad_norm_clips_actor_and_critic():
    actor, critic = ph.Actor(5), ph.Critic("centralized")
    b = _update_batch(actor, adv=np.full((4, 2), 50.0, np.float32))
    b["ret_ext"][:] = 100.0
    norms = {}
    for limit in (1e6, 0.05):
        a_opt, c_opt = _RecordingSGD(actor.parameters(), lr=0.0), _RecordingSGD(critic.parameters(), lr=0.0)
        ppo_update(actor, a_opt, critic, c_opt, b, ph.resolve_args(ph.Args(update_epochs=1, max_grad_norm=limit)), 0)
        norms[limit] = (a_opt.norms[0], c_opt.norms[0])
    assert min(norms[1e6]) > 0.05  # unclipped, both are larger than the limit ...
    assert norms[0.05] == pytest.approx((0.05, 0.05), rel=1e-3)  # ... and clipped to it


@pytest.mark.parametrize("kind", ["independent", "centralized"])
def test_critic_loss_is_on_v_or_on_q_of_the_taken_action(kind):
    # Eq. 3.4: the centralized critic regresses Q(s_t, a_t) on the return; the independent one V(s_t)
    actor, critic = ph.Actor(5), ph.Critic(kind)
    b = _update_batch(actor)
    obs, act = torch.as_tensor(b["obs"]).reshape(8, 4, 42, 42), torch.as_tensor(b["act"]).reshape(-1)
    with torch.no_grad():
        e, i, _ = critic(obs)
    col = torch.zeros_like(act) if kind == "independent" else act
    pe, pi = e.gather(1, col[:, None])[:, 0], i.gather(1, col[:, None])[:, 0]
    expected = 0.5 * (((pe - 0.7) ** 2).mean() + ((pi + 0.4) ** 2).mean()).item()
    logs = ppo_update(actor, torch.optim.Adam(actor.parameters()), critic, torch.optim.Adam(critic.parameters()),
                         b, ph.resolve_args(ph.Args(update_epochs=1)), 0)
    assert logs["skilled/value_loss"] == pytest.approx(expected, rel=1e-5)


@pytest.mark.parametrize("kind", ["uvfa", "independent"])
def test_a_recurrent_critics_loss_is_on_the_sequence_fed_a_t(kind):
    # Setup 3's recurrent critics (Table 3.1's LSTM) learn from the rollout's sequences fed a_t, the
    # action taken at s_t (Sec. 3.3), from the rollout's first LSTM state; Q(s_t, a_t) for uvfa
    actor, critic = ph.Actor(5), ph.Critic(kind, recurrent=True)
    b = _update_batch(actor)
    b["act"] = np.array([[0, 4], [1, 3], [2, 2], [3, 1]])  # a different action at every step
    b["start"] = np.zeros((4, 2), np.float32)
    b["start"][0, 0] = b["start"][2, 1] = 1.0  # game 0 starts with the rollout; game 1 goes on from lstm0
    b["lstm0"] = (torch.rand(1, 2, 128), torch.rand(1, 2, 128))
    act = torch.as_tensor(b["act"])
    with torch.no_grad():
        e, i, _ = critic(torch.as_tensor(b["obs"]), act, 0, torch.as_tensor(b["start"]), b["lstm0"])
        e, i = e.reshape(8, -1), i.reshape(8, -1)
    col = torch.zeros(8, dtype=torch.long) if kind == "independent" else act.reshape(-1)
    pe, pi = e.gather(1, col[:, None])[:, 0], i.gather(1, col[:, None])[:, 0]
    expected = 0.5 * (((pe - 0.7) ** 2).mean() + ((pi + 0.4) ** 2).mean()).item()
    logs = ppo_update(actor, torch.optim.Adam(actor.parameters()), critic, torch.optim.Adam(critic.parameters()),
                         b, ph.resolve_args(ph.Args(update_epochs=1)), 0)
    assert logs["skilled/value_loss"] == pytest.approx(expected, rel=1e-5)


def test_centralized_rnd_learns_once_per_iteration_on_both_agents_frames():
    torch.manual_seed(0)
    rnd = ph.RNDCuriosity("centralized", 8, 1e-4)
    rng = np.random.default_rng(0)
    f0, f1 = rng.random((6, 1, 42, 42)), rng.random((4, 1, 42, 42)) + 0.5
    rnd.observe(0, f0)
    rnd.observe(1, f1)
    model = rnd.models[0]
    loss = model(torch.cat([rnd._input(0, f0), rnd._input(1, f1)])).mean()
    expected = torch.autograd.grad(loss, list(model.predictor.parameters()))
    steps = []
    rnd.optimizers[0].step = lambda: steps.append([p.grad.clone() for p in model.predictor.parameters()])
    assert rnd.update([f0, f1], max_grad_norm=1e9) == [pytest.approx(loss.item())]
    assert len(steps) == 1  # one step for both agents, not one each
    for got, want in zip(steps[0], expected):
        assert torch.allclose(got, want, atol=1e-7)


@pytest.mark.parametrize("features", [16, 512])
def test_rnd_features_sets_the_embedding_size(features):
    rnd = ph.RNDCuriosity("independent", features, 1e-4)
    for model in rnd.models:
        assert model.target(torch.rand(3, 1, 42, 42)).shape == (3, features)
        assert model.predictor(torch.rand(3, 1, 42, 42)).shape == (3, features)
    assert rnd.bonus(0, np.random.rand(3, 1, 42, 42).astype(np.float32)).shape == (3,)


def test_value_difference_map_is_critic_0_minus_critic_1_on_both_agents_states():
    """Fig. 3.1b: at every cell a rollout visited, V_ext of the skilled agent's critic minus the
    non-skilled one's, on the states of both agents' rollouts (here critics that output 2 and 0.5)."""
    torch.manual_seed(0)
    actors = [ph.Actor(n) for n in (ph.N_UNION, ph.N_UNION - 1)]
    critics = [ph.Critic("independent", recurrent=False) for _ in range(2)]
    for critic, v in zip(critics, (2.0, 0.5)):
        nn = torch.nn
        nn.init.zeros_(critic.ext.weight)
        nn.init.constant_(critic.ext.bias, v)
    T, N = 3, 2
    buf = [{"obs": np.random.rand(T, N, 4, 42, 42).astype(np.float32), "act": np.zeros((T, N), np.int64),
            "start": np.zeros((T, N), np.float32), "lstm0": None,
            "cells": np.array([[[1, 1], [2, 3]]] * T) + k} for k in range(2)]
    maps = ph.FigureMaps()
    maps.add_value_differences(actors, critics, buf)
    assert maps.vdiff_n[1, 1] == T and maps.vdiff_n[2, 2] == T and maps.vdiff_n[3, 4] == T  # each agent's cells
    assert maps.vdiff_sum[1, 1] == pytest.approx(1.5 * T) and maps.vdiff_sum[3, 4] == pytest.approx(1.5 * T)
    assert maps.vdiff_n.sum() == 2 * T * N


@pytest.mark.parametrize("threads, expected", [(None, [1]), ("0", [])], ids=["default 1", "torch's own"])
def test_hetero_torch_threads_are_what_the_run_asks(threads, expected, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    calls = []
    monkeypatch.setattr(torch, "set_num_threads", calls.append)
    extra = [] if threads is None else ["--torch-threads", threads]
    assert isinstance(run_main(ph, TINY + ["--map-dir", str(tmp_path / "maps")] + extra), dict)
    assert calls == expected


def test_summary_sps_counts_only_this_stretch_of_a_resumed_run(tmp_path, monkeypatch):
    """write_summary: SPS is both agents' steps since the (re)start over the wall time."""
    monkeypatch.setattr(ph.time, "time", lambda: 101.0)
    args = ph.resolve_args(ph.Args(setup=1))
    trackers = [ph.AgentTracker() for _ in ph.AGENTS]
    clock = {"start_step": 32, "start": 100.0, "rollout": 0.25, "learn": 0.5}
    summary = ph.write_summary(args, str(tmp_path), 64, 4, False, clock, trackers)
    assert summary["SPS"] == pytest.approx(64.0) and summary["agent_steps_total"] == 128
    assert summary["wall_time_s"] == pytest.approx(1.0) and summary["wall_time_learn_s"] == 0.5
    assert json.loads((tmp_path / "summary.json").read_text())["SPS"] == pytest.approx(64.0)


def test_value_difference_map_gives_another_agents_critic_a_blank_lstm_state():
    """With recurrent critics (Setup 3), critic j runs agent k's rollout from that rollout's saved
    LSTM state if it is agent k's own critic, from a blank one otherwise."""
    torch.manual_seed(0)
    actors = [ph.Actor(n) for n in (ph.N_UNION, ph.N_UNION - 1)]
    critics = [ph.Critic("independent", recurrent=True) for _ in range(2)]
    T, N = 2, 2
    lstm0 = (torch.randn(1, N, 128), torch.randn(1, N, 128))  # far from a blank state
    buf = [{"obs": np.random.rand(T, N, 4, 42, 42).astype(np.float32), "act": np.zeros((T, N), np.int64),
            "start": np.zeros((T, N), np.float32), "lstm0": lstm0,
            "cells": np.array([[[1, 1], [2, 3]]] * T) + 2 * k} for k in range(2)]
    maps = ph.FigureMaps()
    maps.add_value_differences(actors, critics, buf)
    with torch.no_grad():
        for k in range(2):
            v = [ph.critic_values(critics[j], buf[k], None, j, lstm0 if j == k else critics[j].initial_state(N))[0]
                 for j in range(2)]
            expected = (v[0] - v[1]).numpy()
            assert maps.vdiff_sum[1 + 2 * k, 1 + 2 * k] == pytest.approx(expected[:, 0].sum(), abs=1e-5)


def test_setup_3_moves_the_armour_and_spawn_spot_10_only(tmp_path):
    # The stock map gives tid 22 to the armour and to one of the 17 map spots; moving every thing
    # with tid 22 put that spot on the goal, so a dense Setup 3 game could start on the armour.
    stock = ph.UdmfMap(dict(ph.read_wad(ph.STOCK_WAD))["TEXTMAP"].decode()).blocks["thing"]
    things = ph.build_map(str(tmp_path / "m.wad"), 3, "dense").blocks["thing"]
    assert len(things) == len(stock)
    moved = sorted((t.get("id"), t["type"]) for t, s in zip(things, stock) if (t["x"], t["y"]) != (s["x"], s["y"]))
    assert moved == [("10", "9001"), ("22", "2018")]
    gx, gy = ph.GOAL_XY[3]
    near_goal = [t["type"] for t in things if np.hypot(float(t["x"]) - gx, float(t["y"]) - gy) < 64]
    assert near_goal == ["2018"]  # the armour alone


def _same(a, b):
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    if isinstance(a, torch.Tensor):
        return torch.equal(a, torch.as_tensor(b))
    if isinstance(a, np.ndarray):
        return np.array_equal(a, b)
    return a == b


def _learned_parts(curiosity_type, seed):
    """What a hetero checkpoint holds (train's `saved`), fresh for `seed`."""
    torch.manual_seed(seed)
    actors = [ph.Actor(n) for n in (ph.N_UNION, ph.N_UNION - 1)]
    critic = ph.Critic("uvfa")
    critics = [critic, critic]
    critic_opt = torch.optim.Adam(critic.parameters())
    int_norm = [ph.IntrinsicReturnNorm(3, 0.99) for _ in range(2)]
    int_norm[1].rms = int_norm[0].rms
    return {"actors": actors, "critics": critics, "actor_optimizers": [torch.optim.Adam(a.parameters()) for a in actors],
            "critic_optimizers": [critic_opt, critic_opt], "int_norm": int_norm,
            "trackers": [ph.AgentTracker(games=3) for _ in range(2)],
            "counts": ph.CountCuriosity("centralized", True, 3) if curiosity_type == "counts" else None,
            "rnd": ph.RNDCuriosity("centralized", 8, 1e-3) if curiosity_type == "rnd" else None,
            "maps": ph.FigureMaps()}


@pytest.mark.parametrize("curiosity_type", ["counts", "rnd"])
def test_a_hetero_checkpoint_puts_back_every_part_the_run_learned(curiosity_type, tmp_path):
    """Every part of `saved` changed from its fresh state (networks and Adam, Eq. 3.6's G and
    sigma, the trackers, counts or RND with its input statistics, the maps) is, after a checkpoint
    and a restore into fresh parts, as it was; and so are the RNGs."""
    saved = _learned_parts(curiosity_type, 1)
    rng = np.random.default_rng(0)
    for k, actor in enumerate(saved["actors"]):  # one Adam step each, so the moments are not empty
        saved["actor_optimizers"][k].zero_grad()
        actor(torch.rand(2, 4, 42, 42)).sum().backward()
        saved["actor_optimizers"][k].step()
    saved["critic_optimizers"][0].zero_grad()
    sum(p.sum() for p in saved["critics"][0].parameters()).backward()
    saved["critic_optimizers"][0].step()
    for norm in saved["int_norm"]:
        norm(rng.random((5, 3)))
    for tracker in saved["trackers"]:
        for g in range(4):
            tracker.add(g % 2 == 0, False, 100 + g)
    if saved["counts"] is not None:
        for key in [(1, 1, 0), (2, 1, 0), (2, 1, 0)]:
            saved["counts"].step(0, 0, key)
    else:
        frames = rng.random((6, 1, 42, 42)).astype(np.float32)
        saved["rnd"].observe(0, frames)
        saved["rnd"].update([frames, frames], 1.0)
    saved["maps"].visits[0][3, 4] = 7
    state = ph.checkpoint_state(types.SimpleNamespace(seed=1), 5, 1234, saved)
    ph.save_checkpoint(str(tmp_path), state)
    after_save = (np.random.rand(), torch.rand(1))
    fresh = _learned_parts(curiosity_type, 2)
    before = copy.deepcopy(ph.checkpoint_state(types.SimpleNamespace(seed=1), 5, 1234, fresh))  # not live
    assert ph.restore(ph.load_checkpoint(str(tmp_path / "checkpoint.pt")), fresh) == (1234, 5)
    assert (np.random.rand(), torch.rand(1)) == after_save
    restored = ph.checkpoint_state(types.SimpleNamespace(seed=1), 5, 1234, fresh)
    for name in ("actors", "critics", "actor_optimizers", "critic_optimizers", "int_norm", "trackers", "counts",
                 "rnd", "maps"):
        if state[name] is None:
            continue
        assert not _same(before[name], state[name]), f"{name}: the test did not change it"
        assert _same(restored[name], state[name]), f"{name} is not put back"
    assert fresh["int_norm"][1].rms is fresh["int_norm"][0].rms  # still one sigma for both agents


def test_a_checkpoint_hands_the_tree_filters_held_back_steps_to_the_non_skilled_view():
    # A resume restarts the games in flight, so a checkpoint counts their held-back skilled steps
    # in the non-skilled view, as the end of those games would; the running counts stay as they are.
    c = ph.CountCuriosity("centralized", True, 1)
    keys = [(1, 1, 0), (2, 1, 0), (2, 2, 0)]
    for key in keys:
        c.step(0, 0, key)
    args = types.SimpleNamespace(seed=1)
    saved = {name: [] for name in ("actors", "actor_optimizers", "critics", "critic_optimizers", "int_norm",
                                   "trackers")}
    saved.update(counts=c, rnd=None, maps=ph.FigureMaps())
    views = ph.checkpoint_state(args, 1, 3, saved)["counts"]
    assert all(views[1][key] == 1 for key in keys) and all(views[0][key] == 1 for key in keys)
    assert all(c.views[1][key] == 0 for key in keys) and len(c.pending[0]) == 3


@pytest.mark.parametrize("user_value", [None, "2"])
def test_the_script_holds_numpys_blas_to_one_thread_unless_told_otherwise(user_value, tmp_path):
    # the frame resize (numpy) runs in the games' thread beside the training thread: OpenBLAS's
    # second thread would spin on the core the games need. Set before numpy loads, so it takes
    import glob
    import os
    import subprocess
    import sys
    libs = glob.glob(os.path.join(os.path.dirname(np.__file__) + ".libs", "libscipy_openblas64_*.so"))
    if not libs:
        pytest.skip("numpy is not built with its bundled OpenBLAS here")
    env = {k: v for k, v in os.environ.items() if k not in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS")}
    if user_value:
        env["OPENBLAS_NUM_THREADS"] = user_value
    code = ("import ctypes, ppo_hetero_centralized; "
            f"print(ctypes.CDLL({libs[0]!r}).scipy_openblas_get_num_threads64_())")
    out = subprocess.run([sys.executable, "-c", code], cwd=os.path.dirname(os.path.dirname(__file__)), env=env,
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split()[-1] == (user_value or "1")
