"""
Export a trained stream-x policy as a self-contained deployable file (ONNX or TorchScript).

The exported file maps the environment's *own* observation (raw, unnormalized, with the time feature
appended when the model was trained with one) to the deterministic action: the running observation
normalization of the policy (``policy.obs_normalizer``, frozen at its current statistics) is part of
the file, so no Python, SB3 or normalization code is needed next to it.

- **Input** ``"observation"``: float32, shape ``(batch, *policy.observation_space.shape)``; the batch
  axis is dynamic.
- **Output** ``"action"``: for Box action spaces the Gaussian mean clipped to the action space
  (float32, shape ``(batch, *action_space.shape)``), for Discrete ones the greedy action / the most
  probable action (int64, shape ``(batch,)``). This equals ``model.predict(obs, deterministic=True)``.

Supported: :class:`~sb3_stream.StreamAC` (Gaussian and softmax heads), :class:`~sb3_stream.StreamQ` and
:class:`~sb3_stream.StreamSARSA` (greedy action of ``q̂``). :class:`~sb3_stream.StreamTD` predicts
values and has no action to export.

Example::

    from sb3_stream import StreamAC
    from sb3_stream.export import export

    model = StreamAC("MlpPolicy", "Pendulum-v1").learn(10_000)
    export(model, "pendulum.onnx")

    import numpy as np
    import onnxruntime as ort

    session = ort.InferenceSession("pendulum.onnx", providers=["CPUExecutionProvider"])
    (action,) = session.run(None, {"observation": raw_obs[None].astype(np.float32)})
"""

from __future__ import annotations

import copy
import inspect
import pathlib
import warnings
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from gymnasium import spaces
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.preprocessing import is_image_space
from stable_baselines3.common.torch_layers import MlpExtractor
from torch import nn

from sb3_stream.common.layers import LayerNormLeakyReLU
from sb3_stream.stream_ac.policies import StreamACPolicy
from sb3_stream.stream_q.policies import StreamQPolicy
from sb3_stream.stream_td.policies import StreamValuePolicy
from sb3_stream.stream_td.stream_td import StreamTD

__all__ = ["EXPORT_FORMATS", "INPUT_NAME", "OUTPUT_NAME", "deterministic_policy_module", "export"]

#: accepted ``format`` values and the file suffixes from which they are inferred
EXPORT_FORMATS: dict[str, tuple[str, ...]] = {"onnx": (".onnx",), "torchscript": (".pt", ".ts")}
#: name of the input of the exported graph
INPUT_NAME = "observation"
#: name of the output of the exported graph
OUTPUT_NAME = "action"
#: batch size of the example input used to trace the module (the batch axis stays dynamic)
_EXAMPLE_BATCH = 2
#: names of the buffers holding the action-space bounds (they may legitimately be infinite)
_BOUND_BUFFERS = ("action_low", "action_high")


class _Actor(nn.Module):
    """
    The Stream AC actor up to its head: ``head(π-latent(preprocess(normalize(obs))))``, where ``preprocess``
    is SB3's (a division by 255 for image spaces with ``normalize_images=True``, else nothing).

    :param obs_normalizer: the (frozen) observation normalizer
    :param features_extractor: the actor's features extractor
    :param actor_net: the actor's hidden layers (``mlp_extractor.policy_net``, or an object with ``forward_actor``)
    :param action_net: the head (Gaussian mean or logits)
    :param scale_images: divide the normalized observations by 255 (SB3's ``preprocess_obs`` of images)
    """

    def __init__(
        self,
        obs_normalizer: nn.Module,
        features_extractor: nn.Module,
        actor_net: nn.Module,
        action_net: nn.Module,
        scale_images: bool,
    ) -> None:
        super().__init__()
        self.obs_normalizer = obs_normalizer
        self.features_extractor = features_extractor
        self.actor_net = actor_net
        self.action_net = action_net
        self.scale_images = scale_images

    def head_output(self, obs: torch.Tensor) -> torch.Tensor:
        """The head's output for raw observations ``obs``."""
        x = self.obs_normalizer(obs)
        if self.scale_images:
            x = x / 255.0
        features = self.features_extractor(x)
        if hasattr(self.actor_net, "forward_actor"):
            latent = self.actor_net.forward_actor(features)  # type: ignore[operator]
        else:
            latent = self.actor_net(features)
        return self.action_net(latent)


