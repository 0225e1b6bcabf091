"""
Stream TD(λ): streaming prediction of a general value function (the stream-x paper's Algorithm 10
and Sec. 4.5, "Learning how to predict the future").

The value network ``v̂(S)`` predicts ``G_t = Σ_k γ^k c_{t+k+1}`` for a *cumulant* ``c`` while a
*behaviour policy* acts. Per step: take ``A`` from the behaviour policy, observe ``c``, ``S′``;
``δ = c + γ v̂(S′) − v̂(S)`` (``v̂(S′) = 0`` if ``S′`` is terminal, bootstrapped on time-limit
truncation); ``z ← γλ z + ∇v̂(S)``; ObGD step; trace zeroed after the update of an episode's last step.

- **Cumulant.** ``None``: the environment's reward. An ``int``: that entry of the flattened raw
  (unnormalized) next observation ``S′`` (the terminal observation at an episode end), i.e.
  "nexting". A callable ``cumulant(raw_next_obs, reward, info) -> float``. The cumulant replaces the
  reward *below* the reward scaling wrapper (:class:`CumulantWrapper`), so reward scaling applies to
  it exactly as to a reward, and :meth:`StreamTD.predict_value` returns predictions in cumulant
  units (``v̂ · √(σ²_u + ε)``). ``infos[i]["env_reward"]`` keeps the original reward; the episode
  statistics (Monitor) still report environment rewards.
- **Behaviour policy.** ``None``: uniformly random actions (``action_space.sample()`` of a copy of the
  action space seeded from the model's ``rng``, saved with the model). A callable
  ``behavior_policy(raw_obs) -> action`` receiving the *raw* observation of the single env (shape
  ``obs_shape``, before normalization). An SB3 model: ``model.predict(raw_obs[None],
  deterministic=False)``: a stream-x model normalizes the raw observation inside its policy; an SB3
  model trained with a ``VecNormalize`` gets it through that wrapper's ``normalize_obs`` first (a time
  feature is not added). The model is not saved with the
  ``StreamTD`` model: pass ``behavior_policy=...`` to :meth:`StreamTD.load`.
- **predict().** ``StreamTD`` has no policy of its own: :meth:`StreamTD.predict` raises
  ``NotImplementedError``; use :meth:`StreamTD.predict_value` (or :attr:`StreamTD.last_prediction`,
  the prediction made online at the last step).
"""

from __future__ import annotations

import copy
import math
import numbers
import warnings
from collections.abc import Callable
from typing import Any, ClassVar, TypeVar

import numpy as np
import torch
from gymnasium import spaces
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, Schedule
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper, unwrap_vec_normalize
from stable_baselines3.common.vec_env.base_vec_env import VecEnvStepReturn

from sb3_stream.common.base import StreamAlgorithm, is_finite, network_values
from sb3_stream.common.learner import ValueLearner
from sb3_stream.common.normalize import NonFiniteInputError
from sb3_stream.learners import make_value_learner
from sb3_stream.stream_td.policies import CnnValuePolicy, MlpPolicy, StreamValuePolicy

SelfStreamTD = TypeVar("SelfStreamTD", bound="StreamTD")

#: A cumulant: ``None`` (the reward), an index into the raw next observation, or ``f(raw_next_obs, reward, info)``.
Cumulant = int | Callable[[np.ndarray, float, dict[str, Any]], float] | None
#: A behaviour policy: ``None`` (uniform random), ``f(raw_obs) -> action`` or an SB3 model.
BehaviorPolicy = Callable[[np.ndarray], Any] | BaseAlgorithm | None


def _check_cumulant(cumulant: Any) -> None:
    if cumulant is None or callable(cumulant):
        return
    if isinstance(cumulant, bool) or not isinstance(cumulant, numbers.Integral):
        raise TypeError(
            f"Invalid cumulant={cumulant!r}: expected None (the reward), an int (index of the raw next observation) "
            "or a callable (raw_next_obs, reward, info) -> float"
        )


