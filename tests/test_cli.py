"""The `dwtbem` command: the bench contract's JSON, the table and figure, clear errors."""

import json
import math
import time

import pytest
import torch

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
            "--max-iters", "3", "--material", "linear", "--json", str(out), "--no-progress",
            "--pixel-noise", "0.25"]
    for m in methods:
        args += ["--method", m]
    assert main(args) == 0
    rec = json.loads(out.read_text())
    assert set(rec) == {"config", "summary", "episodes"}
    assert rec["config"]["modality"] == modality and rec["config"]["scenes"] == 2
    assert rec["config"]["pixel_noise"] == 0.25 and "depth_noise" not in rec["config"]
    # which code and machine made it, and how long it took
    assert rec["config"]["provenance"]["torch"] == torch.__version__
    assert rec["config"]["wall_seconds"] > 0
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
    for option, value in (("--occlusion", "1.5"), ("--rotation", "-10"), ("--rotation", "inf"),
                          ("--seed", "-1"), ("--nu", "0.5"), ("--pixel-noise", "-0.5"),
                          ("--depth-noise", "nan")):
        with pytest.raises(SystemExit) as exit_:
            main(["bench", "--scenes", "1", option, value, "--json", str(tmp_path / "x.json")])
        assert exit_.value.code == 2
        assert f"argument {option}: expected" in capsys.readouterr().err
    # a value only the library checks: one line naming it, before any plant is built
    code = main(["bench", "--mesh", "kidney", "--scenes", "1", "--servo-option", "gain=abc",
                 "--json", str(tmp_path / "x.json"), "--no-progress"])
    assert code == 2
    err = capsys.readouterr().err
    assert err.startswith("dwtbem bench: error: servo_options {'gain': 'abc'}: gain: expected "
                          "a number > 0, got 'abc'")
    assert not (tmp_path / "x.json").exists()


def test_an_unwritable_output_fails_before_the_run(tmp_path, capsys):
    """A bad --json / --out path is refused at once, not after the run it would lose."""
    afile = tmp_path / "afile"
    afile.write_text("")
    for argv, option in ((["demo", "--out", str(afile)], "--out"),
                         (["bench", "--json", str(tmp_path)], "--json"),
                         (["bench", "--json", str(afile / "x.json")], "--json")):
        t0 = time.perf_counter()
        assert main([*argv, "--no-progress"]) == 2
        assert f"error: {option} " in capsys.readouterr().err
        assert time.perf_counter() - t0 < 5  # (a run takes tens of seconds)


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


def _strict(token):
    raise ValueError(f"not JSON: {token}")


def test_bench_json_is_strict_with_null_for_missing_values(tmp_path, one_thread):
    """The Fourier baseline has no nu estimate: null in the file, never a bare NaN token."""
    out = tmp_path / "run.json"
    assert main(["bench", "--mesh", "kidney", "--scenes", "2", "--max-iters", "2",
                 "--material", "linear", "--method", "dwt-bem", "--method", "fft",
                 "--json", str(out), "--no-progress"]) == 0
    rec = json.loads(out.read_text(), parse_constant=_strict)
    assert rec["summary"]["fft"]["nu_estimate_mean"] is None
    assert all(e["nu_estimate"] is None for e in rec["episodes"] if e["method"] == "fft")
    assert isinstance(rec["summary"]["dwt-bem"]["nu_estimate_mean"], float)


def test_bench_nu_model_sets_the_controllers_starting_nu(tmp_path, one_thread):
    """--nu-model: the CLI had no way to set the controllers' nu (the servo-option error
    pointed to nu_model)."""
    out = tmp_path / "run.json"
    assert main(["bench", "--mesh", "kidney", "--scenes", "1", "--max-iters", "1",
                 "--material", "linear", "--no-estimate-nu", "--nu-model", "0.3",
                 "--json", str(out), "--no-progress"]) == 0
    rec = json.loads(out.read_text())
    assert rec["config"]["nu_model"] == 0.3
    assert rec["episodes"][0]["nu_estimate"] == pytest.approx(0.3)


@pytest.mark.parametrize("extra, word", [(["--mesh", "heart"], "heart"),
                                         (["--mesh", "{tmp}/nope.npz"], "nope.npz"),
                                         (["--mesh", "{tmp}/x.json"], "x.json"),
                                         (["--mesh", "{tmp}/bad.npz"], "bad.npz"),
                                         (["--servo-option", "momentum=1.5"], "momentum")])
