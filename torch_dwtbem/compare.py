"""Paired comparison of two benchmark records on the same scenes.

Two ``dwtbem bench`` records made with the same scene settings (mesh, modality, seed, number
of scenes, occlusion, rotations, plant, robot, iterations) hold the same targets and
occluders, so their episodes pair up scene by scene. A change to a controller is then judged
on the pairs: which scenes it gained or lost, how often its final error is lower, and the
median ratio of the final errors. Means alone hide that (one scene that diverges moves the
mean more than ten that improve).

    >>> import json
    >>> from torch_dwtbem.compare import compare_records, comparison_table
    >>> a, b = (json.load(open(f)) for f in ("a.json", "b.json"))  # doctest: +SKIP
    >>> print(comparison_table(compare_records(a, b)))  # doctest: +SKIP

Times are compared too, but they only mean something when both records come from the same
machine under the same load (see ``config["provenance"]``).
"""

from __future__ import annotations

import math
from statistics import median

from ._checks import ShapeError

__all__ = ["SCENE_KEYS", "SETTING_KEYS", "compare_records", "comparison_table", "format_number",
           "format_scenes", "sign_test"]

#: the config entries that fix the scenes, targets and occluders of a record
SCENE_KEYS = ("mesh", "modality", "scenes", "seed", "occlusion", "rotation", "min_rotation",
              "material", "nu", "robot", "max_iters")


def sign_test(wins: int, losses: int) -> float:
    """Two-sided exact sign test: the probability of a split at least this uneven between
    ``wins`` and ``losses`` (ties left out) if either outcome had probability 1/2."""
    n = wins + losses
    if n == 0:
        return 1.0
    k = min(wins, losses)
    tail = sum(math.comb(n, i) for i in range(k + 1)) / 2**n
    return min(1.0, 2 * tail)


#: config entries that may differ between paired records (what the comparison is about),
#: reported with the result
SETTING_KEYS = ("nu_model", "estimate_nu", "servo_options", "pixel_noise", "depth_noise",
                "occlusion_mode", "device", "incomplete")
# every episode needs these (compare reads them)
_EPISODE_KEYS = ("method", "scene", "success", "final_error", "iterations")


def _episodes(record: dict, method: str) -> dict[int, dict]:
    return {e["scene"]: e for e in record["episodes"] if e["method"] == method}


def _check_records(a: dict, b: dict) -> None:
    for name, rec in (("a", a), ("b", b)):
        if not isinstance(rec, dict) or not {"config", "summary", "episodes"} <= set(rec):
            raise ShapeError(f"record {name}: expected a dwtbem bench record with 'config', "
                             f"'summary' and 'episodes'")
        if not isinstance(rec["episodes"], list) or not isinstance(rec["config"], dict):
            raise ShapeError(f"record {name}: 'episodes' must be a list and 'config' a dict")
        seen = set()
        for i, e in enumerate(rec["episodes"]):
            missing = [k for k in _EPISODE_KEYS if not isinstance(e, dict) or k not in e]
            if missing:
                raise ShapeError(f"record {name}: episode {i} has no {', '.join(missing)}")
            if (e["method"], e["scene"]) in seen:
                raise ShapeError(f"record {name}: method {e['method']!r} has scene "
                                 f"{e['scene']} twice")
            seen.add((e["method"], e["scene"]))
    def key(rec, k):  # (a bundled mesh by name or by path is one mesh)
        v = rec["config"].get(k)
        return _mesh_identity(v) if k == "mesh" else v

    differ = [k for k in SCENE_KEYS if key(a, k) != key(b, k)]
    if differ:
        pairs = ", ".join(f"{k}: {a['config'].get(k)!r} vs {b['config'].get(k)!r}"
                          for k in differ)
        raise ShapeError(f"the records are not on the same scenes ({pairs}); a paired "
                         f"comparison needs the same scene settings")
    if a["config"].get("error_unit") != b["config"].get("error_unit"):
        raise ShapeError("the records measure errors in different units")


def _mesh_identity(value):
    """A bundled model given by its path is its name: ``--mesh liver`` and ``--mesh
    .../liver.npz`` (either shipped copy) are the same scenes."""
    import filecmp
    import pathlib

    from .sim.mesh import MODEL_NAMES, default_mesh_path

    if not isinstance(value, str) or not value.lower().endswith(".npz"):
        return value
    path, name = pathlib.Path(value), pathlib.Path(value).stem.lower()
    try:
        if name in MODEL_NAMES and path.is_file() and filecmp.cmp(
                path, default_mesh_path(name), shallow=False):
            return name
    except OSError:
        pass
    return value


