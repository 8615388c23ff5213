"""Tests of torch_dwtbem.sim.feedback: ground-truth metrics, modalities, command conversion.

References are independent: brute-force shifts with a numpy band-limited interpolator,
analytic band-limited contours, a brute-force vertical ray cast over every surface triangle,
and the camera's own projection of the moved grippers.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy.optimize import minimize_scalar

from torch_dwtbem._checks import ShapeError
from torch_dwtbem.servo import ServoCommand
from torch_dwtbem.sim import Scene
from torch_dwtbem.sim.feedback import Feedback, best_shift_rms, surface_error, top_surface_points
from torch_dwtbem.sim.plant import axis_angle_to_matrix

pytestmark = pytest.mark.usefixtures("one_thread")




@pytest.fixture(scope="module")
def moved(kidney):
    """Two deformed kidney states (grippers moved ~1 cm) and their gripper positions."""
    scene = Scene(kidney, "linear", batch_size=2)
    g = torch.Generator().manual_seed(3)
    delta = 0.01 * torch.randn(2, scene.num_grippers, 3, generator=g, dtype=torch.float64)
    delta[..., 2] = 0
    scene.move_grippers(delta)
    return scene.nodes.clone(), scene.gripper_positions.clone()


# ----------------------------------------------------------------------------- best_shift_rms
def _np_shift(x: np.ndarray, s: float) -> np.ndarray:
    """Independent band-limited shift (numpy): out[n] = x(n + s), x (C, N) with odd-safe bins."""
    N = x.shape[-1]
    k = np.fft.fftfreq(N, 1.0 / N)
    phase = np.exp(2j * np.pi * k * s / N)
    if N % 2 == 0:
        phase[N // 2] = np.cos(np.pi * s)  # Nyquist bin as a real cosine
    return np.real(np.fft.ifft(np.fft.fft(x, axis=-1) * phase, axis=-1))


def _rms(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.sqrt(((a - b) ** 2).sum(0).mean()))


def _continuous_min(cur: np.ndarray, tgt: np.ndarray) -> float:
    """min over real shifts s of rms(cur(n + s), tgt): integer scan, then a bounded search."""
    N = cur.shape[-1]
    k = min(range(N), key=lambda k: _rms(np.roll(cur, -k, axis=-1), tgt))
    res = minimize_scalar(lambda s: _rms(_np_shift(cur, s), tgt), bounds=(k - 1, k + 1),
                          method="bounded", options=dict(xatol=1e-10))
    return float(res.fun)


def _blob(N: int, phase: float = 0.0, bump: float = 0.0) -> np.ndarray:
    """A smooth band-limited closed outline (2, N) in px, parameter phase in samples."""
    t = 2 * np.pi * (np.arange(N) + phase) / N
    r = 120 + 15 * np.cos(3 * t) + bump * np.sin(5 * t)
    return np.stack([400 + 1.3 * r * np.cos(t), 300 + r * np.sin(t)])


def test_best_shift_rms_matches_brute_force():
    N = 128
    cur = _blob(N)
    tgt = np.roll(_blob(N, bump=4.0), 37, axis=-1)  # a deformed copy, 37 samples around
    got = float(best_shift_rms(torch.tensor(cur)[None], torch.tensor(tgt)[None])[0])
    integer = min(_rms(np.roll(cur, -k, axis=-1), tgt) for k in range(N))
    best = _continuous_min(cur, tgt)
    assert best <= got * (1 + 1e-12)  # it is an rms at some shift: never below the minimum
    assert got <= integer * (1 + 1e-12)  # never worse than the best whole-sample shift
    assert got == pytest.approx(best, rel=1e-6)


def test_best_shift_rms_integer_shift_is_the_integer_minimum():
    N = 64
    cur = _blob(N)
    tgt = np.roll(cur, 11, axis=-1) + np.random.default_rng(0).normal(0, 0.3, (2, N))
    got = float(best_shift_rms(torch.tensor(cur)[None], torch.tensor(tgt)[None])[0])
    integer = min(_rms(np.roll(cur, -k, axis=-1), tgt) for k in range(N))
    best = _continuous_min(cur, tgt)
    assert best * (1 - 1e-12) <= got <= integer * (1 + 1e-12)
    assert got == pytest.approx(best, rel=1e-4)
    # an exact whole-sample roll gives exactly zero
    assert float(best_shift_rms(torch.tensor(cur)[None],
                                torch.tensor(np.roll(cur, 11, -1))[None])[0]) < 1e-9


def test_best_shift_rms_fractional_copy_is_zero_and_start_invariant():
    N = 256
    cur = torch.tensor(_blob(N))[None]
    tgt = torch.tensor(_blob(N, phase=3.37))[None]  # analytic fractional shift, band-limited
    # ~0: the sub-sample estimate is a parabola through the integer scores (5.7e-5 px measured)
    assert float(best_shift_rms(cur, tgt)[0]) < 1e-3
    # the plain integer-shift error is ~ a third of a sample of arc: the metric must beat it
    integer = min(_rms(np.roll(cur[0].numpy(), -k, axis=-1), tgt[0].numpy()) for k in range(N))
    assert integer > 0.5
    deformed = torch.tensor(_blob(N, phase=0.4, bump=3.0))[None]
    base = best_shift_rms(cur, deformed)
    for k in (1, 17, 128, 255):
        rolled = torch.roll(cur, k, -1)
        torch.testing.assert_close(best_shift_rms(rolled, deformed), base, rtol=1e-9, atol=1e-9)
        torch.testing.assert_close(best_shift_rms(cur, torch.roll(deformed, k, -1)), base,
                                   rtol=1e-9, atol=1e-9)


def test_best_shift_rms_batched_equals_single():
    N = 64
    a = torch.tensor(np.stack([_blob(N), _blob(N, 0.3, 2.0), _blob(N, 5.0)]))
    b = torch.tensor(np.stack([_blob(N, 2.2, 1.0), _blob(N), np.roll(_blob(N), 9, -1)]))
    batched = best_shift_rms(a, b)
    single = torch.cat([best_shift_rms(a[i:i + 1], b[i:i + 1]) for i in range(3)])
    torch.testing.assert_close(batched, single, rtol=1e-12, atol=1e-12)


# ----------------------------------------------------------------------------- top surface
def _brute_top_z(nodes: np.ndarray, faces: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Highest z of any surface triangle over each (x, y) (-inf if none): every triangle."""
    tri = nodes[faces]
    out = np.full(len(xy), -np.inf)
    for f in range(len(faces)):
        a, b, c = tri[f]
        M = np.array([[b[0] - a[0], c[0] - a[0]], [b[1] - a[1], c[1] - a[1]]])
        if abs(np.linalg.det(M)) < 1e-14:
            continue
        lam = np.linalg.solve(M, (xy - a[:2]).T).T  # (P, 2)
        l0 = 1 - lam.sum(1)
        inside = (lam >= -1e-9).all(1) & (l0 >= -1e-9)
        z = a[2] + lam[:, 0] * (b[2] - a[2]) + lam[:, 1] * (c[2] - a[2])
        out = np.where(inside, np.maximum(out, z), out)
    return out


