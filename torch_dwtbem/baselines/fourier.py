"""Fourier contour servoing (after Navarro-Alarcon and Liu, IEEE T-RO 2017/2018).

A closed contour sampled uniformly in arc length, c(s) = (x(s), y(s)), s in [0, L), is
represented by the coefficients of its truncated Fourier series

    x(s) = a_0 + sum_{k=1..K} a_k cos(2 pi k s / L) + b_k sin(2 pi k s / L)    (same for y)

and these 2 (2K + 1) numbers are the feature vector of a model-free controller whose
interaction Jacobian is explored and then updated by Broyden's rule
(:class:`~torch_dwtbem.baselines.jacobian.DataDrivenServo`). The coefficients are global:
a local dent changes all of them, and a rotation of the target mixes the x and y series,
which is what the DWT-BEM paper's comparison exploits.

Open curves are handled by even (mirror) extension, which makes the series a cosine
series over [0, 2L) without a jump at the ends (harmonic k of the extension is
cos(pi k s / L) on the curve).
"""

from __future__ import annotations

import math

import torch
from torch import nn

from .._checks import ShapeError, check_shape
from .jacobian import DataDrivenServo

__all__ = ["fourier_features", "fourier_reconstruct", "FourierFeatures", "FourierServo"]


def _check_harmonics(harmonics) -> int:
    if not isinstance(harmonics, int) or isinstance(harmonics, bool) or harmonics < 1:
        raise ShapeError(f"harmonics: expected an int >= 1, got {harmonics!r}")
    return harmonics


def fourier_features(values: torch.Tensor, harmonics: int) -> torch.Tensor:
    """Truncated Fourier series coefficients of closed, uniformly sampled signals.

    Sample n sits at s_n = n L / N. Per channel the layout is
    ``[a_0, a_1, ..., a_K, b_1, ..., b_K]`` (a_0 the mean), channels one after the other.

    Args:
        values: (B, C, N) samples of a closed curve (C = 2 for image contours), N > 2K.
        harmonics: K >= 1.

    Returns:
        (B, C * (2K + 1)) coefficients, in the units of ``values``.

    Raises:
        ShapeError: bad shape or too few samples for K harmonics (2K >= N would alias).

    Example:
        >>> s = torch.arange(16) * 2 * torch.pi / 16
        >>> x = torch.stack([3 + torch.cos(s), 2 * torch.sin(s)])[None]  # (1, 2, 16)
        >>> (fourier_features(x.double(), 2).view(2, 5).round(decimals=6) + 0.0).tolist()
        [[3.0, 1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 2.0, 0.0]]
    """
    s = check_shape(values, ["B", "C", "N"], "values")
    K = _check_harmonics(harmonics)
    if 2 * K >= s["N"]:
        raise ShapeError(
            f"values: expected more than 2 * harmonics = {2 * K} samples, got N = {s['N']}"
        )
    if not values.is_floating_point():
        raise ShapeError(f"values: expected a floating tensor, got {values.dtype}")
    spectrum = torch.fft.rfft(values, dim=-1)[..., : K + 1] / s["N"]
    a = 2 * spectrum.real
    a[..., 0] = spectrum.real[..., 0]
    b = -2 * spectrum.imag[..., 1:]
    return torch.cat([a, b], dim=-1).flatten(1)


def fourier_reconstruct(
    features: torch.Tensor, n_samples: int, *, channels: int = 2
) -> torch.Tensor:
    """Evaluate the truncated Fourier series at n uniformly spaced parameters.

    Inverse of :func:`fourier_features` for signals band-limited to K harmonics.

    Args:
        features: (B, channels * (2K + 1)) as returned by :func:`fourier_features`.
        n_samples: number of samples, at s_n = n L / n_samples.
        channels: C.

    Returns:
        (B, C, n_samples).
    """
    s = check_shape(features, ["B", "F"], "features")
    if not isinstance(n_samples, int) or n_samples < 1:
        raise ShapeError(f"n_samples: expected an int >= 1, got {n_samples!r}")
    per = s["F"] // channels if channels > 0 else 0
    if channels < 1 or s["F"] % channels or per % 2 == 0 or per < 3:
        raise ShapeError(
            f"features: expected (B, {channels} * (2K + 1)) with K >= 1, got {tuple(features.shape)}"
        )
    K = (per - 1) // 2
    c = features.view(s["B"], channels, per)
    a0, a, b = c[..., :1], c[..., 1: K + 1], c[..., K + 1:]
    t = torch.arange(n_samples, device=features.device, dtype=features.dtype)
    k = torch.arange(1, K + 1, device=features.device, dtype=features.dtype)
    phase = (2 * math.pi / n_samples) * k[:, None] * t[None, :]  # (K, n)
    return a0 + a @ torch.cos(phase) + b @ torch.sin(phase)


class FourierFeatures(nn.Module):
    """Module twin of :func:`fourier_features` (``mirror=True``: even extension for open curves).

    forward(values (B, C, N)) -> (B, C * (2K + 1)).
    """

    def __init__(self, harmonics: int = 6, *, mirror: bool = False) -> None:
        super().__init__()
        self.harmonics = _check_harmonics(harmonics)
        self.mirror = mirror

    def forward(self, values: torch.Tensor) -> torch.Tensor:
        if self.mirror:
            check_shape(values, ["B", "C", "N"], "values")
            # whole-sample symmetric extension, period 2N - 2: sample n sits at the
            # cosine-series parameter pi n / (N - 1)
            values = torch.cat([values, values.flip(-1)[..., 1:-1]], dim=-1)
        return fourier_features(values, self.harmonics)

    def extra_repr(self) -> str:
        return f"harmonics={self.harmonics}, mirror={self.mirror}"


class FourierServo(DataDrivenServo):
    """Fourier-descriptor shape servo: :class:`DataDrivenServo` on :func:`fourier_features`.

    Accepts ``"contour"`` signals (closed) and ``"curve"`` signals (mirror-extended); raises
    ShapeError on surfaces. Missing samples are used as the signal fills them in (the
    Fourier baseline has no notion of occlusion: one of its weaknesses).

    Args:
        harmonics: K, the number of harmonics (4 to 8 is typical).
        **options: :class:`DataDrivenServo` options (gain, exploration_steps,
            exploration_size, broyden_alpha, damping, max_step, min_motion, tolerance).

    Example:
        >>> servo = FourierServo(harmonics=6, gain=0.5, exploration_size=2.0, max_step=5.0)
    """

    def __init__(self, harmonics: int = 6, **options) -> None:
        self.harmonics = _check_harmonics(harmonics)
        super().__init__(self._signal_features, **options)
        self._contour = FourierFeatures(harmonics)
        self._curve = FourierFeatures(harmonics, mirror=True)

    def _signal_features(self, signal) -> torch.Tensor:
        if signal.kind == "contour":
            return self._contour(signal.values)
        if signal.kind == "curve":
            return self._curve(signal.values)
        raise ShapeError(
            f"signal.kind: expected 'contour' or 'curve' for Fourier features, got {signal.kind!r}"
        )

    def extra_repr(self) -> str:
        return f"harmonics={self.harmonics}, " + super().extra_repr()
