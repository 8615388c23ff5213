"""Write the research notebooks from the Python source below (outputs stripped).

The notebooks are generated so that they are easy to review and maintain: edit the cells here,
then run ``python notebooks/_build.py`` (from anywhere) and commit the ``.ipynb`` files. Every
notebook starts with a settings cell whose small defaults run in seconds on a CPU;
``DWTBEM_NB_FAST=1`` (what ``tests/test_notebooks.py`` sets) makes them smaller still, and
``DWTBEM_NB_<NAME>`` overrides a single setting (e.g. ``DWTBEM_NB_ITERS=40``).

Cells are written with ``nbformat`` without outputs, execution counts or widget state.
"""

from __future__ import annotations

import pathlib
import textwrap

import nbformat

HERE = pathlib.Path(__file__).resolve().parent

# The settings helper shared by every notebook (first code cell).
SETTINGS = '''\
import os

FAST = os.environ.get("DWTBEM_NB_FAST", "0") == "1"


def setting(name, default, fast):
    """DWTBEM_NB_<NAME> if set, else the fast or the default value (same type)."""
    value = os.environ.get(f"DWTBEM_NB_{name}")
    if value is None:
        return fast if FAST else default
    return type(default)(value)

'''


def md(text: str):
    return nbformat.v4.new_markdown_cell(textwrap.dedent(text).strip("\n"))


def code(text: str):
    cell = nbformat.v4.new_code_cell(textwrap.dedent(text).strip("\n"))
    cell.outputs = []
    cell.execution_count = None
    return cell


def settings(body: str):
    return code(SETTINGS + textwrap.dedent(body).strip("\n"))


# ---------------------------------------------------------------------------------------------
# 01: wavelet shape signals and occlusion
# ---------------------------------------------------------------------------------------------

