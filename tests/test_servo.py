"""Tests of torch_dwtbem.servo.ShapeServo on synthetic shapes (no plant) and one closed loop.

References: rigid motions and linear fields (A reproduces them exactly, method.md section 5),
the closed-form rotation of a rigidly rotated outline, per-scene runs for the batch, and the
supervisor's rules of method.md section 6 replayed on hand-made error sequences.
"""

from __future__ import annotations

import math

import pytest
import torch

from torch_dwtbem._checks import ShapeError
from torch_dwtbem.servo import ServoCommand, ServoInfo, ShapeServo, correspond
from torch_dwtbem.signals import ShapeSignal

D = torch.float64
CENTRE = (400.0, 300.0)
# interior gripper points of the ellipse below (px)
GRIPPERS = ((400.0, 300.0), (460.0, 320.0), (340.0, 270.0))


pytestmark = pytest.mark.usefixtures("one_thread")


def ellipse(n: int = 512, *, a: float = 150.0, b: float = 100.0, angle: float = 0.0,
            shift=(0.0, 0.0), scale: float = 1.0, bump: float = 0.0, dtype=D) -> torch.Tensor:
    """(1, n, 2) outline in px about CENTRE: rotated by ``angle`` [rad] about the centre,
    scaled, translated, optionally with a 3-lobe bump (a non-rigid deformation)."""
    th = torch.arange(n, dtype=D) * (2 * math.pi / n)
    r = 1 + bump * torch.cos(3 * th)
    p = torch.stack([a * r * th.cos(), b * r * th.sin()], -1)
    c, s = math.cos(angle), math.sin(angle)
    R = torch.tensor([[c, -s], [s, c]], dtype=D)
    out = scale * p @ R.T + torch.tensor(CENTRE, dtype=D) + torch.tensor(shift, dtype=D)
    return out[None].to(dtype)


def contour(n_samples: int = 256, **kw) -> ShapeSignal:
    return ShapeSignal.contour(ellipse(**kw), n_samples)


def grippers(B: int = 1, dtype=D) -> torch.Tensor:
    return torch.tensor(GRIPPERS, dtype=dtype)[None].expand(B, -1, -1).clone()


def cat(*signals: ShapeSignal) -> ShapeSignal:
    return ShapeSignal(torch.cat([s.values for s in signals]), torch.cat([s.mask for s in signals]),
                       torch.cat([s.completeness for s in signals]), signals[0].kind)


# ----------------------------------------------------------------------------- the model
def test_translation_is_reproduced():
    servo = ShapeServo(levels=3, gain=2.0)
    cmd, info = servo(contour(), contour(shift=(5.0, -3.0)), grippers())
    assert isinstance(cmd, ServoCommand) and isinstance(info, ServoInfo)
    want = torch.tensor([5.0, -3.0], dtype=D).expand(1, 3, 2)
    torch.testing.assert_close(info.predicted, want, rtol=1e-6, atol=1e-6 * 5)
    torch.testing.assert_close(cmd.linear, 2.0 * info.predicted)
    assert info.status == ("running",) and info.reason == ("",)
    assert info.error_unit == "px"
    assert float(info.error[0]) == pytest.approx(math.hypot(5, 3), rel=1e-6)
    torch.testing.assert_close(info.completeness, torch.ones(1, dtype=D))


@pytest.mark.parametrize("level", [3, 2])
def test_uniform_scaling_gives_the_linear_field(level):
    s = 1.02
    servo = ShapeServo(levels=3, level=level, coarse_to_fine=False)
    _, info = servo(contour(), contour(scale=s), grippers())
    want = (s - 1) * (grippers() - torch.tensor(CENTRE, dtype=D))  # u = (s - 1)(x - c)
    err = (info.predicted - want).norm(dim=-1)
    # relative to the boundary motion (s - 1) * a = 3 px: a few percent at most
    assert float(err.max()) < 0.03 * (s - 1) * 150
    assert float(info.predicted[0, 0].norm()) < 1e-6  # the centre stays


def test_rotation_is_reproduced_by_the_field():
    """A rigid rotation of the outline moves interior points rigidly (A is exact for it)."""
    theta = math.radians(10)
    servo = ShapeServo(levels=3)
    _, info = servo(contour(), contour(angle=theta), grippers())
    c, s = math.cos(theta), math.sin(theta)
    R = torch.tensor([[c, -s], [s, c]], dtype=D)
    rel = grippers() - torch.tensor(CENTRE, dtype=D)
    want = rel @ R.T - rel
    # the nodes are Haar block means: a rotated outline's block means rotate too (exact)
    torch.testing.assert_close(info.predicted, want, rtol=0, atol=1e-3 * 150 * theta)


def test_gain_and_saturation():
    servo = ShapeServo(levels=3, gain=3.0, max_step=4.0)
    tgt = contour(bump=0.04, shift=(2.0, 1.0))
    cmd, info = servo(contour(), tgt, grippers())
    raw = 3.0 * info.predicted
    norm = raw.norm(dim=-1)
    assert bool((norm > 4.0).any()) and bool((norm < 4.0).any())  # both cases exercised
    got = cmd.linear.norm(dim=-1)
    assert float(got.max()) <= 4.0 * (1 + 1e-12)
    torch.testing.assert_close(got, norm.clamp(max=4.0))
    # saturation keeps each gripper's direction
    cos = (cmd.linear * raw).sum(-1) / (got * norm)
    torch.testing.assert_close(cos, torch.ones_like(cos))


def test_momentum_adds_the_previous_command():
    # the same observation twice: the second command is sat(K A du + beta * the first)
    kw = dict(levels=3, gain=2.0, max_step=4.0, adapt_gain=False, estimator=None)
    tgt = contour(bump=0.04, shift=(2.0, 1.0))
    plain, heavy = ShapeServo(**kw), ShapeServo(momentum=0.5, **kw)
    first, _ = heavy(contour(), tgt, grippers())
    torch.testing.assert_close(first.linear, plain(contour(), tgt, grippers())[0].linear)
    again, info = heavy(contour(), tgt, grippers())
    raw = 2.0 * info.predicted + 0.5 * first.linear
    norm = raw.norm(dim=-1, keepdim=True)
    assert bool((norm > 4.0).any()) and bool((norm < 4.0).any())  # both cases exercised
    torch.testing.assert_close(again.linear, raw * (4.0 / norm).clamp(max=1.0))
    # a new episode forgets it
    heavy.reset()
    torch.testing.assert_close(heavy(contour(), tgt, grippers())[0].linear, first.linear)


def test_momentum_restarts_from_a_held_scene():
    # moving, then held (converged: zero command), then moving again: the third command is
    # the plain law's (the held step sent nothing, so nothing carries over)
    kw = dict(levels=3, gain=2.0, tolerance=1e-6, adapt_gain=False, estimator=None)
    tgt = contour(bump=0.04)
    plain, heavy = ShapeServo(**kw), ShapeServo(momentum=0.5, **kw)
    for obs in (contour(), tgt):
        plain(obs, tgt, grippers())
        cmd, info = heavy(obs, tgt, grippers())
    assert info.status[0] == "converged" and float(cmd.linear.abs().max()) == 0.0
    again = heavy(contour(), tgt, grippers())[0].linear
    assert float(again.abs().max()) > 0.1  # it moves again
    torch.testing.assert_close(again, plain(contour(), tgt, grippers())[0].linear)


def test_momentum_restarts_where_the_error_rose():
    # closer, then further from the target: the step after the rise is the plain law's
    # (whose own step is halved by the damping), the step after the fall is not
    kw = dict(levels=3, gain=2.0, adapt_gain=False, estimator=None)
    tgt = contour(bump=0.04)
    plain, heavy = ShapeServo(**kw), ShapeServo(momentum=0.5, **kw)
    cmds = []
    for bump in (0.0, 0.02, -0.02):
        p, _ = plain(contour(bump=bump), tgt, grippers())
        h, info = heavy(contour(bump=bump), tgt, grippers())
        cmds.append((p.linear, h.linear, float(info.error[0])))
    (_, _, e0), (p1, h1, e1), (p2, h2, e2) = cmds
    assert e1 < e0 < e2  # fell, then rose
    assert float((h1 - p1).norm()) > 0.1 * float(p1.norm())  # the term acts after a fall
    torch.testing.assert_close(h2, p2)  # and is dropped after a rise


