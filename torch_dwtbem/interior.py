"""Gripper points kept inside the observed boundary: the BEM's interior points.

The BEM holds for points inside the body. A gripper holds the top surface while a contour is
the silhouette's widest belt, so a gripper's projection can come close to, or after large
motions cross, the outline; a surface's slab has side walls a gripper can drift through. The
servo moves such points just inside (a margin of segment lengths from the boundary) before it
asks the BEM for A(nu) there, and refuses a point far outside a well-seen outline.
"""

from __future__ import annotations

import torch
from torch import Tensor

# gripper points outside a contour by more than this fraction of its bounding-box diagonal
# are refused (the scene holds as "invalid"), not moved inside
_FAR_OUTSIDE = 0.25


def _keep_inside(points: Tensor, nodes: Tensor, *, closed: bool, margin: float = 0.5,
                 passes: int = 4, refuse_far: Tensor | None = None) -> Tensor:
    """Gripper points (B, M, d) kept at least ``margin`` mean segment lengths from a polyline
    of nodes (B, N, d) and, for closed 2D contours, inside it.

    A gripper holds the top surface while the contour is the silhouette's widest belt, so its
    projection can come close to (or, after large motions, cross) the outline; the BEM's
    interior identity needs interior points. Offending points move to the nearest boundary
    point plus ``margin`` segment lengths inwards (2D) or away from the curve (3D). A moved
    point can land near another element (a concave bend, a corner): the test runs again on
    it, up to ``passes`` times. Only the moved points are tested again (each on its own
    scene's polyline: the others cannot have changed), so the repeats cost little. A point
    far outside a closed 2D outline is refused (see :func:`_keep_inside_once`).
    """
    moved, bad = _keep_inside_once(points, nodes, closed=closed, margin=margin,
                                   refuse_far=refuse_far)
    if bad is None or passes <= 1:
        return moved
    scene, which = torch.nonzero(bad, as_tuple=True)
    sub, sub_nodes = moved[scene, which][:, None], nodes[scene]  # (n, 1, d), (n, N, d)
    for _ in range(passes - 1):
        # a moved point lies the margin from its own nearest boundary point by construction,
        # and round-off puts most of them a hair closer (73 % of the re-tested points of a
        # contour benchmark run, each costing another pass that moved it by ~1e-13): the
        # re-test asks for another element closer than the margin, less 1e-9 of it
        sub_moved, sub_bad = _keep_inside_once(sub, sub_nodes, closed=closed, margin=margin,
                                               slack=1e-9)
        if sub_bad is None:
            break
        sub = sub_moved
    else:  # the passes ran out: the last moves were not tested
        if closed and points.shape[-1] == 2:
            # the step towards the centroid can miss a concave outline's inside (a point
            # beside a notch): one still outside steps in along the inward normal at its
            # nearest boundary point instead (the BEM refuses points outside the body)
            out = ~_inside_polygon(sub, sub_nodes)[:, 0]
            if bool(out.any()):
                sub = sub.clone()
                sub[out] = _step_in_along_normal(sub[out], sub_nodes[out], margin, passes)
    moved = moved.clone()
    moved[scene, which] = sub[:, 0]
    return moved


def _inside_polygon(points: Tensor, nodes: Tensor) -> Tensor:
    """(B, M) bool: points (B, M, 2) inside the closed polygon of nodes (B, N, 2)."""
    return _winding_inside(points[:, :, None] - nodes[:, None])


def _winding_inside(rel: Tensor) -> Tensor:
    """(B, M) bool from rel = point - node (B, M, N, 2) of a closed polygon: the winding
    number, the sum of the angles the segments subtend (from ra = node - point, rb =
    roll(ra); the cross and dot products of (ra, rb) equal those of (rel, roll(rel)): two
    sign flips)."""
    rb = torch.roll(rel, -1, 2)
    x, y, xb, yb = rel[..., 0], rel[..., 1], rb[..., 0], rb[..., 1]
    return torch.atan2(x * yb - y * xb, x * xb + y * yb).sum(-1).abs() > torch.pi


