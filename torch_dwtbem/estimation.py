"""Online Poisson's ratio from observed motion (method.md section 7).

Between control steps k and k+1 the observed boundary displacement ``du_k`` and the measured
gripper displacement ``dp_k`` satisfy ``dp_k ~ A_k(nu) du_k`` (or ``s A_k(nu) du_k`` with an
unknown gain ``s`` when ``estimate_scale``: silhouette feedback under-predicts gripper motion,
docs/method.md section 6, adaptive gain). Over a sliding window, per scene::

    nu_hat = argmin_{nu in bounds}  sum_k ||dp_k - s A_k(nu) du_k||^2 / sum_k ||dp_k||^2
                                    + beta (nu - prior)^2

The data term is normalised by the window's ``sum ||dp_k||^2`` so that ``beta`` is
dimensionless (px, mm and m give the same weighting); without a prior this does not change
the minimiser. ``s`` is solved in closed form for every nu (variable projection).

:func:`estimate_nu` is the pure function; :class:`PoissonEstimator` keeps the window, skips
steps with too little motion and writes the estimate into a BEM's learnable nu.
"""

from __future__ import annotations

import math
import weakref
from collections.abc import Callable, Sequence
from typing import Literal, NamedTuple

import torch
from torch import Tensor, nn

from ._checks import ShapeError, check_finite, check_number, check_scenes, check_solver_dtype
from .bem.parts import JacobianParts
from .bem.prediction import predict_motion

__all__ = ["ChebyshevPrediction", "NuEstimate", "PoissonEstimator", "estimate_nu"]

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


# ----------------------------------------------------------------------------------------
# writing into a BEM


# module -> its nu slot, found once (the search compares values: ~0.1 ms a call, and the
# estimator reads and writes nu every step); dropped with the module
_SLOTS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def _find_nu_slot(module: nn.Module):
    """Locate where a module (or one of its submodules) keeps nu.

    Returns ("set", submodule) for a ``set_nu`` method, ("raw", tensor) for a parameter or
    buffer ``raw`` with ``submodule.nu == 0.5 * sigmoid(raw)``, or ("property", submodule)
    for a settable ``nu`` property (e.g. a non-learnable BEM). Kept per module while a raw
    tensor is still one of its parameters or buffers (a replaced one is searched again).
    """
    hit = _SLOTS.get(module)
    if hit is not None:
        kind, slot = hit
        if kind != "raw" or any(t is slot for t in module.parameters()) or any(
                t is slot for t in module.buffers()):
            return hit
    found = _search_nu_slot(module)
    _SLOTS[module] = found
    return found


def _search_nu_slot(module: nn.Module):
    """:func:`_find_nu_slot` without its cache."""
    for sub in module.modules():
        if callable(getattr(sub, "set_nu", None)):
            return "set", sub
        try:
            nu = getattr(sub, "nu", None)
        except Exception:  # a property that cannot be evaluated here
            nu = None
        if not isinstance(nu, Tensor):
            continue
        tensors = list(sub.named_parameters(recurse=False)) + list(sub.named_buffers(recurse=False))
        for _name, t in tensors:
            if t.shape == nu.shape and t.is_floating_point() and torch.allclose(
                0.5 * torch.sigmoid(t.detach()), nu.detach().to(t), atol=1e-6, rtol=1e-6
            ):
                return "raw", t
        prop = getattr(type(sub), "nu", None)
        if isinstance(prop, property) and prop.fset is not None:
            return "property", sub
    raise TypeError(
        f"bem: expected a module holding nu as a raw tensor with nu = 0.5 * sigmoid(raw) "
        f"(and a .nu property), a settable nu property or a set_nu method, "
        f"got {type(module).__name__}"
    )


def _current_nu(module: nn.Module) -> Tensor:
    kind, slot = _find_nu_slot(module)
    if kind == "raw":
        return (0.5 * torch.sigmoid(slot.detach())).clone()
    return torch.as_tensor(slot.nu).detach().clone()


