"""Serial-chain kinematics from a URDF: float64 forward kinematics, geometric Jacobian and
damped least-squares velocity control with joint and Cartesian limits; the dVRK PSM.

Twists are 6-vectors ``(v, w)``, linear first, in the base frame (the Jacobian's convention).
The PSM's base frame is the remote centre of motion (RCM).
"""

from __future__ import annotations

import math
import pathlib
from collections.abc import Sequence
from typing import Any, NamedTuple

import numpy as np
import torch
from torch import nn

from .._checks import (
    ShapeError,
    as_float_tensor,
    check_finite,
    check_shape,
    check_solver_dtype,
)
from .urdf import UrdfJoint, default_psm_urdf, parse_urdf

PSM_JOINT_NAMES = ("yaw", "pitch", "insertion", "roll", "wrist_pitch", "wrist_yaw")


def _skew(w: torch.Tensor) -> torch.Tensor:
    """(..., 3) -> (..., 3, 3) cross-product matrix."""
    z = torch.zeros_like(w[..., 0])
    return torch.stack([
        torch.stack([z, -w[..., 2], w[..., 1]], -1),
        torch.stack([w[..., 2], z, -w[..., 0]], -1),
        torch.stack([-w[..., 1], w[..., 0], z], -1),
    ], -2)


def rotation_log(R: torch.Tensor) -> torch.Tensor:
    """Rotation vector (axis * angle) of rotation matrices.

    Args:
        R: (..., 3, 3) rotation matrices.

    Returns:
        (..., 3) rotation vectors, angle in [0, pi] (at pi either sign of the axis is valid).
        Accurate to rounding for every angle: past pi / 2 the axis comes from the symmetric
        part, whose a a^T term is not small there.
    """
    w = 0.5 * torch.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0],
                           R[..., 1, 0] - R[..., 0, 1]], -1)  # sin(theta) a
    s = w.norm(dim=-1)
    c = 0.5 * (R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2] - 1.0)
    theta = torch.atan2(s, c)  # accurate everywhere: both arguments are, absolutely
    small = s < 1e-12
    factor = torch.where(small, torch.ones_like(s), theta / torch.where(small, torch.ones_like(s),
                                                                         s))
    out = w * factor[..., None]
    # w / |w| loses its digits as sin(theta) -> 0 near pi (error ~ eps / sin(theta)); the
    # symmetric part (R + R^T) / 2 = cos(theta) I + (1 - cos(theta)) a a^T gives a a^T exactly
    wide = c < 0
    if bool(wide.any()):
        eye = torch.eye(3, dtype=R.dtype, device=R.device)
        one_c = torch.where(wide, 1.0 - c, torch.ones_like(c))  # >= 1 where used
        aat = (0.5 * (R + R.transpose(-1, -2)) - c[..., None, None] * eye) / one_c[..., None, None]
        k = torch.diagonal(aat, dim1=-2, dim2=-1).argmax(-1, keepdim=True)  # |a_k|^2 >= 1/3
        col = torch.gather(aat, -1, k[..., None].expand(*aat.shape[:-1], 1)).squeeze(-1)
        axis = col / col.norm(dim=-1, keepdim=True).clamp_min(1e-300)
        # the sign of a: the antisymmetric part's (sin(theta) >= 0); at pi both are right
        sign = torch.where((axis * w).sum(-1) < 0, -1.0, 1.0).to(R.dtype)
        out = torch.where(wide[..., None], axis * (theta * sign)[..., None], out)
    return out


def _check_rigid(T: torch.Tensor, name: str) -> None:
    """Raise ShapeError unless every (..., 4, 4) ``T`` is a rigid transform (orthonormal,
    right-handed rotation; last row 0 0 0 1): a scaled or sheared pose would silently scale
    twists or be chased by the IK."""
    check_finite(T, name)
    # loose enough for a calibration printed to 6 decimals (|R^T R - I| ~ 1e-6) or cast
    # from float32 (~5e-8); a scale or shear that large changes a twist by 1e-5 at most
    tol = 1e-4 if T.dtype == torch.float32 else 1e-5
    R = T[..., :3, :3]
    eye = torch.eye(3, dtype=T.dtype, device=T.device)
    bottom = torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=T.dtype, device=T.device)
    ortho = (R.transpose(-1, -2) @ R - eye).abs().amax((-1, -2))
    det = torch.linalg.det(R)
    row = (T[..., 3, :] - bottom).abs().amax(-1)
    ok = (ortho < tol) & (det > 0) & (row < tol)
    if not bool(ok.all()):
        i = tuple(int(v) for v in torch.nonzero(~ok)[0]) if ok.dim() else ()
        where = f" (transform {i[0] if len(i) == 1 else i})" if i else ""
        raise ShapeError(
            f"{name}: expected rigid transforms (orthonormal rotation, det +1, last row "
            f"0 0 0 1, each to {tol:g}), got |R^T R - I| = {float(ortho[i]):.2g}, det R = "
            f"{float(det[i]):.4g}, last row off by {float(row[i]):.2g}{where}. A calibrated "
            f"rotation that is nearly orthonormal can be projected back: U, _, Vh = "
            f"torch.linalg.svd(R); R = U @ Vh")


