"""Benchmark of the BEM deformation Jacobian A(nu) against a straightforward NumPy assembly.

Prints, float64 on CPU (issue 3 targets in brackets):

- 2D contour, 32 nodes, 3 gripper points, one scene       (<= 1 ms median)
- the same, batched B = 256                                (>= 10,000 Jacobians/s)
- 3D 16 x 16 surface grid (225 quads), 3 points, one scene (<= 10 ms)
- 3D slab of that grid (510 quads, the servo's surface body), 3 points (no target, no reference)

each timed as ``BEM.jacobian(Boundary..., points)`` (boundary construction and validation
included) and as ``precompute`` + ``JacobianParts.jacobian(nu)``, against a plain NumPy
implementation of the same problem written here (Python loops over element pairs with
Gauss-Legendre points, the 2D self term in closed form, a Duffy-type rule for the 3D self
term), as ratios. Median of repeats after a warm-up. The reference is not the library's code:
it is what a direct implementation would do.

The B = 256 batch is timed again with ``--batch-threads`` threads (default: torch's own thread
count, one per core).

Usage: ``python benchmarks/bench_bem.py [--threads 1] [--batch-threads N] [--repeats 15]``
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np
import torch

from torch_dwtbem.bem import BEM, Boundary, gauss_pairs


def median_time(fn, repeats: int, warmup: int = 2) -> float:
    for _ in range(warmup):
        fn()
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return float(np.median(ts))


# ----------------------------------------------------------------------------- NumPy reference
def _u2(r, nu):
    d = np.hypot(r[0], r[1])
    e = r / d
    return ((3 - 4 * nu) * np.log(1 / d) * np.eye(2) + np.outer(e, e)) / (8 * np.pi * (1 - nu))


def _t2(r, n, nu):
    d = np.hypot(r[0], r[1])
    e = r / d
    dn = e @ n
    return -1 / (4 * np.pi * (1 - nu) * d) * (
        dn * ((1 - 2 * nu) * np.eye(2) + 2 * np.outer(e, e))
        - (1 - 2 * nu) * (np.outer(e, n) - np.outer(n, e))
    )


def numpy_jacobian_2d(nodes, points, nu, ngauss=6):
    """Plain collocation BEM on a closed CCW polygon: (M*2, N*2)."""
    N = len(nodes)
    a, b = nodes, np.roll(nodes, -1, 0)
    mid = (a + b) / 2
    gx, gw = np.polynomial.legendre.leggauss(ngauss)
    gx, gw = (gx + 1) / 2, gw / 2

    def rows(src, self_rows):
        G = np.zeros((len(src) * 2, N * 2))
        H = np.zeros((len(src) * 2, N * 2))
        for i, p in enumerate(src):
            for k in range(N):
                t = b[k] - a[k]
                L = np.hypot(*t)
                t = t / L
                n = np.array([t[1], -t[0]])
                if self_rows and i == k:
                    G[2 * i:2 * i + 2, 2 * k:2 * k + 2] = L / (8 * np.pi * (1 - nu)) * (
                        (3 - 4 * nu) * (1 - np.log(L / 2)) * np.eye(2) + np.outer(t, t))
                    H[2 * i:2 * i + 2, 2 * k:2 * k + 2] = 0.5 * np.eye(2)
                    continue
                g = np.zeros((2, 2))
                h = np.zeros((2, 2))
                for s, w in zip(gx, gw, strict=True):
                    r = a[k] + s * L * t - p
                    g += w * L * _u2(r, nu)
                    h += w * L * _t2(r, n, nu)
                G[2 * i:2 * i + 2, 2 * k:2 * k + 2] = g
                H[2 * i:2 * i + 2, 2 * k:2 * k + 2] = h
        return G, H

    G, H = rows(mid, True)
    Gp, Hp = rows(points, False)
    P = np.zeros((N * 2, N * 2))
    for k in range(N):
        for j in (k, (k + 1) % N):
            P[2 * k:2 * k + 2, 2 * j:2 * j + 2] += 0.5 * np.eye(2)
    return (Gp @ np.linalg.solve(G, H) - Hp) @ P


def _u3(r, nu):
    d = np.sqrt(r @ r)
    e = r / d
    return ((3 - 4 * nu) * np.eye(3) + np.outer(e, e)) / (16 * np.pi * (1 - nu) * d)


def _t3(r, n, nu):
    d = np.sqrt(r @ r)
    e = r / d
    dn = e @ n
    return -1 / (8 * np.pi * (1 - nu) * d * d) * (
        dn * ((1 - 2 * nu) * np.eye(3) + 3 * np.outer(e, e))
        - (1 - 2 * nu) * (np.outer(e, n) - np.outer(n, e))
    )


def numpy_jacobian_3d(nodes, faces, points, nu, ng=3):
    """Plain collocation BEM on flat-ish bilinear quads, open surface: (M*3, N*3)."""
    F, N = len(faces), len(nodes)
    gx, gw = np.polynomial.legendre.leggauss(ng)
    gx, gw = (gx + 1) / 2, gw / 2
    X = nodes[faces]  # (F, 4, 3)
    cen = X.mean(1)

    def geom(x, s, t):
        Nf = np.array([(1 - s) * (1 - t), s * (1 - t), s * t, (1 - s) * t])
        ds = np.array([-(1 - t), 1 - t, t, -t])
        dt = np.array([-(1 - s), -s, s, 1 - s])
        cr = np.cross(ds @ x, dt @ x)
        jac = np.sqrt(cr @ cr)
        return Nf @ x, cr / jac, jac

    def rows(src, self_rows):
        G = np.zeros((len(src) * 3, F * 3))
        H = np.zeros((len(src) * 3, F * 3))
        for i, p in enumerate(src):
            for k in range(F):
                g = np.zeros((3, 3))
                h = np.zeros((3, 3))
                if self_rows and i == k:
                    # Duffy: four triangles (centre, edge) in the reference square, degree-1 map
                    corners = [(0, 0), (1, 0), (1, 1), (0, 1)]
                    for m in range(4):
                        (s1, t1), (s2, t2) = corners[m], corners[(m + 1) % 4]
                        for u, wu in zip(gx, gw, strict=True):
                            for v, wv in zip(gx, gw, strict=True):
                                s = 0.5 + u * ((s1 - 0.5) + v * (s2 - s1))
                                t = 0.5 + u * ((t1 - 0.5) + v * (t2 - t1))
                                det = abs((s1 - 0.5) * (t2 - t1) - (t1 - 0.5) * (s2 - s1)) * u
                                xq, n, jac = geom(X[k], s, t)
                                g += wu * wv * det * jac * _u3(xq - p, nu)
                    h = 0.5 * np.eye(3)
                else:
                    for s, ws in zip(gx, gw, strict=True):
                        for t, wt in zip(gx, gw, strict=True):
                            xq, n, jac = geom(X[k], s, t)
                            r = xq - p
                            g += ws * wt * jac * _u3(r, nu)
                            h += ws * wt * jac * _t3(r, n, nu)
                G[3 * i:3 * i + 3, 3 * k:3 * k + 3] = g
                H[3 * i:3 * i + 3, 3 * k:3 * k + 3] = h
        return G, H

    G, H = rows(cen, True)
    Gp, Hp = rows(points, False)
    P = np.zeros((F * 3, N * 3))
    for k in range(F):
        for j in faces[k]:
            P[3 * k:3 * k + 3, 3 * j:3 * j + 3] += 0.25 * np.eye(3)
    return (Gp @ np.linalg.solve(G, H) - Hp) @ P


# ----------------------------------------------------------------------------- problems
def contour(n=32, radius=40.0):
    th = torch.arange(n, dtype=torch.float64) * (2 * math.pi / n)
    rad = radius * (1 + 0.2 * torch.cos(2 * th) + 0.1 * torch.sin(3 * th))
    return torch.stack([rad * th.cos(), rad * th.sin()], -1)


POINTS_2D = torch.tensor([[5.0, 3.0], [-10.0, 7.0], [0.0, -20.0]], dtype=torch.float64)


def surface_grid(h=16, w=16, size=0.1):
    s = torch.linspace(0, size, w, dtype=torch.float64)
    t = torch.linspace(0, size, h, dtype=torch.float64)
    yy, xx = torch.meshgrid(t, s, indexing="ij")
    zz = 0.01 * torch.sin(20 * xx) * torch.cos(15 * yy)
    nodes = torch.stack([xx, yy, zz], -1).reshape(-1, 3)
    ids = torch.arange(h * w).reshape(h, w)
    faces = torch.stack([ids[:-1, :-1], ids[1:, :-1], ids[1:, 1:], ids[:-1, 1:]], -1).reshape(-1, 4)
    return nodes, faces


POINTS_3D = torch.tensor([[0.03, 0.04, -0.02], [0.05, 0.05, -0.03], [0.07, 0.06, -0.015]],
                         dtype=torch.float64)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--batch-threads", type=int, default=torch.get_num_threads(),
                    help="threads for a second timing of the B = 256 batch (default: torch's "
                         "own thread count, one per core; <= --threads skips it)")
    ap.add_argument("--repeats", type=int, default=15)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    nu = 0.4
    bem = BEM(nu=nu, learnable=False)
    nu_t = torch.tensor(nu, dtype=torch.float64)
    R = args.repeats
    print(f"torch {torch.__version__}, threads {torch.get_num_threads()}, float64 CPU, "
          f"median of {R} (reference: fewer); machine load makes timings indicative")

    # 2D single scene
    nodes = contour()
    b1 = Boundary.polyline(nodes[None], True)
    A = bem.jacobian(b1, POINTS_2D[None])[0].numpy()
    A_np = numpy_jacobian_2d(nodes.numpy(), POINTS_2D.numpy(), nu)
    diff = np.abs(A - A_np).max() / np.abs(A_np).max()
    t_full = median_time(lambda: bem.jacobian(Boundary.polyline(nodes[None], True), POINTS_2D[None]), R)
    t_parts = median_time(lambda: bem.precompute(b1, POINTS_2D[None]).jacobian(nu_t), R)
    parts = bem.precompute(b1, POINTS_2D[None])
    t_nu = median_time(lambda: parts.jacobian(nu_t), R)
    t_np = median_time(lambda: numpy_jacobian_2d(nodes.numpy(), POINTS_2D.numpy(), nu), 3, 1)
    print(f"\n2D, 32 nodes, 3 points, B = 1   (target <= 1 ms; |A - A_numpy| / |A| = {diff:.1e})")
    print(f"  BEM.jacobian (incl. Boundary)     {t_full * 1e3:8.3f} ms   x{t_np / t_full:7.1f} vs NumPy")
    print(f"  precompute + parts.jacobian       {t_parts * 1e3:8.3f} ms   x{t_np / t_parts:7.1f}")
    print(f"  parts.jacobian(nu) only           {t_nu * 1e3:8.3f} ms   x{t_np / t_nu:7.1f}")
    print(f"  NumPy reference                   {t_np * 1e3:8.3f} ms")

    # 2D batched
    B = 256
    g = torch.Generator().manual_seed(0)
    nb = nodes[None] * (1 + 0.1 * torch.rand(B, 1, 1, generator=g, dtype=torch.float64))
    pb = POINTS_2D[None].expand(B, 3, 2)
    bb = Boundary.polyline(nb, True)
    t_full = median_time(lambda: bem.jacobian(Boundary.polyline(nb, True), pb), max(3, R // 3))
    t_parts = median_time(lambda: bem.precompute(bb, pb).jacobian(nu_t), max(3, R // 3))
    pp = bem.precompute(bb, pb)
    t_nu = median_time(lambda: pp.jacobian(nu_t), max(3, R // 3))
    t_np_b = t_np * B  # the reference is one scene at a time
    print(f"\n2D, 32 nodes, 3 points, B = {B}   (target >= 10,000 Jacobians/s)")
    print(f"  BEM.jacobian (incl. Boundary)     {t_full * 1e3:8.2f} ms = {B / t_full:9.0f} /s   "
          f"x{t_np_b / t_full:7.1f} vs NumPy loop")
    print(f"  precompute + parts.jacobian       {t_parts * 1e3:8.2f} ms = {B / t_parts:9.0f} /s   "
          f"x{t_np_b / t_parts:7.1f}")
    print(f"  parts.jacobian(nu) only           {t_nu * 1e3:8.2f} ms = {B / t_nu:9.0f} /s")
    print(f"  NumPy reference (B x one scene)   {t_np_b * 1e3:8.1f} ms = {1 / t_np:9.0f} /s")
    if args.batch_threads > args.threads:  # the batch on every core (restored after)
        torch.set_num_threads(args.batch_threads)
        t_bt = median_time(lambda: bem.jacobian(Boundary.polyline(nb, True), pb), max(3, R // 3))
        torch.set_num_threads(args.threads)
        print(f"  BEM.jacobian, {args.batch_threads} threads          {t_bt * 1e3:8.2f} ms = "
              f"{B / t_bt:9.0f} /s")

    # 3D surface grid
    sn, sf = surface_grid()
    bs = Boundary.mesh(sn[None], sf)
    # the library's open-boundary translation fix (u_mean + A (u - u_mean)) is not part of the
    # plain reference: compare without it
    import dataclasses

    A3 = dataclasses.replace(bem.precompute(bs, POINTS_3D[None]), mean_row=None).jacobian(nu_t)
    A3 = A3[0].numpy()
    t_full = median_time(lambda: bem.jacobian(Boundary.mesh(sn[None], sf), POINTS_3D[None]), max(3, R // 3))
    ps = bem.precompute(bs, POINTS_3D[None])
    t_nu = median_time(lambda: ps.jacobian(nu_t), max(3, R // 3))
    t0 = time.perf_counter()
    A3_np = numpy_jacobian_3d(sn.numpy(), sf.numpy(), POINTS_3D.numpy(), nu)
    t_np3 = time.perf_counter() - t0
    diff3 = np.abs(A3 - A3_np).max() / np.abs(A3_np).max()
    print(f"\n3D, 16 x 16 grid (225 quads), 3 points   (target <= 10 ms; "
          f"|A - A_numpy| / |A| = {diff3:.1e}, before the open-boundary translation fix)")
    print(f"  BEM.jacobian (incl. Boundary)     {t_full * 1e3:8.2f} ms   x{t_np3 / t_full:7.1f} vs NumPy")
    print(f"  parts.jacobian(nu) only           {t_nu * 1e3:8.2f} ms   x{t_np3 / t_nu:7.1f}")
    print(f"  NumPy reference (one run)         {t_np3 * 1e3:8.1f} ms")
    # a floor for eager PyTorch: the far-field part alone (the 17 kernel sums of every pair
    # with the cheapest, 2 x 2 rule, written into the four matrices; no near pairs, no
    # self terms) plus the LU of the 675 x 675 G, both as the library computes them
    X3 = bs.element_nodes()
    cent = X3.mean(2)
    t_far = median_time(lambda: gauss_pairs._dense_blocks("quad", cent, X3, bs.orientation, 2, True),
                        max(3, R // 3))
    G3 = ps.Gb + (3 - 4 * nu) * ps.Ga
    t_lu = median_time(lambda: torch.linalg.lu_factor(G3), max(3, R // 3))
    print(f"  floor: far-field 2 x 2 sums {t_far * 1e3:.2f} ms + LU {t_lu * 1e3:.2f} ms = "
          f"{(t_far + t_lu) * 1e3:.2f} ms (eager PyTorch cannot go below this here)")

    # 3D slab: the closed body the servo builds every step for surface feedback (the grid, a
    # copy moved by the offset and side walls: 510 quads); no NumPy reference (minutes)
    grid = sn.reshape(1, 16, 16, 3)
    offset = torch.tensor([[0.0, 0.0, -0.05]], dtype=torch.float64)
    bsl = Boundary.slab(grid, offset)
    t_full = median_time(lambda: bem.jacobian(Boundary.slab(grid, offset), POINTS_3D[None]),
                         max(3, R // 5), warmup=1)
    psl = bem.precompute(bsl, POINTS_3D[None])
    t_nu = median_time(lambda: psl.jacobian(nu_t), max(3, R // 5), warmup=1)
    print(f"\n3D slab of the 16 x 16 grid ({bsl.num_elements} quads, closed), 3 points   "
          "(the servo's surface step)")
    print(f"  BEM.jacobian (incl. Boundary)     {t_full * 1e3:8.2f} ms")
    print(f"  parts.jacobian(nu) only           {t_nu * 1e3:8.2f} ms")


if __name__ == "__main__":
    main()
