"""
The layout of the programs run by :mod:`sb3_stream.fused.kernels` and built by :mod:`sb3_stream.fused.network`:
every constant both sides agree on (layer and optimizer kinds, the fields of the program array, of the
hyperparameter block and of the info array, the status codes and the limits of a safe step).

A *program* is one ``int64`` array: a header (``H_*``), one record per layer (``R_*``) and one row per parameter
tensor (``P_*``) holding the raw addresses of the tensor and of its optimizer state, and the description of its
gradient (every gradient has the form ``d ⊗ x``). The header also holds the addresses of the program's float32
workspace (activations, gradients, constants, scratch), of its float64 hyperparameter block (``HP_*``) and of the
BLAS matrix product the convolutions large enough for it use.

The statistics sums follow the ``S_*`` layout of :mod:`sb3_stream.common.learner`. This module needs neither numba
nor torch. The kernels freeze these values (and the ``S_*``) when they are compiled; numba's on-disk cache is keyed
on ``kernels.py`` only, so the kernels compare the :data:`LAYOUT_STAMP` they were compiled with against this
module's and recompile on a mismatch.
"""

from __future__ import annotations

import hashlib

from sb3_stream.common import learner

# ---------------------------------------------------------------------------------------------------------------
# Kinds
# ---------------------------------------------------------------------------------------------------------------
#: layer kinds (``R_KIND``); ``FREE`` is a parameter of the optimizer group that gets no gradient
LINEAR = 0
LN_LEAKY = 1
LEAKY = 2
CONV2D = 3
FREE = 4

#: optimizer kinds (``H_OPT``)
OBGD = 0
ADAPTIVE_OBGD = 1

#: distribution kinds of the actor
GAUSSIAN = 0
SOFTMAX = 1

# ---------------------------------------------------------------------------------------------------------------
# Program array
# ---------------------------------------------------------------------------------------------------------------
#: number of activation slots of a workspace (forward passes kept for a later backward pass)
N_SLOTS = 2

#: header fields
H_NLAYERS = 0
H_NPARAMS = 1
H_WS = 2  # address of the float32 workspace
H_WSSIZE = 3
H_SLOT = 4  # size of one activation slot (slot k starts at k * H_SLOT)
H_GRAD = 5  # offset of the activation-gradient region (same layout as a slot)
H_IN = 6  # offset of the network input inside a slot
H_NIN = 7
H_OUT = 8  # offset of the network output inside a slot
H_NOUT = 9
H_REC = 10  # index of the first layer record in the program
H_PAR = 11  # index of the first parameter row in the program
H_OPT = 12  # optimizer kind of the network's parameter group
H_CONST = 13  # absolute workspace offset of the constants 0 and 1
H_HP = 14  # address of the float64 hyperparameter block
H_GEMM = 15  # address of a BLAS ``sgemm`` with the Fortran (LP64) interface; 0: none (the kernels' own loops)
HEADER = 16

#: layer record fields
R_KIND = 0
R_IN = 1  # input offset inside a slot
R_OUT = 2  # output offset inside a slot
R_NIN = 3
R_NOUT = 4
R_W = 5  # parameter row of the weight (or of the free parameter), -1 if none
R_B = 6  # parameter row of the bias, -1 if none
R_GIN = 7  # 1: propagate the gradient to the input
R_AUX = 8  # offset inside a slot of: LayerNorm, the normalized values y (n) and 1/σ; Conv2d, the patches
R_CONST = 9  # absolute workspace offset of the layer constants: slope, eps
R_C = 10
R_H = 11
R_WI = 12
R_O = 13
R_KH = 14
R_KW = 15
R_SH = 16
R_SW = 17
R_HO = 18
R_WO = 19
R_SCR = 20  # absolute workspace offset of the Conv2d scratch: kernel gradient, bias gradient, patch gradient
R_ROWS = 21  # Conv2d: 1 = patches stored as rows R[p, k] (im2row, for C·kh·kw ≥ H_out·W_out), 0 = columns P[k, p]
R_GEMM = 22  # Conv2d: 1 = its matrix products are large enough for the BLAS sgemm (when the program has one)
RECORD = 24

#: parameter row fields: addresses of the tensor and of its state, then its gradient ``d ⊗ x`` (``d`` of
#: ``P_NOUT`` floats, ``x`` of ``P_NIN``)
P_W = 0
P_Z = 1
P_V = 2  # Adaptive ObGD second moment (0 for ObGD)
P_STEP = 3  # Adaptive ObGD step counter, a float64 (0 for ObGD)
P_N = 4  # number of elements
P_D = 5  # absolute workspace offset of d
P_X = 6  # workspace offset of x (inside a slot when P_XSLOT is 1); -1: x is the parameter's own trace
P_XSLOT = 7
P_NOUT = 8
P_NIN = 9
PARAM = 12

#: the float64 hyperparameter block of a program: α, κ, γλ and, for Adaptive ObGD, β₂, ε, bias correction (1 / 0)
HP_LR = 0
HP_KAPPA = 1
HP_DECAY = 2
HP_BETA2 = 3
HP_EPS = 4
HP_BC = 5
HP_SIZE = 8

# ---------------------------------------------------------------------------------------------------------------
# Results
# ---------------------------------------------------------------------------------------------------------------
#: status codes returned by the update kernels
OK = 0
BAD_DELTA = 1
BAD_NORM = 2
#: the step would make a weight (or an Adaptive ObGD second moment) overflow: nothing was written
BAD_WEIGHTS = 3

#: the float64 info array written by the update kernels: the step's scalars, then one block per network (the
#: actor at ``I_A``, the critic or value network at ``I_C``) of ``N_*`` fields
I_DELTA = 0
I_ENTROPY = 1
I_V = 2
I_V_NEXT = 3
I_ACTION = 4  # the sampled action: a softmax index or (Gaussian) 0; -1 when it is not finite
I_A = 8
I_C = 12
N_SCALE = 0  # ObGD's α_eff / α
N_BNORM = 1  # norm used in the bound (‖z‖₁, or ‖u‖₁ for Adaptive ObGD)
N_ZNORM = 2  # ‖z‖₁
# upper bound of max |w|, kept by the caller and raised by every update by the largest possible weight change
# |coef|·bound norm
N_WMAX = 3
INFO = 16

#: what the update checks before writing: new traces and weights stay below this in magnitude (float32's
#: largest value is 3.4e38; the margin covers rounding), and for Adaptive ObGD ``|δ|·‖z‖₁`` below
#: ``SAFE_SQRT`` (so that ``(δz)²`` cannot overflow the second moments)
SAFE_MAX = 1.0e38
SAFE_SQRT = 1.0e19
#: the largest weight magnitude a step may reach: beyond it a step counts as a divergence. Stream-x weights are
#: O(1); with |w| ≤ 1e12 a LayerNorm network's float32 pre-activations stay below 1e18 for inputs with
#: ‖x‖₁ ≤ 1e6, so their variances (and the outputs) stay finite: the next forward pass cannot overflow
SAFE_WEIGHT = 1.0e12


def _stamp(constants: dict[str, object]) -> int:
    """A 62-bit fingerprint of the upper-case numeric constants of ``constants``."""
    items = sorted((k, v) for k, v in constants.items() if k.isupper() and isinstance(v, int | float))
    return int.from_bytes(hashlib.sha256(repr(items).encode()).digest()[:8], "little") >> 2


#: fingerprint of this layout (the kernels keep the one they were compiled with)
LAYOUT_STAMP = _stamp({**vars(learner), **globals()})
