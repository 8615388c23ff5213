"""One full DWT-BEM control step for a contour, beside the plant step and the render.

    python benchmarks/bench_servo.py [--threads 1] [--batch-threads N] [--repeats 30]

Observation to command (Q fixed at J: no coarse-to-fine refinement during the timing):
the outline points (P, 2) in pixels -> ShapeSignal (N = 256) ->
alignment and correspondence -> Haar nodes at Q = J = 3 -> BEM A(nu) at three gripper
points -> command, float64 on the CPU. Measured for one scene (target: at most 2 ms median)
and a batch of B = 256 (target: at least 5,000 steps per second), with the fixed law
(``adapt_gain=False``, no estimator), with the default online gain + nu estimation, and with
the fixed law's boundary response corrected online (``model_update="broyden"``).
The B = 256 rows are timed again with ``--batch-threads`` torch threads (default: torch's own
thread count, one per core, as a batched evaluation on a CPU would run), beside the
``--threads`` ones.
In the same run: one linear plant step (B = 256), one Neo-Hookean step (one scene) and one
silhouette render + contour of the liver, so the ratios say where a loop spends its time.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
import torch

from torch_dwtbem import ShapeServo, ShapeSignal
from torch_dwtbem.sim import Scene, TetMesh, default_camera_for, default_mesh_path
from torch_dwtbem.sim.camera import observe_contour


def median_time(fn, repeats: int) -> float:
    for _ in range(3):  # warm-up: allocator, caches of topology-dependent index tensors
        fn()
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--batch-threads", type=int, default=torch.get_num_threads(),
                        help="threads for the second timing of the B = 256 rows (default: "
                             "torch's own thread count, one per core; <= --threads skips it)")
    parser.add_argument("--repeats", type=int, default=30)
    a = parser.parse_args()
    torch.set_num_threads(a.threads)

    mesh = TetMesh.load(default_mesh_path("liver"))
    camera = default_camera_for(mesh.nodes)
    faces = mesh.surface_faces()
    scene = Scene(mesh, "linear", batch_size=1)
    grip_px = torch.as_tensor(camera.project(scene.gripper_positions)[0])  # (1, 3, 2)
    rest = observe_contour(camera, mesh.nodes, faces, smooth=2).points
    moved = scene.move_grippers(torch.tensor([[[0.01, 0.0, 0.0], [0.0, 0.015, 0.0],
                                               [-0.01, 0.01, 0.0]]], dtype=torch.float64))
    tgt_pts = observe_contour(camera, moved[0].numpy(), faces, smooth=2).points
    target1 = ShapeSignal.contour(torch.as_tensor(tgt_pts)[None], 256)
    obs1 = torch.as_tensor(rest)[None]

    print(f"control step, contour N=256, J=3, G=3, float64, {a.threads} thread(s)")
    results = {}
    configs = (("fixed law", dict(adapt_gain=False, estimator=None)),
               ("online gain + nu", {}),
               ("fixed + broyden", dict(adapt_gain=False, estimator=None,
                                        model_update="broyden")))

    def time_step(kw: dict, B: int) -> float:
        servo = ShapeServo(levels=3, gain=2.0, max_step=60.0, coarse_to_fine=False, **kw)
        obs = obs1.expand(B, -1, -1).contiguous()
        tgt = ShapeSignal(target1.values.expand(B, -1, -1), target1.mask.expand(B, -1),
                          target1.completeness.expand(B), "contour")
        pts = grip_px.expand(B, -1, -1).contiguous()

        # a slightly different observation each call, as in a loop (prepared outside the
        # timing: shifting 256 x 2079 points is the camera's work, not the step's)
        frames = [obs + 0.01 * k for k in range(1, 5)]

        def step(servo=servo, frames=frames, tgt=tgt, pts=pts, calls=[0]):  # noqa: B006
            calls[0] += 1
            cur = ShapeSignal.contour(frames[calls[0] % len(frames)], 256)
            servo(cur, tgt, pts)

        return median_time(step, a.repeats if B == 1 else max(3, a.repeats // 5))

    for label, kw in configs:
        for B in (1, 256):
            t = results[(label, B)] = time_step(kw, B)
            print(f"  {label:17s} B={B:4d}: {1e3 * t:8.2f} ms per call, {B / t:9.0f} steps/s")
    if a.batch_threads > a.threads:
        torch.set_num_threads(a.batch_threads)
        for label, kw in configs[:2]:
            t = results[(label, 256, "batch")] = time_step(kw, 256)
            print(f"  {label:17s} B= 256: {1e3 * t:8.2f} ms per call, {256 / t:9.0f} steps/s "
                  f"({torch.get_num_threads()} threads)")
        torch.set_num_threads(a.threads)

    lin = Scene(mesh, "linear", batch_size=256)
    d = torch.full((256, 3, 3), 1e-3, dtype=torch.float64)
    t_lin = median_time(lambda: lin.move_grippers(d), a.repeats)
    nh = Scene(mesh, "neo_hookean", batch_size=1)
    t_nh = median_time(lambda: nh.move_grippers(torch.full((1, 3, 3), 1e-3, dtype=torch.float64)),
                       max(3, a.repeats // 10))
    t_render = median_time(lambda: observe_contour(camera, mesh.nodes, faces, smooth=2), a.repeats)
    single = results[("fixed law", 1)]
    print("same run:")
    print(f"  linear plant step, B=256:        {1e3 * t_lin:8.2f} ms")
    print(f"  Neo-Hookean plant step, 1 scene: {1e3 * t_nh:8.2f} ms "
          f"({t_nh / single:.0f}x the control step)")
    print(f"  silhouette render + contour:     {1e3 * t_render:8.2f} ms "
          f"({t_render / single:.2f}x the control step)")
    print("targets: single scene <= 2 ms median ->",
          "met" if single <= 2e-3 else f"NOT met ({1e3 * single:.2f} ms)")
    rate = 256 / results[("fixed law", 256)]
    print(f"         B=256 >= 5,000 steps/s      -> {a.threads} thread(s):",
          "met" if rate >= 5000 else f"NOT met ({rate:.0f} steps/s)")
    if ("fixed law", 256, "batch") in results:
        rate = 256 / results[("fixed law", 256, "batch")]
        print(f"                                        {a.batch_threads} threads:",
              f"met ({rate:.0f} steps/s)" if rate >= 5000 else f"NOT met ({rate:.0f} steps/s)")
    np.set_printoptions(precision=3)


if __name__ == "__main__":
    main()
