"""Tests for torch_dwtbem.estimation (method.md section 7).

References: a synthetic plant built from a known smooth A(nu) = A0 + nu/(1-nu) A1, SciPy's
bounded scalar minimiser on an independently written objective, and the real BEM when present.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy.optimize import minimize_scalar
from torch import nn

from torch_dwtbem._checks import ShapeError
from torch_dwtbem.estimation import ChebyshevPrediction, PoissonEstimator, estimate_nu


class FakeParts:
    """JacobianParts stand-in: A(nu) = A0 + nu / (1 - nu) A1, (B, M*d, N*d)."""

    def __init__(self, a0: torch.Tensor, a1: torch.Tensor) -> None:
        self.a0, self.a1 = a0, a1

    def jacobian(self, nu) -> torch.Tensor:
        nu = torch.as_tensor(nu).to(self.a0)
        nu = nu.expand(self.a0.shape[0]) if nu.dim() == 0 else nu
        return self.a0 + (nu / (1 - nu))[:, None, None] * self.a1


def make_steps(true_nu, k=6, m=6, n=16, gen=None, noise=0.0, gain=1.0):
    b = true_nu.shape[0]
    parts, dus, dps = [], [], []
    for _ in range(k):
        p = FakeParts(torch.randn(b, m, n, generator=gen, dtype=torch.float64),
                      torch.randn(b, m, n, generator=gen, dtype=torch.float64))
        du = torch.randn(b, n, generator=gen, dtype=torch.float64)
        dp = gain * (p.jacobian(true_nu) @ du[..., None])[..., 0]
        if noise:
            dp = dp + noise * dp.norm(dim=-1, keepdim=True) / math.sqrt(m) * torch.randn(
                dp.shape, generator=gen, dtype=torch.float64)
        parts.append(p)
        dus.append(du)
        dps.append(dp)
    return parts, dus, dps


TRUE = torch.tensor([0.3, 0.45, 0.12], dtype=torch.float64)


@pytest.mark.parametrize("method", ["golden", "gauss_newton"])
def test_noise_free_recovery(method):
    gen = torch.Generator().manual_seed(0)
    parts, dus, dps = make_steps(TRUE, gen=gen)
    res = estimate_nu(parts, dus, dps, method=method)
    assert float((res.nu - TRUE).abs().max()) < 1e-4
    assert float(res.objective.max()) < 1e-8
    assert res.steps.tolist() == [6, 6, 6]
    torch.testing.assert_close(res.scale, torch.ones(3, dtype=torch.float64))


def test_noisy_recovery_matches_scipy_reference():
    gen = torch.Generator().manual_seed(1)
    parts, dus, dps = make_steps(TRUE, k=8, gen=gen, noise=0.02)
    res = estimate_nu(parts, dus, dps)
    assert float((res.nu - TRUE).abs().max()) < 0.02
    for b in range(3):  # independent objective in numpy, SciPy's bounded Brent search
        a0 = [p.a0[b].numpy() for p in parts]
        a1 = [p.a1[b].numpy() for p in parts]
        du = [u[b].numpy() for u in dus]
        dp = [q[b].numpy() for q in dps]

        def f(nu, a0=a0, a1=a1, du=du, dp=dp):
            return sum(np.sum((q - (x + nu / (1 - nu) * y) @ u) ** 2)
                       for x, y, u, q in zip(a0, a1, du, dp, strict=True))

        ref = minimize_scalar(f, bounds=(0.0, 0.4999), method="bounded",
                              options=dict(xatol=1e-9))
        assert abs(res.nu[b].item() - ref.x) < 1e-5


def test_chebyshev_surrogate_matches_exact():
    gen = torch.Generator().manual_seed(8)
    parts, dus, dps = make_steps(TRUE, k=4, gen=gen, noise=0.03)
    exact = estimate_nu(parts, dus, dps)
    approx = estimate_nu(parts, dus, dps, surrogate=8)
    torch.testing.assert_close(approx.nu, exact.nu, atol=1e-6, rtol=0)
    pred = ChebyshevPrediction(parts[0], dus[0], (0.0, 0.4999), 8)
    for nu in (0.0, 0.1234, 0.4999):
        nu_t = torch.full((3,), nu, dtype=torch.float64)
        want = (parts[0].jacobian(nu_t) @ dus[0][..., None])[..., 0]
        torch.testing.assert_close(pred(nu_t), want, atol=1e-6 * float(want.abs().max()), rtol=0)


@pytest.mark.parametrize("scale", [False, True])
@pytest.mark.parametrize("beta", [0.0, 0.2])
def test_stacked_surrogate_window_equals_step_by_step(scale, beta):
    # a window of surrogates on the same nodes is evaluated in one fused pass: the objective,
    # residuals and gain equal the step-by-step evaluation to round-off (the fused reduction
    # over the Chebyshev nodes may add in another order)
    from torch_dwtbem.estimation.fit import _golden, _Problem

    gen = torch.Generator().manual_seed(11)
    parts, dus, dps = make_steps(TRUE, k=5, gen=gen, noise=0.05, gain=1.7)
    fns = [ChebyshevPrediction(p, du, (0.0, 0.4999), 8) for p, du in zip(parts, dus, strict=True)]
    ws = [torch.rand(3, generator=gen, dtype=torch.float64) for _ in fns]
    ws[2] = ws[2] * torch.tensor([1.0, 0.0, 1.0], dtype=torch.float64)  # a skipped step
    prior = torch.full((3,), 0.4, dtype=torch.float64)
    fused = _Problem(fns, dus, dps, ws, prior, beta, scale)
    plain = _Problem(fns, dus, dps, ws, prior, beta, scale)
    plain.stacked = None
    assert fused.stacked is not None
    for nu in (0.0, 0.1234, 0.3, 0.4999):
        nu_t = torch.full((3,), nu, dtype=torch.float64)
        r1, s1 = fused.residuals(nu_t)
        r2, s2 = plain.residuals(nu_t)
        torch.testing.assert_close(r1, r2, rtol=1e-12, atol=1e-15)
        torch.testing.assert_close(s1, s2, rtol=1e-12, atol=0)
    # the search on either gives the same estimate
    lo, hi = torch.zeros(3, dtype=torch.float64), torch.full((3,), 0.4999, dtype=torch.float64)
    torch.testing.assert_close(_golden(fused, lo, hi, 24, 9), _golden(plain, lo, hi, 24, 9),
                               rtol=0, atol=1e-8)


def test_joint_gain_estimate():
    gen = torch.Generator().manual_seed(2)
    parts, dus, dps = make_steps(TRUE, gen=gen, gain=2.0)
    res = estimate_nu(parts, dus, dps, estimate_scale=True)
    assert float((res.nu - TRUE).abs().max()) < 1e-4
    torch.testing.assert_close(res.scale, torch.full((3,), 2.0, dtype=torch.float64),
                               atol=1e-6, rtol=0)
    # without the gain the fit is biased
    assert float((estimate_nu(parts, dus, dps).nu - TRUE).abs().max()) > 1e-3


def test_prior_pulls():
    gen = torch.Generator().manual_seed(3)
    parts, dus, dps = make_steps(TRUE, gen=gen, noise=0.05)
    free = estimate_nu(parts, dus, dps).nu
    prior = torch.full((3,), 0.25, dtype=torch.float64)
    prev = free
    for beta in (0.1, 1.0, 10.0, 1e4):
        nu = estimate_nu(parts, dus, dps, prior=prior, beta=beta).nu
        # monotonically closer to the prior as beta grows
        assert bool(((nu - prior).abs() <= (prev - prior).abs() + 1e-9).all())
        prev = nu
    assert float((prev - prior).abs().max()) < 1e-3


def test_estimator_skips_tiny_motion_and_keeps_window():
    gen = torch.Generator().manual_seed(4)
    est = PoissonEstimator(window=3, min_motion=1e-6, initial=0.4)
    torch.testing.assert_close(est.nu, torch.tensor([0.4], dtype=torch.float64))  # (float64)
    # old steps from another nu, then `window` steps from the truth: only those count
    old_parts, old_du, old_dp = make_steps(torch.full((3,), 0.1, dtype=torch.float64), k=3,
                                           gen=gen)
    parts, dus, dps = make_steps(TRUE, k=3, gen=gen)
    for p, u, q in zip(old_parts + parts, old_du + dus, old_dp + dps, strict=True):
        nu = est.update(p, u, q)
    assert float((nu - TRUE).abs().max()) < 1e-4
    # a step with (almost) no motion and garbage dp is skipped for that scene only
    p, u, q = make_steps(torch.full((3,), 0.0, dtype=torch.float64), k=1, gen=gen)
    u, q = u[0].clone(), q[0].clone()
    u[1] *= 1e-9
    q[1] = 1e3 * torch.randn(q[1].shape, generator=gen, dtype=torch.float64)
    nu2 = est.update(p[0], u, q)
    assert est.history[-1]["used"].tolist() == [True, False, True]
    assert abs(nu2[1].item() - TRUE[1].item()) < 1e-4
    # a relatively tiny motion is skipped too
    est2 = PoissonEstimator(min_relative_motion=0.1)
    est2.update(parts[0], dus[0], dps[0])
    est2.update(parts[1], dus[1] * 1e-3, dps[1] * 1e-3)
    assert not bool(est2.history[-1]["used"].any())
    est.reset()
    assert est.history == [] and est.nu.shape == (1,)


def _data_term(parts, dus, dps, nu, scale):
    """The window's normalised data term written out here (least-squares gain per scene)."""
    preds = [(p.jacobian(nu) @ u[..., None])[..., 0] for p, u in zip(parts, dus, strict=True)]
    if scale:
        s = sum((q * d).sum(-1) for q, d in zip(preds, dps, strict=True)) / sum(
            (q * q).sum(-1) for q in preds)
    else:
        s = torch.ones(dus[0].shape[0], dtype=torch.float64)
    res = sum(((d - s[:, None] * q) ** 2).sum(-1) for q, d in zip(preds, dps, strict=True))
    return res / sum((d**2).sum(-1) for d in dps), s


