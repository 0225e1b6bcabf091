"""
The BLAS matrix product (``sgemm``) the fused kernels call for the large convolutions (Atari), found at run time.

The kernels receive the address of a single-precision ``sgemm`` with the Fortran interface and 32-bit integers
(LP64) in the program header (``layout.H_GEMM``) and call it through a function pointer, so numba's on-disk cache
holds no address. Providers, in order of preference:

1. ``"mkl"``: Intel MKL's ``sgemm_``, which torch's x86 builds carry (``torch.backends.mkl.is_available()``). It
   follows torch's thread setting (``torch.set_num_threads``), one thread in stream-x learning.
2. ``"scipy"``: SciPy's BLAS (``scipy.linalg.cython_blas.sgemm``, OpenBLAS in the wheels), where SciPy is
   installed; its threads follow ``OPENBLAS_NUM_THREADS``.
3. ``"none"``: the kernels' own loops.

The environment variable ``SB3_STREAM_GEMM`` (``mkl``, ``scipy`` or ``none``) picks one; a provider asked for but
unavailable raises. Each provider is checked against numpy on a small product before it is used.
"""

from __future__ import annotations

import ctypes
import functools
import os
from collections.abc import Callable

import numpy as np

#: the providers, in order of preference
PROVIDERS = ("mkl", "scipy", "none")
#: the environment variable that picks a provider
GEMM_VARIABLE = "SB3_STREAM_GEMM"


class GemmUnavailable(RuntimeError):
    """The provider asked for (``SB3_STREAM_GEMM``) is not available here; the message says why."""


def _mkl() -> int:
    import torch

    if not torch.backends.mkl.is_available():
        raise GemmUnavailable("torch was built without MKL")
    names = ("libtorch_cpu.so", "libtorch_cpu.dylib", "torch_cpu.dll")
    lib_dir = os.path.join(os.path.dirname(torch.__file__), "lib")
    for name in names:
        path = os.path.join(lib_dir, name)
        if os.path.exists(path):
            fn = getattr(ctypes.CDLL(path), "sgemm_", None)
            if fn is None:
                raise GemmUnavailable(f"{path} exports no sgemm_")
            return int(ctypes.cast(fn, ctypes.c_void_p).value or 0)
    raise GemmUnavailable(f"no torch CPU library ({', '.join(names)}) in {lib_dir}")


def _scipy() -> int:
    try:
        from scipy.linalg import cython_blas
    except ImportError as err:
        raise GemmUnavailable("SciPy is not installed") from err
    capsule = cython_blas.__pyx_capi__["sgemm"]  # type: ignore[attr-defined]
    get_name = ctypes.pythonapi.PyCapsule_GetName
    get_name.restype, get_name.argtypes = ctypes.c_char_p, [ctypes.py_object]
    get_pointer = ctypes.pythonapi.PyCapsule_GetPointer
    get_pointer.restype, get_pointer.argtypes = ctypes.c_void_p, [ctypes.py_object, ctypes.c_char_p]
    return int(get_pointer(capsule, get_name(capsule)) or 0)


_FINDERS: dict[str, Callable[[], int]] = {"mkl": _mkl, "scipy": _scipy, "none": lambda: 0}


def _works(address: int, product: Callable[[int, np.ndarray, np.ndarray, np.ndarray], None]) -> bool:
    rng = np.random.default_rng(0)
    a = rng.standard_normal((5, 7)).astype(np.float32)
    b = rng.standard_normal((7, 3)).astype(np.float32)
    c = np.zeros((5, 3), dtype=np.float32)
    product(address, a, b, c)
    return bool(np.allclose(c, a @ b, rtol=1e-5, atol=1e-5))


def sgemm(product: Callable[[int, np.ndarray, np.ndarray, np.ndarray], None]) -> tuple[int, str]:
    """
    The ``sgemm`` the kernels use: ``(address, provider)``, ``(0, "none")`` when there is none.

    :param product: ``product(address, a, b, c)`` computes ``c = a @ b`` (row-major float32) through the kernels'
        call of the ``sgemm`` at ``address``; each candidate is checked with it
    :raises GemmUnavailable: when ``SB3_STREAM_GEMM`` names a provider that is unavailable or gives wrong products
    """
    wanted = os.environ.get(GEMM_VARIABLE, "").strip().lower()
    if wanted and wanted not in PROVIDERS:
        raise GemmUnavailable(f"{GEMM_VARIABLE}={wanted!r}: expected one of {', '.join(PROVIDERS)}")
    return _find(wanted, product)


@functools.cache
def _find(wanted: str, product: Callable[[int, np.ndarray, np.ndarray, np.ndarray], None]) -> tuple[int, str]:
    for name in (wanted,) if wanted else PROVIDERS:
        if name == "none":
            return 0, "none"
        try:
            address = _FINDERS[name]()
        except GemmUnavailable:
            if wanted:
                raise
            continue
        if address and _works(address, product):
            return address, name
        if wanted:
            raise GemmUnavailable(f"the {name} sgemm at {address:#x} gives wrong products")
    return 0, "none"
