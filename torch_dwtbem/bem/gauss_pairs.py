"""Gauss-Legendre integration of the 3D Kelvin kernel parts over (point, element) pairs.

3D faces and 3D line elements: Gauss-Legendre on the whole batch of pairs with the base rule,
then only the near pairs (an interior or collocation point within about one element) are
gathered (by level) and re-integrated with a composite rule whose subdivision level grows as
the point approaches the element (level k splits the element into 2^k segments / 4^k faces;
k = ceil(log2(c h / dist)), h the element diameter).

Collocation rows of faces (P = E, the large case) are graded by distance: 2 x 2 points on
the faces whose centroid is farther than 3 diameters, the base rule (gathered) within; at near
levels 1 and 2 of near-square quads a single 5 x 5 / 8 x 8 Gauss rule replaces the composite
one, and elsewhere the composite rules of quads split each direction by its own length
(elongated faces such as a slab's side walls need no fine split across). Against the base
rule everywhere this changes A by 2.5e-6 (16 x 16 grid), 5.8e-6 / 5.2e-6 / 2.9e-6 (its slab,
offsets 0.02 / 0.028 / 0.05) and 2.9e-5 (icosphere, 320 triangles) relative to max |A|.
Interior rows keep the previous rules (same values to round-off).

The kernels are summed component-wise (17 independent sums per pair, see _kernel_sums) over
component-first arrays in chunks that stay in cache, with reused scratch buffers, and each
chunk is written straight into the point-major matrices.

Singular self terms in 3D (collocation at the element's own centroid), method.md section 5:

- 3D flat face: polar integration about the centroid, per sub-triangle (centroid, edge):
  int dA / r = h [asinh(tan phi2) - asinh(tan phi1)] in closed form, the r'r'^T / r part and the
  principal value of T (only the (r' n^T - n r'^T) / r^2 term survives on a flat face; its
  finite part is int (e n^T - n e^T) ln R(phi) dphi) by Gauss-Legendre in the angle.
- 3D line element (space curve as a thin rod of radius a): the kernel is averaged over the
  rod's cross-section circle, r = sqrt(s^2 + a^2), integrated in closed form.
"""

from __future__ import annotations

import functools
import math

import torch
from torch import Tensor

from .._caching import normal_tensors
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
# collocation pairs farther than _MID element diameters (centroid distance): _FAR-point rule
_FAR = {"segment": 6, "triangle": 2, "quad": 2}
_MID = 3.0
# collocation near pairs on (near-)square quads at levels 1 and 2: one n x n Gauss rule
# instead of the composite: 25 / 64 points instead of 36 / 144, about as accurate on flat
# faces at the distances these levels cover; elongated faces and deeper levels get composite
# rules split per direction (_split_levels)
_NEAR_GAUSS = {1: 5, 2: 8}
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


# Kernel sums, component-wise (method.md section 5, mu = 1): for r = x - xi, R = |r|,
# a1 = w J / R, a3 = a1 / R^2, the integrals of a (point, element) pair are
#   U_a = c16 sum a1 I,   U_b = c16 sum a3 r r^T,
#   T_a = -K3 (s I - (RN - RN^T)),  s = sum a3 r.n,  (RN - RN^T)_ij = sum a3 (r_i n_j - r_j n_i),
#   T_b = -3 K3 sum a3 (r.n / R^2) r r^T.
# Only 17 numbers per pair are independent (U_a 1, U_b 6, s, the 3 components of
# sum a3 r x n, T_b 6); they are formed with elementwise products over component-first arrays
# (no tiny batched matmuls) in chunks that stay in cache.
_NCOMP = 17
# symmetric pairs of components 1..6 and 11..16: r[0:3] * r[0:3] then r[0:3] * r[1:4]
_SYM = ((0, 0), (1, 1), (2, 2), (0, 1), (1, 2), (2, 0))
_REP = (0, 1, 2, 0, 1)  # r and n are passed with their components repeated like this
_CHUNK_SUMS = 1 << 13  # quadrature points per chunk of the kernel sums (fits the L2 cache)


