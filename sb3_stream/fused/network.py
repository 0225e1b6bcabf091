"""
Parsing of the paper's networks into the programs run by :mod:`sb3_stream.fused.kernels` (layout in
:mod:`sb3_stream.fused.layout`).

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

Each layer kind is one :class:`Layer` subclass declaring what the program needs of it (the modules it parses,
its workspace, constants, record fields and the gradients ``d ⊗ x`` of its parameters); the kernels add its
forward and backward passes.
"""

from __future__ import annotations

import math
import operator
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, ClassVar, NamedTuple

import numpy as np
import torch
from torch import nn

from sb3_stream.common.layers import LayerNormLeakyReLU
from sb3_stream.common.optim import TRACE_KEY, AdaptiveObGD, ObGD
from sb3_stream.fused import layout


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


# ---------------------------------------------------------------------------------------------------------------
# Layer kinds
# ---------------------------------------------------------------------------------------------------------------
#: workspace regions a gradient factor can live in: an activation of the slot of the pass, an activation gradient,
#: the layer's scratch, the constants 1 and 0, or (for ``x``) the parameter's own trace
SLOT, GRAD, SCRATCH, ONE, ZERO, TRACE = range(6)


class Factor(NamedTuple):
    """A factor of a gradient ``d ⊗ x``: a workspace region and an offset inside it."""

    region: int
    offset: int = 0


class Gradient(NamedTuple):
    """The gradient ``d ⊗ x`` of one parameter, ``d`` of ``n_out`` numbers (``x`` has ``numel / n_out``)."""

    d: Factor
    x: Factor
    n_out: int


@dataclass
class Layer:
    """
    One parsed layer of kind :attr:`kind`. A subclass declares what the program needs of its kind: the modules it
    parses (:meth:`parse`), the floats it keeps per slot for the backward pass (:meth:`aux_size`), its scratch
    (:meth:`scratch_size`), its constants and extra record fields, and the gradients of its parameters.
    """

    #: layer kind of :mod:`sb3_stream.fused.layout`
    kind: ClassVar[int]
    #: the modules parsed into this kind
    modules: ClassVar[tuple[type[nn.Module], ...]] = ()

    in_shape: tuple[int, ...]
    out_shape: tuple[int, ...]
    weight: torch.Tensor | None = None
    bias: torch.Tensor | None = None

    @property
    def n_in(self) -> int:
        return math.prod(self.in_shape)

    @property
    def n_out(self) -> int:
        return math.prod(self.out_shape)

    @classmethod
    def parse(cls, module: Any, shape: tuple[int, ...]) -> Layer:
        """The layer of ``module`` applied to one sample of shape ``shape``; raises :class:`UnsupportedNetwork`."""
        raise NotImplementedError

    def parameters(self) -> list[torch.Tensor]:
        """The parameter tensors, in program order."""
        return [t for t in (self.weight, self.bias) if t is not None]

    def aux_size(self) -> int:
        """Floats kept in the slot after the output for the backward pass (at ``layout.R_AUX``)."""
        return 0

    def scratch_size(self, grad_in: bool) -> int:
        """Floats of scratch shared by the slots (at ``layout.R_SCR``); ``grad_in``: the input gradient is needed."""
        return 0

    def constants(self) -> list[float]:
        """The layer constants (at ``layout.R_CONST``)."""
        return []

    def fields(self) -> dict[int, int]:
        """Record fields of this kind."""
        return {}

    def gradients(self, src: int, dst: int) -> list[Gradient]:
        """The gradients of :meth:`parameters` for the input at ``src`` and the output at ``dst`` (slot offsets)."""
        return []


