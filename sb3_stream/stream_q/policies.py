"""
Policies of Stream Q(λ) / SARSA(λ): one LayerNorm action-value network ``q̂(S, ·)`` with SparseInit
and its stream optimizer. The same network with one output is the state-value network of Stream TD(λ).
"""

from __future__ import annotations

from typing import Any

import torch
from gymnasium import spaces
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor, FlattenExtractor, create_mlp
from stable_baselines3.common.type_aliases import PyTorchObs, Schedule
from stable_baselines3.common.utils import ConstantSchedule
from torch import nn

from sb3_stream.common.init import lecun_init_, sparse_init_
from sb3_stream.common.layers import LayerNormLeakyReLU, LeakyReLU
from sb3_stream.common.optim import ObGD
from sb3_stream.common.policies import NormalizedInputPolicy
from sb3_stream.common.torch_layers import with_layer_norm_switch
from sb3_stream.common.utils import DivergenceError


class StreamQPolicy(NormalizedInputPolicy, BasePolicy):
    """
    Action-value policy of the value-based stream-x algorithms: Welford observation normalization as
    the first, non-trainable stage (``obs_normalizer``), then the network
    ``q_net = nn.Sequential(features_extractor, Linear, act, …, Linear(n_outputs))`` (one module whose
    leaf modules, in registration order, are the forward pass; it takes normalized observations),
    SparseInit (or dense LeCun-uniform) on every layer with zero biases, and a one-group stream optimizer
    (κ = ``kappa``). ``predict``, ``forward`` and :meth:`q_values` take the environment's own
    observations; ``predict`` is greedy (ties go to the lowest action index); the algorithms add ε-greedy
    exploration.

    :param observation_space: observation space
    :param action_space: action space (Discrete unless ``n_outputs`` is given)
    :param lr_schedule: step-size schedule (``lr_schedule(1)`` is α)
    :param net_arch: hidden layer sizes after the features extractor (default ``[128, 128]``)
    :param activation_fn: hidden activation; default ``LayerNormLeakyReLU`` (``LeakyReLU`` when
        ``layer_norm=False``)
    :param layer_norm: use LayerNorm before the LeakyReLUs (ignored when ``activation_fn`` is given)
    :param sparse_init: SparseInit with ``sparsity`` (else dense LeCun-uniform); biases start at 0
    :param sparsity: fraction of zero weights per output unit
    :param kappa: κ of the optimizer's overshooting bound (paper: 2 for value networks)
    :param features_extractor_class: features extractor (first module of ``q_net``)
    :param features_extractor_kwargs: keyword arguments of the features extractor
    :param normalize_images: divide image observations by 255 (off: the paper normalizes
        observations with running statistics instead)
    :param optimizer_class: stream optimizer class (``ObGD`` by default)
    :param optimizer_kwargs: its keyword arguments (γ, λ, ...)
    :param n_outputs: number of network outputs (default: the number of discrete actions)
    :param normalize_observations: Welford observation normalization (else the inputs are used as they are)
    :param time_feature: the last observation entry is the time feature ``t/T − ½`` (never normalized)
    :param obs_statistics: ``"per_entry"`` (one mean and variance per observation entry) or ``"per_frame"``
        (observations stacking frames along their first axis: one per pixel, each frame normalized once as it
        arrives; see :class:`~sb3_stream.common.normalize.ObservationNormalizer`)
    """

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        lr_schedule: Schedule,
        net_arch: list[int] | None = None,
        activation_fn: type[nn.Module] | None = None,
        layer_norm: bool = True,
        sparse_init: bool = True,
        sparsity: float = 0.9,
        kappa: float = 2.0,
        features_extractor_class: type[BaseFeaturesExtractor] = FlattenExtractor,
        features_extractor_kwargs: dict[str, Any] | None = None,
        normalize_images: bool = False,
        optimizer_class: type[torch.optim.Optimizer] = ObGD,
        optimizer_kwargs: dict[str, Any] | None = None,
        n_outputs: int | None = None,
        normalize_observations: bool = True,
        time_feature: bool = False,
        obs_statistics: str = "per_entry",
    ) -> None:
        if n_outputs is None:
            if not isinstance(action_space, spaces.Discrete):
                raise ValueError(
                    f"{type(self).__name__} needs a Discrete action space (one output per action), not {action_space}"
                )
            n_outputs = int(action_space.n)
        if n_outputs < 1:
            raise ValueError(f"Invalid n_outputs={n_outputs!r}: expected a positive integer")
        features_extractor_kwargs = with_layer_norm_switch(
            features_extractor_class, features_extractor_kwargs, layer_norm
        )
        super().__init__(
            observation_space,
            action_space,
            features_extractor_class,
            features_extractor_kwargs,
            normalize_images=normalize_images,
            optimizer_class=optimizer_class,
            optimizer_kwargs=optimizer_kwargs,
        )
        if activation_fn is None:
            activation_fn = LayerNormLeakyReLU if layer_norm else LeakyReLU
        self.net_arch = [128, 128] if net_arch is None else list(net_arch)
        self.activation_fn = activation_fn
        self.layer_norm = layer_norm
        self.sparse_init = sparse_init
        self.sparsity = sparsity
        self.kappa = kappa
        self.n_outputs = n_outputs
        self._build_normalizer(normalize_observations, time_feature, obs_statistics)
        self._build(lr_schedule)

    def _build(self, lr_schedule: Schedule) -> None:
        features_extractor = self.make_features_extractor()
        layers = create_mlp(features_extractor.features_dim, self.n_outputs, self.net_arch, self.activation_fn)
        #: the value network: features extractor, hidden layers, linear head (one output per action)
        self.q_net = nn.Sequential(features_extractor, *layers)
        if self.sparse_init:
            sparse_init_(self.q_net, self.sparsity)
        else:
            lecun_init_(self.q_net)
        self.optimizer = self.optimizer_class(  # type: ignore[call-arg]
            [{"params": list(self.q_net.parameters()), "kappa": self.kappa}],
            lr=lr_schedule(1),
            **self.optimizer_kwargs,
        )

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(
            # the current step size (SB3's dummy schedule returns 0, which stream optimizers reject)
            lr_schedule=ConstantSchedule(float(self.optimizer.param_groups[0]["lr"])),
            net_arch=self.net_arch,
            activation_fn=self.activation_fn,
            layer_norm=self.layer_norm,
            sparse_init=self.sparse_init,
            sparsity=self.sparsity,
            kappa=self.kappa,
            features_extractor_class=self.features_extractor_class,
            features_extractor_kwargs=self.features_extractor_kwargs,
            optimizer_class=self.optimizer_class,
            optimizer_kwargs=self.optimizer_kwargs,
            n_outputs=self.n_outputs,
            **self._normalizer_constructor_parameters(),
        )
        return data

    def q_values(self, obs: PyTorchObs) -> torch.Tensor:
        """``q̂(S, ·)`` for a batch of the environment's own observations, shape ``(batch, n_outputs)``."""
        assert isinstance(obs, torch.Tensor)
        return self.q_net(self.obs_normalizer(obs))

    def forward(self, obs: PyTorchObs, deterministic: bool = True) -> torch.Tensor:
        return self._predict(obs, deterministic=deterministic)

    def _predict(self, obs: PyTorchObs, deterministic: bool = True) -> torch.Tensor:
        # greedy action; torch.argmax returns the first maximal index (ties → lowest action)
        q = self.q_values(obs)
        if not bool(torch.isfinite(q).all()):  # argmax would silently pick action 0
            raise DivergenceError(
                "The action values q̂(S, ·) are not finite (NaN or Inf weights, from a diverged training run): "
                "the greedy action is undefined. Load an earlier checkpoint, or retrain with a smaller step size."
            )
        return q.argmax(dim=1)