def _workspace(shape, like: Tensor) -> dict[str, Tensor]:
    """Scratch buffers of one chunk (quadrature points ``shape`` = (Q, *S)), reused across
    chunks: big fresh allocations are page-faulted on every use and cost as much as the maths."""
    return {
        "r": like.new_empty((5,) + shape),
        "f": like.new_empty((_NCOMP,) + shape),
        "p5": like.new_empty((5,) + shape),
        "p3": like.new_empty((3,) + shape),
        "a": like.new_empty(shape),
        "b": like.new_empty(shape),
        "c": like.new_empty(shape),
    }


def _kernel_sums(r: Tensor, wj: Tensor, n: Tensor | None, out: Tensor, ws: dict) -> Tensor:
    """The 17 unscaled kernel sums over the quadrature axis, written into ``out``.

    r (5, Q, *S) = x - xi with its components repeated as _REP (so cross products and the
    off-diagonal products are slices, not copies), wj (Q, *S) weights x Jacobians, n (5, Q, *S)
    normals likewise or None (all broadcastable to r's shape), out (17, *S), ws a
    :func:`_workspace` of r's shape (r may be ws["r"]). Rows of ``out``: [sum a1,
    sum a3 r_i r_j (ij in _SYM), sum a3 r.n, sum a3 (r x n) (3), sum a3 (r.n / R^2) r_i r_j
    (ij in _SYM)]; rows 7..16 are zero without normals. The 17 summands are written into one
    buffer and summed over the quadrature axis at once."""
    f, p3 = ws["f"], ws["p3"]
    inv2 = torch.sum(torch.mul(r[0:3], r[0:3], out=p3), 0, out=ws["a"]).reciprocal_()
    torch.sqrt(inv2, out=f[0]).mul_(wj)  # a1 = w J / R (sqrt(1/R^2) beats rsqrt)
    a3 = torch.mul(f[0], inv2, out=ws["b"])
    ar = torch.mul(r, a3, out=ws["p5"])
    torch.mul(ar[0:3], r[0:3], out=f[1:4])
    torch.mul(ar[0:3], r[1:4], out=f[4:7])
    if n is None:
        torch.sum(f[0:7], 1, out=out[0:7])
        out[7:].zero_()
        return out
    rn = torch.sum(torch.mul(r[0:3], n[0:3], out=p3), 0, out=ws["c"])
    torch.mul(a3, rn, out=f[7])
    torch.mul(ar[1:4], n[2:5], out=f[8:11]).addcmul_(ar[2:5], n[1:4], value=-1)  # (a3 r) x n
    torch.mul(f[1:7], rn.mul_(inv2), out=f[11:17])
    return torch.sum(f, 1, out=out)


def _kernel_sums_graph(r: Tensor, wj: Tensor, n: Tensor | None) -> Tensor:
    """:func:`_kernel_sums` without ``out=`` and in-place ops, for autograd through the
    geometry (same formulas): returns (17, *S)."""
    inv2 = 1 / (r[0:3] * r[0:3]).sum(0)
    a1 = torch.sqrt(inv2) * wj
    a3 = a1 * inv2
    ar = r * a3
    rows = [a1[None], ar[0:3] * r[0:3], ar[0:3] * r[1:4]]
    if n is None:
        f = torch.cat(rows).sum(1)
        return torch.cat([f, f.new_zeros((_NCOMP - 7,) + f.shape[1:])])
    rn = (r[0:3] * n[0:3]).sum(0)
    rows += [(a3 * rn)[None], ar[1:4] * n[2:5] - ar[2:5] * n[1:4], rows[1] * (rn * inv2),
             rows[2] * (rn * inv2)]
    return torch.cat(rows).sum(1)


