"""
The stream-x paper's data scaling (Algorithms 4–6, appendix F), in one place:

- :class:`WelfordMeanVar`, the one implementation of the running sample mean and variance;
- :class:`ObservationNormalizer`, observation normalization as the first, non-trainable stage of the
  stream policies (its statistics are buffers of the policy, so save / load, ``get_parameters``,
  ``predict`` and an exported file all carry them); the learn loop updates them in place;
- :class:`TimeFeature` (Gymnasium) / :class:`VecTimeFeature` (VecEnv), the time feature ``t/T − ½``;
- :class:`RewardScaler` / :class:`VecScaleReward`, reward scaling by the running standard deviation of
  the discounted return trace;
- :class:`StreamNormalize`, all three as one ``VecNormalize`` subclass for any SB3 algorithm (the
  size-one baselines, user code).

Differences to SB3's ``VecNormalize`` (see the README): unbiased Welford statistics with the paper's
initial values (variance 1 until two samples are seen), no clipping, the terminal observation updates
the statistics like any other observation, the reward trace ``u ← γ(1−T)u + r`` uses the done flag of
the *current* step, and the time feature is appended after normalization (it is never normalized).
"""

from __future__ import annotations

import inspect
import math
from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper, VecNormalize
from stable_baselines3.common.vec_env.base_vec_env import VecEnvStepReturn
from torch import nn


class NonFiniteInputError(ValueError):
    """An environment returned a NaN or infinite observation or reward."""


def check_finite(obs: np.ndarray, rewards: np.ndarray | None = None, where: str = "environment") -> None:
    """Raise :class:`NonFiniteInputError` if ``obs`` (float dtypes) or ``rewards`` hold NaN / Inf."""
    if obs.dtype.kind == "f" and not np.isfinite(obs).all():
        raise NonFiniteInputError(
            f"The {where} returned a non-finite observation (NaN or Inf): {obs!r}. Stream learning cannot use it; "
            "fix the environment or wrap it so that observations are finite."
        )
    if rewards is not None and not np.isfinite(rewards).all():
        overflow = ""
        if rewards.dtype == np.float32 and np.isinf(rewards).any():
            overflow = (
                " An infinite float32 reward may be a finite one that overflowed: the VecEnv stores rewards as float32 "
                "(largest 3.4e38)."
            )
        raise NonFiniteInputError(
            f"The {where} returned a non-finite reward (NaN or Inf): {rewards!r}.{overflow} Stream learning cannot use "
            "it; fix the environment or wrap it so that rewards are finite."
        )


def _welford_normalize_py(
    x: np.ndarray,
    mean: np.ndarray,
    p: np.ndarray,
    count: int,
    training: bool,
    normalize: bool,
    eps: float,
    out: np.ndarray,
) -> int:
    """
    One flat observation through Algorithm 6, in place: update ``mean``/``p`` with ``x[:mean.size]`` (if
    ``training``), write ``(x − μ)/√(σ² + ε)`` (or ``x``) into ``out[:mean.size]`` and the entries of ``x`` past
    the statistics (a time feature) unchanged after them. Returns the new count, or −1 (nothing changed) if
    ``x`` is not finite.
    """
    if x.dtype.kind == "f" and not np.isfinite(x).all():
        return -1
    out[mean.size : x.size] = x[mean.size :]
    x = x[: mean.size]
    if training:
        count += 1
        diff = x - mean
        mean += diff / count
        p += diff * (x - mean)
    n = x.size
    if normalize:
        var = p / (count - 1) if count >= 2 else np.ones_like(p)
        out[:n] = (x - mean) / np.sqrt(var + eps)
    else:
        out[:n] = x
    return count


def _compile_welford_kernel() -> Any:
    """The numba version of :func:`_welford_normalize_py` (a few µs less per step), or the numpy one."""
    try:
        import numba
    except ImportError:
        return _welford_normalize_py

    @numba.njit(cache=True, nogil=True)
    def welford_normalize(x, mean, p, count, training, normalize, eps, out):  # pragma: no cover - compiled
        n = mean.size
        for i in range(x.size):
            if not np.isfinite(x[i]):
                return -1
        for i in range(n, x.size):  # entries past the statistics (a time feature) are passed through
            out[i] = x[i]
        if training:
            count += 1
        for i in range(n):
            xi = float(x[i])
            if training:
                d = xi - mean[i]
                mean[i] += d / count
                p[i] += d * (xi - mean[i])
            if normalize:
                var = p[i] / (count - 1) if count >= 2 else 1.0
                out[i] = (xi - mean[i]) / np.sqrt(var + eps)
            else:
                out[i] = xi
        return count

    return welford_normalize


_WELFORD_KERNEL: Any = None


def welford_kernel() -> Any:
    """The (lazily compiled, cached on disk) per-observation Welford kernel."""
    global _WELFORD_KERNEL
    if _WELFORD_KERNEL is None:
        _WELFORD_KERNEL = _compile_welford_kernel()
    return _WELFORD_KERNEL


def _numbers(x: np.ndarray) -> np.ndarray:
    """``x`` for the kernel: a boolean array (MinAtar's raw grids) as its 0 / 1 bytes, any other as it is."""
    return x.view(np.uint8) if x.dtype == np.bool_ else x


