"""Networks of the SB3 baselines (DQN, DQN1, PPO) on MinAtar, where SB3's ``NatureCNN`` does not fit 10×10 grids."""

from __future__ import annotations

import gymnasium as gym
import torch
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from torch import nn


class MinAtarBaselineCNN(BaseFeaturesExtractor):
    """
    The network body of MinAtar's reference DQN (Young & Tian, 2019): ``Conv2d(C, 16, 3×3, stride 1) →
    ReLU → Flatten`` (``16·8·8 = 1024`` features on 10×10 grids); the policy's ``net_arch=[128]`` adds the
    hidden layer of 128 units. Unlike :class:`sb3_stream.common.torch_layers.MinAtarCNN` it has no
    LayerNorm: it is the baselines' network, not the stream-x one.

    :param observation_space: a ``Box`` of shape ``(C, H, W)``, channels first
        (:class:`sb3_stream.envs.MinAtarObservation`)
    :param n_filters: number of convolution filters
    """

    def __init__(self, observation_space: gym.Space, n_filters: int = 16) -> None:
        shape = getattr(observation_space, "shape", None)
        if not isinstance(observation_space, gym.spaces.Box) or shape is None or len(shape) != 3:
            raise ValueError(
                f"MinAtarBaselineCNN needs a channels-first Box of shape (C, H, W), got {observation_space}"
            )
        n_channels, height, width = (int(s) for s in shape)
        if height < 3 or width < 3:
            raise ValueError(f"MinAtarBaselineCNN needs images of at least 3×3, got shape {shape}")
        n_flatten = n_filters * (height - 2) * (width - 2)
        super().__init__(observation_space, n_flatten)
        self.cnn = nn.Sequential(nn.Conv2d(n_channels, n_filters, kernel_size=3, stride=1), nn.ReLU(), nn.Flatten())

    def forward(self, observations: torch.Tensor) -> torch.Tensor:
        """
        :param observations: float tensor ``(batch, C, H, W)``
        :return: features ``(batch, 16·(H−2)·(W−2))``
        """
        return self.cnn(observations)
