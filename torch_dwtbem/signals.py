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
"""

from __future__ import annotations

import dataclasses
import math
import operator
import weakref
from dataclasses import dataclass
from typing import Literal

import torch
from torch import Tensor

from ._checks import (
    ShapeError,
    as_float_tensor,
    check_finite,
    check_mask,
    check_scenes,
    check_shape,
    check_solver_dtype,
)

__all__ = ["ShapeSignal", "resample_polyline", "segment_allocation", "fill_missing_1d",
           "fill_missing_grid"]

Kind = Literal["contour", "curve", "surface"]


# ----------------------------------------------------------------------------- caches
_DERIVED: dict = {}


def _derived(tag, tensors: tuple, compute):
    """``compute()``, a function of ``tensors`` only, whose value often repeats across calls
    (a servo's fixed target), cached while they are the very same, unmodified tensors.

    The entry holds weak references to the tensors and their version counters (bumped by
    every in-place change), so a freed tensor, a new tensor at the same address, or an
    in-place update all recompute (writes that bypass the version counter, through
    ``.data`` or a NumPy array sharing the memory, are not seen: pass a new tensor then).
    Tensors that require grad (the result would carry a stale graph) and inference tensors
    (no version counter) are not cached. ``tag`` names the
    quantity (include every option of ``compute`` in it). Callers never write to results.
    """
    if any(x.requires_grad or x.is_inference() for x in tensors):
        return compute()
    entry = _DERIVED.get(tag)
    if entry is not None:
        refs, versions, value = entry
        if all(r() is x and x._version == v for r, x, v in zip(refs, tensors, versions,
                                                               strict=True)):
            return value
    value = compute()
    if len(_DERIVED) > 64:  # (a few tags in use; never grows without bound)
        _DERIVED.clear()
    _DERIVED[tag] = (tuple(weakref.ref(x) for x in tensors),
                     tuple(x._version for x in tensors), value)
    return value


# ----------------------------------------------------------------------------- validation
def _check_finite_cheap(x: Tensor, name: str) -> None:
    """:func:`check_finite` through one sum: a NaN or inf anywhere reaches the sum, so the
    full (several-pass) scan only runs when the sum is not finite (or overflowed). Meta
    tensors have no values to check."""
    if x.is_floating_point() and not x.is_meta and not math.isfinite(float(x.detach().sum())):
        check_finite(x, name)


def _sum_squares(x: Tensor, dim: int) -> Tensor:
    """``(x * x).sum(dim)`` for a small dim (2 or 3) as explicit products: a reduction over
    a dim of 2 costs a strided pass per element in torch (about 10x slower for big batches)."""
    parts = (x * x).unbind(dim)  # one contiguous square, then the (strided) adds
    out = parts[0]
    for p in parts[1:]:
        out = out + p
    return out


def _check_n_samples(n_samples, *, minimum: int = 4) -> int:
    # any integer (numpy's, a 0-d integer tensor) through __index__, as haar_dwt1d's levels
    try:
        if isinstance(n_samples, bool):
            raise TypeError
        n_samples = operator.index(n_samples)
    except TypeError:
        raise ShapeError(f"n_samples: expected an int power of two >= {minimum}, "
                         f"got {n_samples!r}") from None
    if n_samples < minimum or n_samples & (n_samples - 1):
        raise ShapeError(f"n_samples: expected a power of two >= {minimum}, got {n_samples}")
    if n_samples > _MAX_SAMPLES:  # (larger reached the allocator: out of memory)
        raise ShapeError(f"n_samples: expected at most 2**24 = {_MAX_SAMPLES}, got {n_samples}")
    return n_samples


_MAX_SAMPLES = 1 << 24


def _as_points(points, name: str, dims) -> Tensor:
    points = as_float_tensor(points, name)
    sizes = check_shape(points, dims, name)
    check_scenes(points, name)
    return points, sizes


def _check_anchors(anchors, B: int, P: int, device) -> Tensor | None:
    if anchors is None:
        return None
    if not isinstance(anchors, Tensor):
        anchors = torch.as_tensor(anchors)
    if anchors.is_floating_point() or anchors.dtype == torch.bool:
        raise ShapeError(f"anchors: expected an integer tensor, got {anchors.dtype}")
    if anchors.dim() == 1:
        anchors = anchors.expand(B, -1)
    sizes = check_shape(anchors, ["B", "K"], "anchors", bind={"B": B})
    if sizes["K"] < 1:
        raise ShapeError("anchors: expected (B, K) with K >= 1, got K = 0")
    if bool((anchors < 0).any()) or bool((anchors >= P).any()):
        raise ShapeError(f"anchors: expected indices in [0, {P - 1}], got values in "
                         f"[{int(anchors.min())}, {int(anchors.max())}]")
    return anchors.to(device=device, dtype=torch.long)


# ----------------------------------------------------------------------------- 1D kernels
def _closed_diff(points: Tensor) -> Tensor:
    """``roll(points, -1, 1) - points`` (B, P, C), the closing segment written in place: no
    (B, P + 1, C) copy of the points."""
    diff = torch.empty_like(points)
    torch.sub(points[:, 1:], points[:, :-1], out=diff[:, :-1])
    torch.sub(points[:, :1], points[:, -1:], out=diff[:, -1:])
    return diff


def _cumulative_length(points: Tensor, closed: bool, diff: Tensor | None = None
                       ) -> tuple[Tensor, Tensor]:
    """Segment lengths (B, S) and cumulative arc length (B, S + 1), s_0 = 0.

    ``diff``: closed, no autograd: the segment vectors from :func:`_closed_diff` (computed
    by the caller already; overwritten here)."""
    if closed and not points.requires_grad:
        diff = _closed_diff(points) if diff is None else diff
    else:
        ext = torch.cat([points, points[:, :1]], dim=1) if closed else points
        diff = ext[:, 1:] - ext[:, :-1]
    if diff.requires_grad:
        sq = _sum_squares(diff, -1)
        # sqrt has an infinite derivative at 0: guard zero-length segments (derivative 0)
        zero = sq <= 0
        seg = torch.where(zero, torch.zeros_like(sq), torch.sqrt(torch.where(zero, 1.0, sq)))
    else:
        # the same values (sqrt(0) = 0) computed in place in this function's temporaries:
        # fresh large buffers cost more than the arithmetic for big batches
        parts = diff.mul_(diff).unbind(-1)
        seg = parts[0] + parts[1]
        for part in parts[2:]:
            seg += part
        seg.sqrt_()
    if seg.requires_grad:
        cum = torch.cat([torch.zeros_like(seg[:, :1]), torch.cumsum(seg, dim=1)], dim=1)
    else:  # s_0 = 0, then the running sum written in place (no concatenation copy)
        cum = seg.new_empty(seg.shape[0], seg.shape[1] + 1)
        cum[:, 0] = 0
        torch.cumsum(seg, dim=1, out=cum[:, 1:])
    return seg, cum


_FRACTIONS: dict = {}


def _sample_fractions(N: int, closed: bool, dtype, device) -> Tensor:
    """``k / N`` for k = 0..N-1 (closed; open: positions ``k N / (N - 1)``, both end points
    samples), (N,); cached per size, dtype and device (a size-only constant, never written
    to)."""
    key = (N, closed, dtype, device)
    out = _FRACTIONS.get(key)
    if out is None:
        with torch.inference_mode(False):
            k = torch.arange(N, device=device, dtype=dtype)
            if not closed:
                k = k * (N / (N - 1))
            out = _FRACTIONS[key] = k / N
    return out


def _interp_at(points: Tensor, cum: Tensor, seg: Tensor, t: Tensor, closed: bool):
    """Points at arc length t (B, N); return values (B, N, C) and segment index (B, N)."""
    S = seg.shape[1]
    idx = torch.searchsorted(cum.contiguous(), t.contiguous(), right=True) - 1
    idx = idx.clamp(0, S - 1)
    s0 = torch.gather(cum, 1, idx)
    length = torch.gather(seg, 1, idx)
    positive = length > 0
    frac = torch.where(positive, (t - s0) / torch.where(positive, length, 1.0), 0.0)
    B, P, C = points.shape
    nxt = (idx + 1) % P if closed else (idx + 1).clamp(max=P - 1)
    # (view_as_complex needs the storage offset even and the data aligned to the complex
    # type: a numpy view one value into a buffer, e.g. after a count header, crashed the
    # process in the gather)
    if C == 2 and points.dtype in (torch.float32, torch.float64) and points.stride(-1) == 1 \
            and points.stride(-2) == 2 and points.storage_offset() % 2 == 0 \
            and points.data_ptr() % (2 * points.element_size()) == 0:
        # a 2D point as one complex number: one gather of 16 (8) bytes per sample (the same
        # values as the row gather below, faster)
        cv = torch.view_as_complex(points)
        a = torch.view_as_real(cv.gather(1, idx))
        b = torch.view_as_real(cv.gather(1, nxt))
        return a + frac.unsqueeze(-1) * (b - a), idx
    # rows of the flattened (B P, C) points: a row gather copies C contiguous values, where
    # a gather with an index expanded over C is a slow strided kernel
    flat = points.reshape(B * P, C)
    base = (torch.arange(B, device=idx.device) * P)[:, None]
    a = flat.index_select(0, (idx + base).flatten()).view(B, -1, C)
    b = flat.index_select(0, (nxt + base).flatten()).view(B, -1, C)
    return a + frac.unsqueeze(-1) * (b - a), idx


def _largest_remainder(weights: Tensor, total: int) -> Tensor:
    """Integer allocation (B, S) >= 1 summing to ``total``, proportional to weights (B, S)."""
    B, S = weights.shape
    w = weights.detach().clamp(min=0)
    wsum = w.sum(1, keepdim=True)
    w = torch.where(wsum > 0, w / torch.where(wsum > 0, wsum, 1.0), torch.full_like(w, 1.0 / S))
    free = total - S  # every segment gets one sample, the rest proportionally
    raw = w * free
    base = torch.floor(raw).long()
    rest = free - base.sum(1)
    order = torch.argsort(raw - base, dim=1, descending=True, stable=True)
    rank = torch.argsort(order, dim=1)
    base = base + (rank < rest.unsqueeze(1)).long()
    return base + 1


def _anchor_knots(cum: Tensor, anchors: Tensor | None, closed: bool):
    """Arc-length knots (B, S + 1) of the anchor segments, increasing."""
    B = cum.shape[0]
    L = cum[:, -1:]
    if anchors is None:
        return torch.cat([torch.zeros_like(L), L], dim=1)
    s_a = torch.gather(cum, 1, anchors)  # arc length of every anchor
    if closed:
        rel = torch.remainder(s_a - s_a[:, :1], L)
        rel, _ = torch.sort(rel, dim=1)
        return torch.cat([rel, L], dim=1) + s_a[:, :1]
    s_a, _ = torch.sort(s_a, dim=1)
    zero = torch.zeros(B, 1, dtype=cum.dtype, device=cum.device)
    return torch.cat([zero, s_a, L], dim=1)


def segment_allocation(points, n_samples: int, anchors, *, closed: bool) -> Tensor:
    """Samples per anchor segment, proportional to the segments' arc lengths.

    Use it on the *target* shape and pass the result as ``samples_per_segment`` to both the
    target and the current :class:`ShapeSignal` so that sample k is the same material point.

    Args:
        points: (B, P, C) polyline (contours: already positively oriented, as ShapeSignal
            orders them; orientation does not change segment lengths, only their order).
        n_samples: N, a power of two.
        anchors: (B, K) int indices into the points.
        closed: contour (K segments) or open curve (K + 1 segments).

    Returns:
        (B, S) int64 counts, each >= 1, summing to N.
    """
    points = as_float_tensor(points, "points")
    check_shape(points, ["B", "P", "2|3"], "points")
    check_scenes(points, "points")
    n_samples = _check_n_samples(n_samples)
    anchors = _check_anchors(anchors, points.shape[0], points.shape[1], points.device)
    seg, cum = _cumulative_length(points, closed)
    knots = _anchor_knots(cum, anchors, closed)
    return _largest_remainder(knots[:, 1:] - knots[:, :-1], n_samples)


def resample_polyline(points: Tensor, n_samples: int, *, closed: bool,
                      anchors: Tensor | None = None,
                      samples_per_segment: Tensor | None = None, _diff: Tensor | None = None):
    """Arc-length resampling of a batched polyline (no validation: internal kernel).

    Args:
        points: (B, P, C).
        n_samples: N.
        closed: periodic domain [0, L) or open [0, L].
        anchors: (B, K) long or None.
        samples_per_segment: (B, S) long summing to N, or None (proportional to lengths).

    Returns:
        values (B, N, C), segment index (B, N) of the input segment each sample lies in,
        segment lengths (B, S_in), the allocation (B, S) or None.

    (``_diff``: internal, see :func:`_cumulative_length`.)
    """
    B = points.shape[0]
    N = n_samples
    seg, cum = _cumulative_length(points, closed, _diff)
    if anchors is None and samples_per_segment is None:
        # one segment [0, L]: t = 0 + k / N * (L - 0), without the knot tensors
        L = cum[:, -1:]
        t = _sample_fractions(N, closed, points.dtype, points.device) * L
        t = torch.remainder(t, L) if closed else torch.minimum(t, L)
        values, idx = _interp_at(points, cum, seg, t, closed)
        return values, idx, seg, None
    knots = _anchor_knots(cum, anchors, closed)
    lengths = knots[:, 1:] - knots[:, :-1]
    S = lengths.shape[1]
    if samples_per_segment is None:
        counts = _largest_remainder(lengths, N) if anchors is not None else None
    else:
        counts = samples_per_segment
    k = torch.arange(N, device=points.device, dtype=points.dtype).expand(B, N)
    if not closed:
        k = k * (N / (N - 1))  # sample positions in [0, N]: both end points are samples
    if counts is None:
        t = knots[:, :1] + k / N * lengths
    else:
        c = counts.to(points.dtype)
        ck = torch.cat([torch.zeros_like(c[:, :1]), torch.cumsum(c, 1)], dim=1)
        j = (torch.searchsorted(ck.contiguous(), k.contiguous(), right=True) - 1).clamp(0, S - 1)
        cj = torch.gather(ck, 1, j)
        nj = torch.gather(c, 1, j).clamp(min=1)
        t = torch.gather(knots, 1, j) + (k - cj) / nj * torch.gather(lengths, 1, j)
    if closed:
        t = torch.remainder(t, cum[:, -1:])
    else:
        t = torch.minimum(t, cum[:, -1:])
    values, idx = _interp_at(points, cum, seg, t, closed)
    return values, idx, seg, counts


def _prev_next(mask: Tensor, closed: bool):
    """Index of the nearest observed sample at or before / after each sample (B, N)."""
    B, N = mask.shape
    ar = torch.arange(N, device=mask.device)
    if closed:
        m3 = mask.repeat(1, 3)
        ar3 = torch.arange(-N, 2 * N, device=mask.device).expand(B, -1)
    else:
        m3, ar3 = mask, ar.expand(B, -1)
    big = 4 * N
    prev = torch.cummax(torch.where(m3, ar3, torch.full_like(ar3, -big)), dim=1).values
    nxt = torch.where(m3, ar3, torch.full_like(ar3, big)).flip(1)
    nxt = torch.cummin(nxt, dim=1).values.flip(1)
    if closed:
        prev, nxt = prev[:, N:2 * N], nxt[:, N:2 * N]
    else:  # hold the end values constant outside the observed span
        prev = torch.where(prev < 0, nxt, prev)
        nxt = torch.where(nxt >= big, prev, nxt)
    return prev, nxt


def fill_missing_1d(values: Tensor, mask: Tensor, *, closed: bool) -> Tensor:
    """Linear interpolation (in sample index) over unobserved runs.

    Args:
        values: (B, N, C) samples.
        mask: (B, N) bool, True = observed; every row needs one True.
        closed: wrap around (contours) or hold the end values (open curves).

    Returns:
        (B, N, C): observed samples unchanged, unobserved ones interpolated.
    """
    B, N, C = values.shape
    prev, nxt = _prev_next(mask, closed)
    ar = torch.arange(N, device=values.device).expand(B, -1)
    span = (nxt - prev).to(values.dtype)
    w = torch.where(span > 0, (ar - prev).to(values.dtype) / span.clamp(min=1),
                    torch.zeros_like(span))
    g = lambda i: torch.gather(values, 1, torch.remainder(i, N).unsqueeze(-1).expand(-1, -1, C))  # noqa: E731
    filled = g(prev) + w.unsqueeze(-1) * (g(nxt) - g(prev))
    return torch.where(mask.unsqueeze(-1), values, filled)


# ----------------------------------------------------------------------------- 2D kernels
def _grid_laplacian(f: Tensor, deg: Tensor) -> Tensor:
    """Graph Laplacian (4-neighbourhood, free borders) of f (B, C, H, W)."""
    nb = torch.zeros_like(f)
    nb[..., 1:, :] += f[..., :-1, :]
    nb[..., :-1, :] += f[..., 1:, :]
    nb[..., :, 1:] += f[..., :, :-1]
    nb[..., :, :-1] += f[..., :, 1:]
    return deg * f - nb


def fill_missing_grid(values: Tensor, mask: Tensor, *, tol: float | None = None,
                      max_iter: int | None = None) -> Tensor:
    """Harmonic fill of unobserved grid cells (observed cells are Dirichlet data).

    Solves ``L_MM x_M = -L_MO x_O`` (graph Laplacian of the 4-neighbour grid) by batched
    conjugate gradients, differentiably. Holes of any size are well defined as long as
    every row has one observed cell; planar and bilinear fields are reproduced exactly.

    Args:
        values: (B, C, H, W); unobserved entries are ignored (may be anything finite).
        mask: (B, H, W) bool, True = observed.
        tol: relative residual tolerance (default: 1e-10 float64, 1e-6 float32).
        max_iter: default 4 (H + W) + 50.

    Returns:
        (B, C, H, W) with unobserved cells filled.
    """
    B, C, H, W = values.shape
    m = mask.unsqueeze(1).to(values.dtype)
    miss = 1.0 - m
    if not bool((miss > 0).any()):
        return values
    ones = torch.ones(1, 1, H, W, dtype=values.dtype, device=values.device)
    deg = torch.zeros_like(ones)
    deg[..., 1:, :] += 1
    deg[..., :-1, :] += 1
    deg[..., :, 1:] += 1
    deg[..., :, :-1] += 1
    known = values * m
    b = -_grid_laplacian(known, deg) * miss
    # initial guess: the mean of the observed cells
    mean = known.sum((-2, -1), keepdim=True) / m.sum((-2, -1), keepdim=True).clamp(min=1)
    x = mean * miss

    def A(v):
        return _grid_laplacian(v * miss, deg) * miss

    if tol is None:
        tol = 1e-10 if values.dtype == torch.float64 else 1e-6
    if max_iter is None:
        max_iter = 4 * (H + W) + 50
    r = b - A(x)
    p = r
    rs = (r * r).sum((-2, -1), keepdim=True)
    bnorm = (b * b).sum((-2, -1), keepdim=True).clamp(min=torch.finfo(values.dtype).tiny)
    for _ in range(max_iter):
        if bool((rs <= tol * tol * bnorm).all()):
            break
        Ap = A(p)
        pAp = (p * Ap).sum((-2, -1), keepdim=True)
        done = rs <= tol * tol * bnorm
        alpha = torch.where(done, torch.zeros_like(rs), rs / torch.where(pAp > 0, pAp, 1.0))
        x = x + alpha * p
        r = r - alpha * Ap
        rs_new = (r * r).sum((-2, -1), keepdim=True)
        beta = torch.where(done, torch.zeros_like(rs), rs_new / torch.where(rs > 0, rs, 1.0))
        p = r + beta * p
        rs = rs_new
    return known + x * miss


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


# ----------------------------------------------------------------------------- ShapeSignal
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

