"""Formulas of ppo_counts.py against values computed by hand."""
import math

import gymnasium as gym
import numpy as np
import pytest

import ppo_counts as pc


def run_bonus(scaling, steps, num_envs=1):
    counter = pc.CountBonus(num_envs, scaling)
    return np.array([counter(keys, dones) for keys, dones in steps])


# one env visits a, b, a (episode ends there), then a again in a new episode
ONE_ENV = [([b"a"], [False]), ([b"b"], [False]), ([b"a"], [True]), ([b"a"], [False])]


def test_counts_bonus_without_episodic_scaling():
    got = run_bonus("none", ONE_ENV)
    assert got == pytest.approx(np.array([[1.0], [1.0], [1 / math.sqrt(2)], [1 / math.sqrt(3)]]))


def test_ep_scaling_divides_by_sqrt_of_episodic_count_and_resets_at_episode_end():
    got = run_bonus("ep", ONE_ENV)
    # third step: N=2, N_ep=2 -> (1/sqrt2)(1/sqrt2); fourth: new episode, N=3, N_ep=1
    assert got == pytest.approx(np.array([[1.0], [1.0], [0.5], [1 / math.sqrt(3)]]))


def test_first_scaling_keeps_only_first_visit_in_episode():
    got = run_bonus("first", ONE_ENV)
    assert got == pytest.approx(np.array([[1.0], [1.0], [0.0], [1 / math.sqrt(3)]]))


def test_lifelong_counts_are_shared_and_episodic_counts_are_per_env():
    steps = [([b"s", b"s"], [False, False]), ([b"s", b"t"], [False, False])]
    got = run_bonus("first", steps, num_envs=2)
    # step 1: env0 counts s (N=1), env1 counts s (N=2); step 2: env0 s again (N=3, N_ep=2)
    assert got == pytest.approx(np.array([[1.0, 1 / math.sqrt(2)], [0.0, 1.0]]))


@pytest.mark.parametrize("frac, rel", [(0.0, 0.993), (0.25, 0.952), (0.5, 0.699), (0.75, 0.088), (1.0, 0.010)])
def test_parametric_beta_curve(frac, rel):
    beta, F = 0.05, 2e7
    got = pc.parametric_beta(frac * F, F, beta, beta / 100, 0.5)
    assert got / beta == pytest.approx(rel, abs=5e-4)


def test_ngu_betas_one_per_env_last_is_zero():
    """Env i at t = i + 1 of F = N, as the thesis's code (yvalue_richard_curve's (timestep + 1) / max_steps):
    the curve's first value, beta_0 = 0.993 beta, is no env's."""
    got = pc.ngu_betas(0.1, 4, 0.5)
    assert got / 0.1 == pytest.approx([0.952, 0.699, 0.088, 0.0], abs=5e-4)


def test_adaptive_beta_whole_history():
    ad = pc.AdaptiveBeta(1.0, 1, window=0)
    # G: 2 -> H 2; 1 -> H 1.5; 4 -> H 7/3 (ratio > 1 is capped); 0 -> H 7/4
    got = [ad(np.array([g]))[0] for g in (2.0, 1.0, 4.0, 0.0)]
    assert got == pytest.approx([1.0, 1 / 1.5, 1.0, 0.0])


def test_adaptive_beta_window():
    ad = pc.AdaptiveBeta(0.5, 1, window=2)
    # H over the last 2 rollouts: 2; 1.5; 2.5; 2.5
    got = [ad(np.array([g]))[0] for g in (2.0, 1.0, 4.0, 1.0)]
    assert got == pytest.approx([0.5, 0.5 / 1.5, 0.5, 0.5 * 0.4])


def test_adaptive_beta_is_per_env_and_survives_state_dict():
    ad = pc.AdaptiveBeta(1.0, 2, window=0)
    assert ad(np.array([2.0, 0.0])) == pytest.approx([1.0, 1.0])  # env1: H = 0 (no bonus yet) -> beta kept
    restored = pc.AdaptiveBeta(1.0, 2, window=0)
    restored.load_state_dict(ad.state_dict())
    got = restored(np.array([1.0, 3.0]))
    assert got == pytest.approx([1 / 1.5, 1.0])


