"""Tests of Stream Q(λ): policy, Watkins trace cut, the update against Algorithm 8, ε schedule, save/load, learning."""

from __future__ import annotations

import csv
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium import spaces
from helpers import (
    BACKENDS,
    SMALL_NET,
    ScriptedRng,
    StepRecorder,
    assert_tensors_close,
    random_breakout_return,
    record_updates,
    reference_update,
    run_breakout,
    run_cartpole,
    weights,
)
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.logger import configure
from torch import nn

from sb3_stream import StreamQ
from sb3_stream.common.layers import LayerNormLeakyReLU, LeakyReLU
from sb3_stream.common.optim import ObGD
from sb3_stream.learners.autograd import AutogradValueLearner
from sb3_stream.stream_q.policies import AtariPolicy, CnnPolicy, MinAtarPolicy, StreamQPolicy


def test_policy_network_structure_and_init() -> None:
    model = StreamQ("MlpPolicy", "CartPole-v1", seed=0)
    policy = model.policy
    assert isinstance(policy, StreamQPolicy)
    leaves = [m for m in policy.q_net.modules() if len(list(m.children())) == 0]
    assert [type(m) for m in leaves] == [
        nn.Flatten,
        nn.Linear,
        LayerNormLeakyReLU,
        nn.Linear,
        LayerNormLeakyReLU,
        nn.Linear,
    ]
    linears = [m for m in leaves if isinstance(m, nn.Linear)]
    assert [(m.in_features, m.out_features) for m in linears] == [(4, 128), (128, 128), (128, 2)]
    for layer in linears:
        assert torch.count_nonzero(layer.bias) == 0
        zeros_per_row = (layer.weight == 0).sum(dim=1)
        assert torch.all(zeros_per_row == int(np.ceil(0.9 * layer.in_features)))
    # one parameter group with κ = 2, γ and λ from the algorithm
    assert isinstance(policy.optimizer, ObGD)
    (group,) = policy.optimizer.param_groups
    assert group["kappa"] == 2.0 and group["gamma"] == 0.99 and group["lamda"] == 0.8 and group["lr"] == 1.0
    assert len(group["params"]) == len(list(policy.q_net.parameters()))
    assert policy.normalize_images is False


def test_policy_ablation_switches() -> None:
    model = StreamQ("MlpPolicy", "CartPole-v1", layer_norm=False, sparse_init=False, seed=0, kappa=3.0)
    leaves = [m for m in model.policy.q_net.modules() if len(list(m.children())) == 0]
    assert sum(isinstance(m, LeakyReLU) for m in leaves) == 2
    assert not any(isinstance(m, LayerNormLeakyReLU) for m in leaves)
    first = next(m for m in leaves if isinstance(m, nn.Linear))
    assert torch.count_nonzero(first.weight) == first.weight.numel()
    assert model.policy.optimizer.param_groups[0]["kappa"] == 3.0


def test_cnn_policies_pick_the_paper_networks() -> None:
    from sb3_stream.common.torch_layers import AtariCNN, MinAtarCNN

    schedule = lambda _: 1.0  # noqa: E731
    minatar_space = spaces.Box(0.0, 1.0, (4, 10, 10), np.float32)
    atari_space = spaces.Box(0.0, 255.0, (4, 84, 84), np.float32)
    actions = spaces.Discrete(3)
    for cls, space, extractor, features in (
        (CnnPolicy, minatar_space, MinAtarCNN, 1024),
        (MinAtarPolicy, minatar_space, MinAtarCNN, 1024),
        (CnnPolicy, atari_space, AtariCNN, 256),
        (AtariPolicy, atari_space, AtariCNN, 256),
    ):
        policy = cls(space, actions, schedule)
        assert isinstance(policy.q_net[0], extractor)
        assert policy.q_net[0].features_dim == features
        linears = [m for m in policy.q_net[1:] if isinstance(m, nn.Linear)]
        assert [(m.in_features, m.out_features) for m in linears] == [(features, 128), (128, 3)]
        assert policy.q_net(torch.zeros(1, *space.shape)).shape == (1, 3)
        conv = next(m for m in policy.q_net.modules() if isinstance(m, nn.Conv2d))
        assert torch.count_nonzero(conv.weight) < 0.2 * conv.weight.numel()  # SparseInit on the convolutions too
    # the official scripts' Atari network: flatten(256) → FC 256 → head, without the FC 128 of App. F
    official = AtariPolicy(atari_space, actions, schedule, net_arch=[])
    linears = [m for m in official.q_net.modules() if isinstance(m, nn.Linear)]
    assert [(m.in_features, m.out_features) for m in linears] == [(256, 256), (256, 3)]


