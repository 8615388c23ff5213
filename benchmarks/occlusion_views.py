"""What the occluded contour rows show the servo: amodal against modal, at rest, per scene.

For each of the benchmark's scenes (liver, ``--occlusion`` of the outline under one band,
the same instruments as ``dwtbem bench --occlusion 0.4 --seed 0``: they depend on the seed
and the scene index only) this draws the rest outline's seen part, the part under the
band (which the amodal view keeps at its true positions), the chord that closes the gap in
the modal view (``--occlusion-mode modal``) and the three gripper points. Each panel's title
gives the hidden fraction and, where the stored rows are found in ``docs/results/``, the
scene's final error in the amodal row and in the modal row with ``hidden_length="target"``.
Where the band hides a whole lobe, the modal view holds nothing that locates it.
Writes ``<out>/occlusion_views.png``; no plant solve (a few seconds).

    python benchmarks/occlusion_views.py [--scenes 20] [--occlusion 0.4] [--out docs/results]
"""

from __future__ import annotations

import argparse
import json
import pathlib

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.path import Path  # noqa: E402

from torch_dwtbem.sim import Scene, TetMesh, default_mesh_path  # noqa: E402
from torch_dwtbem.sim.feedback import Feedback, _chord_fill  # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parents[1]
ROWS = {"amodal": "contour_occ40", "modal, target length": "contour_occ40_modal_target_length"}


def stored_errors(out: pathlib.Path) -> dict[str, dict[int, float]]:
    """Row label -> scene -> DWT-BEM's final error [px], for the rows found under ``out``."""
    found = {}
    for label, name in ROWS.items():
        path = out / f"{name}.json"
        if path.exists():
            episodes = json.loads(path.read_text())["episodes"]
            found[label] = {e["scene"]: e["final_error"] for e in episodes
                            if e["method"] == "dwt-bem"}
    return found


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", type=int, default=20)
    ap.add_argument("--occlusion", type=float, default=0.4)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=pathlib.Path, default=ROOT / "docs" / "results")
    a = ap.parse_args(argv)

    tet = TetMesh.load(default_mesh_path("liver"))
    scene = Scene(tet, "linear", batch_size=a.scenes)  # at rest: no solve
    feedback = Feedback(tet, "contour", a.scenes, occlusion=a.occlusion, seed=a.seed)
    feedback.place_occluders(scene.nodes)
    grips = feedback.gripper_points(scene.gripper_positions).numpy()  # (B, 3, 2) px
    v = scene.nodes.numpy()
    errors = stored_errors(a.out)

    cols = 5
    rows = -(-a.scenes // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3.2 * cols, 2.6 * rows), squeeze=False)
    for b, ax in enumerate(axes.flat):
        ax.set_axis_off()
        if b >= a.scenes:
            continue
        obs = feedback.sensors[b].contour(v[b], feedback.faces, smooth=feedback.contour_smooth)
        pts, vis = np.asarray(obs.points), np.asarray(obs.visible)
        modal = _chord_fill(pts, vis)
        hidden = np.where(vis[:, None], np.nan, pts)  # (NaN breaks the line at seen points)
        seen = np.where(vis[:, None], pts, np.nan)
        chord = np.where(vis[:, None], np.nan, modal)
        ax.plot(*seen.T, "k-", lw=1.2)
        ax.plot(*hidden.T, color="tab:orange", ls="--", lw=1.0)
        ax.plot(*chord.T, color="tab:blue", lw=1.2)
        ax.plot(*grips[b].T, "r+", ms=7)
        ax.set_aspect("equal")
        ax.invert_yaxis()
        # (a gripper under the band outside the chord-closed outline: the BEM, which needs it
        # inside, evaluates it at a point moved inside)
        outside = int((~Path(modal).contains_points(grips[b])).sum())
        print(f"scene {b}: {100 * (1 - vis.mean()):.1f} % hidden, {outside} of "
              f"{len(grips[b])} grippers outside the modal (chord-closed) outline")
        title = f"scene {b}: {100 * (1 - vis.mean()):.0f} % hidden"
        if errors:
            title += "\n" + ", ".join(f"{k} {errors[k][b]:.1f} px" for k in errors if b in errors[k])
        ax.set_title(title, fontsize=8)
    handles = [plt.Line2D([], [], color="k", lw=1.2), plt.Line2D([], [], color="tab:orange", ls="--"),
               plt.Line2D([], [], color="tab:blue", lw=1.2),
               plt.Line2D([], [], color="r", marker="+", ls="")]
    fig.legend(handles, ["seen", "hidden (amodal keeps it)", "modal view: chord", "grippers"],
               loc="lower center", ncol=4, fontsize=9)
    fig.suptitle(f"liver at rest, {100 * a.occlusion:.0f} % of the outline under the band "
                 f"(seed {a.seed}); titles: final error of DWT-BEM per row", fontsize=10)
    fig.tight_layout(rect=(0, 0.04, 1, 0.97))
    a.out.mkdir(parents=True, exist_ok=True)
    path = a.out / "occlusion_views.png"
    fig.savefig(path, dpi=80)
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
