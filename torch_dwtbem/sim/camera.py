"""Virtual pinhole camera for the simulated plant: silhouettes, contours, feature curves,
depth maps, organised point clouds and tracked features, with occluders and noise.

Rendering is numpy + OpenCV on the CPU, one scene at a time (loop over a batch): project
the surface triangles with a pinhole model and fill them **one triangle at a time**
(``cv2.fillConvexPoly``; a single ``fillPoly`` call with many triangles cancels overlaps
and leaves holes). The depth map comes from a per-pixel triangle-id buffer filled by the
painter's algorithm (far to near) and the exact ray-plane depth of the visible triangle at
each pixel centre, so a plane is reproduced to rounding (``simulation.md``).

Conventions:

- Camera frame as in OpenCV: x right, y down, z forward (depth = z > 0).
- Pixel coordinates (x, y) with integer values at pixel *centres* (OpenCV's convention):
  pixel ``[row, col]`` of an image has centre ``(col, row)``.
- World units are metres; inputs may be numpy arrays or torch tensors; renderers return
  numpy arrays (float64 coordinates), :meth:`PinholeCamera.project` and
  :meth:`PinholeCamera.unproject` return the input's type (torch stays differentiable).
- Occluders (instrument shafts, tool heads) are always *in front of* the tissue: they hide
  every tissue pixel they cover, in the silhouette, the depth map and every point observation.
- Observations are *amodal*: values are given for every requested point, with a ``visible``
  mask (True = observed). Values at hidden entries are simulator ground truth and must not be
  used as data (``ShapeSignal`` fills them in); pass ``hidden="nan"`` to blank them instead.

Camera placement used by the method's prototype (the design notes, not shipped): 0.5 m above the
tissue, f = 1322 px, so 1 px ~ 0.33 mm at gripper depth; see :func:`default_camera_for`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Literal, NamedTuple

import cv2
import numpy as np
import torch

from .._checks import ShapeError, check_shape
from ..perception import _smooth_chain, contour_from_mask

__all__ = [
    "PinholeCamera",
    "default_camera_for",
    "Occluder",
    "shaft",
    "tool_head",
    "occluder_hiding_outline",
    "occluder_hiding_points",
    "draw_occluders",
    "Silhouette",
    "DepthRender",
    "PointCloud",
    "ContourObservation",
    "CurveObservation",
    "SurfaceObservation",
    "FeatureObservation",
    "render_silhouette",
    "render_depth",
    "point_cloud",
    "observe_contour",
    "observe_curve",
    "observe_surface",
    "observe_features",
    "observe_points",
    "CameraSensor",
]

Frame = Literal["world", "camera"]
Hidden = Literal["keep", "nan"]
Cull = Literal["none", "back"]
GeneratorLike = np.random.Generator | torch.Generator | int | None

_SHIFT = 8  # fractional bits for OpenCV's sub-pixel polygon filling
_SCALE = float(1 << _SHIFT)
_NEAR = 1e-6  # triangles with a vertex closer than this (m) are skipped (no clipping)


# --------------------------------------------------------------------------- helpers


def _to_numpy(x, name: str, dims: Sequence[str | int] | None = None) -> np.ndarray:
    """Array-like -> float64 numpy (checked against symbolic dims when given)."""
    if isinstance(x, torch.Tensor):
        arr = x.detach().cpu().numpy()
    else:
        try:
            arr = np.asarray(x)
        except (TypeError, ValueError) as exc:
            raise ShapeError(f"{name}: expected an array or tensor, got {type(x).__name__}") from exc
    if arr.dtype == object or not (np.issubdtype(arr.dtype, np.number) or arr.dtype == bool):
        raise ShapeError(f"{name}: expected a numeric array, got dtype {arr.dtype}")
    arr = arr.astype(np.float64, copy=False)
    if dims is not None:
        check_shape(torch.empty(arr.shape, device="meta"), dims, name)
    if not np.isfinite(arr).all():
        raise ShapeError(f"{name}: expected finite values, got NaN or inf")
    return arr


def _to_index(x, name: str, n: int | None = None, dims: Sequence[str | int] = ("K",)) -> np.ndarray:
    """Array-like of integer ids -> int64 numpy, range-checked against ``n``."""
    arr = x.detach().cpu().numpy() if isinstance(x, torch.Tensor) else np.asarray(x)
    if arr.size and not np.issubdtype(arr.dtype, np.integer):
        raise ShapeError(f"{name}: expected integer ids, got dtype {arr.dtype}")
    arr = arr.astype(np.int64, copy=False)
    check_shape(torch.empty(arr.shape, device="meta"), dims, name)
    if n is not None and arr.size and (arr.min() < 0 or arr.max() >= n):
        raise ShapeError(
            f"{name}: expected ids in [0, {n}), got range [{arr.min()}, {arr.max()}]"
        )
    return arr


def _tensor(x, dtype, device) -> torch.Tensor:
    """Array-like or tensor -> tensor of ``dtype`` on ``device`` (numpy views with negative
    strides, e.g. ``a[::-1]``, are copied: torch refuses them)."""
    if isinstance(x, np.ndarray):
        x = np.ascontiguousarray(x)
    return torch.as_tensor(x, dtype=dtype, device=device)


def _floating(x):
    """Integer or bool tensors -> float64 (matmul with the float pose needs one dtype)."""
    if isinstance(x, torch.Tensor) and not x.is_floating_point():
        return x.to(torch.float64)
    return x


def _mesh(nodes, faces) -> tuple[np.ndarray, np.ndarray]:
    v = _to_numpy(nodes, "nodes", ["V", 3])
    f = _to_index(faces, "faces", len(v), ["F", 3])
    return v, f


def _rng(generator: GeneratorLike) -> np.random.Generator:
    """numpy Generator from a numpy/torch Generator, an int seed, or None (torch's global RNG,
    so ``torch.manual_seed`` makes the noise reproducible)."""
    if isinstance(generator, np.random.Generator):
        return generator
    if isinstance(generator, torch.Generator):
        seed = int(torch.randint(0, 2**62, (1,), generator=generator).item())
        return np.random.default_rng(seed)
    if generator is None:
        return np.random.default_rng(int(torch.randint(0, 2**62, (1,)).item()))
    if isinstance(generator, (int, np.integer)) and not isinstance(generator, bool):
        return np.random.default_rng(int(generator))
    raise ShapeError(
        f"generator: expected a numpy/torch Generator, an int seed or None, "
        f"got {type(generator).__name__}"
    )


def _check_fraction(value: float, name: str = "fraction") -> float:
    value = float(value)
    if not 0 < value < 1:
        raise ShapeError(f"{name}: expected a value in (0, 1), got {value}")
    return value


def _check_nonneg(value: float, name: str) -> float:
    value = float(value)
    if not math.isfinite(value) or value < 0:
        raise ShapeError(f"{name}: expected a finite value >= 0, got {value}")
    return value


def _normalize(v: np.ndarray, name: str) -> np.ndarray:
    n = float(np.linalg.norm(v))
    if n < 1e-12:
        raise ShapeError(f"{name}: expected a non-zero vector, got {v.tolist()}")
    return v / n


def _fill_triangles(
    image: np.ndarray, pix: np.ndarray, order: np.ndarray, values: np.ndarray | None
) -> None:
    """Fill projected triangles ``pix (F, 3, 2)`` in ``order``, one call per triangle."""
    pts = np.round(pix * _SCALE).astype(np.int32)
    fill = cv2.fillConvexPoly
    if values is None:
        for k in order.tolist():
            fill(image, pts[k], 255, cv2.LINE_8, _SHIFT)
    else:
        vals = values.tolist()
        for k in order.tolist():
            fill(image, pts[k], vals[k], cv2.LINE_8, _SHIFT)


# --------------------------------------------------------------------------- camera



def _frame(frame) -> str:
    """``frame`` checked: "world" or "camera" (anything else was taken as the camera's)."""
    if frame not in ("world", "camera"):
        raise ShapeError(f"frame: expected 'world' or 'camera', got {frame!r}")
    return frame

@dataclass(frozen=True, eq=False)
class PinholeCamera:
    """Pinhole camera: intrinsics in pixels and the world -> camera pose.

    Args:
        fx, fy: focal lengths in pixels.
        cx, cy: principal point in pixels (pixel centres at integer coordinates).
        width, height: image size in pixels.
        world_to_camera: (4, 4) rigid transform, camera frame x right, y down, z forward.

    Example:
        >>> cam = PinholeCamera.look_at((0, 0, 0.5), (0, 0, 0))
        >>> px, depth = cam.project(np.zeros((1, 3)))
        >>> px.shape, float(depth[0])
        ((1, 2), 0.5)
    """

    fx: float
    fy: float
    cx: float
    cy: float
    width: int = 1280
    height: int = 720
    world_to_camera: np.ndarray = field(default_factory=lambda: np.eye(4))

    def __post_init__(self):
        def number(name: str) -> float:
            value = getattr(self, name)
            try:
                if isinstance(value, (str, bytes, bool)):
                    raise TypeError
                return float(value)
            except (TypeError, ValueError):
                raise ShapeError(f"{name}: expected a number, got {value!r}") from None

        for name in ("fx", "fy"):
            value = number(name)
            if not math.isfinite(value) or value <= 0:
                raise ShapeError(f"{name}: expected a focal length > 0 px, got {value}")
            object.__setattr__(self, name, value)
        for name in ("cx", "cy"):
            value = number(name)
            if not math.isfinite(value):
                raise ShapeError(f"{name}: expected a finite principal point, got {value}")
            object.__setattr__(self, name, value)
        for name in ("width", "height"):
            value = getattr(self, name)
            if int(value) != value or int(value) < 1:
                raise ShapeError(f"{name}: expected a positive int, got {value!r}")
            object.__setattr__(self, name, int(value))
        raw = _to_numpy(self.world_to_camera, "world_to_camera", [4, 4])
        # a calibration saved in float32 is orthonormal to ~1e-7 only: checked at its own
        # precision (1e-9 refused it), then kept in float64
        single = str(getattr(self.world_to_camera, "dtype", "")).endswith("float32")
        tol = 1e-5 if single else 1e-9
        T = raw.astype(np.float64, copy=True)
        R = T[:3, :3]
        ortho = np.abs(R @ R.T - np.eye(3)).max()
        bottom = np.abs(T[3] - [0, 0, 0, 1]).max()
        if ortho > tol or np.linalg.det(R) < 0 or bottom > tol:
            raise ShapeError(
                "world_to_camera: expected a rigid transform (rotation with det +1, "
                f"last row 0 0 0 1); got |R R^T - I| = {ortho:.2g}, det R = "
                f"{np.linalg.det(R):.4g}, last row off by {bottom:.2g} (tolerance {tol:g})"
            )
        T[3] = [0, 0, 0, 1]
        T.setflags(write=False)
        object.__setattr__(self, "world_to_camera", T)

    def __repr__(self) -> str:
        eye = np.round(self.position, 4).tolist()
        return (
            f"PinholeCamera(fx={self.fx:g}, fy={self.fy:g}, cx={self.cx:g}, cy={self.cy:g}, "
            f"width={self.width}, height={self.height}, position={eye})"
        )

    # ---- construction
    @classmethod
    def look_at(
        cls,
        eye,
        target,
        up=None,
        *,
        f: float | None = None,
        fov: float | None = None,
        width: int = 1280,
        height: int = 720,
    ) -> PinholeCamera:
        """Camera at ``eye`` looking at ``target``.

        Args:
            eye, target: (3,) world points [m].
            up: (3,) world direction that appears up in the image; default world +z, or
                world +y when looking (nearly) along z (a top-down view then shows world x to
                the right and world y up).
            f: focal length in px (default 1322, the method's prototype camera).
            fov: horizontal field of view in degrees (instead of ``f``).
            width, height: image size in px; the principal point is the image centre.
        """
        eye = _to_numpy(eye, "eye", [3])
        target = _to_numpy(target, "target", [3])
        forward = _normalize(target - eye, "target - eye")
        if up is None:
            up = np.array([0.0, 0.0, 1.0])
            if abs(forward @ up) > 0.99:
                up = np.array([0.0, 1.0, 0.0])
        up = _normalize(_to_numpy(up, "up", [3]), "up")
        if abs(forward @ up) > 1 - 1e-9:
            raise ShapeError("up: expected a direction not parallel to the viewing direction")
        x_axis = _normalize(np.cross(forward, up), "forward x up")
        y_axis = np.cross(forward, x_axis)  # image down
        R = np.stack([x_axis, y_axis, forward])
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = -R @ eye
        if f is not None and fov is not None:
            raise ShapeError("f, fov: expected at most one of them")
        if fov is not None:
            fov = float(fov)
            if not 0 < fov < 180:
                raise ShapeError(f"fov: expected degrees in (0, 180), got {fov}")
            f = 0.5 * width / math.tan(math.radians(fov) / 2)
        f = 1322.0 if f is None else float(f)
        return cls(f, f, (width - 1) / 2, (height - 1) / 2, width, height, T)

    # ---- pose
    @property
    def pose(self) -> np.ndarray:
        """Alias of ``world_to_camera`` (4, 4)."""
        return self.world_to_camera

    @property
    def rotation(self) -> np.ndarray:
        """(3, 3) world -> camera rotation (rows: camera axes in world coordinates)."""
        return self.world_to_camera[:3, :3]

    @property
    def camera_to_world(self) -> np.ndarray:
        """(4, 4) camera -> world transform (the inverse pose)."""
        R, t = self.rotation, self.world_to_camera[:3, 3]
        T = np.eye(4)
        T[:3, :3] = R.T
        T[:3, 3] = -R.T @ t
        return T

    @property
    def position(self) -> np.ndarray:
        """(3,) camera centre in the world [m]."""
        return -self.rotation.T @ self.world_to_camera[:3, 3]

    @property
    def intrinsics(self) -> np.ndarray:
        """(3, 3) matrix K."""
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1.0]])

    def _Rt(self, like):
        R, t = self.rotation, self.world_to_camera[:3, 3]
        if isinstance(like, torch.Tensor):
            dtype = like.dtype if like.is_floating_point() else torch.float64
            return (
                torch.tensor(R, dtype=dtype, device=like.device),
                torch.tensor(t, dtype=dtype, device=like.device),
            )
        return R, t

    def to_camera(self, points):
        """World points (..., 3) -> camera frame (..., 3) (numpy or torch, same type out)."""
        points = _floating(points)
        R, t = self._Rt(points)
        return points @ R.T + t

    def to_world(self, points):
        """Camera-frame points (..., 3) -> world (..., 3)."""
        points = _floating(points)
        R, t = self._Rt(points)
        return (points - t) @ R

    def vector_to_world(self, v):
        """Camera-frame vectors (velocities) (..., 3) -> world (..., 3): rotation only."""
        v = _floating(v)
        R, _ = self._Rt(v)
        return v @ R

    def vector_to_camera(self, v):
        """World vectors (..., 3) -> camera frame (..., 3): rotation only."""
        v = _floating(v)
        R, _ = self._Rt(v)
        return v @ R.T

    def twist_to_world(self, twist):
        """Camera-frame twists (..., 6) = (v, omega) -> world; both parts rotate (the
        reference point, e.g. the gripper, is unchanged)."""
        cat = torch.cat if isinstance(twist, torch.Tensor) else np.concatenate
        return cat([self.vector_to_world(twist[..., :3]), self.vector_to_world(twist[..., 3:])], -1)

    # ---- projection
    def project(self, points, *, frame: Frame = "world"):
        """Project 3D points.

        Args:
            points: (..., 3) world (or camera-frame, ``frame="camera"``) points [m], numpy or
                torch (differentiable; integer tensors are taken as float64).
        Returns:
            pixels (..., 2) (x right, y down; integer values at pixel centres) and
            depth (..., ) the camera-frame z [m]; points with depth <= 0 are behind the
            camera and their pixels meaningless.
        """
        if not isinstance(points, torch.Tensor):
            points = _to_numpy(points, "points", ["*", 3])
        elif points.shape[-1:] != (3,):
            raise ShapeError(f"points: expected (*, 3), got {tuple(points.shape)}")
        points = _floating(points)
        pc = self.to_camera(points) if _frame(frame) == "world" else points
        z = pc[..., 2]
        u = self.fx * pc[..., 0] / z + self.cx
        v = self.fy * pc[..., 1] / z + self.cy
        stack = torch.stack if isinstance(pc, torch.Tensor) else np.stack
        return stack([u, v], -1), z

    def unproject(self, pixels, depth=None, *, frame: Frame = "world"):
        """Back-project pixels at given depths, or a whole depth map.

        Args:
            pixels: (..., 2) pixel coordinates, with ``depth`` (...) camera z [m]; or, with
                ``depth=None``, a depth map (H, W) (NaN, 0 or negative = no return, as RGB-D
                sensors report it) -> organised point cloud.
            frame: frame of the returned points.
        Returns:
            points (..., 3) [m] (for a depth map: (H, W, 3), NaN where there is no return,
            as :func:`depth_to_points` masks it); a tensor (differentiable) if ``pixels`` or
            ``depth`` is one, else numpy.
        """
        frame = _frame(frame)
        if depth is None:
            if isinstance(pixels, torch.Tensor):  # stays a tensor: differentiable in depth
                depth = _floating(pixels)
            else:
                depth = np.asarray(pixels, dtype=np.float64)
            if depth.ndim != 2:
                raise ShapeError(f"depth: expected (H, W), got {tuple(depth.shape)}")
            # a depth of 0 (or below) is a missing return, not a point at the camera centre
            if isinstance(depth, torch.Tensor):
                depth = torch.where(depth > 0, depth, torch.full_like(depth, float("nan")))
            else:
                depth = np.where(depth > 0, depth, np.nan)
            rows, cols = np.mgrid[0 : depth.shape[0], 0 : depth.shape[1]]
            pixels = np.stack([cols, rows], -1).astype(np.float64)
        torch_in = isinstance(pixels, torch.Tensor) or isinstance(depth, torch.Tensor)
        if torch_in:
            ref = pixels if isinstance(pixels, torch.Tensor) else depth
            dtype = ref.dtype if ref.is_floating_point() else torch.float64
            pixels = _tensor(pixels, dtype, ref.device)
            depth = _tensor(depth, dtype, ref.device)
            if pixels.shape[-1:] != (2,) or pixels.shape[:-1] != depth.shape:
                raise ShapeError(
                    f"pixels, depth: expected (*, 2) and (*), got {tuple(pixels.shape)} "
                    f"and {tuple(depth.shape)}"
                )
        else:
            pixels = np.asarray(pixels, dtype=np.float64)
            depth = np.asarray(depth, dtype=np.float64)
            if pixels.shape[-1:] != (2,) or pixels.shape[:-1] != depth.shape:
                raise ShapeError(
                    f"pixels, depth: expected (*, 2) and (*), got {pixels.shape} and {depth.shape}"
                )
        x = (pixels[..., 0] - self.cx) / self.fx * depth
        y = (pixels[..., 1] - self.cy) / self.fy * depth
        stack = torch.stack if torch_in else np.stack
        pc = stack([x, y, depth], -1)
        return self.to_world(pc) if frame == "world" else pc

    def rays(self, pixels) -> np.ndarray:
        """(..., 2) pixels -> (..., 3) camera-frame ray directions with unit z."""
        pixels = np.asarray(pixels, dtype=np.float64)
        return np.stack(
            [(pixels[..., 0] - self.cx) / self.fx, (pixels[..., 1] - self.cy) / self.fy,
             np.ones(pixels.shape[:-1])], -1
        )

    def pixel_size_at(self, depth):
        """Metres per pixel at camera depth ``depth`` [m] (mean of the two axes)."""
        return depth * (2.0 / (self.fx + self.fy))

    def pixel_displacement_to_camera(self, displacement, depth):
        """Image-plane displacement (..., 2) [px] at depth (...) [m] -> camera-frame metric
        displacement (..., 3) parallel to the image plane (z = 0): dx = du z / fx."""
        if isinstance(displacement, torch.Tensor):
            displacement = _floating(displacement)
            depth = _tensor(depth, displacement.dtype, displacement.device)
            zero = torch.zeros_like(displacement[..., 0])
            return torch.stack(
                [displacement[..., 0] * depth / self.fx, displacement[..., 1] * depth / self.fy,
                 zero], -1
            )
        displacement = np.asarray(displacement, dtype=np.float64)
        depth = np.asarray(depth, dtype=np.float64)
        return np.stack(
            [displacement[..., 0] * depth / self.fx, displacement[..., 1] * depth / self.fy,
             np.zeros(np.broadcast_shapes(displacement.shape[:-1], depth.shape))], -1
        )

    def in_image(self, pixels) -> np.ndarray:
        """(..., 2) -> bool (...): inside the image (pixel centre rounding)."""
        p = np.round(np.asarray(pixels, dtype=np.float64))
        return (p[..., 0] >= 0) & (p[..., 0] < self.width) & (p[..., 1] >= 0) & (
            p[..., 1] < self.height
        )


