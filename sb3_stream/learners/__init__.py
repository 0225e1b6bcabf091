"""
The per-step learners of the stream-x algorithms and the choice of their backend: the fused numba kernels
(:mod:`sb3_stream.fused`) when they support the model, else the autograd reference
(:mod:`sb3_stream.learners.autograd`).

``backend`` is ``"auto"`` (fused when supported, else autograd), ``"fused"`` (a ``ValueError`` naming the reason
when unsupported) or ``"autograd"``. The factories return the learner and a message explaining the choice.
"""

from __future__ import annotations

from collections.abc import Callable
from types import ModuleType
from typing import TYPE_CHECKING, TypeVar

import torch
from torch import nn

from sb3_stream.common.learner import BACKENDS, ACLearner, ActionDraws, Learner, ValueLearner
from sb3_stream.learners.autograd import AutogradACLearner, AutogradValueLearner, StepGuard, all_finite

if TYPE_CHECKING:
    from sb3_stream.stream_ac.policies import StreamACPolicy

__all__ = [
    "BACKENDS",
    "AutogradACLearner",
    "AutogradValueLearner",
    "StepGuard",
    "all_finite",
    "make_ac_learner",
    "make_value_learner",
]

_L = TypeVar("_L", bound=Learner)


def _choose(backend: str, fused: Callable[[ModuleType], _L], autograd: Callable[[], _L]) -> tuple[_L, str]:
    """
    :param fused: builds the fused learner from the ``sb3_stream.fused.learners`` module (raising
        ``UnsupportedNetwork`` with the reason when it cannot)
    :param autograd: builds the autograd learner
    """
    if backend not in BACKENDS:
        raise ValueError(f"Invalid backend={backend!r}: expected one of {BACKENDS}")
    if backend == "autograd":
        return autograd(), "requested"
    try:
        from sb3_stream.fused import learners as fused_learners
    except ImportError as err:
        reason = f"fused backend not importable: {err}"
    else:
        try:
            learner = fused(fused_learners)
        except fused_learners.UnsupportedNetwork as err:
            reason = str(err)
        else:
            return learner, fused_learners.fused_message(learner)
    if backend == "fused":
        raise ValueError(f"backend='fused' was requested but the fused backend cannot run this model: {reason}")
    return autograd(), f"autograd ({reason})"


def make_ac_learner(
    policy: StreamACPolicy, gamma: float, entropy_coef: float, draws: ActionDraws, backend: str
) -> tuple[ACLearner, str]:
    """
    The Stream AC(λ) learner of ``policy`` (its ``optimizer`` holds the actor and critic groups and their traces).

    :param policy: the actor-critic policy
    :param gamma: discount factor γ
    :param entropy_coef: entropy coefficient τ
    :param draws: the standard draws of the actions
    :param backend: ``"auto"``, ``"fused"`` or ``"autograd"``
    :return: the learner and a message explaining the choice
    """
    return _choose(
        backend,
        lambda fused: fused.FusedACLearner(policy, gamma, entropy_coef, draws),
        lambda: AutogradACLearner(policy, gamma, entropy_coef, draws),
    )


def make_value_learner(
    network: nn.Module, optimizer: torch.optim.Optimizer, n_outputs: int, backend: str
) -> tuple[ValueLearner, str]:
    """
    The learner of a value network (Stream Q(λ), SARSA(λ), TD(λ)).

    :param network: the value network (its leaf modules in registration order are the forward pass)
    :param optimizer: its stream optimizer
    :param n_outputs: number of outputs of the network (actions, or 1)
    :param backend: ``"auto"``, ``"fused"`` or ``"autograd"``
    :return: the learner and a message explaining the choice
    """
    return _choose(
        backend,
        lambda fused: fused.FusedValueLearner(network, optimizer, n_outputs),
        lambda: AutogradValueLearner(network, optimizer),
    )