def _graph(*ts: Tensor) -> bool:
    """True when autograd must see the quadrature (then no ``out=`` / in-place kernels)."""
    return torch.is_grad_enabled() and any(t.requires_grad for t in ts)


@functools.lru_cache(maxsize=16)
@normal_tensors
def _block_maps(dtype, device):
    """Per matrix (U_a, U_b, T_a, T_b): the component row of each of the 9 entries (i, j) of a
    3 x 3 block and its factor (the kernels' constants and signs)."""
    c16, k3 = 1.0 / (16 * math.pi), _K3
    sym = {}
    for k, (i, j) in enumerate(_SYM):
        sym[i, j] = sym[j, i] = k
    ij = [(i, j) for i in range(3) for j in range(3)]
    # T_a = -K3 (s I - (RN - RN^T)); (RN - RN^T)_01 = x_2, _12 = x_0, _20 = x_1, x = sum a3 r x n
    anti = {(0, 1): (10, 1), (1, 0): (10, -1), (1, 2): (8, 1), (2, 1): (8, -1),
            (2, 0): (9, 1), (0, 2): (9, -1)}
    maps = [
        ([0] * 9, [c16 if i == j else 0.0 for i, j in ij]),
        ([1 + sym[i, j] for i, j in ij], [c16] * 9),
        ([7 if i == j else anti[i, j][0] for i, j in ij],
         [-k3 if i == j else k3 * anti[i, j][1] for i, j in ij]),
        ([11 + sym[i, j] for i, j in ij], [-3 * k3] * 9),
    ]
    return [(torch.tensor(r, device=device), torch.tensor(f, dtype=dtype, device=device))
            for r, f in maps]


def _maps(c: Tensor, has_t: bool):
    return _block_maps(c.dtype, str(c.device))[:4 if has_t else 2]


def _write_rows(c: Tensor, mats: list[Tensor], s: int, has_t: bool, buf: Tensor) -> None:
    """Component sums c (17, B, m, E) of points s:s+m -> rows of the matrices (B, P, 3, E, 3);
    buf (9, B, m, E) scratch."""
    _, B, m, E = c.shape
    for (rows, fac), M in zip(_maps(c, has_t), mats, strict=False):
        if c.requires_grad:
            blk = c.index_select(0, rows) * fac.view(9, 1, 1, 1)
        else:
            blk = torch.index_select(c, 0, rows, out=buf).mul_(fac.view(9, 1, 1, 1))
        M[:, s:s + m].copy_(blk.view(3, 3, B, m, E).permute(2, 3, 0, 4, 1))


def _write_pairs(c: Tensor, mats: list[Tensor], b: Tensor, p: Tensor, e: Tensor,
                 has_t: bool) -> None:
    """Component sums c (17, K) of the pairs (b, p, e) -> their blocks of the matrices."""
    K = c.shape[1]
    _, P, _, E, _ = mats[0].shape
    # flat positions of the 9 entries [b, p, i, e, j] of every pair (one 1-D index_copy_)
    ij = torch.arange(3, device=c.device)
    base = (b * P + p) * (9 * E) + e * 3
    flat = (base[:, None, None] + ij[:, None] * (3 * E) + ij).reshape(-1)
    for (rows, fac), M in zip(_maps(c, has_t), mats, strict=False):
        blk = (c.index_select(0, rows) * fac[:, None]).view(9, K).T
        M.view(-1).index_copy_(0, flat, blk.reshape(-1))


def _gradient_sums(r: Tensor, wj: Tensor, n: Tensor | None):
    """Weighted sums of the source-point derivative parts: (K, d, d, d) each (T None)."""
    dua, dub = kelvin_displacement_gradient_parts(r)
    out = [torch.einsum("Kq,Kqijk->Kijk", wj, dua), torch.einsum("Kq,Kqijk->Kijk", wj, dub)]
    if n is None:
        return out + [None, None]
    dta, dtb = kelvin_traction_gradient_parts(r, n)
    return out + [torch.einsum("Kq,Kqijk->Kijk", wj, dta), torch.einsum("Kq,Kqijk->Kijk", wj, dtb)]