class CumulantWrapper(VecEnvWrapper):
    """
    Replace the reward by a cumulant computed from the raw transition (placed below the
    reward scaling wrapper, so that reward scaling applies to the cumulant).

    :param venv: the (raw) vectorized environment
    :param cumulant: an int (index of the flattened raw next observation) or a callable
        ``(raw_next_obs, reward, info) -> float``; ``raw_next_obs`` is the terminal observation when the
        episode ended at this step
    """

    def __init__(self, venv: VecEnv, cumulant: int | Callable[[np.ndarray, float, dict[str, Any]], float]) -> None:
        _check_cumulant(cumulant)
        if cumulant is None:
            raise TypeError("CumulantWrapper needs a cumulant (an int or a callable), not None")
        super().__init__(venv)
        self.cumulant = cumulant
        if not callable(cumulant):
            size = int(np.prod(venv.observation_space.shape))  # type: ignore[arg-type]
            if not (-size <= int(cumulant) < size):
                raise ValueError(
                    f"Invalid cumulant index {cumulant!r}: the observation has {size} entries "
                    f"(shape {venv.observation_space.shape})"
                )

    def reset(self) -> np.ndarray:  # type: ignore[override]
        return self.venv.reset()  # type: ignore[return-value]

    def step_wait(self) -> VecEnvStepReturn:
        obs, rewards, dones, infos = self.venv.step_wait()
        assert isinstance(obs, np.ndarray), "CumulantWrapper supports array observations only"
        cumulants = np.empty(len(rewards), dtype=np.float32)
        for i in range(len(rewards)):
            next_obs = infos[i]["terminal_observation"] if dones[i] and "terminal_observation" in infos[i] else obs[i]
            infos[i]["env_reward"] = float(rewards[i])
            if callable(self.cumulant):
                cumulants[i] = float(self.cumulant(next_obs, float(rewards[i]), infos[i]))
            else:
                cumulants[i] = float(np.ravel(next_obs)[self.cumulant])
            if not np.isfinite(cumulants[i]):
                raise NonFiniteInputError(
                    f"The cumulant {self.cumulant!r} gave {float(cumulants[i])} (not finite) for the next observation "
                    f"{next_obs!r}: a cumulant must be a finite number (it may overflow float32 above 3.4e38)"
                )
        return obs, cumulants, dones, infos


def _find_wrapper(env: VecEnv, wrapper_class: type[VecEnvWrapper]) -> VecEnvWrapper | None:
    while isinstance(env, VecEnvWrapper):
        if isinstance(env, wrapper_class):
            return env
        env = env.venv
    return None


