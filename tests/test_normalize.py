"""Welford statistics, reward scaling and the time feature of StreamNormalize."""

from __future__ import annotations

import pickle

import gymnasium as gym
import numpy as np
import pytest
import torch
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


class BoolGridEnv(gym.Env):
    """Random boolean grids (MinAtar's raw observation type), or the same grids as float32 (``as_float``)."""

    def __init__(self, as_float: bool = False) -> None:
        dtype = np.float32 if as_float else np.bool_
        self.observation_space = gym.spaces.Box(0, 1, (3, 4), dtype)
        self.action_space = gym.spaces.Discrete(2)
        self.dtype, self.rng, self.t = dtype, np.random.default_rng(0), 0

    def _obs(self) -> np.ndarray:
        return (self.rng.random((3, 4)) < 0.3).astype(self.dtype)

    def reset(self, *, seed=None, options=None):
        self.t = 0
        return self._obs(), {}

    def step(self, action):
        self.t += 1
        obs = self._obs()
        return obs, float(obs.sum()) - float(action), self.t >= 25, False, {}


@pytest.mark.parametrize("algo", ["StreamAC", "StreamQ"])
def test_boolean_observations_are_normalized_as_numbers(algo: str, backend: str) -> None:
    """A Box of bools (MinAtar's raw grids) trains exactly as the same grids given as float32 0/1."""
    import sb3_stream

    models = [
        getattr(sb3_stream, algo)("MlpPolicy", BoolGridEnv(as_float), seed=3, backend=backend, time_feature=False)
        for as_float in (False, True)
    ]
    for model in models:
        model.learn(120)
    for a, b in zip(models[0].policy.state_dict().values(), models[1].policy.state_dict().values(), strict=True):
        assert torch.equal(a, b)
    grid = BoolGridEnv().reset()[0]
    actions = [model.predict(obs, deterministic=True)[0] for model, obs in zip(models, (grid, grid.astype(np.float32)))]
    assert actions[0] == actions[1]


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


# ---------------------------------------------------------------------------------------------------------------
# Per-frame statistics: each frame normalized once as it arrives, before stacking (the official code's order)
# ---------------------------------------------------------------------------------------------------------------
class FrameEnv(gym.Env):
    """Random ``(6, 5)`` uint8 frames, episodes of 3–9 steps; some episodes end by truncation."""

    def __init__(self, seed: int = 0) -> None:
        self.observation_space = gym.spaces.Box(0, 255, (6, 5), np.uint8)
        self.action_space = gym.spaces.Discrete(2)
        self.rng = np.random.default_rng(seed)
        self.t, self.length = 0, 0

    def _frame(self) -> np.ndarray:
        return self.rng.integers(0, 256, (6, 5), dtype=np.uint8)

    def reset(self, *, seed=None, options=None):
        self.t, self.length = 0, int(self.rng.integers(3, 10))
        return self._frame(), {}

    def step(self, action):
        self.t += 1
        end = self.t >= self.length
        truncated = end and self.length % 2 == 0
        return self._frame(), float(action), end and not truncated, truncated, {}


def _frame_stack_env(seed: int = 0) -> gym.Env:
    return gym.wrappers.FrameStackObservation(FrameEnv(seed), 3)


class _Transcription:
    """The official order: per-pixel Welford statistics (Alg. 4, 6) below a stack repeating the first frame."""

    def __init__(self, frame_shape: tuple[int, ...], k: int, eps: float = 1e-8) -> None:
        self.mean, self.p, self.n, self.k, self.eps = np.zeros(frame_shape), np.zeros(frame_shape), 0, k, eps
        self.stack: list[np.ndarray] = []

    def arrive(self, frame: np.ndarray, start: bool) -> np.ndarray:
        x = frame.astype(np.float64)
        self.n += 1
        mean = self.mean + (x - self.mean) / self.n
        self.p = self.p + (x - self.mean) * (x - mean)
        self.mean = mean
        var = self.p / (self.n - 1) if self.n >= 2 else np.ones_like(self.p)
        normalized = (x - self.mean) / np.sqrt(var + self.eps)
        self.stack = [normalized] * self.k if start else [*self.stack[1:], normalized]
        return np.stack(self.stack)