def test_greedy_predict_breaks_ties_to_lowest_action() -> None:
    model = StreamQ("MlpPolicy", "CartPole-v1", seed=0)
    head = model.policy.q_net[-1]
    with torch.no_grad():
        head.weight.zero_()
        head.bias.copy_(torch.tensor([0.5, 0.5]))
    obs = np.random.default_rng(0).normal(size=(5, 4)).astype(np.float32)
    action, _ = model.predict(obs, deterministic=True)
    assert action.tolist() == [0] * 5
    with torch.no_grad():
        head.bias.copy_(torch.tensor([0.0, 1.0]))
    assert model.predict(obs[0], deterministic=True)[0] == 1


def test_predict_epsilon_greedy() -> None:
    model = StreamQ("MlpPolicy", "CartPole-v1", seed=0)
    obs = np.zeros((200, 4), dtype=np.float32)
    greedy = model.predict(obs, deterministic=True)[0]
    assert model.exploration_rate == 1.0  # before any training: ε = exploration_initial_eps
    assert len(set(model.predict(obs)[0].tolist())) == 2
    model.exploration_rate = 0.0
    np.testing.assert_array_equal(model.predict(obs)[0], greedy)
    state = model.rng.bit_generator.state
    model.exploration_rate = 0.5
    model.predict(obs)
    assert model.rng.bit_generator.state == state  # evaluation does not consume the training draws


@pytest.mark.parametrize("optimizer", ["AdaptiveObGD", "Adam", "SGD"])
def test_other_stream_optimizers(optimizer: str) -> None:
    lr = 1.0 if optimizer == "AdaptiveObGD" else 1e-5
    model = StreamQ("MlpPolicy", "CartPole-v1", seed=0, optimizer=optimizer, learning_rate=lr, policy_kwargs=SMALL_NET)
    before = weights(model)
    model.learn(100, log_interval=None)
    assert model.learner_backend in ("autograd", "fused")
    assert not torch.equal(weights(model)[0], before[0])


# ---------------------------------------------------------------------------------------------- learner
def test_autograd_value_learner_reuses_forward_only_for_unchanged_weights() -> None:
    net = nn.Sequential(nn.Linear(3, 4), nn.Tanh(), nn.Linear(4, 2))
    optimizer = ObGD([{"params": list(net.parameters()), "kappa": 2.0}])
    learner = AutogradValueLearner(net, optimizer)
    obs = np.ones((1, 3), dtype=np.float32)
    q0 = learner.values(obs)
    info = learner.update(obs, 1, target=5.0, cut_trace=False, reset=False)
    assert info.delta == pytest.approx(5.0 - q0[1], abs=1e-6)
    q1 = learner.values(obs)
    assert not np.allclose(q0, q1)  # recomputed after the update
    with torch.no_grad():
        net[2].bias.add_(1.0)  # weights changed outside update(): the cached graph must not be reused
    np.testing.assert_allclose(learner.values(obs), q1 + 1.0, rtol=1e-6)
    # a non-finite δ changes nothing
    before = [p.detach().clone() for p in net.parameters()]
    info = learner.update(obs, 0, target=float("nan"), cut_trace=True, reset=False)
    assert np.isnan(info.delta)
    for p, b in zip(net.parameters(), before):
        assert torch.equal(p, b)


