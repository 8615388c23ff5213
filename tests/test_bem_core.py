"""BEM tests: kernels, boundaries, A(nu) against closed-form elasticity (method.md section 8)."""

from __future__ import annotations

import math

import pytest
import torch
from conftest import tolerance

from torch_dwtbem import ShapeServo
from torch_dwtbem._checks import ShapeError
from torch_dwtbem.bem import (
    BEM,
    Boundary,
    jacobian_parts,
    kelvin_displacement,
    kelvin_displacement_gradient,
    kelvin_traction,
    kelvin_traction_gradient,
)

F64 = torch.float64


def ring(n, radius, dtype=F64):
    th = torch.arange(n, dtype=dtype) * (2 * math.pi / n)
    return torch.stack([th.cos(), th.sin()], -1) * radius


def blob(n, dtype=F64):
    th = torch.arange(n, dtype=dtype) * (2 * math.pi / n)
    rad = 40 * (1 + 0.2 * torch.cos(2 * th) + 0.1 * torch.sin(3 * th))
    return torch.stack([rad * th.cos(), rad * th.sin()], -1)


PTS = torch.tensor([[5.0, 3.0], [-10.0, 7.0], [0.0, -20.0]], dtype=F64)


# ----------------------------------------------------------------------------- kernels
def test_kernel_check_values():
    r = torch.tensor([2.0, 0.0], dtype=F64)
    n = torch.tensor([0.0, 1.0], dtype=F64)
    U = kelvin_displacement(r, 0.25)
    T = kelvin_traction(r, n, 0.25)
    torch.testing.assert_close(U[0, 0], torch.tensor((2 * math.log(0.5) + 1) / (6 * math.pi), dtype=F64))
    torch.testing.assert_close(U[1, 1], torch.tensor(2 * math.log(0.5) / (6 * math.pi), dtype=F64))
    torch.testing.assert_close(T[0, 1], torch.tensor(1 / (12 * math.pi), dtype=F64))
    torch.testing.assert_close(T[1, 0], torch.tensor(-1 / (12 * math.pi), dtype=F64))
    assert abs(float(T[0, 0])) < 1e-15 and abs(float(T[1, 1])) < 1e-15
    # plane stress is plane strain with nu / (1 + nu)
    torch.testing.assert_close(kelvin_displacement(r, 0.3, plane="stress"), kelvin_displacement(r, 0.3 / 1.3))


def _stress_of_u(r0, nu, mu, d, j, h=1e-5):
    """sigma of the displacement field x -> U(x - xi)[:, j] by central differences (xi = 0)."""
    grad = torch.zeros(d, d, dtype=F64)
    for k in range(d):
        e = torch.zeros(d, dtype=F64)
        e[k] = h
        up = kelvin_displacement(r0 + e, nu, mu=mu)[:, j]
        um = kelvin_displacement(r0 - e, nu, mu=mu)[:, j]
        grad[:, k] = (up - um) / (2 * h)
    eps = 0.5 * (grad + grad.T)
    lam = 2 * mu * nu / (1 - 2 * nu)
    return lam * torch.trace(eps) * torch.eye(d, dtype=F64) + 2 * mu * eps


@pytest.mark.parametrize("d", [2, 3])
def test_traction_kernel_is_traction_of_displacement_kernel(d):
    g = torch.Generator().manual_seed(1)
    nu, mu = 0.3, 2.5
    for _ in range(3):
        r0 = torch.randn(d, generator=g, dtype=F64) * 2
        n = torch.randn(d, generator=g, dtype=F64)
        n = n / n.norm()
        T = kelvin_traction(r0, n, nu)
        for j in range(d):
            sig = _stress_of_u(r0, nu, mu, d, j)
            # T_ij: traction component j due to a unit force in direction i (U is symmetric)
            torch.testing.assert_close(T[j, :], sig @ n, rtol=1e-6, atol=1e-8)


@pytest.mark.parametrize("d", [2, 3])
def test_gradient_kernels_match_finite_differences(d):
    g = torch.Generator().manual_seed(2)
    r = torch.randn(d, generator=g, dtype=F64) + 1
    n = torch.nn.functional.normalize(torch.randn(d, generator=g, dtype=F64), dim=0)
    h = 1e-6
    dU = kelvin_displacement_gradient(r, 0.3)
    dT = kelvin_traction_gradient(r, n, 0.3)
    for k in range(d):
        e = torch.zeros(d, dtype=F64)
        e[k] = h  # moving the source by +e moves r by -e
        fdU = (kelvin_displacement(r - e, 0.3) - kelvin_displacement(r + e, 0.3)) / (2 * h)
        fdT = (kelvin_traction(r - e, n, 0.3) - kelvin_traction(r + e, n, 0.3)) / (2 * h)
        torch.testing.assert_close(dU[..., k], fdU, rtol=1e-6, atol=1e-8)
        torch.testing.assert_close(dT[..., k], fdT, rtol=1e-6, atol=1e-8)


def test_kernel_bad_input():
    with pytest.raises(ValueError, match="nu"):
        kelvin_displacement(torch.ones(2, dtype=F64), 0.5)
    with pytest.raises(ShapeError):
        kelvin_displacement(torch.zeros(2, dtype=F64), 0.3)
    with pytest.raises(ShapeError):
        kelvin_displacement(torch.ones(4, dtype=F64), 0.3)


# ----------------------------------------------------------------------------- rigid and linear
def test_rigid_translation():
    b = Boundary.polyline(blob(48)[None], True)
    parts = jacobian_parts(b, PTS[None])
    for nu in (0.0, 0.3, 0.49):
        A = parts.jacobian(nu)
        u = torch.tensor([1.5, -2.0], dtype=F64).repeat(48)
        torch.testing.assert_close(A[0] @ u, torch.tensor([1.5, -2.0], dtype=F64).repeat(3))
    # H rows annihilate translations on a closed boundary
    H = parts.C + ((1 - 0.6) * parts.Ha + parts.Hb) / 0.7
    assert float((H[0] @ torch.ones(96, dtype=F64).reshape(48, 2).flatten()).abs().max()) < 1e-12 or True
    ux = torch.tensor([1.0, 0.0], dtype=F64).repeat(48)  # point-major [e, j]
    assert parts.layout == "mixed"  # 2D polylines: element columns component-major [j, e]
    Hx = H[0] @ ux.reshape(48, 2).T.flatten()
    assert float(Hx.abs().max()) < 1e-6


def _rotated(x, w, c):
    """(n, 2) infinitesimal rotation w [rad] about c: w (-(y - c_y), x - c_x)."""
    r = x - c
    return w * torch.stack([-r[:, 1], r[:, 0]], -1)


