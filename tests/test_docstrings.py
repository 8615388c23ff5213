"""Every docstring example in the package runs and prints what it says (``torch`` is given,
as the examples assume it; anything else they import themselves)."""

import doctest
import importlib
import pkgutil

import pytest
import torch

import torch_dwtbem

MODULES = sorted(m.name for m in pkgutil.walk_packages(torch_dwtbem.__path__, "torch_dwtbem.")
                 if not m.name.endswith("__main__"))


def test_the_package_has_examples():
    finder = doctest.DocTestFinder()
    examples = sum(len(t.examples) for m in MODULES for t in finder.find(importlib.import_module(m)))
    assert examples > 30


@pytest.mark.parametrize("name", MODULES)
def test_docstring_examples(name, one_thread):
    module = importlib.import_module(name)
    result = doctest.testmod(module, extraglobs={"torch": torch}, report=True,
                             optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE)
    assert result.failed == 0, f"{name}: {result.failed} of {result.attempted} examples failed"
