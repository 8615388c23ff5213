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
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import numpy as np
import torch
from torch import Tensor, nn

from ._checks import (
    ShapeError,
    as_scalar,
    as_tensor_argument,
    check_finite,
    check_flag,
    check_number,
    check_scenes,
    check_shape,
    check_solver_dtype,
)
from .signals import _check_finite_cheap, _derived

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


class Transform(NamedTuple):
    """A similarity transform mapping current onto target (see the module docstring).

    Attributes:
        rotation: (B, d, d) proper rotation.
        translation: (B, d).
        scale: (B,) (1 where scale is not estimated).
        shift: (B,) fractional cyclic shift in samples (0 for open curves and surfaces).
        angle: (B,) rotation angle in radians for d = 2, in (-pi, pi]; 0 for d = 3.
        residual: (B,) weighted RMS of ``target - (scale R current[n + shift] + translation)``.
        correlation: (B,) similarity in [0, 1]: |complex NCC| at the optimum for contours,
            the weighted NCC of the transformed current against the target otherwise.
    """

    rotation: Tensor
    translation: Tensor
    scale: Tensor
    shift: Tensor
    angle: Tensor
    residual: Tensor
    correlation: Tensor


# ----------------------------------------------------------------------------------------
# helpers


def _weights(weights, like: Tensor, shape: tuple[int, ...], name: str) -> Tensor:
    """Validate weights of ``shape`` (None -> ones) and return them as ``like``'s dtype."""
    if weights is None:
        return torch.ones(shape, dtype=like.dtype, device=like.device)
    if not isinstance(weights, Tensor):
        weights = torch.as_tensor(weights)
    if tuple(weights.shape) != tuple(shape):
        raise ShapeError(f"{name}: expected {tuple(shape)}, got {tuple(weights.shape)}")
    w = weights.to(device=like.device, dtype=like.dtype)
    check_finite(w, name)
    if not w.is_meta and bool((w < 0).any()):
        raise ShapeError(f"{name}: expected non-negative weights, got negative values")
    return w


def _require_mass(w: Tensor, name: str, minimum: float = 0.0) -> None:
    """Raise if some scene's weights (B, ...) sum to <= minimum (all masked); meta tensors
    have no values to check."""
    if w.is_meta:
        return
    mass = w.reshape(w.shape[0], -1).sum(-1)
    bad = mass <= minimum
    if bool(bad.any()):
        idx = torch.nonzero(bad).flatten().tolist()
        raise ShapeError(
            f"{name}: expected some observed (non-zero weight) samples in every scene, "
            f"got all masked (or fewer than needed) in scene(s) {idx}"
        )


def _rot2(angle: Tensor) -> Tensor:
    c, s = torch.cos(angle), torch.sin(angle)
    return torch.stack([torch.stack([c, -s], -1), torch.stack([s, c], -1)], -2)


