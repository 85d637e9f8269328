"""Geographic K-fold cross-validation: the test folds of K evaluations scored as one test set.

``afford split DIR --folds K --fold i --into DIR_fi`` (i = 0 .. K-1) puts every panorama on the test
side of exactly one fold; train and evaluate one run per fold, then :func:`pool_folds`
(``afford pool-folds REPORT_0 ... REPORT_K-1 --out CV``) scores the K test folds together. Each view
keeps what its own fold gave it: the prediction of the run that never saw its area, the trivial
baseline fitted on that fold's train split, and that fold's binary threshold (tuned on that fold's
val split where the reports did so). The bootstrap then resamples panoramas of all folds at once,
so the interval reflects about K times the test panoramas of one split; a model beats its baseline
only where that pooled paired interval says so. Per-fold numbers are listed beside it, so a reader
sees whether one area carries the result.

Nothing is re-predicted: the inputs are the reports' ``predictions.parquet`` and ``metrics.json``.
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from afford._errors import DataNotFoundError, InputError
from afford._io import atomic_open, atomic_path, check_out_dir, write_json_atomic
from afford.evaluate.metrics import (
    PRIMARY_METRIC,
    Baseline,
    BootstrapConfig,
    evaluate_task,
)
from afford.evaluate.report import (
    _load_metrics,
    _task_section,
    fmt_ci,
    fmt_value,
    remove_stale_report_temps,
    summary_table,
)
from afford.label.affordances import BY_NAME, TASK_NAMES

__all__ = ["PoolConfig", "PooledBaseline", "pool_folds"]


@dataclass(frozen=True)
class PoolConfig:
    """Bootstrap settings of the pooled scores (see :class:`~afford.evaluate.metrics.BootstrapConfig`).

    ``cluster="auto"`` resamples panoramas when every report's predictions carry ``pano_id``.
    """

    n_resamples: int = 2000
    seed: int = 0
    confidence: float = 0.95
    cluster: str = "auto"

    @property
    def bootstrap(self) -> BootstrapConfig:
        return BootstrapConfig(self.n_resamples, self.seed, self.confidence, self.cluster)

    def __post_init__(self) -> None:
        _ = self.bootstrap  # validates


@dataclass(frozen=True)
class PooledBaseline:
    """The trivial baselines of several folds scored together: each row gets its own fold's constant.

    Duck-types :class:`~afford.evaluate.metrics.Baseline` for :func:`evaluate_task`: ``predict`` and
    ``predict_class`` return one value per row (in the pooled row order), ``class_counts`` sums the
    folds' train counts, ``to_dict`` is what ``metrics.json`` stores.
    """

    task: str
    kind: str
    folds: tuple[Baseline, ...]
    fold_of_row: np.ndarray

    def _per_row(self, values: list[float], n: int) -> np.ndarray:
        if n != len(self.fold_of_row):
            raise ValueError(f"pooled baseline has {len(self.fold_of_row)} rows, asked for {n}")
        return np.asarray(values, np.float64)[self.fold_of_row]

    def predict(self, n: int) -> np.ndarray:
        return self._per_row([b.value for b in self.folds], n)

    def predict_class(self, n: int) -> np.ndarray:
        return self._per_row([b.value if b.class_value is None else b.class_value for b in self.folds], n)

    @property
    def class_counts(self) -> dict[str, int] | None:
        if any(b.class_counts is None for b in self.folds):
            return None
        return {k: sum(int(b.class_counts[k]) for b in self.folds) for k in self.folds[0].class_counts}

    def to_dict(self) -> dict[str, Any]:
        values = sorted({b.value for b in self.folds})
        return {"task": self.task, "kind": self.kind, "description": "each fold's own " + self.folds[0].description,
                "value": values[0] if len(values) == 1 else None, "values": [b.value for b in self.folds],
                "n_train": sum(b.n_train for b in self.folds), "spread": None,
                "class_value": None, "class_counts": self.class_counts, "folds": [asdict(b) for b in self.folds]}


# --------------------------------------------------------------------------- inputs


def _read_report(path: Path) -> tuple[dict[str, Any], pd.DataFrame]:
    path = Path(path)
    metrics = _load_metrics(path)
    if "folds" in metrics:
        raise InputError("this is a pooled report already; pool the per-fold reports", path=path)
    pred_file = path / "predictions.parquet"
    if not pred_file.is_file():
        raise DataNotFoundError("no predictions.parquet beside metrics.json (evaluate the fold again)", path=path)
    try:
        preds = pd.read_parquet(pred_file)
    except Exception as exc:  # noqa: BLE001 - pyarrow raises several types for a bad file
        raise InputError(f"not a readable predictions.parquet ({type(exc).__name__})", path=pred_file) from None
    if "view_id" not in preds.columns:
        raise InputError("predictions.parquet has no view_id column", path=pred_file)
    return metrics, preds


def _fold_of_report(metrics: dict[str, Any]) -> dict[str, Any] | None:
    """The split config a report evaluated: as ``afford evaluate`` recorded it, or (reports from before
    it did) the dataset's ``split.json`` if its views.parquet is still the evaluated one; else None."""
    ds = metrics.get("dataset", {})
    if "split_config" in ds:
        return ds["split_config"]
    from afford.dataset.reader import views_hash
    from afford.evaluate import _split_config

    path = Path(str(ds.get("path", "")))
    try:
        same = views_hash(path) == ds.get("views_sha256")
    except OSError:
        return None
    return _split_config(path) if same else None  # re-split since: its split.json describes another split