def test_shapes_and_batch_equals_loop():
    tgts = [contour(shift=(5.0, -3.0)), contour(bump=0.05), contour(angle=0.1, scale=1.01)]
    cur = cat(contour(), contour(), contour(bump=0.02))
    tgt = cat(*tgts)
    for B in (1, 3):
        cmd, info = ShapeServo(levels=3, gain=2.0, rotation_gain=0.5)(
            ShapeSignal(cur.values[:B], cur.mask[:B], cur.completeness[:B], "contour"),
            ShapeSignal(tgt.values[:B], tgt.mask[:B], tgt.completeness[:B], "contour"),
            grippers(B))
        assert cmd.linear.shape == (B, 3, 2)
        assert cmd.angular.shape == (B, 3) and cmd.approach.shape == (B, 3)
        assert info.predicted.shape == (B, 3, 2)
        for name in ("error", "wavelet_error", "completeness", "nu", "level",
                     "jacobian_condition"):
            assert getattr(info, name).shape == (B,), name
        assert len(info.status) == B and len(info.reason) == B
    cmd, info = ShapeServo(levels=3, gain=2.0, rotation_gain=0.5)(cur, tgt, grippers(3))
    for b in range(3):
        c1, i1 = ShapeServo(levels=3, gain=2.0, rotation_gain=0.5)(
            ShapeSignal(cur.values[b:b + 1], cur.mask[b:b + 1], cur.completeness[b:b + 1],
                        "contour"), tgts[b], grippers(1))
        torch.testing.assert_close(cmd.linear[b:b + 1], c1.linear, rtol=1e-9, atol=1e-9)
        torch.testing.assert_close(cmd.angular[b:b + 1], c1.angular, rtol=1e-9, atol=1e-9)
        torch.testing.assert_close(info.error[b:b + 1], i1.error, rtol=1e-9, atol=1e-9)
        assert info.status[b] == i1.status[0]


def test_target_batch_one_broadcasts():
    cur = cat(contour(), contour(bump=0.03))
    tgt = contour(shift=(4.0, 1.0))
    cmd, _ = ShapeServo(levels=3)(cur, tgt, grippers(2))
    ref, _ = ShapeServo(levels=3)(cur, cat(tgt, tgt), grippers(2))
    torch.testing.assert_close(cmd.linear, ref.linear)


def test_current_on_the_device_target_and_points_anywhere(device):
    """The command follows ``current``'s device; a target or gripper points elsewhere (a
    CPU target with a cuda observation) are moved, not mixed (a same-dtype CPU target was
    kept as it was and raised in the alignment). Three steps with the online estimator."""
    tgt = contour(bump=0.03, shift=(3.0, 2.0))
    ref_servo, servo = ShapeServo(levels=3), ShapeServo(levels=3)
    pts = grippers()
    for k in range(3):
        cur = contour(bump=0.01 * k)
        ref, ref_info = ref_servo(cur, tgt, pts)
        cmd, info = servo(cur.to(device=device), tgt, pts)
        assert cmd.linear.device.type == device.type
        # (cuda: other reduction orders; the golden search may end a bracket apart)
        torch.testing.assert_close(cmd.linear.cpu(), ref.linear, rtol=1e-6, atol=1e-6)
        torch.testing.assert_close(info.nu.cpu(), ref_info.nu, rtol=0, atol=1e-4)


def test_float32_matches_float64():
    tgt = contour(bump=0.03, shift=(3.0, 2.0))
    c64, _ = ShapeServo(levels=3)(contour(), tgt, grippers())
    c32, i32 = ShapeServo(levels=3)(contour(dtype=torch.float32),
                                    ShapeSignal.contour(ellipse(bump=0.03, shift=(3.0, 2.0),
                                                                dtype=torch.float32), 256),
                                    grippers(dtype=torch.float32))
    assert c32.linear.dtype == torch.float32
    torch.testing.assert_close(c32.linear.double(), c64.linear, rtol=1e-3, atol=1e-3)


def test_correspond_recovers_the_start_point():
    tgt = contour(bump=0.03)
    rolled = ShapeSignal(torch.roll(tgt.values, 37, -1), tgt.mask, tgt.completeness, "contour")
    _, info = ShapeServo(levels=3)(rolled, tgt, grippers())
    assert float(info.error[0]) < 1e-6
    back = correspond(rolled, tgt)
    torch.testing.assert_close(back.values, tgt.values, rtol=0, atol=1e-6)


def test_correspond_takes_a_target_on_another_device():
    """The target's mask followed the target's device into the correlation: a CPU target
    with an observation on another device (meta here, CUDA in use) failed."""
    tgt = contour(bump=0.03)
    mask = torch.ones_like(tgt.mask)
    mask[:, :20] = False
    tgt = ShapeSignal(tgt.values, mask, mask.to(D).mean(1), "contour")
    rolled = ShapeSignal(torch.roll(tgt.values, 37, -1), torch.ones_like(mask),
                         torch.ones(1, dtype=D), "contour")
    out = correspond(rolled.to(device="meta"), tgt)
    assert out.values.device.type == "meta" and out.mask.device.type == "meta"


def test_correspond_checks_its_inputs():
    """correspond checked nothing: a curve target came back as the contour unchanged, a
    tensor target or a float shift raised AttributeErrors, a NaN shift gave NaN values."""
    cur, tgt = contour(), contour(bump=0.03)
    curve = ShapeSignal.curve(cur.values.mT, cur.values.shape[-1])
    for call, message in [
        (lambda: correspond(cur, curve), r"target: expected the modality of current"),
        (lambda: correspond(cur, tgt.values), r"target: expected a ShapeSignal, got Tensor"),
        (lambda: correspond(cur, ShapeSignal.contour(tgt.values.mT, 64)),
         r"target.values: expected the shape of current.values"),
        (lambda: correspond(cur, tgt, shift=1.0), r"shift: expected a real tensor"),
        (lambda: correspond(cur, tgt, shift=torch.zeros(2, dtype=D)), r"shift: expected \(B,\)"),
        (lambda: correspond(cur, tgt, shift=torch.tensor([float("nan")], dtype=D)),
         r"shift: expected finite values"),
    ]:
        with pytest.raises(ShapeError, match=message):
            call()


def test_servo_constructor_refuses_wrong_types():
    """estimator="yes", level="1" and bem="x" failed with AttributeError / TypeError."""
    for kw, message in [(dict(estimator="yes"), "estimator: expected a PoissonEstimator"),
                        (dict(level="1"), "level: expected an int, got '1'"),
                        (dict(min_level=1.0), "min_level: expected an int, got 1.0"),
                        (dict(levels=True), "levels: expected an int >= 1, got True"),
                        (dict(bem="x"), "bem: expected a torch_dwtbem.BEM")]:
        with pytest.raises(ShapeError, match=message):
            ShapeServo(**kw)


# ----------------------------------------------------------------------------- rotation
def test_rotation_from_the_alignment():
    theta = math.radians(10)
    servo = ShapeServo(levels=3, rotation_gain=0.5)
    cmd, info = servo(contour(), contour(angle=theta), grippers())
    assert float(info.alignment.angle[0]) == pytest.approx(theta, abs=math.radians(0.05))
    torch.testing.assert_close(cmd.angular, 0.5 * info.alignment.angle[:, None].expand(1, 3))
    # no rotation gain: no rotation command
    cmd0, _ = ShapeServo(levels=3)(contour(), contour(angle=theta), grippers())
    torch.testing.assert_close(cmd0.angular, torch.zeros(1, 3, dtype=D))


def test_rotation_from_the_bem_field():
    theta = math.radians(10)
    servo = ShapeServo(levels=3, rotation_gain=0.5, rotation_source="bem")
    cmd, _ = servo(contour(), contour(angle=theta), grippers())
    # du = (R - I) x is a linear field: its half-curl is sin(theta) everywhere inside
    want = torch.full((1, 3), 0.5 * math.sin(theta), dtype=D)
    torch.testing.assert_close(cmd.angular.detach(), want, rtol=5e-3, atol=0)
    # a translation has no local rotation
    cmd_t, _ = servo(contour(), contour(shift=(5.0, -3.0)), grippers())
    assert float(cmd_t.angular.detach().abs().max()) < 1e-6


def test_bem_rotation_per_scene_nu_and_mixed_levels():
    # one nu per scene (as with the estimator) and scenes at different levels: each scene's
    # local rotation is computed with its own nu and level, as if it ran alone
    theta = math.radians(10)
    cur = cat(contour(), contour(bump=0.02), contour())
    tgt = cat(contour(angle=theta), contour(angle=-theta, bump=0.02), contour(angle=2 * theta))
    nus = torch.tensor([0.1, 0.3, 0.45], dtype=D)
    servo = ShapeServo(levels=3, rotation_gain=1.0, rotation_source="bem", nu=nus,
                       adapt_gain=False, estimator=None)
    servo(cur, tgt, grippers(3))  # sets up the per-scene levels
    servo._level = torch.tensor([3, 2, 3])
    cmd, info = servo(cur, tgt, grippers(3))
    assert info.level.tolist() == [3, 2, 3]
    for b in range(3):
        alone = ShapeServo(levels=3, level=int(info.level[b]), coarse_to_fine=False,
                           rotation_gain=1.0, rotation_source="bem", nu=float(nus[b]),
                           adapt_gain=False, estimator=None)
        one = lambda s, b=b: ShapeSignal(s.values[b:b + 1], s.mask[b:b + 1],  # noqa: E731
                                         s.completeness[b:b + 1], s.kind)
        cmd_b, _ = alone(one(cur), one(tgt), grippers(1))
        torch.testing.assert_close(cmd.angular[b:b + 1].detach(), cmd_b.angular.detach(),
                                   rtol=1e-9, atol=1e-12)
    assert float(cmd.angular[0].mean()) > 0 > float(cmd.angular[1].mean())


