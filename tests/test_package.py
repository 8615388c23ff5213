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