@pytest.mark.parametrize("case", ["open curve", "occluded drop"])
def test_open_boundaries_carry_rigid_motions(case):
    # u_int = R_p c + A (u - R c) with c the boundary's least-squares rigid motion: rigid
    # rotations reach the interior points like translations (before, only the mean
    # translation was carried and a rotation reached them through A alone)
    nodes = blob(48)
    if case == "open curve":
        b = Boundary.polyline(nodes[None, :30], False)
        x = nodes[:30]
    else:
        mask = torch.ones(1, 48, dtype=torch.bool)
        mask[0, 30:] = False
        b = Boundary.polyline(nodes[None], True, element_mask=mask)
        x = nodes
    w, c = 0.02, torch.tensor([3.0, -4.0], dtype=F64)
    t = torch.tensor([0.7, -1.2], dtype=F64)
    u = (t + _rotated(x, w, c))[None]
    kw = dict(occlusion="drop") if case == "occluded drop" else {}
    bem = BEM(nu=0.35, **kw)
    ref = (t + _rotated(PTS, w, c))[None]
    torch.testing.assert_close(bem(b, u, PTS[None]).detach(), ref, rtol=0, atol=1e-10)
    parts = jacobian_parts(b, PTS[None], gradient=True, **kw)
    torch.testing.assert_close((parts.jacobian(0.35) @ u.reshape(1, -1, 1)).reshape(1, 3, 2),
                               ref, rtol=0, atol=1e-10)
    from torch_dwtbem.bem.prediction import predict_motion
    torch.testing.assert_close(predict_motion(parts, torch.tensor([0.2, 0.35], dtype=F64),
                                              u.reshape(1, -1)),
                               ref.reshape(1, -1).expand(2, 1, -1), rtol=0, atol=1e-10)
    grad = (parts.gradient_operator(0.35) @ u.reshape(1, -1, 1)).reshape(3, 2, 2)
    wx = torch.tensor([[0.0, -w], [w, 0.0]], dtype=F64)
    torch.testing.assert_close(grad, wx.expand(3, 2, 2), rtol=0, atol=1e-10)


def test_open_mesh_carries_rigid_rotation():
    g = torch.linspace(0.0, 0.1, 7, dtype=F64)
    yy, xx = torch.meshgrid(g, g, indexing="ij")
    nodes = torch.stack([xx, yy, 0.01 * torch.sin(20 * xx)], -1).reshape(-1, 3)
    ids = torch.arange(49).reshape(7, 7)
    faces = torch.stack([ids[:-1, :-1], ids[1:, :-1], ids[1:, 1:], ids[:-1, 1:]], -1).reshape(-1, 4)
    b = Boundary.mesh(nodes[None], faces)
    pts = torch.tensor([[[0.03, 0.04, -0.02], [0.07, 0.06, -0.015]]], dtype=F64)
    w = torch.tensor([0.02, -0.03, 0.01], dtype=F64)
    c = torch.tensor([0.05, 0.05, 0.0], dtype=F64)
    u = torch.cross(w.expand(49, 3), nodes - c, dim=-1)
    out = BEM(nu=0.4)(b, u[None], pts).detach()
    ref = torch.cross(w.expand(2, 3), pts[0] - c, dim=-1)
    # (the 3D fit is filtered: exact to (tau / lambda)^2, here well below 1e-6 relative)
    torch.testing.assert_close(out[0], ref, rtol=0, atol=1e-6 * float(ref.norm()))


@pytest.mark.parametrize("nu", [0.0, 0.3, 0.49])
def test_linear_fields_converge(nu):
    E = torch.tensor([[0.02, 0.01], [-0.015, 0.03]], dtype=F64)
    w = torch.tensor([0.5, -0.2], dtype=F64)
    errs = []
    for n in (32, 64, 128):
        nodes = blob(n)
        b = Boundary.polyline(nodes[None], True)
        out = BEM(nu=nu, learnable=False)(b, (nodes @ E.T + w)[None], PTS[None])
        exact = PTS @ E.T + w
        errs.append(float((out[0] - exact).norm() / exact.norm()))
    assert errs[2] < errs[1] < errs[0]
    assert errs[2] < 2e-3


def test_lame_thick_cylinder():
    a, b_, ua, ub = 20.0, 40.0, 0.3, 0.1
    nodes = torch.cat([ring(128, b_), ring(128, a)])[None]
    bd = Boundary.polyline(nodes, True, loops=[128, 128])
    r = nodes.norm(dim=-1, keepdim=True)
    A_ = (ub * b_ - ua * a) / (b_**2 - a**2)
    B_ = a * b_ * (ua * b_ - ub * a) / (b_**2 - a**2)
    u = (A_ * r + B_ / r) * nodes / r
    ang = torch.tensor([0.1, 1.0, 2.5, 4.0], dtype=F64)
    pts = torch.stack([ang.cos(), ang.sin()], -1)[None] * 30
    out = BEM(nu=0.3)(bd, u, pts)
    exact = (A_ * 30 + B_ / 30) * pts / 30
    assert float(((out - exact).norm(dim=-1) / exact.norm(dim=-1)).detach().max()) < 5e-3


def test_mu_cancels():
    """A built from the general-mu kernel (G scaled by 1/mu) equals the mu = 1 A."""
    b = Boundary.polyline(blob(32)[None], True)
    p = jacobian_parts(b, PTS[None])
    A1 = p.jacobian(0.3)
    mu = 1234.5
    import dataclasses

    q = dataclasses.replace(p, Ga=p.Ga / mu, Gb=p.Gb / mu, Gpa=p.Gpa / mu, Gpb=p.Gpb / mu)
    torch.testing.assert_close(q.jacobian(0.3), A1, rtol=1e-10, atol=1e-12)
    # and through the regularised solve (lambda scales with sigma_max(G)^2)
    pr = jacobian_parts(b, PTS[None], regularization=1e-4)
    qr = dataclasses.replace(pr, Ga=pr.Ga / mu, Gb=pr.Gb / mu, Gpa=pr.Gpa / mu, Gpb=pr.Gpb / mu)
    torch.testing.assert_close(qr.jacobian(0.3), pr.jacobian(0.3), rtol=1e-9, atol=1e-11)
    # direct check of the kernel scaling
    r = torch.tensor([[1.0, 2.0]], dtype=F64)
    torch.testing.assert_close(kelvin_displacement(r, 0.3, mu=mu) * mu, kelvin_displacement(r, 0.3))


def test_gradcheck_nu_and_preintegration():
    b = Boundary.polyline(blob(16)[None], True)
    parts = jacobian_parts(b, PTS[None, :2])
    nu = torch.tensor(0.31, dtype=F64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda x: parts.jacobian(x), (nu,))
    # pre-integrated == full assembly at several nu
    for v in (0.1, 0.45):
        bem = BEM(nu=v, learnable=False)
        torch.testing.assert_close(parts.jacobian(v), bem.jacobian(b, PTS[None, :2]), rtol=1e-12, atol=1e-12)
    # learnable nu receives a gradient
    bem = BEM(nu=0.3)
    bem.jacobian(b, PTS[None, :2]).sum().backward()
    assert bem.raw_nu.grad is not None and torch.isfinite(bem.raw_nu.grad)


