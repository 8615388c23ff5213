"""dVRK PSM kinematics, velocity control and CRTK arms, against an independent DH model."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from conftest import tolerance

from torch_dwtbem import ShapeError
from torch_dwtbem.robot import (
    PSM,
    DVRKArmAdapter,
    SimulatedPSM,
    default_psm_urdf,
    psm_base_pose_for,
    psm_nominal_joints,
    rotation_log,
    stream_twist,
    twist_base_to_world,
    twist_world_to_base,
)

# ---- independent reference: the modified-DH table of shared/design/robots.md, plain numpy --
# (type, alpha, a, d, offset), i-1_T_i = Rx(alpha) Tx(a) Rz(theta) Tz(d)
DH = [
    ("R", 1.5708, 0.0, 0.0, 1.5708),
    ("R", -1.5708, 0.0, 0.0, -1.5708),
    ("P", 1.5708, 0.0, 0.0, -0.4318),
    ("R", 0.0, 0.0, 0.4162, 0.0),
    ("R", -1.5708, 0.0, 0.0, -1.5708),
    ("R", -1.5708, 0.0091, 0.0, -1.5708),
]
LIMITS = np.array([[-1.588, 1.588], [-0.925025, 0.925025], [0.0, 0.24],
                   [-4.53786, 4.53786], [-1.39626, 1.39626], [-1.39626, 1.39626]])
TOOLTIP = np.array([[0, -1, 0, 0], [0, 0, 1, 0], [-1, 0, 0, 0], [0, 0, 0, 1]], dtype=float)


def _rx(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0, 0], [0, c, -s, 0], [0, s, c, 0], [0, 0, 0, 1.0]])


def _rz(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])


def _t(x=0.0, z=0.0):
    T = np.eye(4)
    T[0, 3], T[2, 3] = x, z
    return T


def dh_frames(q):
    """DH frames 1..6 and the tool tip, (7, 4, 4), for one configuration."""
    T, out = np.eye(4), []
    for (kind, alpha, a, d, off), qi in zip(DH, q, strict=True):
        theta, dd = (qi + off, d) if kind == "R" else (0.0, d + qi + off)
        T = T @ _rx(alpha) @ _t(x=a) @ _rz(theta) @ _t(z=dd)
        out.append(T)
    out.append(T @ TOOLTIP)
    return np.stack(out)


@pytest.fixture(scope="module")
def psm():
    return PSM.from_urdf()


def random_q(n, margin=0.0, gen=None, insertion=None):
    gen = gen or torch.Generator().manual_seed(1)
    lo = torch.tensor(LIMITS[:, 0]) + margin
    hi = torch.tensor(LIMITS[:, 1]) - margin
    q = lo + (hi - lo) * torch.rand(n, 6, generator=gen, dtype=torch.float64)
    if insertion is not None:
        q[:, 2] = insertion[0] + (insertion[1] - insertion[0]) * torch.rand(
            n, generator=gen, dtype=torch.float64)
    return q


# ---- model -------------------------------------------------------------------------------


def test_urdf_files_and_limits(psm, repo):
    assert default_psm_urdf().read_bytes() == (repo / "robots" / "dvrk_psm.urdf").read_bytes()
    assert psm.joint_names == ("yaw", "pitch", "insertion", "roll", "wrist_pitch", "wrist_yaw")
    np.testing.assert_array_equal(psm.lower.numpy(), LIMITS[:, 0])
    np.testing.assert_array_equal(psm.upper.numpy(), LIMITS[:, 1])
    np.testing.assert_array_equal(psm.effort_limits.numpy(),
                                  [3.316, 3.316, 9.878, 0.33, 0.25, 0.20])
    assert psm.jaw_limits == (-0.698132, 1.39626)
    # the jaw is a side branch: not among the chain's joints
    assert "psm_jaw" not in psm.pk_chain.get_joint_parameter_names()


def test_fk_equals_dh_table(psm):
    q = random_q(1000)
    T = psm.forward_kinematics(q).numpy()
    ref = np.stack([dh_frames(qi)[-1] for qi in q.numpy()])
    assert np.abs(T[:, :3, 3] - ref[:, :3, 3]).max() < 1e-9
    assert np.abs(T[:, :3, :3] - ref[:, :3, :3]).max() < 1e-9
    # every intermediate DH frame too: joint frame i (after joint i's motion, before the
    # URDF's fixed offset) times Rz(offset) Tz(d) (revolute) or Tz(offset + d) is DH frame i
    frames, _ = psm.joint_frames(q[:50])
    fixed = [(_rz(off) @ _t(z=d)) if kind == "R" else _t(z=off + d)
             for kind, _, _, d, off in DH]
    got = np.einsum("bnij,njk->bnik", frames.numpy(), np.stack(fixed))
    ref_f = np.stack([dh_frames(qi)[:6] for qi in q[:50].numpy()])
    assert np.abs(got - ref_f).max() < 1e-9


def test_fk_equals_float64_pk_chain(psm):
    q = random_q(200)
    pk_T = psm.pk_chain.forward_kinematics(q).get_matrix()
    assert (psm.forward_kinematics(q) - pk_T).abs().max() < 1e-12
    assert (psm.jacobian(q) - psm.pk_chain.jacobian(q)).abs().max() < 1e-12


def test_pk_urdf_parser_is_float32_limited(psm):
    """The reason for the float64 rebuild: pk's own URDF parse is off by ~1e-7 m."""
    import pytorch_kinematics as pk

    chain = pk.build_serial_chain_from_urdf(default_psm_urdf().read_bytes(), "psm_tool_tip")
    chain = chain.to(dtype=torch.float64)
    q = random_q(100)
    err = (chain.forward_kinematics(q).get_matrix() - psm.forward_kinematics(q)).abs().max()
    assert err > 1e-9


def test_jacobian_equals_finite_differences(psm):
    q = random_q(40, margin=1e-3)
    J = psm.jacobian(q)
    h = 1e-6
    cols = []
    for i in range(6):
        e = torch.zeros(6, dtype=torch.float64)
        e[i] = h
        Tp, Tm = psm.forward_kinematics(q + e), psm.forward_kinematics(q - e)
        v = (Tp[:, :3, 3] - Tm[:, :3, 3]) / (2 * h)
        w = rotation_log(Tp[:, :3, :3] @ Tm[:, :3, :3].transpose(1, 2)) / (2 * h)
        cols.append(torch.cat([v, w], 1))
    fd = torch.stack(cols, 2)
    assert (J - fd).abs().max() < 1e-7


def test_fk_gradcheck(psm):
    q = random_q(2, margin=0.1).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda x: psm.forward_kinematics(x)[:, :3, :], (q,))


def test_rcm_shaft_through_base_origin(psm):
    q = random_q(1000)
    frames, _ = psm.joint_frames(q)
    # the shaft: the roll axis (z of the roll joint frame), through the wrist point (the
    # origin of the wrist-pitch joint frame = DH frame 4)
    p, z = frames[:, 4, :3, 3], frames[:, 3, :3, 2]
    dist = torch.linalg.cross(p, z, dim=1).norm(dim=1)  # distance of the origin from the line
    assert dist.max() < 1e-12
    # the wrist point sits (insertion - 0.0156) m along the insertion axis from the RCM
    along = (p * frames[:, 2, :3, 2]).sum(1)
    np.testing.assert_allclose(along, q[:, 2] - 0.0156, atol=1e-12)


