"""DWT-BEM shape servo: observation -> wavelet nodes -> BEM Jacobian -> gripper command.

One control step (method.md section 6), batched over B scenes::

    current, target (ShapeSignal) --align--> correspondence (cyclic shift for contours)
        du = target - current[n + shift]      per sample, masked; hidden runs interpolated
        nodes, du at level Q (Haar block means, WaveletShape.nodes(Q))
        A(nu) = BEM Jacobian of the current boundary at the gripper points
        command = gain * sat(A(nu) du)        per-gripper displacement for this step

Directions: the alignment maps current onto target (:mod:`torch_dwtbem.alignment`), so the
alignment angle is the rotation the tissue still has to make and ``du`` is the motion the
boundary has to make. Rigid rotations and scalings are *not* removed from ``du``: A reproduces
rigid motions exactly, so the BEM turns a rotated target into the gripper translations that
rotate the tissue. The alignment angle (2D) / rotation (3D) additionally drives each gripper's
own rotation when ``rotation_gain > 0`` (or the local rotation of the BEM field at the gripper,
``rotation_source="bem"``); for image feedback a Procrustes scale != 1 gives a relative motion
along the viewing axis (``ServoCommand.approach``; the caller multiplies it by the gripper's
depth).

Supervisor (per scene; a held scene gets an all-zero command and says why):
``running``, ``refining`` (the coarse error stopped falling: Q -> Q - 1), ``converged``
(error <= tolerance), ``stalled`` (no relative progress over ``stall_window`` iterations at
the finest level), ``timeout`` (``max_iterations`` reached), ``occluded`` (completeness
relative to the target below ``min_completeness``: hold still rather than guess).
"""

from __future__ import annotations

import dataclasses
import math
import re
import warnings
from typing import Literal

import torch
from torch import Tensor, nn

from ._caching import thaw
from ._checks import (
    ShapeError,
    check_flag,
    check_number,
    check_power_of_two_divisible,
    check_shape,
)
from .alignment import Alignment
from .alignment._common import _channel_sum, _require_mass
from .alignment.cyclic import _check_shifts, _cyclic_correspondence, _fourier_shift, _shift_mask
from .alignment.hierarchical import _align, _check_signals
from .bem import BEM, Boundary, local_rotation
from .descriptors import WaveletShape
from .estimation import PoissonEstimator
from .interior import _keep_inside, _keep_inside_grid
from .secant import SecantCorrection
from .signals import ShapeSignal, fill_missing_1d, fill_missing_grid
from .signals.resample import _interp_at
from .wavelets import propagate_mask1d

__all__ = ["ServoCommand", "ServoInfo", "ShapeServo", "correspond"]

RotationSource = Literal["alignment", "bem"]
HiddenPolicy = Literal["interpolate", "drop"]


@dataclasses.dataclass(frozen=True)
class ServoCommand:
    """Per-gripper command for one control step, in the feedback's frame.

    Attributes:
        linear: (B, G, d) displacement for this step (px for image feedback, m for 3D).
        angular: (B, G) rotation about the viewing axis [rad] (2D feedback) or (B, G, 3)
            axis-angle [rad] (3D feedback).
        approach: (B, G) relative motion along the viewing axis (2D feedback: multiply by the
            gripper's depth to get metres, positive = away from the camera); zeros for 3D.
    """

    linear: Tensor
    angular: Tensor
    approach: Tensor


@dataclasses.dataclass(frozen=True)
class ServoInfo:
    """What one :meth:`ShapeServo.forward` call saw and decided.

    Attributes:
        error: (B,) masked RMS distance between corresponding current and target samples
            (after the cyclic shift only), in the feedback's unit.
        error_unit: "px" or "m".
        wavelet_error: (B,) :meth:`WaveletShape.distance` of the corresponded shapes.
        completeness: (B,) observed fraction of the target's domain.
        nu: (B,) Poisson's ratio used for A.
        level: (B,) reconstruction level Q used.
        status: per scene, one of running, refining, converged, stalled, timeout, occluded,
            invalid (the BEM cannot take the observation; the reason says why).
        reason: per scene, a sentence saying why (empty while running).
        iteration: calls since :meth:`ShapeServo.reset`.
        alignment: the :class:`~torch_dwtbem.alignment.Alignment` of current onto target.
        predicted: (B, G, d) A(nu) du before gain and saturation.
        jacobian_condition: (B,) 2-norm condition number of A (NaN for invalid scenes; a
            held scene reports its A's).
    """

    error: Tensor
    error_unit: str
    wavelet_error: Tensor
    completeness: Tensor
    nu: Tensor
    level: Tensor
    status: tuple[str, ...]
    reason: tuple[str, ...]
    iteration: int
    alignment: Alignment
    predicted: Tensor
    jacobian_condition: Tensor


def _select(signal: ShapeSignal, idx: Tensor) -> ShapeSignal:
    spg = signal.samples_per_segment
    return dataclasses.replace(
        signal, values=signal.values[idx], mask=signal.mask[idx],
        completeness=signal.completeness[idx], samples_per_segment=None if spg is None else spg[idx],
    )


def correspond(current: ShapeSignal, target: ShapeSignal, *,
               max_angle: float = math.pi / 2, shift: Tensor | None = None) -> ShapeSignal:
    """The current signal re-indexed onto the target's samples (cyclic shift only).

    Contours are shifted (band-limited, fractional) by :func:`cyclic_correspondence` with
    the rotation between current and target bounded by ``max_angle``: rigid rotations up to
    that are followed, and a nearly symmetric outline is never matched half a turn round.
    Curves and surfaces already correspond sample by sample. No rotation or scale is removed
    from the values.
    """
    for name, sig in (("current", current), ("target", target)):
        if not isinstance(sig, ShapeSignal):
            raise ShapeError(f"{name}: expected a ShapeSignal, got {type(sig).__name__}")
    # (the target may come in another dtype or on another device: it is compared as
    # current's)
    target = dataclasses.replace(target, values=target.values.to(current.values),
                                 mask=target.mask.to(current.mask.device))
    _check_signals(current, target)
    if current.kind != "contour":
        return current
    if shift is None:  # (an Alignment made with the same max_angle already holds it)
        # (the signals are checked: the kernel, with the masks' mass and the angle checked)
        check_number(max_angle, "max_angle", "a number > 0 [rad]", lambda v: v > 0)
        _require_mass(current.mask, "current.mask")
        _require_mass(target.mask, "target.mask")
        shift, _ = _cyclic_correspondence(current.values, target.values, current.mask,
                                          target.mask, max_angle=max_angle, centre=True,
                                          rms=False)
    shift = _check_shifts(shift, current.values, current.values.shape[0])
    return dataclasses.replace(
        current, values=_fourier_shift(current.values, shift),
        mask=_shift_mask(current.mask, shift), samples_per_segment=None,
    )


