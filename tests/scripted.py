"""Scripted stand-ins for the games: envs whose episodes, rewards and observations a test
chooses, so that what the training loop should feed each part can be worked out by hand.

MiniGrid: `ScriptedEnv` plays a list of episodes (cycled). An episode is a list of state ids
(the reset state first), the extrinsic reward of each step and how it ends. The 7x7x3
observation carries the state id in obs[0, 0, 0] and the env's tag in obs[0, 0, 1], so a
test can read back which state any observation is. Each env logs the actions it was given.

ViZDoom: `ScriptedDoom` does the same for ppo_hetero_centralized (4 stacked 42x42 frames, the
info keys x, y, shortcut and irreproducible of MyWayHome).
"""
import gymnasium as gym
import numpy as np


def episode(states, rewards=None, end="terminal", level=0):
    rewards = [0.0] * (len(states) - 1) if rewards is None else list(rewards)
    assert len(rewards) == len(states) - 1 and end in ("terminal", "truncated")
    return {"states": list(states), "rewards": rewards, "end": end, "level": level}


def view(state, tag):
    obs = np.zeros((7, 7, 3), np.uint8)
    obs[0, 0, 0], obs[0, 0, 1] = state, tag
    return obs


def decode(obs):
    """(tag, state) of one observation (numpy or torch, uint8 or float)."""
    o = np.asarray(obs)
    return int(o[0, 0, 1]), int(o[0, 0, 0])


class Scripted(gym.Env):
    """Plays a list of episodes (cycled) and logs the actions it was given; a subclass says what
    a state looks like (_out), which list holds the episode's states (path) and what a step pays."""

    path = "states"

    def __init__(self, episodes, tag, observation_space, n_actions):
        self.episodes, self.tag = episodes, tag
        self.observation_space, self.action_space = observation_space, gym.spaces.Discrete(n_actions)
        self.actions = []  # every action this env was given, in order
        self.n_episode = -1

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.n_episode += 1
        self.ep = self.episodes[self.n_episode % len(self.episodes)]
        self.t = 0
        return self._out()

    def step(self, action):
        self.actions.append(int(action))
        self.t += 1
        obs, info = self._out()
        end = self.t == len(self.ep[self.path]) - 1
        terminal = end and self.ep["end"] == "terminal"
        return obs, self._reward(terminal), terminal, end and self.ep["end"] == "truncated", info


class ScriptedEnv(Scripted):
    def __init__(self, episodes, tag):
        super().__init__(episodes, tag, gym.spaces.Box(0, 255, (7, 7, 3), np.uint8), 7)

    def _out(self):
        s = self.ep["states"][self.t]
        return view(s, self.tag), {"level": self.ep["level"], "state_key": bytes([self.tag, s, 99])}

    def _reward(self, terminal):
        return self.ep["rewards"][self.t - 1]


def timeline(episodes, steps):
    """What env sees over `steps` steps: per step (s, s', reward, terminal, truncated, level of s)."""
    out, n, t = [], 0, 0
    while len(out) < steps:
        ep = episodes[n % len(episodes)]
        s, s2 = ep["states"][t], ep["states"][t + 1]
        last = t + 1 == len(ep["states"]) - 1
        out.append((s, s2, ep["rewards"][t], last and ep["end"] == "terminal", last and ep["end"] == "truncated",
                    ep["level"]))
        t += 1
        if last:
            n, t = n + 1, 0
    return out


class Scripts:
    """monkeypatches module.make_env so that env i plays scripts[i] with tag i + 1; keeps the
    training envs (the first ones built for each index) to read their actions back."""

    def __init__(self, module, monkeypatch, scripts):
        self.scripts, self.built = scripts, {}

        def make_env(env_id, idx, args, run_dir):
            def thunk():
                env = ScriptedEnv(scripts[idx], idx + 1)
                self.built.setdefault(idx, env)
                return gym.wrappers.RecordEpisodeStatistics(env)
            return thunk

        monkeypatch.setattr(module, "make_env", make_env)

    def actions(self, steps):
        """(steps, N) array of the actions each training env was given."""
        return np.array([self.built[i].actions[:steps] for i in range(len(self.scripts))]).T

    def timelines(self, steps):
        return [timeline(s, steps) for s in self.scripts]


def gae_by_hand(rewards, values, terminal, truncated, v_final, v_after, gamma, lam):
    """GAE written out step by step: delta_t = r_t + gamma V(s_{t+1}) - V(s_t), where V(s_{t+1})
    is 0 after a terminal, V(real last obs) after a truncation, and the sum stops at either."""
    T, N = rewards.shape
    adv = np.zeros((T, N))
    for i in range(N):
        running = 0.0
        for t in reversed(range(T)):
            if terminal[t, i]:
                v_next, cont = 0.0, 0.0
            elif truncated[t, i]:
                v_next, cont = v_final[t, i], 0.0
            else:
                v_next, cont = (values[t + 1, i] if t + 1 < T else v_after[i]), 1.0
            running = rewards[t, i] + gamma * v_next - values[t, i] + gamma * lam * cont * running
            adv[t, i] = running
    return adv


# ViZDoom -------------------------------------------------------------------------------------
def frames(state, tag):
    """A (4, 42, 42) stack whose newest frame names (tag, state)."""
    obs = np.zeros((4, 42, 42), np.float32)
    obs[-1, 0, 0], obs[-1, 0, 1] = state / 100.0, tag / 100.0
    obs[-1, 5:10, 5:10] = (state % 7) / 7.0  # something for the convolutions to see
    return obs


def decode_frames(obs):
    o = np.asarray(obs)
    return int(round(o[-1, 0, 1] * 100)), int(round(o[-1, 0, 0] * 100))


def doom_episode(cells, end="terminal", irreproducible=(), shortcut=()):
    """cells: the (x cell, y cell) of the reset state and after each step; the agent stands in the
    middle of each 32-unit cell. irreproducible/shortcut: the steps (1-based) whose info says so."""
    return {"cells": list(cells), "end": end, "irreproducible": set(irreproducible),
            "shortcut": set(shortcut)}


class ScriptedDoom(Scripted):
    path = "cells"

    def __init__(self, episodes, tag, n_actions):
        super().__init__(episodes, tag, gym.spaces.Box(0.0, 1.0, (4, 42, 42), np.float32), n_actions)

    def _out(self):
        cx, cy = self.ep["cells"][self.t]
        x, y = 160.0 + 32 * cx + 16, -976.0 + 32 * cy + 16  # ph.cell_of's origin (MAP_X0, MAP_Y0)
        return frames(10 * self.n_episode % 50 + self.t, self.tag), {
            "x": x, "y": y, "shortcut": self.t in self.ep["shortcut"],
            "irreproducible": self.t in self.ep["irreproducible"]}

    def _reward(self, terminal):
        return 1.0 if terminal else 0.0  # the goal
