"""Figures for the demo and the benchmark (matplotlib, headless)."""

from __future__ import annotations

import pathlib

import numpy as np

__all__ = ["plot_demo", "plot_benchmark", "plot_nu_profiles", "plot_comparison"]


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _closed(p: np.ndarray) -> np.ndarray:
    return np.concatenate([p, p[:1]])


def plot_demo(path, *, image: np.ndarray, initial: np.ndarray, target: np.ndarray,
              final: np.ndarray, tips_initial: np.ndarray, tips_final: np.ndarray,
              error: np.ndarray, threshold: float, unit: str = "px", title: str = "") -> None:
    """Demo figure: the rendered tissue with initial/target/final outlines and the tool tips
    (left), the ground-truth error of every scene per iteration (right).

    Args:
        image: (H, W) final silhouette of the shown scene (uint8).
        initial, target, final: (P, 2) outlines in px of the shown scene.
        tips_initial, tips_final: (G, 2) tool tips in px.
        error: (K+1, B) errors per iteration and scene.
    """
    plt = _pyplot()
    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(13, 4.8), gridspec_kw={"width_ratios": [1.45, 1]})
    ax.imshow(image, cmap="gray", vmin=0, vmax=400)
    ax.plot(*_closed(initial).T, color="tab:blue", lw=1.5, label="initial")
    ax.plot(*_closed(target).T, color="tab:green", lw=2.5, ls="--", label="target")
    ax.plot(*_closed(final).T, color="tab:red", lw=1.2, label="final")
    ax.scatter(*tips_initial.T, s=40, facecolors="none", edgecolors="tab:blue",
               label="tool tips (start)")
    ax.scatter(*tips_final.T, s=40, color="tab:orange", marker="x", label="tool tips (end)")
    lo = np.minimum(initial.min(0), target.min(0)) - 40
    hi = np.maximum(initial.max(0), target.max(0)) + 40
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(hi[1], lo[1])
    ax.set_title(title or "contour servoing (scene 0)")
    ax.legend(loc="lower right", fontsize=8)
    ax.set_xticks([])
    ax.set_yticks([])
    k = np.arange(error.shape[0])
    for b in range(error.shape[1]):
        ax2.semilogy(k, error[:, b], color="0.6", lw=0.8)
    ax2.semilogy(k, np.median(error, 1), color="tab:red", lw=2, label="median")
    ax2.axhline(threshold, color="tab:green", ls="--", label=f"success ({threshold:g} {unit})")
    ax2.set_xlabel("iteration")
    ax2.set_ylabel(f"RMS contour error [{unit}]")
    ax2.set_title("ground-truth error, every scene")
    ax2.legend()
    ax2.grid(alpha=0.3, which="both")
    fig.tight_layout()
    fig.savefig(pathlib.Path(path), dpi=110)
    plt.close(fig)


def plot_benchmark(path, logs: dict, *, scale: float, unit: str, threshold: float,
                   scenes: int) -> None:
    """Benchmark figure: median error against iteration and against controller time, final
    error box plots, controller time per iteration, and Jacobian condition numbers."""
    plt = _pyplot()
    fig, axes = plt.subplots(1, 5, figsize=(22, 4.2))
    names = list(logs)
    # one colour per method in every panel (the condition panel skips methods without one,
    # which shifted the colour cycle there)
    colour = {name: f"C{i % 10}" for i, name in enumerate(names)}
    for name in names:
        log = logs[name]
        err = scale * log.error.numpy()
        med = np.median(err, 1)
        axes[0].semilogy(np.arange(len(med)), med, label=name, color=colour[name])
        t = np.cumsum(log.seconds.numpy() / scenes)  # after iteration k
        axes[1].loglog(t, med[1:len(t) + 1], label=name, color=colour[name])
        cond = log.condition.numpy()
        finite = np.isfinite(cond)
        if finite.any():
            # iterations where no scene reports a condition number (all stopped) plot as gaps
            rows = finite.any(1)
            med_c = np.full(len(cond), np.nan)
            med_c[rows] = np.nanmedian(np.where(finite, cond, np.nan)[rows], 1)
            axes[4].semilogy(np.arange(1, len(cond) + 1), med_c, label=name,
                             color=colour[name])
    for ax in axes[:2]:
        ax.axhline(threshold, color="k", ls="--", lw=0.8)
        ax.set_ylabel(f"median error [{unit}]")
        ax.grid(alpha=0.3, which="both")
        ax.legend()
    axes[0].set_xlabel("iteration")
    axes[1].set_xlabel("controller time per scene [s]")
    axes[2].boxplot([scale * logs[n].error[-1].numpy() for n in names], tick_labels=names)
    axes[2].axhline(threshold, color="k", ls="--", lw=0.8)
    axes[2].set_yscale("log")
    axes[2].set_ylabel(f"final error [{unit}]")
    axes[3].bar(names, [float(np.median(logs[n].seconds.numpy())) / scenes for n in names],
                color=[colour[n] for n in names])
    axes[3].set_yscale("log")
    axes[3].set_ylabel("controller s / iteration / scene")
    axes[4].set_xlabel("iteration")
    axes[4].set_ylabel("cond(J) median")
    axes[4].grid(alpha=0.3, which="both")
    if axes[4].lines:
        axes[4].legend()
    fig.tight_layout()
    fig.savefig(pathlib.Path(path), dpi=100)
    plt.close(fig)


