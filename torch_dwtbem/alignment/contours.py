"""Closed contours: cyclic shift, rotation and scale through the FFT correlation, coarse to
fine, with sub-sample Newton refinement (:func:`align_contours`)."""

from __future__ import annotations

import torch
from torch import Tensor

from .._checks import (
    ShapeError,
    check_flag,
    check_number,
    check_scenes,
    check_shape,
)
from ._common import (
    Transform,
    _block_mean,
    _check_pair,
    _check_search_options,
    _corr,
    _levels_for,
    _require_mass,
    _rot2,
    _weights,
)
from .cyclic import _fourier_shift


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
        >>> import math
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
    _check_pair(current, target)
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
