"""What ppo_hetero_centralized's training loop feeds its parts, with scripted games in place of
ViZDoom (tests/scripted.py): the rollout batch, the values GAE gets (V for independent critics,
Eq. 3.3's sum over a of pi(a|s) Q(s, a) for the centralized and UVFA ones; the recurrent critics
fed a_t and the episode starts), GAE cut at terminals and truncations with truncations bootstrapped
from V(the real last frame), beta on the intrinsic advantage, and the counts keys (the cell
before the step and after it, the real last cell at an episode's end).

Each agent plays two games, 2 updates of 6 steps:
  game 0: cells (0,0) -> (1,0) -> (2,0) -> (3,0), terminal (the goal) after 3 steps
  game 1: cells (5,5) -> (5,6) -> (5,7) -> (5,8) -> (5,9), truncated after 4 steps
"""
import copy

import gymnasium as gym
import numpy as np
import pytest
import torch

import ppo_hetero_centralized as ph
from scripted import ScriptedDoom, decode_frames, doom_episode, frames, gae_by_hand

T, N, U = 6, 2, 2
GAME0 = [doom_episode([(0, 0), (1, 0), (2, 0), (3, 0)], "terminal")]
GAME1 = [doom_episode([(5, 5), (5, 6), (5, 7), (5, 8), (5, 9)], "truncated")]


def doom_timeline(episodes, steps):
    """Per step: (state of s_t, state of s_{t+1}, cell before, cell after, terminal, truncated);
    a state as ScriptedDoom numbers it, 10 * (episode number) % 50 + step in the episode."""
    out, n, t = [], 0, 0
    while len(out) < steps:
        ep = episodes[n % len(episodes)]
        last = t + 1 == len(ep["cells"]) - 1
        base = 10 * n % 50
        out.append((base + t, base + t + 1, ep["cells"][t], ep["cells"][t + 1],
                    last and ep["end"] == "terminal", last and ep["end"] == "truncated"))
        t += 1
        if last:
            n, t = n + 1, 0
    return out


class Run:
    def __init__(self, monkeypatch, tmp_path, **kw):
        monkeypatch.chdir(tmp_path)
        self.envs = {}

        def make_agent_envs(args, wad, skilled, run_dir=None):
            k = 0 if skilled else 1
            n_actions = ph.N_UNION if skilled else ph.N_UNION - 1
            fns = [lambda i=i: ScriptedDoom([GAME0, GAME1][i], 10 * k + i + 1, n_actions) for i in range(N)]
            envs = gym.vector.SyncVectorEnv(fns, autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)
            self.envs.setdefault(k, envs)
            return envs

        monkeypatch.setattr(ph, "make_agent_envs", make_agent_envs)
        monkeypatch.setattr(ph, "map_path", lambda args: str(tmp_path / "no.wad"))
        # what reached the update, per call: the batch and the networks as they collected it. The
        # critic may learn in a second thread: actor_update and critic_update are recorded apart
        actor_calls, critic_calls = [], []
        real_actor_update, real_critic_update = ph.actor_update, ph.critic_update

        def actor_update(actor, actor_opt, b, args, agent_id):
            actor_calls.append({"b": copy.deepcopy(b), "actor": copy.deepcopy(actor)})
            return real_actor_update(actor, actor_opt, b, args, agent_id)

        def critic_update(critic, critic_opt, b, args, agent_id):
            same = agent_id == 1 and critic_calls[-1]["critic_id"] == id(critic)
            critic_calls.append({"critic_id": id(critic),  # before any update of this iteration
                                 "critic": critic_calls[-1]["critic"] if same else copy.deepcopy(critic)})
            return real_critic_update(critic, critic_opt, b, args, agent_id)

        monkeypatch.setattr(ph, "actor_update", actor_update)
        monkeypatch.setattr(ph, "critic_update", critic_update)
        self.keys = []
        real_step = ph.CountCuriosity.step

        def step(counts, agent, env, key, irreproducible=False, done=False):
            self.keys.append((agent, env, tuple(int(k) for k in key), bool(done)))
            return real_step(counts, agent, env, key, irreproducible, done)

        monkeypatch.setattr(ph.CountCuriosity, "step", step)
        self.sampled = []  # the actions recurrent critics were fed at s_T and at truncations, in order
        real_sample = ph.sample_actions

        def sample_actions(probs):
            a = real_sample(probs)
            self.sampled.append(a.clone())
            return a

        monkeypatch.setattr(ph, "sample_actions", sample_actions)
        self.args = ph.resolve_args(ph.Args(num_envs_per_agent=N, num_steps=T, total_timesteps=U * N * T,
                                            run_name="w", progress_interval=1e6, save_images=False,
                                            torch_threads=1, **kw))
        self.summary = ph.train(self.args)
        assert len(actor_calls) == len(critic_calls)
        self.batches = [{k: {**actor_calls[u + k], **critic_calls[u + k]} for k in range(2)}  # per update
                        for u in range(0, len(actor_calls), 2)]
        self.lines = [doom_timeline(g, U * T + 1) for g in (GAME0, GAME1)]

    def field(self, j, u):
        """(T, N) of field j of the timelines, in update u (rows u*T ... u*T + T - 1)."""
        return np.array([[self.lines[i][u * T + t][j] for i in range(N)] for t in range(T)])

    def actions(self, k, u):
        return np.array([self.envs[k].envs[i].actions[u * T:(u + 1) * T] for i in range(N)]).T


