"""Batched multi-scene evaluation: DWT-BEM and the baselines on the same simulated scenes.

:func:`run_benchmark` builds B scenes of one organ model, makes B reachable targets (seeded),
and runs every requested method on the same scenes and targets, all scenes of a method as one
batch (one tensor program per control step, not a Python loop over scenes). It returns the
JSON record of the ``dwtbem bench`` contract (see ``architecture.md``)::

    {"config": {...}, "summary": {METHOD: {...}}, "episodes": [{...}, ...]}

``config["provenance"]`` says which code and machine made it
(:func:`torch_dwtbem.provenance.provenance`). Errors are ground truth from the simulator:
image-space modalities in px (contours at their best cyclic shift, curves sample by sample),
3D modalities in mm (RMS over surface nodes); ``surface_error_mm`` is reported for every
modality.
"""

from __future__ import annotations

import dataclasses
import inspect
import math
import sys
from collections.abc import Callable, Mapping, Sequence

import torch

from ._checks import ShapeError
from ._choices import METHODS
from .provenance import provenance
from .servo import ShapeServo, correspond
from .sim.arms import PSMRig
from .sim.feedback import MODALITIES, Feedback, check_occlusion_mode
from .sim.mesh import TetMesh, default_mesh_path
from .sim.plant import Scene
from .sim.scenarios import EpisodeLog, _nan_median, reachable_targets, run_episodes, summarize

__all__ = ["METHODS", "SUCCESS_THRESHOLDS", "make_controller", "run_benchmark", "BenchmarkRun"]


#: success thresholds per modality (px for image feedback, mm for 3D), the issue's table;
#: (complete, occluded)
SUCCESS_THRESHOLDS = {
    "contour": (2.0, 2.0), "curve2d": (2.0, 2.0), "curve3d": (1.5, 1.5), "surface": (1.0, 1.5),
}


class _HoldAtTolerance(torch.nn.Module):
    """DWT-BEM's stop rule for a baseline: hold once the scene's observed error is small.

    A scene whose observed RMS error (feedback units, px or m: what the controller itself
    sees, as ShapeServo's ``info.error``) is <= ``tolerance`` gets a zero command and status
    "converged" with its reason from then on, until :meth:`reset` (or a new batch size: a
    new episode); its condition number is NaN, as for ShapeServo's held scenes. The
    baseline's control law is left alone: it still runs on the whole batch.
    """

    def __init__(self, tolerance: float, unit: str) -> None:
        super().__init__()
        if not tolerance >= 0:
            raise ShapeError(f"tolerance: expected >= 0, got {tolerance}")
        self.tolerance, self.unit = float(tolerance), unit
        self._held: torch.Tensor | None = None
        self._reason: list[str] = []

    def reset(self) -> None:
        self._held, self._reason = None, []

    def _hold(self, error: torch.Tensor, command: torch.Tensor, info):
        """(command, info) with the held scenes' command zeroed; ``error`` (B,), NaN = not
        measured (never held)."""
        B = error.shape[0]
        if self._held is None or self._held.shape[0] != B:
            self._held = torch.zeros(B, dtype=torch.bool)
            self._reason = [""] * B
        errors = error.detach().cpu().tolist()
        for b, e in enumerate(errors):
            if not self._held[b] and e <= self.tolerance:  # (False for NaN)
                self._held[b] = True
                self._reason[b] = (f"error {e:.4g} {self.unit} <= tolerance "
                                   f"{self.tolerance:.4g} {self.unit}; holding")
        held = self._held.to(command.device)
        command = torch.where(held[:, None, None], torch.zeros_like(command), command)
        status = tuple("converged" if h else st
                       for h, st in zip(self._held.tolist(), info.status, strict=True))
        reason = tuple(r if h else base for h, r, base in
                       zip(self._held.tolist(), self._reason, info.reason, strict=True))
        cond = torch.where(held.to(info.jacobian_condition.device),
                           torch.full_like(info.jacobian_condition, float("nan")),
                           info.jacobian_condition)
        return command, dataclasses.replace(info, status=status, reason=reason,
                                            jacobian_condition=cond)


