"""Robot kinematics over pytorch-kinematics: the dVRK PSM, velocity control, CRTK-named arms.

The model is built from a URDF. pytorch-kinematics parses joint origins in float32, which puts
the tool tip ~3e-7 m off; this module therefore reads the origins itself in float64
(``xml.etree``), keeps a float64 master copy, and

* evaluates forward kinematics and the geometric Jacobian with its own batched torch kernel
  (six joint transforms and a few matmuls: small per-call overhead), and
* offers :attr:`RobotKinematics.pk_chain`, a pytorch-kinematics ``SerialChain`` whose frames are
  rebuilt from the float64 origins, used as an independent cross-check in the tests.

Joint order of :class:`PSM` (dVRK convention): yaw, pitch, insertion, roll, wrist_pitch,
wrist_yaw. The base frame is the remote centre of motion (RCM); the tool shaft passes through
its origin for every configuration (inherent in the kinematics, nothing is enforced).

Twists are 6-vectors ``(v, w)``, linear first: ``v`` the velocity of the tool-tip point and
``w`` the angular velocity, both expressed in the base frame (the Jacobian's convention).

Example:
    >>> psm = PSM.from_urdf()
    >>> q = torch.tensor([[0.1, -0.2, 0.12, 0.3, 0.1, -0.1]], dtype=torch.float64)
    >>> psm.forward_kinematics(q).shape, psm.jacobian(q).shape
    (torch.Size([1, 4, 4]), torch.Size([1, 6, 6]))
    >>> twist = torch.tensor([[0.01, 0.0, 0.0, 0.0, 0.0, 0.0]], dtype=torch.float64)
    >>> psm.servo_cv(q, twist, 1e-3).shape
    torch.Size([1, 6])
"""

from __future__ import annotations

import math
import pathlib
import time
import xml.etree.ElementTree as ET
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np
import torch
from torch import nn

from ._checks import (
    ShapeError,
    as_float_tensor,
    as_scalar,
    check_finite,
    check_number,
    check_shape,
    check_solver_dtype,
)

__all__ = [
    "PSM_JOINT_NAMES",
    "UrdfJoint",
    "parse_urdf",
    "default_psm_urdf",
    "RobotKinematics",
    "PSM",
    "JointVelocity",
    "SimulatedPSM",
    "DVRKArmAdapter",
    "stream_twist",
    "psm_nominal_joints",
    "psm_base_pose_for",
    "twist_world_to_base",
    "twist_base_to_world",
    "rotation_log",
]

PSM_JOINT_NAMES = ("yaw", "pitch", "insertion", "roll", "wrist_pitch", "wrist_yaw")


# --------------------------------------------------------------------------------------------
# URDF parsing (float64)
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class UrdfJoint:
    """One URDF joint, origins in float64.

    ``origin`` is the (4, 4) parent-to-joint transform ``Trans(xyz) Rz(y) Ry(p) Rx(r)``.
    """

    name: str
    type: str
    parent: str
    child: str
    origin: np.ndarray
    axis: np.ndarray
    lower: float
    upper: float
    effort: float
    velocity: float


def _rpy_matrix(r: float, p: float, y: float) -> np.ndarray:
    """URDF fixed-axis roll-pitch-yaw: Rz(y) Ry(p) Rx(r), float64."""
    cr, sr, cp, sp, cy, sy = (math.cos(r), math.sin(r), math.cos(p), math.sin(p),
                              math.cos(y), math.sin(y))
    rx = np.array([[1.0, 0.0, 0.0], [0.0, cr, -sr], [0.0, sr, cr]])
    ry = np.array([[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]])
    rz = np.array([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]])
    return rz @ ry @ rx


def _floats(text: str | None, n: int, default: float, what: str) -> list[float]:
    if text is None:
        return [default] * n
    vals = [float(v) for v in text.split()]
    if len(vals) != n:
        raise ValueError(f"urdf: {what}: expected {n} numbers, got {text!r}")
    return vals


def parse_urdf(urdf: bytes | str) -> tuple[str, dict[str, UrdfJoint]]:
    """Parse a URDF's joints with float64 origins.

    Args:
        urdf: the XML document as bytes or str.

    Returns:
        (robot name, {joint name: UrdfJoint}) in document order.

    Raises:
        ValueError: malformed XML or joint elements.
    """
    try:
        root = ET.fromstring(urdf)
    except ET.ParseError as exc:
        raise ValueError(f"urdf: not valid XML ({exc})") from exc
    if root.tag != "robot":
        raise ValueError(f"urdf: expected a <robot> root element, got <{root.tag}>")
    joints: dict[str, UrdfJoint] = {}
    for el in root.findall("joint"):
        name = el.get("name")
        jtype = el.get("type")
        parent, child = el.find("parent"), el.find("child")
        if name is None or jtype is None or parent is None or child is None:
            raise ValueError("urdf: a <joint> lacks name, type, parent or child")
        origin = el.find("origin")
        xyz = _floats(None if origin is None else origin.get("xyz"), 3, 0.0, f"{name} xyz")
        rpy = _floats(None if origin is None else origin.get("rpy"), 3, 0.0, f"{name} rpy")
        T = np.eye(4)
        T[:3, :3] = _rpy_matrix(*rpy)
        T[:3, 3] = xyz
        axis_el = el.find("axis")
        axis = np.array(_floats(None if axis_el is None else axis_el.get("xyz"), 3, 0.0, "axis"))
        if axis_el is None:
            axis = np.array([1.0, 0.0, 0.0])  # the URDF default axis
        if jtype != "fixed":
            norm = float(np.linalg.norm(axis))
            if norm == 0.0:
                raise ValueError(f"urdf: joint {name!r} has a zero axis")
            axis = axis / norm
        lim = el.find("limit")
        lo = float(lim.get("lower", "-inf")) if lim is not None else -math.inf
        hi = float(lim.get("upper", "inf")) if lim is not None else math.inf
        if jtype == "continuous":
            lo, hi = -math.inf, math.inf
        eff = float(lim.get("effort", "inf")) if lim is not None else math.inf
        vel = float(lim.get("velocity", "inf")) if lim is not None else math.inf
        joints[name] = UrdfJoint(name, jtype, parent.get("link"), child.get("link"), T, axis,
                                 lo, hi, eff, vel)
    return root.get("name", ""), joints