def values_by_hand(run, k, u, rec, sampled):
    """(V_ext, V_int) of s_t, of the real last frame of each truncation, and of s_T, computed here:
    V heads for independent critics, else Eq. 3.3 with the agent's own pi (recurrent critics: the
    LSTM run over the episode so far, fed a_t, cleared at episode starts; at s_T and a truncation's
    last frame fed the action drawn there, `sampled`: [s_T's (N,), then one per truncation])."""
    b, actor, critic = rec["b"], rec["actor"], rec["critic"]
    tags = 10 * k + np.arange(N) + 1
    trunc, done = run.field(5, u), run.field(4, u) | run.field(5, u)
    last_done = done[-1]
    obs = torch.as_tensor(b["obs"])
    finals = {(t, i): frames(run.lines[i][u * T + t][1], tags[i]) for t in range(T) for i in range(N) if trunc[t, i]}
    after = np.stack([frames(run.lines[i][(u + 1) * T][0], tags[i]) for i in range(N)])

    def v(x, q):  # x: frames (B, 4, 42, 42); q: (B, 5) or V (B, 1)
        if critic.kind == "independent":
            return q[:, 0]
        pi = torch.softmax(actor(x), -1)
        return (pi * q[:, :pi.shape[1]]).sum(-1)  # Eq. 3.3

    with torch.no_grad():
        if not critic.recurrent:
            e, i_, _ = critic(obs.reshape(T * N, 4, 42, 42))
            flat = obs.reshape(T * N, 4, 42, 42)
            V = [v(flat, e).reshape(T, N).numpy(), v(flat, i_).reshape(T, N).numpy()]
            Vf = {key: [v(torch.as_tensor(f)[None], q)[0].item()
                        for q in critic(torch.as_tensor(f)[None])[:2]] for key, f in finals.items()}
            Va = [v(torch.as_tensor(after), q).numpy() for q in critic(torch.as_tensor(after))[:2]]
            return V, Vf, Va
        h0, c0 = b["lstm0"]
        act, start = torch.as_tensor(b["act"]), torch.as_tensor(b["start"])
        at_final = dict(zip(finals, sampled[1:]))
        V = [np.zeros((T, N)), np.zeros((T, N))]
        Vf, Va = {}, [np.zeros(N), np.zeros(N)]
        for i in range(N):
            def seq(x, p, s):  # env i's sequence from the rollout's first state
                qe, qi, _ = critic(x[:, None], p[:, None], k, s[:, None], (h0[:, i:i + 1], c0[:, i:i + 1]))
                return qe[:, 0], qi[:, 0]
            qe, qi = seq(obs[:, i], act[:, i], start[:, i])
            V[0][:, i], V[1][:, i] = v(obs[:, i], qe).numpy(), v(obs[:, i], qi).numpy()
            for (t, j), f in finals.items():
                if j == i:  # the real last frame, after a_t, in the same episode
                    x = torch.cat([obs[:t + 1, i], torch.as_tensor(f)[None]])
                    p = torch.cat([act[:t + 1, i], at_final[(t, i)]])
                    s = torch.cat([start[:t + 1, i], torch.zeros(1)])
                    qe, qi = seq(x, p, s)
                    Vf[(t, i)] = [v(x[-1:], qe[-1:])[0].item(), v(x[-1:], qi[-1:])[0].item()]
            x = torch.cat([obs[:, i], torch.as_tensor(after[i:i + 1])])
            p = torch.cat([act[:, i], sampled[0][i:i + 1]])
            s = torch.cat([start[:, i], torch.tensor([1.0 if last_done[i] else 0.0])])
            qe, qi = seq(x, p, s)
            Va[0][i], Va[1][i] = v(x[-1:], qe[-1:])[0].item(), v(x[-1:], qi[-1:])[0].item()
        return V, Vf, Va


