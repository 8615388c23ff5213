"""ShapeSignal: arc-length resampling, orientation, anchors, masks, fill-in, completeness."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from conftest import tolerance

from torch_dwtbem import ShapeError
from torch_dwtbem.signals import ShapeSignal, segment_allocation


# --------------------------------------------------------------------------- references
def np_resample(points: np.ndarray, n: int, closed: bool) -> np.ndarray:
    """Independent reference: np.interp of each coordinate over cumulative chord length."""
    p = np.concatenate([points, points[:1]]) if closed else points
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])
    t = np.arange(n) * s[-1] / n if closed else np.linspace(0, s[-1], n)
    return np.stack([np.interp(t, s, p[:, c]) for c in range(p.shape[1])], axis=1)


def wobbly(P: int, B: int = 1, seed: int = 0, cw: bool = False) -> torch.Tensor:
    """Star-shaped closed outlines with uneven point spacing, (B, P, 2) float64."""
    g = np.random.default_rng(seed)
    out = []
    for _ in range(B):
        th = np.sort(g.uniform(0, 2 * np.pi, P))
        r = 50 + 8 * np.sin(3 * th + g.uniform(0, 6)) + 3 * np.cos(5 * th)
        p = np.stack([200 + r * np.cos(th), 100 + r * np.sin(th)], 1)
        out.append(p[::-1].copy() if cw else p)
    return torch.tensor(np.stack(out))


def shoelace(p: torch.Tensor) -> torch.Tensor:
    x, y = p[..., 0], p[..., 1]
    return 0.5 * (x * torch.roll(y, -1, -1) - torch.roll(x, -1, -1) * y).sum(-1)


# --------------------------------------------------------------------------- contours
@pytest.mark.parametrize("B", [1, 3])
def test_contour_matches_numpy_reference(B, device, dtype):
    pts = wobbly(60, B)
    sig = ShapeSignal.contour(pts.to(device, dtype), 64)
    assert sig.values.shape == (B, 2, 64) and sig.mask.shape == (B, 64)
    assert sig.values.dtype == dtype and sig.values.device.type == device.type
    assert sig.mask.dtype == torch.bool and bool(sig.mask.all()) and sig.closed
    assert torch.allclose(sig.completeness, torch.ones_like(sig.completeness))
    for b in range(B):
        ref = np_resample(pts[b].numpy(), 64, closed=True)
        got = sig.points[b].cpu().double().numpy()
        np.testing.assert_allclose(got, ref, **tolerance(dtype, 1e2 if dtype == torch.float32
                                                         else 1e3))
        # the start is the first input point
        np.testing.assert_allclose(got[0], pts[b, 0].numpy(), atol=1e-3)


def test_contour_orientation_and_duplicate_end():
    ccw = wobbly(50)
    cw = torch.cat([ccw[:, :1], ccw[:, 1:].flip(1)], 1)  # same start, reversed order
    assert shoelace(cw) < 0 < shoelace(ccw)
    a = ShapeSignal.contour(ccw, 32)
    b = ShapeSignal.contour(cw, 32)
    c = ShapeSignal.contour(torch.cat([cw, cw[:, :1]], 1), 32)  # closed by repetition
    torch.testing.assert_close(a.values, b.values)
    torch.testing.assert_close(a.values, c.values)
    assert shoelace(a.points) > 0


def test_contour_batch_equals_loop_when_only_some_scenes_repeat_their_first_point():
    # scene 0 closes itself by repeating its first point, scene 1 does not, so the repeat
    # stays in the batch; its mask (hidden, while the first point is seen) must count as the
    # first point's, as it does for scene 0 alone (where the repeat is dropped)
    th = torch.linspace(0, 2 * math.pi, 41, dtype=torch.float64)[:-1]
    c = torch.stack([40 * th.cos(), 25 * th.sin()], -1)
    a = torch.cat([c, c[:1]])
    b = torch.cat([1.1 * c, 0.55 * (c[5:6] + c[6:7])])
    for first, last in ((True, False), (False, True)):
        ma = torch.ones(41, dtype=torch.bool)
        ma[10:20] = False
        ma[0], ma[-1] = first, last
        both = ShapeSignal.contour(torch.stack([a, b]), 64,
                                   mask=torch.stack([ma, torch.ones_like(ma)]))
        alone = ShapeSignal.contour(a[None], 64, mask=ma[None])
        torch.testing.assert_close(both.values[:1], alone.values, rtol=0, atol=1e-12)
        assert torch.equal(both.mask[:1], alone.mask)


def test_contour_spacing_uniform_on_circle():
    th = torch.linspace(0, 2 * math.pi, 2001, dtype=torch.float64)[:-1]
    th = th + 0.002 * torch.sin(7 * th)  # uneven input spacing
    pts = torch.stack([10 * th.cos(), 10 * th.sin()], -1)[None]
    q = ShapeSignal.contour(pts, 256).points[0]
    step = (torch.roll(q, -1, 0) - q).norm(dim=1)
    assert float(step.std() / step.mean()) < 1e-3
    assert float(((q.norm(dim=1) - 10).abs()).max()) < 1e-4


def test_batch_equals_loop_with_masks_and_anchors():
    pts = wobbly(40, 3, seed=3)
    mask = torch.ones(3, 40, dtype=torch.bool)
    mask[0, 5:12] = False
    mask[1, 30:] = False
    mask[2, :3] = False
    anchors = torch.tensor([[0, 13, 27], [2, 15, 30], [5, 18, 33]])
    batched = ShapeSignal.contour(pts, 32, mask, anchors=anchors)
    for b in range(3):
        single = ShapeSignal.contour(pts[b:b + 1], 32, mask[b:b + 1], anchors=anchors[b:b + 1])
        torch.testing.assert_close(batched.values[b:b + 1], single.values)
        assert torch.equal(batched.mask[b:b + 1], single.mask)
        torch.testing.assert_close(batched.completeness[b:b + 1], single.completeness)
        assert torch.equal(batched.samples_per_segment[b:b + 1], single.samples_per_segment)


# --------------------------------------------------------------------------- occlusion
def test_completeness_known_hidden_arc():
    P = 400
    th = torch.arange(P, dtype=torch.float64) * 2 * math.pi / P
    pts = torch.stack([80 * th.cos(), 80 * th.sin()], -1)[None]
    vis = torch.ones(1, P, dtype=torch.bool)
    vis[0, 50:150] = False  # 25 % of the points hidden: 101 segments touch them
    sig = ShapeSignal.contour(pts, 256, vis)
    assert abs(float(sig.completeness) - 299 / 400) < 1e-12
    assert abs(float(sig.completeness) - 0.75) < 0.01
    # relative to the (fully visible) target's domain: the masked fraction of arc length
    target = ShapeSignal.contour(pts, 256)
    eta = sig.completeness_relative_to(target)
    assert abs(float(eta) - 0.75) < 3 / 256
    assert torch.allclose(sig.relative_to(target).completeness, eta)
    # observed samples lie on the visible arc, hidden ones are masked
    ang = torch.remainder(torch.atan2(sig.points[0, :, 1], sig.points[0, :, 0]), 2 * math.pi)
    hidden = (ang > th[49]) & (ang < th[150])
    assert not bool((sig.mask[0] & hidden).any())
    assert bool(sig.mask[0][~hidden].sum() >= (~hidden).sum() - 2)


@pytest.mark.parametrize("closed", [True, False])
def test_filled_values_masked_and_linear(closed):
    pts = wobbly(64, seed=1)
    vis = torch.ones(1, 64, dtype=torch.bool)
    vis[0, 20:34] = False
    if closed:
        vis[0, -4:] = False  # a run that wraps around the start
        vis[0, :2] = False
    else:
        vis[0, :5] = False  # a run at the start of an open curve
    make = ShapeSignal.contour if closed else ShapeSignal.curve
    sig = make(pts, 128, vis)
    full = make(pts, 128)
    m = sig.mask[0].numpy()
    assert 0 < m.sum() < 128
    v, f = sig.points[0].numpy(), full.points[0].numpy()
    np.testing.assert_allclose(v[m], f[m], atol=1e-12)  # observed samples are untouched
    k = np.arange(128)
    obs = k[m]
    for c in range(2):
        if closed:  # independent reference: periodic np.interp over sample index
            ref = np.interp(k, obs, v[obs, c], period=128)
        else:  # hold the end values beyond the observed span
            ref = np.interp(k, obs, v[obs, c])
        np.testing.assert_allclose(v[:, c], ref, atol=1e-10)


def test_curve_3d_helix():
    s = torch.linspace(0, 4 * math.pi, 300, dtype=torch.float64)
    s = s + 0.05 * torch.sin(3 * s)
    pts = torch.stack([0.03 * s.cos(), 0.03 * s.sin(), 0.01 * s], -1)[None]
    sig = ShapeSignal.curve(pts, 128)
    assert sig.values.shape == (1, 3, 128) and not sig.closed
    ref = np_resample(pts[0].numpy(), 128, closed=False)
    np.testing.assert_allclose(sig.points[0].numpy(), ref, atol=1e-12)
    torch.testing.assert_close(sig.points[0, 0], pts[0, 0])
    torch.testing.assert_close(sig.points[0, -1], pts[0, -1])


# --------------------------------------------------------------------------- anchors
def test_anchors_give_material_correspondence_closed():
    # the same material points (index i) on a current and a non-uniformly stretched target
    P = 120
    u = torch.arange(P, dtype=torch.float64) / P
    cur_th = 2 * math.pi * u
    tgt_th = 2 * math.pi * (u + 0.08 * torch.sin(2 * math.pi * u))  # material slides
    cur = torch.stack([40 * cur_th.cos(), 30 * cur_th.sin()], -1)[None]
    tgt = torch.stack([55 * tgt_th.cos(), 25 * tgt_th.sin()], -1)[None]
    anchors = torch.tensor([[10, 40, 70, 100]])
    target = ShapeSignal.contour(tgt, 64, anchors=anchors)
    counts = target.samples_per_segment
    assert counts.shape == (1, 4) and int(counts.sum()) == 64 and bool((counts > 0).all())
    assert torch.equal(counts, segment_allocation(
        torch.roll(tgt, -10, 1), 64, anchors - 10, closed=True))
    current = ShapeSignal.contour(cur, 64, anchors=anchors, samples_per_segment=counts)
    starts = torch.cat([torch.zeros(1, dtype=torch.long), counts[0].cumsum(0)[:-1]])
    for j, a in enumerate(anchors[0]):  # anchor j sits at the same sample on both
        torch.testing.assert_close(target.points[0, starts[j]], tgt[0, a])
        torch.testing.assert_close(current.points[0, starts[j]], cur[0, a])
    # within a segment the spacing is uniform in arc length
    seg = current.points[0, starts[1]:starts[2] + 1]
    step = (seg[1:] - seg[:-1]).norm(dim=1)
    assert float(step.std() / step.mean()) < 0.02


def test_anchors_open_curve_segments():
    pts = torch.stack([torch.linspace(0, 1, 50, dtype=torch.float64) ** 2,
                       torch.zeros(50, dtype=torch.float64)], -1)[None]
    sig = ShapeSignal.curve(pts, 32, anchors=torch.tensor([[25]]),
                            samples_per_segment=torch.tensor([16, 16]))
    x = sig.points[0, :, 0]
    a = float(pts[0, 25, 0])
    assert bool((x[:16] <= a + 1e-12).all()) and bool((x[17:] >= a - 1e-12).all())
    assert bool((x[1:] > x[:-1]).all())
    assert abs(float(x[0])) < 1e-12 and abs(float(x[-1]) - 1) < 1e-12


# --------------------------------------------------------------------------- gradients
def test_gradcheck_contour_resampling():
    pts = wobbly(9, seed=5).requires_grad_(True)
    vis = torch.ones(1, 9, dtype=torch.bool)
    vis[0, 3] = False

    def f(p):
        return ShapeSignal.contour(p, 16).values

    def g(p):
        s = ShapeSignal.contour(p, 16, vis)
        return s.values, s.completeness

    assert torch.autograd.gradcheck(f, (pts,))
    assert torch.autograd.gradcheck(g, (pts,))


def test_gradcheck_curve_3d_and_surface():
    pts = torch.randn(2, 7, 3, dtype=torch.float64).cumsum(1).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda p: ShapeSignal.curve(p, 8).values, (pts,))
    grid = torch.randn(1, 4, 5, 3, dtype=torch.float64, requires_grad=True)
    mask = torch.ones(1, 4, 5, dtype=torch.bool)
    mask[0, 1:3, 1:3] = False
    assert torch.autograd.gradcheck(lambda x: ShapeSignal.surface(x, mask).values, (grid,))


# --------------------------------------------------------------------------- surfaces
def bilinear_grid(H=16, W=12, dtype=torch.float64):
    v, u = torch.meshgrid(torch.linspace(0, 0.08, H, dtype=dtype),
                          torch.linspace(0, 0.1, W, dtype=dtype), indexing="ij")
    z = 0.01 + 0.2 * u - 0.1 * v + 3.0 * u * v
    return torch.stack([u, v, z], -1)


def scipy_harmonic_fill(values: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Independent reference: sparse direct solve of the 4-neighbour graph Laplace problem."""
    import scipy.sparse as sp
    from scipy.sparse.linalg import spsolve

    H, W = mask.shape
    idx = np.arange(H * W).reshape(H, W)
    rows, cols = [], []
    for a, b in ((idx[1:, :], idx[:-1, :]), (idx[:, 1:], idx[:, :-1])):
        rows += [a.ravel(), b.ravel()]
        cols += [b.ravel(), a.ravel()]
    rows, cols = np.concatenate(rows), np.concatenate(cols)
    adj = sp.csr_matrix((np.ones(len(rows)), (rows, cols)), shape=(H * W, H * W))
    lap = sp.diags(np.asarray(adj.sum(1)).ravel()) - adj
    miss, obs = np.flatnonzero(~mask.ravel()), np.flatnonzero(mask.ravel())
    out = values.reshape(H * W, -1).copy()
    rhs = -lap[miss][:, obs] @ out[obs]
    out[miss] = spsolve(lap[miss][:, miss].tocsc(), rhs).reshape(len(miss), -1)
    return out.reshape(values.shape)


