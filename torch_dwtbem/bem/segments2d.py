"""Closed-form integrals of the 2D Kelvin kernel parts over straight segments.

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
"""

from __future__ import annotations

import math
import warnings

import torch
from torch import Tensor

from .boundary import Boundary
from .distance import check_clearance

__all__ = ["segment_integrals", "segment_integrals_all", "segment_integrals_gradient"]

_CACHE_PAIRS = 1 << 15  # (point, element) pairs per chunk of the closed forms
_K2 = 1.0 / (4 * math.pi)  # traction prefactor, 2D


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


def segment_integrals_gradient(points: Tensor, X: Tensor, orient: Tensor):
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


def segment_integrals(points: Tensor, X: Tensor, orient: Tensor, self_pairs: bool):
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


def segment_integrals_all(
    points: Tensor, bnd: Boundary, *, gradient: bool = False, min_distance: float = 1e-3
) -> tuple[dict[str, Tensor], dict[str, Tensor]]:
    """Collocation (the centroids) and interior (``points`` (B, M, 2)) integrals of a 2D
    polyline in one closed-form pass: (collocation dict, interior dict) of (B, R*2, E*2)
    matrices, as :func:`~torch_dwtbem.bem.assembly.integrate_all`."""
    B, M, d = points.shape
    E = bnd.num_elements
    check_clearance(points, bnd, min_distance)
    X, orient = bnd.element_nodes(), bnd.orientation
    allp = torch.cat([bnd.centroids(), points], 1)
    vals = segment_integrals(allp, X, orient, True)
    names = ["Ua", "Ub", "Ta", "Tb"]
    col = {k: v[:, :E * d] for k, v in zip(names, vals, strict=True)}
    inner = {k: v[:, E * d:] for k, v in zip(names, vals, strict=True)}
    if gradient:
        inner.update(zip(["dUa", "dUb", "dTa", "dTb"], segment_integrals_gradient(points, X, orient),
                         strict=True))
    if not bool(bnd.element_mask.all()):
        keep = bnd.element_mask[:, None, :, None]
        for dct in (col, inner):
            for key, v in dct.items():
                dct[key] = torch.where(keep, v.reshape(B, -1, E, d), 0.0).reshape(v.shape)
    return col, inner
