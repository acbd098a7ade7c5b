"""What the MiniGrid training loops feed each part, on scripted envs whose every observation
names its state (tests/scripted.py), so the expected values are worked out by hand:
- the PPO batch: s_t (never s_{t+1}, the reset observation where an episode starts), a_t,
  log pi(a_t|s_t), V(s_t), and GAE whose terminals are not bootstrapped and whose truncations
  are, from V(the real last observation), with the sum cut at both;
- the bonuses: the counts of ppo_counts, BeBold's and RAPID's, the RND/RIDE/ICM module's
  (s, a, s') with the real s' at an episode's end, episodic tables cleared with the episode;
- RAPID's episodes: their transitions, returns and level, each episode's alone;
- beta per env (NGU) and per step (parametric, adaptive) where the rewards are combined.

Two scripted envs, 2 updates of 6 steps:
  env 0 (tag 1): 0 -> 1 -> 2 -> 1, terminal, reward 1 at its last step (3 steps an episode)
  env 1 (tag 2): 0 -> 1 -> 1 -> 1 -> 1, truncated, reward 0.5 at its second step (4 steps)
so env 0 ends at steps 2, 5, 8, 11 and env 1 is truncated at steps 3, 7 and 11 (mid-rollout
and at a rollout's last step).
"""
import copy
import math

import numpy as np
import pytest
import torch

import ppo_bebold as pb
import ppo_counts as pc
import ppo_icm as picm
import ppo_rapid_bebold as pr
import ppo_ride as pride
import ppo_rnd as prnd
from conftest import read_jsonl
from scripted import Scripts, decode, episode, gae_by_hand, view

MINIGRID = [pc, pb, pr, prnd, pride, picm]
NEURAL = [prnd, pride, picm]
T, N, U = 6, 2, 2
ENV0 = [episode([0, 1, 2, 1], [0.0, 0.0, 1.0], "terminal", level=10)]
ENV1 = [episode([0, 1, 1, 1, 1], [0.0, 0.5, 0.0, 0.0], "truncated", level=11)]


def r(n):
    return 1.0 / math.sqrt(n)


def args_for(module, **kw):
    return module.Args(env_id="MiniGrid-Empty-5x5-v0", num_envs=N, num_steps=T, num_minibatches=1,
                       total_timesteps=U * N * T, run_name="wiring", torch_threads=1, progress_interval=1e6, **kw)


class Spy:
    """Records what reaches compute_gae, combine_rewards and ppo_update (with a copy of the
    agent as it was when the batch was collected)."""

    def __init__(self, module, monkeypatch):
        self.gae, self.combine, self.updates = [], [], []
        real_gae, real_update = module.compute_gae, module.ppo_update
        real_combine = getattr(module, "combine_rewards", None)  # the scripts with beta schedules

        def gae(rewards, values, dones, bootstrap, next_value, gamma, gae_lambda):
            self.gae.append({"rewards": np.array(rewards, np.float64), "values": np.array(values)})
            return real_gae(rewards, values, dones, bootstrap, next_value, gamma, gae_lambda)

        def combine(r_ext, r_int, beta, divide=False):
            self.combine.append({"r_ext": np.array(r_ext), "r_int": np.array(r_int, np.float64),
                                 "beta": np.array(beta, np.float64) * np.ones_like(r_ext)})
            return real_combine(r_ext, r_int, beta, divide)

        def update(agent, optimizer, args, b, device):
            rec = {k: (v.clone() if v is not None else None) for k, v in b.items()}
            rec["agent"] = copy.deepcopy(agent)
            self.updates.append(rec)
            return real_update(agent, optimizer, args, b, device)

        monkeypatch.setattr(module, "compute_gae", gae)
        if real_combine is not None:
            monkeypatch.setattr(module, "combine_rewards", combine)
        monkeypatch.setattr(module, "ppo_update", update)

    def r_int_of_gae(self, r_ext, beta):
        """(U*T, N): the intrinsic part of the rewards that reached GAE, (r - r_ext) / beta."""
        return np.concatenate([(g["rewards"] - r_ext[u * T:(u + 1) * T]) / beta for u, g in enumerate(self.gae)])


def table(lines, field, steps=U * T):
    """(steps, N) array of one field of the scripted timelines (see scripted.timeline)."""
    k = ["s", "s2", "r", "terminal", "truncated", "level"].index(field)
    return np.array([[lines[i][t][k] for i in range(len(lines))] for t in range(steps)], np.float64)


