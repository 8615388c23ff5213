"""Regenerate the results in docs/results.md: every table row is one `dwtbem bench` run.

    python benchmarks/results.py                 # all rows: hours (the 19 records that
                                                 # store config.wall_seconds took 2.5 h)
    python benchmarks/results.py --only contour  # rows whose name contains "contour"
    python benchmarks/results.py --jobs 2        # two runs at a time
    python benchmarks/results.py --rows contour,surface   # exactly these rows

Each run writes docs/results/<name>.json, .md and .png; the script then rebuilds
docs/results.md from all JSON files present (runs missing a file are listed as not run).
Runs with other settings (``--scenes``, ``--max-iters``) need ``--out DIR``: their records
and a results.md of their own go there, and the published ones are left alone.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor

ROOT = pathlib.Path(__file__).resolve().parents[1]
PUBLISHED = ROOT / "docs" / "results"
OUT = PUBLISHED  # where the records are read and written (main's --out)
SCENES, MAX_ITERS = 20, 60  # the published rows' settings

# name -> (section, bench arguments)
BROYDEN = ["--servo-option", "model_update=broyden"]
LAW = ["--servo-option", "model_update=none"]
RUNS: dict[str, tuple[str, list[str]]] = {
    # closed loop, DWT-BEM, the servo issue's table (Neo-Hookean liver, nu = 0.4)
    "contour": ("servo", ["--modality", "contour"]),
    "contour_occ40": ("servo", ["--modality", "contour", "--occlusion", "0.4"]),
    # the same, the hidden arcs closed by their chords (no points under the occluder, as a
    # camera sees it; contour_occ40 keeps their true positions under the mask)
    "contour_occ40_modal": ("servo", ["--modality", "contour", "--occlusion", "0.4",
                                      "--occlusion-mode", "modal"]),
    # ... with the servo giving the hidden arcs the length the target's perimeter leaves
    "contour_occ40_modal_target_length": ("servo", ["--modality", "contour", "--occlusion",
                                                    "0.4", "--occlusion-mode", "modal",
                                                    "--servo-option",
                                                    "hidden_length=target"]),
    "curve2d": ("servo", ["--modality", "curve2d"]),
    "curve3d": ("servo", ["--modality", "curve3d"]),
    "surface": ("servo", ["--modality", "surface"]),
    "surface_occ30": ("servo", ["--modality", "surface", "--occlusion", "0.3"]),
    # PSMs in the loop
    "contour_psm": ("robot", ["--modality", "contour", "--robot", "psm"]),
    "surface_psm": ("robot", ["--modality", "surface", "--robot", "psm"]),
    "surface_occ30_psm": ("robot", ["--modality", "surface", "--occlusion", "0.3", "--robot",
                                    "psm"]),
    # online Poisson's ratio
    "nu30_linear_contour": ("nu", ["--modality", "contour", "--material", "linear", "--nu", "0.30"]),
    "nu45_linear_contour": ("nu", ["--modality", "contour", "--material", "linear", "--nu", "0.45"]),
    "nu30_linear_surface": ("nu", ["--modality", "surface", "--material", "linear", "--nu", "0.30"]),
    "nu45_linear_surface": ("nu", ["--modality", "surface", "--material", "linear", "--nu", "0.45"]),
    "nu30_nh_contour": ("nu", ["--modality", "contour", "--nu", "0.30"]),
    "nu45_nh_contour": ("nu", ["--modality", "contour", "--nu", "0.45"]),
    # baselines on the same scenes
    "methods_contour": ("methods", ["--modality", "contour", "--method", "dwt-bem", "--method",
                                    "fft", "--method", "dwt-jac", "--method", "online-fem"]),
    # the same scenes with DWT-BEM's fixed law (no online nu or gain: the one-nu BEM path)
    "methods_contour_fixed": ("methods", ["--modality", "contour", "--no-estimate-nu",
                                          "--method", "dwt-bem", "--method", "online-fem"]),
    "methods_contour_rot30": ("methods", ["--modality", "contour", "--rotation", "30",
                                          "--method", "dwt-bem", "--method", "fft",
                                          "--method", "dwt-jac"]),
    # the paper's rotation finding: targets rotated by 30 to 45 degrees (random sense)
    "methods_contour_rot30plus": ("methods", ["--modality", "contour", "--rotation", "45",
                                              "--min-rotation", "30", "--method", "dwt-bem",
                                              "--method", "fft", "--method", "dwt-jac"]),
    "methods_contour_occ40": ("methods", ["--modality", "contour", "--occlusion", "0.4",
                                          "--method", "dwt-bem", "--method", "fft",
                                          "--method", "dwt-jac"]),
    # the same occluders as a camera sees them (each hidden arc closed by its chord)
    "methods_contour_occ40_modal": ("methods", ["--modality", "contour", "--occlusion", "0.4",
                                                "--occlusion-mode", "modal", "--method",
                                                "dwt-bem", "--method", "fft", "--method",
                                                "dwt-jac"]),
    # the two contour comparisons again on seed 1's targets (another 20 scenes)
    "methods_contour_seed1": ("methods", ["--modality", "contour", "--method", "dwt-bem",
                                          "--method", "fft", "--method", "dwt-jac", "--method",
                                          "online-fem", "--seed", "1"]),
    "methods_contour_rot30plus_seed1": ("methods", ["--modality", "contour", "--rotation", "45",
                                                    "--min-rotation", "30", "--method",
                                                    "dwt-bem", "--method", "fft", "--method",
                                                    "dwt-jac", "--seed", "1"]),
    "methods_surface": ("methods", ["--modality", "surface", "--method", "dwt-bem",
                                    "--method", "dwt-jac", "--method", "online-fem"]),
    # DWT-BEM with its boundary response corrected online (ShapeServo model_update), alone:
    # the baselines of the same scenes are in the methods rows (their episodes repeat)
    "correction_contour": ("correction", ["--modality", "contour", *BROYDEN]),
    "correction_contour_occ40": ("correction", ["--modality", "contour", "--occlusion", "0.4",
                                                *BROYDEN]),
    "correction_contour_rot30": ("correction", ["--modality", "contour", "--rotation", "30",
                                                *BROYDEN]),
    "correction_contour_rot30plus": ("correction", ["--modality", "contour", "--rotation", "45",
                                                    "--min-rotation", "30", *BROYDEN]),
    "correction_contour_psm": ("correction", ["--modality", "contour", "--robot", "psm",
                                              *BROYDEN]),
    # feature curves run the correction by default (bench._servo_defaults): these are the
    # same scenes with the paper's law
    "law_curve2d": ("correction", ["--modality", "curve2d", *LAW]),
    "law_curve3d": ("correction", ["--modality", "curve3d", *LAW]),
    # the same comparisons on seed 1's targets (not used to choose the curves' setting)
    "correction_contour_seed1": ("correction", ["--modality", "contour", *BROYDEN,
                                                "--seed", "1"]),
    "correction_contour_rot30plus_seed1": ("correction", ["--modality", "contour", "--rotation",
                                                          "45", "--min-rotation", "30",
                                                          *BROYDEN, "--seed", "1"]),
    "curve2d_seed1": ("correction", ["--modality", "curve2d", "--seed", "1"]),
    "law_curve2d_seed1": ("correction", ["--modality", "curve2d", *LAW, "--seed", "1"]),
    "curve3d_seed1": ("correction", ["--modality", "curve3d", "--seed", "1"]),
    "law_curve3d_seed1": ("correction", ["--modality", "curve3d", *LAW, "--seed", "1"]),
    # observation noise on the same scenes as methods_contour and methods_surface
    "noise_contour_05px": ("noise", ["--modality", "contour", "--pixel-noise", "0.5",
                                     "--method", "dwt-bem", "--method", "fft",
                                     "--method", "dwt-jac"]),
    "noise_contour_1px": ("noise", ["--modality", "contour", "--pixel-noise", "1.0",
                                    "--method", "dwt-bem", "--method", "fft",
                                    "--method", "dwt-jac"]),
    "noise_surface": ("noise", ["--modality", "surface", "--pixel-noise", "0.5",
                                "--depth-noise", "0.0005", "--method", "dwt-bem",
                                "--method", "dwt-jac"]),
    # DWT-BEM's holds with hysteresis (ShapeServo hold_margin), with and without noise
    "noise_contour_1px_hold": ("noise", ["--modality", "contour", "--pixel-noise", "1.0",
                                         "--servo-option", "hold_margin=0.25"]),
    "contour_hold": ("noise", ["--modality", "contour", "--servo-option", "hold_margin=0.25"]),
}

SECTIONS = {
    "servo": "Closed loop, DWT-BEM, all feedback modalities",
    "robot": "Three PSMs in the loop",
    "nu": "Online Poisson's ratio (start 0.4)",
    "methods": "DWT-BEM against the baselines, same scenes",
    "correction": "DWT-BEM with the online model correction (model_update=broyden)",
    "noise": "Observation noise",
}

NOISE_TEXT = (
    "Gaussian noise on every observed point (`--pixel-noise` px on outline points and "
    "image points, `--depth-noise` m on depths), seeded: every method of a row sees the "
    "same noise, frame by frame. The errors are still measured on the noise-free ground "
    "truth. The same scenes without noise: methods_contour (contours) and methods_surface "
    "(surfaces). The supervisor decides every step afresh by default, so under noise its "
    "holds do not last and the episodes run to the limit; noise_contour_1px_hold and "
    "contour_hold (without noise) give DWT-BEM's holds a hysteresis "
    "(`ShapeServo(hold_margin=0.25)`).")


CORRECTION_TEXT = (
    "`ShapeServo(model_update=\"broyden\")` (docs/method.md section 6) corrects the law's "
    "boundary response `A^+ / K` online by Broyden's rule from the measured gripper and node "
    "motions, and commands the damped least-squares step of the corrected response (the "
    "law's own step until there is a measured motion). The benchmark runs it on the feature "
    "curves (curve2d and curve3d above are corrected; law_curve2d and law_curve3d below are "
    "the same scenes with the paper's law) and not on contours and surfaces. The "
    "correction_contour rows are the contour rows again with it, DWT-BEM alone: the "
    "baselines of these scenes are in methods_contour, methods_contour_occ40, "
    "methods_contour_rot30 and methods_contour_rot30plus above (the same seed draws the same "
    "targets and occluders, and their episodes repeat run to run); correction_contour_psm "
    "goes with contour_psm (three PSMs in the loop: the measured gripper motion is that of "
    "the tool tips). Times are those of each run (compare within a table).")

INTRO = (
    "Regenerate with `python benchmarks/results.py` (one `dwtbem bench` run per table; the "
    "exact command is above each). Liver model, 20 reachable targets (grippers moved 1-3 cm), "
    "seed 0 (two comparisons are repeated on seed 1's targets), at most 60 iterations, "
    "errors from the simulator's ground truth: image-space rows in px at 1280 x 720 "
    "(contours at their best cyclic shift, curves sample by sample), 3D rows in mm (RMS over "
    "the surface nodes). Times are per scene on a 2-core CPU machine "
    "with one torch thread (the batch's controller time divided by the number of scenes). "
    "They vary with the machine's load by up to ~1.5x between runs, and the rows were run in "
    "different sessions on machines up to ~2x apart in speed: compare times within one table "
    "(one run), never across tables. DWT-BEM runs the paper's law except on the feature "
    "curves, which add the online model correction (its section below). Which code produced "
    "which row is listed at the end.")

HISTORY_TEXT = (
    "Rows are re-run when a change alters them; a change that leaves a row bit-identical "
    "(checked on a few scenes, or on all 20) does not re-run it. The code of every row:")

# (kept as a list so that the page's top stays short; newest last)
HISTORY = [
    "Session 4, 0ed1925: the contour and curve rows (image feedback also commands the "
    "alignment's rotation; the estimator interpolates the observed motion across hidden nodes; "
    "gripper points are kept inside a contour by a repeated test). Session 5's servo changes "
    "(the one-nu BEM path without an estimator, a per-scene hold on model errors, the "
    "keep-inside test on moved points only) leave them bit-identical (3 scenes of the "
    "contour, hidden and rotated contour and curve rows).",
    "Session 5: the surface rows with 890db82 (gripper points kept inside the slab's side "
    "walls), the two feature-curve rows with 227d4b1 (curves run the fixed law, the 3D curve "
    "at gain 3); methods_contour_fixed is new (dd73342).",
    "Session 6: the fixed-law rows (curve2d, curve3d, methods_contour_fixed) with b3166d1 "
    "(level groups of a per-scene-nu batch take the one-nu BEM path): final errors equal to 4 "
    "decimals, only the times changed. The contour rows with the estimator with 11c8170: the "
    "estimator takes the steps of every coarse-to-fine level group (before, batched scenes "
    "stopped estimating once their levels differed), 1.3-1.8x the time per iteration.",
    "Session 7 (a slower machine), 1f9bda9: every method of a run sees the same occluders "
    "(each scene's from its own (seed, scene) generator), the data-driven baselines solve "
    "without their hidden features, and every baseline holds at DWT-BEM's tolerance on its "
    "own observed error (before, they always ran 60 iterations): methods_contour, _fixed, "
    "_rot30, _occ40, methods_surface, contour_occ40, surface_occ30 and surface_occ30_psm. The "
    "BEM now refuses points outside a closed body; with cc9a03b (a point the servo cannot step "
    "inside by the centroid steps steps in along the inward normal) methods_contour_rot30plus, "
    "contour_psm, surface, surface_psm and the four contour and two surface nu rows.",
    "Session 8, 466c4ce: curve2d and curve3d (open boundaries and 3D curves carry the "
    "boundary's least-squares rigid rotation to the grippers; the 3D-curve servo adds a "
    "heavy-ball momentum of 0.5, chosen on seed 1). The other rows are bit-identical there "
    "(4 scenes x 10 iterations of contour, hidden contour, surface, hidden surface and "
    "linear contour).",
    "Session 11, e991cae: every contour row (contour, contour_occ40, contour_psm, the four "
    "contour nu rows and the five methods_contour rows): the benchmark's contour servo refines "
    "to Q = 2 (64 nodes, ShapeServo's own default) where it went to Q = 1 (128 nodes). The "
    "baselines, re-run beside it, repeat their episodes except three of the Fourier "
    "baseline's diverging scenes (final errors of 13-61 px, which amplify round-off) that "
    "moved by up to 5 px.",
    "Session 12, 37bd506: the rows with the online model correction, two at a time, on a "
    "machine about 2x slower than session 11's (the law's contour row took 0.0025-0.0027 s "
    "per iteration and scene there). Every other row's code is bit-identical (the contour "
    "row's 20 scenes repeat their final errors and iterations exactly).",
    "Session 13, 0fd9107: the benchmark's feature curves run the online correction "
    "(validated paired on seed 1, docs/method.md section 6). curve2d and curve3d were re-run "
    "with it and law_curve2d, law_curve3d (the paper's law on the same scenes) are new; they "
    "replace the rows correction_curve2d and correction_curve3d of session 12. Records made "
    "from this session on name their commit under the table. methods_contour_seed1 and "
    "methods_contour_rot30plus_seed1 are new (11d68fb): the two contour comparisons on seed "
    "1's targets, run with `dwtbem bench` directly, two at a time, with the arguments "
    "results.py gives them.",
    "Session 14, 8cca4bd: the seed-1 validation of the online correction as rows "
    "(correction_contour_seed1, correction_contour_rot30plus_seed1, curve2d_seed1, "
    "law_curve2d_seed1, curve3d_seed1, law_curve3d_seed1; `python benchmarks/results.py "
    "--jobs 2 --rows ...`): docs/method.md quoted their figures from session 13's runs, "
    "which were not kept; the re-runs give the same figures. Session 14's other changes "
    "(input checks, the multi-thread LU workaround, the estimator following a set nu) leave "
    "a contour and a surface row's scenes bit-identical, checked on 4 and 3 scenes.",
    "Session 15, e54b20e: the observation-noise rows are new (`--pixel-noise`, "
    "`--depth-noise`; contour noise on the pixel chain before the outline's smoothing). "
    "From e54b20e an episode's iterations count to its last hold: a scene that resumes after "
    "a hold counted to its first one. Noise-free, 3 of the contour row's 20 scenes resume "
    "after a stall (2, 6, 7: the code now reports 42, 47, 48 iterations where the row says "
    "37, 39, 43; its other columns are unchanged); the noise-free rows were not re-run for "
    "it, so their iterations column counts to the first hold. The session's other changes "
    "(CUDA device fixes, the robot's Cartesian limits on the achieved twist) leave the "
    "contour row's 20 scenes and the surface row's 20 scenes as at 354adb6 (every final "
    "error, status and nu; only those iterations differ), checked in full. "
    "noise_contour_1px_hold and contour_hold (ShapeServo hold_margin) are new.",
    "Session 18, f43d2ad: methods_contour_occ40_modal is new (the baselines with each hidden "
    "arc closed by its chord, as a camera sees it). Its DWT-BEM episodes repeat "
    "contour_occ40_modal's exactly (every final error, iteration count and status). "
    "correction_contour_psm re-run: its session-12 record no longer matched the code (final "
    "errors up to 0.053 px off at 59a0cb7 and at this session's code, which agree exactly; "
    "the change was not traced: session 15 changed the robot's Cartesian limits on the "
    "achieved twist, and session 16 checked that on the other three PSM rows only). The "
    "other three PSM rows equal "
    "their records (to 5e-13 px and 2e-14 mm; contour_psm with the documented iteration and "
    "status differences).",
    "Session 20, 9a1997b: the plant and the online-FEM baseline factor their sparse "
    "stiffness with a symmetric ordering (torch_dwtbem/_sparse.py; solutions change by "
    "~1e-15). Re-run, because online FEM's times changed: methods_contour, "
    "methods_contour_fixed, methods_contour_seed1 and methods_surface (72cb68a). Their "
    "final errors equal the earlier records to 4e-12 (contours) and 1e-8 (surfaces, "
    "relative); the iteration counts of 3, 4 and 9 DWT-BEM contour scenes follow the "
    "final-hold convention of e54b20e. The other rows were not re-run: the "
    "contour row, run at 91734d9 and at the new plant, has bit-identical final errors and "
    "iterations (surface errors within 3e-15), and equals its record to 2e-12 px.",
]

# each row with the correction and the row of the law on the same scenes
CORRECTION_OF = {"correction_contour": "contour", "correction_contour_occ40": "contour_occ40",
                 "correction_contour_rot30": "methods_contour_rot30",
                 "correction_contour_rot30plus": "methods_contour_rot30plus",
                 "correction_contour_psm": "contour_psm",
                 "curve2d": "law_curve2d", "curve3d": "law_curve3d",
                 "correction_contour_seed1": "methods_contour_seed1",
                 "correction_contour_rot30plus_seed1": "methods_contour_rot30plus_seed1",
                 "curve2d_seed1": "law_curve2d_seed1", "curve3d_seed1": "law_curve3d_seed1"}


def _correction_summary() -> list[str]:
    """DWT-BEM's success, final error and iterations with and without the correction, and
    the scenes paired (torch_dwtbem.compare), from the rows' JSON records (rows not run yet
    are left out)."""
    from torch_dwtbem._checks import ShapeError
    from torch_dwtbem.compare import compare_records, format_number, format_scenes

    rows = []
    for name, law in CORRECTION_OF.items():
        paths = OUT / f"{name}.json", OUT / f"{law}.json"
        if not all(p.exists() for p in paths):
            continue
        corrected, plain = (json.loads(p.read_text()) for p in paths)
        cells = []
        for rec in (plain, corrected):
            m = rec["summary"]["dwt-bem"]
            unit = rec["config"]["error_unit"]
            cells.append(f"{100 * m['success_rate']:.0f} %, {m['final_error_mean']:.3g} {unit}, "
                         f"{m['iterations_mean']:.1f} it")
        try:
            r = compare_records(plain, corrected, methods=["dwt-bem"])["methods"]["dwt-bem"]
        except ShapeError as e:  # (records of different runs, e.g. other scene counts)
            rows.append(f"| {name} | {law} | {cells[0]} | {cells[1]} | not paired: {e} "
                        "| | | |")
            continue
        rows.append(f"| {name} | {law} | {cells[0]} | {cells[1]} | "
                    f"{format_scenes(r['gained'])} | {format_scenes(r['lost'])} | "
                    f"{r['lower']} / {r['higher']} | "
                    f"{format_number(r['median_error_ratio'], '.2f')} |")
    if not rows:
        return []
    return ["Paired by scene (`dwtbem compare LAW.json CORRECTED.json`): the scenes the "
            "correction brought within the threshold (gained) or lost, how many of the 20 end "
            "with a lower / higher final error than with the law, and the median ratio of "
            "the final errors (corrected over the law).", "",
            "| corrected row | the law's row | the law: success, final error, iterations | "
            "corrected | gained | lost | lower / higher | median error ratio |",
            "|---|---|---|---|---|---|---|---|", *rows, ""]


def _seed(args: list[str]) -> list[str]:
    """Seed 0 unless the row names its own (the rows that repeat a comparison on seed 1)."""
    return [] if "--seed" in args else ["--seed", "0"]


def run(name: str, args: list[str], scenes: int, max_iters: int) -> int:
    OUT.mkdir(parents=True, exist_ok=True)
    cmd = [sys.executable, "-m", "torch_dwtbem", "bench", *args, "--scenes", str(scenes),
           "--max-iters", str(max_iters), *_seed(args), "--threads", "1", "--no-progress",
           "--json", str(OUT / f"{name}.json")]
    print("$", " ".join(cmd[2:]), flush=True)
    return subprocess.call(cmd, cwd=ROOT)


def _nu_spread(rec: dict) -> str:
    """One line on the per-scene nu estimates of DWT-BEM: the table's mean hides where they
    end (the search interval is [0, 0.5)). Scenes without an estimate are null in the JSON."""
    nus = sorted(e["nu_estimate"] for e in rec["episodes"]
                 if e["method"] == "dwt-bem" and e["nu_estimate"] is not None)
    if not nus:
        return ""
    low = sum(1 for v in nus if v < 0.01)
    high = sum(1 for v in nus if v > 0.49)
    n = len(nus)
    mid = nus[n // 2] if n % 2 else 0.5 * (nus[n // 2 - 1] + nus[n // 2])
    line = (f"Per-scene nu estimates: median {mid:.3f}, range [{nus[0]:.3f}, {nus[-1]:.3f}]; "
            f"{low} of {n} scenes end below 0.01 and {high} above 0.49 (the search interval "
            "is [0, 0.5))")
    if low and high:
        return line + ": the table's mean averages the two bounds, not a converged estimate."
    if low or high:
        return line + f": the estimate runs to the {'lower' if low else 'upper'} bound."
    return line + "."


def write_markdown(scenes: int = SCENES, max_iters: int = MAX_ITERS) -> pathlib.Path:
    """Rebuild the results page from the records in OUT: docs/results.md for the published
    records, OUT/results.md for any other folder. Returns its path."""
    published = OUT.resolve() == PUBLISHED.resolve()
    page = ROOT / "docs" / "results.md" if published else OUT / "results.md"
    figures = "results/" if published else ""  # figure links, relative to the page
    shown = "docs/results/" if published else f"{OUT}/"
    lines = ["# Results", "", INTRO, ""]
    if (scenes, max_iters) != (SCENES, MAX_ITERS):
        lines += [f"**These rows were run with {scenes} scenes and at most {max_iters} "
                  "iterations, not the published settings.**", ""]
    for section, title in SECTIONS.items():
        lines += [f"## {title}", ""]
        if section == "correction":
            lines += [CORRECTION_TEXT, "", *_correction_summary()]
        if section == "noise":
            lines += [NOISE_TEXT, ""]
        for name, (sec, args) in RUNS.items():
            if sec != section:
                continue
            path = OUT / f"{name}.json"
            lines.append(f"### {name}")
            lines.append("")
            # (the command as run() runs it, --json included: the option is required)
            extra = [] if max_iters == MAX_ITERS else ["--max-iters", str(max_iters)]
            lines.append("`dwtbem bench " + " ".join([*args, "--scenes", str(scenes), *extra,
                                                      *_seed(args), "--threads", "1", "--json",
                                                      f"{shown}{name}.json"]) + "`")
            lines.append("")
            if not path.exists():
                lines += ["(not run)", ""]
                continue
            rec = json.loads(path.read_text())
            lines.append(path.with_suffix(".md").read_text().strip())
            cfg = rec["config"]
            lines.append("")
            lines.append(f"Plant: {cfg['material']}, nu = {cfg['nu']}; success threshold "
                         f"{cfg['success_threshold']} {cfg['error_unit']}.{_noise(cfg)}"
                         f"{_made_by(cfg)}")
            if section == "nu":
                lines += ["", _nu_spread(rec)]
            lines.append(f"![{name}]({figures}{name}.png)")
            lines.append("")
        if section == "nu" and published:
            lines += _identifiability()
    if published:
        lines += _slab_models()
        lines += ["## How these rows were made", "", HISTORY_TEXT, "",
                  *[f"- {item}" for item in HISTORY], ""]
    page.write_text("\n".join(lines) + "\n")
    return page


def _noise(cfg: dict) -> str:
    """" Observation noise: ..." from a record's config ("" without noise)."""
    parts = []
    if cfg.get("pixel_noise"):
        parts.append(f"{cfg['pixel_noise']:g} px")
    if cfg.get("depth_noise"):
        parts.append(f"{1e3 * cfg['depth_noise']:g} mm in depth")
    return f" Observation noise (sigma): {', '.join(parts)}." if parts else ""


