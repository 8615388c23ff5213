"""The :class:`ShapeSignal` record: contours, curves and surfaces sampled for the wavelet
descriptor, with masks and completeness (the conventions are in the package docstring)."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import torch
from torch import Tensor

from .._checks import (
    ShapeError,
    as_float_tensor,
    check_finite,
    check_mask,
    check_scenes,
    check_shape,
    check_solver_dtype,
)
from ._common import (
    Kind,
    _as_points,
    _check_anchors,
    _check_finite_cheap,
    _check_n_samples,
    _derived,
    _sum_squares,
)
from .fill import fill_missing_1d, fill_missing_grid
from .resample import _closed_diff, resample_polyline


def _area_weights(grid: Tensor) -> Tensor:
    """Area element |dX/du x dX/dv| per grid cell (B, H, W) of grid (B, 3, H, W)."""
    du = torch.gradient(grid, dim=-1)[0] if grid.shape[-1] > 1 else torch.zeros_like(grid)
    dv = torch.gradient(grid, dim=-2)[0] if grid.shape[-2] > 1 else torch.zeros_like(grid)
    return torch.linalg.vector_norm(torch.cross(du, dv, dim=1), dim=1)


def _length_weights(values: Tensor, closed: bool) -> Tensor:
    """Arc-length element per sample (B, N) of samples (B, C, N): half the two chords."""
    x = values
    # sqrt of explicit squares: vector_norm over the (strided) channel dim is ~10x slower
    if closed:
        chord = torch.sqrt(_sum_squares(torch.roll(x, -1, dims=-1) - x, 1))
        return 0.5 * (chord + torch.roll(chord, 1, dims=-1))
    chord = torch.sqrt(_sum_squares(x[..., 1:] - x[..., :-1], 1))
    z = torch.zeros_like(chord[:, :1])
    return 0.5 * (torch.cat([chord, z], 1) + torch.cat([z, chord], 1))


def _explain_hidden_nan(points: Tensor, mask, name: str, exc: ShapeError) -> None:
    """Re-raise a finiteness error with what to do when every non-finite point is hidden
    (a depth camera's points without depth): the polyline still needs their positions
    (its arc length runs through them)."""
    if mask is None or not isinstance(mask, Tensor) or mask.shape != points.shape[:2]:
        return
    bad = ~torch.isfinite(points).all(-1)
    if bool(bad.any()) and not bool((bad & mask.to(torch.bool).to(bad.device)).any()):
        raise ShapeError(
            f"{name}: expected finite values, got NaN or inf at {int(bad.sum())} hidden "
            "points (mask False): the polyline runs through every point, hidden ones too; "
            "give them plausible positions (e.g. interpolated along the curve) or leave "
            "them out") from exc


@dataclass(frozen=True, eq=False)
class ShapeSignal:
    """A resampled, masked shape signal (method.md section 1).

    Attributes:
        values: (B, C, N) contour/curve samples (C = 2 or 3) or (B, 3, H, W) surface grid.
        mask: bool (B, N) or (B, H, W); True = observed. Filled-in samples are False.
        completeness: (B,) observed fraction of the signal's own domain, in [0, 1].
        kind: "contour", "curve" or "surface".
        samples_per_segment: (B, S) int64 samples per anchor segment when built with anchors,
            else None; pass it to the other shape to share the allocation.

    Example:
        >>> th = torch.linspace(0, 2 * torch.pi, 100)[:-1]
        >>> pts = torch.stack([30 * th.cos(), 20 * th.sin()], -1)[None]
        >>> s = ShapeSignal.contour(pts, 64)
        >>> s.values.shape, s.mask.shape, s.closed
        (torch.Size([1, 2, 64]), torch.Size([1, 64]), True)
    """

    values: Tensor
    mask: Tensor
    completeness: Tensor
    kind: Kind
    samples_per_segment: Tensor | None = None

    # ------------------------------------------------------------------ properties
    @property
    def closed(self) -> bool:
        """True for closed contours."""
        return self.kind == "contour"

    @property
    def points(self) -> Tensor:
        """Samples channel-last: (B, N, C) or (B, H, W, 3)."""
        return self.values.movedim(1, -1)

    @property
    def batch_size(self) -> int:
        return self.values.shape[0]

    def to(self, *args, **kwargs) -> ShapeSignal:
        """Move/cast the tensors (the mask keeps dtype bool, counts int64)."""
        spg = self.samples_per_segment
        dev = torch.empty(0).to(*args, **kwargs).device
        return ShapeSignal(self.values.to(*args, **kwargs), self.mask.to(dev),
                           self.completeness.to(*args, **kwargs), self.kind,
                           None if spg is None else spg.to(dev))

    def completeness_relative_to(self, target: ShapeSignal) -> Tensor:
        """eta relative to the target's domain: sum_k w*_k m_k / sum_k w*_k, (B,).

        ``w*_k`` is the target's length (area) element at sample k (from its samples, filled
        ones included) and ``m_k`` this signal's mask; samples must correspond (same N or
        grid, same anchor allocation).
        """
        if not isinstance(target, ShapeSignal):
            raise ShapeError(f"target: expected a ShapeSignal, got {type(target).__name__}")
        if target.kind != self.kind or target.values.shape[2:] != self.values.shape[2:]:
            raise ShapeError(f"target: expected a {self.kind} with samples "
                             f"{tuple(self.values.shape[2:])}, got a {target.kind} with "
                             f"{tuple(target.values.shape[2:])}")
        if target.batch_size not in (1, self.batch_size):
            raise ShapeError(f"target: expected batch size 1 or {self.batch_size}, "
                             f"got {target.batch_size}")
        dtype, device, kind = self.values.dtype, self.values.device, self.kind

        def weights() -> Tensor:
            tv = target.values.to(dtype)
            w = _area_weights(tv) if kind == "surface" else _length_weights(tv, kind == "contour")
            return w.to(device)

        # (a target's weights are the same every control step)
        w = _derived(("length_weights", kind, dtype, device), (target.values,), weights)
        num = (w * self.mask.to(w.dtype)).flatten(1).sum(1)
        den = w.flatten(1).sum(1).expand(num.shape)
        fallback = self.mask.to(w.dtype).flatten(1).mean(1)
        return torch.where(den > 0, num / torch.where(den > 0, den, 1.0), fallback)

    def relative_to(self, target: ShapeSignal) -> ShapeSignal:
        """A copy whose completeness is :meth:`completeness_relative_to` the target."""
        return dataclasses.replace(self, completeness=self.completeness_relative_to(target))

    # ------------------------------------------------------------------ constructors
    @classmethod
    def _polyline(cls, points, n_samples, mask, anchors, samples_per_segment, *, closed):
        name = "points"
        points, sizes = _as_points(points, name, ["B", "P", 2] if closed else ["B", "P", "2|3"])
        B, P = sizes["B"], sizes["P"]
        kind = "contour" if closed else "curve"
        minimum = 4 if closed else 2
        if P < minimum:
            raise ShapeError(f"{name}: expected at least {minimum} points for a {kind}, "
                             f"got {P} in shape {tuple(points.shape)}")
        n_samples = _check_n_samples(n_samples)
        diff = None
        # (B,) the scenes that close themselves by repeating their first point; that point is
        # dropped only if every batch element repeats it (a NaN never compares equal, so
        # every non-finite point stays in)
        repeats = (points[:, -1] == points[:, 0]).all(-1) if closed else None
        dup = closed and P > 4 and bool(repeats.all())
        try:
            if closed and not points.requires_grad:
                used = points[:, :-1] if dup else points
                # the segment vectors (reused for the arc lengths) and one (B, 2, 2) product:
                # M = [[sum x dx, sum x dy], [sum y dx, sum y dy]]; the shoelace area is
                # (M01 - M10) / 2 (x_i y_i+1 - x_i+1 y_i = x_i dy_i - y_i dx_i). A NaN or inf
                # point makes its term, so M, non-finite: the full finiteness scan runs only
                # then (or on overflow), as in _check_finite_cheap
                diff = _closed_diff(used)
                moments = used.mT @ diff
                if not math.isfinite(float(moments.sum())):
                    check_finite(points, name)
            else:
                _check_finite_cheap(points, name)
        except ShapeError as exc:
            _explain_hidden_nan(points, mask, name, exc)
            raise
        vis = check_mask(mask, (B, P), "mask")
        if vis is not None:
            vis = vis.to(points.device)
        anchors = _check_anchors(anchors, B, P, points.device)
        dev = points.device

        if closed:
            if dup:  # drop the duplicated end point
                points = points[:, :-1]
                P -= 1
                if vis is not None:
                    vis = vis[:, :-1]
                if anchors is not None:
                    anchors = torch.where(anchors == P, torch.zeros_like(anchors), anchors)
            elif vis is not None and P > 4:
                # some scenes repeat their first point and others do not, so the point stays:
                # those scenes' repeat takes the first point's mask, as when it is dropped (a
                # scene alone then gives the same signal as in the batch)
                vis = vis.clone()
                vis[:, -1] = torch.where(repeats, vis[:, 0], vis[:, -1])
            if diff is not None:
                area = 0.5 * (moments[:, 0, 1] - moments[:, 1, 0])
            else:
                x, y = points[..., 0], points[..., 1]
                nxt_pts = torch.roll(points, -1, 1)  # one roll of both coordinates
                area = 0.5 * (x * nxt_pts[..., 1] - nxt_pts[..., 0] * y).sum(1)
            if not bool((area != 0).all()):
                raise ShapeError(f"{name}: expected a contour enclosing a non-zero area, got a "
                                 "degenerate (zero-area) outline")
            rev = area < 0
            reverse = bool(rev.any())  # (else the identity permutation: nothing to do)
            ar = torch.arange(P, device=dev) if reverse or anchors is not None else None
            if reverse:
                perm = torch.where(rev.unsqueeze(1), torch.remainder(-ar, P).expand(B, P),
                                   ar.expand(B, P))
                points = torch.gather(points, 1, perm.unsqueeze(-1).expand(-1, -1, 2))
                diff = None  # (of the old order)
                if vis is not None:
                    vis = torch.gather(vis, 1, perm)
            if anchors is not None:  # new position of the original index i
                anchors = torch.where(rev.unsqueeze(1), torch.remainder(-anchors, P), anchors)
                # canonical start: the first anchor
                shift = anchors[:, :1]
                idx = torch.remainder(ar.expand(B, P) + shift, P)
                points = torch.gather(points, 1, idx.unsqueeze(-1).expand(-1, -1, 2))
                diff = None
                if vis is not None:
                    vis = torch.gather(vis, 1, idx)
                anchors = torch.remainder(anchors - shift, P)

        spg = samples_per_segment
        if spg is not None:
            if not isinstance(spg, Tensor):
                spg = torch.as_tensor(spg)
            if spg.is_floating_point() or spg.dtype == torch.bool:
                raise ShapeError(f"samples_per_segment: expected an integer tensor, got "
                                 f"{spg.dtype}")
            if anchors is None:
                raise ShapeError("samples_per_segment: expected anchors to be given too, "
                                 "got anchors=None")
            S = anchors.shape[1] + (0 if closed else 1)
            if spg.dim() == 1:
                spg = spg.expand(B, -1)
            check_shape(spg, ["B", S], "samples_per_segment", bind={"B": B})
            if bool((spg < 0).any()) or bool((spg.sum(1) != n_samples).any()):
                raise ShapeError(f"samples_per_segment: expected non-negative counts summing "
                                 f"to n_samples = {n_samples}, got sums "
                                 f"{spg.sum(1).tolist()}")
            spg = spg.to(device=dev, dtype=torch.long)

        values, seg_idx, seg_len, counts = resample_polyline(
            points, n_samples, closed=closed, anchors=anchors, samples_per_segment=spg,
            _diff=diff)
        total = seg_len.sum(1)
        t = total.detach()
        shortest, whole = torch.stack([t.min(), t.sum()]).tolist()  # (one host read)
        if not math.isfinite(whole):  # finite points: an overflow
            raise ShapeError(f"{name}: the arc length overflowed {points.dtype} (coordinates "
                             f"up to {float(points.detach().abs().max()):.3g}); rescale them")
        if not closed and not shortest > 0:  # (a contour's area is checked)
            bad = (total <= 0).nonzero().flatten().tolist()
            raise ShapeError(f"{name}: expected a curve of non-zero length, got all points "
                             f"equal in batch element(s) {bad}")

        if vis is None:
            smask = torch.ones(B, n_samples, dtype=torch.bool, device=dev)
            completeness = torch.ones(B, dtype=points.dtype, device=dev)
        else:
            nxt = torch.roll(vis, -1, 1) if closed else vis[:, 1:]
            seg_vis = (vis if closed else vis[:, :-1]) & nxt
            if not bool(vis.any(1).all()):
                bad = (~vis.any(1)).nonzero().flatten().tolist()
                raise ShapeError(f"mask: expected at least one visible point per batch "
                                 f"element, got none in batch element(s) {bad}")
            if not bool(seg_vis.any(1).all()):
                bad = (~seg_vis.any(1)).nonzero().flatten().tolist()
                raise ShapeError(f"mask: expected two consecutive visible points per batch "
                                 f"element, got none in batch element(s) {bad}")
            smask = torch.gather(seg_vis, 1, seg_idx)
            if not bool(smask.any(1).all()):
                bad = (~smask.any(1)).nonzero().flatten().tolist()
                raise ShapeError(f"mask: expected at least one observed sample, got none in "
                                 f"batch element(s) {bad} (n_samples too small for the "
                                 "visible segments)")
            total = seg_len.sum(1)
            completeness = (seg_len * seg_vis.to(seg_len.dtype)).sum(1) / total
            values = fill_missing_1d(values, smask, closed=closed)
        return cls(values.transpose(1, 2), smask, completeness, kind, counts)

    @classmethod
    def contour(cls, points, n_samples: int, mask=None, *, anchors=None,
                samples_per_segment=None) -> ShapeSignal:
        """Closed outline resampled by arc length to ``n_samples`` samples.

        Args:
            points: (B, P, 2) ordered outline (not closed or closed), P >= 4.
            n_samples: N, a power of two >= 4.
            mask: (B, P) per-point visibility, True = visible; None = all visible.
            anchors: (B, K) or (K,) int indices of tracked points (adaptive sampling).
            samples_per_segment: (B, K) or (K,) int samples per anchor segment (sum N).

        Returns:
            ShapeSignal with values (B, 2, N), mask (B, N), completeness (B,).

        Raises:
            ShapeError: wrong ranks, P < 4, N not a power of two, non-finite points, masks of
                the wrong shape or with no visible segment, bad anchors.

        Dense noisy outlines (a pixel chain) should be smoothed along the chain first
        (:func:`~torch_dwtbem.perception.contour_from_mask` ``smooth=2``): white noise on
        closely spaced points accumulates in the arc length, and the samples drift along the
        outline by several times the noise.
        """
        return cls._polyline(points, n_samples, mask, anchors, samples_per_segment,
                             closed=True)

    @classmethod
    def curve(cls, points, n_samples: int, mask=None, *, anchors=None,
              samples_per_segment=None) -> ShapeSignal:
        """Open curve (2D or 3D) resampled by arc length; both end points are samples.

        Args:
            points: (B, P, 2 | 3) ordered points, P >= 2.
            n_samples: N, a power of two >= 4.
            mask: (B, P) per-point visibility.
            anchors: (B, K) or (K,) int indices (K + 1 segments: start, anchors, end).
            samples_per_segment: (B, K + 1) or (K + 1,) int (sum N).

        Returns:
            ShapeSignal with values (B, C, N), mask (B, N), completeness (B,).
        """
        return cls._polyline(points, n_samples, mask, anchors, samples_per_segment,
                             closed=False)

    @classmethod
    def surface(cls, grid, mask=None) -> ShapeSignal:
        """Organised point cloud (a surface grid) with missing cells filled harmonically.

        Args:
            grid: (B, H, W, 3) points; entries of unobserved cells may be NaN/inf (ignored).
            mask: (B, H, W) validity, True = observed; None = every finite cell observed.

        Returns:
            ShapeSignal with values (B, 3, H, W), mask (B, H, W), completeness (B,) = observed
            fraction of the grid's cells (use :meth:`completeness_relative_to` for the
            target's area-weighted ratio).

        Raises:
            ShapeError: wrong shapes, H or W < 2, non-finite observed cells, empty masks.
        """
        grid = as_float_tensor(grid, "grid")
        sizes = check_shape(grid, ["B", "H", "W", 3], "grid")
        check_scenes(grid, "grid")
        B, H, W = sizes["B"], sizes["H"], sizes["W"]
        if H < 2 or W < 2:
            raise ShapeError(f"grid: expected H >= 2 and W >= 2, got {tuple(grid.shape)}")
        finite = torch.isfinite(grid).all(-1)
        m = check_mask(mask, (B, H, W), "mask")
        if m is None:
            m = finite
        else:
            m = m.to(grid.device)
            if not bool(finite[m].all()):
                raise ShapeError("grid: expected finite values at observed cells, got NaN or "
                                 "inf where mask is True")
        if not bool(m.flatten(1).any(1).all()):
            bad = (~m.flatten(1).any(1)).nonzero().flatten().tolist()
            raise ShapeError(f"mask: expected at least one observed cell per batch element, "
                             f"got none in batch element(s) {bad}")
        clean = torch.where(m.unsqueeze(-1), grid, torch.zeros_like(grid))
        values = fill_missing_grid(clean.permute(0, 3, 1, 2), m)
        # the hidden cells' true positions are unknown (the fill may compress them), so the
        # own-domain measure is the grid's: the observed cell fraction
        completeness = m.to(values.dtype).flatten(1).mean(1)
        return cls(values, m, completeness, "surface")

    @classmethod
    def surface_from_points(cls, points, *, grid_shape: tuple[int, int] = (32, 32), mask=None,
                            center=None, axes=None, extent=None) -> ShapeSignal:
        """Unorganised cloud binned onto a grid over its principal plane (PCA).

        Each cell holds the mean of the points that fall in it; empty cells are unobserved
        and filled as in :meth:`surface`. Frame **(design)**: ``center`` is the centroid,
        ``axes`` rows e1, e2 are the two principal directions (largest variance first), each
        signed so that its largest-magnitude component is positive, and e3 = e1 x e2. Rows of
        the grid (H) run along e2, columns (W) along e1, over the points' bounding box.
        Pass ``center``/``axes``/``extent`` (e.g. from the target) to bin two clouds alike.

        Args:
            points: (B, P, 3) or (P, 3).
            grid_shape: (H, W), each >= 2.
            mask: (B, P) or (P,) point validity (invalid points are ignored).
            center: (B, 3) or None.  axes: (B, 3, 3) rows e1, e2, e3, or None.
            extent: (B, 4) (u_min, u_max, v_min, v_max) or None.

        Returns:
            ShapeSignal (B, 3, H, W); values differentiable w.r.t. the points (bin
            assignment is not).
        """
        points = as_float_tensor(points, "points")
        if points.dim() == 2:
            points = points.unsqueeze(0)
            if mask is not None:
                mask = torch.as_tensor(mask).unsqueeze(0)
        sizes = check_shape(points, ["B", "P", 3], "points")
        check_scenes(points, "points")
        check_solver_dtype(points, "points")  # (the frame's eigh has no half kernels)
        B, P = sizes["B"], sizes["P"]
        if (not isinstance(grid_shape, tuple | list) or len(grid_shape) != 2
                or any(isinstance(g, bool) or not isinstance(g, int) or g < 2
                       for g in grid_shape)):
            raise ShapeError(f"grid_shape: expected (H, W) ints >= 2, got {grid_shape!r}")
        H, W = grid_shape
        valid = check_mask(mask, (B, P), "mask")
        valid = (torch.ones(B, P, dtype=torch.bool, device=points.device) if valid is None
                 else valid.to(points.device))
        if not bool(torch.isfinite(points[valid]).all()):
            raise ShapeError("points: expected finite values at valid points, got NaN or inf")
        if not bool((valid.sum(1) >= 3).all()):
            raise ShapeError(f"mask: expected at least 3 valid points per batch element, got "
                             f"{valid.sum(1).tolist()}")
        vw = valid.to(points.dtype).unsqueeze(-1)
        pts = torch.where(valid.unsqueeze(-1), points, torch.zeros_like(points))
        if center is None:
            center = (pts * vw).sum(1) / vw.sum(1)
        else:
            center = as_float_tensor(center, "center", like=points)
            check_shape(center, [B, 3], "center")
            check_finite(center, "center")
        rel = (pts - center.unsqueeze(1)) * vw
        if axes is None:
            cov = rel.detach().transpose(1, 2) @ rel.detach() / vw.sum(1, keepdim=True)
            _, vec = torch.linalg.eigh(cov)  # ascending eigenvalues
            e1, e2 = vec[..., 2], vec[..., 1]

            def sign(e):
                i = e.abs().argmax(-1, keepdim=True)
                return e * torch.sign(torch.gather(e, -1, i))

            e1, e2 = sign(e1), sign(e2)
            axes = torch.stack([e1, e2, torch.linalg.cross(e1, e2)], dim=1)
        else:
            axes = as_float_tensor(axes, "axes", like=points)
            check_shape(axes, [B, 3, 3], "axes")
            check_finite(axes, "axes")
        uv = (rel @ axes.transpose(1, 2))[..., :2].detach()
        inf = torch.tensor(float("inf"), dtype=points.dtype, device=points.device)
        if extent is None:
            umin = torch.where(valid, uv[..., 0], inf).min(1).values
            umax = torch.where(valid, uv[..., 0], -inf).max(1).values
            vmin = torch.where(valid, uv[..., 1], inf).min(1).values
            vmax = torch.where(valid, uv[..., 1], -inf).max(1).values
            extent = torch.stack([umin, umax, vmin, vmax], 1)
        else:
            extent = as_float_tensor(extent, "extent", like=points)
            check_shape(extent, [B, 4], "extent")
        span_u = (extent[:, 1] - extent[:, 0]).clamp(min=torch.finfo(points.dtype).tiny)
        span_v = (extent[:, 3] - extent[:, 2]).clamp(min=torch.finfo(points.dtype).tiny)
        ju = torch.floor((uv[..., 0] - extent[:, :1]) / span_u[:, None] * W).long()
        iv = torch.floor((uv[..., 1] - extent[:, 2:3]) / span_v[:, None] * H).long()
        inside = valid & (ju >= -1) & (ju <= W) & (iv >= -1) & (iv <= H)
        cell = iv.clamp(0, H - 1) * W + ju.clamp(0, W - 1)
        wts = inside.to(points.dtype)
        sums = torch.zeros(B, H * W, 3, dtype=points.dtype, device=points.device)
        sums = sums.scatter_add(1, cell.unsqueeze(-1).expand(-1, -1, 3), pts * wts[..., None])
        cnt = torch.zeros(B, H * W, dtype=points.dtype, device=points.device)
        cnt = cnt.scatter_add(1, cell, wts)
        m = cnt > 0
        grid = sums / cnt.clamp(min=1).unsqueeze(-1)
        return cls.surface(grid.view(B, H, W, 3), m.view(B, H, W))

    def __repr__(self) -> str:
        return (f"ShapeSignal(kind={self.kind!r}, values={tuple(self.values.shape)}, "
                f"dtype={self.values.dtype}, device={self.values.device}, "
                f"completeness={[round(float(c), 4) for c in self.completeness[:4]]})")
