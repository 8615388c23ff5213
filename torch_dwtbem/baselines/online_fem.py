"""Online-FEM shape servoing (after Saghour et al., 2025): a linear tetrahedral model re-solved
every iteration for the interaction Jacobian.

Each call the controller takes the object's current mesh nodes (idealised feedback: the
simulator's true nodes, as in the DWT-BEM paper's comparison), assembles the linear-elastic
P1 stiffness about that configuration, solves the Dirichlet problem (fixed nodes held,
gripped nodes moved rigidly) for a unit move of every gripper DOF, perturbs the nodes by
``eps`` times each response, and projects through a user-supplied ``observe(nodes)`` to get
the interaction Jacobian in feature space by finite differences:

    J[:, k] = (observe(x + eps U_k) - observe(x)) / eps.

The command is a damped pseudo-inverse step ``gain * J^+ (f* - f)``. Pure displacement
control has no load, so the responses (and J) depend on Poisson's ratio only, not on mu.

The element matrices come from the simulator's material helpers
(:mod:`torch_dwtbem.sim.materials`, linear material, W = mu eps:eps + lam/2 tr(eps)^2); the
global assembly and the Dirichlet solve about an arbitrary configuration live here (the
plant's own assembly is private and fixed to its rest shape).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Literal

import numpy as np
import torch
from torch import nn

from .._checks import ShapeError, check_finite, check_number, check_shape
from .._linalg import solve
from .._sparse import symmetric_splu
from ..secant import damped_solve
from ._common import BaselineInfo, check_pair, check_signal, saturate

__all__ = ["linear_tet_stiffness", "assemble_stiffness", "gripper_responses", "OnlineFEMServo"]


def linear_tet_stiffness(
    nodes: torch.Tensor, tets: torch.Tensor, *, mu: float = 1.0, nu: float = 0.4
) -> torch.Tensor:
    """Element stiffness matrices of P1 tetrahedra, linear isotropic elasticity about ``nodes``.

    Uses the simulator's element helpers (:mod:`torch_dwtbem.sim.materials`: shape-function
    gradients, the linear material's tangent at F = I, ``V B^T H B``), with ``nodes`` as the
    reference configuration, so the model matches the plant's linear FEM term by term.

    Args:
        nodes: (B, V, 3) positions (the linearisation configuration).
        tets: (T, 4) int64 node ids (either orientation: volumes are taken unsigned).
        mu: shear modulus; nu: Poisson's ratio in [0, 0.5).

    Returns:
        (B, T, 12, 12), rows/columns ordered (node a, component i) -> 3 a + i.
    """
    from ..sim.materials import (
        element_gradients,
        element_stiffness,
        lame,
        material_response,
        strain_matrix,
    )

    check_shape(nodes, ["B", "V", 3], "nodes")
    check_shape(tets, ["T", 4], "tets")
    if not 0.0 <= nu < 0.5:
        raise ShapeError(f"nu: expected a value in [0, 0.5), got {nu}")
    B, T = nodes.shape[0], tets.shape[0]
    _, vol, grad = element_gradients(nodes[:, tets].reshape(B * T, 4, 3))
    eye = torch.eye(3, dtype=nodes.dtype, device=nodes.device)[None]
    H = material_response(eye, mu, lame(mu, nu), material="linear", tangent=True).dPdF
    ke = element_stiffness(H, vol.abs(), strain_matrix(grad))
    return ke.view(B, T, 12, 12)


def _dof_index(tets: torch.Tensor) -> torch.Tensor:
    """(T, 12) global DOF ids 3 * node + component."""
    comp = torch.arange(3, device=tets.device)
    return (3 * tets[:, :, None] + comp).reshape(tets.shape[0], 12)


def assemble_stiffness(
    nodes: torch.Tensor, tets: torch.Tensor, *, mu: float = 1.0, nu: float = 0.4
) -> torch.Tensor:
    """Dense global stiffness (B, 3V, 3V) of :func:`linear_tet_stiffness` (DOF 3 * node + i).

    Dense, for small meshes and GPUs; :class:`OnlineFEMServo` uses a sparse solve on CPU.
    """
    ke = linear_tet_stiffness(nodes, tets, mu=mu, nu=nu)
    B, V = nodes.shape[:2]
    dof = _dof_index(tets)
    rows = dof[:, :, None].expand(-1, 12, 12).reshape(-1)
    cols = dof[:, None, :].expand(-1, 12, 12).reshape(-1)
    K = torch.zeros(B, 3 * V * 3 * V, dtype=nodes.dtype, device=nodes.device)
    K.index_add_(1, rows * (3 * V) + cols, ke.reshape(B, -1))
    return K.view(B, 3 * V, 3 * V)


def _check_ids(ids, V: int, name: str, device) -> torch.Tensor:
    t = torch.as_tensor(np.asarray(ids) if not isinstance(ids, torch.Tensor) else ids)
    t = t.to(device=device, dtype=torch.int64).reshape(-1)
    if t.numel() and (int(t.min()) < 0 or int(t.max()) >= V):
        raise ShapeError(f"{name}: expected node ids in [0, {V - 1}], got {int(t.min())}..{int(t.max())}")
    return t


def gripper_responses(
    nodes: torch.Tensor,
    tets: torch.Tensor,
    fixed: torch.Tensor,
    gripped: Sequence[torch.Tensor],
    *,
    mu: float = 1.0,
    nu: float = 0.4,
    solver: Literal["auto", "sparse", "dense"] = "auto",
) -> torch.Tensor:
    """Linear nodal response to a unit move of every gripper DOF.

    Dirichlet problem about ``nodes``: fixed nodes held, the gripped nodes of gripper g moved
    rigidly by the unit vector e_i, the other grippers held, the free nodes in equilibrium
    ``K_ff u_f = -K_fd u_d``.

    Args:
        nodes: (B, V, 3) linearisation configuration.
        tets: (T, 4); fixed: (K,) node ids; gripped: G index tensors of node ids.
        solver: ``"sparse"`` (SciPy LU on the host, as the plant's), ``"dense"`` (torch, any device),
            ``"auto"``: sparse on CPU, dense elsewhere.

    Returns:
        U (B, G*3, V, 3): column k = 3 g + i is the response to moving gripper g along i.
    """
    s = check_shape(nodes, ["B", "V", 3], "nodes")
    B, V = s["B"], s["V"]
    dev, dt = nodes.device, nodes.dtype
    fixed = _check_ids(fixed, V, "fixed", dev)
    gripped = [_check_ids(g, V, f"gripped[{i}]", dev) for i, g in enumerate(gripped)]
    G = len(gripped)
    if G == 0 or any(g.numel() == 0 for g in gripped):
        raise ShapeError("gripped: expected at least one non-empty group of node ids per gripper")
    D = 3 * G
    # prescribed displacement of every DOF for each unit move: (3V, D)
    ud = torch.zeros(V, 3, D, dtype=dt, device=dev)
    for gi, ids in enumerate(gripped):
        for i in range(3):
            ud[ids, i, 3 * gi + i] = 1.0
    ud = ud.reshape(3 * V, D)
    is_dir = torch.zeros(V, dtype=torch.bool, device=dev)
    is_dir[fixed] = True
    for ids in gripped:
        is_dir[ids] = True
    dir_dof = is_dir.repeat_interleave(3)
    free = torch.nonzero(~dir_dof).squeeze(-1)
    dirs = torch.nonzero(dir_dof).squeeze(-1)
    out = ud.unsqueeze(0).repeat(B, 1, 1)  # (B, 3V, D)
    if free.numel() == 0:
        return out.view(B, V, 3, D).permute(0, 3, 1, 2)
    if solver == "auto":
        solver = "sparse" if dev.type == "cpu" else "dense"
    if solver == "dense":
        K = assemble_stiffness(nodes, tets, mu=mu, nu=nu)
        kff = K[:, free][:, :, free]
        kfd = K[:, free][:, :, dirs]
        rhs = -kfd @ ud[dirs]
        out[:, free] = solve(kff, rhs)
    elif solver == "sparse":
        import scipy.sparse as sp

        ke = linear_tet_stiffness(nodes, tets, mu=mu, nu=nu).detach().cpu().numpy()
        dof = _dof_index(tets).cpu().numpy()
        rows = np.repeat(dof, 12, axis=1).reshape(-1)
        cols = np.tile(dof, (1, 12)).reshape(-1)
        free_np, dirs_np = free.cpu().numpy(), dirs.cpu().numpy()
        ud_d = ud[dirs].cpu().numpy().astype(np.float64)
        for b in range(B):
            K = sp.csr_matrix(
                (ke[b].reshape(-1).astype(np.float64), (rows, cols)), shape=(3 * V, 3 * V)
            )
            kf = K[free_np]
            rhs = -(kf[:, dirs_np] @ ud_d)
            sol = symmetric_splu(kf[:, free_np]).solve(rhs)
            out[b, free] = torch.as_tensor(sol, dtype=dt, device=dev)
    else:
        raise ValueError(f"solver: expected 'auto', 'sparse' or 'dense', got {solver!r}")
    return out.view(B, V, 3, D).permute(0, 3, 1, 2)


class OnlineFEMServo(nn.Module):
    """Online-FEM baseline: per-iteration linear FEM re-solve -> finite-difference Jacobian.

    Args:
        tets: (T, 4) int node ids of the object's tetrahedral mesh.
        fixed: (K,) node ids held fixed (the "ligament").
        gripped: G index tensors (node ids moved rigidly by each gripper).
        observe: ``observe(nodes (B', V, 3)) -> features (B', F)`` for any batch size B'
            (the controller calls it once on B * (1 + 3G) stacked configurations).
        mu, nu: material (mu cancels in displacement control; nu matters).
        eps: finite-difference gripper move, in metres.
        gain, damping, max_step, tolerance: as :class:`DataDrivenServo` (damping relative:
            lam = damping * sigma_max(J)^2; max_step in metres per gripper).
        linearize: ``"current"`` re-linearises about the current nodes every call (the
            paper's re-simulation); ``"rest"`` uses ``rest_nodes`` (small strain).
        rest_nodes: (V, 3) rest configuration, needed for ``linearize="rest"``.
        feature_fn: optional ``feature_fn(signal) -> (B, F)`` in the same feature space as
            ``observe``; if given, the error is taken from the perceived signals
            ``feature_fn(target) - feature_fn(current)``, else from ``observe(nodes)`` and a
            target given as features.
        solver: see :func:`gripper_responses`.

    forward(current, target, gripper_points, *, nodes):
        current: ShapeSignal or None (used only with feature_fn).
        target: ShapeSignal (needs feature_fn) or a (B, F) tensor of target features.
        gripper_points: (B, G, 2 | 3) gripper positions (only checked: the model uses nodes).
        nodes: (B, V, 3) current mesh nodes, metres.
        Returns ``(command (B, G, 3), BaselineInfo)``: the gripper displacement for this step
        in the **mesh frame, metres** (the FEM's actuators are 3D whatever the feedback).

    Example:
        >>> servo = OnlineFEMServo(tets, fixed, gripped, lambda x: x[:, ids].flatten(1))
        ... # doctest: +SKIP
    """

    def __init__(
        self,
        tets,
        fixed,
        gripped: Sequence,
        observe: Callable[[torch.Tensor], torch.Tensor],
        *,
        mu: float = 1.0,
        nu: float = 0.4,
        eps: float = 1e-4,
        gain: float = 1.0,
        damping: float = 1e-3,
        max_step: float | None = None,
        tolerance: float | None = None,
        linearize: Literal["current", "rest"] = "current",
        rest_nodes=None,
        feature_fn: Callable | None = None,
        solver: Literal["auto", "sparse", "dense"] = "auto",
    ) -> None:
        super().__init__()
        if not callable(observe):
            raise TypeError(f"observe: expected a callable, got {type(observe).__name__}")
        if linearize not in ("current", "rest"):
            raise ValueError(f"linearize: expected 'current' or 'rest', got {linearize!r}")
        if linearize == "rest" and rest_nodes is None:
            raise ValueError("rest_nodes: expected (V, 3) positions for linearize='rest'")
        if not eps > 0:
            raise ValueError(f"eps: expected > 0, got {eps}")
        if not 0.0 <= nu < 0.5:
            raise ValueError(f"nu: expected a value in [0, 0.5), got {nu}")
        check_number(gain, "gain", "a number > 0", lambda v: v > 0)
        check_number(damping, "damping", "a number >= 0", lambda v: v >= 0)
        if max_step is not None:
            check_number(max_step, "max_step", "None or a number > 0", lambda v: v > 0)
        tets_t = torch.as_tensor(np.asarray(tets) if not isinstance(tets, torch.Tensor) else tets)
        check_shape(tets_t, ["T", 4], "tets")
        self.register_buffer("tets", tets_t.to(torch.int64), persistent=False)
        fixed_t = torch.as_tensor(np.asarray(fixed) if not isinstance(fixed, torch.Tensor) else fixed)
        self.register_buffer("fixed", fixed_t.to(torch.int64).reshape(-1), persistent=False)
        self.gripped = [
            torch.as_tensor(np.asarray(g) if not isinstance(g, torch.Tensor) else g)
            .to(torch.int64).reshape(-1) for g in gripped
        ]
        if not self.gripped:
            raise ShapeError("gripped: expected at least one gripper")
        self.rest_nodes = None
        if rest_nodes is not None:
            r = torch.as_tensor(np.asarray(rest_nodes) if not isinstance(rest_nodes, torch.Tensor)
                                else rest_nodes)
            check_shape(r, ["V", 3], "rest_nodes")
            self.rest_nodes = r.to(torch.float64)
        self.observe = observe
        self.feature_fn = feature_fn
        self.mu, self.nu, self.eps = float(mu), float(nu), float(eps)
        self.gain, self.damping, self.max_step = float(gain), float(damping), max_step
        self.tolerance = tolerance
        self.linearize = linearize
        self.solver = solver
        self.reset()

    @classmethod
    def from_scene(cls, scene, observe, **options) -> OnlineFEMServo:
        """Build from a :class:`torch_dwtbem.sim.Scene`: its mesh, fixed and gripped nodes.

        ``mu``/``nu`` default to the scene's ``mu``/``nu`` attributes when it has them.
        """
        mesh = scene.mesh
        for name in ("mu", "nu"):
            value = getattr(scene, name, None)
            if name in options or value is None:
                continue
            value = torch.as_tensor(value, dtype=torch.float64).reshape(-1)
            if value.numel() and bool((value == value[0]).all()):
                options[name] = float(value[0])
            else:
                raise ValueError(
                    f"{name}: the scene has per-scene values {value.tolist()}; pass {name}= "
                    "explicitly (the online-FEM model uses one material)"
                )
        options.setdefault("rest_nodes", mesh.nodes)
        return cls(mesh.tets, scene.fixed_nodes, scene.gripped_nodes, observe, **options)

    def reset(self) -> None:
        """Forget state (the controller is memoryless apart from the call counter)."""
        self._step = 0
        self._rest_response = None

    def responses(self, nodes: torch.Tensor) -> torch.Tensor:
        """Unit-move responses (B, 3G, V, 3) about ``nodes`` (or the rest shape)."""
        if self.linearize == "rest":
            if self._rest_response is None or self._rest_response.dtype != nodes.dtype \
                    or self._rest_response.device != nodes.device:
                rest = self.rest_nodes.to(device=nodes.device, dtype=nodes.dtype)[None]
                self._rest_response = gripper_responses(
                    rest, self.tets.to(nodes.device), self.fixed, self.gripped,
                    mu=self.mu, nu=self.nu, solver=self.solver,
                )
            return self._rest_response.expand(nodes.shape[0], -1, -1, -1)
        return gripper_responses(
            nodes, self.tets.to(nodes.device), self.fixed, self.gripped,
            mu=self.mu, nu=self.nu, solver=self.solver,
        )

    def interaction_jacobian(self, nodes: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Finite-difference Jacobian of ``observe`` w.r.t. gripper moves.

        Args:
            nodes: (B, V, 3).

        Returns:
            J (B, F, 3G) and the current features observe(nodes) (B, F).
        """
        s = check_shape(nodes, ["B", "V", 3], "nodes")
        check_finite(nodes, "nodes")
        if s["V"] <= int(self.tets.max()):
            raise ShapeError(
                f"nodes: expected (B, >= {int(self.tets.max()) + 1}, 3) for this mesh, "
                f"got {tuple(nodes.shape)}"
            )
        B, V = s["B"], s["V"]
        U = self.responses(nodes)  # (B, D, V, 3)
        D = U.shape[1]
        stacked = torch.cat([nodes[:, None], nodes[:, None] + self.eps * U], dim=1)
        feats = self.observe(stacked.reshape(B * (D + 1), V, 3))
        check_shape(feats, [B * (D + 1), "F"], "observe(nodes)")
        check_finite(feats, "observe(nodes)")
        feats = feats.view(B, D + 1, -1)
        J = (feats[:, 1:] - feats[:, :1]).transpose(1, 2) / self.eps
        return J, feats[:, 0]

    def forward(self, current, target, gripper_points: torch.Tensor, *, nodes: torch.Tensor):
        s = check_shape(nodes, ["B", "V", 3], "nodes")
        B = s["B"]
        G = len(self.gripped)
        check_shape(gripper_points, [B, G, "2|3"], "gripper_points")
        check_finite(gripper_points, "gripper_points")
        J, f_model = self.interaction_jacobian(nodes)
        if self.feature_fn is not None:
            if current is None or isinstance(target, torch.Tensor):
                raise ShapeError(
                    "current, target: expected ShapeSignals when feature_fn is given, "
                    f"got {type(current).__name__}, {type(target).__name__}"
                )
            check_pair(current, target)
            f_cur, f_tgt = self.feature_fn(current), self.feature_fn(target)
        else:
            if current is not None:
                check_signal(current, "current")
            if not isinstance(target, torch.Tensor):
                raise ShapeError(
                    "target: expected target features (B, F) (or pass feature_fn to use "
                    f"ShapeSignals), got {type(target).__name__}"
                )
            f_cur, f_tgt = f_model, target.to(f_model)
        check_shape(f_cur, [B, J.shape[1]], "current features")
        check_shape(f_tgt, [B, J.shape[1]], "target features")
        check_finite(f_tgt, "target features")
        err_vec = f_tgt - f_cur
        error = err_vec.norm(dim=-1)
        step, cond = damped_solve(J, err_vec, self.damping)
        command = saturate(self.gain * step.view(B, G, 3), self.max_step)
        status = ["servoing"] * B
        if self.tolerance is not None:
            done = error <= self.tolerance
            command = torch.where(done[:, None, None], torch.zeros_like(command), command)
            status = ["converged" if bool(x) else "servoing" for x in done]
        info = BaselineInfo(error, tuple(status), cond, J, f_cur, f_tgt, self._step,
                            torch.ones(B, dtype=torch.bool, device=nodes.device))
        self._step += 1
        return command, info

    def extra_repr(self) -> str:
        return (
            f"tets={tuple(self.tets.shape)}, grippers={len(self.gripped)}, nu={self.nu}, "
            f"eps={self.eps}, gain={self.gain}, damping={self.damping}, "
            f"linearize={self.linearize!r}"
        )
