"""
Save / load of every algorithm with both backends: the zip file carries everything a model learns (weights,
observation statistics, traces, optimizer state, reward scaling, counters, exploration generator and its
buffered draws), so a loaded model predicts the same and trains on exactly as the original does.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch
from helpers import assert_same_snapshot, snapshot

from sb3_stream import StreamAC, StreamQ, StreamSARSA, StreamTD
from sb3_stream.common.base import StreamAlgorithm


@dataclass(frozen=True)
class Case:
    """One algorithm on one environment."""

    cls: type[StreamAlgorithm]
    env_id: str
    kwargs: dict[str, Any] = field(default_factory=dict)

    def make(self, backend: str, seed: int = 3) -> StreamAlgorithm:
        return self.cls("MlpPolicy", gym.make(self.env_id), seed=seed, backend=backend, **self.kwargs)


SMALL = {"policy_kwargs": {"net_arch": [32, 32]}}
CASES = {
    "StreamAC-gaussian": Case(StreamAC, "Pendulum-v1"),
    "StreamAC-softmax": Case(StreamAC, "CartPole-v1"),
    "StreamAC-adaptive": Case(StreamAC, "Pendulum-v1", {"optimizer": "AdaptiveObGD"}),
    "StreamQ": Case(StreamQ, "CartPole-v1", SMALL),
    "StreamSARSA": Case(StreamSARSA, "CartPole-v1", SMALL),
    "StreamTD": Case(StreamTD, "CartPole-v1", {"cumulant": 1, **SMALL}),
}


def predictions(model: StreamAlgorithm, obs: np.ndarray) -> np.ndarray:
    """What the model outputs for raw observations: greedy / mean actions, or the predictions of Stream TD."""
    if isinstance(model, StreamTD):
        return model.predict_value(obs)
    return model.predict(obs, deterministic=True)[0]


def raw_observations(model: StreamAlgorithm, n: int = 16) -> np.ndarray:
    space = model.observation_space
    return np.random.default_rng(1).normal(size=(n, *space.shape)).astype(np.float32)  # type: ignore[misc]


@pytest.mark.parametrize("name", list(CASES))
def test_save_load_round_trip(tmp_path: Path, name: str, backend: str) -> None:
    case = CASES[name]
    model = case.make(backend)
    model.learn(333, log_interval=None)
    model.save(tmp_path / "model.zip")
    loaded = case.cls.load(tmp_path / "model.zip", env=gym.make(case.env_id), backend=backend)

    assert type(loaded) is case.cls
    assert_same_snapshot(snapshot(loaded), snapshot(model))
    norm = loaded.obs_normalizer
    assert int(norm.count) == int(model.obs_normalizer.count) > 333  # (terminal observations count too)
    for attribute in ("num_timesteps", "_episode_num", "_n_updates", "uses_time_feature", "time_limit"):
        assert getattr(loaded, attribute) == getattr(model, attribute), attribute
    assert loaded.rng.bit_generator.state == model.rng.bit_generator.state
    assert loaded.reward_scaler is not None and model.reward_scaler is not None
    assert loaded.reward_scaler.ret_rms.count == model.reward_scaler.ret_rms.count == 333
    assert float(loaded.reward_scaler.ret_rms.p) == float(model.reward_scaler.ret_rms.p)
    np.testing.assert_array_equal(loaded.reward_scaler.returns, model.reward_scaler.returns)
    obs = raw_observations(model)
    np.testing.assert_array_equal(predictions(loaded, obs), predictions(model, obs))

    # training goes on exactly as the original's (same fresh environment for both)
    model.set_env(gym.make(case.env_id))
    for m in (model, loaded):
        m.get_env().seed(7)  # type: ignore[union-attr]
        m.learn(150, reset_num_timesteps=False, log_interval=None)
    assert_same_snapshot(snapshot(loaded), snapshot(model))
    assert loaded.num_timesteps == model.num_timesteps == 483
    np.testing.assert_array_equal(predictions(loaded, obs), predictions(model, obs))


def test_algorithm_specific_state_is_saved(tmp_path: Path) -> None:
    """Stream Q's ε, SARSA's next action, Stream TD's cumulant and random behaviour generator."""
    q = CASES["StreamQ"].make("auto")
    q.learn(200, log_interval=None)
    q.save(tmp_path / "q.zip")
    assert StreamQ.load(tmp_path / "q.zip").exploration_rate == q.exploration_rate  # type: ignore[attr-defined]

    sarsa = CASES["StreamSARSA"].make("auto")
    sarsa.learn(250, log_interval=None)
    sarsa.save(tmp_path / "sarsa.zip")
    loaded_sarsa = StreamSARSA.load(tmp_path / "sarsa.zip")
    assert sarsa._next_action is not None and tuple(loaded_sarsa._next_action) == sarsa._next_action  # type: ignore[attr-defined, arg-type]

    td = CASES["StreamTD"].make("auto")
    td.learn(200, log_interval=None)
    td.save(tmp_path / "td.zip")
    loaded_td = StreamTD.load(tmp_path / "td.zip", env=gym.make("CartPole-v1"))
    assert loaded_td.cumulant == 1
    assert (
        loaded_td._random_action_space.np_random.bit_generator.state
        == td._random_action_space.np_random.bit_generator.state  # type: ignore[attr-defined]
    )


@pytest.mark.parametrize("name", ["StreamAC-gaussian", "StreamAC-softmax", "StreamQ", "StreamTD"])
def test_policy_alone_saves_and_loads(tmp_path: Path, name: str) -> None:
    """``policy.save`` / ``PolicyClass.load`` carry the observation statistics: the same outputs on raw inputs."""
    model = CASES[name].make("auto")
    model.learn(100, log_interval=None)
    model.policy.save(tmp_path / "policy.pth")
    policy = type(model.policy).load(tmp_path / "policy.pth")
    obs = raw_observations(model)
    if isinstance(model, StreamTD):
        with torch.no_grad():
            expected = model.policy.predict_values(torch.as_tensor(obs))  # type: ignore[operator]
            np.testing.assert_array_equal(policy.predict_values(torch.as_tensor(obs)), expected)  # type: ignore[operator]
    else:
        np.testing.assert_array_equal(policy.predict(obs, deterministic=True)[0], predictions(model, obs))
    assert policy.optimizer.param_groups[0]["lr"] == 1.0
