"""Reachable shape targets and a batched closed-loop episode runner.

A target is made by moving the plant's grippers (random in-plane displacements of 1 to 3 cm,
optionally plus a rigid rotation of the gripper configuration about the viewing axis) and
recording the tissue's equilibrium: it is reachable by construction. The runner then resets
the plant and closes the loop: observe -> controller -> (PSMs) -> plant, batched over scenes,
recording ground-truth errors (never the occluded observation) and per-iteration timing.
"""

from __future__ import annotations

import dataclasses
import math
import time

import numpy as np
import torch
from torch import Tensor

from .._checks import ShapeError
from .arms import PSMRig
from .feedback import Feedback, surface_error
from .plant import EquilibriumError

__all__ = ["Targets", "EpisodeLog", "make_targets", "reach_targets", "reachable_targets",
           "run_episodes", "summarize"]


@dataclasses.dataclass(frozen=True)
class Targets:
    """Reachable targets for B scenes.

    Attributes:
        delta: (B, G, 3) gripper translations that produce the target [m].
        rotation: (B, G, 3) gripper axis-angle rotations [rad].
        nodes: (B, V, 3) the target tissue state (ground truth).
    """

    delta: Tensor
    rotation: Tensor
    nodes: Tensor


def make_targets(scene, *, seed: int = 0, min_move: float = 0.01, max_move: float = 0.03,
                 rotation_deg: float = 0.0, min_rotation_deg: float = 0.0) -> tuple[Tensor, Tensor]:
    """Random gripper motions (delta, rotation), each (B, G, 3), for ``scene``'s batch.

    Each gripper moves in the horizontal (image) plane by a random direction and a length
    uniform in [min_move, max_move]; with ``rotation_deg`` > 0 the gripper configuration is also
    rotated rigidly about the vertical (viewing) axis through its centroid at rest by an angle of
    random sign whose magnitude is uniform in [min_rotation_deg, rotation_deg] (and each gripper
    turns by the same angle); min_rotation_deg = 0 gives the angle uniform in
    [-rotation_deg, rotation_deg].
    """
    if not 0 <= min_move <= max_move:
        raise ShapeError(f"min_move, max_move: expected 0 <= min <= max, got {min_move}, {max_move}")
    if not 0 <= min_rotation_deg <= rotation_deg <= 180:  # (NaN fails too)
        raise ShapeError("min_rotation_deg, rotation_deg: expected 0 <= min <= max <= 180 "
                         f"(magnitudes [deg]), got {min_rotation_deg}, {rotation_deg}")
    g = torch.Generator().manual_seed(seed)
    B, G = scene.batch_size, scene.num_grippers
    # the grippers at rest: the motions are applied from rest (reach_targets resets the
    # scene), so a scene left elsewhere rotated its targets about the wrong centroid (on the
    # CPU with the generator's draws: the targets are host data, moved by the plant)
    pos = scene.rest_gripper_positions.detach().to("cpu", torch.float64)
    phi = 2 * math.pi * torch.rand(B, G, generator=g, dtype=torch.float64)
    length = min_move + (max_move - min_move) * torch.rand(B, G, generator=g, dtype=torch.float64)
    delta = torch.stack([length * phi.cos(), length * phi.sin(), torch.zeros_like(phi)], -1)
    rotation = torch.zeros_like(delta)
    if rotation_deg > 0:
        v = 2 * torch.rand(B, generator=g, dtype=torch.float64) - 1  # sign and magnitude
        lo, hi = math.radians(min_rotation_deg), math.radians(rotation_deg)
        theta = torch.sign(v) * (lo + (hi - lo) * v.abs())  # = hi v when lo = 0
        c, s = theta.cos()[:, None], theta.sin()[:, None]
        rel = pos - pos.mean(1, keepdim=True)
        rot_xy = torch.stack([c * rel[..., 0] - s * rel[..., 1], s * rel[..., 0] + c * rel[..., 1]], -1)
        delta[..., :2] += rot_xy - rel[..., :2]
        rotation[..., 2] = theta[:, None]
    return delta, rotation


_REACH_STEPS = 4  # load increments of reach_targets


