"""Observations: contours, feature curves, tracked points and surfaces, amodal with a
visibility mask, with noise."""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

from ..._checks import ShapeError
from ...perception import _smooth_chain, contour_from_mask
from ._common import (
    _NEAR,
    Cull,
    Frame,
    GeneratorLike,
    Hidden,
    _check_nonneg,
    _mesh,
    _rng,
    _to_index,
    _to_numpy,
)
from .occluders import Occluder
from .pinhole import PinholeCamera
from .render import DepthRender, Silhouette, _plane_depth, render_depth, render_silhouette


def _contour_from_mask(mask: np.ndarray, smooth: float = 0.0) -> np.ndarray:
    """The largest outline of a mask through :func:`torch_dwtbem.perception.contour_from_mask`
    (one definition of the outline for the whole library); (0, 2) for an empty mask."""
    if not mask.any():
        return np.zeros((0, 2))
    return np.asarray(contour_from_mask(mask, smooth=smooth), dtype=np.float64).reshape(-1, 2)


def _lookup(image: np.ndarray, pixels: np.ndarray, outside=False) -> np.ndarray:
    """image value at the nearest pixel of each (..., 2) position (``outside`` beyond)."""
    ij = np.round(pixels).astype(np.int64)
    h, w = image.shape
    inside = (ij[..., 0] >= 0) & (ij[..., 0] < w) & (ij[..., 1] >= 0) & (ij[..., 1] < h)
    out = np.full(pixels.shape[:-1], outside, dtype=image.dtype)
    out[inside] = image[ij[..., 1][inside], ij[..., 0][inside]]
    return out


def _hide(values: np.ndarray, visible: np.ndarray, hidden: Hidden) -> np.ndarray:
    if hidden not in ("keep", "nan"):
        raise ShapeError(f"hidden: expected 'keep' or 'nan', got {hidden!r}")
    if hidden == "nan":
        values = values.copy()
        values[~visible] = np.nan
    return values


class ContourObservation(NamedTuple):
    """Amodal silhouette outline of one scene.

    points: (P, 2) float64 ordered outline in px, not closed, positive shoelace area
        (+ pixel noise); (0, 2) if nothing is seen.
    visible: (P,) bool, False where an occluder covers the outline point.
    silhouette: the :class:`Silhouette` it came from (its ``visible`` image is the occluded
        segmentation a real system would see).
    """

    points: np.ndarray
    visible: np.ndarray
    silhouette: Silhouette

    @property
    def completeness(self) -> float:
        return float(self.visible.mean()) if len(self.visible) else 0.0


def observe_contour(
    camera: PinholeCamera, nodes, faces, *, occluders: Sequence[Occluder] = (),
    pixel_noise: float = 0.0, generator: GeneratorLike = None, hidden: Hidden = "keep",
    cull: Cull = "none", smooth: float = 0.0,
) -> ContourObservation:
    """Silhouette contour with per-point visibility under occluders.

    The outline is the largest outer contour of the amodal mask (``cv2.findContours``,
    ``CHAIN_APPROX_NONE``: points on pixel centres); a point is invisible where an occluder
    covers its pixel. Pixel noise models the segmentation's: Gaussian, sigma in px per chain
    point, added to the pixel chain *before* the ``smooth`` filter, as a perception pipeline
    smooths a noisy mask's outline (the filter is linear: the smoothed outline plus the
    smoothed noise). White noise added after it would turn the arc-length sampling into a
    random walk (0.5 px on the liver's ~2000-point outline: a 6 px RMS sample-wise error of
    its 256-sample signal, against 0.3 px smoothed).

    Args:
        camera, nodes (V, 3), faces (F, 3), occluders, cull: as :func:`render_silhouette`.
        pixel_noise: sigma [px]; generator: seed / numpy or torch Generator.
        hidden: "keep" (amodal values) or "nan" at invisible points.
        smooth: Gaussian sigma (in outline points) of a circular smoothing along the pixel
            chain (removes the staircase; see :func:`~torch_dwtbem.perception.contour_from_mask`).
    """
    pixel_noise = _check_nonneg(pixel_noise, "pixel_noise")
    sil = render_silhouette(camera, nodes, faces, occluders=occluders, cull=cull)
    pts = _contour_from_mask(sil.mask, smooth)
    visible = ~_lookup(sil.occlusion, pts, outside=False)
    if pixel_noise > 0 and len(pts):
        noise = _rng(generator).normal(0.0, pixel_noise, pts.shape)
        pts = pts + (_smooth_chain(noise, smooth, closed=True) if smooth > 0 else noise)
    return ContourObservation(_hide(pts, visible, hidden), visible, sil)


