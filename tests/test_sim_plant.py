"""Scene: the FEM plant against scikit-fem, between materials, invariances, batching, errors."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from torch_dwtbem._checks import ShapeError
from torch_dwtbem.sim import EquilibriumError, Scene, TetMesh, default_mesh_path
from torch_dwtbem.sim.plant import axis_angle_to_matrix


def _moves(B, G, scale, seed=0):
    g = torch.Generator().manual_seed(seed)
    d = torch.rand(B, G, 3, generator=g, dtype=torch.float64) - 0.5
    d[..., 2] += 0.8  # mostly lifting, as in the servo tasks
    return d * scale


def _skfem_displacement(mesh, scene, u_prescribed, nu, mu):
    """Reference: scikit-fem's linear elasticity with the same Dirichlet nodes and values."""
    from skfem import Basis, ElementTetP1, ElementVector, MeshTet, asm, condense, solve
    from skfem.models.elasticity import linear_elasticity

    m = MeshTet(mesh.nodes.T.copy(), mesh.tets.T.copy())
    basis = Basis(m, ElementVector(ElementTetP1()))
    lam = 2 * mu * nu / (1 - 2 * nu)
    K = asm(linear_elasticity(lam, mu), basis)
    nd = basis.nodal_dofs  # (3, V): dof of component c of node i
    pres = np.concatenate([scene.fixed_nodes.numpy(), torch.cat(scene.gripped_nodes).numpy()])
    D = nd[:, pres].T.reshape(-1)
    x = np.zeros(K.shape[0])
    x[nd.T.reshape(-1)] = u_prescribed.reshape(-1)
    u = solve(*condense(K, x=x, D=D))
    return u[nd.T.reshape(-1)].reshape(-1, 3)


def test_linear_equals_scikit_fem(kidney):
    scene = Scene(kidney, "linear", mu=2000.0, nu=0.45, batch_size=2)
    d = _moves(2, 3, 0.01)
    w = torch.zeros(2, 3, 3, dtype=torch.float64)
    w[1, 0] = torch.tensor([0.0, 0.2, 0.1])  # a rotated gripper in scene 1
    nodes = scene.move_grippers(d, rotation=w)
    rest = torch.as_tensor(kidney.nodes)
    for b in range(2):
        u = (nodes[b] - rest).numpy()
        u_ref = _skfem_displacement(kidney, scene, u, 0.45, 2000.0)
        # prescribed values are copied; the free nodes are what the solver decides
        assert np.abs(u - u_ref).max() <= 1e-8 * np.abs(u_ref).max()
        assert np.abs(u_ref).max() > 5e-3
    # gripped nodes move rigidly with the gripper (translation + rotation about its point)
    g = scene.gripped_nodes[0]
    R = axis_angle_to_matrix(w[1, 0])
    p0 = torch.as_tensor(kidney.grasp_points[0])
    expect = p0 + d[1, 0] + (rest[g] - p0) @ R.T
    torch.testing.assert_close(nodes[1, g], expect, rtol=0, atol=1e-15)
    torch.testing.assert_close(scene.gripper_positions[1, 0], p0 + d[1, 0])
    assert torch.equal(nodes[:, scene.fixed_nodes], rest[scene.fixed_nodes].expand(2, -1, -1))


def test_linear_steps_accumulate_and_reset(kidney):
    scene = Scene(kidney, "linear")
    d = _moves(1, 3, 0.005)
    scene.move_grippers(d)
    two = scene.move_grippers(d).clone()
    one = Scene(kidney, "linear").move_grippers(2 * d)
    torch.testing.assert_close(two, one, rtol=0, atol=1e-15)
    scene.reset()
    torch.testing.assert_close(scene.nodes[0], torch.as_tensor(kidney.nodes))


