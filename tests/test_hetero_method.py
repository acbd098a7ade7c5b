"""ppo_hetero_centralized.py's method, parts that the other hetero tests leave open: the tree
filter over several episodes, PPO's lower clip bound, RND's fresh gradients, Eq. 3.7's
statistics (the batch's own frames first, the newest frame in random play), beta's switch-off on
the advantage, one Adam for one centralized critic, the advantage map's weighted A_int and the
game success count (the goal only)."""
import json

import numpy as np
import pytest
import torch

import ppo_hetero_centralized as ph
from scripted import decode_frames
from test_hetero_wiring import N, T, U, Run


def test_tree_filter_flushes_each_skilled_episode_once():
    # two skilled episodes in env 0, none irreproducible: each step reaches the non-skilled view
    # once, when its own episode ends; nothing of the first episode is counted again
    c = ph.CountCuriosity("centralized", True, 2)
    a, b, d = (1, 1, 0), (2, 1, 0), (3, 1, 0)
    c.step(0, 0, a)
    c.step(0, 0, b, done=True)
    assert c.views[1][a] == c.views[1][b] == 1
    c.step(0, 0, d)
    assert c.views[1][d] == 0  # held back again
    c.step(0, 0, a, done=True)
    assert c.views[1][a] == 2 and c.views[1][b] == 1 and c.views[1][d] == 1
    assert c.views[1].sum() == 4 and c.views[0].sum() == 4
    # env 1's pending steps are its own: env 0's end does not flush them
    c.step(0, 1, (9, 9, 0))
    c.step(0, 0, b, done=True)
    assert c.views[1][9, 9, 0] == 0 and c.views[1][b] == 2


def test_ppo_clips_a_ratio_below_one_minus_clip_coef():
    # ratio 0.5 everywhere, clip 0.2: the pessimistic surrogate max(-A r, -A clip(r, 0.8, 1.2)) is
    # -0.5 A where A > 0 and -0.8 A where A < 0 (by hand)
    from test_hetero import _update_batch
    actor = ph.Actor(5)
    b = _update_batch(actor, ratio=0.5)
    logs = ph.actor_update(actor, torch.optim.Adam(actor.parameters()), b,
                           ph.resolve_args(ph.Args(update_epochs=1, clip_coef=0.2)), 0)
    a = b["adv"].reshape(-1)
    expected = np.mean(np.where(a > 0, -0.5 * a, -0.8 * a))
    assert logs["skilled/policy_loss"] == pytest.approx(expected, abs=1e-5)


def test_rnd_each_update_steps_on_that_iterations_gradient_only():
    torch.manual_seed(0)
    rnd = ph.RNDCuriosity("independent", 8, 1e-4)
    rng = np.random.default_rng(0)
    f0, f1 = rng.random((6, 1, 42, 42)), rng.random((5, 1, 42, 42))
    rnd.observe(0, f0)
    rnd.observe(1, f1)
    model = rnd.models[0]
    loss = model(rnd._input(0, f0)).mean()
    expected = torch.autograd.grad(loss, list(model.predictor.parameters()))
    steps = []  # a recorder in place of Adam: the parameters stay, so both iterations' losses are equal
    rnd.optimizers[0].step = lambda: steps.append([p.grad.clone() for p in model.predictor.parameters()])
    for _ in range(2):
        rnd.update([f0, f1], max_grad_norm=1e9)
    assert len(steps) == 2
    for got, want in zip(steps[1], expected):  # not the sum of the two iterations' gradients
        assert torch.allclose(got, want, atol=1e-7)


def _rnd_spies(monkeypatch):
    calls = []
    real_observe, real_bonus = ph.RNDCuriosity.observe, ph.RNDCuriosity.bonus

    def observe(self, agent, frames):
        calls.append(("observe", agent, [decode_frames(f) for f in frames], np.array(frames, np.float64)))
        return real_observe(self, agent, frames)

    def bonus(self, agent, frames):
        norm = self.norms[self.index(agent)]
        calls.append(("bonus", agent, norm.mean.copy(), np.array(frames, np.float64)))
        return real_bonus(self, agent, frames)

    monkeypatch.setattr(ph.RNDCuriosity, "observe", observe)
    monkeypatch.setattr(ph.RNDCuriosity, "bonus", bonus)
    return calls


def test_rnd_bonus_is_standardised_with_statistics_that_include_the_rollout(monkeypatch, tmp_path):
    # Eq. 3.7 as RND's code: the input statistics take in the rollout's frames first, so the mean
    # the bonus standardises with is that of every frame the agent's RND has seen, these included
    calls = _rnd_spies(monkeypatch)
    Run(monkeypatch, tmp_path, config="IC_IC", setup=1, curiosity_type="rnd", obs_norm_init_steps=0)
    bonuses = [c for c in calls if c[0] == "bonus"]
    assert len(bonuses) == 2 * U
    seen = {0: [], 1: []}
    for kind, agent, data, frames in calls:
        if kind == "observe":
            seen[agent].append(frames)
        else:
            assert any((f == frames).all() for f in seen[agent][-1:])  # the batch itself ...
            by_hand = np.concatenate(seen[agent]).mean(0)  # ... is in the mean (prior weight 1e-4: negligible)
            assert np.abs(data - by_hand).max() < 1e-4


