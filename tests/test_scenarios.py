"""Tests of torch_dwtbem.sim.scenarios: reachable targets and closed-loop episodes (kidney).

References: the targets' construction rules (lengths, plane, rigid rotation about the gripper
centroid), a fresh plant moved in one step, the ground-truth metrics of sim.feedback, the PSM
URDF's joint limits, and the stiffness-free property (mu x 10 changes nothing).
"""

from __future__ import annotations

import math
import re
import types

import pytest
import torch

from torch_dwtbem._checks import ShapeError
from torch_dwtbem.servo import ShapeServo
from torch_dwtbem.sim import Scene
from torch_dwtbem.sim.arms import PSMRig
from torch_dwtbem.sim.feedback import Feedback, best_shift_rms
from torch_dwtbem.sim.plant import EquilibriumError
from torch_dwtbem.sim.scenarios import (
    EpisodeLog,
    Targets,
    make_targets,
    reach_targets,
    reachable_targets,
    run_episodes,
    summarize,
)

D = torch.float64
HELD = ("converged", "stalled", "timeout", "occluded", "invalid")


pytestmark = pytest.mark.usefixtures("one_thread")




@pytest.fixture(scope="module")
def scene2(kidney):
    return Scene(kidney, "linear", batch_size=2)


def _fake_scene(B: int, G: int = 3):
    g = torch.Generator().manual_seed(5)
    pos = 0.03 * torch.randn(B, G, 3, generator=g, dtype=D)
    return types.SimpleNamespace(batch_size=B, num_grippers=G, gripper_positions=pos,
                                 rest_gripper_positions=pos)


# ----------------------------------------------------------------------------- targets
def test_make_targets_lengths_and_plane():
    scene = _fake_scene(200)
    delta, rotation = make_targets(scene, seed=1, min_move=0.01, max_move=0.03)
    assert delta.shape == (200, 3, 3) and rotation.shape == (200, 3, 3)
    length = delta.norm(dim=-1)
    assert float(length.min()) >= 0.01 - 1e-12 and float(length.max()) <= 0.03 + 1e-12
    assert float(length.min()) < 0.011 and float(length.max()) > 0.029  # the range is used
    assert bool((delta[..., 2] == 0).all())
    assert bool((rotation == 0).all())
    # directions are spread over the circle (mean resultant length small)
    unit = delta[..., :2] / length[..., None]
    assert float(unit.reshape(-1, 2).mean(0).norm()) < 0.1
    # reproducible, and the seed matters
    again, _ = make_targets(scene, seed=1, min_move=0.01, max_move=0.03)
    torch.testing.assert_close(again, delta, rtol=0, atol=0)
    other, _ = make_targets(scene, seed=2, min_move=0.01, max_move=0.03)
    assert not torch.equal(other, delta)


def test_make_targets_rotation_is_rigid_about_the_centroid():
    scene = _fake_scene(100)
    delta, rotation = make_targets(scene, seed=3, rotation_deg=30.0)
    theta = rotation[..., 2]  # (B, G): one angle per scene, about the vertical axis
    assert bool((rotation[..., :2] == 0).all())
    torch.testing.assert_close(theta, theta[:, :1].expand_as(theta), rtol=0, atol=0)
    assert float(theta.abs().max()) <= math.radians(30) + 1e-12
    assert float(theta.abs().max()) > math.radians(20)
    # remove the rigid rotation of the configuration about its centroid: what is left is the
    # per-gripper horizontal translation of 1 to 3 cm
    pos = scene.gripper_positions
    rel = pos - pos.mean(1, keepdim=True)
    c, s = theta.cos(), theta.sin()
    rigid = torch.stack([c * rel[..., 0] - s * rel[..., 1] - rel[..., 0],
                         s * rel[..., 0] + c * rel[..., 1] - rel[..., 1],
                         torch.zeros_like(c)], -1)
    rest = delta - rigid
    length = rest.norm(dim=-1)
    assert float(length.min()) >= 0.01 - 1e-12 and float(length.max()) <= 0.03 + 1e-12
    assert bool((delta[..., 2] == 0).all())


