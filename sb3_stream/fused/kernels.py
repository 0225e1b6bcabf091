"""
Numba kernels of the fused learner backend.

A network is described by a *program* (layout in :mod:`sb3_stream.fused.layout`): one ``int64`` array holding a
header, one record per layer and one row per parameter tensor with the raw addresses of the parameter, its
eligibility trace (and, for Adaptive ObGD, its second moment and step counter) and the description of its
gradient. The kernels read and write those tensors in place through the addresses, so the torch modules and the
optimizer state see every update and a kernel call costs one argument per network instead of one per tensor. A
float32 *workspace* (also addressed from the header) holds two activation slots (forward passes, with the
LayerNorm outputs and the convolution patches, cached for the backward pass), the gradients of the activations,
the per-layer constants (LeakyReLU slope, LayerNorm ε) and scratch space for the gradients of convolution kernels.
A float64 *hyperparameter block* (addressed from the header, filled by the learners from the optimizer group)
holds α, κ, γλ and the Adaptive ObGD constants; the header names the optimizer of the network.

Every parameter gradient has the form ``d ⊗ x`` (a linear layer's weight: output gradient ⊗ input; a
bias: ``[1] ⊗`` output gradient; a convolution kernel: ``[1] ⊗`` its gradient computed into scratch), so one
pair of loops per optimizer serves all of them: a layer kind only needs its forward pass and the backward pass
of its activations (and scratch). An update runs in two phases, so that nothing is written when δ or a bound is
not finite:

1. backward pass: gradients of the activations, and the L1 norm of the *new* trace ``γλz + d ⊗ x`` (or of
   the Adaptive ObGD direction) computed without writing it;
2. weight update: the new trace is recomputed from the same formula, written, and added to the weights:
   ``z ← γλz + ∇f``, ``w ← w + α_eff δ z``, ``z ← 0`` on reset.

The kernels rely on the caller's floating-point mode for subnormal numbers: with torch's
``set_flush_denormal(True)`` (set by the algorithms) decayed traces flush to zero instead of slowing down.

Fast math is limited to two LLVM flags: ``contract`` (fused multiply-add) everywhere and ``reassoc``
(vectorized sums) in the functions with reductions. Neither assumes anything about NaN / Inf (the
divergence checks stay exact) nor approximates a function; they change the rounding at the level of a
few float32 ulps, like the different summation order of torch's BLAS. The tests compare the result
with autograd + ObGD over 1,000 updates (≤ 1e-5).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numba
import numpy as np
from llvmlite import ir
from numba import carray, types
from numba.core.dispatcher import Dispatcher
from numba.extending import intrinsic

from sb3_stream.common.learner import (
    S_ABS_DELTA,
    S_COUNT,
    S_ENTROPY,
    S_SCALE_A,
    S_SCALE_C,
    S_SCALED_A,
    S_SCALED_C,
)
from sb3_stream.fused.layout import (
    ADAPTIVE_OBGD,
    BAD_DELTA,
    BAD_NORM,
    BAD_WEIGHTS,
    CONV2D,
    FREE,
    GAUSSIAN,
    H_GEMM,
    H_GRAD,
    H_HP,
    H_IN,
    H_NIN,
    H_NLAYERS,
    H_NOUT,
    H_NPARAMS,
    H_OPT,
    H_OUT,
    H_PAR,
    H_REC,
    H_SLOT,
    H_WS,
    HEADER,
    HP_BC,
    HP_BETA2,
    HP_DECAY,
    HP_EPS,
    HP_KAPPA,
    HP_LR,
    HP_SIZE,
    I_A,
    I_ACTION,
    I_C,
    I_DELTA,
    I_ENTROPY,
    I_V,
    I_V_NEXT,
    LAYOUT_STAMP,
    LEAKY,
    LINEAR,
    LN_LEAKY,
    N_BNORM,
    N_SCALE,
    N_WMAX,
    N_ZNORM,
    OK,
    P_D,
    P_NIN,
    P_NOUT,
    P_STEP,
    P_V,
    P_W,
    P_X,
    P_XSLOT,
    P_Z,
    PARAM,
    R_AUX,
    R_B,
    R_C,
    R_CONST,
    R_GEMM,
    R_GIN,
    R_H,
    R_HO,
    R_IN,
    R_KH,
    R_KIND,
    R_KW,
    R_NIN,
    R_NOUT,
    R_O,
    R_OUT,
    R_ROWS,
    R_SCR,
    R_SH,
    R_SW,
    R_W,
    R_WI,
    R_WO,
    RECORD,
    SAFE_MAX,
    SAFE_SQRT,
    SAFE_WEIGHT,
)

_FLAGS = dict(nogil=True, error_model="numpy", boundscheck=False)
#: fast-math flags of every kernel: fused multiply-add only (one rounding less; NaN / Inf semantics unchanged)
_FMA = {"contract"}
#: fast-math flags of the kernels with sums: FMA and reassociation (vectorized reductions)
_REDUCE = {"reassoc", "contract"}


def _jit(signature: str | None = None, fastmath: set[str] = _FMA, inline: bool = False) -> Callable[[Any], Any]:
    """
    ``numba.njit`` with on-disk caching (falling back to no caching where no cache folder is writable).
    An explicit ``signature`` compiles (or loads) the function once, when the module is imported, and
    avoids one specialization per literal argument; ``inline`` inlines a small helper into its callers.
    """

    def wrap(fn: Any) -> Any:
        fm = set(fastmath)
        njit: Any = numba.njit
        if inline:
            return njit(inline="always", fastmath=fm, **_FLAGS)(fn)
        args = (signature,) if signature is not None else ()
        try:
            return njit(*args, cache=True, fastmath=fm, **_FLAGS)(fn)
        except RuntimeError:  # numba found no writable cache location
            return njit(*args, cache=False, fastmath=fm, **_FLAGS)(fn)

    return wrap


def _pointer_typer(dtype: Any) -> Callable[[Any, Any], Any]:
    """The typer of a numba intrinsic that reinterprets an integer address as a pointer to ``dtype``."""
    pointer = types.CPointer(dtype)

    def typer(typingctx: Any, addr: Any) -> Any:
        if not isinstance(addr, types.Integer):
            return None

        def codegen(context: Any, builder: Any, signature: Any, args: Any) -> Any:
            return builder.inttoptr(args[0], context.get_value_type(pointer))

        return pointer(addr), codegen

    typer.__name__ = typer.__qualname__ = f"_{dtype}_ptr"
    return typer


#: ``_f32_ptr(addr)`` / ``_f64_ptr(addr)`` inside kernels: an integer address as a typed pointer
_f32_ptr: Any = intrinsic(_pointer_typer(types.float32))
_f64_ptr: Any = intrinsic(_pointer_typer(types.float64))


def _sgemm_typer(
    typingctx: Any,
    fn: Any,
    transa: Any,
    transb: Any,
    m: Any,
    n: Any,
    k: Any,
    alpha: Any,
    a: Any,
    lda: Any,
    b: Any,
    ldb: Any,
    beta: Any,
    c: Any,
    ldc: Any,
) -> Any:
    """
    ``_sgemm_call(fn, transa, transb, m, n, k, alpha, a, lda, b, ldb, beta, c, ldc)``: a call of the Fortran
    ``sgemm`` at address ``fn`` (column-major ``c = alpha·op(a)·op(b) + beta·c``; ``transa`` / ``transb`` are the
    character codes of ``'N'`` / ``'T'``, ``a``, ``b``, ``c`` addresses, the rest integers and float32 scalars passed
    by reference as Fortran requires).
    """
    ints = (fn, transa, transb, m, n, k, a, lda, b, ldb, c, ldc)
    if not all(isinstance(t, types.Integer) for t in ints) or not all(
        isinstance(t, types.Float) for t in (alpha, beta)
    ):
        return None
    signature = types.void(fn, transa, transb, m, n, k, alpha, a, lda, b, ldb, beta, c, ldc)

    def codegen(context: Any, builder: Any, sig: Any, args: Any) -> Any:
        i8, i32, f32 = ir.IntType(8), ir.IntType(32), ir.FloatType()
        ptr8, ptr32, ptrf = i8.as_pointer(), i32.as_pointer(), f32.as_pointer()
        fnty = ir.FunctionType(
            ir.VoidType(), [ptr8, ptr8, ptr32, ptr32, ptr32, ptrf, ptrf, ptr32, ptrf, ptr32, ptrf, ptrf, ptr32]
        )

        def by_reference(ty: Any, value: Any) -> Any:
            slot = builder.alloca(ty)
            builder.store(value, slot)
            return slot

        def integer(value: Any) -> Any:
            return by_reference(i32, builder.trunc(value, i32))

        def scalar(value: Any, ty: Any) -> Any:
            return by_reference(f32, builder.fptrunc(value, f32) if ty != types.float32 else value)

        builder.call(
            builder.inttoptr(args[0], fnty.as_pointer()),
            [
                by_reference(i8, builder.trunc(args[1], i8)),
                by_reference(i8, builder.trunc(args[2], i8)),
                integer(args[3]),
                integer(args[4]),
                integer(args[5]),
                scalar(args[6], sig.args[6]),
                builder.inttoptr(args[7], ptrf),
                integer(args[8]),
                builder.inttoptr(args[9], ptrf),
                integer(args[10]),
                scalar(args[11], sig.args[11]),
                builder.inttoptr(args[12], ptrf),
                integer(args[13]),
            ],
        )
        return context.get_dummy_value()

    return signature, codegen


_sgemm_call: Any = intrinsic(_sgemm_typer)


#: length of the float32 partial sums of the trace norms (summed in float64 across chunks)
_CHUNK = 512

#: floats of a convolution kernel that the im2row loops expect to keep in the L1 cache
_L1_FLOATS = 10240

_NET = "int64[::1]"
_NORMS = "UniTuple(float64, 2)"


# ---------------------------------------------------------------------------------------------------------------
# Memory access: float32 arrays given by address and length (no array objects cross function boundaries, so
# there is no reference counting in the hot paths)
# ---------------------------------------------------------------------------------------------------------------
@_jit(inline=True)
def _f32(addr: int, n: int) -> np.ndarray:
    return carray(_f32_ptr(addr), (n,))


@_jit(inline=True)
def _ws(net: np.ndarray, offset: int) -> int:
    """Address of workspace element ``offset``."""
    return net[H_WS] + 4 * offset


@_jit(inline=True)
def _paddr(net: np.ndarray, row: int, field: int) -> int:
    return net[net[H_PAR] + row * PARAM + field]


@_jit(inline=True)
def _hp(net: np.ndarray) -> np.ndarray:
    """The program's hyperparameter block (layout ``HP_*``)."""
    return carray(_f64_ptr(net[H_HP]), (HP_SIZE,))


