"""Haar discrete wavelet transforms (1D and 2D) over batched tensors, and mask propagation.

Values and list order equal PyWavelets' ``pywt.wavedec(x, "haar", level=J)`` and
``pywt.wavedec2(x, "haar", level=J)`` for lengths divisible by ``2**J`` (for Haar every
PyWavelets boundary mode agrees there). One level (method.md, section 2)::

    a[k] = (x[2k] + x[2k+1]) / sqrt(2)        d[k] = (x[2k] - x[2k+1]) / sqrt(2)

Three numerically equivalent paths compute it (option ``path``):

- ``"conv"``: one strided ``conv1d`` / ``conv2d`` per level with the filters
  ``lo = [1, 1] / sqrt 2`` and ``hi = [1, -1] / sqrt 2`` (a convolution layer is a
  correlation, so ``hi`` is PyWavelets' ``dec_hi = [-1, 1] / sqrt 2`` reversed); the
  modules keep these filters as buffers. Fast on GPUs.
- ``"slice"``: even/odd slicing, a few element-wise ops per level. On CPU a tiny strided
  oneDNN convolution costs milliseconds per call, slicing microseconds.
- ``"matrix"`` (1D only): one matrix product with the cached orthogonal ``(N, N)`` Haar
  analysis matrix. The cheapest for small CPU inputs, where per-op dispatch overhead
  dominates (single-signal latency).

``"auto"`` picks ``"conv"`` off the CPU; on CPU ``"matrix"`` for small 1D inputs and
``"slice"`` otherwise. All leading dimensions are batch dimensions.
"""

from __future__ import annotations

import math
import operator
from typing import Literal, NamedTuple

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ._checks import ShapeError, as_float_tensor, check_finite, check_power_of_two_divisible

__all__ = [
    "Detail2d",
    "haar_dwt1d",
    "haar_idwt1d",
    "haar_dwt2d",
    "haar_idwt2d",
    "HaarDWT1d",
    "HaarIDWT1d",
    "HaarDWT2d",
    "HaarIDWT2d",
    "propagate_mask1d",
    "propagate_mask2d",
]

Path = Literal["auto", "conv", "slice", "matrix"]
_PATHS = ("auto", "conv", "slice", "matrix")
_S = math.sqrt(0.5)
# "auto" on CPU uses the matrix path while numel * N stays below this (about 1M multiply-adds,
# tens of microseconds); above it the O(N) slicing path wins (measured on a 2-core CPU).
_MATRIX_MAX_WORK = 1 << 20
_MATRIX_MAX_N = 1024


class Detail2d(NamedTuple):
    """The three detail bands of one 2D level, in PyWavelets' order ``(cH, cV, cD)``.

    ``horizontal`` is high-pass along the rows axis (-2) and low-pass along the columns
    axis (-1), ``vertical`` the opposite, ``diagonal`` high-pass along both.
    """

    horizontal: Tensor
    vertical: Tensor
    diagonal: Tensor


# ---------------------------------------------------------------- filters and caches


def haar_filters1d(dtype: torch.dtype | None = None, device=None) -> Tensor:
    """The Haar analysis filters as a conv1d weight: (2, 1, 2), rows ``[lo, hi]``."""
    return torch.tensor([[[_S, _S]], [[_S, -_S]]], dtype=dtype, device=device)


def haar_filters2d(dtype: torch.dtype | None = None, device=None) -> Tensor:
    """The separable 2D Haar filters as a conv2d weight: (4, 1, 2, 2), order ``A, H, V, D``.

    ``weight[k, 0, i, j] = f_rows[i] * f_cols[j]`` with (rows, cols) filters (lo, lo), (hi, lo),
    (lo, hi), (hi, hi).
    """
    lo = torch.tensor([_S, _S], dtype=torch.float64)
    hi = torch.tensor([_S, -_S], dtype=torch.float64)
    w = torch.stack([torch.outer(lo, lo), torch.outer(hi, lo), torch.outer(lo, hi),
                     torch.outer(hi, hi)])
    return w.unsqueeze(1).to(dtype=dtype or torch.get_default_dtype(), device=device)


_FILTER_CACHE: dict = {}
_MATRIX_CACHE: dict = {}


def _cached_filters(kind: int, dtype: torch.dtype, device: torch.device) -> Tensor:
    key = (kind, dtype, device)
    w = _FILTER_CACHE.get(key)
    if w is None:
        # a normal tensor even when first built under inference_mode (autograd may save it)
        with torch.inference_mode(False):
            w = (haar_filters1d if kind == 1 else haar_filters2d)(dtype, device)
        _FILTER_CACHE[key] = w
    return w