@pytest.mark.parametrize("material", ["neo_hookean", "corotational"])
def test_hyperelastic_matches_linear_for_small_moves(kidney, material):
    d = _moves(1, 3, 1e-4)  # 0.1 mm
    lin = Scene(kidney, "linear").move_grippers(d)
    scene = Scene(kidney, material)
    hyper = scene.move_grippers(d)
    rest = torch.as_tensor(kidney.nodes)
    u_lin, u_hyp = lin - rest, hyper - rest
    assert (u_hyp - u_lin).norm() <= 1e-3 * u_lin.norm()
    assert (u_hyp - u_lin).norm() > 0  # really a different (nonlinear) solver
    # equilibrium: free-node forces below 1e-8 of the step's initial residual (gripped nodes
    # moved, free nodes at rest), both recomputed here
    free = scene.free_nodes
    r_end = scene.internal_forces()[0, free].norm()
    hold = rest.clone()[None]
    pres = torch.cat(scene.gripped_nodes)
    hold[0, pres] = hyper[0, pres]
    r_start = scene.internal_forces(hold)[0, free].norm()
    assert r_end <= 1e-8 * r_start
    assert scene.last_info.iterations[0] >= 1


@pytest.mark.parametrize("material", ["neo_hookean", "corotational"])
def test_large_move_converges_and_differs_from_linear(kidney, material):
    d = _moves(1, 3, 0.02)  # 2 cm lift
    scene = Scene(kidney, material)
    x = scene.move_grippers(d)
    lin = Scene(kidney, "linear").move_grippers(d)
    rest = torch.as_tensor(kidney.nodes)
    rel = ((x - lin).norm() / (lin - rest).norm()).item()
    assert 1e-3 < rel < 0.5  # a real nonlinear effect, same order as the motion
    r = scene.internal_forces()[0, scene.free_nodes].norm()
    assert r <= 1e-8 * scene.last_info.initial_residual[0]


@pytest.mark.parametrize("material", ["linear", "neo_hookean", "corotational"])
def test_mu_scaling_leaves_displacements_unchanged(kidney, material):
    d = _moves(1, 3, 0.01).expand(3, 3, 3)
    mu = torch.tensor([500.0, 50_000.0, 500.0], dtype=torch.float64)
    nu = torch.tensor([0.3, 0.3, 0.45], dtype=torch.float64)
    x = Scene(kidney, material, mu=mu, nu=nu, batch_size=3).move_grippers(d)
    u = x - torch.as_tensor(kidney.nodes)
    assert (u[0] - u[1]).norm() <= 1e-8 * u[0].norm()
    assert (u[0] - u[2]).norm() > 1e-4 * u[0].norm()  # but nu matters


@pytest.mark.parametrize("material", ["linear", "neo_hookean"])
def test_batch_equals_loop(kidney, material):
    mu = torch.tensor([800.0, 1500.0, 3000.0], dtype=torch.float64)
    nu = torch.tensor([0.3, 0.45, 0.3], dtype=torch.float64)
    d = _moves(3, 3, 0.01, seed=1)
    w = 0.1 * _moves(3, 3, 1.0, seed=2)
    batch = Scene(kidney, material, mu=mu, nu=nu, batch_size=3)
    out = batch.move_grippers(d, rotation=w)
    for b in range(3):
        one = Scene(kidney, material, mu=float(mu[b]), nu=float(nu[b]))
        ref = one.move_grippers(d[b:b + 1], rotation=w[b:b + 1])
        torch.testing.assert_close(out[b:b + 1], ref, rtol=0, atol=1e-13)


@pytest.mark.parametrize("material", ["neo_hookean", "corotational"])
def test_rigid_motion_is_stress_free(kidney, material):
    """Without fixed nodes, grippers moved as one rigid body give exactly that rigid motion."""
    scene = Scene(kidney, material, fixed=[])
    w = torch.tensor([0.1, -0.2, 0.3], dtype=torch.float64)  # ~21 degrees
    R = axis_angle_to_matrix(w)
    c = torch.tensor([0.01, 0.0, -0.005], dtype=torch.float64)
    p = torch.as_tensor(kidney.grasp_points)
    delta = (c + (p - c) @ R.T - p + torch.tensor([0.0, 0.01, 0.02]))[None]
    x = scene.move_grippers(delta, rotation=w.expand(1, 3, 3))
    rest = torch.as_tensor(kidney.nodes)
    expect = c + (rest - c) @ R.T + torch.tensor([0.0, 0.01, 0.02], dtype=torch.float64)
    torch.testing.assert_close(x[0], expect, rtol=0, atol=1e-9)