# ---------------------------------------------------------------------------------------------- algorithm
@pytest.mark.parametrize("backend", BACKENDS)
def test_watkins_trace_cut_ordering(backend: str) -> None:
    """Right after a non-greedy action z = ∇q̂(S, A) only; after a greedy one z = γλz + ∇q̂(S, A)."""
    model = StreamQ(
        "MlpPolicy", "CartPole-v1", seed=1, backend=backend, policy_kwargs=SMALL_NET,
        exploration_initial_eps=0.5, exploration_final_eps=0.5,
    )  # fmt: skip
    pattern = ["greedy", "greedy", "greedy", "other", "greedy", "greedy", "same", "greedy", "other", "other"]
    script = pattern * 12
    model.rng = ScriptedRng(model, script)  # type: ignore[assignment]
    records = record_updates(model)
    model.learn(len(script), log_interval=None)
    assert len(records) == len(script)
    decay = model.gamma * model.lamda
    n_cut_with_history = 0
    for mode, rec in zip(script, records):
        _, non_greedy = rec.action
        assert non_greedy == (mode == "other")  # a random draw equal to the greedy action is greedy
        net = rec.net_before
        q = net(torch.as_tensor(rec.obs))[0, rec.action[0]]
        grads = torch.autograd.grad(q, list(net.parameters()))
        if rec.done:
            expected = [torch.zeros_like(g) for g in grads]
        elif non_greedy:
            expected = list(grads)  # earlier contributions cut before ∇q̂(S, A) is added
            n_cut_with_history += any(bool(z.abs().sum() > 0) for z in rec.z_before)
        else:
            expected = [decay * z + g for z, g in zip(rec.z_before, grads)]
        assert_tensors_close(rec.z_after, expected)
    assert n_cut_with_history > 5  # the cut removed a non-zero trace several times
    assert any(rec.done for rec in records)


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("learning_rate", [1.0, 1e-3])
def test_update_matches_algorithm_8(backend: str, learning_rate: float) -> None:
    """Every update of a short run equals a hand transcription of Algorithm 8 with ObGD (Algorithm 3)."""
    model = StreamQ(
        "MlpPolicy", "CartPole-v1", seed=2, backend=backend, learning_rate=learning_rate,
        policy_kwargs={"net_arch": [32, 32]},
    )  # fmt: skip
    records = record_updates(model)
    model.learn(120, log_interval=None)
    bounded = []
    for rec in records:
        w, z, _ = reference_update(rec, 0.99, 0.8, learning_rate, 2.0, cut=rec.action[1])
        assert_tensors_close(rec.w_after, w)
        assert_tensors_close(rec.z_after, z)
        bounded.append(model.policy.optimizer.last_step_scale[0] < 1.0)
    assert any(rec.action[1] for rec in records) and any(rec.done for rec in records)
    assert any(rec.terminated for rec in records)


def test_epsilon_schedule_is_linear_over_the_first_five_percent() -> None:
    model = StreamQ("MlpPolicy", "CartPole-v1", seed=0, policy_kwargs=SMALL_NET)
    recorder = StepRecorder(lambda cb: cb.model.exploration_rate)
    total = 1000
    model.learn(total, callback=recorder, log_interval=None)
    eps = np.array(recorder.values)
    t = np.arange(1, total + 1)
    # ε of step t uses the progress after step t − 1: 1 − 0.99 (t − 1) / (0.05 N), then 0.01
    expected = np.maximum(1.0 + (t - 1) / total * (0.01 - 1.0) / 0.05, 0.01)
    np.testing.assert_allclose(eps, expected, atol=1e-9)
    assert model.exploration_rate == pytest.approx(0.01)


