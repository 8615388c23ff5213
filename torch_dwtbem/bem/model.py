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

import contextlib
import dataclasses
import functools
import math
import numbers
import warnings
from typing import Literal

import torch
from torch import Tensor, nn

from .._checks import (
    ShapeError,
    as_float_tensor,
    check_finite,
    check_number,
    check_shape,
    check_solver_dtype,
)
from .._linalg import lu_factor_ex, solve
from . import segments2d
from .assembly import integrate_all
from .boundary import Boundary
from .distance import check_segment_clearance
from .kernels import effective_nu
from .segments2d import segment_parts

__all__ = ["BEM", "JacobianParts", "gap_fill_operator", "jacobian_parts", "local_rotation"]

Plane = Literal["strain", "stress"]
Regularizer = Literal["difference", "identity"]
Occlusion = Literal["fill", "drop"]


def _full_precision(fn):
    """Run ``fn`` with autocast off: the kernels and the solve keep the inputs' float32 or
    float64 (under a bfloat16 autocast A came back bfloat16, 0.2 % off, and d/dnu 1.5 %)."""
    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        on = [dev for dev in ("cpu", "cuda") if torch.is_autocast_enabled(dev)]
        if not on:
            return fn(*args, **kwargs)
        with contextlib.ExitStack() as stack:
            for dev in on:
                stack.enter_context(torch.autocast(dev, enabled=False))
            return fn(*args, **kwargs)
    return wrapper


def _validate_nu(nu, like: Tensor, batch: int | None = None) -> Tensor:
    """nu as a tensor on ``like``'s device, checked: a number or a () / (B,) tensor (B =
    ``batch`` when given) in [0, 0.5)."""
    if not isinstance(nu, Tensor):
        bad = isinstance(nu, (bool, str, bytes))
        if not bad:
            try:
                nu = torch.as_tensor(nu, dtype=like.dtype, device=like.device)
            except (TypeError, ValueError, RuntimeError):
                bad = True
        if bad:
            raise ShapeError(f"nu: expected a number or a tensor, got {type(nu).__name__} "
                             f"{nu!r}")
    if nu.is_complex() or nu.dtype == torch.bool:
        raise ShapeError(f"nu: expected real values, got {nu.dtype}")
    if nu.dim() > 1 or (batch is not None and nu.dim() == 1 and nu.shape[0] not in (1, batch)):
        want = "a scalar or (B,)" if batch is None else f"a scalar or (B,) = ({batch},)"
        raise ShapeError(f"nu: expected {want}, got {tuple(nu.shape)}")
    v = nu.detach()
    if v.numel() == 1:  # one host read instead of three reductions
        x = float(v)
        ok = 0 <= x < 0.5  # also False for NaN
    else:
        ok = bool(((v >= 0) & (v < 0.5)).all())
    if not ok:
        raise ValueError(f"nu: expected Poisson's ratio in [0, 0.5), got {v.cpu().tolist()}")
    # (checked where it is) a tensor nu keeps its dtype and autograd but goes to the
    # geometry's device: a CPU module's nu meets cuda parts in the premix factors
    return nu.to(device=like.device)


_SOLVE_CHUNK = 64  # scenes per batched solve in JacobianParts.jacobian
_NU_CONST: dict = {}


def _nu_consts(like: Tensor) -> tuple[Tensor, Tensor]:
    """(3,) [1, 1, 3] and [1, 2, 4] on ``like``'s device/dtype (cached)."""
    key = (like.dtype, str(like.device))
    hit = _NU_CONST.get(key)
    if hit is None:
        with torch.inference_mode(False):  # cached: a normal tensor (see _caching)
            hit = tuple(torch.tensor(v, dtype=like.dtype, device=like.device)
                        for v in ([1.0, 1.0, 3.0], [1.0, 2.0, 4.0]))
        _NU_CONST[key] = hit
    return hit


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


