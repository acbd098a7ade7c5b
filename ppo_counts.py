"""PPO with count-based intrinsic motivation (COUNTS) on procedurally generated MiniGrid.

Thesis: A. Andres, "Intrinsic motivation for sample efficiency in RL" (2023), chapter 4
(Sections 4.1 to 4.3). One file, CleanRL style: read it top to bottom.

Intrinsic reward (COUNTS, Sec. 4.1)
    r_int_t = 1 / sqrt(N(s_{t+1}))
  N counts the *next* observation. As in the thesis's own code the key is the whole 7x7x3
  egocentric view (``--count-key view``); ``--count-key grid`` keys on the full grid state
  (layout, agent position and direction, carried object) as RIDE/NovelD do for episodic counts.
  Counts are updated online, once per transition, before the bonus is read (a state seen for
  the first time gives 1). The reference code updates them once per rollout, so every visit
  inside a rollout looks new; online counting removes that staleness.

Episodic scaling (``--episodic-scaling``, Sec. 4.2.2)
    none : r_int_t
    ep   : r_int_t / sqrt(N_ep(s_{t+1}))                       (the scaling of Eq. 4.4)
    first: r_int_t * 1[N_ep(s_{t+1}) == 1]                     (the indicator of Eq. 4.5)
  N_ep is incremented before it is read and cleared when the episode ends. The reset
  observation is not counted (as in the reference code).

Reward (Eq. 2.25)
    r_t = r_ext_t + beta_t * r_int_t
  The thesis's code divides by (1 + beta_t); ``--divide-by-one-plus-beta`` does the same.
  One value head learns the combined return; one GAE (Eq. 2.18).

beta schedules (``--beta-schedule``, Sec. 4.2.1)
    static    : beta_t = beta
    parametric: beta_t = A + (K - A) / (1 + exp(-16 B (1 - t/F)))^20        (Eq. 4.7)
                K = beta, A = beta/100, B = --beta-decay-smoothness, F = total timesteps
    adaptive  : beta_tau^i = beta * min(G_tau^i / H_J, 1)                      (Eq. 4.8)
                per env i, G = the env's (episodically scaled) intrinsic sum over the current
                rollout, H = mean of G over the env's rollouts so far, this one included;
                --adaptive-window w > 0 averages over the last w rollouts only (Eq. 4.9)
    ngu       : env i keeps a fixed beta_i = Eq. 4.7 at t = i with F = num_envs, the last env
                gets 0 (the exploitative one); beta_i / beta is fed to the network.

PPO defaults as thesis ch. 4: 16 envs x 128 steps, 4 epochs, minibatch 256, lr 1e-4,
gamma 0.99, GAE lambda 0.95, clip 0.2, value coef 0.5, entropy 0.0005, grad norm 0.5,
no advantage normalisation, no lr annealing (both available as flags).

Autoreset: gymnasium 1.x vector envs run in SAME_STEP mode. The step that ends an episode
returns the reset observation; the real last observation comes from ``infos["final_obs"]``.
Bonuses and episodic counts use the real last observation, truncated episodes are
bootstrapped from V(real last observation), true terminals are not bootstrapped.

Usage:
    python ppo_counts.py --env-id MiniGrid-MultiRoom-N7-S4-v0 --episodic-scaling ep
"""

import difflib
import json
import math
import multiprocessing as mp
import os
import pickle
import random
import signal
import sys
import time
import zlib
from collections import deque
from dataclasses import asdict, dataclass
from typing import Annotated, Literal, Optional

import gymnasium as gym
import minigrid  # noqa: F401  (registers the MiniGrid envs with gymnasium)
import numpy as np
import torch
import torch.nn as nn
import tyro
from minigrid.wrappers import ImgObsWrapper


