"""TetMesh: io, validation, surface extraction, defaults; the bundled models."""

from __future__ import annotations

import numpy as np
import pytest

from torch_dwtbem._checks import ShapeError
from torch_dwtbem.sim import TetMesh, default_mesh_path
from torch_dwtbem.sim.mesh import point_triangle_distance


def box_mesh(n=(6, 3, 3), size=(0.12, 0.05, 0.04)):
    """Structured box split into 6 tets per cell (Kuhn), centred at the origin."""
    nx, ny, nz = n
    g = np.stack(np.meshgrid(*[np.linspace(-s / 2, s / 2, k + 1) for s, k in zip(size, n,
                                                                            strict=True)],
                             indexing="ij"), -1).reshape(-1, 3)
    idx = np.arange((nx + 1) * (ny + 1) * (nz + 1)).reshape(nx + 1, ny + 1, nz + 1)
    tets = []
    for i in range(nx):
        for j in range(ny):
            for k in range(nz):
                c = [idx[i + a, j + b, k + e] for a in (0, 1) for b in (0, 1) for e in (0, 1)]
                v0, v7 = c[0], c[7]
                for p in ((1, 3), (3, 2), (2, 6), (6, 4), (4, 5), (5, 1)):
                    tets.append([v0, c[p[0]], c[p[1]], v7])
    return g, TetMesh.orient(g, np.array(tets))


def test_box_surface_is_closed_and_outward():
    nodes, tets = box_mesh()
    mesh = TetMesh(nodes, tets)
    f = mesh.surface_faces()
    x = nodes[f]
    # divergence theorem: sum over faces of (centroid . n) * area / 3 = volume for outward faces
    n = np.cross(x[:, 1] - x[:, 0], x[:, 2] - x[:, 0]) / 2
    vol = np.sum(np.einsum("fi,fi->f", x.mean(1), n)) / 3
    assert vol == pytest.approx(0.12 * 0.05 * 0.04, rel=1e-12)
    assert mesh.volumes().sum() == pytest.approx(0.12 * 0.05 * 0.04, rel=1e-12)
    # every edge of a closed surface is shared by exactly two faces
    e = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    _, counts = np.unique(e, axis=0, return_counts=True)
    assert np.all(counts == 2)
    # surface nodes of the structured box are exactly those on its faces
    on_face = np.any(np.isclose(np.abs(nodes), np.array([0.06, 0.025, 0.02])), axis=1)
    assert np.array_equal(mesh.surface_nodes(), np.flatnonzero(on_face))


def test_defaults_on_box():
    nodes, tets = box_mesh()
    mesh = TetMesh(nodes, tets)
    # fixed: first 15 % along the long (x) axis -> the x = -6 cm layer (the next is at -4 cm)
    assert np.array_equal(mesh.fixed, np.flatnonzero(nodes[:, 0] <= -0.06 + 0.15 * 0.12 + 1e-12))
    g = mesh.grasp_points
    assert g.shape == (3, 3)
    assert np.allclose(g[:, 2], 0.02)  # upward (top) face
    assert np.all(g[:, 0] > -0.06 + 0.25 * 0.12 - 1e-12)  # beyond the fixed part + margin
    assert np.allclose(mesh.distance_to_surface(g), 0.0)
    assert len({tuple(p) for p in g}) == 3
    c = mesh.feature_curve
    assert np.isin(c, mesh.surface_nodes()).all()
    assert np.allclose(nodes[c, 2], 0.02)  # the ridge is the top face
    assert nodes[c[0], 0] == pytest.approx(-0.06) and nodes[c[-1], 0] == pytest.approx(0.06)
    # consecutive ids are joined by surface edges (a connected chain)
    f = mesh.surface_faces()
    edges = {tuple(sorted(e)) for t in f for e in ((t[0], t[1]), (t[1], t[2]), (t[2], t[0]))}
    assert all(tuple(sorted((a, b))) in edges for a, b in zip(c[:-1], c[1:], strict=True))


def test_save_load_roundtrip(tmp_path):
    nodes, tets = box_mesh()
    mesh = TetMesh(nodes, tets, fixed=[0, 1, 2])
    mesh.save(tmp_path / "box.npz")
    back = TetMesh.load(tmp_path / "box.npz")
    for k in ("nodes", "tets", "fixed", "grasp_points", "feature_curve"):
        assert np.array_equal(getattr(back, k), getattr(mesh, k)), k
    assert back.nodes.dtype == np.float64 and back.tets.dtype == np.int64
    # optional keys missing -> documented defaults
    np.savez(tmp_path / "bare.npz", nodes=nodes, tets=tets)
    bare = TetMesh.load(tmp_path / "bare.npz")
    assert np.array_equal(bare.fixed, bare.default_fixed())
    assert np.array_equal(bare.grasp_points, bare.default_grasp_points())


