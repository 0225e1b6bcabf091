"""
Optuna samplers for ``train -optimize`` with the names this integration adds.

The paper's point is that the stream-x algorithms need no tuning; these samplers exist so that the
zoo's optimization works with every registered name (e.g. to check the sensitivity to λ and κ, or to
tune the step size of the classic baselines). The streaming baselines (``ppo1``, ``sac1``, ``dqn1``)
reuse rl_zoo3's samplers and then pin their defining constants (batch / buffer / rollout of 1).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import optuna
from rl_zoo3 import hyperparams_opt as zoo_opt

Sampler = Callable[[optuna.Trial, int, int, dict], dict[str, Any]]
Converter = Callable[[dict[str, Any]], dict[str, Any]]

#: the constants that make a batch baseline a streaming one
STREAMING_CONSTANTS: dict[str, dict[str, Any]] = {
    "ppo1": {"n_steps": 1, "batch_size": 1, "n_epochs": 1, "normalize_advantage": False},
    "sac1": {"buffer_size": 1, "batch_size": 1, "learning_starts": 0, "train_freq": 1, "gradient_steps": 1},
    "dqn1": {
        "buffer_size": 1,
        "batch_size": 1,
        "learning_starts": 0,
        "train_freq": 1,
        "gradient_steps": 1,
        "target_update_interval": 1,
    },
}
_BASE = {"ppo1": "ppo", "sac1": "sac", "dqn1": "dqn"}
LAMBDAS = [0.0, 0.5, 0.8, 0.9, 0.95]


def sample_stream_ac_params(trial: optuna.Trial, n_actions: int, n_envs: int, additional_args: dict) -> dict[str, Any]:
    """λ, the two κ of ObGD and the entropy coefficient of Stream AC(λ) (α stays 1)."""
    return {
        "lamda": trial.suggest_categorical("lamda", LAMBDAS),
        "actor_kappa": trial.suggest_float("actor_kappa", 1.0, 5.0),
        "critic_kappa": trial.suggest_float("critic_kappa", 1.0, 5.0),
        "entropy_coef": trial.suggest_float("entropy_coef", 1e-4, 0.1, log=True),
    }


def sample_stream_q_params(trial: optuna.Trial, n_actions: int, n_envs: int, additional_args: dict) -> dict[str, Any]:
    """λ, κ and the exploration fraction of Stream Q(λ) / SARSA(λ) (α stays 1)."""
    return {
        "lamda": trial.suggest_categorical("lamda", LAMBDAS),
        "kappa": trial.suggest_float("kappa", 1.0, 5.0),
        "exploration_fraction": trial.suggest_float("exploration_fraction", 0.01, 0.3, log=True),
    }


def sample_classic_params(trial: optuna.Trial, n_actions: int, n_envs: int, additional_args: dict) -> dict[str, Any]:
    """Adam's step size and λ of the classic baselines."""
    return {
        "learning_rate": trial.suggest_float("learning_rate", 1e-9, 1e-3, log=True),
        "lamda": trial.suggest_categorical("lamda", LAMBDAS),
    }


def _identity(params: dict[str, Any]) -> dict[str, Any]:
    return dict(params)


def _streaming_sampler(name: str) -> Sampler:
    base = zoo_opt.HYPERPARAMS_SAMPLER[_BASE[name]]

    def sample(trial: optuna.Trial, n_actions: int, n_envs: int, additional_args: dict) -> dict[str, Any]:
        return {**base(trial, n_actions, n_envs, additional_args), **STREAMING_CONSTANTS[name]}

    sample.__doc__ = f"rl_zoo3's {_BASE[name]} sampler with the {name} constants {STREAMING_CONSTANTS[name]}"
    return sample


def _streaming_converter(name: str) -> Converter:
    base = zoo_opt.HYPERPARAMS_CONVERTER[_BASE[name]]

    def convert(params: dict[str, Any]) -> dict[str, Any]:
        return {**base(params), **STREAMING_CONSTANTS[name]}

    return convert


def samplers() -> dict[str, tuple[Sampler, Converter]]:
    """``name → (sampler, converter)`` for every name of :data:`sb3_stream.zoo.registry.ALGO_ENTRIES`."""
    table: dict[str, tuple[Sampler, Converter]] = {
        "stream_ac": (sample_stream_ac_params, _identity),
        "stream_q": (sample_stream_q_params, _identity),
        "stream_sarsa": (sample_stream_q_params, _identity),
        "classic_ac": (sample_classic_params, _identity),
        "classic_q": (sample_classic_params, _identity),
        "classic_sarsa": (sample_classic_params, _identity),
    }
    for name in STREAMING_CONSTANTS:
        table[name] = (_streaming_sampler(name), _streaming_converter(name))
    return table


def register_samplers() -> None:
    """Add the samplers and converters to rl_zoo3's tables (in place; idempotent)."""
    for name, (sampler, converter) in samplers().items():
        zoo_opt.HYPERPARAMS_SAMPLER[name] = sampler  # type: ignore[assignment]
        zoo_opt.HYPERPARAMS_CONVERTER[name] = converter  # type: ignore[assignment]