def test_top_surface_points_are_on_the_top_surface(kidney):
    nodes, faces = np.asarray(kidney.nodes), kidney.surface_faces()
    h, w = 8, 8
    tris, bary = top_surface_points(nodes, faces, (h, w), margin=0.12)
    assert tris.shape == (h, w) and bary.shape == (h, w, 3)
    np.testing.assert_allclose(bary.sum(-1), 1.0, atol=1e-12)
    assert (bary >= -1e-9).all()
    pts = (bary[..., None] * nodes[faces[tris]]).sum(-2).reshape(-1, 3)
    # rays on a regular grid over the xy bounding box shrunk by the margin (12 %)
    lo, hi = nodes[:, :2].min(0), nodes[:, :2].max(0)
    pad = 0.12 * (hi - lo)
    xs = np.linspace(lo[0] + pad[0], hi[0] - pad[0], w)
    ys = np.linspace(hi[1] - pad[1], lo[1] + pad[1], h)
    grid = np.stack(np.meshgrid(xs, ys), -1).reshape(-1, 2)
    top = _brute_top_z(nodes, faces, grid)
    hit = np.isfinite(top)
    assert hit.mean() > 0.75
    # where the ray hits the body: the point is on it, at the highest surface crossing
    np.testing.assert_allclose(pts[hit, :2], grid[hit], atol=1e-12)
    np.testing.assert_allclose(pts[hit, 2], top[hit], atol=1e-9)
    # where it misses (concave outline): still a material point of an upward-facing triangle
    tri = nodes[faces[tris.reshape(-1)]]
    normal_z = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])[:, 2]
    assert (normal_z[~hit] > 0).all()
    assert pts[:, 2].mean() > nodes[:, 2].mean()


