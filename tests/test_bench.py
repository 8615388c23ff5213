"""torch_dwtbem.bench.run_benchmark: every method runs on the same scenes from the same start."""

from __future__ import annotations

import importlib.util
import json
import pathlib

import pytest
import torch

import torch_dwtbem.bench as bench
from torch_dwtbem._checks import ShapeError
from torch_dwtbem.bench import run_benchmark

ROOT = pathlib.Path(__file__).resolve().parents[1]


def test_every_method_starts_with_the_tool_tips_on_the_grippers(monkeypatch, one_thread):
    """The rig was built from the grippers where the previous method had left them, so a
    later method's tool tips started ~17 mm off the (reset) grippers."""
    starts = []
    real = bench.run_episodes

    def spy(controller, scene, feedback, targets, *, rig, **kwargs):
        scene.reset()  # what run_episodes does first
        rig.reset()
        off = rig.tip_poses()[..., :3, 3] - scene.gripper_positions.to(torch.float64)
        starts.append(float(off.norm(dim=-1).max()))
        return real(controller, scene, feedback, targets, rig=rig, **kwargs)

    monkeypatch.setattr(bench, "run_episodes", spy)
    options = dict(mesh="kidney", modality="contour", scenes=1, max_iterations=2,
                   material="linear", robot="psm", progress=False)
    both = bench.run_benchmark(methods=("dwt-bem", "fft"), **options)
    first = both.logs["dwt-bem"].tips
    assert float((first[-1] - first[0]).norm(dim=-1).max()) > 0.005  # it moved the grippers
    assert len(starts) == 2 and max(starts) < 1e-9, starts
    # so a method's run does not depend on which ran before it
    alone = bench.run_benchmark(methods=("fft",), **options)
    assert torch.equal(both.logs["fft"].error, alone.logs["fft"].error)
    assert torch.equal(torch.stack(both.logs["fft"].tips), torch.stack(alone.logs["fft"].tips))


def test_nu_identifiability_profiles_the_benchmark_estimators_window(one_thread, tmp_path):
    """benchmarks/nu_identifiability.py reads the estimator the benchmark's run left behind:
    its profile is the objective the estimator minimised (the estimate's own objective is
    at most the grid's minimum); it writes the table, the JSON and the figure."""
    spec = importlib.util.spec_from_file_location(
        "nu_identifiability", ROOT / "benchmarks" / "nu_identifiability.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    assert module.main(["--mesh", "kidney", "--scenes", "2", "--iterations", "4", "--points",
                        "11", "--rows", "contour_linear_30", "--out", str(tmp_path)]) == 0
    record = json.loads((tmp_path / "nu_identifiability.json").read_text())
    row = record["rows"]["contour_linear_30"]
    assert len(row["nu"]) == 11 and len(row["objective"]) == 2
    assert all(len(o) == 11 for o in row["objective"])
    assert min(row["steps"]) >= 1
    for b in range(2):
        lo = min(row["objective"][b])
        assert row["residual"][b] == lo and row["spread"][b] == max(row["objective"][b]) - lo
        assert 0.0 <= row["best_nu"][b] <= 0.4999 and row["excess_at_truth"][b] >= 0.0
        # (beta = 0: the estimator's objective is the profile's data term at its estimate)
        assert 0.0 <= row["estimate_objective"][b] <= lo + 1e-12
    md = (tmp_path / "nu_identifiability.md").read_text()
    assert "--mesh kidney --scenes 2" in md and "| contour_linear_30 | benchmark's | 0.30 |" in md
    assert (tmp_path / "nu_identifiability.png").stat().st_size > 1000


def test_servo_options_replace_the_benchmarks_dwt_bem_settings(one_thread):
    run = run_benchmark(mesh="kidney", modality="contour", scenes=1, max_iterations=1,
                        servo_options={"max_step": 5.0, "stall_window": 4}, progress=False)
    servo = run.controllers["dwt-bem"]
    assert servo.max_step == 5.0 and servo.stall_window == 4
    assert servo.gain == 2.0  # the benchmark's other settings stay
    assert run.record["config"]["servo_options"] == {"max_step": 5.0, "stall_window": 4}
    plain = run_benchmark(mesh="kidney", modality="contour", scenes=1, max_iterations=1,
                          progress=False)
    assert "servo_options" not in plain.record["config"]
    assert plain.controllers["dwt-bem"].max_step == 60.0