@_jit("void(int64, float32, int64)")
def _fill(y_addr: int, value: np.float32, n: int) -> None:
    y = _f32(y_addr, n)
    for i in range(n):
        y[i] = value


#: character codes of the sgemm arguments ``transa`` / ``transb``
_NO_TRANSPOSE = 78  # "N"
_TRANSPOSE = 84  # "T"


@_jit(inline=True)
def _gemm(
    net: np.ndarray,
    ta: bool,
    tb: bool,
    m: int,
    n: int,
    k: int,
    a_a: int,
    lda: int,
    b_a: int,
    ldb: int,
    c_a: int,
    ldc: int,
) -> None:
    """
    Row-major ``C = op(A)·op(B)`` (``m×n``, inner size ``k``; ``ta`` / ``tb``: A / B transposed; ``lda``, ``ldb``,
    ``ldc``: row strides) through the program's sgemm, as the column-major ``Cᵀ = op(B)ᵀ·op(A)ᵀ``. C is only
    written (β = 0).
    """
    _sgemm_call(
        net[H_GEMM],
        _TRANSPOSE if tb else _NO_TRANSPOSE,
        _TRANSPOSE if ta else _NO_TRANSPOSE,
        n, m, k, np.float32(1.0), b_a, ldb, a_a, lda, np.float32(0.0), c_a, ldc,
    )  # fmt: skip


@_jit("void(int64, float32[:, ::1], float32[:, ::1], float32[:, ::1])")
def gemm_product(address: int, a: np.ndarray, b: np.ndarray, c: np.ndarray) -> None:
    """``c = a @ b`` through the sgemm at ``address`` as the kernels call it (to check a provider)."""
    net = np.zeros(HEADER, dtype=np.int64)
    net[H_GEMM] = address
    m, k = a.shape
    n = b.shape[1]
    _gemm(net, False, False, m, n, k, a.ctypes.data, k, b.ctypes.data, n, c.ctypes.data, n)


# ---------------------------------------------------------------------------------------------------------------
# Trace norms and updates for a gradient of the form G = d ⊗ x (shape (n_out, n_in)): a linear layer's weight;
# a bias (d = [1], x = the output gradient); a dense gradient (d = [1], x = the gradient); no gradient (d = [0])
# ---------------------------------------------------------------------------------------------------------------
@_jit("float64(int64, int64, int64, int64, int64, float32)", fastmath=_REDUCE)
def _r1_norm(z_a: int, d_a: int, x_a: int, n_out: int, n_in: int, decay: np.float32) -> float:
    """``Σ |decay·z + d ⊗ x|``."""
    d = _f32(d_a, n_out)
    total = 0.0
    for o in range(n_out):
        do = d[o]
        for lo in range(0, n_in, _CHUNK):
            m = min(_CHUNK, n_in - lo)
            z = _f32(z_a + 4 * (o * n_in + lo), m)
            x = _f32(x_a + 4 * lo, m)
            acc = np.float32(0.0)
            for i in range(m):
                acc += abs(decay * z[i] + do * x[i])
            total += float(acc)
    return total


@_jit(
    "UniTuple(float64, 2)(int64, int64, int64, int64, int64, int64, float32, float32, float32, float32, float32)",
    fastmath=_REDUCE,
)
def _r1_norm_adaptive(
    z_a: int,
    v_a: int,
    d_a: int,
    x_a: int,
    n_out: int,
    n_in: int,
    decay: np.float32,
    beta2: np.float32,
    om: np.float32,
    bc: np.float32,
    eps: np.float32,
) -> tuple[float, float]:
    """``(Σ |u|, Σ |z'|)`` for ``z' = decay·z + d ⊗ x``, ``v' = β₂v + om·z'²``, ``u = z' / √(v'/bc + ε)``."""
    d = _f32(d_a, n_out)
    total_u = 0.0
    total_z = 0.0
    for o in range(n_out):
        do = d[o]
        for lo in range(0, n_in, _CHUNK):
            m = min(_CHUNK, n_in - lo)
            z = _f32(z_a + 4 * (o * n_in + lo), m)
            v = _f32(v_a + 4 * (o * n_in + lo), m)
            x = _f32(x_a + 4 * lo, m)
            acc_u = np.float32(0.0)
            acc_z = np.float32(0.0)
            for i in range(m):
                zn = decay * z[i] + do * x[i]
                vn = beta2 * v[i] + om * zn * zn
                acc_u += abs(zn / np.sqrt(vn / bc + eps))
                acc_z += abs(zn)
            total_u += float(acc_u)
            total_z += float(acc_z)
    return total_u, total_z