def test_top_surface_points_raises_without_an_upward_surface(kidney):
    nodes = np.asarray(kidney.nodes).copy()
    nodes[:, 0] = 0.0  # every triangle seen edge-on from above
    with pytest.raises(ShapeError):
        top_surface_points(nodes, kidney.surface_faces(), (4, 4))


# ----------------------------------------------------------------------------- observations
@pytest.mark.parametrize("modality, kind, channels", [
    ("contour", "contour", 2), ("curve2d", "curve", 2), ("curve3d", "curve", 3),
    ("surface", "surface", 3),
])
def test_observe_kinds_and_shapes(kidney, moved, modality, kind, channels):
    nodes, _ = moved
    fb = Feedback(kidney, modality, 2, n_samples=64, surface_shape=(8, 8))
    sig = fb.observe(nodes, truth=True)
    assert sig.kind == kind
    spatial = (8, 8) if modality == "surface" else (64,)
    assert tuple(sig.values.shape) == (2, channels, *spatial)
    assert tuple(sig.mask.shape) == (2, *spatial)
    assert bool(sig.mask.all())  # truth: complete
    torch.testing.assert_close(sig.completeness, torch.ones(2, dtype=sig.completeness.dtype))
    assert sig.values.dtype == nodes.dtype
    assert bool(torch.isfinite(sig.values).all())
    assert fb.dim == (2 if modality in ("contour", "curve2d") else 3)
    assert fb.unit == ("px" if fb.dim == 2 else "m")


def test_observe_curve3d_matches_the_mesh_curve(kidney, moved):
    """The 3D curve measured from the depth map lies on the moved feature-curve polyline."""
    nodes, _ = moved
    fb = Feedback(kidney, "curve3d", 2, n_samples=64)
    sig = fb.observe(nodes, truth=True)
    for b in range(2):
        poly = nodes[b, torch.as_tensor(kidney.feature_curve)]  # (L, 3)
        pts = sig.points[b]  # (64, 3)
        # distance of each sample to the polyline's segments
        a, c = poly[:-1], poly[1:]
        ab = c - a
        t = ((pts[:, None] - a[None]) * ab[None]).sum(-1) / (ab**2).sum(-1)[None]
        proj = a[None] + t.clamp(0, 1)[..., None] * ab[None]
        dist = (pts[:, None] - proj).norm(dim=-1).min(1).values
        assert float(dist.max()) < 1e-4  # 0.1 mm: depth-map measurement on a flat facet


def test_surface_observation_follows_material_points(kidney, moved):
    """Grid node (i, j) is the same material point: it equals the barycentric point."""
    nodes, _ = moved
    fb = Feedback(kidney, "surface", 2, surface_shape=(8, 8))
    sig = fb.observe(nodes, truth=True)
    faces = kidney.surface_faces()
    for b in range(2):
        v = nodes[b].numpy()
        ref = (fb.grid_weights[..., None] * v[faces[fb.grid_triangles]]).sum(-2)
        np.testing.assert_allclose(sig.points[b].numpy(), ref, atol=2e-4)


def test_contour_occlusion_fraction(kidney, moved):
    nodes, _ = moved
    fb = Feedback(kidney, "contour", 2, occlusion=0.4, seed=1)
    full = fb.observe(nodes)
    torch.testing.assert_close(full.completeness, torch.ones(2, dtype=torch.float64))
    fb.place_occluders(nodes)
    sig = fb.observe(nodes)
    assert np.allclose(sig.completeness.numpy(), 0.6, atol=0.05), sig.completeness
    mask_fraction = sig.mask.double().mean(1)
    assert np.allclose(mask_fraction.numpy(), 0.6, atol=0.06)
    # truth observations ignore the occluders
    assert bool(fb.observe(nodes, truth=True).mask.all())


