"""Hyperelastic energy densities for P1 tetrahedra, with analytic stress and tangent.

Every material maps deformation gradients ``F`` (..., 3, 3) and Lame parameters ``mu``, ``lam``
(broadcastable to ``F.shape[:-2]``) to a :class:`MaterialResponse`: the energy density psi
(...,), the first Piola-Kirchhoff stress P = dpsi/dF (..., 3, 3) and, on request, the tangent
dP/dF as a (..., 9, 9) matrix over row-major vec(F) (index 3 i + j). Everything is written out
by hand: the 3 x 3 determinant and inverse by cofactors (the second derivative of
``torch.linalg.det`` under batched autodiff is NaN at the rest shape), the Neo-Hookean tangent in
closed form, the corotational one from the polar decomposition's rotation derivative.

Materials (all agree with linear elasticity, sigma = 2 mu eps + lam tr(eps) I, at F = I):

- ``linear``: psi = mu eps:eps + lam/2 tr(eps)^2, eps = sym(F) - I;
- ``corotational``: psi = mu ||F - R||^2 + lam/2 (tr(R^T F) - 3)^2, F = R S (polar);
- ``neo_hookean``: psi = mu/2 (tr(F^T F) - 3) - mu ln J + lam/2 (ln J)^2 (Bonet & Wood,
  Nonlinear Continuum Mechanics, eq. 6.27), J = det F > 0 required.

Element helpers build F = Ds Dm^-1 from nodal positions and assemble element forces and
12 x 12 stiffness matrices.
"""

from __future__ import annotations

import math
from typing import Literal, NamedTuple

import torch

__all__ = [
    "MaterialName",
    "MaterialResponse",
    "det3",
    "inv3",
    "lame",
    "material_response",
    "project_psd",
    "element_gradients",
    "deformation_gradient",
    "element_forces",
    "element_stiffness",
]

MaterialName = Literal["linear", "corotational", "neo_hookean"]
MATERIALS = ("linear", "corotational", "neo_hookean")


class MaterialResponse(NamedTuple):
    """psi (...,), P (..., 3, 3), dPdF (..., 9, 9) or None."""

    psi: torch.Tensor
    P: torch.Tensor
    dPdF: torch.Tensor | None


def lame(mu, nu):
    """Second Lame parameter lam = 2 mu nu / (1 - 2 nu)."""
    return 2.0 * mu * nu / (1.0 - 2.0 * nu)


def det3(F: torch.Tensor) -> torch.Tensor:
    """Determinant of (..., 3, 3) written out (autodiff-safe to any order)."""
    return (
        F[..., 0, 0] * (F[..., 1, 1] * F[..., 2, 2] - F[..., 1, 2] * F[..., 2, 1])
        - F[..., 0, 1] * (F[..., 1, 0] * F[..., 2, 2] - F[..., 1, 2] * F[..., 2, 0])
        + F[..., 0, 2] * (F[..., 1, 0] * F[..., 2, 1] - F[..., 1, 1] * F[..., 2, 0])
    )


def _cofactor(F: torch.Tensor) -> torch.Tensor:
    """Cofactor matrix C with C_ij = dJ/dF_ij, so that F^-T = C / J."""
    a = F
    c00 = a[..., 1, 1] * a[..., 2, 2] - a[..., 1, 2] * a[..., 2, 1]
    c01 = a[..., 1, 2] * a[..., 2, 0] - a[..., 1, 0] * a[..., 2, 2]
    c02 = a[..., 1, 0] * a[..., 2, 1] - a[..., 1, 1] * a[..., 2, 0]
    c10 = a[..., 0, 2] * a[..., 2, 1] - a[..., 0, 1] * a[..., 2, 2]
    c11 = a[..., 0, 0] * a[..., 2, 2] - a[..., 0, 2] * a[..., 2, 0]
    c12 = a[..., 0, 1] * a[..., 2, 0] - a[..., 0, 0] * a[..., 2, 1]
    c20 = a[..., 0, 1] * a[..., 1, 2] - a[..., 0, 2] * a[..., 1, 1]
    c21 = a[..., 0, 2] * a[..., 1, 0] - a[..., 0, 0] * a[..., 1, 2]
    c22 = a[..., 0, 0] * a[..., 1, 1] - a[..., 0, 1] * a[..., 1, 0]
    return torch.stack(
        [torch.stack([c00, c01, c02], -1), torch.stack([c10, c11, c12], -1),
         torch.stack([c20, c21, c22], -1)], -2,
    )


