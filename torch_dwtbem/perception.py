"""Perception: segmentation masks to contours, pixels to curves, depth to point clouds, ICP.

Camera-side helpers in numpy/OpenCV (one image at a time) that feed
:class:`torch_dwtbem.signals.ShapeSignal`:

- :func:`contour_from_mask`: the outline of a binary mask, (x, y) pixel coordinates, ordered,
  not closed, positive shoelace area (OpenCV's outer contours are negative in image
  coordinates, y down, so they are reversed), optionally smoothed along the chain (the raw
  8-connected chain overestimates the perimeter by ~5 %, which biases arc-length sampling).
- :func:`curve_from_pixels`: an ordered open curve from unordered pixels or a thin mask.
- :func:`depth_to_points`: depth image + pinhole intrinsics -> organised point cloud + mask.
- :func:`register_point_clouds`: fine rigid registration with kiss-icp's voxel-map ICP after
  a centroid / PCA pre-alignment (docs/method.md, section 3-4).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch

from ._checks import ShapeError, as_scalar, check_number

__all__ = [
    "contour_from_mask",
    "on_image_border",
    "curve_from_pixels",
    "depth_to_points",
    "register_point_clouds",
    "RegistrationResult",
    "RegistrationError",
]


# ----------------------------------------------------------------------------- helpers
def _to_numpy(x, name: str) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        x = x.detach().cpu().numpy()
    try:
        return np.asarray(x)
    except (TypeError, ValueError) as exc:  # pragma: no cover - exotic inputs
        raise ShapeError(f"{name}: expected an array, got {type(x).__name__}") from exc


def _binary_uint8(mask, name: str = "mask") -> np.ndarray:
    m = _to_numpy(mask, name)
    if m.ndim != 2:
        raise ShapeError(f"{name}: expected (H, W), got {tuple(m.shape)}")
    if m.dtype == bool:
        return m.astype(np.uint8) * 255
    if not (np.issubdtype(m.dtype, np.integer) or np.issubdtype(m.dtype, np.floating)):
        raise ShapeError(f"{name}: expected a bool or numeric array, got dtype {m.dtype}")
    if np.issubdtype(m.dtype, np.floating) and not np.isfinite(m).all():
        raise ShapeError(f"{name}: expected finite values, got NaN or inf")
    # integers: non-zero is inside (a 255 label stored as int8 reads -1); floats: > 0.5
    if np.issubdtype(m.dtype, np.floating):
        inside = m > 0.5
    else:
        inside = m != 0
        label = m.flat[int(np.argmax(inside))]  # (the first non-zero value; 0 if none)
        other = int(np.count_nonzero(inside & (m != label)))
        if other:  # (a binary label mask has one non-zero value; JPEG or a soft map many)
            top = int(m.max())
            warnings.warn(
                f"{name}: an integer mask with more than one non-zero value ({other} pixels "
                f"differ from {int(label)}; a JPEG-compressed, soft or multi-label mask?): "
                f"every non-zero pixel counts as inside. Threshold it first, e.g. "
                f"mask > {top // 2}", stacklevel=3)
    return inside.astype(np.uint8) * 255


def _shoelace(p: np.ndarray) -> float:
    x, y = p[:, 0], p[:, 1]
    return 0.5 * float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))


def _smooth_chain(p: np.ndarray, sigma: float, *, closed: bool) -> np.ndarray:
    from scipy.ndimage import gaussian_filter1d

    mode = "wrap" if closed else "nearest"
    return gaussian_filter1d(p, sigma, axis=0, mode=mode)


def _check_sigma(smooth) -> float:
    check_number(smooth, "smooth", "a Gaussian sigma >= 0 (in chain points)", lambda v: v >= 0)
    return float(smooth)


# ----------------------------------------------------------------------------- contours
_SPLIT_WARNING = 0.25  # a dropped region this large against the kept one warns


def contour_from_mask(mask, *, all: bool = False, smooth: float = 0.0,
                      min_points: int = 4) -> np.ndarray | list[np.ndarray]:
    """Outer outline(s) of a binary mask as (x, y) pixel coordinates.

    OpenCV ``findContours`` (``RETR_EXTERNAL``, ``CHAIN_APPROX_NONE``: every boundary pixel
    centre) on a uint8 copy of the mask. Each outline is reordered to a positive shoelace
    area in (x, y) image coordinates (counter-clockwise in a y-up view) keeping OpenCV's first
    point as the start, and is not closed (no repeated end point).

    Outer outlines only: holes are ignored. Without ``all``, dropping a region at least a
    quarter the size of the one kept warns (an instrument across the organ splits its mask).
    Where the mask touches the image border the outline runs along the border (the organ is
    cut by the frame there; those samples are not its boundary: mask them out of the signal
    with ``~on_image_border(points, mask.shape)``). A part thinner than about 2 px is traced
    there and back, with no area.

    Args:
        mask: (H, W) bool, integer (non-zero = inside) or float (> 0.5 = inside) array/tensor.
        all: return every outer outline with at least ``min_points`` points, largest area
            first, instead of the largest one.
        smooth: Gaussian sigma in chain points for a circular smoothing along the outline
            (0 = raw pixel chain). 2-4 removes the staircase that inflates arc length.
        min_points: outlines with fewer points are ignored.

    Returns:
        (P, 2) float64 array, or a list of them if ``all``.

    Raises:
        ShapeError: wrong rank or dtype, or no outline with ``min_points`` points.

    Example:
        >>> import cv2
        >>> m = np.zeros((120, 160), np.uint8)
        >>> _ = cv2.circle(m, (80, 60), 30, 1, -1)
        >>> c = contour_from_mask(m, smooth=2)
        >>> c.shape[1], _shoelace(c) > 0
        (2, True)
    """
    import cv2

    sigma = _check_sigma(smooth)
    min_points = as_scalar(min_points)
    check_number(min_points, "min_points", "a number >= 1", lambda v: v >= 1)
    img = _binary_uint8(mask)
    found = cv2.findContours(img, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    contours = found[-2]  # OpenCV 3 returns (image, contours, hierarchy), 4 (contours, h.)
    outlines = []
    for c in contours:
        p = c.reshape(-1, 2).astype(np.float64)
        if len(p) < min_points:
            continue
        if _shoelace(p) < 0:
            p = np.concatenate([p[:1], p[:0:-1]], axis=0)
        if sigma > 0:
            p = _smooth_chain(p, sigma, closed=True)
        outlines.append(p)
    if not outlines:
        raise ShapeError(f"mask: expected a region with an outline of at least {min_points} "
                         f"pixels, got {'an empty mask' if not img.any() else 'none'} "
                         f"(shape {img.shape})")
    areas = [abs(_shoelace(p)) for p in outlines]
    order = np.argsort([-a for a in areas], kind="stable")
    outlines = [outlines[i] for i in order]
    if not all and len(outlines) > 1 and areas[order[1]] >= _SPLIT_WARNING * areas[order[0]]:
        # a tool across the organ splits its mask: the largest piece alone is then half the
        # organ, seen whole (completeness 1), and the servo chases a wrong outline
        warnings.warn(
            f"contour_from_mask: kept the largest of {len(outlines)} regions ({areas[order[0]]:.0f} px^2) "
            f"and dropped one of {areas[order[1]]:.0f} px^2 ({areas[order[1]] / areas[order[0]]:.0%} "
            f"of it): is the organ split by an instrument? all=True returns every region "
            f"(join them, or mark the gap as hidden)", stacklevel=2)
    return outlines if all else outlines[0]


def on_image_border(points, image_shape, *, margin: float = 0.5) -> np.ndarray:
    """(P,) bool: the (x, y) pixel ``points`` (P, 2) within ``margin`` px of the first or last
    pixel centre of an image of shape (H, W[, C]): where :func:`contour_from_mask` runs along
    the frame, not along the organ. Use ``~on_image_border(...)`` as the visibility mask of
    :meth:`torch_dwtbem.signals.ShapeSignal.contour` (raise ``margin`` to about ``smooth``
    for a smoothed outline, which leaves the frame gradually).

    Example:
        >>> m = np.zeros((40, 60), bool); m[10:30, 30:] = True  # cut by the right edge
        >>> c = contour_from_mask(m)
        >>> int(on_image_border(c, m.shape).sum())  # the 20 outline pixels on column 59
        20
    """
    pts = _to_numpy(points, "points")
    if pts.ndim != 2 or pts.shape[1] != 2 or not np.issubdtype(pts.dtype, np.number):
        raise ShapeError(f"points: expected (P, 2) (x, y) pixel coordinates, got shape "
                         f"{pts.shape}")
    if len(image_shape) not in (2, 3) or any(int(v) < 1 for v in image_shape[:2]):
        raise ShapeError(f"image_shape: expected (H, W) or (H, W, C), got {tuple(image_shape)}")
    check_number(margin, "margin", "a number >= 0 [px]", lambda v: v >= 0)
    H, W = int(image_shape[0]), int(image_shape[1])
    x, y = pts[:, 0].astype(np.float64), pts[:, 1].astype(np.float64)
    m = float(margin)
    return (x <= m) | (y <= m) | (x >= W - 1 - m) | (y >= H - 1 - m)


# ----------------------------------------------------------------------------- curves
def curve_from_pixels(pixels, *, start=None, smooth: float = 0.0,
                      radius: float | None = None) -> np.ndarray:
    """Order unordered curve pixels (or a thin mask) into an open polyline.

    The pixels become a neighbourhood graph (points closer than ``radius`` linked, edge
    weight = distance; only its largest connected component is kept, with a warning that
    says how many points the other pieces had: a larger ``radius`` bridges gaps); the curve
    is the shortest path between the two ends of the graph's longest geodesic (found by a
    double Dijkstra sweep). On a thin (1-2 px) curve that is the curve itself; on thicker
    blobs it is a centre-ish path; branches are dropped. A closed curve has no ends: about
    half of it comes back (cut it open first).
    A thick mask should be thinned first (e.g. ``cv2.ximgproc.thinning``, not in the headless
    wheel).

    Args:
        pixels: (P, 2) (x, y) points, unordered, or an (H, W) binary mask (non-zero = curve;
            any 2D array whose second size is not 2, or a bool array, is read as a mask; a
            (P, 3) array with more than two distinct values is refused as 3D points).
        start: optional (x, y): the end nearest to it comes first. Default: the end with the
            smaller x (then y).
        smooth: Gaussian sigma in points along the result (ends held), 0 = none.
        radius: link distance; default 1.5 x the median nearest-neighbour distance (for a
            mostly straight pixel chain 1.5 px: the 4-neighbourhood; a mostly diagonal one
            has a median of sqrt(2), so its links reach 2.1 px and may skip a pixel).

    Returns:
        (L, 2) float64 ordered points, L <= P.

    Raises:
        ShapeError: wrong shape, fewer than 2 points, non-finite values.
    """
    from scipy.sparse.csgraph import connected_components, dijkstra
    from scipy.spatial import cKDTree

    sigma = _check_sigma(smooth)
    arr = _to_numpy(pixels, "pixels")
    if np.iscomplexobj(arr):
        raise ShapeError(f"pixels: expected real values, got dtype {arr.dtype}")
    if arr.ndim == 2 and arr.shape[1] == 2 and arr.dtype != bool:
        if not np.issubdtype(arr.dtype, np.number):
            raise ShapeError(f"pixels: expected numeric values, got dtype {arr.dtype}")
        pts = arr.astype(np.float64)
    elif arr.ndim == 2:
        if arr.shape[1] == 3 and np.issubdtype(arr.dtype, np.number) and not np.isin(
                arr, (0, 1)).all() and len(np.unique(arr)) > 2:
            # (P, 3) values that are neither 0/1 nor two-valued are 3D points (floats or
            # integer voxels), not a 3-pixel-wide mask (they were read as one and gave a curve
            # of pixel indices)
            raise ShapeError(f"pixels: (P, 3) {arr.dtype} values look like 3D points; this "
                             "orders image pixels ((P, 2) points or an (H, W) mask). A 3D "
                             "curve goes to ShapeSignal.curve as it is")
        ys, xs = np.nonzero(_binary_uint8(arr, "pixels"))
        pts = np.stack([xs, ys], axis=1).astype(np.float64)
    else:
        raise ShapeError(f"pixels: expected (P, 2) points or an (H, W) mask, got "
                         f"{tuple(arr.shape)}")
    if not np.isfinite(pts).all():
        raise ShapeError("pixels: expected finite values, got NaN or inf")
    pts = np.unique(pts, axis=0)
    if len(pts) < 2:
        raise ShapeError(f"pixels: expected at least 2 distinct points, got {len(pts)}")
    tree = cKDTree(pts)
    if radius is None:
        nn = tree.query(pts, k=2)[0][:, 1]
        r = 1.5 * float(np.median(nn))  # pixels: 1.5 links the 8-neighbourhood only
    else:
        radius = as_scalar(radius)
        check_number(radius, "radius", "None or a positive number", lambda v: v > 0)
        r = float(radius)
    g = tree.sparse_distance_matrix(tree, r, output_type="coo_matrix").tocsr()
    ncomp, labels = connected_components(g, directed=False)
    if ncomp > 1:
        keep = np.flatnonzero(labels == np.bincount(labels).argmax())
        warnings.warn(f"curve_from_pixels: the pixels form {ncomp} pieces at radius {r:.3g}; "
                      f"kept the largest ({len(keep)} of {len(pts)} points); a larger radius "
                      f"bridges the gaps", stacklevel=2)
        pts = pts[keep]
        g = g[keep][:, keep]
    d0 = dijkstra(g, directed=False, indices=0)
    a = int(np.argmax(d0))
    da, pred = dijkstra(g, directed=False, indices=a, return_predecessors=True)
    b = int(np.argmax(da))
    path = [b]
    while path[-1] != a:
        path.append(int(pred[path[-1]]))
    curve = pts[path[::-1]]
    if start is not None:
        try:
            s = None if isinstance(start, (str, bytes)) else np.asarray(
                start, dtype=np.float64).reshape(-1)
        except (TypeError, ValueError):
            s = None
        if s is None or s.shape != (2,) or not np.isfinite(s).all():
            raise ShapeError(f"start: expected a finite (x, y) or None, got {start!r}")
        if np.linalg.norm(curve[-1] - s) < np.linalg.norm(curve[0] - s):
            curve = curve[::-1]
    elif (curve[-1, 0], curve[-1, 1]) < (curve[0, 0], curve[0, 1]):
        curve = curve[::-1]
    if sigma > 0 and len(curve) > 2:
        inner = _smooth_chain(curve, sigma, closed=False)
        inner[0], inner[-1] = curve[0], curve[-1]
        curve = inner
    return np.ascontiguousarray(curve)


# ----------------------------------------------------------------------------- depth
def depth_to_points(depth, fx: float, fy: float, cx: float, cy: float, *, stride: int = 1):
    """Back-project a depth image to an organised point cloud (camera frame).

    Pixel (row v, column u) at depth Z maps to ``X = (u - cx) Z / fx``, ``Y = (v - cy) Z / fy``,
    ``Z`` (pixel centres at integer coordinates, OpenCV's convention). Invalid depths (0,
    negative, NaN, inf) give NaN points and mask False.

    Args:
        depth: (..., H, W) numpy array or tensor (metres; any unit works, it carries over).
        fx, fy, cx, cy: pinhole intrinsics in pixels.
        stride: keep every ``stride``-th row and column.

    Returns:
        points (..., H', W', 3) and mask (..., H', W') bool, numpy for numpy input, tensors
        (differentiable w.r.t. depth) for tensor input. H' = ceil(H / stride).

    Raises:
        ShapeError: rank < 2, non-positive or non-finite intrinsics, bad stride.
    """
    is_tensor = isinstance(depth, torch.Tensor)
    # torch refuses negative-stride views (e.g. depth[::-1]): copy those
    d = depth if is_tensor else torch.as_tensor(np.ascontiguousarray(depth))
    if d.dim() < 2:
        raise ShapeError(f"depth: expected (..., H, W), got {tuple(d.shape)}")
    if d.is_complex() or d.dtype == torch.bool:
        raise ShapeError(f"depth: expected real depths, got {d.dtype}")
    if not d.is_floating_point():
        d = d.to(torch.float64)
    check_number(stride, "stride", "an int >= 1", lambda v: v >= 1, integer=True)
    stride = int(stride)
    fx, fy, cx, cy = (as_scalar(v) for v in (fx, fy, cx, cy))
    for name, val in (("fx", fx), ("fy", fy), ("cx", cx), ("cy", cy)):
        check_number(val, name, "a finite number")
    if not (float(fx) > 0 and float(fy) > 0):
        raise ShapeError(f"fx, fy: expected positive focal lengths, got {fx!r}, {fy!r}")
    d = d[..., ::stride, ::stride]
    H, W = d.shape[-2:]
    v = torch.arange(H, dtype=d.dtype, device=d.device).mul(stride).view(H, 1)
    u = torch.arange(W, dtype=d.dtype, device=d.device).mul(stride).view(1, W)
    valid = torch.isfinite(d) & (d > 0)
    z = torch.where(valid, d, torch.zeros_like(d))
    x = (u - float(cx)) * z / float(fx)
    y = (v - float(cy)) * z / float(fy)
    pts = torch.stack([x, y, z], dim=-1)
    pts = torch.where(valid.unsqueeze(-1), pts, torch.full_like(pts, float("nan")))
    if is_tensor:
        return pts, valid
    return pts.numpy(), valid.numpy()


# ----------------------------------------------------------------------------- ICP
class RegistrationError(RuntimeError):
    """Raised by :func:`register_point_clouds` on failure when ``raise_on_failure``."""


@dataclass(frozen=True, eq=False)
class RegistrationResult:
    """Rigid registration ``target ~= rotation @ source + translation``.

    Attributes:
        rotation: (3, 3) float64.  translation: (3,) float64.
        success: the quality checks passed (see :func:`register_point_clouds`).
        fitness: fraction of source points with a target point within ``inlier_distance``.
        rmse: RMS distance of those inliers (same unit as the points).
        message: what happened, in words.
    """

    rotation: np.ndarray
    translation: np.ndarray
    success: bool
    fitness: float
    rmse: float
    message: str

    @property
    def transform(self) -> np.ndarray:
        """(4, 4) homogeneous source -> target transform."""
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = self.rotation, self.translation
        return T

    def apply(self, points) -> np.ndarray:
        """Map (P, 3) points from the source frame to the target frame."""
        return np.asarray(points, dtype=np.float64) @ self.rotation.T + self.translation


def _cloud(x, name: str) -> np.ndarray:
    a = _to_numpy(x, name)
    if a.ndim != 2 or a.shape[1] != 3:
        raise ShapeError(f"{name}: expected (P, 3), got {tuple(a.shape)}")
    if not np.issubdtype(a.dtype, np.number):
        raise ShapeError(f"{name}: expected numeric values, got dtype {a.dtype}")
    a = a.astype(np.float64)
    if not np.isfinite(a).all():
        raise ShapeError(f"{name}: expected finite values, got NaN or inf")
    if len(a) < 10:
        raise ShapeError(f"{name}: expected at least 10 points, got {len(a)}")
    return np.ascontiguousarray(a)


def _pca_frame(p: np.ndarray) -> np.ndarray:
    c = p - p.mean(0)
    _, vec = np.linalg.eigh(c.T @ c)
    vec = vec[:, ::-1].copy()  # columns: largest variance first
    if np.linalg.det(vec) < 0:
        vec[:, 2] *= -1
    return vec


def register_point_clouds(
    source, target, *, voxel_size: float = 0.0025, max_correspondence_distance: float | None =
    None, kernel: float | None = None, prealign: Literal["centroid", "pca", "none"] =
    "centroid", max_iterations: int = 500, convergence: float = 1e-4, min_fitness: float = 0.8,
    max_rmse: float | None = None, threads: int = 0, raise_on_failure: bool = False,
) -> RegistrationResult:
    """Fine rigid registration of two 3D point clouds with kiss-icp's voxel-map ICP.

    The target goes into a kiss-icp ``VoxelHashMap`` (voxel size set explicitly: 2-3 mm suits
    organ-sized clouds in metres); the source, voxel-downsampled at ``voxel_size``, is aligned
    to it by kiss-icp's point-to-point ICP with a Geman-McClure kernel, starting from a
    pre-alignment: ``"centroid"`` (translate centroids together), ``"pca"`` (also rotate the
    principal axes together; the four proper sign choices are each refined and the best kept)
    or ``"none"``.

    Limits: ICP is a *fine* alignment. After a centroid pre-alignment it converges within
    roughly 10 degrees and 1 cm (often up to ~30 degrees on distinctive shapes) and fails
    beyond ~20-45 degrees; PCA pre-alignment helps when the principal axes are distinct, not on
    near-symmetric patches. It does not find correspondences: use tracked features for that.

    Quality check (success): after alignment, every source point's nearest target point is
    found; ``fitness`` = fraction within ``voxel_size``, ``rmse`` = RMS distance of those.
    Success needs ``fitness >= min_fitness`` (default 0.8: the source must largely overlap the
    target; lower it for partial views) and ``rmse <= max_rmse`` (default ``0.5 voxel_size``;
    a random cloud gives ~0.77 voxel_size). It says that the source lies on the target's
    surface, not that the pose is right: a smooth organ surface can slide over itself, and a
    partial source shifts the centroid pre-alignment (half of a liver depth cloud registered
    onto the whole cloud, turned by 8 degrees, came out 21 degrees off with fitness 0.98 and
    success True). Check the pose against tracked features where they exist.

    Args:
        source: (P, 3) points (array or tensor), P >= 10.
        target: (Q, 3) points, Q >= 10.
        voxel_size: map voxel and downsampling size (cloud units).
        max_correspondence_distance: default ``4 voxel_size``.
        kernel: kiss-icp's Geman-McClure scale ``k`` > 0: residuals r are weighted
            ``k^2 / (k + r^2)^2``, so ``k`` is in squared length units (default
            ``voxel_size``, the value kiss-icp's own pipeline starts from; in metres that is
            a loose kernel).
        prealign: "centroid", "pca" or "none".
        max_iterations, convergence: kiss-icp's ICP settings.
        min_fitness, max_rmse: the success thresholds above.
        threads: kiss-icp threads (0 = automatic).
        raise_on_failure: raise :class:`RegistrationError` instead of returning
            ``success=False``.

    Returns:
        :class:`RegistrationResult` with ``target ~= rotation @ source + translation``.

    Raises:
        ShapeError: bad shapes, non-finite points, bad options.
        RegistrationError: only with ``raise_on_failure``.
    """
    from kiss_icp.mapping import VoxelHashMap
    from kiss_icp.registration import Registration
    from kiss_icp.voxelization import voxel_down_sample
    from scipy.spatial import cKDTree

    src = _cloud(source, "source")
    tgt = _cloud(target, "target")
    voxel_size = as_scalar(voxel_size)
    check_number(voxel_size, "voxel_size", "a positive number", lambda v: v > 0)
    if prealign not in ("centroid", "pca", "none"):
        raise ShapeError(f"prealign: expected 'centroid', 'pca' or 'none', got {prealign!r}")
    if not 0 <= min_fitness <= 1:
        raise ShapeError(f"min_fitness: expected a number in [0, 1], got {min_fitness!r}")
    # (kiss-icp aborts the process on kernel 0 or NaN: SOPHUS_ENSURE in SO3::exp)
    for name, value in (("kernel", kernel), ("max_correspondence_distance",
                                             max_correspondence_distance),
                        ("max_rmse", max_rmse)):
        if value is not None:
            check_number(value, name, "None or a number > 0", lambda v: v > 0)
    check_number(max_iterations, "max_iterations", "an int >= 1", lambda v: v >= 1,
                 integer=True)
    check_number(threads, "threads", "an int >= 0 (0: automatic)", lambda v: v >= 0,
                 integer=True)
    check_number(convergence, "convergence", "a number > 0", lambda v: v > 0)
    corr = 4.0 * voxel_size if max_correspondence_distance is None else \
        float(max_correspondence_distance)
    kern = voxel_size if kernel is None else float(kernel)
    rmse_max = 0.5 * voxel_size if max_rmse is None else float(max_rmse)

    vmap = VoxelHashMap(voxel_size=voxel_size, max_distance=1e12, max_points_per_voxel=20)
    vmap.add_points(tgt)
    reg = Registration(max_num_iterations=int(max_iterations),
                       convergence_criterion=float(convergence), max_num_threads=int(threads))
    sample = np.ascontiguousarray(voxel_down_sample(src, voxel_size))
    tree = cKDTree(tgt)

    guesses = []
    cs, ct = src.mean(0), tgt.mean(0)
    if prealign == "pca":
        fs, ft = _pca_frame(src), _pca_frame(tgt)
        for sx, sy in ((1, 1), (-1, -1), (1, -1), (-1, 1)):
            D = np.diag([sx, sy, sx * sy])
            guesses.append(ft @ D @ fs.T)
    else:
        guesses.append(np.eye(3))
    best = None
    for R0 in guesses:
        init = np.eye(4)
        init[:3, :3] = R0
        init[:3, 3] = (ct - R0 @ cs) if prealign != "none" else 0.0
        T = np.asarray(reg.align_points_to_map(
            sample, vmap, init, max_correspondance_distance=corr, kernel=kern))
        d, _ = tree.query(src @ T[:3, :3].T + T[:3, 3])
        inl = d < voxel_size
        fit = float(inl.mean())
        rmse = float(np.sqrt(np.mean(d[inl] ** 2))) if inl.any() else float("inf")
        if best is None or (fit, -rmse) > (best[1], -best[2]):
            best = (T, fit, rmse)
    T, fit, rmse = best
    ok = bool(np.isfinite(T).all()) and fit >= min_fitness and rmse <= rmse_max
    if ok:
        msg = f"converged: fitness {fit:.3f}, inlier rmse {rmse:.3g}"
    else:
        why = []
        if fit < min_fitness:
            why.append(f"fitness {fit:.3f} < min_fitness {min_fitness:.3f}")
        if rmse > rmse_max:
            why.append(f"inlier rmse {rmse:.3g} > max_rmse {rmse_max:.3g}")
        msg = ("registration failed (" + "; ".join(why) + "): the clouds do not overlap well "
               "after ICP. ICP is a fine alignment (within ~10 deg / ~1 cm); try "
               "prealign='pca', a coarser voxel_size, or an initial alignment from features")
        if raise_on_failure:
            raise RegistrationError(msg)
    return RegistrationResult(T[:3, :3].copy(), T[:3, 3].copy(), ok, fit, rmse, msg)