class _GaussianMeanActor(_Actor):
    """
    Deterministic Stream AC actor for Box actions: the Gaussian mean clipped to the action space.

    :param obs_normalizer: the (frozen) observation normalizer
    :param features_extractor: the actor's features extractor
    :param actor_net: the actor's hidden layers (``mlp_extractor.policy_net``, or an object with ``forward_actor``)
    :param action_net: the Gaussian mean head
    :param scale_images: divide the normalized observations by 255 (SB3's ``preprocess_obs`` of images)
    :param action_space: the Box action space (its bounds become float32 constants)
    """

    action_low: torch.Tensor
    action_high: torch.Tensor

    def __init__(
        self,
        obs_normalizer: nn.Module,
        features_extractor: nn.Module,
        actor_net: nn.Module,
        action_net: nn.Module,
        scale_images: bool,
        action_space: spaces.Box,
    ) -> None:
        super().__init__(obs_normalizer, features_extractor, actor_net, action_net, scale_images)
        self.action_shape = tuple(int(d) for d in action_space.shape)
        self.register_buffer("action_low", torch.as_tensor(np.asarray(action_space.low, dtype=np.float32)))
        self.register_buffer("action_high", torch.as_tensor(np.asarray(action_space.high, dtype=np.float32)))

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """
        :param obs: raw observations, float32 of shape ``(batch, *obs_shape)``
        :return: the clipped Gaussian means, float32 of shape ``(batch, *action_shape)``
        """
        mean = self.head_output(obs).reshape((-1, *self.action_shape))
        # the order of np.clip (SB3's predict clips the mean): min(max(a, low), high)
        return torch.minimum(torch.maximum(mean, self.action_low), self.action_high)


class _CategoricalActor(_Actor):
    """
    Deterministic Stream AC actor for Discrete actions: the most probable action, ``argmax`` of the logits.

    :param obs_normalizer: the (frozen) observation normalizer
    :param features_extractor: the actor's features extractor
    :param actor_net: the actor's hidden layers (``mlp_extractor.policy_net``, or an object with ``forward_actor``)
    :param action_net: the logits head
    :param scale_images: divide the normalized observations by 255 (SB3's ``preprocess_obs`` of images)
    """

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """
        :param obs: raw observations, float32 of shape ``(batch, *obs_shape)``
        :return: the most probable actions, int64 of shape ``(batch,)``
        """
        return torch.argmax(self.head_output(obs), dim=1)


class _GreedyQ(nn.Module):
    """
    Greedy action of Stream Q / SARSA: ``argmax(q_net(normalize(obs)))`` (ties → lowest index).

    :param obs_normalizer: the (frozen) observation normalizer
    :param q_net: the action-value network
    """

    def __init__(self, obs_normalizer: nn.Module, q_net: nn.Module) -> None:
        super().__init__()
        self.obs_normalizer = obs_normalizer
        self.q_net = q_net

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """
        :param obs: raw observations, float32 of shape ``(batch, *obs_shape)``
        :return: the greedy actions, int64 of shape ``(batch,)``
        """
        return torch.argmax(self.q_net(self.obs_normalizer(obs)), dim=1)


class _StaticLayerNormLeakyReLU(nn.Module):
    """
    :class:`~sb3_stream.common.layers.LayerNormLeakyReLU` with its normalized shape fixed at export time: the
    same ``leaky_relu(layer_norm(x))``, but ``F.layer_norm`` gets a constant shape instead of ``x.shape[-n:]``,
    which the ONNX exporter cannot turn into a static ``LayerNormalization`` when the batch axis is dynamic.

    :param normalized_shape: the trailing dimensions normalized per sample
    :param negative_slope: LeakyReLU slope
    :param eps: LayerNorm ε
    """

    def __init__(self, normalized_shape: tuple[int, ...], negative_slope: float, eps: float) -> None:
        super().__init__()
        self.normalized_shape = normalized_shape
        self.negative_slope = negative_slope
        self.eps = eps

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.leaky_relu(F.layer_norm(x, self.normalized_shape, eps=self.eps), self.negative_slope)

    def extra_repr(self) -> str:
        return f"normalized_shape={self.normalized_shape}, negative_slope={self.negative_slope}, eps={self.eps}"


def _with_static_layer_norms(module: nn.Module, example: torch.Tensor) -> nn.Module:
    """Replace (in place) every ``LayerNormLeakyReLU`` that ``module(example)`` runs by its static-shape twin."""
    shapes: dict[str, tuple[int, ...]] = {}
    handles = []
    for name, sub in module.named_modules():
        if isinstance(sub, LayerNormLeakyReLU) and sub.n_feature_dims >= 1:

            def record(mod: nn.Module, args: tuple[Any, ...], name: str = name, n: int = sub.n_feature_dims) -> None:
                shapes[name] = tuple(int(d) for d in args[0].shape[-n:])

            handles.append(sub.register_forward_pre_hook(record))
    try:
        with torch.no_grad():
            module(example)
    finally:
        for handle in handles:
            handle.remove()
    for name, shape in shapes.items():
        old = module.get_submodule(name)
        assert isinstance(old, LayerNormLeakyReLU)
        parent_name, _, child_name = name.rpartition(".")
        parent = module.get_submodule(parent_name) if parent_name else module
        setattr(parent, child_name, _StaticLayerNormLeakyReLU(shape, old.negative_slope, old.eps))
    return module