def compare_records(a: dict, b: dict, methods: list[str] | None = None,
                    tie: float = 1e-9) -> dict:
    """Pair two records' episodes scene by scene, per method present in both.

    Args:
        a, b: ``dwtbem bench`` records (the JSON, read back) on the same scenes.
        methods: the methods to compare; None: every method in both records.
        tie: final errors closer than this (relative to the larger) count as ties.

    Returns:
        {"unit", "scene_keys": {key: value}, "methods": {METHOD: {
        "scenes" (paired scenes), "success_a", "success_b" (rates), "gained" and "lost"
        (scene indices that only b / only a brought within the threshold), "lower", "higher",
        "ties" (how often b's final error is below / above / equal to a's), "sign_test_p",
        "final_error_mean_a", "final_error_mean_b" (over the scenes with a final error in
        both: the same scenes on both sides), "unpaired" (scenes whose final error is
        missing, null, in either record), "one_sided" (scenes with an episode in one record
        only, left out of everything), "median_error_ratio" (median over the scenes of
        b's final error over a's), "iterations_mean_a", "iterations_mean_b",
        "seconds_per_iteration_a", "seconds_per_iteration_b", "pairs" ([scene, a's final
        error, b's] per paired scene)}}, "threshold" (a's success threshold or None),
        "settings_differ" ({key: [a's, b's]} for the :data:`SETTING_KEYS` that differ)}.

    Raises:
        ShapeError: not two records, records on different scenes or in different units, a
            requested method missing from either, or no method in common.
    """
    _check_records(a, b)
    common = [m for m in a["summary"] if m in b["summary"]]
    if methods is None:
        methods = common
        if not methods:
            raise ShapeError(f"no method in both records (a: {list(a['summary'])}, "
                             f"b: {list(b['summary'])})")
    for m in methods:
        if m not in common:
            raise ShapeError(f"method {m!r}: not in both records (in both: {common})")
    out = {}
    for m in methods:
        ea, eb = _episodes(a, m), _episodes(b, m)
        scenes = sorted(set(ea) & set(eb))
        if not scenes:
            raise ShapeError(f"method {m!r}: no scene in both records")
        lower = higher = ties = 0
        ratios = []
        # (a record read back has null for a missing or non-finite final error)
        paired = [s for s in scenes
                  if ea[s]["final_error"] is not None and eb[s]["final_error"] is not None]
        for s in paired:
            fa, fb = ea[s]["final_error"], eb[s]["final_error"]
            if abs(fb - fa) <= tie * max(abs(fa), abs(fb)):
                ties += 1
            elif fb < fa:
                lower += 1
            else:
                higher += 1
            if fa > 0:
                ratios.append(fb / fa)
        out[m] = {
            "scenes": len(scenes),
            "success_a": sum(ea[s]["success"] for s in scenes) / len(scenes),
            "success_b": sum(eb[s]["success"] for s in scenes) / len(scenes),
            "gained": [s for s in scenes if eb[s]["success"] and not ea[s]["success"]],
            "lost": [s for s in scenes if ea[s]["success"] and not eb[s]["success"]],
            "lower": lower, "higher": higher, "ties": ties,
            "sign_test_p": sign_test(lower, higher),
            "final_error_mean_a": _mean(ea[s]["final_error"] for s in paired),
            "final_error_mean_b": _mean(eb[s]["final_error"] for s in paired),
            "unpaired": [s for s in scenes if s not in paired],
            "one_sided": sorted(set(ea) ^ set(eb)),
            "median_error_ratio": median(ratios) if ratios else None,
            "iterations_mean_a": _mean(ea[s]["iterations"] for s in scenes),
            "iterations_mean_b": _mean(eb[s]["iterations"] for s in scenes),
            "seconds_per_iteration_a": a["summary"][m].get("seconds_per_iteration_median"),
            "seconds_per_iteration_b": b["summary"][m].get("seconds_per_iteration_median"),
            "pairs": [[s, ea[s]["final_error"], eb[s]["final_error"]] for s in scenes],
        }
    settings = {k: [a["config"].get(k), b["config"].get(k)] for k in SETTING_KEYS
                if a["config"].get(k) != b["config"].get(k)}
    return {"unit": a["config"].get("error_unit"),
            "threshold": a["config"].get("success_threshold"),
            "scene_keys": {k: a["config"].get(k) for k in SCENE_KEYS},
            "settings_differ": settings, "methods": out}


def _mean(values) -> float | None:
    v = [x for x in values if x is not None]
    return sum(v) / len(v) if v else None


def format_number(x: float | None, fmt: str = ".3g") -> str:
    """``x`` in ``fmt``, or "-" for a missing (None) or non-finite value."""
    return "-" if x is None or not math.isfinite(x) else format(x, fmt)


def comparison_table(result: dict, label_a: str = "a", label_b: str = "b") -> str:
    """:func:`compare_records`' result as a Markdown table (one row per method)."""
    u = result["unit"]
    rows = [f"| method | success {label_a} -> {label_b} | gained | lost | final error "
            f"[{u}] | median ratio {label_b} / {label_a} | lower / higher / tied | sign "
            f"test p | iterations | s / iteration |",
            "|---|---|---|---|---|---|---|---|---|---|"]
    num = format_number
    for m, r in result["methods"].items():
        rows.append(
            f"| {m} | {100 * r['success_a']:.0f} % -> {100 * r['success_b']:.0f} % | "
            f"{format_scenes(r['gained'])} | {format_scenes(r['lost'])} | "
            f"{num(r['final_error_mean_a'])} -> {num(r['final_error_mean_b'])} | "
            f"{num(r['median_error_ratio'])} | {r['lower']} / {r['higher']} / {r['ties']} | "
            f"{num(r['sign_test_p'], '.2g')} | {num(r['iterations_mean_a'], '.1f')} -> "
            f"{num(r['iterations_mean_b'], '.1f')} | {num(r['seconds_per_iteration_a'])} -> "
            f"{num(r['seconds_per_iteration_b'])} |")
    for m, r in result["methods"].items():
        if r.get("one_sided"):
            rows.append(f"\n{m}: scenes {format_scenes(r['one_sided'])} have an episode in "
                        f"one record only (left out: {r['scenes']} scenes compared)")
        if r.get("unpaired"):
            rows.append(f"\n{m}: no final error in a or b for scenes "
                        f"{format_scenes(r['unpaired'])} (left out of the final errors, the "
                        f"ratio and the counts)")
    differ = result.get("settings_differ") or {}
    if differ:
        rows.append("\nsettings that differ (" + label_a + " vs " + label_b + "): " + "; ".join(
            f"{k}: {va!r} vs {vb!r}" for k, (va, vb) in differ.items()))
    return "\n".join(rows)


def format_scenes(idx: list[int]) -> str:
    """Scene indices as "1, 10, 15", or "-" for none."""
    return "-" if not idx else ", ".join(str(i) for i in idx)
