"""Batched LU factorisation and solves that avoid a CPU defect of torch 2.13's MKL build.

With more than one torch thread set explicitly (``torch.set_num_threads(2)``), torch's
*batched* CPU LU (``lu_factor``, ``lu_factor_ex``, ``solve``, ``inv``) of matrices larger
than about 140 x 140 fails inside MKL ("Parameter 6 was incorrect on entry to DLASWP",
then invalid pivots), can hang, and has returned wrong factors without an error; one
matrix at a time is correct, and so is the batched ``lu_solve`` on correct factors
(measured on torch 2.13.0+cpu, 2 cores; ``tests/test_linalg.py`` checks these wrappers
against the single-matrix results under 2 threads). These wrappers factor such batches
matrix by matrix; everywhere else (one thread, small matrices, one matrix, CUDA) they are
the torch call itself.
"""

from __future__ import annotations

import itertools

import torch
from torch import Tensor

__all__ = ["lu_factor_ex", "lu_factor", "solve"]

# largest n factored batched with several threads (140 measured correct, 150 failing)
_BATCHED_MAX_N = 128


def _one_at_a_time(A: Tensor) -> bool:
    """True where the batched CPU LU of ``A`` (..., n, n) is unsafe (see the module doc)."""
    return (A.device.type == "cpu" and A.dim() > 2 and A.shape[-1] > _BATCHED_MAX_N
            and A.shape[:-2].numel() > 1 and torch.get_num_threads() > 1)


def lu_factor_ex(A: Tensor, *, out: tuple[Tensor, Tensor, Tensor] | None = None):
    """``torch.linalg.lu_factor_ex(A, out=out)``: (LU, pivots, info)."""
    if not _one_at_a_time(A):
        if out is None:
            return torch.linalg.lu_factor_ex(A)
        return torch.linalg.lu_factor_ex(A, out=out)
    batch = A.shape[:-2]
    if out is None:
        out = (torch.empty_like(A), A.new_empty((*batch, A.shape[-1]), dtype=torch.int32),
               A.new_empty(batch, dtype=torch.int32))
    LU, piv, info = out
    for idx in itertools.product(*map(range, batch)):  # into the buffers (in place if LU is A)
        torch.linalg.lu_factor_ex(A[idx], out=(LU[idx], piv[idx], info[idx]))
    return LU, piv, info


def lu_factor(A: Tensor) -> tuple[Tensor, Tensor]:
    """``torch.linalg.lu_factor(A)``: (LU, pivots); raises on a singular matrix as it does."""
    if not _one_at_a_time(A):
        return torch.linalg.lu_factor(A)
    n = A.shape[-1]
    parts = [torch.linalg.lu_factor(M) for M in A.reshape(-1, n, n)]
    return (torch.stack([p[0] for p in parts]).reshape(A.shape),
            torch.stack([p[1] for p in parts]).reshape(*A.shape[:-1]))


def solve(A: Tensor, B: Tensor) -> Tensor:
    """``torch.linalg.solve(A, B)`` for a matrix right-hand side B (..., n, k) (differentiable;
    the same error on a singular matrix)."""
    if not _one_at_a_time(A):
        return torch.linalg.solve(A, B)
    if B.dim() < 2 or B.shape[-2] != A.shape[-1]:
        raise ValueError(f"solve: expected B (..., {A.shape[-1]}, k), got {tuple(B.shape)}")
    batch = torch.broadcast_shapes(A.shape[:-2], B.shape[:-2])
    n, k = A.shape[-1], B.shape[-1]
    As = A.expand(*batch, n, n).reshape(-1, n, n)
    Bs = B.expand(*batch, n, k).reshape(-1, n, k)
    X = [torch.linalg.solve(a, b) for a, b in zip(As, Bs, strict=True)]
    return torch.stack(X).reshape(*batch, n, k)