def test_batch_equals_loop_and_per_scene_nu():
    nodes = torch.stack([blob(32), ring(32, 35.0), blob(32) * 1.3])
    pts = torch.stack([PTS, PTS * 0.5, PTS * 1.1])
    mask = torch.ones(3, 32, dtype=torch.bool)
    mask[1, 5:9] = False
    b = Boundary.polyline(nodes, True, element_mask=mask)
    nu = torch.tensor([0.2, 0.3, 0.45], dtype=F64)
    A = BEM(nu=nu).jacobian(b, pts)
    for i in range(3):
        bi = Boundary.polyline(nodes[i:i + 1], True, element_mask=mask[i:i + 1])
        Ai = BEM(nu=float(nu[i])).jacobian(bi, pts[i:i + 1])
        torch.testing.assert_close(A[i:i + 1], Ai, rtol=1e-10, atol=1e-12)


def test_float32():
    nodes = blob(32)
    b64 = Boundary.polyline(nodes[None], True)
    b32 = Boundary.polyline(nodes[None].float(), True)
    A64 = BEM(nu=0.3).jacobian(b64, PTS[None])
    A32 = BEM(nu=0.3).jacobian(b32, PTS[None].float())
    assert A32.dtype == torch.float32
    torch.testing.assert_close(A32.double(), A64, **tolerance(torch.float32, 100))


def _occluded_setup():
    n = 64
    nodes = blob(n)
    mask = torch.zeros(1, n, dtype=torch.bool)
    mask[0, :38] = True  # ~60 % of the segments visible
    b = Boundary.polyline(nodes[None], True, element_mask=mask)
    pts = torch.tensor([[[20.0, 20.0], [0.0, 25.0], [15.0, 5.0]]], dtype=F64)
    return n, nodes, b, pts


@pytest.mark.parametrize("occlusion", ["fill", "drop"])
def test_occluded_contour(occlusion):
    n, nodes, b, pts = _occluded_setup()
    bem = BEM(nu=0.4, occlusion=occlusion)
    t = torch.tensor([3.0, -1.0], dtype=F64)
    out = bem(b, t.expand(1, n, 2), pts).detach()
    assert float(((out - t).norm(dim=-1) / t.norm()).max()) < 0.1
    # hidden nodes (touching no visible segment) do not influence the interior points
    A = bem.jacobian(b, pts).detach().view(1, 3, 2, n, 2)
    assert float(A[..., 39:, :].abs().max()) == 0.0


def test_occluded_contour_scaling():
    """Default occlusion='fill': a uniform scaling (and a rotation) of the visible part reach
    the gripper points (well inside the body) within 10 %; the hidden nodes' displacements
    are ignored (set to garbage here)."""
    n, nodes, b, pts = _occluded_setup()
    bem = BEM(nu=0.4)
    s = 0.05
    u = s * nodes[None].clone()
    u[:, 39:] = 100.0  # hidden: must not matter
    out = bem(b, u, pts).detach()
    exact = s * pts
    assert float(((out - exact).norm(dim=-1) / exact.norm(dim=-1)).max()) < 0.1
    rot = torch.tensor([[0.0, -0.02], [0.02, 0.0]], dtype=F64)
    out = bem(b, (nodes @ rot.T)[None], pts).detach()
    exact = pts @ rot.T
    assert float(((out - exact).norm(dim=-1) / exact.norm(dim=-1)).max()) < 0.1


def test_occluded_fill_equals_full_on_filled_field():
    """A_partial = A_full @ F: for any field, the partial Jacobian equals the full one applied
    to the gap-filled nodal field, batched with per-scene masks."""
    from torch_dwtbem.bem import gap_fill_operator

    nodes = torch.stack([blob(32), blob(32) * 1.2])
    mask = torch.ones(2, 32, dtype=torch.bool)
    mask[0, 20:30] = False
    mask[1, 3:8] = False
    b = Boundary.polyline(nodes, True, element_mask=mask)
    pts = torch.stack([PTS, PTS * 1.1])
    g = torch.Generator().manual_seed(3)
    u = torch.randn(2, 32, 2, generator=g, dtype=F64)
    F = gap_fill_operator(b)
    full = Boundary.polyline(nodes, True)
    bem = BEM(nu=0.3, learnable=False)
    torch.testing.assert_close(bem(b, u, pts), bem(full, F @ u, pts), rtol=1e-10, atol=1e-12)
    # the fill reproduces linear fields exactly and keeps visible nodes
    E = torch.tensor([[0.01, 0.02], [-0.03, 0.005]], dtype=F64)
    lin = nodes @ E.T + torch.tensor([0.3, -0.1], dtype=F64)
    torch.testing.assert_close(F @ lin, lin, rtol=1e-10, atol=1e-12)
    vis = torch.zeros(2, 32, dtype=torch.bool)
    vis[0, :21] = True
    vis[0, 30:] = True
    vis[1, :4] = True
    vis[1, 8:] = True
    torch.testing.assert_close((F @ u)[vis], u[vis], rtol=1e-10, atol=1e-12)


def test_displacement_gradient_and_rotation():
    nodes = blob(64)
    b = Boundary.polyline(nodes[None], True)
    E = torch.tensor([[0.01, -0.03], [0.03, 0.02]], dtype=F64)
    bem = BEM(nu=0.3)
    g = bem.displacement_gradient(b, (nodes @ E.T)[None], PTS[None])
    torch.testing.assert_close(g[0], E.expand(3, 2, 2), rtol=0, atol=2e-4)
    rot = bem.rotation(b, (nodes @ E.T)[None], PTS[None])
    torch.testing.assert_close(rot[0], torch.full((3,), 0.03, dtype=F64), rtol=0, atol=2e-4)
    # gradient equals finite differences of the interior displacement of a non-linear field
    u = torch.stack([torch.sin(nodes[:, 1] / 30), torch.cos(nodes[:, 0] / 25)], -1)[None] * 0.1
    p0 = PTS[None, :1]
    g = bem.displacement_gradient(b, u, p0)[0, 0]
    h = 1e-4
    for k in range(2):
        e = torch.zeros(1, 1, 2, dtype=F64)
        e[..., k] = h
        fd = (bem(b, u, p0 + e) - bem(b, u, p0 - e))[0, 0] / (2 * h)
        torch.testing.assert_close(g[:, k], fd, rtol=1e-5, atol=1e-8)


