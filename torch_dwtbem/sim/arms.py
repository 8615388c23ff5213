"""Simulated dVRK PSMs holding the plant's grippers.

Each gripper of each scene is the tool tip of one PSM whose base (the remote centre of motion)
is placed, calibrated, in the world (= camera-calibrated) frame so that the nominal
configuration (wrist straight, 12 cm insertion) puts the tip on the grasp point with the shaft
coming in from above and outside. A world-frame gripper motion becomes a twist, is expressed in
the arm's base frame, goes through the PSM's damped least squares (joint and Cartesian limits),
and the tool tip's *achieved* motion (forward kinematics) is what moves the tissue: joint
limits, the RCM and singularities are part of every step.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from .._checks import ShapeError, as_float_tensor, check_finite, check_shape
from ..robot import PSM, psm_base_pose_for, psm_nominal_joints, rotation_log, twist_world_to_base
from ..robot.kinematics import _positive_option

__all__ = ["PSMRig"]


class PSMRig:
    """B x G simulated PSMs, one per gripper.

    The arms' state is float64 on the grasp points' device; motions are returned in the grasp
    points' dtype.

    Args:
        grasp_points: (B, G, 3) initial tool-tip positions (world) [m], B, G >= 1.
        psm: the kinematics (default: the shipped URDF).
        insertion: nominal insertion [m].
        tilt_deg: shaft angle from vertical; arms come in from outside the grippers' centroid.
        dt: control period [s] (the twist is motion / dt).
        max_linear_speed, max_angular_speed: Cartesian limits [m/s], [rad/s], finite > 0
            (None: none).

    Raises:
        ShapeError: grasp points not (B, G, 3), empty or not finite; ValueError: bad options.
    """

    def __init__(self, grasp_points: Tensor, *, psm: PSM | None = None, insertion: float = 0.12,
                 tilt_deg: float = 30.0, dt: float = 0.5, max_linear_speed: float | None = 0.05,
                 max_angular_speed: float | None = 1.0) -> None:
        grasp_points = as_float_tensor(grasp_points, "grasp_points")
        B, G = check_shape(grasp_points, ["B", "G", 3], "grasp_points").values()
        if B * G == 0:
            raise ShapeError(f"grasp_points: expected at least one scene and one gripper, got "
                             f"{tuple(grasp_points.shape)}")
        check_finite(grasp_points, "grasp_points")
        if not math.isfinite(tilt_deg):
            raise ValueError(f"tilt_deg: expected a finite angle, got {tilt_deg!r}")
        self.dt = _positive_option("dt", dt)
        self.limits = dict(
            max_linear_speed=_positive_option("max_linear_speed", max_linear_speed, none=True),
            max_angular_speed=_positive_option("max_angular_speed", max_angular_speed,
                                               none=True))
        self.psm = psm if psm is not None else PSM.from_urdf()
        self.batch_size, self.num_arms = B, G
        dtype, device = grasp_points.dtype, grasp_points.device
        tips = grasp_points.reshape(B * G, 3).to(torch.float64)
        centre = grasp_points.mean(1, keepdim=True).expand(B, G, 3).reshape(B * G, 3).to(tips)
        radial = tips - centre
        radial[:, 2] = 0
        radial = radial / radial.norm(dim=-1, keepdim=True).clamp_min(1e-9)
        t = math.radians(tilt_deg)
        down = torch.tensor([0.0, 0.0, -1.0], dtype=tips.dtype, device=device)
        approach = -math.sin(t) * radial + math.cos(t) * down
        self.base = torch.stack([
            psm_base_pose_for(tips[i], psm=self.psm, insertion=insertion, approach=approach[i])
            for i in range(B * G)
        ])  # (B*G, 4, 4) T_world_base
        self.q = psm_nominal_joints(insertion, dtype=torch.float64, device=device
                                    ).expand(B * G, 6).clone()
        self.q0 = self.q.clone()
        self.dtype = dtype

    def reset(self) -> None:
        self.q = self.q0.clone()

    def tip_poses(self) -> Tensor:
        """(B, G, 4, 4) tool-tip poses in the world."""
        T = self.base @ self.psm.forward_kinematics(self.q)
        return T.reshape(self.batch_size, self.num_arms, 4, 4)

    def joint_positions(self) -> Tensor:
        """(B, G, 6) joint positions (yaw, pitch, insertion, roll, wrist_pitch, wrist_yaw)."""
        return self.q.reshape(self.batch_size, self.num_arms, 6)

    def move(self, delta: Tensor, rotation: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """Command world-frame tip motions; return the achieved ones.

        Args:
            delta: (B, G, 3) desired translation [m]; rotation: (B, G, 3) axis-angle [rad]
                or None (no rotation, as :meth:`Scene.move_grippers`).

        Returns:
            achieved (delta (B, G, 3), rotation (B, G, 3)) of the tool tips, world frame.

        Raises:
            ShapeError: wrong shapes or non-finite values.
        """
        B, G = self.batch_size, self.num_arms
        d = as_float_tensor(delta, "delta").to(device=self.base.device, dtype=torch.float64)
        check_shape(d, [B, G, 3], "delta")
        check_finite(d, "delta")
        if rotation is None:
            r = torch.zeros_like(d)
        else:
            r = as_float_tensor(rotation, "rotation").to(device=self.base.device,
                                                         dtype=torch.float64)
            check_shape(r, [B, G, 3], "rotation")
            check_finite(r, "rotation")
        before = self.base @ self.psm.forward_kinematics(self.q)
        twist = torch.cat([d, r], -1).reshape(B * G, 6) / self.dt
        twist_base = twist_world_to_base(twist, self.base)
        self.q = self.psm.servo_cv(self.q, twist_base, self.dt, **self.limits)
        after = self.base @ self.psm.forward_kinematics(self.q)
        moved = (after[:, :3, 3] - before[:, :3, 3]).reshape(B, G, 3)
        turned = rotation_log(after[:, :3, :3] @ before[:, :3, :3].transpose(-1, -2))
        return moved.to(self.dtype), turned.reshape(B, G, 3).to(self.dtype)
