"""
Fused per-step learners: the :class:`~sb3_stream.common.learner.ACLearner` and
:class:`~sb3_stream.common.learner.ValueLearner` interfaces run by the numba kernels of
:mod:`sb3_stream.fused.kernels` (one kernel call per update: forward passes, δ, backward passes written
straight into the eligibility traces, and the ObGD / Adaptive ObGD steps of every network).

The kernels work in place on the torch parameters and on the traces kept in the optimizer state, so
``predict``, ``save`` and ``load`` see every update. They support the paper's networks (see
:mod:`sb3_stream.fused.network` for the accepted layers); the constructors raise
:class:`~sb3_stream.fused.network.UnsupportedNetwork` with the reason for anything else, so that
:mod:`sb3_stream.learners` can fall back to the autograd learners. numba is imported lazily: without it the
backend is simply unavailable (:func:`fused_available`).

Differences from the autograd reference are rounding only (float32 sums in another order, float64 for
the scalar parts): the tests check ≤ 1e-5 on weights and traces after 1,000 updates.
"""

from __future__ import annotations

import importlib
import math
import operator
import time
from collections.abc import Callable
from types import ModuleType
from typing import TYPE_CHECKING, Any, ClassVar, cast

import numpy as np
import torch
import torch.nn.functional as F
from gymnasium import spaces
from torch import nn

from sb3_stream.common.learner import ACLearner, ActionDraws, ACUpdateInfo, Learner, ValueLearner, ValueUpdateInfo
from sb3_stream.common.optim import StreamOptimizer
from sb3_stream.common.utils import DivergenceError
from sb3_stream.fused.blas import sgemm
from sb3_stream.fused.layout import (
    BAD_DELTA,
    BAD_WEIGHTS,
    GAUSSIAN,
    I_A,
    I_ACTION,
    I_C,
    I_DELTA,
    I_ENTROPY,
    INFO,
    LINEAR,
    N_BNORM,
    N_SCALE,
    N_WMAX,
    OK,
    SOFTMAX,
)
from sb3_stream.fused.network import (
    Layer,
    Program,
    UnsupportedNetwork,
    check_tensor,
    leaf_modules,
    network_parameters,
    optimizer_kind,
    parse_layers,
)

if TYPE_CHECKING:
    from sb3_stream.stream_ac.policies import StreamACPolicy

#: absolute and relative tolerance of the construction-time check of the fused forward pass
VERIFY_TOLERANCE = 1e-5

_F32 = np.dtype(np.float32)
_empty = np.empty
_VERSION = operator.attrgetter("_version")


# ---------------------------------------------------------------------------------------------------------------
# The kernels module (imported on first use)
# ---------------------------------------------------------------------------------------------------------------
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


def gemm() -> tuple[int, str]:
    """
    The BLAS ``sgemm`` the kernels call for the large convolutions: ``(address, provider)`` (see
    :mod:`sb3_stream.fused.blas`; ``(0, "none")``: their own loops).

    :raises UnsupportedNetwork: when the kernels cannot be loaded
    :raises GemmUnavailable: when ``SB3_STREAM_GEMM`` names a provider that is unavailable here
    """
    return sgemm(load_kernels().gemm_product)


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


def _max_abs(params: list[torch.Tensor]) -> float:
    """``max |w|`` over ``params`` (NaN / Inf when a weight is not finite)."""
    with torch.no_grad():
        return max((float(p.detach().abs().max()) for p in params if p.numel()), default=0.0)


def _versions(params: list[torch.Tensor]) -> int:
    """Sum of torch's version counters of ``params`` (it grows whenever torch writes one of them)."""
    return sum(map(_VERSION, params))


def _check_params(params: list[torch.Tensor], what: str) -> None:
    seen: set[int] = set()
    for p in params:
        check_tensor(p, f"a parameter of the {what}")
        if not p.requires_grad:
            raise UnsupportedNetwork(f"a parameter of the {what} does not require grad")
        if id(p) in seen:
            raise UnsupportedNetwork(f"the {what} uses a parameter twice")
        seen.add(id(p))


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


