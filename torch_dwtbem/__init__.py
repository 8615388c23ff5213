"""torch_dwtbem: wavelet shape servoing of soft tissue with a stiffness-free BEM model.

Public names are re-exported here and imported lazily (PEP 562), so that
``import torch_dwtbem`` stays light and optional heavy back-ends (OpenCV, kiss-icp,
pytorch-kinematics) load only when used.
"""

from __future__ import annotations

import importlib

__version__ = "0.1.0"

# public name -> submodule that defines it
_EXPORTS = {
    "ShapeError": "_checks",
    # wavelets
    "haar_dwt1d": "wavelets",
    "haar_idwt1d": "wavelets",
    "haar_dwt2d": "wavelets",
    "haar_idwt2d": "wavelets",
    "HaarDWT1d": "wavelets",
    "HaarIDWT1d": "wavelets",
    "HaarDWT2d": "wavelets",
    "HaarIDWT2d": "wavelets",
    "propagate_mask1d": "wavelets",
    "propagate_mask2d": "wavelets",
    # signals and descriptors
    "ShapeSignal": "signals",
    "WaveletShape": "descriptors",
    # alignment
    "Alignment": "alignment",
    "align": "alignment",
    # BEM
    "BEM": "bem",
    "Boundary": "bem",
    # control and estimation
    "ShapeServo": "servo",
    "ServoInfo": "servo",
    "PoissonEstimator": "estimation",
    # robot
    "PSM": "robot",
}

_SUBMODULES = {
    "alignment", "baselines", "bem", "cli", "descriptors", "estimation", "perception",
    "robot", "servo", "signals", "sim", "wavelets", "bench",
}

__all__ = sorted(_EXPORTS) + ["__version__"]


def __getattr__(name: str):
    if name in _EXPORTS:
        value = getattr(importlib.import_module(f".{_EXPORTS[name]}", __name__), name)
        globals()[name] = value
        return value
    if name in _SUBMODULES:
        return importlib.import_module(f".{name}", __name__)
    raise AttributeError(f"module 'torch_dwtbem' has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(__all__) | _SUBMODULES)