def test_surface_fill_harmonic(dtype):
    grid = bilinear_grid(dtype=dtype)[None].repeat(2, 1, 1, 1)
    mask = torch.ones(2, 16, 12, dtype=torch.bool)
    mask[0, 3:13, 2:9] = False  # one large interior hole
    mask[1, :, 6:] = False  # half the grid, touching the border
    mask[1, 0, 11] = True
    holed = grid.clone()
    holed[~mask] = float("nan")  # unobserved cells may hold NaN (depth maps do)
    sig = ShapeSignal.surface(holed, mask)
    assert sig.values.shape == (2, 3, 16, 12) and sig.kind == "surface"
    assert torch.equal(sig.mask, mask)
    tol = 1e-8 if dtype == torch.float64 else 2e-5
    # an enclosed hole: the harmonic fill reproduces a bilinear surface exactly
    torch.testing.assert_close(sig.points[0], grid[0], rtol=0, atol=tol)
    # in general: the discrete Laplace solution (scipy sparse direct solve)
    for b in range(2):
        ref = scipy_harmonic_fill(grid[b].double().numpy(), mask[b].numpy())
        np.testing.assert_allclose(sig.points[b].double().numpy(), ref, atol=tol)
    frac = mask.flatten(1).to(dtype).mean(1)
    torch.testing.assert_close(sig.completeness, frac, rtol=0, atol=0)
    # relative to a full planar regular target: every cell has the same area element, so
    # eta is the observed cell fraction too; a target stretched along u weighs cells
    flat = torch.stack([grid[..., 0], grid[..., 1], torch.zeros_like(grid[..., 0])], -1)
    target = ShapeSignal.surface(flat)
    torch.testing.assert_close(sig.completeness_relative_to(target), frac,
                               **tolerance(dtype, 10))
    stretched = flat.clone()
    stretched[..., 0] = torch.where(flat[..., 0] < 0.05, flat[..., 0], 3 * flat[..., 0] - 0.1)
    eta = sig.completeness_relative_to(ShapeSignal.surface(stretched))
    assert float(eta[1]) < float(frac[1]) - 0.1  # the hidden right half is larger there


