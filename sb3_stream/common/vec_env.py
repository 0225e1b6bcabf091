"""A lean VecEnv for the stream algorithms' single environment."""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces
from stable_baselines3.common.vec_env import DummyVecEnv
from stable_baselines3.common.vec_env.base_vec_env import VecEnvObs, VecEnvStepReturn


def rng_state(env: Any) -> dict[str, Any] | None:
    """
    A copy of the state of the env's own random generators, or ``None`` when it has none that this knows:
    gymnasium's ``env.unwrapped.np_random`` (MuJoCo, classic control, ...) and MinAtar's
    ``env.unwrapped.game.random`` (a ``RandomState`` that drives its resets and its dynamics). Cheap (it is
    taken at every episode end); its arrays become lists in JSON (``json.dumps(..., default=to_list)``).
    """
    unwrapped = getattr(env, "unwrapped", env)
    state: dict[str, Any] = {}
    generator = getattr(unwrapped, "_np_random", None)
    if isinstance(generator, np.random.Generator):
        state["np_random"] = generator.bit_generator.state  # (a new dict at every call)
    game_random = getattr(getattr(unwrapped, "game", None), "random", None)
    if isinstance(game_random, np.random.RandomState):
        state["game_random"] = game_random.get_state(legacy=False)  # (with a copy of the key array)
    return state or None


def to_list(value: Any) -> Any:
    """``json.dumps`` default for the arrays in :func:`rng_state`."""
    if isinstance(value, np.ndarray):
        return value.tolist()
    raise TypeError(f"{type(value).__name__} is not JSON serializable")


def set_rng_state(env: Any, state: dict[str, Any]) -> None:
    """Put the env's random generators in ``state`` (what :func:`rng_state` returned)."""
    unwrapped = env.unwrapped
    if "np_random" in state:
        saved = state["np_random"]
        generator = np.random.Generator(getattr(np.random, saved["bit_generator"])())
        generator.bit_generator.state = saved
        unwrapped.np_random = generator
    if "game_random" in state:
        saved = state["game_random"]
        key = np.asarray(saved["state"]["key"], dtype=np.uint32)
        game = unwrapped.game
        game.random.set_state({**saved, "state": {**saved["state"], "key": key}})
        if hasattr(game, "env"):
            game.env.random = game.random  # shared, as MinAtar's own seed() makes it


class StreamVecEnv(DummyVecEnv):
    """
    ``DummyVecEnv`` with a lean ``step_wait`` for Box observations: the same results (auto-reset,
    ``terminal_observation``, ``TimeLimit.truncated``), without deep-copying the info dicts and the
    observation buffers every step (gymnasium environments return a fresh info dict per step, and the
    observation is copied once into a new array). Other observation spaces use ``DummyVecEnv``'s path.

    It also keeps, per env, the state of the env's generator just before its last reset
    (:attr:`pre_reset_rng`): with it, an env whose randomness is its ``np_random`` (MuJoCo, classic control,
    MinAtar) can redo that reset exactly, which is what an exact resume from a checkpoint needs.

    :param env_fns: functions that create the environments
    """

    def __init__(self, env_fns: list[Any]) -> None:
        super().__init__(env_fns)
        #: per env, :func:`rng_state` right before its last reset (None: not recorded / no np_random)
        self.pre_reset_rng: list[dict[str, Any] | None] = [None] * self.num_envs

    def reset(self) -> VecEnvObs:
        for i, env in enumerate(self.envs):
            self.pre_reset_rng[i] = None if self._seeds[i] is not None else rng_state(env)
        return super().reset()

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
                self.pre_reset_rng[i] = rng_state(env)
                obs, self.reset_infos[i] = env.reset()
            obs_out[i] = obs
            rewards[i] = reward
            dones[i] = done
            infos.append(info)
        return obs_out, rewards, dones, infos
