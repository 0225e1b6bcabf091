"""ObGD and Adaptive ObGD against a direct transcription of the paper's Algorithms 3 and 9."""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest
import torch

from sb3_stream.common.optim import TRACE_KEY, AdaptiveObGD, ObGD, TraceAdam, TraceSGD, get_stream_optimizer_class


def _params(seed: int, shapes=((5, 3), (5,), (2, 5))) -> list[torch.nn.Parameter]:
    g = torch.Generator().manual_seed(seed)
    return [torch.nn.Parameter(torch.randn(*s, generator=g)) for s in shapes]


def _grads(seed: int, params, scale: float) -> list[torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return [scale * torch.randn(p.shape, generator=g) for p in params]


def obgd_reference(w: np.ndarray, z: np.ndarray, grad: np.ndarray, delta: float, alpha, gamma, lamda, kappa):
    """Algorithm 3 on flat float64 vectors: returns new w, new z (before any reset), scale."""
    z = gamma * lamda * z + grad
    delta_bar = max(abs(delta), 1.0)
    M = alpha * kappa * delta_bar * np.abs(z).sum()
    alpha_eff = min(alpha / M, alpha)
    return w + alpha_eff * delta * z, z, alpha_eff / alpha


def adaptive_obgd_reference(w, z, v, grad, delta, alpha, gamma, lamda, kappa, beta, eps):
    """Algorithm 9 on flat float64 vectors."""
    z = gamma * lamda * z + grad
    v = beta * v + (1 - beta) * (delta * z) ** 2
    delta_bar = max(abs(delta), 1.0)
    u = z / np.sqrt(v + eps)
    M = alpha * kappa * delta_bar * np.abs(u).sum()
    alpha_eff = min(alpha / M, alpha)
    return w + alpha_eff * delta * u, z, v, alpha_eff / alpha


def _flat(tensors) -> np.ndarray:
    return np.concatenate([t.detach().double().numpy().ravel() for t in tensors])


@pytest.mark.parametrize("grad_scale,delta", [(1.0, 2.5), (1e-4, 0.3), (1e-4, -0.7), (3.0, -40.0)])
def test_obgd_matches_transcription(grad_scale: float, delta: float) -> None:
    params = _params(0)
    opt = ObGD(params, lr=0.7, gamma=0.9, lamda=0.5, kappa=2.0)
    w, z = _flat(params), np.zeros_like(_flat(params))
    scales = []
    for step in range(6):
        grads = _grads(step + 1, params, grad_scale)
        for p, g in zip(params, grads):
            p.grad = g.clone()
        opt.step(delta * (1 + 0.1 * step))
        w, z, scale = obgd_reference(w, z, _flat(grads), delta * (1 + 0.1 * step), 0.7, 0.9, 0.5, 2.0)
        scales.append(scale)
        assert opt.last_step_scale[0] == pytest.approx(scale, rel=1e-5)
        np.testing.assert_allclose(_flat(params), w, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(_flat([opt.state[p][TRACE_KEY] for p in params]), z, rtol=1e-5, atol=1e-7)
    if grad_scale >= 1.0:
        assert all(s < 1.0 for s in scales), "large traces must take the clipped branch"
    else:
        assert all(s == 1.0 for s in scales), "tiny traces must take the unclipped branch"


def test_obgd_groups_have_their_own_bound_and_kappa() -> None:
    actor, critic = _params(1), _params(2, shapes=((4, 4), (4,)))
    opt = ObGD([{"params": actor, "kappa": 3.0}, {"params": critic, "kappa": 2.0}], lr=1.0, gamma=0.99, lamda=0.8)
    wa, wc = _flat(actor), _flat(critic)
    ga, gc = _grads(3, actor, 0.5), _grads(4, critic, 0.5)
    for p, g in zip(actor + critic, ga + gc):
        p.grad = g.clone()
    opt.step(1.7)
    ref_a, _, sa = obgd_reference(wa, 0 * wa, _flat(ga), 1.7, 1.0, 0.99, 0.8, 3.0)
    ref_c, _, sc = obgd_reference(wc, 0 * wc, _flat(gc), 1.7, 1.0, 0.99, 0.8, 2.0)
    np.testing.assert_allclose(_flat(actor), ref_a, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(_flat(critic), ref_c, rtol=1e-5, atol=1e-6)
    assert opt.last_step_scale == pytest.approx([sa, sc], rel=1e-5)


def test_trace_decay_and_reset_after_update() -> None:
    p = torch.nn.Parameter(torch.zeros(3))
    opt = ObGD([p], lr=1e-3, gamma=0.5, lamda=0.5, kappa=1.0)
    p.grad = torch.ones(3)
    opt.step(0.0)
    p.grad = None  # no gradient: the trace only decays
    opt.step(0.0)
    np.testing.assert_allclose(opt.state[p][TRACE_KEY].numpy(), 0.25 * np.ones(3))
    before = p.detach().clone()
    p.grad = torch.ones(3)
    opt.step(1.0, reset=True)
    # the update used z = 0.25·0.25 + 1, then the trace was zeroed
    np.testing.assert_allclose((p.detach() - before).numpy(), 1e-3 * 1.0625 * np.ones(3), rtol=1e-6)
    assert float(opt.state[p][TRACE_KEY].abs().sum()) == 0.0


def test_state_dict_round_trip_carries_traces() -> None:
    params = _params(5)
    opt = ObGD(params, lr=1.0)
    for p, g in zip(params, _grads(6, params, 0.3)):
        p.grad = g
    opt.step(0.5)
    saved = copy.deepcopy(opt.state_dict())  # as after a round trip through a file
    params2 = [torch.nn.Parameter(p.detach().clone()) for p in params]
    opt2 = ObGD(params2, lr=1.0)
    opt2.load_state_dict(saved)
    for p, p2 in zip(params, params2):
        torch.testing.assert_close(opt.state[p][TRACE_KEY], opt2.state[p2][TRACE_KEY])
    grads = _grads(7, params, 0.3)
    for p, p2, g in zip(params, params2, grads):
        p.grad, p2.grad = g.clone(), g.clone()
    opt.step(-1.2)
    opt2.step(-1.2)
    for p, p2 in zip(params, params2):
        torch.testing.assert_close(p, p2)


@pytest.mark.parametrize("grad_scale", [1.0, 1e-3])
def test_adaptive_obgd_matches_transcription(grad_scale: float) -> None:
    params = _params(8)
    opt = AdaptiveObGD(params, lr=0.5, gamma=0.95, lamda=0.7, kappa=2.0, beta2=0.99, eps=1e-8)
    w = _flat(params)
    z, v = np.zeros_like(w), np.zeros_like(w)
    scales = []
    for step in range(5):
        grads = _grads(10 + step, params, grad_scale)
        delta = [0.4, -2.0, 1e-3, 5.0, -0.2][step]
        for p, g in zip(params, grads):
            p.grad = g.clone()
        opt.step(delta)
        w, z, v, scale = adaptive_obgd_reference(w, z, v, _flat(grads), delta, 0.5, 0.95, 0.7, 2.0, 0.99, 1e-8)
        scales.append(scale)
        np.testing.assert_allclose(_flat(params), w, rtol=2e-4, atol=1e-5)
        assert opt.last_step_scale[0] == pytest.approx(scale, rel=1e-4)
    assert any(s < 1.0 for s in scales)
    state = opt.state_dict()
    assert all("second_moment" in s and TRACE_KEY in s for s in state["state"].values())


def test_adaptive_obgd_unclipped_branch() -> None:
    """With a tiny step size the bound M stays below 1: the plain RMSProp-normalized step is taken."""
    p = torch.nn.Parameter(torch.zeros(4))
    opt = AdaptiveObGD([p], lr=1e-4, gamma=0.0, lamda=0.0, kappa=2.0, beta2=0.5, eps=1e-8)
    p.grad = torch.tensor([1.0, -2.0, 0.5, 0.0])
    opt.step(0.5)
    assert opt.last_step_scale[0] == 1.0
    z = np.array([1.0, -2.0, 0.5, 0.0])
    v = 0.5 * (0.5 * z) ** 2
    np.testing.assert_allclose(p.detach().numpy(), 1e-4 * 0.5 * z / np.sqrt(v + 1e-8), rtol=1e-5)


def test_nonfinite_delta_leaves_weights_untouched() -> None:
    params = _params(9)
    opt = ObGD(params)
    before = _flat(params)
    for p, g in zip(params, _grads(1, params, 1.0)):
        p.grad = g
    opt.step(math.nan)
    np.testing.assert_array_equal(_flat(params), before)
    assert math.isnan(opt.last_step_scale[0])


@pytest.mark.parametrize("kwargs", [{"lr": -1.0}, {"lr": math.inf}, {"gamma": 1.5}, {"lamda": -0.1}, {"kappa": 0.0}])
def test_bad_hyperparameters_raise(kwargs) -> None:
    with pytest.raises(ValueError, match="Invalid"):
        ObGD(_params(0), **kwargs)


def test_trace_adam_and_sgd_follow_delta_z() -> None:
    p = torch.nn.Parameter(torch.zeros(2))
    sgd = TraceSGD([p], lr=0.1, gamma=0.0, lamda=0.0)
    p.grad = torch.tensor([1.0, -1.0])
    sgd.step(2.0)
    np.testing.assert_allclose(p.detach().numpy(), [0.2, -0.2], rtol=1e-6)  # w + α δ z
    q = torch.nn.Parameter(torch.zeros(2))
    adam = TraceAdam([q], lr=0.01)
    assert isinstance(adam, torch.optim.Adam)
    q.grad = torch.tensor([1.0, -1.0])
    adam.step(1.0)
    assert np.all(np.sign(q.detach().numpy()) == [1.0, -1.0])
    assert "exp_avg" in adam.state[q] and TRACE_KEY in adam.state[q]


def test_optimizer_names() -> None:
    assert get_stream_optimizer_class("ObGD") is ObGD
    assert get_stream_optimizer_class("AdaptiveObGD") is AdaptiveObGD
    with pytest.raises(ValueError, match="Unknown optimizer"):
        get_stream_optimizer_class("RMSprop")
    with pytest.raises(TypeError, match="reset_traces"):
        get_stream_optimizer_class(torch.optim.SGD)


@pytest.mark.parametrize("cls", [ObGD, AdaptiveObGD, TraceAdam, TraceSGD])
def test_deepcopy_and_pickle_keep_a_working_optimizer(cls) -> None:
    import pickle

    params = _params(3)
    for p in params:
        p.grad = torch.ones_like(p)
    opt = cls(params, lr=1e-3)
    opt.step(0.5)
    for clone in (copy.deepcopy(opt), pickle.loads(pickle.dumps(opt))):
        assert len(clone.last_step_scale) == len(clone.param_groups)
        assert TRACE_KEY in next(iter(clone.state.values()))


# ---------------------------------------------------------------------------------------------------------------
# Algorithm 2: bounding the effective step size with backtracking
# ---------------------------------------------------------------------------------------------------------------
def _backtracking_transcription(
    w: np.ndarray, z: np.ndarray, delta: float, error, alpha: float, beta: float, xi_max: float
) -> tuple[np.ndarray, float]:
    """The paper's Algorithm 2, literally (float64): w′ ← w + αδz; while (δ − δ(w′))/δ > ξ_max: α ← βα; w′ ← …"""
    w_new = w + alpha * delta * z
    while (delta - error(w_new)) / delta > xi_max:
        alpha = beta * alpha
        w_new = w + alpha * delta * z
    return w_new, alpha


@pytest.mark.parametrize("seed", range(4))
def test_backtracking_matches_algorithm_2(seed: int) -> None:
    from sb3_stream.common.optim import BacktrackingGD

    rng = np.random.default_rng(seed)
    x, target = rng.normal(size=6) * 3, float(rng.normal() * 10)  # a linear prediction q(x) = w·x
    w = torch.tensor(rng.normal(size=6), dtype=torch.float64, requires_grad=True)
    optimizer = BacktrackingGD([w], lr=1.0, gamma=0.9, lamda=0.5, xi_max=0.05, beta=0.5)
    z_ref = np.zeros(6)
    for _ in range(5):
        w0 = w.detach().numpy().copy()
        q = (w * torch.as_tensor(x)).sum()
        delta = target - float(q.detach())
        optimizer.zero_grad()
        q.backward()
        z_ref = 0.9 * 0.5 * z_ref + x  # z ← γλz + ∇q

        def error() -> float:
            with torch.no_grad():
                return target - float((w * torch.as_tensor(x)).sum())

        optimizer.step(delta, error=error)
        expected, alpha = _backtracking_transcription(w0, z_ref, delta, lambda v: target - float(v @ x), 1.0, 0.5, 0.05)
        np.testing.assert_allclose(w.detach().numpy(), expected, rtol=1e-12)
        assert optimizer.last_step_scale == [alpha]
        assert 0 < optimizer.last_effective_step_size <= 0.05
        assert optimizer.last_trace_norm[0] == pytest.approx(np.abs(z_ref).sum())
        assert alpha < 1.0  # a full step on this sample would overshoot (ξ ≫ 1 with |x| ~ 3)


def test_backtracking_checks_and_the_learn_loop() -> None:
    import gymnasium as gym

    from sb3_stream import StreamQ
    from sb3_stream.common.optim import BacktrackingGD

    w = torch.zeros(3, requires_grad=True)
    with pytest.raises(ValueError, match="needs error="):
        BacktrackingGD([w]).step(1.0)
    for kwargs in ({"xi_max": 0.0}, {"beta": 1.0}, {"max_backtracks": -1}):
        with pytest.raises(ValueError, match="Invalid"):
            BacktrackingGD([w], **kwargs)
    assert get_stream_optimizer_class("Backtracking") is BacktrackingGD
    # the learn loop passes the full error (target recomputed); the fused backend does not run this optimizer
    model = StreamQ("MlpPolicy", gym.make("CartPole-v1"), optimizer="Backtracking", seed=0)
    ratios: list[float] = []
    original = BacktrackingGD.step

    def recording_step(self, delta, reset=False, error=None):
        original(self, delta, reset=reset, error=error)
        ratios.append(self.last_effective_step_size)

    BacktrackingGD.step = recording_step  # type: ignore[method-assign]
    try:
        model.learn(600)
    finally:
        BacktrackingGD.step = original  # type: ignore[method-assign]
    assert model.learner_backend == "autograd" and len(ratios) == 600
    assert max(ratios) <= 0.05 + 1e-12  # (ξ < 0: the step moved the bootstrapped target more than the estimate)
    assert sum(1 for r in ratios if r != 0) > 500
    with pytest.raises(Exception, match="BacktrackingGD is not supported"):
        StreamQ("MlpPolicy", gym.make("CartPole-v1"), optimizer="Backtracking", backend="fused").learn(10)


def test_backtracking_is_refused_by_stream_ac() -> None:
    from sb3_stream import StreamAC

    with pytest.raises(ValueError, match="the critic has one, the actor does not"):
        StreamAC("MlpPolicy", "Pendulum-v1", optimizer="Backtracking")


def test_backtracking_accepts_anti_corrections_unless_xi_min() -> None:
    from sb3_stream.common.optim import BacktrackingGD

    def run(**kwargs) -> BacktrackingGD:
        w = torch.zeros(2, requires_grad=True)
        optimizer = BacktrackingGD([w], max_backtracks=4, **kwargs)
        (w.sum()).backward()
        optimizer.step(1.0, error=lambda: 2.0)  # every try doubles the error: ξ = −1
        return optimizer

    assert run().last_step_scale == [1.0]  # the paper's loop only bounds overshooting
    strict = run(xi_min=0.0)
    assert strict.last_step_scale == [0.5**4] and strict.last_effective_step_size == -1.0
    with pytest.raises(ValueError, match="Invalid xi_min"):
        BacktrackingGD([torch.zeros(1, requires_grad=True)], xi_min=0.1, xi_max=0.05)