def test_per_scene_nu_and_mixed_levels_without_estimator():
    """The fixed law (no estimator: the one-nu BEM path where it fits) with one nu per scene
    and scenes at different levels: each scene's command is the one it gets alone."""
    cur = cat(contour(), contour(bump=0.02), contour())
    tgt = cat(contour(shift=(4.0, 2.0)), contour(bump=0.05), contour(scale=1.02))
    nus = torch.tensor([0.1, 0.3, 0.45], dtype=D)
    servo = ShapeServo(levels=3, nu=nus, adapt_gain=False, estimator=None)
    servo(cur, tgt, grippers(3))
    servo._level = torch.tensor([3, 2, 3])
    cmd, info = servo(cur, tgt, grippers(3))
    assert info.level.tolist() == [3, 2, 3]
    for b in range(3):
        alone = ShapeServo(levels=3, level=int(info.level[b]), coarse_to_fine=False,
                           nu=float(nus[b]), adapt_gain=False, estimator=None)
        one = lambda s, b=b: ShapeSignal(s.values[b:b + 1], s.mask[b:b + 1],  # noqa: E731
                                         s.completeness[b:b + 1], s.kind)
        cmd_b, _ = alone(one(cur), one(tgt), grippers(1))
        torch.testing.assert_close(cmd.linear[b:b + 1], cmd_b.linear, rtol=1e-9, atol=1e-12)


def test_fixed_law_groups_take_the_one_nu_path(monkeypatch):
    """Without an estimator, a group of scenes at their own level (per-scene nu) gets A from
    ``BEM.jacobian`` with its scenes' nu, not from the nu-free parts."""
    cur = cat(contour(), contour(bump=0.02), contour())
    tgt = cat(contour(shift=(4.0, 2.0)), contour(bump=0.05), contour(scale=1.02))
    servo = ShapeServo(levels=3, nu=torch.tensor([0.1, 0.3, 0.45], dtype=D), adapt_gain=False,
                       estimator=None)
    servo(cur, tgt, grippers(3))
    servo._level = torch.tensor([3, 2, 3])

    def refuse(*a, **k):
        raise AssertionError("precompute called on the fixed-law path")

    monkeypatch.setattr(servo.bem, "precompute", refuse)
    _, info = servo(cur, tgt, grippers(3))
    assert info.level.tolist() == [3, 2, 3]


def test_estimator_batch_equals_scenes_alone_across_level_groups():
    """With the estimator, scenes at different levels (coarse-to-fine groups) keep feeding
    their own windows: nu, gain and command of each scene equal those of the scene run
    alone, also through the step where one scene changes level."""
    B, steps = 3, 6
    nus = torch.tensor([0.2, 0.35, 0.45], dtype=D)

    def frame(k):
        # non-rigid, non-linear motions (a translation or a uniform scaling is reproduced by
        # A(nu) for every nu: nu would be arbitrary)
        cur = cat(contour(bump=0.008 * k, shift=(0.8 * k, 0.3 * k)),
                  contour(bump=0.01 * k, shift=(0.0, 0.5 * k)),
                  contour(bump=-0.006 * k, scale=1 + 0.004 * k))
        pts = grippers(B) + torch.tensor([[0.7, 0.2], [0.3, -0.4], [-0.2, 0.5]], dtype=D) * k
        return cur, pts

    tgt = cat(contour(shift=(8.0, 3.0)), contour(bump=0.06), contour(scale=1.05))
    levels = {2: [3, 2, 3]}  # step -> forced levels (scene 1 refines at step 2)

    def run(scenes):
        servo = ShapeServo(levels=3, nu=nus[scenes].clone(), max_step=60.0)
        one = lambda s: ShapeSignal(s.values[scenes], s.mask[scenes],  # noqa: E731
                                    s.completeness[scenes], s.kind)
        out = []
        for k in range(steps):
            if k in levels:
                servo._level = torch.tensor([levels[k][b] for b in scenes])
            cur, pts = frame(k)
            cmd, info = servo(one(cur), one(tgt), pts[scenes])
            out.append((cmd.linear, info.nu, servo._gain(len(scenes), cmd.linear)))
        return out, servo

    batch, servo = run([0, 1, 2])
    # every control step after the split still feeds both groups (one history entry each)
    assert len(servo.estimator.history) == steps - 1
    assert all(bool(h["used"][1]) and bool(h["used"][0]) for h in servo.estimator.history[2:])
    for b in range(B):
        alone, _ = run([b])
        for (lin, nu, gain), (lin_b, nu_b, gain_b) in zip(batch, alone, strict=True):
            torch.testing.assert_close(nu[b:b + 1], nu_b, rtol=1e-9, atol=1e-12)
            torch.testing.assert_close(gain[b:b + 1], gain_b, rtol=1e-9, atol=1e-12)
            torch.testing.assert_close(lin[b:b + 1], lin_b, rtol=1e-8, atol=1e-9)


def test_scale_drives_the_approach():
    cmd, info = ShapeServo(levels=3, scale_gain=2.0)(contour(), contour(scale=1.05), grippers())
    assert float(info.alignment.scale[0]) == pytest.approx(1.05, rel=1e-3)
    torch.testing.assert_close(cmd.approach, torch.full((1, 3), -2.0 * 0.05, dtype=D),
                               rtol=2e-3, atol=0)


# ----------------------------------------------------------------------------- supervisor
def test_converged_holds_still():
    cur = contour(bump=0.03)
    cmd, info = ShapeServo(levels=3, tolerance=1e-6, rotation_gain=1.0, scale_gain=1.0)(
        cur, cur, grippers())
    assert info.status == ("converged",)
    assert "tolerance" in info.reason[0]
    for t in (cmd.linear, cmd.angular, cmd.approach):
        assert bool((t == 0).all())


def test_occluded_holds_still():
    mask = torch.zeros(1, 512, dtype=torch.bool)
    mask[:, :80] = True  # ~15 % of the outline seen
    cur = ShapeSignal.contour(ellipse(), 256, mask)
    servo = ShapeServo(levels=3, min_completeness=0.3, rotation_gain=1.0)
    cmd, info = servo(cur, contour(shift=(5.0, 0.0)), grippers())
    assert info.status == ("occluded",)
    assert "completeness" in info.reason[0]
    assert float(info.completeness[0]) < 0.3
    assert bool((cmd.linear == 0).all()) and bool((cmd.angular == 0).all())


def test_partly_occluded_still_moves():
    mask = torch.ones(1, 512, dtype=torch.bool)
    mask[:, :150] = False  # ~30 % hidden
    cur = ShapeSignal.contour(ellipse(), 256, mask)
    cmd, info = ShapeServo(levels=3, min_completeness=0.3)(cur, contour(shift=(5.0, -3.0)),
                                                          grippers())
    assert info.status == ("running",)
    assert float(info.completeness[0]) == pytest.approx(float(cur.completeness[0]), abs=0.02)
    # hidden du interpolated across the gap: a translation stays a translation
    want = torch.tensor([5.0, -3.0], dtype=D).expand(1, 3, 2)
    torch.testing.assert_close(info.predicted, want, rtol=0, atol=0.05)


def test_timeout():
    servo = ShapeServo(levels=3, max_iterations=3, coarse_to_fine=False)
    cur, tgt = contour(), contour(bump=0.05)
    statuses = []
    for _ in range(5):
        cmd, info = servo(cur, tgt, grippers())
        statuses.append(info.status[0])
    # max_iterations commands are issued, then the supervisor holds
    assert statuses[:3] == ["running", "running", "running"]
    assert statuses[3:] == ["timeout", "timeout"]
    assert "iterations" in info.reason[0]
    assert bool((cmd.linear == 0).all())
    assert info.iteration == 5
    servo.reset()
    assert servo(cur, tgt, grippers())[1].status == ("running",)


def test_stall_refines_then_stops():
    servo = ShapeServo(levels=3, min_level=2, stall_window=2)
    cur, tgt = contour(), contour(bump=0.05)  # nothing moves: the error never falls
    seen = []
    for _ in range(6):
        cmd, info = servo(cur, tgt, grippers())
        seen.append((info.status[0], bool((cmd.linear != 0).any())))
        if info.status[0] == "refining":
            assert "refining to Q=2" in info.reason[0]
        if info.status[0] == "stalled":
            assert "fell less than" in info.reason[0]
    assert [s for s, _ in seen] == ["running", "running", "refining", "running", "stalled",
                                    "stalled"]
    assert [m for _, m in seen] == [True, True, True, True, False, False]
    assert int(info.level[0]) == 2


def _statuses(servo: ShapeServo, errors) -> tuple[list[str], str]:
    """The supervisor's statuses of one scene for a hand-made error sequence, and its last
    reason."""
    servo.reset()
    servo._since_refine = torch.zeros(1, dtype=torch.long)
    servo._level = torch.full((1,), servo.min_level)
    out = []
    for e in errors:
        status, reason = servo._supervise(torch.tensor([e], dtype=D), torch.ones(1, dtype=D))
        servo.iteration += 1
        out.append(status[0])
    return out, reason[0]


