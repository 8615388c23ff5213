"""Cyclic correspondence of closed contours: band-limited fractional shifts, the FFT
correlation of the shift, and shifted masks."""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import Tensor

from .._checks import (
    ShapeError,
    as_scalar,
    as_tensor_argument,
    check_finite,
    check_number,
    check_scenes,
    check_shape,
    check_solver_dtype,
)
from ..signals._common import _derived
from ._common import _arange, _channel_sum, _neighbours, _omega, _require_mass, _weights


def fourier_shift(x: Tensor, shift: Tensor, *, order: int = 0) -> Tensor:
    """Band-limited cyclic fractional shift: ``out[..., n] = x[..., n + shift]``.

    Exact for signals band-limited below the Nyquist frequency (the Nyquist bin is treated
    as a real cosine, so real inputs stay real). ``order`` > 0 returns the ``order``-th
    derivative with respect to ``shift``.

    Args:
        x: (B, C, N) real.
        shift: (B,) samples (any real value; cast to x's dtype and device).
        order: derivative order (0, 1, 2).

    Returns:
        (B, C, N).

    Example:
        >>> x = torch.randn(2, 2, 16, dtype=torch.float64)
        >>> torch.allclose(fourier_shift(x, torch.tensor([3.0, -1.0], dtype=x.dtype))[0],
        ...                x[0].roll(-3, -1))
        True
    """
    sizes = _check_samples(x, "x")
    shift = _check_shifts(shift, x, sizes["B"])
    if isinstance(order, bool) or order not in (0, 1, 2):
        raise ShapeError(f"order: expected 0, 1 or 2, got {order!r}")
    return _fourier_shift(x, shift, order=order)


def _fourier_shift(x: Tensor, shift: Tensor, *, order: int = 0) -> Tensor:
    """:func:`fourier_shift` without its input checks (for checked signals)."""
    n = x.shape[-1]
    spec = torch.fft.rfft(x, dim=-1)
    omega = _omega(n, x.dtype, x.device)  # (F,)
    angle = omega * shift[:, None]
    phase = torch.polar(torch.ones_like(angle), angle)  # (B, F)
    if order:
        phase = phase * (1j * omega) ** order
    return torch.fft.irfft(spec * phase[:, None, :], n=n, dim=-1)


def cyclic_correspondence(
    current: Tensor, target: Tensor, weights: Tensor | None = None,
    target_weights: Tensor | None = None, *, max_angle: float | None = None, centre: bool = True,
) -> tuple[Tensor, Tensor]:
    """Cyclic shift matching two closed contours, with the rotation between them bounded.

    ``max_angle=None``: the shift minimising the weighted mean squared distance
    ``D(s) = sum_n w |current[n + s] - target[n]|^2 / sum_n w`` with no rotation removed (the
    benchmark's "best cyclic shift only" error). ``max_angle=a``: the shift maximising the
    complex correlation ``rho(k) = sum_n w conj(target[n]) current[n + k]`` of the centred
    outlines projected onto rotations within ``[-a, a]`` (``|rho|`` when ``|arg rho| <= a``,
    else ``|rho| cos(|arg rho| - a)``): ``a = pi`` is :func:`align_contours`'
    rotation-invariant search, a smaller ``a`` never matches a nearly symmetric outline half
    a turn round while still following rigid rotations up to ``a``. All integer shifts by FFT
    correlations, then a parabola through the three best scores for the sub-sample part.

    Args:
        current, target: (B, C, N) closed contours (C = 2 for ``max_angle``).
        weights: (B, N) weights of current's samples (they move with the shift), or None.
        target_weights: (B, N) weights of the target's samples, or None.
        max_angle: largest rotation [rad] between the outlines, or None (see above).
        centre: remove the centroids (of the masks' overlap at each shift) first.

    Returns:
        shift (B,) fractional samples (``current[n + shift]`` matches ``target[n]``) and
        the weighted RMS distance (B,) at the best integer shift (rotation kept).
    """
    sizes = _check_samples(current, "current")
    _check_samples(target, "target", sizes)
    B, N = sizes["B"], sizes["N"]
    weights = None if weights is None else _weights(weights, current, (B, N), "weights")
    target_weights = None if target_weights is None else _weights(
        target_weights, current, (B, N), "target_weights")
    for w, name in ((weights, "weights"), (target_weights, "target_weights")):
        if w is not None:
            _require_mass(w, name)
    if max_angle is not None:
        max_angle = as_scalar(max_angle)
        check_number(max_angle, "max_angle", "None or a number > 0 [rad]", lambda v: v > 0)
    return _cyclic_correspondence(current, target, weights, target_weights,
                                  max_angle=max_angle, centre=bool(centre), rms=True)


