"""Small shared helpers: threading set-up for single-sample learning, error types, atomic file writes."""

from __future__ import annotations

import contextlib
import os
import uuid
from collections.abc import Callable
from pathlib import Path

import torch


class DivergenceError(RuntimeError):
    """A stream update produced a non-finite TD error, trace or weight; training stops before applying it."""


_THREAD_ENV_VARS = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "NUMBA_NUM_THREADS")


def configure_single_sample_torch(num_threads: int | None = 1, flush_denormal: bool = True) -> None:
    """
    Set torch up for one-sample-at-a-time learning: ``num_threads`` intra-op threads (two threads
    make single-sample updates several times slower) and flushed denormals (decaying traces become
    subnormal floats, on which CPU arithmetic is ~12× slower).

    :param num_threads: torch intra-op threads (``None`` leaves torch's setting alone)
    :param flush_denormal: flush subnormal floats to zero
    """
    if num_threads is not None:
        if num_threads < 1:
            raise ValueError(f"Invalid num_threads={num_threads!r}: expected an integer >= 1 or None")
        if torch.get_num_threads() != num_threads:
            torch.set_num_threads(num_threads)
        for var in _THREAD_ENV_VARS:
            os.environ.setdefault(var, str(num_threads))
    if flush_denormal:
        torch.set_flush_denormal(True)


def check_finite_parameters(module: torch.nn.Module, what: str = "policy") -> None:
    """Raise :class:`DivergenceError` naming the first parameter that holds NaN / Inf."""
    for name, param in module.named_parameters():
        if not bool(torch.isfinite(param).all()):
            raise DivergenceError(
                f"The {what} parameter {name!r} holds NaN or Inf values: training diverged. "
                "The model is not saved in this state; lower the step size or check the inputs."
            )


def atomic_write(path: str | os.PathLike[str], write: Callable[[Path], object]) -> Path:
    """
    Write a file so that a reader (or a crash) never sees half of it: ``write`` fills a temporary file in
    the same folder (its name keeps ``path``'s suffix), which is flushed to disk and renamed over ``path``
    (``os.replace``, atomic on POSIX and Windows). On an error the temporary file is removed and ``path`` is
    untouched.

    :param path: the file to (re)place
    :param write: called with the temporary path; it must create that file
    :return: ``path``
    """
    final = Path(path)
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = final.with_name(f".{final.stem}.{uuid.uuid4().hex[:12]}.tmp{final.suffix}")
    try:
        write(tmp)
        fd = os.open(tmp, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(tmp, final)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
    return final


def atomic_write_text(path: str | os.PathLike[str], text: str) -> Path:
    """:func:`atomic_write` of a text file (UTF-8)."""
    return atomic_write(path, lambda tmp: tmp.write_text(text, encoding="utf-8"))