def _pick_weight(weight: Tensor | None, kind: int, x: Tensor) -> Tensor:
    # A module's buffer is used when it matches the input; otherwise exact filters in the
    # input's dtype (casting a float32 buffer up to float64 would lose precision).
    if weight is not None and weight.dtype == x.dtype and weight.device == x.device:
        return weight
    return _cached_filters(kind, x.dtype, x.device)


def _analysis_matrix(n: int, levels: int, dtype: torch.dtype, device: torch.device) -> Tensor:
    """Orthogonal (n, n) matrix M with ``cat(wavedec(x)) = x @ M`` (cached)."""
    key = (n, levels, dtype, device)
    m = _MATRIX_CACHE.get(key)
    if m is None:
        # a normal tensor even when first built under inference_mode (autograd may save it)
        with torch.inference_mode(False):
            eye = torch.eye(n, dtype=torch.float64)
            m = torch.cat(_dwt1d_slice(eye, levels), dim=-1).to(dtype=dtype, device=device)
        _MATRIX_CACHE[key] = m
    return m


# ---------------------------------------------------------------- validation helpers


def _as_input(x, name: str) -> Tensor:
    if not isinstance(x, Tensor):
        x = as_float_tensor(x, name)
    elif not x.is_floating_point():
        if x.is_complex():
            raise ShapeError(f"{name}: expected a real floating tensor, got {x.dtype}")
        x = x.to(torch.float64)
    return x


def _as_levels(levels) -> int:
    if isinstance(levels, bool) or not hasattr(levels, "__index__"):
        raise ShapeError(f"levels: expected an int >= 1, got {levels!r}")
    return operator.index(levels)


def _check_path(path: str, allowed=_PATHS) -> None:
    if path not in allowed:
        raise ShapeError(f"path: expected one of {allowed}, got {path!r}")


def _bands(out: list) -> list[Tensor]:
    return [out[0]] + [b for level in out[1:]
                       for b in (level if isinstance(level, (tuple, list)) else (level,))]


def _check_output_finite(x: Tensor, out: list, name: str, rescaled=None) -> list:
    """Cheap finiteness check of a transform ``out`` ([cA_J, details...], 2D details as
    tuples) of ``x``, returned: a NaN or inf anywhere in x reaches every band's sum, so only
    a band whose sum is not finite (or overflowed) makes x itself be scanned; a finite x whose
    coefficients are not finite overflowed (values near the dtype's largest: a sum or a
    difference of two of them) and is refused too, where inf used to come back.
    ``rescaled``: a callable recomputing ``out`` with every level scaled, tried first when
    a finite x overflowed (the 1D slicing path's unscaled sums reach 2^J |x|, the
    coefficients only 2^(J/2) |x|)."""
    if x.is_meta:  # (no values to check)
        return out
    # one host read for all bands (a NaN or inf in any reaches the total)
    if math.isfinite(float(torch.stack([b.detach().sum() for b in _bands(out)]).sum())):
        return out
    check_finite(x, name)
    if rescaled is not None:
        out = rescaled()
    for b in _bands(out):
        _refuse_overflow(b, name)
    return out


def _refuse_overflow(out: Tensor, name: str) -> None:
    """Raise if ``out``, computed from finite values, holds inf or NaN: the transform
    overflowed (values near the dtype's largest: a sum or a difference of two of them)."""
    if out.is_floating_point() and not bool(torch.isfinite(out).all()):
        wider = "" if out.dtype == torch.float64 else " or use float64"
        raise ShapeError(f"{name}: the Haar transform overflowed {out.dtype} (values near "
                         f"{torch.finfo(out.dtype).max:.3g}); scale the input down{wider}")


def _resolve_path(path: str, device: torch.device, work: int, n: int, dim: int,
                  empty: bool = False, follow_autocast: bool = True) -> str:
    if empty:  # no values: the slicing path gives the empty outputs (conv cannot reshape them)
        return "slice"
    if path != "auto":
        return path
    if device.type != "cpu":
        return "conv"
    if dim == 1 and n <= _MATRIX_MAX_N and work <= _MATRIX_MAX_WORK:
        return "matrix"
    # under autocast the slicing path (elementwise ops) kept the input's dtype where conv and
    # matmul cast: the output dtype changed with the input's size. "auto" follows autocast
    if follow_autocast and torch.is_autocast_enabled(device.type):
        return "conv"
    return "slice"


