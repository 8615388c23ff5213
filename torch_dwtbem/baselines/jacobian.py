"""Model-free shape servoing with a data-driven interaction Jacobian (Broyden), and DWT-Jac.

The controller treats the object as a black box: a feature vector f (Fourier coefficients,
Haar coefficients, ...) changes with the gripper displacement p as df ~ J dp. J is fitted
from a short exploration (small moves of each gripper DOF in turn) and then updated online
from the measured motion by Broyden's rank-one rule

    J <- J + alpha (df - J dp) dp^T / (dp^T dp),

the scheme of the deformation-Jacobian (DJM) baselines in Hu et al. (IJRR) and of
Navarro-Alarcon and Liu (T-RO 2017/2018). The command is the damped pseudo-inverse step
``dp = gain * J^+ (f* - f)``, saturated per gripper.

``DWTJacServo`` runs this controller on Haar wavelet coefficients: the paper's ablation
that isolates the shape representation from the BEM physics.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import nn

from .._checks import (
    ShapeError,
    check_finite,
    check_number,
    check_power_of_two_divisible,
    check_shape,
)
from ..secant import broyden_update, damped_solve
from ._common import BaselineInfo, check_pair, saturate

__all__ = [
    "broyden_update",
    "fit_jacobian",
    "wavelet_features",
    "DataDrivenServo",
    "DWTJacServo",
]

FeatureFn = Callable[..., "torch.Tensor | tuple[torch.Tensor, torch.Tensor]"]


def fit_jacobian(dp: torch.Tensor, df: torch.Tensor) -> torch.Tensor:
    """Least-squares (minimum-norm) Jacobian from exploration pairs: ``df ~ J dp``.

    Args:
        dp: (B, P, D) actuator displacements of P moves.
        df: (B, P, F) feature changes they produced.

    Returns:
        J (B, F, D) = (pinv(dp) df)^T, minimum norm in the directions never excited.
    """
    s = check_shape(dp, ["B", "P", "D"], "dp")
    check_shape(df, [s["B"], s["P"], "F"], "df")
    return (torch.linalg.pinv(dp) @ df).transpose(-1, -2)


class DataDrivenServo(nn.Module):
    """Shape servo with an explored-then-Broyden-updated interaction Jacobian.

    Call it once per control iteration. The first ``exploration_steps`` calls return
    exploration moves (status ``"exploring"``): DOF ``k % D`` of the grippers (gripper-major:
    gripper 0 x, y(, z), gripper 1 ...) by ``+exploration_size`` in the first round, by
    ``-exploration_size`` in the second (so two rounds come back to the start), and so on.
    The next call fits J to the measured responses (least squares) and servos; every later
    call first updates J by Broyden's rule with the *measured* motion
    ``gripper_points - previous gripper_points`` (not the previous command, which limits
    may have clipped), then commands ``gain * (W J)^+ W (f* - f)`` with a damped
    pseudo-inverse (W = diag of the feature weights: hidden features drop out), saturated to
    ``max_step`` per gripper.

    Args:
        feature_fn: ``feature_fn(signal) -> features (B, F)`` or ``(features, weights)`` with
            weights (B, F) in [0, 1] (0 = not observed: masked out of errors and updates).
        gain: proportional gain on the feature error (dimensionless).
        exploration_steps: exploration calls; None = one per DOF (G * d), 0 = none (then
            pass an initial Jacobian to :meth:`reset`).
        exploration_size: size of an exploration move, in the feedback's units (px or m).
        broyden_alpha: Broyden step in (0, 1].
        damping: relative Tikhonov damping, ``lam = damping * sigma_max(J)^2``.
        max_step: largest step norm per gripper (feedback units), None = unlimited.
        min_motion: Broyden skips steps with ``||dp|| <= min_motion`` (default
            ``1e-3 * exploration_size``).
        tolerance: feature error below which a scene is ``"converged"`` (zero command);
            None = never.

    forward(current, target, gripper_points):
        current, target: ShapeSignal of the same kind and shape.
        gripper_points: (B, G, d) gripper positions in the feedback's frame.
        Returns ``(command (B, G, d), BaselineInfo)``: the desired gripper displacement for
        this step in the feedback's frame.

    Example:
        >>> servo = DataDrivenServo(lambda sig: sig.values.flatten(1), exploration_size=1.0)
    """

    def __init__(
        self,
        feature_fn: FeatureFn,
        *,
        gain: float = 0.5,
        exploration_steps: int | None = None,
        exploration_size: float = 1.0,
        broyden_alpha: float = 0.5,
        damping: float = 1e-3,
        max_step: float | None = None,
        min_motion: float | None = None,
        tolerance: float | None = None,
    ) -> None:
        super().__init__()
        if not callable(feature_fn):
            raise TypeError(f"feature_fn: expected a callable, got {type(feature_fn).__name__}")
        if exploration_steps is not None and (
            not isinstance(exploration_steps, int) or exploration_steps < 0
        ):
            raise ValueError(f"exploration_steps: expected an int >= 0, got {exploration_steps!r}")
        if not exploration_size > 0:
            raise ValueError(f"exploration_size: expected > 0, got {exploration_size}")
        if not 0.0 < broyden_alpha <= 1.0:
            raise ValueError(f"broyden_alpha: expected a value in (0, 1], got {broyden_alpha}")
        check_number(gain, "gain", "a number > 0", lambda v: v > 0)
        check_number(damping, "damping", "a number >= 0", lambda v: v >= 0)
        if max_step is not None:
            check_number(max_step, "max_step", "None or a number > 0", lambda v: v > 0)
        for name, value in (("min_motion", min_motion), ("tolerance", tolerance)):
            if value is not None:
                check_number(value, name, "None or a number >= 0", lambda v: v >= 0)
        self.feature_fn = feature_fn
        self.gain = float(gain)
        self.exploration_steps = exploration_steps
        self.exploration_size = float(exploration_size)
        self.broyden_alpha = float(broyden_alpha)
        self.damping = float(damping)
        self.max_step = max_step
        self.min_motion = 1e-3 * exploration_size if min_motion is None else float(min_motion)
        self.tolerance = tolerance
        self.reset()

    # ------------------------------------------------------------------ state
    def reset(self, jacobian: torch.Tensor | None = None) -> None:
        """Forget all state; optionally start from a given Jacobian (B, F, G*d), no exploration."""
        if jacobian is not None:
            check_shape(jacobian, ["B", "F", "D"], "jacobian")
            check_finite(jacobian, "jacobian")
        self.jacobian = None if jacobian is None else jacobian.clone()
        self._given = jacobian is not None
        self._step = 0
        self._prev_features = None
        self._prev_weights = None
        self._prev_points = None
        self._explore_dp: list[torch.Tensor] = []
        self._explore_df: list[torch.Tensor] = []

    @property
    def step(self) -> int:
        """Number of calls since the last reset."""
        return self._step

    def _features(self, signal, name: str) -> tuple[torch.Tensor, torch.Tensor]:
        out = self.feature_fn(signal)
        feats, weights = out if isinstance(out, tuple) else (out, None)
        B = signal.values.shape[0]
        check_shape(feats, [B, "F"], f"feature_fn({name})")
        check_finite(feats, f"feature_fn({name})")
        if weights is None:
            weights = torch.ones_like(feats)
        else:
            check_shape(weights, list(feats.shape), f"feature_fn({name}) weights")
            weights = weights.to(feats.dtype)
        return feats, weights

    def _exploration_move(self, k: int, B: int, G: int, d: int, like: torch.Tensor):
        D = G * d
        move = torch.zeros(B, D, dtype=like.dtype, device=like.device)
        sign = 1.0 if (k // D) % 2 == 0 else -1.0
        # max_step bounds every command, the exploration's too (one DOF per move: its norm)
        size = self.exploration_size if self.max_step is None else min(
            self.exploration_size, self.max_step)
        move[:, k % D] = sign * size
        return move.view(B, G, d)

    # ---------------------------------------------------------------- forward
    def forward(self, current, target, gripper_points: torch.Tensor):
        sizes = check_pair(current, target)
        B = sizes["B"]
        ps = check_shape(gripper_points, [B, "G", "d"], "gripper_points")
        check_finite(gripper_points, "gripper_points")
        G, d = ps["G"], ps["d"]
        D = G * d
        f_cur, w_cur = self._features(current, "current")
        f_tgt, w_tgt = self._features(target, "target")
        if f_tgt.shape != f_cur.shape:
            raise ShapeError(
                f"feature_fn(target): expected {tuple(f_cur.shape)}, got {tuple(f_tgt.shape)}"
            )
        # the observation's device and dtype, as ShapeServo takes a target (a CPU target met
        # a CUDA observation in the error; a float64 one made a float32 loop's error float64)
        f_tgt, w_tgt = f_tgt.to(f_cur), w_tgt.to(f_cur)
        F = f_cur.shape[1]
        points = gripper_points.to(f_cur.dtype).reshape(B, D)
        if self._prev_points is not None and (
            self._prev_points.shape != points.shape or self._prev_features.shape != f_cur.shape
        ):
            raise ShapeError(
                f"gripper_points/features: expected the sizes of the previous call "
                f"(B={self._prev_points.shape[0]}, G*d={self._prev_points.shape[1]}, "
                f"F={self._prev_features.shape[1]}), got (B={B}, G*d={D}, F={F}); call reset()"
            )
        if self.jacobian is not None and tuple(self.jacobian.shape) != (B, F, D):
            raise ShapeError(
                f"jacobian: expected ({B}, {F}, {D}) for these inputs, "
                f"got {tuple(self.jacobian.shape)}"
            )
        explore = D if self.exploration_steps is None else self.exploration_steps
        if self._given:
            explore = 0
        if explore == 0 and self.jacobian is None:
            raise RuntimeError(
                "DataDrivenServo: exploration_steps=0 needs an initial Jacobian: reset(jacobian=J)"
            )

        dp = df = None
        if self._prev_points is not None:
            dp = points - self._prev_points
            df = f_cur - self._prev_features
        updated = torch.zeros(B, dtype=torch.bool, device=f_cur.device)
        w_err = w_cur * w_tgt
        error_vec = w_err * (f_tgt - f_cur)
        error = error_vec.norm(dim=-1)

        if self.jacobian is None and self._step < explore:
            # exploration: record the previous move's response, command the next move
            if dp is not None:
                self._explore_dp.append(dp)
                self._explore_df.append(df)
            command = self._exploration_move(self._step, B, G, d, f_cur)
            self._remember(f_cur, w_cur, points)
            nan = torch.full((B,), float("nan"), dtype=f_cur.dtype, device=f_cur.device)
            info = BaselineInfo(error, ("exploring",) * B, nan, None, f_cur, f_tgt,
                                self._step, updated)
            self._step += 1
            return command, info

        if self.jacobian is None:
            self._explore_dp.append(dp)
            self._explore_df.append(df)
            self.jacobian = fit_jacobian(
                torch.stack(self._explore_dp, 1), torch.stack(self._explore_df, 1)
            )
            self._explore_dp, self._explore_df = [], []
        elif dp is not None:
            self.jacobian, updated = broyden_update(
                self.jacobian, dp, df, alpha=self.broyden_alpha,
                weights=w_cur * self._prev_weights, min_motion=self.min_motion,
            )

        # weight J's rows as the error: a hidden feature's row must drop out of the solve,
        # else it acts as a "keep this feature still" constraint on the command
        step, cond = damped_solve(w_err.unsqueeze(-1) * self.jacobian, error_vec, self.damping)
        command = saturate(self.gain * step.view(B, G, d), self.max_step)
        status = ["servoing"] * B
        if self.tolerance is not None:
            done = error <= self.tolerance
            command = torch.where(done[:, None, None], torch.zeros_like(command), command)
            status = ["converged" if bool(x) else "servoing" for x in done]
        self._remember(f_cur, w_cur, points)
        info = BaselineInfo(error, tuple(status), cond, self.jacobian.clone(), f_cur, f_tgt,
                            self._step, updated)
        self._step += 1
        return command.to(gripper_points.dtype), info

    def _remember(self, feats, weights, points) -> None:
        self._prev_features = feats.detach()
        self._prev_weights = weights.detach()
        self._prev_points = points.detach()

    def extra_repr(self) -> str:
        return (
            f"gain={self.gain}, exploration_steps={self.exploration_steps}, "
            f"exploration_size={self.exploration_size}, broyden_alpha={self.broyden_alpha}, "
            f"damping={self.damping}, max_step={self.max_step}"
        )


# --------------------------------------------------------------------- DWT-Jac
def _block_fraction(mask: torch.Tensor, size: int, dims: int, dtype) -> torch.Tensor:
    """Observed fraction of each 2**j block of a (B, N) or (B, H, W) mask."""
    m = mask.to(dtype)
    if dims == 1:
        B, N = m.shape
        return m.view(B, N // size, size).mean(-1)
    B, H, W = m.shape
    return m.view(B, H // size, size, W // size, size).mean((-1, -3))


def wavelet_features(
    values: torch.Tensor,
    mask: torch.Tensor | None = None,
    *,
    levels: int,
    level: int = 0,
    threshold: float = 0.5,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Haar coefficients down to reconstruction level ``level`` as one feature vector.

    1D signals (B, C, N): ``[cA_J, cD_J, ..., cD_{level+1}]`` per channel (PyWavelets
    order, from :func:`torch_dwtbem.wavelets.haar_dwt1d`), flattened channel-major:
    F = C * N / 2**level. 2D signals (B, C, H, W): ``cA_J`` then ``(cH, cV, cD)`` of levels
    J .. level+1 (``haar_dwt2d``): F = C * H * W / 4**level. The Haar transform is
    orthonormal, so the feature distance equals the sample distance of the level-``level``
    reconstruction.

    Args:
        values: (B, C, N) or (B, C, H, W).
        mask: (B, N) or (B, H, W) bool, True = observed; None = all observed.
        levels: J >= 1 (N, H, W divisible by 2**J).
        level: finest level kept, 0 <= level <= J.
        threshold: a coefficient is trusted when the observed fraction of its support
            exceeds this.

    Returns:
        features (B, F) and weights (B, F) in {0, 1}.
    """
    if values.dim() not in (3, 4):
        raise ShapeError(
            f"values: expected (B, C, N) or (B, C, H, W), got {tuple(values.shape)}"
        )
    from ..wavelets import haar_dwt1d, haar_dwt2d  # written in parallel; imported lazily

    dims = values.dim() - 2
    spatial = values.shape[2:]
    for n, nm in zip(spatial, ("N", "H", "W")[-dims:] if dims == 2 else ("N",), strict=True):
        check_power_of_two_divisible(int(n), levels, f"values ({nm})")
    if not isinstance(level, int) or not 0 <= level <= levels:
        raise ShapeError(f"level: expected an int in [0, {levels}], got {level!r}")
    B, C = values.shape[:2]
    if mask is None:
        mask = torch.ones(B, *spatial, dtype=torch.bool, device=values.device)
    check_shape(mask, [B, *spatial], "mask")

    def trusted(j: int) -> torch.Tensor:
        frac = _block_fraction(mask, 2**j, dims, values.dtype).flatten(1)
        return (frac > threshold).to(values.dtype)

    if dims == 1:
        coeffs = haar_dwt1d(values, levels)
        parts = [coeffs[0]] + coeffs[1: levels - level + 1]
        wparts = [trusted(levels)] + [trusted(levels - i) for i in range(levels - level)]
        feats = torch.cat(parts, dim=-1)  # (B, C, N / 2**level)
    else:
        coeffs = haar_dwt2d(values, levels)
        parts = [coeffs[0].flatten(2)]
        wparts = [trusted(levels)]
        for i, bands in enumerate(coeffs[1: levels - level + 1]):
            parts += [b.flatten(2) for b in bands]
            wparts += [trusted(levels - i)] * 3
        feats = torch.cat(parts, dim=-1)
    weights = torch.cat(wparts, dim=-1).unsqueeze(1).expand(B, C, -1)
    return feats.flatten(1), weights.flatten(1)


