"""Least-squares Poisson's ratio from observed motion pairs: :func:`estimate_nu`, its
Chebyshev surrogate of nu -> A(nu) du and the bounded 1-D searches (method.md section 7)."""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Literal, NamedTuple

import torch
from torch import Tensor

from .._checks import ShapeError, check_finite, check_number, check_scenes, check_solver_dtype
from ..bem.parts import JacobianParts
from ..bem.prediction import predict_motion

Method = Literal["golden", "gauss_newton"]
_INV_PHI = (math.sqrt(5.0) - 1.0) / 2.0


class NuEstimate(NamedTuple):
    """Result of :func:`estimate_nu`.

    Attributes:
        nu: (B,) estimated Poisson's ratio.
        scale: (B,) gain s in ``dp ~ s A(nu) du`` (1 unless estimated).
        objective: (B,) the minimised objective (normalised data term + prior).
        steps: (B,) number of window steps that carried weight.
        informative: (B,) bool, False where the objective is flat on the bounds (varies by
            less than ``flat_tolerance``, e.g. a rigid motion, which A(nu) reproduces for
            every nu): such a scene keeps ``initial`` as its nu.
    """

    nu: Tensor
    scale: Tensor
    objective: Tensor
    steps: Tensor
    informative: Tensor


def _jacobian(fn, nu: Tensor) -> Tensor:
    return fn.jacobian(nu) if hasattr(fn, "jacobian") else fn(nu)


class ChebyshevPrediction:
    """Surrogate of nu -> A(nu) du for one step: Chebyshev interpolation in nu.

    A(nu) is analytic in nu on [0, 0.5) (the Kelvin kernels are rational in nu), so the
    prediction ``A(nu) du`` is interpolated from ``order + 1`` Chebyshev points of ``bounds``
    (barycentric formula, differentiable in nu). This costs ``order + 1`` Jacobian solves once
    per step instead of one per objective evaluation.

    Args:
        jacobian_fn: nu (B,) -> A (B, m, n), or an object with ``.jacobian(nu)``.
        du: (B, n).
        bounds: interval of nu.
        order: polynomial degree (>= 2).
    """

    def __init__(self, jacobian_fn, du: Tensor, bounds: tuple[float, float], order: int = 8):
        if not isinstance(order, int) or order < 2:
            raise ShapeError(f"surrogate: expected an int >= 2, got {order!r}")
        self.lo, self.hi = float(bounds[0]), float(bounds[1])
        j = torch.arange(order + 1, dtype=du.dtype, device=du.device)
        self.x = torch.cos(math.pi * j / order)  # (J,) in [-1, 1]
        w = (-1.0) ** j
        w[0], w[-1] = 0.5 * w[0], 0.5 * w[-1]
        self.w = w
        nus = self.lo + (self.hi - self.lo) * 0.5 * (self.x + 1)
        b = du.shape[0]
        with torch.no_grad():
            if isinstance(jacobian_fn, JacobianParts):  # one batched solve, A never formed
                self.values = predict_motion(jacobian_fn, nus, du)  # (J, B, m)
            else:
                self.values = torch.stack([
                    (_jacobian(jacobian_fn, nu.expand(b)) @ du[..., None]).squeeze(-1)
                    for nu in nus
                ])  # (J, B, m)

    def weights(self, nu: Tensor) -> Tensor:
        """(J, B) barycentric weights at nu (B,) (or (J, ..., B) at nu (..., B)): the
        prediction is sum_j c_j v_j / sum_j c_j (a node hit exactly gets weight 1, the others
        0)."""
        x = (2 * (nu - self.lo) / (self.hi - self.lo) - 1)[None]  # (1, B)
        shape = (-1,) + (1,) * nu.dim()
        d = x - self.x.reshape(shape)  # (J, B) (or (J, ..., B))
        exact = d == 0
        d = torch.where(exact, torch.ones_like(d), d)
        return torch.where(exact.any(0, keepdim=True), exact.to(d.dtype),
                           self.w.reshape(shape) / d)

    def same_nodes(self, other: ChebyshevPrediction) -> bool:
        """True when ``other`` interpolates on the same nodes (order and bounds), so one set
        of weights serves both."""
        return (self.lo, self.hi) == (other.lo, other.hi) and self.x.shape == other.x.shape

    def __call__(self, nu: Tensor) -> Tensor:
        """nu (B,) -> (B, m)."""
        c = self.weights(nu)
        return (c[..., None] * self.values).sum(0) / c.sum(0)[..., None]

    def scattered(self, scenes: Tensor, batch_size: int) -> ChebyshevPrediction:
        """This surrogate of scenes ``scenes`` (n,) as one of ``batch_size`` scenes: the
        other scenes predict zero motion (their steps carry no weight)."""
        out = object.__new__(ChebyshevPrediction)
        out.lo, out.hi, out.x, out.w = self.lo, self.hi, self.x, self.w
        J, _, m = self.values.shape
        out.values = self.values.new_zeros(J, batch_size, m)
        out.values[:, scenes] = self.values
        return out


