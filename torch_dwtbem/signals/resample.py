"""Arc-length resampling of polylines (1D kernels): cumulative length, interpolation at
arc-length positions, anchor segments and their sample allocation."""

from __future__ import annotations

import torch
from torch import Tensor

from .._checks import (
    as_float_tensor,
    check_scenes,
    check_shape,
)
from ._common import _check_anchors, _check_n_samples, _sum_squares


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
