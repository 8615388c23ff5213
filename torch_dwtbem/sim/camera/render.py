"""Rendering: silhouettes, depth maps (a triangle-id buffer and the exact ray-plane depth)
and organised point clouds."""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

from ..._checks import ShapeError
from ._common import _NEAR, Cull, Frame, GeneratorLike, _check_nonneg, _fill_triangles, _mesh, _rng
from .occluders import Occluder, draw_occluders
from .pinhole import PinholeCamera


class Silhouette(NamedTuple):
    """Silhouette of one scene.

    mask: (H, W) uint8 {0, 255}, the amodal tissue segmentation (occluders ignored).
    visible: (H, W) uint8 {0, 255}, the occluded segmentation (mask minus occluders).
    occlusion: (H, W) bool, pixels covered by occluders.
    """

    mask: np.ndarray
    visible: np.ndarray
    occlusion: np.ndarray


class DepthRender(NamedTuple):
    """Z-buffer render of one scene.

    depth: (H, W) float64 camera z [m]; NaN where empty or under an occluder (+ depth noise).
    triangle: (H, W) int32 id of the visible face, -1 where empty (amodal: occluders ignored).
    occlusion: (H, W) bool, pixels covered by occluders.
    planes: (F, 4) camera-frame face planes (n, c) with n . X = c (zeros for skipped faces).
    camera: the camera.
    """

    depth: np.ndarray
    triangle: np.ndarray
    occlusion: np.ndarray
    planes: np.ndarray
    camera: PinholeCamera

    @property
    def valid(self) -> np.ndarray:
        """(H, W) bool: finite depth (tissue seen there)."""
        return np.isfinite(self.depth)

    def surface_depth(self, pixels) -> tuple[np.ndarray, np.ndarray]:
        """Noise-free depth of the amodally visible surface at sub-pixel positions.

        The face is the one visible at the nearest pixel; the depth is the exact ray-plane
        intersection at ``pixels``. Returns depth (...) (NaN off the surface) and the face ids
        (...) (-1 off the surface).
        """
        pixels = np.asarray(pixels, dtype=np.float64)
        cam = self.camera
        ij = np.round(pixels).astype(np.int64)
        inside = (ij[..., 0] >= 0) & (ij[..., 0] < cam.width) & (ij[..., 1] >= 0) & (
            ij[..., 1] < cam.height
        )
        tri = np.full(pixels.shape[:-1], -1, np.int64)
        tri[inside] = self.triangle[ij[..., 1][inside], ij[..., 0][inside]]
        return _plane_depth(self.planes, tri, cam.rays(pixels)), tri


def _plane_depth(planes: np.ndarray, tri: np.ndarray, rays: np.ndarray) -> np.ndarray:
    """Depth along camera rays (unit z) to faces ``tri`` (-1 = none -> NaN)."""
    depth = np.full(tri.shape, np.nan)
    hit = tri >= 0
    pl = planes[tri[hit]]
    denom = np.einsum("...i,...i->...", pl[..., :3], rays[hit])
    with np.errstate(divide="ignore", invalid="ignore"):
        depth[hit] = pl[..., 3] / denom
    return depth


def _bary_coeffs(fp: np.ndarray) -> np.ndarray:
    """(F, 3, 2) projected faces -> (F, 2, 3): barycentrics l1, l2 as affine maps of (u, v)
    (l = c0 u + c1 v + c2; l3 = 1 - l1 - l2). Degenerate faces get NaN (never inside)."""
    a, b, c = fp[:, 0], fp[:, 1], fp[:, 2]
    area = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = np.where(area != 0, 1.0 / area, np.nan)

    def lam(p, q):  # cross(p - x, q - x) as an affine map of x
        return np.stack([p[:, 1] - q[:, 1], q[:, 0] - p[:, 0],
                         p[:, 0] * q[:, 1] - p[:, 1] * q[:, 0]], -1)

    return np.stack([lam(b, c), lam(c, a)], 1) * inv[:, None, None]


def _inside(coef: np.ndarray, tri: np.ndarray, u: np.ndarray, v: np.ndarray,
            eps: float = 1e-9) -> np.ndarray:
    """Whether pixel positions (u, v) (N,) lie in projected faces ``tri`` (N,)."""
    k = coef[tri]
    l1 = k[:, 0, 0] * u + k[:, 0, 1] * v + k[:, 0, 2]
    l2 = k[:, 1, 0] * u + k[:, 1, 1] * v + k[:, 1, 2]
    return (l1 >= -eps) & (l2 >= -eps) & (l1 + l2 <= 1 + eps)