@dataclass
class Args:
    exp_name: str = os.path.basename(__file__)[: -len(".py")]
    """the name of this experiment (part of the run name)"""
    run_name: Optional[str] = None
    """the run folder's name under runs/; default {env_id}__{exp_name}__{seed}__{unix time}"""
    seed: int = 1
    """seed of python, numpy and torch; env i is seeded with seed + 10000 * i"""
    torch_deterministic: bool = True
    """if toggled, `torch.backends.cudnn.deterministic=True`"""
    cuda: bool = True
    """if toggled, cuda is used when a GPU is available"""
    torch_threads: int = 2
    """torch threads in the update (0 = torch's default); the rollout leaves one core per env worker"""
    env_workers: int = 1
    """extra processes that step a share of the envs (0 = all here, gymnasium's SyncVectorEnv)"""
    track: bool = False
    """if toggled, the run is tracked with Weights and Biases (works with WANDB_MODE=offline)"""
    wandb_project_name: str = "im-sample-efficiency"
    """the wandb project name"""
    wandb_entity: Optional[str] = None
    """the entity (team) of the wandb project"""
    capture_video: bool = False
    """if toggled, env 0 is recorded with gymnasium's RecordVideo into runs/{run_name}/videos"""
    save_model: bool = False
    """if toggled, a checkpoint is written every --checkpoint-interval updates and at the end"""
    checkpoint_interval: int = 50
    """updates between two checkpoints (with --save-model)"""
    resume: Optional[str] = None
    """path of a checkpoint to continue from (the run goes on in that checkpoint's folder)"""
    eval_episodes: int = 0
    """episodes to evaluate the final policy on (0 = no evaluation)"""
    progress_interval: float = 10.0
    """seconds between two progress lines"""

    # Environment
    env_id: Annotated[str, tyro.conf.arg(aliases=("--env",))] = "MiniGrid-MultiRoom-N7-S4-v0"
    """the MiniGrid environment id"""
    total_timesteps: int = 5_000_000
    """total environment frames of the run"""
    num_envs: int = 16
    """the number of parallel environments"""
    num_steps: int = 128
    """the number of steps per env in each rollout"""
    optimal_return: Optional[float] = None
    """100-episode mean extrinsic return that counts as optimal (default: the thesis's value)"""
    num_levels: int = 0
    """train on K fixed levels: every reset draws one of K level seeds (0 = a new level each episode)"""

    # PPO
    learning_rate: float = 1e-4
    """the learning rate of the optimizer"""
    anneal_lr: bool = False
    """if toggled, the learning rate decays linearly to 0"""
    adam_eps: float = 1e-8
    """epsilon of Adam"""
    gamma: float = 0.99
    """the discount factor gamma"""
    gae_lambda: float = 0.95
    """the lambda of the generalized advantage estimation"""
    minibatch_size: int = 256
    """the minibatch size (must divide num_envs * num_steps)"""
    update_epochs: int = 4
    """the K epochs to update the policy"""
    norm_adv: bool = False
    """if toggled, advantages are normalised per minibatch"""
    clip_coef: float = 0.2
    """the surrogate clipping coefficient"""
    clip_vloss: bool = False
    """if toggled, the value loss is clipped as in the PPO paper"""
    ent_coef: float = 0.0005
    """coefficient of the entropy bonus"""
    vf_coef: float = 0.5
    """coefficient of the value loss"""
    max_grad_norm: float = 0.5
    """the maximum norm for gradient clipping"""
    target_kl: Optional[float] = None
    """the target KL divergence threshold for early stopping of the epochs"""
    network: Literal["default", "lightweight"] = "default"
    """default: shared conv trunk + two heads; lightweight: separate actor/critic MLPs 64-64"""

    # Intrinsic motivation
    beta: float = 0.005
    """intrinsic coefficient beta (Eq. 2.25); the K of Eq. 4.7"""
    beta_schedule: Literal["static", "parametric", "adaptive", "ngu"] = "static"
    """how beta changes: static, parametric (Eq. 4.7), adaptive (Eq. 4.8/4.9), ngu (one beta per env)"""
    beta_decay_smoothness: float = 0.5
    """B of Eq. 4.7"""
    adaptive_window: int = 0
    """rollouts in the adaptive-beta average (0 = whole history, 'ad'; 1000 = 'ad1000')"""
    episodic_scaling: Literal["none", "ep", "first"] = "none"
    """none, ep: times 1/sqrt(N_ep(s')), first: only on the first visit of s' in the episode"""
    count_key: Literal["view", "grid"] = "view"
    """what a count is keyed on: the 7x7x3 view (thesis) or the full grid state"""
    divide_by_one_plus_beta: bool = False
    """if toggled, r = (r_ext + beta r_int) / (1 + beta) as in the thesis's code"""


# [shared:env] -------------------------------------------------------------------------------
# Identical in every MiniGrid script of this repo (tests/test_shared_blocks.py checks it).
THESIS_MULTIROOM = {  # layouts the thesis uses that minigrid does not register: id -> (rooms, size)
    "MiniGrid-MultiRoom-N7-S4-v0": (7, 4),
    "MiniGrid-MultiRoom-N10-S4-v0": (10, 4),
    "MiniGrid-MultiRoom-N7-S8-v0": (7, 8),
    "MiniGrid-MultiRoom-N12-S10-v0": (12, 10),
}
OPTIMAL_RETURNS = {  # median return of an optimal policy over levels (thesis Sec. 4.3.1, ch. 5)
    "MiniGrid-MultiRoom-N7-S4-v0": 0.77,
    "MiniGrid-MultiRoom-N10-S4-v0": 0.76,
    "MiniGrid-MultiRoom-N7-S8-v0": 0.65,
    "MiniGrid-KeyCorridorS3R3-v0": 0.9,
    "MiniGrid-KeyCorridorS4R3-v0": 0.9,
    "MiniGrid-ObstructedMaze-2Dlh-v0": 0.95,
}


def register_thesis_envs():
    for env_id, (rooms, size) in THESIS_MULTIROOM.items():
        if env_id not in gym.registry:
            gym.register(
                env_id,
                entry_point="minigrid.envs:MultiRoomEnv",
                kwargs={"minNumRooms": rooms, "maxNumRooms": rooms, "maxRoomSize": size},
            )


class FullStateKey(gym.Wrapper):
    """Adds info["state_key"]: the full grid, agent position/direction and carried object as bytes."""

    def _key(self):
        env = self.env.unwrapped
        carrying = env.carrying.encode() if env.carrying is not None else (0, 0, 0)
        extra = np.array([*env.agent_pos, env.agent_dir, *carrying], dtype=np.uint8)
        return env.grid.encode().tobytes() + extra.tobytes()

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        info["state_key"] = self._key()
        return obs, info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        info["state_key"] = self._key()
        return obs, reward, terminated, truncated, info


class FixedLevels(gym.Wrapper):
    """--num-levels K: every reset regenerates one of K fixed levels (thesis Fig. 5.10).

    A seeded reset (the vector env's first one) seeds the draw; the autoresets that follow draw
    the next level from it, so each env walks its own reproducible sequence over the K levels.
    """

    def __init__(self, env, level_seeds):
        super().__init__(env)
        self.level_seeds = [int(s) for s in level_seeds]
        self.draw = np.random.default_rng(0)

    def reset(self, *, seed=None, options=None):
        if seed is not None:
            self.draw = np.random.default_rng(seed)
        return self.env.reset(seed=self.level_seeds[self.draw.integers(len(self.level_seeds))], options=options)


def level_seeds(seed, num_levels):
    """The K level seeds of a run: drawn from the run's seed, so other seeds get other levels."""
    return np.random.SeedSequence(seed).generate_state(num_levels).tolist()


