"""Camera rendering timings at 1280 x 720 on the liver model (or an ellipsoid if absent).

Prints per-frame medians and ratios against a reference measured in the same run: one
``cv2.fillPoly`` call over all projected triangles (the fastest possible OpenCV fill; wrong for
meshes, it cancels overlaps, but a machine-independent yardstick). Design targets
(simulation.md): silhouette + contour ~3 ms, depth + triangle-id buffer ~18 ms.

    python benchmarks/bench_camera.py [--repeat 30]
"""

from __future__ import annotations

import argparse
import pathlib
import time

import cv2
import numpy as np

from torch_dwtbem.sim.camera import (
    default_camera_for,
    observe_contour,
    observe_features,
    observe_surface,
    render_depth,
    render_silhouette,
)

REPO = pathlib.Path(__file__).resolve().parents[1]


def ellipsoid(n_theta: int = 24, n_phi: int = 48, axes=(0.14, 0.08, 0.07)):
    """UV ellipsoid surface, outward faces (fallback when models/liver.npz is missing)."""
    th = np.linspace(0, np.pi, n_theta + 1)[1:-1]
    ph = np.linspace(0, 2 * np.pi, n_phi, endpoint=False)
    T, P = np.meshgrid(th, ph, indexing="ij")
    ring = np.stack([np.sin(T) * np.cos(P), np.sin(T) * np.sin(P), np.cos(T)], -1).reshape(-1, 3)
    nodes = np.concatenate([[[0, 0, 1.0]], ring, [[0, 0, -1.0]]]) * axes
    faces = []
    idx = lambda i, j: 1 + i * n_phi + (j % n_phi)  # noqa: E731
    for j in range(n_phi):
        faces.append((0, idx(0, j), idx(0, j + 1)))
        faces.append((len(nodes) - 1, idx(n_theta - 2, j + 1), idx(n_theta - 2, j)))
    for i in range(n_theta - 2):
        for j in range(n_phi):
            a, b, c, d = idx(i, j), idx(i, j + 1), idx(i + 1, j), idx(i + 1, j + 1)
            faces += [(a, c, d), (a, d, b)]
    return nodes + [0, 0, axes[2]], np.array(faces, dtype=np.int64)


def load_mesh():
    path = REPO / "models" / "liver.npz"
    if path.exists():
        try:
            from torch_dwtbem.sim.mesh import TetMesh

            mesh = TetMesh.load(path)
            return "liver.npz", np.asarray(mesh.nodes), np.asarray(mesh.surface_faces())
        except ImportError:
            pass
    return "ellipsoid", *ellipsoid()


def median_ms(fn, repeat: int) -> float:
    fn()  # warm-up
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return 1e3 * float(np.median(times))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=30)
    args = ap.parse_args()
    name, nodes, faces = load_mesh()
    cam = default_camera_for(nodes)
    print(f"mesh {name}: {len(nodes)} nodes, {len(faces)} surface triangles; {cam}")

    def reference():
        px, _ = cam.project(nodes)
        img = np.zeros((cam.height, cam.width), np.uint8)
        cv2.fillPoly(img, list(np.round(px[faces] * 256).astype(np.int32)), 255, cv2.LINE_8, 8)

    ids = np.linspace(0, len(nodes) - 1, 8).astype(np.int64)
    rows = [
        ("reference: one fillPoly of all triangles", reference, None),
        ("silhouette (one triangle at a time)", lambda: render_silhouette(cam, nodes, faces),
         None),
        ("silhouette + contour", lambda: observe_contour(cam, nodes, faces), 3.0),
        ("silhouette + contour, back faces culled",
         lambda: observe_contour(cam, nodes, faces, cull="back"), 3.0),
        ("depth + triangle-id buffer", lambda: render_depth(cam, nodes, faces), 18.0),
        ("depth + triangle-id buffer, back faces culled",
         lambda: render_depth(cam, nodes, faces, cull="back"), 18.0),
        ("surface 32 x 32 grid (incl. depth render)",
         lambda: observe_surface(cam, nodes, faces, cull="back"), None),
        ("8 tracked features (incl. depth render)",
         lambda: observe_features(cam, nodes, faces, ids, pixel_noise=0.5, cull="back",
                                  generator=0), None),
    ]
    ref = None
    print(f"{'what':48s} {'ms/frame':>9s} {'x ref':>7s} {'target ms':>10s}")
    for label, fn, target in rows:
        ms = median_ms(fn, args.repeat)
        ref = ms if ref is None else ref
        tgt = f"{target:.0f}" if target else "-"
        print(f"{label:48s} {ms:9.2f} {ms / ref:7.1f} {tgt:>10s}")
    print("(2-core shared machine: indicative timings only)")


if __name__ == "__main__":
    main()
