"""Metrics of the seven affordances beside trivial baselines, with bootstrap confidence intervals.

Pure numpy. Every metric is written once as a function of a weight matrix ``W``
of shape ``(B, n)`` (one row per bootstrap resample, one column per evaluated
view): the point estimate is ``W = ones((1, n))``, a row bootstrap resample is
the multiplicity of each view, a cluster (panorama) bootstrap resample gives
every view of a panorama that panorama's multiplicity. So the point estimate,
the model's CI, the baseline's CI and the paired difference model - baseline
all come from the same code and, for the difference, the same resampled rows.

The baselines are the trivial predictors a model must beat, fitted on the
TRAIN split only: the circular mean of the heading angle, the mean distance to
the intersection, for the number of lanes the median class (its MAE; the majority
class for its accuracies), and the majority class for every binary affordance (so
the baseline's balanced accuracy is 0.5 and its ROC AUC 0.5). Units: heading angle degrees in (-180, 180], distance metres, lanes 1..3.

Hand-written rather than scikit-learn (not a dependency here) because every
metric must take bootstrap weights vectorized over thousands of resamples,
which scikit-learn's ``sample_weight`` would do one resample at a time.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass
from typing import Any, Literal

import numpy as np
import pandas as pd

from afford._errors import InputError
from afford.geo import wrap_deg
from afford.label.affordances import BY_NAME, NUM_LANES_CLASSES, TASK_NAMES

Cluster = Literal["auto", "pano", "none"]
ScoreFn = Callable[[np.ndarray], dict[str, np.ndarray]]

#: Tolerances for the "share within" metrics, per task (label units).
HEADING_TOLERANCES_DEG: tuple[float, ...] = (5.0, 10.0, 22.5)
DISTANCE_TOLERANCES_M: tuple[float, ...] = (5.0,)
#: Below this share of resamples where a metric is defined, no CI is reported.
_MIN_DEFINED_SHARE = 0.5
#: With fewer resampling units (panoramas, or views without panorama ids) than this, no CI and no
#: verdict: one unit gives every resample the point estimate (a zero-width "interval"), two give
#: three distinct resamples.
MIN_RESAMPLING_UNITS = 10
#: Bootstrap weights are built in chunks of at most this many cells (B_chunk * n).
_CHUNK_CELLS = 4_000_000


@dataclass(frozen=True)
class BootstrapConfig:
    """How confidence intervals are computed.

    Attributes
    ----------
    n_resamples
        Bootstrap resamples (at least 1000).
    seed
        Seed of the resampling; the same seed gives the same CIs.
    confidence
        Two-sided level of the percentile intervals (0.95 = 2.5th..97.5th percentile).
    cluster
        ``"pano"``: resample panoramas (every view of a drawn panorama comes along),
        because views cropped from one panorama are correlated; ``"none"``: resample
        views; ``"auto"`` (default): ``"pano"`` when panorama ids are given.
    """

    n_resamples: int = 2000
    seed: int = 0
    confidence: float = 0.95
    cluster: Cluster = "auto"

    def __post_init__(self) -> None:
        if self.n_resamples < 1000:
            raise InputError(f"n_resamples must be >= 1000 for a 95% percentile CI, got {self.n_resamples}")
        if not (isinstance(self.seed, int) and self.seed >= 0):
            raise InputError(f"seed must be a non-negative integer, got {self.seed!r}")
        if not 0.5 < self.confidence < 1.0:
            raise InputError(f"confidence must be in (0.5, 1), got {self.confidence}")
        if self.cluster not in ("auto", "pano", "none"):
            raise InputError(f"cluster must be 'auto', 'pano' or 'none', got {self.cluster!r}")


@dataclass(frozen=True)
class MetricInfo:
    """What a metric means: display label, unit, and which direction is better."""

    label: str
    unit: str
    higher_is_better: bool


def _within_name(t: float, unit: str) -> str:
    return f"within_{t:g}_{unit}".replace(".", "p")


METRICS: dict[str, MetricInfo] = {
    "mae_deg": MetricInfo("MAE", "deg", False),
    "median_ae_deg": MetricInfo("median AE", "deg", False),
    "mae_axis_deg": MetricInfo("axis MAE (mod 180)", "deg", False),
    **{_within_name(t, "deg"): MetricInfo(f"share within {t:g} deg", "", True) for t in HEADING_TOLERANCES_DEG},
    "mae_m": MetricInfo("MAE", "m", False),
    "rmse_m": MetricInfo("RMSE", "m", False),
    "median_ae_m": MetricInfo("median AE", "m", False),
    **{_within_name(t, "m"): MetricInfo(f"share within {t:g} m", "", True) for t in DISTANCE_TOLERANCES_M},
    "mae_lanes": MetricInfo("MAE", "lanes", False),
    "accuracy": MetricInfo("accuracy", "", True),
    "balanced_accuracy": MetricInfo("balanced accuracy", "", True),
    "f1": MetricInfo("F1 (positive class)", "", True),
    "precision": MetricInfo("precision", "", True),
    "recall": MetricInfo("recall", "", True),
    "roc_auc": MetricInfo("ROC AUC", "", True),
}

#: The metric that decides a task's beats-baseline verdict (the paper's metric for HA, ID, NL).
PRIMARY_METRIC: dict[str, str] = {
    "heading_angle": "mae_deg",
    "distance_to_intersection": "mae_m",
    "num_lanes": "mae_lanes",
    "drivable_heading": "balanced_accuracy",
    "intersection_ahead": "balanced_accuracy",
    "wrong_way": "balanced_accuracy",
    "bike_lane": "balanced_accuracy",
}

#: The "accuracy" of each affordance in the human-vs-model bar chart (regressions: share within a tolerance).
ACCURACY_METRIC: dict[str, str] = {
    "heading_angle": _within_name(10.0, "deg"),
    "distance_to_intersection": _within_name(5.0, "m"),
    "num_lanes": "accuracy",
    "drivable_heading": "accuracy",
    "intersection_ahead": "accuracy",
    "wrong_way": "accuracy",
    "bike_lane": "accuracy",
}


# --------------------------------------------------------------------------- angles


def circular_mean_deg(angles_deg: np.ndarray) -> tuple[float, float]:
    """Circular mean of angles in degrees and the mean resultant length in [0, 1].

    Returns ``(mean_deg in (-180, 180], R)``; ``R`` near 0 means the angles are
    spread around the circle and the mean is poorly defined.
    """
    a = np.deg2rad(np.asarray(angles_deg, dtype=np.float64))
    s, c = np.sin(a).mean(), np.cos(a).mean()
    return float(wrap_deg(np.rad2deg(np.arctan2(s, c)), decimals=None)), float(np.hypot(s, c))


def angular_error_deg(pred_deg: np.ndarray, true_deg: np.ndarray) -> np.ndarray:
    """Absolute error on the circle, ``|wrap(pred - true)|`` in [0, 180] degrees."""
    return np.abs(wrap_deg(np.asarray(pred_deg, np.float64) - np.asarray(true_deg, np.float64), decimals=None))


# --------------------------------------------------------------------------- weighted statistics


def _wmean(W: np.ndarray, x: np.ndarray) -> np.ndarray:
    with np.errstate(invalid="ignore", divide="ignore"):
        return (W @ x.astype(W.dtype, copy=False)) / W.sum(axis=1)


def _ratio(num: np.ndarray, den: np.ndarray) -> np.ndarray:
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(den > 0, num / np.where(den > 0, den, 1.0), np.nan)


def _wmedian(W: np.ndarray, x_sorted: np.ndarray, order: np.ndarray) -> np.ndarray:
    """Weighted median per row of ``W``: the mean of the lower and upper weighted medians.

    With unit weights this equals ``np.median`` (averaging the two middle values
    for an even count). ``x_sorted = x[order]`` ascending.
    """
    cum = np.cumsum(W[:, order], axis=1)
    half = cum[:, -1] / 2.0
    last = len(x_sorted) - 1
    # first index whose cumulative weight reaches half (lower median) / passes half (upper median)
    lo = np.array([np.searchsorted(c, h, side="left") for c, h in zip(cum, half, strict=True)], np.int64)
    hi = np.array([np.searchsorted(c, h, side="right") for c, h in zip(cum, half, strict=True)], np.int64)
    return (x_sorted[np.minimum(lo, last)] + x_sorted[np.minimum(hi, last)]) / 2.0


def _wauc(W: np.ndarray, y: np.ndarray, score: np.ndarray) -> np.ndarray:
    """Weighted ROC AUC per row of ``W``: P(score_pos > score_neg) + 0.5 P(tie) (Mann-Whitney)."""
    order = np.argsort(score, kind="stable")
    s, ys = score[order], y[order]
    starts = np.flatnonzero(np.r_[True, s[1:] != s[:-1]])  # first row of each run of tied scores
    Ws = W[:, order]
    pos_g = np.add.reduceat(Ws * ys, starts, axis=1)  # (B, groups) positive weight per score value
    neg_g = np.add.reduceat(Ws * (1.0 - ys), starts, axis=1)
    neg_below = np.cumsum(neg_g, axis=1) - neg_g
    num = (pos_g * (neg_below + 0.5 * neg_g)).sum(axis=1)
    return _ratio(num, pos_g.sum(axis=1) * neg_g.sum(axis=1))


# --------------------------------------------------------------------------- scorers per kind


def _angle_scorer(true: np.ndarray, pred: np.ndarray) -> ScoreFn:
    ae = angular_error_deg(pred, true)
    axis = np.minimum(ae, 180.0 - ae)  # separates "wrong road direction" (a 180 flip) from "wrong angle"
    order = np.argsort(ae, kind="stable")
    within = {_within_name(t, "deg"): (ae <= t).astype(np.float64) for t in HEADING_TOLERANCES_DEG}

    def score(W: np.ndarray) -> dict[str, np.ndarray]:
        out = {"mae_deg": _wmean(W, ae), "median_ae_deg": _wmedian(W, ae[order], order), "mae_axis_deg": _wmean(W, axis)}
        out.update({k: _wmean(W, v) for k, v in within.items()})
        return out

    return score


def _distance_scorer(true: np.ndarray, pred: np.ndarray) -> ScoreFn:
    err = np.asarray(pred, np.float64) - np.asarray(true, np.float64)
    ae = np.abs(err)
    order = np.argsort(ae, kind="stable")
    within = {_within_name(t, "m"): (ae <= t).astype(np.float64) for t in DISTANCE_TOLERANCES_M}

    def score(W: np.ndarray) -> dict[str, np.ndarray]:
        out = {
            "mae_m": _wmean(W, ae),
            "rmse_m": np.sqrt(_wmean(W, err**2)),
            "median_ae_m": _wmedian(W, ae[order], order),
        }
        out.update({k: _wmean(W, v) for k, v in within.items()})
        return out

    return score


def _class_rates(W: np.ndarray, true: np.ndarray, pred: np.ndarray, classes: tuple[int, ...]) -> tuple[np.ndarray, np.ndarray]:
    """Accuracy and balanced accuracy (mean recall over the classes present in the evaluated rows).

    A resample that draws no view of one of those classes has an undefined balanced accuracy (NaN,
    left out of the interval) rather than the mean over the classes it happens to hold: that would
    score a constant predictor 1.0 or 0.0 instead of 1/K in those resamples and widen every interval.
    """
    correct = (true == pred).astype(np.float64)
    recalls = []
    for c in classes:
        is_c = (true == c).astype(np.float64)
        if is_c.any():
            recalls.append(_ratio(W @ (correct * is_c), W @ is_c))
    # NaN where a resample lacks a class (and where no row holds one of ``classes``)
    balanced = np.stack(recalls, axis=1).mean(axis=1) if recalls else np.full(len(W), np.nan)
    return _wmean(W, correct), balanced


def _lanes_scorer(true: np.ndarray, pred: np.ndarray) -> ScoreFn:
    true = np.asarray(true, np.int64)
    pred = np.asarray(pred, np.int64)
    ae = np.abs(pred - true).astype(np.float64)

    def score(W: np.ndarray) -> dict[str, np.ndarray]:
        acc, bal = _class_rates(W, true, pred, NUM_LANES_CLASSES)
        return {"mae_lanes": _wmean(W, ae), "accuracy": acc, "balanced_accuracy": bal}

    return score


def _binary_scorer(true: np.ndarray, proba: np.ndarray, threshold: float) -> ScoreFn:
    y = np.asarray(true, np.int64)
    score_ = np.asarray(proba, np.float64)
    p = (score_ >= threshold).astype(np.int64)
    tp_v = ((y == 1) & (p == 1)).astype(np.float64)
    fp_v = ((y == 0) & (p == 1)).astype(np.float64)
    fn_v = ((y == 1) & (p == 0)).astype(np.float64)
    yf = y.astype(np.float64)

    def score(W: np.ndarray) -> dict[str, np.ndarray]:
        tp, fp, fn = W @ tp_v, W @ fp_v, W @ fn_v
        acc, bal = _class_rates(W, y, p, (0, 1))
        return {
            "accuracy": acc,
            "balanced_accuracy": bal,
            "f1": _ratio(2 * tp, 2 * tp + fp + fn),
            "precision": _ratio(tp, tp + fp),
            "recall": _ratio(tp, tp + fn),
            "roc_auc": _wauc(W, yf, score_),
        }

    return score


# --------------------------------------------------------------------------- baselines


@dataclass(frozen=True)
class Baseline:
    """The trivial predictor of one task, fitted on the train split.

    ``value`` is the constant scored by the task's primary metric, in label units: degrees
    (circular mean), metres (mean), the median class for lanes (their MAE is minimised by the
    median, not the mode), the majority class 0/1 for binary tasks. ``class_value`` (lanes only) is
    the majority class, the constant scored by the accuracy metrics and the confusion matrix.
    ``spread`` is the mean resultant length for the heading angle, the standard deviation for
    distance, the majority share for classes. ``class_counts`` (lanes and binary tasks): the
    train split's views per class, so a report can say how far the evaluated split's shares lie
    from the ones the baseline (and the model) learnt.
    """

    task: str
    kind: str
    value: float
    description: str
    n_train: int
    spread: float
    class_value: float | None = None
    class_counts: dict[str, int] | None = None

    def predict(self, n: int) -> np.ndarray:
        """The baseline's prediction for ``n`` views (a probability 0/1 for binary tasks)."""
        return np.full(n, self.value, dtype=np.float64)

    def predict_class(self, n: int) -> np.ndarray:
        """The constant class the accuracy metrics score (lanes: the majority; otherwise :meth:`predict`)."""
        return np.full(n, self.value if self.class_value is None else self.class_value, dtype=np.float64)


