"""PPO for two heterogeneous agents with a centralized critic and curiosity on ViZDoom.

Thesis: A. Andres, "Intrinsic motivation for sample efficiency in RL" (2023), ch. 3 (Secs. 3.3, 3.4).
Two agents learn the same modified "My Way Home" map in their own games; the skilled agent has
one more action: crouch + forward (Setups 1, 2: a low corridor) or USE (Setup 3: a door that
opens from one side, on the thesis's extended map).

    A = A_ext + beta * A_int, beta = 1/3, one GAE per stream, not normalised per batch  (Eq. 3.2)
    --critic independent: V_ext(s), V_int(s) per agent (Setup 3: an LSTM(128), Table 3.1, fed a_t)
             centralized: one Q(s, a) over the union of actions, for both agents, and
                          V_x(s) = sum_{a in A_x} pi_x(a|s) Q(s, a)                       (Eq. 3.3)
                          L = mean (Q(s_t, a_t) - Q_hat_t)^2 on each agent's batch in turn (Eq. 3.4)
             uvfa:        centralized, fed the agent id and a_t (the action chosen at s_t), LSTM(128)
                          (Eq. 3.5, Table 3.1)
    curiosity (--curiosity none|independent|centralized, --curiosity-type counts|rnd):
      counts r_int = 1/sqrt(N(key)), key the agent's cell after the step in a 30 x 35 grid, or the
      cell before it and the action (--curiosity-input state-action); rnd mean_d (f(o')_d - f_t(o')_d)^2 on
      the newest frame, standardised and clipped (Eq. 3.7); both divided by sigma(G_int) (Eq. 3.6)
    --tree-filter (Sec. 3.3.2.2): the skilled agent's steps up to its last one that the
      non-skilled agent cannot reproduce do not count in the non-skilled view of shared counts

Presets (--config, Table 3.2): PPO, IC_IC, IC_CC, CC_IC, CC_CC_sh, CC_CC_sh_action and
CC_CC_sh_action_filter (default); a centralized critic is uvfa in Setup 3, centralized in Setups
1, 2; explicit flags override a preset. Frames: 42x42 grayscale, 4 stacked, action repeat 4;
reward 1 at the goal; the episode cap is a truncation (bootstrapped), the goal a terminal.

Usage:  python ppo_hetero_centralized.py   (Setup 3, the thesis's extended map, far fixed start)
Docs:   docs/hetero_centralized.md. The appendix ("# ====="): the game, its maps, the run management.
"""

import json
import math
import os
import pickle
import random
import re
import signal
import struct
import sys
import time
from collections import deque
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Literal, Optional

# run as a script, numpy is not loaded yet: one BLAS thread for the frame resize, which runs beside
# the training thread (GameThread); a second one spins on the core the games need (docs/results.md)
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import gymnasium as gym
import numpy as np
import torch
import torch.nn as nn
import tyro
import vizdoom

PRESETS = {
    # name: (critic, curiosity, curiosity input, tree filter); "central" resolves per setup
    "PPO": ("independent", "none", "state", False),
    "IC_IC": ("independent", "independent", "state", False),
    "IC_CC": ("independent", "centralized", "state", False),
    "CC_IC": ("central", "independent", "state", False),
    "CC_CC_sh": ("central", "centralized", "state", False),
    "CC_CC_sh_action": ("central", "centralized", "state-action", False),
    "CC_CC_sh_action_filter": ("central", "centralized", "state-action", True),
}
AGENTS = ("skilled", "non_skilled")


@dataclass
class Args:
    # Algorithm (Table 3.2's presets, curiosity, beta)
    config: Literal[tuple(PRESETS)] = "CC_CC_sh_action_filter"  # Table 3.2's preset; the flags below override
    critic: Optional[Literal["independent", "centralized", "uvfa"]] = None  # V each, Q (Eq. 3.3), UVFA (3.5)
    curiosity: Optional[Literal["none", "independent", "centralized"]] = None  # none, one per agent, shared
    curiosity_input: Optional[Literal["state", "state-action"]] = None  # key: cell after, or (cell before, a)
    tree_filter: Optional[bool] = None  # skilled steps the non-skilled agent cannot reproduce skip its counts
    # default: rnd in Setups 1, 2 (Sec. 3.4.1) unless the key has the action or the tree filter is on; counts
    curiosity_type: Optional[Literal["counts", "rnd"]] = None
    curiosity_off_after_episodes: Optional[int] = None  # beta = 0 for an agent after its this many episodes
    beta: float = 1.0 / 3.0  # weight of the intrinsic advantage (Eq. 3.2)
    rnd_features: int = 512  # RND output size
    obs_norm_init_steps: int = 50  # random steps per env that initialise the RND input statistics

    # PPO
    total_episodes: int = 6000  # stop when both agents have this many episodes (an episode: N games)
    total_timesteps: Optional[int] = None  # or when both agents have taken this many steps (each)
    num_steps: int = 50  # rollout length per env
    learning_rate: float = 1e-4  # Adam learning rate of actors, critics and RND predictors
    adam_eps: float = 1e-8  # Adam's epsilon (torch's default, as the thesis's code)
    update_epochs: int = 4  # PPO epochs per rollout (one minibatch, as the thesis)
    norm_adv: bool = False  # normalise advantages per agent batch (neither the thesis nor its code does)
    clip_coef: float = 0.2  # the surrogate clipping coefficient
    ent_coef: float = 0.01  # coefficient of the entropy bonus
    max_grad_norm: float = 1.0  # gradient-norm clipping of every network
    gamma: float = 0.99  # discount of both streams
    gae_lambda: float = 0.95  # GAE lambda of both streams

    # Environment
    setup: Literal[1, 2, 3] = 3  # 1, 2: a low corridor to crouch through; 3: the extended map, a one-way door
    spawn: Optional[Literal["dense", "sparse", "very-sparse"]] = None  # default very-sparse (3), dense (1, 2)
    max_episode_steps: Optional[int] = None  # truncation; default 2100 (Setups 1, 2), 2600 (Setup 3)
    num_envs_per_agent: Optional[int] = None  # games per agent at once; default 3 (Setup 3), 1 (Setups 1, 2)
    frame_skip: int = 4  # action repeat
    map_dir: Optional[str] = None  # where the WADs are built; default ~/.cache/ppo_hetero_centralized

    # Run management
    exp_name: str = os.path.basename(__file__)[: -len(".py")]  # the experiment's name (part of the run name)
    run_name: Optional[str] = None  # folder under runs/; default setup{S}_{spawn}__{config}__{seed}__{time}
    seed: int = 1  # seed of python, numpy, torch and the games (game i of agent k: seed + 10000 (k N + i))
    torch_threads: int = 1  # 1 holds up on a shared machine (docs); the critic's, games' threads use core 2
    bf16: bool = False  # conv trunks in bfloat16 autocast (faster on CPUs with AMX)
    critic_thread: bool = True  # the critic learns in a second thread beside the actors (same numbers)
    game_thread: bool = True  # an agent's games step in a thread while the other agent acts (same numbers)
    track: bool = False  # if toggled, the run is tracked with wandb (works with WANDB_MODE=offline)
    wandb_project_name: str = "im-sample-efficiency"  # the wandb project name
    wandb_entity: Optional[str] = None  # the entity (team) of the wandb project
    resume: Optional[str] = None  # a checkpoint to continue from (the run goes on in its folder)
    save_model: bool = False  # if toggled, checkpoints every --checkpoint-interval updates and at the end
    checkpoint_interval: int = 100  # updates between two checkpoints (with --save-model)
    progress_interval: float = 10.0  # seconds between two progress lines
    map_interval: int = 10  # updates between two passes that add to the value-difference map
    capture_video: bool = False  # if toggled, each agent's game 0 is recorded into runs/{run_name}/videos/
    save_images: bool = True  # also save the visitation, value-difference and advantage maps as PNG


# Environment (the game itself, MyWayHome, and its vector envs are in the appendix) ---------------
# The union action table over buttons [MOVE_FORWARD, TURN_RIGHT, TURN_LEFT, CROUCH or USE].
# Actions 0-3 are both agents'; action 4 (crouch + forward, or USE) is the skilled agent's.
ACTIONS = [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 0]]  # forward, right, left, no-op
SPECIAL = {1: [1, 0, 0, 1], 2: [1, 0, 0, 1], 3: [0, 0, 0, 1]}
N_UNION = 5
# Count curiosity's states: the cell of the map an agent is in. The thesis's 30 x 26 bins (Sec. 3.4.2)
# cover the stock map; Setup 3's extended map adds 9 rows to the south: x 160..1120, y -976..128.
MAP_X0, MAP_Y0, CELL = 160.0, -976.0, 32.0
GRID = (30, 35)


