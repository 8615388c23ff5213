"""Batched quasi-static FEM plant: an organ held by ligaments and moved by grippers.

A :class:`Scene` holds B copies of one tetrahedral mesh (per-scene mu and nu allowed). Fixed
nodes stay at rest; each gripper holds the patch of surface nodes within ``grasp_radius`` of its
grasp point (plus the corners of the nearest surface triangle) and moves it rigidly. After each
gripper move the free nodes are at quasi-static equilibrium (no gravity, pure Dirichlet
loading, so displacements depend on nu but not on mu).

Solvers:

- ``linear``: the response S(nu) of every free DOF to unit moves of the gripped DOFs is
  precomputed (one sparse factorisation per distinct nu); a step is one batched matmul.
- ``corotational`` / ``neo_hookean``: Newton on the free DOFs per scene, warm-started from the
  linear prediction S(nu) du, PSD-clamped element tangents for the first iterations then the true
  tangent, a backtracking line search (energy Armijo or residual decrease, every element kept at
  det F > 0) and load steps (the move split in 2, 4, ... parts when a step fails). Global
  assembly: scipy.sparse CSR + SuperLU on CPU with a symmetric ordering
  (:mod:`torch_dwtbem._sparse`; ``solver="sparse"``, default on CPU: the liver's ~2,000 free
  DOFs factor in ~20-30 ms), dense torch solves on the scene's device (``solver="dense"``,
  default on CUDA). Convergence: ||r_free|| <= rtol * ||r_0|| with r_0 the
  residual of the step's load (gripped nodes moved, free nodes held at the previous
  equilibrium; the warm start's residual when that state is inverted), rtol = 1e-10.

Failures (line search fails or elements invert at every load-step split, no convergence) raise
:class:`EquilibriumError` and leave the scene unchanged.
"""

from __future__ import annotations

import operator
from typing import Literal, NamedTuple

import numpy as np
import torch

from .._checks import ShapeError, check_finite, check_number, check_shape
from .._linalg import solve
from .._sparse import symmetric_splu
from .materials import (
    MATERIALS,
    MaterialName,
    deformation_gradient,
    det3,
    element_forces,
    element_gradients,
    element_stiffness,
    lame,
    material_response,
    project_psd,
    strain_matrix,
)
from .mesh import TetMesh, point_triangle_distance

__all__ = ["Scene", "EquilibriumError", "StepInfo", "axis_angle_to_matrix"]


class EquilibriumError(RuntimeError):
    """A gripper move could not be brought to equilibrium; the scene state is unchanged.

    ``scene`` is the index of the (first) scene whose move failed, or None.
    """

    def __init__(self, message: str, scene: int | None = None) -> None:
        super().__init__(message)
        self.scene = scene


class StepInfo(NamedTuple):
    """Diagnostics of the last move: iterations (B,) Newton iterations summed over load steps,
    load_steps (B,), residual (B,) final ||r_free|| [N], initial_residual (B,) ||r_0|| [N]
    (host tensors, on the CPU whatever the plant's device: int64 counts, float64 residuals)."""

    iterations: torch.Tensor
    load_steps: torch.Tensor
    residual: torch.Tensor
    initial_residual: torch.Tensor


class _StepFailed(Exception):
    pass


def axis_angle_to_matrix(w: torch.Tensor) -> torch.Tensor:
    """Rodrigues: axis-angle (..., 3) [rad] -> rotation matrices (..., 3, 3)."""
    theta = w.norm(dim=-1, keepdim=True)
    small = theta < 1e-12
    k = w / torch.where(small, torch.ones_like(theta), theta)
    K = torch.zeros(*w.shape[:-1], 3, 3, dtype=w.dtype, device=w.device)
    K[..., 0, 1], K[..., 0, 2], K[..., 1, 2] = -k[..., 2], k[..., 1], -k[..., 0]
    K[..., 1, 0], K[..., 2, 0], K[..., 2, 1] = k[..., 2], -k[..., 1], k[..., 0]
    s, c = torch.sin(theta)[..., None], torch.cos(theta)[..., None]
    eye = torch.eye(3, dtype=w.dtype, device=w.device)
    R = eye + s * K + (1 - c) * (K @ K)
    return torch.where(small[..., None], eye.expand_as(R), R)


