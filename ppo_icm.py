"""PPO with ICM (the intrinsic curiosity module) on procedurally generated MiniGrid, under RIDE's
conditions, as the thesis compares them (Table 4.3).

Thesis: A. Andres, "Intrinsic motivation for sample efficiency in RL" (2023), Sec. 2.3.1 and ch. 4
(Sec. 4.1; Eq. 4.2); ICM as in Pathak et al. (2017), with ppo_ride.py's embedding (the thesis's, 32
features) and RIDE's models and losses.

    r_int_t = ||f(phi(s_t), a_t) - phi(s_{t+1})||_2                                      (Eq. 4.2)
      episodic scaling: ep / sqrt(N_ep(s')) (Eq. 4.4), first * 1[N_ep(s') == 1] (Eq. 4.5's indicator)
    r_t = r_ext_t + beta * r_int_t, beta = 0.05                                         (Eq. 2.25)
    L_phi = 10 ||f(phi(s), a) - phi(s')||_2 + 0.1 CE(g(phi(s), phi(s')), a)       (RIDE's code)

The bonus is the forward model's prediction error in the embedding phi (--im-network: default or
the FC-64 nets of Sec. 4.3.2), which the inverse model keeps from collapsing. A rollout's bonuses
are computed in one batch when it ends; after the PPO update phi and the models take --im-epochs
steps on the whole rollout with their own Adam. One value head, one GAE (Eq. 2.18).
--int-reward-norm divides by sigma(G_int) (Eq. 3.6); off, as the thesis's ch. 4 runs (no ICM run
here measured it; RIDE's are in docs/ride.md).

PPO defaults are ppo_counts.py's. Where this file differs from the thesis and its code (the why in
docs/icm.md, docs/ride.md): c1 (Eq. 2.22) is 0.25, not 0.5; the actor head starts at gain 0.01, not
1; the embedding's input is scaled to [0, 1], with PyTorch's default init; r is not divided by (1 +
beta), as Eq. 2.25. The thesis's ch. 4 runs (benchmarks/grids/) pass --im-thesis-nets --vf-coef 0.5.

Usage:  python ppo_icm.py --env MiniGrid-MultiRoom-N7-S4-v0 --episodic-scaling first
Docs:   docs/icm.md. The appendix: checks, envs, running statistics, checkpoints, signals, logging.
"""

import difflib
import importlib
import json
import math
import os
import pickle
import random
import signal
import sys
import time
from collections import deque
from dataclasses import asdict, dataclass
from typing import Annotated, Literal, Optional

import gymnasium as gym
import minigrid  # noqa: F401  (registers the MiniGrid envs with gymnasium)
import numpy as np
import torch
import torch.nn as nn
import tyro
from minigrid.core.constants import COLOR_TO_IDX, OBJECT_TO_IDX, STATE_TO_IDX
from minigrid.wrappers import ImgObsWrapper


@dataclass
class Args:
    # Intrinsic motivation
    beta: float = 0.05  # intrinsic coefficient beta (Eq. 2.25; thesis ch. 4)
    episodic_scaling: Literal["none", "ep", "first"] = "none"  # ep: / sqrt(N_ep(s')), first: N_ep(s') == 1
    count_key: Literal["view", "grid"] = "view"  # counts keyed on the 7x7x3 view (thesis) or the full grid
    im_network: Literal["default", "lightweight"] = "default"  # the IM encoder: conv (32) or MLP 147-64-64
    im_learning_rate: float = 1e-4  # learning rate of the IM networks' own Adam
    im_max_grad_norm: float = 0.5  # gradient-norm clip of the IM networks
    im_epochs: int = 1  # IM gradient steps per rollout, each on the whole rollout as one batch
    im_thesis_nets: bool = False  # IM nets as the thesis's code: raw codes in, orthogonal init (docs)
    forward_coef: float = 10.0  # weight of the forward model's L2 error in the embedding loss
    inverse_coef: float = 0.1  # weight of the inverse model's cross-entropy in the embedding loss
    int_reward_norm: bool = False  # divide r_int by the running std of the intrinsic return (Eq. 3.6)

    # PPO
    learning_rate: float = 1e-4  # the learning rate of the optimizer
    anneal_lr: bool = False  # if toggled, the learning rate decays linearly to 0
    adam_eps: float = 1e-8  # epsilon of Adam
    gamma: float = 0.99  # the discount factor gamma
    gae_lambda: float = 0.95  # the lambda of the generalized advantage estimation
    num_minibatches: int = 8  # minibatches per epoch (must divide num_envs * num_steps): 8 x 256 frames
    update_epochs: int = 4  # the K epochs to update the policy
    norm_adv: bool = False  # normalise advantages per minibatch (off: the thesis's ch. 4 code; CleanRL: on)
    clip_coef: float = 0.2  # the surrogate clipping coefficient
    clip_vloss: bool = False  # clip the value loss, as OpenAI baselines' ppo2 (not in the PPO paper)
    ent_coef: float = 0.0005  # coefficient of the entropy bonus
    vf_coef: float = 0.25  # c1 of Eq. 2.22 on (V - V_target)^2; thesis 0.5; 0.25 learned faster (docs)
    max_grad_norm: float = 0.5  # the maximum norm for gradient clipping
    target_kl: Optional[float] = None  # the target KL divergence for early stopping of the epochs
    network: Literal["default", "lightweight"] = "default"  # conv trunk + heads, or actor/critic MLPs 64-64
    activation: Literal["relu", "tanh"] = "relu"  # the lightweight MLPs' activation (tanh: RAPID, ch. 5 code)

    # Environment
    env_id: Annotated[str, tyro.conf.arg(aliases=("--env",))] = "MiniGrid-MultiRoom-N7-S4-v0"  # MiniGrid id
    total_timesteps: int = 5_000_000  # frames of the run (the thesis's grids: 2e7 to 5e7)
    num_envs: int = 16  # the number of parallel environments
    num_steps: int = 128  # the number of steps per env in each rollout
    optimal_return: Optional[float] = None  # the optimal 100-episode mean return (default: OPTIMAL_RETURNS)

    # Run management
    exp_name: str = os.path.basename(__file__)[: -len(".py")]  # the experiment's name (part of the run name)
    run_name: Optional[str] = None  # folder under runs/; default {env_id}__{exp_name}__{seed}__{unix time}
    seed: int = 1  # seed of python, numpy and torch; env i is seeded with seed + 10000 * i
    torch_deterministic: bool = True  # if toggled, `torch.backends.cudnn.deterministic=True`
    cuda: bool = True  # if toggled, cuda is used when a GPU is available
    torch_threads: int = 1  # 0: torch's default; 1 keeps two runs or a one-CPU task at full speed
    track: bool = False  # if toggled, the run is tracked with wandb (works with WANDB_MODE=offline)
    wandb_project_name: str = "im-sample-efficiency"  # the wandb project name
    wandb_entity: Optional[str] = None  # the entity (team) of the wandb project
    capture_video: bool = False  # if toggled, env 0 is recorded into runs/{run_name}/videos
    save_model: bool = False  # if toggled, checkpoints every --checkpoint-interval updates and at the end
    checkpoint_interval: int = 50  # updates between two checkpoints (with --save-model)
    resume: Optional[str] = None  # a checkpoint to continue from (the run goes on in its folder)
    eval_episodes: int = 0  # episodes to evaluate the final policy on (0 = no evaluation)
    progress_interval: float = 10.0  # seconds between two progress lines


