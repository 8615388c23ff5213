"""Haar DWT timings: torch_dwtbem vs PyWavelets, measured in one run.

    python benchmarks/bench_wavelets.py [--repeats 7] [--threads N]

1. Batched: B = 1024, C = 2, N = 256, J = 4 in one call, against a Python loop of
   ``pywt.wavedec`` over the same 2048 signals (target: >= 10x faster).
2. Single signal: (1, 2, 256) against ``pywt.wavedec`` on one (2, 256) array
   (target: at most 2x slower).

float64 (PyWavelets' dtype), CPU, torch's default thread count. Each number is the median over
``--repeats`` timings (time.perf_counter) of a loop of calls, after a warm-up.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
import pywt
import torch

from torch_dwtbem import haar_dwt1d


def median_seconds(fn, *, calls: int, repeats: int, warmup: int = 5) -> float:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(calls):
            fn()
        times.append((time.perf_counter() - t0) / calls)
    return statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--threads", type=int, default=None,
                        help="torch.set_num_threads (default: torch's default); on a "
                             "loaded machine 1 avoids oversubscribed intra-op threads")
    args = parser.parse_args()
    r = args.repeats
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    print(f"torch {torch.__version__}, threads {torch.get_num_threads()}, "
          f"PyWavelets {pywt.__version__}, float64, CPU")

    # 1. batched
    x = torch.randn(1024, 2, 256, dtype=torch.float64)
    rows = x.numpy().reshape(-1, 256)
    ref = median_seconds(lambda: [pywt.wavedec(s, "haar", level=4) for s in rows],
                         calls=2, repeats=r)
    print(f"\nbatched (1024, 2, 256), J=4: pywt.wavedec loop over {len(rows)} signals "
          f"{ref * 1e3:8.2f} ms")
    vec = median_seconds(lambda: pywt.wavedec(rows, "haar", level=4), calls=5, repeats=r)
    print(f"  (for reference: one vectorised pywt.wavedec on (2048, 256): {vec * 1e3:.2f} ms)")
    for path in ("auto", "slice", "matrix", "conv"):
        t = median_seconds(lambda p=path: haar_dwt1d(x, 4, path=p), calls=5, repeats=r)
        print(f"  torch path={path:6s} {t * 1e3:8.2f} ms   speed-up vs loop {ref / t:7.1f}x "
              f"(target >= 10x)")

    # 2. single signal
    xs = torch.randn(1, 2, 256, dtype=torch.float64)
    a = xs[0].numpy().copy()
    ref1 = median_seconds(lambda: pywt.wavedec(a, "haar", level=4), calls=500, repeats=r)
    print(f"\nsingle (1, 2, 256), J=4: pywt.wavedec on (2, 256) {ref1 * 1e6:8.1f} us")
    for path in ("auto", "slice", "matrix", "conv"):
        t = median_seconds(lambda p=path: haar_dwt1d(xs, 4, path=p),
                           calls=100 if path == "conv" else 500, repeats=r)
        print(f"  torch path={path:6s} {t * 1e6:8.1f} us   torch / pywt {t / ref1:5.2f}x "
              f"(target <= 2x)")
    with torch.inference_mode():
        t = median_seconds(lambda: haar_dwt1d(xs, 4), calls=500, repeats=r)
    print(f"  torch path=auto under torch.inference_mode() {t * 1e6:8.1f} us   "
          f"torch / pywt {t / ref1:5.2f}x")
    # sanity: the numbers timed are the right ones
    np.testing.assert_allclose(haar_dwt1d(xs, 4)[1][0].numpy(),
                               pywt.wavedec(a, "haar", level=4)[1], rtol=1e-12, atol=1e-12)


if __name__ == "__main__":
    main()