@_jit("void(int64, int64, int64, int64, int64, int64, float32, float32, boolean)")
def _r1_apply(
    w_a: int, z_a: int, d_a: int, x_a: int, n_out: int, n_in: int, decay: np.float32, coef: np.float32, reset: bool
) -> None:
    """``z' = decay·z + d ⊗ x``; ``w += coef·z'``; ``z = 0 if reset else z'``."""
    d = _f32(d_a, n_out)
    x = _f32(x_a, n_in)
    for o in range(n_out):
        do = d[o]
        w = _f32(w_a + 4 * o * n_in, n_in)
        z = _f32(z_a + 4 * o * n_in, n_in)
        if reset:
            for i in range(n_in):
                w[i] += coef * (decay * z[i] + do * x[i])
                z[i] = 0.0
        else:
            for i in range(n_in):
                zn = decay * z[i] + do * x[i]
                w[i] += coef * zn
                z[i] = zn


@_jit(
    "void(int64, int64, int64, int64, int64, int64, int64, float32, float32, float32, float32, float32, float32,"
    " boolean)"
)
def _r1_apply_adaptive(
    w_a: int,
    z_a: int,
    v_a: int,
    d_a: int,
    x_a: int,
    n_out: int,
    n_in: int,
    decay: np.float32,
    coef: np.float32,
    beta2: np.float32,
    om: np.float32,
    bc: np.float32,
    eps: np.float32,
    reset: bool,
) -> None:
    """Adaptive ObGD: ``z' = decay·z + d ⊗ x``; ``v = β₂v + om·z'²``; ``w += coef·z'/√(v/bc + ε)``; trace written."""
    d = _f32(d_a, n_out)
    x = _f32(x_a, n_in)
    keep = np.float32(0.0) if reset else np.float32(1.0)
    for o in range(n_out):
        do = d[o]
        w = _f32(w_a + 4 * o * n_in, n_in)
        z = _f32(z_a + 4 * o * n_in, n_in)
        v = _f32(v_a + 4 * o * n_in, n_in)
        for i in range(n_in):
            zn = decay * z[i] + do * x[i]
            vn = beta2 * v[i] + om * zn * zn
            w[i] += coef * (zn / np.sqrt(vn / bc + eps))
            v[i] = vn
            z[i] = zn * keep


@_jit("float32(int64[::1], int64, float64, int64)")
def _bias_correction(net: np.ndarray, row: int, beta2: float, bias_correction: int) -> np.float32:
    """``1 − β₂^(t+1)`` for the step counter ``t`` of parameter ``row`` (1 without bias correction)."""
    if bias_correction:
        s = carray(_f64_ptr(_paddr(net, row, P_STEP)), (1,))
        return np.float32(1.0 - beta2 ** (s[0] + 1.0))
    return np.float32(1.0)


# ---------------------------------------------------------------------------------------------------------------
# Optimizers: per parameter ``row`` with gradient ``d ⊗ x``, the norms of phase 1 (``(bound norm, trace norm)`` of
# the new trace) and the writes of phase 2, each reading its hyperparameters from the program's block
# ---------------------------------------------------------------------------------------------------------------
@_jit(inline=True)
def _obgd_norm(
    net: np.ndarray, row: int, d_a: int, x_a: int, n_out: int, n_in: int, decay: np.float32, delta: float
) -> tuple[float, float]:
    """ObGD: ``‖z'‖₁`` twice."""
    nz = _r1_norm(_paddr(net, row, P_Z), d_a, x_a, n_out, n_in, decay)
    return nz, nz


@_jit(inline=True)
def _obgd_apply(
    net: np.ndarray,
    row: int,
    d_a: int,
    x_a: int,
    n_out: int,
    n_in: int,
    decay: np.float32,
    coef: np.float32,
    reset: bool,
    delta: float,
) -> None:
    """ObGD: ``w += coef·z'``, the trace written."""
    _r1_apply(_paddr(net, row, P_W), _paddr(net, row, P_Z), d_a, x_a, n_out, n_in, decay, coef, reset)


@_jit(inline=True)
def _adaptive_norm(
    net: np.ndarray, row: int, d_a: int, x_a: int, n_out: int, n_in: int, decay: np.float32, delta: float
) -> tuple[float, float]:
    """Adaptive ObGD: ``(‖u‖₁, ‖z'‖₁)``."""
    hp = _hp(net)
    b2 = hp[HP_BETA2]
    beta2 = np.float32(b2)
    om = np.float32((1.0 - b2) * delta * delta)
    eps = np.float32(hp[HP_EPS])
    bc = _bias_correction(net, row, b2, int(hp[HP_BC]))
    z_a = _paddr(net, row, P_Z)
    return _r1_norm_adaptive(z_a, _paddr(net, row, P_V), d_a, x_a, n_out, n_in, decay, beta2, om, bc, eps)


@_jit(inline=True)
def _adaptive_apply(
    net: np.ndarray,
    row: int,
    d_a: int,
    x_a: int,
    n_out: int,
    n_in: int,
    decay: np.float32,
    coef: np.float32,
    reset: bool,
    delta: float,
) -> None:
    """Adaptive ObGD: ``w += coef·u``, trace and second moment written, the step counter advanced."""
    hp = _hp(net)
    b2 = hp[HP_BETA2]
    beta2 = np.float32(b2)
    om = np.float32((1.0 - b2) * delta * delta)
    eps = np.float32(hp[HP_EPS])
    bc = _bias_correction(net, row, b2, int(hp[HP_BC]))
    w_a, z_a, v_a = _paddr(net, row, P_W), _paddr(net, row, P_Z), _paddr(net, row, P_V)
    _r1_apply_adaptive(w_a, z_a, v_a, d_a, x_a, n_out, n_in, decay, coef, beta2, om, bc, eps, reset)
    s = carray(_f64_ptr(_paddr(net, row, P_STEP)), (1,))
    s[0] += 1.0


@_jit(inline=True)
def _gradient(net: np.ndarray, base: int, row: int) -> tuple[int, int, int, int]:
    """``(d address, x address, n_out, n_in)`` of the gradient ``d ⊗ x`` of parameter ``row`` (pass at ``base``)."""
    p = net[H_PAR] + row * PARAM
    x = net[p + P_X]
    x_a = net[p + P_Z] if x < 0 else _ws(net, x + base * net[p + P_XSLOT])
    return _ws(net, net[p + P_D]), x_a, net[p + P_NOUT], net[p + P_NIN]


@_jit(f"{_NORMS}({_NET}, int64, int64, float32, float64)")
def _param_norms(net: np.ndarray, base: int, row: int, decay: np.float32, delta: float) -> tuple[float, float]:
    """Phase 1 of parameter ``row``: ``(bound norm, trace norm)`` of its new trace."""
    d_a, x_a, n_out, n_in = _gradient(net, base, row)
    if net[H_OPT] == ADAPTIVE_OBGD:
        return _adaptive_norm(net, row, d_a, x_a, n_out, n_in, decay, delta)
    return _obgd_norm(net, row, d_a, x_a, n_out, n_in, decay, delta)


@_jit(f"void({_NET}, int64, int64, float32, float32, boolean, float64)")
def _param_apply(
    net: np.ndarray, base: int, row: int, decay: np.float32, coef: np.float32, reset: bool, delta: float
) -> None:
    """Phase 2 of parameter ``row``."""
    d_a, x_a, n_out, n_in = _gradient(net, base, row)
    if net[H_OPT] == ADAPTIVE_OBGD:
        _adaptive_apply(net, row, d_a, x_a, n_out, n_in, decay, coef, reset, delta)
    else:
        _obgd_apply(net, row, d_a, x_a, n_out, n_in, decay, coef, reset, delta)


@_jit(inline=True)
def _decay(net: np.ndarray, cut: bool) -> np.float32:
    """The trace decay γλ of this step (0 when the old traces are cut)."""
    return np.float32(0.0) if cut else np.float32(_hp(net)[HP_DECAY])