def inv3(F: torch.Tensor) -> torch.Tensor:
    """Inverse of (..., 3, 3) by cofactors (no pivoting; callers ensure det != 0)."""
    return _cofactor(F).transpose(-1, -2) / det3(F)[..., None, None]


def _eye9(F: torch.Tensor) -> torch.Tensor:
    return torch.eye(9, dtype=F.dtype, device=F.device)


def _outer(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) x (..., 3, 3) -> (..., 9, 9) outer product of row-major vecs."""
    return a.flatten(-2)[..., :, None] * b.flatten(-2)[..., None, :]


def _linear(F, mu, lam, tangent):
    eye = torch.eye(3, dtype=F.dtype, device=F.device)
    eps = 0.5 * (F + F.transpose(-1, -2)) - eye
    tr = eps.diagonal(dim1=-2, dim2=-1).sum(-1)
    psi = mu * (eps * eps).sum((-1, -2)) + 0.5 * lam * tr**2
    P = 2.0 * mu[..., None, None] * eps + (lam * tr)[..., None, None] * eye
    H = None
    if tangent:
        e9 = _eye9(F)
        # d eps_ij / dF_kl = (d_ik d_jl + d_il d_jk) / 2: identity + transpose-permutation
        perm = e9.view(3, 3, 3, 3).permute(0, 1, 3, 2).reshape(9, 9)
        ivec = eye.flatten()
        H = (mu[..., None, None] * (e9 + perm)
             + lam[..., None, None] * (ivec[:, None] * ivec[None, :]))
    return MaterialResponse(psi, P, H)


def _neo_hookean(F, mu, lam, tangent):
    J = det3(F)
    logJ = torch.log(J)
    Finv_T = _cofactor(F) / J[..., None, None]  # F^-T
    psi = 0.5 * mu * ((F * F).sum((-1, -2)) - 3.0) - mu * logJ + 0.5 * lam * logJ**2
    P = mu[..., None, None] * F + (lam * logJ - mu)[..., None, None] * Finv_T
    H = None
    if tangent:
        # dP_ij/dF_kl = mu d_ik d_jl + (mu - lam lnJ) G_il G_kj + lam G_ij G_kl,  G = F^-T
        G = Finv_T
        GG = (G[..., :, None, None, :] * G.transpose(-1, -2)[..., None, :, :, None]).reshape(*G.shape[:-2], 9, 9)
        H = (mu[..., None, None] * _eye9(F) + (mu - lam * logJ)[..., None, None] * GG
             + lam[..., None, None] * _outer(G, G))
    return MaterialResponse(psi, P, H)


def _rotation_variant_svd(F):
    U, S, Vh = torch.linalg.svd(F)
    V = Vh.transpose(-1, -2)
    # make U and V proper rotations; the sign goes to the smallest singular value
    su = torch.where(det3(U) < 0, -1.0, 1.0).to(F.dtype)
    sv = torch.where(det3(V) < 0, -1.0, 1.0).to(F.dtype)
    U = torch.cat([U[..., :2], U[..., 2:] * su[..., None, None]], -1)
    V = torch.cat([V[..., :2], V[..., 2:] * sv[..., None, None]], -1)
    S = torch.cat([S[..., :2], S[..., 2:] * (su * sv)[..., None]], -1)
    return U, S, V


def _corotational(F, mu, lam, tangent):
    U, S, V = _rotation_variant_svd(F)
    R = U @ V.transpose(-1, -2)
    trS = S.sum(-1)
    psi = mu * ((S - 1.0) ** 2).sum(-1) + 0.5 * lam * (trS - 3.0) ** 2
    P = 2.0 * mu[..., None, None] * (F - R) + (lam * (trS - 3.0))[..., None, None] * R
    H = None
    if tangent:
        # dR/dF = sum_i l_i t_i t_i^T over the three "twist" modes t_i = U K_i V^T / sqrt(2),
        # l_i = 2 / (s_a + s_b) (Kim & Eberle, Dynamic Deformables, SIGGRAPH course 2020, ch. 5)
        z = torch.zeros(3, 3, dtype=F.dtype, device=F.device)
        dRdF = torch.zeros(*F.shape[:-2], 9, 9, dtype=F.dtype, device=F.device)
        floor = torch.finfo(F.dtype).eps ** 0.5
        for a, b in ((0, 1), (1, 2), (0, 2)):
            K = z.clone()
            K[a, b], K[b, a] = -1.0 / math.sqrt(2.0), 1.0 / math.sqrt(2.0)
            T = U @ K @ V.transpose(-1, -2)
            den = S[..., a] + S[..., b]
            den = torch.where(den.abs() < floor, torch.full_like(den, floor), den)
            dRdF = dRdF + (2.0 / den)[..., None, None] * _outer(T, T)
        H = (2.0 * mu[..., None, None] * (_eye9(F) - dRdF) + lam[..., None, None] * _outer(R, R)
             + (lam * (trS - 3.0))[..., None, None] * dRdF)
    return MaterialResponse(psi, P, H)


_IMPL = {"linear": _linear, "corotational": _corotational, "neo_hookean": _neo_hookean}


def material_response(
    F: torch.Tensor, mu, lam, *, material: MaterialName = "neo_hookean", tangent: bool = False
) -> MaterialResponse:
    """Energy density, first Piola-Kirchhoff stress and (optionally) tangent.

    Args:
        F: (..., 3, 3) deformation gradients (J = det F > 0 for ``neo_hookean``).
        mu, lam: Lame parameters [Pa], floats or tensors broadcastable to F.shape[:-2].
        material: "linear", "corotational" or "neo_hookean".
        tangent: also return dP/dF as (..., 9, 9) over row-major vec(F).

    Returns:
        MaterialResponse(psi (...,), P (..., 3, 3), dPdF (..., 9, 9) or None).

    Example:
        >>> F = torch.eye(3, dtype=torch.float64).expand(2, 3, 3)
        >>> r = material_response(F, 1000.0, 4000.0, tangent=True)
        >>> r.psi.shape, r.P.abs().max().item(), r.dPdF.shape
        (torch.Size([2]), 0.0, torch.Size([2, 9, 9]))
    """
    if material not in _IMPL:
        raise ValueError(f"material: expected one of {MATERIALS}, got {material!r}")
    batch = F.shape[:-2]
    mu = torch.as_tensor(mu, dtype=F.dtype, device=F.device).expand(batch)
    lam = torch.as_tensor(lam, dtype=F.dtype, device=F.device).expand(batch)
    return _IMPL[material](F, mu, lam, tangent)


def project_psd(H: torch.Tensor, floor: float = 0.0) -> torch.Tensor:
    """Clamp the eigenvalues of symmetric (..., n, n) matrices at ``floor`` (PSD projection)."""
    w, Q = torch.linalg.eigh(0.5 * (H + H.transpose(-1, -2)))
    return (Q * w.clamp_min(floor)[..., None, :]) @ Q.transpose(-1, -2)


def element_gradients(rest: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Rest-shape quantities of P1 tets.

    Args:
        rest: (T, 4, 3) rest positions of each tet's nodes.

    Returns:
        Dm_inv (T, 3, 3), volume (T,), grad (T, 4, 3) shape-function gradients g_a
        (F_ij = sum_a x_ai g_aj).
    """
    Dm = (rest[:, 1:] - rest[:, :1]).transpose(-1, -2)  # columns x_a - x_0
    Dm_inv = inv3(Dm)
    vol = det3(Dm) / 6.0
    grad = torch.cat([-Dm_inv.sum(-2, keepdim=True), Dm_inv], -2)
    return Dm_inv, vol, grad