def _signal_rms(current, target) -> torch.Tensor:
    """(B,) RMS distance over the samples seen in both signals (as ShapeServo's
    ``info.error``), NaN for a scene with none seen."""
    both = (current.mask & target.mask.to(current.mask.device)).flatten(1)
    sq = (target.values.to(current.values) - current.values).pow(2).sum(1).flatten(1)
    w = both.to(sq.dtype)
    n = w.sum(1)
    rms = torch.sqrt((w * sq).sum(1) / n.clamp_min(1))
    return torch.where(n > 0, rms, torch.full_like(rms, float("nan")))


class _ShiftCorresponded(_HoldAtTolerance):
    """Give a feature-Jacobian baseline the contour correspondence DWT-BEM also uses, and
    DWT-BEM's stop rule on the corresponded samples.

    Fourier and wavelet feature vectors depend on the contour's start sample; the outline
    from the camera starts anywhere. The current contour is therefore cyclically shifted
    onto the target's parametrisation (shift only: rotation and scale stay in the features, as
    in the original methods) before the baseline sees it.
    """

    def __init__(self, base: torch.nn.Module, tolerance: float, unit: str) -> None:
        super().__init__(tolerance, unit)
        self.base = base

    def reset(self) -> None:
        super().reset()
        self.base.reset()

    def forward(self, current, target, gripper_points):
        if current.kind == "contour":
            current = correspond(current, target)
        command, info = self.base(current, target, gripper_points)
        return self._hold(_signal_rms(current, target), command, info)


class _OnlineFEMWithNodes(_HoldAtTolerance):
    """Online FEM with its idealised feedback: the true nodes, features = observed surface
    nodes (projected to px for image feedback, metres for 3D), target = the target's; DWT-BEM's
    stop rule on the RMS distance per node of these features (``dim`` 2 or 3 per node)."""

    needs_nodes = True

    def __init__(self, servo, observe, target_nodes: torch.Tensor, *, dim: int,
                 tolerance: float, unit: str) -> None:
        super().__init__(tolerance, unit)
        self.servo, self.observe, self.dim = servo, observe, int(dim)
        self.target_features = observe(target_nodes)

    def reset(self) -> None:
        super().reset()
        if hasattr(self.servo, "reset"):
            self.servo.reset()

    def forward(self, current, target, gripper_points, *, nodes):
        command, info = self.servo(current, self.target_features, gripper_points, nodes=nodes)
        B = info.features.shape[0]
        du = (info.target_features - info.features).view(B, -1, self.dim)
        return self._hold(du.pow(2).sum(-1).mean(-1).sqrt(), command, info)


# DWT-BEM estimates nu and its gain online by default for contours and surfaces; feature
# curves run the fixed law. Measured on the 20 liver scenes (docs/results.md): with the
# estimator the curves' nu runs to the bounds of [0, 0.5) and the fitted gain stays near
# its first steps' ~1.2-1.5, and curve2d reached 65 % against 85 % with the fixed law
ESTIMATE_NU = {"contour": True, "surface": True, "curve2d": False, "curve3d": False}


def _estimate_nu_for(modality: str, estimate_nu: bool | None) -> bool:
    """``estimate_nu`` itself, or the modality's default when it is None."""
    return ESTIMATE_NU.get(modality, True) if estimate_nu is None else bool(estimate_nu)