def test_random_play_feeds_the_newest_frame_to_rnds_statistics(monkeypatch, tmp_path):
    calls = _rnd_spies(monkeypatch)
    run = Run(monkeypatch, tmp_path, config="IC_IC", setup=1, curiosity_type="rnd", obs_norm_init_steps=2)
    init = [c for c in calls if c[0] == "observe"][:4]  # 2 random steps per agent before training
    for n, (_, agent, decoded, _) in enumerate(init):
        k = n // 2
        assert agent == k
        # ScriptedDoom's newest frame names (tag, state); the state after the j-th step is j
        assert decoded == [(10 * k + i + 1, n % 2 + 1) for i in range(N)]
    assert run.summary is not None


def _advantage_spy(monkeypatch):
    seen = []
    real = ph.FigureMaps.add_advantages

    def spy(maps, k, cells, a_ext, a_int):
        seen.append((k, np.array(a_ext, np.float64), np.array(a_int, np.float64)))
        return real(maps, k, cells, a_ext, a_int)

    monkeypatch.setattr(ph.FigureMaps, "add_advantages", spy)
    return seen


def test_beta_off_after_two_episodes_leaves_only_the_extrinsic_advantage(monkeypatch, tmp_path):
    # an episode is an agent's N = 2 games: game 0 ends after 3 steps, game 1 after 4; beta is set after the rollout:
    # 3 games (1 episode) after the first (on), 7 games (3 episodes) after the second (off)
    seen = _advantage_spy(monkeypatch)
    run = Run(monkeypatch, tmp_path, config="CC_CC_sh", curiosity_off_after_episodes=2)
    beta = run.args.beta
    for u in range(U):
        for k in range(2):
            b = run.batches[u][k]["b"]
            kk, a_ext, a_int_weighted = seen[2 * u + k]
            assert kk == k
            if u == 0:
                assert np.abs(a_int_weighted).max() > 1e-4  # curiosity on: a real intrinsic term
                assert b["adv"] == pytest.approx(a_ext + a_int_weighted, abs=1e-5)
                assert b["beta"] == pytest.approx(beta)
            else:
                assert b["beta"] == 0.0
                assert b["adv"] == pytest.approx(a_ext, abs=1e-6)


def test_the_advantage_map_gets_beta_times_a_int(monkeypatch, tmp_path):
    # Fig. 3.17: the weighted intrinsic advantage beta A_int against A_ext, the two that make up A
    seen = _advantage_spy(monkeypatch)
    run = Run(monkeypatch, tmp_path, config="CC_CC_sh", beta=0.25)
    for u in range(U):
        for k in range(2):
            b = run.batches[u][k]["b"]
            _, a_ext, a_int_weighted = seen[2 * u + k]
            assert np.abs(a_int_weighted).max() > 1e-4
            assert b["adv"] == pytest.approx(a_ext + a_int_weighted, abs=1e-5)


def test_one_centralized_critic_has_one_adam_for_both_agents_batches(monkeypatch, tmp_path):
    # the shared network's Adam moments see every step of both agents: its step count runs on
    # through agent 0's epochs, then agent 1's, update after update
    steps = []
    real = ph.critic_update

    def critic_update(critic, critic_opt, b, args, agent_id):
        p = next(critic.parameters())
        state = critic_opt.state.get(p, {})
        steps.append(int(state["step"]) if "step" in state else 0)
        return real(critic, critic_opt, b, args, agent_id)

    monkeypatch.setattr(ph, "critic_update", critic_update)
    run = Run(monkeypatch, tmp_path, config="CC_CC_sh")
    E = run.args.update_epochs
    assert steps == [n * E for n in range(2 * U)]


def test_only_the_goal_counts_as_a_games_success(monkeypatch, tmp_path):
    # in 12 steps game 0 reaches the goal 4 times (every 3 steps), game 1 is truncated 3 times
    run = Run(monkeypatch, tmp_path, config="PPO")
    rows = [json.loads(line) for line in (tmp_path / "runs" / "w" / "metrics.jsonl").read_text().splitlines()]
    for name in ("skilled", "non_skilled"):
        assert rows[-1][f"{name}/games"] == 7
        assert rows[-1][f"{name}/game_success_rate"] == pytest.approx(4 / 7)
    assert run.summary is not None