def test_surface_from_points_on_plane():
    g = torch.Generator().manual_seed(1)
    uv = torch.rand(3000, 2, generator=g, dtype=torch.float64) * torch.tensor([0.1, 0.06],
                                                                                 dtype=torch.float64)
    keep = ~(((uv[:, 0] - 0.05) ** 2 + (uv[:, 1] - 0.03) ** 2) < 0.012 ** 2)  # a hole
    uv = uv[keep]
    R = torch.linalg.qr(torch.randn(3, 3, generator=g, dtype=torch.float64))[0]
    local = torch.cat([uv, torch.zeros(len(uv), 1, dtype=torch.float64)], 1)
    pts = local @ R.T + torch.tensor([0.1, -0.2, 0.5], dtype=torch.float64)
    sig = ShapeSignal.surface_from_points(pts, grid_shape=(16, 16))
    assert sig.values.shape == (1, 3, 16, 16)
    assert 0 < int((~sig.mask).sum()) < 40  # the hole's cells are empty
    n = R[:, 2]
    off = (sig.points[0] - pts[0]) @ n  # every sample (filled or not) lies on the plane
    assert float(off.abs().max()) < 1e-10
    # cell means are inside their cells: spread over the plane like the input
    ext = sig.points[0].reshape(-1, 3) @ R[:, :2]
    span = ext.max(0).values - ext.min(0).values
    assert bool((span > torch.tensor([0.085, 0.05], dtype=torch.float64)).all())


