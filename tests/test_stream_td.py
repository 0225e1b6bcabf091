"""Tests of Stream TD(λ): known answers, cumulants, behaviour policies, the update, save/load, the ETT series."""

from __future__ import annotations

import copy
import os
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium import spaces
from helpers import BACKENDS, assert_tensors_close, traces, weights
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.env_util import make_vec_env

from sb3_stream import StreamQ, StreamTD
from sb3_stream.envs import ETTStreamEnv, ett_discounted_returns
from sb3_stream.stream_td import CumulantWrapper, StreamValuePolicy

ETT_CSV = os.path.join(os.path.dirname(__file__), "..", "..", "shared", "data", "ETTh2.csv")


class CycleEnv(gym.Env):
    """
    A deterministic cycle through ``K`` phases (one-hot observations); the reward on entering phase ``k``
    is ``c[k]``. Never terminates; truncated every ``T`` steps (bootstrapped, so values are unaffected).
    """

    def __init__(self, c: tuple[float, ...] = (1.0, 0.0, 2.0, 0.5), T: int = 1000) -> None:
        self.c = np.asarray(c, dtype=np.float64)
        self.K, self.T = len(c), T
        self.observation_space = spaces.Box(0.0, 1.0, (self.K,), np.float32)
        self.action_space = spaces.Discrete(2)
        self.raw_observations: list[np.ndarray] = []

    def _obs(self) -> np.ndarray:
        obs = np.zeros(self.K, np.float32)
        obs[self.phase] = 1.0
        self.raw_observations.append(obs)
        return obs

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        self.phase, self.t = 0, 0
        return self._obs(), {}

    def step(self, action: int) -> tuple[np.ndarray, float, bool, bool, dict]:
        self.phase = (self.phase + 1) % self.K
        self.t += 1
        return self._obs(), float(self.c[self.phase]), False, self.t >= self.T, {}


def cycle_values(c: np.ndarray, gamma: float) -> np.ndarray:
    """``v(k) = Σ_j γ^j c[(k + 1 + j) mod K] = Σ_{j<K} γ^j c[(k + 1 + j) mod K] / (1 − γ^K)``."""
    K = len(c)
    return np.array([sum(gamma**j * c[(k + 1 + j) % K] for j in range(K)) / (1 - gamma**K) for k in range(K)])


def phase_predictions(model: StreamTD, K: int) -> np.ndarray:
    return model.predict_value(np.eye(K, dtype=np.float32))  # the env's own observations


# ---------------------------------------------------------------------------------------------- known answers
def test_cycle_values_are_learned() -> None:
    """
    Budget 6,000 steps, γ = 0.9, paper defaults otherwise. True values (8.53, 9.48, 8.31, 8.68);
    measured max error 0.7% (fused) / 0.6% (autograd) of max |v|. Threshold: 2%.
    """
    env = CycleEnv()
    model = StreamTD("MlpPolicy", env, gamma=0.9, seed=0)
    model.learn(6000, log_interval=None)
    v = cycle_values(env.c, 0.9)
    error = np.abs(phase_predictions(model, env.K) - v).max()
    assert error < 0.02 * np.abs(v).max(), (phase_predictions(model, env.K), v)


def test_constant_cumulant_gives_c_over_one_minus_gamma() -> None:
    """Cumulant 2 at every step, γ = 0.99: G = 200. Budget 10,000 steps; measured 199.4 (0.3%); threshold 2%."""
    env = CycleEnv()
    model = StreamTD("MlpPolicy", env, cumulant=lambda obs, reward, info: 2.0, seed=0)
    model.learn(10_000, log_interval=None)
    predictions = phase_predictions(model, env.K)
    np.testing.assert_allclose(predictions, 200.0, rtol=0.02)
    # the cumulant replaced the reward below the reward scaling (so it was scaled like a reward): the
    # scaler's trace u ← γ(1−T)u + c saw every step and restarted at c = 2 on the last one (an episode end)
    assert model.reward_scaler is not None and model.reward_scaler.ret_rms.count == 10_000
    assert float(model.reward_scaler.returns[0]) == 2.0