def values_of(agent, states, extra=None):
    """V of env i's observation of each state, states (steps, N)."""
    steps, n = states.shape
    obs = np.stack([view(int(states[t, i]), i + 1) for t in range(steps) for i in range(n)])
    ex = None if extra is None else extra.repeat(steps, 1)
    with torch.no_grad():
        x = torch.as_tensor(obs).float()
        return (agent.get_value(x) if ex is None else agent.get_value(x, ex)).numpy().reshape(steps, n)


# The PPO batch -------------------------------------------------------------------------------
@pytest.mark.parametrize("module", MINIGRID, ids=lambda m: m.__name__)
def test_the_ppo_batch_is_the_rollout_as_it_happened(module, monkeypatch, tmp_path):
    monkeypatch.chdir(tmp_path)
    scripts = Scripts(module, monkeypatch, [ENV0, ENV1])
    spy = Spy(module, monkeypatch)
    module.train(args_for(module, beta=0.0))  # beta 0: the rewards GAE sees are the extrinsic ones
    lines = scripts.timelines(U * T + 1)
    actions = scripts.actions(U * T)
    s, s2, rew = table(lines, "s"), table(lines, "s2"), table(lines, "r")
    term, trunc = table(lines, "terminal"), table(lines, "truncated")
    assert len(spy.updates) == U
    for u, b in enumerate(spy.updates):
        rows = slice(u * T, (u + 1) * T)
        agent = b["agent"]
        got = np.array([decode(o) for o in b["obs"]]).reshape(T, N, 2)
        assert (got[..., 0] == [1, 2]).all() and (got[..., 1] == s[rows]).all(), "b['obs'] is not s_t"
        assert (b["actions"].numpy().reshape(T, N) == actions[rows]).all()
        with torch.no_grad():
            logits, v = agent(b["obs"], b["extra"]) if "extra" in b else agent(b["obs"])
        assert b["values"].numpy() == pytest.approx(v.numpy(), abs=1e-5)
        logp = torch.log_softmax(logits, -1).gather(1, b["actions"][:, None])[:, 0]
        assert b["logprobs"].numpy() == pytest.approx(logp.numpy(), abs=1e-5)
        # GAE by hand: V(real last obs) after a truncation, nothing after a terminal, V(s_T) at the end
        values = values_of(agent, s[rows])
        v_final = values_of(agent, s2[rows]) * trunc[rows]
        after = values_of(agent, table(lines, "s", U * T + 1)[(u + 1) * T][None])[0]
        adv = gae_by_hand(rew[rows], values, term[rows], trunc[rows], v_final, after, 0.99, 0.95)
        assert b["advantages"].numpy().reshape(T, N) == pytest.approx(adv, abs=1e-4)
        assert b["returns"].numpy() == pytest.approx((b["advantages"] + b["values"]).numpy(), abs=1e-5)
    assert spy.gae[0]["rewards"] == pytest.approx(rew[:T])


# Count-based bonuses, by hand --------------------------------------------------------------------
# Lifelong counts of s' (env 0, episode e: s' = 1, 2, 1 with N(1) = 2e+1, N(2) = e+1, N(1) = 2e+2;
# env 1: s' = 1 at every step, N = t + 1) and the episodic factors (N_ep cleared at each episode end).
COUNTS_0 = [1, 1, r(2), r(3), r(2), r(4), r(5), r(3), r(6), r(7), r(4), r(8)]
COUNTS_1 = [r(1), r(2), r(3), r(4), r(5), r(6), r(7), r(8), r(9), r(10), r(11), r(12)]
EP_0, EP_1 = [1, 1, r(2)] * 4, [1, r(2), r(3), r(4)] * 3
FIRST_0, FIRST_1 = [1, 1, 0] * 4, [1, 0, 0, 0] * 3


@pytest.mark.parametrize("count_key", ["view", "grid"])
@pytest.mark.parametrize("scaling, f0, f1", [("none", [1] * 12, [1] * 12), ("ep", EP_0, EP_1),
                                             ("first", FIRST_0, FIRST_1)])