class LevelId(gym.Wrapper):
    """Adds info["level"] at every reset: a CRC32 of the initial grid and agent pose, the same for
    the same level whatever seed produced it (used to measure a buffer's diversity of levels)."""

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        env = self.env.unwrapped
        pose = np.array([*env.agent_pos, env.agent_dir], dtype=np.uint8).tobytes()
        info["level"] = zlib.crc32(env.grid.encode().tobytes() + pose)
        return obs, info


def make_env(env_id, idx, args, run_dir):
    def thunk():
        if args.capture_video and idx == 0:
            env = gym.make(env_id, render_mode="rgb_array")
            env = gym.wrappers.RecordVideo(env, os.path.join(run_dir, "videos"), disable_logger=True)
        else:
            env = gym.make(env_id)
        if args.num_levels > 0:
            env = FixedLevels(env, level_seeds(args.seed, args.num_levels))
        env = LevelId(env)
        env = ImgObsWrapper(env)  # the 7x7x3 egocentric view as raw integer codes
        if args.count_key == "grid":
            env = FullStateKey(env)
        return gym.wrappers.RecordEpisodeStatistics(env)

    return thunk


def make_envs(args, run_dir, num_envs=None, capture_video=None):
    num_envs = num_envs or args.num_envs
    env_args = args if capture_video is None else _replace(args, capture_video=capture_video)
    env_fns = [make_env(args.env_id, i, env_args, run_dir) for i in range(num_envs)]
    workers = min(args.env_workers, num_envs - 1)
    if workers > 0 and "fork" in mp.get_all_start_methods():
        envs = GroupedVectorEnv(env_fns, workers)
    else:
        envs = gym.vector.SyncVectorEnv(env_fns, autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)
    # The whole loop relies on SAME_STEP semantics (see the docstring): fail loudly otherwise.
    assert envs.metadata["autoreset_mode"] == gym.vector.AutoresetMode.SAME_STEP
    return envs


def _spin_recv(remote, spin_s):
    """Polls for up to spin_s before blocking: waking a sleeping process costs ~0.5 ms here,
    as long as stepping 8 MiniGrid envs, so a blocking handoff per step halves the speed."""
    deadline = time.perf_counter() + spin_s
    while not remote.poll() and time.perf_counter() < deadline:
        pass
    return remote.recv()


def _group_worker(remote, parent_remote, env_fns):
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the main process's to handle
    parent_remote.close()
    envs = gym.vector.SyncVectorEnv(env_fns, autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)
    try:
        while True:
            cmd, data = _spin_recv(remote, 0.005)
            if cmd == "step":
                remote.send(envs.step(data))
            elif cmd == "reset":
                remote.send(envs.reset(seed=data))
            else:
                break
    except EOFError:  # the main process went away
        pass
    finally:
        envs.close()


class GroupedVectorEnv(gym.vector.VectorEnv):
    """SyncVectorEnv semantics (SAME_STEP autoreset, same per-env seeds, same infos), with the
    envs split into groups: this process steps the first group while `workers` forked
    processes step the others, so both cores step envs during the rollout.

    Why not gymnasium's AsyncVectorEnv: it runs one process per env, and 16 processes on 2
    cores step MiniGrid (pure Python) slower than one SyncVectorEnv.
    """

    def __init__(self, env_fns, workers):
        ctx = mp.get_context("fork")  # env thunks are closures: fork needs no pickling
        bounds = np.linspace(0, len(env_fns), workers + 2).astype(int)
        self.slices = [slice(a, b) for a, b in zip(bounds[:-1], bounds[1:])]
        self.remotes, self.processes = [], []
        for sl in self.slices[1:]:
            remote, child = ctx.Pipe()
            p = ctx.Process(target=_group_worker, args=(child, remote, env_fns[sl]), daemon=True)
            p.start()
            child.close()
            self.remotes.append(remote)
            self.processes.append(p)
        self.local = gym.vector.SyncVectorEnv(env_fns[self.slices[0]], autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)
        self.num_envs = len(env_fns)
        self.single_observation_space = self.local.single_observation_space
        self.single_action_space = self.local.single_action_space
        self.metadata = dict(self.local.metadata)
        self.observation_space = gym.vector.utils.batch_space(self.single_observation_space, self.num_envs)
        self.action_space = gym.vector.utils.batch_space(self.single_action_space, self.num_envs)

    def _gather(self, results):
        infos = {}
        for sl, res in zip(self.slices, results):
            for j in range(sl.stop - sl.start):
                infos = self._add_info(infos, _info_of_env(res[-1], j), sl.start + j)
        return infos

    def reset(self, *, seed=None, options=None):
        seeds = seed if isinstance(seed, list) else [None if seed is None else seed + i for i in range(self.num_envs)]
        for remote, sl in zip(self.remotes, self.slices[1:]):
            remote.send(("reset", seeds[sl]))
        results = [self.local.reset(seed=seeds[self.slices[0]])] + [remote.recv() for remote in self.remotes]
        return np.concatenate([r[0] for r in results]), self._gather(results)

    def step(self, actions):
        for remote, sl in zip(self.remotes, self.slices[1:]):
            remote.send(("step", actions[sl]))
        results = [self.local.step(actions[self.slices[0]])]
        results += [_spin_recv(remote, 0.05) for remote in self.remotes]
        obs, rew, term, trunc = (np.concatenate([r[k] for r in results]) for k in range(4))
        return obs, rew, term, trunc, self._gather(results)

    def close_extras(self, **kwargs):
        for remote in self.remotes:
            try:
                remote.send(("close", None))
            except (BrokenPipeError, EOFError):
                pass
        for p in self.processes:
            p.join(timeout=5)
        self.local.close()