def _fold_check(metrics: list[dict[str, Any]], names: list[str]) -> dict[str, Any]:
    """What the evaluated datasets' ``split.json`` files say about the folds: one partition, each fold once."""
    configs = [_fold_of_report(m) for m in metrics]
    if any(c is None or not c.get("folds") for c in configs):
        missing = [n for n, c in zip(names, configs, strict=True) if c is None or not c.get("folds")]
        return {"checked": False, "note": "not every evaluated dataset records a fold of `afford split --folds` "
                f"(none recorded for {', '.join(missing)}): that the test sets partition one map was not checked"}
    same = ("by", "folds", "seed", "block_m", "buffer_m", "reverse", "val_fraction", "copy_of")
    keys = {tuple(str(c.get(k)) for k in same) for c in configs}
    if len(keys) > 1:
        raise InputError("the reports evaluate folds of different splits (split.json differs in "
                         + ", ".join(k for i, k in enumerate(same) if len({key[i] for key in keys}) > 1)
                         + "): pool the folds of one `afford split --folds` setting")
    folds = [int(c["fold"]) for c in configs]
    dup = sorted({f for f in folds if folds.count(f) > 1})
    if dup:
        raise InputError(f"fold(s) {dup} appear in more than one report")
    k = int(configs[0]["folds"])
    return {"checked": True, "folds": k, "present": sorted(folds), "missing": sorted(set(range(k)) - set(folds)),
            "of_report": folds,
            "by": configs[0].get("by"), "buffer_m": configs[0].get("buffer_m"), "copy_of": configs[0].get("copy_of")}


# --------------------------------------------------------------------------- pooling


def _baseline_of(res: dict[str, Any]) -> Baseline:
    b = res["baseline"]
    return Baseline(task=b["task"], kind=b["kind"], value=float(b["value"]), description=b["description"],
                    n_train=int(b["n_train"]), spread=float(b["spread"]),
                    class_value=None if b.get("class_value") is None else float(b["class_value"]),
                    class_counts=b.get("class_counts"))