def test_bench_bad_argument_is_one_line_not_a_traceback(tmp_path, capsys, extra, word):
    """A missing model or an out-of-range value: exit 2, one line on stderr, nothing run."""
    out = tmp_path / "x.json"
    (tmp_path / "bad.npz").write_text("not a mesh")
    code = main(["bench", "--mesh", "kidney", "--scenes", "1", "--json", str(out),
                 "--no-progress", *(a.format(tmp=tmp_path) for a in extra)])
    err = capsys.readouterr().err
    assert code == 2 and not out.exists()
    assert err.startswith("dwtbem bench: error: ") and word in err and err.count("\n") == 1
    # a folder made for the output is removed again (a refused run left it behind)
    nested = tmp_path / "new" / "sub" / "x.json"
    (tmp_path / "keep").mkdir()
    (tmp_path / "keep" / "other.txt").write_text("")
    for path in (nested, tmp_path / "keep" / "x.json"):
        assert main(["bench", "--mesh", "kidney", "--scenes", "1", "--json", str(path),
                     "--no-progress", *(a.format(tmp=tmp_path) for a in extra)]) == 2
    assert not (tmp_path / "new").exists() and (tmp_path / "keep" / "other.txt").exists()


@pytest.mark.parametrize("command", ["bench", "demo"])
@pytest.mark.parametrize("flag", ["--scenes", "--max-iters"])
def test_counts_below_one_are_refused_by_the_parser(tmp_path, capsys, command, flag):
    args = ["bench", "--json", str(tmp_path / "x.json")] if command == "bench" else [
        "demo", "--out", str(tmp_path)]
    with pytest.raises(SystemExit) as exc:
        main([*args, flag, "0", "--no-progress"])
    assert exc.value.code == 2 and f"{flag}: expected an int >= 1, got 0" in capsys.readouterr().err


def test_episode_seconds_is_the_summary_median(one_thread):
    """With an even number of iterations both are the mean of the two middle times (the
    lower middle one, torch's median, differed)."""
    import numpy as np

    from torch_dwtbem.bench import run_benchmark

    run = run_benchmark(mesh="kidney", modality="contour", scenes=2, max_iterations=2,
                        material="linear", progress=False)
    seconds = run.logs["dwt-bem"].seconds.numpy()
    assert len(seconds) == 2 and seconds[0] != seconds[1]
    median = run.record["summary"]["dwt-bem"]["seconds_per_iteration_median"]
    assert median == pytest.approx(0.5 * (seconds[0] + seconds[1]) / 2, rel=1e-12)
    assert all(e["seconds_per_iteration"] == median for e in run.record["episodes"])
    cond = run.logs["dwt-bem"].condition.numpy()
    assert run.record["summary"]["dwt-bem"]["condition_median"] == pytest.approx(
        float(np.nanmedian(cond)), rel=1e-12)


def test_json_helper_writes_non_finite_floats_as_null():
    from torch_dwtbem import _json

    text = _json.dumps({"a": [1.0, float("nan"), (float("-inf"), 2)], "b": {"c": float("inf")},
                        "d": "nan", "e": 3})
    assert json.loads(text, parse_constant=_strict) == {"a": [1.0, None, [None, 2]],
                                                       "b": {"c": None}, "d": "nan", "e": 3}


def test_condition_median_keeps_inf_and_drops_nan():
    """inf (a rank-deficient Jacobian) is a value of the median; NaN (no Jacobian) is not;
    the np.median convention (mean of the two middle values) otherwise."""
    import numpy as np
    import torch

    from torch_dwtbem.bench import _nan_median

    inf, nan = float("inf"), float("nan")
    assert _nan_median(torch.tensor([[3.0, inf], [inf, inf]])) == inf
    assert _nan_median(torch.tensor([3.0, inf])) == inf  # a finite and an inf in the middle
    for x in ([1.0, 2.0, nan, 10.0], [1.0, 5.0, 2.0, 4.0], [nan, 7.0]):
        t = torch.tensor(x)
        assert _nan_median(t) == pytest.approx(float(np.median(t[~t.isnan()].numpy())))
    assert math.isnan(_nan_median(torch.tensor([nan, nan])))
    assert math.isnan(_nan_median(torch.empty(0, 2)))


