"""The ``dwtbem`` command: ``dwtbem demo`` (the main job), ``dwtbem bench``, ``dwtbem compare``."""

from __future__ import annotations

import argparse
import ast
import math
import pathlib
import sys
import tempfile
import time

# Mistakes in the arguments surface as these (bad values: ValueError, incl. ShapeError; a
# missing model or unwritable output: the file OSErrors): one line and exit status 2.
# Other types are bugs and keep their traceback.
_USER_ERRORS = (ValueError, FileNotFoundError, FileExistsError, IsADirectoryError,
                NotADirectoryError, PermissionError)


def _int_at_least(low: int, below: int | None = None):
    """argparse type: an int >= ``low`` (1 for counts: 0 iterations or threads runs nothing
    useful; 0 for a seed) and < ``below`` if given."""
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:  # else argparse names the function: "invalid parse value"
            value = None
        if value is None or value < low or (below is not None and value >= below):
            upper = "" if below is None else f" and < {below}"
            raise argparse.ArgumentTypeError(f"expected an int >= {low}{upper}, got {text}")
        return value
    parse.__name__ = "int"
    return parse


_positive_int = _int_at_least(1)
# torch's CPU generator keeps a seed's low 32 bits: seed + 2^32 drew the same targets (and
# numpy's occluders and noise other ones)
_seed = _int_at_least(0, 2**32)


def _float_in(lo: float, hi: float, *, hi_open: bool = False):
    """argparse type: a finite float in [lo, hi] (or [lo, hi))."""
    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            value = float("nan")
        ok = lo <= value < hi if hi_open else lo <= value <= hi
        if not ok:  # (NaN fails both comparisons)
            bracket = ")" if hi_open else "]"
            raise argparse.ArgumentTypeError(f"expected a number in [{lo:g}, {hi:g}{bracket}, "
                                             f"got {text}")
        return value
    parse.__name__ = "number"
    return parse


# folders _prepare_output made in this call of main (removed again if left empty by an error)
_CREATED: list[pathlib.Path] = []


def _prepare_output(path: pathlib.Path, option: str, *, folder: bool) -> None:
    """Create the output folder (``folder``) or the file's folder and make sure a file can be
    written there, before any work: a long run is not lost to a bad path at its end."""
    where = path if folder else path.parent
    try:
        if folder and path.exists() and not path.is_dir():
            raise NotADirectoryError(20, "is a file, expected a folder")
        new = [p for p in (where, *where.parents) if not p.exists()]
        where.mkdir(parents=True, exist_ok=True)
        _CREATED.extend(new)  # (deepest first)
        if not folder and path.is_dir():
            raise IsADirectoryError(21, "is a folder, expected a file path")
        with tempfile.TemporaryFile(dir=where):
            pass
    except OSError as exc:
        raise ValueError(f"{option} {path}: cannot write there ({exc.strerror or exc})") from None


def _check_figure_format(path: pathlib.Path, option: str) -> None:
    """Refuse a figure path whose extension matplotlib cannot write, before any work (the
    comparison's JSON was written, then the figure failed)."""
    from matplotlib.figure import Figure

    formats = Figure().canvas.get_supported_filetypes()
    ext = path.suffix.lower().lstrip(".")
    if ext not in formats:
        raise ValueError(f"{option} {path}: expected a figure file ({', '.join('.' + f for f in sorted(formats))}), "
                         f"got {'no extension' if not ext else '.' + ext}")


def _remove_empty(folders: list[pathlib.Path]) -> None:
    """Remove the folders a refused run made, deepest first, where they are still empty (a
    refused run left them behind)."""
    for folder in folders:
        try:
            folder.rmdir()  # (only an empty folder goes)
        except OSError:
            pass


# spellings of True / False / None a shell user writes (Python's literals also parse)
_WORDS = {"true": True, "yes": True, "on": True, "false": False, "no": False, "off": False,
          "none": None, "null": None}


