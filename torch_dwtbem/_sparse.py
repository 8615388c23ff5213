"""Host-side sparse LU of the FEM stiffness matrices (the plant's Newton steps and the
online-FEM baseline's Dirichlet solves share it, so both get the same solver).

The free-free stiffness of a tetrahedral mesh is structurally symmetric (and symmetric
positive definite for the linear and PSD-clamped tangents). SciPy's default ``splu`` orders
its columns for an unsymmetric matrix (COLAMD on the pattern of A^T A); a minimum-degree
order on the pattern of A + A^T, with SuperLU's symmetric mode (diagonal pivots kept while
they are at least 0.1 of their column's largest entry), fills less and factors faster. On the
liver's 1,950 free DOFs: 416,220 against 572,964 entries in L + U, ~1.6-2x faster, the same
~2e-16 relative residual (``benchmarks/bench_plant.py`` times both). A true (indefinite)
neo-Hookean tangent keeps threshold pivoting, so its residual stays at round-off (1e-13 on
strongly shifted test matrices, against 3e-14 with the default order).
"""

from __future__ import annotations

__all__ = ["symmetric_splu"]

# diagonal pivot threshold: 0 (always the diagonal) left 2e-12 residuals on indefinite
# matrices; 0.1 keeps the diagonal of an SPD stiffness and pivots where it must
_DIAG_PIVOT_THRESHOLD = 0.1


def symmetric_splu(K):
    """SuperLU factors of a structurally symmetric sparse matrix ``K`` (n, n) (any SciPy
    sparse format); ``.solve(rhs)`` takes (n,) or (n, k) right-hand sides."""
    import scipy.sparse.linalg as spla

    return spla.splu(K.tocsc(), permc_spec="MMD_AT_PLUS_A",
                     diag_pivot_thresh=_DIAG_PIVOT_THRESHOLD, options={"SymmetricMode": True})