def _replace(args, **changes):
    return type(args)(**{**asdict(args), **changes})


def env_seeds(seed, num_envs, offset=0):
    """Env i gets seed + 10000 * i (as the thesis's code); offset moves a resumed run to new levels."""
    return [seed + 10000 * i + offset for i in range(num_envs)]


def split_autoreset(next_obs, terminated, truncated, infos):
    """SAME_STEP autoreset: returns (real next obs, per-env final info or None, done mask).

    For an env whose episode ended at this step, next_obs holds the reset observation and the
    real last one is infos["final_obs"][i]; every other env's real next obs is next_obs[i].
    """
    done = np.logical_or(terminated, truncated)
    real_next_obs = next_obs
    final_infos = [None] * len(done)
    if done.any():
        real_next_obs = next_obs.copy()
        for i in np.flatnonzero(done):
            real_next_obs[i] = infos["final_obs"][i]
            final_infos[i] = _info_of_env(infos["final_info"], i)
    return real_next_obs, final_infos, done


def _info_of_env(info, i):
    """Env i's entries of a batched (nested) vector-env info dict: those its '_key' masks set."""
    return {k: _info_of_env(v, i) if isinstance(v, dict) else v[i]
            for k, v in info.items() if not k.startswith("_") and info.get("_" + k, np.ones(i + 1, bool))[i]}


# [/shared:env] ------------------------------------------------------------------------------


# [shared:checks] ----------------------------------------------------------------------------
class ConfigError(Exception):
    """Bad input, reported as one line before any env or network is built."""


def check_common_args(args):
    register_thesis_envs()
    if args.env_id not in gym.registry:
        minigrid_ids = [i for i in gym.registry if i.startswith("MiniGrid-")]
        close = difflib.get_close_matches(args.env_id, minigrid_ids, n=3, cutoff=0.6)
        hint = f"; did you mean {', '.join(close)}?" if close else ""
        raise ConfigError(f"unknown env id '{args.env_id}'{hint}")
    entry = str(gym.registry[args.env_id].entry_point)
    if not entry.startswith("minigrid"):
        raise ConfigError(f"'{args.env_id}' is not a MiniGrid env; this script needs the 7x7x3 MiniGrid view")
    for name in ("num_envs", "num_steps", "minibatch_size", "update_epochs", "total_timesteps",
                 "checkpoint_interval"):
        if getattr(args, name) <= 0:
            raise ConfigError(f"--{name.replace('_', '-')} must be positive, got {getattr(args, name)}")
    for name in ("learning_rate", "adam_eps", "progress_interval"):
        if not getattr(args, name) > 0:
            raise ConfigError(f"--{name.replace('_', '-')} must be positive, got {getattr(args, name)}")
    for name in ("ent_coef", "vf_coef", "clip_coef", "max_grad_norm", "beta", "eval_episodes",
                 "torch_threads", "env_workers", "num_levels"):
        if getattr(args, name) < 0:
            raise ConfigError(f"--{name.replace('_', '-')} must not be negative, got {getattr(args, name)}")
    for name in ("gamma", "gae_lambda"):
        if not 0.0 <= getattr(args, name) <= 1.0:
            raise ConfigError(f"--{name.replace('_', '-')} must be in [0, 1], got {getattr(args, name)}")
    if args.target_kl is not None and args.target_kl <= 0:
        raise ConfigError(f"--target-kl must be positive, got {args.target_kl}")
    batch_size = args.num_envs * args.num_steps
    if batch_size % args.minibatch_size != 0:
        raise ConfigError(
            f"num_envs * num_steps = {batch_size} is not divisible by --minibatch-size {args.minibatch_size}"
        )
    if args.total_timesteps < batch_size:
        raise ConfigError(
            f"--total-timesteps {args.total_timesteps} is smaller than one batch (num_envs * num_steps = {batch_size})"
        )
    if args.optimal_return is not None and args.optimal_return <= 0:
        raise ConfigError(f"--optimal-return must be positive, got {args.optimal_return}")
    if args.resume is not None and not os.path.isfile(args.resume):
        raise ConfigError(f"--resume: no checkpoint file at '{args.resume}'")
    if args.capture_video:
        try:
            import moviepy  # noqa: F401  (RecordVideo needs it to write the files)
        except ImportError:
            raise ConfigError("--capture-video needs the optional package moviepy: pip install moviepy") from None
    if args.track:
        try:
            import wandb  # noqa: F401
        except ImportError:
            raise ConfigError("--track needs wandb: pip install wandb") from None


# [/shared:checks] ---------------------------------------------------------------------------


def check_args(args):
    check_common_args(args)
    if args.beta_decay_smoothness <= 0:
        raise ConfigError(f"--beta-decay-smoothness must be positive, got {args.beta_decay_smoothness}")
    if args.adaptive_window < 0:
        raise ConfigError(f"--adaptive-window must not be negative, got {args.adaptive_window}")
    if args.beta_schedule == "ngu" and args.num_envs < 2:
        raise ConfigError("--beta-schedule ngu needs at least 2 envs (one per beta)")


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