def test_holds_last_within_the_margin():
    """Noise moves a held scene's observed error: deciding every step afresh (the default),
    a converged scene resumes as soon as noise lifts it above the tolerance, and a stalled
    one as soon as noise makes it fall. With ``hold_margin`` holds last within it."""
    kw = dict(levels=3, tolerance=1.0, coarse_to_fine=False, hold_margin=0.25)
    converged = [2.0, 0.9, 1.1, 1.2, 1.3]  # 1.3 is beyond 1.25 x the tolerance
    got, why = _statuses(ShapeServo(stall_window=10, **kw), converged[:4])
    assert got == ["running", "converged", "converged", "converged"]
    assert "hold margin" in why
    got, _ = _statuses(ShapeServo(stall_window=10, **kw), converged)
    assert got[-1] == "running"
    got, _ = _statuses(ShapeServo(stall_window=10, **{**kw, "hold_margin": None}), converged)
    assert got == ["running", "converged", "running", "running", "running"]
    stalled = [3.0, 3.0, 3.0, 2.85, 2.9]  # a noisy 5 % fall after the stall
    got, why = _statuses(ShapeServo(stall_window=2, **kw), stalled)
    assert got == ["running", "running", "stalled", "stalled", "stalled"]
    assert "hold margin" in why
    got, _ = _statuses(ShapeServo(stall_window=2, **{**kw, "hold_margin": None}), stalled)
    assert got == ["running", "running", "stalled", "running", "running"]
    # a falling error beyond 1.25 x the stalled error releases the hold
    got, _ = _statuses(ShapeServo(stall_window=2, **kw), [3.0, 3.0, 3.0, 5.0, 5.0, 4.0])
    assert got == ["running", "running", "stalled", "stalled", "stalled", "running"]
    for bad in (-0.1, float("nan"), "x"):
        with pytest.raises((ShapeError, ValueError, TypeError), match="hold_margin"):
            ShapeServo(hold_margin=bad)
    assert ShapeServo().hold_margin is None  # (the default: the benchmark's rows)


def test_falling_error_keeps_running():
    servo = ShapeServo(levels=3, stall_window=2)
    for k in range(6):  # the target gets closer every call: 5 % per step
        _, info = servo(contour(), contour(shift=(5.0 * 0.9**k, 0.0)), grippers())
        assert info.status == ("running",), (k, info.status)


def test_per_scene_supervision():
    cur = cat(contour(), contour(bump=0.03))
    tgt = cat(contour(), contour(shift=(4.0, 0.0)))
    cmd, info = ShapeServo(levels=3, tolerance=1e-6)(cur, tgt, grippers(2))
    assert info.status == ("converged", "running")
    assert bool((cmd.linear[0] == 0).all()) and bool((cmd.linear[1] != 0).any())


def test_info_level_is_the_level_used_on_the_refining_call():
    """info.level documents "reconstruction level Q used": on the call that refines, the
    prediction still comes from the coarse level, so info.level must say so (it reports
    the next level instead: servo.py sets it after _supervise)."""
    cur, tgt = contour(), contour(bump=0.05)
    at = {q: ShapeServo(levels=3, level=q, coarse_to_fine=False)(cur, tgt, grippers())[1]
          for q in (2, 3)}
    assert float((at[3].predicted - at[2].predicted).abs().max()) > 1e-3  # levels differ
    servo = ShapeServo(levels=3, min_level=2, stall_window=2)
    for _ in range(4):
        _, info = servo(cur, tgt, grippers())
        q = int(info.level[0])
        torch.testing.assert_close(info.predicted, at[q].predicted, msg=info.status[0])


# ----------------------------------------------------------------------------- bad input
def test_degenerate_inputs_never_nan():
    # a gripper on the outline, one outside: finite or an explicit hold
    points = torch.tensor([[[550.0, 300.0], [800.0, 300.0], [400.0, 300.0]]], dtype=D)
    for src in ("alignment", "bem"):
        cmd, info = ShapeServo(levels=3, rotation_gain=1.0, rotation_source=src)(
            contour(), contour(shift=(3.0, 1.0)), points)
        for t in (cmd.linear, cmd.angular, cmd.approach):
            assert bool(torch.isfinite(t).all()), (src, info.status, info.reason)
    # the 2D degenerate scale (a unit-size outline): a clear error, never NaN
    small = ShapeSignal.contour((ellipse() - torch.tensor(CENTRE, dtype=D)) / 100.0, 256)
    small_t = ShapeSignal.contour((ellipse(shift=(1.0, 0.0)) - torch.tensor(CENTRE, dtype=D))
                                  / 100.0, 256)
    try:
        cmd, info = ShapeServo(levels=3)(small, small_t, torch.zeros(1, 1, 2, dtype=D))
    except ValueError as exc:
        assert "degenerate" in str(exc)
    else:
        assert bool(torch.isfinite(cmd.linear).all())


def test_mismatched_modalities():
    curve = ShapeSignal.curve(ellipse()[:, :300], 256)
    with pytest.raises(ShapeError, match="modality"):
        ShapeServo(levels=3)(contour(), curve, grippers())
    with pytest.raises(ShapeError, match="modality"):
        ShapeServo(levels=3)(curve, contour(), grippers())
    curve3 = ShapeSignal.curve(torch.cat([ellipse()[:, :300], torch.zeros(1, 300, 1, dtype=D)],
                                         -1), 256)
    with pytest.raises(ShapeError):
        ShapeServo(levels=3)(curve, curve3, grippers())
    with pytest.raises(ShapeError):
        ShapeServo(levels=3)(contour(), contour(n_samples=128), grippers())
    with pytest.raises(ShapeError, match="ShapeSignal"):
        ShapeServo(levels=3)(contour().values, contour(), grippers())


def test_bad_gripper_points():
    servo = ShapeServo(levels=3)
    cur, tgt = contour(), contour(shift=(1.0, 0.0))
    with pytest.raises(ShapeError, match="gripper_points"):
        servo(cur, tgt, torch.zeros(1, 3, 3, dtype=D))  # 3D points for 2D feedback
    with pytest.raises(ShapeError, match="gripper_points"):
        servo(cur, tgt, torch.zeros(3, 2, dtype=D))
    with pytest.raises(ShapeError, match="gripper_points"):
        servo(cur, tgt, torch.zeros(2, 3, 2, dtype=D))  # batch 2 for one scene
    bad = grippers()
    bad[0, 1, 0] = float("nan")
    with pytest.raises(ShapeError, match="gripper_points"):
        servo(cur, tgt, bad)
    bad[0, 1, 0] = float("inf")
    with pytest.raises(ShapeError, match="gripper_points"):
        servo(cur, tgt, bad)


def test_target_batch_mismatch():
    cur = cat(contour(), contour(), contour())
    tgt = cat(contour(), contour())
    with pytest.raises(ShapeError, match="batch"):
        ShapeServo(levels=3)(cur, tgt, grippers(3))


def test_bad_options():
    with pytest.raises(ShapeError, match="levels"):
        ShapeServo(levels=0)
    with pytest.raises(ShapeError, match="level"):
        ShapeServo(levels=3, level=4)
    with pytest.raises(ShapeError, match="min_level"):
        ShapeServo(levels=3, level=1, min_level=2)
    with pytest.raises(ShapeError, match="gain"):
        ShapeServo(gain=0.0)
    with pytest.raises(ShapeError, match="max_step"):
        ShapeServo(max_step=-1.0)
    for beta in (-0.1, 1.0, float("nan")):
        with pytest.raises(ShapeError, match="momentum"):
            ShapeServo(momentum=beta)
    with pytest.raises(ShapeError, match="rotation_source"):
        ShapeServo(rotation_source="kabsch")
    with pytest.raises(ShapeError, match="hidden"):
        ShapeServo(hidden="zero")
    with pytest.raises(ShapeError, match="slab_thickness"):
        ShapeServo(slab_thickness=0.0)
    for axis in ((0.0, 0.0, 0.0), (0.0, 1.0), (0.0, float("nan"), 1.0)):
        with pytest.raises(ShapeError, match="view_axis"):
            ShapeServo(view_axis=axis)
    # every number is checked for type, finiteness and range (a string from the command
    # line, NaN or inf would otherwise reach the loop: an inverted or zero gain reported as
    # "running", a negative stall window failing with an IndexError)
    nan, inf = float("nan"), float("inf")
    for name, values in (("gain", ("abc", inf, nan, True)), ("rotation_gain", (nan, -1.0)),
                         ("scale_gain", (inf,)), ("tolerance", (nan, -0.1)),
                         ("node_threshold", (nan, 1.5)), ("min_completeness", (nan, -0.1)),
                         ("stall_window", (0, -3, 2.5)), ("stall_ratio", (nan,)),
                         ("max_iterations", (0, -1, 10.0)), ("max_angle", (nan, 0.0)),
                         ("gain_bounds", ((-4, -0.5), (0, 0), (nan, nan), (4.0, 0.5), 2.0))):
        for value in values:
            with pytest.raises(ShapeError, match=name):
                ShapeServo(**{name: value})
    ShapeServo(gain=2, stall_window=3, max_iterations=10, gain_bounds=[1, 1])  # ints, a list