# [shared:env] -------------------------------------------------------------------------------
# Identical in every MiniGrid script of this repo (tests/test_shared_blocks.py checks it).
def split_autoreset(next_obs, terminated, truncated, infos):
    """gymnasium 1.x SAME_STEP autoreset: the step that ends an episode returns the reset
    observation, and the real last one is infos["final_obs"][i]. Returns (real next obs, per-env
    final info or None, done mask): bonuses and episodic counts use the real s', a truncation is
    bootstrapped from V(real s'), a terminal is not bootstrapped."""
    done = np.logical_or(terminated, truncated)
    real_next_obs = next_obs
    final_infos = [None] * len(done)
    if done.any():
        real_next_obs = next_obs.copy()
        for i in np.flatnonzero(done):
            real_next_obs[i] = infos["final_obs"][i]
            final_infos[i] = _info_of_env(infos["final_info"], i)
    return real_next_obs, final_infos, done


# [/shared:env] ------------------------------------------------------------------------------


# [shared:networks] --------------------------------------------------------------------------
def layer_init(layer, std=np.sqrt(2), bias_const=0.0):
    torch.nn.init.orthogonal_(layer.weight, std)
    torch.nn.init.constant_(layer.bias, bias_const)
    return layer


def conv_embedding(in_channels):
    """3 x [Conv 3x3, stride 2, pad 1, 32 ch, ELU]: a 7x7 view becomes 32 features."""
    layers = []
    for c in (in_channels, 32, 32):
        layers += [layer_init(nn.Conv2d(c, 32, 3, stride=2, padding=1)), nn.ELU()]
    return nn.Sequential(*layers, nn.Flatten())


def mlp(n_in, n_out, std, activation="relu"):
    """The lightweight actor or critic: n_in -> 64 -> 64 -> n_out (thesis Fig. 4.4b); ReLU, or tanh
    as the thesis's ch. 5 code and RAPID's (--activation)."""
    act = nn.ReLU if activation == "relu" else nn.Tanh
    return nn.Sequential(layer_init(nn.Linear(n_in, 64)), act(), layer_init(nn.Linear(64, 64)), act(),
                         layer_init(nn.Linear(64, n_out), std=std))


# [/shared:networks] -------------------------------------------------------------------------


# [shared:agent] -----------------------------------------------------------------------------
# Identical in the scripts whose thesis experiments do not run the NGU beta (ppo_icm, ppo_bebold,
# ppo_rapid_bebold).
class Agent(nn.Module):
    """Actor-critic on the raw 7x7x3 codes (floats, not divided by 255, as the thesis's code).
    default: conv trunk -> Linear 256 -> policy and value heads (Fig. 4.4a); lightweight: separate
    actor and critic MLPs (Fig. 4.4b) under one Adam."""

    def __init__(self, obs_shape, n_actions, network="default", activation="relu"):
        super().__init__()
        self.network = network
        h, w, c = obs_shape
        if network == "default":
            self.trunk = conv_embedding(c)
            with torch.no_grad():
                n_feat = self.trunk(torch.zeros(1, c, h, w)).shape[1]
            self.body = nn.Sequential(layer_init(nn.Linear(n_feat, 256)), nn.ReLU())
            self.actor = layer_init(nn.Linear(256, n_actions), std=0.01)
            self.critic = layer_init(nn.Linear(256, 1), std=1.0)
        else:
            self.actor = mlp(h * w * c, n_actions, std=0.01, activation=activation)
            self.critic = mlp(h * w * c, 1, std=1.0, activation=activation)

    def forward(self, obs):
        """obs: (B, 7, 7, 3) float. Returns (logits, value)."""
        x = self.body(self.trunk(obs.permute(0, 3, 1, 2))) if self.network == "default" else obs.flatten(1)
        return self.actor(x), self.critic(x).squeeze(-1)

    def get_value(self, obs):
        return self.forward(obs)[1]

    def get_action_and_value(self, obs, action=None):
        logits, value = self.forward(obs)
        dist = torch.distributions.Categorical(logits=logits)
        if action is None:
            action = dist.sample()
        return action, dist.log_prob(action), dist.entropy(), value


# [/shared:agent] ----------------------------------------------------------------------------


# [shared:im] --------------------------------------------------------------------------------
# Identical in ppo_rnd.py, ppo_ride.py and ppo_icm.py (tests/test_shared_blocks.py checks it).
class Embedding(nn.Module):
    """The IM networks' state encoder (--im-network, thesis Table 4.5 "lw_im"): default, the conv
    embedding 3 x [Conv 3x3 s2 p1, 32 ch, ELU] -> 32 features; lightweight, MLP 147 -> 64 -> 64
    (ReLU). scale_input divides the codes by each channel's largest value (object 10, colour 5,
    state 2) and the networks keep PyTorch's default init, so phi stays small (docs/ride.md, docs/rnd.md).
    --im-thesis-nets passes scale_input=False and orthogonal=True (the thesis's code); RND's input
    standardisation (Eq. 3.7) passes scale_input=False too."""

    def __init__(self, obs_shape, im_network="default", scale_input=True, orthogonal=False):
        super().__init__()
        h, w, c = obs_shape
        top = [max(OBJECT_TO_IDX.values()), max(COLOR_TO_IDX.values()), max(STATE_TO_IDX.values())]
        scale = top if scale_input and c == 3 else [1.0] * c
        self.register_buffer("scale", torch.tensor(scale, dtype=torch.float32))
        self.conv = im_network == "default"
        if self.conv:
            layers = []
            for c_in in (c, 32, 32):
                layers += [nn.Conv2d(c_in, 32, 3, stride=2, padding=1), nn.ELU()]
            self.net = nn.Sequential(*layers, nn.Flatten())
            with torch.no_grad():
                self.out_features = self.net(torch.zeros(1, c, h, w)).shape[1]
        else:
            self.net = nn.Sequential(nn.Flatten(), nn.Linear(h * w * c, 64), nn.ReLU(),
                                     nn.Linear(64, 64), nn.ReLU())
            self.out_features = 64
        if orthogonal:  # the thesis's code: orthogonal, gain sqrt(2), zero biases
            for layer in self.net:
                if isinstance(layer, (nn.Conv2d, nn.Linear)):
                    layer_init(layer)

    def forward(self, obs):
        obs = obs / self.scale
        return self.net(obs.permute(0, 3, 1, 2) if self.conv else obs)