NB01 = [
    md("""
    # 1. Wavelet shape signals and occlusion

    DWT-BEM describes a deformable object by a **shape signal**: for a contour, the closed
    outline `x(s), y(s)` resampled by arc length to `N = 2^n` samples. Its Haar wavelet
    transform splits the shape into a coarse approximation (the block means of `2^J`
    samples, which become the boundary nodes of the BEM) and details that keep their position
    along the outline. When an instrument hides part of the tissue, a **mask** travels with
    the samples and with every coefficient, so that filled-in values are never trusted as data.

    This notebook renders a liver silhouette with the simulator's camera, builds the signal,
    checks the Haar coefficients against PyWavelets, shows the nodes at every level `Q`, and
    then hides a quarter of the outline.
    """),
    settings("""
    N_SAMPLES = setting("N_SAMPLES", 256, 128)   # arc-length samples (a power of two)
    LEVELS = setting("LEVELS", 3, 3)             # Haar decomposition levels J
    OCCLUSION = setting("OCCLUSION", 0.25, 0.25)  # fraction of the outline hidden
    """),
    code("""
    %matplotlib inline
    import matplotlib.pyplot as plt
    import numpy as np
    import pywt
    import torch

    from torch_dwtbem import ShapeSignal, WaveletShape, haar_dwt1d, haar_idwt1d, propagate_mask1d
    from torch_dwtbem.sim import (
        TetMesh,
        default_camera_for,
        default_mesh_path,
        draw_occluders,
        observe_contour,
        occluder_hiding_outline,
    )
    """),
    md("""
    ## A rendered silhouette

    The default organ model is a tetrahedral liver in metres. `default_camera_for` puts a
    1280 x 720 pinhole camera 0.5 m above it (f = 1322 px, about 0.33 mm per pixel);
    `observe_contour` fills the projected surface triangles and traces the outline with
    OpenCV: pixel coordinates `(x, y)`, ordered, not closed, with a positive shoelace area.
    """),
    code("""
    mesh = TetMesh.load(default_mesh_path("liver"))
    camera = default_camera_for(mesh.nodes)
    faces = mesh.surface_faces()
    obs = observe_contour(camera, mesh.nodes, faces, smooth=2.0)
    print(f"{mesh.num_nodes} nodes, {mesh.num_tets} tets; outline of {len(obs.points)} pixels")

    fig, ax = plt.subplots(figsize=(7, 4))
    ax.imshow(obs.silhouette.mask, cmap="gray")
    ax.plot(*obs.points.T, "r-", lw=1, label="outline")
    ax.plot(*obs.points[0], "yo", label="start")
    ax.set_title("liver silhouette from the simulator camera")
    ax.set_xlabel("x [px]")
    ax.set_ylabel("y [px]")
    ax.legend(loc="lower right")
    plt.show()
    """),
    md("""
    ## The shape signal

    `ShapeSignal.contour` resamples the outline uniformly in arc length (batch of one, so the
    points are `(B, P, 2)`); `values` is `(B, C, N)` with the two coordinate channels.
    """),
    code("""
    points = torch.as_tensor(obs.points)[None]              # (1, P, 2) in px
    signal = ShapeSignal.contour(points, N_SAMPLES)
    print("values", tuple(signal.values.shape), "mask", tuple(signal.mask.shape),
          "completeness", signal.completeness.tolist())

    fig, ax = plt.subplots(figsize=(7, 2.5))
    ax.plot(signal.values[0, 0], label="x(s)")
    ax.plot(signal.values[0, 1], label="y(s)")
    ax.set_xlabel("sample k (arc length)")
    ax.set_ylabel("px")
    ax.legend()
    plt.show()
    """),
    md("""
    ## Haar coefficients, the same as PyWavelets

    One level is `a[k] = (x[2k] + x[2k+1]) / sqrt 2`, `d[k] = (x[2k] - x[2k+1]) / sqrt 2`;
    `haar_dwt1d` returns `[cA_J, cD_J, ..., cD_1]` in `pywt.wavedec`'s order and values, over
    any leading dimensions, and `haar_idwt1d` inverts it.
    """),
    code("""
    coeffs = haar_dwt1d(signal.values, LEVELS)
    reference = pywt.wavedec(signal.values.numpy(), "haar", level=LEVELS)
    for name, ours, ref in zip(["cA_J"] + [f"cD_{j}" for j in range(LEVELS, 0, -1)],
                               coeffs, reference, strict=True):
        scale = np.abs(ref).max()
        print(f"{name:5s} {tuple(ours.shape)}  max |ours - pywt| / max |pywt| = "
              f"{np.abs(ours.numpy() - ref).max() / scale:.1e}")
    err = (haar_idwt1d(coeffs) - signal.values).abs().max().item()
    print(f"reconstruction error {err:.1e} px")
    """),
    md("""
    ## Boundary nodes at level Q

    `2^(-Q/2)` times the level-`Q` approximation is the mean of each block of `2^Q` samples:
    these block means are the nodes the BEM uses (`N / 2^Q` of them). `Q = 0` is the signal
    itself, `Q = J` the coarsest polygon. A coefficient difference is a local shape difference
    at a known place along the outline, which Fourier descriptors cannot give.
    """),
    code("""
    shape = WaveletShape.from_signal(signal, LEVELS)
    fig, axes = plt.subplots(1, LEVELS + 1, figsize=(3.2 * (LEVELS + 1), 2.6), sharey=True)
    for q, ax in enumerate(axes):
        nodes = shape.nodes(q)[0]                            # (N / 2^Q, 2)
        ax.plot(*signal.points[0].T, "-", color="0.8", lw=3)
        ax.plot(*torch.cat([nodes, nodes[:1]]).T, ".-", ms=4)
        ax.set_title(f"Q = {q}: {len(nodes)} nodes")
        ax.set_xlabel("x [px]")
        ax.set_aspect("equal")
    axes[0].set_ylabel("y [px]")
    axes[0].invert_yaxis()   # image coordinates, y down (the axes share y: invert once)
    plt.show()
    """),
    md("""
    ## Occlusion: masks, fill-in and completeness

    An instrument band over a contiguous arc hides `OCCLUSION` of the outline. The camera is
    amodal (it reports every outline point with a `visible` flag); `ShapeSignal` marks a
    sample observed when both ends of its input segment are visible and fills unobserved runs
    by linear interpolation between the observed ends. The completeness `eta` is the
    observed fraction of the domain, here relative to the complete target's samples.
    """),
    code("""
    band = occluder_hiding_outline(obs.points, OCCLUSION, start=0.1)
    seen = observe_contour(camera, mesh.nodes, faces, occluders=[band], smooth=2.0)
    visible = torch.as_tensor(seen.visible)[None]            # (1, P) bool
    occluded = ShapeSignal.contour(torch.as_tensor(seen.points)[None], N_SAMPLES, mask=visible)
    print(f"visible outline points {visible.double().mean():.3f}; completeness "
          f"{occluded.completeness.item():.3f}; relative to the target "
          f"{occluded.completeness_relative_to(signal).item():.3f}")

    hidden = ~occluded.mask[0]
    fig, axes = plt.subplots(1, 2, figsize=(12, 3.8))
    axes[0].imshow(seen.silhouette.visible, cmap="gray")
    axes[0].contour(draw_occluders(camera, [band]), levels=[0.5], colors="c")
    axes[0].set_title("what the camera segments (instrument in cyan)")
    p = occluded.points[0]
    axes[1].plot(*signal.points[0].T, "-", color="0.75", lw=4, label="true outline")
    axes[1].plot(*p[~hidden].T, "b.", ms=3, label="observed samples")
    axes[1].plot(*p[hidden].T, "r.", ms=3, label="filled in (mask False)")
    axes[1].set_aspect("equal")
    axes[1].invert_yaxis()
    axes[1].set_xlabel("x [px]")
    axes[1].set_ylabel("y [px]")
    # (outside the axes: inside, it covers part of the outline)
    axes[1].legend(loc="center left", bbox_to_anchor=(1.02, 0.5), fontsize=8)
    axes[1].set_title("the occluded shape signal")
    plt.show()
    """),
    md("""
    ## Mask propagation

    Every coefficient covers a block of `2^j` samples; its mask value is the observed fraction
    of that block (`propagate_mask1d`). A node is visible when its block is more than half
    observed (`WaveletShape.node_mask`); differences at invisible nodes are masked out of the
    errors and of the control. The distances below compare the occluded signal with the
    complete one. The filled-in samples are a chord across the gap, far from the true arc, but
    the masked RMS distance ignores them entirely; the wavelet distance weighs each coefficient
    by its observed fraction, so only the partly observed blocks at the ends of the gap count.
    The cell prints how many there are: when the gap starts and ends on block boundaries there
    are none, and both distances are exactly 0.
    """),
    code("""
    fractions = propagate_mask1d(occluded.mask, LEVELS)      # [f_J, f_J, f_{J-1}, ..., f_1]
    occ_shape = WaveletShape.from_signal(occluded, LEVELS)
    fig, ax = plt.subplots(figsize=(8, 2.6))
    # each coefficient's value drawn over its block of samples [k 2^j, (k + 1) 2^j); the
    # levels coincide where the gap's ends fall on their block boundaries, so the coarser
    # levels are drawn thicker and dashed underneath
    styles = {LEVELS: ("C0", 5.0, "-"), 2: ("C1", 3.0, "--"), 1: ("C2", 1.5, "-")}
    for j, f in zip(range(LEVELS, 0, -1), fractions[1:], strict=True):
        n = f.shape[-1]
        color, width, line = styles.get(j, (None, 1.5, "-"))
        edges = np.arange(n + 1) * N_SAMPLES / n
        ax.stairs(f[0], edges, color=color, lw=width, ls=line, label=f"level {j}")
    ax.stairs(occluded.mask[0].double(), np.arange(N_SAMPLES + 1), color="k", lw=0.8,
              ls=":", label="sample mask")
    ax.set_xlabel("sample")
    ax.set_ylabel("observed fraction")
    ax.legend(fontsize=8, loc="center left", bbox_to_anchor=(1.01, 0.5))
    plt.show()

    for q in range(1, LEVELS + 1):
        print(f"Q = {q}: {int(occ_shape.node_mask(q).sum())} of {occ_shape.nodes(q).shape[1]} "
              "nodes visible")
    filled_error = (occluded.values - signal.values).norm(dim=1)[0][hidden]
    print(f"filled-in samples: mean {filled_error.mean():.2f} px, max {filled_error.max():.2f} px "
          "from the truth")
    partial = sum(int(((f > 0) & (f < 1)).sum()) for f in fractions[1:])
    print(f"partly observed coefficients: {partial}")
    print(f"masked RMS distance {occ_shape.rms_distance(shape).item():.2e} px, wavelet distance "
          f"{occ_shape.distance(shape).item():.2e} px")
    """),
]

# ---------------------------------------------------------------------------------------------
# 02: the BEM Jacobian and Poisson's ratio
# ---------------------------------------------------------------------------------------------