def test_make_targets_bad_range():
    with pytest.raises(ShapeError, match="min_move"):
        make_targets(_fake_scene(2), min_move=0.03, max_move=0.01)
    with pytest.raises(ShapeError, match="min_rotation"):
        make_targets(_fake_scene(2), rotation_deg=10.0, min_rotation_deg=20.0)


def test_make_targets_min_rotation():
    scene = _fake_scene(200)
    _, plain = make_targets(scene, seed=4, rotation_deg=30.0)
    _, zero_min = make_targets(scene, seed=4, rotation_deg=30.0, min_rotation_deg=0.0)
    torch.testing.assert_close(plain, zero_min, rtol=0, atol=0)  # same draws as before
    _, rot = make_targets(scene, seed=4, rotation_deg=45.0, min_rotation_deg=30.0)
    deg = torch.rad2deg(rot[:, 0, 2])
    assert float(deg.abs().min()) >= 30.0 - 1e-9 and float(deg.abs().max()) <= 45.0 + 1e-9
    assert bool((deg > 0).any()) and bool((deg < 0).any())  # both senses
    # the same draw: the sign follows the plain rule's sign
    assert bool((torch.sign(deg) == torch.sign(plain[:, 0, 2])).all())


def test_reach_targets_resets_and_matches_a_fresh_move(kidney, scene2):
    delta, rotation = make_targets(scene2, seed=0, rotation_deg=10.0)
    targets = reach_targets(scene2, delta, rotation)
    assert isinstance(targets, Targets)
    rest = torch.as_tensor(kidney.nodes, dtype=D)
    torch.testing.assert_close(scene2.nodes, rest.expand_as(scene2.nodes), rtol=0, atol=0)
    torch.testing.assert_close(scene2.gripper_positions,
                               torch.as_tensor(kidney.grasp_points, dtype=D).expand(2, -1, -1),
                               rtol=0, atol=0)
    fresh = Scene(kidney, "linear", batch_size=2)
    fresh.move_grippers(delta, rotation)
    torch.testing.assert_close(targets.nodes, fresh.nodes, rtol=1e-10, atol=1e-12)
    assert float((targets.nodes - rest).norm(dim=-1).max()) > 0.01


# ----------------------------------------------------------------------------- episodes
def _episode(kidney, *, gain, seed=0, iterations=10, B=2, mu=1071.0, rig=False, **servo_kw):
    scene = Scene(kidney, "linear", mu=mu, batch_size=B)
    feedback = Feedback(kidney, "contour", B)
    targets = reach_targets(scene, *make_targets(scene, seed=seed))
    arms = PSMRig(scene.gripper_positions) if rig else None
    servo = ShapeServo(levels=3, gain=gain, tolerance=0.3, **servo_kw)
    log = run_episodes(servo, scene, feedback, targets, max_iterations=iterations, rig=arms)
    return log, scene, feedback, targets, arms


def _check_log(log: EpisodeLog, B: int):
    K = len(log.seconds)
    assert log.error.shape == (K + 1, B) and log.surface_error.shape == (K + 1, B)
    assert log.nu.shape == (K, B) and log.condition.shape == (K, B)
    assert log.observe_seconds.shape == (K,) and log.plant_seconds.shape == (K,)
    assert len(log.tips) == K + 1 and all(t.shape == (B, 3, 3) for t in log.tips)
    assert len(log.status) == B and len(log.reason) == B and log.iterations.shape == (B,)
    assert bool((log.iterations >= 1).all()) and bool((log.iterations <= K).all())
    assert bool(torch.isfinite(log.error).all()) and bool(torch.isfinite(log.surface_error).all())
    assert all(bool(torch.isfinite(t).all()) for t in log.tips)


