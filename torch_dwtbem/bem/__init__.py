"""Boundary element model: Kelvin kernels, boundaries, quadrature, assembly and A(nu)."""

from .boundary import Boundary
from .fill import gap_fill_operator
from .kernels import (
    KelvinDisplacement,
    KelvinTraction,
    effective_nu,
    kelvin_displacement,
    kelvin_displacement_gradient,
    kelvin_displacement_gradient_parts,
    kelvin_displacement_parts,
    kelvin_traction,
    kelvin_traction_gradient,
    kelvin_traction_gradient_parts,
    kelvin_traction_parts,
)
from .model import BEM, jacobian_parts, local_rotation
from .parts import JacobianParts

__all__ = [
    "BEM",
    "Boundary",
    "JacobianParts",
    "gap_fill_operator",
    "jacobian_parts",
    "local_rotation",
    "KelvinDisplacement",
    "KelvinTraction",
    "effective_nu",
    "kelvin_displacement",
    "kelvin_displacement_gradient",
    "kelvin_displacement_gradient_parts",
    "kelvin_displacement_parts",
    "kelvin_traction",
    "kelvin_traction_gradient",
    "kelvin_traction_gradient_parts",
    "kelvin_traction_parts",
]