def _inverse_depth_coeffs(camera: PinholeCamera, planes: np.ndarray) -> np.ndarray:
    """(F, 4) camera-frame planes n . X = c -> (F, 3): 1 / z = A u + B v + C at pixel (u, v)
    (exact: n . z (x', y', 1) = c with x' = (u - cx) / fx). Faces through the camera centre
    (c = 0, seen edge-on) get zeros."""
    n, c = planes[:, :3], planes[:, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        inv_c = np.where(np.abs(c) > 1e-300, 1.0 / c, 0.0)
    A = n[:, 0] / camera.fx * inv_c
    B = n[:, 1] / camera.fy * inv_c
    C = (n[:, 2] - n[:, 0] * camera.cx / camera.fx - n[:, 1] * camera.cy / camera.fy) * inv_c
    return np.stack([A, B, C], -1)


def _refine_rim_ids(ids: np.ndarray, coef: np.ndarray, invz: np.ndarray) -> None:
    """OpenCV's filling also covers a face's edge pixels whose centres lie outside it, so
    near edges the painter's buffer can name a face that does not contain the pixel centre
    (its plane would be extrapolated). For those pixels (only where the id buffer changes)
    pick, among the faces of the 8 neighbouring pixels, the nearest one that contains the
    centre (in place; pixels with no such candidate keep their face)."""
    h, w = ids.shape
    edge = np.zeros(ids.shape, bool)
    dh = ids[:, 1:] != ids[:, :-1]
    dv = ids[1:] != ids[:-1]
    edge[:, 1:] |= dh
    edge[:, :-1] |= dh
    edge[1:] |= dv
    edge[:-1] |= dv
    edge &= ids >= 0
    rows, cols = np.nonzero(edge)
    tri = ids[rows, cols].astype(np.int64)
    u, v = cols.astype(np.float64), rows.astype(np.float64)
    bad = ~_inside(coef, tri, u, v)
    rows, cols, tri, u, v = rows[bad], cols[bad], tri[bad], u[bad], v[bad]
    if len(rows) == 0:
        return
    best_t = tri.copy()
    best_inv = np.zeros(len(rows))  # inverse depth: larger = nearer
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            if dx == 0 and dy == 0:
                continue
            cand = ids[np.clip(rows + dy, 0, h - 1), np.clip(cols + dx, 0, w - 1)].astype(np.int64)
            ok = cand >= 0
            ok[ok] = _inside(coef, cand[ok], u[ok], v[ok])
            k = invz[np.where(ok, cand, 0)]
            iz = k[:, 0] * u + k[:, 1] * v + k[:, 2]
            better = ok & (iz > best_inv)
            best_t[better] = cand[better]
            best_inv[better] = iz[better]
    ids[rows, cols] = best_t.astype(ids.dtype)


def _project_faces(camera: PinholeCamera, v: np.ndarray, f: np.ndarray, cull: Cull):
    """Camera-frame vertices, face pixels (F, 3, 2), kept face ids, planes (F, 4)."""
    if cull not in ("none", "back"):
        raise ShapeError(f"cull: expected 'none' or 'back', got {cull!r}")
    pc = camera.to_camera(v)
    z = pc[:, 2]
    pix = np.stack([camera.fx * pc[:, 0] / np.where(z > _NEAR, z, 1.0) + camera.cx,
                    camera.fy * pc[:, 1] / np.where(z > _NEAR, z, 1.0) + camera.cy], -1)
    tri = pc[f]  # (F, 3, 3)
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    keep = (z[f] > _NEAR).all(1)
    # drop faces entirely outside the image (cheap bounding-box test)
    fp = pix[f]
    keep &= (fp[..., 0].max(1) >= -1) & (fp[..., 0].min(1) <= camera.width) & (
        fp[..., 1].max(1) >= -1) & (fp[..., 1].min(1) <= camera.height)
    if cull == "back":
        # outward (CCW from outside) faces seen from the camera at the origin: n . p0 < 0
        keep &= np.einsum("fi,fi->f", normal, tri[:, 0]) < 0
    nn = np.linalg.norm(normal, axis=1)
    keep &= nn > 0
    planes = np.zeros((len(f), 4))
    ok = nn > 0
    planes[ok, :3] = normal[ok] / nn[ok, None]
    planes[ok, 3] = np.einsum("fi,fi->f", planes[ok, :3], tri[ok, 0])
    return pc, fp, np.flatnonzero(keep), planes


def render_silhouette(
    camera: PinholeCamera, nodes, faces, *, occluders: Sequence[Occluder] = (),
    cull: Cull = "none",
) -> Silhouette:
    """Silhouette of a triangle mesh: fill every projected face, one at a time.

    Args:
        camera: the camera.
        nodes: (V, 3) world nodes [m] of ONE scene (numpy or torch).
        faces: (F, 3) int triangles.
        occluders: instruments in front of the tissue.
        cull: "back" skips faces turned away from the camera (closed, outward meshes only:
            same silhouette, half the work).
    Returns:
        :class:`Silhouette` (amodal mask, occluded segmentation, occlusion).
    """
    v, f = _mesh(nodes, faces)
    _, fp, keep, _ = _project_faces(camera, v, f, cull)
    mask = np.zeros((camera.height, camera.width), np.uint8)
    _fill_triangles(mask, fp, keep, None)
    occ = draw_occluders(camera, occluders)
    visible = mask.copy()
    visible[occ] = 0
    return Silhouette(mask, visible, occ)


def render_depth(
    camera: PinholeCamera, nodes, faces, *, occluders: Sequence[Occluder] = (),
    cull: Cull = "none", depth_noise: float = 0.0, generator: GeneratorLike = None,
) -> DepthRender:
    """Z-buffer depth map and triangle-id buffer of a triangle mesh.

    Painter's algorithm: faces sorted far to near by centroid depth are filled with their id
    one at a time; each covered pixel then gets the exact ray-plane depth of its face at the
    pixel centre (a plane is exact to rounding). Faces with a vertex behind the camera are
    skipped (no near-plane clipping).

    Args:
        camera, nodes (V, 3), faces (F, 3), occluders, cull: as :func:`render_silhouette`.
        depth_noise: Gaussian depth noise sigma [m] added to every valid pixel.
        generator: seed / numpy or torch Generator for the noise.
    Returns:
        :class:`DepthRender`.
    """
    v, f = _mesh(nodes, faces)
    depth_noise = _check_nonneg(depth_noise, "depth_noise")
    pc, fp, keep, planes = _project_faces(camera, v, f, cull)
    centroid_z = pc[f[keep], 2].mean(1)
    order = keep[np.argsort(-centroid_z, kind="stable")]
    ids = np.full((camera.height, camera.width), -1, np.int32)
    _fill_triangles(ids, fp, order, np.arange(len(f), dtype=np.int64))
    invz = _inverse_depth_coeffs(camera, planes)
    _refine_rim_ids(ids, _bary_coeffs(fp), invz)
    flat = np.flatnonzero(ids.ravel() >= 0)
    tri = ids.ravel().take(flat)
    rows, cols = np.divmod(flat, camera.width)
    iz = (invz[:, 0].take(tri) * cols + invz[:, 1].take(tri) * rows) + invz[:, 2].take(tri)
    zf = pc[f, 2]
    # grazing faces extrapolated outside their footprint: keep within the face's depth range
    with np.errstate(divide="ignore"):
        d = np.where(iz > 0, 1.0 / iz, np.inf)
    d = np.clip(d, zf.min(1).take(tri), zf.max(1).take(tri))
    if depth_noise > 0:
        d = d + _rng(generator).normal(0.0, depth_noise, d.shape)
    depth = np.full(ids.size, np.nan)
    depth[flat] = d
    depth = depth.reshape(ids.shape)
    occ = draw_occluders(camera, occluders)
    depth[occ] = np.nan
    return DepthRender(depth, ids, occ, planes, camera)


class PointCloud(NamedTuple):
    """Organised point cloud: points (H', W', 3) [m] (NaN where invalid), valid (H', W') bool,
    pixels (H', W', 2) the sampled pixel centres."""

    points: np.ndarray
    valid: np.ndarray
    pixels: np.ndarray


def point_cloud(
    camera: PinholeCamera, depth, *, stride: int = 1, frame: Frame = "world"
) -> PointCloud:
    """Organised point cloud from a depth map (every ``stride``-th pixel in both axes).

    Args:
        depth: (H, W) depth map [m] (NaN, 0 or negative = no data: NaN points, mask
            False) or a :class:`DepthRender`.
    """
    dmap = depth.depth if isinstance(depth, DepthRender) else np.asarray(depth, np.float64)
    if dmap.shape != (camera.height, camera.width):
        raise ShapeError(
            f"depth: expected ({camera.height}, {camera.width}), got {tuple(dmap.shape)}"
        )
    if int(stride) != stride or stride < 1:
        raise ShapeError(f"stride: expected an int >= 1, got {stride!r}")
    rows = np.arange(0, camera.height, int(stride))
    cols = np.arange(0, camera.width, int(stride))
    pix = np.stack(np.meshgrid(cols, rows), -1).astype(np.float64)
    d = dmap[np.ix_(rows, cols)]
    valid = np.isfinite(d) & (d > 0)  # (as perception.depth_to_points: no depth at or behind 0)
    d = np.where(valid, d, np.nan)
    pts = camera.unproject(pix, d, frame=frame)
    return PointCloud(pts, valid, pix)