# --------------------------------------------------------------------------- bad input
def test_bad_inputs_raise():
    pts = wobbly(20)
    with pytest.raises(ShapeError, match=r"points: expected at least 4"):
        ShapeSignal.contour(pts[:, :3], 16)
    with pytest.raises(ShapeError, match=r"n_samples: expected a power of two"):
        ShapeSignal.contour(pts, 100)
    with pytest.raises(ShapeError, match=r"n_samples"):
        ShapeSignal.contour(pts, 2)
    bad = pts.clone()
    bad[0, 3, 1] = float("nan")
    with pytest.raises(ShapeError, match=r"points: expected finite"):
        ShapeSignal.contour(bad, 16)
    with pytest.raises(ShapeError, match=r"mask: expected \(1, 20\), got \(1, 19\)"):
        ShapeSignal.contour(pts, 16, torch.ones(1, 19, dtype=torch.bool))
    with pytest.raises(ShapeError, match=r"mask: expected at least one visible"):
        ShapeSignal.contour(pts, 16, torch.zeros(1, 20, dtype=torch.bool))
    with pytest.raises(ShapeError, match=r"points: expected \(B, P, 2\), got \(20, 2\)"):
        ShapeSignal.contour(pts[0], 16)
    with pytest.raises(ShapeError, match=r"points: expected \(1, 20, 2\), got \(1, 20, 3\)"):
        ShapeSignal.contour(torch.randn(1, 20, 3), 16)
    with pytest.raises(ShapeError, match=r"points: expected \(1, 20, 2\|3\), got"):
        ShapeSignal.curve(torch.randn(1, 20, 4), 16)
    with pytest.raises(ShapeError, match=r"anchors: expected indices"):
        ShapeSignal.contour(pts, 16, anchors=torch.tensor([[0, 25]]))
    with pytest.raises(ShapeError, match=r"samples_per_segment: expected non-negative"):
        ShapeSignal.contour(pts, 16, anchors=torch.tensor([[0, 5]]),
                            samples_per_segment=torch.tensor([[8, 9]]))
    with pytest.raises(ShapeError, match=r"grid: expected \(B, H, W, 3\)"):
        ShapeSignal.surface(torch.randn(4, 4, 3))
    with pytest.raises(ShapeError, match=r"mask: expected at least one observed cell"):
        ShapeSignal.surface(torch.randn(1, 4, 4, 3), torch.zeros(1, 4, 4, dtype=torch.bool))
    g = torch.randn(1, 4, 4, 3)
    g[0, 1, 1, 0] = float("inf")
    with pytest.raises(ShapeError, match=r"grid: expected finite values at observed"):
        ShapeSignal.surface(g, torch.ones(1, 4, 4, dtype=torch.bool))
    with pytest.raises(ShapeError, match=r"grid_shape"):
        ShapeSignal.surface_from_points(torch.randn(50, 3), grid_shape=(1, 8))