class _Network:
    """
    One network of a learner: its program, its optimizer group (extra parameters of the group get no gradient,
    as with autograd), the block of its step in the info array, and the upper bound of ``max |w|`` that the
    kernels check before writing (``info[at + N_WMAX]``).

    :param optimizer: the stream optimizer
    :param trunk: the layers applied one after the other
    :param heads: linear layers applied to the trunk output
    :param in_size: number of input features
    :param info: the learner's kernel info array
    :param at: the network's block in ``info`` (``I_A`` or ``I_C``)
    :param what: the network's name in error messages
    """

    def __init__(
        self,
        optimizer: torch.optim.Optimizer,
        trunk: list[Layer],
        heads: list[Layer],
        in_size: int,
        info: np.ndarray,
        at: int,
        what: str,
    ) -> None:
        params = network_parameters(trunk + heads)
        _check_params(params, what)
        self.optimizer = optimizer
        #: the optimizer's step statistics (``last_step_scale``, ``last_trace_norm``), which the learner fills
        self.stream_optimizer = cast(StreamOptimizer, optimizer)
        self.group = _find_group(optimizer, params, what)
        ids = {id(p) for p in params}
        extra = [p for p in optimizer.param_groups[self.group]["params"] if id(p) not in ids]
        _check_params(extra, f"{what}'s optimizer group")
        address, self.gemm = gemm()
        #: the BLAS provider of the large convolutions' products (:mod:`sb3_stream.fused.blas`)
        self.program = Program.build(trunk, heads, extra, in_size, optimizer_kind(optimizer), address)
        #: every parameter of the group: the network's, then the extra ones
        self.params = params + extra
        self.info, self.at = info, at
        #: torch's version counters of :attr:`params` at the last check (summed)
        self.version = -1
        try:
            self.set_hyperparameters()
        except KeyError as err:
            raise UnsupportedNetwork(f"the {what}'s optimizer parameter group has no {err}") from None

    def bind(self) -> None:
        """Point the program at the optimizer state; compute the weight bound exactly."""
        self.program.bind(self.optimizer.state)
        self.reset_bound()
        self.version = _versions(self.params)

    def reset_bound(self) -> None:
        """The bound of ``max |w|`` computed exactly."""
        self.info[self.at + N_WMAX] = _max_abs(self.params)

    def set_hyperparameters(self) -> None:
        """The program's hyperparameter block from the optimizer group (rewritten only when it changed)."""
        self.program.set_hyperparameters(self.optimizer.param_groups[self.group])

    def report(self, info: list[float]) -> tuple[float, float]:
        """
        The step's scale and bound norm from the info values ``info``, mirrored into the optimizer's
        ``last_step_scale`` / ``last_trace_norm`` of the group.
        """
        scale, norm = info[self.at + N_SCALE], info[self.at + N_BNORM]
        optimizer, group = self.stream_optimizer, self.group
        optimizer.last_step_scale[group], optimizer.last_trace_norm[group] = scale, norm
        return scale, norm


