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

By default (``preprocessing="ale"``) steps 3–8 run in one wrapper, :class:`AtariPreprocessing`, which drives ALE
directly with the same semantics (the same ALE calls in the same order, the same rewards, ends and ``Monitor``
records) at about 70% of the wrappers' cost per step (1.23× ALE's own frameskip-4 step against 1.74×); its
frames are ALE's grayscale screens max-pooled (the wrappers max-pool RGB, then convert with OpenCV: a level or two
apart on a few pixels) and resized exactly as ``cv2.INTER_AREA`` does. ``preprocessing="wrappers"`` composes the
SB3 / Gymnasium wrappers listed above (the reference; both are tested against each other).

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

import time
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.wrappers import FrameStackObservation, ReshapeObservation
from stable_baselines3.common.atari_wrappers import (
    EpisodicLifeEnv,
    FireResetEnv,
    MaxAndSkipEnv,
    NoopResetEnv,
    WarpFrame,
)
from stable_baselines3.common.monitor import Monitor

#: the two implementations of the preprocessing: one wrapper reading ALE's screen (``"ale"``) or SB3's wrappers
PREPROCESSING = ("ale", "wrappers")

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
    preprocessing: str = "ale",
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
    :param preprocessing: ``"ale"`` (:class:`AtariPreprocessing`: one wrapper driving ALE, about 70% of the cost
        per step) or ``"wrappers"`` (SB3's wrappers, the reference): the same steps, see :func:`wrap_atari`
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
    return wrap_atari(
        env, noop_max, frame_skip, screen_size, frame_stack, terminal_on_life_loss, fire_on_reset, preprocessing
    )


def wrap_atari(
    env: gym.Env,
    noop_max: int = 30,
    frame_skip: int = 4,
    screen_size: int = 84,
    frame_stack: int = 4,
    terminal_on_life_loss: bool = True,
    fire_on_reset: bool = True,
    preprocessing: str = "ale",
) -> gym.Env:
    """
    The preprocessing chain of :func:`make_atari_env` (steps 3–8 of the module docstring) applied to an
    existing ALE env that repeats no frames itself (``frameskip=1``), usually already ``Monitor``-ed.
    ``preprocessing="wrappers"`` composes SB3's wrappers; ``"ale"`` (the default) is :class:`AtariPreprocessing`,
    the same steps in one wrapper that reads ALE's grayscale screens directly (it needs the raw env or SB3's
    ``Monitor`` directly around it; anything else in between falls back to the wrappers).

    :param env: the raw (or ``Monitor``-ed) ALE env
    :param noop_max: maximum number of no-op frames at the start of a game (0: none)
    :param frame_skip: number of frames each action is repeated (max-pooled over the last 2; 1: none)
    :param screen_size: side of the square grayscale frames
    :param frame_stack: number of stacked frames
    :param terminal_on_life_loss: end the agent's episode on every lost life
    :param fire_on_reset: press ``FIRE`` on reset in games that need it to start
    :param preprocessing: ``"ale"`` or ``"wrappers"``
    :return: the wrapped env
    """
    if preprocessing not in PREPROCESSING:
        raise ValueError(f"Invalid preprocessing={preprocessing!r}: expected one of {PREPROCESSING}")
    if preprocessing == "ale" and drives_ale_directly(env):
        return AtariPreprocessing(
            env, noop_max, frame_skip, screen_size, frame_stack, terminal_on_life_loss, fire_on_reset
        )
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


def area_taps(n_in: int, n_out: int) -> tuple[np.ndarray, np.ndarray]:
    """
    The weights of an area resize (OpenCV's ``INTER_AREA`` when shrinking) of an axis of ``n_in`` pixels to
    ``n_out``: output pixel ``i`` averages the input interval ``[i·s, (i+1)·s)``, ``s = n_in / n_out``, each input
    pixel weighted by its overlap. Returns ``(index, weight)``, both of shape ``(n_out, taps)``: the input pixels of
    each output pixel in order and their float32 weights (padded with weight 0 on the last pixel).
    """
    scale = n_in / n_out
    taps = int(np.ceil(scale)) + 1
    index = np.full((n_out, taps), n_in - 1, dtype=np.int64)
    weight = np.zeros((n_out, taps), dtype=np.float32)
    for i in range(n_out):
        lo, hi = i * scale, (i + 1) * scale
        first = int(np.floor(lo))
        for t, j in enumerate(range(first, min(int(np.ceil(hi)), n_in))):
            index[i, t], weight[i, t] = j, (min(hi, j + 1) - max(lo, j)) / scale
    return index, weight


def _area_resize_numpy(
    src: np.ndarray, dst: np.ndarray, rows: tuple[np.ndarray, np.ndarray], cols: tuple[np.ndarray, np.ndarray]
) -> None:
    """
    ``dst = area_resize(src)`` with the taps of :func:`area_taps`, in OpenCV's order and precision (float32, the
    horizontal sums of each source row first, rounded to even), which makes it equal to ``cv2.INTER_AREA``.
    """
    (r_index, r_weight), (c_index, c_weight) = rows, cols
    x = src.astype(np.float32)
    horizontal = np.zeros((x.shape[0], len(c_index)), dtype=np.float32)
    for t in range(c_weight.shape[1]):
        horizontal += c_weight[None, :, t] * x[:, c_index[:, t]]
    out = np.zeros((len(r_index), len(c_index)), dtype=np.float32)
    for t in range(r_weight.shape[1]):
        out += r_weight[:, t, None] * horizontal[r_index[:, t]]
    dst[...] = np.clip(np.rint(out), 0, 255)


def _area_resize_kernel() -> Any:
    """The numba version of :func:`_area_resize_numpy` (several times faster than OpenCV here), or the numpy one."""
    try:
        import numba
    except ImportError:
        return _area_resize_numpy

    @numba.njit(cache=True, nogil=True)
    def area_resize(src, dst, rows, cols):  # pragma: no cover - compiled
        # the same sums as the numpy version, laid out so that every inner loop runs along contiguous memory
        (r_index, r_weight), (c_index, c_weight) = rows, cols
        height, width = src.shape
        n_rows, n_cols = dst.shape
        columns = np.empty((width, height), dtype=np.float32)  # the source, transposed
        for j in range(height):
            for k in range(width):
                columns[k, j] = src[j, k]
        horizontal_t = np.zeros((n_cols, height), dtype=np.float32)  # horizontal sums of each source row
        for o in range(n_cols):
            for u in range(c_weight.shape[1]):
                w = c_weight[o, u]
                column = columns[c_index[o, u]]
                for j in range(height):
                    horizontal_t[o, j] += w * column[j]
        horizontal = horizontal_t.T.copy()
        out = np.zeros(n_cols, dtype=np.float32)
        for i in range(n_rows):
            out[:] = 0.0
            for t in range(r_weight.shape[1]):
                w = r_weight[i, t]
                row = horizontal[r_index[i, t]]
                for o in range(n_cols):
                    out[o] += w * row[o]
            for o in range(n_cols):
                dst[i, o] = np.uint8(min(max(np.rint(out[o]), 0.0), 255.0))

    return area_resize


_AREA_RESIZE: Any = None


#: wrappers that ``gymnasium.make`` adds and that change nothing a step computes (order and API checks)
_PASSIVE_WRAPPERS = (gym.wrappers.OrderEnforcing, gym.wrappers.PassiveEnvChecker)


def drives_ale_directly(env: gym.Env) -> bool:
    """
    Whether :class:`AtariPreprocessing` can drive ``env`` frame by frame through ALE: ``env`` is the raw ALE env or
    SB3's ``Monitor`` around it, with at most ``gymnasium.make``'s passive checks in between (a wrapper that
    changes steps, such as a ``TimeLimit``, would be bypassed).
    """
    inner = env.env if isinstance(env, Monitor) else env
    while isinstance(inner, _PASSIVE_WRAPPERS):
        inner = inner.env
    return inner is env.unwrapped


class AtariPreprocessing(gym.Wrapper):
    """
    The preprocessing of :func:`wrap_atari` (steps 3–8 of the module docstring) in one wrapper that drives ALE
    directly: per agent step it calls ``ale.act`` ``frame_skip`` times and reads only the two screens it max-pools,
    in grayscale, straight into preallocated buffers, then resizes once. SB3's wrapper chain instead steps the
    frame-level env (which copies an RGB screen every frame) through seven wrappers.

    The semantics are those of the chain, call for call: the same ALE actions in the same order (no-ops drawn from
    ``env.unwrapped.np_random`` as ``NoopResetEnv`` does, ``EpisodicLifeEnv``'s no-op step after a lost life,
    ``FireResetEnv``'s ``FIRE`` then action 2, each through the life-loss logic), the same rewards, terminations,
    truncations and ``lives``, max-pooling over the last two frames of a step (kept from the previous step when an
    episode ends earlier, as ``MaxAndSkipEnv`` does), a stack repeating the first frame after a reset, and, when
    ``env`` is SB3's ``Monitor``, the same per-frame bookkeeping of the game (``info["episode"]``, its CSV file).
    One difference: the frames are ALE's grayscale screens max-pooled, where the chain converts the max-pooled
    RGB screens with OpenCV (``cv2.COLOR_RGB2GRAY``); both are luminance, and they differ by a level or two on a
    few pixels (``tests/test_envs.py`` measures it).

    :param env: the raw ALE env (``frameskip=1``), or SB3's ``Monitor`` directly around it
    :param noop_max: maximum number of no-op frames at the start of a game (0: none)
    :param frame_skip: number of frames each action is repeated (max-pooled over the last 2)
    :param screen_size: side of the square grayscale frames
    :param frame_stack: number of stacked frames (the first axis of the observation, newest last)
    :param terminal_on_life_loss: end the agent's episode (``terminated=True``) on every lost life
    :param fire_on_reset: press ``FIRE`` on reset in games that need it to start
    """

    #: the observations stack frames along their first axis, newest last (per-frame observation statistics)
    frames_stacked_first = True

    def __init__(
        self,
        env: gym.Env,
        noop_max: int = 30,
        frame_skip: int = 4,
        screen_size: int = 84,
        frame_stack: int = 4,
        terminal_on_life_loss: bool = True,
        fire_on_reset: bool = True,
    ) -> None:
        super().__init__(env)
        global _AREA_RESIZE
        if _AREA_RESIZE is None:
            _AREA_RESIZE = _area_resize_kernel()
        self._resize = _AREA_RESIZE
        raw: Any = env.unwrapped
        if not drives_ale_directly(env):
            raise ValueError(
                "AtariPreprocessing drives ALE directly: wrap the raw ALE env, or SB3's Monitor directly around it "
                "(other wrappers in between would be bypassed; use wrap_atari(..., preprocessing='wrappers'))"
            )
        if getattr(raw, "_frameskip", 1) != 1 or getattr(raw, "continuous", False):
            raise ValueError("AtariPreprocessing needs an ALE env with frameskip=1 and discrete actions")
        if noop_max > 0 and raw.get_action_meanings()[0] != "NOOP":
            raise ValueError(f"no-op resets need action 0 to be NOOP, not {raw.get_action_meanings()[0]}")
        self.ale, self._actions = raw.ale, list(raw._action_set)
        self._monitor = env if isinstance(env, Monitor) else None
        self.noop_max, self.frame_skip, self.stack_size = noop_max, frame_skip, frame_stack
        self.terminal_on_life_loss = terminal_on_life_loss
        self.fire = fire_on_reset and "FIRE" in raw.get_action_meanings()
        self.size = screen_size
        height, width = self.ale.getScreenDims()
        self._screens = np.zeros((2, height, width), dtype=np.uint8)  # the last two frames of a step
        self._pooled = np.empty((height, width), dtype=np.uint8)
        self._taps = (area_taps(height, screen_size), area_taps(width, screen_size))
        self._stack = np.zeros((frame_stack, screen_size, screen_size), dtype=np.uint8)
        self.observation_space = gym.spaces.Box(0, 255, self._stack.shape, np.uint8)
        self.lives, self.was_real_done = 0, True

    # -- frames (AtariEnv.step with frameskip=1, below SB3's Monitor) --------------------------------------------
    def _frames(self, action: int, n: int, pool: bool) -> tuple[float, bool, bool, dict[str, Any]]:
        """
        Up to ``n`` frames of ``action`` (``MaxAndSkipEnv.step`` when ``pool``: the screens of the last two frames are
        kept for max-pooling), stopping at the end of the game: ``(summed reward, terminated, truncated, info)`` as
        the frame-level env and SB3's ``Monitor`` (its per-frame bookkeeping included) would return them.
        """
        ale, screens, monitor = self.ale, self._screens, self._monitor
        if monitor is not None and monitor.needs_reset:
            raise RuntimeError("Tried to step environment that needs reset")
        rewards = None if monitor is None else monitor.rewards
        ale_action = self._actions[action]
        total, over, frames = 0.0, False, 0
        for i in range(n):
            reward = float(ale.act(ale_action))
            frames += 1
            if rewards is not None:
                rewards.append(reward)
            total += reward
            if pool and i >= n - 2:
                ale.getScreenGrayscale(screens[i - n + 2])
            if ale.game_over():
                over = True
                break
        terminated = over and ale.game_over(with_truncation=False)
        truncated = over and ale.game_truncated()
        info: dict[str, Any] = {
            "lives": ale.lives(),
            "episode_frame_number": ale.getEpisodeFrameNumber(),
            "frame_number": ale.getFrameNumber(),
        }
        if monitor is not None:
            if over:
                self._end_of_game(monitor, info)
            monitor.total_steps += frames
        if pool and n == 1:  # (nothing to pool: the screen is the frame)
            screens[0] = screens[1]
        return total, terminated, truncated, info

    @staticmethod
    def _end_of_game(monitor: Monitor, info: dict[str, Any]) -> None:
        """What SB3's ``Monitor.step`` does at the end of an episode (here: of a game)."""
        monitor.needs_reset = True
        ep_rew, ep_len = sum(monitor.rewards), len(monitor.rewards)
        ep_info = {"r": round(ep_rew, 6), "l": ep_len, "t": round(time.time() - monitor.t_start, 6)}
        for key in monitor.info_keywords:
            ep_info[key] = info[key]
        monitor.episode_returns.append(ep_rew)
        monitor.episode_lengths.append(ep_len)
        monitor.episode_times.append(time.time() - monitor.t_start)
        ep_info.update(monitor.current_reset_info)
        if monitor.results_writer:
            monitor.results_writer.write_row(ep_info)
        info["episode"] = ep_info

    def _skip(self, action: int) -> tuple[float, bool, bool, dict[str, Any]]:
        """``MaxAndSkipEnv.step``: the frames of one agent step; the last two screens are kept for pooling."""
        return self._frames(action, self.frame_skip, True)

    def _episodic(self, action: int) -> tuple[float, bool, bool, dict[str, Any]]:
        """``EpisodicLifeEnv.step`` around :meth:`_skip`."""
        reward, terminated, truncated, info = self._skip(action)
        if not self.terminal_on_life_loss:
            return reward, terminated, truncated, info
        self.was_real_done = terminated or truncated
        lives = self.ale.lives()
        if 0 < lives < self.lives:
            terminated = True
        self.lives = lives
        return reward, terminated, truncated, info

    # -- resets ----------------------------------------------------------------------------------------------
    def _screen_now(self) -> None:
        """The observation is the current single screen (after a game reset or no-op frames)."""
        self.ale.getScreenGrayscale(self._screens[1])
        self._screens[0] = self._screens[1]

    def _noop_reset(self, **kwargs: Any) -> dict[str, Any]:
        """``NoopResetEnv.reset`` (the env's own reset, then 1..noop_max no-op frames)."""
        _, info = self.env.reset(**kwargs)
        if self.noop_max > 0:
            noops = self.env.unwrapped.np_random.integers(1, self.noop_max + 1)
            for _ in range(noops):
                _, terminated, truncated, info = self._frames(0, 1, False)
                if terminated or truncated:
                    _, info = self.env.reset(**kwargs)
        self._screen_now()
        return info

    def _episodic_reset(self, **kwargs: Any) -> dict[str, Any]:
        """``EpisodicLifeEnv.reset``: a new game only after a game over, else a no-op step."""
        if not self.terminal_on_life_loss or self.was_real_done:
            info = self._noop_reset(**kwargs)
        else:
            _, terminated, truncated, info = self._skip(0)
            if terminated or truncated:
                info = self._noop_reset(**kwargs)
        self.lives = self.ale.lives()
        return info

    def reset(self, **kwargs: Any) -> tuple[np.ndarray, dict[str, Any]]:
        info = self._episodic_reset(**kwargs)
        if self.fire:  # FireResetEnv.reset: its observation is that of the FIRE, 2 steps, even if a reset follows
            _, terminated, truncated, _ = self._episodic(1)
            if terminated or truncated:
                self._episodic_reset(**kwargs)
            _, terminated, truncated, _ = self._episodic(2)
            frame = self._observe()
            if terminated or truncated:
                self._episodic_reset(**kwargs)
            info = {}
        else:
            frame = self._observe()
        self._stack = np.empty_like(self._stack)
        self._stack[:] = frame
        return self._stack, info

    # -- observations ----------------------------------------------------------------------------------------
    def _observe(self, out: np.ndarray | None = None) -> np.ndarray:
        """The max-pooled screen of the last step, resized by area (as ``cv2.INTER_AREA``), into ``out``."""
        np.maximum(self._screens[0], self._screens[1], out=self._pooled)
        if out is None:
            out = np.empty((self.size, self.size), dtype=np.uint8)
        self._resize(self._pooled, out, *self._taps)
        return out

    def step(self, action: int) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        reward, terminated, truncated, info = self._episodic(int(action))
        stack = np.empty_like(self._stack)  # (a new array: a VecEnv keeps the terminal observation)
        stack[:-1] = self._stack[1:]
        self._observe(stack[-1])
        self._stack = stack
        return stack, reward, terminated, truncated, info