def test_closed_loop_contour_converges(kidney):
    log, scene, feedback, targets, _ = _episode(kidney, gain=1.0)
    _check_log(log, 2)
    assert log.unit == "px"
    first, last = log.error[0], log.error[-1]
    assert bool((first > 10).all())  # 1-3 cm gripper moves: tens of pixels
    assert bool((last < 0.5 * first).all()), log.error
    assert bool((log.surface_error[-1] < 0.5 * log.surface_error[0]).all())
    # the log's error is the ground truth: recompute it on the final state
    target_signal = feedback.observe(targets.nodes, truth=True)
    now = best_shift_rms(feedback.observe(scene.nodes, truth=True).values, target_signal.values)
    torch.testing.assert_close(log.error[-1], now)
    s = summarize(log, threshold=2.0)
    assert s["success_rate"] == float((last <= 2.0).double().mean())
    assert s["final_error_mean"] == pytest.approx(float(last.mean()))


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_closed_loop_contour_converges_at_gain_2(kidney, seed):
    """The issue's default silhouette gain (method.md section 9: best at ~2 on the liver),
    reachable targets: the error must fall (final < half the initial) without oscillating
    (never above 2x the initial). Measured on the kidney: seed 0 barely (30.8 -> 14.6 px),
    seed 1 stays ~30 px, seeds 2 and 3 swing to 100-300 px; gain 1 does better (test above;
    seed 3 fails at gain 1 too, see test_correspondence_is_not_flipped)."""
    log, *_ = _episode(kidney, gain=2.0, seed=seed)
    _check_log(log, 2)
    assert bool((log.error.max(0).values <= 2.0 * log.error[0]).all()), log.error
    assert bool((log.error[-1] < 0.5 * log.error[0]).all()), log.error


@pytest.mark.parametrize("seed", [0, 3])
def test_correspondence_is_not_flipped(kidney, scene2, seed):
    """A reachable target made without rotation (grippers moved 1-3 cm in plane) from the
    rest shape: the servo's correspondence must be the nearest one, so its info.error (RMS
    after the cyclic shift only) equals the ground-truth best-shift RMS and the alignment
    angle is small. Seed 3: the kidney's near-symmetric outline aligns at ~180 degrees
    (angle -3.11 / 2.87 rad, shift ~108 / 160 of 256), du is then the distance to the far
    side, the predicted gripper motion ~250 px instead of ~40 px, and the loop fails."""
    targets = reach_targets(scene2, *make_targets(scene2, seed=seed))
    feedback = Feedback(kidney, "contour", 2)
    current = feedback.observe(scene2.nodes, truth=True)
    target = feedback.observe(targets.nodes, truth=True)
    points = feedback.gripper_points(scene2.gripper_positions)
    _, info = ShapeServo(levels=3)(current, target, points)
    truth = best_shift_rms(current.values, target.values)
    assert bool((info.alignment.angle.abs() < math.radians(30)).all()), info.alignment.angle
    # the servo's shift is rotation-aware (cyclic_correspondence with max_angle = 90 deg), not
    # the nearest one, so its error is >= the best-shift RMS; the integrator measured seed 0:
    # 19.2 / 30.8 px vs 19.0 / 30.8, seed 3: 19.2 / 39.4 vs 19.0 / 26.6 px (that target
    # holds a -15.7 deg rotation-like deformation, which the correspondence follows). A flip
    # would give ~240 px.
    assert bool((info.error >= truth - 1e-6).all())
    assert bool((info.error <= 1.6 * truth + 0.5).all()), (info.error, truth)


def test_mu_does_not_change_the_loop(kidney):
    """Pure Dirichlet loading: the plant's displacements and the BEM's A are free of mu, so
    the closed-loop trajectory is the same for mu and 10 mu (an issue criterion)."""
    a, *_ = _episode(kidney, gain=1.0, iterations=6)
    b, *_ = _episode(kidney, gain=1.0, iterations=6, mu=10710.0)
    torch.testing.assert_close(b.error, a.error, rtol=1e-9, atol=0)
    torch.testing.assert_close(b.surface_error, a.surface_error, rtol=1e-9, atol=0)
    for ta, tb in zip(a.tips, b.tips, strict=True):
        torch.testing.assert_close(tb, ta, rtol=1e-9, atol=1e-12)


def test_mu_does_not_change_the_neo_hookean_loop(kidney):
    """The same with the nonlinear plant (lambda scales with mu: the equilibria coincide)."""
    logs = []
    for mu in (1071.0, 10710.0):
        scene = Scene(kidney, "neo_hookean", mu=mu, batch_size=1)
        feedback = Feedback(kidney, "contour", 1)
        targets = reach_targets(scene, *make_targets(scene, seed=0))
        logs.append(run_episodes(ShapeServo(levels=3, gain=1.0), scene, feedback, targets,
                                 max_iterations=3))
    torch.testing.assert_close(logs[1].error, logs[0].error, rtol=1e-7, atol=1e-9)


