"""Perception: mask contours, pixel curves, depth back-projection, kiss-icp registration."""

from __future__ import annotations

import math
import warnings

import cv2
import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from torch_dwtbem import ShapeError
from torch_dwtbem.perception import (
    RegistrationError,
    contour_from_mask,
    curve_from_pixels,
    depth_to_points,
    on_image_border,
    register_point_clouds,
)
from torch_dwtbem.signals import ShapeSignal

CX, CY, A, B, ANGLE = 640, 360, 300, 150, 30.0


def shoelace(p: np.ndarray) -> float:
    x, y = p[:, 0], p[:, 1]
    return 0.5 * float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))


@pytest.fixture(scope="module")
def ellipse():
    mask = np.zeros((720, 1280), np.uint8)
    cv2.ellipse(mask, (CX, CY), (A, B), ANGLE, 0, 360, 255, -1)
    # the true ellipse, densely: geometric distance by nearest neighbour (spacing ~0.01 px,
    # so the discretisation error is below 1e-4 px)
    th = np.linspace(0, 2 * np.pi, 200_000, endpoint=False)
    c, s = math.cos(math.radians(ANGLE)), math.sin(math.radians(ANGLE))
    ex, ey = A * np.cos(th), B * np.sin(th)
    dense = np.stack([CX + ex * c - ey * s, CY + ex * s + ey * c], 1)
    return mask, cKDTree(dense)


@pytest.mark.parametrize("smooth", [0.0, 2.0])
def test_ellipse_contour_resampled_lies_on_ellipse(ellipse, smooth):
    mask, tree = ellipse
    p = contour_from_mask(mask, smooth=smooth)
    assert p.ndim == 2 and p.shape[1] == 2 and p.dtype == np.float64
    assert shoelace(p) > 0 and not np.array_equal(p[0], p[-1])
    sig = ShapeSignal.contour(torch.from_numpy(p)[None], 256)
    q = sig.points[0].numpy()
    dist, _ = tree.query(q)
    assert dist.mean() < 0.5
    step = np.linalg.norm(np.roll(q, -1, 0) - q, axis=1)
    assert step.std() / step.mean() < (0.05 if smooth == 0 else 0.005)
    if smooth:  # smoothing removes the ~5 % staircase excess of the raw chain's length
        h = ((A - B) / (A + B)) ** 2
        ramanujan = math.pi * (A + B) * (1 + 3 * h / (10 + math.sqrt(4 - 3 * h)))
        assert abs(step.sum() / ramanujan - 1) < 0.01


def test_contour_from_mask_inputs_and_all():
    mask = np.zeros((100, 200), bool)
    mask[10:40, 10:50] = True  # 30 x 40
    mask[60:90, 100:190] = True  # 30 x 90, the largest
    with pytest.warns(UserWarning, match=r"kept the largest of 2 regions .* \(44% of it\)"):
        big = contour_from_mask(mask)  # a second region that large: is the organ split?
    assert big[:, 0].min() == 100 and big[:, 0].max() == 189 and shoelace(big) > 0
    both = contour_from_mask(mask.astype(np.uint8) * 7, all=True)
    assert len(both) == 2 and np.array_equal(both[0], big)
    assert abs(shoelace(both[1])) < abs(shoelace(both[0]))
    with pytest.warns(UserWarning, match="kept the largest"):
        np.testing.assert_array_equal(contour_from_mask(torch.from_numpy(mask).float()), big)
    speck = mask.copy()
    speck[10:40, 10:50] = False
    speck[10:20, 10:20] = True  # 100 px^2 against 2,581: dropped without a word
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        np.testing.assert_array_equal(contour_from_mask(speck), big)
    # outline points are pixel centres of the region's boundary, each step 1 px (8-connected)
    steps = np.abs(np.diff(np.vstack([big, big[:1]]), axis=0)).max(1)
    assert set(np.unique(steps)) == {1.0}
    with pytest.raises(ShapeError, match="mask: expected a region"):
        contour_from_mask(np.zeros((10, 10), bool))
    with pytest.raises(ShapeError, match=r"mask: expected \(H, W\), got \(2, 10, 10\)"):
        contour_from_mask(np.zeros((2, 10, 10), bool))
    with pytest.raises(ShapeError, match="smooth"):
        contour_from_mask(mask, smooth=-1)


