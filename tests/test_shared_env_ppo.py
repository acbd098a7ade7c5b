"""The blocks shared by the MiniGrid scripts, checked directly: [shared:env] (split_autoreset),
[shared:networks], [shared:agent] / [shared:agent_ngu], [shared:ppo] / [shared:ppo_ngu],
[shared:levels], [shared:make_env] and [shared:env_details].

A block is identical in every script that has it (test_shared_blocks.py), so one representative
script per block is enough: ppo_counts for the NGU copies and the chapter 4 blocks, ppo_bebold for
the others. Where two copies of the same code live in different blocks (compute_gae and
ppo_update in [shared:ppo] and [shared:ppo_ngu], make_envs in [shared:make_env] and
[shared:levels]), both are checked."""
import gymnasium as gym
import numpy as np
import pytest
import torch

import ppo_bebold as pb
import ppo_counts as pc
from test_autoreset import tiny_env_fn
from test_ppo_update import RecordingSGD

BLOCK_COPIES = pytest.mark.parametrize("m", [pc, pb], ids=["ngu_copy", "plain_copy"])


# [shared:networks] and [shared:agent*] -------------------------------------------------------
def _agent(m, network, activation="relu"):
    if m is pc:
        return pc.Agent((7, 7, 3), 7, network, extra_inputs=1, activation=activation)
    return pb.Agent((7, 7, 3), 7, network, activation=activation)


def _gram(linear):
    """W W^T (or W^T W for a tall W): gain^2 I for an orthogonal init of that gain."""
    w = linear.weight.detach().flatten(1)
    return w @ w.T if w.shape[0] <= w.shape[1] else w.T @ w


@BLOCK_COPIES
@pytest.mark.parametrize("network", ["default", "lightweight"])
def test_init_is_orthogonal_with_the_cleanrl_gains(m, network):
    """Hidden layers: orthogonal with gain sqrt(2); the actor head gain 0.01 (an almost uniform first
    policy), the critic head gain 1; all biases 0."""
    torch.manual_seed(0)
    a = _agent(m, network)
    if network == "default":
        hidden, actor, critic = a.body[0], a.actor, a.critic
    else:
        hidden, actor, critic = a.actor[0], a.actor[-1], a.critic[-1]
    gram = _gram(hidden)
    assert torch.allclose(gram, 2.0 * torch.eye(len(gram)), atol=1e-4)
    assert torch.allclose(_gram(actor), 1e-4 * torch.eye(7), atol=1e-7)
    assert torch.allclose(_gram(critic), torch.ones(1, 1), atol=1e-5)
    for layer in a.modules():
        if isinstance(layer, (torch.nn.Linear, torch.nn.Conv2d)):
            assert (layer.bias == 0).all()
    obs = torch.randint(0, 11, (32, 7, 7, 3)).float()  # raw codes, not divided by 255
    with torch.no_grad():
        logits = a(obs, torch.rand(32, 1))[0] if m is pc else a(obs)[0]
    entropy = torch.distributions.Categorical(logits=logits).entropy()
    assert (entropy > 0.99 * np.log(7)).all()  # the first policy is close to uniform


def test_conv_embedding_maps_a_7x7_view_to_32_features():
    """Fig. 4.4a: 3 x [conv 3x3, stride 2, pad 1, 32 ch, ELU]: 7x7 -> 4x4 -> 2x2 -> 1x1 x 32."""
    emb = pc.conv_embedding(3)
    convs = [layer for layer in emb if isinstance(layer, torch.nn.Conv2d)]
    assert [(c.stride, c.padding, c.out_channels) for c in convs] == [((2, 2), (1, 1), 32)] * 3
    assert sum(isinstance(layer, torch.nn.ELU) for layer in emb) == 3
    assert emb(torch.zeros(5, 3, 7, 7)).shape == (5, 32)


@pytest.mark.parametrize("activation, act", [("relu", torch.nn.ReLU), ("tanh", torch.nn.Tanh)])
def test_lightweight_mlp_uses_the_chosen_activation(activation, act):
    """--activation tanh (RAPID's and the ch. 5 code's MLPs) puts Tanh, not ReLU, between the layers."""
    net = pc.mlp(147, 7, std=0.01, activation=activation)
    assert [type(layer) for layer in net] == [torch.nn.Linear, act, torch.nn.Linear, act, torch.nn.Linear]


@pytest.mark.parametrize("network", ["default", "lightweight"])
def test_the_ngu_input_reaches_both_heads(network):
    """agent_ngu: the NGU beta_i / beta appended to the features changes the policy and the value."""
    torch.manual_seed(0)
    a = pc.Agent((7, 7, 3), 7, network, extra_inputs=1)
    with torch.no_grad():
        for p in a.parameters():  # heads of init scale: the extra input's effect is visible
            p.normal_(0.0, 0.3)
    obs = torch.randint(0, 11, (4, 7, 7, 3)).float()
    with torch.no_grad():
        l0, v0 = a(obs, torch.zeros(4, 1))
        l1, v1 = a(obs, torch.ones(4, 1))
    assert (l0 - l1).abs().max() > 1e-3 and (v0 - v1).abs().min() > 1e-4


