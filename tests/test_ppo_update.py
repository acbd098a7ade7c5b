"""The MiniGrid PPO update, both copies (the [shared:ppo_ngu] block of ppo_counts, ppo_rnd and ppo_ride,
and the [shared:ppo] block of ppo_icm, ppo_bebold and ppo_rapid_bebold), checked by hand on a tiny batch: the clipped surrogate, the entropy bonus's sign, the value loss and its
clipped form, per-minibatch advantage normalisation, the target-KL stop and gradient clipping.

The batch's old log-probs are set so that the first step's ratios are chosen numbers; an SGD
with lr 0 records the gradient of every step, which must equal the gradient of the loss
written out here (Eq. 2.21-2.23: L = L_clip - c2 H + c1 L_V)."""
import numpy as np
import pytest
import torch

import ppo_bebold as pb
import ppo_counts as pc

B = 8
RATIOS = torch.tensor([0.5, 0.9, 1.0, 1.1, 1.5, 2.0, 0.7, 1.3])
ADV = torch.tensor([1.0, -1.0, 0.5, 2.0, 1.0, -0.5, -2.0, 0.3])


class RecordingSGD(torch.optim.SGD):
    def __init__(self, params, lr=0.0):
        super().__init__(params, lr=lr)
        self.grads = []

    def step(self, closure=None):
        self.grads.append([p.grad.clone() for g in self.param_groups for p in g["params"]])
        return super().step(closure)


@pytest.fixture(params=[pc, pb], ids=["ppo_ngu", "ppo"])
def m(request):
    """The script whose block is checked: ppo_counts for [shared:ppo_ngu], ppo_bebold for [shared:ppo]."""
    return request.param


def setup(m, seed=0, **kw):
    torch.manual_seed(seed)
    agent = m.Agent((7, 7, 3), 3, "lightweight")
    obs = torch.randint(0, 6, (B, 7, 7, 3)).float()
    actions = torch.randint(0, 3, (B,))
    with torch.no_grad():
        logits, v = agent(obs)
        logp = torch.log_softmax(logits, -1).gather(1, actions[:, None])[:, 0]
    b = {"obs": obs, "actions": actions, "logprobs": logp - torch.log(RATIOS), "advantages": ADV.clone(),
         "returns": v + torch.linspace(-1.0, 1.0, B), "values": v + torch.linspace(0.5, -0.5, B), "extra": None}
    defaults = dict(update_epochs=1, num_minibatches=1, norm_adv=False, clip_coef=0.2, clip_vloss=False,
                    ent_coef=0.0, vf_coef=0.5, max_grad_norm=1e9, target_kl=None)
    args = m.Args(**{**defaults, **kw})
    return agent, b, args


def loss_by_hand(agent, b, args, rows=slice(None)):
    logits, v = agent(b["obs"][rows])
    logp_all = torch.log_softmax(logits, -1)
    logp = logp_all.gather(1, b["actions"][rows][:, None])[:, 0]
    ratio = torch.exp(logp - b["logprobs"][rows])
    A = b["advantages"][rows]
    if args.norm_adv:
        A = (A - A.mean()) / (A.std() + 1e-8)
    c = args.clip_coef
    pg = torch.maximum(-A * ratio, -A * torch.clamp(ratio, 1 - c, 1 + c)).mean()
    R, V_old = b["returns"][rows], b["values"][rows]
    if args.clip_vloss:
        v_clipped = V_old + torch.clamp(v - V_old, -c, c)
        v_loss = torch.maximum((v - R) ** 2, (v_clipped - R) ** 2).mean()
    else:
        v_loss = ((v - R) ** 2).mean()  # Eq. 2.22: c1 (V - V_target)^2, no extra 1/2
    entropy = -(logp_all.exp() * logp_all).sum(-1).mean()
    return pg - args.ent_coef * entropy + args.vf_coef * v_loss, pg, v_loss, entropy


def grads_of(agent, loss):
    agent.zero_grad()
    loss.backward()
    return [p.grad.clone() if p.grad is not None else torch.zeros_like(p) for p in agent.parameters()]


def assert_same_grads(got, expected):
    for g, e in zip(got, expected):
        assert torch.allclose(g, e, atol=1e-6, rtol=1e-4)


@pytest.mark.parametrize("clip_coef", [0.2, 0.6])
def test_clipped_surrogate_and_its_statistics(m, clip_coef):
    agent, b, args = setup(m, clip_coef=clip_coef)
    opt = RecordingSGD(agent.parameters())
    stats = m.ppo_update(agent, opt, args, b, "cpu")
    r, A = RATIOS, ADV
    pg = torch.maximum(-A * r, -A * torch.clamp(r, 1 - clip_coef, 1 + clip_coef)).mean()
    assert stats["losses/policy_loss"] == pytest.approx(pg.item(), abs=1e-5)
    assert stats["losses/clipfrac"] == pytest.approx(((r - 1).abs() > clip_coef).float().mean().item())
    assert stats["losses/approx_kl"] == pytest.approx(((r - 1) - r.log()).mean().item(), abs=1e-5)
    assert stats["losses/old_approx_kl"] == pytest.approx((-r.log()).mean().item(), abs=1e-5)
    assert len(opt.grads) == 1
    assert_same_grads(opt.grads[0], grads_of(agent, loss_by_hand(agent, b, args)[0]))


