"""
The convolutional feature extractors of the stream-x paper (Appendix F), as SB3 ``BaseFeaturesExtractor``
subclasses for ``policy_kwargs=dict(features_extractor_class=..., normalize_images=False)``.

Both networks put a parameter-free per-sample LayerNorm before every LeakyReLU (over C×H×W after a
convolution, over the features after a linear layer) and keep all their modules, in forward order, in a
single ``nn.Sequential`` named ``cnn``, so code that walks the leaf modules (SparseInit, a fused
kernel) sees the network exactly as it is evaluated. They do *not* divide by 255: the paper feeds
observations normalized by running statistics instead. SparseInit is applied by the policy after
building, like for the rest of the network.
"""

from __future__ import annotations

import inspect
from typing import Any

import gymnasium as gym
import torch
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from torch import nn

from sb3_stream.common.layers import LayerNormLeakyReLU, LeakyReLU

#: Spatial size of MinAtar observations (10×10 grids).
MINATAR_GRID_SIZE = 10


def _conv_output_size(size: int, kernel_size: int, stride: int) -> int:
    """Output length of an unpadded convolution along one dimension (``≤ 0`` when the input is too small)."""
    return (size - kernel_size) // stride + 1 if size >= kernel_size else 0


def _channels_first_shape(observation_space: gym.Space, name: str, expected: str) -> tuple[int, int, int]:
    """
    Check that ``observation_space`` is a 3-D ``Box`` and return its shape.

    :param observation_space: the observation space given to the extractor
    :param name: name of the extractor, for error messages
    :param expected: human-readable expected shape, for error messages
    :return: ``(C, H, W)``
    """
    if not isinstance(observation_space, gym.spaces.Box):
        raise TypeError(f"{name} needs a Box observation space of shape {expected}, got {observation_space}")
    shape = observation_space.shape
    if len(shape) != 3:
        raise ValueError(
            f"{name} needs a 3-D channels-first image observation of shape {expected}, "
            f"got shape {shape} ({len(shape)}-D)"
        )
    return int(shape[0]), int(shape[1]), int(shape[2])


def _activation(layer_norm: bool, n_feature_dims: int) -> nn.Module:
    return LayerNormLeakyReLU(n_feature_dims=n_feature_dims) if layer_norm else LeakyReLU()


def with_layer_norm_switch(
    extractor_class: type[BaseFeaturesExtractor], kwargs: dict[str, Any] | None, layer_norm: bool
) -> dict[str, Any]:
    """``kwargs`` plus ``layer_norm`` for extractors that accept it (so the policy's switch reaches the CNN)."""
    kwargs = dict(kwargs or {})
    if "layer_norm" in inspect.signature(extractor_class.__init__).parameters:
        kwargs.setdefault("layer_norm", layer_norm)
    return kwargs


class MinAtarCNN(BaseFeaturesExtractor):
    """
    The paper's MinAtar network body: ``Conv2d(C, 16, 3×3, stride 1) → LayerNorm(C×H×W) → LeakyReLU →
    Flatten``, i.e. ``16 · 8 · 8 = 1024`` features for a 10×10 grid. The policy's ``net_arch`` adds the
    hidden layer of 128 units and the head.

    :param observation_space: a ``Box`` of shape ``(C, 10, 10)``, channels first (see
        :class:`sb3_stream.envs.minatar.MinAtarObservation`)
    :param features_dim: number of output features; must equal ``n_filters · 8 · 8`` (it is fixed by the
        convolution and only checked)
    :param n_filters: number of convolution filters (paper: 16)
    :param layer_norm: LayerNorm before the LeakyReLU (``False``: plain LeakyReLU, the ablation)
    """

    def __init__(
        self, observation_space: gym.Space, features_dim: int = 1024, n_filters: int = 16, layer_norm: bool = True
    ) -> None:
        n_channels, height, width = _channels_first_shape(observation_space, "MinAtarCNN", "(C, 10, 10)")
        if (height, width) != (MINATAR_GRID_SIZE, MINATAR_GRID_SIZE):
            hint = ""
            if (n_channels, height) == (MINATAR_GRID_SIZE, MINATAR_GRID_SIZE):
                hint = " (this looks channels-last: wrap the env with sb3_stream.envs.MinAtarObservation)"
            raise ValueError(
                f"MinAtarCNN needs a channels-first observation of shape (C, 10, 10), "
                f"got shape {observation_space.shape}{hint}"
            )
        if n_filters < 1:
            raise ValueError(f"Invalid n_filters={n_filters!r}: expected a positive integer")
        kernel_size = 3
        out_h, out_w = _conv_output_size(height, kernel_size, 1), _conv_output_size(width, kernel_size, 1)
        n_flatten = n_filters * out_h * out_w
        if features_dim != n_flatten:
            raise ValueError(
                f"Invalid features_dim={features_dim!r} for MinAtarCNN: the flattened convolution output has "
                f"{n_filters}·{out_h}·{out_w} = {n_flatten} features (features_dim is fixed by the network)"
            )
        super().__init__(observation_space, features_dim)
        self.cnn = nn.Sequential(
            nn.Conv2d(n_channels, n_filters, kernel_size=kernel_size, stride=1),
            _activation(layer_norm, n_feature_dims=3),
            nn.Flatten(),
        )

    def forward(self, observations: torch.Tensor) -> torch.Tensor:
        """
        :param observations: float tensor of shape ``(batch, C, 10, 10)`` (not divided by 255)
        :return: features of shape ``(batch, features_dim)``
        """
        return self.cnn(observations)


