"""What the controller sees of a simulated scene, in each feedback modality, and back.

:class:`Feedback` turns plant states (nodes (B, V, 3)) into :class:`ShapeSignal` observations
through the virtual camera (occluders, noise), gives the gripper points in the feedback's frame,
converts the controller's commands into world-frame gripper motions, and measures the
ground-truth errors the benchmarks report (never on the occluded observation).

Modalities (method.md section 1):

- ``contour``: the silhouette outline in pixels (closed).
- ``curve2d``: the projected feature curve (mesh ``feature_curve``) in pixels (open).
- ``curve3d``: the same curve's 3D points measured from the depth map [m].
- ``surface``: an organised (h, w) grid of tracked material points on the top surface
  (barycentric points of surface triangles, laid on a regular grid over the rest shape), each
  projected, tested for visibility and measured in 3D from the depth map: the simulator's
  feature tracker of method.md section 1 taken to a full grid, so that grid node (i, j) is
  the same material point in every frame.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Literal

import numpy as np
import torch
from torch import Tensor

from .._checks import ShapeError, check_shape
from .._choices import MODALITIES
from ..alignment import cyclic_correspondence, fourier_shift
from ..signals import ShapeSignal
from .camera import (
    CameraSensor,
    Occluder,
    PinholeCamera,
    default_camera_for,
    occluder_hiding_outline,
    occluder_hiding_points,
    render_depth,
)

__all__ = ["Feedback", "Modality", "MODALITIES", "best_shift_rms", "top_surface_points"]

Modality = Literal["contour", "curve2d", "curve3d", "surface"]


def best_shift_rms(current: Tensor, target: Tensor) -> Tensor:
    """RMS distance between two closed contours at their best cyclic (sub-sample) shift.

    No rotation, scale or translation is removed: this is the benchmark's image-space error.

    Args:
        current, target: (B, 2, N) samples of closed outlines.

    Returns:
        (B,) min over shifts s of sqrt(mean_n |current[n + s] - target[n]|^2).
    """
    shift, rms_integer = cyclic_correspondence(current, target, centre=False)
    moved = fourier_shift(current, shift)
    rms = torch.sqrt(((moved - target) ** 2).sum(1).mean(-1))
    return torch.minimum(rms, rms_integer)


def top_surface_points(nodes: np.ndarray, faces: np.ndarray, shape: tuple[int, int], *,
                       margin: float = 0.04) -> tuple[np.ndarray, np.ndarray]:
    """Material points on a regular (h, w) grid over the top (+z facing) surface.

    A vertical ray through each grid position (over the xy bounding box shrunk by ``margin``)
    hits the highest surface triangle; the point is kept as (triangle id, barycentric
    coordinates), so it moves with the mesh. Rays that miss the body (concave outlines) take
    the centroid of the nearest upward-facing triangle.

    Returns:
        triangles (h, w) int64 and barycentric weights (h, w, 3).
    """
    h, w = shape
    lo, hi = nodes[:, :2].min(0), nodes[:, :2].max(0)
    pad = margin * (hi - lo)
    xs = np.linspace(lo[0] + pad[0], hi[0] - pad[0], w)
    ys = np.linspace(hi[1] - pad[1], lo[1] + pad[1], h)  # rows top to bottom in the image
    P = np.stack(np.meshgrid(xs, ys), -1).reshape(-1, 2)
    tri = nodes[faces]  # (F, 3, 3)
    a, b, c = tri[:, 0, :2], tri[:, 1, :2], tri[:, 2, :2]
    v0, v1 = b - a, c - a
    det = v0[:, 0] * v1[:, 1] - v0[:, 1] * v1[:, 0]
    up = det > 1e-14  # faces seen from above (counter-clockwise in xy)
    best_t = np.full(len(P), -1)
    best_w = np.zeros((len(P), 3))
    best_z = np.full(len(P), -np.inf)
    for f in np.nonzero(up)[0]:
        d = P - a[f]
        l1 = (d[:, 0] * v1[f, 1] - d[:, 1] * v1[f, 0]) / det[f]
        l2 = (v0[f, 0] * d[:, 1] - v0[f, 1] * d[:, 0]) / det[f]
        l0 = 1 - l1 - l2
        inside = (l0 >= -1e-12) & (l1 >= -1e-12) & (l2 >= -1e-12)
        z = l0 * tri[f, 0, 2] + l1 * tri[f, 1, 2] + l2 * tri[f, 2, 2]
        better = inside & (z > best_z)
        best_t[better], best_z[better] = f, z[better]
        best_w[better] = np.stack([l0, l1, l2], -1)[better]
    miss = best_t < 0
    if miss.all():
        raise ShapeError("nodes: no upward-facing surface under the grid")
    if miss.any():
        # rays past a concave outline (e.g. between two lobes): the nearest upward face's
        # closest vertex-weighted point, so the grid stays organised and on the material
        up_ids = np.nonzero(up)[0]
        centres = tri[up_ids, :, :2].mean(1)
        near = up_ids[np.argmin(((P[miss, None] - centres[None]) ** 2).sum(-1), 1)]
        best_t[miss] = near
        best_w[miss] = 1.0 / 3.0
    return best_t.reshape(h, w), best_w.reshape(h, w, 3)


class Feedback:
    """Observations, gripper points, command conversion and ground truth for one modality.

    Args:
        mesh: the scenes' TetMesh (faces and feature curve come from it).
        modality: "contour", "curve2d", "curve3d" or "surface".
        batch_size: B.
        camera: PinholeCamera (default: :func:`default_camera_for` the rest shape).
        n_samples: samples of contour/curve signals (a power of two).
        surface_shape: (h, w) tracked grid for surfaces (powers of two).
        occlusion: fraction of the outline (contour: its points under a band over a
            contiguous arc; curves: their length, within about one segment, under a band over
            a contiguous run of nodes) or of the surface grid points (a disc) hidden by an
            instrument, per scene, placed on the first observed state (``place_occluders``).
        pixel_noise, depth_noise: sigma in px and m.
        seed: noise and occluder placement.
        contour_smooth: Gaussian sigma (outline points) smoothing the silhouette's pixel chain
            (its staircase otherwise jitters the arc-length sampling by ~1 px).
        occlusion_mode: "amodal" (the hidden outline points keep their true positions under
            the mask, which fixes the seen part's arc-length sampling as a complete view
            would) or "modal" (contours: each hidden run is replaced by the straight chord
            between the seen points beside it, as a camera that sees nothing under the
            occluder could close the gap).
    """

    def __init__(
        self, mesh, modality: Modality, batch_size: int, *, camera: PinholeCamera | None = None,
        n_samples: int = 256, surface_shape: tuple[int, int] = (16, 16), occlusion: float = 0.0,
        pixel_noise: float = 0.0, depth_noise: float = 0.0, seed: int = 0,
        contour_smooth: float = 2.0, occlusion_mode: str = "amodal",
    ) -> None:
        if modality not in MODALITIES:
            raise ShapeError(f"modality: expected one of {MODALITIES}, got {modality!r}")
        self.occlusion_mode = check_occlusion_mode(occlusion_mode, modality)
        if isinstance(batch_size, bool) or not isinstance(batch_size, int | np.integer) \
                or batch_size < 1:
            raise ShapeError(f"batch_size: expected an int >= 1, got {batch_size!r}")
        batch_size = int(batch_size)
        if not 0 <= occlusion < 1:
            raise ShapeError(f"occlusion: expected a fraction in [0, 1), got {occlusion!r}")
        self.mesh, self.modality, self.batch_size = mesh, modality, batch_size
        self.faces = mesh.surface_faces()
        self.camera = camera if camera is not None else default_camera_for(mesh.nodes)
        self.n_samples, self.surface_shape = n_samples, tuple(surface_shape)
        self.occlusion = float(occlusion)
        self.contour_smooth = float(contour_smooth)
        self.pixel_noise, self.depth_noise = float(pixel_noise), float(depth_noise)
        self.seed = int(seed)
        self.rng = np.random.default_rng(seed)
        self._sensor_seeds = [int(self.rng.integers(2**31)) for _ in range(batch_size)]
        self.sensors = [CameraSensor(self.camera, pixel_noise=pixel_noise, depth_noise=depth_noise,
                                     seed=s) for s in self._sensor_seeds]
        self.truth = CameraSensor(self.camera)
        if modality in ("curve2d", "curve3d"):
            if mesh.feature_curve is None or len(mesh.feature_curve) < 4:
                raise ShapeError("mesh.feature_curve: expected at least 4 node ids for curves")
            self.curve = np.asarray(mesh.feature_curve)
        if modality == "surface":
            self.grid_triangles, self.grid_weights = top_surface_points(
                np.asarray(mesh.nodes), self.faces, self.surface_shape)

    @property
    def dim(self) -> int:
        """Dimension of the feedback's frame: 2 (pixels) or 3 (metres)."""
        return 2 if self.modality in ("contour", "curve2d") else 3

    @property
    def unit(self) -> str:
        return "px" if self.dim == 2 else "m"

    def reset_noise(self) -> None:
        """Restart every scene's noise stream from its seed: each episode run (each method of
        a benchmark) then sees the same noise, frame by frame (no effect without noise)."""
        for sensor, seed in zip(self.sensors, self._sensor_seeds, strict=True):
            sensor.rng = np.random.default_rng(seed)

    # ------------------------------------------------------------------ occluders
    def place_occluders(self, nodes: Tensor) -> None:
        """Put one instrument per scene over ``occlusion`` of what is seen at ``nodes``
        (batch_size, V, 3)."""
        self._check_nodes(nodes, self.batch_size)
        if self.occlusion <= 0:
            return
        v = nodes.detach().cpu().numpy()
        for b, sensor in enumerate(self.sensors):
            # each scene's own generator, made anew per call from (seed, scene): every
            # episode (every method of a benchmark run) gets the same instruments, and a
            # scene gets the same one whatever the batch size (a shared stream gave the
            # next method, and every scene of a larger batch, different draws)
            rng = np.random.default_rng([self.seed, b])
            if self.modality == "contour":
                pts = self.truth.contour(v[b], self.faces, smooth=self.contour_smooth).points
                occ = occluder_hiding_outline(pts, self.occlusion, start=float(rng.random()))
            elif self.modality in ("curve2d", "curve3d"):
                o = self.truth.curve(v[b], self.faces, self.curve)
                # the fraction is of the signal's own length: pixels (2D) or metres (3D)
                measure = o.pixels if self.modality == "curve2d" else o.points
                occ = _band_over_curve(o.pixels, self.occlusion, float(rng.random()), measure)
            else:
                pix, _ = self.camera.project(self._grid_world(v[b]))
                occ = occluder_hiding_points(pix.reshape(-1, 2), self.occlusion, generator=rng)
            sensor.occluders = (occ,)

    # ------------------------------------------------------------------ observation
    def _grid_world(self, v: np.ndarray) -> np.ndarray:
        corners = v[self.faces[self.grid_triangles]]  # (h, w, 3, 3)
        return (self.grid_weights[..., None] * corners).sum(-2)

    def _check_nodes(self, nodes: Tensor, batch: int | None) -> None:
        """nodes: (batch, V, 3) with the mesh's V (any batch when ``batch`` is None)."""
        B = "B" if batch is None else batch
        check_shape(nodes, [B, len(self.mesh.nodes), 3], "nodes")

    def observe(self, nodes: Tensor, *, truth: bool = False) -> ShapeSignal:
        """The ShapeSignal seen at plant states ``nodes`` (B, V, 3) (``truth``: complete and
        noise-free, as a target is given, for any B; otherwise B = batch_size, one sensor per
        scene)."""
        self._check_nodes(nodes, None if truth else self.batch_size)
        v = nodes.detach().cpu().numpy()
        B = v.shape[0]
        sensors = [self.truth] * B if truth else self.sensors
        dtype = nodes.dtype
        if self.modality == "contour":
            obs = [sensors[b].contour(v[b], self.faces, smooth=self.contour_smooth)
                   for b in range(B)]
            return _stack_contours(obs, self.n_samples, dtype,
                                   modal=self.occlusion_mode == "modal" and not truth)
        if self.modality in ("curve2d", "curve3d"):
            obs = [sensors[b].curve(v[b], self.faces, self.curve) for b in range(B)]
            key = "pixels" if self.modality == "curve2d" else "points"
            pts = torch.as_tensor(np.stack([getattr(o, key) for o in obs]), dtype=dtype)
            vis = torch.as_tensor(np.stack([o.visible for o in obs]))
            return ShapeSignal.curve(pts, self.n_samples, None if truth else vis)
        obs = []
        for b in range(B):
            render = render_depth(self.camera, v[b], self.faces, occluders=sensors[b].occluders)
            obs.append(_observe_grid(sensors[b], v[b], self.faces, self._grid_world(v[b]), render))
        h, w = self.surface_shape
        pts = torch.as_tensor(np.stack([o[0] for o in obs]), dtype=dtype).reshape(B, h, w, 3)
        vis = torch.as_tensor(np.stack([o[1] for o in obs])).reshape(B, h, w)
        if truth:
            vis = torch.ones_like(vis)
        if not bool(vis.flatten(1).any(1).all()):
            raise ShapeError("surface: a scene has no visible grid point")
        return ShapeSignal.surface(torch.where(vis[..., None], pts, torch.zeros_like(pts)), vis)

    def gripper_points(self, positions: Tensor) -> Tensor:
        """Gripper positions (B, G, 3) world [m] -> the feedback's frame (B, G, d)."""
        if self.dim == 3:
            return positions
        pix, _ = self.camera.project(positions)
        return pix

    # ------------------------------------------------------------------ commands
    def to_world(self, command, positions: Tensor) -> tuple[Tensor, Tensor]:
        """A controller's command -> world gripper motion (delta (B, G, 3) [m], rotation
        (B, G, 3) axis-angle [rad]).

        ``command`` is a :class:`~torch_dwtbem.servo.ServoCommand` or a (B, G, d) tensor of
        displacements in the feedback's frame (baselines; online FEM gives (B, G, 3) metres).
        """
        linear = getattr(command, "linear", command)
        B, G = check_shape(positions, ["B", "G", 3], "positions").values()
        dtype = positions.dtype
        angular = getattr(command, "angular", None)
        approach = getattr(command, "approach", None)
        check_shape(linear, [B, G, "2|3"], "command.linear")
        if linear.shape[-1] == 3:
            delta = linear.to(dtype)
            if angular is None:
                return delta, torch.zeros_like(delta)
            check_shape(angular, [B, G, 3], "command.angular")
            return delta, angular.to(dtype)
        if angular is not None:
            check_shape(angular, [B, G], "command.angular")
        if approach is not None:
            check_shape(approach, [B, G], "command.approach")
        _, depth = self.camera.project(positions)
        cam = self.camera.pixel_displacement_to_camera(linear.to(dtype), depth)  # (B, G, 3)
        if approach is not None:
            cam = cam + torch.stack([torch.zeros_like(depth), torch.zeros_like(depth),
                                     approach.to(dtype) * depth], -1)
        delta = self.camera.vector_to_world(cam)
        axis = self.camera.vector_to_world(
            torch.tensor([0.0, 0.0, 1.0], dtype=dtype, device=delta.device))
        rot = torch.zeros_like(delta) if angular is None else angular.to(dtype)[..., None] * axis
        return delta, rot

    # ------------------------------------------------------------------ ground truth
    def truth_error(self, nodes: Tensor, target: ShapeSignal, target_nodes: Tensor) -> Tensor:
        """Ground-truth feedback-space error (B,): px for image modalities (best cyclic shift
        for contours, corresponding samples for curves), m (surface_error) for 3D ones."""
        if self.dim == 3:
            return surface_error(nodes, target_nodes, self.mesh)
        current = self.observe(nodes, truth=True)
        if self.modality == "contour":
            return best_shift_rms(current.values, target.values.to(current.values))
        d = current.values - target.values.to(current.values)
        return torch.sqrt((d**2).sum(1).mean(-1))