def test_zero_configuration(psm):
    """robots.md: at q = 0 the tip is at z = +0.0065 m. True for the tool tip (the wrist point,
    frames 4/5, is at 0.4318 - 0.4162 = 0.0156; the tip is a6 = 0.0091 further)."""
    frames, tip = psm.joint_frames(torch.zeros(1, 6, dtype=torch.float64))
    assert abs(float(tip[0, 2, 3]) - 0.0065) < 1e-9
    assert float(tip[0, :2, 3].norm()) < 1e-6  # 1.5708 != pi/2 tilts the shaft by ~7e-6 rad
    assert abs(float(frames[0, 4, 2, 3]) - 0.0156) < 1e-9
    np.testing.assert_allclose(tip[0].numpy(), dh_frames(np.zeros(6))[-1], atol=1e-15)


def test_batch_equals_loop(psm):
    q = random_q(5)
    T, J = psm.forward_kinematics(q), psm.jacobian(q)
    tw = torch.randn(5, 6, dtype=torch.float64) * 0.01
    qn = psm.servo_cv(q, tw, 0.01)
    for i in range(5):
        torch.testing.assert_close(psm.forward_kinematics(q[i:i + 1])[0], T[i], rtol=0,
                                   atol=1e-15)
        torch.testing.assert_close(psm.jacobian(q[i:i + 1])[0], J[i], rtol=0, atol=1e-15)
        torch.testing.assert_close(psm.servo_cv(q[i:i + 1], tw[i:i + 1], 0.01)[0], qn[i],
                                   rtol=1e-12, atol=1e-13)


def test_to_dtype_roundtrip(dtype):
    psm = PSM.from_urdf()
    q = random_q(10)
    ref = psm.forward_kinematics(q)
    psm.to(dtype)
    assert psm.lower.dtype == dtype and psm.pk_chain.dtype == dtype
    T = psm.forward_kinematics(q.to(dtype))
    assert T.dtype == dtype
    torch.testing.assert_close(T, ref.to(dtype), **tolerance(dtype, 10))
    J = psm.pk_chain.jacobian(q.to(dtype))
    torch.testing.assert_close(J, psm.jacobian(q.to(dtype)), **tolerance(dtype, 10))
    psm.to(torch.float64)
    assert (psm.forward_kinematics(q) - ref).abs().max() < 1e-15  # master copy kept
    assert psm.double().float().dtype == torch.float32


def test_simulated_arm_readings_are_on_its_device(device):
    """Every reading of a simulated arm, the jaw's included (it was made on the CPU), is on
    the arm's device."""
    arm = SimulatedPSM(PSM.from_urdf().to(device))
    arm.jaw.move_jp(0.3)
    jaw, _ = arm.jaw.measured_jp()
    q, _ = arm.measured_jp()
    assert jaw.device.type == q.device.type == device.type
    assert float(jaw) == pytest.approx(0.3)


def test_device(device):
    psm = PSM.from_urdf().to(device)
    q = random_q(3).to(device)
    T = psm.forward_kinematics(q)
    assert T.device.type == device.type
    qn = psm.servo_cv(q, torch.zeros(3, 6, dtype=torch.float64, device=device), 0.01)
    assert qn.device.type == device.type


# ---- velocity control ---------------------------------------------------------------------


def _achieved_twist(psm, q, q_next, dt):
    T0, T1 = psm.forward_kinematics(q), psm.forward_kinematics(q_next)
    v = (T1[:, :3, 3] - T0[:, :3, 3]) / dt
    w = rotation_log(T1[:, :3, :3] @ T0[:, :3, :3].transpose(1, 2)) / dt
    return torch.cat([v, w], 1)


def test_servo_cv_tracks_twist(psm):
    gen = torch.Generator().manual_seed(3)
    q = random_q(200, margin=0.2, gen=gen, insertion=(0.08, 0.2))
    d = torch.randn(200, 6, generator=gen, dtype=torch.float64)
    twist = torch.cat([0.01 * d[:, :3] / d[:, :3].norm(dim=1, keepdim=True),
                       0.1 * d[:, 3:] / d[:, 3:].norm(dim=1, keepdim=True)], 1)
    dt = 1e-3
    res = psm.joint_velocity(q, twist, dt)
    assert bool((res.scale == 1).all()) and not bool(res.locked.any())
    assert bool((res.damping == 0).all())
    got = _achieved_twist(psm, q, psm.servo_cv(q, twist, dt), dt)
    rel_v = (got[:, :3] - twist[:, :3]).norm(dim=1) / twist[:, :3].norm(dim=1)
    rel_w = (got[:, 3:] - twist[:, 3:]).norm(dim=1) / twist[:, 3:].norm(dim=1)
    assert rel_v.max() < 0.01 and rel_w.max() < 0.01


@pytest.mark.parametrize("insertion", [0.0, 0.0065, 0.0156, 0.02])
def test_servo_cv_near_singularity(psm, insertion):
    gen = torch.Generator().manual_seed(4)
    q = random_q(64, margin=0.05, gen=gen)
    q[:, 2] = insertion
    twist = torch.randn(64, 6, generator=gen, dtype=torch.float64) * torch.tensor(
        [0.05] * 3 + [1.0] * 3, dtype=torch.float64)
    res = psm.joint_velocity(q, twist, 1e-3)
    assert bool(torch.isfinite(res.qdot).all())
    assert bool((res.qdot.abs() <= psm.velocity_limits * (1 + 1e-12)).all())
    # without joint speed limits the damping alone keeps joint speeds bounded
    free = psm.joint_velocity(q, twist, 1e-3, max_joint_velocity=math.inf)
    assert bool(torch.isfinite(free.qdot).all())
    assert bool((free.damping > 0).all())
    assert float(free.qdot.abs().max()) < 100.0
    qn = psm.servo_cv(q, twist, 1e-3)
    assert bool(((qn >= psm.lower) & (qn <= psm.upper)).all())


def test_servo_cv_limits_enforced_random_walk(psm):
    gen = torch.Generator().manual_seed(5)
    q = random_q(16, gen=gen)
    scale = torch.tensor([0.05] * 3 + [2.0] * 3, dtype=torch.float64)
    lo, hi = psm.lower, psm.upper
    hits = torch.zeros(6, dtype=torch.bool)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # tiny batched ops: OpenMP on a loaded machine costs ~25x
    try:
        for _ in range(1000):
            twist = torch.randn(16, 6, generator=gen, dtype=torch.float64) * scale
            q = psm.servo_cv(q, twist, 0.02)
            assert bool(torch.isfinite(q).all())
            assert bool(((q >= lo) & (q <= hi)).all())
            hits |= ((q == lo) | (q == hi)).any(0)
    finally:
        torch.set_num_threads(threads)
    assert bool(hits.any())  # the walk really pressed against limits


def test_joint_limit_locking(psm):
    q = torch.tensor([[0.2, 0.1, 0.1, 0.3, 1.39626, 0.2]], dtype=torch.float64)
    J = psm.jacobian(q)
    qdot = torch.tensor([[0.1, -0.1, 0.01, 0.2, 0.5, 0.3]], dtype=torch.float64)
    twist = (J @ qdot[..., None]).squeeze(-1)  # pushes wrist_pitch past its upper limit
    res = psm.joint_velocity(q, twist, 0.01)
    assert bool(res.locked[0, 4]) and float(res.qdot[0, 4]) == 0.0
    # the other joints still move, and the pitch limit holds
    qn = psm.servo_cv(q, twist, 0.01)
    assert float(qn[0, 4]) == 1.39626
    assert float((qn - q)[0, [0, 1, 3]].abs().min()) > 0
    # a joint about to cross lands exactly on its limit
    q2 = q.clone()
    q2[0, 4] = 1.39626 - 1e-3
    qn2 = psm.servo_cv(q2, twist, 0.01)
    assert float(qn2[0, 4]) == pytest.approx(1.39626, abs=1e-15)