class WelfordMeanVar:
    """
    Running sample mean and unbiased variance (Welford 1962; the paper's ``SampleMeanVar``, Alg. 4).

    ``n ← n+1; μ′ = μ + (x−μ)/n; p ← p + (x−μ)(x−μ′); σ² = p/(n−1)`` if ``n ≥ 2`` else ``1``.
    Attribute names follow SB3's ``RunningMeanStd`` (``mean``, ``var``, ``count``) so that SB3 and
    rl-zoo code reading them keeps working. Updates are in place, so the statistics may live in
    storage owned by someone else (the policy buffers of :class:`ObservationNormalizer`).

    :param shape: shape of one sample
    :param mean: float64 storage of the mean (default: new zeros)
    :param p: float64 storage of the sum of squared differences ``p`` (default: new zeros)
    :param count: int64 storage of the count, shape ``(1,)`` (default: new zero)
    """

    def __init__(
        self,
        shape: tuple[int, ...] = (),
        mean: np.ndarray | None = None,
        p: np.ndarray | None = None,
        count: np.ndarray | None = None,
    ) -> None:
        self.mean = np.zeros(shape, dtype=np.float64) if mean is None else mean
        self.p = np.zeros(shape, dtype=np.float64) if p is None else p
        self._count = np.zeros(1, dtype=np.int64) if count is None else count

    @property
    def count(self) -> int:
        """Number of samples seen."""
        return int(self._count[0])

    @count.setter
    def count(self, value: int) -> None:
        self._count[0] = value

    @property
    def var(self) -> np.ndarray:
        """Unbiased sample variance ``p / (n − 1)``, or ones while fewer than two samples were seen."""
        count = self.count
        if count < 2:
            return np.ones_like(self.p)
        return self.p / (count - 1)

    def update_one(self, x: np.ndarray | float) -> None:
        """Add one sample of shape ``shape``."""
        count = self.count + 1
        self._count[0] = count
        if self.mean.ndim == 0:  # scalar statistics (the reward trace): plain float arithmetic
            m = float(self.mean)
            diff = float(x) - m  # type: ignore[arg-type]
            m += diff / count
            self.p[()] = float(self.p) + diff * (float(x) - m)  # type: ignore[arg-type]
            self.mean[()] = m
            return
        sample = np.asarray(x, dtype=np.float64)
        delta = sample - self.mean
        self.mean += delta / count
        self.p += delta * (sample - self.mean)

    def update(self, batch: np.ndarray) -> None:
        """Add every row of ``batch`` (shape ``(n, *shape)``) in order."""
        for x in np.asarray(batch, dtype=np.float64):
            self.update_one(x)

    def normalize_one(self, x: np.ndarray, out: np.ndarray, update: bool, normalize: bool, epsilon: float) -> bool:
        """
        Algorithm 6 for one sample, in place: add ``x`` to the statistics first (if ``update``), then write
        ``(x − μ)/√(σ² + ε)`` (or ``x`` itself when not ``normalize``) into the flat float32 ``out``.

        :param x: one sample (any shape with ``mean.size`` entries, any real dtype)
        :param out: contiguous 1-D float32 array of ``mean.size`` entries
        :param update: add ``x`` to the statistics
        :param normalize: write the normalized sample (else ``x`` unchanged)
        :param epsilon: ε added to the variance
        :return: ``False`` (statistics untouched) when ``x`` holds NaN / Inf
        """
        flat = _numbers(x.reshape(-1))
        count = welford_kernel()(
            flat, self.mean.reshape(-1), self.p.reshape(-1), self.count, update, normalize, epsilon, out
        )
        if count < 0:
            return False
        self._count[0] = count
        return True

    def copy(self) -> WelfordMeanVar:
        """An independent copy."""
        return WelfordMeanVar(self.mean.shape, self.mean.copy(), self.p.copy(), self._count.copy())

    def __repr__(self) -> str:
        return f"WelfordMeanVar(count={self.count}, mean={self.mean!r}, var={self.var!r})"


#: the two ways of keeping observation statistics: one per observation entry, or one per pixel of a frame of a
#: stack of frames (each frame normalized once, as it arrives, before it is stacked)
OBS_STATISTICS = ("per_entry", "per_frame")