@dataclass
class LinearLayer(Layer):
    """``y = W x + b``: gradients ``d ⊗ x`` (weight) and ``[1] ⊗ d`` (bias) for the output gradient ``d``."""

    kind: ClassVar[int] = layout.LINEAR
    modules: ClassVar[tuple[type[nn.Module], ...]] = (nn.Linear,)

    @classmethod
    def parse(cls, module: Any, shape: tuple[int, ...]) -> Layer:
        if len(shape) != 1 or shape[0] != module.in_features:
            raise UnsupportedNetwork(
                f"nn.Linear({module.in_features}, {module.out_features}) applied to features of shape {shape}"
            )
        return cls(shape, (module.out_features,), module.weight, module.bias)

    def gradients(self, src: int, dst: int) -> list[Gradient]:
        grads = [Gradient(Factor(GRAD, dst), Factor(SLOT, src), self.n_out)]
        if self.bias is not None:
            grads.append(Gradient(Factor(ONE), Factor(GRAD, dst), 1))
        return grads


def _pair(value: int | tuple[int, ...] | str) -> tuple[int, int]:
    if isinstance(value, int):
        return value, value
    return int(value[0]), int(value[1])


#: the convolutions with at least this many multiply-adds per forward pass run their matrix products through the
#: BLAS sgemm (when there is one, see :mod:`sb3_stream.fused.blas`): Atari's first two layers (2.1M and 0.8M), where
#: a BLAS call is 2–4× faster than the kernels' loops; below it (MinAtar's 37k, Atari's third layer's 147k) the
#: call's fixed cost outweighs that
GEMM_MIN_MACS = 262_144


@dataclass
class Conv2dLayer(Layer):
    """
    A convolution on ``(C, H, W)`` maps; its patches stay in the slot (aux) and the kernel and bias gradients are
    computed into its scratch, then followed by the gradient of the patches when the input gradient is needed.
    """

    kind: ClassVar[int] = layout.CONV2D
    modules: ClassVar[tuple[type[nn.Module], ...]] = (nn.Conv2d,)

    stride: tuple[int, int] = (1, 1)
    kernel: tuple[int, int] = (1, 1)

    @classmethod
    def parse(cls, module: Any, shape: tuple[int, ...]) -> Layer:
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
        return cls(shape, out, module.weight, module.bias, stride=(sh, sw), kernel=(kh, kw))

    @property
    def n_columns(self) -> int:
        """Size of the im2col columns: ``(C·kh·kw) × (H_out·W_out)``."""
        return self.in_shape[0] * self.kernel[0] * self.kernel[1] * self.out_shape[1] * self.out_shape[2]

    @property
    def n_weight(self) -> int:
        return self.out_shape[0] * self.in_shape[0] * self.kernel[0] * self.kernel[1]

    def aux_size(self) -> int:
        return self.n_columns

    def scratch_size(self, grad_in: bool) -> int:
        # kernel gradient, bias gradient, gradient of the im2col columns
        return self.n_weight + self.out_shape[0] + (self.n_columns if grad_in else 0)

    @property
    def macs(self) -> int:
        """Multiply-adds of the forward pass."""
        return self.n_weight * self.out_shape[1] * self.out_shape[2]

    def fields(self) -> dict[int, int]:
        (c, h, w), (o, ho, wo) = self.in_shape, self.out_shape
        # patches as rows when they are longer than the number of output positions (long inner loops)
        rows = int(c * self.kernel[0] * self.kernel[1] >= ho * wo)
        (kh, kw), (sh, sw) = self.kernel, self.stride
        return {
            layout.R_C: c, layout.R_H: h, layout.R_WI: w, layout.R_O: o, layout.R_HO: ho, layout.R_WO: wo,
            layout.R_KH: kh, layout.R_KW: kw, layout.R_SH: sh, layout.R_SW: sw, layout.R_ROWS: rows,
            layout.R_GEMM: int(self.macs >= GEMM_MIN_MACS),
        }  # fmt: skip

    def gradients(self, src: int, dst: int) -> list[Gradient]:
        grads = [Gradient(Factor(ONE), Factor(SCRATCH), 1)]
        if self.bias is not None:
            grads.append(Gradient(Factor(ONE), Factor(SCRATCH, self.n_weight), 1))
        return grads