class AtariCNN(BaseFeaturesExtractor):
    """
    The paper's Atari network body: ``Conv(32, 8×8, stride 5) → Conv(64, 4×4, stride 3) →
    Conv(64, 3×3, stride 2) → Flatten → Linear(features_dim)``, with LayerNorm + LeakyReLU after each
    layer (over C×H×W after a convolution). On ``(4, 84, 84)`` frames the last convolution gives
    ``64 · 2 · 2 = 256`` features before the linear layer. The policy's ``net_arch`` adds the hidden
    layer of 128 units and the head.

    :param observation_space: a ``Box`` of shape ``(C, H, W)``, channels first (``(4, 84, 84)`` from
        :func:`sb3_stream.envs.atari.make_atari_env`)
    :param features_dim: width of the linear layer after the convolutions (paper: 256)
    :param layer_norm: LayerNorm before each LeakyReLU (``False``: plain LeakyReLU, the ablation)
    """

    #: ``(out_channels, kernel_size, stride)`` of the three convolutions
    CONV_LAYERS: tuple[tuple[int, int, int], ...] = ((32, 8, 5), (64, 4, 3), (64, 3, 2))

    def __init__(self, observation_space: gym.Space, features_dim: int = 256, layer_norm: bool = True) -> None:
        n_channels, height, width = _channels_first_shape(observation_space, "AtariCNN", "(C, H, W), e.g. (4, 84, 84)")
        if features_dim < 1:
            raise ValueError(f"Invalid features_dim={features_dim!r}: expected a positive integer")
        size_h, size_w = height, width
        for _, kernel_size, stride in self.CONV_LAYERS:
            size_h, size_w = (
                _conv_output_size(size_h, kernel_size, stride),
                _conv_output_size(size_w, kernel_size, stride),
            )
            if size_h < 1 or size_w < 1:
                raise ValueError(
                    f"AtariCNN needs channels-first frames large enough for its three convolutions "
                    f"(e.g. (4, 84, 84)), got shape {observation_space.shape}"
                )
        super().__init__(observation_space, features_dim)
        layers: list[nn.Module] = []
        in_channels = n_channels
        for out_channels, kernel_size, stride in self.CONV_LAYERS:
            layers += [nn.Conv2d(in_channels, out_channels, kernel_size, stride), _activation(layer_norm, 3)]
            in_channels = out_channels
        n_flatten = in_channels * size_h * size_w
        layers += [nn.Flatten(), nn.Linear(n_flatten, features_dim), _activation(layer_norm, 1)]
        self.cnn = nn.Sequential(*layers)

    def forward(self, observations: torch.Tensor) -> torch.Tensor:
        """
        :param observations: float tensor of shape ``(batch, C, H, W)`` (not divided by 255)
        :return: features of shape ``(batch, features_dim)``
        """
        return self.cnn(observations)