def _visible_points(
    render: DepthRender, pixels: np.ndarray, depth: np.ndarray, tolerance: float
) -> tuple[np.ndarray, np.ndarray]:
    """Self-occlusion (z-buffer) test and occluder test for points at (pixels, depth).

    Returns (unoccluded_by_tissue (N,), not_under_occluder (N,)). A point is seen by the
    z-buffer when its depth is not behind the visible surface at its pixel by more than
    ``tolerance``; where the nearest pixel is empty (a point right on the rim), the 3 x 3
    neighbourhood's farthest surface is used.
    """
    cam = render.camera
    surf, tri = render.surface_depth(pixels)
    in_img = cam.in_image(pixels) & (depth > _NEAR)
    empty = in_img & ~np.isfinite(surf)
    if empty.any():
        ij = np.round(pixels[empty]).astype(np.int64)
        best = np.full(len(ij), np.nan)
        for dy in (-1, 0, 1):
            for dx in (-1, 0, 1):
                q = ij + [dx, dy]
                ok = (q[:, 0] >= 0) & (q[:, 0] < cam.width) & (q[:, 1] >= 0) & (
                    q[:, 1] < cam.height)
                t = np.full(len(q), -1, np.int64)
                t[ok] = render.triangle[q[ok, 1], q[ok, 0]]
                dz = _plane_depth(render.planes, t, cam.rays(pixels[empty]))
                best = np.fmax(best, dz)
        surf = surf.copy()
        surf[empty] = best
    with np.errstate(invalid="ignore"):
        seen = in_img & np.isfinite(surf) & (depth <= surf + tolerance)
    free = ~_lookup(render.occlusion, pixels, outside=True)
    return seen, free & in_img


class CurveObservation(NamedTuple):
    """A feature curve (surface node chain) seen by the camera.

    pixels: (L, 2) projected curve in px (+ pixel noise).
    points: (L, 3) 3D points [m] in the requested frame, measured: the noisy pixel
        back-projected at the visible surface's depth there (+ depth noise).
    depth: (L,) measured camera depth [m].
    visible: (L,) bool: in the image, not behind the surface by more than the tolerance
        (z-buffer), and not under an occluder.
    """

    pixels: np.ndarray
    points: np.ndarray
    depth: np.ndarray
    visible: np.ndarray


def _observe_nodes(
    camera, nodes, faces, ids, *, occluders, pixel_noise, depth_noise, generator, hidden,
    frame, depth_tolerance, render, cull, dropout=0.0, positions=None,
):
    v, f = _mesh(nodes, faces)
    pixel_noise = _check_nonneg(pixel_noise, "pixel_noise")
    depth_noise = _check_nonneg(depth_noise, "depth_noise")
    depth_tolerance = _check_nonneg(depth_tolerance, "depth_tolerance")
    if frame not in ("world", "camera"):
        raise ShapeError(f"frame: expected 'world' or 'camera', got {frame!r}")
    if positions is None:
        positions = v[_to_index(ids, "ids", len(v), ["L"])]
    if render is None:
        render = render_depth(camera, v, f, occluders=occluders, cull=cull)
    elif not isinstance(render, DepthRender) or render.camera is not camera:
        raise ShapeError("render: expected a DepthRender made with this camera")
    pix, z = camera.project(positions)
    seen, free = _visible_points(render, pix, z, depth_tolerance)
    visible = seen & free
    rng = _rng(generator)
    if dropout > 0:
        visible &= rng.random(len(positions)) >= dropout  # ids is None for observe_points
    noisy = pix + rng.normal(0.0, pixel_noise, pix.shape) if pixel_noise > 0 else pix
    d, _ = render.surface_depth(noisy)
    # where the surface lookup fails (hidden points, rim) fall back to the node's own depth
    d = np.where(visible & np.isfinite(d), d, z)
    if depth_noise > 0:
        d = d + rng.normal(0.0, depth_noise, d.shape)
    pts = camera.unproject(noisy, d, frame=frame)
    return (_hide(noisy, visible, hidden), _hide(pts, visible, hidden),
            _hide(d, visible, hidden), visible)