def test_rnd_update_clips_the_predictors_gradient_norm():
    torch.manual_seed(0)
    rnd = ph.RNDCuriosity("centralized", 8, 1e-4)
    frames = np.random.default_rng(1).random((6, 1, 42, 42)) * 50.0  # far from the predictor: a large gradient
    model = rnd.models[0]
    norms = []

    def record():
        norms.append(torch.linalg.vector_norm(torch.stack(
            [torch.linalg.vector_norm(p.grad) for p in model.predictor.parameters()])).item())

    rnd.optimizers[0].step = record
    rnd.update([frames, frames], max_grad_norm=1e9)
    assert norms[0] > 1e-3
    limit = norms[0] / 10
    rnd.update([frames, frames], max_grad_norm=limit)
    assert norms[1] == pytest.approx(limit, rel=1e-4)


def test_the_logged_entropy_is_the_mean_entropy_of_the_batch():
    from test_hetero import _update_batch
    actor = ph.Actor(4)
    b = _update_batch(actor, n_actions=4)
    obs = torch.as_tensor(b["obs"]).reshape(8, 4, 42, 42)
    with torch.no_grad():
        p = torch.softmax(actor(obs), -1)
    by_hand = (-(p * p.log()).sum(-1)).mean().item()  # H = -sum_a pi log pi, averaged over the 8 states
    logs = ph.actor_update(actor, torch.optim.Adam(actor.parameters()), b,
                           ph.resolve_args(ph.Args(update_epochs=1)), 1)
    assert logs["non_skilled/entropy"] == pytest.approx(by_hand, rel=1e-5)


@pytest.mark.parametrize("part", ["actor", "critic"])
def test_each_epoch_steps_on_its_own_gradient(part):
    # SGD with lr 0: the networks stay, so every epoch's gradient is the same; it must not pile up
    from test_hetero import _RecordingSGD, _update_batch
    actor, critic = ph.Actor(5), ph.Critic("centralized")
    b = _update_batch(actor)
    args = ph.resolve_args(ph.Args(update_epochs=3, max_grad_norm=1e9))
    if part == "actor":
        opt = _RecordingSGD(actor.parameters(), lr=0.0)
        ph.actor_update(actor, opt, b, args, 0)
    else:
        opt = _RecordingSGD(critic.parameters(), lr=0.0)
        ph.critic_update(critic, opt, b, args, 0)
    assert len(opt.norms) == 3 and opt.norms[0] > 0
    assert opt.norms == pytest.approx([opt.norms[0]] * 3, rel=1e-5)


def test_only_the_skilled_agents_irreproducible_steps_reach_the_tree_filter(monkeypatch, tmp_path):
    # game 0's second step is one the non-skilled agent could not make (both agents' infos say so);
    # the flag matters for the skilled agent's steps only (Sec. 3.3.2.2)
    import test_hetero_wiring as w
    from scripted import doom_episode
    monkeypatch.setattr(w, "GAME0", [doom_episode([(0, 0), (1, 0), (2, 0), (3, 0)], "terminal", irreproducible=(2,))])
    flags = []
    real = ph.CountCuriosity.step

    def step(counts, agent, env, key, irreproducible=False, done=False):
        flags.append((agent, env, bool(irreproducible)))
        return real(counts, agent, env, key, irreproducible, done)

    monkeypatch.setattr(ph.CountCuriosity, "step", step)
    Run(monkeypatch, tmp_path, config="CC_CC_sh_action_filter")
    for k in range(2):
        for i in range(N):
            got = [f for a, e, f in flags if a == k and e == i]
            assert len(got) == U * T
            want = [k == 0 and i == 0 and n % 3 == 1 for n in range(U * T)]  # every 3-step episode's 2nd step
            assert got == want, (k, i)


def test_uvfa_critic_is_fed_the_agent_id():
    # Eq. 3.5: one network for both agents that knows whose values it gives, the id one-hot in the
    # LSTM's last two inputs (after the 256 trunk features and the 5 of a_t)
    torch.manual_seed(0)
    critic = ph.Critic("uvfa")
    obs, act = torch.rand(3, 2, 4, 42, 42), torch.randint(0, 4, (3, 2))
    starts = torch.zeros(3, 2)
    starts[0] = 1.0
    with torch.no_grad():
        critic.lstm.weight_ih_l0[:, 256 + ph.N_UNION:] += 1.0  # give the id inputs a clear effect
        out = [critic(obs, act, k, starts, critic.initial_state(2))[:2] for k in (0, 1)]
        assert not torch.allclose(out[0][0], out[1][0], atol=1e-4)
        assert not torch.allclose(out[0][1], out[1][1], atol=1e-4)
        critic.lstm.weight_ih_l0[:, 256 + ph.N_UNION:] = 0.0  # without the id inputs: the same values
        out = [critic(obs, act, k, starts, critic.initial_state(2))[:2] for k in (0, 1)]
        assert torch.allclose(out[0][0], out[1][0], atol=1e-6)