class _FusedLearner:
    """
    What both fused learners share: the kernels, the optimizer state they are bound to, and their networks with
    the bounds of ``max |w|``: exact when (re)computed, raised by every update by its largest possible weight
    change, recomputed when torch wrote a weight and once before a step is refused for them.
    """

    backend: ClassVar[str] = "fused"
    external_writes: bool  # (see Learner)

    def _load(self, optimizer: torch.optim.Optimizer) -> None:
        loaded_before = _KERNELS is not None
        self._k = load_kernels()
        #: seconds spent compiling / loading the kernels because of this learner (0 if already loaded)
        self.compile_seconds = 0.0 if loaded_before else _COMPILE_SECONDS
        self.optimizer = optimizer
        self._info = np.zeros(INFO, dtype=np.float64)
        self._networks: list[_Network] = []
        self._exact_bounds = False

    def _bind(self) -> None:
        self._state = self.optimizer.state
        for network in self._networks:
            network.bind()
        self._exact_bounds = True
        self._forget_forward_passes()

    def _forget_forward_passes(self) -> None:
        """Drop the forward passes kept for later calls (the weights changed)."""
        raise NotImplementedError

    def _sync(self) -> None:
        """
        Before an update: follow a replaced optimizer state (``load_state_dict``), torch's writes to the weights
        (one sum of version counters per network: the bounds are recomputed and the forward passes kept are
        dropped) and the group hyperparameters.
        """
        optimizer = self.optimizer
        if optimizer.state is not self._state:
            self._bind()
        groups = optimizer.param_groups
        written = False
        for network in self._networks:
            if self.external_writes:
                version = sum(map(_VERSION, network.params))
                if version != network.version:
                    network.version, written = version, True
            network.program.set_hyperparameters(groups[network.group])
        if written:
            self._reset_bounds()
            self._forget_forward_passes()

    def _reset_bounds(self) -> None:
        for network in self._networks:
            network.reset_bound()
        self._exact_bounds = True

    def _run(self, kernel: Any, args: tuple[Any, ...]) -> int:
        """Run an update kernel; a step refused on a loose bound of ``max |w|`` runs again with the exact bounds."""
        status: int = kernel(*args)
        if status == BAD_WEIGHTS and not self._exact_bounds:
            self._reset_bounds()
            status = kernel(*args)
        if status == OK:
            self._exact_bounds = False
        return status


def _verify_inputs(shape: tuple[int, ...], seed: int = 12345) -> list[np.ndarray]:
    """The random observations of the construction-time check of the fused forward passes."""
    rng = np.random.default_rng(seed)
    return [rng.standard_normal((1, *shape)).astype(np.float32) for _ in range(2)]


def _close(fused: np.ndarray, reference: torch.Tensor) -> bool:
    ref = reference.detach().cpu().double().numpy().reshape(-1)
    got = np.asarray(fused, dtype=np.float64).reshape(-1)
    return ref.shape == got.shape and bool(np.allclose(got, ref, rtol=VERIFY_TOLERANCE, atol=VERIFY_TOLERANCE))