NB02 = [
    md("""
    # 2. The BEM Jacobian and Poisson's ratio

    With the boundary displacement `u` prescribed, the boundary element equations `H u = G t`
    give the traction, and Somigliana's identity gives the displacement of interior points
    (the grippers). Together

        u_int = A(nu) u,    A(nu) = G_p G^-1 H - H_p.

    The Kelvin displacement kernel `U` carries `1 / mu` and the traction kernel `T` none, so
    `mu` cancels in `G_p G^-1`: **A depends only on Poisson's ratio and the geometry**, never on
    the stiffness. This notebook builds `A` on the liver's outline in pixels and checks what it
    must satisfy.
    """),
    settings("""
    LEVELS = setting("LEVELS", 3, 3)      # Haar levels J; the BEM nodes are level-Q block means
    Q = setting("Q", 3, 3)                # reconstruction level of the nodes
    N_NU = setting("N_NU", 21, 9)          # nu values in the sweep
    STEPS = setting("STEPS", 6, 4)        # synthetic motion pairs for estimate_nu
    LOOP_SCENES = setting("LOOP_SCENES", 6, 2)  # closed-loop scenes for the profile
    LOOP_ITERS = setting("LOOP_ITERS", 8, 4)    # their iterations (the window is 8 steps)
    """),
    code("""
    %matplotlib inline
    import dataclasses
    import math

    import matplotlib.pyplot as plt
    import torch

    from torch_dwtbem import BEM, WaveletShape
    from torch_dwtbem.bem import Boundary
    from torch_dwtbem.bem.kernels import kelvin_displacement, kelvin_traction
    from torch_dwtbem.estimation import estimate_nu
    from torch_dwtbem.sim import Scene, TetMesh, default_mesh_path
    from torch_dwtbem.sim.feedback import Feedback

    torch.set_num_threads(1)
    """),
    md("""
    ## A boundary in pixels

    The simulator's contour feedback gives the outline as a `ShapeSignal` and the grippers'
    positions in the same pixel frame. `Boundary.polyline` joins the level-`Q` nodes by
    straight segments (constant elements, collocation at the centroids). Keep the physical
    scale: with the `ln(1/r)` kernel, `G` is singular for a boundary whose logarithmic
    capacity is `exp(1 / (2 (3 - 4 nu)))` (1.2 to 1.65 length units), so 2D geometry must
    not be normalised to unit size; the library detects it.
    """),
    code("""
    mesh = TetMesh.load(default_mesh_path("liver"))
    scene = Scene(mesh, "linear", batch_size=1)
    feedback = Feedback(mesh, "contour", 1)
    signal = feedback.observe(scene.nodes, truth=True)
    nodes = WaveletShape.from_signal(signal, LEVELS).nodes(Q)     # (1, N, 2) px
    grippers = feedback.gripper_points(scene.gripper_positions)  # (1, M, 2) px
    boundary = Boundary.polyline(nodes, True)
    print(f"{boundary.num_nodes} nodes, {boundary.num_elements} elements, "
          f"{grippers.shape[1]} grippers")

    centre = nodes.mean(1, keepdim=True)
    s = 1.4 / (nodes - centre).norm(dim=-1).mean()
    try:
        BEM(nu=0.4).jacobian(Boundary.polyline((nodes - centre) * s, True), (grippers - centre) * s)
    except ValueError as error:
        print("unit-size geometry:", error)
    """),
    md("""
    ## The shape of A

    `BEM.jacobian(boundary, points)` returns `A` of shape `(B, M*d, N*d)`, point-major, i.e.
    `A.view(B, M, d, N, d)`. The plot colours every node by how strongly its motion moves
    each gripper (the norm of its `d x d` block): nearby boundary dominates, but the whole
    outline contributes.
    """),
    code("""
    bem = BEM(nu=0.4)
    A = bem.jacobian(boundary, grippers)
    B, M, d, N = 1, grippers.shape[1], 2, nodes.shape[1]
    print("A", tuple(A.shape), "=", (B, M * d, N * d))
    blocks = A.detach().view(B, M, d, N, d).norm(dim=(2, 4))[0]   # (M, N)

    fig, axes = plt.subplots(1, M, figsize=(4.4 * M, 3.0), layout="constrained")
    for m, ax in enumerate(axes):
        sc = ax.scatter(*nodes[0].T, c=blocks[m], cmap="viridis", s=25)
        ax.plot(*grippers[0, m], "r*", ms=12)
        ax.set_aspect("equal")
        ax.invert_yaxis()
        ax.set_xlabel("x [px]")
        ax.set_title(f"gripper {m}")
        fig.colorbar(sc, ax=ax, shrink=0.7, label="|A block| (px per px)")
    axes[0].set_ylabel("y [px]")
    plt.show()
    """),
    md("""
    ## Rigid motions and linear fields

    `A` carries a translation of the whole boundary to every gripper exactly, for every `nu`.
    An infinitesimal rotation and a uniform stretch (linear fields) are reproduced to the
    accuracy of the constant-element discretisation.
    """),
    code("""
    t = torch.tensor([3.0, -2.0], dtype=torch.float64)
    for nu in (0.0, 0.3, 0.49):   # (a fixed nu: a learnable one at 0 sits on the sigmoid's flat)
        moved = BEM(nu=nu, learnable=False)(boundary, t.expand_as(nodes), grippers)
        print(f"nu = {nu:4.2f}: translation error {(moved - t).abs().max().item():.1e} px")

    rel = lambda nodes_or_points: nodes_or_points - centre  # noqa: E731
    perp = lambda x: torch.stack([-x[..., 1], x[..., 0]], -1)  # noqa: E731
    for name, field in [("rotation 0.01 rad", lambda x: 0.01 * perp(rel(x))),
                        ("stretch 1 %", lambda x: 0.01 * rel(x))]:
        pred = bem(boundary, field(nodes), grippers)
        exact = field(grippers)
        print(f"{name}: relative error {((pred - exact).norm() / exact.norm()).item():.1e}")
    """),
    md("""
    ## How A varies with nu

    Only non-linear boundary motions feel `nu`. `precompute` integrates the `nu`-free parts
    once (`G = [(3 - 4nu) G_a + G_b] / (1 - nu)` and likewise `H`), after which `A(nu)` for a
    new `nu` costs one batched solve and no quadrature. Below, the relative change of `A`
    against `A(0.3)` over `nu`, and the gripper motion predicted for a local 10 px push on one
    side of the outline: the nearby gripper follows the push whatever `nu`, the far ones feel
    it more as the body becomes incompressible.
    """),
    code("""
    parts = bem.precompute(boundary, grippers)
    nu_ref = torch.tensor([0.3], dtype=torch.float64)
    nus = torch.cat([torch.linspace(0.0, 0.49, N_NU, dtype=torch.float64), nu_ref]).sort().values
    A_ref = parts.jacobian(nu_ref)
    k = torch.arange(N, dtype=torch.float64)
    push = torch.zeros(1, N, 2, dtype=torch.float64)
    push[0, :, 1] = 10.0 * torch.exp(-0.5 * ((k - N / 4) / 2.0) ** 2)   # 10 px bump
    change, response = [], []
    for nu in nus:
        A_nu = parts.jacobian(nu.reshape(1))
        change.append(((A_nu - A_ref).norm() / A_ref.norm()).item())
        response.append((A_nu @ push.reshape(1, -1, 1)).view(M, 2).norm(dim=-1).tolist())
    print(f"A changes by {100 * change[-1]:.0f} % from nu = 0.3 to nu = {nus[-1]:.2f}")

    fig, axes = plt.subplots(1, 2, figsize=(11, 3.2))
    axes[0].plot(nus, change, "o-", ms=3)
    axes[0].set_xlabel("nu")
    axes[0].set_ylabel("||A(nu) - A(0.3)|| / ||A(0.3)||")
    axes[1].plot(nus, response, "o-", ms=3, label=[f"gripper {m}" for m in range(M)])
    axes[1].set_xlabel("nu")
    axes[1].set_ylabel("|A(nu) push| [px]")
    axes[1].legend()
    plt.show()
    """),
    md("""
    ## mu cancels

    Three checks of the stiffness-free claim: the kernels (`U` scales with `1 / mu`, `T` does
    not depend on it), the Jacobian built from kernels for `mu = 1234.5` (the `G` parts divided
    by `mu`), and the simulated plant itself, whose grippers prescribe displacements (pure
    Dirichlet loading) so that a soft and a stiff liver deform alike.
    """),
    code("""
    r = torch.tensor([[2.0, 0.5]], dtype=torch.float64)
    n = torch.tensor([[0.0, 1.0]], dtype=torch.float64)
    mu = 1234.5
    print("U(mu) * mu - U(1):", (kelvin_displacement(r, 0.3, mu=mu) * mu
                                 - kelvin_displacement(r, 0.3)).abs().max().item(),
          "| T has no mu argument:", tuple(kelvin_traction(r, n, 0.3).shape))
    stiff = dataclasses.replace(parts, Ga=parts.Ga / mu, Gb=parts.Gb / mu, Gpa=parts.Gpa / mu,
                                Gpb=parts.Gpb / mu)
    print(f"A(mu = 1234.5) - A(mu = 1): "
          f"{(stiff.jacobian(0.3) - parts.jacobian(0.3)).abs().max().item():.1e}")

    move = torch.tensor([[[0.01, 0.005, 0.0], [0.0, -0.01, 0.0], [-0.005, 0.0, 0.0]]],
                        dtype=torch.float64)
    soft = Scene(mesh, "linear", mu=300.0).move_grippers(move)
    hard = Scene(mesh, "linear", mu=30000.0).move_grippers(move)
    print(f"plant, mu = 300 vs 30000 Pa: max node difference {(soft - hard).abs().max().item():.1e} m")
    """),
    md("""
    ## dA/dnu through autograd

    `nu` is a learnable parameter (`nu = 0.5 sigmoid(raw)`), and `A(nu)` is differentiable in
    it. Autograd's derivative agrees with central finite differences.
    """),
    code("""
    nu0 = torch.tensor([0.3], dtype=torch.float64)
    # (torch.autograd.functional, not torch.func: the library's checks and reused buffers do
    # not run under torch.func's transforms, see the README)
    dA = torch.autograd.functional.jacobian(lambda v: parts.jacobian(v), nu0)[..., 0]
    h = 1e-6
    fd = (parts.jacobian(nu0 + h) - parts.jacobian(nu0 - h)) / (2 * h)
    print(f"|dA/dnu| = {dA.norm().item():.3e}; autograd vs finite differences: "
          f"{((dA - fd).norm() / dA.norm()).item():.1e} relative")
    loss = bem(boundary, push, grippers).square().sum()   # any scalar of the prediction
    (grad,) = torch.autograd.grad(loss, list(bem.parameters()))
    print(f"d loss / d raw_nu = {grad.item():.3e} (the parameter an optimiser updates)")
    """),
    md("""
    ## Estimating nu from motion

    Between control steps the observed boundary displacement `du_k` and the measured gripper
    displacement `dp_k` satisfy `dp_k ~ A(nu) du_k`. `estimate_nu` minimises the normalised
    misfit over a window (golden section on `[0, 0.4999]`). Here the motions are synthetic:
    random smooth boundary displacements, gripper motions from `A(0.3)` plus 2 % noise.
    """),
    code("""
    gen = torch.Generator().manual_seed(0)
    true_nu = torch.tensor([0.3], dtype=torch.float64)
    A_true = parts.jacobian(true_nu)
    du_list, dp_list = [], []
    for _ in range(STEPS):
        amp = torch.randn(2, 4, generator=gen, dtype=torch.float64)
        phase = 2 * math.pi * torch.rand(4, generator=gen, dtype=torch.float64)
        modes = torch.stack([torch.cos((j + 2) * 2 * math.pi * k / N + phase[j]) for j in range(4)])
        du = 3.0 * (amp @ modes).T[None]                                  # (1, N, 2) px
        dp = (A_true @ du.reshape(1, -1, 1))[..., 0]
        du_list.append(du.reshape(1, -1))
        dp_list.append(dp + 0.02 * dp.norm() / math.sqrt(dp.numel())
                       * torch.randn(dp.shape, generator=gen, dtype=torch.float64))
    fit = estimate_nu(parts, du_list, dp_list)
    print(f"true nu 0.3, estimated {fit.nu.item():.4f} from {int(fit.steps)} steps, "
          f"objective {fit.objective.item():.2e}")

    def objective(nu):
        A_nu = parts.jacobian(nu.reshape(1))
        num = sum(((A_nu @ u[..., None])[..., 0] - p).square().sum() for u, p in zip(du_list, dp_list, strict=True))
        return (num / sum(p.square().sum() for p in dp_list)).item()

    plt.figure(figsize=(5, 3))
    plt.semilogy(nus, [objective(v) for v in nus], "o-", ms=3)
    plt.axvline(fit.nu.item(), color="r", ls="--", label="estimate")
    plt.xlabel("nu")
    plt.ylabel("normalised misfit")
    plt.legend()
    plt.show()
    """),
    md("""
    ## What the closed loop's motions say about nu

    On synthetic motions the misfit has a clear valley at the truth. In the loop the motions
    come from the plant (here the linear FEM liver with nu = 0.3, contour feedback), and the
    2D model explains them only in part. `PoissonEstimator.profile` evaluates the estimator's
    window on a grid of nu: the curves below are each scene's misfit over its own minimum. A
    curve that stays near 1 means that nu changes the fit by less than the model misses it
    anyway, and the estimate is decided by the mismatch, not by nu
    (`benchmarks/nu_identifiability.py` measures this on 20 scenes per feedback and plant).
    The best nu then often lies on a bound of `[0, 0.5)`. With the test suite's fast settings
    (`DWTBEM_NB_FAST=1`: 4 iterations) the 8-step window is only half full, so the curves are
    steeper and less typical than with the defaults.
    """),
    code("""
    from torch_dwtbem.bench import run_benchmark

    run = run_benchmark(modality="contour", material="linear", nu=0.3, scenes=LOOP_SCENES,
                        max_iterations=LOOP_ITERS, progress=False)
    estimator = run.controllers["dwt-bem"].estimator
    grid, misfit, gain = estimator.profile(26)                 # (P,), (P, B), (P, B)
    low, high = misfit.min(0).values, misfit.max(0).values
    for b in range(LOOP_SCENES):
        print(f"scene {b}: no nu explains {100 * low[b]:.1f} % of the squared gripper motion, "
              f"nu changes {100 * (high[b] - low[b]):.2f} %; best nu "
              f"{grid[misfit[:, b].argmin()]:.2f}, estimate {estimator.nu[b]:.2f}")

    plt.figure(figsize=(5, 3))
    plt.plot(grid, misfit / low, alpha=0.7, label=[f"scene {b}" for b in range(LOOP_SCENES)])
    plt.axvline(0.3, color="k", ls="--", label="plant's nu")
    plt.xlabel("nu")
    plt.ylabel("misfit / its minimum")
    plt.legend()
    plt.show()
    """),
]

