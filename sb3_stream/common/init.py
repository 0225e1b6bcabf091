"""SparseInit (Algorithm 1 of the stream-x paper) and the LeCun-uniform initialization it builds on."""

from __future__ import annotations

import math

import torch
from torch import nn

#: Layer types that :func:`sparse_init_` and :func:`lecun_init_` initialize.
INIT_LAYERS = (nn.Linear, nn.Conv1d, nn.Conv2d, nn.Conv3d)


def _fan_in(weight: torch.Tensor) -> int:
    if weight.dim() < 2:
        raise ValueError(
            f"SparseInit needs a weight with at least 2 dims (out, in, ...), got shape {tuple(weight.shape)}"
        )
    return int(weight[0].numel())  # in_features for Linear; c_in · kh · kw for Conv


def n_zeros_per_unit(fan_in: int, sparsity: float) -> int:
    """Number of inputs zeroed per output unit: ``ceil(sparsity · fan_in)``."""
    return math.ceil(sparsity * fan_in)


@torch.no_grad()
def sparse_init_weight_(
    weight: torch.Tensor, sparsity: float = 0.9, generator: torch.Generator | None = None
) -> torch.Tensor:
    """
    In place: ``W ~ U[−1/√fan_in, 1/√fan_in]``, then for every output unit (row of a Linear weight,
    output channel of a Conv kernel) exactly ``ceil(sparsity · fan_in)`` randomly chosen inputs are
    set to zero.

    :param weight: weight of shape ``(out, in)`` or ``(out, in, *kernel)``
    :param sparsity: fraction ``s`` of zero weights per output unit, in ``[0, 1]``
    :param generator: optional torch generator (default: the global RNG)
    :return: ``weight``
    """
    if not (0.0 <= sparsity <= 1.0):
        raise ValueError(f"Invalid sparsity={sparsity!r}: expected a fraction in [0, 1]")
    fan_in = _fan_in(weight)
    bound = 1.0 / math.sqrt(fan_in)
    weight.uniform_(-bound, bound, generator=generator)
    n_zeros = n_zeros_per_unit(fan_in, sparsity)
    if n_zeros == 0:
        return weight
    flat = weight.view(weight.shape[0], fan_in)
    for unit in range(weight.shape[0]):
        idx = torch.randperm(fan_in, generator=generator)[:n_zeros]
        flat[unit, idx] = 0.0
    return weight


@torch.no_grad()
def sparse_init_(module: nn.Module, sparsity: float = 0.9, generator: torch.Generator | None = None) -> nn.Module:
    """
    Apply SparseInit to every Linear / Conv layer of ``module`` (recursively): sparse LeCun-uniform
    weights (see :func:`sparse_init_weight_`) and zero biases.

    :param module: a layer or a network
    :param sparsity: fraction ``s`` of zero weights per output unit (paper: 0.9)
    :param generator: optional torch generator
    :return: ``module``
    """
    for layer in module.modules():
        if isinstance(layer, INIT_LAYERS):
            sparse_init_weight_(layer.weight, sparsity, generator)
            if layer.bias is not None:
                layer.bias.zero_()
    return module


@torch.no_grad()
def lecun_init_(module: nn.Module, generator: torch.Generator | None = None) -> nn.Module:
    """Dense LeCun-uniform weights and zero biases (the "SparseInit off" ablation)."""
    return sparse_init_(module, sparsity=0.0, generator=generator)
