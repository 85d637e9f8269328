"""Honest evaluation of a trained run: every metric beside its trivial baseline, with bootstrap CIs.

Entry point: :func:`evaluate` (``afford evaluate RUN --dataset DIR --split test --out REPORT``)
writes into ``REPORT/``:

* ``metrics.json``: everything, machine-readable (run config, dataset hash, per-task metrics of
  model and baseline with CIs and the paired difference, counts, confusion matrices);
* ``predictions.parquet``: ``view_id``, ``pano_id`` and per task ``<task>_true`` / ``<task>_pred``
  (label units; binary ``_pred`` is the probability of class 1; ``num_lanes_p1..p3``);
* ``report.md``: the tables, the command line to reproduce them, the figures;
* ``figures/*.png``: predicted vs true, error histograms, confusion matrices, accuracy bars
  (model, baseline, human), best/worst examples.

Prediction over the split is done in chunks saved under ``REPORT/.partial/``; an interrupted
evaluation rerun with the same arguments reuses them. See :mod:`afford.evaluate.metrics` for the
baselines and the bootstrap; the human-answers CSV format is documented in :func:`read_human`.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import shutil
import warnings
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from afford._errors import DataNotFoundError, InputError
from afford._io import atomic_open, atomic_path, sha256_file, write_json_atomic
from afford.evaluate.crossval import pool_folds
from afford.evaluate.metrics import (
    ACCURACY_METRIC,
    METRICS,
    Baseline,
    BootstrapConfig,
    Cluster,
    angular_error_deg,
    baseline_scorer,
    compare,
    evaluate_task,
    fit_baseline,
    task_rows,
    task_seed,
)
from afford.evaluate.metrics import _scorer as scorer_for
from afford.evaluate.report import compare_runs, remove_stale_report_temps, render_report
from afford.geo import wrap_deg
from afford.label.affordances import BY_NAME, NUM_LANES_CLASSES, TASK_NAMES

__all__ = ["SPLITS", "EvaluateConfig", "best_threshold", "command_line", "compare_runs", "evaluate", "pool_folds", "read_human"]

SPLITS: tuple[str, ...] = ("train", "val", "test")
_CHUNK_VIEWS = 512  # views per resumable prediction chunk


@dataclass(frozen=True)
class EvaluateConfig:
    """Settings of one evaluation; written into ``metrics.json`` and checked when resuming.

    Attributes
    ----------
    split
        Which split to evaluate (``train``, ``val``, ``test``).
    which
        Checkpoint of the run: ``best`` or ``last``.
    n_resamples, seed, confidence, cluster
        Bootstrap settings (see :class:`~afford.evaluate.metrics.BootstrapConfig`); ``cluster="auto"``
        resamples panoramas when the dataset has ``pano_id``.
    threshold
        Probability at or above which a binary affordance is predicted as 1, or ``"val"``: per
        binary task, the threshold that maximises balanced accuracy on the ``val`` split of the
        baseline dataset (the training dataset), then applied unchanged to the evaluated split.
        A head trained on a rare class (wrong way: 9 % of real SF views) can rank well (ROC AUC
        0.77) yet never reach 0.5; its balanced accuracy at 0.5 is then 0.5 and says nothing.
    batch_size
        Inference batch size.
    n_examples
        Best and worst examples per task in the example grids.
    figures
        Draw the PNG figures (off: only metrics, predictions and report).
    """

    split: str = "test"
    which: str = "best"
    n_resamples: int = 2000
    seed: int = 0
    confidence: float = 0.95
    cluster: Cluster = "auto"
    threshold: float | str = 0.5
    batch_size: int = 64
    n_examples: int = 6
    figures: bool = True

    def __post_init__(self) -> None:
        if self.split not in SPLITS:
            raise InputError(f"unknown split {self.split!r}; choose from: {', '.join(SPLITS)}")
        if self.which not in ("best", "last"):
            raise InputError(f"unknown checkpoint {self.which!r}; choose 'best' or 'last'")
        if self.threshold != "val" and not (isinstance(self.threshold, float | int) and 0.0 < self.threshold < 1.0):
            raise InputError(f"threshold must be in (0, 1) or 'val', got {self.threshold!r}")
        if self.batch_size < 1 or self.n_examples < 0:
            raise InputError("batch_size must be >= 1 and n_examples >= 0")
        _ = self.bootstrap  # building it validates the bootstrap fields

    @property
    def bootstrap(self) -> BootstrapConfig:
        return BootstrapConfig(self.n_resamples, self.seed, self.confidence, self.cluster)


# --------------------------------------------------------------------------- inputs


def _select_split(views: pd.DataFrame, dataset: Path, split: str) -> pd.DataFrame:
    if "split" not in views.columns:
        raise InputError("views.parquet has no 'split' column (run `afford split` first)", path=dataset)
    rows = views[views["split"] == split].reset_index(drop=True)
    if rows.empty:
        present = sorted(str(s) for s in views["split"].dropna().unique())
        raise DataNotFoundError(
            f"no views in split {split!r} (splits present: {', '.join(present) or 'none'})", path=dataset
        )
    return rows


def read_human(path: str | Path, *, tasks: tuple[str, ...] = TASK_NAMES) -> pd.DataFrame:
    """Read a human-answers CSV: human guesses for some views, to compare with the model.

    Format: UTF-8 CSV with a header; column ``view_id`` (required, unique) and any of
    the task names as further columns, in label units:

    ============================ ==============================================
    column                       value
    ============================ ==============================================
    ``heading_angle``            degrees, camera minus road direction (wrapped to (-180, 180])
    ``distance_to_intersection`` metres >= 0
    ``num_lanes``                1, 2 or 3 (3 = three or more)
    ``drivable_heading`` etc.    0 or 1 (binary tasks)
    ============================ ==============================================

    An empty cell means the person gave no answer for that task. Example::

        view_id,heading_angle,intersection_ahead,num_lanes
        p0001_00,-12,1,2
        p0001_01,,0,

    Returns a frame indexed by ``view_id`` with one float column per task present.
    Raises :class:`InputError` naming the file and line of a bad value, an unknown
    column or a duplicate ``view_id``.
    """
    path = Path(path)
    if not path.is_file():
        raise DataNotFoundError("human-answers CSV not found", path=path)
    try:
        # index_col=False: rows that all end in a comma (some spreadsheets' export) would otherwise make
        # view_id the index and shift every answer one column left. Blank lines are kept, then dropped
        # below, so that an error's line number is the file's.
        with warnings.catch_warnings():  # trailing empty fields warn; _refuse_unnamed_answers checks them
            warnings.simplefilter("ignore", pd.errors.ParserWarning)
            df = pd.read_csv(path, dtype=str, skipinitialspace=True, index_col=False, skip_blank_lines=False)
    except (pd.errors.ParserError, UnicodeDecodeError, pd.errors.EmptyDataError) as exc:
        raise InputError(f"not a readable CSV ({str(exc).splitlines()[0]})", path=path) from None
    _refuse_unnamed_answers(path)
    df.index = pd.RangeIndex(len(df)) + 2  # the file's line of each row (the header is line 1)
    df = df[df.notna().any(axis=1)]
    if "view_id" not in df.columns:
        raise InputError("no 'view_id' column in the header", path=path, line=1)
    unknown = [c for c in df.columns if c != "view_id" and c not in BY_NAME]
    if unknown:
        raise InputError(f"unknown column(s) {unknown}; use task names: {', '.join(TASK_NAMES)}", path=path, line=1)
    if df["view_id"].isna().any():
        raise InputError("a row without a view_id", path=path, line=int(df.index[np.flatnonzero(df["view_id"].isna().to_numpy())[0]]))
    dup = df["view_id"].duplicated()
    if dup.any():
        i = int(np.flatnonzero(dup.to_numpy())[0])
        raise InputError(f"view_id {df['view_id'].iloc[i]!r} appears twice", path=path, line=int(df.index[i]))
    cols = [c for c in df.columns if c in tasks]
    out = pd.DataFrame(index=df["view_id"].astype(str))
    for c in cols:
        v = pd.to_numeric(df[c], errors="coerce")
        kind = BY_NAME[c].kind
        bad = df[c].notna() & v.isna()
        if kind == "binary":
            bad |= v.notna() & ~v.isin([0, 1])
        elif kind == "ordinal":
            bad |= v.notna() & ~v.isin(NUM_LANES_CLASSES)
        elif kind == "angle":
            bad |= v.notna() & ~np.isfinite(v)
        else:
            bad |= v.notna() & ((v < 0) | ~np.isfinite(v))
        if bad.any():
            i = int(np.flatnonzero(bad.to_numpy())[0])
            raise InputError(f"bad {c} value {df[c].iloc[i]!r}", path=path, line=int(df.index[i]))
        values = v.to_numpy(dtype=np.float64)
        out[c] = wrap_deg(values, decimals=None) if kind == "angle" else values
    return out


def _refuse_unnamed_answers(path: Path) -> None:
    """Raise :class:`InputError` for a row with a non-empty field beyond the header's columns (pandas would
    drop it with only a warning: a header that forgot a task shifts every answer after it). Empty trailing
    fields, a spreadsheet's trailing comma, pass."""
    import csv

    with open(path, encoding="utf-8-sig", newline="") as f:
        rows = csv.reader(f, skipinitialspace=True)
        header = next(rows, [])
        for row in rows:
            extra = [v for v in row[len(header):] if v.strip()]
            if extra:
                raise InputError(f"{len(row)} fields where the header names {len(header)} columns "
                                 f"(extra {extra!r}): name every answer's task in the header", path=path, line=rows.line_num)