@pytest.mark.parametrize("scale", [False, True])
def test_profile_is_the_data_term_and_bottoms_out_at_the_truth(scale):
    gen = torch.Generator().manual_seed(11)
    parts, dus, dps = make_steps(TRUE, k=4, gen=gen, noise=0.02, gain=1.7 if scale else 1.0)
    est = PoissonEstimator(estimate_scale=scale, surrogate=None)
    for p, u, q in zip(parts, dus, dps, strict=True):
        est.update(p, u, q)
    grid, objective, gain = est.profile(41)
    assert grid.shape == (41,) and objective.shape == gain.shape == (41, 3)
    torch.testing.assert_close(grid[[0, -1]], torch.tensor([0.0, 0.4999], dtype=torch.float64))
    for i in (0, 17, 40):
        want, s = _data_term(parts, dus, dps, grid[i].expand(3), scale)
        torch.testing.assert_close(objective[i], want, rtol=1e-10, atol=1e-14)
        torch.testing.assert_close(gain[i], s, rtol=1e-10, atol=1e-14)
    # the grid's best point is the grid point nearest the truth (2 % noise), and the
    # estimate's objective is the profile's minimum up to the grid's spacing
    best = grid[objective.argmin(0)]
    assert float((best - TRUE).abs().max()) <= 0.5 * float(grid[1] - grid[0]) + 0.01
    assert bool((est.history[-1]["objective"] <= objective.min(0).values + 1e-12).all())
    # explicit values; the surrogate (the estimator's default) agrees with the exact term
    _, at_truth, _ = est.profile(TRUE[:1])
    assert at_truth.shape == (1, 3)
    fast = PoissonEstimator(estimate_scale=scale)
    for p, u, q in zip(parts, dus, dps, strict=True):
        fast.update(p, u, q)
    torch.testing.assert_close(fast.profile(41)[1], objective, rtol=1e-5, atol=1e-9)