def _no_action_error(what: str) -> ValueError:
    return ValueError(
        f"{what} is a state-value predictor v̂(S) (StreamTD) and has no action to export; "
        "use StreamTD.predict_value() for its predictions"
    )


def _freeze(module: nn.Module) -> nn.Module:
    module.eval()
    for param in module.parameters():
        param.requires_grad_(False)
    return module


def deterministic_policy_module(policy: BasePolicy) -> nn.Module:
    """
    The module that :func:`export` writes: a frozen copy of the policy's deterministic action, from raw
    observations (the observation normalization included) to actions.

    ``forward(obs)`` first applies ``x = policy.obs_normalizer(obs)``, then

    - :class:`~sb3_stream.stream_ac.policies.StreamACPolicy`: ``latent = forward_actor(pi_features_extractor(x))``;
      Box actions: ``action_net(latent)`` clipped to the action space's bounds; Discrete actions:
      ``argmax(action_net(latent), dim=1)``;
    - :class:`~sb3_stream.stream_q.policies.StreamQPolicy` (StreamQ, StreamSARSA): ``argmax(q_net(x), dim=1)``
      (ties go to the lowest action, as in ``predict``).

    The submodules are deep copies on the CPU, in eval mode and with ``requires_grad=False``: further
    training of the policy does not change the returned module. In the copy, every
    :class:`~sb3_stream.common.layers.LayerNormLeakyReLU` is replaced by the same computation with its
    normalized shape fixed (``F.layer_norm(x, x.shape[-n:])`` does not export to ONNX with a dynamic batch axis).

    :param policy: the policy of a StreamAC, StreamQ or StreamSARSA model (``model.policy``)
    :return: the module; it maps float32 ``(batch, *observation_space.shape)`` observations to
        float32 ``(batch, *action_space.shape)`` (Box) or int64 ``(batch,)`` (Discrete) actions
    :raises ValueError: for a StreamTD value network (no action)
    :raises TypeError: for any other policy class, or a policy without ``obs_normalizer``
    """
    if isinstance(policy, StreamValuePolicy):
        raise _no_action_error(f"The policy {type(policy).__name__}")
    if not isinstance(policy, (StreamACPolicy, StreamQPolicy)):
        raise TypeError(
            f"Cannot export a {type(policy).__name__}: supported are StreamACPolicy (StreamAC) and "
            "StreamQPolicy (StreamQ, StreamSARSA)"
        )
    normalizer = getattr(policy, "obs_normalizer", None)
    if not isinstance(normalizer, nn.Module):
        raise TypeError(
            f"The {type(policy).__name__} has no obs_normalizer module: it was built by a version of sb3_stream "
            "that normalized observations in the environment wrapper; the exported file must contain the "
            "normalization, so it cannot be exported"
        )
    module: nn.Module
    if isinstance(policy, StreamACPolicy):
        # a plain MlpExtractor's forward_actor is policy_net: keep only the actor's layers (not the critic's)
        extractor = policy.mlp_extractor
        actor_net: nn.Module = (
            extractor.policy_net
            if getattr(type(extractor), "forward_actor", None) is MlpExtractor.forward_actor
            else extractor
        )
        # copied together, so that anything shared between them stays shared in the copy
        normalizer, features_extractor, actor_net, action_net = copy.deepcopy(
            [normalizer, policy.pi_features_extractor, actor_net, policy.action_net]
        )
        # SB3's preprocess_obs after the normalization (get_distribution → extract_features)
        scale_images = bool(policy.normalize_images and is_image_space(policy.observation_space))
        if isinstance(policy.action_space, spaces.Box):
            module = _GaussianMeanActor(
                normalizer, features_extractor, actor_net, action_net, scale_images, policy.action_space
            )
        else:
            module = _CategoricalActor(normalizer, features_extractor, actor_net, action_net, scale_images)
    else:
        normalizer, q_net = copy.deepcopy([normalizer, policy.q_net])
        module = _GreedyQ(normalizer, q_net)
    _freeze(module.cpu())
    return _with_static_layer_norms(module, _example_input(policy))


def _example_input(policy: BasePolicy) -> torch.Tensor:
    """A batch of zero observations (the values do not matter: the graph has no data-dependent branches)."""
    obs_shape = tuple(int(d) for d in policy.observation_space.shape)  # type: ignore[union-attr]
    return torch.zeros((_EXAMPLE_BATCH, *obs_shape), dtype=torch.float32)


