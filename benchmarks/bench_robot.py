"""PSM kinematics timings: FK, Jacobian, DLS servo_cv for B = 1 and B = 1024 on CPU.

Prints medians [ms] and the targets (FK + Jacobian + DLS at most 2 ms for B = 1 and 50 ms for
B = 1024), with pytorch-kinematics' own float64 FK/Jacobian measured in the same run as a
reference. Run: ``python benchmarks/bench_robot.py [--threads N]``. On a shared, loaded machine
the numbers are indicative only.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from torch_dwtbem.robot import PSM

TARGETS_MS = {1: 2.0, 1024: 50.0}


def median_ms(fn, repeats: int) -> float:
    fn()
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t) * 1e3)
    return statistics.median(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: leave as is)")
    ap.add_argument("--repeats", type=int, default=30)
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    psm = PSM.from_urdf()
    pk_chain = psm.pk_chain
    gen = torch.Generator().manual_seed(0)
    print(f"torch {torch.__version__}, threads {torch.get_num_threads()}, float64, CPU")
    print(f"{'B':>5} {'FK':>8} {'Jac':>8} {'DLS':>8} {'sum':>8} {'target':>7} "
          f"{'pk FK':>8} {'pk Jac':>8}  (median ms)")
    for B in (1, 1024):
        q = psm.lower + (psm.upper - psm.lower) * torch.rand(B, 6, generator=gen,
                                                              dtype=torch.float64)
        q[:, 2] = 0.02 + 0.2 * torch.rand(B, generator=gen, dtype=torch.float64)
        twist = 0.01 * torch.randn(B, 6, generator=gen, dtype=torch.float64)
        fk = median_ms(lambda q=q: psm.forward_kinematics(q), args.repeats)
        jac = median_ms(lambda q=q: psm.jacobian(q), args.repeats)
        dls = median_ms(lambda q=q, t=twist: psm.servo_cv(q, t, 1e-3), args.repeats)
        pk_fk = median_ms(lambda q=q: pk_chain.forward_kinematics(q), args.repeats)
        pk_j = median_ms(lambda q=q: pk_chain.jacobian(q), args.repeats)
        total = fk + jac + dls  # servo_cv itself includes one FK + Jacobian
        ok = "ok" if total <= TARGETS_MS[B] else "MISSED"
        print(f"{B:>5} {fk:8.3f} {jac:8.3f} {dls:8.3f} {total:8.3f} {TARGETS_MS[B]:7.1f} "
              f"{pk_fk:8.3f} {pk_j:8.3f}  {ok}; ours/pk FK {fk / pk_fk:.2f}, "
              f"Jac {jac / pk_j:.2f}")


if __name__ == "__main__":
    main()
