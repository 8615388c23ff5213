"""3D BEM: closed triangle mesh (icosphere) and space curves."""

from __future__ import annotations

import math

import numpy as np
import torch

from torch_dwtbem.bem import BEM, Boundary

F64 = torch.float64


def icosphere(level: int):
    t = (1 + 5**0.5) / 2
    v = [[-1, t, 0], [1, t, 0], [-1, -t, 0], [1, -t, 0], [0, -1, t], [0, 1, t], [0, -1, -t],
         [0, 1, -t], [t, 0, -1], [t, 0, 1], [-t, 0, -1], [-t, 0, 1]]
    f = [[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11], [1, 5, 9], [5, 11, 4],
         [11, 10, 2], [10, 7, 6], [7, 1, 8], [3, 9, 4], [3, 4, 2], [3, 2, 6], [3, 6, 8],
         [3, 8, 9], [4, 9, 5], [2, 4, 11], [6, 2, 10], [8, 6, 7], [9, 8, 1]]
    v = [[float(c) for c in x] for x in v]
    for _ in range(level):
        cache, nf = {}, []

        def mid(a, b, cache=cache):
            k = (min(a, b), max(a, b))
            if k not in cache:
                cache[k] = len(v)
                v.append([(v[a][i] + v[b][i]) / 2 for i in range(3)])
            return cache[k]

        for a, b, c in f:
            ab, bc, ca = mid(a, b), mid(b, c), mid(c, a)
            nf += [[a, ab, ca], [b, bc, ab], [c, ca, bc], [ab, bc, ca]]
        f = nf
    v = torch.tensor(v, dtype=F64)
    return v / v.norm(dim=-1, keepdim=True), torch.tensor(f)


def test_sphere_translation_and_linear_field_converge():
    E = torch.tensor([[1.0, 0.3, -0.2], [0.1, -0.5, 0.4], [0.2, 0.3, 0.7]], dtype=F64) * 1e-3
    pts = torch.tensor([[[0.01, 0.005, -0.003], [-0.012, 0.01, 0.008]]], dtype=F64)
    errs = []
    for lev in (1, 2):
        v, f = icosphere(lev)
        nodes = (0.04 * v)[None]
        b = Boundary.mesh(nodes, f)
        assert b.closed
        bem = BEM(nu=0.3)
        out = bem(b, torch.ones_like(nodes), pts)
        # interior rows: quadrature error of int T = -I only (no rigid-body rule there)
        torch.testing.assert_close(out, torch.ones_like(out), rtol=0, atol=2e-3)
        out = bem(b, nodes @ E.T, pts)
        errs.append(float(((out - pts @ E.T).norm() / (pts @ E.T).norm()).detach()))
    assert errs[1] < errs[0] / 2 and errs[1] < 0.02


def test_space_curve_translation():
    s = torch.linspace(0, 1, 17, dtype=F64)
    curve = torch.stack([s * 0.1, 0.02 * torch.sin(6 * s), 0.01 * s], -1)[None]
    b = Boundary.polyline(curve, False)
    pts = torch.tensor([[[0.05, 0.01, 0.005]]], dtype=F64)
    out = BEM(nu=0.4)(b, torch.tensor([1.0, 2.0, 3.0], dtype=F64).expand(1, 17, 3), pts)
    torch.testing.assert_close(out, torch.tensor([[[1.0, 2.0, 3.0]]], dtype=F64))


def _rigid(curve_or_points, t, w, c):
    """u = t + w x (x - c) at (n, 3) positions."""
    return t + torch.cross(w.expand_as(curve_or_points), curve_or_points - c, dim=-1)


