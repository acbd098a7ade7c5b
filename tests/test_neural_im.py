"""The neural IM modules of ppo_rnd.py, ppo_ride.py and ppo_icm.py against hand computations."""
import math

import numpy as np
import pytest
import torch
import torch.nn as nn

import ppo_icm as picm
import ppo_ride as pride
import ppo_rnd as prnd

OBS_SHAPE = (7, 7, 3)


class Linear147(nn.Module):
    """A tiny fixed network: flatten, then y = W x with W given."""

    def __init__(self, weight):
        super().__init__()
        self.lin = nn.Linear(147, len(weight), bias=False)
        with torch.no_grad():
            self.lin.weight.copy_(torch.tensor(weight, dtype=torch.float32))

    def forward(self, obs):
        return self.lin(obs.flatten(1))


def one_hot_obs(*positions, value=1.0):
    """(B, 7, 7, 3) observations that are 0 except `value` at the given flat index."""
    obs = torch.zeros(len(positions), *OBS_SHAPE)
    for b, p in enumerate(positions):
        obs.view(len(positions), -1)[b, p] = value
    return obs


def args_for(module, **kw):
    return module.Args(env_id="MiniGrid-Empty-5x5-v0", num_envs=2, **kw)


# RND --------------------------------------------------------------------------------------------
def test_rnd_bonus_is_the_mean_squared_error_over_features():
    rnd = prnd.RND(OBS_SHAPE, "lightweight", obs_norm=False)
    w_target = np.zeros((2, 147)); w_target[0, 0] = 1.0; w_target[1, 1] = 2.0
    w_pred = np.zeros((2, 147)); w_pred[0, 0] = 3.0
    rnd.target, rnd.predictor = Linear147(w_target), Linear147(w_pred)
    obs = one_hot_obs(0, 1)  # s'_1 lights input 0, s'_2 lights input 1
    obs[1] *= 3.0
    # s'_1: target (1, 0), predictor (3, 0) -> ((3 - 1)^2 + 0) / 2 = 2
    # s'_2: target (0, 6), predictor (0, 0) -> (0 + 6^2) / 2 = 18
    assert rnd(obs).tolist() == pytest.approx([2.0, 18.0])


class Recorder(nn.Module):
    """Stands in for RND's networks: keeps what it is given, outputs 0."""

    def __init__(self, seen):
        super().__init__()
        self.seen = seen

    def forward(self, x):
        self.seen.append(x.clone())
        return torch.zeros(x.shape[0], 1)


def test_rnd_observation_normalisation_standardises_and_clips():
    rnd = prnd.RND(OBS_SHAPE, "default", obs_norm=True)
    batch = np.zeros((4,) + OBS_SHAPE)
    batch[:, 0, 0, 0] = [1.0, 3.0, 5.0, 7.0]  # mean 4, var 5
    batch[0, 0, 0, 1] = 100.0  # one outlier: mean 25, var 1875
    rnd.obs_rms.update(batch)
    assert rnd.obs_rms.mean[0, 0, 0] == pytest.approx(4.0, rel=1e-4)
    assert rnd.obs_rms.var[0, 0, 0] == pytest.approx(5.0, rel=1e-4)
    x = torch.zeros(1, *OBS_SHAPE)
    x[0, 0, 0, 0] = 9.0
    x[0, 0, 0, 1] = 1e6
    seen = []
    rnd.target, rnd.predictor = Recorder(seen), Recorder(seen)
    rnd(x)
    out = seen[0]
    assert torch.equal(seen[0], seen[1])  # both networks see the same standardised input
    assert out[0, 0, 0, 0].item() == pytest.approx((9.0 - 4.0) / math.sqrt(5.0), rel=1e-3)
    assert out[0, 0, 0, 1].item() == 5.0  # clipped (Eq. 3.7)
    assert out.min().item() >= -5.0


def test_running_mean_std_merges_batches_like_one_big_batch():
    rms = prnd.RunningMeanStd(epsilon=1e-12)  # the prior (mean 0, var 1) weighs nothing
    data = np.array([1.0, 2.0, 4.0, 8.0, 16.0, 32.0])
    rms.update(data[:2])
    rms.update(data[2:])
    assert rms.mean == pytest.approx(data.mean()) and rms.var == pytest.approx(data.var())