def _check_samples(x, name: str, like: dict | None = None) -> dict:
    """Sampled closed contours (B, C, N) as the cyclic functions take them: a float32/64
    tensor with B >= 1 and finite values, of ``like``'s sizes when given (the sizes of the
    first argument), N >= 4; returns the sizes."""
    sizes = check_shape(x, ["B", "C", "N"], name, bind=like)
    if sizes["N"] < 4:  # (also what channels-last (B, N, 2) contours look like)
        raise ShapeError(f"{name}: expected (B, C, N) with N >= 4 samples along the last "
                         f"dim (channels first), got {tuple(x.shape)}")
    check_scenes(x, name)
    check_solver_dtype(x, name)
    check_finite(x, name)
    return sizes


def _check_shifts(shift, like: Tensor, B: int) -> Tensor:
    """Per-scene shifts (B,) as a finite tensor of ``like``'s dtype and device (arrays and
    lists converted)."""
    if isinstance(shift, (np.ndarray, list, tuple)):
        shift = as_tensor_argument(shift, "shift", f"a real tensor (B,) = ({B},)")
    if not isinstance(shift, Tensor) or shift.is_complex() or shift.dtype == torch.bool:
        raise ShapeError(f"shift: expected a real tensor (B,) = ({B},), got "
                         f"{type(shift).__name__ if not isinstance(shift, Tensor) else shift.dtype}")
    if tuple(shift.shape) != (B,):
        raise ShapeError(f"shift: expected (B,) = ({B},), got {tuple(shift.shape)}")
    shift = shift.to(device=like.device, dtype=like.dtype if like.is_floating_point()
                     else torch.float64)
    check_finite(shift, "shift")
    return shift


def _cyclic_correspondence(current: Tensor, target: Tensor, weights, target_weights, *,
                           max_angle: float | None, centre: bool, rms: bool):
    """:func:`cyclic_correspondence`; ``rms=False`` returns (shift, None) (the alignment
    does not use the distance)."""
    B, C, N = current.shape
    if max_angle is not None and C != 2:
        raise ShapeError(f"current: expected (B, 2, N) with max_angle, got {tuple(current.shape)}")
    wc = torch.ones(B, N, dtype=current.dtype, device=current.device) if weights is None \
        else weights.to(current)  # (dtype and device: a CPU mask met a CUDA signal)

    # every sum runs over the overlap of the two masks at shift k: cyclic correlations
    # r[k] = sum_n a[n + k] b[n] = irfft(A conj(B)); one batched rfft per side
    fa = torch.fft.rfft(torch.cat([wc[:, None], wc[:, None] * current,
                                   (wc * _channel_sum(current**2))[:, None]], 1), dim=-1)

    def target_spectrum():
        wt = torch.ones_like(wc) if target_weights is None else target_weights.to(wc)
        fb = torch.fft.rfft(torch.cat([wt[:, None], wt[:, None] * target,
                                       (wt * _channel_sum(target**2))[:, None]], 1), dim=-1)
        if not fb.requires_grad:
            # conj(fb) in place (the sign of the imaginary parts: the same values as
            # .conj(), whose lazy conjugate bit would be resolved by a copy in every product)
            torch.view_as_real(fb)[..., 1].neg_()
        return fb

    # (a servo's target, and so its spectrum, is the same every control step)
    tw = (target,) if target_weights is None else (target, target_weights)
    fb = _derived(("cyclic_target_spectrum", wc.dtype, N, target_weights is None), tw,
                  target_spectrum)
    # the spectra products of every needed pair (a, b) of channels, grouped as broadcast
    # products of channel ranges (no gathers of complex channels):
    # (0..C+1, 0), (0, 1..C+1), (1 + c, 1 + c), and for max_angle (1, 2), (2, 1)
    factors = [(fa, fb[:, :1]), (fa[:, :1], fb[:, 1:]), (fa[:, 1:1 + C], fb[:, 1:1 + C])]
    if max_angle is not None:
        factors += [(fa[:, 1:2], fb[:, 2:3]), (fa[:, 2:3], fb[:, 1:2])]
    if fa.requires_grad or fb.requires_grad:
        # (fb holds conj(fb) unless it requires grad)
        spec = torch.cat([a * (b.conj() if fb.requires_grad else b) for a, b in factors], 1)
    else:
        # (fb holds conj(fb) already) the products written into one buffer (a
        # concatenation of complex tensors is slow)
        spec = fa.new_empty(B, sum(max(a.shape[1], b.shape[1]) for a, b in factors), fa.shape[-1])
        at = 0
        for a, b in factors:
            n = max(a.shape[1], b.shape[1])
            torch.mul(a, b, out=spec[:, at:at + n])
            at += n
    r = torch.fft.irfft(spec, n=N, dim=-1)  # (B, 3 C + 3 [+ 2], N)
    sw = r[:, 0]
    safe = sw.clamp_min(1e-12 * float(N))
    # the C channels as (B, C, N) slices: one op per term instead of one per channel (the
    # channel sums are written out: a sum over a dim of 2 or 3 is a slow strided reduction)
    sc = r[:, 1:1 + C]  # sum w c
    ecc = r[:, 1 + C]  # sum w |c|^2
    st = r[:, 2 + C:2 + 2 * C]  # sum w t
    ett = r[:, 2 + 2 * C]
    cross = r[:, 3 + 2 * C:3 + 3 * C]
    if centre:  # centroids of the overlap at each shift (no bias from a hidden arc)
        cross = cross - sc * st / safe[:, None]
        ecc = ecc - _channel_sum(sc * sc) / safe
        ett = ett - _channel_sum(st * st) / safe
    real = _channel_sum(cross)
    enough = sw > 0.25 * sw.amax(-1, keepdim=True)
    D = None
    if max_angle is None:
        D = (ecc + ett - 2 * real) / safe
        score = torch.where(enough, -D, torch.full_like(D, -float("inf")))
    else:
        # Im sum conj(t) c = sum t_x c_y - t_y c_x (centred like the real part): pairs
        # (2, 1) - (1, 2)
        imag = r[:, 4 + 3 * C] - r[:, 3 + 3 * C]
        if centre:
            imag = imag - (sc[:, 1] * st[:, 0] - sc[:, 0] * st[:, 1]) / safe
        norm = torch.sqrt((ecc * ett).clamp_min(0)).clamp_min(1e-300)
        score = torch.where(enough, _bounded_score(real, imag, float(max_angle)) / norm,
                            torch.full_like(real, -float("inf")))
    shift, k = _peak(score, current.dtype)
    if not rms:
        return shift, None
    if D is None:  # the distance at the best shift only (the same terms as D[k])
        Dk = (ecc.gather(1, k) + ett.gather(1, k) - 2 * real.gather(1, k)) / safe.gather(1, k)
    else:
        Dk = D.gather(1, k)
    return shift, torch.sqrt(Dk[:, 0].clamp_min(0))


