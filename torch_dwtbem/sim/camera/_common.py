"""Types, constants and input helpers shared by the camera's modules."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Literal

import cv2
import numpy as np
import torch

from ..._checks import ShapeError, check_shape

Frame = Literal["world", "camera"]
Hidden = Literal["keep", "nan"]
Cull = Literal["none", "back"]
GeneratorLike = np.random.Generator | torch.Generator | int | None

_SHIFT = 8  # fractional bits for OpenCV's sub-pixel polygon filling
_SCALE = float(1 << _SHIFT)
_NEAR = 1e-6  # triangles with a vertex closer than this (m) are skipped (no clipping)


def _to_numpy(x, name: str, dims: Sequence[str | int] | None = None) -> np.ndarray:
    """Array-like -> float64 numpy (checked against symbolic dims when given)."""
    if isinstance(x, torch.Tensor):
        arr = x.detach().cpu().numpy()
    else:
        try:
            arr = np.asarray(x)
        except (TypeError, ValueError) as exc:
            raise ShapeError(f"{name}: expected an array or tensor, got {type(x).__name__}") from exc
    if arr.dtype == object or not (np.issubdtype(arr.dtype, np.number) or arr.dtype == bool):
        raise ShapeError(f"{name}: expected a numeric array, got dtype {arr.dtype}")
    arr = arr.astype(np.float64, copy=False)
    if dims is not None:
        check_shape(torch.empty(arr.shape, device="meta"), dims, name)
    if not np.isfinite(arr).all():
        raise ShapeError(f"{name}: expected finite values, got NaN or inf")
    return arr


def _to_index(x, name: str, n: int | None = None, dims: Sequence[str | int] = ("K",)) -> np.ndarray:
    """Array-like of integer ids -> int64 numpy, range-checked against ``n``."""
    arr = x.detach().cpu().numpy() if isinstance(x, torch.Tensor) else np.asarray(x)
    if arr.size and not np.issubdtype(arr.dtype, np.integer):
        raise ShapeError(f"{name}: expected integer ids, got dtype {arr.dtype}")
    arr = arr.astype(np.int64, copy=False)
    check_shape(torch.empty(arr.shape, device="meta"), dims, name)
    if n is not None and arr.size and (arr.min() < 0 or arr.max() >= n):
        raise ShapeError(
            f"{name}: expected ids in [0, {n}), got range [{arr.min()}, {arr.max()}]"
        )
    return arr


def _tensor(x, dtype, device) -> torch.Tensor:
    """Array-like or tensor -> tensor of ``dtype`` on ``device`` (numpy views with negative
    strides, e.g. ``a[::-1]``, are copied: torch refuses them)."""
    if isinstance(x, np.ndarray):
        x = np.ascontiguousarray(x)
    return torch.as_tensor(x, dtype=dtype, device=device)


def _floating(x):
    """Integer or bool tensors -> float64 (matmul with the float pose needs one dtype)."""
    if isinstance(x, torch.Tensor) and not x.is_floating_point():
        return x.to(torch.float64)
    return x


def _mesh(nodes, faces) -> tuple[np.ndarray, np.ndarray]:
    v = _to_numpy(nodes, "nodes", ["V", 3])
    f = _to_index(faces, "faces", len(v), ["F", 3])
    return v, f


def _rng(generator: GeneratorLike) -> np.random.Generator:
    """numpy Generator from a numpy/torch Generator, an int seed, or None (torch's global RNG,
    so ``torch.manual_seed`` makes the noise reproducible)."""
    if isinstance(generator, np.random.Generator):
        return generator
    if isinstance(generator, torch.Generator):
        seed = int(torch.randint(0, 2**62, (1,), generator=generator).item())
        return np.random.default_rng(seed)
    if generator is None:
        return np.random.default_rng(int(torch.randint(0, 2**62, (1,)).item()))
    if isinstance(generator, (int, np.integer)) and not isinstance(generator, bool):
        return np.random.default_rng(int(generator))
    raise ShapeError(
        f"generator: expected a numpy/torch Generator, an int seed or None, "
        f"got {type(generator).__name__}"
    )


def _check_fraction(value: float, name: str = "fraction") -> float:
    value = float(value)
    if not 0 < value < 1:
        raise ShapeError(f"{name}: expected a value in (0, 1), got {value}")
    return value


def _check_nonneg(value: float, name: str) -> float:
    value = float(value)
    if not math.isfinite(value) or value < 0:
        raise ShapeError(f"{name}: expected a finite value >= 0, got {value}")
    return value


def _normalize(v: np.ndarray, name: str) -> np.ndarray:
    n = float(np.linalg.norm(v))
    if n < 1e-12:
        raise ShapeError(f"{name}: expected a non-zero vector, got {v.tolist()}")
    return v / n


def _fill_triangles(
    image: np.ndarray, pix: np.ndarray, order: np.ndarray, values: np.ndarray | None
) -> None:
    """Fill projected triangles ``pix (F, 3, 2)`` in ``order``, one call per triangle."""
    pts = np.round(pix * _SCALE).astype(np.int32)
    fill = cv2.fillConvexPoly
    if values is None:
        for k in order.tolist():
            fill(image, pts[k], 255, cv2.LINE_8, _SHIFT)
    else:
        vals = values.tolist()
        for k in order.tolist():
            fill(image, pts[k], vals[k], cv2.LINE_8, _SHIFT)