def test_on_image_border_marks_the_outline_along_the_frame():
    """An organ cut by the image's edge: the outline's run along the frame is not its
    boundary; on_image_border finds exactly those points, as a visibility mask."""
    m = np.zeros((80, 120), np.uint8)
    cv2.ellipse(m, (100, 40), (40, 25), 0, 0, 360, 1, -1)  # cut at x = 119
    c = contour_from_mask(m)
    edge = on_image_border(c, m.shape)
    assert set(c[edge, 0]) == {119.0} and edge.sum() == int(m[:, 119].sum())
    assert not on_image_border(c + [-5, 0], m.shape).any()
    assert on_image_border(c + [-5, 0], (80, 120, 3), margin=6).sum() >= edge.sum()
    sig = ShapeSignal.contour(torch.as_tensor(c)[None], 64, torch.as_tensor(~edge)[None])
    assert 0.6 < float(sig.completeness[0]) < 0.95
    with pytest.raises(ShapeError, match=r"points: expected \(P, 2\)"):
        on_image_border(np.zeros((4, 3)), m.shape)
    with pytest.raises(ShapeError, match="image_shape"):
        on_image_border(c, (80,))
    with pytest.raises(ShapeError, match="margin"):
        on_image_border(c, m.shape, margin=-1)


def test_curve_from_pixels_orders_a_drawn_curve():
    x = np.arange(40, 600)
    y = (200 + 80 * np.sin(x / 70.0)).round().astype(np.int32)
    img = np.zeros((400, 640), np.uint8)
    cv2.polylines(img, [np.stack([x, y], 1).reshape(-1, 1, 2)], False, 255, 1)
    ys, xs = np.nonzero(img)
    pix = np.stack([xs, ys], 1)[np.random.default_rng(0).permutation(len(xs))]
    for src in (pix, img):
        c = curve_from_pixels(src)
        step = np.linalg.norm(np.diff(c, axis=0), axis=1)
        assert step.max() <= math.sqrt(2) + 1e-9  # a connected chain, no jumps
        assert len(c) > 0.9 * len(x)
        np.testing.assert_allclose(c[0], [40, y[0]], atol=1.5)  # starts at the smaller x
        np.testing.assert_allclose(c[-1], [599, y[-1]], atol=1.5)
        assert (np.diff(c[:, 0]) >= 0).all()  # a graph of x: ordered along x
    rev = curve_from_pixels(pix, start=(600, 0))
    np.testing.assert_allclose(rev[0], [599, y[-1]], atol=1.5)
    # two pieces: the larger is kept, and the warning says how much was dropped
    gap = pix[(pix[:, 0] < 300) | (pix[:, 0] > 305)]
    with pytest.warns(UserWarning, match=r"form 2 pieces .* kept the largest"):
        part = curve_from_pixels(gap)
    assert len(part) < 0.6 * len(x)
    bridged = curve_from_pixels(gap, radius=8.0)  # (longer links: fewer points on the path)
    np.testing.assert_allclose(bridged[[0, -1], 0], [40, 599], atol=1.5)
    assert len(curve_from_pixels(pix, smooth=np.int64(2))) == len(c)  # numpy ints are numbers
    with pytest.raises(ShapeError, match="pixels: expected at least 2"):
        curve_from_pixels(np.array([[1.0, 2.0]]))
    with pytest.raises(ShapeError, match="pixels: expected finite"):
        curve_from_pixels(np.array([[1.0, 2.0], [np.nan, 3.0], [4.0, 4.0]]))