def reach_targets(scene, delta: Tensor, rotation: Tensor, *, steps: int = _REACH_STEPS) -> Targets:
    """Move the plant to the targets in ``steps`` increments, record them, reset the plant."""
    scene.reset()
    for _ in range(steps):
        scene.move_grippers(delta / steps, rotation / steps)
    nodes = scene.nodes.clone()
    scene.reset()
    return Targets(delta, rotation, nodes)


def reachable_targets(scene, *, seed: int = 0, redraws: int = 10, on_redraw=None,
                      **draw) -> Targets:
    """:func:`make_targets` then :func:`reach_targets`, drawing again for a scene whose draw the
    plant cannot bring to equilibrium (a move too large for a small organ inverts elements):
    its k-th new draw is that scene's row of ``make_targets(scene, seed=seed + 7919 k)``, the
    other scenes keep theirs, so every target is reachable and a batch without such a scene
    gets exactly its first draw.

    Args:
        scene: the plant. seed: the draw. redraws: most new draws per scene (then an
            :class:`~torch_dwtbem.sim.plant.EquilibriumError` naming the scene propagates).
        on_redraw: optional ``f(scene_index, draw, redraws)`` called before each new draw
            (each failed draw costs the plant's load-step splits: seconds per scene).
        **draw: :func:`make_targets`'s options (min_move, max_move, rotation_deg, ...).
    """
    delta, rotation = make_targets(scene, seed=seed, **draw)
    k = 0
    drawn = [0] * scene.batch_size
    while True:
        try:
            return reach_targets(scene, delta, rotation)
        except EquilibriumError as exc:
            scene.reset()
            if exc.scene is None or drawn[exc.scene] >= redraws:
                raise
            alone = getattr(scene, "failing_increment", None)  # (a stand-in may lack it)
            if alone is None:  # the failing scene only: the next batch run finds the next
                failing = {exc.scene: 0}
            else:
                # every scene's own outcome (the scenes are independent): the batch would
                # report, attempt by attempt, the first failure in (load step, scene) order;
                # follow that order here, re-solving only the scene drawn again, instead of the
                # whole batch once per failure (64 kidney scenes: six full re-runs, 245 s)
                failing = {b: i for b in range(scene.batch_size) if (i := alone(
                    b, delta[b], rotation[b], _REACH_STEPS)) is not None}
                failing.setdefault(exc.scene, 0)  # (the batch's own verdict stands)
            delta, rotation = delta.clone(), rotation.clone()
            while failing:
                b = min(failing, key=lambda i: (failing[i], i))
                k += 1
                drawn[b] += 1
                if on_redraw is not None and drawn[b] <= redraws:
                    on_redraw(b, drawn[b], redraws)
                if drawn[b] > redraws:
                    raise EquilibriumError(f"scene {b}: the plant reaches none of its {redraws} "
                                           f"new target draws either", scene=b) from exc
                d2, r2 = make_targets(scene, seed=seed + 7919 * k, **draw)
                delta[b], rotation[b] = d2[b], r2[b]
                i = None if alone is None else alone(b, delta[b], rotation[b], _REACH_STEPS)
                if i is None:
                    del failing[b]
                else:
                    failing[b] = i


@dataclasses.dataclass
class EpisodeLog:
    """What an episode batch recorded (K iterations run, B scenes).

    Attributes:
        error: (K+1, B) ground-truth feedback-space error (px or m) before each iteration and
            after the last.
        surface_error: (K+1, B) RMS surface-node distance to the target [m].
        seconds: (K,) controller wall time per iteration for the whole batch [s].
        observe_seconds, plant_seconds: (K,) observation and plant time per iteration [s].
        nu: (K, B) the controller's Poisson's ratio estimate (NaN if it has none).
        condition: (K, B) the controller's Jacobian condition number (NaN if none).
        status, reason: final per-scene supervisor status and reason ("plant_failed" when
            the plant found no equilibrium for a commanded move: that scene is stopped where
            it was and the others go on).
        iterations: (B,) iterations until the scene's final hold (K if it ended running); a
            scene that resumed counts from its last hold (noise-free holds last).
        unit: "px" or "m".
        tips: list of (B, G, 3) tool-tip / gripper positions per iteration [m] (on the CPU).
    """

    error: Tensor
    surface_error: Tensor
    seconds: Tensor
    observe_seconds: Tensor
    plant_seconds: Tensor
    nu: Tensor
    condition: Tensor
    status: tuple[str, ...]
    reason: tuple[str, ...]
    iterations: Tensor
    unit: str
    tips: list