def test_batch_size_change_without_reset():
    """A servo used on B = 1 and then on B = 3 (no reset) must either restart its episode
    state or raise a ShapeError; it currently fails inside torch.stack (servo.py resets
    _level on a batch change but not _history)."""
    servo = ShapeServo(levels=3)
    servo(contour(), contour(shift=(1.0, 0.0)), grippers())
    cur3, tgt3 = cat(contour(), contour(), contour()), contour(shift=(1.0, 0.0))
    try:
        cmd, _ = servo(cur3, tgt3, grippers(3))
    except ShapeError:
        return
    ref, _ = ShapeServo(levels=3)(cur3, tgt3, grippers(3))
    torch.testing.assert_close(cmd.linear, ref.linear)


def test_sampling_or_gripper_change_is_a_new_episode():
    """A different number of samples, grippers or modality with the same batch size starts
    a new episode (the estimator's window and the histories do not fit the new data), as a
    batch-size change does; it used to fail inside the estimator, half-updated."""
    tgt128, tgt256 = contour(128, bump=0.04), contour(256, bump=0.04)
    cases = [
        (contour(128), tgt128, grippers(), contour(256, shift=(1.0, 0.0)), tgt256, grippers()),
        (contour(128), tgt128, grippers(), contour(128, shift=(1.0, 0.0)), tgt128,
         grippers()[:, :2] + 0.5),
    ]
    for cur0, tgt0, g0, cur1, tgt1, g1 in cases:
        servo = ShapeServo(levels=3, gain=2.0)
        servo(cur0, tgt0, g0)
        cmd, info = servo(cur1, tgt1, g1)
        ref, ref_info = ShapeServo(levels=3, gain=2.0)(cur1, tgt1, g1)
        assert info.iteration == 1
        torch.testing.assert_close(cmd.linear, ref.linear)
        torch.testing.assert_close(info.nu, ref_info.nu)


def test_scene_too_occluded_to_align_holds_alone():
    """One scene shows 5 points of its outline (too few to align): it holds as occluded,
    with NaN errors (not measured), and the other scene goes on as if alone."""
    mask = torch.zeros(1, 512, dtype=torch.bool)
    mask[0, :5] = True
    glimpse = ShapeSignal.contour(ellipse(), 128, mask)
    tgt = contour(128, bump=0.04)
    for kw in ({}, dict(adapt_gain=False, estimator=None)):
        servo = ShapeServo(levels=3, gain=2.0, **kw)
        alone = ShapeServo(levels=3, gain=2.0, **kw)
        for k in range(3):  # seen, then blind, then seen again: the estimator skips the gaps
            moved = contour(128, shift=(0.5 * k, 0.0))
            second = glimpse if k == 1 else moved
            cmd, info = servo(cat(moved, second), tgt, grippers(2))
            ref, _ = alone(moved, tgt, grippers())
            torch.testing.assert_close(cmd.linear[:1], ref.linear)
            if k == 1:
                assert info.status[1] == "occluded" and "completeness" in info.reason[1]
                assert float(info.completeness[1]) < 0.05
                assert math.isnan(float(info.error[1]))
                assert bool((cmd.linear[1] == 0).all()) and bool(torch.isfinite(cmd.linear).all())
        if servo.estimator is not None:  # both steps of scene 1 touch the blind frame
            assert len(servo.estimator.history) == 2
            assert not any(bool(h["used"][1]) for h in servo.estimator.history)


def test_per_scene_nu_needs_its_batch():
    servo = ShapeServo(levels=3, nu=torch.full((3,), 0.4, dtype=D))
    with pytest.raises(ShapeError, match="one nu per scene for 3 scenes"):
        servo(contour(), contour(shift=(1.0, 0.0)), grippers())


def test_no_gripper_is_a_clear_error():
    with pytest.raises(ShapeError, match="G >= 1"):
        ShapeServo(levels=3)(contour(), contour(shift=(1.0, 0.0)), torch.zeros(1, 0, 2, dtype=D))


# ----------------------------------------------------------------------------- estimator
def test_estimator_in_the_loop_moves_nu():
    """ShapeServo(estimator=True) on a closed contour loop (kidney, linear plant nu = 0.3):
    the BEM's nu leaves its 0.4 start and info.nu reports the nu each step used (accuracy is
    measured by the integrator's benchmarks, not here)."""
    from torch_dwtbem.sim import Scene, TetMesh, default_mesh_path
    from torch_dwtbem.sim.feedback import Feedback
    from torch_dwtbem.sim.scenarios import make_targets, reach_targets, run_episodes

    mesh = TetMesh.load(default_mesh_path("kidney"))
    scene = Scene(mesh, "linear", nu=0.3, batch_size=2)
    feedback = Feedback(mesh, "contour", 2)
    targets = reach_targets(scene, *make_targets(scene, seed=0))
    # fixed gain (adapt_gain=False): with the adaptive gain a scene converges within these
    # steps and its last, tiny motion is (rightly) skipped by the estimator
    servo = ShapeServo(levels=3, gain=2.0, estimator=True, adapt_gain=False)
    assert servo.estimator is not None and servo.estimator.bem is servo.bem
    log = run_episodes(servo, scene, feedback, targets, max_iterations=5, stop_when_held=False)
    history = servo.estimator.history
    assert len(history) == 4  # one update per call after the first
    assert bool(history[-1]["used"].all())
    nu_now = float(servo.bem.nu.detach())
    assert abs(nu_now - 0.4) > 0.01
    assert 0 <= nu_now < 0.5
    # info.nu: the start value until the first estimate, then the estimate written before it
    torch.testing.assert_close(log.nu[:2], torch.full((2, 2), 0.4, dtype=D))
    for k in range(2, 5):
        want = history[k - 2]["nu"].mean()
        torch.testing.assert_close(log.nu[k], want.expand(2).to(D), rtol=1e-9, atol=1e-9)
    assert float(history[-1]["nu"].mean()) == pytest.approx(nu_now, abs=1e-9)
    servo.reset()
    assert servo.estimator.history == []


# ------------------------------------------------ estimator motion, gripper points
def test_seen_motion_interpolates_hidden_nodes():
    """The estimator's node motion across nodes hidden at either step is the linear
    interpolation of the seen neighbours' (closed: wrapping round); a scene with no node
    seen at both steps gives zero motion."""
    from torch_dwtbem.servo import _seen_motion

    n = 8
    du = torch.randn(2, n, 2, dtype=D)
    seen = torch.ones(2, n, dtype=torch.bool)
    seen[0, 3:5] = False
    before = torch.ones(2, n, dtype=torch.bool)
    before[0, 5] = False
    before[1] = False  # scene 1: nothing seen at the step before
    out = _seen_motion(du, seen, before, closed=True)
    keep = [0, 1, 2, 6, 7]
    torch.testing.assert_close(out[0, keep], du[0, keep], rtol=0, atol=0)
    for k, t in ((3, 0.25), (4, 0.5), (5, 0.75)):  # between nodes 2 and 6
        torch.testing.assert_close(out[0, k], du[0, 2] + t * (du[0, 6] - du[0, 2]))
    assert bool((out[1] == 0).all())
    # wrapping round on a closed contour: a hidden run over the seam
    seen2 = torch.ones(1, n, dtype=torch.bool)
    seen2[0, [7, 0]] = False
    out2 = _seen_motion(du[:1], seen2, None, closed=True)
    torch.testing.assert_close(out2[0, 7], du[0, 6] + (du[0, 1] - du[0, 6]) / 3)
    assert _seen_motion(du, None, torch.ones(2, n, dtype=torch.bool), closed=True) is du


def test_keep_inside_reaches_the_margin_on_concave_outlines():
    """Gripper points near or outside a concave 3-lobe outline end inside it and at least
    the margin (half a mean segment length) from every segment. One pass moves a point
    outside towards the centroid, which is not the normal: it can stay closer than the
    margin (or land by another element); the repeated test must fix every point."""
    from torch_dwtbem.interior import _keep_inside

    g = torch.Generator().manual_seed(0)
    B, N, M = 500, 32, 6
    th = torch.arange(N, dtype=D) * (2 * math.pi / N)
    lobes = 0.4 * torch.rand(B, 1, generator=g, dtype=D)
    phase = 6 * torch.rand(B, 1, generator=g, dtype=D)
    r = 100 * (1 + lobes * torch.cos(3 * th + phase) + 0.03 * torch.randn(B, N, generator=g, dtype=D))
    nodes = torch.stack([r * th.cos(), r * th.sin()], -1)
    points = 70 * torch.randn(B, M, 2, generator=g, dtype=D)

    def violations(p):
        a, seg = nodes, torch.roll(nodes, -1, 1) - nodes
        length = seg.norm(dim=-1)
        rel = p[:, :, None] - a[:, None]
        t = ((rel * seg[:, None]).sum(-1) / (length**2)[:, None]).clamp(0, 1)
        dist = (rel - t[..., None] * seg[:, None]).norm(dim=-1).min(-1).values
        rb = torch.roll(rel, -1, 2)
        winding = torch.atan2(rel[..., 0] * rb[..., 1] - rel[..., 1] * rb[..., 0],
                              (rel * rb).sum(-1)).sum(-1)
        return int(((dist < 0.999 * 0.5 * length.mean(1)[:, None])
                    | (winding.abs() < math.pi)).sum())

    assert violations(points) > 1000  # the test points do need moving
    assert violations(_keep_inside(points, nodes, closed=True, passes=1)) > 100
    assert violations(_keep_inside(points, nodes, closed=True)) == 0