def surface_error(nodes: Tensor, target_nodes: Tensor, mesh) -> Tensor:
    """RMS distance [m] between corresponding surface nodes of two plant states (B,)."""
    ids = torch.as_tensor(mesh.surface_nodes(), device=nodes.device)
    d = nodes[:, ids] - target_nodes[:, ids].to(nodes)
    return torch.sqrt((d**2).sum(-1).mean(-1))


def _observe_grid(sensor: CameraSensor, v, faces, grid, render):
    from .camera import observe_points

    o = observe_points(sensor.camera, v, faces, grid.reshape(-1, 3), occluders=sensor.occluders,
                       pixel_noise=sensor.pixel_noise, depth_noise=sensor.depth_noise,
                       dropout=sensor.dropout, generator=sensor.rng, render=render)
    return o.points, o.visible


def _band_over_curve(pixels: np.ndarray, fraction: float, start: float,
                     measure: np.ndarray | None = None) -> Occluder:
    """A pixel-frame band over a contiguous run of an open curve's nodes (L, 2) [px] that hides
    ``fraction`` of the curve's length (measured along ``measure`` (L, d), default the pixels:
    pass the 3D points for a 3D curve signal).

    ShapeSignal sees a segment only when both its end nodes are visible, so a run of k
    interior nodes hides k + 1 segments (k at a curve end): the run is chosen by the segments
    it hides, starting near arc-length position ``start`` (in [0, 1)) of the free range, and
    its hidden length is within about one segment (half a segment but for tiny fractions:
    an interior run hides at least two) of the request. The radius stays under
    half the distance from the run to any node outside it, so only the run is hidden.
    """
    n = len(pixels)
    ref = pixels if measure is None else measure
    seg = np.linalg.norm(np.diff(ref, axis=0), axis=1)  # (L - 1,)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    total = cum[-1]
    want = fraction * total
    # the hidden segments are [j0, j1): first the node nearest the band's start on the arc
    s0 = start * (total - want)
    j0 = int(np.argmin(np.abs(cum[:-1] - s0)))
    # j1 = n - 1 is always allowed for j0 > 0, and j1 = 1 for j0 = 0 (n >= 4)
    ends = [j1 for j1 in range(j0 + 1, n)
            if j1 - j0 <= n - 2  # keep at least one segment seen
            and (j0 == 0 or j1 == n - 1 or j1 - j0 >= 2)]  # one interior segment: no node
    j1 = min(ends, key=lambda j: abs(cum[j] - cum[j0] - want))
    lo = j0 if j0 == 0 else j0 + 1  # an end node goes under the band too
    hi = j1 + 1 if j1 == n - 1 else j1
    run = pixels[lo:hi]
    out = np.concatenate([pixels[:lo], pixels[hi:]])
    step = np.linalg.norm(np.diff(pixels, axis=0), axis=1)
    radius = float(np.median(step)) * 0.75 + 3.0
    # stay clear of the nodes outside the run (rasterisation and pixel rounding take < 1 px)
    radius = min(radius, 0.5 * float(_distance_to_polyline(out, run).min()))
    return Occluder(run, max(radius, 1.0), "pixels")


