"""Policies of Stream TD(λ): the stream-x value network with a single output, ``v̂(S)``."""

from __future__ import annotations

from typing import Any

import torch
from gymnasium import spaces
from stable_baselines3.common.type_aliases import PyTorchObs, Schedule

from sb3_stream.stream_q.policies import CnnPolicy, StreamQPolicy


class StreamValuePolicy(StreamQPolicy):
    """
    State-value network ``v̂(S)`` of Stream TD(λ): :class:`~sb3_stream.stream_q.policies.StreamQPolicy`
    with one output (``q_net`` is ``v̂``), for any action space. It has no actions of its own:
    ``predict`` raises; use :meth:`predict_values`.

    :param observation_space: observation space
    :param action_space: the environment's action space (any; the behaviour policy acts)
    :param lr_schedule: step-size schedule (``lr_schedule(1)`` is α)
    :param kwargs: the other arguments of ``StreamQPolicy`` (``net_arch`` (default ``[128, 128]``),
        ``activation_fn``, ``layer_norm``, ``sparse_init``, ``sparsity``, ``kappa``,
        ``features_extractor_class``, ``features_extractor_kwargs``, ``normalize_images``,
        ``optimizer_class``, ``optimizer_kwargs``); ``n_outputs`` is always 1
    """

    def __init__(
        self, observation_space: spaces.Space, action_space: spaces.Space, lr_schedule: Schedule, **kwargs: Any
    ):
        kwargs["n_outputs"] = 1
        super().__init__(observation_space, action_space, lr_schedule, **kwargs)

    def predict_values(self, obs: PyTorchObs) -> torch.Tensor:
        """``v̂(S)`` for a batch of the environment's own observations, shape ``(batch,)``."""
        return self.q_values(obs)[:, 0]

    def _predict(self, obs: PyTorchObs, deterministic: bool = True) -> torch.Tensor:
        raise NotImplementedError(
            "StreamValuePolicy is a state-value network v̂(S) and chooses no actions: use predict_values(); "
            "in StreamTD the actions come from the behavior_policy"
        )


MlpPolicy = StreamValuePolicy


class CnnValuePolicy(StreamValuePolicy, CnnPolicy):
    """
    ``v̂(S)`` for pixel inputs: ``AtariCNN`` for ``(C, 84, 84)`` frames, ``MinAtarCNN`` otherwise, then
    FC 128 and one output (see :class:`~sb3_stream.stream_q.policies.CnnPolicy`).
    """
