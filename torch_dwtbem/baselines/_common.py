"""Shared pieces of the baseline controllers: result type, input checks, saturation.

Private to :mod:`torch_dwtbem.baselines`.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from .._checks import ShapeError, check_finite, check_shape

__all__ = ["BaselineInfo", "check_signal", "check_pair", "saturate"]

_KINDS = ("contour", "curve", "surface")


@dataclass(frozen=True)
class BaselineInfo:
    """What a baseline controller did in one call.

    Attributes:
        error: (B,) feature-space error ``||w * (f* - f)||`` before this step's command.
        status: per scene, one of ``"exploring"`` (data-driven controllers only: the command
            is an exploration move), ``"servoing"``, ``"converged"`` (error below the
            controller's tolerance: zero command).
        jacobian_condition: (B,) condition number sigma_max / sigma_min of the matrix solved
            with this call (data-driven controllers: the Jacobian with its rows weighted by the
            feature weights; ``inf`` when rank deficient, ``nan`` while exploring: no Jacobian
            yet).
        jacobian: (B, F, G*d) the interaction Jacobian estimate (feature per gripper DOF,
            gripper-major DOF order, unweighted), or None while exploring.
        features: (B, F) current features; target_features: (B, F) target features.
        step: number of calls since the last ``reset()`` (0 for the first call).
        updated: (B,) bool, True where the Jacobian was updated online this call (Broyden).
        reason: per scene, why it holds, or empty (None in the constructor: all empty; the
            benchmark's stop rule fills it for the scenes it holds).
    """

    error: torch.Tensor
    status: tuple[str, ...]
    jacobian_condition: torch.Tensor
    jacobian: torch.Tensor | None
    features: torch.Tensor
    target_features: torch.Tensor
    step: int
    updated: torch.Tensor
    reason: tuple[str, ...] | None = None

    def __post_init__(self) -> None:
        # the episode runner reads one reason per scene, as from ShapeServo's info
        if self.reason is None:
            object.__setattr__(self, "reason", ("",) * len(self.status))


def check_signal(signal, name: str) -> dict:
    """Validate a ShapeSignal-like object (values, mask, kind); return bound sizes."""
    for attr in ("values", "mask", "kind"):
        if not hasattr(signal, attr):
            raise ShapeError(
                f"{name}: expected a ShapeSignal (values, mask, kind), "
                f"got {type(signal).__name__} without .{attr}"
            )
    if signal.kind not in _KINDS:
        raise ShapeError(f"{name}.kind: expected one of {_KINDS}, got {signal.kind!r}")
    if signal.kind == "surface":
        sizes = check_shape(signal.values, ["B", "C", "H", "W"], f"{name}.values")
        check_shape(signal.mask, [sizes["B"], sizes["H"], sizes["W"]], f"{name}.mask")
    else:
        sizes = check_shape(signal.values, ["B", "C", "N"], f"{name}.values")
        check_shape(signal.mask, [sizes["B"], sizes["N"]], f"{name}.mask")
    if not signal.values.is_floating_point():
        raise ShapeError(f"{name}.values: expected a floating tensor, got {signal.values.dtype}")
    check_finite(signal.values, f"{name}.values")
    return sizes


def check_pair(current, target) -> dict:
    """Validate a (current, target) pair of signals of the same modality and size."""
    sc = check_signal(current, "current")
    check_signal(target, "target")
    if current.kind != target.kind:
        raise ShapeError(
            f"target.kind: expected {current.kind!r} (the current signal's modality), "
            f"got {target.kind!r}"
        )
    if tuple(target.values.shape) != tuple(current.values.shape):
        raise ShapeError(
            f"target.values: expected {tuple(current.values.shape)} (the current signal's "
            f"shape), got {tuple(target.values.shape)}"
        )
    return sc


def saturate(step: torch.Tensor, max_step: float | None) -> torch.Tensor:
    """Scale each gripper's step (B, G, d) down to norm <= max_step (None: unchanged)."""
    if max_step is None:
        return step
    norm = step.norm(dim=-1, keepdim=True)
    tiny = torch.finfo(step.dtype).tiny
    scale = torch.where(norm > max_step, max_step / norm.clamp_min(tiny), 1.0)
    return step * scale
