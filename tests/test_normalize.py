"""Welford statistics, reward scaling and the time feature of StreamNormalize."""

from __future__ import annotations

import pickle

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize, sync_envs_normalization

from sb3_stream.common.normalize import NonFiniteInputError, StreamNormalize, WelfordMeanVar


def test_welford_matches_numpy_sample_statistics() -> None:
    rng = np.random.default_rng(0)
    stream = rng.normal(3.0, 2.5, size=(500, 4)) * np.array([1, 10, 0.1, 1000])
    stats = WelfordMeanVar((4,))
    assert np.all(stats.var == 1.0)  # the paper's value before two samples
    stats.update_one(stream[0])
    assert np.all(stats.var == 1.0)
    for n in range(1, len(stream)):
        stats.update_one(stream[n])
        if n in (1, 2, 10, 499):
            np.testing.assert_allclose(stats.mean, stream[: n + 1].mean(axis=0), rtol=1e-10)
            np.testing.assert_allclose(stats.var, stream[: n + 1].var(axis=0, ddof=1), rtol=1e-9)
    assert stats.count == 500


class ScriptedEnv(gym.Env):
    """Observations and rewards from a fixed script; episodes of ``length`` steps."""

    def __init__(self, obs: np.ndarray, rewards: np.ndarray, length: int, truncate: bool = False) -> None:
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, obs.shape[1:], np.float64)
        self.action_space = gym.spaces.Discrete(2)
        self.obs, self.rewards, self.length, self.truncate = obs, rewards, length, truncate
        self.i = 0
        self.t = 0

    def reset(self, *, seed=None, options=None):
        self.t = 0
        o = self.obs[self.i]
        self.i += 1
        return o, {}

    def step(self, action):
        o, r = self.obs[self.i], self.rewards[self.i]
        self.i += 1
        self.t += 1
        end = self.t >= self.length
        return o, r, end and not self.truncate, end and self.truncate, {}


def test_observation_normalization_and_reward_scaling_follow_the_paper() -> None:
    rng = np.random.default_rng(1)
    obs = rng.normal(size=(60, 3)) * 5 + 2
    rewards = rng.normal(size=60) * 3
    venv = StreamNormalize(DummyVecEnv([lambda: ScriptedEnv(obs, rewards, length=7)]), gamma=0.9, time_feature=False)
    seen = []  # raw observations in the order the paper's algorithm sees them
    u, returns = 0.0, []
    first = venv.reset()
    seen.append(obs[0])
    np.testing.assert_allclose(first[0], (obs[0] - obs[0]) / np.sqrt(1 + 1e-8), atol=1e-6)
    for _ in range(1, 40):
        new_obs, r, dones, infos = venv.step(np.array([0]))
        # the observation of this step updates the statistics first, then is normalized
        if dones[0]:
            seen.append(obs[len(seen)])  # terminal observation
            terminal = infos[0]["terminal_observation"]
            ref = np.array(seen)
            var = ref.var(axis=0, ddof=1)
            np.testing.assert_allclose(terminal, (ref[-1] - ref.mean(0)) / np.sqrt(var + 1e-8), rtol=1e-5, atol=1e-5)
        seen.append(obs[len(seen)])
        ref = np.array(seen)
        var = ref.var(axis=0, ddof=1)
        np.testing.assert_allclose(new_obs[0], (ref[-1] - ref.mean(0)) / np.sqrt(var + 1e-8), rtol=1e-5, atol=1e-5)
        # u ← γ(1−T)u + r with T this step's done flag; r / sqrt(var(u) + ε) with the unbiased variance
        raw_r = rewards[len(seen) - 1 - (1 if dones[0] else 0)]
        u = 0.9 * (1.0 - float(dones[0])) * u + raw_r
        returns.append(u)
        var_u = np.var(returns, ddof=1) if len(returns) >= 2 else 1.0
        assert r[0] == pytest.approx(raw_r / np.sqrt(var_u + 1e-8), rel=1e-5)


