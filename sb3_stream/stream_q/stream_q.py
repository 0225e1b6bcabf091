"""
Stream Q(λ): the streaming Watkins Q(λ) of the stream-x paper (Algorithm 8).

Per step, with ε-greedy actions from ``q̂(S, ·)``:

1. choose ``A``; it is *non-greedy* when it differs from ``argmax_a q̂(S, a)`` (ties → lowest index;
   a random draw that happens to equal the greedy action is greedy);
2. if ``A`` is non-greedy, zero the trace ``z`` (Watkins' cut);
3. take ``A``, observe ``R``, ``S′``; ``δ = R + γ max_a q̂(S′, a) − q̂(S, A)`` with the weights before the
   update (``max_a q̂(S′, a) = 0`` if ``S′`` is terminal; on a time-limit truncation the terminal
   observation is bootstrapped from);
4. ``z ← γλ z + ∇q̂(S, A)`` (the paper's pseudocode writes ``∇v̂(S)``, a typo for the action value);
   ObGD step ``w ← w + α_eff δ z``; at an episode end the trace is zeroed after the update.

**Ordering of the Watkins cut.** The trace is zeroed *before* ``∇q̂(S, A)`` of the non-greedy step
is added (step 2 then step 4), as in the paper's Algorithm 8. This is Sutton & Barto's Watkins Q(λ)
(Sec. 12.10): there the trace of the earlier state-action pairs is cut right after the update of
the step that preceded the non-greedy action, so the update of the non-greedy step itself uses
``z = ∇q̂(S, A)`` only. The authors' official code instead cuts the trace *after* the update of the
non-greedy step (that update still uses ``γλz + ∇q̂(S, A)``, i.e. credit flows back through the
exploratory action once).

Differences to the official code that also apply here: time-limit truncation is bootstrapped
(the official code treats it as termination), and the paper's ε schedule (1.0 → 0.01, reaching 0.01
at 5% of the steps of ``learn``) is the default; the official MinAtar figures used a fraction of 0.2.
"""

from __future__ import annotations

import math
from typing import Any, ClassVar

import numpy as np
import torch
from gymnasium import spaces
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, Schedule
from stable_baselines3.common.utils import LinearSchedule

from sb3_stream.common.base import StreamAlgorithm, is_finite, network_values
from sb3_stream.common.learner import ValueLearner
from sb3_stream.common.utils import DivergenceError
from sb3_stream.learners import make_value_learner
from sb3_stream.stream_q.policies import AtariPolicy, CnnPolicy, MinAtarPolicy, MlpPolicy, StreamQPolicy


