"""The evaluation figures, one function per figure, each writing a 150 dpi PNG atomically.

Matplotlib's object-oriented API (``matplotlib.figure.Figure``, rendered by
Agg) is used instead of ``pyplot``, so no global backend is switched and
nothing stays open. Inputs are plain arrays in label units (degrees, metres,
lanes); images are ``(H, W, 3)`` uint8 RGB.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from afford._io import atomic_path

DPI = 150
_COLORS = {"model": "#1f77b4", "baseline": "#9e9e9e", "human": "#ff7f0e"}


def _save(fig: Figure, path: Path) -> Path:
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=DPI)
    return path


def scatter_pred_true(
    true: np.ndarray,
    pred: np.ndarray,
    path: Path,
    *,
    title: str,
    unit: str,
    limits: tuple[float, float] | None = None,
    jitter: float = 0.0,
    seed: int = 0,
) -> Path:
    """Predicted vs true with the identity line; ``jitter`` (label units) spreads integer labels."""
    true = np.asarray(true, np.float64)
    pred = np.asarray(pred, np.float64)
    if jitter:
        rng = np.random.default_rng(seed)
        true = true + rng.uniform(-jitter, jitter, len(true))
        pred = pred + rng.uniform(-jitter, jitter, len(pred))
    fig = Figure(figsize=(4.5, 4.5), layout="constrained")
    ax = fig.add_subplot()
    alpha = float(np.clip(30.0 / max(len(true), 1) ** 0.5, 0.05, 0.8))
    ax.scatter(true, pred, s=8, alpha=alpha, color=_COLORS["model"], edgecolors="none")
    if limits is None:
        both = np.concatenate([true, pred]) if len(true) else np.array([0.0, 1.0])
        limits = (float(both.min()), float(both.max()))
    ax.plot(limits, limits, color="k", lw=0.8, ls="--", label="perfect")
    ax.set_xlim(limits)
    ax.set_ylim(limits)
    suffix = f" ({unit})" if unit else ""
    ax.set_xlabel(f"true{suffix}")
    ax.set_ylabel(f"predicted{suffix}")
    ax.set_title(f"{title}, n={len(true)}")
    ax.legend(loc="upper left", fontsize=8)
    return _save(fig, path)


def error_histogram(
    model_err: np.ndarray, baseline_err: np.ndarray, path: Path, *, title: str, unit: str,
    bins: int | np.ndarray | None = None,
) -> Path:
    """Histograms of signed errors (pred - true; wrapped for angles): model filled, baseline outlined.

    ``bins`` default: numpy's ``"auto"`` rule on both error sets, clipped to 20..60 bins.
    """
    model_err = np.asarray(model_err, np.float64)
    baseline_err = np.asarray(baseline_err, np.float64)
    fig = Figure(figsize=(5.5, 3.5), layout="constrained")
    ax = fig.add_subplot()
    both = np.concatenate([model_err, baseline_err])
    if bins is None:
        auto = len(np.histogram_bin_edges(both, bins="auto")) - 1 if len(both) else 1
        edges = np.histogram_bin_edges(both, bins=int(np.clip(auto, 20, 60)))
    else:
        edges = bins
    ax.hist(model_err, bins=edges, color=_COLORS["model"], alpha=0.7, label="model")
    ax.hist(baseline_err, bins=edges, color="k", histtype="step", lw=1.2, label="baseline")
    ax.axvline(0, color="k", lw=0.6, ls=":")
    ax.set_xlabel(f"predicted - true ({unit})" if unit else "predicted - true")
    ax.set_ylabel("views")
    ax.set_title(title)
    ax.legend(fontsize=8)
    return _save(fig, path)


def confusion_figure(matrix: Sequence[Sequence[int]], classes: Sequence[int], path: Path, *, title: str) -> Path:
    """Confusion matrix, colour = share of the true class (row-normalised), text = count and share."""
    cm = np.asarray(matrix, np.float64)
    rows = cm.sum(axis=1, keepdims=True)
    share = np.divide(cm, rows, out=np.full_like(cm, np.nan), where=rows > 0)  # a class with no views: no share
    fig = Figure(figsize=(3.2 + 0.4 * len(classes), 3.0 + 0.4 * len(classes)), layout="constrained")
    ax = fig.add_subplot()
    im = ax.imshow(np.ma.masked_invalid(share), vmin=0, vmax=1, cmap="Blues")
    for i in range(cm.shape[0]):
        for j in range(cm.shape[1]):
            text = f"{int(cm[i, j])}\nno views" if np.isnan(share[i, j]) else f"{int(cm[i, j])}\n{share[i, j]:.0%}"
            ax.text(j, i, text, ha="center", va="center",
                    color="white" if share[i, j] > 0.6 else "black", fontsize=8)
    ticks = range(len(classes))
    ax.set_xticks(ticks, [str(c) for c in classes])
    ax.set_yticks(ticks, [str(c) for c in classes])
    ax.set_xlabel("predicted")
    ax.set_ylabel("true")
    ax.set_title(title, fontsize=10)
    fig.colorbar(im, ax=ax, fraction=0.046, label="share of true class")
    return _save(fig, path)


def accuracy_bars(
    groups: Sequence[str],
    bars: dict[str, Sequence[tuple[float | None, list[float] | None]]],
    path: Path,
    *,
    title: str,
    ylabel: str,
) -> Path:
    """Grouped bars (one group per affordance, one bar per predictor) with CI whiskers.

    ``bars[name][i]`` is ``(value, [lo, hi] or None)`` for group ``i``; a ``None``
    value leaves a gap (the predictor has no answer for that affordance).
    """
    fig = Figure(figsize=(1.2 + 1.1 * len(groups), 3.8), layout="constrained")
    ax = fig.add_subplot()
    x = np.arange(len(groups))
    width = 0.8 / max(len(bars), 1)
    for k, (name, values) in enumerate(bars.items()):
        keep = [i for i, (v, _) in enumerate(values) if v is not None]
        if not keep:
            continue
        xs = x[keep] - 0.4 + width * (k + 0.5)
        v = np.array([values[i][0] for i in keep], np.float64)
        ax.bar(xs, v, width, color=_COLORS.get(name), label=name)
        with_ci = [j for j, i in enumerate(keep) if values[i][1] is not None]
        if with_ci:
            lo = np.array([values[keep[j]][1][0] for j in with_ci])
            hi = np.array([values[keep[j]][1][1] for j in with_ci])
            err = np.stack([np.maximum(v[with_ci] - lo, 0), np.maximum(hi - v[with_ci], 0)])
            ax.errorbar(xs[with_ci], v[with_ci], yerr=err, fmt="none", ecolor="k", capsize=2, lw=1)
    ax.set_xticks(x, list(groups), fontsize=8)
    ax.set_ylim(0, 1.05)
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=10)
    ax.legend(fontsize=8, loc="lower right")
    ax.grid(axis="y", alpha=0.3)
    return _save(fig, path)


def examples_grid(
    rows: Sequence[tuple[str, Sequence[tuple[np.ndarray | None, str]]]], path: Path, *, title: str
) -> Path:
    """A grid of images with captions: ``rows = [(row_label, [(image_rgb_hwc_uint8 or None, caption), ...]), ...]``."""
    ncols = max((len(r[1]) for r in rows), default=1) or 1
    fig = Figure(figsize=(2.0 * ncols, 2.35 * len(rows) + 0.4), layout="constrained")
    fig.suptitle(title, fontsize=10)
    for r, (label, items) in enumerate(rows):
        for c in range(ncols):
            ax = fig.add_subplot(len(rows), ncols, r * ncols + c + 1)
            ax.set_xticks([])
            ax.set_yticks([])
            if c == 0:
                ax.set_ylabel(label, fontsize=9)
            if c >= len(items):
                ax.set_frame_on(False)
                continue
            image, caption = items[c]
            if image is not None:
                ax.imshow(image)
            ax.set_title(caption, fontsize=7)
    return _save(fig, path)


def folds_forest(
    panels: Sequence[tuple[str, Sequence[tuple[str, float | None, Sequence[float] | None, float | None]]]],
    path: Path,
    *,
    title: str,
) -> Path:
    """One panel per affordance: each fold's model value with its interval and that fold's baseline.

    ``panels``: ``(panel title, rows)``, a row being ``(label, model value, [lo, hi] or None, baseline
    value)``; the last row is usually the pooled one. Missing values are left out.
    """
    n = max(len(panels), 1)
    cols = min(n, 4)
    rows_n = (n + cols - 1) // cols
    height = max(max((len(r) for _, r in panels), default=1) * 0.32 + 1.0, 2.0)
    fig = Figure(figsize=(3.2 * cols, height * rows_n), layout="constrained")
    for k, (name, rows) in enumerate(panels):
        ax = fig.add_subplot(rows_n, cols, k + 1)
        ys = np.arange(len(rows))[::-1]
        for y, (_label, value, ci, base) in zip(ys, rows, strict=True):
            if value is not None:
                # a percentile interval need not hold the point estimate: no negative whisker
                err = None if ci is None else [[max(value - ci[0], 0.0)], [max(ci[1] - value, 0.0)]]
                ax.errorbar([value], [y], xerr=err, fmt="o", ms=4, color=_COLORS["model"], capsize=2)
            if base is not None:
                ax.plot([base], [y], marker="|", ms=12, mew=2, color=_COLORS["baseline"], ls="none")
        ax.set_yticks(ys, [r[0] for r in rows], fontsize=7)
        ax.set_title(name, fontsize=8)
        ax.tick_params(axis="x", labelsize=7)
        ax.grid(axis="x", alpha=0.3)
    fig.suptitle(f"{title} (dot: model with its interval; bar: baseline)", fontsize=9)
    return _save(fig, path)