def _bounded_score(real: Tensor, imag: Tensor, max_angle: float) -> Tensor:
    """``|rho| cos(max(|arg rho| - a, 0))`` of ``rho = real + i imag`` (any shape).

    Written without the angle: ``|arg rho| <= a`` is ``real >= |rho| cos a`` (cos falls on
    [0, pi]) and ``|rho| cos(|arg rho| - a) = real cos a + |imag| sin a``: inside the cone
    exactly ``|rho|`` as before, outside the same up to rounding as through atan2 and cos
    (the two branches agree on the boundary); two fewer transcendental passes. For
    ``a`` outside [0, pi] the angle form (an excess beyond pi counts as pi).
    """
    mag = torch.sqrt(real**2 + imag**2)
    if not 0 <= max_angle <= math.pi:
        excess = (torch.atan2(imag, real).abs() - max_angle).clamp_min(0)
        return mag * torch.cos(excess.clamp(max=torch.pi))
    ca, sa = math.cos(max_angle), math.sin(max_angle)
    return torch.where(real >= mag * ca, mag, real * ca + imag.abs() * sa)


def _peak(score: Tensor, dtype: torch.dtype) -> tuple[Tensor, Tensor]:
    """Best cyclic shift of scores (B, N): the integer argmax plus a parabola through it and
    its two neighbours (within half a sample); returns the shift (B,) and the argmax (B, 1)."""
    N = score.shape[-1]
    k = score.argmax(-1, keepdim=True)  # (B, 1)
    # the best score and its two neighbours in one gather
    three = score.gather(1, torch.remainder(k + _neighbours(k.device), N))
    sm, s0, sp = three[:, 0], three[:, 1], three[:, 2]
    curv = sm - 2 * s0 + sp
    ok = torch.isfinite(curv) & (curv < 0)
    frac = torch.where(ok, 0.5 * (sm - sp) / torch.where(ok, curv, -1.0), 0.0)
    shift = k[:, 0].to(dtype) + frac.clamp(-0.5, 0.5)
    return shift, k


def shift_mask(mask: Tensor, shift: Tensor, *, eps: float = 1e-6) -> Tensor:
    """Shift an observation mask like :func:`fourier_shift` shifts values.

    ``out[n]`` is observed only if both samples that ``n + shift`` falls between were
    (just ``mask[n + shift]`` when the shift is an integer within ``eps``).

    Args:
        mask: (B, N) bool.
        shift: (B,) samples.

    Returns:
        (B, N) bool.
    """
    check_shape(mask, ["B", "N"], "mask")
    check_scenes(mask, "mask")
    if mask.dtype != torch.bool:
        raise ShapeError(f"mask: expected a bool tensor, got {mask.dtype}")
    return _shift_mask(mask, _check_shifts(shift, mask, mask.shape[0]), eps=eps)


def _shift_mask(mask: Tensor, shift: Tensor, *, eps: float = 1e-6) -> Tensor:
    """:func:`shift_mask` without its input checks."""
    b, n = mask.shape
    s = shift.detach().to(torch.float64)
    k = torch.floor(s + eps)
    frac = s - k
    idx = (_arange(n, mask.device)[None, :] + k.to(torch.int64)[:, None]) % n
    lo = mask.gather(1, idx)
    hi = lo.roll(-1, 1)  # mask[(idx + 1) % n]: idx[j + 1] = (idx[j] + 1) % n
    integer = (frac.abs() <= eps)[:, None]
    return lo & (hi | integer)