def deformation_gradient(x: torch.Tensor, Dm_inv: torch.Tensor) -> torch.Tensor:
    """F = Ds Dm^-1 for element positions x (..., T, 4, 3) -> (..., T, 3, 3)."""
    return (x[..., 1:, :] - x[..., :1, :]).transpose(-1, -2) @ Dm_inv


def strain_matrix(grad: torch.Tensor) -> torch.Tensor:
    """B (T, 9, 12) with vec(F) = B vec(x_e) (x_e row-major (4, 3), vec(F) row-major)."""
    T = grad.shape[0]
    B = grad.new_zeros(T, 3, 3, 4, 3)  # [i, j, a, k] = d_ik g_aj
    for i in range(3):
        B[:, i, :, :, i] = grad.transpose(-1, -2)
    return B.reshape(T, 9, 12)


def element_forces(P: torch.Tensor, vol: torch.Tensor, grad: torch.Tensor) -> torch.Tensor:
    """Internal nodal forces dE/dx of each tet: (..., T, 3, 3) -> (..., T, 4, 3)."""
    return vol[..., None, None] * (grad @ P.transpose(-1, -2))


def element_stiffness(H: torch.Tensor, vol: torch.Tensor, B: torch.Tensor) -> torch.Tensor:
    """Element stiffness V B^T H B: (..., T, 9, 9) -> (..., T, 12, 12)."""
    return vol[..., None, None] * (B.transpose(-1, -2) @ H @ B)
