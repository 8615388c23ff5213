"""Gauss-Legendre integration of the 3D Kelvin kernel parts over (point, element) pairs.

3D faces and 3D line elements: Gauss-Legendre on the whole batch of pairs with the base rule,
then only the near pairs (an interior or collocation point within about one element) are
gathered (by level) and re-integrated with a composite rule whose subdivision level grows as
the point approaches the element (level k splits the element into 2^k segments / 4^k faces;
k = ceil(log2(c h / dist)), h the element diameter).

Singular self terms in 3D (collocation at the element's own centroid), method.md section 5:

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
from .distance import pair_distance
from .kernels import (
    kelvin_displacement_gradient_parts,
    kelvin_traction_gradient_parts,
)
from .quadrature import cached_rule, gauss_legendre

__all__ = ["gauss_integrals", "self_terms"]

# base points per (sub)element, subdivision constant c and maximum level per element kind
_BASE = {"segment": 6, "triangle": 3, "quad": 3}
_C = {"segment": 2.0, "triangle": 1.0, "quad": 1.0}
_LMAX = {"segment": 11, "triangle": 5, "quad": 5}
_CHUNK = 1 << 21  # quadrature points per chunk of near-pair kernel evaluations
_K3 = 1.0 / (8 * math.pi)  # traction prefactor, 3D


def _geometry(kind: str, xe: Tensor, N: Tensor, dN: Tensor, orient: Tensor, d: int):
    """Quadrature points (..., Q, d), normals (..., Q, d) or None and Jacobians (..., Q) of
    elements xe (..., k, d) for reference shape functions N (Q, k), dN (Q, k, p)."""
    xq = torch.einsum("qk,...kd->...qd", N, xe)
    tang = torch.einsum("qkp,...kd->...qdp", dN, xe)
    if kind == "segment":
        t = tang[..., 0]
        jac = t.norm(dim=-1)
        n = None
        if d == 2:
            n = torch.stack([t[..., 1], -t[..., 0]], -1) / jac[..., None] * orient[..., None, None]
        return xq, n, jac
    cr = torch.linalg.cross(tang[..., 0], tang[..., 1])
    jac = cr.norm(dim=-1)
    return xq, cr / jac[..., None] * orient[..., None, None], jac


def _moments(r: Tensor, wj: Tensor, n: Tensor | None):
    """Weighted sums over the last quadrature axis of the 3D kernel parts (mu = 1).

    r (K, Q, 3) = x - xi, wj (K, Q) weights x Jacobians, n (K, Q, 3) normals or None.
    Returns U_a, U_b, T_a, T_b, each (K, 3, 3) (T parts None without normals)."""
    r0, r1, r2 = r.unbind(-1)
    R2 = torch.addcmul(torch.addcmul(r0 * r0, r1, r1), r2, r2)
    a1 = wj * torch.rsqrt(R2)
    a3 = a1 / R2
    c16 = 1.0 / (16 * math.pi)
    eye = torch.eye(3, dtype=r.dtype, device=r.device)
    ra = r * a3[..., None]
    ua = (c16 * a1.sum(-1))[..., None, None] * eye
    raT = ra.transpose(-1, -2)
    ub = c16 * (raT @ r)
    if n is None:
        return ua, ub, None, None
    RN = raT @ n  # sum a3 r_i n_j
    s = torch.diagonal(RN, dim1=-2, dim2=-1).sum(-1)
    ta = -_K3 * (s[..., None, None] * eye - (RN - RN.transpose(-1, -2)))
    n0, n1, n2 = n.unbind(-1)
    rn = torch.addcmul(torch.addcmul(r0 * n0, r1, n1), r2, n2)
    tb = (-3 * _K3) * ((r * (a3 * rn / R2)[..., None]).transpose(-1, -2) @ r)
    return ua, ub, ta, tb


def _gradient_sums(r: Tensor, wj: Tensor, n: Tensor | None):
    """Weighted sums of the source-point derivative parts: (K, d, d, d) each (T None)."""
    dua, dub = kelvin_displacement_gradient_parts(r)
    out = [torch.einsum("Kq,Kqijk->Kijk", wj, dua), torch.einsum("Kq,Kqijk->Kijk", wj, dub)]
    if n is None:
        return out + [None, None]
    dta, dtb = kelvin_traction_gradient_parts(r, n)
    return out + [torch.einsum("Kq,Kqijk->Kijk", wj, dta), torch.einsum("Kq,Kqijk->Kijk", wj, dtb)]


def _gauss_pairs(kind, points, X, orient, b, p, e, level, gradient, has_t):
    """Integrals for the gathered pairs (b, p, e) (K,) with a level-``level`` composite rule."""
    d = points.shape[-1]
    xi, w, N, dN = cached_rule(kind, _BASE[kind], level, points.dtype, points.device)
    xq, n, jac = _geometry(kind, X[b, e], N, dN, orient[b, e], d)
    r = xq - points[b, p][:, None]
    wj = w * jac
    res = list(_moments(r, wj, n if has_t else None))
    if gradient:
        res += _gradient_sums(r, wj, n if has_t else None)
    return res


def gauss_integrals(points, bnd, X, orient, h, dist, collocation, gradient, has_t):
    """Base Gauss rule on every pair at once, then composite rules on the gathered near pairs."""
    B, P, d = points.shape
    E = bnd.num_elements
    kind = bnd.element_kind
    dtype, dev = points.dtype, points.device
    xi, w, N, dN = cached_rule(kind, _BASE[kind], 0, dtype, dev)
    xq, n, jac = _geometry(kind, X, N, dN, orient, d)  # (B, E, Q, d), (B, E, Q)
    Q = w.shape[0]
    wj = (w * jac)[:, None].expand(B, P, E, Q).reshape(-1, Q)
    r = (xq[:, None] - points[:, :, None, None]).reshape(-1, Q, d)
    nq = None if n is None or not has_t else n[:, None].expand(B, P, E, Q, d).reshape(-1, Q, d)
    if collocation:  # keep the (later overwritten) self pairs finite
        eye = torch.eye(E, dtype=torch.bool, device=dev)[None, :, :, None].expand(B, P, E, Q)
        r = torch.where(eye.reshape(-1, Q)[..., None], 1.0, r)
    res = list(_moments(r, wj, nq))
    if gradient:
        res += _gradient_sums(r, wj, nq)
    # near pairs: level = ceil(log2(c h / dist)) >= 1
    c = X.mean(2)
    rad = (X - c[:, :, None]).norm(dim=-1).amax(-1)  # (B, E)
    dc = (points[:, :, None] - c[:, None]).norm(dim=-1)
    cand = (dc - rad[:, None]) < _C[kind] * h[:, None]
    cand &= bnd.element_mask[:, None, :]
    if collocation:
        cand &= ~torch.eye(E, dtype=torch.bool, device=dev)[None]
    bi, pi, ei = torch.nonzero(cand, as_tuple=True)
    if bi.numel():
        dd = pair_distance(points[bi, pi], X[bi, ei]) if dist is None else dist[bi, pi, ei]
        need = _C[kind] * h[bi, ei] > dd  # the base rule is not enough: refine adaptively
        bi, pi, ei = bi[need], pi[need], ei[need]
    if bi.numel():
        tiny = torch.finfo(dtype).tiny
        lev = torch.ceil(torch.log2(_C[kind] * h[bi, ei] / dd[need].clamp_min(tiny)))
        lev = lev.clamp(1, _LMAX[kind]).to(torch.int64)
        flat = (bi * P + pi) * E + ei
        for level in torch.unique(lev).tolist():
            sel = torch.nonzero(lev == level)[:, 0]
            Qk = cached_rule(kind, _BASE[kind], level, dtype, dev)[1].shape[0]
            per = max(1, _CHUNK // Qk)
            for s in range(0, sel.numel(), per):
                j = sel[s:s + per]
                vals = _gauss_pairs(kind, points, X, orient, bi[j], pi[j], ei[j], level, gradient,
                                    has_t)
                for i, v in enumerate(vals):
                    if v is not None:
                        res[i] = res[i].index_copy(0, flat[j], v)
    names = ["Ua", "Ub", "Ta", "Tb"] + (["dUa", "dUb", "dTa", "dTb"] if gradient else [])
    return {
        name: v.reshape((B, P, E) + v.shape[1:])
        for name, v in zip(names, res, strict=True)
        if v is not None
    }


def self_terms(bnd: Boundary, curve_radius: Tensor | None):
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
