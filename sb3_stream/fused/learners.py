"""
Fused per-step learners: the :class:`~sb3_stream.common.learner.ACLearner` and
:class:`~sb3_stream.common.learner.ValueLearner` interfaces run by the numba kernels of
:mod:`sb3_stream.fused.kernels` (one kernel call per update: forward passes, δ, backward passes written
straight into the eligibility traces, and the ObGD / Adaptive ObGD steps of every network).

The kernels work in place on the torch parameters and on the traces kept in the optimizer state, so
``predict``, ``save`` and ``load`` see every update. They support the paper's networks (see
:mod:`sb3_stream.fused.network` for the accepted layers); the factories :func:`make_fused_ac_learner`
and :func:`make_fused_value_learner` return ``None`` with the reason for anything else, so that the
caller can fall back to the autograd learners. numba is imported lazily: without it the backend is
simply unavailable (:func:`fused_available`).

Differences from the autograd reference are rounding only (float32 sums in another order, float64 for
the scalar parts): the tests check ≤ 1e-5 on weights and traces after 1,000 updates.
"""

from __future__ import annotations

import importlib
import math
import operator
import time
from types import ModuleType
from typing import Any, ClassVar

import numpy as np
import torch
import torch.nn.functional as F
from gymnasium import spaces
from torch import nn

from sb3_stream.common.learner import ACLearner, ACUpdateInfo, ValueLearner, ValueUpdateInfo
from sb3_stream.common.optim import TRACE_KEY, AdaptiveObGD, ObGD
from sb3_stream.fused.network import (
    LINEAR,
    Layer,
    Program,
    UnsupportedNetwork,
    check_tensor,
    leaf_modules,
    network_parameters,
    parse_layers,
)

__all__ = [
    "FusedACLearner",
    "FusedValueLearner",
    "UnsupportedNetwork",
    "compile_seconds",
    "fused_available",
    "fused_unavailable_reason",
    "load_kernels",
    "make_fused_ac_learner",
    "make_fused_value_learner",
    "warmup",
]

#: absolute and relative tolerance of the construction-time check of the fused forward pass
VERIFY_TOLERANCE = 1e-5

_F32 = np.dtype(np.float32)
_F64 = np.dtype(np.float64)
_VERSION = operator.attrgetter("_version")


def _max_abs(params: list[torch.Tensor]) -> float:
    """``max |w|`` over ``params`` (NaN / Inf when a weight is not finite)."""
    with torch.no_grad():
        return max((float(p.detach().abs().max()) for p in params if p.numel()), default=0.0)


class _WeightBounds:
    """
    The upper bounds of ``max |w|`` that the update kernels check before writing (``info[I_WMAX_*]``): exact
    when (re)computed, raised by every update by its largest possible weight change, recomputed when torch
    wrote a weight (version counters) and once before a step is refused for them.

    :param info: the learner's kernel info array
    :param groups: ``(info index, weights)`` per network
    """

    def __init__(self, info: np.ndarray, groups: list[tuple[int, list[torch.Tensor]]]) -> None:
        self.info = info
        self.groups = groups
        self.version = -1
        self.exact = False
        self.reset()

    def _version(self) -> int:
        return sum(sum(map(_VERSION, weights)) for _, weights in self.groups)

    def reset(self) -> None:
        """Recompute the bounds exactly."""
        for index, weights in self.groups:
            self.info[index] = _max_abs(weights)
        self.version = self._version()
        self.exact = True

    def check_external_writes(self) -> None:
        """Recompute the bounds if torch wrote a weight since they were computed."""
        if self._version() != self.version:
            self.reset()


_KERNELS: ModuleType | None = None
_KERNEL_ERROR: str | None = None
_COMPILE_SECONDS = 0.0


def load_kernels() -> ModuleType:
    """
    Import numba and the kernels (compiled, or loaded from numba's on-disk cache, on first use).

    :return: the :mod:`sb3_stream.fused.kernels` module
    :raises UnsupportedNetwork: when numba is missing or the kernels cannot be compiled
    """
    global _KERNELS, _KERNEL_ERROR, _COMPILE_SECONDS
    if _KERNELS is not None:
        return _KERNELS
    if _KERNEL_ERROR is not None:
        raise UnsupportedNetwork(_KERNEL_ERROR)
    try:
        importlib.import_module("numba")
    except ImportError as err:
        _KERNEL_ERROR = f"numba is not installed ({err}); install it (pip install numba) for the fused backend"
        raise UnsupportedNetwork(_KERNEL_ERROR) from None
    start = time.perf_counter()
    try:
        _KERNELS = importlib.import_module("sb3_stream.fused.kernels")
    except Exception as err:  # a numba / LLVM failure must not break the package: fall back to autograd
        _KERNEL_ERROR = f"the numba kernels failed to compile: {type(err).__name__}: {err}"
        raise UnsupportedNetwork(_KERNEL_ERROR) from None
    _COMPILE_SECONDS = time.perf_counter() - start
    return _KERNELS


def fused_available() -> bool:
    """Whether the fused backend can run here (numba importable and the kernels compiled / loaded)."""
    try:
        load_kernels()
    except UnsupportedNetwork:
        return False
    return True