def _servo_defaults(modality: str, occlusion: float, max_iterations: int) -> dict:
    image = modality in ("contour", "curve2d")
    surface = modality == "surface"
    return dict(
        levels=2 if surface else 3,
        level=1 if surface else 3,
        # contours refine to Q = 2 (64 nodes), ShapeServo's default: the paper finds little
        # gain beyond Q = 2, and on seed 0's 20 liver contours Q = 1 (128 nodes) gave the same
        # success (95 %) and final error (0.495 / 0.526 px fixed law / online nu, against
        # 0.522 / 0.537 at Q = 2) for 1.7x / 1.4x the median time per iteration (the two
        # levels run side by side; a Q = 1 step's LU costs 8x a Q = 2 one)
        min_level=2 if modality == "contour" else 1,
        # silhouettes under-predict the needed motion ~2x (docs/method.md section 6); the tracked
        # surface grid sits on the held material and converged fastest at 2 as well; the 3D
        # curve (fixed law, see ESTIMATE_NU) reached 45 / 55 / 55 / 45 % at gains 1 / 2 / 3 / 4
        gain=2.0 if image or surface else 3.0,
        # the 3D curve's model under-predicts some gripper motions much more than others: its
        # commands alternate in the fast directions and creep in the slow ones; a heavy-ball
        # term (beta 0.5) builds the creeping ones up. Chosen on seed 1's 20 scenes (beta 0 /
        # 0.3 / 0.5 / 0.7: 45 / 60 / 70 / 55 %, before the servo's adaptive restart; 70 % with
        # it), not on the benchmark's seed 0
        momentum=0.5 if modality == "curve3d" else 0.0,
        # feature curves correct the BEM's boundary response online (secant.py): paired by
        # scene (dwtbem compare), the corrected final error was lower in 18 / 20 (image
        # curve) and 14 / 20 (3D curve) of seed 0's liver scenes and in 20 / 20 of seed 1's
        # for both (success 90 -> 100 % and 70 -> 100 % there); on contours it was a coin
        # flip on seed 0 (lower in 7-10 / 20) and seed 1's unrotated targets (10 / 20), 13 / 20
        # on seed 1's rotated ones, so contours and surfaces keep the paper's law
        model_update="broyden" if modality in ("curve2d", "curve3d") else "none",
        # image feedback: each gripper also turns by the alignment's angle between current and
        # target (rotated targets rotate the held patches too; without it the turn must come
        # from translations alone, and rotated rows stalled at 3-5 px)
        rotation_gain=1.0 if image else 0.0,
        max_step=60.0 if image else 0.01,
        tolerance=0.3 if image else 2e-4,
        max_iterations=max_iterations,
        min_completeness=0.3,
    )


# set by the benchmark itself (from nu_model and estimate_nu), not through servo_options
_SERVO_OWN = ("nu", "estimator", "adapt_gain", "bem")


def _checked_servo_options(options: Mapping | None) -> dict:
    """``options`` as a dict of :class:`~torch_dwtbem.servo.ShapeServo` keywords."""
    if options is None:
        return {}
    if not isinstance(options, Mapping):
        raise ShapeError(f"servo_options: expected a mapping of ShapeServo keywords, got "
                         f"{type(options).__name__}")
    known = set(inspect.signature(ShapeServo.__init__).parameters) - {"self", *_SERVO_OWN}
    own = sorted(str(k) for k in options if k in _SERVO_OWN)
    if own:
        raise ShapeError(f"servo_options: {own} are set by the benchmark itself: the starting "
                         f"nu by nu_model (dwtbem bench --nu-model), the estimator and "
                         f"adapt_gain by estimate_nu (--estimate-nu / --no-estimate-nu)")
    unknown = sorted(str(k) for k in options if k not in known)
    if unknown:
        raise ShapeError(f"servo_options: unknown ShapeServo keywords {unknown}; expected "
                         f"some of {sorted(known)}")
    return dict(options)


_FFT_SURFACE = "method 'fft': Fourier contour servoing needs a contour or curve, not a surface"


def make_controller(method: str, *, modality: str, scene: Scene, feedback: Feedback,
                    target_nodes: torch.Tensor, occlusion: float = 0.0,
                    max_iterations: int = 60, nu: float = 0.4,
                    estimate_nu: bool | None = None, servo_options: Mapping | None = None):
    """The controller for ``method`` with the benchmark's settings for ``modality``
    (``estimate_nu`` None: the modality's default, :data:`ESTIMATE_NU`; ``servo_options``:
    :class:`~torch_dwtbem.servo.ShapeServo` keywords that replace DWT-BEM's settings)."""
    image = feedback.dim == 2
    estimate_nu = _estimate_nu_for(modality, estimate_nu)
    # the baselines stop as DWT-BEM does: the same tolerance on their observed RMS error
    stop = dict(tolerance=_servo_defaults(modality, occlusion, max_iterations)["tolerance"],
                unit="px" if image else "m")
    if method == "dwt-bem":
        # adaptive gain and online nu (one estimator, one nu per scene), or the fixed law
        options = _servo_defaults(modality, occlusion, max_iterations)
        options.update(_checked_servo_options(servo_options))
        return ShapeServo(nu=torch.full((scene.batch_size,), float(nu), dtype=torch.float64),
                          estimator=True if estimate_nu else None,
                          adapt_gain=estimate_nu, **options)
    if method in ("fft", "dwt-jac"):
        from .baselines import DWTJacServo, FourierServo

        # (no feature-space tolerance: the wrapper holds on the signal error, see stop)
        opts = dict(gain=0.5, exploration_size=5.0 if image else 2e-3,
                    max_step=60.0 if image else 0.01,
                    tolerance=None)
        if method == "fft":
            if modality == "surface":
                raise ShapeError(_FFT_SURFACE)
            return _ShiftCorresponded(FourierServo(harmonics=6, **opts), **stop)
        return _ShiftCorresponded(DWTJacServo(levels=3 if modality != "surface" else 2, **opts),
                                  **stop)
    if method == "online-fem":
        from .baselines import OnlineFEMServo

        ids = torch.as_tensor(scene.mesh.surface_nodes())

        def observe(nodes: torch.Tensor) -> torch.Tensor:
            p = nodes[:, ids]
            if image:
                p, _ = feedback.camera.project(p)
            return p.reshape(p.shape[0], -1)

        servo = OnlineFEMServo.from_scene(scene, observe, nu=nu, gain=1.0,
                                          max_step=0.01, damping=1e-3)
        return _OnlineFEMWithNodes(servo, observe, target_nodes, dim=feedback.dim, **stop)
    raise ShapeError(f"method: expected one of {METHODS}, got {method!r}")


