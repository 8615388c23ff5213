"""3D BEM: closed triangle mesh (icosphere) and space curves."""

from __future__ import annotations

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