# ---------------------------------------------------------------- 1D kernels (no checks)


def _dwt1d_slice(x: Tensor, levels: int) -> list[Tensor]:
    # Unscaled block sums/differences, scaled once per output: fewer ops, and the in-place
    # scaling of fresh temporaries avoids large allocations (about 5x faster for big batches).
    details = []
    a = x
    for j in range(1, levels + 1):
        v = a.unflatten(-1, (-1, 2))
        even, odd = v[..., 0], v[..., 1]
        details.append((even - odd).mul_(2.0 ** (-j / 2)))
        a = even + odd
    details.append(a.mul_(2.0 ** (-levels / 2)))
    return details[::-1]


def _dwt1d_slice_scaled(x: Tensor, levels: int) -> list[Tensor]:
    # every level scaled by 1/sqrt(2): no intermediate exceeds the coefficients (used only
    # where the unscaled sums overflowed: its last bits differ from _dwt1d_slice's)
    details = []
    a = x
    for _ in range(levels):
        v = a.unflatten(-1, (-1, 2))
        even, odd = v[..., 0] * _S, v[..., 1] * _S
        details.append(even - odd)
        a = even + odd
    details.append(a)
    return details[::-1]


def _dwt1d_conv(x: Tensor, levels: int, weight: Tensor) -> list[Tensor]:
    lead, n = x.shape[:-1], x.shape[-1]
    a = x.reshape(-1, 1, n)
    details = []
    for _ in range(levels):
        y = F.conv1d(a, weight, stride=2)  # (M, 2, n/2): lo, hi
        details.append(y[:, 1].reshape(*lead, -1))
        a = y[:, 0:1]
    details.append(a.reshape(*lead, -1))
    return details[::-1]


def _dwt1d_matrix(x: Tensor, levels: int) -> list[Tensor]:
    n = x.shape[-1]
    y = x @ _analysis_matrix(n, levels, x.dtype, x.device)
    sizes = [n >> levels] + [n >> j for j in range(levels, 0, -1)]
    return list(y.split(sizes, dim=-1))


def _idwt1d_slice(coeffs) -> Tensor:
    a = coeffs[0]
    for d in coeffs[1:]:
        a = torch.stack((a + d, a - d), dim=-1).flatten(-2).mul_(_S)
    return a


def _idwt1d_conv(coeffs, weight: Tensor) -> Tensor:
    lead = coeffs[0].shape[:-1]
    a = coeffs[0].reshape(-1, 1, coeffs[0].shape[-1])
    for d in coeffs[1:]:
        y = torch.cat((a, d.reshape(-1, 1, d.shape[-1])), dim=1)
        a = F.conv_transpose1d(y, weight, stride=2)
    return a.reshape(*lead, -1)


def _idwt1d_matrix(coeffs) -> Tensor:
    c = torch.cat(list(coeffs), dim=-1)
    n = c.shape[-1]
    return c @ _analysis_matrix(n, len(coeffs) - 1, c.dtype, c.device).mT


# ---------------------------------------------------------------- 2D kernels (no checks)


def _dwt2d_slice(x: Tensor, levels: int) -> list:
    # As in 1D: unscaled sums/differences (each 2D level scales by exactly 1/2).
    out = []
    a = x
    for _ in range(levels):
        top, bottom = a[..., 0::2, :], a[..., 1::2, :]
        s, t = top + bottom, top - bottom  # lo / hi along rows, unscaled
        se, so, te, to = s[..., 0::2], s[..., 1::2], t[..., 0::2], t[..., 1::2]
        out.append(Detail2d((te + to).mul_(0.5), (se - so).mul_(0.5), (te - to).mul_(0.5)))
        a = (se + so).mul_(0.5)
    out.append(a)
    return out[::-1]


def _dwt2d_conv(x: Tensor, levels: int, weight: Tensor) -> list:
    lead, (h, w) = x.shape[:-2], x.shape[-2:]
    a = x.reshape(-1, 1, h, w)
    out = []
    for _ in range(levels):
        y = F.conv2d(a, weight, stride=2)  # (M, 4, h/2, w/2): A, H, V, D
        hh, ww = y.shape[-2:]
        out.append(Detail2d(*(y[:, k].reshape(*lead, hh, ww) for k in (1, 2, 3))))
        a = y[:, 0:1]
    out.append(a.reshape(*lead, *a.shape[-2:]))
    return out[::-1]