def _step_in_along_normal(points: Tensor, nodes: Tensor, margin: float, passes: int) -> Tensor:
    """Points (n, 1, 2) outside the positively oriented polygons nodes (n, N, 2), each moved
    to its nearest boundary point plus ``margin`` mean segment lengths along the inward
    normal there (the mean of the two segments' normals at a vertex), repeated up to
    ``passes`` times while outside."""
    a, b = nodes, torch.roll(nodes, -1, 1)
    seg = b - a
    length = torch.linalg.vector_norm(seg, dim=-1)  # (n, N)
    h = margin * length.mean(1)
    # inward = left of each segment of a counter-clockwise (positive area) polygon
    normal = torch.stack([-seg[..., 1], seg[..., 0]], -1) / length.clamp_min(1e-300)[..., None]
    for _ in range(passes):
        _, t, foot, _, k = _closest_on_segments(points, a, seg, length)
        tk = t.gather(2, k[..., None])[..., 0]
        nk = normal.gather(1, k[..., None].expand(-1, -1, 2))
        # at a segment's ends the vertex normal: with the previous or the next segment's
        prev = normal.gather(1, ((k - 1) % normal.shape[1])[..., None].expand(-1, -1, 2))
        nxt = normal.gather(1, ((k + 1) % normal.shape[1])[..., None].expand(-1, -1, 2))
        n_in = torch.where((tk <= 0)[..., None], nk + prev,
                           torch.where((tk >= 1)[..., None], nk + nxt, nk))
        n_in = n_in / torch.linalg.vector_norm(n_in, dim=-1, keepdim=True).clamp_min(1e-300)
        points = _nearest(foot, k) + h[:, None, None] * n_in
        if bool(_inside_polygon(points, nodes).all()):
            break
    return points


def _refuse_far_outside(dmin: Tensor, inside: Tensor, nodes: Tensor, scenes: Tensor) -> None:
    """ValueError when a point (distance dmin (B, M) from the closed outline nodes (B, N, 2),
    ``inside`` (B, M) bool) lies outside it by more than ``_FAR_OUTSIDE`` of its size, in the
    scenes ``scenes`` (B,) bool: not a small crossing to correct but a wrong frame or unit
    (1000 px off, every gripper went to the same boundary point and the step ran on)."""
    extent = torch.linalg.vector_norm(nodes.amax(1) - nodes.amin(1), dim=-1)  # (B,)
    far = ~inside & (dmin > _FAR_OUTSIDE * extent[:, None]) & scenes.to(inside.device)[:, None]
    if bool(far.any()):
        b, g = [int(v) for v in torch.nonzero(far)[0]]
        raise ValueError(
            f"gripper_points: gripper {g} of scene {b} lies {float(dmin[b, g]):.4g} outside "
            f"the observed outline, more than {_FAR_OUTSIDE:g} of its size "
            f"({float(extent[b]):.4g}): are the points in the feedback's frame and units?")


def _keep_inside_once(points: Tensor, nodes: Tensor, *, closed: bool, margin: float,
                      slack: float = 0.0, refuse_far: Tensor | None = None
                      ) -> tuple[Tensor, Tensor | None]:
    """One pass of :func:`_keep_inside`: the points and which of them moved ((B, M) bool;
    ``points`` itself and None when none moves). A point moves when it is closer to the
    polyline than ``margin (1 - slack)`` mean segment lengths (or outside a closed 2D one).
    ``refuse_far`` (B,) bool: scenes where a point far outside a closed 2D polyline raises
    (:func:`_refuse_far_outside`; None: none)."""
    a = nodes
    b = torch.roll(nodes, -1, 1) if closed else nodes[:, 1:]
    a = a if closed else nodes[:, :-1]
    seg = b - a  # (B, K, d)
    length = torch.linalg.vector_norm(seg, dim=-1)
    h = margin * length.mean(1)  # (B,)
    rel, _, foot, dmin, k = _closest_on_segments(points, a, seg, length)
    bad = dmin < h[:, None] * (1 - slack)
    if closed and points.shape[-1] == 2:
        inside = _winding_inside(rel)
        bad = bad | ~inside
        if not bool(bad.any()):  # the usual case: every point is well inside
            return points, None
        if refuse_far is not None:
            _refuse_far_outside(dmin, inside, nodes, refuse_far)
        nearest = _nearest(foot, k)
        centroid = nodes.mean(1, keepdim=True)
        # inward = towards the interior: from the boundary point towards the polygon's centroid
        # when outside, away from the boundary when inside
        away = torch.where(inside[..., None], points - nearest, centroid - nearest)
    else:
        if not bool(bad.any()):
            return points, None
        nearest = _nearest(foot, k)
        away = points - nearest
    norm = torch.linalg.vector_norm(away, dim=-1, keepdim=True)
    fallback = torch.zeros_like(away)
    fallback[..., -1] = 1.0
    direction = torch.where(norm > 1e-12, away / norm.clamp_min(1e-300), fallback)
    safe = nearest + h[:, None, None] * direction
    return torch.where(bad[..., None], safe, points), bad