def test_closed_loop_with_psms(kidney):
    log, scene, _, _, rig = _episode(kidney, gain=1.0, rig=True)
    _check_log(log, 2)
    assert bool((log.error[-1] < 0.5 * log.error[0]).all()), log.error
    q = rig.joint_positions()
    assert q.shape == (2, 3, 6)
    lo, hi = rig.psm.lower.to(q), rig.psm.upper.to(q)
    assert bool((q >= lo - 1e-12).all()) and bool((q <= hi + 1e-12).all())
    # the plant's grippers are where the arms' tool tips are
    tips = rig.tip_poses()[..., :3, 3]
    torch.testing.assert_close(scene.gripper_positions, tips.to(D), rtol=0, atol=1e-9)


def _grasp_points(B=2, G=3):
    gen = torch.Generator().manual_seed(6)
    return 0.1 * torch.rand(B, G, 3, generator=gen, dtype=D)


def test_psm_rig_bad_input():
    gp = _grasp_points()
    rig = PSMRig(gp)
    with pytest.raises(ShapeError, match=r"grasp_points: expected \(B, G, 3\), got \(3, 3\)"):
        PSMRig(gp[0])
    with pytest.raises(ShapeError, match="at least one scene"):
        PSMRig(torch.zeros(0, 3, 3, dtype=D))
    with pytest.raises(ShapeError, match="grasp_points: expected finite"):
        PSMRig(torch.full((1, 2, 3), float("nan"), dtype=D))
    with pytest.raises(ValueError, match="dt"):
        PSMRig(gp, dt=0.0)
    with pytest.raises(ValueError, match="max_linear_speed"):
        PSMRig(gp, max_linear_speed=-0.05)
    with pytest.raises(ValueError, match="max_angular_speed"):
        PSMRig(gp, max_angular_speed=float("nan"))
    # an array works as the tensor does
    torch.testing.assert_close(PSMRig(gp.numpy()).base, rig.base, rtol=0, atol=0)
    for shape in ((2, 3, 2), (2, 4, 3), (1, 3, 3)):
        with pytest.raises(ShapeError, match=r"delta: expected \(2, 3, 3\), got "
                           + re.escape(str(shape))):
            rig.move(torch.zeros(shape, dtype=D), torch.zeros(shape, dtype=D))
    with pytest.raises(ShapeError, match=r"rotation: expected \(2, 3, 3\)"):
        rig.move(torch.zeros(2, 3, 3, dtype=D), torch.zeros(2, 3, dtype=D))
    with pytest.raises(ShapeError, match="delta: expected finite"):
        rig.move(torch.full((2, 3, 3), float("nan"), dtype=D))
    torch.testing.assert_close(rig.q, rig.q0, rtol=0, atol=0)  # nothing moved
    # None is no rotation, as for the plant
    delta = torch.full((2, 3, 3), 1e-3, dtype=D)
    other = PSMRig(gp)
    got = rig.move(delta, None)
    want = other.move(delta, torch.zeros_like(delta))
    for g, w in zip(got, want, strict=True):
        torch.testing.assert_close(g, w, rtol=0, atol=0)


def test_psm_rig_makes_no_tensor_on_the_default_device():
    """Every tensor follows the grasp points' device: the approach's ``down`` and the joints
    were made on the default device (CPU), which broke CUDA grasp points."""
    gp = _grasp_points()
    delta = torch.full((2, 3, 3), 1e-3, dtype=D)
    ref = PSMRig(gp)
    ref_move = ref.move(delta)
    psm = ref.psm
    with torch.device("meta"):  # a tensor made without device= would land here
        rig = PSMRig(gp, psm=psm)
        moved, turned = rig.move(delta)
        tips = rig.tip_poses()
    for t in (rig.base, rig.q, rig.q0, moved, turned, tips):
        assert t.device.type == "cpu"
    torch.testing.assert_close(moved, ref_move[0], rtol=0, atol=0)
    torch.testing.assert_close(turned, ref_move[1], rtol=0, atol=0)