def default_camera_for(
    nodes,
    *,
    distance: float = 0.5,
    f: float = 1322.0,
    width: int = 1280,
    height: int = 720,
    margin: float = 0.05,
) -> PinholeCamera:
    """A top-down camera framing a mesh (+z is world up).

    The camera sits ``distance`` metres above the mesh's lowest point, over the centre of its
    bounding box, looking down -z with world x to the right and world y up in the image
    (the design notes' prototype: 0.5 m, f = 1322 px, ~0.33 mm per px at mid-height of a 14 cm
    liver). If the mesh would not fit the image with a ``margin`` (fraction of the image) on
    every side, the camera is raised until it does.

    Args:
        nodes: (V, 3) mesh nodes [m].
    """
    v = _to_numpy(nodes, "nodes", ["V", 3])
    lo, hi = v.min(0), v.max(0)
    centre = 0.5 * (lo + hi)
    distance = float(distance)
    if distance <= hi[2] - lo[2]:
        raise ShapeError(
            f"distance: expected more than the mesh height {hi[2] - lo[2]:.3g} m, got {distance}"
        )
    # fit: half-extents at the top's depth within the usable half-image
    half_w = 0.5 * width * (1 - 2 * margin) / f
    half_h = 0.5 * height * (1 - 2 * margin) / f
    top_depth = distance - (hi[2] - lo[2])
    need = max((hi[0] - lo[0]) / 2 / half_w, (hi[1] - lo[1]) / 2 / half_h)
    if top_depth < need:
        distance += need - top_depth
    eye = np.array([centre[0], centre[1], lo[2] + distance])
    target = np.array([centre[0], centre[1], lo[2]])
    return PinholeCamera.look_at(eye, target, (0.0, 1.0, 0.0), f=f, width=width, height=height)