def test_intrinsic_return_normaliser_runs_forward_in_time_per_env():
    norm = prnd.IntrinsicReturnNorm(num_envs=2, gamma=0.5)
    r = np.array([[1.0, 0.0],    # t = 0: env 0, env 1
                  [0.0, 2.0],    # t = 1
                  [4.0, 0.0]])   # t = 2
    out = norm(r)
    # env 0: G = 1, 0.5, 4.25; env 1: G = 0, 2, 1
    G = np.array([1.0, 0.5, 4.25, 0.0, 2.0, 1.0])
    assert norm.G.tolist() == pytest.approx([4.25, 1.0])
    assert out == pytest.approx(r / math.sqrt(G.var()), rel=1e-3)
    # Had the filter run over envs instead of time (CleanRL #360), env 0's G would be 1, 0, ...
    wrong = np.array([1.0, 0.5 * 1.0 + 0.0, 0.0, 2.0, 4.0, 2.0])
    assert not np.allclose(out, r / math.sqrt(wrong.var()), rtol=1e-2)


def test_intrinsic_return_normaliser_carries_over_rollouts():
    norm = prnd.IntrinsicReturnNorm(num_envs=1, gamma=0.9)
    norm(np.array([[1.0]]))
    norm(np.array([[0.0]]))
    assert norm.G.tolist() == pytest.approx([0.9])  # not reset between rollouts


def test_rnd_predictor_learns_and_target_stays_fixed():
    torch.manual_seed(0)
    rnd = prnd.RND(OBS_SHAPE, "default", obs_norm=False)
    optimizer = torch.optim.Adam(rnd.predictor.parameters(), lr=1e-3)
    target_before = [p.clone() for p in rnd.target.parameters()]
    obs = torch.randint(0, 10, (64,) + OBS_SHAPE).float()
    # the loop's update: one step of the predictor on the rollout's mean error
    losses = [prnd.im_step([rnd.predictor], optimizer, rnd(obs).mean(), 0.5) for _ in range(201)]
    assert losses[-1] < 0.2 * losses[0]
    assert all(torch.equal(a, b) for a, b in zip(target_before, rnd.target.parameters()))
    assert not any(p.requires_grad for p in rnd.target.parameters())


# RIDE / ICM -------------------------------------------------------------------------------------
def tiny_dynamics(module):
    """The embedding replaced by phi(o) = (o_0, o_1) and the forward model by a fixed linear map."""
    dynamics = module.Dynamics(OBS_SHAPE, 3, "lightweight")
    w_phi = np.zeros((2, 147)); w_phi[0, 0] = 1.0; w_phi[1, 1] = 1.0
    dynamics.phi = Linear147(w_phi)
    fwd = nn.Linear(2 + 3, 2, bias=False)
    with torch.no_grad():  # f(phi, a) = phi + (a == 2) * (1, 1)
        fwd.weight.copy_(torch.tensor([[1, 0, 0, 0, 1], [0, 1, 0, 0, 1]], dtype=torch.float32))
    dynamics.forward_model = fwd
    return dynamics


def test_ride_bonus_is_the_embedding_distance():
    dynamics = tiny_dynamics(pride)
    obs = torch.zeros(2, *OBS_SHAPE)
    nxt = torch.zeros(2, *OBS_SHAPE)
    nxt.view(2, -1)[0, 0], nxt.view(2, -1)[0, 1] = 3.0, 4.0  # phi moves by (3, 4)
    got = pride.ride_bonus(dynamics, obs, nxt, torch.tensor([0, 1]))
    assert got.tolist() == pytest.approx([5.0, 0.0])


def test_ride_bonus_is_divided_by_sqrt_of_the_episodic_count():
    scale = pride.EpisodicScale(1, "ep")
    factors = [scale([k], [d])[0] for k, d in [(b"x", False), (b"x", False), (b"y", False), (b"x", True), (b"x", False)]]
    assert factors == pytest.approx([1, 1 / math.sqrt(2), 1, 1 / math.sqrt(3), 1])
    # that the loop multiplies the bonus of s' by this factor: tests/test_loop_wiring.py


