"""torch_dwtbem.bench.run_benchmark: every method runs on the same scenes from the same start."""

from __future__ import annotations

import torch

import torch_dwtbem.bench as bench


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