# ---------------------------------------------------------------------------------------------------------------
# Forward pass
# ---------------------------------------------------------------------------------------------------------------
@_jit("float64(float64)")
def _softplus(x: float) -> float:
    """torch ``F.softplus`` (β = 1, threshold 20)."""
    if x > 20.0:
        return x
    return math.log1p(math.exp(x))


@_jit("float64(float64)")
def _softplus_grad(x: float) -> float:
    """Derivative of :func:`_softplus` as torch computes it (1 above the threshold)."""
    if x > 20.0:
        return 1.0
    e = math.exp(x)
    return e / (e + 1.0)


@_jit(f"void({_NET}, int64, int64)", fastmath=_REDUCE)
def _linear_forward(net: np.ndarray, base: int, r: int) -> None:
    n_in = net[r + R_NIN]
    n_out = net[r + R_NOUT]
    x = _f32(_ws(net, base + net[r + R_IN]), n_in)
    y = _f32(_ws(net, base + net[r + R_OUT]), n_out)
    w_a = _paddr(net, net[r + R_W], P_W)
    for o in range(n_out):
        w = _f32(w_a + 4 * o * n_in, n_in)
        acc = np.float32(0.0)
        for i in range(n_in):
            acc += w[i] * x[i]
        y[o] = acc
    if net[r + R_B] >= 0:
        b = _f32(_paddr(net, net[r + R_B], P_W), n_out)
        for o in range(n_out):
            y[o] += b[o]


# ---------------------------------------------------------------------------------------------------------------
# Blocked inner loops of the convolutions (four rows per pass: fewer loads and stores per multiply-add)
# ---------------------------------------------------------------------------------------------------------------
@_jit("void(int64, int64, int64, int64, int64, float32, float32, float32, float32, int64)")
def _axpy4(
    y_a: int,
    x0_a: int,
    x1_a: int,
    x2_a: int,
    x3_a: int,
    a0: np.float32,
    a1: np.float32,
    a2: np.float32,
    a3: np.float32,
    n: int,
) -> None:
    """``y += a0·x0 + a1·x1 + a2·x2 + a3·x3``."""
    y = _f32(y_a, n)
    x0 = _f32(x0_a, n)
    x1 = _f32(x1_a, n)
    x2 = _f32(x2_a, n)
    x3 = _f32(x3_a, n)
    for i in range(n):
        y[i] += (a0 * x0[i] + a1 * x1[i]) + (a2 * x2[i] + a3 * x3[i])


@_jit("void(int64, int64, float32, int64)")
def _axpy(y_a: int, x_a: int, a: np.float32, n: int) -> None:
    """``y += a·x``."""
    y = _f32(y_a, n)
    x = _f32(x_a, n)
    for i in range(n):
        y[i] += a * x[i]


@_jit("UniTuple(float32, 4)(int64, int64, int64, int64, int64, int64)", fastmath=_REDUCE)
def _dot4(x0_a: int, x1_a: int, x2_a: int, x3_a: int, v_a: int, n: int) -> tuple[Any, Any, Any, Any]:
    """``(x0·v, x1·v, x2·v, x3·v)``."""
    v = _f32(v_a, n)
    x0 = _f32(x0_a, n)
    x1 = _f32(x1_a, n)
    x2 = _f32(x2_a, n)
    x3 = _f32(x3_a, n)
    s0 = np.float32(0.0)
    s1 = np.float32(0.0)
    s2 = np.float32(0.0)
    s3 = np.float32(0.0)
    for i in range(n):
        vi = v[i]
        s0 += x0[i] * vi
        s1 += x1[i] * vi
        s2 += x2[i] * vi
        s3 += x3[i] * vi
    return s0, s1, s2, s3


@_jit("float32(int64, int64, int64)", fastmath=_REDUCE)
def _dot(x_a: int, v_a: int, n: int) -> np.float32:
    v = _f32(v_a, n)
    x = _f32(x_a, n)
    s = np.float32(0.0)
    for i in range(n):
        s += x[i] * v[i]
    return s


@_jit("void(int64, int64, int64, int64, int64, int64)")
def _dots(x_a: int, stride: int, m: int, v_a: int, n: int, out_a: int) -> None:
    """``out[j] = x_j · v`` for the ``m`` rows ``x_j`` (length ``n``, ``stride`` floats apart)."""
    out = _f32(out_a, m)
    j = 0
    while j + 4 <= m:
        a = x_a + 4 * j * stride
        s = 4 * stride
        out[j], out[j + 1], out[j + 2], out[j + 3] = _dot4(a, a + s, a + 2 * s, a + 3 * s, v_a, n)
        j += 4
    while j < m:
        out[j] = _dot(x_a + 4 * j * stride, v_a, n)
        j += 1


@_jit("void(int64, int64, int64, int64, int64, int64)")
def _combine(y_a: int, x_a: int, stride: int, coef_a: int, m: int, n: int) -> None:
    """``y += Σ_j coef[j]·x_j`` over the ``m`` rows ``x_j`` (length ``n``, ``stride`` floats apart)."""
    coef = _f32(coef_a, m)
    j = 0
    while j + 4 <= m:
        a = x_a + 4 * j * stride
        s = 4 * stride
        _axpy4(y_a, a, a + s, a + 2 * s, a + 3 * s, coef[j], coef[j + 1], coef[j + 2], coef[j + 3], n)
        j += 4
    while j < m:
        _axpy(y_a, x_a + 4 * j * stride, coef[j], n)
        j += 1


@_jit("void(int64, int64, int64, int64, int64, int64, int64)")
def _combine_strided(y_a: int, x_a: int, stride: int, coef_a: int, coef_stride: int, m: int, n: int) -> None:
    """``y += Σ_j coef[j·coef_stride]·x_j`` (coefficients taken from a column of a matrix)."""
    coef = _f32(coef_a, (m - 1) * coef_stride + 1)
    j = 0
    while j + 4 <= m:
        a = x_a + 4 * j * stride
        s = 4 * stride
        c = j * coef_stride
        _axpy4(
            y_a, a, a + s, a + 2 * s, a + 3 * s,
            coef[c], coef[c + coef_stride], coef[c + 2 * coef_stride], coef[c + 3 * coef_stride], n,
        )  # fmt: skip
        j += 4
    while j < m:
        _axpy(y_a, x_a + 4 * j * stride, coef[j * coef_stride], n)
        j += 1


# ---------------------------------------------------------------------------------------------------------------
# Convolutions: patches are stored as columns P[k, p] (im2col, k = (c, ky, kx), p = (oy, ox)) when there are more
# output positions than patch elements (MinAtar), else as rows R[p, k] (im2row, Atari), so that the inner loops
# run over the longer axis
# ---------------------------------------------------------------------------------------------------------------
@_jit(f"void({_NET}, int64, int64, int64)")
def _gather_patches(net: np.ndarray, base: int, r: int, rows: int) -> None:
    """Copy the input patches of a convolution into the slot (rows ``R[p, k]`` or columns ``P[k, p]``)."""
    c_in, h_in, w_in = net[r + R_C], net[r + R_H], net[r + R_WI]
    kh, kw, sh, sw = net[r + R_KH], net[r + R_KW], net[r + R_SH], net[r + R_SW]
    h_out, w_out = net[r + R_HO], net[r + R_WO]
    n_k = c_in * kh * kw
    n_p = h_out * w_out
    x_a = _ws(net, base + net[r + R_IN])
    p_a = _ws(net, base + net[r + R_AUX])
    if rows:
        for oy in range(h_out):
            for ox in range(w_out):
                p = oy * w_out + ox
                for c in range(c_in):
                    for ky in range(kh):
                        dst = _f32(p_a + 4 * (p * n_k + (c * kh + ky) * kw), kw)
                        src = _f32(x_a + 4 * ((c * h_in + oy * sh + ky) * w_in + ox * sw), kw)
                        for kx in range(kw):
                            dst[kx] = src[kx]
        return
    for c in range(c_in):
        for ky in range(kh):
            for kx in range(kw):
                k = (c * kh + ky) * kw + kx
                for oy in range(h_out):
                    dst = _f32(p_a + 4 * (k * n_p + oy * w_out), w_out)
                    src = _f32(x_a + 4 * ((c * h_in + oy * sh + ky) * w_in + kx), (w_out - 1) * sw + 1)
                    for ox in range(w_out):
                        dst[ox] = src[ox * sw]


