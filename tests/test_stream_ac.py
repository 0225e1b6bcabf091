"""Stream AC(λ): the update against a transcription of Algorithm 7, SB3 integration, save/load, errors."""

from __future__ import annotations

import copy
import math

import gymnasium as gym
import numpy as np
import pytest
import torch
import torch.nn.functional as F
from stable_baselines3.common.callbacks import (
    BaseCallback,
    CheckpointCallback,
    EvalCallback,
    StopTrainingOnMaxEpisodes,
)
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.vec_env import DummyVecEnv

from sb3_stream import DivergenceError, StreamAC
from sb3_stream.common.layers import LayerNormLeakyReLU
from sb3_stream.common.learner import ActionDraws
from sb3_stream.common.normalize import VecScaleReward, VecTimeFeature
from sb3_stream.common.optim import TRACE_KEY, AdaptiveObGD, ObGD
from sb3_stream.learners.autograd import AutogradACLearner


def _linear_layers(seq: torch.nn.Module) -> list[torch.nn.Linear]:
    return [m for m in seq.modules() if isinstance(m, torch.nn.Linear)]


def _mlp(x: torch.Tensor, layers: list[tuple[torch.Tensor, torch.Tensor]]) -> torch.Tensor:
    """Paper's LayerNorm network: a = Wh + b; h = LeakyReLU((a − μ)/√(σ² + ε)), written out."""
    h = x
    for W, b in layers:
        a = h @ W.T + b
        mu = a.mean(-1, keepdim=True)
        var = ((a - mu) ** 2).mean(-1, keepdim=True)
        n = (a - mu) / torch.sqrt(var + 1e-5)
        h = torch.where(n > 0, n, 0.01 * n)
    return h


def _obgd(params, grads, traces, delta, alpha, gamma, lamda, kappa):
    """Algorithm 3: z ← γλz + g; M = ακ max(|δ|,1)‖z‖₁; α ← min(α/M, α); w ← w + αδz."""
    new_traces = [gamma * lamda * z + g for z, g in zip(traces, grads)]
    M = alpha * kappa * max(abs(delta), 1.0) * sum(float(z.abs().sum()) for z in new_traces)
    step = min(alpha / M, alpha)
    return [w + step * delta * z for w, z in zip(params, new_traces)], new_traces, step / alpha


def _transcribed_ac_update(
    policy, obs, action, reward, next_obs, terminated, gamma, lamda, tau, traces_pi, traces_v, alpha
):
    """Algorithm 7 + appendix E for the Gaussian policy, by hand (autograd only for ∇)."""
    pi_hidden = [(lin.weight, lin.bias) for lin in _linear_layers(policy.mlp_extractor.policy_net)]
    v_hidden = [(lin.weight, lin.bias) for lin in _linear_layers(policy.mlp_extractor.value_net)]
    theta = [t for pair in pi_hidden for t in pair] + [
        policy.action_net.weight,
        policy.action_net.bias,
        policy.std_net.weight,
        policy.std_net.bias,
    ]
    w = [t for pair in v_hidden for t in pair] + [policy.value_net.weight, policy.value_net.bias]
    theta = [t.detach().clone().requires_grad_(True) for t in theta]
    w = [t.detach().clone().requires_grad_(True) for t in w]
    n_pi, n_v = len(pi_hidden), len(v_hidden)

    def v_hat(x, wts):
        h = _mlp(x, [(wts[2 * i], wts[2 * i + 1]) for i in range(n_v)])
        return (h @ wts[-2].T + wts[-1]).sum()

    S, S_next = torch.as_tensor(obs), torch.as_tensor(next_obs)
    v_next = 0.0 if terminated else float(v_hat(S_next, w).detach())
    v = v_hat(S, w)
    delta = reward + gamma * v_next - float(v.detach())
    h = _mlp(S, [(theta[2 * i], theta[2 * i + 1]) for i in range(n_pi)])
    mu = h @ theta[-4].T + theta[-3]
    sigma = F.softplus(h @ theta[-2].T + theta[-1])
    A = torch.as_tensor(action)
    log_pi = (-((A - mu) ** 2) / (2 * sigma**2) - torch.log(sigma) - 0.5 * math.log(2 * math.pi)).sum()
    entropy = (0.5 + 0.5 * math.log(2 * math.pi) + torch.log(sigma)).sum()
    g_theta = torch.autograd.grad(log_pi + tau * np.sign(delta) * entropy, theta)
    g_w = torch.autograd.grad(v, w)
    new_theta, z_theta, s_pi = _obgd([t.detach() for t in theta], g_theta, traces_pi, delta, alpha, gamma, lamda, 3.0)
    new_w, z_w, s_v = _obgd([t.detach() for t in w], g_w, traces_v, delta, alpha, gamma, lamda, 2.0)
    return delta, new_theta, new_w, z_theta, z_w, s_pi, s_v


