"""URDF parsing in float64: joints, origins and limits of a serial chain.

pytorch-kinematics parses joint origins in float32, which puts the PSM's tool tip ~3e-7 m
off; the kinematics are built from these float64 origins instead (see :mod:`.kinematics`).
"""

from __future__ import annotations

import math
import pathlib
import xml.etree.ElementTree as ET
from dataclasses import dataclass

import numpy as np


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
    here = pathlib.Path(__file__).resolve().parent.parent  # torch_dwtbem/
    for cand in (here / "data" / "dvrk_psm.urdf", here.parent / "robots" / "dvrk_psm.urdf"):
        if cand.is_file():
            return cand
    raise FileNotFoundError("dvrk_psm.urdf: not found in torch_dwtbem/data or robots/")