class Agent(nn.Module):
    """Actor-critic on the raw 7x7x3 codes (as floats, not divided by 255, as the thesis's code).

    default: shared conv trunk -> Linear 256 -> policy and value heads (thesis Fig. 4.4a).
    lightweight: separate actor and critic MLPs 147 -> 64 -> 64 (Fig. 4.4b, Table 4.4 "lw"),
    trained by one Adam (per-parameter, so the same as one Adam each, but the gradient norm
    is clipped over both together).
    extra_inputs > 0 appends that many scalars (the NGU beta) to the features.
    """

    def __init__(self, obs_shape, n_actions, network="default", extra_inputs=0):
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
            n_in = h * w * c + extra_inputs
            self.actor = nn.Sequential(
                layer_init(nn.Linear(n_in, 64)), nn.ReLU(),
                layer_init(nn.Linear(64, 64)), nn.ReLU(),
                layer_init(nn.Linear(64, n_actions), std=0.01),
            )
            self.critic = nn.Sequential(
                layer_init(nn.Linear(n_in, 64)), nn.ReLU(),
                layer_init(nn.Linear(64, 64)), nn.ReLU(),
                layer_init(nn.Linear(64, 1), std=1.0),
            )

    def forward(self, obs, extra=None):
        """obs: (B, 7, 7, 3) float; extra: (B, k) or None. Returns (logits, value)."""
        if self.network == "default":
            x = self.trunk(obs.permute(0, 3, 1, 2))
            if extra is not None:
                x = torch.cat([x, extra], dim=1)
            x = self.body(x)
            return self.actor(x), self.critic(x).squeeze(-1)
        x = obs.flatten(1)
        if extra is not None:
            x = torch.cat([x, extra], dim=1)
        return self.actor(x), self.critic(x).squeeze(-1)

    def get_value(self, obs, extra=None):
        return self.forward(obs, extra)[1]

    def get_action_and_value(self, obs, extra=None, action=None):
        logits, value = self.forward(obs, extra)
        dist = torch.distributions.Categorical(logits=logits)
        if action is None:
            action = dist.sample()
        return action, dist.log_prob(action), dist.entropy(), value


# [/shared:networks] -------------------------------------------------------------------------


# Intrinsic motivation: counts and beta schedules ---------------------------------------------
class CountBonus:
    """Lifelong counts N and per-env episodic counts N_ep over hashable state keys."""

    def __init__(self, num_envs, episodic_scaling="none"):
        self.counts = {}
        self.episodic = [{} for _ in range(num_envs)]
        self.episodic_scaling = episodic_scaling

    def __call__(self, keys, dones):
        """keys[i]: key of env i's next state s'; dones[i]: the episode ended with this step.

        Returns r_int (num_envs,) float32 after counting s' (lifelong and episodic).
        """
        r = np.empty(len(keys), dtype=np.float32)
        for i, key in enumerate(keys):
            n = self.counts.get(key, 0) + 1
            self.counts[key] = n
            bonus = 1.0 / math.sqrt(n)
            if self.episodic_scaling != "none":
                ep = self.episodic[i]
                n_ep = ep.get(key, 0) + 1
                ep[key] = n_ep
                if self.episodic_scaling == "ep":
                    bonus /= math.sqrt(n_ep)
                elif n_ep > 1:
                    bonus = 0.0
            r[i] = bonus
            if dones[i]:
                self.episodic[i].clear()
        return r


# [shared:beta] ------------------------------------------------------------------------------
def parametric_beta(t, F, K, A, B):
    """Eq. 4.7: a sigmoid decay from ~K at t=0 to ~A at t=F; B sets how smooth it is."""
    return A + (K - A) / (1.0 + np.exp(-16.0 * B * (1.0 - np.asarray(t, dtype=np.float64) / F))) ** 20


def ngu_betas(beta, num_envs, smoothness):
    """One fixed beta per env from the Eq. 4.7 curve with F = num_envs; the last env gets 0."""
    betas = parametric_beta(np.arange(num_envs), num_envs, beta, beta / 100.0, smoothness)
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


def combine_rewards(r_ext, r_int, beta, divide_by_one_plus_beta=False):
    """Eq. 2.25, r = r_ext + beta r_int; optionally divided by (1 + beta) as the thesis's code."""
    r = r_ext + beta * r_int
    return r / (1.0 + beta) if divide_by_one_plus_beta else r


# [/shared:beta] -----------------------------------------------------------------------------


# [shared:ppo] -------------------------------------------------------------------------------
def compute_gae(rewards, values, dones, bootstrap, next_value, gamma, gae_lambda):
    """GAE (Eq. 2.18) over a (T, N) rollout.

    dones[t]: the episode ended with step t (terminated or truncated). bootstrap[t]: for a
    truncated step, V(real last observation), else 0, so a truncation is bootstrapped and a
    true terminal is not. next_value: V(s_T) of the observation after the rollout.
    Returns (advantages, returns), both (T, N) float32.
    """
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


def explained_variance(y_pred, y_true):
    var_y = np.var(y_true)
    return float("nan") if var_y == 0 else float(1 - np.var(y_true - y_pred) / var_y)


