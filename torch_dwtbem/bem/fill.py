"""Occluded boundaries: the hidden nodes' displacements filled from the visible ones.

:func:`gap_fill_operator` is the linear map F of the BEM's ``occlusion="fill"`` mode
(``A_partial = A_full F``, see :mod:`torch_dwtbem.bem.model`): the least-squares affine field
of the visible nodes plus their residual extended harmonically along the boundary.
"""

from __future__ import annotations

import torch
from torch import Tensor

from .._checks import ShapeError
from .._linalg import solve
from .boundary import Boundary

__all__ = ["gap_fill_operator"]


def _visible_nodes(bnd: Boundary) -> Tensor:
    """(B, N) bool: node touches at least one active element."""
    B, N = bnd.batch_size, bnd.num_nodes
    k = bnd.elements.shape[1]
    cnt = torch.zeros(B, N, dtype=bnd.nodes.dtype, device=bnd.nodes.device)
    src = bnd.element_mask.to(cnt.dtype)
    for c in range(k):
        cnt.index_add_(1, bnd.elements[:, c], src)
    return cnt > 0


def _pinv_differential(P: Tensor, C: Tensor) -> Tensor:
    """Exactly zero in value, with the derivative of the pseudo-inverse P (B, d, d) of the
    symmetric C (B, d, d) at constant rank (Golub and Pereyra, 1973):
    dP = -P dC P + P P dC (I - C P) + (I - P C) dC P P, with dC = C - C.detach() (zero)."""
    E = C - C.detach()
    C0 = C.detach()
    eye = torch.eye(C.shape[-1], dtype=C.dtype, device=C.device)
    PP = P @ P
    return -P @ E @ P + PP @ E @ (eye - C0 @ P) + (eye - P @ C0) @ E @ PP


def gap_fill_operator(bnd: Boundary, *, rcond: float = 1e-4) -> Tensor:
    """(B, N, N) linear map from nodal values to nodal values filled across occlusion gaps.

    Visible nodes (touching an active element) keep their value. A hidden node h gets the
    least-squares affine field of the visible values evaluated at its position,
    ``u(x) = E (x - x_bar) + u_bar`` (weighted by visibility; directions of the visible nodes'
    spread below ``rcond`` times the largest are left out, e.g. the normal of a flat patch),
    plus the residual ``u - u_affine`` of the visible nodes extended harmonically over the
    hidden nodes along the boundary (graph Laplacian with weights 1 / edge length: linear
    interpolation in arc length between the ends of a polyline gap). Linear fields (rigid
    motions, uniform scalings) are therefore filled exactly. The map is a scalar weight per
    node pair, applied to every displacement component.
    """
    nodes = bnd.nodes
    B, N, d = nodes.shape
    dtype, dev = nodes.dtype, nodes.device
    vis = _visible_nodes(bnd).to(dtype)  # (B, N)
    cnt = vis.sum(-1, keepdim=True).clamp_min(1)
    xbar = (vis[..., None] * nodes).sum(1, keepdim=True) / cnt[..., None]
    xc = nodes - xbar
    C = torch.einsum("bn,bni,bnj->bij", vis, xc, xc) / cnt[..., None]
    # the pseudo-inverse from eigh without differentiating eigh: its backward divides by
    # lam_i - lam_j, NaN for a visible set spread equally along two axes (a square grid
    # with a central hole, a sphere). The gradient comes from _pinv_differential instead
    lam, V = torch.linalg.eigh(C.detach())
    keep = lam > rcond * lam[:, -1:].clamp_min(torch.finfo(dtype).tiny)
    inv = torch.where(keep, 1 / torch.where(keep, lam, 1.0), 0.0)
    Cp = (V * inv[:, None, :]) @ V.transpose(-1, -2)
    if C.requires_grad:
        Cp = Cp + _pinv_differential(Cp, C)
    # alpha[h, v] = vis_v / cnt (1 + (x_v - xbar)^T C^+ (x_h - xbar))
    aff = (vis / cnt)[:, None, :] * (1 + xc @ Cp @ xc.transpose(-1, -2))
    # harmonic extension of the residual over the hidden nodes
    el = bnd.elements
    k = el.shape[1]
    ia = el.reshape(-1)
    ib = torch.roll(el, -1, 1).reshape(-1)
    if k == 2:
        ia, ib = el[:, 0], el[:, 1]
    wgt = 1 / (nodes[:, ia] - nodes[:, ib]).norm(dim=-1).clamp_min(torch.finfo(dtype).tiny)
    W = torch.zeros(B, N * N, dtype=dtype, device=dev)
    W.index_add_(1, ia * N + ib, wgt)
    W.index_add_(1, ib * N + ia, wgt)
    W = W.reshape(B, N, N)
    deg = W.sum(-1)
    hid = 1 - vis
    # rows of visible nodes: identity; hidden rows: (D - W) x = 0 (a tiny decay keeps a gap
    # with no visible neighbour, e.g. a hidden hole, well posed: its residual is then 0)
    K = torch.diag_embed(vis + hid * deg * (1 + 1e-9)) - hid[..., None] * W
    ext = solve(K, torch.diag_embed(vis))
    eye = torch.eye(N, dtype=dtype, device=dev)
    return aff + ext @ (eye - aff)


def _check_fill_geometry(full: Boundary) -> None:
    size = full.sizes()
    scale = (full.nodes.amax(1) - full.nodes.amin(1)).norm(dim=-1)[:, None]
    tol = 1e-12 * (scale if full.kind == "polyline" else scale**2)
    if bool((size <= tol).any()):
        b, e = [int(v) for v in torch.nonzero(size <= tol)[0]]
        raise ShapeError(
            f"nodes: occlusion='fill' keeps the whole boundary, but hidden element {e} of scene "
            f"{b} is degenerate (zero size); give plausible hidden node positions (e.g. "
            "interpolated, as ShapeSignal does) or use occlusion='drop'"
        )