def test_keep_inside_retests_moved_points_without_their_round_off():
    """A point inside but too near the outline moves the margin h away from its nearest
    boundary point; round-off puts most of them a hair closer than h, which must not send
    them round again: the repeated test allows 1e-9 of h. What it flags then is closer by
    far more than round-off (near a corner, h from one edge is closer to the next), and the
    strict test flags those plus the round-off ones."""
    from torch_dwtbem.interior import _closest_on_segments, _keep_inside_once

    g = torch.Generator().manual_seed(1)
    B, N, M = 64, 32, 8
    th = torch.arange(N, dtype=D) * (2 * math.pi / N)
    r = 100 * (1 + 0.2 * torch.rand(B, 1, generator=g, dtype=D))
    nodes = torch.stack([r * th.cos(), 0.7 * r * th.sin()], -1)  # ellipses: convex
    phi = 2 * math.pi * torch.rand(B, M, generator=g, dtype=D)
    rho = r * (0.965 + 0.03 * torch.rand(B, M, generator=g, dtype=D))  # inside, near it
    points = torch.stack([rho * phi.cos(), 0.7 * rho * phi.sin()], -1)
    moved, bad = _keep_inside_once(points, nodes, closed=True, margin=0.5)
    assert bool(bad.all())  # every test point needs moving (all lie within h of it)
    seg = torch.roll(nodes, -1, 1) - nodes
    length = seg.norm(dim=-1)
    h = 0.5 * length.mean(1)[:, None]
    gap = (h - _closest_on_segments(moved, nodes, seg, length)[3]) / h  # > 0: closer than h
    _, lax = _keep_inside_once(moved, nodes, closed=True, margin=0.5, slack=1e-9)
    _, strict = _keep_inside_once(moved, nodes, closed=True, margin=0.5)
    round_off = bad & (gap > 0) & (gap < 1e-12)
    assert int(round_off.sum()) > 0.2 * int(bad.sum())  # what the slack is for
    assert bool((strict == (lax | round_off)).all())
    assert not bool((lax & round_off).any())
    assert bool((gap[lax] > 1e-6).all())


