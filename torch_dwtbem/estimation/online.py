"""The online estimator: :class:`PoissonEstimator` keeps a sliding window of observed
motions, skips steps with too little motion, re-fits nu with :func:`~.fit.estimate_nu` and
writes it into a BEM's learnable nu."""

from __future__ import annotations

import weakref

import torch
from torch import Tensor, nn

from .._checks import ShapeError, check_number
from ..bem.parts import JacobianParts
from .fit import ChebyshevPrediction, Method, _flat, _jacobian, _Problem, estimate_nu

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

    def attach(self, bem: nn.Module) -> None:
        """Use ``bem`` from now on. An estimator made without a BEM that has seen no step yet
        takes its nu as the initial one, as if given at construction (:class:`ShapeServo`
        attaches its BEM so: its ``nu`` had been replaced by ``initial``'s 0.4)."""
        fresh = self.bem is None and self._nu is None and not self._entries
        self.bem = bem
        if fresh:
            self._initial = _current_nu(bem)
            self._seen = self._initial.reshape(-1).clone()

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