def test_from_meshio_reorients_and_compacts(tmp_path):
    import meshio

    nodes, tets = box_mesh()
    flipped = tets.copy()
    flipped[::2, [0, 1]] = flipped[::2, [1, 0]]  # half the tets inverted
    extra = np.vstack([nodes * 1e3, [[1e4, 1e4, 1e4]]])  # in mm, plus an unused point
    meshio.Mesh(extra, [("tetra", flipped)]).write(tmp_path / "box.vtu")
    mesh = TetMesh.from_meshio(tmp_path / "box.vtu", scale=1e-3)
    assert mesh.num_nodes == nodes.shape[0]
    assert np.all(mesh.volumes() > 0)
    assert mesh.volumes().sum() == pytest.approx(0.12 * 0.05 * 0.04, rel=1e-9)


def test_validation_errors():
    nodes, tets = box_mesh()
    with pytest.raises(ShapeError, match="nodes: expected \\(V, 3\\)"):
        TetMesh(nodes[:, :2], tets)
    with pytest.raises(ShapeError, match="tets: expected \\(T, 4\\)"):
        TetMesh(nodes, tets[:, :3])
    bad = nodes.copy()
    bad[0, 0] = np.nan
    with pytest.raises(ShapeError, match="finite"):
        TetMesh(bad, tets)
    t = tets.copy()
    t[0, 0] = nodes.shape[0]
    with pytest.raises(ShapeError, match="node ids in"):
        TetMesh(nodes, t)
    with pytest.raises(ShapeError, match="inverted"):
        TetMesh(nodes, tets[:, [1, 0, 2, 3]])
    flat = nodes.copy()
    t0 = tets[0]
    flat[t0[3]] = flat[t0[:3]].mean(0)  # move a vertex into the opposite face's plane
    with pytest.raises(ShapeError, match="degenerate|inverted"):
        TetMesh(flat, tets)
    with pytest.raises(ShapeError, match="unused"):
        TetMesh(np.vstack([nodes, [[1.0, 1.0, 1.0]]]), tets)
    with pytest.raises(ShapeError, match="distinct"):
        TetMesh(nodes, np.vstack([tets, [[0, 0, 1, 2]]]))
    with pytest.raises(ShapeError, match="grasp_points"):
        TetMesh(nodes, tets, grasp_points=np.zeros((3, 2)))
    interior = np.flatnonzero(np.all(np.abs(nodes) < [0.059, 0.024, 0.019], axis=1))
    with pytest.raises(ShapeError, match="surface node"):
        TetMesh(nodes, tets, feature_curve=interior[:2])


def test_point_triangle_distance_against_brute_force():
    rng = np.random.default_rng(0)
    tri = rng.normal(size=(5, 3, 3))
    p = rng.normal(size=(7, 3)) * 2
    d, q = point_triangle_distance(p, tri)
    # brute force over a dense barycentric grid
    s = np.linspace(0, 1, 201)
    u, v = np.meshgrid(s, s)
    ok = u + v <= 1
    bary = np.stack([1 - u[ok] - v[ok], u[ok], v[ok]], -1)
    pts = np.einsum("kc,fcd->fkd", bary, tri)
    brute = np.linalg.norm(p[:, None, None] - pts[None], axis=-1).min(-1)
    assert np.all(d <= brute + 1e-12) and np.allclose(d, brute, atol=2e-2)
    assert np.allclose(np.linalg.norm(p[:, None] - q, axis=-1), d)


@pytest.mark.parametrize("name, tets, extent", [
    ("liver", (2500, 3500), (0.28, 0.16, 0.14)),
    ("kidney", (600, 2000), (0.11, 0.06, 0.05)),
    ("pancreas", (1000, 3500), (0.22, 0.06, 0.04)),
])
def test_bundled_models(name, tets, extent):
    path = default_mesh_path(name)
    mesh = TetMesh.load(path)
    assert tets[0] <= mesh.num_tets <= tets[1]
    assert np.allclose(np.ptp(mesh.nodes, axis=0), extent, rtol=0.1)
    assert np.all(mesh.volumes() > 0)
    assert mesh.fixed.size > 0 and mesh.grasp_points.shape == (3, 3)
    assert np.allclose(mesh.distance_to_surface(mesh.grasp_points), 0, atol=1e-9)
    assert np.all(mesh.vertex_normals()[mesh.feature_curve, 2] > 0)  # the top faces +z
    # grasp points on the camera-facing side, away from the fixed end
    t = mesh.nodes @ mesh.principal_axis()
    assert np.all(mesh.grasp_points @ mesh.principal_axis() > t[mesh.fixed].max())
    with np.load(path) as data:
        assert data["nodes"].dtype == np.float64 and data["tets"].dtype == np.int64


def test_packaged_copy_matches_repo_models(repo):
    for name in ("liver", "kidney", "pancreas"):
        a, b = repo / "models" / f"{name}.npz", repo / "torch_dwtbem" / "data" / f"{name}.npz"
        with np.load(a) as x, np.load(b) as y:
            assert sorted(x) == sorted(y)
            assert all(np.array_equal(x[k], y[k]) for k in x)
    with pytest.raises(FileNotFoundError, match="bundled models"):
        default_mesh_path("spleen")