class EpisodicScale:
    """The --episodic-scaling factor of a bonus on s' (Sec. 4.2.2) from per-env episodic counts:
    none 1, ep 1/sqrt(N_ep(s')) (Eq. 4.4), first 1[N_ep(s') == 1]. N_ep is incremented before
    it is read and cleared when the episode ends; the reset observation is not counted."""

    def __init__(self, num_envs, mode="none"):
        self.mode = mode
        self.episodic = [{} for _ in range(num_envs)]

    def __call__(self, keys, dones):
        factor = np.ones(len(keys), dtype=np.float32)
        if self.mode == "none":
            return factor
        for i, key in enumerate(keys):
            ep = self.episodic[i]
            ep[key] = n_ep = ep.get(key, 0) + 1
            factor[i] = 1.0 / math.sqrt(n_ep) if self.mode == "ep" else float(n_ep == 1)
            if dones[i]:
                ep.clear()
        return factor


def im_step(networks, optimizer, loss, max_grad_norm):
    """One step of IM networks with their optimiser, each one's gradient clipped apart (the thesis's code)."""
    optimizer.zero_grad()
    loss.backward()
    for network in networks:
        nn.utils.clip_grad_norm_(network.parameters(), max_grad_norm)
    optimizer.step()
    return loss.item()


# [/shared:im] -------------------------------------------------------------------------------


# [shared:dynamics] --------------------------------------------------------------------------
# Identical in ppo_ride.py and ppo_icm.py: the thesis compares the two under equal conditions.
class Dynamics(nn.Module):
    """An embedding phi (--im-network) shaped by two models (ICM/RIDE, thesis Figs. 2.9, 4.1): forward
    f(phi(s), onehot a) -> phi(s'), inverse g(phi(s), phi(s')) -> a; hidden layers 256 (default,
    as RIDE) or 64-64 (lightweight: "this dual FC-64 architecture also applies to the embedding
    networks", Sec. 4.3.2; Table 4.4's 12,928 and 12,871 parameters), ReLU."""

    def __init__(self, obs_shape, n_actions, im_network="default", thesis_nets=False):
        super().__init__()
        self.phi = Embedding(obs_shape, im_network, scale_input=not thesis_nets, orthogonal=thesis_nets)
        k = self.phi.out_features
        self.n_actions = n_actions
        self.forward_model = self.mlp(k + n_actions, k, im_network, thesis_nets)
        self.inverse_model = self.mlp(2 * k, n_actions, im_network, thesis_nets)

    @staticmethod
    def mlp(n_in, n_out, im_network, orthogonal=False):
        widths = [n_in, 256, n_out] if im_network == "default" else [n_in, 64, 64, n_out]
        layers = []
        for i, (a, b) in enumerate(zip(widths, widths[1:])):
            last = i == len(widths) - 2
            layer = nn.Linear(a, b)
            layers += [layer_init(layer, std=1.0 if last else np.sqrt(2)) if orthogonal else layer]
            layers += [] if last else [nn.ReLU()]
        return nn.Sequential(*layers)

    def predict(self, phi, actions):
        """The forward model's f(phi(s), a), the predicted phi(s')."""
        onehot = nn.functional.one_hot(actions, self.n_actions).to(phi.dtype)
        return self.forward_model(torch.cat([phi, onehot], dim=1))

    def losses(self, obs, next_obs, actions):
        """The forward model's L2 error ||f(phi(s), a) - phi(s')||_2 per sample, averaged over the
        batch (RIDE's and the thesis's code: its gradient does not fade as the error shrinks, so phi
        stays small), and the inverse cross-entropy. Both flow into phi, as in RIDE's code: the
        inverse loss keeps phi from collapsing."""
        phi, phi_next = self.phi(obs), self.phi(next_obs)
        logits = self.inverse_model(torch.cat([phi, phi_next], dim=1))
        forward_loss = torch.linalg.vector_norm(self.predict(phi, actions) - phi_next, dim=1).mean()
        return forward_loss, nn.functional.cross_entropy(logits, actions)


def dynamics_update(dynamics, optimizer, args, obs, next_obs, actions):
    """One step on forward_coef * forward L2 + inverse_coef * inverse CE (RIDE's 10 and 0.1)."""
    forward_loss, inverse_loss = dynamics.losses(obs, next_obs, actions)
    loss = args.forward_coef * forward_loss + args.inverse_coef * inverse_loss
    networks = [dynamics.phi, dynamics.forward_model, dynamics.inverse_model]
    return {"losses/im_loss": im_step(networks, optimizer, loss, args.im_max_grad_norm),
            "losses/forward_loss": forward_loss.item(), "losses/inverse_loss": inverse_loss.item()}


# [/shared:dynamics] -------------------------------------------------------------------------


# Intrinsic motivation: ICM ----------------------------------------------------------------------
def icm_bonus(dynamics, obs, next_obs, actions):
    """ICM: r_int = ||f(phi(s), a) - phi(s')||_2 (Eq. 4.2), the forward model's prediction error."""
    phi_next = dynamics.phi(next_obs)
    predicted = dynamics.predict(dynamics.phi(obs), actions)
    return torch.linalg.vector_norm(predicted - phi_next, dim=1)


# [shared:ppo] -------------------------------------------------------------------------------
def compute_gae(rewards, values, dones, bootstrap, next_value, gamma, gae_lambda):
    """GAE (Eq. 2.18) over a (T, N) rollout. dones[t]: the episode ended with step t (this dones[t]
    is CleanRL's ppo.py's dones[t + 1]); bootstrap[t]: V(real last obs) where it was a truncation,
    else 0 (a terminal is not bootstrapped; ppo.py bootstraps neither); next_value: V(s_T).
    Returns (advantages, returns), both (T, N) float32."""
    T = rewards.shape[0]
    advantages = np.zeros_like(rewards, dtype=np.float32)
    last = np.zeros(rewards.shape[1], dtype=np.float32)
    for t in reversed(range(T)):
        v_next = next_value if t == T - 1 else values[t + 1]
        not_done = 1.0 - dones[t]
        delta = rewards[t] + gamma * (not_done * v_next + bootstrap[t]) - values[t]
        last = delta + gamma * gae_lambda * not_done * last
        advantages[t] = last
    return advantages, advantages + values