def test_psm_rig_on_the_grasp_points_device(device):
    gp = _grasp_points()
    delta = torch.full((2, 3, 3), 1e-3, dtype=D)
    ref = PSMRig(gp)
    ref_move = ref.move(delta)
    rig = PSMRig(gp.to(device), psm=ref.psm)
    moved, turned = rig.move(delta.to(device))
    for t in (rig.base, rig.q, rig.q0, moved, turned, rig.tip_poses()):
        assert t.device.type == device.type
    torch.testing.assert_close(moved.cpu(), ref_move[0], rtol=0, atol=1e-12)
    torch.testing.assert_close(turned.cpu(), ref_move[1], rtol=0, atol=1e-12)


def test_reachable_targets_redraws_only_the_scene_the_plant_cannot_reach():
    # scene 1 cannot take a move longer than 2.5 cm (a small organ whose elements invert)
    scene = _FragileBatchWholeRetries(torch.tensor([math.inf, 0.025, math.inf], dtype=D))
    first, _ = make_targets(scene, seed=3)
    assert float(first[1].norm(dim=-1).max()) > 0.025  # the first draw fails for scene 1
    with pytest.raises(EquilibriumError, match="inverted"):
        reach_targets(scene, *make_targets(scene, seed=3))
    told = []
    targets = reachable_targets(scene, seed=3, on_redraw=lambda *a: told.append(a))
    assert told and all(b == 1 and most == 10 for b, _, most in told)  # each draw reported
    assert [k for _, k, _ in told] == list(range(1, len(told) + 1))
    torch.testing.assert_close(targets.delta[[0, 2]], first[[0, 2]], rtol=0, atol=0)
    assert float(targets.delta[1].norm(dim=-1).max()) <= 0.025  # a new, reachable draw
    torch.testing.assert_close(targets.nodes, targets.delta)  # (the stand-in's state)
    # a plant that can reach nothing: its error comes through after the redraws
    def never(delta, rotation):
        raise EquilibriumError("no equilibrium", scene=0)

    scene.move_grippers = never
    with pytest.raises(EquilibriumError, match="no equilibrium"):
        reachable_targets(scene, seed=3, redraws=2)


_LIMITS = torch.tensor([0.03, 0.021, 0.03, 0.018, 0.03, 0.024, 0.022, 0.03], dtype=D)


class _FragileBatchWholeRetries:
    """A stand-in plant, scene b unable to move a gripper further than ``limit[b]`` from rest
    (moves fail at different load steps; default: 8 scenes): it raises like
    :class:`~torch_dwtbem.sim.Scene` (the first failing scene of the step). No per-scene
    outcome: reachable_targets re-runs the whole batch per failure."""

    num_grippers = 3

    def __init__(self, limit=_LIMITS):
        self.limit = limit
        self.batch_size = len(limit)
        self.gripper_positions = self.rest_gripper_positions = torch.zeros(
            self.batch_size, 3, 3, dtype=D)
        self.batch_moves = 0
        self.reset()

    def reset(self):
        self.moved = torch.zeros(self.batch_size, 3, 3, dtype=D)

    @property
    def nodes(self):
        return self.moved.clone()

    def move_grippers(self, delta, rotation):
        self.batch_moves += 1
        new = self.moved + delta
        for b in range(self.batch_size):
            if float(new[b].norm(dim=-1).max()) > float(self.limit[b]):
                raise EquilibriumError(f"scene {b}: elements inverted", scene=b)
        self.moved = new


class _FragileBatch(_FragileBatchWholeRetries):
    """The same, with :meth:`~torch_dwtbem.sim.Scene.failing_increment`."""

    def failing_increment(self, b, delta, rotation, steps):
        for k in range(1, steps + 1):
            if float((self.moved[b] + delta * (k / steps)).norm(dim=-1).max()) > float(self.limit[b]):
                return k
        return None


