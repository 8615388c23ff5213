"""The `dwtbem` command: the bench contract's JSON, the table and figure, clear errors."""

import json

import pytest

from torch_dwtbem.cli import main

SUMMARY_KEYS = {"success_rate", "final_error_mean", "final_error_std", "error_unit",
                "surface_error_mm_mean", "iterations_mean", "seconds_per_iteration_median",
                "nu_estimate_mean"}
EPISODE_KEYS = {"method", "scene", "success", "initial_error", "final_error",
                "surface_error_mm", "iterations", "seconds_per_iteration", "nu_estimate"}


@pytest.mark.parametrize("modality", ["contour", "surface"])
def test_bench_writes_the_contract_json(tmp_path, one_thread, modality, capsys):
    out = tmp_path / "run.json"
    methods = ["dwt-bem", "dwt-jac"]
    args = ["bench", "--mesh", "kidney", "--modality", modality, "--scenes", "2",
            "--max-iters", "3", "--material", "linear", "--json", str(out), "--no-progress"]
    for m in methods:
        args += ["--method", m]
    assert main(args) == 0
    rec = json.loads(out.read_text())
    assert set(rec) == {"config", "summary", "episodes"}
    assert rec["config"]["modality"] == modality and rec["config"]["scenes"] == 2
    assert set(rec["summary"]) == set(methods)
    for s in rec["summary"].values():
        assert SUMMARY_KEYS <= set(s)
        assert s["error_unit"] == ("px" if modality == "contour" else "mm")
        assert 0.0 <= s["success_rate"] <= 1.0
    assert len(rec["episodes"]) == 2 * len(methods)
    for e in rec["episodes"]:
        assert EPISODE_KEYS <= set(e)
        assert e["final_error"] >= 0 and e["surface_error_mm"] >= 0
    # DWT-BEM moved the tissue towards the target in three steps
    bem = [e for e in rec["episodes"] if e["method"] == "dwt-bem"]
    assert all(e["final_error"] < e["initial_error"] for e in bem)
    assert out.with_suffix(".md").exists() and out.with_suffix(".png").stat().st_size > 1000
    assert "| dwt-bem |" in capsys.readouterr().out


def test_bench_bad_input_is_a_clear_error(tmp_path, capsys):
    code = main(["bench", "--mesh", "kidney", "--scenes", "1", "--occlusion", "1.5",
                 "--json", str(tmp_path / "x.json"), "--no-progress"])
    assert code == 2
    assert "occlusion" in capsys.readouterr().err


def test_fourier_baseline_refuses_surfaces(tmp_path, capsys):
    code = main(["bench", "--mesh", "kidney", "--modality", "surface", "--method", "fft",
                 "--scenes", "1", "--json", str(tmp_path / "x.json"), "--no-progress"])
    assert code == 2
    assert "fft" in capsys.readouterr().err
