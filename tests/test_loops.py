"""The training loops of every MiniGrid script on tiny envs whose episode ends are known:
autoreset and bootstrapping, and (neural IM scripts) the bonus times the episodic factor."""
import math

import gymnasium as gym
import numpy as np
import pytest
import torch

import ppo_bebold as pb
import ppo_counts as pc
import ppo_icm as picm
import ppo_rapid_bebold as pr
import ppo_ride as pride
import ppo_rnd as prnd


class TinyEnv(gym.Env):
    """obs[0, 0, 0] = (steps taken in the episode) % period; the episode ends after `length`
    steps, by a terminal (terminate=True) or a truncation."""

    def __init__(self, length, terminate, period=1000, level=0):
        self.length, self.terminate, self.period, self.level = length, terminate, period, level
        self.observation_space = gym.spaces.Box(0, 255, (7, 7, 3), np.uint8)
        self.action_space = gym.spaces.Discrete(7)

    def _obs(self):
        obs = np.zeros((7, 7, 3), np.uint8)
        obs[0, 0, 0] = self.t % self.period
        return obs

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return self._obs(), {"level": self.level}

    def step(self, action):
        self.t += 1
        end = self.t == self.length
        return self._obs(), 0.0, end and self.terminate, end and not self.terminate, {}


def tiny_env_fn(period=1000):
    def make_env(env_id, idx, args, run_dir):
        # env 0: terminal after 5 steps; env 1: truncated after 7
        env = TinyEnv(5, True, period, level=10) if idx % 2 == 0 else TinyEnv(7, False, period, level=11)
        return lambda: gym.wrappers.RecordEpisodeStatistics(env)
    return make_env


def tiny_args(module, **kw):
    kw = {"total_timesteps": 32, **kw}  # one rollout unless asked for more
    return module.Args(env_id="MiniGrid-Empty-5x5-v0", num_envs=2, num_steps=16, num_minibatches=1,
                       run_name="tiny", progress_interval=1000.0, **kw)


@pytest.mark.parametrize("module", [pc, pb, pr, prnd, pride, picm], ids=lambda m: m.__name__)
def test_terminals_are_not_bootstrapped_and_truncations_are(module, monkeypatch, tmp_path):
    monkeypatch.setattr(module, "make_env", tiny_env_fn())
    monkeypatch.chdir(tmp_path)
    seen = {}
    real_gae = module.compute_gae

    def spy_gae(rewards, values, dones, bootstrap, next_value, gamma, gae_lambda):
        seen.update(values=values.copy(), dones=dones.copy(), bootstrap=bootstrap.copy())
        return real_gae(rewards, values, dones, bootstrap, next_value, gamma, gae_lambda)

    monkeypatch.setattr(module, "compute_gae", spy_gae)
    extra = {"obs_norm_init_steps": 0} if module is prnd else {}
    summary = module.train(tiny_args(module, **extra))
    assert summary["episodes"] == 5
    expected = np.zeros((16, 2))
    expected[[4, 9, 14], 0] = 1
    expected[[6, 13], 1] = 1
    assert (seen["dones"] == expected).all()
    b = seen["bootstrap"]
    assert (b[:, 0] == 0).all()
    assert list(np.flatnonzero(b[:, 1])) == [6, 13]
    assert b[6, 1] == pytest.approx(b[13, 1])  # both from V(the real last obs, t = 7)
    assert b[6, 1] != pytest.approx(seen["values"][7, 1])  # not from V(reset obs)


def test_bebold_counts_reset_and_real_next_observations(monkeypatch, tmp_path):
    monkeypatch.setattr(pb, "make_env", tiny_env_fn())
    monkeypatch.chdir(tmp_path)
    summary = pb.train(tiny_args(pb))
    # states 0 (every reset) to 7; the final obs 5 and 7 count, the reset obs 0 counts too
    assert summary["unique_states"] == 8


