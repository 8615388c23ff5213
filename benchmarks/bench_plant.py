"""Timings of the FEM plant on the liver model.

    python benchmarks/bench_plant.py [--device cpu|cuda] [--repeats N] [--threads N]

Prints: the linear fast path for B = 64 scenes (target <= 5 ms a step); one Neo-Hookean Newton
iteration for one scene (target <= 100 ms) beside a reference iteration of the same size measured
in the same run (scikit-fem's assembly of the linear-elastic stiffness + condense + SciPy's
sparse solve), as a ratio; the sparse LU of that iteration's tangent with the plant's symmetric
ordering against SciPy's default; a Neo-Hookean 1 cm step per scene and its Newton iterations.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
import torch

from torch_dwtbem.sim import Scene, TetMesh, default_mesh_path


def _median_time(fn, repeats: int) -> float:
    fn()  # warm-up
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts)


def _skfem_iteration(mesh: TetMesh, scene: Scene):
    from skfem import Basis, ElementTetP1, ElementVector, MeshTet, asm, condense, solve
    from skfem.models.elasticity import linear_elasticity

    m = MeshTet(mesh.nodes.T.copy(), mesh.tets.T.copy())
    basis = Basis(m, ElementVector(ElementTetP1()))
    nd = basis.nodal_dofs
    pres = np.concatenate([scene.fixed_nodes.cpu().numpy(),
                           torch.cat(scene.gripped_nodes).cpu().numpy()])
    D = nd[:, pres].T.reshape(-1)
    x = np.zeros(3 * mesh.num_nodes)
    x[D] = 1e-3

    def run():
        K = asm(linear_elasticity(4000.0, 1000.0), basis)
        return solve(*condense(K, x=x, D=D))

    return run


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    args = ap.parse_args()
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    dev = torch.device(args.device)
    mesh = TetMesh.load(default_mesh_path("liver"))
    print(f"{mesh}\ndevice: {dev}, torch {torch.__version__}, threads {torch.get_num_threads()}")

    t0 = time.perf_counter()
    lin = Scene(mesh, "linear", batch_size=64, device=dev)
    t_setup = time.perf_counter() - t0
    d = torch.zeros(64, 3, 3, dtype=torch.float64, device=dev)
    d[..., 2] = 1e-3

    def lin_step():
        lin.move_grippers(d)
        if dev.type == "cuda":
            torch.cuda.synchronize()

    t_lin = _median_time(lin_step, 20 * args.repeats)
    print(f"linear: setup {t_setup * 1e3:.0f} ms; step for B=64 scenes {t_lin * 1e3:.2f} ms "
          f"(target <= 5 ms)")

    nh = Scene(mesh, "neo_hookean", device=dev)
    x = nh._x[0].clone()
    mu, lam = float(nh.mu[0]), float(nh.lam[0])

    def newton_iteration():  # tangent + assembly + solve, as in one Newton iteration
        _, f, Ke = nh._element_terms(x, mu, lam, tangent=True, clamp=False)
        step = nh._solve(nh._assemble_ff(Ke), -f[nh.free_nodes].reshape(-1))
        if dev.type == "cuda":
            torch.cuda.synchronize()
        return step

    t_it = _median_time(newton_iteration, args.repeats)
    t_ref = _median_time(_skfem_iteration(mesh, nh), args.repeats)
    print(f"neo_hookean: one Newton iteration {t_it * 1e3:.1f} ms (target <= 100 ms); "
          f"scikit-fem assembly + SciPy solve of the same size {t_ref * 1e3:.1f} ms; "
          f"ratio ours / reference = {t_it / t_ref:.2f}")

    if nh.solver == "sparse":  # the factorisation alone: the plant's order against SciPy's
        import scipy.sparse.linalg as spla

        from torch_dwtbem._sparse import symmetric_splu

        _, _, Ke = nh._element_terms(x, mu, lam, tangent=True, clamp=False)
        K = nh._assemble_ff(Ke).tocsc()
        t_sym = _median_time(lambda: symmetric_splu(K), args.repeats)
        t_def = _median_time(lambda: spla.splu(K), args.repeats)
        print(f"sparse LU of that tangent ({K.shape[0]} free DOFs): symmetric order "
              f"{t_sym * 1e3:.1f} ms, SciPy's default (COLAMD) {t_def * 1e3:.1f} ms; "
              f"ratio {t_def / t_sym:.2f}")

    move = torch.zeros(1, 3, 3, dtype=torch.float64, device=dev)
    move[..., 2] = 0.01
    steps, iters = [], []
    for _ in range(args.repeats):
        nh.reset()
        t0 = time.perf_counter()
        nh.move_grippers(move)
        steps.append(time.perf_counter() - t0)
        iters.append(int(nh.last_info.iterations[0]))
    print(f"neo_hookean: 1 cm step per scene {statistics.median(steps) * 1e3:.0f} ms median, "
          f"{statistics.median(iters)} Newton iterations, "
          f"{int(nh.last_info.load_steps[0])} load step(s)")
    print("(timings on a shared, loaded machine are indicative only)")


if __name__ == "__main__":
    main()
