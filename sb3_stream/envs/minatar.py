"""
MinAtar environments (Young & Tian, 2019) for the stream-x algorithms.

MinAtar's gymnasium envs (``minatar.gym``) emit boolean ``(10, 10, C)`` grids declared as a
``Box(False, True, dtype=bool)``; SB3 does not treat that as an image space (``CnnPolicy`` /
``NatureCNN`` reject it). :class:`MinAtarObservation` turns it into a float32 channels-first
``(C, 10, 10)`` ``Box(0, 1)``, the input of :class:`sb3_stream.common.torch_layers.MinAtarCNN`.
MinAtar's own defaults are kept (sticky actions with probability 0.1, difficulty ramping); pass
``sticky_action_prob=...`` / ``difficulty_ramping=...`` to change them.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

#: The five MinAtar games.
MINATAR_GAMES = ("asterix", "breakout", "freeway", "seaquest", "space_invaders")

MINATAR_EXTRA_HINT = "MinAtar is not installed: install it with `pip install sb3-stream[minatar]`"


def _register_minatar() -> None:
    try:
        import minatar.gym
    except ImportError as error:
        raise ImportError(MINATAR_EXTRA_HINT) from error
    if "MinAtar/Breakout-v1" not in gym.registry:
        minatar.gym.register_envs()


def minatar_env_id(game: str, minimal_action_set: bool | None = None) -> str:
    """
    The gymnasium id of a MinAtar game.

    :param game: a game name (``"breakout"``, ``"space_invaders"``, ``"SpaceInvaders"``, ...) or an id
        such as ``"MinAtar/Breakout-v1"`` (returned unchanged)
    :param minimal_action_set: for a game name, ``True`` (default) gives the ``-v1`` id (the game's
        minimal action set) and ``False`` the ``-v0`` id (all 6 actions). Must be left ``None`` with an id.
    :return: the id, e.g. ``"MinAtar/Breakout-v1"``
    """
    if game.startswith("MinAtar/"):
        if minimal_action_set is not None:
            raise ValueError(
                f"minimal_action_set={minimal_action_set!r} conflicts with the full id {game!r}: "
                "the id's version chooses the action set (-v0: all actions, -v1: minimal set)"
            )
        return game
    key = game.lower().replace("-", "_")
    if key == "spaceinvaders":
        key = "space_invaders"
    if key not in MINATAR_GAMES:
        raise ValueError(
            f"Unknown MinAtar game {game!r}: expected one of {', '.join(MINATAR_GAMES)} "
            "or an id like 'MinAtar/Breakout-v1'"
        )
    version = 0 if minimal_action_set is False else 1
    return f"MinAtar/{key.title().replace('_', '')}-v{version}"


class MinAtarObservation(gym.ObservationWrapper[np.ndarray, int, np.ndarray]):
    """
    Convert MinAtar's boolean ``(10, 10, C)`` grid into a float32 channels-first ``(C, 10, 10)`` array
    of 0s and 1s with a ``Box(0, 1)`` space.

    :param env: a MinAtar environment (observation space ``Box`` of shape ``(H, W, C)``)
    """

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        space = env.observation_space
        if not isinstance(space, spaces.Box) or len(space.shape) != 3:
            raise ValueError(f"MinAtarObservation needs a Box observation space of shape (H, W, C), got {space}")
        height, width, n_channels = space.shape
        self.observation_space = spaces.Box(low=0.0, high=1.0, shape=(n_channels, height, width), dtype=np.float32)

    def observation(self, observation: np.ndarray) -> np.ndarray:
        """
        :param observation: boolean grid of shape ``(H, W, C)``
        :return: float32 array of shape ``(C, H, W)``
        """
        return np.ascontiguousarray(np.transpose(observation, (2, 0, 1)), dtype=np.float32)


def make_minatar_env(
    game: str,
    minimal_action_set: bool | None = None,
    max_episode_steps: int | None = None,
    **kwargs: Any,
) -> gym.Env:
    """
    Build a MinAtar environment with float32 channels-first observations.

    :param game: a game name (``"breakout"``, ``"asterix"``, ``"freeway"``, ``"seaquest"``,
        ``"space_invaders"``) or an id such as ``"MinAtar/Breakout-v1"``
    :param minimal_action_set: see :func:`minatar_env_id` (default for a game name: minimal set, ``-v1``)
    :param max_episode_steps: optional time limit (MinAtar registers none)
    :param kwargs: passed to ``gymnasium.make`` (e.g. ``sticky_action_prob``, ``difficulty_ramping``,
        ``render_mode``)
    :return: the wrapped environment, observations ``(C, 10, 10)`` float32 in ``{0, 1}``
    """
    env_id = minatar_env_id(game, minimal_action_set)
    _register_minatar()
    if env_id not in gym.registry:
        raise ValueError(
            f"Unknown MinAtar id {env_id!r}: expected 'MinAtar/<Game>-v0' or '-v1' for one of {MINATAR_GAMES}"
        )
    env = gym.make(env_id, max_episode_steps=max_episode_steps, **kwargs)
    return MinAtarObservation(env)
