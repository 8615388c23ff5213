"""Integrals of the Kelvin kernel parts over every (point, element) pair, as matrices.

Dispatches by element kind: 2D straight segments in closed form (:mod:`.segments2d`), 3D
faces and 3D line elements by Gauss-Legendre with adaptive near-pair refinement and exact
singular self terms (:mod:`.gauss_pairs`). Points and elements are assembled point-major
(rows [p, i], columns [e, j]).
"""

from __future__ import annotations

import torch
from torch import Tensor

from .boundary import Boundary
from .distance import check_clearance, point_element_distance
from .gauss_pairs import gauss_integrals, self_terms
from .segments2d import segment_integrals, segment_integrals_all, segment_integrals_gradient

__all__ = ["integrate", "integrate_all", "point_element_distance", "to_matrix"]


def to_matrix(blocks: Tensor) -> Tensor:
    """(B, P, E, d, d) -> (B, P*d, E*d), point-major rows and columns."""
    B, P, E, d, _ = blocks.shape
    return blocks.permute(0, 1, 3, 2, 4).reshape(B, P * d, E * d)


def integrate(
    points: Tensor,
    bnd: Boundary,
    *,
    collocation: bool,
    gradient: bool = False,
    curve_radius: Tensor | None = None,
    min_distance: float = 1e-3,
) -> dict[str, Tensor]:
    """Integrals of the kernel parts of every (point, element) pair, as matrices.

    Args:
        points: (B, P, d) source points; with ``collocation`` they must be the element
            centroids (P = E) and the self pairs get the exact singular treatment.
        bnd: the boundary.
        gradient: also integrate the source-point derivatives of the kernels.
        curve_radius: (B,) rod radius for 3D polylines (self terms).
        min_distance: interior points closer than ``min_distance`` times the element diameter to
            an active element raise ValueError.

    Returns:
        dict with "Ua", "Ub", "Ta", "Tb" of shape (B, P*d, E*d) (point-major rows and columns;
        T parts zero for space curves) and, with ``gradient``, "dUa", "dUb", "dTa", "dTb" of
        shape (B, P*d*d, E*d) with rows [p, i, k] (k the derivative direction) and columns
        [e, j]. Columns of inactive elements are zero.
    """
    B, P, d = points.shape
    E = bnd.num_elements
    kind = bnd.element_kind
    dev = points.device
    has_t = not bnd.is_space_curve
    X = bnd.element_nodes()
    orient = bnd.orientation
    h = bnd.diameters()
    dist = None
    if not collocation:
        dist = check_clearance(points, bnd, min_distance)
    names = ["Ua", "Ub", "Ta", "Tb"]
    gnames = ["dUa", "dUb", "dTa", "dTb"]
    out: dict[str, Tensor] = {}
    if kind == "segment" and d == 2:
        vals = segment_integrals(points, X, orient, collocation)
        out.update(zip(names, vals, strict=True))
        if gradient:
            out.update(zip(gnames, segment_integrals_gradient(points, X, orient), strict=True))
    else:
        out = gauss_integrals(points, bnd, X, orient, h, dist, collocation, gradient, has_t)
        if collocation:  # overwrite the self blocks (placeholders) with the singular terms
            ua, ub, ta = self_terms(bnd, curve_radius)
            ar = torch.arange(E, device=dev)
            selfs = {"Ua": ua, "Ub": ub, "Ta": 0.0 if ta is None else ta, "Tb": 0.0}
            for key, v in selfs.items():
                if key in out:  # [:, ar, :, ar, :] indexes as (E, B, d, d)
                    out[key].view(B, P, d, E, d)[:, ar, :, ar, :] = (
                        v if isinstance(v, float) else v.transpose(0, 1))
        for key in gnames:
            if key in out:  # (B, P, E, i, j, k) -> rows [p, i, k], columns [e, j]
                out[key] = out[key].permute(0, 1, 3, 5, 2, 4).reshape(B, P * d * d, E * d)
    if not bool(bnd.element_mask.all()):
        keep = bnd.element_mask[:, None, :, None]
        for key in list(out):
            v = out[key]
            out[key] = torch.where(keep, v.reshape(B, -1, E, d), 0.0).reshape(v.shape)
    if not has_t:
        out["Ta"] = torch.zeros_like(out["Ua"])
        out["Tb"] = torch.zeros_like(out["Ua"])
        if gradient:
            out["dTa"] = torch.zeros_like(out["dUa"])
            out["dTb"] = torch.zeros_like(out["dUa"])
    return out


def integrate_all(
    points: Tensor,
    bnd: Boundary,
    *,
    gradient: bool = False,
    curve_radius: Tensor | None = None,
    min_distance: float = 1e-3,
) -> tuple[dict[str, Tensor], dict[str, Tensor]]:
    """:func:`integrate` at the collocation points (the centroids) and at ``points`` (B, M, d):
    (collocation dict, interior dict). 2D segments do both in one closed-form pass."""
    if not (bnd.element_kind == "segment" and bnd.dim == 2):
        col = integrate(bnd.centroids(), bnd, collocation=True, curve_radius=curve_radius)
        inner = integrate(points, bnd, collocation=False, gradient=gradient,
                          min_distance=min_distance)
        return col, inner
    return segment_integrals_all(points, bnd, gradient=gradient, min_distance=min_distance)