@dataclass
class LeakyLayer(Layer):
    """LeakyReLU (ReLU: slope 0); its constants are the slope and an unused ε."""

    kind: ClassVar[int] = layout.LEAKY
    modules: ClassVar[tuple[type[nn.Module], ...]] = (nn.LeakyReLU, nn.ReLU)

    slope: float = 0.0
    eps: float = 0.0

    @classmethod
    def parse(cls, module: Any, shape: tuple[int, ...]) -> Layer:
        return cls(shape, shape, slope=float(module.negative_slope) if isinstance(module, nn.LeakyReLU) else 0.0)

    def constants(self) -> list[float]:
        return [self.slope, self.eps]


@dataclass
class LayerNormLeakyLayer(LeakyLayer):
    """``leaky_relu(layer_norm(x))`` over all feature dims; keeps the normalized values and 1/σ in the slot."""

    kind: ClassVar[int] = layout.LN_LEAKY
    modules: ClassVar[tuple[type[nn.Module], ...]] = (LayerNormLeakyReLU,)

    @classmethod
    def parse(cls, module: Any, shape: tuple[int, ...]) -> Layer:
        if module.n_feature_dims != len(shape):
            raise UnsupportedNetwork(
                f"LayerNormLeakyReLU(n_feature_dims={module.n_feature_dims}) on features of shape {shape}: "
                "only a normalization over all feature dims is supported"
            )
        return cls(shape, shape, slope=float(module.negative_slope), eps=float(module.eps))

    def aux_size(self) -> int:
        return self.n_in + 1


#: the layer kinds, tried in this order (a subclass of a module type before its base)
LAYER_KINDS: tuple[type[Layer], ...] = (LinearLayer, Conv2dLayer, LayerNormLeakyLayer, LeakyLayer)


def _parse_layer(module: nn.Module, shape: tuple[int, ...]) -> Layer | tuple[int, ...]:
    """The layer of ``module``, or the new shape for a no-op on the memory layout."""
    if isinstance(module, nn.Flatten):
        if module.start_dim != 1 or module.end_dim != -1:
            raise UnsupportedNetwork(
                f"nn.Flatten(start_dim={module.start_dim}, end_dim={module.end_dim}) is not supported"
            )
        return (math.prod(shape),)
    if isinstance(module, nn.Identity):
        return shape
    for kind in LAYER_KINDS:
        if isinstance(module, kind.modules):
            return kind.parse(module, shape)
    raise UnsupportedNetwork(f"layer {type(module).__name__} ({module}) is not supported by the fused backend")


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
        parsed = _parse_layer(module, shape)
        if any(True for _ in module.buffers()):
            raise UnsupportedNetwork(
                f"layer {type(module).__name__} has buffers, which the fused backend does not support"
            )
        if isinstance(parsed, Layer):
            layers.append(parsed)
            shape = parsed.out_shape
        else:
            shape = parsed
    return layers, shape


def network_parameters(layers: list[Layer]) -> list[torch.Tensor]:
    """The parameter tensors of parsed layers, in program order (weight, bias per layer)."""
    return [t for layer in layers for t in layer.parameters()]


def check_tensor(t: torch.Tensor, what: str) -> None:
    """Raise :class:`UnsupportedNetwork` unless ``t`` is a contiguous float32 CPU tensor."""
    if t.device.type != "cpu":
        raise UnsupportedNetwork(f"{what} is on {t.device}: the fused backend runs on CPU tensors only")
    if t.dtype != torch.float32:
        raise UnsupportedNetwork(f"{what} has dtype {t.dtype}: the fused backend needs float32")
    if not t.is_contiguous():
        raise UnsupportedNetwork(f"{what} is not contiguous")


def optimizer_kind(optimizer: torch.optim.Optimizer) -> int:
    """``layout.OBGD`` or ``layout.ADAPTIVE_OBGD`` for the optimizer's type; anything else is unsupported."""
    if type(optimizer) is ObGD:
        return layout.OBGD
    if type(optimizer) is AdaptiveObGD:
        return layout.ADAPTIVE_OBGD
    raise UnsupportedNetwork(
        f"optimizer {type(optimizer).__name__} is not supported (the fused backend implements ObGD and AdaptiveObGD)"
    )


