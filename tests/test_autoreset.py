"""split_autoreset on a tiny env whose episode ends are known (the training loops: test_loops.py)."""
import gymnasium as gym
import numpy as np
import pytest

import ppo_counts as pc


class TinyEnv(gym.Env):
    """obs[0, 0, 0] = steps taken in the episode; ends after `length` steps, by a terminal
    (terminate=True) or a truncation."""

    def __init__(self, length, terminate):
        self.length, self.terminate = length, terminate
        self.observation_space = gym.spaces.Box(0, 255, (7, 7, 3), np.uint8)
        self.action_space = gym.spaces.Discrete(7)

    def _obs(self):
        obs = np.zeros((7, 7, 3), np.uint8)
        obs[0, 0, 0] = self.t
        return obs

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return self._obs(), {}

    def step(self, action):
        self.t += 1
        end = self.t == self.length
        return self._obs(), 0.0, end and self.terminate, end and not self.terminate, {}


def tiny_env_fn(env_id, idx, args, run_dir):
    # env 0, 2, ...: terminal after 5 steps; env 1, 3, ...: truncated after 7
    return lambda: gym.wrappers.RecordEpisodeStatistics(TinyEnv(5, True) if idx % 2 == 0 else TinyEnv(7, False))


def test_split_autoreset_gives_real_last_obs(monkeypatch, tmp_path):
    monkeypatch.setattr(pc, "make_env", tiny_env_fn)
    envs = pc.make_envs(pc.Args(num_envs=2), str(tmp_path))
    assert isinstance(envs, gym.vector.SyncVectorEnv) and envs.metadata["autoreset_mode"] == gym.vector.AutoresetMode.SAME_STEP
    obs, _ = envs.reset(seed=[0, 1])
    ends = []
    for t in range(1, 15):
        obs, _, term, trunc, infos = envs.step(np.zeros(2, np.int64))
        real, final_infos, done = pc.split_autoreset(obs, term, trunc, infos)
        for i in np.flatnonzero(done):
            ends.append((t, i, bool(term[i]), bool(trunc[i])))
            assert real[i, 0, 0, 0] == (5 if i == 0 else 7)  # the real last observation
            assert obs[i, 0, 0, 0] == 0  # the reset observation of the next episode
            assert final_infos[i]["episode"]["l"] == (5 if i == 0 else 7)
        for i in np.flatnonzero(~done):
            assert real[i, 0, 0, 0] == obs[i, 0, 0, 0] and final_infos[i] is None
    envs.close()
    assert ends == [(5, 0, True, False), (7, 1, False, True), (10, 0, True, False), (14, 1, False, True)]
