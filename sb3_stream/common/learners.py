"""
The autograd reference learner of the value-based stream-x algorithms (Stream Q(λ), SARSA(λ) and
TD(λ)), and the backend choice shared by them (fused kernel when it supports the network, autograd
otherwise).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any, ClassVar

import numpy as np
import torch
from torch import nn

from sb3_stream.common.learner import ValueLearner, ValueUpdateInfo


def all_finite(tensors: list[torch.Tensor]) -> bool:
    """
    Whether every entry of ``tensors`` is finite: one sum per tensor (NaN / Inf propagate; ~20× faster on the CPU
    than ``torch.isfinite(t).all()``). A sum overflows only with entries beyond ~1e34, a divergence too.
    """
    if not tensors:
        return True
    with torch.no_grad():
        return math.isfinite(float(torch.stack([t.detach().sum() for t in tensors]).double().sum()))


class StepGuard:
    """
    Undo for one optimizer step whose result is not finite (the autograd learners): :meth:`save` copies the
    weights and every tensor of the optimizer state (eligibility traces, second moments) of the optimizer's
    parameters; :meth:`finite` checks them after the step; :meth:`restore` puts the copies back exactly.

    :param optimizer: the stream optimizer
    """

    def __init__(self, optimizer: torch.optim.Optimizer) -> None:
        self.optimizer = optimizer
        self.params = [p for group in optimizer.param_groups for p in group["params"]]
        #: the tensors copied by the last save (weights, then state tensors at ``_keys``) and their copies
        self._sources: list[torch.Tensor] = []
        self._copies: list[torch.Tensor] = []
        self._keys: list[tuple[torch.Tensor, str]] = []
        self._values: dict[tuple[int, str], Any] = {}
        self.saved = False

    def _tensors(self) -> tuple[list[torch.Tensor], list[tuple[torch.Tensor, str]]]:
        state = self.optimizer.state
        keys = [(p, key) for p in self.params for key, value in state[p].items() if torch.is_tensor(value)]
        return [*self.params, *(state[p][key] for p, key in keys)], keys

    @torch.no_grad()
    def save(self) -> None:
        """Copy the weights and the optimizer state (into buffers kept from one step to the next)."""
        sources, keys = self._tensors()
        if len(sources) != len(self._sources) or any(a is not b for a, b in zip(sources, self._sources, strict=True)):
            self._copies = [torch.empty_like(t) for t in sources]
        self._sources, self._keys = sources, keys
        torch._foreach_copy_(self._copies, [t.detach() for t in sources])
        state = self.optimizer.state
        self._values = {
            (id(p), key): value for p in self.params for key, value in state[p].items() if not torch.is_tensor(value)
        }
        self.saved = True

    def finite(self) -> bool:
        return all_finite(self._tensors()[0])

    @torch.no_grad()
    def restore(self) -> bool:
        """Put back the copies of the last :meth:`save` (once); ``False`` when there are none."""
        if not self.saved:
            return False
        n = len(self.params)
        for p, saved in zip(self.params, self._copies[:n], strict=True):
            p.copy_(saved)
        state = self.optimizer.state
        tensor_keys = {(id(p), key) for p, key in self._keys}
        for p in self.params:
            for key in [k for k in state[p] if (id(p), k) not in tensor_keys and (id(p), k) not in self._values]:
                del state[p][key]  # created by the undone step
        for (p, key), saved in zip(self._keys, self._copies[n:], strict=True):
            state[p][key] = saved.clone()
        for p in self.params:
            for key, value in self._values.items():
                if key[0] == id(p):
                    state[p][key[1]] = value
        self.saved = False
        return True


class AutogradValueLearner(ValueLearner):
    """
    The reference value-network update with PyTorch autograd; works for any network (any features
    extractor, activation or architecture) and any stream optimizer with ``step(delta, reset)``,
    ``reset_traces()``, ``last_step_scale`` and ``last_trace_norm`` (the network must be the
    optimizer's first parameter group).

    Per :meth:`update`: ``δ = target − q̂(S, index)``; if ``cut_trace`` the trace is zeroed; the
    gradient ``∇q̂(S, index)`` is written to ``p.grad`` and ``optimizer.step(δ, reset)`` applies
    ``z ← γλ z + ∇q̂(S, index)`` and the (ObGD) step. Nothing changes when δ is not finite, and a step that
    would leave a non-finite weight or trace is undone exactly (:class:`StepGuard`).

    Forward reuse: :meth:`values` keeps the autograd graph of its last two observations; an
    :meth:`update` on one of those *same array objects* backpropagates through it instead of running
    the forward pass again, as long as no parameter changed in between (checked with the tensors'
    version counters, so updates, ``load_state_dict`` and ``set_parameters`` all invalidate it).

    :param network: the value network ``S ↦ q̂(S, ·)`` (``n`` outputs; ``n = 1`` for a state value)
    :param optimizer: the stream optimizer holding the network's parameters (and their traces)
    """

    backend: ClassVar[str] = "autograd"

    #: number of observations whose forward graphs :meth:`values` keeps for reuse
    CACHE_SIZE: ClassVar[int] = 2

    def __init__(self, network: nn.Module, optimizer: torch.optim.Optimizer) -> None:
        self.network = network
        self.optimizer = optimizer
        parameter = next(network.parameters(), None)
        self.device = parameter.device if parameter is not None else torch.device("cpu")
        self._parameters = list(network.parameters())
        self._guard = StepGuard(optimizer)
        # (observation array, weights version, output with its graph); the array is kept so that its id
        # stays unique while cached
        self._cache: list[tuple[np.ndarray, int, torch.Tensor]] = []

    def _weights_version(self) -> int:
        """Sum of the parameters' in-place version counters: changes whenever a weight is modified."""
        return sum(p._version for p in self._parameters)

    def _forward(self, obs: np.ndarray) -> torch.Tensor:
        """``q̂(S, ·)`` with its autograd graph, shape ``(n,)``; reuses a cached graph for the same array."""
        version = self._weights_version()
        for cached_obs, cached_version, output in self._cache:
            if cached_obs is obs and cached_version == version:
                return output
        with torch.enable_grad():
            output = self.network(torch.as_tensor(obs, dtype=torch.float32, device=self.device))[0]
        self._cache.append((obs, version, output))
        if len(self._cache) > self.CACHE_SIZE:
            self._cache.pop(0)
        return output

    def clear_cache(self) -> None:
        """Forget the cached forward passes (call after changing the weights outside :meth:`update`)."""
        self._cache = []

    def values(self, obs: np.ndarray) -> np.ndarray:
        return self._forward(obs).detach().cpu().numpy()

    def update(self, obs: np.ndarray, index: int, target: float, cut_trace: bool, reset: bool) -> ValueUpdateInfo:
        q = self._forward(obs)[index]  # q̂(S, index; w)
        delta = float(target) - float(q.detach())  # δ = target − q̂(S, index)
        if not math.isfinite(delta):
            return ValueUpdateInfo(delta, math.nan, math.nan)
        optimizer = self.optimizer
        self._guard.save()
        if cut_trace:
            optimizer.reset_traces()  # type: ignore[attr-defined]
        optimizer.zero_grad(set_to_none=True)
        q.backward()  # p.grad = ∇q̂(S, index)
        self._cache = []  # the graphs are freed by backward / stale after the step
        # z ← γλz + ∇q̂(S, index); w ← w + α_eff δ z; z ← 0 afterwards if reset
        optimizer.step(delta, reset=reset)  # type: ignore[call-arg, call-overload]
        scale = optimizer.last_step_scale[0]  # type: ignore[attr-defined]
        trace_norm = optimizer.last_trace_norm[0]  # type: ignore[attr-defined]
        if not (math.isfinite(trace_norm) and self._guard.finite()):
            self._guard.restore()  # the result is not finite: nothing of this step remains
            return ValueUpdateInfo(delta, math.nan, math.inf)
        return ValueUpdateInfo(delta, scale, trace_norm)

    def undo_last_update(self) -> bool:
        self._cache = []
        return self._guard.restore()


def select_learner(
    backend: str,
    fused_factory: Callable[[Any], tuple[Any, str]],
    autograd_factory: Callable[[], Any],
) -> tuple[Any, str]:
    """
    The backend choice shared by all algorithms: the fused kernel when it supports the model, else the
    autograd reference.

    :param backend: ``"auto"`` (fused when supported), ``"fused"`` (raise when unsupported) or ``"autograd"``
    :param fused_factory: called with the ``sb3_stream.fused.learners`` module; returns
        ``(learner or None, reason)``
    :param autograd_factory: builds the autograd learner
    :return: the learner and a message explaining the choice
    """
    if backend == "autograd":
        return autograd_factory(), "requested"
    try:
        from sb3_stream.fused import learners as fused_learners
    except ImportError as err:
        learner, reason = None, f"fused backend not importable: {err}"
    else:
        learner, reason = fused_factory(fused_learners)
    if learner is not None:
        return learner, reason
    if backend == "fused":
        raise ValueError(f"backend='fused' was requested but the fused backend cannot run this model: {reason}")
    return autograd_factory(), f"autograd ({reason})"


def make_value_learner(
    network: nn.Module, optimizer: torch.optim.Optimizer, n_outputs: int, backend: str
) -> tuple[Any, str]:
    """
    Build the per-step learner of a value network for ``backend`` (see :func:`select_learner`).

    :param network: the value network (its leaf modules in registration order are the forward pass)
    :param optimizer: its stream optimizer
    :param n_outputs: number of outputs of the network (actions, or 1)
    :param backend: ``"auto"``, ``"fused"`` or ``"autograd"``
    :return: the learner and a message explaining the choice
    """
    return select_learner(
        backend,
        lambda fused: fused.make_fused_value_learner(network, optimizer, n_outputs),
        lambda: AutogradValueLearner(network, optimizer),
    )
