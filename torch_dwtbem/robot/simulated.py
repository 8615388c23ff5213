"""A simulated PSM with the dVRK Python client's (CRTK) method names: an ideal servo on
the library's kinematics, batched over arms."""

from __future__ import annotations

import math
from typing import Any

import torch

from .._checks import (
    ShapeError,
    as_float_tensor,
)
from .frames import psm_nominal_joints
from .kinematics import PSM


class _Done:
    """Handle returned by move commands (``.wait()`` like the dVRK client's)."""

    def wait(self, is_busy: bool = False, timeout: float = 30.0) -> bool:
        return True

    def is_busy(self) -> bool:
        return False


class _SimJaw:
    def __init__(self, arm: SimulatedPSM):
        self._arm = arm
        # (on the arm's device: every other reading of a CUDA arm is a CUDA tensor)
        self.position = torch.zeros(arm.batch_size, dtype=arm.psm.dtype, device=arm.psm.device)

    def open(self, angle: float | None = None) -> _Done:
        lo, hi = self._arm.psm.jaw_limits
        a = hi * 0.5 if angle is None else min(max(float(angle), lo), hi)
        self.position = torch.full_like(self.position, a)
        return _Done()

    def close(self) -> _Done:
        self.position = torch.zeros_like(self.position)
        return _Done()

    def move_jp(self, angle) -> _Done:
        lo, hi = self._arm.psm.jaw_limits
        self.position = torch.as_tensor(angle).to(self.position).clamp(lo, hi) \
            .expand_as(self.position).clone()
        return _Done()

    def measured_jp(self):
        return self._arm._out(self.position[:, None])[..., 0], self._arm.t


class _JacobianView:
    def __init__(self, fn):
        self._fn = fn

    def jacobian(self):
        return self._fn()


