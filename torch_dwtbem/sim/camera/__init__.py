"""Virtual pinhole camera for the simulated plant: silhouettes, contours, feature curves,
depth maps, organised point clouds and tracked features, with occluders and noise.

Rendering is numpy + OpenCV on the CPU, one scene at a time (loop over a batch): project
the surface triangles with a pinhole model and fill them **one triangle at a time**
(``cv2.fillConvexPoly``; a single ``fillPoly`` call with many triangles cancels overlaps
and leaves holes). The depth map comes from a per-pixel triangle-id buffer filled by the
painter's algorithm (far to near) and the exact ray-plane depth of the visible triangle at
each pixel centre, so a plane is reproduced to rounding (``simulation.md``).

Conventions:

- Camera frame as in OpenCV: x right, y down, z forward (depth = z > 0).
- Pixel coordinates (x, y) with integer values at pixel *centres* (OpenCV's convention):
  pixel ``[row, col]`` of an image has centre ``(col, row)``.
- World units are metres; inputs may be numpy arrays or torch tensors; renderers return
  numpy arrays (float64 coordinates), :meth:`PinholeCamera.project` and
  :meth:`PinholeCamera.unproject` return the input's type (torch stays differentiable).
- Occluders (instrument shafts, tool heads) are always *in front of* the tissue: they hide
  every tissue pixel they cover, in the silhouette, the depth map and every point observation.
- Observations are *amodal*: values are given for every requested point, with a ``visible``
  mask (True = observed). Values at hidden entries are simulator ground truth and must not be
  used as data (``ShapeSignal`` fills them in); pass ``hidden="nan"`` to blank them instead.

Camera placement used by the method's prototype (the design notes, not shipped): 0.5 m above the
tissue, f = 1322 px, so 1 px ~ 0.33 mm at gripper depth; see :func:`default_camera_for`.

Modules: :mod:`.pinhole` (``PinholeCamera``, ``default_camera_for``), :mod:`.occluders`,
:mod:`.render` (silhouettes, depth maps, point clouds), :mod:`.observe` (contours, curves,
features, surfaces), :mod:`.sensor` (``CameraSensor``); :mod:`._common` holds their shared
types and input helpers.
"""

from .observe import (
    ContourObservation,
    CurveObservation,
    FeatureObservation,
    SurfaceObservation,
    observe_contour,
    observe_curve,
    observe_features,
    observe_points,
    observe_surface,
)
from .occluders import (
    Occluder,
    draw_occluders,
    occluder_hiding_outline,
    occluder_hiding_points,
    shaft,
    tool_head,
)
from .pinhole import PinholeCamera, default_camera_for
from .render import (
    DepthRender,
    PointCloud,
    Silhouette,
    point_cloud,
    render_depth,
    render_silhouette,
)
from .sensor import CameraSensor

__all__ = [
    "PinholeCamera",
    "default_camera_for",
    "Occluder",
    "shaft",
    "tool_head",
    "occluder_hiding_outline",
    "occluder_hiding_points",
    "draw_occluders",
    "Silhouette",
    "DepthRender",
    "PointCloud",
    "ContourObservation",
    "CurveObservation",
    "SurfaceObservation",
    "FeatureObservation",
    "render_silhouette",
    "render_depth",
    "point_cloud",
    "observe_contour",
    "observe_curve",
    "observe_surface",
    "observe_features",
    "observe_points",
    "CameraSensor",
]