@pytest.mark.parametrize("method", ["dwt-jac", "online-fem"])
def test_baselines_hold_at_dwt_bems_tolerance(one_thread, kidney, method):
    """A baseline scene whose observed RMS error is within DWT-BEM's tolerance gets a zero
    command and "converged" with a reason, and stays held until reset."""
    import torch

    from torch_dwtbem.bench import _servo_defaults, make_controller
    from torch_dwtbem.sim import Scene
    from torch_dwtbem.sim.feedback import Feedback
    from torch_dwtbem.sim.scenarios import make_targets, reach_targets

    scene = Scene(kidney, "linear", batch_size=2)
    fb = Feedback(kidney, "contour", 2)
    targets = reach_targets(scene, *make_targets(scene, seed=0))
    ctrl = make_controller(method, modality="contour", scene=scene, feedback=fb,
                           target_nodes=targets.nodes)
    assert _servo_defaults("contour", 0.0, 60)["tolerance"] == 0.3  # px

    def call(nodes):
        kw = {"nodes": nodes} if method == "online-fem" else {}
        return ctrl(fb.observe(nodes, truth=True), fb.observe(targets.nodes, truth=True),
                    fb.gripper_points(scene.gripper_positions), **kw)

    # scene 0 at its target (observed error 0), scene 1 at rest (~30 px away)
    at_target = torch.stack([targets.nodes[0], scene.nodes[1]])
    cmd, info = call(at_target)
    assert info.status[0] == "converged" and "<= tolerance 0.3 px" in info.reason[0]
    assert info.status[1] != "converged" and info.reason[1] == ""
    assert bool((cmd[0] == 0).all()) and bool((cmd[1] != 0).any())
    assert math.isnan(float(info.jacobian_condition[0]))
    # held for the rest of the episode even when the scene is away from its target again
    cmd, info = call(scene.nodes)
    assert info.status[0] == "converged" and bool((cmd[0] == 0).all())
    ctrl.reset()
    cmd, info = call(scene.nodes)
    assert "converged" not in info.status and bool((cmd[0] != 0).any())


def test_baselines_stop_before_the_iteration_limit(one_thread):
    """With the stop rule a baseline that reaches DWT-BEM's tolerance ends its episode."""
    from torch_dwtbem.bench import run_benchmark

    run = run_benchmark(mesh="kidney", modality="contour", methods=["dwt-jac", "online-fem"],
                        scenes=2, max_iterations=20, material="linear", progress=False)
    for method in ("dwt-jac", "online-fem"):
        log = run.logs[method]
        assert log.status == ("converged", "converged"), (method, log.status)
        assert bool((log.iterations < 20).all()) and len(log.seconds) < 20
        assert bool((log.error[-1] < 0.5).all())  # px, ground truth
        eps = [e for e in run.record["episodes"] if e["method"] == method]
        assert all(e["iterations"] < 20 and "tolerance" in e["reason"] for e in eps)


def test_servo_options_reach_dwt_bem_and_the_json(tmp_path, one_thread):
    out = tmp_path / "x.json"
    assert main(["bench", "--mesh", "kidney", "--scenes", "1", "--max-iters", "1", "--json",
                 str(out), "--no-progress", "--servo-option", "max_step=5.0",
                 "--servo-option", "hidden=drop"]) == 0
    rec = json.loads(out.read_text())
    assert rec["config"]["servo_options"] == {"max_step": 5.0, "hidden": "drop"}


@pytest.mark.parametrize("option, word", [("gian=2", "gian"), ("gain=-1", "gain")])
def test_bad_servo_option_is_one_line(tmp_path, capsys, option, word):
    code = main(["bench", "--mesh", "kidney", "--scenes", "1", "--json", str(tmp_path / "x.json"),
                 "--no-progress", "--servo-option", option])
    err = capsys.readouterr().err
    assert code == 2 and err.startswith("dwtbem bench: error: ") and word in err
    assert err.count("\n") == 1


def test_servo_option_needs_key_and_value(tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["bench", "--json", str(tmp_path / "x.json"), "--servo-option", "fixed"])
    assert exc.value.code == 2 and "expected KEY=VALUE" in capsys.readouterr().err


def test_bench_refuses_before_any_episode(tmp_path, capsys):
    """Refused only when its turn came, a second method threw the first one's episodes away;
    a repeated method gave duplicate episodes; depth noise on a contour was recorded but
    never applied; a servo flag written 'false' was a truthy string; a bad view_axis gave a
    TypeError traceback."""
    out = tmp_path / "x.json"
    cases = [
        (["--modality", "surface", "--method", "dwt-bem", "--method", "fft"],
         "method 'fft': Fourier contour servoing needs a contour or curve, not a surface"),
        (["--method", "dwt-bem", "--method", "dwt-bem"], "method: 'dwt-bem' given twice"),
        (["--depth-noise", "0.001"], "depth_noise: only for depth feedback"),
        (["--servo-option", "coarse_to_fine=maybe"],
         "coarse_to_fine: expected True or False, got 'maybe'"),
        (["--servo-option", "view_axis=None"], "view_axis: expected 3 finite values"),
        (["--servo-option", "regularization=foo"], "regularization: expected None or alpha"),
    ]
    for extra, message in cases:
        t0 = time.perf_counter()
        code = main(["bench", "--mesh", "kidney", "--scenes", "1", "--json", str(out),
                     "--no-progress", *extra])
        err = capsys.readouterr().err
        assert code == 2 and message in err and err.count("\n") == 1, (extra, err)
        assert time.perf_counter() - t0 < 5 and not out.exists()