def ppo_update(agent, optimizer, args, b, device):
    """Clipped-surrogate PPO over the flattened batch b (dict of tensors). Returns loss stats."""
    batch_size = b["obs"].shape[0]
    minibatch_size = batch_size // args.num_minibatches
    inds = np.arange(batch_size)
    clipfracs, approx_kls, old_approx_kls = [], [], []
    for _ in range(args.update_epochs):
        np.random.shuffle(inds)
        for start in range(0, batch_size, minibatch_size):
            mb = torch.as_tensor(inds[start:start + minibatch_size], device=device)
            _, newlogprob, entropy, newvalue = agent.get_action_and_value(b["obs"][mb], b["actions"][mb])
            logratio = newlogprob - b["logprobs"][mb]
            ratio = logratio.exp()
            with torch.no_grad():
                old_approx_kls.append((-logratio).mean().item())
                approx_kls.append(((ratio - 1) - logratio).mean().item())
                clipfracs.append(((ratio - 1.0).abs() > args.clip_coef).float().mean().item())
            mb_adv = b["advantages"][mb]
            if args.norm_adv:
                mb_adv = (mb_adv - mb_adv.mean()) / (mb_adv.std() + 1e-8)
            clipped = torch.clamp(ratio, 1 - args.clip_coef, 1 + args.clip_coef)
            pg_loss = torch.max(-mb_adv * ratio, -mb_adv * clipped).mean()
            if args.clip_vloss:
                v_unclipped = (newvalue - b["returns"][mb]) ** 2
                v_clipped = b["values"][mb] + torch.clamp(newvalue - b["values"][mb],
                                                          -args.clip_coef, args.clip_coef)
                v_loss = torch.max(v_unclipped, (v_clipped - b["returns"][mb]) ** 2).mean()
            else:
                v_loss = ((newvalue - b["returns"][mb]) ** 2).mean()
            entropy_loss = entropy.mean()
            loss = pg_loss - args.ent_coef * entropy_loss + v_loss * args.vf_coef
            optimizer.zero_grad()
            loss.backward()
            nn.utils.clip_grad_norm_(agent.parameters(), args.max_grad_norm)
            optimizer.step()
        if args.target_kl is not None and approx_kls[-1] > args.target_kl:
            break
    return {"losses/value_loss": v_loss.item(), "losses/policy_loss": pg_loss.item(),
            "losses/entropy": entropy_loss.item(), "losses/old_approx_kl": float(np.mean(old_approx_kls)),
            "losses/approx_kl": float(np.mean(approx_kls)), "losses/clipfrac": float(np.mean(clipfracs))}


# [/shared:ppo] ------------------------------------------------------------------------------


def train(args):
    run_dir, ckpt = open_run(args)
    device = seeded_device(args)  # seeds python, numpy and torch (as CleanRL's ppo.py)

    envs = make_envs(args, run_dir)  # --num-envs envs in this process; obs: the 7x7x3 view's raw codes
    obs_shape = envs.single_observation_space.shape
    N, T = args.num_envs, args.num_steps
    batch_size = N * T
    n_actions = envs.single_action_space.n
    agent = Agent(obs_shape, n_actions, args.network, activation=args.activation).to(device)
    optimizer = torch.optim.Adam(agent.parameters(), lr=args.learning_rate, eps=args.adam_eps)

    # Intrinsic motivation: ICM's embedding and models, the episodic factor
    dynamics = Dynamics(obs_shape, n_actions, args.im_network, args.im_thesis_nets).to(device)
    im_optimizer = torch.optim.Adam(dynamics.parameters(), lr=args.im_learning_rate)
    return_norm = IntrinsicReturnNorm(N, args.gamma)  # Eq. 3.6, with --int-reward-norm
    episodic = EpisodicScale(N, args.episodic_scaling)

    # Run: logging, checkpoints, signals; with --resume it restores these objects and the RNGs
    run = Run(args, run_dir, ckpt, agent=agent, optimizer=optimizer, dynamics=dynamics,
              im_optimizer=im_optimizer, return_norm=return_norm)
    global_step, update = run.global_step, run.update
    num_updates = args.total_timesteps // batch_size

    # Rollout storage: observations stay uint8 until the update.
    obs_buf = np.zeros((T, N) + obs_shape, dtype=np.uint8)
    actions_buf = np.zeros((T, N), dtype=np.int64)
    logprobs_buf = np.zeros((T, N), dtype=np.float32)
    values_buf = np.zeros((T, N), dtype=np.float32)
    r_ext_buf = np.zeros((T, N), dtype=np.float32)
    next_obs_buf = np.zeros((T, N) + obs_shape, dtype=np.uint8)  # the real s' (final obs at episode ends)
    ep_factor_buf = np.zeros((T, N), dtype=np.float32)  # each bonus's episodic factor (--episodic-scaling)
    dones_buf = np.zeros((T, N), dtype=np.float32)
    trunc_value_buf = np.zeros((T, N), dtype=np.float32)  # V(real last obs) of truncated steps

    # A resumed run starts new episodes (those in flight are not saved) on other levels.
    next_obs, infos = envs.reset(seed=env_seeds(args.seed, N, offset=7919 * update))
    while update < num_updates and not run.stop:
        update += 1
        if args.anneal_lr:
            optimizer.param_groups[0]["lr"] = (1.0 - (update - 1.0) / num_updates) * args.learning_rate
        trunc_value_buf[:] = 0.0

        # Rollout --------------------------------------------------------------------------------
        for step in range(T):
            global_step += N
            obs_buf[step] = next_obs
            with torch.inference_mode():
                logits, value = agent(torch.from_numpy(next_obs).to(device).float())
                dist = torch.distributions.Categorical(logits=logits)
                action = dist.sample()
                logprobs_buf[step] = dist.log_prob(action).cpu().numpy()
            values_buf[step] = value.cpu().numpy()
            actions_buf[step] = action = action.cpu().numpy()

            next_obs, reward, terminated, truncated, infos = envs.step(action)
            real_next_obs, final_infos, done = split_autoreset(next_obs, terminated, truncated, infos)
            next_obs_buf[step] = real_next_obs
            r_ext_buf[step] = reward
            dones_buf[step] = done
            # The episodic factor of the real s' (the last observation where an episode ended)
            ep_factor_buf[step] = episodic(state_keys(args, real_next_obs, final_infos, infos), done)

            trunc_only = np.logical_and(truncated, np.logical_not(terminated))
            if trunc_only.any():
                idx = np.flatnonzero(trunc_only)
                with torch.inference_mode():
                    v = agent.get_value(torch.from_numpy(real_next_obs[idx]).to(device).float())
                trunc_value_buf[step, idx] = v.cpu().numpy()
            run.episodes_ended(final_infos, global_step)

        # Intrinsic reward of the whole rollout -------------------------------------------------
        obs_t = torch.from_numpy(obs_buf.reshape((batch_size,) + obs_shape)).to(device).float()
        next_obs_t = torch.from_numpy(next_obs_buf.reshape((batch_size,) + obs_shape)).to(device).float()
        actions_t = torch.from_numpy(actions_buf.reshape(-1)).to(device)
        # ICM: ||f(phi(s), a) - phi(s')|| of the rollout, by the dynamics as they are before their update
        with torch.inference_mode():
            r_raw = icm_bonus(dynamics, obs_t, next_obs_t, actions_t).cpu().numpy().reshape(T, N)
        r_int_buf = r_raw * ep_factor_buf
        if args.int_reward_norm:
            r_int_buf = return_norm(r_int_buf)
        r_int_buf = r_int_buf.astype(np.float32)

        rewards = r_ext_buf + args.beta * r_int_buf  # Eq. 2.25

        # Advantages ----------------------------------------------------------------------------
        with torch.inference_mode():
            next_value = agent.get_value(torch.from_numpy(next_obs).to(device).float()).cpu().numpy()
        advantages, returns = compute_gae(rewards, values_buf, dones_buf, trunc_value_buf,
                                          next_value, args.gamma, args.gae_lambda)

        # PPO update ----------------------------------------------------------------------------
        b = {
            "obs": obs_t,
            "actions": actions_t,
            "logprobs": torch.from_numpy(logprobs_buf.reshape(-1)).to(device),
            "advantages": torch.from_numpy(advantages.reshape(-1)).to(device),
            "returns": torch.from_numpy(returns.reshape(-1)).to(device),
            "values": torch.from_numpy(values_buf.reshape(-1)).to(device),
        }
        stats = ppo_update(agent, optimizer, args, b, device)
        for _ in range(args.im_epochs):  # phi and the forward and inverse models, on this rollout
            im_stats = dynamics_update(dynamics, im_optimizer, args, obs_t, next_obs_t, actions_t)

        # Logging ------------------------------------------------------------------------------
        run.log(global_step, update, num_updates, {
            "charts/learning_rate": optimizer.param_groups[0]["lr"],
            "charts/intrinsic_reward": float(r_int_buf.mean()),
            "charts/intrinsic_reward_raw": float(r_raw.mean()),
            "charts/extrinsic_reward": float(r_ext_buf.mean()),
            "charts/beta": args.beta,
            **stats,
            **im_stats,
            "losses/explained_variance": explained_variance(values_buf.reshape(-1), returns.reshape(-1)),
        })
    envs.close()

    parameters = network_parameters(agent, embedding=dynamics.phi, inverse=dynamics.inverse_model,
                                    forward=dynamics.forward_model, dynamics=dynamics)
    return run.finish(lambda obs: agent(obs)[0], device, parameters=parameters)


