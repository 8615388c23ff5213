"""Distances between points and boundary elements (near-pair detection, clearance)."""

from __future__ import annotations

import torch
from torch import Tensor

from .boundary import Boundary

__all__ = ["check_clearance", "check_segment_clearance", "pair_distance", "point_element_distance"]


def pair_distance(p: Tensor, x: Tensor) -> Tensor:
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
    return pair_distance(points[:, :, None], bnd.element_nodes()[:, None])


def check_clearance(points: Tensor, bnd: Boundary, min_distance: float) -> Tensor:
    """(B, P, E) point-element distances; raise ValueError when a point lies within
    ``min_distance`` element sizes of an active element."""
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


def check_segment_clearance(points: Tensor, bnd: Boundary, min_distance: float,
                            x: Tensor | None = None) -> None:
    """:func:`check_clearance` for segment elements without the distances: the same test
    ``|p - foot| < min_distance L`` in squared form on (B, P, E) components (one host sync);
    a hit re-runs :func:`check_clearance` for the message. ``x``: ``bnd.element_nodes()``
    when the caller has it."""
    if x is None:
        x = bnd.element_nodes()  # (B, E, 2, d)
    tiny = torch.finfo(x.dtype).tiny
    k2 = min_distance * min_distance
    if points.shape[0] * points.shape[1] * x.shape[1] < 4096:  # few pairs: fewest operations
        a = x[:, None, :, 0]  # (B, 1, E, d)
        ab = x[:, None, :, 1] - a
        rel = points[:, :, None] - a  # (B, P, E, d)
        ab2 = torch.linalg.vecdot(ab, ab)  # (B, 1, E): squared length (= squared diameter)
        s = (torch.linalg.vecdot(rel, ab) / ab2.clamp_min(tiny)).clamp_(0, 1)
        off = torch.addcmul(rel, s[..., None], ab, value=-1)
        near = torch.linalg.vecdot(off, off) < k2 * ab2
    else:  # many pairs: per-coordinate (B, P, E) arrays (no reductions over a size-d dim)
        d = x.shape[-1]
        ab = [(x[:, :, 1, k] - x[:, :, 0, k])[:, None] for k in range(d)]  # (B, 1, E)
        rel = [points[:, :, k, None] - x[:, None, :, 0, k] for k in range(d)]  # (B, P, E)
        ab2 = _dot(ab, ab)
        s = (_dot(rel, ab) / ab2.clamp_min(tiny)).clamp_(0, 1)
        off = [torch.addcmul(r, s, v, value=-1) for r, v in zip(rel, ab, strict=True)]
        near = _dot(off, off) < k2 * ab2
    if not bool(bnd.element_mask.all()):
        near = near & bnd.element_mask[:, None, :]
    if bool(near.any()):
        check_clearance(points, bnd, min_distance)


def _dot(u: list[Tensor], v: list[Tensor]) -> Tensor:
    """sum_k u_k v_k of per-coordinate tensors (broadcasting)."""
    out = u[0] * v[0]
    for a, b in zip(u[1:], v[1:], strict=True):
        out = torch.addcmul(out, a, b)
    return out