class SimulatedPSM:
    """A simulated PSM with the dVRK Python client's (CRTK) method names.

    Reads return ``(value, t)`` with ``t`` the simulated time [s]; every servo command
    advances it by ``1 / rate``. Positions follow commands exactly (ideal servo), clamped to
    the joint limits. Batched over B arms when ``q0`` is (B, 6); with (6,) values are unbatched.

    Args:
        psm: kinematics.
        q0: (6,) or (B, 6) initial joints (None: the nominal straight-wrist pose).
        rate: servo rate [Hz] (the dVRK's loop runs at ~1 kHz).

    Example:
        >>> arm = SimulatedPSM(PSM.from_urdf())
        >>> pose, t = arm.measured_cp()
        >>> pose.shape
        torch.Size([4, 4])
    """

    def __init__(self, psm: PSM, q0: torch.Tensor | None = None, *, rate: float = 1000.0):
        self.psm = psm
        if q0 is None:
            q0 = psm_nominal_joints(0.12, dtype=psm.dtype, device=psm.device)
        q0 = as_float_tensor(q0, "q0").to(dtype=psm.dtype, device=psm.device)
        self.batched = q0.dim() == 2
        q0 = q0 if self.batched else q0[None]
        q0 = psm._check_q(q0, "q0")
        if not (math.isfinite(rate) and rate > 0):
            raise ValueError(f"rate: expected a positive rate in Hz, got {rate}")
        self.rate = float(rate)
        self.batch_size = q0.shape[0]
        self._q = torch.minimum(torch.maximum(q0, psm.lower), psm.upper).clone()
        self._qd = torch.zeros_like(self._q)
        self.t = 0.0
        self.enabled = False
        self.jaw = _SimJaw(self)
        self.spatial = _JacobianView(lambda: self._out(self.psm.jacobian(self._q)))
        self.body = _JacobianView(self._body_jacobian)

    def _out(self, x: torch.Tensor) -> torch.Tensor:
        return x if self.batched else x[0]

    def _in_q(self, q, name: str) -> torch.Tensor:
        q = as_float_tensor(q, name).to(dtype=self._q.dtype, device=self._q.device)
        return self.psm._check_q(_arm_rows(q, self.batch_size, self.psm.n_joints, name), name)

    def _body_jacobian(self):
        J, T = self.psm.jacobian(self._q, return_pose=True)
        Rt = T[:, :3, :3].transpose(1, 2)
        return self._out(torch.cat([Rt @ J[:, :3], Rt @ J[:, 3:]], 1))

    # reads
    def measured_js(self):
        """(position (B?, 6), velocity, effort (zeros), t)."""
        return (self._out(self._q.clone()), self._out(self._qd.clone()),
                self._out(torch.zeros_like(self._q)), self.t)

    def measured_jp(self):
        return self._out(self._q.clone()), self.t

    def measured_jv(self):
        return self._out(self._qd.clone()), self.t

    def setpoint_js(self):
        return self.measured_js()

    def setpoint_jp(self):
        """(commanded joint positions, t): the measured ones (an ideal servo)."""
        return self.measured_jp()

    def measured_cp(self):
        """(tool-tip pose (B?, 4, 4) in the base frame, t)."""
        return self._out(self.psm.forward_kinematics(self._q)), self.t

    def measured_cv(self):
        """(tool-tip twist (B?, 6), linear first, base frame, t) from the last servo step."""
        J = self.psm.jacobian(self._q)
        return self._out((J @ self._qd[..., None]).squeeze(-1)), self.t

    # commands
    def enable(self, timeout: float = 0.0) -> bool:
        self.enabled = True
        return True

    def disable(self, timeout: float = 0.0) -> bool:
        self.enabled = False
        return True

    def home(self, timeout: float = 0.0) -> bool:
        self.enabled = True
        self.move_jp(psm_nominal_joints(0.12, dtype=self._q.dtype, device=self._q.device))
        return True

    def servo_jp(self, q) -> None:
        """Command joint positions (clamped to the limits); advances time by 1 / rate."""
        q = self._in_q(q, "q")
        q = torch.minimum(torch.maximum(q, self.psm.lower.to(q)), self.psm.upper.to(q))
        self._qd = (q - self._q) * self.rate
        self._q = q.clone()
        self.t += 1.0 / self.rate

    def servo_jr(self, dq) -> None:
        """Relative joint command: ``servo_jp(setpoint + dq)`` (the setpoint is the measured
        position here: an ideal servo)."""
        self.servo_jp(self._q + self._in_q(dq, "dq"))

    def servo_cp(self, pose, **options: Any) -> None:
        """Cartesian command through IK (a few DLS iterations from the current joints); an
        unreachable pose raises ValueError (``options`` go to the IK, ``reach_tolerance``
        (1e-4 m, 1e-3 rad) among them)."""
        options.setdefault("reach_tolerance", REACH_TOLERANCE)
        self.servo_jp(self.psm.inverse_kinematics(_pose_rows(pose, self._q), self._q,
                                                  **options))

    def move_jp(self, q) -> _Done:
        """Move to joint positions (instantaneous in simulation); returns a handle."""
        q = self._in_q(q, "q")
        self._q = torch.minimum(torch.maximum(q, self.psm.lower.to(q)), self.psm.upper.to(q))
        self._qd = torch.zeros_like(self._q)
        return _Done()

    def move_cp(self, pose, **options: Any) -> _Done:
        """Move to a pose through IK (as :meth:`servo_cp`: an unreachable pose raises)."""
        options.setdefault("reach_tolerance", REACH_TOLERANCE)
        return self.move_jp(self.psm.inverse_kinematics(_pose_rows(pose, self._q), self._q,
                                                        **options))


# (m, rad): how far the IK's pose may end from a Cartesian command's before it is refused
REACH_TOLERANCE = (1e-4, 1e-3)


def _arm_rows(q: torch.Tensor, batch_size: int, n: int, name: str) -> torch.Tensor:
    """(n,) or (1, n) broadcast to, or (batch_size, n) kept: one row per arm, (batch_size, n).

    Any other row count is refused: it would resize an arm's state or drop commands.
    """
    rows = q[None] if q.dim() == 1 else q
    if rows.dim() != 2 or rows.shape[1] != n or rows.shape[0] not in (1, batch_size):
        raise ShapeError(f"{name}: expected ({n},) or ({batch_size}, {n}), got "
                         f"{tuple(q.shape)}")
    return rows.expand(batch_size, n)


def _pose_rows(pose, q: torch.Tensor) -> torch.Tensor:
    """A pose (4, 4) for every arm, or (B, 4, 4) one per arm, as (B, 4, 4) like q (B, n)."""
    pose = as_float_tensor(pose, "pose").to(dtype=q.dtype, device=q.device)
    B = q.shape[0]
    if pose.shape not in ((4, 4), (1, 4, 4), (B, 4, 4)):
        raise ShapeError(f"pose: expected (4, 4) or ({B}, 4, 4), got {tuple(pose.shape)}")
    return pose.reshape(-1, 4, 4).expand(B, 4, 4)
