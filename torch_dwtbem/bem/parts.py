"""The nu-independent pre-integrated pieces of A(nu) and their one-solve evaluation.

:class:`JacobianParts` holds, for one batch of geometries (mu = 1), the matrices that are
affine in a function of nu (``G = [(3 - 4nu) G_a + G_b] / (1 - nu)`` and likewise ``H``, the
interior rows ``G_p``, ``H_p`` and optional gradient rows), so that
``A(nu) = G_p G^-1 H - H_p`` (in nodal columns) costs one batched solve and no quadrature,
and autograd gives dA/dnu. :func:`~torch_dwtbem.bem.system.jacobian_parts` builds them; the
system's documentation (:mod:`torch_dwtbem.bem.system`) explains the pieces.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import math

import torch
from torch import Tensor

from .._checks import ShapeError
from .._linalg import lu_factor_ex, solve
from .kernels import effective_nu

__all__ = ["JacobianParts"]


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


def _diagonal_entries(M: Tensor, d: int, layout: str) -> Tensor:
    """The entries M[(e, i), (e, i)] of a (B, E*d, E*d) element-space matrix (rows
    point-major, columns in ``layout``) as a view: (B, E*d) ("point") or (B, E, d)."""
    if layout == "point":
        return torch.diagonal(M, dim1=-2, dim2=-1)
    B, Ed, _ = M.shape
    return M.view(B, Ed // d, d, d, Ed // d).diagonal(0, 1, 4).diagonal(0, 1, 2)
