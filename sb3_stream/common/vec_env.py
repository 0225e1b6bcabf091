"""A lean VecEnv for the stream algorithms' single environment."""

from __future__ import annotations

import numpy as np
from gymnasium import spaces
from stable_baselines3.common.vec_env import DummyVecEnv
from stable_baselines3.common.vec_env.base_vec_env import VecEnvStepReturn


class StreamVecEnv(DummyVecEnv):
    """
    ``DummyVecEnv`` with a lean ``step_wait`` for Box observations: the same results (auto-reset,
    ``terminal_observation``, ``TimeLimit.truncated``), without deep-copying the info dicts and the
    observation buffers every step (gymnasium environments return a fresh info dict per step, and the
    observation is copied once into a new array). Other observation spaces use ``DummyVecEnv``'s path.

    :param env_fns: functions that create the environments
    """

    def step_wait(self) -> VecEnvStepReturn:
        space = self.observation_space
        if not isinstance(space, spaces.Box):
            return super().step_wait()
        obs_out = np.empty((self.num_envs, *space.shape), dtype=space.dtype)
        rewards = np.empty((self.num_envs,), dtype=np.float32)
        dones = np.empty((self.num_envs,), dtype=bool)
        infos = []
        for i, env in enumerate(self.envs):
            obs, reward, terminated, truncated, info = env.step(self.actions[i])
            done = terminated or truncated
            info["TimeLimit.truncated"] = truncated and not terminated
            if done:
                info["terminal_observation"] = obs
                obs, self.reset_infos[i] = env.reset()
            obs_out[i] = obs
            rewards[i] = reward
            dones[i] = done
            infos.append(info)
        return obs_out, rewards, dones, infos