def test_per_frame_statistics_follow_the_official_order() -> None:
    from stable_baselines3.common.callbacks import BaseCallback

    from sb3_stream import StreamQ

    model = StreamQ("MlpPolicy", _frame_stack_env(), seed=0, learning_rate=0.1, backend="autograd")
    assert model.obs_statistics == "per_frame"
    normalizer = model.policy.obs_normalizer
    assert normalizer.mean.shape == (6, 5) and normalizer.per_frame
    reference = _Transcription((6, 5), 3)
    checked = {"steps": 0, "ends": 0}

    class Check(BaseCallback):
        def _on_training_start(self) -> None:
            first = np.asarray(self.model._last_obs)[0]
            np.testing.assert_allclose(self.model._last_input[0], reference.arrive(first[-1], True), rtol=1e-6)

        def _on_step(self) -> bool:
            loc = self.locals
            if loc["done"]:
                terminal = loc["infos"][0]["terminal_observation"]
                np.testing.assert_allclose(loc["next_obs"][0], reference.arrive(terminal[-1], False), rtol=1e-6)
                reset = reference.arrive(loc["new_obs"][0][-1], True)
                np.testing.assert_allclose(loc["new_input"][0], reset, rtol=1e-6)
                checked["ends"] += 1
            else:
                np.testing.assert_allclose(
                    loc["new_input"][0], reference.arrive(loc["new_obs"][0][-1], False), rtol=1e-6
                )
            checked["steps"] += 1
            return True

    model.learn(300, callback=Check())
    assert checked["steps"] == 300 and checked["ends"] > 30
    assert int(normalizer.count) == reference.n == 1 + 300 + checked["ends"]  # every arriving frame once
    np.testing.assert_allclose(normalizer.mean.numpy(), reference.mean, rtol=1e-12)
    # acting outside the loop: every frame of the stack normalized with the current statistics
    obs = np.stack([FrameEnv(5)._frame() for _ in range(3)])[None]
    var = reference.p / (reference.n - 1)
    expected = (obs.astype(np.float64) - reference.mean) / np.sqrt(var + 1e-8)
    actual = normalizer(torch.as_tensor(obs)).numpy()
    np.testing.assert_allclose(actual, expected.astype(np.float32), rtol=1e-6)


def test_per_frame_choice_and_checks(tmp_path) -> None:
    from sb3_stream import StreamQ
    from sb3_stream.common.normalize import ObservationNormalizer

    assert StreamQ("MlpPolicy", _frame_stack_env()).obs_statistics == "per_frame"
    slots = StreamQ("MlpPolicy", _frame_stack_env(), normalize_observations="per_entry")
    assert slots.obs_statistics == "per_entry" and slots.policy.obs_normalizer.mean.shape == (3, 6, 5)
    flat = gym.wrappers.FlattenObservation(_frame_stack_env())  # no longer a frame stack along the first axis
    assert StreamQ("MlpPolicy", flat).obs_statistics == "per_entry"
    with pytest.raises(ValueError, match="normalize_observations='per_slot': expected True, False, 'per_entry' or"):
        StreamQ("MlpPolicy", _frame_stack_env(), normalize_observations="per_slot")
    with pytest.raises(ValueError, match="normalize_observations='per_frame'"):
        StreamQ("MlpPolicy", _frame_stack_env(), policy_kwargs={"obs_statistics": "per_frame"})
    with pytest.raises(ValueError, match="Per-frame statistics need observations that stack frames"):
        StreamQ("MlpPolicy", gym.make("CartPole-v1"), normalize_observations="per_frame")
    # a stack that is not the previous one shifted by one frame (say, frames stacked along another axis)
    normalizer = ObservationNormalizer(gym.spaces.Box(0, 255, (3, 6, 5), np.uint8), statistics="per_frame")
    rng = np.random.default_rng(0)
    stack = rng.integers(0, 256, (1, 3, 6, 5), dtype=np.uint8)
    normalizer.update_normalize(stack, episode_start=True)
    shifted = np.concatenate([stack[:, 1:], rng.integers(0, 256, (1, 1, 6, 5), dtype=np.uint8)], axis=1)
    normalizer.update_normalize(shifted)
    count = int(normalizer.count)
    with pytest.raises(ValueError, match=r"not the previous one shifted by one frame.*'per_entry'"):
        normalizer.update_normalize(rng.integers(0, 256, (1, 3, 6, 5), dtype=np.uint8))
    assert int(normalizer.count) == count  # nothing was added
    bad = np.full((1, 3, 6, 5), np.nan, dtype=np.float32)
    floats = ObservationNormalizer(gym.spaces.Box(-1, 1, (3, 6, 5), np.float32), statistics="per_frame")
    with pytest.raises(NonFiniteInputError):
        floats.update_normalize(bad, episode_start=True)
    assert int(floats.count) == 0

    # save / load keep the kind; a file with the other kind's statistics says how to load it
    model = StreamQ("MlpPolicy", _frame_stack_env(), seed=1)
    model.learn(50)
    model.save(tmp_path / "frames.zip")
    loaded = StreamQ.load(tmp_path / "frames.zip", env=_frame_stack_env())
    assert loaded.obs_statistics == "per_frame"
    obs = np.asarray(loaded.get_env().reset())
    np.testing.assert_array_equal(loaded.predict(obs, deterministic=True)[0], model.predict(obs, deterministic=True)[0])
    torch.testing.assert_close(loaded.policy.obs_normalizer.p, model.policy.obs_normalizer.p, rtol=0, atol=0)
    slots.save(tmp_path / "slots.zip")
    with pytest.raises(ValueError, match=r"loads with <Algorithm>.load\(path, obs_statistics='per_entry'\)"):
        StreamQ.load(tmp_path / "slots.zip", env=_frame_stack_env(), obs_statistics="per_frame")
    assert StreamQ.load(tmp_path / "slots.zip", env=_frame_stack_env()).obs_statistics == "per_entry"