def test_rapid_buffer_gets_each_finished_episode_with_its_level(monkeypatch, tmp_path):
    monkeypatch.setattr(pr, "make_env", tiny_env_fn())
    monkeypatch.chdir(tmp_path)
    added = []
    real_add = pr.RankingBuffer.add

    def spy_add(self, obs, actions, ext_return, level=0):
        added.append(([int(o[0, 0, 0]) for o in obs], len(actions), level))
        return real_add(self, obs, actions, ext_return, level)

    monkeypatch.setattr(pr.RankingBuffer, "add", spy_add)
    pr.train(tiny_args(pr, bc_batch_size=4))
    # env 0: three episodes of 5 steps, o_t = 0..4; env 1: two of 7, o_t = 0..6
    assert sorted(added) == sorted([([0, 1, 2, 3, 4], 5, 10)] * 3 + [([0, 1, 2, 3, 4, 5, 6], 7, 11)] * 2)


def constant_bonus(module, monkeypatch, value):
    """The method's raw bonus replaced by `value` for every transition."""
    if module is prnd:
        real = prnd.RND.forward  # the bonus only (under inference mode); the predictor's loss stays real
        monkeypatch.setattr(prnd.RND, "forward", lambda self, x: torch.full((x.shape[0],), value)
                            if torch.is_inference_mode_enabled() else real(self, x))
    else:
        name = "ride_bonus" if module is pride else "icm_bonus"
        monkeypatch.setattr(module, name, lambda dynamics, obs, next_obs, actions: torch.full((obs.shape[0],), value))


@pytest.mark.parametrize("module, scaling, expected", [
    # period 2: s' = 1, 0, 1, 0, 1 (terminal) in env 0; N_ep of s' = 1, 1, 2, 2, 3
    (pride, "ep", [1, 1, 1 / math.sqrt(2), 1 / math.sqrt(2), 1 / math.sqrt(3)]),
    (picm, "first", [1, 1, 0, 0, 0]),
    (prnd, "none", [1, 1, 1, 1, 1]),
])
def test_neural_bonus_is_multiplied_by_the_episodic_factor(module, scaling, expected, monkeypatch, tmp_path):
    monkeypatch.setattr(module, "make_env", tiny_env_fn(period=2))
    monkeypatch.chdir(tmp_path)
    constant_bonus(module, monkeypatch, 2.0)
    seen = {}
    real_gae = module.compute_gae

    def spy(rewards, *rest):  # the tiny envs pay no extrinsic reward: rewards = beta * r_int
        seen["r_int"] = rewards / module.Args().beta
        return real_gae(rewards, *rest)

    monkeypatch.setattr(module, "compute_gae", spy)
    extra = {"obs_norm_init_steps": 0} if module is prnd else {}
    module.train(tiny_args(module, episodic_scaling=scaling, int_reward_norm=False, **extra))
    r = seen["r_int"][:, 0]  # env 0
    assert r[:5] == pytest.approx(2.0 * np.array(expected))
    assert r[5:10] == pytest.approx(2.0 * np.array(expected))  # the episodic table was cleared


@pytest.mark.parametrize("module", [pride, picm], ids=lambda m: m.__name__)
def test_the_im_optimizer_trains_every_dynamics_part_at_im_learning_rate(module, monkeypatch, tmp_path):
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(module, "make_env", tiny_env_fn())
    seen = {}

    class Built(Exception):
        pass

    def capture(run, args, run_dir, ckpt, **state):
        seen.update(state)
        raise Built

    monkeypatch.setattr(module.Run, "__init__", capture)
    with pytest.raises(Built):
        module.train(tiny_args(module, learning_rate=1e-4, im_learning_rate=3e-4))
    params = lambda opt: {id(p) for g in opt.param_groups for p in g["params"]}
    assert [g["lr"] for g in seen["im_optimizer"].param_groups] == [3e-4]
    assert params(seen["im_optimizer"]) == {id(p) for p in seen["dynamics"].parameters()}  # phi, f and g
    assert params(seen["optimizer"]) == {id(p) for p in seen["agent"].parameters()}


