"""
The learner interface: the per-step math of the stream-x algorithms (forward passes, gradients into the
eligibility traces, the ObGD step) behind two small classes, so that a fused kernel can replace the
autograd reference without touching the algorithms. ``common`` knows only this interface; the
implementations are in :mod:`sb3_stream.learners` (autograd, and the choice of backend) and
:mod:`sb3_stream.fused` (numba kernels).

Contract shared by all learners:

- A learner works on the parameters of an SB3 policy and on the traces kept in the policy's stream
  optimizer (``optimizer.state[p]["eligibility_trace"]``), in place, so ``predict``, ``save`` and
  ``load`` see every update. It is built at the start of ``learn()`` and reads the optimizer's group
  hyperparameters (``lr``, ``kappa``, ...) at every update, so a step-size schedule or a user's change
  applies at the next step.
- Observations are float32 arrays of shape ``(1, *obs_shape)`` as the policy's networks see them (after
  the observation normalization).
- A learner is deterministic: the random draws of Stream AC come from an :class:`ActionDraws` the
  algorithm owns and saves, so two backends given the same draws choose the same actions.
- ``reset=True`` zeros the traces *after* the update of that step (episode end).
- An update writes nothing (weights, traces, optimizer state) when its result would not be finite: δ, a
  trace norm, a new weight or trace; its report then holds a non-finite δ or trace norm, and the algorithm
  raises :class:`~sb3_stream.common.utils.DivergenceError`.
- Every learner sums the statistics of its successful updates (:meth:`Learner.pop_statistics`), in the
  float64 array :attr:`Learner.stats` laid out by the ``S_*`` indices below (the fused kernels add to it
  directly).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable
from typing import ClassVar, NamedTuple

import numpy as np

#: the update backends an algorithm accepts: ``"auto"`` (fused when it supports the model), ``"fused"``, ``"autograd"``
BACKENDS = ("auto", "fused", "autograd")

#: layout of :attr:`Learner.stats`: the number of successful updates, then the sums of |δ|, the entropy,
#: ``[α_eff < α]`` and ``α_eff / α`` of the actor (``A``) and of the critic or value network (``C``)
S_COUNT, S_ABS_DELTA, S_ENTROPY, S_SCALED_A, S_SCALE_A, S_SCALED_C, S_SCALE_C = range(7)
STATS_SIZE = 7

#: the statistics of the actor-critic learners, logged as ``train/<name>`` (their means)
AC_STATISTICS: dict[str, int] = {
    "abs_td_error": S_ABS_DELTA,
    "entropy": S_ENTROPY,
    "actor_scaled_fraction": S_SCALED_A,
    "actor_step_scale": S_SCALE_A,
    "critic_scaled_fraction": S_SCALED_C,
    "critic_step_scale": S_SCALE_C,
}
#: the statistics of the value learners
VALUE_STATISTICS: dict[str, int] = {
    "abs_td_error": S_ABS_DELTA,
    "scaled_fraction": S_SCALED_C,
    "step_scale": S_SCALE_C,
}


class ACUpdateInfo(NamedTuple):
    """What one actor-critic update reports (for divergence checks and tests)."""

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


class ActionDraws:
    """
    The standard draws of a stochastic policy's actions, the k-th row serving the k-th action: ε ~ N(0, I)
    of shape ``(size,)`` for a Gaussian policy (``A = μ + σ·ε``), one u ~ U[0, 1) for a softmax policy (``A``
    is the smallest index with ``u < Σ_{b≤a} π(b|S)``). Rows are taken from ``rng`` in blocks (the same
    numbers, in the same order, as one call per action). The algorithm saves it with the model, so the draws
    continue exactly after a save / load.

    :param rng: the generator of the draws
    :param size: numbers per action
    :param gaussian: standard normal draws (else uniform)
    :param block: actions drawn from ``rng`` at once
    """

    def __init__(self, rng: np.random.Generator, size: int, gaussian: bool, block: int = 256) -> None:
        self.rng = rng
        self.size = size
        self.gaussian = gaussian
        self.block_size = block
        self._block = np.empty((0, size), dtype=np.float64)
        self._index = 0

    def peek(self) -> np.ndarray:
        """The draws of the next action (a float64 row; the same until :meth:`advance`)."""
        if self._index >= self._block.shape[0]:
            shape = (self.block_size, self.size)
            self._block = self.rng.standard_normal(shape) if self.gaussian else self.rng.random(shape)
            self._index = 0
        return self._block[self._index]

    def advance(self) -> None:
        """The action of :meth:`peek` was taken: move to the next row."""
        if self._index >= self._block.shape[0]:
            self.peek()  # (no row drawn yet)
        self._index += 1


class Learner(ABC):
    """What every learner has: its backend name, its statistics sums and the divergence undo."""

    #: short name of the implementation, logged at the start of training
    backend: ClassVar[str]
    #: ``train/<name>`` → index in :attr:`stats` of the statistics this learner sums
    statistics: ClassVar[dict[str, int]]
    #: whether code other than this learner (a callback, the user) may write the weights between two of its
    #: calls. A learner that keeps results across calls (forward passes, a prepared action, bounds of the
    #: weights) then checks torch's version counters at every call (~0.1 µs per tensor); the learn loop sets it
    #: to ``False`` while nothing but the loop runs between two steps (no callback given).
    external_writes: bool = True

    def __init__(self) -> None:
        #: sums over the successful updates since the last :meth:`pop_statistics` (layout ``S_*``)
        self.stats = np.zeros(STATS_SIZE, dtype=np.float64)

    def pop_statistics(self) -> tuple[int, dict[str, float]]:
        """The number of successful updates since the last call and the sums of :attr:`statistics`; then zero."""
        stats = self.stats.tolist()
        self.stats[:] = 0.0
        return int(stats[S_COUNT]), {name: stats[i] for name, i in self.statistics.items()}

    def undo_last_update(self) -> bool:
        """
        Put the weights, optimizer state and statistics sums back as they were before the last update, when that
        update turned out to give non-finite outputs (seen at the next forward pass). ``False`` when this learner
        keeps no copy (the fused kernels check before writing instead): nothing is changed then.
        """
        return False


class ACLearner(Learner):
    """
    Per-step math of Stream AC(λ) (Algorithm 7) for one policy (actor π_θ and critic v̂_w): two methods,
    :meth:`act` and :meth:`update_and_act`. Actions are sampled from :attr:`draws` (one row per action
    taken); a Gaussian action is rounded to float32 (the policy's precision) and clipped to the action
    space's bounds for the environment.

    :param draws: the standard draws of the actions
    """

    statistics: ClassVar[dict[str, int]] = AC_STATISTICS

    def __init__(self, draws: ActionDraws) -> None:
        super().__init__()
        self.draws = draws

    @abstractmethod
    def act(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """
        ``A ~ π(·|S)`` from the next row of :attr:`draws` (which it consumes). When the last
        :meth:`update_and_act` prepared the action of this same ``obs`` array and the actor's weights did not
        change since, that action is returned.

        :return: the action as the update needs it (float32 ``(action_dim,)``, unclipped; or int64 ``()``) and
            the batch of one action for the environment (``(1, action_dim)`` clipped, or ``(1,)``)
        :raises DivergenceError: when the policy's outputs (so the action) are not finite; no draw is consumed
        """

    @abstractmethod
    def update_and_act(
        self,
        obs: np.ndarray,
        action: np.ndarray,
        reward: float,
        next_obs: np.ndarray,
        terminated: bool,
        reset: bool,
        next_act_obs: np.ndarray,
    ) -> ACUpdateInfo:
        """
        One Stream AC(λ) step: ``δ = R + γ v̂(S′) − v̂(S)`` (``v̂(S′) = 0`` if ``terminated``),
        ``z_w ← γλ z_w + ∇v̂(S)``, ``z_θ ← γλ z_θ + ∇(log π(A|S) + τ sign(δ) H(π(·|S)))``, then ObGD on
        both networks with the same δ; traces zeroed afterwards if ``reset``. Then the next action, for
        ``next_act_obs`` (S′, or the first observation of the next episode), is prepared with the new weights
        and the next row of :attr:`draws`, for the next :meth:`act` on that array (it changes no result).
        """


class ValueLearner(Learner):
    """
    Per-step math of the value-based stream-x algorithms (Q(λ), SARSA(λ), TD(λ)) for one network
    ``q̂(S, ·)`` with ``n`` outputs (``n = 1`` for a state-value function): two methods, :meth:`values`
    and :meth:`update`. An implementation may keep the forward passes of the last observations given to
    :meth:`values` for an :meth:`update` on the *same array object* while the weights are unchanged.
    """

    statistics: ClassVar[dict[str, int]] = VALUE_STATISTICS

    @abstractmethod
    def values(self, obs: np.ndarray) -> np.ndarray:
        """``q̂(S, ·)`` with the current weights, float array of shape ``(n,)``."""

    @abstractmethod
    def update(
        self,
        obs: np.ndarray,
        index: int,
        target: float,
        cut_trace: bool,
        reset: bool,
        error: Callable[[], float] | None = None,
    ) -> ValueUpdateInfo:
        """
        ``δ = target − q̂(S, index)``; if ``cut_trace`` the trace is zeroed first (Watkins' cut after a
        non-greedy action); ``z ← γλ z + ∇q̂(S, index)``; ObGD step; trace zeroed afterwards if ``reset``.
        ``error``: δ recomputed with the weights as they are when it is called, target included, for an optimizer
        that tries counterfactual weights (the paper's Algorithm 2, ``BacktrackingGD``; without it, the target is
        held fixed); the other optimizers ignore it.
        """