def test_the_grid_count_key_is_the_agents_pose_and_the_grid():
    """--count-key grid: the same cell facing elsewhere is another state; the same pose again is
    the same state (no step counter or RNG in the key)."""
    env = pc.FullStateKey(gym.make("MiniGrid-Empty-5x5-v0"))
    _, info = env.reset(seed=0)
    keys = [info["state_key"]]
    for action in (0, 0, 0, 0, 2):  # four left turns, then forward
        keys.append(env.step(action)[4]["state_key"])
    assert len(set(keys[:4])) == 4 and keys[4] == keys[0]  # four directions, then back facing east
    assert keys[5] != keys[4]  # moved one cell


def test_combine_rewards():
    r = pc.combine_rewards(np.array([1.0, 0.0]), np.array([0.5, 2.0]), 0.1)
    assert r == pytest.approx([1.05, 0.2])
    r = pc.combine_rewards(np.array([1.0, 0.0]), np.array([0.5, 2.0]), 0.1, divide_by_one_plus_beta=True)
    assert r == pytest.approx([1.05 / 1.1, 0.2 / 1.1])


def test_gae_with_a_terminal_and_a_truncation():
    # env 0: terminal at t=1 (not bootstrapped); env 1: truncated at t=0, V(real last obs)=2
    rewards = np.array([[1.0, 0.0], [0.0, 0.0], [2.0, 0.0]], np.float32)
    values = np.array([[0.5, 1.0], [0.4, 1.0], [0.3, 1.0]], np.float32)
    dones = np.array([[0, 1], [1, 0], [0, 0]], np.float32)
    bootstrap = np.array([[0, 2.0], [0, 0], [0, 0]], np.float32)
    next_value = np.array([0.6, 0.5], np.float32)
    adv, ret = pc.compute_gae(rewards, values, dones, bootstrap, next_value, gamma=0.9, gae_lambda=0.8)
    expected = np.array([[0.572, 0.8], [-0.4, -0.496], [2.24, -0.55]])
    assert adv == pytest.approx(expected, abs=1e-6)
    assert ret == pytest.approx(expected + values, abs=1e-6)


def test_optimal_tracker_needs_a_full_window():
    tr = pc.OptimalTracker(0.8, window=100)
    for i in range(99):
        tr.add(1.0, 10, 10 * (i + 1))
    assert tr.frames_to_optimal is None  # 99 episodes are not a window
    tr.add(0.0, 10, 1000)  # mean of 100 = 0.99
    assert tr.frames_to_optimal == 1000 and tr.frames_to_95 == 1000
    tr2 = pc.OptimalTracker(1.0, window=100)
    for i in range(100):
        tr2.add(0.96, 10, i + 1)
    assert tr2.frames_to_95 == 100 and tr2.frames_to_optimal is None


def test_optimal_tracker_counts_only_a_window_ended_after_hold_until():
    tr = pc.OptimalTracker(0.8, window=2)
    tr.hold_until = 100  # as a resume sets it
    for step in (10, 20, 99, 100):  # 100: a first episode that ran into the time limit, held too
        tr.add(1.0, 10, step)
    assert tr.frames_to_optimal is None and tr.frames_to_95 is None and tr.mean_return() == 1.0
    tr.add(1.0, 10, 101)  # the window still holds an episode that ended at hold_until
    assert tr.frames_to_optimal is None
    tr.add(1.0, 10, 110)
    assert tr.frames_to_optimal == 110 and tr.frames_to_95 == 110


def test_optimal_tracker_restores_its_own_window():
    tr = pc.OptimalTracker(0.5, window=3)
    for r in (0.0, 0.0, 1.0, 1.0):
        tr.add(r, 10, 1)
    back = pc.OptimalTracker(0.5, window=3)
    back.load_state_dict(tr.state_dict())
    back.add(1.0, 10, 2)  # the window of 3 drops the last 0: mean 1
    assert back.returns.maxlen == 3 and back.mean_return() == 1.0


def test_explained_variance():
    assert pc.explained_variance(np.array([1.0, 2.0, 3.0]), np.array([1.0, 2.0, 3.0])) == pytest.approx(1.0)
    assert pc.explained_variance(np.array([2.0, 2.0, 2.0]), np.array([1.0, 2.0, 3.0])) == pytest.approx(0.0)
    # 1 - Var(y - y_pred) / Var(y): a constant offset is explained (R^2, 1 - MSE / Var, would say -0.5)
    assert pc.explained_variance(np.array([2.0, 3.0, 4.0]), np.array([1.0, 2.0, 3.0])) == pytest.approx(1.0)
