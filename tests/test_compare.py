"""Paired comparison of two bench records (`torch_dwtbem.compare`, `dwtbem compare`)."""

from __future__ import annotations

import json
import math

import pytest

from torch_dwtbem._checks import ShapeError
from torch_dwtbem.bench import run_benchmark
from torch_dwtbem.cli import main
from torch_dwtbem.compare import SCENE_KEYS, compare_records, comparison_table, sign_test

CONFIG = dict(mesh="liver", modality="contour", scenes=4, seed=0, occlusion=0.0, rotation=0.0,
              min_rotation=0.0, material="neo_hookean", nu=0.4, robot="none", max_iters=60,
              error_unit="px")


def _record(finals, successes, iterations, method="dwt-bem", seconds=0.001, **config):
    episodes = [{"method": method, "scene": s, "success": ok, "initial_error": 20.0,
                 "final_error": f, "iterations": it}
                for s, (f, ok, it) in enumerate(zip(finals, successes, iterations, strict=True))]
    return {"config": {**CONFIG, **config},
            "summary": {method: {"seconds_per_iteration_median": seconds}},
            "episodes": episodes}


def test_sign_test_matches_the_binomial_tables():
    # P(X <= 2) for X ~ Bin(20, 1/2) is 211 / 2^20; two-sided doubles it
    assert sign_test(18, 2) == pytest.approx(2 * 211 / 2**20, rel=1e-12)
    assert sign_test(0, 6) == pytest.approx(2 / 64) and sign_test(6, 0) == sign_test(0, 6)
    assert sign_test(5, 5) == 1.0 and sign_test(0, 0) == 1.0
    assert sign_test(3, 4) == 1.0  # (the doubled tail is capped at 1)


def test_pairs_scene_by_scene():
    a = _record([1.0, 3.0, 0.5, 2.5], [True, False, True, False], [30, 60, 20, 60])
    b = _record([0.5, 1.0, 0.5, 4.0], [True, True, True, False], [20, 40, 20, 60],
                seconds=0.002, servo_options={"model_update": "broyden"})  # (not a scene key)
    r = compare_records(a, b)["methods"]["dwt-bem"]
    assert r["scenes"] == 4 and r["success_a"] == 0.5 and r["success_b"] == 0.75
    assert r["gained"] == [1] and r["lost"] == []
    assert (r["lower"], r["higher"], r["ties"]) == (2, 1, 1)
    assert r["median_error_ratio"] == pytest.approx((0.5 / 1.0 + 1.0) / 2)  # of 0.5, 1/3, 1, 1.6
    assert r["final_error_mean_a"] == pytest.approx(7.0 / 4)
    assert r["iterations_mean_b"] == pytest.approx(35.0)
    assert r["seconds_per_iteration_b"] == 0.002
    table = comparison_table(compare_records(a, b))
    assert "| dwt-bem | 50 % -> 75 % | 1 | - |" in table and "2 / 1 / 1" in table


def test_records_on_other_scenes_or_methods_are_refused():
    a = _record([1.0], [True], [10], scenes=1)
    for key, value in [("seed", 1), ("occlusion", 0.4), ("robot", "psm"), ("nu", 0.3)]:
        assert key in SCENE_KEYS
        with pytest.raises(ShapeError, match=f"not on the same scenes.*{key}"):
            compare_records(a, _record([1.0], [True], [10], scenes=1, **{key: value}))
    with pytest.raises(ShapeError, match="no method in both"):
        compare_records(a, _record([1.0], [True], [10], method="fft", scenes=1))
    with pytest.raises(ShapeError, match="'fft': not in both"):
        compare_records(a, a, methods=["fft"])
    with pytest.raises(ShapeError, match="expected a dwtbem bench record"):
        compare_records(a, {"config": {}})


def test_a_missing_final_error_is_left_out_of_the_counts():
    a = _record([1.0, None], [True, False], [10, 60], scenes=2)
    b = _record([0.5, 2.0], [True, False], [10, 60], scenes=2)
    r = compare_records(a, b)["methods"]["dwt-bem"]
    assert (r["lower"], r["higher"], r["ties"]) == (1, 0, 0)
    assert r["final_error_mean_a"] == 1.0 and r["median_error_ratio"] == 0.5
    # both means are over the same (paired) scenes: b's 2.0 of scene 1 is left out too
    assert r["final_error_mean_b"] == 0.5 and r["unpaired"] == [1]
    assert "no final error in a or b for scenes 1" in comparison_table(compare_records(a, b))


def test_scenes_in_one_record_only_are_named():
    """A record missing an episode was paired over fewer scenes without a word."""
    a = _record([1.0, 2.0, 3.0], [True, False, False], [10, 60, 60], scenes=3)
    b = _record([0.5, 2.0, 3.0], [True, False, False], [10, 60, 60], scenes=3)
    b["episodes"].pop(1)
    r = compare_records(a, b)
    assert r["methods"]["dwt-bem"]["scenes"] == 2 and r["methods"]["dwt-bem"]["one_sided"] == [1]
    assert "scenes 1 have an episode in one record only (left out: 2 scenes compared)" in \
        comparison_table(r)
    assert "one record only" not in comparison_table(compare_records(a, a))