def test_space_curve_rigid_motion_reaches_the_points():
    # a rigid motion of the curve moves far points rigidly too (method.md section 8: A
    # reproduces rigid motions); before, only the translation was carried and a rotated curve
    # moved these points by the decaying rod field instead
    s = torch.linspace(0, 1, 17, dtype=F64)
    curve = torch.stack([s * 0.1, 0.02 * torch.sin(6 * s), 0.01 * s + 0.01 * torch.cos(4 * s)], -1)
    pts = torch.tensor([[0.05, 0.01, 0.005], [0.02, -0.03, 0.04], [0.3, 0.2, -0.1]], dtype=F64)
    t = torch.tensor([1e-3, -2e-3, 5e-4], dtype=F64)
    w = torch.tensor([0.03, -0.02, 0.05], dtype=F64)
    c = torch.tensor([0.01, 0.02, -0.01], dtype=F64)
    bem = BEM(nu=0.4)
    b = Boundary.polyline(curve[None], False)
    out = bem(b, _rigid(curve, t, w, c)[None], pts[None])[0]
    ref = _rigid(pts, t, w, c)
    # (not to round-off: the rotation fit is filtered, exact to (tau / lambda)^2 about each
    # principal axis, here ~6e-5 at the far point)
    assert float((out - ref).detach().norm() / ref.norm()) < 2e-4
    # the BEM's local rotation at the points is the rigid rotation (its gradient is [w]_x)
    parts = bem.precompute(b, pts[None], gradient=True)
    grad = (parts.gradient_operator(0.4) @ _rigid(curve, t, w, c).reshape(-1, 1)).reshape(3, 3, 3)
    wx = torch.tensor([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]], dtype=F64)
    torch.testing.assert_close(grad, wx.expand(3, 3, 3), atol=2e-4 * float(w.norm()), rtol=0)
    # a non-rigid motion is not reproduced rigidly (the remainder goes through the rod)
    stretch = curve * torch.tensor([0.01, 0.0, 0.0], dtype=F64)
    far = bem(b, stretch[None], pts[None])[0].detach()  # (the module's nu is a parameter)
    assert float((far - pts * torch.tensor([0.01, 0.0, 0.0], dtype=F64)).norm()) > 1e-5


def test_space_curve_twist_about_a_straight_curve_is_not_fitted():
    # a nearly straight curve does not show a twist about its own axis: the fit leaves it out
    # (bounded prediction), instead of dividing centreline noise by a vanishing inertia
    s = torch.linspace(0, 1, 17, dtype=F64)
    g = torch.Generator().manual_seed(0)
    curve = torch.stack([s * 0.1, 1e-7 * torch.randn(17, generator=g, dtype=F64),
                         1e-7 * torch.randn(17, generator=g, dtype=F64)], -1)
    pts = torch.tensor([[[0.05, 0.02, 0.0]]], dtype=F64)
    b = Boundary.polyline(curve[None], False)
    noise = 1e-6 * torch.randn(17, 3, generator=g, dtype=F64)
    out = BEM(nu=0.4)(b, noise[None], pts)
    assert torch.isfinite(out).all() and float(out.detach().norm()) < 1e-5
    # rotations about the transverse axes are still carried
    w = torch.tensor([0.0, 0.0, 0.05], dtype=F64)
    c = curve.mean(0)
    out = BEM(nu=0.4)(b, _rigid(curve, torch.zeros(3, dtype=F64), w, c)[None], pts)[0]
    torch.testing.assert_close(out, _rigid(pts[0], torch.zeros(3, dtype=F64), w, c), atol=1e-8,
                               rtol=1e-5)


def _kelvin_field(nu):
    from torch_dwtbem.bem import kelvin_displacement

    src = torch.tensor([0.07, 0.03, -0.02], dtype=F64)  # point force outside the sphere
    force = torch.tensor([1.0, -0.5, 0.3], dtype=F64)
    return lambda x: kelvin_displacement(x - src, nu) @ force


PTS_IN = torch.tensor([[[0.01, 0.005, -0.003], [-0.012, 0.01, 0.008], [0.0, 0.0, 0.0],
                        [0.02, -0.01, 0.01]]], dtype=F64)


def test_solid_sphere_kelvin_field():
    """A point force outside the sphere gives an exact Navier field inside (Kelvin): prescribed
    on a 320-face icosphere, the interior displacement is within 2 %."""
    v, f = icosphere(2)
    nodes = (0.04 * v)[None]
    b = Boundary.mesh(nodes, f)
    for nu in (0.0, 0.3, 0.49):
        field = _kelvin_field(nu)
        out = BEM(nu=nu, learnable=False)(b, field(nodes), PTS_IN).detach()
        exact = field(PTS_IN)
        err = (out - exact).norm(dim=-1) / exact.norm(dim=-1)
        assert float(err.max()) < 0.02, (nu, err)


def test_sphere_interior_translation_exact():
    """Closed mesh: the interior rows hold int T = -I discretely, so a rigid translation is
    reproduced at interior points to round-off (for every nu), and its gradient is zero."""
    v, f = icosphere(2)
    nodes = (0.04 * v)[None]
    b = Boundary.mesh(nodes, f)
    t = torch.tensor([1.0, -2.0, 3.0], dtype=F64)
    for nu in (0.0, 0.3, 0.49):
        bem = BEM(nu=nu, learnable=False)
        out = bem(b, t.expand_as(nodes), PTS_IN).detach()
        torch.testing.assert_close(out, t.expand_as(out), rtol=0, atol=1e-10)
    g = BEM(nu=0.3).displacement_gradient(b, t.expand_as(nodes), PTS_IN).detach()
    assert float(g.abs().max()) < 1e-10


