"""``report.md`` from the metrics dictionary, and a model x affordance table across reports.

Text only: this module formats what :mod:`afford.evaluate.metrics` computed and
never recomputes a number, so the report and ``metrics.json`` always agree.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from afford._errors import DataNotFoundError, InputError
from afford._io import remove_stale_temps
from afford.evaluate.metrics import METRICS, PRIMARY_METRIC, predictions_collapsed
from afford.evaluate.overlap import overlap_warnings
from afford.label.affordances import BY_NAME, TASK_NAMES

#: Published numbers for context only: THEIR models on THEIR San Francisco data (not comparable to ours).
PAPER_REFERENCE: tuple[dict[str, Any], ...] = (
    {
        "source": "Sun, Uwabeza Vianney & Cao, W+SF model, on SF",
        "distance_to_intersection": 4.77,
        "heading_angle": 5.89,
        "num_lanes": 0.76,
    },
    {"source": "Seff & Xiao 2016, on SF", "distance_to_intersection": 4.3, "heading_angle": 9.2, "num_lanes": 0.9},
)


#: What evaluate and pool-folds write at the top of a report folder (figures go in ``figures/``).
REPORT_FILES = ("predictions.parquet", "metrics.json", "report.md")


def remove_stale_report_temps(out: Path) -> None:
    """The temporary files a kill mid-write left in a report folder: its REPORT_FILES' and all in figures/."""
    remove_stale_temps(out, REPORT_FILES)
    remove_stale_temps(out / "figures")


CLASS_SHIFT_NOTE = 0.15  # train vs evaluated class shares this far apart get a note in the report


def fmt_value(value: float | None, metric: str) -> str:
    """A metric value for a table: 2 decimals with a unit for errors, 3 decimals for shares/rates."""
    if value is None:
        return "n/a"
    digits = 2 if METRICS[metric].unit else 3
    if abs(value) < 0.5 * 10.0**-digits:
        value = 0.0  # no "-0.000" for a rounding-level negative
    return f"{value:.{digits}f}"


def fmt_ci(entry: dict[str, Any], metric: str) -> str:
    """``value [lo, hi]`` of one ``{"value", "ci"}`` entry."""
    v = fmt_value(entry["value"], metric)
    ci = entry.get("ci")
    return v if ci is None else f"{v} [{fmt_value(ci[0], metric)}, {fmt_value(ci[1], metric)}]"


def ci_level(metrics: dict[str, Any]) -> str:
    """The two-sided level of a report's confidence intervals as a table header says it (``95%``)."""
    return f"{100 * float(metrics.get('config', {}).get('confidence', 0.95)):g}%"


def _metric_label(metric: str) -> str:
    info = METRICS[metric]
    arrow = "higher is better" if info.higher_is_better else "lower is better"
    return f"{info.label}{f' ({info.unit})' if info.unit else ''}, {arrow}"


def _verdict(m: dict[str, Any]) -> str:
    if m["difference"]["ci"] is None:
        return "undefined"
    if m["beats_baseline"]:
        return "**yes**"
    return "no (worse)" if m.get("worse_than_baseline") else "no"