def test_feature_curves_run_the_online_correction_by_default(one_thread):
    kw = dict(mesh="kidney", scenes=1, max_iterations=1, progress=False)
    run = run_benchmark(modality="curve2d", **kw)
    assert run.controllers["dwt-bem"].model_update == "broyden"
    law = run_benchmark(modality="curve2d", servo_options={"model_update": "none"}, **kw)
    assert law.controllers["dwt-bem"].model_update == "none"
    assert bench._servo_defaults("curve3d", 0.0, 60)["model_update"] == "broyden"
    for modality in ("contour", "surface"):  # (the paper's law)
        assert bench._servo_defaults(modality, 0.0, 60)["model_update"] == "none"


def test_bad_servo_options():
    with pytest.raises(ShapeError, match="servo_options: unknown ShapeServo keywords.*gian"):
        run_benchmark(scenes=1, servo_options={"gian": 2.0}, progress=False)
    # (nu is a ShapeServo keyword: the message named it unknown and pointed to nu_model,
    # which had no command-line flag)
    with pytest.raises(ShapeError, match=r"servo_options: \['nu'\] are set by the benchmark"
                                         r".*--nu-model"):
        run_benchmark(scenes=1, servo_options={"nu": 0.3}, progress=False)
    with pytest.raises(ShapeError, match="servo_options: expected a mapping"):
        run_benchmark(scenes=1, servo_options=[("gain", 2.0)], progress=False)


def test_slab_model_runs_the_surface_row_per_model(one_thread, tmp_path):
    spec = importlib.util.spec_from_file_location("slab_model", ROOT / "benchmarks" / "slab_model.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    assert module.main(["--scenes", "1", "--seeds", "0", "--rows", "surface", "--models",
                        "fixed_shallow", "--out", str(tmp_path)]) == 0
    record = json.loads((tmp_path / "slab_model.json").read_text())
    (result,) = record["results"]
    assert result["model"] == "fixed_shallow" and len(result["final_errors"]) == 1
    assert 0.0 <= result["success_rate"] <= 1.0 and result["final_error_mean"] > 0
    md = (tmp_path / "slab_model.md").read_text()
    assert "| surface | 0 | fixed_shallow (slab_underside=fixed, gripper_depth=0.25) |" in md
    with pytest.raises(SystemExit):
        module.main(["--models", "thick", "--out", str(tmp_path)])


@pytest.mark.gpu
@pytest.mark.parametrize("modality, options", [
    ("contour", {"rotation": 10.0}),  # the targets' rotation: drawn on the CPU
    ("contour", {"robot": "psm"}),
    ("curve3d", {}),
    ("surface", {}),
    # every baseline on the GPU too (each modality it takes)
    ("contour", {"methods": ("fft", "dwt-jac", "online-fem")}),
    ("surface", {"methods": ("dwt-jac", "online-fem")}),
])
def test_run_benchmark_on_cuda_follows_the_cpu_run(modality, options):
    """`dwtbem bench --device cuda`: the controllers and the plant on the GPU, the camera on
    the CPU. Its first control step raised before (the camera's z axis and the failed-scene
    mask were CPU tensors meeting cuda commands; rotated targets mixed the devices too)."""
    if not torch.cuda.is_available():
        pytest.skip("no CUDA device")
    kw = dict(mesh="kidney", modality=modality, scenes=2, max_iterations=3, progress=False,
              **options)
    gpu = run_benchmark(device="cuda", **kw).record
    cpu = run_benchmark(device="cpu", **kw).record
    for g, c in zip(gpu["episodes"], cpu["episodes"], strict=True):
        # (other reduction orders: the online nu may end a search bracket apart)
        assert g["final_error"] == pytest.approx(c["final_error"], rel=1e-3, abs=1e-6)


@pytest.mark.parametrize("modality", ["contour", "curve2d", "curve3d", "surface"])
def test_controllers_make_no_tensor_on_the_default_device(modality, monkeypatch, one_thread):
    """Every method's control step keeps to its inputs' device: run under a `meta` default
    device, a tensor made without ``device=`` lands there and any mix with the CPU inputs
    raises. (The bug class behind `dwtbem bench --device cuda` failing on its first step;
    a GPU-free stand-in for the cuda test above.)"""
    from torch_dwtbem.bench import make_controller
    from torch_dwtbem.sim import Scene, TetMesh, default_mesh_path
    from torch_dwtbem.sim.feedback import Feedback
    from torch_dwtbem.sim.scenarios import _controller_call

    real = torch.as_tensor

    def as_tensor(x, *args, **kwargs):  # a tensor as it is (the mode would move it)
        return x if isinstance(x, torch.Tensor) and not args and not kwargs else real(
            x, *args, **kwargs)

    mesh = TetMesh.load(default_mesh_path("kidney"))
    for method in bench.METHODS:
        if method == "fft" and modality == "surface":
            continue
        scene = Scene(mesh, "linear", batch_size=2)
        feedback = Feedback(mesh, modality, 2)
        feedback.place_occluders(scene.nodes)
        moved = scene.move_grippers(
            torch.full((2, scene.num_grippers, 3), 0.005, dtype=torch.float64)).clone()
        target = feedback.observe(moved, truth=True)
        scene.reset()
        current = feedback.observe(scene.nodes)
        points = feedback.gripper_points(scene.gripper_positions)
        controller = make_controller(method, modality=modality, scene=scene, feedback=feedback,
                                     target_nodes=moved)
        want = _controller_call(controller, current, target, points, scene)[0]
        with monkeypatch.context() as m:
            m.setattr(torch, "as_tensor", as_tensor)
            for _ in range(5):  # past the data-driven baselines' exploration moves
                with torch.device("meta"):
                    got = _controller_call(controller, current, target, points, scene)[0]
        got = getattr(got, "linear", got)
        assert got.device.type == "cpu", method
        assert getattr(want, "linear", want).shape == got.shape, method