def test_velocity_limits(psm):
    q = random_q(8, margin=0.2, insertion=(0.08, 0.2))
    twist = torch.randn(8, 6, dtype=torch.float64)
    res = psm.joint_velocity(q, twist, 1e-3, max_joint_velocity=0.5)
    assert float(res.qdot.abs().max()) <= 0.5 + 1e-12
    # direction kept: the scaled solution is the unscaled one times a factor
    free = psm.joint_velocity(q, twist, 1e-3, max_joint_velocity=math.inf)
    torch.testing.assert_close(res.qdot, free.qdot * res.scale[:, None])
    tw = torch.tensor([[0.3, 0.0, 0.0, 0.0, 0.0, 4.0]], dtype=torch.float64)
    qq = q[:1]
    qn = psm.servo_cv(qq, tw, 1e-3, max_linear_speed=0.01, max_angular_speed=0.1,
                      max_joint_velocity=math.inf)
    got = _achieved_twist(psm, qq, qn, 1e-3)
    # one factor for v and w (the binding limit's, here |w|: 0.1 / 4): the screw is kept;
    # clipped apart, |v| went to its own limit (0.01) and the pivot point moved
    torch.testing.assert_close(got, tw * 0.025, rtol=0.01, atol=1e-5)


def test_clipped_pivot_keeps_its_pivot_point(psm):
    """A pivot about a point 5 cm from the tip (v = w x r), over both speed limits, became a
    pivot about a point 0.2 m away when |v| and |w| were clipped apart."""
    q = psm_nominal_joints(0.12).reshape(1, 6)
    w = torch.tensor([0.0, 0.0, 2.0], dtype=torch.float64)
    r = torch.tensor([0.05, 0.0, 0.0], dtype=torch.float64)
    tw = torch.cat([torch.linalg.cross(w, r), w])[None]  # |v| = 0.1, |w| = 2
    res = psm.joint_velocity(q, tw, 1e-3, max_linear_speed=0.05, max_angular_speed=0.5,
                             max_joint_velocity=math.inf)
    got = (psm.jacobian(q) @ res.qdot[..., None]).squeeze(-1)[0]
    torch.testing.assert_close(got, tw[0] * 0.25, rtol=1e-6, atol=1e-9)
    pivot = float(got[:3].norm() / got[3:].norm())  # |v| / |w| = the pivot's distance
    assert pivot == pytest.approx(0.05, rel=1e-6)


def test_cartesian_limits_hold_on_the_achieved_twist(psm):
    # anywhere in the joint ranges, singular configurations included: the damped solution
    # shrinks (v / L, w) as a whole and can turn it, so |w| alone overshot by up to 7 % before
    gen = torch.Generator().manual_seed(11)
    q = random_q(2000, margin=0.0, gen=gen)
    twist = torch.randn(2000, 6, generator=gen, dtype=torch.float64) * torch.tensor(
        [0.05] * 3 + [1.0] * 3, dtype=torch.float64)
    res = psm.joint_velocity(q, twist, 1e-3, max_linear_speed=0.01, max_angular_speed=0.1,
                             max_joint_velocity=math.inf)
    got = (psm.jacobian(q) @ res.qdot[..., None]).squeeze(-1)
    assert float(got[:, :3].norm(dim=1).max()) <= 0.01 * (1 + 2e-9)
    assert float(got[:, 3:].norm(dim=1).max()) <= 0.1 * (1 + 2e-9)
    damped = res.damping > 0
    assert bool(damped.any())  # the sample reaches the damped region where it mattered
    # away from it the limits act on the twist alone: nothing else is scaled
    clear = ~damped & ~res.locked.any(1)
    assert bool((res.scale[clear] == 1).all())


def test_servo_cv_float32():
    psm = PSM.from_urdf().to(torch.float32)
    q = random_q(4, margin=0.2, insertion=(0.08, 0.2)).float()
    twist = torch.tensor([[0.01, 0, 0, 0, 0, 0.1]] * 4, dtype=torch.float32)
    qn = psm.servo_cv(q, twist, 0.01)
    assert qn.dtype == torch.float32 and bool(torch.isfinite(qn).all())
    ref = PSM.from_urdf().servo_cv(q.double(), twist.double(), 0.01)
    torch.testing.assert_close(qn.double(), ref, rtol=1e-4, atol=1e-5)


def test_inverse_kinematics(psm):
    q_target = random_q(6, margin=0.3, insertion=(0.08, 0.2))
    q0 = q_target + 0.05 * torch.randn(6, 6, dtype=torch.float64)
    pose = psm.forward_kinematics(q_target)
    q = psm.inverse_kinematics(pose, q0)
    T = psm.forward_kinematics(q)
    assert (T - pose).abs().max() < 1e-9


def test_inverse_kinematics_of_no_poses(psm):
    """B = 0 gives (0, 6), as forward kinematics and servo_cv do (it raised in max())."""
    q = psm.inverse_kinematics(torch.zeros(0, 4, 4, dtype=torch.float64),
                               torch.zeros(0, 6, dtype=torch.float64))
    assert q.shape == (0, 6)


@pytest.mark.parametrize("joint, value", [(2, -0.002), (4, 1.45), (0, 1.7)])
def test_joint_outside_its_range_moves_back_at_its_speed_limit(psm, joint, value):
    """Insertion 2 mm below 0 (or a wrist/yaw past its limit): the clamp onto the range
    used to jump ~10x the speed limit and the common scale slowed the other joints as much."""
    q = torch.tensor([[0.1, -0.2, 0.12, 0.3, 0.1, -0.1]], dtype=torch.float64)
    q[0, joint] = value
    twist = torch.tensor([[0.01, 0.0, 0.0, 0.0, 0.0, 0.0]], dtype=torch.float64)
    dt = 1e-3
    res = psm.joint_velocity(q, twist, dt)
    qn = psm.servo_cv(q, twist, dt)
    vmax = psm.velocity_limits
    torch.testing.assert_close((qn - q) / dt, res.qdot, rtol=0, atol=1e-9)  # qdot is the step
    assert bool(((qn - q).abs() <= vmax * dt * (1 + 1e-9)).all())
    back = 1.0 if value < psm.lower[joint] else -1.0
    assert float(qn[0, joint]) == pytest.approx(value + back * float(vmax[joint]) * dt,
                                                abs=1e-12)
    assert float(res.scale) == 1.0  # the other joints keep their speed


def test_servo_cv_from_outside_the_limits_random(psm):
    gen = torch.Generator().manual_seed(8)
    q = random_q(300, gen=gen)
    q[::3, 2] = -0.003
    q[1::4, 4] = 1.5
    q[2::5, 0] = -1.7
    twist = torch.randn(300, 6, generator=gen, dtype=torch.float64) * torch.tensor(
        [0.05] * 3 + [1.0] * 3, dtype=torch.float64)
    lo, hi, vmax = psm.lower, psm.upper, psm.velocity_limits
    for dt in (1e-3, 0.02):
        res = psm.joint_velocity(q, twist, dt)
        qn = psm.servo_cv(q, twist, dt)
        torch.testing.assert_close((qn - q) / dt, res.qdot, rtol=0, atol=1e-9)
        assert bool(((qn - q).abs() <= vmax * dt * (1 + 1e-9)).all())
        # never further out than it was, never past the other limit
        dist = lambda x: (lo - x).clamp_min(0) + (x - hi).clamp_min(0)  # noqa: E731
        assert bool((dist(qn) <= dist(q)).all())
        assert bool(((qn >= torch.minimum(lo, q)) & (qn <= torch.maximum(hi, q))).all())


