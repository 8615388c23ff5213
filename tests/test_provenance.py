"""The environment recorded with benchmark results."""

from __future__ import annotations

import json
import subprocess

import numpy as np
import pytest
import torch

import torch_dwtbem
import torch_dwtbem.provenance as prov


def _head(cwd) -> str | None:
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], cwd=cwd, capture_output=True,
                             text=True, check=False)
    except OSError:
        return None
    return out.stdout.strip() if out.returncode == 0 else None


def test_provenance_names_the_code_and_the_libraries():
    p = prov.provenance()
    assert p["torch_dwtbem"] == torch_dwtbem.__version__
    assert p["torch"] == torch.__version__ and p["numpy"] == np.__version__
    assert p["torch_threads"] == torch.get_num_threads() and p["cpu_count"] >= 1
    assert p["started_utc"].endswith("+00:00")
    # the checkout's HEAD where the package lives in one (None for an installed wheel)
    head = _head(prov._PACKAGE_DIR)
    assert p["git_commit"] == head
    assert (p["git_dirty"] is None) == (head is None)
    json.dumps(p)  # JSON-ready as it is


def test_provenance_outside_a_checkout_has_no_commit(tmp_path, monkeypatch):
    monkeypatch.setattr(prov, "_PACKAGE_DIR", tmp_path)
    if _head(tmp_path) is not None:
        pytest.skip("the temporary directory lies inside a git repository")
    p = prov.provenance()
    assert p["git_commit"] is None and p["git_dirty"] is None
    assert p["torch"] == torch.__version__


def test_dirty_means_the_package_changed_not_the_results(tmp_path, monkeypatch):
    # a checkout of its own: a package folder and a results file, committed
    def git(*args):
        subprocess.run(["git", *args], cwd=tmp_path, check=True, capture_output=True)

    pkg, results = tmp_path / "torch_dwtbem", tmp_path / "docs" / "results.json"
    pkg.mkdir()
    results.parent.mkdir()
    (pkg / "__init__.py").write_text("x = 1\n")
    results.write_text("{}")
    try:
        git("init", "-q")
        git("add", ".")
        git("-c", "user.name=t", "-c", "user.email=t@t", "-c", "commit.gpgsign=false",
            "commit", "-qm", "init")
    except (OSError, subprocess.CalledProcessError):
        pytest.skip("git cannot make a repository here")
    monkeypatch.setattr(prov, "_PACKAGE_DIR", pkg)
    p = prov.provenance()
    assert p["git_commit"] == _head(tmp_path) and p["git_dirty"] is False
    results.write_text('{"row": 1}')  # a benchmark wrote its result: still clean
    assert prov.provenance()["git_dirty"] is False
    (pkg / "new.py").write_text("y = 2\n")  # a new module changes the code
    assert prov.provenance()["git_dirty"] is True
    # a copy of the package that this repository does not track (an install inside someone
    # else's checkout, e.g. a venv in a project) names no commit
    stray = tmp_path / "venv" / "torch_dwtbem"
    stray.mkdir(parents=True)
    (stray / "__init__.py").write_text("x = 1\n")
    monkeypatch.setattr(prov, "_PACKAGE_DIR", stray)
    p = prov.provenance()
    assert p["git_commit"] is None and p["git_dirty"] is None
