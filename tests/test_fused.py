"""
The fused numba learners against a direct autograd transcription of the stream-x updates (torch forward,
``torch.autograd.grad``, then ``ObGD.step`` / ``AdaptiveObGD.step`` with ``p.grad`` set), over streams of
random transitions with episode ends, trace cuts, both signs of δ and both branches of the ObGD bound.
"""

from __future__ import annotations

import copy
import math
import os
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from gymnasium import spaces
from torch import nn

from sb3_stream.common.init import sparse_init_
from sb3_stream.common.layers import LayerNormLeakyReLU, LeakyReLU
from sb3_stream.common.learner import S_COUNT, ActionDraws
from sb3_stream.common.optim import TRACE_KEY, AdaptiveObGD, ObGD, TraceAdam
from sb3_stream.common.utils import DivergenceError
from sb3_stream.fused import layout
from sb3_stream.fused.blas import GEMM_VARIABLE, PROVIDERS
from sb3_stream.fused.layout import GAUSSIAN, I_C, N_WMAX, SAFE_WEIGHT
from sb3_stream.fused.learners import FusedACLearner, FusedValueLearner, fused_available, load_kernels
from sb3_stream.fused.network import UnsupportedNetwork, leaf_modules
from sb3_stream.learners import AutogradACLearner, AutogradValueLearner, make_ac_learner, make_value_learner

pytestmark = pytest.mark.skipif(not fused_available(), reason="numba is not installed")

GAMMA = 0.99
TAU = 0.01
TOL = 1e-5
N_STEPS = 1000


@pytest.fixture(autouse=True)
def _single_thread() -> None:
    torch.set_num_threads(1)
    torch.set_flush_denormal(True)
    torch.manual_seed(0)  # SparseInit draws from the global generator


# ---------------------------------------------------------------------------------------------------------------
# Helpers
# ---------------------------------------------------------------------------------------------------------------
def _fresh_optimizer(optimizer: torch.optim.Optimizer) -> torch.optim.Optimizer:
    """A new optimizer of the same type over the same parameters and group hyperparameters (empty state)."""
    groups = [dict(g) for g in optimizer.param_groups]
    return type(optimizer)(groups)


