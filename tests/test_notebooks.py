"""The research notebooks: they execute top to bottom with small settings, and are stripped.

Each notebook runs in a fresh ``python3`` kernel (jupyter_client starts it with this
interpreter) with ``DWTBEM_NB_FAST=1``, which selects the notebooks' small settings; any
cell error fails the test with the cell's traceback. The committed files must carry no
outputs, execution counts or widget state, and must equal what ``notebooks/_build.py`` writes.
"""

from __future__ import annotations

import importlib.util
import os
import pathlib

import pytest

nbformat = pytest.importorskip("nbformat")

REPO = pathlib.Path(__file__).resolve().parents[1]
NOTEBOOK_DIR = REPO / "notebooks"
NOTEBOOKS = sorted(NOTEBOOK_DIR.glob("[0-9][0-9]_*.ipynb"))
EXPECTED = [
    "01_wavelet_shape_signals.ipynb",
    "02_bem_jacobian_and_poisson.ipynb",
    "03_contour_servoing.ipynb",
    "04_surface_servoing_occlusion.ipynb",
    "05_learning_pipeline.ipynb",
]


def test_all_notebooks_present():
    assert [p.name for p in NOTEBOOKS] == EXPECTED


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_notebook_is_stripped(path):
    nb = nbformat.read(path, as_version=4)
    nbformat.validate(nb)
    assert "widgets" not in nb.metadata
    for i, cell in enumerate(nb.cells):
        assert "widgets" not in cell.get("metadata", {}), f"cell {i}: widget state"
        if cell.cell_type == "code":
            assert cell.outputs == [], f"cell {i} has outputs"
            assert cell.execution_count is None, f"cell {i} has an execution count"


def test_notebooks_match_build_script(tmp_path):
    """The committed notebooks are what ``notebooks/_build.py`` generates (no hand edits)."""
    spec = importlib.util.spec_from_file_location("_nb_build", NOTEBOOK_DIR / "_build.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    for built in module.build(tmp_path):
        committed = NOTEBOOK_DIR / built.name
        assert nbformat.read(built, as_version=4) == nbformat.read(committed, as_version=4), (
            f"{built.name} differs from notebooks/_build.py: run python notebooks/_build.py")


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_notebook_executes(path, monkeypatch):
    nbclient = pytest.importorskip("nbclient")
    pytest.importorskip("ipykernel")
    monkeypatch.setenv("DWTBEM_NB_FAST", "1")
    monkeypatch.setenv("MPLBACKEND", "module://matplotlib_inline.backend_inline")
    # two cores shared by the kernel and the test process: keep BLAS/OpenMP to one thread
    monkeypatch.setenv("OMP_NUM_THREADS", os.environ.get("OMP_NUM_THREADS", "1"))
    nb = nbformat.read(path, as_version=4)
    client = nbclient.NotebookClient(nb, timeout=120, kernel_name="python3",
                                     resources={"metadata": {"path": str(NOTEBOOK_DIR)}})
    client.execute()  # raises CellExecutionError (with the traceback) on any failing cell
    errors = [o for c in nb.cells if c.cell_type == "code" for o in c.outputs
              if o.output_type == "error"]
    assert not errors