def _idwt2d_slice(coeffs) -> Tensor:
    a = coeffs[0]
    for ch, cv, cd in coeffs[1:]:
        # rows-lowpass (s) and rows-highpass (t) bands with their columns merged, unscaled
        s = torch.stack((a + cv, a - cv), dim=-1).flatten(-2)
        t = torch.stack((ch + cd, ch - cd), dim=-1).flatten(-2)
        a = torch.stack((s + t, s - t), dim=-2).flatten(-3, -2).mul_(0.5)
    return a


def _idwt2d_conv(coeffs, weight: Tensor) -> Tensor:
    a0 = coeffs[0]
    lead = a0.shape[:-2]
    a = a0.reshape(-1, 1, *a0.shape[-2:])
    for det in coeffs[1:]:
        hh, ww = det[0].shape[-2:]
        y = torch.cat([a] + [b.reshape(-1, 1, hh, ww) for b in det], dim=1)
        a = F.conv_transpose2d(y, weight, stride=2)
    return a.reshape(*lead, *a.shape[-2:])


# ---------------------------------------------------------------- public functions


def _dwt1d(x, levels, path: str, weight: Tensor | None, name: str = "x") -> list[Tensor]:
    x = _as_input(x, name)
    if x.ndim < 1:
        raise ShapeError(f"{name}: expected (..., N), got {tuple(x.shape)}")
    levels = _as_levels(levels)
    n = x.shape[-1]
    check_power_of_two_divisible(n, levels, name)
    _check_path(path)
    p = _resolve_path(path, x.device, x.numel() * n, n, 1, x.numel() == 0)
    rescaled = None
    if p == "slice":
        out = _dwt1d_slice(x, levels)
        rescaled = lambda: _dwt1d_slice_scaled(x, levels)  # noqa: E731
    elif p == "matrix":
        out = _dwt1d_matrix(x, levels)
    else:
        w = _pick_weight(weight, 1, x)
        out = _dwt1d_conv(x, levels, w)
    return _check_output_finite(x, out, name, rescaled)


def _dwt1d_unchecked(x: Tensor, levels: int) -> list[Tensor]:
    """:func:`_dwt1d` with path "auto" for a validated finite real (..., N) tensor and
    levels (internal hot paths: no checks, no finiteness scan)."""
    n = x.shape[-1]
    p = _resolve_path("auto", x.device, x.numel() * n, n, 1, x.numel() == 0,
                      follow_autocast=False)
    if p == "slice":
        return _dwt1d_slice(x, levels)
    if p == "matrix":
        return _dwt1d_matrix(x, levels)
    return _dwt1d_conv(x, levels, _pick_weight(None, 1, x))


def haar_dwt1d(x: Tensor, levels: int, *, path: Path = "auto") -> list[Tensor]:
    """Multi-level 1D Haar DWT along the last dimension, as ``pywt.wavedec(x, "haar")``.

    Args:
        x: (..., N) real signal; any leading dims are batch dims. Integer tensors and
            array-likes are converted to float64.
        levels: J >= 1 with ``N % 2**J == 0``.
        path: ``"auto"``, ``"conv"``, ``"slice"`` or ``"matrix"`` (see the module docstring);
            all give the same values.

    Returns:
        ``[cA_J, cD_J, cD_{J-1}, ..., cD_1]`` with ``cA_J, cD_J: (..., N / 2**J)`` and
        ``cD_j: (..., N / 2**j)``, on x's device and dtype.

    Raises:
        ShapeError: x is not a real tensor of rank >= 1, N is not divisible by 2**J,
            levels is not an int >= 1, x holds NaN/inf, or path is unknown.

    Example:
        >>> cA, cD2, cD1 = haar_dwt1d(torch.arange(8.0).expand(3, 2, 8), 2)
        >>> cA.shape, cD2.shape, cD1.shape
        (torch.Size([3, 2, 2]), torch.Size([3, 2, 2]), torch.Size([3, 2, 4]))
    """
    return _dwt1d(x, levels, path, None)