#: the group hyperparameters read by each optimizer kind, in the order of the hyperparameter block
_HYPERPARAMETERS = {
    layout.OBGD: ("lr", "kappa", "gamma", "lamda"),
    layout.ADAPTIVE_OBGD: ("lr", "kappa", "gamma", "lamda", "beta2", "eps", "bias_correction"),
}


# ---------------------------------------------------------------------------------------------------------------
# Programs
# ---------------------------------------------------------------------------------------------------------------
class _Builder:
    """
    The layout of a program while its layers are added: one slot holds the input, then per layer its output and
    aux; after the slots come the activation gradients (one slot's size), the constants and the scratch.
    """

    def __init__(self, in_size: int) -> None:
        self.in_size = in_size
        self.offset = in_size  # the input is at offset 0
        self.records: list[list[int]] = []
        self.params: list[torch.Tensor] = []
        #: per parameter: its gradient and the index of its layer's scratch (-1: none)
        self.gradients: list[tuple[Gradient, int]] = []
        self.consts: list[float] = [0.0, 1.0]  # shared constants (gradient factors of biases and free parameters)
        self.scratch_sizes: list[int] = []

    def _record(self, kind: int) -> list[int]:
        rec = [0] * layout.RECORD
        rec[layout.R_KIND] = kind
        rec[layout.R_W] = rec[layout.R_B] = rec[layout.R_CONST] = rec[layout.R_SCR] = -1
        self.records.append(rec)
        return rec

    def _add_params(self, rec: list[int], params: list[torch.Tensor], grads: list[Gradient], scratch: int) -> None:
        for slot_field, t, grad in zip((layout.R_W, layout.R_B), params, grads, strict=False):
            rec[slot_field] = len(self.params)
            self.params.append(t)
            self.gradients.append((grad, scratch))

    def add(self, layer: Layer, src: int) -> int:
        """Add ``layer`` reading the slot offset ``src``; returns the offset of its output."""
        dst = self.offset
        self.offset += layer.n_out
        rec = self._record(layer.kind)
        rec[layout.R_IN], rec[layout.R_OUT], rec[layout.R_NIN], rec[layout.R_NOUT] = src, dst, layer.n_in, layer.n_out
        rec[layout.R_GIN] = int(src != 0)
        for index, value in layer.fields().items():
            rec[index] = value
        if layer.constants():
            rec[layout.R_CONST] = len(self.consts)  # made absolute by finish()
            self.consts.extend(layer.constants())
        scratch = layer.scratch_size(bool(rec[layout.R_GIN]))
        if scratch:
            rec[layout.R_SCR] = len(self.scratch_sizes)  # made absolute by finish()
            self.scratch_sizes.append(scratch)
        if layer.aux_size():
            rec[layout.R_AUX] = self.offset
            self.offset += layer.aux_size()
        self._add_params(rec, layer.parameters(), layer.gradients(src, dst), rec[layout.R_SCR])
        return dst

    def add_free(self, t: torch.Tensor) -> None:
        """A parameter without gradient (its trace only decays): ``[0] ⊗ z``."""
        self._add_params(self._record(layout.FREE), [t], [Gradient(Factor(ZERO), Factor(TRACE), 1)], -1)

    def finish(self) -> tuple[np.ndarray, np.ndarray]:
        """The program array (without addresses) and the workspace."""
        slot = self.offset
        grad_off = layout.N_SLOTS * slot
        const_off = grad_off + slot
        scratch_abs = np.cumsum([const_off + len(self.consts), *self.scratch_sizes]).tolist()
        for rec in self.records:
            if rec[layout.R_CONST] >= 0:
                rec[layout.R_CONST] += const_off
            if rec[layout.R_SCR] >= 0:
                rec[layout.R_SCR] = scratch_abs[rec[layout.R_SCR]]
        workspace = np.zeros(max(scratch_abs[-1], 1), dtype=np.float32)
        workspace[const_off : const_off + len(self.consts)] = np.asarray(self.consts, dtype=np.float32)
        n_rec = len(self.records)
        records = np.asarray(self.records, dtype=np.int64).reshape(-1)
        par = layout.HEADER + records.size
        net = np.zeros(par + layout.PARAM * len(self.params), dtype=np.int64)
        header = {
            layout.H_NLAYERS: n_rec, layout.H_NPARAMS: len(self.params), layout.H_SLOT: slot, layout.H_GRAD: grad_off,
            layout.H_IN: 0, layout.H_NIN: self.in_size, layout.H_REC: layout.HEADER, layout.H_PAR: par,
            layout.H_CONST: const_off,
        }  # fmt: skip
        for index, value in header.items():
            net[index] = value
        net[layout.HEADER : par] = records
        resolve: dict[int, Callable[[int, int], int]] = {
            SLOT: lambda off, _: off,
            GRAD: lambda off, _: grad_off + off,
            SCRATCH: lambda off, scratch: scratch_abs[scratch] + off,
            ONE: lambda off, _: const_off + 1,
            ZERO: lambda off, _: const_off,
            TRACE: lambda off, _: -1,
        }
        for i, (t, (grad, scratch)) in enumerate(zip(self.params, self.gradients, strict=True)):
            row = par + layout.PARAM * i
            assert grad.d.region not in (SLOT, TRACE), "d must be an absolute workspace region"
            net[row + layout.P_N] = t.numel()
            net[row + layout.P_D] = resolve[grad.d.region](grad.d.offset, scratch)
            net[row + layout.P_X] = resolve[grad.x.region](grad.x.offset, scratch)
            net[row + layout.P_XSLOT] = int(grad.x.region == SLOT)
            net[row + layout.P_NOUT] = grad.n_out
            net[row + layout.P_NIN] = t.numel() // grad.n_out
        return net, workspace


