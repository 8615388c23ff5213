"""Reference quadrature rules for the boundary elements: Gauss-Legendre, composite (subdivided)
rules for near pairs, and the shape functions that map them onto elements.

Reference elements: segment s in [0, 1]; triangle (s, t) with s, t >= 0, s + t <= 1 (collapsed
Gauss-Legendre, i.e. a Duffy map of the square); quadrilateral (s, t) in [0, 1]^2 (bilinear).
A level-``k`` composite rule splits the reference element into 2^k segments, 4^k triangles
(midpoint splits) or 2^k x 2^k squares, each with the base rule. Rules are built in float64
NumPy once and cached; :func:`rule` returns them on the caller's device and dtype.
"""

from __future__ import annotations

import functools

import numpy as np
import torch
from torch import Tensor

from .._caching import normal_tensors

__all__ = ["cached_rule", "gauss_legendre", "rule", "shape_functions"]


@functools.cache
def _gl01(n: int) -> tuple[np.ndarray, np.ndarray]:
    x, w = np.polynomial.legendre.leggauss(n)
    return (x + 1) / 2, w / 2


def gauss_legendre(n: int, *, dtype=torch.float64, device=None) -> tuple[Tensor, Tensor]:
    """n-point Gauss-Legendre rule on [0, 1]: (points (n,), weights (n,)), weights sum to 1."""
    x, w = _gl01(n)
    return torch.tensor(x, dtype=dtype, device=device), torch.tensor(w, dtype=dtype, device=device)


@functools.cache
def _rule_np(kind: str, n: int, level: int) -> tuple[np.ndarray, np.ndarray]:
    x, w = _gl01(n)
    if kind == "segment":
        m = 2**level
        starts = np.arange(m) / m
        pts = (starts[:, None] + x[None, :] / m).reshape(-1, 1)
        wts = np.tile(w / m, m)
        return pts, wts
    if kind == "quad":  # level (ls, lt): 2^ls x 2^lt squares (anisotropic), or one level
        ls, lt = level if isinstance(level, tuple) else (level, level)
        s1, w1 = _rule_np("segment", n, ls)
        t1, v1 = _rule_np("segment", n, lt)
        s, t = np.meshgrid(s1[:, 0], t1[:, 0], indexing="ij")
        return np.stack([s.ravel(), t.ravel()], -1), np.outer(w1, v1).ravel()
    if kind == "triangle":
        # collapsed rule on the reference triangle (area 1/2)
        u, v = np.meshgrid(x, x, indexing="ij")
        base = np.stack([u.ravel(), (v * (1 - u)).ravel()], -1)
        bw = np.outer(w, w).ravel() * (1 - u.ravel())
        tris = [np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]])]
        for _ in range(level):
            nxt = []
            for a, b, c in tris:
                ab, bc, ca = (a + b) / 2, (b + c) / 2, (c + a) / 2
                nxt += [np.stack(v) for v in ((a, ab, ca), (ab, b, bc), (ca, bc, c), (bc, ca, ab))]
            tris = nxt
        pts, wts = [], []
        for a, b, c in tris:
            jac = abs(np.linalg.det(np.stack([b - a, c - a], 1)))
            pts.append(a + base[:, :1] * (b - a) + base[:, 1:] * (c - a))
            wts.append(bw * jac)
        return np.concatenate(pts), np.concatenate(wts)
    raise ValueError(f"kind: expected 'segment', 'triangle' or 'quad', got {kind!r}")


def rule(kind: str, n: int, level: int = 0, *, dtype=torch.float64, device=None):
    """Composite reference rule: (points (Q, p), weights (Q,)), p = 1 (segment) or 2.

    ``level`` may be a pair (ls, lt) for quads: 2^ls x 2^lt sub-squares (elongated faces).

    The weights integrate over the reference element (sum 1 for segment and quad, 1/2 for the
    triangle); multiply by the physical Jacobian at each point.
    """
    p, w = _rule_np(kind, n, level)
    return torch.tensor(p, dtype=dtype, device=device), torch.tensor(w, dtype=dtype, device=device)


def shape_functions(kind: str, xi: Tensor) -> tuple[Tensor, Tensor]:
    """Shape functions N (Q, k) and their reference derivatives dN (Q, k, p) at ``xi`` (Q, p)."""
    if kind == "segment":
        s = xi[:, 0]
        N = torch.stack([1 - s, s], -1)
        dN = torch.stack([-torch.ones_like(s), torch.ones_like(s)], -1)[..., None]
        return N, dN
    s, t = xi[:, 0], xi[:, 1]
    one, zero = torch.ones_like(s), torch.zeros_like(s)
    if kind == "triangle":
        N = torch.stack([1 - s - t, s, t], -1)
        dN = torch.stack(
            [torch.stack([-one, -one], -1), torch.stack([one, zero], -1), torch.stack([zero, one], -1)],
            1,
        )
        return N, dN
    N = torch.stack([(1 - s) * (1 - t), s * (1 - t), s * t, (1 - s) * t], -1)
    dN = torch.stack(
        [
            torch.stack([-(1 - t), -(1 - s)], -1),
            torch.stack([1 - t, -s], -1),
            torch.stack([t, s], -1),
            torch.stack([-t, 1 - s], -1),
        ],
        1,
    )
    return N, dN


@functools.lru_cache(maxsize=256)
@normal_tensors
def _cached(kind: str, n: int, level: int, dtype: torch.dtype, device: str):
    xi, w = rule(kind, n, level, dtype=dtype, device=device)
    N, dN = shape_functions(kind, xi)
    return xi, w, N, dN


def cached_rule(kind: str, n: int, level: int, dtype, device) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """(points (Q, p), weights (Q,), N (Q, k), dN (Q, k, p)) built once per dtype and device.

    The returned tensors are shared: do not modify them in place."""
    return _cached(kind, n, level, dtype, str(torch.device(device) if device is not None else "cpu"))
