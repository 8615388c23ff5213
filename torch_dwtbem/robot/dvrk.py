"""Real dVRK client arms behind :class:`~torch_dwtbem.robot.SimulatedPSM`'s interface
(duck typing, nothing dVRK-specific imported), and one velocity-control step as on the dVRK.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import torch

from .._checks import (
    ShapeError,
    as_float_tensor,
    as_scalar,
    check_number,
)
from .kinematics import PSM, _positive_option
from .simulated import REACH_TOLERANCE, _arm_rows, _JacobianView, _pose_rows

# a servo command may cover twice the time since the previous one (DVRKArmAdapter)
_SERVO_SLACK = 2.0


def _value(read):
    """CRTK reads may return ``value`` or ``(value, t, ...)``: take the value."""
    if isinstance(read, tuple):
        return read[0]
    return read


class _AdapterJaw:
    """Every arm's jaw as one: ``open(angle)``, ``close()``, ``move_jp(angle)`` (angles in
    rad, clamped to the URDF jaw limits as :class:`SimulatedPSM`'s are) and
    ``measured_jp()``."""

    def __init__(self, arms, limits: tuple[float, float], batched: bool):
        self._arms = arms
        self._limits = limits
        self._batched = batched

    def _clamped(self, angle) -> float:
        lo, hi = self._limits
        angle = as_scalar(angle)
        check_number(angle, "angle", "a finite jaw angle [rad]")
        return min(max(float(angle), lo), hi)

    def _call(self, name, *args):
        """Every arm's jaw; one handle whose ``wait()`` waits for all of them (the last
        arm's handle alone let a caller go on while the others were still moving)."""
        jaws = [getattr(a, "jaw", None) for a in self._arms]
        if any(j is None or not callable(getattr(j, name, None)) for j in jaws):
            raise AttributeError(f"arm: its jaw has no {name}()")
        return _AdapterMove([getattr(j, name)(*args) for j in jaws])

    def open(self, angle: float | None = None):
        # (an angle of 60 was sent as 60 rad: the dVRK client takes radians)
        return self._call("open") if angle is None else self._call("open", self._clamped(angle))

    def close(self):
        return self._call("close")

    def move_jp(self, angle):
        return self._call("move_jp", np.array([self._clamped(angle)]))

    def measured_jp(self):
        jaws = [getattr(a, "jaw", None) for a in self._arms]
        if any(j is None or not callable(getattr(j, "measured_jp", None)) for j in jaws):
            raise AttributeError("arm: its jaw has no measured_jp()")
        reads = [j.measured_jp() for j in jaws]
        values = [r[0] if isinstance(r, tuple) else r for r in reads]
        t = reads[0][1] if isinstance(reads[0], tuple) and len(reads[0]) > 1 else None
        q = torch.as_tensor(np.array([np.asarray(v, dtype=np.float64).reshape(-1)[0]
                                      for v in values]))
        return (q if self._batched else q[0]), t


class _AdapterMove:
    def __init__(self, handles):
        self._handles = handles

    def wait(self, *args, **kwargs) -> bool:
        ok = True
        for h in self._handles:
            if h is not None and hasattr(h, "wait"):
                r = h.wait(*args, **kwargs)
                ok = ok and (r is None or bool(r))
        return ok

    def is_busy(self) -> bool:
        return any(bool(h.is_busy()) for h in self._handles
                   if h is not None and callable(getattr(h, "is_busy", None)))