def test_servo_option_words_for_true_false_none():
    from torch_dwtbem.cli import _servo_option

    assert _servo_option("coarse_to_fine=false") == ("coarse_to_fine", False)
    assert _servo_option("allow_scale=True") == ("allow_scale", True)
    assert _servo_option("hold_margin=none") == ("hold_margin", None)
    # a keyword with a string default takes the word as its string choice ("none" is
    # model_update's default law, which the words had turned into a refused None)
    assert _servo_option("model_update=none") == ("model_update", "none")
    assert _servo_option("model_update='none'") == ("model_update", "none")
    assert _servo_option("hidden=drop") == ("hidden", "drop")


def test_outputs_never_replace_a_record(tmp_path, capsys):
    """--json X.md had the table overwrite the record (X.png: the figure), exit 0; compare
    --json B.json replaced an input record with the comparison."""
    for name in ("x.md", "x.PNG"):
        assert main(["bench", "--json", str(tmp_path / name), "--no-progress"]) == 2
        assert "expected a .json path" in capsys.readouterr().err
    rec = tmp_path / "a.json"
    assert main(["bench", "--mesh", "kidney", "--scenes", "1", "--max-iters", "1", "--json",
                 str(rec), "--no-progress"]) == 0
    before = rec.read_text()
    capsys.readouterr()
    for option in ("--json", "--png"):
        assert main(["compare", str(rec), str(rec), option, str(rec)]) == 2
        assert "that is one of the records compared" in capsys.readouterr().err
    assert rec.read_text() == before


def test_each_finished_method_is_saved_before_the_next(tmp_path, one_thread, monkeypatch):
    """Results lived in memory until the end: a crash in a later method lost every method."""
    import torch_dwtbem.bench as bench

    real = bench.run_episodes
    calls = []

    def crash_second(*args, **kwargs):
        calls.append(1)
        if len(calls) == 2:
            raise RuntimeError("the second method crashed")
        return real(*args, **kwargs)

    monkeypatch.setattr(bench, "run_episodes", crash_second)
    out = tmp_path / "x.json"
    with pytest.raises(RuntimeError, match="second method crashed"):
        main(["bench", "--mesh", "kidney", "--scenes", "1", "--max-iters", "1", "--json",
              str(out), "--no-progress", "--method", "dwt-bem", "--method", "dwt-jac"])
    rec = json.loads(out.read_text())
    assert rec["config"]["incomplete"] == ["dwt-jac"]
    assert list(rec["summary"]) == ["dwt-bem"] and len(rec["episodes"]) == 1
    assert not list(tmp_path.glob(".*.tmp"))  # the atomic writes left no temporary file


@pytest.mark.parametrize("at", [1, 2])
def test_ctrl_c_is_one_line_and_says_what_was_saved(tmp_path, one_thread, monkeypatch,
                                                     capsys, at):
    """Ctrl-C printed a traceback; an interrupted run left the previous run's table and
    figure beside its partial JSON."""
    import torch_dwtbem.bench as bench

    real = bench.run_episodes
    calls = []

    def interrupt(*args, **kwargs):
        calls.append(1)
        if len(calls) == at:
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    out = tmp_path / "x.json"
    for old in ("x.md", "x.png"):  # an earlier run's
        (tmp_path / old).write_text("old")
    monkeypatch.setattr(bench, "run_episodes", interrupt)
    code = main(["bench", "--mesh", "kidney", "--scenes", "1", "--max-iters", "1", "--json",
                 str(out), "--no-progress", "--method", "dwt-bem", "--method", "dwt-jac"])
    err = capsys.readouterr().err
    assert code == 130 and "Traceback" not in err
    if at == 1:
        assert "interrupted (nothing saved)" in err and not out.exists()
        assert (tmp_path / "x.md").exists()  # nothing of this run replaced them
    else:
        assert f"interrupted (the methods finished are saved in {out})" in err
        assert json.loads(out.read_text())["config"]["incomplete"] == ["dwt-jac"]
        assert not (tmp_path / "x.md").exists() and not (tmp_path / "x.png").exists()


def test_help_builds_the_parser_without_torch():
    """`dwtbem --help` took 2.5-3 s: the parser's choices came from modules that load torch."""
    import subprocess
    import sys

    code = ("import sys; from torch_dwtbem.cli import _build_parser; _build_parser(); "
            "print(sorted(m for m in ('torch', 'numpy', 'scipy') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True)
    assert out.stdout.strip() == "[]"
    from torch_dwtbem._choices import METHODS, MODALITIES
    from torch_dwtbem.bench import METHODS as bench_methods
    from torch_dwtbem.sim.feedback import MODALITIES as feedback_modalities

    assert METHODS is bench_methods and MODALITIES is feedback_modalities