def test_counts_bonus_of_the_real_next_observation(scaling, f0, f1, count_key, monkeypatch, tmp_path):
    monkeypatch.chdir(tmp_path)
    scripts = Scripts(pc, monkeypatch, [ENV0, ENV1])
    spy = Spy(pc, monkeypatch)
    pc.train(args_for(pc, beta=0.5, episodic_scaling=scaling, count_key=count_key))
    expected = np.array([np.multiply(COUNTS_0, f0), np.multiply(COUNTS_1, f1)]).T
    got = spy.r_int_of_gae(table(scripts.timelines(U * T), "r"), 0.5)
    assert got == pytest.approx(expected, abs=1e-6)


# BeBold: max(1/N(s') - 1/N(s), 0) on first visits, the reset observation counted at each start.
# env 0, episode e: only its step 1->2 crosses a frontier, 1/N(2) - 1/N(1) = 1/(e+1) - 1/(2e+1).
# env 1 (below): episode e goes 0 -> 10 + e, a new state every time: 1 - 1/N(0) = 1 - 1/(e+1).
ENV1_NEW = [episode([0, 10 + e], [0.0], "terminal") for e in range(U * T)]
BEBOLD_0 = [0, 0, 0, 0, 1 / 2 - 1 / 3, 0, 0, 1 / 3 - 1 / 5, 0, 0, 1 / 4 - 1 / 7, 0]
BEBOLD_1 = [0, 1 / 2, 2 / 3, 3 / 4, 4 / 5, 5 / 6, 6 / 7, 7 / 8, 8 / 9, 9 / 10, 10 / 11, 11 / 12]


@pytest.mark.parametrize("module, extra", [(pb, {}), (pb, {"count_key": "grid"}), (pr, {"im": "bebold"}),
                                           (pr, {"im": "bebold", "count_key": "grid"})],
                         ids=["bebold", "bebold-grid", "rapid", "rapid-grid"])
def test_bebold_bonus_from_s_to_the_real_next_observation(module, extra, monkeypatch, tmp_path):
    monkeypatch.chdir(tmp_path)
    scripts = Scripts(module, monkeypatch, [ENV0, ENV1_NEW])
    spy = Spy(module, monkeypatch)
    module.train(args_for(module, beta=0.5, **extra))
    got = spy.r_int_of_gae(table(scripts.timelines(U * T), "r"), 0.5)
    assert got == pytest.approx(np.array([BEBOLD_0, BEBOLD_1]).T, abs=1e-6)


@pytest.mark.parametrize("im, f0, f1", [("counts", [1] * 12, [1] * 12), ("counts-first", FIRST_0, FIRST_1)])
def test_rapid_count_bonuses(im, f0, f1, monkeypatch, tmp_path):
    monkeypatch.chdir(tmp_path)
    scripts = Scripts(pr, monkeypatch, [ENV0, ENV1])
    spy = Spy(pr, monkeypatch)
    pr.train(args_for(pr, beta=0.5, im=im))
    got = spy.r_int_of_gae(table(scripts.timelines(U * T), "r"), 0.5)
    assert got == pytest.approx(np.array([np.multiply(COUNTS_0, f0), np.multiply(COUNTS_1, f1)]).T, abs=1e-6)


# RAPID's episodes ----------------------------------------------------------------------------------
def test_rapid_ranks_each_episode_with_its_own_transitions_return_and_level(monkeypatch, tmp_path):
    monkeypatch.chdir(tmp_path)
    env0 = [ENV0[0], dict(ENV0[0], level=12)]  # the level alternates: each episode keeps its own
    scripts = Scripts(pr, monkeypatch, [env0, ENV1])
    added = []
    real_add = pr.RankingBuffer.add

    def spy_add(self, obs, actions, ext_return, level=0):
        added.append(([decode(o) for o in obs], [int(a) for a in actions], float(ext_return), int(level)))
        return real_add(self, obs, actions, ext_return, level)

    monkeypatch.setattr(pr.RankingBuffer, "add", spy_add)
    pr.train(args_for(pr, im="counts", bc_batch_size=4))
    a = scripts.actions(U * T)
    ep0 = lambda e: ([(1, 0), (1, 1), (1, 2)], a[3 * e:3 * e + 3, 0].tolist(), 1.0, 10 if e % 2 == 0 else 12)
    ep1 = lambda e: ([(2, 0), (2, 1), (2, 1), (2, 1)], a[4 * e:4 * e + 4, 1].tolist(), 0.5, 11)
    # in the order they end: steps 2, 3, 5, 7, 8, 11 (env 0, then env 1)
    assert added == [ep0(0), ep1(0), ep0(1), ep1(1), ep0(2), ep0(3), ep1(2)]

    rows = read_jsonl(tmp_path / "runs" / "wiring" / "metrics.jsonl")
    g = 0.99
    ext = [(2 * g ** 2 + 0.5 * g) / 3, (2 * g ** 2 + 2 * 0.5 * g) / 4]
    assert [row["charts/discounted_return_ext"] for row in rows] == pytest.approx(ext)
    # the unweighted 1/sqrt(N(s')) of each episode, discounted from its own first step
    g0 = lambda e: COUNTS_0[3 * e] + g * COUNTS_0[3 * e + 1] + g ** 2 * COUNTS_0[3 * e + 2]
    g1 = lambda e: sum(g ** j * COUNTS_1[4 * e + j] for j in range(4))
    intr = [(g0(0) + g1(0) + g0(1)) / 3, (g1(1) + g0(2) + g0(3) + g1(2)) / 4]
    assert [row["charts/discounted_return_int"] for row in rows] == pytest.approx(intr, abs=1e-6)