def _lr_schedule(t: int, period: int = 100) -> float:
    """Large steps (bound active) and tiny steps (bound inactive, also for Adaptive ObGD) in alternation."""
    return 1.0 if (t // period) % 2 == 0 else 1e-7


def _set_lr(optimizer: torch.optim.Optimizer, lr: float) -> None:
    for group in optimizer.param_groups:
        group["lr"] = lr


def _max_diff(a: list[torch.Tensor], b: list[torch.Tensor]) -> float:
    return max(float((x.detach() - y.detach()).abs().max()) for x, y in zip(a, b, strict=True))


def _max_rel_diff(a: list[torch.Tensor], b: list[torch.Tensor]) -> float:
    """Largest ``|x − y| / max(1, |y|)`` (second moments are squares of δz and can be large)."""
    return max(float(((x - y).abs() / y.abs().clamp(min=1.0)).max()) for x, y in zip(a, b, strict=True))


def _traces(optimizer: torch.optim.Optimizer, params: list[torch.Tensor]) -> list[torch.Tensor]:
    return [optimizer.state[p][TRACE_KEY] for p in params]


def _draws(continuous: bool, seed: int = 11) -> ActionDraws:
    return ActionDraws(np.random.default_rng(seed), 6 if continuous else 1, gaussian=continuous)


def _fused_ac(policy: Any, continuous: bool, seed: int = 11) -> FusedACLearner:
    return FusedACLearner(policy, GAMMA, TAU, _draws(continuous, seed))


def _reward(rng: np.random.Generator) -> float:
    return float(rng.standard_normal() * (10.0 if rng.random() < 0.1 else 0.3))


def _ac_policy(action_space: spaces.Space, optimizer_class: type = ObGD, **optimizer_kwargs: Any) -> Any:
    from sb3_stream.stream_ac.policies import StreamACPolicy

    obs_space = spaces.Box(-np.inf, np.inf, (18,), np.float32)
    return StreamACPolicy(
        obs_space,
        action_space,
        lambda _: 1.0,
        net_arch=dict(pi=[128, 128], vf=[128, 128]),
        activation_fn=LayerNormLeakyReLU,
        optimizer_class=optimizer_class,
        optimizer_kwargs=optimizer_kwargs,
    )


# ---------------------------------------------------------------------------------------------------------------
# Autograd transcriptions of the updates
# ---------------------------------------------------------------------------------------------------------------
class ReferenceAC:
    """Stream AC(λ) by autograd: ``torch.autograd.grad`` of each network, then the optimizer's step."""

    def __init__(self, policy: Any, continuous: bool) -> None:
        self.policy = policy
        self.optimizer = _fresh_optimizer(policy.optimizer)
        self.continuous = continuous
        self.actor_params = list(self.optimizer.param_groups[0]["params"])
        self.critic_params = list(self.optimizer.param_groups[1]["params"])

    def _actor(self, s: torch.Tensor) -> tuple[torch.Tensor, ...]:
        p = self.policy
        h = p.mlp_extractor.policy_net(p.pi_features_extractor(s))
        if self.continuous:
            return p.action_net(h)[0], F.softplus(p.std_net(h))[0]
        return (p.action_net(h)[0],)

    def _critic(self, s: torch.Tensor) -> torch.Tensor:
        p = self.policy
        return p.value_net(p.mlp_extractor.value_net(p.vf_features_extractor(s)))[0, 0]

    def act(self, obs: np.ndarray, noise: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            out = self._actor(torch.as_tensor(obs))
            if self.continuous:
                return (out[0] + out[1] * torch.as_tensor(noise)).numpy()
            cdf = torch.softmax(out[0], 0).cumsum(0)
            below = int((cdf <= float(noise[0])).sum())
            return np.array(min(below, cdf.numel() - 1), dtype=np.int64)

    def update(
        self, obs: np.ndarray, action: np.ndarray, reward: float, next_obs: np.ndarray, terminated: bool, reset: bool
    ) -> tuple[float, float, float, float]:
        s = torch.as_tensor(obs)
        with torch.no_grad():
            v_next = 0.0 if terminated else float(self._critic(torch.as_tensor(next_obs)))
        v = self._critic(s)
        delta = reward + GAMMA * v_next - float(v.detach())
        out = self._actor(s)
        if self.continuous:
            dist: torch.distributions.Distribution = torch.distributions.Normal(out[0], out[1])
            log_prob = dist.log_prob(torch.as_tensor(action)).sum()
        else:
            dist = torch.distributions.Categorical(logits=out[0])
            log_prob = dist.log_prob(torch.as_tensor(int(action)))
        entropy = dist.entropy().sum()
        sign = float(np.sign(delta))
        grads_a = torch.autograd.grad(log_prob + TAU * sign * entropy, self.actor_params)
        grads_c = torch.autograd.grad(v, self.critic_params)
        for p, g in zip(self.actor_params + self.critic_params, grads_a + grads_c, strict=True):
            p.grad = g
        self.optimizer.step(delta, reset=reset)
        scales = self.optimizer.last_step_scale
        return delta, float(entropy.detach()), scales[0], scales[1]


class ReferenceValue:
    """Value-network update by autograd: ``δ = target − q(S, a)``, cut, ``torch.autograd.grad``, step."""

    def __init__(self, network: nn.Module, optimizer: torch.optim.Optimizer) -> None:
        self.network = network
        self.optimizer = optimizer
        self.params = list(network.parameters())

    def values(self, obs: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            return self.network(torch.as_tensor(obs))[0].numpy()

    def update(self, obs: np.ndarray, index: int, target: float, cut: bool, reset: bool) -> tuple[float, float]:
        q = self.network(torch.as_tensor(obs))[0, index]
        delta = target - float(q.detach())
        if cut:
            self.optimizer.reset_traces()
        for p, g in zip(self.params, torch.autograd.grad(q, self.params), strict=True):
            p.grad = g
        self.optimizer.step(delta, reset=reset)
        return delta, self.optimizer.last_step_scale[0]


# ---------------------------------------------------------------------------------------------------------------
# Networks
# ---------------------------------------------------------------------------------------------------------------
def _mlp(
    n_in: int, n_out: int, hidden: tuple[int, ...] = (128, 128), act: type[nn.Module] = LayerNormLeakyReLU
) -> nn.Module:
    layers: list[nn.Module] = [nn.Flatten()]
    for h in hidden:
        layers += [nn.Linear(n_in, h), act()]
        n_in = h
    layers.append(nn.Linear(n_in, n_out))
    return sparse_init_(nn.Sequential(*layers))


def _minatar_q(n_channels: int = 4, n_actions: int = 3) -> nn.Module:
    net = nn.Sequential(
        nn.Sequential(nn.Conv2d(n_channels, 16, 3, stride=1), LayerNormLeakyReLU(3), nn.Flatten()),
        nn.Linear(1024, 128),
        LayerNormLeakyReLU(1),
        nn.Linear(128, n_actions),
    )
    return sparse_init_(net)


def _atari_q(n_actions: int = 4) -> nn.Module:
    net = nn.Sequential(
        nn.Conv2d(4, 32, 8, stride=5), LayerNormLeakyReLU(3),
        nn.Conv2d(32, 64, 4, stride=3), LayerNormLeakyReLU(3),
        nn.Conv2d(64, 64, 3, stride=2), LayerNormLeakyReLU(3),
        nn.Flatten(), nn.Linear(256, 256), LayerNormLeakyReLU(1),
        nn.Linear(256, 128), LayerNormLeakyReLU(1), nn.Linear(128, n_actions),
    )  # fmt: skip
    return sparse_init_(net)


# ---------------------------------------------------------------------------------------------------------------
# Layout and parsing
# ---------------------------------------------------------------------------------------------------------------
def test_kernels_use_the_layout_module() -> None:
    from sb3_stream.fused import kernels, layout

    assert kernels.compiled_layout_stamp() == layout.LAYOUT_STAMP


def test_leaf_modules_order() -> None:
    net = _minatar_q()
    kinds = [type(m).__name__ for m in leaf_modules(net)]
    assert kinds == ["Conv2d", "LayerNormLeakyReLU", "Flatten", "Linear", "LayerNormLeakyReLU", "Linear"]
    single = nn.Linear(2, 3)
    assert leaf_modules(single) == [single]


# ---------------------------------------------------------------------------------------------------------------
# Stream AC
# ---------------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("dist", ["gaussian", "softmax"])
def test_ac_prepared_next_action_is_the_acted_one(dist: str) -> None:
    """
    The action that update_and_act prepares for the next observation is the one act computes afresh (acting on
    a copy of the array, which nothing was prepared for): bit-identical actions, reports and weights; a torch
    write to the weights invalidates a prepared action.
    """
    continuous = dist == "gaussian"
    action_space = spaces.Box(-0.5, 0.5, (6,)) if continuous else spaces.Discrete(4)
    base = _ac_policy(action_space)
    policies = [copy.deepcopy(base) for _ in range(2)]
    learners = [_fused_ac(p, continuous) for p in policies]
    rng = np.random.default_rng(3)
    obs = rng.standard_normal((1, 18)).astype(np.float32)
    for _ in range(300):
        fresh = obs.copy()
        (a0, e0), (a1, e1) = learners[0].act(obs), learners[1].act(fresh)
        np.testing.assert_array_equal(a0, a1)
        np.testing.assert_array_equal(e0, e1)
        if continuous:
            assert a0.dtype == np.float32 and a0.shape == (6,) and e0.shape == (1, 6)
            np.testing.assert_array_equal(e0, np.minimum(np.maximum(a0, -0.5), 0.5)[None])
        else:
            assert a0.dtype == np.int64 and a0.shape == () and e0.shape == (1,)
        next_obs = rng.standard_normal((1, 18)).astype(np.float32)
        reward, end = _reward(rng), rng.random() < 1 / 40
        terminated = end and rng.random() < 0.5
        new_obs = rng.standard_normal((1, 18)).astype(np.float32) if end else next_obs
        i0 = learners[0].update_and_act(obs, a0, reward, next_obs, terminated, end, new_obs)
        i1 = learners[1].update_and_act(fresh, a1, reward, next_obs, terminated, end, new_obs.copy())
        assert i0 == i1
        obs = new_obs
    for w, w0 in zip(policies[1].parameters(), policies[0].parameters(), strict=True):
        assert torch.equal(w, w0)
    assert learners[0].pop_statistics() == learners[1].pop_statistics()
    # a torch write (load_state_dict, as set_parameters does) invalidates the prepared action
    changed = copy.deepcopy(policies[0])
    with torch.no_grad():
        for p in changed.parameters():
            p.mul_(0.5)
    policies[0].load_state_dict(changed.state_dict())
    policies[1].load_state_dict(changed.state_dict())
    np.testing.assert_array_equal(learners[0].act(obs)[1], learners[1].act(obs.copy())[1])
    reference = FusedACLearner(changed, GAMMA, TAU, copy.deepcopy(learners[0].draws))
    np.testing.assert_array_equal(learners[0].act(obs)[1], reference.act(obs)[1])


def test_ac_action_clipping_and_non_finite_actions() -> None:
    policy = _ac_policy(spaces.Box(-1, 1, (6,)))
    learner = _fused_ac(policy, True)
    with torch.no_grad():
        policy.action_net.bias[2] = float("nan")
        policy.action_net.bias[3] = float("inf")
    # the kernel: a NaN stays NaN in the clipped action, an infinite one is clipped, and the sample is reported
    x, noise = np.zeros(18, np.float32), np.full(6, 5.0)
    low, high = np.full(6, -1, np.float32), np.full(6, 1, np.float32)
    action, env_action = np.empty(6, np.float32), np.empty((1, 6), np.float32)
    net = learner._actor.program.net
    assert learner._k.ac_act(net, x, noise, GAUSSIAN, action, low, high, env_action) == -1
    assert np.isnan(action[2]) and np.isnan(env_action[0, 2]) and env_action[0, 3] == 1.0
    assert np.all(np.abs(np.delete(env_action[0], 2)) <= 1.0)
    # the learners refuse to act
    with pytest.raises(DivergenceError, match="action is not finite"):
        learner.act(x[None])
    with pytest.raises(DivergenceError, match="action is not finite"):
        AutogradACLearner(policy, GAMMA, TAU, _draws(True)).act(x[None])
    # softmax: non-finite probabilities
    policy = _ac_policy(spaces.Discrete(3))
    learner = _fused_ac(policy, False)
    with torch.no_grad():
        policy.action_net.bias[1] = float("nan")
    for acting in (learner, AutogradACLearner(policy, GAMMA, TAU, _draws(False))):
        draws = acting.draws.peek().copy()
        with pytest.raises(DivergenceError, match="action is not finite"):
            acting.act(x[None])
        np.testing.assert_array_equal(acting.draws.peek(), draws)  # a refused action consumes no draws


AC_CASES = [
    ("gaussian", ObGD, {}, N_STEPS),
    ("softmax", ObGD, {}, N_STEPS),
    ("gaussian", AdaptiveObGD, {}, 400),
    ("softmax", AdaptiveObGD, {"bias_correction": True}, 400),
]


@pytest.mark.parametrize(("dist", "optimizer_class", "optimizer_kwargs", "n_steps"), AC_CASES)
def test_ac_matches_autograd(dist: str, optimizer_class: type, optimizer_kwargs: dict[str, Any], n_steps: int) -> None:
    continuous = dist == "gaussian"
    action_space = spaces.Box(-1, 1, (6,)) if continuous else spaces.Discrete(4)
    policy = _ac_policy(action_space, optimizer_class, **optimizer_kwargs)
    reference = ReferenceAC(copy.deepcopy(policy), continuous)
    learner, reason = make_ac_learner(policy, GAMMA, TAU, _draws(continuous), "fused")
    assert isinstance(learner, FusedACLearner), reason
    assert learner.compile_seconds >= 0.0

    rng = np.random.default_rng(1)
    obs = rng.standard_normal((1, 18)).astype(np.float32)
    deltas, scales_a, scales_c = [], [], []
    for t in range(n_steps):
        for opt in (policy.optimizer, reference.optimizer):
            _set_lr(opt, _lr_schedule(t, min(100, n_steps // 6)))
        noise = learner.draws.peek().astype(np.float32)
        action, _ = learner.act(obs)
        ref_action = reference.act(obs, noise)
        if continuous:
            assert action.dtype == np.float32 and action.shape == (6,)
            np.testing.assert_allclose(action, ref_action, atol=TOL)
        else:
            assert action.dtype == np.int64 and action.shape == ()
            assert int(action) == int(ref_action)
        next_obs = rng.standard_normal((1, 18)).astype(np.float32)
        reward = _reward(rng)
        end = rng.random() < 1 / 50 and t < n_steps - 1
        terminated = end and rng.random() < 0.5
        new_obs = rng.standard_normal((1, 18)).astype(np.float32) if end else next_obs
        info = learner.update_and_act(obs, action, reward, next_obs, terminated, end, new_obs)
        delta, entropy, scale_a, scale_c = reference.update(obs, ref_action, reward, next_obs, terminated, end)
        assert info.delta == pytest.approx(delta, rel=1e-4, abs=TOL)
        assert info.entropy == pytest.approx(entropy, rel=1e-4, abs=TOL)
        assert info.actor_scale == pytest.approx(scale_a, rel=1e-4)
        assert info.critic_scale == pytest.approx(scale_c, rel=1e-4)
        assert math.isfinite(info.trace_norm) and info.trace_norm > 0
        deltas.append(delta)
        scales_a.append(scale_a)
        scales_c.append(scale_c)
        obs = new_obs

    count, sums = learner.pop_statistics()
    assert count == n_steps and sums["abs_td_error"] == pytest.approx(sum(map(abs, deltas)), rel=1e-4)
    assert sums["critic_step_scale"] == pytest.approx(sum(scales_c), rel=1e-4)
    assert learner.stats[S_COUNT] == 0.0
    params, ref_params = list(policy.parameters()), list(reference.policy.parameters())
    assert _max_diff(params, ref_params) <= TOL
    traces = _traces(policy.optimizer, params)
    ref_traces = _traces(reference.optimizer, ref_params)
    assert max(float(z.abs().max()) for z in traces) > 0  # the stream ends mid-episode
    assert _max_diff(traces, ref_traces) <= TOL
    if optimizer_class is AdaptiveObGD:
        moments = [policy.optimizer.state[p]["second_moment"] for p in params]
        ref_moments = [reference.optimizer.state[p]["second_moment"] for p in ref_params]
        assert _max_rel_diff(moments, ref_moments) <= TOL
        assert all(float(policy.optimizer.state[p]["step"]) == n_steps for p in params)
    # δ of both signs, both ObGD branches for both networks
    assert min(deltas) < 0 < max(deltas)
    for scales in (scales_a, scales_c):
        assert min(scales) < 1.0 and max(scales) == 1.0


def test_ac_cnn_policy_matches_autograd() -> None:
    policies = pytest.importorskip("sb3_stream.stream_ac.policies")
    policy = policies.CnnPolicy(spaces.Box(0, 1, (4, 10, 10), np.float32), spaces.Discrete(3), lambda _: 1.0)
    reference = ReferenceAC(copy.deepcopy(policy), continuous=False)
    learner, reason = make_ac_learner(policy, GAMMA, TAU, _draws(False), "auto")
    assert isinstance(learner, FusedACLearner), reason
    rng = np.random.default_rng(6)
    obs = rng.standard_normal((1, 4, 10, 10)).astype(np.float32)
    for t in range(150):
        for opt in (policy.optimizer, reference.optimizer):
            _set_lr(opt, _lr_schedule(t, 25))
        noise = learner.draws.peek().copy()
        action, _ = learner.act(obs)
        assert int(action) == int(reference.act(obs, noise))
        next_obs = rng.standard_normal((1, 4, 10, 10)).astype(np.float32)
        reward, end = _reward(rng), t % 50 == 49
        info = learner.update_and_act(obs, action, reward, next_obs, False, end, next_obs)
        delta, _, scale_a, scale_c = reference.update(obs, action, reward, next_obs, False, end)
        assert info.delta == pytest.approx(delta, rel=1e-4, abs=TOL)
        assert (info.actor_scale, info.critic_scale) == pytest.approx((scale_a, scale_c), rel=1e-4)
        obs = next_obs
    params, ref_params = list(policy.parameters()), list(reference.policy.parameters())
    assert _max_diff(params, ref_params) <= TOL
    assert _max_diff(_traces(policy.optimizer, params), _traces(reference.optimizer, ref_params)) <= TOL


@pytest.mark.parametrize("dist", ["gaussian", "softmax"])
def test_ac_matches_package_autograd_learner(dist: str) -> None:
    continuous = dist == "gaussian"
    policy = _ac_policy(spaces.Box(-1, 1, (6,)) if continuous else spaces.Discrete(4))
    ref_policy = copy.deepcopy(policy)
    ref_policy.optimizer = _fresh_optimizer(ref_policy.optimizer)
    autograd, message = make_ac_learner(ref_policy, GAMMA, TAU, _draws(continuous), "autograd")
    assert isinstance(autograd, AutogradACLearner) and message == "requested"
    learner = _fused_ac(policy, continuous)
    rng = np.random.default_rng(2)
    obs = rng.standard_normal((1, 18)).astype(np.float32)
    for t in range(300):
        (action, env_action), (ref_action, ref_env_action) = learner.act(obs), autograd.act(obs)
        assert action.dtype == ref_action.dtype and env_action.shape == ref_env_action.shape
        np.testing.assert_allclose(env_action, ref_env_action, atol=TOL)
        next_obs = rng.standard_normal((1, 18)).astype(np.float32)
        reward, end = _reward(rng), t % 50 == 49
        info = learner.update_and_act(obs, action, reward, next_obs, False, end, next_obs)
        ref_info = autograd.update_and_act(obs, ref_action, reward, next_obs, False, end, next_obs)
        np.testing.assert_allclose(np.array(info), np.array(ref_info), rtol=1e-4, atol=TOL)
        obs = next_obs
    assert _max_diff(list(policy.parameters()), list(ref_policy.parameters())) <= TOL
    (count, sums), (ref_count, ref_sums) = learner.pop_statistics(), autograd.pop_statistics()
    assert count == ref_count == 300 and sums.keys() == ref_sums.keys()
    for key, value in sums.items():
        assert value == pytest.approx(ref_sums[key], rel=1e-4, abs=TOL), key


# ---------------------------------------------------------------------------------------------------------------
# Value networks
# ---------------------------------------------------------------------------------------------------------------
def _min_abs_normalized(network: nn.Module, obs: np.ndarray) -> float:
    """Smallest ``|y|`` fed to a LeakyReLU by the LayerNorms of ``network`` on ``obs`` (torch forward pass)."""
    smallest = [math.inf]

    def hook(module: nn.Module, inputs: tuple[torch.Tensor, ...], output: torch.Tensor) -> None:
        x = inputs[0]
        y = F.layer_norm(x, x.shape[-module.n_feature_dims :], eps=module.eps)
        smallest[0] = min(smallest[0], float(y.abs().min()))

    handles = [m.register_forward_hook(hook) for m in network.modules() if isinstance(m, LayerNormLeakyReLU)]
    with torch.no_grad():
        network(torch.as_tensor(obs))
    for handle in handles:
        handle.remove()
    return smallest[0]


def _copy_state(src: tuple[nn.Module, torch.optim.Optimizer], dst: tuple[nn.Module, torch.optim.Optimizer]) -> None:
    """Copy weights and optimizer state of ``src`` into the tensors of ``dst`` (in place)."""
    with torch.no_grad():
        for p, q in zip(src[0].parameters(), dst[0].parameters(), strict=True):
            q.copy_(p)
            for key, value in src[1].state[p].items():
                dst[1].state[q][key].copy_(value)


def _run_value(
    network: nn.Module,
    obs_shape: tuple[int, ...],
    n_out: int,
    optimizer_class: type = ObGD,
    n_steps: int = N_STEPS,
    seed: int = 0,
    kink_guard: bool = False,
    **optimizer_kwargs: Any,
) -> None:
    """
    Fused vs autograd on one value network. ``kink_guard``: on a step where a LayerNorm output is within 1e-5
    of LeakyReLU's kink, the two float32 implementations may take different slopes there (a legitimate
    difference of the gradient below that unit), so the fused state is re-synchronized after that step.
    """
    ref_net = copy.deepcopy(network)
    optimizer = optimizer_class([{"params": list(network.parameters()), "kappa": 2.0}], **optimizer_kwargs)
    ref_opt = optimizer_class([{"params": list(ref_net.parameters()), "kappa": 2.0}], **optimizer_kwargs)
    learner = FusedValueLearner(network, optimizer, n_out, obs_shape)
    reference = ReferenceValue(ref_net, ref_opt)
    rng = np.random.default_rng(seed)
    obs = rng.standard_normal((1, *obs_shape)).astype(np.float32)
    deltas, scales, cuts = [], [], 0
    for t in range(n_steps):
        for opt in (optimizer, ref_opt):
            _set_lr(opt, _lr_schedule(t, min(100, n_steps // 6)))
        q = learner.values(obs)
        q_ref = reference.values(obs)
        assert q.dtype == np.float32 and q.shape == (n_out,)
        np.testing.assert_allclose(q, q_ref, rtol=1e-5, atol=TOL)
        greedy = int(np.argmax(q_ref))
        index = int(rng.integers(n_out)) if rng.random() < 0.3 else greedy
        cut = n_out > 1 and index != greedy
        cuts += cut
        next_obs = rng.standard_normal((1, *obs_shape)).astype(np.float32)
        end = rng.random() < 1 / 50 and t < n_steps - 1
        terminated = end and rng.random() < 0.5
        np.testing.assert_allclose(learner.values(next_obs), reference.values(next_obs), rtol=1e-5, atol=TOL)
        target = _reward(rng) + (0.0 if terminated else GAMMA * float(np.max(reference.values(next_obs))))
        near_kink = kink_guard and _min_abs_normalized(ref_net, obs) < 1e-5
        info = learner.update(obs, index, target, cut, end)
        delta, scale = reference.update(obs, index, target, cut, end)
        if near_kink:
            _copy_state((ref_net, ref_opt), (network, optimizer))
        assert info.delta == pytest.approx(delta, rel=1e-4, abs=TOL)
        assert info.scale == pytest.approx(scale, rel=1e-4)
        assert math.isfinite(info.trace_norm)
        assert info.trace_norm == pytest.approx(ref_opt.last_trace_norm[0], rel=1e-4)
        deltas.append(delta)
        scales.append(scale)
        obs = next_obs
    count, sums = learner.pop_statistics()
    assert count == n_steps and sums["step_scale"] == pytest.approx(sum(scales), rel=1e-4)
    params, ref_params = list(network.parameters()), list(ref_net.parameters())
    assert _max_diff(params, ref_params) <= TOL
    traces = _traces(optimizer, params)
    assert max(float(z.abs().max()) for z in traces) > 0
    assert _max_diff(traces, _traces(ref_opt, ref_params)) <= TOL
    if optimizer_class is AdaptiveObGD:
        moments = [optimizer.state[p]["second_moment"] for p in params]
        assert _max_rel_diff(moments, [ref_opt.state[p]["second_moment"] for p in ref_params]) <= TOL
    assert min(deltas) < 0 < max(deltas)
    assert min(scales) < 1.0 and max(scales) == 1.0
    if n_out > 1:
        assert cuts > 0


def test_mlp_q_matches_autograd() -> None:
    _run_value(_mlp(4, 3), (4,), 3)


def test_mlp_q_adaptive_matches_autograd() -> None:
    # 18 inputs: with 4, SparseInit zeroes the whole first layer and its LayerNorm then runs on ε alone, where
    # Adaptive ObGD's sign-like steps amplify float32 rounding (the traces drift apart by ~1e-4 in both directions)
    _run_value(_mlp(18, 3), (18,), 3, AdaptiveObGD, n_steps=400, bias_correction=True)


def test_mlp_q_leaky_relu_matches_autograd() -> None:
    _run_value(_mlp(4, 2, (32, 32), LeakyReLU), (4,), 2, n_steps=400)


def test_mlp_v_matches_autograd() -> None:
    _run_value(_mlp(18, 1), (18,), 1)


def test_minatar_q_matches_autograd() -> None:
    _run_value(_minatar_q(), (4, 10, 10), 3)


def test_minatar_q_adaptive_matches_autograd() -> None:
    _run_value(_minatar_q(), (4, 10, 10), 3, AdaptiveObGD, n_steps=300)


def _gemm_providers() -> list[str]:
    from sb3_stream.fused.blas import GemmUnavailable, _find

    if not fused_available():
        return ["none"]
    available = []
    for name in PROVIDERS:
        try:
            _find(name, load_kernels().gemm_product)
        except GemmUnavailable:
            continue
        available.append(name)
    return available


@pytest.mark.parametrize("provider", _gemm_providers())
def test_atari_q_matches_autograd(provider: str, monkeypatch: pytest.MonkeyPatch) -> None:
    """1,000 updates of the paper's Atari network, its two large convolutions through each BLAS found (or none)."""
    monkeypatch.setenv(GEMM_VARIABLE, provider)
    network = _atari_q()
    learner = FusedValueLearner(network, ObGD(network.parameters()), 4, (4, 84, 84))
    assert learner._net.gemm == provider
    assert [int(net[r + layout.R_GEMM]) for net in [learner._net.program.net] for r in _conv_records(net)] == [1, 1, 0]
    _run_value(_atari_q(), (4, 84, 84), 4, n_steps=1000, kink_guard=True)


def _conv_records(net: np.ndarray) -> list[int]:
    records = (int(net[layout.H_REC]) + i * layout.RECORD for i in range(int(net[layout.H_NLAYERS])))
    return [r for r in records if net[r + layout.R_KIND] == layout.CONV2D]


def test_gemm_provider_choice(monkeypatch: pytest.MonkeyPatch) -> None:
    from sb3_stream.fused.blas import GemmUnavailable, sgemm

    product = load_kernels().gemm_product
    monkeypatch.setenv(GEMM_VARIABLE, "none")
    assert sgemm(product) == (0, "none")
    monkeypatch.setenv(GEMM_VARIABLE, "openblas64")
    with pytest.raises(GemmUnavailable, match="SB3_STREAM_GEMM='openblas64': expected one of mkl, scipy, none"):
        sgemm(product)
    monkeypatch.delenv(GEMM_VARIABLE)
    address, provider = sgemm(product)
    assert provider == _gemm_providers()[0] and (address != 0) == (provider != "none")
    if address:  # the kernels' call computes row-major products, transposes included
        rng = np.random.default_rng(1)
        a = rng.standard_normal((6, 9)).astype(np.float32)
        b = rng.standard_normal((9, 4)).astype(np.float32)
        c = np.full((6, 4), np.nan, dtype=np.float32)  # β = 0: what C held is never read
        product(address, a, b, c)
        np.testing.assert_allclose(c, a @ b, rtol=1e-5, atol=1e-5)


def test_value_matches_package_autograd_learner() -> None:
    net = _minatar_q()
    ref_net = copy.deepcopy(net)
    optimizer = ObGD(net.parameters())
    autograd = AutogradValueLearner(ref_net, ObGD(ref_net.parameters()))
    learner = FusedValueLearner(net, optimizer, 3)  # input shape inferred from the layers
    rng = np.random.default_rng(3)
    obs = rng.standard_normal((1, 4, 10, 10)).astype(np.float32)
    for t in range(200):
        q = learner.values(obs)
        np.testing.assert_allclose(q, autograd.values(obs), rtol=1e-5, atol=TOL)
        next_obs = rng.standard_normal((1, 4, 10, 10)).astype(np.float32)
        target = _reward(rng) + GAMMA * float(np.max(autograd.values(next_obs)))
        learner.values(next_obs)
        index, cut, end = int(rng.integers(3)), bool(rng.random() < 0.1), t % 50 == 49
        info = learner.update(obs, index, target, cut, end)
        ref_info = autograd.update(obs, index, target, cut, end)
        np.testing.assert_allclose(np.array(info), np.array(ref_info), rtol=1e-4, atol=TOL)
        obs = next_obs
    assert _max_diff(list(net.parameters()), list(ref_net.parameters())) <= TOL


def test_extra_group_parameters_only_decay() -> None:
    """A parameter of the optimizer group outside the network gets no gradient, exactly as with autograd."""
    net = _mlp(18, 2, (32,))
    extra = nn.Parameter(torch.randn(5))
    ref_net, ref_extra = copy.deepcopy(net), copy.deepcopy(extra)
    optimizer = ObGD([{"params": [*net.parameters(), extra]}])
    ref_opt = ObGD([{"params": [*ref_net.parameters(), ref_extra]}])
    optimizer.state[extra][TRACE_KEY] = torch.ones(5)
    ref_opt.state[ref_extra][TRACE_KEY] = torch.ones(5)
    learner = FusedValueLearner(net, optimizer, 2)
    reference = ReferenceValue(ref_net, ref_opt)  # extra.grad stays None: ObGD only decays its trace
    rng = np.random.default_rng(7)
    for t in range(30):
        obs = rng.standard_normal((1, 18)).astype(np.float32)
        target, end = _reward(rng), t == 20
        assert learner.update(obs, 1, target, False, end).scale == pytest.approx(
            reference.update(obs, 1, target, False, end)[1]
        )
    assert _max_diff([extra, *net.parameters()], [ref_extra, *ref_net.parameters()]) <= TOL
    assert _max_diff([optimizer.state[extra][TRACE_KEY]], [ref_opt.state[ref_extra][TRACE_KEY]]) <= TOL
    assert float(extra.detach().sub(ref_extra.detach()).abs().max()) <= TOL


def test_stream_q_policy_network_is_supported() -> None:
    policies = pytest.importorskip("sb3_stream.stream_q.policies")
    policy = policies.MinAtarPolicy(spaces.Box(0, 1, (4, 10, 10), np.float32), spaces.Discrete(3), lambda _: 1.0)
    learner, reason = make_value_learner(policy.q_net, policy.optimizer, 3, "fused")
    assert isinstance(learner, FusedValueLearner) and reason.startswith("numba kernels")
    policy = policies.StreamQPolicy(spaces.Box(-1, 1, (4,), np.float32), spaces.Discrete(2), lambda _: 1.0)
    learner, reason = make_value_learner(policy.q_net, policy.optimizer, 2, "auto")
    assert isinstance(learner, FusedValueLearner), reason


# ---------------------------------------------------------------------------------------------------------------
# Unsupported models, divergence, optimizer state
# ---------------------------------------------------------------------------------------------------------------
def _refusal(build: Callable[[], Any]) -> str:
    """The reason the fused backend gives for not running a model."""
    with pytest.raises(UnsupportedNetwork) as err:
        build()
    return str(err.value)


def test_unsupported_networks_are_reported() -> None:
    tanh = nn.Sequential(nn.Linear(4, 8), nn.Tanh(), nn.Linear(8, 2))
    assert "Tanh" in _refusal(lambda: FusedValueLearner(tanh, ObGD(tanh.parameters()), 2))
    net = _mlp(4, 2, (8,))
    assert "TraceAdam" in _refusal(lambda: FusedValueLearner(net, TraceAdam(net.parameters()), 2))
    double = _mlp(4, 2, (8,)).double()
    assert "float32" in _refusal(lambda: FusedValueLearner(double, ObGD(double.parameters()), 2))
    wrong_norm = nn.Sequential(nn.Conv2d(2, 3, 3), LayerNormLeakyReLU(1), nn.Flatten(), nn.Linear(3 * 3 * 3, 2))
    reason = _refusal(lambda: FusedValueLearner(wrong_norm, ObGD(wrong_norm.parameters()), 2, (2, 5, 5)))
    assert "n_feature_dims" in reason
    assert "expected (3,)" in _refusal(lambda: FusedValueLearner(net, ObGD(net.parameters()), 3))
    policy = _ac_policy(spaces.Discrete(3))
    policy.mlp_extractor.policy_net[1] = nn.Tanh()
    assert "Tanh" in _refusal(lambda: _fused_ac(policy, False))


def test_backend_choice() -> None:
    """``auto`` falls back to autograd with the reason, ``fused`` raises it, ``autograd`` is as requested."""
    tanh = nn.Sequential(nn.Linear(4, 8), nn.Tanh(), nn.Linear(8, 2))
    learner, message = make_value_learner(tanh, ObGD(tanh.parameters()), 2, "auto")
    assert isinstance(learner, AutogradValueLearner) and message.startswith("autograd (") and "Tanh" in message
    with pytest.raises(ValueError, match=r"backend='fused' was requested.*Tanh"):
        make_value_learner(tanh, ObGD(tanh.parameters()), 2, "fused")
    with pytest.raises(ValueError, match="Invalid backend"):
        make_value_learner(tanh, ObGD(tanh.parameters()), 2, "numba")
    policy = _ac_policy(spaces.Discrete(3))
    learner_ac, message = make_ac_learner(policy, GAMMA, TAU, _draws(False), "autograd")
    assert isinstance(learner_ac, AutogradACLearner) and message == "requested"
    policy.mlp_extractor.policy_net[1] = nn.Tanh()
    learner_ac, message = make_ac_learner(policy, GAMMA, TAU, _draws(False), "auto")
    assert isinstance(learner_ac, AutogradACLearner) and "Tanh" in message


def test_module_order_mismatch_is_caught() -> None:
    class Reversed(nn.Module):
        """Registers its layers in an order that differs from its forward pass."""

        def __init__(self) -> None:
            super().__init__()
            self.head = nn.Linear(8, 8)
            self.body = nn.Linear(8, 8)

        def forward(self, x: torch.Tensor) -> torch.Tensor:
            return self.head(self.body(x))

    net = Reversed()
    assert "differs" in _refusal(lambda: FusedValueLearner(net, ObGD(net.parameters()), 8))


def test_non_finite_updates_change_nothing() -> None:
    net = _mlp(4, 2, (16,))
    optimizer = ObGD(net.parameters())
    learner = FusedValueLearner(net, optimizer, 2)
    params = list(net.parameters())

    def snapshot() -> list[torch.Tensor]:
        return [t.detach().clone() for t in params + _traces(optimizer, params)]

    obs = np.ones((1, 4), np.float32)
    learner.update(obs, 0, 1.0, False, False)  # non-zero traces
    before = snapshot()
    info = learner.update(obs, 1, math.nan, True, True)  # a cut and a reset requested: still nothing may change
    assert math.isnan(info.delta)
    assert _max_diff(before, snapshot()) == 0.0
    _set_lr(optimizer, 1e308)  # finite δ and trace, but the bound overflows
    info = learner.update(obs, 0, 1e10, False, True)
    assert math.isfinite(info.delta) and not math.isfinite(info.trace_norm)
    assert _max_diff(before, snapshot()) == 0.0
    assert learner.pop_statistics()[0] == 1  # only the successful update counts

    policy = _ac_policy(spaces.Box(-1, 1, (6,)))
    learner_ac = _fused_ac(policy, True)
    obs = np.zeros((1, 18), np.float32)
    action, _ = learner_ac.act(obs)
    before = [p.clone() for p in policy.parameters()]
    info_ac = learner_ac.update_and_act(obs, action, math.inf, obs, False, False, obs)
    assert not math.isfinite(info_ac.delta)
    assert _max_diff(before, list(policy.parameters())) == 0.0
    assert all(float(z.abs().max()) == 0.0 for z in _traces(policy.optimizer, list(policy.parameters())))
    assert learner_ac.pop_statistics()[0] == 0
    # no action was prepared: the next act computes it (from the next draws)
    reference = FusedACLearner(copy.deepcopy(policy), GAMMA, TAU, copy.deepcopy(learner_ac.draws))
    np.testing.assert_array_equal(learner_ac.act(obs)[0], reference.act(obs)[0])


def test_weight_bound_recomputation() -> None:
    """
    The bound of max|w| that the kernels check before writing is exact after a torch write to the weights, and a
    step refused on a loose bound runs again with the exact one; a step that truly overflows is refused.
    """
    net = _mlp(4, 2, (16,))
    optimizer = ObGD(net.parameters())
    learner = FusedValueLearner(net, optimizer, 2)
    obs = np.ones((1, 4), np.float32)
    big = 2.0**38  # below SAFE_WEIGHT
    with torch.no_grad():
        net[-1].bias[0] = big
    assert math.isfinite(learner.update(obs, 0, 1.0, False, False).trace_norm)
    largest = max(float(p.detach().abs().max()) for p in net.parameters())
    assert abs(largest - big) <= 1.0 and learner._info[I_C + N_WMAX] >= largest
    with torch.no_grad():
        net[-1].bias[0] = 0.0
    learner._info[I_C + N_WMAX] = SAFE_WEIGHT  # a loose bound (as after many updates)
    learner._exact_bounds = False
    before = [p.detach().clone() for p in net.parameters()]
    info = learner.update(obs, 1, 1.0, False, False)  # the torch write alone makes the bound exact again
    assert math.isfinite(info.trace_norm) and _max_diff(before, list(net.parameters())) > 0
    learner._info[I_C + N_WMAX] = SAFE_WEIGHT
    learner._exact_bounds = False  # a loose bound without a torch write: refused, then run with the exact bound
    assert math.isfinite(learner.update(obs, 1, 1.0, False, False).trace_norm)
    assert learner._info[I_C + N_WMAX] < 100.0
    with torch.no_grad():
        net[-1].bias[1] = float(np.nextafter(np.float32(SAFE_WEIGHT), np.float32(np.inf)))  # beyond the limit
    before = [p.detach().clone() for p in net.parameters()]
    info = learner.update(obs, 1, 1.0, False, False)
    assert math.isfinite(info.delta) and info.trace_norm == math.inf
    assert _max_diff(before, list(net.parameters())) == 0.0


def test_autograd_undo_restores_weights_state_and_statistics() -> None:
    net = _mlp(4, 2, (16,))
    optimizer = ObGD(net.parameters())
    learner = AutogradValueLearner(net, optimizer)
    obs = np.ones((1, 4), np.float32)
    assert not learner.undo_last_update()  # nothing to undo
    learner.update(obs, 0, 1.0, False, False)
    before = [t.detach().clone() for t in [*net.parameters(), *_traces(optimizer, list(net.parameters()))]]
    stats = learner.stats.copy()
    learner.update(obs, 1, 3.0, False, False)
    assert learner.undo_last_update() and not learner.undo_last_update()
    after = [*net.parameters(), *_traces(optimizer, list(net.parameters()))]
    assert _max_diff(before, after) == 0.0
    np.testing.assert_array_equal(learner.stats, stats)
    learner.update(obs, 1, 3.0, False, False)
    assert learner.pop_statistics()[0] == 2
    assert learner.undo_last_update() and learner.stats[S_COUNT] == 0.0  # already logged: the sums stay popped


def test_traces_live_in_the_optimizer_state() -> None:
    net = _minatar_q()
    optimizer = ObGD(net.parameters())
    assert len(optimizer.state) == 0
    learner = FusedValueLearner(net, optimizer, 3, (4, 10, 10))
    params = list(net.parameters())
    assert all(TRACE_KEY in optimizer.state[p] for p in params)  # created like ObGD does
    rng = np.random.default_rng(4)
    for _ in range(5):
        learner.update(rng.standard_normal((1, 4, 10, 10)).astype(np.float32), 1, 1.0, False, False)
    saved = copy.deepcopy(optimizer.state_dict())
    assert all(float(s[TRACE_KEY].abs().sum()) > 0 for s in saved["state"].values())
    ref_net = copy.deepcopy(net)
    ref_opt = ObGD(ref_net.parameters())
    ref_opt.load_state_dict(copy.deepcopy(saved))  # load_state_dict keeps the tensors it is given
    optimizer.reset_traces()  # in place: the learner keeps working on the same tensors
    assert all(float(z.abs().sum()) == 0 for z in _traces(optimizer, params))
    optimizer.load_state_dict(saved)  # new state tensors: the learner must follow them
    obs = rng.standard_normal((1, 4, 10, 10)).astype(np.float32)
    learner.update(obs, 2, 0.5, False, False)
    ReferenceValue(ref_net, ref_opt).update(obs, 2, 0.5, False, False)
    ref_params = list(ref_net.parameters())
    assert _max_diff(params, ref_params) <= TOL
    assert _max_diff(_traces(optimizer, params), _traces(ref_opt, ref_params)) <= TOL


def test_forward_reuse_and_values_cache() -> None:
    policy = _ac_policy(spaces.Discrete(3))
    learner = _fused_ac(policy, False)
    reference = ReferenceAC(copy.deepcopy(policy), continuous=False)
    rng = np.random.default_rng(5)
    obs = rng.standard_normal((1, 18)).astype(np.float32)
    for t in range(20):
        action, _ = learner.act(obs)
        next_obs = rng.standard_normal((1, 18)).astype(np.float32)
        # the update of an observation that act() has not seen runs the actor forward pass itself
        other = obs.copy() if t % 2 else obs
        learner.update_and_act(other, action, 1.0, next_obs, False, False, next_obs.copy() if t % 3 else next_obs)
        reference.update(obs, action, 1.0, next_obs, False, False)
        obs = next_obs
    assert _max_diff(list(policy.parameters()), list(reference.policy.parameters())) <= TOL

    net = _mlp(4, 2, (16,))
    learner_v = FusedValueLearner(net, ObGD(net.parameters()), 2)
    a, b = np.ones((1, 4), np.float32), np.zeros((1, 4), np.float32)
    qa, qb = learner_v.values(a), learner_v.values(b)
    qa[:] = 123.0  # a returned array is a copy
    np.testing.assert_allclose(learner_v.values(a), net(torch.as_tensor(a)).detach().numpy()[0], atol=TOL)
    learner_v.update(a, 0, 5.0, False, False)
    with torch.no_grad():
        np.testing.assert_allclose(learner_v.values(b), net(torch.as_tensor(b)).numpy()[0], atol=TOL)
    assert not np.allclose(learner_v.values(b), qb)
    learner_v.values(a)
    with torch.no_grad():  # a torch write invalidates the kept forward passes
        net[-1].bias.add_(1.0)
        np.testing.assert_allclose(learner_v.values(a), net(torch.as_tensor(a)).numpy()[0], atol=TOL)


def test_backend_is_unavailable_without_numba(tmp_path: Path) -> None:
    code = (
        "import sys; sys.modules['numba'] = None\n"
        "import torch\n"
        "from torch import nn\n"
        "from sb3_stream.common.optim import ObGD\n"
        "from sb3_stream.fused import fused_available\n"
        "from sb3_stream.learners import AutogradValueLearner, make_value_learner\n"
        "net = nn.Sequential(nn.Linear(4, 2))\n"
        "learner, reason = make_value_learner(net, ObGD(net.parameters()), 2, 'auto')\n"
        "assert not fused_available() and isinstance(learner, AutogradValueLearner) and 'numba' in reason, reason\n"
        "print('ok')\n"
    )
    root = str(Path(__file__).resolve().parents[1])
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([root, os.environ.get("PYTHONPATH", "")]))
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, cwd=tmp_path, env=env, timeout=120
    )
    assert out.returncode == 0 and "ok" in out.stdout, out.stderr
