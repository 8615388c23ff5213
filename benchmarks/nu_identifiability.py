"""Can the closed loop identify Poisson's ratio? The estimator's objective over nu, measured.

For each row (feedback, plant material, true nu; for surfaces also the slab model) this runs
DWT-BEM's closed loop on the liver (``run_benchmark``, the benchmark's settings, the first
``--iterations`` iterations, when the motions are largest) and evaluates the estimator's window with
``PoissonEstimator.profile``: the normalised data term
``sum_k ||dp_k - s A_k(nu) du_k||^2 / sum_k ||dp_k||^2`` on a grid of nu. Per scene it
reports

- ``residual``: the profile's minimum, the share of the gripper motion that no nu explains
  (the model's mismatch with the plant);
- ``spread``: the profile's maximum minus its minimum, the share that nu can change at all;
- ``excess at truth``: the profile at the plant's nu minus its minimum;
- ``best nu``: where the profile is lowest (what the estimator converges to).

nu is identified when the spread is large against the residual and the best nu is the
truth; where the spread is a fraction of the residual, any mismatch moves the minimum
anywhere on [0, 0.5). Writes ``<out>/nu_identifiability.{json,md,png}``.

    python benchmarks/nu_identifiability.py                  # 12 rows, 20 scenes: ~10 min
    python benchmarks/nu_identifiability.py --scenes 4 --rows contour_linear_30
"""

from __future__ import annotations

import argparse
import json
import pathlib

import numpy as np
import torch

from torch_dwtbem.bench import run_benchmark
from torch_dwtbem.plots import plot_nu_profiles

ROOT = pathlib.Path(__file__).resolve().parents[1]

# name -> (modality, material, true nu, DWT-BEM's ShapeServo options beyond the benchmark's)
FIXED = {"slab_underside": "fixed"}
FIXED_SHALLOW = {"slab_underside": "fixed", "gripper_depth": 0.25}
ROWS = {
    "contour_linear_30": ("contour", "linear", 0.30, {}),
    "contour_linear_45": ("contour", "linear", 0.45, {}),
    "surface_linear_30": ("surface", "linear", 0.30, {}),
    "surface_linear_45": ("surface", "linear", 0.45, {}),
    # the slab's unseen underside kept still instead of following the seen surface, and
    # with the gripper points a quarter of the thickness deep instead of half-way
    "surface_fixed_linear_30": ("surface", "linear", 0.30, FIXED),
    "surface_fixed_linear_45": ("surface", "linear", 0.45, FIXED),
    "surface_fixed_shallow_linear_30": ("surface", "linear", 0.30, FIXED_SHALLOW),
    "surface_fixed_shallow_linear_45": ("surface", "linear", 0.45, FIXED_SHALLOW),
    # plane stress (nu -> nu / (1 + nu)) instead of plane strain for the outline's 2D model
    "contour_stress_linear_30": ("contour", "linear", 0.30, {"plane": "stress"}),
    "contour_stress_linear_45": ("contour", "linear", 0.45, {"plane": "stress"}),
    "contour_nh_30": ("contour", "neo_hookean", 0.30, {}),
    "contour_nh_45": ("contour", "neo_hookean", 0.45, {}),
}