def pool_folds(reports: list[str | Path], *, out: str | Path, config: PoolConfig = PoolConfig(),
               command: str | None = None) -> dict[str, Any]:
    """Score the test folds of K ``afford evaluate`` reports as one test set; write ``out/``.

    Parameters
    ----------
    reports
        Report folders of ``afford evaluate``, one per fold: runs of one model and task set, each
        evaluated on a different set of panoramas (checked: no panorama or view in two reports; where
        the datasets' ``split.json`` record ``afford split --folds``, also that they are folds of one
        setting and none repeats).
    out
        Folder for ``metrics.json``, ``report.md``, ``predictions.parquet`` (the folds' rows with a
        ``fold`` column) and ``figures/``.
    config
        Bootstrap settings of the pooled intervals.
    command
        Recorded at the top of ``report.md``.

    Returns
    -------
    dict
        What was written to ``metrics.json``: per task the pooled metrics of model and baseline with
        intervals (:func:`~afford.evaluate.metrics.evaluate_task`) and ``per_fold`` (each report's own
        primary metric and verdict).
    """
    from afford import __version__

    out = check_out_dir(out)
    paths = [Path(p) for p in reports]
    if len(paths) < 2:
        raise InputError("pool-folds needs the reports of at least two folds")
    if len({p.resolve() for p in paths}) < len(paths):
        raise InputError("a report is named twice")
    if out.resolve() in {p.resolve() for p in paths}:
        raise InputError("--out names one of the reports: pooling would overwrite that fold's report; "
                         "choose a folder of its own", path=out)
    loaded = [_read_report(p) for p in paths]
    metrics = [m for m, _ in loaded]
    names = [p.name for p in paths]
    if len(set(names)) < len(names):  # runs/f0/eval, runs/f1/eval: the folder names alone do not tell them apart
        names = [str(p) for p in paths]
    split = {m.get("split") for m in metrics}
    if len(split) > 1:
        raise InputError(f"the reports score different splits ({', '.join(sorted(map(str, split)))}); pool one split")
    models = {str(m["run"].get("config", {}).get("model")) for m in metrics}
    if len(models) > 1:
        raise InputError(f"the reports evaluate different models ({', '.join(sorted(models))}); pool one model's folds")
    task_sets = {tuple(m["run"].get("tasks", [])) for m in metrics}
    if len(task_sets) > 1:
        raise InputError("the reports' runs predict different tasks; pool runs trained on the same tasks")
    tasks = [t for t in TASK_NAMES if t in next(iter(task_sets))]
    frames = []
    for i, (name, (_, preds)) in enumerate(zip(names, loaded, strict=True)):
        frames.append(preds.assign(fold=name, _fold=i))
    table = pd.concat(frames, ignore_index=True)
    key = "pano_id" if all("pano_id" in p.columns for _, p in loaded) else "view_id"
    owners = table.groupby(key)["_fold"].nunique()
    shared = owners[owners > 1]
    if len(shared):
        first = str(shared.index[0])
        holders = sorted(table.loc[table[key] == first, "fold"].unique())
        raise InputError(f"{len(shared)} {'panoramas' if key == 'pano_id' else 'views'} are scored by more than one "
                         f"report (first: {first} in {', '.join(holders)}): these are not disjoint test folds")
    folds_info = _fold_check(metrics, names)
    boot = config.bootstrap
    groups = table["pano_id"].astype(str).to_numpy() if key == "pano_id" and config.cluster != "none" else None
    if config.cluster == "pano" and groups is None:
        raise InputError("--cluster pano needs pano_id in every report's predictions")
    fold_idx = table["_fold"].to_numpy()
    results: dict[str, Any] = {}
    for task in tasks:
        info = BY_NAME[task]
        per_fold = _per_fold(task, metrics, names)
        missing = [n for n, (m, p) in zip(names, loaded, strict=True)
                   if task not in m["tasks"] or "skipped" in m["tasks"][task] or not {f"{task}_true", f"{task}_pred"} <= set(p.columns)]
        if missing:
            results[task] = {"task": task, "skipped": f"not evaluated in {', '.join(missing)}", "n_evaluated": 0,
                             "per_fold": per_fold}
            continue
        true_all = table[f"{task}_true"].to_numpy(np.float64, na_value=np.nan)
        mask = np.isfinite(true_all)
        if task == "distance_to_intersection" and "intersection_ahead_true" in table.columns:
            mask &= table["intersection_ahead_true"].to_numpy(np.float64, na_value=np.nan) == 1  # as task_rows
        for i, (name, m) in enumerate(zip(names, metrics, strict=True)):  # the rows each fold scored, no others
            have, scored = int((mask & (fold_idx == i)).sum()), m["tasks"][task].get("n_evaluated")
            if have != scored:
                raise InputError(f"{name}: predictions.parquet holds {have} labelled {task} rows, its metrics.json "
                                 f"evaluated {scored}; evaluate that fold again")
        if not mask.any():
            results[task] = {"task": task, "skipped": "no view has a known label", "n_evaluated": 0, "per_fold": per_fold}
            continue
        pred = table.loc[mask, f"{task}_pred"].to_numpy(np.float64)
        rows_fold = fold_idx[mask]
        baseline = PooledBaseline(task, info.kind, tuple(_baseline_of(m["tasks"][task]) for m in metrics), rows_fold)
        thresholds = np.array([float(m.get("thresholds", {}).get(task, 0.5)) for m in metrics])[rows_fold]
        res = evaluate_task(task, true_all[mask], pred, baseline, groups=None if groups is None else groups[mask],
                            boot=boot, threshold=thresholds if info.kind == "binary" else 0.5)
        res["n_unknown"] = int(sum(m["tasks"][task].get("n_unknown", 0) for m in metrics))
        res["n_not_applicable"] = int(sum(m["tasks"][task].get("n_not_applicable", 0) for m in metrics))
        res["per_fold"] = per_fold
        results[task] = res
    fig_dir = out / "figures"
    out.mkdir(parents=True, exist_ok=True)
    # the package imports this module, so its figure helper is imported here, not at the top
    from afford.evaluate import _overview_figure

    # a report's label: its fold of the split where recorded (reports may be named in any order), else its place
    fold_no = folds_info["of_report"] if folds_info["checked"] else list(range(len(paths)))
    figures = {"overview": _overview_figure(results, fig_dir, human=False),
               "folds": _folds_figure(results, fig_dir, fold_no)}
    digest = hashlib.sha256("".join(sorted(str(m["dataset"].get("views_sha256", "")) for m in metrics)).encode()).hexdigest()
    pooled = {
        "afford_version": __version__,
        "command": command or "afford pool-folds " + " ".join(str(p) for p in paths) + f" --out {out}",
        "split": next(iter(split)),
        "config": {**asdict(config), "threshold": "per fold"},
        "bootstrap": next((r["bootstrap"] for r in results.values() if "bootstrap" in r),
                          "pano" if groups is not None else "view"),
        "run": {"path": f"{len(paths)} folds", "config": {"model": next(iter(models))}, "tasks": tasks,
                "input_size": sorted({m["run"].get("input_size") for m in metrics}, key=str)},
        "dataset": {"path": ", ".join(str(m["dataset"].get("path")) for m in metrics), "views_sha256": digest,
                    "n_split_labelled": len(table), "n_panoramas": int(table["pano_id"].nunique()) if key == "pano_id" else None},
        "folds": [{"fold": fold_no[i], "report": str(p), "run": m["run"].get("path"), "dataset": m["dataset"].get("path"),
                   "views_sha256": m["dataset"].get("views_sha256"), "n_views": int((fold_idx == i).sum()),
                   "n_panoramas": int(table.loc[fold_idx == i, "pano_id"].nunique()) if key == "pano_id" else None,
                   "epoch": m["run"].get("epoch"), "thresholds": m.get("thresholds", {}),
                   "confidence": m.get("config", {}).get("confidence"),  # of the report's own intervals
                   "training_overlap": m.get("training_overlap", [])}
                  for i, (p, m) in enumerate(zip(paths, metrics, strict=True))],
        "fold_check": folds_info,
        "tasks": results,
        "figures": figures,
    }
    written = {out / f for group in figures.values() for f in group}
    for stale in fig_dir.glob("*.png"):
        if stale not in written:
            stale.unlink()
    remove_stale_report_temps(out)
    with atomic_path(out / "predictions.parquet") as tmp:
        table.drop(columns="_fold").to_parquet(tmp, index=False)
    write_json_atomic(out / "metrics.json", pooled)
    with atomic_open(out / "report.md", "w", encoding="utf-8") as f:
        f.write(render_pooled(pooled))
    return pooled


