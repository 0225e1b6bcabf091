"""
The autograd reference learners of the stream-x algorithms: :class:`AutogradACLearner` (Stream AC(λ)) and
:class:`AutogradValueLearner` (Stream Q(λ), SARSA(λ), TD(λ)). They run any network and any stream optimizer
with PyTorch autograd and the optimizer's ``step(delta, reset)``; a step whose result is not finite is undone
exactly (:class:`StepGuard`).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any, ClassVar, cast

import numpy as np
import torch
from gymnasium import spaces
from torch import nn

from sb3_stream.common.base import sign
from sb3_stream.common.learner import S_COUNT, ACLearner, ActionDraws, ACUpdateInfo, ValueLearner, ValueUpdateInfo
from sb3_stream.common.optim import StreamOptimizer
from sb3_stream.common.utils import DivergenceError

if TYPE_CHECKING:
    from sb3_stream.stream_ac.policies import StreamACPolicy


def all_finite(tensors: list[torch.Tensor]) -> bool:
    """
    Whether every entry of ``tensors`` is finite: one sum per tensor (NaN / Inf propagate; ~20× faster on the CPU
    than ``torch.isfinite(t).all()``). A sum overflows only with entries beyond ~1e34, a divergence too.
    """
    if not tensors:
        return True
    with torch.no_grad():
        return math.isfinite(float(torch.stack([t.detach().sum() for t in tensors]).double().sum()))


def _weights_version(params: Sequence[torch.Tensor]) -> int:
    """Sum of the parameters' in-place version counters: changes whenever torch modifies a weight."""
    return sum(p._version for p in params)


def _add_statistics(learner: ACLearner | ValueLearner, **values: float) -> None:
    """One successful update in ``learner.stats``: its count and the values of its statistics, by name."""
    stats, columns = learner.stats, learner.statistics
    stats[S_COUNT] += 1.0
    for name, value in values.items():
        stats[columns[name]] += value


def _not_finite_action(action: object) -> DivergenceError:
    return DivergenceError(
        f"the policy's action is not finite ({action!r}); the last update left weights whose outputs are NaN / Inf"
    )


class StepGuard:
    """
    Undo for one optimizer step whose result is not finite: :meth:`save` copies the weights, every tensor of the
    optimizer state (eligibility traces, second moments) of the optimizer's parameters and the learner's
    statistics sums; :meth:`finite` checks the weights and state after the step; :meth:`restore` puts the
    copies back exactly.

    :param optimizer: the stream optimizer
    :param stats: the learner's statistics sums (layout ``S_*``)
    """

    def __init__(self, optimizer: torch.optim.Optimizer, stats: np.ndarray) -> None:
        self.optimizer = optimizer
        self.params = [p for group in optimizer.param_groups for p in group["params"]]
        self.stats = stats
        #: the tensors copied by the last save (weights, then state tensors at ``_keys``) and their copies
        self._sources: list[torch.Tensor] = []
        self._copies: list[torch.Tensor] = []
        self._keys: list[tuple[torch.Tensor, str]] = []
        self._values: dict[tuple[int, str], Any] = {}
        self._stats = np.zeros_like(stats)
        self.saved = False

    def _tensors(self) -> tuple[list[torch.Tensor], list[tuple[torch.Tensor, str]]]:
        state = self.optimizer.state
        keys = [(p, key) for p in self.params for key, value in state[p].items() if torch.is_tensor(value)]
        return [*self.params, *(state[p][key] for p, key in keys)], keys

    @torch.no_grad()
    def save(self) -> None:
        """Copy the weights, the optimizer state and the statistics (into buffers kept from one step to the next)."""
        sources, keys = self._tensors()
        if len(sources) != len(self._sources) or any(a is not b for a, b in zip(sources, self._sources, strict=True)):
            self._copies = [torch.empty_like(t) for t in sources]
        self._sources, self._keys = sources, keys
        torch._foreach_copy_(self._copies, [t.detach() for t in sources])
        state = self.optimizer.state
        self._values = {
            (id(p), key): value for p in self.params for key, value in state[p].items() if not torch.is_tensor(value)
        }
        np.copyto(self._stats, self.stats)
        self.saved = True

    def finite(self) -> bool:
        """Whether the weights and the optimizer state are finite."""
        return all_finite(self._tensors()[0])

    @torch.no_grad()
    def restore(self) -> bool:
        """
        Put back the copies of the last :meth:`save` (once); ``False`` when there are none. The statistics are put
        back too unless they were popped since (their count is then 0 and the step already logged).
        """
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
        if self.stats[S_COUNT] > 0:
            np.copyto(self.stats, self._stats)
        self.saved = False
        return True


