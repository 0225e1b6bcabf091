"""
Stream SARSA(λ): the on-policy action-value method of the stream-x paper (Appendix A).

Per step: take the action ``A`` chosen earlier; observe ``R``, ``S′``; choose ``A′`` ε-greedily from
``q̂(S′, ·)`` with the weights *before* the update; ``δ = R + γ q̂(S′, A′) − q̂(S, A)`` (0 bootstrap if
``S′`` is terminal); ``z ← γλ z + ∇q̂(S, A)``; ObGD step. ``A′`` is the action taken at the next step
(it is not re-chosen with the updated weights). After an episode end the first action of the next
episode is chosen fresh from its first observation; on a time-limit truncation ``A′`` is drawn from
the terminal observation for the bootstrap only. There is no trace cut for exploratory actions.
"""

from __future__ import annotations

import inspect
from typing import Any, ClassVar

import numpy as np
import torch
from stable_baselines3.common.type_aliases import GymEnv, Schedule

from sb3_stream.common.checks import check_keywords
from sb3_stream.stream_q.policies import StreamQPolicy
from sb3_stream.stream_q.stream_q import StreamQ


class StreamSARSA(StreamQ):
    """
    Stream SARSA(λ) (Elsayed et al., "Streaming Deep Reinforcement Learning Finally Works", App. A):
    SARSA(λ) with ε-greedy actions, one transition at a time, ObGD, no buffer and no target network.
    The next action ``A′`` is chosen from ``q̂(S′, ·)`` before the update, used in
    ``δ = R + γ q̂(S′, A′) − q̂(S, A)``, and executed at the next step (see the module docstring).
    Unlike :class:`~sb3_stream.stream_q.StreamQ` the trace is never cut for exploratory actions
    (only zeroed at episode ends). Defaults, exploration schedule and draws are those of ``StreamQ``.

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

    watkins_cut: ClassVar[bool] = False
    #: the action chosen for the next step (with its non-greedy flag) by the last update, if any
    _next_action: tuple[int, bool] | None = None
    #: A′ of the last bootstrapped target
    _bootstrap_action: int = 0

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
        # (checked here: StreamQ.__init__ would take a trace_cut given among the kwargs)
        check_keywords(type(self).__name__, kwargs, inspect.signature(type(self).__init__).parameters)
        super().__init__(
            policy,
            env,
            learning_rate=learning_rate,
            gamma=gamma,
            lamda=lamda,
            kappa=kappa,
            exploration_initial_eps=exploration_initial_eps,
            exploration_final_eps=exploration_final_eps,
            exploration_fraction=exploration_fraction,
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
            _init_setup_model=_init_setup_model,
            **kwargs,
        )

    def _reset_traces(self) -> None:
        super()._reset_traces()
        self._next_action = None

    def _stream_step(self, obs: np.ndarray) -> tuple[tuple[int, bool], np.ndarray]:
        if self._next_action is not None:
            # A ← A′ (chosen before the last update; a list after a load, which stores it as JSON)
            action, non_greedy = self._next_action
            chosen, self._next_action = (int(action), bool(non_greedy)), None
        else:
            chosen = self._epsilon_greedy(self.learner.values(obs))  # first action of an episode
        return chosen, np.array([chosen[0]])

    def _next_value(self, next_obs: np.ndarray, done: bool) -> float:
        """
        ``q̂(S′, A′)`` with ``A′`` ε-greedy from ``q̂(S′, ·)`` (pre-update weights); ``A′`` is kept as the
        action of the next step unless the episode ended.
        """
        q_next = self.learner.values(next_obs)
        next_action = self._epsilon_greedy(q_next)
        if not done:
            self._next_action = next_action
        self._bootstrap_action = next_action[0]
        return float(q_next[next_action[0]])

    def _bootstrap_value(self, q_next: np.ndarray) -> float:
        """The bootstrap of a recomputed target: ``q̂(S′, A′)`` for the ``A′`` of the update."""
        return float(q_next[self._bootstrap_action])
