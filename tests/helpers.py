"""
Helpers shared by the test modules (imported as ``helpers``; the fixtures are in ``conftest.py``): copies of a
model's weights and traces, a recorder of the updates with a direct transcription of the paper's value-based
updates, and the learning runs used by the threshold tests.
"""

from __future__ import annotations

import copy
from collections.abc import Callable
from typing import Any, NamedTuple

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.monitor import Monitor
from torch import nn

from sb3_stream.common.optim import TRACE_KEY

#: the backends every algorithm test runs with ("auto" picks the fused kernels where they apply)
BACKENDS = ["autograd", "auto"]
SMALL_NET = {"net_arch": [16, 16]}


def snapshot(model: Any) -> dict[str, torch.Tensor]:
    """
    Copies of everything a model learns: the policy's state dict (weights and observation statistics) and every
    tensor of its optimizer state (eligibility traces, Adaptive ObGD moments), by parameter position.
    """
    state = {key: value.detach().clone() for key, value in model.policy.state_dict().items()}
    optimizer = model.policy.optimizer
    for i, p in enumerate(model.policy.parameters()):
        for key, value in optimizer.state[p].items():
            if torch.is_tensor(value):
                state[f"optimizer.{i}.{key}"] = value.detach().clone()
    return state


def assert_same_snapshot(actual: dict[str, torch.Tensor], expected: dict[str, torch.Tensor]) -> None:
    """Bit-equality of two :func:`snapshot` results."""
    assert actual.keys() == expected.keys()
    for key, value in expected.items():
        torch.testing.assert_close(actual[key], value, rtol=0, atol=0, msg=key)


def traces(model: Any) -> list[torch.Tensor]:
    """Copies of the eligibility traces of the model's network, in parameter order."""
    optimizer = model.policy.optimizer
    out = []
    for p in model.policy.q_net.parameters():
        z = optimizer.state[p].get(TRACE_KEY)
        out.append(torch.zeros_like(p) if z is None else z.detach().clone())
    return out


def weights(model: Any) -> list[torch.Tensor]:
    return [p.detach().clone() for p in model.policy.q_net.parameters()]


def assert_tensors_close(actual: list[torch.Tensor], expected: list[torch.Tensor], atol: float = 1e-5) -> None:
    assert len(actual) == len(expected)
    for a, e in zip(actual, expected):
        torch.testing.assert_close(a, e, atol=atol, rtol=0.0 if atol == 0.0 else 1e-4)


class Transition(NamedTuple):
    """One call of ``_stream_update`` with the network and traces just before it and the state just after."""

    net_before: nn.Module
    z_before: list[torch.Tensor]
    obs: np.ndarray
    action: Any
    reward: float
    next_obs: np.ndarray
    terminated: bool
    done: bool
    w_after: list[torch.Tensor]
    z_after: list[torch.Tensor]
    extra: dict[str, Any]


def record_updates(
    model: Any, before: Callable[[], dict[str, Any]] | None = None, after: Callable[[], dict[str, Any]] | None = None
) -> list[Transition]:
    """
    Wrap ``model._stream_update`` to record every transition with the weights and traces around it
    (``extra`` holds ``model._next_action`` after the update and what ``before`` / ``after`` return).
    """
    records: list[Transition] = []
    original = model._stream_update

    def wrapper(obs, action, reward, next_obs, terminated, done, new_obs):  # type: ignore[no-untyped-def]
        net_before = copy.deepcopy(model.policy.q_net)
        z_before = traces(model)
        extra = before() if before is not None else {}
        original(obs, action, reward, next_obs, terminated, done, new_obs)
        extra.update(next_action=getattr(model, "_next_action", None), **(after() if after is not None else {}))
        records.append(
            Transition(
                net_before, z_before, obs.copy(), action, reward, next_obs.copy(), terminated, done,
                weights(model), traces(model), extra,
            )
        )  # fmt: skip

    model._stream_update = wrapper
    return records


