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


def test_estimate_nu_flags_and_the_modality_default(one_thread):
    """``--estimate-nu`` / ``--no-estimate-nu`` set it; without either the modality's default
    applies (online nu and gain for contours and surfaces, the fixed law for curves), and
    the record says which ran."""
    from torch_dwtbem.bench import ESTIMATE_NU, make_controller, run_benchmark
    from torch_dwtbem.cli import _build_parser
    from torch_dwtbem.sim import Scene, TetMesh, default_mesh_path
    from torch_dwtbem.sim.feedback import Feedback

    def parse(*extra):
        return _build_parser().parse_args(["bench", "--json", "x.json", *extra])

    assert parse().estimate_nu is None
    assert parse("--estimate-nu").estimate_nu is True
    assert parse("--no-estimate-nu").estimate_nu is False
    with pytest.raises(SystemExit):
        parse("--estimate-nu", "--no-estimate-nu")
    assert ESTIMATE_NU == {"contour": True, "surface": True, "curve2d": False, "curve3d": False}
    tet = TetMesh.load(default_mesh_path("kidney"))
    scene = Scene(tet, "linear", batch_size=1)
    for modality, explicit, want in (("curve2d", None, False), ("curve2d", True, True),
                                     ("contour", None, True), ("contour", False, False)):
        fb = Feedback(tet, modality, 1)
        servo = make_controller("dwt-bem", modality=modality, scene=scene, feedback=fb,
                                target_nodes=scene.nodes, estimate_nu=explicit)
        assert (servo.estimator is not None) is want and servo.adapt_gain is want
    run = run_benchmark(mesh="kidney", modality="curve2d", scenes=1, max_iterations=2,
                        material="linear", progress=False)
    assert run.record["config"]["estimate_nu"] is False