@pytest.mark.parametrize("option", ["max_linear_speed", "max_angular_speed"])
@pytest.mark.parametrize("value", [-0.05, 0.0, float("nan"), float("inf")])
def test_cartesian_speed_limits_are_positive_finite(psm, option, value):
    """A negative limit reversed the command, NaN made every joint NaN."""
    q = torch.tensor([[0.1, -0.2, 0.12, 0.3, 0.1, -0.1]], dtype=torch.float64)
    twist = torch.tensor([[0.01, 0.0, 0.0, 0.0, 0.0, 0.1]], dtype=torch.float64)
    with pytest.raises(ValueError, match=f"{option}: expected a positive finite number"):
        psm.servo_cv(q, twist, 1e-3, **{option: value})
    psm.servo_cv(q, twist, 1e-3, **{option: None})  # None: no limit


def _rodrigues(axis: torch.Tensor, theta: float) -> torch.Tensor:
    a = axis / axis.norm(dim=-1, keepdim=True)
    z = torch.zeros_like(a[:, 0])
    K = torch.stack([torch.stack([z, -a[:, 2], a[:, 1]], -1),
                     torch.stack([a[:, 2], z, -a[:, 0]], -1),
                     torch.stack([-a[:, 1], a[:, 0], z], -1)], -2)
    eye = torch.eye(3, dtype=a.dtype)
    return eye + math.sin(theta) * K + (1.0 - math.cos(theta)) * (K @ K), a


@pytest.mark.parametrize("theta", [math.pi - 1e-3, math.pi - 1e-5, math.pi - 1e-7, math.pi,
                                   math.pi / 2 - 1e-9, math.pi / 2 + 1e-9, 2.5, 0.3])
def test_rotation_log_near_pi(theta):
    """The near-pi branch took the axis from (R + I) / 2: 1e-3 rad off at pi - 1e-3."""
    gen = torch.Generator().manual_seed(2)
    axes = torch.cat([torch.tensor([[1.0, 2.0, 3.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0],
                                    [0.0, -1.0, 0.0], [1.0, -1.0, 1.0]], dtype=torch.float64),
                      torch.randn(50, 3, generator=gen, dtype=torch.float64)])
    R, a = _rodrigues(axes, theta)
    w = rotation_log(R)
    err = (w - theta * a).norm(dim=1)
    if theta == math.pi:  # either sign of the axis is the same rotation
        err = torch.minimum(err, (w + theta * a).norm(dim=1))
    assert float(err.max()) < 1e-9


# ---- bad input ----------------------------------------------------------------------------


def test_half_precision_is_refused_by_the_velocity_solve(psm):
    with pytest.raises(ShapeError, match="float32 or float64"):
        psm.servo_cv(torch.zeros(1, 6).half(), torch.zeros(1, 6).half(), 0.1)


def test_bad_input(psm, repo):
    with pytest.raises(ShapeError, match=r"q: expected \(2, 6\), got \(2, 5\)"):
        psm.forward_kinematics(torch.zeros(2, 5, dtype=torch.float64))
    with pytest.raises(ShapeError, match=r"q: expected \(B, 6\), got \(6\)"):
        psm.jacobian(torch.zeros(6, dtype=torch.float64))
    bad = torch.zeros(2, 6, dtype=torch.float64)
    bad[1, 3] = float("nan")
    with pytest.raises(ShapeError, match="finite"):
        psm.forward_kinematics(bad)
    with pytest.raises(ShapeError, match=r"twist: expected \(2, 6\)"):
        psm.servo_cv(torch.zeros(2, 6, dtype=torch.float64), torch.zeros(2, 5), 0.01)
    with pytest.raises(ShapeError, match=r"twist: expected \(2, 6\)"):
        psm.servo_cv(torch.zeros(2, 6, dtype=torch.float64), torch.zeros(3, 6), 0.01)
    with pytest.raises(ShapeError, match="twist: expected finite"):
        psm.servo_cv(torch.zeros(1, 6, dtype=torch.float64),
                     torch.full((1, 6), float("inf")), 0.01)
    with pytest.raises(ValueError, match="dt"):
        psm.servo_cv(torch.zeros(1, 6, dtype=torch.float64), torch.zeros(1, 6), 0.0)
    text = (repo / "robots" / "dvrk_psm.urdf").read_text()
    with pytest.raises(ValueError, match="missing .*psm_roll"):
        PSM(text.replace('"psm_roll"', '"psm_spin"'))
    with pytest.raises(ValueError, match="end link"):
        PSM(text, end_link="nowhere")
    with pytest.raises(ValueError, match="XML"):
        PSM(b"<robot><joint")
    with pytest.raises(FileNotFoundError):
        PSM.from_urdf(repo / "robots" / "no_such.urdf")


# ---- placement and frames -----------------------------------------------------------------


def test_base_pose_placement(psm):
    tips = torch.tensor([[0.05, -0.02, 0.01], [0.0, 0.1, -0.03]], dtype=torch.float64)
    approach = torch.tensor([[0.0, 0.0, -1.0], [0.3, -0.2, -1.0]], dtype=torch.float64)
    T_wb = psm_base_pose_for(tips, psm=psm, insertion=0.12, approach=approach, roll=0.4)
    R = T_wb[:, :3, :3]
    torch.testing.assert_close(R @ R.transpose(1, 2), torch.eye(3, dtype=torch.float64)
                               .expand(2, 3, 3), rtol=0, atol=1e-14)
    assert bool((torch.linalg.det(R) > 0.999).all())
    q = psm_nominal_joints(0.12)[None].expand(2, 6)
    frames, tip_b = psm.joint_frames(q)
    tip_w = (T_wb @ tip_b)[:, :3, 3]
    torch.testing.assert_close(tip_w, tips, rtol=0, atol=1e-14)
    # the insertion axis (RCM -> tip) in the world is the approach direction
    a = approach / approach.norm(dim=1, keepdim=True)
    torch.testing.assert_close(R @ frames[:, 2, :3, 2:3], a[..., None], rtol=0, atol=1e-14)
    # and the tip lies on it up to the ~4e-7 m the 1.5708 (not pi/2) angles leave
    shaft_w = tip_w - T_wb[:, :3, 3]
    shaft_w = shaft_w / shaft_w.norm(dim=1, keepdim=True)
    torch.testing.assert_close(shaft_w, a, rtol=0, atol=1e-6)
    single = psm_base_pose_for(tips[0], psm=psm, approach=approach[0], roll=0.4)
    torch.testing.assert_close(single, T_wb[0])
    up = psm_base_pose_for(tips[0], psm=psm, approach=(0.0, 0.0, 1.0))  # antiparallel case
    assert abs(float(torch.linalg.det(up[:3, :3])) - 1) < 1e-12


def test_world_twist_drives_tip_in_world(psm):
    tip = torch.tensor([0.02, 0.03, 0.0], dtype=torch.float64)
    T_wb = psm_base_pose_for(tip, psm=psm, approach=(0.2, 0.1, -1.0), roll=1.0)
    q = psm_nominal_joints(0.12)[None] + 0.05
    tw_world = torch.tensor([[0.01, -0.005, 0.003, 0.05, 0.0, -0.08]], dtype=torch.float64)
    tw_base = twist_world_to_base(tw_world, T_wb)
    torch.testing.assert_close(twist_base_to_world(tw_base, T_wb), tw_world)
    dt = 1e-3
    qn = psm.servo_cv(q, tw_base, dt)
    Tw0 = T_wb @ psm.forward_kinematics(q)[0]
    Tw1 = T_wb @ psm.forward_kinematics(qn)[0]
    v = (Tw1[:3, 3] - Tw0[:3, 3]) / dt
    w = rotation_log(Tw1[:3, :3] @ Tw0[:3, :3].T) / dt
    torch.testing.assert_close(torch.cat([v, w]), tw_world[0], rtol=0.01, atol=1e-5)
    with pytest.raises(ShapeError, match="twist"):
        twist_world_to_base(torch.zeros(2, 3), T_wb)