# --------------------------------------------------------------------------- occluders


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


# --------------------------------------------------------------------------- rendering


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


# --------------------------------------------------------------------------- observations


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


# --------------------------------------------------------------------------- sensor


class CameraSensor:
    """A camera with its occluders and noise model, observing scenes frame after frame.

    Keeps one random stream (seeded) so that successive frames get fresh, reproducible noise;
    the ``*_batch`` methods loop over a batch of scenes (nodes (B, V, 3)).

    Example:
        >>> cam = PinholeCamera.look_at((0, 0, 0.5), (0, 0, 0))
        >>> sensor = CameraSensor(cam, pixel_noise=0.5, seed=0)
    """

    def __init__(
        self, camera: PinholeCamera, *, occluders: Sequence[Occluder] = (),
        pixel_noise: float = 0.0, depth_noise: float = 0.0, dropout: float = 0.0,
        seed: GeneratorLike = None, cull: Cull = "none",
    ):
        self.camera = camera
        self.occluders = _check_occluders(occluders)
        self.pixel_noise = _check_nonneg(pixel_noise, "pixel_noise")
        self.depth_noise = _check_nonneg(depth_noise, "depth_noise")
        self.dropout = float(dropout)
        if not 0 <= self.dropout < 1:  # (1 would lose every feature in every frame)
            raise ShapeError(f"dropout: expected a probability in [0, 1), got {dropout!r}")
        self.cull = cull
        self.rng = _rng(seed)

    def __repr__(self) -> str:
        return (f"CameraSensor({self.camera!r}, occluders={len(self.occluders)}, "
                f"pixel_noise={self.pixel_noise}, depth_noise={self.depth_noise})")

    def contour(self, nodes, faces, **kw) -> ContourObservation:
        return observe_contour(self.camera, nodes, faces, occluders=self.occluders,
                               pixel_noise=self.pixel_noise, generator=self.rng,
                               cull=self.cull, **kw)

    def curve(self, nodes, faces, curve, **kw) -> CurveObservation:
        return observe_curve(self.camera, nodes, faces, curve, occluders=self.occluders,
                             pixel_noise=self.pixel_noise, depth_noise=self.depth_noise,
                             generator=self.rng, cull=self.cull, **kw)

    def features(self, nodes, faces, ids, **kw) -> FeatureObservation:
        return observe_features(self.camera, nodes, faces, ids, occluders=self.occluders,
                                pixel_noise=self.pixel_noise, depth_noise=self.depth_noise,
                                dropout=self.dropout, generator=self.rng, cull=self.cull,
                                **kw)

    def surface(self, nodes, faces, **kw) -> SurfaceObservation:
        return observe_surface(self.camera, nodes, faces, occluders=self.occluders,
                               depth_noise=self.depth_noise, generator=self.rng,
                               cull=self.cull, **kw)

    def depth(self, nodes, faces, **kw) -> DepthRender:
        return render_depth(self.camera, nodes, faces, occluders=self.occluders,
                            depth_noise=self.depth_noise, generator=self.rng, cull=self.cull,
                            **kw)

    def _batch(self, method, nodes, *args, **kw) -> list:
        v = nodes.detach().cpu().numpy() if isinstance(nodes, torch.Tensor) else np.asarray(nodes)
        if v.ndim != 3 or v.shape[-1] != 3:
            raise ShapeError(f"nodes: expected (B, V, 3), got {tuple(v.shape)}")
        return [method(v[b], *args, **kw) for b in range(len(v))]

    def contour_batch(self, nodes, faces, **kw) -> list[ContourObservation]:
        """One :class:`ContourObservation` per scene of nodes (B, V, 3)."""
        return self._batch(self.contour, nodes, faces, **kw)

    def curve_batch(self, nodes, faces, curve, **kw) -> CurveObservation:
        """Stacked: pixels (B, L, 2), points (B, L, 3), depth (B, L), visible (B, L)."""
        obs = self._batch(self.curve, nodes, faces, curve, **kw)
        return CurveObservation(*(np.stack(x) for x in zip(*obs, strict=True)))

    def features_batch(self, nodes, faces, ids, **kw) -> FeatureObservation:
        """Stacked: ids (B, K), pixels (B, K, 2), points (B, K, 3), depth, visible (B, K)."""
        obs = self._batch(self.features, nodes, faces, ids, **kw)
        return FeatureObservation(*(np.stack(x) for x in zip(*obs, strict=True)))

    def surface_batch(self, nodes, faces, *, roi=None, **kw) -> SurfaceObservation:
        """Stacked: points (B, h, w, 3), valid (B, h, w), pixels (B, h, w, 2), on one grid:
        ``roi``, or scene 0's silhouette box when not given."""
        v = nodes.detach().cpu().numpy() if isinstance(nodes, torch.Tensor) else np.asarray(nodes)
        if v.ndim != 3 or v.shape[-1] != 3:
            raise ShapeError(f"nodes: expected (B, V, 3), got {tuple(v.shape)}")
        first = self.surface(v[0], faces, roi=roi, **kw)
        obs = [first] + [self.surface(v[b], faces, roi=first.roi, **kw) for b in range(1, len(v))]
        return SurfaceObservation(np.stack([o.points for o in obs]),
                                  np.stack([o.valid for o in obs]),
                                  np.stack([o.pixels for o in obs]), first.roi)
