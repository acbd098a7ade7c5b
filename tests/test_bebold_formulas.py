"""BeBold (ppo_bebold.py, and the --im choices of ppo_rapid_bebold.py) against hand-computed values."""
import math

import numpy as np
import pytest

import ppo_bebold as pb
import ppo_rapid_bebold as pr

# Counts before the episode: a seen 3 times, b once, e 10 times; c is unseen.
PRIOR = {b"a": 3, b"b": 1, b"e": 10}
# One env starts in a, visits b, e, b again, then c (the episode ends there: the next one starts
# in a), then b in the new episode.
STEPS = [(b"b", False), (b"e", False), (b"b", False), (b"c", True), (b"b", False)]


def run(bonus):
    bonus.counts.update(PRIOR)
    bonus.start(0, b"a")
    return [float(bonus([key], [done], [b"a" if done else None])[0]) for key, done in STEPS]


# N after each visit: a 4; b 2, e 11, b 3, c 1; reset counts a 5; b 4.
NOVELTY = [1 / 2 - 1 / 4, 0.0, 1 / 3 - 1 / 11, 1 - 1 / 3, 1 / 4 - 1 / 5]


def test_bebold_bonus_first_visits_only():
    # the second visit of b is more novel than e, but not the first in the episode: no bonus
    assert run(pb.BeBoldBonus(1, "first")) == pytest.approx([0.25, 0.0, 0.0, 2 / 3, 0.05])


def test_bebold_bonus_without_the_episodic_term():
    assert run(pb.BeBoldBonus(1, "none")) == pytest.approx(NOVELTY)


def test_bebold_bonus_with_ep_scaling():
    expected = [0.25, 0.0, (1 / 3 - 1 / 11) / math.sqrt(2), 2 / 3, 0.05]
    assert run(pb.BeBoldBonus(1, "ep")) == pytest.approx(expected)


def test_bebold_counts_the_reset_observation_and_clears_the_episode():
    bonus = pb.BeBoldBonus(1, "first")
    run(bonus)
    assert bonus.counts == {b"a": 5, b"b": 4, b"e": 11, b"c": 1}
    assert bonus.episodic[0] == {b"a": 1, b"b": 1}


def test_an_unseen_state_counts_as_one_over_n_equals_one():
    bonus = pb.BeBoldBonus(2, "first")
    bonus.counts[b"old"] = 3
    bonus.start(0, b"old")  # N = 4
    bonus.start(1, b"old")  # N = 5, shared lifelong table
    r = bonus([b"new", b"new"], [False, False], [None, None])
    # env 0: 1/1 - 1/5; env 1: N(new) = 2 now -> 1/2 - 1/5 (first visit in its own episode)
    assert r == pytest.approx([1 - 1 / 5, 1 / 2 - 1 / 5])


def test_rapid_script_bebold_matches_ppo_bebold():
    assert run(pr.IntrinsicBonus(1, "bebold")) == pytest.approx(run(pb.BeBoldBonus(1, "first")))


def test_rapid_script_counts_and_counts_first():
    # N(s') after each visit: b 2, e 11, b 3, c 1, b 4
    n = [2, 11, 3, 1, 4]
    assert run(pr.IntrinsicBonus(1, "counts")) == pytest.approx([1 / math.sqrt(k) for k in n])
    first = [1 / math.sqrt(k) for k in n]
    first[2] = 0.0  # b seen before in that episode
    assert run(pr.IntrinsicBonus(1, "counts-first")) == pytest.approx(first)


def test_bebold_defaults_are_the_thesis_ch5_ones():
    a = pb.Args()
    assert a.env_id == "MiniGrid-KeyCorridorS4R3-v0"
    assert (a.beta, a.ent_coef, a.network, a.episodic_scaling) == (0.005, 0.01, "lightweight", "first")
    assert a.num_envs * a.num_steps == 2048
    # Sec. 5.3.2's epochs and clip, RAPID's code's Adam eps, value clip and advantage normalisation;
    # c1, lr and minibatches are this repo's (the module docstring)
    assert (a.norm_adv, a.clip_vloss, a.clip_coef, a.update_epochs, a.adam_eps) == (True, True, 0.2, 4, 1e-5)
    assert (a.vf_coef, a.learning_rate, a.num_minibatches) == (0.25, 3e-4, 16)
    r = pr.Args()
    assert (r.im, r.w0, r.w1, r.w2, r.buffer_size, r.bc_batch_size, r.bc_updates_per_episode) == (
        "bebold", 1.0, 0.1, 0.001, 10_000, 256, 5)
    assert r.bc_schedule == "episode" and r.num_envs * r.num_steps == 2048