@_jit(f"void({_NET}, int64, int64)")
def _scatter_patches(net: np.ndarray, r: int, gp_a: int) -> None:
    """Add the gradient of the patches (same layout as :func:`_gather_patches`) to the input gradient."""
    c_in, h_in, w_in = net[r + R_C], net[r + R_H], net[r + R_WI]
    kh, kw, sh, sw = net[r + R_KH], net[r + R_KW], net[r + R_SH], net[r + R_SW]
    h_out, w_out = net[r + R_HO], net[r + R_WO]
    n_k = c_in * kh * kw
    n_p = h_out * w_out
    gin_a = _ws(net, net[H_GRAD] + net[r + R_IN])
    if net[r + R_ROWS]:
        for oy in range(h_out):
            for ox in range(w_out):
                p = oy * w_out + ox
                for c in range(c_in):
                    for ky in range(kh):
                        src = _f32(gp_a + 4 * (p * n_k + (c * kh + ky) * kw), kw)
                        dst = _f32(gin_a + 4 * ((c * h_in + oy * sh + ky) * w_in + ox * sw), kw)
                        for kx in range(kw):
                            dst[kx] += src[kx]
        return
    for c in range(c_in):
        for ky in range(kh):
            for kx in range(kw):
                k = (c * kh + ky) * kw + kx
                for oy in range(h_out):
                    src = _f32(gp_a + 4 * (k * n_p + oy * w_out), w_out)
                    dst = _f32(gin_a + 4 * ((c * h_in + oy * sh + ky) * w_in + kx), (w_out - 1) * sw + 1)
                    for ox in range(w_out):
                        dst[ox * sw] += src[ox]


@_jit(f"void({_NET}, int64, int64)")
def _conv_forward(net: np.ndarray, base: int, r: int) -> None:
    """``y[o, p] = b[o] + Σ_k W[o, k] patch[p, k]``; the patches stay in the slot for the backward pass."""
    c_out = net[r + R_O]
    n_k = net[r + R_C] * net[r + R_KH] * net[r + R_KW]
    n_p = net[r + R_HO] * net[r + R_WO]
    rows = net[r + R_ROWS]
    _gather_patches(net, base, r, rows)
    p_a = _ws(net, base + net[r + R_AUX])
    y_a = _ws(net, base + net[r + R_OUT])
    y = _f32(y_a, c_out * n_p)
    w_a = _paddr(net, net[r + R_W], P_W)
    if net[H_GEMM] != 0 and net[r + R_GEMM]:
        # Y = W Rᵀ (patches as rows) or Y = W P (patches as columns)
        if rows:
            _gemm(net, False, True, c_out, n_p, n_k, w_a, n_k, p_a, n_k, y_a, n_p)
        else:
            _gemm(net, False, False, c_out, n_p, n_k, w_a, n_k, p_a, n_p, y_a, n_p)
    elif rows:
        # one dot product per (o, p) over the patch axis
        if c_out * n_k <= _L1_FLOATS:  # the kernel stays in L1: read each patch once
            for p in range(n_p):
                row_a = p_a + 4 * p * n_k
                o = 0
                while o + 4 <= c_out:
                    a = w_a + 4 * o * n_k
                    s = 4 * n_k
                    y0, y1, y2, y3 = _dot4(a, a + s, a + 2 * s, a + 3 * s, row_a, n_k)
                    y[o * n_p + p] = y0
                    y[(o + 1) * n_p + p] = y1
                    y[(o + 2) * n_p + p] = y2
                    y[(o + 3) * n_p + p] = y3
                    o += 4
                while o < c_out:
                    y[o * n_p + p] = _dot(w_a + 4 * o * n_k, row_a, n_k)
                    o += 1
        else:
            for o in range(c_out):
                _dots(p_a, n_k, n_p, w_a + 4 * o * n_k, n_k, y_a + 4 * o * n_p)
    else:
        # y_o = Σ_k W[o, k] P_k over the position axis
        for o in range(c_out):
            _fill(y_a + 4 * o * n_p, np.float32(0.0), n_p)
            _combine(y_a + 4 * o * n_p, p_a, n_p, w_a + 4 * o * n_k, n_k, n_p)
    if net[r + R_B] >= 0:
        b = _f32(_paddr(net, net[r + R_B], P_W), c_out)
        for o in range(c_out):
            bo = b[o]
            for p in range(n_p):
                y[o * n_p + p] += bo


@_jit(f"void({_NET}, int64, int64)", fastmath=_REDUCE)
def _conv_gradients(net: np.ndarray, base: int, r: int) -> None:
    """Kernel and bias gradients of a convolution into its scratch; input gradient added when needed."""
    c_out = net[r + R_O]
    n_k = net[r + R_C] * net[r + R_KH] * net[r + R_KW]
    n_p = net[r + R_HO] * net[r + R_WO]
    rows = net[r + R_ROWS]
    p_a = _ws(net, base + net[r + R_AUX])
    d_a = _ws(net, net[H_GRAD] + net[r + R_OUT])
    d = _f32(d_a, c_out * n_p)
    scr = net[r + R_SCR]
    gw_a = _ws(net, scr)
    gb = _f32(_ws(net, scr + c_out * n_k), c_out)
    gp_a = _ws(net, scr + c_out * n_k + c_out)
    w_a = _paddr(net, net[r + R_W], P_W)
    for o in range(c_out):
        s = np.float32(0.0)
        for p in range(n_p):
            s += d[o * n_p + p]
        gb[o] = s
    if net[H_GEMM] != 0 and net[r + R_GEMM]:
        # rows: gW = d R, gR = dᵀ W; columns: gW = d Pᵀ, gP = Wᵀ d
        if rows:
            _gemm(net, False, False, c_out, n_k, n_p, d_a, n_p, p_a, n_k, gw_a, n_k)
        else:
            _gemm(net, False, True, c_out, n_k, n_p, d_a, n_p, p_a, n_p, gw_a, n_k)
        if net[r + R_GIN]:
            if rows:
                _gemm(net, True, False, n_p, n_k, c_out, d_a, n_p, w_a, n_k, gp_a, n_k)
            else:
                _gemm(net, True, False, n_k, n_p, c_out, w_a, n_k, d_a, n_p, gp_a, n_p)
            _scatter_patches(net, r, gp_a)
        return
    if rows:
        # gW_o = Σ_p d[o, p] R_p ; gR_p = Σ_o d[o, p] W_o
        _fill(gw_a, np.float32(0.0), c_out * n_k)
        if c_out * n_k <= _L1_FLOATS:  # the kernel gradient stays in L1: read each patch once
            for p0 in range(0, n_p, 4):
                m = min(4, n_p - p0)
                for o in range(c_out):
                    _combine(gw_a + 4 * o * n_k, p_a + 4 * p0 * n_k, n_k, d_a + 4 * (o * n_p + p0), m, n_k)
        else:
            for o in range(c_out):
                _combine(gw_a + 4 * o * n_k, p_a, n_k, d_a + 4 * o * n_p, n_p, n_k)
        if net[r + R_GIN]:
            _fill(gp_a, np.float32(0.0), n_p * n_k)
            for p in range(n_p):
                _combine_strided(gp_a + 4 * p * n_k, w_a, n_k, d_a + 4 * p, n_p, c_out, n_k)
            _scatter_patches(net, r, gp_a)
        return
    # gW[o, k] = d_o · P_k ; gP_k = Σ_o W[o, k] d_o
    for o in range(c_out):
        _dots(p_a, n_p, n_k, d_a + 4 * o * n_p, n_p, gw_a + 4 * o * n_k)
    if net[r + R_GIN]:
        _fill(gp_a, np.float32(0.0), n_k * n_p)
        for k in range(n_k):
            _combine_strided(gp_a + 4 * k * n_p, d_a, n_p, w_a + 4 * k, n_k, c_out, n_p)
        _scatter_patches(net, r, gp_a)