def test_profile_errors():
    est = PoissonEstimator()
    with pytest.raises(ShapeError, match="no accepted step"):
        est.profile()
    parts, dus, dps = make_steps(TRUE, k=1, gen=torch.Generator().manual_seed(12))
    est.update(parts[0], dus[0], dps[0])
    with pytest.raises(ShapeError, match="bounds"):
        est.profile(torch.tensor([0.2, 0.6]))
    with pytest.raises(ShapeError, match="at least 2"):
        est.profile(1)


class RawNu(nn.Module):
    def __init__(self, nu):
        super().__init__()
        self.raw = nn.Parameter(torch.logit(2 * torch.as_tensor(nu, dtype=torch.float64)))

    @property
    def nu(self):
        return 0.5 * torch.sigmoid(self.raw)


@pytest.mark.parametrize("method", ["golden", "gauss_newton"])
def test_writes_into_module_parameter(method):
    gen = torch.Generator().manual_seed(5)
    parts, dus, dps = make_steps(TRUE, k=3, gen=gen)
    scalar = nn.Sequential(RawNu(0.4))  # the estimator finds nu inside a wrapper module
    per_scene = RawNu(torch.full((3,), 0.4))
    for module in (scalar, per_scene):
        est = PoissonEstimator(module, method=method)
        for p, u, q in zip(parts, dus, dps, strict=True):
            est.update(p, u, q)
    torch.testing.assert_close(scalar[0].nu.detach(), TRUE.mean(), atol=1e-4, rtol=0)
    torch.testing.assert_close(per_scene.nu.detach(), TRUE, atol=1e-4, rtol=0)
    with pytest.raises(TypeError, match="nu"):
        PoissonEstimator(nn.Linear(2, 2))


