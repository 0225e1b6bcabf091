"""
The ablation switches of the paper (Sec. 4.4) really change the component they name, both as
constructor arguments and through the zoo configs / grid files that use them.
"""

from __future__ import annotations

import contextlib
import io
import math
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch
from stable_baselines3.common.vec_env import unwrap_vec_normalize

from sb3_stream import AdaptiveObGD, ObGD, StreamAC, StreamQ, StreamSARSA
from sb3_stream.common.layers import LayerNormLeakyReLU, LeakyReLU
from sb3_stream.common.normalize import StreamNormalize, VecScaleReward, VecTimeFeature
from sb3_stream.common.optim import TRACE_KEY
from sb3_stream.experiments import GRIDS_DIR
from sb3_stream.experiments.sweep import load_grid
from sb3_stream.zoo import ensure_env_registered, install
from sb3_stream.zoo.manager import make_manager

#: (algorithm, a small env it supports)
CASES = [(StreamAC, "Pendulum-v1"), (StreamAC, "CartPole-v1"), (StreamQ, "CartPole-v1"), (StreamSARSA, "CartPole-v1")]
IDS = [f"{cls.__name__}-{env}" for cls, env in CASES]


def make(cls: type, env_id: str, **kwargs: Any) -> Any:
    kwargs.setdefault("backend", "autograd")
    return cls("MlpPolicy", env_id, seed=0, **kwargs)


def first_hidden(model: Any) -> tuple[torch.nn.Linear, torch.nn.Module]:
    """The first Linear layer of the policy and the activation module that follows it."""
    leaves = [m for m in model.policy.modules() if not list(m.children())]
    index = next(i for i, m in enumerate(leaves) if isinstance(m, torch.nn.Linear))
    return leaves[index], leaves[index + 1]


def linear_layers(model: Any) -> list[torch.nn.Linear]:
    return [m for m in model.policy.modules() if isinstance(m, torch.nn.Linear)]