# ===== Appendix (skip on first reading): checks, envs, running statistics, checkpoints, signals, logging
def check_args(args):
    check_common_args(args)
    for name in ("im_learning_rate", "im_max_grad_norm"):
        if not getattr(args, name) > 0:
            raise ConfigError(f"--{name.replace('_', '-')} must be positive, got {getattr(args, name)}")
    if args.im_epochs <= 0:
        raise ConfigError(f"--im-epochs must be positive, got {args.im_epochs}")
    for name in ("forward_coef", "inverse_coef"):
        if getattr(args, name) < 0:
            raise ConfigError(f"--{name.replace('_', '-')} must not be negative, got {getattr(args, name)}")
    if args.count_key != "view" and args.episodic_scaling == "none":  # N_ep is the only count here
        raise ConfigError("--count-key needs --episodic-scaling ep or first (it keys the episodic count)")


# [shared:make_env] --------------------------------------------------------------------------
# Identical in the chapter 4 scripts (ppo_counts, ppo_rnd, ppo_ride, ppo_icm).
def make_env(env_id, idx, args, run_dir):
    def thunk():
        if args.capture_video and idx == 0:
            env = gym.make(env_id, render_mode="rgb_array")
            env = gym.wrappers.RecordVideo(env, os.path.join(run_dir, "videos"), disable_logger=True)
        else:
            env = gym.make(env_id)
        env = ImgObsWrapper(env)  # the 7x7x3 egocentric view as raw integer codes
        if args.count_key == "grid":
            env = FullStateKey(env)
        return gym.wrappers.RecordEpisodeStatistics(env)

    return thunk


def make_envs(args, run_dir, num_envs=None, capture_video=None):
    """gymnasium's SyncVectorEnv in this process, SAME_STEP autoreset (split_autoreset relies on it);
    one process, as it stays fast when the machine is shared (docs/results.md, throughput)."""
    env_args = args if capture_video is None else _replace(args, capture_video=capture_video)
    env_fns = [make_env(args.env_id, i, env_args, run_dir) for i in range(num_envs or args.num_envs)]
    return gym.vector.SyncVectorEnv(env_fns, autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)


def eval_args(args):
    return args  # chapter 4 trains on a new level every episode: evaluation needs no change


# [/shared:make_env] -------------------------------------------------------------------------


# [shared:env_details] -----------------------------------------------------------------------
# Identical in every MiniGrid script of this repo: the env helpers train calls.
def env_seeds(seed, num_envs, offset=0):
    """Env i gets seed + 10000 * i (as the thesis's code); offset moves a resumed run to new levels
    (train passes 7919 x the updates done: a prime, off the 10000 spacing). Evaluation adds
    1,000,000 to the seed, to draw its levels from seeds apart from training's."""
    return [seed + 10000 * i + offset for i in range(num_envs)]


def state_keys(args, real_next_obs, final_infos, infos):
    """The count key of each env's real s': its 7x7x3 view, or with --count-key grid its full grid
    state (from final_info where the episode ended, not the reset state's). Given the reset
    observations and no final infos, the keys of the states the new episodes start from."""
    if args.count_key == "grid":
        return [fi["state_key"] if fi is not None else infos["state_key"][i]
                for i, fi in enumerate(final_infos)]
    return [o.tobytes() for o in real_next_obs]


class FullStateKey(gym.Wrapper):
    """Adds info["state_key"] (--count-key grid): the full grid, the agent's position and
    direction and the carried object, as bytes."""

    def _key(self):
        env = self.env.unwrapped
        carrying = env.carrying.encode() if env.carrying is not None else (0, 0, 0)
        pose = np.array([*env.agent_pos, env.agent_dir, *carrying], np.uint8)
        return env.grid.encode().tobytes() + pose.tobytes()

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        info["state_key"] = self._key()
        return obs, info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        info["state_key"] = self._key()
        return obs, reward, terminated, truncated, info


def _info_of_env(info, i):
    """Env i's entries of a batched (nested) vector-env info dict: those its '_key' masks set."""
    return {k: _info_of_env(v, i) if isinstance(v, dict) else v[i]
            for k, v in info.items() if not k.startswith("_") and info.get("_" + k, np.ones(i + 1, bool))[i]}


# [/shared:env_details] ----------------------------------------------------------------------


# [shared:im_norm] ---------------------------------------------------------------------------
# Identical in ppo_rnd.py, ppo_ride.py and ppo_icm.py: running statistics and Eq. 3.6.
class RunningMeanStd:
    """Running mean and variance over batches (the parallel update of Chan et al.)."""

    def __init__(self, shape=(), epsilon=1e-4):
        self.mean = np.zeros(shape, dtype=np.float64)
        self.var = np.ones(shape, dtype=np.float64)
        self.count = epsilon

    def update(self, x):
        x = np.asarray(x, dtype=np.float64)
        batch_mean, batch_var, batch_count = x.mean(axis=0), x.var(axis=0), x.shape[0]
        delta = batch_mean - self.mean
        total = self.count + batch_count
        self.mean = self.mean + delta * batch_count / total
        m2 = self.var * self.count + batch_var * batch_count + delta ** 2 * self.count * batch_count / total
        self.var = m2 / total
        self.count = total

    def state_dict(self):
        return {"mean": self.mean, "var": self.var, "count": self.count}

    def load_state_dict(self, state):
        self.mean, self.var, self.count = state["mean"], state["var"], state["count"]