def test_reachable_targets_resolves_only_the_redrawn_scenes():
    """Each unreachable draw re-ran the whole batch (64 kidney scenes: six failures, 245 s).
    With the plant's per-scene outcome the redraws follow the batch's own order (the first
    failure by load step, then scene), so the targets are those of the whole-batch retries,
    with two batch solves in all."""
    fast, slow = _FragileBatch(), _FragileBatchWholeRetries()
    first, _ = make_targets(fast, seed=5)
    failing = [b for b in range(8) if fast.failing_increment(b, first[b], None, 4) is not None]
    assert len(failing) >= 3  # (several scenes, failing at different load steps)
    got, ref = reachable_targets(fast, seed=5), reachable_targets(slow, seed=5)
    torch.testing.assert_close(got.delta, ref.delta, rtol=0, atol=0)
    assert all(fast.failing_increment(b, got.delta[b], None, 4) is None for b in range(8))
    kept = [b for b in range(8) if b not in failing]
    torch.testing.assert_close(got.delta[kept], first[kept], rtol=0, atol=0)
    assert slow.batch_moves > fast.batch_moves
    # a scene no draw can serve: its error names it, after `redraws` draws of its own
    fast.limit = fast.limit.clone()
    fast.limit[3] = 1e-4
    with pytest.raises(EquilibriumError, match=r"scene 3: the plant reaches none of its 2"):
        reachable_targets(fast, seed=5, redraws=2)


def test_unreachable_target_ends_bounded(kidney):
    """A target 4 cm closer to the camera (a bigger silhouette) cannot be reached by
    horizontal gripper motion: the loop must end held (stalled or timeout), finite and
    bounded, with the supervisor's reason."""
    scene = Scene(kidney, "linear", batch_size=2)
    feedback = Feedback(kidney, "contour", 2)
    reach = reach_targets(scene, *make_targets(scene, seed=0, min_move=0.005, max_move=0.01))
    lifted = reach.nodes + torch.tensor([0.0, 0.0, 0.04], dtype=D)
    targets = Targets(reach.delta, reach.rotation, lifted)
    servo = ShapeServo(levels=3, gain=1.0, tolerance=0.3, stall_window=4, max_iterations=30)
    log = run_episodes(servo, scene, feedback, targets, max_iterations=30)
    _check_log(log, 2)
    assert all(s in ("stalled", "timeout") for s in log.status), log.status
    assert all(r for r in log.reason)
    first = log.error[0]
    assert bool((log.error[-1] > 1.0).all())  # really unreachable
    assert bool((log.error.max(0).values < 2.0 * first).all()), log.error  # bounded
    drift = torch.stack(log.tips).sub(log.tips[0]).norm(dim=-1).max()
    assert float(drift) < 0.1  # the grippers did not run away (10 cm)


def test_unreachable_3d_curve_with_momentum_ends_bounded(kidney):
    """The benchmark's 3D-curve law (gain 3, momentum 0.5) on a target no three grippers can
    make (the target tissue rippled by 5 mm): held with a reason, bounded, no run-away (the
    heavy-ball term builds up repeated directions; the supervisor must still stop it)."""
    scene = Scene(kidney, "linear", batch_size=2)
    feedback = Feedback(kidney, "curve3d", 2)
    reach = reach_targets(scene, *make_targets(scene, seed=0, min_move=0.005, max_move=0.01))
    x = reach.nodes[..., 0]
    rippled = reach.nodes + torch.stack([torch.zeros_like(x), torch.zeros_like(x),
                                         0.005 * torch.sin(x / 0.004)], -1)
    targets = Targets(reach.delta, reach.rotation, rippled)
    servo = ShapeServo(levels=3, gain=3.0, momentum=0.5, max_step=0.01, tolerance=2e-4,
                       stall_window=4, max_iterations=30, adapt_gain=False, estimator=None)
    log = run_episodes(servo, scene, feedback, targets, max_iterations=30)
    _check_log(log, 2)
    assert all(s in ("stalled", "timeout") for s in log.status), log.status
    assert all(r for r in log.reason)
    first = log.error[0]
    assert bool((log.error[-1] > 2e-3).all())  # really unreachable (surface RMS > 2 mm)
    # bounded: the surface (which the servo does not see, it fits the rippled curve) swings
    # on the way (to ~2.1x the first error here; the plain law ~1.6x), and ends within 1.5x
    assert bool((log.error.max(0).values < 3.0 * first).all()), log.error
    assert bool((log.error[-1] < 1.5 * first).all()), log.error
    drift = torch.stack(log.tips).sub(log.tips[0]).norm(dim=-1).max()
    assert float(drift) < 0.05, float(drift)  # the grippers did not run away (5 cm)