def _task_section(res: dict[str, Any], figures: dict[str, list[str]], level: str = "95%") -> list[str]:
    task = res["task"]
    info = BY_NAME[task]
    lines = [f"## {task} ({info.abbrev})", ""]
    if "skipped" in res:
        return [*lines, f"Not evaluated: {res['skipped']}", ""]
    base = res["baseline"]
    unit = f" {info.unit}" if info.unit else ""
    lines += [
        f"- views evaluated: {res['n_evaluated']} (in {res['n_clusters']} "
        f"{'panoramas' if res['bootstrap'] == 'pano' else 'resampling units'}); "
        f"unknown label, skipped: {res['n_unknown']}"
        + (f"; not applicable (no intersection ahead): {res['n_not_applicable']}" if res.get("n_not_applicable") else ""),
        _baseline_line(base, unit),
    ]
    if "class_balance" in res:
        lines.append("- class balance (true): " + ", ".join(f"{k}: {v}" for k, v in res["class_balance"].items()))
        if base.get("class_counts") and "class_shift" in res:
            total_here = sum(res["class_balance"].values()) or 1
            total_train = sum(base["class_counts"].values()) or 1
            shares = " / ".join(f"{100 * v / total_train:.0f}" for v in base["class_counts"].values())
            here = " / ".join(f"{100 * v / total_here:.0f}" for v in res["class_balance"].values())
            names = " / ".join(base["class_counts"])
            line = (f"- class shares (%, {names}): train {shares}, this split {here} "
                    f"(total variation distance {res['class_shift']:.2f})")
            if res["class_shift"] >= CLASS_SHIFT_NOTE:
                line += ("; **the shares differ**: a constant's score (the baseline) depends on that shift as much "
                         "as on the images, and a model that learnt the train shares carries them over; "
                         "balanced accuracy does not depend on the shares")
            lines.append(line)
    if "unscoreable" in res:
        lines.append(f"- **not scoreable**: {res['unscoreable']} (the numbers below are shown, not claimed)")
    if "no_interval" in res:
        lines.append(f"- **too few to judge**: {res['no_interval']}")
    lines += _spread_lines(res)
    lines += [
        "",
        f"| metric | model [{level} CI] | baseline [{level} CI] | model - baseline [{level} CI] | beats baseline |",
        "|---|---|---|---|---|",
    ]
    for name, m in res["metrics"].items():
        star = " (primary)" if name == res["primary_metric"] else ""
        lines.append(
            f"| {_metric_label(name)}{star} | {fmt_ci(m['model'], name)} | {fmt_ci(m['baseline'], name)} "
            f"| {fmt_ci(m['difference'], name)} | {_verdict(m)} |"
        )
    if "confusion_matrix" in res:
        cm = res["confusion_matrix"]
        classes = cm["classes"]
        lines += ["", "Confusion matrix of the model (rows true, columns predicted):", ""]
        lines.append("| true \\ pred | " + " | ".join(map(str, classes)) + " |")
        lines.append("|---" * (len(classes) + 1) + "|")
        for c, row in zip(classes, cm["model"], strict=True):
            lines.append(f"| {c} | " + " | ".join(map(str, row)) + " |")
    if "human" in res:
        h = res["human"]
        lines += ["", f"Human answers on {h['n']} of these views (same rows for all three):", ""]
        lines += [f"| metric | human [{level} CI] | model [{level} CI] | baseline | human - model [{level} CI] |",
                  "|---|---|---|---|---|"]
        for name, m in h["metrics"].items():
            lines.append(
                f"| {_metric_label(name)} | {fmt_ci(m['human'], name)} | {fmt_ci(m['model'], name)} "
                f"| {fmt_value(m['baseline'], name)} | {fmt_ci(m['difference'], name)} |"
            )
    lines.append("")
    for fig in figures.get(task, []):
        lines.append(f"![{Path(fig).stem}]({fig})")
    lines.append("")
    return lines


def _baseline_line(base: dict[str, Any], unit: str) -> str:
    """The baseline line of a task section; a pooled cross-validation's (``folds``) lists each fold's constant."""
    if "folds" in base:
        return (f"- baselines: {base['description']}, per fold: "
                + ", ".join(f"{b['value']:.4g}{unit}" + (f" (accuracies: {b['class_value']:.4g})"
                                                         if b.get("class_value") not in (None, b["value"]) else "")
                            for b in base["folds"]) + f" (from {base['n_train']} train views in all)")
    return (f"- baseline: {base['description']} = {base['value']:.4g}{unit} (from {base['n_train']} train views; "
            + {"angle": "mean resultant length R = {:.3f}", "regression": "train std {:.3g}" + unit}.get(
                base["kind"], "majority share {:.3f}").format(base["spread"]) + ")"
            + (f"; accuracies score the majority class {base['class_value']:.4g}"
               if base.get("class_value") not in (None, base["value"]) else ""))