def _condition(A: Tensor) -> Tensor:
    """sigma_max / sigma_min of A (B, R, C) with R <= C (the few gripper rows), from the
    eigenvalues of A A^T (B, R, R): 4x cheaper than ``torch.linalg.cond``'s SVD of A for a
    batch of 256 and equal to it to round-off while cond^2 is well inside the dtype's range;
    the scenes beyond (cond above ~1 / sqrt(eps)) get ``torch.linalg.cond`` itself. A scene
    with a non-finite entry gets NaN (LAPACK would raise for the whole batch)."""
    finite = torch.isfinite(A).flatten(1).all(1)
    if not bool(finite.all()):
        eye = torch.eye(A.shape[-2], A.shape[-1], dtype=A.dtype, device=A.device)
        cond = _condition(torch.where(finite[:, None, None], A, eye))
        return torch.where(finite, cond, torch.full_like(cond, float("nan")))
    if A.shape[-2] > A.shape[-1]:
        return torch.linalg.cond(A)
    lam = torch.linalg.eigvalsh(A @ A.mT)
    lo, hi = lam[..., 0], lam[..., -1]
    ok = lo > hi * (16 * torch.finfo(A.dtype).eps)
    cond = (hi / torch.where(ok, lo, hi)).sqrt()
    if not bool(ok.all()):
        cond = torch.where(ok, cond, torch.linalg.cond(A))
    return cond


def _seen_motion(du: Tensor, seen: Tensor | None, seen_before: Tensor | None, *,
                 closed: bool) -> Tensor:
    """Node motion (B, n, d) between two steps, interpolated over the nodes hidden at either
    (bool (B, n) masks, None: all seen). Hidden nodes lie on the occluder's edge, not on the
    tissue: their raw motion is not the material's. Rows with no node seen at both steps
    give zero motion (the estimator then skips them as too little motion)."""
    both = seen if seen_before is None else seen_before if seen is None else seen & seen_before
    if bool(both.all()):
        return du
    any_seen = both.any(1)
    filled = fill_missing_1d(du, both | ~any_seen[:, None], closed=closed)
    return filled * any_seen[:, None, None].to(du.dtype)


def _substitute(current: ShapeSignal, target: ShapeSignal, scenes: Tensor) -> ShapeSignal:
    """``current`` with the scenes ``scenes`` (bool (B,)) replaced by the target's samples
    and mask (a stand-in for scenes that cannot be aligned; the caller holds them)."""
    rows = scenes.reshape(-1, *[1] * (current.values.dim() - 1))
    mrows = scenes.reshape(-1, *[1] * (current.mask.dim() - 1))
    return dataclasses.replace(
        current,
        values=torch.where(rows, target.values.to(current.values), current.values),
        mask=torch.where(mrows, target.mask.to(current.mask.device), current.mask),
        completeness=torch.where(scenes, torch.ones_like(current.completeness),
                                 current.completeness),
    )


def _fill(values: Tensor, mask: Tensor, kind: str) -> Tensor:
    """Interpolate values (B, C, ...) over unobserved samples (mask False)."""
    if kind == "surface":
        return fill_missing_grid(values, mask)
    return fill_missing_1d(values.transpose(1, 2), mask, closed=kind == "contour").transpose(1, 2)