def test_errors():
    gen = torch.Generator().manual_seed(6)
    parts, dus, dps = make_steps(TRUE, k=2, gen=gen)
    with pytest.raises(ShapeError, match="steps"):
        estimate_nu(parts, dus, dps[:1])
    bad = dus[0].clone()
    bad[0, 0] = float("nan")
    with pytest.raises(ShapeError, match="finite"):
        estimate_nu(parts, [bad, dus[1]], dps)
    with pytest.raises(ShapeError, match="bounds"):
        estimate_nu(parts, dus, dps, bounds=(0.3, 0.6))
    with pytest.raises(ShapeError, match="method"):
        estimate_nu(parts, dus, dps, method="newton")
    with pytest.raises(ShapeError, match="jacobian"):
        estimate_nu(parts, [u[:, :8] for u in dus], dps)
    est = PoissonEstimator()
    est.update(parts[0], dus[0], dps[0])
    with pytest.raises(ShapeError, match="batch"):
        est.update(parts[1], dus[1][:2], dps[1][:2])


def _bem_or_skip():
    try:
        from torch_dwtbem.bem import BEM, Boundary
    except Exception as exc:  # pragma: no cover - the BEM is written in parallel
        pytest.skip(f"torch_dwtbem.bem not importable: {exc}")
    return BEM, Boundary


def test_with_real_bem():
    BEM, Boundary = _bem_or_skip()
    gen = torch.Generator().manual_seed(7)
    b, n = 2, 24
    true = torch.tensor([0.3, 0.45], dtype=torch.float64)
    t = 2 * math.pi * torch.arange(n, dtype=torch.float64) / n
    parts, dus, dps = [], [], []
    for k in range(3):  # the shape changes a little from step to step
        nodes = torch.stack([(130 + 10 * k) * torch.cos(t), (100 - 5 * k) * torch.sin(t)],
                            -1).expand(b, n, 2)
        grip = torch.tensor([[20.0, 10.0], [-30.0, 5.0], [0.0, -40.0]], dtype=torch.float64)
        p = BEM(0.4).precompute(Boundary.polyline(nodes.contiguous(), True),
                                grip.expand(b, 3, 2).contiguous())
        # a translation plus a smooth second-harmonic deformation, (B, N*2)
        du = (torch.randn(b, 1, 2, generator=gen, dtype=torch.float64)
              + 3 * torch.randn(b, 1, 2, generator=gen, dtype=torch.float64)
              * torch.stack([torch.cos(2 * t), torch.sin(2 * t)], -1)[None]).reshape(b, -1)
        dp = (p.jacobian(true) @ du[..., None])[..., 0]
        parts.append(p)
        dus.append(du)
        dps.append(dp)
    bem = BEM(torch.full((b,), 0.4, dtype=torch.float64))
    est = PoissonEstimator(bem)
    for p, u, q in zip(parts, dus, dps, strict=True):
        est.update(p, u, q)
    torch.testing.assert_close(est.nu, true, atol=1e-3, rtol=0)
    torch.testing.assert_close(bem.nu.detach(), true, atol=1e-3, rtol=0)
    # the estimator's Chebyshev surrogate reproduces the real A(nu) du
    nu_t = torch.tensor([0.05, 0.37], dtype=torch.float64)
    want = (parts[0].jacobian(nu_t) @ dus[0][..., None])[..., 0]
    got = est._entries[0][0](nu_t)
    torch.testing.assert_close(got, want, atol=1e-5 * float(want.abs().max()), rtol=0)


def test_steps_of_different_gripper_counts_are_refused():
    gen = torch.Generator().manual_seed(5)
    parts, dus, dps = make_steps(TRUE, k=2, gen=gen)
    with pytest.raises(ShapeError, match="same size"):
        estimate_nu(parts, dus, [dps[0], dps[1][:, :4]])


@pytest.mark.parametrize("surrogate", [12, None])
def test_group_updates_equal_scenes_alone(surrogate):
    """``update(..., scenes=, batch_size=)``: steps of groups of scenes (boundaries of their
    own size) feed only those scenes' windows; each scene ends where it ends alone. Bad
    group indices are refused."""
    gen = torch.Generator().manual_seed(3)
    true = torch.tensor([0.25, 0.32, 0.44], dtype=torch.float64)
    a0 = torch.randn(3, 6, 8, generator=gen, dtype=torch.float64)
    a1 = torch.randn(3, 6, 8, generator=gen, dtype=torch.float64)

    def fn_of(rows):
        return lambda nu: a0[rows] + (nu / (1 - nu)).reshape(-1, 1, 1) * a1[rows]

    groups = [[0, 1, 2], [0, 2], [1], [0, 2], [1], [0, 1, 2]]
    steps = []
    for g in groups:
        du = torch.randn(len(g), 8, generator=gen, dtype=torch.float64)
        steps.append((g, du, (fn_of(g)(true[g]) @ du[..., None])[..., 0]))
    est = PoissonEstimator(window=4, surrogate=surrogate)
    for g, du, dp in steps:
        if len(g) == 3:
            est.update(fn_of(g), du, dp)
        else:
            est.update(fn_of(g), du, dp, scenes=torch.tensor(g), batch_size=3)
    for b in range(3):
        alone = PoissonEstimator(window=4, surrogate=surrogate)
        for g, du, dp in steps:
            if b in g:
                i = g.index(b)
                alone.update(fn_of([b]), du[i:i + 1], dp[i:i + 1])
        torch.testing.assert_close(est.nu[b:b + 1], alone.nu, rtol=1e-9, atol=1e-12)
    torch.testing.assert_close(est.nu, true, atol=1e-3, rtol=0)
    du, dp = steps[1][1], steps[1][2]
    for bad in ([0, 0], [0, 3], [1]):
        with pytest.raises(ShapeError, match="scenes"):
            est.update(fn_of([0, 2]), du, dp, scenes=torch.tensor(bad), batch_size=3)
    with pytest.raises(ShapeError, match="batch_size"):
        est.update(fn_of([0, 2]), du, dp, scenes=torch.tensor([0, 2]))