def _flat(x, name: str, batch: int | None) -> Tensor:
    if not isinstance(x, Tensor):
        raise ShapeError(f"{name}: expected a torch.Tensor, got {type(x).__name__}")
    if x.dim() < 2 or (batch is not None and x.shape[0] != batch):
        want = "(B, n)" if batch is None else f"({batch}, n)"
        raise ShapeError(f"{name}: expected {want}, got {tuple(x.shape)}")
    check_scenes(x, name)
    check_solver_dtype(x, name)
    check_finite(x, name)
    return x.reshape(x.shape[0], -1)


class _Problem:
    """Window data for one estimate: Jacobian sources, motions (K, B, m), weights (K, B)."""

    def __init__(self, fns, dus, dps, weights, prior, beta, estimate_scale):
        self.fns, self.dus = fns, dus
        self.prior, self.beta, self.estimate_scale = prior, beta, estimate_scale
        norm = sum(w * (dp**2).sum(-1) for w, dp in zip(weights, dps, strict=True))
        self.norm = norm.clamp_min(torch.finfo(norm.dtype).tiny)
        self.DP, self.W = torch.stack(dps), torch.stack(weights)  # (K, B, m), (K, B)
        # a window of surrogates on the same nodes: one weight vector and one fused pass per
        # objective evaluation instead of one interpolation per step (the search makes ~40)
        self.stacked = None
        first = fns[0] if fns else None
        if isinstance(first, ChebyshevPrediction) and all(
            isinstance(f, ChebyshevPrediction) and first.same_nodes(f)
            and f.values.shape == first.values.shape for f in fns
        ):
            self.stacked = torch.stack([f.values for f in fns], 1)  # (J, K, B, m)
        # the objective of a stacked window is a quadratic form in the normalised barycentric
        # weights c: with P_k = sum_j c_j v_jk, sum_k W_k |DP_k - s P_k|^2 = |DP|^2_W
        # - 2 s c.alpha + s^2 c^T Gamma c, so the search's ~40 evaluations cost O(J^2 B) each
        # (alpha_j = sum_k W_k v_jk.DP_k, Gamma_jl = sum_k W_k v_jk.v_lk)
        self.alpha = self.gamma = None
        if self.stacked is not None:
            self.alpha = torch.einsum("kb,jkbm,kbm->jb", self.W, self.stacked, self.DP)
            self.gamma = torch.einsum("kb,jkbm,lkbm->jlb", self.W, self.stacked, self.stacked)
            self.dp2 = norm  # sum_k W_k |DP_k|^2

    def _predictions(self, nu: Tensor) -> Tensor:
        """(K, B, m): A(nu) du of every step."""
        if self.stacked is not None:
            c = self.fns[0].weights(nu)  # (J, B)
            return (c[:, None, :, None] * self.stacked).sum(0) / c.sum(0)[None, :, None]
        out = []
        m = self.DP.shape[-1]
        for fn, du in zip(self.fns, self.dus, strict=True):
            if isinstance(fn, ChebyshevPrediction):
                out.append(fn(nu))
                continue
            a = _jacobian(fn, nu)
            if a.dim() != 3 or a.shape[0] != du.shape[0] or a.shape[1:] != (m, du.shape[1]):
                raise ShapeError(
                    f"jacobian: expected ({du.shape[0]}, {m}, {du.shape[1]}), "
                    f"got {tuple(a.shape)}"
                )
            out.append((a @ du[..., None]).squeeze(-1))
        return torch.stack(out)

    def scale_of(self, preds: Tensor) -> Tensor:
        """(B,) least-squares gain of the predictions (K, B, m), 1 unless ``estimate_scale``."""
        if not self.estimate_scale:
            return torch.ones_like(self.norm)
        num = (self.W * (preds * self.DP).sum(-1)).sum(0)
        den = (self.W * (preds**2).sum(-1)).sum(0)
        return num / den.clamp_min(torch.finfo(den.dtype).tiny)

    def residuals(self, nu: Tensor) -> tuple[Tensor, Tensor]:
        """Stacked weighted residuals (B, K*m [+ 1]) whose squared norm is the objective
        (steps in order, then the prior term); and s."""
        preds = self._predictions(nu)
        s = self.scale_of(preds)
        root = torch.sqrt(self.norm)
        r = torch.sqrt(self.W)[..., None] * (self.DP - s[None, :, None] * preds) \
            / root[None, :, None]
        r = r.permute(1, 0, 2).reshape(r.shape[1], -1)
        if self.beta > 0:
            r = torch.cat([r, (math.sqrt(self.beta) * (nu - self.prior))[:, None]], -1)
        return r, s

    def objective(self, nu: Tensor) -> Tensor:
        """nu (..., B) -> (..., B) the objective (normalised data term + prior); leading
        dimensions only for a stacked window."""
        if self.gamma is None:
            r, _ = self.residuals(nu)
            return (r**2).sum(-1)
        c = self.fns[0].weights(nu)  # (J, ..., B)
        c = c / c.sum(0)
        num = (c * self.alpha.reshape(self.alpha.shape[:1] + (1,) * (nu.dim() - 1)
                                      + self.alpha.shape[1:])).sum(0)  # (..., B)
        den = torch.einsum("j...b,jlb,l...b->...b", c, self.gamma, c)
        if self.estimate_scale:
            s = num / den.clamp_min(torch.finfo(den.dtype).tiny)
        else:
            s = torch.ones_like(num)
        out = (self.dp2 - 2 * s * num + s * s * den) / self.norm
        if self.beta > 0:
            out = out + self.beta * (nu - self.prior) ** 2
        return out