def test_hollow_sphere_lame():
    """Lame hollow sphere (two closed surfaces, 320 + 320 faces): u_r = A r + B / r^2 within
    5 % at mid-radius (1.1 % with 1280 + 1280 faces, too slow for the default suite)."""
    v, f = icosphere(2)
    a, b_, ua, ub = 0.02, 0.04, 0.003, 0.001
    nodes = torch.cat([v * b_, v * a])[None]
    faces = torch.cat([f, f.flip(-1) + v.shape[0]])
    bd = Boundary.mesh(nodes, faces)
    assert bd.closed
    r = nodes.norm(dim=-1, keepdim=True)
    A_ = (ub * b_**2 - ua * a**2) / (b_**3 - a**3)
    B_ = a**2 * b_**2 * (ua * b_ - ub * a) / (b_**3 - a**3)
    u = (A_ * r + B_ / r**2) * nodes / r
    ang = torch.tensor([[0.3, 0.2, 0.9], [-0.5, 0.7, 0.1], [0.2, -0.9, -0.4]], dtype=F64)
    p = (torch.nn.functional.normalize(ang, dim=-1) * 0.03)[None]
    out = BEM(nu=0.3)(bd, u, p).detach()
    exact = (A_ * 0.03 + B_ / 0.03**2) * p / 0.03
    assert float(((out - exact).norm(dim=-1) / exact.norm(dim=-1)).max()) < 0.05


def test_displacement_gradient_3d_matches_finite_differences():
    v, f = icosphere(1)
    nodes = (0.04 * v)[None]
    b = Boundary.mesh(nodes, f)
    bem = BEM(nu=0.3)
    u = _kelvin_field(0.3)(nodes)
    p0 = PTS_IN[:, :2]
    g = bem.displacement_gradient(b, u, p0).detach()
    h = 1e-6
    for k in range(3):
        e = torch.zeros(1, 1, 3, dtype=F64)
        e[..., k] = h
        fd = ((bem(b, u, p0 + e) - bem(b, u, p0 - e)) / (2 * h)).detach()
        torch.testing.assert_close(g[..., k], fd, rtol=1e-5, atol=1e-9)
    # and a linear field's gradient is recovered
    E = torch.tensor([[1.0, 0.3, -0.2], [0.1, -0.5, 0.4], [0.2, 0.3, 0.7]], dtype=F64) * 1e-3
    v2, f2 = icosphere(2)
    n2 = (0.04 * v2)[None]
    g = bem.displacement_gradient(Boundary.mesh(n2, f2), n2 @ E.T, p0).detach()
    torch.testing.assert_close(g, E.expand_as(g), rtol=0, atol=5e-5)


def test_from_shape_surface_orientation():
    """from_shape on a surface: quads (i, j), (i+1, j), (i+1, j+1), (i, j+1) over the node grid,
    normal towards a camera looking along +z (i.e. -z) for rows along +y and columns along +x;
    quads touching an invisible node are masked out."""

    class _Sig:
        kind = "surface"

    h, w = 4, 5
    yy, xx = torch.meshgrid(torch.arange(h, dtype=F64), torch.arange(w, dtype=F64), indexing="ij")
    grid = torch.stack([xx * 0.01, yy * 0.01, 0.3 + 0.001 * xx * yy], -1)[None]

    class _Shape:
        signal = _Sig()

        def nodes(self, level):
            return grid

        def node_mask(self, level, threshold=0.5):
            m = torch.ones(1, h, w, dtype=torch.bool)
            m[0, 0, 0] = False
            return m

    b = Boundary.from_shape(_Shape(), 1)
    assert b.kind == "mesh" and b.num_elements == (h - 1) * (w - 1) and not b.closed
    x = b.element_nodes()
    nrm = torch.linalg.cross(x[:, :, 2] - x[:, :, 0], x[:, :, 3] - x[:, :, 1]) * b.orientation[..., None]
    assert bool((nrm[..., 2] < 0).all())
    assert int((~b.element_mask).sum()) == 1 and not bool(b.element_mask[0, 0])