def test_depth_to_points():
    fx, fy, cx, cy = 500.0, 520.0, 32.0, 24.0
    v, u = np.mgrid[0:48, 0:64].astype(np.float64)
    depth = 0.4 + 0.001 * u  # a tilted plane
    depth[5, 7] = 0.0
    depth[10, 3] = np.nan
    depth[20, 30] = np.inf
    pts, mask = depth_to_points(depth, fx, fy, cx, cy)
    assert pts.shape == (48, 64, 3) and mask.shape == (48, 64) and mask.dtype == bool
    assert not mask[5, 7] and not mask[10, 3] and not mask[20, 30] and mask.sum() == 48 * 64 - 3
    assert np.isnan(pts[~mask]).all()
    z = depth[mask]
    np.testing.assert_allclose(pts[mask][:, 0], (u[mask] - cx) * z / fx)
    np.testing.assert_allclose(pts[mask][:, 1], (v[mask] - cy) * z / fy)
    # re-projection gives the pixel back
    np.testing.assert_allclose(fx * pts[mask][:, 0] / pts[mask][:, 2] + cx, u[mask])
    p2, m2 = depth_to_points(depth, fx, fy, cx, cy, stride=2)
    assert p2.shape == (24, 32, 3)
    np.testing.assert_array_equal(p2[m2], pts[::2, ::2][m2])
    # tensors: batched, differentiable, and straight into a surface signal
    d = torch.tensor(np.stack([depth, depth]), requires_grad=True)
    tp, tm = depth_to_points(d, fx, fy, cx, cy, stride=4)
    assert tp.shape == (2, 12, 16, 3) and tm.dtype == torch.bool
    tp[tm].sum().backward()
    assert torch.isfinite(d.grad).all() and d.grad.abs().sum() > 0
    sig = ShapeSignal.surface(tp.detach(), tm)
    assert sig.values.shape == (2, 3, 12, 16) and bool(sig.mask.eq(tm).all())
    with pytest.raises(ShapeError, match="fx, fy"):
        depth_to_points(depth, -1.0, fy, cx, cy)
    with pytest.raises(ShapeError, match="stride"):
        depth_to_points(depth, fx, fy, cx, cy, stride=0)


# --------------------------------------------------------------------------- kiss-icp
@pytest.fixture(scope="module")
def organ_patch():
    """A curved, bumpy height field ~10 x 8 cm (metres), 100 x 80 samples."""
    u, v = np.meshgrid(np.linspace(-0.05, 0.05, 100), np.linspace(-0.04, 0.04, 80))
    z = (0.02 * np.exp(-(u / 0.05) ** 2 - (v / 0.04) ** 2) + 0.003 * np.sin(120 * u)
         * np.cos(90 * v) + 0.004 * (u / 0.05) * (v / 0.04))
    return np.stack([u, v, z], -1).reshape(-1, 3)


def moved(points, degrees, translation, seed=0, noise=2e-4):
    g = np.random.default_rng(seed)
    axis = np.array([1.0, 2.0, 3.0]) / math.sqrt(14)
    R = Rotation.from_rotvec(math.radians(degrees) * axis).as_matrix()
    target = points @ R.T + translation + g.normal(0, noise, points.shape)
    source = points + g.normal(0, noise, points.shape)
    return source, target, R


def rotation_error_deg(Ra, Rb):
    return math.degrees(np.linalg.norm(Rotation.from_matrix(Ra @ Rb.T).as_rotvec()))


def test_kiss_icp_recovers_small_motion(organ_patch):
    t = np.array([0.008, -0.005, 0.003])  # ~1 cm
    source, target, R = moved(organ_patch, 10.0, t)
    res = register_point_clouds(source, target, voxel_size=0.0025)
    assert res.success, res.message
    assert rotation_error_deg(res.rotation, R) < 1.0
    assert np.linalg.norm(res.translation - t) < 1e-3
    assert res.fitness > 0.95 and res.rmse < 1e-3
    np.testing.assert_allclose(res.apply(organ_patch), organ_patch @ R.T + t, atol=2e-3)
    np.testing.assert_allclose(res.transform[:3, :3], res.rotation)


def test_kiss_icp_reports_failure(organ_patch):
    # large motions: ICP may or may not converge, but the success flag must tell the truth
    t = np.array([0.01, 0.0, 0.0])
    failed = None
    for seed, degrees in enumerate((60.0, 90.0, 120.0)):
        source, target, R = moved(organ_patch, degrees, t, seed=seed)
        res = register_point_clouds(source, target, prealign="centroid")
        right = rotation_error_deg(res.rotation, R) < 1.0
        assert res.success == right, (degrees, res.message)
        if not res.success:
            failed = (source, target, R)
            assert "registration failed" in res.message and "fitness" in res.message
    assert failed is not None  # beyond its basin ICP does fail, and says so
    with pytest.raises(RegistrationError, match="registration failed"):
        register_point_clouds(*failed[:2], raise_on_failure=True)
    # garbage: a random cloud is not the patch
    junk = np.random.default_rng(2).uniform(-0.05, 0.05, (5000, 3))
    res = register_point_clouds(failed[0], junk)
    assert not res.success and "registration failed" in res.message
    # PCA pre-alignment brings the distinct principal axes together first: it recovers the
    # motion the centroid pre-alignment failed on
    res = register_point_clouds(failed[0], failed[1], prealign="pca")
    assert res.success, res.message
    assert rotation_error_deg(res.rotation, failed[2]) < 1.0
    assert np.linalg.norm(res.translation - t) < 1e-3