# ---- CRTK arms ----------------------------------------------------------------------------


def test_simulated_psm(psm):
    q0 = psm_nominal_joints(0.1) + torch.tensor([0.1, -0.1, 0.0, 0.2, 0.1, 0.0],
                                                dtype=torch.float64)
    arm = SimulatedPSM(psm, q0, rate=500.0)
    assert arm.enable() and arm.home()
    arm.move_jp(q0).wait()
    pos, vel, eff, t0 = arm.measured_js()
    assert pos.shape == (6,) and vel.shape == (6,) and eff.shape == (6,)
    torch.testing.assert_close(pos, q0)
    pose, _ = arm.measured_cp()
    torch.testing.assert_close(pose, psm.forward_kinematics(q0[None])[0])
    twist = torch.tensor([0.005, 0.0, -0.002, 0.0, 0.05, 0.0], dtype=torch.float64)
    for _ in range(10):
        stream_twist(arm, twist, 1.0 / arm.rate)
    _, t1 = arm.measured_jp()
    assert t1 == pytest.approx(t0 + 10 / 500.0)
    cv, _ = arm.measured_cv()
    torch.testing.assert_close(cv, twist, rtol=0.01, atol=1e-5)
    pose1, _ = arm.measured_cp()
    torch.testing.assert_close(pose1[:3, 3] - pose[:3, 3], twist[:3] * 10 / 500.0,
                               rtol=0.01, atol=1e-7)
    # body Jacobian = spatial rotated into the tool frame
    Js, Jb = arm.spatial.jacobian(), arm.body.jacobian()
    R = pose1[:3, :3]
    torch.testing.assert_close(Jb[:3], R.T @ Js[:3])
    torch.testing.assert_close(Jb[3:], R.T @ Js[3:])
    # servo_jp clamps to the joint limits; servo_jr is relative
    arm.servo_jp(torch.tensor([5.0, 0.0, 0.5, 0.0, 0.0, 0.0], dtype=torch.float64))
    q, _ = arm.measured_jp()
    assert float(q[0]) == 1.588 and float(q[2]) == 0.24
    arm.servo_jr(torch.tensor([-0.1, 0, -0.1, 0, 0, 0], dtype=torch.float64))
    q2, _ = arm.measured_jp()
    torch.testing.assert_close(q2 - q, torch.tensor([-0.1, 0, -0.1, 0, 0, 0],
                                                    dtype=torch.float64))
    # servo_cp through IK
    arm.move_jp(q0)
    target = psm.forward_kinematics(q0[None] + 0.02)[0]
    arm.servo_cp(target)
    got, _ = arm.measured_cp()
    assert (got - target).abs().max() < 1e-9
    arm.jaw.open()
    assert float(arm.jaw.measured_jp()[0]) > 0
    arm.jaw.close()
    assert float(arm.jaw.measured_jp()[0]) == 0.0


def test_simulated_psm_batched(psm):
    q0 = random_q(3, margin=0.3, insertion=(0.08, 0.2))
    arm = SimulatedPSM(psm, q0)
    pose, _ = arm.measured_cp()
    assert pose.shape == (3, 4, 4) and arm.spatial.jacobian().shape == (3, 6, 6)
    twist = torch.randn(3, 6, dtype=torch.float64) * 0.01
    q1 = stream_twist(arm, twist, 1e-3)
    torch.testing.assert_close(q1, psm.servo_cv(q0, twist, 1e-3))
    with pytest.raises(ShapeError, match="twist"):
        stream_twist(arm, torch.zeros(6, dtype=torch.float64), 1e-3)


class FakeClock:
    """The adapter's time source in tests: time passes only when told."""

    def __init__(self):
        self.t = 100.0

    def __call__(self):
        return self.t


class FakeDVRKArm:
    """Stands in for a dVRK Python client arm: numpy in, (numpy, t) out."""

    def __init__(self, q):
        self.q = np.asarray(q, dtype=float)
        self.sent = []
        self.t = 0.0
        self.jaw = self

    def measured_jp(self):
        return self.q.copy(), self.t

    def measured_js(self):
        return self.q.copy(), np.zeros(6), np.zeros(6), self.t

    def servo_jp(self, q):
        assert isinstance(q, np.ndarray)
        self.sent.append(q)
        self.q = q.copy()
        self.t += 0.001

    def move_jp(self, q):
        self.q = np.asarray(q).copy()
        return self

    def wait(self, *a, **k):
        return True

    def enable(self, *a):
        return True

    def home(self, *a):
        return True

    def open(self, *a):
        self.opened = True

    def close(self):
        self.opened = False


def test_dvrk_adapter_with_fake_arm(psm):
    q0 = psm_nominal_joints(0.1).numpy() + 0.05
    fake = FakeDVRKArm(q0)
    clock = FakeClock()
    arm = DVRKArmAdapter(fake, psm, clock=clock)
    assert arm.enable() and arm.home()
    assert arm.move_jp(torch.as_tensor(q0)).wait()
    q, t = arm.measured_jp()
    assert q.shape == (6,) and t == 0.0
    pose, _ = arm.measured_cp()
    torch.testing.assert_close(pose, psm.forward_kinematics(torch.as_tensor(q0)[None])[0])
    twist = torch.tensor([0.01, 0, 0, 0, 0, 0.1], dtype=torch.float64)
    q1 = stream_twist(arm, twist, 1e-3)
    assert len(fake.sent) == 1
    np.testing.assert_allclose(fake.sent[0], q1.numpy())
    torch.testing.assert_close(q1, psm.servo_cv(torch.as_tensor(q0)[None], twist[None],
                                                1e-3)[0])
    clock.t += 0.05  # 0.01 rad in one command: fine after 50 ms, not 1 ms after the last
    arm.servo_cp(psm.forward_kinematics(torch.as_tensor(q0 + 0.01)[None])[0])
    np.testing.assert_allclose(fake.q, q0 + 0.01, atol=1e-8)
    arm.jaw.open()
    assert fake.opened
    arm.jaw.close()
    assert not fake.opened
    assert arm.spatial.jacobian().shape == (6, 6)
    # batched over a list of arms
    arms = DVRKArmAdapter([FakeDVRKArm(q0), FakeDVRKArm(q0 - 0.02)], psm)
    assert arms.measured_jp()[0].shape == (2, 6)
    with pytest.raises(TypeError, match="expected an object with"):
        DVRKArmAdapter(object(), psm)