@dataclasses.dataclass
class BenchmarkRun:
    """The JSON record plus the logs (per method) for plotting, and the controllers as the
    episodes left them (e.g. DWT-BEM's estimator window, for ``PoissonEstimator.profile``)."""

    record: dict
    logs: dict[str, EpisodeLog]
    feedback: Feedback
    targets: object
    scene: Scene
    controllers: dict = dataclasses.field(default_factory=dict)


def run_benchmark(
    *,
    mesh: str = "liver",
    modality: str = "contour",
    methods: Sequence[str] = ("dwt-bem",),
    scenes: int = 20,
    seed: int = 0,
    occlusion: float = 0.0,
    max_iterations: int = 60,
    device: str = "cpu",
    material: str = "neo_hookean",
    nu: float = 0.4,
    nu_model: float = 0.4,
    rotation: float = 0.0,
    min_rotation: float = 0.0,
    robot: str = "none",
    estimate_nu: bool | None = None,
    servo_options: Mapping | None = None,
    pixel_noise: float = 0.0,
    depth_noise: float = 0.0,
    occlusion_mode: str = "amodal",
    progress: bool = True,
    on_method: Callable[[dict], None] | None = None,
) -> BenchmarkRun:
    """Run ``methods`` on the same ``scenes`` reachable targets; return the contract's record.

    Args:
        mesh: a model name in ``models/`` (liver, kidney, pancreas) or a path to a .npz.
        modality: contour, curve2d, curve3d or surface.
        methods: any of dwt-bem, fft, dwt-jac, online-fem.
        scenes: B. seed: targets, noise and occluders.
        occlusion: fraction hidden (outline arc for contours/curves, grid points for surfaces).
        max_iterations: per episode.
        device: "cpu" or "cuda" (plant and controllers; rendering stays on the CPU).
        material: the plant: neo_hookean, corotational or linear.
        nu: the plant's true Poisson's ratio. nu_model: the controllers' initial value.
        rotation: largest rigid rotation of the targets about the viewing axis [deg].
        min_rotation: smallest rotation magnitude [deg] (random sign; 0: uniform in
            [-rotation, rotation]).
        robot: "psm" (three simulated PSMs move the grippers) or "none".
        estimate_nu: DWT-BEM estimates nu and its gain online (else both stay fixed); None:
            the modality's default (:data:`ESTIMATE_NU`: on for contours and surfaces, off
            for feature curves).
        servo_options: DWT-BEM's :class:`~torch_dwtbem.servo.ShapeServo` keywords in place
            of the benchmark's (e.g. ``{"slab_underside": "fixed"}``), recorded in the
            config; None: the benchmark's settings.
        pixel_noise: Gaussian noise sigma [px] on every observed image point (outline
            points, curve pixels, surface points before their depth lookup).
        depth_noise: Gaussian noise sigma [m] on observed depths (3D curves, surfaces).
            Both are seeded by ``seed`` (each method sees the same noise); the errors are
            measured on the noise-free ground truth; recorded in the config when nonzero.
        occlusion_mode: "amodal" (hidden outline points keep their true positions, which
            fixes the seen part's sampling) or "modal" (contours: hidden runs closed by their
            chords, as a camera would have to), :class:`~torch_dwtbem.sim.feedback.Feedback`;
            recorded in the config when modal.
        progress: tqdm progress bars on stderr.
        on_method: called after each method but the last with the record so far (its
            config's ``incomplete`` lists the methods still to run), e.g. to save it: a
            crash in a later method then loses only that method's episodes.
    """
    # (first: the commit and start time of the code this process runs, before the targets
    # take their minutes, in which the checkout may move on)
    origin = provenance()
    if modality not in MODALITIES:
        raise ShapeError(f"modality: expected one of {MODALITIES}, got {modality!r}")
    estimate_nu = _estimate_nu_for(modality, estimate_nu)
    # every check before the first episode: a method refused after the others had run
    # threw their results away
    for i, m in enumerate(methods):
        if m not in METHODS:
            raise ShapeError(f"method: expected one of {METHODS}, got {m!r}")
        if m in methods[:i]:
            raise ShapeError(f"method: {m!r} given twice (each method runs once per record)")
    if modality == "surface" and "fft" in methods:
        raise ShapeError(_FFT_SURFACE)
    check_occlusion_mode(occlusion_mode, modality)
    if depth_noise and modality in ("contour", "curve2d"):
        raise ShapeError(f"depth_noise: only for depth feedback (curve3d, surface); a "
                         f"{modality} is seen in the image alone (use pixel_noise)")
    if robot not in ("psm", "none"):
        raise ShapeError(f"robot: expected 'psm' or 'none', got {robot!r}")
    servo_options = _checked_servo_options(servo_options)
    if servo_options and "dwt-bem" in methods:  # their values, before the plant is built
        try:
            ShapeServo(**{**_servo_defaults(modality, occlusion, max_iterations),
                          **servo_options})
        except (TypeError, ValueError) as exc:  # (ShapeError included)
            raise ShapeError(f"servo_options {servo_options}: {exc}") from None
    if device == "cuda" and not torch.cuda.is_available():
        raise ShapeError("device: 'cuda' requested but no CUDA device is available")
    path = mesh if str(mesh).lower().endswith(".npz") else default_mesh_path(mesh)
    tet = TetMesh.load(path)
    scene = Scene(tet, material, nu=nu, batch_size=scenes, device=device)
    feedback = Feedback(tet, modality, scenes, occlusion=occlusion, seed=seed,
                        pixel_noise=pixel_noise, depth_noise=depth_noise,
                        occlusion_mode=occlusion_mode)
    # (a draw the plant cannot reach, e.g. a 3 cm move of a small kidney, is drawn again)
    if progress:  # (minutes of plant solves on a big batch before the first bar)
        print(f"drawing {scenes} reachable targets on the {material} plant ...", file=sys.stderr,
              flush=True)
    def redrawn(b: int, k: int, most: int) -> None:  # (else a long silence: seconds a draw)
        print(f"  scene {b}: the plant cannot reach its target draw; drawing again "
              f"({k} of at most {most})", file=sys.stderr, flush=True)

    targets = reachable_targets(scene, seed=seed, rotation_deg=rotation,
                                min_rotation_deg=min_rotation,
                                on_redraw=redrawn if progress else None)
    threshold = SUCCESS_THRESHOLDS[modality][1 if occlusion > 0 else 0]
    scale = 1.0 if feedback.dim == 2 else 1e3  # report 3D errors in mm
    unit = "px" if feedback.dim == 2 else "mm"
    config = dict(mesh=str(mesh), modality=modality, methods=list(methods), scenes=scenes,
                  seed=seed, occlusion=occlusion, max_iters=max_iterations, device=device,
                  material=material, nu=nu, nu_model=nu_model, rotation=rotation,
                  min_rotation=min_rotation, robot=robot,
                  success_threshold=threshold, error_unit=unit, estimate_nu=estimate_nu,
                  torch_threads=torch.get_num_threads())
    if servo_options:  # (absent otherwise: the records of the benchmark's own settings)
        config["servo_options"] = dict(servo_options)
    for name, sigma in (("pixel_noise", pixel_noise), ("depth_noise", depth_noise)):
        if sigma:  # (likewise: noise-free records keep their config)
            config[name] = float(sigma)
    if occlusion_mode != "amodal":
        config["occlusion_mode"] = occlusion_mode
    # which code and machine made the record (times only compare within one machine and run)
    config["provenance"] = origin
    summary, episodes, logs, controllers = {}, [], {}, {}
    # one rig for all methods, placed on the rest grasp points (reach_targets left the scene
    # at rest); run_episodes resets its joints. A rig built from a previous method's final
    # gripper positions would start every later method's tool tips off the grippers
    rig = PSMRig(scene.gripper_positions) if robot == "psm" else None
    for i, method in enumerate(methods):
        controller = make_controller(method, modality=modality, scene=scene, feedback=feedback,
                                     target_nodes=targets.nodes, occlusion=occlusion,
                                     max_iterations=max_iterations, nu=nu_model,
                                     estimate_nu=estimate_nu, servo_options=servo_options)
        bar = _progress(progress, max_iterations, f"{method} {modality}")
        log = run_episodes(controller, scene, feedback, targets, max_iterations=max_iterations,
                           rig=rig, progress=bar)
        if bar is not None:
            bar.close()
        logs[method], controllers[method] = log, controller
        final = scale * log.error[-1]
        initial = scale * log.error[0]
        surf = 1e3 * log.surface_error[-1]
        nu_last = log.nu[-1] if len(log.nu) else torch.full((scenes,), float("nan"))
        success = final <= threshold
        summary[method] = {
            **summarize(log, threshold, scale=scale),
            "error_unit": unit,
            "surface_error_mm_mean": float(surf.mean()),
            "nu_estimate_mean": _nan_mean(nu_last),
            "condition_median": _nan_median(log.condition),
        }
        # one batch's controller time shared by its scenes: every episode has the summary's
        # median (np.median, mean of the two middle values), not a second median of its own
        seconds = summary[method]["seconds_per_iteration_median"]
        for b in range(scenes):
            episodes.append({
                "method": method, "scene": b, "success": bool(success[b]),
                "initial_error": float(initial[b]), "final_error": float(final[b]),
                "surface_error_mm": float(surf[b]), "iterations": int(log.iterations[b]),
                "seconds_per_iteration": seconds,
                "nu_estimate": float(nu_last[b]), "status": log.status[b],
                "target_rotation_deg": float(torch.rad2deg(targets.rotation[b, 0, 2])),
                "reason": log.reason[b],
            })
        todo = list(methods[i + 1:])
        if on_method is not None and todo:
            on_method({"config": {**config, "incomplete": todo}, "summary": dict(summary),
                       "episodes": list(episodes)})
    record = {"config": config, "summary": summary, "episodes": episodes}
    return BenchmarkRun(record, logs, feedback, targets, scene, controllers)


