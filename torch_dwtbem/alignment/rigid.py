"""Open curves, 3D curves and surfaces: similarity (Procrustes) and rigid (Kabsch) poses, and
the normalised cross-correlation."""

from __future__ import annotations

import torch
from torch import Tensor

from .._checks import (
    ShapeError,
    check_finite,
    check_flag,
    check_scenes,
    check_shape,
)
from ._common import Transform, _check_pair, _last_sum, _require_mass, _rot2, _weights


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
    _check_pair(current, target)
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