def test_arm_commands_need_one_row_per_arm(psm):
    """(3, 6) for one arm silently made its state (3, 6); the adapter dropped rows."""
    arm = SimulatedPSM(psm)
    with pytest.raises(ShapeError, match=r"q: expected \(6,\) or \(1, 6\), got \(3, 6\)"):
        arm.servo_jp(torch.zeros(3, 6, dtype=torch.float64))
    assert arm.measured_jp()[0].shape == (6,) and arm.measured_js()[1].shape == (6,)
    q0 = random_q(2, margin=0.3, insertion=(0.08, 0.2))
    arms = SimulatedPSM(psm, q0)
    for command in (arms.servo_jp, arms.move_jp, arms.servo_jr):
        with pytest.raises(ShapeError, match=r"expected \(6,\) or \(2, 6\), got \(5, 6\)"):
            command(torch.zeros(5, 6, dtype=torch.float64))
    with pytest.raises(ShapeError, match=r"got \(2, 1, 6\)"):
        arms.servo_jp(q0[:, None])
    torch.testing.assert_close(arms.measured_jp()[0], q0, rtol=0, atol=0)  # unchanged
    arms.move_jp(q0[1])  # one row still goes to every arm
    torch.testing.assert_close(arms.measured_jp()[0], q0[1].expand(2, 6), rtol=0, atol=0)
    q0n = psm_nominal_joints(0.1).numpy()
    fakes = [FakeDVRKArm(q0n), FakeDVRKArm(q0n + 0.01)]
    adapter = DVRKArmAdapter(fakes, psm)
    for command in (adapter.servo_jp, adapter.move_jp, adapter.servo_jr):
        with pytest.raises(ShapeError, match=r"expected \(6,\) or \(2, 6\), got \(3, 6\)"):
            command(torch.zeros(3, 6, dtype=torch.float64))
    assert not any(f.sent for f in fakes)
    np.testing.assert_array_equal(fakes[1].q, q0n + 0.01)
    adapter.servo_jp(torch.as_tensor(q0n))
    assert [len(f.sent) for f in fakes] == [1, 1]


def test_adapter_refuses_servo_jumps_and_sends_nothing(psm):
    """servo_cp sent one IK solution at once: a pose 5 cm away went to the position loop as
    one jump. Servo commands beyond speed limit x max_servo_interval are refused now."""
    q0 = psm_nominal_joints(0.1).reshape(-1).numpy()
    fakes = [FakeDVRKArm(q0), FakeDVRKArm(q0)]
    clock = FakeClock()
    arms = DVRKArmAdapter(fakes, psm, clock=clock)
    far = psm.forward_kinematics(torch.as_tensor(q0)[None])[0].clone()
    far[2, 3] -= 0.05  # 5 cm deeper: ~5 cm of insertion
    with pytest.raises(ValueError, match=r"joint insertion of arm 0 would move 0\.05.* more "
                                         r"than 0\.02 .*move_jp / move_cp"):
        arms.servo_cp(far)
    jump = np.zeros(6)
    jump[1] = 0.2  # 0.2 rad of pitch: more than 1.5 rad/s x 0.1 s
    with pytest.raises(ValueError, match=r"joint pitch of arm 1 would move 0\.2 from"):
        arms.servo_jr(torch.as_tensor(np.stack([0 * jump, jump])))
    with pytest.raises(ValueError, match=r"joint pitch of arm 0 would move 0\.2 from"):
        arms.servo_jp(torch.as_tensor(q0 + jump))
    assert not any(f.sent for f in fakes)  # nothing went to either arm
    # streaming and small steps pass; large moves go through move_jp; the check can be lifted
    stream_twist(arms, torch.tensor([[0.01, 0, 0, 0, 0, 0.1]] * 2, dtype=torch.float64), 1e-3)
    clock.t += 0.1
    arms.servo_jr(torch.as_tensor(0.5 * jump))
    assert [len(f.sent) for f in fakes] == [2, 2]
    assert arms.move_jp(torch.as_tensor(q0 + jump)).wait()
    lifted = DVRKArmAdapter(FakeDVRKArm(q0), psm, max_servo_interval=None)
    lifted.servo_cp(far)
    np.testing.assert_allclose(lifted._arms[0].q[2], q0[2] + 0.05, atol=1e-6)
    for bad in (0.0, -1.0, math.nan, "x"):
        with pytest.raises(ValueError, match="max_servo_interval"):
            DVRKArmAdapter(FakeDVRKArm(q0), psm, max_servo_interval=bad)


def test_adapter_check_follows_the_stream_rate(psm):
    """The check bounded each command by speed limit x 0.1 s whatever the rate: streamed
    every millisecond with dt = 1.0 (a unit slip), the tip moved 24.5 cm in 0.15 s."""
    q0 = psm_nominal_joints(0.12).reshape(-1).numpy()
    fake, clock = FakeDVRKArm(q0), FakeClock()
    arm = DVRKArmAdapter(fake, psm, clock=clock)
    twist = torch.tensor([0.0, 0.0, 0.01, 0.0, 0.0, 0.0], dtype=torch.float64)
    stream_twist(arm, twist, 1e-3)  # the first command may cover max_servo_interval
    for _ in range(20):  # at the rate dt says: every step passes
        clock.t += 1e-3
        stream_twist(arm, twist, 1e-3)
    assert len(fake.sent) == 21
    clock.t += 1e-3
    with pytest.raises(ValueError, match=r"insertion of arm 0 would move 0\.01 .* more than "
                                         r"0\.0004 .*x 0\.002 s: twice the time since"):
        stream_twist(arm, twist, 1.0)  # 1 cm in 1 ms
    assert len(fake.sent) == 21
    clock.t += 0.2  # after a pause the window is back to max_servo_interval (2 cm)
    stream_twist(arm, twist, 1.0)
    assert len(fake.sent) == 22
    # a target outside the limits: the refusal says it was clamped
    clock.t += 1e-3
    q = torch.as_tensor(fake.q).clone()
    q[2] = -0.05
    with pytest.raises(ValueError, match=r"asked -0\.05, outside its limits: clamped to 0"):
        arm.servo_jp(q)


def test_adapter_moves_restart_the_stream_from_the_measured_position(psm):
    """Without setpoint_jp the adapter kept the last position it had servoed to: after
    home(), a zero twist sent the arm straight back to where the stream had left it."""
    q0 = psm_nominal_joints(0.12).reshape(-1).numpy()
    fake, clock = FakeDVRKArm(q0), FakeClock()
    arm = DVRKArmAdapter(fake, psm, clock=clock)
    yaw = torch.tensor([0.0, 0.0, 0.0, 0.0, 0.0, 0.5], dtype=torch.float64)
    for _ in range(50):
        clock.t += 1e-3
        stream_twist(arm, yaw, 1e-3)
    moved = fake.q.copy()
    assert np.abs(moved - q0).max() > 0.02
    fake.q = q0.copy()  # the arm's own homing (the fake's home() does not move it)
    assert arm.home()
    clock.t += 1e-3
    stream_twist(arm, torch.zeros(6, dtype=torch.float64), 1e-3)
    np.testing.assert_allclose(fake.sent[-1], q0, rtol=0, atol=1e-12)
    # move_cp: the IK, then the arm's move_jp; the next stream starts where the arm is
    target = psm.forward_kinematics(torch.as_tensor(moved)[None])[0]
    assert arm.move_cp(target).wait()
    np.testing.assert_allclose(fake.q, moved, atol=1e-8)
    with pytest.raises(ShapeError, match=r"pose: expected \(4, 4\) or \(1, 4, 4\), got "
                                         r"\(3, 4\)"):
        arm.move_cp(target[:3])
    with pytest.raises(ShapeError, match=r"pose: expected"):
        SimulatedPSM(psm).servo_cp(target[:3, :3])