def test_float32_and_to():
    pts = wobbly(30).float()
    vis = torch.ones(1, 30, dtype=torch.bool)
    vis[0, 4:9] = False
    sig = ShapeSignal.contour(pts, 32, vis, anchors=torch.tensor([0, 15]))
    assert sig.values.dtype == torch.float32 and sig.completeness.dtype == torch.float32
    ref = ShapeSignal.contour(pts.double(), 32, vis, anchors=torch.tensor([0, 15]))
    torch.testing.assert_close(sig.values.double(), ref.values, rtol=1e-5, atol=1e-3)
    moved = ref.to(torch.float32)
    assert moved.values.dtype == torch.float32 and moved.mask.dtype == torch.bool
    assert torch.equal(moved.samples_per_segment, ref.samples_per_segment)
    cloud = ShapeSignal.surface_from_points(torch.randn(2, 400, 3) * torch.tensor([3, 2, 0.1]),
                                            grid_shape=(8, 8))
    assert cloud.values.dtype == torch.float32 and cloud.values.shape == (2, 3, 8, 8)


def test_complex_and_empty_inputs_are_refused():
    pts = wobbly(20)
    with pytest.raises(ShapeError, match="real values"):
        ShapeSignal.contour(pts.to(torch.complex128).numpy(), 16)
    with pytest.raises(ShapeError, match="at least one scene"):
        ShapeSignal.curve(pts[:0], 16)


