"""Tetrahedral organ meshes: loading, validation, surface extraction and default annotations.

A :class:`TetMesh` holds P1 tetrahedra in metres (world z up, the camera looks down from +z)
plus three optional annotations used by the simulator:

- ``fixed`` (K,) int64: node ids held in place (the "ligament");
- ``grasp_points`` (G, 3) float64: where the grippers hold the surface;
- ``feature_curve`` (L,) int64: an ordered chain of surface node ids (a tracked curve).

Missing annotations get documented defaults (:meth:`TetMesh.default_fixed`,
:meth:`TetMesh.default_grasp_points`, :meth:`TetMesh.default_feature_curve`).
Arrays are kept as numpy (float64 / int64); :class:`~torch_dwtbem.sim.plant.Scene` moves them
to torch.
"""

from __future__ import annotations

import pathlib
import zipfile
from typing import Any

import numpy as np

from .._checks import ShapeError

__all__ = ["TetMesh", "default_mesh_path", "point_triangle_distance"]

# outward faces of a positively oriented tet (a, b, c, d): each face's normal points away from
# the opposite vertex
_TET_FACES = np.array([[1, 2, 3], [0, 3, 2], [0, 1, 3], [0, 2, 1]], dtype=np.int64)

MODEL_NAMES = ("liver", "kidney", "pancreas")


def _as_array(x: Any, dtype, name: str) -> np.ndarray:
    if hasattr(x, "detach"):  # torch tensor
        x = x.detach().cpu().numpy()
    try:
        arr = np.asarray(x)
    except (TypeError, ValueError) as exc:
        raise ShapeError(f"{name}: expected an array, got {type(x).__name__}") from exc
    if dtype is np.int64:
        if arr.size and not np.issubdtype(arr.dtype, np.integer):
            if not np.issubdtype(arr.dtype, np.floating) or not np.all(arr == np.round(arr)):
                raise ShapeError(f"{name}: expected integer node ids, got dtype {arr.dtype}")
        return arr.astype(np.int64)
    if not (np.issubdtype(arr.dtype, np.floating) or np.issubdtype(arr.dtype, np.integer)):
        raise ShapeError(f"{name}: expected a float array, got dtype {arr.dtype}")
    return arr.astype(np.float64)


def _signed_volumes(nodes: np.ndarray, tets: np.ndarray) -> np.ndarray:
    x = nodes[tets]
    d = x[:, 1:] - x[:, :1]  # (T, 3, 3) rows = edge vectors
    return np.einsum("ti,ti->t", d[:, 0], np.cross(d[:, 1], d[:, 2])) / 6.0