@pytest.mark.parametrize("kw", [
    {"config": "PPO"},                                          # independent critics, no curiosity
    {"config": "IC_IC"},                                        # Setup 3: recurrent independent critics fed a_t
    {"config": "IC_IC", "setup": 1, "curiosity_type": "counts"},  # Setups 1, 2: feed-forward ones
    {"config": "CC_IC", "setup": 2, "curiosity_type": "counts"},  # centralized Q critic (Eq. 3.3, 3.4)
    {"config": "CC_CC_sh_action_filter"},                       # the UVFA critic, Setup 3's default
], ids=lambda kw: f"{kw['config']}_setup{kw.get('setup', 3)}")
def test_the_batch_values_and_advantages_each_agent_learns_from(kw, monkeypatch, tmp_path):
    run = Run(monkeypatch, tmp_path, **kw)
    g, lam, beta = run.args.gamma, run.args.gae_lambda, run.args.beta
    assert len(run.batches) == U
    calls = list(run.sampled)
    for u in range(U):
        term, trunc = run.field(4, u), run.field(5, u)
        # a centralized critic (Eq. 3.3, 3.5) is one network both agents update; independent ones two
        same = run.batches[u][0]["critic_id"] == run.batches[u][1]["critic_id"]
        assert same == (run.args.critic in ("centralized", "uvfa")), run.args.critic
        for k in range(2):
            rec = run.batches[u][k]
            b = rec["b"]
            got = np.array([[decode_frames(b["obs"][t, i]) for i in range(N)] for t in range(T)])
            assert (got[..., 0] == 10 * k + np.arange(N) + 1).all() and (got[..., 1] == run.field(0, u)).all()
            assert (b["act"] == run.actions(k, u)).all()
            assert (b["term"] == term).all() and (b["end"] == (term | trunc)).all()
            assert (b["r_ext"] == term).all()  # 1 at the goal
            # the recurrent critics' start flags: 1 at an episode's first step
            first = np.zeros((T, N), bool)
            first[0] = [run.lines[i][u * T][2] == [GAME0, GAME1][i][0]["cells"][0] for i in range(N)]
            first[1:] = (term | trunc)[:-1]
            assert (b["start"] == first).all()
            # Table 3.1: Setup 3's critics (uvfa, independent) have an LSTM(128); Setups 1, 2's none
            assert rec["critic"].recurrent == (run.args.setup == 3 and run.args.critic in ("uvfa", "independent"))
            if rec["critic"].recurrent:
                assert rec["critic"].lstm.input_size == 256 + ph.N_UNION + (2 if run.args.critic == "uvfa" else 0)
            sampled = []
            if rec["critic"].recurrent:
                sampled, calls = calls[:1 + int(trunc.sum())], calls[1 + int(trunc.sum()):]
            V, Vf, Va = values_by_hand(run, k, u, rec, sampled)
            adv = []
            for stream, r in ((0, b["r_ext"]), (1, b["r_int"])):
                v_final = np.zeros((T, N))
                for (t, i), pair in Vf.items():
                    v_final[t, i] = pair[stream]
                adv.append(gae_by_hand(r, V[stream], term, trunc, v_final, Va[stream], g, lam))
            assert b["ret_ext"] == pytest.approx(adv[0] + V[0], abs=2e-4)
            assert b["ret_int"] == pytest.approx(adv[1] + V[1], abs=2e-4)
            used_beta = 0.0 if run.args.curiosity == "none" else beta
            assert b["adv"] == pytest.approx(adv[0] + used_beta * adv[1], abs=2e-4)
    assert not calls  # every drawn action was accounted for
    if run.batches[0][0]["critic"].recurrent:  # the second rollout starts from the state the first ended in
        rec = run.batches[0][0]
        b = rec["b"]
        _, _, state = rec["critic"](torch.as_tensor(b["obs"]), torch.as_tensor(b["act"]), 0,
                                    torch.as_tensor(b["start"]), b["lstm0"])
        assert torch.allclose(run.batches[1][0]["b"]["lstm0"][0], state[0], atol=1e-5)
        assert not torch.equal(run.batches[1][0]["b"]["lstm0"][0], torch.zeros_like(state[0]))


