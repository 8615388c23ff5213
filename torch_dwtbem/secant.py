"""Secant (Broyden) updates and damped least-squares steps, and the servo's online correction
of the BEM's boundary response.

The data-driven baselines learn an interaction Jacobian J (feature change per gripper motion)
from scratch; :class:`SecantCorrection` starts from the one the BEM implies and corrects it
online with the same rank-one rule (method.md section 6, design). The DWT-BEM law
``dp = K A du`` is the least-squares step of the boundary response ``S = A^+ / K`` (the
smallest boundary motion the model explains a gripper motion with): with ``S`` corrected by
Broyden's rule, ``J = A^+ / K + D``, a mode the model under-predicts (an interior gripper
that barely moves the outline, a coupling between grippers) gets the larger step it needs,
where the fixed law creeps or stalls. With ``D = 0`` the step is exactly ``K A du`` (up to the
damping).
"""

from __future__ import annotations

import torch
from torch import Tensor

from ._checks import ShapeError, check_shape

__all__ = ["SecantCorrection", "broyden_update", "damped_solve"]


def broyden_update(
    jacobian: torch.Tensor,
    dp: torch.Tensor,
    df: torch.Tensor,
    *,
    alpha: float = 1.0,
    weights: torch.Tensor | None = None,
    min_motion: float = 0.0,
) -> tuple[torch.Tensor, torch.Tensor]:
    """One Broyden rank-one update of a batch of interaction Jacobians.

    ``J + alpha w * (df - J dp) dp^T / (dp^T dp)``; scenes whose motion ``||dp||`` is at
    most ``min_motion`` keep their Jacobian (a tiny dp makes the secant meaningless).

    Args:
        jacobian: (B, F, D) current estimate.
        dp: (B, D) measured actuator displacement since the last update.
        df: (B, F) measured feature change over the same interval.
        alpha: step in (0, 1]; 1 makes the new J reproduce (dp, df) exactly.
        weights: (B, F) optional per-feature trust in [0, 1] (0 = feature not observed:
            its row is left unchanged).
        min_motion: skip threshold on ``||dp||``.

    Returns:
        the updated Jacobian (B, F, D) and a (B,) bool mask of the scenes updated.

    Example:
        >>> J = torch.zeros(1, 3, 2)
        >>> J2, upd = broyden_update(J, torch.tensor([[1.0, 0.0]]), torch.ones(1, 3))
        >>> J2[0, :, 0].tolist(), bool(upd)
        ([1.0, 1.0, 1.0], True)
    """
    s = check_shape(jacobian, ["B", "F", "D"], "jacobian")
    check_shape(dp, [s["B"], s["D"]], "dp")
    check_shape(df, [s["B"], s["F"]], "df")
    if weights is not None:
        check_shape(weights, [s["B"], s["F"]], "weights")
    if not 0.0 < alpha <= 1.0:
        raise ShapeError(f"alpha: expected a value in (0, 1], got {alpha}")
    norm2 = (dp * dp).sum(-1)
    updated = norm2.sqrt() > min_motion
    residual = df - torch.einsum("bfd,bd->bf", jacobian, dp)
    if weights is not None:
        residual = residual * weights
    scale = torch.where(updated, alpha / norm2.clamp_min(torch.finfo(dp.dtype).tiny), 0.0)
    delta = residual.unsqueeze(-1) * dp.unsqueeze(-2) * scale[:, None, None]
    return jacobian + delta, updated