# ---------------------------------------------------------------------------------------------- cumulants
def test_index_cumulant_equals_the_callable_one() -> None:
    runs = []
    for cumulant in (0, lambda obs, reward, info: float(obs[0])):
        model = StreamTD("MlpPolicy", CycleEnv(), cumulant=cumulant, seed=3)
        model.learn(300, log_interval=None)
        runs.append(model)
    assert_tensors_close(weights(runs[0]), weights(runs[1]), atol=0.0)
    # cumulant = first entry of the raw next observation: 1 on entering phase 0, like c = (1, 0, 0, 0)
    reference = StreamTD("MlpPolicy", CycleEnv(c=(1.0, 0.0, 0.0, 0.0)), seed=3)
    reference.learn(300, log_interval=None)
    assert_tensors_close(weights(runs[0]), weights(reference), atol=0.0)


def test_cumulant_sees_raw_terminal_observation_and_keeps_env_reward() -> None:
    seen: list[tuple[np.ndarray, float, dict]] = []

    def cumulant(obs: np.ndarray, reward: float, info: dict) -> float:
        seen.append((obs.copy(), reward, dict(info)))
        return float(obs[2])  # pole angle

    env = gym.make("CartPole-v1")
    model = StreamTD("MlpPolicy", env, cumulant=cumulant, seed=0)
    model.learn(100, log_interval=None)
    assert len(seen) == 100
    ends = [info for _, _, info in seen if "terminal_observation" in info]
    assert ends
    for obs, reward, info in seen:
        assert reward == 1.0 and info["env_reward"] == 1.0
        assert abs(obs[2]) < 0.5  # raw angles (radians), not normalized values
        if "terminal_observation" in info:
            np.testing.assert_array_equal(obs, info["terminal_observation"])
    assert isinstance(model.get_env().venv, CumulantWrapper)  # type: ignore[union-attr]


# ---------------------------------------------------------------------------------------------- behaviour policies
def test_callable_behavior_policy_sees_raw_observations() -> None:
    env = CycleEnv()
    seen: list[np.ndarray] = []

    def behavior(obs: np.ndarray) -> int:
        seen.append(obs.copy())
        return 1

    model = StreamTD("MlpPolicy", env, behavior_policy=behavior, seed=0)
    model.learn(50, log_interval=None)
    assert len(seen) == 50
    # the raw one-hot observations the env emitted (the normalized ones are not one-hot)
    for obs, raw in zip(seen, env.raw_observations):
        np.testing.assert_array_equal(obs, raw)


def test_sb3_model_behavior_policy_and_random_behavior() -> None:
    actor = StreamQ("MlpPolicy", "CartPole-v1", seed=0, policy_kwargs={"net_arch": [16]})
    actor.learn(200, log_interval=None)
    calls: list[np.ndarray] = []
    predict = actor.predict

    def logged_predict(obs: np.ndarray, *args: Any, **kwargs: Any) -> Any:
        calls.append(np.array(obs))
        assert kwargs.get("deterministic") is False
        return predict(obs, *args, **kwargs)

    actor.predict = logged_predict  # type: ignore[method-assign]
    env = RecordObservations(gym.make("CartPole-v1"))
    model = StreamTD("MlpPolicy", env, behavior_policy=actor, seed=0)
    model.learn(30, log_interval=None)
    assert len(calls) == 30
    # each call saw the raw observation acted on (a stream-x actor normalizes inside its policy)
    assert actor.get_vec_normalize_env() is None
    acted_on = [obs for obs, ended in env.observations if not ended]
    for call, raw in zip(calls, acted_on):
        np.testing.assert_array_equal(call, raw[None].astype(np.float32))
    # random behaviour (Discrete(2)): both actions, reproducible from the seed
    actions = []
    for _ in range(2):
        random_model = StreamTD("MlpPolicy", "CartPole-v1", seed=5)
        recorder = ActionRecorder()
        random_model.learn(100, callback=recorder, log_interval=None)
        actions.append(recorder.actions)
    assert actions[0] == actions[1] and set(actions[0]) == {0, 1}


