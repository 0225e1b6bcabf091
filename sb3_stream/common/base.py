"""
The shared base of the stream-x algorithms: an SB3 ``BaseAlgorithm`` whose ``learn`` loop makes one
update per environment step, with no buffer, no batch and no target network.

Subclasses implement three hooks:

- ``_setup_model()`` building the policy (and its stream optimizer) from attributes only,
- ``_make_learner()`` returning the per-step learner (autograd reference or fused kernel),
- ``_stream_step(obs)`` choosing the action and ``_stream_update(...)`` applying the algorithm's
  update to one transition; both run inside :meth:`StreamAlgorithm.learn`.
"""

from __future__ import annotations

import inspect
import io
import json
import math
import pathlib
import sys
import time
import warnings
import zipfile
from abc import abstractmethod
from collections.abc import Callable, Iterable
from typing import Any, ClassVar, TypeVar, cast

import numpy as np
import torch
from gymnasium import spaces
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.env_util import is_wrapped
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, Schedule
from stable_baselines3.common.utils import safe_mean
from stable_baselines3.common.vec_env import VecEnv, is_vecenv_wrapped, unwrap_vec_normalize
from stable_baselines3.common.vec_env.patch_gym import _patch_env

from sb3_stream.common.checks import check_keywords, check_policy_kwargs
from sb3_stream.common.learner import BACKENDS, Learner
from sb3_stream.common.normalize import (
    OBS_STATISTICS,
    ObservationNormalizer,
    RewardScaler,
    VecScaleReward,
    VecTimeFeature,
    check_finite,
    find_time_feature,
    stacks_frames,
    time_limit_of,
)
from sb3_stream.common.optim import StreamOptimizer, get_stream_optimizer_class
from sb3_stream.common.policies import NormalizedInputPolicy
from sb3_stream.common.utils import (
    DivergenceError,
    atomic_write,
    check_finite_parameters,
    configure_single_sample_torch,
)
from sb3_stream.common.vec_env import StreamVecEnv

SelfStreamAlgorithm = TypeVar("SelfStreamAlgorithm", bound="StreamAlgorithm")