def _write_nu(module: nn.Module, nu: Tensor) -> None:
    """Write per-scene nu (B,) into the module: mean for a scalar slot, each for (B,)."""
    kind, slot = _find_nu_slot(module)
    if kind == "set":
        slot.set_nu(nu)
        return
    current = slot if kind == "raw" else torch.as_tensor(slot.nu)
    if current.dim() > 0 and tuple(current.shape) != tuple(nu.shape):
        raise ShapeError(
            f"bem: expected a scalar or ({nu.shape[0]},) nu parameter, got {tuple(current.shape)}"
        )
    value = nu.mean() if current.dim() == 0 else nu
    eps = 1e-7
    value = value.detach().clamp(eps, 0.5 - eps)
    if kind == "property":
        slot.nu = value
        return
    with torch.no_grad():
        slot.copy_(torch.logit(2.0 * value.to(slot)))


class PoissonEstimator:
    """Sliding-window online estimate of Poisson's ratio (method.md section 7).

    Each :meth:`update` adds one step (Jacobian source, du, dp); a scene's step is skipped
    when its motion is too small (``||du|| < min_motion`` or ``||dp|| < min_motion``, or
    ``||dp||`` below ``min_relative_motion`` times the largest ``||dp||`` in its window). Each
    scene keeps its last ``window`` accepted steps. The estimate (per scene, (B,)) is written
    into ``bem``'s learnable nu: a scalar parameter gets the mean over scenes, a (B,) one
    each scene's. Scenes without accepted steps keep their previous value, and so do scenes
    whose window carries no information on nu (a flat objective, see ``flat_tolerance``).

    Args:
        bem: module holding nu (the BEM, or any module containing it), or None.
        window: steps per scene.
        min_motion: absolute motion threshold (units of du and dp).
        min_relative_motion: relative threshold on ``||dp||``.
        prior: nu_prior; None = the initial nu (the BEM's at construction, else ``initial``).
        beta: dimensionless prior weight (see :func:`estimate_nu`).
        bounds: search interval.
        method: ``"golden"`` or ``"gauss_newton"`` (from the previous estimate).
        iterations: see :func:`estimate_nu`.
        estimate_scale: also estimate the gain s in ``dp ~ s A(nu) du`` (:attr:`scale`).
        initial: starting nu when there is no BEM.
        surrogate: degree of the per-step Chebyshev surrogate of A(nu) du (built once per
            accepted step: ``surrogate + 1`` solves), or None for exact evaluation at every
            objective evaluation (~35 solves per window step per update).
        flat_tolerance: see :func:`estimate_nu`; a scene whose window's objective is flat
            keeps its previous estimate (``history[i]["informative"]`` is False there).

    Example:
        >>> a0, a1 = torch.randn(1, 4, 6, dtype=torch.float64), torch.randn(1, 4, 6)
        >>> fn = lambda nu: a0 + (nu / (1 - nu)).reshape(-1, 1, 1) * a1.to(a0)
        >>> est = PoissonEstimator(window=4)
        >>> for _ in range(3):
        ...     du = torch.randn(1, 6, dtype=torch.float64)
        ...     nu = est.update(fn, du, (fn(torch.tensor([0.33])) @ du[..., None])[..., 0])
        >>> round(est.nu.item(), 4)
        0.33
    """

    def __init__(
        self,
        bem: nn.Module | None = None,
        *,
        window: int = 8,
        min_motion: float = 1e-9,
        min_relative_motion: float = 0.05,
        prior: float | Tensor | None = None,
        beta: float = 0.0,
        bounds: tuple[float, float] = (0.0, 0.4999),
        method: Method = "golden",
        iterations: int = 24,
        estimate_scale: bool = False,
        initial: float = 0.4,
        surrogate: int | None = 12,
        flat_tolerance: float = 1e-9,
    ) -> None:
        check_number(window, "window", "an int >= 1", lambda v: v >= 1, integer=True)
        if method not in ("golden", "gauss_newton"):
            raise ShapeError(f"method: expected 'golden' or 'gauss_newton', got {method!r}")
        for name, value in (("min_motion", min_motion),
                            ("min_relative_motion", min_relative_motion), ("beta", beta)):
            check_number(value, name, "a number >= 0", lambda v: v >= 0)
        check_number(initial, "initial", "a number in [0, 0.5)", lambda v: 0 <= v < 0.5)
        # checked here, not at the first update (where the message would be about the
        # surrogate's internals and the window would already hold the step)
        try:
            lo_f, hi_f = float(bounds[0]), float(bounds[1])
            ok = len(bounds) == 2 and 0.0 <= lo_f < hi_f < 0.5
        except (TypeError, ValueError, IndexError):
            ok = False
        if not ok:
            raise ShapeError(f"bounds: expected (low, high) with 0 <= low < high < 0.5, "
                             f"got {bounds!r}")
        if prior is not None:
            if not isinstance(prior, (int, float, Tensor)) or isinstance(prior, bool):
                raise ShapeError(f"prior: expected a float, a tensor or None, got "
                                 f"{type(prior).__name__}")
            p = torch.as_tensor(prior, dtype=torch.float64)
            if p.dim() > 1 or not bool(((p >= 0) & (p < 0.5)).all()):
                raise ShapeError(f"prior: expected a float or (B,) tensor in [0, 0.5), got "
                                 f"{p.tolist()}")
        if isinstance(iterations, bool) or not isinstance(iterations, int) or iterations < 1:
            raise ShapeError(f"iterations: expected an int >= 1, got {iterations!r}")
        if surrogate is not None and (isinstance(surrogate, bool)
                                      or not isinstance(surrogate, int) or surrogate < 2):
            raise ShapeError(f"surrogate: expected None or an int >= 2, got {surrogate!r}")
        if not isinstance(flat_tolerance, (int, float)) or not flat_tolerance >= 0:
            raise ShapeError(f"flat_tolerance: expected a float >= 0, got {flat_tolerance!r}")
        self.bem = bem
        self.window, self.min_motion, self.min_relative_motion = window, min_motion, \
            min_relative_motion
        self.beta, self.bounds, self.method = float(beta), bounds, method
        self.iterations, self.estimate_scale = iterations, estimate_scale
        self.surrogate, self.flat_tolerance = surrogate, float(flat_tolerance)
        # (float64: a float32 0.4 is 0.4000000059604645, carried into float64 results)
        self._initial = _current_nu(bem) if bem is not None else torch.tensor(
            min(max(float(initial), lo_f), hi_f), dtype=torch.float64)
        # the BEM's nu as this estimator last wrote or read it (see _follow_bem)
        self._seen = self._initial.reshape(-1).clone() if bem is not None else None
        self._prior = prior
        self.reset()

    def _follow_bem(self) -> None:
        """Adopt the BEM's nu where it was changed from outside (``bem.nu = ...``,
        ``load_state_dict``) since this estimator last wrote or read it: a set or loaded nu
        is the estimate from then on, for the scenes the next steps carry no data on too
        (else they would get the old estimate, or the initial nu, written back)."""
        if self.bem is None:
            return
        current = _current_nu(self.bem).reshape(-1)
        seen = self._seen
        if seen is not None and current.shape == seen.shape and torch.equal(current, seen.to(current)):
            return
        self._seen = current.clone()
        if seen is not None:  # (first look at a BEM given after construction: nothing changed)
            self._nu = current.clone()

    def _step_source(self, parts, du: Tensor, rows: Tensor | None, batch_size: int):
        """The Jacobian source of a step whose rows (du (n, k)) are the batch scenes ``rows``
        (None: every scene, in order): the surrogate (or ``parts`` itself for exact
        evaluation), predicting zero for the scenes not in ``rows`` (their steps carry no
        weight)."""
        if self.surrogate is not None:
            pred = ChebyshevPrediction(parts, du.detach(), self.bounds, self.surrogate)
            return pred if rows is None else pred.scattered(rows, batch_size)
        if rows is None:
            return parts

        def source(nu: Tensor) -> Tensor:  # (B,) -> (B, m, k)
            a = _jacobian(parts, nu[rows])
            out = a.new_zeros((batch_size,) + tuple(a.shape[1:]))
            out[rows] = a
            return out

        return source

    def reset(self) -> None:
        """Forget the window, the history and the estimate (the BEM's nu is left as is)."""
        self._entries: list[list] = []  # [source, du (B, n), dp (B, m), weight (B,)]
        self.history: list[dict] = []
        self._nu: Tensor | None = None
        self._scale: Tensor | None = None

    @property
    def nu(self) -> Tensor:
        """(B,) latest estimate (the initial nu, broadcast, before any accepted step; the
        BEM's nu once it is set or loaded from outside). Without a BEM the initial nu is a
        float64 CPU tensor (the estimator has seen no data yet); the estimates are on the
        data's device and dtype."""
        self._follow_bem()
        if self._nu is None:
            return self._initial.reshape(-1).clone()
        return self._nu

    @property
    def scale(self) -> Tensor | None:
        """(B,) latest gain estimate when ``estimate_scale``, else None."""
        return self._scale if self.estimate_scale else None

    def profile(self, nu: Tensor | int = 26) -> tuple[Tensor, Tensor, Tensor]:
        """The window's data term over a grid of nu: how well each nu explains the motions.

        Tells whether the feedback identifies nu at all: an estimate is only as good as the
        gap between the profile's minimum and its values elsewhere, measured against the
        minimum itself (the part of ``dp`` no nu explains, i.e. the model's mismatch). The
        prior is left out; the gain is fitted per nu when ``estimate_scale``.

        Args:
            nu: (P,) values in ``bounds``, or the number of evenly spaced points on them.

        Returns:
            nu (P,), objective (P, B) (the normalised data term of :func:`estimate_nu`,
            ``sum_k ||dp_k - s A_k(nu) du_k||^2 / sum_k ||dp_k||^2`` over the window's
            accepted steps) and the gain s (P, B) (ones unless ``estimate_scale``).

        Raises:
            ShapeError: an empty window, or nu outside the bounds.
        """
        if not self._entries:
            raise ShapeError("profile: the window holds no accepted step yet")
        like = self._entries[0][1]
        lo, hi = float(self.bounds[0]), float(self.bounds[1])
        if isinstance(nu, int) and not isinstance(nu, bool):
            if nu < 2:
                raise ShapeError(f"nu: expected at least 2 grid points, got {nu}")
            grid = torch.linspace(lo, hi, nu, dtype=like.dtype, device=like.device)
        else:
            grid = torch.as_tensor(nu).to(like).reshape(-1)
            if grid.numel() == 0 or not bool(((grid >= lo) & (grid <= hi)).all()):
                raise ShapeError(f"nu: expected values in the bounds [{lo}, {hi}], got "
                                 f"{grid.tolist()}")
        b = like.shape[0]
        problem = _Problem([e[0] for e in self._entries], [e[1] for e in self._entries],
                           [e[2] for e in self._entries], [e[3] for e in self._entries],
                           torch.zeros(b, dtype=like.dtype, device=like.device), 0.0,
                           self.estimate_scale)
        objective, scale = [], []
        with torch.no_grad():
            for value in grid:
                r, s = problem.residuals(value.expand(b))
                objective.append((r**2).sum(-1))
                scale.append(s)
        return grid, torch.stack(objective), torch.stack(scale)

    def update(self, parts, du: Tensor, dp: Tensor, *, scenes: Tensor | None = None,
               batch_size: int | None = None) -> Tensor:
        """Add one step and re-estimate.

        Args:
            parts: Jacobian source for this step (``JacobianParts`` with ``.jacobian(nu)``, or
                a callable nu (B,) -> A (B, M*d, N*d)); with ``scenes``, of those n scenes.
            du: (B, N*d) or (B, N, d) observed boundary displacement of the step ((n, ...)
                with ``scenes``).
            dp: (B, M*d) or (B, M, d) measured gripper displacement of the step.
            scenes: (n,) indices of the scenes this step is for, out of ``batch_size``
                (a group of scenes whose boundaries have their own size, e.g. one level of
                the servo's coarse-to-fine); None: every scene. The other scenes' windows and
                estimates are left as they are.
            batch_size: B, with ``scenes``.

        Returns:
            (B,) the current estimate (also written into the BEM).
        """
        return self._reestimate(*self._add_step(parts, du, dp, scenes, batch_size))

    def update_groups(self, steps, batch_size: int) -> Tensor:
        """Steps of several groups of scenes (disjoint) at once: the same as :meth:`update`
        with ``scenes`` for each group, with one re-estimate at the end.

        Args:
            steps: (parts, du, dp, scenes) per group, as :meth:`update` takes them.
            batch_size: B.

        Returns:
            (B,) the current estimate.
        """
        if not steps:
            raise ShapeError("steps: expected at least one (parts, du, dp, scenes)")
        used = mine = like = None
        for parts, du, dp, scenes in steps:
            u, m, like = self._add_step(parts, du, dp, scenes, batch_size)
            if m is None:  # a step of every scene
                m = torch.ones_like(u)
            used = u if used is None else used | u
            mine = m if mine is None else mine | m
        return self._reestimate(used, mine, like)

    def _add_step(self, parts, du, dp, scenes, batch_size):
        """Validate a step and add it to the window: (accepted (B,), the step's scenes as a
        (B,) mask or None for all, a (B, n) tensor of the batch's dtype and device)."""
        if not (hasattr(parts, "jacobian") or callable(parts)):
            raise ShapeError(f"parts: expected JacobianParts (BEM.precompute), an object with "
                             f".jacobian(nu) or a callable nu -> A, got {type(parts).__name__}")
        du = _flat(du, "du", None)
        if isinstance(parts, JacobianParts):  # motions in the BEM's dtype and device
            du = du.to(parts.Hpa)
        dp = _flat(dp, "dp", du.shape[0]).to(du)
        given = tuple(dp.shape)
        # the rows of A: from the BEM's parts, else from the window's earlier steps (a
        # callable's or a surrogate's width is checked below, before the step is kept)
        width = parts.Hpa.shape[-2] if isinstance(parts, JacobianParts) else (
            self._entries[0][2].shape[1] if self._entries else None)
        if width is not None and dp.shape[1] != width:
            raise ShapeError(f"dp: expected ({given[0]}, {width}) (the rows of the step's "
                             f"Jacobian), got {given}")
        if isinstance(parts, JacobianParts):  # and its columns: the nodal displacements
            cols = parts.nodal_width
            if du.shape[1] != cols:
                raise ShapeError(f"du: expected ({du.shape[0]}, {cols}) (the nodal "
                                 f"displacements of the step's Jacobian), got "
                                 f"{tuple(du.shape)}")
        group = None
        if scenes is not None:
            if not isinstance(batch_size, int) or batch_size < 1:
                raise ShapeError(f"batch_size: expected an int >= 1 with scenes, got {batch_size!r}")
            group = torch.as_tensor(scenes, dtype=torch.long, device=du.device).reshape(-1)
            if group.numel() != du.shape[0] or bool(((group < 0) | (group >= batch_size)).any()) \
                    or torch.unique(group).numel() != group.numel():
                raise ShapeError(f"scenes: expected {du.shape[0]} distinct indices in "
                                 f"[0, {batch_size}), got {group.tolist()}")
            du_group = du
            du = du.new_zeros(batch_size, du.shape[1]).index_copy_(0, group, du)
            dp = dp.new_zeros(batch_size, dp.shape[1]).index_copy_(0, group, dp)
        b = du.shape[0]
        if self._entries and self._entries[0][1].shape[0] != b:
            raise ShapeError(
                f"du: expected batch {self._entries[0][1].shape[0]} (as before; reset() to "
                f"change it), got {b}"
            )
        prior = self._prior
        if isinstance(prior, Tensor) and prior.numel() not in (1, b):  # (before the window
            # takes the step: the re-estimate would refuse it after)
            raise ShapeError(f"prior: expected a float or (B,) = ({b},), got "
                             f"{tuple(prior.shape)}")
        ndu, ndp = torch.linalg.vector_norm(du, dim=-1), torch.linalg.vector_norm(dp, dim=-1)
        largest = torch.stack([e[2].norm(dim=-1) * (e[3] > 0) for e in self._entries]
                              + [ndp]).amax(0)
        ok = (ndu >= self.min_motion) & (ndp >= self.min_motion) & (
            ndp >= self.min_relative_motion * largest
        ) & (ndu > 0) & (ndp > 0)
        if bool(ok.any()):
            # the step's Jacobian source, for its accepted scenes only (the surrogate's solves
            # are the cost): rows = the batch scenes of the source's rows, None: all in order
            rows, du_rows = group, (du if group is None else du_group)
            acc = ok if group is None else ok[group]
            if isinstance(parts, JacobianParts) and not bool(acc.all()):
                keep = torch.nonzero(acc).flatten()
                parts, du_rows = parts.select(keep), du_rows[keep]
                rows = keep if group is None else group[keep]
            source = self._step_source(parts, du_rows, rows, b)
            if isinstance(source, ChebyshevPrediction) and source.values.shape[-1] != dp.shape[1]:
                raise ShapeError(f"dp: expected ({given[0]}, {source.values.shape[-1]}) "
                                 f"(the rows of the step's Jacobian), got {given}")
            self._entries.append([source, du.detach(), dp.detach(), ok.to(du.dtype)])
            # keep each scene's newest `window` accepted steps; drop entries nobody uses
            count = torch.zeros(b, dtype=torch.int64, device=du.device)
            for e in reversed(self._entries):
                count = count + (e[3] > 0).to(torch.int64)
                e[3] = e[3] * (count <= self.window).to(du.dtype)
            self._entries = [e for e in self._entries if bool((e[3] > 0).any())]
        mine = None
        if group is not None:
            mine = torch.zeros(b, dtype=torch.bool, device=du.device).index_fill_(0, group, True)
        return ok, mine, du

    def _reestimate(self, used: Tensor, mine: Tensor | None, like: Tensor) -> Tensor:
        """Re-estimate from the window (scenes ``mine`` only, None: all) and record it."""
        b = like.shape[0]
        prev = self.nu.to(like).expand(b).clone()
        if self._entries:
            have = sum((e[3] > 0).to(torch.int64) for e in self._entries) > 0
            prior = self._initial.to(like).expand(b) if self._prior is None else self._prior
            res = estimate_nu(
                [e[0] for e in self._entries], [e[1] for e in self._entries],
                [e[2] for e in self._entries], weights=[e[3] for e in self._entries],
                bounds=self.bounds, prior=prior, beta=self.beta,
                estimate_scale=self.estimate_scale, method=self.method,
                iterations=self.iterations, initial=prev, flat_tolerance=self.flat_tolerance,
            )
            nu = torch.where(have, res.nu, prev)
            scale = torch.where(have, res.scale, torch.ones_like(res.scale))
            if mine is not None:  # the other scenes keep their estimates
                nu = torch.where(mine, nu, prev)
                if self._scale is not None:
                    scale = torch.where(mine, scale, self._scale.to(scale))
            self._nu, self._scale = nu, scale
            objective, steps, informative = res.objective, res.steps, res.informative & have
        else:
            nu, objective = prev, torch.zeros_like(prev)
            steps = torch.zeros(b, dtype=torch.int64, device=like.device)
            informative = torch.zeros(b, dtype=torch.bool, device=like.device)
        if self.bem is not None and self._nu is not None:
            _write_nu(self.bem, self._nu)
            self._seen = _current_nu(self.bem).reshape(-1).clone()
        self.history.append(dict(nu=nu.clone(), used=used.clone(), steps=steps,
                                 objective=objective, informative=informative,
                                 scale=None if self._scale is None else self._scale.clone()))
        return nu
