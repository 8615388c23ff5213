"""Tests of the virtual camera (torch_dwtbem.sim.camera) against closed-form geometry."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from torch_dwtbem import ShapeError
from torch_dwtbem.sim.camera import (
    CameraSensor,
    PinholeCamera,
    default_camera_for,
    draw_occluders,
    observe_contour,
    observe_curve,
    observe_features,
    observe_points,
    observe_surface,
    occluder_hiding_outline,
    occluder_hiding_points,
    point_cloud,
    render_depth,
    render_silhouette,
    shaft,
    tool_head,
)


def icosphere(subdivisions: int, radius: float = 1.0, centre=(0.0, 0.0, 0.0)):
    """Unit icosahedron subdivided ``subdivisions`` times, vertices on the sphere, faces CCW
    seen from outside."""
    t = (1 + 5**0.5) / 2
    verts = [(-1, t, 0), (1, t, 0), (-1, -t, 0), (1, -t, 0), (0, -1, t), (0, 1, t),
             (0, -1, -t), (0, 1, -t), (t, 0, -1), (t, 0, 1), (-t, 0, -1), (-t, 0, 1)]
    faces = [(0, 11, 5), (0, 5, 1), (0, 1, 7), (0, 7, 10), (0, 10, 11), (1, 5, 9), (5, 11, 4),
             (11, 10, 2), (10, 7, 6), (7, 1, 8), (3, 9, 4), (3, 4, 2), (3, 2, 6), (3, 6, 8),
             (3, 8, 9), (4, 9, 5), (2, 4, 11), (6, 2, 10), (8, 6, 7), (9, 8, 1)]
    v = [np.array(p, float) / np.linalg.norm(p) for p in verts]
    for _ in range(subdivisions):
        cache: dict = {}

        def mid(a, b, cache=cache):
            key = (min(a, b), max(a, b))
            if key not in cache:
                m = v[a] + v[b]
                v.append(m / np.linalg.norm(m))
                cache[key] = len(v) - 1
            return cache[key]

        new = []
        for a, b, c in faces:
            ab, bc, ca = mid(a, b), mid(b, c), mid(c, a)
            new += [(a, ab, ca), (b, bc, ab), (c, ca, bc), (ab, bc, ca)]
        faces = new
    return np.array(v) * radius + np.asarray(centre), np.array(faces, dtype=np.int64)


def grid_mesh(n: int, size: float, height=None):
    """(n x n)-node square grid in the plane z = height(x, y), two triangles per cell (CCW
    seen from +z)."""
    xs = np.linspace(-size / 2, size / 2, n)
    X, Y = np.meshgrid(xs, xs)
    Z = np.zeros_like(X) if height is None else height(X, Y)
    nodes = np.stack([X, Y, Z], -1).reshape(-1, 3)
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = idx[:-1, :-1], idx[:-1, 1:], idx[1:, :-1], idx[1:, 1:]
    faces = np.concatenate([np.stack([a, b, d], -1).reshape(-1, 3),
                            np.stack([a, d, c], -1).reshape(-1, 3)])
    return nodes, faces, idx


@pytest.fixture(scope="module")
def sphere():
    R, dist = 0.05, 0.5
    nodes, faces = icosphere(4, R)
    cam = PinholeCamera.look_at((0.0, 0.0, dist), (0.0, 0.0, 0.0))
    return cam, nodes, faces, R, dist


# --------------------------------------------------------------------------- camera model


def test_look_at_axes_and_intrinsics():
    cam = PinholeCamera.look_at((0.1, 0.2, 0.5), (0.1, 0.2, 0.0), (0, 1, 0), f=1000)
    # top-down: world x -> image right, world y -> image up, depth = height difference
    px, z = cam.project(np.array([[0.1, 0.2, 0.0], [0.11, 0.2, 0.0], [0.1, 0.21, 0.0]]))
    np.testing.assert_allclose(z, 0.5)
    np.testing.assert_allclose(px[0], [cam.cx, cam.cy])
    np.testing.assert_allclose(px[1] - px[0], [1000 * 0.01 / 0.5, 0.0], atol=1e-9)
    np.testing.assert_allclose(px[2] - px[0], [0.0, -1000 * 0.01 / 0.5], atol=1e-9)
    np.testing.assert_allclose(cam.position, [0.1, 0.2, 0.5], atol=1e-15)
    np.testing.assert_allclose(cam.camera_to_world @ cam.world_to_camera, np.eye(4), atol=1e-15)
    fov_cam = PinholeCamera.look_at((0, 0, 1), (0, 0, 0), fov=90.0, width=640, height=480)
    assert fov_cam.fx == pytest.approx(320.0)
    assert (fov_cam.cx, fov_cam.cy) == (319.5, 239.5)
    # a horizontal view defaults to world +z up: z up appears as image y decreasing
    side = PinholeCamera.look_at((1.0, 0, 0), (0, 0, 0))
    p, _ = side.project(np.array([[0, 0, 0.0], [0, 0, 0.1]]))
    assert p[1, 1] < p[0, 1]


def test_project_unproject_round_trip(dtype):
    rng = np.random.default_rng(1)
    cam = PinholeCamera.look_at((0.3, -0.2, 0.6), (0.0, 0.05, 0.0), f=1322)
    pts = rng.uniform(-0.1, 0.1, (5, 7, 3))
    px, z = cam.project(pts)
    assert px.shape == (5, 7, 2) and z.shape == (5, 7) and px.dtype == np.float64
    np.testing.assert_allclose(cam.unproject(px, z), pts, atol=1e-12)
    cpts = cam.to_camera(pts)
    np.testing.assert_allclose(cam.unproject(px, z, frame="camera"), cpts, atol=1e-12)
    # torch in, torch out, same dtype, differentiable
    t = torch.tensor(pts, dtype=dtype, requires_grad=True)
    tpx, tz = cam.project(t)
    assert isinstance(tpx, torch.Tensor) and tpx.dtype == dtype
    tol = dict(rtol=1e-5, atol=1e-3) if dtype == torch.float32 else dict(rtol=1e-12, atol=1e-9)
    np.testing.assert_allclose(tpx.detach().numpy(), px, **tol)
    back = cam.unproject(tpx, tz)
    back.sum().backward()
    np.testing.assert_allclose(back.detach().numpy(), pts, atol=1e-5 if dtype == torch.float32
                               else 1e-12)
    assert t.grad is not None and torch.isfinite(t.grad).all()


def test_integer_tensors_are_taken_as_float64():
    cam = PinholeCamera.look_at((0.1, -0.2, 0.5), (0.0, 0.0, 0.0), f=1000)
    ints = torch.tensor([[0, 0, 0], [0, 0, -1], [1, 0, -2]])  # all in front of the camera
    floats = ints.to(torch.float64)
    px, z = cam.project(ints)
    ref_px, ref_z = cam.project(floats.numpy())
    assert px.dtype == torch.float64 and z.dtype == torch.float64
    np.testing.assert_allclose(px.numpy(), ref_px, rtol=0, atol=1e-12)
    np.testing.assert_allclose(z.numpy(), ref_z, rtol=0, atol=1e-12)
    for f in (cam.to_camera, cam.to_world, cam.vector_to_world, cam.vector_to_camera):
        torch.testing.assert_close(f(ints), f(floats))
    shift = cam.pixel_displacement_to_camera(torch.tensor([[10, 0]]), 0.5)
    torch.testing.assert_close(shift, torch.tensor([[10 * 0.5 / 1000, 0.0, 0.0]],
                                                   dtype=torch.float64))


def test_unproject_depth_map_tensor_in_tensor_out(dtype):
    cam = PinholeCamera.look_at((0, 0, 0.5), (0, 0, 0), f=100, width=4, height=3)
    depth = np.random.default_rng(0).uniform(0.4, 0.6, (3, 4))
    depth[1, 2] = np.nan
    ref = cam.unproject(depth)
    d = torch.tensor(depth, dtype=dtype, requires_grad=True)
    out = cam.unproject(d)
    assert isinstance(out, torch.Tensor) and out.dtype == dtype and out.shape == (3, 4, 3)
    tol = 1e-6 if dtype == torch.float32 else 1e-14
    np.testing.assert_allclose(out.detach().numpy(), ref, rtol=0, atol=tol, equal_nan=True)
    # differentiable: z of each camera-frame point is its depth
    cam_pts = cam.unproject(d, frame="camera")
    cam_pts[..., 2].nan_to_num().sum().backward()
    expect = np.where(np.isnan(depth), 0.0, 1.0)
    np.testing.assert_allclose(d.grad.numpy(), expect)
    # numpy pixels with negative strides next to tensor depths
    pix = np.stack(np.meshgrid(np.arange(4.0), np.arange(3.0)), -1)[::-1]
    flipped = cam.unproject(pix, torch.tensor(depth[::-1].copy()))
    np.testing.assert_allclose(flipped.numpy(), ref[::-1], equal_nan=True)
    assert isinstance(cam.unproject(torch.ones(3, 4, dtype=torch.int64)), torch.Tensor)


def test_pixel_size_velocities_and_default_camera():
    nodes, faces = icosphere(2, 1.0)
    nodes = nodes * [0.14, 0.08, 0.07] + [0.02, -0.01, 0.07]  # liver-sized, resting on z = 0
    cam = default_camera_for(nodes)
    np.testing.assert_allclose(cam.position[:2], [0.02, -0.01], atol=1e-12)
    assert cam.position[2] == pytest.approx(0.5)
    px, z = cam.project(nodes)
    assert cam.in_image(px).all()
    # 1 px ~ 0.33 mm at mid-height (method.md section 9)
    assert cam.pixel_size_at(0.5 - 0.07) == pytest.approx(0.33e-3, rel=0.03)
    # a 1 px image displacement at depth z is z / f metres; velocities rotate into the world
    dv = cam.pixel_displacement_to_camera(np.array([1.0, 0.0]), 0.4)
    np.testing.assert_allclose(dv, [0.4 / cam.fx, 0, 0])
    np.testing.assert_allclose(cam.vector_to_world(np.array([0.0, 1.0, 0.0])), [0, -1, 0],
                               atol=1e-15)  # image down = world -y from above
    tw = cam.twist_to_world(torch.tensor([[1.0, 0, 0, 0, 0, 1.0]], dtype=torch.float64))
    np.testing.assert_allclose(tw.numpy(), [[1, 0, 0, 0, 0, -1]], atol=1e-15)
    np.testing.assert_allclose(cam.vector_to_camera(cam.vector_to_world(dv)), dv, atol=1e-15)
    # a mesh too large to fit at 0.5 m raises the camera until it fits
    big = cam.project(nodes * [4, 4, 1])[0]
    assert not cam.in_image(big).all()
    assert cam_fits(default_camera_for(nodes * [4, 4, 1]), nodes * [4, 4, 1])


def cam_fits(cam, nodes):
    return bool(cam.in_image(cam.project(nodes)[0]).all())


def test_bad_input_raises():
    with pytest.raises(ShapeError, match="fx"):
        PinholeCamera(-1.0, 1.0, 0.0, 0.0)
    with pytest.raises(ShapeError, match="world_to_camera"):
        PinholeCamera(1.0, 1.0, 0.0, 0.0, world_to_camera=np.diag([1.0, 1.0, -1.0, 1.0]))
    with pytest.raises(ShapeError, match="up"):
        PinholeCamera.look_at((0, 0, 1), (0, 0, 0), (0, 0, 1))
    cam = PinholeCamera.look_at((0, 0, 1), (0, 0, 0))
    nodes, faces = icosphere(1, 0.1)
    with pytest.raises(ShapeError, match="faces"):
        render_silhouette(cam, nodes, faces + len(nodes))
    with pytest.raises(ShapeError, match="nodes"):
        render_silhouette(cam, nodes[:, :2], faces)
    with pytest.raises(ShapeError, match="nodes"):
        render_depth(cam, np.full_like(nodes, np.nan), faces)
    with pytest.raises(ShapeError, match="pixel_noise"):
        observe_contour(cam, nodes, faces, pixel_noise=-1)
    with pytest.raises(ShapeError, match="points"):
        cam.project(np.zeros((4, 2)))
    with pytest.raises(ShapeError, match="occluders"):
        render_silhouette(cam, nodes, faces, occluders=[object()])
    with pytest.raises(ShapeError, match="radius"):
        tool_head((0, 0, 0), 0.0)


# --------------------------------------------------------------------------- rendering


def test_sphere_silhouette_is_the_predicted_circle(sphere):
    cam, nodes, faces, R, dist = sphere
    predicted = cam.fx * R / np.sqrt(dist**2 - R**2)  # tangent cone of the sphere
    sil = render_silhouette(cam, nodes, faces)
    assert sil.mask.dtype == np.uint8 and sil.mask.shape == (720, 1280)
    area_radius = np.sqrt((sil.mask > 0).sum() / np.pi)
    assert abs(area_radius - predicted) < 1.0
    obs = observe_contour(cam, nodes, faces)
    pts = obs.points
    assert pts.dtype == np.float64 and obs.visible.all()
    # circle fit (algebraic, Kasa): centre and radius
    A = np.c_[2 * pts, np.ones(len(pts))]
    sol = np.linalg.lstsq(A, (pts**2).sum(1), rcond=None)[0]
    centre, radius = sol[:2], np.sqrt(sol[2] + sol[:2] @ sol[:2])
    assert abs(radius - predicted) < 1.0
    np.testing.assert_allclose(centre, [cam.cx, cam.cy], atol=0.5)
    # ordered, positive shoelace area, no repeated end point
    x, y = pts[:, 0], pts[:, 1]
    assert np.dot(x, np.roll(y, -1)) - np.dot(np.roll(x, -1), y) > 0
    assert np.abs(np.diff(pts, axis=0)).max() <= 1.0 and not np.array_equal(pts[0], pts[-1])
    # back-face culling of a closed outward mesh changes at most a few rim pixels
    culled = render_silhouette(cam, nodes, faces, cull="back").mask
    assert (culled != sil.mask).sum() < 0.05 * len(pts) and not (culled > sil.mask).any()


def test_plane_depth_is_exact():
    # a tilted plane n . x = c in front of an oblique camera, two big triangles covering the view
    cam = PinholeCamera.look_at((0.05, -0.1, 0.5), (0.0, 0.0, 0.0), (0, 1, 0))
    n = np.array([0.2, -0.1, 1.0])
    n /= np.linalg.norm(n)
    c = 0.01
    u = np.cross(n, [1.0, 0, 0])
    u /= np.linalg.norm(u)
    w = np.cross(n, u)
    p0 = c * n
    quad = np.array([p0 + 0.8 * (a * u + b * w) for a, b in [(-1, -1), (1, -1), (1, 1), (-1, 1)]])
    faces = np.array([[0, 1, 2], [0, 2, 3]])
    dr = render_depth(cam, quad, faces)
    assert dr.valid.all() and dr.depth.dtype == np.float64
    assert set(np.unique(dr.triangle)) == {0, 1}
    # analytic ray-plane depth at every pixel centre, in world coordinates
    rows, cols = np.mgrid[0:720, 0:1280]
    dirs_cam = np.stack([(cols - cam.cx) / cam.fx, (rows - cam.cy) / cam.fy,
                         np.ones(rows.shape)], -1)
    dirs = dirs_cam @ cam.rotation  # camera -> world, z_cam component 1
    t = (c - n @ cam.position) / (dirs @ n)
    np.testing.assert_allclose(dr.depth, t, rtol=0, atol=1e-9)
    # organised point cloud: on the plane, in both frames
    pc = point_cloud(cam, dr, stride=8)
    assert pc.points.shape == (90, 160, 3) and pc.valid.all()
    np.testing.assert_allclose(pc.points @ n, c, atol=1e-9)
    pcc = point_cloud(cam, dr.depth, stride=8, frame="camera")
    np.testing.assert_allclose(cam.to_world(pcc.points), pc.points, atol=1e-12)
    # the interface's depth-map form of unproject
    full = cam.unproject(dr.depth)
    np.testing.assert_allclose(full[::8, ::8], pc.points, atol=1e-12)
    # no depth at or behind the camera, as perception.depth_to_points (depth -1 was a point)
    bad = dr.depth.copy()
    bad[0, 0], bad[0, 8] = 0.0, -1.0
    pcb = point_cloud(cam, bad, stride=8, frame="camera")
    assert not pcb.valid[0, :2].any() and pcb.valid[0, 2:].all()
    assert np.isnan(pcb.points[0, :2]).all()
    assert point_cloud(cam, dr, stride=np.int64(8)).points.shape == (90, 160, 3)


def test_sphere_depth_matches_ray_casting(sphere):
    cam, nodes, faces, R, dist = sphere
    dr = render_depth(cam, nodes, faces, cull="back")
    rows, cols = np.nonzero(dr.valid)
    r = np.hypot(cols - cam.cx, rows - cam.cy)
    sel = np.flatnonzero(r < 120)[::97]
    rays = cam.rays(np.stack([cols[sel], rows[sel]], -1).astype(float))
    # exact sphere: |t ray - (0, 0, d)| = R, nearest root; the mesh lies within its sagitta
    a = (rays**2).sum(1)
    b = -2 * rays[:, 2] * dist
    t = (-b - np.sqrt(b * b - 4 * a * (dist**2 - R**2))) / (2 * a)
    sagitta = R - np.linalg.norm(nodes[faces].mean(1), axis=1).min()
    err = dr.depth[rows[sel], cols[sel]] - t
    assert (err >= -1e-9).all() and (err < 3 * sagitta).all()


def test_occluder_hides_exactly_what_it_covers(sphere):
    cam, nodes, faces, R, dist = sphere
    occs = [shaft((-0.1, -0.02, 0.06), (0.0, 0.0, 0.06), 0.004),
            tool_head((cam.cx + 120.0, cam.cy + 40.0), 15.0, frame="pixels")]
    drawn = draw_occluders(cam, occs)
    sil = render_silhouette(cam, nodes, faces, occluders=occs)
    free = render_silhouette(cam, nodes, faces)
    np.testing.assert_array_equal(sil.mask, free.mask)  # the amodal mask is unchanged
    hidden = (sil.mask > 0) & (sil.visible == 0)
    np.testing.assert_array_equal(hidden, drawn & (free.mask > 0))
    assert hidden.sum() > 500
    # depth invalid exactly there
    dr = render_depth(cam, nodes, faces, occluders=occs)
    dfree = render_depth(cam, nodes, faces)
    np.testing.assert_array_equal(dr.valid, dfree.valid & ~drawn)
    np.testing.assert_array_equal(dr.depth[dr.valid], dfree.depth[dr.valid])
    # contour samples: flagged by their pixel, and geometrically: well inside -> hidden,
    # well outside -> visible (distance to the projected shaft axis / disc centre)
    obs = observe_contour(cam, nodes, faces, occluders=occs)
    ij = np.round(obs.points).astype(int)
    np.testing.assert_array_equal(obs.visible, ~drawn[ij[:, 1], ij[:, 0]])
    (p0, p1), zz = cam.project(occs[0].points)
    r0 = cam.fx * 0.004 / zz.max()  # smallest projected radius along the shaft
    r1 = cam.fx * 0.004 / zz.min()
    seg = p1 - p0
    s = np.clip((obs.points - p0) @ seg / (seg @ seg), 0, 1)
    d_shaft = np.linalg.norm(obs.points - (p0 + s[:, None] * seg), axis=1)
    d_head = np.linalg.norm(obs.points - occs[1].points[0], axis=1)
    inside = (d_shaft < r0 - 1.0) | (d_head < 15.0 - 1.0)
    outside = (d_shaft > r1 + 1.0) & (d_head > 15.0 + 1.0)
    assert inside.sum() > 10 and outside.sum() > 500
    assert not obs.visible[inside].any() and obs.visible[outside].all()
    # surface samples and tracked points under the occluders are hidden, the others seen
    surf = observe_surface(cam, nodes, faces, shape=(64, 64), occluders=occs)
    on_tissue = observe_surface(cam, nodes, faces, shape=(64, 64)).valid
    under = drawn[np.round(surf.pixels[..., 1]).astype(int), np.round(surf.pixels[..., 0])
                  .astype(int)]
    np.testing.assert_array_equal(surf.valid, on_tissue & ~under)
    assert (on_tissue & under).sum() > 20
    front = np.flatnonzero(nodes[:, 2] > 0.3 * R)
    feat = observe_features(cam, nodes, faces, front, occluders=occs)
    fij = np.round(cam.project(nodes[front])[0]).astype(int)
    np.testing.assert_array_equal(feat.visible, ~drawn[fij[:, 1], fij[:, 0]])
    assert (~feat.visible).sum() > 5


def test_occluder_helpers_hit_requested_fractions(sphere):
    cam, nodes, faces, R, dist = sphere
    obs = observe_contour(cam, nodes, faces)
    band = occluder_hiding_outline(obs.points, 0.4, start=0.1, width=30.0)
    hidden = observe_contour(cam, nodes, faces, occluders=[band])
    assert abs((1 - hidden.completeness) - 0.4) < 0.02
    # one contiguous hidden arc (cyclically)
    flips = np.count_nonzero(np.diff(np.r_[hidden.visible, hidden.visible[:1]].astype(int)))
    assert flips == 2
    surf = observe_surface(cam, nodes, faces, shape=(32, 32))
    disc = occluder_hiding_points(surf.pixels[surf.valid], 0.3, generator=3)
    seen = observe_surface(cam, nodes, faces, shape=(32, 32), occluders=[disc],
                           roi=surf.roi)
    frac = 1 - seen.valid.sum() / surf.valid.sum()
    assert abs(frac - 0.3) < 0.02


def test_feature_curve_visibility_behind_a_bump():
    def bump(x, y):
        return 0.04 * np.exp(-(x**2 + y**2) / (2 * 0.015**2))

    nodes, faces, idx = grid_mesh(121, 0.2, bump)
    # oblique camera looking along +y, low over the plane: the bump hides what lies behind it
    cam = PinholeCamera.look_at((0.0, -0.3, 0.12), (0.0, 0.0, 0.0), (0, 0, 1))
    curve = idx[:, 60]  # nodes along the y axis (x = 0), over the bump's top
    obs = observe_curve(cam, nodes, faces, curve, depth_tolerance=1e-3)
    assert obs.pixels.shape == (121, 2) and obs.points.shape == (121, 3)
    # reference: sample the segment camera -> node against the analytic height field
    eye = cam.position
    s = np.linspace(0.0, 0.98, 400)
    ref = []
    for p in nodes[curve]:
        q = eye + s[:, None] * (p - eye)
        clearance = q[:, 2] - bump(q[:, 0], q[:, 1])
        ref.append(clearance.min())
    ref = np.array(ref)
    clearly_hidden = ref < -2e-3
    clearly_seen = ref > 2e-3
    assert clearly_hidden.sum() > 10 and clearly_seen.sum() > 30
    assert not obs.visible[clearly_hidden].any()
    assert obs.visible[clearly_seen].all()
    # visible 3D points come from the depth map: on the surface, close to the nodes
    np.testing.assert_allclose(obs.points[obs.visible], nodes[curve][obs.visible], atol=1e-4)
    blank = observe_curve(cam, nodes, faces, curve, hidden="nan")
    assert np.isnan(blank.pixels[~blank.visible]).all()
    assert np.isfinite(blank.points[blank.visible]).all()


def test_noise_is_reproducible_and_has_the_requested_size(sphere):
    cam, nodes, faces, R, dist = sphere
    ids = np.flatnonzero(nodes[:, 2] > 0.5 * R)
    kw = dict(pixel_noise=0.7, depth_noise=2e-4)
    a = observe_features(cam, nodes, faces, ids, generator=5, **kw)
    b = observe_features(cam, nodes, faces, ids, generator=torch.Generator().manual_seed(5),
                         **kw)
    c = observe_features(cam, nodes, faces, ids, generator=torch.Generator().manual_seed(5),
                         **kw)
    d = observe_features(cam, nodes, faces, ids, generator=6, **kw)
    clean = observe_features(cam, nodes, faces, ids)
    np.testing.assert_array_equal(b.pixels, c.pixels)
    assert not np.allclose(a.pixels, d.pixels)
    e = observe_features(cam, nodes, faces, ids, generator=np.random.default_rng(5), **kw)
    np.testing.assert_array_equal(a.pixels, e.pixels)
    res = (a.pixels - clean.pixels)[a.visible]
    assert 0.6 < res.std() < 0.8 and abs(res.mean()) < 0.1
    np.testing.assert_allclose(clean.pixels, cam.project(nodes[ids])[0], atol=1e-12)
    np.testing.assert_allclose(clean.points, nodes[ids], atol=1e-4)  # faceting only
    torch.manual_seed(11)
    g1 = observe_contour(cam, nodes, faces, pixel_noise=0.5).points
    torch.manual_seed(11)
    g2 = observe_contour(cam, nodes, faces, pixel_noise=0.5).points
    np.testing.assert_array_equal(g1, g2)
    d1 = render_depth(cam, nodes, faces, depth_noise=1e-3, generator=1).depth
    d0 = render_depth(cam, nodes, faces).depth
    noise = (d1 - d0)[np.isfinite(d0)]
    assert 0.9e-3 < noise.std() < 1.1e-3
    # dropouts: a fraction of the visible features lost
    drop = observe_features(cam, nodes, faces, ids, dropout=0.5, generator=2)
    assert 0.3 < drop.visible.mean() < 0.7


def test_contour_noise_is_the_segmentations_smoothed_like_the_outline(sphere):
    """Noise on the pixel chain before the outline's smoothing (linear: the smoothed outline
    plus the smoothed noise). White noise added after it made the arc-length sampling a
    random walk: a sample-wise error of several px at 0.5 px of noise."""
    from torch_dwtbem.perception import _smooth_chain
    from torch_dwtbem.signals import ShapeSignal

    cam, nodes, faces, R, dist = sphere
    clean = observe_contour(cam, nodes, faces, smooth=2.0).points
    noisy = observe_contour(cam, nodes, faces, smooth=2.0, pixel_noise=0.5, generator=3).points
    draw = np.random.default_rng(3).normal(0.0, 0.5, clean.shape)  # the same generator
    np.testing.assert_allclose(noisy - clean, _smooth_chain(draw, 2.0, closed=True),
                               rtol=0, atol=1e-9)
    # without smoothing the raw chain gets the raw draw
    raw = observe_contour(cam, nodes, faces)
    np.testing.assert_allclose(observe_contour(cam, nodes, faces, pixel_noise=0.5,
                                               generator=3).points - raw.points,
                               np.random.default_rng(3).normal(0.0, 0.5, raw.points.shape),
                               rtol=0, atol=1e-9)

    def samplewise_rms(p):
        a = ShapeSignal.contour(torch.as_tensor(p)[None], 256).values
        b = ShapeSignal.contour(torch.as_tensor(clean)[None], 256).values
        return float((a - b).square().sum(1).mean().sqrt())

    assert samplewise_rms(noisy) < 0.5
    assert samplewise_rms(clean + draw) > 2 * samplewise_rms(noisy)  # the white-noise model


def test_observe_points_dropout(sphere):
    """Explicit positions lose features as node ids do (same draws, same generator)."""
    cam, nodes, faces, R, dist = sphere
    ids = np.flatnonzero(nodes[:, 2] > 0.5 * R)
    for p in (0.0, 0.5):
        by_ids = observe_features(cam, nodes, faces, ids, dropout=p, generator=2)
        by_pos = observe_points(cam, nodes, faces, nodes[ids], dropout=p, generator=2)
        np.testing.assert_array_equal(by_pos.visible, by_ids.visible)
    assert 0.3 < by_pos.visible.mean() < 0.7
    s = CameraSensor(cam, dropout=0.25)
    assert s.dropout == 0.25
    for bad in (-0.1, 1.0, 7.0, float("nan")):
        with pytest.raises(ShapeError, match="dropout"):
            CameraSensor(cam, dropout=bad)


def test_features_hidden_on_the_far_side(sphere):
    cam, nodes, faces, R, dist = sphere
    ids = np.arange(len(nodes))
    obs = observe_features(cam, nodes, faces, ids, frame="camera")
    z = nodes[:, 2]
    assert obs.visible[z > 0.2 * R].all() and not obs.visible[z < -0.2 * R].any()
    np.testing.assert_allclose(obs.points[obs.visible], cam.to_camera(nodes)[obs.visible],
                               atol=1e-4)


def test_sensor_batch_equals_loop(sphere):
    cam, nodes, faces, R, dist = sphere
    batch = np.stack([nodes, nodes + [0.01, 0, 0], nodes * 1.1])
    ids = np.arange(0, len(nodes), 50)
    s1 = CameraSensor(cam, pixel_noise=0.3, depth_noise=1e-4, seed=4)
    s2 = CameraSensor(cam, pixel_noise=0.3, depth_noise=1e-4, seed=4)
    fb = s1.features_batch(torch.from_numpy(batch), faces, ids)
    loop = [s2.features(batch[i], faces, ids) for i in range(3)]
    assert fb.pixels.shape == (3, len(ids), 2) and fb.visible.shape == (3, len(ids))
    for i in range(3):
        np.testing.assert_array_equal(fb.pixels[i], loop[i].pixels)
        np.testing.assert_array_equal(fb.visible[i], loop[i].visible)
    sb = s1.surface_batch(batch, faces, shape=(8, 16))
    assert sb.points.shape == (3, 8, 16, 3) and sb.valid.shape == (3, 8, 16)
    np.testing.assert_array_equal(sb.pixels[0], sb.pixels[2])  # one shared grid
    cb = s1.contour_batch(batch, faces)
    assert len(cb) == 3 and cb[2].points.shape[0] > cb[0].points.shape[0]


def test_camera_takes_float32_calibrations_and_missing_depths():
    """A float32 extrinsic (orthonormal to ~4e-8) was refused at 1e-9 without saying why;
    unproject of a depth map put depth-0 pixels (no return) at the camera centre; a
    misspelt frame was taken as the camera's; a non-numeric focal length gave a raw error."""
    import numpy as np
    import pytest
    import torch

    from torch_dwtbem._checks import ShapeError
    from torch_dwtbem.sim.camera import PinholeCamera

    cam = PinholeCamera.look_at((0.1, 0.05, 0.5), (0, 0, 0), f=1000, width=640, height=480)
    T32 = cam.world_to_camera.astype(np.float32)
    for T in (T32, torch.as_tensor(T32)):
        c = PinholeCamera(1000, 1000, 319.5, 239.5, 640, 480, T)
        assert c.world_to_camera.dtype == np.float64
        np.testing.assert_allclose(c.world_to_camera, cam.world_to_camera, atol=1e-6)
    bad = cam.world_to_camera.copy()
    bad[0, 0] += 1e-6
    with pytest.raises(ShapeError, match=r"\|R R\^T - I\| = 8.9e-07.*tolerance 1e-09"):
        PinholeCamera(1000, 1000, 319.5, 239.5, 640, 480, bad)
    depth = np.full((4, 5), 0.4)
    depth[1, 2], depth[2, 3] = 0.0, -1.0
    pts = cam.unproject(depth)
    assert np.isnan(pts[1, 2]).all() and np.isnan(pts[2, 3]).all()
    assert np.isfinite(pts[0]).all()
    pts_t = cam.unproject(torch.as_tensor(depth))
    assert bool(torch.isnan(pts_t[1, 2]).all()) and bool(torch.isfinite(pts_t[0]).all())
    with pytest.raises(ShapeError, match="frame: expected 'world' or 'camera', got 'World'"):
        cam.project(np.zeros((1, 3)), frame="World")
    for value in ("a", None):
        with pytest.raises(ShapeError, match="fx: expected a number"):
            PinholeCamera(value, 1000, 319.5, 239.5, 640, 480, T32)