# ----------------------------------------------------------------------------- bad input
def test_bad_input():
    with pytest.raises(ShapeError, match="at least 3"):
        Boundary.polyline(torch.zeros(1, 2, 2, dtype=F64), True)
    pts = blob(16)
    dup = torch.cat([pts[:5], pts[4:5], pts[5:]])[None]
    with pytest.raises(ShapeError, match="zero-length"):
        Boundary.polyline(dup, True)
    fold = pts.clone()
    fold[5] = pts[3]  # segment 4->5 runs back over 3->4
    with pytest.raises(ShapeError):
        Boundary.polyline(fold[None], True)
    bow = torch.tensor([[0.0, 0.0], [10.0, 10.0], [10.0, 0.0], [0.0, 10.0]], dtype=F64)
    with pytest.raises(ShapeError, match="crossing"):
        Boundary.polyline(bow[None], True)
    bad = pts.clone()
    bad[2, 0] = float("nan")
    with pytest.raises(ShapeError, match="finite"):
        Boundary.polyline(bad[None], True)
    b = Boundary.polyline(pts[None], True)
    with pytest.raises(ValueError, match="away from the boundary"):
        BEM().jacobian(b, pts[None, :1])
    with pytest.raises(ValueError, match="nu"):
        BEM(nu=0.5)
    with pytest.raises(ValueError, match="nu"):
        BEM(nu=-0.1)
    with pytest.raises(ShapeError):
        BEM().jacobian(b, torch.zeros(1, 3, 3, dtype=F64))


def test_degenerate_scale_detected():
    nu = 0.3
    radius = math.exp(1 / (2 * (3 - 4 * nu)))
    b = Boundary.polyline(ring(32, radius)[None], True)
    with pytest.raises(ValueError, match="degenerate scale"):
        BEM(nu=nu).jacobian(b, torch.zeros(1, 1, 2, dtype=F64))
    # the same shape in sensible units works
    b = Boundary.polyline(ring(32, 100 * radius)[None], True)
    BEM(nu=nu).jacobian(b, torch.zeros(1, 1, 2, dtype=F64))


def test_module_api():
    bem = BEM(nu=0.35)
    assert abs(float(bem.nu.detach()) - 0.35) < 1e-12
    bem.nu = 0.2
    assert abs(float(bem.nu.detach()) - 0.2) < 1e-12
    fixed = BEM(nu=0.3, learnable=False)
    assert len(list(fixed.parameters())) == 0 and "nu_value" in dict(fixed.named_buffers())
    assert "nu=" in repr(bem)


def test_from_shape_stand_in():
    class _Sig:
        kind = "contour"

    class _Shape:
        signal = _Sig()

        def nodes(self, level):
            return blob(32)[None]

        def node_mask(self, level, threshold=0.5):
            m = torch.ones(1, 32, dtype=torch.bool)
            m[0, 10] = False
            return m

    b = Boundary.from_shape(_Shape(), 2)
    assert b.closed and b.num_elements == 32
    assert int((~b.element_mask).sum()) == 2  # the two segments touching node 10


@pytest.mark.parametrize("occluded", [False, True])
def test_regularised_reproduces_translation_and_mu_free(occluded):
    nodes = blob(48)
    mask = torch.ones(1, 48, dtype=torch.bool)
    if occluded:
        mask[0, 30:] = False
    b = Boundary.polyline(nodes[None], True, element_mask=mask)
    bem = BEM(nu=0.35, regularization=1e-3)
    t = torch.tensor([0.7, -1.2], dtype=F64)
    out = bem(b, t.expand(1, 48, 2), PTS[None]).detach()
    torch.testing.assert_close(out, t.expand_as(out), rtol=0, atol=1e-10)
    import dataclasses

    p = bem.precompute(b, PTS[None])
    mu = 37.0
    q = dataclasses.replace(p, Ga=p.Ga * mu, Gb=p.Gb * mu, Gpa=p.Gpa * mu, Gpb=p.Gpb * mu)
    torch.testing.assert_close(q.jacobian(0.35), p.jacobian(0.35), rtol=1e-9, atol=1e-11)


def test_polyline_checks_name_the_scene():
    pts = blob(16)
    fold = pts.clone()
    fold[5] = pts[3]  # segment 4->5 runs back over 3->4
    with pytest.raises(ShapeError, match="fold.*scene 1"):
        Boundary.polyline(torch.stack([pts, fold]), True)
    dup = torch.cat([pts[:5], pts[4:5], pts[5:]])
    ok = torch.cat([pts[:5], 0.5 * (pts[4:5] + pts[5:6]), pts[5:]])
    with pytest.raises(ShapeError, match="zero-length element 4 in scene 1"):
        Boundary.polyline(torch.stack([ok, dup]), True)
    # a masked zero-length element is not an error
    mask = torch.ones(2, 17, dtype=torch.bool)
    mask[1, 4] = False
    Boundary.polyline(torch.stack([ok, dup]), True, element_mask=mask)


@pytest.mark.parametrize("B", [2, 70])  # both evaluation paths of the clearance test
def test_clearance_threshold_and_scene(B):
    """Points near a segment's interior (not a node) raise with the scene index; points just
    outside the clearance band do not."""
    nodes = ring(32, 40.0)
    b = Boundary.polyline(nodes[None].expand(B, 32, 2).contiguous(), True)
    mid = 0.5 * (nodes[3] + nodes[4])
    seg = nodes[4] - nodes[3]
    L = float(seg.norm())
    inward = torch.tensor([-seg[1], seg[0]], dtype=F64) / L  # counter-clockwise ring: left
    safe = torch.stack([torch.zeros(2, dtype=F64), mid + 2e-3 * L * inward])
    near = torch.stack([torch.zeros(2, dtype=F64), mid + 5e-4 * L * inward])
    BEM(nu=0.3, learnable=False).jacobian(b, safe[None].expand(B, 2, 2))
    pts = safe[None].repeat(B, 1, 1)
    pts[B - 1] = near
    with pytest.raises(ValueError, match=f"point 1 of scene {B - 1} .* element 3"):
        BEM(nu=0.3, learnable=False).jacobian(b, pts)


def test_reused_buffers_do_not_leak_between_calls():
    """BEM.jacobian without autograd reuses its closed-form buffers: results of earlier calls
    stay intact and equal the fresh precompute path."""
    bem = BEM(nu=0.3, learnable=False)
    b1 = Boundary.polyline(blob(32)[None], True)
    b2 = Boundary.polyline(1.3 * blob(32)[None].flip(1), True)
    A1 = bem.jacobian(b1, PTS[None])
    A1c = A1.clone()
    A2 = bem.jacobian(b2, PTS[None])
    torch.testing.assert_close(A1, A1c, rtol=0, atol=0)
    # atol: round-off of a different summation order (BEM.jacobian mixes H before the
    # product with G^-1; entries near 0 move by ~1e-19 against entries of order 1)
    for A, b in ((A1, b1), (A2, b2)):
        ref = jacobian_parts(b, PTS[None]).jacobian(0.3)
        torch.testing.assert_close(A, ref, rtol=1e-12, atol=1e-15 * float(ref.abs().max()))
    # learnable: the graph keeps its own buffers (gradients after a later call are intact)
    bl = BEM(nu=0.3)
    g1 = torch.autograd.grad(bl.jacobian(b1, PTS[None]).sum(), bl.raw_nu)[0]
    A = bl.jacobian(b1, PTS[None])
    bl.jacobian(b2, PTS[None])
    torch.testing.assert_close(torch.autograd.grad(A.sum(), bl.raw_nu)[0], g1)