MlpPolicy = StreamQPolicy


class MinAtarPolicy(StreamQPolicy):
    """Stream Q policy for MinAtar's ``(C, 10, 10)`` grids: ``MinAtarCNN`` (1024 features) → FC 128 → head."""

    def __init__(
        self, observation_space: spaces.Space, action_space: spaces.Space, lr_schedule: Schedule, **kwargs: Any
    ):
        from sb3_stream.common.torch_layers import MinAtarCNN

        kwargs.setdefault("features_extractor_class", MinAtarCNN)
        kwargs.setdefault("net_arch", [128])
        super().__init__(observation_space, action_space, lr_schedule, **kwargs)


class AtariPolicy(StreamQPolicy):
    """
    Stream Q policy for ``(4, 84, 84)`` Atari frames: ``AtariCNN`` (3 convs → FC 256) → FC 128 → head, the
    literal reading of the paper's App. F ("a fully connected layer with 256 hidden units and another one with
    128 hidden units"). The official scripts build flatten(256) → FC 256 → head: ``net_arch=[]`` gives that
    network (the default follows the paper's text, the reference this package transcribes).
    """

    def __init__(
        self, observation_space: spaces.Space, action_space: spaces.Space, lr_schedule: Schedule, **kwargs: Any
    ):
        from sb3_stream.common.torch_layers import AtariCNN

        kwargs.setdefault("features_extractor_class", AtariCNN)
        kwargs.setdefault("net_arch", [128])
        super().__init__(observation_space, action_space, lr_schedule, **kwargs)


class CnnPolicy(StreamQPolicy):
    """
    Stream Q policy for pixel inputs, picking the paper's network from the observation shape:
    ``AtariCNN`` for ``(C, 84, 84)`` frames, ``MinAtarCNN`` otherwise (MinAtar's ``(C, 10, 10)``);
    one FC 128 hidden layer before the head.
    """

    def __init__(
        self, observation_space: spaces.Space, action_space: spaces.Space, lr_schedule: Schedule, **kwargs: Any
    ):
        from sb3_stream.common.torch_layers import AtariCNN, MinAtarCNN

        if "features_extractor_class" not in kwargs:
            shape = getattr(observation_space, "shape", ())
            kwargs["features_extractor_class"] = AtariCNN if tuple(shape[-2:]) == (84, 84) else MinAtarCNN
        kwargs.setdefault("net_arch", [128])
        super().__init__(observation_space, action_space, lr_schedule, **kwargs)
