"""
Environment helpers for the stream-x experiments: MinAtar, Atari, DeepMind Control and the ETT
time-series prediction task. The optional simulators (``minatar``, ``ale_py``, ``shimmy``) are imported
only when an environment that needs them is built.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym

from sb3_stream.envs.atari import is_atari_env_id, make_atari_env
from sb3_stream.envs.dmc import make_dmc_env
from sb3_stream.envs.ett import ETTStreamEnv, ett_discounted_returns, load_ett_csv
from sb3_stream.envs.minatar import MINATAR_GAMES, MinAtarObservation, make_minatar_env, minatar_env_id

__all__ = [
    "MINATAR_GAMES",
    "ETTStreamEnv",
    "MinAtarObservation",
    "ett_discounted_returns",
    "is_atari_env_id",
    "load_ett_csv",
    "make_atari_env",
    "make_dmc_env",
    "make_env",
    "make_minatar_env",
    "minatar_env_id",
]


def make_env(env_id: str, **kwargs: Any) -> gym.Env:
    """
    Build an environment with the preprocessing the stream-x paper uses for its family:

    - ``"MinAtar/..."`` → :func:`make_minatar_env` (float32 channels-first grids);
    - ``"ALE/..."`` or ``"...NoFrameskip-v4"`` → :func:`make_atari_env` (paper's Atari preprocessing);
    - ``"dm_control/..."`` → :func:`make_dmc_env` (flat float32 observations, time limit);
    - anything else → ``gymnasium.make``.

    :param env_id: a gymnasium id
    :param kwargs: passed to the chosen builder
    :return: the environment
    """
    if not isinstance(env_id, str):
        raise TypeError(f"env_id must be a gymnasium id string, got {type(env_id).__name__}")
    if env_id.startswith("MinAtar/"):
        return make_minatar_env(env_id, **kwargs)
    if is_atari_env_id(env_id):
        return make_atari_env(env_id, **kwargs)
    if env_id.startswith("dm_control/"):
        return make_dmc_env(env_id, **kwargs)
    return gym.make(env_id, **kwargs)