def default_psm_urdf() -> pathlib.Path:
    """Path of the shipped PSM URDF: the package copy first, then the repository's robots/."""
    here = pathlib.Path(__file__).resolve().parent
    for cand in (here / "data" / "dvrk_psm.urdf", here.parent / "robots" / "dvrk_psm.urdf"):
        if cand.is_file():
            return cand
    raise FileNotFoundError("dvrk_psm.urdf: not found in torch_dwtbem/data or robots/")


# --------------------------------------------------------------------------------------------
# small SO(3) helpers
# --------------------------------------------------------------------------------------------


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


# --------------------------------------------------------------------------------------------
# kinematics
# --------------------------------------------------------------------------------------------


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
                           tolerance: float = 1e-12, **options: Any) -> torch.Tensor:
        """Joint positions reaching ``pose``: repeated limited DLS steps from ``q0``.

        Args:
            pose: (B, 4, 4) target end-effector pose, base frame.
            q0: (B, n) start configuration (the result stays in its branch).
            iterations: maximum number of DLS steps.
            tolerance: stop when every pose error (m and rad) is below it.

        Returns:
            (B, n) joint positions within limits (the closest found if unreachable).
        """
        q = self._check_q(q0, "q0").clone()
        pose = as_float_tensor(pose, "pose").to(dtype=q.dtype, device=q.device)
        check_shape(pose, [q.shape[0], 4, 4], "pose")
        _check_rigid(pose, "pose")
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


# --------------------------------------------------------------------------------------------
# placement and frames
# --------------------------------------------------------------------------------------------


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


def _check_rigid(T: torch.Tensor, name: str) -> None:
    """Raise ShapeError unless every (..., 4, 4) ``T`` is a rigid transform (orthonormal,
    right-handed rotation; last row 0 0 0 1): a scaled or sheared pose would silently scale
    twists or be chased by the IK."""
    check_finite(T, name)
    tol = 1e-4 if T.dtype == torch.float32 else 1e-8
    R = T[..., :3, :3]
    eye = torch.eye(3, dtype=T.dtype, device=T.device)
    bottom = torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=T.dtype, device=T.device)
    ok = ((R.transpose(-1, -2) @ R - eye).abs().amax((-1, -2)) < tol) & (
        torch.linalg.det(R) > 0) & ((T[..., 3, :] - bottom).abs().amax(-1) < tol)
    if not bool(ok.all()):
        raise ShapeError(f"{name}: expected rigid transforms (orthonormal rotation, det +1, "
                         f"last row 0 0 0 1)")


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


# --------------------------------------------------------------------------------------------
# CRTK-named arms
# --------------------------------------------------------------------------------------------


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
        """Cartesian command through IK (a few DLS iterations from the current joints)."""
        self.servo_jp(self.psm.inverse_kinematics(_pose_rows(pose, self._q), self._q,
                                                  **options))

    def move_jp(self, q) -> _Done:
        """Move to joint positions (instantaneous in simulation); returns a handle."""
        q = self._in_q(q, "q")
        self._q = torch.minimum(torch.maximum(q, self.psm.lower.to(q)), self.psm.upper.to(q))
        self._qd = torch.zeros_like(self._q)
        return _Done()

    def move_cp(self, pose) -> _Done:
        return self.move_jp(self.psm.inverse_kinematics(_pose_rows(pose, self._q), self._q))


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
        return q, ts[0]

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
        :meth:`servo_jp` (refused like it when the pose is far)."""
        q = self._q()
        self.servo_jp(self.psm.inverse_kinematics(_pose_rows(pose, q), q, **options))

    def move_jp(self, q) -> _AdapterMove:
        """The arms' own trajectory to joint positions (clamped to the limits); returns a
        handle whose ``wait()`` waits for every arm."""
        return _AdapterMove(self._send("move_jp", q))

    def move_cp(self, pose, **options: Any) -> _AdapterMove:
        """Large Cartesian move: this library's IK from the measured joints, then
        :meth:`move_jp` (the arms' own trajectory generator)."""
        q = self._q()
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
