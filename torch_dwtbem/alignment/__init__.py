"""Correspondence and similarity pose between a current and a target shape (method.md section 4).

Direction convention (used by every function here): the returned transform maps **current onto
target**::

    target[n] ~= scale * R @ current[n + shift] + translation

``current[n + shift]`` is a cyclic, possibly fractional, shift along the sample index (closed
contours only; ``shift = 0`` for open curves and surfaces) evaluated by band-limited (Fourier)
interpolation. ``R = [[cos a, -sin a], [sin a, cos a]]`` in 2D with ``a = angle``; a proper
rotation (det +1) in 3D. ``aligned`` in :class:`Alignment` is exactly the right-hand side: the
current signal resampled onto the target's correspondence and moved into the target's frame,
so ``target - aligned`` is the residual deformation that the servo acts on.

Tensor level: :func:`align_contours` (cyclic shift + rotation + scale through the FFT
correlation, coarse to fine, sub-sample Newton refinement), :func:`procrustes` (open curves,
similarity), :func:`kabsch` (rigid, 3D curves and surfaces), :func:`ncc`. Signal level:
:func:`align` and its module twin :class:`Aligner`.

Modules: :mod:`.cyclic` (fractional cyclic shifts and the FFT correspondence of contours),
:mod:`.contours` (:func:`align_contours`), :mod:`.rigid` (:func:`procrustes`, :func:`kabsch`,
:func:`ncc`), :mod:`.hierarchical` (:func:`align`, :class:`Aligner`); :mod:`._common` holds the
:class:`Transform` record and shared helpers.
"""

from ._common import Transform
from .contours import align_contours
from .cyclic import cyclic_correspondence, fourier_shift, shift_mask
from .hierarchical import Aligner, Alignment, align
from .rigid import kabsch, ncc, procrustes

__all__ = [
    "Alignment",
    "Aligner",
    "Transform",
    "align",
    "align_contours",
    "cyclic_correspondence",
    "fourier_shift",
    "kabsch",
    "ncc",
    "procrustes",
    "shift_mask",
]