def _coarse_grid(problem: _Problem, lo: Tensor, hi: Tensor, grid: int) -> tuple[Tensor, Tensor]:
    """(G, B) nu on an even grid of the bounds and (G, B) the objective there."""
    ts = torch.linspace(0.0, 1.0, grid, dtype=lo.dtype, device=lo.device)
    nus = lo[None] + (hi - lo)[None] * ts[:, None]  # (G, B)
    if problem.gamma is not None:  # the whole grid in one evaluation
        vals = problem.objective(nus)
    else:
        vals = torch.stack([problem.objective(nu) for nu in nus])
    return nus, vals


def _golden(problem: _Problem, lo: Tensor, hi: Tensor, iterations: int, grid: int,
            coarse: tuple[Tensor, Tensor] | None = None) -> Tensor:
    """Vectorised bounded 1-D search: a coarse grid (``coarse``, from :func:`_coarse_grid`,
    when already evaluated), then golden section around its best."""
    nus, vals = _coarse_grid(problem, lo, hi, grid) if coarse is None else coarse
    best = vals.argmin(0)
    a = nus.gather(0, (best - 1).clamp_min(0)[None])[0]
    b = nus.gather(0, (best + 1).clamp_max(grid - 1)[None])[0]
    c = b - _INV_PHI * (b - a)
    d = a + _INV_PHI * (b - a)
    fc, fd = problem.objective(c), problem.objective(d)
    for _ in range(iterations):
        left = fc < fd  # minimum in [a, d]
        b = torch.where(left, d, b)
        a = torch.where(left, a, c)
        new = torch.where(left, b - _INV_PHI * (b - a), a + _INV_PHI * (b - a))
        fnew = problem.objective(new)
        d, fd, c, fc = (
            torch.where(left, c, new), torch.where(left, fc, fnew),
            torch.where(left, new, d), torch.where(left, fnew, fd),
        )
    x = 0.5 * (a + b)
    # the search interval never loses the grid's best point by more than the bracket
    cand = torch.stack([x, nus.gather(0, best[None])[0]])
    fx = torch.stack([problem.objective(x), vals.min(0).values])
    return cand.gather(0, fx.argmin(0)[None])[0]