# RND, RIDE, ICM: what the module is given ------------------------------------------------------------
@pytest.mark.parametrize("module", NEURAL, ids=lambda m: m.__name__)
def test_the_im_module_gets_s_a_and_the_real_next_observation(module, monkeypatch, tmp_path):
    monkeypatch.chdir(tmp_path)
    scripts = Scripts(module, monkeypatch, [ENV0, ENV1])
    spy = Spy(module, monkeypatch)
    seen = {"rewards": [], "update": [], "keys": []}
    real_scale = module.EpisodicScale.__call__

    def triple(obs, next_obs, actions):
        return ([decode(o) for o in obs], [decode(o) for o in next_obs], actions.tolist())

    if module is prnd:  # RND sees s' alone: the bonus (under inference mode), then the predictor's steps
        real_forward = prnd.RND.forward

        def forward(self, next_obs):
            out = real_forward(self, next_obs)
            rec = (None, [decode(o) for o in next_obs], None)
            if torch.is_inference_mode_enabled():
                seen["rewards"].append(rec + (out.numpy().reshape(T, N),))
            else:
                seen["update"].append(rec)
            return out

        monkeypatch.setattr(prnd.RND, "forward", forward)
    else:  # RIDE and ICM: (s, a, s') to the bonus and to the forward and inverse models
        name = "ride_bonus" if module is pride else "icm_bonus"
        real_bonus, real_update = getattr(module, name), module.dynamics_update

        def bonus(dynamics, obs, next_obs, actions):
            out = real_bonus(dynamics, obs, next_obs, actions)
            seen["rewards"].append(triple(obs, next_obs, actions) + (out.numpy().reshape(T, N),))
            return out

        def update(dynamics, optimizer, args, obs, next_obs, actions):
            seen["update"].append(triple(obs, next_obs, actions))
            return real_update(dynamics, optimizer, args, obs, next_obs, actions)

        monkeypatch.setattr(module, name, bonus)
        monkeypatch.setattr(module, "dynamics_update", update)

    def scale(self, keys, dones):
        seen["keys"].append(([decode(np.frombuffer(k, np.uint8).reshape(7, 7, 3)) for k in keys], list(dones)))
        return real_scale(self, keys, dones)

    monkeypatch.setattr(module.EpisodicScale, "__call__", scale)
    beta = 0.5
    module.train(args_for(module, beta=beta, episodic_scaling="ep", int_reward_norm=False, im_epochs=2))
    lines = scripts.timelines(U * T)
    s, s2, actions = table(lines, "s"), table(lines, "s2"), scripts.actions(U * T)
    done = table(lines, "terminal") + table(lines, "truncated")
    assert len(seen["rewards"]) == U and len(seen["update"]) == U * 2
    for u in range(U):
        rows = slice(u * T, (u + 1) * T)
        expected = ([(i + 1, int(s[t, i])) for t in range(u * T, (u + 1) * T) for i in range(N)],
                    [(i + 1, int(s2[t, i])) for t in range(u * T, (u + 1) * T) for i in range(N)],
                    actions[rows].reshape(-1).tolist())
        if module is prnd:
            expected = (None, expected[1], None)
        assert seen["rewards"][u][:3] == expected
        assert seen["update"][2 * u] == seen["update"][2 * u + 1] == expected
        # the bonus of s' times the episodic factor of s' (ep: 1/sqrt(N_ep)), then beta
        factor = np.array([EP_0, EP_1]).T[rows]
        r_ext = table(lines, "r")[rows]
        assert spy.gae[u]["rewards"] == pytest.approx(r_ext + beta * seen["rewards"][u][3] * factor, abs=1e-5)
    for t, (keys, dones) in enumerate(seen["keys"]):
        assert keys == [(i + 1, int(s2[t, i])) for i in range(N)] and dones == list(done[t].astype(bool))


