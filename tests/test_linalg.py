"""The LU wrappers of ``torch_dwtbem._linalg`` under two explicit torch threads, where
torch 2.13's batched CPU LU of matrices above ~140 x 140 fails or hangs (see the module):
each wrapper must equal the single-matrix results, and the 3D BEM must give the same A with
two threads as with one. (The raw batched torch call is not run here: it can hang.)"""

import pytest
import torch

from torch_dwtbem import BEM, _linalg
from torch_dwtbem.bem import Boundary


def _systems(B=3, n=200, k=9):
    g = torch.Generator().manual_seed(0)
    G = torch.randn(B, n, n, generator=g, dtype=torch.float64) + n * torch.eye(n, dtype=torch.float64)
    R = torch.randn(B, n, k, generator=g, dtype=torch.float64)
    return G, R


def _one_by_one(G, R):
    return torch.stack([torch.linalg.solve(a, b) for a, b in zip(G, R, strict=True)])


def test_solve_and_factors_equal_one_matrix_at_a_time(two_threads):
    G, R = _systems()
    assert _linalg._one_at_a_time(G)  # (the case the wrappers exist for)
    ref = _one_by_one(G, R)
    torch.testing.assert_close(_linalg.solve(G, R), ref, rtol=0, atol=1e-12)
    torch.testing.assert_close(_linalg.solve(G, R[0]), _one_by_one(G, R[0].expand(3, -1, -1)),
                               rtol=0, atol=1e-12)  # a shared right-hand side broadcasts
    LU, piv, info = _linalg.lu_factor_ex(G)
    assert info.tolist() == [0, 0, 0]
    torch.testing.assert_close(torch.linalg.lu_solve(LU, piv, R), ref, rtol=0, atol=1e-12)
    LU, piv = _linalg.lu_factor(G.mT)  # the column-major view the BEM factors
    y = torch.linalg.lu_solve(LU, piv, R, adjoint=True)
    torch.testing.assert_close(y, ref, rtol=0, atol=1e-12)


def test_in_place_factorisation_into_given_buffers(two_threads):
    """The BEM's pattern: factor G^T where it lies, pivots and info into scratch buffers."""
    G, R = _systems()
    buf = G.clone()
    Gt = buf.mT
    piv = torch.empty(3, 200, dtype=torch.int32)
    info = torch.empty(3, dtype=torch.int32)
    _linalg.lu_factor_ex(Gt, out=(Gt, piv, info))
    assert info.tolist() == [0, 0, 0]
    S = torch.linalg.lu_solve(Gt, piv, R)  # G^T S = R
    torch.testing.assert_close(S, _one_by_one(G.mT, R), rtol=0, atol=1e-12)


def test_singular_and_gradient(two_threads):
    G, R = _systems()
    Gs = G.clone()
    Gs[1] = 0
    with pytest.raises(RuntimeError, match="singular"):
        _linalg.solve(Gs, R)
    A = G.clone().requires_grad_()
    _linalg.solve(A, R).square().sum().backward()
    A1 = G[0].clone().requires_grad_()
    torch.linalg.solve(A1, R[0]).square().sum().backward()
    torch.testing.assert_close(A.grad[0], A1.grad, rtol=1e-10, atol=1e-14)


def test_small_or_single_thread_cases_are_the_torch_call(one_thread):
    G, R = _systems(n=64)
    assert not _linalg._one_at_a_time(G)
    assert not _linalg._one_at_a_time(_systems()[0])  # one thread: batched is fine


def test_3d_bem_batch_with_two_threads_equals_one_thread():
    """An 80-face closed mesh (G is 240 x 240), two scenes: the same A with 1 and 2 threads."""
    from test_bem_3d import icosphere

    v, f = icosphere(1)  # 42 nodes, 80 faces
    nodes = torch.stack([v, 1.2 * v])  # (2, V, 3)
    pts = torch.tensor([[[0.1, 0.0, 0.0], [0.0, 0.2, 0.1]]], dtype=torch.float64).expand(2, -1, -1)
    n = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        A1 = BEM(nu=0.3, learnable=False).jacobian(Boundary.mesh(nodes, f), pts)
        torch.set_num_threads(2)
        A2 = BEM(nu=0.3, learnable=False).jacobian(Boundary.mesh(nodes, f), pts)
    finally:
        torch.set_num_threads(n)
    assert 3 * f.shape[0] > _linalg._BATCHED_MAX_N
    torch.testing.assert_close(A2, A1, rtol=1e-10, atol=1e-12)


def test_symmetric_splu_solves_the_plant_tangent_as_scipy_default_does():
    """The plant's and the online-FEM baseline's sparse LU (a symmetric ordering): the same
    solution as SciPy's default order on the liver's neo-Hookean tangent and on an
    indefinite shift of it, with less fill."""
    import numpy as np
    import scipy.sparse as sp
    import scipy.sparse.linalg as spla

    from torch_dwtbem._sparse import symmetric_splu
    from torch_dwtbem.sim import Scene, TetMesh, default_mesh_path

    scene = Scene(TetMesh.load(default_mesh_path("liver")), "neo_hookean")
    x = scene._x[0].clone()
    x[scene.free_nodes] += 1e-3 * torch.randn(len(scene.free_nodes), 3,
                                              generator=torch.Generator().manual_seed(0),
                                              dtype=torch.float64)
    _, _, Ke = scene._element_terms(x, float(scene.mu[0]), float(scene.lam[0]), tangent=True,
                                    clamp=False)
    K = scene._assemble_ff(Ke).tocsc()
    rhs = np.random.default_rng(0).standard_normal((K.shape[0], 3))
    for M in (K, (K - 50.0 * sp.identity(K.shape[0])).tocsc()):  # SPD, then indefinite
        lu, ref = symmetric_splu(M), spla.splu(M)
        xs, xr = lu.solve(rhs), ref.solve(rhs)
        backward = np.abs(M @ xs - rhs).max() / (abs(M).sum(1).max() * np.abs(xs).max())
        assert backward < 1e-14  # (threshold 0 with no ordering: 1.6e-13)
        assert np.abs(xs - xr).max() / np.abs(xr).max() < 1e-10
    lu, ref = symmetric_splu(K), spla.splu(K)
    assert lu.L.nnz + lu.U.nnz < 0.85 * (ref.L.nnz + ref.U.nnz)