def _gauss_newton(problem: _Problem, nu0: Tensor, lo: Tensor, hi: Tensor, iterations: int):
    """Gauss-Newton on raw = logit(2 nu) through autograd, with step halving, per scene."""
    eps = 1e-6
    lo_c = lo.clamp_min(eps)
    hi_c = hi.clamp_max(0.5 - eps)

    def raw_of(nu):
        return torch.logit(2.0 * nu.clamp(lo_c, hi_c))

    raw = raw_of(nu0).detach()
    with torch.enable_grad():
        for _ in range(iterations):
            x = raw.clone().requires_grad_(True)
            r, _ = problem.residuals(0.5 * torch.sigmoid(x))
            v = torch.zeros_like(r, requires_grad=True)
            (g,) = torch.autograd.grad(r, x, v, create_graph=True)
            (jac,) = torch.autograd.grad(g, v, torch.ones_like(g))  # (B, R) = dr/draw
            r, jac = r.detach(), jac.detach()
            f0 = (r**2).sum(-1)
            grad = (jac * r).sum(-1)
            hess = (jac**2).sum(-1)
            step = -grad / hess.clamp_min(1e-30)
            step = step.clamp(-3.0, 3.0)
            accepted = torch.zeros_like(f0, dtype=torch.bool)
            new_raw = raw.clone()
            for _halve in range(6):
                trial = raw_of(0.5 * torch.sigmoid(raw + step))
                ft = problem.objective(0.5 * torch.sigmoid(trial))
                ok = (ft <= f0) & ~accepted
                new_raw = torch.where(ok, trial, new_raw)
                accepted = accepted | ok
                step = 0.5 * step
            if bool((new_raw - raw).abs().max() < 1e-10):
                raw = new_raw
                break
            raw = new_raw
    return (0.5 * torch.sigmoid(raw)).clamp(lo, hi)


