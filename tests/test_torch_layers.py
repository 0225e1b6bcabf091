"""Tests of the paper's CNN feature extractors (MinAtarCNN, AtariCNN)."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest
import torch
import torch.nn.functional as F
from stable_baselines3.common.policies import ActorCriticPolicy
from torch import nn

from sb3_stream.common.init import sparse_init_
from sb3_stream.common.layers import LayerNormLeakyReLU
from sb3_stream.common.torch_layers import AtariCNN, MinAtarCNN

torch.set_num_threads(1)


def box(shape: tuple[int, ...], high: float = 1.0, dtype: type = np.float32) -> gym.spaces.Box:
    return gym.spaces.Box(low=0, high=high, shape=shape, dtype=dtype)


def n_params(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def leaf_types(module: nn.Module) -> list[type]:
    return [type(m) for m in module.cnn]


# MinAtar channels: asterix 4, breakout 4, freeway 7, seaquest 10, space_invaders 6
@pytest.mark.parametrize("n_channels", [4, 6, 7, 10])
def test_minatar_cnn_shapes_and_parameters(n_channels: int) -> None:
    extractor = MinAtarCNN(box((n_channels, 10, 10)))
    assert extractor.features_dim == 16 * 8 * 8 == 1024
    out = extractor(torch.rand(5, n_channels, 10, 10))
    assert out.shape == (5, 1024)
    # one conv layer: 16 filters of C·3·3 weights + 16 biases; LayerNorm has no parameters
    assert n_params(extractor) == 16 * n_channels * 3 * 3 + 16
    assert leaf_types(extractor) == [nn.Conv2d, LayerNormLeakyReLU, nn.Flatten]
    assert extractor.cnn[1].n_feature_dims == 3
    conv = extractor.cnn[0]
    assert (conv.kernel_size, conv.stride, conv.out_channels) == ((3, 3), (1, 1), 16)


def test_minatar_cnn_rejects_bad_spaces() -> None:
    with pytest.raises(ValueError, match="channels-last"):
        MinAtarCNN(box((10, 10, 4)))
    with pytest.raises(ValueError, match=r"\(C, 10, 10\)"):
        MinAtarCNN(box((4, 8, 8)))
    with pytest.raises(ValueError, match="3-D"):
        MinAtarCNN(box((400,)))
    with pytest.raises(TypeError, match="Box"):
        MinAtarCNN(gym.spaces.Discrete(3))
    with pytest.raises(ValueError, match="features_dim"):
        MinAtarCNN(box((4, 10, 10)), features_dim=512)


def test_atari_cnn_shapes_and_parameters() -> None:
    extractor = AtariCNN(box((4, 84, 84), high=255, dtype=np.uint8))
    assert extractor.features_dim == 256
    out = extractor(torch.randint(0, 256, (3, 4, 84, 84)).float())
    assert out.shape == (3, 256)
    # spatial sizes: 84 → (84−8)//5+1 = 16 → (16−4)//3+1 = 5 → (5−3)//2+1 = 2, so 64·2·2 = 256 flattened
    conv1 = 32 * 4 * 8 * 8 + 32
    conv2 = 64 * 32 * 4 * 4 + 64
    conv3 = 64 * 64 * 3 * 3 + 64
    linear = 256 * (64 * 2 * 2) + 256
    assert n_params(extractor) == conv1 + conv2 + conv3 + linear == 143_776
    assert leaf_types(extractor) == [
        nn.Conv2d,
        LayerNormLeakyReLU,
        nn.Conv2d,
        LayerNormLeakyReLU,
        nn.Conv2d,
        LayerNormLeakyReLU,
        nn.Flatten,
        nn.Linear,
        LayerNormLeakyReLU,
    ]
    assert [m.n_feature_dims for m in extractor.cnn if isinstance(m, LayerNormLeakyReLU)] == [3, 3, 3, 1]
    convs = [m for m in extractor.cnn if isinstance(m, nn.Conv2d)]
    assert [(c.out_channels, c.kernel_size, c.stride) for c in convs] == [
        (32, (8, 8), (5, 5)),
        (64, (4, 4), (3, 3)),
        (64, (3, 3), (2, 2)),
    ]
    assert AtariCNN(box((4, 84, 84)), features_dim=64)(torch.rand(1, 4, 84, 84)).shape == (1, 64)


def test_atari_cnn_rejects_bad_spaces() -> None:
    with pytest.raises(ValueError, match="large enough"):
        AtariCNN(box((84, 84, 4)))  # channels last: width 4 < kernel 8
    with pytest.raises(ValueError, match="3-D"):
        AtariCNN(box((4, 84)))
    with pytest.raises(ValueError, match="features_dim"):
        AtariCNN(box((4, 84, 84)), features_dim=0)


@pytest.mark.parametrize("make", [lambda: MinAtarCNN(box((4, 10, 10))), lambda: AtariCNN(box((4, 84, 84)))])
def test_sparse_init_zeros_per_output_unit(make) -> None:
    extractor = sparse_init_(make(), sparsity=0.9, generator=torch.Generator().manual_seed(0))
    layers = [m for m in extractor.cnn if isinstance(m, (nn.Conv2d, nn.Linear))]
    assert layers
    for layer in layers:
        weight = layer.weight.detach()
        fan_in = weight[0].numel()
        zeros_per_unit = (weight.reshape(weight.shape[0], fan_in) == 0).sum(dim=1)
        assert torch.all(zeros_per_unit == math.ceil(0.9 * fan_in)), type(layer)
        assert torch.all(weight.abs() <= 1 / math.sqrt(fan_in))
        assert torch.all(layer.bias == 0)


def _pre_activations(extractor: nn.Module, observations: torch.Tensor) -> list[torch.Tensor]:
    """Outputs of every LayerNorm+LeakyReLU, mapped back through the LeakyReLU to the normalized values."""
    outputs: list[torch.Tensor] = []
    hooks = [
        m.register_forward_hook(lambda _m, _i, out: outputs.append(out.detach()))
        for m in extractor.cnn
        if isinstance(m, LayerNormLeakyReLU)
    ]
    try:
        extractor(observations)
    finally:
        for hook in hooks:
            hook.remove()
    return [torch.where(out >= 0, out, out / 0.01) for out in outputs]


@pytest.mark.parametrize(
    "make, shape",
    [(lambda: MinAtarCNN(box((4, 10, 10))), (4, 10, 10)), (lambda: AtariCNN(box((4, 84, 84))), (4, 84, 84))],
)
def test_layer_norm_is_per_sample(make, shape: tuple[int, ...]) -> None:
    torch.manual_seed(0)
    extractor = make()
    # samples on wildly different scales: a batch-wide normalization would not give unit variance per sample
    scales = torch.tensor([1.0, 255.0, 1e-2, 30.0]).view(-1, 1, 1, 1)
    observations = torch.rand(4, *shape) * scales + torch.arange(4.0).view(-1, 1, 1, 1) * 100
    with torch.no_grad():
        normalized = _pre_activations(extractor, observations)
        assert len(normalized) == sum(isinstance(m, LayerNormLeakyReLU) for m in extractor.cnn)
        for values in normalized:
            per_sample = values.flatten(start_dim=1)  # C×H×W (or features) of each sample
            assert torch.allclose(per_sample.mean(dim=1), torch.zeros(4), atol=1e-4)
            assert torch.allclose(per_sample.var(dim=1, unbiased=False), torch.ones(4), atol=1e-2)
        batched = extractor(observations)
        for i in range(4):
            assert torch.allclose(extractor(observations[i : i + 1])[0], batched[i], atol=1e-5)


def test_forward_does_not_scale_pixels() -> None:
    torch.manual_seed(0)
    extractor = AtariCNN(box((4, 84, 84), high=255, dtype=np.uint8))
    for m in extractor.cnn:
        if isinstance(m, (nn.Conv2d, nn.Linear)):
            nn.init.uniform_(m.bias, -1.0, 1.0)  # with biases, LayerNorm no longer hides an input scaling

    def manual(x: torch.Tensor) -> torch.Tensor:
        for m in extractor.cnn:
            if isinstance(m, LayerNormLeakyReLU):
                x = F.leaky_relu(F.layer_norm(x, x.shape[-m.n_feature_dims :]), 0.01)
            else:
                x = m(x)
        return x

    x = torch.randint(0, 256, (2, 4, 84, 84)).float()
    with torch.no_grad():
        out = extractor(x)
        assert torch.allclose(out, manual(x), atol=1e-5)
        assert not torch.allclose(out, manual(x / 255.0), atol=1e-3)


def test_extractors_plug_into_sb3_policy() -> None:
    space = box((4, 10, 10))
    policy = ActorCriticPolicy(
        space,
        gym.spaces.Discrete(3),
        lambda _: 1e-3,
        net_arch=[128],
        features_extractor_class=MinAtarCNN,
        normalize_images=False,
        share_features_extractor=False,
    )
    obs = torch.as_tensor(np.stack([space.sample() for _ in range(2)]))
    actions, values, log_prob = policy(obs)
    assert actions.shape == (2,) and values.shape == (2, 1) and log_prob.shape == (2,)
    assert isinstance(policy.pi_features_extractor, MinAtarCNN)