class IntrinsicReturnNorm:
    """Eq. 3.6: r_int / sigma(G_int). G_int is the discounted intrinsic return run forward in time
    in each env, G_t = gamma * G_{t-1} + r_t, never reset at episode ends (as OpenAI's RND's reward
    filter; the advantages still stop there); sigma is the running std of every G_t seen so far."""

    def __init__(self, num_envs, gamma):
        self.gamma = gamma
        self.G = np.zeros(num_envs, dtype=np.float64)
        self.rms = RunningMeanStd()

    def __call__(self, r_int):
        """r_int: (T, N), time first. Returns r_int / sqrt(var(G))."""
        G = np.empty(r_int.shape, dtype=np.float64)
        for t in range(r_int.shape[0]):  # forward in time, each env on its own
            self.G = self.gamma * self.G + r_int[t]
            G[t] = self.G
        self.rms.update(G.reshape(-1))
        return r_int / np.sqrt(self.rms.var + 1e-8)

    def state_dict(self):
        return {"G": self.G, "rms": self.rms.state_dict()}

    def load_state_dict(self, state):
        self.G = state["G"]
        self.rms.load_state_dict(state["rms"])


# [/shared:im_norm] --------------------------------------------------------------------------


# [shared:run] -------------------------------------------------------------------------------
# Identical in every MiniGrid script of this repo.
THESIS_MULTIROOM = {  # layouts the thesis uses that minigrid does not register: id -> (rooms, size)
    "MiniGrid-MultiRoom-N7-S4-v0": (7, 4), "MiniGrid-MultiRoom-N10-S4-v0": (10, 4),
    "MiniGrid-MultiRoom-N7-S8-v0": (7, 8), "MiniGrid-MultiRoom-N12-S10-v0": (12, 10),
}
OPTIMAL_RETURNS = {  # median return of an optimal policy over levels (thesis Sec. 4.3.1)
    # KS4R3: this repo's 0.9, as KS3R3 (the thesis gives none; nor for MN12S10: --optimal-return)
    "MiniGrid-MultiRoom-N7-S4-v0": 0.77, "MiniGrid-MultiRoom-N10-S4-v0": 0.76,
    "MiniGrid-MultiRoom-N7-S8-v0": 0.65, "MiniGrid-KeyCorridorS3R3-v0": 0.9,
    "MiniGrid-KeyCorridorS4R3-v0": 0.9, "MiniGrid-ObstructedMaze-2Dlh-v0": 0.95,
}
POSITIVE = ("num_envs", "num_steps", "num_minibatches", "update_epochs", "total_timesteps",
            "checkpoint_interval", "learning_rate", "adam_eps", "progress_interval", "target_kl",
            "optimal_return", "max_grad_norm")  # a clip at 0 would zero every gradient
NOT_NEGATIVE = ("ent_coef", "vf_coef", "clip_coef", "beta", "eval_episodes", "torch_threads")
RUN_OPTIONS = ("total_timesteps", "resume", "run_name", "exp_name", "save_model", "checkpoint_interval",
               "progress_interval", "eval_episodes", "capture_video", "track", "wandb_project_name",
               "wandb_entity", "torch_threads", "cuda", "torch_deterministic")  # what a --resume may change


class ConfigError(Exception):
    """Bad input, reported as one line before any env or network is built."""


def main(argv=None):
    args = tyro.cli(Args, args=argv)
    try:
        check_args(args)
        return train(args)
    except ConfigError as e:
        print(f"{os.path.basename(sys.argv[0])}: error: {e}", file=sys.stderr)
        sys.exit(2)


def check_common_args(args):
    for env_id, (rooms, size) in THESIS_MULTIROOM.items():
        if env_id not in gym.registry:
            gym.register(env_id, entry_point="minigrid.envs:MultiRoomEnv",
                         kwargs={"minNumRooms": rooms, "maxNumRooms": rooms, "maxRoomSize": size})
    if args.env_id not in gym.registry:
        close = difflib.get_close_matches(args.env_id, [i for i in gym.registry if i.startswith("MiniGrid-")])
        hint = f"; did you mean {', '.join(close)}?" if close else ""
        raise ConfigError(f"unknown env id '{args.env_id}'{hint}")
    if not str(gym.registry[args.env_id].entry_point).startswith("minigrid"):
        raise ConfigError(f"'{args.env_id}' is not a MiniGrid env; this script needs the 7x7x3 MiniGrid view")
    rules = (("must be positive", lambda v: v > 0, POSITIVE),
             ("must not be negative", lambda v: v >= 0, NOT_NEGATIVE),
             ("must be in [0, 1]", lambda v: 0.0 <= v <= 1.0, ("gamma", "gae_lambda")))
    for what, ok, names in rules:
        for name in names:  # None: the option is unset
            if getattr(args, name) is not None and not ok(getattr(args, name)):
                raise ConfigError(f"--{name.replace('_', '-')} {what}, got {getattr(args, name)}")
    if args.activation != "relu" and args.network == "default":  # the conv network's activations are fixed
        raise ConfigError("--activation needs --network lightweight (it sets the MLPs' activation)")
    batch_size = args.num_envs * args.num_steps
    if batch_size % args.num_minibatches != 0:
        raise ConfigError(f"num_envs * num_steps = {batch_size} is not divisible by "
                          f"--num-minibatches {args.num_minibatches}")
    if args.total_timesteps < batch_size:
        raise ConfigError(f"--total-timesteps {args.total_timesteps} is smaller than one batch "
                          f"(num_envs * num_steps = {batch_size})")
    if args.resume is not None and not os.path.isfile(args.resume):
        raise ConfigError(f"--resume: no checkpoint file at '{args.resume}'")
    for flag, package in (("capture_video", "moviepy"), ("track", "wandb")):  # RecordVideo needs moviepy
        try:
            if getattr(args, flag):
                importlib.import_module(package)
        except ImportError:
            raise ConfigError(f"--{flag.replace('_', '-')} needs the optional package {package}: "
                              f"pip install {package}") from None


def _replace(args, **changes):
    return type(args)(**{**asdict(args), **changes})


def open_run(args):
    """The run's folder (new, or the checkpoint's with --resume) and the checkpoint (or None)."""
    ckpt = load_checkpoint(args.resume) if args.resume else None
    if ckpt is not None:  # the restored optimizers, buffers and tracker hold the old setup: it must match
        run_options = set(RUN_OPTIONS)  # a checkpoint of an older version may lack a newer one
        if set(ckpt["args"]) - run_options != set(vars(args)) - run_options:
            raise ConfigError(f"--resume: {args.resume} holds other options than this script's (written by "
                              "another script, or another version of this one?)")
        # F, the frame budget, is part of the setup where the lr decay or Eq. 4.7's beta_t reads it
        frames_used = args.anneal_lr or getattr(args, "beta_schedule", None) == "parametric"
        may_change = [o for o in RUN_OPTIONS if not (frames_used and o == "total_timesteps")]
        for key, saved in ckpt["args"].items():
            if key not in may_change and getattr(args, key, saved) != saved:
                raise ConfigError(f"--resume: the checkpoint has {key}={saved!r}, this run "
                                  f"{getattr(args, key)!r} (a resume may change only run-management options)")
        run_dir = os.path.dirname(os.path.abspath(args.resume))
        if os.path.exists(os.path.join(run_dir, "summary.json")):  # a finished run, resumed, runs again
            os.remove(os.path.join(run_dir, "summary.json"))
    else:
        run_name = args.run_name or f"{args.env_id}__{args.exp_name}__{args.seed}__{int(time.time())}"
        run_dir = os.path.join("runs", run_name)
        os.makedirs(run_dir, exist_ok=True)
    with open(os.path.join(run_dir, "config.json"), "w") as f:
        json.dump(vars(args), f, indent=2)
    return run_dir, ckpt