def ppo_update(agent, optimizer, args, b, device):
    """Clipped-surrogate PPO over the flattened batch b (dict of tensors). Returns loss stats."""
    batch_size = b["obs"].shape[0]
    inds = np.arange(batch_size)
    clipfracs, approx_kls, old_approx_kls = [], [], []
    for _ in range(args.update_epochs):
        np.random.shuffle(inds)
        for start in range(0, batch_size, args.minibatch_size):
            mb = torch.as_tensor(inds[start:start + args.minibatch_size], device=device)
            extra = b["extra"][mb] if b["extra"] is not None else None
            _, newlogprob, entropy, newvalue = agent.get_action_and_value(
                b["obs"][mb], extra, b["actions"][mb]
            )
            logratio = newlogprob - b["logprobs"][mb]
            ratio = logratio.exp()
            with torch.no_grad():
                old_approx_kls.append((-logratio).mean().item())
                approx_kls.append(((ratio - 1) - logratio).mean().item())
                clipfracs.append(((ratio - 1.0).abs() > args.clip_coef).float().mean().item())
            mb_adv = b["advantages"][mb]
            if args.norm_adv:
                mb_adv = (mb_adv - mb_adv.mean()) / (mb_adv.std() + 1e-8)
            pg_loss = torch.max(
                -mb_adv * ratio, -mb_adv * torch.clamp(ratio, 1 - args.clip_coef, 1 + args.clip_coef)
            ).mean()
            if args.clip_vloss:
                v_unclipped = (newvalue - b["returns"][mb]) ** 2
                v_clipped = b["values"][mb] + torch.clamp(
                    newvalue - b["values"][mb], -args.clip_coef, args.clip_coef
                )
                v_loss = 0.5 * torch.max(v_unclipped, (v_clipped - b["returns"][mb]) ** 2).mean()
            else:
                v_loss = 0.5 * ((newvalue - b["returns"][mb]) ** 2).mean()
            entropy_loss = entropy.mean()
            loss = pg_loss - args.ent_coef * entropy_loss + v_loss * args.vf_coef
            optimizer.zero_grad()
            loss.backward()
            nn.utils.clip_grad_norm_(agent.parameters(), args.max_grad_norm)
            optimizer.step()
        if args.target_kl is not None and approx_kls[-1] > args.target_kl:
            break
    return {
        "losses/value_loss": v_loss.item(),
        "losses/policy_loss": pg_loss.item(),
        "losses/entropy": entropy_loss.item(),
        "losses/old_approx_kl": float(np.mean(old_approx_kls)),
        "losses/approx_kl": float(np.mean(approx_kls)),
        "losses/clipfrac": float(np.mean(clipfracs)),
    }


# [/shared:ppo] ------------------------------------------------------------------------------


# [shared:logging] ---------------------------------------------------------------------------
class OptimalTracker:
    """Frames to optimal (thesis Tables 4.2-4.5): the first global step at which the mean
    extrinsic return over the last 100 episodes reaches the optimal return, and 95% of it.
    Only full windows of 100 episodes count, so a few lucky early episodes do not."""

    def __init__(self, optimal_return, window=100):
        self.optimal = optimal_return
        self.returns = deque(maxlen=window)
        self.lengths = deque(maxlen=window)
        self.frames_to_optimal = None
        self.frames_to_95 = None
        self.episodes = 0

    def add(self, ret, length, global_step):
        self.returns.append(float(ret))
        self.lengths.append(int(length))
        self.episodes += 1
        if self.optimal is None or len(self.returns) < self.returns.maxlen:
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
        for k, v in state.items():
            setattr(self, k, deque(v, maxlen=100) if k in ("returns", "lengths") else v)


class RunLogger:
    """metrics.jsonl (one line per update, identical for the same seed on CPU), timing.jsonl
    (wall-clock figures, which never repeat), optional wandb, and the progress line."""

    def __init__(self, args, run_dir, resume):
        self.args = args
        mode = "a" if resume else "w"
        self.metrics = open(os.path.join(run_dir, "metrics.jsonl"), mode)
        self.timing = open(os.path.join(run_dir, "timing.jsonl"), mode)
        self.wandb = None
        if args.track:
            import wandb

            self.wandb = wandb.init(
                project=args.wandb_project_name, entity=args.wandb_entity, config=vars(args),
                name=os.path.basename(run_dir), dir=run_dir, resume="allow",
                id=os.path.basename(run_dir).replace("/", "_")[-128:],
            )
        self.start_time = time.time()
        self.last_progress = 0.0

    def log(self, global_step, metrics, timing):
        self.metrics.write(json.dumps({"global_step": global_step, **metrics}) + "\n")
        self.metrics.flush()
        self.timing.write(json.dumps({"global_step": global_step, **timing}) + "\n")
        self.timing.flush()
        if self.wandb is not None:
            self.wandb.log({**metrics, **timing}, step=global_step)

    def progress(self, global_step, sps, recent_return, force=False):
        now = time.time()
        if not force and now - self.last_progress < self.args.progress_interval:
            return
        self.last_progress = now
        total = self.args.total_timesteps
        eta = (total - global_step) / sps if sps > 0 else float("inf")
        eta_s = f"{int(eta // 60)}m{int(eta % 60):02d}s" if math.isfinite(eta) else "?"
        print(
            f"[{100.0 * global_step / total:5.1f}%] step {global_step:,}/{total:,} | {sps:,.0f} SPS"
            f" | ETA {eta_s} | return {recent_return:.3f}",
            flush=True,
        )

    def close(self, summary=None):
        self.metrics.close()
        self.timing.close()
        if self.wandb is not None:
            if summary:
                for k, v in summary.items():
                    if isinstance(v, (int, float)) or v is None:
                        self.wandb.summary[k] = v
            self.wandb.finish()


def save_checkpoint(path, state):
    """Atomic: a crash while writing never leaves a half-written checkpoint behind. Numpy arrays
    are stored as tensors, so the file loads with torch.load(weights_only=True): tensors,
    numbers, strings, lists and dicts only, no pickled code (a shared checkpoint runs nothing)."""
    tmp = path + ".tmp"
    torch.save(_to_safe(state), tmp)
    os.replace(tmp, path)


def load_checkpoint(path):
    try:
        return _from_safe(torch.load(path, weights_only=True))
    except pickle.UnpicklingError:
        raise ConfigError(f"--resume: {path} holds more than tensors, numbers, strings, lists and dicts "
                          "(written by an older version of this script?), so it is not loaded") from None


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


def rng_state():
    return {"python": random.getstate(), "numpy": np.random.get_state(), "torch": torch.get_rng_state()}


def set_rng_state(state):
    random.setstate(state["python"])
    np.random.set_state(state["numpy"])
    torch.set_rng_state(state["torch"])