class StreamAlgorithm(BaseAlgorithm):
    """
    Base class of the stream-x algorithms (one transition, one update).

    :param policy: the policy model (a name from ``policy_aliases`` or a class)
    :param env: the environment (a Gymnasium env, a VecEnv with one env, or a registered id)
    :param learning_rate: step size α of the optimizer (ObGD: 1.0 in the paper); a constant or a
        schedule of the remaining progress (from 1 to 0)
    :param gamma: discount factor γ
    :param lamda: eligibility-trace decay λ
    :param optimizer: ``"ObGD"`` (the paper's), ``"AdaptiveObGD"``, ``"Adam"`` or ``"SGD"`` (the
        "classic" ablations with traces), ``"Backtracking"`` (the paper's idealized Algorithm 2, value-based
        algorithms only), or a stream optimizer class
    :param optimizer_kwargs: extra keyword arguments of the optimizer (e.g. ``betas`` for Adam)
    :param layer_norm: LayerNorm (no affine, per sample) before every hidden LeakyReLU
    :param sparse_init: SparseInit (sparsity ``policy_kwargs["sparsity"]``, 0.9 by default) instead of
        dense LeCun-uniform initialization
    :param normalize_observations: Welford observation normalization, the first stage of the policy
        (:class:`~sb3_stream.common.normalize.ObservationNormalizer`: its statistics are saved with the
        model and used by every way of acting, so ``predict`` takes the environment's own observations).
        ``True``: per-frame statistics (one per pixel, each frame normalized once as it arrives, before it is
        stacked: the official code's order) when the env stacks frames with ``FrameStackObservation`` (as
        :func:`~sb3_stream.envs.make_atari_env` does), else one statistic per observation entry; ``"per_frame"`` /
        ``"per_entry"`` choose (``"per_entry"`` on a frame stack: separate statistics per stack slot, every slot
        normalized at every step); ``False``: none (the ablation)
    :param scale_rewards: scale rewards by the running std of the discounted return trace (a
        :class:`~sb3_stream.common.normalize.VecScaleReward` on the training env; the
        :class:`~sb3_stream.common.normalize.RewardScaler` is saved with the model)
    :param time_feature: append the time feature ``t/T − ½`` to the observation (a
        :class:`~sb3_stream.common.normalize.VecTimeFeature` on the env): ``True``, ``False`` or ``"auto"``
        (when the env has a time limit, from its spec or a ``TimeLimit`` wrapper, and 1-D observations)
    :param timeout: what a time-limit truncation means for the update: ``"bootstrap"`` (the value of the
        terminal observation is bootstrapped from, as for any state that is not terminal) or ``"terminal"`` (its
        value is 0, as the official code does and as the time-aware setting of Pardo et al. (2018), which the
        paper's time feature follows, prescribes)
    :param overshoot_info: log ``train/overshoot_fraction``, the fraction of updates after which the error δ,
        recomputed on the same transition with the new weights, has the opposite sign (the official code's
        ``--overshooting_info``; costs the forward passes of the recomputation)
    :param backend: ``"auto"`` (fused kernel when the network is supported, autograd otherwise),
        ``"fused"`` (raise if unsupported) or ``"autograd"``
    :param num_threads: torch threads during ``learn`` (1: single samples gain nothing from more)
    :param stats_window_size: window size for the rollout logging (episodes)
    :param tensorboard_log: the log location for tensorboard (if None, no logging)
    :param policy_kwargs: additional arguments to be passed to the policy on creation
    :param verbose: 0 no output, 1 info messages, 2 debug messages
    :param seed: seed for the pseudo random generators
    :param device: device for the networks; stream learning runs best on ``"cpu"``
    :param _init_setup_model: whether or not to build the network at the creation of the instance
    :param kwargs: nothing else is accepted (an unknown keyword raises a ``TypeError`` with a hint)
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {}
    #: action space types the algorithm accepts
    accepted_action_spaces: ClassVar[tuple[type[spaces.Space], ...]] = (spaces.Box, spaces.Discrete)
    #: default of ``time_feature`` for the algorithm
    policy: BasePolicy

    def __init__(
        self,
        policy: str | type[BasePolicy],
        env: GymEnv | str | None,
        learning_rate: float | Schedule = 1.0,
        gamma: float = 0.99,
        lamda: float = 0.8,
        optimizer: str | type[torch.optim.Optimizer] = "ObGD",
        optimizer_kwargs: dict[str, Any] | None = None,
        layer_norm: bool = True,
        sparse_init: bool = True,
        normalize_observations: bool | str = True,
        scale_rewards: bool = True,
        time_feature: bool | str = "auto",
        timeout: str = "bootstrap",
        overshoot_info: bool = False,
        backend: str = "auto",
        num_threads: int | None = 1,
        stats_window_size: int = 100,
        tensorboard_log: str | None = None,
        policy_kwargs: dict[str, Any] | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: torch.device | str = "cpu",
        _init_setup_model: bool = True,
        **kwargs: Any,
    ) -> None:
        # no silently dropped settings: unknown keywords and policy_kwargs the policies cannot honour raise
        check_keywords(type(self).__name__, kwargs, inspect.signature(type(self).__init__).parameters)
        family = next(c.__name__ for c in type(self).__mro__ if c.__module__.startswith("sb3_stream."))
        check_policy_kwargs(family, policy_kwargs, sparse_init=sparse_init)
        if not (0.0 <= gamma <= 1.0):
            raise ValueError(f"Invalid gamma={gamma!r}: expected a number in [0, 1]")
        if not (0.0 <= lamda <= 1.0):
            raise ValueError(f"Invalid lamda={lamda!r}: expected a number in [0, 1]")
        if backend not in BACKENDS:
            raise ValueError(f"Invalid backend={backend!r}: expected one of {BACKENDS}")
        if time_feature not in (True, False, "auto"):
            raise ValueError(f"Invalid time_feature={time_feature!r}: expected True, False or 'auto'")
        if not (isinstance(normalize_observations, bool) or normalize_observations in OBS_STATISTICS):
            raise ValueError(
                f"Invalid normalize_observations={normalize_observations!r}: expected True, False, "
                + " or ".join(repr(kind) for kind in OBS_STATISTICS)
            )
        if timeout not in ("bootstrap", "terminal"):
            raise ValueError(f"Invalid timeout={timeout!r}: expected 'bootstrap' or 'terminal'")
        if env is not None:
            from stable_baselines3.common.base_class import maybe_make_env

            env = maybe_make_env(env, verbose)
            if isinstance(getattr(env, "observation_space", None), spaces.Dict):
                # (before SB3's own check, whose hint names a MultiInputPolicy this package does not have)
                raise ValueError(self._box_only_message(env.observation_space))  # type: ignore[union-attr]
        super().__init__(
            policy=policy,
            env=env,
            learning_rate=learning_rate,
            policy_kwargs=policy_kwargs,
            stats_window_size=stats_window_size,
            tensorboard_log=tensorboard_log,
            verbose=verbose,
            device=device,
            support_multi_env=False,
            seed=seed,
        )
        self.gamma = gamma
        self.lamda = lamda
        self.optimizer = optimizer
        self.optimizer_kwargs = {} if optimizer_kwargs is None else dict(optimizer_kwargs)
        self.layer_norm = layer_norm
        self.sparse_init = sparse_init
        self.normalize_observations = normalize_observations
        #: the observation statistics, ``"per_entry"`` or ``"per_frame"`` (resolved with the first policy)
        self.obs_statistics: str | None = normalize_observations if isinstance(normalize_observations, str) else None
        self.scale_rewards = scale_rewards
        self.time_feature = time_feature
        self.timeout = timeout
        self.overshoot_info = overshoot_info
        #: updates checked for overshooting and those that overshot, since the last log dump
        self._overshoot_counts = [0, 0]
        self.backend = backend
        self.num_threads = num_threads
        #: the reward scaling statistics and return trace (saved with the model)
        self.reward_scaler: RewardScaler | None = None
        #: whether the observations carry the time feature (resolved when the env is first wrapped)
        self.uses_time_feature: bool | None = None
        #: the time limit T of the time feature
        self.time_limit: int | None = None
        #: ``_last_obs`` as the networks see it (normalized when it arrived)
        self._last_input: np.ndarray | None = None
        #: random generator of exploration (its state is saved with the model)
        self.rng = np.random.default_rng(seed)
        self.learner: Learner | None = None
        self.learner_backend: str | None = None
        self._last_dump_timesteps = 0
        #: the algorithm's class name (saved, so that loading with another class can say which one saved it)
        self.algorithm_class = type(self).__name__
        if self.env is not None:
            self._check_spaces()
            self._wrap_stream_env()
        if _init_setup_model:
            self._setup_model()

    # ------------------------------------------------------------------ environment
    @staticmethod
    def _wrap_env(env: GymEnv, verbose: int = 0, monitor_wrapper: bool = True) -> VecEnv:
        """SB3's wrapping (Monitor, VecEnv, image transpose) with the lean :class:`StreamVecEnv`."""
        if not isinstance(env, VecEnv):
            env = _patch_env(env)
            if not is_wrapped(env, Monitor) and monitor_wrapper:
                env = Monitor(env)
            env = StreamVecEnv([lambda: env])  # type: ignore[list-item, return-value]
        return BaseAlgorithm._wrap_env(env, verbose, monitor_wrapper)

    def _check_spaces(self) -> None:
        if not isinstance(self.action_space, self.accepted_action_spaces):
            accepted = ", ".join(space.__name__ for space in self.accepted_action_spaces)
            raise ValueError(
                f"{type(self).__name__} does not support the action space {self.action_space}: accepted are {accepted}"
            )
        if not isinstance(self.observation_space, spaces.Box):
            raise ValueError(self._box_only_message(self.observation_space))
        if isinstance(self.action_space, spaces.Box) and len(self.action_space.shape) != 1:
            raise ValueError(
                f"{type(self).__name__} supports 1-D Box action spaces, not shape {self.action_space.shape}: flatten "
                "the actions (gymnasium.wrappers.FlattenObservation has no action twin: reshape them in a wrapper)"
            )

    def _box_only_message(self, space: spaces.Space) -> str:
        return (
            f"{type(self).__name__} supports Box observation spaces only, not {space}. Flatten Dict observations "
            "(gymnasium.wrappers.FlattenObservation; sb3_stream.envs.make_env does it for dm_control) or one-hot "
            "encode Discrete ones."
        )

    def _wrap_stream_env(self) -> None:
        """
        Add the time feature (``VecTimeFeature``) and reward scaling (``VecScaleReward``) to ``self.env``.
        Observation normalization is not a wrapper: it is the first stage of the policy.
        """
        assert self.env is not None
        env = self.env
        existing = unwrap_vec_normalize(env)
        if existing is not None and self.normalize_observations:
            warnings.warn(
                f"The environment already has a {type(existing).__name__}: the model normalizes its (normalized) "
                "observations again with its own statistics (normalize_observations=True). The policy owns the "
                "observation statistics; remove the wrapper, or pass normalize_observations=False.",
                stacklevel=3,
            )
        env = self._add_time_feature(env)
        if self.scale_rewards and not is_vecenv_wrapped(env, VecScaleReward):  # (not twice on a set_env)
            if self.reward_scaler is None:
                self.reward_scaler = RewardScaler(self.gamma)
            env = VecScaleReward(env, self.reward_scaler)
        self.env = env
        self._vec_normalize_env = existing
        self.observation_space = env.observation_space

    def _add_time_feature(self, env: VecEnv) -> VecEnv:
        """Resolve ``time_feature`` for ``env`` (once per model; later envs must match) and apply it."""
        wanted = self.time_feature if self.uses_time_feature is None else self.uses_time_feature
        present = find_time_feature(env)
        if present is not None:
            if wanted is False:
                raise ValueError(
                    "The environment already appends the time feature (a TimeFeature / VecTimeFeature wrapper) but "
                    "time_feature=False: remove the wrapper or pass time_feature=True or 'auto'"
                )
            self.uses_time_feature, self.time_limit = True, present
            return env
        limit = self.time_limit if self.time_limit is not None else time_limit_of(env)
        one_d = isinstance(env.observation_space, spaces.Box) and len(env.observation_space.shape) == 1
        if wanted is True and (limit is None or not one_d):
            raise ValueError(
                "time_feature=True needs a time limit (spec.max_episode_steps or a TimeLimit wrapper) and 1-D "
                f"observations; the environment has time limit {limit} and observation space {env.observation_space}. "
                "Use time_feature='auto' or False, or wrap the env with TimeLimit."
            )
        self.uses_time_feature = bool(limit is not None and one_d and wanted in (True, "auto"))
        if not self.uses_time_feature:
            return env
        self.time_limit = limit
        return VecTimeFeature(env, limit)

    def wrap_eval_env(self, env: GymEnv | str) -> VecEnv:
        """
        Wrap an evaluation environment like the training one, for ``EvalCallback`` or ``evaluate_policy``:
        Monitor, a VecEnv and the time feature when the model uses it. (A plain env works too when the model
        has no time feature: the policy normalizes observations itself.) Rewards are not scaled.
        """
        from stable_baselines3.common.base_class import maybe_make_env

        venv = self._wrap_env(maybe_make_env(env, self.verbose), self.verbose)
        if self.uses_time_feature and find_time_feature(venv) is None:
            venv = VecTimeFeature(venv, self.time_limit)
        return venv

    def set_env(self, env: GymEnv, force_reset: bool = True) -> None:
        """
        Set the environment, wrapped like at construction (the time feature if the model uses it, reward
        scaling with the model's statistics).
        """
        from stable_baselines3.common.base_class import maybe_make_env

        venv = self._wrap_env(maybe_make_env(env, self.verbose), self.verbose)
        self._retire_learner()
        previous_space = self.observation_space
        self.env = venv
        self._wrap_stream_env()
        self.observation_space = previous_space
        super().set_env(self.env, force_reset=force_reset)

    # ------------------------------------------------------------------ model
    @property
    def obs_normalizer(self) -> ObservationNormalizer:
        """The policy's observation normalization (its first, non-trainable stage)."""
        return cast(NormalizedInputPolicy, self.policy).obs_normalizer

    @staticmethod
    def _saved_algorithm_class(path: str | pathlib.Path | io.BufferedIOBase) -> str | None:
        """The name of the algorithm class that saved the zip at ``path`` (``None``: unknown or not a file path)."""
        if not isinstance(path, (str, pathlib.Path)):
            return None
        for candidate in (pathlib.Path(path), pathlib.Path(f"{path}.zip")):
            if candidate.is_file():
                try:
                    with zipfile.ZipFile(candidate) as archive:
                        saved = json.loads(archive.read("data")).get("algorithm_class")
                except (OSError, KeyError, ValueError, zipfile.BadZipFile):
                    return None  # SB3's load reports what is wrong with the file
                return saved if isinstance(saved, str) else None
        return None

    @abstractmethod
    def _setup_model(self) -> None:
        """Build the policy and its stream optimizer from the attributes (also called by ``load``)."""

    def _setup_stream_model(self) -> None:
        """Common part of ``_setup_model``: schedules, seeding, threads."""
        configure_single_sample_torch(self.num_threads)
        self._setup_lr_schedule()
        self.set_random_seed(self.seed)
        self._constant_lr = not callable(self.learning_rate)
        self.learner = None
        self.learner_backend = None
        self._statistics_count = 0
        self._statistics_sums: dict[str, float] = {}

    def _stream_policy_kwargs(self, **kappas: float) -> dict[str, Any]:
        """
        The policy's keyword arguments: the ablation switches, the observation normalization, the time
        feature, the κ values, the user's ``policy_kwargs`` and the stream optimizer.
        """
        if self.obs_statistics is None:
            self.obs_statistics = "per_frame" if self.env is not None and stacks_frames(self.env) else "per_entry"
        return {
            "layer_norm": self.layer_norm,
            "sparse_init": self.sparse_init,
            "normalize_observations": bool(self.normalize_observations),
            "obs_statistics": self.obs_statistics,
            "time_feature": bool(self.uses_time_feature),
            **kappas,
            **self.policy_kwargs,
            "optimizer_class": get_stream_optimizer_class(self.optimizer),
            "optimizer_kwargs": {"gamma": self.gamma, "lamda": self.lamda, **self.optimizer_kwargs},
        }

    @abstractmethod
    def _make_learner(self, backend: str) -> tuple[Learner, str]:
        """
        Build the per-step learner for ``backend`` (``"auto"``, ``"fused"`` or ``"autograd"``).

        :return: the learner and a message explaining the choice (logged)
        """

    def _retire_learner(self) -> None:
        """Drop the learner (a new one is built by the next ``learn()``), keeping its statistics."""
        self._collect_statistics()
        self.learner = None

    def _build_learner(self) -> None:
        self._retire_learner()
        self.learner, reason = self._make_learner(self.backend)
        self.learner_backend = self.learner.backend
        if self.verbose >= 1:
            print(f"{type(self).__name__}: {self.learner_backend} update backend ({reason})")

    def _reset_traces(self) -> None:
        """Zero every eligibility trace (episode boundary outside the learn loop, e.g. env reset)."""
        cast(StreamOptimizer, self.policy.optimizer).reset_traces()

    def _excluded_save_params(self) -> list[str]:
        return [
            *super()._excluded_save_params(),
            "learner",
            "_statistics_count",
            "_statistics_sums",
            "_overshoot_counts",
        ]

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        return ["policy", "policy.optimizer"], []

    # ------------------------------------------------------------------ per-step hooks
    @abstractmethod
    def _stream_step(self, obs: np.ndarray) -> tuple[Any, np.ndarray]:
        """
        Choose the action for observation ``obs`` (shape ``(1, *obs_shape)``).

        :return: the action as the learner needs it, and the batch of actions for ``env.step``
        """

    @abstractmethod
    def _stream_update(
        self,
        obs: np.ndarray,
        action: Any,
        reward: float,
        next_obs: np.ndarray,
        terminated: bool,
        done: bool,
        new_obs: np.ndarray,
    ) -> None:
        """
        Learn from one transition ``(S, A, R, S′)``.

        :param obs: S
        :param action: A as returned by :meth:`_stream_step`
        :param reward: R (scaled when reward scaling is on)
        :param next_obs: S′ (the terminal observation at an episode end)
        :param terminated: S′ is terminal (``v̂(S′) = 0``); ``False`` on a time-limit truncation
        :param done: the episode ended (terminated or truncated): traces are reset after the update
        :param new_obs: the observation the agent acts on next (the first one of the next episode if ``done``)
        """

    def _raise_divergence(self, delta: float, trace_norm: float) -> None:
        raise DivergenceError(
            f"TD error δ={delta!r}, trace L1 norm "
            f"‖z‖₁={trace_norm!r} (inf: a new weight or trace would not be finite, or a weight would pass 1e12). "
            "Nothing of this step was "
            "written (weights, traces and normalization statistics are those before it), so the model can be saved "
            "and trained on with a smaller step size. Typical causes: a step size too large for the optimizer "
            "(e.g. Adam without ObGD), unnormalized inputs, or non-finite network outputs."
        )

    # ------------------------------------------------------------------ learn
    def learn(
        self: SelfStreamAlgorithm,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int | None = 10,
        tb_log_name: str | None = None,
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfStreamAlgorithm:
        """
        Learn from ``total_timesteps`` environment steps, one update per step.

        :param total_timesteps: number of environment steps
        :param callback: callback(s) called after every step (after its update)
        :param log_interval: dump the logs every ``log_interval`` episodes (``None``: never)
        :param tb_log_name: name of the TensorBoard run (default: the algorithm's class name)
        :param reset_num_timesteps: start counting from 0 (and reset the env and the traces)
        :param progress_bar: display a progress bar (tqdm / rich)
        :return: the trained model
        """
        if self.env is None:
            raise ValueError("This model has no environment: pass one to load() or call set_env() before learn()")
        if log_interval is not None and (isinstance(log_interval, bool) or not int(log_interval) >= 1):
            raise ValueError(f"Invalid log_interval={log_interval!r}: expected a number of episodes >= 1, or None")
        configure_single_sample_torch(self.num_threads)
        new_episode = reset_num_timesteps or self._last_obs is None
        # with no callback of the user's, nothing but this loop runs between two steps: nothing else can write the
        # weights, and the per-step callback calls have nobody to call (the progress bar aside)
        user_callback = callback is not None
        calls_back = user_callback or progress_bar
        total_timesteps, callback = self._setup_learn(
            total_timesteps, callback, reset_num_timesteps, tb_log_name or type(self).__name__, progress_bar
        )
        if new_episode:
            self._reset_traces()
        self._build_learner()
        assert self.learner is not None
        self.learner.external_writes = user_callback
        self.logger.record("config/backend", self.learner_backend, exclude="stdout")
        if new_episode or self._last_input is None:
            self._last_input = self.obs_normalizer.update_normalize(
                cast(np.ndarray, self._last_obs), episode_start=True
            )
        callback.on_training_start(locals(), globals())
        callback.on_rollout_start()
        undo = _StatisticsUndo(self.obs_normalizer.statistics, self.reward_scaler)
        env, normalize = cast(VecEnv, self.env), self.obs_normalizer.update_normalize
        try:
            while self.num_timesteps < total_timesteps:
                obs = cast(np.ndarray, self._last_input)
                try:
                    learner_action, actions = self._stream_step(obs)  # A ~ π(·|S)
                except DivergenceError as error:
                    diverged = self._divergence_at_this_step(error)
                    # the last update left weights with non-finite outputs: undo it where the learner can
                    if undo.saved and self.learner.undo_last_update():
                        self._undo_step(undo)
                    raise diverged from None
                undo.save()
                step = env.step(actions)
                new_obs, rewards, dones, infos = cast(np.ndarray, step[0]), step[1], step[2], step[3]
                self.num_timesteps += 1
                reward, done = float(rewards[0]), bool(dones[0])
                if not math.isfinite(reward):
                    check_finite(np.zeros(1), rewards)
                next_obs, terminated, new_input = _arriving_inputs(normalize, new_obs, done, infos[0], self.timeout)
                try:
                    self._stream_update(obs, learner_action, reward, next_obs, terminated, done, new_input)
                except DivergenceError as error:
                    diverged = self._divergence_at_this_step(error)
                    self._undo_step(undo)  # the learner wrote nothing; the statistics are put back
                    raise diverged from None
                self._last_obs, self._last_input, self._last_episode_starts = new_obs, new_input, dones
                self._update_current_progress_remaining(self.num_timesteps, total_timesteps)
                if not self._constant_lr:
                    self._update_learning_rate(self.policy.optimizer)
                if done:  # Monitor's "episode" info (and "is_success") only come with an episode end
                    self._update_info_buffer(infos, dones)
                    self._episode_num += 1
                if calls_back:
                    callback.update_locals(locals())
                    if not callback.on_step():
                        break
                if done and log_interval is not None and self._episode_num % log_interval == 0:
                    self.dump_logs()
        finally:
            self.learner.external_writes = True  # user code may write the weights before the next call
        if log_interval is not None and self.num_timesteps > self._last_dump_timesteps:
            self.dump_logs()  # the steps since the last episode-end dump (a short run still logs its scalars)
        callback.on_rollout_end()
        callback.on_training_end()
        return self

    def _divergence_at_this_step(self, error: DivergenceError) -> DivergenceError:
        return DivergenceError(f"{type(self).__name__} diverged at step {self.num_timesteps}: {error}")

    def _undo_step(self, undo: _StatisticsUndo) -> None:
        """
        After a divergence: the statistics as before the step, the step uncounted, and a new episode at the
        next ``learn()`` (the environment has moved on).
        """
        undo.restore()
        self.num_timesteps -= 1
        self._last_obs = self._last_input = None  # type: ignore[assignment]

    def _collect_statistics(self) -> None:
        """Add the learner's statistics sums to the model's (before the logs are written or the learner dropped)."""
        if self.learner is not None:
            count, sums = self.learner.pop_statistics()
            self._statistics_count += count
            for key, value in sums.items():
                self._statistics_sums[key] = self._statistics_sums.get(key, 0.0) + value

    def _record_step_statistics(self, means: dict[str, float]) -> None:
        """
        Write the means of the per-update statistics since the last dump (subclasses add their own keys).

        :param means: ``name → mean`` of the learner's statistics (empty when no update succeeded)
        """
        for key, value in means.items():
            self.logger.record(f"train/{key}", value)
        checked, overshot = self._overshoot_counts
        if checked:
            self.logger.record("train/overshoot_fraction", overshot / checked)
        self._overshoot_counts = [0, 0]

    def _count_overshoot(self, delta: float, delta_after: float) -> None:
        """
        Count one update for ``train/overshoot_fraction``: it overshot when the error recomputed with the new
        weights, ``delta_after``, has the sign opposite to the error of the update, ``delta``.
        """
        self._overshoot_counts[0] += 1
        self._overshoot_counts[1] += delta * delta_after < 0.0

    def dump_logs(self) -> None:
        """Write the logs: episodes, speed, per-update statistics (also called by ``LogEveryNTimesteps``)."""
        assert self.ep_info_buffer is not None
        time_elapsed = max((time.time_ns() - self.start_time) / 1e9, sys.float_info.epsilon)
        fps = int((self.num_timesteps - self._num_timesteps_at_start) / time_elapsed)
        self.logger.record("time/episodes", self._episode_num, exclude="tensorboard")
        if len(self.ep_info_buffer) > 0 and len(self.ep_info_buffer[0]) > 0:
            self.logger.record("rollout/ep_rew_mean", safe_mean([ep_info["r"] for ep_info in self.ep_info_buffer]))
            self.logger.record("rollout/ep_len_mean", safe_mean([ep_info["l"] for ep_info in self.ep_info_buffer]))
        self.logger.record("time/fps", fps)
        self.logger.record("time/time_elapsed", int(time_elapsed), exclude="tensorboard")
        self.logger.record("time/total_timesteps", self.num_timesteps, exclude="tensorboard")
        self.logger.record("train/learning_rate", self.lr_schedule(self._current_progress_remaining))
        self.logger.record("train/n_updates", self._n_updates)
        self._collect_statistics()
        count, sums = self._statistics_count, self._statistics_sums
        self._record_step_statistics({key: value / count for key, value in sums.items()} if count else {})
        self._statistics_count, self._statistics_sums = 0, {}
        check_finite_parameters(self.policy)
        self.logger.dump(step=self.num_timesteps)
        self._last_dump_timesteps = self.num_timesteps

    # ------------------------------------------------------------------ save / load
    def save(
        self,
        path: str | pathlib.Path | io.BufferedIOBase,
        exclude: Iterable[str] | None = None,
        include: Iterable[str] | None = None,
    ) -> None:
        """
        Save the model (weights and observation statistics, traces, optimizer state, counters, exploration
        RNG, reward scaling statistics) to a zip file. Refuses to save diverged (non-finite) weights. A file
        path is written atomically (a temporary file renamed into place): a crash or a kill during ``save``
        leaves the previous file intact, and a reader never sees half a file.
        """
        check_finite_parameters(self.policy)
        if self._last_obs is not None:  # finite weights can still give NaN outputs (overflowing activations)
            try:
                self.policy.predict(self._last_obs, deterministic=True)
            except NotImplementedError:  # (StreamTD has no actions)
                pass
            except DivergenceError as error:
                raise DivergenceError(f"The model is not saved: {error}") from None
        if not isinstance(path, (str, pathlib.Path)):
            super().save(path, exclude=exclude, include=include)
            return
        final = pathlib.Path(path)
        if final.suffix == "":
            final = final.with_suffix(".zip")  # as SB3 names it
        atomic_write(final, lambda tmp: BaseAlgorithm.save(self, tmp, exclude=exclude, include=include))

    @classmethod
    def load(  # type: ignore[override]
        cls: type[SelfStreamAlgorithm],
        path: str | pathlib.Path | io.BufferedIOBase,
        env: GymEnv | None = None,
        device: torch.device | str = "cpu",
        custom_objects: dict[str, Any] | None = None,
        print_system_info: bool = False,
        force_reset: bool = True,
        **kwargs: Any,
    ) -> SelfStreamAlgorithm:
        """
        Load a model saved with :meth:`save`. The policy carries its observation statistics, so ``predict``
        works without an env; an ``env`` is wrapped like at construction (so training continues exactly).
        """
        saved = cls._saved_algorithm_class(path)
        if saved is not None and saved != cls.__name__ and not any(c.__name__ == saved for c in cls.__mro__):
            raise ValueError(f"{path} holds a {saved} model, not a {cls.__name__} one: load it with {saved}.load(...)")
        if custom_objects is not None and custom_objects.get("learning_rate") == 0.0:
            # rl-zoo's enjoy passes a zero step size to disable training; stream optimizers require α > 0
            # and prediction never uses it, so keep the saved step size
            custom_objects = {k: v for k, v in custom_objects.items() if k not in ("learning_rate", "lr_schedule")}
        model = super().load(
            path, env=None, device=device, custom_objects=custom_objects, print_system_info=print_system_info, **kwargs
        )
        if env is not None:
            model.set_env(env, force_reset=force_reset)
            if model.seed is not None:
                model.set_random_seed(model.seed)  # seeds the new env too, as SB3's load does
        return model


class _StatisticsUndo:
    """
    The observation and reward statistics as they were before an environment step (copied into preallocated
    arrays, once per step), to put them back when that step's update diverges.

    :param stats: the policy's observation statistics
    :param scaler: the reward scaler (``None``: no reward scaling)
    """

    def __init__(self, stats: Any, scaler: RewardScaler | None) -> None:
        self.stats, self.scaler = stats, scaler
        self.mean, self.p = np.empty_like(stats.mean), np.empty_like(stats.p)
        self.count = 0
        #: the reward statistics and return traces (count, mean, p, u per env)
        self.reward = np.empty(3 + (0 if scaler is None else len(scaler.returns)), dtype=np.float64)
        self.saved = False

    def save(self) -> None:
        stats = self.stats
        np.copyto(self.mean, stats.mean)
        np.copyto(self.p, stats.p)
        self.count = stats._count[0]
        scaler = self.scaler
        if scaler is not None:
            rms, reward = scaler.ret_rms, self.reward
            reward[0], reward[1], reward[2] = rms._count[0], rms.mean, rms.p
            reward[3:] = scaler.returns
        self.saved = True

    def restore(self) -> None:
        stats = self.stats
        stats.mean[...], stats.p[...], stats._count[0] = self.mean, self.p, self.count
        scaler = self.scaler
        if scaler is not None:
            rms, reward = scaler.ret_rms, self.reward
            rms._count[0], rms.mean[()], rms.p[()] = int(reward[0]), reward[1], reward[2]
            scaler.returns[:] = reward[3:]
        self.saved = False


def _arriving_inputs(
    normalize: Callable[..., np.ndarray], new_obs: np.ndarray, done: bool, info: dict[str, Any], timeout: str
) -> tuple[np.ndarray, bool, np.ndarray]:
    """
    The observations of a step normalized as they arrive (statistics updated first: the paper's order).

    :param normalize: the policy's ``obs_normalizer.update_normalize``
    :param timeout: ``"terminal"``: a time-limit truncation counts as a termination
    :return: S′ (the terminal observation at an episode end), whether it is terminal (``v̂(S′) = 0``), and the
        observation acted on next
    """
    if not done:
        new_input = normalize(new_obs)
        return new_input, False, new_input
    next_obs = normalize(info["terminal_observation"][None], "environment (terminal observation)")
    terminated = timeout == "terminal" or not info.get("TimeLimit.truncated", False)
    return next_obs, terminated, normalize(new_obs, "environment", True)


@torch.no_grad()
def network_values(network: torch.nn.Module, x: np.ndarray) -> np.ndarray:
    """The outputs of ``network`` for one network input ``x`` (shape ``(1, ...)``), with the current weights."""
    device = next(network.parameters()).device
    return network(torch.as_tensor(x, device=device))[0].cpu().numpy()


def sign(x: float) -> float:
    """``sign(x)`` with ``sign(0) = 0`` (as in the paper's entropy term)."""
    return (x > 0.0) - (x < 0.0)


def is_finite(*values: float) -> bool:
    """True when every value is a finite float."""
    return all(map(math.isfinite, values))