# --------------------------------------------------------------------------- prediction


def _predict_split(
    run: Any, rows: pd.DataFrame, dataset: Path, out: Path, *, key: dict[str, Any], batch_size: int,
    partial_name: str = ".partial",
) -> dict[str, np.ndarray]:
    """Predictions for every row, chunked; chunks already on disk for the same ``key`` are reused."""
    from rich.progress import Progress

    from afford.evaluate.predict import predict_arrays, read_images, stack_for_run

    partial = out / partial_name
    meta = partial / "meta.json"
    if partial.is_dir() and (not meta.is_file() or json.loads(meta.read_text(encoding="utf-8")) != key):
        # another run, dataset or checkpoint: stale; or chunks without their key (a kill in the middle
        # of removing the folder can take meta.json first), which nothing ties to this run
        shutil.rmtree(partial)
    if not meta.is_file():
        write_json_atomic(meta, key)
    view_ids = rows["view_id"].astype(str).to_numpy(dtype=str)
    images = rows["image"].astype(str).to_numpy()
    n_chunks = (len(rows) + _CHUNK_VIEWS - 1) // _CHUNK_VIEWS
    parts: list[dict[str, np.ndarray]] = []
    with Progress(transient=True) as bar:
        job = bar.add_task(f"predicting {len(rows)} views", total=len(rows))
        for c in range(n_chunks):
            sl = slice(c * _CHUNK_VIEWS, (c + 1) * _CHUNK_VIEWS)
            file = partial / f"chunk_{c:06d}.npz"
            if file.is_file():
                with np.load(file) as z:
                    part = {k: z[k] for k in z.files}
                if np.array_equal(part.pop("view_id"), view_ids[sl]):
                    parts.append(part)
                    bar.advance(job, len(view_ids[sl]))
                    continue
            batch = stack_for_run(run, read_images([dataset / p for p in images[sl]]))
            part = predict_arrays(run, batch, batch_size=batch_size)
            with atomic_open(file, "wb") as f:
                np.savez(f, view_id=view_ids[sl], **part)
            parts.append(part)
            bar.advance(job, len(view_ids[sl]))
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


