"""The stiffness-free deformation Jacobian A(nu) and the :class:`BEM` module (method.md section 5).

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
import warnings
from typing import Literal

import torch
from torch import Tensor, nn

from .._checks import (
    ShapeError,
    as_float_tensor,
    as_tensor_argument,
    check_finite,
    check_number,
    check_shape,
    check_solver_dtype,
)
from .._linalg import solve
from . import segments2d
from .assembly import integrate_all
from .boundary import Boundary
from .distance import check_segment_clearance
from .fill import _check_fill_geometry, gap_fill_operator
from .kernels import effective_nu
from .parts import (
    JacobianParts,
    _diagonal_entries,
    _full_precision,
    _premix_factors,
    _validate_nu,
)
from .rigid import _rigid_fit, _rigid_split
from .segments2d import segment_parts

__all__ = ["BEM", "jacobian_parts", "local_rotation"]

Plane = Literal["strain", "stress"]
Regularizer = Literal["difference", "identity"]
Occlusion = Literal["fill", "drop"]


_PIPELINE_SCENES = 64  # about this many scenes per chunk of BEM.jacobian's 2D pipeline


def _pipeline_chunk(boundary: Boundary, points) -> int | None:
    """Scenes per chunk of :meth:`BEM.jacobian` for a large, fully visible batch of 2D
    polylines (None: one pass): a whole multiple of the closed forms' chunk."""
    B = boundary.batch_size
    if (B <= _PIPELINE_SCENES or boundary.kind != "polyline" or boundary.dim != 2
            or not isinstance(points, Tensor) or points.dim() != 3
            or points.shape[0] != B or points.shape[2] != 2 or not boundary.all_active()):
        return None
    E = boundary.num_elements
    per = max(1, segments2d._PREMIX_PAIRS // max(1, (E + points.shape[1]) * E))
    chunk = per * max(1, _PIPELINE_SCENES // per)
    return chunk if chunk < B else None


def _scene_slice(bnd: Boundary, lo: int, hi: int) -> Boundary:
    """Scenes lo:hi of a Boundary (shared topology; a known all-active mask stays known)."""
    sub = dataclasses.replace(bnd, nodes=bnd.nodes[lo:hi], element_mask=bnd.element_mask[lo:hi],
                              orientation=bnd.orientation[lo:hi])
    if bnd.all_active():
        sub.__dict__["_all_active"] = sub.element_mask._version
    kept = bnd.__dict__.get("_element_nodes")
    if kept is not None and kept[0] == bnd.nodes._version:  # the kept geometry, sliced
        X = kept[1][lo:hi]
        sub.__dict__["_element_nodes"] = (sub.nodes._version, X)
        geo = bnd.__dict__.get("_segment_geometry_cache")
        if geo is not None and geo[0] is kept[1]:
            sub.__dict__["_segment_geometry_cache"] = (X, tuple(v[lo:hi] for v in geo[1]))
        cf = bnd.__dict__.get("_segment_coefficients")  # the closed forms' coefficients
        if (cf is not None and cf[0] is kept[1] and cf[1] is bnd.orientation
                and cf[2] == bnd.orientation._version):
            o = sub.orientation
            sub.__dict__["_segment_coefficients"] = (X, o, o._version, cf[3][:, lo:hi])
    return sub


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


# d nu / d raw_nu below this (nu under 5e-5 or within 2.5e-5 of 0.5) warns for a learnable nu
_SATURATED_SLOPE = 5e-5


def _below_half(dtype: torch.dtype) -> float:
    """The largest value below 0.5 in ``dtype``: a learnable nu, 0.5 sigmoid(raw), rounds to
    0.5 itself in float32 once raw passes ~17 (an optimiser step can take it there)."""
    return 0.5 - torch.finfo(dtype).eps / 2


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


def _checked_displacement(displacement, B: int, N: int, d: int) -> Tensor:
    """Nodal displacements (B, N, d) as a real floating tensor with finite values (arrays
    converted; complex refused: a cast would drop the imaginary part with only a warning)."""
    if not isinstance(displacement, Tensor) or displacement.is_complex():
        displacement = as_float_tensor(displacement, "displacement")
    check_shape(displacement, [B, N, d], "displacement")
    check_finite(displacement, "displacement")
    return displacement


def local_rotation(gradient: Tensor) -> Tensor:
    """Half the curl of a displacement gradient ``du_i/dx_k`` (..., d, d): (...,) in 2D (the
    counter-clockwise angle, rad, for small displacements), (..., 3) in 3D (axis-angle)."""
    g = gradient
    if g.shape[-1] == 2:
        return 0.5 * (g[..., 1, 0] - g[..., 0, 1])
    return 0.5 * torch.stack(
        [g[..., 2, 1] - g[..., 1, 2], g[..., 0, 2] - g[..., 2, 0], g[..., 1, 0] - g[..., 0, 1]], -1
    )


class BEM(nn.Module):
    """Boundary element model of a linear elastic body: the stiffness-free Jacobian A(nu).

    Args:
        nu: initial Poisson's ratio in [0, 0.5): a float (one for all scenes, parameter shape
            ()) or a (B,) tensor (one per scene).
        learnable: nu = 0.5 sigmoid(raw) with raw an ``nn.Parameter``; False stores nu as a
            buffer.
        regularization: None (plain Dirichlet solve) or alpha > 0 (lambda = alpha
            sigma_max(G)^2).
        regularizer: "difference" (traction differences between neighbouring elements) or
            "identity".
        plane: "strain" or "stress" (2D; nu -> nu / (1 + nu)).
        curve_radius: rod radius for 3D curves (length units); None = 0.1 x mean segment.
        check_conditioning: raise on the 2D degenerate scale.
        occlusion: how masked-out (occluded) elements are treated. "fill" (default) keeps the
            whole boundary geometry (hidden node positions must be plausible, e.g. the
            interpolated fill-in of :class:`~torch_dwtbem.signals.ShapeSignal`) and fills the
            hidden nodes' displacements from the visible ones (:func:`gap_fill_operator`:
            least-squares affine field + residual interpolated along the boundary across the
            gap), i.e. ``A_partial = A_full @ kron(F, I)``: hidden nodes get zero columns, and
            rigid motions and uniform scalings of the visible part are filled in exactly (A
            then carries them as on a whole boundary: translations exactly, rotations and
            scalings to O(element size)).
            "drop" removes the hidden elements from the problem (see the module docstring).

    Example:
        >>> import math
        >>> th = torch.arange(32, dtype=torch.float64) * (2 * math.pi / 32)
        >>> ring = torch.stack([th.cos(), th.sin()], -1)[None] * 40.0
        >>> bem = BEM(nu=0.4)
        >>> A = bem.jacobian(Boundary.polyline(ring, True), torch.zeros(1, 3, 2, dtype=torch.float64))
        >>> A.shape
        torch.Size([1, 6, 64])
    """

    def __init__(
        self,
        nu=0.4,
        *,
        learnable: bool = True,
        regularization: float | None = None,
        regularizer: Regularizer = "difference",
        plane: Plane = "strain",
        curve_radius: float | None = None,
        check_conditioning: bool = True,
        occlusion: Occlusion = "fill",
    ) -> None:
        super().__init__()
        if occlusion not in ("fill", "drop"):
            raise ValueError(f"occlusion: expected 'fill' or 'drop', got {occlusion!r}")
        self.occlusion = occlusion
        try:
            if isinstance(nu, (str, bytes, bool)):
                raise TypeError
            nu_t = torch.as_tensor(nu, dtype=torch.float64)
        except (TypeError, ValueError, RuntimeError):
            raise ShapeError(f"nu: expected a float or a (B,) tensor, got {nu!r}") from None
        _validate_nu(nu_t, nu_t)
        effective_nu(0.0, plane)
        _check_regularization(regularization)
        if regularizer not in ("difference", "identity"):
            raise ValueError(f"regularizer: expected 'difference' or 'identity', got {regularizer!r}")
        self.learnable = bool(learnable)
        self.regularization = regularization
        self.regularizer = regularizer
        self.plane = plane
        if curve_radius is not None:
            check_number(curve_radius, "curve_radius", "None or a number > 0", lambda v: v > 0)
        self.curve_radius = curve_radius
        self.check_conditioning = check_conditioning
        if self.learnable:
            x = (2 * nu_t).clamp(1e-12, 1 - 1e-12)
            self.raw_nu = nn.Parameter(torch.log(x) - torch.log1p(-x))
            sig = torch.sigmoid(self.raw_nu.detach())
            slope = float((0.5 * sig * (1 - sig)).min())  # d nu / d raw_nu
            if slope < _SATURATED_SLOPE:
                lo, hi = float(nu_t.min()), float(nu_t.max())
                what = f"{lo:.3g}" if lo == hi else f"in [{lo:.3g}, {hi:.3g}]"
                warnings.warn(
                    f"BEM: a learnable nu {what} sits where the sigmoid is flat (d nu / d "
                    f"raw_nu = {slope:.1e}): gradient "
                    f"steps barely move it (Adam from nu = 0 never does). Start inside "
                    f"[1e-4, 0.4999] to fit it by gradient; the nu setter and PoissonEstimator "
                    f"are not affected", stacklevel=2)
        else:
            self.register_buffer("nu_value", nu_t.clone())

    def __getstate__(self) -> dict:
        """Pickling, ``copy.deepcopy`` and ``torch.save`` leave the scratch workspace of the
        last call behind (buffers of its size, up to tens of MB; a copy makes its own)."""
        state = dict(self.__dict__)
        state.pop("_workspace", None)
        return state

    def _apply(self, fn, recurse=True):
        # .half() / .bfloat16() (or .to() a half dtype): refused before anything moves. The
        # BEM computes in float32 or float64; a bfloat16 nu of 0.4999 became 0.496 and A
        # 1.2 % off without a word
        probe = fn(torch.zeros((), dtype=torch.float64))
        if isinstance(probe, Tensor) and probe.dtype in (torch.float16, torch.bfloat16):
            raise ShapeError(f"BEM: expected float32 or float64 parameters, got a move to "
                             f"{probe.dtype} (the BEM computes in float32 or float64: use "
                             ".float() or .double())")
        return super()._apply(fn, recurse)

    def _load_from_state_dict(self, state_dict, prefix, local_metadata, strict, missing_keys,
                              unexpected_keys, error_msgs):
        # a fixed nu is stored as is: one outside [0, 0.5) was loaded and clamped without a
        # word (a learnable raw_nu maps into (0, 0.5) whatever its value, unless non-finite)
        for name in ("nu_value", "raw_nu"):
            value = state_dict.get(prefix + name)
            if not isinstance(value, Tensor) or value.is_meta:
                continue
            v = value.detach().double()
            bad = ~torch.isfinite(v) if name == "raw_nu" else ~((v >= 0) & (v < 0.5))
            if bool(bad.any()):
                want = "finite values" if name == "raw_nu" else "Poisson's ratio in [0, 0.5)"
                error_msgs.append(f"{prefix}{name}: expected {want}, got {v.tolist()}")
        super()._load_from_state_dict(state_dict, prefix, local_metadata, strict, missing_keys,
                                      unexpected_keys, error_msgs)

    @property
    def nu(self) -> Tensor:
        """Poisson's ratio, shape () or (B,), in (0, 0.5)."""
        if self.learnable:
            return (0.5 * torch.sigmoid(self.raw_nu)).clamp(max=_below_half(self.raw_nu.dtype))
        return self.nu_value

    @nu.setter
    def nu(self, value) -> None:
        value = _validate_nu(value, torch.empty((), dtype=torch.float64)).to(torch.float64)
        shape = (self.raw_nu if self.learnable else self.nu_value).shape
        if value.dim() and value.shape != shape:
            raise ShapeError(f"nu: expected () or {tuple(shape)} (the module's nu), got "
                             f"{tuple(value.shape)}; make a new BEM for another shape")
        with torch.no_grad():
            if self.learnable:
                # the logit in float64, as the constructor takes it (in float32, 2 nu for a
                # nu within 3e-8 of 0.5 rounded to 1 and wrote raw = inf)
                x = (2 * value).clamp(1e-12, 1 - 1e-12)
                raw = (torch.log(x) - torch.log1p(-x)).to(self.raw_nu)
                self.raw_nu.copy_(raw.expand_as(self.raw_nu))
            else:
                self.nu_value.copy_(value.to(self.nu_value).expand_as(self.nu_value))

    def precompute(self, boundary: Boundary, points: Tensor, *, gradient: bool = False) -> JacobianParts:
        """nu-independent pieces for this geometry: ``.jacobian(nu)`` then costs one solve."""
        return jacobian_parts(
            boundary, points, plane=self.plane, regularization=self.regularization,
            regularizer=self.regularizer, gradient=gradient, curve_radius=self.curve_radius,
            check_conditioning=self.check_conditioning, occlusion=self.occlusion,
        )

    def _nu_for(self, like: Tensor) -> Tensor:
        """The module's nu in ``like``'s dtype (below 0.5 there too)."""
        return self.nu.to(like.dtype).clamp(max=_below_half(like.dtype))

    @_full_precision
    def jacobian(self, boundary: Boundary, points: Tensor, *, nu: Tensor | float | None = None
                 ) -> Tensor:
        """A: (B, M*d, N*d), nodal displacement -> interior displacement, point-major
        (``A.view(B, M, d, N, d)``).

        Args:
            boundary: Boundary with nodes (B, N, d).
            points: (B, M, d) interior points.
            nu: Poisson's ratio to use instead of the module's, () or (B,) (for example
                the module's per-scene nu at a subset of its scenes); None: the module's.

        When no gradient is needed (``learnable=False`` or under ``torch.no_grad()``), the
        module keeps the 2D closed-form buffers between calls (about 4 x B x (E + M) x 4E
        floats) instead of allocating them anew: the parts never leave this call.
        """
        own = nu is None
        if own:
            nu = self.nu
        elif isinstance(nu, numbers.Real) and not isinstance(nu, bool):
            # a Python number: in the geometry's dtype, exactly
            nu = torch.tensor(float(nu), dtype=boundary.nodes.dtype, device=boundary.nodes.device)
        elif not isinstance(nu, Tensor):  # an array (a string or a bool: refused)
            if isinstance(nu, (bool, str, bytes)):
                raise ShapeError(f"nu: expected a number, a tensor or None, got "
                                 f"{type(nu).__name__} {nu!r}")
            nu = as_tensor_argument(nu, "nu", "a number, a tensor or None").to(
                dtype=boundary.nodes.dtype, device=boundary.nodes.device)
        if nu.dim() > 1 or (nu.dim() == 1 and nu.shape[0] not in (1, boundary.batch_size)):
            whose = " (the module's nu: make it with one nu or one per scene)" if own else ""
            raise ShapeError(f"nu: expected () or ({boundary.batch_size},){whose}, got "
                             f"{tuple(nu.shape)}")

        def nu_for(like: Tensor) -> Tensor:
            out = nu.to(device=like.device, dtype=like.dtype)
            # the module's own nu is below 0.5 in its dtype, and must stay so in like's
            return out.clamp(max=_below_half(like.dtype)) if own else out

        grads = torch.is_grad_enabled() and (
            nu.requires_grad or boundary.nodes.requires_grad
            or (isinstance(points, Tensor) and points.requires_grad))
        if grads:  # A keeps a graph through the parts: they must stay intact
            parts = self.precompute(boundary, points)
            return parts.jacobian(nu_for(parts.Ga))
        # the parts live only for this call: their 2D buffers are reused across calls (a
        # workspace borrowed from the module; a concurrent call gets none and allocates)
        ws = self.__dict__.pop("_workspace", None) or {}
        premix_nu = None
        if isinstance(boundary, Boundary) and self.regularization is None:
            premix_nu = nu_for(boundary.nodes)
            try:  # an invalid nu is left to the usual path (and its errors)
                _validate_nu(premix_nu, premix_nu)
            except ValueError:
                premix_nu = None
        try:
            chunk = _pipeline_chunk(boundary, points) if premix_nu is not None else None
            if chunk is None:
                return self._jacobian_nograd(boundary, points, ws, premix_nu, nu)
            # large batches: closed forms and solve per chunk of scenes in one workspace, so
            # the closed forms write and the solve reads cache-resident buffers (scenes are
            # independent, and the chunks are whole multiples of the closed forms' own
            # chunks: the same values)
            per_scene = premix_nu.dim() == 1 and premix_nu.shape[0] > 1
            B = boundary.batch_size
            try:
                # the points' clearance once for the batch (as each chunk would screen it),
                # the closed forms' coefficients too (kept: the chunks take slices)
                X = boundary.element_nodes()
                check_segment_clearance(points.to(boundary.nodes.dtype), boundary,
                                        segments2d._MIN_DISTANCE, X)
                segments2d._kept_coefficients(boundary, X, boundary.orientation)
                return torch.cat([
                    self._jacobian_nograd(_scene_slice(boundary, lo, lo + chunk),
                                          points[lo:lo + chunk], ws,
                                          premix_nu[lo:lo + chunk] if per_scene else premix_nu,
                                          clearance_checked=True)
                    for lo in range(0, B, chunk)
                ])
            except (ValueError, RuntimeError):  # the whole batch again: its errors name scenes
                return self._jacobian_nograd(boundary, points, ws, premix_nu, nu)
        finally:
            self.__dict__["_workspace"] = ws

    def _jacobian_nograd(self, boundary, points, ws: dict, premix_nu, nu: Tensor | None = None,
                         clearance_checked: bool = False) -> Tensor:
        parts = _jacobian_parts(
            boundary, points, plane=self.plane, regularization=self.regularization,
            regularizer=self.regularizer, gradient=False, curve_radius=self.curve_radius,
            check_conditioning=self.check_conditioning, occlusion=self.occlusion,
            workspace=ws, premix_nu=premix_nu, clearance_checked=clearance_checked,
        )
        # premix_nu: the call's nu in the parts' dtype (and this chunk's scenes)
        if premix_nu is not None:
            return parts.jacobian(premix_nu)
        return parts.jacobian((self.nu if nu is None else nu).to(parts.Ga.dtype))

    @_full_precision
    def forward(self, boundary: Boundary, displacement: Tensor, points: Tensor) -> Tensor:
        """Interior displacement (B, M, d) from nodal displacements ``displacement`` (B, N, d)."""
        B, N, d = boundary.nodes.shape
        displacement = _checked_displacement(displacement, B, N, d)
        A = self.jacobian(boundary, points)
        u = displacement.to(A.dtype).reshape(B, N * d, 1)
        return (A @ u).reshape(B, -1, d)

    @_full_precision
    def displacement_gradient(self, boundary: Boundary, displacement: Tensor, points: Tensor) -> Tensor:
        """du_i/dx_k at the points: (B, M, d, d) from nodal displacements (B, N, d)."""
        B, N, d = boundary.nodes.shape
        displacement = _checked_displacement(displacement, B, N, d)
        parts = self.precompute(boundary, points, gradient=True)
        D = parts.gradient_operator(self._nu_for(parts.Ga))
        u = displacement.to(D.dtype).reshape(B, N * d, 1)
        return (D @ u).reshape(B, -1, d, d)

    def rotation(self, boundary: Boundary, displacement: Tensor, points: Tensor) -> Tensor:
        """Local rotation (half the curl) of the displacement field at the points: (B, M) in 2D
        (counter-clockwise angle, rad, for small displacements), (B, M, 3) in 3D."""
        return local_rotation(self.displacement_gradient(boundary, displacement, points))

    def extra_repr(self) -> str:
        nu = self.nu.detach()
        if nu.is_meta:  # (no value to print)
            nu_s = "meta" if nu.dim() == 0 else f"shape {tuple(nu.shape)}, meta"
        else:
            nu_s = f"{float(nu):.4g}" if nu.dim() == 0 else f"shape {tuple(nu.shape)}"
        return (
            f"nu={nu_s}, learnable={self.learnable}, regularization={self.regularization}, "
            f"regularizer={self.regularizer!r}, plane={self.plane!r}, occlusion={self.occlusion!r}"
        )
