"""CameraSensor: a camera with its occluders and noise model, observing scenes frame after
frame."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from ..._checks import ShapeError
from ._common import Cull, GeneratorLike, _check_nonneg, _rng
from .observe import (
    ContourObservation,
    CurveObservation,
    FeatureObservation,
    SurfaceObservation,
    observe_contour,
    observe_curve,
    observe_features,
    observe_surface,
)
from .occluders import Occluder, _check_occluders
from .pinhole import PinholeCamera
from .render import DepthRender, render_depth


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
