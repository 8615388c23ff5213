"""Kelvin fundamental solutions of isotropic linear elasticity (2D plane strain/stress and 3D).

Conventions (method.md section 5): ``r = x - xi`` points from the source (collocation or
interior) point ``xi`` to the field point ``x`` on the boundary, ``n`` is the outward unit
normal at ``x``. ``U_ij`` is the displacement in direction ``i`` at ``x`` due to a unit point
force in direction ``j`` at ``xi`` (symmetric). ``T_ij`` is the traction in direction ``j`` at
``x``, on a surface with normal ``n``, due to a unit point force in direction ``i`` at ``xi``
(Brebbia and Dominguez's p*_lk, the index order of ``T u`` below). Somigliana:
``c u(xi) + int T u dG = int U t dG``.

Every kernel is affine in a function of nu once mu = 1 (the **parts** functions):

    U = [(3 - 4 nu) U_a + U_b] / (mu (1 - nu)),   T = [(1 - 2 nu) T_a + T_b] / (1 - nu)

which the assembly uses to pre-integrate a geometry once for all nu. Plane stress replaces nu
by nu / (1 + nu) (:func:`effective_nu`). The gradient kernels differentiate with respect to
the **source** point ``xi`` (what the interior displacement gradient needs), last index ``k``.
"""

from __future__ import annotations

import math
from typing import Literal

import torch
from torch import Tensor, nn

from .._checks import ShapeError, check_finite, check_shape

__all__ = [
    "effective_nu",
    "kelvin_displacement",
    "kelvin_traction",
    "kelvin_displacement_parts",
    "kelvin_traction_parts",
    "kelvin_displacement_gradient",
    "kelvin_traction_gradient",
    "kelvin_displacement_gradient_parts",
    "kelvin_traction_gradient_parts",
    "KelvinDisplacement",
    "KelvinTraction",
]

Plane = Literal["strain", "stress"]


def effective_nu(nu, plane: Plane = "strain"):
    """Poisson's ratio to use in the plane-strain formulas: nu, or nu / (1 + nu) for plane stress."""
    if plane == "strain":
        return nu
    if plane == "stress":
        return nu / (1 + nu)
    raise ValueError(f"plane: expected 'strain' or 'stress', got {plane!r}")


def _unit(r: Tensor) -> tuple[Tensor, Tensor]:
    dist = torch.linalg.vector_norm(r, dim=-1, keepdim=True)
    return dist[..., 0], r / dist


def _eye(d: int, like: Tensor) -> Tensor:
    return torch.eye(d, dtype=like.dtype, device=like.device)


def kelvin_displacement_parts(r: Tensor) -> tuple[Tensor, Tensor]:
    """The nu-free parts of U for mu = 1: ``U = [(3-4nu) U_a + U_b] / (1-nu)``.

    Args:
        r: (..., d) with d = 2 or 3, ``x - xi``, nonzero.

    Returns:
        (U_a, U_b), each (..., d, d). 2D: U_a = ln(1/r) I / (8 pi), U_b = r'r'^T / (8 pi);
        3D: U_a = I / (16 pi r), U_b = r'r'^T / (16 pi r).
    """
    d = r.shape[-1]
    dist, ru = _unit(r)
    eye = _eye(d, r)
    outer = ru[..., :, None] * ru[..., None, :]
    if d == 2:
        c = 1.0 / (8 * math.pi)
        ua = (-c * torch.log(dist))[..., None, None] * eye
        ub = c * outer
    else:
        c = (1.0 / (16 * math.pi)) / dist
        ua = c[..., None, None] * eye
        ub = c[..., None, None] * outer
    return ua, ub


def kelvin_traction_parts(r: Tensor, n: Tensor) -> tuple[Tensor, Tensor]:
    """The nu-free parts of T: ``T = [(1-2nu) T_a + T_b] / (1-nu)``.

    Args:
        r: (..., d), ``x - xi``, nonzero.
        n: (..., d) outward unit normal at ``x``.

    Returns:
        (T_a, T_b), each (..., d, d), with k0 = 1/(4 pi) (2D) or 1/(8 pi) (3D):
        T_a = -k0 / r^(d-1) [dr/dn I - (r' n^T - n r'^T)], T_b = -k0 d dr/dn r' r'^T / r^(d-1).
    """
    d = r.shape[-1]
    dist, ru = _unit(r)
    eye = _eye(d, r)
    k0 = 1.0 / (4 * math.pi) if d == 2 else 1.0 / (8 * math.pi)
    s = (ru * n).sum(-1)
    scale = (-k0 / dist ** (d - 1))[..., None, None]
    rn = ru[..., :, None] * n[..., None, :]
    ta = scale * (s[..., None, None] * eye - (rn - rn.transpose(-1, -2)))
    tb = scale * (d * s)[..., None, None] * (ru[..., :, None] * ru[..., None, :])
    return ta, tb