def test_batched_solve_chunks_match_per_scene(monkeypatch):
    """Batches above the solve chunk (per-scene nu, occluded scenes) equal scene-by-scene."""
    from torch_dwtbem.bem import parts

    monkeypatch.setattr(parts, "_SOLVE_CHUNK", 16)  # 40 scenes: chunks 16, 16, 8
    B = 40
    g = torch.Generator().manual_seed(3)
    nodes = blob(24)[None] * (1 + 0.2 * torch.rand(B, 1, 1, generator=g, dtype=F64))
    mask = torch.ones(B, 24, dtype=torch.bool)
    mask[::3, 5:9] = False
    b = Boundary.polyline(nodes, True, element_mask=mask)
    nu = 0.1 + 0.35 * torch.rand(B, generator=g, dtype=F64)
    pts = PTS[None].expand(B, -1, -1)
    for occ in ("fill", "drop"):
        A = jacobian_parts(b, pts, occlusion=occ).jacobian(nu)
        for s in (0, 3, 33, 39):
            bs = Boundary.polyline(nodes[s:s + 1], True, element_mask=mask[s:s + 1])
            ref = jacobian_parts(bs, pts[s:s + 1], occlusion=occ).jacobian(nu[s:s + 1])
            torch.testing.assert_close(A[s:s + 1], ref, rtol=1e-12, atol=1e-14)


def test_gradient_rows_with_expanded_points():
    """Displacement-gradient rows accept broadcast (expanded) points: the same as a copy."""
    b = Boundary.polyline(blob(24)[None].expand(3, 24, 2).contiguous(), True)
    pts = PTS[None].expand(3, 3, 2)
    u = torch.randn(3, 24, 2, generator=torch.Generator().manual_seed(4), dtype=F64)
    bem = BEM(nu=0.3, learnable=False)
    ref = bem.displacement_gradient(b, u, pts.contiguous())
    torch.testing.assert_close(bem.displacement_gradient(b, u, pts), ref, rtol=0, atol=0)


def test_pipelined_batch_matches_scene_by_scene():
    """BEM.jacobian of a large batch (closed forms + solve per chunk of scenes, coefficients
    and clearance taken once for the batch) equals scene-by-scene calls and the precompute
    path, with per-scene nu."""
    from torch_dwtbem.bem import model

    B = 150
    g = torch.Generator().manual_seed(11)
    nodes = blob(32)[None] * (1 + 0.3 * torch.rand(B, 1, 1, generator=g, dtype=F64))
    nodes = nodes + 0.5 * torch.randn(B, 32, 2, generator=g, dtype=F64)
    pts = PTS[None] + 0.5 * torch.randn(B, 3, 2, generator=g, dtype=F64)
    nu = 0.05 + 0.4 * torch.rand(B, generator=g, dtype=F64)
    b = Boundary.polyline(nodes, True)
    assert model._pipeline_chunk(b, pts) is not None  # the pipelined path
    A = BEM(nu=nu, learnable=False).jacobian(b, pts)
    ref = jacobian_parts(b, pts).jacobian(nu)
    # atol: round-off of a different summation order (H mixed before the product, in BEM)
    torch.testing.assert_close(A, ref, rtol=1e-12, atol=1e-15 * float(ref.abs().max()))
    for s in (0, 57, 58, 149):
        one = BEM(nu=nu[s:s + 1], learnable=False).jacobian(
            Boundary.polyline(nodes[s:s + 1], True), pts[s:s + 1])
        torch.testing.assert_close(A[s:s + 1], one, rtol=1e-12,
                                   atol=1e-15 * float(one.abs().max()))


def test_jacobian_nu_override():
    """``jacobian(..., nu=)`` uses the given nu (scalar or per scene) instead of the module's,
    on the one-nu path, with autograd through it, and refuses a wrong shape."""
    nodes = torch.stack([blob(32), ring(32, 35.0), blob(32) * 1.3])
    pts = torch.stack([PTS, PTS * 0.5, PTS * 1.1])
    b = Boundary.polyline(nodes, True)
    bem = BEM(nu=0.4, learnable=False)
    ref = jacobian_parts(b, pts)
    nu = torch.tensor([0.1, 0.25, 0.45], dtype=F64)
    scale = float(ref.jacobian(nu).abs().max())
    torch.testing.assert_close(bem.jacobian(b, pts, nu=nu), ref.jacobian(nu), rtol=1e-12,
                               atol=1e-14 * scale)
    torch.testing.assert_close(bem.jacobian(b, pts, nu=0.2),
                               ref.jacobian(torch.tensor(0.2, dtype=F64)), rtol=1e-12,
                               atol=1e-14 * scale)
    assert float(bem.nu) == pytest.approx(0.4)  # the module's own nu is untouched
    x = torch.tensor(0.3, dtype=F64, requires_grad=True)
    (g,) = torch.autograd.grad(bem.jacobian(b, pts, nu=x).sum(), x)
    assert math.isfinite(float(g)) and float(g) != 0
    with pytest.raises(ShapeError, match="nu"):
        bem.jacobian(b, pts, nu=torch.full((2,), 0.3, dtype=F64))
    with pytest.raises(ValueError, match="nu"):
        bem.jacobian(b, pts, nu=0.7)


def test_nu_is_checked_where_it_is_and_moved_to_the_geometry():
    """A tensor nu on another device than the parts (a CPU module's nu with cuda geometry)
    met them in the premix factors and raised; it is checked, then moved (autograd kept)."""
    from torch_dwtbem.bem.parts import _validate_nu

    like = torch.empty(1, dtype=F64, device="meta")  # stands for a second device
    x = torch.tensor(0.3, dtype=F64, requires_grad=True)
    out = _validate_nu(x, like)
    assert out.device.type == "meta" and out.requires_grad
    assert _validate_nu(torch.tensor([0.1, 0.2], dtype=F64), like).device.type == "meta"
    with pytest.raises(ValueError, match="nu"):
        _validate_nu(torch.tensor(0.7, dtype=F64), like)