@pytest.mark.parametrize("alpha", [1.0, 1e-7])
def test_update_matches_algorithm_7_transcription(alpha: float) -> None:
    model = StreamAC("MlpPolicy", "Pendulum-v1", learning_rate=alpha, seed=3, backend="autograd")
    policy = model.policy
    rng = np.random.default_rng(0)
    learner = AutogradACLearner(policy, gamma=0.99, entropy_coef=0.01, draws=ActionDraws(rng, 1, gaussian=True))
    n_theta = len(policy.actor_parameters())
    traces_pi = [torch.zeros_like(p) for p in policy.actor_parameters()]
    traces_v = [torch.zeros_like(p) for p in policy.critic_parameters()]
    scaled = []
    for step in range(8):
        obs = rng.normal(size=(1, 4)).astype(np.float32)
        next_obs = rng.normal(size=(1, 4)).astype(np.float32)
        action, _ = learner.act(obs)
        reward = float(rng.normal() * (0.01 if step % 2 else 10.0))
        terminated = step == 5
        delta, theta, w, traces_pi, traces_v, s_pi, s_v = _transcribed_ac_update(
            policy, obs[0], action, reward, next_obs[0], terminated, 0.99, 0.8, 0.01, traces_pi, traces_v, alpha
        )
        info = learner.update_and_act(obs, action, reward, next_obs, terminated, False, next_obs)
        assert info.delta == pytest.approx(delta, rel=1e-5, abs=1e-6)
        assert info.actor_scale == pytest.approx(s_pi, rel=1e-4)
        assert info.critic_scale == pytest.approx(s_v, rel=1e-4)
        scaled.extend([s_v < 1.0, s_pi < 1.0])
        for p, ref in zip(policy.actor_parameters(), theta):
            torch.testing.assert_close(p.detach(), ref, atol=1e-6, rtol=1e-5)
        for p, ref in zip(policy.critic_parameters(), w):
            torch.testing.assert_close(p.detach(), ref, atol=1e-6, rtol=1e-5)
        opt_traces = [policy.optimizer.state[p][TRACE_KEY] for p in policy.parameters()]
        assert len(opt_traces) == n_theta + len(traces_v)
    # α = 1 always meets the overshooting bound on these networks; α = 1e-7 never does
    assert all(scaled) if alpha == 1.0 else not any(scaled)


def test_discrete_update_uses_softmax_entropy_and_same_delta() -> None:
    model = StreamAC("MlpPolicy", "CartPole-v1", seed=0, backend="autograd")
    draws = ActionDraws(np.random.default_rng(0), 1, gaussian=False)
    learner = AutogradACLearner(model.policy, gamma=0.99, entropy_coef=0.01, draws=draws)
    obs = np.ones((1, 5), dtype=np.float32)
    u = float(draws.peek()[0])
    action, env_action = learner.act(obs)
    assert action.dtype == np.int64 and action.shape == () and env_action.shape == (1,)
    with torch.no_grad():
        probs = model.policy.get_distribution(torch.as_tensor(obs)).distribution.probs[0]
    assert int(action) == int(np.searchsorted(np.cumsum(probs.numpy()), u, side="right"))
    info = learner.update_and_act(obs, action, 1.0, obs, True, True, obs)
    assert info.entropy == pytest.approx(float(-(probs * probs.log()).sum()), rel=1e-5)
    # terminal: δ = R − v̂(S) computed before the update
    assert math.isfinite(info.delta)
    assert all(float(z.abs().sum()) == 0 for z in (s[TRACE_KEY] for s in model.policy.optimizer.state.values()))