def test_first_scaling_and_no_scaling():
    first = pride.EpisodicScale(2, "first")
    assert first([b"a", b"a"], [False, False]).tolist() == [1.0, 1.0]  # per-env tables
    assert first([b"a", b"b"], [False, False]).tolist() == [0.0, 1.0]
    assert pride.EpisodicScale(2, "none")([b"a", b"a"], [False, False]).tolist() == [1.0, 1.0]


def test_icm_bonus_is_the_forward_prediction_error():
    dynamics = tiny_dynamics(picm)
    obs = torch.zeros(2, *OBS_SHAPE)
    nxt = torch.zeros(2, *OBS_SHAPE)
    nxt.view(2, -1)[:, 0] = 1.0  # phi(s') = (1, 0) for both
    # a = 2: f = (0, 0) + (1, 1) = (1, 1) -> error (0, 1) -> 1; a = 0: f = (0, 0) -> error 1
    nxt.view(2, -1)[1, 1] = 2.0  # second: phi(s') = (1, 2), f = (0, 0) -> sqrt(5)
    got = picm.icm_bonus(dynamics, obs, nxt, torch.tensor([2, 0]))
    assert got.tolist() == pytest.approx([1.0, math.sqrt(5.0)])


@pytest.mark.parametrize("module", [pride, picm])
def test_forward_and_inverse_losses_by_hand(module):
    """RIDE's losses (and ICM's, the same under the thesis's equal conditions): the forward model's
    L2 error per sample averaged over the batch, the inverse model's cross-entropy, weighted 10, 0.1."""
    dynamics = tiny_dynamics(module)
    obs = torch.zeros(2, *OBS_SHAPE)
    nxt = torch.zeros(2, *OBS_SHAPE)
    nxt.view(2, -1)[0, :2] = torch.tensor([3.0, 4.0])
    nxt.view(2, -1)[1, :2] = torch.tensor([1.0, 2.0])
    acts = torch.tensor([2, 0])
    # f(phi(s), a) = (1, 1) and (0, 0): errors (2, 3) and (1, 2), L2 norms sqrt(13) and sqrt(5)
    forward = (math.sqrt(13) + math.sqrt(5)) / 2
    inv = nn.Linear(4, 3, bias=False)  # g(phi, phi') = (0, phi'_0, phi'_1): logits (0, 3, 4) and (0, 1, 2)
    with torch.no_grad():
        inv.weight.copy_(torch.tensor([[0.0, 0, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]))
    dynamics.inverse_model = inv
    # cross-entropy of a = 2 under (0, 3, 4) and of a = 0 under (0, 1, 2)
    inverse = (math.log(1 + math.e ** 3 + math.e ** 4) - 4 + math.log(1 + math.e + math.e ** 2)) / 2
    f_loss, i_loss = dynamics.losses(obs, nxt, acts)
    assert f_loss.item() == pytest.approx(forward) and i_loss.item() == pytest.approx(inverse, rel=1e-5)
    args = module.Args()
    assert (args.forward_coef, args.inverse_coef) == (10.0, 0.1)
    optimizer = torch.optim.Adam(dynamics.parameters(), lr=1e-4)
    stats = module.dynamics_update(dynamics, optimizer, args, obs, nxt, acts)  # the losses before the step
    assert stats["losses/forward_loss"] == pytest.approx(forward)
    assert stats["losses/im_loss"] == pytest.approx(10.0 * forward + 0.1 * inverse, rel=1e-5)


@pytest.mark.parametrize("module", [pride, picm])
def test_each_im_network_has_its_gradient_clipped_on_its_own(module, monkeypatch):
    """The thesis's code clips phi, the forward and the inverse model each to 0.5; one clip over the
    three would shrink every network's step whenever the others' gradients are large."""
    torch.manual_seed(0)
    dynamics = module.Dynamics(OBS_SHAPE, 7, "lightweight")
    obs = torch.randint(0, 10, (32,) + OBS_SHAPE).float()
    nxt = torch.randint(0, 10, (32,) + OBS_SHAPE).float()
    acts = torch.randint(0, 7, (32,))
    parts = {"phi": dynamics.phi, "forward": dynamics.forward_model, "inverse": dynamics.inverse_model}
    seen = {}

    def step():  # what the optimiser is handed: each part's gradient norm
        seen.update({k: float(nn.utils.get_total_norm([p.grad for p in m.parameters()])) for k, m in parts.items()})

    optimizer = torch.optim.SGD(dynamics.parameters(), lr=0.0)
    monkeypatch.setattr(optimizer, "step", step)
    args = module.Args()
    module.dynamics_update(dynamics, optimizer, args, obs, nxt, acts)
    dynamics.zero_grad()
    f_loss, i_loss = dynamics.losses(obs, nxt, acts)
    (args.forward_coef * f_loss + args.inverse_coef * i_loss).backward()
    raw = {k: float(nn.utils.get_total_norm([p.grad for p in m.parameters()])) for k, m in parts.items()}
    assert math.sqrt(sum(v * v for v in raw.values())) > args.im_max_grad_norm  # a joint clip would act
    assert min(raw.values()) < args.im_max_grad_norm  # and this part would be shrunk by it
    for k in parts:
        assert seen[k] == pytest.approx(min(raw[k], args.im_max_grad_norm), rel=1e-4), (k, raw, seen)


@pytest.mark.parametrize("module", [pride, picm])
def test_the_im_clip_is_im_max_grad_norm_not_the_agents(module, monkeypatch):
    torch.manual_seed(0)
    dynamics = module.Dynamics(OBS_SHAPE, 7, "lightweight")
    obs, nxt = (torch.randint(0, 10, (32,) + OBS_SHAPE).float() for _ in range(2))
    parts = [dynamics.phi, dynamics.forward_model, dynamics.inverse_model]
    seen = []

    def step():
        seen.extend(float(nn.utils.get_total_norm([p.grad for p in m.parameters()])) for m in parts)

    optimizer = torch.optim.SGD(dynamics.parameters(), lr=0.0)
    monkeypatch.setattr(optimizer, "step", step)
    args = module.Args(im_max_grad_norm=1e-3, max_grad_norm=100.0)
    module.dynamics_update(dynamics, optimizer, args, obs, nxt, torch.randint(0, 7, (32,)))
    assert seen == pytest.approx([1e-3] * 3, rel=1e-3)  # each part at --im-max-grad-norm


@pytest.mark.parametrize("module", [pride, picm])
def test_the_forward_loss_trains_phi_of_s_prime_too(module):
    """The forward model's target phi(s') is not detached (RIDE's and the thesis's code): the loss
    ||f(phi(s), a) - phi(s')|| moves phi through s' as well."""
    dynamics = tiny_dynamics(module)
    dynamics.inverse_model = nn.Linear(4, 3)  # fits phi's 2 features (the lightweight one has more)
    obs = torch.zeros(1, *OBS_SHAPE)  # phi(s) = 0 and f(0, a = 0) = 0: no gradient through s
    nxt = one_hot_obs(0)
    nxt.view(1, -1)[0, 1] = 4.0
    nxt.view(1, -1)[0, 0] = 3.0  # phi(s') = (3, 4): the error's norm is 5
    f_loss, _ = dynamics.losses(obs, nxt, torch.tensor([0]))
    f_loss.backward()
    grad = dynamics.phi.lin.weight.grad  # d||phi(s')|| / dW = (phi(s') / 5) x'^T
    assert grad[0, 0].item() == pytest.approx(9 / 5) and grad[1, 1].item() == pytest.approx(16 / 5)


@pytest.mark.parametrize("im_network", ["default", "lightweight"])
def test_forward_and_inverse_losses_decrease_on_a_fixed_batch(im_network):
    torch.manual_seed(0)
    dynamics = pride.Dynamics(OBS_SHAPE, 7, im_network)
    optimizer = torch.optim.Adam(dynamics.parameters(), lr=1e-3)
    args = pride.Args()
    obs = torch.randint(0, 10, (64,) + OBS_SHAPE).float()
    nxt = torch.randint(0, 10, (64,) + OBS_SHAPE).float()
    acts = torch.randint(0, 7, (64,))
    first = pride.dynamics_update(dynamics, optimizer, args, obs, nxt, acts)
    for _ in range(600):  # the inverse model learns once the forward L2 term has shrunk phi's error
        last = pride.dynamics_update(dynamics, optimizer, args, obs, nxt, acts)
    assert last["losses/forward_loss"] < 0.5 * first["losses/forward_loss"]
    assert last["losses/inverse_loss"] < 0.6 * first["losses/inverse_loss"]
    total = 10.0 * last["losses/forward_loss"] + 0.1 * last["losses/inverse_loss"]
    assert last["losses/im_loss"] == pytest.approx(total, rel=0.2)  # the loss is taken before the step


def test_im_network_choices_have_the_documented_sizes():
    assert pride.Embedding(OBS_SHAPE, "default").out_features == 32
    lw = pride.Embedding(OBS_SHAPE, "lightweight")
    assert lw.out_features == 64 and lw(torch.zeros(2, *OBS_SHAPE)).shape == (2, 64)
    dynamics = pride.Dynamics(OBS_SHAPE, 7)
    assert dynamics.forward_model[0].in_features == 32 + 7 and dynamics.forward_model[0].out_features == 256
    assert dynamics.inverse_model[0].in_features == 64 and dynamics.inverse_model[-1].out_features == 7


def test_embedding_scales_the_view_to_unit_range_and_rnd_standardises_instead():
    e = pride.Embedding(OBS_SHAPE, "lightweight")
    assert e.scale.tolist() == [10.0, 5.0, 2.0]  # minigrid's largest object, colour and state codes
    x = torch.zeros(1, *OBS_SHAPE)
    x[0, :, :, 0], x[0, :, :, 1], x[0, :, :, 2] = 10.0, 5.0, 2.0
    seen = {}
    e.net = nn.Sequential(nn.Flatten())
    e.net.register_forward_pre_hook(lambda m, inp: seen.update(x=inp[0].clone()))
    e(x)
    assert torch.equal(seen["x"], torch.ones(1, *OBS_SHAPE))
    assert prnd.RND(OBS_SHAPE, "default", obs_norm=True).predictor.scale.tolist() == [1.0, 1.0, 1.0]
    assert prnd.RND(OBS_SHAPE, "default", obs_norm=False).target.scale.tolist() == [10.0, 5.0, 2.0]


@pytest.mark.parametrize("module, flags", [
    (prnd, ["--no-rnd-obs-norm", "--no-int-reward-norm"]), (pride, ["--no-int-reward-norm"]), (picm, []),
], ids=["rnd", "ride", "icm"])
def test_im_thesis_nets_are_the_thesis_codes_networks(module, flags, tmp_path, monkeypatch):
    """The ch. 4 grids' setting: the IM networks see the raw 7x7x3 codes (0..10), not codes / max,
    and start from the thesis code's orthogonal weights (test_thesis_im_networks_are_orthogonal)."""
    monkeypatch.chdir(tmp_path)
    built = []
    real = module.Embedding.__init__

    def init(self, obs_shape, im_network="default", scale_input=True, orthogonal=False):
        real(self, obs_shape, im_network, scale_input, orthogonal)
        built.append((self.scale.tolist(), orthogonal))

    monkeypatch.setattr(module.Embedding, "__init__", init)
    argv = ["--env", "MiniGrid-Empty-5x5-v0", "--num-envs", "2", "--num-steps", "16", "--total-timesteps", "32",
            "--num-minibatches", "2", "--progress-interval", "1000"] + flags
    module.main(argv + ["--run-name", "s", "--im-thesis-nets"])
    assert built and all(b == ([1.0, 1.0, 1.0], True) for b in built)
    built.clear()
    module.main(argv + ["--run-name", "t"])  # the default: codes / each channel's max, PyTorch's init
    assert built and all(b == ([10.0, 5.0, 2.0], False) for b in built)


def orthogonal_with_gain(w, gain):
    w = w.detach().reshape(w.shape[0], -1)
    gram = w @ w.T if w.shape[0] <= w.shape[1] else w.T @ w
    return torch.allclose(gram, gain ** 2 * torch.eye(gram.shape[0]), atol=1e-3)


@pytest.mark.parametrize("im_network", ["default", "lightweight"])
def test_thesis_im_networks_are_orthogonal(im_network):
    """The thesis's code: orthogonal init with gain sqrt(2) in the embedding and the hidden layers,
    gain 1 at the forward and inverse models' outputs, zero biases."""
    e = pride.Embedding(OBS_SHAPE, im_network, scale_input=False, orthogonal=True)
    layers = [m for m in e.net if isinstance(m, (nn.Conv2d, nn.Linear))]
    assert layers and all(orthogonal_with_gain(m.weight, math.sqrt(2)) and not m.bias.any() for m in layers)
    assert not any(orthogonal_with_gain(m.weight, math.sqrt(2)) for m in pride.Embedding(OBS_SHAPE, im_network).net
                   if isinstance(m, (nn.Conv2d, nn.Linear)))  # PyTorch's default init otherwise
    d = pride.Dynamics(OBS_SHAPE, 7, im_network, thesis_nets=True)
    for model in (d.forward_model, d.inverse_model):
        linears = [m for m in model if isinstance(m, nn.Linear)]
        assert all(orthogonal_with_gain(m.weight, math.sqrt(2)) for m in linears[:-1])
        assert orthogonal_with_gain(linears[-1].weight, 1.0) and not any(m.bias.any() for m in linears)
    r = prnd.RND(OBS_SHAPE, im_network, obs_norm=False, thesis_nets=True)
    assert r.target.scale.tolist() == [1.0, 1.0, 1.0]
    for net in (r.target.net, r.predictor.net):
        layers = [m for m in net if isinstance(m, (nn.Conv2d, nn.Linear))]
        assert layers and all(orthogonal_with_gain(m.weight, math.sqrt(2)) for m in layers)


@pytest.mark.parametrize("module", [pride, picm])
def test_ride_and_icm_can_normalise_the_bonus_by_the_intrinsic_return(module):
    assert not module.Args().int_reward_norm  # off: the thesis's raw bonus (docs/ride.md)
    r = np.array([[1.0, 2.0], [3.0, 4.0]])
    norm = module.IntrinsicReturnNorm(2, gamma=0.5)
    # G runs forward per env: [1, 2], then [0.5 + 3, 1 + 4]; sigma is the std of all four
    sigma = np.std([1.0, 2.0, 3.5, 5.0])
    assert norm(r) == pytest.approx(r / sigma, rel=1e-4)
    assert norm.state_dict()["G"].tolist() == [3.5, 5.0]


def test_every_parameter_count_of_table_4_4():
    """Thesis Table 4.4 (lightweight / default): the networks the scripts build, counted."""
    n = pride.parameter_count
    assert pride.network_parameters(pride.Agent(OBS_SHAPE, 7, "lightweight")) == {
        "actor": 14_087, "critic": 13_697, "actor_critic": 27_784}
    assert pride.network_parameters(pride.Agent(OBS_SHAPE, 7, "default")) == {"actor_critic": 29_896}
    assert picm.network_parameters(picm.Agent(OBS_SHAPE, 7, "lightweight"))["actor_critic"] == 27_784
    for net, embedding, rnd, inverse, forward, ride in (("lightweight", 13_632, 27_264, 12_871, 12_928, 39_431),
                                                        ("default", 19_392, 38_784, 18_439, 18_464, 56_295)):
        model = prnd.RND(OBS_SHAPE, net, obs_norm=True)
        assert (n(model.predictor), n(model.target), n(model)) == (embedding, embedding, rnd)
        for module in (pride, picm):  # ICM under RIDE's conditions: the same dynamics
            d = module.Dynamics(OBS_SHAPE, 7, net)
            assert (n(d.phi), n(d.inverse_model), n(d.forward_model), n(d)) == (embedding, inverse, forward, ride)


@pytest.mark.parametrize("module, expected", [
    (prnd, {"actor": 14_087, "critic": 13_697, "actor_critic": 27_784, "embedding": 13_632, "rnd": 27_264}),
    (pride, {"actor": 14_087, "critic": 13_697, "actor_critic": 27_784, "embedding": 13_632, "inverse": 12_871,
             "forward": 12_928, "dynamics": 39_431}),
])
def test_summary_records_the_parameters_of_every_network(module, expected, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # Table 4.5's lw_tot: lightweight IM networks and actor-critic
    summary = module.main(["--env", "MiniGrid-Empty-5x5-v0", "--num-envs", "2", "--num-steps", "32",
                           "--total-timesteps", "64", "--num-minibatches", "2", "--network", "lightweight",
                           "--im-network", "lightweight", "--run-name", "p", "--progress-interval", "1000"]
                          + (["--obs-norm-init-steps", "0"] if module is prnd else []))
    assert summary["parameters"] == expected