def test_dense_solver_equals_sparse(kidney):
    d = _moves(1, 3, 0.01)
    a = Scene(kidney, "neo_hookean", solver="sparse").move_grippers(d)
    b = Scene(kidney, "neo_hookean", solver="dense").move_grippers(d)
    torch.testing.assert_close(a, b, rtol=0, atol=1e-12)


def test_dtype_and_device(kidney, device, dtype):
    scene = Scene(kidney, "linear", batch_size=2, dtype=dtype, device=device)
    d = _moves(2, 3, 0.01).to(device=device, dtype=dtype)
    x = scene.move_grippers(d)
    assert x.dtype == dtype and x.device.type == device.type and x.shape == (2, 302, 3)
    ref = Scene(kidney, "linear", batch_size=2).move_grippers(d.double().cpu())
    torch.testing.assert_close(x.double().cpu(), ref, rtol=1e-6, atol=1e-7)
    assert scene.gripper_positions.dtype == dtype and scene.faces.shape[1] == 3


def test_bad_inputs(kidney):
    gp = kidney.grasp_points.copy()
    far = gp.copy()
    far[1, 2] += 0.01  # 1 cm above the surface
    with pytest.raises(ValueError, match=r"grasp_points\[1\]: expected within 5.0 mm"):
        Scene(kidney, grasp_points=far)
    on_fixed = gp.copy()
    on_fixed[0] = kidney.nodes[kidney.fixed[np.argmax(kidney.nodes[kidney.fixed, 2])]]
    with pytest.raises(ValueError, match="overlaps .* fixed nodes"):
        Scene(kidney, grasp_points=on_fixed)
    twin = gp.copy()
    twin[2] = twin[1]
    with pytest.raises(ValueError, match="overlaps gripper 1"):
        Scene(kidney, grasp_points=twin)
    with pytest.raises(ValueError, match="nu: expected values in"):
        Scene(kidney, nu=0.5)
    with pytest.raises(ValueError, match="mu: expected values"):
        Scene(kidney, mu=-1.0)
    with pytest.raises(ShapeError, match=r"mu: expected a float or \(2,\)"):
        Scene(kidney, mu=[1.0, 2.0, 3.0], batch_size=2)
    with pytest.raises(ValueError, match="material"):
        Scene(kidney, "stvk")
    # an integer dtype truncated every node to 0 m; NaN / zero solver settings blamed the move
    for kwargs, name in ((dict(dtype=torch.int64), "dtype"), (dict(dtype=torch.float16), "dtype"),
                         (dict(rtol=float("nan")), "rtol"), (dict(rtol=-1.0), "rtol"),
                         (dict(max_iterations=0), "max_iterations"),
                         (dict(max_load_steps=0), "max_load_steps"),
                         (dict(grasp_radius=float("nan")), "grasp_radius")):
        with pytest.raises(ShapeError, match=name):
            Scene(kidney, "linear", **kwargs)
    scene = Scene(kidney, "linear")
    with pytest.raises(ShapeError, match=r"delta: expected \(1, 3, 3\)"):
        scene.move_grippers(torch.zeros(1, 2, 3))
    with pytest.raises(ShapeError, match="finite"):
        scene.move_grippers(torch.full((1, 3, 3), float("nan")))