def test_update_groups_equals_one_update_per_group():
    """``update_groups``: the groups' steps of one control step at once give the estimates of
    one ``update`` per group (one re-estimate instead of one per group)."""
    gen = torch.Generator().manual_seed(4)
    true = torch.tensor([0.21, 0.3, 0.41, 0.36], dtype=torch.float64)
    a0 = torch.randn(4, 6, 8, generator=gen, dtype=torch.float64)
    a1 = torch.randn(4, 6, 8, generator=gen, dtype=torch.float64)

    def fn_of(rows):
        return lambda nu: a0[rows] + (nu / (1 - nu)).reshape(-1, 1, 1) * a1[rows]

    one, many = PoissonEstimator(window=3), PoissonEstimator(window=3)
    for k in range(5):
        groups = [[0, 1, 2, 3]] if k == 0 else [[0, 3], [2], [1]]
        steps = []
        for g in groups:
            du = torch.randn(len(g), 8, generator=gen, dtype=torch.float64)
            dp = (fn_of(g)(true[g]) @ du[..., None])[..., 0]
            steps.append((fn_of(g), du, dp, torch.tensor(g)))
            one.update(fn_of(g), du, dp, scenes=torch.tensor(g), batch_size=4)
        many.update_groups(steps, 4)
        torch.testing.assert_close(many.nu, one.nu, rtol=1e-12, atol=1e-14)
        assert bool((many.history[-1]["used"] == torch.stack(
            [h["used"] for h in one.history[-len(groups):]]).any(0)).all())
    torch.testing.assert_close(many.nu, true, atol=1e-3, rtol=0)
    # a whole-batch step (scenes None) is taken as by update
    du = torch.randn(4, 8, generator=gen, dtype=torch.float64)
    dp = (fn_of([0, 1, 2, 3])(true) @ du[..., None])[..., 0]
    one.update(fn_of([0, 1, 2, 3]), du, dp)
    many.update_groups([(fn_of([0, 1, 2, 3]), du, dp, None)], 4)
    torch.testing.assert_close(many.nu, one.nu, rtol=1e-12, atol=1e-14)
    with pytest.raises(ShapeError, match="steps"):
        many.update_groups([], 4)


def _rigid_scene(BEM, Boundary, b):
    """A closed ellipse (32 nodes) and 3 interior points; du = dp = one rigid translation,
    which A(nu) reproduces for every nu."""
    th = torch.arange(32, dtype=torch.float64) * (2 * math.pi / 32)
    ring = torch.stack([40 * th.cos(), 25 * th.sin()], -1)[None]
    pts = torch.tensor([[[0.0, 0.0], [10.0, 5.0], [-5.0, 8.0]]], dtype=torch.float64)
    bem = BEM(torch.full((b,), 0.4, dtype=torch.float64))
    parts = bem.precompute(Boundary.polyline(ring.expand(b, -1, -1), True),
                           pts.expand(b, -1, -1))
    t = torch.tensor([1.0, -0.5], dtype=torch.float64)
    return bem, parts, t.expand(b, 32, 2), t.expand(b, 3, 2)


def test_flat_objective_keeps_the_previous_estimate():
    """A window without information on nu (a rigid translation): the objective is flat up
    to round-off, so the golden search's minimiser was round-off too (0.03, 0.19, 0.12 for
    one scene, 0.03, 0.06, 0.12 for three); now nu stays where it was, for any batch."""
    BEM, Boundary = _bem_or_skip()
    got = []
    for b in (1, 3):
        bem, parts, du, dp = _rigid_scene(BEM, Boundary, b)
        est = PoissonEstimator(bem)
        for _ in range(3):
            est.update(parts, du, dp)
            torch.testing.assert_close(est.nu, torch.full((b,), 0.4, dtype=torch.float64),
                                       rtol=0, atol=1e-12)
            assert est.history[-1]["used"].all()
            assert not est.history[-1]["informative"].any()
        torch.testing.assert_close(bem.nu.detach(), torch.full((b,), 0.4, dtype=torch.float64),
                                   rtol=0, atol=1e-12)
        got.append(est.nu)
    assert torch.equal(got[1], got[0].expand(3))