def test_logs_the_update_statistics(tmp_path: Any) -> None:
    model = StreamQ("MlpPolicy", "CartPole-v1", seed=0, policy_kwargs=SMALL_NET)
    model.set_logger(configure(str(tmp_path), ["csv"]))
    model.learn(400, log_interval=2)
    with open(tmp_path / "progress.csv") as f:
        rows = list(csv.DictReader(f))
    assert rows
    for key in (
        "train/abs_td_error", "train/scaled_fraction", "train/step_scale", "train/non_greedy_fraction",
        "rollout/exploration_rate", "rollout/ep_rew_mean",
    ):  # fmt: skip
        assert key in rows[-1] and rows[-1][key] != ""
    assert 0.0 <= float(rows[-1]["train/non_greedy_fraction"]) <= 1.0


def test_bootstraps_on_truncation_and_not_on_termination() -> None:
    env = gym.make("CartPole-v1", max_episode_steps=15)
    model = StreamQ("MlpPolicy", env, seed=0, policy_kwargs=SMALL_NET)
    records = record_updates(model)
    model.learn(200, log_interval=None)
    truncated = [r for r in records if r.done and not r.terminated]
    terminated = [r for r in records if r.terminated]
    assert truncated and terminated
    for rec in truncated[:3] + terminated[:3]:
        w, _, _ = reference_update(rec, 0.99, 0.8, 1.0, 2.0, cut=rec.action[1])
        assert_tensors_close(rec.w_after, w)


def test_timeout_terminal_treats_a_time_limit_as_a_termination() -> None:
    env = gym.make("CartPole-v1", max_episode_steps=15)
    model = StreamQ("MlpPolicy", env, seed=0, policy_kwargs=SMALL_NET, timeout="terminal")
    records = record_updates(model)
    model.learn(200, log_interval=None)
    ends = [r for r in records if r.done]
    assert ends and all(r.terminated for r in ends)  # no bootstrap at a time-out: target = R
    assert any(info["l"] == 15 for info in model.ep_info_buffer)  # some episodes did end on the time limit
    for rec in ends[:3]:
        w, _, _ = reference_update(rec, 0.99, 0.8, 1.0, 2.0, cut=rec.action[1])
        assert_tensors_close(rec.w_after, w)
    with pytest.raises(ValueError, match="timeout"):
        StreamQ("MlpPolicy", "CartPole-v1", timeout="truncate")


def test_divergence_is_reported_before_the_update() -> None:
    from sb3_stream.common.utils import DivergenceError

    model = StreamQ("MlpPolicy", "CartPole-v1", seed=0, policy_kwargs=SMALL_NET)
    with torch.no_grad():
        model.policy.q_net[-1].bias.fill_(float("nan"))
    with pytest.raises(DivergenceError, match="StreamQ diverged"):
        model.learn(10, log_interval=None)


def test_atari_smoke() -> None:
    pytest.importorskip("ale_py")
    from sb3_stream.common.torch_layers import AtariCNN
    from sb3_stream.envs import make_atari_env

    try:
        env = make_atari_env("ALE/Breakout-v5")
    except Exception as err:  # ROMs not installed
        pytest.skip(f"Atari environment unavailable: {err}")
    model = StreamQ("CnnPolicy", env, seed=0)
    assert isinstance(model.policy.q_net[0], AtariCNN)
    model.learn(30, log_interval=None)
    assert model.num_timesteps == 30


# ---------------------------------------------------------------------------------------------- save / load