def task_rows(df: pd.DataFrame, task: str) -> tuple[np.ndarray, int, int]:
    """Rows of ``df`` where ``task``'s label is known and applies.

    Returns ``(mask, n_unknown, n_not_applicable)``. Rows whose ``status`` is not
    ``ok`` have no labels and count as unknown. The distance to the intersection
    applies only where ``intersection_ahead == 1``: rows with
    ``intersection_ahead == 0`` are not applicable, rows where it is unknown are
    unknown.
    """
    col = BY_NAME[task].column
    if col not in df.columns:
        raise InputError(f"the dataset has no column {col!r} for task {task!r}")
    status_ok = (df["status"] == "ok").to_numpy(dtype=bool) if "status" in df.columns else np.ones(len(df), bool)
    known = df[col].notna().to_numpy(dtype=bool) & status_ok
    n_na = 0
    if task == "distance_to_intersection" and "intersection_ahead" in df.columns:
        ia = df["intersection_ahead"].astype("Float64")
        ia_known = ia.notna().to_numpy(dtype=bool) & status_ok
        known = known & ia_known & (ia == 1).fillna(False).to_numpy(dtype=bool)
        n_na = int((ia_known & (ia == 0).fillna(False).to_numpy(dtype=bool)).sum())
    return known, int(len(df) - known.sum() - n_na), n_na


