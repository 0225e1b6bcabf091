"""Fixtures shared by the test modules (plain helper functions are in ``helpers.py``)."""

from __future__ import annotations

from collections.abc import Iterator

import pytest
import torch

from sb3_stream.common.utils import configure_single_sample_torch


@pytest.fixture(autouse=True, scope="session")
def single_sample_torch() -> Iterator[None]:
    """One torch thread and denormals flushed, as every stream-x learning run uses them."""
    threads = torch.get_num_threads()
    configure_single_sample_torch(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(params=["autograd", "fused"])
def backend(request: pytest.FixtureRequest) -> str:
    """Both update backends (the fused kernels are required: numba is a test dependency)."""
    return str(request.param)
