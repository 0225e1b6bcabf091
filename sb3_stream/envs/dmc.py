"""
DeepMind Control Suite tasks through shimmy, with flat float32 observations for SB3's ``MlpPolicy``.

``gymnasium.make("dm_control/<domain>-<task>-v0")`` (after ``import shimmy``) gives a ``Dict``
observation of float64 arrays and no ``TimeLimit``: the dm_control task ends the episode itself
(``truncated=True`` after 1000 steps for the suite's standard 20 s tasks). :func:`make_dmc_env`
flattens the ``Dict`` in key order (gymnasium's ``FlattenObservation``), casts it to float32 and adds
a ``TimeLimit`` at the task's own step limit, so ``env.spec.max_episode_steps`` tells the time feature
the episode length.
"""

from __future__ import annotations

import math
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.wrappers import FlattenObservation, TimeLimit

DMC_EXTRA_HINT = "dm_control / shimmy are not installed: install them with `pip install sb3-stream[dmc]`"


class Float32Observation(gym.ObservationWrapper[np.ndarray, Any, np.ndarray]):
    """
    Cast a ``Box`` observation to float32 (the bounds are cast too, without gymnasium's precision warning).

    :param env: an environment with a ``Box`` observation space
    """

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        space = env.observation_space
        if not isinstance(space, spaces.Box):
            raise TypeError(f"Float32Observation needs a Box observation space, got {space}")
        self.observation_space = spaces.Box(
            low=space.low.astype(np.float32), high=space.high.astype(np.float32), shape=space.shape, dtype=np.float32
        )

    def observation(self, observation: np.ndarray) -> np.ndarray:
        """
        :param observation: the observation of the wrapped environment
        :return: the same values as float32
        """
        return np.asarray(observation, dtype=np.float32)


def _register_dmc() -> None:
    try:
        import shimmy  # noqa: F401  (registers the dm_control/... ids)
    except ImportError as error:
        raise ImportError(DMC_EXTRA_HINT) from error


def _dm_control_step_limit(env: gym.Env) -> int | None:
    """The step limit of the wrapped dm_control environment, or ``None`` if it has none / is not found."""
    dm_env = getattr(env.unwrapped, "_env", None)
    limit = getattr(dm_env, "_step_limit", None)
    if limit is None or not math.isfinite(limit):
        return None
    return int(limit)


def make_dmc_env(env_id: str, max_episode_steps: int | None = None, **kwargs: Any) -> gym.Env:
    """
    Build a DeepMind Control Suite task with a flat float32 observation vector.

    :param env_id: a shimmy id, e.g. ``"dm_control/cheetah-run-v0"``
    :param max_episode_steps: time limit in steps (default: the task's own limit, 1000 for the suite's
        standard tasks)
    :param kwargs: passed to ``gymnasium.make`` (e.g. ``task_kwargs``, ``render_mode``)
    :return: the environment; observations float32 vectors, actions in the task's ``Box``
    """
    if not env_id.startswith("dm_control/"):
        raise ValueError(f"Unknown DM Control id {env_id!r}: expected 'dm_control/<domain>-<task>-v0'")
    _register_dmc()
    if env_id not in gym.registry:
        raise ValueError(
            f"Unknown DM Control id {env_id!r}: expected a registered 'dm_control/<domain>-<task>-v0' id, "
            "e.g. 'dm_control/cheetah-run-v0'"
        )
    env = gym.make(env_id, **kwargs)
    limit = max_episode_steps if max_episode_steps is not None else _dm_control_step_limit(env)
    if limit is not None:
        if limit < 1:
            raise ValueError(f"Invalid max_episode_steps={limit!r}: expected a positive integer")
        env = TimeLimit(env, max_episode_steps=limit)
    if isinstance(env.observation_space, gym.spaces.Dict):
        env = FlattenObservation(env)
    return Float32Observation(env)