class ObservationNormalizer(nn.Module):
    """
    Welford observation normalization (Alg. 6) as the first, non-trainable stage of a stream policy:
    ``(x − μ)/√(σ² + ε)`` with the running statistics of every observation seen in training. The
    statistics are buffers (``mean``, ``p`` in float64, ``count``), so they are part of the policy's
    ``state_dict``: ``model.save`` / ``load``, ``policy.save`` / ``load`` and ``get_parameters`` /
    ``set_parameters`` carry them, and every way of acting (``predict``, ``forward``, an exported file)
    takes the environment's own observations.

    :meth:`forward` normalizes with the current statistics (no update, float64 arithmetic, float32
    result). The learn loop calls :meth:`update_normalize` once per observation as it arrives: the
    statistics are updated first, then the observation is normalized with them (the paper's order).

    Two kinds of statistics (``statistics``):

    - ``"per_entry"``: one mean and variance per observation entry (for a stack of frames, per pixel *and* stack
      slot), every entry updated with every observation. The training path and :meth:`forward` use the same numbers
      and agree exactly.
    - ``"per_frame"``, for observations that stack the last ``k`` frames along their first axis, newest last (as
      ``FrameStackObservation`` and :func:`~sb3_stream.envs.make_atari_env` build them): one mean and variance per
      pixel of a frame. In training each frame is added to the statistics and normalized *once*, when it arrives,
      and the network sees the stack of the normalized frames: the order of the official code, whose
      ``NormalizeObservation`` wrapper sits below ``FrameStack`` (a quarter of the work of normalizing the stack).
      An older frame in the stack therefore keeps the normalization of its arrival, while :meth:`forward`
      (``predict``, export) normalizes every frame of the stack with the current statistics; at evaluation, where
      the statistics no longer change, the two agree. :meth:`update_normalize` checks that each observation is the
      previous one shifted by one frame (else it raises: use ``"per_entry"``).

    :param observation_space: the policy's observation space (including the time feature, if any)
    :param enabled: normalize (``False``: the identity, cast to float32; the ablation)
    :param time_feature: the last entry of a 1-D observation is the time feature ``t/T − ½``: it is
        passed through unnormalized and has no statistics
    :param epsilon: ε added to the variance
    :param statistics: ``"per_entry"`` or ``"per_frame"`` (see above)
    """

    mean: torch.Tensor
    p: torch.Tensor
    count: torch.Tensor

    def __init__(
        self,
        observation_space: spaces.Space,
        enabled: bool = True,
        time_feature: bool = False,
        epsilon: float = 1e-8,
        statistics: str = "per_entry",
    ) -> None:
        super().__init__()
        if not isinstance(observation_space, spaces.Box):
            raise ValueError(f"Observation normalization needs a Box observation space, not {observation_space}")
        shape = tuple(observation_space.shape)
        if time_feature and (len(shape) != 1 or shape[0] < 2):
            raise ValueError(
                f"A time feature is the last entry of a 1-D observation; the observation space has shape {shape}"
            )
        if statistics not in OBS_STATISTICS:
            raise ValueError(f"Invalid observation statistics {statistics!r}: expected one of {OBS_STATISTICS}")
        self.per_frame = statistics == "per_frame"
        if self.per_frame and (time_feature or len(shape) < 2):
            raise ValueError(
                "Per-frame statistics need observations that stack frames along their first axis (shape (k, ...) "
                f"with at least 2 dims, no time feature); the observation space has shape {shape}"
                + (" and a time feature" if time_feature else "")
                + ": use 'per_entry'"
            )
        self.shape = shape
        if self.per_frame:
            self.stats_shape: tuple[int, ...] = shape[1:]
        else:
            self.stats_shape = (shape[0] - 1,) if time_feature else shape
        self.n_stats = int(np.prod(self.stats_shape))
        self.enabled = bool(enabled)
        self.time_feature = bool(time_feature)
        self.epsilon = float(epsilon)
        self.statistics_kind = statistics
        self.register_buffer("mean", torch.zeros(self.stats_shape, dtype=torch.float64))
        self.register_buffer("p", torch.zeros(self.stats_shape, dtype=torch.float64))
        self.register_buffer("count", torch.zeros(1, dtype=torch.int64))
        self._views: tuple[Any, ...] | None = None
        #: per-frame statistics: the last stack's frames 1..k−1 as they came (to check the next stack against) and
        #: the last normalized stack (``None``: the next observation starts a stack)
        self._stack: tuple[np.ndarray, np.ndarray] | None = None

    def extra_repr(self) -> str:
        return (
            f"shape={self.shape}, enabled={self.enabled}, time_feature={self.time_feature}, epsilon={self.epsilon}, "
            f"statistics={self.statistics_kind!r}"
        )

    def _load_from_state_dict(self, state_dict: Any, prefix: str, *args: Any, **kwargs: Any) -> None:
        mean = state_dict.get(prefix + "mean")
        if mean is not None and tuple(mean.shape) != self.stats_shape:
            other = "per_entry" if self.per_frame else "per_frame"
            raise ValueError(
                f"The saved observation statistics have shape {tuple(mean.shape)}, this policy's "
                f"({self.statistics_kind!r}) {self.stats_shape}. A model saved with {other!r} statistics (models "
                f"saved before per-frame statistics existed have 'per_entry' ones) loads with "
                f"<Algorithm>.load(path, obs_statistics={other!r})"
            )
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    def _storage(self) -> tuple[WelfordMeanVar, np.ndarray, np.ndarray, np.ndarray]:
        """The statistics over the buffers' memory and their flat views (rebuilt if a buffer was replaced)."""
        views = self._views
        buffers = self._buffers
        if (
            views is None
            or views[0] is not buffers["mean"]
            or views[1] is not buffers["p"]
            or views[2] is not buffers["count"]
        ):
            if self.mean.device.type != "cpu":
                raise ValueError(
                    "Stream learning updates the observation statistics on the CPU; the policy is on "
                    f"{self.mean.device}"
                )
            stats = WelfordMeanVar(self.stats_shape, self.mean.numpy(), self.p.numpy(), self.count.numpy())
            views = (self.mean, self.p, self.count, stats, stats.mean.reshape(-1), stats.p.reshape(-1), stats._count)
            self._views = views
        return views[3], views[4], views[5], views[6]

    @property
    def statistics(self) -> WelfordMeanVar:
        """The statistics as a :class:`WelfordMeanVar` sharing the buffers' memory (CPU only)."""
        return self._storage()[0]

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """
        :param obs: a batch of the environment's own observations, shape ``(batch, *shape)``, any real dtype
        :return: the normalized batch, float32
        """
        if not self.enabled:
            return obs.float()
        x = obs[:, : self.n_stats] if self.time_feature else obs
        count = self.count
        var = torch.where(count >= 2, self.p / (count - 1).clamp(min=1), torch.ones_like(self.p))
        normalized = ((x.double() - self.mean) / torch.sqrt(var + self.epsilon)).float()
        if self.time_feature:
            return torch.cat([normalized, obs[:, self.n_stats :].float()], dim=1)
        return normalized

    def _flat_buffers(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Flat numpy views of the buffers ``mean``, ``p`` and ``count`` (rebuilt if the buffers were replaced)."""
        views = self._views
        if views is None or views[0] is not self._buffers["mean"]:  # (buffers are replaced together)
            self._storage()
            views = self._views
            assert views is not None
        return views[4], views[5], views[6]

    def update_normalize(self, obs: np.ndarray, where: str = "environment", episode_start: bool = False) -> np.ndarray:
        """
        The training path: add one observation to the statistics (when enabled), then normalize it. With per-frame
        statistics only its newest frame is added and normalized; the others are the previous stack's (at an
        episode start, the frames of the new stack normalized with the statistics after the newest was added).

        :param obs: one observation as a batch of one, shape ``(1, *shape)``
        :param where: what produced it (for the error message)
        :param episode_start: ``obs`` is the first observation of an episode (per-frame statistics: a new stack)
        :return: a new float32 array of shape ``(1, *shape)``
        :raises NonFiniteInputError: ``obs`` holds NaN / Inf (the statistics are untouched)
        :raises ValueError: per-frame statistics and ``obs`` is not the previous observation shifted by one frame
        """
        if self.per_frame:
            return self._update_normalize_frame(obs, where, episode_start)
        out = np.empty(obs.shape, dtype=np.float32)
        x = _numbers(obs[0])
        if x.ndim != 1:
            x = x.reshape(-1)
        mean, p, count = self._flat_buffers()
        flat_out = out.reshape(-1)  # (the kernel copies the time feature, past the statistics)
        enabled = self.enabled
        # the kernel of WelfordMeanVar.normalize_one, called directly on the buffers (once per env step)
        new_count = welford_kernel()(x, mean, p, int(count[0]), enabled, enabled, self.epsilon, flat_out)
        if new_count < 0:
            _raise_non_finite(obs, where)
        count[0] = new_count
        return out

    def _update_normalize_frame(self, obs: np.ndarray, where: str, episode_start: bool) -> np.ndarray:
        """:meth:`update_normalize` with per-frame statistics."""
        frames = _numbers(obs[0]).reshape(obs.shape[1], -1)
        out = np.empty(obs.shape, dtype=np.float32)
        stacked = out.reshape(frames.shape)
        previous = self._stack
        start = episode_start or previous is None
        if not start:
            assert previous is not None
            if not np.array_equal(frames[:-1], previous[0]):
                raise ValueError(
                    f"Per-frame observation statistics: the {where}'s observation is not the previous one shifted "
                    f"by one frame (frames stacked along the first axis of shape {self.shape}, newest last, as "
                    "FrameStackObservation stacks them). Use normalize_observations='per_entry' for other "
                    "observations."
                )
        mean, p, count = self._flat_buffers()
        enabled, eps, kernel = self.enabled, self.epsilon, welford_kernel()
        finite = not (start and frames.dtype.kind == "f" and not np.isfinite(frames).all())
        new_count = kernel(frames[-1], mean, p, int(count[0]), enabled, enabled, eps, stacked[-1]) if finite else -1
        if new_count < 0:
            _raise_non_finite(obs, where)
        count[0] = new_count
        if start:  # the older frames of a new stack, with the statistics the newest was normalized with
            for j in range(len(frames) - 1):
                kernel(frames[j], mean, p, new_count, False, enabled, eps, stacked[j])
        else:
            assert previous is not None
            stacked[:-1] = previous[1][1:]
        self._stack = (frames[1:].copy(), stacked)
        return out


def _raise_non_finite(obs: np.ndarray, where: str) -> None:
    check_finite(np.asarray(obs), where=where)
    raise NonFiniteInputError(f"The {where} returned a non-finite observation: {obs!r}")


def stacks_frames(venv: VecEnv) -> bool:
    """
    Whether the observations of ``venv`` stack frames along their first axis, newest last: its envs are wrapped by
    Gymnasium's ``FrameStackObservation`` (or by a wrapper declaring ``frames_stacked_first = True``, such as
    :class:`~sb3_stream.envs.atari.AtariPreprocessing`) and the observations have shape ``(stack_size, ...)`` with
    at least two dims (what per-frame observation statistics need).
    """
    shape = getattr(venv.observation_space, "shape", None)
    if not shape or len(shape) < 2:
        return False
    try:
        stacked = venv.env_is_wrapped(gym.wrappers.FrameStackObservation)[0]
        if not stacked and venv.get_attr("frames_stacked_first")[0] is not True:
            return False
        stack_size = venv.get_attr("stack_size")[0]
    except (AttributeError, IndexError):
        return False
    return bool(stack_size == shape[0])


def time_limit_of(venv: VecEnv) -> int | None:
    """
    The time limit of the (first) wrapped environment: its spec's ``max_episode_steps``, else the limit of
    a ``gymnasium.wrappers.TimeLimit`` the user applied (found in the wrappers of a ``DummyVecEnv``).
    """
    try:
        spec = venv.get_attr("spec", indices=[0])[0]
    except Exception:
        spec = None
    limit = getattr(spec, "max_episode_steps", None)
    if limit:
        return int(limit)
    env: Any = getattr(venv.unwrapped, "envs", [None])[0]
    while isinstance(env, gym.Wrapper):
        if isinstance(env, gym.wrappers.TimeLimit):
            return int(env._max_episode_steps)
        env = env.env
    return None


def find_time_feature(venv: VecEnv) -> int | None:
    """
    The time limit of the time feature that ``venv`` already appends (a :class:`VecTimeFeature`, or a
    :class:`TimeFeature` inside a ``DummyVecEnv``), or ``None`` when it appends none.
    """
    env: Any = venv
    while isinstance(env, VecEnvWrapper):
        if isinstance(env, VecTimeFeature):
            return env.max_episode_steps
        env = env.venv
    env = getattr(env, "envs", [None])[0]
    while isinstance(env, gym.Wrapper):
        if isinstance(env, TimeFeature):
            return env.max_episode_steps
        env = env.env
    return None


def time_feature_space(space: spaces.Space) -> spaces.Box:
    """``space`` with the time feature's entry ``[−½, ½]`` appended (1-D Box spaces only)."""
    if not isinstance(space, spaces.Box) or len(space.shape) != 1:
        raise ValueError(f"The time feature needs a 1-D Box observation space, got {space}")
    dtype = np.result_type(space.dtype, np.float32)
    low = np.append(space.low.astype(dtype), dtype.type(-0.5))
    high = np.append(space.high.astype(dtype), dtype.type(0.5))
    return spaces.Box(low=low, high=high, dtype=dtype)  # type: ignore[arg-type]