def kelvin_displacement_gradient_parts(r: Tensor) -> tuple[Tensor, Tensor]:
    """Parts of ``dU_ij / dxi_k`` (derivative with respect to the source point), mu = 1.

    Args:
        r: (..., d), ``x - xi``.

    Returns:
        (dU_a, dU_b), each (..., d, d, d) indexed [i, j, k].
    """
    d = r.shape[-1]
    dist, ru = _unit(r)
    eye = _eye(d, r)
    c = (1.0 / (8 * math.pi) if d == 2 else 1.0 / (16 * math.pi)) / dist ** (d - 1)
    c = c[..., None, None, None]
    # d/dr_k; the source derivative is its negative (r = x - xi)
    dua = -c * eye[:, :, None] * ru[..., None, None, :]
    dub = c * (
        eye[:, None, :] * ru[..., None, :, None]
        + eye[None, :, :] * ru[..., :, None, None]
        - d * ru[..., :, None, None] * ru[..., None, :, None] * ru[..., None, None, :]
    )
    return -dua, -dub


def kelvin_traction_gradient_parts(r: Tensor, n: Tensor) -> tuple[Tensor, Tensor]:
    """Parts of ``dT_ij / dxi_k`` (derivative with respect to the source point).

    Args:
        r: (..., d), ``x - xi``.
        n: (..., d) unit normal at ``x``.

    Returns:
        (dT_a, dT_b), each (..., d, d, d) indexed [i, j, k].
    """
    d = r.shape[-1]
    dist, ru = _unit(r)
    eye = _eye(d, r)
    k0 = 1.0 / (4 * math.pi) if d == 2 else 1.0 / (8 * math.pi)
    s = (ru * n).sum(-1)[..., None, None, None]
    scale = (-k0 / dist**d)[..., None, None, None]
    ri = ru[..., :, None, None]
    rj = ru[..., None, :, None]
    rk = ru[..., None, None, :]
    ni = n[..., :, None, None]
    nj = n[..., None, :, None]
    nk = n[..., None, None, :]
    dik = eye[:, None, :]
    djk = eye[None, :, :]
    dij = eye[:, :, None]
    # derivatives of T_a, T_b with respect to r_k (method.md kernels written in r, not r')
    dta = dij * (nk - d * s * rk) - ((dik * nj - djk * ni) - d * (ri * nj - rj * ni) * rk)
    dtb = d * (nk * ri * rj + s * (dik * rj + ri * djk) - (d + 2) * s * ri * rj * rk)
    return -scale * dta, -scale * dtb


def _nu_tensor(nu, like: Tensor, name: str = "nu") -> Tensor:
    nu = torch.as_tensor(nu, dtype=like.dtype, device=like.device)
    if not bool(torch.isfinite(nu).all()) or bool(((nu < 0) | (nu >= 0.5)).any()):
        raise ValueError(f"{name}: expected values in [0, 0.5), got {nu.detach().cpu().tolist()}")
    return nu


def _check_r(r: Tensor, n: Tensor | None = None) -> None:
    check_shape(r, ["*", "2|3"], "r")
    check_finite(r, "r")
    if bool((torch.linalg.vector_norm(r, dim=-1) == 0).any()):
        raise ShapeError("r: expected nonzero distances (the kernels are singular at r = 0), got r = 0")
    if n is not None:
        check_shape(n, ["*", r.shape[-1]], "n")
        check_finite(n, "n")


def _expand_nu(nu: Tensor, nd_out: int) -> Tensor:
    # nu broadcasts against the leading dims of r: append singleton dims for the matrix indices
    return nu.reshape(nu.shape + (1,) * nd_out)


