"""
Atari 2600 environments preprocessed as in the stream-x paper (Appendix F, "Atari"): the setup of
Hessel et al. (2018) without reward clipping and without dividing the pixels by 255.

:func:`make_atari_env` builds *one* environment (SB3's ``make_atari_env`` builds a VecEnv and clips
rewards). The wrapper chain, innermost first, composed from gymnasium / ``ale_py`` and SB3's
``stable_baselines3.common.atari_wrappers``:

1. ``gymnasium.make(env_id, frameskip=1, repeat_action_probability=0.0)`` — raw frames, no
   frame skipping inside ALE and sticky actions off by default (``repeat_action_probability``
   turns on ALE's per-frame sticky actions, Machado et al., 2018). ``ALE/<Game>-v5`` ids and
   ``<Game>NoFrameskip-v4`` ids are both accepted. ALE truncates an episode after 108,000 frames
   (30 minutes of play), the limit of Hessel et al.
2. ``Monitor`` — innermost, so its episode statistics (``info["episode"]``, what SB3's logger and
   ``EvalCallback`` report) are true game scores: the unclipped sum of rewards over all lives,
   one episode per game over.
3. ``NoopResetEnv(noop_max=30)`` — a random number of no-op frames at the start of each game
   (SB3 draws it uniformly in ``[1, noop_max]``).
4. ``MaxAndSkipEnv(skip=4)`` — every action is repeated 4 frames, rewards are summed and the
   observation is the pixel-wise max of the last 2 frames.
5. ``EpisodicLifeEnv`` — losing a life returns ``terminated=True`` (the agent's episode ends and
   its eligibility traces are cut), but the game is only reset on a true game over; otherwise
   ``reset()`` continues the game with a no-op step.
6. ``FireResetEnv`` — only for games whose second action is ``FIRE``: the game is started by
   pressing ``FIRE`` (then action 2) on every reset, including the resets after a lost life. The
   paper's text speaks of taking "a random action" in these games; this follows SB3 / the
   usual DQN preprocessing that the paper says it reproduces.
7. ``WarpFrame(84, 84)`` — RGB to grayscale, then resized to 84×84 (``cv2.INTER_AREA``).
8. ``ReshapeObservation((84, 84))`` + ``FrameStackObservation(4)`` — the last 4 frames stacked
   *channels first*: observations are ``uint8`` arrays of shape ``(4, 84, 84)``. At a reset the stack
   is filled with copies of the first frame.

Rewards are never clipped and pixels are left in ``[0, 255]``: the stream-x algorithms normalize
observations and scale rewards with running statistics instead. With SB3, use
``normalize_images=False`` in ``policy_kwargs`` so the policy does not divide by 255 either.

Differences from SB3's ``AtariWrapper`` (+ ``VecFrameStack``, as built by its ``make_atari_env``):

- no ``ClipRewardEnv`` (SB3 clips rewards to ``{-1, 0, 1}`` by default);
- ``Monitor`` sits below all the preprocessing here, as in SB3's ``make_atari_env``, but this
  function returns a single ``gymnasium.Env``, not a VecEnv;
- frames are stacked inside the env, channels first, so the observation space already is
  ``(4, 84, 84)`` and neither ``VecFrameStack`` nor ``VecTransposeImage`` is needed (``VecFrameStack``
  would zero-pad at a reset where this repeats the first frame);
- sticky actions are off by default and, when on, use ALE's own per-frame implementation instead of
  SB3's ``StickyActionEnv`` (per agent step);
- the pixels are never scaled (SB3 leaves that to the policy's ``normalize_images=True``).
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
from gymnasium.wrappers import FrameStackObservation, ReshapeObservation
from stable_baselines3.common.atari_wrappers import (
    EpisodicLifeEnv,
    FireResetEnv,
    MaxAndSkipEnv,
    NoopResetEnv,
    WarpFrame,
)
from stable_baselines3.common.monitor import Monitor

ATARI_EXTRA_HINT = "ale-py is not installed: install it with `pip install sb3-stream[atari]`"


def _register_ale() -> None:
    try:
        import ale_py
    except ImportError as error:
        raise ImportError(ATARI_EXTRA_HINT) from error
    gym.register_envs(ale_py)


def is_atari_env_id(env_id: str) -> bool:
    """
    :param env_id: a gymnasium id
    :return: whether the id names an Atari game (``ALE/...`` or ``...NoFrameskip-v4``)
    """
    return env_id.startswith("ALE/") or env_id.endswith("NoFrameskip-v4")


def make_atari_env(
    env_id: str,
    noop_max: int = 30,
    frame_skip: int = 4,
    screen_size: int = 84,
    frame_stack: int = 4,
    terminal_on_life_loss: bool = True,
    fire_on_reset: bool = True,
    repeat_action_probability: float = 0.0,
    monitor_kwargs: dict[str, Any] | None = None,
    **make_kwargs: Any,
) -> gym.Env:
    """
    Build one Atari environment with the stream-x paper's preprocessing (see the module docstring).

    :param env_id: an Atari id, ``"ALE/<Game>-v5"`` or ``"<Game>NoFrameskip-v4"``
    :param noop_max: maximum number of no-op frames at the start of a game (0: none)
    :param frame_skip: number of frames each action is repeated (max-pooled over the last 2; 1: none)
    :param screen_size: side of the square grayscale frames
    :param frame_stack: number of stacked frames (the channels of the observation)
    :param terminal_on_life_loss: end the agent's episode (``terminated=True``) on every lost life
    :param fire_on_reset: press ``FIRE`` on reset in games that need it to start
    :param repeat_action_probability: ALE's sticky-action probability (paper: 0)
    :param monitor_kwargs: keyword arguments of SB3's ``Monitor`` (e.g. ``filename``)
    :param make_kwargs: further keyword arguments of ``gymnasium.make`` (e.g. ``render_mode``,
        ``full_action_space``); ``frameskip`` is fixed to 1 (use ``frame_skip``)
    :return: the environment; observations ``uint8`` of shape ``(frame_stack, screen_size, screen_size)``
    """
    if not is_atari_env_id(env_id):
        raise ValueError(f"Unknown Atari id {env_id!r}: expected 'ALE/<Game>-v5' or '<Game>NoFrameskip-v4'")
    if "frameskip" in make_kwargs:
        raise ValueError(
            "make_atari_env() sets frameskip=1 for ALE and repeats actions itself: "
            "pass frame_skip=... instead of frameskip"
        )
    if noop_max < 0 or frame_skip < 1 or screen_size < 1 or frame_stack < 1:
        raise ValueError(
            f"Invalid preprocessing noop_max={noop_max}, frame_skip={frame_skip}, screen_size={screen_size}, "
            f"frame_stack={frame_stack}: expected noop_max >= 0 and the others >= 1"
        )
    if not 0.0 <= repeat_action_probability <= 1.0:
        raise ValueError(
            f"Invalid repeat_action_probability={repeat_action_probability!r}: expected a probability in [0, 1]"
        )
    _register_ale()
    env = gym.make(env_id, frameskip=1, repeat_action_probability=repeat_action_probability, **make_kwargs)
    env = Monitor(env, **(monitor_kwargs or {}))
    return wrap_atari(env, noop_max, frame_skip, screen_size, frame_stack, terminal_on_life_loss, fire_on_reset)


def wrap_atari(
    env: gym.Env,
    noop_max: int = 30,
    frame_skip: int = 4,
    screen_size: int = 84,
    frame_stack: int = 4,
    terminal_on_life_loss: bool = True,
    fire_on_reset: bool = True,
) -> gym.Env:
    """
    The preprocessing chain of :func:`make_atari_env` (steps 3–8 of the module docstring) applied to an
    existing ALE env that repeats no frames itself (``frameskip=1``), usually already ``Monitor``-ed.

    :param env: the raw (or ``Monitor``-ed) ALE env
    :param noop_max: maximum number of no-op frames at the start of a game (0: none)
    :param frame_skip: number of frames each action is repeated (max-pooled over the last 2; 1: none)
    :param screen_size: side of the square grayscale frames
    :param frame_stack: number of stacked frames
    :param terminal_on_life_loss: end the agent's episode on every lost life
    :param fire_on_reset: press ``FIRE`` on reset in games that need it to start
    :return: the wrapped env
    """
    if noop_max > 0:
        env = NoopResetEnv(env, noop_max=noop_max)
    if frame_skip > 1:
        env = MaxAndSkipEnv(env, skip=frame_skip)
    if terminal_on_life_loss:
        env = EpisodicLifeEnv(env)
    if fire_on_reset and "FIRE" in env.unwrapped.get_action_meanings():  # type: ignore[attr-defined,union-attr]
        env = FireResetEnv(env)
    env = WarpFrame(env, width=screen_size, height=screen_size)
    env = ReshapeObservation(env, (screen_size, screen_size))
    return FrameStackObservation(env, stack_size=frame_stack)