def _spread_lines(res: dict[str, Any]) -> list[str]:
    """The prediction-spread line of a task section, and the warning when the model collapsed."""
    sp = res.get("prediction_spread")
    if sp is None:  # metrics.json from before the diagnostic
        return []
    if "most_common" in sp:
        text = (f"- predictions: {sp['model']:.1%} of the views get class {sp['most_common']} "
                f"(the labels' most common class: {sp['labels']:.1%})")
    else:
        text = f"- prediction spread, {sp['measure']}: model {sp['model']:.3g}, labels {sp['labels']:.3g}"
    lines = [text]
    if sp["collapsed"]:
        lines.append("- **predictions collapsed**: the model gives (almost) one answer to every view, so it is a "
                     "constant predictor and can at best tie the baseline. A BatchNorm network trained for few "
                     "steps can do this in eval mode while training fine; see `afford train --precise-bn`.")
    elif sp.get("one_class_at_threshold"):
        lines.append(f"- the threshold gives (almost) every view one class, but the probabilities vary (std "
                     f"{sp['probability_std']:.3g}, labels {sp['labels_std']:.3g}; see ROC AUC): a threshold "
                     "problem, not a collapse; `afford evaluate --threshold val` tunes it on the val split.")
    return lines


def _thresholds_text(metrics: dict, boot: dict) -> str:
    th = metrics.get("thresholds")
    if not th or boot.get("threshold") != "val":
        return f"{boot['threshold']}"
    values = ", ".join(f"{t} {v:.3f}" for t, v in th.items())
    return f"{metrics.get('threshold_source', 'tuned on val')}: {values}"


def summary_table(tasks: dict[str, Any], level: str, *, per_fold: bool = False) -> list[str]:
    """The summary table of a report: per affordance n, primary metric, model and baseline, verdict.

    ``per_fold`` (a pooled cross-validation): the values are the pooled ones, and a last column
    counts the folds whose own interval beats their baseline, of those that could score the task
    (a fold whose views all hold one class cannot).
    """
    pooled = "pooled " if per_fold else ""
    extra = " folds beating their baseline |" if per_fold else ""
    lines = [f"| affordance | n | primary metric | {pooled}model [{level} CI] | {pooled}baseline [{level} CI] "
             f"| beats baseline |{extra}", "|---|---|---|---|---|---|" + ("---|" if per_fold else "")]
    for task in TASK_NAMES:
        res = tasks.get(task)
        if res is None:
            continue
        wins = ""
        if per_fold:
            scored = [f for f in res.get("per_fold", []) if not f.get("skipped") and not f.get("unscoreable")]
            wins = f" {sum(f['beats_baseline'] for f in scored)} of {len(scored)} |"
        if "skipped" in res:
            lines.append(f"| {task} | 0 | - | not evaluated ({res['skipped']}) | - | - |{wins}")
            continue
        p = res["primary_metric"]
        m = res["metrics"][p]
        verdict = f"not scoreable ({res['unscoreable']})" if "unscoreable" in res else _verdict(m)
        if predictions_collapsed(res):
            verdict += "; predictions collapsed"
        lines.append(f"| {task} | {res['n_evaluated']} | {_metric_label(p)} | {fmt_ci(m['model'], p)} "
                     f"| {fmt_ci(m['baseline'], p)} | {verdict} |{wins}")
    return lines