def _positive_option(name: str, value, *, none: bool = False) -> float | None:
    """``value`` as a float, raising ValueError unless finite and > 0 (None passes if ``none``)."""
    if value is None and none:
        return None
    try:
        val = float(value)
    except (TypeError, ValueError, RuntimeError):
        val = math.nan
    if not (math.isfinite(val) and val > 0):
        raise ValueError(f"{name}: expected a positive finite number, got {value!r}")
    return val


def _held_joints_step(Js, free, resid, lam2, eye):
    """The damped least-squares step (B, n), in scaled joint units, of the scaled twist
    ``resid`` (B, 6) with the joints where ``free`` (B, n) is 0 held: their columns are
    removed and they get a unit diagonal, so they decouple (and come out 0)."""
    Jf = Js * free[:, None, :]
    A = Jf.transpose(1, 2) @ Jf + torch.diag_embed(1.0 - free)
    rhs = (Jf.transpose(1, 2) @ resid[..., None]).squeeze(-1)
    return torch.linalg.solve(A + lam2[:, None, None] * eye, rhs)


def _never_opposed(qd, locked, Js, x, col, lam2, eye, q, lo, hi, dt):
    """Joint velocities (B, n) whose achieved scaled twist ``Js qd`` does not oppose the
    scaled command ``x`` (B, 6) because of joints landing on their limits.

    Where :meth:`RobotKinematics.joint_velocity`'s locked joints made it oppose the command
    (the tool turned against a commanded rotation when three wrist joints locked within one
    long step), the joints that landed on a limit are held still instead (those outside
    their range keep moving back into it) and the free ones take the damped least-squares
    step of the rest of the command, scaled (direction kept) so that none crosses a limit
    within ``dt``. That step is used where its direction agrees better with the command
    (cosines, which the common speed scale after this keeps). Without a joint outside its
    range its scaled twist ``Jf (Jf^T Jf + lambda^2)^-1 Jf^T x`` has a non-negative product
    with ``x``; a joint being brought back into its range can still make a step oppose the
    command."""
    got = (Js @ (qd / col)[..., None]).squeeze(-1)
    agree = (got * x).sum(-1)  # (B,)
    opposed = agree < 0
    if not bool(opposed.any()):
        return qd
    back = locked & ((q < lo) | (q > hi))  # joints returning into their range: kept
    qd_back = torch.where(back, qd, torch.zeros_like(qd))
    free = (~locked).to(qd.dtype)
    resid = x - (Js @ (qd_back / col)[..., None]).squeeze(-1)
    step = _held_joints_step(Js, free, resid, lam2, eye) * col * free
    # the largest fraction of the free joints' step that keeps each within its range (one
    # outside it and moving further out: no step)
    room = torch.where(step > 0, hi - q, lo - q) / dt
    frac = torch.where(step != 0, room / step, torch.ones_like(step)).clamp(0.0, 1.0)
    cand = qd_back + step * frac.amin(dim=1, keepdim=True)
    got_c = (Js @ (cand / col)[..., None]).squeeze(-1)
    # compared as cosines: the common speed scale applied after this keeps them
    tiny = torch.finfo(qd.dtype).tiny
    cos = agree / got.norm(dim=-1).clamp_min(tiny)
    cos_c = (got_c * x).sum(-1) / got_c.norm(dim=-1).clamp_min(tiny)
    use = opposed & (cos_c > cos)
    return torch.where(use[:, None], cand, qd)