class StopFlag:
    """Ctrl-C / SIGTERM set a flag; the loop stops at the end of the update in progress."""

    def __init__(self):
        self.stop = False
        self._old = {s: signal.signal(s, self._handler) for s in (signal.SIGINT, signal.SIGTERM)}

    def _handler(self, signum, frame):
        if self.stop:  # a second Ctrl-C stops at once
            raise KeyboardInterrupt
        self.stop = True
        print(f"signal {signum}: stopping after this update", flush=True)

    def restore(self):
        for s, h in self._old.items():
            signal.signal(s, h)


def evaluate(agent, args, run_dir, device, extra_fn, n_episodes):
    """Runs the final (stochastic) policy on new levels until n_episodes have finished."""
    n = min(args.num_envs, n_episodes)
    envs = make_envs(_replace(args, num_levels=0), run_dir, num_envs=n, capture_video=False)
    obs, _ = envs.reset(seed=env_seeds(args.seed + 1_000_000, n))
    returns, lengths = [], []
    while len(returns) < n_episodes:
        with torch.inference_mode():
            logits, _ = agent(torch.as_tensor(obs, device=device).float(), extra_fn(n))
            action = torch.distributions.Categorical(logits=logits).sample()
        obs, _, terminated, truncated, infos = envs.step(action.cpu().numpy())
        _, final_infos, _ = split_autoreset(obs, terminated, truncated, infos)
        for fi in final_infos:
            if fi is not None and "episode" in fi and len(returns) < n_episodes:
                returns.append(float(fi["episode"]["r"]))
                lengths.append(int(fi["episode"]["l"]))
    envs.close()
    return {"eval/episodic_return": float(np.mean(returns)), "eval/episodic_length": float(np.mean(lengths)),
            "eval/episodes": len(returns)}


# [/shared:logging] --------------------------------------------------------------------------


