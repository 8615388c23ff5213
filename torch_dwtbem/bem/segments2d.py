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

Evaluation: the squared distance ``q``, its log and reciprocal are computed once per (point,
node) and shared by the two segments meeting at a node; the signed subtended angle is
``atan2(L h, q1 + L u1)`` (``q1 + L u1 = r1 . r2``, ``L h`` is the cross product up to the
normal's sign). The nine distinct entries of the four 2x2 blocks are (B, P, E) arrays, written
by their last operation straight into the matrices (no strided interleaving).

Matrix layouts (``layout=``): ``"point"`` (rows [p, i], columns [e, j], as
:func:`~torch_dwtbem.bem.assembly.integrate`) and ``"mixed"`` (rows [p, i], columns [j, e]:
the column permutation that lets every entry be a contiguous (P, E) block; the BEM solve is
invariant to it, see :class:`~torch_dwtbem.bem.parts.JacobianParts`).
"""

from __future__ import annotations

import math
import warnings
from typing import Literal

import torch
from torch import Tensor

from .boundary import Boundary
from .distance import check_segment_clearance

__all__ = [
    "segment_integrals",
    "segment_integrals_all",
    "segment_integrals_gradient",
    "segment_parts",
]

Layout = Literal["point", "mixed"]

_CACHE_PAIRS = 1 << 14  # (point, element) pairs per chunk of the closed forms (L2-sized)
# premixed (two matrices, BEM.jacobian only): larger chunks are faster. Not for the parts:
# the vectorised and scalar tails of log/atan2 can differ in the last bit, and which
# elements fall in a tail depends on the chunk size
_PREMIX_PAIRS = 1 << 15
_MIN_DISTANCE = 1e-3  # default clearance of the points (element sizes)
_K2 = 1.0 / (4 * math.pi)  # traction prefactor, 2D
_C8 = 1.0 / (8 * math.pi)  # displacement prefactor, 2D
_NAMES = ["Ua", "Ub", "Ta", "Tb"]
# the nine distinct block entries and where they go: (matrix, i, j) (mirrors of the symmetric
# and antisymmetric blocks are added by the writers)
_ENTRIES = {
    "ua": (0, 0, 0), "b00": (1, 0, 0), "b01": (1, 0, 1), "b11": (1, 1, 1),
    "tad": (2, 0, 0), "tao": (2, 0, 1), "c00": (3, 0, 0), "c01": (3, 0, 1), "c11": (3, 1, 1),
}


def _chain(bnd_elements: Tensor, X: Tensor) -> tuple[Tensor, slice, slice]:
    """End points as one node sequence ``seq`` (B, K, 2) with start ends ``seq[:, sa]`` and end
    ends ``seq[:, sb]``: for a single chain (element e + 1 starts where e ends; one loop, open
    or closed) K = E + 1 and each node is shared by two segments, otherwise K = 2E."""
    E = X.shape[1]
    el = bnd_elements
    hit = _CHAIN_CACHE.get(id(el))
    if hit is None or hit[0] is not el:  # keyed by the (shared, cached) topology tensor
        if len(_CHAIN_CACHE) > 64:
            _CHAIN_CACHE.clear()
        hit = (el, E > 1 and bool((el[1:, 0] == el[:-1, 1]).all()))
        _CHAIN_CACHE[id(el)] = hit
    if hit[1]:
        return torch.cat([X[:, :, 0], X[:, -1:, 1]], 1), slice(0, E), slice(1, E + 1)
    return torch.cat([X[:, :, 0], X[:, :, 1]], 1), slice(0, E), slice(E, 2 * E)


_CHAIN_CACHE: dict = {}


_COEF_SCALE: dict = {}


def _coefficients(X: Tensor, orient: Tensor, geometry=None) -> Tensor:
    """(18, B, 1, E) per-element coefficients of the pair kernel (see :func:`_pair_kernel`):
    13 distinct products of the unit tangent t, length L and normal sign o, stacked (with
    repeats) and scaled by constants in one multiplication. ``geometry``: (t, L) as
    computed here, when the caller has them (:meth:`Boundary._segment_geometry`)."""
    if geometry is None:
        a = X[:, :, 0]
        t = X[:, :, 1] - a
        L = torch.linalg.vector_norm(t, dim=-1)
    else:
        t, L = geometry
    tx, ty = (t / L[..., None]).unbind(-1)
    o = orient
    t00, t11, t01 = tx * tx, ty * ty, tx * ty
    dt = t11 - t00
    ot01, od = o * t01, o * dt
    base = torch.stack([
        tx, ty, o * ty, o * tx, L,  # 0..4: tx, ty, nx = o ty, ny = -o tx, L
        L, L * t00, L * t11, L * t01,  # 5..8: c8 L (1, t00, t11, t01)
        dt, ot01, t01, od,  # 9..12: U_b
        o,  # 13: T_a off-diagonal per (lq2 - lq1)
        dt, ot01, t01, od,  # 14..17: T_b
    ])
    key = (X.dtype, str(X.device))
    scale = _COEF_SCALE.get(key)
    if scale is None:
        c8, k2 = _C8, _K2
        with torch.inference_mode(False):  # cached: a normal tensor (see _caching)
            scale = torch.tensor([1, 1, 1, -1, 1, c8, c8, c8, c8, c8, c8, -2 * c8, 0.5 * c8,
                                  -0.5 * k2, -k2, 2 * k2, 2 * k2, k2], dtype=X.dtype,
                                 device=X.device)[:, None, None]
        _COEF_SCALE[key] = scale
    return base.mul_(scale)[:, :, None, :]  # (the stack is a fresh temporary)


def _kept_coefficients(bnd: Boundary, X: Tensor, orient: Tensor) -> Tensor:
    """:func:`_coefficients` of a 2D polyline, kept with its element geometry (keyed on the
    kept ``X`` = :meth:`Boundary.element_nodes` and the orientation's identity and version,
    so a batch's coefficients serve its scene slices: see ``model._scene_slice``)."""
    hit = bnd.__dict__.get("_segment_coefficients")
    if (hit is not None and hit[0] is X and hit[1] is orient
            and hit[2] == orient._version):
        return hit[3]
    cf = _coefficients(X, orient, bnd._segment_geometry()[:2])  # (kept from the validation)
    kept = bnd.__dict__.get("_element_nodes")
    # (not kept when made in inference mode: an inference tensor on the boundary broke a
    # later call through it that autograd records)
    if kept is not None and kept[1] is X and not orient.is_inference() and not cf.is_inference():
        bnd.__dict__["_segment_coefficients"] = (X, orient, orient._version, cf)
    return cf


def _pair_kernel(points: Tensor, seq: Tensor, sa: slice, sb: slice, cf: Tensor,
                 self_pairs: bool, put) -> None:
    """The nine entries for points (b, P, 2) and the segments ``(seq[:, sa], seq[:, sb])``
    with coefficients ``cf`` (18, b, 1, E); ``put(name, fn, *args, **kw)`` evaluates the last
    operation of each entry (into its matrix, or as a value). With ``self_pairs`` the first E
    points are the segments' midpoints: those pairs get h = 0, u1 = -L/2 and a zero angle."""
    # temporaries are dropped (del) as soon as they are used up: fewer live (b, P, E) arrays,
    # so the allocator hands the same cache-resident blocks back
    cf = cf.unbind(0)  # one op for the 18 views
    tx, ty, nx, ny, L = cf[:5]
    rx = seq[:, None, :, 0] - points[..., 0, None]  # (b, P, K): node - xi
    ry = seq[:, None, :, 1] - points[..., 1, None]
    q = rx * rx
    q = torch.addcmul(q, ry, ry)
    rx1, ry1 = rx[..., sa], ry[..., sa]
    u1 = torch.addcmul(rx1 * tx, ry1, ty)
    h = torch.addcmul(rx1 * nx, ry1, ny)
    del rx, ry, rx1, ry1
    E = h.shape[-1]
    if self_pairs:  # the first E points are the centroids of the E elements
        torch.diagonal(h[:, :E], 0, 1, 2).zero_()
        torch.diagonal(u1[:, :E], 0, 1, 2).copy_(-0.5 * L[:, 0])
    # signed subtended angle sign(h) theta, theta in [0, pi] the angle between r1 and r2:
    # r1 x r2 = L (r1 x t) = o L h and r1 . r2 = q1 + L u1; o atan2(o y, x) = atan2(y, x)
    sth = torch.atan2(h * L, torch.addcmul(q[..., sa], u1, L))
    lq = torch.log(q)
    iq = torch.reciprocal(q)
    del q
    lq1, lq2 = lq[..., sa], lq[..., sb]
    u2 = u1 + L
    D = lq2 - lq1  # 2 int u / rho^2
    if self_pairs:  # principal value: no angle, no log difference
        torch.diagonal(sth[:, :E], 0, 1, 2).zero_()
        torch.diagonal(D[:, :E], 0, 1, 2).zero_()
    ath = h * sth  # |h| theta
    # U_a = -ln(rho) / (8 pi): int ln rho = (u2 lq2 - u1 lq1) / 2 - L + ath
    w = torch.addcmul(u2 * lq2, u1, lq1, value=-1)
    del lq, lq1, lq2
    put("ua", torch.add, cf[5], torch.add(ath, w, alpha=0.5), alpha=-_C8)
    del w
    # with n = o (t_y, -t_x) and t00 + t11 = 1, the tensor entries of
    #   U_b = c8 [(L - ath) t t^T + h i_u (t n^T + n t^T) + ath n n^T]      (h i_u = hD / 2)
    #   T_b = -K2 [(sth - hd_u) t t^T - hhd (t n^T + n t^T) + (hd_u + sth) n n^T]
    # reduce to a few products with per-element (b, 1, E) coefficients
    hD = h * D
    y = torch.addcmul(ath * cf[9], hD, cf[10])
    put("b00", torch.add, cf[6], y)
    put("b11", torch.sub, cf[7], y)
    del y
    put("b01", torch.addcmul, torch.addcmul(cf[8], ath, cf[11]), hD, cf[12])
    del ath, hD
    tad = put("tad", torch.mul, sth, -_K2)  # T_a = K2 [-sth I + i_u o (t n^T - n t^T)]
    del sth
    put("tao", torch.mul, D, cf[13])
    del D
    iq1, iq2 = iq[..., sa], iq[..., sb]
    hd_u = h * torch.addcmul(u2 * iq2, u1, iq1, value=-1)  # h int du / rho^4 moments
    del u1, u2
    hhd = h * (h * (iq2 - iq1))
    del iq, iq1, iq2, h
    x = torch.addcmul(hd_u * cf[14], hhd, cf[15])
    put("c00", torch.add, tad, x)
    put("c11", torch.sub, tad, x)
    del x
    put("c01", torch.addcmul, hd_u * cf[16], hhd, cf[17])


def _values(points: Tensor, seq, sa, sb, cf, self_pairs: bool) -> dict[str, Tensor]:
    """The nine entries as (B, P, E) tensors (autograd / forward-mode friendly)."""
    vals: dict[str, Tensor] = {}

    def put(name, fn, *args, **kw):
        vals[name] = fn(*args, **kw)
        return vals[name]

    _pair_kernel(points, seq, sa, sb, cf, self_pairs, put)
    return vals


def _assemble(vals: dict[str, Tensor], layout: Layout) -> list[Tensor]:
    """Nine (B, P, E) entries -> four (B, P*2, E*2) matrices in ``layout``."""
    ua = vals["ua"]
    B, P, E = ua.shape
    z = torch.zeros_like(ua)
    blocks = [
        (ua, z, z, ua),
        (vals["b00"], vals["b01"], vals["b01"], vals["b11"]),
        (vals["tad"], vals["tao"], -vals["tao"], vals["tad"]),
        (vals["c00"], vals["c01"], vals["c01"], vals["c11"]),
    ]
    dim = 3 if layout == "point" else 2  # entry [i, j] at (B, P, i, E, j) or (B, P, i, j, E)
    return [torch.stack([torch.stack(b[:2], dim), torch.stack(b[2:], dim)], 2).reshape(
        B, P * 2, E * 2) for b in blocks]


def _blocks(outs: list[Tensor]) -> list[tuple[Tensor, ...]]:
    """The four (b, P, E) entry views 00, 01, 10, 11 of each (b, P, 2, 2, E) buffer."""
    b, P = outs[0].shape[:2]
    return [o.view(b, P, 4, -1).unbind(2) for o in outs]


def _write_mixed(points: Tensor, seq, sa, sb, cf, self_pairs: bool, outs: list[Tensor],
                 fresh: bool = True, blocks=None) -> None:
    """:func:`_pair_kernel` into four (b, P, 2, 2, E) views (entry [i, j] = a contiguous
    (P, E) block per scene). ``fresh``: the buffers are new (the zero blocks of U_a are then
    written; reused buffers keep them: nothing else writes there). ``blocks``: the
    :func:`_blocks` views when the caller has them."""
    if blocks is None:
        blocks = _blocks(outs)

    def put(name, fn, *args, **kw):
        k, i, j = _ENTRIES[name]
        blk = blocks[k]
        o = fn(*args, **kw, out=blk[2 * i + j])
        if name in ("ua", "tad"):  # I-shaped blocks: the same on the diagonal
            blk[3].copy_(o)
        elif name == "tao":  # antisymmetric
            torch.neg(o, out=blk[2])
        elif name in ("b01", "c01"):  # symmetric
            blk[2].copy_(o)
        return o

    if fresh:
        outs[0].view(outs[0].shape[:2] + (4, -1))[:, :, 1:3].zero_()  # U_a = u_a I
    _pair_kernel(points, seq, sa, sb, cf, self_pairs, put)


def _premix_coefficients(cf: Tensor, f: Tensor, k: Tensor) -> Tensor:
    """``cf`` (18, B, 1, E) with the traction coefficients (13..17) scaled for one nu:
    ``f k`` (the T_a off-diagonal) and ``f`` (the T_b entries), f = 1/(1-nu), k = 1 - 2 nu
    ((B | 1, 1, 1)), as :func:`_write_premixed` reads them."""
    fk = f * k
    return torch.cat([cf[:13], cf[13:] * torch.stack([fk, f, f, f, f])])


def _write_premixed(points: Tensor, seq, sa, sb, cf, self_pairs: bool, outs: list[Tensor],
                    s: Tensor, blocks=None) -> None:
    """:func:`_pair_kernel` premixed for one nu into two (b, P, 2, 2, E) views:
    ``outs[0] = s U_a + U_b`` (s = 3 - 4 nu, (b | 1, 1, 1)), entry by entry with the
    operations of ``addcmul(U_b, U_a, s)`` (the same values), and ``outs[1] = f (k T_a +
    T_b)`` (f = 1/(1-nu), k = 1 - 2 nu; the traction part of H and H_p, without C) from
    coefficients scaled by :func:`_premix_coefficients`: with T_a = tad I + tao (t n^T - n t^T)
    and T_b = tad I + x (...) + c01 (...), the diagonal is ``f (k + 1) tad + f x = 2 tad + f x``
    and the off-diagonal ``f c01 +- f k tao`` (equal to the separate parts up to rounding).
    8 writes per pair instead of 14. ``blocks``: the :func:`_blocks` views when the caller
    has them."""
    if blocks is None:
        blocks = _blocks(outs)
    g, hm = blocks
    vals: dict[str, Tensor] = {}

    def put(name, fn, *args, **kw):
        if name in ("ua", "b00", "b11", "tao"):  # kept for the mixed entries
            o = vals[name] = fn(*args, **kw)
            return o
        if name == "b01":  # U_a has no off-diagonal: b01 + 0 s = b01
            o = fn(*args, **kw, out=g[1])
            g[2].copy_(o)
            ua = vals.pop("ua")
            torch.addcmul(vals.pop("b00"), ua, s, out=g[0])
            torch.addcmul(vals.pop("b11"), ua, s, out=g[3])
            return o
        if name == "tad":  # (sth, -K2): f (k + 1) = 2, T_a's and T_b's diagonal in one
            return fn(args[0], 2 * args[1])
        if name == "c00":  # 2 tad + f x
            return fn(*args, **kw, out=hm[0])
        if name == "c11":  # 2 tad - f x
            return fn(*args, **kw, out=hm[3])
        o = fn(*args, **kw)  # c01: f c01, then +- f k tao
        tao = vals.pop("tao")
        torch.add(o, tao, out=hm[1])
        torch.sub(o, tao, out=hm[2])
        return o

    _pair_kernel(points, seq, sa, sb, cf, self_pairs, put)


def _integrals(points: Tensor, elements: Tensor, X: Tensor, orient: Tensor, self_pairs: bool,
               layout: Layout, workspace: dict | None = None,
               premix: tuple[Tensor, Tensor, Tensor] | None = None,
               coefficients: Tensor | None = None) -> list[Tensor]:
    """Four (B, P*2, E*2) matrices (U_a, U_b, T_a, T_b) in ``layout``: in chunks of scenes
    written in place ("mixed", the elementwise passes stay in cache), or assembled from values
    (when autograd needs the graph, or for the "point" layout). ``workspace`` (a dict owned by
    the caller) supplies reusable output buffers: the results then alias them and are only
    valid until the next call with the same workspace. ``premix`` ((s, f, k) = (3 - 4 nu,
    1/(1-nu), 1 - 2 nu), each (B | 1, 1, 1); "mixed", no autograd): two matrices
    ``s U_a + U_b`` and ``f (k T_a + T_b)`` instead (see :func:`_write_premixed`).
    ``coefficients``: :func:`_coefficients` of ``X``, when the caller has them."""
    B, P, d = points.shape
    E = X.shape[1]
    seq, sa, sb = _chain(elements, X)
    cf = _coefficients(X, orient) if coefficients is None else coefficients
    grad = torch.is_grad_enabled() and (points.requires_grad or X.requires_grad)
    if layout == "point" or grad:
        if premix is not None:
            raise ValueError("premix: the mixed layout without autograd only")
        return _assemble(_values(points, seq, sa, sb, cf, self_pairs), layout)
    per = max(1, (_CACHE_PAIRS if premix is None else _PREMIX_PAIRS) // max(1, P * E))
    # premixed buffers have no zero blocks to keep: their own key (the number of matrices)
    nmat = 4 if premix is None else 2
    key = (P, E, points.dtype, points.device, nmat)
    hit = None if workspace is None else workspace.get(key)
    if hit is not None and hit[0][0].shape[0] < B:
        hit = None
    fresh = hit is None
    if fresh:  # buffers, their entry views and their matrix views
        # (kept in the workspace for later calls: normal tensors, see _caching)
        with torch.inference_mode(False):
            outs = [points.new_empty(B, P, 2, 2, E) for _ in range(nmat)]
            hit = (outs, _blocks(outs), [o.view(B, P * 2, 2 * E) for o in outs])
        if workspace is not None:  # one geometry size kept (fresh large buffers page-fault)
            workspace.clear()
            workspace[key] = hit
    outs, blocks, mats = hit
    if outs[0].shape[0] > B:  # a smaller batch: the first B scenes of the kept buffers
        outs = [o[:B] for o in outs]
        blocks = [[v[:B] for v in blk] for blk in blocks]
        mats = [m[:B] for m in mats]
    if premix is not None:
        s, f, k = premix
        cf = _premix_coefficients(cf, f, k)  # (per scene: sliced with the chunks below)
        if per >= B:
            _write_premixed(points, seq, sa, sb, cf, self_pairs, outs, s, blocks)
        else:
            per_scene = s.shape[0] > 1
            for c in range(0, B, per):
                sl = slice(c, c + per)
                _write_premixed(points[sl], seq[sl], sa, sb, cf[:, sl], self_pairs,
                                [o[sl] for o in outs], s[sl] if per_scene else s)
        return list(mats)
    if per >= B:
        _write_mixed(points, seq, sa, sb, cf, self_pairs, outs, fresh, blocks)
    for s in range(0, B, per) if per < B else ():
        sl = slice(s, s + per)
        _write_mixed(points[sl], seq[sl], sa, sb, cf[:, sl], self_pairs, [o[sl] for o in outs],
                     fresh)
    return list(mats)


def segment_integrals(points: Tensor, X: Tensor, orient: Tensor, self_pairs: bool):
    """Four (B, P*2, E*2) point-major matrices U_a, U_b, T_a, T_b for points (B, P, 2) and
    segments X (B, E, 2, 2) with normal signs orient (B, E); with ``self_pairs`` (P >= E) the
    first E points are the segments' midpoints."""
    el = torch.arange(2 * X.shape[1], device=X.device).reshape(-1, 2)  # no shared nodes
    return _integrals(points, el, X, orient, self_pairs, "point")


def segment_integrals_gradient(points: Tensor, X: Tensor, orient: Tensor, *,
                               layout: Layout = "point", elements: Tensor | None = None):
    """Source-point derivatives of the closed forms (forward mode): four (B, P*4, E*2) with
    rows [p, i, k] (k the derivative direction), columns [e, j] ("point") or [j, e]
    ("mixed")."""
    if torch.is_inference_mode_enabled():
        # forward-mode AD records no tangents in inference mode: run outside it, on normal
        # copies of the inputs (the results are normal tensors, usable either way)
        with torch.inference_mode(False):
            return segment_integrals_gradient(
                points.clone(), X.clone(), orient.clone(), layout=layout,
                elements=None if elements is None else elements.clone())
    B, P, d = points.shape
    E = X.shape[1]
    import torch.autograd.forward_ad as fwad

    if elements is None:
        elements = torch.arange(2 * E, device=X.device).reshape(-1, 2)
    seq, sa, sb = _chain(elements, X)
    cf = _coefficients(X, orient)
    outs = []
    for k in range(d):
        tangent = torch.zeros_like(points)
        tangent[..., k] = 1
        with fwad.dual_level():
            with warnings.catch_warnings():  # torch's one-time jit-scripted jvp decompositions
                warnings.simplefilter("ignore", DeprecationWarning)
                # (contiguous: make_dual refuses a broadcast view, e.g. expanded points)
                dual = fwad.make_dual(points.contiguous(), tangent)
            vals = _values(dual, seq, sa, sb, cf, False)
            tans = {key: fwad.unpack_dual(v).tangent for key, v in vals.items()}
        outs.append(_assemble(tans, layout))
    return tuple(
        torch.stack([o[i].reshape(B, P, d, E * d) for o in outs], 3).reshape(B, P * d * d, E * d)
        for i in range(4)
    )


def segment_parts(
    points: Tensor, bnd: Boundary, *, gradient: bool = False,
    min_distance: float = _MIN_DISTANCE, layout: Layout = "mixed",
    workspace: dict | None = None, all_active: bool | None = None,
    premix: tuple[Tensor, Tensor, Tensor] | None = None, clearance: bool = True,
) -> tuple[dict[str, Tensor], dict[str, Tensor]]:
    """Collocation (the centroids) and interior (``points`` (B, M, 2)) integrals of a 2D
    polyline in one closed-form pass: (collocation dict, interior dict) of (B, R*2, E*2)
    matrices "Ua", "Ub", "Ta", "Tb" (and "dUa", ... (B, M*4, E*2) with ``gradient``) in
    ``layout``; columns of inactive elements are zero. ``workspace``: see :func:`_integrals`;
    ``all_active``: the element mask is known to be all True (None: look). ``premix``
    ((s, f, k), see :func:`_integrals`): the dicts hold "U" = s Ua + Ub and "T" =
    f (k Ta + Tb) instead (mixed layout, no gradient rows). ``clearance=False``: the caller
    has run :func:`~torch_dwtbem.bem.distance.check_segment_clearance` on these points (with
    ``min_distance``) already."""
    B, M, d = points.shape
    E = bnd.num_elements
    X, orient = bnd.element_nodes(), bnd.orientation
    if clearance:
        check_segment_clearance(points, bnd, min_distance, X)
    # the centroids first ((a + b) / 2: the values of X.mean(2), ~6x faster than its
    # reduction over a size-2 dimension)
    allp = torch.cat([torch.add(X[:, :, 0], X[:, :, 1]).mul_(0.5), points], 1)
    cf = _kept_coefficients(bnd, X, orient)
    vals = _integrals(allp, bnd.elements, X, orient, True, layout, workspace, premix,
                      coefficients=cf)
    names = _NAMES if premix is None else ["U", "T"]
    col = {k: v[:, :E * d] for k, v in zip(names, vals, strict=True)}
    inner = {k: v[:, E * d:] for k, v in zip(names, vals, strict=True)}
    if gradient:
        inner.update(zip(["dUa", "dUb", "dTa", "dTb"], segment_integrals_gradient(
            points, X, orient, layout=layout, elements=bnd.elements), strict=True))
    if all_active is None:
        all_active = bool(bnd.element_mask.all())
    if not all_active:
        if layout == "point":
            keep, shape = bnd.element_mask[:, None, :, None], (E, d)
        else:
            keep, shape = bnd.element_mask[:, None, None, :], (d, E)
        for dct in (col, inner):
            for key, v in dct.items():
                dct[key] = torch.where(keep, v.reshape(B, -1, *shape), 0.0).reshape(v.shape)
    return col, inner


def segment_integrals_all(
    points: Tensor, bnd: Boundary, *, gradient: bool = False, min_distance: float = 1e-3
) -> tuple[dict[str, Tensor], dict[str, Tensor]]:
    """Collocation (the centroids) and interior (``points`` (B, M, 2)) integrals of a 2D
    polyline in one closed-form pass: (collocation dict, interior dict) of (B, R*2, E*2)
    point-major matrices, as :func:`~torch_dwtbem.bem.assembly.integrate_all`."""
    return segment_parts(points, bnd, gradient=gradient, min_distance=min_distance,
                         layout="point")