class JointVelocity(NamedTuple):
    """Result of :meth:`RobotKinematics.joint_velocity`.

    qdot (B, n) joint velocities; sigma_min (B,) smallest singular value of the scaled
    Jacobian (all joints); damping (B,) the damping lambda used; locked (B, n) bool, joints held at a limit;
    scale (B,) factor (<= 1) applied to meet the joint velocity limits and the Cartesian
    speed limits on the achieved twist ``J qdot``.
    """

    qdot: torch.Tensor
    sigma_min: torch.Tensor
    damping: torch.Tensor
    locked: torch.Tensor
    scale: torch.Tensor


class RobotKinematics(nn.Module):
    """Serial-chain kinematics from a URDF: float64-accurate FK, Jacobian and DLS velocity IK.

    Built from a URDF (bytes or str), the chain from the root link to ``end_link``; fixed joints
    are folded into the moving joints' static offsets. ``joint_names`` (URDF names) fixes the
    order of ``q``'s columns and must list exactly the chain's moving joints.

    The model is an ``nn.Module`` without parameters: ``.to(dtype/device)``, ``.double()`` ...
    set the dtype/device of :attr:`lower`, :attr:`upper`, :attr:`pk_chain` and of non-tensor
    inputs. Tensor inputs are evaluated in their own dtype/device, with constants made from
    the float64 master copy (so ``.to(float32).to(float64)`` loses nothing).

    Args:
        urdf: URDF document (bytes or str).
        end_link: name of the link whose frame is the end effector.
        joint_names: URDF names of the moving joints in ``q`` order (None: chain order).
        short_names: names reported by :attr:`joint_names` (default: the URDF names).
    """

    def __init__(self, urdf: bytes | str, end_link: str, joint_names: Sequence[str] | None = None,
                 *, short_names: Sequence[str] | None = None):
        super().__init__()
        if isinstance(urdf, str):
            urdf = urdf.encode()
        self._urdf = bytes(urdf)
        self.robot_name, joints = parse_urdf(self._urdf)
        by_child = {j.child: j for j in joints.values()}
        links = {j.child for j in joints.values()} | {j.parent for j in joints.values()}
        if end_link not in links:
            raise ValueError(f"urdf: end link {end_link!r} not found; links: {sorted(links)}")
        path: list[UrdfJoint] = []
        link = end_link
        while link in by_child:
            j = by_child[link]
            path.append(j)
            link = j.parent
            if len(path) > len(joints):
                raise ValueError("urdf: the joint graph has a cycle")
        path.reverse()
        self.root_link, self.end_link = link, end_link
        moving = [j for j in path if j.type != "fixed"]
        for j in moving:
            if j.type not in ("revolute", "prismatic", "continuous"):
                raise ValueError(f"urdf: joint {j.name!r} has unsupported type {j.type!r}")
        chain_names = [j.name for j in moving]
        if joint_names is None:
            joint_names = chain_names
        joint_names = list(joint_names)
        missing = [n for n in joint_names if n not in chain_names]
        if missing:
            where = "URDF" if any(n not in joints for n in missing) else "chain to " + end_link
            raise ValueError(f"urdf: expected joints {joint_names}, missing from the {where}: "
                             f"{missing} (chain has {chain_names})")
        if joint_names != chain_names:
            raise ValueError(f"urdf: expected the chain's moving joints {joint_names} in this "
                             f"order, got {chain_names}")
        self.urdf_joint_names = tuple(joint_names)
        self.joint_names = tuple(short_names) if short_names is not None else tuple(joint_names)
        if len(self.joint_names) != len(joint_names):
            raise ValueError("short_names: expected one name per joint")
        # fold fixed joints: static[i] precedes motion i, static[n] follows the last motion
        static, acc = [], np.eye(4)
        for j in path:
            acc = acc @ j.origin
            if j.type != "fixed":
                static.append(acc)
                acc = np.eye(4)
        static.append(acc)
        self._master = {
            "static": np.stack(static),
            "axes": np.stack([j.axis for j in moving]) if moving else np.zeros((0, 3)),
            "prismatic": np.array([j.type == "prismatic" for j in moving], dtype=float),
            "lower": np.array([j.lower for j in moving]),
            "upper": np.array([j.upper for j in moving]),
            "velocity": np.array([j.velocity for j in moving]),
            "effort": np.array([j.effort for j in moving]),
        }
        self._urdf_joints = joints
        self._dtype = torch.float64
        self._device = torch.device("cpu")
        self._cache: dict[tuple, dict[str, torch.Tensor]] = {}
        self._pk = None

    # ---- dtype / device ------------------------------------------------------------------
    @property
    def n_joints(self) -> int:
        return len(self.joint_names)

    @property
    def dtype(self) -> torch.dtype:
        return self._dtype

    @property
    def device(self) -> torch.device:
        return self._device

    def _apply(self, fn, recurse=True):
        probe = fn(torch.zeros((), dtype=self._dtype, device=self._device))
        self._dtype, self._device = probe.dtype, probe.device
        self._pk = None
        return super()._apply(fn, recurse)

    def constants(self, dtype: torch.dtype | None = None,
                  device: torch.device | str | None = None) -> dict[str, torch.Tensor]:
        """The model's tensors (static offsets (n+1, 4, 4), axes (n, 3), limits (n,)...)."""
        dtype = dtype or self._dtype
        device = torch.device(device) if device is not None else self._device
        key = (dtype, device)
        if key not in self._cache:
            self._cache[key] = {k: torch.as_tensor(v, dtype=dtype, device=device)
                                for k, v in self._master.items()}
        return self._cache[key]

    @property
    def lower(self) -> torch.Tensor:
        """(n,) lower joint limits [rad or m] in the model's dtype/device."""
        return self.constants()["lower"]

    @property
    def upper(self) -> torch.Tensor:
        """(n,) upper joint limits."""
        return self.constants()["upper"]

    @property
    def velocity_limits(self) -> torch.Tensor:
        """(n,) joint speed limits from the URDF."""
        return self.constants()["velocity"]

    @property
    def effort_limits(self) -> torch.Tensor:
        """(n,) effort limits from the URDF [N m or N]."""
        return self.constants()["effort"]

    @property
    def pk_chain(self):
        """pytorch-kinematics ``SerialChain`` with frames rebuilt from the float64 origins."""
        if self._pk is None:
            self._pk = self._build_pk_chain(self._dtype, self._device)
        return self._pk

    def _build_pk_chain(self, dtype, device):
        import pytorch_kinematics as pk
        import pytorch_kinematics.transforms as tf

        chain = pk.build_chain_from_urdf(self._urdf)  # structure only; origins replaced below

        def patch(frame):
            j = self._urdf_joints.get(frame.joint.name)
            if j is not None:
                m = torch.as_tensor(j.origin, dtype=torch.float64)
                frame.joint.offset = tf.Transform3d(matrix=m, dtype=torch.float64)
                frame.joint.axis = torch.as_tensor(j.axis, dtype=torch.float64)
            frame.link.offset = None  # URDF links carry no frame offset (inertial/visual only)
            for c in frame.children:
                patch(c)

        patch(chain._root)
        serial = pk.SerialChain(chain, self.end_link, "", dtype=torch.float64)
        return serial.to(dtype=dtype, device=device)

    def extra_repr(self) -> str:
        return (f"robot={self.robot_name!r}, joints={list(self.joint_names)}, "
                f"end_link={self.end_link!r}, dtype={self._dtype}, device={self._device}")

    # ---- validation ----------------------------------------------------------------------
    def _check_q(self, q, name: str = "q") -> torch.Tensor:
        if not isinstance(q, torch.Tensor):
            q = as_float_tensor(q, name).to(self._dtype).to(self._device)
        elif not q.is_floating_point():
            q = q.to(self._dtype)
        check_shape(q, ["B", self.n_joints], name)
        check_finite(q, name)
        return q

    # ---- kinematics ----------------------------------------------------------------------
    def joint_frames(self, q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Frames after each joint's motion and the end-effector frame.

        Args:
            q: (B, n) joint positions.

        Returns:
            frames (B, n, 4, 4) (frame i holds joint i's axis, base coordinates) and
            tip (B, 4, 4).
        """
        q = self._check_q(q)
        return self._frames(q)

    def _frames_rt(self, q: torch.Tensor):
        """Rotations (B, n, 3, 3) and origins (B, n, 3) of the joint frames, and the tip's
        rotation (B, 3, 3) and origin (B, 3). 3x3/3-vector arithmetic: no 4x4 overhead."""
        c = self.constants(q.dtype, q.device)
        n = q.shape[1]
        axes, pris, S = c["axes"], c["prismatic"], c["static"]
        ang = q * (1.0 - pris)
        K = _skew(axes)  # (n, 3, 3)
        s, co = torch.sin(ang)[..., None, None], torch.cos(ang)[..., None, None]
        Rm = torch.eye(3, dtype=q.dtype, device=q.device) + s * K + (1.0 - co) * (K @ K)
        SR, St = S[:, :3, :3], S[:, :3, 3]
        R_loc = SR[:n] @ Rm  # (B, n, 3, 3) Rodrigues motion after the static offset
        t_loc = (SR[:n] @ axes[..., None]).squeeze(-1) * (q * pris)[..., None] + St[:n]
        R, t = R_loc[:, 0], t_loc[:, 0]
        Rs, ts = [R], [t]
        for i in range(1, n):
            t = t + (R @ t_loc[:, i, :, None]).squeeze(-1)
            R = R @ R_loc[:, i]
            Rs.append(R)
            ts.append(t)
        t_tip = t + R @ St[n]
        R_tip = R @ SR[n]
        return torch.stack(Rs, 1), torch.stack(ts, 1), R_tip, t_tip

    @staticmethod
    def _homogeneous(R: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        bottom = torch.zeros(*R.shape[:-2], 1, 4, dtype=R.dtype, device=R.device)
        bottom[..., 0, 3] = 1.0
        return torch.cat([torch.cat([R, t[..., None]], -1), bottom], -2)

    def _frames(self, q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        Rs, ts, R_tip, t_tip = self._frames_rt(q)
        return self._homogeneous(Rs, ts), self._homogeneous(R_tip, t_tip)

    def forward_kinematics(self, q: torch.Tensor) -> torch.Tensor:
        """End-effector pose in the base frame.

        Args:
            q: (B, n) joint positions.

        Returns:
            (B, 4, 4) homogeneous transforms.

        Raises:
            ShapeError: wrong shape or non-finite values.
        """
        q = self._check_q(q)
        _, _, R_tip, t_tip = self._frames_rt(q)
        return self._homogeneous(R_tip, t_tip)

    def _jacobian(self, q: torch.Tensor, *, pose: bool = True):
        c = self.constants(q.dtype, q.device)
        Rs, ts, R_tip, t_tip = self._frames_rt(q)
        z = (Rs @ c["axes"][..., None]).squeeze(-1)  # (B, n, 3) joint axes, base frame
        dp = t_tip[:, None] - ts
        pris = c["prismatic"].bool()[:, None]
        lin = torch.where(pris, z, torch.linalg.cross(z, dp, dim=-1))
        ang = torch.where(pris, torch.zeros_like(z), z)
        J = torch.cat([lin, ang], -1).transpose(1, 2)
        return J, (self._homogeneous(R_tip, t_tip) if pose else None)

    def jacobian(self, q: torch.Tensor, *, return_pose: bool = False):
        """Geometric Jacobian at the end-effector origin, base frame, linear rows first.

        Args:
            q: (B, n) joint positions.
            return_pose: also return the (B, 4, 4) end-effector pose.

        Returns:
            J (B, 6, n) with ``twist = J @ qdot``; or (J, pose).
        """
        q = self._check_q(q)
        J, tip = self._jacobian(q)
        return (J, tip) if return_pose else J

    # ---- velocity control ----------------------------------------------------------------
    def joint_velocity(
        self,
        q: torch.Tensor,
        twist: torch.Tensor,
        dt: float,
        *,
        damping: float = 0.05,
        singular_threshold: float = 0.08,
        length_scale: float = 0.1,
        max_joint_velocity: float | torch.Tensor | None = None,
        max_linear_speed: float | None = None,
        max_angular_speed: float | None = None,
    ) -> JointVelocity:
        """Joint velocities for an end-effector twist: damped least squares with limits.

        The Jacobian is made dimensionless by ``length_scale`` (linear rows divided by it,
        prismatic columns multiplied by it). Damping is adaptive: lambda^2 =
        damping^2 (1 - (sigma_min / singular_threshold)^2) when the smallest singular value
        falls below the threshold, else 0 (exact inverse). Joints that would cross a limit
        within ``dt`` are given the velocity that lands them on it (zero if already there and
        pushed outward; a joint outside its range moves back at most at its speed limit) and
        the others re-solve for the remaining twist; repeated until no joint crosses. The twist
        is first scaled by one factor (v and w together: the screw is kept) to the Cartesian
        speed limits. Where the locked joints' landing velocities would make the achieved twist
        oppose the command, those joints are held still instead and the free ones take the
        command alone, kept within the limits (the step never turns the tool against the
        command because a joint lands on a limit; one brought back into its range from
        outside it still can). Then all joint velocities are scaled by
        one factor (direction kept) so that the achieved twist ``J qdot`` meets the Cartesian
        limits and every joint its speed limit.

        Args:
            q: (B, n) joint positions.
            twist: (B, 6) commanded end-effector twist (v, w), base frame.
            dt: control period [s] (> 0).
            damping: largest damping lambda (dimensionless, scaled units).
            singular_threshold: sigma_min below which damping starts.
            length_scale: characteristic length [m] for the scaling.
            max_joint_velocity: float or (n,) tensor; None uses the URDF velocity limits;
                ``math.inf`` disables.
            max_linear_speed: [m/s] limit on |v|, finite > 0 (None: none).
            max_angular_speed: [rad/s] limit on |w|, finite > 0 (None: none).

        Returns:
            :class:`JointVelocity`.

        Raises:
            ShapeError: bad shapes or non-finite inputs; ValueError: bad options.
        """
        q = self._check_q(q)
        check_solver_dtype(q, "q")  # (the damped least squares' eigh has no half kernels)
        if not isinstance(twist, torch.Tensor):
            twist = as_float_tensor(twist, "twist")
        twist = twist.to(dtype=q.dtype, device=q.device)
        check_shape(twist, [q.shape[0], 6], "twist")
        check_finite(twist, "twist")
        dt = float(dt)
        if not (math.isfinite(dt) and dt > 0):
            raise ValueError(f"dt: expected a positive finite period, got {dt}")
        for name, val in (("damping", damping), ("singular_threshold", singular_threshold),
                          ("length_scale", length_scale)):
            _positive_option(name, val)
        # a negative limit would reverse the command and NaN would make every joint NaN
        max_linear_speed = _positive_option("max_linear_speed", max_linear_speed, none=True)
        max_angular_speed = _positive_option("max_angular_speed", max_angular_speed, none=True)
        c = self.constants(q.dtype, q.device)
        B, n = q.shape
        if max_joint_velocity is None:
            vmax = c["velocity"]
        else:
            vmax = torch.as_tensor(max_joint_velocity, dtype=q.dtype, device=q.device)
            vmax = vmax.expand(n) if vmax.dim() == 0 else vmax
            check_shape(vmax, [n], "max_joint_velocity")
            if bool((vmax <= 0).any()) or bool(torch.isnan(vmax).any()):
                raise ValueError("max_joint_velocity: expected positive values")
        # one factor for v and w: clipping them apart turned the commanded screw (a pivot
        # about a point 5 cm from the tip became one about a point 0.2 m away)
        v, w = twist[:, :3], twist[:, 3:]
        clip = torch.ones(B, 1, dtype=q.dtype, device=q.device)
        for limit, part in ((max_linear_speed, v), (max_angular_speed, w)):
            if limit is not None:
                norm = part.norm(dim=1, keepdim=True)
                clip = torch.minimum(clip, limit / norm.clamp_min(1e-300))
        v, w = v * clip, w * clip
        L = length_scale
        x = torch.cat([v / L, w], 1)  # scaled twist (B, 6)
        J, _ = self._jacobian(q, pose=False)
        col = torch.where(c["prismatic"].bool(), L, 1.0).to(q.dtype)  # (n,) joint scaling D
        row = torch.tensor([1 / L] * 3 + [1.0] * 3, dtype=q.dtype, device=q.device)
        Js = row[:, None] * J * col  # (B, 6, n)
        lo, hi = c["lower"], c["upper"]
        locked = torch.zeros(B, n, dtype=torch.bool, device=q.device)
        qd_locked = torch.zeros_like(q)  # unscaled joint velocities of locked joints
        eye = torch.eye(n, dtype=q.dtype, device=q.device)
        # damping from the full Jacobian: removing (locked) columns of a full-column-rank
        # matrix never lowers its smallest singular value, so this lambda is safe throughout
        A_full = Js.transpose(1, 2) @ Js
        sigma = torch.linalg.eigvalsh(A_full)[:, 0].clamp_min(0.0).sqrt()
        ratio = (sigma / singular_threshold).clamp(max=1.0)
        lam2 = damping**2 * (1.0 - ratio**2)
        for it in range(n + 1):
            if it == 0:
                rhs = (Js.transpose(1, 2) @ x[..., None]).squeeze(-1)
                qds = torch.linalg.solve(A_full + lam2[:, None, None] * eye, rhs)
            else:
                resid = x - (Js @ (qd_locked / col)[..., None]).squeeze(-1)
                qds = _held_joints_step(Js, (~locked).to(q.dtype), resid, lam2, eye)
            qd = torch.where(locked, qd_locked, qds * col)
            q_pred = q + qd * dt
            over = (q_pred > hi) & ~locked
            under = (q_pred < lo) & ~locked
            hit = over | under
            if not bool(hit.any()):
                break
            target = torch.where(over, hi.expand_as(q), lo.expand_as(q))
            back = (target - q) / dt
            # a joint outside its range (bad initial q) is brought back, never pushed further,
            # and at most at its speed limit: reaching the range in one step could take 10x
            # that, and the common scale below would then slow every other joint as much
            outside = (q < lo) | (q > hi)
            back = torch.where(outside, torch.maximum(torch.minimum(back, vmax), -vmax), back)
            qd_locked = torch.where(hit, back, qd_locked)
            locked = locked | hit
        if bool(locked.any()):
            qd = _never_opposed(qd, locked, Js, x, col, lam2, eye, q, lo, hi, dt)
        # the damped solution contracts the scaled twist (v / L, w) as a whole, not v and w
        # apart: near a singularity the achieved |w| exceeded its limit by up to 7 % (in ~5 %
        # of random configurations), so the achieved twist J qdot is checked and the joint
        # velocities scaled back along their direction (an undamped solve meets the limit up
        # to round-off: left as it is)
        cart = torch.ones(B, dtype=q.dtype, device=q.device)
        if max_linear_speed is not None or max_angular_speed is not None:
            got = (J @ qd[..., None]).squeeze(-1)
            for limit, part in ((max_linear_speed, got[:, :3]), (max_angular_speed, got[:, 3:])):
                if limit is not None:
                    over = part.norm(dim=1) / limit
                    cart = torch.where(over > 1 + 1e-9, torch.minimum(cart, 1 / over), cart)
        ratio = (cart[:, None] * qd.abs() / vmax).amax(dim=1)
        scale = cart * torch.where(ratio > 1.0, 1.0 / ratio.clamp_min(1.0), torch.ones_like(ratio))
        qd = qd * scale[:, None]
        return JointVelocity(qd, sigma, lam2.sqrt(), locked, scale)

    def servo_cv(self, q: torch.Tensor, twist: torch.Tensor, dt: float, **options: Any
                 ) -> torch.Tensor:
        """Next joint positions for an end-effector twist held over ``dt``.

        ``q_next = q + qdot dt`` with ``qdot`` from :meth:`joint_velocity` (same keyword
        options: damping, singular_threshold, length_scale, max_joint_velocity,
        max_linear_speed, max_angular_speed), clamped to the limits against rounding.

        Args:
            q: (B, n) joint positions.
            twist: (B, 6) end-effector twist (v, w) in the base frame.
            dt: period [s].

        Returns:
            (B, n) joint positions within the limits; a joint that starts outside them moves
            back towards them at most at its speed limit (so ``(q_next - q) / dt = qdot``).
        """
        res = self.joint_velocity(q, twist, dt, **options)
        q = self._check_q(q)
        c = self.constants(q.dtype, q.device)
        # bounds widened to q itself: clamping a joint outside its range onto the range would
        # be a jump far beyond its speed limit
        lo, hi = torch.minimum(c["lower"], q), torch.maximum(c["upper"], q)
        return torch.minimum(torch.maximum(q + res.qdot * float(dt), lo), hi)

    def inverse_kinematics(self, pose: torch.Tensor, q0: torch.Tensor, *, iterations: int = 100,
                           tolerance: float = 1e-12,
                           reach_tolerance: tuple[float, float] | None = None,
                           **options: Any) -> torch.Tensor:
        """Joint positions reaching ``pose``: repeated limited DLS steps from ``q0``.

        Args:
            pose: (B, 4, 4) target end-effector pose, base frame.
            q0: (B, n) start configuration (the result stays in its branch).
            iterations: maximum number of DLS steps.
            tolerance: stop when every pose error (m and rad) is below it.
            reach_tolerance: None, or (metres, radians): raise ValueError when the pose found
                is farther than that from ``pose`` (an unreachable pose, or one in mm or in
                another frame) instead of returning the closest joints found. The Cartesian
                commands of :class:`SimulatedPSM` and :class:`DVRKArmAdapter` use
                (1e-4, 1e-3).

        Returns:
            (B, n) joint positions within limits (the closest found if unreachable and
            ``reach_tolerance`` is None).
        """
        q = self._check_q(q0, "q0").clone()
        pose = as_float_tensor(pose, "pose").to(dtype=q.dtype, device=q.device)
        check_shape(pose, [q.shape[0], 4, 4], "pose")
        _check_rigid(pose, "pose")
        if reach_tolerance is not None:
            try:
                reach_m, reach_rad = (float(v) for v in reach_tolerance)
            except (TypeError, ValueError):
                reach_m = reach_rad = math.nan
            if not (reach_m > 0 and reach_rad > 0):  # (NaN fails too)
                raise ValueError(f"reach_tolerance: expected None or (metres, radians) > 0, "
                                 f"got {reach_tolerance!r}")
        # bounded steps (m, rad per iteration) keep far starts from jumping branches
        options.setdefault("max_joint_velocity", math.inf)
        options.setdefault("max_linear_speed", 0.02)
        options.setdefault("max_angular_speed", 0.3)
        for _ in range(int(iterations)):
            T = self._frames(q)[1]
            dp = pose[:, :3, 3] - T[:, :3, 3]
            dr = rotation_log(pose[:, :3, :3] @ T[:, :3, :3].transpose(1, 2))
            err = torch.cat([dp, dr], 1)
            if err.numel() == 0 or float(err.abs().max()) < tolerance:  # B = 0: nothing to do
                break
            q = self.servo_cv(q, err, 1.0, **options)
        if reach_tolerance is not None:
            T = self._frames(q)[1]
            dp = (pose[:, :3, 3] - T[:, :3, 3]).norm(dim=1)
            dr = rotation_log(pose[:, :3, :3] @ T[:, :3, :3].transpose(1, 2)).norm(dim=1)
            far = (dp > reach_m) | (dr > reach_rad)
            if bool(far.any()):
                b = int(torch.nonzero(far)[0, 0])
                raise ValueError(
                    f"pose: not reached for arm {b}: after {int(iterations)} IK steps the "
                    f"closest joint positions found leave the tool tip "
                    f"{float(dp[b]) * 1e3:.3g} mm and {float(dr[b]):.3g} rad from it "
                    f"(reach_tolerance {reach_m:g} m, {reach_rad:g} rad). Poses are in metres, "
                    f"in the arm's base frame (the remote centre of motion): check the units "
                    f"and the frame, and that the pose lies within the joint limits; a "
                    f"reachable pose far from the start (or near the RCM) may need more "
                    f"iterations")
        return q


class PSM(RobotKinematics):
    """The dVRK patient-side manipulator: joints yaw, pitch, insertion, roll, wrist_pitch,
    wrist_yaw; end effector the tool tip (DH frame 6 times the tooltip rotation).

    Example:
        >>> psm = PSM.from_urdf()
        >>> psm.joint_names[:3]
        ('yaw', 'pitch', 'insertion')
        >>> psm.forward_kinematics(torch.zeros(2, 6, dtype=torch.float64))[:, 2, 3]
        tensor([0.0065, 0.0065], dtype=torch.float64)
    """

    def __init__(self, urdf: bytes | str, *, prefix: str = "psm_", end_link: str | None = None):
        names = [prefix + n for n in PSM_JOINT_NAMES]
        super().__init__(urdf, end_link or prefix + "tool_tip", names,
                         short_names=PSM_JOINT_NAMES)
        self.prefix = prefix
        jaw = self._urdf_joints.get(prefix + "jaw")
        self.jaw_limits = (jaw.lower, jaw.upper) if jaw is not None else (-0.698132, 1.39626)

    @classmethod
    def from_urdf(cls, path: str | pathlib.Path | None = None, *, prefix: str = "psm_",
                  end_link: str | None = None) -> PSM:
        """Load from a URDF file (None: the shipped ``dvrk_psm.urdf``).

        Raises:
            FileNotFoundError: no such file; ValueError: the URDF lacks the PSM joints.
        """
        path = default_psm_urdf() if path is None else pathlib.Path(path)
        return cls(path.read_bytes(), prefix=prefix, end_link=end_link)