def _check_coeffs1d(coeffs) -> None:
    if not isinstance(coeffs, (list, tuple)) or len(coeffs) < 2:
        raise ShapeError(
            "coeffs: expected a list [cA_J, cD_J, ..., cD_1] of at least 2 tensors, got "
            f"{type(coeffs).__name__} of length {len(coeffs) if hasattr(coeffs, '__len__') else '?'}"
        )
    a = coeffs[0]
    if not isinstance(a, Tensor) or a.ndim < 1 or not a.is_floating_point():
        raise ShapeError(f"coeffs[0]: expected a floating tensor (..., n), got {_desc(a)}")
    lead, n = a.shape[:-1], a.shape[-1]
    details = coeffs[1:]
    if all(isinstance(d, Tensor) for d in details):
        _check_approximation(a, [[d.shape] for d in details], 1)
    for i, d in enumerate(details, start=1):
        if not isinstance(d, Tensor):
            raise ShapeError(f"coeffs[{i}]: expected a tensor, got {type(d).__name__}")
        if d.shape[:-1] != lead or d.shape[-1] != n:
            want = "(" + ", ".join(str(s) for s in (*lead, n)) + ")"
            raise ShapeError(f"coeffs[{i}]: expected {want}, got {tuple(d.shape)}")
        if d.dtype != a.dtype or d.device != a.device:
            raise ShapeError(
                f"coeffs[{i}]: expected dtype {a.dtype} on {a.device}, got {d.dtype} on {d.device}"
            )
        n *= 2


def _desc(v) -> str:
    if isinstance(v, Tensor):
        return f"{tuple(v.shape)} {v.dtype}"
    return type(v).__name__


def _idwt1d(coeffs, path: str, weight: Tensor | None) -> Tensor:
    _check_coeffs1d(coeffs)
    _check_path(path)
    a = coeffs[0]
    n = a.shape[-1] << (len(coeffs) - 1)
    p = _resolve_path(path, a.device, a.numel() * n << (len(coeffs) - 1), n, 1,
                      a.numel() == 0)
    if p == "slice":
        x = _idwt1d_slice(coeffs)
    elif p == "matrix":
        x = _idwt1d_matrix(coeffs)
    else:
        w = _pick_weight(weight, 1, a)
        x = _idwt1d_conv(coeffs, w)
    if not x.is_meta and not math.isfinite(float(x.detach().sum())):
        for i, c in enumerate(coeffs):
            check_finite(c, f"coeffs[{i}]")
        _refuse_overflow(x, "coeffs")
    return x


def haar_idwt1d(coeffs: list[Tensor], *, path: Path = "auto") -> Tensor:
    """Inverse of :func:`haar_dwt1d`, as ``pywt.waverec(coeffs, "haar")``.

    Args:
        coeffs: ``[cA_J, cD_J, ..., cD_1]``; ``cA_J, cD_J: (..., n)``, then each detail twice
            as long as the previous one, all with the same leading dims, dtype and device.
        path: as in :func:`haar_dwt1d`.

    Returns:
        x: (..., n * 2**J).

    Raises:
        ShapeError: fewer than 2 entries, mismatched lengths/leading dims/dtypes, NaN/inf.

    Example:
        >>> x = torch.randn(4, 16, dtype=torch.float64)
        >>> torch.allclose(haar_idwt1d(haar_dwt1d(x, 3)), x)
        True
    """
    return _idwt1d(coeffs, path, None)


def _dwt2d(x, levels, path: str, weight: Tensor | None, name: str = "x") -> list:
    x = _as_input(x, name)
    if x.ndim < 2:
        raise ShapeError(f"{name}: expected (..., H, W), got {tuple(x.shape)}")
    levels = _as_levels(levels)
    h, w = x.shape[-2:]
    check_power_of_two_divisible(h, levels, f"{name} (height)")
    check_power_of_two_divisible(w, levels, f"{name} (width)")
    _check_path(path, ("auto", "conv", "slice"))
    p = _resolve_path(path, x.device, 0, 0, 2, x.numel() == 0)
    if p == "slice":
        out = _dwt2d_slice(x, levels)
    else:
        wt = _pick_weight(weight, 2, x)
        out = _dwt2d_conv(x, levels, wt)
    _check_output_finite(x, out, name)
    return out


def haar_dwt2d(x: Tensor, levels: int, *, path: Literal["auto", "conv", "slice"] = "auto") -> list:
    """Multi-level 2D Haar DWT over the last two dims, as ``pywt.wavedec2(x, "haar")``.

    Args:
        x: (..., H, W) real signal; leading dims are batch dims.
        levels: J >= 1 with H and W divisible by 2**J.
        path: ``"auto"`` (slice on CPU, conv elsewhere), ``"conv"`` or ``"slice"``.

    Returns:
        ``[cA_J, Detail2d(cH_J, cV_J, cD_J), ..., Detail2d(cH_1, cV_1, cD_1)]``; level j
        bands are (..., H / 2**j, W / 2**j). ``Detail2d`` is a tuple, so
        ``cA, (cH, cV, cD), *rest = haar_dwt2d(x, J)`` works as with PyWavelets.

    Raises:
        ShapeError: rank < 2, H or W not divisible by 2**J, bad levels, NaN/inf, bad path.

    Example:
        >>> cA, (cH, cV, cD) = haar_dwt2d(torch.randn(2, 3, 8, 16), 1)
        >>> cA.shape, cD.shape
        (torch.Size([2, 3, 4, 8]), torch.Size([2, 3, 4, 8]))
    """
    return _dwt2d(x, levels, path, None)