def fit_baseline(train: pd.DataFrame, task: str) -> Baseline:
    """Fit the trivial baseline of ``task`` on the train-split rows where its label is known.

    Raises :class:`InputError` when the train split has no known label for the task.
    """
    info = BY_NAME[task]
    mask, _, _ = task_rows(train, task)
    y = train.loc[mask, info.column].to_numpy(dtype=np.float64)
    if len(y) == 0:
        raise InputError(f"no train-split view has a known {info.column!r} label, so {task!r} has no baseline")
    if info.kind == "angle":
        mean, r = circular_mean_deg(y)
        return Baseline(task, info.kind, mean, "train circular mean", len(y), r)
    if info.kind == "regression":
        return Baseline(task, info.kind, float(y.mean()), "train mean", len(y), float(y.std()))
    classes = NUM_LANES_CLASSES if info.kind == "ordinal" else (0, 1)
    counts = np.array([(y == c).sum() for c in classes])
    best = int(np.argmax(counts))  # ties: the smaller class
    majority, share = float(classes[best]), float(counts[best] / len(y))
    class_counts = {str(c): int(n) for c, n in zip(classes, counts, strict=True)}
    if info.kind == "binary":
        return Baseline(task, info.kind, majority, "train majority class", len(y), share, class_counts=class_counts)
    # Lanes are scored by MAE, which the median minimises, not the mode: with train counts 45 / 43 /
    # 12 % the majority (1) scores 0.67 on train, the median class (2) 0.57. Ties: the majority.
    cost = np.array([np.abs(y - c).sum() for c in classes])
    tied = np.flatnonzero(np.isclose(cost, cost.min()))
    median = float(classes[tied[np.argmax(counts[tied])]])
    description = "train median class" if median != majority else "train median = majority class"
    return Baseline(task, info.kind, median, description, len(y), share, class_value=majority,
                    class_counts=class_counts)


