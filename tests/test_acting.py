"""
A trained model acts on the environment's own observations everywhere: the observation statistics are
part of the policy, so ``predict``, the policy alone, ``load`` without an env, evaluation envs made at any
time and ``EvalCallback`` with a plain env all see what the training path sees.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium import spaces
from stable_baselines3.common.callbacks import BaseCallback, EvalCallback
from stable_baselines3.common.evaluation import evaluate_policy

from sb3_stream import StreamAC, StreamQ, StreamSARSA, StreamTD, TimeFeature
from sb3_stream.common.learner import ACLearner, ActionDraws
from sb3_stream.common.normalize import NonFiniteInputError
from sb3_stream.learners import make_ac_learner


class FixedDraws(ActionDraws):
    """The same standard draws for every action."""

    def __init__(self, row: list[float]) -> None:
        super().__init__(np.random.default_rng(0), len(row), gaussian=True)
        self.row = np.asarray(row, dtype=np.float64)

    def peek(self) -> np.ndarray:
        return self.row

    def advance(self) -> None:
        pass


class CompareWithTrainingPath(BaseCallback):
    """
    After every update: what ``predict`` (and the policy's torch path) does with the env's own observation
    equals what the learner does with the observation as the learn loop normalized it when it arrived.
    """

    def __init__(self) -> None:
        super().__init__()
        self.checked = 0
        #: learners of the model's policy (same backend) acting with fixed draws, by draw value
        self.fixed: dict[float, ACLearner] = {}

    def _fixed_learner(self, model: StreamAC, u: float) -> ACLearner:
        if u not in self.fixed:
            draws = FixedDraws([u] * model._action_dim)
            self.fixed[u] = make_ac_learner(model.policy, model.gamma, model.entropy_coef, draws, model.backend)[0]
        return self.fixed[u]

    def _on_step(self) -> bool:
        model: Any = self.model
        raw, normalized = model._last_obs, model._last_input
        learner = model.learner
        if isinstance(model, StreamAC):
            if isinstance(model.action_space, spaces.Box):
                # the training path with zero noise: the mean, clipped for the env
                _, expected = self._fixed_learner(model, 0.0).act(normalized)
                np.testing.assert_allclose(model.predict(raw, deterministic=True)[0], expected, atol=1e-5)
            else:
                with torch.no_grad():
                    probs = model.policy.get_distribution(torch.as_tensor(raw)).distribution.probs[0].double()
                cdf = probs.cumsum(0).numpy()
                for u in (0.05, 0.5, 0.95):  # the same uniform draw picks the same action on both paths
                    action, _ = self._fixed_learner(model, u).act(normalized)
                    assert int(action) == min(int(np.searchsorted(cdf, u, "right")), 1)
        elif isinstance(model, StreamTD):
            expected = learner.values(normalized)[0] * model._cumulant_scale()
            np.testing.assert_allclose(model.predict_value(raw[0]), expected, rtol=1e-5, atol=1e-5)
        else:
            q = learner.values(normalized)
            with torch.no_grad():
                q_raw = model.policy.q_values(torch.as_tensor(raw))[0].numpy()
            np.testing.assert_allclose(q_raw, q, rtol=1e-5, atol=1e-5)
            top = np.sort(q)[-2:]
            if top[1] - top[0] > 1e-4:  # not a near-tie between two float paths
                assert int(model.predict(raw, deterministic=True)[0][0]) == int(np.argmax(q))
        self.checked += 1
        return True


def _minatar_env() -> gym.Env:
    pytest.importorskip("minatar")
    from sb3_stream.envs import make_env

    return make_env("MinAtar/Breakout-v1")


CASES = {
    "ac_gaussian": lambda: StreamAC("MlpPolicy", "Pendulum-v1", time_feature=False, seed=0),
    "ac_gaussian_time_feature": lambda: StreamAC("MlpPolicy", "Pendulum-v1", seed=0),
    "ac_softmax": lambda: StreamAC("MlpPolicy", "CartPole-v1", seed=0),
    "q_mlp": lambda: StreamQ("MlpPolicy", "CartPole-v1", seed=0),
    "q_minatar_cnn": lambda: StreamQ("CnnPolicy", _minatar_env(), seed=0),
    "sarsa": lambda: StreamSARSA("MlpPolicy", "CartPole-v1", seed=0),
    "td": lambda: StreamTD("MlpPolicy", "CartPole-v1", seed=0),
}


@pytest.mark.parametrize("case", list(CASES))
def test_predict_on_raw_observations_equals_the_training_path(case: str, tmp_path: Any) -> None:
    model = CASES[case]()
    callback = CompareWithTrainingPath()
    model.learn(400, callback=callback)
    assert callback.checked == 400
    # the statistics are really in use: normalized and raw inputs differ
    raw = np.asarray(model._last_obs)
    assert int(model.policy.obs_normalizer.count) > 400
    assert not np.allclose(model._last_input, raw, atol=1e-2)

    # load without an env: the same statistics, the same actions / predictions
    model.save(tmp_path / "model.zip")
    loaded = type(model).load(tmp_path / "model.zip")
    assert loaded.env is None
    batch = np.repeat(raw, 8, axis=0) + np.random.default_rng(0).normal(size=(8, *raw.shape[1:])).astype(raw.dtype)
    if isinstance(model, StreamTD):
        np.testing.assert_array_equal(loaded.predict_value(batch), model.predict_value(batch))
    else:
        expected = model.predict(batch, deterministic=True)[0]
        np.testing.assert_array_equal(loaded.predict(batch, deterministic=True)[0], expected)
    # the policy alone carries them too (policy.save / load, get_parameters / set_parameters)
    model.policy.save(tmp_path / "policy.pth")
    policy = type(model.policy).load(tmp_path / "policy.pth")
    torch.testing.assert_close(policy.obs_normalizer.p, model.policy.obs_normalizer.p, rtol=0, atol=0)
    assert int(policy.obs_normalizer.count) == int(model.policy.obs_normalizer.count)
    params = model.get_parameters()
    assert {"obs_normalizer.mean", "obs_normalizer.p", "obs_normalizer.count"} <= set(params["policy"])
    fresh = CASES[case]()
    fresh.set_parameters(params)
    torch.testing.assert_close(fresh.policy.obs_normalizer.mean, model.policy.obs_normalizer.mean, rtol=0, atol=0)


def test_an_eval_env_made_before_learn_sees_the_latest_statistics() -> None:
    model = StreamAC("MlpPolicy", "CartPole-v1", seed=0)
    early = model.wrap_eval_env("CartPole-v1")
    model.learn(1500)
    late = model.wrap_eval_env("CartPole-v1")
    early.seed(3)
    late.seed(3)
    kwargs: dict[str, Any] = {"n_eval_episodes": 3, "deterministic": True, "return_episode_rewards": True}
    assert evaluate_policy(model, early, **kwargs) == evaluate_policy(model, late, **kwargs)
    plain_obs, _ = TimeFeature(gym.make("CartPole-v1")).reset(seed=3)  # a plain env with the time feature
    late.seed(3)
    obs = late.reset()
    np.testing.assert_array_equal(obs[0], plain_obs)
    single = model.predict(obs[0], deterministic=True)[0]
    np.testing.assert_array_equal(model.predict(obs, deterministic=True)[0], single[None])


def test_eval_callback_with_a_plain_env(tmp_path: Any) -> None:
    model = StreamQ("MlpPolicy", "CartPole-v1", seed=0)
    callback = EvalCallback(gym.make("CartPole-v1"), eval_freq=200, n_eval_episodes=1, log_path=str(tmp_path))
    model.learn(400, callback=callback)
    assert (tmp_path / "evaluations.npz").exists() and callback.best_mean_reward > 0

    # with the time feature: the plain env gets an error that names the fix; wrapped, it works
    ac = StreamAC("MlpPolicy", "Pendulum-v1", seed=0)
    with pytest.raises(ValueError, match=r"time feature t/T − ½.*sb3_stream\.TimeFeature\(env\).*wrap_eval_env"):
        ac.learn(300, callback=EvalCallback(gym.make("Pendulum-v1"), eval_freq=100, n_eval_episodes=1))
    ac.learn(300, callback=EvalCallback(TimeFeature(gym.make("Pendulum-v1")), eval_freq=100, n_eval_episodes=1))


def test_time_feature_errors_and_auto_detection() -> None:
    model = StreamAC("MlpPolicy", "Pendulum-v1", seed=0)
    with pytest.raises(ValueError) as error:
        model.predict(np.zeros(3, dtype=np.float32))
    message = str(error.value)
    assert "trained with the time feature t/T − ½" in message and "(4,)" in message and "(3,)" in message
    assert "sb3_stream.TimeFeature(env)" in message and "model.wrap_eval_env(env)" in message
    with pytest.raises(NonFiniteInputError, match="NaN"):
        model.predict(np.array([0.0, np.nan, 0.0, 0.0], dtype=np.float32))

    # "auto" sees a TimeLimit the user applied (no spec time limit) ...
    class NoSpecLimit(gym.Env):
        observation_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
        action_space = gym.spaces.Discrete(2)

        def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
            return np.zeros(2, np.float32), {}

        def step(self, action: int) -> tuple[np.ndarray, float, bool, bool, dict]:
            return np.zeros(2, np.float32), 0.0, False, False, {}

    assert not StreamAC("MlpPolicy", NoSpecLimit()).uses_time_feature
    limited = StreamAC("MlpPolicy", gym.wrappers.TimeLimit(NoSpecLimit(), 50))
    assert limited.uses_time_feature and limited.time_limit == 50 and limited.observation_space.shape == (3,)
    with pytest.raises(ValueError, match="time_feature=True needs a time limit"):
        StreamAC("MlpPolicy", NoSpecLimit(), time_feature=True)
    # ... an env that already appends it, and turns itself off for images instead of raising
    already = StreamAC("MlpPolicy", TimeFeature(gym.make("Pendulum-v1")))
    assert already.uses_time_feature and already.observation_space.shape == (4,)
    with pytest.raises(ValueError, match="already appends the time feature"):
        StreamAC("MlpPolicy", TimeFeature(gym.make("Pendulum-v1")), time_feature=False)
    pytest.importorskip("minatar")
    from sb3_stream.envs import make_env

    assert not StreamAC("CnnPolicy", make_env("MinAtar/Breakout-v1"), time_feature="auto").uses_time_feature


@pytest.mark.parametrize(
    ("kwargs", "error", "pattern"),
    [
        ({"lambda": 0.9}, TypeError, "did you mean 'lamda'"),
        ({"ent_coef": 0.1}, TypeError, "did you mean 'entropy_coef'"),
        ({"policy_kwargs": {"optimizer_class": torch.optim.Adam}}, ValueError, "optimizer="),
        ({"policy_kwargs": {"optimizer_kwargs": {"eps": 1e-4}}}, ValueError, "optimizer_kwargs="),
        ({"policy_kwargs": {"log_std_init": -1.0}}, ValueError, "log_std_init"),
        ({"policy_kwargs": {"ortho_init": True}}, ValueError, "sparse_init="),
        ({"policy_kwargs": {"layer_norm": False}}, ValueError, "layer_norm="),
    ],
)
def test_settings_that_cannot_be_honoured_raise(kwargs: dict[str, Any], error: type, pattern: str) -> None:
    with pytest.raises(error, match=pattern):
        StreamAC("MlpPolicy", "Pendulum-v1", **kwargs)
    if "policy_kwargs" in kwargs and "log_std_init" not in kwargs["policy_kwargs"]:
        with pytest.raises(error, match=pattern):
            StreamQ("MlpPolicy", "CartPole-v1", **kwargs)