def _premix_factors(nu: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """(3 - 4 nu, 1/(1-nu), 1 - 2 nu) as (B | 1, 1, 1) for plane-strain nu () or (B,), from
    one operation (nu * 2^k is exact: the same values as the separate expressions of
    :meth:`JacobianParts._operators`)."""
    nu_r = nu.reshape(-1, 1, 1)
    base, mult = _nu_consts(nu_r)
    c = torch.addcmul(base, nu_r[..., None], mult, value=-1)
    return c[..., 2], torch.reciprocal(c[..., 0]), c[..., 1]


# reusable (G, pivots, info) buffers of JacobianParts._jacobian_inplace, by (B, E*d, dtype,
# device); taken out while in use (a concurrent call finds none and allocates)
_SCRATCH: dict = {}


@dataclasses.dataclass(frozen=True, eq=False)
class JacobianParts:
    """nu-independent pre-integrated pieces of A(nu) for one batch of geometries (mu = 1).

    Element space (E elements, d components, point-major): ``G = [(3-4nu) Ga + Gb]/(1-nu)``
    (B, E*d, E*d); ``H = C + [(1-2nu) Ha + Hb]/(1-nu)`` (B, E*d, E*d); interior rows ``G_p``
    (B, M*d, E*d) and ``H_p = Hpc + [(1-2nu) Hpa + Hpb]/(1-nu)`` (B, M*d, E*d); optional
    gradient rows (B, M*d*d, E*d) ordered [m, i, k] for du_i/dx_k. ``nodal`` (B or 1, E, N)
    maps nodal values to element values (the mean of the element's nodes, composed with the
    gap fill-in of occluded scenes), so ``A = (G_p G^-1 H - H_p) kron(nodal, I_d)``. nu here
    is the plane-strain value (plane stress converts in :meth:`jacobian`).

    Column ordering (``layout``): "point" is point-major as above; "mixed" (2D polylines) has
    the element-space **columns** of every matrix (G, H, G_p, H_p, C, RtR, gradient rows)
    component-major [j, e] while the rows stay point-major. That is A' = A Q^T for the column
    permutation Q (G' = G Q^T, H' = H Q^T: G_p' G'^-1 H' = G_p G^-1 H Q^T), so the solve is the
    same; :meth:`jacobian` returns the point-major A either way. ``c_diag`` (B, E*d), when
    given, is C as a diagonal in that layout (C = diag(c_diag) Q^T), used instead of a matmul.
    ``capacity_safe``: every scene's capacity was screened out of the degenerate band for all
    nu (the per-call check is skipped); ``has_fill``: ``fill`` has a nonzero entry (None:
    look); ``nodal_cols`` (B or 1, E*d, N*d): element columns of this layout to point-major
    nodal columns, i.e. ``nodal`` as one matrix (optional: a matmul instead of reshapes).
    ``premixed`` (internal to :meth:`BEM.jacobian`, valid for its nu only): ``Ga``/``Gpa``
    hold G and G_p without 1/(1-nu), ``Ha``/``Hpa`` hold the whole H (C included) and H_p;
    the b fields alias them.
    """

    dim: int
    plane: str
    alpha: float | None
    Ga: Tensor
    Gb: Tensor
    C: Tensor
    Ha: Tensor
    Hb: Tensor
    Gpa: Tensor
    Gpb: Tensor
    Hpc: Tensor
    Hpa: Tensor
    Hpb: Tensor
    fill: Tensor
    RtR: Tensor | None
    capacity: Tensor | None
    Gda: Tensor | None = None
    Gdb: Tensor | None = None
    Hda: Tensor | None = None
    Hdb: Tensor | None = None
    Hdc: Tensor | None = None
    check_conditioning: bool = True
    mean_row: Tensor | None = None
    rigid_nodes: Tensor | None = None
    rigid_points: Tensor | None = None
    rigid_grad: Tensor | None = None
    nodal: Tensor | None = None
    layout: str = "point"
    c_diag: Tensor | None = None
    capacity_safe: bool = False
    has_fill: bool | None = None
    nodal_cols: Tensor | None = None
    hpc_zero: bool = False
    premixed: bool = False

    @property
    def batch_size(self) -> int:
        return self.Ga.shape[0]

    def to(self, *args, **kwargs) -> JacobianParts:
        """Move/cast every tensor (``.to(device, dtype)``)."""
        changes = {
            f.name: getattr(self, f.name).to(*args, **kwargs)
            for f in dataclasses.fields(self)
            if isinstance(getattr(self, f.name), Tensor)
        }
        return dataclasses.replace(self, **changes)

    def select(self, scenes: Tensor) -> JacobianParts:
        """The parts of scenes ``scenes`` (n,) int64 of this batch (fields shared by the
        batch, of leading size 1, stay shared)."""
        B = self.batch_size
        raw = torch.as_tensor(scenes)
        if raw.is_floating_point() or raw.is_complex() or raw.dtype == torch.bool:
            raise ShapeError(f"scenes: expected integer scene indices, got {raw.dtype}")
        scenes = raw.to(dtype=torch.long, device=self.Ga.device).reshape(-1)
        if scenes.numel() and not bool(((scenes >= 0) & (scenes < B)).all()):
            raise ShapeError(f"scenes: expected indices in [0, {B}), got {scenes.tolist()}")
        changes = {}
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if B > 1 and isinstance(v, Tensor) and v.dim() > 0 and v.shape[0] == B:
                changes[f.name] = v.index_select(0, scenes)
        return dataclasses.replace(self, **changes)

    def _operators(self, nu: Tensor):
        """nu (plane strain), 1/(1-nu), G, H, G_p, H_p; G and G_p are returned **without**
        their common factor 1/(1-nu) (it cancels in G_p G^-1), and H = None: use :meth:`_sh`."""
        nu = effective_nu(nu, self.plane)
        nu = nu.reshape(-1, 1, 1)
        f = 1 / (1 - nu)
        s = 3 - 4 * nu
        G = torch.addcmul(self.Gb, self.Ga, s.expand(self.Ga.shape[0], 1, 1))
        if self.has_fill if self.has_fill is not None else bool(self.fill.any()):
            diag = self._diagonal(G)
            scale = (diag.abs() * (1 - self.fill)).sum(-1) / (1 - self.fill).sum(-1).clamp_min(1)
            G = G + self._cols(torch.diag_embed(self.fill * scale.detach()[:, None]))
        Gp = torch.addcmul(self.Gpb, self.Gpa, s)
        Hp = self.Hpc + f * torch.addcmul(self.Hpb, self.Hpa, 1 - 2 * nu)
        return nu, f, G, None, Gp, Hp

    def _cols(self, M: Tensor) -> Tensor:
        """(B, R, E*d) point-major columns [e, j] -> this layout's columns."""
        if self.layout == "point":
            return M
        B, R, Ed = M.shape
        d = self.dim
        return M.reshape(B, R, Ed // d, d).transpose(2, 3).reshape(B, R, Ed)

    def _diagonal(self, G: Tensor) -> Tensor:
        """(B, E*d) entries G[(e, i), (e, i)] of a square element-space matrix (rows
        point-major, columns in this layout)."""
        if self.layout == "point":
            return torch.diagonal(G, dim1=-2, dim2=-1)
        B, Ed, _ = G.shape
        d = self.dim
        G5 = G.reshape(B, Ed // d, d, d, Ed // d)  # [b, e, i, j, e']
        return G5.diagonal(0, 1, 4).diagonal(0, 1, 2).reshape(B, Ed)

    def _sh(self, S: Tensor, nu: Tensor, f: Tensor, k: Tensor | None = None) -> Tensor:
        """S @ H with H = C + f [(1-2nu) Ha + Hb], without forming H (``k``: 1 - 2 nu when
        the caller has it)."""
        SC = S @ self.C if self.c_diag is None else self._cols(S * self.c_diag[:, None, :])
        if k is None:
            k = 1 - 2 * nu
        return SC + f * torch.addcmul(torch.bmm(S, self.Hb), torch.bmm(S, self.Ha), k)

    def _apply(self, nu, rows: Tensor, G: Tensor) -> Tensor:
        """rows (B, R, E*d) -> rows S with S = G^-1 (or the regularised pseudo-inverse) G^T."""
        # X G = rows solved as G^T X^T = rows^T: G^T is a column-major view, so LAPACK gets it
        # without the copy that ``left=False`` makes (2x faster for batches of small systems)
        if self.alpha is None:
            return solve(G.mT, rows.mT).mT
        lam = self.alpha * torch.linalg.matrix_norm(G, ord=2) ** 2
        Gt = G.transpose(-1, -2)
        M = Gt @ G + lam[:, None, None] * self.RtR
        return solve(M.mT, rows.mT).mT @ Gt

    def _check(self, nu: Tensor) -> None:
        if (not self.check_conditioning or self.capacity is None or self.alpha is not None
                or self.capacity_safe):
            return
        nu_e = effective_nu(nu.detach(), self.plane).reshape(-1)
        r_deg = torch.exp(1 / (2 * (3 - 4 * nu_e)))
        ratio = torch.log(self.capacity / r_deg).abs()
        if bool((ratio < 0.1).any()):
            b = int(torch.argmin(ratio))
            raise ValueError(
                "G is ill-conditioned (2D degenerate scale): the boundary's logarithmic capacity "
                f"{float(self.capacity[b]):.4g} (scene {b}) is within 10 % of "
                f"exp(1/(2(3-4nu))) = {float(r_deg[b % r_deg.numel()]):.4g} length units. Work in "
                "metres or pixels (physical units) and do not normalise 2D geometry to unit size; "
                "rescaling the coordinates (e.g. x 10) fixes it, A is scale invariant otherwise"
            )

    def _to_nodes(self, M: Tensor) -> Tensor:
        """(B, R, E*d) element columns (this layout) -> (B, R, N*d) point-major nodal
        columns."""
        B, R, Ed = M.shape
        d = self.dim
        K = self.nodal_cols
        if K is not None:
            if K.shape[0] == 1:  # shared: one GEMM over all rows
                return torch.mm(M.reshape(B * R, Ed), K[0]).reshape(B, R, -1)
            return M @ K
        if self.layout == "point":
            Mt = M.reshape(B, R, Ed // d, d).transpose(2, 3)  # (B, R, d, E)
        else:
            Mt = M.reshape(B, R, d, Ed // d)
        if self.nodal is not None:
            Mt = Mt @ self.nodal.expand(B, -1, -1)[:, None]
        elif self.layout == "point":
            return M
        return Mt.transpose(2, 3).reshape(B, R, -1)

    @_full_precision
    def jacobian(self, nu) -> Tensor:
        """A(nu): (B, M*d, N*d), differentiable in nu; one solve, no quadrature.

        Args:
            nu: scalar or (B,) tensor (or float) in [0, 0.5).
        """
        nu = _validate_nu(nu, self.Ga, self.batch_size)
        self._check(nu)
        B = self.batch_size
        if B <= _SOLVE_CHUNK:
            A = self._jacobian(nu)
        else:  # chunks of scenes: G and its LU stay in cache (and need no fresh large buffers)
            per_scene = nu.dim() == 1 and nu.shape[0] == B
            A = torch.cat([
                self._batch_slice(s, s + _SOLVE_CHUNK)._jacobian(
                    nu[s:s + _SOLVE_CHUNK] if per_scene else nu)
                for s in range(0, B, _SOLVE_CHUNK)
            ])
        # a NaN or inf entry makes the sum non-finite (finite entries of A cannot overflow it)
        if not math.isfinite(float(A.detach().sum())):
            raise ValueError("A: the solve produced NaN/inf; G is singular for this geometry and nu")
        return A

    def _jacobian(self, nu: Tensor) -> Tensor:
        if self.premixed:
            return self._jacobian_premixed(nu)
        if self.alpha is None and not self._needs_graph(nu):
            A = self._jacobian_inplace(nu)
            if A is not None:
                return A
        nu_r, f, G, _, Gp, Hp = self._operators(nu)
        A = self._to_nodes(self._sh(self._apply(nu, Gp, G), nu_r, f) - Hp)
        return self._translation_fix(A)

    @property
    def nodal_width(self) -> int:
        """N*d: the columns of A (the nodal displacements it takes)."""
        if self.nodal_cols is not None:
            return int(self.nodal_cols.shape[-1])
        if self.nodal is not None:
            return int(self.nodal.shape[-1]) * self.dim
        return int(self.Ga.shape[-1])

    def _needs_graph(self, nu: Tensor) -> bool:
        """True when A must keep a graph: then the in-place path's scratch G, which autograd
        would save for the backward and the next call overwrite, is not used. Any part counts
        (the points' rows alone need it too: with only the points requiring a gradient, a
        second call broke the first one's backward)."""
        if not torch.is_grad_enabled():
            return False
        return nu.requires_grad or any(
            isinstance(v, Tensor) and v.requires_grad
            for v in (getattr(self, f.name) for f in dataclasses.fields(self)))

    def _jacobian_inplace(self, nu: Tensor) -> Tensor | None:
        """:meth:`_jacobian` without autograd and regularisation, the same operations on
        reused buffers: G is formed in a scratch buffer and LU-factored in place (instead of a
        fresh (64, 64, 64) G per solve chunk and the LU's copy of it; the factorisation and
        the triangular solves are those of ``torch.linalg.solve(G.mT, rows.mT)``, which
        factors ``G.mT`` as given). None when G is singular (the caller's path raises)."""
        nu_r = effective_nu(nu, self.plane).reshape(-1, 1, 1)
        s, f, k = _premix_factors(nu_r)
        B = self.batch_size
        key, bufs = self._scratch()
        G, piv, info = bufs
        try:
            torch.addcmul(self.Gb, self.Ga, s.expand(B, 1, 1), out=G)
            if self.has_fill if self.has_fill is not None else bool(self.fill.any()):
                self._fill_diagonal(G)
            Gp = torch.addcmul(self.Gpb, self.Gpa, s)
            Hp = f * torch.addcmul(self.Hpb, self.Hpa, k)
            if not self.hpc_zero:
                Hp = self.Hpc + Hp
            Gt = G.mT  # column-major: factored where it lies (LU is the input, no copy)
            lu_factor_ex(Gt, out=(Gt, piv, info))
            if bool(info.any()):
                return None
            S = torch.linalg.lu_solve(Gt, piv, Gp.mT).mT
            A = self._to_nodes(self._sh(S, nu_r, f, k) - Hp)
        finally:
            self._unscratch(key, bufs)
        return self._translation_fix(A)

    def _scratch(self):
        """(G (B, E*d, E*d), pivots, info) buffers, taken out of :data:`_SCRATCH` (give them
        back with :meth:`_unscratch`)."""
        B, Ed, _ = self.Ga.shape
        key = (B, Ed, self.Ga.dtype, self.Ga.device)
        bufs = _SCRATCH.pop(key, None)
        if bufs is None:
            with torch.inference_mode(False):  # kept for later calls (see _caching)
                bufs = (self.Ga.new_empty(B, Ed, Ed),
                        torch.empty(B, Ed, dtype=torch.int32, device=self.Ga.device),
                        torch.empty(B, dtype=torch.int32, device=self.Ga.device))
        return key, bufs

    @staticmethod
    def _unscratch(key, bufs) -> None:
        if len(_SCRATCH) > 8:
            _SCRATCH.clear()
        _SCRATCH[key] = bufs

    def _fill_diagonal(self, G: Tensor, fill: Tensor | None = None) -> None:
        """The diagonal fill of :meth:`_operators` (hidden elements' rows), in place; ``fill``
        (G's batch, E*d): this parts' ``fill`` repeated for a larger batch of G (None: it)."""
        fill = self.fill if fill is None else fill
        diag = self._diagonal(G)
        keep = 1 - fill
        scale = (diag.abs() * keep).sum(-1) / keep.sum(-1).clamp_min(1)
        view = _diagonal_entries(G, self.dim, self.layout)
        view.add_((fill * scale.detach()[:, None]).reshape(view.shape))

    def _jacobian_premixed(self, nu: Tensor) -> Tensor:
        """:meth:`_jacobian_inplace` of ``premixed`` parts (for the nu they were mixed with,
        which is not needed again): G is a copy of the premixed rows ``Ga`` (the values
        ``addcmul(Gb, Ga, s)`` gives), H = ``Ha`` and H_p = ``Hpa`` are whole, so
        ``S H - H_p`` is one ``baddbmm``."""
        key, (G, piv, info) = self._scratch()
        fill = self.has_fill if self.has_fill is not None else bool(self.fill.any())
        try:
            G.copy_(self.Ga)
            if fill:
                self._fill_diagonal(G)
            Hp = self.Hpa if self.hpc_zero else self.Hpc + self.Hpa
            Gt = G.mT
            lu_factor_ex(Gt, out=(Gt, piv, info))
            if bool(info.any()):  # singular: linalg.solve's error, on the same G
                G.copy_(self.Ga)
                if fill:
                    self._fill_diagonal(G)
                solve(G.mT, self.Gpa.mT)
            S = torch.linalg.lu_solve(Gt, piv, self.Gpa.mT).mT
            A = self._to_nodes(torch.baddbmm(Hp, S, self.Ha, beta=-1))  # S H - H_p
        finally:
            self._unscratch(key, (G, piv, info))
        return self._translation_fix(A)

    def _batch_slice(self, lo: int, hi: int) -> JacobianParts:
        """Scenes lo:hi (tensors with a leading batch dimension are sliced, shared ones kept)."""
        B = self.batch_size
        changes = {
            f.name: getattr(self, f.name)[lo:hi]
            for f in dataclasses.fields(self)
            if isinstance(getattr(self, f.name), Tensor) and getattr(self, f.name).dim() > 0
            and getattr(self, f.name).shape[0] == B
        }
        return dataclasses.replace(self, **changes)

    def _rigid_bases(self, Md: int, Nd: int, like: Tensor) -> tuple[Tensor, Tensor]:
        """(rigid motions at the nodes (B | 1, N*d, k), at the points (B | 1, M*d, k)):
        ``rigid_nodes`` / ``rigid_points``, or translations alone (k = d) for parts made with
        a ``mean_row`` only."""
        if self.rigid_nodes is not None:
            return self.rigid_nodes, self.rigid_points
        eye = torch.eye(self.dim, dtype=like.dtype, device=like.device)
        return eye.repeat(Nd // self.dim, 1), eye.repeat(Md // self.dim, 1)

    def _translation_fix(self, A: Tensor) -> Tensor:
        # open boundaries (and occluded scenes with occlusion="drop"): u_int = R_p c + A (u - R c),
        # c = mean_row u the least-squares rigid motion of the boundary nodes (R its basis at
        # the nodes, R_p at the points), so rigid motions are carried exactly
        if self.mean_row is None:
            return A
        B, Md, Nd = A.shape
        rigid_n, rigid_m = self._rigid_bases(Md, Nd, A)
        return A + ((rigid_m - A @ rigid_n) @ self.mean_row)

    @_full_precision
    def gradient_operator(self, nu) -> Tensor:
        """(B, M*d*d, N*d) maps nodal displacements to du_i/dx_k at the points, rows [m, i, k]."""
        if self.Gda is None:
            raise ValueError("JacobianParts: built without gradient=True")
        nu = _validate_nu(nu, self.Ga, self.batch_size)
        self._check(nu)
        nu_r, f, G, _, _, _ = self._operators(nu)
        Gd = (3 - 4 * nu_r) * self.Gda + self.Gdb  # the common 1/(1-nu) cancels with G's
        Hd = f * ((1 - 2 * nu_r) * self.Hda + self.Hdb)
        if self.Hdc is not None:  # space curves: the rigid rotation's (constant) gradient
            Hd = Hd + self.Hdc
        D = self._to_nodes(self._sh(self._apply(nu, Gd, G), nu_r, f) - Hd)
        if self.mean_row is not None:  # the rigid part's gradient: zero for translations
            rigid_n, _ = self._rigid_bases(1, D.shape[-1], D)
            D = D - (D @ rigid_n) @ self.mean_row
            if self.rigid_grad is not None:
                D = D + self.rigid_grad @ self.mean_row
        return D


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


def _visible_nodes(bnd: Boundary) -> Tensor:
    """(B, N) bool: node touches at least one active element."""
    B, N = bnd.batch_size, bnd.num_nodes
    k = bnd.elements.shape[1]
    cnt = torch.zeros(B, N, dtype=bnd.nodes.dtype, device=bnd.nodes.device)
    src = bnd.element_mask.to(cnt.dtype)
    for c in range(k):
        cnt.index_add_(1, bnd.elements[:, c], src)
    return cnt > 0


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
    lam, V = torch.linalg.eigh(C)
    keep = lam > rcond * lam[:, -1:].clamp_min(torch.finfo(dtype).tiny)
    inv = torch.where(keep, 1 / torch.where(keep, lam, 1.0), 0.0)
    Cp = (V * inv[:, None, :]) @ V.transpose(-1, -2)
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


def _diagonal_entries(M: Tensor, d: int, layout: str) -> Tensor:
    """The entries M[(e, i), (e, i)] of a (B, E*d, E*d) element-space matrix (rows
    point-major, columns in ``layout``) as a view: (B, E*d) ("point") or (B, E, d)."""
    if layout == "point":
        return torch.diagonal(M, dim1=-2, dim2=-1)
    B, Ed, _ = M.shape
    return M.view(B, Ed // d, d, d, Ed // d).diagonal(0, 1, 4).diagonal(0, 1, 2)


def _layout_cols(M: Tensor, d: int, layout: str) -> Tensor:
    """(B, R, E*d) point-major columns -> ``layout`` columns (see :class:`JacobianParts`)."""
    if layout == "point":
        return M
    B, R, Ed = M.shape
    return M.reshape(B, R, Ed // d, d).transpose(2, 3).reshape(B, R, Ed)


_HALF_CACHE: dict = {}
_NODAL_CACHE: dict = {}
_CONST_CACHE: dict = {}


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
        elif not isinstance(nu, Tensor):  # a Python number: in the geometry's dtype, exactly
            if isinstance(nu, (bool, str, bytes)) or not isinstance(nu, numbers.Real):
                raise ShapeError(f"nu: expected a number, a tensor or None, got "
                                 f"{type(nu).__name__} {nu!r}")
            nu = torch.tensor(float(nu), dtype=boundary.nodes.dtype, device=boundary.nodes.device)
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
        nu_s = f"{float(nu):.4g}" if nu.dim() == 0 else f"shape {tuple(nu.shape)}"
        return (
            f"nu={nu_s}, learnable={self.learnable}, regularization={self.regularization}, "
            f"regularizer={self.regularizer!r}, plane={self.plane!r}, occlusion={self.occlusion!r}"
        )
