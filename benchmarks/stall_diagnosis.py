"""Why did a contour scene stall? The plant's own sensitivity at the stalled configuration.

Runs one scene of the benchmark's contour rows alone (its target drawn exactly as in the
20-scene batch of ``dwtbem bench``; DWT-BEM with the benchmark's settings, optionally with
``--servo-option`` keywords), then at the configuration where the episode ended measures the
plant's true sensitivity ``S`` of the ground-truth outline (256 samples at their best cyclic
sub-sample shift to the target, the benchmark's error) to each gripper DOF by finite
differences of the plant (in-plane translations of the three grippers, 1 mm, and their turns
about the viewing axis, 0.01 rad), and reports

- the linearised best residual ``min_x ||e - S x||`` (RMS px) over the 6 translations and
  over all 9 DOFs: what any controller could reach from there with one small step;
- the error the plant actually reaches after the least-squares translation step scaled by
  0.25, 0.5 and 1.

A residual close to the error means a (near) local minimum of the image error over the
grippers' configuration: no local controller can leave it. A residual well below the error
means the controller's direction was the limit (its model under-predicts that mode).

    python benchmarks/stall_diagnosis.py --scene 15                  # methods_contour's
    python benchmarks/stall_diagnosis.py --scene 13 --rotation 30    # methods_contour_rot30's
"""

from __future__ import annotations

import argparse
import copy

import torch

from torch_dwtbem.alignment import cyclic_correspondence, fourier_shift
from torch_dwtbem.bench import make_controller
from torch_dwtbem.cli import _servo_option
from torch_dwtbem.sim import Scene, TetMesh, default_mesh_path
from torch_dwtbem.sim.scenarios import Feedback, make_targets, reach_targets, run_episodes


def rms(v: torch.Tensor) -> float:
    """RMS point distance of a flattened (2 * n,) x-then-y sample vector."""
    return float((v.reshape(2, -1) ** 2).sum(0).mean().sqrt())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", type=int, required=True, help="scene index in the batch")
    ap.add_argument("--scenes", type=int, default=20, help="the batch the targets are drawn for")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--rotation", type=float, default=0.0)
    ap.add_argument("--min-rotation", type=float, default=0.0)
    ap.add_argument("--no-estimate-nu", action="store_true", help="the fixed law")
    ap.add_argument("--servo-option", type=_servo_option, action="append", default=[],
                    dest="servo_options", metavar="KEY=VALUE")
    ap.add_argument("--max-iters", type=int, default=60)
    a = ap.parse_args()
    torch.set_num_threads(1)

    tet = TetMesh.load(default_mesh_path("liver"))
    batch = Scene(tet, "neo_hookean", nu=0.4, batch_size=a.scenes)
    delta, rotation = make_targets(batch, seed=a.seed, rotation_deg=a.rotation,
                                   min_rotation_deg=a.min_rotation)
    b = slice(a.scene, a.scene + 1)
    scene = Scene(tet, "neo_hookean", nu=0.4, batch_size=1)
    targets = reach_targets(scene, delta[b], rotation[b])
    feedback = Feedback(tet, "contour", 1, occlusion=0.0, seed=a.seed)
    ctl = make_controller("dwt-bem", modality="contour", scene=scene, feedback=feedback,
                          target_nodes=targets.nodes, estimate_nu=not a.no_estimate_nu,
                          servo_options=dict(a.servo_options) or None)
    log = run_episodes(ctl, scene, feedback, targets, max_iterations=a.max_iters)
    tips = torch.stack(log.tips)[:, 0]
    miss = ((tips[-1] - tips[0] - targets.delta[0]) * 1e3).norm(dim=-1)
    print(f"scene {a.scene}: {log.status[0]} after {int(log.iterations[0])} iterations "
          f"({log.reason[0] or 'no reason'}), error {float(log.error[-1, 0]):.3f} px; grippers "
          f"{', '.join(f'{float(m):.1f}' for m in miss)} mm from their goals")

    target_signal = feedback.observe(targets.nodes, truth=True)
    target = target_signal.values

    def outline(nodes: torch.Tensor) -> torch.Tensor:
        """(512,) the ground-truth samples at their best sub-sample shift to the target."""
        cur = feedback.observe(nodes, truth=True).values.to(target)
        shift, _ = cyclic_correspondence(cur, target, centre=False)
        return fourier_shift(cur, shift)[0].flatten()

    saved = {k: copy.deepcopy(v) for k, v in vars(scene).items()}

    def restore() -> None:
        for k, v in saved.items():
            setattr(scene, k, copy.deepcopy(v))

    base = outline(scene.nodes)
    e = target[0].flatten() - base
    zero = torch.zeros(1, 3, 3, dtype=torch.float64)
    h, turn = 1e-3, 1e-2
    cols = []
    for g in range(3):
        for ax in range(2):
            d = zero.clone()
            d[0, g, ax] = h
            restore()
            scene.move_grippers(d)
            cols.append((outline(scene.nodes) - base) / h)
    for g in range(3):
        r = zero.clone()
        r[0, g, 2] = turn
        restore()
        scene.move_grippers(zero, r)
        cols.append((outline(scene.nodes) - base) / turn)
    restore()
    S = torch.stack(cols, 1)  # (512, 9): px per m (translations), px per rad (turns)
    x6 = torch.linalg.lstsq(S[:, :6], e[:, None]).solution[:, 0]
    x9 = torch.linalg.lstsq(S, e[:, None]).solution[:, 0]
    sv = torch.linalg.svdvals(S[:, :6]) * 1e-3
    print(f"plant sensitivity, singular values [px per mm]: {', '.join(f'{v:.1f}' for v in sv)}")
    print(f"error {rms(e):.3f} px; linearised best residual: {rms(e - S[:, :6] @ x6):.3f} px "
          f"(translations), {rms(e - S @ x9):.3f} px (translations and turns)")
    print("least-squares translations [mm]: "
          + "; ".join(f"({1e3 * float(x6[2 * g]):.2f}, {1e3 * float(x6[2 * g + 1]):.2f})"
                      for g in range(3)))
    for alpha in (0.25, 0.5, 1.0):
        restore()
        d = zero.clone()
        d[0, :, :2] = alpha * x6.reshape(3, 2)
        scene.move_grippers(d)
        err = float(feedback.truth_error(scene.nodes, target_signal, targets.nodes)[0])
        print(f"  plant after {alpha:.2f} x that step: {err:.3f} px")


if __name__ == "__main__":
    main()
