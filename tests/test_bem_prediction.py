"""predict_motion (A(nu) du for many nu, A never formed) against parts.jacobian(nu) @ du."""

from __future__ import annotations

import math

import pytest
import torch

from torch_dwtbem._checks import ShapeError
from torch_dwtbem.bem import Boundary, jacobian_parts
from torch_dwtbem.bem.prediction import predict_motion

F64 = torch.float64


def _blobs(B, n, gen):
    th = torch.arange(n, dtype=F64) * (2 * math.pi / n)
    out = []
    for _ in range(B):
        a, b, c = (torch.rand(3, generator=gen, dtype=F64) * 0.3).tolist()
        rad = 40 * (1 + a * torch.cos(2 * th) + b * torch.sin(3 * th) + 0.3 * c * torch.cos(5 * th))
        out.append(torch.stack([rad * th.cos(), rad * th.sin()], -1))
    return torch.stack(out)


def _pts2d(B):
    p = torch.tensor([[5.0, 3.0], [-10.0, 7.0], [0.0, -20.0]], dtype=F64)
    return p.expand(B, 3, 2).clone()


def _grid(n, B, gen):
    """(B, n*n, 3) gently curved sheets and their quads."""
    s = torch.linspace(-0.05, 0.05, n, dtype=F64)
    X, Y = torch.meshgrid(s, s, indexing="xy")
    nodes = []
    for _ in range(B):
        a = float(torch.rand((), generator=gen, dtype=F64))
        Z = 0.01 * a * torch.cos(20 * X) * torch.sin(15 * Y)
        nodes.append(torch.stack([X, Y, Z], -1).reshape(-1, 3))
    i, j = torch.meshgrid(torch.arange(n - 1), torch.arange(n - 1), indexing="ij")
    k = (i * n + j).reshape(-1)
    faces = torch.stack([k, k + n, k + n + 1, k + 1], -1)
    return torch.stack(nodes), faces


def _cases():
    gen = torch.Generator().manual_seed(3)
    B = 3
    nodes = _blobs(B, 32, gen)
    mask = torch.ones(B, 32, dtype=torch.bool)
    mask[0, 20:] = False
    mask[2, 3:9] = False
    yield "contour", Boundary.polyline(nodes, True), _pts2d(B), {}
    yield "occluded fill", Boundary.polyline(nodes, True, element_mask=mask), _pts2d(B), {}
    yield "occluded drop", Boundary.polyline(nodes, True, element_mask=mask), _pts2d(B), dict(
        occlusion="drop")
    yield "plane stress", Boundary.polyline(nodes, True), _pts2d(B), dict(plane="stress")
    yield "regularised", Boundary.polyline(nodes, True, element_mask=mask), _pts2d(B), dict(
        regularization=1e-3)
    yield "open curve", Boundary.polyline(nodes[:, :20], False), _pts2d(B) * 0.2 + 30, {}
    g, f = _grid(6, 2, gen)
    pts = torch.tensor([[0.01, 0.0, -0.01], [-0.02, 0.01, -0.015]], dtype=F64).expand(2, 2, 3)
    yield "3D sheet", Boundary.mesh(g, f), pts.clone(), {}
    s = torch.linspace(0, 1, 13, dtype=F64)
    curve = torch.stack([s * 0.1, 0.02 * torch.sin(6 * s), 0.01 * s], -1)[None]
    yield "3D curve", Boundary.polyline(curve, False), torch.tensor([[[0.05, 0.01, 0.005]]],
                                                                     dtype=F64), {}


@pytest.mark.parametrize("case", list(_cases()), ids=lambda c: c[0])
def test_prediction_equals_jacobian_times_du(case):
    _, bnd, pts, opts = case
    parts = jacobian_parts(bnd, pts, **opts)
    B, N, d = bnd.nodes.shape
    gen = torch.Generator().manual_seed(7)
    du = torch.randn(B, N * d, generator=gen, dtype=F64)
    nus = torch.stack([torch.linspace(0.0, 0.49, B, dtype=F64),
                       torch.linspace(0.45, 0.05, B, dtype=F64)])  # (K=2, B): per scene
    got = predict_motion(parts, nus, du)
    assert got.shape == (2, B, pts.shape[1] * d)
    for k in range(2):
        want = (parts.jacobian(nus[k]) @ du[..., None])[..., 0]
        torch.testing.assert_close(got[k], want, rtol=1e-11, atol=1e-12 * float(want.abs().max()))
    # (K,) broadcast over scenes
    got1 = predict_motion(parts, torch.tensor([0.3], dtype=F64), du)
    torch.testing.assert_close(got1[0], (parts.jacobian(0.3) @ du[..., None])[..., 0],
                               rtol=1e-11, atol=1e-12 * float(got1.abs().max()))


def test_prediction_bad_input():
    gen = torch.Generator().manual_seed(0)
    parts = jacobian_parts(Boundary.polyline(_blobs(2, 16, gen), True), _pts2d(2))
    du = torch.zeros(2, 32, dtype=F64)
    with pytest.raises(ShapeError, match="du"):
        predict_motion(parts, torch.tensor([0.3]), du[:1])
    with pytest.raises(ShapeError, match="nu"):
        predict_motion(parts, torch.full((2, 3), 0.3), du)
    with pytest.raises(ValueError, match="nu"):
        predict_motion(parts, torch.tensor([0.6]), du)
    with pytest.raises(ShapeError, match="parts"):
        predict_motion("parts", torch.tensor([0.3]), du)


def test_parts_select_equals_precompute_of_the_subset():
    """``JacobianParts.select``: the parts of a subset of the scenes give the Jacobian and
    the predicted motion of those scenes."""
    from torch_dwtbem.bem import BEM

    g = torch.Generator().manual_seed(2)
    t = torch.arange(32, dtype=torch.float64) * (2 * math.pi / 32)
    ring = torch.stack([40 * t.cos(), 30 * t.sin()], -1)
    nodes = ring[None] * (1 + 0.2 * torch.rand(4, 1, 1, generator=g, dtype=torch.float64))
    pts = torch.tensor([[5.0, 3.0], [-10.0, 7.0], [0.0, -12.0]], dtype=torch.float64)
    pts = pts[None].expand(4, 3, 2).contiguous()
    parts = BEM(0.4).precompute(Boundary.polyline(nodes, True), pts)
    keep = torch.tensor([3, 1])
    sub = parts.select(keep)
    nu = torch.tensor([0.1, 0.45], dtype=torch.float64)
    full = torch.full((4,), 0.3, dtype=torch.float64).index_put((keep,), nu)
    torch.testing.assert_close(sub.jacobian(nu), parts.jacobian(full)[keep])
    du = torch.randn(2, 64, generator=g, dtype=torch.float64)
    want = (parts.jacobian(torch.full((4,), 0.2, dtype=torch.float64))[keep] @ du[..., None])[..., 0]
    torch.testing.assert_close(predict_motion(sub, torch.tensor([0.2]), du)[0], want)
