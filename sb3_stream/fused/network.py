"""
Parsing of the paper's networks into the programs run by :mod:`sb3_stream.fused.kernels`.

This module needs only torch and numpy (no numba), so it can report whether a network is supported
without compiling anything.

A network is a sequence of *leaf modules* (:func:`leaf_modules`, recursive ``children()`` order) that
must evaluate the network when applied one after the other. Accepted leaves:

- ``nn.Linear`` on a 1-D feature vector (bias optional);
- ``nn.Conv2d`` on a ``(C, H, W)`` map: no padding, dilation 1, one group (any kernel and stride);
- :class:`~sb3_stream.common.layers.LayerNormLeakyReLU` normalizing over *all* feature dims of the
  sample (``n_feature_dims`` = number of dims of its input);
- ``nn.LeakyReLU`` and ``nn.ReLU`` (slope 0);
- ``nn.Flatten`` (``start_dim=1, end_dim=-1``) and ``nn.Identity`` (no-ops on the memory layout).

Anything else raises :class:`UnsupportedNetwork` with the reason. The parse is checked afterwards by the
learners, which compare the fused forward pass with the torch modules on random inputs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import torch
from torch import nn

from sb3_stream.common.layers import LayerNormLeakyReLU

# Program layout: the same constants as sb3_stream.fused.kernels (duplicated so this module works without numba;
# tests check that both agree).
LINEAR, LN_LEAKY, LEAKY, CONV2D, FREE = 0, 1, 2, 3, 4
(H_NLAYERS, H_NPARAMS, H_WS, H_WSSIZE, H_SLOT, H_GRAD, H_IN, H_NIN,
 H_OUT, H_NOUT, H_REC, H_PAR, H_ADAPTIVE, H_CONST) = range(14)  # fmt: skip
HEADER = 16
(R_KIND, R_IN, R_OUT, R_NIN, R_NOUT, R_W, R_B, R_GIN, R_AUX, R_CONST,
 R_C, R_H, R_WI, R_O, R_KH, R_KW, R_SH, R_SW, R_HO, R_WO, R_SCR, R_ROWS) = range(22)  # fmt: skip
RECORD = 24
P_W, P_Z, P_V, P_STEP, P_N = range(5)
PARAM = 8

#: number of activation slots of a workspace (forward passes kept for a later backward pass)
N_SLOTS = 2


class UnsupportedNetwork(ValueError):
    """The network, optimizer or tensors cannot be run by the fused backend; the message says why."""


def leaf_modules(module: nn.Module) -> list[nn.Module]:
    """
    The leaf modules of ``module`` in recursive ``children()`` order (``module`` itself if it has no
    children).

    :param module: a network (e.g. an SB3 features extractor or an ``nn.Sequential``)
    :return: the modules without children, in registration order
    """
    children = list(module.children())
    if not children:
        return [module]
    leaves: list[nn.Module] = []
    for child in children:
        leaves.extend(leaf_modules(child))
    return leaves


@dataclass
class Layer:
    """One parsed layer: a kind of :mod:`sb3_stream.fused.kernels` and the data to encode it."""

    kind: int
    in_shape: tuple[int, ...]
    out_shape: tuple[int, ...]
    weight: torch.Tensor | None = None
    bias: torch.Tensor | None = None
    slope: float = 0.0
    eps: float = 0.0
    stride: tuple[int, int] = (1, 1)
    kernel: tuple[int, int] = (1, 1)

    @property
    def n_in(self) -> int:
        return math.prod(self.in_shape)

    @property
    def n_out(self) -> int:
        return math.prod(self.out_shape)


def _pair(value: int | tuple[int, ...] | str) -> tuple[int, int]:
    if isinstance(value, int):
        return value, value
    return int(value[0]), int(value[1])


def parse_layers(leaves: list[nn.Module], in_shape: tuple[int, ...]) -> tuple[list[Layer], tuple[int, ...]]:
    """
    Parse a sequence of leaf modules applied to one sample of shape ``in_shape``.

    :param leaves: the modules, applied in order
    :param in_shape: shape of one input sample (without the batch dim)
    :return: the layers (no-op modules dropped) and the shape of the output sample
    :raises UnsupportedNetwork: for any module or configuration the kernels do not implement
    """
    shape: tuple[int, ...] = tuple(int(s) for s in in_shape)
    layers: list[Layer] = []
    for module in leaves:
        name = type(module).__name__
        if isinstance(module, nn.Flatten):
            if module.start_dim != 1 or module.end_dim != -1:
                raise UnsupportedNetwork(
                    f"nn.Flatten(start_dim={module.start_dim}, end_dim={module.end_dim}) is not supported"
                )
            shape = (math.prod(shape),)
        elif isinstance(module, nn.Identity):
            continue
        elif isinstance(module, nn.Linear):
            if len(shape) != 1 or shape[0] != module.in_features:
                raise UnsupportedNetwork(
                    f"nn.Linear({module.in_features}, {module.out_features}) applied to features of shape {shape}"
                )
            out: tuple[int, ...] = (module.out_features,)
            layers.append(Layer(LINEAR, shape, out, module.weight, module.bias))
            shape = out
        elif isinstance(module, nn.Conv2d):
            if len(shape) != 3 or shape[0] != module.in_channels:
                raise UnsupportedNetwork(f"{module} applied to features of shape {shape}")
            if module.groups != 1 or _pair(module.dilation) != (1, 1):
                raise UnsupportedNetwork(f"{module}: only groups=1 and dilation=1 are supported")
            if isinstance(module.padding, str) and module.padding != "valid":
                raise UnsupportedNetwork(f"{module}: padding={module.padding!r} is not supported")
            if not isinstance(module.padding, str) and _pair(module.padding) != (0, 0):
                raise UnsupportedNetwork(f"{module}: padding is not supported")
            kh, kw = _pair(module.kernel_size)
            sh, sw = _pair(module.stride)
            h_out, w_out = (shape[1] - kh) // sh + 1, (shape[2] - kw) // sw + 1
            if h_out < 1 or w_out < 1:
                raise UnsupportedNetwork(f"{module}: input of shape {shape} is smaller than the kernel")
            out = (module.out_channels, h_out, w_out)
            layers.append(Layer(CONV2D, shape, out, module.weight, module.bias, stride=(sh, sw), kernel=(kh, kw)))
            shape = out
        elif isinstance(module, LayerNormLeakyReLU):
            if module.n_feature_dims != len(shape):
                raise UnsupportedNetwork(
                    f"LayerNormLeakyReLU(n_feature_dims={module.n_feature_dims}) on features of shape {shape}: "
                    "only a normalization over all feature dims is supported"
                )
            layers.append(Layer(LN_LEAKY, shape, shape, slope=float(module.negative_slope), eps=float(module.eps)))
        elif isinstance(module, nn.LeakyReLU):
            layers.append(Layer(LEAKY, shape, shape, slope=float(module.negative_slope)))
        elif isinstance(module, nn.ReLU):
            layers.append(Layer(LEAKY, shape, shape, slope=0.0))
        else:
            raise UnsupportedNetwork(f"layer {name} ({module}) is not supported by the fused backend")
        if any(True for _ in module.buffers()):
            raise UnsupportedNetwork(f"layer {name} has buffers, which the fused backend does not support")
    return layers, shape


def _n_columns(layer: Layer) -> int:
    """Size of the im2col columns of a convolution: ``(C·kh·kw) × (H_out·W_out)``."""
    return layer.in_shape[0] * layer.kernel[0] * layer.kernel[1] * layer.out_shape[1] * layer.out_shape[2]


def network_parameters(layers: list[Layer]) -> list[torch.Tensor]:
    """The parameter tensors of parsed layers, in program order (weight, bias per layer)."""
    params: list[torch.Tensor] = []
    for layer in layers:
        for t in (layer.weight, layer.bias):
            if t is not None:
                params.append(t)
    return params


def check_tensor(t: torch.Tensor, what: str) -> None:
    """Raise :class:`UnsupportedNetwork` unless ``t`` is a contiguous float32 CPU tensor."""
    if t.device.type != "cpu":
        raise UnsupportedNetwork(f"{what} is on {t.device}: the fused backend runs on CPU tensors only")
    if t.dtype != torch.float32:
        raise UnsupportedNetwork(f"{what} has dtype {t.dtype}: the fused backend needs float32")
    if not t.is_contiguous():
        raise UnsupportedNetwork(f"{what} is not contiguous")


@dataclass
class Program:
    """
    A network compiled into the ``int64`` program array of :mod:`sb3_stream.fused.kernels` and its float32
    workspace. It keeps references to every tensor whose address it holds.

    Build with :meth:`build`, then bind the optimizer state with :meth:`bind`.
    """

    net: np.ndarray
    workspace: np.ndarray
    params: list[torch.Tensor]
    in_size: int
    out_size: int
    out_offset: int
    slot_size: int
    tensors: list[torch.Tensor] = field(default_factory=list)

    @classmethod
    def build(
        cls,
        trunk: list[Layer],
        heads: list[Layer],
        extra_params: list[torch.Tensor],
        in_size: int,
    ) -> Program:
        """
        :param trunk: layers applied one after the other to the input
        :param heads: linear layers all applied to the trunk output; their outputs are concatenated
        :param extra_params: parameters updated with the network but without gradient (trace decay only)
        :param in_size: number of input features
        """
        records: list[list[int]] = []
        params: list[torch.Tensor] = []
        consts: list[float] = [0.0, 1.0]  # shared constants (gradient factors of biases and free parameters)
        offset = 0
        in_off = offset
        offset += in_size
        scratch_sizes: list[int] = []

        def param_row(t: torch.Tensor | None) -> int:
            if t is None:
                return -1
            params.append(t)
            return len(params) - 1

        def record(layer: Layer, src: int, dst: int) -> list[int]:
            rec = [0] * RECORD
            rec[R_KIND] = layer.kind
            rec[R_IN] = src
            rec[R_OUT] = dst
            rec[R_NIN] = layer.n_in
            rec[R_NOUT] = layer.n_out
            rec[R_GIN] = int(src != in_off)
            rec[R_W] = param_row(layer.weight)
            rec[R_B] = param_row(layer.bias)
            rec[R_CONST] = -1
            rec[R_SCR] = -1
            if layer.kind in (LN_LEAKY, LEAKY):
                rec[R_CONST] = len(consts)  # made absolute below
                consts.extend([layer.slope, layer.eps])
            if layer.kind == CONV2D:
                rec[R_C], rec[R_H], rec[R_WI] = layer.in_shape
                rec[R_O], rec[R_HO], rec[R_WO] = layer.out_shape
                rec[R_KH], rec[R_KW] = layer.kernel
                rec[R_SH], rec[R_SW] = layer.stride
                # patches as rows when they are longer than the number of output positions (long inner loops)
                rec[R_ROWS] = int(layer.in_shape[0] * layer.kernel[0] * layer.kernel[1] >= rec[R_HO] * rec[R_WO])
                rec[R_SCR] = len(scratch_sizes)  # made absolute below
                n_cols = _n_columns(layer)
                # weight gradient, bias gradient, gradient of the im2col columns
                n_weight = int(layer.weight.numel())  # type: ignore[union-attr]
                scratch_sizes.append(n_weight + layer.out_shape[0] + (n_cols if rec[R_GIN] else 0))
            return rec

        src = in_off
        for layer in trunk:
            dst = offset
            offset += layer.n_out
            rec = record(layer, src, dst)
            if layer.kind == LN_LEAKY:  # normalized values and 1/σ
                rec[R_AUX] = offset
                offset += layer.n_in + 1
            elif layer.kind == CONV2D:  # im2col columns
                rec[R_AUX] = offset
                offset += _n_columns(layer)
            records.append(rec)
            src = dst
        out_offset = src
        out_size = trunk[-1].n_out if trunk else in_size
        if heads:
            feat = src
            out_offset = offset
            out_size = 0
            for head in heads:
                if head.kind != LINEAR:
                    raise UnsupportedNetwork("network heads must be linear layers")
                records.append(record(head, feat, offset))
                offset += head.n_out
                out_size += head.n_out
        for t in extra_params:
            rec = [0] * RECORD
            rec[R_KIND] = FREE
            rec[R_W] = param_row(t)
            rec[R_B] = rec[R_CONST] = rec[R_SCR] = -1
            records.append(rec)
        slot = offset
        grad_off = N_SLOTS * slot
        const_off = grad_off + slot
        scratch_off = const_off + len(consts)
        scratch_abs = []
        pos = scratch_off
        for size in scratch_sizes:
            scratch_abs.append(pos)
            pos += size
        ws_size = pos
        for rec in records:
            if rec[R_CONST] >= 0:
                rec[R_CONST] += const_off
            if rec[R_SCR] >= 0:
                rec[R_SCR] = scratch_abs[rec[R_SCR]]
        workspace = np.zeros(max(ws_size, 1), dtype=np.float32)
        workspace[const_off : const_off + len(consts)] = np.asarray(consts, dtype=np.float32)
        n_rec = len(records)
        net = np.zeros(HEADER + RECORD * n_rec + PARAM * len(params), dtype=np.int64)
        net[H_NLAYERS] = n_rec
        net[H_NPARAMS] = len(params)
        net[H_WS] = workspace.ctypes.data
        net[H_WSSIZE] = workspace.size
        net[H_SLOT] = slot
        net[H_GRAD] = grad_off
        net[H_IN] = in_off
        net[H_NIN] = in_size
        net[H_OUT] = out_offset
        net[H_NOUT] = out_size
        net[H_REC] = HEADER
        net[H_PAR] = HEADER + RECORD * n_rec
        net[H_CONST] = const_off
        for i, rec in enumerate(records):
            net[HEADER + RECORD * i : HEADER + RECORD * (i + 1)] = rec
        for i, t in enumerate(params):
            net[net[H_PAR] + PARAM * i + P_N] = t.numel()
        return cls(net, workspace, params, in_size, out_size, out_offset, slot)

    def bind(
        self, traces: list[torch.Tensor], second_moments: list[torch.Tensor] | None, steps: list[torch.Tensor] | None
    ) -> None:
        """
        Write the addresses of the parameters and of their optimizer state into the program.

        :param traces: one eligibility trace per parameter (same order as :attr:`params`)
        :param second_moments: Adaptive ObGD second moments, or ``None`` for ObGD
        :param steps: Adaptive ObGD step counters (0-dim float64 tensors), or ``None`` for ObGD
        """
        net = self.net
        tensors: list[torch.Tensor] = []
        for i, p in enumerate(self.params):
            row = int(net[H_PAR]) + PARAM * i
            check_tensor(p, "a parameter")
            z = traces[i]
            check_tensor(z, "an eligibility trace")
            if z.shape != p.shape:
                raise UnsupportedNetwork(
                    f"eligibility trace of shape {tuple(z.shape)} for a parameter of shape {tuple(p.shape)}"
                )
            net[row + P_W] = p.data_ptr()
            net[row + P_Z] = z.data_ptr()
            tensors += [p, z]
            if second_moments is not None and steps is not None:
                v, s = second_moments[i], steps[i]
                check_tensor(v, "a second moment")
                if v.shape != p.shape:
                    raise UnsupportedNetwork("second moment and parameter shapes differ")
                if s.dtype != torch.float64 or s.numel() != 1 or s.device.type != "cpu":
                    raise UnsupportedNetwork("Adaptive ObGD step counters must be one-element float64 CPU tensors")
                net[row + P_V] = v.data_ptr()
                net[row + P_STEP] = s.data_ptr()
                tensors += [v, s]
            else:
                net[row + P_V] = 0
                net[row + P_STEP] = 0
        net[H_ADAPTIVE] = int(second_moments is not None)
        self.tensors = tensors

    def slot_view(self, slot: int) -> np.ndarray:
        """The activation slot ``slot`` of the workspace (a view)."""
        return self.workspace[slot * self.slot_size : (slot + 1) * self.slot_size]

    def output(self, slot: int) -> np.ndarray:
        """The network output stored in activation slot ``slot`` (a view)."""
        base = slot * self.slot_size + self.out_offset
        return self.workspace[base : base + self.out_size]