def _distance_to_polyline(points: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """Distance (P,) of points (P, 2) to a polyline (K, 2) (K = 1: a point)."""
    if len(poly) == 1:
        return np.linalg.norm(points - poly[0], axis=1)
    a, b = poly[:-1], poly[1:]
    ab = b - a
    t = ((points[:, None] - a[None]) * ab[None]).sum(-1) / np.maximum((ab**2).sum(-1), 1e-300)
    proj = a[None] + np.clip(t, 0.0, 1.0)[..., None] * ab[None]
    return np.linalg.norm(points[:, None] - proj, axis=-1).min(1)


def check_occlusion_mode(mode: str, modality: str) -> str:
    """``mode`` if it is one :class:`Feedback` takes for ``modality``, else ShapeError."""
    if mode not in ("amodal", "modal"):
        raise ShapeError(f"occlusion_mode: expected 'amodal' or 'modal', got {mode!r}")
    if mode == "modal" and modality != "contour":
        raise ShapeError("occlusion_mode: 'modal' is implemented for contours only")
    return mode


def _chord_fill(points: np.ndarray, visible: np.ndarray) -> np.ndarray:
    """A closed outline (P, 2) with each hidden run (``visible`` (P,) False) replaced by
    evenly spaced points on the chord between the seen points beside it (a copy)."""
    out = np.array(points, dtype=np.float64, copy=True)
    P = len(out)
    if visible.all() or not visible.any():
        return out
    start = int(np.flatnonzero(visible)[0])  # walk from a seen point: runs never wrap
    order = (start + np.arange(P)) % P
    vis = visible[order]
    k = 0
    while k < P:
        if vis[k]:
            k += 1
            continue
        j = k
        while j < P and not vis[j]:
            j += 1
        a, b = out[order[k - 1]], out[order[j % P]]  # the seen points before and after
        t = (np.arange(1, j - k + 1) / (j - k + 1))[:, None]
        out[order[k:j]] = a + t * (b - a)
        k = j
    return out


def _stack_contours(obs: Sequence, n_samples: int, dtype, *, modal: bool = False
                    ) -> ShapeSignal:
    """Per-scene contours of different lengths -> one batched ShapeSignal (resampled each;
    ``modal``: hidden runs closed by their chords, :func:`_chord_fill`)."""
    sigs = []
    for o in obs:
        if len(o.points) < 4:
            raise ShapeError("contour: the tissue is not in view (fewer than 4 outline points)")
        points = _chord_fill(o.points, np.asarray(o.visible)) if modal else o.points
        pts = torch.as_tensor(points, dtype=dtype)[None]
        vis = torch.as_tensor(o.visible)[None]
        sigs.append(ShapeSignal.contour(pts, n_samples, vis if not bool(vis.all()) else None))
    return ShapeSignal(
        torch.cat([s.values for s in sigs]), torch.cat([s.mask for s in sigs]),
        torch.cat([s.completeness for s in sigs]), "contour",
    )