def estimate_nu(
    jacobian_fn: Callable[[Tensor], Tensor] | Sequence,
    du_list: Sequence[Tensor],
    dp_list: Sequence[Tensor],
    *,
    weights: Sequence[Tensor] | Tensor | None = None,
    bounds: tuple[float, float] = (0.0, 0.4999),
    prior: float | Tensor | None = None,
    beta: float = 0.0,
    estimate_scale: bool = False,
    method: Method = "golden",
    iterations: int = 24,
    initial: float | Tensor = 0.4,
    surrogate: int | None = None,
    flat_tolerance: float = 1e-9,
) -> NuEstimate:
    """Least-squares Poisson's ratio per scene from K observed motion pairs.

    Args:
        jacobian_fn: nu (B,) -> A (B, M*d, N*d), differentiable in nu (a callable or an object
            with ``.jacobian(nu)``, e.g. ``bem.precompute(...)``), or a sequence of K of them
            (one per step; the Jacobian changes with the shape).
        du_list: K tensors (B, N*d) (or (B, N, d)) of observed boundary displacements.
        dp_list: K tensors (B, M*d) (or (B, M, d)) of measured gripper displacements.
        weights: K tensors (B,) (or a (K, B) tensor) of non-negative step weights (0 = skip);
            None = ones.
        bounds: search interval of nu.
        prior: nu_prior (float or (B,)); None = ``initial``.
        beta: dimensionless prior weight (the data term is normalised, module docstring).
        estimate_scale: fit the gain s in ``dp ~ s A(nu) du`` jointly (closed form per nu).
        method: ``"golden"`` (9-point grid + golden section, ~``iterations`` + 10 objective
            evaluations, global on the bounds) or ``"gauss_newton"`` (from ``initial``,
            through autograd on raw = logit(2 nu), local).
        iterations: golden-section or Gauss-Newton iterations.
        initial: start of Gauss-Newton and the default prior (float or (B,)).
        surrogate: None = evaluate A(nu) exactly at every objective evaluation; an int = the
            degree of a :class:`ChebyshevPrediction` per step (``surrogate + 1`` solves per
            step in all). Steps given as ChebyshevPrediction objects are used as they are.
        flat_tolerance: a scene whose objective (dimensionless: normalised data term + prior)
            varies over the bounds by less than this on the coarse 9-point grid is
            uninformative (e.g. a rigid motion, which A(nu) reproduces for every nu; a scene
            without weighted steps): its minimiser would be round-off, so it keeps
            ``initial`` (clamped to the bounds) and the least-squares s there. 0 disables it.
            ``"gauss_newton"`` evaluates the grid for this test only.

    Returns:
        :class:`NuEstimate`.

    Raises:
        ShapeError: mismatched lengths or shapes, non-finite motions, bad bounds.

    Example:
        >>> a0, a1 = torch.randn(2, 6, 8, dtype=torch.float64), torch.randn(2, 6, 8)
        >>> def fn(nu):
        ...     return a0 + (nu / (1 - nu))[:, None, None] * a1.to(a0)
        >>> du = [torch.randn(2, 8, dtype=torch.float64) for _ in range(3)]
        >>> true = torch.tensor([0.3, 0.45], dtype=torch.float64)
        >>> dp = [(fn(true) @ u[..., None])[..., 0] for u in du]
        >>> estimate_nu(fn, du, dp).nu.sub(true).abs().max().item() < 1e-4
        True
    """
    k = len(du_list)
    if k == 0 or len(dp_list) != k:
        raise ShapeError(
            f"dp_list: expected as many steps as du_list (>= 1), got {len(dp_list)} and {k}"
        )
    if callable(jacobian_fn) or hasattr(jacobian_fn, "jacobian"):
        fns = [jacobian_fn] * k
    else:
        fns = list(jacobian_fn)
        if len(fns) != k:
            raise ShapeError(f"jacobian_fn: expected {k} Jacobian sources, got {len(fns)}")
    dus = [_flat(du, f"du_list[{i}]", None) for i, du in enumerate(du_list)]
    b = dus[0].shape[0]
    dus = [_flat(du, f"du_list[{i}]", b) for i, du in enumerate(dus)]
    parts = next((fn for fn in fns if isinstance(fn, JacobianParts)), None)
    if parts is not None and dus[0].is_floating_point():
        # in the parts' dtype and device, as PoissonEstimator.update takes them (float32
        # motions against float64 parts failed in a matmul)
        dus = [du.to(parts.Ga) for du in dus]
    dps = [_flat(dp, f"dp_list[{i}]", b).to(dus[0]) for i, dp in enumerate(dp_list)]
    if any(dp.shape != dps[0].shape for dp in dps):
        raise ShapeError("dp_list: expected every step's (B, M*d) of the same size, got "
                         f"{[tuple(dp.shape) for dp in dps]}")
    like = dus[0]
    if not like.is_floating_point():
        raise ShapeError(f"du_list[0]: expected a floating tensor, got {like.dtype}")
    if weights is None:
        ws = [torch.ones(b, dtype=like.dtype, device=like.device) for _ in range(k)]
    else:
        ws = [torch.as_tensor(w).to(like) for w in weights]
        if len(ws) != k or any(w.shape != (b,) for w in ws):
            raise ShapeError(f"weights: expected {k} tensors of shape ({b},)")
        if any(bool((w < 0).any()) or not bool(torch.isfinite(w).all()) for w in ws):
            raise ShapeError("weights: expected finite non-negative weights")
    lo_f, hi_f = float(bounds[0]), float(bounds[1])
    if not (0.0 <= lo_f < hi_f < 0.5):
        raise ShapeError(f"bounds: expected 0 <= low < high < 0.5, got {bounds}")
    lo = torch.full((b,), lo_f, dtype=like.dtype, device=like.device)
    hi = torch.full((b,), hi_f, dtype=like.dtype, device=like.device)
    # the same checks as PoissonEstimator's (iterations=0 returned the coarse grid's
    # midpoint, a prior of 0.7 pulled the fit outside Poisson's range, NaN beta was ignored)
    if isinstance(iterations, bool) or not isinstance(iterations, int) or iterations < 1:
        raise ShapeError(f"iterations: expected an int >= 1, got {iterations!r}")
    check_number(beta, "beta", "a number >= 0", lambda v: v >= 0)
    def per_scene(value, name: str) -> Tensor:  # a float or (B,) as (B,)
        v = torch.as_tensor(value).to(like)
        if v.dim() > 1 or v.numel() not in (1, b):
            raise ShapeError(f"{name}: expected a float or (B,) = ({b},), got {tuple(v.shape)}")
        return v.reshape(-1).expand(b).clone()

    init = per_scene(initial, "initial")
    pri = init if prior is None else per_scene(prior, "prior")
    for name, v in (("initial", init), ("prior", pri)):
        if not bool(((v >= 0) & (v < 0.5)).all()):
            raise ShapeError(f"{name}: expected nu in [0, 0.5), got {v.tolist()}")
    if not isinstance(flat_tolerance, (int, float)) or not flat_tolerance >= 0:
        raise ShapeError(f"flat_tolerance: expected a float >= 0, got {flat_tolerance!r}")
    if method not in ("golden", "gauss_newton"):
        raise ShapeError(f"method: expected 'golden' or 'gauss_newton', got {method!r}")
    if surrogate is not None:
        fns = [fn if isinstance(fn, ChebyshevPrediction) else
               ChebyshevPrediction(fn, du, (lo_f, hi_f), surrogate)
               for fn, du in zip(fns, dus, strict=True)]
    m = dps[0].shape[1]
    for i, fn in enumerate(fns):  # a surrogate's width is known: say so before the einsum
        if isinstance(fn, ChebyshevPrediction) and fn.values.shape[-1] != m:
            raise ShapeError(f"dp_list[{i}]: expected ({b}, {fn.values.shape[-1]}) (the rows "
                             f"of its Jacobian source), got ({b}, {m})")
    problem = _Problem(fns, dus, dps, ws, pri, float(beta), estimate_scale)
    with torch.no_grad():
        coarse = _coarse_grid(problem, lo, hi, grid=9)
        vals = coarse[1]
        # a flat objective's minimiser is round-off (it differs with the batch size): keep
        # initial there; informative data vary by O(1) over the bounds and are untouched
        informative = (vals.amax(0) - vals.amin(0)) >= flat_tolerance
        if method == "golden":
            nu = _golden(problem, lo, hi, iterations, grid=9, coarse=coarse)
    if method == "gauss_newton":
        nu = _gauss_newton(problem, init, lo, hi, iterations)
    nu = torch.where(informative, nu, torch.minimum(torch.maximum(init, lo), hi))
    with torch.no_grad():
        r, s = problem.residuals(nu)
    steps = sum((w > 0).to(torch.int64) for w in ws)
    return NuEstimate(nu.detach(), s.detach(), (r**2).sum(-1).detach(), steps, informative)