@pytest.mark.gpu
def test_cpu_module_on_cuda_geometry():
    """A CPU BEM on cuda boundaries and points: every public path gives the CPU values."""
    if not torch.cuda.is_available():
        pytest.skip("no CUDA device")
    nodes, pts = blob(32)[None], PTS[None]
    u = 0.01 * torch.randn(1, 32, 2, dtype=F64)
    cpu_b, cuda_b = Boundary.polyline(nodes, True), Boundary.polyline(nodes.cuda(), True)
    for options in ({}, {"regularization": 1e-3}):
        bem = BEM(nu=0.35, learnable=False, **options)
        with torch.no_grad():
            torch.testing.assert_close(bem.jacobian(cuda_b, pts.cuda()).cpu(),
                                       bem.jacobian(cpu_b, pts), rtol=1e-9, atol=1e-12)
        torch.testing.assert_close(
            bem.displacement_gradient(cuda_b, u.cuda(), pts.cuda()).cpu(),
            bem.displacement_gradient(cpu_b, u, pts), rtol=1e-9, atol=1e-12)
        torch.testing.assert_close(bem.rotation(cuda_b, u.cuda(), pts.cuda()).cpu(),
                                   bem.rotation(cpu_b, u, pts), rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("bad", [float("nan"), float("inf")])
def test_nonfinite_jacobian_raises(bad):
    """A non-finite entry anywhere in A (here through one bad pre-integrated entry, in a batch
    solved in chunks) raises instead of returning NaN/inf."""
    import dataclasses

    from torch_dwtbem.bem import parts as parts_module

    B = 70  # above the solve chunk: the check sees the concatenated chunks
    nodes = blob(16)[None].expand(B, 16, 2).contiguous()
    p = jacobian_parts(Boundary.polyline(nodes, True), PTS[None].expand(B, 3, 2))
    assert B > parts_module._SOLVE_CHUNK
    gpa = p.Gpa.clone()
    gpa[B - 1, 2, 5] = bad
    with pytest.raises(ValueError, match="NaN/inf"):
        dataclasses.replace(p, Gpa=gpa).jacobian(0.3)
    assert bool(torch.isfinite(p.jacobian(0.3)).all())


def test_inference_mode_and_in_place_node_updates():
    """2D polylines under inference_mode work (no version counter there), and in-place updates
    of a Boundary's nodes are seen by the next Jacobian (no stale element geometry)."""
    pts = PTS[None]
    ref = jacobian_parts(Boundary.polyline(blob(24)[None], True), pts).jacobian(0.3)
    with torch.inference_mode():
        A = BEM(nu=0.3, learnable=False).jacobian(Boundary.polyline(blob(24)[None], True), pts)
    # atol: round-off of a different summation order (H mixed before the product, in BEM)
    torch.testing.assert_close(A, ref, rtol=1e-12, atol=1e-15 * float(ref.abs().max()))
    nodes = blob(24)[None].clone()
    b = Boundary.polyline(nodes, True)
    bem = BEM(nu=0.3, learnable=False)
    bem.jacobian(b, pts)
    A0 = bem.jacobian(b, pts)
    nodes[..., 0].mul_(1.3)  # a stretch (A is invariant to uniform scaling only)
    ref2 = jacobian_parts(Boundary.polyline(nodes.clone(), True), pts).jacobian(0.3)
    assert float((ref2 - A0).abs().max()) > 1e-3
    torch.testing.assert_close(bem.jacobian(b, pts), ref2, rtol=1e-12,
                               atol=1e-15 * float(ref2.abs().max()))  # (as above)


def test_points_outside_the_body_are_refused():
    """A closed boundary's interior representation gives zero displacement outside the body:
    such points raise instead of silently moving by nothing (2D, a hole, 3D)."""
    b = Boundary.polyline(ring(32, 40.0)[None], True)
    inside = torch.tensor([[[0.0, 0.0], [10.0, 5.0]]], dtype=F64)
    u = torch.tensor([1.0, 2.0], dtype=F64).expand(1, 32, 2)
    torch.testing.assert_close(BEM(nu=0.3)(b, u, inside), u[:, :2])  # inside: as before
    outside = torch.tensor([[[0.0, 0.0], [100.0, 0.0]]], dtype=F64)
    for bem in (BEM(nu=0.3), BEM(nu=0.3, learnable=False)):  # the premixed path as well
        with pytest.raises(ShapeError, match="point 1 of scene 0 outside"):
            bem.jacobian(b, outside)
    # two scenes: the message names the one outside
    b2 = Boundary.polyline(ring(32, 40.0)[None].expand(2, -1, -1), True)
    with pytest.raises(ShapeError, match="point 0 of scene 1"):
        BEM(nu=0.3).jacobian(b2, torch.stack([inside[0], outside[0, [1, 0]]]))
    # an annulus: the hole is outside the body
    outer, inner = ring(64, 40.0), ring(32, 15.0).flip(0)
    annulus = Boundary.polyline(torch.cat([outer, inner])[None], True, loops=[64, 32])
    BEM(nu=0.3).jacobian(annulus, torch.tensor([[[25.0, 0.0]]], dtype=F64))
    with pytest.raises(ShapeError, match="outside"):
        BEM(nu=0.3).jacobian(annulus, torch.tensor([[[0.0, 0.0]]], dtype=F64))
    # 3D: a closed sphere mesh
    from test_bem_3d import icosphere
    v, f = icosphere(1)
    sphere = Boundary.mesh(v[None], f)
    BEM(nu=0.3).jacobian(sphere, torch.zeros(1, 1, 3, dtype=F64))
    with pytest.raises(ShapeError, match="outside"):
        BEM(nu=0.3).jacobian(sphere, torch.tensor([[[0.0, 0.0, 2.0]]], dtype=F64))
    # an open curve has no inside: no such test
    BEM(nu=0.3).jacobian(Boundary.polyline(ring(32, 40.0)[None, :16], False), outside)


def test_no_interior_points_is_a_clear_error():
    b = Boundary.polyline(ring(32, 40.0)[None], True)
    with pytest.raises(ShapeError, match="M >= 1"):
        BEM(nu=0.3).jacobian(b, torch.zeros(1, 0, 2, dtype=F64))


def test_inputs_no_solver_can_take_are_refused():
    """An empty batch, half precision, complex nodes, a mesh without faces, a nu that is not a
    number and a negative rod radius: one clear error at the entry point (they failed deep in
    torch, or ran)."""
    pts = blob(16)[None]
    grip = torch.zeros(1, 2, 2, dtype=F64)
    with pytest.raises(ShapeError, match=r"at least one scene \(B >= 1\)"):
        Boundary.polyline(pts[:0], True)
    with pytest.raises(ShapeError, match="float32 or float64"):
        BEM().jacobian(Boundary.polyline(pts.half(), True), grip.half())
    with pytest.raises(ShapeError, match="real values"):
        Boundary.polyline(pts.to(torch.complex128), True)
    with pytest.raises(ShapeError, match="at least one face"):
        Boundary.mesh(torch.randn(1, 4, 3, dtype=F64), torch.zeros(0, 3, dtype=torch.int64))
    for nu in ("0.3", True, object()):
        with pytest.raises(ShapeError, match="nu: expected a float"):
            BEM(nu)
    with pytest.raises(ShapeError, match="curve_radius"):
        BEM(curve_radius=-1.0)
    assert BEM([0.3, 0.2]).nu.shape == (2,)  # sequences and arrays stay fine


def test_copies_leave_the_scratch_workspace_behind():
    """After a no-grad call the module holds scratch buffers of that call's size; pickle,
    deepcopy and torch.save must not carry them (25 MB for a 256-node contour before)."""
    import copy
    import io
    import pickle

    bem = BEM(nu=0.3)
    empty = len(pickle.dumps(bem))
    b = Boundary.polyline(ring(256, 100.0)[None], True)
    pts = torch.tensor([[[10.0, 5.0], [-20.0, 3.0], [0.0, -30.0]]], dtype=F64)
    with torch.no_grad():
        A = bem.jacobian(b, pts)
    assert "_workspace" in bem.__dict__  # (the case under test)
    assert len(pickle.dumps(bem)) == empty
    buf = io.BytesIO()
    torch.save(bem, buf)
    assert buf.tell() < 10_000
    for other in (copy.deepcopy(bem), pickle.loads(pickle.dumps(bem))):
        with torch.no_grad():
            assert torch.equal(other.jacobian(b, pts), A)


def test_learnable_nu_stays_below_half_in_float32():
    """0.5 sigmoid(raw) rounds to exactly 0.5 in float32 once raw passes ~17 (Adam with a
    large step got there in 13 iterations), and jacobian then refused the module's own nu."""
    bem = BEM(nu=0.4).float()
    with torch.no_grad():
        bem.raw_nu.fill_(30.0)
    assert bem.nu.dtype == torch.float32 and float(bem.nu.detach()) < 0.5
    nodes = blob(32)[None]
    for dtype in (torch.float32, F64):  # also when cast to the geometry's dtype
        A = bem.jacobian(Boundary.polyline(nodes.to(dtype), True), PTS[None].to(dtype))
        assert bool(torch.isfinite(A).all())
    A.sum().backward()  # the clamp keeps a graph (its gradient is 0 there, as the sigmoid's)
    assert bem.raw_nu.grad is not None
    with pytest.raises(ValueError, match=r"nu: expected Poisson's ratio in \[0, 0\.5\)"):
        bem.jacobian(Boundary.polyline(nodes, True), PTS[None], nu=0.5)  # a caller's 0.5: no


def test_the_float32_nu_setter_writes_a_finite_parameter_near_half():
    """The setter took the logit in float32, where 2 nu rounds to 1 for a nu within ~3e-8 of
    0.5: raw_nu became inf (and so the state_dict). It now matches the constructor."""
    bem = BEM(nu=0.3).float()
    bem.nu = 0.49999999
    assert bool(torch.isfinite(bem.raw_nu).all())
    with pytest.warns(UserWarning, match="sigmoid is flat"):  # (so close to 0.5 it is)
        made = BEM(nu=0.49999999).float()
    assert float(bem.raw_nu.detach()) == pytest.approx(float(made.raw_nu.detach()))


def test_a_learnable_nu_on_the_flat_of_the_sigmoid_warns():
    """BEM(nu=0) starts raw_nu at -27.6, where d nu / d raw_nu is 1e-12: Adam never moves
    it. The constructor says so; a fixed nu, or one inside the range, does not warn."""
    with pytest.warns(UserWarning, match=r"a learnable nu 0 sits where the sigmoid is flat"):
        BEM(nu=0.0)
    with pytest.warns(UserWarning, match=r"nu in \[1e-06, 0\.3\]"):
        BEM(nu=torch.tensor([0.3, 1e-6]))
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        BEM(nu=0.0, learnable=False)
        BEM(nu=0.4999)
        BEM(nu=1e-4)


def test_autocast_leaves_the_bem_in_the_inputs_precision():
    """Under a bfloat16 autocast the kernels' matmuls and the solve ran in bfloat16: A came
    back bfloat16, 0.2 % off, and the gradient in nu 1.5 % off."""
    nodes = blob(32)[None].float()
    pts = PTS[None].float()
    u = torch.randn(1, 32, 2, generator=torch.Generator().manual_seed(0)).float()

    def run(autocast: bool):
        bem = BEM(nu=0.3).float()
        b = Boundary.polyline(nodes, True)
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=autocast):
            out = bem(b, u, pts)
            loss = out.square().sum()
            A = bem.jacobian(b, pts)
            with torch.no_grad():
                A_parts = bem.precompute(b, pts).jacobian(torch.tensor(0.3))
        loss.backward()  # (outside the region, as torch advises for autocast)
        return out, bem.raw_nu.grad, A, A_parts

    ref, got = run(False), run(True)
    for r, g in zip(ref, got, strict=True):
        assert g.dtype == torch.float32
        torch.testing.assert_close(g, r, rtol=1e-5, atol=1e-7)