def profile_row(modality: str, material: str, nu: float, *, scenes: int, seed: int,
                iterations: int, points: int, mesh: str = "liver",
                servo_options: dict | None = None) -> dict:
    """Run the first ``iterations`` of the loop; the estimator window's profile per scene
    (``servo_options``: DWT-BEM's ShapeServo keywords beyond the benchmark's)."""
    run = run_benchmark(mesh=mesh, modality=modality, material=material, nu=nu, scenes=scenes,
                        seed=seed, max_iterations=iterations, servo_options=servo_options,
                        progress=False)
    estimator = run.controllers["dwt-bem"].estimator
    grid, objective, _ = estimator.profile(points)
    _, at_truth, _ = estimator.profile(torch.tensor([min(nu, estimator.bounds[1])]))
    lo, hi = objective.min(0).values, objective.max(0).values
    steps = sum((e[3] > 0).to(torch.int64) for e in estimator._entries)
    return {
        "modality": modality, "material": material, "truth": nu, "iterations": iterations,
        "servo_options": dict(servo_options or {}),
        "nu": grid.tolist(), "objective": objective.T.tolist(),
        "residual": lo.tolist(), "spread": (hi - lo).tolist(),
        "excess_at_truth": (at_truth[0] - lo).tolist(),
        "best_nu": grid[objective.argmin(0)].tolist(),
        "estimate": estimator.nu.tolist(), "steps": steps.tolist(),
        "estimate_objective": estimator.history[-1]["objective"].tolist(),
    }


def markdown(rows: dict, config: dict) -> str:
    mesh = "" if config.get("mesh", "liver") == "liver" else f" --mesh {config['mesh']}"
    lines = [
        f"`python benchmarks/nu_identifiability.py{mesh} --scenes {config['scenes']} "
        f"--seed {config['seed']} --iterations {config['iterations']}` "
        f"({config.get('mesh', 'liver')}, the benchmark's DWT-BEM settings, the estimator's window after "
        f"{config['iterations']} iterations; medians over the scenes)",
        "",
        "| row | model | true nu | residual | spread | spread / residual | excess at truth "
        "| best nu (median, range) | steps |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for name, r in rows.items():
        res, spr = np.asarray(r["residual"]), np.asarray(r["spread"])
        best = np.asarray(r["best_nu"])
        options = r.get("servo_options") or {}
        model = ", ".join(f"{k}={v}" for k, v in options.items()) or "benchmark's"
        lines.append(
            f"| {name} | {model} | {r['truth']:.2f} | {np.median(res):.3g} | {np.median(spr):.3g} "
            f"| {np.median(spr / res):.3g} | {np.median(r['excess_at_truth']):.3g} "
            f"| {np.median(best):.3f} [{best.min():.3f}, {best.max():.3f}] "
            f"| {np.median(r['steps']):.0f} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=20)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--iterations", type=int, default=8,
                        help="closed-loop iterations before the profile (the window is 8 steps)")
    parser.add_argument("--points", type=int, default=51, help="grid points on nu's bounds")
    parser.add_argument("--rows", default=",".join(ROWS), help="comma-separated row names")
    parser.add_argument("--mesh", default="liver", help="a model in models/ or a .npz path")
    parser.add_argument("--out", type=pathlib.Path, default=ROOT / "docs" / "results")
    args = parser.parse_args(argv)
    names = [n for n in args.rows.split(",") if n]
    unknown = [n for n in names if n not in ROWS]
    if unknown:
        parser.error(f"unknown rows {unknown}; expected some of {list(ROWS)}")
    torch.set_num_threads(1)
    rows = {}
    for name in names:
        modality, material, nu, options = ROWS[name]
        print(f"{name}: {modality}, {material} plant, nu = {nu} {options or ''}", flush=True)
        rows[name] = profile_row(modality, material, nu, scenes=args.scenes, seed=args.seed,
                                 iterations=args.iterations, points=args.points,
                                 mesh=args.mesh, servo_options=options)
    config = dict(mesh=args.mesh, scenes=args.scenes, seed=args.seed,
                  iterations=args.iterations, points=args.points)
    table = markdown(rows, config)
    print(table)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "nu_identifiability.json").write_text(
        json.dumps({"config": config, "rows": rows}, indent=1) + "\n")
    (args.out / "nu_identifiability.md").write_text(table)
    plot_nu_profiles(args.out / "nu_identifiability.png",
                     {n: dict(nu=r["nu"], objective=np.asarray(r["objective"]).T,
                              truth=r["truth"]) for n, r in rows.items()})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