def point_triangle_distance(
    points: np.ndarray, tri: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Distance from every point to every triangle, and the closest points.

    Args:
        points: (M, 3).
        tri: (F, 3, 3) triangle corners.

    Returns:
        dist (M, F) and closest (M, F, 3).
    """
    p = points[:, None, :]
    a, b, c = tri[None, :, 0], tri[None, :, 1], tri[None, :, 2]
    ab, ac = b - a, c - a
    n = np.cross(ab, ac)
    nn = np.einsum("...i,...i->...", n, n)
    nn = np.where(nn > 0, nn, 1.0)
    # projection onto the plane and its barycentric coordinates
    t = np.einsum("...i,...i->...", p - a, n) / nn
    q = p - t[..., None] * n
    w_b = np.einsum("...i,...i->...", np.cross(q - a, ac), n) / nn
    w_c = np.einsum("...i,...i->...", np.cross(ab, q - a), n) / nn
    inside = (w_b >= 0) & (w_c >= 0) & (w_b + w_c <= 1)
    best = np.where(inside[..., None], q, np.inf)
    dist = np.where(inside, np.linalg.norm(p - q, axis=-1), np.inf)
    for u, v in ((a, b), (b, c), (c, a)):  # edges: closest point on each segment
        e = v - u
        ee = np.einsum("...i,...i->...", e, e)
        s = np.clip(np.einsum("...i,...i->...", p - u, e) / np.where(ee > 0, ee, 1.0), 0, 1)
        r = u + s[..., None] * e
        d = np.linalg.norm(p - r, axis=-1)
        better = d < dist
        dist = np.where(better, d, dist)
        best = np.where(better[..., None], r, best)
    return dist, best


class TetMesh:
    """A P1 tetrahedral mesh in metres with simulator annotations.

    Args:
        nodes: (V, 3) float positions [m].
        tets: (T, 4) int node ids, positive volume (det[x1-x0, x2-x0, x3-x0] > 0).
        fixed: (K,) int node ids held fixed, or None for :meth:`default_fixed`.
        grasp_points: (G, 3) float gripper positions on the surface, or None for
            :meth:`default_grasp_points`.
        feature_curve: (L,) int ordered surface node ids, or None for
            :meth:`default_feature_curve`.
        name: optional label.

    Raises:
        ShapeError: wrong shapes, non-finite nodes, ids out of range, unused nodes, inverted
            (negative volume) or degenerate (near-zero volume) tets, fixed ids out of range,
            feature-curve ids that are not surface nodes.

    Example:
        >>> mesh = TetMesh.load(default_mesh_path("kidney"))
        >>> mesh.nodes.shape[1], mesh.tets.shape[1], mesh.grasp_points.shape
        (3, 4, (3, 3))
    """

    def __init__(
        self,
        nodes,
        tets,
        fixed=None,
        grasp_points=None,
        feature_curve=None,
        *,
        name: str = "",
    ) -> None:
        nodes = _as_array(nodes, np.float64, "nodes")
        tets = _as_array(tets, np.int64, "tets")
        if nodes.ndim != 2 or nodes.shape[1] != 3 or nodes.shape[0] < 4:
            raise ShapeError(f"nodes: expected (V, 3) with V >= 4, got {tuple(nodes.shape)}")
        if tets.ndim != 2 or tets.shape[1] != 4 or tets.shape[0] < 1:
            raise ShapeError(f"tets: expected (T, 4) with T >= 1, got {tuple(tets.shape)}")
        if not np.all(np.isfinite(nodes)):
            raise ShapeError("nodes: expected finite values, got NaN or inf")
        V = nodes.shape[0]
        if tets.min() < 0 or tets.max() >= V:
            raise ShapeError(
                f"tets: expected node ids in [0, {V - 1}], got range [{tets.min()}, {tets.max()}]"
            )
        if np.any(np.sort(tets, axis=1)[:, 1:] == np.sort(tets, axis=1)[:, :-1]):
            raise ShapeError("tets: expected 4 distinct node ids per tet, got a repeated id")
        # the same tet twice counts its stiffness twice and removes its face from the surface
        # (two copies share it), so the surface was no longer closed, without a word
        _, first, counts = np.unique(np.sort(tets, axis=1), axis=0, return_index=True,
                                     return_counts=True)
        if np.any(counts > 1):
            dup = int(np.sort(first[counts > 1])[0])
            raise ShapeError(f"tets: expected each tet once, got {int((counts - 1).sum())} "
                             f"repeated (first: tet {dup}, nodes {tets[dup].tolist()})")
        used = np.zeros(V, dtype=bool)
        used[tets.ravel()] = True
        if not used.all():
            raise ShapeError(
                f"nodes: expected every node to belong to a tet, got {int((~used).sum())} unused "
                f"(first id {int(np.flatnonzero(~used)[0])}); use TetMesh.compact(nodes, tets)"
            )
        vol = _signed_volumes(nodes, tets)
        scale = float(np.ptp(nodes, axis=0).max()) ** 3
        tiny = 1e-12 * scale
        if np.any(vol < -tiny):
            bad = np.flatnonzero(vol < -tiny)
            raise ShapeError(
                f"tets: expected positive volumes, got {bad.size} inverted tets (first id "
                f"{int(bad[0])}); reorder them (TetMesh.orient) or use TetMesh.from_meshio"
            )
        if np.any(vol <= tiny):
            bad = np.flatnonzero(vol <= tiny)
            raise ShapeError(
                f"tets: expected non-degenerate tets, got {bad.size} with volume <= {tiny:.3g} "
                f"m^3 (first id {int(bad[0])})"
            )
        self.nodes: np.ndarray = nodes
        self.tets: np.ndarray = tets
        self.name = name
        self._surface: np.ndarray | None = None

        if fixed is None:
            fixed = self.default_fixed()
        fixed = np.unique(_as_array(fixed, np.int64, "fixed").reshape(-1))
        if fixed.size and (fixed.min() < 0 or fixed.max() >= V):
            raise ShapeError(f"fixed: expected node ids in [0, {V - 1}], got {fixed.min()}..")
        self.fixed: np.ndarray = fixed

        if grasp_points is None:
            grasp_points = self.default_grasp_points()
        grasp_points = _as_array(grasp_points, np.float64, "grasp_points")
        if grasp_points.ndim != 2 or grasp_points.shape[1] != 3:
            raise ShapeError(f"grasp_points: expected (G, 3), got {tuple(grasp_points.shape)}")
        if not np.all(np.isfinite(grasp_points)):
            raise ShapeError("grasp_points: expected finite values, got NaN or inf")
        self.grasp_points: np.ndarray = grasp_points

        if feature_curve is None:
            feature_curve = self.default_feature_curve()
        feature_curve = _as_array(feature_curve, np.int64, "feature_curve").reshape(-1)
        surf = self.surface_nodes()
        if feature_curve.size and not np.isin(feature_curve, surf).all():
            raise ShapeError("feature_curve: expected surface node ids, got interior nodes")
        self.feature_curve: np.ndarray = feature_curve

    # ------------------------------------------------------------------ construction / io
    @staticmethod
    def orient(nodes, tets) -> np.ndarray:
        """Return tets (T, 4) with the node order flipped where the volume is negative."""
        nodes = _as_array(nodes, np.float64, "nodes")
        tets = _as_array(tets, np.int64, "tets").copy()
        neg = _signed_volumes(nodes, tets) < 0
        tets[neg, 2], tets[neg, 3] = tets[neg, 3].copy(), tets[neg, 2].copy()
        return tets

    @staticmethod
    def compact(nodes, tets) -> tuple[np.ndarray, np.ndarray]:
        """Drop nodes no tet uses; return (nodes (V', 3), tets (T, 4)) renumbered."""
        nodes = _as_array(nodes, np.float64, "nodes")
        tets = _as_array(tets, np.int64, "tets")
        used = np.unique(tets.ravel())
        remap = -np.ones(nodes.shape[0], dtype=np.int64)
        remap[used] = np.arange(used.size)
        return nodes[used], remap[tets]

    @classmethod
    def load(cls, path) -> TetMesh:
        """Load the contract's ``.npz`` (nodes, tets, optional fixed, grasp_points, feature_curve)."""
        path = pathlib.Path(path)
        if not path.exists():
            raise FileNotFoundError(f"mesh file not found: {path}")
        try:
            data = np.load(path, allow_pickle=False)
        except (ValueError, OSError, zipfile.BadZipFile) as exc:  # not an .npz archive
            raise ShapeError(f"{path}: expected a mesh .npz (nodes, tets), got a file numpy "
                             f"cannot read as one ({type(exc).__name__})") from None
        if not isinstance(data, np.lib.npyio.NpzFile):  # a bare .npy array
            raise ShapeError(f"{path}: expected a mesh .npz (nodes, tets), got one array")
        with data:
            for key in ("nodes", "tets"):
                if key not in data:
                    raise ShapeError(f"{path.name}: expected key {key!r}, got {sorted(data)}")
            opt = {k: data[k] for k in ("fixed", "grasp_points", "feature_curve") if k in data}
            return cls(data["nodes"], data["tets"], name=path.stem, **opt)

    def save(self, path) -> None:
        """Write the contract's ``.npz`` (float64 nodes, int64 tets and the annotations)."""
        np.savez_compressed(
            path,
            nodes=self.nodes.astype(np.float64),
            tets=self.tets.astype(np.int64),
            fixed=self.fixed.astype(np.int64),
            grasp_points=self.grasp_points.astype(np.float64),
            feature_curve=self.feature_curve.astype(np.int64),
        )

    @classmethod
    def from_meshio(cls, path_or_mesh, *, scale: float = 1.0, **annotations) -> TetMesh:
        """Import a tetrahedral mesh (.msh, .vtk, .vtu, ... or a ``meshio.Mesh``).

        Nodes are multiplied by ``scale`` (e.g. 1e-3 for files in millimetres), unused nodes
        are dropped and tets reoriented to positive volume. ``annotations`` are passed on
        (fixed ids refer to the compacted numbering).
        """
        import meshio

        m = path_or_mesh if isinstance(path_or_mesh, meshio.Mesh) else meshio.read(path_or_mesh)
        blocks = [c.data for c in m.cells if c.type == "tetra"]
        if not blocks:
            raise ShapeError(
                f"mesh: expected 'tetra' cells, got {sorted({c.type for c in m.cells})}"
            )
        points = np.asarray(m.points, dtype=np.float64)
        if points.shape[1] == 2:
            raise ShapeError("mesh: expected 3D points, got 2D")
        nodes, tets = cls.compact(points[:, :3] * scale, np.concatenate(blocks))
        tets = cls.orient(nodes, tets)
        name = "" if isinstance(path_or_mesh, meshio.Mesh) else pathlib.Path(path_or_mesh).stem
        return cls(nodes, tets, name=name, **annotations)

    def to_meshio(self):
        """Return a ``meshio.Mesh`` (write it with ``.write("x.vtu")``)."""
        import meshio

        return meshio.Mesh(self.nodes, [("tetra", self.tets)])

    # ------------------------------------------------------------------ geometry
    @property
    def num_nodes(self) -> int:
        return int(self.nodes.shape[0])

    @property
    def num_tets(self) -> int:
        return int(self.tets.shape[0])

    def volumes(self) -> np.ndarray:
        """(T,) signed tet volumes [m^3] (all positive)."""
        return _signed_volumes(self.nodes, self.tets)

    def surface_faces(self) -> np.ndarray:
        """(F, 3) int64 boundary triangles, counter-clockwise seen from outside."""
        if self._surface is None:
            faces = self.tets[:, _TET_FACES].reshape(-1, 3)
            key = np.sort(faces, axis=1)
            _, inv, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
            self._surface = faces[counts[inv.reshape(-1)] == 1]
        return self._surface

    def surface_nodes(self) -> np.ndarray:
        """(S,) int64 sorted ids of the nodes on the boundary."""
        return np.unique(self.surface_faces())

    def vertex_normals(self) -> np.ndarray:
        """(V, 3) area-weighted outward unit normals (zero for interior nodes)."""
        f = self.surface_faces()
        x = self.nodes[f]
        n = np.cross(x[:, 1] - x[:, 0], x[:, 2] - x[:, 0])  # 2 * area * unit normal
        out = np.zeros_like(self.nodes)
        for k in range(3):
            np.add.at(out, f[:, k], n)
        norm = np.linalg.norm(out, axis=1, keepdims=True)
        return np.divide(out, norm, out=np.zeros_like(out), where=norm > 0)

    def distance_to_surface(self, points) -> np.ndarray:
        """(M,) distance [m] from points (M, 3) to the boundary surface."""
        points = _as_array(points, np.float64, "points").reshape(-1, 3)
        dist, _ = point_triangle_distance(points, self.nodes[self.surface_faces()])
        return dist.min(axis=1)

    def principal_axis(self) -> np.ndarray:
        """(3,) unit longest principal axis of the nodes, sign chosen so that its largest
        component is positive (for the liver models: +x)."""
        x = self.nodes - self.nodes.mean(axis=0)
        _, _, vt = np.linalg.svd(x, full_matrices=False)
        a = vt[0]
        return a if a[np.argmax(np.abs(a))] > 0 else -a

    def _axis_coordinate(self) -> tuple[np.ndarray, float, float]:
        t = self.nodes @ self.principal_axis()
        return t, float(t.min()), float(t.max())

    # ------------------------------------------------------------------ defaults
    def default_fixed(self, fraction: float = 0.15) -> np.ndarray:
        """(K,) nodes within the first ``fraction`` of the extent along the longest principal
        axis (the end with the smallest coordinate along :meth:`principal_axis`)."""
        t, lo, hi = self._axis_coordinate()
        return np.flatnonzero(t <= lo + fraction * (hi - lo)).astype(np.int64)

    def _upward_candidates(self, min_nz: float, margin: float) -> np.ndarray:
        t, lo, hi = self._axis_coordinate()
        n = self.vertex_normals()
        surf = self.surface_nodes()
        fixed = getattr(self, "fixed", None)
        cut = lo + (0.15 + margin) * (hi - lo)
        if fixed is not None and fixed.size:
            cut = max(cut, float(t[fixed].max()) + margin * (hi - lo))
        ok = (n[surf, 2] >= min_nz) & (t[surf] > cut)
        return surf[ok]

    def default_grasp_points(self, count: int = 3) -> np.ndarray:
        """(count, 3) surface node positions spread by farthest-point sampling.

        Candidates: surface nodes whose outward normal points up (n_z >= 0.7, the camera looks
        down from +z) beyond the fixed part (past 15 % + 10 % of the extent along the
        principal axis, and 10 % past the last fixed node). Sampling starts at the candidate
        farthest along the principal axis (from the fixed end).
        """
        cand = self._upward_candidates(0.7, 0.10)
        if cand.size < count:
            cand = self._upward_candidates(0.3, 0.05)
        if cand.size < count:
            raise ShapeError(
                f"grasp_points: expected >= {count} upward surface nodes for the default, "
                f"got {cand.size}; pass grasp_points explicitly"
            )
        x = self.nodes[cand]
        t = x @ self.principal_axis()
        chosen = [int(np.argmax(t))]
        d = np.linalg.norm(x - x[chosen[0]], axis=1)
        for _ in range(count - 1):
            chosen.append(int(np.argmax(d)))
            d = np.minimum(d, np.linalg.norm(x - x[chosen[-1]], axis=1))
        return x[chosen].copy()

    def default_feature_curve(self, bins: int = 12) -> np.ndarray:
        """(L,) ordered surface node ids along the top ridge.

        The extent along the principal axis is cut into ``bins`` slabs; in each the highest
        (max z) surface node is a waypoint; consecutive waypoints are joined by shortest paths
        over surface edges (Dijkstra on edge lengths), so the curve is a connected chain from
        the fixed end to the free end.
        """
        from scipy.sparse import coo_matrix
        from scipy.sparse.csgraph import dijkstra

        f = self.surface_faces()
        surf = self.surface_nodes()
        t, lo, hi = self._axis_coordinate()
        edges = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
        w = np.linalg.norm(self.nodes[edges[:, 0]] - self.nodes[edges[:, 1]], axis=1)
        V = self.num_nodes
        graph = coo_matrix((w, (edges[:, 0], edges[:, 1])), shape=(V, V)).tocsr()
        edge = np.linspace(lo, hi, bins + 1)
        way = []
        for k in range(bins):
            sel = surf[(t[surf] >= edge[k]) & (t[surf] <= edge[k + 1])]
            if sel.size:
                way.append(int(sel[np.argmax(self.nodes[sel, 2])]))
        chain = [way[0]]
        for a, b in zip(way[:-1], way[1:], strict=True):
            if a == b:
                continue
            _, pred = dijkstra(graph, directed=False, indices=a, return_predecessors=True)
            path = [b]
            while path[-1] != a:
                path.append(int(pred[path[-1]]))
            chain.extend(path[::-1][1:])
        # drop any revisits (keep the first occurrence) so the chain is simple
        _, first = np.unique(np.array(chain), return_index=True)
        return np.array(chain, dtype=np.int64)[np.sort(first)]

    def __repr__(self) -> str:
        ext = np.ptp(self.nodes, axis=0) * 100
        return (
            f"TetMesh({self.name!r}, V={self.num_nodes}, T={self.num_tets}, "
            f"extent={ext[0]:.1f} x {ext[1]:.1f} x {ext[2]:.1f} cm, fixed={self.fixed.size}, "
            f"grasp_points={self.grasp_points.shape[0]}, feature_curve={self.feature_curve.size})"
        )


def default_mesh_path(name: str = "liver") -> pathlib.Path:
    """Path of a bundled organ model: ``torch_dwtbem/data/<name>.npz`` (installed copy) first,
    then the repository's ``models/<name>.npz``.

    Args:
        name: "liver" (default), "kidney" or "pancreas".

    Raises:
        FileNotFoundError: neither location holds the file.
    """
    if not isinstance(name, str) or not name or pathlib.Path(name).name != name or "." in name:
        raise FileNotFoundError(f"model {name!r}: expected a bundled model name "
                                f"({', '.join(MODEL_NAMES)}) or a path to a .npz mesh")
    here = pathlib.Path(__file__).resolve().parent
    candidates = [here.parent / "data" / f"{name}.npz", here.parents[1] / "models" / f"{name}.npz"]
    for c in candidates:
        if c.exists():
            return c
    raise FileNotFoundError(
        f"model {name!r} not found in {', '.join(str(c.parent) for c in candidates)} "
        f"(bundled models: {', '.join(MODEL_NAMES)})"
    )