def test_fixed_law_fast_path_equals_the_parts_path():
    """Without an estimator the servo takes the BEM's one-nu path (premixed closed forms);
    gripper points that require grad force the pre-integrated parts (a graph is needed):
    the commands and condition numbers agree to round-off."""
    cur = cat(contour(), contour(bump=0.02), contour(angle=0.05))
    tgt = cat(contour(shift=(5.0, -3.0)), contour(bump=0.05), contour(scale=1.02))
    kw = dict(levels=3, gain=2.0, estimator=None, adapt_gain=False)
    paths = []

    def spy(servo):
        pre = servo.bem.precompute
        servo.bem.precompute = lambda *a, **k: paths.append("parts") or pre(*a, **k)
        return servo

    fast, info = spy(ShapeServo(**kw))(cur, tgt, grippers(3))
    assert paths == []
    slow, info_slow = spy(ShapeServo(**kw))(cur, tgt, grippers(3).requires_grad_(True))
    assert paths == ["parts"]
    torch.testing.assert_close(fast.linear, slow.linear, rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(info.jacobian_condition, info_slow.jacobian_condition,
                               rtol=1e-10, atol=0)
    assert fast.linear.abs().max() > 1  # a real move, not a hold


def test_condition_matches_torch_cond():
    """The gripper-rows condition number from eigvalsh(A A^T) equals torch.linalg.cond,
    including rank-deficient and nearly singular rows (those take cond itself)."""
    from torch_dwtbem.servo import _condition

    g = torch.Generator().manual_seed(3)
    A = torch.randn(6, 6, 64, generator=g, dtype=D)
    A[2, 5] = A[2, 4] * (1 + 1e-12)  # cond ~ 1e13: beyond the eigenvalue route
    A[3, 5] = 0  # singular: inf
    A[4] *= torch.logspace(0, 3, 6, dtype=D)[:, None]  # cond ~ 1e3: the eigenvalue route
    nan = A.clone()
    nan[1, 0, 0] = float("nan")  # torch.linalg.cond raises for the whole batch here
    got = _condition(nan)
    assert torch.isnan(got[1]) and torch.isfinite(got[0]) and torch.isinf(got[3])
    for dtype in (torch.float64, torch.float32):
        got, want = _condition(A.to(dtype)), torch.linalg.cond(A.to(dtype))
        assert torch.isinf(got[3]) and torch.isinf(want[3])
        fin = torch.isfinite(want)
        torch.testing.assert_close(got[fin], want[fin], rtol=1e-5 if dtype == torch.float32
                                   else 1e-9, atol=0)


def figure_eight(n: int = 512) -> ShapeSignal:
    """A self-crossing outline (unequal lobes, so a non-zero area): a signal, but no body."""
    t = torch.arange(n, dtype=D) * (2 * math.pi / n)
    x = 150 * torch.sin(t) * (1 + 0.3 * torch.sin(t))
    y = 100 * torch.sin(t) * torch.cos(t)
    return ShapeSignal.contour(torch.stack([x + CENTRE[0], y + CENTRE[1]], -1)[None], n // 2)


@pytest.mark.parametrize("estimator", [None, True])
def test_a_scene_the_model_cannot_take_holds_alone(estimator):
    """One self-crossing observation in a batch: that scene holds with the BEM's message as
    its reason (naming it by its index in the batch); the other scenes move exactly as they
    would alone, in this step and the next (the estimator skips the failed step)."""
    cur = cat(contour(), figure_eight(), contour(bump=0.02))
    tgt = cat(contour(shift=(5.0, -3.0)), contour(), contour(bump=0.05))
    kw = dict(levels=3, gain=2.0, estimator=estimator, adapt_gain=estimator is not None)
    servo = ShapeServo(**kw)
    for _ in range(2):
        cmd, info = servo(cur, tgt, grippers(3))
        assert info.status[1] == "invalid"
        assert info.reason[1].startswith("model: ") and "scene 1" in info.reason[1]
        assert torch.all(cmd.linear[1] == 0) and torch.all(cmd.angular[1] == 0)
        assert torch.isfinite(cmd.linear).all()
    alone = [ShapeServo(**kw) for _ in range(2)]
    for _ in range(2):
        outs = [s(ShapeSignal(cur.values[b:b + 1], cur.mask[b:b + 1], cur.completeness[b:b + 1],
                              "contour"),
                  ShapeSignal(tgt.values[b:b + 1], tgt.mask[b:b + 1], tgt.completeness[b:b + 1],
                              "contour"), grippers(1))
                for s, b in zip(alone, (0, 2), strict=True)]
    for (c1, _), b in zip(outs, (0, 2), strict=True):
        torch.testing.assert_close(cmd.linear[b:b + 1], c1.linear, rtol=1e-9, atol=1e-12)
    with pytest.raises(ShapeError, match="crossing"):  # the BEM itself still raises
        from torch_dwtbem.bem import Boundary

        Boundary.polyline(figure_eight().values.mT.contiguous(), True)


def test_keep_inside_leaves_no_point_outside_a_u_shape():
    """A U-shaped outline whose centroid lies in the gap between its arms: a point beside
    an arm's inner wall, outside, stepped towards the centroid stays outside at every pass
    (the BEM then refused it). The fallback steps in along the inward normal instead."""
    from torch_dwtbem.bem import BEM, Boundary
    from torch_dwtbem.interior import _inside_polygon, _keep_inside

    def densify(corners, n=8):  # counter-clockwise corners -> n nodes per edge
        c = torch.tensor(corners, dtype=D)
        t = torch.arange(n, dtype=D)[:, None] / n
        return torch.cat([c[i] + t * (c[(i + 1) % len(c)] - c[i]) for i in range(len(c))])

    # arms x in [0, 20] and [80, 100], joined below y = 20; the gap 20 < x < 80, y > 20
    nodes = densify([(0, 0), (100, 0), (100, 100), (80, 100), (80, 20), (20, 20), (20, 100),
                     (0, 100)])[None]
    centroid = nodes.mean(1)
    assert not bool(_inside_polygon(centroid[:, None], nodes).all())  # (the premise)
    points = torch.tensor([[[22.0, 60.0], [78.0, 90.0], [50.0, 50.0]]], dtype=D)  # all in the gap
    kept = _keep_inside(points, nodes, closed=True)
    assert bool(_inside_polygon(kept, nodes).all()), kept
    BEM(nu=0.3).jacobian(Boundary.polyline(nodes, True), kept)  # no "outside the body"


def test_keep_inside_grid_clears_the_side_walls_of_a_tilted_slab():
    """The slab under a surface grid is extruded along the viewing axis, so its side walls
    run along that axis, not along the grid's normal. Points kept inside (and evaluated at
    half depth, as the servo does) end at least the margin from every side wall of a grid
    tilted 40 degrees to the view, where the grid's own plane is the wrong one to test in."""
    from torch_dwtbem.bem import Boundary
    from torch_dwtbem.bem.distance import point_element_distance
    from torch_dwtbem.interior import _keep_inside_grid

    g = torch.Generator().manual_seed(1)
    n, B, M = 8, 50, 6
    s = torch.linspace(0, 0.1, n, dtype=D)
    yy, xx = torch.meshgrid(s, s, indexing="ij")
    flat = torch.stack([xx, yy, 0.004 * torch.sin(40 * xx)], -1)
    c, sn = math.cos(math.radians(40)), math.sin(math.radians(40))
    R = torch.tensor([[1.0, 0, 0], [0, c, -sn], [0, sn, c]], dtype=D)
    grid = (flat @ R.T)[None].expand(B, -1, -1, -1).contiguous()
    offset = torch.tensor([0.0, 0.0, 0.03], dtype=D).expand(B, 3)  # the viewing axis
    # points on the grid near and beyond its border
    uv = 0.1 * (1.3 * torch.rand(B, M, 2, generator=g, dtype=D) - 0.15)
    points = torch.cat([uv, torch.zeros(B, M, 1, dtype=D)], -1) @ R.T
    kept = _keep_inside_grid(points, grid, offset)
    torch.testing.assert_close(((kept - points) * offset[:, None]).sum(-1), torch.zeros(B, M, dtype=D),
                               atol=1e-12, rtol=0)  # no motion along the viewing axis
    slab = Boundary.slab(grid, offset)
    walls = slice(2 * (n - 1) ** 2, None)
    dist = point_element_distance(kept + 0.5 * offset[:, None], slab)[..., walls].amin(-1)
    # the margin: half the mean border segment as seen along the axis (x and y here)
    ring = torch.cat([grid[0, 0, :], grid[0, 1:, -1], grid[0, -1, :-1].flip(0),
                      grid[0, 1:-1, 0].flip(0)])[:, :2]
    margin = 0.5 * (ring.roll(-1, 0) - ring).norm(dim=-1).mean()
    assert float(dist.min()) >= 0.99 * float(margin)
    moved = (kept - points).norm(dim=-1) > 0
    assert 0.2 < float(moved.to(D).mean()) < 0.9  # the test points do need moving, not all


# ----------------------------------------------------------------------------- surfaces: slab
def _surface(shift=(0.0, 0.0, 0.0), n: int = 16) -> ShapeSignal:
    """(1, n, n) wavy surface grid [m] over 8 x 8 cm, translated by ``shift``."""
    y, x = torch.meshgrid(torch.linspace(0, 0.08, n, dtype=D), torch.linspace(0, 0.08, n, dtype=D),
                          indexing="ij")
    z = 0.005 * torch.sin(20 * x) * torch.cos(15 * y)
    return ShapeSignal.surface(torch.stack([x, y, z], -1)[None] + torch.tensor(shift, dtype=D))


SURFACE_GRIPPERS = ((0.04, 0.04, 0.0), (0.02, 0.05, 0.0), (0.06, 0.03, 0.0))


def _slab_servo(**kw) -> ShapeServo:
    return ShapeServo(levels=2, gain=1.0, coarse_to_fine=False, adapt_gain=False, estimator=None,
                      **kw)


def test_slab_underside_follow_moves_rigidly_fixed_holds_back_the_deep_points():
    """A translation of the seen surface: a slab whose underside follows moves rigidly (A
    reproduces rigid motions exactly), one whose underside stays passes less of it to the
    gripper points, the less the deeper they are."""
    t = (2e-3, -1e-3, 1e-3)
    pts = torch.tensor(SURFACE_GRIPPERS, dtype=D)[None]
    tv = torch.tensor(t, dtype=D)
    _, info = _slab_servo()(_surface(), _surface(t), pts)
    torch.testing.assert_close(info.predicted, tv.expand(1, 3, 3), rtol=0, atol=1e-9)
    share = {}
    for depth in (0.25, 0.75):
        _, info = _slab_servo(slab_underside="fixed", gripper_depth=depth)(
            _surface(), _surface(t), pts)
        share[depth] = (info.predicted @ tv / (tv @ tv))[0]  # (G,) part of t passed on
    assert bool(((share[0.25] > 0) & (share[0.25] < 1)).all())
    assert bool((share[0.75] < share[0.25]).all()), share


def test_fixed_underside_reaches_the_estimator_as_zero_motion():
    servo = ShapeServo(levels=2, gain=1.0, coarse_to_fine=False, slab_underside="fixed")
    pts = torch.tensor(SURFACE_GRIPPERS, dtype=D)[None]
    target = _surface((3e-3, 0.0, 1e-3))
    servo(_surface(), target, pts)
    servo(_surface((1e-3, 0.0, 5e-4)), target, pts + torch.tensor([1e-3, 0.0, 5e-4], dtype=D))
    (entry,) = servo.estimator._entries
    du = entry[1].reshape(1, 2, -1, 3)  # (B, top | underside, nodes, 3)
    step = torch.tensor([1e-3, 0.0, 5e-4], dtype=D)
    torch.testing.assert_close(du[:, 0], step.expand_as(du[:, 0]), rtol=0, atol=1e-12)
    assert float(du[:, 1].abs().max()) == 0.0


def test_bad_slab_options():
    for side in ("free", None):
        with pytest.raises(ShapeError, match="slab_underside"):
            ShapeServo(slab_underside=side)
    for depth in (0.0, 1.0, -0.5, True, "half"):
        with pytest.raises(ShapeError, match="gripper_depth"):
            ShapeServo(gripper_depth=depth)


# ----------------------------------------------------------------------------- model_update
def test_broyden_first_command_is_the_law():
    # no measured motion yet: the corrected step is the law's K A du (undamped: exactly)
    kw = dict(levels=3, gain=2.0, max_step=60.0, adapt_gain=False, estimator=None)
    tgt = contour(bump=0.04, shift=(2.0, 1.0))
    plain, _ = ShapeServo(**kw)(contour(), tgt, grippers())
    corrected, _ = ShapeServo(model_update="broyden", update_damping=0.0, **kw)(
        contour(), tgt, grippers())
    torch.testing.assert_close(corrected.linear, plain.linear, rtol=1e-8, atol=1e-8)


def test_broyden_learns_from_the_measured_motion():
    # the outline moved by less than the model expected from the grippers' motion: the
    # correction's next step differs from the law's, and asks for more motion (the boundary
    # responds more weakly than the model thinks)
    kw = dict(levels=3, gain=1.0, max_step=None, adapt_gain=False, estimator=None,
              coarse_to_fine=False)
    tgt = contour(shift=(6.0, 0.0))
    plain, corrected = ShapeServo(**kw), ShapeServo(model_update="broyden", **kw)
    cmd, _ = corrected(contour(), tgt, grippers())
    moved = grippers() + cmd.linear  # the grippers did as told ...
    c2 = contour(shift=(2.0, 0.0))  # ... and the outline moved by a third of it
    p2, _ = plain(c2, tgt, moved)
    b2, _ = corrected(c2, tgt, moved)
    gain = (b2.linear * p2.linear).sum() / (p2.linear * p2.linear).sum()
    assert float(gain) > 1.5, float(gain)


def test_broyden_bad_options_and_surfaces():
    with pytest.raises(ShapeError, match="model_update"):
        ShapeServo(model_update="secant")
    for bad in (-1.0, float("nan"), True):
        with pytest.raises(ShapeError, match="update_damping"):
            ShapeServo(model_update="broyden", update_damping=bad)
    pts = torch.tensor([[[0.02, 0.03, 0.0], [0.05, 0.04, 0.0], [0.04, 0.06, 0.0]]], dtype=D)
    with pytest.raises(ShapeError, match="contours and curves"):
        ShapeServo(levels=2, model_update="broyden")(_surface(), _surface((1e-3, 0.0, 0.0)), pts)


def test_broyden_batch_equals_scenes_alone():
    kw = dict(levels=3, gain=2.0, max_step=60.0, model_update="broyden")
    firsts = [contour(), contour(bump=0.01), contour(shift=(1.0, 1.0))]
    seconds = [contour(shift=(1.0, 0.5)), contour(bump=0.02), contour(shift=(2.0, 0.0))]
    tgts = [contour(shift=(5.0, -3.0)), contour(bump=0.05), contour(angle=0.05, scale=1.01)]
    batch = ShapeServo(**kw)
    cmd1, _ = batch(cat(*firsts), cat(*tgts), grippers(3))
    cmd2, _ = batch(cat(*seconds), cat(*tgts), grippers(3) + cmd1.linear)
    for b in range(3):
        alone = ShapeServo(**kw)
        c1, _ = alone(firsts[b], tgts[b], grippers(1))
        c2, _ = alone(seconds[b], tgts[b], grippers(1) + c1.linear)
        torch.testing.assert_close(cmd2.linear[b:b + 1], c2.linear, rtol=1e-9, atol=1e-9)
    plain = ShapeServo(**{**kw, "model_update": "none"})
    plain(cat(*firsts), cat(*tgts), grippers(3))
    p2, _ = plain(cat(*seconds), cat(*tgts), grippers(3) + cmd1.linear)
    assert float((p2.linear - cmd2.linear).abs().max()) > 1e-3  # the correction acted


def test_gripper_points_far_outside_the_outline_hold_with_a_reason():
    """Points 1000 px off (a wrong frame or unit) were all moved onto one boundary point and
    the step ran on ('running', cond(A) 6e16, the same command for every gripper)."""
    P = 64
    th = torch.arange(P, dtype=torch.float64) * (2 * math.pi / P)

    def outline(a):
        r = 100 + a * torch.cos(2 * th)
        return torch.stack([1.3 * r * th.cos() + 300, r * th.sin() + 200], -1)[None]

    grip = torch.tensor([[[300.0, 200.0], [350.0, 220.0], [260.0, 180.0]]], dtype=torch.float64)
    cur, tgt = ShapeSignal.contour(outline(0.0), P), ShapeSignal.contour(outline(8.0), P)
    servo = ShapeServo(levels=3, gain=2.0, max_step=20.0, adapt_gain=False, estimator=None)
    cmd, info = servo(cur, tgt, grip + 1000.0)
    assert info.status == ("invalid",)
    assert "gripper 0 of scene 0 lies 1307 outside the observed outline" in info.reason[0]
    assert bool((cmd.linear == 0).all())
    # behind a hidden arc the boundary is the fill's chord, and a gripper under the occluder
    # can lie far outside it: moved inside, not refused (the modal-occlusion row had 11 of
    # 20 scenes refused that way)
    mask = torch.ones(1, P, dtype=torch.bool)
    mask[:, :20] = False
    servo.reset()
    _, info = servo(ShapeSignal.contour(outline(0.0), P, mask), tgt, grip + 1000.0)
    assert info.status != ("invalid",)
    # a small crossing is still corrected, not refused
    near = grip.clone()
    near[0, 1, 0] = 300 + 1.3 * 100 + 5.0  # 5 px right of the outline's widest point
    servo.reset()
    cmd, info = servo(cur, tgt, near)
    assert info.status != ("invalid",) and bool(torch.isfinite(cmd.linear).all())


def test_hidden_length_target_respaces_a_chord_closed_outline():
    """A camera closes a hidden arc by its chord: the seen samples then drift off the
    target's material points (4.3 px after the best alignment on an ellipse with 40 %
    hidden). hidden_length='target' gives the hidden runs the length the target's perimeter
    leaves them, and the seen samples fall back on the target's."""
    import numpy as np

    from torch_dwtbem.alignment import align
    from torch_dwtbem.servo import _respace_to_target
    from torch_dwtbem.sim.feedback import _chord_fill

    P = 2000
    t = np.linspace(0, 2 * np.pi, P, endpoint=False)
    pts = np.stack([300 + 150 * np.cos(t), 200 + 90 * np.sin(t)], 1)
    vis = np.ones(P, dtype=bool)
    vis[300:1100] = False
    tgt = ShapeSignal.contour(torch.as_tensor(pts)[None], 256)
    chord = ShapeSignal.contour(torch.as_tensor(_chord_fill(pts, vis))[None], 256,
                                torch.as_tensor(vis)[None])
    assert float(align(chord, tgt, levels=0).residual) > 4.0
    fixed = _respace_to_target(chord, tgt)
    assert float(align(fixed, tgt, levels=0).residual) < 0.01
    assert float(fixed.completeness) == pytest.approx(0.6, abs=0.01)
    with pytest.raises(ShapeError, match="hidden_length: expected 'observed' or 'target'"):
        ShapeServo(hidden_length="chord")
    # a complete outline is left as it is
    grip = torch.tensor([[[300.0, 200.0], [380.0, 220.0], [240.0, 180.0]]], dtype=D)
    a, _ = ShapeServo(levels=3, hidden_length="target")(tgt, tgt, grip)
    b, _ = ShapeServo(levels=3)(tgt, tgt, grip)
    torch.testing.assert_close(a.linear, b.linear, rtol=0, atol=0)


def test_a_dtype_change_within_an_episode_warns_that_it_restarts():
    """float64 then float32 observations silently restarted the episode (the adapted gain,
    the estimator's window and the level dropped, the iteration count back to 1)."""
    servo = ShapeServo(levels=3, gain=2.0)
    cur, tgt = contour(), contour(bump=0.03)
    for _ in range(2):
        _, info = servo(cur, tgt, grippers())
    assert int(info.iteration) == 2
    f32 = ShapeSignal(cur.values.float(), cur.mask, cur.completeness.float(), "contour")
    t32 = ShapeSignal(tgt.values.float(), tgt.mask, tgt.completeness.float(), "contour")
    with pytest.warns(UserWarning, match="changed from torch.float64 on cpu to torch.float32"):
        _, info = servo(f32, t32, grippers().float())
    assert int(info.iteration) == 1


def test_a_scene_that_sees_too_little_holds_as_occluded_even_when_its_model_fails():
    """5 % of an outline seen, hidden="drop": the BEM has no element left (or the grippers
    fall outside the seen part) and the scene held as "invalid" with the model's message,
    where the supervisor's reason is that it sees too little."""
    t = torch.arange(512, dtype=D) * (2 * math.pi / 512)
    pts = torch.stack([150 * t.cos() + 400, 100 * t.sin() + 300], -1)[None]
    seen = torch.zeros(1, 512, dtype=torch.bool)
    seen[0, :30] = True
    cur = ShapeSignal.contour(pts, 256, mask=seen)
    tgt = ShapeSignal.contour(1.02 * pts, 256)
    g = torch.tensor([[[400.0, 300.0], [450.0, 320.0], [350.0, 280.0]]], dtype=D)
    cmd, info = ShapeServo(levels=3, hidden="drop", coarse_to_fine=False)(cur, tgt, g)
    assert info.status == ("occluded",) and "completeness" in info.reason[0]
    assert bool((cmd.linear == 0).all())


def test_a_new_target_restarts_what_is_measured_against_it():
    """Found by a control user's audit: a new target without reset() kept the old target's
    error history, so the servo held the scene "stalled" for good (59 px, zero command)."""
    servo = ShapeServo(levels=3, level=2, gain=2.0, estimator=True)
    current, a = contour(), contour(shift=(4.0, 0.0))
    for _ in range(12):  # the observation never moves: the error stays flat and stalls
        _, info = servo(current, a, grippers())
    assert info.status == ("stalled",)
    history = len(servo.estimator.history)
    cmd, info = servo(current, contour(shift=(-30.0, 10.0)), grippers())
    assert info.status == ("running",) and info.iteration == 1
    assert float(cmd.linear.abs().sum()) > 0
    assert len(servo.estimator.history) >= history  # the tissue's state is kept
    # the same target again, even as a copy in a new object, is not a new target
    b = contour(shift=(-30.0, 10.0))
    for k in range(2, 4):
        _, info = servo(current, ShapeSignal(b.values.clone(), b.mask.clone(),
                                             b.completeness.clone(), b.kind), grippers())
        assert info.iteration == k


def test_options_that_could_not_work_are_refused_or_explained():
    """Found by a control user's audit: node_threshold=1.0 was accepted (no node can be
    above it); levels=1 failed on the default min_level=2; min_completeness=0 with a blank
    scene raised about the alignment's internal weights."""
    with pytest.raises(ShapeError, match=r"node_threshold: expected a number in \[0, 1\)"):
        ShapeServo(levels=3, node_threshold=1.0)
    one = ShapeServo(levels=1)
    assert (one.start_level, one.min_level) == (1, 1)
    with pytest.raises(ShapeError, match="level, min_level"):
        ShapeServo(levels=1, min_level=3)  # (an explicit one is still checked)
    a, b = contour(), contour(shift=(3.0, 0.0))
    blank = ShapeSignal(a.values.clone(), torch.zeros_like(a.mask),
                        torch.zeros_like(a.completeness), a.kind)
    with pytest.raises(ShapeError, match=r"scene\(s\) \[1\] show nothing of the target.*"
                                         r"raise min_completeness above 0"):
        ShapeServo(levels=3, min_completeness=0.0)(cat(a, blank), cat(b, b), grippers(2))
    _, info = ShapeServo(levels=3)(cat(a, blank), cat(b, b), grippers(2))
    assert info.status == ("running", "occluded")


def test_an_invalid_scenes_reason_names_it_in_the_batch():
    """The model's message about scene 0 of a one-scene retry is renumbered to the batch's
    scene: "scene(s) [0]" forms were missed and named scene 0 for scene 1."""
    a, b = contour(), contour(shift=(3.0, 0.0))
    m = a.mask.clone()
    m[:, ::2] = False  # every node half seen: none above node_threshold 0.99
    half = ShapeSignal(a.values.clone(), m, torch.full_like(a.completeness, 0.5), a.kind)
    servo = ShapeServo(levels=3, hidden="drop", node_threshold=0.99, estimator=None,
                       adapt_gain=False)
    _, info = servo(cat(a, half), cat(b, b), grippers(2))
    assert info.status == ("running", "invalid")
    assert "scene(s) [1]" in info.reason[1] and "[0]" not in info.reason[1]