def _check_coeffs2d(coeffs) -> None:
    if not isinstance(coeffs, (list, tuple)) or len(coeffs) < 2:
        raise ShapeError(
            "coeffs: expected a list [cA_J, (cH_J, cV_J, cD_J), ..., (cH_1, cV_1, cD_1)] of "
            f"length >= 2, got {type(coeffs).__name__}"
        )
    a = coeffs[0]
    if not isinstance(a, Tensor) or a.ndim < 2 or not a.is_floating_point():
        raise ShapeError(f"coeffs[0]: expected a floating tensor (..., h, w), got {_desc(a)}")
    lead, (h, w) = a.shape[:-2], a.shape[-2:]
    if all(isinstance(det, (tuple, list)) and len(det) == 3
           and all(isinstance(b, Tensor) for b in det) for det in coeffs[1:]):
        _check_approximation(a, [[b.shape for b in det] for det in coeffs[1:]], 2)
    for i, det in enumerate(coeffs[1:], start=1):
        if not isinstance(det, (tuple, list)) or len(det) != 3:
            raise ShapeError(f"coeffs[{i}]: expected a tuple (cH, cV, cD), got {_desc(det)}")
        want = (*lead, h, w)
        for band, b in zip("HVD", det, strict=True):
            if not isinstance(b, Tensor) or tuple(b.shape) != want:
                raise ShapeError(f"coeffs[{i}] (c{band}): expected {want}, got {_desc(b)}")
            if b.dtype != a.dtype or b.device != a.device:
                raise ShapeError(
                    f"coeffs[{i}] (c{band}): expected dtype {a.dtype} on {a.device}, "
                    f"got {b.dtype} on {b.device}"
                )
        h, w = 2 * h, 2 * w


def _check_approximation(a: Tensor, levels: list, dims: int) -> None:
    """cA_J blamed when it alone disagrees: at least two levels of details whose band shapes
    (``levels``: per level, its bands' shapes) agree among themselves, each level twice the
    previous size in the last ``dims`` dims, but not with cA_J."""
    if len(levels) < 2:
        return
    first = tuple(levels[0][0])
    if tuple(a.shape) == first:
        return
    for k, shapes in enumerate(levels):
        want = (*first[:-dims], *(size << k for size in first[-dims:]))
        if any(tuple(shape) != want for shape in shapes):
            return
    raise ShapeError(f"coeffs[0]: expected {first} (the shape of the level-J details, "
                     f"coeffs[1], and of the other levels' details), got {tuple(a.shape)}")


def _idwt2d(coeffs, path: str, weight: Tensor | None) -> Tensor:
    _check_coeffs2d(coeffs)
    _check_path(path, ("auto", "conv", "slice"))
    a = coeffs[0]
    p = _resolve_path(path, a.device, 0, 0, 2, a.numel() == 0)
    if p == "slice":
        x = _idwt2d_slice(coeffs)
    else:
        wt = _pick_weight(weight, 2, a)
        x = _idwt2d_conv(coeffs, wt)
    if not x.is_meta and not math.isfinite(float(x.detach().sum())):
        check_finite(a, "coeffs[0]")
        for i, det in enumerate(coeffs[1:], start=1):
            for b in det:
                check_finite(b, f"coeffs[{i}]")
        _refuse_overflow(x, "coeffs")
    return x


def haar_idwt2d(coeffs: list, *, path: Literal["auto", "conv", "slice"] = "auto") -> Tensor:
    """Inverse of :func:`haar_dwt2d`, as ``pywt.waverec2(coeffs, "haar")``.

    Args:
        coeffs: ``[cA_J, (cH_J, cV_J, cD_J), ..., (cH_1, cV_1, cD_1)]``; cA_J and the level-J
            bands (..., h, w), each finer level twice as large in both dims.
        path: as in :func:`haar_dwt2d`.

    Returns:
        x: (..., h * 2**J, w * 2**J).

    Raises:
        ShapeError: malformed list, mismatched band shapes/dtypes, NaN/inf.

    Example:
        >>> x = torch.randn(3, 8, 8, dtype=torch.float64)
        >>> torch.allclose(haar_idwt2d(haar_dwt2d(x, 3)), x)
        True
    """
    return _idwt2d(coeffs, path, None)


