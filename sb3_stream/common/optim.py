"""Overshooting-bounded optimizers of the stream-x algorithms.

Both optimizers keep the eligibility trace ``z`` of every parameter in ``optimizer.state`` (key
``"eligibility_trace"``), so ``state_dict()`` / ``load_state_dict()`` carry the traces. A step is

1. ``z ← γλ z + ∇f`` with ``∇f`` read from ``p.grad`` (a parameter without a gradient adds zero),
2. the update of the paper's Algorithm 3 (ObGD) or Algorithm 9 (Adaptive ObGD) with error ``δ``,
3. ``z ← 0`` when ``reset=True`` (episode end, or a non-greedy action in Watkins' Q(λ)),
   *after* the update of that step.

Every parameter group is one network: the overshooting bound ``M`` uses the L1 norm of the trace over
all parameters of the group, and each group may carry its own ``lr`` (α), ``kappa`` (κ), ``gamma``
and ``lamda``. One optimizer may therefore hold the actor (κ = 3) and the critic (κ = 2).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable
from typing import Any, Protocol, runtime_checkable

import torch
from torch import Tensor
from torch.optim import Optimizer

TRACE_KEY = "eligibility_trace"


@runtime_checkable
class StreamOptimizer(Protocol):
    """What the stream algorithms need from an optimizer (all optimizers of this module provide it)."""

    param_groups: list[dict[str, Any]]
    #: ``α_eff / α`` of the last step per parameter group
    last_step_scale: list[float]
    #: ``‖z‖₁`` of the last step per parameter group
    last_trace_norm: list[float]

    def step(self, delta: float, reset: bool = False) -> None: ...

    def reset_traces(self) -> None: ...


class _LastStepReport:
    """``last_step_scale`` / ``last_trace_norm`` per group; restored after unpickling / deepcopy."""

    param_groups: list[dict[str, Any]]

    def _init_last_step_report(self) -> None:
        #: ``α_eff / α`` of the last step, one entry per parameter group (1.0 = not scaled down)
        self.last_step_scale: list[float] = [1.0] * len(self.param_groups)
        #: ``‖z‖₁`` of the last step, one entry per parameter group
        self.last_trace_norm: list[float] = [0.0] * len(self.param_groups)

    def __setstate__(self, state: dict[str, Any]) -> None:
        super().__setstate__(state)  # type: ignore[misc]
        self._init_last_step_report()

    def _bounded_step(self, i: int, delta: float, norm: float, params: list[Tensor], directions: list[Tensor]) -> bool:
        """
        The overshooting-bounded step of group ``i`` along ``directions`` (ObGD: the traces; Adaptive ObGD: the
        normalized traces) of L1 norm ``norm``: ``M = α κ max(|δ|, 1) norm``, ``α_eff = α / max(M, 1)``,
        ``w ← w + α_eff δ u``. Records ``α_eff / α`` and the norm; writes nothing when ``M`` is not finite.

        :return: whether the step was taken
        """
        group = self.param_groups[i]
        alpha = group["lr"]
        bound = alpha * group["kappa"] * max(abs(delta), 1.0) * norm
        scale = 1.0 / bound if bound > 1.0 else 1.0
        self.last_step_scale[i] = scale if math.isfinite(bound) else math.nan
        self.last_trace_norm[i] = norm
        if not math.isfinite(bound):
            return False  # diverged: leave the weights as they are, the caller reports the error
        torch._foreach_add_(params, directions, alpha=alpha * scale * delta)
        return True


def _check_hyperparameters(lr: float, gamma: float, lamda: float, kappa: float) -> None:
    if not (math.isfinite(lr) and lr > 0.0):
        raise ValueError(f"Invalid step size lr={lr!r}: expected a finite number > 0")
    if not (0.0 <= gamma <= 1.0):
        raise ValueError(f"Invalid discount gamma={gamma!r}: expected a number in [0, 1]")
    if not (0.0 <= lamda <= 1.0):
        raise ValueError(f"Invalid trace decay lamda={lamda!r}: expected a number in [0, 1]")
    if not (math.isfinite(kappa) and kappa > 0.0):
        raise ValueError(f"Invalid scaling factor kappa={kappa!r}: expected a finite number > 0")


class _Traces:
    """The eligibility traces of an optimizer, one per parameter in ``optimizer.state`` (ObGD, BacktrackingGD)."""

    param_groups: list[dict[str, Any]]
    state: Any

    def _trace(self, p: Tensor) -> Tensor:
        state = self.state[p]
        if TRACE_KEY not in state:
            state[TRACE_KEY] = torch.zeros_like(p, memory_format=torch.preserve_format)
        return state[TRACE_KEY]

    def _accumulate_traces(self, group: dict[str, Any]) -> tuple[list[Tensor], list[Tensor], float]:
        """``z ← γλz + ∇f`` for every parameter of the group; returns params, traces, ‖z‖₁."""
        decay = group["gamma"] * group["lamda"]
        params, traces = [], []
        for p in group["params"]:
            z = self._trace(p)
            z.mul_(decay)
            if p.grad is not None:
                z.add_(p.grad)
            params.append(p)
            traces.append(z)
        # z.abs().sum() is faster and more accurate on CPU than vector_norm(z, 1)
        norm = float(sum(float(z.abs().sum()) for z in traces))
        return params, traces, norm

    @torch.no_grad()
    def reset_traces(self) -> None:
        """Set every eligibility trace to zero."""
        for group in self.param_groups:
            for p in group["params"]:
                self._trace(p).zero_()


class ObGD(_Traces, _LastStepReport, Optimizer):
    """
    Overshooting-bounded Gradient Descent (Algorithm 3 of the stream-x paper) with accumulating
    eligibility traces.

    Per step and parameter group: ``z ← γλz + ∇f``; ``δ̄ = max(|δ|, 1)``; ``M = α κ δ̄ ‖z‖₁``;
    ``α_eff = α / M`` if ``M > 1`` else ``α``; ``w ← w + α_eff δ z``.

    :param params: parameters or parameter groups (each group is one network for the L1 norm)
    :param lr: step size α (paper: 1.0)
    :param gamma: discount factor γ used in the trace decay
    :param lamda: trace decay λ (paper: 0.8)
    :param kappa: scaling factor κ of the overshooting bound (paper: 2 for value networks,
        3 for policies)
    """

    def __init__(
        self,
        params: Iterable[Tensor] | Iterable[dict[str, Any]],
        lr: float = 1.0,
        gamma: float = 0.99,
        lamda: float = 0.8,
        kappa: float = 2.0,
    ) -> None:
        _check_hyperparameters(lr, gamma, lamda, kappa)
        defaults = dict(lr=lr, gamma=gamma, lamda=lamda, kappa=kappa)
        super().__init__(params, defaults)
        for group in self.param_groups:
            _check_hyperparameters(group["lr"], group["gamma"], group["lamda"], group["kappa"])
        self._init_last_step_report()

    @torch.no_grad()
    def step(self, delta: float, reset: bool = False) -> None:  # type: ignore[override]
        """
        Accumulate ``p.grad`` into the traces and apply one overshooting-bounded update.

        :param delta: the scalar error δ (e.g. the TD error) multiplying the traces
        :param reset: zero the traces after the update (episode end / non-greedy action)
        """
        delta = float(delta)
        for i, group in enumerate(self.param_groups):
            params, traces, z_norm = self._accumulate_traces(group)
            if self._bounded_step(i, delta, z_norm, params, traces) and reset:
                torch._foreach_zero_(traces)


class AdaptiveObGD(_LastStepReport, Optimizer):
    """
    Adaptive ObGD (Algorithm 9, appendix B of the stream-x paper): ObGD on an RMSProp-normalized
    update direction.

    Per step and parameter group: ``z ← γλz + ∇f``; ``v ← βv + (1−β)(δz)²``;
    ``v̂ = v / (1 − β^t)`` if ``bias_correction`` else ``v``; ``u = z / √(v̂ + ε)``;
    ``M = α κ δ̄ ‖u‖₁``; ``α_eff = α / M`` if ``M > 1`` else ``α``; ``w ← w + α_eff δ u``.

    :param params: parameters or parameter groups (each group is one network for the L1 norm)
    :param lr: step size α
    :param gamma: discount factor γ used in the trace decay
    :param lamda: trace decay λ
    :param kappa: scaling factor κ of the overshooting bound
    :param beta2: decay β of the second-moment estimate of ``δz``
    :param eps: ε added to the second moment before the square root
    :param bias_correction: divide ``v`` by ``1 − β^t`` (not in the paper's pseudocode; off by
        default so that the default is the paper's algorithm)
    """

    def __init__(
        self,
        params: Iterable[Tensor] | Iterable[dict[str, Any]],
        lr: float = 1.0,
        gamma: float = 0.99,
        lamda: float = 0.8,
        kappa: float = 2.0,
        beta2: float = 0.999,
        eps: float = 1e-8,
        bias_correction: bool = False,
    ) -> None:
        _check_hyperparameters(lr, gamma, lamda, kappa)
        if not (0.0 <= beta2 < 1.0):
            raise ValueError(f"Invalid beta2={beta2!r}: expected a number in [0, 1)")
        if not (eps > 0.0):
            raise ValueError(f"Invalid eps={eps!r}: expected a number > 0")
        defaults = dict(
            lr=lr, gamma=gamma, lamda=lamda, kappa=kappa, beta2=beta2, eps=eps, bias_correction=bias_correction
        )
        super().__init__(params, defaults)
        self._init_last_step_report()

    def _state(self, p: Tensor) -> dict[str, Any]:
        state = self.state[p]
        if TRACE_KEY not in state:
            state[TRACE_KEY] = torch.zeros_like(p, memory_format=torch.preserve_format)
            state["second_moment"] = torch.zeros_like(p, memory_format=torch.preserve_format)
            state["step"] = torch.zeros((), dtype=torch.float64)
        return state

    @torch.no_grad()
    def step(self, delta: float, reset: bool = False) -> None:  # type: ignore[override]
        """
        Accumulate ``p.grad`` into the traces and apply one adaptive overshooting-bounded update.

        :param delta: the scalar error δ multiplying the traces
        :param reset: zero the traces after the update (the second moments are kept)
        """
        delta = float(delta)
        for i, group in enumerate(self.param_groups):
            decay = group["gamma"] * group["lamda"]
            beta2, eps = group["beta2"], group["eps"]
            params, traces, directions = [], [], []
            u_norm = 0.0
            for p in group["params"]:
                state = self._state(p)
                z, v = state[TRACE_KEY], state["second_moment"]
                z.mul_(decay)
                if p.grad is not None:
                    z.add_(p.grad)
                state["step"] += 1
                v.mul_(beta2).addcmul_(z, z, value=(1.0 - beta2) * delta * delta)
                v_hat = v / (1.0 - beta2 ** float(state["step"])) if group["bias_correction"] else v
                u = z / (v_hat + eps).sqrt_()
                u_norm += float(u.abs().sum())
                params.append(p)
                traces.append(z)
                directions.append(u)
            if self._bounded_step(i, delta, u_norm, params, directions) and reset:
                torch._foreach_zero_(traces)

    @torch.no_grad()
    def reset_traces(self) -> None:
        """Set every eligibility trace to zero (second moments are kept)."""
        for group in self.param_groups:
            for p in group["params"]:
                self._state(p)[TRACE_KEY].zero_()


class _EligibilityTraceMixin(_LastStepReport):
    """
    Turns a standard torch optimizer into a trace-based one for the "classic" ablations: the trace
    ``z ← γλz + ∇f`` is kept in the optimizer state and the inner rule is applied to the gradient
    ``−δz`` of the semi-gradient objective (so ``lr`` moves ``w`` along ``+δz``).
    """

    param_groups: list[dict[str, Any]]
    state: Any
    defaults: dict[str, Any]

    def _init_trace_groups(self, gamma: float, lamda: float) -> None:
        if not (0.0 <= gamma <= 1.0):
            raise ValueError(f"Invalid discount gamma={gamma!r}: expected a number in [0, 1]")
        if not (0.0 <= lamda <= 1.0):
            raise ValueError(f"Invalid trace decay lamda={lamda!r}: expected a number in [0, 1]")
        self.defaults["gamma"] = gamma
        self.defaults["lamda"] = lamda
        for group in self.param_groups:
            group.setdefault("gamma", gamma)
            group.setdefault("lamda", lamda)
        self._init_last_step_report()

    def step(self, delta: float, reset: bool = False) -> None:  # type: ignore[override]
        """
        Accumulate ``p.grad`` into the traces, then apply the inner rule to ``−δz``.

        :param delta: the scalar error δ multiplying the traces
        :param reset: zero the traces after the update
        """
        delta = float(delta)
        traces: list[tuple[Tensor, Tensor]] = []
        with torch.no_grad():
            for i, group in enumerate(self.param_groups):
                decay = group["gamma"] * group["lamda"]
                norm = 0.0
                for p in group["params"]:
                    z = self.state[p].get(TRACE_KEY)
                    if z is None:
                        z = torch.zeros_like(p, memory_format=torch.preserve_format)
                    z.mul_(decay)
                    if p.grad is not None:
                        z.add_(p.grad)
                    norm += float(z.abs().sum())
                    p.grad = z * (-delta)
                    traces.append((p, z))
                self.last_trace_norm[i] = norm
        if not (math.isfinite(delta) and all(math.isfinite(n) for n in self.last_trace_norm)):
            self.last_step_scale = [math.nan] * len(self.param_groups)
        else:
            super().step()  # type: ignore[misc]
        # store the traces after the inner step: torch optimizers initialize their state when it is empty
        for p, z in traces:
            self.state[p][TRACE_KEY] = z.zero_() if reset else z

    @torch.no_grad()
    def reset_traces(self) -> None:
        """Set every eligibility trace to zero."""
        for group in self.param_groups:
            for p in group["params"]:
                if TRACE_KEY in self.state[p]:
                    self.state[p][TRACE_KEY].zero_()


class TraceAdam(_EligibilityTraceMixin, torch.optim.Adam):  # type: ignore[misc]
    """
    Adam with accumulating eligibility traces: the "classic" optimizer of the paper's ablations.

    :param params: parameters or parameter groups
    :param lr: Adam step size (paper: 1e-5 for Q/SARSA, 1e-7 for AC, 3e-4 for TD)
    :param betas: Adam's (β₁, β₂) (paper: 0.9, 0.999)
    :param eps: Adam's ε (paper: 1e-4)
    :param gamma: discount factor γ used in the trace decay
    :param lamda: trace decay λ
    :param kappa: ignored (accepted so that all stream optimizers share one signature)
    """

    def __init__(
        self,
        params: Iterable[Tensor] | Iterable[dict[str, Any]],
        lr: float = 1e-5,
        betas: tuple[float, float] = (0.9, 0.999),
        eps: float = 1e-4,
        gamma: float = 0.99,
        lamda: float = 0.8,
        kappa: float | None = None,
    ) -> None:
        params = _drop_key(params, "kappa")
        torch.optim.Adam.__init__(self, params, lr=lr, betas=betas, eps=eps)
        self._init_trace_groups(gamma, lamda)


class TraceSGD(_EligibilityTraceMixin, torch.optim.SGD):  # type: ignore[misc]
    """
    Plain semi-gradient TD(λ) step ``w ← w + α δ z`` (SGD on ``−δz``), without the overshooting bound.

    :param params: parameters or parameter groups
    :param lr: step size α
    :param gamma: discount factor γ used in the trace decay
    :param lamda: trace decay λ
    :param kappa: ignored (accepted so that all stream optimizers share one signature)
    """

    def __init__(
        self,
        params: Iterable[Tensor] | Iterable[dict[str, Any]],
        lr: float = 1e-4,
        gamma: float = 0.99,
        lamda: float = 0.8,
        kappa: float | None = None,
    ) -> None:
        params = _drop_key(params, "kappa")
        torch.optim.SGD.__init__(self, params, lr=lr)
        self._init_trace_groups(gamma, lamda)


def _drop_key(params: Iterable[Tensor] | Iterable[dict[str, Any]], key: str) -> list[Any]:
    """Copy parameter groups without ``key`` (κ has no meaning for Adam / SGD)."""
    out: list[Any] = []
    for item in params:
        if isinstance(item, dict):
            out.append({k: v for k, v in item.items() if k != key})
        else:
            out.append(item)
    return out


class BacktrackingGD(_Traces, _LastStepReport, Optimizer):
    """
    Bounding the effective step size with backtracking (Algorithm 2 of the stream-x paper, the "idealized
    optimizer" that motivates ObGD), with accumulating eligibility traces.

    Per step: ``z ← γλz + ∇f``; then, starting from ``α = lr``, the counterfactual weights
    ``w′ = w + α δ z`` are tried and the error recomputed with them, ``δ₊ = δ(w′)``; while the effective step size
    ``ξ = (δ − δ₊) / δ`` exceeds ``xi_max`` (or ``δ₊`` is not finite), ``α ← β α``. The last ``w′`` is kept.
    Every parameter group takes the same factor ``α / lr`` (one error for all of them: Stream AC's critic δ
    bounds the actor's step as well). Each try costs the forward passes of one error evaluation, the expense the
    paper avoids with ObGD. The paper's loop has no bound; here at most ``max_backtracks`` reductions are tried,
    then the last (smallest) step is kept.

    Only the autograd learners run it: they pass ``error``, a function recomputing δ with the current weights
    (the target included); the fused backend does not implement it (``backend="auto"`` falls back to autograd).

    :param params: parameters or parameter groups (a ``kappa`` key is accepted and ignored)
    :param lr: starting step size α (``α_Init`` ∈ (0, 1])
    :param gamma: discount factor γ used in the trace decay
    :param lamda: trace decay λ
    :param xi_max: the largest effective step size accepted, ``ξ_max`` ∈ (0, 1] (paper's example: 0.05)
    :param beta: the backtracking factor β ∈ (0, 1)
    :param max_backtracks: the most reductions of α per step
    :param xi_min: also backtrack while ``ξ < xi_min`` (e.g. 0: reject a step that makes the error worse). ``None``
        (default): the paper's loop, which only bounds overshooting. With bootstrapped targets and traces a large
        step can leave ``δ₊`` of the sign of ``δ`` and larger (``ξ < 0``), which the paper's loop accepts
    :param kappa: ignored (ObGD's κ has no meaning here; accepted so that the stream policies can pass it)
    """

    #: ``step`` needs ``error``, δ recomputed with the current weights
    needs_error = True

    def __init__(
        self,
        params: Iterable[Tensor] | Iterable[dict[str, Any]],
        lr: float = 1.0,
        gamma: float = 0.99,
        lamda: float = 0.8,
        xi_max: float = 0.05,
        beta: float = 0.5,
        max_backtracks: int = 30,
        xi_min: float | None = None,
        kappa: float | None = None,
    ) -> None:
        _check_hyperparameters(lr, gamma, lamda, 1.0)
        if not 0.0 < xi_max <= 1.0:
            raise ValueError(f"Invalid xi_max={xi_max!r}: expected a number in (0, 1]")
        if not 0.0 < beta < 1.0:
            raise ValueError(f"Invalid beta={beta!r}: expected a number in (0, 1)")
        if isinstance(max_backtracks, bool) or not isinstance(max_backtracks, int) or max_backtracks < 0:
            raise ValueError(f"Invalid max_backtracks={max_backtracks!r}: expected an integer >= 0")
        defaults = dict(lr=lr, gamma=gamma, lamda=lamda)
        super().__init__(_drop_key(params, "kappa"), defaults)
        if xi_min is not None and not (math.isfinite(xi_min) and xi_min < xi_max):
            raise ValueError(f"Invalid xi_min={xi_min!r}: expected None or a number below xi_max={xi_max!r}")
        self.xi_max, self.beta, self.max_backtracks = float(xi_max), float(beta), max_backtracks
        self.xi_min = None if xi_min is None else float(xi_min)
        self._init_last_step_report()

    def _overshoots(self, delta: float, delta_after: float) -> bool:
        """
        Whether the effective step size ``ξ = (δ − δ₊)/δ`` exceeds ``ξ_max`` (or is below ``xi_min``; a non-finite
        ``δ₊`` counts).
        """
        if not math.isfinite(delta_after):
            return True
        xi = (delta - delta_after) / delta
        return xi > self.xi_max or (self.xi_min is not None and xi < self.xi_min)

    @torch.no_grad()
    def step(  # type: ignore[override]
        self, delta: float, reset: bool = False, error: Callable[[], float] | None = None
    ) -> None:
        """
        Accumulate ``p.grad`` into the traces and take the backtracked step.

        :param delta: the error δ with the current weights
        :param reset: zero the traces after the update
        :param error: δ recomputed with the weights as they are when it is called
        :raises ValueError: without ``error``
        """
        if error is None:
            raise ValueError("BacktrackingGD.step needs error=, a function recomputing δ with the current weights")
        delta = float(delta)
        params, traces, rates = [], [], []
        for i, group in enumerate(self.param_groups):
            group_params, group_traces, self.last_trace_norm[i] = self._accumulate_traces(group)
            params += group_params
            traces += group_traces
            rates += [group["lr"]] * len(group_params)
        starts = [p.detach().clone() for p in params]
        factor, xi = 1.0, 0.0
        if delta != 0.0 and math.isfinite(delta):
            for tries in range(self.max_backtracks + 1):
                for p, w, z, lr in zip(params, starts, traces, rates, strict=True):
                    torch.add(w, z, alpha=lr * factor * delta, out=p)
                delta_after = float(error())
                xi = (delta - delta_after) / delta if math.isfinite(delta_after) else math.inf
                if tries == self.max_backtracks or not self._overshoots(delta, delta_after):
                    break
                factor *= self.beta
        self.last_step_scale = [factor] * len(self.param_groups)
        #: the effective step size ξ of the step taken (0 when δ = 0)
        self.last_effective_step_size = xi
        if reset:
            torch._foreach_zero_(traces)


#: Names accepted by the ``optimizer`` argument of the stream algorithms.
STREAM_OPTIMIZERS: dict[str, type[Optimizer]] = {
    "ObGD": ObGD,
    "AdaptiveObGD": AdaptiveObGD,
    "Adam": TraceAdam,
    "SGD": TraceSGD,
    "Backtracking": BacktrackingGD,
}


def get_stream_optimizer_class(name: str | type[Optimizer]) -> type[Optimizer]:
    """Resolve an optimizer name (see :data:`STREAM_OPTIMIZERS`) or pass a class through."""
    if isinstance(name, type):
        if not hasattr(name, "reset_traces"):
            raise TypeError(
                f"Optimizer class {name.__name__} has no reset_traces(): stream optimizers must implement "
                "step(delta, reset=False) and reset_traces() (see sb3_stream.common.optim)"
            )
        return name
    try:
        return STREAM_OPTIMIZERS[name]
    except KeyError:
        raise ValueError(
            f"Unknown optimizer {name!r}: expected one of {sorted(STREAM_OPTIMIZERS)} or a class"
        ) from None
