import subprocess
import sys

import pytest

import torch_dwtbem
from torch_dwtbem._checks import ShapeError, check_shape


def test_cli_help_runs():
    out = subprocess.run([sys.executable, "-m", "torch_dwtbem", "--help"],
                         capture_output=True, text=True, check=True)
    assert "demo" in out.stdout


def test_unknown_public_name_raises():
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        torch_dwtbem.nope  # noqa: B018


def test_check_shape_binds_and_reports():
    import torch

    sizes = check_shape(torch.zeros(4, 10, 2), ["B", "N", 2], "points")
    assert sizes == {"B": 4, "N": 10}
    with pytest.raises(ShapeError, match=r"points: expected \(4, 10, 2\), got \(4, 10, 3\)"):
        check_shape(torch.zeros(4, 10, 3), ["B", "N", 2], "points")
    with pytest.raises(ShapeError, match="x: expected a torch.Tensor, got list"):
        check_shape([1, 2], ["N"], "x")
    with pytest.raises(ShapeError, match=r"d: expected \(5, 2\|3\), got \(5, 4\)"):
        check_shape(torch.zeros(5, 4), ["N", "2|3"], "d")


# modules split into packages (session 19) keep their import paths: every name of each
# module's __all__ resolves, and is the object its new home defines
_SPLIT = {
    "torch_dwtbem.robot": ("urdf", "kinematics", "frames", "simulated", "dvrk"),
    "torch_dwtbem.sim.camera": ("pinhole", "occluders", "render", "observe", "sensor"),
    "torch_dwtbem.alignment": ("_common", "cyclic", "contours", "rigid", "hierarchical"),
    "torch_dwtbem.estimation": ("fit", "online"),
    "torch_dwtbem.signals": ("resample", "fill", "shape_signal"),
}


@pytest.mark.parametrize("name", sorted(_SPLIT))
def test_split_modules_keep_their_public_names(name):
    import importlib

    module = importlib.import_module(name)
    homes = [importlib.import_module(f"{name}.{sub}") for sub in _SPLIT[name]]
    assert module.__all__, name
    missing = object()
    for public in module.__all__:
        obj = getattr(module, public)
        owners = [h for h in homes if getattr(h, public, missing) is obj]
        assert obj is not None and owners, f"{name}.{public} is defined in none of {_SPLIT[name]}"


def test_contract_names_resolve_from_their_documented_modules():
    """The names architecture.md's contract calls, from the modules it names."""
    from torch_dwtbem import BEM, ShapeSignal, haar_dwt1d  # noqa: F401
    from torch_dwtbem.bem import Boundary  # noqa: F401
    from torch_dwtbem.perception import contour_from_mask  # noqa: F401
    from torch_dwtbem.robot import PSM
    from torch_dwtbem.sim import Scene, TetMesh  # noqa: F401

    assert callable(PSM.from_urdf) and callable(PSM.servo_cv)
