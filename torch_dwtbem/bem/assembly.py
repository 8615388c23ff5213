"""Vectorised integration of the Kelvin kernel parts over boundary elements.

For every (source point, element) pair the integrals of the nu-free kernel parts
(:mod:`torch_dwtbem.bem.kernels`) are computed with a composite Gauss-Legendre rule whose
subdivision level grows as the point approaches the element (level k splits the element into
2^k segments / 4^k faces; k = ceil(log2(c h / dist)), h the element diameter). Pairs are
grouped by level and evaluated in chunks: no Python loop over elements.

Singular self terms (collocation at the element's own centroid), method.md section 5:

- 2D segment of length L, tangent t: int U_a = L (1 - ln(L/2)) I / (8 pi),
  int U_b = L t t^T / (8 pi); the principal value of T over a straight segment at its midpoint
  is zero, the free term 1/2 I is added by the caller.
- 3D flat face: polar integration about the centroid, per sub-triangle (centroid, edge):
  int dA / r = h [asinh(tan phi2) - asinh(tan phi1)] in closed form, the r'r'^T / r part and the
  principal value of T (only the (r' n^T - n r'^T) / r^2 term survives on a flat face; its
  finite part is int (e n^T - n e^T) ln R(phi) dphi) by Gauss-Legendre in the angle.
- 3D line element (space curve as a thin rod of radius a): the kernel is averaged over the
  rod's cross-section circle, r = sqrt(s^2 + a^2), integrated in closed form.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from .boundary import Boundary
from .kernels import (
    kelvin_displacement_gradient_parts,
    kelvin_displacement_parts,
    kelvin_traction_gradient_parts,
    kelvin_traction_parts,
)
from .quadrature import gauss_legendre, rule, shape_functions

__all__ = ["integrate", "point_element_distance", "to_matrix"]

# base points per (sub)element, subdivision constant c and maximum level per element kind
_BASE = {"segment": 6, "triangle": 3, "quad": 3}
_C = {"segment": 2.0, "triangle": 1.5, "quad": 1.5}
_LMAX = {"segment": 11, "triangle": 5, "quad": 5}
_CHUNK = 1 << 22  # scalar entries per chunk of kernel evaluations


def point_element_distance(points: Tensor, bnd: Boundary) -> Tensor:
    """(B, P, E) distance from each point (B, P, d) to each element (exact for segments; the
    nearest of nodes, edge midpoints, centroid and in-face projection for faces)."""
    x = bnd.element_nodes()
    if bnd.element_kind == "segment":
        a, b = x[:, None, :, 0], x[:, None, :, 1]
        p = points[:, :, None]
        ab = b - a
        s = ((p - a) * ab).sum(-1) / (ab * ab).sum(-1).clamp_min(torch.finfo(x.dtype).tiny)
        foot = a + s.clamp(0, 1)[..., None] * ab
        return (p - foot).norm(dim=-1)
    k = x.shape[2]
    mids = (x + torch.roll(x, -1, 2)) / 2
    samples = torch.cat([x, mids, x.mean(2, keepdim=True)], 2)  # (B, E, S, 3)
    dist = (points[:, :, None, None] - samples[:, None]).norm(dim=-1).amin(-1)
    # distance to the plane when the projection falls inside (convex faces, fan test)
    c = x.mean(2)
    nrm = torch.linalg.cross(x[:, :, 1 % k] - x[:, :, 0], x[:, :, 2 % k] - x[:, :, 0])
    nrm = nrm / nrm.norm(dim=-1, keepdim=True)
    rel = points[:, :, None] - c[:, None]
    h = (rel * nrm[:, None]).sum(-1)
    proj = points[:, :, None] - h[..., None] * nrm[:, None]
    inside = torch.ones_like(h, dtype=torch.bool)
    for m in range(k):
        e = x[:, :, (m + 1) % k] - x[:, :, m]
        w = proj - x[:, None, :, m]
        inside &= (torch.linalg.cross(e[:, None].expand_as(w), w) * nrm[:, None]).sum(-1) >= 0
    return torch.where(inside, torch.minimum(dist, h.abs()), dist)


def to_matrix(blocks: Tensor) -> Tensor:
    """(B, P, E, d, d) -> (B, P*d, E*d), point-major rows and columns."""
    B, P, E, d, _ = blocks.shape
    return blocks.permute(0, 1, 3, 2, 4).reshape(B, P * d, E * d)


def _normals_and_jac(kind: str, tang: Tensor, orient: Tensor, d: int):
    if kind == "segment":
        t = tang[..., 0]
        jac = t.norm(dim=-1)
        if d == 2:
            n = torch.stack([t[..., 1], -t[..., 0]], -1) / jac[..., None] * orient[:, None, None]
        else:
            n = None
        return n, jac
    cr = torch.linalg.cross(tang[..., 0], tang[..., 1])
    jac = cr.norm(dim=-1)
    return cr / jac[..., None] * orient[:, None, None], jac


def integrate(
    points: Tensor,
    bnd: Boundary,
    *,
    collocation: bool,
    gradient: bool = False,
    curve_radius: Tensor | None = None,
    min_distance: float = 1e-3,
) -> dict[str, Tensor]:
    """Integrals of the kernel parts of every (point, element) pair.

    Args:
        points: (B, P, d) source points; with ``collocation`` they must be the element
            centroids (P = E) and the self pairs get the exact singular treatment.
        bnd: the boundary.
        gradient: also integrate the source-point derivatives of the kernels.
        curve_radius: (B,) rod radius for 3D polylines (self terms).
        min_distance: interior points closer than ``min_distance`` times the element diameter to
            an active element raise ValueError.

    Returns:
        dict with "Ua", "Ub", "Ta", "Tb" of shape (B, P, E, d, d) (T parts zero for space
        curves) and, with ``gradient``, "dUa", "dUb", "dTa", "dTb" of shape (B, P, E, d, d, d)
        indexed [i, j, k] with k the derivative direction. Inactive elements give zeros.
    """
    B, P, d = points.shape
    E = bnd.num_elements
    kind = bnd.element_kind
    dtype, dev = points.dtype, points.device
    has_t = not bnd.is_space_curve
    X = bnd.element_nodes()
    h = bnd.diameters()
    dist = point_element_distance(points, bnd)
    tiny = torch.finfo(dtype).tiny
    level = torch.ceil(torch.log2(_C[kind] * h[:, None] / dist.clamp_min(tiny)))
    level = level.clamp(0, _LMAX[kind]).to(torch.int64)
    active = bnd.element_mask[:, None, :].expand(B, P, E)
    if collocation:
        eye = torch.eye(E, dtype=torch.bool, device=dev)[None]
        level = torch.where(eye, -1, level)
    else:
        near = (dist < min_distance * h[:, None]) & active
        if bool(near.any()):
            b, p, e = [int(v) for v in torch.nonzero(near)[0]]
            raise ValueError(
                f"points: expected interior points away from the boundary, got point {p} of scene "
                f"{b} at distance {float(dist[b, p, e]):.3g} from element {e} (size "
                f"{float(h[b, e]):.3g}); move it inside the body by at least "
                f"{min_distance:g} element sizes"
            )
    level = torch.where(active, level, -1)

    names = ["Ua", "Ub"] + (["Ta", "Tb"] if has_t else [])
    out = {k: torch.zeros(B * P * E, d, d, dtype=dtype, device=dev) for k in names}
    if not has_t:
        out["Ta"] = torch.zeros(B, P, E, d, d, dtype=dtype, device=dev)
        out["Tb"] = torch.zeros(B, P, E, d, d, dtype=dtype, device=dev)
    gnames = []
    if gradient:
        gnames = ["dUa", "dUb"] + (["dTa", "dTb"] if has_t else [])
        for k in gnames:
            out[k] = torch.zeros(B * P * E, d, d, d, dtype=dtype, device=dev)
    flat_level = level.reshape(-1)
    orient = bnd.orientation
    present = torch.bincount((flat_level + 1).clamp_min(0), minlength=_LMAX[kind] + 2)
    for lev in range(_LMAX[kind] + 1):
        if int(present[lev + 1]) == 0:
            continue
        idx = torch.nonzero(flat_level == lev)[:, 0]
        xi, w = rule(kind, _BASE[kind], lev, dtype=dtype, device=dev)
        N, dN = shape_functions(kind, xi)
        Q = w.shape[0]
        per = max(1, _CHUNK // (Q * d ** (3 if gradient else 2) * (2 * len(names))))
        for start in range(0, idx.numel(), per):
            sel = idx[start:start + per]
            b = sel // (P * E)
            p = (sel // E) % P
            e = sel % E
            xe = X[b, e]  # (K, k, d)
            xq = torch.einsum("qk,Kkd->Kqd", N, xe)
            tang = torch.einsum("qkp,Kkd->Kqdp", dN, xe)
            n, jac = _normals_and_jac(kind, tang, orient[b, e], d)
            wj = w[None] * jac
            r = xq - points[b, p][:, None]
            ua, ub = kelvin_displacement_parts(r)
            out["Ua"][sel] = torch.einsum("Kq,Kqij->Kij", wj, ua)
            out["Ub"][sel] = torch.einsum("Kq,Kqij->Kij", wj, ub)
            if has_t:
                ta, tb = kelvin_traction_parts(r, n)
                out["Ta"][sel] = torch.einsum("Kq,Kqij->Kij", wj, ta)
                out["Tb"][sel] = torch.einsum("Kq,Kqij->Kij", wj, tb)
            if gradient:
                dua, dub = kelvin_displacement_gradient_parts(r)
                out["dUa"][sel] = torch.einsum("Kq,Kqijk->Kijk", wj, dua)
                out["dUb"][sel] = torch.einsum("Kq,Kqijk->Kijk", wj, dub)
                if has_t:
                    dta, dtb = kelvin_traction_gradient_parts(r, n)
                    out["dTa"][sel] = torch.einsum("Kq,Kqijk->Kijk", wj, dta)
                    out["dTb"][sel] = torch.einsum("Kq,Kqijk->Kijk", wj, dtb)
    for k in names + gnames:
        out[k] = out[k].reshape((B, P, E) + out[k].shape[1:])
    if gradient and not has_t:
        out["dTa"] = torch.zeros(B, P, E, d, d, d, dtype=dtype, device=dev)
        out["dTb"] = torch.zeros_like(out["dTa"])
    if collocation:
        ua, ub, ta = _self_terms(bnd, curve_radius)
        ar = torch.arange(E, device=dev)
        m = bnd.element_mask[..., None, None].to(dtype)
        out["Ua"][:, ar, ar] = ua * m
        out["Ub"][:, ar, ar] = ub * m
        if ta is not None:
            out["Ta"][:, ar, ar] = ta * m
    return out


def _self_terms(bnd: Boundary, curve_radius: Tensor | None):
    """Self integrals (B, E, d, d): U_a, U_b, and the principal value of T_a (or None)."""
    X = bnd.element_nodes()
    d = bnd.dim
    eye = torch.eye(d, dtype=X.dtype, device=X.device)
    if bnd.element_kind == "segment":
        t = X[:, :, 1] - X[:, :, 0]
        L = t.norm(dim=-1)
        t = t / L[..., None]
        tt = t[..., :, None] * t[..., None, :]
        if d == 2:
            c = L / (8 * math.pi)
            ua = (c * (1 - torch.log(L / 2)))[..., None, None] * eye
            ub = c[..., None, None] * tt
            return ua, ub, None
        # rod of radius a: kernel averaged over the cross-section circle, r^2 = s^2 + a^2
        a = curve_radius[:, None]
        half = L / 2
        root = torch.sqrt(half**2 + a**2)
        i0 = 2 * torch.asinh(half / a)  # int ds / r
        i2 = 2 * half / root  # int a^2 ds / r^3
        c = 1 / (16 * math.pi)
        ua = (c * i0)[..., None, None] * eye
        ub = c * ((i0 - i2)[..., None, None] * tt + (i2 / 2)[..., None, None] * (eye - tt))
        return ua, ub, None
    # flat faces: polar integration about the centroid
    k = X.shape[2]
    c = X.mean(2)
    if k == 3:
        nrm = torch.linalg.cross(X[:, :, 1] - X[:, :, 0], X[:, :, 2] - X[:, :, 0])
    else:
        nrm = torch.linalg.cross(X[:, :, 2] - X[:, :, 0], X[:, :, 3] - X[:, :, 1])
    nrm = nrm / nrm.norm(dim=-1, keepdim=True) * bnd.orientation[..., None]
    gq, gw = gauss_legendre(16, dtype=X.dtype, device=X.device)
    ua = torch.zeros(X.shape[:2] + (3, 3), dtype=X.dtype, device=X.device)
    ub = torch.zeros_like(ua)
    ta = torch.zeros_like(ua)
    for m in range(k):  # loop over the 3 or 4 edges of every face at once
        v1, v2 = X[:, :, m] - c, X[:, :, (m + 1) % k] - c
        et = v2 - v1
        et = et / et.norm(dim=-1, keepdim=True)
        foot = v1 - (v1 * et).sum(-1, keepdim=True) * et
        hh = foot.norm(dim=-1)
        eh = foot / hh[..., None]
        p1 = torch.atan2((v1 * et).sum(-1), hh)
        p2 = torch.atan2((v2 * et).sum(-1), hh)
        ua = ua + (hh * (torch.asinh(torch.tan(p2)) - torch.asinh(torch.tan(p1))))[..., None, None] * eye
        phi = p1[..., None] + (p2 - p1)[..., None] * gq  # (B, E, q)
        wq = (p2 - p1)[..., None] * gw
        e = torch.cos(phi)[..., None] * eh[..., None, :] + torch.sin(phi)[..., None] * et[..., None, :]
        R = hh[..., None] / torch.cos(phi)
        ub = ub + torch.einsum("beq,beqi,beqj->beij", wq * R, e, e)
        en = e[..., :, None] * nrm[:, :, None, None, :]
        ta = ta + torch.einsum("beq,beqij->beij", wq * torch.log(R), en - en.transpose(-1, -2))
    return ua / (16 * math.pi), ub / (16 * math.pi), ta / (8 * math.pi)