def render_report(metrics: dict[str, Any]) -> str:
    """The whole ``report.md`` for one evaluation (``metrics`` as written to ``metrics.json``)."""
    run, ds, boot = metrics["run"], metrics["dataset"], metrics["config"]
    level = ci_level(metrics)
    cluster = {
        "pano": "by panorama (cluster bootstrap: every view of a drawn panorama comes along, because views "
        "cropped from one panorama are correlated; this is the default when the dataset has `pano_id`)",
        "view": "by view (no `pano_id` column, or `--cluster none`)",
    }[metrics["bootstrap"]]
    lines = [
        f"# Evaluation of `{run['path']}` on `{ds['path']}` (split `{metrics['split']}`)",
        "",
        "Reproduce with:",
        "",
        "```sh",
        metrics["command"],
        "```",
        "",
        f"- model: `{run['config'].get('model', '?')}` at {run.get('input_size')} px, tasks: {', '.join(run['tasks'])}; "
        f"checkpoint `{run['which']}` (epoch {run.get('epoch')}, step {run.get('step')}, "
        f"sha256 {run['checkpoint_sha256'][:12]})"
        + (f"; BatchNorm statistics recomputed from {run['config']['precise_bn']} training batches before each "
           "validation (`--precise-bn`)" if run["config"].get("precise_bn") else ""),
        f"- dataset: views.parquet sha256 {ds['views_sha256'][:12]}, {ds['n_split']} views in split "
        f"`{metrics['split']}`" + (f", {ds['n_split_labelled']} of them labelled" if "n_split_labelled" in ds else "")
        + (f" (from {ds['n_panoramas']} panoramas)" if ds.get("n_panoramas") else ""),
        f"- baselines fitted on the train split of `{metrics['baseline_dataset']}` ({metrics['n_baseline_train']} views)",
        f"- confidence intervals: {level} percentile bootstrap, {boot['n_resamples']} resamples, "
        f"seed {boot['seed']}, resampled {cluster}; the difference model - baseline is paired (same resampled "
        "rows); *beats baseline* means that interval excludes 0 on the model's side",
        "- binary affordances: predicted class 1 when the probability >= the threshold, "
        + _thresholds_text(metrics, boot),
        f"- afford {metrics['afford_version']}",
        "",
    ]
    if metrics["split"] != "test":
        lines += [f"> Note: split `{metrics['split']}` is not the held-out test split.", ""]
    if metrics.get("same_dataset_as_training"):
        lines += ["> The run was trained on this same dataset (its views.parquet hash matches).", ""]
    for warning in overlap_warnings(metrics.get("training_overlap", [])):
        lines += [f"> **Training overlap**: {warning}.", ""]
    lines += ["## Summary", "", *summary_table(metrics["tasks"], level)]
    lines.append("")
    figures = metrics.get("figures", {})
    for fig in figures.get("overview", []):
        lines.append(f"![{Path(fig).stem}]({fig})")
    lines.append("")
    for task in TASK_NAMES:
        if task in metrics["tasks"]:
            lines += _task_section(metrics["tasks"][task], figures, level)
    lines += [
        "## Published numbers, for context only",
        "",
        "These are THEIR models on THEIR San Francisco data (different images, labels and splits), copied from the "
        "papers; they are not comparable to the rows above and nothing here was re-measured.",
        "",
        "| source | ID MAE (m) | HA MAE (deg) | NL MAE (lanes) |",
        "|---|---|---|---|",
    ]
    for ref in PAPER_REFERENCE:
        lines.append(
            f"| {ref['source']} | {ref['distance_to_intersection']} | {ref['heading_angle']} | {ref['num_lanes']} |"
        )
    lines.append("")
    return "\n".join(lines)