class RecordObservations(gym.Wrapper):
    """Keeps every raw observation with a flag telling whether it ended an episode."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self.observations: list[tuple[np.ndarray, bool]] = []

    def reset(self, **kwargs: Any) -> Any:
        obs, info = self.env.reset(**kwargs)
        self.observations.append((obs.copy(), False))
        return obs, info

    def step(self, action: Any) -> Any:
        obs, reward, terminated, truncated, info = self.env.step(action)
        self.observations.append((obs.copy(), terminated or truncated))
        return obs, reward, terminated, truncated, info


class ActionRecorder(BaseCallback):
    def __init__(self) -> None:
        super().__init__()
        self.actions: list[int] = []

    def _on_step(self) -> bool:
        self.actions.append(int(self.locals["actions"][0]))
        return True


# ---------------------------------------------------------------------------------------------- update
@pytest.mark.parametrize("backend", BACKENDS)
def test_update_matches_algorithm_10(backend: str) -> None:
    """Each update equals a transcription of Algorithm 10 with ObGD written out (TD error with v̂(S′))."""
    model = StreamTD("MlpPolicy", gym.make("CartPole-v1"), seed=1, backend=backend, policy_kwargs={"net_arch": [32]})
    records: list[tuple[Any, ...]] = []
    original = model._stream_update

    def wrapper(obs, action, reward, next_obs, terminated, done, new_obs):  # type: ignore[no-untyped-def]
        net, z0 = copy.deepcopy(model.policy.q_net), traces(model)
        original(obs, action, reward, next_obs, terminated, done, new_obs)
        records.append((net, z0, obs.copy(), reward, next_obs.copy(), terminated, done, weights(model), traces(model)))

    model._stream_update = wrapper  # type: ignore[method-assign]
    model.learn(80, log_interval=None)
    gamma, lamda, kappa = 0.99, 0.8, 2.0
    for net, z0, obs, reward, next_obs, terminated, done, w_after, z_after in records:
        params = list(net.parameters())
        with torch.no_grad():
            v_next = 0.0 if terminated else float(net(torch.as_tensor(next_obs))[0, 0])
        v = net(torch.as_tensor(obs))[0, 0]
        delta = reward + gamma * v_next - float(v.detach())  # δ = R + γ v̂(S′) − v̂(S)
        grads = torch.autograd.grad(v, params)
        z = [gamma * lamda * zi + g for zi, g in zip(z0, grads)]  # z ← γλz + ∇v̂(S)
        bound = kappa * max(abs(delta), 1.0) * float(sum(zi.abs().sum() for zi in z))  # M = ακδ̄‖z‖₁ (α = 1)
        step = min(1.0 / bound, 1.0)
        assert_tensors_close(w_after, [p.detach() + step * delta * zi for p, zi in zip(params, z)])
        assert_tensors_close(z_after, [torch.zeros_like(zi) for zi in z] if done else z)
    assert any(r[5] for r in records)


def test_predictions_are_in_cumulant_units() -> None:
    model = StreamTD("MlpPolicy", CycleEnv(c=(10.0, 0.0, 30.0, 5.0)), seed=0)
    model.learn(500, log_interval=None)
    scaler = model.reward_scaler
    assert scaler is not None
    obs = np.eye(4, dtype=np.float32)  # the env's own observations: the policy normalizes them
    stats = model.policy.obs_normalizer.statistics
    with torch.no_grad():
        normalized = torch.as_tensor((obs - stats.mean) / np.sqrt(stats.var + 1e-8), dtype=torch.float32)
        raw = model.policy.q_net(normalized)[:, 0].numpy()
    sigma = np.sqrt(scaler.ret_rms.var + scaler.epsilon)
    assert sigma > 5.0
    np.testing.assert_allclose(model.predict_value(obs), raw * sigma, rtol=1e-6)
    assert np.shape(model.predict_value(obs[0])) == ()
    assert np.isfinite(model.last_prediction)
    with pytest.raises(NotImplementedError, match="predict_value"):
        model.predict(obs)
    with pytest.raises(ValueError, match="observation shape"):
        model.predict_value(np.zeros((2, 3), dtype=np.float32))


def test_cnn_value_policy_on_minatar() -> None:
    pytest.importorskip("minatar")
    from sb3_stream.common.torch_layers import MinAtarCNN
    from sb3_stream.envs import make_minatar_env

    model = StreamTD("CnnPolicy", make_minatar_env("breakout"), seed=0)
    assert isinstance(model.policy.q_net[0], MinAtarCNN)
    assert model.policy.q_net[-1].out_features == 1
    model.learn(50, log_interval=None)
    assert np.isfinite(model.last_prediction)


# ---------------------------------------------------------------------------------------------- save / load


def test_sb3_behavior_policy_is_not_saved(tmp_path: Any) -> None:
    actor = StreamQ("MlpPolicy", "CartPole-v1", seed=0, policy_kwargs={"net_arch": [16]})
    model = StreamTD("MlpPolicy", "CartPole-v1", behavior_policy=actor, seed=0, policy_kwargs={"net_arch": [16]})
    model.learn(20, log_interval=None)
    model.save(tmp_path / "td.zip")
    loaded = StreamTD.load(tmp_path / "td.zip", env=gym.make("CartPole-v1"))
    assert loaded.behavior_policy is None
    with pytest.raises(ValueError, match="behavior_policy"):
        loaded.learn(10)
    again = StreamTD.load(tmp_path / "td.zip", env=gym.make("CartPole-v1"), behavior_policy=actor)
    again.learn(10, log_interval=None)


def test_rejects_bad_input() -> None:
    with pytest.raises(TypeError, match="cumulant"):
        StreamTD("MlpPolicy", CycleEnv(), cumulant="OT")  # type: ignore[arg-type]
    with pytest.raises(TypeError, match="cumulant"):
        StreamTD("MlpPolicy", CycleEnv(), cumulant=True)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="cumulant index"):
        StreamTD("MlpPolicy", CycleEnv(), cumulant=4)
    with pytest.raises(TypeError, match="behavior_policy"):
        StreamTD("MlpPolicy", CycleEnv(), behavior_policy=3)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="multiple envs"):
        StreamTD("MlpPolicy", make_vec_env("CartPole-v1", n_envs=2))
    with pytest.raises(TypeError, match="StreamValuePolicy"):
        StreamTD(StreamQ.policy_aliases["MlpPolicy"], "CartPole-v1")
    # any action space works (the behaviour policy acts)
    model = StreamTD("MlpPolicy", "Pendulum-v1", seed=0, policy_kwargs={"net_arch": [8]})
    assert isinstance(model.policy, StreamValuePolicy)
    model.learn(20, log_interval=None)


# ---------------------------------------------------------------------------------------------- ETT
@pytest.mark.slow
@pytest.mark.skipif(not os.path.isfile(ETT_CSV), reason="ETTh2.csv not found in ../shared/data")
def test_ett_prediction_improves() -> None:
    """
    ETTh2 (17,418 steps, one pass), paper settings (γ = 0.99, λ = 0.8, β = 0.999 memory traces,
    bias-corrected as in the official code). Online predictions (before each update) against the true
    discounted return; the last 459 steps, whose true return is truncated by the end of the data, are left out.
    Measured (seed 0): MAE 1375 on the first 500 steps, 271 (fused) / 272 (autograd) on the last 500;
    on the last 1,000 the MAE is 8.3% / 8.5% of the mean true return (uncorrected traces: 881, 282 / 285,
    8.9% / 8.4%). Thresholds: end MAE ≤ 0.5 × start MAE, and the last-1,000 MAE ≤ 15% of the mean true
    return. (After its first ~1,000 steps the error stays at 5–15% of the return: the hourly ETTh2 makes
    γ = 0.99 a 4-day horizon.)
    """

    class Predictions(BaseCallback):
        def __init__(self) -> None:
            super().__init__()
            self.values: list[float] = []

        def _on_step(self) -> bool:
            self.values.append(self.model.last_prediction)  # type: ignore[attr-defined]
            return True

    env = ETTStreamEnv(ETT_CSV)
    model = StreamTD("MlpPolicy", env, seed=0)
    recorder = Predictions()
    model.learn(env.n_steps, callback=recorder, log_interval=None)
    predictions = np.asarray(recorder.values)
    returns = ett_discounted_returns(env.cumulants, 0.99)
    assert len(predictions) == len(returns) == env.n_steps
    error = np.abs(predictions - returns)
    end = len(error) - 459
    start_mae, end_mae = error[:500].mean(), error[end - 500 : end].mean()
    assert end_mae <= 0.5 * start_mae, (start_mae, end_mae)
    assert error[end - 1000 : end].mean() <= 0.15 * returns[end - 1000 : end].mean()
