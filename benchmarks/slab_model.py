"""Which slab under a seen surface serves the closed loop best? The surface rows, per model.

Surface feedback sees only the top of the organ; the servo's BEM body is a slab under it
(``ShapeServo`` ``slab_underside``, ``gripper_depth``; method.md section 7). This runs the
benchmark's surface rows (complete, and 30 % of the grid hidden; liver, Neo-Hookean plant,
nu = 0.4, the benchmark's DWT-BEM settings otherwise) for each slab model and seed, on the
same scenes and targets, and tabulates success, final error, iterations and the nu estimate.
A model chosen on one seed's scenes is checked on another's. Writes
``<out>/slab_model.{json,md}``.

    python benchmarks/slab_model.py --jobs 2                     # 3 models x 2 rows x 2 seeds
    python benchmarks/slab_model.py --scenes 4 --seeds 0 --rows surface --models follow
"""

from __future__ import annotations

import argparse
import concurrent.futures as futures
import json
import multiprocessing
import pathlib

ROOT = pathlib.Path(__file__).resolve().parents[1]

# name -> ShapeServo options (follow: the benchmark's own model)
MODELS = {
    "follow": {},
    "fixed": {"slab_underside": "fixed"},
    "fixed_shallow": {"slab_underside": "fixed", "gripper_depth": 0.25},
}
ROWS = {"surface": 0.0, "surface_occ30": 0.3}  # name -> occlusion


def run_one(row: str, seed: int, model: str, scenes: int) -> dict:
    """One benchmark run: the DWT-BEM summary of ``row`` with slab ``model``."""
    import torch

    from torch_dwtbem.bench import run_benchmark

    torch.set_num_threads(1)
    run = run_benchmark(modality="surface", occlusion=ROWS[row], scenes=scenes, seed=seed,
                        servo_options=MODELS[model] or None, progress=False)
    s = run.record["summary"]["dwt-bem"]
    return dict(row=row, seed=seed, model=model, scenes=scenes,
                success_rate=s["success_rate"], final_error_mean=s["final_error_mean"],
                final_error_std=s["final_error_std"], iterations_mean=s["iterations_mean"],
                nu_estimate_mean=s["nu_estimate_mean"],
                final_errors=[e["final_error"] for e in run.record["episodes"]])


def markdown(results: list[dict], config: dict) -> str:
    lines = [
        f"`python benchmarks/slab_model.py --scenes {config['scenes']} --seeds "
        f"{','.join(map(str, config['seeds']))}` (liver, Neo-Hookean plant, nu = 0.4; errors "
        "in mm, success at 1 mm complete and 1.5 mm with 30 % hidden)",
        "",
        "| row | seed | slab model | success | final error [mm] | iterations | nu estimate |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in results:
        opts = MODELS[r["model"]]
        model = r["model"] + (" (" + ", ".join(f"{k}={v}" for k, v in opts.items()) + ")"
                              if opts else " (the benchmark's)")
        lines.append(f"| {r['row']} | {r['seed']} | {model} | {100 * r['success_rate']:.0f} % "
                     f"| {r['final_error_mean']:.3g} ± {r['final_error_std']:.2g} "
                     f"| {r['iterations_mean']:.1f} | {r['nu_estimate_mean']:.3g} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=20)
    parser.add_argument("--seeds", default="0,1", help="comma-separated seeds")
    parser.add_argument("--models", default=",".join(MODELS), help="comma-separated slab models")
    parser.add_argument("--rows", default=",".join(ROWS), help="comma-separated rows")
    parser.add_argument("--jobs", type=int, default=1, help="runs at a time (processes)")
    parser.add_argument("--out", type=pathlib.Path, default=ROOT / "docs" / "results")
    args = parser.parse_args(argv)
    try:
        seeds = [int(s) for s in args.seeds.split(",") if s]
    except ValueError:
        parser.error(f"--seeds: expected comma-separated integers, got {args.seeds!r}")
    models = [m for m in args.models.split(",") if m]
    rows = [r for r in args.rows.split(",") if r]
    for given, known, what in ((models, MODELS, "models"), (rows, ROWS, "rows")):
        unknown = [g for g in given if g not in known]
        if unknown:
            parser.error(f"unknown {what} {unknown}; expected some of {list(known)}")
    if args.scenes < 1 or args.jobs < 1 or not seeds:
        parser.error("--scenes and --jobs: expected >= 1; --seeds: at least one")
    todo = [(r, s, m) for r in rows for s in seeds for m in models]
    results = []
    if args.jobs == 1:
        for r, s, m in todo:
            print(f"{r}, seed {s}, slab {m}", flush=True)
            results.append(run_one(r, s, m, args.scenes))
    else:  # (spawn: fresh interpreters, each with its own single-threaded torch)
        ctx = multiprocessing.get_context("spawn")
        with futures.ProcessPoolExecutor(args.jobs, mp_context=ctx) as pool:
            jobs = [pool.submit(run_one, r, s, m, args.scenes) for r, s, m in todo]
            for (r, s, m), job in zip(todo, jobs, strict=True):
                results.append(job.result())
                print(f"{r}, seed {s}, slab {m}: done", flush=True)
    config = dict(scenes=args.scenes, seeds=seeds, models=models, rows=rows)
    table = markdown(results, config)
    print(table)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "slab_model.json").write_text(
        json.dumps({"config": config, "models": MODELS, "results": results}, indent=1) + "\n")
    (args.out / "slab_model.md").write_text(table)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
