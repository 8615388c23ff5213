"""Occluders in front of the tissue (instrument shafts, tool heads), and placing one over a
chosen part of an outline or of a set of points."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import cv2
import numpy as np

from ..._checks import ShapeError
from ._common import _NEAR, _SCALE, _SHIFT, GeneratorLike, _check_fraction, _rng, _to_numpy
from .pinhole import PinholeCamera


@dataclass(frozen=True, eq=False)
class Occluder:
    """An instrument in front of the tissue: a tube of ``radius`` around a polyline.

    One point is a disc (tool head), two a capsule (instrument shaft), more a band (e.g. over
    an arc of the outline). In the world frame the points are 3D [m] and the radius is in
    metres (drawn with the projected radius at each point's depth); in the pixel frame the
    points are 2D [px] and the radius is in px. Occluders always hide the tissue they cover.

    Attributes:
        points: (P, 3) world or (P, 2) pixels.
        radius: float, m or px.
        frame: "world" | "pixels".
    """

    points: np.ndarray
    radius: float
    frame: Literal["world", "pixels"] = "world"

    def __post_init__(self):
        if self.frame not in ("world", "pixels"):
            raise ShapeError(f"frame: expected 'world' or 'pixels', got {self.frame!r}")
        d = 3 if self.frame == "world" else 2
        pts = _to_numpy(self.points, "points", ["P", d]).copy()
        if len(pts) == 0:
            raise ShapeError("points: expected at least one point, got (0, d)")
        pts.setflags(write=False)
        object.__setattr__(self, "points", pts)
        r = float(self.radius)
        if not math.isfinite(r) or r <= 0:
            raise ShapeError(f"radius: expected a value > 0, got {r}")
        object.__setattr__(self, "radius", r)

    def pixel_outline(self, camera: PinholeCamera, n: int = 48) -> list[np.ndarray]:
        """Convex pieces (one per segment, or the disc) as (K, 2) pixel polygons."""
        if self.frame == "world":
            pix, z = camera.project(self.points)
            if (z <= _NEAR).any():
                raise ShapeError("occluder: a point lies behind the camera")
            radii = self.radius * 0.5 * (camera.fx + camera.fy) / z
        else:
            pix = self.points
            radii = np.full(len(pix), self.radius)
        ang = np.linspace(0, 2 * np.pi, n, endpoint=False)
        # circumscribe the true circle so that the polygon covers it (r / cos(pi/n))
        circle = np.stack([np.cos(ang), np.sin(ang)], -1) / math.cos(math.pi / n)
        discs = [p + r * circle for p, r in zip(pix, radii, strict=True)]
        if len(discs) == 1:
            return discs
        pieces = []
        for a, b in zip(discs[:-1], discs[1:], strict=True):
            both = np.concatenate([a, b]).astype(np.float32)
            pieces.append(cv2.convexHull(both)[:, 0].astype(np.float64))
        return pieces


def shaft(start, end, radius: float = 0.004, *, frame: Literal["world", "pixels"] = "world"):
    """An instrument shaft: capsule from ``start`` to ``end`` (default radius 4 mm, an 8 mm
    dVRK instrument)."""
    return Occluder(np.stack([np.asarray(_to_numpy(start, "start")),
                              np.asarray(_to_numpy(end, "end"))]), radius, frame)


def tool_head(centre, radius: float = 0.005, *, frame: Literal["world", "pixels"] = "world"):
    """A tool head: a disc around ``centre``."""
    return Occluder(_to_numpy(centre, "centre")[None], radius, frame)


def draw_occluders(camera: PinholeCamera, occluders: Sequence[Occluder]) -> np.ndarray:
    """(H, W) bool image of the pixels the occluders cover."""
    img = np.zeros((camera.height, camera.width), np.uint8)
    for occ in _check_occluders(occluders):
        for poly in occ.pixel_outline(camera):
            cv2.fillConvexPoly(img, np.round(poly * _SCALE).astype(np.int32), 255,
                               cv2.LINE_8, _SHIFT)
    return img > 0


def _check_occluders(occluders) -> tuple[Occluder, ...]:
    if isinstance(occluders, Occluder):
        return (occluders,)
    occluders = tuple(occluders or ())
    for k, occ in enumerate(occluders):
        if not isinstance(occ, Occluder):
            raise ShapeError(f"occluders[{k}]: expected an Occluder, got {type(occ).__name__}")
    return occluders


def occluder_hiding_outline(
    contour, fraction: float, *, start: float = 0.0, width: float = 40.0
) -> Occluder:
    """A band (pixel-frame occluder) over an arc holding ``fraction`` of a closed outline.

    The band follows the outline from arc-length position ``start`` (fraction of the
    perimeter in [0, 1)) with a radius of ``width / 2`` px; its length is chosen by bisection
    so that ``fraction`` of the contour's points fall under it (within one point).

    Args:
        contour: (P, 2) closed outline in pixels (e.g. ``observe_contour(...).points``).
        fraction: in (0, 1).
    """
    pts = _to_numpy(contour, "contour", ["P", 2])
    fraction = _check_fraction(fraction)
    if len(pts) < 8:
        raise ShapeError(f"contour: expected at least 8 points, got {len(pts)}")
    closed = np.concatenate([pts, pts[:1]])
    seg = np.linalg.norm(np.diff(closed, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    L = s[-1]
    radius = 0.5 * float(width)
    target = fraction * len(pts)

    def band(length: float) -> Occluder:
        a = (float(start) % 1.0) * L
        q = np.linspace(a, a + max(length, 1e-9), max(int(length / 2.0) + 2, 2)) % L
        xy = np.stack([np.interp(q, s, closed[:, 0]), np.interp(q, s, closed[:, 1])], -1)
        return Occluder(xy, radius, "pixels")

    def hidden(occ: Occluder) -> int:
        (x0, y0), (x1, y1) = np.floor(pts.min(0)) - radius - 2, np.ceil(pts.max(0)) + radius + 2
        img = np.zeros((int(y1 - y0) + 1, int(x1 - x0) + 1), np.uint8)
        for poly in occ.pixel_outline(_PIXEL_CAMERA):
            cv2.fillConvexPoly(img, np.round((poly - [x0, y0]) * _SCALE).astype(np.int32),
                               255, cv2.LINE_8, _SHIFT)
        ij = np.round(pts - [x0, y0]).astype(int)
        return int((img[ij[:, 1], ij[:, 0]] > 0).sum())

    lo, hi = 0.0, L
    best = band(fraction * L)
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        best = band(mid)
        n = hidden(best)
        if abs(n - target) <= 1:
            break
        lo, hi = (mid, hi) if n < target else (lo, mid)
    return best


# a camera with no role but to let pixel-frame occluders draw themselves
_PIXEL_CAMERA = PinholeCamera(1.0, 1.0, 0.0, 0.0, 1, 1)


def occluder_hiding_points(
    pixels, fraction: float, *, centre=None, generator: GeneratorLike = None
) -> Occluder:
    """A disc (pixel-frame occluder) covering ``fraction`` of the given image points.

    Args:
        pixels: (N, 2) pixel positions of the points to hide from (e.g. the visible surface
            samples, ``observe_surface(...).pixels[valid]``).
        fraction: in (0, 1).
        centre: (2,) disc centre in px; default a point of the set drawn with ``generator``.
    Returns:
        The disc whose radius lies between the distances of the k-th and (k+1)-th nearest
        points, k = round(fraction N), so that (up to pixel rounding) k points are hidden.
    """
    pts = _to_numpy(pixels, "pixels", ["N", 2])
    fraction = _check_fraction(fraction)
    if len(pts) < 2:
        raise ShapeError(f"pixels: expected at least 2 points, got {len(pts)}")
    if centre is None:
        centre = pts[_rng(generator).integers(len(pts))]
    centre = _to_numpy(centre, "centre", [2])
    d = np.sort(np.linalg.norm(pts - centre, axis=1))
    k = min(max(int(round(fraction * len(pts))), 1), len(pts) - 1)
    radius = max(0.5 * (d[k - 1] + d[k]), 0.5)
    return Occluder(centre[None], radius, "pixels")