@_jit(f"void({_NET}, int64, int64)", fastmath=_REDUCE)
def _layer_norm_leaky_forward(net: np.ndarray, base: int, r: int) -> None:
    n = net[r + R_NIN]
    x = _f32(_ws(net, base + net[r + R_IN]), n)
    out = _f32(_ws(net, base + net[r + R_OUT]), n)
    aux = _f32(_ws(net, base + net[r + R_AUX]), n + 1)
    consts = _f32(_ws(net, net[r + R_CONST]), 2)
    slope = consts[0]
    s = 0.0
    for i in range(n):
        s += x[i]
    mean = s / n
    s = 0.0
    for i in range(n):
        d = x[i] - mean
        s += d * d
    inv = 1.0 / math.sqrt(s / n + consts[1])
    for i in range(n):
        y = np.float32((x[i] - mean) * inv)
        aux[i] = y
        out[i] = y if y > 0 else y * slope
    aux[n] = np.float32(inv)


@_jit(f"void({_NET}, int64, int64)")
def _leaky_forward(net: np.ndarray, base: int, r: int) -> None:
    n = net[r + R_NIN]
    x = _f32(_ws(net, base + net[r + R_IN]), n)
    out = _f32(_ws(net, base + net[r + R_OUT]), n)
    slope = _f32(_ws(net, net[r + R_CONST]), 2)[0]
    for i in range(n):
        v = x[i]
        out[i] = v if v > 0 else v * slope


@_jit(f"int64({_NET}, int64, float32[::1])")
def _forward(net: np.ndarray, slot: int, x: np.ndarray) -> int:
    """Forward pass of ``x`` into activation slot ``slot``; returns the slot's base offset."""
    base = slot * net[H_SLOT]
    n_in = net[H_NIN]
    inp = _f32(_ws(net, base + net[H_IN]), n_in)
    for i in range(n_in):
        inp[i] = x[i]
    for layer in range(net[H_NLAYERS]):
        r = net[H_REC] + layer * RECORD
        kind = net[r + R_KIND]
        if kind == LINEAR:
            _linear_forward(net, base, r)
        elif kind == LN_LEAKY:
            _layer_norm_leaky_forward(net, base, r)
        elif kind == LEAKY:
            _leaky_forward(net, base, r)
        elif kind == CONV2D:
            _conv_forward(net, base, r)
    return base


# ---------------------------------------------------------------------------------------------------------------
# Phase 1: backward pass and norms of the new traces (only activation gradients and scratch are written)
# ---------------------------------------------------------------------------------------------------------------
@_jit("void(int64, int64, int64, int64, int64)")
def _propagate_linear(w_a: int, d_a: int, gin_a: int, n_out: int, n_in: int) -> None:
    """``gin += Wᵀ d``."""
    d = _f32(d_a, n_out)
    gin = _f32(gin_a, n_in)
    for o in range(n_out):
        do = d[o]
        w = _f32(w_a + 4 * o * n_in, n_in)
        for i in range(n_in):
            gin[i] += do * w[i]


@_jit(f"void({_NET}, int64, int64)", fastmath=_REDUCE)
def _layer_norm_leaky_backward(net: np.ndarray, base: int, r: int) -> None:
    """``gin += (1/σ)(g − mean(g) − y·mean(g·y))`` with ``g`` the gradient before the LeakyReLU."""
    n = net[r + R_NIN]
    grad = net[H_GRAD]
    gout = _f32(_ws(net, grad + net[r + R_OUT]), n)
    gin = _f32(_ws(net, grad + net[r + R_IN]), n)
    aux = _f32(_ws(net, base + net[r + R_AUX]), n + 1)
    slope = _f32(_ws(net, net[r + R_CONST]), 2)[0]
    inv = aux[n]
    sg = 0.0
    sgy = 0.0
    for i in range(n):
        y = aux[i]
        gy = gout[i] if y > 0 else gout[i] * slope
        sg += gy
        sgy += gy * y
    mg = np.float32(sg / n)
    mgy = np.float32(sgy / n)
    for i in range(n):
        y = aux[i]
        gy = gout[i] if y > 0 else gout[i] * slope
        gin[i] += inv * (gy - mg - y * mgy)


@_jit(f"void({_NET}, int64, int64)")
def _leaky_backward(net: np.ndarray, base: int, r: int) -> None:
    n = net[r + R_NIN]
    grad = net[H_GRAD]
    x = _f32(_ws(net, base + net[r + R_IN]), n)
    gout = _f32(_ws(net, grad + net[r + R_OUT]), n)
    gin = _f32(_ws(net, grad + net[r + R_IN]), n)
    slope = _f32(_ws(net, net[r + R_CONST]), 2)[0]
    for i in range(n):
        gin[i] += gout[i] if x[i] > 0 else gout[i] * slope


@_jit(f"void({_NET})")
def _zero_grad(net: np.ndarray) -> None:
    """Zero the gradients of the layer outputs (all the backward pass adds to; not the aux regions)."""
    grad = net[H_GRAD]
    for layer in range(net[H_NLAYERS]):
        r = net[H_REC] + layer * RECORD
        if net[r + R_KIND] != FREE:
            _fill(_ws(net, grad + net[r + R_OUT]), np.float32(0.0), net[r + R_NOUT])


@_jit(inline=True)
def _linear_backward(net: np.ndarray, base: int, r: int) -> None:
    """``gin += Wᵀ d`` (when the input gradient is needed)."""
    if net[r + R_GIN]:
        w_a = _paddr(net, net[r + R_W], P_W)
        d_a = _ws(net, net[H_GRAD] + net[r + R_OUT])
        _propagate_linear(w_a, d_a, _ws(net, net[H_GRAD] + net[r + R_IN]), net[r + R_NOUT], net[r + R_NIN])


@_jit(f"{_NORMS}({_NET}, int64, float64, boolean)")
def _backward(net: np.ndarray, base: int, delta: float, cut: bool) -> tuple[float, float]:
    """
    Phase 1 for a network whose output gradient is already in the gradient region (pass in the slot at
    ``base``): backward pass through all layers, each followed by the norms of its parameters' new traces;
    returns ``(bound norm, trace norm)`` of all of them (equal for ObGD). ``cut``: the old traces are dropped.
    """
    decay = _decay(net, cut)
    bound = 0.0
    znorm = 0.0
    for layer in range(net[H_NLAYERS] - 1, -1, -1):
        r = net[H_REC] + layer * RECORD
        kind = net[r + R_KIND]
        if kind == LINEAR:
            _linear_backward(net, base, r)
        elif kind == CONV2D:
            _conv_gradients(net, base, r)
        elif kind == LN_LEAKY and net[r + R_GIN]:
            _layer_norm_leaky_backward(net, base, r)
        elif kind == LEAKY and net[r + R_GIN]:
            _leaky_backward(net, base, r)
        if net[r + R_W] >= 0:
            bu, bz = _param_norms(net, base, net[r + R_W], decay, delta)
            bound += bu
            znorm += bz
        if net[r + R_B] >= 0:
            bu, bz = _param_norms(net, base, net[r + R_B], decay, delta)
            bound += bu
            znorm += bz
    return bound, znorm