# ---------------------------------------------------------------- mask propagation


def _as_fraction(mask, name: str, dtype: torch.dtype | None) -> Tensor:
    if dtype is not None and (not isinstance(dtype, torch.dtype) or not dtype.is_floating_point):
        # (an integer dtype truncated the fractions to 0; a string failed as a device)
        raise ShapeError(f"dtype: expected a floating torch.dtype or None, got {dtype!r}")
    if not isinstance(mask, Tensor):
        mask = torch.as_tensor(mask)
    if mask.dtype == torch.bool:
        return mask.to(dtype or torch.get_default_dtype())
    if mask.is_complex():
        raise ShapeError(f"{name}: expected a bool or real tensor, got {mask.dtype}")
    m = mask.to(dtype) if dtype is not None else (
        mask if mask.is_floating_point() else mask.to(torch.get_default_dtype()))
    if not bool(((m >= 0) & (m <= 1)).all()):  # NaN fails both comparisons
        raise ShapeError(f"{name}: expected values in [0, 1], got min {float(m.min())}, "
                         f"max {float(m.max())}")
    return m


def propagate_mask1d(mask: Tensor, levels: int, *, dtype: torch.dtype | None = None) -> list:
    """Observed fraction of every Haar coefficient's support, in :func:`haar_dwt1d`'s layout.

    The approximation and the detail of level j both cover a block of ``2**j`` samples; their
    mask value is the mean of the sample mask over that block (method.md, section 2).

    Args:
        mask: (..., N) bool (True = observed) or float in [0, 1].
        levels: J >= 1 with ``N % 2**J == 0``.
        dtype: output dtype; default the mask's float dtype, or torch's default for bool/int.

    Returns:
        ``[f_J, f_J, f_{J-1}, ..., f_1]`` with ``f_j: (..., N / 2**j)`` in [0, 1]
        (the first two entries are the same tensor).

    Raises:
        ShapeError: rank 0, bad levels, N not divisible, values outside [0, 1].

    Example:
        >>> propagate_mask1d(torch.tensor([1, 1, 1, 0], dtype=torch.bool), 1)[0]
        tensor([1.0000, 0.5000])
    """
    m = _as_fraction(mask, "mask", dtype)
    if m.ndim < 1:
        raise ShapeError(f"mask: expected (..., N), got {tuple(m.shape)}")
    levels = _as_levels(levels)
    check_power_of_two_divisible(m.shape[-1], levels, "mask")
    out = []
    for _ in range(levels):
        m = (m[..., 0::2] + m[..., 1::2]) * 0.5
        out.append(m)
    out.append(m)
    return out[::-1]


def propagate_mask2d(mask: Tensor, levels: int, *, dtype: torch.dtype | None = None) -> list:
    """Observed fraction of every 2D Haar coefficient's support, in :func:`haar_dwt2d`'s layout.

    Args:
        mask: (..., H, W) bool (True = observed) or float in [0, 1].
        levels: J >= 1 with H and W divisible by ``2**J``.
        dtype: as in :func:`propagate_mask1d`.

    Returns:
        ``[f_J, Detail2d(f_J, f_J, f_J), ..., Detail2d(f_1, f_1, f_1)]`` with
        ``f_j: (..., H / 2**j, W / 2**j)``, the mean of the mask over each 2**j x 2**j block.

    Example:
        >>> m = torch.ones(4, 4, dtype=torch.bool); m[0, 0] = False
        >>> propagate_mask2d(m, 2)[0]
        tensor([[0.9375]])
    """
    m = _as_fraction(mask, "mask", dtype)
    if m.ndim < 2:
        raise ShapeError(f"mask: expected (..., H, W), got {tuple(m.shape)}")
    levels = _as_levels(levels)
    check_power_of_two_divisible(m.shape[-2], levels, "mask (height)")
    check_power_of_two_divisible(m.shape[-1], levels, "mask (width)")
    out = []
    for _ in range(levels):
        m = (m[..., 0::2, :] + m[..., 1::2, :]) * 0.5
        m = (m[..., 0::2] + m[..., 1::2]) * 0.5
        out.append(Detail2d(m, m, m))
    out.append(m)
    return out[::-1]


# ---------------------------------------------------------------- modules