def _folds_figure(results: dict[str, Any], fig_dir: Path, fold_no: list[int]) -> list[str]:
    """``figures/folds.png``: per affordance, each fold's primary metric beside its baseline, and the pooled one
    (``fold_no``: each report's fold number, in report order)."""
    from afford.evaluate import figures as F
    from afford.evaluate.metrics import METRICS

    panels = []
    for task in TASK_NAMES:
        res = results.get(task)
        if res is None or "skipped" in res:
            continue
        p = res["primary_metric"]
        rows = [(f"fold {i}", None, None, None) if f.get("skipped") else
                (f"fold {i} (one class)", None, None, None) if f.get("unscoreable") else
                (f"fold {i}", f["model"]["value"], f["model"].get("ci"), f["baseline"]["value"])
                for i, f in zip(fold_no, res["per_fold"], strict=True)]
        m = res["metrics"][p]
        rows.append(("pooled", m["model"]["value"], m["model"]["ci"], m["baseline"]["value"]))
        unit = f" ({METRICS[p].unit})" if METRICS[p].unit else ""
        panels.append((f"{BY_NAME[task].abbrev}: {METRICS[p].label}{unit}", rows))
    if not panels:
        return []
    path = F.folds_forest(panels, fig_dir / "folds.png", title="per fold and pooled")
    return [str(path.relative_to(fig_dir.parent))]


