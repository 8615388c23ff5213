"""Shape signals: arc-length resampling, anchors, occlusion masks, completeness, fill-in.

A :class:`ShapeSignal` is what the wavelet descriptor consumes: a closed contour, an open
curve (2D or 3D) or an organised surface grid, sampled on ``N = 2**n`` arc-length samples (1D)
or an ``H x W`` grid (2D), with a per-sample observation mask and a completeness ratio
(``../shared/design/method.md``, section 1).

Conventions (all documented choices, **(design)** where method.md leaves them open):

- **Resampling.** Samples are uniform in arc length of the input polyline (linear
  interpolation between input points, fully vectorised: cumulative chord length,
  ``searchsorted``, lerp), so gradients flow with respect to the points. Closed contours:
  ``t_k = k L / N`` (the end point is not repeated); open curves: ``t_k = k L / (N - 1)`` (both
  end points are samples).
- **Contours.** A duplicated end point (last == first in every batch element) is dropped
  (in any case a closing segment of zero length is harmless). Orientation is normalised to a
  positive shoelace area in the given ``(x, y)`` coordinates (OpenCV outer contours have
  negative area in image coordinates, y down; :func:`torch_dwtbem.perception.contour_from_mask`
  already returns positive area). The canonical start is the first input point (or the first
  anchor when ``anchors`` are given); a reversal keeps that start: ``[p0, p_{P-1}, ..., p1]``.
- **Anchors (adaptive sampling).** ``anchors`` (B, K) are indices into the input points of
  tracked correspondences. The domain is split into segments between consecutive anchors
  (closed: ``K`` segments starting at ``anchors[:, 0]`` in contour order; open: ``K + 1``
  segments ``start -> a_0 -> ... -> a_{K-1} -> end``) and sampled uniformly in arc length
  within each segment. ``samples_per_segment`` (B, S) or (S,) fixes how many samples each
  segment gets; by default the allocation is proportional to this signal's own segment lengths
  (:func:`segment_allocation`, largest remainder). To make sample ``k`` the same material
  point on the current and the target shape, build the target first and pass
  ``samples_per_segment=target.samples_per_segment`` to the current shape.
- **Occlusion.** ``mask`` (B, P) is per-input-point visibility. A sample is observed iff the
  input segment it falls in has both end points visible. Unobserved samples are filled by
  linear interpolation in sample index between the nearest observed samples on either side
  (closed contours wrap around; open curves hold the end value constant beyond the last
  observed sample). Surfaces: unobserved grid cells are filled by a discrete harmonic
  (Laplace) interpolation with the observed cells as Dirichlet data, solved by batched
  conjugate gradients; it is defined for holes of any size and reproduces planar and bilinear
  surfaces exactly over holes enclosed by observed cells (``xy`` is discretely harmonic). At
  the grid border the fill has zero normal difference (free boundary), so a hole touching the
  border is extrapolated flat-ish, the 2D analogue of an open curve holding its end value.
  Filled samples stay ``False`` in the mask.
- **Completeness.** ``completeness`` is the observed fraction of the signal's own domain:
  observed arc length / total arc length of the input polyline (1D), the observed fraction of
  grid cells (2D: hidden cells' true positions are unknown). method.md asks for eta relative to the *target's* domain:
  :meth:`ShapeSignal.completeness_relative_to` weighs this signal's sample mask by the
  target's per-sample length (area) elements; :meth:`ShapeSignal.relative_to` returns a copy
  whose ``completeness`` is that ratio.

Modules: :mod:`.resample` (arc-length resampling, anchors), :mod:`.fill` (fill-in of hidden
samples), :mod:`.shape_signal` (:class:`ShapeSignal`); :mod:`._common` holds the caches and
validation they share.
"""

from .fill import fill_missing_1d, fill_missing_grid
from .resample import resample_polyline, segment_allocation
from .shape_signal import ShapeSignal

__all__ = ["ShapeSignal", "resample_polyline", "segment_allocation", "fill_missing_1d",
           "fill_missing_grid"]