def plot_nu_profiles(path, rows: dict) -> None:
    """One panel per row: each scene's window objective against nu (the estimator's
    ``profile``), as a ratio to its own minimum, so that a flat curve (nu not identified)
    reads as a line near 1 and a sharp one as a deep valley; the truth as a dashed line.

    Args:
        rows: name -> dict(nu=(P,), objective=(P, B), truth=float).
    """
    plt = _pyplot()
    cols = min(4, len(rows))  # a grid: a dozen rows in one line were too wide to read
    lines = -(-len(rows) // cols)
    fig, axes = plt.subplots(lines, cols, figsize=(4.2 * cols, 3.4 * lines), squeeze=False)
    for ax in axes.flat[len(rows):]:
        ax.set_visible(False)
    for ax, (name, row) in zip(axes.flat, rows.items(), strict=False):
        nu = np.asarray(row["nu"])
        obj = np.asarray(row["objective"])
        ratio = obj / np.maximum(obj.min(0, keepdims=True), np.finfo(float).tiny)
        ax.plot(nu, ratio, color="C0", alpha=0.45, lw=1)
        ax.axvline(row["truth"], color="k", ls="--", lw=0.9, label=f"truth {row['truth']:.2f}")
        ax.set_yscale("log")
        ax.set_title(name, fontsize=9)
        ax.set_xlabel("nu")
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=8)
    for ax in axes[:, 0]:
        ax.set_ylabel("objective / its minimum")
    fig.tight_layout()
    fig.savefig(pathlib.Path(path), dpi=100)
    plt.close(fig)


def plot_comparison(path, result: dict, label_a: str = "a", label_b: str = "b") -> None:
    """Paired final errors of :func:`torch_dwtbem.compare.compare_records` ``result``: one
    panel per method, each scene a point (a's error across, b's up, log-log), the diagonal
    (below it b did better) and the success threshold on both axes."""
    plt = _pyplot()
    methods = result["methods"]
    fig, axes = plt.subplots(1, len(methods), figsize=(4.2 * len(methods), 4.2), squeeze=False)
    unit, thr = result["unit"], result.get("threshold")
    for ax, (m, r) in zip(axes[0], methods.items(), strict=True):
        pairs = np.array([(fa, fb) for _, fa, fb in r["pairs"]
                          if fa is not None and fb is not None and fa > 0 and fb > 0])
        if len(pairs):
            lo, hi = pairs.min() / 1.5, pairs.max() * 1.5
            ax.loglog([lo, hi], [lo, hi], color="0.6", lw=1)
            ax.scatter(pairs[:, 0], pairs[:, 1], s=22, color="tab:blue", zorder=3)
            for s, fa, fb in r["pairs"]:
                if s in r["gained"] or s in r["lost"]:
                    ax.annotate(str(s), (fa, fb), fontsize=7, xytext=(3, 3),
                                textcoords="offset points")
            ax.set_xlim(lo, hi)
            ax.set_ylim(lo, hi)
        if thr is not None:
            ax.axvline(thr, color="tab:green", ls="--", lw=1)
            ax.axhline(thr, color="tab:green", ls="--", lw=1, label=f"success ({thr:g} {unit})")
        ax.set_xlabel(f"{label_a}: final error [{unit}]")
        ax.set_ylabel(f"{label_b}: final error [{unit}]")
        ax.set_title(f"{m}: lower {r['lower']}, higher {r['higher']} (of {r['scenes']})",
                     fontsize=10)
        if thr is not None:
            ax.legend(loc="upper left", fontsize=8)
    fig.tight_layout()
    fig.savefig(pathlib.Path(path), dpi=110)
    plt.close(fig)