# beta per env and per step ----------------------------------------------------------------------------
def known_falling_bonus(module, monkeypatch):
    """The method's bonus replaced by one that falls with time, unlike in the two envs:
    1 / (t + 1) in env 0 and 1 / sqrt(t + 1) in env 1, t the global step (a known signal whose
    rollout sums, and so the adaptive beta's ratios, differ by env and by update)."""
    def falling(t):
        return np.array([1.0 / (t + 1), 1.0 / math.sqrt(t + 1)], np.float32)

    if module in NEURAL:
        calls = []

        def known(batch):
            u = len(calls)
            calls.append(u)
            return torch.as_tensor(np.concatenate([falling(u * T + t) for t in range(T)]))

        if module is prnd:  # the bonus only: the predictor's own loss keeps its gradient
            real_forward = prnd.RND.forward
            monkeypatch.setattr(prnd.RND, "forward", lambda self, x: known(x) if torch.is_inference_mode_enabled()
                                else real_forward(self, x))
        else:
            monkeypatch.setattr(module, "ride_bonus", lambda dynamics, obs, next_obs, actions: known(obs))
        monkeypatch.setattr(module.EpisodicScale, "__call__", lambda self, keys, dones: np.ones(len(keys), np.float32))
        return
    cls = "CountBonus"
    steps = []

    def bonus(self, keys, dones, *reset_keys):
        steps.append(1)
        return falling(len(steps) - 1)

    monkeypatch.setattr(getattr(module, cls), "__call__", bonus)


@pytest.mark.parametrize("schedule", ["ngu", "parametric", "adaptive"])
@pytest.mark.parametrize("module", [pc, prnd, pride], ids=lambda m: m.__name__)  # the scripts of Table 4.2
def test_beta_is_applied_per_env_and_per_step(module, schedule, monkeypatch, tmp_path):
    monkeypatch.chdir(tmp_path)
    scripts = Scripts(module, monkeypatch, [ENV0, ENV1])
    spy = Spy(module, monkeypatch)
    known_falling_bonus(module, monkeypatch)
    beta = 0.2
    args = args_for(module, beta=beta, beta_schedule=schedule, **({"int_reward_norm": False} if module in NEURAL else {}))
    module.train(args)
    r_ext = table(scripts.timelines(U * T), "r")
    G = []
    for u, (c, g) in enumerate(zip(spy.combine, spy.gae)):
        if schedule == "ngu":  # env i keeps its own beta; the last env's is 0 (the exploiting one)
            betas = module.ngu_betas(beta, N, args.beta_decay_smoothness)
            assert betas[-1] == 0 and betas[0] == pytest.approx(0.699 * beta, rel=0.01)  # Eq. 4.7 at t = 1 of F = N = 2
            expected = np.repeat(betas[None, :], T, 0)
            extra = spy.updates[u]["extra"].numpy().reshape(T, N)
            assert extra == pytest.approx(np.repeat(betas[None, :] / beta, T, 0))
        elif schedule == "parametric":  # Eq. 4.7 at the frames taken before each step
            steps = u * T * N + N * np.arange(T)
            b = module.parametric_beta(steps, args.total_timesteps, beta, beta / 100, args.beta_decay_smoothness)
            expected = np.repeat(b[:, None], N, 1)
        else:  # Eq. 4.8: beta * min(G / H, 1), G this rollout's intrinsic sum in env i, H its mean so far
            G.append(c["r_int"].sum(0))
            H = np.mean(G, axis=0)
            ratio = np.divide(G[-1], H, out=np.ones_like(H), where=H > 0)  # no bonus yet: beta itself
            expected = np.repeat((beta * np.minimum(ratio, 1.0))[None, :], T, 0)
        assert c["beta"] == pytest.approx(expected, rel=1e-5)
        assert g["rewards"] == pytest.approx(r_ext[u * T:(u + 1) * T] + expected * c["r_int"], abs=1e-6)
    if schedule == "adaptive":  # the bonus fell in both envs, and so did beta, each env by its own ratio
        assert (spy.combine[1]["beta"][0] < beta).all()
        assert spy.combine[1]["beta"][0, 0] != pytest.approx(spy.combine[1]["beta"][0, 1], rel=1e-3)