# ---------------------------------------------------------------------------------------------------------------
# Phase 2: write the new traces and update the weights
# ---------------------------------------------------------------------------------------------------------------
@_jit(f"void({_NET}, int64, float32, boolean, boolean, float64)")
def _apply(net: np.ndarray, base: int, coef: np.float32, reset: bool, cut: bool, delta: float) -> None:
    """Phase 2 for a whole network, after :func:`_backward` with the same ``base`` and ``cut``."""
    decay = _decay(net, cut)
    for row in range(net[H_NPARAMS]):
        _param_apply(net, base, row, decay, coef, reset, delta)


@_jit(f"boolean({_NET}, float64[::1], int64, float64, float64, float64, float64)")
def _safe_step(
    net: np.ndarray, info: np.ndarray, wmax: int, delta: float, coef: float, bound: float, znorm: float
) -> bool:
    """
    Whether the step ``w += coef·u`` (``|u_i| ≤ bound``) keeps every new trace, weight and second moment
    finite, and the weights small enough for the next forward pass: ``‖z‖₁ < SAFE_MAX``, ``|coef| < SAFE_MAX``,
    ``max|w| + |coef|·bound < SAFE_WEIGHT`` (``info[wmax]`` bounds max|w|) and, for Adaptive ObGD,
    ``|δ|·‖z‖₁ < SAFE_SQRT``. Checked before anything is written.
    """
    if not (znorm < SAFE_MAX and abs(coef) < SAFE_MAX and info[wmax] + abs(coef) * bound < SAFE_WEIGHT):
        return False  # (coef itself is applied as a float32: inf·0 would write NaN)
    return net[H_OPT] != ADAPTIVE_OBGD or abs(delta) * znorm < SAFE_SQRT


@_jit("float64(float64, float64, float64, float64)")
def _scale(lr: float, kappa: float, delta: float, norm: float) -> float:
    """ObGD's ``α_eff / α`` for the bound ``M = α κ max(|δ|, 1) norm``; NaN when ``M`` is not finite."""
    bound = lr * kappa * max(abs(delta), 1.0) * norm
    if not math.isfinite(bound):
        return math.nan
    return 1.0 / bound if bound > 1.0 else 1.0


@_jit(inline=True)
def _bounded_step(
    net: np.ndarray, info: np.ndarray, at: int, delta: float, bound: float, znorm: float
) -> tuple[int, float]:
    """
    The ObGD bound of a network after phase 1: its scale and norms written to the info block at ``at``;
    returns a status code and the step coefficient ``α · α_eff/α · δ``.
    """
    hp = _hp(net)
    lr = hp[HP_LR]
    scale = _scale(lr, hp[HP_KAPPA], delta, bound)
    info[at + N_SCALE] = scale
    info[at + N_BNORM] = bound
    info[at + N_ZNORM] = znorm
    if not (math.isfinite(scale) and math.isfinite(znorm)):
        return BAD_NORM, 0.0
    coef = lr * scale * delta
    if not _safe_step(net, info, at + N_WMAX, delta, coef, bound, znorm):
        return BAD_WEIGHTS, coef
    return OK, coef


@_jit(inline=True)
def _step(
    net: np.ndarray, info: np.ndarray, at: int, base: int, delta: float, coef: float, reset: bool, cut: bool
) -> None:
    """Phase 2 with the coefficient of :func:`_bounded_step`; raises the bound of max|w| in the info block."""
    _apply(net, base, np.float32(coef), reset, cut, delta)
    info[at + N_WMAX] += abs(coef) * info[at + N_BNORM]


@_jit(inline=True)
def _seed_output(net: np.ndarray, index: int) -> None:
    """The gradient region zeroed, then 1 for the output ``index``."""
    _zero_grad(net)
    _f32(_ws(net, net[H_GRAD] + net[H_OUT] + index), 1)[0] = 1.0


@_jit(inline=True)
def _add_scale(stats: np.ndarray, scaled: int, total: int, scale: float) -> None:
    stats[scaled] += 1.0 if scale < 1.0 else 0.0
    stats[total] += scale


@_jit(inline=True)
def _add_update(stats: np.ndarray, delta: float, scale: float) -> None:
    """A successful update in the statistics sums (layout ``S_*``): its |δ| and the critic's (value net's) scale."""
    stats[S_COUNT] += 1.0
    stats[S_ABS_DELTA] += abs(delta)
    _add_scale(stats, S_SCALED_C, S_SCALE_C, scale)


# ---------------------------------------------------------------------------------------------------------------
# Entry points (explicit signatures: compiled, or loaded from numba's cache, when this module is imported)
# ---------------------------------------------------------------------------------------------------------------
@_jit("void(int64[::1], int64, float32[::1], float32[::1])")
def net_forward(net: np.ndarray, slot: int, x: np.ndarray, out: np.ndarray) -> None:
    """Forward pass of ``x`` into activation slot ``slot``; the network output is copied to ``out``."""
    base = _forward(net, slot, x)
    y = _f32(_ws(net, base + net[H_OUT]), net[H_NOUT])
    for i in range(net[H_NOUT]):
        out[i] = y[i]


@_jit("int64(int64[::1], float64[::1], int64, float32[::1], float32[::1], float32[::1], float32[:, ::1])")
def ac_sample(
    anet: np.ndarray,
    noise: np.ndarray,
    dist: int,
    action: np.ndarray,
    low: np.ndarray,
    high: np.ndarray,
    env_action: np.ndarray,
) -> int:
    """
    An action from the standard draws and the actor outputs already in slot 0. Gaussian: ``A = μ + σ·ε``
    with the draws rounded to float32, written to ``action``, and ``A`` clipped to ``[low, high]`` written to
    ``env_action`` (shape ``(1, n)``; NaN stays NaN); returns 0, or -1 when ``A`` is not finite. Softmax: the
    returned index (smallest ``a`` with ``noise[0] < Σ_{b≤a} p_b``, clipped to ``n − 1``), or -1 when the
    probabilities are not finite.
    """
    n = anet[H_NOUT]
    out = _f32(_ws(anet, anet[H_OUT]), n)
    if dist == GAUSSIAN:
        k = n // 2
        finite = True
        for i in range(k):
            a = np.float32(out[i] + _softplus(out[k + i]) * float(np.float32(noise[i])))
            action[i] = a
            finite = finite and np.isfinite(a)
            if a < low[i]:
                a = low[i]
            elif a > high[i]:
                a = high[i]
            env_action[0, i] = a
        return 0 if finite else -1
    m = -math.inf
    for i in range(n):
        m = max(m, float(out[i]))
    s = 0.0
    for i in range(n):
        s += math.exp(out[i] - m)
    if not math.isfinite(s):
        return -1
    u = noise[0]
    c = 0.0
    for i in range(n):
        c += math.exp(out[i] - m) / s
        if u < c:
            return i
    return n - 1


@_jit("int64(int64[::1], float32[::1], float64[::1], int64, float32[::1], float32[::1], float32[::1], float32[:, ::1])")
def ac_act(
    anet: np.ndarray,
    x: np.ndarray,
    noise: np.ndarray,
    dist: int,
    action: np.ndarray,
    low: np.ndarray,
    high: np.ndarray,
    env_action: np.ndarray,
) -> int:
    """Actor forward pass of ``x`` into slot 0, then :func:`ac_sample`."""
    _forward(anet, 0, x)
    return ac_sample(anet, noise, dist, action, low, high, env_action)