class _HaarBase(nn.Module):
    """Holds the conv filters as the buffer ``weight``; it is used when it matches the input's
    dtype and device (e.g. after ``.to(torch.float64)``), otherwise exact filters are built in
    the input's dtype, so a float64 input never sees float32-rounded filters. A cast
    (``.double()``, ``.to(dtype)``) or a loaded state dict rebuilds the buffer exactly in
    its new dtype: casting float32's rounded sqrt(1/2) up left the 1D conv path at float32
    accuracy in float64."""

    weight: Tensor

    def __init__(self, dim: int, path: str, allowed) -> None:
        super().__init__()
        _check_path(path, allowed)
        self.path = path
        w = haar_filters1d() if dim == 1 else haar_filters2d()
        self.register_buffer("weight", w)

    def _exact_weight(self) -> None:
        w = self._buffers.get("weight")
        if isinstance(w, Tensor) and w.is_floating_point() and not w.is_meta and w.dim() in (3, 4):
            # (2, 1, 2) filters in 1D, (4, 1, 2, 2) in 2D (from the shape: modules pickled
            # before this method existed have no other record of it)
            exact = (haar_filters1d if w.dim() == 3 else haar_filters2d)(torch.float64, w.device)
            with torch.no_grad():
                w.copy_(exact.to(w.dtype))

    def _apply(self, fn, recurse=True):
        out = super()._apply(fn, recurse)
        self._exact_weight()
        return out

    def _load_from_state_dict(self, *args, **kwargs):
        super()._load_from_state_dict(*args, **kwargs)
        self._exact_weight()


class HaarDWT1d(_HaarBase):
    """Module twin of :func:`haar_dwt1d`; the conv filters (2, 1, 2) are a buffer.

    Example:
        >>> HaarDWT1d(3)(torch.randn(5, 2, 64))[0].shape
        torch.Size([5, 2, 8])
    """

    def __init__(self, levels: int, *, path: Path = "auto") -> None:
        levels = _as_levels(levels)
        if levels < 1:
            raise ShapeError(f"levels: expected an int >= 1, got {levels!r}")
        super().__init__(1, path, _PATHS)
        self.levels = levels

    def forward(self, x: Tensor) -> list[Tensor]:
        """x: (..., N) -> ``[cA_J, cD_J, ..., cD_1]``."""
        return _dwt1d(x, self.levels, self.path, self.weight)

    def extra_repr(self) -> str:
        return f"levels={self.levels}, path={self.path!r}"


class HaarIDWT1d(_HaarBase):
    """Module twin of :func:`haar_idwt1d`; the conv filters (2, 1, 2) are a buffer."""

    def __init__(self, *, path: Path = "auto") -> None:
        super().__init__(1, path, _PATHS)

    def forward(self, coeffs: list[Tensor]) -> Tensor:
        """``[cA_J, cD_J, ..., cD_1]`` -> x (..., N)."""
        return _idwt1d(coeffs, self.path, self.weight)

    def extra_repr(self) -> str:
        return f"path={self.path!r}"


class HaarDWT2d(_HaarBase):
    """Module twin of :func:`haar_dwt2d`; the conv filters (4, 1, 2, 2) are a buffer.

    Example:
        >>> HaarDWT2d(2)(torch.randn(5, 3, 16, 16))[0].shape
        torch.Size([5, 3, 4, 4])
    """

    def __init__(self, levels: int, *, path: Literal["auto", "conv", "slice"] = "auto") -> None:
        levels = _as_levels(levels)
        if levels < 1:
            raise ShapeError(f"levels: expected an int >= 1, got {levels!r}")
        super().__init__(2, path, ("auto", "conv", "slice"))
        self.levels = levels

    def forward(self, x: Tensor) -> list:
        """x: (..., H, W) -> ``[cA_J, (cH_J, cV_J, cD_J), ..., (cH_1, cV_1, cD_1)]``."""
        return _dwt2d(x, self.levels, self.path, self.weight)

    def extra_repr(self) -> str:
        return f"levels={self.levels}, path={self.path!r}"


class HaarIDWT2d(_HaarBase):
    """Module twin of :func:`haar_idwt2d`; the conv filters (4, 1, 2, 2) are a buffer."""

    def __init__(self, *, path: Literal["auto", "conv", "slice"] = "auto") -> None:
        super().__init__(2, path, ("auto", "conv", "slice"))

    def forward(self, coeffs: list) -> Tensor:
        """``[cA_J, (cH_J, cV_J, cD_J), ...]`` -> x (..., H, W)."""
        return _idwt2d(coeffs, self.path, self.weight)

    def extra_repr(self) -> str:
        return f"path={self.path!r}"