def test_paper_defaults_and_wrapping() -> None:
    model = StreamAC("MlpPolicy", "Pendulum-v1")
    policy = model.policy
    env = model.get_env()
    assert isinstance(env, VecScaleReward) and isinstance(env.venv, VecTimeFeature)  # rewards scaled, time feature
    assert model.observation_space.shape == (4,)  # 3 + time feature
    assert policy.obs_normalizer.enabled and policy.obs_normalizer.time_feature  # observations: inside the policy
    assert isinstance(policy.optimizer, ObGD)
    assert [g["kappa"] for g in policy.optimizer.param_groups] == [3.0, 2.0]
    assert all(g["lr"] == 1.0 and g["gamma"] == 0.99 and g["lamda"] == 0.8 for g in policy.optimizer.param_groups)
    hidden = _linear_layers(policy.mlp_extractor.policy_net)
    assert [layer.out_features for layer in hidden] == [128, 128]
    assert sum(isinstance(m, LayerNormLeakyReLU) for m in policy.modules()) == 4
    for layer in [m for m in policy.modules() if isinstance(m, torch.nn.Linear)]:
        zeros = (layer.weight == 0).sum(dim=1)
        assert torch.all(zeros == math.ceil(0.9 * layer.in_features))
        assert torch.all(layer.bias == 0)
    assert not set(map(id, policy.actor_parameters())) & set(map(id, policy.critic_parameters()))


@pytest.mark.parametrize("timeout", ["bootstrap", "terminal"])
def test_termination_vs_truncation_is_passed_to_the_update(monkeypatch, timeout: str) -> None:
    env = gym.make("CartPole-v1", max_episode_steps=6)
    model = StreamAC("MlpPolicy", env, seed=1, backend="autograd", timeout=timeout)
    calls = []
    original = AutogradACLearner.update_and_act

    def spy(self, obs, action, reward, next_obs, terminated, reset, next_act_obs):
        calls.append((next_obs.copy(), terminated, reset))
        return original(self, obs, action, reward, next_obs, terminated, reset, next_act_obs)

    monkeypatch.setattr(AutogradACLearner, "update_and_act", spy)
    model.learn(60)
    ends = [(t, r) for _, t, r in calls if r]
    assert ends, "episodes must end"
    truncations = [(nxt, t) for nxt, t, r in calls if r and not t]
    if timeout == "terminal":  # a time-out is a true termination (the official code, Pardo et al.)
        assert not truncations
    else:  # a time-limit end bootstraps from the terminal observation (time feature = +0.5)
        assert truncations
        for nxt, _ in truncations:
            assert nxt[0, -1] == pytest.approx(0.5)
    assert all(not t for _, t, r in calls if not r)


def test_sb3_callbacks_progress_bar_and_evaluation(tmp_path) -> None:
    model = StreamAC("MlpPolicy", "CartPole-v1", seed=0, time_feature=False, tensorboard_log=str(tmp_path / "tb"))
    eval_env = model.wrap_eval_env("CartPole-v1")
    callbacks = [
        EvalCallback(eval_env, eval_freq=100, n_eval_episodes=2, log_path=str(tmp_path / "eval"), warn=False),
        CheckpointCallback(save_freq=150, save_path=str(tmp_path / "ckpt"), save_vecnormalize=True),
        # a plain env works too: the policy normalizes, and CartPole's time feature is off here
        EvalCallback(gym.make("CartPole-v1"), eval_freq=100, n_eval_episodes=1, warn=False),
    ]
    model.learn(400, callback=callbacks, progress_bar=True, log_interval=2)
    assert model.num_timesteps == 400
    assert (tmp_path / "eval" / "evaluations.npz").exists()
    assert sorted(p.name for p in (tmp_path / "ckpt").iterdir())[:2] == [
        "rl_model_150_steps.zip",
        "rl_model_300_steps.zip",
    ]
    # the observation statistics are in the model zip: there is no VecNormalize to save or to synchronise
    assert model.get_vec_normalize_env() is None
    assert not (tmp_path / "ckpt" / "rl_model_vecnormalize_150_steps.pkl").exists()
    events = list((tmp_path / "tb").rglob("events.out.tfevents.*"))
    assert events
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(events[0].parent))
    acc.Reload()
    tags = set(acc.Tags()["scalars"])
    for tag in (
        "rollout/ep_rew_mean",
        "rollout/ep_len_mean",
        "train/abs_td_error",
        "train/actor_scaled_fraction",
        "train/critic_step_scale",
        "train/entropy",
        "time/fps",
    ):
        assert tag in tags, tag
    mean, _ = evaluate_policy(model, eval_env, n_eval_episodes=2)
    assert mean > 0


