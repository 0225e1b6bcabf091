"""SparseInit zero counts and ranges; per-sample LayerNorm statistics."""

from __future__ import annotations

import math

import pytest
import torch
from torch import nn

from sb3_stream.common.init import lecun_init_, n_zeros_per_unit, sparse_init_
from sb3_stream.common.layers import LayerNormLeakyReLU, layer_norm


@pytest.mark.parametrize(
    "layer", [nn.Linear(37, 11), nn.Linear(128, 128), nn.Conv2d(4, 16, 3), nn.Conv2d(3, 8, (5, 2))]
)
@pytest.mark.parametrize("sparsity", [0.9, 0.5, 0.0])
def test_sparse_init_zero_counts_range_and_bias(layer: nn.Module, sparsity: float) -> None:
    torch.manual_seed(0)
    nn.init.constant_(layer.bias, 1.0)
    sparse_init_(layer, sparsity)
    weight = layer.weight.detach()
    fan_in = weight[0].numel()
    per_unit_zeros = (weight.reshape(weight.shape[0], -1) == 0).sum(dim=1)
    expected = math.ceil(sparsity * fan_in)
    assert n_zeros_per_unit(fan_in, sparsity) == expected
    assert torch.all(per_unit_zeros == expected), per_unit_zeros
    bound = 1.0 / math.sqrt(fan_in)
    assert float(weight.abs().max()) <= bound
    nonzero = weight[weight != 0]
    # the surviving weights spread over the LeCun range
    assert float(nonzero.abs().max()) > 0.5 * bound
    assert torch.all(layer.bias == 0)


def test_sparse_init_zeros_differ_between_units_and_network_wide() -> None:
    torch.manual_seed(1)
    net = nn.Sequential(nn.Linear(20, 30), LayerNormLeakyReLU(), nn.Linear(30, 2))
    sparse_init_(net, 0.9)
    masks = net[0].weight != 0
    assert len({tuple(row.tolist()) for row in masks}) > 1
    assert int((net[2].weight != 0).sum(dim=1).max()) == 30 - 27


def test_lecun_init_is_dense() -> None:
    layer = nn.Linear(50, 10)
    lecun_init_(layer)
    assert int((layer.weight == 0).sum()) == 0
    assert float(layer.weight.abs().max()) <= 1 / math.sqrt(50)


def test_bad_sparsity() -> None:
    with pytest.raises(ValueError, match="sparsity"):
        sparse_init_(nn.Linear(3, 3), 1.5)


def test_layer_norm_is_per_sample_without_affine() -> None:
    torch.manual_seed(2)
    x = torch.randn(6, 40) * torch.arange(1, 7).unsqueeze(1) + 5.0
    y = layer_norm(x)
    torch.testing.assert_close(y.mean(dim=1), torch.zeros(6), atol=1e-5, rtol=0)
    torch.testing.assert_close(y.var(dim=1, unbiased=False), torch.ones(6), atol=1e-3, rtol=0)
    # a sample's output does not depend on the other samples of the batch
    torch.testing.assert_close(layer_norm(x[2:3]), y[2:3])
    manual = (x - x.mean(1, keepdim=True)) / torch.sqrt(x.var(1, unbiased=False, keepdim=True) + 1e-5)
    torch.testing.assert_close(y, manual, atol=1e-5, rtol=1e-5)


def test_layer_norm_leaky_relu_block() -> None:
    block = LayerNormLeakyReLU()
    assert len(list(block.parameters())) == 0
    x = torch.randn(3, 16)
    out = block(x)
    normed = layer_norm(x)
    torch.testing.assert_close(out, torch.where(normed > 0, normed, 0.01 * normed))
    conv_block = LayerNormLeakyReLU(n_feature_dims=3)
    maps = torch.randn(2, 16, 8, 8) * 3 + 1
    out = conv_block(maps)
    pre = layer_norm(maps, 3)
    torch.testing.assert_close(pre.mean(dim=(1, 2, 3)), torch.zeros(2), atol=1e-5, rtol=0)
    assert out.shape == maps.shape
