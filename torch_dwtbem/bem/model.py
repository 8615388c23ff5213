"""The :class:`BEM` module: A(nu) with Poisson's ratio a (learnable) parameter, over batched
boundaries (method.md section 5).

The pieces of A(nu) that do not depend on nu are built by :func:`~.system.jacobian_parts`
(its module docstring has the formulation: the Dirichlet solve, occlusion, open boundaries,
regularisation, 3D curves, the 2D degenerate scale); :class:`BEM` keeps nu (a sigmoid onto
(0, 0.5) of a raw parameter, or a buffer), runs large 2D batches through a pipeline of scene
chunks, and adds the displacement, its gradient and the local rotation at interior points.
"""

from __future__ import annotations

import dataclasses
import numbers
import warnings

import torch
from torch import Tensor, nn

from .._checks import (
    ShapeError,
    as_float_tensor,
    as_tensor_argument,
    check_finite,
    check_number,
    check_shape,
)
from . import segments2d
from .boundary import Boundary
from .distance import check_segment_clearance
from .kernels import effective_nu
from .parts import (
    JacobianParts,
    _full_precision,
    _validate_nu,
)
from .system import (
    Occlusion,
    Plane,
    Regularizer,
    _check_regularization,
    _jacobian_parts,
    jacobian_parts,
)

__all__ = ["BEM", "jacobian_parts", "local_rotation"]

_PIPELINE_SCENES = 64  # about this many scenes per chunk of BEM.jacobian's 2D pipeline


