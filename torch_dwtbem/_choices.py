"""The benchmark's method and feedback-modality names, in a module without imports, so that
the command line can build its parser (``dwtbem --help``) without loading torch."""

from __future__ import annotations

#: controllers of ``dwtbem bench`` (torch_dwtbem.bench)
METHODS: tuple[str, ...] = ("dwt-bem", "fft", "dwt-jac", "online-fem")
#: feedback the servo sees (torch_dwtbem.sim.feedback)
MODALITIES: tuple[str, ...] = ("contour", "curve2d", "curve3d", "surface")
