"""
Fused per-step learner backend: numba kernels that run a whole stream-x update (forward passes, δ,
backward passes written straight into the eligibility traces, ObGD / Adaptive ObGD steps) in one call,
in place on the torch parameters and on the traces kept in the optimizer state.

Importing this package does not import numba; :func:`fused_available` tells whether the kernels can run,
and the learners raise :class:`UnsupportedNetwork` with the reason for anything they do not support, so that
:mod:`sb3_stream.learners` falls back to the autograd learners.
"""

from sb3_stream.fused.learners import (
    FusedACLearner,
    FusedValueLearner,
    compile_seconds,
    fused_available,
    fused_unavailable_reason,
    warmup,
)
from sb3_stream.fused.network import UnsupportedNetwork, leaf_modules

__all__ = [
    "FusedACLearner",
    "FusedValueLearner",
    "UnsupportedNetwork",
    "compile_seconds",
    "fused_available",
    "fused_unavailable_reason",
    "leaf_modules",
    "warmup",
]
