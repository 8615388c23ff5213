"""Vectorised integration of the Kelvin kernel parts over boundary elements.

2D straight segments (contours, open curves): every (point, element) integral is evaluated in
**closed form** (exact for regular, near and self pairs alike). With the point ``xi``, the
segment ``x(u) = xi + u t + h n`` for ``u`` in ``[u1, u2]`` (t the unit tangent, n the outward
normal, ``h = (x - xi).n`` constant, ``rho^2 = u^2 + h^2``, ``theta = atan2(u, |h|)``):

    int ln rho du     = [u ln rho - u + |h| theta]
    int du / rho^2    = [theta] / |h|            int u du / rho^2 = [ln rho]
    int u^2 du/rho^2  = L - |h| [theta]          and the 1/rho^4 moments likewise,

so ``U_a, U_b, T_a, T_b`` are sums of these with the tensors ``I, t t^T, n n^T, t n^T``. At the
element's own centroid (self pair, detected by index) ``h = 0`` exactly, which gives
``int U_a = L (1 - ln(L/2)) I / (8 pi)``, ``int U_b = L t t^T / (8 pi)`` and the principal value
``int T = 0`` (the free term 1/2 I is added by the caller). Gradients with respect to the source
point are the forward-mode derivatives of these closed forms (exact).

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
import warnings

import torch
from torch import Tensor

from .boundary import Boundary
from .kernels import (
    kelvin_displacement_gradient_parts,
    kelvin_traction_gradient_parts,
)
from .quadrature import cached_rule, gauss_legendre

__all__ = ["integrate", "integrate_all", "point_element_distance", "to_matrix"]

# base points per (sub)element, subdivision constant c and maximum level per element kind
_BASE = {"segment": 6, "triangle": 3, "quad": 3}
_C = {"segment": 2.0, "triangle": 1.0, "quad": 1.0}
_LMAX = {"segment": 11, "triangle": 5, "quad": 5}
_CHUNK = 1 << 21  # quadrature points per chunk of near-pair kernel evaluations
_CACHE_PAIRS = 1 << 15  # (point, element) pairs per chunk of the 2D closed forms
_K2 = 1.0 / (4 * math.pi)  # traction prefactor, 2D
_K3 = 1.0 / (8 * math.pi)  # traction prefactor, 3D


def _pair_distance(p: Tensor, x: Tensor) -> Tensor:
    """Distance from points p (..., d) to elements x (..., k, d): exact for segments; for faces
    the nearest of nodes, edge midpoints, centroid and the in-face projection (convex faces)."""
    k = x.shape[-2]
    if k == 2:
        a, b = x[..., 0, :], x[..., 1, :]
        ab = b - a
        s = ((p - a) * ab).sum(-1) / (ab * ab).sum(-1).clamp_min(torch.finfo(x.dtype).tiny)
        foot = a + s.clamp(0, 1)[..., None] * ab
        return (p - foot).norm(dim=-1)
    mids = (x + torch.roll(x, -1, -2)) / 2
    samples = torch.cat([x, mids, x.mean(-2, keepdim=True)], -2)
    dist = (p[..., None, :] - samples).norm(dim=-1).amin(-1)
    c = x.mean(-2)
    nrm = torch.linalg.cross(x[..., 1 % k, :] - x[..., 0, :], x[..., 2 % k, :] - x[..., 0, :])
    nrm = nrm / nrm.norm(dim=-1, keepdim=True)
    h = ((p - c) * nrm).sum(-1)
    proj = p - h[..., None] * nrm
    inside = torch.ones_like(h, dtype=torch.bool)
    for m in range(k):
        e = x[..., (m + 1) % k, :] - x[..., m, :]
        w = proj - x[..., m, :]
        inside &= (torch.linalg.cross(e.expand_as(w), w) * nrm).sum(-1) >= 0
    return torch.where(inside, torch.minimum(dist, h.abs()), dist)


def point_element_distance(points: Tensor, bnd: Boundary) -> Tensor:
    """(B, P, E) distance from each point (B, P, d) to each element (exact for segments; the
    nearest of nodes, edge midpoints, centroid and in-face projection for faces)."""
    return _pair_distance(points[:, :, None], bnd.element_nodes()[:, None])


def to_matrix(blocks: Tensor) -> Tensor:
    """(B, P, E, d, d) -> (B, P*d, E*d), point-major rows and columns."""
    B, P, E, d, _ = blocks.shape
    return blocks.permute(0, 1, 3, 2, 4).reshape(B, P * d, E * d)


# ----------------------------------------------------------------------------- 2D closed forms
def _mat2(c00: Tensor, c01: Tensor, c10: Tensor, c11: Tensor, out: Tensor | None = None) -> Tensor:
    """(B, P, E) entries (or broadcastable scalars) -> (B, P*2, E*2) point-major matrix
    (written into ``out`` (B, P*2, E*2) when given; c01 = c10 = None leaves the off-diagonal
    entries zero: ``out`` must then be zeroed already)."""
    B, P, E = c00.shape
    if out is None:  # None entries: zero (a zeroed buffer is cheaper than strided zero writes)
        out = (c00.new_zeros if c01 is None else c00.new_empty)(B, P, 2, E, 2)
    else:
        out = out.view(B, P, 2, E, 2)
    out[:, :, 0, :, 0] = c00
    if c01 is not None:
        out[:, :, 0, :, 1] = c01
        out[:, :, 1, :, 0] = c10
    out[:, :, 1, :, 1] = c11
    return out.view(B, P * 2, E * 2)


def _segment2d(points: Tensor, X: Tensor, orient: Tensor, self_pairs: bool, out=None):
    """Closed-form integrals of U_a, U_b, T_a, T_b over straight 2D segments.

    points (B, P, 2), X (B, E, 2, 2) segment end points, orient (B, E) normal signs. With
    ``self_pairs`` (P >= E, the first E points are the midpoints) the pairs (e, e) use h = 0
    exactly.
    Returns four (B, P*2, E*2) matrices (point-major rows and columns), written into the
    four tensors ``out`` when given (the first, U_a = u_a I, must be zeroed).
    """
    ax, ay = X[:, None, :, 0, 0], X[:, None, :, 0, 1]  # (B, 1, E)
    tx, ty = X[:, None, :, 1, 0] - ax, X[:, None, :, 1, 1] - ay
    L = torch.sqrt(tx * tx + ty * ty)
    tx, ty = tx / L, ty / L
    o = orient[:, None]
    nx, ny = o * ty, -o * tx  # n = o (t_y, -t_x)
    rx = ax - points[..., 0, None]  # (B, P, E): a - xi
    ry = ay - points[..., 1, None]
    u1 = torch.addcmul(rx * tx, ry, ty)
    h = torch.addcmul(rx * nx, ry, ny)
    if self_pairs:  # the first E points are the centroids of the E elements
        eye = torch.eye(h.shape[-2], h.shape[-1], dtype=torch.bool, device=h.device)
        h = torch.where(eye, 0.0, h)
        u1 = torch.where(eye, -0.5 * L, u1)
    u2 = u1 + L
    ah = h.abs()
    hh = h * h
    q1 = torch.addcmul(hh, u1, u1)
    q2 = torch.addcmul(hh, u2, u2)
    lq1, lq2 = torch.log(q1), torch.log(q2)
    # subtended angle in [0, pi]: the angle between (|h|, u1) and (|h|, u2)
    th = torch.atan2(ah * L, torch.addcmul(hh, u1, u2))
    sth = torch.sign(h) * th  # h int du / rho^2
    ath = ah * th
    # U_a = -ln(rho) / (8 pi), int ln rho = [u ln rho - u + |h| theta] = (u2 lq2 - u1 lq1) / 2 - L + ath
    c8 = 1.0 / (8 * math.pi)
    ua = torch.addcmul(u2 * lq2, u1, lq1, value=-1) * (-0.5 * c8)
    ua = torch.add(ua + c8 * L, ath, alpha=-c8)
    hiu = h * (0.5 * (lq2 - lq1))  # h int u / rho^2
    iu = 0.5 * (lq2 - lq1)  # int u / rho^2
    iq1, iq2 = 1 / q1, 1 / q2
    hd_u = h * torch.addcmul(u2 * iq2, u1, iq1, value=-1)
    hhd_inv = hh * (iq2 - iq1)
    # with n = o (t_y, -t_x) and t00 + t11 = 1, the tensor entries of
    #   U_b = c8 [(L - ath) t t^T + h i_u (t n^T + n t^T) + ath n n^T]
    #   T_b = -K2 [(sth - hd_u) t t^T - hhd (t n^T + n t^T) + (hd_u + sth) n n^T]
    # reduce to a few products with per-element (B, 1, E) coefficients
    t00, t11, t01 = tx * tx, ty * ty, tx * ty
    ot01, od = o * t01, o * (t11 - t00)
    y = torch.addcmul(ath * (c8 * (t11 - t00)), hiu, 2 * c8 * ot01)
    b00 = y + c8 * L * t00
    b11 = c8 * L * t11 - y
    b01 = torch.addcmul(ath * (-2 * c8 * t01), hiu, c8 * od) + c8 * L * t01
    ta_d = (-_K2) * sth
    ta_o = iu * (-_K2 * o)  # K2 (t0 n1 - n0 t1) i_u with t0 n1 - n0 t1 = -o
    x = torch.addcmul(hd_u * (_K2 * (t00 - t11)), hhd_inv, 2 * _K2 * ot01)
    c00, c11 = ta_d + x, ta_d - x
    c01 = torch.addcmul(hd_u * (2 * _K2 * t01), hhd_inv, _K2 * od)
    o4 = (None,) * 4 if out is None else out
    return (
        _mat2(ua, None, None, ua, o4[0]),
        _mat2(b00, b01, b01, b11, o4[1]),
        _mat2(ta_d, ta_o, -ta_o, ta_d, o4[2]),
        _mat2(c00, c01, c01, c11, o4[3]),
    )


def _segment2d_gradient(points: Tensor, X: Tensor, orient: Tensor):
    """Source-point derivatives of the closed forms (forward mode): four (B, P*4, E*2) with
    rows [p, i, k] (k the derivative direction)."""
    B, P, d = points.shape
    E = X.shape[1]
    import torch.autograd.forward_ad as fwad

    outs = []
    for k in range(d):
        tangent = torch.zeros_like(points)
        tangent[..., k] = 1
        with fwad.dual_level():
            with warnings.catch_warnings():  # torch's one-time jit-scripted jvp decompositions
                warnings.simplefilter("ignore", DeprecationWarning)
                dual = fwad.make_dual(points, tangent)
            vals = _segment2d(dual, X, orient, False)
            outs.append([fwad.unpack_dual(v).tangent for v in vals])
    return tuple(
        torch.stack([o[i].reshape(B, P, d, E * d) for o in outs], 3).reshape(B, P * d * d, E * d)
        for i in range(4)
    )


# ----------------------------------------------------------------------------- Gauss rules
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
        dist = _check_clearance(points, bnd, min_distance)
    names = ["Ua", "Ub", "Ta", "Tb"]
    gnames = ["dUa", "dUb", "dTa", "dTb"]
    out: dict[str, Tensor] = {}
    if kind == "segment" and d == 2:
        vals = _segment2d_chunked(points, X, orient, collocation)
        out.update(zip(names, vals, strict=True))
        if gradient:
            out.update(zip(gnames, _segment2d_gradient(points, X, orient), strict=True))
    else:
        blocks = _integrate_gauss(points, bnd, X, orient, h, dist, collocation, gradient, has_t)
        if collocation:
            ua, ub, ta = _self_terms(bnd, curve_radius)
            ar = torch.arange(E, device=dev)
            blocks["Ua"][:, ar, ar] = ua
            blocks["Ub"][:, ar, ar] = ub
            if has_t:
                blocks["Ta"][:, ar, ar] = 0.0 if ta is None else ta
                blocks["Tb"][:, ar, ar] = 0.0
        for key, v in blocks.items():
            if v.dim() == 5:
                out[key] = to_matrix(v)
            else:  # (B, P, E, i, j, k) -> rows [p, i, k], columns [e, j]
                out[key] = v.permute(0, 1, 3, 5, 2, 4).reshape(B, P * d * d, E * d)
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
    B, M, d = points.shape
    E = bnd.num_elements
    _check_clearance(points, bnd, min_distance)
    X, orient = bnd.element_nodes(), bnd.orientation
    allp = torch.cat([bnd.centroids(), points], 1)
    vals = _segment2d_chunked(allp, X, orient, True)
    names = ["Ua", "Ub", "Ta", "Tb"]
    col = {k: v[:, :E * d] for k, v in zip(names, vals, strict=True)}
    inner = {k: v[:, E * d:] for k, v in zip(names, vals, strict=True)}
    if gradient:
        inner.update(zip(["dUa", "dUb", "dTa", "dTb"], _segment2d_gradient(points, X, orient),
                         strict=True))
    if not bool(bnd.element_mask.all()):
        keep = bnd.element_mask[:, None, :, None]
        for dct in (col, inner):
            for key, v in dct.items():
                dct[key] = torch.where(keep, v.reshape(B, -1, E, d), 0.0).reshape(v.shape)
    return col, inner


def _segment2d_chunked(points: Tensor, X: Tensor, orient: Tensor, self_pairs: bool):
    """:func:`_segment2d` over chunks of scenes written in place (the elementwise passes stay
    in cache); one pass when autograd needs the graph."""
    B, P, d = points.shape
    E = X.shape[1]
    per = max(1, _CACHE_PAIRS // max(1, P * E))
    if per >= B or torch.is_grad_enabled() and (points.requires_grad or X.requires_grad):
        return _segment2d(points, X, orient, self_pairs)
    vals = [points.new_zeros(B, P * d, E * d)] + [points.new_empty(B, P * d, E * d)
                                                   for _ in range(3)]
    for s in range(0, B, per):
        _segment2d(points[s:s + per], X[s:s + per], orient[s:s + per], self_pairs,
                   out=[v[s:s + per] for v in vals])
    return vals


def _check_clearance(points: Tensor, bnd: Boundary, min_distance: float) -> Tensor:
    dist = point_element_distance(points, bnd)
    h = bnd.diameters()
    near = (dist < min_distance * h[:, None]) & bnd.element_mask[:, None, :]
    if bool(near.any()):
        b, p, e = [int(v) for v in torch.nonzero(near)[0]]
        raise ValueError(
            f"points: expected interior points away from the boundary, got point {p} of scene "
            f"{b} at distance {float(dist[b, p, e]):.3g} from element {e} (size "
            f"{float(h[b, e]):.3g}); move it inside the body by at least "
            f"{min_distance:g} element sizes"
        )
    return dist


def _integrate_gauss(points, bnd, X, orient, h, dist, collocation, gradient, has_t):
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
        dd = _pair_distance(points[bi, pi], X[bi, ei]) if dist is None else dist[bi, pi, ei]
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