def _servo_option(text: str) -> tuple[str, object]:
    """argparse type: ``KEY=VALUE``, VALUE a Python literal (0.25, 4, True, None), true /
    false / none in any case, or else a string (fixed). ("false" kept as a string was
    truthy: coarse_to_fine=false left coarse-to-fine on.) A keyword whose default is a
    string takes VALUE as that string (``model_update=none`` is the choice "none", which the
    words had made None)."""
    key, sep, raw = text.partition("=")
    if not sep or not key.isidentifier():
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE (a ShapeServo keyword), got {text}")
    if isinstance(_servo_default(key), str):
        try:
            value = ast.literal_eval(raw)  # (a quoted string: its text)
        except (ValueError, SyntaxError):
            value = None
        return key, value if isinstance(value, str) else raw.strip()
    if raw.strip().lower() in _WORDS:
        return key, _WORDS[raw.strip().lower()]
    try:
        value = ast.literal_eval(raw)
    except (ValueError, SyntaxError):
        value = raw
    return key, value


def _servo_default(key: str):
    """The default of :class:`~torch_dwtbem.servo.ShapeServo`'s keyword ``key`` (None when
    it has none or no such keyword: the benchmark names unknown keywords)."""
    import inspect

    from .servo import ShapeServo

    param = inspect.signature(ShapeServo.__init__).parameters.get(key)
    return None if param is None or param.default is inspect.Parameter.empty else param.default