# ----------------------------------------------------------------------------- quadrature internals
def _quads(K, gen):
    """K random, slightly warped bilinear quads (K, 4, 3) of size ~1 and points ~2 away."""
    base = torch.tensor([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], dtype=F64)
    X = base + 0.15 * torch.randn(K, 4, 3, generator=gen, dtype=F64)
    p = X.mean(1) + torch.randn(K, 3, generator=gen, dtype=F64) * 2
    return X, p


def test_component_kernel_sums_match_kelvin_parts():
    """The 17 component sums (gauss_pairs) == the Gauss sum of the kernels module's U, T parts."""
    from torch_dwtbem.bem import gauss_pairs as gp
    from torch_dwtbem.bem.kernels import kelvin_displacement_parts, kelvin_traction_parts
    from torch_dwtbem.bem.quadrature import cached_rule

    gen = torch.Generator().manual_seed(3)
    K = 40
    X, p = _quads(K, gen)
    orient = torch.where(torch.rand(1, K, generator=gen) < 0.5, -1.0, 1.0).to(F64)
    b = torch.zeros(K, dtype=torch.int64)
    idx = torch.arange(K)
    for n_base, level in ((3, 0), (2, 0), (3, 1)):
        comps, _ = gp._pair_sums("quad", p[None], X[None], orient, b, idx, idx, n_base, level,
                                 False, True)
        rows = [torch.zeros(1, 1, 3, K, 3, dtype=F64) for _ in range(4)]
        gp._write_rows(comps.view(17, 1, 1, K), rows, 0, True, torch.empty(9, 1, 1, K, dtype=F64))
        pairs = [torch.zeros(1, 1, 3, K, 3, dtype=F64) for _ in range(4)]
        gp._write_pairs(comps, pairs, b, b, idx, True)
        for a_, b_ in zip(rows, pairs, strict=True):
            torch.testing.assert_close(a_, b_, rtol=0, atol=0)
        got = rows
        _, w, N, dN = cached_rule("quad", n_base, level, F64, "cpu")
        xq, n, jac = gp._geometry("quad", X, N, dN, orient[0], 3)  # (K, Q, 3)
        r = xq - p[:, None]
        wj = (w * jac)[..., None, None]
        want = [(wj * v).sum(1) for v in kelvin_displacement_parts(r) + kelvin_traction_parts(r, n)]
        for g_, w_ in zip(got, want, strict=True):
            blocks = g_[0, 0].permute(1, 0, 2)
            torch.testing.assert_close(blocks, w_, rtol=1e-12, atol=1e-14)


def _flat_square_self_ub(n):
    """int over the unit square of r r^T / r^3 about its centre: four Duffy triangles, n^2 points
    (the 1/r singularity is removed by the Duffy Jacobian), an independent reference."""
    x, w = np.polynomial.legendre.leggauss(n)
    x, w = (x + 1) / 2, w / 2
    out = np.zeros((3, 3))
    corners = [(0, 0), (1, 0), (1, 1), (0, 1)]
    for m in range(4):
        (s1, t1), (s2, t2) = corners[m], corners[(m + 1) % 4]
        for u, wu in zip(x, w, strict=True):
            for v, wv in zip(x, w, strict=True):
                s = 0.5 + u * ((s1 - 0.5) + v * (s2 - s1))
                t = 0.5 + u * ((t1 - 0.5) + v * (t2 - t1))
                det = abs((s1 - 0.5) * (t2 - t1) - (t1 - 0.5) * (s2 - s1)) * u
                r = np.array([s - 0.5, t - 0.5, 0.0])
                out += wu * wv * det * np.outer(r, r) / np.linalg.norm(r) ** 3
    return torch.tensor(out, dtype=F64) / (16 * math.pi)


def test_flat_self_terms_against_duffy_reference():
    from torch_dwtbem.bem import gauss_pairs as gp

    nodes = torch.tensor([[[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]]], dtype=F64)
    b = Boundary.mesh(nodes, torch.tensor([[0, 1, 2, 3]]))
    ua, ub, ta = gp.self_terms(b, None)
    want = _flat_square_self_ub(24)
    torch.testing.assert_close(ub[0, 0], want, rtol=1e-10, atol=1e-12)
    # int dA / r over the unit square about its centre = 4 asinh(1)
    torch.testing.assert_close(ua[0, 0], torch.eye(3, dtype=F64) * 4 * math.asinh(1.0) / (16 * math.pi),
                               rtol=1e-12, atol=0)
    torch.testing.assert_close(ta[0, 0], torch.zeros(3, 3, dtype=F64), rtol=0, atol=1e-14)