def test_adapter_jaw_and_reads_cover_every_arm(psm):
    """jaw.open() returned the last arm's handle only; measured_js gave zero velocities for
    arms that report none."""
    q0 = psm_nominal_joints(0.12).reshape(-1).numpy()

    class Handle:
        def __init__(self):
            self.waited = False

        def wait(self, *a, **k):
            self.waited = True
            return True

    class Jaw:
        def __init__(self):
            self.handle = Handle()

        def open(self, *a):
            return self.handle

    fakes = [FakeDVRKArm(q0), FakeDVRKArm(q0)]
    for f in fakes:
        f.jaw = Jaw()
    arms = DVRKArmAdapter(fakes, psm)
    assert arms.jaw.open().wait()
    assert all(f.jaw.handle.waited for f in fakes)
    assert arms.measured_jv()[0].shape == (2, 6)

    class Bare:
        def measured_jp(self):
            return q0.copy()

        def servo_jp(self, q):
            pass

    bare = DVRKArmAdapter(Bare(), psm)
    for read in (bare.measured_js, bare.measured_jv, bare.measured_cv):
        with pytest.raises(AttributeError, match="no measured_js"):
            read()


def test_adapter_keeps_the_setpoints_of_arms_that_moved_before_a_failure(psm):
    q0 = psm_nominal_joints(0.12).reshape(-1).numpy()

    class Failing(FakeDVRKArm):
        def servo_jp(self, q):
            raise RuntimeError("arm 1 is not enabled")

    class NoSetpoint(FakeDVRKArm):
        pass

    clock = FakeClock()
    arms = DVRKArmAdapter([NoSetpoint(q0), Failing(q0)], psm, clock=clock)
    dq = np.zeros(6)
    dq[0] = 0.01
    with pytest.raises(RuntimeError, match="not enabled"):
        arms.servo_jr(torch.as_tensor(dq))
    sp = arms.setpoint_jp()[0].numpy()
    np.testing.assert_allclose(sp[0], q0 + dq, rtol=0, atol=1e-12)  # arm 0 did move
    np.testing.assert_allclose(sp[1], q0, rtol=0, atol=1e-12)  # arm 1 did not


class _LaggingArm:
    """A fake dVRK client arm whose position loop has a steady following error: measured =
    setpoint - lag. ``with_setpoint``: it offers ``setpoint_jp()`` as the CRTK client does."""

    def __init__(self, q0, lag, with_setpoint):
        self.setpoint = np.asarray(q0, dtype=np.float64).copy()
        self.lag = np.asarray(lag, dtype=np.float64)
        if with_setpoint:
            self.setpoint_jp = lambda: self.setpoint.copy()

    def measured_jp(self):
        return self.setpoint - self.lag

    def servo_jp(self, q):
        self.setpoint = np.asarray(q, dtype=np.float64).copy()


@pytest.mark.parametrize("with_setpoint", [True, False])
def test_relative_commands_add_to_the_setpoint_not_the_measured_position(psm, with_setpoint):
    """On the dVRK servo_jr adds to the setpoint. Integrating from the measured position added
    the following error again at every tick: under a zero twist the setpoint drifted by
    0.2 rad and 5 cm in one second at 1 kHz."""
    q0 = psm_nominal_joints(0.12).reshape(-1).numpy()
    lag = np.array([0.0, 2e-4, -5e-5, 0.0, 0.0, 0.0])
    zero = torch.zeros(6, dtype=torch.float64)
    raw = _LaggingArm(q0, lag, with_setpoint)
    # without setpoint_jp the adapter starts from the measured position (it knows no other),
    # then from what it sent: one lag, no drift; a bare arm without it drifts (not tested)
    start = q0 if with_setpoint else q0 - lag
    for arm in ((raw, DVRKArmAdapter(raw, psm)) if with_setpoint else (DVRKArmAdapter(raw, psm),)):
        raw.setpoint = q0.copy()
        for _ in range(200):
            stream_twist(arm, zero, 1e-3, psm=psm)
        np.testing.assert_allclose(raw.setpoint, start, rtol=0, atol=1e-12)
    adapter = DVRKArmAdapter(_LaggingArm(q0, lag, with_setpoint), psm)
    for _ in range(50):
        adapter.servo_jr(np.zeros(6))
    np.testing.assert_allclose(adapter.setpoint_jp()[0].numpy(), start, rtol=0, atol=1e-12)


def test_non_rigid_poses_and_non_finite_twists_are_refused(psm):
    """A scaled base pose scaled every twist; a sheared IK target was chased into the limits."""
    tw = torch.zeros(1, 6, dtype=torch.float64)
    scaled = 3 * torch.eye(4, dtype=torch.float64)
    with pytest.raises(ShapeError, match="base_pose: expected rigid"):
        twist_world_to_base(tw, scaled)
    with pytest.raises(ShapeError, match="twist: expected finite"):
        twist_world_to_base(torch.full((1, 6), float("nan"), dtype=torch.float64),
                            torch.eye(4, dtype=torch.float64))
    q = psm_nominal_joints(0.12).reshape(1, 6)
    pose = psm.forward_kinematics(q).clone()
    pose[:, :3, :3] *= 2
    with pytest.raises(ShapeError, match="pose: expected rigid"):
        psm.inverse_kinematics(pose, q)
    mirrored = psm.forward_kinematics(q).clone()
    mirrored[:, :3, 0] *= -1  # orthonormal but det -1
    with pytest.raises(ShapeError, match="pose: expected rigid"):
        psm.inverse_kinematics(mirrored, q)


def test_calibrated_poses_to_six_decimals_or_in_float32_pass_the_rigid_check(psm):
    """Found by a robotics user's audit: a hand-eye calibration rounded to 6 decimals or
    given in float32 was refused as not rigid (a 1e-8 test after the cast to float64), with
    a message that gave no numbers."""
    T = psm_base_pose_for(torch.tensor([0.01, 0.02, 0.15], dtype=torch.float64),
                          approach=(0.3, 0.2, 1.0))
    tw = torch.tensor([[0.01, 0.0, 0.0, 0.0, 0.02, 0.0]], dtype=torch.float64)
    want = twist_world_to_base(tw, T)
    for given in (T.float(), torch.tensor(np.round(T.numpy(), 6))):
        torch.testing.assert_close(twist_world_to_base(tw, given), want, rtol=0, atol=1e-8)
    q = psm_nominal_joints(0.12).reshape(1, 6)
    pose = psm.forward_kinematics(q)
    rounded = torch.tensor(np.round(pose.numpy(), 6))
    psm.inverse_kinematics(rounded, q + 0.01, reach_tolerance=(1e-5, 1e-5))
    with pytest.raises(ShapeError, match=r"got \|R\^T R - I\| = 0.02, det R = 1.03.*"
                                         r"transform 1.*torch.linalg.svd"):
        twist_world_to_base(tw.expand(2, 6), torch.stack([T, 1.01 * T]))


def test_cartesian_moves_to_unreachable_poses_raise_and_send_nothing(psm):
    """Found by a robotics user's audit: move_cp to a pose given in mm sent the IK's
    closest joints (insertion at its 0.24 m limit, 12 cm deeper) without a word."""
    q0 = psm_nominal_joints(0.1).numpy() + 0.05
    fake = FakeDVRKArm(q0)
    adapter = DVRKArmAdapter(fake, psm, clock=FakeClock())
    pose = adapter.measured_cp()[0]
    in_mm = pose.clone()
    in_mm[:3, 3] *= 1000
    sim = SimulatedPSM(psm, psm_nominal_joints(0.1) + 0.05)
    for command in (adapter.move_cp, adapter.servo_cp, sim.move_cp, sim.servo_cp):
        with pytest.raises(ValueError, match=r"pose: not reached for arm 0.*check the units"):
            command(in_mm)
    assert fake.sent == [] and np.array_equal(fake.q, q0)  # nothing sent, nothing moved
    torch.testing.assert_close(sim.measured_jp()[0], psm_nominal_joints(0.1) + 0.05)
    near = pose.clone()
    near[:3, 3] += torch.tensor([0.01, 0.005, -0.01], dtype=near.dtype)
    adapter.move_cp(near).wait()
    torch.testing.assert_close(adapter.measured_cp()[0], near, rtol=0, atol=1e-9)
    # the IK alone keeps returning the closest joints unless asked to check
    q = psm.inverse_kinematics(in_mm[None], torch.as_tensor(q0)[None])
    assert float(q[0, 2]) == pytest.approx(float(psm.upper[2]))
    with pytest.raises(ValueError, match="reach_tolerance: expected None or"):
        psm.inverse_kinematics(pose[None], torch.as_tensor(q0)[None], reach_tolerance=(0, 1))


