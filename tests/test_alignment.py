"""Tests for torch_dwtbem.alignment (method.md section 4).

References: contours built analytically with a known shift / rotation / scale / translation,
a brute-force (loop over shifts, numpy) NCC, analytic band-limited shifts, finite differences.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from conftest import tolerance
from scipy.spatial.transform import Rotation

from torch_dwtbem._checks import ShapeError
from torch_dwtbem.alignment import (
    Aligner,
    Alignment,
    align,
    align_contours,
    fourier_shift,
    kabsch,
    ncc,
    procrustes,
    shift_mask,
)
from torch_dwtbem.alignment.contours import _shift_scores

try:
    from torch_dwtbem.signals import ShapeSignal
except ImportError:  # pragma: no cover - signals is written in parallel
    ShapeSignal = None

N = 256


def bumpy(t: torch.Tensor) -> torch.Tensor:
    """An irregular closed curve (ellipse with bumps), radius ~150-300 px: (..., 2)."""
    r = 200 + 25 * torch.cos(3 * t + 0.3) + 15 * torch.sin(5 * t) + 8 * torch.cos(7 * t + 1.0)
    return torch.stack([1.3 * r * torch.cos(t), 0.8 * r * torch.sin(t)], -1) + torch.tensor(
        [640.0, 360.0], dtype=t.dtype
    )


def rot2(angle: torch.Tensor) -> torch.Tensor:
    c, s = torch.cos(angle), torch.sin(angle)
    return torch.stack([torch.stack([c, -s], -1), torch.stack([s, c], -1)], -2)


def make_pair(shift, angle, scale, trans, n=N, noise=0.0, gen=None):
    """current, target (B, n, 2) with target[m] = scale R current[m + shift] + trans exactly."""
    dt = shift.dtype
    m = torch.arange(n, dtype=dt)
    target = bumpy(2 * math.pi * m / n).expand(shift.shape[0], n, 2).clone()
    moved = bumpy(2 * math.pi * (m[None] - shift[:, None]) / n)  # target-frame, index-shifted
    current = ((moved - trans[:, None]) @ rot2(angle)) / scale[:, None, None]
    if noise:
        current = current + noise * torch.randn(current.shape, generator=gen, dtype=dt)
        target = target + noise * torch.randn(target.shape, generator=gen, dtype=dt)
    return current, target


def occlusion(b, n, frac, gen):
    w = torch.ones(b, n, dtype=torch.float64)
    start = torch.randint(0, n, (b,), generator=gen)
    for i in range(b):
        w[i, (start[i] + torch.arange(int(round(frac * n)))) % n] = 0
    return w


def wrap(x, period):
    return torch.remainder(x + period / 2, period) - period / 2


# ------------------------------------------------------------------ the criterion


def test_contour_recovery_under_occlusion_and_noise(device, dtype):
    """Known shift, any rotation (incl. > 90 deg), scale: within 0.5 sample, 0.5 deg, 0.5 %."""
    gen = torch.Generator().manual_seed(1)
    b = 12
    shift = torch.rand(b, generator=gen, dtype=torch.float64) * N
    angle = torch.tensor([0.0, 0.3, -0.6, 1.7, -1.7, 2.5, -2.5, 3.1, -3.1, 0.05, 1.0, -2.0],
                         dtype=torch.float64)
    scale = 0.8 + 0.45 * torch.rand(b, generator=gen, dtype=torch.float64)
    trans = 50 * torch.randn(b, 2, generator=gen, dtype=torch.float64)
    current, target = make_pair(shift, angle, scale, trans, noise=0.5, gen=gen)
    w = occlusion(b, N, 0.4, gen)
    res = align_contours(current.to(device, dtype), target.to(device, dtype), w.to(device, dtype))
    assert res.shift.dtype == dtype and res.shift.device.type == device.type
    err_shift = wrap(res.shift.double().cpu() - shift, N).abs()
    err_angle = wrap(res.angle.double().cpu() - angle, 2 * math.pi).abs() * 180 / math.pi
    err_scale = (res.scale.double().cpu() / scale - 1).abs()
    assert float(err_shift.max()) < 0.5
    assert float(err_angle.max()) < 0.5
    assert float(err_scale.max()) < 0.005
    # translation consistent with the recovered pose (noise ~0.5 px)
    assert float((res.translation.double().cpu() - trans).abs().max()) < 3.0
    assert float(res.correlation.min()) > 0.99


def test_contour_occlusion_on_target_side():
    gen = torch.Generator().manual_seed(2)
    b = 4
    shift = torch.tensor([10.25, 100.5, 200.75, 3.0], dtype=torch.float64)
    angle = torch.tensor([2.0, -2.9, 0.5, 1.5], dtype=torch.float64)
    scale = torch.tensor([1.2, 0.85, 1.0, 1.05], dtype=torch.float64)
    trans = torch.zeros(b, 2, dtype=torch.float64)
    current, target = make_pair(shift, angle, scale, trans, noise=0.5, gen=gen)
    res = align_contours(current, target, occlusion(b, N, 0.2, gen),
                         target_weights=occlusion(b, N, 0.2, gen))
    assert float(wrap(res.shift - shift, N).abs().max()) < 0.5
    assert float(wrap(res.angle - angle, 2 * math.pi).abs().max()) < math.radians(0.5)
    assert float((res.scale / scale - 1).abs().max()) < 0.005


def test_contour_noise_free_is_exact():
    shift = torch.tensor([0.0, 17.3, 255.6], dtype=torch.float64)
    angle = torch.tensor([0.2, 3.0, -1.2], dtype=torch.float64)
    scale = torch.tensor([1.0, 0.7, 1.4], dtype=torch.float64)
    trans = torch.tensor([[0.0, 0.0], [10.0, -20.0], [-300.0, 5.0]], dtype=torch.float64)
    current, target = make_pair(shift, angle, scale, trans)
    res = align_contours(current, target)
    torch.testing.assert_close(wrap(res.shift - shift, N), torch.zeros(3, dtype=torch.float64),
                               atol=1e-8, rtol=0)
    torch.testing.assert_close(res.angle, angle, atol=1e-9, rtol=0)
    torch.testing.assert_close(res.scale, scale, atol=1e-9, rtol=0)
    torch.testing.assert_close(res.translation, trans, atol=1e-6, rtol=0)
    assert float(res.residual.max()) < 1e-6
    # the transform reproduces the target
    moved = fourier_shift(current.transpose(1, 2), res.shift)
    out = res.scale[:, None, None] * (res.rotation @ moved) + res.translation[..., None]
    torch.testing.assert_close(out.transpose(1, 2), target, atol=1e-6, rtol=0)


def test_without_scale_and_integer_search():
    shift = torch.tensor([40.0, 7.0], dtype=torch.float64)
    angle = torch.tensor([-2.2, 0.4], dtype=torch.float64)
    scale = torch.ones(2, dtype=torch.float64)
    trans = torch.zeros(2, 2, dtype=torch.float64)
    current, target = make_pair(shift, angle, scale, trans)
    res = align_contours(current * 1.0, target, allow_scale=False, refine=False)
    torch.testing.assert_close(res.shift, shift)
    torch.testing.assert_close(res.scale, scale)
    torch.testing.assert_close(res.angle, angle)


def brute_scores(zc, wc, zt, wt):
    """Independent loop over shifts: centred weighted |NCC|^2 (numpy)."""
    zc, wc, zt, wt = (np.asarray(x) for x in (zc, wc, zt, wt))
    n = zc.shape[-1]
    out = np.zeros(n)
    for k in range(n):
        w = wt * np.roll(wc, -k)
        y = np.roll(zc, -k)
        a = zt - (w * zt).sum() / w.sum()
        y = y - (w * y).sum() / w.sum()
        p = (w * np.conj(y) * a).sum()
        out[k] = abs(p) ** 2 / ((w * abs(a) ** 2).sum() * (w * abs(y) ** 2).sum())
    return out


def test_shift_scores_match_brute_force():
    gen = torch.Generator().manual_seed(3)
    n = 32
    zc = torch.randn(n, generator=gen, dtype=torch.complex128)
    zt = torch.randn(n, generator=gen, dtype=torch.complex128)
    wc = torch.rand(n, generator=gen, dtype=torch.float64)
    wt = torch.rand(n, generator=gen, dtype=torch.float64)
    got = _shift_scores(zc[None], wc[None], zt[None], wt[None], min_overlap=0.0)[0]
    np.testing.assert_allclose(got.numpy(), brute_scores(zc, wc, zt, wt), rtol=1e-10, atol=1e-12)


def test_coarse_to_fine_agrees_with_full_search():
    gen = torch.Generator().manual_seed(4)
    b = 16
    shift = torch.rand(b, generator=gen, dtype=torch.float64) * N
    angle = (torch.rand(b, generator=gen, dtype=torch.float64) * 2 - 1) * math.pi
    scale = torch.ones(b, dtype=torch.float64)
    current, target = make_pair(shift, angle, scale, torch.zeros(b, 2, dtype=torch.float64),
                                noise=0.5, gen=gen)
    w = occlusion(b, N, 0.4, gen)
    coarse = align_contours(current, target, w, levels=3, refine=False)
    full = align_contours(current, target, w, levels=0, refine=False)
    torch.testing.assert_close(coarse.shift, full.shift)


def test_batch_equals_loop():
    gen = torch.Generator().manual_seed(5)
    b = 3
    shift = torch.rand(b, generator=gen, dtype=torch.float64) * N
    angle = torch.tensor([1.0, -2.0, 3.0], dtype=torch.float64)
    current, target = make_pair(shift, angle, torch.ones(b, dtype=torch.float64),
                                torch.zeros(b, 2, dtype=torch.float64), noise=0.3, gen=gen)
    w = occlusion(b, N, 0.3, gen)
    res = align_contours(current, target, w)
    for i in range(b):
        one = align_contours(current[i : i + 1], target[i : i + 1], w[i : i + 1])
        for a, c in zip(res, one, strict=True):
            torch.testing.assert_close(a[i : i + 1], c, **tolerance(torch.float64, 1e3))


def test_shift_gradient_matches_finite_differences():
    shift = torch.tensor([12.3], dtype=torch.float64)
    current, target = make_pair(shift, torch.tensor([0.7], dtype=torch.float64),
                                torch.tensor([1.1], dtype=torch.float64),
                                torch.zeros(1, 2, dtype=torch.float64))
    x = current.clone().requires_grad_(True)
    res = align_contours(x, target)
    loss = res.shift.sum() + res.angle.sum() + res.scale.sum()
    (grad,) = torch.autograd.grad(loss, x)
    eps = 1e-5
    for idx in [(0, 3, 0), (0, 100, 1), (0, 200, 0)]:
        d = torch.zeros_like(current)
        d[idx] = eps
        rp, rm = align_contours(current + d, target), align_contours(current - d, target)
        fd = ((rp.shift + rp.angle + rp.scale) - (rm.shift + rm.angle + rm.scale)).item() / (
            2 * eps)
        assert abs(grad[idx].item() - fd) < 1e-6 + 1e-4 * abs(fd)


# ------------------------------------------------------------------ fourier shift and masks


def test_fourier_shift_against_analytic():
    n = 64
    m = torch.arange(n, dtype=torch.float64)
    s = torch.tensor([0.37, -5.5, 3.0], dtype=torch.float64)

    def sig(t):  # band-limited (harmonics <= 5), real
        return torch.stack([torch.cos(2 * math.pi * 3 * t / n) + 0.5 * torch.sin(
            2 * math.pi * 5 * t / n), torch.sin(2 * math.pi * t / n)], -2)

    x = sig(m).expand(3, 2, n)
    want = sig(m[None] + s[:, None])
    torch.testing.assert_close(fourier_shift(x, s), want, atol=1e-12, rtol=0)
    # derivative with respect to the shift
    h = 1e-6
    fd = (fourier_shift(x, s + h) - fourier_shift(x, s - h)) / (2 * h)
    torch.testing.assert_close(fourier_shift(x, s, order=1), fd, atol=1e-7, rtol=0)
    # integer shifts of any signal are rolls
    y = torch.randn(1, 2, n, dtype=torch.float64)
    torch.testing.assert_close(fourier_shift(y, torch.tensor([7.0], dtype=torch.float64)),
                               y.roll(-7, -1))


def test_shift_mask():
    mask = torch.tensor([[1, 1, 0, 1, 1, 1, 1, 1]], dtype=torch.bool)
    # integer shift = roll
    assert torch.equal(shift_mask(mask, torch.tensor([2.0])), mask.roll(-2, -1))
    # fractional: observed only if both neighbours are
    got = shift_mask(mask, torch.tensor([0.5]))
    want = mask & mask.roll(-1, -1)
    assert torch.equal(got, want)
    got = shift_mask(mask, torch.tensor([-0.5]))
    assert torch.equal(got, mask.roll(1, -1) & mask)


# ------------------------------------------------------------------ Procrustes / Kabsch / NCC


def test_procrustes_open_curve_with_mask(dtype):
    gen = torch.Generator().manual_seed(6)
    b, n = 3, 64
    t = torch.linspace(0, 1, n, dtype=torch.float64)
    curve = torch.stack([300 * t, 40 * torch.sin(5 * t) + 20 * t**2], -1).expand(b, n, 2)
    angle = torch.tensor([2.5, -1.0, 0.2], dtype=torch.float64)
    scale = torch.tensor([1.3, 0.9, 1.0], dtype=torch.float64)
    trans = torch.randn(b, 2, generator=gen, dtype=torch.float64) * 30
    target = scale[:, None, None] * curve @ rot2(angle).transpose(1, 2) + trans[:, None]
    current = curve.clone()
    w = torch.ones(b, n, dtype=torch.float64)
    w[:, 20:40] = 0
    current[:, 20:40] += 1000.0  # garbage where masked: must not matter
    res = procrustes(current.to(dtype), target.to(dtype), w.to(dtype))
    tol = tolerance(dtype, 1e3 if dtype == torch.float64 else 30)
    torch.testing.assert_close(res.scale, scale.to(dtype), **tol)
    torch.testing.assert_close(res.rotation, rot2(angle).to(dtype), **tol)
    torch.testing.assert_close(res.angle, angle.to(dtype), **tol)
    torch.testing.assert_close(res.translation, trans.to(dtype),
                               **tolerance(dtype, 1e4 if dtype == torch.float64 else 300))
    # the mask matters
    bad = procrustes(current.to(dtype), target.to(dtype))
    assert float((bad.scale.double() - scale).abs().max()) > 0.01


def test_kabsch_surface_grid_with_mask():
    gen = torch.Generator().manual_seed(7)
    b, h, w = 2, 8, 8
    u, v = torch.meshgrid(torch.linspace(-0.05, 0.05, h, dtype=torch.float64),
                          torch.linspace(-0.04, 0.04, w, dtype=torch.float64), indexing="ij")
    grid = torch.stack([u, v, 0.01 * torch.cos(30 * u) * torch.sin(20 * v)], -1).expand(b, h, w, 3)
    rots = torch.as_tensor(Rotation.from_rotvec([[0.3, -2.0, 0.5], [2.8, 0.1, 0.0]]).as_matrix())
    trans = torch.randn(b, 3, generator=gen, dtype=torch.float64) * 0.02
    target = grid @ rots[:, None].transpose(-1, -2) + trans[:, None, None]
    mask = torch.ones(b, h, w, dtype=torch.bool)
    mask[:, :3, :] = False
    current = grid.clone()
    current[:, :3] += 0.5
    res = kabsch(current, target, mask.to(torch.float64))
    torch.testing.assert_close(res.rotation, rots, atol=1e-10, rtol=0)
    torch.testing.assert_close(res.translation, trans, atol=1e-10, rtol=0)
    torch.testing.assert_close(res.scale, torch.ones(b, dtype=torch.float64))
    assert torch.allclose(torch.linalg.det(res.rotation), torch.ones(b, dtype=torch.float64))


def test_kabsch_det_fix():
    """A reflected-looking cross-covariance must still give a proper rotation."""
    gen = torch.Generator().manual_seed(8)
    x = torch.randn(1, 30, 3, generator=gen, dtype=torch.float64)
    y = x * torch.tensor([1.0, 1.0, -1.0], dtype=torch.float64)  # a mirror image
    res = kabsch(x, y)
    torch.testing.assert_close(torch.linalg.det(res.rotation), torch.ones(1, dtype=torch.float64))
    # the optimal proper rotation against a mirror: compare with an exhaustive check of
    # scipy's align_vectors (reference implementation of weighted Kabsch)
    ref, _ = Rotation.align_vectors(y[0].numpy() - y[0].numpy().mean(0),
                                    x[0].numpy() - x[0].numpy().mean(0))
    np.testing.assert_allclose(res.rotation[0].numpy(), ref.as_matrix(), atol=1e-8)


def test_procrustes_gradcheck():
    gen = torch.Generator().manual_seed(9)
    x = torch.randn(2, 10, 3, generator=gen, dtype=torch.float64, requires_grad=True)
    y = torch.randn(2, 10, 3, generator=gen, dtype=torch.float64)

    def f(a):
        r = procrustes(a, y)
        return r.rotation, r.scale, r.translation

    assert torch.autograd.gradcheck(f, (x,))


def test_ncc():
    gen = torch.Generator().manual_seed(10)
    a = torch.randn(2, 32, 2, generator=gen, dtype=torch.float64)
    torch.testing.assert_close(ncc(a, a), torch.ones(2, dtype=torch.float64))
    torch.testing.assert_close(ncc(a, 3 * a + 5), torch.ones(2, dtype=torch.float64))
    b = a + 0.3 * torch.randn(a.shape, generator=gen, dtype=torch.float64)
    assert bool((ncc(a, b) < 1).all())
    # reference: numpy corrcoef-like formula
    ac, bc = a[0] - a[0].mean(0), b[0] - b[0].mean(0)
    ref = (ac * bc).sum() / torch.sqrt((ac**2).sum() * (bc**2).sum())
    torch.testing.assert_close(ncc(a, b)[0], ref)
    # weights: differences where weight is zero do not count
    c = a.clone()
    c[:, :5] += 10
    w = torch.ones(2, 32, dtype=torch.float64)
    w[:, :5] = 0
    torch.testing.assert_close(ncc(a, c, w), torch.ones(2, dtype=torch.float64))
    assert bool((ncc(a, c) < 0.99).all())


# ------------------------------------------------------------------ errors


def test_errors():
    x = torch.randn(2, 64, 2, dtype=torch.float64)
    with pytest.raises(ShapeError, match="target"):
        align_contours(x, torch.randn(2, 32, 2, dtype=torch.float64))
    with pytest.raises(ShapeError, match="current"):
        align_contours(torch.randn(2, 64, 3, dtype=torch.float64), x)
    bad = x.clone()
    bad[0, 3, 1] = float("nan")
    with pytest.raises(ShapeError, match="finite"):
        align_contours(bad, x)
    w = torch.ones(2, 64, dtype=torch.float64)
    w[1] = 0
    with pytest.raises(ShapeError, match="masked"):
        align_contours(x, x, w)
    with pytest.raises(ShapeError, match="non-negative"):
        align_contours(x, x, -torch.ones(2, 64, dtype=torch.float64))
    with pytest.raises(ShapeError, match="weights"):
        align_contours(x, x, torch.ones(2, 63, dtype=torch.float64))
    with pytest.raises(ShapeError, match="masked"):
        procrustes(x, x, w)
    with pytest.raises(ShapeError):
        kabsch(torch.randn(2, 5, 4), torch.randn(2, 5, 4))
    with pytest.raises(ShapeError, match="shape"):
        ncc(x, x[:, :10])


# ------------------------------------------------------------------ signal level


needs_signals = pytest.mark.skipif(ShapeSignal is None, reason="signals.py not available")


def _outline(b, p=400, shift_points=0):
    t = 2 * math.pi * (torch.arange(p, dtype=torch.float64) + shift_points) / p
    return bumpy(t).expand(b, p, 2).clone()


@needs_signals
def test_align_contour_signals():
    b = 3
    angle = torch.tensor([2.0, -0.5, 3.0], dtype=torch.float64)
    scale = torch.tensor([1.1, 0.9, 1.0], dtype=torch.float64)
    trans = torch.tensor([[5.0, -3.0], [0.0, 0.0], [100.0, 20.0]], dtype=torch.float64)
    tgt_pts = _outline(b)
    cur_pts = _outline(b, shift_points=37.3)  # starts elsewhere on the outline
    cur_pts = ((cur_pts - trans[:, None]) @ rot2(angle)) / scale[:, None, None]
    vis = torch.ones(b, 400, dtype=torch.bool)
    vis[:, 100:260] = False  # 40 % hidden
    target = ShapeSignal.contour(tgt_pts, N)
    current = ShapeSignal.contour(cur_pts, N, vis)
    res = align(current, target)
    assert isinstance(res, Alignment)
    assert res.shift.shape == (b,) and res.rotation.shape == (b, 2, 2)
    assert res.translation.shape == (b, 2) and res.ncc.shape == (b,)
    assert float(wrap(res.angle - angle, 2 * math.pi).abs().max()) < math.radians(0.5)
    assert float((res.scale / scale - 1).abs().max()) < 0.005
    out = res.aligned
    assert out.kind == "contour" and out.values.shape == target.values.shape
    # observed aligned samples sit on the target's samples (to resampling accuracy, px)
    err = (out.values - target.values).norm(dim=1)[out.mask]
    assert float(err.max()) < 1.0
    assert float(res.ncc.min()) > 0.999
    assert abs(out.mask.double().mean() - current.mask.double().mean()) < 0.02
    # aligning the aligned signal again is the identity
    again = align(out, target)
    assert float(wrap(again.shift, N).abs().max()) < 0.05
    assert float(again.angle.abs().max()) < 1e-3
    # module twin
    mod = Aligner(levels=3)
    torch.testing.assert_close(mod(current, target).shift, res.shift)


@needs_signals
def test_align_curve_and_surface_signals():
    gen = torch.Generator().manual_seed(11)
    t = torch.linspace(0, 1, 50, dtype=torch.float64)
    pts = torch.stack([0.1 * t, 0.02 * torch.sin(6 * t), 0.01 * t**2], -1)[None].expand(2, 50, 3)
    rots = torch.as_tensor(Rotation.from_rotvec([[0.1, 0.2, -0.3], [0.0, 0.0, 2.0]]).as_matrix())
    trans = torch.randn(2, 3, generator=gen, dtype=torch.float64) * 0.01
    target = ShapeSignal.curve(pts @ rots.transpose(1, 2) + trans[:, None], 32)
    current = ShapeSignal.curve(pts, 32)
    res = align(current, target)
    torch.testing.assert_close(res.rotation, rots, atol=1e-9, rtol=0)
    torch.testing.assert_close(res.scale, torch.ones(2, dtype=torch.float64))  # 3D: no scale
    torch.testing.assert_close(res.shift, torch.zeros(2, dtype=torch.float64))
    torch.testing.assert_close(res.aligned.values, target.values, atol=1e-9, rtol=0)

    u, v = torch.meshgrid(torch.linspace(-1, 1, 16, dtype=torch.float64),
                          torch.linspace(-1, 1, 16, dtype=torch.float64), indexing="ij")
    grid = torch.stack([u, v, 0.2 * u * v + 0.1 * u**2], -1)[None].expand(2, 16, 16, 3)
    tgrid = grid @ rots[:, None].transpose(-1, -2) + trans[:, None, None]
    mask = torch.ones(2, 16, 16, dtype=torch.bool)
    mask[:, :, :5] = False
    res = align(ShapeSignal.surface(grid, mask), ShapeSignal.surface(tgrid))
    torch.testing.assert_close(res.rotation, rots, atol=1e-9, rtol=0)
    torch.testing.assert_close(res.translation, trans, atol=1e-9, rtol=0)
    assert res.aligned.values.shape == (2, 3, 16, 16)
    assert torch.equal(res.aligned.mask, mask)


@needs_signals
def test_align_signal_errors():
    c = ShapeSignal.contour(_outline(1), 64)
    k = ShapeSignal.curve(_outline(1), 64)
    with pytest.raises(ShapeError, match="modality"):
        align(c, k)
    with pytest.raises(ShapeError, match="shape"):
        align(c, ShapeSignal.contour(_outline(1), 128))
    with pytest.raises(ShapeError, match="ShapeSignal"):
        align(c, torch.zeros(1, 2, 64))
    half = ShapeSignal(c.values.half(), c.mask, c.completeness, "contour")
    with pytest.raises(ShapeError, match="float32 or float64"):
        align(half, half)
    with pytest.raises(ShapeError, match="float32 or float64"):
        align_contours(_outline(1).half(), _outline(1).half())
    for kwargs, name in ((dict(levels=-1), "levels"), (dict(levels=1.5), "levels"),
                         (dict(min_overlap=float("nan")), "min_overlap"),
                         (dict(max_angle=-1.0), "max_angle")):
        with pytest.raises(ShapeError, match=name):
            align(c, c, **kwargs)
    with pytest.raises(ShapeError, match="iterations"):
        align_contours(_outline(1), _outline(1), iterations=-1)


def test_fixed_target_caches_follow_in_place_updates():
    """A target's correspondence spectrum and length weights are cached per unmodified
    tensor: an in-place change of the same target tensor must give what a fresh copy gives."""
    from torch_dwtbem.alignment import cyclic_correspondence

    t = torch.arange(N, dtype=torch.float64) * (2 * math.pi / N)
    cur = bumpy(t)[None].transpose(1, 2).contiguous()  # (1, 2, N)
    tgt = cur.roll(7, -1).clone()
    mask = torch.ones(1, N, dtype=torch.bool)
    mask[:, 40:90] = False
    tmask = torch.ones(1, N, dtype=torch.bool)
    first, _ = cyclic_correspondence(cur, tgt, mask, tmask, max_angle=1.0)
    again, _ = cyclic_correspondence(cur, tgt, mask, tmask, max_angle=1.0)
    assert torch.equal(first, again)
    tgt.copy_(cur.roll(-12, -1) * 1.5)  # in place: the version counter moves
    updated, _ = cyclic_correspondence(cur, tgt, mask, tmask, max_angle=1.0)
    fresh, _ = cyclic_correspondence(cur, tgt.clone(), mask, tmask, max_angle=1.0)
    assert torch.equal(updated, fresh)
    assert abs(float(updated - first)) > 10  # the shift really changed (-7 -> 12)
    tmask[:, :N // 2] = False  # the target's weights in place
    masked, _ = cyclic_correspondence(cur, tgt, mask, tmask, max_angle=1.0)
    fresh, _ = cyclic_correspondence(cur, tgt.clone(), mask, tmask.clone(), max_angle=1.0)
    assert torch.equal(masked, fresh)
    if ShapeSignal is None:
        return
    sig = ShapeSignal(cur, mask, torch.ones(1, dtype=torch.float64), "contour")
    target = ShapeSignal(tgt, torch.ones(1, N, dtype=torch.bool), torch.ones(1,
                         dtype=torch.float64), "contour")
    before = sig.completeness_relative_to(target)
    with torch.no_grad():
        tgt[..., 40:90] *= 3.0  # longer hidden arc on the target: less observed
    after = sig.completeness_relative_to(target)
    reference = sig.completeness_relative_to(
        ShapeSignal(tgt.clone(), target.mask, target.completeness, "contour"))
    assert torch.equal(after, reference) and float(after) < float(before)


def test_the_cyclic_helpers_check_their_inputs():
    """cyclic_correspondence, fourier_shift and shift_mask are public but checked nothing:
    channels-last contours gave shift 0 silently, NaN gave shift 0, a zero-size batch an MKL
    error, a length-3 shift against one scene broadcast to three."""
    from torch_dwtbem.alignment import cyclic_correspondence

    t = torch.arange(16, dtype=torch.float64) * (2 * math.pi / 16)
    x = bumpy(t).mT[None]  # (1, 2, 16)
    y = x.roll(3, -1)
    shift, rms = cyclic_correspondence(x, y)  # (the good call)
    assert float(shift[0]) == pytest.approx(13.0, abs=1e-6) and float(rms[0]) < 1e-9
    bad = [
        (lambda: cyclic_correspondence(x.mT, y.mT), r"current: expected \(B, C, N\) with N >= 4"),
        (lambda: cyclic_correspondence(x, y[..., :8]), r"target: expected \(1, 2, 16\)"),
        (lambda: cyclic_correspondence(x[:0], y[:0]), r"current: expected at least one scene"),
        (lambda: cyclic_correspondence(x.half(), y.half()), r"current: expected float32 or float64"),
        (lambda: cyclic_correspondence(x.tolist(), y), r"current: expected a torch.Tensor"),
        (lambda: cyclic_correspondence(x, y.expand(2, -1, -1)), r"target: expected \(1, 2, 16\)"),
        (lambda: cyclic_correspondence(x * float("nan"), y), r"current: expected finite values"),
        (lambda: cyclic_correspondence(x, y, -torch.ones(1, 16)), r"weights: expected non-negative"),
        (lambda: cyclic_correspondence(x, y, torch.ones(1, 8)), r"weights: expected \(1, 16\)"),
        (lambda: cyclic_correspondence(x, y, torch.zeros(1, 16)), r"weights: expected some observed"),
        (lambda: cyclic_correspondence(x, y, max_angle=-1.0), r"max_angle: expected None or a number"),
        (lambda: cyclic_correspondence(x, y, max_angle="1"), r"max_angle: expected None or a number"),
        (lambda: fourier_shift(x, torch.tensor(1.0, dtype=torch.float64)), r"shift: expected \(B,\) = \(1,\)"),
        (lambda: fourier_shift(x, torch.zeros(3, dtype=torch.float64)), r"shift: expected \(B,\) = \(1,\)"),
        (lambda: fourier_shift(x[0], torch.zeros(2)), r"x: expected \(B, C, N\)"),
        (lambda: fourier_shift(x, torch.zeros(1), order=-1), r"order: expected 0, 1 or 2"),
        (lambda: fourier_shift(x, torch.tensor([float("nan")])), r"shift: expected finite values"),
        (lambda: shift_mask(torch.ones(1, 16), torch.zeros(1)), r"mask: expected a bool tensor"),
        (lambda: shift_mask(torch.ones(1, 16, dtype=torch.bool), 1.0), r"shift: expected a real tensor"),
    ]
    for call, message in bad:
        with pytest.raises(ShapeError, match=message):
            call()
    # the checked and the kernels' results agree
    torch.testing.assert_close(fourier_shift(x, shift), y, rtol=0, atol=1e-9)
    assert torch.equal(shift_mask(torch.ones(1, 16, dtype=torch.bool), shift),
                       torch.ones(1, 16, dtype=torch.bool))


def test_align_refuses_a_single_overlapping_sample_and_string_flags():
    """One seen sample gave scale 0 and a collapsed outline (the bounded search refused it);
    allow_scale="false" (truthy) estimated a scale."""
    t = torch.arange(32, dtype=torch.float64) * (2 * math.pi / 32)
    pts = bumpy(t)[None]
    mask = torch.zeros(1, 32, dtype=torch.bool)
    mask[0, :2] = True
    cur = ShapeSignal.contour(pts, 16, mask=mask)
    tgt = ShapeSignal.contour(1.05 * pts, 16)
    assert int(cur.mask.sum()) == 1
    with pytest.raises(ShapeError, match=r"overlap of current and target.*scene\(s\) \[0\]"):
        align(cur, tgt)
    w = torch.zeros(1, 32, dtype=torch.float64)
    w[0, 3] = 1.0
    with pytest.raises(ShapeError, match="overlap of current and target"):
        align_contours(pts, 1.05 * pts, w)
    mask[0, :4] = True  # two seen samples: aligned (no longer collapsed)
    scale = float(align(ShapeSignal.contour(pts, 16, mask=mask), tgt).scale[0])
    assert math.isfinite(scale) and scale > 0.5
    for call in (lambda: align(tgt, tgt, allow_scale="false"),
                 lambda: align(tgt, tgt, refine="no"),
                 lambda: align_contours(pts, pts, allow_scale="false"),
                 lambda: procrustes(pts, pts, allow_scale="false")):
        with pytest.raises(ShapeError, match="expected True or False"):
            call()


def test_the_point_set_fits_refuse_empty_batches_and_arrays():
    """A zero-size batch gave torch reshape errors; numpy arrays an AttributeError."""
    empty = torch.zeros(0, 8, 2, dtype=torch.float64)
    for call, message in [(lambda: align_contours(empty, empty), "current: expected at least one scene"),
                          (lambda: procrustes(empty, empty), "current: expected at least one scene"),
                          (lambda: kabsch(empty, empty), "current: expected at least one scene"),
                          (lambda: ncc(empty, empty), "a: expected at least one scene"),
                          (lambda: procrustes(np.zeros((1, 4, 2)), np.zeros((1, 4, 2))),
                           "current: expected a torch.Tensor, got ndarray")]:
        with pytest.raises(ShapeError, match=message):
            call()


def test_flags_and_shifts_take_numpy_and_tensor_values():
    """check_flag first refused numpy and 0-d tensor bools, the cyclic helpers numpy shifts
    and angles above pi (which the bounded search handles, as align does)."""
    from torch_dwtbem.alignment import cyclic_correspondence

    t = torch.arange(16, dtype=torch.float64) * (2 * math.pi / 16)
    x = bumpy(t).mT[None]
    torch.testing.assert_close(fourier_shift(x, np.array([1.0])),
                               fourier_shift(x, torch.tensor([1.0], dtype=torch.float64)))
    assert float(cyclic_correspondence(x, x, max_angle=4.0)[0]) == 0.0
    p = bumpy(t)[None]
    assert float(procrustes(p, 1.1 * p, allow_scale=np.False_).scale) == 1.0
    assert float(procrustes(p, 1.1 * p, allow_scale=torch.tensor(True)).scale) == \
        pytest.approx(1.1)