class StreamTD(StreamAlgorithm):
    """
    Stream TD(λ) (Elsayed et al., "Streaming Deep Reinforcement Learning Finally Works", Alg. 10,
    Sec. 4.5): TD(λ) prediction of ``G_t = Σ_k γ^k c_{t+k+1}`` with ObGD, one transition at a time,
    under a behaviour policy. See the module docstring for the update, the cumulant and behaviour-policy
    semantics, and which observation the behaviour policy sees (the raw one).

    Defaults are the paper's ETT agent: 128×128 LayerNorm MLP, SparseInit 90%, α = 1, γ = 0.99,
    λ = 0.8, κ = 2, Welford observation normalization and reward (cumulant) scaling, no time feature.
    Works with any Gymnasium env (any action space) and with action-less streams such as
    :class:`sb3_stream.envs.ETTStreamEnv` (a dummy ``Discrete(1)`` action).

    :param policy: the value network (``"MlpPolicy"``, ``"CnnPolicy"`` or a ``StreamValuePolicy`` class)
    :param env: the environment (one env; a Gymnasium env, a VecEnv with one env or an id)
    :param behavior_policy: ``None`` (uniformly random actions), a callable ``raw_obs -> action`` or an
        SB3 model (``predict(..., deterministic=False)``); it sees the raw (unnormalized) observation
    :param cumulant: ``None`` (the env reward), an int (index of the flattened raw next observation) or a
        callable ``(raw_next_obs, reward, info) -> float``; scaled like a reward when ``scale_rewards``
    :param learning_rate: step size α (constant or schedule of the remaining progress)
    :param gamma: discount factor γ of the prediction (horizon ≈ 1 / (1 − γ))
    :param lamda: eligibility-trace decay λ
    :param kappa: κ of the overshooting bound of ObGD
    :param optimizer: ``"ObGD"``, ``"AdaptiveObGD"``, ``"Adam"`` / ``"SGD"`` (classic ablations), ``"Backtracking"``
        (the paper's Algorithm 2, ``BacktrackingGD``: autograd backend, one error evaluation per try) or a class
    :param optimizer_kwargs: extra optimizer arguments
    :param layer_norm: LayerNorm before every hidden LeakyReLU
    :param sparse_init: SparseInit instead of dense LeCun initialization
    :param normalize_observations: Welford observation normalization
    :param scale_rewards: scale the cumulant by the running std of its discounted trace
    :param time_feature: append the time feature (``True`` / ``False`` / ``"auto"``); off by default
    :param timeout: what a time-limit truncation means for the update: ``"bootstrap"`` (the value of the
        terminal observation is bootstrapped from, as for any state that is not terminal) or ``"terminal"`` (its
        value is 0, as the official code does and as the time-aware setting of Pardo et al. (2018), which the
        paper's time feature follows, prescribes)
    :param overshoot_info: log ``train/overshoot_fraction``, the fraction of updates after which the error δ,
        recomputed on the same transition with the new weights, has the opposite sign (the official code's
        ``--overshooting_info``; costs the forward passes of the recomputation)
    :param backend: update backend, ``"auto"``, ``"fused"`` or ``"autograd"``
    :param num_threads: torch threads during learning
    :param stats_window_size: episodes averaged in the rollout logs
    :param tensorboard_log: TensorBoard log directory (None: no TensorBoard)
    :param policy_kwargs: extra policy arguments (``net_arch``, ``activation_fn``, ``sparsity``,
        ``features_extractor_class``, ...)
    :param verbose: 0 no output, 1 info, 2 debug
    :param seed: random seed
    :param device: torch device (``"cpu"`` recommended)
    :param _init_setup_model: build the network at creation
    :param kwargs: nothing else is accepted: an unknown keyword raises a ``TypeError`` with a "did you mean"
        hint (``lambda`` → ``lamda``, ``ent_coef`` → ``entropy_coef``, ...)
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {
        "MlpPolicy": MlpPolicy,
        "CnnPolicy": CnnValuePolicy,
    }
    accepted_action_spaces: ClassVar[tuple[type[spaces.Space], ...]] = (spaces.Space,)
    policy: StreamValuePolicy
    learner: ValueLearner

    def __init__(
        self,
        policy: str | type[StreamValuePolicy],
        env: GymEnv | str | None,
        behavior_policy: BehaviorPolicy = None,
        cumulant: Cumulant = None,
        learning_rate: float | Schedule = 1.0,
        gamma: float = 0.99,
        lamda: float = 0.8,
        kappa: float = 2.0,
        optimizer: str | type[torch.optim.Optimizer] = "ObGD",
        optimizer_kwargs: dict[str, Any] | None = None,
        layer_norm: bool = True,
        sparse_init: bool = True,
        normalize_observations: bool = True,
        scale_rewards: bool = True,
        time_feature: bool | str = False,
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
        _check_cumulant(cumulant)
        if not (behavior_policy is None or callable(behavior_policy) or isinstance(behavior_policy, BaseAlgorithm)):
            raise TypeError(
                f"Invalid behavior_policy={behavior_policy!r}: expected None (random), a callable raw_obs -> action "
                "or a Stable-Baselines3 model"
            )
        self.behavior_policy = behavior_policy
        self.cumulant = cumulant
        self.kappa = kappa
        #: v̂(S) of the last learning step, before its update, in cumulant units (nan before any step)
        self.last_prediction = math.nan
        #: whether the behaviour policy was an SB3 model (not saved: it must be passed again to ``load``)
        self._behavior_policy_is_model = isinstance(behavior_policy, BaseAlgorithm)
        super().__init__(
            policy,
            env,
            learning_rate=learning_rate,
            gamma=gamma,
            lamda=lamda,
            optimizer=optimizer,
            optimizer_kwargs=optimizer_kwargs,
            layer_norm=layer_norm,
            sparse_init=sparse_init,
            normalize_observations=normalize_observations,
            scale_rewards=scale_rewards,
            time_feature=time_feature,
            timeout=timeout,
            overshoot_info=overshoot_info,
            backend=backend,
            num_threads=num_threads,
            stats_window_size=stats_window_size,
            tensorboard_log=tensorboard_log,
            policy_kwargs=policy_kwargs,
            verbose=verbose,
            seed=seed,
            device=device,
            _init_setup_model=False,
            **kwargs,
        )
        if _init_setup_model:
            self._setup_model()

    # ------------------------------------------------------------------ environment
    def _wrap_stream_env(self) -> None:
        """Insert the :class:`CumulantWrapper` below the reward scaling wrapper, then wrap as usual."""
        assert self.env is not None
        if self.cumulant is not None and _find_wrapper(self.env, CumulantWrapper) is None:
            if unwrap_vec_normalize(self.env) is not None:
                warnings.warn(
                    "The environment already has a VecNormalize: the cumulant wrapper is placed above it, so the "
                    "cumulant sees normalized observations and scaled rewards, and is not scaled itself.",
                    stacklevel=3,
                )
            self.env = CumulantWrapper(self.env, self.cumulant)  # type: ignore[arg-type]
        super()._wrap_stream_env()

    # ------------------------------------------------------------------ model
    def _setup_model(self) -> None:
        self._setup_stream_model()
        policy_kwargs = self._stream_policy_kwargs(kappa=self.kappa)
        self.policy = self.policy_class(  # type: ignore[assignment]
            self.observation_space, self.action_space, self.lr_schedule, **policy_kwargs
        )
        self.policy = self.policy.to(self.device)
        if not isinstance(self.policy, StreamValuePolicy):
            raise TypeError(f"StreamTD needs a StreamValuePolicy subclass, got {type(self.policy).__name__}")
        if getattr(self, "_random_action_space", None) is None:
            # random behaviour: a copy of the action space seeded from the model's rng (restored by load)
            self._random_action_space = copy.deepcopy(self.action_space)
            self._random_action_space.seed(int(self.rng.integers(2**31)))

    def _make_learner(self, backend: str) -> tuple[ValueLearner, str]:
        return make_value_learner(self.policy.q_net, self.policy.optimizer, 1, backend)

    def _excluded_save_params(self) -> list[str]:
        excluded = super()._excluded_save_params()
        if isinstance(self.behavior_policy, BaseAlgorithm):
            excluded.append("behavior_policy")
        return excluded

    # ------------------------------------------------------------------ acting
    def _stream_step(self, obs: np.ndarray) -> tuple[None, np.ndarray]:
        behavior = self.behavior_policy
        if behavior is None:
            return None, np.array([self._random_action_space.sample()])
        raw_obs: np.ndarray = self._last_obs  # type: ignore[assignment]  # the env's own observation
        if isinstance(behavior, BaseAlgorithm):
            behavior_norm = behavior.get_vec_normalize_env()
            if behavior_norm is not None:
                raw_obs = behavior_norm.normalize_obs(raw_obs)  # type: ignore[assignment]
            actions, _ = behavior.predict(raw_obs, deterministic=False)
            return None, np.asarray(actions)
        return None, np.array([behavior(raw_obs[0])])

    # ------------------------------------------------------------------ learning
    def _cumulant_scale(self) -> float:
        """``√(σ²_u + ε)``: the factor from scaled-reward units back to cumulant units."""
        return self.reward_scaler.std if self.scale_rewards and self.reward_scaler is not None else 1.0

    def _stream_update(
        self,
        obs: np.ndarray,
        action: None,
        reward: float,
        next_obs: np.ndarray,
        terminated: bool,
        done: bool,
        new_obs: np.ndarray,
    ) -> None:
        # δ = c + γ v̂(S′) − v̂(S), v̂(S′) = 0 if S′ is terminal (pre-update weights)
        target = reward if terminated else reward + self.gamma * float(self.learner.values(next_obs)[0])

        def error() -> float:  # δ again, the target included, with the weights as they are when called
            v_next = 0.0 if terminated else float(network_values(self.policy.q_net, next_obs)[0])
            return reward + self.gamma * v_next - float(network_values(self.policy.q_net, obs)[0])

        info = self.learner.update(obs, 0, target, cut_trace=False, reset=done, error=error)
        if not is_finite(info.delta, info.trace_norm):
            self._raise_divergence(info.delta, info.trace_norm)
        self.last_prediction = (target - info.delta) * self._cumulant_scale()
        self._n_updates += 1
        if self.overshoot_info:
            self._count_overshoot(info.delta, error())

    def learn(
        self: SelfStreamTD,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int | None = 10,
        tb_log_name: str | None = None,
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfStreamTD:
        if self.behavior_policy is None and self._behavior_policy_is_model:
            raise ValueError(
                "This StreamTD model was trained with an SB3 model as behavior_policy, which is not saved: pass it "
                "again, StreamTD.load(path, env, behavior_policy=model), or set model.behavior_policy"
            )
        return super().learn(
            total_timesteps=total_timesteps,
            callback=callback,
            log_interval=log_interval,
            tb_log_name=tb_log_name,
            reset_num_timesteps=reset_num_timesteps,
            progress_bar=progress_bar,
        )

    # ------------------------------------------------------------------ predictions
    def predict_value(self, observation: np.ndarray) -> np.ndarray:
        """
        The prediction ``v̂(S) · √(σ²_u + ε)`` of ``G = Σ_k γ^k c_{t+k+1}`` in cumulant units.

        :param observation: one observation or a batch, as the environment returns them (the policy
            normalizes them with the statistics it learned)
        :return: float64 array of shape ``(batch,)``, or ``()`` for a single observation
        """
        obs = np.asarray(observation, dtype=np.float32)
        shape = tuple(self.observation_space.shape)  # type: ignore[arg-type]
        single = obs.shape == shape
        batch = obs[None] if single else obs
        if batch.shape[1:] != shape:
            raise ValueError(f"Invalid observation shape {obs.shape}: expected {shape} or (batch, *{shape})")
        with torch.no_grad():
            values = self.policy.predict_values(torch.as_tensor(batch, device=self.device)).cpu().numpy()
        values = values.astype(np.float64) * self._cumulant_scale()
        return values[0] if single else values

    def predict(
        self,
        observation: np.ndarray | dict[str, np.ndarray],
        state: tuple[np.ndarray, ...] | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, tuple[np.ndarray, ...] | None]:
        """
        Not available: Stream TD(λ) learns predictions and has no policy of its own (its actions come
        from ``behavior_policy``, which acts on raw observations). Use :meth:`predict_value`.

        :raises NotImplementedError: always
        """
        raise NotImplementedError(
            "StreamTD learns a value prediction, not a policy: use predict_value(obs) for predictions; "
            "the actions come from behavior_policy"
        )