# --------------------------------------------------------------------------- bootstrap


def _group_index(groups: np.ndarray | None, n: int) -> tuple[np.ndarray, int]:
    if groups is None:
        return np.arange(n), n
    _, inv = np.unique(np.asarray(groups).astype(str), return_inverse=True)
    return inv, int(inv.max()) + 1 if n else 0


def bootstrap_weights(
    n: int, *, groups: np.ndarray | None = None, n_resamples: int = 2000, seed: int | np.random.SeedSequence = 0
) -> Iterator[np.ndarray]:
    """Yield bootstrap weight matrices ``(b, n)`` in chunks, ``n_resamples`` rows in all.

    Row ``r`` holds how many times each view is drawn in resample ``r``. With
    ``groups`` (one panorama id per view) the resample draws groups with
    replacement, ``K`` draws for ``K`` groups, and every view gets its group's
    count (a cluster bootstrap). The chunk size depends only on ``n``, so a seed
    gives the same weights on every machine. Weights are float32 (the counts are
    exact in it; resampled sums carry ~1e-6 relative rounding, far below any CI
    width); point estimates are computed in float64.
    """
    inv, k = _group_index(groups, n)
    rng = np.random.default_rng(seed)
    chunk = max(1, min(n_resamples, _CHUNK_CELLS // max(n, k, 1)))
    done = 0
    while done < n_resamples:
        b = min(chunk, n_resamples - done)
        draws = rng.integers(0, k, size=(b, k))
        counts = np.bincount((draws + k * np.arange(b)[:, None]).ravel(), minlength=b * k).reshape(b, k)
        yield counts.astype(np.float32)[:, inv]
        done += b


def _interval(values: np.ndarray, confidence: float) -> list[float] | None:
    finite = values[np.isfinite(values)]
    if len(finite) < _MIN_DEFINED_SHARE * len(values) or len(finite) == 0:
        return None
    alpha = (1.0 - confidence) / 2.0
    lo, hi = np.percentile(finite, [100 * alpha, 100 * (1 - alpha)])
    return [float(lo), float(hi)]


def _num(x: float) -> float | None:
    return float(x) if np.isfinite(x) else None


def compare(
    model: ScoreFn,
    baseline: ScoreFn,
    n: int,
    *,
    groups: np.ndarray | None,
    boot: BootstrapConfig,
    seed: int | np.random.SeedSequence,
) -> dict[str, dict[str, Any]]:
    """Point estimates and percentile CIs of model, baseline and model - baseline for every metric.

    Both scorers see the same resampled rows in every resample (paired bootstrap).
    ``beats_baseline`` is true only when the CI of the difference excludes 0 on
    the side where the model is better; ``worse_than_baseline`` when it excludes
    0 on the other side. With fewer than :data:`MIN_RESAMPLING_UNITS` resampling
    units there are no CIs, so neither is claimed.
    """
    ones = np.ones((1, n))
    point_m, point_b = model(ones), baseline(ones)
    samples: dict[str, list[tuple[np.ndarray, np.ndarray]]] = {k: [] for k in point_m}
    too_few = _group_index(groups, n)[1] < MIN_RESAMPLING_UNITS
    for W in [] if too_few else bootstrap_weights(n, groups=groups, n_resamples=boot.n_resamples, seed=seed):
        sm, sb = model(W), baseline(W)
        for k in samples:
            samples[k].append((sm[k], sb[k]))
    out: dict[str, dict[str, Any]] = {}
    for k, parts in samples.items():
        m = np.concatenate([p[0] for p in parts]) if parts else np.full(1, np.nan)
        b = np.concatenate([p[1] for p in parts]) if parts else np.full(1, np.nan)
        d = m - b
        info = METRICS[k]
        ci_d = _interval(d, boot.confidence)
        beats = worse = False
        if ci_d is not None:
            above, below = ci_d[0] > 0, ci_d[1] < 0
            beats, worse = (above, below) if info.higher_is_better else (below, above)
        out[k] = {
            "model": {"value": _num(point_m[k][0]), "ci": _interval(m, boot.confidence)},
            "baseline": {"value": _num(point_b[k][0]), "ci": _interval(b, boot.confidence)},
            "difference": {"value": _num(point_m[k][0] - point_b[k][0]), "ci": ci_d},
            "higher_is_better": info.higher_is_better,
            "beats_baseline": bool(beats),
            "worse_than_baseline": bool(worse),
        }
    return out


# --------------------------------------------------------------------------- per task


def confusion_matrix(true: np.ndarray, pred: np.ndarray, classes: tuple[int, ...]) -> list[list[int]]:
    """Counts ``[i][j]`` of views whose true class is ``classes[i]`` and predicted class ``classes[j]``."""
    cls = np.asarray(classes)
    k = len(cls)
    t = np.searchsorted(cls, true)
    p = np.searchsorted(cls, pred)
    for name, v, i in (("true", true, t), ("predicted", pred, p)):
        bad = (i >= k) | (cls[np.minimum(i, k - 1)] != v)
        if bad.any():
            raise InputError(f"{name} classes {sorted(set(np.asarray(v)[bad].tolist()))} are outside {classes}")
    return np.bincount(t * k + p, minlength=k * k).reshape(k, k).tolist()


def _scorer(kind: str, true: np.ndarray, pred: np.ndarray, threshold: float) -> ScoreFn:
    if kind == "angle":
        return _angle_scorer(true, pred)
    if kind == "regression":
        return _distance_scorer(true, pred)
    if kind == "ordinal":
        return _lanes_scorer(true, pred)
    return _binary_scorer(true, pred, threshold)


def baseline_scorer(kind: str, true: np.ndarray, baseline: Baseline) -> ScoreFn:
    """The scorer of ``baseline`` on the rows labelled ``true``.

    Lanes: the MAE of the median class, the accuracies of the majority class. Binary: the constant
    class as it is, never cut at the model's threshold (a tuned threshold can be 0 or just above 1,
    which would turn the majority class into the other one).
    """
    n = len(true)
    score = _scorer(kind, true, baseline.predict(n), 0.5)
    if kind != "ordinal":
        return score
    class_score = _scorer(kind, true, baseline.predict_class(n), 0.5)
    return lambda W: {**class_score(W), "mae_lanes": score(W)["mae_lanes"]}


def _check_pred(task: str, kind: str, pred: np.ndarray) -> None:
    bad = ~np.isfinite(pred)
    if bad.any():
        raise InputError(f"{int(bad.sum())} predictions of {task!r} are not finite (NaN or inf)")
    if kind == "binary" and ((pred < 0) | (pred > 1)).any():
        raise InputError(f"predictions of binary task {task!r} must be probabilities in [0, 1]")
    if kind == "ordinal" and not np.isin(pred, NUM_LANES_CLASSES).all():
        raise InputError(f"predictions of {task!r} must be one of {NUM_LANES_CLASSES}")


#: A model whose predictions spread less than this share of the labels' spread, or that gives one
#: class to at least ``COLLAPSE_CLASS_SHARE`` of the views, is reported as collapsed.
COLLAPSE_SPREAD_RATIO = 0.05
COLLAPSE_CLASS_SHARE = 0.99


def prediction_spread(kind: str, true: np.ndarray, pred: np.ndarray, threshold: float = 0.5) -> dict[str, Any]:
    """How much the predictions vary, beside the labels, and whether the model collapsed to one answer.

    A network that answers (almost) the same for every view is a constant predictor however it was
    trained; it can at best tie the baseline. The ``paper`` network did exactly this on real SF after
    one epoch: its BatchNorm running statistics still held their initial values, so in eval mode it
    predicted 102 +- 0.5 deg for every view (labels: circular std 49 deg).

    Parameters
    ----------
    kind
        ``"angle"``, ``"regression"``, ``"ordinal"`` or ``"binary"``.
    true, pred
        Labels and predictions of the evaluated rows (binary: probabilities, cut at ``threshold``).

    Returns
    -------
    dict
        ``measure`` (what ``model`` and ``labels`` are), ``model``, ``labels`` and ``collapsed``;
        for classes also ``most_common`` (the class the model gives most often). Angles: circular
        standard deviation ``sqrt(-2 ln R)`` in degrees; regression: standard deviation; classes: the
        share of views given the most common class. ``collapsed``: angle/regression spread below
        ``COLLAPSE_SPREAD_RATIO`` of the labels'; lanes: one class for at least
        ``COLLAPSE_CLASS_SHARE`` of the views while the labels are more mixed than that; binary: the
        standard deviation of the probabilities (``probability_std``) below ``COLLAPSE_SPREAD_RATIO``
        of the 0/1 labels' (``labels_std``) while the threshold gives one class to at least
        ``COLLAPSE_CLASS_SHARE`` of the views (``one_class_at_threshold``; a narrow band of
        probabilities that the threshold splits still gives answers that vary).
    """
    true = np.asarray(true, np.float64)
    pred = np.asarray(pred, np.float64)
    if kind in ("angle", "regression"):
        spread = _circular_std_deg if kind == "angle" else np.std
        model, labels = float(spread(pred)), float(spread(true))
        return {"measure": "circular std (deg)" if kind == "angle" else "std", "model": model, "labels": labels,
                "collapsed": bool(labels > 0 and model < COLLAPSE_SPREAD_RATIO * labels)}
    most_common, share = _most_common(_hard(kind, pred, threshold))
    share_true = _most_common(true)[1]
    one_class = bool(share >= COLLAPSE_CLASS_SHARE and share_true < COLLAPSE_CLASS_SHARE)
    out = {"measure": "share of views given the most common class", "model": share, "labels": share_true,
           "most_common": int(most_common), "collapsed": one_class}
    if kind == "binary":
        # A rare class whose probabilities never reach the threshold gives one hard class too, yet
        # may rank the views well (high ROC AUC): that is the threshold's fault, not a collapse. And
        # probabilities in a narrow band that a tuned threshold still splits are answers that vary.
        # So a binary head collapsed when its probabilities barely vary AND its threshold gives one class.
        p_std, y_std = float(np.std(pred)), float(np.std(true))
        out.update(probability_std=p_std, labels_std=y_std,
                   collapsed=bool(y_std > 0 and p_std < COLLAPSE_SPREAD_RATIO * y_std and one_class),
                   one_class_at_threshold=one_class)
    return out


def predictions_collapsed(result: dict[str, Any]) -> bool:
    """Whether one task's result (from :func:`evaluate_task`, or metrics.json) says the model collapsed."""
    return bool(result.get("prediction_spread", {}).get("collapsed"))


def _circular_std_deg(angles_deg: np.ndarray) -> float:
    """``sqrt(-2 ln R)`` in degrees; ``R`` is kept above 1e-12 so evenly spread angles stay finite (JSON)."""
    r = float(np.clip(circular_mean_deg(angles_deg)[1], 1e-12, 1.0))
    return float(np.rad2deg(np.sqrt(-2.0 * np.log(r))))


def _most_common(x: np.ndarray) -> tuple[float, float]:
    """The most common value of ``x`` and its share."""
    values, counts = np.unique(x, return_counts=True)
    return float(values[counts.argmax()]), float(counts.max() / len(x))


def _hard(kind: str, pred: np.ndarray, threshold: float) -> np.ndarray:
    """Class predictions: lanes as they are, binary probabilities cut at ``threshold``."""
    return pred if kind == "ordinal" else (pred >= threshold).astype(np.float64)


def task_seed(seed: int, task: str) -> np.random.SeedSequence:
    """The resampling seed of one task: independent of which other tasks are evaluated."""
    return np.random.SeedSequence([seed, TASK_NAMES.index(task)])


def evaluate_task(
    task: str,
    true: np.ndarray,
    pred: np.ndarray,
    baseline: Baseline,
    *,
    groups: np.ndarray | None = None,
    boot: BootstrapConfig = BootstrapConfig(),
    threshold: float | np.ndarray = 0.5,
) -> dict[str, Any]:
    """Every metric of ``task`` for the model and its baseline on the same rows, with CIs.

    Parameters
    ----------
    task
        Task name (``afford.label.affordances.TASK_NAMES``).
    true, pred
        ``(n,)`` labels and predictions of the evaluated rows only (label known and
        applicable), in label units; for binary tasks ``pred`` is the probability of
        class 1, thresholded at ``threshold``.
    baseline
        From :func:`fit_baseline` on the train split, or a per-row one with the same methods
        (:class:`afford.evaluate.crossval.PooledBaseline`: each cross-validation fold's own constant).
    threshold
        A probability, or one per row (pooled folds, each with its own tuned threshold).
    groups
        ``(n,)`` panorama id per row for the cluster bootstrap, or ``None``.

    Returns
    -------
    dict
        JSON-ready: ``n_evaluated``, ``n_clusters``, ``bootstrap`` (``"pano"`` or
        ``"view"``), ``class_balance`` or ``true_summary``, ``metrics`` (per metric:
        model / baseline / difference with ``value`` and ``ci``, ``beats_baseline``),
        ``primary_metric``, ``beats_baseline`` (on the primary metric) and, for
        classes, ``confusion_matrix`` of model and baseline; ``prediction_spread``
        (:func:`prediction_spread`: whether the model collapsed to one answer); ``unscoreable`` (a
        reason) when a binary task's rows all hold one class (then nothing claims to beat or lose
        to the baseline); ``no_interval`` (a reason) with fewer than
        :data:`MIN_RESAMPLING_UNITS` resampling units.
    """
    info = BY_NAME[task]
    true = np.asarray(true, np.float64)
    pred = np.asarray(pred, np.float64)
    n = len(true)
    if pred.shape != true.shape:
        raise InputError(f"{task!r}: {len(pred)} predictions for {n} labels")
    if n == 0:
        raise InputError(f"{task!r}: no evaluated rows")
    _check_pred(task, info.kind, pred)
    use_groups = groups if (groups is not None and boot.cluster != "none") else None
    if boot.cluster == "pano" and groups is None:
        raise InputError("cluster bootstrap by panorama needs a pano_id per view")
    metrics = compare(
        _scorer(info.kind, true, pred, threshold),
        baseline_scorer(info.kind, true, baseline),
        n,
        groups=use_groups,
        boot=boot,
        seed=task_seed(boot.seed, task),
    )
    primary = PRIMARY_METRIC[task]
    result: dict[str, Any] = {
        "task": task,
        "kind": info.kind,
        "unit": info.unit,
        "n_evaluated": n,
        "bootstrap": "pano" if use_groups is not None else "view",
        "n_clusters": _group_index(use_groups, n)[1],
        "baseline": baseline.to_dict() if hasattr(baseline, "to_dict") else asdict(baseline),
        "metrics": metrics,
        "primary_metric": primary,
        "beats_baseline": metrics[primary]["beats_baseline"],
        "prediction_spread": prediction_spread(info.kind, true, pred, threshold),
    }
    if result["n_clusters"] < MIN_RESAMPLING_UNITS:
        result["no_interval"] = (f"only {result['n_clusters']} resampling units "
                                 f"({'panoramas' if use_groups is not None else 'views'}; at least "
                                 f"{MIN_RESAMPLING_UNITS} needed): no confidence interval, no verdict")
    if info.kind in ("ordinal", "binary"):
        classes = NUM_LANES_CLASSES if info.kind == "ordinal" else (0, 1)
        hard, base_hard = _hard(info.kind, pred, threshold), baseline.predict_class(n)
        result["class_balance"] = {str(c): int((true == c).sum()) for c in classes}
        if baseline.class_counts and len(true):
            # total variation distance between the train and evaluated class shares: a constant
            # baseline's score moves with it (a model's priors too); balanced accuracy does not
            train_n = np.array([baseline.class_counts.get(str(c), 0) for c in classes], dtype=np.float64)
            here_n = np.array([result["class_balance"][str(c)] for c in classes], dtype=np.float64)
            if train_n.sum() > 0:
                result["class_shift"] = round(float(0.5 * np.abs(train_n / train_n.sum() - here_n / here_n.sum()).sum()), 4)
        if info.kind == "binary" and len(np.unique(true)) == 1:
            # Balanced accuracy is then the recall of that one class: 1.0 for the majority baseline
            # and for any model that never says otherwise. Such a number scores nothing.
            result["unscoreable"] = f"every evaluated view is class {int(true[0])}: the split cannot score this task"
            result["beats_baseline"] = False
            for entry in metrics.values():
                entry["beats_baseline"] = entry["worse_than_baseline"] = False
        result["confusion_matrix"] = {
            "classes": list(classes),
            "model": confusion_matrix(true, hard, classes),
            "baseline": confusion_matrix(true, base_hard, classes),
        }
    else:
        result["true_summary"] = {
            "mean": float(true.mean()) if info.kind == "regression" else circular_mean_deg(true)[0],
            "std": float(true.std()) if info.kind == "regression" else None,
            "min": float(true.min()),
            "max": float(true.max()),
        }
    return result