def _controller_call(controller, current, target, points, scene):
    """Call a controller with the servo interface; online FEM also gets the nodes."""
    if getattr(controller, "needs_nodes", False):
        return controller(current, target, points, nodes=scene.nodes)
    return controller(current, target, points)


# the statuses of a scene still moving (servo and baselines); any other is a hold
_ACTIVE = ("running", "refining", "exploring", "servoing")


def _nan_median(x: torch.Tensor) -> float:
    """Median of the non-NaN entries of ``x`` (any shape), NaN if none.

    inf counts (a rank-deficient Jacobian's condition number is a value, not a gap). The
    np.median convention that summarize and the figure use: the mean of the two middle
    values (not Tensor.median's lower one; not torch.quantile, whose interpolation gives NaN
    as soon as a middle value is inf).
    """
    x = x.detach().double().flatten()
    x = x[~torch.isnan(x)].sort().values
    n = x.numel()
    if n == 0:
        return float("nan")
    return float(x[n // 2]) if n % 2 else float((x[n // 2 - 1] + x[n // 2]) / 2)


def run_episodes(
    controller,
    scene,
    feedback: Feedback,
    targets: Targets,
    *,
    max_iterations: int = 60,
    rig: PSMRig | None = None,
    progress=None,
    stop_when_held: bool = True,
) -> EpisodeLog:
    """Close the loop on B scenes at once until every scene is held or the iteration limit.

    Args:
        controller: ``controller(current, target, gripper_points) -> (command, info)``
            (:class:`~torch_dwtbem.servo.ShapeServo` or a baseline).
        scene: the plant (:class:`~torch_dwtbem.sim.Scene`), reset here.
        feedback: the modality's :class:`Feedback` (its noise restarted here).
        targets: from :func:`reach_targets`.
        max_iterations: iteration limit.
        rig: PSMs in the loop, or None (grippers move exactly as commanded).
        progress: a tqdm-like object with ``update()`` and ``set_postfix_str()``, or None.
        stop_when_held: stop early once every scene's status is a hold.

    Returns:
        :class:`EpisodeLog`.
    """
    scene.reset()
    feedback.reset_noise()  # (every method of a run sees the same noise)
    if rig is not None:
        rig.reset()
    if hasattr(controller, "reset"):
        controller.reset()
    device = scene.nodes.device
    target_signal = feedback.observe(targets.nodes, truth=True).to(device=device)
    feedback.place_occluders(scene.nodes)
    B = scene.batch_size
    errors = [feedback.truth_error(scene.nodes, target_signal, targets.nodes)]
    surf = [surface_error(scene.nodes, targets.nodes, feedback.mesh)]
    seconds, obs_s, plant_s, nus, conds, tips = [], [], [], [], [], [scene.gripper_positions.cpu()]
    held_at = torch.full((B,), -1, dtype=torch.long)
    failed = torch.zeros(B, dtype=torch.bool)  # scenes whose plant could not follow
    status = reason = ("running",) * B
    for k in range(max_iterations):
        t0 = time.perf_counter()
        current = feedback.observe(scene.nodes).to(device=device)
        points = feedback.gripper_points(scene.gripper_positions)
        t1 = time.perf_counter()
        command, info = _controller_call(controller, current, target_signal, points, scene)
        t2 = time.perf_counter()
        delta, rotation = feedback.to_world(command, scene.gripper_positions)
        keep = (~failed).to(device=delta.device, dtype=delta.dtype)[:, None, None]
        delta, rotation = delta * keep, rotation * keep
        if rig is not None:
            q_before = rig.q.clone()
            delta, rotation = rig.move(delta, rotation)
        while True:
            try:
                scene.move_grippers(delta, rotation)
                break
            except EquilibriumError as exc:
                # the plant cannot follow this scene's command (elements would invert): stop
                # that scene where it is, as a real system would, and move the others
                b = exc.scene
                if b is None or bool(failed[b]):
                    raise
                failed[b] = True
                delta, rotation = delta.clone(), rotation.clone()
                delta[b], rotation[b] = 0.0, 0.0
                if rig is not None:
                    G = rig.num_arms
                    rig.q[b * G:(b + 1) * G] = q_before[b * G:(b + 1) * G]
        t3 = time.perf_counter()
        obs_s.append(t1 - t0)
        seconds.append(t2 - t1)
        plant_s.append(t3 - t2)
        status = tuple("plant_failed" if f else st for st, f in
                       zip(getattr(info, "status", ("running",) * B), failed.tolist(),
                           strict=True))
        reason = tuple("the plant found no equilibrium for a commanded move; scene stopped"
                       if f else r for r, f in
                       zip(getattr(info, "reason", ("",) * B), failed.tolist(), strict=True))
        nu = getattr(info, "nu", None)
        nus.append(nu.detach().to(torch.float64).expand(B).cpu() if nu is not None
                   else torch.full((B,), float("nan")))
        cond = getattr(info, "jacobian_condition", None)
        conds.append(cond.detach().to(torch.float64).cpu() if cond is not None
                     else torch.full((B,), float("nan")))
        errors.append(feedback.truth_error(scene.nodes, target_signal, targets.nodes))
        surf.append(surface_error(scene.nodes, targets.nodes, feedback.mesh))
        tips.append(scene.gripper_positions.cpu())
        held = torch.tensor([s not in _ACTIVE for s in status])
        # the start of the hold that lasts: a scene can resume (a supervisor's hold is
        # re-decided every step, and noise can lift a held scene's observed error again)
        held_at = torch.where(held, torch.where(held_at < 0, k + 1, held_at), -1)
        if progress is not None:
            progress.update(1)
            progress.set_postfix_str(
                f"error {_nan_median(errors[-1]):.3g} {feedback.unit}" if feedback.unit == "px"
                else f"error {1e3 * _nan_median(errors[-1]):.3g} mm")
        if stop_when_held and bool(held.all()):
            break
    K = len(seconds)
    iterations = torch.where(held_at < 0, torch.tensor(K), held_at)
    if K == max_iterations:
        # the loop's limit ends the episode: a scene still moving there timed out (with the
        # servo's limit equal to the loop's, the supervisor's own timeout came one call
        # later, so records ended "running" with no reason)
        reason = tuple(f"{max_iterations} iterations reached (the episode's limit)"
                       if s in _ACTIVE else r for s, r in zip(status, reason, strict=True))
        status = tuple("timeout" if s in _ACTIVE else s for s in status)
    return EpisodeLog(
        error=torch.stack(errors).cpu(), surface_error=torch.stack(surf).cpu(),
        seconds=torch.tensor(seconds), observe_seconds=torch.tensor(obs_s),
        plant_seconds=torch.tensor(plant_s), nu=torch.stack(nus) if nus else torch.empty(0, B),
        condition=torch.stack(conds) if conds else torch.empty(0, B), status=status,
        reason=reason, iterations=iterations, unit=feedback.unit, tips=tips,
    )


def summarize(log: EpisodeLog, threshold: float, *, scale: float = 1.0) -> dict:
    """Success and error statistics of a log; errors times ``scale`` (e.g. 1e3: m -> mm),
    ``threshold`` in the scaled unit; seconds per iteration and scene (the batch's time over
    its scenes)."""
    final = scale * log.error[-1]
    success = final <= threshold
    return {
        "success_rate": float(success.double().mean()),
        "final_error_mean": float(final.mean()),
        "final_error_std": float(final.std()) if final.numel() > 1 else 0.0,
        "iterations_mean": float(log.iterations.double().mean()),
        "seconds_per_iteration_median": float(np.median(log.seconds.numpy()))
        / max(log.error.shape[1], 1) if len(log.seconds) else float("nan"),
    }