@pytest.mark.parametrize("modality", ["contour", "curve2d", "surface"])
def test_occluders_do_not_depend_on_the_batch_or_the_episode(kidney, moved, modality):
    """Scene b's instrument depends on (seed, b) only: the same in a batch of 1 or 2, and
    again at the next place_occluders (the next method of a benchmark run gets the same
    occluders; a shared random stream gave it, and scenes of a larger batch, new ones)."""
    nodes, _ = moved
    pair = Feedback(kidney, modality, 2, occlusion=0.3, seed=5)
    pair.place_occluders(nodes)
    first = [s.occluders[0].points.copy() for s in pair.sensors]
    masks = pair.observe(nodes).mask.clone()
    pair.place_occluders(nodes)  # a second episode
    for s, pts in zip(pair.sensors, first, strict=True):
        np.testing.assert_array_equal(s.occluders[0].points, pts)
    assert torch.equal(pair.observe(nodes).mask, masks)
    one = Feedback(kidney, modality, 1, occlusion=0.3, seed=5)  # scene 0 alone
    one.place_occluders(nodes[:1])
    np.testing.assert_array_equal(one.sensors[0].occluders[0].points, first[0])
    other = Feedback(kidney, modality, 2, occlusion=0.3, seed=6)
    other.place_occluders(nodes)
    assert not np.array_equal(other.sensors[0].occluders[0].points, first[0])


@pytest.fixture(scope="module")
def liver():
    from torch_dwtbem.sim import TetMesh, default_mesh_path

    return TetMesh.load(default_mesh_path("liver"))


@pytest.mark.parametrize("mesh_name", ["kidney", "liver"])
@pytest.mark.parametrize("modality", ["curve2d", "curve3d"])
def test_curve_occlusion_fraction(request, mesh_name, modality):
    """The band hides the requested fraction of the curve's length (ShapeSignal's measure: a
    segment counts only with both ends seen) within about one segment, and only one
    contiguous run of nodes."""
    mesh = request.getfixturevalue(mesh_name)
    nodes = torch.as_tensor(mesh.nodes, dtype=torch.float64)[None].repeat(3, 1, 1)
    for fraction in (0.1, 0.3, 0.5):
        for seed in range(3):
            fb = Feedback(mesh, modality, 3, occlusion=fraction, seed=seed)
            fb.place_occluders(nodes)
            hidden = 1 - fb.observe(nodes).completeness.numpy()
            for b in range(3):
                o = fb.truth.curve(nodes[b].numpy(), fb.faces, fb.curve)
                ref = o.pixels if modality == "curve2d" else o.points
                seg = np.linalg.norm(np.diff(ref, axis=0), axis=1)
                share = seg.max() / seg.sum()
                assert abs(hidden[b] - fraction) <= share + 0.01, (fraction, seed, hidden)
                seen = fb.sensors[b].curve(nodes[b].numpy(), fb.faces, fb.curve).visible
                runs = np.flatnonzero(np.diff(np.concatenate([[1], seen, [1]]).astype(int)))
                assert len(runs) == 2, seen  # one hidden run: nothing else under the band


def test_batch_size_mismatch_raises(kidney, moved):
    nodes, pos = moved  # B = 2
    three = torch.cat([nodes, nodes[:1]])
    fb = Feedback(kidney, "contour", 2, occlusion=0.2)
    with pytest.raises(ShapeError, match=r"nodes: expected \(2, 302, 3\), got \(3, 302, 3\)"):
        fb.observe(three)
    with pytest.raises(ShapeError, match=r"nodes: expected \(2, 302, 3\), got \(1, 302, 3\)"):
        fb.observe(nodes[:1])  # (would silently use the first sensor)
    with pytest.raises(ShapeError, match="nodes: expected"):
        fb.place_occluders(nodes[:1])
    with pytest.raises(ShapeError, match="nodes: expected"):
        fb.place_occluders(three)
    with pytest.raises(ShapeError, match="nodes: expected"):
        fb.observe(nodes[:, :-1])
    with pytest.raises(ShapeError, match="batch_size"):
        Feedback(kidney, "contour", 0)
    # truth observations (targets) take any batch
    fb.place_occluders(nodes)
    for batch in (nodes[:1], three):
        sig = fb.observe(batch, truth=True)
        assert sig.values.shape[0] == len(batch) and bool(sig.mask.all())
    # commands must match the grippers (B, G)
    B, G = pos.shape[:2]
    fb3 = Feedback(kidney, "curve3d", 2)
    with pytest.raises(ShapeError, match="command.linear"):
        fb3.to_world(torch.zeros(B, G + 1, 3, dtype=torch.float64), pos)
    with pytest.raises(ShapeError, match="command.linear"):
        fb3.to_world(torch.zeros(B + 1, G, 3, dtype=torch.float64), pos)
    bad_angular = ServoCommand(torch.zeros(B, G, 3), torch.zeros(B, G + 1, 3), torch.zeros(B, G))
    with pytest.raises(ShapeError, match="command.angular"):
        fb3.to_world(bad_angular, pos)
    bad_approach = ServoCommand(torch.zeros(B, G, 2), torch.zeros(B, G), torch.zeros(B, G + 1))
    with pytest.raises(ShapeError, match="command.approach"):
        fb.to_world(bad_approach, pos)


