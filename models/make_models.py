"""Generate the bundled organ-like tetrahedral meshes (offline; needs gmsh).

    python models/make_models.py            # writes models/*.npz and torch_dwtbem/data/*.npz

Each organ is a union of ellipsoids (gmsh OCC boolean fuse, optionally a cut), tetrahedralised
with a uniform target size, in metres, world z up (the camera looks down from +z). Fixed nodes,
grasp points and the feature curve are the library's documented defaults
(``TetMesh.default_*``), stored explicitly in the files. The library itself never imports gmsh.
"""

from __future__ import annotations

import pathlib
import sys

import gmsh
import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from torch_dwtbem.sim.mesh import TetMesh  # noqa: E402

# name: (ellipsoids [(centre xyz, semi-axes abc)], cut ellipsoids, mesh size [m])
ORGANS = {
    # two lobes: a large right lobe and a flatter left lobe, ~28 x 16 x 14 cm
    "liver": (
        [((-0.040, 0.000, 0.000), (0.100, 0.080, 0.070)),
         ((0.075, 0.010, 0.012), (0.065, 0.055, 0.040))],
        [],
        0.0180,
    ),
    # bean: an ellipsoid with a hilum notch cut from its medial side, ~11 x 6 x 5 cm
    "kidney": (
        [((0.0, 0.0, 0.0), (0.055, 0.030, 0.025))],
        [((0.0, -0.036, 0.0), (0.022, 0.016, 0.030))],
        0.0100,
    ),
    # elongated head / body / tail, ~21 x 6 x 4 cm
    "pancreas": (
        [((-0.065, 0.000, 0.000), (0.040, 0.030, 0.020)),
         ((0.005, 0.008, 0.002), (0.060, 0.020, 0.017)),
         ((0.080, 0.018, 0.004), (0.045, 0.015, 0.013))],
        [],
        0.0090,
    ),
}


def _ellipsoid(occ, centre, axes):
    tag = occ.addSphere(0.0, 0.0, 0.0, 1.0)
    occ.dilate([(3, tag)], 0.0, 0.0, 0.0, *axes)
    occ.translate([(3, tag)], *centre)
    return tag


def make(name: str) -> TetMesh:
    parts, cuts, size = ORGANS[name]
    gmsh.initialize()
    try:
        gmsh.option.setNumber("General.Terminal", 0)
        gmsh.option.setNumber("General.NumThreads", 1)
        gmsh.option.setNumber("Mesh.RandomSeed", 1)
        gmsh.model.add(name)
        occ = gmsh.model.occ
        tags = [_ellipsoid(occ, c, a) for c, a in parts]
        vol = [(3, tags[0])]
        if len(tags) > 1:
            vol, _ = occ.fuse(vol, [(3, t) for t in tags[1:]])
        if cuts:
            cut_tags = [_ellipsoid(occ, c, a) for c, a in cuts]
            vol, _ = occ.cut(vol, [(3, t) for t in cut_tags])
        occ.synchronize()
        gmsh.option.setNumber("Mesh.MeshSizeMin", size)
        gmsh.option.setNumber("Mesh.MeshSizeMax", size)
        gmsh.option.setNumber("Mesh.MeshSizeFromCurvature", 0)
        gmsh.option.setNumber("Mesh.Optimize", 1)
        gmsh.model.mesh.generate(3)
        node_tags, coords, _ = gmsh.model.mesh.getNodes()
        types, _, elem_nodes = gmsh.model.mesh.getElements(3)
        tets = np.concatenate([en for t, en in zip(types, elem_nodes, strict=True) if t == 4])
    finally:
        gmsh.finalize()
    coords = coords.reshape(-1, 3)
    index = np.zeros(int(node_tags.max()) + 1, dtype=np.int64)
    index[node_tags.astype(np.int64)] = np.arange(node_tags.size)
    tets = index[tets.astype(np.int64).reshape(-1, 4)]
    nodes, tets = TetMesh.compact(coords, tets)
    nodes = nodes - 0.5 * (nodes.min(axis=0) + nodes.max(axis=0))  # centre the bounding box
    tets = TetMesh.orient(nodes, tets)
    return TetMesh(nodes, tets, name=name)


def main() -> None:
    for name in ORGANS:
        mesh = make(name)
        for folder in (ROOT / "models", ROOT / "torch_dwtbem" / "data"):
            folder.mkdir(exist_ok=True)
            mesh.save(folder / f"{name}.npz")
        print(mesh)


if __name__ == "__main__":
    main()