def kelvin_displacement(r: Tensor, nu, *, mu=1.0, plane: Plane = "strain") -> Tensor:
    """Kelvin displacement kernel U (method.md section 5).

    Args:
        r: (..., d), d = 2 (plane strain/stress) or 3, ``x - xi``, nonzero.
        nu: Poisson's ratio in [0, 0.5): float or tensor broadcastable to ``r.shape[:-1]``.
        mu: shear modulus (float or tensor broadcastable to ``r.shape[:-1]``).
        plane: "strain" or "stress" (2D only; nu -> nu / (1 + nu)).

    Returns:
        (..., d, d).

    Example:
        >>> U = kelvin_displacement(torch.tensor([[2.0, 0.0]], dtype=torch.float64), 0.25)
        >>> U.shape
        torch.Size([1, 2, 2])
    """
    _check_r(r)
    nu = effective_nu(_nu_tensor(nu, r), plane)
    mu = torch.as_tensor(mu, dtype=r.dtype, device=r.device)
    ua, ub = kelvin_displacement_parts(r)
    nu, mu = _expand_nu(nu, 2), _expand_nu(mu, 2)
    return ((3 - 4 * nu) * ua + ub) / (mu * (1 - nu))


def kelvin_traction(r: Tensor, n: Tensor, nu, *, plane: Plane = "strain") -> Tensor:
    """Kelvin traction kernel T (method.md section 5); independent of mu.

    Args:
        r: (..., d), ``x - xi``, nonzero.
        n: (..., d) outward unit normal at ``x``.
        nu: Poisson's ratio in [0, 0.5), float or tensor broadcastable to ``r.shape[:-1]``.
        plane: "strain" or "stress" (2D).

    Returns:
        (..., d, d).
    """
    _check_r(r, n)
    nu = _expand_nu(effective_nu(_nu_tensor(nu, r), plane), 2)
    ta, tb = kelvin_traction_parts(r, n)
    return ((1 - 2 * nu) * ta + tb) / (1 - nu)


def kelvin_displacement_gradient(r: Tensor, nu, *, mu=1.0, plane: Plane = "strain") -> Tensor:
    """``dU_ij / dxi_k``, the derivative of U with respect to the source point: (..., d, d, d)."""
    _check_r(r)
    nu = _expand_nu(effective_nu(_nu_tensor(nu, r), plane), 3)
    mu = _expand_nu(torch.as_tensor(mu, dtype=r.dtype, device=r.device), 3)
    a, b = kelvin_displacement_gradient_parts(r)
    return ((3 - 4 * nu) * a + b) / (mu * (1 - nu))


def kelvin_traction_gradient(r: Tensor, n: Tensor, nu, *, plane: Plane = "strain") -> Tensor:
    """``dT_ij / dxi_k``, the derivative of T with respect to the source point: (..., d, d, d)."""
    _check_r(r, n)
    nu = _expand_nu(effective_nu(_nu_tensor(nu, r), plane), 3)
    a, b = kelvin_traction_gradient_parts(r, n)
    return ((1 - 2 * nu) * a + b) / (1 - nu)


class KelvinDisplacement(nn.Module):
    """Module twin of :func:`kelvin_displacement` holding nu, mu and the plane option.

    Example:
        >>> KelvinDisplacement(0.3)(torch.ones(5, 3, dtype=torch.float64)).shape
        torch.Size([5, 3, 3])
    """

    def __init__(self, nu: float = 0.4, *, mu: float = 1.0, plane: Plane = "strain") -> None:
        super().__init__()
        effective_nu(nu, plane)
        self.nu, self.mu, self.plane = float(nu), float(mu), plane

    def forward(self, r: Tensor) -> Tensor:
        return kelvin_displacement(r, self.nu, mu=self.mu, plane=self.plane)

    def extra_repr(self) -> str:
        return f"nu={self.nu}, mu={self.mu}, plane={self.plane!r}"


class KelvinTraction(nn.Module):
    """Module twin of :func:`kelvin_traction`: ``forward(r (..., d), n (..., d)) -> (..., d, d)``."""

    def __init__(self, nu: float = 0.4, *, plane: Plane = "strain") -> None:
        super().__init__()
        effective_nu(nu, plane)
        self.nu, self.plane = float(nu), plane

    def forward(self, r: Tensor, n: Tensor) -> Tensor:
        return kelvin_traction(r, n, self.nu, plane=self.plane)

    def extra_repr(self) -> str:
        return f"nu={self.nu}, plane={self.plane!r}"