def _made_by(cfg: dict) -> str:
    """" Run with ..." from a record's provenance (records made before it was kept: "")."""
    p = cfg.get("provenance")
    if not p:
        return ""
    code = "an unknown commit" if p.get("git_commit") is None else f"`{p['git_commit'][:7]}`"
    if p.get("git_dirty"):
        code += " with uncommitted changes"
    wall = f", {cfg['wall_seconds']:.0f} s" if cfg.get("wall_seconds") is not None else ""
    return (f" Run with {code} (torch {p.get('torch')}, {p.get('cpu_count')} CPUs, "
            f"{p.get('started_utc', '?')[:10]}{wall}).")


def _script_section(heading: str, name: str, command: str, text: str,
                    figure: bool) -> list[str]:
    """A section from a benchmark script's own table ``results/<name>.md`` (and figure)."""
    lines = [heading, ""]
    table = OUT / f"{name}.md"
    if not table.exists():
        return lines + [f"(not run: `{command}`)", ""]
    lines += [text, "", table.read_text().strip(), ""]
    return lines + ([f"![{name}](results/{name}.png)", ""] if figure else [])


def _identifiability() -> list[str]:
    """The nu section's last part: benchmarks/nu_identifiability.py's table and figure."""
    return _script_section(
        "### What the estimator's window can tell apart", "nu_identifiability",
        "python benchmarks/nu_identifiability.py",
        "The estimator's objective over nu on each scene's window (`PoissonEstimator.profile`): "
        "`residual` is the share of the squared gripper motion that no nu explains, `spread` "
        "the share that nu changes at all, `excess at truth` how much worse the plant's nu "
        "fits than the best one. See docs/method.md section 7 for what this says.", True)