def observe_curve(
    camera: PinholeCamera, nodes, faces, curve, *, occluders: Sequence[Occluder] = (),
    pixel_noise: float = 0.0, depth_noise: float = 0.0, generator: GeneratorLike = None,
    hidden: Hidden = "keep", frame: Frame = "world", depth_tolerance: float = 1e-3,
    render: DepthRender | None = None, cull: Cull = "none",
) -> CurveObservation:
    """Projected and 3D feature curve with per-point visibility.

    Args:
        camera, nodes (V, 3), faces (F, 3), occluders, cull: as :func:`render_silhouette`.
        curve: (L,) int surface node ids along the curve.
        pixel_noise: sigma [px]; depth_noise: sigma [m]; generator: seed / Generator.
        depth_tolerance: how far [m] behind the visible surface a point may lie and still be
            seen (z-buffer test).
        render: a :class:`DepthRender` of the same scene to reuse (else one is made).
        frame: frame of ``points``.
    """
    return CurveObservation(*_observe_nodes(
        camera, nodes, faces, curve, occluders=occluders, pixel_noise=pixel_noise,
        depth_noise=depth_noise, generator=generator, hidden=hidden, frame=frame,
        depth_tolerance=depth_tolerance, render=render, cull=cull,
    ))


class FeatureObservation(NamedTuple):
    """Tracked texture features (material points) in one frame.

    ids: (K,) node ids tracked.  pixels: (K, 2) px (+ noise).
    points: (K, 3) [m] from the depth map at the noisy pixel (+ depth noise).
    depth: (K,) measured depth [m].  visible: (K,) bool (False = dropout: hidden by tissue
    or an occluder, outside the image, or a random tracking loss).
    """

    ids: np.ndarray
    pixels: np.ndarray
    points: np.ndarray
    depth: np.ndarray
    visible: np.ndarray


def observe_features(
    camera: PinholeCamera, nodes, faces, ids, *, occluders: Sequence[Occluder] = (),
    pixel_noise: float = 0.0, depth_noise: float = 0.0, dropout: float = 0.0,
    generator: GeneratorLike = None, hidden: Hidden = "keep", frame: Frame = "world",
    depth_tolerance: float = 1e-3, render: DepthRender | None = None, cull: Cull = "none",
) -> FeatureObservation:
    """Tracked features: chosen surface material points seen through the camera.

    The simulated tracker of ``method.md`` section 1 (the paper tracks 3 to 8 texture
    features): each node is projected, tested for visibility (z-buffer, occluders), given
    pixel noise, and measured in 3D from the depth map at its noisy pixel. ``dropout`` is an
    extra probability of losing a visible feature in this frame.

    Args:
        ids: (K,) int surface node ids; the rest as :func:`observe_curve`.
    """
    dropout = float(dropout)
    if not 0 <= dropout <= 1:
        raise ShapeError(f"dropout: expected a probability in [0, 1], got {dropout}")
    ids_np = _to_index(ids, "ids", None, ["K"])
    return FeatureObservation(ids_np, *_observe_nodes(
        camera, nodes, faces, ids_np, occluders=occluders, pixel_noise=pixel_noise,
        depth_noise=depth_noise, generator=generator, hidden=hidden, frame=frame,
        depth_tolerance=depth_tolerance, render=render, cull=cull, dropout=dropout,
    ))