class DVRKArmAdapter:
    """Drives real dVRK client arm objects with :class:`SimulatedPSM`'s interface.

    Pure duck typing: each arm needs ``measured_jp()`` (an array or ``(array, t)``) and
    ``servo_jp(np.ndarray)``; ``setpoint_jp``, ``measured_js``, ``move_jp``, ``enable``,
    ``home`` and ``jaw`` are used when called (``move_cp`` is this library's IK, then the
    arm's ``move_jp``). Nothing dVRK-specific is imported. Cartesian
    reads and ``servo_cp`` use this library's kinematics (no PyKDL). One arm gives unbatched
    values, a list gives (B, ...).

    Relative commands (``servo_jr``, :func:`stream_twist`) add to the joint **setpoint**, as
    the dVRK's own ``servo_jr`` does: the arm's ``setpoint_jp()`` where it has one, else the
    last position this adapter servoed to, else the measured position (before any servo
    command, and after ``move_jp`` / ``move_cp`` / ``home`` / ``enable`` / ``disable``, whose
    motion the adapter does not follow).
    Integrating from the measured position would add the position loop's following error
    to the command at every tick (the arm drifts under a zero twist).

    Frames and conventions: Cartesian values are in the PSM's base frame, the remote centre
    of motion (the dVRK's ``local/measured_cp``; its ``measured_cp`` also applies the arm's
    configured base frame, which this adapter does not read). ``spatial.jacobian()`` is the
    tool-tip Jacobian in that frame (linear rows: the tip's velocity), not cisst's
    ``JacobianSpatial`` (which refers the velocity to the base origin); ``body.jacobian()``
    matches the dVRK's. Reads return ``(value, t)`` (``t`` None when the arm gives none),
    where the dVRK client returns the value alone unless asked.

    Servo commands (``servo_jp``, ``servo_jr``, ``servo_cp``, :func:`stream_twist`) go
    straight to the arm's position loop, which does not interpolate: each is meant to be a
    small step of a stream. One that would move a joint from its setpoint by more than its
    URDF speed limit times the time it may cover is refused with a ValueError and nothing is
    sent to any arm. That time is twice the time since the previous servo command (the
    stream's period, with room for a late tick), at most ``max_servo_interval`` (also the
    first command's, and after a move or a refusal the window grows back to it with the
    pause). So a stream faster than twice the speed limits is refused (e.g.
    :func:`stream_twist` called every millisecond with ``dt=1.0``), as is a ``servo_cp`` to
    a pose 5 cm away. ``move_jp`` / ``move_cp`` (the arm's own trajectory generator) make
    large moves. Targets outside the joint limits are clamped to them before the check (as
    :class:`SimulatedPSM` does; a joint whose setpoint is already outside them keeps the room
    between the two, so it comes back gradually); a refusal says so.

    The setpoint is read from the arm at every relative command. An arm that publishes its
    setpoint less often than the stream runs (or lags) makes the stream integrate from a
    stale position, so the achieved speed falls short of the commanded one without an
    error; stream at the rate the arm publishes, or give the adapter arm objects without
    ``setpoint_jp`` (then it integrates from what it sent). ``jaw`` angles are in rad,
    clamped to the URDF jaw limits.

    Args:
        arm: a dVRK Python client arm (``dvrk.psm``/crtk-style) or a list of them.
        psm: kinematics (None: the shipped PSM).
        max_servo_interval: [s] the longest time one servo command may cover (0.1: 0.15 rad
            for the first two joints, 2 cm of insertion); None disables the check.
        clock: monotonic time source [s] for the check (a fake one in tests).
    """

    def __init__(self, arm, psm: PSM | None = None, *, max_servo_interval: float | None = 0.1,
                 clock=time.monotonic):
        self.batched = isinstance(arm, (list, tuple))
        self._arms = list(arm) if self.batched else [arm]
        if not self._arms:
            raise ValueError("arm: expected at least one arm")
        for a in self._arms:
            for m in ("measured_jp", "servo_jp"):
                if not callable(getattr(a, m, None)):
                    raise TypeError(f"arm: expected an object with {m}(), got "
                                    f"{type(a).__name__}")
        self.psm = psm if psm is not None else PSM.from_urdf()
        self.batch_size = len(self._arms)
        self.jaw = _AdapterJaw(self._arms, self.psm.jaw_limits, self.batched)
        self.spatial = _JacobianView(lambda: self._out(self.psm.jacobian(self._q())))
        self.body = _JacobianView(self._body_jacobian)
        self._sent = None  # (B, 6) the last joint positions servoed to (None: unknown)
        self._last_servo = None  # clock() of the last servo command sent (None: a new stream)
        self.max_servo_interval = _positive_option("max_servo_interval", max_servo_interval,
                                                   none=True)
        if not callable(clock):
            raise TypeError(f"clock: expected a callable returning seconds, got {clock!r}")
        self._clock = clock

    def _out(self, x):
        return x if self.batched else x[0]

    def _read(self, name: str) -> tuple[torch.Tensor, float | None]:
        vals, ts = [], []
        for a in self._arms:
            r = getattr(a, name)()
            ts.append(r[1] if isinstance(r, tuple) and len(r) > 1 else None)
            vals.append(torch.as_tensor(np.asarray(_value(r), dtype=np.float64)))
        q = torch.stack(vals).to(dtype=self.psm.dtype, device=self.psm.device)
        if q.dim() == 2 and q.shape[1] == self.psm.n_joints and bool(torch.isfinite(q).all()):
            self._check_units(q, name)
        return q, ts[0]

    def _check_units(self, q: torch.Tensor, name: str) -> None:
        """Raise on joint readings (B, n) beyond a joint's limits by more than its whole
        range: mm or degrees, not m and rad (streaming from them would command the same)."""
        lo, hi = self.psm.lower.to(q), self.psm.upper.to(q)
        width = hi - lo
        far = (q < lo - width) | (q > hi + width)
        if bool(far.any()):
            b, j = [int(v) for v in torch.nonzero(far)[0]]
            raise ValueError(
                f"{name}: arm {b}'s joint {self.psm.joint_names[j]} reads {float(q[b, j]):.6g}, "
                f"more than its whole range beyond its limits [{float(lo[j]):.4g}, "
                f"{float(hi[j]):.4g}]: the adapter expects rad and m (is the arm reporting "
                f"degrees or mm?)")

    def _q(self) -> torch.Tensor:
        q, _ = self._read("measured_jp")
        return self.psm._check_q(q, "measured_jp")

    def _body_jacobian(self):
        J, T = self.psm.jacobian(self._q(), return_pose=True)
        Rt = T[:, :3, :3].transpose(1, 2)
        return self._out(torch.cat([Rt @ J[:, :3], Rt @ J[:, 3:]], 1))

    def measured_js(self):
        """(positions, velocities, efforts (B?, 6) each, t) from the arms' ``measured_js()``
        (checked per arm; velocities or efforts an arm does not publish, empty, read NaN)."""
        if all(callable(getattr(a, "measured_js", None)) for a in self._arms):
            pos, vel, eff, ts = [], [], [], []
            n = self.psm.n_joints
            for i, a in enumerate(self._arms):
                r = a.measured_js()
                if not isinstance(r, (tuple, list)) or len(r) < 3:
                    raise ShapeError(f"measured_js: arm {i} returned {type(r).__name__}, "
                                     "expected (position, velocity, effort[, t])")
                for part, what, into in zip(r[:3], ("position", "velocity", "effort"),
                                            (pos, vel, eff), strict=True):
                    v = np.asarray(part, dtype=np.float64) if part is not None else None
                    if what != "position" and v is not None and v.size == 0:
                        v = np.full(n, np.nan)  # (not published by some CRTK clients: unknown)
                    elif v is None or v.shape != (n,) or not np.isfinite(v).all():
                        raise ShapeError(
                            f"measured_js: arm {i}'s {what}: expected {n} finite values"
                            f"{'' if what == 'position' else ' (or none)'}, got "
                            f"{'None' if v is None else f'shape {v.shape}'}"
                            f"{'' if v is None or v.shape != (n,) else ' with NaN or inf'}")
                    into.append(v)
                ts.append(r[3] if len(r) > 3 else None)
            as_t = lambda xs: torch.as_tensor(np.stack(xs)).to(self.psm.dtype)  # noqa: E731
            return self._out(as_t(pos)), self._out(as_t(vel)), self._out(as_t(eff)), ts[0]
        # zeros would pass for a resting arm: say that the velocities are not known
        raise AttributeError("arm: no measured_js(), so joint velocities and efforts are not "
                             "available (measured_jp gives the positions)")

    def measured_jv(self):
        """(joint velocities (B?, 6), t) from the arms' ``measured_js()``."""
        _, vel, _, t = self.measured_js()
        return vel, t

    def measured_jp(self):
        q, t = self._read("measured_jp")
        return self._out(self.psm._check_q(q, "measured_jp")), t

    def setpoint_jp(self):
        """(joint setpoint, t): the arms' ``setpoint_jp()`` where they all have it, else the
        last positions sent, else the measured ones (see the class docstring)."""
        if all(callable(getattr(a, "setpoint_jp", None)) for a in self._arms):
            q, t = self._read("setpoint_jp")
            return self._out(self.psm._check_q(q, "setpoint_jp")), t
        if self._sent is not None:
            return self._out(self._sent.clone()), None
        return self.measured_jp()

    def measured_cp(self):
        q, t = self._read("measured_jp")
        return self._out(self.psm.forward_kinematics(q)), t

    def measured_cv(self):
        pos, vel, _, t = self.measured_js()
        pos = pos if self.batched else pos[None]
        vel = vel if self.batched else vel[None]
        J = self.psm.jacobian(pos)
        return self._out((J @ vel[..., None]).squeeze(-1)), t

    def _send(self, name: str, q: torch.Tensor):
        q = as_float_tensor(q, "q").to(self.psm.dtype)
        q = self.psm._check_q(_arm_rows(q, self.batch_size, self.psm.n_joints, "q"), "q")
        asked = q
        servo = name == "servo_jp"
        lo, hi = self.psm.lower.to(q), self.psm.upper.to(q)
        ref = None
        if servo:
            # a joint whose setpoint is already outside its range keeps the room between the
            # two: clamping it onto the range in one command was a jump of up to 20x its
            # speed limit (servo_cv brings such a joint back at its speed limit). One read
            # of the setpoint serves this and the step check
            ref = self.setpoint_jp()[0]
            ref = (ref if self.batched else ref[None]).to(q)
            lo, hi = torch.minimum(lo, ref), torch.maximum(hi, ref)
        q = torch.minimum(torch.maximum(q, lo), hi)
        if servo:
            self._check_servo_step(q, asked, ref)
        arr = q.detach().cpu().numpy()
        out = []
        try:
            for i, a in enumerate(self._arms):
                out.append(getattr(a, name)(arr[i].copy()))
        finally:
            if servo:
                # the arms before a failing one did move: their setpoints are what was sent
                sent = q.detach().clone()
                if len(out) < len(self._arms):
                    ref = self.setpoint_jp()[0]
                    ref = (ref if self.batched else ref[None]).to(sent)
                    sent[len(out):] = ref[len(out):]
                self._sent = sent
                self._last_servo = self._clock()
            else:  # the arm's own trajectory: where it is going is not a servo setpoint
                self._moved()
        return out

    def _moved(self) -> None:
        """After a move, home, enable or disable: the setpoint is the arm's (measured) and
        the next servo command starts a new stream."""
        self._sent = None
        self._last_servo = None

    def _check_servo_step(self, q: torch.Tensor, asked: torch.Tensor, ref: torch.Tensor) -> None:
        """Refuse servo positions q (B, n) (asked: before clamping to the limits) too far
        from the setpoint ``ref`` (B, n) (see the class docstring), before anything is
        sent."""
        if self.max_servo_interval is None:
            return
        window = self.max_servo_interval
        if self._last_servo is not None:
            window = min(window, _SERVO_SLACK * max(self._clock() - self._last_servo, 0.0))
        step = (q - ref.to(q)).abs()
        limit = self.psm.velocity_limits.to(q) * window
        over = step > limit
        if bool(over.any()):
            b, j = [int(v) for v in torch.nonzero(over)[0]]
            clamped = ""
            if float(asked[b, j]) != float(q[b, j]):
                clamped = (f" (asked {float(asked[b, j]):.4g}, outside its limits: clamped to "
                           f"{float(q[b, j]):.4g})")
            raise ValueError(
                f"servo_jp: joint {self.psm.joint_names[j]} of arm {b} would move "
                f"{float(step[b, j]):.4g} from its setpoint in one servo command{clamped}, "
                f"more than {float(limit[j]):.4g} (its speed limit x {window:.3g} s: twice "
                f"the time since the previous servo command, at most max_servo_interval = "
                f"{self.max_servo_interval:g} s); nothing was sent. Stream smaller steps at "
                "the rate they were computed for (stream_twist's dt), use move_jp / move_cp "
                "for large moves, or raise max_servo_interval")

    def servo_jp(self, q) -> None:
        """Send joint positions (clamped to the model's limits) to every arm (refused when
        too far from the setpoint: see the class docstring)."""
        self._send("servo_jp", q)

    def servo_jr(self, dq) -> None:
        """Relative joint command: ``servo_jp(setpoint + dq)`` (see :meth:`setpoint_jp`)."""
        dq = as_float_tensor(dq, "dq").to(self.psm.dtype)
        q = self.setpoint_jp()[0]
        q = q if self.batched else q[None]
        self.servo_jp(q + _arm_rows(dq, self.batch_size, self.psm.n_joints, "dq"))

    def servo_cp(self, pose, **options: Any) -> None:
        """Cartesian servo command: this library's IK from the measured joints, then
        :meth:`servo_jp` (refused like it when the pose is far; an unreachable pose raises
        ValueError and sends nothing: ``options`` go to the IK, ``reach_tolerance`` (1e-4 m,
        1e-3 rad) among them)."""
        q = self._q()
        options.setdefault("reach_tolerance", REACH_TOLERANCE)
        self.servo_jp(self.psm.inverse_kinematics(_pose_rows(pose, q), q, **options))

    def move_jp(self, q) -> _AdapterMove:
        """The arms' own trajectory to joint positions (clamped to the limits); returns a
        handle whose ``wait()`` waits for every arm."""
        return _AdapterMove(self._send("move_jp", q))

    def move_cp(self, pose, **options: Any) -> _AdapterMove:
        """Large Cartesian move: this library's IK from the measured joints, then
        :meth:`move_jp` (the arms' own trajectory generator). An unreachable pose (or one in
        mm, or in another frame) raises ValueError and sends nothing (see :meth:`servo_cp`)."""
        q = self._q()
        options.setdefault("reach_tolerance", REACH_TOLERANCE)
        return self.move_jp(self.psm.inverse_kinematics(_pose_rows(pose, q), q, **options))

    def _each(self, name: str, *args):
        self._moved()
        return all(bool(r) if r is not None else True
                   for r in (getattr(a, name)(*args) for a in self._arms))

    def enable(self, *args) -> bool:
        return self._each("enable", *args)

    def disable(self, *args) -> bool:
        return self._each("disable", *args)

    def home(self, *args) -> bool:
        return self._each("home", *args)