def _nan_mean(x: torch.Tensor) -> float:
    x = x[torch.isfinite(x)]
    return float(x.mean()) if x.numel() else float("nan")


def _progress(enabled: bool, total: int, desc: str):
    if not enabled:
        return None
    from tqdm.auto import tqdm

    return tqdm(total=total, desc=desc, unit="it", leave=True)


def markdown_table(record: dict) -> str:
    """The summary as a Markdown table."""
    unit = record["config"]["error_unit"]
    rows = ["| method | success | final error [" + unit + "] | surface error [mm] | iterations "
            "| s / iteration / scene | nu estimate | cond(J) median |",
            "|---|---|---|---|---|---|---|---|"]
    for m, s in record["summary"].items():
        rows.append(
            f"| {m} | {100 * s['success_rate']:.0f} % | {s['final_error_mean']:.3g} ± "
            f"{s['final_error_std']:.2g} | {s['surface_error_mm_mean']:.3g} | "
            f"{s['iterations_mean']:.1f} | {_fmt(s['seconds_per_iteration_median'])} | "
            f"{_fmt(s['nu_estimate_mean'])} | {_fmt(s['condition_median'])} |")
    return "\n".join(rows)


def _fmt(x: float | None) -> str:
    # None: a record read back from its JSON file, where non-finite values are null
    return "-" if x is None or not math.isfinite(x) else f"{x:.3g}"