def test_stop_training_on_max_episodes() -> None:
    model = StreamAC("MlpPolicy", "CartPole-v1", seed=0)
    model.learn(10_000, callback=StopTrainingOnMaxEpisodes(max_episodes=3))
    assert model._episode_num == 3


def test_adaptive_obgd_and_switches_build() -> None:
    model = StreamAC("MlpPolicy", "Pendulum-v1", optimizer="AdaptiveObGD", normalize_observations=False, seed=0)
    assert isinstance(model.policy.optimizer, AdaptiveObGD)
    model.learn(50)
    assert not model.policy.obs_normalizer.enabled and int(model.policy.obs_normalizer.count) == 0


class _BadEnv(gym.Env):
    def __init__(self, bad_step: int = 3) -> None:
        self.observation_space = gym.spaces.Box(-1, 1, (2,))
        self.action_space = gym.spaces.Discrete(2)
        self.t = 0
        self.bad_step = bad_step

    def reset(self, *, seed=None, options=None):
        self.t = 0
        return np.zeros(2, dtype=np.float32), {}

    def step(self, action):
        self.t += 1
        reward = float("nan") if self.t == self.bad_step else 0.0
        return np.zeros(2, dtype=np.float32), reward, False, False, {}


def test_bad_inputs_raise_clear_errors() -> None:
    with pytest.raises(ValueError, match="Box observation"):
        StreamAC("MlpPolicy", gym.make("Blackjack-v1"))
    env = gym.make("CartPole-v1")
    env.action_space = gym.spaces.MultiDiscrete([2, 2])
    with pytest.raises(ValueError, match="action space"):
        StreamAC("MlpPolicy", env)
    with pytest.raises(ValueError, match="multiple envs"):
        StreamAC("MlpPolicy", make_vec_env("CartPole-v1", n_envs=2))
    with pytest.raises(ValueError, match="Box observation"):
        StreamAC("MlpPolicy", gym.make("FrozenLake-v1"))
    with pytest.raises(ValueError, match="backend"):
        StreamAC("MlpPolicy", "CartPole-v1", backend="gpu")
    with pytest.raises(ValueError, match="gamma"):
        StreamAC("MlpPolicy", "CartPole-v1", gamma=1.5)
    with pytest.raises(ValueError, match="non-finite reward"):
        StreamAC("MlpPolicy", _BadEnv()).learn(10)
    with pytest.raises(ValueError, match="non-finite reward"):
        StreamAC("MlpPolicy", _BadEnv(), normalize_observations=False, scale_rewards=False).learn(10)


def test_divergence_is_reported_and_not_saved(tmp_path) -> None:
    model = StreamAC("MlpPolicy", "CartPole-v1", seed=0, backend="autograd")
    with torch.no_grad():
        model.policy.value_net.weight.fill_(float("inf"))
    before = model.policy.action_net.weight.detach().clone()
    with pytest.raises(DivergenceError, match=r"StreamAC diverged at step 1: TD error"):
        model.learn(20)
    torch.testing.assert_close(model.policy.action_net.weight.detach(), before)
    with pytest.raises(DivergenceError, match="not saved"):
        model.save(tmp_path / "bad.zip")
    assert not (tmp_path / "bad.zip").exists()


def test_predict_clips_only_what_goes_to_the_env() -> None:
    env = DummyVecEnv([lambda: gym.make("Pendulum-v1")])
    model = StreamAC("MlpPolicy", env, seed=0)
    with torch.no_grad():
        model.policy.action_net.bias.fill_(50.0)
    model._build_learner()
    obs = model.get_env().reset()
    action, env_action = model._stream_step(obs)
    assert action[0] > 2.0  # the sample used in log π is unclipped
    assert env_action[0, 0] == pytest.approx(2.0)  # the env gets the clipped action
    predicted, _ = model.predict(obs, deterministic=True)
    assert predicted[0, 0] == pytest.approx(2.0)


