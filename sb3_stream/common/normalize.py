"""
Welford observation normalization, reward scaling and the time-remaining feature of the stream-x
paper (Algorithms 4–6, appendix F), as a VecEnv wrapper that SB3 recognises as a ``VecNormalize``.

Differences to SB3's ``VecNormalize`` (see the README): unbiased Welford statistics with the paper's
initial values (variance 1 until two samples are seen), no clipping, the terminal observation updates
the statistics like any other observation, the reward trace ``u ← γ(1−T)u + r`` uses the done flag of
the *current* step, and an optional time feature is appended after normalization.
"""

from __future__ import annotations

import inspect
import math
from typing import Any

import numpy as np
from gymnasium import spaces
from stable_baselines3.common.vec_env import VecEnv, VecNormalize
from stable_baselines3.common.vec_env.base_vec_env import VecEnvStepReturn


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
        raise NonFiniteInputError(
            f"The {where} returned a non-finite reward (NaN or Inf): {rewards!r}. Stream learning cannot use it; "
            "fix the environment or wrap it so that rewards are finite."
        )


class WelfordMeanVar:
    """
    Running sample mean and unbiased variance (Welford 1962; the paper's ``SampleMeanVar``, Alg. 4).

    ``n ← n+1; μ′ = μ + (x−μ)/n; p ← p + (x−μ)(x−μ′); σ² = p/(n−1)`` if ``n ≥ 2`` else ``1``.
    Attribute names follow SB3's ``RunningMeanStd`` (``mean``, ``var``, ``count``) so that SB3 and
    rl-zoo code reading them keeps working.

    :param shape: shape of one sample
    """

    def __init__(self, shape: tuple[int, ...] = ()) -> None:
        self.mean = np.zeros(shape, dtype=np.float64)
        self.p = np.zeros(shape, dtype=np.float64)
        self.count = 0

    @property
    def var(self) -> np.ndarray:
        """Unbiased sample variance ``p / (n − 1)``, or ones while fewer than two samples were seen."""
        if self.count < 2:
            return np.ones_like(self.p)
        return self.p / (self.count - 1)

    def update_one(self, x: np.ndarray | float) -> None:
        """Add one sample of shape ``shape``."""
        if self.mean.ndim == 0:  # scalar statistics (the reward trace): plain float arithmetic
            self.count += 1
            m = float(self.mean)
            diff = float(x) - m
            m += diff / self.count
            self.p = np.array(float(self.p) + diff * (float(x) - m))
            self.mean = np.array(m)
            return
        self.count += 1
        sample = np.asarray(x, dtype=np.float64)
        delta = sample - self.mean
        self.mean = self.mean + delta / self.count
        self.p = self.p + delta * (sample - self.mean)

    def update(self, batch: np.ndarray) -> None:
        """Add every row of ``batch`` (shape ``(n, *shape)``) in order."""
        for x in np.asarray(batch, dtype=np.float64):
            self.update_one(x)

    def copy(self) -> WelfordMeanVar:
        new = WelfordMeanVar(self.mean.shape)
        new.mean, new.p, new.count = self.mean.copy(), self.p.copy(), self.count
        return new

    def __repr__(self) -> str:
        return f"WelfordMeanVar(count={self.count}, mean={self.mean!r}, var={self.var!r})"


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
    One observation through Algorithm 6, in place: update ``mean``/``p`` with ``x`` (if ``training``), write
    ``(x − μ)/√(σ² + ε)`` (or ``x``) into ``out[:x.size]``. Returns the new count, or −1 if ``x`` is not finite.
    """
    if x.dtype.kind == "f" and not np.isfinite(x).all():
        return -1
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
        n = x.size
        for i in range(n):
            if not np.isfinite(x[i]):
                return -1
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


def _time_limit(venv: VecEnv) -> int | None:
    """``max_episode_steps`` of the (first) wrapped environment's spec, if it has one."""
    try:
        spec = venv.get_attr("spec", indices=[0])[0]
    except Exception:
        return None
    limit = getattr(spec, "max_episode_steps", None)
    return int(limit) if limit else None