def test_a_bundled_mesh_by_name_or_by_path_is_the_same_scenes(tmp_path):
    """`--mesh liver` and `--mesh .../liver.npz` were refused as different scenes."""
    from torch_dwtbem.sim import default_mesh_path

    a = _record([1.0], [True], [10], scenes=1)
    for path in (default_mesh_path("liver"), tmp_path / "liver.npz"):
        if path.parent == tmp_path:
            path.write_bytes(default_mesh_path("liver").read_bytes())  # a copy: same bytes
        b = _record([0.5], [True], [10], scenes=1, mesh=str(path))
        assert compare_records(a, b)["methods"]["dwt-bem"]["scenes"] == 1
    other = tmp_path / "other" / "liver.npz"  # the name, not the model
    other.parent.mkdir()
    other.write_bytes(default_mesh_path("kidney").read_bytes())
    with pytest.raises(ShapeError, match="not on the same scenes .mesh"):
        compare_records(a, _record([0.5], [True], [10], scenes=1, mesh=str(other)))


def test_cli_compare_checks_its_output_paths_first(tmp_path, capsys):
    """--json and --png on one path let the figure replace the comparison; a --png the
    plotting library cannot write failed after the JSON was written."""
    pa, pb = tmp_path / "a.json", tmp_path / "b.json"
    pa.write_text(json.dumps(_record([1.0, 3.0], [True, False], [10, 60], scenes=2)))
    pb.write_text(json.dumps(_record([0.5, 1.5], [True, True], [10, 30], scenes=2)))
    same = tmp_path / "z.png"
    assert main(["compare", str(pa), str(pb), "--json", str(same), "--png", str(same)]) == 2
    assert "the same file" in capsys.readouterr().err and not same.exists()
    for bad in ("o.txt", "o"):
        out = tmp_path / "c.json"
        assert main(["compare", str(pa), str(pb), "--json", str(out), "--png",
                     str(tmp_path / bad)]) == 2
        assert "expected a figure file" in capsys.readouterr().err and not out.exists()
    assert main(["compare", str(pa), str(pb), "--png", str(tmp_path / "ok.svg")]) == 0


def test_the_same_scene_settings_give_the_same_scenes(one_thread):
    # the premise of pairing: two runs with the same scene keys start every scene from the
    # same target (a controller option changes the path, not the scene)
    kw = dict(mesh="kidney", modality="contour", scenes=2, max_iterations=2, progress=False)
    a = run_benchmark(**kw).record
    b = run_benchmark(**kw, servo_options={"gain": 1.0}).record
    for ea, eb in zip(a["episodes"], b["episodes"], strict=True):
        assert ea["scene"] == eb["scene"] and ea["initial_error"] == eb["initial_error"]
    r = compare_records(json.loads(json.dumps(a)), json.loads(json.dumps(b)))
    assert r["methods"]["dwt-bem"]["scenes"] == 2
    assert math.isfinite(r["methods"]["dwt-bem"]["median_error_ratio"])


def test_cli_compare(tmp_path, capsys):
    pa, pb, out = tmp_path / "a.json", tmp_path / "b.json", tmp_path / "sub" / "cmp.json"
    pa.write_text(json.dumps(_record([1.0, 3.0], [True, False], [10, 60], scenes=2)))
    pb.write_text(json.dumps(_record([0.5, 1.5], [True, True], [10, 30], scenes=2)))
    png = tmp_path / "sub" / "cmp.png"
    assert main(["compare", str(pa), str(pb), "--json", str(out), "--png", str(png)]) == 0
    assert png.stat().st_size > 1000
    text = capsys.readouterr().out
    assert "| dwt-bem | 50 % -> 100 % | 1 | - |" in text and f"a: {pa}" in text
    saved = json.loads(out.read_text())
    assert saved["b"] == str(pb) and saved["methods"]["dwt-bem"]["gained"] == [1]
    assert saved["methods"]["dwt-bem"]["pairs"] == [[0, 1.0, 0.5], [1, 3.0, 1.5]]
    assert saved["threshold"] is None  # (these records have no success threshold)
    pb.write_text(json.dumps(_record([0.5], [True], [10], scenes=1)))
    assert main(["compare", str(pa), str(pb)]) == 2
    assert "not on the same scenes (scenes: 2 vs 1)" in capsys.readouterr().err
    pb.write_text("not json")
    assert main(["compare", str(pa), str(pb)]) == 2
    assert "not a JSON record" in capsys.readouterr().err


def test_malformed_records_and_differing_settings_are_reported():
    """An episode without final_error gave a KeyError traceback; a noisy record was paired
    with a noise-free one (or broyden with the law) without a word."""
    a = _record([1.0, 2.0], [True, False], [10, 20])
    b = _record([0.5, 3.0], [True, False], [12, 22], pixel_noise=1.0,
                servo_options={"model_update": "broyden"})
    r = compare_records(a, b)
    assert r["settings_differ"] == {"servo_options": [None, {"model_update": "broyden"}],
                                    "pixel_noise": [None, 1.0]}
    assert "settings that differ (a vs b): servo_options: None vs {'model_update'" in \
        comparison_table(r)
    assert compare_records(a, a)["settings_differ"] == {}
    broken = json.loads(json.dumps(a))
    del broken["episodes"][1]["final_error"]
    with pytest.raises(ShapeError, match="record b: episode 1 has no final_error"):
        compare_records(a, broken)
    twice = json.loads(json.dumps(a))
    twice["episodes"].append(dict(twice["episodes"][0]))
    with pytest.raises(ShapeError, match="record a: method 'dwt-bem' has scene 0 twice"):
        compare_records(twice, a)