def _pipeline_chunk(boundary: Boundary, points) -> int | None:
    """Scenes per chunk of :meth:`BEM.jacobian` for a large, fully visible batch of 2D
    polylines (None: one pass): a whole multiple of the closed forms' chunk."""
    B = boundary.batch_size
    if (B <= _PIPELINE_SCENES or boundary.kind != "polyline" or boundary.dim != 2
            or not isinstance(points, Tensor) or points.dim() != 3
            or points.shape[0] != B or points.shape[2] != 2 or not boundary.all_active()):
        return None
    E = boundary.num_elements
    per = max(1, segments2d._PREMIX_PAIRS // max(1, (E + points.shape[1]) * E))
    chunk = per * max(1, _PIPELINE_SCENES // per)
    return chunk if chunk < B else None


def _scene_slice(bnd: Boundary, lo: int, hi: int) -> Boundary:
    """Scenes lo:hi of a Boundary (shared topology; a known all-active mask stays known)."""
    sub = dataclasses.replace(bnd, nodes=bnd.nodes[lo:hi], element_mask=bnd.element_mask[lo:hi],
                              orientation=bnd.orientation[lo:hi])
    if bnd.all_active():
        sub.__dict__["_all_active"] = sub.element_mask._version
    kept = bnd.__dict__.get("_element_nodes")
    if kept is not None and kept[0] == bnd.nodes._version:  # the kept geometry, sliced
        X = kept[1][lo:hi]
        sub.__dict__["_element_nodes"] = (sub.nodes._version, X)
        geo = bnd.__dict__.get("_segment_geometry_cache")
        if geo is not None and geo[0] is kept[1]:
            sub.__dict__["_segment_geometry_cache"] = (X, tuple(v[lo:hi] for v in geo[1]))
        cf = bnd.__dict__.get("_segment_coefficients")  # the closed forms' coefficients
        if (cf is not None and cf[0] is kept[1] and cf[1] is bnd.orientation
                and cf[2] == bnd.orientation._version):
            o = sub.orientation
            sub.__dict__["_segment_coefficients"] = (X, o, o._version, cf[3][:, lo:hi])
    return sub


# d nu / d raw_nu below this (nu under 5e-5 or within 2.5e-5 of 0.5) warns for a learnable nu
_SATURATED_SLOPE = 5e-5


def _below_half(dtype: torch.dtype) -> float:
    """The largest value below 0.5 in ``dtype``: a learnable nu, 0.5 sigmoid(raw), rounds to
    0.5 itself in float32 once raw passes ~17 (an optimiser step can take it there)."""
    return 0.5 - torch.finfo(dtype).eps / 2


def _raw_of_nu(nu: Tensor) -> Tensor:
    """The learnable parameter of a Poisson's ratio: logit(2 nu), in nu's dtype (take it
    in float64: in float32 2 nu within 3e-8 of 0.5 rounds to 1, and raw to inf)."""
    x = (2 * nu).clamp(1e-12, 1 - 1e-12)
    return torch.log(x) - torch.log1p(-x)


def _nu_of_raw(raw: Tensor) -> Tensor:
    """0.5 sigmoid(raw), kept below 0.5 in raw's dtype (differentiable)."""
    return (0.5 * torch.sigmoid(raw)).clamp(max=_below_half(raw.dtype))


def _translate_nu_entry(state_dict: dict, prefix: str, learnable: bool) -> None:
    """Let a learnable BEM load a fixed one's ``nu_value`` and a fixed BEM a learnable one's
    ``raw_nu`` (fit nu by gradient, then deploy it fixed): the entry is replaced in place by
    the other form, converted as the constructor and the ``nu`` property do (in float64; a
    value that fails the checks is left as is, so they report it under its own name)."""
    have, want = ("nu_value", "raw_nu") if learnable else ("raw_nu", "nu_value")
    value = state_dict.get(prefix + have)
    if prefix + want in state_dict or not isinstance(value, Tensor) or value.is_meta:
        return
    v = value.detach().to(torch.float64)
    if learnable:
        if not bool(((v >= 0) & (v < 0.5)).all()):
            return
        converted = _raw_of_nu(v)
    else:
        if not bool(torch.isfinite(v).all()):
            return
        converted = _nu_of_raw(v.to(value.dtype))
    del state_dict[prefix + have]
    state_dict[prefix + want] = converted.to(value.dtype)


def _checked_displacement(displacement, B: int, N: int, d: int) -> Tensor:
    """Nodal displacements (B, N, d) as a real floating tensor with finite values (arrays
    converted; complex refused: a cast would drop the imaginary part with only a warning)."""
    if not isinstance(displacement, Tensor) or displacement.is_complex():
        displacement = as_float_tensor(displacement, "displacement")
    check_shape(displacement, [B, N, d], "displacement")
    check_finite(displacement, "displacement")
    return displacement


def local_rotation(gradient: Tensor) -> Tensor:
    """Half the curl of a displacement gradient ``du_i/dx_k`` (..., d, d): (...,) in 2D (the
    counter-clockwise angle, rad, for small displacements), (..., 3) in 3D (axis-angle)."""
    g = gradient
    if g.shape[-1] == 2:
        return 0.5 * (g[..., 1, 0] - g[..., 0, 1])
    return 0.5 * torch.stack(
        [g[..., 2, 1] - g[..., 1, 2], g[..., 0, 2] - g[..., 2, 0], g[..., 1, 0] - g[..., 0, 1]], -1
    )


class BEM(nn.Module):
    """Boundary element model of a linear elastic body: the stiffness-free Jacobian A(nu).

    Args:
        nu: initial Poisson's ratio in [0, 0.5): a float (one for all scenes, parameter shape
            ()) or a (B,) tensor (one per scene).
        learnable: nu = 0.5 sigmoid(raw) with raw an ``nn.Parameter``; False stores nu as a
            buffer. Either loads the other's state dict (``raw_nu`` and ``nu_value`` are
            converted).
        regularization: None (plain Dirichlet solve) or alpha > 0 (lambda = alpha
            sigma_max(G)^2).
        regularizer: "difference" (traction differences between neighbouring elements) or
            "identity".
        plane: "strain" or "stress" (2D; nu -> nu / (1 + nu)).
        curve_radius: rod radius for 3D curves (length units); None = 0.1 x mean segment.
        check_conditioning: raise on the 2D degenerate scale.
        occlusion: how masked-out (occluded) elements are treated. "fill" (default) keeps the
            whole boundary geometry (hidden node positions must be plausible, e.g. the
            interpolated fill-in of :class:`~torch_dwtbem.signals.ShapeSignal`) and fills the
            hidden nodes' displacements from the visible ones (:func:`gap_fill_operator`:
            least-squares affine field + residual interpolated along the boundary across the
            gap), i.e. ``A_partial = A_full @ kron(F, I)``: hidden nodes get zero columns, and
            rigid motions and uniform scalings of the visible part are filled in exactly (A
            then carries them as on a whole boundary: translations exactly, rotations and
            scalings to O(element size)).
            "drop" removes the hidden elements from the problem (see the module docstring).

    Example:
        >>> import math
        >>> th = torch.arange(32, dtype=torch.float64) * (2 * math.pi / 32)
        >>> ring = torch.stack([th.cos(), th.sin()], -1)[None] * 40.0
        >>> bem = BEM(nu=0.4)
        >>> A = bem.jacobian(Boundary.polyline(ring, True), torch.zeros(1, 3, 2, dtype=torch.float64))
        >>> A.shape
        torch.Size([1, 6, 64])
    """

    def __init__(
        self,
        nu=0.4,
        *,
        learnable: bool = True,
        regularization: float | None = None,
        regularizer: Regularizer = "difference",
        plane: Plane = "strain",
        curve_radius: float | None = None,
        check_conditioning: bool = True,
        occlusion: Occlusion = "fill",
    ) -> None:
        super().__init__()
        if occlusion not in ("fill", "drop"):
            raise ValueError(f"occlusion: expected 'fill' or 'drop', got {occlusion!r}")
        self.occlusion = occlusion
        try:
            if isinstance(nu, (str, bytes, bool)):
                raise TypeError
            nu_t = torch.as_tensor(nu, dtype=torch.float64)
        except (TypeError, ValueError, RuntimeError):
            raise ShapeError(f"nu: expected a float or a (B,) tensor, got {nu!r}") from None
        _validate_nu(nu_t, nu_t)
        effective_nu(0.0, plane)
        _check_regularization(regularization)
        if regularizer not in ("difference", "identity"):
            raise ValueError(f"regularizer: expected 'difference' or 'identity', got {regularizer!r}")
        self.learnable = bool(learnable)
        self.regularization = regularization
        self.regularizer = regularizer
        self.plane = plane
        if curve_radius is not None:
            check_number(curve_radius, "curve_radius", "None or a number > 0", lambda v: v > 0)
        self.curve_radius = curve_radius
        self.check_conditioning = check_conditioning
        if self.learnable:
            self.raw_nu = nn.Parameter(_raw_of_nu(nu_t))
            sig = torch.sigmoid(self.raw_nu.detach())
            slope = float((0.5 * sig * (1 - sig)).min())  # d nu / d raw_nu
            if slope < _SATURATED_SLOPE:
                lo, hi = float(nu_t.min()), float(nu_t.max())
                what = f"{lo:.3g}" if lo == hi else f"in [{lo:.3g}, {hi:.3g}]"
                warnings.warn(
                    f"BEM: a learnable nu {what} sits where the sigmoid is flat (d nu / d "
                    f"raw_nu = {slope:.1e}): gradient "
                    f"steps barely move it (Adam from nu = 0 never does). Start inside "
                    f"[1e-4, 0.4999] to fit it by gradient; the nu setter and PoissonEstimator "
                    f"are not affected", stacklevel=2)
        else:
            self.register_buffer("nu_value", nu_t.clone())

    def __getstate__(self) -> dict:
        """Pickling, ``copy.deepcopy`` and ``torch.save`` leave the scratch workspace of the
        last call behind (buffers of its size, up to tens of MB; a copy makes its own)."""
        state = dict(self.__dict__)
        state.pop("_workspace", None)
        return state

    def _apply(self, fn, recurse=True):
        # .half() / .bfloat16() (or .to() a half dtype): refused before anything moves. The
        # BEM computes in float32 or float64; a bfloat16 nu of 0.4999 became 0.496 and A
        # 1.2 % off without a word
        probe = fn(torch.zeros((), dtype=torch.float64))
        if isinstance(probe, Tensor) and probe.dtype in (torch.float16, torch.bfloat16):
            raise ShapeError(f"BEM: expected float32 or float64 parameters, got a move to "
                             f"{probe.dtype} (the BEM computes in float32 or float64: use "
                             ".float() or .double())")
        return super()._apply(fn, recurse)

    def _load_from_state_dict(self, state_dict, prefix, local_metadata, strict, missing_keys,
                              unexpected_keys, error_msgs):
        # a fixed nu is stored as is: one outside [0, 0.5) was loaded and clamped without a
        # word (a learnable raw_nu maps into (0, 0.5) whatever its value, unless non-finite)
        _translate_nu_entry(state_dict, prefix, self.learnable)
        for name in ("nu_value", "raw_nu"):
            value = state_dict.get(prefix + name)
            if not isinstance(value, Tensor) or value.is_meta:
                continue
            v = value.detach().double()
            bad = ~torch.isfinite(v) if name == "raw_nu" else ~((v >= 0) & (v < 0.5))
            if bool(bad.any()):
                want = "finite values" if name == "raw_nu" else "Poisson's ratio in [0, 0.5)"
                error_msgs.append(f"{prefix}{name}: expected {want}, got {v.tolist()}")
        super()._load_from_state_dict(state_dict, prefix, local_metadata, strict, missing_keys,
                                      unexpected_keys, error_msgs)

    @property
    def nu(self) -> Tensor:
        """Poisson's ratio, shape () or (B,), in (0, 0.5)."""
        if self.learnable:
            return _nu_of_raw(self.raw_nu)
        return self.nu_value

    @nu.setter
    def nu(self, value) -> None:
        value = _validate_nu(value, torch.empty((), dtype=torch.float64)).to(torch.float64)
        shape = (self.raw_nu if self.learnable else self.nu_value).shape
        if value.dim() and value.shape != shape:
            raise ShapeError(f"nu: expected () or {tuple(shape)} (the module's nu), got "
                             f"{tuple(value.shape)}; make a new BEM for another shape")
        with torch.no_grad():
            if self.learnable:
                raw = _raw_of_nu(value).to(self.raw_nu)  # (value is float64)
                self.raw_nu.copy_(raw.expand_as(self.raw_nu))
            else:
                self.nu_value.copy_(value.to(self.nu_value).expand_as(self.nu_value))

    def precompute(self, boundary: Boundary, points: Tensor, *, gradient: bool = False) -> JacobianParts:
        """nu-independent pieces for this geometry: ``.jacobian(nu)`` then costs one solve."""
        return jacobian_parts(
            boundary, points, plane=self.plane, regularization=self.regularization,
            regularizer=self.regularizer, gradient=gradient, curve_radius=self.curve_radius,
            check_conditioning=self.check_conditioning, occlusion=self.occlusion,
        )

    def _nu_for(self, like: Tensor) -> Tensor:
        """The module's nu in ``like``'s dtype (below 0.5 there too)."""
        return self.nu.to(like.dtype).clamp(max=_below_half(like.dtype))

    @_full_precision
    def jacobian(self, boundary: Boundary, points: Tensor, *, nu: Tensor | float | None = None
                 ) -> Tensor:
        """A: (B, M*d, N*d), nodal displacement -> interior displacement, point-major
        (``A.view(B, M, d, N, d)``).

        Args:
            boundary: Boundary with nodes (B, N, d).
            points: (B, M, d) interior points.
            nu: Poisson's ratio to use instead of the module's, () or (B,) (for example
                the module's per-scene nu at a subset of its scenes); None: the module's.

        When no gradient is needed (``learnable=False`` or under ``torch.no_grad()``), the
        module keeps the 2D closed-form buffers between calls (about 4 x B x (E + M) x 4E
        floats) instead of allocating them anew: the parts never leave this call.
        """
        own = nu is None
        if own:
            nu = self.nu
        elif isinstance(nu, numbers.Real) and not isinstance(nu, bool):
            # a Python number: in the geometry's dtype, exactly
            nu = torch.tensor(float(nu), dtype=boundary.nodes.dtype, device=boundary.nodes.device)
        elif not isinstance(nu, Tensor):  # an array (a string or a bool: refused)
            if isinstance(nu, (bool, str, bytes)):
                raise ShapeError(f"nu: expected a number, a tensor or None, got "
                                 f"{type(nu).__name__} {nu!r}")
            nu = as_tensor_argument(nu, "nu", "a number, a tensor or None").to(
                dtype=boundary.nodes.dtype, device=boundary.nodes.device)
        if nu.dim() > 1 or (nu.dim() == 1 and nu.shape[0] not in (1, boundary.batch_size)):
            whose = " (the module's nu: make it with one nu or one per scene)" if own else ""
            raise ShapeError(f"nu: expected () or ({boundary.batch_size},){whose}, got "
                             f"{tuple(nu.shape)}")

        def nu_for(like: Tensor) -> Tensor:
            out = nu.to(device=like.device, dtype=like.dtype)
            # the module's own nu is below 0.5 in its dtype, and must stay so in like's
            return out.clamp(max=_below_half(like.dtype)) if own else out

        grads = torch.is_grad_enabled() and (
            nu.requires_grad or boundary.nodes.requires_grad
            or (isinstance(points, Tensor) and points.requires_grad))
        if grads:  # A keeps a graph through the parts: they must stay intact
            parts = self.precompute(boundary, points)
            return parts.jacobian(nu_for(parts.Ga))
        # the parts live only for this call: their 2D buffers are reused across calls (a
        # workspace borrowed from the module; a concurrent call gets none and allocates)
        ws = self.__dict__.pop("_workspace", None) or {}
        premix_nu = None
        if isinstance(boundary, Boundary) and self.regularization is None:
            premix_nu = nu_for(boundary.nodes)
            try:  # an invalid nu is left to the usual path (and its errors)
                _validate_nu(premix_nu, premix_nu)
            except ValueError:
                premix_nu = None
        try:
            chunk = _pipeline_chunk(boundary, points) if premix_nu is not None else None
            if chunk is None:
                return self._jacobian_nograd(boundary, points, ws, premix_nu, nu)
            # large batches: closed forms and solve per chunk of scenes in one workspace, so
            # the closed forms write and the solve reads cache-resident buffers (scenes are
            # independent, and the chunks are whole multiples of the closed forms' own
            # chunks: the same values)
            per_scene = premix_nu.dim() == 1 and premix_nu.shape[0] > 1
            B = boundary.batch_size
            try:
                # the points' clearance once for the batch (as each chunk would screen it),
                # the closed forms' coefficients too (kept: the chunks take slices)
                X = boundary.element_nodes()
                check_segment_clearance(points.to(boundary.nodes.dtype), boundary,
                                        segments2d._MIN_DISTANCE, X)
                segments2d._kept_coefficients(boundary, X, boundary.orientation)
                return torch.cat([
                    self._jacobian_nograd(_scene_slice(boundary, lo, lo + chunk),
                                          points[lo:lo + chunk], ws,
                                          premix_nu[lo:lo + chunk] if per_scene else premix_nu,
                                          clearance_checked=True)
                    for lo in range(0, B, chunk)
                ])
            except (ValueError, RuntimeError):  # the whole batch again: its errors name scenes
                return self._jacobian_nograd(boundary, points, ws, premix_nu, nu)
        finally:
            self.__dict__["_workspace"] = ws

    def _jacobian_nograd(self, boundary, points, ws: dict, premix_nu, nu: Tensor | None = None,
                         clearance_checked: bool = False) -> Tensor:
        parts = _jacobian_parts(
            boundary, points, plane=self.plane, regularization=self.regularization,
            regularizer=self.regularizer, gradient=False, curve_radius=self.curve_radius,
            check_conditioning=self.check_conditioning, occlusion=self.occlusion,
            workspace=ws, premix_nu=premix_nu, clearance_checked=clearance_checked,
        )
        # premix_nu: the call's nu in the parts' dtype (and this chunk's scenes)
        if premix_nu is not None:
            return parts.jacobian(premix_nu)
        return parts.jacobian((self.nu if nu is None else nu).to(parts.Ga.dtype))

    @_full_precision
    def forward(self, boundary: Boundary, displacement: Tensor, points: Tensor) -> Tensor:
        """Interior displacement (B, M, d) from nodal displacements ``displacement`` (B, N, d)."""
        B, N, d = boundary.nodes.shape
        displacement = _checked_displacement(displacement, B, N, d)
        A = self.jacobian(boundary, points)
        u = displacement.to(A.dtype).reshape(B, N * d, 1)
        return (A @ u).reshape(B, -1, d)

    @_full_precision
    def displacement_gradient(self, boundary: Boundary, displacement: Tensor, points: Tensor) -> Tensor:
        """du_i/dx_k at the points: (B, M, d, d) from nodal displacements (B, N, d)."""
        B, N, d = boundary.nodes.shape
        displacement = _checked_displacement(displacement, B, N, d)
        parts = self.precompute(boundary, points, gradient=True)
        D = parts.gradient_operator(self._nu_for(parts.Ga))
        u = displacement.to(D.dtype).reshape(B, N * d, 1)
        return (D @ u).reshape(B, -1, d, d)

    def rotation(self, boundary: Boundary, displacement: Tensor, points: Tensor) -> Tensor:
        """Local rotation (half the curl) of the displacement field at the points: (B, M) in 2D
        (counter-clockwise angle, rad, for small displacements), (B, M, 3) in 3D."""
        return local_rotation(self.displacement_gradient(boundary, displacement, points))

    def extra_repr(self) -> str:
        nu = self.nu.detach()
        if nu.is_meta:  # (no value to print)
            nu_s = "meta" if nu.dim() == 0 else f"shape {tuple(nu.shape)}, meta"
        else:
            nu_s = f"{float(nu):.4g}" if nu.dim() == 0 else f"shape {tuple(nu.shape)}"
        return (
            f"nu={nu_s}, learnable={self.learnable}, regularization={self.regularization}, "
            f"regularizer={self.regularizer!r}, plane={self.plane!r}, occlusion={self.occlusion!r}"
        )
