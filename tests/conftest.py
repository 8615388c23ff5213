"""Shared fixtures: devices (cuda skips cleanly without a GPU), dtypes, tolerances, seeds."""

from __future__ import annotations

import pathlib

import pytest
import torch

REPO = pathlib.Path(__file__).resolve().parents[1]

_TOL = {torch.float64: dict(rtol=1e-12, atol=1e-12), torch.float32: dict(rtol=1e-5, atol=1e-5)}


def tolerance(dtype: torch.dtype, scale: float = 1.0) -> dict:
    """rtol/atol for comparing results computed in ``dtype`` (one place for all tests)."""
    base = _TOL[dtype]
    return {k: v * scale for k, v in base.items()}


@pytest.fixture(params=["cpu", pytest.param("cuda", marks=pytest.mark.gpu)])
def device(request) -> torch.device:
    if request.param == "cuda":
        if not torch.cuda.is_available():
            pytest.skip("no CUDA device")
        # cuDNN convolutions and matmuls default to TF32 on Ampere+: off for exact tests
        torch.backends.cudnn.allow_tf32 = False
        torch.backends.cuda.matmul.allow_tf32 = False
    return torch.device(request.param)


@pytest.fixture(params=[torch.float64, torch.float32], ids=["float64", "float32"])
def dtype(request) -> torch.dtype:
    return request.param


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)


@pytest.fixture
def repo() -> pathlib.Path:
    return REPO


def _torch_threads(n: int):
    old = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(old)


@pytest.fixture
def one_thread():
    """Small tensors: one torch thread beats two contending ones on a shared 2-core box."""
    yield from _torch_threads(1)


@pytest.fixture
def two_threads():
    """Two explicitly set torch threads (where torch's batched CPU LU fails: test_linalg)."""
    yield from _torch_threads(2)


@pytest.fixture(scope="session")
def kidney():
    """The shipped kidney model (small: fast closed-loop tests)."""
    from torch_dwtbem.sim import TetMesh, default_mesh_path

    return TetMesh.load(default_mesh_path("kidney"))