# ---------------------------------------------------------------------------------------------- LayerNorm
@pytest.mark.parametrize(("cls", "env_id"), CASES, ids=IDS)
def test_layer_norm_switch(cls: type, env_id: str) -> None:
    with_ln = make(cls, env_id)
    assert any(isinstance(m, LayerNormLeakyReLU) for m in with_ln.policy.modules())
    without = make(cls, env_id, layer_norm=False)
    assert not any(isinstance(m, LayerNormLeakyReLU) for m in without.policy.modules())
    assert any(isinstance(m, LeakyReLU) for m in without.policy.modules())
    # same (dense: with 90% sparsity a 4-input layer starts all zero) weights, different hidden activations
    with_ln, without = make(cls, env_id, sparse_init=False), make(cls, env_id, sparse_init=False, layer_norm=False)
    without.policy.load_state_dict(with_ln.policy.state_dict())
    (linear_ln, act_ln), (linear_plain, act_plain) = first_hidden(with_ln), first_hidden(without)
    x = torch.randn(1, linear_ln.in_features, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        a_ln, a_plain = act_ln(linear_ln(x)), act_plain(linear_plain(x))
        assert not torch.allclose(a_ln, a_plain)
        pre = linear_ln(x)
        torch.testing.assert_close(
            a_ln, torch.nn.functional.leaky_relu((pre - pre.mean()) / (pre.var(unbiased=False) + 1e-5).sqrt(), 0.01)
        )


def test_layer_norm_switch_on_the_minatar_network() -> None:
    pytest.importorskip("minatar")
    from sb3_stream.envs import make_minatar_env

    model = StreamQ("CnnPolicy", make_minatar_env("MinAtar/Breakout-v1"), layer_norm=False, backend="autograd")
    assert not any(isinstance(m, LayerNormLeakyReLU) for m in model.policy.modules())


# ---------------------------------------------------------------------------------------------- SparseInit
@pytest.mark.parametrize(("cls", "env_id"), CASES, ids=IDS)
def test_sparse_init_switch(cls: type, env_id: str) -> None:
    sparse = make(cls, env_id)
    for layer in linear_layers(sparse):
        fan_in = layer.weight.shape[1]
        zeros_per_unit = (layer.weight == 0).sum(dim=1)
        assert torch.all(zeros_per_unit == math.ceil(0.9 * fan_in)), layer
        assert torch.all(layer.bias == 0)
    dense = make(cls, env_id, sparse_init=False)
    for layer in linear_layers(dense):
        fan_in = layer.weight.shape[1]
        assert float((layer.weight == 0).float().mean()) < 0.01, layer
        assert float(layer.weight.detach().abs().max()) <= 1.0 / math.sqrt(fan_in) + 1e-7  # LeCun uniform bound


# ---------------------------------------------------------------------------------------------- optimizers
@pytest.mark.parametrize(("cls", "env_id"), CASES, ids=IDS)
def test_adam_switch_updates_through_adam_state(cls: type, env_id: str) -> None:
    model = make(
        cls, env_id, optimizer="Adam", learning_rate=1e-3, optimizer_kwargs={"betas": (0.9, 0.999), "eps": 1e-4}
    )
    optimizer = model.policy.optimizer
    assert isinstance(optimizer, torch.optim.Adam) and not isinstance(optimizer, ObGD)
    assert optimizer.defaults["eps"] == 1e-4 and tuple(optimizer.defaults["betas"]) == (0.9, 0.999)
    before = [p.detach().clone() for p in model.policy.parameters()]
    model.learn(20)
    after = list(model.policy.parameters())
    assert any(not torch.equal(b, a) for b, a in zip(before, after))
    states = [optimizer.state[p] for p in model.policy.parameters() if p in optimizer.state]
    assert states and all({"exp_avg", "exp_avg_sq", "step"} <= set(s) for s in states)
    assert any(float(s["exp_avg_sq"].abs().sum()) > 0 for s in states)
    assert all(TRACE_KEY in s for s in states)  # the classic algorithms keep their eligibility traces


@pytest.mark.parametrize(("cls", "env_id"), CASES, ids=IDS)
def test_obgd_is_the_default_and_adaptive_obgd_has_second_moments(cls: type, env_id: str) -> None:
    default = make(cls, env_id)
    assert type(default.policy.optimizer) is ObGD
    model = make(cls, env_id, optimizer="AdaptiveObGD")
    optimizer = model.policy.optimizer
    assert isinstance(optimizer, AdaptiveObGD)
    model.learn(20)
    states = [optimizer.state[p] for p in model.policy.parameters()]
    assert all("second_moment" in s for s in states)
    assert any(float(s["second_moment"].sum()) > 0 for s in states)
    assert not any("exp_avg" in s for s in states)


# ---------------------------------------------------------------------------------------------- normalization
@pytest.mark.parametrize(("cls", "env_id"), CASES, ids=IDS)
def test_normalization_switches(cls: type, env_id: str) -> None:
    raw = gym.make(env_id)
    raw_obs, _ = raw.reset(seed=0)

    off = make(cls, env_id, normalize_observations=False, scale_rewards=False, time_feature=False)
    assert not isinstance(off.env, (VecScaleReward, VecTimeFeature))
    off.env.seed(0)
    np.testing.assert_array_equal(off.env.reset()[0], raw_obs)
    assert not off.policy.obs_normalizer.enabled
    x = torch.as_tensor(raw_obs[None])
    torch.testing.assert_close(off.policy.obs_normalizer(x), x.float(), rtol=0, atol=0)  # the identity

    # the time feature alone: the observation is the raw one plus t/T − ½
    timed = make(cls, env_id, normalize_observations=False, scale_rewards=False, time_feature=True)
    assert isinstance(timed.env, VecTimeFeature) and timed.policy.obs_normalizer.time_feature
    timed.env.seed(0)
    obs = timed.env.reset()[0]
    np.testing.assert_array_equal(obs[:-1], raw_obs)
    assert obs[-1] == pytest.approx(-0.5)

    on = make(cls, env_id)
    assert isinstance(on.env, VecScaleReward) and on.policy.obs_normalizer.enabled
    on.learn(50)
    assert on.reward_scaler.ret_rms.count == 50 and int(on.policy.obs_normalizer.count) > 50
    normalized = on.policy.obs_normalizer(torch.as_tensor(raw_obs[None]))
    assert not np.allclose(normalized.numpy()[0, : raw_obs.shape[0]], raw_obs)
    assert unwrap_vec_normalize(on.env) is None


def test_reward_scaling_switch_changes_the_rewards_only() -> None:
    from stable_baselines3.common.env_util import make_vec_env

    def rewards(scale: bool) -> np.ndarray:
        venv = make_vec_env("Pendulum-v1", n_envs=1, seed=3)
        wrapped = StreamNormalize(venv, norm_obs=False, norm_reward=scale, time_feature=False)
        wrapped.reset()
        rng = np.random.default_rng(0)
        return np.array([wrapped.step(rng.uniform(-2, 2, (1, 1)).astype(np.float32))[1][0] for _ in range(30)])

    np.testing.assert_allclose(rewards(False), _raw_pendulum_rewards(), rtol=1e-5)
    assert not np.allclose(rewards(True), rewards(False))


def _raw_pendulum_rewards() -> np.ndarray:
    from stable_baselines3.common.env_util import make_vec_env

    venv = make_vec_env("Pendulum-v1", n_envs=1, seed=3)
    venv.reset()
    rng = np.random.default_rng(0)
    return np.array([venv.step(rng.uniform(-2, 2, (1, 1)).astype(np.float32))[1][0] for _ in range(30)])


# ---------------------------------------------------------------------------------------------- traces
@pytest.mark.parametrize(("cls", "env_id"), CASES, ids=IDS)
def test_lambda_zero_trace_is_the_last_gradient(cls: type, env_id: str) -> None:
    steps = 4  # no episode ends this early on these envs with these seeds (checked below)
    # greedy Q / SARSA actions: no Watkins cut, so with λ > 0 the trace keeps the earlier gradients
    greedy = {} if cls is StreamAC else {"exploration_initial_eps": 0.0, "exploration_final_eps": 0.0}
    model = make(cls, env_id, lamda=0.0, **greedy)
    model.learn(steps)
    assert model._episode_num == 0
    params = list(model.policy.parameters())
    optimizer = model.policy.optimizer
    with_grad = [p for p in params if p.grad is not None]
    assert with_grad
    for p in params:
        trace = optimizer.state[p][TRACE_KEY]
        expected = p.grad if p.grad is not None else torch.zeros_like(p)
        torch.testing.assert_close(trace, expected, rtol=0, atol=0)

    decayed = make(cls, env_id, **greedy)
    decayed.learn(steps)
    assert decayed._episode_num == 0
    differs = [
        not torch.equal(decayed.policy.optimizer.state[p][TRACE_KEY], p.grad)
        for p in decayed.policy.parameters()
        if p.grad is not None
    ]
    assert any(differs)  # with λ = 0.8 the trace also holds the decayed earlier gradients


# ---------------------------------------------------------------------------------------------- zoo / grids
def _zoo_model(algo: str, env_id: str, tmp_path: Path, hyperparams: dict[str, Any]) -> tuple[Any, Any]:
    install()
    ensure_env_registered(env_id)
    hyperparams = {"backend": "autograd", **hyperparams}
    manager = make_manager(algo, env_id, str(tmp_path), hyperparams=hyperparams, n_timesteps=100)
    with contextlib.redirect_stdout(io.StringIO()):
        model, _ = manager.setup_experiment()
    return model, manager


def _components(model: Any) -> dict[str, Any]:
    assert unwrap_vec_normalize(model.env) is None  # the stream models normalize inside their policies
    weights = [m.weight for m in linear_layers(model)]
    return {
        "optimizer": type(model.policy.optimizer).__name__,
        "lr": model.policy.optimizer.param_groups[0]["lr"],
        "lamda": model.policy.optimizer.param_groups[0]["lamda"],
        "layer_norm": any(isinstance(m, LayerNormLeakyReLU) for m in model.policy.modules()),
        "sparse": float(np.mean([float((w == 0).float().mean()) for w in weights])) > 0.8,
        "norm_obs": model.policy.obs_normalizer.enabled,
        "norm_reward": isinstance(model.env, VecScaleReward),
    }


STREAM = {
    "optimizer": "ObGD",
    "lr": 1.0,
    "lamda": 0.8,
    "layer_norm": True,
    "sparse": True,
    "norm_obs": True,
    "norm_reward": True,
}
CLASSIC = {
    "optimizer": "TraceAdam",
    "lamda": 0.8,
    "layer_norm": False,
    "sparse": False,
    "norm_obs": False,
    "norm_reward": False,
}
EXPECTED = {
    "stream_ac": STREAM,
    "stream_ac-adam": {**STREAM, "optimizer": "TraceAdam", "lr": 1e-7},
    "stream_ac-no_normalization": {**STREAM, "norm_obs": False, "norm_reward": False},
    "stream_ac-no_layernorm": {**STREAM, "layer_norm": False},
    "stream_ac-no_sparseinit": {**STREAM, "sparse": False},
    "classic_ac": {**CLASSIC, "lr": 1e-7},
    "stream_ac-lambda0": {**STREAM, "lamda": 0.0},
    "classic_ac-lambda0": {**CLASSIC, "lr": 1e-7, "lamda": 0.0},
}


@pytest.mark.parametrize("grid", ["ablation_stream_ac.yml", "eligibility_traces.yml"])
def test_ablation_grids_build_the_named_variants(grid: str, tmp_path: Path) -> None:
    runs = {run.config: run for run in load_grid(GRIDS_DIR / grid) if run.seed == 0 and run.env_id == "Hopper-v4"}
    assert set(runs) <= set(EXPECTED) and len(runs) >= 4
    for name, run in runs.items():
        model, _ = _zoo_model(run.algo, "Hopper-v4", tmp_path / name, run.hyperparams)
        components = _components(model)
        for key, value in EXPECTED[name].items():
            assert components[key] == pytest.approx(value), (name, key, components)
        model.env.close()


@pytest.mark.parametrize("algo", ["classic_q", "classic_sarsa"])
def test_classic_q_configs_are_adam_without_stream_components(algo: str, tmp_path: Path) -> None:
    model, _ = _zoo_model(algo, "CartPole-v1", tmp_path, {})
    components = _components(model)
    assert components == {**CLASSIC, "lr": pytest.approx(1e-5)}
    assert model.policy.optimizer.defaults["eps"] == 1e-4