def _resolve_format(path: pathlib.Path, format: str | None) -> str:
    accepted = ", ".join(f"{name!r} ({'/'.join(suffixes)})" for name, suffixes in EXPORT_FORMATS.items())
    if format is not None:
        if not isinstance(format, str) or format.lower() not in EXPORT_FORMATS:
            raise ValueError(f"Unknown export format {format!r}: accepted are {accepted}")
        return format.lower()
    suffix = path.suffix.lower()
    for name, suffixes in EXPORT_FORMATS.items():
        if suffix in suffixes:
            return name
    raise ValueError(
        f"Cannot infer the export format from the file name {str(path)!r} (suffix {suffix!r}): "
        f"use a suffix of {accepted}, or pass format='onnx' / format='torchscript'"
    )


def _check_finite_state(module: nn.Module) -> None:
    """Refuse weights or normalization statistics that hold NaN / Inf (the action-space bounds may be infinite)."""
    tensors = [*module.named_parameters(), *module.named_buffers()]
    for name, tensor in tensors:
        if name in _BOUND_BUFFERS or not tensor.is_floating_point():
            continue
        if not bool(torch.isfinite(tensor).all()):
            raise ValueError(
                f"Cannot export the policy: {name!r} holds NaN or Inf values (training diverged, or the "
                "normalization statistics are broken); the exported file would produce non-finite actions"
            )


def _export_onnx(module: nn.Module, example: torch.Tensor, path: pathlib.Path, opset_version: int) -> None:
    kwargs: dict[str, Any] = dict(
        input_names=[INPUT_NAME],
        output_names=[OUTPUT_NAME],
        dynamic_axes={INPUT_NAME: {0: "batch"}, OUTPUT_NAME: {0: "batch"}},
        opset_version=opset_version,
        do_constant_folding=True,
    )
    # the TorchScript-based exporter: the torch.export-based default of torch >= 2.9 needs onnxscript and
    # brings nothing for these small static graphs
    if "dynamo" in inspect.signature(torch.onnx.export).parameters:
        kwargs["dynamo"] = False
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", category=DeprecationWarning)
        warnings.filterwarnings("ignore", category=FutureWarning)
        torch.onnx.export(module, (example,), str(path), **kwargs)
    try:
        import onnx
    except ImportError:  # pragma: no cover - the check needs the onnx package; the file is written without it
        return
    onnx.checker.check_model(str(path), full_check=True)


def _export_torchscript(module: nn.Module, example: torch.Tensor, path: pathlib.Path) -> None:
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", category=DeprecationWarning)  # torch >= 2.10 deprecates TorchScript
        traced = torch.jit.trace(module, (example,))
        torch.jit.save(traced, str(path))


def export(
    model: BaseAlgorithm | BasePolicy,
    path: str | pathlib.Path,
    *,
    format: str | None = None,
    opset_version: int = 17,
) -> pathlib.Path:
    """
    Write the deterministic policy of ``model`` to a deployable ONNX or TorchScript file that maps the
    environment's raw observations (plus the time feature when the model uses one) to
    ``model.predict(obs, deterministic=True)``'s actions, with the observation normalization (frozen at its
    current statistics) inside the file. See :func:`deterministic_policy_module` for the exported computation.

    The graph has one input ``"observation"`` (float32, shape ``(batch, *model.policy.observation_space.shape)``,
    dynamic batch axis) and one output ``"action"`` (float32 ``(batch, *action_shape)`` for Box actions, int64
    ``(batch,)`` for Discrete ones). An ONNX file runs with onnxruntime alone; a TorchScript file loads with
    ``torch.jit.load`` (no sb3_stream or SB3 needed).

    :param model: a trained StreamAC, StreamQ or StreamSARSA model (or its policy)
    :param path: the file to write (its parent directories are created)
    :param format: ``"onnx"`` or ``"torchscript"``; ``None`` infers it from the suffix of ``path``
        (``.onnx`` → ONNX, ``.pt`` / ``.ts`` → TorchScript)
    :param opset_version: ONNX opset of the exported graph (ignored for TorchScript)
    :return: the path of the written file
    :raises ValueError: for an unknown format or suffix, a StreamTD model (no action: use ``predict_value``),
        or weights / normalization statistics holding NaN or Inf
    """
    path = pathlib.Path(path)
    export_format = _resolve_format(path, format)
    if isinstance(model, BasePolicy):
        policy = model
    else:
        if isinstance(model, StreamTD) or isinstance(getattr(model, "policy", None), StreamValuePolicy):
            raise _no_action_error(f"The {type(model).__name__} model")
        policy = model.policy
    if isinstance(policy, StreamValuePolicy):
        raise _no_action_error(f"The policy {type(policy).__name__}")
    module = deterministic_policy_module(policy)
    _check_finite_state(module)
    example = _example_input(policy)
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        if export_format == "onnx":
            _export_onnx(module, example, path, opset_version)
        else:
            _export_torchscript(module, example, path)
    except BaseException:
        path.unlink(missing_ok=True)  # no half-written or unchecked file
        raise
    return path