def best_threshold(true: np.ndarray, proba: np.ndarray) -> float:
    """The probability threshold that maximises balanced accuracy of ``proba >= t`` against 0/1 ``true``.

    Candidates are the midpoints between consecutive distinct probabilities, just below the lowest
    (at least 0), and "never 1" (the float just above 1); among equally good ones, the one closest to
    0.5. Returns 0.5 when ``true`` holds a single class.
    """
    true = np.asarray(true, np.float64) == 1
    proba = np.asarray(proba, np.float64)
    n_pos, n_neg = int(true.sum()), int((~true).sum())
    if n_pos == 0 or n_neg == 0:
        return 0.5
    order = np.argsort(-proba, kind="stable")
    p, t = proba[order], true[order]
    tp, fp = np.cumsum(t), np.cumsum(~t)  # predicting 1 for the first k+1 rows (highest scores)
    last = np.r_[np.flatnonzero(np.diff(p) != 0), len(p) - 1]  # cut only between distinct scores
    bal = 0.5 * (tp[last] / n_pos + 1.0 - fp[last] / n_neg)
    nxt = np.r_[p[last[:-1] + 1], -np.inf]
    cand = np.where(np.isfinite(nxt), 0.5 * (p[last] + nxt), p[last] - 1e-6)  # between this score and the next
    bal = np.r_[0.5, bal]  # predicting 0 everywhere
    cand = np.r_[np.inf, cand]
    best = np.flatnonzero(np.isclose(bal, bal.max(), rtol=0, atol=1e-12))
    choice = cand[best[np.argmin(np.abs(np.clip(cand[best], 0, 1) - 0.5))]]
    # Kept within [0, the next float above 1] so that "every view 1" and "never 1" stay exactly that
    # for probabilities that saturate at 0.0 or 1.0 (float32 sigmoid of a logit above ~17 is 1.0).
    return float(np.clip(choice, 0.0, np.nextafter(1.0, 2.0)))