def damped_solve(
    jacobian: torch.Tensor, error: torch.Tensor, damping: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """Damped least-squares step ``x = J^T (J J^T + lam I)^-1 e`` through one SVD.

    ``lam = damping * sigma_max(J)^2`` (relative, so the damping is unit-free).

    Args:
        jacobian: (B, F, D).
        error: (B, F).

    Returns:
        x (B, D) and the condition number (B,) sigma_max / sigma_min over the min(F, D)
        singular values, as ``torch.linalg.cond`` (inf if rank deficient).
    """
    u, s, vh = torch.linalg.svd(jacobian, full_matrices=False)  # s (B, K), K = min(F, D)
    smax = s[:, 0]
    smin = s[:, -1]
    inf = torch.full_like(smax, float("inf"))
    # rank deficient as matrix_rank counts it (a zero column left smin at round-off, ~1e-17
    # of smax, and cond read 3e16 instead of inf)
    rank_tol = smax * max(jacobian.shape[-2:]) * torch.finfo(s.dtype).eps
    cond = torch.where(smin > rank_tol, smax / smin.clamp_min(torch.finfo(s.dtype).tiny), inf)
    lam = (damping * smax**2).unsqueeze(-1)
    denom = s**2 + lam
    gain = torch.where(denom > 0, s / denom.clamp_min(torch.finfo(s.dtype).tiny), 0.0)
    proj = torch.einsum("bfk,bf->bk", u, error) * gain
    return torch.einsum("bkd,bk->bd", vh, proj), cond


class SecantCorrection:
    """Per-scene Broyden correction ``D`` of the BEM's boundary response, and its step.

    State per reconstruction level Q (a level change starts the scene's correction again:
    its nodes are others): ``D`` (B, N d, G d), the last nodes (B, N, d), which of them were
    seen (B, N) and the last gripper points (B, G, d). :meth:`step` is called once per level
    group and call of the servo, between :meth:`begin` and :meth:`end`.

    Args:
        damping: relative Tikhonov damping of the least-squares step
            (:func:`damped_solve`: ``lam = damping * sigma_max(J)^2``).
        min_motion: relative skip threshold: a scene's update is skipped when its gripper
            motion is at most ``min_motion`` times the RMS spread of its nodes about their
            mean (a tiny motion makes the secant noise).
    """

    def __init__(self, damping: float = 1e-3, min_motion: float = 1e-3) -> None:
        if not damping >= 0:
            raise ShapeError(f"damping: expected >= 0, got {damping!r}")
        if not min_motion >= 0:
            raise ShapeError(f"min_motion: expected >= 0, got {min_motion!r}")
        self.damping, self.min_motion = float(damping), float(min_motion)
        self.reset()

    def reset(self) -> None:
        """Forget every correction (a new episode)."""
        self._state: dict[int, dict[str, Tensor]] = {}
        self._level: Tensor | None = None  # (B,) level of each scene's last step, -1: none

    def begin(self, B: int, device) -> None:
        """Start a servo call on ``B`` scenes: scenes that take no :meth:`step` in this call
        (held by a model error, not observed) start again at their next step."""
        if self._level is None or self._level.shape[0] != B:
            self.reset()
            self._level = torch.full((B,), -1, dtype=torch.long, device=device)
        self._stepped = torch.zeros(B, dtype=torch.bool, device=device)

    def end(self) -> None:
        """Close the call begun by :meth:`begin`."""
        self._level = torch.where(self._stepped, self._level, -1)

    def step(self, q: int, idx: Tensor, A: Tensor, du: Tensor, nodes: Tensor, points: Tensor,
             gain: Tensor, *, seen: Tensor | None = None, usable: Tensor | None = None) -> Tensor:
        """The corrected step for scenes ``idx`` at level ``q``.

        Args:
            q: level. idx: (n,) scene indices of the batch.
            A: (n, G d, N d) BEM Jacobian (node-major columns, gripper-major rows).
            du: (n, N, d) desired nodal motion. nodes: (n, N, d) current nodes (the frame
                du is in). points: (n, G, d) gripper points now (their change since the
                scene's last step is the measured motion).
            gain: (n,) the law's gain K.
            seen: (n, N) bool, the nodes observed now (None: all); the rows of nodes hidden
                now or at the scene's last step are not updated (their motion is
                interpolated, not measured).
            usable: (n,) bool, False where this step's observation must not update ``D``
                (a stand-in for an unobserved scene): those scenes start again at their next
                step; None: all usable.

        Returns:
            (n, G, d) the step ``J^+ du`` with ``J = A^+ / K + D`` (damped).
        """
        n, N, d = nodes.shape
        G = points.shape[1]
        B = self._level.shape[0]
        st = self._state.get(q)
        if st is None or st["D"].shape[1:] != (N * d, G * d):
            st = self._state[q] = {"D": A.new_zeros(B, N * d, G * d),
                                   "nodes": A.new_zeros(B, N, d), "points": A.new_zeros(B, G, d),
                                   "seen": torch.ones(B, N, dtype=torch.bool, device=A.device)}
        fresh = self._level[idx] != q
        D = torch.where(fresh[:, None, None], 0.0, st["D"][idx])
        model = torch.linalg.pinv(A) / gain[:, None, None]  # (n, N d, G d)
        dp = (points - st["points"][idx]).reshape(n, G * d)
        spread = (nodes - nodes.mean(1, keepdim=True)).pow(2).sum(-1).mean(-1).sqrt()  # (n,)
        keep = ~fresh & (dp.norm(dim=-1) > self.min_motion * spread)
        if usable is not None:
            keep = keep & usable
        dp = torch.where(keep[:, None], dp, 0.0)  # zero motion: broyden_update skips the scene
        seen_now = torch.ones(n, N, dtype=torch.bool, device=A.device) if seen is None else seen
        both = seen_now & st["seen"][idx]  # measured at both steps
        weights = None if bool(both.all()) else both.to(A.dtype).repeat_interleave(d, 1)
        J, _ = broyden_update(model + D, dp, (nodes - st["nodes"][idx]).reshape(n, N * d),
                              weights=weights)
        st["D"][idx] = J - model
        st["nodes"][idx], st["points"][idx], st["seen"][idx] = nodes, points, seen_now
        # (a stand-in's nodes are no measurement to take the next motion from)
        self._level[idx] = q if usable is None else torch.where(usable, q, -1)
        self._stepped[idx] = True
        step, _ = damped_solve(J, du.reshape(n, N * d), self.damping)
        return step.reshape(n, G, d)
