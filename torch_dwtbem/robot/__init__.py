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

Modules: :mod:`.urdf` (float64 URDF parsing), :mod:`.kinematics` (``RobotKinematics``, ``PSM``,
damped least-squares velocity control), :mod:`.frames` (base placement, twists between
frames), :mod:`.simulated` (``SimulatedPSM``, CRTK names), :mod:`.dvrk` (``DVRKArmAdapter``
for real dVRK client arms, ``stream_twist``).
"""

from .dvrk import DVRKArmAdapter, stream_twist
from .frames import psm_base_pose_for, psm_nominal_joints, twist_base_to_world, twist_world_to_base
from .kinematics import PSM, PSM_JOINT_NAMES, JointVelocity, RobotKinematics, rotation_log
from .simulated import SimulatedPSM
from .urdf import UrdfJoint, default_psm_urdf, parse_urdf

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
