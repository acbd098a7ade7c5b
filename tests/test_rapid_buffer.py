"""RAPID's episode scores (Eq. 5.1), the ranking buffer and the BC schedules, by hand."""
import math

import numpy as np
import pytest

import ppo_rapid_bebold as pr


def obs(*codes):
    """Fake 1x1x1 observations from small integers."""
    return np.array(codes, dtype=np.uint8).reshape(-1, 1, 1, 1)


def test_scores_of_a_hand_made_episode():
    buf = pr.RankingBuffer(100, (1, 1, 1), (1.0, 0.1, 0.001))
    buf.add(obs(7, 8, 7, 9), [0, 1, 2, 3], ext_return=0.5)
    (s_ext, s_local, s_global), = buf.episode_score_parts().values()
    assert s_ext == 0.5
    assert s_local == pytest.approx(3 / 4)  # 3 distinct observations in 4 steps
    # N: 7 twice, 8 and 9 once
    assert s_global == pytest.approx((1 / math.sqrt(2) + 1 + 1 / math.sqrt(2) + 1) / 4)


def test_global_score_is_recomputed_when_counts_change():
    buf = pr.RankingBuffer(100, (1, 1, 1), (1.0, 0.1, 0.001))
    buf.add(obs(7, 8, 7, 9), [0, 0, 0, 0], ext_return=0.0)
    buf.add(obs(7, 7), [1, 1], ext_return=0.0)
    parts = buf.episode_score_parts()
    # N(7) = 4 now: the first episode's S_global drops
    assert parts[0][2] == pytest.approx((0.5 + 1 + 0.5 + 1) / 4)
    assert parts[1][1] == pytest.approx(0.5) and parts[1][2] == pytest.approx(0.5)


def test_rank_cuts_by_the_global_score_under_the_new_counts():
    """rank() scores a stored episode with S_global under today's counts, not those of its own rank."""
    buf = pr.RankingBuffer(2, (1, 1, 1), (0.0, 0.0, 1.0))  # S_global alone
    buf.add(obs(1, 2), [0, 0], ext_return=0.0)  # episode 0: S_global 1
    buf.rank()
    buf.add(obs(1, 2), [1, 1], ext_return=0.0)  # N(1) = N(2) = 2: episodes 0 and 1 at 1/sqrt(2)
    buf.add(obs(5, 6), [2, 2], ext_return=0.0)  # episode 2: 1
    buf.rank()
    assert buf.actions.tolist() == [2, 2] and set(buf.episodes) == {2}  # a stale 1 would keep episode 0


def test_ranking_keeps_the_best_transitions_and_cuts_an_episode():
    buf = pr.RankingBuffer(5, (1, 1, 1), (1.0, 0.1, 0.001))
    buf.add(obs(1, 2, 3, 4), [10, 11, 12, 13], ext_return=0.0)  # episode 0
    buf.add(obs(5, 6, 7), [20, 21, 22], ext_return=1.0)  # episode 1: better
    buf.rank()
    assert len(buf) == 5
    # all of episode 1 and the first two rows of episode 0 (ties keep the older rows), in age order
    assert buf.actions.tolist() == [10, 11, 20, 21, 22]
    assert buf.obs[:, 0, 0, 0].tolist() == [1, 2, 5, 6, 7]
    buf.add(obs(8, 9, 10, 11, 12), [30, 31, 32, 33, 34], ext_return=2.0)
    buf.rank()
    assert buf.actions.tolist() == [30, 31, 32, 33, 34]
    assert set(buf.episodes) == {2}  # evicted episodes are forgotten


def test_weights_order_the_scores():
    # with w0 = 0, the episode with more distinct observations wins despite its lower return
    buf = pr.RankingBuffer(2, (1, 1, 1), (0.0, 0.1, 0.0))
    buf.add(obs(1, 1), [0, 0], ext_return=1.0)
    buf.add(obs(2, 3), [1, 1], ext_return=0.0)
    buf.rank()
    assert buf.actions.tolist() == [1, 1]


def test_diagnostics_are_the_mean_weighted_scores_and_level_shares():
    buf = pr.RankingBuffer(10, (1, 1, 1), (1.0, 0.1, 0.001))
    buf.add(obs(1, 2), [0, 0], ext_return=1.0, level=111)
    buf.add(obs(3, 3, 3, 4), [0, 0, 0, 0], ext_return=0.0, level=222)
    buf.rank()
    d = pr.buffer_diagnostics(buf, {111: 0, 222: 1, 333: 2})
    assert d["rapid/w0_S_ext"] == pytest.approx((2 * 1.0 + 4 * 0.0) / 6)
    assert d["rapid/w1_S_local"] == pytest.approx(0.1 * (2 * 1.0 + 4 * 0.5) / 6)
    g2 = (3 / math.sqrt(3) + 1) / 4
    assert d["rapid/w2_S_global"] == pytest.approx(0.001 * (2 * 1.0 + 4 * g2) / 6)
    assert d["rapid/levels"] == 2 and d["rapid/top_level_share"] == pytest.approx(4 / 6)
    assert [d[f"rapid/level_share/{j}"] for j in range(3)] == pytest.approx([2 / 6, 4 / 6, 0.0])


def test_buffer_state_round_trips():
    buf = pr.RankingBuffer(4, (1, 1, 1), (1.0, 0.1, 0.001))
    buf.add(obs(1, 2, 3), [0, 1, 2], ext_return=0.3)
    buf.rank()
    other = pr.RankingBuffer(4, (1, 1, 1), (1.0, 0.1, 0.001))
    other.load_state_dict(buf.state_dict())
    assert other.actions.tolist() == [0, 1, 2] and other.episode_score_parts() == buf.episode_score_parts()
    # and it goes on as the buffer would have: an episode that revisits stored observations
    for b in (buf, other):
        b.add(obs(2, 3, 4), [0, 0, 0], ext_return=0.9)
        b.rank()
    assert other.episode_score_parts() == buf.episode_score_parts()
    assert other.obs.tolist() == buf.obs.tolist() and other.next_episode == buf.next_episode == 2