def _per_fold(task: str, metrics: list[dict[str, Any]], names: list[str]) -> list[dict[str, Any]]:
    """Each report's own primary metric of ``task`` (its own interval and verdict), as it reported them."""
    rows = []
    for name, m in zip(names, metrics, strict=True):
        res = m["tasks"].get(task)
        if res is None or "skipped" in res:
            rows.append({"fold": name, "skipped": True})
            continue
        p = res.get("primary_metric", PRIMARY_METRIC[task])
        e = res["metrics"][p]
        rows.append({"fold": name, "n": res.get("n_evaluated"), "n_clusters": res.get("n_clusters"),
                     "model": e["model"], "baseline": e["baseline"], "beats_baseline": bool(e.get("beats_baseline")),
                     "unscoreable": "unscoreable" in res})
    return rows


# --------------------------------------------------------------------------- report


def render_pooled(pooled: dict[str, Any]) -> str:
    """``report.md`` of a pooled cross-validation (``pooled`` as written to ``metrics.json``)."""
    level = f"{100 * float(pooled['config']['confidence']):g}%"
    fc = pooled["fold_check"]
    lines = [f"# Cross-validation of `{pooled['run']['config']['model']}` over {len(pooled['folds'])} geographic "
             f"folds (split `{pooled['split']}`)", "", "Reproduce with:", "", "```sh", pooled["command"], "```", ""]
    if fc["checked"]:
        lines.append(f"- folds: {len(fc['present'])} of the {fc['folds']} of `afford split --by {fc['by']} --folds "
                     f"{fc['folds']} --buffer-m {fc['buffer_m']:g}`" + (f" of `{fc['copy_of']}`" if fc.get("copy_of") else "")
                     + (f"; the pooled set is the folds' `{pooled['split']}` sides, not the whole map"
                        if pooled["split"] != "test"  # only the K test sides partition the map
                        else f"; **missing folds {fc['missing']}**: the pooled test set is not the whole map"
                        if fc["missing"] else "; every panorama outside the buffers is scored once"))
    else:
        lines.append(f"- folds: {fc['note']}")
    lines += [
        f"- {pooled['dataset']['n_split_labelled']} labelled views"
        + (f" of {pooled['dataset']['n_panoramas']} panoramas" if pooled["dataset"].get("n_panoramas") else "")
        + "; each view scored with the run of its own fold (trained without its area), its fold's train "
        "baseline and its fold's binary threshold",
        f"- confidence intervals: {level} percentile bootstrap over the pooled views, "
        f"{pooled['config']['n_resamples']} resamples, seed {pooled['config']['seed']}, resampled "
        + ("by panorama (all folds together)" if pooled["bootstrap"] == "pano" else "by view")
        + "; *beats baseline*: the paired interval of model - baseline excludes 0 on the model's side",
        f"- afford {pooled['afford_version']}", "",
        "| fold | report | run | views | panoramas | checkpoint epoch |", "|---|---|---|---|---|---|"]
    for f in pooled["folds"]:
        lines.append(f"| {f['fold']} | `{f['report']}` | `{f['run']}` | {f['n_views']} | {f['n_panoramas'] or '-'} | {f['epoch']} |")
    from afford.evaluate.overlap import overlap_warnings

    for f in pooled["folds"]:
        for warning in overlap_warnings(f.get("training_overlap", [])):
            lines += ["", f"> **Training overlap** ({f['report']}): {warning}."]
    lines += ["", "## Summary", "", *summary_table(pooled["tasks"], level, per_fold=True)]
    own = [f.get("confidence") for f in pooled["folds"]]
    other_level = any(c is None or not math.isclose(float(c), float(pooled["config"]["confidence"])) for c in own)
    heads = [f"fold {f['fold']}" + ((f" ({100 * float(c):g}% CI)" if c is not None else " (CI level unknown)")
                                    if other_level else "")
             for f, c in zip(pooled["folds"], own, strict=True)]
    lines += ["", "Per fold (each report's own primary metric and interval):", "",
              "| affordance | " + " | ".join(heads) + " | mean ± sd over folds |",
              "|---" * (len(pooled["folds"]) + 2) + "|"]
    for task in TASK_NAMES:
        res = pooled["tasks"].get(task)
        if res is None:
            continue
        p = PRIMARY_METRIC[task]
        cells, values = [], []
        for f in res["per_fold"]:
            if f.get("skipped"):
                cells.append("-")
                continue
            if not f["unscoreable"]:  # a fold of one class scores nothing: not in the mean over folds
                values.append(f["model"]["value"])
            cells.append(f"{fmt_ci(f['model'], p)} vs {fmt_value(f['baseline']['value'], p)}"
                         + (" ✓" if f["beats_baseline"] else "") + (" (one class)" if f["unscoreable"] else ""))
        finite = [v for v in values if v is not None and math.isfinite(v)]
        spread = (f"{fmt_value(float(np.mean(finite)), p)} ± {fmt_value(float(np.std(finite, ddof=1)), p)}"
                  if len(finite) > 1 else "-")
        lines.append(f"| {task} | " + " | ".join(cells) + f" | {spread} |")
    lines += ["", "(model [CI] vs baseline; ✓: that fold's own interval beats its baseline)", ""]
    for fig in [*pooled["figures"].get("folds", []), *pooled["figures"].get("overview", [])]:
        lines += [f"![{Path(fig).stem}]({fig})", ""]
    for task in TASK_NAMES:
        res = pooled["tasks"].get(task)
        if res is not None and "skipped" not in res:
            lines += _task_section(res, {}, level)
    return "\n".join(lines) + "\n"