# [shared:ppo] / [shared:ppo_ngu]: GAE ----------------------------------------------------------
def gae_by_sums(rewards, values, dones, bootstrap, next_value, gamma, lam):
    """A_t = sum_k (gamma lam)^k delta_{t+k} up to the episode's end (Eq. 2.18), written as sums;
    delta bootstraps V(s_{t+1}) unless step t ended the episode, then V(real last obs) for a
    truncation (bootstrap[t]) and nothing for a terminal."""
    T, N = rewards.shape
    v_next = np.concatenate([values[1:], next_value[None]], 0)
    delta = rewards + gamma * ((1 - dones) * v_next + bootstrap) - values
    adv = np.zeros((T, N))
    for n in range(N):
        for t in range(T):
            for k in range(T - t):
                adv[t, n] += (gamma * lam) ** k * delta[t + k, n]
                if dones[t + k, n]:
                    break
    return adv


@BLOCK_COPIES
def test_gae_matches_its_sum_form_with_terminals_and_truncations(m):
    rng = np.random.default_rng(0)
    T, N = 9, 3
    rewards = rng.normal(size=(T, N)).astype(np.float32)
    values = rng.normal(size=(T, N)).astype(np.float32)
    dones = np.zeros((T, N), np.float32)
    bootstrap = np.zeros((T, N), np.float32)
    dones[[2, 6], 0] = 1  # env 0: two terminals
    dones[[3, 7], 1] = 1  # env 1: two truncations, bootstrapped from V(real last obs)
    bootstrap[[3, 7], 1] = [1.5, -0.7]
    next_value = rng.normal(size=N).astype(np.float32)  # env 2: no episode end, V(s_T) at the end
    adv, ret = m.compute_gae(rewards, values, dones, bootstrap, next_value, 0.9, 0.8)
    expected = gae_by_sums(rewards, values, dones, bootstrap, next_value, 0.9, 0.8)
    assert adv.dtype == np.float32 and ret.dtype == np.float32
    assert adv == pytest.approx(expected, abs=1e-5)
    assert ret == pytest.approx(expected + values, abs=1e-5)  # the value target: A + V


def test_ppo_update_feeds_each_row_its_own_ngu_input():
    """ppo_ngu: the minibatch's NGU inputs are those of its (shuffled) rows."""
    torch.manual_seed(0)
    B = 8
    agent = pc.Agent((7, 7, 3), 3, "lightweight", extra_inputs=1)
    obs = torch.randint(0, 6, (B, 7, 7, 3)).float()
    extra = torch.linspace(0.0, 1.0, B)[:, None]
    actions = torch.randint(0, 3, (B,))
    with torch.no_grad():
        logits, v = agent(obs, extra)
        logp = torch.log_softmax(logits, -1).gather(1, actions[:, None])[:, 0]
    b = {"obs": obs, "actions": actions, "logprobs": logp, "advantages": torch.linspace(-1.0, 2.0, B),
         "returns": v + 1.0, "values": v, "extra": extra}
    args = pc.Args(update_epochs=1, num_minibatches=2, ent_coef=0.0, vf_coef=0.5, max_grad_norm=1e9)
    opt = RecordingSGD(agent.parameters())
    np.random.seed(5)
    pc.ppo_update(agent, opt, args, b, "cpu")
    np.random.seed(5)
    inds = np.arange(B)
    np.random.shuffle(inds)
    assert not (np.sort(inds[:4]) == np.arange(4)).all()  # a shuffle that moves rows
    rows = torch.as_tensor(inds[:4])
    logits, v = agent(obs[rows], extra[rows])  # ratio 1 at the first step: the loss is -A logp + c1 L_V
    lp = torch.log_softmax(logits, -1).gather(1, actions[rows][:, None])[:, 0]
    ratio = torch.exp(lp - logp[rows])
    loss = (-b["advantages"][rows] * ratio).mean() + 0.5 * ((v - b["returns"][rows]) ** 2).mean()
    agent.zero_grad()
    loss.backward()
    for g, p in zip(opt.grads[0], agent.parameters()):
        assert torch.allclose(g, p.grad, atol=1e-6, rtol=1e-4)


# [shared:levels] -------------------------------------------------------------------------------
class SeedLog(gym.Env):
    """Records the seed of every reset."""

    observation_space = gym.spaces.Box(0, 255, (7, 7, 3), np.uint8)
    action_space = gym.spaces.Discrete(7)

    def __init__(self):
        self.seeds = []

    def reset(self, *, seed=None, options=None):
        self.seeds.append(seed)
        return np.zeros((7, 7, 3), np.uint8), {}


