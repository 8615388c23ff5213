"""Simulated tissue and camera: tetrahedral meshes, a batched quasi-static FEM plant, rendering.

Names are imported lazily (PEP 562) so that ``import torch_dwtbem.sim`` stays light.
"""

from __future__ import annotations

import importlib

# public name -> submodule of torch_dwtbem.sim that defines it
_EXPORTS = {
    # plant (mesh.py, materials.py, plant.py)
    "TetMesh": "mesh",
    "default_mesh_path": "mesh",
    "Scene": "plant",
    "EquilibriumError": "plant",
    # ---- camera exports (owner: camera engineer) go below this line, e.g.
    # "PinholeCamera": "camera",
    "PinholeCamera": "camera",
    "default_camera_for": "camera",
    "Occluder": "camera",
    "shaft": "camera",
    "tool_head": "camera",
    "occluder_hiding_outline": "camera",
    "occluder_hiding_points": "camera",
    "draw_occluders": "camera",
    "Silhouette": "camera",
    "DepthRender": "camera",
    "PointCloud": "camera",
    "ContourObservation": "camera",
    "CurveObservation": "camera",
    "SurfaceObservation": "camera",
    "FeatureObservation": "camera",
    "render_silhouette": "camera",
    "render_depth": "camera",
    "point_cloud": "camera",
    "observe_contour": "camera",
    "observe_curve": "camera",
    "observe_surface": "camera",
    "observe_features": "camera",
    "observe_points": "camera",
    "CameraSensor": "camera",
    # ---- end of camera exports
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name in _EXPORTS:
        value = getattr(importlib.import_module(f".{_EXPORTS[name]}", __name__), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'torch_dwtbem.sim' has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(__all__))