def train(args):
    # Setup ----------------------------------------------------------------------------------
    ckpt = load_checkpoint(args.resume) if args.resume else None
    if ckpt is not None:
        for key in ("env_id", "num_envs", "num_steps", "network", "beta_schedule", "episodic_scaling", "count_key", "num_levels"):
            if ckpt["args"][key] != getattr(args, key):
                raise ConfigError(f"--resume: the checkpoint has {key}={ckpt['args'][key]!r}, this run {getattr(args, key)!r}")
        run_dir = os.path.dirname(os.path.abspath(args.resume))
    else:
        run_name = args.run_name or f"{args.env_id}__{args.exp_name}__{args.seed}__{int(time.time())}"
        run_dir = os.path.join("runs", run_name)
        os.makedirs(run_dir, exist_ok=True)
    with open(os.path.join(run_dir, "config.json"), "w") as f:
        json.dump(vars(args), f, indent=2)
    optimal = args.optimal_return if args.optimal_return is not None else OPTIMAL_RETURNS.get(args.env_id)

    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    torch.backends.cudnn.deterministic = args.torch_deterministic
    # During the rollout the env workers need the other cores (their threads spin, and so do
    # torch's: two spinning pools on 2 cores run 3x slower); the update gets them all.
    update_threads = args.torch_threads or torch.get_num_threads()
    rollout_threads = max(1, update_threads - min(args.env_workers, args.num_envs - 1))
    torch.set_num_threads(rollout_threads)
    torch.distributions.Distribution.set_default_validate_args(False)  # checks cost ~30% of a forward
    device = torch.device("cuda" if torch.cuda.is_available() and args.cuda else "cpu")

    envs = make_envs(args, run_dir)
    obs_shape = envs.single_observation_space.shape
    n_actions = envs.single_action_space.n
    N, T = args.num_envs, args.num_steps
    batch_size = N * T

    ngu = args.beta_schedule == "ngu"
    agent = Agent(obs_shape, n_actions, args.network, extra_inputs=1 if ngu else 0).to(device)
    optimizer = torch.optim.Adam(agent.parameters(), lr=args.learning_rate, eps=args.adam_eps)

    # Intrinsic motivation state -----------------------------------------------------------------
    counter = CountBonus(N, args.episodic_scaling)
    adaptive = AdaptiveBeta(args.beta, N, args.adaptive_window)
    env_betas = ngu_betas(args.beta, N, args.beta_decay_smoothness) if ngu else None
    # The network sees beta_i / beta in [0, 1], so its input scale does not depend on beta.
    ngu_input = torch.as_tensor(env_betas / max(args.beta, 1e-12), device=device).unsqueeze(1) if ngu else None

    def extra_fn(n):  # the NGU beta fed to the network; evaluation uses the exploitative beta 0
        return torch.zeros(n, 1, device=device) if ngu else None

    tracker = OptimalTracker(optimal)
    global_step, update = 0, 0
    if ckpt is not None:
        agent.load_state_dict(ckpt["agent"])
        optimizer.load_state_dict(ckpt["optimizer"])
        counter.counts = ckpt["counts"]
        adaptive.load_state_dict(ckpt["adaptive"])
        tracker.load_state_dict(ckpt["tracker"])
        global_step, update = ckpt["global_step"], ckpt["update"]
        set_rng_state(ckpt["rng"])
    num_updates = args.total_timesteps // batch_size

    logger = RunLogger(args, run_dir, resume=ckpt is not None)
    stopper = StopFlag()

    def checkpoint():
        save_checkpoint(os.path.join(run_dir, "checkpoint.pt"), {
            "args": vars(args), "global_step": global_step, "update": update,
            "agent": agent.state_dict(), "optimizer": optimizer.state_dict(),
            "counts": counter.counts, "adaptive": adaptive.state_dict(),
            "tracker": tracker.state_dict(), "rng": rng_state(),
        })

    # Rollout storage: observations stay uint8 until the update.
    obs_buf = np.zeros((T, N) + obs_shape, dtype=np.uint8)
    actions_buf = np.zeros((T, N), dtype=np.int64)
    logprobs_buf = np.zeros((T, N), dtype=np.float32)
    values_buf = np.zeros((T, N), dtype=np.float32)
    r_ext_buf = np.zeros((T, N), dtype=np.float32)
    r_int_buf = np.zeros((T, N), dtype=np.float32)
    dones_buf = np.zeros((T, N), dtype=np.float32)
    trunc_value_buf = np.zeros((T, N), dtype=np.float32)  # V(real last obs) of truncated steps

    # A resumed run starts new episodes on new levels (episodes in flight are not saved).
    next_obs, infos = envs.reset(seed=env_seeds(args.seed, N, offset=7919 * update))
    start_step, start_time = global_step, time.time()
    stopped = False

    while update < num_updates and not stopped:
        update += 1
        if args.anneal_lr:
            optimizer.param_groups[0]["lr"] = (1.0 - (update - 1.0) / num_updates) * args.learning_rate
        step0 = global_step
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
            r_ext_buf[step] = reward
            dones_buf[step] = done
            if args.count_key == "grid":
                keys = [fi["state_key"] if fi is not None else infos["state_key"][i]
                        for i, fi in enumerate(final_infos)]
            else:
                keys = [o.tobytes() for o in real_next_obs]
            r_int_buf[step] = counter(keys, done)

            trunc_only = np.logical_and(truncated, np.logical_not(terminated))
            if trunc_only.any():
                idx = np.flatnonzero(trunc_only)
                with torch.inference_mode():
                    v = agent.get_value(torch.from_numpy(real_next_obs[idx]).to(device).float(),
                                        ngu_input[idx] if ngu else None)
                trunc_value_buf[step, idx] = v.cpu().numpy()
            for fi in final_infos:
                if fi is not None and "episode" in fi:
                    tracker.add(fi["episode"]["r"], fi["episode"]["l"], global_step)

        # Intrinsic coefficient beta and combined reward ---------------------------------------
        if args.beta_schedule == "static":
            beta = np.full((T, N), args.beta, dtype=np.float32)
        elif args.beta_schedule == "parametric":
            steps = step0 + N * np.arange(T)
            b = parametric_beta(steps, args.total_timesteps, args.beta, args.beta / 100.0, args.beta_decay_smoothness)
            beta = np.repeat(b[:, None], N, axis=1).astype(np.float32)
        elif args.beta_schedule == "adaptive":
            beta = np.repeat(adaptive(r_int_buf.sum(axis=0))[None, :], T, axis=0)
        else:
            beta = np.repeat(env_betas[None, :], T, axis=0)
        rewards = combine_rewards(r_ext_buf, r_int_buf, beta, args.divide_by_one_plus_beta)

        # Advantages ----------------------------------------------------------------------------
        with torch.inference_mode():
            next_value = agent.get_value(torch.from_numpy(next_obs).to(device).float(), ngu_input).cpu().numpy()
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
        torch.set_num_threads(update_threads)  # the env workers sleep now: use both cores
        stats = ppo_update(agent, optimizer, args, b, device)
        torch.set_num_threads(rollout_threads)

        # Logging ------------------------------------------------------------------------------
        sps = (global_step - start_step) / max(time.time() - start_time, 1e-9)
        metrics = {
            "update": update,
            "charts/episodic_return": tracker.mean_return(),
            "charts/episodic_length": tracker.mean_length(),
            "charts/episodes": tracker.episodes,
            "charts/learning_rate": optimizer.param_groups[0]["lr"],
            "charts/intrinsic_reward": float(r_int_buf.mean()),
            "charts/extrinsic_reward": float(r_ext_buf.mean()),
            "charts/beta": float(beta.mean()),
            "charts/unique_states": len(counter.counts),
            **stats,
            "losses/explained_variance": explained_variance(values_buf.reshape(-1), returns.reshape(-1)),
        }
        logger.log(global_step, metrics, {"charts/SPS": sps, "time/elapsed_s": time.time() - logger.start_time})
        logger.progress(global_step, sps, tracker.mean_return(), force=update == num_updates)
        stopped = stopper.stop
        if args.save_model and (update % args.checkpoint_interval == 0 or update == num_updates):
            checkpoint()
    stopper.restore()
    envs.close()

    # End of run ---------------------------------------------------------------------------------
    if stopped and not (args.save_model and update % args.checkpoint_interval == 0):
        checkpoint()  # an interrupted run can always be resumed
    eval_stats = {}
    if args.eval_episodes > 0 and not stopped:
        eval_stats = evaluate(agent, args, run_dir, device, extra_fn, args.eval_episodes)
        logger.log(global_step, eval_stats, {})
    summary = {
        "run_dir": run_dir,
        "env_id": args.env_id,
        "seed": args.seed,
        "global_step": global_step,
        "total_timesteps": args.total_timesteps,
        "updates": update,
        "episodes": tracker.episodes,
        "interrupted": stopped,
        "final_episodic_return": tracker.mean_return(),
        "optimal_return": optimal,
        "frames_to_optimal": tracker.frames_to_optimal,
        "frames_to_95_optimal": tracker.frames_to_95,
        "unique_states": len(counter.counts),
        "wall_time_s": time.time() - logger.start_time,
        "SPS": (global_step - start_step) / max(time.time() - start_time, 1e-9),
        **eval_stats,
    }
    with open(os.path.join(run_dir, "summary.json"), "w") as f:
        json.dump(summary, f, indent=2)
    logger.close(summary)
    return summary


def main(argv=None):
    args = tyro.cli(Args, args=argv)
    try:
        check_args(args)
        return train(args)
    except ConfigError as e:
        print(f"{os.path.basename(sys.argv[0])}: error: {e}", file=sys.stderr)
        sys.exit(2)


if __name__ == "__main__":
    main()