# ---------------------------------------------------------------------------------------------------------------
# Actor-critic
# ---------------------------------------------------------------------------------------------------------------
class FusedACLearner(_FusedLearner, ACLearner):
    """
    Stream AC(λ) updates by one numba kernel call per step: ``v̂(S)``, ``v̂(S′)``, δ, the actor's
    log-probability and entropy gradients, both backward passes fused with ``z ← γλz + ∇`` and the L1
    norms, both ObGD (or Adaptive ObGD) steps, then the actor's forward pass of the next observation and the
    next action; nothing is written when δ or a bound is not finite.

    The actor is ``leaf_modules(policy.pi_features_extractor) + leaf_modules(policy.mlp_extractor.policy_net)``
    with the head ``policy.action_net`` (Gaussian mean, or softmax logits for a Discrete action space) and,
    for a Box action space, ``policy.std_net`` (``σ = softplus(std_net(h))``, torch's threshold 20); the
    critic is ``leaf_modules(policy.vf_features_extractor) + leaf_modules(policy.mlp_extractor.value_net)``
    then ``policy.value_net``. Each network must be one parameter group of ``policy.optimizer``; the group
    hyperparameters are read at every update.

    The actor's forward pass of one observation is kept in the kernels' workspace: :meth:`act` leaves it for
    :meth:`update_and_act` on the *same observation array*, which computes it for ``next_act_obs`` with the
    new weights and samples the next action from it, so that the next :meth:`act` only returns it. A kept pass
    is used only while torch's version counters of the actor parameters are unchanged (``load_state_dict``
    and other in-place torch writes change them). ``trace_norm`` is the sum of the groups' norms used in the
    bound (``‖z‖₁``, or ``‖u‖₁`` for Adaptive ObGD), as the optimizers report in ``last_trace_norm``.

    :param policy: a ``StreamACPolicy`` (separate actor and critic networks); its ``optimizer`` is an
        :class:`~sb3_stream.common.optim.ObGD` or :class:`~sb3_stream.common.optim.AdaptiveObGD` with one
        group per network
    :param gamma: discount factor γ of the TD error
    :param entropy_coef: entropy coefficient τ
    :param draws: the standard draws of the actions
    :param verify: compare the fused forward passes with the torch modules at construction
    :raises UnsupportedNetwork: with the reason, when the policy, optimizer or tensors are not supported
    """

    def __init__(
        self, policy: StreamACPolicy, gamma: float, entropy_coef: float, draws: ActionDraws, verify: bool = True
    ) -> None:
        ACLearner.__init__(self, draws)
        self._load(policy.optimizer)
        self.policy = policy
        self.gamma = float(gamma)
        self.entropy_coef = float(entropy_coef)
        self._parse_action_space(policy.action_space)
        obs_space = policy.observation_space
        if not isinstance(obs_space, spaces.Box):
            raise UnsupportedNetwork(f"observation space {obs_space} is not supported (Box)")
        self._obs_shape = tuple(int(s) for s in obs_space.shape)
        self._in_size = math.prod(self._obs_shape)
        trunk_a, heads, trunk_c = self._parse_networks(policy)
        self._actor = _Network(self.optimizer, trunk_a, heads, self._in_size, self._info, I_A, "actor")
        self._critic = _Network(self.optimizer, trunk_c, [], self._in_size, self._info, I_C, "critic")
        if {id(p) for p in self._actor.params} & {id(p) for p in self._critic.params}:
            raise UnsupportedNetwork("actor and critic share parameters")
        if self._actor.group == self._critic.group:
            raise UnsupportedNetwork("actor and critic are in the same optimizer group (one bound per network needed)")
        self._networks = [self._actor, self._critic]
        self._act_obs: np.ndarray | None = None
        self._prepared: tuple[np.ndarray, np.ndarray, int] | None = None
        self._last_action: np.ndarray | None = None
        self._input_obs: np.ndarray | None = None
        self._input_x = np.zeros(0, dtype=np.float32)
        self._bind()
        if verify:
            self._verify()

    def _parse_action_space(self, action_space: spaces.Space[Any]) -> None:
        """The distribution, the action size and the clipping bounds (empty for a softmax policy)."""
        if isinstance(action_space, spaces.Box):
            if len(action_space.shape) != 1:
                raise UnsupportedNetwork(f"Box action spaces must be 1-D, got shape {action_space.shape}")
            self._dist, self._action_dim = GAUSSIAN, int(action_space.shape[0])
            self._env_action_shape = (1, self._action_dim)
            self._low = _as_input(action_space.low, self._action_dim)
            self._high = _as_input(action_space.high, self._action_dim)
        elif isinstance(action_space, spaces.Discrete):
            self._dist, self._action_dim = SOFTMAX, int(action_space.n)
            self._low = self._high = np.zeros(0, dtype=np.float32)
        else:
            raise UnsupportedNetwork(f"action space {action_space} is not supported (Box or Discrete)")
        self._gaussian = self._dist == GAUSSIAN
        #: the action and environment action arrays of a softmax policy (unused by the kernels)
        self._no_action = np.zeros(1, dtype=np.float32)
        self._no_env_action = np.zeros((1, 0), dtype=np.float32)

    def _parse_networks(self, policy: StreamACPolicy) -> tuple[list[Layer], list[Layer], list[Layer]]:
        """The actor's trunk and heads and the critic's layers."""
        try:
            actor_leaves = leaf_modules(policy.pi_features_extractor) + leaf_modules(policy.mlp_extractor.policy_net)
            critic_leaves = leaf_modules(policy.vf_features_extractor) + leaf_modules(policy.mlp_extractor.value_net)
            head_modules = [policy.action_net] + ([policy.std_net] if self._gaussian else [])
            value_head = policy.value_net
        except AttributeError as err:
            raise UnsupportedNetwork(f"the policy lacks an actor-critic module: {err}") from None
        if policy.pi_features_extractor is policy.vf_features_extractor and any(
            True for _ in policy.pi_features_extractor.parameters()
        ):
            raise UnsupportedNetwork("actor and critic share their features extractor")
        trunk_a, feat_shape = parse_layers(actor_leaves, self._obs_shape)
        heads: list[Layer] = []
        for m in head_modules:
            if not isinstance(m, nn.Linear):
                raise UnsupportedNetwork(f"the action head {type(m).__name__} is not an nn.Linear")
            heads += parse_layers([m], feat_shape)[0]
        assert all(head.kind == LINEAR for head in heads)
        trunk_c, value_shape = parse_layers([*critic_leaves, value_head], self._obs_shape)
        if value_shape != (1,):
            raise UnsupportedNetwork(f"the critic outputs shape {value_shape}, expected (1,)")
        return trunk_a, heads, trunk_c

    def _forget_forward_passes(self) -> None:
        self._act_obs = self._prepared = None

    def _verify(self) -> None:
        """Compare the fused forward passes with torch's on random observations."""
        k, policy = self._k, self.policy
        out_a = np.zeros(self._actor.program.out_size, dtype=np.float32)
        out_c = np.zeros(1, dtype=np.float32)
        for obs in _verify_inputs(self._obs_shape):
            k.net_forward(self._actor.program.net, 1, obs.reshape(-1), out_a)
            k.net_forward(self._critic.program.net, 1, obs.reshape(-1), out_c)
            with torch.no_grad():
                obs_t = torch.as_tensor(obs)
                try:
                    # the networks after the observation normalization stage (the kernels' inputs)
                    latent = policy.mlp_extractor.forward_actor(policy.pi_features_extractor(obs_t))
                    values = policy.critic_value(obs_t)
                    heads = [policy.action_net(latent)]
                    if self._gaussian:
                        heads.append(F.softplus(policy.std_net(latent)))
                except Exception as err:  # an unusual policy: let the caller fall back to autograd
                    raise UnsupportedNetwork(f"the policy's torch forward pass failed: {err}") from None
                fused = self._fused_outputs(out_a)
                if not all(_close(f, h) for f, h in zip(fused, heads, strict=True)):
                    raise UnsupportedNetwork("the fused actor differs from the policy's torch actor (module order?)")
                if not _close(out_c, values):
                    raise UnsupportedNetwork("the fused critic differs from the policy's torch critic")
                self._verify_distribution(obs_t, fused)

    def _fused_outputs(self, out_a: np.ndarray) -> list[np.ndarray]:
        """The fused actor outputs as the policy's heads give them: the mean and σ, or the logits."""
        if self._gaussian:
            d = self._action_dim
            return [out_a[:d], F.softplus(torch.from_numpy(out_a[d:].copy())).numpy()]
        return [out_a]

    def _verify_distribution(self, obs_t: torch.Tensor, fused: list[np.ndarray]) -> None:
        """Check the policy's own action distribution against the fused heads (when it exposes one)."""
        try:
            dist = self.policy.actor_distribution(obs_t).distribution
        except Exception:  # not every policy implements it; the heads were checked above
            return
        if self._gaussian:
            expected = [getattr(dist, "mean", None), getattr(dist, "stddev", None)]
        else:
            expected = [getattr(dist, "probs", None)]
            fused = [torch.softmax(torch.from_numpy(fused[0].copy()).double(), 0).numpy()]
        if any(e is None for e in expected):
            return
        if not all(_close(f, cast(torch.Tensor, e)) for f, e in zip(fused, expected, strict=True)):
            raise UnsupportedNetwork("the policy's action distribution differs from the fused heads")

    def _input(self, obs: np.ndarray) -> np.ndarray:
        """The flat float32 input of ``obs``, converted once per observation object."""
        if obs is self._input_obs:
            return self._input_x
        x = _as_input(obs, self._in_size)
        self._input_obs, self._input_x = obs, x
        return x

    def _action_arrays(self) -> tuple[np.ndarray, np.ndarray]:
        """New arrays for a sampled action and its environment version (dummies for a softmax policy)."""
        if self._gaussian:
            return _empty(self._action_dim, _F32), _empty(self._env_action_shape, _F32)
        return self._no_action, self._no_env_action

    def act(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        prepared = self._prepared
        if (
            prepared is not None
            and obs is self._act_obs
            and (not self.external_writes or sum(map(_VERSION, self._actor.params)) == self._actor.version)
        ):
            action, env_action, index = prepared
        else:
            action, env_action = self._action_arrays()
            net, x = self._actor.program.net, self._input(obs)
            index = self._k.ac_act(net, x, self.draws.peek(), self._dist, action, self._low, self._high, env_action)
            self._act_obs = obs
        self._prepared = None
        if index < 0:
            detail = repr(action) if self._gaussian else "probabilities not finite"
            raise DivergenceError(
                f"the policy's action is not finite ({detail}); the last update left weights whose outputs are "
                "NaN / Inf"
            )
        self.draws.advance()
        if not self._gaussian:
            choice = np.array(index, dtype=np.int64)
            return choice, choice[None]
        self._last_action = action
        return action, env_action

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
        self._sync()
        ready = 1 if obs is self._act_obs else 0  # (None after a torch write: see _sync)
        self._act_obs = self._prepared = None
        x = self._input(obs)
        x_next = x if terminated else self._input(next_obs)
        x_act = self._input(next_act_obs)
        if self._gaussian:
            action_f = action if action is self._last_action else _as_input(np.asarray(action), self._action_dim)
            action_i = 0
        else:
            action_f = self._no_action
            action_i = int(action)
            if not 0 <= action_i < self._action_dim:
                raise ValueError(f"Invalid action {action!r} for {self._action_dim} actions")
        next_action, next_env_action = self._action_arrays()
        status = self._run(self._k.ac_update, (
            self._actor.program.net, self._critic.program.net, x, x_next, x_act, action_f, action_i, self._dist,
            self.gamma, self.entropy_coef, float(reward), 1 if terminated else 0, 1 if reset else 0, ready,
            self.draws.peek(), self._low, self._high, next_action, next_env_action, self._info, self.stats,
        ))  # fmt: skip
        info = self._info.tolist()
        delta, entropy = info[I_DELTA], info[I_ENTROPY]
        if status == BAD_DELTA:
            return tuple.__new__(ACUpdateInfo, (delta, entropy, math.nan, math.nan, math.nan))  # type: ignore[type-var]
        scale_a, norm_a = self._actor.report(info)
        scale_c, norm_c = self._critic.report(info)
        trace_norm = norm_a + norm_c
        if status != OK:
            if math.isfinite(trace_norm):
                trace_norm = math.inf  # a bound overflowed: report the divergence
        else:
            # the forward pass of next_act_obs, with the new weights, is in slot 0 with its action
            self._act_obs = next_act_obs
            self._prepared = (next_action, next_env_action, int(info[I_ACTION]))
        return tuple.__new__(ACUpdateInfo, (delta, entropy, scale_a, scale_c, trace_norm))  # type: ignore[type-var]


# ---------------------------------------------------------------------------------------------------------------
# Value networks
# ---------------------------------------------------------------------------------------------------------------
class FusedValueLearner(_FusedLearner, ValueLearner):
    """
    Value-network updates (Stream Q(λ), SARSA(λ), TD(λ)) by one numba kernel call per step:
    ``δ = target − q̂(S, index)``, the backward pass fused with ``z ← γλz + ∇q̂(S, index)`` (the old trace
    dropped on ``cut_trace``) and the L1 norm, and the ObGD / Adaptive ObGD step; nothing is written when
    δ or the bound is not finite.

    The network is ``leaf_modules(network)`` (e.g. ``nn.Sequential(features_extractor, Linear, …)``); its
    parameters must be one group of ``optimizer``, whose hyperparameters are read at every update.
    :meth:`values` keeps the forward passes of its last two observations; :meth:`update` on one of those
    *same array objects* reuses it, while torch's version counters of the parameters are unchanged.

    :param network: the value network ``S ↦ q̂(S, ·)``
    :param optimizer: its :class:`~sb3_stream.common.optim.ObGD` or
        :class:`~sb3_stream.common.optim.AdaptiveObGD`
    :param n_outputs: number of outputs (actions, or 1 for a state value)
    :param obs_shape: shape of one observation; default: the ``observation_space`` of the network or of
        its features extractor, else inferred from the first layers
    :param verify: compare the fused forward pass with ``network(obs)`` at construction
    :raises UnsupportedNetwork: with the reason, when the network, optimizer or tensors are not supported
    """

    def __init__(
        self,
        network: nn.Module,
        optimizer: torch.optim.Optimizer,
        n_outputs: int,
        obs_shape: tuple[int, ...] | None = None,
        verify: bool = True,
    ) -> None:
        ValueLearner.__init__(self)
        self._load(optimizer)
        self.network = network
        self.n_outputs = int(n_outputs)
        leaves = leaf_modules(network)
        self._obs_shape = _input_shape(network, leaves, obs_shape)
        self._in_size = math.prod(self._obs_shape)
        layers, out_shape = parse_layers(leaves, self._obs_shape)
        if out_shape != (self.n_outputs,):
            raise UnsupportedNetwork(f"the network outputs shape {out_shape}, expected ({self.n_outputs},)")
        self._net = _Network(optimizer, layers, [], self._in_size, self._info, I_C, "network")
        self._networks = [self._net]
        self._out = np.zeros(self.n_outputs, dtype=np.float32)
        self._slot_obs: list[np.ndarray | None] = [None, None]
        self._next_slot = 0
        self._bind()
        if verify:
            self._verify()

    def _forget_forward_passes(self) -> None:
        self._slot_obs = [None, None]

    def _verify(self) -> None:
        out = np.zeros(self.n_outputs, dtype=np.float32)
        for obs in _verify_inputs(self._obs_shape):
            self._k.net_forward(self._net.program.net, 0, obs.reshape(-1), out)
            try:
                with torch.no_grad():
                    reference = self.network(torch.as_tensor(obs))
            except Exception as err:  # an unusual network: let the caller fall back to autograd
                raise UnsupportedNetwork(f"the network's torch forward pass failed: {err}") from None
            if not _close(out, reference):
                raise UnsupportedNetwork("the fused network differs from the torch network (unsupported module order?)")
        self._forget_forward_passes()

    def values(self, obs: np.ndarray) -> np.ndarray:
        slots = self._slot_obs
        if obs is slots[0] or obs is slots[1]:
            if not self.external_writes or _versions(self._net.params) == self._net.version:
                return self._net.program.output(0 if obs is slots[0] else 1).copy()
            self._forget_forward_passes()
        slot = self._next_slot
        self._next_slot = 1 - slot
        self._k.net_forward(self._net.program.net, slot, _as_input(obs, self._in_size), self._out)
        slots[slot] = obs
        return self._out.copy()

    def update(
        self,
        obs: np.ndarray,
        index: int,
        target: float,
        cut_trace: bool,
        reset: bool,
        error: Callable[[], float] | None = None,
    ) -> ValueUpdateInfo:
        self._sync()  # (error: only for optimizers the fused backend does not run)
        index = int(index)
        if not 0 <= index < self.n_outputs:
            raise IndexError(f"output index {index} out of range for {self.n_outputs} outputs")
        slots = self._slot_obs
        slot = 0 if obs is slots[0] else (1 if obs is slots[1] else -1)
        self._slot_obs = [None, None]
        x = _as_input(obs, self._in_size)
        status = self._run(self._k.value_update, (
            self._net.program.net, x, slot, index, float(target), 1 if cut_trace else 0, 1 if reset else 0,
            self._info, self.stats,
        ))  # fmt: skip
        info = self._info.tolist()
        if status == BAD_DELTA:
            return ValueUpdateInfo(info[I_DELTA], math.nan, math.nan)
        scale, norm = self._net.report(info)
        if status != OK and math.isfinite(norm):
            norm = math.inf  # the bound overflowed: report the divergence
        return ValueUpdateInfo(info[I_DELTA], scale, norm)


# ---------------------------------------------------------------------------------------------------------------
# Input shape of a value network
# ---------------------------------------------------------------------------------------------------------------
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
                side = (side - 1) * conv.stride[0] + conv.kernel_size[0]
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


def fused_message(learner: Learner) -> str:
    """The message of the backend choice for a fused learner (with the kernels' compile time it caused)."""
    seconds = float(getattr(learner, "compile_seconds", 0.0))
    if seconds > 0.0:
        return f"numba kernels, compiled or loaded from cache in {seconds:.1f} s"
    return "numba kernels"