def seeded_device(args):
    """Seeds python, numpy and torch, sets the torch threads, and returns the device."""
    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    torch.backends.cudnn.deterministic = args.torch_deterministic
    if args.torch_threads > 0:
        torch.set_num_threads(args.torch_threads)
    torch.distributions.Distribution.set_default_validate_args(False)  # checks slow these small forwards
    return torch.device("cuda" if torch.cuda.is_available() and args.cuda else "cpu")


class Run:
    """All that the loop hands off: episode returns and frames to the optimal return; metrics.jsonl
    (the same for the same seed on CPU) and timing.jsonl (wall clock); wandb; the progress line;
    checkpoints of `state` (objects with state_dict/load_state_dict, or dicts updated in place) and
    the RNGs, restored on --resume; Ctrl-C/SIGTERM stop after the update; evaluation, summary.json."""

    def __init__(self, args, run_dir, ckpt, **state):
        self.args, self.run_dir, self.state = args, run_dir, state
        optimal = args.optimal_return
        self.tracker = OptimalTracker(OPTIMAL_RETURNS.get(args.env_id) if optimal is None else optimal)
        self.global_step = self.update = 0
        if ckpt is not None:
            for name, obj in state.items():
                obj.load_state_dict(ckpt[name]) if hasattr(obj, "load_state_dict") else obj.update(ckpt[name])
            self.tracker.load_state_dict(ckpt["tracker"])
            self.global_step, self.update = ckpt["global_step"], ckpt["update"]
            # the episodes in flight were not saved, so the first to end now are the short ones
            max_steps = gym.make(args.env_id).unwrapped.max_steps
            self.tracker.hold_until, self.tracker.clean = self.global_step + args.num_envs * max_steps, 0
            random.setstate(ckpt["rng"]["python"])
            np.random.set_state(ckpt["rng"]["numpy"])
            torch.set_rng_state(ckpt["rng"]["torch"])
            if "cuda" in ckpt["rng"] and args.cuda and torch.cuda.is_available():  # a GPU run samples there
                torch.cuda.set_rng_state(ckpt["rng"]["cuda"])
        self.files = {}
        for name in ("metrics", "timing"):
            path = os.path.join(run_dir, name + ".jsonl")
            if ckpt is not None and os.path.exists(path):
                keep_rows_until(path, self.global_step)  # this run logs the updates after it again
            self.files[name] = open(path, "a" if ckpt else "w")
        self.wandb = None
        if args.track:
            import wandb

            name = os.path.basename(run_dir)
            self.wandb = wandb.init(project=args.wandb_project_name, entity=args.wandb_entity,
                                    config=vars(args), name=name, dir=run_dir, resume="allow",
                                    id=name.replace("/", "_")[-128:])
        self.stop, self.last_progress = False, 0.0
        self.old_handlers = {s: signal.signal(s, self._on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
        self.start_step, self.start_time = self.global_step, time.time()
        self.say_optimal()  # again if an earlier launch reached it; after the handlers: run_grid stops on it

    def _on_signal(self, signum, frame):
        if self.stop:  # a second Ctrl-C stops at once
            raise KeyboardInterrupt
        self.stop = True
        print(f"signal {signum}: stopping after this update", flush=True)

    def episodes_ended(self, final_infos, global_step):
        for fi in final_infos:
            if fi is not None and "episode" in fi:
                reached = self.tracker.frames_to_optimal is not None
                self.tracker.add(fi["episode"]["r"], fi["episode"]["l"], global_step)
                if not reached:
                    self.say_optimal()

    def say_optimal(self):
        """The line benchmarks/run_grid.py --stop-at-optimal waits for, once frames to optimal is in."""
        t = self.tracker
        if t.frames_to_optimal is not None:
            print(f"optimal return {t.optimal} reached at step {t.frames_to_optimal:,}", flush=True)

    def sps(self):
        return (self.global_step - self.start_step) / max(time.time() - self.start_time, 1e-9)

    def write(self, metrics, timing):
        for name, row in (("metrics", metrics), ("timing", timing)):
            if not row and name == "timing":  # the evaluation's row has no timing
                continue
            self.files[name].write(json.dumps({"global_step": self.global_step, **row}) + "\n")
            self.files[name].flush()
        if self.wandb is not None:
            self.wandb.log({**metrics, **timing}, step=self.global_step)

    def log(self, global_step, update, num_updates, metrics):
        """One update's metrics, after its number and the episode statistics."""
        self.global_step, self.update, t = global_step, update, self.tracker
        self.write({"update": update, "charts/episodic_return": t.mean_return(),
                    "charts/episodic_length": t.mean_length(), "charts/episodes": t.episodes, **metrics},
                   {"charts/SPS": self.sps(), "time/elapsed_s": time.time() - self.start_time})
        if update == num_updates or time.time() - self.last_progress >= self.args.progress_interval:
            self.last_progress, total = time.time(), self.args.total_timesteps
            print(f"[{100.0 * global_step / total:5.1f}%] step {global_step:,}/{total:,} | "
                  f"{self.sps():,.0f} SPS | return {t.mean_return():.3f}", flush=True)
        if self.args.save_model and (update % self.args.checkpoint_interval == 0 or update == num_updates):
            self.checkpoint()

    def checkpoint(self):
        state = {name: obj.state_dict() if hasattr(obj, "state_dict") else obj
                 for name, obj in self.state.items()}
        rng = {"python": random.getstate(), "numpy": np.random.get_state(), "torch": torch.get_rng_state()}
        if torch.cuda.is_initialized():  # only a run on the GPU: a CPU run must not wake (or need) one
            rng["cuda"] = torch.cuda.get_rng_state()
        save_checkpoint(os.path.join(self.run_dir, "checkpoint.pt"), {
            "args": vars(self.args), "global_step": self.global_step, "update": self.update, **state,
            "tracker": self.tracker.state_dict(), "rng": rng})

    def finish(self, policy, device, **extra):
        """After the loop: a checkpoint if interrupted, evaluation, summary.json. Returns the summary.
        The signal handlers stay until the end: a SIGTERM now (run_grid's, at the optimal return)
        must not kill the run before its summary is written."""
        args = self.args
        # a stop in the last update stops nothing; one before the first still leaves a checkpoint
        stopped = self.stop and self.update < args.total_timesteps // (args.num_envs * args.num_steps)
        saved = args.save_model and self.update > 0 and self.update % args.checkpoint_interval == 0
        if stopped and not saved:
            self.checkpoint()  # an interrupted run can always be resumed
        eval_stats = {}
        if self.args.eval_episodes > 0 and not stopped:
            eval_stats = evaluate(policy, self.args, self.run_dir, device, self.args.eval_episodes)
            self.write(eval_stats, {})
        t = self.tracker
        summary = {
            "run_dir": self.run_dir, "env_id": args.env_id, "seed": args.seed,
            "global_step": self.global_step, "total_timesteps": args.total_timesteps, "updates": self.update,
            "episodes": t.episodes, "interrupted": stopped, "final_episodic_return": t.mean_return(),
            "optimal_return": t.optimal, "frames_to_optimal": t.frames_to_optimal,
            "frames_to_95_optimal": t.frames_to_95, **extra,
            "wall_time_s": time.time() - self.start_time, "SPS": self.sps(), **eval_stats,
        }
        with open(os.path.join(self.run_dir, "summary.json"), "w") as f:
            json.dump(summary, f, indent=2)
        for f in self.files.values():
            f.close()
        if self.wandb is not None:
            self.wandb.summary.update({k: v for k, v in summary.items()
                                       if isinstance(v, (int, float, type(None)))})
            self.wandb.finish()
        for s, h in self.old_handlers.items():
            signal.signal(s, h)
        return summary


class OptimalTracker:
    """Frames to optimal (thesis Tables 4.2, 4.3 and 4.5): the first global step at which the mean extrinsic
    return of the last 100 episodes reaches the optimal return, and 95% of it. Only full windows
    count, so a few lucky early episodes do not. After a resume only a window of episodes that ended
    after hold_until counts: the episodes in flight were lost, and until every env could have played
    out a whole one, only short episodes end."""

    def __init__(self, optimal_return, window=100):
        self.optimal, self.window = optimal_return, window
        self.returns, self.lengths = deque(maxlen=window), deque(maxlen=window)
        self.frames_to_optimal = self.frames_to_95 = None
        self.episodes = self.hold_until = self.clean = 0  # clean: episodes ended after hold_until

    def add(self, ret, length, global_step):
        self.returns.append(float(ret))
        self.lengths.append(int(length))
        self.episodes += 1
        self.clean = self.clean + 1 if global_step > self.hold_until else 0
        if self.optimal is None or self.clean < self.window:
            return
        mean = sum(self.returns) / len(self.returns)
        if self.frames_to_95 is None and mean >= 0.95 * self.optimal:
            self.frames_to_95 = global_step
        if self.frames_to_optimal is None and mean >= self.optimal:
            self.frames_to_optimal = global_step

    def mean_return(self):
        return float(np.mean(self.returns)) if self.returns else float("nan")

    def mean_length(self):
        return float(np.mean(self.lengths)) if self.lengths else float("nan")

    def state_dict(self):
        return dict(vars(self), returns=list(self.returns), lengths=list(self.lengths))

    def load_state_dict(self, state):
        self.__dict__.update(state)
        self.returns = deque(state["returns"], maxlen=self.window)
        self.lengths = deque(state["lengths"], maxlen=self.window)


def evaluate(policy, args, run_dir, device, n_episodes):
    """The final (stochastic) policy, logits = policy(obs), on new levels: each env plays its share
    of n_episodes, so that short (often successful) episodes are not favoured."""
    n = min(args.num_envs, n_episodes)
    share = [n_episodes // n + (i < n_episodes % n) for i in range(n)]
    envs = make_envs(eval_args(args), run_dir, num_envs=n, capture_video=False)
    obs, _ = envs.reset(seed=env_seeds(args.seed + 1_000_000, n))
    returns, lengths = [], []
    while len(returns) < n_episodes:
        with torch.inference_mode():
            logits = policy(torch.as_tensor(obs, device=device).float())
            dist = torch.distributions.Categorical(logits=logits)
        obs, _, terminated, truncated, infos = envs.step(dist.sample().cpu().numpy())
        for i, fi in enumerate(split_autoreset(obs, terminated, truncated, infos)[1]):
            if fi is not None and "episode" in fi and share[i] > 0:
                share[i] -= 1
                returns.append(float(fi["episode"]["r"]))
                lengths.append(int(fi["episode"]["l"]))
    envs.close()
    return {"eval/episodic_return": float(np.mean(returns)), "eval/episodic_length": float(np.mean(lengths)),
            "eval/episodes": len(returns)}


def network_parameters(agent, **modules):
    """Table 4.4's parameter counts: actor and critic (lightweight), actor+critic, then `modules`."""
    counts = {} if agent.network == "default" else {"actor": parameter_count(agent.actor),
                                                    "critic": parameter_count(agent.critic)}
    return {**counts, "actor_critic": parameter_count(agent),
            **{name: parameter_count(m) for name, m in modules.items()}}


def parameter_count(module):
    return sum(p.numel() for p in module.parameters())


def explained_variance(y_pred, y_true):
    var_y = np.var(y_true)
    return float("nan") if var_y == 0 else float(1 - np.var(y_true - y_pred) / var_y)


def keep_rows_until(path, global_step):
    """Drops a log's rows after the checkpoint's step (a killed run may have logged past its last
    checkpoint, its last line perhaps half written) and the evaluation's (a finished run's)."""
    kept = []
    with open(path) as f:
        for line in f:
            try:
                row = json.loads(line)
                step = row["global_step"]
            except (ValueError, TypeError, KeyError):  # a half-written line
                break
            if step > global_step:
                break
            if any(k.startswith("eval/") for k in row):  # the resumed run evaluates again
                continue
            kept.append(line if line.endswith("\n") else line + "\n")
    with open(path, "w") as f:
        f.writelines(kept)


def save_checkpoint(path, state):
    """Atomic (a crash never leaves half a file). Numpy arrays are stored as tensors, so the file
    loads with torch.load(weights_only=True): no pickled code, a shared checkpoint runs nothing."""
    torch.save(_to_safe(state), path + ".tmp")
    os.replace(path + ".tmp", path)


def load_checkpoint(path):
    with open(path, "rb") as f:
        if f.read(4) != b"PK\x03\x04":  # the zip file torch.save writes
            raise ConfigError(f"--resume: {path} is not a checkpoint (not a file torch.save wrote)")
    try:  # map_location: a GPU run's checkpoint loads on a CPU-only machine too
        return _from_safe(torch.load(path, map_location="cpu", weights_only=True))
    except pickle.UnpicklingError:
        raise ConfigError(f"--resume: {path} holds more than tensors, numbers, strings, lists and dicts "
                          "(written by an older version of this script?), so it is not loaded") from None
    except RuntimeError as e:
        reason = str(e).splitlines()[0]
        raise ConfigError(f"--resume: {path} is not a checkpoint, or a damaged one ({reason})") from None


def _to_safe(x):
    if isinstance(x, np.ndarray):
        return {"__ndarray__": torch.from_numpy(np.ascontiguousarray(x))}
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, dict):
        return type(x)((k, _to_safe(v)) for k, v in x.items())
    return type(x)(_to_safe(v) for v in x) if isinstance(x, (list, tuple)) else x


def _from_safe(x):
    if isinstance(x, dict) and set(x) == {"__ndarray__"}:
        return x["__ndarray__"].numpy()
    if isinstance(x, dict):
        return type(x)((k, _from_safe(v)) for k, v in x.items())
    return type(x)(_from_safe(v) for v in x) if isinstance(x, (list, tuple)) else x


# [/shared:run] ------------------------------------------------------------------------------


if __name__ == "__main__":
    main()