def observe_points(
    camera: PinholeCamera, nodes, faces, points, *, occluders: Sequence[Occluder] = (),
    pixel_noise: float = 0.0, depth_noise: float = 0.0, dropout: float = 0.0,
    generator: GeneratorLike = None, hidden: Hidden = "keep", frame: Frame = "world",
    depth_tolerance: float = 1e-3, render: DepthRender | None = None, cull: Cull = "none",
) -> CurveObservation:
    """Tracked material points anywhere on the surface (not only mesh nodes).

    As :func:`observe_features`, for explicit world positions ``points`` (L, 3) (e.g.
    barycentric points on surface triangles, moved with the mesh): projected, tested for
    visibility (z-buffer, occluders, random ``dropout``), given pixel noise and measured in
    3D from the depth map at the noisy pixel.
    """
    dropout = float(dropout)
    if not 0 <= dropout <= 1:
        raise ShapeError(f"dropout: expected a probability in [0, 1], got {dropout}")
    pts = _to_numpy(points, "points", ["L", 3])
    return CurveObservation(*_observe_nodes(
        camera, nodes, faces, None, occluders=occluders, pixel_noise=pixel_noise,
        depth_noise=depth_noise, generator=generator, hidden=hidden, frame=frame,
        depth_tolerance=depth_tolerance, render=render, cull=cull, dropout=dropout,
        positions=pts,
    ))


class SurfaceObservation(NamedTuple):
    """Visible surface sampled on a regular pixel grid.

    points: (h, w, 3) [m] in the requested frame (NaN where no tissue at all).
    valid: (h, w) bool: tissue seen there (False off the tissue or under an occluder).
    pixels: (h, w, 2) the grid's pixel positions.  roi: (x0, y0, x1, y1) px.
    """

    points: np.ndarray
    valid: np.ndarray
    pixels: np.ndarray
    roi: tuple[float, float, float, float]


def observe_surface(
    camera: PinholeCamera, nodes, faces, *, shape: tuple[int, int] = (32, 32), roi=None,
    occluders: Sequence[Occluder] = (), depth_noise: float = 0.0,
    generator: GeneratorLike = None, hidden: Hidden = "keep", frame: Frame = "world",
    render: DepthRender | None = None, cull: Cull = "none",
) -> SurfaceObservation:
    """The visible surface as an organised (h, w) grid of 3D points (``ShapeSignal.surface``).

    Grid nodes are cell centres of a regular ``shape`` grid over ``roi`` (default: the
    bounding box of the amodal silhouette); each gets the exact depth of the visible face at
    its sub-pixel position. Keep ``roi`` fixed between frames for an Eulerian view (the
    target's box), or warp it with tracked features (``method.md`` section 1).

    Args:
        shape: (h, w) grid size.  roi: (x0, y0, x1, y1) in px, or None.
        depth_noise: sigma [m] along the viewing ray; the rest as :func:`observe_curve`.
    """
    v, f = _mesh(nodes, faces)
    depth_noise = _check_nonneg(depth_noise, "depth_noise")
    h, w = (int(s) for s in shape)
    if h < 1 or w < 1:
        raise ShapeError(f"shape: expected two positive ints, got {shape!r}")
    if render is None:
        render = render_depth(camera, v, f, occluders=occluders, cull=cull)
    if roi is None:
        rows, cols = np.nonzero(render.triangle >= 0)
        if len(rows) == 0:
            raise ShapeError("nodes: the mesh is not in view (empty render), give roi")
        roi = (cols.min() - 0.5, rows.min() - 0.5, cols.max() + 0.5, rows.max() + 0.5)
    x0, y0, x1, y1 = (float(r) for r in roi)
    if not (x1 > x0 and y1 > y0):
        raise ShapeError(f"roi: expected (x0, y0, x1, y1) with x1 > x0, y1 > y0, got {roi!r}")
    xs = x0 + (np.arange(w) + 0.5) * (x1 - x0) / w
    ys = y0 + (np.arange(h) + 0.5) * (y1 - y0) / h
    pix = np.stack(np.meshgrid(xs, ys), -1)
    d, tri = render.surface_depth(pix)
    valid = (tri >= 0) & ~_lookup(render.occlusion, pix, outside=True)
    if depth_noise > 0:
        d = d + _rng(generator).normal(0.0, depth_noise, d.shape)
    pts = camera.unproject(pix, d, frame=frame)
    return SurfaceObservation(_hide(pts, valid, hidden), valid, pix, (x0, y0, x1, y1))