def _draws(vector_seed, levels, resets=200):
    env = SeedLog()
    wrapped = pb.FixedLevels(env, levels)
    wrapped.reset(seed=vector_seed)
    for _ in range(resets - 1):
        wrapped.reset()  # an autoreset
    return env.seeds


def test_fixed_levels_draw_every_level_and_only_those():
    """--num-levels K: every reset (the seeded first included) regenerates one of the K levels, and
    all K come up."""
    levels = [11, 22, 33, 44]
    seeds = _draws(5, levels)
    assert set(seeds) == set(levels)


def test_fixed_levels_draw_order_follows_the_vector_seed():
    """Each env's seed (env_seeds: seed + 10000 i) seeds its own draw: envs start on different level
    sequences, and the same seed replays the same sequence."""
    levels = list(range(100, 110))
    assert _draws(1, levels) == _draws(1, levels)
    assert _draws(1, levels) != _draws(10001, levels)


def test_level_seeds_are_reproducible_and_depend_on_the_run_seed():
    assert pb.level_seeds(1, 5) == pb.level_seeds(1, 5)
    assert len(set(pb.level_seeds(1, 5))) == 5
    assert not set(pb.level_seeds(1, 5)) & set(pb.level_seeds(2, 5))


# make_envs: [shared:make_env] (ppo_counts) and [shared:levels] (ppo_bebold) --------------------
@BLOCK_COPIES
def test_make_envs_is_same_step_autoreset_with_the_real_last_obs(m, monkeypatch, tmp_path):
    """Both copies of make_envs: SAME_STEP autoreset, so split_autoreset finds the real s' in final_obs."""
    monkeypatch.setattr(m, "make_env", tiny_env_fn)
    envs = m.make_envs(m.Args(num_envs=2), str(tmp_path))
    assert envs.metadata["autoreset_mode"] == gym.vector.AutoresetMode.SAME_STEP
    envs.reset(seed=[0, 1])
    for t in range(1, 8):
        obs, _, term, trunc, infos = envs.step(np.zeros(2, np.int64))
        real, _, done = m.split_autoreset(obs, term, trunc, infos)
        assert list(done) == [t == 5, t == 7]
        assert list(real[:, 0, 0, 0]) == [t if t <= 5 else t - 5, t]
    envs.close()


@BLOCK_COPIES
def test_make_envs_builds_the_number_of_envs_asked_for(m, monkeypatch, tmp_path):
    """Evaluation asks for num_envs=n, other than --num-envs."""
    monkeypatch.setattr(m, "make_env", tiny_env_fn)
    envs = m.make_envs(m.Args(num_envs=4), str(tmp_path), num_envs=3)
    assert envs.num_envs == 3
    envs.close()


# [shared:env_details] ---------------------------------------------------------------------------
def test_env_seeds_space_envs_and_shift_by_the_offset():
    assert pc.env_seeds(1, 3) == [1, 10001, 20001]
    assert pc.env_seeds(1, 3, offset=7919 * 2) == [15839, 25839, 35839]  # a resumed run: new levels


def test_grid_state_keys_take_the_final_state_where_an_episode_ended():
    """--count-key grid: the key of the real s' (final_info's) for an env whose episode ended, the
    step's own key otherwise."""
    args = pc.Args(count_key="grid")
    infos = {"state_key": np.array([b"reset0", b"now1"], dtype=object)}
    keys = pc.state_keys(args, None, [{"state_key": b"last0"}, None], infos)
    assert keys == [b"last0", b"now1"]
    obs = np.arange(2 * 147, dtype=np.uint8).reshape(2, 7, 7, 3)
    assert pc.state_keys(pc.Args(), obs, [None, None], {}) == [obs[0].tobytes(), obs[1].tobytes()]


def test_full_state_key_tells_the_agents_direction_apart():
    """A turn on the spot changes the full state (the grid and position do not)."""
    env = pc.FullStateKey(gym.make("MiniGrid-Empty-5x5-v0"))
    _, info = env.reset(seed=0)
    keys = [info["state_key"]]
    for _ in range(4):
        keys.append(env.step(0)[4]["state_key"])  # action 0: turn left
    env.close()
    assert len(set(keys[:4])) == 4 and keys[4] == keys[0]


def test_info_of_env_keeps_only_the_entries_its_mask_sets():
    """A vector env's batched info: env i gets the keys whose '_key' mask is set for it, nested too."""
    info = {"episode": {"r": np.array([0.0, 1.0]), "_r": np.array([False, True])},
            "_episode": np.array([False, True]), "level": np.array([3, 4]), "_level": np.array([True, True]),
            "state_key": np.array([b"a", b"b"], dtype=object)}
    assert pc._info_of_env(info, 1) == {"episode": {"r": 1.0}, "level": 4, "state_key": b"b"}
    assert pc._info_of_env(info, 0) == {"level": 3, "state_key": b"a"}