def _geometry_t(kind: str, Xt: Tensor, N: Tensor, dN: Tensor, orient: Tensor):
    """Component-first :func:`_geometry` for 3D elements Xt (3, k, K): quadrature points
    (3, Q, K), unit normals (3, Q, K) (None for segments) and Jacobians (Q, K)."""
    xq = N @ Xt
    t = dN[:, :, 0] @ Xt
    if kind == "segment":
        return xq, None, _norm0(t)
    s = dN[:, :, 1] @ Xt
    cr = torch.stack([t[1] * s[2] - t[2] * s[1], t[2] * s[0] - t[0] * s[2],
                      t[0] * s[1] - t[1] * s[0]])
    jac = _norm0(cr)
    return xq, cr * (orient / jac), jac


def _norm0(v: Tensor) -> Tensor:
    """Euclidean norm over the leading 3 components (much faster than vector_norm(dim=0))."""
    return torch.addcmul(torch.addcmul(v[0] * v[0], v[1], v[1]), v[2], v[2]).sqrt_()


def _pair_sums(kind, points, X, orient, b, p, e, n_base, level, gradient, has_t):
    """Integrals for the gathered pairs (b, p, e) (K,) with a level-``level`` composite rule of
    ``n_base`` points per direction: (17, K) component sums and, with ``gradient``, the four
    (K, 3, 3, 3) derivative sums (T parts None without normals)."""
    B, P, _ = points.shape
    E, k = X.shape[1], X.shape[2]
    xi, w, N, dN = cached_rule(kind, n_base, level, points.dtype, points.device)
    Q = w.shape[0]
    K = b.numel()
    out = points.new_empty(_NCOMP, K)
    grads = []
    rep = list(_REP)
    pts = points.reshape(B * P, 3)[:, rep]  # (B*P, 5): rows gather fast
    pair_p = b * P + p
    # the rule's points on every element once, gathered per pair, when there are enough pairs
    per_element = K * 2 >= B * E
    if per_element:
        xq, n, jac = _geometry_t(kind, X.reshape(B * E, k, 3).permute(2, 1, 0), N, dN,
                                 orient.reshape(-1))
        # element-major rows (B*E, 5*Q) so that the per-pair gathers copy contiguous rows
        xq_rows = xq[rep].permute(2, 0, 1).reshape(B * E, 5 * Q)
        n_rows = n[rep].permute(2, 0, 1).reshape(B * E, 5 * Q) if has_t else None
        wj_rows = (w[:, None] * jac).T.contiguous()  # (B*E, Q)
        pair_e = b * E + e
    per = max(1, _CHUNK_SUMS // Q)
    ws = _workspace((Q, min(per, K)), points)
    for s in range(0, K, per):
        j = slice(s, s + per)
        m = min(per, K - s)
        w_ = ws if m == ws["a"].shape[1] else _workspace((Q, m), points)
        if per_element:
            ie = pair_e[j]
            xqj = xq_rows.index_select(0, ie).view(m, 5, Q).permute(1, 2, 0)
            wj = wj_rows.index_select(0, ie).T
            nj = None
            if n_rows is not None:
                nj = w_["p5"].new_empty(5, Q, m)
                nj.copy_(n_rows.index_select(0, ie).view(m, 5, Q).permute(1, 2, 0))
        else:
            bs, es = b[j], e[j]
            xq, n, jac = _geometry_t(kind, X[bs, es].permute(2, 1, 0), N, dN, orient[bs, es])
            xqj, nj, wj = xq[rep], (n[rep] if has_t else None), w[:, None] * jac
        pj = pts.index_select(0, pair_p[j]).T[:, None]
        if _graph(xqj, wj, pj):
            r = xqj - pj
            out[:, j] = _kernel_sums_graph(r, wj, nj)
        else:
            r = torch.sub(xqj, pj, out=w_["r"])
            _kernel_sums(r, wj, nj, out[:, j], w_)
        if gradient:
            g = _gradient_sums(r[:3].permute(2, 1, 0), wj.T,
                               None if nj is None else nj[:3].permute(2, 1, 0))
            grads = [gv if not grads else (None if gv is None else torch.cat([grads[i], gv]))
                     for i, gv in enumerate(g)]
    return out, grads


def _dense_blocks(kind, points, X, orient, n_base, has_t) -> list[Tensor]:
    """Matrices (B, P, 3, E, 3) (U_a, U_b and, with normals, T_a, T_b) of every pair with the
    ``n_base`` rule, in chunks of points: each chunk's sums go to its rows while in cache."""
    B, P, _ = points.shape
    E = X.shape[1]
    xi, w, N, dN = cached_rule(kind, n_base, 0, points.dtype, points.device)
    xq, n, jac = _geometry(kind, X, N, dN, orient, 3)  # (B, E, Q, 3), (B, E, Q)
    Q = w.shape[0]
    rep = list(_REP)  # components (0, 1, 2, 0, 1), see _kernel_sums
    xq = xq.permute(3, 2, 0, 1)[rep][:, :, :, None]  # (5, Q, B, 1, E)
    wj = (w * jac).permute(2, 0, 1)[:, :, None]  # (Q, B, 1, E)
    nq = n.permute(3, 2, 0, 1)[rep][:, :, :, None] if has_t else None
    pts = points.permute(2, 0, 1)[rep][:, None, :, :, None]  # (5, 1, B, P, 1)
    mats = [points.new_empty(B, P, 3, E, 3) for _ in range(4 if has_t else 2)]
    graph = _graph(xq, wj, pts)
    step = max(1, _CHUNK_SUMS // (B * E * Q))
    ws = _workspace((Q, B, min(step, P), E), points)
    ws["out"] = points.new_empty(_NCOMP, B, min(step, P), E)
    ws["sel"] = points.new_empty(9, B, min(step, P), E)
    for s in range(0, P, step):
        m = min(step, P - s)
        w_ = ws
        if m != ws["a"].shape[2]:
            w_ = _workspace((Q, B, m, E), points)
            w_["out"] = points.new_empty(_NCOMP, B, m, E)
            w_["sel"] = points.new_empty(9, B, m, E)
        if graph:
            c = _kernel_sums_graph(xq - pts[:, :, :, s:s + m], wj, nq)
        else:
            r = torch.sub(xq, pts[:, :, :, s:s + m], out=w_["r"])
            c = _kernel_sums(r, wj, nq, w_["out"], w_)
        _write_rows(c, mats, s, has_t, w_["sel"])
    return mats


def _split_levels(Xp: Tensor, dd: Tensor, lev: Tensor) -> Tensor:
    """Per-direction composite levels of quads Xp (K, 4, 3) at distance dd (K,) with isotropic
    level lev (K,): 4 ds + dt (int64) with ls = lev - ds, lt = lev - dt, ds, dt in [0, 3].
    Direction s splits until its sub-length is below dist / (c sqrt 2) (so a square face keeps
    lev), never beyond lev."""
    tiny = torch.finfo(dd.dtype).tiny
    Ls = torch.maximum((Xp[:, 1] - Xp[:, 0]).norm(dim=-1), (Xp[:, 2] - Xp[:, 3]).norm(dim=-1))
    Lt = torch.maximum((Xp[:, 3] - Xp[:, 0]).norm(dim=-1), (Xp[:, 2] - Xp[:, 1]).norm(dim=-1))
    c = _C["quad"] * math.sqrt(2)

    def drop(L):
        lv = torch.ceil(torch.log2(c * L / dd.clamp_min(tiny))).clamp_min(0).to(torch.int64)
        return (lev - torch.minimum(lv, lev)).clamp(0, 3)

    return drop(Ls) * 4 + drop(Lt)


def gauss_integrals(points, bnd, X, orient, h, dist, collocation, gradient, has_t):
    """Gauss-Legendre integrals of every (point, element) pair as point-major matrices.

    Returns a dict "Ua", "Ub", "Ta", "Tb" (B, P*3, E*3) (T parts only with normals) and, with
    ``gradient``, "dUa", "dUb", "dTa", "dTb" as (B, P, E, 3, 3, 3) blocks. Self pairs (with
    ``collocation``) hold finite placeholders: the caller overwrites them.

    Rules: with ``collocation`` (P = E centroids, the large case), faces whose centroid lies
    farther than ``_MID`` element diameters from the point get the ``_FAR`` rule (2 x 2 points:
    the error against the 3 x 3 base rule is ~(h / dist)^4 there; see the module docstring for
    the measured change of A); the other pairs get the base rule, and
    pairs within about one element the composite rules (level ceil(log2(c h / dist))). Interior
    points use the base rule on every pair (then the composite rules).
    """
    B, P, d = points.shape
    E = bnd.num_elements
    kind = bnd.element_kind
    dtype, dev = points.dtype, points.device
    base = _BASE[kind]
    graded = collocation and not gradient and _FAR[kind] != base
    mats = _dense_blocks(kind, points, X, orient, _FAR[kind] if graded else base, has_t)
    res = []
    if gradient:  # derivative parts (interior points only: P is small) in the (K, Q, 3) layout
        xi, w, N, dN = cached_rule(kind, base, 0, dtype, dev)
        xq, n, jac = _geometry(kind, X, N, dN, orient, d)
        Q = w.shape[0]
        wj = (w * jac)[:, None].expand(B, P, E, Q).reshape(-1, Q)
        r = (xq[:, None] - points[:, :, None, None]).reshape(-1, Q, d)
        nq = None if not has_t else n[:, None].expand(B, P, E, Q, d).reshape(-1, Q, d)
        res = _gradient_sums(r, wj, nq)
    # near pairs: level = ceil(log2(c h / dist)) >= 1
    c = X.mean(2)
    rad = (X - c[:, :, None]).norm(dim=-1).amax(-1)  # (B, E)
    dc = (points[:, :, None] - c[:, None]).norm(dim=-1)
    cand = (dc - rad[:, None]) < _C[kind] * h[:, None]
    cand &= bnd.element_mask[:, None, :]
    if collocation:
        cand &= ~torch.eye(E, dtype=torch.bool, device=dev)[None]
    bi, pi, ei = torch.nonzero(cand, as_tuple=True)
    refined = None
    if bi.numel():
        dd = pair_distance(points[bi, pi], X[bi, ei]) if dist is None else dist[bi, pi, ei]
        need = _C[kind] * h[bi, ei] > dd  # the base rule is not enough: refine adaptively
        if graded:
            refined = torch.zeros_like(cand)
            refined[bi[need], pi[need], ei[need]] = True
        bi, pi, ei, dd = bi[need], pi[need], ei[need], dd[need]
    if graded:  # pairs within _MID diameters that the composite rules do not take: base rule
        mid = (dc <= _MID * h[:, None]) & bnd.element_mask[:, None, :]
        mid &= ~torch.eye(E, dtype=torch.bool, device=dev)[None]
        if refined is not None:
            mid &= ~refined
        mb, mp, me = torch.nonzero(mid, as_tuple=True)
        per = max(1, _CHUNK // base**2)
        for s in range(0, mb.numel(), per):
            j = slice(s, s + per)
            v, _ = _pair_sums(kind, points, X, orient, mb[j], mp[j], me[j], base, 0, False, has_t)
            _write_pairs(v, mats, mb[j], mp[j], me[j], has_t)
    if bi.numel():
        tiny = torch.finfo(dtype).tiny
        lev = torch.ceil(torch.log2(_C[kind] * h[bi, ei] / dd.clamp_min(tiny)))
        lev = lev.clamp(1, _LMAX[kind]).to(torch.int64)
        flat = (bi * P + pi) * E + ei
        key = lev
        if graded and kind == "quad":
            # deeper levels: split each direction by its own length (elongated faces, e.g. a
            # slab's side walls, need no fine split across); square faces: the same rule
            key = lev * 16 + _split_levels(X[bi, ei], dd, lev)
        for kv in torch.unique(key).tolist():
            sel = torch.nonzero(key == kv)[:, 0]
            level = kv // 16 if key is not lev else kv
            nb, lk = base, level
            if graded and kind == "quad" and level in _NEAR_GAUSS and kv % 16 == 0:
                nb, lk = _NEAR_GAUSS[level], 0  # (near-)square faces only
            elif graded and kind == "quad":
                lk = (level - (kv % 16) // 4, level - kv % 4)
            Qk = cached_rule(kind, nb, lk, dtype, dev)[1].shape[0]
            per = max(1, _CHUNK // Qk)
            for s in range(0, sel.numel(), per):
                j = sel[s:s + per]
                v, g = _pair_sums(kind, points, X, orient, bi[j], pi[j], ei[j], nb, lk,
                                  gradient, has_t)
                _write_pairs(v, mats, bi[j], pi[j], ei[j], has_t)
                for i, gv in enumerate(g):
                    if gv is not None:
                        res[i] = res[i].index_copy(0, flat[j], gv)
    out = {k: M.view(B, P * 3, E * 3) for k, M in zip(["Ua", "Ub", "Ta", "Tb"], mats, strict=False)}
    if gradient:
        for name, v in zip(["dUa", "dUb", "dTa", "dTb"], res, strict=True):
            if v is not None:
                out[name] = v.reshape((B, P, E) + v.shape[1:])
    return out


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
    # all 3 or 4 edges of every face at once: (B, E, k, ...) sub-triangles (centroid, edge)
    v1 = X - c[:, :, None]
    v2 = torch.roll(X, -1, 2) - c[:, :, None]
    et = v2 - v1
    et = et / et.norm(dim=-1, keepdim=True)
    foot = v1 - (v1 * et).sum(-1, keepdim=True) * et
    hh = foot.norm(dim=-1)
    eh = foot / hh[..., None]
    p1 = torch.atan2((v1 * et).sum(-1), hh)
    p2 = torch.atan2((v2 * et).sum(-1), hh)
    ua = (hh * (torch.asinh(torch.tan(p2)) - torch.asinh(torch.tan(p1)))).sum(-1)
    ua = ua[..., None, None] * eye
    phi = p1[..., None] + (p2 - p1)[..., None] * gq  # (B, E, k, q)
    wq = (p2 - p1)[..., None] * gw
    cs, sn = torch.cos(phi), torch.sin(phi)
    R = hh[..., None] / cs
    # e(phi) = cos eh + sin et: sum_q w R e e^T from the three angular moments
    wr = wq * R
    mcc, mss, mcs = (wr * cs * cs).sum(-1), (wr * sn * sn).sum(-1), (wr * cs * sn).sum(-1)
    hht = eh[..., :, None] * et[..., None, :]
    ub = (mcc[..., None, None] * (eh[..., :, None] * eh[..., None, :])
          + mss[..., None, None] * (et[..., :, None] * et[..., None, :])
          + mcs[..., None, None] * (hht + hht.transpose(-1, -2))).sum(2)
    # sum_q w ln R (e n^T - n e^T) with e linear in (cos, sin)
    wl = wq * torch.log(R)
    e_ = (wl * cs).sum(-1)[..., None] * eh + (wl * sn).sum(-1)[..., None] * et  # (B, E, k, 3)
    e_ = e_.sum(2)
    en = e_[..., :, None] * nrm[..., None, :]
    ta = en - en.transpose(-1, -2)
    return ua / (16 * math.pi), ub / (16 * math.pi), ta / (8 * math.pi)
