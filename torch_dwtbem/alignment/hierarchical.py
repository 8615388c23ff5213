"""Signal level: :func:`align` of two ShapeSignals (contours through :func:`align_contours`,
curves and surfaces through Procrustes / Kabsch) and its module twin :class:`Aligner`."""

from __future__ import annotations

import dataclasses

import torch
from torch import Tensor, nn

from .._checks import (
    ShapeError,
    check_flag,
    check_number,
    check_scenes,
    check_shape,
    check_solver_dtype,
)
from ..signals._common import _check_finite_cheap
from ._common import _block_mean, _channel_sum, _check_search_options, _levels_for, _require_mass
from .contours import align_contours
from .cyclic import _cyclic_correspondence, _fourier_shift, _shift_mask
from .rigid import _ncc, _similarity, ncc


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