class StreamNormalize(VecNormalize):
    """
    The stream-x paper's data scaling as a ``VecNormalize``: Welford observation normalization,
    reward scaling by the running standard deviation of the discounted return trace, and the
    time-remaining feature.

    Being a ``VecNormalize`` subclass, it is found by ``get_vec_normalize_env()``, synchronised by
    ``EvalCallback`` (``sync_envs_normalization`` copies ``obs_rms`` / ``ret_rms``), saved by
    ``CheckpointCallback(save_vecnormalize=True)``, and saved / loaded by rl-zoo as ``vecnormalize.pkl``.

    Per step (single env): the observation ``x`` updates the statistics first and is returned as
    ``(x − μ)/√(σ² + ε)``; on an episode end the terminal observation (``infos[i]["terminal_observation"]``)
    is processed like that before the first observation of the next episode. The reward trace is
    ``u ← γ(1−T)u + r`` with ``T`` the done flag of this step, the statistics of ``u`` are updated and
    ``r/√(σ²_u + ε)`` is returned. Nothing is clipped.

    :param venv: the vectorized environment to wrap
    :param training: update the statistics (set ``False`` for evaluation environments)
    :param norm_obs: normalize observations
    :param norm_reward: scale rewards
    :param gamma: discount factor of the reward trace ``u``
    :param epsilon: ε added to the variances
    :param time_feature: append the time feature ``t/T_max − ½ ∈ [−½, ½]`` (½ at the time limit):
        ``True``, ``False`` or ``"auto"`` (on when the environment has a time limit)
    :param max_episode_steps: the time limit ``T_max`` for the time feature (default: the env spec's)
    :param check_inputs: raise :class:`NonFiniteInputError` on NaN / Inf observations or rewards
    """

    obs_rms: WelfordMeanVar  # type: ignore[assignment]
    ret_rms: WelfordMeanVar  # type: ignore[assignment]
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
        if not (0.0 <= gamma <= 1.0):
            raise ValueError(f"Invalid gamma={gamma!r}: expected a number in [0, 1]")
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
        self.ret_rms = WelfordMeanVar(())
        self.returns = np.zeros(self.num_envs)
        self.old_reward = np.array([])

        limit = max_episode_steps if max_episode_steps is not None else _time_limit(venv)
        if time_feature is True and limit is None:
            raise ValueError(
                "time_feature=True needs a time limit: the environment has no spec.max_episode_steps; "
                "pass max_episode_steps or use time_feature='auto' / False"
            )
        self.time_feature = bool(limit is not None and time_feature in (True, "auto"))
        self.max_episode_steps = limit if self.time_feature else None
        self._elapsed = np.zeros(self.num_envs, dtype=np.int64)
        self._inner_observation_space = obs_space
        self.observation_space = self._outer_space(obs_space)
        self._kernel = welford_kernel()

    def _outer_space(self, space: spaces.Box) -> spaces.Box:
        """The observation space seen by the agent: floats when normalized, plus the time feature."""
        if self.time_feature and len(space.shape) != 1:
            raise ValueError(f"The time feature needs a 1-D observation space, got shape {space.shape}")
        if self.norm_obs:
            low = np.full(space.shape, -np.inf, dtype=np.float32)
            high = np.full(space.shape, np.inf, dtype=np.float32)
        else:
            low, high = space.low.astype(np.float32), space.high.astype(np.float32)
        if self.time_feature:
            low, high = np.append(low, np.float32(-0.5)), np.append(high, np.float32(0.5))
        elif not self.norm_obs:
            return space
        return spaces.Box(low=low, high=high, dtype=np.float32)

    # ------------------------------------------------------------------ pickling / venv
    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        del state["venv"]
        state.pop("class_attributes", None)
        state.pop("_kernel", None)
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self.venv = None  # type: ignore[assignment]
        self._kernel = welford_kernel()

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
            self.returns = np.zeros(self.num_envs)
            self._elapsed = np.zeros(self.num_envs, dtype=np.int64)

    def get_statistics(self) -> dict[str, Any]:
        """A copy of everything needed to resume normalization exactly (statistics and traces)."""
        return {
            "obs_rms": self.obs_rms.copy(),
            "ret_rms": self.ret_rms.copy(),
            "returns": self.returns.copy(),
            "elapsed": self._elapsed.copy(),
        }

    def set_statistics(self, stats: dict[str, Any]) -> None:
        """Restore what :meth:`get_statistics` returned."""
        if stats["obs_rms"].mean.shape != self.obs_rms.mean.shape:
            raise ValueError(
                f"Saved observation statistics have shape {stats['obs_rms'].mean.shape}, "
                f"the environment {self.obs_rms.mean.shape}"
            )
        self.obs_rms = stats["obs_rms"].copy()
        self.ret_rms = stats["ret_rms"].copy()
        if stats["returns"].shape == self.returns.shape:
            self.returns = stats["returns"].copy()
            self._elapsed = stats["elapsed"].copy()

    # ------------------------------------------------------------------ transforms
    def _process_obs(self, x: np.ndarray, elapsed: int, out: np.ndarray, where: str = "environment") -> None:
        """Update (if training) and normalize one observation into ``out``, then add the time feature."""
        rms = self.obs_rms
        flat_out = out if out.ndim == 1 else out.reshape(-1)
        mean, p = rms.mean, rms.p
        if mean.ndim != 1:
            mean, p = mean.reshape(-1), p.reshape(-1)
        count = self._kernel(
            x if x.ndim == 1 else x.reshape(-1),
            mean,
            p,
            rms.count,
            self.training and self.norm_obs,
            self.norm_obs,
            self.epsilon,
            flat_out,
        )
        if count < 0:
            if self.check_inputs:
                check_finite(np.asarray(x), where=where)
            count = rms.count  # not checking: the statistics stay untouched, the output is non-finite
            flat_out[: x.size] = np.ravel(x)
        rms.count = count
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
            reward = reward / np.sqrt(self.ret_rms.var + self.epsilon)
        return np.asarray(reward, dtype=np.float32)

    def unnormalize_reward(self, reward: np.ndarray) -> np.ndarray:
        """Undo :meth:`normalize_reward` (predictions of scaled returns → cumulant units)."""
        if self.norm_reward:
            return reward * np.sqrt(self.ret_rms.var + self.epsilon)
        return reward

    # ------------------------------------------------------------------ VecEnv API
    def step_wait(self) -> VecEnvStepReturn:
        obs, rewards, dones, infos = self.venv.step_wait()
        assert isinstance(obs, np.ndarray), "StreamNormalize supports array observations only"
        if self.check_inputs and not all(math.isfinite(r) for r in rewards.tolist()):
            check_finite(np.asarray(obs), rewards)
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
            ret_rms = self.ret_rms
            for i in range(self.num_envs):
                # u ← γ(1−T)u + r, with T the done flag of this step
                u = 0.0 if dones[i] else self.gamma * float(self.returns[i])
                u += float(rewards[i])
                self.returns[i] = u
                if self.training:
                    ret_rms.update_one(u)
            var_u = float(ret_rms.p) / (ret_rms.count - 1) if ret_rms.count >= 2 else 1.0
            scale = 1.0 / math.sqrt(var_u + self.epsilon)
            return out, np.asarray(rewards * scale, dtype=np.float32), dones, infos
        return out, np.asarray(rewards, dtype=np.float32), dones, infos

    def reset(self) -> np.ndarray:  # type: ignore[override]
        obs = self.venv.reset()
        assert isinstance(obs, np.ndarray), "StreamNormalize supports array observations only"
        self.old_obs = obs
        self.returns = np.zeros(self.num_envs)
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