def _per_scene(value, B: int, name: str, lo: float, hi: float | None) -> torch.Tensor:
    t = torch.as_tensor(value, dtype=torch.float64).detach().cpu().reshape(-1)
    if t.numel() == 1:
        t = t.expand(B).clone()
    if t.numel() != B:
        raise ShapeError(f"{name}: expected a float or ({B},), got {tuple(t.shape)}")
    check_finite(t, name)
    if bool((t <= lo).any()) or (hi is not None and bool((t >= hi).any())):
        rng = f"({lo}, {hi})" if hi is not None else f"> {lo}"
        raise ValueError(f"{name}: expected values in {rng}, got {t.tolist()}")
    return t


class Scene:
    """B quasi-static FEM scenes of one mesh, moved by rigid grippers.

    Args:
        mesh: a :class:`TetMesh` (or a path to its .npz).
        material: "linear", "corotational" or "neo_hookean".
        mu: shear modulus [Pa], a float or (B,) per scene (default 1071 Pa, the paper's liver).
        nu: Poisson's ratio in (0, 0.5), a float or (B,).
        grasp_points: (G, 3) gripper points [m] within ``surface_tolerance`` of the surface;
            None uses ``mesh.grasp_points``.
        fixed: (K,) fixed node ids; None uses ``mesh.fixed``.
        batch_size: B.
        grasp_radius: surface nodes within this distance [m] of a grasp point are gripped (the
            corners of the nearest surface triangle always are).
        surface_tolerance: largest allowed grasp-point distance from the surface [m].
        dtype, device: of the returned tensors (the solves run in float64 internally).
        solver: "auto" (sparse on CPU, dense on CUDA), "sparse" or "dense".
        rtol: Newton tolerance relative to the step's initial residual.
        clamped_iterations: Newton iterations with the PSD-clamped tangent before the true one.
        max_iterations: Newton iterations per load step.
        max_load_steps: most parts a failing move is split into (powers of two).

    Raises:
        ShapeError / ValueError: bad shapes or values, a grasp point too far from the surface,
            gripper patches that overlap the fixed nodes or each other.

    Example:
        >>> from torch_dwtbem.sim import Scene, TetMesh, default_mesh_path
        >>> scene = Scene(TetMesh.load(default_mesh_path("kidney")), batch_size=2)
        >>> nodes = scene.move_grippers(torch.full((2, 3, 3), 1e-3, dtype=torch.float64))
        >>> nodes.shape == (2, scene.mesh.num_nodes, 3)
        True
    """

    def __init__(
        self,
        mesh: TetMesh,
        material: MaterialName = "linear",
        mu=1071.0,
        nu=0.4,
        grasp_points=None,
        fixed=None,
        batch_size: int = 1,
        *,
        grasp_radius: float = 0.01,
        surface_tolerance: float = 0.005,
        dtype: torch.dtype = torch.float64,
        device: torch.device | str | None = None,
        solver: Literal["auto", "sparse", "dense"] = "auto",
        rtol: float = 1e-10,
        clamped_iterations: int = 2,
        max_iterations: int = 40,
        max_load_steps: int = 16,
    ) -> None:
        if not isinstance(mesh, TetMesh):
            mesh = TetMesh.load(mesh)
        if material not in MATERIALS:
            raise ValueError(f"material: expected one of {MATERIALS}, got {material!r}")
        given = batch_size
        try:  # any integer (numpy's too, as Feedback takes it), not a bool
            batch_size = None if isinstance(given, bool) else operator.index(given)
        except TypeError:
            batch_size = None
        if batch_size is None or batch_size < 1:
            raise ValueError(f"batch_size: expected an int >= 1, got {given!r}")
        if solver not in ("auto", "sparse", "dense"):
            raise ValueError(f"solver: expected 'auto', 'sparse' or 'dense', got {solver!r}")
        check_number(grasp_radius, "grasp_radius", "a number > 0 [m]", lambda v: v > 0)
        if not isinstance(dtype, torch.dtype) or not dtype.is_floating_point or dtype.itemsize < 4:
            raise ShapeError(f"dtype: expected torch.float32 or torch.float64, got {dtype!r}")
        check_number(rtol, "rtol", "a number > 0", lambda v: v > 0)
        for name, value in (("max_iterations", max_iterations), ("max_load_steps", max_load_steps)):
            check_number(value, name, "an int >= 1", lambda v: v >= 1, integer=True)
        check_number(clamped_iterations, "clamped_iterations", "an int >= 0", lambda v: v >= 0,
                     integer=True)
        self.mesh = mesh
        self.material = material
        self.batch_size = B = batch_size
        self.dtype = dtype
        self.device = torch.device(device) if device is not None else torch.device("cpu")
        self.solver = ("dense" if self.device.type == "cuda" else "sparse") if solver == "auto" \
            else solver
        self.rtol = float(rtol)
        self.clamped_iterations = int(clamped_iterations)
        self.max_iterations = int(max_iterations)
        self.max_load_steps = int(max_load_steps)
        self.mu = _per_scene(mu, B, "mu", 0.0, None)
        self.nu = _per_scene(nu, B, "nu", 0.0, 0.5)
        self.lam = lame(self.mu, self.nu)

        V = mesh.num_nodes
        fixed = mesh.fixed if fixed is None else np.asarray(fixed, dtype=np.int64).reshape(-1)
        fixed = np.unique(fixed)
        if fixed.size and (fixed.min() < 0 or fixed.max() >= V):
            raise ValueError(f"fixed: expected node ids in [0, {V - 1}], got out-of-range ids")
        gp = mesh.grasp_points if grasp_points is None else grasp_points
        gp = np.asarray(gp.detach().cpu() if hasattr(gp, "detach") else gp, dtype=np.float64)
        check_shape(torch.as_tensor(gp), ["G", 3], "grasp_points")
        if gp.shape[0] < 1 or not np.all(np.isfinite(gp)):
            raise ValueError("grasp_points: expected at least one finite point")
        patches = self._patches(gp, grasp_radius, surface_tolerance, fixed)
        self._grasp0 = gp
        self._fixed = fixed
        self._patches_np = patches

        # ---- DOF bookkeeping (float64 on the compute device)
        dev = self.device
        f64 = torch.float64
        # a copy: as_tensor shared the mesh's array, so an in-place edit of rest_nodes moved
        # TetMesh.nodes (and the next Scene's grasp points) and vice versa
        self._X = torch.as_tensor(mesh.nodes, dtype=f64, device=dev).clone()
        self._tets = torch.as_tensor(mesh.tets, device=dev)
        grip = np.concatenate(patches)
        self._grip = torch.as_tensor(grip, device=dev)
        self._grip_owner = torch.as_tensor(
            np.concatenate([np.full(p.size, g) for g, p in enumerate(patches)]), device=dev)
        prescribed = np.zeros(V, dtype=bool)
        prescribed[fixed] = True
        prescribed[grip] = True
        free = np.flatnonzero(~prescribed)
        self._free_nodes = torch.as_tensor(free, device=dev)
        fdof = (3 * free[:, None] + np.arange(3)).reshape(-1)
        gdof = (3 * grip[:, None] + np.arange(3)).reshape(-1)
        self._fdof, self._gdof = fdof, gdof
        self._nf = fdof.size
        free_index = -np.ones(3 * V, dtype=np.int64)
        free_index[fdof] = np.arange(fdof.size)
        grip_index = -np.ones(3 * V, dtype=np.int64)
        grip_index[gdof] = np.arange(gdof.size)

        rest = self._X[self._tets]
        self._Dm_inv, self._vol, self._grad = element_gradients(rest)
        self._B = strain_matrix(self._grad)
        edof = (3 * mesh.tets[:, :, None] + np.arange(3)).reshape(-1, 12)
        rows = np.repeat(edof[:, :, None], 12, axis=2).reshape(-1)
        cols = np.repeat(edof[:, None, :], 12, axis=1).reshape(-1)
        fr, fc, gc = free_index[rows], free_index[cols], grip_index[cols]
        keep = (fr >= 0) & (fc >= 0)
        key = fr[keep] * self._nf + fc[keep]
        uniq, inv = np.unique(key, return_inverse=True)
        self._ff_keep = np.flatnonzero(keep)
        self._ff_inv = inv.reshape(-1)
        self._ff_nnz = uniq.size
        self._ff_indices = (uniq % self._nf).astype(np.int32)
        self._ff_indptr = np.searchsorted(uniq // self._nf, np.arange(self._nf + 1)).astype(
            np.int32)
        self._ff_dense_key = torch.as_tensor(key, device=dev)
        self._ff_keep_t = torch.as_tensor(self._ff_keep, device=dev)
        keep_g = (fr >= 0) & (gc >= 0)
        self._fg = (np.flatnonzero(keep_g), fr[keep_g], gc[keep_g])

        # ---- linear responses S(nu): (nf, 3 Pg) per distinct nu (mu = 1: S depends on nu only)
        uniq_nu, self._nu_index = np.unique(self.nu.numpy(), return_inverse=True)
        self._S = torch.stack([self._linear_response(float(n)) for n in uniq_nu])
        self._force_scale = float(self.mu.max()) * float(np.ptp(mesh.nodes, axis=0).max()) ** 2
        self.last_info: StepInfo | None = None
        self.reset()

    # ------------------------------------------------------------------ setup helpers
    def _patches(self, gp, radius, tol, fixed) -> list[np.ndarray]:
        mesh = self.mesh
        faces = mesh.surface_faces()
        surf = mesh.surface_nodes()
        dist, _ = point_triangle_distance(gp, mesh.nodes[faces])
        fixed_set = set(fixed.tolist())
        patches = []
        for g, p in enumerate(gp):
            j = int(np.argmin(dist[g]))
            if dist[g, j] > tol:
                raise ValueError(
                    f"grasp_points[{g}]: expected within {tol * 1e3:.1f} mm of the surface, got "
                    f"{dist[g, j] * 1e3:.1f} mm away"
                )
            near = surf[np.linalg.norm(mesh.nodes[surf] - p, axis=1) <= radius]
            patch = np.unique(np.concatenate([near, faces[j]]))
            clash = sorted(fixed_set.intersection(patch.tolist()))
            if clash:
                raise ValueError(
                    f"grasp_points[{g}]: gripper patch overlaps {len(clash)} fixed nodes (e.g. "
                    f"node {clash[0]}); move the grasp point away from the fixed part or reduce "
                    f"grasp_radius"
                )
            for h, q in enumerate(patches):
                shared = np.intersect1d(q, patch)
                if shared.size:
                    raise ValueError(
                        f"grasp_points[{g}]: gripper patch overlaps gripper {h}'s patch "
                        f"({shared.size} shared nodes); move them apart or reduce grasp_radius"
                    )
            patches.append(patch.astype(np.int64))
        return patches

    def _element_terms(self, x, mu, lam, *, tangent: bool, clamp: bool):
        F = deformation_gradient(x[self._tets], self._Dm_inv)
        if not bool((det3(F) > 0).all()):  # every material: an inverted element is a failure
            raise _StepFailed("elements inverted (det F <= 0)")
        r = material_response(F, mu, lam, material=self.material, tangent=tangent)
        if not bool(torch.isfinite(r.psi).all()):
            raise _StepFailed("non-finite energy")
        f = element_forces(r.P, self._vol, self._grad)
        forces = torch.zeros_like(x).index_add_(0, self._tets.reshape(-1), f.reshape(-1, 3))
        energy = (self._vol * r.psi).sum()
        K = None
        if tangent:
            H = project_psd(r.dPdF) if clamp else r.dPdF
            K = element_stiffness(H, self._vol, self._B)
        return energy, forces, K

    def _assemble_ff(self, Ke: torch.Tensor):
        """Free-free stiffness from element matrices (T, 12, 12): scipy CSR or dense torch."""
        flat = Ke.reshape(-1)
        if self.solver == "sparse":
            import scipy.sparse as sp

            vals = flat.detach().cpu().numpy()[self._ff_keep]
            data = np.bincount(self._ff_inv, weights=vals, minlength=self._ff_nnz)
            return sp.csr_matrix((data, self._ff_indices, self._ff_indptr),
                                 shape=(self._nf, self._nf))
        K = torch.zeros(self._nf * self._nf, dtype=flat.dtype, device=flat.device)
        K.index_add_(0, self._ff_dense_key, flat[self._ff_keep_t])
        return K.view(self._nf, self._nf)

    def _solve(self, K, rhs: torch.Tensor) -> torch.Tensor:
        if self.solver == "sparse":
            out = symmetric_splu(K).solve(rhs.detach().cpu().numpy())
            return torch.as_tensor(out, dtype=torch.float64, device=rhs.device)
        return solve(K, rhs)

    def _linear_response(self, nu: float) -> torch.Tensor:
        x = self._X
        mu1 = torch.ones((), dtype=torch.float64, device=x.device)
        F = deformation_gradient(x[self._tets], self._Dm_inv)
        H = material_response(F, mu1, lame(1.0, nu), material="linear", tangent=True).dPdF
        Ke = element_stiffness(H, self._vol, self._B)
        Kff = self._assemble_ff(Ke)
        pos, fr, gc = self._fg
        Kfg = torch.zeros(self._nf, self._gdof.size, dtype=torch.float64, device=x.device)
        vals = Ke.reshape(-1)[torch.as_tensor(pos, device=x.device)]
        Kfg.index_put_((torch.as_tensor(fr, device=x.device), torch.as_tensor(gc, device=x.device)),
                       vals, accumulate=True)
        return self._solve(Kff, -Kfg)

    # ------------------------------------------------------------------ state
    def reset(self) -> None:
        """Back to the rest shape, grippers at their grasp points."""
        B, G = self.batch_size, self._grasp0.shape[0]
        self._x = self._X.expand(B, -1, -1).clone()
        self._pos = torch.as_tensor(self._grasp0, dtype=torch.float64, device=self.device
                                    ).expand(B, G, 3).clone()
        self._rot = torch.eye(3, dtype=torch.float64, device=self.device).expand(B, G, 3, 3).clone()
        self.last_info = None

    @property
    def nodes(self) -> torch.Tensor:
        """(B, V, 3) current node positions [m] (a copy: editing it leaves the scene as it
        is)."""
        return self._x.to(self.dtype, copy=True)

    @property
    def displacements(self) -> torch.Tensor:
        """(B, V, 3) current displacements from rest [m]."""
        return (self._x - self._X).to(self.dtype, copy=True)

    @property
    def rest_nodes(self) -> torch.Tensor:
        """(V, 3) rest positions [m] (a copy)."""
        return self._X.to(self.dtype, copy=True)

    @property
    def rest_gripper_positions(self) -> torch.Tensor:
        """(B, G, 3) gripper points at rest, the grasp points [m]."""
        G = self._grasp0.shape[0]
        return torch.as_tensor(self._grasp0, dtype=torch.float64, device=self.device).expand(
            self.batch_size, G, 3).to(self.dtype, copy=True)

    @property
    def gripper_positions(self) -> torch.Tensor:
        """(B, G, 3) gripper points [m]."""
        return self._pos.to(self.dtype)

    @property
    def gripper_rotations(self) -> torch.Tensor:
        """(B, G, 3, 3) accumulated gripper rotations (world frame)."""
        return self._rot.to(self.dtype)

    @property
    def gripped_nodes(self) -> list[torch.Tensor]:
        """Per gripper, the (P_g,) int64 ids of the nodes it holds."""
        return [torch.as_tensor(p, device=self.device) for p in self._patches_np]

    @property
    def fixed_nodes(self) -> torch.Tensor:
        """(K,) int64 ids of the fixed nodes."""
        return torch.as_tensor(self._fixed, device=self.device)

    @property
    def free_nodes(self) -> torch.Tensor:
        """(N_free,) int64 ids of the nodes at equilibrium (neither fixed nor gripped)."""
        return self._free_nodes

    @property
    def faces(self) -> torch.Tensor:
        """(F, 3) int64 outward surface triangles (for rendering)."""
        return torch.as_tensor(self.mesh.surface_faces(), device=self.device)

    @property
    def num_grippers(self) -> int:
        return int(self._grasp0.shape[0])

    def internal_forces(self, nodes: torch.Tensor | None = None) -> torch.Tensor:
        """(B, V, 3) internal nodal forces dE/dx [N] of the scenes' material at ``nodes``
        (default: the current state); zero on the free nodes at equilibrium."""
        x = self._x if nodes is None else torch.as_tensor(nodes, dtype=torch.float64,
                                                          device=self.device)
        check_shape(x, [self.batch_size, self.mesh.num_nodes, 3], "nodes")
        out = []
        for b in range(self.batch_size):
            if self.material == "linear":
                F = deformation_gradient(x[b][self._tets], self._Dm_inv)
                P = material_response(F, float(self.mu[b]), float(self.lam[b]),
                                      material="linear").P
                f = element_forces(P, self._vol, self._grad)
                out.append(torch.zeros_like(x[b]).index_add_(0, self._tets.reshape(-1),
                                                             f.reshape(-1, 3)))
            else:
                try:
                    _, f, _ = self._element_terms(x[b], float(self.mu[b]), float(self.lam[b]),
                                                  tangent=False, clamp=False)
                except _StepFailed as exc:
                    raise EquilibriumError(f"scene {b}: elements inverted (det F <= 0)",
                                           scene=b) from exc
                out.append(f)
        return torch.stack(out).to(self.dtype)

    # ------------------------------------------------------------------ motion
    def _gripped_positions(self, pos: torch.Tensor, rot: torch.Tensor) -> torch.Tensor:
        """(B, G, 3), (B, G, 3, 3) -> (B, Pg, 3) positions of the gripped nodes."""
        owner = self._grip_owner
        p0 = torch.as_tensor(self._grasp0, dtype=torch.float64, device=self.device)[owner]
        r = self._X[self._grip] - p0  # (Pg, 3) offsets from the grasp point at rest
        return pos[:, owner] + (rot[:, owner] @ r[..., None])[..., 0]

    def move_grippers(self, delta, rotation=None) -> torch.Tensor:
        """Move every gripper rigidly and return the new equilibrium.

        Each gripper first rotates about its current point by the axis-angle ``rotation``
        (world frame), then translates by ``delta``; its patch follows rigidly.

        Args:
            delta: (B, G, 3) translations [m].
            rotation: (B, G, 3) axis-angle rotations [rad], or None.

        Returns:
            nodes (B, V, 3) [m] at quasi-static equilibrium.

        Raises:
            ShapeError: wrong shapes or non-finite values.
            EquilibriumError: no equilibrium found (state unchanged).
        """
        B, G = self.batch_size, self.num_grippers
        d = torch.as_tensor(delta).to(device=self.device, dtype=torch.float64)
        check_shape(d, [B, G, 3], "delta")
        check_finite(d, "delta")
        if rotation is None:
            w = torch.zeros_like(d)
        else:
            w = torch.as_tensor(rotation).to(device=self.device, dtype=torch.float64)
            check_shape(w, [B, G, 3], "rotation")
            check_finite(w, "rotation")
        if self.material == "linear":
            pos = self._pos + d
            rot = axis_angle_to_matrix(w) @ self._rot
            ug = (self._gripped_positions(pos, rot) - self._X[self._grip]).reshape(B, -1)
            uf = torch.empty(B, self._nf, dtype=torch.float64, device=self.device)
            nu_index = torch.as_tensor(self._nu_index, device=self.device)
            for k in range(self._S.shape[0]):
                sel = nu_index == k
                uf[sel] = ug[sel] @ self._S[k].T
            x = self._X.expand(B, -1, -1).clone()
            x[:, self._free_nodes] += uf.view(B, -1, 3)
            x[:, self._grip] += ug.view(B, -1, 3)
            one = torch.ones(B, dtype=torch.long)
            zero = torch.zeros(B, dtype=torch.float64)  # (float64, as the other materials')
            self.last_info = StepInfo(one * 0, one, zero, zero.clone())
            self._x, self._pos, self._rot = x, pos, rot
            return self.nodes
        xs, info = [], []
        for b in range(B):
            xb, ib = self._move_scene(b, d[b], w[b])
            xs.append(xb)
            info.append(ib)
        info_t = [torch.tensor([i[k] for i in info]) for k in range(4)]
        self.last_info = StepInfo(info_t[0].long(), info_t[1].long(), info_t[2].double(),
                                  info_t[3].double())
        self._x = torch.stack(xs)
        self._pos = self._pos + d
        self._rot = axis_angle_to_matrix(w) @ self._rot
        return self.nodes

    # ------------------------------------------------------------------ Newton
    def failing_increment(self, b: int, delta: torch.Tensor, rotation: torch.Tensor,
                          steps: int) -> int | None:
        """Scene ``b`` alone, from its current state, moved by ``delta`` and ``rotation``
        (G, 3) in ``steps`` equal increments (as :func:`~torch_dwtbem.sim.scenarios.
        reach_targets` moves a batch): the first increment (1-based) with no equilibrium, or
        None. The scene's state is not changed. The scenes of a batch are solved
        independently, so this is the scene's outcome inside its batch."""
        if self.material == "linear":  # (a linear move always has its equilibrium)
            return None
        d = torch.as_tensor(delta).to(device=self.device, dtype=torch.float64) / steps
        w = torch.as_tensor(rotation).to(device=self.device, dtype=torch.float64) / steps
        x, pos, rot = self._x[b], self._pos[b:b + 1], self._rot[b:b + 1]
        for k in range(1, steps + 1):
            try:
                x, _ = self._move_scene(b, d, w, state=(x, pos, rot))
            except EquilibriumError:
                return k
            pos = pos + d
            rot = axis_angle_to_matrix(w) @ rot
        return None

    def _move_scene(self, b: int, d: torch.Tensor, w: torch.Tensor, state=None):
        """Scene b's equilibrium after the move (d, w) (G, 3) from its state, or ``state``
        = (nodes (V, 3), positions (1, G, 3), rotations (1, G, 3, 3)); (nodes, StepInfo row)."""
        n = 1
        last = "no attempt"
        while n <= self.max_load_steps:
            if state is None:
                x = self._x[b].clone()
                pos, rot = self._pos[b:b + 1], self._rot[b:b + 1]
            else:
                x, pos, rot = state[0].clone(), state[1], state[2]
            iters = 0
            try:
                r_first = r_final = 0.0
                for s in range(1, n + 1):
                    pos_s = pos + d * (s / n)
                    rot_s = axis_angle_to_matrix(w * (s / n)) @ rot
                    target = self._gripped_positions(pos_s, rot_s)[0]
                    x, it, r0, r1 = self._newton(b, x, target)
                    iters += it
                    r_first = r0 if s == 1 else r_first
                    r_final = r1
                return x, (iters, n, r_final, r_first)
            except _StepFailed as exc:
                last = str(exc)
                n *= 2
        raise EquilibriumError(
            f"scene {b}: no equilibrium for this gripper move even split into "
            f"{self.max_load_steps} load steps ({last}); the move is too large or inverts "
            f"elements (det F <= 0). The scene state is unchanged.", scene=b,
        )

    def _newton(self, b: int, x: torch.Tensor, target: torch.Tensor):
        mu, lam = float(self.mu[b]), float(self.lam[b])
        fn = self._free_nodes
        du_g = target - x[self._grip]
        hold = x.clone()
        hold[self._grip] = target
        # initial residual: the step's load with the free nodes held
        try:
            r0 = float(self._element_terms(hold, mu, lam, tangent=False, clamp=False)[1][fn].norm())
        except _StepFailed:
            r0 = None
        warm = hold.clone()
        S = self._S[int(self._nu_index[b])]
        warm[fn] += (S @ du_g.reshape(-1)).view(-1, 3)
        try:
            energy, forces, _ = self._element_terms(warm, mu, lam, tangent=False, clamp=False)
            x = warm
        except _StepFailed:
            if r0 is None:
                raise
            x = hold
            energy, forces, _ = self._element_terms(x, mu, lam, tangent=False, clamp=False)
        r = forces[fn].reshape(-1)
        rn = float(r.norm())
        if r0 is None:
            r0 = rn
        tol = self.rtol * r0 + 1e-13 * self._force_scale * mu / float(self.mu.max())
        for it in range(self.max_iterations + 1):
            if rn <= tol:
                return x, it, r0, rn
            if it == self.max_iterations:
                break
            clamp = it < self.clamped_iterations
            _, _, Ke = self._element_terms(x, mu, lam, tangent=True, clamp=clamp)
            step = self._solve(self._assemble_ff(Ke), -r)
            slope = float(r @ step)
            if not clamp and (not bool(torch.isfinite(step).all()) or slope >= 0):
                _, _, Ke = self._element_terms(x, mu, lam, tangent=True, clamp=True)
                step = self._solve(self._assemble_ff(Ke), -r)
                slope = float(r @ step)
            if not bool(torch.isfinite(step).all()) or slope >= 0:
                raise _StepFailed("no descent direction")
            alpha, accepted = 1.0, False
            for _ in range(30):
                xt = x.clone()
                xt[fn] += alpha * step.view(-1, 3)
                try:
                    et, ft, _ = self._element_terms(xt, mu, lam, tangent=False, clamp=False)
                except _StepFailed:
                    alpha *= 0.5
                    continue
                rt = ft[fn].reshape(-1)
                rtn = float(rt.norm())
                if float(et) <= float(energy) + 1e-4 * alpha * slope or rtn <= (
                        1 - 1e-4 * alpha) * rn:
                    accepted = True
                    break
                alpha *= 0.5
            if not accepted:
                raise _StepFailed("line search failed")
            x, energy, r, rn = xt, et, rt, rtn
        raise _StepFailed(f"no convergence in {self.max_iterations} iterations "
                          f"(residual {rn:.3g} N, target {tol:.3g} N)")

    def __repr__(self) -> str:
        return (f"Scene({self.mesh.name!r}, material={self.material!r}, B={self.batch_size}, "
                f"grippers={self.num_grippers}, fixed={self._fixed.size}, "
                f"free_dofs={self._nf}, solver={self.solver!r})")