def stream_twist(arm, twist: torch.Tensor, dt: float, *, psm: PSM | None = None,
                 **options: Any) -> torch.Tensor:
    """One velocity-control step as on the real dVRK (which has no ``servo_cv``).

    Reads the joint setpoint ``arm.setpoint_jp()`` (``arm.measured_jp()`` for an arm without
    one), computes ``q_next = psm.servo_cv(q, twist, dt)`` and sends ``arm.servo_jp(q_next)``.
    Call it at the control rate. Integrating from the setpoint, as the dVRK's ``servo_jr``
    does, keeps the position loop's following error out of the command (from the measured
    position it would be added again at every tick, and the arm would drift under a zero
    twist).

    Args:
        arm: :class:`SimulatedPSM`, :class:`DVRKArmAdapter` or anything with those methods.
        twist: (6,) or (B, 6) tool-tip twist (v, w) in the arm's base frame.
        dt: period [s].
        psm: kinematics (default: ``arm.psm``).
        **options: :meth:`RobotKinematics.joint_velocity` options.

    Returns:
        the commanded joint positions, shaped like the arm's reads.
    """
    psm = psm if psm is not None else arm.psm
    source = "setpoint_jp" if callable(getattr(arm, "setpoint_jp", None)) else "measured_jp"
    q = as_float_tensor(_value(getattr(arm, source)()), source).to(psm.dtype)
    single = q.dim() == 1
    q = q[None] if single else q
    twist = as_float_tensor(twist, "twist").to(dtype=q.dtype, device=q.device)
    if twist.dim() == 1:
        if not single:
            raise ShapeError(f"twist: expected ({q.shape[0]}, 6), got {tuple(twist.shape)}")
        twist = twist[None]
    q_next = psm.servo_cv(q, twist, dt, **options)
    out = q_next[0] if single else q_next
    arm.servo_jp(out)
    return out