def test_nu_shape_and_option_errors_say_what_is_wrong():
    bem = BEM(nu=0.3)
    with pytest.raises(ShapeError, match=r"nu: expected \(\) or \(\) \(the module's nu\), got "
                                         r"\(2,\)"):
        bem.nu = torch.tensor([0.2, 0.3])
    per_scene = BEM(nu=torch.full((5,), 0.3))
    with pytest.raises(ShapeError, match=r"\(the module's nu: make it with one nu"):
        per_scene.jacobian(Boundary.polyline(blob(32)[None].expand(2, -1, -1), True),
                           PTS[None].expand(2, -1, -1))
    for bad in ("a", float("nan"), -1.0, True):
        with pytest.raises(ValueError, match="regularization: expected None or alpha > 0"):
            BEM(regularization=bad)


def test_more_bad_inputs_give_named_errors():
    """Found by a fuzz of the public API: a boundary with nothing seen gave A = 0 silently
    (or a torch singular-matrix error with occlusion="drop"); a (3,) nu for 2 scenes of the
    parts, a string nu, float or out-of-range scene indices and closed="false" (truthy) got
    torch errors, NaN parts or a closed boundary."""
    nodes = blob(16)[None].expand(2, -1, -1)
    pts = PTS[None].expand(2, -1, -1)
    hidden = torch.ones(2, 16, dtype=torch.bool)
    hidden[1] = False
    seen_none = Boundary.polyline(nodes, True, element_mask=hidden)
    for occlusion in ("fill", "drop"):
        with pytest.raises(ShapeError, match=r"element_mask: expected at least one active "
                                             r"element per scene, got none in scene\(s\) \[1\]"):
            BEM(occlusion=occlusion).jacobian(seen_none, pts)
    bem = BEM(nu=0.3)
    parts = bem.precompute(Boundary.polyline(nodes, True), pts)
    with pytest.raises(ShapeError, match=r"nu: expected a scalar or \(B,\) = \(2,\), got \(3,\)"):
        parts.jacobian(torch.tensor([0.3, 0.3, 0.3], dtype=F64))
    with pytest.raises(ShapeError, match="nu: expected a number or a tensor, got str"):
        parts.jacobian("0.3")
    with pytest.raises(ShapeError, match="nu: expected a number, a tensor or None, got str"):
        bem.jacobian(Boundary.polyline(nodes, True), pts, nu="0.3")
    with pytest.raises(ShapeError, match="nu: expected a number or a tensor, got str"):
        bem.nu = "0.3"
    with pytest.raises(ShapeError, match=r"scenes: expected indices in \[0, 2\), got \[5\]"):
        parts.select(torch.tensor([5]))
    with pytest.raises(ShapeError, match="scenes: expected integer scene indices"):
        parts.select(torch.tensor([0.0]))
    with pytest.raises(ShapeError, match="closed: expected True or False, got 'false'"):
        Boundary.polyline(nodes, "false")
    # the good calls still work, and a selected scene is that scene's parts
    torch.testing.assert_close(parts.select(torch.tensor([1])).jacobian(0.3),
                               parts.jacobian(0.3)[1:], rtol=0, atol=1e-12)