@_jit("float64(int64[::1], int64, float32[::1], int64, float64)")
def _actor_seed(anet: np.ndarray, dist: int, action_f: np.ndarray, action_i: int, coef_h: float) -> float:
    """
    Gradient of ``log π(A|S) + coef_h·H(π(·|S))`` with respect to the actor outputs in slot 0, written to the
    gradient region (zeroed first); returns the entropy ``H``.
    """
    _zero_grad(anet)
    n = anet[H_NOUT]
    out = _f32(_ws(anet, anet[H_OUT]), n)
    g = _f32(_ws(anet, anet[H_GRAD] + anet[H_OUT]), n)
    if dist == GAUSSIAN:
        k = n // 2
        entropy = 0.0
        for i in range(k):
            mu = float(out[i])
            pre = float(out[k + i])
            sigma = _softplus(pre)
            diff = float(action_f[i]) - mu
            var = sigma * sigma
            entropy += 0.5 + 0.5 * math.log(2.0 * math.pi) + math.log(sigma)
            g[i] = np.float32(diff / var)
            g_sigma = diff * diff / (var * sigma) - 1.0 / sigma + coef_h / sigma
            g[k + i] = np.float32(g_sigma * _softplus_grad(pre))
        return entropy
    m = -math.inf
    for i in range(n):
        m = max(m, float(out[i]))
    s = 0.0
    for i in range(n):
        s += math.exp(out[i] - m)
    log_s = math.log(s)
    entropy = 0.0
    for i in range(n):
        logp = out[i] - m - log_s
        entropy -= math.exp(logp) * logp
    for i in range(n):
        logp = out[i] - m - log_s
        p = math.exp(logp)
        gi = -p - coef_h * p * (logp + entropy)
        if i == action_i:
            gi += 1.0
        g[i] = np.float32(gi)
    return entropy


@_jit(
    "int64(int64[::1], int64[::1], float32[::1], float32[::1], float32[::1], float32[::1], int64, int64, float64,"
    " float64, float64, int64, int64, int64, float64[::1], float32[::1], float32[::1], float32[::1], float32[:, ::1],"
    " float64[::1], float64[::1])"
)
def ac_update(
    anet: np.ndarray,
    cnet: np.ndarray,
    x: np.ndarray,
    x_next: np.ndarray,
    x_act: np.ndarray,
    action_f: np.ndarray,
    action_i: int,
    dist: int,
    gamma: float,
    tau: float,
    reward: float,
    terminated: int,
    reset: int,
    actor_ready: int,
    noise: np.ndarray,
    low: np.ndarray,
    high: np.ndarray,
    next_action: np.ndarray,
    next_env_action: np.ndarray,
    info: np.ndarray,
    stats: np.ndarray,
) -> int:
    """
    One Stream AC(λ) step for the actor program ``anet`` and the critic program ``cnet`` (see
    :class:`sb3_stream.fused.learners.FusedACLearner`) with discount ``gamma`` and entropy coefficient ``tau``;
    fills ``info``, adds a successful update to the sums ``stats`` (layout ``S_*``) and returns a status code.
    ``actor_ready`` = 1 reuses the actor forward pass of ``x`` left in slot 0 by :func:`ac_act` (or by the
    previous update). After a successful update, the actor forward pass of ``x_act`` (the next observation to act
    on) with the new weights is left in slot 0 and the next action is sampled from it and the draws ``noise`` as
    by :func:`ac_sample` into ``next_action`` / ``next_env_action`` (its return value in ``info[I_ACTION]``).
    """
    cbase = _forward(cnet, 0, x)
    v = float(_f32(_ws(cnet, cbase + cnet[H_OUT]), 1)[0])
    v_next = 0.0
    if not terminated:
        nbase = _forward(cnet, 1, x_next)
        v_next = float(_f32(_ws(cnet, nbase + cnet[H_OUT]), 1)[0])
    delta = reward + gamma * v_next - v
    info[I_DELTA] = delta
    info[I_V] = v
    info[I_V_NEXT] = v_next
    if not actor_ready:
        _forward(anet, 0, x)
    sign = 1.0 if delta > 0 else (-1.0 if delta < 0 else 0.0)
    entropy = _actor_seed(anet, dist, action_f, action_i, tau * sign)
    info[I_ENTROPY] = entropy
    if not math.isfinite(delta):
        return BAD_DELTA
    bound_a, znorm_a = _backward(anet, 0, delta, False)
    _seed_output(cnet, 0)
    bound_c, znorm_c = _backward(cnet, cbase, delta, False)
    status_a, coef_a = _bounded_step(anet, info, I_A, delta, bound_a, znorm_a)
    status_c, coef_c = _bounded_step(cnet, info, I_C, delta, bound_c, znorm_c)
    if status_a != OK or status_c != OK:  # a bound that is not finite counts before an unsafe step
        return BAD_NORM if BAD_NORM in (status_a, status_c) else BAD_WEIGHTS
    rs = reset != 0
    _step(anet, info, I_A, 0, delta, coef_a, rs, False)
    _step(cnet, info, I_C, cbase, delta, coef_c, rs, False)
    _add_update(stats, delta, info[I_C + N_SCALE])
    stats[S_ENTROPY] += entropy
    _add_scale(stats, S_SCALED_A, S_SCALE_A, info[I_A + N_SCALE])
    _forward(anet, 0, x_act)
    info[I_ACTION] = ac_sample(anet, noise, dist, next_action, low, high, next_env_action)
    return OK


@_jit(f"int64({_NET}, float32[::1], int64, int64, float64, int64, int64, float64[::1], float64[::1])")
def value_update(
    net: np.ndarray,
    x: np.ndarray,
    slot: int,
    index: int,
    target: float,
    cut_trace: int,
    reset: int,
    info: np.ndarray,
    stats: np.ndarray,
) -> int:
    """
    One value-network step: ``δ = target − q̂(S, index)``; ``z ← γλz + ∇q̂(S, index)`` (the old trace
    dropped when ``cut_trace``); ObGD / Adaptive ObGD; reset. ``slot`` ≥ 0 reuses the forward pass of
    ``x`` cached in that slot by :func:`net_forward`; ``slot`` = -1 runs it (into slot 0).
    Fills ``info`` (``I_DELTA``, ``I_V`` and the block ``I_C``), adds a successful update to the sums ``stats``
    (layout ``S_*``) and returns a status code.
    """
    base = _forward(net, 0, x) if slot < 0 else slot * net[H_SLOT]
    q = float(_f32(_ws(net, base + net[H_OUT] + index), 1)[0])
    delta = target - q
    info[I_DELTA] = delta
    info[I_V] = q
    if not math.isfinite(delta):
        return BAD_DELTA
    cut = cut_trace != 0
    _seed_output(net, index)
    bound, znorm = _backward(net, base, delta, cut)
    status, coef = _bounded_step(net, info, I_C, delta, bound, znorm)
    if status != OK:
        return status
    _step(net, info, I_C, base, delta, coef, reset != 0, cut)
    _add_update(stats, delta, info[I_C + N_SCALE])
    return OK


# ---------------------------------------------------------------------------------------------------------------
# numba's cache is keyed on this file: kernels loaded from a cache made with another layout.py are compiled again
# (numba keys the recompiled entries by argument types, so the next process compiles once more, then loads them)
# ---------------------------------------------------------------------------------------------------------------
@_jit("int64()")
def compiled_layout_stamp() -> int:
    """The :data:`~sb3_stream.fused.layout.LAYOUT_STAMP` these kernels were compiled with."""
    return LAYOUT_STAMP


def _recompile_if_stale() -> None:
    if compiled_layout_stamp() == LAYOUT_STAMP:
        return
    for kernel in list(globals().values()):  # definition order: callees first
        if isinstance(kernel, Dispatcher) and kernel.signatures:
            kernel.recompile()


_recompile_if_stale()