# ---------------------------------------------------------------------------------------------
# 03: contour servoing in simulation
# ---------------------------------------------------------------------------------------------

NB03 = [
    md("""
    # 3. Contour servoing in simulation

    The closed loop of DWT-BEM on a simulated liver: a camera sees the silhouette, the
    controller compares its wavelet nodes with the target's, the BEM turns the desired nodal
    displacement into gripper motions, `command = K sat(A(nu) du)`, and the plant moves. The
    plant here is the fast linear FEM (a precomputed response, one matrix product per step);
    targets are reachable by construction (the grippers were moved 1 to 3 cm to make them).
    """),
    settings("""
    MESH = setting("MESH", "liver", "liver")   # liver, kidney or pancreas
    SCENES = setting("SCENES", 2, 2)           # scenes run as one batch
    ITERS = setting("ITERS", 20, 10)           # control iterations
    SEED = setting("SEED", 0, 0)
    """),
    code("""
    %matplotlib inline
    import matplotlib.pyplot as plt
    import torch
    from matplotlib.ticker import LogLocator, NullFormatter, ScalarFormatter

    from torch_dwtbem import ShapeServo
    from torch_dwtbem.sim import Scene, TetMesh, default_mesh_path
    from torch_dwtbem.sim.feedback import Feedback
    from torch_dwtbem.sim.scenarios import make_targets, reach_targets, run_episodes, summarize

    torch.set_num_threads(1)   # small tensors: one thread is fastest
    """),
    md("""
    ## Scenes, feedback and targets

    `Scene` holds `SCENES` copies of the mesh; `Feedback('contour')` renders each scene's
    silhouette and returns a `ShapeSignal` in pixels; `make_targets` draws random gripper moves
    and `reach_targets` records the equilibrium they produce, then resets the plant.
    """),
    code("""
    mesh = TetMesh.load(default_mesh_path(MESH))
    scene = Scene(mesh, "linear", nu=0.4, batch_size=SCENES)
    feedback = Feedback(mesh, "contour", SCENES, seed=SEED)
    delta, rotation = make_targets(scene, seed=SEED)
    targets = reach_targets(scene, delta, rotation)
    print("gripper moves [cm]:", (100 * delta.norm(dim=-1)).numpy().round(1).tolist())
    """),
    md("""
    ## One control step

    `ShapeServo` is an `nn.Module`: `forward(current, target, gripper_points)` returns a
    per-gripper command (pixels for image feedback) and a `ServoInfo` with the error, the level
    `Q`, the Poisson's ratio used, the prediction `A(nu) du` and the supervisor's status. Gain 2
    compensates the silhouette's under-prediction of the gripper motion (the grippers sit on the
    top surface, the outline comes from the widest belt).
    """),
    code("""
    def make_servo():
        return ShapeServo(levels=3, min_level=2, gain=2.0, max_step=60.0, tolerance=0.3,
                          estimator=True)

    servo = make_servo()
    current = feedback.observe(scene.nodes)
    target = feedback.observe(targets.nodes, truth=True)
    command, info = servo(current, target, feedback.gripper_points(scene.gripper_positions))
    print("command", tuple(command.linear.shape), "px; error", info.error.numpy().round(2),
          info.error_unit, "; level Q", info.level.tolist(), "; status", info.status)
    print("cond(A)", info.jacobian_condition.numpy().round(1))
    """),
    md("""
    ## The closed loop

    `run_episodes` runs all scenes as one batch until each is held (converged, stalled,
    timed out) or `ITERS` iterations have passed, and records the ground-truth error at the
    best cyclic shift of the true outline (never the occluded observation). The status is the
    supervisor's last word, or "timeout" when the iterations ran out first (raise `ITERS`). The
    nu estimate need not approach the plant's 0.4: from silhouettes nu is not identifiable
    (docs/method.md section 7); the online gain is what the estimator contributes.
    """),
    code("""
    log = run_episodes(make_servo(), scene, feedback, targets, max_iterations=ITERS)
    stats = summarize(log, 2.0)
    print(f"success (<= 2 px) {stats['success_rate']:.0%}, final error "
          f"{stats['final_error_mean']:.2f} +- {stats['final_error_std']:.2f} px, "
          f"{stats['seconds_per_iteration_median'] * 1e3:.1f} ms per iteration and scene")
    print("status:", log.status)
    print("nu estimate:", log.nu[-1].numpy().round(3))
    """),
    code("""
    contour = lambda nodes: feedback.truth.contour(  # noqa: E731
        nodes, feedback.faces, smooth=feedback.contour_smooth).points
    rest = scene.rest_nodes.numpy()
    tips = [feedback.camera.project(t[0])[0] for t in (log.tips[0], log.tips[-1])]

    fig, axes = plt.subplots(1, 2, figsize=(12, 3.8))
    for b in range(log.error.shape[1]):
        axes[0].semilogy(log.error[:, b].numpy(), "o-", ms=3, label=f"scene {b}")
    axes[0].axhline(2.0, color="k", ls=":", label="2 px")
    axes[0].set_xlabel("iteration")
    axes[0].set_ylabel("contour error [px]")
    axes[0].yaxis.set_major_locator(LogLocator(subs=(1.0, 2.0, 5.0)))   # 1, 2, 5, 10, ... px
    axes[0].yaxis.set_major_formatter(ScalarFormatter())
    axes[0].yaxis.set_minor_formatter(NullFormatter())
    axes[0].legend()
    for nodes, style, label in [(rest, "k--", "initial"), (targets.nodes[0].numpy(), "g-", "target"),
                                (scene.nodes[0].numpy(), "r:", "final")]:
        axes[1].plot(*contour(nodes).T, style, lw=1.5, label=label)
    axes[1].plot(*tips[0].T, "ko", label="grippers, start")
    axes[1].plot(*tips[1].T, "r^", label="grippers, end")
    axes[1].set_aspect("equal")
    axes[1].invert_yaxis()
    axes[1].set_xlabel("x [px]")
    axes[1].set_ylabel("y [px]")
    # (outside the axes: inside, it covered the right lobe, where the shapes differ most)
    axes[1].legend(fontsize=8, loc="center left", bbox_to_anchor=(1.02, 0.5))
    axes[1].set_title("scene 0")
    plt.show()
    """),
    md("""
    ## Correcting the model online

    The law's step `K A du` is the least-squares step of the boundary response `A^+ / K` the
    model implies. `ShapeServo(model_update="broyden")` corrects that response with Broyden's
    rule from the measured gripper and node motions of every step, and commands the damped
    least-squares step of the corrected one. It starts as the law and then moves the grippers
    the model under-predicts (see `docs/method.md` section 6 and the correction rows of
    `docs/results.md`). The same scenes again, both ways:
    """),
    code("""
    def make_corrected_servo():
        return ShapeServo(levels=3, min_level=2, gain=2.0, max_step=60.0, tolerance=0.3,
                          estimator=True, model_update="broyden")

    corrected = run_episodes(make_corrected_servo(), scene, feedback, targets, max_iterations=ITERS)
    for name, lg in (("the law", log), ("corrected", corrected)):
        st = summarize(lg, 2.0)
        print(f"{name:10s} success {st['success_rate']:.0%}, final error "
              f"{st['final_error_mean']:.2f} px, iterations {lg.iterations.float().mean():.1f}")
    plt.figure(figsize=(6, 3.5))
    plt.semilogy(log.error.numpy(), "o-", ms=3, color="C0", label="the law")
    plt.semilogy(corrected.error.numpy(), "s--", ms=3, color="C3", label="corrected")
    plt.axhline(2.0, color="k", ls=":")
    plt.xlabel("iteration")
    plt.ylabel("contour error [px]")
    handles, labels = plt.gca().get_legend_handles_labels()
    plt.legend(handles[::SCENES], labels[::SCENES])
    plt.show()
    """),
]