def _load_metrics(path: Path) -> dict[str, Any]:
    path = Path(path)
    file = path / "metrics.json" if path.is_dir() else path
    if not file.is_file():
        raise DataNotFoundError("no metrics.json here (run `afford evaluate` first)", path=path)
    try:
        metrics = json.loads(file.read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        raise InputError(f"not valid JSON ({exc.msg})", path=file, line=exc.lineno) from None
    except UnicodeDecodeError:
        raise InputError("not UTF-8 text", path=file) from None
    if not _is_report(metrics):
        raise InputError("not a metrics.json written by `afford evaluate` (keys missing)", path=file)
    return metrics


def _is_report(m: Any) -> bool:
    """Whether ``m`` holds every key :func:`compare_runs` reads."""
    if not (isinstance(m, dict) and isinstance(m.get("tasks"), dict) and isinstance(m.get("run"), dict)
            and isinstance(m["run"].get("config"), dict) and isinstance(m["run"].get("path"), str)
            and isinstance(m.get("split"), str)):
        return False
    for res in m["tasks"].values():
        if not isinstance(res, dict):
            return False
        if "skipped" in res or "unscoreable" in res:
            continue
        metric = res.get("primary_metric")
        entry = res.get("metrics", {}).get(metric) if isinstance(res.get("metrics"), dict) else None
        if not (metric in METRICS and isinstance(entry, dict) and isinstance(entry.get("model"), dict)
                and "value" in entry["model"] and "beats_baseline" in entry):
            return False
    return True


def compare_runs(reports: list[Path]) -> str:
    """A markdown table, one row per evaluation report and one column per affordance.

    Each cell is the model's primary metric (HA/ID/NL MAE, balanced accuracy for
    binary affordances) with its CI, and a check mark where the model beats
    its baseline. ``reports`` are report folders or their ``metrics.json`` files.
    Reports evaluated on different datasets (or splits), or with CIs of different
    levels, get a note saying so under the table: their rows are not comparable.
    """
    loaded = [(Path(p), _load_metrics(Path(p))) for p in reports]
    if not loaded:
        raise InputError("compare_runs needs at least one report")
    tasks = [t for t in TASK_NAMES if any(t in m["tasks"] for _, m in loaded)]
    head = "| report | run | model | split | " + " | ".join(
        f"{BY_NAME[t].abbrev} {METRICS[PRIMARY_METRIC[t]].label}{f' ({METRICS[PRIMARY_METRIC[t]].unit})' if METRICS[PRIMARY_METRIC[t]].unit else ''}"
        for t in tasks
    ) + " |"
    lines = [head, "|---" * (len(tasks) + 4) + "|"]
    evaluated_on: dict[tuple[str, str], list[str]] = {}
    levels: dict[str, list[str]] = {}
    for path, m in loaded:
        cells = []
        for t in tasks:
            res = m["tasks"].get(t)
            if res is None or "skipped" in res:
                cells.append("-")
                continue
            if "unscoreable" in res:
                cells.append("n/a (one class)")
                continue
            p = res["primary_metric"]
            entry = res["metrics"][p]
            mark = " ✓" if entry["beats_baseline"] else ""
            cells.append(fmt_ci(entry["model"], p) + mark + (" (collapsed)" if predictions_collapsed(res) else ""))
        report = (path if path.is_dir() else path.parent).name
        run = Path(m["run"]["path"]).name
        lines.append(f"| {report} | {run} | {m['run']['config'].get('model', '?')} | {m['split']} | " + " | ".join(cells) + " |")
        ds = m.get("dataset") if isinstance(m.get("dataset"), dict) else {}
        where = f"`{ds.get('path', '?')}` (views.parquet {str(ds.get('views_sha256', '?'))[:12]}), split {m['split']}"
        evaluated_on.setdefault((str(ds.get("views_sha256", ds.get("path", "?"))), m["split"]), [where]).append(report)
        levels.setdefault(ci_level(m), []).append(report)
    which_ci = f"the {next(iter(levels))} CI" if len(levels) == 1 else "each report's CI"
    lines += ["", f"✓: {which_ci} of model - baseline excludes 0 on the model's side (see each report); "
              "n/a (one class): every evaluated view has the same label, so the split cannot score that task; "
              "(collapsed): the model gives (almost) one answer to every view."]
    if len(evaluated_on) > 1:
        lines += ["", "**Not comparable across rows**: these reports were evaluated on different views: "
                  + "; ".join(f"{', '.join(names)} on {where}" for where, *names in evaluated_on.values()) + "."]
    if len(levels) > 1:
        lines += ["", "**CIs of different levels**: "
                  + "; ".join(f"{lv} for {', '.join(names)}" for lv, names in levels.items()) + "."]
    return "\n".join(lines)