def test_time_feature_spans_minus_half_to_half() -> None:
    env = DummyVecEnv([lambda: gym.make("CartPole-v1", max_episode_steps=4)])
    venv = StreamNormalize(env, norm_obs=False, norm_reward=False)
    assert venv.time_feature and venv.max_episode_steps == 4
    assert venv.observation_space.shape == (5,)
    first = venv.reset()
    assert first[0, -1] == -0.5
    values = []
    for _ in range(4):
        obs, _, dones, infos = venv.step(np.array([0]))
        values.append(obs[0, -1])
    if dones[0] and infos[0].get("TimeLimit.truncated"):
        assert infos[0]["terminal_observation"][-1] == pytest.approx(0.5)
        assert obs[0, -1] == -0.5
    assert values[:3] == pytest.approx([-0.25, 0.0, 0.25])
    no_limit = StreamNormalize(DummyVecEnv([lambda: ScriptedEnv(np.zeros((9, 2)), np.zeros(9), 3)]))
    assert not no_limit.time_feature
    with pytest.raises(ValueError, match="time limit"):
        StreamNormalize(DummyVecEnv([lambda: ScriptedEnv(np.zeros((9, 2)), np.zeros(9), 3)]), time_feature=True)


def test_is_a_vecnormalize_that_syncs_and_pickles(tmp_path) -> None:
    train = StreamNormalize(DummyVecEnv([lambda: gym.make("Pendulum-v1")]))
    evaluation = StreamNormalize(DummyVecEnv([lambda: gym.make("Pendulum-v1")]), training=False, norm_reward=False)
    assert isinstance(train, VecNormalize)
    train.reset()
    for _ in range(20):
        train.step(np.array([[0.5]]))
    sync_envs_normalization(train, evaluation)
    np.testing.assert_array_equal(evaluation.obs_rms.mean, train.obs_rms.mean)
    path = tmp_path / "vecnormalize.pkl"
    train.save(str(path))
    loaded = StreamNormalize.load(str(path), DummyVecEnv([lambda: gym.make("Pendulum-v1")]))
    np.testing.assert_array_equal(loaded.obs_rms.p, train.obs_rms.p)
    assert loaded.ret_rms.count == train.ret_rms.count
    np.testing.assert_array_equal(loaded.returns, train.returns)
    pickle.dumps(loaded)


class NaNEnv(ScriptedEnv):
    pass


def test_non_finite_inputs_raise() -> None:
    obs = np.zeros((5, 2))
    obs[2, 1] = np.nan
    venv = StreamNormalize(DummyVecEnv([lambda: ScriptedEnv(obs, np.zeros(5), 10)]), time_feature=False)
    venv.reset()
    venv.step(np.array([0]))
    with pytest.raises(NonFiniteInputError, match="observation"):
        venv.step(np.array([0]))
    rewards = np.array([0.0, np.inf, 0.0, 0.0, 0.0])
    venv = StreamNormalize(DummyVecEnv([lambda: ScriptedEnv(np.zeros((5, 2)), rewards, 10)]), time_feature=False)
    venv.reset()
    with pytest.raises(NonFiniteInputError, match="reward"):
        venv.step(np.array([0]))


def test_stream_vec_env_matches_dummy_vec_env() -> None:
    from sb3_stream.common.vec_env import StreamVecEnv

    def make():
        return gym.make("CartPole-v1", max_episode_steps=15)

    lean, ref = StreamVecEnv([make]), DummyVecEnv([make])
    lean.seed(3)
    ref.seed(3)
    np.testing.assert_array_equal(lean.reset(), ref.reset())
    rng = np.random.default_rng(0)
    n_done = 0
    for _ in range(80):
        action = rng.integers(2, size=1)
        o1, r1, d1, i1 = lean.step(action)
        o2, r2, d2, i2 = ref.step(action)
        np.testing.assert_array_equal(o1, o2)
        np.testing.assert_array_equal(r1, r2)
        np.testing.assert_array_equal(d1, d2)
        assert o1.dtype == o2.dtype and r1.dtype == r2.dtype
        assert i1[0]["TimeLimit.truncated"] == i2[0]["TimeLimit.truncated"]
        if d1[0]:
            n_done += 1
            np.testing.assert_array_equal(i1[0]["terminal_observation"], i2[0]["terminal_observation"])
    assert n_done >= 3
