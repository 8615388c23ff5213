"""The pinhole camera model (OpenCV conventions) and the default placement above a mesh."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import torch

from ..._checks import ShapeError
from ._common import Frame, _floating, _normalize, _tensor, _to_numpy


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