def test_feedback_bad_options(kidney):
    with pytest.raises(ShapeError, match="modality"):
        Feedback(kidney, "depth", 1)
    with pytest.raises(ShapeError, match="occlusion"):
        Feedback(kidney, "contour", 1, occlusion=1.0)


# ----------------------------------------------------------------------------- gripper frame
def test_gripper_points(kidney, moved):
    _, pos = moved
    fb2 = Feedback(kidney, "contour", 2)
    pix, _ = fb2.camera.project(pos)
    torch.testing.assert_close(fb2.gripper_points(pos), pix)
    fb3 = Feedback(kidney, "surface", 2, surface_shape=(4, 4))
    torch.testing.assert_close(fb3.gripper_points(pos), pos)


def test_to_world_pixel_command(kidney, moved):
    _, pos = moved
    fb = Feedback(kidney, "contour", 2)
    B, G = pos.shape[:2]
    cam = fb.camera
    _, depth = cam.project(pos)
    lin = torch.zeros(B, G, 2, dtype=torch.float64)
    lin[..., 0] = 10.0
    delta, rot = fb.to_world(lin, pos)
    x_axis = torch.tensor(cam.rotation[0])  # camera x in world coordinates
    torch.testing.assert_close(delta, (10.0 * depth / cam.fx)[..., None] * x_axis)
    torch.testing.assert_close(rot, torch.zeros_like(rot))
    # a general command: the moved grippers project exactly that far in the image
    g = torch.Generator().manual_seed(0)
    lin = 8 * torch.randn(B, G, 2, generator=g, dtype=torch.float64)
    delta, _ = fb.to_world(lin, pos)
    after, depth_after = cam.project(pos + delta)
    torch.testing.assert_close(after - cam.project(pos)[0], lin, rtol=1e-9, atol=1e-9)
    torch.testing.assert_close(depth_after, depth, rtol=1e-12, atol=1e-12)