def test_flat_scene_keeps_initial_and_fits_the_scale_there():
    """In a batch, a scene whose A(nu) du does not depend on nu keeps ``initial`` and gets
    the least-squares gain there; the other scene is estimated as without the flat test."""
    gen = torch.Generator().manual_seed(9)
    true = torch.tensor([0.3, 0.2], dtype=torch.float64)
    parts, dus, dps = make_steps(true, k=4, gen=gen, gain=2.0)
    for p in parts:
        p.a1[1] = 0.0  # scene 1: A(nu) = A0 for every nu
    dps = [2.0 * (p.jacobian(true) @ u[..., None])[..., 0] for p, u in zip(parts, dus,
                                                                             strict=True)]
    initial = torch.tensor([0.35, 0.27], dtype=torch.float64)
    for method in ("golden", "gauss_newton"):
        res = estimate_nu(parts, dus, dps, estimate_scale=True, initial=initial, method=method)
        off = estimate_nu(parts, dus, dps, estimate_scale=True, initial=initial, method=method,
                          flat_tolerance=0.0)
        assert res.informative.tolist() == [True, False]
        assert off.informative.tolist() == [True, True]
        assert res.nu[1].item() == 0.27
        assert abs(res.nu[0].item() - 0.3) < 1e-4 and res.nu[0] == off.nu[0]
        torch.testing.assert_close(res.scale, torch.full((2,), 2.0, dtype=torch.float64),
                                   rtol=0, atol=1e-6)
    with pytest.raises(ShapeError, match="flat_tolerance"):
        estimate_nu(parts, dus, dps, flat_tolerance=-1.0)


def test_informative_problem_is_unaffected_by_the_flat_test():
    """The docstring example of estimate_nu: informative everywhere, and bit for bit the
    estimate with the flat test disabled."""
    a0 = torch.randn(2, 6, 8, generator=torch.Generator().manual_seed(10), dtype=torch.float64)
    a1 = torch.randn(2, 6, 8, generator=torch.Generator().manual_seed(11), dtype=torch.float64)

    def fn(nu):
        return a0 + (nu / (1 - nu))[:, None, None] * a1

    gen = torch.Generator().manual_seed(12)
    du = [torch.randn(2, 8, generator=gen, dtype=torch.float64) for _ in range(3)]
    true = torch.tensor([0.3, 0.45], dtype=torch.float64)
    dp = [(fn(true) @ u[..., None])[..., 0] for u in du]
    res = estimate_nu(fn, du, dp)
    off = estimate_nu(fn, du, dp, flat_tolerance=0.0)
    assert res.informative.all()
    assert float((res.nu - true).abs().max()) < 1e-4
    for x, y in zip(res[:4], off[:4], strict=True):
        assert torch.equal(x, y)


@pytest.mark.parametrize("surrogate", [12, None])
def test_dp_of_the_wrong_width_is_named(surrogate):
    """dp narrower than the Jacobian's rows: a ShapeError naming dp and the width (not an
    einsum error), and the window is left as it was."""
    BEM, Boundary = _bem_or_skip()
    _, parts, du, dp = _rigid_scene(BEM, Boundary, 1)
    du = du + 0.1 * torch.randn(du.shape, generator=torch.Generator().manual_seed(0),
                                dtype=torch.float64)
    est = PoissonEstimator(BEM(0.3), surrogate=surrogate)
    with pytest.raises(ShapeError, match=r"dp: expected \(1, 6\).*got \(1, 4\)"):
        est.update(parts, du, dp.reshape(1, -1)[:, :4])
    assert est._entries == []
    est.update(parts, du, (parts.jacobian(0.3) @ du.reshape(1, -1, 1))[..., 0])
    assert est.history[-1]["used"].all()


def test_dp_width_of_a_callable_source_is_named():
    gen = torch.Generator().manual_seed(13)
    parts, dus, dps = make_steps(TRUE, k=2, gen=gen)
    est = PoissonEstimator()  # a surrogate of a callable: its width is the surrogate's
    with pytest.raises(ShapeError, match=r"dp: expected \(3, 6\)"):
        est.update(parts[0], dus[0], dps[0][:, :4])
    exact = PoissonEstimator(surrogate=None)  # exact: the width of the window's steps
    exact.update(parts[0], dus[0], dps[0])
    with pytest.raises(ShapeError, match=r"dp: expected \(3, 6\)"):
        exact.update(parts[1], dus[1], dps[1][:, :4])
    preds = [ChebyshevPrediction(p, u, (0.0, 0.4999), 8) for p, u in zip(parts, dus,
                                                                         strict=True)]
    with pytest.raises(ShapeError, match=r"dp_list\[0\]: expected \(3, 6\)"):
        estimate_nu(preds, dus, [q[:, :4] for q in dps])


