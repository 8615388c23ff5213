"""The stiffness-free deformation Jacobian A(nu): its nu-free pieces, pre-integrated
(:func:`jacobian_parts`; method.md section 5).

Constant elements with collocation at the centroids. With the boundary displacement
prescribed, ``H u = G t`` gives the traction and Somigliana's identity at interior points gives
``u(p) = G_p t - H_p u``, so (element value = mean of its nodes, ``P`` the averaging matrix)

    A(nu) = G_p G^-1 H P - H_p P          maps nodal (B, N*d) to interior (B, M*d)

U carries 1/mu and T no mu, so A depends on nu and geometry only; everything is built with
mu = 1. With mu = 1 every matrix is affine in a function of nu (the pre-integrated
:class:`JacobianParts`), so A for a new nu costs one batched solve and no quadrature, and
autograd gives dA/dnu.

Occlusion (partial boundaries), ``occlusion=``:

- "fill" (default): the whole boundary geometry is kept (the hidden nodes' positions, which
  :class:`~torch_dwtbem.signals.ShapeSignal` fills by interpolation, must be plausible) and the
  hidden nodes' displacements are filled from the visible ones by a linear operator F
  (:func:`gap_fill_operator`: the least-squares affine field of the visible nodes plus their
  residual interpolated along the boundary across the gap), so ``A_partial = A_full F``. Hidden
  nodes get zero columns; rigid motions and uniform scalings (any linear field) of the visible
  part reach the interior points exactly (to the accuracy of A on linear fields). Far inside a
  large gap the prediction is an extrapolation of the visible motion.
- "drop": masked-out elements are removed from the problem: their rows and columns of G
  become identity and of H zero, so their traction is zero and they contribute nothing; nodes
  that touch only masked elements get zero columns of A. The visible part is then treated as
  the whole boundary (the Somigliana identity no longer holds exactly: the body is "open"
  along the gap). Rigid motions are carried exactly (below), non-rigid fields are
  distorted (25 % to 280 % for a uniform scaling with 60 % of a contour visible).

Open boundaries (open curves and meshes, and occluded scenes with "drop") use
``u_int = R_p c + A (u - R c)`` with ``c`` the least-squares rigid motion of the active
elements' nodes (translation and infinitesimal rotation, :func:`_rigid_fit`; R its basis at
the nodes, R_p at the points), so rigid motions reach the interior points exactly (3D
rotations to a relative (tau/lambda)^2, see below). Closed boundaries hold the
interior identity c = I discretely: the interior rows of H are corrected (residual spread over
the elements by area) so that ``int T dG = -I`` and ``int dT/dxi dG = 0`` exactly, i.e. rigid
translations are reproduced at interior points to round-off. Displacements at points near a
gap are extrapolations: regularise (``regularization=alpha``) when the visible part is small or
noisy.

Regularisation **(design)**: ``t = (G^T G + lambda R^T R)^-1 G^T H u`` with R the first
difference of tractions between neighbouring elements (``regularizer="difference"``) or the
identity, and ``lambda = alpha sigma_max(G)^2`` so that mu cancels again.

3D curves (3D polylines), **assumptions**: the observed curve is taken as the centreline of a
thin elastic-compatible rod of radius ``a`` (``curve_radius``, default 0.1 x the mean segment
length) embedded in an unbounded body (no other boundary is seen). The rod carries a line
force density f; the displacement is ``u = int U f dl`` (single layer only: a curve has no
normal, no double layer). Rigid motions are carried (up to a relative (tau/lambda)^2 about each
principal axis of the curve: 7e-4 about the liver feature curve's long axis, 5e-7 about the
others): the least-squares (infinitesimal) rigid motion
of the curve (its mean translation and its rotation about its centroid, through the curve's
inertia tensor) moves the interior points rigidly and only the remainder is spread through
the Kelvin kernel (twist about an axis the curve is nearly straight along is not fitted, see
``_rigid_split``). Physically the remainder is a "slender inclusion in an infinite medium"
model: it decays away from the curve (about like 1/distance), stretches are not reproduced
exactly, and it depends on ln(a) -- good for points within a few segment lengths of the
curve (the grippers on a feature curve), not for far-field predictions.

2D degenerate scale: the ln(1/r) kernel makes G singular near a boundary whose logarithmic
capacity equals exp(1/(2(3-4nu))) (a circle of that radius). The capacity is computed once per
geometry and checked at every :meth:`JacobianParts.jacobian` call.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from typing import Literal

import torch
from torch import Tensor

from .._checks import (
    ShapeError,
    check_finite,
    check_shape,
    check_solver_dtype,
)
from .._linalg import solve
from .assembly import integrate_all
from .boundary import Boundary
from .fill import _check_fill_geometry, gap_fill_operator
from .kernels import effective_nu
from .parts import (
    JacobianParts,
    _diagonal_entries,
    _full_precision,
    _premix_factors,
)
from .rigid import _rigid_fit, _rigid_split
from .segments2d import segment_parts

__all__ = ["jacobian_parts"]

Plane = Literal["strain", "stress"]
Regularizer = Literal["difference", "identity"]
Occlusion = Literal["fill", "drop"]


def _capacity(Ua: Tensor, bnd: Boundary, layout: str = "point") -> Tensor:
    """(B,) logarithmic capacity of a 2D boundary from the scalar log-potential matrix
    ``Ua`` (B, E*2, E*2) (columns in ``layout``, see :class:`JacobianParts`)."""
    B = Ua.shape[0]
    E = bnd.num_elements
    if layout == "point":
        L = Ua.reshape(B, E, 2, E, 2)[:, :, 0, :, 0]
    else:
        L = Ua.reshape(B, E, 2, 2, E)[:, :, 0, 0, :]
    L = 8 * math.pi * L  # int_k ln(1/r) dG from centroid i
    m = bnd.element_mask.to(L.dtype)
    lengths = bnd.sizes() * m
    L = L * m[:, :, None] * m[:, None, :] + torch.diag_embed(1 - m)
    top = torch.cat([L, -m[:, :, None]], 2)
    bottom = torch.cat([lengths[:, None, :], torch.zeros(B, 1, 1, dtype=L.dtype, device=L.device)], 2)
    rhs = torch.zeros(B, E + 1, 1, dtype=L.dtype, device=L.device)
    rhs[:, -1] = 1
    sol = solve(torch.cat([top, bottom], 1), rhs)
    return torch.exp(-sol[:, -1, 0])


# logarithmic capacities flagged by the degenerate-scale check for some nu in [0, 0.5)
_CAP_LOW, _CAP_HIGH = math.exp(1 / 6 - 0.1), math.exp(1 / 2 + 0.1)


def _capacity_bounds(bnd: Boundary, all_active: bool | None = None) -> tuple[Tensor, bool]:
    """The cheap bounds of :func:`_capacity_screened`: (cap (B,) = 0 / inf where screened
    out, NaN elsewhere; True when every scene is screened out)."""
    nodes = bnd.nodes
    m = bnd.element_mask
    if all_active is None:
        all_active = bool(m.all())
    if all_active and bnd.element_kind == "segment" and bnd.dim == 2:
        diag = bnd._segment_geometry()[2][:, 0]  # the same norm (kept from the validation)
    else:
        if all_active:
            lo, hi = torch.aminmax(nodes, dim=1)
        else:
            X = bnd.element_nodes()
            active = m[..., None, None]
            big = torch.finfo(nodes.dtype).max
            lo = torch.where(active, X, big).amin((1, 2))
            hi = torch.where(active, X, -big).amax((1, 2))
        diag = torch.linalg.vector_norm(hi - lo, dim=-1)
    # diag >= diam >= diag / sqrt(2)
    upper = diag / math.sqrt(3)
    lower = (bnd.sizes() if all_active else bnd.sizes() * m).amax(-1) / 4
    if bnd.closed and all_active:
        lower = torch.maximum(lower, diag / (4 * math.sqrt(2)))
    elif bnd.closed:
        lower = torch.where(bnd.scene_closed(), torch.maximum(lower, diag / (4 * math.sqrt(2))),
                            lower)
    safe_small, safe_big = upper < _CAP_LOW, lower > _CAP_HIGH
    cap = torch.full_like(diag, math.nan).masked_fill_(safe_big, math.inf).masked_fill_(
        safe_small, 0.0)
    return cap, bool((safe_small | safe_big).all())


def _capacity_screened(Ua: Tensor, bnd: Boundary, layout: str = "point",
                       all_active: bool | None = None) -> tuple[Tensor, bool]:
    """Capacity, solving for it only where cheap bounds cannot rule out the degenerate band:
    cap <= diam / sqrt(3) (Jung's enclosing disk), cap >= L_max / 4 (a segment's capacity,
    capacity is monotone) and, for a fully visible closed curve, cap >= diam / 4. Returns
    (cap (B,), True when every scene was screened out: cap is then 0 or inf)."""
    cap, safe_all = _capacity_bounds(bnd, all_active)
    if safe_all:
        return cap, True
    return torch.where(torch.isnan(cap), _capacity(Ua, bnd, layout), cap), False


def _check_regularization(regularization) -> None:
    """ValueError unless None or a number alpha > 0 (a string gave float()'s bare message)."""
    if regularization is None:
        return
    ok = isinstance(regularization, numbers.Real) and not isinstance(regularization, bool)
    if not (ok and float(regularization) > 0 and math.isfinite(float(regularization))):
        raise ValueError(f"regularization: expected None or alpha > 0, got {regularization!r}")


@_full_precision
def jacobian_parts(
    boundary: Boundary,
    points: Tensor,
    *,
    plane: Plane = "strain",
    regularization: float | None = None,
    regularizer: Regularizer = "difference",
    gradient: bool = False,
    curve_radius: float | None = None,
    check_conditioning: bool = True,
    occlusion: Occlusion = "fill",
) -> JacobianParts:
    """Pre-integrate the nu-free pieces of A(nu) (quadrature happens here, once).

    Args:
        boundary: the Boundary (B scenes, N nodes, E elements).
        points: (B, M, d) interior (gripper) points, inside the body and away from the boundary.
        plane, regularization, regularizer, curve_radius, occlusion: see :class:`BEM`.
        gradient: also pre-integrate the displacement-gradient rows.

    Returns:
        JacobianParts.

    Raises:
        ShapeError / ValueError: bad shapes, non-finite values, points on the boundary.
    """
    return _jacobian_parts(
        boundary, points, plane=plane, regularization=regularization, regularizer=regularizer,
        gradient=gradient, curve_radius=curve_radius, check_conditioning=check_conditioning,
        occlusion=occlusion,
    )


def _jacobian_parts(
    boundary: Boundary,
    points: Tensor,
    *,
    plane: Plane,
    regularization: float | None,
    regularizer: Regularizer,
    gradient: bool,
    curve_radius: float | None,
    check_conditioning: bool,
    occlusion: Occlusion,
    workspace: dict | None = None,
    premix_nu: Tensor | None = None,
    clearance_checked: bool = False,
) -> JacobianParts:
    """:func:`jacobian_parts`; ``workspace`` (a dict the caller keeps) lends reusable buffers
    to the 2D closed forms, so the parts are valid only until its next use (for parts that
    are used once, then dropped: fresh multi-MB buffers cost page faults on every call).
    ``premix_nu`` (a valid nu, () or (B,)): 2D polylines without gradient rows and
    regularisation, whose capacity is screened out, get ``premixed`` parts for this nu only
    (see :class:`JacobianParts`); others are built as usual. ``clearance_checked``: the
    caller has screened these points' clearance of a 2D polyline (as :func:`segment_parts`
    does) already."""
    if not isinstance(boundary, Boundary):
        raise ShapeError(f"boundary: expected a Boundary, got {type(boundary).__name__}")
    B, N, d = boundary.nodes.shape
    check_shape(points, [B, "M", d], "points")
    check_solver_dtype(boundary.nodes, "boundary.nodes")
    check_solver_dtype(points, "points")
    if points.shape[1] == 0:
        raise ShapeError(f"points: expected (B, M, {d}) with M >= 1 interior points, got M = 0")
    check_finite(points, "points")
    if regularizer not in ("difference", "identity"):
        raise ValueError(f"regularizer: expected 'difference' or 'identity', got {regularizer!r}")
    _check_regularization(regularization)
    if occlusion not in ("fill", "drop"):
        raise ValueError(f"occlusion: expected 'fill' or 'drop', got {occlusion!r}")
    effective_nu(0.0, plane)
    points = points.to(boundary.nodes.dtype)
    dtype, dev = points.dtype, points.device
    avg = boundary.averaging_matrix()  # (E, N), cached per topology
    P = avg[None]  # (1, E, N)
    nodal = P
    all_active = boundary.all_active()
    if not all_active:
        blind = ~boundary.element_mask.any(-1)  # (B,)
        if bool(blind.any()):  # (filled, A was 0; dropped, G singular)
            raise ShapeError(
                "boundary.element_mask: expected at least one active element per scene, got "
                f"none in scene(s) {torch.nonzero(blind).flatten().tolist()}: nothing is seen "
                "to compute A from")
    if occlusion == "fill" and not all_active:
        F = gap_fill_operator(boundary)
        full = dataclasses.replace(boundary, element_mask=torch.ones_like(boundary.element_mask))
        _check_fill_geometry(full)
        boundary, nodal, all_active = full, P @ F, True
    E = boundary.num_elements
    M = points.shape[1]
    mask = boundary.element_mask
    m = mask.to(dtype)
    radius = None
    if boundary.is_space_curve:
        if curve_radius is None:
            radius = 0.1 * (boundary.sizes() * m).sum(-1) / m.sum(-1).clamp_min(1)
        else:
            radius = torch.full((B,), float(curve_radius), dtype=dtype, device=dev)
    layout = "point"
    premix = bounds = None
    cap_check = (d == 2 and boundary.kind == "polyline" and check_conditioning
                 and regularization is None)
    if boundary.element_kind == "segment" and d == 2:
        # closed forms written column-component-major (see JacobianParts: same solve)
        layout = "mixed"
        if (premix_nu is not None and not gradient and regularization is None
                and (premix_nu.numel() == 1 or tuple(premix_nu.shape) == (B,))):
            bounds = _capacity_bounds(boundary, all_active) if cap_check else None
            if bounds is None or bounds[1]:
                premix = _premix_factors(effective_nu(premix_nu.to(dtype), plane))
        col, inner = segment_parts(points, boundary, gradient=gradient, layout=layout,
                                   workspace=workspace, all_active=all_active,
                                   premix=premix, clearance=not clearance_checked)
    else:
        col, inner = integrate_all(points, boundary, gradient=gradient, curve_radius=radius)
    if premix is not None:  # s Ua + Ub and f (k Ta + Tb) in the a slots; the b slots alias them
        for dct in (col, inner):
            dct["Ua"] = dct["Ub"] = dct.pop("U")
            dct["Ta"] = dct["Tb"] = dct.pop("T")
    eye_d = _cached_eye(d, dtype, dev)
    Ed, Md = E * d, M * d
    # (B, E*d) element mask per component; all active: broadcast views of cached constants
    md = _const(1.0, dtype, dev).expand(B, Ed) if all_active else m.repeat_interleave(d, dim=1)
    Ga, Gb, Ta, Tb = col["Ua"], col["Ub"], col["Ta"], col["Tb"]
    if not all_active and premix is not None:  # inactive rows too (columns are zero already)
        Ga = Gb = Ga * md[:, :, None]
        Ta = Tb = Ta * md[:, :, None]
    elif not all_active:
        Ga, Gb, Ta, Tb = (x * md[:, :, None] for x in (Ga, Gb, Ta, Tb))
    c_diag = None
    curve_grad = None
    if boundary.is_space_curve:
        # single layer on the part that is not a rigid motion: the least-squares rigid motion
        # of the active elements reaches the points exactly, the rod spreads the rest
        C, Hpc, curve_grad = _rigid_split(boundary.centroids(), points, m)
    elif d == 2:  # no rigid-body rule: C = diag(1/2 on active elements) in the layout
        Hpc = _const(0.0, dtype, dev).expand(B, Md, Ed)  # zero (a broadcast view)
        c_diag = _const(0.5, dtype, dev).expand(B, Ed) if all_active else 0.5 * md
        if all_active:  # one shared matrix (a broadcast view, not B copies)
            C = _half_identity(E, d, layout, dtype, dev).expand(B, Ed, Ed)
        else:
            C = _layout_cols(torch.diag_embed(c_diag), d, layout)
    else:
        Hpc = torch.zeros(B, Md, Ed, dtype=dtype, device=dev)
        closed = boundary.scene_closed()
        rigid = closed & (d == 3)  # rigid-body rule: closed 3D meshes
        half = torch.where(rigid[:, None], 0.0, 0.5 * md)
        C = torch.diag_embed(half)
        c_diag = half
        if bool(rigid.any()):
            # H_kk = -sum_{j != k} H_kj (rows annihilate translations)
            ar = torch.arange(E, device=dev)
            r4 = rigid[:, None, None, None]
            for T in (Ta, Tb):
                T5 = T.view(B, E, d, E, d)
                old = T5[:, ar, :, ar, :].transpose(0, 1)  # (B, E, d, d)
                new = old - T5.sum(3)
                T5[:, ar, :, ar, :] = torch.where(r4, new, old).transpose(0, 1)
    if premix is not None:  # H = C + f (k Ta + Tb): C on the (written anew) diagonal
        _diagonal_entries(Ta, d, layout).add_(c_diag.reshape(B, E, d))
    Gpa, Gpb, Hpa, Hpb = inner["Ua"], inner["Ub"], inner["Ta"], inner["Tb"]
    if boundary.closed and all_active and not boundary.is_space_curve:
        # (every scene closed and whole: no per-scene mask to read) before the 3D interior
        # identity is imposed below
        _check_interior(Hpa, d, layout, -1.0 if premix is not None else -0.5)
    grads = {}
    if gradient:
        grads = dict(Gda=inner["dUa"], Gdb=inner["dUb"], Hda=inner["dTa"], Hdb=inner["dTb"])
        if curve_grad is not None:
            grads["Hdc"] = curve_grad
    if not boundary.is_space_curve and d == 3:
        # interior identity c = I held discretely on closed scenes: int T_a = int T_b = -I/2
        # (so int T = -I for every nu) and int dT/dxi = 0, the residual spread by area (in 2D
        # the closed forms satisfy it to round-off already: subtended angles sum to 2 pi)
        closed = boundary.scene_closed()
        if bool(closed.any()):
            w = boundary.sizes() * m
            w = w / w.sum(-1, keepdim=True)
            c = closed[:, None, None, None].to(dtype)

            def corrected(Hx, target):
                R = Hx.shape[1] // d
                H5 = Hx.reshape(B, R, d, E, d)
                res = target - H5.sum(3)  # (B, R, d, d)
                return (H5 + c[..., None] * res[:, :, :, None, :] * w[:, None, None, :, None]
                        ).reshape(Hx.shape)

            Hpa = corrected(Hpa, -0.5 * eye_d)
            Hpb = corrected(Hpb, -0.5 * eye_d)
            if gradient:
                grads["Hda"] = corrected(grads["Hda"], 0.0)
                grads["Hdb"] = corrected(grads["Hdb"], 0.0)
    fill = _const(0.0, dtype, dev).expand(B, Ed) if all_active else 1 - md
    RtR = None
    if regularization is not None:
        if regularizer == "identity":
            RtR = torch.diag_embed(md)
        else:
            pairs = boundary.adjacency()
            R = torch.zeros(B, pairs.shape[0], E, dtype=dtype, device=dev)
            pr = torch.arange(pairs.shape[0], device=dev)
            ok = (mask[:, pairs[:, 0]] & mask[:, pairs[:, 1]]).to(dtype)
            R[:, pr, pairs[:, 0]] = ok
            R[:, pr, pairs[:, 1]] = -ok
            RtR = torch.kron(R.transpose(1, 2) @ R, eye_d[None])
        # it acts on the column space: Q RtR Q^T (Q X = (X^T Q^T)^T)
        RtR = _layout_cols(_layout_cols(RtR, d, layout).mT, d, layout).mT.contiguous()
    mean_row = rigid_nodes = rigid_points = rigid_grad = None
    if (not (boundary.closed and all_active) and not boundary.is_space_curve
            and bool((partial := ~boundary.scene_closed()).any())):
        w = (m * partial[:, None].to(dtype)) / m.sum(-1, keepdim=True).clamp_min(1)  # (B, E)
        nw = (w[:, None, :] @ nodal.expand(B, -1, -1))[:, 0]  # (B, N): weights of the fit
        rigid_nodes, rigid_points, mean_row, rigid_grad = _rigid_fit(boundary.nodes, nw, points)
    cap, cap_safe = None, False
    if premix is not None and cap_check:  # screened out before the premix (no U_a alone)
        cap, cap_safe = bounds
    elif cap_check:
        cap, cap_safe = _capacity_screened(col["Ua"], boundary, layout, all_active)
    return JacobianParts(
        dim=d, plane=plane, alpha=None if regularization is None else float(regularization),
        Ga=Ga, Gb=Gb, C=C, Ha=Ta, Hb=Tb, Gpa=Gpa, Gpb=Gpb, Hpc=Hpc, Hpa=Hpa, Hpb=Hpb,
        fill=fill, RtR=RtR, capacity=cap, check_conditioning=check_conditioning,
        mean_row=mean_row, rigid_nodes=rigid_nodes, rigid_points=rigid_points,
        rigid_grad=rigid_grad if gradient else None, nodal=nodal, layout=layout, c_diag=c_diag, capacity_safe=cap_safe,
        has_fill=not all_active, nodal_cols=_nodal_cols(nodal, d, layout, avg if nodal is P else None),
        hpc_zero=d == 2 and not boundary.is_space_curve, premixed=premix is not None,
        **grads,
    )


def _layout_cols(M: Tensor, d: int, layout: str) -> Tensor:
    """(B, R, E*d) point-major columns -> ``layout`` columns (see :class:`JacobianParts`)."""
    if layout == "point":
        return M
    B, R, Ed = M.shape
    return M.reshape(B, R, Ed // d, d).transpose(2, 3).reshape(B, R, Ed)


_HALF_CACHE: dict = {}
_NODAL_CACHE: dict = {}
_CONST_CACHE: dict = {}


def _const(value: float, dtype, device) -> Tensor:
    """A 0-d constant (cached; shared: expand it, never write to it)."""
    key = (value, dtype, str(device))
    hit = _CONST_CACHE.get(key)
    if hit is None:
        with torch.inference_mode(False):  # cached: a normal tensor (see _caching)
            hit = _CONST_CACHE[key] = torch.tensor(value, dtype=dtype, device=device)
    return hit


def _check_interior(Hpa: Tensor, d: int, layout: str, inside: float) -> None:
    """Raise when an interior point of a closed boundary lies outside the body.

    The traction kernel integrated over a closed boundary (the double layer of a unit
    translation) is ``inside * I`` at a point of the body and 0 outside it (a point in a
    hole is outside), so its trace tells the two apart; the 2D closed forms give it to
    round-off, 3D quadrature closely (points too near the boundary are refused earlier).
    Outside points would otherwise get a zero displacement, silently.

    Args:
        Hpa: (B, M*d, E*d) interior rows of ``T_a`` (``inside`` = -1/2), or of the premixed
            ``f (k T_a + T_b)`` (``inside`` = -1), columns in ``layout``, of closed
            boundaries with every element active.
    """
    B, Md, Ed = Hpa.shape
    M = Md // d
    if layout == "point":  # columns [e, j]
        sums = Hpa.reshape(B, M, d, Ed // d, d).sum(3)
    else:  # columns [j, e]
        sums = Hpa.reshape(B, M, d, d, Ed // d).sum(-1)
    fraction = torch.diagonal(sums, dim1=-2, dim2=-1).sum(-1) / (d * inside)  # (B, M)
    outside = fraction < 0.5
    if bool(outside.any()):
        b, k = (int(i) for i in torch.nonzero(outside)[0])
        raise ShapeError(
            f"points: expected points inside the body, got point {k} of scene {b} outside "
            f"its closed boundary (or in a hole; or the boundary faces inward); the model "
            "holds for interior points only")


def _cached_eye(d: int, dtype, device) -> Tensor:
    """(d, d) identity (cached; shared, do not modify)."""
    key = ("eye", d, dtype, str(device))
    hit = _CONST_CACHE.get(key)
    if hit is None:
        with torch.inference_mode(False):
            hit = _CONST_CACHE[key] = torch.eye(d, dtype=dtype, device=device)
    return hit


def _nodal_cols(nodal: Tensor, d: int, layout: str, shared: Tensor | None) -> Tensor | None:
    """(B or 1, E*d, N*d) ``kron(nodal, I_d)`` with rows in ``layout``'s column order and
    point-major columns (mixed layout only); cached when ``nodal`` is ``shared[None]`` (the
    cached averaging matrix)."""
    if layout == "point":
        return None
    hit = None if shared is None else _NODAL_CACHE.get(id(shared))
    if hit is not None and hit[0] is shared:
        return hit[1]
    Bn, E, N = nodal.shape
    with torch.inference_mode(False):  # (cached when shared: a normal tensor, see _caching)
        K = nodal.new_zeros(Bn, d, E, N, d)
        for j in range(d):
            K[:, j, :, :, j] = nodal
        K = K.reshape(Bn, d * E, N * d)
    if shared is not None:
        if len(_NODAL_CACHE) > 64:
            _NODAL_CACHE.clear()
        _NODAL_CACHE[id(shared)] = (shared, K)
    return K


def _half_identity(E: int, d: int, layout: str, dtype, device) -> Tensor:
    """(1, E*d, E*d) the free term I/2 in ``layout`` (cached; shared, do not modify)."""
    key = (E, d, layout, dtype, str(device))
    hit = _HALF_CACHE.get(key)
    if hit is None:
        with torch.inference_mode(False):  # cached: a normal tensor (see _caching)
            eye = 0.5 * torch.eye(E * d, dtype=dtype, device=device)[None]
            hit = _layout_cols(eye, d, layout).contiguous()
        if len(_HALF_CACHE) > 64:
            _HALF_CACHE.clear()
        _HALF_CACHE[key] = hit
    return hit
