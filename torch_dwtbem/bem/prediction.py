"""Predicted interior motion A(nu) du for many values of nu at once, without forming A.

The nu estimator (method.md section 7) needs ``A(nu) du`` for one observed boundary motion du
at a dozen values of nu per step (the nodes of its Chebyshev surrogate). Forming each A costs
a solve with the M*d interior rows as right-hand sides plus two (M*d, E*d) x (E*d, E*d)
products per nu; applying A to du instead costs the nu-free products ``H_a x``, ``H_b x``,
``G_pa y``... once and, per nu, one LU solve with a single right-hand side:

    A(nu) du = G_p(nu) G(nu)^-1 H(nu) x - H_p(nu) x,        x = kron(nodal, I_d) du

with the same affine-in-nu pieces as :class:`~torch_dwtbem.bem.parts.JacobianParts` (and its
open-boundary translation fix ``A du = A0 (du - 1 t) + 1 t``, t = the boundary's mean
translation). All values of nu go through one batched LU. Equal to ``parts.jacobian(nu) @
du`` to round-off (different association of the same products).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from .._checks import ShapeError
from .._linalg import lu_factor, solve
from .kernels import effective_nu
from .parts import JacobianParts, _validate_nu

__all__ = ["predict_motion"]


def _element_vector(parts: JacobianParts, u: Tensor) -> Tensor:
    """(B, N*d) point-major nodal values -> (B, E*d) element values in the parts' column
    layout (the matrix ``parts._to_nodes`` multiplies element columns with)."""
    B = u.shape[0]
    d = parts.dim
    K = parts.nodal_cols
    if K is not None:
        return (K @ u[..., None])[..., 0] if K.shape[0] != 1 else u @ K[0].mT
    U = u.reshape(B, -1, d)  # (B, N, d)
    if parts.nodal is not None:
        U = parts.nodal.expand(B, -1, -1) @ U  # (B, E, d)
    if parts.layout == "point":
        return U.reshape(B, -1)
    return U.transpose(1, 2).reshape(B, -1)


def _free_term(parts: JacobianParts, x: Tensor) -> Tensor:
    """(B, E*d) C x, rows point-major (C = diag(c_diag) Q^T in the mixed layout)."""
    if parts.c_diag is None:
        return (parts.C @ x[..., None])[..., 0]
    if parts.layout == "point":
        return parts.c_diag * x
    B, Ed = x.shape
    d = parts.dim
    return parts.c_diag * x.reshape(B, d, Ed // d).transpose(1, 2).reshape(B, Ed)


def _mv(M: Tensor, x: Tensor) -> Tensor:
    """(B, R, C) @ (B, C) -> (B, R)."""
    return (M @ x[..., None])[..., 0]


def predict_motion(parts: JacobianParts, nu, du: Tensor) -> Tensor:
    """A(nu_k) du for K values of nu per scene: one batched LU, A never formed.

    Args:
        parts: pre-integrated pieces of B scenes (:func:`~torch_dwtbem.bem.jacobian_parts`).
        nu: (K, B) or (K,) values of Poisson's ratio in [0, 0.5) (the same K for every scene).
        du: (B, N*d) nodal boundary displacement, point-major.

    Returns:
        (K, B, M*d) the predicted interior displacements, equal to ``parts.jacobian(nu_k) @
        du`` to round-off.

    Raises:
        ShapeError: bad shapes; ValueError: nu out of range, the 2D degenerate scale, a
        singular G (as :meth:`JacobianParts.jacobian`).
    """
    if not isinstance(parts, JacobianParts):
        raise ShapeError(f"parts: expected JacobianParts, got {type(parts).__name__}")
    B, d = parts.batch_size, parts.dim
    Ed = parts.Ga.shape[-1]
    if not isinstance(du, Tensor) or du.dim() != 2 or du.shape[0] != B:
        raise ShapeError(f"du: expected ({B}, N*{d}), got "
                         f"{tuple(du.shape) if isinstance(du, Tensor) else type(du).__name__}")
    nu = torch.as_tensor(nu, dtype=parts.Ga.dtype, device=parts.Ga.device)
    if nu.dim() == 1:
        nu = nu[:, None].expand(-1, B)
    if nu.dim() != 2 or nu.shape[1] != B:
        raise ShapeError(f"nu: expected (K, {B}) or (K,), got {tuple(nu.shape)}")
    K = nu.shape[0]
    _validate_nu(nu.reshape(-1), parts.Ga)
    if not parts.capacity_safe:  # the 2D degenerate-scale check, as for one Jacobian
        for k in range(K):
            parts._check(nu[k])
    du = du.to(parts.Ga)

    rigid_p = None
    if parts.mean_row is not None:  # open boundaries: A du = A0 (du - R c) + R_p c
        rigid_n, rigid_p = parts._rigid_bases(parts.Gpa.shape[-2], du.shape[1], du)
        coef = _mv(parts.mean_row, du)  # (B, k): the rigid motion's coefficients
        du = du - _mv(rigid_n, coef)
    x = _element_vector(parts, du)  # (B, E*d)

    # nu-free products, once
    Cx, Hax, Hbx = _free_term(parts, x), _mv(parts.Ha, x), _mv(parts.Hb, x)
    Hpcx, Hpax, Hpbx = _mv(parts.Hpc, x), _mv(parts.Hpa, x), _mv(parts.Hpb, x)

    nu_r = effective_nu(nu, parts.plane)[..., None]  # (K, B, 1)
    f = 1 / (1 - nu_r)
    s = 3 - 4 * nu_r
    rhs = Cx + f * torch.addcmul(Hbx, Hax, 1 - 2 * nu_r)  # (K, B, E*d): H(nu) x
    # G(nu) without its factor 1/(1-nu), which cancels against G_p's (as in JacobianParts)
    G = torch.addcmul(parts.Gb, parts.Ga, s[..., None]).reshape(K * B, Ed, Ed)
    has_fill = parts.has_fill if parts.has_fill is not None else bool(parts.fill.any())
    if has_fill:  # hidden elements' rows: the same diagonal fill as JacobianParts._operators
        parts._fill_diagonal(G, parts.fill.expand(K, B, Ed).reshape(K * B, Ed))
    rhs = rhs.reshape(K * B, Ed, 1)
    if parts.alpha is None:
        # factorise G^T, a column-major view of the row-major G (LAPACK takes it without a
        # transposing copy), and solve with its transpose: G y = rhs
        LU, pivots = lu_factor(G.mT)
        y = torch.linalg.lu_solve(LU, pivots, rhs, adjoint=True)
    else:  # y = (G^T G + lambda R^T R)^-1 G^T rhs, lambda = alpha sigma_max(G)^2
        lam = parts.alpha * torch.linalg.matrix_norm(G, ord=2) ** 2
        RtR = parts.RtR.expand(K, B, Ed, Ed).reshape(K * B, Ed, Ed)
        Gt = G.transpose(-1, -2)
        y = solve(Gt @ G + lam[:, None, None] * RtR, Gt @ rhs)
    y = y.reshape(K, B, Ed)
    # G_p(nu) y - H_p(nu) x, G_p = G_pb + s G_pa (without 1/(1-nu), see above)
    Gpy = torch.addcmul(_mv(parts.Gpb, y), _mv(parts.Gpa, y), s)
    out = Gpy - (Hpcx + f * torch.addcmul(Hpbx, Hpax, 1 - 2 * nu_r))  # (K, B, M*d)
    if rigid_p is not None:
        out = out + _mv(rigid_p, coef)
    if not math.isfinite(float(out.detach().sum())):
        raise ValueError("A du: the solve produced NaN/inf; G is singular for this geometry "
                         "and nu")
    return out