def _refuse_tuning_on_evaluated(base_views: pd.DataFrame, rows: pd.DataFrame, base_src: Path, split: str) -> None:
    """Raise :class:`InputError` when the val views thresholds would be tuned on share panoramas with
    the evaluated views (the same dataset named two ways, a link, or another build of the same panoramas)."""
    if "split" not in base_views.columns:
        return
    val = base_views[(base_views["split"] == "val") & (base_views["status"] == "ok")]
    key = "pano_id" if "pano_id" in val.columns and "pano_id" in rows.columns else "view_id"
    shared = set(val[key].astype(str)) & set(rows[key].astype(str))
    if shared:
        raise InputError(
            f"--threshold val would tune on {len(shared)} {'panoramas' if key == 'pano_id' else 'views'} of the "
            f"evaluated split {split!r} (the val split here holds them): evaluate another split, or give a fixed threshold",
            path=base_src,
        )


def _val_rows(views: pd.DataFrame) -> pd.DataFrame:
    """The labelled (status ok) rows of the val split."""
    if "split" not in views.columns:
        return views.iloc[:0]
    return views[(views["split"] == "val") & (views["status"] == "ok")].reset_index(drop=True)


def _tune_thresholds(
    run: Any, views: pd.DataFrame, dataset: Path, out: Path, tasks: tuple[str, ...], key: dict[str, Any],
    batch_size: int,
) -> tuple[dict[str, float], str]:
    """Per binary task, :func:`best_threshold` on the ``val`` split of ``dataset`` (0.5 where val has one class)."""
    val = _val_rows(views)
    if val.empty:
        raise InputError("--threshold val needs labelled views in the val split", path=dataset)
    preds = _predict_split(run, val, dataset, out, key={**key, "split": "val", "tuning": str(dataset)},
                           batch_size=batch_size, partial_name=".partial-val")
    thresholds: dict[str, float] = {}
    for task in tasks:
        if BY_NAME[task].kind != "binary":
            continue
        mask, _, _ = task_rows(val, task)
        true = val.loc[mask, BY_NAME[task].column].to_numpy(dtype=np.float64)
        thresholds[task] = best_threshold(true, np.asarray(preds[task], np.float64)[mask])
    return thresholds, f"tuned per task for balanced accuracy on the val split of {dataset} ({len(val)} views)"


# --------------------------------------------------------------------------- per task


def _signed_error(kind: str, true: np.ndarray, pred: np.ndarray) -> np.ndarray:
    if kind == "angle":
        from afford.geo import wrap_deg

        return wrap_deg(pred - true, decimals=None)
    return pred - true


def _row_error(kind: str, true: np.ndarray, pred: np.ndarray, lanes_proba: np.ndarray | None) -> np.ndarray:
    """Per-row badness used to pick best/worst examples."""
    if kind == "angle":
        return angular_error_deg(pred, true)
    if kind == "ordinal" and lanes_proba is not None:
        p_true = lanes_proba[np.arange(len(true)), true.astype(int) - 1]
        return np.abs(pred - true) + (1.0 - p_true) * 0.5
    return np.abs(pred - true)


def _human_block(
    task: str, true: np.ndarray, pred: np.ndarray, human: np.ndarray, baseline: Baseline,
    groups: np.ndarray | None, cfg: EvaluateConfig, threshold: float,
) -> dict[str, Any]:
    """Human vs model (and the baseline) on the views the person answered; ``threshold`` cuts the model only."""
    kind = BY_NAME[task].kind
    n = len(true)
    cmp = compare(
        scorer_for(kind, true, human, 0.5),  # answers are 0/1 already: the model's (tuned) threshold is not theirs
        scorer_for(kind, true, pred, threshold),
        n,
        groups=groups,
        boot=cfg.bootstrap,
        seed=task_seed(cfg.seed + 1, task),
    )
    base = baseline_scorer(kind, true, baseline)(np.ones((1, n)))
    metrics = {
        k: {
            "human": v["model"],
            "model": v["baseline"],
            "baseline": None if not np.isfinite(base[k][0]) else float(base[k][0]),
            "difference": v["difference"],
        }
        for k, v in cmp.items()
    }
    return {"n": n, "metrics": metrics}


