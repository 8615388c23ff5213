"""The transform record and small helpers shared by the alignment modules (weights,
rotations, correlations, index tensors)."""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
from torch import Tensor

from .._checks import ShapeError, check_finite, check_number, check_solver_dtype


class Transform(NamedTuple):
    """A similarity transform mapping current onto target (see the module docstring).

    Attributes:
        rotation: (B, d, d) proper rotation.
        translation: (B, d).
        scale: (B,) (1 where scale is not estimated).
        shift: (B,) fractional cyclic shift in samples (0 for open curves and surfaces).
        angle: (B,) rotation angle in radians for d = 2, in (-pi, pi]; 0 for d = 3.
        residual: (B,) weighted RMS of ``target - (scale R current[n + shift] + translation)``.
        correlation: (B,) similarity in [0, 1]: |complex NCC| at the optimum for contours,
            the weighted NCC of the transformed current against the target otherwise.
    """

    rotation: Tensor
    translation: Tensor
    scale: Tensor
    shift: Tensor
    angle: Tensor
    residual: Tensor
    correlation: Tensor


def _weights(weights, like: Tensor, shape: tuple[int, ...], name: str) -> Tensor:
    """Validate weights of ``shape`` (None -> ones) and return them as ``like``'s dtype."""
    if weights is None:
        return torch.ones(shape, dtype=like.dtype, device=like.device)
    if not isinstance(weights, Tensor):
        weights = torch.as_tensor(weights)
    if tuple(weights.shape) != tuple(shape):
        raise ShapeError(f"{name}: expected {tuple(shape)}, got {tuple(weights.shape)}")
    w = weights.to(device=like.device, dtype=like.dtype)
    check_finite(w, name)
    if not w.is_meta and bool((w < 0).any()):
        raise ShapeError(f"{name}: expected non-negative weights, got negative values")
    return w


def _require_mass(w: Tensor, name: str, minimum: float = 0.0) -> None:
    """Raise if some scene's weights (B, ...) sum to <= minimum (all masked); meta tensors
    have no values to check."""
    if w.is_meta:
        return
    mass = w.reshape(w.shape[0], -1).sum(-1)
    bad = mass <= minimum
    if bool(bad.any()):
        idx = torch.nonzero(bad).flatten().tolist()
        raise ShapeError(
            f"{name}: expected some observed (non-zero weight) samples in every scene, "
            f"got all masked (or fewer than needed) in scene(s) {idx}"
        )


def _rot2(angle: Tensor) -> Tensor:
    c, s = torch.cos(angle), torch.sin(angle)
    return torch.stack([torch.stack([c, -s], -1), torch.stack([s, c], -1)], -2)


def _block_mean(x: Tensor, factor: int) -> Tensor:
    """(..., N) -> (..., N / factor) block means (the Haar approximation nodes)."""
    if factor == 1:
        return x
    return x.reshape(*x.shape[:-1], x.shape[-1] // factor, factor).mean(-1)


def _corr(u: Tensor, v: Tensor) -> Tensor:
    """Cyclic correlation over the last dim: C[k] = sum_n conj(u[n]) v[n + k]."""
    return torch.fft.ifft(torch.fft.fft(u).conj() * torch.fft.fft(v))


_OMEGA_CACHE: dict = {}
_ARANGE_CACHE: dict = {}


def _omega(n: int, dtype: torch.dtype, device: torch.device) -> Tensor:
    """The rfft bin frequencies ``2 pi f / n`` (F,) (cached per size, dtype and device; a
    size-only constant, never written to)."""
    key = (n, dtype, device)
    omega = _OMEGA_CACHE.get(key)
    if omega is None:
        with torch.inference_mode(False):  # a normal tensor, usable by autograd later
            f = torch.arange(n // 2 + 1, device=device, dtype=dtype)
            omega = _OMEGA_CACHE[key] = (2.0 * math.pi / n) * f
    return omega


def _arange(n: int, device: torch.device) -> Tensor:
    """``torch.arange(n)`` (int64), cached per size and device (never written to)."""
    key = (n, device)
    ar = _ARANGE_CACHE.get(key)
    if ar is None:
        with torch.inference_mode(False):
            ar = _ARANGE_CACHE[key] = torch.arange(n, device=device)
    return ar


def _levels_for(n: int, levels: int, min_size: int = 8) -> int:
    """Largest j <= levels with n divisible by 2**j and n / 2**j >= min_size."""
    j = 0
    while j < levels and n % (2 ** (j + 1)) == 0 and n // 2 ** (j + 1) >= min_size:
        j += 1
    return j


_NEIGHBOURS: dict = {}


def _neighbours(device: torch.device) -> Tensor:
    """The offsets [[-1, 0, 1]] (int64) on ``device`` (cached, never written to)."""
    t = _NEIGHBOURS.get(device)
    if t is None:
        with torch.inference_mode(False):
            t = _NEIGHBOURS[device] = torch.tensor([[-1, 0, 1]], device=device)
    return t


def _last_sum(x: Tensor) -> Tensor:
    """(..., d) -> (...): ``x.sum(-1)`` over a small last dim, written out (same values)."""
    out = x[..., 0]
    for c in range(1, x.shape[-1]):
        out = out + x[..., c]
    return out


def _channel_sum(x: Tensor) -> Tensor:
    """(B, C, N) -> (B, N): the sum over a small channel dim written out (the same values
    as ``x.sum(1)``, whose strided reduction over 2 or 3 entries is slow)."""
    out = x[:, 0]
    for c in range(1, x.shape[1]):
        out = out + x[:, c]
    return out


def _check_search_options(levels, min_overlap) -> None:
    check_number(levels, "levels", "an int >= 0 (0: a search over every shift)", lambda v: v >= 0,
                 integer=True)
    check_number(min_overlap, "min_overlap", "a fraction in [0, 1]", lambda v: 0 <= v <= 1)


def _check_pair(current: Tensor, target: Tensor) -> None:
    """Current and target point sets: solver dtypes (float32 / float64), one dtype, finite."""
    check_solver_dtype(current, "current")
    if current.dtype != target.dtype:
        raise ShapeError(
            f"target: expected floating tensors of one dtype, got {current.dtype} and {target.dtype}"
        )
    check_finite(current, "current")
    check_finite(target, "target")