class DWTJacServo(DataDrivenServo):
    """DWT-Jac: the data-driven Broyden controller on Haar wavelet features.

    Features: :func:`wavelet_features` of the signal (contour, curve or surface) with
    ``levels`` decomposition levels, kept down to reconstruction level ``level``; the
    coefficient weights come from the signal's mask, so hidden parts are left out of the
    error and of the Broyden update. Other options are :class:`DataDrivenServo`'s.

    Example:
        >>> servo = DWTJacServo(levels=3, level=1, gain=0.5, exploration_size=2.0)
    """

    def __init__(self, levels: int = 3, *, level: int = 0, threshold: float = 0.5, **options):
        if not isinstance(levels, int) or levels < 1:
            raise ValueError(f"levels: expected an int >= 1, got {levels!r}")
        if not isinstance(level, int) or not 0 <= level <= levels:
            raise ValueError(f"level: expected an int in [0, {levels}], got {level!r}")
        # (frac > threshold: 1 or more trusts no coefficient, and the controller sat still)
        check_number(threshold, "threshold", "a number in [0, 1)", lambda v: 0 <= v < 1)
        self.levels = levels
        self.level = level
        self.threshold = threshold
        super().__init__(self._signal_features, **options)

    def _signal_features(self, signal):
        return wavelet_features(
            signal.values, signal.mask, levels=self.levels, level=self.level,
            threshold=self.threshold,
        )

    def extra_repr(self) -> str:
        return f"levels={self.levels}, level={self.level}, " + super().extra_repr()