@pytest.mark.parametrize("kwargs, name", [
    (dict(bounds=(0.0, 0.6)), "bounds"),
    (dict(bounds=(0.3, 0.2)), "bounds"),
    (dict(bounds=(-0.1, 0.3)), "bounds"),
    (dict(bounds=0.3), "bounds"),
    (dict(prior=0.9), "prior"),
    (dict(prior=-0.1), "prior"),
    (dict(prior=torch.tensor([0.3, 0.5])), "prior"),
    (dict(prior="0.3"), "prior"),
    (dict(iterations=0), "iterations"),
    (dict(iterations=2.5), "iterations"),
    (dict(surrogate=1), "surrogate"),
    (dict(surrogate=8.0), "surrogate"),
    (dict(flat_tolerance=-1e-9), "flat_tolerance"),
])
def test_estimator_options_are_checked_at_construction(kwargs, name):
    with pytest.raises(ShapeError, match=name):
        PoissonEstimator(**kwargs)


def test_estimator_accepts_valid_priors():
    est = PoissonEstimator(prior=torch.tensor([0.0, 0.3, 0.4999]), bounds=(0.1, 0.45))
    assert est.bounds == (0.1, 0.45)
    PoissonEstimator(prior=0.25, iterations=1, surrogate=2)


@pytest.mark.parametrize("how", ["set", "load_state_dict"])
def test_a_set_or_loaded_nu_is_the_estimate_from_then_on(how):
    """Scenes the next steps carry no data on keep a nu set or loaded into the BEM (before,
    they got the construction-time nu written back)."""
    BEM, _ = _bem_or_skip()
    gen = torch.Generator().manual_seed(21)
    parts, dus, dps = make_steps(TRUE, k=3, gen=gen)
    bem = BEM(torch.full((3,), 0.4, dtype=torch.float64))
    est = PoissonEstimator(bem)
    if how == "set":
        bem.nu = torch.tensor([0.3, 0.25, 0.2], dtype=torch.float64)
    else:
        bem.load_state_dict(BEM(torch.tensor([0.3, 0.25, 0.2], dtype=torch.float64)).state_dict())
    want = bem.nu.detach().clone()
    torch.testing.assert_close(est.nu, want)
    for p, u, q in zip(parts, dus, dps, strict=True):
        q = q.clone()
        q[1:] = 0  # only scene 0 moves
        est.update(p, u, q)
    nu = bem.nu.detach()
    torch.testing.assert_close(nu[1:], want[1:], rtol=0, atol=1e-12)
    torch.testing.assert_close(nu[0], TRUE[0], atol=1e-4, rtol=0)  # scene 0 is estimated
    # a later change from outside is followed too; the estimator's own writes are not
    # mistaken for one (scene 2 keeps what was set, through more steps)
    bem.nu = torch.tensor([0.3, 0.1, 0.05], dtype=torch.float64)
    est.update(parts[0], dus[0], torch.zeros_like(dps[0]))
    torch.testing.assert_close(bem.nu.detach()[1:], torch.tensor([0.1, 0.05], dtype=torch.float64),
                               rtol=0, atol=1e-12)


@pytest.mark.parametrize("kwargs, name", [
    (dict(initial=float("nan")), "initial"),
    (dict(initial=0.9), "initial"),
    (dict(beta=float("nan")), "beta"),
    (dict(beta=float("inf")), "beta"),
    (dict(min_motion=float("nan")), "min_motion"),
    (dict(window=True), "window"),
])
def test_estimator_non_finite_options_are_refused(kwargs, name):
    with pytest.raises(ShapeError, match=name):
        PoissonEstimator(**kwargs)


def test_a_replaced_nu_parameter_is_found_again():
    """The nu slot is kept per module; a parameter replaced by a new one (as an optimiser
    setup might) is searched again, so the estimate goes into the module's current one."""
    BEM, _ = _bem_or_skip()
    gen = torch.Generator().manual_seed(22)
    parts, dus, dps = make_steps(TRUE, k=3, gen=gen)
    bem = BEM(torch.full((3,), 0.4, dtype=torch.float64))
    est = PoissonEstimator(bem)
    est.update(parts[0], dus[0], dps[0])
    bem.raw_nu = nn.Parameter(torch.zeros(3, dtype=torch.float64))  # nu = 0.25
    for p, u, q in zip(parts[1:], dus[1:], dps[1:], strict=True):
        est.update(p, u, q)
    torch.testing.assert_close(bem.nu.detach(), est.nu, rtol=0, atol=1e-9)
    assert not torch.equal(bem.raw_nu.detach(), torch.zeros(3, dtype=torch.float64))