def test_kiss_icp_bad_input(organ_patch):
    bad = organ_patch.copy()
    bad[3, 1] = np.nan
    with pytest.raises(ShapeError, match="source: expected finite"):
        register_point_clouds(bad, organ_patch)
    with pytest.raises(ShapeError, match=r"target: expected \(P, 3\), got \(8000, 2\)"):
        register_point_clouds(organ_patch, organ_patch[:, :2])
    with pytest.raises(ShapeError, match="voxel_size"):
        register_point_clouds(organ_patch, organ_patch, voxel_size=0.0)
    with pytest.raises(ShapeError, match="prealign"):
        register_point_clouds(organ_patch, organ_patch, prealign="icp")
    # kernel 0 or NaN aborted the whole process inside kiss-icp (SOPHUS_ENSURE in SO3::exp)
    for kwargs, name in ((dict(kernel=0.0), "kernel"), (dict(kernel=float("nan")), "kernel"),
                         (dict(max_iterations=0), "max_iterations"), (dict(threads=-1), "threads"),
                         (dict(max_correspondence_distance=-1.0), "max_correspondence_distance")):
        with pytest.raises(ShapeError, match=name):
            register_point_clouds(organ_patch, organ_patch, **kwargs)


def test_negative_integer_masks_are_inside():
    """Non-zero is inside for integer masks: a 255 label stored as int8 reads -1."""
    ref = np.zeros((20, 30), np.uint8)
    ref[5:15, 5:20] = 1
    for dtype in (np.int8, np.int16, np.int64):
        m = ref.astype(dtype) * -1
        np.testing.assert_array_equal(contour_from_mask(m), contour_from_mask(ref))
    line = np.zeros((10, 20), np.int8)
    line[3, 2:15] = -1
    np.testing.assert_array_equal(curve_from_pixels(line), curve_from_pixels(line != 0))
    # floats keep the > 0.5 threshold: a -1 float mask is empty
    with pytest.raises(ShapeError, match="empty mask"):
        contour_from_mask(-ref.astype(np.float64))


def test_depth_to_points_negative_stride_views():
    """Flipped / transposed numpy views back-project as their copies do."""
    depth = np.random.default_rng(0).uniform(1.0, 2.0, (4, 5))
    for view in (depth[::-1], depth[:, ::-2], depth.T[::-1]):
        pts, mask = depth_to_points(view, 100.0, 100.0, 2.0, 1.5)
        ref, ref_mask = depth_to_points(view.copy(), 100.0, 100.0, 2.0, 1.5)
        np.testing.assert_array_equal(pts, ref)
        np.testing.assert_array_equal(mask, ref_mask)
        np.testing.assert_allclose(pts[..., 2], view)


