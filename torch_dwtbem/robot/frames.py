"""Placing a PSM base (its RCM) in the world, and tool-tip twists between world and base
frames."""

from __future__ import annotations

from collections.abc import Sequence

import torch

from .._checks import (
    as_float_tensor,
    check_finite,
    check_shape,
)
from .kinematics import PSM, _check_rigid, _skew


def psm_nominal_joints(insertion: float = 0.12, *, dtype=torch.float64, device=None
                       ) -> torch.Tensor:
    """(6,) the nominal configuration (0, 0, insertion, 0, 0, 0): wrist straight."""
    return torch.tensor([0.0, 0.0, insertion, 0.0, 0.0, 0.0], dtype=dtype, device=device)


def psm_base_pose_for(
    tip_world: torch.Tensor,
    *,
    psm: PSM | None = None,
    insertion: float = 0.12,
    approach: Sequence[float] | torch.Tensor = (0.0, 0.0, -1.0),
    roll: float = 0.0,
) -> torch.Tensor:
    """World pose of a PSM base (RCM) so that the nominal configuration reaches a point.

    With ``q = psm_nominal_joints(insertion)`` (wrist straight) the tool tip lands on
    ``tip_world`` and the shaft (RCM -> tip) points along ``approach``; ``roll`` turns the
    base about that direction. The RCM then sits ``insertion - 0.0065`` m back along the
    shaft from the tip.

    Args:
        tip_world: (3,) or (B, 3) target tool-tip positions in the world (camera) frame.
        psm: the kinematics (None: the shipped PSM).
        insertion: nominal insertion [m], within the insertion limits.
        approach: (3,) or (B, 3) shaft direction in the world frame (normalised here).
        roll: rotation [rad] of the base about the approach direction.

    Returns:
        (4, 4) or (B, 4, 4) base poses ``T_world_base``.
    """
    tip = as_float_tensor(tip_world, "tip_world")
    single = tip.dim() == 1
    tip = tip.reshape(1, 3) if single else tip
    check_shape(tip, ["B", 3], "tip_world")
    check_finite(tip, "tip_world")
    psm = psm if psm is not None else PSM.from_urdf()
    lo, hi = float(psm.lower[2]), float(psm.upper[2])
    if not lo <= insertion <= hi:
        raise ValueError(f"insertion: expected a value in [{lo}, {hi}], got {insertion}")
    a = as_float_tensor(approach, "approach").to(dtype=tip.dtype, device=tip.device)
    a = a.reshape(1, 3).expand(tip.shape[0], 3) if a.dim() == 1 else a
    check_shape(a, [tip.shape[0], 3], "approach")
    check_finite(a, "approach")
    na = a.norm(dim=1, keepdim=True)
    if bool((na < 1e-12).any()):
        raise ValueError("approach: expected a non-zero direction")
    a = a / na
    q = psm_nominal_joints(insertion, dtype=tip.dtype, device=tip.device)[None]
    frames, T_tip = psm._frames(q)
    d_b = frames[:, 2, :3, 2]  # insertion axis: RCM -> tip, base coordinates (1, 3)
    d_b = d_b / d_b.norm(dim=1, keepdim=True)
    # minimal rotation taking d_b to a (Rodrigues); antiparallel: a half turn about x or y
    axis = torch.linalg.cross(d_b.expand_as(a), a, dim=1)
    s = axis.norm(dim=1)
    cth = (d_b * a).sum(1)
    K = _skew(axis / s.clamp_min(1e-300)[:, None])
    th = torch.atan2(s, cth)
    eye = torch.eye(3, dtype=tip.dtype, device=tip.device)
    R = eye + torch.sin(th)[:, None, None] * K + (1 - torch.cos(th))[:, None, None] * (K @ K)
    anti = (s < 1e-9) & (cth < 0)
    if bool(anti.any()):
        perp = torch.linalg.cross(d_b, torch.tensor([[1.0, 0, 0]], dtype=tip.dtype,
                                                    device=tip.device), dim=1)
        if float(perp.norm()) < 1e-6:
            perp = torch.linalg.cross(d_b, torch.tensor([[0, 1.0, 0]], dtype=tip.dtype,
                                                        device=tip.device), dim=1)
        perp = perp / perp.norm()
        Rh = 2 * perp.T @ perp - eye
        R = torch.where(anti[:, None, None], Rh, R)
    Kr = _skew(a)
    r = torch.as_tensor(float(roll), dtype=tip.dtype, device=tip.device)
    Rroll = eye + torch.sin(r) * Kr + (1 - torch.cos(r)) * (Kr @ Kr)
    R = Rroll @ R
    T = torch.zeros(tip.shape[0], 4, 4, dtype=tip.dtype, device=tip.device)
    T[:, :3, :3] = R
    T[:, :3, 3] = tip - (R @ T_tip[:, :3, 3:]).squeeze(-1)
    T[:, 3, 3] = 1.0
    return T[0] if single else T


def _rotate_twist(twist: torch.Tensor, base_pose: torch.Tensor, transpose: bool) -> torch.Tensor:
    twist = as_float_tensor(twist, "twist")
    check_shape(twist, ["B", 6], "twist")
    check_finite(twist, "twist")
    base_pose = as_float_tensor(base_pose, "base_pose").to(dtype=twist.dtype,
                                                          device=twist.device)
    if base_pose.dim() == 2:
        check_shape(base_pose, [4, 4], "base_pose")
        base_pose = base_pose.expand(twist.shape[0], 4, 4)
    check_shape(base_pose, [twist.shape[0], 4, 4], "base_pose")
    _check_rigid(base_pose, "base_pose")
    R = base_pose[:, :3, :3]
    R = R.transpose(1, 2) if transpose else R
    v = (R @ twist[:, :3, None]).squeeze(-1)
    w = (R @ twist[:, 3:, None]).squeeze(-1)
    return torch.cat([v, w], 1)


def twist_world_to_base(twist: torch.Tensor, base_pose: torch.Tensor) -> torch.Tensor:
    """Express tool-tip twists given in the world frame in the PSM base frame.

    The twist is the tool-tip point's velocity and the tool's angular velocity (not a screw
    about the world origin), so only the rotation of the base pose enters.

    Args:
        twist: (B, 6) (v, w) in world coordinates.
        base_pose: (B, 4, 4) or (4, 4) ``T_world_base``.

    Returns:
        (B, 6) (R^T v, R^T w).
    """
    return _rotate_twist(twist, base_pose, True)


def twist_base_to_world(twist: torch.Tensor, base_pose: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`twist_world_to_base`: (B, 6) base-frame twists -> world frame."""
    return _rotate_twist(twist, base_pose, False)
