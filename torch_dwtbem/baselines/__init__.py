"""Baseline shape-servo controllers the paper compares DWT-BEM against.

- :class:`FourierServo`: Fourier contour descriptors + explored/Broyden Jacobian
  (Navarro-Alarcon and Liu, T-RO 2017).
- :class:`DWTJacServo`: the same data-driven controller on Haar wavelet features (ablation).
- :class:`OnlineFEMServo`: linear FEM re-solved each iteration for a finite-difference
  Jacobian (after Saghour et al., 2025).

All share the servo interface ``forward(current, target, gripper_points) -> (command, info)``
(``OnlineFEMServo`` also takes ``nodes=``) and return a :class:`BaselineInfo`.
"""

from __future__ import annotations

from ._common import BaselineInfo
from .fourier import FourierFeatures, FourierServo, fourier_features, fourier_reconstruct
from .jacobian import (
    DataDrivenServo,
    DWTJacServo,
    broyden_update,
    fit_jacobian,
    wavelet_features,
)
from .online_fem import (
    OnlineFEMServo,
    assemble_stiffness,
    gripper_responses,
    linear_tet_stiffness,
)

__all__ = [
    "BaselineInfo",
    "DWTJacServo",
    "DataDrivenServo",
    "FourierFeatures",
    "FourierServo",
    "OnlineFEMServo",
    "assemble_stiffness",
    "broyden_update",
    "fit_jacobian",
    "fourier_features",
    "fourier_reconstruct",
    "gripper_responses",
    "linear_tet_stiffness",
    "wavelet_features",
]