def fused_unavailable_reason() -> str | None:
    """Why :func:`fused_available` is False (``None`` when it is available)."""
    return None if fused_available() else _KERNEL_ERROR


def warmup() -> float:
    """
    Compile the kernels (or load them from numba's cache) now rather than at the first learner.

    :return: the seconds it took in this process (0 when they were already loaded)
    :raises UnsupportedNetwork: when numba is missing or the kernels cannot be compiled
    """
    loaded_before = _KERNELS is not None
    load_kernels()
    return 0.0 if loaded_before else _COMPILE_SECONDS


def compile_seconds() -> float:
    """Seconds this process spent compiling the kernels or loading them from numba's cache (0 before use)."""
    return _COMPILE_SECONDS


# ---------------------------------------------------------------------------------------------------------------
# Shared helpers
# ---------------------------------------------------------------------------------------------------------------
def _as_input(obs: np.ndarray, size: int) -> np.ndarray:
    """A C-contiguous float32 1-D view (or copy) of an observation of ``size`` numbers."""
    if obs.dtype is not _F32 or not obs.flags.c_contiguous:
        obs = np.ascontiguousarray(obs, dtype=np.float32)
    flat = obs.reshape(-1)
    if flat.shape[0] != size:
        raise ValueError(f"Expected an observation of {size} numbers, got shape {np.shape(obs)}")
    return flat


def _optimizer_kind(optimizer: torch.optim.Optimizer) -> bool:
    """``True`` for Adaptive ObGD, ``False`` for ObGD; anything else is unsupported."""
    if type(optimizer) is ObGD:
        return False
    if type(optimizer) is AdaptiveObGD:
        return True
    raise UnsupportedNetwork(
        f"optimizer {type(optimizer).__name__} is not supported (the fused backend implements ObGD and AdaptiveObGD)"
    )


def _find_group(optimizer: torch.optim.Optimizer, params: list[torch.Tensor], what: str) -> int:
    """Index of the one parameter group holding all of ``params``."""
    index: int | None = None
    for p in params:
        found = [i for i, g in enumerate(optimizer.param_groups) if any(q is p for q in g["params"])]
        if len(found) != 1:
            raise UnsupportedNetwork(f"a parameter of the {what} is not in the optimizer")
        if index is None:
            index = found[0]
        elif found[0] != index:
            raise UnsupportedNetwork(f"the {what}'s parameters are split over several optimizer groups")
    if index is None:
        raise UnsupportedNetwork(f"the {what} has no parameters")
    return index


def _extra_params(optimizer: torch.optim.Optimizer, group: int, params: list[torch.Tensor]) -> list[torch.Tensor]:
    """Parameters of ``group`` outside ``params`` (they get no gradient: ObGD only decays their traces)."""
    ids = {id(p) for p in params}
    return [p for p in optimizer.param_groups[group]["params"] if id(p) not in ids]


def _check_params(params: list[torch.Tensor], what: str) -> None:
    seen: set[int] = set()
    for p in params:
        check_tensor(p, f"a parameter of the {what}")
        if not p.requires_grad:
            raise UnsupportedNetwork(f"a parameter of the {what} does not require grad")
        if id(p) in seen:
            raise UnsupportedNetwork(f"the {what} uses a parameter twice")
        seen.add(id(p))


def _group_hparams(group: dict[str, Any], adaptive: bool) -> None:
    for key in ("lr", "gamma", "lamda", "kappa") + (("beta2", "eps", "bias_correction") if adaptive else ()):
        if key not in group:
            raise UnsupportedNetwork(f"optimizer parameter group has no {key!r}")


def _bind_state(program: Program, optimizer: torch.optim.Optimizer, adaptive: bool) -> None:
    """
    Point ``program`` at the optimizer state of its parameters, creating zero traces (and Adaptive ObGD
    moments and step counters) where absent, exactly as the optimizers do on their first step.
    """
    traces, moments, steps = [], [], []
    for p in program.params:
        state = optimizer.state[p]
        if TRACE_KEY not in state:
            state[TRACE_KEY] = torch.zeros_like(p, memory_format=torch.preserve_format)
        traces.append(state[TRACE_KEY])
        if adaptive:
            if "second_moment" not in state:
                state["second_moment"] = torch.zeros_like(p, memory_format=torch.preserve_format)
            if "step" not in state:
                state["step"] = torch.zeros((), dtype=torch.float64)
            moments.append(state["second_moment"])
            steps.append(state["step"])
    program.bind(traces, moments if adaptive else None, steps if adaptive else None)


def _record_step(optimizer: torch.optim.Optimizer, group: int, scale: float, norm: float) -> None:
    """Mirror the optimizers' ``last_step_scale`` / ``last_trace_norm`` of ``group`` (when they have them)."""
    scales = getattr(optimizer, "last_step_scale", None)
    norms = getattr(optimizer, "last_trace_norm", None)
    if scales is not None and norms is not None and group < len(scales) and group < len(norms):
        scales[group] = scale
        norms[group] = norm


def _observation_shape(module: nn.Module) -> tuple[int, ...] | None:
    """The observation shape declared by ``module`` or one of its submodules (SB3 policies / extractors)."""
    for m in module.modules():
        space = getattr(m, "observation_space", None) or getattr(m, "_observation_space", None)
        if isinstance(space, spaces.Box):
            return tuple(int(s) for s in space.shape)
    return None


