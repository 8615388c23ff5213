"""Shape, dtype and device validation for public entry points.

Every public function validates its inputs here and raises :class:`ShapeError` (a
``ValueError``) with a message of the form ``"points: expected (B, N, 2), got (4, 10, 3)"``.
Validation never uses ``assert`` (stripped by ``python -O``).
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Callable, Sequence

import numpy as np
import torch

__all__ = [
    "ShapeError",
    "check_shape",
    "check_finite",
    "check_scenes",
    "check_mask",
    "check_power_of_two_divisible",
    "check_number",
    "check_solver_dtype",
    "as_float_tensor",
]


class ShapeError(ValueError):
    """A tensor argument has the wrong rank, size, dtype or values."""


def _fmt(dims: Sequence[str | int]) -> str:
    return "(" + ", ".join(str(d) for d in dims) + ")"


def check_shape(
    x: torch.Tensor, dims: Sequence[str | int], name: str, *, bind: dict | None = None
) -> dict:
    """Check ``x`` against symbolic dims; return the bound symbols.

    ``dims`` holds ints (exact sizes), strings (symbols, bound on first use and checked for
    equality afterwards; ``bind`` may pre-bind some), ``"*"`` (any number of leading dims,
    only first) or ``"d"``-style symbols with a set of choices written ``"2|3"``.

    Example:
        >>> sizes = check_shape(torch.zeros(4, 10, 2), ["B", "N", 2], "points")
        >>> sizes["B"], sizes["N"]
        (4, 10)
    """
    if not isinstance(x, torch.Tensor):
        raise ShapeError(f"{name}: expected a torch.Tensor, got {type(x).__name__}")
    bound = dict(bind or {})
    shape = tuple(x.shape)
    dims = list(dims)
    wildcard = bool(dims) and dims[0] == "*"
    tail = dims[1:] if wildcard else dims
    if (wildcard and len(shape) < len(tail)) or (not wildcard and len(shape) != len(tail)):
        raise ShapeError(f"{name}: expected {_fmt(dims)}, got {_fmt(shape)}")
    actual = shape[len(shape) - len(tail):]
    for want, got in zip(tail, actual, strict=True):
        ok = True
        if isinstance(want, int):
            ok = want == got
        elif "|" in want:
            ok = got in {int(v) for v in want.split("|")}
        elif want in bound:
            ok = bound[want] == got
        else:
            bound[want] = got
        if not ok:
            expected = [bound.get(d, d) if isinstance(d, str) and d != "*" else d for d in dims]
            # (the symbols too where the sizes stand for them: "expected (1, 3, 8, 3)" for a
            # channels-first (1, 3, 8, 8) grid did not say the 3 belongs last)
            named = f" (dims {_fmt(dims)})" if expected != dims else ""
            raise ShapeError(f"{name}: expected {_fmt(expected)}, got {_fmt(shape)}{named}")
    return bound


def check_scenes(x: torch.Tensor, name: str) -> None:
    """Raise ShapeError if the batch (dim 0) of ``x`` is empty: the shape pipeline (signals,
    boundaries, alignment, servo, estimator) has nothing to do for no scenes, and torch's
    FFT and reshapes fail on it with unrelated messages."""
    if x.shape[0] == 0:
        raise ShapeError(f"{name}: expected at least one scene (B >= 1), got {_fmt(x.shape)}")


def check_finite(x: torch.Tensor, name: str) -> None:
    """Raise ShapeError if ``x`` holds NaN or inf (meta tensors have no values to check)."""
    if x.is_floating_point() and not x.is_meta and not bool(torch.isfinite(x).all()):
        raise ShapeError(f"{name}: expected finite values, got NaN or inf")


def check_mask(mask: torch.Tensor | None, shape: Sequence[int], name: str) -> torch.Tensor | None:
    """Validate an observation mask of exactly ``shape``; return it as bool (None passes)."""
    if mask is None:
        return None
    mask = as_tensor_argument(mask, name, f"a bool tensor or array {_fmt(shape)}")
    if mask.is_complex():
        raise ShapeError(f"{name}: expected bool or real values, got {mask.dtype}")
    if tuple(mask.shape) != tuple(shape):
        raise ShapeError(f"{name}: expected {_fmt(shape)}, got {_fmt(tuple(mask.shape))}")
    if mask.dtype != torch.bool:
        if mask.is_floating_point() and not bool(torch.isfinite(mask).all()):
            raise ShapeError(f"{name}: expected finite values, got NaN or inf")
        mask = mask > 0.5 if mask.is_floating_point() else mask != 0
    return mask


def as_tensor_argument(x, name: str, expected: str) -> torch.Tensor:
    """``torch.as_tensor(x)`` for an array-like argument; a ShapeError that names it and says
    what was ``expected`` for anything else (a string, an arbitrary object), where torch's
    own message would not say which argument was wrong."""
    if isinstance(x, torch.Tensor):
        return x
    try:
        if isinstance(x, (str, bytes)):
            raise TypeError
        return torch.as_tensor(x)
    except (TypeError, ValueError, RuntimeError):
        raise ShapeError(f"{name}: expected {expected}, got {type(x).__name__}") from None


def check_power_of_two_divisible(n: int, levels: int, name: str) -> None:
    """Raise ShapeError unless levels >= 1 and n is divisible by 2**levels."""
    if not isinstance(levels, int) or isinstance(levels, bool) or levels < 1:
        raise ShapeError(f"levels: expected an int >= 1, got {levels!r}")
    if n % (2**levels) != 0:
        raise ShapeError(
            f"{name}: expected a length divisible by 2**levels = {2**levels}, got {n}"
        )


def as_scalar(value):
    """A 0-d tensor or numpy array (or numpy scalar) as the Python number it holds (for
    arguments the old code read with ``float()``, e.g. an intrinsic from a tensor matrix);
    anything else unchanged (a bool tensor stays a tensor: not a number)."""
    if isinstance(value, torch.Tensor):
        if value.dim() == 0 and value.dtype != torch.bool and not value.is_complex():
            return value.item()
    elif isinstance(value, (np.ndarray, np.generic)):
        if value.ndim == 0 and value.dtype.kind in "iuf":
            return value.item()
    return value


def check_number(value, name: str, expected: str, ok: Callable[[float], bool] = lambda v: True,
                 *, integer: bool = False) -> None:
    """Raise ShapeError unless ``value`` is a finite real number (an integer if ``integer``;
    a bool, a string or a tensor is not) for which ``ok`` holds; ``expected`` says what is
    wanted ("> 0", "an int >= 1")."""
    kind = numbers.Integral if integer else numbers.Real
    if (isinstance(value, bool) or not isinstance(value, kind) or not math.isfinite(value)
            or not ok(value)):
        raise ShapeError(f"{name}: expected {expected}, got {value!r}")


def check_flag(value, name: str, *, allow_none: bool = False) -> None:
    """Raise ShapeError unless ``value`` is True or False (a numpy or 0-d tensor bool
    included; or None with ``allow_none``): a string such as "false" is truthy, and would
    silently switch the option on."""
    if isinstance(value, (bool, np.bool_)) or (allow_none and value is None):
        return
    if isinstance(value, torch.Tensor) and value.dim() == 0 and value.dtype == torch.bool:
        return
    raise ShapeError(f"{name}: expected True or False{' or None' if allow_none else ''}, "
                     f"got {value!r}")


def check_solver_dtype(x: torch.Tensor, name: str) -> None:
    """Raise ShapeError unless ``x`` is float32 or float64: the solves, FFTs and eigen
    decompositions behind the BEM, the alignment and the servo have no half-precision CPU
    kernels (torch would fail deep inside)."""
    if x.dtype not in (torch.float32, torch.float64):
        raise ShapeError(f"{name}: expected float32 or float64 values, got {x.dtype} "
                         "(convert with .double() or .float())")


def as_float_tensor(x, name: str, *, like: torch.Tensor | None = None) -> torch.Tensor:
    """Convert array-likes to a floating tensor (float64 unless ``like``/input says otherwise)."""
    if isinstance(x, torch.Tensor):
        t = x
    else:
        try:
            # Python numbers and sequences: float64 (torch.as_tensor would make float32)
            py = isinstance(x, (list, tuple, float, int)) and not isinstance(x, bool)
            t = torch.as_tensor(x, dtype=torch.float64) if py else torch.as_tensor(x)
        except (TypeError, ValueError, RuntimeError) as exc:
            raise ShapeError(f"{name}: expected a tensor or array, got {type(x).__name__}") from exc
    if t.is_complex():  # (a cast would drop the imaginary part with only a warning)
        raise ShapeError(f"{name}: expected real values, got {t.dtype}")
    if like is not None:
        return t.to(device=like.device, dtype=like.dtype)
    if not t.is_floating_point():
        t = t.to(torch.float64)
    return t