class ShapeServo(nn.Module):
    """The DWT-BEM controller: ``forward(current, target, gripper_points) -> (command, info)``.

    A controller, not a differentiable layer: the command and the info are detached (for
    gradients, use :class:`~torch_dwtbem.bem.BEM` and the signal classes, which are). The
    episode state (level, history, adapted gain, the estimator's window) is kept on the
    module outside ``state_dict()``, which holds the BEM's nu: ``copy.deepcopy`` continues an
    episode, :meth:`reset` starts a new one. A scalar ``nu`` is estimated as one value for
    the whole batch (its scenes then influence each other); a (B,) ``nu`` gives each scene
    its own.

    Args (keyword-only):
        levels: Haar decomposition levels J of the signals.
        level: starting reconstruction level Q (default J: the coarsest nodes).
        min_level: finest Q that coarse-to-fine refinement goes to (the paper finds little
            gain below 2).
        coarse_to_fine: refine Q when the error stops falling; False keeps ``level``.
        gain: K in ``command = sat(f K A du)``. Silhouette feedback under-predicts the
            needed gripper motion (~2x, docs/method.md section 6): ~2 for contours, ~1 for
            3D. ``f`` in [1/16, 1] is a step-size safeguard per scene: halved when the
            scene's error rose more than 2 % since the last step, regrown by 25 % a step
            (so the gain applied can be below K for a few steps; ``info.predicted`` is A du).
        max_step: largest command norm per gripper per step (feedback units), or None.
        momentum: beta of a heavy-ball term: each scene's linear command adds beta times its
            previous one (then ``max_step`` again; a scene whose error rose since the last
            step drops the term for that step: adaptive restart). Directions the model keeps asking for
            build up to ``gain / (1 - beta)``, directions it overshoots and reverses cancel
            (``gain / (1 + beta)``): for models that under-predict some motions much more
            than others (3D feature curves, method.md section 6). 0 (default) is the
            paper's law.
        rotation_gain, rotation_source: gripper rotation from the alignment angle/rotation
            or from the local rotation of the BEM field at the gripper ("bem").
        scale_gain: 2D feedback: ``approach = -scale_gain (sigma - 1)``.
        nu, learnable_nu, regularization, plane: passed to :class:`~torch_dwtbem.bem.BEM`
            (or give ``bem``); ``nu`` a float (one for all scenes) or (B,) (one per scene:
            the estimator then estimates each scene's).
        hidden: "interpolate" (du interpolated across hidden runs, boundary kept whole: the
            best policy on the design notes' prototype, docs/method.md section 6) or "drop"
            (hidden elements removed). Surfaces always interpolate: their slab needs every
            grid node.
        node_threshold: observed fraction above which a node counts as visible.
        tolerance: convergence threshold on ``info.error`` (feedback units).
        stall_window, stall_ratio: the error must fall by ``stall_ratio`` (relative) over
            ``stall_window`` iterations, else refine or stop.
        hold_margin: hysteresis of the holds (e.g. 0.25 with noisy observations): a
            converged scene stays held while its error is within this relative margin above
            ``tolerance``, a stalled one while it is within it above its error when it
            stalled; beyond, the scene resumes. None (default): every step decides afresh,
            so noise that lifts a held scene's error (or makes a stalled one fall) resumes
            it at once; noise-free, a stalled scene whose window still holds higher errors
            resumes too (3 of the benchmark's 20 contour scenes).
        max_iterations: time-out.
        min_completeness: hold below this observed fraction of the target's domain.
        estimator: a :class:`~torch_dwtbem.estimation.PoissonEstimator` (its ``bem`` is set
            to this servo's), True for a default one, or None (fixed nu).
        allow_scale: estimate a scale in the alignment (None: 2D yes, 3D no).
        adapt_gain: estimate the gain online (the design notes' prototype: "estimating that
            scale online from observed motion is the principled fix"): the estimator also fits
            s in ``dp ~ s A(nu) du`` from the observed boundary and gripper motions, and each
            scene's gain becomes s (within ``gain_bounds``) once it has data; ``gain`` is
            the starting value. On by default (it creates an estimator, so nu is estimated
            too); ``adapt_gain=False, estimator=None`` gives the fixed-gain, fixed-nu law.
        max_angle: contours: the largest rotation between current and target that the
            correspondence follows (a nearly symmetric outline is never matched half a turn
            round; see :func:`~torch_dwtbem.alignment.cyclic_correspondence`).
        slab_thickness, view_axis: surfaces (design): the seen surface is an open sheet, and
            the grippers hold it, so the BEM body is a slab of this thickness (None: 0.2 x the
            grid's extent) extruded along ``view_axis`` (the camera's viewing direction in the
            feedback's frame; world -z for the simulator's top camera) whose underside moves
            with the seen surface; gripper points are evaluated half-way into it.
        slab_underside, gripper_depth: surfaces, the slab's unseen parts: "follow" (default)
            moves the underside with the seen surface, "fixed" keeps it still (tissue on a
            support; the side walls then interpolate between the two), in the command and in
            the motions the estimator sees; gripper points at ``gripper_depth`` (0 < depth
            < 1, default 0.5) of the thickness below the seen surface. What nu the surface
            motions then identify is measured in method.md section 7.
        model_update, update_damping: "broyden" corrects the BEM's boundary response online
            (:class:`~torch_dwtbem.secant.SecantCorrection`): the command becomes the damped
            least-squares step of ``J = A^+ / K + D``, with ``D`` updated by Broyden's rule
            from the measured gripper and node motions (relative damping
            ``update_damping``). With ``D = 0`` it is the law's ``K A du``; modes the model
            under-predicts (an interior gripper that barely moves the outline) get the larger
            step they need. Contours and curves; "none" (default) is the paper's law.
            Measured in method.md section 6.
        hidden_length: "observed" (default): a partly hidden contour is used as sampled.
            "target": it is first resampled so that its seen arcs keep the target's sample
            spacing, the hidden runs taking the length the target's perimeter leaves them
            (a camera closes a hidden arc by a chord, and the chord's shorter length moved
            every seen sample off the target's material points). Measured in method.md,
            Known limitations.

    Example:
        >>> servo = ShapeServo(levels=3, gain=2.0)
        >>> servo.bem.nu.item() == 0.4
        True
    """

    def __init__(
        self,
        *,
        levels: int = 3,
        level: int | None = None,
        min_level: int = 2,
        coarse_to_fine: bool = True,
        gain: float = 1.0,
        max_step: float | None = None,
        momentum: float = 0.0,
        rotation_gain: float = 0.0,
        rotation_source: RotationSource = "alignment",
        scale_gain: float = 0.0,
        nu: float | Tensor = 0.4,
        learnable_nu: bool = True,
        regularization: float | None = None,
        plane: Literal["strain", "stress"] = "strain",
        bem: BEM | None = None,
        hidden: HiddenPolicy = "interpolate",
        node_threshold: float = 0.5,
        tolerance: float = 0.0,
        stall_window: int = 6,
        stall_ratio: float = 0.02,
        hold_margin: float | None = None,
        max_iterations: int = 60,
        min_completeness: float = 0.3,
        estimator: PoissonEstimator | bool | None = None,
        allow_scale: bool | None = None,
        slab_thickness: float | None = None,
        view_axis: tuple[float, float, float] = (0.0, 0.0, -1.0),
        slab_underside: Literal["follow", "fixed"] = "follow",
        gripper_depth: float = 0.5,
        max_angle: float = math.pi / 2,
        adapt_gain: bool = True,
        gain_bounds: tuple[float, float] = (0.5, 4.0),
        model_update: Literal["none", "broyden"] = "none",
        update_damping: float = 1e-3,
        hidden_length: Literal["observed", "target"] = "observed",
    ) -> None:
        super().__init__()
        if not isinstance(levels, int) or isinstance(levels, bool) or levels < 1:
            raise ShapeError(f"levels: expected an int >= 1, got {levels!r}")
        level = levels if level is None else level
        if min_level == 2 and levels < 2:  # (the default: no finer level to refine to)
            min_level = min(min_level, level)
        for name, value in (("level", level), ("min_level", min_level)):
            if not isinstance(value, int) or isinstance(value, bool):
                raise ShapeError(f"{name}: expected an int, got {value!r}")
        if not 0 <= min_level <= level <= levels:
            raise ShapeError(
                f"level, min_level: expected 0 <= min_level <= level <= levels = {levels}, "
                f"got level={level}, min_level={min_level}"
            )
        if model_update not in ("none", "broyden"):
            raise ShapeError(f"model_update: expected 'none' or 'broyden', got {model_update!r}")
        check_number(update_damping, "update_damping", "a number >= 0", lambda v: v >= 0)
        if rotation_source not in ("alignment", "bem"):
            raise ShapeError(f"rotation_source: expected 'alignment' or 'bem', got {rotation_source!r}")
        if hidden not in ("interpolate", "drop"):
            raise ShapeError(f"hidden: expected 'interpolate' or 'drop', got {hidden!r}")
        check_number(gain, "gain", "a number > 0", lambda v: v > 0)
        if max_step is not None:
            check_number(max_step, "max_step", "None or a number > 0", lambda v: v > 0)
        check_number(momentum, "momentum", "0 <= beta < 1", lambda v: 0 <= v < 1)
        if slab_thickness is not None:
            check_number(slab_thickness, "slab_thickness", "None or a number > 0",
                         lambda v: v > 0)
        for name, value in (("rotation_gain", rotation_gain), ("scale_gain", scale_gain),
                            ("tolerance", tolerance)):
            check_number(value, name, "a number >= 0", lambda v: v >= 0)
        check_number(node_threshold, "node_threshold",
                     "a number in [0, 1) (a node counts as visible above it: at 1 none would)",
                     lambda v: 0 <= v < 1)
        check_number(min_completeness, "min_completeness", "a number in [0, 1]",
                     lambda v: 0 <= v <= 1)
        check_number(stall_ratio, "stall_ratio", "a number >= 0", lambda v: v >= 0)
        if hold_margin is not None:
            check_number(hold_margin, "hold_margin", "a number >= 0 or None", lambda v: v >= 0)
        check_number(stall_window, "stall_window", "an int >= 1", lambda v: v >= 1,
                     integer=True)
        check_number(max_iterations, "max_iterations", "an int >= 1", lambda v: v >= 1,
                     integer=True)
        check_number(max_angle, "max_angle", "a number > 0 [rad]", lambda v: v > 0)
        bounds = tuple(gain_bounds) if isinstance(gain_bounds, (tuple, list)) else ()
        if len(bounds) != 2:
            raise ShapeError(f"gain_bounds: expected (low, high), got {gain_bounds!r}")
        check_number(bounds[0], "gain_bounds[0]", "a number > 0", lambda v: v > 0)
        check_number(bounds[1], "gain_bounds[1]", f"a number >= gain_bounds[0] = {bounds[0]}",
                     lambda v: v >= bounds[0])
        if slab_underside not in ("follow", "fixed"):
            raise ShapeError(f"slab_underside: expected 'follow' or 'fixed', got {slab_underside!r}")
        check_number(gripper_depth, "gripper_depth", "0 < depth < 1", lambda v: 0 < v < 1)
        for name, value in (("coarse_to_fine", coarse_to_fine), ("learnable_nu", learnable_nu),
                            ("adapt_gain", adapt_gain), ("allow_scale", allow_scale)):
            check_flag(value, name, allow_none=name == "allow_scale")
        try:
            axis = [float(v) for v in view_axis]
        except (TypeError, ValueError):
            axis = []
        if len(axis) != 3 or not all(math.isfinite(v) for v in axis) or not any(axis):
            raise ShapeError(f"view_axis: expected 3 finite values, not all zero, got {view_axis!r}")
        self.levels, self.start_level, self.min_level = levels, level, min_level
        self.coarse_to_fine = coarse_to_fine
        self.gain, self.max_step, self.momentum = float(gain), max_step, float(momentum)
        self.rotation_gain, self.rotation_source = float(rotation_gain), rotation_source
        self.scale_gain = float(scale_gain)
        self.hidden, self.node_threshold = hidden, float(node_threshold)
        self.tolerance, self.stall_window, self.stall_ratio = tolerance, stall_window, stall_ratio
        self.hold_margin = None if hold_margin is None else float(hold_margin)
        self.max_iterations, self.min_completeness = max_iterations, min_completeness
        self.allow_scale = allow_scale
        self.slab_thickness, self.view_axis = slab_thickness, tuple(view_axis)
        self.slab_underside, self.gripper_depth = slab_underside, float(gripper_depth)
        self.max_angle = float(max_angle)
        if bem is not None and not (isinstance(bem, nn.Module) and hasattr(bem, "jacobian")
                                    and hasattr(bem, "precompute")):
            raise ShapeError(f"bem: expected a torch_dwtbem.BEM (a module with jacobian and "
                             f"precompute) or None, got {type(bem).__name__}")
        if not (estimator is None or isinstance(estimator, (bool, PoissonEstimator))):
            raise ShapeError(f"estimator: expected a PoissonEstimator, True, False or None, got "
                             f"{type(estimator).__name__} {estimator!r}")
        self.bem = bem if bem is not None else BEM(
            nu, learnable=learnable_nu, regularization=regularization, plane=plane
        )
        if adapt_gain and (estimator is None or estimator is False):
            estimator = True
        if estimator is True:
            estimator = PoissonEstimator(self.bem, estimate_scale=adapt_gain)
        elif estimator is not None and estimator is not False:
            if callable(getattr(estimator, "attach", None)):
                estimator.attach(self.bem)  # (a fresh one starts from this BEM's nu)
            else:
                estimator.bem = self.bem
        if adapt_gain and not estimator.estimate_scale:
            raise ShapeError("adapt_gain: expected an estimator with estimate_scale=True")
        self.estimator = estimator or None
        self.adapt_gain, self.gain_bounds = bool(adapt_gain), tuple(gain_bounds)
        if hidden_length not in ("observed", "target"):
            raise ShapeError(f"hidden_length: expected 'observed' or 'target', got "
                             f"{hidden_length!r}")
        self.hidden_length = hidden_length
        self.model_update = model_update
        self._secant = SecantCorrection(update_damping) if model_update == "broyden" else None
        self.reset()

    def reset(self) -> None:
        """Forget the episode: iteration count, error history, levels, estimator window."""
        self._restart_for_target()
        self._previous: dict | None = None
        self._has_motion: Tensor | None = None
        self._signature: tuple | None = None
        self._target: tuple[Tensor, Tensor] | None = None  # the last target (values, mask)
        if getattr(self, "estimator", None) is not None:
            self.estimator.reset()
        if getattr(self, "_secant", None) is not None:
            self._secant.reset()

    def _new_target(self, target) -> bool:
        """True when ``target`` differs from the last step's (values or mask; kept as a copy:
        an in-place edit counts too). The first step of an episode is not a change."""
        last = getattr(self, "_target", None)
        self._target = (target.values.detach().clone(), target.mask.detach().clone())
        if last is None:
            return False
        values, mask = last
        if values.shape != target.values.shape or not torch.equal(mask, target.mask):
            return True
        new = target.values.detach()
        return not bool(((values == new) | (values.isnan() & new.isnan())).all())

    def _restart_for_target(self) -> None:
        """A new target within an episode: what is measured against the target starts again
        (iteration count, error history and holds, the level, the step damping, momentum);
        what describes the tissue stays (the estimator's window, the adapted gain and nu,
        the model correction, the last observation). The error history of the old target
        had held the scene "stalled" for good."""
        self.iteration = 0
        self._history: list[Tensor] = []
        # per scene: (status, the error it is held against, reason) of a lasting hold
        self._holds: list[tuple[str, float, str] | None] = []
        self._level: Tensor | None = None
        self._since_refine: Tensor | None = None
        self._step_factor: Tensor | None = None
        self._last_linear: Tensor | None = None  # (B, G, d) the last linear command sent

    # ------------------------------------------------------------------ helpers
    def _nu(self, B: int, like: Tensor) -> Tensor:
        nu = self.bem.nu.detach()
        if nu.dim() == 1 and nu.shape[0] not in (1, B):
            raise ShapeError(f"nu: the servo holds one nu per scene for {nu.shape[0]} scenes, "
                             f"got a batch of {B} (make the servo with nu of shape ({B},))")
        return nu.to(like).expand(B).clone()

    def _check(self, current, target, gripper_points: Tensor) -> int:
        for name, sig in (("current", current), ("target", target)):
            if not isinstance(sig, ShapeSignal):
                raise ShapeError(f"{name}: expected a ShapeSignal, got {type(sig).__name__}")
        if current.kind != target.kind:
            raise ShapeError(
                f"target: expected the modality of current ({current.kind!r}), got {target.kind!r}"
            )
        B = current.batch_size
        if target.batch_size not in (1, B):
            raise ShapeError(f"target: expected batch size 1 or {B}, got {target.batch_size}")
        d = 3 if current.kind == "surface" else current.values.shape[1]
        check_shape(gripper_points, [B, "G", d], "gripper_points")
        if gripper_points.shape[1] == 0:
            raise ShapeError(f"gripper_points: expected (B, G, {d}) with G >= 1, got G = 0")
        # a NaN or inf anywhere reaches the sum: the element-wise test runs only then
        if not math.isfinite(float(gripper_points.detach().sum())) \
                and not bool(torch.isfinite(gripper_points).all()):
            raise ShapeError("gripper_points: expected finite values, got NaN or inf")
        return d

    # ------------------------------------------------------------------ control step
    def forward(self, current: ShapeSignal, target: ShapeSignal, gripper_points: Tensor):
        """One control step.

        Args:
            current: ShapeSignal (B scenes) of the observed shape.
            target: ShapeSignal of the same modality and sampling (B or 1 scenes).
            gripper_points: (B, G, d) gripper points in the feedback's frame (pixels for image
                feedback, metres for 3D), inside the observed body (2D) or on/near it (3D).

        Returns:
            (:class:`ServoCommand`, :class:`ServoInfo`).

        A scene whose observation the BEM cannot take (a self-crossing outline, a gripper
        point it cannot keep inside) holds with status "invalid" and the model's message as
        its reason; the other scenes of the batch go on as if alone.

        A step whose batch size, sampling, modality or gripper count differs from the last
        one starts a new episode (:meth:`reset`); so does a change of the observations'
        dtype or device, with a warning. A new target (other values or mask) restarts what
        is measured against it (iterations, error history and holds, the level, step
        damping, momentum) and keeps what describes the tissue (the estimator's window,
        the adapted gain and nu, the model correction).

        Raises:
            ShapeError: mismatched modalities or sizes, non-finite gripper points.
        """
        d = self._check(current, target, gripper_points)
        # state left by steps under inference_mode is made of inference tensors, which an
        # ordinary step cannot update in place: thaw it once when the mode changes back
        if torch.is_inference_mode_enabled():
            self.__dict__["_inference_state"] = True
        elif self.__dict__.pop("_inference_state", False):
            thaw(self)
        if self._secant is not None and current.kind == "surface":  # (before any work)
            raise ShapeError("model_update='broyden': contours and curves only (a surface's "
                             "slab has unseen nodes whose motion is not measured)")
        B, G = gripper_points.shape[:2]
        dtype, dev = current.values.dtype, current.values.device
        if target.batch_size == 1 and B > 1:
            target = dataclasses.replace(
                target, values=target.values.expand(B, *target.values.shape[1:]),
                mask=target.mask.expand(B, *target.mask.shape[1:]),
                completeness=target.completeness.expand(B),
            )
        if target.values.dtype != dtype or target.values.device != dev:
            target = target.to(dtype=dtype, device=dev)
        points = gripper_points.to(device=dev, dtype=dtype)
        # a new batch, sampling, modality or gripper count is a new episode (the windows and
        # histories of the old one do not fit it)
        signature = (B, current.kind, tuple(current.values.shape[1:]), G, dtype, dev)
        if self._signature is not None and self._signature != signature:
            if self._signature[:4] == signature[:4]:  # only the dtype or device changed
                warnings.warn(
                    f"ShapeServo: the observations changed from {self._signature[4]} on "
                    f"{self._signature[5]} to {dtype} on {dev} within an episode, so it "
                    "starts again (reset(): the adapted gain, the estimator's window and the "
                    "level are dropped); convert the observations to keep it", stacklevel=2)
            self.reset()
        self._signature = signature
        if self._new_target(target):
            self._restart_for_target()
        if self._level is None:
            self._level = torch.full((B,), self.start_level, dtype=torch.long, device=dev)
            self._since_refine = torch.zeros(B, dtype=torch.long, device=dev)

        # the alignment also returns the correspondence (what :func:`correspond` computes
        # from its shift: the same shifted values and mask, computed once)
        blind = None
        if self.hidden_length == "target" and current.kind == "contour" \
                and not bool(current.mask.all()):
            current = _respace_to_target(current, target)
        try:
            alignment, moved, moved_mask = _align(
                current, target, levels=self.levels, allow_scale=self.allow_scale,
                max_angle=self.max_angle)
        except ShapeError:
            # some scene shows too little to be aligned: those below min_completeness hold
            # as "occluded" (as a scene that can still be aligned does) while the others go
            # on; they are computed on the target's samples in place of their own, and
            # their motion is kept from the estimator (see _estimate)
            seen_fraction = current.completeness.to(dtype)
            blind = seen_fraction < self.min_completeness
            if not bool(blind.any()):
                empty = torch.nonzero(seen_fraction <= 0).flatten().tolist()
                if empty:  # (else the message named the alignment's internal weights)
                    raise ShapeError(
                        f"current: scene(s) {empty} show nothing of the target (completeness "
                        f"0) and min_completeness = {self.min_completeness:g} does not hold "
                        "them: raise min_completeness above 0 to hold such scenes as "
                        "occluded while the others go on") from None
                raise
            current = _substitute(current, target, blind)
            alignment, moved, moved_mask = _align(
                current, target, levels=self.levels, allow_scale=self.allow_scale,
                max_angle=self.max_angle)
        if current.kind == "contour":
            cur = dataclasses.replace(current, values=moved, mask=moved_mask,
                                      samples_per_segment=None)
        else:
            cur = current
        both = cur.mask & target.mask.to(dev)
        # (aligned carries cur's mask and its completeness relative to the target)
        completeness = alignment.aligned.completeness if current.kind != "surface" else \
            both.flatten(1).to(dtype).mean(1)
        du = target.values - cur.values  # (B, C, ...) per sample
        sq = _channel_sum(du**2).flatten(1)
        w = both.flatten(1).to(dtype)
        error = torch.sqrt((w * sq).sum(1) / w.sum(1).clamp_min(1))
        if blind is not None:  # not measured: NaN (the supervisor holds them first)
            completeness = torch.where(blind, seen_fraction, completeness)
            error = torch.where(blind, torch.full_like(error, float("nan")), error)
        observed = bool(both.all())
        du_filled = du if observed else _fill(du, both, current.kind)
        cur_b = dataclasses.replace(cur, mask=both)
        tgt_b = dataclasses.replace(target, mask=both)
        du_b = dataclasses.replace(cur, values=du_filled, mask=both)
        if current.kind == "surface":
            cur_shape = WaveletShape.from_signal(cur_b, self.levels)
            tgt_shape = WaveletShape.from_signal(tgt_b, self.levels)
            du_shape = WaveletShape.from_signal(du_b, self.levels)
        else:
            # the three share one mask: propagate it once; the values were checked finite
            # by the alignment (du and the shifted values follow from them)
            check_power_of_two_divisible(cur.values.shape[-1], self.levels, "signal.values")
            masks = _unit_masks(both, self.levels, dtype) if observed else \
                propagate_mask1d(both, self.levels, dtype=dtype)
            cur_shape = WaveletShape._from_checked(cur_b, self.levels, masks)
            tgt_shape = WaveletShape._from_checked(tgt_b, self.levels, masks)
            du_shape = WaveletShape._from_checked(du_b, self.levels, masks)
        wavelet_error = cur_shape.distance(tgt_shape)
        if blind is not None:
            wavelet_error = torch.where(blind, torch.full_like(wavelet_error, float("nan")),
                                        wavelet_error)

        nu = self._nu(B, points)
        levels_now = [int(self._level[0])] if B == 1 else torch.unique(self._level).tolist()
        single = len(levels_now) == 1  # every scene at one level: no gathers or scatters
        bem_rotation = self.rotation_source == "bem" and self.rotation_gain > 0
        cur_b = dataclasses.replace(cur, mask=both)

        def model(q: int, idx: Tensor, whole: bool):
            """The BEM prediction for scenes ``idx`` at level q (``whole``: idx is every
            scene, in order): (predicted (n, G, d), condition (n,), BEM rotation (n, G, k) or
            None, the estimator's step data)."""
            n = len(idx)
            shape_q = cur_shape if whole else WaveletShape.from_signal(
                _select(cur_b, idx), self.levels)
            offset = None
            if self.hidden == "interpolate" or current.kind == "surface":
                # whole boundary: positions from the filled current signal, every element kept
                # (nodes(q) is a channel-last view of (B, C, n) coefficients: made contiguous
                # once, every element-wise pass over it and the pairs built from it below is a
                # contiguous loop instead of a strided one, ~2-3x faster for big batches)
                boundary, offset = self._boundary(shape_q.nodes(q).contiguous(), current.kind)
            else:
                boundary = Boundary.from_shape(shape_q, q, threshold=self.node_threshold)
            du_nodes = du_shape.nodes(q)
            du_nodes = (du_nodes if whole else du_nodes[idx]).reshape(n, -1, d)
            p = points if whole else points[idx]
            if offset is not None:
                # surfaces: a slab under the seen surface whose underside moves with it (or
                # stays, slab_underside); the gripper's material point is evaluated
                # gripper_depth into the slab, and kept inside the slab's side walls
                du_nodes = torch.cat([du_nodes, du_nodes], 1)
                if self.slab_underside == "fixed":
                    du_nodes = _hold_underside(du_nodes)
                p = _keep_inside_grid(p, shape_q.nodes(q), offset) + self.gripper_depth * offset[:, None]
            elif current.kind != "surface":
                # (a far-outside gripper is refused only where the whole outline is seen:
                # across a hidden arc the boundary is a stand-in, the fill's chord, and a
                # gripper under the occluder can lie far outside it)
                seen = current.completeness if whole else current.completeness[idx]
                p = _keep_inside(p, boundary.nodes, closed=current.kind == "contour",
                                 refuse_far=seen >= 1.0)
            nu_q = nu if whole else nu[idx]
            if (self.estimator is None and not bem_rotation
                    and not (torch.is_grad_enabled()
                             and (boundary.nodes.requires_grad or p.requires_grad))):
                # nothing needs the nu-free parts after this step (no estimator, no gradient
                # rows) and A needs no graph (nu_q is detached, see _nu): the module's one-nu
                # path (premixed closed forms in 2D), with this group's own nu where the
                # module's does not fit it (per-scene nu, a subset of the scenes)
                fits = whole or self.bem.nu.numel() == 1
                with torch.no_grad():
                    parts, A = None, self.bem.jacobian(boundary, p, nu=None if fits else nu_q)
            else:
                parts = self.bem.precompute(boundary, p, gradient=bem_rotation)
                A = parts.jacobian(nu_q)
            pred = (A @ du_nodes.reshape(n, -1, 1)).reshape(n, G, d)
            rot = None
            if bem_rotation:
                # the local rotation of the predicted field at the grippers, with this group's
                # own nu (one per scene when the estimator runs)
                grad = parts.gradient_operator(nu_q) @ du_nodes.reshape(n, -1, 1)
                rot = local_rotation(grad.reshape(n, G, d, d)).reshape(n, G, -1)
            # which nodes were seen (2D/3D curves and contours): the estimator interpolates
            # the observed motion across the hidden ones, as the command does with du
            seen = None if observed or current.kind == "surface" else \
                shape_q.node_mask(q, self.node_threshold)
            if self._secant is not None:
                # (the grippers' measured points, not the BEM's kept-inside ones)
                secant_in.append((q, idx, A.detach(), du_nodes, shape_q.nodes(q).reshape(n, -1, d),
                                  points if whole else points[idx], seen))
            data = (idx, parts, du_nodes.new_tensor(0) if offset is None else offset,
                    boundary.nodes.detach(), seen)
            return pred, _condition(A.detach()), rot, data

        groups, step_data, failed = [], {}, {}
        secant_in: list = []  # model_update: each group's (q, idx, A, du, nodes, points, seen)
        if self._secant is not None:
            self._secant.begin(B, dev)
        for q in levels_now:
            idx = torch.arange(B, device=dev) if single else torch.nonzero(self._level == q).flatten()
            try:
                pred, cond, rot, step_data[q] = model(q, idx, single)
                groups.append((idx, pred, cond, rot))
            except ValueError:  # (ShapeError included) a scene the model cannot take:
                # each scene of the group alone, so that only the offending ones hold (with
                # the model's message as their reason); the estimator gets no step of this
                # level from this call (this update and the next would need its data)
                for i in idx.tolist():
                    one = torch.tensor([i], device=dev)
                    try:
                        pred, cond, rot, _ = model(q, one, B == 1)
                        groups.append((one, pred, cond, rot))
                    except ValueError as exc:  # (its "scene 0" is scene i of the batch)
                        failed[i] = re.sub(r"\bscene(\(s\))? (\[)?0\b",
                                           lambda m, i=i: f"scene{m[1] or ''} {m[2] or ''}{i}",
                                           str(exc))
        # (the BEM rotation is read only with rotation_source "bem"; with a zero gain it has
        # no rows and stays zero)
        omega_bem = None
        if single and not failed:
            _, predicted, condition, omega_bem = groups[0]
        else:
            predicted = torch.zeros(B, G, d, dtype=dtype, device=dev)
            condition = torch.full((B,), float("nan"), dtype=dtype, device=dev)
            for idx, pred, cond, rot in groups:
                predicted[idx], condition[idx] = pred, cond
                if rot is not None:
                    if omega_bem is None:
                        omega_bem = torch.zeros(B, G, rot.shape[-1], dtype=dtype, device=dev)
                    omega_bem[idx] = rot
        if omega_bem is None and self.rotation_source == "bem":
            omega_bem = torch.zeros(B, G, 1 if d == 2 else 3, dtype=dtype, device=dev)

        self._estimate(step_data, points, closed=current.kind == "contour", blind=blind)

        # ---------------------------------------------------------- command
        gain = self._gain(B, predicted)
        if self._secant is None:
            linear = self._saturate((gain * self._damping(error))[:, None, None] * predicted)
        else:  # the law's step with the corrected boundary response
            step = gain[:, None, None] * predicted  # (scenes with no model hold below)
            for q, idx, A, du_q, nodes_q, p_q, seen_q in secant_in:
                usable = None if blind is None else ~blind[idx]
                step[idx] = self._secant.step(q, idx, A, du_q, nodes_q, p_q, gain[idx],
                                              seen=seen_q, usable=usable)
            self._secant.end()
            linear = self._saturate(self._damping(error)[:, None, None] * step)
        if self.momentum > 0 and self._last_linear is not None:
            # adaptive restart: a scene whose error rose since the last step drops the term
            # (the direction it kept was wrong; the plain step is already halved)
            beta = torch.where(self._rose, 0.0, self.momentum).to(linear)[:, None, None]
            linear = self._saturate(linear + beta * self._last_linear.to(linear))
        if d == 2:
            if self.rotation_source == "bem":
                angular = self.rotation_gain * omega_bem[..., 0]
            else:
                angular = self.rotation_gain * alignment.angle.to(dtype)[:, None].expand(B, G)
            approach = -self.scale_gain * (alignment.scale.to(dtype) - 1)[:, None].expand(B, G)
        else:
            if self.rotation_source == "bem":
                angular = self.rotation_gain * omega_bem
            else:
                angular = self.rotation_gain * _axis_angle(alignment.rotation.to(dtype))[:, None]
                angular = angular.expand(B, G, 3)
            approach = torch.zeros(B, G, dtype=dtype, device=dev)

        level_used = self._level.clone()
        status, reason = self._supervise(error, completeness)
        if failed:  # the model could not be built for these scenes: they hold, and say why
            # (a scene that sees too little holds as "occluded" first: that is why its model
            # failed, e.g. no element left to build it from; a blind scene's stand-in is
            # one of them, and its model failing says nothing)
            failed = {b: m for b, m in failed.items() if status[b] != "occluded"}
            status = tuple("invalid" if b in failed else st for b, st in enumerate(status))
            reason = tuple(f"model: {failed[b]}; holding" if b in failed else r
                           for b, r in enumerate(reason))
        held = [s not in ("running", "refining") for s in status]
        if any(held):  # (with no held scene the factor is all ones: nothing to do)
            keep = (~torch.tensor(held, device=dev)).to(dtype)
            linear = linear * keep[:, None, None]
            angular = angular * (keep[:, None, None] if angular.dim() == 3 else keep[:, None])
            approach = approach * keep[:, None]
        # a NaN or inf anywhere reaches this sum: the per-scene test runs only when it is not
        # finite (or overflowed)
        total = torch.cat([linear.detach().flatten(), angular.detach().flatten(),
                           approach.detach().flatten()]).sum()
        bad = None
        if not math.isfinite(float(total)):
            bad = ~(torch.isfinite(linear).flatten(1).all(1)
                    & torch.isfinite(angular).flatten(1).all(1)
                    & torch.isfinite(approach).flatten(1).all(1))
        if bad is not None and bool(bad.any()):  # never a non-finite command: hold and say so
            linear = torch.where(bad[:, None, None], torch.zeros_like(linear), linear)
            angular = torch.where(bad.reshape(-1, *[1] * (angular.dim() - 1)),
                                  torch.zeros_like(angular), angular)
            approach = torch.where(bad[:, None], torch.zeros_like(approach), approach)
            status = tuple("invalid" if b else s for s, b in zip(status, bad.tolist(), strict=True))
            reason = tuple("non-finite model prediction; holding" if b else r
                           for r, b in zip(reason, bad.tolist(), strict=True))
        if self.momentum > 0:  # (a held scene sent zero: it restarts without momentum)
            self._last_linear = linear.detach()
        self.iteration += 1
        info = ServoInfo(
            error=error.detach(), error_unit="px" if d == 2 else "m",
            wavelet_error=wavelet_error.detach(), completeness=completeness.detach(),
            nu=nu.detach(), level=level_used, status=status, reason=reason,
            iteration=self.iteration, alignment=alignment, predicted=predicted.detach(),
            jacobian_condition=condition,
        )
        return ServoCommand(linear.detach(), angular.detach(), approach.detach()), info

    def _boundary(self, nodes: Tensor, kind: str) -> tuple[Boundary, Tensor | None]:
        """The BEM boundary of the current nodes; for surfaces also the slab offset (B, 3)."""
        if kind != "surface":
            return Boundary.polyline(nodes, kind == "contour"), None
        B, h, w, _ = nodes.shape
        top = nodes.reshape(B, h * w, 3)
        axis = torch.as_tensor(self.view_axis, dtype=nodes.dtype, device=nodes.device)
        axis = axis / axis.norm()
        if self.slab_thickness is None:
            extent = (top.amax(1) - top.amin(1)).norm(dim=-1)  # (B,)
            thickness = 0.2 * extent
        else:
            thickness = torch.full((B,), float(self.slab_thickness), dtype=nodes.dtype,
                                   device=nodes.device)
        offset = thickness[:, None] * axis  # (B, 3): from the seen surface into the tissue
        return Boundary.slab(nodes, offset), offset

    def _saturate(self, linear: Tensor) -> Tensor:
        """(B, G, d) commands with every gripper's norm cut to ``max_step`` (if set)."""
        if self.max_step is None:
            return linear
        norm = torch.linalg.vector_norm(linear, dim=-1, keepdim=True)
        return linear * torch.clamp(self.max_step / norm.clamp_min(1e-300), max=1.0)

    def _damping(self, error: Tensor) -> Tensor:
        """(B,) step factor in (0, 1]: halved whenever a scene's error rose since the last
        step, regrown by 25 % per step while it falls (a step-size safeguard: the model is
        an approximation, and a step that made things worse was too long). Sets
        ``self._rose`` (B,) for the momentum's restart."""
        if self._step_factor is None or self._step_factor.shape != error.shape:
            self._step_factor = torch.ones_like(error)
        self._rose = torch.zeros_like(error, dtype=torch.bool)
        if self._history:
            rose = self._rose = error > 1.02 * self._history[-1].to(error)
            self._step_factor = torch.where(rose, 0.5 * self._step_factor,
                                            (1.25 * self._step_factor).clamp(max=1.0))
            self._step_factor = self._step_factor.clamp(min=1.0 / 16)
        return self._step_factor

    def _gain(self, B: int, like: Tensor) -> Tensor:
        """(B,) gain per scene: fixed, or the estimated scale s once there is one."""
        gain = torch.full((B,), self.gain, dtype=like.dtype, device=like.device)
        if not self.adapt_gain or self.estimator.scale is None:
            return gain
        s = self.estimator.scale.to(like)
        if s.shape != (B,):
            return gain
        used = self._has_motion if self._has_motion is not None else torch.zeros_like(gain, dtype=bool)
        return torch.where(used, s.clamp(*self.gain_bounds), gain)

    def _estimate(self, step_data: dict, points: Tensor, *, closed: bool,
                  blind: Tensor | None = None) -> None:
        """Feed the observed boundary motion and gripper motion of the last step to nu's
        estimator (scenes whose level did not change; not the scenes ``blind`` (B,) now or
        at the last step, whose boundary was the target's stand-in)."""
        if self.estimator is None:
            return
        prev, self._previous = self._previous, {"data": step_data, "points": points.detach(),
                                                "blind": blind}
        if prev is None:
            return
        B = points.shape[0]
        unseen = blind if prev["blind"] is None else prev["blind"] if blind is None \
            else blind | prev["blind"]
        steps = []
        for q, (idx, _parts, offset, nodes, seen) in step_data.items():
            if q not in prev["data"]:
                continue
            pidx, pparts, _poffset, pnodes, pseen = prev["data"][q]
            stay = None
            if pidx.shape != idx.shape or not bool((pidx == idx).all()):
                # the previous step's group at this level has changed: the scenes still in it
                # give their motion, those that moved to another level zero motion (skipped,
                # as a scene alone skips the step where its level changes)
                pos = torch.full((B,), -1, dtype=torch.long, device=idx.device)
                pos[idx] = torch.arange(len(idx), device=idx.device)
                here = pos[pidx]
                stay = here >= 0
                if not bool(stay.any()):
                    continue
                nodes_now = pnodes.clone()
                nodes_now[stay] = nodes[here[stay]]
                if seen is not None:
                    seen_now = pseen.clone() if pseen is not None else torch.ones(
                        len(pidx), seen.shape[1], dtype=torch.bool, device=seen.device)
                    seen_now[stay] = seen[here[stay]]
                    seen = seen_now
                nodes = nodes_now
            du = nodes - pnodes
            if offset.dim() > 0 and self.slab_underside == "fixed":
                du = _hold_underside(du)  # as the model has it
            if seen is not None or pseen is not None:
                du = _seen_motion(du, seen, pseen, closed=closed)
            du = du.reshape(len(pidx), -1)
            dp = (points[pidx] - prev["points"][pidx]).reshape(len(pidx), -1)
            if stay is not None:
                dp = dp * stay[:, None].to(dp.dtype)
            if unseen is not None:  # zero motion: the estimator skips the step
                dp = dp * (~unseen[pidx])[:, None].to(dp.dtype)
            steps.append((pparts, du, dp, None if len(pidx) == B and stay is None else pidx))
        if not steps:
            return
        if len(steps) == 1 and steps[0][3] is None:
            self.estimator.update(*steps[0][:3])
        else:  # level groups: each its scenes' windows (a scene alone gets the same), one
            # re-estimate for the step
            self.estimator.update_groups(steps, B)
        used = self.estimator.history[-1]["used"].to(torch.bool)
        self._has_motion = used if self._has_motion is None else self._has_motion | used

    def _supervise(self, error: Tensor, completeness: Tensor) -> tuple[tuple, tuple]:
        """Per-scene status and reason; updates the level for coarse-to-fine refinement."""
        self._history.append(error.detach())
        # the window's errors: hist[-i] of the stacked (k, B) window is self._history[-i]
        n_hist = min(len(self._history), self.stall_window + 1)
        self._since_refine += 1
        # Python floats once per call (one conversion per tensor, not one per scene)
        errors, fractions = error.tolist(), completeness.tolist()
        since = self._since_refine.tolist()
        past: dict = {}
        status, reason = [], []
        B = error.shape[0]
        if len(self._holds) != B:
            self._holds = [None] * B
        margin = self.hold_margin

        def lasting(b: int, e: float, hold, kind: str) -> bool:
            """Keep scene b's ``kind`` hold while e is within the margin of its error."""
            if hold is None or margin is None or hold[0] != kind or e > (1 + margin) * hold[1]:
                return False
            status.append(kind)
            reason.append(f"{hold[2]} (now {e:.4g}, within the {100 * margin:.0f} % hold "
                          "margin): holding")
            self._holds[b] = hold
            return True

        for b in range(B):
            e = errors[b]
            hold, self._holds[b] = self._holds[b], None  # (kept below while it lasts)
            if fractions[b] < self.min_completeness:
                status.append("occluded")
                reason.append(f"completeness {fractions[b]:.2f} below "
                              f"{self.min_completeness:.2f}: holding still")
                continue
            if e <= self.tolerance:
                status.append("converged")
                reason.append(f"error {e:.4g} <= tolerance {self.tolerance:.4g}")
                self._holds[b] = ("converged", self.tolerance, reason[-1])
                continue
            if self.iteration >= self.max_iterations:
                status.append("timeout")
                reason.append(f"{self.max_iterations} iterations reached (error {e:.4g})")
                continue
            if lasting(b, e, hold, "converged"):
                continue
            window = int(min(since[b], n_hist - 1))
            stalled = False
            if window >= self.stall_window:
                if window not in past:
                    past[window] = self._history[-window - 1].tolist()
                old = past[window][b]
                stalled = e > (1 - self.stall_ratio) * old
            if stalled and self.coarse_to_fine and int(self._level[b]) > self.min_level:
                self._level[b] -= 1
                self._since_refine[b] = 0
                status.append("refining")
                reason.append(f"error stopped falling at Q={int(self._level[b]) + 1}; "
                              f"refining to Q={int(self._level[b])}")
                continue
            if stalled:
                status.append("stalled")
                reason.append(f"error {e:.4g} fell less than {100 * self.stall_ratio:.0f} % "
                              f"over {self.stall_window} iterations")
                # held against its first stalled error (a hold kept so far keeps its own)
                self._holds[b] = hold if hold is not None and hold[0] == "stalled" else (
                    "stalled", e, reason[-1])
                continue
            if lasting(b, e, hold, "stalled"):
                continue
            status.append("running")
            reason.append("")
        return tuple(status), tuple(reason)

    def extra_repr(self) -> str:
        return (f"levels={self.levels}, level={self.start_level}, gain={self.gain}, "
                f"max_step={self.max_step}, momentum={self.momentum}, tolerance={self.tolerance}, "
                f"estimator={self.estimator is not None}")