class _HugeMove(torch.nn.Module):
    """A controller commanding a move no tissue can follow for scene 0 (3D, metres)."""

    def forward(self, current, target, gripper_points):
        cmd = torch.zeros(gripper_points.shape[0], gripper_points.shape[1], 3, dtype=D)
        cmd[0, 0] = torch.tensor([0.3, 0.0, 0.3], dtype=D)
        cmd[1, 0] = torch.tensor([0.002, 0.0, 0.0], dtype=D)
        return cmd, None


def test_a_plant_failure_stops_that_scene_only(kidney):
    scene = Scene(kidney, "neo_hookean", batch_size=2, max_load_steps=1, max_iterations=4)
    feedback = Feedback(kidney, "surface", 2)
    targets = reach_targets(Scene(kidney, "linear", batch_size=2),
                            *make_targets(Scene(kidney, "linear", batch_size=2), seed=0))
    log = run_episodes(_HugeMove(), scene, feedback, targets, max_iterations=2,
                       stop_when_held=False)
    assert log.status[0] == "plant_failed" and "equilibrium" in log.reason[0]
    assert log.status[1] != "plant_failed"
    # scene 0 stayed where it was, scene 1 moved by 2 mm per step
    torch.testing.assert_close(log.tips[-1][0], log.tips[0][0])
    moved = (log.tips[-1][1] - log.tips[0][1])[0]
    torch.testing.assert_close(moved, torch.tensor([0.004, 0.0, 0.0], dtype=D), rtol=0,
                               atol=1e-12)


class _Scripted(torch.nn.Module):
    """Zero commands with a scripted status per step and scene (statuses[k][b])."""

    def __init__(self, statuses):
        super().__init__()
        self.statuses, self.k = statuses, 0

    def forward(self, current, target, gripper_points):
        from types import SimpleNamespace

        B, G = gripper_points.shape[:2]
        status = self.statuses[min(self.k, len(self.statuses) - 1)]
        self.k += 1
        info = SimpleNamespace(status=status, reason=("",) * B)
        return torch.zeros(B, G, 3, dtype=D), info


def test_iterations_count_to_the_final_hold(kidney):
    """A scene that holds, resumes and holds again counts to its last hold (it counted to
    the first: with noise, a converged scene's observed error can rise above the tolerance
    again and the servo resumes); a scene that ends running counts every iteration."""
    scene = Scene(kidney, "linear", batch_size=3)
    feedback = Feedback(kidney, "surface", 3)
    targets = reach_targets(scene, *make_targets(scene, seed=0))
    script = [("converged", "running", "running"), ("running", "stalled", "running"),
              ("running", "stalled", "running"), ("converged", "stalled", "running"),
              ("converged", "stalled", "converged")]
    log = run_episodes(_Scripted(script), scene, feedback, targets, max_iterations=5)
    assert log.iterations.tolist() == [4, 2, 5]
    assert log.status == ("converged", "stalled", "converged")


def test_a_scene_still_moving_at_the_limit_ends_timed_out(kidney):
    """With the servo's limit equal to the loop's, its timeout came one call too late:
    records ended 'running' with an empty reason."""
    scene = Scene(kidney, "linear", batch_size=2)
    feedback = Feedback(kidney, "surface", 2)
    targets = reach_targets(scene, *make_targets(scene, seed=0))
    log = run_episodes(_Scripted([("converged", "running")]), scene, feedback, targets,
                       max_iterations=3)
    assert log.status == ("converged", "timeout")
    assert log.reason == ("", "3 iterations reached (the episode's limit)")
    # stopped early (every scene held): nothing timed out
    log = run_episodes(_Scripted([("converged", "stalled")]), scene, feedback, targets,
                       max_iterations=3, stop_when_held=True)
    assert log.status == ("converged", "stalled")


def test_rotated_targets_do_not_depend_on_where_the_scene_is(kidney):
    """The rotation was about the grippers' current centroid while reach_targets applies the
    motions from rest: on a scene not at rest the same seed gave targets 13.8 mm off."""
    scene = Scene(kidney, "linear", batch_size=2)
    fresh = make_targets(scene, seed=3, rotation_deg=30.0)
    scene.move_grippers(torch.full((2, scene.num_grippers, 3), 5e-3, dtype=D))
    moved = make_targets(scene, seed=3, rotation_deg=30.0)
    for a, b in zip(fresh, moved, strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
