"""LayerNorm networks: parameter-free per-sample LayerNorm before each LeakyReLU."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

LAYER_NORM_EPS = 1e-5
LEAKY_RELU_SLOPE = 0.01


def layer_norm(x: torch.Tensor, n_feature_dims: int = 1, eps: float = LAYER_NORM_EPS) -> torch.Tensor:
    """
    Normalize every sample over its own last ``n_feature_dims`` dimensions (no learned affine):
    ``(a − mean(a)) / √(var(a) + ε)`` with the population variance.
    """
    return F.layer_norm(x, x.shape[-n_feature_dims:], eps=eps)


class LayerNormLeakyReLU(nn.Module):
    """
    ``leaky_relu(layer_norm(x))``: the activation of the paper's LayerNorm networks. It has no
    parameters, so it drops into ``activation_fn`` of SB3's ``MlpExtractor`` / ``create_mlp``.

    :param n_feature_dims: trailing dimensions normalized per sample (1 for MLPs, 3 for conv maps C×H×W)
    :param negative_slope: LeakyReLU slope
    :param eps: LayerNorm ε
    """

    def __init__(self, n_feature_dims: int = 1, negative_slope: float = LEAKY_RELU_SLOPE, eps: float = LAYER_NORM_EPS):
        super().__init__()
        self.n_feature_dims = n_feature_dims
        self.negative_slope = negative_slope
        self.eps = eps

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.leaky_relu(layer_norm(x, self.n_feature_dims, self.eps), self.negative_slope)

    def extra_repr(self) -> str:
        return f"n_feature_dims={self.n_feature_dims}, negative_slope={self.negative_slope}, eps={self.eps}"


class LeakyReLU(nn.LeakyReLU):
    """LeakyReLU with the paper's slope; the activation of the "LayerNorm off" ablation."""

    def __init__(self, negative_slope: float = LEAKY_RELU_SLOPE) -> None:
        super().__init__(negative_slope)