# ---------------------------------------------------------------------------------------------
# 04: surface servoing under occlusion
# ---------------------------------------------------------------------------------------------

NB04 = [
    md("""
    # 4. Surface servoing under occlusion

    With a depth camera the shape signal is a surface: an organised `(h, w)` grid of tracked
    material points on the visible top surface, in metres. Its 2D Haar transform gives
    `(H / 2^Q) x (W / 2^Q)` nodes, joined into a quadrilateral mesh; the BEM body is a slab
    under the seen sheet, and `A(nu)` maps the nodes' desired 3D displacement to the grippers'.
    An instrument hides a disc of the grid; hidden cells are filled harmonically and masked.
    """),
    settings("""
    SCENES = setting("SCENES", 2, 2)
    ITERS = setting("ITERS", 10, 5)
    OCCLUSION = setting("OCCLUSION", 0.3, 0.3)   # fraction of the tracked grid hidden
    SEED = setting("SEED", 0, 0)
    """),
    code("""
    %matplotlib inline
    import matplotlib.pyplot as plt
    import torch
    from matplotlib.patches import Patch

    from torch_dwtbem import ShapeServo, WaveletShape
    from torch_dwtbem.sim import Scene, TetMesh, default_mesh_path
    from torch_dwtbem.sim.feedback import Feedback
    from torch_dwtbem.sim.scenarios import make_targets, reach_targets, run_episodes

    torch.set_num_threads(1)
    """),
    code("""
    mesh = TetMesh.load(default_mesh_path("liver"))
    scene = Scene(mesh, "linear", nu=0.4, batch_size=SCENES)
    delta, rotation = make_targets(scene, seed=SEED)
    targets = reach_targets(scene, delta, rotation)
    feedback = Feedback(mesh, "surface", SCENES, occlusion=OCCLUSION, seed=SEED)
    feedback.place_occluders(scene.nodes)
    seen = feedback.observe(scene.nodes)
    print("values", tuple(seen.values.shape), "m; completeness", seen.completeness.numpy().round(2))
    shape = WaveletShape.from_signal(seen, 2)
    print("nodes at Q = 1:", tuple(shape.nodes(1).shape), "visible:",
          shape.node_mask(1).sum(dim=(1, 2)).tolist())

    # grid cells: observed, off the organ at rest (hidden with nothing in the way), or hidden
    # by the instrument (hidden now but seen at rest)
    rest_mask = Feedback(mesh, "surface", SCENES, occlusion=0.0, seed=SEED).observe(scene.nodes).mask
    kind = torch.where(seen.mask[0], 2, torch.where(rest_mask[0], 1, 0))
    colors = plt.matplotlib.colors.ListedColormap(["0.15", "tab:orange", "0.9"])
    fig = plt.figure(figsize=(10, 3.6), layout="constrained")
    ax = fig.add_subplot(1, 2, 1)
    ax.imshow(kind, cmap=colors, vmin=0, vmax=2, origin="lower")
    ax.set_xlabel("grid column")
    ax.set_ylabel("grid row")
    ax.legend(handles=[Patch(color="0.9", label="observed"),
                       Patch(color="tab:orange", label="hidden by the instrument"),
                       Patch(color="0.15", label="not seen at rest")],
              fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.15), ncol=3)
    ax.set_title("grid cells (scene 0)")
    ax = fig.add_subplot(1, 2, 2, projection="3d")
    p, m = 1e3 * seen.points[0].reshape(-1, 3), seen.mask[0].reshape(-1)
    ax.scatter(*p[m].T, s=6, c="b", label="observed")
    ax.scatter(*p[~m].T, s=6, c="r", label="filled in")
    ax.set_xlabel("x [mm]")
    ax.set_ylabel("y [mm]")
    ax.set_zlabel("z [mm]")
    ax.legend(fontsize=8)
    plt.show()
    """),
    md("""
    ## Servoing with and without the instrument

    The same targets are run twice, without occlusion and with `OCCLUSION` of the grid hidden
    (`levels=2`, nodes at `Q = 1`, gain 2, steps of at most 1 cm, tolerance 0.2 mm). The plot
    is the simulator's ground truth: the RMS distance between the true surface nodes and the
    target's, against the benchmark's success line for a 30 % hidden surface (1.5 mm).
    Completeness is the observed fraction of the target's grid: a grid over the organ's
    silhouette has corners off the surface, so it is below 1 even with nothing hidden. The
    time per iteration is the median over the run's iterations.

    Occlusion is an observability problem rather than an alignment one: the hidden cells carry
    no information about how the tissue under the instrument moved, the fill-in only
    interpolates the visible motion across the hole, and the grippers' directions that only the
    hidden part reveals are left uncorrected. Expect the occluded run to fall more slowly and
    to level off higher than the complete one (raise `ITERS` to see where it settles).
    """),
    code("""
    def make_servo():
        return ShapeServo(levels=2, level=1, min_level=1, gain=2.0, tolerance=2e-4,
                          max_step=0.01)

    logs = {}
    for occlusion in sorted({0.0, OCCLUSION}):
        fb = Feedback(mesh, "surface", SCENES, occlusion=occlusion, seed=SEED)
        logs[occlusion] = run_episodes(make_servo(), scene, fb, targets, max_iterations=ITERS)
        log = logs[occlusion]
        print(f"occlusion {occlusion:.0%}: surface error {1e3 * log.surface_error[0].mean():.2f} -> "
              f"{1e3 * log.surface_error[-1].mean():.2f} mm (mean), status {log.status}, "
              f"{log.seconds.median():.2f} s per iteration")

    plt.figure(figsize=(6, 3.5))
    for (occlusion, log), color in zip(logs.items(), ["C0", "C3"], strict=True):
        plt.plot(1e3 * log.surface_error.numpy(), "o-", ms=3, color=color,
                 label=[f"{occlusion:.0%} hidden"] + [None] * (SCENES - 1))
    plt.axhline(1.5, color="k", ls=":", label="1.5 mm (success, 30 % hidden)")
    plt.xlabel("iteration")
    plt.ylabel("surface error [mm] (RMS, ground truth)")
    plt.legend()
    plt.show()
    """),
]