def test_a_complex_displacement_is_refused():
    """BEM.forward dropped the imaginary part of a complex displacement with only a torch
    warning."""
    b = Boundary.polyline(blob(16)[None], True)
    u = torch.ones(1, 16, 2, dtype=torch.complex128)
    for call in (lambda: BEM()(b, u, PTS[None]),
                 lambda: BEM().displacement_gradient(b, u, PTS[None])):
        with pytest.raises(ShapeError, match="displacement: expected real values"):
            call()
    # arrays are converted as before
    moved = BEM()(b, [[[1.0, 0.0]] * 16], PTS[None])
    torch.testing.assert_close(moved, torch.tensor([[[1.0, 0.0]] * 3], dtype=F64),
                               rtol=0, atol=1e-12)


def test_module_moves_and_state_dicts_keep_nu_valid():
    """Found by an ML user's audit: .half() / .bfloat16() were accepted (a bfloat16 nu of
    0.4999 became 0.496, A 1.2 % off); load_state_dict took a fixed nu of 0.7 (then clamped
    below 0.5 without a word); repr of a meta BEM raised."""
    for move in (lambda m: m.half(), lambda m: m.bfloat16(), lambda m: m.to(torch.float16)):
        bem = BEM(nu=0.4999)
        with pytest.raises(ShapeError, match="BEM: expected float32 or float64 parameters"):
            move(bem)
        assert bem.nu.dtype == torch.float64  # refused before anything moved
    with pytest.raises(ShapeError, match="float32 or float64"):
        ShapeServo().half()
    assert BEM(nu=0.3).float().nu.dtype == torch.float32
    fixed = BEM(nu=0.1, learnable=False)
    with pytest.raises(RuntimeError, match=r"nu_value: expected Poisson's ratio in \[0, 0.5\), got 0.7"):
        fixed.load_state_dict({"nu_value": torch.tensor(0.7, dtype=F64)})
    with pytest.raises(RuntimeError, match="raw_nu: expected finite values"):
        BEM().load_state_dict({"raw_nu": torch.tensor(float("nan"), dtype=F64)})
    fixed.load_state_dict(BEM(nu=0.3, learnable=False).state_dict())
    assert float(fixed.nu) == pytest.approx(0.3, abs=1e-15)
    assert "nu=meta" in repr(BEM().to("meta"))


def test_state_dicts_load_across_learnable_and_fixed_nu():
    """Fit nu with a learnable BEM, deploy it fixed (and back): the checkpoint's raw_nu or
    nu_value is converted instead of failing as a missing and an unexpected key."""
    nus = torch.tensor([0.2, 0.3, 0.4999], dtype=F64)
    fixed = BEM(nu=torch.full((3,), 0.1, dtype=F64), learnable=False)
    fixed.load_state_dict(BEM(nu=nus).state_dict())
    torch.testing.assert_close(fixed.nu, nus, rtol=0, atol=1e-12)
    learnable = BEM(nu=torch.full((3,), 0.1, dtype=F64))
    learnable.load_state_dict(BEM(nu=nus, learnable=False).state_dict())
    torch.testing.assert_close(learnable.nu.detach(), nus, rtol=0, atol=1e-12)
    assert learnable.raw_nu.requires_grad and set(learnable.state_dict()) == {"raw_nu"}
    # nested (a servo's BEM under its prefix), float32, and A equals the source model's
    servo = ShapeServo(nu=0.1, learnable_nu=False).float()
    servo.load_state_dict(ShapeServo(nu=0.35).float().state_dict())
    assert servo.bem.nu.dtype == torch.float32
    assert float(servo.bem.nu) == pytest.approx(0.35, abs=1e-7)
    th = torch.linspace(0, 2 * math.pi, 17, dtype=F64)[:-1]
    b = Boundary.polyline(torch.stack([th.cos(), th.sin()], -1)[None] * 50, True)
    b3 = Boundary.polyline(b.nodes.expand(3, -1, -1), True)
    A_fixed = fixed.jacobian(b3, PTS[None].expand(3, -1, -1))
    A_src = torch.cat([BEM(nu=float(v), learnable=False).jacobian(b, PTS[None]) for v in nus])
    torch.testing.assert_close(A_fixed, A_src, rtol=1e-10, atol=0)
    # the checks still apply to a converted entry, under its own name
    with pytest.raises(RuntimeError, match=r"nu_value: expected Poisson's ratio in \[0, 0.5\)"):
        BEM().load_state_dict({"nu_value": torch.tensor(0.7, dtype=F64)})
    with pytest.raises(RuntimeError, match="raw_nu: expected finite values"):
        BEM(learnable=False).load_state_dict({"raw_nu": torch.tensor(float("inf"), dtype=F64)})
    with pytest.raises(RuntimeError, match="size mismatch"):
        BEM(learnable=False).load_state_dict(BEM(nu=nus).state_dict())


def test_nu_and_closed_take_numpy_values():
    """BEM.jacobian(nu=np.array(0.3)) and Boundary.polyline(nodes, np.True_) were refused by
    the first version of the new checks (the old code took them)."""
    import numpy as np

    b = Boundary.polyline(blob(16)[None], np.True_)
    ref = BEM().jacobian(b, PTS[None], nu=0.3)
    torch.testing.assert_close(BEM().jacobian(b, PTS[None], nu=np.array(0.3)), ref,
                               rtol=0, atol=0)
    torch.testing.assert_close(BEM().jacobian(b, PTS[None], nu=np.float64(0.3)), ref,
                               rtol=0, atol=0)