def _infer_conv_input(leaves: list[nn.Module]) -> tuple[int, ...] | None:
    """
    The input shape of a network starting with convolutions, assuming square maps, from the size of the
    first linear layer after them (e.g. MinAtar: 1024 = 16 · 8 · 8 → input (C, 10, 10)).
    """
    convs: list[nn.Conv2d] = []
    for m in leaves:
        if isinstance(m, nn.Conv2d):
            convs.append(m)
        elif isinstance(m, nn.Linear):
            if not convs:
                return None
            side_sq = m.in_features / convs[-1].out_channels
            side = round(math.sqrt(side_sq))
            if side * side != side_sq:
                return None
            for conv in reversed(convs):
                k = conv.kernel_size[0]
                s = conv.stride[0]
                side = (side - 1) * s + k
            return (convs[0].in_channels, side, side)
    return None


def _input_shape(network: nn.Module, leaves: list[nn.Module], obs_shape: tuple[int, ...] | None) -> tuple[int, ...]:
    if obs_shape is not None:
        return tuple(int(s) for s in obs_shape)
    shape = _observation_shape(network)
    if shape is not None:
        return shape
    for m in leaves:
        if isinstance(m, nn.Linear):
            return (m.in_features,)
        if isinstance(m, nn.Conv2d):
            inferred = _infer_conv_input(leaves)
            if inferred is None:
                break
            return inferred
    raise UnsupportedNetwork("cannot infer the observation shape of the network: pass obs_shape")


def _close(fused: np.ndarray, reference: torch.Tensor) -> bool:
    ref = reference.detach().cpu().double().numpy().reshape(-1)
    got = np.asarray(fused, dtype=np.float64).reshape(-1)
    return ref.shape == got.shape and bool(np.allclose(got, ref, rtol=VERIFY_TOLERANCE, atol=VERIFY_TOLERANCE))


def _verify_inputs(shape: tuple[int, ...], seed: int = 12345) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [rng.standard_normal((1, *shape)).astype(np.float32) for _ in range(2)]


