"""Boundary.slab: the closed body the servo builds under a seen surface grid."""

import torch

from torch_dwtbem.bem import BEM, Boundary

D = torch.float64


def _grid(h=5, w=6, bump=0.01):
    y, x = torch.meshgrid(torch.linspace(0, 0.08, h, dtype=D), torch.linspace(0, 0.1, w, dtype=D),
                          indexing="ij")
    z = bump * torch.sin(20 * x) * torch.cos(15 * y)
    return torch.stack([x, y, z], -1)[None]  # (1, h, w, 3)


def test_slab_is_closed_and_consistently_oriented():
    b = Boundary.slab(_grid(), torch.tensor([[0.0, 0.0, -0.02]], dtype=D))
    f = b.elements
    edges = torch.cat([f[:, [k, (k + 1) % 4]] for k in range(4)])
    key = {(int(u), int(v)) for u, v in edges}
    assert len(key) == len(edges)  # no directed edge twice
    assert all((v, u) in key for u, v in key)  # every edge met once in each direction


def test_slab_reproduces_translation_and_linear_field_inside():
    grid = _grid()
    b = Boundary.slab(grid, torch.tensor([[0.0, 0.0, -0.02]], dtype=D))
    p = torch.tensor([[[0.05, 0.04, -0.01], [0.03, 0.05, -0.012]]], dtype=D)
    bem = BEM(0.4, learnable=False)
    t = torch.tensor([1e-3, -2e-3, 5e-4], dtype=D)
    u = bem(b, t.expand(1, b.num_nodes, 3), p)
    torch.testing.assert_close(u, t.expand(1, 2, 3), rtol=0, atol=1e-12)
    E = torch.tensor([[1e-2, 2e-3, 0], [-1e-3, 5e-3, 1e-3], [0, 2e-3, -4e-3]], dtype=D)
    u = bem(b, b.nodes @ E.T, p)
    want = p @ E.T
    assert float((u - want).norm() / want.norm()) < 0.05


def test_slab_jacobian_differentiable_in_the_geometry():
    """With nodes requiring grad the quadrature runs without out=/in-place kernels: same A as
    the fast path, and d(sum w A)/d(node) matches central finite differences."""
    grid = _grid(3, 4)
    off = torch.tensor([[0.0, 0.0, -0.02]], dtype=D)
    p = torch.tensor([[[0.05, 0.04, -0.01]]], dtype=D)
    bem = BEM(0.4, learnable=False)
    wts = torch.randn(3, 24 * 3, generator=torch.Generator().manual_seed(1), dtype=D)

    def f(x):
        return (bem.jacobian(Boundary.slab(x, off), p)[0] * wts).sum()

    x = grid.clone().requires_grad_(True)
    val = f(x)
    (g,) = torch.autograd.grad(val, x)
    with torch.no_grad():
        torch.testing.assert_close(val, f(grid), rtol=1e-13, atol=0)
        for idx in ((0, 1, 2, 2), (0, 0, 1, 0), (0, 2, 3, 1)):
            e = torch.zeros_like(grid)
            e[idx] = 1e-6
            fd = (f(grid + e) - f(grid - e)) / 2e-6
            torch.testing.assert_close(g[idx], fd, rtol=1e-4, atol=1e-6)