# ---------------------------------------------------------------------------------------------
# 05: the library inside a learning pipeline
# ---------------------------------------------------------------------------------------------

NB05 = [
    md("""
    # 5. The library inside a learning pipeline

    Every piece is a differentiable PyTorch module over batched tensors, so DWT-BEM can sit in a
    training loop. Two examples:

    1. **Fit Poisson's ratio and a gain by gradient descent through the BEM.** The model is
       `dp_k ~ s A(nu) du_k`: the observed motion of the wavelet nodes `du_k` mapped to the
       measured gripper motion `dp_k`. `torch.optim.Adam` updates the BEM's learnable `nu`
       (`0.5 sigmoid(raw)`) and `log s`.
    2. **Batching many scenes.** One `BEM.jacobian` call for `B = 1` and for a batch of
       deformed outlines, on the GPU when there is one.
    """),
    settings("""
    STEPS = setting("STEPS", 8, 4)             # observed motion pairs from the plant
    ADAM_ITERS = setting("ADAM_ITERS", 150, 60)
    BATCH = setting("BATCH", 256, 64)          # scenes in the batched Jacobian
    """),
    code("""
    %matplotlib inline
    import math
    import time

    import matplotlib.pyplot as plt
    import torch

    from torch_dwtbem import BEM, WaveletShape
    from torch_dwtbem.bem import Boundary
    from torch_dwtbem.estimation import estimate_nu
    from torch_dwtbem.servo import correspond
    from torch_dwtbem.sim import Scene, TetMesh, default_mesh_path
    from torch_dwtbem.sim.feedback import Feedback

    torch.set_num_threads(1)
    gen = torch.Generator().manual_seed(0)
    DEVICE = "cuda" if torch.cuda.is_available() else "cpu"   # the batching example's device
    """),
    md("""
    ## Observed motion pairs from the plant

    A linear liver plant with true `nu = 0.3` is moved by random gripper steps of up to 5 mm
    per coordinate.
    Before and after each step the camera's contour is decomposed; the new contour is put in
    correspondence with the old one (cyclic shift only, `servo.correspond(current, target)`), and the level-3
    nodes give `du_k` (px); the projected grippers give `dp_k` (px).
    """),
    code("""
    mesh = TetMesh.load(default_mesh_path("liver"))
    scene = Scene(mesh, "linear", nu=0.3)
    feedback = Feedback(mesh, "contour", 1)
    Q = 3
    steps = []
    for _ in range(STEPS):
        before = feedback.observe(scene.nodes, truth=True)
        p0 = feedback.gripper_points(scene.gripper_positions)
        move = torch.zeros(1, 3, 3, dtype=torch.float64)
        move[..., :2] = 0.01 * (torch.rand(1, 3, 2, generator=gen, dtype=torch.float64) - 0.5)
        scene.move_grippers(move)
        after = correspond(feedback.observe(scene.nodes, truth=True), before)
        n0 = WaveletShape.from_signal(before, 3).nodes(Q)
        n1 = WaveletShape.from_signal(after, 3).nodes(Q)
        steps.append((Boundary.polyline(n0, True), p0, (n1 - n0).reshape(1, -1),
                      (feedback.gripper_points(scene.gripper_positions) - p0).reshape(1, -1)))
    print(f"{len(steps)} steps; mean |du| {sum(s[2].norm() for s in steps) / len(steps):.1f} px, "
          f"mean |dp| {sum(s[3].norm() for s in steps) / len(steps):.1f} px")
    """),
    md("""
    ## Gradient descent through the BEM

    The quadrature is done once per step (`precompute`); each Adam iteration then costs one
    solve per step and backpropagates through it. To check the pipeline, the same fit first runs
    on synthetic data made with the BEM itself (`nu = 0.3`, `s = 1`), then on the plant's data.
    `estimate_nu` (golden section with the gain in closed form) is the reference.
    """),
    code("""
    parts = [BEM().precompute(b, p) for b, p, _, _ in steps]
    du_list = [s[2] for s in steps]

    def fit(dp_list, nu0=0.45):
        bem = BEM(nu=nu0)
        log_s = torch.zeros((), dtype=torch.float64, requires_grad=True)
        opt = torch.optim.Adam([{"params": bem.parameters(), "lr": 0.1},
                                {"params": [log_s], "lr": 0.02}])
        norm = sum(dp.square().sum() for dp in dp_list)
        history = []
        for _ in range(ADAM_ITERS):
            opt.zero_grad()
            nu = bem.nu.reshape(1)
            loss = sum((log_s.exp() * (P.jacobian(nu) @ du[..., None])[..., 0] - dp).square().sum()
                       for P, du, dp in zip(parts, du_list, dp_list, strict=True)) / norm
            loss.backward()
            opt.step()
            history.append((loss.item(), bem.nu.item(), log_s.exp().item()))
        return history

    true = torch.tensor([0.3], dtype=torch.float64)
    synthetic = [(P.jacobian(true) @ du[..., None])[..., 0] for P, du in zip(parts, du_list, strict=True)]
    measured = [s[3] for s in steps]
    runs = {"synthetic (BEM, nu = 0.3)": (synthetic, fit(synthetic)),
            "plant (silhouette)": (measured, fit(measured))}
    for name, (dp_list, history) in runs.items():
        ref = estimate_nu(parts, du_list, dp_list, estimate_scale=True)
        loss, nu, s = history[-1]
        print(f"{name}: Adam nu = {nu:.3f}, s = {s:.3f}, misfit {loss:.1e} | "
              f"estimate_nu nu = {ref.nu.item():.3f}, s = {ref.scale.item():.3f}")

    fig, axes = plt.subplots(1, 3, figsize=(13, 3), layout="constrained")
    for name, (_, history) in runs.items():
        loss, nu, s = zip(*history, strict=True)
        axes[0].semilogy(loss, label=name)
        axes[1].plot(nu)
        axes[2].plot(s)
    axes[0].set_ylabel("normalised misfit")
    axes[1].axhline(0.3, color="k", ls=":", lw=1, label="synthetic truth")
    axes[1].set_ylabel("nu")
    axes[1].legend(fontsize=8)
    axes[2].axhline(1.0, color="k", ls=":", lw=1)
    axes[2].set_ylabel("gain s")
    for ax in axes:
        ax.set_xlabel("Adam iteration")
    axes[0].legend(fontsize=8)
    plt.show()
    """),
    md("""
    On synthetic data the fit recovers `nu = 0.3` and `s = 1` (with the fast test settings,
    60 Adam iterations, it is still moving: about 0.31). On the silhouette data the gain
    comes out well above 1 (the plane-strain projection bias: the grippers on the top surface
    move more than the outline of the widest belt), while `nu` is poorly identifiable: the
    misfit left by the 2D model of a 3D body is much larger than the effect of `nu`, which is
    why the servo is robust to it and why its online estimate needs rich motion.
    """),
    md("""
    ## Batching many scenes

    `Boundary` and `BEM` take a leading batch dimension: a batch of `BATCH` deformed liver
    outlines (random smooth perturbations of the nodes) is one tensor program. Time per scene
    for `B = 1` and `B = BATCH` (the machine's timings are indicative; the first call warms up).
    """),
    code("""
    base = WaveletShape.from_signal(feedback.observe(scene.rest_nodes[None], truth=True), 3).nodes(Q)
    grip = steps[0][1]
    N = base.shape[1]
    k = torch.arange(N, dtype=torch.float64)

    def batch_of_scenes(B):
        amp = 3.0 * torch.randn(B, 4, 2, generator=gen, dtype=torch.float64)
        modes = torch.stack([torch.stack([torch.cos((j + 2) * 2 * math.pi * k / N),
                                          torch.sin((j + 2) * 2 * math.pi * k / N)], -1)
                             for j in range(4)])                       # (4, N, 2)
        nodes = base + torch.einsum("bjc,jnc->bnc", amp, modes)
        return nodes.to(DEVICE), grip.expand(B, -1, -1).to(DEVICE)

    def seconds_per_scene(B, repeats=3):
        nodes, points = batch_of_scenes(B)
        bem = BEM(nu=torch.full((B,), 0.4, dtype=torch.float64)).to(DEVICE)
        bem.jacobian(Boundary.polyline(nodes, True), points)           # warm-up
        if DEVICE == "cuda":
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        for _ in range(repeats):
            A = bem.jacobian(Boundary.polyline(nodes, True), points)
        if DEVICE == "cuda":
            torch.cuda.synchronize()
        return (time.perf_counter() - t0) / repeats / B, A

    t1, _ = seconds_per_scene(1)
    tB, A = seconds_per_scene(BATCH)
    print(f"{DEVICE}: A {tuple(A.shape)}; B = 1: {1e3 * t1:.2f} ms per scene, "
          f"B = {BATCH}: {1e3 * tB:.3f} ms per scene ({t1 / tB:.0f}x less per scene)")
    """),
]

NOTEBOOKS = {
    "01_wavelet_shape_signals.ipynb": NB01,
    "02_bem_jacobian_and_poisson.ipynb": NB02,
    "03_contour_servoing.ipynb": NB03,
    "04_surface_servoing_occlusion.ipynb": NB04,
    "05_learning_pipeline.ipynb": NB05,
}


def build(directory: pathlib.Path = HERE) -> list[pathlib.Path]:
    """Write every notebook into ``directory``; return the paths."""
    paths = []
    for name, cells in NOTEBOOKS.items():
        nb = nbformat.v4.new_notebook()
        nb.cells = cells
        nb.metadata = {
            "kernelspec": {"display_name": "Python 3", "language": "python", "name": "python3"},
            "language_info": {"name": "python"},
        }
        for i, cell in enumerate(nb.cells):
            cell["id"] = f"{name[:2]}-{i:02d}"   # stable ids: rebuilding gives no diff
        nbformat.validate(nb)
        path = directory / name
        nbformat.write(nb, path)
        paths.append(path)
    return paths


if __name__ == "__main__":
    for p in build():
        print("wrote", p)
