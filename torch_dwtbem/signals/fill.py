"""Fill-in of unobserved samples: linear in sample index along contours and curves, discrete
harmonic (Laplace) over surface grids."""

from __future__ import annotations

import torch
from torch import Tensor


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