def test_estimate_nu_checks_what_the_estimator_checks():
    """estimate_nu took iterations=0 (the coarse grid's midpoint came back), a prior or an
    initial of 0.7, NaN beta; float32 motions failed against float64 parts in a matmul; the
    estimator's wrong du width gave a raw matmul error; its float32 initial leaked 6e-9."""
    from torch_dwtbem import BEM
    from torch_dwtbem.bem import Boundary

    D = torch.float64
    gen = torch.Generator().manual_seed(3)
    b, n = 2, 32
    t = 2 * math.pi * torch.arange(n, dtype=D) / n
    true = torch.tensor([0.2, 0.35], dtype=D)
    grip = torch.tensor([[20.0, 10.0], [-30.0, 5.0], [0.0, -40.0]], dtype=D)
    nodes = torch.stack([130 * torch.cos(t), 100 * torch.sin(t)], -1).expand(b, n, 2)
    P = BEM(0.4).precompute(Boundary.polyline(nodes.contiguous(), True),
                            grip.expand(b, 3, 2).contiguous())
    du = (torch.randn(b, n, 2, generator=gen, dtype=D)).reshape(b, -1)
    dp = (P.jacobian(true) @ du[..., None])[..., 0]
    for kw, msg in ((dict(iterations=0), "iterations: expected an int >= 1"),
                    (dict(prior=0.7), r"prior: expected nu in \[0, 0\.5\)"),
                    (dict(initial=0.7), r"initial: expected nu in \[0, 0\.5\)"),
                    (dict(beta=float("nan")), "beta: expected a number >= 0")):
        with pytest.raises(ShapeError, match=msg):
            estimate_nu(P, [du], [dp], **kw)
    got = estimate_nu(P, [du.float()], [dp.float()]).nu
    torch.testing.assert_close(got, true, rtol=0, atol=1e-5)
    est = PoissonEstimator(initial=0.4)
    assert est.nu.dtype == D and float(est.nu[0]) == 0.4
    assert float(PoissonEstimator(initial=0.45, bounds=(0.0, 0.3)).nu[0]) == 0.3
    with pytest.raises(ShapeError, match=r"du: expected \(2, 64\) \(the nodal displacements"):
        est.update(P, du[:, :10], dp)


def test_estimator_names_a_bad_prior_or_parts():
    """A (3,) prior for 2 scenes was accepted and failed at the first update with a torch
    expand error; parts=None gave "'NoneType' object is not callable"."""
    from torch_dwtbem.bem import BEM, Boundary

    th = torch.arange(16, dtype=torch.float64) * (2 * math.pi / 16)
    ring = torch.stack([40 * th.cos(), 30 * th.sin()], -1)[None].expand(2, -1, -1)
    pts = torch.tensor([[[1.0, 2.0]]], dtype=torch.float64).expand(2, -1, -1)
    parts = BEM().precompute(Boundary.polyline(ring, True), pts)
    du, dp = torch.ones(2, 32, dtype=torch.float64), torch.ones(2, 2, dtype=torch.float64)
    est = PoissonEstimator(BEM(nu=0.4), prior=torch.tensor([0.3, 0.3, 0.3]))
    with pytest.raises(ShapeError, match=r"prior: expected a float or \(B,\) = \(2,\), got \(3,\)"):
        est.update(parts, du, dp)
    assert not est._entries  # the refused step did not enter the window
    with pytest.raises(ShapeError, match="parts: expected JacobianParts"):
        PoissonEstimator(BEM(nu=0.4)).update(None, du, dp)


def test_a_servo_given_its_own_estimator_keeps_its_nu():
    """Found by a control user's audit: ShapeServo(nu=0.2, estimator=PoissonEstimator(...))
    started the estimator (and its prior) from `initial`'s 0.4, and the first step without
    information on nu wrote 0.4 into the BEM."""
    from torch_dwtbem import BEM, ShapeServo

    servo = ShapeServo(nu=0.2, estimator=PoissonEstimator(estimate_scale=True))
    assert float(servo.estimator.nu[0]) == pytest.approx(0.2)
    # an estimator that has seen data keeps its own state when attached elsewhere
    used = PoissonEstimator(BEM(nu=0.3, learnable=False))
    used.attach(BEM(nu=0.1, learnable=False))
    assert float(used.nu[0]) == pytest.approx(0.1)  # (it follows a BEM's outside change)
    assert float(PoissonEstimator(initial=0.35).nu[0]) == pytest.approx(0.35)
