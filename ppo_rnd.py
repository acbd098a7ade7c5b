"""PPO with Random Network Distillation (RND) intrinsic motivation on procedurally generated MiniGrid.

Thesis: A. Andres, "Intrinsic motivation for sample efficiency in RL" (2023), Sec. 2.3.1 and ch. 4
(Sec. 4.1), with ch. 3's Eqs. 3.6 and 3.7 (Sec. 3.4.3); RND as in Burda et al. (2018).

    r_int_t = (1/D) sum_d (f_hat(x_{t+1})_d - f(x_{t+1})_d)^2  (D features)          RND
      x = clip((s - mu) / sigma, -5, 5)  (Eq. 3.7, --rnd-obs-norm; mu, sigma from random play,
          then every rollout's s')
      episodic scaling: ep / sqrt(N_ep(s')) (Eq. 4.4), first * 1[N_ep(s') == 1] (Eq. 4.5's indicator), then
      / sigma(G_int), G_t = gamma G_{t-1} + r_int_t per env, never reset  (Eq. 3.6, --int-reward-norm)
    r_t = r_ext_t + beta_t * r_int_t, beta = 0.05, schedules as ppo_counts.py    (Eq. 2.25, Sec. 4.2.1)

f is a fixed random network, f_hat a predictor of the same architecture (--im-network, Table 4.5)
trained to match it, so the error is large on unfamiliar states. The bonuses of a rollout are
computed in one batch when it ends; after the PPO update the predictor takes --im-epochs steps on
the whole rollout with its own Adam. One value head, one GAE (Eq. 2.18).

PPO defaults are ppo_counts.py's. Where this file differs from the thesis and its code (the why in
docs/rnd.md):
- c1 (Eq. 2.22) 0.25, not 0.5 (``--vf-coef 0.5``), the actor head's init, ngu's input and H, as ppo_counts.py;
- Eqs. 3.7 and 3.6 are on by default; its ch. 4 runs use raw bonuses;
- the target and predictor keep PyTorch's default init (``--im-thesis-nets``: orthogonal, as that code).
The bonus is the mean squared error over the D features, as that code (the thesis's text, RIDE
and NovelD write an L2 norm). The thesis's ch. 4 runs (benchmarks/grids/) pass --no-rnd-obs-norm
--no-int-reward-norm --im-thesis-nets --vf-coef 0.5.

Usage:  python ppo_rnd.py --env MiniGrid-MultiRoom-N7-S4-v0 --episodic-scaling first
Docs:   docs/rnd.md. The appendix: checks, envs, the beta schedules, running statistics, checkpoints, logging.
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
    beta: float = 0.05  # intrinsic coefficient beta (Eq. 2.25; thesis ch. 4); the K of Eq. 4.7
    beta_schedule: Literal["static", "parametric", "adaptive", "ngu"] = "static"  # Sec. 4.2.1
    beta_decay_smoothness: float = 0.5  # B of Eq. 4.7
    adaptive_window: int = 0  # rollouts in the adaptive average (0: all, 'ad'; 1000: 'ad1000')
    episodic_scaling: Literal["none", "ep", "first"] = "none"  # ep: / sqrt(N_ep(s')), first: N_ep(s') == 1
    count_key: Literal["view", "grid"] = "view"  # counts keyed on the 7x7x3 view (thesis) or the full grid
    divide_by_one_plus_beta: bool = False  # r = (r_ext + beta r_int) / (1 + beta), as the thesis's code
    im_network: Literal["default", "lightweight"] = "default"  # the IM encoder: conv (32) or MLP 147-64-64
    im_learning_rate: float = 1e-4  # learning rate of the IM networks' own Adam
    im_max_grad_norm: float = 0.5  # gradient-norm clip of the IM networks
    im_epochs: int = 1  # IM gradient steps per rollout, each on the whole rollout as one batch
    im_thesis_nets: bool = False  # IM nets as the thesis's code: orthogonal init (raw codes without Eq. 3.7)
    rnd_obs_norm: bool = True  # standardise RND's input by running mean/std, clipped to [-5, 5] (Eq. 3.7)
    obs_norm_init_steps: int = 128  # random steps per env that initialise those statistics (0: none)
    int_reward_norm: bool = True  # divide r_int by the running std of the intrinsic return (Eq. 3.6)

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
    total_timesteps: int = 5_000_000  # frames of the run; F of Eq. 4.7 (the thesis's grids: 2e7 to 5e7)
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


# [shared:agent_ngu] -------------------------------------------------------------------------
# Identical in the scripts whose thesis experiments run the NGU beta (ppo_counts, ppo_rnd, ppo_ride).
class Agent(nn.Module):
    """Actor-critic on the raw 7x7x3 codes (floats, not divided by 255, as the thesis's code).
    default: conv trunk -> Linear 256 -> policy and value heads (Fig. 4.4a); lightweight: separate
    actor and critic MLPs (Fig. 4.4b) under one Adam. extra_inputs: the NGU beta, appended."""

    def __init__(self, obs_shape, n_actions, network="default", extra_inputs=0, activation="relu"):
        super().__init__()
        self.network = network
        h, w, c = obs_shape
        if network == "default":
            self.trunk = conv_embedding(c)
            with torch.no_grad():
                n_feat = self.trunk(torch.zeros(1, c, h, w)).shape[1]
            self.body = nn.Sequential(layer_init(nn.Linear(n_feat + extra_inputs, 256)), nn.ReLU())
            self.actor = layer_init(nn.Linear(256, n_actions), std=0.01)
            self.critic = layer_init(nn.Linear(256, 1), std=1.0)
        else:
            self.actor = mlp(h * w * c + extra_inputs, n_actions, std=0.01, activation=activation)
            self.critic = mlp(h * w * c + extra_inputs, 1, std=1.0, activation=activation)

    def forward(self, obs, extra=None):
        """obs: (B, 7, 7, 3) float; extra: (B, k) or None. Returns (logits, value)."""
        x = self.trunk(obs.permute(0, 3, 1, 2)) if self.network == "default" else obs.flatten(1)
        if extra is not None:
            x = torch.cat([x, extra], dim=1)
        if self.network == "default":
            x = self.body(x)
        return self.actor(x), self.critic(x).squeeze(-1)

    def get_value(self, obs, extra=None):
        return self.forward(obs, extra)[1]

    def get_action_and_value(self, obs, extra=None, action=None):
        logits, value = self.forward(obs, extra)
        dist = torch.distributions.Categorical(logits=logits)
        if action is None:
            action = dist.sample()
        return action, dist.log_prob(action), dist.entropy(), value


# [/shared:agent_ngu] ------------------------------------------------------------------------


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


# Intrinsic motivation: RND ----------------------------------------------------------------------
class RND(nn.Module):
    """r_int(s') = mean_k (f_hat(x')_k - f(x')_k)^2: f a fixed random target, f_hat a predictor of
    the same architecture (--im-network) trained to match it on visited states. With --rnd-obs-norm
    x' is s' standardised by running statistics and clipped to [-5, 5] (Eq. 3.7)."""

    def __init__(self, obs_shape, im_network, obs_norm, thesis_nets=False):
        super().__init__()
        scale = not (thesis_nets or obs_norm)  # Eq. 3.7 standardises the input; the thesis's nets take it raw
        self.target = Embedding(obs_shape, im_network, scale_input=scale, orthogonal=thesis_nets)
        self.predictor = Embedding(obs_shape, im_network, scale_input=scale, orthogonal=thesis_nets)
        for p in self.target.parameters():
            p.requires_grad_(False)
        self.obs_norm, self.obs_rms = obs_norm, RunningMeanStd(obs_shape)

    def forward(self, next_obs):
        """The bonus of each s', which is also the predictor's loss (train takes its mean)."""
        x = next_obs
        if self.obs_norm:  # Eq. 3.7
            mean = torch.as_tensor(self.obs_rms.mean, dtype=x.dtype, device=x.device)
            std = torch.as_tensor(np.sqrt(self.obs_rms.var + 1e-8), dtype=x.dtype, device=x.device)
            x = ((x - mean) / std).clamp(-5.0, 5.0)
        return ((self.predictor(x) - self.target(x)) ** 2).mean(dim=1)


# [shared:ppo_ngu] ---------------------------------------------------------------------------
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
            extra = b["extra"][mb] if b["extra"] is not None else None
            _, newlogprob, entropy, newvalue = agent.get_action_and_value(b["obs"][mb], extra,
                                                                          b["actions"][mb])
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


# [/shared:ppo_ngu] --------------------------------------------------------------------------


def train(args):
    run_dir, ckpt = open_run(args)
    device = seeded_device(args)  # seeds python, numpy and torch (as CleanRL's ppo.py)

    envs = make_envs(args, run_dir)  # --num-envs envs in this process; obs: the 7x7x3 view's raw codes
    obs_shape = envs.single_observation_space.shape
    N, T = args.num_envs, args.num_steps
    batch_size = N * T
    ngu = args.beta_schedule == "ngu"
    n_actions = envs.single_action_space.n
    agent = Agent(obs_shape, n_actions, args.network, extra_inputs=1 if ngu else 0,
                  activation=args.activation).to(device)
    optimizer = torch.optim.Adam(agent.parameters(), lr=args.learning_rate, eps=args.adam_eps)

    # Intrinsic motivation: RND, its episodic factor, and beta
    rnd = RND(obs_shape, args.im_network, args.rnd_obs_norm, args.im_thesis_nets).to(device)
    rnd_optimizer = torch.optim.Adam(rnd.predictor.parameters(), lr=args.im_learning_rate)
    return_norm = IntrinsicReturnNorm(N, args.gamma)  # Eq. 3.6, with --int-reward-norm
    episodic = EpisodicScale(N, args.episodic_scaling)
    adaptive = AdaptiveBeta(args.beta, N, args.adaptive_window)  # used by --beta-schedule adaptive
    env_betas = ngu_betas(args.beta, N, args.beta_decay_smoothness) if ngu else None
    # NGU: env i's fixed beta_i (the last env's 0); the network sees beta_i / beta, in [0, 1]
    ngu_input = torch.as_tensor(env_betas / max(args.beta, 1e-12), device=device)[:, None] if ngu else None

    # Run: logging, checkpoints, signals; with --resume it restores these objects and the RNGs
    run = Run(args, run_dir, ckpt, agent=agent, optimizer=optimizer, rnd=rnd, rnd_optimizer=rnd_optimizer,
              obs_rms=rnd.obs_rms, return_norm=return_norm, adaptive=adaptive)  # obs_rms: not a module
    if ckpt is None and args.rnd_obs_norm and args.obs_norm_init_steps > 0:
        init_obs_stats(rnd.obs_rms, args, run_dir)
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
        step0 = global_step  # frames before this rollout: the parametric beta's t
        trunc_value_buf[:] = 0.0

        # Rollout --------------------------------------------------------------------------------
        for step in range(T):
            global_step += N
            obs_buf[step] = next_obs
            with torch.inference_mode():
                logits, value = agent(torch.from_numpy(next_obs).to(device).float(), ngu_input)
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
                    v = agent.get_value(torch.from_numpy(real_next_obs[idx]).to(device).float(),
                                        ngu_input[idx] if ngu else None)
                trunc_value_buf[step, idx] = v.cpu().numpy()
            # NGU exploits with its beta = 0 env (the last): the return and frames to optimal are its alone
            run.episodes_ended(final_infos[-1:] if ngu else final_infos, global_step)

        # Intrinsic reward of the whole rollout -------------------------------------------------
        next_obs_t = torch.from_numpy(next_obs_buf.reshape((batch_size,) + obs_shape)).to(device).float()
        # RND: the bonus of each real s' of the rollout, by the predictor as it is before its update
        with torch.inference_mode():
            # Eq. 3.7's statistics take in the rollout first, so that its bonus and the predictor's
            # update below see the same x' (CleanRL's ppo_rnd_envpool scores before it updates them)
            if args.rnd_obs_norm:
                rnd.obs_rms.update(next_obs_t.cpu().numpy())
            r_raw = rnd(next_obs_t).cpu().numpy().reshape(T, N)
        r_int_buf = r_raw * ep_factor_buf
        if args.int_reward_norm:
            r_int_buf = return_norm(r_int_buf)
        r_int_buf = r_int_buf.astype(np.float32)

        # Intrinsic coefficient beta and combined reward ---------------------------------------
        # beta_t per (step, env): static, parametric (Eq. 4.7, in frames), adaptive (Eqs. 4.8, 4.9, from
        # this rollout's per-env intrinsic sums) or NGU's fixed betas; r = r_ext + beta r_int (Eq. 2.25)
        beta = rollout_beta(args, adaptive, env_betas, r_int_buf, step0)
        rewards = combine_rewards(r_ext_buf, r_int_buf, beta, args.divide_by_one_plus_beta)

        # Advantages ----------------------------------------------------------------------------
        with torch.inference_mode():
            next_value = agent.get_value(torch.from_numpy(next_obs).to(device).float(), ngu_input)
        next_value = next_value.cpu().numpy()
        advantages, returns = compute_gae(rewards, values_buf, dones_buf, trunc_value_buf,
                                          next_value, args.gamma, args.gae_lambda)

        # PPO update ----------------------------------------------------------------------------
        b = {
            "obs": torch.from_numpy(obs_buf.reshape((batch_size,) + obs_shape)).to(device).float(),
            "actions": torch.from_numpy(actions_buf.reshape(-1)).to(device),
            "logprobs": torch.from_numpy(logprobs_buf.reshape(-1)).to(device),
            "advantages": torch.from_numpy(advantages.reshape(-1)).to(device),
            "returns": torch.from_numpy(returns.reshape(-1)).to(device),
            "values": torch.from_numpy(values_buf.reshape(-1)).to(device),
            "extra": ngu_input.repeat(T, 1) if ngu else None,
        }
        stats = ppo_update(agent, optimizer, args, b, device)
        for _ in range(args.im_epochs):  # RND: the predictor learns the target on this rollout's s'
            rnd_loss = rnd(next_obs_t).mean()  # the bonus is the predictor's error: its mean is the loss
            im_stats = {"losses/rnd_loss": im_step([rnd.predictor], rnd_optimizer, rnd_loss,
                                                   args.im_max_grad_norm)}

        # Logging ------------------------------------------------------------------------------
        run.log(global_step, update, num_updates, {
            "charts/learning_rate": optimizer.param_groups[0]["lr"],
            "charts/intrinsic_reward": float(r_int_buf.mean()),
            "charts/intrinsic_reward_raw": float(r_raw.mean()),
            "charts/extrinsic_reward": float(r_ext_buf.mean()),
            "charts/beta": float(beta.mean()),
            **stats,
            **im_stats,
            "losses/explained_variance": explained_variance(values_buf.reshape(-1), returns.reshape(-1)),
        })
    envs.close()

    def policy(obs):  # evaluation plays the exploitative NGU beta, 0
        return agent(obs, torch.zeros(obs.shape[0], 1, device=device) if ngu else None)[0]

    return run.finish(policy, device, parameters=network_parameters(agent, embedding=rnd.predictor, rnd=rnd))


# ===== Appendix (skip on first reading): checks, envs, beta schedules, running stats, checkpoints, logging
def check_args(args):
    check_common_args(args)
    check_beta_args(args)
    for name in ("im_learning_rate", "im_max_grad_norm"):
        if not getattr(args, name) > 0:
            raise ConfigError(f"--{name.replace('_', '-')} must be positive, got {getattr(args, name)}")
    if args.im_epochs <= 0:
        raise ConfigError(f"--im-epochs must be positive, got {args.im_epochs}")
    if args.obs_norm_init_steps < 0:
        raise ConfigError(f"--obs-norm-init-steps must not be negative, got {args.obs_norm_init_steps}")
    if args.count_key != "view" and args.episodic_scaling == "none":  # N_ep is the only count here
        raise ConfigError("--count-key needs --episodic-scaling ep or first (it keys the episodic count)")
    if args.obs_norm_init_steps != type(args)().obs_norm_init_steps and not args.rnd_obs_norm:
        raise ConfigError("--obs-norm-init-steps needs --rnd-obs-norm (they initialise its statistics)")


def init_obs_stats(obs_rms, args, run_dir):
    """Eq. 3.7's statistics from --obs-norm-init-steps random steps per env, on envs of their own
    (frames not counted in the run's timesteps)."""
    envs = make_envs(eval_args(args), run_dir, capture_video=False)
    envs.reset(seed=env_seeds(args.seed + 2_000_000, args.num_envs))  # apart from training's and evaluation's
    rng = np.random.default_rng(args.seed)
    seen = []
    for _ in range(args.obs_norm_init_steps):
        obs, _, term, trunc, infos = envs.step(rng.integers(envs.single_action_space.n, size=args.num_envs))
        seen.append(split_autoreset(obs, term, trunc, infos)[0])
    envs.close()
    obs_rms.update(np.concatenate(seen).astype(np.float64))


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


# [shared:beta] ------------------------------------------------------------------------------
# Identical in ppo_counts, ppo_rnd and ppo_ride (the scripts of the thesis's Table 4.2): beta_t
# under --beta-schedule (Sec. 4.2.1) and the combined reward r_t (Eq. 2.25).
def check_beta_args(args):
    """The --beta-schedule options: bad values, and those the chosen schedule would silently ignore."""
    if args.beta_decay_smoothness <= 0:
        raise ConfigError(f"--beta-decay-smoothness must be positive, got {args.beta_decay_smoothness}")
    if args.adaptive_window < 0:
        raise ConfigError(f"--adaptive-window must not be negative, got {args.adaptive_window}")
    if args.beta_schedule == "ngu" and args.num_envs < 2:
        raise ConfigError("--beta-schedule ngu needs at least 2 envs (one per beta)")
    default, schedule = type(args)(), args.beta_schedule
    if args.adaptive_window != default.adaptive_window and schedule != "adaptive":
        raise ConfigError("--adaptive-window needs --beta-schedule adaptive (no other schedule reads it)")
    if args.beta_decay_smoothness != default.beta_decay_smoothness and schedule in ("static", "adaptive"):
        raise ConfigError("--beta-decay-smoothness needs --beta-schedule parametric or ngu (Eq. 4.7's B)")


def rollout_beta(args, adaptive, env_betas, r_int, step0):
    """beta_t of every (step, env) of a (T, N) rollout under --beta-schedule."""
    T, N = r_int.shape
    if args.beta_schedule == "static":
        return np.full((T, N), args.beta, dtype=np.float32)
    if args.beta_schedule == "parametric":  # at the frames taken before each step
        b = parametric_beta(step0 + N * np.arange(T), args.total_timesteps, args.beta, args.beta / 100.0,
                            args.beta_decay_smoothness)
        return np.repeat(b[:, None], N, axis=1).astype(np.float32)
    if args.beta_schedule == "adaptive":  # G: each env's intrinsic sum over this rollout
        return np.repeat(adaptive(r_int.sum(axis=0))[None, :], T, axis=0)
    return np.repeat(env_betas[None, :], T, axis=0)


def combine_rewards(r_ext, r_int, beta, divide_by_one_plus_beta=False):
    """Eq. 2.25, r = r_ext + beta r_int; optionally divided by (1 + beta) as the thesis's code."""
    r = r_ext + beta * r_int
    return r / (1.0 + beta) if divide_by_one_plus_beta else r


def parametric_beta(t, F, K, A, B):
    """Eq. 4.7, A + (K - A) / (1 + exp(-16 B (1 - t / F)))^20: a decay from A + (K - A) / (1 +
    e^(-16 B))^20 at t = 0 (0.99 K for B = 0.5) to about A at t = F; B sets how smooth it is."""
    return A + (K - A) / (1.0 + np.exp(-16.0 * B * (1.0 - np.asarray(t, dtype=np.float64) / F))) ** 20


def ngu_betas(beta, num_envs, smoothness):
    """One fixed beta per env, env i's at t = i + 1 on the Eq. 4.7 curve with F = num_envs (as the
    thesis's code); the last env gets 0."""
    betas = parametric_beta(np.arange(1, num_envs + 1), num_envs, beta, beta / 100.0, smoothness)
    betas[-1] = 0.0
    return betas.astype(np.float32)


class AdaptiveBeta:
    """Eq. 4.8 (window 0: whole history) and Eq. 4.9 (window w: last w rollouts), per env."""

    def __init__(self, beta, num_envs, window=0):
        self.beta = beta
        self.window = window
        self.history = [deque(maxlen=window or None) for _ in range(num_envs)]

    def __call__(self, G):
        """G: (num_envs,) intrinsic return of the current rollout. Returns beta per env."""
        out = np.empty(len(G), dtype=np.float32)
        for i, g in enumerate(G):
            self.history[i].append(float(g))
            H = sum(self.history[i]) / len(self.history[i])
            out[i] = self.beta * (min(g / H, 1.0) if H > 0 else 1.0)
        return out

    def state_dict(self):
        return {"window": self.window, "history": [list(h) for h in self.history]}

    def load_state_dict(self, state):
        self.history = [deque(h, maxlen=self.window or None) for h in state["history"]]


# [/shared:beta] -----------------------------------------------------------------------------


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
