"""The least-squares rigid motion of an open boundary, carried exactly to the interior points.

Open boundaries (open curves and meshes, occluded scenes with ``occlusion="drop"``) use
``u_int = R_p c + A (u - R c)`` with ``c`` the rigid motion of the active nodes
(:func:`_rigid_fit`); 3D curves split the centroid motion the same way (:func:`_rigid_split`).
See :mod:`torch_dwtbem.bem.model` for the assumptions.
"""

from __future__ import annotations

import torch
from torch import Tensor

#: rotations about a principal axis along which a 3D curve's inertia is well below this
#: fraction of its mean inertia are (smoothly) not fitted: twist about a nearly straight curve,
#: which its centreline barely shows (fitting it would amplify the curve's noise by the
#: inverse of its transverse extent)
_ROTATION_CUTOFF = 1e-3


def _rigid_fit(x: Tensor, weights: Tensor, points: Tensor):
    """The weighted least-squares (infinitesimal) rigid motion ``t + w x (x - c)`` of
    positions ``x`` (2D: ``t + w (-(y - c_y), x - c_x)``).

    Args:
        x: (B, n, d) positions, d = 2 or 3. weights: (B, n) >= 0 (a scene whose weights are
            all zero gets a zero fit). points: (B, M, d).

    Returns:
        (basis at x (B, n*d, k), basis at the points (B, M*d, k), the fit W (B, k, n*d)
        mapping displacements at x to the coefficients (t, then w; k = 3 in 2D, 6 in 3D),
        the basis's gradient at the points (B, M*d*d, k), rows [m, i, j] = d u_i / d x_j),
        all point-major. With c the weighted centroid, translation and rotation decouple: t
        is the weighted mean and w = I^-1 sum_e w_e r_e x u_e, I the weighted inertia
        (2D: the polar moment). In 3D I^-1 is filtered as (I^2 + tau^2)^-1 I, tau =
        :data:`_ROTATION_CUTOFF` x tr(I)/3: exact to (tau / lambda)^2 about each principal
        axis, smoothly zero about an axis the positions nearly lie along (a smooth function of
        x, unlike a pseudo-inverse).
    """
    B, n, d = x.shape
    M = points.shape[1]
    dtype, dev = x.dtype, x.device
    tiny = torch.finfo(dtype).tiny
    eye = torch.eye(d, dtype=dtype, device=dev)
    w = weights / weights.sum(-1, keepdim=True).clamp_min(tiny)  # (B, n)
    c = (w[..., None] * x).sum(1, keepdim=True)  # (B, 1, d)
    r = x - c

    def rotation_rows(y):  # (B, m, d) -> (B, m*d, kr): w -> the rotation field at y
        z = torch.zeros_like(y[..., 0])
        if d == 2:
            return torch.stack([-y[..., 1], y[..., 0]], -1).reshape(B, -1, 1)
        y1, y2, y3 = y.unbind(-1)
        return torch.stack([z, y3, -y2, -y3, z, y1, y2, -y1, z], -1).reshape(B, -1, d)

    rot_x = rotation_rows(r)
    if d == 2:
        inertia = (w * (r * r).sum(-1)).sum(-1)[:, None, None]  # (B, 1, 1)
        filt = 1 / inertia.clamp_min(tiny)
        grad_rows = torch.tensor([[0.0], [-1.0], [1.0], [0.0]], dtype=dtype, device=dev)
    else:
        inertia = (w[..., None, None] * ((r * r).sum(-1)[..., None, None] * eye
                                         - r[..., :, None] * r[..., None, :])).sum(1)
        tau = _ROTATION_CUTOFF * inertia.diagonal(dim1=-2, dim2=-1).sum(-1) / 3
        tau2 = (tau * tau).clamp_min(tiny)[:, None, None]  # (a zero fit: no weight)
        filt = torch.linalg.solve(inertia @ inertia + tau2 * eye, inertia)  # (B, 3, 3)
        # d(w x y)_i / dy_j = eps_ikj w_k: rows [i, j], columns k
        eps = torch.zeros(d, d, d, dtype=dtype, device=dev)
        eps[0, 1, 2] = eps[1, 2, 0] = eps[2, 0, 1] = 1.0
        eps[0, 2, 1] = eps[2, 1, 0] = eps[1, 0, 2] = -1.0
        grad_rows = eps.permute(0, 2, 1).reshape(d * d, d)
    W_rot = filt @ (rot_x * w.repeat_interleave(d, 1)[..., None]).mT  # (B, kr, n*d)
    W_tr = torch.kron(w[:, None, :], eye[None])  # (B, d, n*d)
    W = torch.cat([W_tr, W_rot], 1)
    basis_x = torch.cat([eye.repeat(n, 1).expand(B, -1, -1), rot_x], -1)
    basis_p = torch.cat([eye.repeat(M, 1).expand(B, -1, -1), rotation_rows(points - c)], -1)
    kr = grad_rows.shape[1]
    grad = torch.cat([torch.zeros(d * d, d, dtype=dtype, device=dev), grad_rows], -1)
    grad = grad.expand(B, M, d * d, d + kr).reshape(B, M * d * d, d + kr)
    return basis_x, basis_p, W, grad


def _rigid_split(xe: Tensor, points: Tensor, m: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Space curves: the least-squares rigid motion of the active elements
    (:func:`_rigid_fit`), and what is left for the rod's single layer.

    Args:
        xe: (B, E, 3) element centroids. points: (B, M, 3). m: (B, E) 0/1 active elements.

    Returns:
        C (B, E*3, E*3) = I - P (P the projection of the element displacements onto their
        rigid motions), Hpc (B, M*3, E*3) = -(the fitted rigid motion at the points), and
        its gradient rows (B, M*9, E*3), rows [m, i, k] = -d u_i / d x_k, all point layout;
        so A = Gp G^-1 C - Hpc reproduces rigid translations exactly and rotations to
        (tau / lambda)^2.
    """
    d = xe.shape[-1]
    md = m.repeat_interleave(d, 1)
    basis_e, basis_p, W, grad = _rigid_fit(xe, m, points)
    C = torch.diag_embed(md) - (basis_e * md[..., None]) @ W  # inactive rows stay zero
    return C, -(basis_p @ W), -(grad @ W)