class AutogradACLearner(ACLearner):
    """
    The reference Stream AC(λ) update with PyTorch autograd; works for any ``StreamACPolicy`` (any features
    extractor, activation or architecture).

    After an update, the policy's distribution on ``next_act_obs`` with the new weights is computed to check that
    the outputs are finite (a step that makes them non-finite is undone); it is kept, and the next :meth:`act`
    on that same array samples from it while the weights are unchanged (torch's version counters).

    :param policy: the actor-critic policy; its ``optimizer`` is the stream optimizer (group 0 actor,
        group 1 critic)
    :param gamma: discount factor γ
    :param entropy_coef: entropy coefficient τ
    :param draws: the standard draws of the actions
    """

    backend: ClassVar[str] = "autograd"

    def __init__(self, policy: StreamACPolicy, gamma: float, entropy_coef: float, draws: ActionDraws) -> None:
        super().__init__(draws)
        self.policy = policy
        self.optimizer = cast(StreamOptimizer, policy.optimizer)
        self.gamma = gamma
        self.entropy_coef = entropy_coef
        self.continuous = isinstance(policy.action_space, spaces.Box)
        if isinstance(policy.action_space, spaces.Box):
            self._low = np.asarray(policy.action_space.low, dtype=np.float32)
            self._high = np.asarray(policy.action_space.high, dtype=np.float32)
        self.device = policy.device
        self._guard = StepGuard(policy.optimizer, self.stats)
        #: (observation, weights version, π(·|S)) from the last update's output check, reused by act()
        self._checked: tuple[np.ndarray, int, Any] | None = None

    def _tensor(self, obs: np.ndarray) -> torch.Tensor:
        return torch.as_tensor(obs, device=self.device)

    def _distribution(self, obs: np.ndarray) -> Any:
        """π(·|S) with the current weights: the one kept by the last update if still valid."""
        checked, self._checked = self._checked, None
        if checked is not None and checked[0] is obs and checked[1] == _weights_version(self._guard.params):
            return checked[2]
        try:
            return self.policy.actor_distribution(self._tensor(obs)).distribution
        except ValueError as error:  # torch's distribution check: the policy outputs are not finite
            raise _not_finite_action(error) from None

    @torch.no_grad()
    def act(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        dist, noise = self._distribution(obs), self.draws.peek()
        if self.continuous:
            action = (dist.mean[0] + dist.stddev[0] * torch.as_tensor(noise, dtype=dist.mean.dtype)).cpu().numpy()
            if not math.isfinite(float(action.sum())):
                raise _not_finite_action(action)
            self.draws.advance()
            return action, np.minimum(np.maximum(action, self._low), self._high)[None]
        cdf = dist.probs[0].cumsum(0)
        index = int(torch.searchsorted(cdf, torch.tensor([float(noise[0])], dtype=cdf.dtype), right=True))
        self.draws.advance()
        choice = np.array(min(index, cdf.numel() - 1), dtype=np.int64)
        return choice, choice[None]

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
        self._checked = None
        policy, S = self.policy, self._tensor(obs)
        with torch.no_grad():
            v_next = 0.0 if terminated else float(policy.critic_value(self._tensor(next_obs)))
        v = policy.critic_value(S).sum()  # v̂(S, w)
        delta = reward + self.gamma * v_next - float(v.detach())  # δ = R + γ v̂(S′) − v̂(S)
        try:
            dist = policy.actor_distribution(S)
        except ValueError:  # torch's distribution check: the policy outputs are not finite
            return ACUpdateInfo(math.nan, math.nan, math.nan, math.nan, math.nan)
        A = torch.as_tensor(action, device=self.device)[None]
        log_prob = dist.log_prob(A).sum()  # log π(A|S, θ)
        entropy = cast(torch.Tensor, dist.entropy()).sum()  # H(π(·|S, θ))
        entropy_value = float(entropy.detach())
        if not math.isfinite(float(log_prob.detach()) + entropy_value):
            return ACUpdateInfo(math.nan, entropy_value, math.nan, math.nan, math.nan)
        # One backward: the actor and critic share no parameters, so p.grad holds ∇_w v̂(S) for the
        # critic and ∇_θ(log π(A|S) + τ sign(δ) H) for the actor.
        self.policy.optimizer.zero_grad(set_to_none=True)
        (v + log_prob + self.entropy_coef * sign(delta) * entropy).backward()
        if not math.isfinite(delta):
            return ACUpdateInfo(delta, entropy_value, math.nan, math.nan, math.nan)
        # z ← γλz + ∇…; w ← w + α_eff δ z (ObGD with κ_π for θ, κ_v for w); z ← 0 at episode end
        self._guard.save()
        self.optimizer.step(delta, reset=reset)
        scales, norms = self.optimizer.last_step_scale, self.optimizer.last_trace_norm
        trace_norm = norms[0] + norms[1]
        if not (math.isfinite(trace_norm) and self._guard.finite() and self._outputs_finite(next_act_obs)):
            self._guard.restore()  # a non-finite weight, trace or output: nothing of this step remains
            return ACUpdateInfo(delta, entropy_value, math.nan, math.nan, math.inf)
        scale_a, scale_c = scales[0], scales[1]
        _add_statistics(
            self,
            abs_td_error=abs(delta),
            entropy=entropy_value,
            actor_scaled_fraction=float(scale_a < 1.0),
            actor_step_scale=scale_a,
            critic_scaled_fraction=float(scale_c < 1.0),
            critic_step_scale=scale_c,
        )
        return ACUpdateInfo(delta, entropy_value, scale_a, scale_c, trace_norm)

    def undo_last_update(self) -> bool:
        self._checked = None
        return self._guard.restore()

    def _outputs_finite(self, obs: np.ndarray) -> bool:
        """
        Whether v̂ and π(·|S) with the new weights are finite on the next observation acted on (the distribution
        is kept for the next :meth:`act` on that observation, while the weights stay as they are).
        """
        with torch.no_grad():
            x = self._tensor(obs)
            try:
                dist: Any = self.policy.actor_distribution(x).distribution
            except ValueError:  # torch's distribution check on non-finite parameters
                return False
            params = (dist.mean, dist.stddev) if self.continuous else (dist.probs,)
            if not all_finite([*params, self.policy.critic_value(x)]):
                return False
        self._checked = (obs, _weights_version(self._guard.params), dist)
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
        super().__init__()
        self.network = network
        self.optimizer = cast(StreamOptimizer, optimizer)
        parameter = next(network.parameters(), None)
        self.device = parameter.device if parameter is not None else torch.device("cpu")
        self._parameters = list(network.parameters())
        self._guard = StepGuard(optimizer, self.stats)
        # (observation array, weights version, output with its graph); the array is kept so that its id
        # stays unique while cached
        self._cache: list[tuple[np.ndarray, int, torch.Tensor]] = []

    def _forward(self, obs: np.ndarray) -> torch.Tensor:
        """``q̂(S, ·)`` with its autograd graph, shape ``(n,)``; reuses a cached graph for the same array."""
        version = _weights_version(self._parameters)
        for cached_obs, cached_version, output in self._cache:
            if cached_obs is obs and cached_version == version:
                return output
        with torch.enable_grad():
            output = self.network(torch.as_tensor(obs, dtype=torch.float32, device=self.device))[0]
        self._cache.append((obs, version, output))
        if len(self._cache) > self.CACHE_SIZE:
            self._cache.pop(0)
        return output

    def values(self, obs: np.ndarray) -> np.ndarray:
        return self._forward(obs).detach().cpu().numpy()

    def update(
        self,
        obs: np.ndarray,
        index: int,
        target: float,
        cut_trace: bool,
        reset: bool,
        error: Callable[[], float] | None = None,
    ) -> ValueUpdateInfo:
        q = self._forward(obs)[index]  # q̂(S, index; w)
        delta = float(target) - float(q.detach())  # δ = target − q̂(S, index)
        if not math.isfinite(delta):
            return ValueUpdateInfo(delta, math.nan, math.nan)
        optimizer = self.optimizer
        self._guard.save()
        if cut_trace:
            optimizer.reset_traces()
        cast(torch.optim.Optimizer, optimizer).zero_grad(set_to_none=True)
        q.backward()  # p.grad = ∇q̂(S, index)
        self._cache = []  # the graphs are freed by backward / stale after the step
        # z ← γλz + ∇q̂(S, index); w ← w + α_eff δ z; z ← 0 afterwards if reset
        if getattr(optimizer, "needs_error", False):  # Algorithm 2: δ again with each counterfactual weight
            if error is None:
                x = torch.as_tensor(obs, dtype=torch.float32, device=self.device)

                def error() -> float:  # (the target held fixed)
                    with torch.no_grad():
                        return float(target) - float(self.network(x)[0, index])

            optimizer.step(delta, reset=reset, error=error)  # type: ignore[call-arg]
        else:
            optimizer.step(delta, reset=reset)
        scale, trace_norm = optimizer.last_step_scale[0], optimizer.last_trace_norm[0]
        if not (math.isfinite(trace_norm) and self._guard.finite()):
            self._guard.restore()  # the result is not finite: nothing of this step remains
            return ValueUpdateInfo(delta, math.nan, math.inf)
        _add_statistics(self, abs_td_error=abs(delta), scaled_fraction=float(scale < 1.0), step_scale=scale)
        return ValueUpdateInfo(delta, scale, trace_norm)

    def undo_last_update(self) -> bool:
        self._cache = []
        return self._guard.restore()