@pytest.mark.parametrize("module", [pc, pb], ids=lambda m: m.__name__)
def test_evaluation_takes_each_envs_share_of_the_episodes(module, monkeypatch, tmp_path):
    """Env 0's episodes are 1 step long and pay 1, env 1's are 5 steps and pay 0: the first 4
    episodes to end are all env 0's (mean 1.0); a share of 2 each gives (1 + 1 + 0 + 0) / 4."""
    Scripts(module, monkeypatch, [[episode([0, 1], [1.0])], [episode([0, 1, 2, 3, 4, 5], [0.0] * 5)]])
    agent = module.Agent((7, 7, 3), 7, "lightweight")
    stats = module.evaluate(lambda obs: agent(obs)[0], args_for(module), str(tmp_path), "cpu", 4)
    assert stats["eval/episodes"] == 4
    assert stats["eval/episodic_return"] == pytest.approx(0.5) and stats["eval/episodic_length"] == pytest.approx(3.0)
    stats = module.evaluate(lambda obs: agent(obs)[0], args_for(module), str(tmp_path), "cpu", 3)  # shares 2 and 1
    assert stats["eval/episodic_return"] == pytest.approx(2 / 3)


@pytest.mark.parametrize("module", [pc, prnd, pride], ids=lambda m: m.__name__)
def test_ngu_measures_the_return_of_its_exploiting_env_alone(module, monkeypatch, tmp_path):
    """Sec. 4.2.1: the NGU family exploits with its beta = 0 env (the last); its episodes alone give
    the 100-episode return and frames to optimal. Env 1 (the last here) ends 3 episodes of
    return 0.5 in 12 steps, env 0 four of return 1."""
    monkeypatch.chdir(tmp_path)
    Scripts(module, monkeypatch, [ENV0, ENV1])
    extra = {"int_reward_norm": False} if module in NEURAL else {}
    ngu = module.train(args_for(module, beta_schedule="ngu", **extra))
    assert (ngu["episodes"], ngu["final_episodic_return"]) == (3, pytest.approx(0.5))
    static = module.train(args_for(module, **extra))
    assert (static["episodes"], static["final_episodic_return"]) == (7, pytest.approx((4 + 1.5) / 7))


@pytest.mark.parametrize("module, raw", [(pride, False), (pride, True), (prnd, False)],
                         ids=["ride-scaled", "ride-raw", "rnd-scaled"])
def test_adaptive_beta_averages_the_bonus_the_agent_gets_or_the_raw_one(module, raw, monkeypatch, tmp_path):
    """Eq. 4.8's G sums the bonus the agent gets (ppo_rnd, and ppo_ride by default); ppo_ride's
    --adaptive-raw-bonus sums it before the episodic factor, as the thesis's 2023 runs. The factor
    here is 1 in the first rollout and 0.25 after, so the two give other ratios G / H."""
    monkeypatch.chdir(tmp_path)
    Scripts(module, monkeypatch, [ENV0, ENV1])
    spy = Spy(module, monkeypatch)
    known_falling_bonus(module, monkeypatch)
    steps = []

    def factor(self, keys, dones):
        steps.append(1)
        return np.full(len(keys), 1.0 if len(steps) <= T else 0.25, np.float32)

    monkeypatch.setattr(module.EpisodicScale, "__call__", factor)
    beta = 0.2
    extra = {"adaptive_raw_bonus": raw} if module is pride else {}
    module.train(args_for(module, beta=beta, beta_schedule="adaptive", int_reward_norm=False, **extra))
    G = []
    for u, c in enumerate(spy.combine):
        scale = 1.0 if u == 0 else 0.25
        G.append(c["r_int"].sum(0) / (scale if raw else 1.0))
        ratio = G[-1] / np.mean(G, axis=0)
        assert c["beta"] == pytest.approx(np.repeat((beta * np.minimum(ratio, 1.0))[None, :], T, 0), rel=1e-5)