def test_graded_collocation_rule_close_to_base_rule():
    """The far (2 x 2) and near (single Gauss) collocation rules change A by < 1e-4 against the
    base rule everywhere, on a warped 10 x 10 grid and on its slab."""
    from torch_dwtbem.bem import gauss_pairs as gp

    y, x = torch.meshgrid(torch.linspace(0, 0.08, 10, dtype=F64),
                          torch.linspace(0, 0.1, 10, dtype=F64), indexing="ij")
    grid = torch.stack([x, y, 0.01 * torch.sin(20 * x) * torch.cos(15 * y)], -1)[None]
    bem = BEM(0.4, learnable=False)
    p = torch.tensor([[[0.05, 0.04, -0.01], [0.03, 0.05, -0.012]]], dtype=F64)
    slab = Boundary.slab(grid, torch.tensor([[0.0, 0.0, -0.02]], dtype=F64))
    # side walls 0.05 high on 0.01 wide faces: elongated quads (per-direction splits)
    thick = Boundary.slab(grid, torch.tensor([[0.0, 0.0, -0.05]], dtype=F64))
    ids = torch.arange(100).reshape(10, 10)
    faces = torch.stack([ids[:-1, :-1], ids[1:, :-1], ids[1:, 1:], ids[:-1, 1:]], -1).reshape(-1, 4)
    sheet = Boundary.mesh(grid.reshape(1, -1, 3), faces)
    for bnd in (sheet, slab, thick):
        A = bem.jacobian(bnd, p)
        far, near = dict(gp._FAR), dict(gp._NEAR_GAUSS)
        gp._FAR["quad"] = gp._BASE["quad"]
        gp._NEAR_GAUSS.clear()
        try:
            A0 = bem.jacobian(bnd, p)
        finally:
            gp._FAR.update(far)
            gp._NEAR_GAUSS.update(near)
        assert float((A - A0).abs().max() / A0.abs().max()) < 1e-4
        assert not torch.equal(A, A0)  # the graded rule was in use


def test_anisotropic_quad_rule():
    """rule("quad", n, (ls, lt)): 2^ls x 2^lt sub-squares; (L, L) is the level-L rule; exact for
    polynomials of degree 2n - 1 per direction."""
    from torch_dwtbem.bem.quadrature import rule

    for L in (0, 2):
        for a, b in zip(rule("quad", 3, L), rule("quad", 3, (L, L)), strict=True):
            torch.testing.assert_close(a, b, rtol=0, atol=0)
    xi, w = rule("quad", 3, (1, 3))
    assert xi.shape == (2 * 8 * 9, 2)
    s, t = xi[:, 0], xi[:, 1]
    torch.testing.assert_close((w * s**5 * t**4).sum(), torch.tensor(1 / 30, dtype=F64),
                               rtol=1e-14, atol=0)
    # sub-squares: a kink at t = 1/8 is integrated exactly only with 8 splits along t
    torch.testing.assert_close((w * (t - 0.125).abs()).sum(),
                               torch.tensor((0.125**2 + 0.875**2) / 2, dtype=F64),
                               rtol=1e-14, atol=0)


def test_gradient_in_the_points_alone_survives_later_calls():
    """With only the gripper points requiring a gradient (fixed nu, geometry without one),
    3D parts took the in-place path: autograd saved its scratch G, which the next call of
    the same size overwrote, and the first backward failed."""
    D = torch.float64
    V = torch.tensor([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]],
                     dtype=D) * 10
    F = torch.tensor([[0, 2, 4], [2, 1, 4], [1, 3, 4], [3, 0, 4], [2, 0, 5], [1, 2, 5],
                      [3, 1, 5], [0, 3, 5]])
    curve = torch.stack([torch.linspace(0, 30, 6, dtype=D),
                         3 * torch.sin(torch.linspace(0, 3, 6, dtype=D)),
                         torch.zeros(6, dtype=D)], -1)[None]
    cases = [(lambda: Boundary.mesh(V[None], F), [[0.0, 0.0, 0.0]], [[1.0, 1.0, 0.0]]),
             (lambda: Boundary.mesh(V[None], F[:4]), [[0.0, 0.0, 3.0]], [[1.0, 1.0, 3.0]]),
             (lambda: Boundary.polyline(curve, False), [[10.0, 2.0, 3.0]], [[20.0, -1.0, 2.0]])]
    bem = BEM(nu=0.3, learnable=False)
    for make, p1, p2 in cases:
        pa = torch.tensor([p1], dtype=D, requires_grad=True)
        A1 = bem.jacobian(make(), pa)
        first = torch.autograd.grad(A1.sum(), pa, retain_graph=True)[0]
        bem.jacobian(make(), torch.tensor([p2], dtype=D))  # same sizes, other values
        torch.testing.assert_close(torch.autograd.grad(A1.sum(), pa)[0], first, rtol=0, atol=0)
        parts = bem.precompute(make(), pa)
        A = parts.jacobian(0.3)
        parts.jacobian(0.35)
        torch.testing.assert_close(torch.autograd.grad(A.sum(), pa)[0], first, rtol=0, atol=0)
    # and the gradient is right (space curve: one point, float64)
    b = cases[2][0]()
    pt = torch.tensor([cases[2][1]], dtype=D, requires_grad=True)
    assert torch.autograd.gradcheck(lambda p: bem.jacobian(b, p), (pt,))