def _fmt_label(task: str, v: float, threshold: float | None = None) -> str:
    """A label or prediction for a caption; a binary probability with ``threshold`` as its class and p."""
    kind = BY_NAME[task].kind
    if kind == "angle":
        return f"{v:.1f}°"
    if kind == "regression":
        return f"{v:.1f} m"
    if kind == "ordinal":
        return f"{int(v)}"
    if threshold is None:  # a true label
        return f"{int(round(v))}"
    return f"{int(v >= threshold)} (p {v:.2f})"


def _distinct(order: np.ndarray, groups: np.ndarray | None, k: int) -> list[int]:
    """The first ``k`` of ``order``, at most one per panorama (then any) so a grid shows k places."""
    if groups is None:
        return [int(i) for i in order[:k]]
    picked: list[int] = []
    seen: set[str] = set()
    for i in order:
        if groups[i] not in seen:
            picked.append(int(i))
            seen.add(groups[i])
            if len(picked) == k:
                return picked
    rest = [int(i) for i in order if int(i) not in set(picked)]
    return picked + rest[: k - len(picked)]


def _task_figures(
    task: str, res: dict[str, Any], true: np.ndarray, pred: np.ndarray, base_pred: np.ndarray,
    lanes_proba: np.ndarray | None, rows: pd.DataFrame, dataset: Path, fig_dir: Path, cfg: EvaluateConfig,
    threshold: float = 0.5,
) -> list[str]:
    from afford.evaluate import figures as F
    from afford.evaluate.predict import read_image_chw

    info = BY_NAME[task]
    files: list[Path] = []
    title = f"{task} ({info.abbrev})"
    if info.kind in ("angle", "regression", "ordinal"):
        limits, shown = ((0.5, 3.5) if info.kind == "ordinal" else None), pred
        if info.kind == "angle":  # each prediction at the true angle plus its wrapped error: 179 vs -179 sits by the line
            shown = true + wrap_deg(pred - true, decimals=None)
            limits = (float(shown.min(initial=-180.0)), float(shown.max(initial=180.0)))  # at least +-180
        files.append(F.scatter_pred_true(
            true, shown, fig_dir / f"{task}_scatter.png", title=title, unit=info.unit, limits=limits,
            jitter=0.15 if info.kind == "ordinal" else 0.0, seed=cfg.seed,
        ))
        files.append(F.error_histogram(
            _signed_error(info.kind, true, pred), _signed_error(info.kind, true, base_pred),
            fig_dir / f"{task}_errors.png", title=f"{title}: errors", unit=info.unit,
            bins=np.arange(-2.5, 3.0, 1.0) if info.kind == "ordinal" else None,
        ))
    if "confusion_matrix" in res:
        cm = res["confusion_matrix"]
        files.append(F.confusion_figure(cm["model"], cm["classes"], fig_dir / f"{task}_confusion.png",
                                        title=f"{title}: model"))
    k = min(cfg.n_examples, len(true) // 2)
    if k > 0:
        err = _row_error(info.kind, true, pred, lanes_proba)
        order = np.argsort(err, kind="stable")
        panos = rows["pano_id"].astype(str).to_numpy() if "pano_id" in rows.columns else None
        grid = []
        # each row from its own half of the views (k <= half): with few panoramas, one view per panorama
        # walked deep into the order and the worst view could show in the best row too
        halves = (("best", order[: (len(order) + 1) // 2]), ("worst", order[::-1][: len(order) // 2]))
        for label, idx in ((label, _distinct(pool, panos, k)) for label, pool in halves):
            items = []
            for i in idx:
                image = read_image_chw(dataset / str(rows["image"].iloc[i])).transpose(1, 2, 0)
                shown = _fmt_label(task, pred[i], threshold if info.kind == "binary" else None)
                items.append((image, f"{rows['view_id'].iloc[i]}\ntrue {_fmt_label(task, true[i])} pred {shown}"))
            grid.append((label, items))
        files.append(F.examples_grid(grid, fig_dir / f"{task}_examples.png", title=f"{title}: best and worst"))
    return [str(f.relative_to(fig_dir.parent)) for f in files]


def _overview_figure(tasks: dict[str, Any], fig_dir: Path, *, human: bool) -> list[str]:
    from afford.evaluate import figures as F

    # a task whose views are all one class has no accuracy to show (the report says "not scoreable")
    done = [t for t in TASK_NAMES if t in tasks and "skipped" not in tasks[t] and "unscoreable" not in tasks[t]]
    if not done:
        return []
    if human:
        done = [t for t in done if "human" in tasks[t]] or done
    names = []
    bars: dict[str, list[tuple[float | None, list[float] | None]]] = {"model": [], "baseline": []}
    if human:
        bars["human"] = []
    for t in done:
        m = ACCURACY_METRIC[t]
        names.append(f"{BY_NAME[t].abbrev}\n{METRICS[m].label.replace('share ', '')}")
        h = tasks[t].get("human") if human else None
        if h is not None:
            hm = h["metrics"][m]
            bars["model"].append((hm["model"]["value"], hm["model"]["ci"]))
            bars["baseline"].append((hm["baseline"], None))
            bars["human"].append((hm["human"]["value"], hm["human"]["ci"]))
        else:
            mm = tasks[t]["metrics"][m]
            bars["model"].append((mm["model"]["value"], mm["model"]["ci"]))
            bars["baseline"].append((mm["baseline"]["value"], mm["baseline"]["ci"]))
            if human:
                bars["human"].append((None, None))
    title = ("plain accuracy per affordance" + (" on the views with human answers" if human else "")
             + "\n(the verdicts of DH, IA, WW, BL use balanced accuracy, which class shares do not move)")
    path = F.accuracy_bars(names, bars, fig_dir / "accuracy_bars.png", title=title,
                           ylabel="accuracy (HA, ID: share within tolerance)")
    return [str(path.relative_to(fig_dir.parent))]


# --------------------------------------------------------------------------- entry point


def _plain(obj: Any) -> Any:
    if hasattr(obj, "to_dict"):
        return obj.to_dict()
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return asdict(obj)
    if isinstance(obj, dict):
        return dict(obj)
    return {"value": str(obj)}


def _flat_strings(obj: Any) -> set[str]:
    if isinstance(obj, dict):
        return set().union(*(_flat_strings(v) for v in obj.values())) if obj else set()
    if isinstance(obj, list | tuple):
        return set().union(*(_flat_strings(v) for v in obj)) if obj else set()
    return {obj} if isinstance(obj, str) else set()


def command_line(
    run_dir: str | Path, dataset: str | Path, out: str | Path, config: EvaluateConfig, *,
    human: str | Path | None = None, baseline_dataset: str | Path | None = None,
) -> str:
    """The ``afford evaluate`` command line that reproduces an evaluation, every setting spelled out."""
    import shlex

    parts = ["afford", "evaluate", str(run_dir), "--dataset", str(dataset), "--out", str(out),
             "--split", config.split, "--which", config.which, "--resamples", str(config.n_resamples),
             "--seed", str(config.seed), "--confidence", repr(float(config.confidence)), "--cluster", config.cluster,
             "--threshold", config.threshold if isinstance(config.threshold, str) else repr(float(config.threshold))]
    if human is not None:
        parts += ["--human", str(human)]
    if baseline_dataset is not None:
        parts += ["--baseline-dataset", str(baseline_dataset)]
    parts += ["--batch-size", str(config.batch_size), "--examples", str(config.n_examples),
              "--figures" if config.figures else "--no-figures"]
    return shlex.join(parts)


def _split_config(dataset: Path) -> dict[str, Any] | None:
    """The ``config`` of ``dataset/split.json`` as it is now (the split evaluated), or None without a readable one."""
    from afford.dataset.split import read_split_config

    try:
        return read_split_config(dataset / "split.json")
    except (OSError, InputError):
        return None


def _checkpoint_hash(run_dir: Path, which: str) -> str:
    files = [run_dir / f"{which}.pt"] if (run_dir / f"{which}.pt").is_file() else sorted(run_dir.rglob(f"{which}.pt"))
    h = hashlib.sha256()
    for f in files:
        h.update(sha256_file(f).encode())
    return h.hexdigest()


def evaluate(
    run: str | Path | Any,
    dataset: str | Path,
    *,
    out: str | Path,
    config: EvaluateConfig = EvaluateConfig(),
    human: str | Path | None = None,
    baseline_dataset: str | Path | None = None,
    command: str | None = None,
) -> dict[str, Any]:
    """Evaluate a trained run on one split of a dataset and write the report folder.

    Parameters
    ----------
    run
        A training run folder (``afford train --out RUN``), or a run already loaded with
        ``afford.train.load_run`` (then ``config.which`` must name the checkpoint it loaded).
    dataset
        A dataset folder (``docs/dataset-format.md``) with a ``split`` column.
    out
        Report folder; created, files in it replaced atomically.
    config
        Split, checkpoint and bootstrap settings.
    human
        Optional human-answers CSV (:func:`read_human`).
    baseline_dataset
        Dataset whose ``train`` split fits the baselines; default ``dataset``. Use
        the training dataset when evaluating on a test-only dataset (another city).
    command
        The command line recorded at the top of ``report.md``; default :func:`command_line`.

    Returns
    -------
    dict
        What was written to ``metrics.json``.
    """
    from afford import __version__
    from afford._io import check_out_dir, job_lock
    from afford.dataset.reader import images_fingerprint, read_views, views_hash
    from afford.evaluate.overlap import training_overlap
    from afford.train import check_run_dir, load_run

    loaded = run if hasattr(run, "predict") else None
    run_dir = Path(loaded.path) if loaded is not None else Path(run)
    dataset, out = Path(dataset), check_out_dir(out)  # a file there fails now, not after the predictions
    check_run_dir(run_dir)
    views = read_views(dataset)
    split_rows = _select_split(views, dataset, config.split)
    rows = split_rows[split_rows["status"] == "ok"].reset_index(drop=True)  # only these have labels (and images)
    if rows.empty:
        raise DataNotFoundError(f"split {config.split!r} has no labelled (status ok) views", path=dataset)
    if config.cluster == "pano" and "pano_id" not in rows.columns:  # before any prediction or output
        raise InputError("--cluster pano needs a 'pano_id' column", path=dataset)
    base_src = Path(baseline_dataset) if baseline_dataset is not None else dataset
    base_views = views if baseline_dataset is None else read_views(base_src)
    train = base_views[base_views["split"] == "train"] if "split" in base_views.columns else base_views.iloc[:0]
    if train.empty:
        raise InputError(
            "no 'train' views to fit the trivial baselines on; pass --baseline-dataset with the training dataset",
            path=base_src,
        )
    if config.threshold == "val":
        _refuse_tuning_on_evaluated(base_views, rows, base_src, config.split)
        if _val_rows(base_views).empty:  # before minutes of predictions on the evaluated split
            raise InputError("--threshold val needs labelled views in the val split", path=base_src)
    human_df = read_human(human) if human is not None else None
    run = loaded if loaded is not None else load_run(run_dir, which=config.which)
    tasks = tuple(t for t in TASK_NAMES if t in run.tasks)
    views_sha = views_hash(dataset)
    ckpt_sha = _checkpoint_hash(run_dir, config.which)
    run_config = _plain(run.config)
    key = {"checkpoint_sha256": ckpt_sha, "views_sha256": views_sha, "images_sha256": images_fingerprint(dataset, views),
           "split": config.split,
           "chunk_views": _CHUNK_VIEWS, "which": config.which,
           "afford_version": __version__}  # a resume after an upgrade predicts again: preprocessing may have changed
    out.mkdir(parents=True, exist_ok=True)
    # a second evaluation into this folder would delete this one's temporaries and mix the two reports
    with job_lock(out / ".evaluate.lock", "another evaluate is writing this report folder; wait for it or use another --out"):
        remove_stale_report_temps(out)
        preds = _predict_split(run, rows, dataset, out, key=key, batch_size=config.batch_size)
        thresholds = {t: 0.5 if config.threshold == "val" else float(config.threshold) for t in tasks}
        if config.threshold == "val":
            base_key = key if base_src.resolve() == dataset.resolve() else {  # the tuning rows' dataset version
                **key, "views_sha256": views_hash(base_src), "images_sha256": images_fingerprint(base_src, base_views)}
            tuned, threshold_note = _tune_thresholds(run, base_views, base_src, out, tasks, base_key, config.batch_size)
            thresholds.update(tuned)
        else:
            threshold_note = f"fixed at {float(config.threshold):g}"

        groups_all = rows["pano_id"].astype(str).to_numpy() if "pano_id" in rows.columns else None
        use_groups = groups_all if config.cluster != "none" else None
        fig_dir = out / "figures"
        results: dict[str, Any] = {}
        figures: dict[str, list[str]] = {}
        table = pd.DataFrame({"view_id": rows["view_id"].astype(str)})
        if groups_all is not None:
            table["pano_id"] = groups_all
        lanes_proba = preds.get("num_lanes_proba")
        for task in tasks:
            info = BY_NAME[task]
            _, n_unknown, n_na = task_rows(split_rows, task)
            mask, _, _ = task_rows(rows, task)
            true_all = rows[info.column].astype("Float64").to_numpy(dtype=np.float64, na_value=np.nan)
            pred_all = np.asarray(preds[task], np.float64)
            if task == "num_lanes" and lanes_proba is not None:  # a diverged head: NaN probabilities decode to a class
                pred_all = np.where(np.isfinite(lanes_proba).all(axis=1), pred_all, np.nan)  # refused below, as others are
            table[f"{task}_true"] = true_all
            table[f"{task}_pred"] = pred_all
            counts = {"n_unknown": n_unknown, "n_not_applicable": n_na}
            try:
                baseline = fit_baseline(train, task)
            except InputError as exc:
                results[task] = {"task": task, "skipped": str(exc), "n_evaluated": 0, **counts}
                continue
            if not mask.any():
                results[task] = {"task": task, "skipped": f"no view of split {config.split!r} has a known label",
                                 "n_evaluated": 0, **counts}
                continue
            g = None if use_groups is None else use_groups[mask]
            true, pred = true_all[mask], pred_all[mask]
            res = evaluate_task(task, true, pred, baseline, groups=g, boot=config.bootstrap, threshold=thresholds[task])
            res.update(counts)
            if human_df is not None and task in human_df.columns:
                ans = human_df[task].reindex(rows["view_id"].astype(str)).to_numpy()[mask]
                have = np.isfinite(ans)
                if have.any():
                    res["human"] = _human_block(task, true[have], pred[have], ans[have], baseline,
                                                None if g is None else g[have], config, thresholds[task])
            results[task] = res
            if config.figures:
                figures[task] = _task_figures(task, res, true, pred, baseline.predict(len(true)),
                                              None if lanes_proba is None or task != "num_lanes" else lanes_proba[mask],
                                              rows[mask].reset_index(drop=True), dataset, fig_dir, config,
                                              threshold=thresholds[task])
        if lanes_proba is not None:
            for j, c in enumerate(NUM_LANES_CLASSES):
                table[f"num_lanes_p{c}"] = lanes_proba[:, j]
        if config.figures:
            figures["overview"] = _overview_figure(results, fig_dir, human=human_df is not None)

        evaluated = [r for r in results.values() if "skipped" not in r]
        metrics = {
            "afford_version": __version__,
            "command": command or command_line(run_dir, dataset, out, config, human=human, baseline_dataset=baseline_dataset),
            "split": config.split,
            "config": asdict(config),
            "bootstrap": evaluated[0]["bootstrap"] if evaluated else ("pano" if use_groups is not None else "view"),
            "run": {"path": str(run_dir), "which": config.which, "config": run_config, "tasks": list(tasks),
                    "checkpoint_sha256": ckpt_sha, "input_size": int(run.input_size),
                    "epoch": getattr(run, "epoch", None), "step": getattr(run, "step", None)},
            "dataset": {"path": str(dataset), "views_sha256": views_sha, "split_config": _split_config(dataset),
                        "n_split": len(split_rows),
                        "n_split_labelled": len(rows),
                        "n_panoramas": None if groups_all is None else int(len(set(groups_all)))},
            "baseline_dataset": str(base_src),
            "n_baseline_train": len(train),
            "same_dataset_as_training": views_sha in _flat_strings(run_config),
            "training_overlap": training_overlap(run_config, run_dir, rows),
            "tasks": results,
            "figures": figures,
            "thresholds": {t: thresholds[t] for t in tasks if BY_NAME[t].kind == "binary"},
            "threshold_source": threshold_note,
        }
        if human_df is not None:
            matched = int(human_df.index.isin(rows["view_id"].astype(str)).sum())
            metrics["human"] = {"path": str(human), "n_rows": len(human_df), "n_in_split": matched}
        written = {out / f for group in figures.values() for f in group}
        for stale in fig_dir.glob("*.png"):  # from an earlier evaluation into the same folder
            if stale not in written:
                stale.unlink()
        with atomic_path(out / "predictions.parquet") as tmp:
            table.to_parquet(tmp, index=False)
        write_json_atomic(out / "metrics.json", metrics)
        with atomic_open(out / "report.md", "w", encoding="utf-8") as f:
            f.write(render_report(metrics))
        shutil.rmtree(out / ".partial", ignore_errors=True)
        shutil.rmtree(out / ".partial-val", ignore_errors=True)
        return metrics