def test_to_world_angular_and_approach(kidney, moved):
    _, pos = moved
    fb = Feedback(kidney, "contour", 2)
    B, G = pos.shape[:2]
    cam = fb.camera
    angle = torch.tensor([[0.1, -0.2, 0.05], [0.3, 0.0, -0.15]], dtype=torch.float64)[:, :G]
    approach = torch.full((B, G), 0.02, dtype=torch.float64)
    cmd = ServoCommand(torch.zeros(B, G, 2, dtype=torch.float64), angle, approach)
    delta, rot = fb.to_world(cmd, pos)
    z_axis = torch.tensor(cam.rotation[2])
    torch.testing.assert_close(rot, angle[..., None] * z_axis)
    _, depth = cam.project(pos)
    torch.testing.assert_close(delta, (0.02 * depth)[..., None] * z_axis)
    # the rotation turns image directions by +angle (x right, y down): rotate a small cross of
    # world points about each gripper and measure the image angle
    R = axis_angle_to_matrix(rot)  # (B, G, 3, 3)
    arm = torch.tensor(cam.rotation[0]) * 0.005  # 5 mm along the image x axis
    p0, p1 = cam.project(pos)[0], cam.project(pos + (R @ arm[:, None])[..., 0])[0]
    d = p1 - p0
    torch.testing.assert_close(torch.atan2(d[..., 1], d[..., 0]), angle, rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("modality", ["contour", "curve3d", "surface"])
def test_noise_restarts_with_reset_noise(kidney, moved, modality):
    """Frames get fresh noise; reset_noise() replays the same frames (so every method of a
    benchmark run sees the same noise)."""
    nodes, _ = moved
    fb = Feedback(kidney, modality, 2, pixel_noise=0.5, depth_noise=5e-4, seed=4)
    first, second = fb.observe(nodes).values, fb.observe(nodes).values
    clean = Feedback(kidney, modality, 2, seed=4).observe(nodes).values
    assert not torch.equal(first, second) and not torch.equal(first, clean)
    fb.reset_noise()
    torch.testing.assert_close(fb.observe(nodes).values, first, rtol=0, atol=0)
    torch.testing.assert_close(fb.observe(nodes).values, second, rtol=0, atol=0)


def test_to_world_makes_no_tensor_on_the_default_device(kidney, moved):
    """The camera's z axis was made on the default device (CPU): every cuda bench run failed
    on its first command (a (3,) CPU tensor times a cuda one)."""
    _, pos = moved
    fb = Feedback(kidney, "contour", 2)
    B, G = pos.shape[:2]
    cmd = ServoCommand(torch.ones(B, G, 2, dtype=torch.float64),
                       torch.full((B, G), 0.1, dtype=torch.float64),
                       torch.full((B, G), 0.02, dtype=torch.float64))
    want = fb.to_world(cmd, pos)
    with torch.device("meta"):  # a tensor made without device= would land here
        got = fb.to_world(cmd, pos)
    for g, w in zip(got, want, strict=True):
        assert g.device.type == "cpu"
        torch.testing.assert_close(g, w, rtol=0, atol=0)


def test_to_world_3d_passthrough(kidney, moved):
    _, pos = moved
    fb = Feedback(kidney, "curve3d", 2)
    lin = torch.full_like(pos, 1e-3)
    ang = torch.full_like(pos, 0.01)
    delta, rot = fb.to_world(ServoCommand(lin, ang, torch.zeros(pos.shape[:2])), pos)
    torch.testing.assert_close(delta, lin)
    torch.testing.assert_close(rot, ang)


def test_to_world_bad_shape(kidney, moved):
    _, pos = moved
    fb = Feedback(kidney, "contour", 2)
    with pytest.raises(ShapeError, match="command.linear"):
        fb.to_world(torch.zeros(2, pos.shape[1] + 1, 2, dtype=torch.float64), pos)


# ----------------------------------------------------------------------------- ground truth
def test_surface_error_brute_force(kidney, moved):
    nodes, _ = moved
    rest = torch.as_tensor(kidney.nodes, dtype=torch.float64).expand_as(nodes)
    got = surface_error(nodes, rest, kidney)
    ids = sorted(set(np.asarray(kidney.surface_faces()).reshape(-1).tolist()))
    ref = [math.sqrt(float(((nodes[b, ids] - rest[b, ids]) ** 2).sum(-1).mean()))
           for b in range(2)]
    torch.testing.assert_close(got, torch.tensor(ref, dtype=torch.float64))
    assert float(got.min()) > 1e-4


def test_truth_error_contour_is_best_shift_rms(kidney, moved):
    nodes, _ = moved
    fb = Feedback(kidney, "contour", 2, occlusion=0.4)
    rest = torch.as_tensor(kidney.nodes, dtype=torch.float64).expand_as(nodes).clone()
    target = fb.observe(rest, truth=True)
    fb.place_occluders(nodes)  # must not change the ground truth
    got = fb.truth_error(nodes, target, rest)
    cur = fb.observe(nodes, truth=True)
    torch.testing.assert_close(got, best_shift_rms(cur.values, target.values))
    assert bool((got > 1.0).all())  # ~1 cm moves are many pixels
    torch.testing.assert_close(fb.truth_error(rest, target, rest),
                               torch.zeros(2, dtype=torch.float64), rtol=0, atol=1e-9)


def test_modal_occlusion_closes_hidden_runs_by_their_chords(kidney):
    """occlusion_mode='modal': a camera has no points under the occluder, so each hidden run
    of the outline becomes the chord between the seen points beside it (amodal, the default,
    keeps the true positions under the mask)."""
    import numpy as np

    from torch_dwtbem.sim.feedback import _chord_fill

    t = np.linspace(0, 2 * np.pi, 40, endpoint=False)
    pts = np.stack([100 * np.cos(t), 60 * np.sin(t)], 1)
    vis = np.ones(40, dtype=bool)
    vis[10:15] = False
    vis[[38, 39, 0, 1]] = False  # a run across the start
    out = _chord_fill(pts, vis)
    np.testing.assert_array_equal(out[vis], pts[vis])
    for run, a, b in (([10, 11, 12, 13, 14], 9, 15), ([38, 39, 0, 1], 37, 2)):
        frac = np.arange(1, len(run) + 1) / (len(run) + 1)
        np.testing.assert_allclose(out[run], pts[a] + frac[:, None] * (pts[b] - pts[a]),
                                   rtol=0, atol=1e-12)
    np.testing.assert_array_equal(_chord_fill(pts, np.ones(40, dtype=bool)), pts)
    with pytest.raises(ShapeError, match="'modal' is implemented for contours only"):
        Feedback(kidney, "surface", 1, occlusion_mode="modal")