def _block_mean(x: Tensor, factor: int) -> Tensor:
    """(..., N) -> (..., N / factor) block means (the Haar approximation nodes)."""
    if factor == 1:
        return x
    return x.reshape(*x.shape[:-1], x.shape[-1] // factor, factor).mean(-1)


def _corr(u: Tensor, v: Tensor) -> Tensor:
    """Cyclic correlation over the last dim: C[k] = sum_n conj(u[n]) v[n + k]."""
    return torch.fft.ifft(torch.fft.fft(u).conj() * torch.fft.fft(v))


_OMEGA_CACHE: dict = {}
_ARANGE_CACHE: dict = {}


def _omega(n: int, dtype: torch.dtype, device: torch.device) -> Tensor:
    """The rfft bin frequencies ``2 pi f / n`` (F,) (cached per size, dtype and device; a
    size-only constant, never written to)."""
    key = (n, dtype, device)
    omega = _OMEGA_CACHE.get(key)
    if omega is None:
        with torch.inference_mode(False):  # a normal tensor, usable by autograd later
            f = torch.arange(n // 2 + 1, device=device, dtype=dtype)
            omega = _OMEGA_CACHE[key] = (2.0 * math.pi / n) * f
    return omega


def _arange(n: int, device: torch.device) -> Tensor:
    """``torch.arange(n)`` (int64), cached per size and device (never written to)."""
    key = (n, device)
    ar = _ARANGE_CACHE.get(key)
    if ar is None:
        with torch.inference_mode(False):
            ar = _ARANGE_CACHE[key] = torch.arange(n, device=device)
    return ar


def _levels_for(n: int, levels: int, min_size: int = 8) -> int:
    """Largest j <= levels with n divisible by 2**j and n / 2**j >= min_size."""
    j = 0
    while j < levels and n % (2 ** (j + 1)) == 0 and n // 2 ** (j + 1) >= min_size:
        j += 1
    return j


_NEIGHBOURS: dict = {}


def _neighbours(device: torch.device) -> Tensor:
    """The offsets [[-1, 0, 1]] (int64) on ``device`` (cached, never written to)."""
    t = _NEIGHBOURS.get(device)
    if t is None:
        with torch.inference_mode(False):
            t = _NEIGHBOURS[device] = torch.tensor([[-1, 0, 1]], device=device)
    return t


def _last_sum(x: Tensor) -> Tensor:
    """(..., d) -> (...): ``x.sum(-1)`` over a small last dim, written out (same values)."""
    out = x[..., 0]
    for c in range(1, x.shape[-1]):
        out = out + x[..., c]
    return out


def _channel_sum(x: Tensor) -> Tensor:
    """(B, C, N) -> (B, N): the sum over a small channel dim written out (the same values
    as ``x.sum(1)``, whose strided reduction over 2 or 3 entries is slow)."""
    out = x[:, 0]
    for c in range(1, x.shape[1]):
        out = out + x[:, c]
    return out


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


# ----------------------------------------------------------------------------------------
# closed contours


def _shift_scores(zc: Tensor, wc: Tensor, zt: Tensor, wt: Tensor, min_overlap: float) -> Tensor:
    """|centred weighted NCC|^2 of target vs current shifted by k, for every k: (B, N).

    The weight of sample n under shift k is wt[n] * wc[n + k]; centroids and norms are those
    of the overlap (all terms are cyclic correlations, so one FFT each).
    """
    w = _corr(wt, wc).real
    st = _corr((wt * zt).conj(), wc.to(zt.dtype))  # sum wt zt[n] wc[n+k]
    sc = _corr(wt.to(zc.dtype), wc * zc)  # sum wt[n] (wc zc)[n+k]
    p = _corr(wt * zt, wc * zc).conj()  # sum w zt[n] conj(zc[n+k])
    qt = _corr(wt * zt.abs() ** 2, wc).real
    qc = _corr(wt, wc * zc.abs() ** 2).real
    tiny = torch.finfo(w.dtype).tiny
    wsafe = w.clamp_min(tiny)
    pc = p - st * sc.conj() / wsafe
    qtc = (qt - st.abs() ** 2 / wsafe).clamp_min(0)
    qcc = (qc - sc.abs() ** 2 / wsafe).clamp_min(0)
    score = pc.abs() ** 2 / (qtc * qcc).clamp_min(tiny)
    valid = w >= min_overlap * w.amax(-1, keepdim=True)
    return torch.where(valid, score, torch.full_like(score, -1.0))


def _complex(x: Tensor) -> Tensor:
    """(B, 2, N) real -> (B, N) complex x + iy."""
    return torch.complex(x[:, 0], x[:, 1])


def _newton_terms(xc: Tensor, s: Tensor, w: Tensor, a: Tensor):
    """F(s) = |P|^2 / Q and its first two derivatives in s (see _refine)."""
    wsum = w.sum(-1, keepdim=True)

    def centred(order):
        y = _complex(_fourier_shift(xc, s, order=order))
        return y - (w * y).sum(-1, keepdim=True) / wsum

    y0, y1, y2 = centred(0), centred(1), centred(2)
    p0 = (w * y0.conj() * a).sum(-1)
    p1 = (w * y1.conj() * a).sum(-1)
    p2 = (w * y2.conj() * a).sum(-1)
    q0 = (w * y0.abs() ** 2).sum(-1)
    q1 = 2 * (w * (y0.conj() * y1).real).sum(-1)
    q2 = 2 * (w * (y1.abs() ** 2 + (y0.conj() * y2).real)).sum(-1)
    g0 = p0.abs() ** 2
    g1 = 2 * (p0.conj() * p1).real
    g2 = 2 * (p1.abs() ** 2 + (p0.conj() * p2).real)
    q0 = q0.clamp_min(torch.finfo(q0.dtype).tiny)
    f1 = g1 / q0 - g0 * q1 / q0**2
    f2 = g2 / q0 - 2 * g1 * q1 / q0**2 - g0 * q2 / q0**2 + 2 * g0 * q1**2 / q0**3
    return f1, f2


def _refine(xc: Tensor, xt: Tensor, w: Tensor, k: Tensor, iterations: int) -> Tensor:
    """Sub-sample shift maximising F(s) = |P(s)|^2 / Q(s) near the integer shift k.

    P = sum w conj(y~) a, Q = sum w |y~|^2, y = current shifted by s (Fourier), a = target,
    both centred with the fixed weights w. F is the part of the weighted similarity-Procrustes
    fit that depends on s (residual = |a|^2 - F), so this is Gauss-Newton-free exact Newton on
    the least-squares fit, with the rotation and scale solved in closed form at every s.
    The last step is taken with autograd on, so the returned shift carries the
    implicit-function derivative with respect to the inputs.
    """
    a_full = _complex(xt)
    a = a_full - (w * a_full).sum(-1, keepdim=True) / w.sum(-1, keepdim=True)
    lo, hi = k - 1.0, k + 1.0
    with torch.no_grad():
        xd, ad, wd = xc.detach(), a.detach(), w.detach()
        s = k.clone()
        for _ in range(iterations):
            f1, f2 = _newton_terms(xd, s, wd, ad)
            newton = -f1 / torch.where(f2 < 0, f2, -torch.ones_like(f2))
            step = torch.where(f2 < 0, newton, 0.25 * torch.sign(f1))
            s = torch.minimum(torch.maximum(s + step.clamp(-0.5, 0.5), lo), hi)
    if not (torch.is_grad_enabled() and (xc.requires_grad or xt.requires_grad or w.requires_grad)):
        return s
    f1, f2 = _newton_terms(xc, s, w, a)
    step = torch.where(f2 < 0, -f1 / torch.where(f2 < 0, f2, -torch.ones_like(f2)),
                       torch.zeros_like(f1))
    return s + step - step.detach()  # value s, derivative of one Newton step (IFT)


def align_contours(
    current: Tensor,
    target: Tensor,
    weights: Tensor | None = None,
    *,
    target_weights: Tensor | None = None,
    levels: int = 3,
    refine: bool = True,
    allow_scale: bool = True,
    min_overlap: float = 0.5,
    iterations: int = 8,
) -> Transform:
    """Cyclic shift, rotation, scale and translation mapping a closed contour onto another.

    For every cyclic shift k the complex NCC
    ``rho(k) = sum w conj(z_c[n+k]) z_t[n] / (|z_c| |z_t|)`` (z = x + iy, both centred on the
    overlap, w[n] = target_weights[n] * weights[n + k]) is computed by FFT. The search runs on
    the block means of 2**levels samples (the Haar approximation), then at each finer level
    within +-1 coarser sample, then (``refine``) the shift is refined to a fraction of a sample
    by Newton steps through Fourier interpolation, the rotation and scale being solved in closed
    form (weighted complex Procrustes) at every shift (method.md section 4).

    Args:
        current: (B, N, 2) samples of the current contour (same orientation as target).
        target: (B, N, 2) samples of the target contour.
        weights: (B, N) non-negative weights of the *current* samples (the observation mask,
            moving with the shift); None = all ones.
        target_weights: (B, N) weights of the target's samples; None = all ones.
        levels: coarse-to-fine levels (capped so that N / 2**levels >= 8 and divides N).
        refine: sub-sample refinement of the shift (else an integer shift).
        allow_scale: estimate the Procrustes scale (else scale = 1, rotation only).
        min_overlap: shifts whose overlap weight is below this fraction of the best overlap
            are not considered.
        iterations: Newton iterations of the refinement.

    Returns:
        :class:`Transform` with ``target[n] ~= scale R current[n + shift] + translation``;
        ``shift`` in [0, N) (up to the refinement's +-1), ``correlation`` = |rho| at the optimum.
        Rotation, scale, translation are differentiable in the inputs; so is ``shift`` through
        the implicit function theorem when ``refine``.

    Raises:
        ShapeError: wrong shapes, non-finite values, negative or all-zero weights.

    Example:
        >>> t = torch.linspace(0, 2 * math.pi, 65, dtype=torch.float64)[:-1]
        >>> tgt = torch.stack([100 * t.cos() + 20 * (3 * t).cos(), 60 * t.sin()], -1)[None]
        >>> cur = tgt.roll(5, 1) * 0.9
        >>> res = align_contours(cur, tgt)
        >>> round(res.shift.item(), 3), round(res.scale.item(), 3)
        (5.0, 1.111)
    """
    sizes = check_shape(current, ["B", "N", 2], "current")
    check_shape(target, ["B", "N", 2], "target", bind=sizes)
    check_scenes(current, "current")
    _check_search_options(levels, min_overlap)
    check_flag(refine, "refine")
    check_flag(allow_scale, "allow_scale")
    check_number(iterations, "iterations", "an int >= 0", lambda v: v >= 0, integer=True)
    check_solver_dtype(current, "current")
    if current.dtype != target.dtype:
        raise ShapeError(
            f"target: expected floating tensors of one dtype, got {current.dtype} and {target.dtype}"
        )
    check_finite(current, "current")
    check_finite(target, "target")
    b, n = sizes["B"], sizes["N"]
    if n < 4:
        raise ShapeError(f"current: expected at least 4 samples, got {n}")
    wc = _weights(weights, current, (b, n), "weights")
    wt = _weights(target_weights, current, (b, n), "target_weights")
    _require_mass(wc, "weights")
    _require_mass(wt, "target_weights")

    xc = current.transpose(1, 2)  # (B, 2, N)
    xt = target.transpose(1, 2)
    with torch.no_grad():
        zc, zt = _complex(xc), _complex(xt)
        zc = zc - (wc * zc).sum(-1, keepdim=True) / wc.sum(-1, keepdim=True)
        zt = zt - (wt * zt).sum(-1, keepdim=True) / wt.sum(-1, keepdim=True)
        top = _levels_for(n, levels)
        k = None
        for j in range(top, -1, -1):
            f = 2**j
            score = _shift_scores(
                _block_mean(zc, f), _block_mean(wc, f), _block_mean(zt, f), _block_mean(wt, f),
                min_overlap,
            )
            if k is None:
                k = score.argmax(-1)
            else:
                cand = (2 * k[:, None] + torch.arange(-2, 3, device=k.device)) % (n // f)
                k = cand.gather(1, score.gather(1, cand).argmax(-1, keepdim=True)).squeeze(1)
        if bool((score.gather(1, k[:, None]) < 0).any()):
            raise ShapeError("weights: expected overlapping observed samples, got none")
        kf = k.to(current.dtype)
        idx = (torch.arange(n, device=k.device)[None, :] + k[:, None]) % n
        w = wt * wc.gather(1, idx)  # overlap weights at the integer shift
    # the similarity needs two overlapping samples (one gave scale 0 and a collapsed
    # outline, where the bounded search refused)
    _require_mass((w > 0).to(w.dtype), "weights (overlap of current and target)", minimum=1.0)
    # gradients flow to the weights too when they require grad
    if (weights is not None and weights.requires_grad) or (
        target_weights is not None and target_weights.requires_grad
    ):
        w = wt * wc.gather(1, idx)
    s = _refine(xc, xt, w, kf, iterations) if refine else kf

    y = _complex(_fourier_shift(xc, s)) if refine else _complex(xc.gather(
        2, idx[:, None, :].expand(-1, 2, -1)))
    zt_raw = _complex(xt)
    wsum = w.sum(-1)
    mc = (w * y).sum(-1) / wsum
    mt = (w * zt_raw).sum(-1) / wsum
    yc, ac = y - mc[:, None], zt_raw - mt[:, None]
    p = (w * yc.conj() * ac).sum(-1)
    q = (w * yc.abs() ** 2).sum(-1).clamp_min(torch.finfo(current.dtype).tiny)
    qa = (w * ac.abs() ** 2).sum(-1).clamp_min(torch.finfo(current.dtype).tiny)
    angle = torch.angle(p)
    scale = p.abs() / q if allow_scale else torch.ones_like(q)
    c = torch.polar(scale, angle)
    t = mt - c * mc
    resid = ac - c[:, None] * yc
    residual = torch.sqrt((w * resid.abs() ** 2).sum(-1) / wsum)
    corr = (p.abs() / torch.sqrt(q * qa)).clamp(0, 1)
    shift = torch.remainder(s, float(n))
    return Transform(
        rotation=_rot2(angle),
        translation=torch.stack([t.real, t.imag], -1),
        scale=scale,
        shift=shift,
        angle=angle,
        residual=residual,
        correlation=corr,
    )


# ----------------------------------------------------------------------------------------
# open curves, 3D curves, surfaces


def _similarity(
    current: Tensor, target: Tensor, weights, *, allow_scale: bool, name: str,
    checked: bool = False, stats: bool = True,
) -> Transform:
    """Weighted Umeyama/Kabsch fit ``target ~= s R current + t`` on flattened points.

    ``checked``: internal callers whose (B, N, d) inputs and (B, N) weights in {0, 1} come
    from validated signals skip the validation (the too-few-points check stays).
    ``stats=False`` leaves ``residual`` and ``correlation`` as None (not needed there).
    """
    if checked:
        return _similarity_fit(current, target, weights, allow_scale, stats, binary=True)
    for x, arg in ((current, "current"), (target, "target")):
        if not isinstance(x, Tensor):
            raise ShapeError(f"{arg}: expected a torch.Tensor, got {type(x).__name__}")
        if x.dim() and x.shape[0] == 0:
            check_scenes(x, arg)
    if current.dim() == 4:  # (B, H, W, d) organised grids
        check_shape(current, ["B", "H", "W", "2|3"], "current")
        check_shape(target, list(current.shape), "target")
        if weights is not None:
            check_shape(torch.as_tensor(weights), list(current.shape[:3]), "weights")
            weights = torch.as_tensor(weights).reshape(current.shape[0], -1)
        current = current.reshape(current.shape[0], -1, current.shape[-1])
        target = target.reshape(target.shape[0], -1, target.shape[-1])
    sizes = check_shape(current, ["B", "N", "2|3"], "current")
    check_shape(target, ["B", "N", sizes.get("2|3", current.shape[-1])], "target", bind=sizes)
    check_solver_dtype(current, "current")
    if current.dtype != target.dtype:
        raise ShapeError(
            f"target: expected floating tensors of one dtype, got {current.dtype} and {target.dtype}"
        )
    check_finite(current, "current")
    check_finite(target, "target")
    b, n, d = current.shape
    w = _weights(weights, current, (b, n), "weights")
    return _similarity_fit(current, target, w, allow_scale, stats)


def _similarity_fit(current: Tensor, target: Tensor, w: Tensor, allow_scale: bool,
                    stats: bool, binary: bool = False) -> Transform:
    """The fit of :func:`_similarity` on (B, N, d) points and (B, N) weights (no checks;
    ``binary``: the weights are 0 or 1, so their sum counts the non-zero ones)."""
    d = current.shape[-1]
    wsum = w.sum(-1)
    # a similarity in d dims needs at least d non-degenerate points
    if not binary:
        _require_mass((w > 0).to(w.dtype), "weights", minimum=float(d - 1))
    elif bool((wsum <= float(d - 1)).any()):
        _require_mass(w, "weights", minimum=float(d - 1))  # raises, naming the scenes
    w3 = w[..., None]
    mc = (w3 * current).sum(1) / wsum[:, None]
    mt = (w3 * target).sum(1) / wsum[:, None]
    xc, xt = current - mc[:, None], target - mt[:, None]
    cov = (w3 * xt).transpose(1, 2) @ xc / wsum[:, None, None]  # (B, d, d)
    if d == 2:
        # closed form (no SVD): with cov = [[a, b], [c, e]] the proper rotation by th
        # maximises tr(R^T cov) = (a + e) cos th + (c - b) sin th, so th = atan2(c - b, a + e),
        # and the maximum sqrt((a + e)^2 + (c - b)^2) = s1 + sign(det cov) s2 is the sum of
        # the singular values with the reflection fix (|M|_F^2 + 2 det M = (s1 +- s2)^2).
        # The same rotation and scale as the SVD route up to rounding (cov = 0: th = 0, R = I)
        cos_part = cov[:, 0, 0] + cov[:, 1, 1]
        sin_part = cov[:, 1, 0] - cov[:, 0, 1]
        angle = torch.atan2(sin_part, cos_part)
        rot = _rot2(angle)
        strength = torch.sqrt(cos_part**2 + sin_part**2)
    else:
        u, sv, vh = torch.linalg.svd(cov)
        det = torch.linalg.det(u @ vh)
        fix = torch.ones_like(sv)
        fix[:, -1] = torch.sign(det) + (det == 0).to(det.dtype)
        rot = u @ (fix[..., None] * vh)
        strength = (sv * fix).sum(-1)
        angle = torch.zeros_like(wsum)
    var_c = (w * _last_sum(xc**2)).sum(-1) / wsum
    if allow_scale:
        scale = strength / var_c.clamp_min(torch.finfo(current.dtype).tiny)
    else:
        scale = torch.ones_like(wsum)
    trans = mt - scale[:, None] * (rot @ mc[..., None]).squeeze(-1)
    if not stats:
        return Transform(rot, trans, scale, torch.zeros_like(wsum), angle, None, None)
    moved = scale[:, None, None] * xc @ rot.transpose(1, 2)
    resid = xt - moved
    residual = torch.sqrt((w * (resid**2).sum(-1)).sum(-1) / wsum)
    var_t = (w * (xt**2).sum(-1)).sum(-1) / wsum
    inner = (w * (moved * xt).sum(-1)).sum(-1) / wsum
    var_m = (w * (moved**2).sum(-1)).sum(-1) / wsum
    tiny = torch.finfo(current.dtype).tiny
    corr = inner / torch.sqrt((var_m * var_t).clamp_min(tiny))
    return Transform(rot, trans, scale, torch.zeros_like(wsum), angle, residual, corr)


def procrustes(
    current: Tensor, target: Tensor, weights: Tensor | None = None, *, allow_scale: bool = True
) -> Transform:
    """Weighted similarity Procrustes (Umeyama) for corresponding points: no cyclic shift.

    Minimises ``sum_n w_n |target[n] - (s R current[n] + t)|^2`` over proper rotations R,
    s > 0 (``allow_scale``; else s = 1) and t, via the SVD of the weighted cross-covariance
    with the reflection (det) fix.

    Args:
        current: (B, N, d) or (B, H, W, d), d = 2 or 3.
        target: same shape as current.
        weights: (B, N) or (B, H, W) non-negative (observation masks' product); None = ones.
        allow_scale: estimate the scale.

    Returns:
        :class:`Transform` (shift = 0; angle for d = 2, 0 for d = 3).

    Raises:
        ShapeError: wrong shapes, non-finite values, too few non-zero weights in a scene.

    Example:
        >>> x = torch.randn(2, 20, 3, dtype=torch.float64)
        >>> res = procrustes(x, 2 * x + 1)
        >>> torch.allclose(res.scale, torch.full((2,), 2.0, dtype=x.dtype))
        True
    """
    check_flag(allow_scale, "allow_scale")
    return _similarity(current, target, weights, allow_scale=allow_scale, name="procrustes")


def kabsch(current: Tensor, target: Tensor, weights: Tensor | None = None) -> Transform:
    """Weighted rigid (Kabsch) fit ``target ~= R current + t`` (scale 1); see :func:`procrustes`.

    Args:
        current: (B, N, d) or organised (B, H, W, d), d = 2 or 3.
        target: same shape.
        weights: (B, N) or (B, H, W); None = ones.

    Returns:
        :class:`Transform` with scale = 1.
    """
    return _similarity(current, target, weights, allow_scale=False, name="kabsch")


def ncc(a: Tensor, b: Tensor, weights: Tensor | None = None) -> Tensor:
    """Weighted normalised cross-correlation of zero-mean (per channel) point sets.

    ``sum w <a~, b~> / sqrt(sum w |a~|^2 sum w |b~|^2)`` with a~ = a - weighted mean.
    1 for identical inputs (up to translation and positive scale); 0 if one is constant.

    Args:
        a: (B, N, C) or (B, H, W, C), e.g. Haar approximation nodes.
        b: same shape.
        weights: (B, N) or (B, H, W); None = ones.

    Returns:
        (B,) in [-1, 1].
    """
    if not isinstance(a, Tensor) or not isinstance(b, Tensor) or a.shape != b.shape:
        raise ShapeError(
            f"b: expected the shape of a {tuple(getattr(a, 'shape', ()))}, "
            f"got {tuple(getattr(b, 'shape', ()))}"
        )
    if a.dim() < 3:
        raise ShapeError(f"a: expected (B, N, C) or (B, H, W, C), got {tuple(a.shape)}")
    check_scenes(a, "a")
    check_finite(a, "a")
    check_finite(b, "b")
    bsz, c = a.shape[0], a.shape[-1]
    a2, b2 = a.reshape(bsz, -1, c), b.reshape(bsz, -1, c)
    if weights is not None:
        weights = torch.as_tensor(weights)
        if tuple(weights.shape) == tuple(a.shape[:-1]):
            weights = weights.reshape(bsz, -1)
    w = _weights(weights, a2, tuple(a2.shape[:2]), "weights")
    _require_mass(w, "weights")
    return _ncc(a2, b2, w)


def _ncc(a2: Tensor, b2: Tensor, w: Tensor) -> Tensor:
    """:func:`ncc` of (B, N, C) point sets with (B, N) weights of positive mass (no checks)."""
    wsum = w.sum(-1, keepdim=True)
    a2 = a2 - (w[..., None] * a2).sum(1, keepdim=True) / wsum[..., None]
    b2 = b2 - (w[..., None] * b2).sum(1, keepdim=True) / wsum[..., None]
    num = (w[..., None] * a2 * b2).sum((1, 2))
    den = torch.sqrt((w[..., None] * a2**2).sum((1, 2)) * (w[..., None] * b2**2).sum((1, 2)))
    return num / den.clamp_min(torch.finfo(a2.dtype).tiny)


# ----------------------------------------------------------------------------------------
# signal level


@dataclasses.dataclass(frozen=True)
class Alignment:
    """Result of :func:`align`: ``target[n] ~= scale R current[n + shift] + translation``.

    Attributes:
        shift: (B,) fractional cyclic shift in samples (contours; 0 otherwise).
        angle: (B,) in-plane rotation in radians (2D; 0 for 3D).
        rotation: (B, d, d).
        scale: (B,) (1 unless estimated).
        translation: (B, d).
        ncc: (B,) NCC of the zero-mean Haar approximation nodes (level ``levels``) of
            ``aligned`` and ``target``, weighted by the observed fraction of both.
        residual: (B,) weighted RMS distance between aligned and target samples (px or m).
        aligned: ShapeSignal, the current signal resampled (fractional cyclic shift for
            contours) and moved into the target's frame; its mask shifted the same way and
            its completeness recomputed relative to the target's domain.
    """

    shift: Tensor
    angle: Tensor
    rotation: Tensor
    scale: Tensor
    translation: Tensor
    ncc: Tensor
    residual: Tensor
    aligned: object


def _replace(signal, **changes):
    if dataclasses.is_dataclass(signal):
        return dataclasses.replace(signal, **changes)
    fields = dict(values=signal.values, mask=signal.mask, completeness=signal.completeness,
                  kind=signal.kind)
    fields.update(changes)
    return type(signal)(**fields)


def _check_signals(current, target) -> None:
    for name, sig in (("current", current), ("target", target)):
        for attr in ("values", "mask", "kind"):
            if not hasattr(sig, attr):
                raise ShapeError(f"{name}: expected a ShapeSignal, got {type(sig).__name__}")
    if current.kind != target.kind:
        raise ShapeError(
            f"target: expected the modality of current ({current.kind!r}), got {target.kind!r}"
        )
    if current.kind not in ("contour", "curve", "surface"):
        raise ShapeError(
            f"current.kind: expected 'contour', 'curve' or 'surface', got {current.kind!r}"
        )
    if tuple(current.values.shape) != tuple(target.values.shape):
        raise ShapeError(
            f"target.values: expected the shape of current.values "
            f"{tuple(current.values.shape)}, got {tuple(target.values.shape)}"
        )
    check_solver_dtype(current.values, "current.values")
    check_scenes(current.values, "current.values")
    if current.kind == "surface":
        check_shape(current.values, ["B", 3, "H", "W"], "current.values")
    else:
        check_shape(current.values, ["B", "2|3", "N"], "current.values")
        if current.kind == "contour" and current.values.shape[1] != 2:
            raise ShapeError(
                f"current.values: expected (B, 2, N) for a contour, got "
                f"{tuple(current.values.shape)}"
            )
    if current.values.dtype != target.values.dtype:
        raise ShapeError(
            f"target.values: expected dtype {current.values.dtype}, got {target.values.dtype}"
        )
    for name, sig in (("current", current), ("target", target)):
        _check_finite_cheap(sig.values, f"{name}.values")
        if tuple(sig.mask.shape) != (sig.values.shape[0], *sig.values.shape[2:]):
            raise ShapeError(
                f"{name}.mask: expected {(sig.values.shape[0], *sig.values.shape[2:])}, "
                f"got {tuple(sig.mask.shape)}"
            )


def _approx_ncc(aligned: Tensor, target: Tensor, weights: Tensor, levels: int) -> Tensor:
    """NCC of block means (Haar approximation nodes) of (B, C, N) or (B, C, H, W) values;
    the weights' mass was checked (block means keep it positive), the values are finite."""
    if aligned.dim() == 3:
        f = 2 ** _levels_for(aligned.shape[-1], levels, min_size=2)
        a, t, w = _block_mean(aligned, f), _block_mean(target, f), _block_mean(weights, f)
        return _ncc(a.transpose(1, 2), t.transpose(1, 2), w)
    h, wd = aligned.shape[-2:]
    f = 2 ** min(_levels_for(h, levels, 2), _levels_for(wd, levels, 2))

    def pool(x):
        return torch.nn.functional.avg_pool2d(x, f) if f > 1 else x

    a, t = pool(aligned), pool(target)
    w = pool(weights[:, None])[:, 0]
    return ncc(a.permute(0, 2, 3, 1), t.permute(0, 2, 3, 1), w)


def align(
    current,
    target,
    *,
    levels: int = 3,
    refine: bool = True,
    allow_scale: bool | None = None,
    min_overlap: float = 0.5,
    max_angle: float | None = None,
) -> Alignment:
    """Align a current ShapeSignal onto a target one of the same modality (method.md section 4).

    Contours: cyclic shift + rotation + scale (:func:`align_contours`, weights = the two
    masks). Curves (2D/3D): masked similarity Procrustes on corresponding samples. Surfaces:
    masked Kabsch/Procrustes on the organised grid.

    Args:
        current: ShapeSignal, values (B, C, N) or (B, 3, H, W), mask (B, N) / (B, H, W).
        target: ShapeSignal of the same kind and shape.
        levels: coarse-to-fine levels of the contour search and the level of the reported NCC.
        refine: sub-sample shift refinement (contours).
        allow_scale: estimate a scale; None = True for 2D (image-space scale is motion along
            the viewing axis) and False for 3D (metric data: a scale is deformation).
        min_overlap: see :func:`align_contours`.
        max_angle: contours: None (default) searches every rotation (:func:`align_contours`);
            a bound [rad] takes the cyclic shift from :func:`cyclic_correspondence` with the
            rotation limited to it (a nearly symmetric outline is then never matched half a
            turn round), then fits the similarity on those correspondences.

    Returns:
        :class:`Alignment`.

    Raises:
        ShapeError: mismatched modalities or sizes, non-finite values, all-masked scenes.
    """
    _check_search_options(levels, min_overlap)
    check_flag(refine, "refine")
    check_flag(allow_scale, "allow_scale", allow_none=True)
    if max_angle is not None:
        check_number(max_angle, "max_angle", "None or a number > 0 [rad]", lambda v: v > 0)
    return _align(current, target, levels=levels, refine=refine, allow_scale=allow_scale,
                  min_overlap=min_overlap, max_angle=max_angle)[0]


def _check_search_options(levels, min_overlap) -> None:
    check_number(levels, "levels", "an int >= 0 (0: a search over every shift)", lambda v: v >= 0,
                 integer=True)
    check_number(min_overlap, "min_overlap", "a fraction in [0, 1]", lambda v: 0 <= v <= 1)


def _align(current, target, *, levels: int = 3, refine: bool = True,
           allow_scale: bool | None = None, min_overlap: float = 0.5,
           max_angle: float | None = None) -> tuple[Alignment, Tensor, Tensor]:
    """:func:`align`, also returning the current values shifted onto the target's samples
    (B, C, ...) and their shifted mask (B, ...) (before the similarity; the servo's
    correspondence, computed once)."""
    _check_signals(current, target)
    values, tvalues = current.values, target.values
    mc = current.mask.to(device=values.device, dtype=torch.bool)
    mt = target.mask.to(device=values.device, dtype=torch.bool)
    d = values.shape[1]
    scale_on = (d == 2) if allow_scale is None else bool(allow_scale)
    checked = False
    if current.kind == "contour" and max_angle is not None:
        shift, _ = _cyclic_correspondence(values, tvalues, mc, mt, max_angle=max_angle,
                                          centre=True, rms=False)
        moved = _fourier_shift(values, shift)
        mask = _shift_mask(mc, shift)
        both = (mask & mt).to(values.dtype)
        # (the fit refuses fewer than d observed pairs: the overlap's mass test below is
        # implied)
        tr = _similarity(moved.transpose(1, 2), tvalues.transpose(1, 2), both,
                         allow_scale=scale_on, name="align", checked=True, stats=False)
        tr = tr._replace(shift=shift)
        checked = True
    elif current.kind == "contour":
        tr = align_contours(
            values.transpose(1, 2), tvalues.transpose(1, 2), mc.to(values.dtype),
            target_weights=mt.to(values.dtype), levels=levels, refine=refine,
            allow_scale=scale_on, min_overlap=min_overlap,
        )
        moved = _fourier_shift(values, tr.shift)
        mask = _shift_mask(mc, tr.shift)
        both = mask & mt
    else:
        w = (mc & mt).to(values.dtype)
        if current.kind == "surface":
            pts = values.permute(0, 2, 3, 1)
            tpts = tvalues.permute(0, 2, 3, 1)
        else:
            pts, tpts = values.transpose(1, 2), tvalues.transpose(1, 2)
        tr = _similarity(pts, tpts, w, allow_scale=scale_on, name="align")
        moved, mask = values, mc
        both = mask & mt
    flat = moved.reshape(moved.shape[0], d, -1)
    out = tr.scale[:, None, None] * (tr.rotation @ flat) + tr.translation[..., None]
    out = out.reshape(moved.shape)
    if not checked:
        both = both.to(values.dtype)
        _require_mass(both, "mask (overlap of current and target)")
    score = _approx_ncc(out, tvalues, both, levels)
    diff = _channel_sum((out - tvalues) ** 2).reshape(both.shape)
    residual = torch.sqrt((both * diff).reshape(both.shape[0], -1).sum(-1)
                          / both.reshape(both.shape[0], -1).sum(-1))
    if callable(getattr(current, "completeness_relative_to", None)):
        # (the own-domain ratio of the shifted mask would be replaced right away)
        aligned = _replace(current, values=out, mask=mask, completeness=current.completeness)
        aligned = _replace(aligned, completeness=aligned.completeness_relative_to(target))
    else:
        completeness = mask.reshape(mask.shape[0], -1).to(values.dtype).mean(-1)
        aligned = _replace(current, values=out, mask=mask, completeness=completeness)
    alignment = Alignment(
        shift=tr.shift, angle=tr.angle, rotation=tr.rotation, scale=tr.scale,
        translation=tr.translation, ncc=score, residual=residual, aligned=aligned,
    )
    return alignment, moved, mask


class Aligner(nn.Module):
    """Module twin of :func:`align` (holds the options; no parameters).

    Example:
        >>> aligner = Aligner(levels=3)
        >>> aligner
        Aligner(levels=3, refine=True, allow_scale=None, min_overlap=0.5)
    """

    def __init__(
        self, *, levels: int = 3, refine: bool = True, allow_scale: bool | None = None,
        min_overlap: float = 0.5,
    ) -> None:
        super().__init__()
        self.levels, self.refine = levels, refine
        self.allow_scale, self.min_overlap = allow_scale, min_overlap

    def forward(self, current, target) -> Alignment:
        return align(current, target, levels=self.levels, refine=self.refine,
                     allow_scale=self.allow_scale, min_overlap=self.min_overlap)

    def extra_repr(self) -> str:
        return (f"levels={self.levels}, refine={self.refine}, allow_scale={self.allow_scale}, "
                f"min_overlap={self.min_overlap}")
