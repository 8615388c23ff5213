"""Wavelet shape descriptors: Haar coefficients with masks, boundary nodes, shape metrics.

A :class:`WaveletShape` is the Haar decomposition of a :class:`~torch_dwtbem.signals.ShapeSignal`
(method.md, sections 2-3): the coefficients in PyWavelets' order, the observed fraction of
every coefficient's support, the boundary nodes at any level Q (block means of ``2**Q``
samples) with their visibility, and two distances between corresponding shapes.

Conventions **(design)**:

- Masks are per coefficient *position* and shared by the channels (x, y[, z]): 1D masks are
  (B, n) for coefficients (B, C, n), 2D masks (B, h, w) for coefficients (B, C, h, w).
- :meth:`WaveletShape.distance` compares coefficients in the units of the signal (px or m):
  the level-j coefficients are scaled by ``2**(-j/2)`` (1D) or ``2**(-j)`` (2D), which turns
  the approximation into block means and a detail into half the difference of the two (or
  four) sub-block means. Per list entry ``l`` (``cA_J, cD_J, ..., cD_1``) it takes the masked
  RMS over positions of the Euclidean norm (over channels and, in 2D, the three bands) of the
  scaled difference, weighting each position by the product of both shapes' observed
  fractions; the result is ``sum_l weights[l] * rms_l``. Default weights
  ``[1, 1/2, 1/4, ..., 2**-J]``: the approximation (the coarse shape, the BEM nodes) counts
  fully and each finer detail level half as much as the coarser one, so fine-scale noise
  weighs least. With these weights a pure translation by t gives exactly ``|t|``.
- A list entry (or, for :meth:`WaveletShape.rms_distance`, a batch element) with no jointly
  observed position contributes 0 (not NaN). Gradients at zero distance are zero.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal

import torch
from torch import Tensor

from ._checks import ShapeError, check_shape
from .wavelets import (
    _as_levels,
    _dwt1d,
    _dwt1d_unchecked,
    _dwt2d,
    _idwt1d,
    _idwt2d,
    propagate_mask1d,
    propagate_mask2d,
)

__all__ = ["WaveletShape"]


def _safe_sqrt(x: Tensor) -> Tensor:
    # sqrt with a zero (sub)gradient at 0 instead of inf/NaN
    pos = x > 0
    return torch.where(pos, torch.sqrt(torch.where(pos, x, torch.ones_like(x))),
                       torch.zeros_like(x))


def _masked_mean(sq: Tensor, w: Tensor) -> Tensor:
    """sum(w * sq) / sum(w) over all but the batch dim; 0 where sum(w) == 0. -> (B,)"""
    num = (w * sq).flatten(1).sum(1)
    den = w.flatten(1).sum(1)
    ok = den > 0
    return torch.where(ok, num / torch.where(ok, den, torch.ones_like(den)), torch.zeros_like(num))


_TABLES: dict = {}


def _entry_tables(sizes: list[int], levels: int, dtype, device) -> tuple[Tensor, Tensor]:
    """Per-position scale ``2**(-j/2)`` (n,) and entry indicator (n, J + 1) of the 1D list
    layout ``[cA_J, cD_J, ..., cD_1]`` with the given sizes (cached; size-only constants,
    never written to)."""
    key = ("entries", tuple(sizes), levels, dtype, device)
    out = _TABLES.get(key)
    if out is None:
        return _make_entry_tables(key, sizes, levels, dtype, device)
    return out


def _make_entry_tables(key, sizes, levels, dtype, device) -> tuple[Tensor, Tensor]:
    with torch.inference_mode(False):  # normal tensors, usable by autograd later
        scales, rows = [], []
        for i, n in enumerate(sizes):
            j = levels if i == 0 else levels - i + 1
            scales.append(torch.full((n,), 2.0 ** (-0.5 * j), dtype=dtype))
            rows.append(torch.full((n,), i, dtype=torch.long))
        ind = torch.nn.functional.one_hot(torch.cat(rows), len(sizes)).to(dtype)
        out = _TABLES[key] = (torch.cat(scales).to(device), ind.to(device))
    return out


def _default_weights(levels: int, dtype, device) -> Tensor:
    """``0.5 ** arange(J + 1)`` (cached, never written to)."""
    key = ("weights", levels, dtype, device)
    w = _TABLES.get(key)
    if w is None:
        with torch.inference_mode(False):
            w = _TABLES[key] = 0.5 ** torch.arange(levels + 1, dtype=dtype, device=device)
    return w


@dataclass(frozen=True, eq=False)
class WaveletShape:
    """Haar wavelet descriptor of a shape signal (method.md, sections 2-3).

    Attributes:
        signal: the source signal (anything with ``.values``, ``.mask``, ``.kind``).
        levels: J.
        coeffs: 1D ``[cA_J, cD_J, ..., cD_1]``, each (B, C, N / 2**j); 2D
            ``[cA_J, Detail2d(cH_J, cV_J, cD_J), ..., Detail2d(cH_1, cV_1, cD_1)]``, each band
            (B, C, H / 2**j, W / 2**j); PyWavelets' order over ``signal.values``.
        masks: the same structure with the observed fraction in [0, 1] of each coefficient's
            support, without the channel dim: (B, N / 2**j) or (B, H / 2**j, W / 2**j).

    Example:
        >>> from types import SimpleNamespace
        >>> sig = SimpleNamespace(values=torch.randn(4, 2, 64), mask=torch.ones(4, 64, dtype=bool),
        ...                       kind="contour")
        >>> shape = WaveletShape.from_signal(sig, 3)
        >>> shape.nodes(3).shape, shape.node_mask(3).shape, shape.distance(shape).shape
        (torch.Size([4, 8, 2]), torch.Size([4, 8]), torch.Size([4]))
    """

    signal: Any
    levels: int
    coeffs: list
    masks: list

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_signal(cls, signal, levels: int, *,
                    path: Literal["auto", "conv", "slice"] = "auto") -> WaveletShape:
        """Decompose ``signal.values`` (B, C, N) or (B, C, H, W) with J = ``levels``.

        Args:
            signal: a ShapeSignal (or any object with ``values``, ``mask`` (bool (B, N) /
                (B, H, W), or None = fully observed) and ``kind``; "surface" means 2D).
            levels: J >= 1; N (or H and W) must be divisible by 2**J.
            path: transform path (see :mod:`torch_dwtbem.wavelets`).

        Raises:
            ShapeError: values of the wrong rank, a mask of the wrong shape, bad levels,
                lengths not divisible by 2**J, non-finite values.
        """
        values = getattr(signal, "values", None)
        if not isinstance(values, Tensor):
            raise ShapeError(f"signal: expected an object with a .values tensor, got "
                             f"{type(signal).__name__}")
        kind = getattr(signal, "kind", None)
        surface = kind == "surface" if kind is not None else values.ndim == 4
        if surface:
            sizes = check_shape(values, ["B", "C", "H", "W"], "signal.values")
            mshape = (sizes["B"], sizes["H"], sizes["W"])
        else:
            sizes = check_shape(values, ["B", "C", "N"], "signal.values")
            mshape = (sizes["B"], sizes["N"])
        if not values.is_floating_point():
            raise ShapeError(f"signal.values: expected a floating tensor, got {values.dtype}")
        levels = _as_levels(levels)
        mask = getattr(signal, "mask", None)
        if mask is None:
            mask = torch.ones(mshape, dtype=torch.bool, device=values.device)
        elif not isinstance(mask, Tensor) or tuple(mask.shape) != mshape:
            got = tuple(mask.shape) if isinstance(mask, Tensor) else type(mask).__name__
            raise ShapeError(f"signal.mask: expected {mshape}, got {got}")
        mask = mask.to(values.device)
        if surface:
            coeffs = _dwt2d(values, levels, path, None, "signal.values")
            masks = propagate_mask2d(mask, levels, dtype=values.dtype)
        else:
            coeffs = _dwt1d(values, levels, path, None, "signal.values")
            masks = propagate_mask1d(mask, levels, dtype=values.dtype)
        return cls(signal, levels, coeffs, masks)

    @classmethod
    def _from_checked(cls, signal, levels: int, masks: list) -> WaveletShape:
        """:meth:`from_signal` for a 1D signal whose finite (B, C, N) values, levels and mask
        were validated by the caller, with the mask already propagated
        (``propagate_mask1d(signal.mask, levels, dtype=values.dtype)``; internal: the servo
        decomposes three signals that share one mask)."""
        return cls(signal, levels, _dwt1d_unchecked(signal.values, levels), list(masks))

    # ------------------------------------------------------------------ properties
    @property
    def dim(self) -> int:
        """1 for contours and curves, 2 for surfaces."""
        return self.coeffs[0].ndim - 2

    @property
    def kind(self) -> str | None:
        return getattr(self.signal, "kind", None)

    @property
    def batch_size(self) -> int:
        return self.coeffs[0].shape[0]

    def _check_level(self, level) -> int:
        if isinstance(level, bool) or not hasattr(level, "__index__"):
            raise ShapeError(f"level: expected an int in [0, {self.levels}], got {level!r}")
        q = int(level)
        if not 0 <= q <= self.levels:
            raise ShapeError(f"level: expected an int in [0, {self.levels}], got {q}")
        return q

    # ------------------------------------------------------------------ nodes and masks
    def fraction(self, level: int) -> Tensor:
        """Observed fraction of each level-Q block: (B, N / 2**Q) or (B, H / 2**Q, W / 2**Q)."""
        q = self._check_level(level)
        if q == 0:
            m = getattr(self.signal, "mask", None)
            a = self.coeffs[0]
            if m is None:
                v = self.signal.values
                return torch.ones((v.shape[0], *v.shape[2:]), dtype=a.dtype, device=a.device)
            return m.to(device=a.device, dtype=a.dtype)
        entry = self.masks[self.levels - q + 1]
        return entry[0] if self.dim == 2 else entry

    def nodes(self, level: int) -> Tensor:
        """Boundary nodes at level Q: block means of ``2**Q`` samples (per axis in 2D).

        Computed from the coefficients: the inverse transform with details down to level Q,
        scaled by ``2**(-Q/2)`` (1D) or ``2**(-Q)`` (2D); level J is ``2**(-J/2) cA_J``,
        level 0 the samples themselves. Differentiable.

        Returns:
            (B, N / 2**Q, C) for 1D, (B, H / 2**Q, W / 2**Q, C) for 2D (channel-last).
        """
        q = self._check_level(level)
        head = self.coeffs[: self.levels - q + 1]
        if self.dim == 1:
            a = head[0] if len(head) == 1 else _idwt1d(head, "auto", None)
            scale = 2.0 ** (-q / 2)
        else:
            a = head[0] if len(head) == 1 else _idwt2d(head, "auto", None)
            scale = 2.0 ** (-q)
        return (a * scale).movedim(1, -1)

    def node_mask(self, level: int, threshold: float = 0.5) -> Tensor:
        """Visible nodes at level Q: observed fraction of the block > threshold.

        Returns:
            bool (B, N / 2**Q) or (B, H / 2**Q, W / 2**Q).
        """
        return self.fraction(level) > threshold

    # ------------------------------------------------------------------ metrics
    def _check_other(self, other) -> None:
        if not isinstance(other, WaveletShape):
            raise ShapeError(f"other: expected a WaveletShape, got {type(other).__name__}")
        a, b = self.coeffs[0], other.coeffs[0]
        if other.levels != self.levels or other.dim != self.dim or a.shape[1:] != b.shape[1:]:
            raise ShapeError(
                f"other: expected a WaveletShape with levels={self.levels} and coefficients "
                f"(B, {', '.join(map(str, a.shape[1:]))}), got levels={other.levels} and "
                f"{tuple(b.shape)}")
        if b.shape[0] not in (1, a.shape[0]) and a.shape[0] != 1:
            raise ShapeError(f"other: expected batch size 1 or {a.shape[0]}, got {b.shape[0]}")
        if a.dtype != b.dtype or a.device != b.device:
            raise ShapeError(f"other: expected dtype {a.dtype} on {a.device}, got {b.dtype} on "
                             f"{b.device}")

    def default_weights(self) -> Tensor:
        """``[1, 1/2, ..., 2**-J]`` for ``[cA_J, cD_J, ..., cD_1]``: (J + 1,)."""
        a = self.coeffs[0]
        return 0.5 ** torch.arange(self.levels + 1, dtype=a.dtype, device=a.device)

    def level_distances(self, other: WaveletShape) -> Tensor:
        """Masked RMS of the scaled coefficient difference per list entry: (B, J + 1).

        Entry 0 is the approximation cA_J, entry i >= 1 the detail of level J - i + 1; see the
        module docstring for the scaling and masking.
        """
        self._check_other(other)
        J = self.levels
        if self.dim == 1 and len(self.coeffs) > 1:
            return self._level_distances1d(other)
        per = self.dim / 2  # exponent of 2 per level
        out = []
        for i, (ca, cb, ma, mb) in enumerate(zip(self.coeffs, other.coeffs, self.masks,
                                                 other.masks, strict=True)):
            j = J if i == 0 else J - i + 1
            scale = 2.0 ** (-per * j)
            if self.dim == 2 and i > 0:
                sq = sum(((x - y) * scale).square().sum(1) for x, y in zip(ca, cb, strict=True))
                w = ma[0] * mb[0]
            else:
                sq = ((ca - cb) * scale).square().sum(1)
                w = ma * mb
            out.append(_safe_sqrt(_masked_mean(sq, w)))
        return torch.stack(out, dim=1)

    def _level_distances1d(self, other: WaveletShape) -> Tensor:
        """level_distances for 1D shapes with every list entry at once: the entries
        concatenated along the positions, a per-position scale, and the per-entry masked sums
        as one product with a (n, J + 1) entry indicator (the same terms as the per-entry
        loop; the sums may round differently in the last bit)."""
        a = self.coeffs[0]
        ca = torch.cat(self.coeffs, -1)  # (B, C, n)
        cb = torch.cat(other.coeffs, -1)
        scale, onehot = _entry_tables([c.shape[-1] for c in self.coeffs], self.levels,
                                      a.dtype, a.device)
        diff = (ca - cb) * scale
        sq = diff[:, 0] * diff[:, 0]  # the channel sum written out (a strided dim of 2 or 3)
        for c in range(1, diff.shape[1]):
            sq = sq + diff[:, c] * diff[:, c]
        w = torch.cat(self.masks, -1) * torch.cat(other.masks, -1)  # (B, n)
        num = (w * sq) @ onehot  # (B, J + 1)
        den = w @ onehot
        ok = den > 0
        mean = torch.where(ok, num / torch.where(ok, den, torch.ones_like(den)),
                           torch.zeros_like(num))
        return _safe_sqrt(mean)

    def distance(self, other: WaveletShape, weights: Sequence[float] | Tensor | None = None
                 ) -> Tensor:
        """Wavelet-domain shape distance (method.md section 3, design in the module docstring).

        Args:
            other: a WaveletShape with the same levels and sample grid; batch size B or 1.
            weights: (J + 1,) weights for ``[cA_J, cD_J, ..., cD_1]``; default
                :meth:`default_weights`.

        Returns:
            (B,) ``sum_l weights[l] * rms_l`` in the signal's units; differentiable.

        Raises:
            ShapeError: incompatible shapes or weights of the wrong length, negative or non-finite.
        """
        d = self.level_distances(other)
        if weights is None:
            a = self.coeffs[0]
            w = _default_weights(self.levels, a.dtype, a.device)
        else:
            w = torch.as_tensor(weights, dtype=d.dtype, device=d.device)
            if w.shape != (self.levels + 1,):
                raise ShapeError(f"weights: expected ({self.levels + 1},), got {tuple(w.shape)}")
            if not bool(torch.isfinite(w).all()) or bool((w < 0).any()):
                raise ShapeError(f"weights: expected finite values >= 0, got {w.tolist()}")
        return d @ w

    def rms_distance(self, other: WaveletShape) -> Tensor:
        """Plain masked RMS distance between corresponding samples (px or m): (B,).

        ``sqrt(sum_k m_k |x_k - y_k|^2 / sum_k m_k)`` with ``m`` the product of both signals'
        masks and ``|.|`` the Euclidean norm over channels. Differentiable.
        """
        self._check_other(other)
        va, vb = self.signal.values, other.signal.values
        sq = (va - vb).square().sum(1)
        w = self.fraction(0) * other.fraction(0)
        return _safe_sqrt(_masked_mean(sq, w))