def test_impossible_step_raises_and_keeps_state(kidney):
    scene = Scene(kidney, "neo_hookean", max_load_steps=2)
    d = _moves(1, 3, 0.005)
    before = scene.move_grippers(d).clone()
    pos = scene.gripper_positions.clone()
    crush = torch.zeros(1, 3, 3, dtype=torch.float64)
    crush[0, 0] = torch.tensor([-0.2, 0.0, -0.1])  # drives one patch through the organ
    with pytest.raises(EquilibriumError, match="scene 0: no equilibrium.*unchanged"):
        scene.move_grippers(crush)
    assert torch.equal(scene.nodes, before) and torch.equal(scene.gripper_positions, pos)
    scene.move_grippers(d)  # still usable


def test_failing_increment_is_the_scenes_outcome_in_its_batch(kidney):
    """Scene.failing_increment (reachable_targets' per-scene redraws): the load increment at
    which the batch's move fails for that scene, None where the batch moves it; the state is
    left as it was."""
    scene = Scene(kidney, "neo_hookean", batch_size=2, max_load_steps=2)
    d = _moves(2, 3, 0.005)
    d[1, 0] = torch.tensor([-0.2, 0.0, -0.1])  # scene 1 drives a patch through the organ
    before = scene.nodes.clone()
    assert scene.failing_increment(0, d[0], torch.zeros(3, 3), 2) is None
    k = scene.failing_increment(1, d[1], torch.zeros(3, 3), 2)
    assert k in (1, 2) and torch.equal(scene.nodes, before)
    for _ in range(k - 1):  # the batch takes the increments before it ...
        scene.move_grippers(d / 2)
    with pytest.raises(EquilibriumError, match="scene 1"):  # ... and fails at that one
        scene.move_grippers(d / 2)
    scene.reset()
    scene.move_grippers(d[:1].expand(2, -1, -1) / 2)  # (scene 0's own move goes through)
    assert Scene(kidney, "linear").failing_increment(0, d[1], torch.zeros(3, 3), 2) is None


@pytest.mark.slow
def test_liver_neo_hookean_large_steps():
    mesh = TetMesh.load(default_mesh_path("liver"))
    scene = Scene(mesh, "neo_hookean", batch_size=1)
    for _ in range(3):
        x = scene.move_grippers(_moves(1, 3, 0.02))
        r = scene.internal_forces()[0, scene.free_nodes].norm()
        assert r <= 1e-8 * scene.last_info.initial_residual[0]
    assert torch.isfinite(x).all()


def test_scene_state_is_not_aliased(kidney):
    """move_grippers returned the scene's own tensor (an in-place edit moved the scene), and
    rest_nodes shared TetMesh.nodes' memory (an edit moved the mesh and the next Scene)."""
    mesh = TetMesh(kidney.nodes.copy(), kidney.tets, kidney.fixed, kidney.grasp_points)
    before = mesh.nodes.copy()
    scene = Scene(mesh, "linear", batch_size=2)
    out = scene.move_grippers(torch.full((2, scene.num_grippers, 3), 1e-3, dtype=torch.float64))
    disp = scene.displacements.clone()
    out += 0.01
    scene.nodes.add_(0.01)
    scene.rest_nodes.add_(0.05)
    torch.testing.assert_close(scene.displacements, disp, rtol=0, atol=0)
    np.testing.assert_array_equal(mesh.nodes, before)
    assert Scene(mesh, "linear", batch_size=np.int64(1)).batch_size == 1  # numpy ints too
    with pytest.raises(ValueError, match="batch_size: expected an int >= 1, got True"):
        Scene(mesh, "linear", batch_size=True)


def test_a_repeated_tet_is_refused(kidney):
    """A duplicated tet counted its stiffness twice and opened the surface, silently."""
    tets = np.concatenate([kidney.tets, kidney.tets[5:6, [1, 0, 2, 3]][:, [1, 0, 2, 3]]])
    with pytest.raises(ShapeError, match=r"tets: expected each tet once, got 1 repeated "
                                         r"\(first: tet 5"):
        TetMesh(kidney.nodes, tets, kidney.fixed, kidney.grasp_points)