def cell_of(x, y):
    """The (column, row) of a position in the 30 x 35 grid of 32 x 32-unit cells."""
    column, row = int((x - MAP_X0) // CELL), int((y - MAP_Y0) // CELL)
    return min(max(column, 0), GRID[0] - 1), min(max(row, 0), GRID[1] - 1)


# Networks --------------------------------------------------------------------------------------
def layer_init(layer, std=np.sqrt(2), bias_const=0.0):
    nn.init.orthogonal_(layer.weight, std)
    nn.init.constant_(layer.bias, bias_const)
    return layer


class ChannelsLast(nn.Module):
    """Speed only: PyTorch's CPU convolutions run forward + backward about 2x faster in channels-last
    memory layout; the results are the same."""

    def forward(self, x):
        return x.contiguous(memory_format=torch.channels_last)


class ConvTrunk(nn.Sequential):
    """Table 3.1: 4 x [Conv 3x3 s2 p1, 32 ch, ELU] on 42x42 -> 32 x 3 x 3, then Dense 256 ELU.
    bf16: the trunk runs under bfloat16 autocast (weights, gradients and everything after the
    trunk stay float32); why: about 2x on the update on CPUs with AMX / AVX512-BF16."""

    def __init__(self, in_channels=4, bf16=False):
        layers = [ChannelsLast()]
        for c_in in (in_channels, 32, 32, 32):
            layers += [layer_init(nn.Conv2d(c_in, 32, 3, stride=2, padding=1)), nn.ELU()]
        super().__init__(*layers, nn.Flatten(), layer_init(nn.Linear(32 * 3 * 3, 256)), nn.ELU())
        self.bf16 = bf16
        self.to(memory_format=torch.channels_last)

    def forward(self, x):
        if not self.bf16:
            return super().forward(x)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            return super().forward(x).float()


class Actor(nn.Module):
    def __init__(self, n_actions, bf16=False):
        super().__init__()
        self.net = nn.Sequential(ConvTrunk(bf16=bf16), layer_init(nn.Linear(256, n_actions), std=0.01))

    def forward(self, obs):
        return self.net(obs)


class Critic(nn.Module):
    """kind independent: (V_ext, V_int) of shape (B, 1) each; centralized / uvfa: Q_ext and Q_int
    over the union of actions, (B, 5) each. recurrent (uvfa; independent in Setup 3, as the
    thesis's code): fed a_t, the action chosen at s_t (one-hot, and the agent id for uvfa), into an
    LSTM(128); it takes sequences (T, N, ...) with the LSTM state of their first step, and gives
    (T, N, 1) or (T, N, 5). Fed a_t, the baseline V(s_t) depends on the action whose advantage it
    measures (an independent one is Q(s_t, a_t)): the thesis's design, kept (docs/hetero_centralized.md)."""

    def __init__(self, kind, bf16=False, recurrent=None):
        super().__init__()
        self.kind = kind
        self.recurrent = kind == "uvfa" if recurrent is None else recurrent
        self.trunk = ConvTrunk(bf16=bf16)
        width = 1 if kind == "independent" else N_UNION
        if self.recurrent:
            self.lstm = nn.LSTM(256 + N_UNION + (2 if kind == "uvfa" else 0), 128)
            for name, param in self.lstm.named_parameters():
                if "bias" in name:
                    nn.init.constant_(param, 0)
                else:
                    nn.init.orthogonal_(param, 1.0)
            self.post = nn.Sequential(layer_init(nn.Linear(128, 256)), nn.ELU())
        self.ext = layer_init(nn.Linear(256, width), std=1.0)
        self.int = layer_init(nn.Linear(256, width), std=1.0)

    def initial_state(self, n):
        return (torch.zeros(1, n, 128), torch.zeros(1, n, 128))

    def forward(self, obs, action=None, agent_id=None, starts=None, state=None, states=None):
        """obs: (B, 4, 42, 42), or (T, N, 4, 42, 42) if recurrent, with action (T, N) a_t in the
        union space, agent_id (int) and starts (T, N), 1 where a new episode begins (the LSTM state
        is cleared there). Returns ext, int and the new state; `states`, a dict, collects the state
        after t for every t followed by an episode start and for the last step."""
        if not self.recurrent:
            h = self.trunk(obs)
            return self.ext(h), self.int(h), None
        T, N = obs.shape[:2]
        h = self.trunk(obs.reshape((T * N,) + obs.shape[2:])).reshape(T, N, -1)
        x = [h, nn.functional.one_hot(action, N_UNION).float()]
        if self.kind == "uvfa":
            x.append(nn.functional.one_hot(torch.full((T, N), agent_id), 2).float())
        x = torch.cat(x, dim=-1)
        # one LSTM call per stretch without an episode start (starts are rare: episodes are long)
        cuts = [0] + [t for t in range(1, T) if bool(starts[t].any())] + [T]
        outs = []
        for a, b in zip(cuts, cuts[1:]):
            keep = (1.0 - starts[a]).view(1, N, 1)
            state = (state[0] * keep, state[1] * keep)
            out, state = self.lstm(x[a:b], state)
            outs.append(out)
            if states is not None:
                states[b - 1] = state
        h = self.post(torch.cat(outs).reshape(T * N, -1))
        return self.ext(h).reshape(T, N, -1), self.int(h).reshape(T, N, -1), state


def state_values(q, probs):
    """Eq. 3.3: V_x(s) = sum over a in A_x of pi_x(a|s) Q(s, a); probs (..., |A_x|), q (..., 5)."""
    return (probs * q[..., :probs.shape[-1]]).sum(-1)


# Curiosity -------------------------------------------------------------------------------------
def count_key(cell_before, action, cell_after, state_action):
    """The counts key: the cell after the step, or (the cell before it, the union action)."""
    return cell_before + (action,) if state_action else cell_after + (0,)


class CountCuriosity:
    """1/sqrt(N(key)) over map cells (x N_UNION actions). views[k] is agent k's table.
    independent: each agent counts only its own steps; centralized: every step counts in both
    views, except that with the tree filter the skilled agent's steps are held back from the
    non-skilled view until its episode ends and dropped up to its last non-reproducible step."""

    def __init__(self, mode, tree_filter, num_envs):
        self.mode, self.tree_filter = mode, tree_filter
        self.views = [np.zeros(GRID + (N_UNION,), np.int64) for _ in AGENTS]
        self.pending = [[] for _ in range(num_envs)]  # skilled env i's held-back keys

    def step(self, agent, env, key, irreproducible=False, done=False):
        """Count one step of `agent` in its env `env` and return its bonus 1/sqrt(N)."""
        self.views[agent][key] += 1
        bonus = 1.0 / math.sqrt(self.views[agent][key])
        if self.mode == "centralized":
            other = 1 - agent
            if self.tree_filter and agent == 0:
                self.pending[env].append(key)
                if irreproducible:  # from the episode start up to here: not reproducible
                    self.pending[env].clear()
                if done:
                    for k in self.pending[env]:
                        self.views[other][k] += 1
                    self.pending[env].clear()
            else:
                self.views[other][key] += 1
        return bonus


class RNDModel(nn.Module):
    """Random network distillation on the newest frame: a fixed random target and a trained
    predictor, both 3 x [Conv 3x3 s2, ELU] -> Linear(features)."""

    def __init__(self, features):
        super().__init__()

        def net():
            return nn.Sequential(nn.Conv2d(1, 32, 3, stride=2, padding=1), nn.ELU(),
                                 nn.Conv2d(32, 32, 3, stride=2, padding=1), nn.ELU(),
                                 nn.Conv2d(32, 32, 3, stride=2, padding=1), nn.ELU(),
                                 nn.Flatten(), nn.Linear(32 * 6 * 6, features))

        self.target, self.predictor = net(), net()
        for p in self.target.parameters():
            p.requires_grad_(False)

    def forward(self, frames):
        return ((self.predictor(frames) - self.target(frames)) ** 2).mean(-1)


class RNDCuriosity:
    """independent: one RND and one input normaliser per agent; centralized: one of each, fed and
    trained with both agents' data (Eq. 3.7 input standardisation, clipped to [-5, 5])."""

    def __init__(self, mode, features, lr):
        n = 2 if mode == "independent" else 1
        self.models = [RNDModel(features) for _ in range(n)]
        self.optimizers = [torch.optim.Adam(m.predictor.parameters(), lr=lr) for m in self.models]
        self.norms = [RunningMeanStd((1, 42, 42)) for _ in range(n)]
        self.index = (lambda agent: agent) if n == 2 else (lambda agent: 0)

    def _input(self, agent, frames):
        norm = self.norms[self.index(agent)]
        x = (frames - norm.mean) / np.sqrt(norm.var + 1e-8)
        return torch.as_tensor(np.clip(x, -5.0, 5.0), dtype=torch.float32)

    def observe(self, agent, frames):
        self.norms[self.index(agent)].update(frames)

    def bonus(self, agent, frames):
        with torch.no_grad():
            return self.models[self.index(agent)](self._input(agent, frames)).numpy()

    def update(self, frames, max_grad_norm):
        """One Adam step per predictor and iteration; frames[k]: agent k's frames of the rollout. The
        centralized predictor learns from both agents' frames together. Returns the losses."""
        losses = []
        for k, model in enumerate(self.models):
            agents = [k] if len(self.models) == 2 else [0, 1]
            loss = model(torch.cat([self._input(a, frames[a]) for a in agents])).mean()
            self.optimizers[k].zero_grad()
            loss.backward()
            nn.utils.clip_grad_norm_(model.predictor.parameters(), max_grad_norm)
            self.optimizers[k].step()
            losses.append(loss.item())
        return losses


# Eq. 3.6: every intrinsic reward over the running std of the intrinsic return -------------------
class IntrinsicReturnNorm:
    """Eq. 3.6: r_int / sigma(G_int), G_t = gamma * G_{t-1} + r_t run forward in time per env, across
    episode ends (as RND's code); sigma is the running std of every G_t seen so far (RunningMeanStd,
    in the appendix)."""

    def __init__(self, num_envs, gamma):
        self.gamma = gamma
        self.G = np.zeros(num_envs, dtype=np.float64)
        self.rms = RunningMeanStd()

    def __call__(self, r_int):
        G = np.empty(r_int.shape, dtype=np.float64)
        for t in range(r_int.shape[0]):
            self.G = self.gamma * self.G + r_int[t]
            G[t] = self.G
        self.rms.update(G.reshape(-1))
        return r_int / np.sqrt(self.rms.var + 1e-8)


# PPO -------------------------------------------------------------------------------------------
def gae(rewards, values, next_values, terminals, ends, gamma, lam):
    """GAE over (T, N) arrays. values[t] = V(s_t); next_values[t] = V(s_{t+1}) of the same
    episode (V(real last obs) where it was truncated; ignored where terminal); ends[t] = 1 where
    the episode ended at t (terminated or truncated), so that the sum stops there."""
    T = rewards.shape[0]
    adv = np.zeros_like(rewards)
    last = np.zeros(rewards.shape[1], dtype=rewards.dtype)
    for t in reversed(range(T)):
        delta = rewards[t] + gamma * next_values[t] * (1.0 - terminals[t]) - values[t]
        last = delta + gamma * lam * (1.0 - ends[t]) * last
        adv[t] = last
    return adv


def critic_values(critic, b, probs, agent_id, state0):
    """V_ext, V_int (T, N) of a rollout's states for agent `agent_id`: the critic's V, or Eq. 3.3
    from its Q and the agent's probs (T, N, |A_x|); if recurrent also the LSTM states (Critic.forward's)."""
    obs = torch.as_tensor(b["obs"])
    T, N = obs.shape[:2]
    if critic.recurrent:
        states = {}
        e, i, _ = critic(obs, torch.as_tensor(b["act"]), agent_id, torch.as_tensor(b["start"]), state0,
                         states=states)
        if critic.kind == "independent":
            return e[..., 0], i[..., 0], states
        return state_values(e, probs), state_values(i, probs), states
    e, i, _ = critic(obs.reshape((T * N,) + obs.shape[2:]))
    if critic.kind == "independent":
        return e[:, 0].reshape(T, N), i[:, 0].reshape(T, N), None
    p = probs.reshape(T * N, -1)
    return state_values(e, p).reshape(T, N), state_values(i, p).reshape(T, N), None


def sample_actions(probs):
    """a ~ pi(.|s) per row of probs (n, |A_x|): what a recurrent critic is fed at a state the
    rollout did not act in (s_T, a truncation's last frame), as the thesis's code."""
    return torch.multinomial(probs, 1)[:, 0]


def single_values(critic, actor, obs, start, agent_id, state):
    """V_ext, V_int of single states obs (n, 4, 42, 42) that follow the given LSTM state (cleared
    where start is 1); a recurrent critic is fed an action drawn from pi(.|obs)."""
    probs = torch.softmax(actor(obs), -1)
    if critic.recurrent:
        e, i, _ = critic(obs[None], sample_actions(probs)[None], agent_id, start[None].float(), state)
        e, i = e[0], i[0]
    else:
        e, i, _ = critic(obs)
    if critic.kind == "independent":
        return e[:, 0], i[:, 0]
    return state_values(e, probs), state_values(i, probs)


def rollout_values(critic, actor, b, last_obs, last_start, agent_id):
    """Values of the rollout's states, the values of the states after them (V(real last obs) at
    truncations, V(s_T) after the last step) and the LSTM state that the next rollout starts from."""
    T, N = b["act"].shape
    probs = torch.as_tensor(b["probs"])  # the actor has not changed since the rollout
    v_ext, v_int, states = critic_values(critic, b, probs, agent_id, b["lstm0"])
    next_ext, next_int = torch.zeros(T, N), torch.zeros(T, N)
    next_ext[:-1], next_int[:-1] = v_ext[1:], v_int[1:]
    end_state = states[T - 1] if states else None
    e, i = single_values(critic, actor, torch.as_tensor(last_obs), torch.as_tensor(last_start), agent_id,
                         end_state)
    next_ext[-1], next_int[-1] = e, i
    for (t, n), final in b["final_obs"].items():  # truncated: bootstrap from the real last obs
        state = None
        if states:  # a truncation at t is followed by a start at t + 1, so the state is kept
            state = (states[t][0][:, n:n + 1], states[t][1][:, n:n + 1])
        e, i = single_values(critic, actor, torch.as_tensor(final)[None], torch.zeros(1), agent_id, state)
        next_ext[t, n], next_int[t, n] = e[0], i[0]
    return v_ext.numpy(), v_int.numpy(), next_ext.numpy(), next_int.numpy(), end_state


def actor_update(actor, actor_opt, b, args, agent_id):
    """PPO's clipped surrogate with an entropy bonus on one agent's rollout (one minibatch, as the thesis)."""
    T, N = b["act"].shape
    obs = torch.as_tensor(b["obs"]).reshape(T * N, 4, 42, 42)
    act = torch.as_tensor(b["act"]).reshape(-1)
    old_logp = torch.as_tensor(b["logp"]).reshape(-1)
    adv = torch.as_tensor(b["adv"]).reshape(-1)
    if args.norm_adv:  # why off: in a batch without a success it would blow beta * A_int up to unit scale
        adv = (adv - adv.mean()) / (adv.std() + 1e-8)
    for _ in range(args.update_epochs):
        dist = torch.distributions.Categorical(logits=actor(obs))
        logp = dist.log_prob(act)
        ratio = (logp - old_logp).exp()
        pg_loss = torch.max(-adv * ratio, -adv * ratio.clamp(1 - args.clip_coef, 1 + args.clip_coef)).mean()
        entropy = dist.entropy().mean()
        actor_opt.zero_grad()
        (pg_loss - args.ent_coef * entropy).backward()
        nn.utils.clip_grad_norm_(actor.parameters(), args.max_grad_norm)
        actor_opt.step()
    kl = ((ratio - 1) - (logp - old_logp)).detach().mean().item()  # the approximate KL, as CleanRL's
    n = AGENTS[agent_id]
    return {f"{n}/policy_loss": pg_loss.item(), f"{n}/entropy": entropy.item(), f"{n}/approx_kl": kl}


def critic_update(critic, critic_opt, b, args, agent_id):
    """The critic's MSE on both heads on one agent's rollout, on V (independent) or Q(s_t, a_t) (Eq. 3.4);
    a recurrent critic replays the sequences, fed the actions taken a_t, from the first LSTM state."""
    T, N = b["act"].shape
    act = torch.as_tensor(b["act"]).reshape(-1)
    ret_ext, ret_int = torch.as_tensor(b["ret_ext"]).reshape(-1), torch.as_tensor(b["ret_int"]).reshape(-1)
    for _ in range(args.update_epochs):
        if critic.recurrent:
            e, i, _ = critic(torch.as_tensor(b["obs"]), torch.as_tensor(b["act"]), agent_id,
                             torch.as_tensor(b["start"]), b["lstm0"])
            e, i = e.reshape(T * N, -1), i.reshape(T * N, -1)
        else:
            e, i, _ = critic(torch.as_tensor(b["obs"]).reshape(T * N, 4, 42, 42))
        if critic.kind == "independent":
            pred_ext, pred_int = e[:, 0], i[:, 0]
        else:
            pred_ext, pred_int = e.gather(1, act[:, None])[:, 0], i.gather(1, act[:, None])[:, 0]
        # Eq. 3.4 on each head, the two averaged
        value_loss = 0.5 * (((pred_ext - ret_ext) ** 2).mean() + ((pred_int - ret_int) ** 2).mean())
        critic_opt.zero_grad()
        value_loss.backward()
        nn.utils.clip_grad_norm_(critic.parameters(), args.max_grad_norm)
        critic_opt.step()
    return {f"{AGENTS[agent_id]}/value_loss": value_loss.item()}


# Training ----------------------------------------------------------------------------------------
def train(args):  # args arrive resolved (resolve_args): the preset and the setup fill the None fields
    run_dir = open_run(args)  # seeds python, numpy and torch, sets the threads; runs/{run_name}
    wad = map_path(args)  # the setup's map, built once from the stock my_way_home.wad, then cached
    N, T = args.num_envs_per_agent, args.num_steps
    envs = [make_agent_envs(args, wad, skilled=(k == 0), run_dir=run_dir) for k in range(2)]
    n_actions = [N_UNION, N_UNION - 1]

    actors = [Actor(n, args.bf16) for n in n_actions]
    actor_opts = [torch.optim.Adam(a.parameters(), lr=args.learning_rate, eps=args.adam_eps) for a in actors]
    if args.critic == "independent":
        # Setup 3's independent critics are recurrent and fed a_t, as the thesis's code (and uvfa)
        critics = [Critic("independent", args.bf16, recurrent=args.setup == 3) for _ in AGENTS]
    else:
        critics = [Critic(args.critic, args.bf16)] * 2  # one network that both agents train
    critic_opts = [torch.optim.Adam(c.parameters(), lr=args.learning_rate, eps=args.adam_eps)
                   for c in critics]
    if critics[0] is critics[1]:
        critic_opts[1] = critic_opts[0]
    curious = args.curiosity != "none"
    counts = (CountCuriosity(args.curiosity, args.tree_filter, N)
              if curious and args.curiosity_type == "counts" else None)
    rnd = (RNDCuriosity(args.curiosity, args.rnd_features, args.learning_rate)
           if curious and args.curiosity_type == "rnd" else None)
    int_norm = [IntrinsicReturnNorm(N, args.gamma) for _ in AGENTS]
    if args.curiosity == "centralized":  # one sigma (Eq. 3.6) for both agents' returns, as the thesis's code
        int_norm[1].rms = int_norm[0].rms
    trackers = [AgentTracker(games=N) for _ in AGENTS]  # an episode: an agent's N games (thesis)
    maps = FigureMaps()  # visits, value differences (Fig. 3.1b), advantage dominance (Fig. 3.17)

    saved = {"actors": actors, "critics": critics, "actor_optimizers": actor_opts,
             "critic_optimizers": critic_opts, "int_norm": int_norm, "trackers": trackers,
             "counts": counts, "rnd": rnd, "maps": maps}  # what a checkpoint holds
    global_step = update = 0
    if args.resume:
        global_step, update = restore(load_checkpoint(args.resume), saved)
        for tracker in trackers:  # its games in flight were lost (AgentTracker.add)
            tracker.hold_until = global_step + N * args.max_episode_steps
    run_logger = RunLogger(args, run_dir, update if args.resume else None)
    stop_flag = StopFlag()

    obs, pos, starts = [], [], []
    for k in range(2):
        seeds = [args.seed + 10000 * (k * N + i) for i in range(N)]
        if args.resume:  # the first launch's seeds would replay its games' spawns
            seeds = np.random.SeedSequence([args.seed, update, k]).generate_state(N).tolist()
        o, info = envs[k].reset(seed=seeds)
        obs.append(o)
        pos.append(np.stack([info["x"], info["y"]], axis=1))
        starts.append(np.ones(N, bool))  # the next step is an episode's first
    if rnd is not None and args.obs_norm_init_steps > 0 and not args.resume:  # Eq. 3.7 stats, random play
        for k in range(2):
            envs[k].action_space.seed(args.seed + k)  # so that the same seed gives the same run
            for _ in range(args.obs_norm_init_steps):
                o, _, term, trunc, info = envs[k].step(envs[k].action_space.sample())
                rnd.observe(k, o[:, -1:])
            # + 1: training starts on other games than random play did
            obs[k], info = envs[k].reset(seed=[args.seed + 10000 * (k * N + i) + 1 for i in range(N)])
            pos[k] = np.stack([info["x"], info["y"]], axis=1)
    lstm_state = [critics[k].initial_state(N) if critics[k].recurrent else None for k in range(2)]
    ep_len = [np.zeros(N, np.int64) for _ in AGENTS]
    ep_shortcut = [np.zeros(N, bool) for _ in AGENTS]
    clock = {"start_step": global_step, "start": time.time(), "rollout": 0.0, "learn": 0.0}
    critic_thread = ThreadPoolExecutor(1) if args.critic_thread else None
    games = GameThread(args.game_thread)

    def done_training():
        steps_done = args.total_timesteps is not None and global_step >= args.total_timesteps
        return min(t.episodes for t in trackers) >= args.total_episodes or steps_done

    def record(t, k, action, wait_step):  # waits for agent k's step t, records rewards, counts, ends
        b = buf[k]
        next_obs, reward, term, trunc, infos = wait_step()
        done = term | trunc
        for i in range(N):  # env_info: this step's info (final_info where the game ended)
            x, y = float(env_info(infos, "x", i)), float(env_info(infos, "y", i))
            irreproducible = bool(env_info(infos, "irreproducible", i))  # non-skilled cannot make it
            ep_shortcut[k][i] |= bool(env_info(infos, "shortcut", i))
            before, after = cell_of(*pos[k][i]), cell_of(x, y)
            maps.visits[k][after] += 1
            b["cells"][t, i] = before  # where V(s_t) and A_t go on Figs. 3.1b and 3.17
            if counts is not None:
                key = count_key(before, int(action[i]), after, args.curiosity_input == "state-action")
                b["r_int"][t, i] = counts.step(k, i, key, irreproducible=irreproducible and k == 0,
                                               done=bool(done[i]))
            ep_len[k][i] += 1
            if done[i]:
                trackers[k].add(bool(term[i]), bool(ep_shortcut[k][i]), int(ep_len[k][i]),
                                global_step + t * N)
                ep_len[k][i], ep_shortcut[k][i] = 0, False
                if trunc[i]:
                    b["final_obs"][(t, i)] = infos["final_obs"][i]
                pos[k][i] = (infos["x"][i], infos["y"][i])  # the new episode's start
            else:
                pos[k][i] = (x, y)
        real_next = np.array([infos["final_obs"][i] if done[i] else next_obs[i] for i in range(N)],
                             np.float32)
        b["frames"][t] = real_next[:, -1:]  # RND's input: the newest frame of s' (blank at the goal)
        b["r_ext"][t], b["term"][t], b["end"][t] = reward, term, done
        starts[k] = done
        obs[k] = next_obs

    while not done_training() and not stop_flag.stop:
        update += 1
        buf = []
        for k in range(2):
            buf.append({
                "obs": np.zeros((T, N, 4, 42, 42), np.float32), "act": np.zeros((T, N), np.int64),
                "logp": np.zeros((T, N), np.float32), "probs": np.zeros((T, N, n_actions[k]), np.float32),
                "r_ext": np.zeros((T, N), np.float32), "r_int": np.zeros((T, N), np.float32),
                "term": np.zeros((T, N), np.float32), "end": np.zeros((T, N), np.float32),
                "final_obs": {}, "cells": np.zeros((T, N, 2), np.int64),
                "frames": np.zeros((T, N, 1, 42, 42), np.float32), "start": np.zeros((T, N), np.float32),
            })
            buf[k]["lstm0"] = lstm_state[k]

        # Rollout: both agents step their own games. Speed only: an agent's games step in a thread while
        # the other agent's action is drawn (GameThread); then its step is recorded, in the old order
        tick = time.perf_counter()
        last = None  # the step started last, not yet recorded: (t, k, action, wait_step)
        for t in range(T):
            for k in range(2):
                b = buf[k]
                b["obs"][t], b["start"][t] = obs[k], starts[k]
                with torch.no_grad():
                    dist = torch.distributions.Categorical(logits=actors[k](torch.as_tensor(obs[k])))
                    action = dist.sample()
                b["act"][t], b["logp"][t] = action.numpy(), dist.log_prob(action).numpy()
                b["probs"][t] = dist.probs.numpy()
                wait_step = games.step(envs[k], action.numpy())
                if last is not None:
                    record(*last)
                last = (t, k, action, wait_step)
        record(*last)
        global_step += T * N

        # Intrinsic rewards (Eq. 3.6), values (Eq. 3.3) and advantages (Eq. 3.2) ----------------
        clock["rollout"] += time.perf_counter() - tick
        tick = time.perf_counter()
        logs = {}
        for k in range(2):
            b = buf[k]
            if rnd is not None:
                rnd.observe(k, b["frames"].reshape(T * N, 1, 42, 42))
                b["r_int"] = rnd.bonus(k, b["frames"].reshape(T * N, 1, 42, 42)).reshape(T, N)
            raw = b["r_int"].copy()
            b["r_int"] = int_norm[k](b["r_int"]).astype(np.float32) if curious else b["r_int"] * 0
            beta = args.beta
            if args.curiosity == "none" or (args.curiosity_off_after_episodes is not None
                                            and trackers[k].episodes >= args.curiosity_off_after_episodes):
                beta = 0.0
            b["beta"] = beta
            with torch.no_grad():
                v_ext, v_int, next_ext, next_int, new_state = rollout_values(critics[k], actors[k], b, obs[k],
                                                                             starts[k], k)
            lstm_state[k] = new_state
            a_ext = gae(b["r_ext"], v_ext, next_ext, b["term"], b["end"], args.gamma, args.gae_lambda)
            a_int = gae(b["r_int"], v_int, next_int, b["term"], b["end"], args.gamma, args.gae_lambda)
            b["adv"] = a_ext + beta * a_int
            b["ret_ext"], b["ret_int"] = a_ext + v_ext, a_int + v_int
            maps.add_advantages(k, b["cells"], a_ext, beta * a_int)
            logs[f"{AGENTS[k]}/intrinsic_reward_raw"] = float(raw.mean())
            logs[f"{AGENTS[k]}/intrinsic_reward"] = float(b["r_int"].mean())
            logs[f"{AGENTS[k]}/beta"] = beta
        if update % args.map_interval == 0 or update == 1:  # Fig. 3.1b's map: both networks on both buffers
            maps.add_value_differences(actors, critics, buf)

        # PPO: each actor on its own data; the critic on each agent's batch in turn (a centralized one
        # on agent 0's, then 1's). Given the advantages the two are independent, so the critic learns in
        # a second thread (torch's ops release the GIL; a core each), to the same numbers ---------------
        def learn_critics():
            return [critic_update(critics[k], critic_opts[k], buf[k], args, k) for k in range(2)]
        critic_job = critic_thread.submit(learn_critics) if critic_thread else None
        for k in range(2):
            logs.update(actor_update(actors[k], actor_opts[k], buf[k], args, k))
        for critic_logs in critic_job.result() if critic_job else learn_critics():
            logs.update(critic_logs)
        if rnd is not None:  # RND learns once per iteration (centralized: both agents' frames in one step)
            frames = [buf[k]["frames"].reshape(T * N, 1, 42, 42) for k in range(2)]
            losses = rnd.update(frames, args.max_grad_norm)
            names = [f"{AGENTS[k]}/rnd_loss" for k in range(2)] if len(losses) == 2 else ["charts/rnd_loss"]
            logs.update(zip(names, losses))

        clock["learn"] += time.perf_counter() - tick
        sps = (global_step - clock["start_step"]) * 2 / max(time.time() - clock["start"], 1e-9)
        logs.update(tracker_metrics(trackers), **{"charts/SPS": sps})
        run_logger.log(global_step, update, logs)
        run_logger.progress(global_step, sps, trackers)
        if args.save_model and update % args.checkpoint_interval == 0:
            save_checkpoint(run_dir, checkpoint_state(args, update, global_step, saved))

    stopped = stop_flag.stop and not done_training()  # a stop in the last update stops nothing
    for e in envs:
        e.close()
    if args.save_model or stopped:
        save_checkpoint(run_dir, checkpoint_state(args, update, global_step, saved))
    save_maps(run_dir, maps.arrays(), args.save_images)
    summary = write_summary(args, run_dir, global_step, update, stopped, clock, trackers)
    run_logger.close(summary)
    stop_flag.restore()  # only now: a late SIGTERM must not kill the summary
    return summary


# ===== Appendix (skip on first reading): running statistics, the game and its maps, checks, logging
# Running statistics: RND's frame standardisation (Eq. 3.7) and Eq. 3.6's sigma ----------------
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


# Environment: one agent in one ViZDoom game -----------------------------------------------------
GOAL_XY = {1: (1040.0, -352.0), 2: (1040.0, -352.0), 3: (1040.0, -466.0)}  # the armour


def shortcut_box(setup):
    return next(box[:4] for box in CORRIDORS[setup] if box[4] != "open")


def in_shortcut(x, y, setup):
    """Inside the special section: Setups 1, 2 the low section, give or take a player's radius (16)
    of the corridor around it; Setup 3 the door's block itself, which a player can enter only once
    it is lowered (with a margin, touching the closed door or the right room's west wall, on the
    long route, would count)."""
    return in_box(x, y, shortcut_box(setup), margin=16.0 if setup != 3 else 0.0)


def in_box(x, y, box, margin=0.0):
    x0, x1, y0, y1 = box
    return x0 - margin <= x <= x1 + margin and y0 <= y <= y1


def bilinear_matrix(n_out, n_in):
    """(n_out, n_in) matrix M: M @ v resizes v bilinearly, pixel centres aligned as OpenCV's
    INTER_LINEAR (source x = (i + 0.5) n_in / n_out - 0.5, clamped to the edges)."""
    x = np.clip((np.arange(n_out) + 0.5) * n_in / n_out - 0.5, 0, n_in - 1)
    x0 = np.floor(x).astype(np.int64)
    x1, w = np.minimum(x0 + 1, n_in - 1), (x - x0).astype(np.float32)
    m = np.zeros((n_out, n_in), np.float32)
    np.add.at(m, (np.arange(n_out), x0), 1 - w)
    np.add.at(m, (np.arange(n_out), x1), w)
    return m


def resize_matrices(size):
    """rows (size, 120), cols (160, size): rows @ screen @ cols resizes the 120x160 screen to 84x84
    and then to size x size, bilinearly, as the thesis's code (nearest neighbour drops thin walls)."""
    return (bilinear_matrix(size, 84) @ bilinear_matrix(84, 120),
            (bilinear_matrix(size, 84) @ bilinear_matrix(84, 160)).T)


class MyWayHome(gym.Env):
    """One agent in one game. info: x, y (after the step), shortcut (in_shortcut),
    irreproducible (this step cannot be reproduced by the non-skilled agent: Setups 1, 2 inside the low
    section; Setup 3 the door started to open)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 35 / 4}

    def __init__(self, wad, setup, skilled, frame_skip=4, size=42, render_mode=None):
        self.setup, self.skilled, self.frame_skip, self.size = setup, skilled, frame_skip, size
        self.render_mode, self.screen = render_mode, None
        self.metadata = {**self.metadata, "render_fps": 35 / frame_skip}  # the game runs 35 tics/s
        self.actions = ACTIONS + ([SPECIAL[setup]] if skilled else [])
        self.action_space = gym.spaces.Discrete(len(self.actions))
        self.observation_space = gym.spaces.Box(0.0, 1.0, (size, size), np.float32)
        game = vizdoom.DoomGame()
        game.set_doom_scenario_path(wad)
        game.set_doom_map("map01")
        game.set_screen_resolution(vizdoom.ScreenResolution.RES_160X120)
        game.set_screen_format(vizdoom.ScreenFormat.GRAY8)
        game.set_render_hud(False)
        game.set_window_visible(False)
        game.set_sound_enabled(False)
        B = vizdoom.Button
        skill = B.USE if setup == 3 else B.CROUCH
        game.set_available_buttons([B.MOVE_FORWARD, B.TURN_RIGHT, B.TURN_LEFT, skill])
        game.set_available_game_variables([vizdoom.GameVariable.POSITION_X, vizdoom.GameVariable.POSITION_Y])
        game.set_sectors_info_enabled(setup == 3 and skilled)
        game.set_living_reward(0.0)
        game.set_episode_timeout(0)  # the TimeLimit wrapper truncates
        game.set_mode(vizdoom.Mode.PLAYER)
        game.add_game_args("+vid_forcesurface 1")
        game.init()
        self.game = game
        self.rows, self.cols = resize_matrices(size)
        self.last = (np.zeros((size, size), np.float32), 0.0, 0.0, 0.0)

    def _read(self):
        state = self.game.get_state()
        if self.render_mode == "rgb_array":
            self.screen = state.screen_buffer
        frame = self.rows @ state.screen_buffer.astype(np.float32) @ self.cols / 255.0
        x, y = state.game_variables[:2]
        door = 128.0 - state.sectors[-1].floor_height if state.sectors else 0.0  # Setup 3: how far it is open
        self.last = (frame, float(x), float(y), float(door))
        return self.last

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        if seed is not None:
            self.game.set_seed(int(seed) % (2 ** 31))
        self.game.new_episode()
        frame, x, y, _ = self._read()
        return frame, {"x": x, "y": y, "shortcut": False, "irreproducible": False}

    def step(self, action):
        _, _, _, door_before = self.last
        reward = self.game.make_action(self.actions[int(action)], self.frame_skip)
        terminated = self.game.is_episode_finished()
        if terminated:  # at the goal: no bootstrap; RND sees a blank frame there, as the thesis's code
            frame, (x, y), door = np.zeros_like(self.last[0]), GOAL_XY[self.setup], self.last[3]
        else:
            frame, x, y, door = self._read()
        shortcut = in_shortcut(x, y, self.setup)
        irreproducible = shortcut if self.setup != 3 else (door > door_before and door_before <= 0.0)
        info = {"x": x, "y": y, "shortcut": shortcut, "irreproducible": bool(irreproducible)}
        return frame, float(reward), terminated, False, info

    def render(self):
        """The full 160x120 view (what the agent sees before the resize), as RGB."""
        return None if self.screen is None else np.repeat(self.screen[..., None], 3, axis=-1)

    def close(self):
        self.game.close()


def make_env(wad, setup, skilled, max_steps, frame_skip, video_dir=None):
    def thunk():
        env = MyWayHome(wad, setup, skilled, frame_skip, render_mode="rgb_array" if video_dir else None)
        if video_dir:
            agent = AGENTS[0 if skilled else 1]
            env = gym.wrappers.RecordVideo(env, os.path.join(video_dir, agent), name_prefix=agent,
                                           disable_logger=True)
        env = gym.wrappers.TimeLimit(env, max_episode_steps=max_steps)
        return gym.wrappers.FrameStackObservation(env, 4)
    return thunk


def make_agent_envs(args, wad, skilled, run_dir=None):
    """An agent's games; with --capture-video its game 0 is recorded into run_dir/videos/{agent}."""
    video_dir = os.path.join(run_dir, "videos") if args.capture_video and run_dir else None
    fns = [make_env(wad, args.setup, skilled, args.max_episode_steps, args.frame_skip,
                    video_dir if i == 0 else None) for i in range(args.num_envs_per_agent)]
    return gym.vector.SyncVectorEnv(fns, autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)


class GameThread:
    """Speed only: step(envs, action) starts an agent's step of its games in a second thread and
    returns a function that waits for its (obs, reward, terminated, truncated, infos); off, it steps
    them at once. While this thread waits for the games' processes, the training thread draws the
    other agent's action and records its last step (docs/results.md)."""

    def __init__(self, on):
        self.pool = ThreadPoolExecutor(1) if on else None

    def step(self, envs, action):
        if self.pool is None:
            result = envs.step(action)
            return lambda: result
        return self.pool.submit(envs.step, action).result


def env_info(infos, key, i):
    """infos[key] of env i, from final_info when env i's episode ended at this step."""
    fin = infos.get("final_info")
    if fin is not None and infos.get("_final_info", np.zeros(i + 1, bool))[i]:
        return fin[key][i]
    return infos[key][i]


# Maps ----------------------------------------------------------------------------------------
STOCK_WAD = os.path.join(os.path.dirname(vizdoom.__file__), "scenarios", "my_way_home.wad")
MAP_VERSION = 3  # in the cached maps' names: a change to the maps must not reuse old files
STAND_CEILING, LOW_CEILING = 128, 40  # standing needs >= 56 units of headroom, crouched >= 28
# spawn: (first map spot tid, number of spots) the map's ENTER script draws the start from
SPAWNS = {"dense": (10, 17), "sparse": (10, 1), "very-sparse": (15, 1)}
# Corridors: boxes (x0, x1, y0, y1, kind) laid end to end; "open" has the rooms' height, "low"
# a ceiling that only a crouching agent passes, "block" a solid block that USE lowers. Only a
# 64-unit section is low: crouched movement is half speed, and a long low corridor would not
# be a shortcut.
CORRIDORS = {
    # middle-right room -> right room, which are far apart on the normal route
    1: [(768, 832, -208, -144, "open"), (832, 896, -208, -144, "low"), (896, 960, -208, -144, "open")],
    # bottom room's east wall -> under the goal alcove, into it through its south wall
    2: [(544, 736, -480, -416, "open"), (736, 800, -480, -416, "low"), (800, 1056, -480, -416, "open")],
    # the same place as Setup 1, closed by a block that USE from the middle-right room lowers
    3: [(768, 960, -208, -144, "block")],
}
# Setup 3, the thesis's extended map (Fig. 3.10), as the author's published WAD has it: stock
# walls moved (y from, y to, for x in x0..x1), rooms added south of the bottom-left alcove (the
# far spawn room last) and a side branch east of the first, the armour moved down the goal alcove.
SETUP3_MOVES = [(-544, -528, 384, 576), (-384, -368, 384, 544), (-416, -544, 992, 1088)]
SETUP3_ROOMS = [[(576, 736, -752, -592, "open"), (624, 688, -816, -752, "open"),
                 (576, 736, -976, -816, "open")],
                [(736, 800, -704, -640, "open"), (800, 864, -704, -560, "open")]]
# (tid, type) -> x, y, angle: the armour (2018) and spawn spot 10 (a map spot, 9001); spot 22 stays
SETUP3_THINGS = {("22", "2018"): (1040.0, -466.0, 180), ("10", "9001"): (656.0, -896.0, 90)}


def read_wad(path):
    """The lumps of a WAD as a list of (name, bytes), in directory order."""
    with open(path, "rb") as f:
        data = f.read()
    count, offset = struct.unpack_from("<4xii", data)
    lumps = []
    for i in range(count):
        pos, size, name = struct.unpack_from("<ii8s", data, offset + 16 * i)
        lumps.append((name.rstrip(b"\0").decode(), data[pos:pos + size]))
    return lumps


def write_wad(path, lumps):
    body, directory, pos = b"", b"", 12
    for name, data in lumps:
        directory += struct.pack("<ii8s", pos, len(data), name.encode())
        body += data
        pos += len(data)
    tmp = f"{path}.{os.getpid()}.tmp"
    with open(tmp, "wb") as f:
        f.write(struct.pack("<4sii", b"PWAD", len(lumps), pos) + body + directory)
    os.replace(tmp, path)  # parallel runs may build the same map


class UdmfMap:
    """A UDMF TEXTMAP as lists of blocks, each a dict of the raw value strings."""

    KINDS = ("thing", "vertex", "linedef", "sidedef", "sector")

    def __init__(self, text):
        self.namespace = re.search(r'namespace\s*=\s*"(\w+)"', text).group(1)
        self.blocks = {kind: [] for kind in self.KINDS}
        for kind, body in re.findall(r"(\w+)\s*(?://[^\n]*)?\s*\{([^}]*)\}", text):
            self.blocks[kind].append(dict(re.findall(r"(\w+)\s*=\s*([^;]+?)\s*;", body)))
        self.vertices, self.lines = self.blocks["vertex"], self.blocks["linedef"]
        self.sides, self.sectors = self.blocks["sidedef"], self.blocks["sector"]

    def text(self):
        out = [f'namespace = "{self.namespace}";']
        for kind in self.KINDS:
            for i, block in enumerate(self.blocks[kind]):
                fields = "".join(f"{k} = {v};\n" for k, v in block.items())
                out.append(f"{kind} // {i}\n{{\n{fields}}}\n")
        return "\n".join(out) + "\n"

    def xy(self, v):
        return float(self.vertices[v]["x"]), float(self.vertices[v]["y"])

    def ends(self, line):
        return self.xy(int(self.lines[line]["v1"])), self.xy(int(self.lines[line]["v2"]))

    def vertex(self, x, y):
        for i in range(len(self.vertices)):
            if self.xy(i) == (x, y):
                return i
        self.vertices.append({"x": f"{x:.3f}", "y": f"{y:.3f}"})
        return len(self.vertices) - 1

    def side(self, sector, **textures):
        self.sides.append({"sector": str(sector), **{k: f'"{v}"' for k, v in textures.items()}})
        return len(self.sides) - 1

    def split(self, line, x, y):
        """Split a linedef at (x, y) inside it; the second half gets copies of its sides (a
        sidedef used by two lines makes the engine crash)."""
        new = dict(self.lines[line])
        new["v1"] = self.lines[line]["v2"] = str(self.vertex(x, y))
        for key in ("sidefront", "sideback"):
            if key in new:
                self.sides.append(dict(self.sides[int(new[key])]))
                new[key] = str(len(self.sides) - 1)
        self.lines.append(new)
        return len(self.lines) - 1


def on_segment(p, a, b):
    """Where p lies on the axis-aligned segment a->b (0 at a, 1 at b), or None when off it."""
    if a[0] == b[0] == p[0] and min(a[1], b[1]) <= p[1] <= max(a[1], b[1]):
        return (p[1] - a[1]) / (b[1] - a[1])
    if a[1] == b[1] == p[1] and min(a[0], b[0]) <= p[0] <= max(a[0], b[0]):
        return (p[0] - a[0]) / (b[0] - a[0])
    return None


def add_corridor(m, boxes, wall="STARTAN2"):
    """Carve axis-aligned boxes (one sector each) into the void around the rooms. A box edge on
    a room's one-sided wall becomes a two-sided line into that room, an edge shared by two boxes
    a two-sided line between them, any other edge a new wall. Returns the boxes' sectors."""
    first = len(m.sectors)
    for x0, x1, y0, y1, kind in boxes:
        ceiling = {"open": STAND_CEILING, "low": LOW_CEILING}.get(kind, 128)
        sector = {**m.sectors[0], "heightceiling": str(ceiling)}
        if kind == "block":  # floor at the ceiling: solid until lowered; tag 1 for the line that lowers it
            sector.update({"heightfloor": "128", "id": "1"})
        m.sectors.append(sector)
    done = set()
    for b, (x0, x1, y0, y1, kind) in enumerate(boxes):
        corners = [(x0, y0), (x1, y0), (x1, y1), (x0, y1)]  # counter-clockwise: box on the left
        for k in range(4):
            a, c = corners[k], corners[(k + 1) % 4]
            cuts = {0.0, 1.0}
            points = [p for o, (u0, u1, w0, w1, _) in enumerate(boxes) if o != b
                      for p in ((u0, w0), (u1, w0), (u1, w1), (u0, w1))]
            points += [p for li, line in enumerate(m.lines) if "sideback" not in line for p in m.ends(li)]
            cuts |= {t for t in (on_segment(p, a, c) for p in points) if t is not None}
            cuts = sorted(cuts)
            for t0, t1 in zip(cuts, cuts[1:]):
                p = (a[0] + t0 * (c[0] - a[0]), a[1] + t0 * (c[1] - a[1]))
                q = (a[0] + t1 * (c[0] - a[0]), a[1] + t1 * (c[1] - a[1]))
                if frozenset((p, q)) not in done:
                    done.add(frozenset((p, q)))
                    _place_segment(m, p, q, first + b, boxes, first, wall)
    return list(range(first, len(m.sectors)))


def _place_segment(m, p, q, sector, boxes, first, wall):
    """One piece p->q of a box's edge (the box on its left): a portal into a room, a line to the
    neighbouring box, or a wall. Lines run q->p so that the box is on their front (right) side."""
    mid = ((p[0] + q[0]) / 2, (p[1] + q[1]) / 2)
    for li in range(len(m.lines)):  # a room's wall under the piece: cut it down to it, open it
        if "sideback" in m.lines[li] or on_segment(mid, *m.ends(li)) is None:
            continue
        for point in (p, q):
            if 0 < on_segment(point, *m.ends(li)) < 1:
                right = m.split(li, *point)
                if on_segment(mid, *m.ends(right)) is not None:
                    li = right
        line = m.lines[li]
        line.pop("blocking", None)
        line["twosided"] = "true"
        room_side = m.sides[int(line["sidefront"])]
        room_side["texturetop"] = room_side["texturebottom"] = room_side.pop("texturemiddle", f'"{wall}"')
        line["sideback"] = str(m.side(sector, texturetop=wall))
        return
    for other, (x0, x1, y0, y1, _) in enumerate(boxes):
        if first + other != sector and x0 <= mid[0] <= x1 and y0 <= mid[1] <= y1:
            front, back = m.side(sector, texturetop=wall), m.side(first + other, texturetop=wall)
            m.lines.append({"v1": str(m.vertex(*q)), "v2": str(m.vertex(*p)), "twosided": "true",
                            "sidefront": str(front), "sideback": str(back)})
            return
    m.lines.append({"v1": str(m.vertex(*q)), "v2": str(m.vertex(*p)), "blocking": "true",
                    "sidefront": str(m.side(sector, texturemiddle=wall))})


def patch_spawn(behavior, start, count, angle=None):
    """Make the compiled ENTER script draw the start among map spots start..start+count-1 (its "MINI"
    chunk holds the map's variables: armour_x, armour_tid, map_point_start_id, map_points) and, with
    an angle (a fraction of a turn), face it: SetActorAngle(0, random(0.0, 1.0)) becomes
    SetActorAngle(0, angle), the same number of bytes (push 0; push the angle; two no-ops)."""
    i = behavior.find(b"MINI")
    if i < 0 or struct.unpack_from("<ii", behavior, i + 16) != (22, 10):
        raise ValueError("my_way_home.wad's BEHAVIOR lump is not the one this script knows")
    behavior = behavior[:i + 20] + struct.pack("<ii", start, count) + behavior[i + 28:]
    if angle is not None:
        draw = bytes.fromhex("b00000" "0300000100" "39")  # push 0, 0.0; push 1.0; random
        assert behavior.count(draw) == 1
        fixed = bytes.fromhex("a700") + b"\x03" + struct.pack("<i", round(angle * 65536)) + b"\0\0"
        behavior = behavior.replace(draw, fixed)
    return behavior


def extend_setup3(m):
    """The stock map made into the thesis's Setup 3 map (SETUP3_*); build_map adds the door block."""
    for v in m.vertices:
        x, y = float(v["x"]), float(v["y"])
        for y_from, y_to, x0, x1 in SETUP3_MOVES:
            if y == y_from and x0 <= x <= x1:
                v["y"] = f"{y_to:.3f}"
    for boxes in SETUP3_ROOMS:
        add_corridor(m, boxes)
    for thing in m.blocks["thing"]:
        if (thing.get("id"), thing["type"]) in SETUP3_THINGS:
            x, y, angle = SETUP3_THINGS[thing.get("id"), thing["type"]]
            thing.update({"x": f"{x:.3f}", "y": f"{y:.3f}", "angle": str(angle)})


def build_map(path, setup, spawn, extra_spot=None):
    """Write the WAD of a setup and spawn setting. extra_spot = (x, y, tid) adds a map spot (tests)."""
    lumps = dict(read_wad(STOCK_WAD))
    m = UdmfMap(lumps["TEXTMAP"].decode())
    if setup == 3:
        extend_setup3(m)
    block = add_corridor(m, CORRIDORS[setup])[0]  # Setup 3: the door, the last sector (MyWayHome reads it)
    if setup == 3:  # Floor_LowerToNearest (22) on tag 1, speed 64, by USE from the middle-right room only
        for line in m.lines:
            back = m.sides[int(line["sideback"])]["sector"] if "sideback" in line else None
            if back == str(block) and m.xy(int(line["v1"]))[0] == 768.0:
                line.update({"special": "22", "arg0": "1", "arg1": "64", "playeruse": "true"})
                m.sides[int(line["sidefront"])]["texturebottom"] = '"BIGDOOR2"'
    start, count = SPAWNS[spawn]
    angle = 0.25 if setup == 3 and spawn == "very-sparse" else None  # the thesis's fixed start, facing north
    if setup == 3 and spawn == "very-sparse":
        start = 10  # moved to the far room
    if extra_spot is not None:
        x, y, start = extra_spot
        count, angle = 1, None
        flags = {k: "true" for k in ("skill1", "skill2", "skill3", "skill4", "skill5", "single")}
        m.blocks["thing"].append({"id": str(start), "x": f"{x:.3f}", "y": f"{y:.3f}", "angle": "0",
                                  "type": "9001", **flags})
    # no ZNODES: they would not match the new geometry (the engine then hangs); it rebuilds them
    write_wad(path, [("MAP01", b""), ("TEXTMAP", m.text().encode()),
                     ("BEHAVIOR", patch_spawn(lumps["BEHAVIOR"], start, count, angle)),
                     ("DIALOGUE", lumps["DIALOGUE"]), ("SCRIPTS", lumps["SCRIPTS"]), ("ENDMAP", b"")])
    return m


def map_path(args):
    folder = args.map_dir or os.path.join(os.path.expanduser("~"), ".cache", "ppo_hetero_centralized")
    os.makedirs(folder, exist_ok=True)
    path = os.path.join(folder, f"my_way_home_v{MAP_VERSION}_setup{args.setup}_{args.spawn}.wad")
    if not os.path.exists(path):
        build_map(path, args.setup, args.spawn)
    return path


# Input checks ----------------------------------------------------------------------------------
class ConfigError(Exception):
    """Bad input, reported in one line before any heavy work starts."""


RUN_OPTIONS = (  # what a --resume may change
    "total_episodes", "total_timesteps", "resume", "run_name", "exp_name", "save_model",
    "checkpoint_interval", "progress_interval", "map_interval", "capture_video", "save_images", "track",
    "wandb_project_name", "wandb_entity", "torch_threads", "map_dir", "critic_thread",
    "game_thread", "bf16")  # bf16: AMX or not


def resolve_args(args):
    """Fill what the preset and the setup decide, then check; raises ConfigError."""
    critic, curiosity, cur_input, tree = PRESETS[args.config]
    if critic == "central":
        critic = "uvfa" if args.setup == 3 else "centralized"
    args.critic = args.critic or critic
    args.curiosity = args.curiosity or curiosity
    args.curiosity_input = args.curiosity_input or cur_input
    args.tree_filter = tree if args.tree_filter is None else args.tree_filter
    if args.curiosity_type is None:  # Sec. 3.4.1: RND in case study 1 (Setups 1, 2, state-only presets)
        state_only = args.curiosity_input == "state" and not args.tree_filter
        args.curiosity_type = "rnd" if args.setup in (1, 2) and state_only else "counts"
    if args.spawn is None:
        args.spawn = "very-sparse" if args.setup == 3 else "dense"
    if args.setup == 3 and args.spawn == "sparse":
        raise ConfigError("--setup 3 (the thesis's extended map) has --spawn very-sparse (the thesis's) "
                          "or dense")
    if args.max_episode_steps is None:
        args.max_episode_steps = 2600 if args.setup == 3 else 2100
    if args.num_envs_per_agent is None:
        args.num_envs_per_agent = 3 if args.setup == 3 else 1
    for name in ("num_envs_per_agent", "num_steps", "update_epochs", "max_episode_steps", "frame_skip",
                 "total_episodes", "learning_rate", "adam_eps", "progress_interval", "checkpoint_interval",
                 "rnd_features", "map_interval", "max_grad_norm"):  # a clip at 0 would zero every gradient
        if getattr(args, name) <= 0:
            raise ConfigError(f"--{name.replace('_', '-')} must be positive, got {getattr(args, name)}")
    for name in ("beta", "ent_coef", "clip_coef", "obs_norm_init_steps", "torch_threads"):
        if getattr(args, name) < 0:
            raise ConfigError(f"--{name.replace('_', '-')} must not be negative, got {getattr(args, name)}")
    for name in ("gamma", "gae_lambda"):
        if not 0.0 <= getattr(args, name) <= 1.0:
            raise ConfigError(f"--{name.replace('_', '-')} must be in [0, 1], got {getattr(args, name)}")
    if args.total_timesteps is not None and args.total_timesteps <= 0:
        raise ConfigError(f"--total-timesteps must be positive, got {args.total_timesteps}")
    if args.curiosity_off_after_episodes is not None and args.curiosity_off_after_episodes < 0:
        raise ConfigError("--curiosity-off-after-episodes must not be negative, "
                          f"got {args.curiosity_off_after_episodes}")
    if args.tree_filter and not (args.curiosity == "centralized" and args.curiosity_type == "counts"):
        raise ConfigError("--tree-filter needs --curiosity centralized --curiosity-type counts "
                          "(the filter acts on the non-skilled agent's view of shared counts)")
    if args.curiosity_type == "rnd" and args.curiosity_input == "state-action" and args.curiosity != "none":
        raise ConfigError("--curiosity-input state-action needs --curiosity-type counts")
    if args.resume is not None:
        if not os.path.isfile(args.resume):
            raise ConfigError(f"--resume: no checkpoint at {args.resume}")
        saved = load_checkpoint(args.resume)["args"]
        run_options = set(RUN_OPTIONS)  # a checkpoint of an older version may lack a newer one
        if set(saved) - run_options != set(vars(args)) - run_options:
            raise ConfigError(f"--resume: {args.resume} holds other options than this script's (written by "
                              "another script, or another version of this one?)")
        for name in saved:  # the restored optimizers and trackers hold the old setup: it must match
            if name not in RUN_OPTIONS and getattr(args, name, saved[name]) != saved[name]:
                raise ConfigError(f"--resume: the checkpoint has --{name.replace('_', '-')} {saved[name]}, "
                                  f"this run {getattr(args, name)}; resume with the same setup")
    if not os.path.exists(STOCK_WAD):
        raise ConfigError(f"the vizdoom package has no {STOCK_WAD}; reinstall it: pip install vizdoom")
    if args.capture_video:
        try:
            import moviepy  # noqa: F401  (RecordVideo needs it to write the files)
        except ImportError:
            raise ConfigError("--capture-video needs the optional package moviepy: "
                              "pip install moviepy") from None
    if args.track:
        try:
            import wandb  # noqa: F401
        except ImportError:
            raise ConfigError("--track needs wandb: pip install wandb") from None
    return args


# Metrics -----------------------------------------------------------------------------------------
class AgentTracker:
    """Per agent, in the thesis's episode unit: one episode is `games` finished games (its code plays
    an agent's 3 games as one episode, the success their mean; here they need not end together).
    Over the last 100 episodes: the success rate, the steps to the goal of the successful games, the
    skilled agent's success through the shortcut (_OPT); the episodes to 90% success and to 80%
    through the shortcut (Table 3.3). Per game: the games played and the success of the last 100."""

    def __init__(self, games=1):
        self.games_per_episode, self.pending = games, []
        self.success, self.opt, self.steps = deque(maxlen=100), deque(maxlen=100), deque(maxlen=100)
        self.game_success = deque(maxlen=100)
        self.episodes = self.games = 0
        self.episodes_to_90 = self.episodes_to_80_opt = None
        self.hold_until, self.clean, self.held = 0, 0, False  # set by a resume: see add

    def add(self, success, through_shortcut, length, global_step=0):
        """One finished game. A resume loses the games in flight, and until every game could have
        played out a whole one (global_step < hold_until) only short games end: the episodes to 90%
        and to 80% count only a window of episodes whose games all ended after that (clean)."""
        self.games += 1
        self.held |= global_step < self.hold_until
        self.game_success.append(float(success))
        won_opt = float(success and through_shortcut)
        self.pending.append((float(success), won_opt, length if success else None))
        if len(self.pending) < self.games_per_episode:
            return
        won, opt, lengths = zip(*self.pending)
        self.pending = []
        self.episodes += 1
        self.clean, self.held = (0 if self.held else self.clean + 1), False
        self.success.append(float(np.mean(won)))
        self.opt.append(float(np.mean(opt)))
        self.steps.append([n for n in lengths if n is not None])  # Table 3.3: over the successes
        if self.episodes_to_90 is None and self.clean >= 100 and self.success_rate() >= 0.9:
            self.episodes_to_90 = self.episodes
        if self.episodes_to_80_opt is None and self.clean >= 100 and self.opt_rate() >= 0.8:
            self.episodes_to_80_opt = self.episodes

    def state_dict(self):
        return {k: (list(v) if isinstance(v, deque) else v) for k, v in vars(self).items()}

    def load_state_dict(self, state):
        for k, v in state.items():
            setattr(self, k, deque(v, maxlen=100) if isinstance(getattr(self, k, None), deque) else v)

    def success_rate(self):
        return float(np.mean(self.success)) if self.success else float("nan")

    def game_success_rate(self):
        return float(np.mean(self.game_success)) if self.game_success else float("nan")

    def opt_rate(self):
        return float(np.mean(self.opt)) if self.opt else float("nan")

    def steps_to_goal(self):
        lengths = [n for episode in self.steps for n in episode]
        return float(np.mean(lengths)) if lengths else float("nan")


def tracker_metrics(trackers):
    """The Table 3.3 metrics of both agents, logged every update."""
    logs = {}
    for k, tr in enumerate(trackers):
        name = AGENTS[k]
        logs.update({f"{name}/success_rate": tr.success_rate(), f"{name}/steps_to_goal": tr.steps_to_goal(),
                     f"{name}/episodes": tr.episodes, f"{name}/games": tr.games,
                     f"{name}/game_success_rate": tr.game_success_rate(),
                     f"{name}/episodes_to_90_success": tr.episodes_to_90})  # None until reached
    logs["skilled/success_rate_opt"] = trackers[0].opt_rate()
    logs["skilled/episodes_to_80_success_opt"] = trackers[0].episodes_to_80_opt
    rates = [tr.success_rate() for tr in trackers if tr.success]
    logs["charts/episodic_return"] = float(np.mean(rates)) if rates else float("nan")  # mean success
    return logs


def tracker_summary(trackers):
    out = {}
    for k, tr in enumerate(trackers):
        out[AGENTS[k]] = {"episodes": tr.episodes, "games": tr.games, "success_rate": tr.success_rate(),
                          "game_success_rate": tr.game_success_rate(), "steps_to_goal": tr.steps_to_goal(),
                          "episodes_to_90_success": tr.episodes_to_90}
    out["skilled"].update({"success_rate_opt": trackers[0].opt_rate(),
                           "episodes_to_80_success_opt": trackers[0].episodes_to_80_opt})
    return out


class FigureMaps:
    """Per map cell: each agent's visits; where the two agents' values differ (Fig. 3.1b), on the
    states both critics see; which advantage, A_ext or beta A_int, is larger in size (Fig. 3.17)."""

    def __init__(self):
        self.visits = [np.zeros(GRID, np.int64) for _ in AGENTS]
        self.vdiff_sum, self.vdiff_n = np.zeros(GRID), np.zeros(GRID)
        self.adv_ext_sum = [np.zeros(GRID) for _ in AGENTS]
        self.adv_int_sum = [np.zeros(GRID) for _ in AGENTS]
        self.adv_n = [np.zeros(GRID) for _ in AGENTS]

    def add_advantages(self, k, cells, a_ext, a_int):
        """cells (T, N, 2); a_ext and a_int (the weighted one, beta A_int) (T, N)."""
        for t in range(cells.shape[0]):
            for i in range(cells.shape[1]):
                c = tuple(cells[t, i])
                self.adv_ext_sum[k][c] += abs(a_ext[t, i])
                self.adv_int_sum[k][c] += abs(a_int[t, i])
                self.adv_n[k][c] += 1

    def add_value_differences(self, actors, critics, buf):
        """Where the agents' value estimates differ (Fig. 3.1b): V_ext of critic 0 minus critic 1 on
        each agent's rollout states (a critic that is not the agent's own starts from a blank state)."""
        with torch.no_grad():
            for k in range(2):
                T, N = buf[k]["act"].shape
                o = torch.as_tensor(buf[k]["obs"]).reshape((T * N, 4, 42, 42))
                probs = [torch.softmax(actors[j](o), -1).reshape(T, N, -1) for j in range(2)]
                state0 = [buf[k]["lstm0"] if critics[j] is critics[k] else critics[j].initial_state(N)
                          for j in range(2)]
                v = [critic_values(critics[j], buf[k], probs[j], j, state0[j])[0].numpy() for j in range(2)]
                self.add_value_difference(buf[k]["cells"], v[0] - v[1])

    def add_value_difference(self, cells, diff):
        for t in range(cells.shape[0]):
            for i in range(cells.shape[1]):
                c = tuple(cells[t, i])
                self.vdiff_sum[c] += diff[t, i]
                self.vdiff_n[c] += 1

    def state_dict(self):
        return (self.visits, self.vdiff_sum, self.vdiff_n, self.adv_ext_sum, self.adv_int_sum, self.adv_n)

    def load_state_dict(self, state):
        self.visits, self.vdiff_sum, self.vdiff_n, self.adv_ext_sum, self.adv_int_sum, self.adv_n = state

    def arrays(self):
        with np.errstate(invalid="ignore", divide="ignore"):
            value_diff = np.where(self.vdiff_n > 0, self.vdiff_sum / np.maximum(self.vdiff_n, 1), np.nan)
            out = {"visits_skilled": self.visits[0], "visits_non_skilled": self.visits[1],
                   "value_diff": value_diff}
            for k in range(2):
                n = np.maximum(self.adv_n[k], 1)
                # +1 where the extrinsic advantage dominates, -1 where beta * the intrinsic one does
                dominance = np.sign(self.adv_ext_sum[k] / n - self.adv_int_sum[k] / n)
                out[f"advantage_dominance_{AGENTS[k]}"] = np.where(self.adv_n[k] > 0, dominance, np.nan)
        return out


# Run management: signals, map files, logging, run folder, checkpoints, summary -------------------
class StopFlag:
    """Ctrl-C / SIGTERM set a flag; the loop stops at the end of the update in progress."""

    def __init__(self):
        self.stop = False
        self._old = {s: signal.signal(s, self._handler) for s in (signal.SIGINT, signal.SIGTERM)}

    def _handler(self, signum, frame):
        if self.stop:
            raise KeyboardInterrupt
        self.stop = True
        print(f"signal {signum}: stopping after this update", flush=True)

    def restore(self):
        for s, h in self._old.items():
            signal.signal(s, h)


def save_maps(run_dir, maps, save_images):
    for name, grid in maps.items():  # one .npy per map, as benchmarks/plots.py heatmaps reads them
        np.save(os.path.join(run_dir, f"{name}.npy"), grid)
    if not save_images:
        return
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return
    for name, grid in maps.items():
        fig, ax = plt.subplots(figsize=(6, 5))
        cmap = "coolwarm" if "diff" in name else "viridis"
        im = ax.imshow(np.asarray(grid, dtype=np.float64).T, origin="lower", cmap=cmap)
        fig.colorbar(im, ax=ax)
        ax.set_title(name)
        ax.set_xlabel("x cell (32 units)")
        ax.set_ylabel("y cell (32 units)")
        fig.savefig(os.path.join(run_dir, f"{name}.png"), dpi=80)
        plt.close(fig)


class RunLogger:
    """metrics.jsonl (one line per update), optional wandb, and the progress line."""

    def __init__(self, args, run_dir, resume_update=None):
        self.args = args
        path = os.path.join(run_dir, "metrics.jsonl")
        if resume_update is not None and os.path.exists(path):
            # lines after the checkpoint were logged by the run that stopped; this run redoes them
            kept = []
            with open(path) as f:
                for line in f:
                    try:
                        if json.loads(line)["update"] > resume_update:
                            break
                    except (ValueError, TypeError, KeyError):  # a half-written line
                        break
                    kept.append(line if line.endswith("\n") else line + "\n")
            with open(path, "w") as f:
                f.writelines(kept)
        self.metrics = open(path, "a" if args.resume else "w")
        self.wandb = None
        if args.track:
            import wandb

            self.wandb = wandb.init(project=args.wandb_project_name, entity=args.wandb_entity,
                                    config=vars(args), name=os.path.basename(run_dir), dir=run_dir)
        self.last_progress = 0.0

    def log(self, global_step, update, metrics):
        self.metrics.write(json.dumps({"global_step": global_step, "update": update, **metrics}) + "\n")
        self.metrics.flush()
        if self.wandb is not None:
            self.wandb.log(metrics, step=global_step)

    def progress(self, global_step, sps, trackers, force=False):
        now = time.time()
        if not force and now - self.last_progress < self.args.progress_interval:
            return
        self.last_progress = now
        eps = " | ".join(f"{AGENTS[k]} {tr.episodes} ep, success {tr.success_rate():.2f}"
                         for k, tr in enumerate(trackers))
        done = min(t.episodes for t in trackers)
        print(f"[{done}/{self.args.total_episodes} episodes] step {global_step:,} | {sps:,.0f} agent steps/s"
              f" | {eps}", flush=True)

    def close(self, summary=None):
        self.metrics.close()
        if self.wandb is not None:
            for k, v in (summary or {}).items():
                if isinstance(v, (int, float)) or v is None:
                    self.wandb.summary[k] = v
            self.wandb.finish()


def open_run(args):
    """Seeds python, numpy and torch and sets the torch threads; returns the run's folder (the
    checkpoint's with --resume) with config.json, this launch's options."""
    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    if args.torch_threads > 0:
        torch.set_num_threads(args.torch_threads)
    torch.distributions.Distribution.set_default_validate_args(False)  # checks cost on every rollout step
    if args.resume:
        run_dir = os.path.dirname(args.resume)
        if os.path.exists(os.path.join(run_dir, "summary.json")):  # a finished run, resumed, runs again
            os.remove(os.path.join(run_dir, "summary.json"))
    else:
        default = f"setup{args.setup}_{args.spawn}__{args.config}__{args.seed}__{int(time.time())}"
        run_dir = os.path.join("runs", args.run_name or default)
        os.makedirs(run_dir, exist_ok=True)
    with open(os.path.join(run_dir, "config.json"), "w") as f:
        json.dump(vars(args), f, indent=2)
    return run_dir


RND_STATE = ("models", "optimizers", "norms")


def checkpoint_state(args, update, global_step, saved):
    """Everything a resumed run needs; the episodes in flight are not saved (they restart)."""
    counts, rnd = saved["counts"], saved["rnd"]
    lists = ("actors", "actor_optimizers", "critics", "critic_optimizers", "trackers")
    return {"args": vars(args), "update": update, "global_step": global_step,
            **{name: [x.state_dict() for x in saved[name]] for name in lists},
            "int_norm": [{"G": n.G, "rms": n.rms.state_dict()} for n in saved["int_norm"]],
            "counts": settled_views(counts) if counts is not None else None,
            "rnd": None if rnd is None else {  # RNDCuriosity's predictors, optimizers, input statistics
                name: [x.state_dict() for x in getattr(rnd, name)] for name in RND_STATE},
            "maps": saved["maps"].state_dict(),
            "rng": {"python": random.getstate(), "numpy": np.random.get_state(),
                    "torch": torch.get_rng_state()}}


def settled_views(counts):
    """The count views as if the games in flight ended now (a resume restarts them): the tree
    filter's held-back skilled keys counted in the non-skilled view, as at a game's end."""
    views = [v.copy() for v in counts.views]
    for pending in counts.pending:
        for key in pending:
            views[1][key] += 1
    return views


def restore(ckpt, saved):
    """Loads a checkpoint_state into the run's objects and the RNGs; returns (global_step, update)."""
    for name in ("actors", "critics", "actor_optimizers", "critic_optimizers", "trackers"):
        for x, state in zip(saved[name], ckpt[name]):
            x.load_state_dict(state)
    for norm, state in zip(saved["int_norm"], ckpt["int_norm"]):  # in place: a centralized rms is shared
        norm.G = state["G"]
        norm.rms.load_state_dict(state["rms"])
    if saved["counts"] is not None:
        saved["counts"].views = ckpt["counts"]
    if saved["rnd"] is not None:
        for name in RND_STATE:
            for x, state in zip(getattr(saved["rnd"], name), ckpt["rnd"][name]):
                x.load_state_dict(state)
    saved["maps"].load_state_dict(ckpt["maps"])
    random.setstate(ckpt["rng"]["python"])
    np.random.set_state(ckpt["rng"]["numpy"])
    torch.set_rng_state(ckpt["rng"]["torch"])
    return ckpt["global_step"], ckpt["update"]


def write_summary(args, run_dir, global_step, update, stopped, clock, trackers):
    """summary.json: the run, its wall time (and where it went) and the Table 3.3 metrics."""
    elapsed = time.time() - clock["start"]
    summary = {
        "run_dir": run_dir, "setup": args.setup, "spawn": args.spawn, "config": args.config,
        "seed": args.seed,
        "critic": args.critic, "curiosity": args.curiosity, "curiosity_type": args.curiosity_type,
        "curiosity_input": args.curiosity_input, "tree_filter": args.tree_filter,
        "global_step": global_step, "agent_steps_total": 2 * global_step, "updates": update,
        "interrupted": stopped, "wall_time_s": elapsed, "wall_time_rollout_s": clock["rollout"],
        "wall_time_learn_s": clock["learn"],
        "SPS": 2 * (global_step - clock["start_step"]) / max(elapsed, 1e-9),
        **tracker_summary(trackers),
    }
    with open(os.path.join(run_dir, "summary.json"), "w") as f:
        json.dump(summary, f, indent=2)
    return summary


def save_checkpoint(run_dir, state):
    """Atomic: a crash while writing never leaves a half-written checkpoint behind. Numpy arrays
    are stored as tensors, so the file loads with torch.load(weights_only=True): tensors,
    numbers, strings, lists and dicts only, no pickled code (a shared checkpoint runs nothing)."""
    path = os.path.join(run_dir, "checkpoint.pt")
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
    if isinstance(x, (list, tuple)):
        return type(x)(_to_safe(v) for v in x)
    return x


def _from_safe(x):
    if isinstance(x, dict):
        if set(x) == {"__ndarray__"}:
            return x["__ndarray__"].numpy()
        return type(x)((k, _from_safe(v)) for k, v in x.items())
    if isinstance(x, (list, tuple)):
        return type(x)(_from_safe(v) for v in x)
    return x


def main(argv=None):
    args = tyro.cli(Args, args=argv)
    try:
        resolve_args(args)
        return train(args)
    except ConfigError as e:
        print(f"{os.path.basename(sys.argv[0])}: error: {e}", file=sys.stderr)
        sys.exit(2)


if __name__ == "__main__":
    main()