def test_curve_from_pixels_refuses_3d_points():
    """(P, 3) 3D points were read as a 3-pixel-wide mask: a curve of pixel indices came back."""
    from torch_dwtbem._checks import ShapeError
    from torch_dwtbem.perception import curve_from_pixels

    t = np.linspace(0, 1, 10)
    pts3 = np.stack([0.1 * t, 0.05 * t**2, 0.3 + 0.01 * t], 1)
    with pytest.raises(ShapeError, match=r"\(P, 3\) float64 values look like 3D points"):
        curve_from_pixels(pts3)
    # integer 3D points (voxel indices) likewise (they were read as a mask, with a warning)
    with pytest.raises(ShapeError, match=r"\(P, 3\) int64 values look like 3D points"):
        curve_from_pixels(np.stack([np.arange(10), np.arange(10) // 2, np.full(10, 7)], 1))
    mask = np.zeros((5, 3))
    mask[:, 1] = 1.0  # a binary float mask three pixels wide is still a mask
    assert len(curve_from_pixels(mask)) >= 2
    mask = np.zeros((5, 3), np.uint8)
    mask[:, 1] = 255  # and a 0/255 one
    assert len(curve_from_pixels(mask)) >= 2


def test_an_integer_mask_with_grey_values_warns():
    """Integer masks count every non-zero pixel as inside, so a JPEG-compressed 0/255 mask or
    a uint8 probability map gave an inflated, ragged outline without a word."""
    import cv2

    m = np.zeros((120, 160), np.uint8)
    cv2.circle(m, (80, 60), 30, 255, -1)
    soft = cv2.GaussianBlur(m, (0, 0), 8)
    with pytest.warns(UserWarning, match=r"more than one non-zero value .* mask > 127"):
        grown = contour_from_mask(soft)
    assert abs(shoelace(grown)) > abs(shoelace(contour_from_mask(soft > 127)))
    import warnings

    with warnings.catch_warnings():  # one label value (any sign): no warning
        warnings.simplefilter("error")
        contour_from_mask(m)
        contour_from_mask((m > 0).astype(np.int8) * -1)


def test_perception_parameters_are_checked():
    """Strings were accepted as numbers (radius="2", fx="100") or failed in numpy/OpenCV
    (voxel_size="0.01", min_points="4"); a NaN start, complex pixels and complex or bool depth
    were taken silently."""
    from torch_dwtbem._checks import ShapeError
    from torch_dwtbem.perception import (
        contour_from_mask,
        curve_from_pixels,
        depth_to_points,
        register_point_clouds,
    )

    pts = np.stack([np.arange(10.0), np.zeros(10)], 1)
    mask = np.zeros((20, 20), np.uint8)
    mask[5:15, 5:15] = 1
    depth = np.ones((4, 4))
    cloud = np.random.default_rng(0).random((50, 3))
    for call, message in [
        (lambda: curve_from_pixels(pts, radius="2"), "radius: expected None or a positive"),
        (lambda: curve_from_pixels(pts, start=(np.nan, 0)), r"start: expected a finite \(x, y\)"),
        (lambda: curve_from_pixels(pts, start=(1, 2, 3)), r"start: expected a finite \(x, y\)"),
        (lambda: curve_from_pixels(pts.astype(complex)), "pixels: expected real values"),
        (lambda: contour_from_mask(mask, min_points="4"), "min_points: expected a number >= 1"),
        (lambda: depth_to_points(depth, "100", 100, 2, 2), "fx: expected a finite number"),
        (lambda: depth_to_points(depth.astype(complex), 100, 100, 2, 2), "depth: expected real"),
        (lambda: depth_to_points(depth.astype(bool), 100, 100, 2, 2), "depth: expected real"),
        (lambda: register_point_clouds(cloud, cloud, voxel_size="0.01"),
         "voxel_size: expected a positive number"),
    ]:
        with pytest.raises(ShapeError, match=message):
            call()
    assert curve_from_pixels(pts, start=(9, 0))[0].tolist() == [9.0, 0.0]


def test_perception_numbers_may_be_0d_tensors_or_arrays():
    """The new checks first refused what float() had taken: intrinsics read from a tensor
    matrix, a tensor radius or voxel size, a float min_points, a (1, 2) start."""
    from torch_dwtbem.perception import contour_from_mask, curve_from_pixels, depth_to_points

    K = torch.tensor([[100.0, 0.0, 2.0], [0.0, 100.0, 2.0], [0.0, 0.0, 1.0]])
    a = depth_to_points(np.ones((4, 4)), K[0, 0], K[1, 1], K[0, 2], K[1, 2])
    b = depth_to_points(np.ones((4, 4)), 100.0, 100.0, 2.0, 2.0)
    np.testing.assert_array_equal(np.asarray(a[0]), np.asarray(b[0]))
    pts = np.stack([np.arange(10.0), np.zeros(10)], 1)
    got = curve_from_pixels(pts, radius=torch.tensor(2.0), start=np.array([[9.0, 0.0]]))
    assert got[0].tolist() == [9.0, 0.0]
    mask = np.zeros((20, 20), np.uint8)
    mask[5:15, 5:15] = 1
    assert contour_from_mask(mask, min_points=3.0).shape[1] == 2