class StreamQ(StreamAlgorithm):
    """
    Stream Q(λ) (Elsayed et al., "Streaming Deep Reinforcement Learning Finally Works", Alg. 8):
    Watkins' Q(λ) with ε-greedy exploration, learning from one transition at a time with ObGD, no
    replay buffer and no target network. See the module docstring for the exact per-step update and
    the ordering of the Watkins trace cut (the trace is zeroed *before* the gradient of a non-greedy
    action is added, as in the paper and in Sutton & Barto; the official code zeroes it after that
    step's update).

    Defaults are the paper's agent: 128×128 LayerNorm MLP (MinAtar: conv 16 → FC 128; Atari: 3 convs
    → FC 256 → FC 128), SparseInit 90%, α = 1, γ = 0.99, λ = 0.8, κ = 2, ε linear from 1.0 to 0.01 over
    the first 5% of the steps of ``learn``, Welford observation normalization and reward scaling,
    no time feature.

    Exploration draws come from ``self.rng`` (saved with the model): ``u ~ U[0, 1)``; if ``u < ε`` the
    action is ``rng.integers(n)``, otherwise the greedy action. :meth:`predict` with
    ``deterministic=False`` is ε-greedy with the current ``exploration_rate`` drawn like SB3's
    ``DQN.predict`` (NumPy's global generator and ``action_space.sample()``), so evaluation does not
    change the training draws.

    :param policy: the policy model (``"MlpPolicy"``, ``"CnnPolicy"`` (picks the MinAtar or Atari network
        from the observation shape), ``"MinAtarPolicy"``, ``"AtariPolicy"`` or a ``StreamQPolicy`` class)
    :param env: the environment (one env with Discrete actions; a Gymnasium env, a VecEnv with one env
        or an id)
    :param learning_rate: step size α (constant or schedule of the remaining progress)
    :param gamma: discount factor γ
    :param lamda: eligibility-trace decay λ
    :param kappa: κ of the overshooting bound of ObGD
    :param exploration_initial_eps: ε at the start of ``learn``
    :param exploration_final_eps: ε after ``exploration_fraction`` of the steps of ``learn``
    :param exploration_fraction: fraction of the ``total_timesteps`` of ``learn`` over which ε decays
        linearly (paper: 0.05)
    :param trace_cut: when a non-greedy action cuts the trace (Q(λ) only): ``"before_update"`` (the paper's
        Alg. 8: zeroed before that step's gradient is added) or ``"after_update"`` (the official code: zeroed
        after that step's update, so its δ still reaches the earlier pairs)
    :param optimizer: ``"ObGD"``, ``"AdaptiveObGD"``, ``"Adam"`` / ``"SGD"`` (classic ablations), ``"Backtracking"``
        (the paper's Algorithm 2, ``BacktrackingGD``: autograd backend, one error evaluation per try) or a class
    :param optimizer_kwargs: extra optimizer arguments
    :param layer_norm: LayerNorm before every hidden LeakyReLU
    :param sparse_init: SparseInit instead of dense LeCun initialization
    :param normalize_observations: Welford observation normalization
    :param scale_rewards: reward scaling by the running std of the discounted return trace
    :param time_feature: append the time feature (``True`` / ``False`` / ``"auto"``); off by default as
        in the paper's MinAtar / Atari agents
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
        "CnnPolicy": CnnPolicy,
        "MinAtarPolicy": MinAtarPolicy,
        "AtariPolicy": AtariPolicy,
    }
    accepted_action_spaces: ClassVar[tuple[type[spaces.Space], ...]] = (spaces.Discrete,)
    #: zero the trace when the chosen action is non-greedy (Watkins); SARSA(λ) does not
    watkins_cut: ClassVar[bool] = True
    policy: StreamQPolicy
    learner: ValueLearner

    def __init__(
        self,
        policy: str | type[StreamQPolicy],
        env: GymEnv | str | None,
        learning_rate: float | Schedule = 1.0,
        gamma: float = 0.99,
        lamda: float = 0.8,
        kappa: float = 2.0,
        exploration_initial_eps: float = 1.0,
        exploration_final_eps: float = 0.01,
        exploration_fraction: float = 0.05,
        trace_cut: str = "before_update",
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
        for name, value in (
            ("exploration_initial_eps", exploration_initial_eps),
            ("exploration_final_eps", exploration_final_eps),
        ):
            if not (0.0 <= value <= 1.0):
                raise ValueError(f"Invalid {name}={value!r}: expected a probability in [0, 1]")
        if not (0.0 < exploration_fraction <= 1.0):
            raise ValueError(f"Invalid exploration_fraction={exploration_fraction!r}: expected a number in (0, 1]")
        if trace_cut not in ("before_update", "after_update"):
            raise ValueError(f"Invalid trace_cut={trace_cut!r}: expected 'before_update' or 'after_update'")
        #: when a non-greedy action cuts the trace (``None``: never, as in SARSA(λ))
        self.trace_cut: str | None = trace_cut if self.watkins_cut else None
        self.kappa = kappa
        self.exploration_initial_eps = exploration_initial_eps
        self.exploration_final_eps = exploration_final_eps
        self.exploration_fraction = exploration_fraction
        #: ε of the last action chosen by ``learn`` (also used by ``predict(deterministic=False)``)
        self.exploration_rate = exploration_initial_eps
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

    # ------------------------------------------------------------------ model
    def _setup_model(self) -> None:
        self._setup_stream_model()
        self.exploration_schedule = LinearSchedule(
            self.exploration_initial_eps, self.exploration_final_eps, self.exploration_fraction
        )
        self.policy = self.policy_class(  # type: ignore[assignment]
            self.observation_space, self.action_space, self.lr_schedule, **self._stream_policy_kwargs(kappa=self.kappa)
        )
        self.policy = self.policy.to(self.device)
        if not isinstance(self.policy, StreamQPolicy):
            raise TypeError(f"{type(self).__name__} needs a StreamQPolicy subclass, got {type(self.policy).__name__}")
        assert isinstance(self.action_space, spaces.Discrete)
        self._n_actions = int(self.action_space.n)
        #: actions chosen and non-greedy ones among them since the last log dump
        self._actions_chosen = self._non_greedy_chosen = 0

    def _make_learner(self, backend: str) -> tuple[ValueLearner, str]:
        return make_value_learner(self.policy.q_net, self.policy.optimizer, self._n_actions, backend)

    # ------------------------------------------------------------------ acting
    def _epsilon_greedy(self, q_values: np.ndarray) -> tuple[int, bool]:
        """
        ε-greedy choice from ``q̂(S, ·)`` with the current ε, drawing from ``self.rng``.

        :return: the action and whether it is non-greedy (differs from the greedy action)
        """
        self.exploration_rate = self.exploration_schedule(self._current_progress_remaining)
        greedy = int(np.argmax(q_values))  # first maximal index: ties → lowest action
        if not math.isfinite(q_values[greedy]):  # (argmax points at a NaN or +inf when there is one)
            raise DivergenceError(
                f"q̂(S, ·) = {q_values!r} is not finite; the last update left weights whose outputs are NaN / Inf"
            )
        self._actions_chosen += 1
        if self.rng.random() < self.exploration_rate:
            action = int(self.rng.integers(self._n_actions))
            self._non_greedy_chosen += action != greedy
            return action, action != greedy
        return greedy, False

    def _stream_step(self, obs: np.ndarray) -> tuple[tuple[int, bool], np.ndarray]:
        action, non_greedy = self._epsilon_greedy(self.learner.values(obs))
        return (action, non_greedy), np.array([action])

    # ------------------------------------------------------------------ learning
    def _next_value(self, next_obs: np.ndarray, done: bool) -> float:
        """
        The bootstrap value of a non-terminal ``S′`` with the pre-update weights: ``max_a q̂(S′, a)``.

        :param next_obs: S′ (the terminal observation of a truncated episode when ``done``)
        :param done: the episode ended (time-limit truncation)
        """
        return float(np.max(self.learner.values(next_obs)))

    def _stream_update(
        self,
        obs: np.ndarray,
        action: tuple[int, bool],
        reward: float,
        next_obs: np.ndarray,
        terminated: bool,
        done: bool,
        new_obs: np.ndarray,
    ) -> None:
        index, non_greedy = action
        target = reward if terminated else reward + self.gamma * self._next_value(next_obs, done)
        cut = self.trace_cut if non_greedy else None  # Watkins: a non-greedy action ends the greedy return

        def error() -> float:  # δ again, the target included, with the weights as they are when called
            q_now, q_next_now = network_values(self.policy.q_net, obs), network_values(self.policy.q_net, next_obs)
            bootstrap = 0.0 if terminated else self._bootstrap_value(q_next_now)
            return reward + self.gamma * bootstrap - float(q_now[index])

        info = self.learner.update(
            obs, index, target, cut_trace=cut == "before_update", reset=done or cut == "after_update", error=error
        )
        if not is_finite(info.delta, info.trace_norm):
            self._raise_divergence(info.delta, info.trace_norm)
        self._n_updates += 1
        if self.overshoot_info:
            self._count_overshoot(info.delta, error())

    def _bootstrap_value(self, q_next: np.ndarray) -> float:
        """The bootstrap of a recomputed target: ``max_a q̂(S′, a)``."""
        return float(np.max(q_next))

    def _record_step_statistics(self, means: dict[str, float]) -> None:
        self.logger.record("rollout/exploration_rate", self.exploration_rate)
        if self._actions_chosen:
            self.logger.record("train/non_greedy_fraction", self._non_greedy_chosen / self._actions_chosen)
        self._actions_chosen = self._non_greedy_chosen = 0
        super()._record_step_statistics(means)

    # ------------------------------------------------------------------ SB3 API
    def predict(
        self,
        observation: np.ndarray | dict[str, np.ndarray],
        state: tuple[np.ndarray, ...] | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, tuple[np.ndarray, ...] | None]:
        """
        The greedy action (``deterministic=True``) or an ε-greedy one with the current
        ``exploration_rate`` (drawn like SB3's ``DQN.predict``: ``np.random.rand()`` and
        ``action_space.sample()``, not ``self.rng``). ``exploration_rate`` is ε of the last training step
        (``exploration_initial_eps`` before any training).

        :param observation: the input observation (normalized like the training env's, e.g. from the
            wrapped env or :meth:`wrap_eval_env`)
        :param state: unused (no recurrent state)
        :param episode_start: unused
        :param deterministic: return the greedy action
        :return: the action(s) and ``None``
        """
        action, state = self.policy.predict(observation, state, episode_start, deterministic=True)
        if deterministic or self.exploration_rate <= 0.0:
            return action, state
        if action.ndim == 0:
            if np.random.rand() < self.exploration_rate:
                action = np.array(self.action_space.sample())
            return action, state
        for i in range(action.shape[0]):
            if np.random.rand() < self.exploration_rate:
                action[i] = self.action_space.sample()
        return action, state