@pytest.mark.parametrize("curiosity_input", ["state", "state-action"])
def test_counts_keys_are_the_cells_of_s_and_the_real_next_state(curiosity_input, monkeypatch, tmp_path):
    run = Run(monkeypatch, tmp_path, config="CC_CC_sh", curiosity_input=curiosity_input)
    expected = []
    for u in range(U):
        acts = [run.actions(k, u) for k in range(2)]
        for t in range(T):
            for k in range(2):
                for i in range(N):
                    s, s2, before, after, term, trunc = run.lines[i][u * T + t]
                    key = tuple(before) + (int(acts[k][t, i]),) if curiosity_input == "state-action" else tuple(after) + (0,)
                    expected.append((k, i, key, bool(term or trunc)))
    assert run.keys == expected


def test_rnd_curiosity_sees_the_newest_frame_of_the_real_next_state(monkeypatch, tmp_path):
    seen = {"observe": [], "bonus": [], "update": []}
    for name in ("observe", "bonus"):
        real = getattr(ph.RNDCuriosity, name)

        def spy(self, agent, frames, *rest, _name=name, _real=real):
            seen[_name].append((agent, [decode_frames(f) for f in frames]))
            return _real(self, agent, frames, *rest)

        monkeypatch.setattr(ph.RNDCuriosity, name, spy)
    real_update = ph.RNDCuriosity.update

    def update(self, frames, max_grad_norm):  # once per iteration, with both agents' frames
        seen["update"].append([[decode_frames(f) for f in fs] for fs in frames])
        return real_update(self, frames, max_grad_norm)

    monkeypatch.setattr(ph.RNDCuriosity, "update", update)
    run = Run(monkeypatch, tmp_path, config="IC_CC", setup=1, curiosity_type="rnd", obs_norm_init_steps=0)
    assert len(seen["update"]) == U
    for u in range(U):
        for k in range(2):
            s2 = [(10 * k + i + 1, run.lines[i][u * T + t][1]) for t in range(T) for i in range(N)]
            for name in ("observe", "bonus"):  # the statistics (Eq. 3.7) and the bonus
                assert seen[name][2 * u + k] == (k, s2), name
            assert seen["update"][u][k] == s2  # the predictor's update


def test_the_figure_maps_put_each_value_and_advantage_on_the_cell_of_s_t(monkeypatch, tmp_path):
    seen = []  # the cells add_advantages gets; add_value_differences reads the same buffer field
    real = ph.FigureMaps.add_advantages

    def spy(maps, k, cells, a_ext, a_int):
        seen.append((k, cells.copy()))
        return real(maps, k, cells, a_ext, a_int)

    monkeypatch.setattr(ph.FigureMaps, "add_advantages", spy)
    run = Run(monkeypatch, tmp_path, config="CC_CC_sh")
    assert [k for k, _ in seen] == [0, 1] * U
    for n, (k, cells) in enumerate(seen):
        assert (cells == run.field(2, n // 2)).all()  # field 2: the cell before the step, s_t's


@pytest.mark.parametrize("config, shared", [("CC_CC_sh_action_filter", True), ("IC_IC", False)])
def test_centralized_curiosity_divides_both_agents_bonuses_by_one_sigma(config, shared, monkeypatch, tmp_path):
    """Eq. 3.6 with centralized curiosity, as the thesis's code (one reward_rms for count_c): one
    running std of the intrinsic returns of both agents, updated by the skilled agent's rollout and
    then the non-skilled one's, each divided by it as it stands then. Independent curiosity: one each."""
    raw = []
    real_call = ph.IntrinsicReturnNorm.__call__

    def call(norm, r_int):
        raw.append(np.array(r_int, dtype=np.float64))
        return real_call(norm, r_int)

    monkeypatch.setattr(ph.IntrinsicReturnNorm, "__call__", call)
    run = Run(monkeypatch, tmp_path, config=config)
    gamma = run.args.gamma
    G, returns = [np.zeros(N), np.zeros(N)], [[], []]
    for u in range(U):
        for k in range(2):
            r = raw[2 * u + k]
            for t in range(T):
                G[k] = gamma * G[k] + r[t]
                returns[k].append(G[k].copy())
            pooled = returns[0] + returns[1] if shared else returns[k]
            sigma = np.sqrt(np.var(np.concatenate(pooled)) + 1e-8)
            trained = run.batches[u][k]["b"]["r_int"]
            assert trained == pytest.approx(r / sigma, rel=1e-3), (config, u, k)