def test_a_resumed_ratio_schedule_carries_its_credit():
    s = pr.BCSchedule("ratio", "4:1")
    first = [s(0) for _ in range(2)]
    resumed = pr.BCSchedule("ratio", "4:1")
    resumed.load_state_dict(s.state_dict())
    assert first + [resumed(0) for _ in range(2)] == [0, 0, 0, 1]


def test_episode_schedule_is_one_off_policy_update_per_finished_episode():
    s = pr.BCSchedule("episode")
    assert [s(n) for n in (0, 3, 14)] == [0, 3, 14]


@pytest.mark.parametrize("ratio, expected", [
    ("1:1", [1] * 8),
    ("4:1", [0, 0, 0, 1, 0, 0, 0, 1]),
    ("1:3", [3] * 8),
    ("10:1", [0] * 8),
    ("3:2", [0, 1, 1, 0, 1, 1, 0, 1]),
])
def test_ratio_schedule(ratio, expected):
    s = pr.BCSchedule("ratio", ratio)
    assert [s(99) for _ in range(8)] == expected  # finished episodes do not matter here


def test_ten_to_one_over_twenty_updates():
    s = pr.BCSchedule("ratio", "10:1")
    assert sum(s(0) for _ in range(20)) == 2


@pytest.mark.parametrize("text", ["4-1", "0:1", "1:0", "a:b", "1:2:3"])
def test_bad_ratio(text):
    with pytest.raises(pr.ConfigError, match="--bc-ratio"):
        pr.parse_ratio(text)


def test_bc_update_lowers_the_cross_entropy_on_the_buffer():
    import torch

    torch.manual_seed(0)
    np.random.seed(0)
    agent = pr.Agent((7, 7, 3), 7, "lightweight")
    opt = torch.optim.Adam(agent.parameters(), lr=1e-3)
    buf = pr.RankingBuffer(100, (7, 7, 3), (1.0, 0.1, 0.001))
    rng = np.random.default_rng(0)
    buf.add(rng.integers(0, 10, size=(20, 7, 7, 3)), rng.integers(0, 7, size=20), ext_return=1.0)
    buf.rank()
    losses = [pr.bc_update(agent, opt, buf, 32, 0.5, torch.device("cpu"))[0] for _ in range(100)]
    assert losses[-1] < 0.5 * losses[0]


def test_bc_samples_every_row_with_its_action():
    buf = pr.RankingBuffer(10, (1, 1, 1), (1.0, 0.1, 0.001))
    buf.add(obs(3, 4), [30, 40], ext_return=0.0)
    buf.rank()
    np.random.seed(0)
    o, a = buf.sample(1000)
    assert set(a.tolist()) == {30, 40} and (o.reshape(-1) * 10 == a).all()  # both rows, each with its own


def test_bc_loss_is_the_cross_entropy_of_the_policy_on_the_stored_actions():
    """Eq. 2.26: -mean log pi(a | o) over the sampled (o, a), as RAPID's code."""
    import torch

    torch.manual_seed(0)
    agent = pr.Agent((7, 7, 3), 7, "lightweight")
    buf = pr.RankingBuffer(100, (7, 7, 3), (1.0, 0.1, 0.001))
    buf.add(np.random.default_rng(0).integers(0, 10, size=(6, 7, 7, 3)), [0, 1, 2, 3, 4, 5], ext_return=1.0)
    buf.rank()
    np.random.seed(1)
    o, a = buf.sample(16)
    with torch.no_grad():
        logits, _ = agent(torch.from_numpy(o).float())
        expected = -torch.log_softmax(logits, -1)[torch.arange(16), torch.from_numpy(a)].mean().item()
    np.random.seed(1)  # the same sample
    loss, _ = pr.bc_update(agent, torch.optim.SGD(agent.parameters(), lr=0.0), buf, 16, None, "cpu")
    assert loss == pytest.approx(expected, rel=1e-6)


@pytest.mark.parametrize("max_grad_norm", [None, 1e-3])
def test_bc_clips_its_gradient_only_when_asked(max_grad_norm):
    """RAPID's and the thesis's code do not clip BC's gradient (--bc-max-grad-norm None); with a
    limit the step's gradient is scaled down to it. The norm returned is the one before clipping."""
    import torch

    torch.manual_seed(0)
    np.random.seed(0)
    agent = pr.Agent((7, 7, 3), 7, "lightweight")
    buf = pr.RankingBuffer(100, (7, 7, 3), (1.0, 0.1, 0.001))
    buf.add(np.random.default_rng(0).integers(0, 10, size=(20, 7, 7, 3)), np.arange(20) % 7, ext_return=1.0)
    buf.rank()
    seen = []

    class Recording(torch.optim.SGD):
        def step(self, closure=None):
            seen.append(torch.sqrt(sum((p.grad ** 2).sum() for p in agent.parameters() if p.grad is not None)).item())
            return super().step(closure)

    _, norm = pr.bc_update(agent, Recording(agent.parameters(), lr=0.0), buf, 32, max_grad_norm, "cpu")
    assert norm > 1e-2
    assert seen[0] == pytest.approx(norm if max_grad_norm is None else max_grad_norm, rel=1e-4)
    args = pr.Args()
    assert (args.bc_learning_rate, args.bc_max_grad_norm, args.learning_rate) == (1e-4, None, 3e-4)