def _slab_models() -> list[str]:
    """The last section: benchmarks/slab_model.py's table (surface rows per slab model)."""
    return _script_section(
        "## The slab under a seen surface", "slab_model",
        "python benchmarks/slab_model.py --jobs 2",
        "The surface rows above with the servo's slab model varied (`ShapeServo` "
        "`slab_underside`, `gripper_depth`; the benchmark keeps the default, an underside "
        "that follows the seen surface and gripper points half-way down), on the same "
        "scenes and targets per seed. See docs/method.md section 7.", False)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--only", default="", help="run rows whose name contains this")
    parser.add_argument("--rows", default="", help="comma-separated row names to run")
    parser.add_argument("--jobs", type=int, default=1)
    parser.add_argument("--scenes", type=int, default=SCENES)
    parser.add_argument("--max-iters", type=int, default=MAX_ITERS)
    parser.add_argument("--out", type=pathlib.Path, default=PUBLISHED,
                        help="folder of the records (default: the published docs/results; "
                             "required for other --scenes / --max-iters)")
    parser.add_argument("--markdown-only", action="store_true")
    a = parser.parse_args()
    global OUT
    OUT = a.out.resolve()
    if (a.scenes, a.max_iters) != (SCENES, MAX_ITERS) and OUT == PUBLISHED.resolve():
        parser.error(f"--scenes {a.scenes} --max-iters {a.max_iters} would overwrite the "
                     f"published records (made with {SCENES} and {MAX_ITERS}): pass --out DIR")
    failed = False
    if not a.markdown_only:
        rows = [r for r in a.rows.split(",") if r]
        unknown = sorted(set(rows) - set(RUNS))
        if unknown:
            parser.error(f"--rows: unknown rows {unknown}; known: {sorted(RUNS)}")
        todo = [(n, args) for n, (_, args) in RUNS.items()
                if (n in rows if rows else a.only in n)]
        with ThreadPoolExecutor(a.jobs) as pool:
            codes = list(pool.map(lambda t: run(t[0], t[1], a.scenes, a.max_iters), todo))
        failed = any(codes)
        if failed:
            print("some runs failed:", [n for (n, _), c in zip(todo, codes, strict=True) if c])
    page = write_markdown(a.scenes, a.max_iters)
    print("wrote", page)
    return 1 if failed else 0  # (the table is rebuilt either way, from the files present)


if __name__ == "__main__":
    sys.exit(main())