def test_adapter_refuses_joint_readings_in_mm_or_degrees(psm):
    """An arm reporting insertion in mm (120 for 0.12 m) was streamed from as is."""
    q = psm_nominal_joints(0.12).numpy()
    in_mm = q.copy()
    in_mm[2] *= 1000
    in_deg = np.degrees(q + 0.3)
    for reading, joint in ((in_mm, "insertion"), (in_deg, "yaw")):
        adapter = DVRKArmAdapter(FakeDVRKArm(reading), psm, clock=FakeClock())
        with pytest.raises(ValueError, match=f"joint {joint} reads .*degrees or mm"):
            adapter.measured_jp()
        with pytest.raises(ValueError, match="degrees or mm"):
            stream_twist(adapter, torch.zeros(6, dtype=torch.float64), 0.001)
    assert DVRKArmAdapter(FakeDVRKArm(q), psm).measured_jp()[0].shape == (6,)


def test_servo_cv_never_turns_against_the_command_when_joints_lock(psm):
    """Joints landing on their limits within one long step kept their landing velocities,
    and with three wrist joints locked the tool turned against the commanded rotation
    (scaled cosine -0.55 here; 223 of 20,000 random large steps opposed the command)."""
    q = torch.tensor([[-0.8981, 0.6069, 0.0409, -3.4397, -1.3179, 1.2815]], dtype=torch.float64)
    tw = torch.tensor([[0.0219, 0.0012, -0.0251, -0.4292, -0.0281, -0.1023]], dtype=torch.float64)
    gen = torch.Generator().manual_seed(9)
    qs = torch.cat([q, random_q(2000, gen=gen, insertion=(0.03, 0.24))])
    tws = torch.cat([tw, torch.randn(2000, 6, generator=gen, dtype=torch.float64)
                     * torch.tensor([1.0] * 3 + [10.0] * 3, dtype=torch.float64)])
    scale = torch.tensor([10.0] * 3 + [1.0] * 3, dtype=torch.float64)  # length_scale 0.1
    # and rows with a joint outside its range (brought back, never pushed further)
    out = random_q(300, gen=gen, insertion=(0.03, 0.24))
    out[:100, 3] = psm.upper[3] + 0.05
    out[100:200, 4] = psm.lower[4] - 0.05
    out[200:, 2] = -0.002
    tws_out = torch.randn(300, 6, generator=gen, dtype=torch.float64) * torch.tensor(
        [1.0] * 3 + [10.0] * 3, dtype=torch.float64)
    lo, hi = psm.lower, psm.upper
    for dt, opts in ((0.5, dict(max_linear_speed=0.05, max_angular_speed=1.0)), (0.1, {})):
        res = psm.joint_velocity(qs, tws, dt, **opts)
        got = (psm.jacobian(qs) @ res.qdot[..., None]).squeeze(-1)
        assert bool((((got * scale) * (tws * scale)).sum(1) >= -1e-12).all())
        step = qs + res.qdot * dt  # (before servo_cv's own clamp against rounding)
        assert bool(((step >= lo - 1e-9) & (step <= hi + 1e-9)).all())
        assert bool((res.qdot.abs() <= psm.velocity_limits * (1 + 1e-9)).all())
        res = psm.joint_velocity(out, tws_out, dt, **opts)
        step = out + res.qdot * dt
        below, above = out < lo, out > hi
        assert bool((step[below] >= out[below] - 1e-12).all())
        assert bool((step[above] <= out[above] + 1e-12).all())
        inside = ~(below | above)
        assert bool(((step >= lo - 1e-9) | ~inside).all() and ((step <= hi + 1e-9) | ~inside).all())
        assert bool((res.qdot.abs() <= psm.velocity_limits * (1 + 1e-9)).all())


def test_adapter_brings_a_joint_read_outside_its_range_back_gradually(psm):
    """A roll read past its limit was clamped onto the limit in one 1 ms servo command: a
    jump of 0.062 rad, about 20x its speed limit."""
    q0 = np.array([0.1, -0.1, 0.12, 4.6, 0.0, 0.0])  # roll past +4.53786
    fake = FakeDVRKArm(q0)
    arm = DVRKArmAdapter(fake, psm, clock=FakeClock())
    stream_twist(arm, torch.zeros(6, dtype=torch.float64), 0.001)
    step = np.abs(fake.sent[-1] - q0)
    assert step[3] <= float(psm.velocity_limits[3]) * 0.001 * (1 + 1e-9) and step[3] > 0
    assert fake.sent[-1][3] < q0[3]  # on its way back


def test_adapter_checks_joint_state_reads_and_jaw_angles(psm):
    """measured_js readings of the wrong length, NaN or None went through (a stack error
    later, for two arms of different lengths); jaw.open(60) sent 60 rad."""
    class Arm(FakeDVRKArm):
        def __init__(self, q, js):
            super().__init__(q)
            self.js = js
            self.jaw = self.Jaw()

        def measured_js(self):
            return self.js

        class Jaw:
            angle = None

            def open(self, angle=None):
                self.angle = angle

            def measured_jp(self):
                return np.array([0.3]), 1.0

    q0 = psm_nominal_joints(0.1).numpy()
    for js, message in [((np.zeros(7), np.zeros(6), np.zeros(6)), "arm 0's position: expected 6"),
                        ((q0, np.full(6, np.nan), np.zeros(6)), "velocity: expected 6 finite values"),
                        (None, "measured_js: arm 0 returned NoneType")]:
        with pytest.raises(ShapeError, match=message):
            DVRKArmAdapter(Arm(q0, js), psm).measured_js()
    fake = Arm(q0, (q0, np.zeros(6), np.zeros(6)))
    arm = DVRKArmAdapter(fake, psm)
    arm.jaw.open(60)
    assert fake.jaw.angle == pytest.approx(psm.jaw_limits[1])
    assert arm.jaw.measured_jp() == (pytest.approx(0.3), 1.0)
    with pytest.raises(ShapeError, match="angle: expected a finite jaw angle"):
        arm.jaw.open(float("nan"))


def test_adapter_reads_unpublished_velocities_as_nan_and_takes_tensor_jaw_angles(psm):
    """Some CRTK clients publish empty velocity and effort arrays: refused by the first
    version of the measured_js check. A 0-d tensor jaw angle was refused too."""
    q0 = psm_nominal_joints(0.1).numpy()

    class Arm(FakeDVRKArm):
        def measured_js(self):
            return self.q.copy(), np.array([]), np.array([]), 2.0

    arm = DVRKArmAdapter(Arm(q0), psm)
    q, v, e, t = arm.measured_js()
    assert torch.equal(q, torch.as_tensor(q0)) and bool(torch.isnan(v).all()) and t == 2.0
    fake = FakeDVRKArm(q0)
    DVRKArmAdapter(fake, psm).jaw.open(torch.tensor(0.5))
    assert fake.opened