def _closest_on_segments(points: Tensor, a: Tensor, seg: Tensor, length: Tensor):
    """Points (B, M, d) against segments a -> a + seg (B, K, d) of lengths (B, K): rel =
    point - a (B, M, K, d), the clamped parameter t and foot point of each segment
    ((B, M, K), (B, M, K, d)), and the nearest one's distance and index ((B, M) each)."""
    rel = points[:, :, None] - a[:, None]
    t = ((rel * seg[:, None]).sum(-1) / (length**2).clamp_min(1e-300)[:, None]).clamp(0, 1)
    foot = a[:, None] + t[..., None] * seg[:, None]
    dmin, k = torch.linalg.vector_norm(points[:, :, None] - foot, dim=-1).min(-1)
    return rel, t, foot, dmin, k


def _nearest(foot: Tensor, k: Tensor) -> Tensor:
    """foot[b, m, k[b, m]]: (B, M, K, d), (B, M) -> (B, M, d)."""
    return torch.gather(foot, 2, k[..., None, None].expand(-1, -1, 1, foot.shape[-1]))[:, :, 0]


def _keep_inside_grid(points: Tensor, grid: Tensor, along: Tensor) -> Tensor:
    """Points (B, M, 3) kept inside the side walls of the slab under a surface grid
    (B, h, w, 3) extruded by ``along`` (B, 3): the walls run parallel to ``along``, so the
    test is the 2D one on the grid's border ring projected across it (exact for the walls at
    every depth); the component along ``along`` is unchanged."""
    B, h, w, _ = grid.shape
    flat = grid.reshape(B, h * w, 3)
    centre = flat.mean(1, keepdim=True)
    v = along / along.norm(dim=-1, keepdim=True).clamp_min(1e-300)
    # in-plane axes across v: the grid's first row direction without its part along v (its
    # first column's when the row runs along v: a grid seen edge-on)
    tiny = 1e-9
    e1 = grid[:, 0, -1] - grid[:, 0, 0]
    alt = grid[:, -1, 0] - grid[:, 0, 0]
    e1 = e1 - (e1 * v).sum(-1, keepdim=True) * v
    alt = alt - (alt * v).sum(-1, keepdim=True) * v
    e1 = torch.where(e1.norm(dim=-1, keepdim=True) > tiny * alt.norm(dim=-1, keepdim=True),
                     e1, alt)
    e1 = e1 / e1.norm(dim=-1, keepdim=True).clamp_min(1e-300)
    e2 = torch.linalg.cross(v, e1)
    axes = torch.stack([e1, e2], 1)  # (B, 2, 3)
    ring = torch.cat([grid[:, 0, :], grid[:, 1:, -1], grid[:, -1, :-1].flip(1),
                      grid[:, 1:-1, 0].flip(1)], 1)  # the border loop, in order
    to2 = lambda x: ((x - centre)[:, :, None] * axes[:, None]).sum(-1)  # noqa: E731
    ring2, p2 = to2(ring), to2(points)
    area = 0.5 * (ring2[..., 0] * ring2.roll(-1, 1)[..., 1]
                  - ring2.roll(-1, 1)[..., 0] * ring2[..., 1]).sum(1)
    ring2 = torch.where(area[:, None, None] < 0, ring2.flip(1), ring2)
    moved = _keep_inside(p2, ring2, closed=True)
    return points + ((moved - p2)[..., None] * axes[:, None]).sum(-2)