@pytest.mark.slow
def test_learns_cartpole() -> None:
    """Budget 20k steps (≈40 s autograd): the mean return of the last 20 episodes clears 150 (random ≈ 22)."""
    model = StreamAC("MlpPolicy", "CartPole-v1", seed=0)
    model.learn(20_000)
    returns = [ep["r"] for ep in model.ep_info_buffer][-20:]
    assert np.mean(returns) > 150, returns


@pytest.mark.slow
def test_learns_inverted_pendulum() -> None:
    """
    MuJoCo, continuous: budget 20k steps; the last 10 episodes average over 500 (random ≈ 5–10, cap 1000),
    and so does the deterministic policy scored by ``evaluate_policy`` on a plain ``gym.make`` env (with the
    time feature wrapper: the model normalizes the env's own observations itself).
    """
    model = StreamAC("MlpPolicy", "InvertedPendulum-v4", seed=0)
    model.learn(20_000)
    returns = [ep["r"] for ep in model.ep_info_buffer][-10:]
    assert np.mean(returns) > 500, returns
    from sb3_stream import TimeFeature

    plain = TimeFeature(gym.make("InvertedPendulum-v4"))
    mean, _ = evaluate_policy(model, plain, n_eval_episodes=5, deterministic=True)
    assert mean > 500, mean


def test_a_callback_changing_the_weights_is_seen_by_the_next_action(backend: str) -> None:
    """An action prepared by the update is dropped when a callback rewrites the weights (set_parameters)."""
    model = StreamAC("MlpPolicy", "Pendulum-v1", seed=0, backend=backend)
    other = StreamAC("MlpPolicy", "Pendulum-v1", seed=1)
    expected: list[np.ndarray] = []
    seen: list[np.ndarray] = []

    class Swap(BaseCallback):
        def _on_step(self) -> bool:
            if self.n_calls == 5:  # the update of step 5 prepared the next action with the old weights
                self.model.set_parameters(other.get_parameters())
                draws = copy.deepcopy(model.action_draws)
                reference = AutogradACLearner(model.policy, model.gamma, model.entropy_coef, draws)
                expected.append(reference.act(model._last_input)[1])
            if self.n_calls == 6:
                seen.append(self.locals["actions"].copy())
            return True

    model.learn(6, callback=Swap())
    np.testing.assert_allclose(seen[0], expected[0], atol=1e-5)


def test_weights_written_between_learn_calls_are_seen_by_the_next_action(backend: str) -> None:
    model = StreamAC("MlpPolicy", "Pendulum-v1", seed=0, backend=backend)
    other = StreamAC("MlpPolicy", "Pendulum-v1", seed=1)
    model.learn(5)
    model.set_parameters(other.get_parameters())
    reference = AutogradACLearner(model.policy, model.gamma, model.entropy_coef, copy.deepcopy(model.action_draws))
    expected = reference.act(model._last_input)[1]
    seen: list[np.ndarray] = []

    class Record(BaseCallback):
        def _on_step(self) -> bool:
            seen.append(self.locals["actions"].copy())
            return True

    model.learn(1, callback=Record(), reset_num_timesteps=False)
    np.testing.assert_allclose(seen[0], expected, atol=1e-5)


def test_hyperparameters_changed_by_a_callback_reach_the_update(backend: str) -> None:
    model = StreamAC("MlpPolicy", "Pendulum-v1", seed=0, backend=backend)
    frozen: dict[str, torch.Tensor] = {}

    class Freeze(BaseCallback):
        def _on_step(self) -> bool:
            if self.n_calls == 20:
                for group in self.model.policy.optimizer.param_groups:
                    group["lr"] = 1e-30
                frozen.update({k: v.clone() for k, v in self.model.policy.named_parameters()})
            return True

    model.learn(60, callback=Freeze())
    for key, value in model.policy.named_parameters():  # the observation statistics keep learning
        torch.testing.assert_close(value, frozen[key], rtol=0, atol=1e-20)
