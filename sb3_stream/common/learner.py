"""
The learner interface: the per-step math of the stream-x algorithms (forward passes, gradients into
the eligibility traces, the ObGD step) behind two small classes, so that a fused kernel can replace
the autograd reference without touching the algorithm classes.

Contract shared by all learners:

- A learner works on the parameters of an SB3 policy and on the traces kept in the policy's stream
  optimizer (``optimizer.state[p]["eligibility_trace"]``); it updates them in place, so ``predict``,
  ``save`` and ``load`` see every update. It is built at the start of ``learn()`` and rebuilt after a
  load (``optimizer.load_state_dict`` replaces the trace tensors).
- Observations are float32 arrays of shape ``(1, *obs_shape)`` as returned by the VecEnv.
- A learner is deterministic: random draws are made by the algorithm and passed in, so two backends
  fed the same draws choose the same actions.
- ``reset=True`` zeros the traces *after* the update of that step (episode end).
- An implementation may reuse the forward pass of an earlier call on the *same array object* as long
  as the weights did not change in between (the algorithms never modify observation arrays in place).
  ``ACLearner.update`` is told the observation of the next ``act`` call, so that a learner can run
  that forward pass with the new weights in the same call; ``ACLearner.update_and_act`` also samples
  the next action from it (one call per step).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import ClassVar, NamedTuple

import numpy as np


class ACUpdateInfo(NamedTuple):
    """What one actor-critic update reports (for logging and divergence checks)."""

    #: TD error δ = R + γ v̂(S′) − v̂(S)
    delta: float
    #: entropy H(π(·|S)) of the policy at S before the update
    entropy: float
    #: ObGD's α_eff / α for the actor (1.0 = not scaled down)
    actor_scale: float
    #: ObGD's α_eff / α for the critic
    critic_scale: float
    #: ‖z_θ‖₁ + ‖z_w‖₁ after accumulating this step's gradients (non-finite = divergence)
    trace_norm: float


class ValueUpdateInfo(NamedTuple):
    """What one value-network (Q / SARSA / TD) update reports."""

    #: error δ = target − q̂(S, index)
    delta: float
    #: ObGD's α_eff / α (1.0 = not scaled down)
    scale: float
    #: ‖z‖₁ after accumulating this step's gradient (non-finite = divergence)
    trace_norm: float


class Learner(ABC):
    """What every learner has: the backend name and the divergence undo."""

    #: short name of the implementation, logged at the start of training
    backend: ClassVar[str]
    #: set by the algorithm while nothing but the learner can write the weights (no callback in ``learn``)
    weights_unobserved: bool = False

    def undo_last_update(self) -> bool:
        """
        Put the weights and optimizer state back as they were before the last :meth:`update`, when that update
        turned out to give non-finite outputs (seen at the next forward pass). ``False`` when this learner keeps
        no copy (the fused kernels check before writing instead): nothing is changed then.
        """
        return False


class ACLearner(Learner):
    """
    Per-step math of Stream AC(λ) (Algorithm 7) for one policy (actor π_θ and critic v̂_w).

    Action sampling from standard draws: for a Gaussian policy ``A = μ(S) + σ(S)·ε`` with
    ``ε ~ N(0, I)`` of shape ``(action_dim,)``, rounded to float32 (the policy's precision); for a
    softmax policy ``A`` is the smallest index ``a`` with ``u < Σ_{b≤a} π(b|S)`` for one ``u ~ U[0, 1)``
    (shape ``(1,)``), clipped to ``n − 1``.
    """

    #: set by the algorithm while nothing can change the optimizer's group hyperparameters (no callback,
    #: constant step size): a learner may then keep the values it read at its first update
    fixed_hyperparameters: bool = False
    #: the learner sums the statistics of its updates itself (see :meth:`pop_statistics`)
    accumulates_statistics: ClassVar[bool] = False

    @abstractmethod
    def act(self, obs: np.ndarray, noise: np.ndarray) -> np.ndarray:
        """
        Sample ``A ~ π(·|S)`` (unclipped) from the standard draws ``noise``.

        :return: the action, float32 of shape ``(action_dim,)`` (Gaussian) or int64 of shape ``()``
        """

    def act_clipped(
        self, obs: np.ndarray, noise: np.ndarray, low: np.ndarray, high: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """
        :meth:`act` for a Gaussian policy, plus the action clipped to ``[low, high]`` for the environment.

        :return: the unclipped action (shape ``(action_dim,)``, what the update needs) and a new array of
            shape ``(1, action_dim)`` with the clipped action (a NaN stays NaN)
        """
        action = self.act(obs, noise)
        return action, np.minimum(np.maximum(action, low), high)[None]

    @abstractmethod
    def update(
        self,
        obs: np.ndarray,
        action: np.ndarray,
        reward: float,
        next_obs: np.ndarray,
        terminated: bool,
        reset: bool,
        next_act_obs: np.ndarray | None = None,
    ) -> ACUpdateInfo:
        """
        One Stream AC(λ) step: ``δ = R + γ v̂(S′) − v̂(S)`` (``v̂(S′) = 0`` if ``terminated``),
        ``z_w ← γλ z_w + ∇v̂(S)``, ``z_θ ← γλ z_θ + ∇(log π(A|S) + τ sign(δ) H(π(·|S)))``, then ObGD on
        both networks with the same δ; traces zeroed afterwards if ``reset``.

        ``next_act_obs`` is the observation the next :meth:`act` call will get (S′, or the first
        observation of the next episode); a learner may run the actor's forward pass on it with the
        new weights now. It changes no result.

        Writes nothing (weights, traces, optimizer state) when the result would not be finite: δ, a trace
        norm, a new weight or trace; the report then holds a non-finite δ or trace norm (the caller raises).
        """

    def update_and_act(
        self,
        obs: np.ndarray,
        action: np.ndarray,
        reward: float,
        next_obs: np.ndarray,
        terminated: bool,
        reset: bool,
        next_act_obs: np.ndarray,
        noise: np.ndarray,
        low: np.ndarray | None = None,
        high: np.ndarray | None = None,
    ) -> tuple[ACUpdateInfo, np.ndarray | None, np.ndarray | None]:
        """
        :meth:`update`, then (optionally) the next action: sampled for ``next_act_obs`` from ``noise`` with
        the new weights, as :meth:`act` (or :meth:`act_clipped` when ``low`` and ``high`` are given) would.

        :return: the update's report, and the next action and its environment version (shape
            ``(1, ...)``), or ``None, None`` when no action was prepared (this default never prepares one;
            nor does any learner after a divergence). A prepared action stays valid while
            :meth:`prepared` says so.
        """
        return self.update(obs, action, reward, next_obs, terminated, reset, next_act_obs), None, None

    def pop_statistics(self) -> tuple[int, tuple[float, ...]]:
        """
        The number of successful updates since the last call and the sums over them of ``|δ|``, the entropy,
        ``[actor_scale < 1]``, ``actor_scale``, ``[critic_scale < 1]`` and ``critic_scale``; then starts
        again from zero. ``(0, ())`` for a learner that does not accumulate them.
        """
        return 0, ()

    def prepared(self, obs: np.ndarray, trusted: bool = False) -> bool:
        """
        Whether the action that :meth:`update_and_act` prepared for ``obs`` is still valid: the actor
        weights did not change since. ``False`` when none was prepared.

        :param trusted: the caller guarantees that nothing wrote the weights since (skips the check)
        """
        return False


class ValueLearner(Learner):
    """
    Per-step math of the value-based stream-x algorithms (Q(λ), SARSA(λ), TD(λ)) for one network
    ``q̂(S, ·)`` with ``n`` outputs (``n = 1`` for a state-value function).
    """

    @abstractmethod
    def values(self, obs: np.ndarray) -> np.ndarray:
        """``q̂(S, ·)`` with the current weights, float array of shape ``(n,)``."""

    @abstractmethod
    def update(self, obs: np.ndarray, index: int, target: float, cut_trace: bool, reset: bool) -> ValueUpdateInfo:
        """
        ``δ = target − q̂(S, index)``; if ``cut_trace`` the trace is zeroed first (Watkins' cut after a
        non-greedy action); ``z ← γλ z + ∇q̂(S, index)``; ObGD step; trace zeroed afterwards if ``reset``.

        Writes nothing (weights, traces, optimizer state) when the result would not be finite: δ, the trace
        norm, a new weight or trace; the report then holds a non-finite δ or trace norm (the caller raises).
        """