# ---------------------------------------------------------------------------------------------------------------
# Actor-critic
# ---------------------------------------------------------------------------------------------------------------
class FusedACLearner(ACLearner):
    """
    Stream AC(λ) updates by one numba kernel call per step: ``v̂(S)``, ``v̂(S′)``, δ, the actor's
    log-probability and entropy gradients, both backward passes fused with ``z ← γλz + ∇`` and the L1
    norms, and both ObGD (or Adaptive ObGD) steps; nothing is written when δ or a bound is not finite.

    The actor is ``leaf_modules(policy.pi_features_extractor) + leaf_modules(policy.mlp_extractor.policy_net)``
    with the head ``policy.action_net`` (Gaussian mean, or softmax logits for a Discrete action space) and,
    for a Box action space, ``policy.std_net`` (``σ = softplus(std_net(h))``, torch's threshold 20); the
    critic is ``leaf_modules(policy.vf_features_extractor) + leaf_modules(policy.mlp_extractor.value_net)``
    then ``policy.value_net``. Each network must be one parameter group of ``optimizer`` (extra parameters
    of a group get no gradient, as with autograd); hyperparameters (``lr``, ``gamma``, ``lamda``, ``kappa``,
    and ``beta2``, ``eps``, ``bias_correction`` for Adaptive ObGD) are read from the groups at every update,
    unless the algorithm sets :attr:`fixed_hyperparameters` (nothing can change them then).

    The actor's forward pass of one observation is kept in the kernels' workspace: :meth:`act` leaves it for
    :meth:`update` on the *same observation array*, and :meth:`update` computes it for ``next_act_obs`` with
    the new weights in the same kernel call, so that the next :meth:`act` only samples. A kept pass is used
    only while torch's version counters of the actor parameters are unchanged (``load_state_dict`` and other
    in-place torch writes change them); call :meth:`clear_cache` after writing the weights in another way.
    ``trace_norm`` is the sum of the groups' norms used in the bound (``‖z‖₁``,
    or ``‖u‖₁`` for Adaptive ObGD), as the optimizers report in ``last_trace_norm``.

    :param policy: an SB3 ``ActorCriticPolicy`` with separate actor and critic networks (``StreamACPolicy``)
    :param optimizer: its :class:`~sb3_stream.common.optim.ObGD` or
        :class:`~sb3_stream.common.optim.AdaptiveObGD` (one group per network)
    :param gamma: discount factor γ of the TD error
    :param entropy_coef: entropy coefficient τ
    :param verify: compare the fused forward passes with the torch modules at construction
    :raises UnsupportedNetwork: with the reason, when the policy, optimizer or tensors are not supported
    """

    backend: ClassVar[str] = "fused"
    accumulates_statistics: ClassVar[bool] = True

    def __init__(
        self,
        policy: nn.Module,
        optimizer: torch.optim.Optimizer,
        gamma: float,
        entropy_coef: float,
        verify: bool = True,
    ) -> None:
        loaded_before = _KERNELS is not None
        self._k = load_kernels()
        #: seconds spent compiling / loading the kernels because of this learner (0 if already loaded)
        self.compile_seconds = 0.0 if loaded_before else _COMPILE_SECONDS
        self.policy = policy
        self.optimizer = optimizer
        self.gamma = float(gamma)
        self.entropy_coef = float(entropy_coef)
        self._adaptive = _optimizer_kind(optimizer)
        action_space = getattr(policy, "action_space", None)
        if isinstance(action_space, spaces.Box):
            if len(action_space.shape) != 1:
                raise UnsupportedNetwork(f"Box action spaces must be 1-D, got shape {action_space.shape}")
            self._dist = self._k.GAUSSIAN
            self._action_dim = int(action_space.shape[0])
        elif isinstance(action_space, spaces.Discrete):
            self._dist = self._k.SOFTMAX
            self._action_dim = int(action_space.n)
        else:
            raise UnsupportedNetwork(f"action space {action_space} is not supported (Box or Discrete)")
        obs_space = getattr(policy, "observation_space", None)
        if not isinstance(obs_space, spaces.Box):
            raise UnsupportedNetwork(f"observation space {obs_space} is not supported (Box)")
        self._obs_shape = tuple(int(s) for s in obs_space.shape)
        self._in_size = int(np.prod(self._obs_shape))
        pol: Any = policy  # an SB3 ActorCriticPolicy: its modules are read by name
        try:
            actor_leaves = leaf_modules(pol.pi_features_extractor) + leaf_modules(pol.mlp_extractor.policy_net)
            critic_leaves = leaf_modules(pol.vf_features_extractor) + leaf_modules(pol.mlp_extractor.value_net)
            heads_modules = [pol.action_net] + ([pol.std_net] if self._dist == self._k.GAUSSIAN else [])
            value_head = pol.value_net
        except AttributeError as err:
            raise UnsupportedNetwork(f"the policy lacks an actor-critic module: {err}") from None
        if pol.pi_features_extractor is pol.vf_features_extractor and any(
            True for _ in pol.pi_features_extractor.parameters()
        ):
            raise UnsupportedNetwork("actor and critic share their features extractor")
        trunk_a, feat_shape = parse_layers(actor_leaves, self._obs_shape)
        heads, _ = self._parse_heads(heads_modules, feat_shape)
        trunk_c, value_shape = parse_layers([*critic_leaves, value_head], self._obs_shape)
        if value_shape != (1,):
            raise UnsupportedNetwork(f"the critic outputs shape {value_shape}, expected (1,)")
        params_a = network_parameters(trunk_a + heads)
        params_c = network_parameters(trunk_c)
        _check_params(params_a, "actor")
        _check_params(params_c, "critic")
        if {id(p) for p in params_a} & {id(p) for p in params_c}:
            raise UnsupportedNetwork("actor and critic share parameters")
        self._group_a = _find_group(optimizer, params_a, "actor")
        self._group_c = _find_group(optimizer, params_c, "critic")
        if self._group_a == self._group_c:
            raise UnsupportedNetwork("actor and critic are in the same optimizer group (one bound per network needed)")
        for g in (self._group_a, self._group_c):
            _group_hparams(optimizer.param_groups[g], self._adaptive)
        extra_a = _extra_params(optimizer, self._group_a, params_a)
        extra_c = _extra_params(optimizer, self._group_c, params_c)
        _check_params(extra_a + extra_c, "optimizer groups")
        self._actor = Program.build(trunk_a, heads, extra_a, self._in_size)
        self._critic = Program.build(trunk_c, [], extra_c, self._in_size)
        self._bind()
        k = self._k
        # update() unpacks the first six info fields in this order
        assert tuple(range(6)) == (k.I_DELTA, k.I_ENTROPY, k.I_SCALE_A, k.I_SCALE_C, k.I_BNORM_A, k.I_BNORM_C)
        self._info = np.zeros(k.INFO, dtype=np.float64)
        self._weight_bounds = _WeightBounds(
            self._info, [(k.I_WMAX_A, params_a + extra_a), (k.I_WMAX_C, params_c + extra_c)]
        )
        self._stats = np.zeros(k.AC_STATS, dtype=np.float64)
        self._hp = np.zeros(k.AC_HP, dtype=np.float64)
        self._hp[k.HP_GAMMA] = self.gamma
        self._hp[k.HP_TAU] = self.entropy_coef
        self._hp_key: tuple[Any, ...] | None = None
        self._gaussian = self._dist == k.GAUSSIAN
        #: the sampled action (Gaussian), one standard draw per entry
        self._action = np.zeros(self._action_dim if self._gaussian else 1, dtype=np.float32)
        self._no_action = np.zeros(1, dtype=np.float32)
        self._no_input = np.zeros(0, dtype=np.float32)
        self._no_env_action = np.zeros((1, 0), dtype=np.float32)
        self._no_draws = np.zeros(0, dtype=np.float64)
        #: the last action returned by act (known to be a valid float32 vector)
        self._last_action: np.ndarray | None = None
        #: the clipping bounds of act_clipped, as given and as kernel inputs
        self._low_src: np.ndarray | None = None
        self._high_src: np.ndarray | None = None
        self._low = self._high = self._no_input
        self._n_draws = self._action.shape[0]
        self._actor_params = params_a
        #: the observation whose actor forward pass is in the kernels' slot 0, and the actor's torch version
        #: counters when it was computed
        self._act_obs: np.ndarray | None = None
        self._version = -1
        #: the observation of the last act() call, when it used or computed the kept forward pass
        self._checked_obs: np.ndarray | None = None
        self._input_obs: np.ndarray | None = None
        self._input_x = self._no_input
        if verify:
            self._verify()

    @staticmethod
    def _parse_heads(modules: list[nn.Module], feat_shape: tuple[int, ...]) -> tuple[list[Layer], int]:
        heads: list[Layer] = []
        for m in modules:
            if not isinstance(m, nn.Linear):
                raise UnsupportedNetwork(f"the action head {type(m).__name__} is not an nn.Linear")
            layers, _ = parse_layers([m], feat_shape)
            assert layers[0].kind == LINEAR
            heads.append(layers[0])
        return heads, sum(h.n_out for h in heads)

    def _bind(self) -> None:
        self._state = self.optimizer.state
        _bind_state(self._actor, self.optimizer, self._adaptive)
        _bind_state(self._critic, self.optimizer, self._adaptive)
        self.clear_cache()

    def clear_cache(self) -> None:
        """Forget the kept actor forward pass."""
        self._act_obs = self._checked_obs = None

    def _verify(self) -> None:
        """Compare the fused forward passes with torch's on random observations."""
        k = self._k
        policy: Any = self.policy
        n_out = self._actor.out_size
        out_a = np.zeros(n_out, dtype=np.float32)
        out_c = np.zeros(1, dtype=np.float32)
        for obs in _verify_inputs(self._obs_shape):
            x = obs.reshape(-1)
            k.net_forward(self._actor.net, 1, x, out_a)
            k.net_forward(self._critic.net, 1, x, out_c)
            with torch.no_grad():
                obs_t = torch.as_tensor(obs)
                try:
                    # the networks after the observation normalization stage (the kernels' inputs)
                    latent = policy.mlp_extractor.forward_actor(policy.pi_features_extractor(obs_t))
                    values = policy.critic_value(obs_t)
                except Exception as err:  # an unusual policy: let the caller fall back to autograd
                    raise UnsupportedNetwork(f"the policy's torch forward pass failed: {err}") from None
                if self._dist == k.GAUSSIAN:
                    d = self._action_dim
                    mean = policy.action_net(latent)
                    std = F.softplus(policy.std_net(latent))
                    fused_std = F.softplus(torch.from_numpy(out_a[d:].copy()))
                    ok = _close(out_a[:d], mean) and _close(fused_std.numpy(), std)
                else:
                    ok = _close(out_a, policy.action_net(latent))
                if not ok:
                    raise UnsupportedNetwork("the fused actor differs from the policy's torch actor (module order?)")
                if not _close(out_c, values):
                    raise UnsupportedNetwork("the fused critic differs from the policy's torch critic")
                self._verify_distribution(obs_t, out_a)

    def _verify_distribution(self, obs_t: torch.Tensor, out_a: np.ndarray) -> None:
        """Check the policy's own action distribution against the fused heads (when it exposes one)."""
        try:
            dist = self.policy.actor_distribution(obs_t).distribution  # type: ignore[operator]
        except Exception:  # not every policy implements it; the heads were checked above
            return
        if self._dist == self._k.GAUSSIAN:
            d = self._action_dim
            mean, std = getattr(dist, "mean", None), getattr(dist, "stddev", None)
            if mean is None or std is None:
                return
            fused_std = F.softplus(torch.from_numpy(out_a[d:].copy())).numpy()
            ok = _close(out_a[:d], mean) and _close(fused_std, std)
        else:
            probs = getattr(dist, "probs", None)
            if probs is None:
                return
            ok = _close(torch.softmax(torch.from_numpy(out_a.copy()).double(), 0).numpy(), probs)
        if not ok:
            raise UnsupportedNetwork("the policy's action distribution differs from the fused heads")

    def _input(self, obs: np.ndarray) -> np.ndarray:
        """The flat float32 input of ``obs``, converted once per observation object."""
        if obs is self._input_obs:
            return self._input_x
        x = _as_input(obs, self._in_size)
        self._input_obs, self._input_x = obs, x
        return x

    def _actor_version(self) -> int:
        """Sum of torch's version counters of the actor parameters (it grows whenever torch writes one)."""
        return sum(map(_VERSION, self._actor_params))

    def _draws(self, noise: np.ndarray) -> np.ndarray:
        """``noise`` as the kernels take it: float64, 1-D, C-contiguous, with enough draws."""
        if type(noise) is not np.ndarray or noise.dtype is not _F64 or noise.ndim != 1 or not noise.flags.c_contiguous:
            noise = np.ascontiguousarray(noise, dtype=np.float64).reshape(-1)
        if noise.shape[0] < self._n_draws:
            raise ValueError(f"Expected {self._n_draws} standard draws, got shape {np.shape(noise)}")
        return noise

    def _sample(self, obs: np.ndarray, noise: np.ndarray, low: np.ndarray, high: np.ndarray, out: np.ndarray) -> int:
        """Sample into ``self._action`` (and ``out`` clipped), reusing the kept forward pass of ``obs`` if valid."""
        draws = self._draws(noise)
        if obs is self._act_obs and self._actor_version() == self._version:
            # the previous update left the forward pass of ``obs`` with the current weights in slot 0
            index = self._k.ac_sample(self._actor.net, draws, self._dist, self._action, low, high, out)
        else:
            index = self._k.ac_act(self._actor.net, self._input(obs), draws, self._dist, self._action, low, high, out)
            self._act_obs = obs
            self._version = self._actor_version()
        self._checked_obs = obs
        return int(index)

    def act(self, obs: np.ndarray, noise: np.ndarray) -> np.ndarray:
        no = self._no_input
        index = self._sample(obs, noise, no, no, self._no_env_action)
        if self._gaussian:
            self._last_action = action = self._action.copy()
            return action
        return np.array(index, dtype=np.int64)

    def _bounds(self, low: np.ndarray, high: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The clipping bounds as kernel inputs (converted once per pair of bound arrays)."""
        if low is not self._low_src or high is not self._high_src:
            self._low, self._high = _as_input(low, self._action_dim), _as_input(high, self._action_dim)
            self._low_src, self._high_src = low, high
        return self._low, self._high

    def act_clipped(
        self, obs: np.ndarray, noise: np.ndarray, low: np.ndarray, high: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        if not self._gaussian:
            raise TypeError("act_clipped is for Gaussian (Box action space) policies")
        lo, hi = self._bounds(low, high)
        env_action = np.empty((1, self._action_dim), dtype=np.float32)
        self._sample(obs, noise, lo, hi, env_action)
        self._last_action = action = self._action.copy()
        return action, env_action

    def _hyperparameters(self) -> np.ndarray:
        """The kernel's hyperparameter array, refilled from the optimizer groups when one of them changed."""
        groups = self.optimizer.param_groups
        ga = groups[self._group_a]
        gc = groups[self._group_c]
        key: tuple[Any, ...] = (
            ga["lr"],
            ga["kappa"],
            ga["gamma"],
            ga["lamda"],
            gc["lr"],
            gc["kappa"],
            gc["gamma"],
            gc["lamda"],
        )
        if self._adaptive:
            key += (ga["beta2"], ga["eps"], ga["bias_correction"], gc["beta2"], gc["eps"], gc["bias_correction"])
        if key != self._hp_key:
            k, hp = self._k, self._hp
            for base, g in ((k.HP_A, ga), (k.HP_C, gc)):
                hp[base + k.HP_LR] = float(g["lr"])
                hp[base + k.HP_KAPPA] = float(g["kappa"])
                hp[base + k.HP_DECAY] = float(g["gamma"] * g["lamda"])
                if self._adaptive:
                    hp[base + k.HP_BETA2] = float(g["beta2"])
                    hp[base + k.HP_EPS] = float(g["eps"])
                    hp[base + k.HP_BC] = 1.0 if g["bias_correction"] else 0.0
            self._hp_key = key
        return self._hp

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
        no = self._no_input
        return self._update(
            obs, action, reward, next_obs, terminated, reset, next_act_obs, self._no_draws, no, no, self._no_env_action
        )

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
        draws = self._draws(noise)
        if low is None or high is None or not self._gaussian:
            lo = hi = self._no_input
            env_action = self._no_env_action
        else:
            lo, hi = self._bounds(low, high)
            env_action = np.empty((1, self._action_dim), dtype=np.float32)
        info = self._update(obs, action, reward, next_obs, terminated, reset, next_act_obs, draws, lo, hi, env_action)
        if self._act_obs is not next_act_obs:  # not updated (divergence)
            return info, None, None
        if self._gaussian:
            self._last_action = next_action = self._action.copy()
            return info, next_action, (env_action if env_action.shape[1] else next_action[None])
        next_index = np.array(int(self._info[self._k.I_INDEX]), dtype=np.int64)
        return info, next_index, next_index[None]

    def pop_statistics(self) -> tuple[int, tuple[float, ...]]:
        k, sums = self._k, self._stats.tolist()
        self._stats[:] = 0.0
        order = (k.S_ABS_DELTA, k.S_ENTROPY, k.S_SCALED_A, k.S_SCALE_A, k.S_SCALED_C, k.S_SCALE_C)
        return int(sums[k.S_COUNT]), tuple(sums[i] for i in order)

    def prepared(self, obs: np.ndarray, trusted: bool = False) -> bool:
        valid = obs is self._act_obs and (trusted or self._actor_version() == self._version)
        if valid:
            self._checked_obs = obs
        return valid

    def _update(
        self,
        obs: np.ndarray,
        action: np.ndarray,
        reward: float,
        next_obs: np.ndarray,
        terminated: bool,
        reset: bool,
        next_act_obs: np.ndarray | None,
        draws: np.ndarray,
        low: np.ndarray,
        high: np.ndarray,
        env_action: np.ndarray,
    ) -> ACUpdateInfo:
        k = self._k
        opt = self.optimizer
        if opt.state is not self._state:  # load_state_dict replaced the state tensors
            self._bind()
            self._weight_bounds.reset()
        elif not self.weights_unobserved:
            self._weight_bounds.check_external_writes()
        # reuse the actor forward pass of ``obs`` if act() or prepared() just checked it
        ready = 1 if obs is self._checked_obs and obs is self._act_obs else 0
        self._act_obs = self._checked_obs = None
        x = self._input(obs)
        x_next = x if terminated else self._input(next_obs)
        x_act = self._no_input if next_act_obs is None else self._input(next_act_obs)
        if self._gaussian:
            action_f = action if action is self._last_action else _as_input(np.asarray(action), self._action_dim)
            action_i = 0
        else:
            action_f = self._no_action
            action_i = int(action)
            if not 0 <= action_i < self._action_dim:
                raise ValueError(f"Invalid action {action!r} for {self._action_dim} actions")
        hp = self._hp if self.fixed_hyperparameters and self._hp_key is not None else self._hyperparameters()
        for _attempt in range(2):
            status = k.ac_update(
                self._actor.net, self._critic.net, x, x_next, x_act, draws, low, high, self._action, env_action,
                action_f, action_i, self._dist, float(reward), 1 if terminated else 0, 1 if reset else 0, ready,
                hp, self._info, self._stats,
            )  # fmt: skip
            if status != k.BAD_WEIGHTS or self._weight_bounds.exact:
                break
            self._weight_bounds.reset()  # the bound of max|w| may be loose: refuse the step only on the exact one
        self._weight_bounds.exact = self._weight_bounds.exact and status != k.OK
        delta, entropy, scale_a, scale_c, norm_a, norm_c = self._info.tolist()[:6]
        if status == k.BAD_DELTA:
            return tuple.__new__(ACUpdateInfo, (delta, entropy, math.nan, math.nan, math.nan))  # type: ignore[type-var]
        scales, norms = opt.last_step_scale, opt.last_trace_norm  # type: ignore[attr-defined]
        scales[self._group_a], norms[self._group_a] = scale_a, norm_a
        scales[self._group_c], norms[self._group_c] = scale_c, norm_c
        trace_norm = norm_a + norm_c
        if status != k.OK:
            if math.isfinite(trace_norm):
                trace_norm = math.inf  # a bound overflowed: report the divergence
        elif next_act_obs is not None:
            self._act_obs = next_act_obs  # its actor forward pass, with the new weights, is in slot 0
        return tuple.__new__(ACUpdateInfo, (delta, entropy, scale_a, scale_c, trace_norm))  # type: ignore[type-var]


# ---------------------------------------------------------------------------------------------------------------
# Value networks
# ---------------------------------------------------------------------------------------------------------------
class FusedValueLearner(ValueLearner):
    """
    Value-network updates (Stream Q(λ), SARSA(λ), TD(λ)) by one numba kernel call per step:
    ``δ = target − q̂(S, index)``, the backward pass fused with ``z ← γλz + ∇q̂(S, index)`` (the old trace
    dropped on ``cut_trace``) and the L1 norm, and the ObGD / Adaptive ObGD step; nothing is written when
    δ or the bound is not finite.

    The network is ``leaf_modules(network)`` (e.g. ``nn.Sequential(features_extractor, Linear, …)``); its
    parameters must be one group of ``optimizer``, whose hyperparameters are read at every update.
    :meth:`values` keeps the forward passes of its last two observations; :meth:`update` on one of those
    *same array objects* reuses it (only :meth:`update` changes the weights and drops them; call
    :meth:`clear_cache` after changing the weights otherwise).

    :param network: the value network ``S ↦ q̂(S, ·)``
    :param optimizer: its :class:`~sb3_stream.common.optim.ObGD` or
        :class:`~sb3_stream.common.optim.AdaptiveObGD`
    :param n_outputs: number of outputs (actions, or 1 for a state value)
    :param obs_shape: shape of one observation; default: the ``observation_space`` of the network or of
        its features extractor, else inferred from the first layers
    :param verify: compare the fused forward pass with ``network(obs)`` at construction
    :raises UnsupportedNetwork: with the reason, when the network, optimizer or tensors are not supported
    """

    backend: ClassVar[str] = "fused"

    def __init__(
        self,
        network: nn.Module,
        optimizer: torch.optim.Optimizer,
        n_outputs: int,
        obs_shape: tuple[int, ...] | None = None,
        verify: bool = True,
    ) -> None:
        loaded_before = _KERNELS is not None
        self._k = load_kernels()
        #: seconds spent compiling / loading the kernels because of this learner (0 if already loaded)
        self.compile_seconds = 0.0 if loaded_before else _COMPILE_SECONDS
        self.network = network
        self.optimizer = optimizer
        self.n_outputs = int(n_outputs)
        self._adaptive = _optimizer_kind(optimizer)
        leaves = leaf_modules(network)
        self._obs_shape = _input_shape(network, leaves, obs_shape)
        self._in_size = int(np.prod(self._obs_shape))
        layers, out_shape = parse_layers(leaves, self._obs_shape)
        if out_shape != (self.n_outputs,):
            raise UnsupportedNetwork(f"the network outputs shape {out_shape}, expected ({self.n_outputs},)")
        params = network_parameters(layers)
        _check_params(params, "network")
        self._group = _find_group(optimizer, params, "network")
        _group_hparams(optimizer.param_groups[self._group], self._adaptive)
        extra = _extra_params(optimizer, self._group, params)
        _check_params(extra, "optimizer group")
        self._program = Program.build(layers, [], extra, self._in_size)
        self._info = np.zeros(self._k.INFO, dtype=np.float64)
        self._weight_bounds = _WeightBounds(self._info, [(self._k.I_WMAX_C, params + extra)])
        self._out = np.zeros(self.n_outputs, dtype=np.float32)
        self._slot_obs: list[np.ndarray | None] = [None, None]
        self._next_slot = 0
        self._bind()
        if verify:
            self._verify()

    def _bind(self) -> None:
        self._state = self.optimizer.state
        _bind_state(self._program, self.optimizer, self._adaptive)
        self.clear_cache()

    def clear_cache(self) -> None:
        """Forget the forward passes kept by :meth:`values`."""
        self._slot_obs = [None, None]

    def _verify(self) -> None:
        out = np.zeros(self.n_outputs, dtype=np.float32)
        for obs in _verify_inputs(self._obs_shape):
            self._k.net_forward(self._program.net, 0, obs.reshape(-1), out)
            try:
                with torch.no_grad():
                    reference = self.network(torch.as_tensor(obs))
            except Exception as err:  # an unusual network: let the caller fall back to autograd
                raise UnsupportedNetwork(f"the network's torch forward pass failed: {err}") from None
            if not _close(out, reference):
                raise UnsupportedNetwork("the fused network differs from the torch network (unsupported module order?)")
        self.clear_cache()

    def values(self, obs: np.ndarray) -> np.ndarray:
        slots = self._slot_obs
        if obs is slots[0]:
            return self._program.output(0).copy()
        if obs is slots[1]:
            return self._program.output(1).copy()
        slot = self._next_slot
        self._next_slot = 1 - slot
        self._k.net_forward(self._program.net, slot, _as_input(obs, self._in_size), self._out)
        slots[slot] = obs
        return self._out.copy()

    def update(self, obs: np.ndarray, index: int, target: float, cut_trace: bool, reset: bool) -> ValueUpdateInfo:
        k = self._k
        opt = self.optimizer
        if opt.state is not self._state:  # load_state_dict replaced the state tensors
            self._bind()
            self._weight_bounds.reset()
        elif not self.weights_unobserved:
            self._weight_bounds.check_external_writes()
        index = int(index)
        if not 0 <= index < self.n_outputs:
            raise IndexError(f"output index {index} out of range for {self.n_outputs} outputs")
        slots = self._slot_obs
        slot = 0 if obs is slots[0] else (1 if obs is slots[1] else -1)
        self._slot_obs = [None, None]
        x = _as_input(obs, self._in_size)
        g = opt.param_groups[self._group]
        if self._adaptive:
            beta2, eps, bc = float(g["beta2"]), float(g["eps"]), int(bool(g["bias_correction"]))
        else:
            beta2, eps, bc = 0.0, 0.0, 0
        for _attempt in range(2):
            status = k.value_update(
                self._program.net, x, slot, index, float(target), int(bool(cut_trace)), int(bool(reset)),
                float(g["lr"]), float(g["kappa"]), float(g["gamma"] * g["lamda"]), beta2, eps, bc, self._info,
            )  # fmt: skip
            if status != k.BAD_WEIGHTS or self._weight_bounds.exact:
                break
            self._weight_bounds.reset()  # the bound of max|w| may be loose: refuse the step only on the exact one
            slot = -1  # (the cached forward pass is still valid; recomputing it is simpler)
        self._weight_bounds.exact = self._weight_bounds.exact and status != k.OK
        info = self._info
        delta = float(info[k.I_DELTA])
        if status == k.BAD_DELTA:
            return ValueUpdateInfo(delta, math.nan, math.nan)
        scale = float(info[k.I_SCALE_C])
        norm = float(info[k.I_BNORM_C])
        _record_step(opt, self._group, scale, norm)
        if status != k.OK and math.isfinite(norm):
            norm = math.inf  # the bound overflowed: report the divergence
        return ValueUpdateInfo(delta, scale, norm)


# ---------------------------------------------------------------------------------------------------------------
# Factories
# ---------------------------------------------------------------------------------------------------------------
def make_fused_ac_learner(
    policy: nn.Module, optimizer: torch.optim.Optimizer, gamma: float, entropy_coef: float
) -> tuple[FusedACLearner | None, str]:
    """
    :return: ``(learner, message)``, or ``(None, reason)`` when the fused backend cannot run this policy
        (then use the autograd learner)
    """
    try:
        learner = FusedACLearner(policy, optimizer, gamma, entropy_coef)
    except UnsupportedNetwork as err:
        return None, str(err)
    return learner, _message(learner.compile_seconds)


def make_fused_value_learner(
    network: nn.Module, optimizer: torch.optim.Optimizer, n_outputs: int, obs_shape: tuple[int, ...] | None = None
) -> tuple[FusedValueLearner | None, str]:
    """
    :return: ``(learner, message)``, or ``(None, reason)`` when the fused backend cannot run this network
        (then use the autograd learner)
    """
    try:
        learner = FusedValueLearner(network, optimizer, n_outputs, obs_shape)
    except UnsupportedNetwork as err:
        return None, str(err)
    return learner, _message(learner.compile_seconds)


def _message(seconds: float) -> str:
    if seconds > 0.0:
        return f"numba kernels, compiled or loaded from cache in {seconds:.1f} s"
    return "numba kernels"