# ---------------------------------------------------------------------------------------------- bad input
def test_rejects_bad_input() -> None:
    with pytest.raises(ValueError, match="action space"):
        StreamQ("MlpPolicy", "Pendulum-v1")
    with pytest.raises(ValueError, match="multiple envs"):
        StreamQ("MlpPolicy", make_vec_env("CartPole-v1", n_envs=2))
    with pytest.raises(ValueError, match="exploration_fraction"):
        StreamQ("MlpPolicy", "CartPole-v1", exploration_fraction=0.0)
    with pytest.raises(ValueError, match="exploration_final_eps"):
        StreamQ("MlpPolicy", "CartPole-v1", exploration_final_eps=1.5)
    with pytest.raises(ValueError, match="backend"):
        StreamQ("MlpPolicy", "CartPole-v1", backend="numba")
    with pytest.raises(ValueError, match="Discrete action space"):
        StreamQPolicy(spaces.Box(-1, 1, (3,)), spaces.Box(-1, 1, (2,)), lambda _: 1.0)
    with pytest.raises(ValueError, match="Box observation"):
        StreamQ("MlpPolicy", "Blackjack-v1")


# ---------------------------------------------------------------------------------------------- learning
@pytest.mark.slow
def test_learns_cartpole() -> None:
    """
    Budget: 20,000 steps with the paper's defaults (ε 1 → 0.01 over the first 5% = 1,000 steps).
    Measured, seeds 0–2: greedy evaluation (10 episodes) 500 / 500 / 500 with both backends; mean of the
    last 20 training episodes 500 / 500 / 482 (autograd) and 500 / 499.9 / 436.6 (fused).
    Threshold (seed 0): greedy evaluation ≥ 400 and last-20 training mean ≥ 300 (ε = 0.01 exploration).
    """
    returns, mean_eval = run_cartpole(StreamQ, 20_000, seed=0)
    assert mean_eval >= 400.0, mean_eval
    assert returns[-20:].mean() >= 300.0, returns[-20:]


@pytest.mark.slow
def test_improves_on_minatar_breakout() -> None:
    """
    Budget: 50,000 steps, paper defaults (ε 1 → 0.01 over the first 2,500 steps). The random policy's
    mean return is measured here (0.46 over 200 episodes). Measured mean of the last 100 training
    episodes: 3.02 / 4.70 / 2.96 (fused backend, seeds 0–2), 3.2 (autograd, seed 0, last 50).
    Threshold (seed 0): last 100 training episodes ≥ max(5 × random, 2).
    """
    pytest.importorskip("minatar")
    random_return = random_breakout_return(200, seed=0)
    returns = run_breakout(StreamQ, 50_000, seed=0)
    assert returns[-100:].mean() >= max(5.0 * random_return, 2.0), (returns[-100:].mean(), random_return)


@pytest.mark.parametrize("backend", BACKENDS)
def test_trace_cut_after_update_reproduces_the_official_ordering(backend: str) -> None:
    """``trace_cut="after_update"``: a non-greedy step updates with the full trace, then zeroes it."""
    model = StreamQ(
        "MlpPolicy", "CartPole-v1", seed=1, backend=backend, policy_kwargs=SMALL_NET, trace_cut="after_update",
        exploration_initial_eps=0.5, exploration_final_eps=0.5,
    )  # fmt: skip
    script = ["greedy", "greedy", "greedy", "other", "greedy", "same", "other", "greedy"] * 10
    model.rng = ScriptedRng(model, script)  # type: ignore[assignment]
    records = record_updates(model)
    model.learn(len(script), log_interval=None)
    decay = model.gamma * model.lamda
    n_full_trace_updates = 0
    for mode, rec in zip(script, records):
        _, non_greedy = rec.action
        assert non_greedy == (mode == "other")
        if rec.done or non_greedy:
            assert all(float(z.abs().sum()) == 0.0 for z in rec.z_after)
            n_full_trace_updates += non_greedy and any(bool(z.abs().sum() > 0) for z in rec.z_before)
        else:
            net = rec.net_before
            q = net(torch.as_tensor(rec.obs))[0, rec.action[0]]
            grads = torch.autograd.grad(q, list(net.parameters()))
            assert_tensors_close(rec.z_after, [decay * z + g for z, g in zip(rec.z_before, grads)])
    assert n_full_trace_updates > 3
    with pytest.raises(ValueError, match="trace_cut"):
        StreamQ("MlpPolicy", "CartPole-v1", trace_cut="never")