@dataclass
class Program:
    """
    A network compiled into the ``int64`` program array of :mod:`sb3_stream.fused.kernels`, its float32 workspace
    and its float64 hyperparameter block. It keeps references to every tensor whose address it holds.

    Build with :meth:`build`, then bind the optimizer state with :meth:`bind` and fill the hyperparameters with
    :meth:`set_hyperparameters`.
    """

    net: np.ndarray
    workspace: np.ndarray
    params: list[torch.Tensor]
    in_size: int
    out_size: int
    out_offset: int
    slot_size: int
    #: optimizer kind of the parameter group (``layout.OBGD`` / ``layout.ADAPTIVE_OBGD``)
    optimizer: int
    #: the hyperparameter block (layout ``HP_*``), addressed from the header
    hp: np.ndarray = field(default_factory=lambda: np.zeros(layout.HP_SIZE, dtype=np.float64))
    tensors: list[torch.Tensor] = field(default_factory=list)
    _read_hp: Callable[[dict[str, Any]], tuple[Any, ...]] = field(init=False, repr=False)
    _hp_values: tuple[Any, ...] | None = field(default=None, init=False, repr=False)

    @classmethod
    def build(
        cls,
        trunk: list[Layer],
        heads: list[Layer],
        extra_params: list[torch.Tensor],
        in_size: int,
        optimizer: int,
        gemm: int = 0,
    ) -> Program:
        """
        :param trunk: layers applied one after the other to the input
        :param heads: linear layers all applied to the trunk output; their outputs are concatenated
        :param extra_params: parameters updated with the network but without gradient (trace decay only)
        :param in_size: number of input features
        :param optimizer: optimizer kind of the network's parameter group
        :param gemm: address of the BLAS sgemm for the large convolutions (0: the kernels' own loops)
        """
        builder = _Builder(in_size)
        src = 0
        for layer in trunk:
            src = builder.add(layer, src)
        out_offset, out_size = src, (trunk[-1].n_out if trunk else in_size)
        if heads:
            out_offset, out_size = builder.offset, sum(head.n_out for head in heads)
            for head in heads:
                if head.kind != layout.LINEAR:
                    raise UnsupportedNetwork("network heads must be linear layers")
                builder.add(head, src)
        for t in extra_params:
            builder.add_free(t)
        net, workspace = builder.finish()
        net[[layout.H_OUT, layout.H_NOUT, layout.H_OPT, layout.H_GEMM]] = out_offset, out_size, optimizer, gemm
        program = cls(net, workspace, builder.params, in_size, out_size, out_offset, int(net[layout.H_SLOT]), optimizer)
        net[layout.H_WS] = workspace.ctypes.data
        net[layout.H_WSSIZE] = workspace.size
        net[layout.H_HP] = program.hp.ctypes.data
        program._read_hp = operator.itemgetter(*_HYPERPARAMETERS[optimizer])
        return program

    def bind(self, state: dict[Any, dict[str, Any]]) -> None:
        """
        Write the addresses of the parameters and of their optimizer state (``optimizer.state``) into the program,
        creating zero traces (and Adaptive ObGD moments and step counters) where absent, as the optimizers do on
        their first step.
        """
        self.tensors = []
        for i, p in enumerate(self.params):
            check_tensor(p, "a parameter")
            entries = state[p]
            addresses = {layout.P_W: self._keep(p), layout.P_Z: self._state_tensor(entries, TRACE_KEY, p)}
            if self.optimizer == layout.ADAPTIVE_OBGD:
                addresses[layout.P_V] = self._state_tensor(entries, "second_moment", p)
                addresses[layout.P_STEP] = self._step_counter(entries)
            row = int(self.net[layout.H_PAR]) + layout.PARAM * i
            for index, address in addresses.items():
                self.net[row + index] = address

    def _keep(self, t: torch.Tensor) -> int:
        """The address of ``t``, which the program keeps alive."""
        self.tensors.append(t)
        return int(t.data_ptr())

    def _state_tensor(self, entries: dict[str, Any], key: str, p: torch.Tensor) -> int:
        """The address of the state tensor ``key`` of parameter ``p`` (zeros where absent)."""
        if key not in entries:
            entries[key] = torch.zeros_like(p, memory_format=torch.preserve_format)
        t = entries[key]
        check_tensor(t, f"an optimizer state tensor ({key})")
        if t.shape != p.shape:
            raise UnsupportedNetwork(f"{key} of shape {tuple(t.shape)} for a parameter of shape {tuple(p.shape)}")
        return self._keep(t)

    def _step_counter(self, entries: dict[str, Any]) -> int:
        """The address of an Adaptive ObGD step counter (0 where absent)."""
        if "step" not in entries:
            entries["step"] = torch.zeros((), dtype=torch.float64)
        s = entries["step"]
        if not (torch.is_tensor(s) and s.dtype == torch.float64 and s.numel() == 1 and s.device.type == "cpu"):
            raise UnsupportedNetwork("Adaptive ObGD step counters must be one-element float64 CPU tensors")
        return self._keep(s)

    def set_hyperparameters(self, group: dict[str, Any]) -> None:
        """
        Fill the hyperparameter block from the optimizer group ``group`` (``lr``, ``kappa``, ``gamma``, ``lamda``
        and for Adaptive ObGD ``beta2``, ``eps``, ``bias_correction``); it is rewritten only when a value changed.

        :raises KeyError: when the group lacks one of them
        """
        values = self._read_hp(group)
        if values == self._hp_values:
            return
        lr, kappa, gamma, lamda, *adaptive = values
        hp = self.hp
        hp[layout.HP_LR] = float(lr)
        hp[layout.HP_KAPPA] = float(kappa)
        hp[layout.HP_DECAY] = float(gamma * lamda)
        if adaptive:
            beta2, eps, bias_correction = adaptive
            hp[layout.HP_BETA2] = float(beta2)
            hp[layout.HP_EPS] = float(eps)
            hp[layout.HP_BC] = 1.0 if bias_correction else 0.0
        self._hp_values = values

    def output(self, slot: int) -> np.ndarray:
        """The network output stored in activation slot ``slot`` (a view)."""
        base = slot * self.slot_size + self.out_offset
        return self.workspace[base : base + self.out_size]
