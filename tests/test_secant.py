"""SecantCorrection: the BEM law corrected by Broyden's rule (torch_dwtbem/secant.py)."""

from __future__ import annotations

import pytest
import torch

from torch_dwtbem._checks import ShapeError
from torch_dwtbem.secant import SecantCorrection, broyden_update, damped_solve

D = torch.float64


def _problem(seed=0, n=2, N=10, G=3, d=2):
    g = torch.Generator().manual_seed(seed)
    A = torch.randn(n, G * d, N * d, generator=g, dtype=D)
    du = torch.randn(n, N, d, generator=g, dtype=D)
    nodes = torch.randn(n, N, d, generator=g, dtype=D) * 50
    points = torch.randn(n, G, d, generator=g, dtype=D) * 10
    return A, du, nodes, points


def test_first_step_is_the_law():
    # no correction yet (D = 0) and no damping: the least-squares step of S = A^+ / K is K A du
    A, du, nodes, points = _problem()
    gain = torch.tensor([2.0, 0.5], dtype=D)
    corr = SecantCorrection(damping=0.0)
    corr.begin(2, "cpu")
    step = corr.step(2, torch.arange(2), A, du, nodes, points, gain)
    corr.end()
    want = gain[:, None] * (A @ du.reshape(2, -1, 1))[..., 0]
    torch.testing.assert_close(step.reshape(2, -1), want, rtol=1e-10, atol=1e-10)


def test_update_reproduces_the_measured_motion():
    A, du, nodes, points = _problem()
    gain = torch.ones(2, dtype=D)
    corr = SecantCorrection(damping=0.0)
    idx = torch.arange(2)
    corr.begin(2, "cpu")
    corr.step(2, idx, A, du, nodes, points, gain)
    corr.end()
    g = torch.Generator().manual_seed(1)
    dp = torch.randn(2, 3, 2, generator=g, dtype=D)
    ds = torch.randn(2, 10, 2, generator=g, dtype=D)
    corr.begin(2, "cpu")
    corr.step(2, idx, A, du, nodes + ds, points + dp, gain)
    corr.end()
    J = torch.linalg.pinv(A) + corr._state[2]["D"]
    torch.testing.assert_close((J @ dp.reshape(2, -1, 1))[..., 0], ds.reshape(2, -1))


def test_level_change_and_missing_step_start_again():
    A, du, nodes, points = _problem(n=1)
    corr = SecantCorrection()
    one, gain = torch.arange(1), torch.ones(1, dtype=D)
    for k in range(2):  # a real update at level 2
        corr.begin(1, "cpu")
        corr.step(2, one, A, du, nodes + k, points + k, gain)
        corr.end()
    assert float(corr._state[2]["D"].abs().max()) > 0
    corr.begin(1, "cpu")
    corr.end()  # the scene took no step (held): its next step starts again
    corr.begin(1, "cpu")
    s0 = corr.step(2, one, A, du, nodes + 5, points + 5, gain)
    corr.end()
    assert float(corr._state[2]["D"].abs().max()) == 0
    fresh = SecantCorrection()
    fresh.begin(1, "cpu")
    torch.testing.assert_close(s0, fresh.step(2, one, A, du, nodes + 5, points + 5, gain))


def test_hidden_rows_and_unusable_steps_are_not_updated():
    A, du, nodes, points = _problem(n=1)
    corr = SecantCorrection(damping=0.0)
    one, gain = torch.arange(1), torch.ones(1, dtype=D)
    seen = torch.ones(1, 10, dtype=torch.bool)
    seen[0, :4] = False
    corr.begin(1, "cpu")
    corr.step(2, one, A, du, nodes, points, gain)
    corr.end()
    corr.begin(1, "cpu")
    corr.step(2, one, A, du, nodes + 1.0, points + 1.0, gain, seen=seen)
    corr.end()
    Dm = corr._state[2]["D"][0].reshape(10, 2, -1)
    assert float(Dm[:4].abs().max()) == 0 and float(Dm[4:].abs().max()) > 0
    before = corr._state[2]["D"].clone()
    corr.begin(1, "cpu")
    corr.step(2, one, A, du, nodes + 3.0, points + 3.0, gain, usable=torch.tensor([False]))
    corr.end()
    torch.testing.assert_close(corr._state[2]["D"], before)
    # ... nor is the motion from the stand-in to the next observation: the scene starts again
    corr.begin(1, "cpu")
    corr.step(2, one, A, du, nodes + 4.0, points + 5.0, gain)
    corr.end()
    assert float(corr._state[2]["D"].abs().max()) == 0


def test_corrects_a_model_that_under_predicts_one_gripper():
    # a linear plant s = S q; the model's A is right except that it sees gripper 1's effect on
    # the boundary 10x too strongly (so it asks gripper 1 for a tenth of the motion it needs):
    # the plain law creeps, the corrected one converges
    torch.manual_seed(0)
    N, G, d = 16, 3, 2
    S = torch.randn(N * d, G * d, dtype=D)
    S_model = S.clone()
    S_model[:, 2:4] *= 10.0
    A = torch.linalg.pinv(S_model)[None]  # (1, G d, N d): the law's A = S_model^+
    q_goal = torch.randn(G * d, dtype=D) * 5
    s_goal = S @ q_goal

    def run(correct: bool, iters: int = 25) -> float:
        corr = SecantCorrection(damping=1e-6)
        q = torch.zeros(G * d, dtype=D)
        for _ in range(iters):
            s = S @ q
            du = (s_goal - s).reshape(1, N, d)
            if correct:
                corr.begin(1, "cpu")
                step = corr.step(1, torch.arange(1), A, du, s.reshape(1, N, d),
                                 q.reshape(1, G, d), torch.ones(1, dtype=D)).reshape(-1)
                corr.end()
            else:
                step = (A @ du.reshape(1, -1, 1)).reshape(-1)
            q = q + step
        return float((s_goal - S @ q).norm() / s_goal.norm())

    plain, corrected = run(False), run(True)
    assert plain > 0.01  # 0.9^25 of gripper 1's part is left
    assert corrected < 1e-6


def test_bad_options():
    with pytest.raises(ShapeError, match="damping"):
        SecantCorrection(damping=-1.0)
    with pytest.raises(ShapeError, match="min_motion"):
        SecantCorrection(min_motion=float("nan"))


def test_helpers_are_the_baselines():
    from torch_dwtbem import baselines

    assert baselines.broyden_update is broyden_update
    x, cond = damped_solve(torch.eye(3, dtype=D)[None], torch.ones(1, 3, dtype=D), 0.0)
    torch.testing.assert_close(x, torch.ones(1, 3, dtype=D))
    assert float(cond) == pytest.approx(1.0)


def test_numerically_rank_deficient_jacobian_reports_inf():
    """A DOF that did not move during exploration left a zero column: smin was round-off and
    the condition read ~3e16, not the documented inf."""
    J = torch.randn(2, 6, 4, dtype=D, generator=torch.Generator().manual_seed(0))
    J[:, :, 2] = 0.0
    J[1, :, 2] = 1e-17 * J[1, :, 0]  # round-off, not a direction
    _, cond = damped_solve(J, torch.ones(2, 6, dtype=D), 1e-3)
    assert bool(torch.isinf(cond).all())
    _, cond = damped_solve(J[:, :, [0, 1, 3]], torch.ones(2, 6, dtype=D), 1e-3)
    assert bool(torch.isfinite(cond).all())