def reference_update(
    rec: Transition, gamma: float, lamda: float, alpha: float, kappa: float, cut: bool, next_index: int | None = None
) -> tuple[list[torch.Tensor], list[torch.Tensor], float]:
    """
    A direct transcription of Algorithm 8 (``next_index=None``) / the SARSA algorithm (``next_index=A′``)
    of the paper for one step, with ObGD (Algorithm 3) written out.

    :return: the weights and trace after the step, and δ
    """
    net = copy.deepcopy(rec.net_before)
    params = list(net.parameters())
    with torch.no_grad():
        q_next = net(torch.as_tensor(rec.next_obs))[0]
    bootstrap = float(q_next.max()) if next_index is None else float(q_next[next_index])
    if rec.terminated:  # q̂(S′, ·) ≐ 0 at a terminal state
        bootstrap = 0.0
    q = net(torch.as_tensor(rec.obs))[0, rec.action[0]]
    delta = rec.reward + gamma * bootstrap - float(q.detach())
    grads = torch.autograd.grad(q, params)
    # if A is non-greedy: z ← 0;  z ← γλz + ∇q̂(S, A)
    z = [(torch.zeros_like(z0) if cut else gamma * lamda * z0) + g for z0, g in zip(rec.z_before, grads)]
    # ObGD: δ̄ = max(|δ|, 1); M = α κ δ̄ ‖z‖₁; α ← min(α/M, α); w ← w + α δ z
    delta_bar = max(abs(delta), 1.0)
    bound = alpha * kappa * delta_bar * float(sum(zi.abs().sum() for zi in z))
    step = min(alpha / bound, alpha)
    w = [p.detach() + step * delta * zi for p, zi in zip(params, z)]
    if rec.done:  # new episode: z ← 0
        z = [torch.zeros_like(zi) for zi in z]
    return w, z, delta


class ScriptedRng:
    """
    Stands in for ``model.rng``: ``random()`` returns 0 (explore) or 0.999 (greedy) following ``script``;
    ``integers(n)`` returns the greedy action of the current observation (``"same"``) or another one
    (``"other"``). Script entries: ``"greedy"``, ``"same"``, ``"other"``.
    """

    def __init__(self, model: Any, script: list[str]) -> None:
        self.model = model
        self.script = script
        self.i = -1

    def random(self) -> float:
        self.i += 1
        return 0.999 if self.script[self.i] == "greedy" else 0.0

    def integers(self, n: int) -> int:
        greedy = int(np.argmax(self.model.learner.values(self.model._last_obs)))
        return greedy if self.script[self.i] == "same" else (greedy + 1) % n


class StepRecorder(BaseCallback):
    """Records an attribute of the model (or a local of ``learn``) after every step."""

    def __init__(self, fn: Callable[[BaseCallback], Any]) -> None:
        super().__init__()
        self.fn = fn
        self.values: list[Any] = []

    def _on_step(self) -> bool:
        self.values.append(self.fn(self))
        return True


# ---------------------------------------------------------------------------------------------- policy
def run_cartpole(cls: type, steps: int, seed: int) -> tuple[np.ndarray, float]:
    """Train on CartPole-v1; return the training episode returns and a deterministic evaluation (10 episodes)."""
    env = Monitor(gym.make("CartPole-v1"))
    model = cls("MlpPolicy", env, seed=seed)
    model.learn(steps, log_interval=None)
    mean_eval, _ = evaluate_policy(model, model.wrap_eval_env("CartPole-v1"), n_eval_episodes=10, deterministic=True)
    return np.asarray(env.get_episode_rewards()), float(mean_eval)


def random_breakout_return(episodes: int, seed: int) -> float:
    """Mean return of the uniformly random policy on MinAtar Breakout."""
    from sb3_stream.envs import make_minatar_env

    env = Monitor(make_minatar_env("breakout"))
    env.reset(seed=seed)
    env.action_space.seed(seed)
    while len(env.get_episode_rewards()) < episodes:
        _, _, terminated, truncated, _ = env.step(env.action_space.sample())
        if terminated or truncated:
            env.reset()
    return float(np.mean(env.get_episode_rewards()))


def run_breakout(cls: type, steps: int, seed: int) -> np.ndarray:
    """Train with the paper's MinAtar network and defaults; return the training episode returns."""
    from sb3_stream.envs import make_minatar_env

    env = Monitor(make_minatar_env("breakout"))
    model = cls("CnnPolicy", env, seed=seed)
    model.learn(steps, log_interval=None)
    return np.asarray(env.get_episode_rewards())