def _with_time_feature(obs: np.ndarray, elapsed: int, limit: int, dtype: np.dtype) -> np.ndarray:
    """``[obs, elapsed/limit − ½]`` (the paper's time feature; ½ at the time limit)."""
    out = np.empty(obs.shape[-1] + 1, dtype=dtype)
    out[:-1] = obs
    out[-1] = elapsed / limit - 0.5
    return out


class TimeFeature(gym.Wrapper):
    """
    Append the time feature ``t/T − ½ ∈ [−½, ½]`` to a 1-D observation (paper, appendix F; ``t`` steps
    since the reset, ``½`` at the time limit ``T``). Use it around a plain ``gymnasium.make(...)`` env to
    evaluate or deploy a model trained with the time feature.

    :param env: the environment (1-D Box observations)
    :param max_episode_steps: the time limit ``T`` (default: the env spec's, or its ``TimeLimit``'s)
    """

    def __init__(self, env: gym.Env, max_episode_steps: int | None = None) -> None:
        super().__init__(env)
        limit = max_episode_steps
        if limit is None:
            limit = getattr(env.spec, "max_episode_steps", None)
            wrapped: Any = env
            while not limit and isinstance(wrapped, gym.Wrapper):
                if isinstance(wrapped, gym.wrappers.TimeLimit):
                    limit = wrapped._max_episode_steps
                wrapped = wrapped.env
        if not limit:
            raise ValueError("TimeFeature needs a time limit: pass max_episode_steps or wrap with TimeLimit first")
        self.max_episode_steps = int(limit)
        self.observation_space = time_feature_space(env.observation_space)
        self._dtype: np.dtype = self.observation_space.dtype  # type: ignore[assignment]
        self._elapsed = 0

    def reset(self, **kwargs: Any) -> tuple[np.ndarray, dict[str, Any]]:
        obs, info = self.env.reset(**kwargs)
        self._elapsed = 0
        return _with_time_feature(obs, 0, self.max_episode_steps, self._dtype), info  # type: ignore[arg-type]

    def step(self, action: Any) -> tuple[np.ndarray, SupportsFloat, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        self._elapsed += 1
        return (
            _with_time_feature(obs, self._elapsed, self.max_episode_steps, self._dtype),
            reward,
            terminated,
            truncated,
            info,
        )  # type: ignore[arg-type]


class VecTimeFeature(VecEnvWrapper):
    """
    The time feature of :class:`TimeFeature` for a VecEnv (the terminal observation gets it too).

    :param venv: the vectorized environment (1-D Box observations)
    :param max_episode_steps: the time limit ``T`` (default: :func:`time_limit_of`)
    """

    def __init__(self, venv: VecEnv, max_episode_steps: int | None = None) -> None:
        limit = max_episode_steps if max_episode_steps is not None else time_limit_of(venv)
        if not limit:
            raise ValueError(
                "The time feature needs a time limit: the environment has no spec.max_episode_steps and no "
                "TimeLimit wrapper; pass max_episode_steps or turn the time feature off"
            )
        super().__init__(venv, observation_space=time_feature_space(venv.observation_space))
        self.max_episode_steps = int(limit)
        self._dtype: np.dtype = self.observation_space.dtype  # type: ignore[assignment]
        self._elapsed = np.zeros(self.num_envs, dtype=np.int64)

    def reset(self) -> np.ndarray:  # type: ignore[override]
        obs = self.venv.reset()
        self._elapsed[:] = 0
        return self._append(obs)  # type: ignore[arg-type]

    def _append(self, obs: np.ndarray) -> np.ndarray:
        out = np.empty((obs.shape[0], obs.shape[1] + 1), dtype=self._dtype)
        out[:, :-1] = obs
        if len(out) == 1:
            out[0, -1] = int(self._elapsed[0]) / self.max_episode_steps - 0.5
        else:
            out[:, -1] = self._elapsed / self.max_episode_steps - 0.5
        return out

    def step_wait(self) -> VecEnvStepReturn:
        return self._process(*self.venv.step_wait())

    def step(self, actions: np.ndarray) -> VecEnvStepReturn:
        """``step_async`` + ``step_wait`` in one call (this wrapper needs nothing in between)."""
        return self._process(*self.venv.step(actions))

    def _process(self, obs: Any, rewards: np.ndarray, dones: np.ndarray, infos: list[dict]) -> VecEnvStepReturn:
        if self.num_envs == 1:  # the stream algorithms' case: Python scalars only
            elapsed_0 = int(self._elapsed[0]) + 1
            if dones[0]:
                terminal = infos[0].get("terminal_observation")
                if terminal is not None:
                    infos[0]["terminal_observation"] = _with_time_feature(
                        terminal, elapsed_0, self.max_episode_steps, self._dtype
                    )
                elapsed_0 = 0
            self._elapsed[0] = elapsed_0
            out = np.empty((1, obs.shape[1] + 1), dtype=self._dtype)
            out[0, :-1] = obs[0]
            out[0, -1] = elapsed_0 / self.max_episode_steps - 0.5
            return out, rewards, dones, infos
        elapsed = self._elapsed
        elapsed += 1
        for i in range(self.num_envs):
            if dones[i]:
                terminal = infos[i].get("terminal_observation")
                if terminal is not None:
                    infos[i]["terminal_observation"] = _with_time_feature(
                        terminal, int(elapsed[i]), self.max_episode_steps, self._dtype
                    )
                elapsed[i] = 0
        return self._append(obs), rewards, dones, infos


class RewardScaler:
    """
    Reward scaling of the paper (Alg. 5): the return trace ``u ← γ(1−T)u + r`` (``T`` the done flag of this
    step) updates a :class:`WelfordMeanVar`, and the reward is divided by ``√(σ²_u + ε)`` (no mean
    subtraction, no clipping).

    :param gamma: discount factor of the trace ``u``
    :param epsilon: ε added to the variance
    :param num_envs: number of parallel traces
    """

    def __init__(self, gamma: float = 0.99, epsilon: float = 1e-8, num_envs: int = 1) -> None:
        if not (0.0 <= gamma <= 1.0):
            raise ValueError(f"Invalid gamma={gamma!r}: expected a number in [0, 1]")
        self.gamma = float(gamma)
        self.epsilon = float(epsilon)
        self.ret_rms = WelfordMeanVar(())
        self.returns = np.zeros(num_envs)

    @property
    def std(self) -> float:
        """``√(σ²_u + ε)``: scaled rewards times this are rewards."""
        return math.sqrt(float(self.ret_rms.var) + self.epsilon)

    def reset(self, num_envs: int | None = None) -> None:
        """Zero the return traces (environment reset)."""
        self.returns = np.zeros(len(self.returns) if num_envs is None else num_envs)

    def scale(self, rewards: np.ndarray, dones: np.ndarray, training: bool) -> np.ndarray:
        """Advance the traces with this step's rewards (and update the statistics if ``training``); scale."""
        values = rewards.tolist()
        if not all(map(math.isfinite, values)):
            check_finite(np.zeros(1), rewards)
        ret_rms, returns, gamma = self.ret_rms, self.returns, self.gamma
        for i, reward in enumerate(values):
            u = reward if dones[i] else gamma * float(returns[i]) + reward  # u ← γ(1−T)u + r
            returns[i] = u
            if training:
                ret_rms.update_one(u)
        count = int(ret_rms._count[0])
        var = float(ret_rms.p) / (count - 1) if count >= 2 else 1.0
        return np.asarray(rewards * (1.0 / math.sqrt(var + self.epsilon)), dtype=np.float32)


class VecScaleReward(VecEnvWrapper):
    """
    Apply a :class:`RewardScaler` to a VecEnv's rewards. The stream algorithms own the scaler (it is saved
    with the model) and put this wrapper on their training environment.

    :param venv: the vectorized environment
    :param scaler: the reward scaler (default: a new one with ``gamma``)
    :param gamma: discount factor of a new scaler's return trace
    :param training: update the statistics
    """

    def __init__(
        self, venv: VecEnv, scaler: RewardScaler | None = None, gamma: float = 0.99, training: bool = True
    ) -> None:
        super().__init__(venv)
        self.scaler = RewardScaler(gamma, num_envs=venv.num_envs) if scaler is None else scaler
        self.training = training

    def reset(self) -> np.ndarray:  # type: ignore[override]
        self.scaler.reset(self.num_envs)
        return self.venv.reset()  # type: ignore[return-value]

    def step_wait(self) -> VecEnvStepReturn:
        obs, rewards, dones, infos = self.venv.step_wait()
        return obs, self.scaler.scale(rewards, dones, self.training), dones, infos

    def step(self, actions: np.ndarray) -> VecEnvStepReturn:
        """``step_async`` + ``step_wait`` in one call (this wrapper needs nothing in between)."""
        obs, rewards, dones, infos = self.venv.step(actions)
        return obs, self.scaler.scale(rewards, dones, self.training), dones, infos

    def unnormalize_reward(self, reward: np.ndarray) -> np.ndarray:
        """Scaled rewards (or predictions of scaled returns) back in reward units."""
        return reward * self.scaler.std


class StreamNormalize(VecNormalize):
    """
    The stream-x paper's data scaling for any SB3 algorithm, as a ``VecNormalize``: Welford observation
    normalization, reward scaling by the running standard deviation of the discounted return trace, and
    the time feature. (The stream algorithms do not use it: their policies own the observation
    statistics, see :class:`ObservationNormalizer`.)

    Being a ``VecNormalize`` subclass, it is found by ``get_vec_normalize_env()``, synchronised by
    ``EvalCallback`` (``sync_envs_normalization`` copies ``obs_rms`` / ``ret_rms``), saved by
    ``CheckpointCallback(save_vecnormalize=True)``, and saved / loaded by rl-zoo as ``vecnormalize.pkl``.

    Per step (single env): the observation ``x`` updates the statistics first and is returned as
    ``(x − μ)/√(σ² + ε)``; on an episode end the terminal observation (``infos[i]["terminal_observation"]``)
    is processed like that before the first observation of the next episode. Rewards go through a
    :class:`RewardScaler`. Nothing is clipped.

    :param venv: the vectorized environment to wrap
    :param training: update the statistics (set ``False`` for evaluation environments)
    :param norm_obs: normalize observations
    :param norm_reward: scale rewards
    :param gamma: discount factor of the reward trace ``u``
    :param epsilon: ε added to the variances
    :param time_feature: append the time feature ``t/T_max − ½ ∈ [−½, ½]`` (½ at the time limit):
        ``True``, ``False`` or ``"auto"`` (on when the environment has a time limit and 1-D observations)
    :param max_episode_steps: the time limit ``T_max`` for the time feature (default: :func:`time_limit_of`)
    :param check_inputs: raise :class:`NonFiniteInputError` on NaN / Inf observations or rewards
    """

    obs_rms: WelfordMeanVar  # type: ignore[assignment]
    observation_space: spaces.Box

    def __init__(
        self,
        venv: VecEnv,
        training: bool = True,
        norm_obs: bool = True,
        norm_reward: bool = True,
        gamma: float = 0.99,
        epsilon: float = 1e-8,
        time_feature: bool | str = "auto",
        max_episode_steps: int | None = None,
        check_inputs: bool = True,
    ) -> None:
        obs_space = venv.observation_space
        if not isinstance(obs_space, spaces.Box):
            raise ValueError(
                f"StreamNormalize supports Box observation spaces only, not {obs_space}. "
                "Flatten Dict observations first (gymnasium.wrappers.FlattenObservation)."
            )
        if time_feature not in (True, False, "auto"):
            raise ValueError(f"Invalid time_feature={time_feature!r}: expected True, False or 'auto'")
        # VecNormalize.__init__ would build RunningMeanStd objects; set the attributes ourselves
        super(VecNormalize, self).__init__(venv)  # VecEnvWrapper.__init__
        self.norm_obs = norm_obs
        self.norm_reward = norm_reward
        self.norm_obs_keys = None
        self.training = training
        self.gamma = gamma
        self.epsilon = epsilon
        self.clip_obs = math.inf
        self.clip_reward = math.inf
        self.check_inputs = check_inputs
        self.obs_rms = WelfordMeanVar(obs_space.shape)
        self.reward_scaler = RewardScaler(gamma, epsilon, self.num_envs)
        self.old_reward = np.array([])

        limit = max_episode_steps if max_episode_steps is not None else time_limit_of(venv)
        if time_feature is True and (limit is None or len(obs_space.shape) != 1):
            raise ValueError(
                "time_feature=True needs a time limit and 1-D observations: the environment has "
                f"max_episode_steps={limit} and observation shape {obs_space.shape}; pass max_episode_steps or use "
                "time_feature='auto' / False"
            )
        self.time_feature = bool(limit is not None and len(obs_space.shape) == 1 and time_feature in (True, "auto"))
        self.max_episode_steps = limit if self.time_feature else None
        self._elapsed = np.zeros(self.num_envs, dtype=np.int64)
        self._inner_observation_space = obs_space
        self.observation_space = self._outer_space(obs_space)

    @property  # type: ignore[override]  # a WelfordMeanVar where SB3 has a RunningMeanStd
    def ret_rms(self) -> WelfordMeanVar:
        """Statistics of the return trace (SB3's name)."""
        return self.reward_scaler.ret_rms

    @ret_rms.setter
    def ret_rms(self, value: WelfordMeanVar) -> None:
        self.reward_scaler.ret_rms = value

    @property
    def returns(self) -> np.ndarray:
        """The return traces ``u`` (SB3's name)."""
        return self.reward_scaler.returns

    @returns.setter
    def returns(self, value: np.ndarray) -> None:
        self.reward_scaler.returns = value

    def _outer_space(self, space: spaces.Box) -> spaces.Box:
        """The observation space seen by the agent: floats when normalized, plus the time feature."""
        if self.norm_obs:
            space = spaces.Box(-np.inf, np.inf, space.shape, np.float32)
        if self.time_feature:
            space = time_feature_space(space)
            return spaces.Box(space.low.astype(np.float32), space.high.astype(np.float32), dtype=np.float32)
        return space

    # ------------------------------------------------------------------ pickling / venv
    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        del state["venv"]
        state.pop("class_attributes", None)
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self.venv = None  # type: ignore[assignment]

    def set_venv(self, venv: VecEnv) -> None:
        """Attach an (unwrapped) VecEnv after unpickling; checks its observation space."""
        if self.venv is not None:
            raise ValueError("Trying to set venv of already initialized StreamNormalize wrapper.")
        if venv.observation_space.shape != self._inner_observation_space.shape:
            raise ValueError(
                f"The environment's observation shape {venv.observation_space.shape} does not match the saved "
                f"normalization statistics' shape {self._inner_observation_space.shape}"
            )
        self.venv = venv
        self.num_envs = venv.num_envs
        self.class_attributes = dict(inspect.getmembers(self.__class__))
        self.render_mode = venv.render_mode
        if self.returns.shape != (self.num_envs,):
            self.reward_scaler.reset(self.num_envs)
            self._elapsed = np.zeros(self.num_envs, dtype=np.int64)

    # ------------------------------------------------------------------ transforms
    def _process_obs(self, x: np.ndarray, elapsed: int, out: np.ndarray, where: str = "environment") -> None:
        """Update (if training) and normalize one observation into ``out``, then add the time feature."""
        flat_out = out.reshape(-1)
        update = self.training and self.norm_obs
        if not self.obs_rms.normalize_one(x, flat_out, update, self.norm_obs, self.epsilon):
            if self.check_inputs:
                check_finite(np.asarray(x), where=where)
            flat_out[: x.size] = np.ravel(x)  # not checking: the statistics stay untouched
        if self.time_feature:
            assert self.max_episode_steps is not None
            flat_out[-1] = elapsed / self.max_episode_steps - 0.5

    def _normalize_obs(self, obs: np.ndarray, obs_rms: Any) -> np.ndarray:  # type: ignore[override]
        return ((obs - obs_rms.mean) / np.sqrt(obs_rms.var + self.epsilon)).astype(np.float32)

    def normalize_obs(self, obs: np.ndarray) -> np.ndarray:  # type: ignore[override]
        """Normalize observations without updating the statistics (no time feature added)."""
        if self.norm_obs:
            return self._normalize_obs(obs, self.obs_rms)
        return obs

    def normalize_reward(self, reward: np.ndarray) -> np.ndarray:
        """Scale rewards by the running standard deviation of the return trace (no update)."""
        if self.norm_reward:
            reward = reward / self.reward_scaler.std
        return np.asarray(reward, dtype=np.float32)

    def unnormalize_reward(self, reward: np.ndarray) -> np.ndarray:
        """Undo :meth:`normalize_reward` (predictions of scaled returns → reward units)."""
        if self.norm_reward:
            return reward * self.reward_scaler.std
        return reward

    # ------------------------------------------------------------------ VecEnv API
    def step_wait(self) -> VecEnvStepReturn:
        obs, rewards, dones, infos = self.venv.step_wait()
        assert isinstance(obs, np.ndarray), "StreamNormalize supports array observations only"
        self.old_obs = obs
        self.old_reward = rewards
        shape = self.observation_space.shape
        out = np.empty((self.num_envs, *shape), dtype=np.float32)
        for i in range(self.num_envs):
            elapsed = int(self._elapsed[i]) + 1
            if dones[i]:
                terminal = infos[i].get("terminal_observation")
                if terminal is not None:
                    processed = np.empty(shape, dtype=np.float32)
                    self._process_obs(terminal, elapsed, processed, "environment (terminal observation)")
                    infos[i]["terminal_observation"] = processed
                elapsed = 0
            self._elapsed[i] = elapsed
            self._process_obs(obs[i], elapsed, out[i])
        if self.norm_reward:
            return out, self.reward_scaler.scale(rewards, dones, self.training), dones, infos
        if self.check_inputs:
            check_finite(np.zeros(1), rewards)
        return out, np.asarray(rewards, dtype=np.float32), dones, infos

    def reset(self) -> np.ndarray:  # type: ignore[override]
        obs = self.venv.reset()
        assert isinstance(obs, np.ndarray), "StreamNormalize supports array observations only"
        self.old_obs = obs
        self.reward_scaler.reset(self.num_envs)
        self._elapsed = np.zeros(self.num_envs, dtype=np.int64)
        out = np.empty((self.num_envs, *self.observation_space.shape), dtype=np.float32)
        for i in range(self.num_envs):
            self._process_obs(obs[i], 0, out[i])
        return out

    @staticmethod
    def load(load_path: str, venv: VecEnv) -> StreamNormalize:  # type: ignore[override]
        """Load a saved wrapper (``save()``) and attach it to ``venv``."""
        import pickle

        with open(load_path, "rb") as file_handler:
            wrapper = pickle.load(file_handler)
        if not isinstance(wrapper, StreamNormalize):
            raise TypeError(f"{load_path} holds a {type(wrapper).__name__}, not a StreamNormalize")
        wrapper.set_venv(venv)
        return wrapper