@pytest.mark.parametrize("clip_vloss", [False, True])
def test_value_loss_and_its_clipped_form(m, clip_vloss):
    # clip 0.25, not 0.3: RATIOS holds 0.7 and 1.3, where the surrogate's clip would sit on the
    # boundary and the last bit of exp() (other on AVX2 and AVX512 kernels) decide its gradient
    agent, b, args = setup(m, clip_vloss=clip_vloss, clip_coef=0.25)
    opt = RecordingSGD(agent.parameters())
    stats = m.ppo_update(agent, opt, args, b, "cpu")
    with torch.no_grad():
        _, v = agent(b["obs"])
    R, V_old = b["returns"], b["values"]
    unclipped = (v - R) ** 2
    if clip_vloss:  # V_old is 0.5 ... -0.5 off V: the clip binds on the rows more than 0.25 away
        expected = torch.maximum(unclipped, (V_old + torch.clamp(v - V_old, -0.25, 0.25) - R) ** 2).mean()
        assert expected > unclipped.mean() + 1e-3
    else:
        expected = unclipped.mean()
    assert stats["losses/value_loss"] == pytest.approx(expected.item(), rel=1e-5)
    assert_same_grads(opt.grads[0], grads_of(agent, loss_by_hand(agent, b, args)[0]))


def test_the_entropy_bonus_is_subtracted_from_the_loss(m):
    agent, b, args = setup(m, ent_coef=0.5, vf_coef=0.0)
    b["advantages"] = torch.zeros(B)  # no policy-gradient signal: only the entropy term moves the actor
    opt = RecordingSGD(agent.parameters())
    stats = m.ppo_update(agent, opt, args, b, "cpu")
    _, _, _, entropy = loss_by_hand(agent, b, args)
    assert stats["losses/entropy"] == pytest.approx(entropy.item(), rel=1e-5)
    assert_same_grads(opt.grads[0], grads_of(agent, -0.5 * entropy))
    # and a small step along it raises the entropy of a policy that is far from uniform
    with torch.no_grad():
        agent.actor[-1].weight.mul_(300.0)
    before = loss_by_hand(agent, b, args)[3].item()
    assert before < 0.9 * np.log(3)
    m.ppo_update(agent, torch.optim.SGD(agent.parameters(), lr=1e-3), args, b, "cpu")
    assert loss_by_hand(agent, b, args)[3].item() > before


def test_advantages_are_normalised_per_minibatch(m):
    agent, b, args = setup(m, norm_adv=True, num_minibatches=2)
    opt = RecordingSGD(agent.parameters())
    np.random.seed(3)
    m.ppo_update(agent, opt, args, b, "cpu")
    np.random.seed(3)  # the update's own shuffle, replayed
    inds = np.arange(B)
    np.random.shuffle(inds)
    assert len(opt.grads) == 2
    for k in range(2):
        rows = torch.as_tensor(inds[4 * k:4 * k + 4])
        assert_same_grads(opt.grads[k], grads_of(agent, loss_by_hand(agent, b, args, rows)[0]))
    # without normalisation the same minibatch gives another gradient
    args.norm_adv = False
    other = grads_of(agent, loss_by_hand(agent, b, args, torch.as_tensor(inds[:4]))[0])
    assert not all(torch.allclose(g, o, atol=1e-6) for g, o in zip(opt.grads[0], other))


@pytest.mark.parametrize("target_kl, steps", [(None, 3 * 2), (1e-3, 2), (10.0, 3 * 2)])
def test_target_kl_stops_the_epochs_after_the_one_that_overshot(m, target_kl, steps):
    agent, b, args = setup(m, update_epochs=3, num_minibatches=2, target_kl=target_kl)
    opt = RecordingSGD(agent.parameters())
    m.ppo_update(agent, opt, args, b, "cpu")  # the ratios above give an approx KL of ~0.06
    assert len(opt.grads) == steps


def test_gradients_are_clipped_to_max_grad_norm_over_the_whole_agent(m):
    agent, b, args = setup(m, max_grad_norm=1e-3)
    opt = RecordingSGD(agent.parameters())
    m.ppo_update(agent, opt, args, b, "cpu")
    full = grads_of(agent, loss_by_hand(agent, b, args)[0])
    full_norm = torch.sqrt(sum((g ** 2).sum() for g in full))
    got_norm = torch.sqrt(sum((g ** 2).sum() for g in opt.grads[0]))
    assert full_norm > 1e-2 and got_norm == pytest.approx(1e-3, rel=1e-3)
    for g, f in zip(opt.grads[0], full):  # the same direction, scaled down
        assert torch.allclose(g, f * (1e-3 / full_norm), atol=1e-9, rtol=1e-3)