class _HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Ends an option's help with its default, unless that is None, False or empty (the help
    then says what happens without the option)."""

    def _get_help_string(self, action):
        if action.default is None or action.default is False or action.default == []:
            return action.help
        return super()._get_help_string(action)


def _build_parser() -> argparse.ArgumentParser:
    from ._choices import METHODS, MODALITIES  # (no torch: --help stays fast)

    parser = argparse.ArgumentParser(
        prog="dwtbem",
        description="Wavelet + boundary-element shape servoing of soft tissue (DWT-BEM).",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    fmt = _HelpFormatter
    demo = sub.add_parser(
        "demo", formatter_class=fmt,
        help="run the main job on embedded defaults (liver, contour feedback, 3 PSMs)",
        description="Closed-loop contour servoing of the default liver model: Neo-Hookean "
                    "plant, three simulated dVRK PSMs, online Poisson's ratio. Writes "
                    "demo.png, demo.json and demo.md to --out.",
    )
    demo.add_argument("--out", default="dwtbem_demo", help="output folder")
    demo.add_argument("--scenes", type=_positive_int, default=4, help="scenes, one batch")
    demo.add_argument("--max-iters", type=_positive_int, default=30, help="iterations")
    demo.add_argument("--seed", type=_seed, default=0,
                      help="seed of the random targets")
    demo.add_argument("--no-progress", action="store_true", help="no progress bar")

    bench = sub.add_parser("bench", help="batched multi-scene evaluation of the methods",
                           formatter_class=fmt,
                           description="Run methods on the same seeded reachable targets.")
    bench.add_argument("--mesh", default="liver", help="model name (liver, kidney, pancreas) "
                       "or a .npz path")
    bench.add_argument("--modality", choices=MODALITIES, default="contour",
                       help="feedback the servo sees")
    bench.add_argument("--method", action="append", choices=METHODS, dest="methods",
                       help="repeatable (without it: dwt-bem alone)")
    bench.add_argument("--scenes", type=_positive_int, default=20,
                       help="random reachable targets, run as one batch")
    bench.add_argument("--seed", type=_seed, default=0,
                       help="seed of the targets and occluders")
    bench.add_argument("--occlusion", type=_float_in(0, 1, hi_open=True), default=0.0,
                       help="fraction of the outline / surface points hidden")
    bench.add_argument("--occlusion-mode", choices=("amodal", "modal"), default="amodal",
                       help="contours: 'modal' closes each hidden arc by its chord (a camera "
                            "sees nothing under the occluder); 'amodal' keeps the hidden "
                            "points' true positions under the mask")
    bench.add_argument("--max-iters", type=_positive_int, default=60,
                       help="iterations per episode")
    bench.add_argument("--json", required=True, help="output JSON path (a .md table and a "
                       ".png figure are written beside it)")
    bench.add_argument("--device", choices=("cpu", "cuda"), default="cpu",
                       help="where DWT-BEM and the plant run")
    bench.add_argument("--material", choices=("neo_hookean", "corotational", "linear"),
                       default="neo_hookean", help="the plant's energy")
    bench.add_argument("--nu", type=_float_in(0, 0.5, hi_open=True), default=0.4,
                       help="the plant's true Poisson's ratio")
    bench.add_argument("--nu-model", type=_float_in(0, 0.5, hi_open=True), default=0.4,
                       help="the controllers' starting Poisson's ratio (DWT-BEM's BEM; "
                            "the fixed one with --no-estimate-nu)")
    bench.add_argument("--rotation", type=_float_in(0, 180), default=0.0,
                       help="largest rigid rotation of the targets [deg]")
    bench.add_argument("--min-rotation", type=_float_in(0, 180), default=0.0,
                       help="smallest rotation magnitude [deg], random sign (0: uniform in "
                       "[-rotation, rotation])")
    bench.add_argument("--robot", choices=("psm", "none"), default="none",
                       help="psm: simulated dVRK PSMs carry the grippers")
    bench.add_argument("--pixel-noise", type=_float_in(0, math.inf, hi_open=True), default=0.0,
                       help="Gaussian noise sigma [px] on observed image points (errors stay "
                       "measured on the noise-free ground truth)")
    bench.add_argument("--depth-noise", type=_float_in(0, math.inf, hi_open=True), default=0.0,
                       help="Gaussian noise sigma [m] on observed depths (curve3d, surface)")
    est = bench.add_mutually_exclusive_group()
    est.add_argument("--estimate-nu", dest="estimate_nu", action="store_const", const=True,
                     default=None, help="DWT-BEM estimates nu and its gain online (without "
                     "either option: on for contours and surfaces, off for feature curves)")
    est.add_argument("--no-estimate-nu", dest="estimate_nu", action="store_const", const=False,
                     help="keep DWT-BEM's nu and gain fixed")
    bench.add_argument("--servo-option", type=_servo_option, action="append", default=[],
                       dest="servo_options", metavar="KEY=VALUE",
                       help="a ShapeServo keyword for DWT-BEM in place of the benchmark's "
                       "setting, e.g. slab_underside=fixed (repeatable; recorded in the JSON)")
    bench.add_argument("--threads", type=_positive_int, default=None,
                       help="torch threads (without it: torch's default; docs/results.md uses 1)")
    bench.add_argument("--no-progress", action="store_true", help="no progress bar")

    compare = sub.add_parser(
        "compare", help="pair two bench records scene by scene", formatter_class=fmt,
        description="Compare two dwtbem bench JSON records made on the same scenes (same "
                    "mesh, modality, seed, scenes, occlusion, rotations, plant, robot and "
                    "iterations): per method, the scenes b gained or lost, how often its "
                    "final error is lower, a sign test and the median error ratio.")
    compare.add_argument("a", help="the reference record (JSON)")
    compare.add_argument("b", help="the record compared with it (JSON)")
    compare.add_argument("--method", action="append", choices=METHODS, dest="methods",
                         help="repeatable (without it: every method in both)")
    compare.add_argument("--json", default=None, help="also write the comparison here")
    compare.add_argument("--png", default=None, help="also plot the paired final errors here")
    return parser


def _bench(args) -> int:
    import torch

    from . import _json
    from .bench import markdown_table, run_benchmark
    from .plots import plot_benchmark

    out = pathlib.Path(args.json)
    if out.suffix.lower() in (".md", ".png"):  # the table or the figure would replace it
        raise ValueError(f"--json {out}: expected a .json path (the table and the figure go "
                         f"beside it as {out.stem}.md and {out.stem}.png)")
    _prepare_output(out, "--json", folder=False)
    if args.threads:
        torch.set_num_threads(args.threads)
    t0 = time.perf_counter()

    def save(partial: dict) -> None:  # after each method: a later crash loses only its own
        partial["config"]["wall_seconds"] = time.perf_counter() - t0
        _json.write_atomic(out, _json.dumps(partial, indent=1))
        args.saved = True
        for stale in (out.with_suffix(".md"), out.with_suffix(".png")):
            # an earlier run's table and figure no longer match the JSON (ours come at the end)
            stale.unlink(missing_ok=True)
        print(f"saved {out} (still to run: {', '.join(partial['config']['incomplete'])})",
              file=sys.stderr)

    run = run_benchmark(
        mesh=args.mesh, modality=args.modality, methods=args.methods or ["dwt-bem"],
        scenes=args.scenes, seed=args.seed, occlusion=args.occlusion,
        max_iterations=args.max_iters, device=args.device, material=args.material, nu=args.nu,
        nu_model=args.nu_model, rotation=args.rotation, min_rotation=args.min_rotation, robot=args.robot,
        estimate_nu=args.estimate_nu, servo_options=dict(args.servo_options) or None,
        pixel_noise=args.pixel_noise, depth_noise=args.depth_noise,
        occlusion_mode=args.occlusion_mode, progress=not args.no_progress, on_method=save,
    )
    run.record["config"]["wall_seconds"] = time.perf_counter() - t0
    _json.write_atomic(out, _json.dumps(run.record, indent=1))
    table = markdown_table(run.record)
    _json.write_atomic(out.with_suffix(".md"), table + "\n")
    cfg = run.record["config"]
    scale = 1.0 if cfg["error_unit"] == "px" else 1e3
    plot_benchmark(out.with_suffix(".png"), run.logs, scale=scale, unit=cfg["error_unit"],
                   threshold=cfg["success_threshold"], scenes=cfg["scenes"])
    print(table)
    print(f"wrote {out}, {out.with_suffix('.md')}, {out.with_suffix('.png')}")
    return 0


def _compare(args) -> int:
    import json

    from . import _json
    from .compare import compare_records, comparison_table

    a, b = pathlib.Path(args.a), pathlib.Path(args.b)
    records = []
    for name, path in (("a", a), ("b", b)):
        try:
            records.append(json.loads(path.read_text()))
        except json.JSONDecodeError as exc:
            raise ValueError(f"{name} ({path}): not a JSON record: {exc}") from None
        except UnicodeDecodeError:
            raise ValueError(f"{name} ({path}): not a JSON record (binary file)") from None
    if args.json and args.png and pathlib.Path(args.json).resolve() == pathlib.Path(
            args.png).resolve():
        raise ValueError(f"--json {args.json} and --png {args.png}: the same file (the figure "
                         "would replace the comparison)")
    outputs = [(out, option) for out, option in ((args.json, "--json"), (args.png, "--png"))
               if out]
    for out, option in outputs:
        for path in (a, b):  # the comparison would replace the record it reads
            if pathlib.Path(out).resolve() == path.resolve():
                raise ValueError(f"{option} {out}: that is one of the records compared; "
                                 "write the comparison elsewhere")
    if args.png:
        _check_figure_format(pathlib.Path(args.png), "--png")
    for out, option in outputs:
        _prepare_output(pathlib.Path(out), option, folder=False)
    result = compare_records(*records, methods=args.methods)
    print(f"a: {a}\nb: {b}\n")
    print(comparison_table(result))
    if args.json:
        out = pathlib.Path(args.json)
        _json.write_atomic(out, _json.dumps({"a": str(a), "b": str(b), **result}, indent=1))
        print(f"wrote {out}")
    if args.png:
        from .plots import plot_comparison

        png = pathlib.Path(args.png)
        plot_comparison(png, result, f"a ({a.stem})", f"b ({b.stem})")
        print(f"wrote {png}")
    return 0


def _demo(args) -> int:
    import numpy as np
    import torch

    from . import _json
    from .bench import markdown_table, run_benchmark
    from .plots import plot_demo
    from .sim.camera import render_silhouette

    out = pathlib.Path(args.out)
    _prepare_output(out, "--out", folder=True)
    torch.set_num_threads(1)  # small tensors: one thread beats two contending ones
    t0 = time.perf_counter()
    run = run_benchmark(mesh="liver", modality="contour", methods=["dwt-bem"],
                        scenes=args.scenes, seed=args.seed, max_iterations=args.max_iters,
                        material="neo_hookean", robot="psm", progress=not args.no_progress)
    elapsed = time.perf_counter() - t0
    record = run.record
    record["config"]["wall_seconds"] = elapsed
    (out / "demo.json").write_text(_json.dumps(record, indent=1))
    table = markdown_table(record)
    (out / "demo.md").write_text(table + "\n")

    fb, scene, log = run.feedback, run.scene, run.logs["dwt-bem"]
    cam, faces = fb.camera, fb.faces
    final_nodes = scene.nodes[0].numpy()
    contour = lambda nodes: fb.truth.contour(nodes, faces, smooth=fb.contour_smooth).points  # noqa: E731
    tips0, _ = cam.project(log.tips[0][0])
    tips1, _ = cam.project(log.tips[-1][0])
    sil = render_silhouette(cam, final_nodes, faces)
    plot_demo(out / "demo.png", image=sil.mask, initial=contour(scene.rest_nodes.reshape(-1, final_nodes.shape[0], 3)[0].numpy()),
              target=contour(run.targets.nodes[0].numpy()), final=contour(final_nodes),
              tips_initial=np.asarray(tips0), tips_final=np.asarray(tips1),
              error=log.error.numpy(), threshold=record["config"]["success_threshold"],
              title="liver, contour feedback, Neo-Hookean plant, 3 PSMs (scene 0)")
    s = record["summary"]["dwt-bem"]
    print()
    print(table)
    print(f"\n{int(round(s['success_rate'] * args.scenes))}/{args.scenes} scenes reached the "
          f"target shape within {record['config']['success_threshold']:g} px "
          f"(mean final error {s['final_error_mean']:.2f} px, surface {s['surface_error_mm_mean']:.2f}"
          f" mm, nu estimate {s['nu_estimate_mean']:.3f}); {elapsed:.0f} s.")
    print(f"wrote {out / 'demo.png'}, {out / 'demo.json'}, {out / 'demo.md'}")
    return 0


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``dwtbem`` console script; returns the exit status."""
    parser = _build_parser()
    args = parser.parse_args(argv)
    if args.command is None:  # (a usage error, as argparse's own: exit 2)
        parser.print_help(sys.stderr)
        return 2
    from .sim.plant import EquilibriumError  # (after parsing: --help needs no torch)

    _CREATED.clear()
    try:
        if args.command == "demo":
            return _demo(args)
        if args.command == "compare":
            return _compare(args)
        return _bench(args)
    except (*_USER_ERRORS, EquilibriumError) as exc:  # bad input (or a mesh whose plant
        # cannot take the benchmark's moves even after redraws): say what, no traceback
        print(f"dwtbem {args.command}: error: {exc}", file=sys.stderr)
        _remove_empty(_CREATED)
        return 2
    except KeyboardInterrupt:  # Ctrl-C: one line (the methods finished were saved), 128 + 2
        kept = ""
        if args.command == "bench":
            kept = (f" (the methods finished are saved in {args.json})"
                    if getattr(args, "saved", False) else " (nothing saved)")
        print(f"\ndwtbem {args.command}: interrupted{kept}", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