_UNIT_MASKS: dict = {}


def _unit_masks(mask: Tensor, levels: int, dtype: torch.dtype) -> list[Tensor]:
    """``propagate_mask1d(mask, levels, dtype=dtype)`` of an all-True (B, N) mask: every
    block fully observed, ones (the same values: (1 + 1) / 2 = 1); cached per shape, dtype
    and device (never written to)."""
    key = (tuple(mask.shape), levels, dtype, mask.device)
    masks = _UNIT_MASKS.get(key)
    if masks is None:
        B, N = mask.shape
        with torch.inference_mode(False):  # normal tensors, usable by autograd later
            masks = [torch.ones(B, N >> levels, dtype=dtype, device=mask.device)]
            masks += [torch.ones(B, N >> j, dtype=dtype, device=mask.device)
                      for j in range(levels, 0, -1)]
        masks[1] = masks[0]  # (the first two entries are one tensor, as propagate_mask1d's)
        if len(_UNIT_MASKS) > 32:
            _UNIT_MASKS.clear()
        _UNIT_MASKS[key] = masks
    return masks


def _respace_to_target(current: ShapeSignal, target: ShapeSignal) -> ShapeSignal:
    """A partly hidden closed contour resampled so that its seen arcs keep the target's
    sample spacing: the hidden runs (whatever stands in for them, e.g. a chord) get the
    length the target's perimeter leaves them, shared in proportion to their own (at least
    5 % of it). Values (B, 2, N) and mask (B, N) as ``current``'s."""
    pts = current.values.transpose(1, 2)  # (B, N, 2)
    B, N, _ = pts.shape
    seg = (torch.roll(pts, -1, 1) - pts).norm(dim=-1)  # (B, N), segment k: k -> k + 1
    seen = current.mask & torch.roll(current.mask, -1, 1)
    tp = target.values.transpose(1, 2)
    L_t = (torch.roll(tp, -1, 1) - tp).norm(dim=-1).sum(1)  # (B,)
    L_seen = (seg * seen).sum(1)
    L_hid = (seg * ~seen).sum(1)
    left = (L_t - L_seen).clamp_min(0.05 * L_t)
    scale = torch.where(L_hid > 0, left / L_hid.clamp_min(1e-300), torch.ones_like(L_hid))
    vseg = torch.where(seen, seg, seg * scale[:, None])
    cum = torch.cat([torch.zeros_like(vseg[:, :1]), torch.cumsum(vseg, 1)], 1)
    total = cum[:, -1:]
    t = total * torch.arange(N, dtype=pts.dtype, device=pts.device) / N
    vals, idx = _interp_at(pts.contiguous(), cum, vseg.contiguous(), t, True)
    mask = seen.gather(1, idx)
    return ShapeSignal(vals.transpose(1, 2).contiguous(), mask, mask.to(pts.dtype).mean(1),
                       "contour")


def _hold_underside(du: Tensor) -> Tensor:
    """Slab nodal motion (n, 2K, d), the seen surface's K nodes then their underside copies
    (:meth:`Boundary.slab`'s order), with the underside held still (``slab_underside``
    "fixed")."""
    half = du.shape[1] // 2
    return torch.cat([du[:, :half], torch.zeros_like(du[:, half:])], 1)


def _axis_angle(R: Tensor) -> Tensor:
    """(B, 3, 3) rotation -> (B, 3) axis-angle (small and moderate angles)."""
    cos = ((R.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2).clamp(-1, 1)
    angle = torch.acos(cos)
    v = torch.stack([R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]], -1)
    s = torch.sin(angle)
    factor = torch.where(s.abs() > 1e-9, angle / (2 * s).where(s.abs() > 1e-9, torch.ones_like(s)),
                         torch.full_like(s, 0.5))
    return v * factor[:, None]