def test_mesh_refuses_inconsistent_orientation_and_repeated_faces():
    """A closed sphere with one face flipped (or a face given twice) was accepted, and A
    changed by ~20 % without a word."""
    import pytest

    from torch_dwtbem._checks import ShapeError

    v, f = icosphere(1)
    nodes = (0.04 * v)[None]
    flipped = f.clone()
    flipped[3] = flipped[3].flip(0)
    with pytest.raises(ShapeError, match=r"faces: expected consistently oriented faces.*"
                                         r"faces \[[0-9, ]*3[0-9, ]*\]"):
        Boundary.mesh(nodes, flipped)
    with pytest.raises(ShapeError, match="consistently oriented"):
        Boundary.mesh(nodes, torch.cat([f, f[:1]]))
    with pytest.raises(ShapeError, match="faces: expected \\(F, 3\\) or \\(F, 4\\) integer node ids"):
        Boundary.mesh(nodes, "abc")
    assert Boundary.mesh(nodes, f).closed  # the consistent sphere is still fine


def test_fill_gradients_stay_finite_for_a_symmetric_visible_set():
    """Found by a depth-camera user's audit: a square grid with a central hole (visible
    spread equal along two axes) gave NaN node gradients through eigh's backward, in every
    scene of the batch; the fill's pseudo-inverse now differentiates without it."""
    from torch_dwtbem.bem import gap_fill_operator

    y, x = torch.meshgrid(torch.linspace(-1, 1, 6, dtype=torch.float64),
                          torch.linspace(-1, 1, 6, dtype=torch.float64), indexing="ij")
    grid = torch.stack([x, y, torch.zeros_like(x)], -1)[None]
    b = Boundary.slab(grid, torch.tensor([[0, 0, 0.4]], dtype=torch.float64))
    c = b.nodes[0][b.elements].mean(1)
    hidden = (c[:, 0].abs() < 0.5) & (c[:, 1].abs() < 0.5) & (c[:, 2] < 0.01)
    pts = torch.tensor([[[0.1, 0.2, 0.2]]], dtype=torch.float64)
    nodes = b.nodes.clone().requires_grad_()

    def jac(n):
        return BEM(nu=0.3, learnable=False).jacobian(
            Boundary.mesh(n, b.elements, element_mask=~hidden[None]), pts)

    A = jac(nodes)
    A.square().sum().backward()
    assert bool(torch.isfinite(nodes.grad).all()) and float(nodes.grad.abs().max()) > 0
    # the fill operator's derivative equals finite differences (a flat visible top: rank 3
    # only through the slab's depth), and its value does not depend on tracking gradients
    bm = Boundary.mesh(b.nodes, b.elements, element_mask=~hidden[None])
    with torch.no_grad():
        F0 = gap_fill_operator(bm)
    n = b.nodes.clone().requires_grad_()
    F = gap_fill_operator(Boundary.mesh(n, b.elements, element_mask=~hidden[None]))
    assert torch.equal(F.detach(), F0)
    w = torch.randn(F.shape, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    (g,) = torch.autograd.grad((F * w).sum(), n)
    dn = torch.randn(n.shape, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    h = 1e-6
    fd = []
    for sgn in (1, -1):
        with torch.no_grad():
            fd.append((gap_fill_operator(Boundary.mesh(b.nodes + sgn * h * dn, b.elements,
                                                       element_mask=~hidden[None])) * w).sum())
    numeric = float((fd[0] - fd[1]) / (2 * h))
    assert abs(float((g * dn).sum()) - numeric) <= 1e-6 * max(1.0, abs(numeric))