@pytest.mark.parametrize("module", [pride, picm], ids=lambda m: m.__name__)
def test_the_bonus_comes_from_the_dynamics_before_their_update(module, monkeypatch, tmp_path):
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(module, "make_env", tiny_env_fn())
    events = []
    name = "ride_bonus" if module is pride else "icm_bonus"
    real_bonus, real_update = getattr(module, name), module.dynamics_update

    def bonus(*a):
        events.append("bonus")
        return real_bonus(*a)

    def update(*a):
        events.append("update")
        return real_update(*a)

    monkeypatch.setattr(module, name, bonus)
    monkeypatch.setattr(module, "dynamics_update", update)
    module.train(tiny_args(module, im_epochs=2, total_timesteps=64))
    assert events == ["bonus", "update", "update"] * 2  # per rollout: the bonus, then --im-epochs steps


def rnd_calls(monkeypatch, tmp_path, **kw):
    """Each call of RND's networks in a run: ("bonus", the observation statistics' count) under
    inference mode, ("update", None) with gradients (the predictor's loss)."""
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(prnd, "make_env", tiny_env_fn())
    calls, real = [], prnd.RND.forward

    def forward(self, x):
        calls.append(("bonus", self.obs_rms.count) if torch.is_inference_mode_enabled() else ("update", None))
        return real(self, x)

    monkeypatch.setattr(prnd.RND, "forward", forward)
    args = tiny_args(prnd, obs_norm_init_steps=0, total_timesteps=64, **kw)
    prnd.train(args)
    return calls, args


def test_rnd_scores_the_bonus_before_the_predictors_update(monkeypatch, tmp_path):
    calls, args = rnd_calls(monkeypatch, tmp_path, im_epochs=2)
    # per rollout: the bonus, then --im-epochs steps
    assert [c for c, _ in calls] == ["bonus", "update", "update"] * 2


def test_rnd_standardises_a_rollout_with_statistics_that_include_it(monkeypatch, tmp_path):
    """The observation statistics take the rollout's s' in before its bonus is scored (as RND's
    code), so the first rollout is standardised by its own mean and std."""
    calls, args = rnd_calls(monkeypatch, tmp_path)
    counts = [n for c, n in calls if c == "bonus"]
    frames = args.num_envs * args.num_steps
    assert counts == pytest.approx([1e-4 + frames, 1e-4 + 2 * frames])


@pytest.mark.parametrize("module", [prnd, pride, picm], ids=lambda m: m.__name__)
def test_int_reward_norm_divides_the_episodically_scaled_bonus(module, monkeypatch, tmp_path):
    """--int-reward-norm: sigma(G) of the bonus times its episodic factor, and that quotient is r_int."""
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(module, "make_env", tiny_env_fn(period=2))
    constant_bonus(module, monkeypatch, 2.0)
    factors, normed, rewards = [], [], []
    real_scale, real_norm = module.EpisodicScale.__call__, module.IntrinsicReturnNorm.__call__
    real_gae = module.compute_gae

    def scale(self, keys, dones):
        factors.append(real_scale(self, keys, dones))
        return factors[-1]

    def norm(self, r):
        normed.append((np.array(r, copy=True), real_norm(self, r)))
        return normed[-1][1]

    def gae(r, *rest):
        rewards.append(np.array(r, copy=True))
        return real_gae(r, *rest)

    monkeypatch.setattr(module.EpisodicScale, "__call__", scale)
    monkeypatch.setattr(module.IntrinsicReturnNorm, "__call__", norm)
    monkeypatch.setattr(module, "compute_gae", gae)
    args = tiny_args(module, episodic_scaling="ep", int_reward_norm=True, total_timesteps=64)
    module.train(args)
    factors = np.array(factors).reshape(2, 16, 2)
    assert len(normed) == len(rewards) == 2 and len(set(factors.reshape(-1).tolist())) > 1
    for u in range(2):
        assert normed[u][0] == pytest.approx(2.0 * factors[u])  # normalised after the episodic factor
        assert rewards[u] == pytest.approx(args.beta * normed[u][1], rel=1e-6)  # r_ext = 0 in TinyEnv