def test_observation_noise_is_seeded_recorded_and_the_same_for_every_method(one_thread):
    kw = dict(mesh="kidney", modality="contour", scenes=2, max_iterations=3, progress=False)
    noisy = run_benchmark(methods=("dwt-bem", "fft"), pixel_noise=1.0, **kw)
    assert noisy.record["config"]["pixel_noise"] == 1.0
    assert "depth_noise" not in noisy.record["config"]
    clean = run_benchmark(methods=("dwt-bem",), **kw)
    assert "pixel_noise" not in clean.record["config"]  # noise-free records keep their config
    again = run_benchmark(methods=("fft", "dwt-bem"), pixel_noise=1.0, **kw)
    for m in ("dwt-bem", "fft"):  # the same noise whichever method runs first
        a, b = noisy.logs[m], again.logs[m]
        torch.testing.assert_close(a.error, b.error, rtol=0, atol=0)
    assert not torch.equal(noisy.logs["dwt-bem"].error[1:], clean.logs["dwt-bem"].error[1:])
    with pytest.raises(ShapeError, match="pixel_noise"):
        run_benchmark(methods=("dwt-bem",), pixel_noise=-1.0, **kw)


def test_occlusion_views_draws_each_scene_with_the_requested_share_hidden(tmp_path, capsys):
    """benchmarks/occlusion_views.py: the band hides the requested share of each rest outline
    (the benchmark's instruments), one line per scene, and the figure is written."""
    spec = importlib.util.spec_from_file_location(
        "occlusion_views", ROOT / "benchmarks" / "occlusion_views.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    assert module.main(["--scenes", "2", "--out", str(tmp_path)]) == 0
    lines = [ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("scene")]
    assert len(lines) == 2
    for ln in lines:
        hidden = float(ln.split(":")[1].split("%")[0])
        assert 35.0 <= hidden <= 45.0, ln
        assert "of 3 grippers outside" in ln
    assert (tmp_path / "occlusion_views.png").stat().st_size > 1000


def test_results_script_keeps_quick_runs_away_from_the_published_records(tmp_path):
    """Found by a CLI user's audit: `results.py --scenes 2` overwrote docs/results/<row>.json
    and rebuilt results.md under a command that still said --scenes 20."""
    import shutil
    import subprocess
    import sys

    script = ROOT / "benchmarks" / "results.py"
    published = (ROOT / "docs" / "results" / "contour.json").read_bytes()
    quick = subprocess.run([sys.executable, str(script), "--rows", "contour", "--scenes", "2"],
                           capture_output=True, text=True, cwd=tmp_path)
    assert quick.returncode == 2 and "pass --out DIR" in quick.stderr
    assert (ROOT / "docs" / "results" / "contour.json").read_bytes() == published
    # another folder: its own page, the settings in the commands, unpaired rows named
    for name in ("contour", "correction_contour"):
        for ext in ("json", "md", "png"):
            shutil.copy(ROOT / "docs" / "results" / f"{name}.{ext}", tmp_path)
    rec = json.loads((tmp_path / "correction_contour.json").read_text())
    rec["config"]["scenes"] = 2
    (tmp_path / "correction_contour.json").write_text(json.dumps(rec))
    out = subprocess.run([sys.executable, str(script), "--markdown-only", "--out", str(tmp_path),
                          "--scenes", "2", "--max-iters", "3"], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    page = (tmp_path / "results.md").read_text()
    assert "run with 2 scenes and at most 3 iterations" in page
    assert f"--scenes 2 --max-iters 3 --seed 0 --threads 1 --json {tmp_path}/contour.json" in page
    assert "| correction_contour | contour |" in page and "not paired" in page
    assert "![contour](contour.png)" in page
