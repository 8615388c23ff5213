"""Caches, validation and small reductions shared by the signal modules."""

from __future__ import annotations

import math
import operator
import weakref
from typing import Literal

import torch
from torch import Tensor

from .._checks import (
    ShapeError,
    as_float_tensor,
    check_finite,
    check_scenes,
    check_shape,
)

Kind = Literal["contour", "curve", "surface"]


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