def test_points_one_value_into_a_buffer_resample_like_a_copy():
    """A float64 numpy view one value into a flat buffer (x, y pairs after a count header)
    is C-contiguous but not aligned to complex128: the complex gather crashed the process."""
    import numpy as np

    P = 100
    t = np.linspace(0, 2 * np.pi, P, endpoint=False)
    xy = np.stack([300 + 80 * np.cos(t), 200 + 50 * np.sin(t)], 1)
    flat = np.concatenate([[float(P)], xy.ravel()])
    view = flat[1:].reshape(1, P, 2)
    for make in (ShapeSignal.contour, ShapeSignal.curve):
        ref = make(view.copy(), 64).values
        torch.testing.assert_close(make(view, 64).values, ref, rtol=0, atol=0)
        tview = torch.from_numpy(flat.copy())[1:].view(1, P, 2)
        torch.testing.assert_close(make(tview, 64).values, ref, rtol=0, atol=0)


def test_more_signal_inputs_give_named_errors():
    """Found by a fuzz of the public API: an empty surface batch was accepted (contours and
    curves refuse it), a zero-length curve became a constant signal, a string mask or a
    complex one and a huge n_samples reached torch, a half-precision cloud or a NaN centre
    failed inside eigh."""
    th = torch.arange(16, dtype=torch.float64) * (2 * math.pi / 16)
    ring = torch.stack([40 * th.cos(), 30 * th.sin()], -1)[None]
    cloud = torch.randn(1, 60, 3, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    for call, message in [
        (lambda: ShapeSignal.surface(torch.zeros(0, 4, 4, 3)), r"grid: expected at least one scene"),
        (lambda: ShapeSignal.curve(torch.ones(1, 5, 2), 8), r"expected a curve of non-zero length"),
        (lambda: ShapeSignal.contour(ring, 16, mask="all"), r"mask: expected a bool tensor or array"),
        (lambda: ShapeSignal.contour(ring, 16, mask=torch.ones(1, 16, dtype=torch.complex64)),
         r"mask: expected bool or real values"),
        (lambda: ShapeSignal.contour(ring, 1 << 40), r"n_samples: expected at most 2\*\*24"),
        (lambda: ShapeSignal.contour(ring * 1e200, 16), r"points: the arc length overflowed"),
        (lambda: ShapeSignal.surface_from_points(cloud.half(), grid_shape=(4, 4)),
         r"points: expected float32 or float64"),
        (lambda: ShapeSignal.surface_from_points(cloud, grid_shape=(4, 4),
                                                 center=torch.full((1, 3), float("nan"))),
         r"center: expected finite values"),
    ]:
        with pytest.raises(ShapeError, match=message):
            call()


def test_nan_at_hidden_points_is_explained():
    """A depth camera's hidden curve points have no depth (NaN): the refusal now says why
    (the polyline runs through them) and what to do."""
    s = torch.linspace(0, 1, 200, dtype=torch.float64)
    pts = torch.stack([0.1 * s - 0.05, 0.01 * torch.sin(6 * s), 0.25 + 0 * s], -1)[None]
    pts[0, 80:110] = float("nan")
    with pytest.raises(ShapeError, match="at 30 hidden points .*plausible positions"):
        ShapeSignal.curve(pts, 64, mask=torch.isfinite(pts).all(-1))
    with pytest.raises(ShapeError, match=r"points: expected finite values, got NaN or inf$"):
        ShapeSignal.curve(pts, 64)  # (visible NaN: the plain message)
